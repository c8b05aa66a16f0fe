"""Explain any recurrent TorchRL policy: ``explain(policy, env) -> Explanation``, over one extraction path.

The path, the same for every thing explained: a code source is made for the policy (the
``machine_net`` route trains a :class:`~torchrl_a2.modules.MooreMachineNet` to imitate it by
DAgger; the ``quantize`` route inserts observation and state codes into a copy of the policy and
finetunes it, :mod:`~torchrl_a2.explain.quantize`; the package's own nets come as ready sources,
:mod:`~torchrl_a2.explain.platform`), its
codes are recorded, the Moore machine is built, completed by querying the source on every
(reachable state, recorded code) pair where its codes are finite, minimized (exactly, by partition
refinement, when complete), verified on every recorded step, reduced to its key machine and
cycles, and run ALONE on held-out episodes beside the policy. The pipeline's extract stage is this
path too (:func:`~torchrl_a2.explain.extraction.extract_machine`).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.utils import get_primers_from_module
from tqdm.auto import tqdm

from torchrl_a2.analysis import KeyMooreMachine, MooreMachine, minimize
from torchrl_a2.analysis.minimize import MAX_CLAUSES, WORK_LIMIT
from torchrl_a2.analysis.minimize.budget import check_work_limit
from torchrl_a2.core.progress import progress_of
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.modules import BalancedTernaryQuantizer
from torchrl_a2.modules.moore_net import MooreMachineNet, MooreMachineNetConfig

from .complete import complete_machine, minimize_complete
from .envs import EnvInterface, ExplainInputError, check_actions, policy_env, read_env, rollout_episodes
from .explanation import Explanation
from .finetune import TaskFinetuneConfig, finetune_on_task
from .fidelity import machine_fidelity, mean_return
from .imitate import ImitationConfig, imitate_policy
from .quantize import QuantizeConfig, QuantizedPolicySource, quantize_source
from .source import CodeSource, MachineNetSource

__all__ = ["explain", "ExplainConfig", "Explanation", "ImitationConfig", "imitate_policy", "CodeSource",
           "MachineNetSource", "QuantizeConfig", "TaskFinetuneConfig", "finetune_on_task", "QuantizedPolicySource", "complete_machine", "minimize_complete", "machine_fidelity", "ExplainInputError"]

ROUTES = ("machine_net", "quantize")


@dataclass(frozen=True)
class ExplainConfig:
    """What :func:`explain` records, trains and checks.

    Args:
        route: the code source: ``"machine_net"`` (a Moore machine network trained to imitate the
            policy) or ``"quantize"`` (the policy itself with OQ and HQ inserted, finetuned:
            :mod:`~torchrl_a2.explain.quantize`).
        episodes: episodes recorded for the machine (every episode count is rounded up to a
            multiple of the env's batch size: one episode a batch row).
        key_episodes, threshold: the key machine's studied episodes and attention threshold.
        fidelity_episodes: held-out episodes the machine runs alone on.
        seed: training rounds use ``seed + r``, the recording ``seed + 10_000``, fidelity ``seed + 20_000``
            (unless ``record_seed`` / ``fidelity_seed`` say otherwise).
        max_steps: the step cap of an episode.
        observation_digits: digits of the observation code (balanced ternary, fitted to the policy's rollouts).
        action_levels: levels per entry of a continuous (Box) action.
        net: the machine network's shape.
        imitation: DAgger's settings (its ``seed`` and ``max_steps`` are this config's).
        finetune: PPO on the env's reward after imitation (:mod:`~torchrl_a2.explain.finetune`; off
            by default, ``finetune.iterations > 0`` turns it on): the machine network's weights that
            return most on validation episodes are kept.
        quantize: the ``quantize`` route's settings (its HQ width and finetuning).
        max_states: the completion stops growing the machine here (then the recorded machine alone
            is minimized, and it falls back on the pairs the recording missed).
        restarts, target_agreement: imitation starts again from other initial weights, up to
            ``restarts`` times, until a training agrees with the policy on ``target_agreement`` of the steps.
        observation_key: the env's vector observation (default ``"observation"``).
        complete: complete the machine of a source with finite codes (else only what was recorded).
        minimize_time_limit, minimize_work_limit, minimize_max_clauses: the budgets of
            :func:`~torchrl_a2.analysis.minimize` for a machine that is not complete.
        record_seed, fidelity_seed: the recorded and the held-out episodes' seeds (default: above).
    """

    route: str = "machine_net"
    episodes: int = 200
    key_episodes: int = 20
    threshold: float = 0.85
    fidelity_episodes: int = 100
    seed: int = 0
    max_steps: int = 1000
    observation_digits: int = 8
    action_levels: int = 9
    net: MooreMachineNetConfig = field(default_factory=MooreMachineNetConfig)
    imitation: ImitationConfig = field(default_factory=ImitationConfig)
    finetune: TaskFinetuneConfig = field(default_factory=TaskFinetuneConfig)
    quantize: QuantizeConfig = field(default_factory=QuantizeConfig)
    max_states: int = 20_000
    observation_key: str | None = None
    restarts: int = 3
    target_agreement: float = 0.99
    complete: bool = True
    minimize_time_limit: float = 20.0
    minimize_work_limit: int | None = WORK_LIMIT
    minimize_max_clauses: int = MAX_CLAUSES
    record_seed: int | None = None
    fidelity_seed: int | None = None

    def __post_init__(self):
        if self.route not in ROUTES:
            raise ExplainInputError(f"route must be one of {ROUTES}, got {self.route!r}")
        for name in ("episodes", "key_episodes", "fidelity_episodes", "max_steps", "observation_digits",
                     "action_levels", "max_states", "restarts", "minimize_max_clauses"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ExplainInputError(f"{name} must be a positive int, got {v!r}")
        if self.key_episodes > self.episodes:
            raise ExplainInputError(f"key_episodes ({self.key_episodes}) must be at most episodes ({self.episodes})")
        if not 0 < self.threshold <= 1:
            raise ExplainInputError(f"threshold must be in (0, 1], got {self.threshold!r}")
        if not isinstance(self.complete, bool):
            raise ExplainInputError(f"complete must be true or false, got {self.complete!r}")
        if not float(self.minimize_time_limit) > 0:
            raise ExplainInputError(f"minimize_time_limit must be > 0 seconds, got {self.minimize_time_limit!r}")
        check_work_limit("minimize_work_limit", self.minimize_work_limit)

    @property
    def recording_seed(self) -> int:
        return self.seed + 10_000 if self.record_seed is None else self.record_seed

    @property
    def held_out_seed(self) -> int:
        return self.seed + 20_000 if self.fidelity_seed is None else self.fidelity_seed

    def to_dict(self) -> dict:
        return asdict(self)


def _check_policy(policy, env, iface: EnvInterface) -> bool:
    """Refuses a policy that does not write the env's action, or whose first action has another
    shape than the env's spec or is NaN (one reset and one policy call, before any rollout); True
    when it has a recurrent state."""
    out_keys = list(getattr(policy, "out_keys", []))
    if iface.action_key not in out_keys:
        raise ExplainInputError(f"the policy writes {out_keys}, not the env's action key {iface.action_key!r}")
    run_env = policy_env(env, policy)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = policy(run_env.reset()).get(iface.action_key)
    spec = env.full_action_spec[iface.action_key]
    want = spec.shape[len(env.batch_size):]
    got = action.shape[len(env.batch_size):]
    if got != want:
        raise ExplainInputError(f"the policy's {iface.action_key!r} has shape {list(got)} a step, the env's "
                                f"{type(spec).__name__} action spec {list(want)} ({iface.actions.kind} action)")
    check_actions(action, iface.action_key)
    return get_primers_from_module(policy, warn=False) is not None


def _round_to_batch(config: ExplainConfig, batch: int) -> ExplainConfig:
    """The config with its episode counts rounded up to multiples of the env's batch (each batch row
    is one episode): ``episodes=200`` on a 16-env batch records 208."""
    def up(n: int) -> int:
        return -(-n // batch) * batch

    imitation = replace(config.imitation, episodes_per_round=up(config.imitation.episodes_per_round))
    quantize = replace(config.quantize, episodes_per_round=up(config.quantize.episodes_per_round))
    return replace(config, episodes=up(config.episodes), fidelity_episodes=up(config.fidelity_episodes),
                   imitation=imitation, quantize=quantize)


def _fit_observation_code(policy, env, iface: EnvInterface, config: ExplainConfig) -> BalancedTernaryQuantizer:
    # the config's counts are multiples of the env's batch already (_round_to_batch)
    td = rollout_episodes(policy_env(env, policy), policy, config.imitation.episodes_per_round, config.seed,
                          config.max_steps)
    check_actions(td[iface.action_key][td["valid"]], iface.action_key)  # before the env's observations are blamed
    obs = td[iface.observation_key][td["valid"]].to(torch.float32)
    if not bool(torch.isfinite(obs).all()):
        raise ExplainInputError(f"the env's {iface.observation_key!r} holds NaN or infinite values")
    digits = min(config.observation_digits, BalancedTernaryQuantizer.max_digits * obs.shape[-1])
    return BalancedTernaryQuantizer.fit(obs, code_width=digits, role="observation")


def _validation_return(net, env, iface: EnvInterface, config: ExplainConfig) -> float:
    """The mean return of ``net`` alone on ``config.fidelity_episodes`` validation episodes."""
    return mean_return(net.policy(iface.observation_key, iface.action_key), env, config.fidelity_episodes,
                       config.seed + 30_000, config.max_steps)


def train_machine_net(policy, env, config: ExplainConfig | None = None, progress: bool = True):
    """A :class:`~torchrl_a2.modules.MooreMachineNet` imitating ``policy`` in ``env`` (DAgger), and the
    rounds' history. Up to ``config.restarts`` trainings from other initial weights (seeds
    ``seed + 1000 k``), stopping at the first that agrees with the policy on ``config.target_agreement``
    of a round's steps; the best is kept: the one that agreed most, or with ``imitation.keep="return"``
    the one whose net, alone, returned most on the same validation episodes (seed ``seed + 30_000``,
    disjoint from the recorded and the held-out ones). With ``finetune.iterations > 0`` it is then
    finetuned on the env's reward (PPO, collecting from ``seed + 40_000``, and from seeds 1000 apart after
    each validation). Deterministic for a seed; the global RNG is
    left as it was."""
    config = config if config is not None else ExplainConfig()
    iface = read_env(env, config.observation_key, config.action_levels)
    _check_policy(policy, env, iface)
    config = _round_to_batch(config, iface.batch)
    oq = _fit_observation_code(policy, env, iface, config)
    best = None
    for k in range(config.restarts):
        seed = config.seed + 1000 * k
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            net = MooreMachineNet(oq, iface.actions, config.net)
        imitation = replace(config.imitation, seed=seed, max_steps=config.max_steps)
        history = imitate_policy(net, policy, env, iface.observation_key, iface.action_key, imitation, progress)
        agreement = history[-1].get("agreement", history[-1].get("agreement_before", 0.0))
        score = agreement if config.imitation.keep == "agreement" else _validation_return(net, env, iface, config)
        history = [{"restart": k, **h} for h in history]
        if config.imitation.keep == "return":
            history.append({"restart": k, "validation_return": score})
        if best is None or score > best[0]:
            best = (score, net, history if best is None else best[2] + history)
        else:
            best = (best[0], best[1], best[2] + history)
        if agreement >= config.target_agreement:
            break
    net, history = best[1], best[2]
    if config.finetune.iterations:  # validated on the episodes keep="return" uses (seed + 30_000)
        tuned = finetune_on_task(net, env, iface.observation_key, iface.action_key, config.finetune,
                                 config.seed + 40_000, config.max_steps, progress, validation_seed=config.seed + 30_000)
        history = history + [{"finetune": True, **h} for h in tuned]
    return net.eval(), history


def _minimized(mmn: MooreMachine, source: CodeSource, config: ExplainConfig, timing: dict, progress: bool = False):
    """``mmn`` completed by asking ``source`` (where its codes are finite) and minimized; the completion record."""
    t = time.perf_counter()
    completion = {"complete": False, "finite_codes": bool(source.finite), "recorded_states": int(mmn.n_states)}
    completed = None
    if source.finite and config.complete:
        completed, completion = complete_machine(mmn, source, config.max_states, progress=progress)
        completion["finite_codes"] = True
    timing["complete_s"] = time.perf_counter() - t
    t = time.perf_counter()
    if completed is not None and completion["complete"]:
        reduced = minimize_complete(completed)
    else:  # past max_states the recorded machine alone (asking further would not end)
        reduced = minimize(mmn, time_limit=config.minimize_time_limit, work_limit=config.minimize_work_limit,
                           max_clauses=config.minimize_max_clauses, progress=progress)
    timing["minimize_s"] = time.perf_counter() - t
    return reduced, completion


def extract_path(source: CodeSource, where, config: ExplainConfig, records=None, progress: bool = False) -> dict:
    """The one extraction path over ``source`` (see the module's docstring) up to the key machine:
    the recording, the recorded machine, the minimized machine (verified on every recorded step),
    its completion record, the key machine and the timing. ``records``: where a streaming source
    writes its codes."""
    timing = {}
    t = time.perf_counter()
    with progress_of("record", progress):
        codes, rollout = source.record(where, config.episodes, config.recording_seed, config.max_steps, path=records)
    timing["record_s"] = time.perf_counter() - t
    t = time.perf_counter()
    mmn = MooreMachine.from_rollouts(codes, on_conflict=source.on_conflict)
    timing["build_s"] = time.perf_counter() - t
    reduced, completion = _minimized(mmn, source, config, timing, progress)
    verification = reduced.verify(codes)  # the machine replays every recorded step
    key = KeyMooreMachine.from_machine(reduced, episodes=config.key_episodes, threshold=config.threshold)
    return {"codes": codes, "rollout": rollout, "recorded": mmn, "reduced": reduced, "verification": verification,
            "completion": completion, "key": key, "timing": timing}


def _machine_net_source(policy, env, config: ExplainConfig, machine_net, progress, timing: dict):
    """The ``machine_net`` route's source: ``machine_net``, or one trained to imitate ``policy``."""
    iface = read_env(env, config.observation_key, config.action_levels)
    _check_policy(policy, env, iface)
    history = []
    t = time.perf_counter()
    if machine_net is None:
        machine_net, history = train_machine_net(policy, env, config, progress)
    timing["imitate_s"] = time.perf_counter() - t
    return MachineNetSource(machine_net, iface.observation_key, iface.action_key), history


def _quantize_source(policy, env, config: ExplainConfig, progress, timing: dict):
    """The ``quantize`` route's source: ``policy`` with OQ and HQ inserted, finetuned."""
    if isinstance(env, PlatformConfig):
        raise ExplainInputError("the quantize route explains a TorchRL policy in a TorchRL env; the platform's "
                                "quantized DOB-net comes as its own source (torchrl_a2.explain.platform)")
    iface = read_env(env, config.observation_key, config.action_levels)
    _check_policy(policy, env, iface)
    config = _round_to_batch(config, iface.batch)
    t = time.perf_counter()
    source, history = quantize_source(policy, env, iface, config.observation_digits, config.quantize, config.seed,
                                      config.max_steps, progress)
    timing["finetune_s"] = time.perf_counter() - t
    return source, history


def explain(policy, env, config: ExplainConfig | None = None, *, machine_net: MooreMachineNet | None = None,
            source: CodeSource | None = None, records=None, progress: bool = True) -> Explanation:
    """Explains ``policy`` (any TorchRL policy writing ``env``'s action; recurrent through a primer,
    e.g. a ``GRUModule`` or ``LSTMModule``) in ``env`` (any TorchRL env with a vector observation
    and a one-hot, categorical or bounded Box action, or a :class:`~torchrl_a2.envs.PlatformConfig`
    for the platform's fixed-seed episodes): see the module's docstring.

    ``machine_net``: an already trained machine network to explain the policy with (else one is
    trained, :func:`train_machine_net`). ``source``: a ready code source instead (a net whose codes
    are its own, :mod:`~torchrl_a2.explain.platform`); ``records``: where it may stream its codes.
    The same policy, env seed, config and torch version on the same CPU type give the same
    machine, bit for bit.
    """
    requested = config = config if config is not None else ExplainConfig()
    platform = isinstance(env, PlatformConfig)
    if not platform:
        config = _round_to_batch(config, read_env(env, config.observation_key, config.action_levels).batch)
    timing, history = {}, []
    bar = tqdm(total=4, desc="explain", disable=not progress, unit="step")
    if source is None and config.route == "quantize":
        if machine_net is not None:
            raise ExplainInputError("machine_net= is the machine_net route's; the quantize route quantizes the policy")
        bar.set_postfix_str("quantize and finetune")
        source, history = _quantize_source(policy, env, requested, progress, timing)
    elif source is None:
        bar.set_postfix_str("imitate" if machine_net is None else "check the machine network")
        source, history = _machine_net_source(policy, env, requested, machine_net, progress, timing)
    recurrent = get_primers_from_module(policy, warn=False) is not None
    bar.update()
    bar.set_postfix_str("record, complete, minimize")
    path = extract_path(source, env, config, records, progress)
    timing.update(path["timing"])
    bar.update()
    bar.set_postfix_str("fidelity")
    t = time.perf_counter()
    with progress_of("fidelity", progress):
        fidelity = source.fidelity(path["reduced"], policy, env, config.fidelity_episodes, config.held_out_seed,
                                   config.max_steps)
    held_out = fidelity.pop("rollout", None)
    timing["fidelity_s"] = time.perf_counter() - t
    bar.update(2)
    bar.close()
    summary = _summary(config, env, policy, source, path, recurrent, history, timing)
    summary["config"] = _jsonable(requested.to_dict())  # as asked (the counts used are in the summary)
    worked = {"records": (path["codes"], path["rollout"]), "recorded": path["recorded"],
              "verification": path["verification"], "held_out": held_out}
    return Explanation(source, path["reduced"], path["key"], summary, fidelity, worked)


def _summary(config, env, policy, source, path, recurrent, history, timing) -> dict:
    from torchrl_a2.analysis import analyse_cycles

    from .extraction import recorded_steps, tree_warning

    mmn, reduced, key = path["recorded"], path["reduced"], path["key"]
    steps = recorded_steps(mmn)
    warning = tree_warning(int(mmn.n_states), steps, int(reduced.n_states))
    actions = int(np.unique(reduced.group_action).size)
    warnings = [w for w in (warning, _memoryless_warning(recurrent, int(reduced.n_states), actions)) if w]
    cycles = analyse_cycles(key)
    tuned = ", then finetuned on the env's reward (PPO)" if any(h.get("finetune") for h in history) else ""
    note = getattr(source, "note", None) or (
        f"a Moore machine network trained by DAgger to imitate the policy{tuned}; its codes are its own" if history
        else "a Moore machine network given to explain the policy; its codes are its own")
    where = "the platform's fixed-seed episodes" if isinstance(env, PlatformConfig) else type(env).__name__
    return {
        "policy": type(policy).__name__, "env": where, "route": source.route, "route_note": note, "source": source.label,
        "memoryless": not recurrent, "actions_emitted": actions, "recorded_episodes": config.episodes,
        "threshold": config.threshold,
        "fidelity_episodes": config.fidelity_episodes,
        "key_episodes": config.key_episodes, "cyclic_episodes": int(cycles.n_cyclic),
        "sizes": {"recorded_steps": steps, "raw_states": int(mmn.n_states), "raw_observations": int(mmn.n_observations),
                  "reduced_states": int(reduced.n_states), "state_lower_bound": int(reduced.lower_bound),
                  "proven_minimal": bool(reduced.proven_minimal), "observation_groups": int(reduced.n_observations),
                  "key_states": len(key.key_states), "verified": bool(path["verification"].ok)},
        "completion": path["completion"], "imitation": history, "timing": timing,
        "warnings": warnings, "config": _jsonable(config.to_dict()),
    }


def _memoryless_warning(recurrent: bool, states: int, actions: int) -> str | None:
    # a memoryless policy's exact machine has one state per action it emits: more states are a
    # memory the machine network learned and the policy has not
    if recurrent or states <= actions:
        return None
    return (f"the policy has no recurrent state, yet its machine has {states} states for {actions} actions: the "
            "machine network imitates it with a memory it does not have (train it longer: more imitation rounds "
            "or updates)")


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d
