"""The run's extraction stage: record codes of the quantized DOB-net, build and reduce its machines,
run the machine as a policy beside the network, write the machine files (``machine/``)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm
from torchrl.modules import set_recurrent_mode

from torchrl_a2.analysis import MooreMachine, RecordsWriter, compact_records, minimize, record_codes
from torchrl_a2.analysis._codes import unique_int
from torchrl_a2.analysis.minimize import MAX_CLAUSES, WORK_LIMIT
from torchrl_a2.analysis.minimize.budget import check_work_limit
from torchrl_a2.analysis.diagrams import episode_to_dot, kmmn_to_dot, render, write_dot
from torchrl_a2.analysis.keymachine import KeyMooreMachine
from torchrl_a2.explain.machine_policy import MachinePolicy, action_agreement
from torchrl_a2.analysis.switching import AxisSwitchingReport, analyse_cycles
from torchrl_a2.core.artifacts import SCHEMA_VERSION, atomic_write_json, atomic_write_text, save_torch
from torchrl_a2.core.devices import on_device, resolve_device
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluate, evaluation_episodes
from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE, MASK, OBSERVATION_CODE
from torchrl_a2.presets import check_int_options, config_from_section
from torchrl_a2.modules.quantized import QuantizedDOBNet, load_quantized

__all__ = ["ExtractConfig", "record_quantized_codes", "extract_machine", "recorded_steps",
           "tree_warning"]

@dataclass(frozen=True)
class ExtractConfig:
    """The extraction stage's settings (a run config's ``extract`` section), checked once.

    Args:
        episodes: episodes of codes recorded (the paper: 400), from ``seed``.
        key_episodes: episodes studied for the key states (the paper: 20).
        threshold: attention fraction a key state must reach (the paper: 85%).
        seed: the recorded episodes' seed; the machine runs as a policy on ``seed + 1``'s episodes.
        minimize_time_limit: seconds for each minimization step: a safety net behind the work limit.
        minimize_work_limit: operations for each minimization step (merge attempts, SAT conflicts;
            :func:`~torchrl_a2.analysis.minimize`'s ``work_limit``): the same recording and limit give
            the same machine on any machine; ``None``: seconds only.
        minimize_max_clauses: the exact search's clause budget (:func:`~torchrl_a2.analysis.minimize`'s
            ``max_clauses``, about 0.2 KB of memory a clause): a larger encoding is skipped, and the
            greedy cover and the proven lower bound stand.
        complete_machine: also complete the machine of a source with finite codes (the per-axis
            machine network) by asking it every (reachable state, recorded code) pair, minimize that
            exactly, and run it alone beside the net too (``summary.json``'s ``complete_machine``):
            it falls back only on codes never recorded. Off by default: it adds about 35 s.
        diagram_episodes: per-episode diagrams drawn.
        policy_episodes: episodes the reduced machine runs closed-loop beside the network.
        sweep: thresholds of the key-state count sweep.
        json_state_limit: ``mmn.json`` and ``reduced.json`` are written for raw machines up to this
            many states; above it (millions of raw codes, gigabytes of JSON) the summary says so, and
            the machine is rebuilt from ``records/`` with ``MooreMachine.from_rollouts(load_records(...))``.

    Examples:
        >>> ExtractConfig.from_dict({"episodes": 100}).key_episodes
        20
    """

    episodes: int = 400
    key_episodes: int = 20
    threshold: float = 0.85
    seed: int = 30000
    minimize_time_limit: float = 20.0
    minimize_work_limit: int | None = WORK_LIMIT
    minimize_max_clauses: int = MAX_CLAUSES
    complete_machine: bool = False
    diagram_episodes: int = 8
    policy_episodes: int = 100
    sweep: tuple = (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0)
    json_state_limit: int = 250_000

    @classmethod
    def from_dict(cls, section: dict | None) -> "ExtractConfig":
        """A config from an ``extract`` section (missing keys take the defaults); unknown keys refused."""
        return config_from_section(cls, section, "extract")

    def __post_init__(self):
        check_int_options(self, "extract", positive=("episodes", "key_episodes", "policy_episodes", "json_state_limit",
                                                   "minimize_max_clauses"),
                          non_negative=("seed", "diagram_episodes"))
        if self.key_episodes > self.episodes:
            raise ValueError(f"extract.key_episodes ({self.key_episodes}) must be at most extract.episodes "
                             f"({self.episodes})")
        if not 0 < float(self.threshold) <= 1:
            raise ValueError(f"extract.threshold must be in (0, 1], got {self.threshold!r}")
        if not float(self.minimize_time_limit) > 0:
            raise ValueError(f"extract.minimize_time_limit must be > 0 seconds, got {self.minimize_time_limit!r}")
        check_work_limit("extract.minimize_work_limit", self.minimize_work_limit)
        if not isinstance(self.complete_machine, bool):
            raise ValueError(f"extract.complete_machine must be true or false, got {self.complete_machine!r}")


def record_quantized_codes(qnet: QuantizedDOBNet, episodes: int, seed: int,
                           platform: PlatformConfig | None = None, device=None, path=None,
                           progress: bool = False) -> TensorDict:
    """:func:`~torchrl_a2.analysis.record_codes` of the fully quantized DOB-net on :func:`evaluate`'s
    fixed-seed episodes of ``seed`` (chunks of 1000, each chunk's own seed), run on ``device``.

    Without ``path``: one ``[E, T]`` TensorDict in memory. With ``path``: each chunk is streamed
    into a memory-mapped TensorDict there (:class:`~torchrl_a2.analysis.RecordsWriter`, the
    compact ``[E]`` layout: int8 codes) and leaves memory, so the peak memory is one chunk's
    whatever ``episodes``; the records are returned memory-mapped.
    """
    if qnet.hq is None or qnet.oq is None or qnet.aq is None:
        raise ValueError("record_quantized_codes needs a fully quantized net (OQ, AQ and HQ inserted)")
    platform = platform if platform is not None else PlatformConfig()
    device = resolve_device(device)
    policy, chunk = on_device(qnet, device).policy, min(1000, episodes)
    chunks = math.ceil(episodes / chunk)
    record = lambda i: record_codes(  # noqa: E731
        policy, evaluation_episodes(min(chunk, episodes - i * chunk), seed, platform, i, device),
        max_steps=platform.max_steps)
    if path is None:  # in memory, on the CPU (the analysis is NumPy)
        parts = [record(i).cpu() for i in range(chunks)]
        return torch.cat(parts, 0) if len(parts) > 1 else parts[0]
    writer = RecordsWriter(path, episodes)
    for i in tqdm(range(chunks), desc="recording", unit="chunk", disable=not progress or chunks == 1, leave=False):
        writer.write(compact_records(record(i)))
    return writer.close()


def extract_machine(quantized_path, out_dir, config: dict, platform: dict | None = None, progress: bool = True,
                    device=None) -> dict:
    """Records codes, builds the MMN, minimizes and verifies it, keys it, finds cycles, draws it.

    Writes into ``out_dir``: ``records/`` (the recorded codes, a memory-mapped TensorDict streamed
    chunk by chunk: :func:`~torchrl_a2.analysis.load_records`), ``mmn.json`` and ``reduced.json``
    (up to ``json_state_limit`` raw states), ``kmmn.json``, ``kmmn.dot`` (+ ``.svg`` with
    Graphviz), ``episodes/*.dot|svg``, ``key_states.md``, ``synchronisation.pt`` and
    ``summary.json`` (last). Everything runs on ``device`` but the machine's construction, which
    is NumPy on the host.
    """
    cfg = ExtractConfig.from_dict(config)
    out = Path(out_dir)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    platform_cfg = PlatformConfig.from_dict(platform or {})
    device = resolve_device(device)
    qnet, _ = load_quantized(quantized_path, device=device)
    timing = {}
    bar, step = extract_progress(progress, cfg.episodes)
    t = time.perf_counter()
    (out / "records.pt").unlink(missing_ok=True)  # the in-memory records of older versions
    data = record_quantized_codes(qnet, cfg.episodes, cfg.seed, platform_cfg, device, path=out / "records",
                                  progress=progress)
    timing["record_s"] = time.perf_counter() - t
    mmn, reduced, report, json_written = build_machine(data, out, cfg, timing, step)
    key, cycles, rendered = key_machine_and_diagrams(reduced, out, cfg, "KMMN of the quantized DOB-net", data, step)

    step(f"the machine as a policy on {cfg.policy_episodes} held-out episodes")
    t = time.perf_counter()
    policy_stats = _machine_as_policy(qnet, reduced, cfg, platform_cfg, device)
    timing["machine_policy_s"] = time.perf_counter() - t
    summary = {
        "episodes": cfg.episodes, "steps": int(data[MASK].shape[1]),
        **machine_summary(mmn, reduced, report, key, cycles, cfg, timing["minimize_s"], json_written,
                          action_code_space=3 ** int(qnet.aq.code_width),
                          studied_actions=data["action"][torch.as_tensor(key.episodes, dtype=torch.long)],
                          bound=float(platform_cfg.bound_tensor().min())),
        "distinct_codes": distinct_step_codes(mmn, data),
        "machine_policy": policy_stats,
        "timing": timing,
        "rendered": rendered,
        "device": str(device),
    }
    atomic_write_json(out / "summary.json", summary)
    step("done")
    bar.close()
    return summary["sizes"]


def extract_progress(progress: bool, episodes: int, steps: int = 6):
    """The extract stage's progress bar over its ``steps`` steps and ``step(name)``, which advances it."""
    bar = tqdm(total=steps, desc="extract", disable=not progress, bar_format="{desc}: {n}/{total} steps {postfix}")

    def step(name: str) -> None:
        bar.update()
        bar.set_postfix_str(name)

    bar.set_postfix_str(f"recording {episodes} episodes")
    return bar, step


def build_machine(data, out: Path, cfg: ExtractConfig, timing: dict, step) -> tuple:
    """The MMN of the records ``data``, minimized and verified on them; ``mmn.json`` and
    ``reduced.json`` written into ``out`` up to ``cfg.json_state_limit`` raw states. Records the
    build and minimization seconds in ``timing``; ``step(name)`` reports progress. Returns
    ``(mmn, reduced, verification report, whether the JSON was written)``."""
    step("building the MMN")
    t = time.perf_counter()
    mmn = MooreMachine.from_rollouts(data, on_conflict="majority")
    timing["build_s"] = time.perf_counter() - t
    step("minimizing")
    t = time.perf_counter()
    reduced = minimize(mmn, time_limit=cfg.minimize_time_limit, work_limit=cfg.minimize_work_limit,
                       max_clauses=cfg.minimize_max_clauses)
    timing["minimize_s"] = time.perf_counter() - t
    report = reduced.verify(data)
    json_written = mmn.n_states <= cfg.json_state_limit
    if json_written:
        mmn.to_json(out / "mmn.json")
        reduced.to_json(out / "reduced.json")
    return mmn, reduced, report, json_written


def key_machine_and_diagrams(reduced, out: Path, cfg: ExtractConfig, title: str, episodes, step) -> tuple:
    """The key machine of ``reduced``'s first ``cfg.key_episodes`` episodes and their cycles, written
    into ``out`` (``kmmn.json``, ``key_states.md``, ``kmmn.dot``/``.svg``, ``episodes/*``), and
    ``synchronisation.pt`` of the diagrammed episodes, whose ``disturbance`` and ``action`` [T, 3]
    are ``episodes[e]``'s. Returns ``(key, cycles, rendered)``."""
    step("key machine and cycles")
    key = KeyMooreMachine.from_machine(reduced, episodes=cfg.key_episodes, threshold=cfg.threshold)
    key.to_json(out / "kmmn.json")
    cycles = analyse_cycles(key)
    atomic_write_text(out / "key_states.md", key.key_state_table(markdown=True) + "\n")
    step("diagrams")
    dot = kmmn_to_dot(key, title=title)
    write_dot(dot, out / "kmmn.dot")
    rendered = _try_render(dot, out / "kmmn.svg")
    drawn = range(min(cfg.diagram_episodes, cfg.key_episodes))
    for e in drawn:
        ep = episode_to_dot(key, e, cycle=cycles.cycle_of(e))
        write_dot(ep, out / "episodes" / f"episode_{e:02d}.dot")
        if rendered:
            _try_render(ep, out / "episodes" / f"episode_{e:02d}.svg")
    # Synchronisation: disturbances and controls of the diagrammed episodes, key-state firings marked.
    # Cloned: a view of a memory-mapped record would save the whole record with it.
    save_torch(out / "synchronisation.pt", [
        {"episode": e, "disturbance": episodes["disturbance"][e].clone(), "action": episodes["action"][e].clone(),
         # positions in the state sequence: 0 is the initial state, k is step k - 1
         "key_steps": [int(k) - 1 for k in key.key_steps(e) if k >= 1]} for e in drawn])
    return key, cycles, rendered


def machine_summary(mmn, reduced, report, key, cycles, cfg: ExtractConfig, minimize_seconds: float,
                    json_written: bool, action_code_space: int, studied_actions, bound: float) -> dict:
    """The ``sizes``, ``key``, ``cycles`` and ``machine_json`` entries of an extraction's
    ``summary.json``; the per-axis cycles are counted on ``studied_actions`` [key episodes, T, 3].
    Also its ``schema_version`` and ``warnings`` (:func:`tree_warning`, for a machine whose states
    are not revisited: ``sizes.tree_of_recording``)."""
    steps = recorded_steps(mmn)
    out = {
        "sizes": {
            "raw_states": int(mmn.n_states), "raw_observations": int(mmn.n_observations),
            "actions_used": int(mmn.n_actions), "action_code_space": int(action_code_space),
            "reduced_states": int(reduced.n_states), "state_lower_bound": int(reduced.lower_bound),
            "proven_minimal": bool(reduced.proven_minimal), "observation_groups": int(reduced.n_observations),
            "observation_lower_bound": int(reduced.observation_lower_bound),
            "observation_proven_minimal": bool(reduced.observation_proven_minimal),
            "verified": bool(report.ok), "conflicts": len(mmn.conflicts), "minimize_seconds": minimize_seconds,
            "recorded_steps": steps, "tree_of_recording": is_tree_of_recording(mmn.n_states, steps),
        },
        "key": {"threshold": cfg.threshold, "episodes": cfg.key_episodes,
                "states": key.to_dict()["key_states"],
                "sweep": {str(k): int(v) for k, v in key.threshold_sweep(cfg.sweep).items()}},
        "cycles": {**cycles.to_dict(), "episodes": cycles.n_episodes},
        "machine_json": (["mmn.json", "reduced.json"] if json_written else
                         f"not written: {mmn.n_states} raw states, above extract.json_state_limit "
                         f"({cfg.json_state_limit}); rebuild the machine from records/"),
    }
    warning = tree_warning(int(mmn.n_states), steps, int(reduced.n_states))
    out["warnings"] = [warning] if warning else []
    out["schema_version"] = SCHEMA_VERSION
    out["cycles"]["cyclic_episodes"] = cycles.n_cyclic
    out["cycles"]["paper_cyclic_episodes"] = cycles.n_recurrent
    out["cycles"]["axis"] = AxisSwitchingReport.from_actions(studied_actions, bound=bound).to_dict()
    return out


def recorded_steps(mmn: MooreMachine) -> int:
    """The recorded steps ``mmn`` was built from (its episodes' state sequences, less their initial states)."""
    episodes = len(mmn.episode_offsets) - 1
    return int(len(mmn.episode_state_index) - (episodes if mmn.has_initial else 0))


def is_tree_of_recording(raw_states: int, steps: int) -> bool:
    """Whether a machine of ``raw_states`` raw states, built from ``steps`` recorded steps, revisits
    too few states to be a finite-state explanation: more raw states than half the steps."""
    return bool(steps > 0 and raw_states > steps / 2)


def tree_warning(raw_states: int, steps: int, reduced_states: int | None = None) -> str | None:
    """The warning that a machine is only a tree of its recording (:func:`is_tree_of_recording`),
    with what it means and what to do; ``None`` for a machine whose states are revisited.

    Examples:
        >>> tree_warning(20, 1000) is None
        True
        >>> tree_warning(80001, 80000, 78).split(":")[0]
        'Not a finite-state explanation'
    """
    if not is_tree_of_recording(raw_states, steps):
        return None
    reduced = f" ({reduced_states} states once minimized)" if reduced_states is not None else ""
    return (f"Not a finite-state explanation: the machine has {raw_states} raw states for {steps} recorded steps "
            f"(more than one new state for every two steps: the policy's hidden codes almost never repeat). It is a "
            f"tree of the recording: it replays these episodes, and its size{reduced} says how few states replay "
            f"them, not how the policy works; minimal or not, it says nothing of an episode it was not built from. "
            f"To get a machine whose states repeat: coarser codes (fewer or coarser hidden units, e.g. the shipped "
            f"'coarse' net), the machine-network route (a Moore machine network trained to imitate the policy, e.g. "
            f"the shipped 'axis_machine'), or more episodes (extract.episodes), checking that the raw states stop "
            f"growing with them.")


def distinct_step_codes(mmn: MooreMachine, records) -> dict:
    """Distinct observation, hidden and action codes over the recorded steps. The first two are read
    off the machine built from ``records``, which uniqued them already (its observations all come
    from steps; its step states are its episode sequences without their initial states); the action
    codes, one word each, are counted on the records."""
    steps = mmn.episode_state_index
    if mmn.has_initial:
        steps = np.delete(steps, mmn.episode_offsets[:-1])
    return {OBSERVATION_CODE: int(mmn.n_observations), HIDDEN_CODE: len(unique_int(steps)),
            ACTION_CODE: distinct_codes(records, ACTION_CODE)}


def distinct_codes(records, key: str) -> int:
    """Distinct rows of ``records[key]`` over the valid steps (``mask``), counted on packed keys:
    a memory-mapped record is read in blocks, never copied whole."""
    from torchrl_a2.analysis._codes import as_code_array, pack_codes, unique_key_rows

    codes = as_code_array(records[key], key)
    mask = records[MASK].reshape(codes.shape[:2]).numpy().reshape(-1)
    codes = codes.reshape(-1, codes.shape[-1])
    keys = pack_codes(codes)
    return len(unique_key_rows(keys if mask.all() else keys[mask])[0])


def _try_render(dot, path: Path) -> bool:
    try:
        render(dot, path, format="svg")
        return True
    except RuntimeError as err:  # no Graphviz: the .dot files stand, the report says so
        print(f"[torchrl-a2] {err}")
        return False


def _machine_as_policy(qnet, reduced, cfg, platform_cfg, device) -> dict:
    episodes, seed = cfg.policy_episodes, cfg.seed + 1
    machine = MachinePolicy.from_quantized(reduced, qnet, device=device)
    mres = evaluate(machine, platform_cfg, episodes=episodes, seed=seed, return_trajectories=True, device=device)
    nres = evaluate(qnet.policy, platform_cfg, episodes=episodes, seed=seed, return_trajectories=True, device=device)
    stats = machine.stats()
    # Step-level agreement: the network replayed (recurrent mode) on the inputs the machine saw,
    # its action against the machine's.
    with torch.no_grad(), set_recurrent_mode(True):
        td = qnet.policy(mres.rollout.exclude("action").to(device))
    agreement = action_agreement(mres.rollout["action"], td["action"].cpu(), atol=1e-4)
    ms, ns = mres.summary(), nres.summary()
    return {"episodes": episodes, "R": ms["regulation_error"]["mean"], "reward": ms["reward"]["mean"],
            "network_R": ns["regulation_error"]["mean"], "network_reward": ns["reward"]["mean"],
            "action_agreement": float(agreement), "fallback": machine.fallback,
            "fallback_fraction": float(stats["observation_fallbacks"] + stats["transition_fallbacks"]) / max(stats["steps"], 1),
            "stats": {k: float(v) for k, v in stats.items()}}
