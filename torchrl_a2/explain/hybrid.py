"""A hybrid controller whose switching IS an extracted Moore machine, and the checks that say so.

A :class:`~torchrl_a2.modules.HybridMooreNet`'s codes are its own, so its Moore machine is read off
its axis-episodes (each episode's x, y and z axes are three runs of one machine), completed by
asking the net every (reachable state, recorded code) pair and minimized exactly
(:func:`~torchrl_a2.explain.complete_machine`). :class:`MachineHybridController` then runs that
machine, alone, as the controller's discrete part: at each step and axis it reads the observation
code of ``[q, v, d_hat]`` (the observer's estimate from the velocity change and the applied
action), moves to its next state and emits the mode; the mode's law acts (``-bound``, the net's
affine law, ``+bound``). The network is never asked at run time.

:func:`hybrid_fidelity` measures it on held-out episodes through the TorchRL env, as
:func:`~torchrl_a2.evaluation.evaluate` runs every policy: R beside the net's, agreement of its
modes with the net's run alongside on the same observations and applied actions, fallback, and
agreement with the DOB-net's regime (saturated low / linear / saturated high) on the hybrid's loop
and on the DOB-net's own rollouts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from torchrl_a2.explain.machine_policy import MachinePolicy
from torchrl_a2.analysis.reduced import ReducedMooreMachine
from torchrl_a2.controllers.hybrid import AXIS_MODES, axis_modes
from torchrl_a2.modules.hybrid_machine import HybridMooreNet
from torchrl_a2.modules.quantization import ternary_round
from torchrl_a2.keys import ACTION_CODE

from .source import CodeSource, per_distinct_row

__all__ = ["HybridMachineSource", "MachineHybridController", "hybrid_fidelity", "replay_modes", "share_ci",
           "HybridExtractConfig", "extract_hybrid_machine", "extraction_record", "axis_key_machines", "mode_diagram",
           "run_machine_hybrid"]


#: How the report names the net.
NET_LABEL = "per-axis hybrid Moore machine network (HybridMooreNet)"


class HybridMachineSource(CodeSource):
    """A :class:`~torchrl_a2.modules.HybridMooreNet` as a finite-code source: its axis-episodes are
    recorded (:func:`~torchrl_a2.explain.platform.record_axis_codes`), a state's next state on a code
    is the net's transition (the initial state is the zero state, flagged by its extra unit), its
    action code the next state's mode - 1; its machine runs alone as :class:`MachineHybridController`.

    ``dobnet``: the DOB-net whose regime the modes are checked against (:meth:`fidelity` needs it).
    """

    finite = True
    route = "machine_net"
    label = NET_LABEL
    key_title = f"KMMN of the {NET_LABEL} (x axis)"  # the key machine studies the x axes
    note = "the hybrid Moore machine network's own codes: one machine per axis, whose modes switch the controller"
    action_code_space = 3

    def __init__(self, net: HybridMooreNet, dobnet=None):
        self.net, self.dobnet = net.eval(), dobnet


    @property
    def policy(self):
        return self.net.policy

    def record(self, where, episodes: int, seed: int, max_steps: int, path=None):
        from .platform import record_axis_codes
        return record_axis_codes(self.net, episodes, seed, where)

    def machine_policy(self, reduced) -> "MachineHybridController":
        return MachineHybridController(reduced, self.net)

    def fidelity(self, reduced, policy, where, episodes: int, seed: int, max_steps: int) -> dict:
        """:func:`hybrid_fidelity` (with the held-out ``rollout``), and the names every source's record has."""
        if self.dobnet is None:
            raise ValueError("HybridMachineSource.fidelity checks the modes against a DOB-net's regime: pass dobnet=")
        f = hybrid_fidelity(self.machine_policy(reduced), self.net, self.dobnet, episodes, seed, where)
        rollout = f.pop("rollout")
        ratio = f["reward"] / f["net_reward"] if f["net_reward"] else float("nan")
        return {"episodes": episodes, "seed": seed, "agreement": f["net_agreement"]["share"],
                "agreement_ci95": f["net_agreement"]["ci95"], "fallback": f["fallback"]["share"],
                "machine_return": f["reward"], "policy_return": f["net_reward"], "return_ratio": ratio,
                "R": f["R"], "policy_R": f["net_R"], "hybrid": f, "rollout": rollout}

    def policy_row(self, fidelity: dict) -> dict:
        """The report's ``machine_policy`` entry."""
        f = fidelity["hybrid"]
        return {"episodes": f["episodes"], "R": f["R"], "reward": f["reward"], "network_R": f["net_R"],
                "network_reward": f.get("net_reward", float("nan")), "action_agreement": f["net_agreement"]["share"],
                "fallback_fraction": f["fallback"]["share"], "fallback": "recorded"}

    def describe(self, code) -> str:
        z = self.net.oq.decode(torch.as_tensor(code, dtype=torch.float32)).reshape(-1) * self.net.scale.detach()
        return f"q={z[0]:.3g} m, v={z[1]:.3g} m/s, d_hat={z[2]:.3g} N"

    def save(self, path) -> None:
        from torchrl_a2.modules import save_hybrid_machine
        save_hybrid_machine(path, self.net)

    def run_summary(self, explanation) -> dict:
        from .platform import code_counts

        data, rollout = explanation.records
        codes = code_counts(data, rollout)
        return {"net": NET_LABEL, "per_axis": True, "axis_episodes": int(data.shape[0]),
                "distinct_codes": {k: v["per_axis"] for k, v in codes.items()},
                "distinct_codes_joint": {k: v["joint"] for k, v in codes.items()}, "device": "cpu"}

    def write_run_extras(self, explanation, out: Path, cfg, platform) -> dict:
        """``reduced.json`` (the hybrid stage reads it), the y and z key machines, the readable mode
        diagram; the summary's ``hybrid_machine`` entry."""
        if not (out / "reduced.json").exists():  # the run writer's, unless the recording was too large for JSON
            explanation.reduced.to_json(out / "reduced.json")
        ext = extraction_record(explanation, cfg.episodes, cfg.key_episodes, cfg.threshold)
        for name, k in zip("yz", ext["key_machines"][1:]):
            k.to_json(out / f"kmmn_{name}.json")
        diagram, cycle, check = mode_diagram(self.net, ext, platform.dt)
        figure = _draw_modes(diagram, cycle, out, "Modes of the per-axis hybrid machine")
        return {"hybrid_machine": {
            "fidelity": explanation.fidelity["hybrid"], "completion": ext["completion"], "timing": ext["timing"],
            "key_states_per_axis": [len(k.key_states) for k in ext["key_machines"]],
            "paper_cyclic_per_axis": [int(c.n_recurrent) for c in ext["cycles"]],
            "strict_cyclic_per_axis": [int(c.n_cyclic) for c in ext["cycles"]],
            "mode_diagram": {"figure": figure, "nodes": len(diagram.nodes), "coverage": diagram.coverage,
                             "cycle": cycle, "caption": diagram.caption(cycle), "held_out": check,
                             "guards_read": list(GUARD_FEATURES)},
            "law": [float(x) for x in self.net.law.detach()]}}

    def query(self, states: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = torch.as_tensor(states, dtype=torch.float32)[:, :-1]
        c = torch.as_tensor(codes, dtype=torch.float32)
        n, m = len(s), len(c)
        with torch.no_grad():
            decoded = self.net.oq.decode(c)
            nxt = ternary_round(torch.tanh(self.net.transition(torch.cat(
                [decoded.unsqueeze(0).expand(n, m, -1), s.unsqueeze(1).expand(n, m, -1)], -1))))
            mode = per_distinct_row(self.net.mode_index, nxt)
        return nxt.numpy().astype(np.int8), (mode - 1).unsqueeze(-1).numpy().astype(np.int8)


def _axis_machine(net: HybridMooreNet, machine: ReducedMooreMachine) -> MachinePolicy:
    """``machine`` run on axis rows: it reads ``[q, v, d_hat]`` ``[N, 3]`` and writes the mode index ``[N, 1]``."""
    scale = net.scale.detach().clone()

    def encode(z):
        return net.oq.encode(z / scale)

    def decode_observation(code):
        return net.oq.decode(torch.as_tensor(code, dtype=torch.float32)) * scale

    def decode_action(code):
        return torch.as_tensor(code, dtype=torch.float32) + 1
    return MachinePolicy(machine, encode, decode_action, observation_decoder=decode_observation, observation_width=3)


class MachineHybridController(TensorDictModuleBase):
    """A per-axis hybrid controller: an extracted Moore machine chooses each axis's mode, a law acts.

    Reads ``observation`` ``[*B, 6]``, ``prev_action`` ``[*B, 3]`` (the applied action),
    ``step_count`` and its carried state; writes ``action``, ``mode`` ``[*B, 3]`` (0 saturated low,
    1 linear, 2 saturated high), ``machine_fallback`` ``[*B, 3]`` and the next carried state. Declare
    the state with :meth:`make_tensordict_primer` (:func:`~torchrl_a2.evaluation.evaluate` does).

    Args:
        machine: the reduced machine of ``net``'s axis-episodes (its action codes are modes - 1).
        net: the network it was extracted from: only its observer, observation code and law are
            used (the features, the code, the linear mode's 5 numbers), never its transition.

    Examples:
        >>> from torchrl_a2.analysis import MooreMachine, minimize
        >>> from torchrl_a2.modules import BalancedTernaryQuantizer, HybridMooreNet, HybridMooreNetConfig
        >>> from torchrl_a2.explain.platform import record_axis_codes
        >>> from torchrl_a2.envs import PlatformConfig
        >>> from torchrl_a2.evaluation import evaluate
        >>> oq = BalancedTernaryQuantizer.fit(torch.randn(500, 3), code_width=4, role="observation")
        >>> net = HybridMooreNet(oq, torch.ones(3), torch.tensor([-1.0, -2.0, -1.0, 0.0, 0.0]),
        ...                      HybridMooreNetConfig(state_units=2, cells=(8,), mode_cells=(4,)))
        >>> platform = PlatformConfig(max_steps=20)
        >>> records, _ = record_axis_codes(net, episodes=4, seed=0, platform=platform)
        >>> ctrl = MachineHybridController(minimize(MooreMachine.from_rollouts(records)), net)
        >>> td = evaluate(ctrl, platform, episodes=4, seed=0, return_trajectories=True).rollout
        >>> td["mode"].shape, td["machine_fallback"].dtype
        (torch.Size([4, 20, 3]), torch.bool)
    """

    state_keys = (("machine_hybrid", "velocity"), ("machine_hybrid", "estimate"), ("machine_hybrid", "group"))

    def __init__(self, machine: ReducedMooreMachine, net: HybridMooreNet):
        super().__init__()
        self.net = net.eval()
        self.machine = _axis_machine(net, machine)
        self.bound = float(net.config.bound)
        self.in_keys = ["observation", "prev_action", "step_count", *self.state_keys]
        self.out_keys = ["action", "mode", "machine_fallback", *(("next", *k) for k in self.state_keys)]

    def _check(self, obs: torch.Tensor, prev: torch.Tensor) -> None:
        if obs.shape[-1:] != (6,) or prev.shape[-1:] != (3,) or obs.shape[:-1] != prev.shape[:-1]:
            raise ValueError(f"MachineHybridController reads 'observation' [..., 6] and 'prev_action' [..., 3], got "
                             f"{list(obs.shape)} and {list(prev.shape)}")
        for key, value in (("observation", obs), ("prev_action", prev)):
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"MachineHybridController: {key!r} of shape {list(value.shape)} holds NaN or "
                                 "infinite values")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, prev = tensordict.get("observation"), tensordict.get("prev_action")
        self._check(obs, prev)
        batch = obs.shape[:-1]
        flat_obs, flat_prev = obs.reshape(-1, 6).float(), prev.reshape(-1, 3).float()
        b = flat_obs.shape[0]
        step = tensordict.get("step_count", None)
        steps = torch.zeros(b, dtype=torch.long) if step is None else step.reshape(-1).long().clamp(max=2)
        v_prev, est_prev, group = (tensordict.get(k, None) for k in self.state_keys)
        carried = None if v_prev is None else (v_prev.reshape(-1, 3), est_prev.reshape(-1, 3), steps)
        with torch.no_grad():
            z, observer = self.net.features(flat_obs, flat_prev, carried)
            rows = TensorDict(observation=z[..., :3].reshape(b * 3, 3),
                              is_init=(steps == 0).repeat_interleave(3).reshape(b * 3, 1), batch_size=[b * 3])
            if group is not None:
                rows["machine_state"] = group.reshape(b * 3).long()
            rows = self.machine(rows)
            mode = rows["action"].reshape(b, 3).round().long().clamp(0, 2)
            linear = self.net.linear_action(z)
        full = torch.full_like(linear, self.bound)
        action = torch.where(mode == 2, full, torch.where(mode == 0, -full, linear))
        tensordict.set("action", action.reshape(*batch, 3))
        tensordict.set("mode", mode.reshape(*batch, 3))
        tensordict.set("machine_fallback", rows["machine_fallback"].reshape(*batch, 3))
        for key, value in zip(self.state_keys, (observer[0], observer[1], rows["next", "machine_state"])):
            tensordict.set(("next", *key), value.reshape(*batch, 3))
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer declaring the observer's memory and the machine's per-axis group."""
        spec = {self.state_keys[0]: Unbounded(shape=(3,)), self.state_keys[1]: Unbounded(shape=(3,)),
                self.state_keys[2]: Unbounded(shape=(3,), dtype=torch.int64)}
        return TensorDictPrimer(Composite(spec), reset_key="_reset", expand_specs=True)


def replay_modes(step_fn, observation: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
    """The modes ``[E, T, 3]`` that ``step_fn(observation [E, 6], prev_action [E, 3], state) -> (mode, state)``
    gives on a recorded loop's observations and applied actions (``[E, T, ...]``), step by step."""
    state, modes = None, []
    with torch.no_grad():
        for t in range(observation.shape[1]):
            mode, state = step_fn(observation[:, t].float(), prev_action[:, t].float(), state)
            modes.append(mode)
    return torch.stack(modes, 1)


