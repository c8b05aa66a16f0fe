"""Explain any recurrent TorchRL policy: ``explain(policy, env) -> Explanation``, over one extraction path.

The path: a code source is made for the policy (the ``machine_net`` route trains a
:class:`~torchrl_a2.modules.MooreMachineNet` to imitate it by DAgger), its codes are recorded in the
env, the Moore machine is built, completed by querying the source on every (reachable state, recorded
code) pair, minimized (exactly, by partition refinement, when complete), reduced to its key machine
and cycles, and run ALONE in the env on held-out episodes beside the policy.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import torch
from torchrl.modules.utils import get_primers_from_module
from tqdm.auto import tqdm

from torchrl_a2.analysis import KeyMooreMachine, MooreMachine, minimize
from torchrl_a2.modules import BalancedTernaryQuantizer
from torchrl_a2.modules.moore_net import MooreMachineNet, MooreMachineNetConfig

from .complete import complete_machine, minimize_complete
from .envs import EnvInterface, ExplainInputError, policy_env, read_env, rollout_episodes
from .explanation import Explanation
from .fidelity import machine_fidelity
from .imitate import ImitationConfig, imitate_policy
from .source import CodeSource, MachineNetSource

__all__ = ["explain", "ExplainConfig", "Explanation", "ImitationConfig", "imitate_policy", "CodeSource",
           "MachineNetSource", "complete_machine", "minimize_complete", "machine_fidelity", "ExplainInputError"]

ROUTES = ("machine_net",)


@dataclass(frozen=True)
class ExplainConfig:
    """What :func:`explain` records, trains and checks.

    Args:
        route: the code source (``"machine_net"``).
        episodes: episodes recorded for the machine (every episode count is rounded up to a
            multiple of the env's batch size: one episode a batch row).
        key_episodes, threshold: the key machine's studied episodes and attention threshold.
        fidelity_episodes: held-out episodes the machine runs alone on.
        seed: training rounds use ``seed + r``, the recording ``seed + 10_000``, fidelity ``seed + 20_000``.
        max_steps: the step cap of an episode.
        observation_digits: digits of the observation code (balanced ternary, fitted to the policy's rollouts).
        action_levels: levels per entry of a continuous (Box) action.
        net: the machine network's shape.
        imitation: DAgger's settings (its ``seed`` and ``max_steps`` are this config's).
        max_states: the completion stops growing the machine here (then it is minimized as a partial one).
        restarts, target_agreement: imitation starts again from other initial weights, up to
            ``restarts`` times, until a training agrees with the policy on ``target_agreement`` of the steps.
        observation_key: the env's vector observation (default ``"observation"``).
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
    max_states: int = 20_000
    observation_key: str | None = None
    restarts: int = 3
    target_agreement: float = 0.99

    def __post_init__(self):
        if self.route not in ROUTES:
            raise ExplainInputError(f"route must be one of {ROUTES}, got {self.route!r}")
        for name in ("episodes", "key_episodes", "fidelity_episodes", "max_steps", "observation_digits",
                     "action_levels", "max_states", "restarts"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ExplainInputError(f"{name} must be a positive int, got {v!r}")
        if self.key_episodes > self.episodes:
            raise ExplainInputError(f"key_episodes ({self.key_episodes}) must be at most episodes ({self.episodes})")
        if not 0 < self.threshold <= 1:
            raise ExplainInputError(f"threshold must be in (0, 1], got {self.threshold!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _check_policy(policy, iface: EnvInterface) -> bool:
    """Refuses a policy that does not write the env's action; True when it has a recurrent state."""
    out_keys = list(getattr(policy, "out_keys", []))
    if iface.action_key not in out_keys:
        raise ExplainInputError(f"the policy writes {out_keys}, not the env's action key {iface.action_key!r}")
    return get_primers_from_module(policy, warn=False) is not None


def _round_to_batch(config: ExplainConfig, batch: int) -> ExplainConfig:
    """The config with its episode counts rounded up to multiples of the env's batch (each batch row
    is one episode): ``episodes=200`` on a 16-env batch records 208."""
    def up(n: int) -> int:
        return -(-n // batch) * batch

    imitation = replace(config.imitation, episodes_per_round=up(config.imitation.episodes_per_round))
    return replace(config, episodes=up(config.episodes), fidelity_episodes=up(config.fidelity_episodes),
                   imitation=imitation)


def _fit_observation_code(policy, env, iface: EnvInterface, config: ExplainConfig) -> BalancedTernaryQuantizer:
    # the config's counts are multiples of the env's batch already (_round_to_batch)
    td = rollout_episodes(policy_env(env, policy), policy, config.imitation.episodes_per_round, config.seed,
                          config.max_steps)
    obs = td[iface.observation_key][td["valid"]].to(torch.float32)
    if not bool(torch.isfinite(obs).all()):
        raise ExplainInputError(f"the env's {iface.observation_key!r} holds NaN or infinite values")
    digits = min(config.observation_digits, BalancedTernaryQuantizer.max_digits * obs.shape[-1])
    return BalancedTernaryQuantizer.fit(obs, code_width=digits, role="observation")


def train_machine_net(policy, env, config: ExplainConfig | None = None, progress: bool = True):
    """A :class:`~torchrl_a2.modules.MooreMachineNet` imitating ``policy`` in ``env`` (DAgger), and the
    rounds' history. Up to ``config.restarts`` trainings from other initial weights (seeds
    ``seed + 1000 k``), stopping at the first that agrees with the policy on ``config.target_agreement``
    of a round's steps; the best is kept. Deterministic for a seed; the global RNG is left as it was."""
    config = config if config is not None else ExplainConfig()
    iface = read_env(env, config.observation_key, config.action_levels)
    _check_policy(policy, iface)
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
        history = [{"restart": k, **h} for h in history]
        if best is None or agreement > best[0]:
            best = (agreement, net, history if best is None else best[2] + history)
        else:
            best = (best[0], best[1], best[2] + history)
        if agreement >= config.target_agreement:
            break
    return best[1].eval(), best[2]


def _machine(source: CodeSource, env, iface: EnvInterface, config: ExplainConfig, timing: dict):
    t = time.perf_counter()
    codes, rollout = source.record(env, config.episodes, config.seed + 10_000, config.max_steps)
    codes["action"] = rollout[iface.action_key].to(torch.float32).reshape(*codes.shape, -1)
    mmn = MooreMachine.from_rollouts(codes)
    timing["record_s"] = time.perf_counter() - t
    t = time.perf_counter()
    completed, completion = complete_machine(mmn, source, config.max_states)
    timing["complete_s"] = time.perf_counter() - t
    t = time.perf_counter()
    reduced = minimize_complete(completed) if completion["complete"] else minimize(completed)
    timing["minimize_s"] = time.perf_counter() - t
    return mmn, reduced, completion


def explain(policy, env, config: ExplainConfig | None = None, *, machine_net: MooreMachineNet | None = None,
            progress: bool = True) -> Explanation:
    """Explains ``policy`` (any TorchRL policy writing ``env``'s action; recurrent through a primer,
    e.g. a ``GRUModule`` or ``LSTMModule``) in ``env`` (any TorchRL env with a vector observation
    and a one-hot, categorical or bounded Box action): see the module's docstring.

    ``machine_net``: an already trained machine network to explain the policy with (else one is
    trained, :func:`train_machine_net`). The same policy, env seed, config and torch version on the
    same CPU type give the same machine, bit for bit.
    """
    config = config if config is not None else ExplainConfig()
    iface = read_env(env, config.observation_key, config.action_levels)
    recurrent = _check_policy(policy, iface)
    requested, config = config, _round_to_batch(config, iface.batch)
    timing, history = {}, []
    bar = tqdm(total=4, desc="explain", disable=not progress, unit="step")
    t = time.perf_counter()
    if machine_net is None:
        bar.set_postfix_str("imitate")
        machine_net, history = train_machine_net(policy, env, requested, progress)
    timing["imitate_s"] = time.perf_counter() - t
    bar.update()
    source = MachineNetSource(machine_net, iface.observation_key, iface.action_key)
    bar.set_postfix_str("record, complete, minimize")
    mmn, reduced, completion = _machine(source, env, iface, config, timing)
    bar.update()
    key = KeyMooreMachine.from_machine(reduced, episodes=config.key_episodes, threshold=config.threshold)
    bar.update()
    bar.set_postfix_str("fidelity")
    t = time.perf_counter()
    fidelity = machine_fidelity(Explanation(source, reduced, key, {}, {}).machine_policy(), policy, env,
                                iface.actions, iface.action_key, config.fidelity_episodes, config.seed + 20_000,
                                config.max_steps)
    timing["fidelity_s"] = time.perf_counter() - t
    bar.update()
    bar.close()
    summary = _summary(config, env, policy, mmn, reduced, key, completion, recurrent, history, timing)
    summary["config"] = _jsonable(requested.to_dict())  # as asked (the counts used are in the summary)
    return Explanation(source, reduced, key, summary, fidelity)


def _summary(config, env, policy, mmn, reduced, key, completion, recurrent, history, timing) -> dict:
    from torchrl_a2.analysis import analyse_cycles
    from torchrl_a2.explain.extraction import recorded_steps, tree_warning

    steps = recorded_steps(mmn)
    warning = tree_warning(int(mmn.n_states), steps, int(reduced.n_states))
    cycles = analyse_cycles(key)
    return {
        "policy": type(policy).__name__, "env": type(env).__name__, "route": config.route,
        "route_note": "a Moore machine network trained by DAgger to imitate the policy; its codes are its own",
        "memoryless": not recurrent, "recorded_episodes": config.episodes, "threshold": config.threshold,
        "fidelity_episodes": config.fidelity_episodes,
        "key_episodes": config.key_episodes, "cyclic_episodes": int(cycles.n_cyclic),
        "sizes": {"recorded_steps": steps, "raw_states": int(mmn.n_states), "raw_observations": int(mmn.n_observations),
                  "reduced_states": int(reduced.n_states), "state_lower_bound": int(reduced.lower_bound),
                  "proven_minimal": bool(reduced.proven_minimal), "observation_groups": int(reduced.n_observations),
                  "key_states": len(key.key_states)},
        "completion": completion, "imitation": history, "timing": timing,
        "warnings": [warning] if warning else [], "config": _jsonable(config.to_dict()),
    }


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d
