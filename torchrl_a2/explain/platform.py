"""The platform's code sources: the nets the package trains, explained on fixed-seed episodes of the
platform (:func:`~torchrl_a2.evaluation.evaluate`'s), as :func:`~torchrl_a2.explain.explain` reads them.

* :class:`QuantizedNetSource`: a quantized DOB-net (OQ, HQ and AQ inserted). Its codes are not
  finite, so its machine is what was recorded, and it falls back on unrecorded codes.
* :class:`AxisMachineSource`: a per-axis Moore machine network. One machine is shared by three
  independent factors, the axes. Axis ``a`` reads observation entries ``a`` and ``a + 3``
  (position, velocity) and writes action entry ``a``. Its machine is read off the axis-episodes
  (:func:`record_axis_codes`) and run per axis by :class:`FactoredMachine`.
* The hybrid machine network's source is :class:`~torchrl_a2.explain.hybrid.HybridMachineSource`.

:func:`platform_source` picks the source of a checkpoint by its kind.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_a2.envs import PlatformConfig
from torchrl_a2.keys import ACTION_CODE, CODE_KEYS, HIDDEN_CODE, OBSERVATION_CODE
from torchrl_a2.modules.quantization import ternary_round

from .machine_policy import MachinePolicy, check_code_widths
from .source import CodeSource, per_distinct_row

__all__ = ["FactoredMachine", "AxisMachineSource", "QuantizedNetSource", "record_axis_codes", "code_counts",
           "platform_source", "source_of", "AXIS_GROUPS"]

#: The platform's factorization: axis ``a`` reads ``[q_a, v_a]`` (observation entries ``a``, ``a + 3``).
AXIS_GROUPS = ((0, 3), (1, 4), (2, 5))


def _per_axis(x: torch.Tensor) -> torch.Tensor:
    """``[E, T, 3, w] -> [3E, T, w]``, axis-major: every episode's x axis, then y, then z."""
    e, t = x.shape[:2]
    return x.permute(2, 0, 1, 3).reshape(3 * e, t, x.shape[-1])


def record_axis_codes(net, episodes: int, seed: int, platform: PlatformConfig | None = None):
    """A per-axis net's codes in ``episodes`` fixed-seed episodes (:func:`~torchrl_a2.evaluation.evaluate`'s),
    recorded on the CPU (a copy of the net is moved there if it lives elsewhere).

    Returns the axis-episodes ``[3E, T]`` in the analysis's layout (axis-major; ``hidden_code`` with
    the extra unit, the all-zero initial state flagged, the initial action code of the zero action,
    and per-axis ``action``, ``observation`` and ``disturbance``) and the rollout ``[E, T]`` itself.

    Examples:
        >>> from torchrl_a2.modules import AxisMooreNet, AxisMooreNetConfig, BalancedTernaryQuantizer
        >>> oq = BalancedTernaryQuantizer.fit(torch.randn(500, 2), code_width=6, role="observation")
        >>> net = AxisMooreNet(oq, AxisMooreNetConfig(state_units=3, cells=(16,), action_cells=(8,)))
        >>> records, rollout = record_axis_codes(net, episodes=4, seed=0, platform=PlatformConfig(max_steps=20))
        >>> records.batch_size, rollout.batch_size
        (torch.Size([12, 20]), torch.Size([4, 20]))
    """
    from torchrl_a2.core.devices import on_device
    from torchrl_a2.evaluation import evaluate

    platform = platform if platform is not None else PlatformConfig()
    net = on_device(net, torch.device("cpu"))
    with torch.no_grad():
        rollout = evaluate(net.policy, platform, episodes=episodes, seed=seed, return_trajectories=True).rollout
    e, t = rollout.shape
    hidden = _per_axis(rollout[HIDDEN_CODE])
    obs = rollout["observation"]
    zero_action = net.action_code(torch.tensor(float(len(net.action_levels) // 2))).cpu()
    data = TensorDict(
        observation_code=_per_axis(rollout[OBSERVATION_CODE]),
        hidden_code=torch.cat([hidden, hidden.new_zeros(3 * e, t, 1)], -1),
        action_code=_per_axis(rollout[ACTION_CODE]),
        mask=torch.ones(3 * e, t, dtype=torch.bool),
        initial_hidden_code=torch.cat([hidden.new_zeros(3 * e, t, net.state_units), hidden.new_ones(3 * e, t, 1)], -1),
        initial_action_code=zero_action.expand(3 * e, t, -1).clone(),
        action=_per_axis(rollout["action"].unsqueeze(-1)),
        observation=_per_axis(torch.stack([obs[..., :3], obs[..., 3:]], -1)),
        disturbance=_per_axis(rollout["disturbance"].unsqueeze(-1)),
        batch_size=[3 * e, t])
    return data, rollout


def _distinct(x: torch.Tensor) -> int:
    """Distinct rows of ``x [..., w]`` (each row's bytes as one key: ``torch.unique(dim=0)`` took
    3 s of the default pipeline; ``+ 0.0`` makes -0.0 and 0.0, equal codes, one key)."""
    rows = np.ascontiguousarray((x.reshape(-1, x.shape[-1]) + 0.0).numpy()) if x.is_floating_point() else \
        np.ascontiguousarray(x.reshape(-1, x.shape[-1]).numpy())
    return len(np.unique(rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1])))))