def _net_modes(net: HybridMooreNet):
    def step(observation, prev_action, state):
        _, state, codes = net.step(observation, prev_action, state)
        return (codes[ACTION_CODE][..., 0] + 1).long(), state
    return step


def _dobnet_regimes(dobnet, bound: float):
    def step(observation, prev_action, state):
        features, state = dobnet.observe_sequence(observation.unsqueeze(1), prev_action.unsqueeze(1), state)
        return axis_modes(dobnet.act(features[:, 0]).clamp(-bound, bound), bound), state
    return step


def _controller_modes(ctrl: MachineHybridController):
    def step(observation, prev_action, state):
        td = TensorDict(observation=observation, prev_action=prev_action, batch_size=[observation.shape[0]])
        t = 0 if state is None else state[1]
        td["step_count"] = torch.full((observation.shape[0], 1), t, dtype=torch.long)
        if state is not None:
            td.update(state[0])
        out = ctrl(td)
        carried = TensorDict({k: out["next", *k] for k in ctrl.state_keys}, batch_size=td.batch_size)
        return out["mode"], (carried, t + 1)
    return step


def share_ci(hits: torch.Tensor) -> dict:
    """Share of true entries of ``hits [E, ...]`` with a 95% normal interval over its episodes."""
    per_episode = hits.reshape(hits.shape[0], -1).double().mean(1)
    mean, n = float(per_episode.mean()), per_episode.numel()
    half = 1.96 * float(per_episode.std()) / math.sqrt(n) if n > 1 else float("nan")
    return {"share": mean, "ci95": [mean - half, mean + half], "episodes": n}


