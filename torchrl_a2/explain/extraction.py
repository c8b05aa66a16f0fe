"""The run's extraction stage: :func:`~torchrl_a2.explain.explain` of the run's net on the platform
(the one extraction path, over the net's code source, :func:`~torchrl_a2.explain.platform.platform_source`:
a quantized DOB-net, a per-axis or a hybrid Moore machine network), and the machine files the
report reads (``machine/``)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_a2.analysis import MooreMachine, RecordsWriter, compact_records
from torchrl_a2.analysis._codes import unique_int
from torchrl_a2.analysis.minimize import MAX_CLAUSES, WORK_LIMIT
from torchrl_a2.analysis.minimize.budget import check_work_limit
from torchrl_a2.analysis.diagrams import episode_to_dot, kmmn_to_dot, render, write_dot
from torchrl_a2.analysis.switching import AxisSwitchingReport, analyse_cycles
from torchrl_a2.core.artifacts import SCHEMA_VERSION, atomic_write_json, atomic_write_text, save_torch
from torchrl_a2.core.devices import on_device, resolve_device
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluation_episodes
from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE, MASK, OBSERVATION_CODE
from torchrl_a2.presets import check_int_options, config_from_section

from .recording import record_codes
from torchrl_a2.modules.quantized import QuantizedDOBNet

__all__ = ["ExtractConfig", "record_quantized_codes", "extract_machine", "write_run_machine", "recorded_steps",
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
        complete_machine: complete the machine of a source with finite codes (a Moore machine
            network) by asking it every (reachable state, recorded code) pair and minimize that
            exactly: it falls back only on codes never recorded (``summary.json``'s ``completion``
            says how much was recorded and how much queried). ``false``: the recorded machine only.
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
    complete_machine: bool = True
    diagram_episodes: int = 8
    policy_episodes: int = 100
    sweep: tuple = (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0)
    json_state_limit: int = 250_000

    def explain_config(self, platform: PlatformConfig):
        """The :class:`~torchrl_a2.explain.ExplainConfig` of this stage on ``platform``: recorded from
        ``seed``, checked on ``seed + 1``'s ``policy_episodes`` held-out episodes."""
        from torchrl_a2.explain import ExplainConfig

        return ExplainConfig(episodes=self.episodes, key_episodes=self.key_episodes, threshold=self.threshold,
                             fidelity_episodes=self.policy_episodes, max_steps=platform.max_steps,
                             complete=self.complete_machine, minimize_time_limit=self.minimize_time_limit,
                             minimize_work_limit=self.minimize_work_limit, minimize_max_clauses=self.minimize_max_clauses,
                             record_seed=self.seed, fidelity_seed=self.seed + 1)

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
    """:func:`~torchrl_a2.explain.recording.record_codes` of the fully quantized DOB-net on :func:`evaluate`'s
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


def extract_machine(checkpoint, out_dir, config: dict, platform: dict | None = None, progress: bool = True,
                    device=None) -> dict:
    """The extract stage: :func:`~torchrl_a2.explain.explain` of the checkpoint's net (a quantized
    DOB-net, a per-axis or a hybrid Moore machine network) on ``config``'s recorded episodes of the
    platform, and the files the report reads.

    Writes into ``out_dir``: ``records/`` (the recorded codes, memory-mapped; a quantized net's are
    streamed chunk by chunk: :func:`~torchrl_a2.analysis.load_records`), ``mmn.json`` and
    ``reduced.json`` (up to ``json_state_limit`` raw states), ``kmmn.json``, ``kmmn.dot`` (+ ``.svg``
    with Graphviz), ``episodes/*.dot|svg``, ``key_states.md``, ``synchronisation.pt``, what the
    source adds (a hybrid net: its mode diagram) and ``summary.json`` (last). A quantized net runs
    on ``device``; a machine network, a small net, on the CPU. Returns the summary's ``sizes``.
    """
    from torchrl_a2.explain import explain
    from torchrl_a2.explain.platform import platform_source

    cfg = ExtractConfig.from_dict(config)
    out = Path(out_dir)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    platform_cfg = PlatformConfig.from_dict(platform or {})
    source = platform_source(checkpoint, platform_cfg, device)
    (out / "records.pt").unlink(missing_ok=True)  # the in-memory records of older versions
    explanation = explain(source.policy, platform_cfg, cfg.explain_config(platform_cfg), source=source,
                          records=out / "records", progress=progress)
    return write_run_machine(explanation, out, cfg, platform_cfg)


def write_run_machine(explanation, out: Path, cfg: ExtractConfig, platform: PlatformConfig) -> dict:
    """The machine files of a run (see :func:`extract_machine`) from an explanation of a platform net."""
    source, reduced, mmn = explanation.source, explanation.reduced, explanation.recorded
    codes, rollout = explanation.records
    if not (out / "records").exists():  # a source that did not stream them there
        writer = RecordsWriter(out / "records", int(codes.shape[0]))  # int8 codes, memory-mapped
        writer.write(compact_records(codes))
        writer.close()
    json_written = mmn.n_states <= cfg.json_state_limit
    if json_written:
        mmn.to_json(out / "mmn.json")
        reduced.to_json(out / "reduced.json")
    title = getattr(source, "key_title", f"KMMN of the {source.label}")
    cycles, rendered = key_machine_and_diagrams(explanation.key, out, cfg, title, rollout)
    timing = explanation.summary["timing"]
    summary = {
        "episodes": cfg.episodes, "steps": int(codes[MASK].shape[1]),
        **source.run_summary(explanation),
        **machine_summary(mmn, reduced, explanation.verification, explanation.key, cycles, cfg, timing["minimize_s"],
                          json_written, action_code_space=source.action_code_space,
                          studied_actions=rollout["action"][:cfg.key_episodes],
                          bound=float(platform.bound_tensor().min())),
        "completion": explanation.summary["completion"],
        "machine_policy": source.policy_row(explanation.fidelity),
        "timing": timing, "rendered": rendered,
    }
    if hasattr(source, "write_run_extras"):
        summary.update(source.write_run_extras(explanation, out, cfg, platform))
    atomic_write_json(out / "summary.json", summary)
    return summary["sizes"]


def key_machine_and_diagrams(key, out: Path, cfg: ExtractConfig, title: str, episodes) -> tuple:
    """The key machine ``key`` and its cycles, written into ``out`` (``kmmn.json``, ``key_states.md``,
    ``kmmn.dot``/``.svg``, ``episodes/*``), and ``synchronisation.pt`` of the diagrammed episodes,
    whose ``disturbance`` and ``action`` [T, 3] are ``episodes[e]``'s. Returns ``(cycles, rendered)``."""
    key.to_json(out / "kmmn.json")
    cycles = analyse_cycles(key)
    atomic_write_text(out / "key_states.md", key.key_state_table(markdown=True) + "\n")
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
    return cycles, rendered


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