def code_counts(data: TensorDict, rollout: TensorDict) -> dict:
    """Distinct codes of each kind, per axis (``data``: the axis-episodes of :func:`record_axis_codes`,
    without the initial-state unit) and jointly (``rollout``: the three axes' tuple at each step)."""
    return {key_: {"per_axis": _distinct(data[key_][..., :-1] if key_ == HIDDEN_CODE else data[key_]),
                   "joint": _distinct(rollout[key_].flatten(-2))} for key_ in CODE_KEYS}


class FactoredMachine(TensorDictModuleBase):
    """One machine run on each factor of an env: factor ``f`` reads the observation entries
    ``groups[f]`` and writes the action entries ``f * a .. (f + 1) * a - 1`` (``a``: the machine's
    action width), each with its own machine state.

    Reads ``observation`` ``[*B, D]``, ``is_init`` and ``machine_state`` ``[*B, F]``; writes
    ``action`` ``[*B, F * a]``, ``("next", "machine_state")`` and ``machine_fallback`` ``[*B, F]``.

    Examples:
        >>> from torchrl_a2.analysis import MooreMachine, minimize, synthetic_machine_data
        >>> synth = synthetic_machine_data(n_states=4, n_actions=3, n_symbols=3, n_episodes=20, n_steps=20, seed=0)
        >>> inner = MachinePolicy(minimize(MooreMachine.from_rollouts(synth.data)), lambda o: o, synth.decode_action)
        >>> width = synth.data["observation_code"].shape[-1]
        >>> machine = FactoredMachine(inner, [list(range(width)), list(range(width, 2 * width))])
        >>> obs = torch.cat([synth.data["observation_code"][:2, 0], synth.data["observation_code"][2:4, 0]], -1)
        >>> td = machine(TensorDict(observation=obs.float(), is_init=torch.ones(2, 1, dtype=torch.bool), batch_size=[2]))
        >>> td["machine_fallback"].shape
        torch.Size([2, 2])
    """

    def __init__(self, machine: MachinePolicy, groups, observation_key="observation", action_key="action",
                 state_key="machine_state"):
        super().__init__()
        self.machine = machine
        self.register_buffer("groups", torch.as_tensor(groups, dtype=torch.long), persistent=False)
        self.observation_key, self.action_key, self.state_key = observation_key, action_key, state_key
        self.in_keys = [observation_key, "is_init", state_key]
        self.out_keys = [action_key, ("next", state_key), "machine_fallback"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        if obs.shape[-1] <= int(self.groups.max()):
            raise ValueError(f"FactoredMachine reads {self.observation_key!r} of shape {list(obs.shape)}: its factors "
                             f"read entries {self.groups.tolist()}, so it needs at least {int(self.groups.max()) + 1}")
        batch, (f, d) = obs.shape[:-1], self.groups.shape
        rows = obs[..., self.groups].reshape(-1, d)
        n = rows.shape[0] // f
        is_init = tensordict.get("is_init", None)
        is_init = (torch.ones(n, 1, dtype=torch.bool) if is_init is None else is_init.reshape(n, 1))
        inner = TensorDict(observation=rows, is_init=is_init.repeat_interleave(f, 0), batch_size=[n * f])
        state = tensordict.get(self.state_key, None)
        if state is not None:
            inner["machine_state"] = state.reshape(n * f)
        inner = self.machine(inner)
        tensordict.set(self.action_key, inner["action"].reshape(*batch, -1).to(obs.dtype))
        tensordict.set(("next", self.state_key), inner["next", "machine_state"].reshape(*batch, f))
        tensordict.set("machine_fallback", inner["machine_fallback"].reshape(*batch, f))
        return tensordict

    def make_tensordict_primer(self):
        """A ``TensorDictPrimer`` adding ``machine_state`` (long ``[F]`` per env), reset to the initial group."""
        from torchrl.data import Unbounded
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer({self.state_key: Unbounded(shape=(len(self.groups),), dtype=torch.long)},
                                default_value=float(self.machine.initial_group), expand_specs=True)


def _close(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per action entry: the same action (to 1e-4 N, as the recorded levels are)."""
    return torch.isclose(a.float(), b.float(), atol=1e-4, rtol=0)


class AxisMachineSource(CodeSource):
    """The per-axis :class:`~torchrl_a2.modules.AxisMooreNet` as a finite-code source (see the
    module's docstring). Its next state on an observation code reads the previous action, which
    is the level the state emits (the zero action for the initial state, flagged by its extra unit)."""

    finite = True
    route = "machine_net"
    label = "per-axis Moore machine network (AxisMooreNet)"
    key_title = "KMMN of the per-axis Moore machine network (x axis)"  # the key machine studies the x axes
    note = "the per-axis Moore machine network's own codes: one machine shared by the three axes, run per axis"
    factors = len(AXIS_GROUPS)

    def __init__(self, net):
        self.net = net.eval()

    @property
    def policy(self):
        return self.net.policy

    @property
    def action_code_space(self) -> int:
        return len(self.net.action_levels)

    def record(self, where, episodes: int, seed: int, max_steps: int, path=None):
        return record_axis_codes(self.net, episodes, seed, where)

    def machine_policy(self, reduced) -> FactoredMachine:
        """``reduced`` run on each axis with the net's OQ and action levels. Refuses a machine recorded
        with other code widths, naming both."""
        net = self.net
        check_code_widths(reduced, net.observation_code_width, net.action_code_width, writer="the net",
                          why="the machine was recorded from another net")
        machine = MachinePolicy(reduced, net.oq.encode, lambda c: net.decode_action(torch.as_tensor(c, dtype=torch.float32)),
                                observation_decoder=lambda c: net.oq.decode(torch.as_tensor(c, dtype=torch.float32)),
                                observation_width=2)
        return FactoredMachine(machine, AXIS_GROUPS)

    def action_match(self, a, b):
        return _close(a, b)

    def policy_row(self, fidelity: dict) -> dict:
        """The report's ``machine_policy`` entry (the machine's steps are axis-steps)."""
        return {"episodes": fidelity["episodes"], "R": fidelity["R"], "network_R": fidelity["policy_R"],
                "reward": fidelity["machine_return"], "network_reward": fidelity["policy_return"],
                "action_agreement": fidelity["entry_agreement"], "fallback_fraction": fidelity["fallback"],
                "fallback": "recorded"}

    def describe(self, code) -> str:
        q, v = self.net.oq.decode(torch.as_tensor(code, dtype=torch.float32)).reshape(-1).tolist()
        return f"q={q:.3g} m, v={v:.3g} m/s"

    def run_summary(self, explanation) -> dict:
        data, rollout = explanation.records
        codes = code_counts(data, rollout)
        return {"net": self.label, "per_axis": True, "axis_episodes": int(data.shape[0]),
                "distinct_codes": {k: v["per_axis"] for k, v in codes.items()},
                "distinct_codes_joint": {k: v["joint"] for k, v in codes.items()}, "device": "cpu"}

    def save(self, path) -> None:
        from torchrl_a2.modules import save_axis_machine
        save_axis_machine(path, self.net)

    def query(self, states: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        net = self.net
        initial = torch.as_tensor(states[:, -1] == 1)
        s = torch.as_tensor(states, dtype=torch.float32)[:, :-1]
        c = torch.as_tensor(codes, dtype=torch.float32)
        n, m = len(s), len(c)
        with torch.no_grad():
            level = net.config.bound * torch.tanh(net.head(s)).squeeze(-1)
            steps = len(net.action_levels) - 1
            index = torch.round((level + net.config.bound) / (2 * net.config.bound) * steps)
            prev = index / steps * 2 * net.config.bound - net.config.bound
            prev = torch.where(initial, torch.zeros_like(prev), prev)  # the initial state: the zero action
            decoded = net.oq.decode(c)
            inputs = torch.cat([decoded.unsqueeze(0).expand(n, m, -1),
                                (prev / net.config.bound).reshape(n, 1, 1).expand(n, m, 1),
                                s.unsqueeze(1).expand(n, m, -1)], -1)
            nxt = ternary_round(torch.tanh(net.transition(inputs)))
            a = per_distinct_row(lambda x: net.config.bound * torch.tanh(net.head(x)).squeeze(-1), nxt)
            a_index = torch.round((a + net.config.bound) / (2 * net.config.bound) * steps)
        return nxt.numpy().astype(np.int8), net.action_code(a_index).numpy().astype(np.int8)


class QuantizedNetSource(CodeSource):
    """A quantized DOB-net (:class:`~torchrl_a2.modules.quantized.QuantizedDOBNet`, OQ, HQ and AQ
    inserted) as a code source: its codes are recorded (streamed into memmaps with ``path``), never
    queried, and its machine runs with the net's OQ and AQ (:meth:`MachinePolicy.from_quantized`)."""

    finite = False
    route = "quantize"
    label = "quantized DOB-net"
    note = "the quantized DOB-net's codes (OQ, HQ and AQ inserted): recorded, never queried"
    on_conflict = "majority"  # a quantized net's raw codes may collide: the majority action stands

    def __init__(self, qnet, device=None):
        if qnet.hq is None or qnet.oq is None or qnet.aq is None:
            raise ValueError("a quantized net's machine needs OQ, AQ and HQ inserted")
        from torchrl_a2.core.devices import resolve_device
        self.net, self.device = qnet.eval(), resolve_device(device)

    @property
    def policy(self):
        return self.net.policy

    @property
    def action_code_space(self) -> int:
        return 3 ** int(self.net.aq.code_width)

    def record(self, where, episodes: int, seed: int, max_steps: int, path=None, progress: bool = False):
        from .extraction import record_quantized_codes

        data = record_quantized_codes(self.net, episodes, seed, where, self.device, path=path, progress=progress)
        return data, data

    def machine_policy(self, reduced) -> MachinePolicy:
        return MachinePolicy.from_quantized(reduced, self.net, device=self.device)

    def fidelity(self, reduced, policy, where, episodes: int, seed: int, max_steps: int) -> dict:
        """The machine and the net (``policy``: its own) each in its own closed loop on the same episodes (R, reward), and
        step agreement: the net replayed (recurrent mode) on the inputs the machine saw."""
        from torchrl.modules import set_recurrent_mode

        from torchrl_a2.evaluation import evaluate

        from .machine_policy import action_agreement

        machine = self.machine_policy(reduced)
        mres = evaluate(machine, where, episodes=episodes, seed=seed, return_trajectories=True, device=self.device)
        nres = evaluate(self.policy, where, episodes=episodes, seed=seed, return_trajectories=True, device=self.device)
        stats = machine.stats()
        with torch.no_grad(), set_recurrent_mode(True):
            td = self.policy(mres.rollout.exclude("action").to(self.device))
        agreement = action_agreement(mres.rollout["action"], td["action"].cpu(), atol=1e-4)
        ms, ns = mres.summary(), nres.summary()
        fallback = float(stats["observation_fallbacks"] + stats["transition_fallbacks"]) / max(stats["steps"], 1)
        m_ret, n_ret = ms["reward"]["mean"], ns["reward"]["mean"]
        return {"episodes": episodes, "seed": seed, "R": ms["regulation_error"]["mean"], "reward": m_ret,
                "network_R": ns["regulation_error"]["mean"], "network_reward": n_ret,
                "action_agreement": float(agreement), "fallback_mode": machine.fallback, "fallback_fraction": fallback,
                "stats": {k: float(v) for k, v in stats.items()},
                # the names every source's record has (explain's report reads them)
                "agreement": float(agreement), "machine_return": m_ret, "policy_return": n_ret,
                "return_ratio": m_ret / n_ret if n_ret else float("nan"), "policy_R": ns["regulation_error"]["mean"],
                "fallback": fallback}

    def policy_row(self, fidelity: dict) -> dict:
        """The report's ``machine_policy`` entry (``fallback``: how the machine falls back)."""
        row = {k: fidelity[k] for k in ("episodes", "R", "reward", "network_R", "network_reward", "action_agreement")}
        return {**row, "fallback": fidelity["fallback_mode"], "fallback_fraction": fidelity["fallback_fraction"],
                "stats": fidelity["stats"]}

    def describe(self, code) -> str:
        value = self.net.oq.decode(torch.as_tensor(code, dtype=torch.float32)).reshape(-1).tolist()
        return ", ".join(f"o{i}={v:.3g}" for i, v in enumerate(value))

    def run_summary(self, explanation) -> dict:
        from .extraction import distinct_step_codes

        data, _ = explanation.records
        return {"distinct_codes": distinct_step_codes(explanation.recorded, data), "device": str(self.device)}

    def save(self, path) -> None:
        from torchrl_a2.modules.quantized import save_quantized
        save_quantized(path, self.net)


def platform_source(checkpoint, platform: PlatformConfig, device=None) -> CodeSource:
    """The code source of a checkpoint the package writes, by its kind: a quantized DOB-net, a
    per-axis or a hybrid Moore machine network. Refuses a per-axis net whose saturation is not the
    platform's: the clipped previous action would then not be the state's own, and the recorded
    machine not a function of its codes."""
    from torchrl_a2.core.checkpoint import CheckpointError, checkpoint_kind, load

    kind = checkpoint_kind(checkpoint)
    if kind == "quantized_dobnet":
        return QuantizedNetSource(load(checkpoint, device=device), device)
    if kind not in ("axis_moore_net", "hybrid_moore_net"):
        raise CheckpointError(f"{checkpoint} holds a {kind!r} checkpoint: the extract stage explains a "
                              "'quantized_dobnet', 'axis_moore_net' or 'hybrid_moore_net'")
    net = load(checkpoint).eval()
    bound = platform.bound_tensor()
    if not bool(torch.allclose(bound, torch.full_like(bound, net.config.bound))):
        raise ValueError(f"{checkpoint}: the net's actions span +-{net.config.bound} but the platform's action_bound "
                         f"is {bound.tolist()}; extract it on a platform of its own saturation")
    if kind == "axis_moore_net":
        return AxisMachineSource(net)
    from torchrl_a2.core.pretrained import load_pretrained

    from .hybrid import HybridMachineSource
    return HybridMachineSource(net, load_pretrained("dobnet"))


def source_of(module, observation_key: str = "observation", action_key: str = "action") -> CodeSource:
    """The code source of a module :func:`torchrl_a2.core.checkpoint.load` returned (an
    :class:`~torchrl_a2.explain.Explanation`'s ``source.pt``)."""
    from torchrl_a2.modules import AxisMooreNet, HybridMooreNet
    from torchrl_a2.modules.moore_net import MooreMachineNet
    from torchrl_a2.modules.quantized import QuantizedDOBNet

    from .hybrid import HybridMachineSource
    from .source import MachineNetSource

    if isinstance(module, MooreMachineNet):
        return MachineNetSource(module, observation_key, action_key)
    from .quantize import QuantizedPolicy, QuantizedPolicySource

    if isinstance(module, QuantizedPolicy):
        return QuantizedPolicySource(module)
    for kind, make in ((AxisMooreNet, AxisMachineSource), (HybridMooreNet, HybridMachineSource),
                       (QuantizedDOBNet, QuantizedNetSource)):
        if isinstance(module, kind):
            return make(module)
    from torchrl_a2.errors import ArtifactError
    raise ArtifactError(f"an explanation's source.pt holds a {type(module).__name__}, which is no code source")