def hybrid_fidelity(ctrl: MachineHybridController, net: HybridMooreNet, dobnet, episodes: int, seed: int,
                    platform=None) -> dict:
    """The controller on ``episodes`` held-out episodes of ``seed`` (through the TorchRL env), beside
    the net and the DOB-net on the same episodes: R, agreement with the net's modes (the net run
    alongside on the hybrid's observations and applied actions), fallback, and agreement with the
    DOB-net's regime on the hybrid's loop and on the DOB-net's own rollouts (``rollout``: the hybrid's
    ``[E, T]`` rollout)."""
    from torchrl_a2.evaluation import evaluate

    runs = {name: evaluate(policy, platform, episodes=episodes, seed=seed, return_trajectories=True)
            for name, policy in (("hybrid", ctrl), ("net", net.policy), ("dobnet", dobnet.policy))}
    td, dob = runs["hybrid"].rollout, runs["dobnet"].rollout
    modes = td["mode"]
    agree_net = replay_modes(_net_modes(net), td["observation"], td["prev_action"]) == modes
    regime_on_hybrid = replay_modes(_dobnet_regimes(dobnet, ctrl.bound), td["observation"], td["prev_action"]) == modes
    dob_regime = axis_modes(dob["action"].clamp(-ctrl.bound, ctrl.bound), ctrl.bound)
    regime_on_dobnet = replay_modes(_controller_modes(ctrl), dob["observation"], dob["prev_action"]) == dob_regime
    r = {name: float(run.regulation_error.mean()) for name, run in runs.items()}
    return {"rollout": td, "episodes": episodes, "seed": seed, "R": r["hybrid"], "net_R": r["net"], "dobnet_R": r["dobnet"],
            "reward": float(runs["hybrid"].reward.mean()), "net_reward": float(runs["net"].reward.mean()),
            "net_agreement": share_ci(agree_net),
            "fallback": share_ci(td["machine_fallback"]),
            "regime_agreement_on_hybrid_loop": share_ci(regime_on_hybrid),
            "regime_agreement_on_dobnet_rollouts": share_ci(regime_on_dobnet),
            "mode_shares": [float((modes == k).double().mean()) for k in range(3)]}


@dataclass(frozen=True)
class HybridExtractConfig:
    """What :func:`extract_hybrid_machine` records and checks.

    Args:
        episodes: recorded episodes (three axis-episodes each) of ``seed``.
        key_episodes, threshold: the key machine's studied episodes (per axis) and attention threshold.
        fidelity_episodes: held-out episodes (of ``seed + 1``) the controller runs on, beside the net
            and the DOB-net.
        max_states: the completion stops growing the machine here (the recorded machine is then
            minimized alone).
    """

    episodes: int = 400
    seed: int = 30_000
    key_episodes: int = 20
    threshold: float = 0.85
    fidelity_episodes: int = 200
    max_states: int = 20_000

    def __post_init__(self):
        for name in ("episodes", "key_episodes", "fidelity_episodes", "max_states"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if self.key_episodes > self.episodes:
            raise ValueError(f"key_episodes ({self.key_episodes}) must be at most episodes ({self.episodes})")


def axis_key_machines(reduced: ReducedMooreMachine, episodes: int, key_episodes: int, threshold: float,
                      first: int = 0) -> list:
    """The key machine of each axis (x, y, z): of the axis-episodes of the ``key_episodes`` episodes
    from episode ``first`` on (axis-episode ``a * episodes + e`` is episode ``e``'s axis ``a``)."""
    from torchrl_a2.analysis import KeyMooreMachine

    studied = range(first, first + key_episodes)
    return [KeyMooreMachine.from_machine(reduced, episodes=[a * episodes + e for e in studied], threshold=threshold)
            for a in range(3)]


def extraction_record(explanation, episodes: int, key_episodes: int, threshold: float) -> dict:
    """What the mode diagram and the benchmarks read of a hybrid net's :class:`~torchrl_a2.explain.Explanation`:
    ``reduced``, ``controller``, ``key_machines`` (x, y, z), ``cycles``, ``records`` (the
    axis-episodes and their rollout), ``recorded_machine``, ``fidelity`` (:func:`hybrid_fidelity`'s
    record), ``fidelity_rollout``, ``completion`` and ``timing``."""
    from torchrl_a2.analysis import analyse_cycles

    keys = axis_key_machines(explanation.reduced, episodes, key_episodes, threshold)
    completion = {k: v for k, v in explanation.summary["completion"].items() if not isinstance(v, (list, np.ndarray))}
    return {"reduced": explanation.reduced, "controller": explanation.machine_policy(), "key_machines": keys,
            "cycles": [analyse_cycles(k) for k in keys], "records": explanation.records,
            "recorded_machine": explanation.recorded, "fidelity": explanation.fidelity["hybrid"],
            "fidelity_rollout": explanation.held_out, "completion": completion,
            "timing": explanation.summary["timing"]}


def extract_hybrid_machine(net: HybridMooreNet, dobnet, config: HybridExtractConfig | None = None, platform=None,
                           progress: bool = True) -> dict:
    """:func:`~torchrl_a2.explain.explain` of ``net`` on the platform (the one extraction path: its
    axis-episodes recorded, the machine completed by asking the net and minimized exactly, the
    controller it drives checked on held-out episodes, :func:`hybrid_fidelity`), read as
    :func:`extraction_record` returns it."""
    from torchrl_a2.envs import PlatformConfig

    from . import ExplainConfig, explain

    cfg = config if config is not None else HybridExtractConfig()
    platform = platform if platform is not None else PlatformConfig()
    explain_cfg = ExplainConfig(episodes=cfg.episodes, key_episodes=cfg.key_episodes, threshold=cfg.threshold,
                                fidelity_episodes=cfg.fidelity_episodes, max_states=cfg.max_states,
                                record_seed=cfg.seed, fidelity_seed=cfg.seed + 1, max_steps=platform.max_steps)
    source = HybridMachineSource(net, dobnet)
    explanation = explain(net.policy, platform, explain_cfg, source=source, progress=progress)
    return extraction_record(explanation, cfg.episodes, cfg.key_episodes, cfg.threshold)


#: What the mode diagram's guards read: the linear mode's law in N (one threshold on it draws the
#: oblique switching surface that axis-aligned guards on the raw features draw badly), and the
#: position and velocity, with which the diagram run alone follows the machine's mode sequence on
#: 82% of the pipeline's held-out steps instead of 57% with the law alone (see CHANGELOG.md).
GUARD_FEATURES, GUARD_UNITS = ("u_lin", "q", "v"), ("N", "m", "m/s")


def _axis_rows(x: torch.Tensor) -> np.ndarray:
    """``[E, T, 3, ...] -> [3E, T, ...]`` axis-major (every episode's x axis, then y, then z)."""
    return x.movedim(2, 0).reshape(-1, *x.shape[1:2], *x.shape[3:]).numpy()


def guard_features(net: HybridMooreNet, rollout) -> np.ndarray:
    """``[u_lin, q, v]`` ``[3E, T, 3]`` of a rollout ``[E, T]`` (:data:`GUARD_FEATURES`, what the mode
    diagram's guards read): the linear law's output, the position and the velocity at each step and
    axis, from the observations and applied actions."""
    z = replay_features(net, rollout["observation"], rollout["prev_action"])
    with torch.no_grad():
        return _axis_rows(torch.cat([net.linear_action(z).unsqueeze(-1), z[..., :2]], -1))


def replay_features(net: HybridMooreNet, observation: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
    """``z [E, T, 3, 4]`` (the net's features) along a recorded loop."""
    carried, out = None, []
    with torch.no_grad():
        for t in range(observation.shape[1]):
            z, carried = net.features(observation[:, t].float(), prev_action[:, t].float(), carried)
            out.append(z)
    return torch.stack(out, 1)


def _laws(net: HybridMooreNet) -> dict:
    k = [float(x) for x in net.law.detach()]
    b = net.config.bound
    law = (f"u = clip({k[0]:+.2f} q {k[1]:+.2f} v {k[2]:+.2f} d_hat {k[3]:+.2f} delta_d_hat {k[4]:+.2f}, "
           f"+-{b:g}) N")
    return {0: f"u = -{b:g} N", 1: law, 2: f"u = +{b:g} N"}


def _tail_cycle(modes: np.ndarray, max_period: int = 6) -> tuple | None:
    """The cycle one axis-episode's modes ``[T]`` end on: the shortest period ``p`` whose last two
    repetitions match in the second half's switchings (repeats collapsed), smallest rotation first."""
    tail = modes[len(modes) // 2:]
    seq = [int(m) for i, m in enumerate(tail) if i == 0 or m != tail[i - 1]]
    for p in range(2, max_period + 1):
        if len(seq) >= 2 * p and seq[-2 * p:-p] == seq[-p:]:
            cycle = seq[-p:]  # switchings: no mode follows itself, around the end either
            return min(tuple(cycle[i:] + cycle[:i]) for i in range(p))
    return None


def _mode_cycle(modes: np.ndarray) -> tuple[list[int] | None, int]:
    """The cycle of modes most axis-episodes ``modes [N, T]`` end on, and on how many of them."""
    from collections import Counter

    found = Counter(c for c in (_tail_cycle(row) for row in modes) if c)
    if not found:
        return None, 0
    cycle, count = found.most_common(1)[0]
    return list(cycle), int(count)


def _key_of_steps(reduced: ReducedMooreMachine, key, shape) -> np.ndarray:
    """``[3E, T]`` the (x axes') key state of each recorded step, -1 where the state is not a key state."""
    key_of = np.full(reduced.n_states, -1, dtype=np.int64)
    for k in key.key_states:
        key_of[k.state] = k.index
    out = np.full(shape, -1, dtype=np.int64)
    for e in range(shape[0]):
        states = np.asarray(reduced.episode_states(e))[1:1 + shape[1]]  # position 0: the initial state
        out[e, :len(states)] = key_of[states]
    return out


def mode_diagram(net: HybridMooreNet, ext: dict, dt: float):
    """The readable diagram of ``extract_hybrid_machine``'s machine: fitted on its recorded
    axis-episodes (the machine's modes, guards on :data:`GUARD_FEATURES`), checked on the held-out fidelity
    episodes. Returns ``(diagram, cycle in modes, check)``."""
    from torchrl_a2.analysis.modes import ModeDiagram

    data, rollout = ext["records"]
    modes = (data[ACTION_CODE][..., 0] + 1).long().numpy()
    diagram = ModeDiagram.fit(modes, guard_features(net, rollout), GUARD_FEATURES, GUARD_UNITS, dt, laws=_laws(net),
                              mode_names=list(AXIS_MODES),
                              key_states=_key_of_steps(ext["reduced"], ext["key_machines"][0], modes.shape))
    held = ext["fidelity_rollout"]
    check = diagram.agreement(_axis_rows(held["mode"].unsqueeze(-1))[..., 0], guard_features(net, held))
    studied = np.concatenate([modes[a * len(modes) // 3:][:len(ext["key_machines"][0].episodes)] for a in range(3)])
    cycle, count = _mode_cycle(studied)
    check["cycle_episodes"], check["studied_axis_episodes"] = count, len(studied)
    return diagram, cycle, check



def _draw_modes(diagram, cycle, out, title: str) -> str:
    """``modes.json``, ``modes.dot`` and ``modes.svg`` (Graphviz) or ``modes.png`` (matplotlib); the figure's name."""
    from torchrl_a2.analysis.diagrams import render, write_dot

    diagram.save(out / "modes.json")
    dot = diagram.to_dot(title=title, cycle=cycle)
    write_dot(dot, out / "modes.dot")
    try:
        render(dot, out / "modes.svg")
        return "modes.svg"
    except Exception:  # no Graphviz: drawn with matplotlib instead, never no picture
        import matplotlib.pyplot as plt
        plt.close(diagram.plot(out / "modes.png", title=title, cycle=cycle))
        return "modes.png"


def run_machine_hybrid(checkpoint, machine_dir, out_dir, evaluate_section: dict, platform: dict | None,
                       metrics: dict) -> dict:
    """The hybrid stage for a hybrid machine network: the controller driven by the extract stage's
    machine (``machine_dir/reduced.json``, read without executing anything) on the evaluation's
    episodes (``evaluate_section``'s count and seed), beside the evaluated policies (``metrics``, the
    evaluation's ``metrics.json``). Writes ``summary.json`` (``kind`` ``"machine_hybrid"``)."""
    from torchrl_a2.analysis import load_machine
    from torchrl_a2.core.artifacts import SCHEMA_VERSION, atomic_write_json
    from torchrl_a2.envs import PlatformConfig
    from torchrl_a2.evaluation import evaluate
    from torchrl_a2.modules import load_hybrid_machine

    net = load_hybrid_machine(checkpoint)[0].eval()
    ctrl = MachineHybridController(load_machine(Path(machine_dir) / "reduced.json"), net)
    episodes, seed = int(evaluate_section.get("episodes", 1000)), int(evaluate_section.get("seed", 0))
    res = evaluate(ctrl, PlatformConfig.from_dict(platform or {}), episodes=episodes, seed=seed,
                   return_trajectories=True)
    modes = res.rollout["mode"]
    summary = {"schema_version": SCHEMA_VERSION, "kind": "machine_hybrid", "episodes": episodes, "seed": seed,
               **{k: v for k, v in res.summary().items() if k in ("regulation_error", "reward")},
               "fallback": float(res.rollout["machine_fallback"].double().mean()),
               "mode_shares": [float((modes == k).double().mean()) for k in range(3)],
               "switches_per_episode": float((modes[:, 1:] != modes[:, :-1]).sum((1, 2)).double().mean()),
               "law": [float(x) for x in net.law.detach()], "parameters": {"law": 5},
               "compared": {k: {f: v[f] for f in ("label", "regulation_error", "reward")}
                            for k, v in metrics["policies"].items()}}
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(out_dir) / "summary.json", summary)
    return summary
