"""The ``quantize`` route: the policy itself, with quantizers inserted, as its own finite machine.

Koul et al.'s insertion, made exact: an observation quantizer (OQ) codes what the policy reads, a
hidden-state quantizer (HQ) codes the recurrent state it carries, and a continuous action is
rounded to evenly spaced levels (the AQ). Both quantizers are
:class:`~torchrl_a2.modules.BalancedTernaryQuantizer` fitted on the policy's own rollouts, whose
``forward`` is exactly ``decode(code)``: the next step receives a function of the code, so the
quantized policy IS a Moore machine over (HQ code, OQ code), with finitely many codes, and can be
asked for any pair (:meth:`QuantizedPolicySource.query`): its machine is made complete.

Quantizing alone changes the policy's behaviour, so the quantized copy (the user's policy is never
modified) is finetuned by DAgger: each round rolls the quantized policy out, labels every step with
the unquantized policy's deterministic action on the same observations (the policy replayed in
recurrent mode, carrying its own memory), and trains on windows of the pooled rounds from the
states the rollout stored (truncated backprop, straight through the quantizers): the cross-entropy
of a discrete policy's logits, or the squared error of a continuous policy's deterministic action
from the level the policy's own action rounds to.
The weights that agreed best with the policy on a round's fresh rollout are kept.

Supported: a TorchRL ``TensorDictSequential`` / ``ProbabilisticActor`` holding one ``GRUModule`` or
``LSTMModule`` (any number of layers; an LSTM's ``h`` and ``c`` are coded together, as one state;
:func:`~torchrl_a2.modules.graph.insert_quantizers`' shapes). Policies without a TorchRL RNN module
are refused by name: the ``machine_net`` route explains those.
"""
from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import GRUModule, LSTMModule, set_recurrent_mode

from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE
from torchrl_a2.modules import BalancedTernaryQuantizer
from torchrl_a2.modules.moore_net import ActionLevels
from torchrl_a2.modules.quantization import Quantizer
from torchrl_a2.training.loop import LoopSettings, Recipe, train

from .envs import EnvInterface, ExplainInputError, check_actions, policy_env, rollout_episodes
from .imitate import _stack  # DAgger's pool of rounds, padded to the longest episode
from .source import CodeSource, record_codes

__all__ = ["QuantizeConfig", "QuantizedPolicySource", "quantize_policy", "KIND"]

KIND = "quantized_policy_codes"


@dataclass(frozen=True)
class QuantizeConfig:
    """The ``quantize`` route's settings (see the module's docstring).

    Args:
        hidden_digits: digits of the HQ code (balanced ternary over the recurrent state's principal
            coordinates, fitted to the policy's rollouts): fewer digits, fewer machine states.
        rounds: DAgger rounds of finetuning (0: the quantized policy as inserted).
        episodes_per_round: the quantized policy's episodes a round (a multiple of the env's batch).
        updates_per_round, batch_windows, window: optimizer steps a round, each on ``batch_windows``
            windows of ``window`` steps (truncated backprop from the states the rollout stored).
        lr, lr_min: Adam's learning rate, decayed (cosine) over the rounds.
        keep_rounds: rounds of data pooled.
    """

    hidden_digits: int = 12
    rounds: int = 8
    episodes_per_round: int = 32
    updates_per_round: int = 50
    batch_windows: int = 64
    window: int = 32
    lr: float = 3e-4
    lr_min: float = 3e-5
    keep_rounds: int = 4

    def __post_init__(self):
        for name in ("hidden_digits", "episodes_per_round", "updates_per_round", "batch_windows", "window",
                     "keep_rounds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ExplainInputError(f"quantize.{name} must be a positive int, got {v!r}")
        if isinstance(self.rounds, bool) or not isinstance(self.rounds, int) or self.rounds < 0:
            raise ExplainInputError(f"quantize.rounds must be an int >= 0, got {self.rounds!r}")
        if not 0 < self.lr_min <= self.lr:
            raise ExplainInputError(f"quantize.lr and lr_min must satisfy 0 < lr_min <= lr, got {self.lr} and {self.lr_min}")

    def to_dict(self) -> dict:
        return asdict(self)


class ActionCode(TensorDictModuleBase):
    """Writes the action's choice code (``action_code``) and, for a Box action, rounds the action to
    its level (the AQ): the action is then a function of the state's code."""

    def __init__(self, actions: ActionLevels, action_key="action"):
        super().__init__()
        self.actions, self.action_key = actions, action_key
        self.in_keys, self.out_keys = [action_key], [action_key, ACTION_CODE]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        action = td.get(self.action_key)
        index = self.actions.index_of(action.to(torch.float32) if self.actions.kind != "categorical" else action)
        if self.actions.kind == "box":
            td.set(self.action_key, self.actions.value(index).to(action.dtype))
        td.set(ACTION_CODE, self.actions.code(index))
        return td


def recurrent_module(policy) -> GRUModule | LSTMModule:
    """The policy's one ``GRUModule`` or ``LSTMModule``; refuses, by name, what the route cannot quantize."""
    rnns = [m for m in policy.modules() if isinstance(m, (GRUModule, LSTMModule))]
    if len(rnns) != 1:
        raise ExplainInputError(f"the quantize route needs a policy holding exactly one torchrl GRUModule or "
                                f"LSTMModule, found {len(rnns)} in a {type(policy).__name__}: use route='machine_net'")
    return rnns[0]


def _state_keys(rnn) -> list:
    """The keys of the recurrent state the RNN reads (an LSTM's ``h`` and ``c``)."""
    return list(rnn.in_keys[1:3] if isinstance(rnn, LSTMModule) else rnn.in_keys[1:2])


def _cell(rnn) -> torch.nn.RNNBase:
    return rnn.lstm if isinstance(rnn, LSTMModule) else rnn.gru


def fit_quantizers(policy, env, iface: EnvInterface, digits: tuple[int, int], episodes: int, seed: int,
                   max_steps: int) -> tuple[BalancedTernaryQuantizer, BalancedTernaryQuantizer]:
    """OQ and HQ fitted on the policy's own deterministic rollouts (``digits``: their code widths)."""
    rnn = recurrent_module(policy)
    td = rollout_episodes(policy_env(env, policy), policy, episodes, seed, max_steps)
    valid = td["valid"]
    check_actions(td[iface.action_key][valid], iface.action_key)
    obs = td[iface.observation_key][valid].to(torch.float32)
    if not bool(torch.isfinite(obs).all()):
        raise ExplainInputError(f"the env's {iface.observation_key!r} holds NaN or infinite values")
    # the whole state the next step reads (an LSTM's h and c, coded together)
    hidden = torch.cat([td["next"][k][valid].flatten(1).to(torch.float32) for k in _state_keys(rnn)], -1)
    o = min(digits[0], BalancedTernaryQuantizer.max_digits * obs.shape[-1])
    h = min(digits[1], BalancedTernaryQuantizer.max_digits * hidden.shape[-1])
    return (BalancedTernaryQuantizer.fit(obs, code_width=o, role="observation"),
            BalancedTernaryQuantizer.fit(hidden, code_width=h, role="hidden"))


def _check_moore(policy, rnn, observation_key) -> None:
    """Refuses, by name, a policy whose action is not a function of its coded state: one reading an
    env entry besides the observation and its recurrent state, or a layer after the RNN reading the
    observation (a skip connection)."""
    from torchrl_a2.modules.graph import _leaves

    known = {observation_key, "is_init", *_state_keys(rnn)}
    other = [k for k in policy.in_keys if k not in known]
    if other:
        raise ExplainInputError(f"the policy also reads {other}: the quantize route codes only the observation "
                                f"{observation_key!r} and the recurrent state; use route='machine_net'")
    leaves = _leaves(policy)
    after = leaves[next(i for i, m in enumerate(leaves) if m is rnn) + 1:] if any(m is rnn for m in leaves) else []
    skip = [type(m).__name__ for m in after if observation_key in getattr(m, "in_keys", [])]
    if skip:
        raise ExplainInputError(f"a layer after the RNN ({skip[0]}) reads the observation {observation_key!r}: the "
                                "action would depend on the observation, not on the coded state alone (not a Moore "
                                "machine); use route='machine_net'")


def quantize_policy(policy, oq: Quantizer, hq: Quantizer, actions: ActionLevels, observation_key="observation",
                    action_key="action") -> tuple[TensorDictSequential, TensorDictSequential]:
    """``(core, policy)``: a copy of ``policy`` with OQ and HQ inserted (``core``; its parameters are
    its own, ``policy``'s are untouched; in eval mode, so that dropout never makes a rollout random),
    and ``core`` followed by :class:`ActionCode`."""
    from torchrl_a2.modules.graph import insert_quantizers

    _check_moore(policy, recurrent_module(policy), observation_key)
    core = insert_quantizers(copy.deepcopy(policy), observation=oq, hidden=hq, observation_key=observation_key).eval()
    return core, TensorDictSequential(core, ActionCode(actions, action_key))


def _logits_key(core):
    """The key of a discrete policy's logits (its distribution's ``logits``, or a Q-value module's
    ``action_value``): what finetuning's cross-entropy reads."""
    for m in core.modules():
        if isinstance(m, ProbabilisticTensorDictModule):
            names = dict(zip(m.dist_keys, m.in_keys))
            if "logits" in names:
                return names["logits"]
    for key in ("logits", "action_value"):  # a deterministic head's logits, or a Q-value module's values
        if key in core.out_keys:
            return key
    raise ExplainInputError("the quantize route finetunes a discrete policy through its logits (a distribution "
                            "with 'logits', or a Q-value module's 'action_value'); this policy has neither: "
                            "use route='machine_net'")


def _windows(pool: TensorDict, count: int, length: int, generator: torch.Generator) -> TensorDict:
    """``count`` windows ``[count, length]`` of the pool's episodes, each starting at a uniformly drawn
    valid step (steps past an episode's end are masked out)."""
    rows = torch.randint(pool.shape[0], (count,), generator=generator)
    steps = pool["valid"][rows].sum(1).clamp_min(1)
    start = (torch.rand(count, generator=generator) * steps).long()
    cols = start.unsqueeze(1) + torch.arange(length)
    inside = cols < steps.unsqueeze(1)
    window = pool[rows.unsqueeze(1).expand(-1, length), cols.clamp_max(pool.shape[1] - 1)]
    window["valid"] = window["valid"] & inside
    return window


class _QuantizedDAgger(Recipe):
    """DAgger for the quantized copy (see the module's docstring): a round's data is the quantized
    policy's fresh rollout labelled by the policy, pooled over ``keep_rounds`` rounds; its loss a
    batch of windows'. The weights that agreed best on a round's fresh rollout are kept aside."""

    name, desc = "quantize", "finetune (quantized policy)"

    def __init__(self, teacher, core, student, env, iface: EnvInterface, config: QuantizeConfig, seed: int,
                 max_steps: int):
        self.teacher, self.core, self.student, self.iface, self.config = teacher, core, student, iface, config
        self.seed, self.max_steps = seed, max_steps
        self.run_env = policy_env(env, teacher, student)
        self.generator = torch.Generator().manual_seed(seed)
        self.rnn_state = _state_keys(recurrent_module(teacher))
        self.logits = None if iface.actions.kind == "box" else _logits_key(core)
        self.kept, self.history, self.best = [], [], (-1.0, 0, None)

    def _labelled(self, r: int) -> tuple[TensorDict, float]:
        """The quantized policy's episodes of round ``r``, labelled with the policy's actions."""
        key, actions = self.iface.action_key, self.iface.actions
        td = rollout_episodes(self.run_env, self.student, self.config.episodes_per_round, self.seed + r, self.max_steps)
        with torch.no_grad(), set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
            replay = self.teacher(td.select(*self.teacher.in_keys).clone())
        teacher = replay[key]
        check_actions(teacher[td["valid"]], key)
        as_float = (lambda a: a) if actions.kind == "categorical" else (lambda a: a.to(torch.float32))
        label = actions.index_of(as_float(teacher))
        same = (label == actions.index_of(as_float(td[key]))).all(-1).reshape(td.shape)
        agree = float(same[td["valid"]].float().mean())
        data = td.select(self.iface.observation_key, *self.rnn_state, "is_init", "valid")
        # a Box action is pulled to the policy's own level (its value): agreement is counted in levels
        data["label"] = label.reshape(*td.shape, -1) if actions.kind != "box" else actions.value(label).reshape(*td.shape, -1)
        return data, agree

    def collect(self, r: int) -> tuple:
        data, agree = self._labelled(r)
        finite = all(bool(torch.isfinite(p).all()) for p in self.core.parameters())
        if finite and agree > self.best[0]:
            self.best = (agree, r, {k: v.clone() for k, v in self.core.state_dict().items()})
        self.kept = (self.kept + [data])[-self.config.keep_rounds:]
        return _stack(self.kept), agree, int(data["valid"].sum())

    def loss(self, data: tuple, r: int, update: int) -> torch.Tensor:
        window = _windows(data[0], self.config.batch_windows, self.config.window, self.generator)
        with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.core(window.exclude("label", "valid"))
        valid = window["valid"].float()
        actions = self.iface.actions
        if self.logits is not None:
            logits = out[self.logits].reshape(*window.shape, -1)
            per_step = nn.functional.cross_entropy(logits.flatten(0, 1), window["label"].reshape(-1), reduction="none")
        else:
            half = (actions.high - actions.low) / 2
            action = out[self.iface.action_key].reshape(*window.shape, -1)
            per_step = (((action - window["label"]) / half) ** 2).mean(-1).flatten()
        return (per_step * valid.flatten()).sum() / valid.sum().clamp_min(1.0)

    def record(self, data: tuple, r: int, losses: list[float], metrics: dict) -> dict:
        self.history.append({"round": r, "loss": losses[-1], "agreement_before": data[1], "steps": data[2]})
        return dict(self.history[-1])

    def postfix(self, record: dict, summary: dict) -> dict:
        return {"loss": f"{record['loss']:.3f}", "agree": f"{record['agreement_before']:.3f}"}


def finetune_quantized(teacher, core, student, env, iface: EnvInterface, config: QuantizeConfig, seed: int,
                       max_steps: int, progress: bool = True) -> list[dict]:
    """Finetunes ``core`` in place (see the module's docstring); a record per round, and which
    round's weights were kept. Uses generators of its own: the global RNG is left as it was."""
    recipe = _QuantizedDAgger(teacher, core, student, env, iface, config, seed, max_steps)
    if config.rounds:
        optimizer = torch.optim.Adam(core.parameters(), lr=config.lr)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizer, T_max=config.rounds * config.updates_per_round, eta_min=config.lr_min)
        settings = LoopSettings(config.rounds, config.updates_per_round, grad_clip=1.0, counter=None,
                                skip_nonfinite=True, unit="round")
        with torch.random.fork_rng():
            train(recipe, core, optimizer, settings, schedule=schedule, progress=progress)
    # collect(r) measured the weights after r rounds; the last round's are measured on fresh episodes too
    _, agree = recipe._labelled(config.rounds)
    kept = config.rounds
    if not (all(bool(torch.isfinite(p).all()) for p in core.parameters()) and agree > recipe.best[0]):
        agree, kept, weights = recipe.best
        core.load_state_dict(weights)
    return recipe.history + [{"kept_weights_after_rounds": kept, "agreement": agree}]


class QuantizedPolicy(nn.Module):
    """What a saved ``quantize`` explanation keeps of the quantized policy (checkpoint kind
    ``quantized_policy_codes``): its OQ and HQ, its action levels and keys. The machine runs from
    these alone; the policy's own layers are not saved (rebuilding a user's architecture would mean
    running code from the file)."""

    def __init__(self, oq: Quantizer, hq: Quantizer, actions: ActionLevels, keys: dict):
        super().__init__()
        self.oq, self.hq, self.actions, self.keys = oq, hq, actions, dict(keys)


def save_quantized_policy(path, codes: QuantizedPolicy) -> None:
    from torchrl_a2.core.checkpoint import save_checkpoint

    save_checkpoint(path, KIND, {"observation": codes.oq.to_config(), "hidden": codes.hq.to_config(),
                                 "actions": codes.actions.to_config(), "keys": codes.keys},
                    {"state_dict": codes.state_dict()})


def load_quantized_policy(path, device=None) -> tuple[QuantizedPolicy, dict]:
    """``(codes, payload)`` of :func:`save_quantized_policy`'s file (weights only: no code runs)."""
    from torchrl_a2.core.checkpoint import load_checkpoint
    from torchrl_a2.errors import ArtifactError

    payload = load_checkpoint(path, KIND)
    cfg = payload["config"]
    try:
        codes = QuantizedPolicy(Quantizer.from_config(cfg["observation"]), Quantizer.from_config(cfg["hidden"]),
                                ActionLevels.from_config(cfg["actions"]), cfg["keys"])
        codes.load_state_dict(payload["state_dict"])
    except (TypeError, KeyError, RuntimeError, ValueError) as err:
        raise ArtifactError(f"{path}: the quantizers do not match their config: {err}") from err
    return codes, payload


class QuantizedPolicySource(CodeSource):
    """The ``quantize`` route's code source: the policy with OQ and HQ inserted (its codes are finite).

    Its recorded ``hidden_code`` has one extra unit, 1 only for the initial state (the policy's zero
    recurrent state, before any step), which emits no action. Built from a saved explanation
    (:class:`QuantizedPolicy` only) it runs its machine and describes codes, but cannot record or be
    queried: the policy's own layers are not saved.
    """

    finite = True
    route = "quantize"
    label = "the policy with OQ and HQ inserted (quantize route)"

    def __init__(self, codes: QuantizedPolicy, core=None, student=None, note: str | None = None):
        self.codes, self.core, self.student = codes, core, student
        self.oq, self.hq, self.actions = codes.oq, codes.hq, codes.actions
        self.observation_key, self.action_key = codes.keys["observation"], codes.keys["action"]
        self.note = note or (f"the policy itself with an observation code of {self.oq.code_width} and a state code of "
                             f"{self.hq.code_width} balanced-ternary digits inserted, finetuned to imitate the policy")

    @property
    def policy(self):
        if self.student is None:
            from torchrl_a2.errors import ArtifactError
            raise ArtifactError("a loaded quantize explanation keeps its quantizers, not the policy's layers: run "
                                "explain(policy, env, route='quantize') again to record or query it")
        return self.student

    def record(self, where, episodes: int, seed: int, max_steps: int, path=None) -> tuple[TensorDict, TensorDict]:
        return record_codes(self.policy, where, episodes, seed, max_steps, self.action_key)

    def machine_policy(self, reduced):
        """The reduced machine as a TorchRL policy: it codes the env's observation with OQ and writes
        the env action of its state's action code."""
        from .machine_policy import MachinePolicy, MachinePolicyKeys

        return MachinePolicy(reduced, self.code_observation, self.action_of, observation_decoder=self.decode_observation,
                             observation_width=self.oq.in_features,
                             keys=MachinePolicyKeys(observation=self.observation_key, action=self.action_key))

    def action_match(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        from .fidelity import same_level
        return same_level(self.actions)(a, b)

    def code_observation(self, observation: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.oq.encode(observation.to(torch.float32))

    def decode_observation(self, code) -> torch.Tensor:
        with torch.no_grad():
            return self.oq.decode(torch.as_tensor(code, dtype=torch.float32))

    def action_of(self, action_code) -> torch.Tensor:
        return self.actions.value(self.actions.index_of_code(torch.as_tensor(action_code, dtype=torch.float32)))

    def describe(self, code) -> str:
        value = self.decode_observation(code).reshape(-1).tolist()
        return ", ".join(f"o{i}={v:.3g}" for i, v in enumerate(value))

    def query(self, states: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step of the quantized policy from every (state, code) pair: the state decoded by HQ
        (the initial state: the zero state, ``is_init``), the observation decoded by OQ."""
        module, rnn = self.policy, recurrent_module(self.core)
        cell, keys = _cell(rnn), _state_keys(rnn)
        n, m = len(states), len(codes)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            s = torch.as_tensor(states, dtype=torch.float32)
            initial = s[:, -1] == 1
            hidden = self.hq.decode(s[:, :-1]).to(torch.float32)
            hidden = torch.where(initial.unsqueeze(-1), torch.zeros_like(hidden), hidden)
            obs = self.oq.decode(torch.as_tensor(codes, dtype=torch.float32)).to(torch.float32)
            shape = (cell.num_layers, cell.hidden_size)
            td = TensorDict({self.observation_key: obs.unsqueeze(0).expand(n, m, -1).reshape(n * m, -1),
                             "is_init": initial.reshape(n, 1, 1).expand(n, m, 1).reshape(n * m, 1)}, batch_size=[n * m])
            for key, part in zip(keys, hidden.chunk(len(keys), -1)):  # an LSTM's code holds h, then c
                td[key] = part.reshape(n, 1, *shape).expand(n, m, *shape).reshape(n * m, *shape)
            out = module(td)
        return (out[HIDDEN_CODE].reshape(n, m, -1).numpy().astype(np.int8),
                out[ACTION_CODE].reshape(n, m, -1).numpy().astype(np.int8))

    def save(self, path) -> None:
        save_quantized_policy(path, self.codes)


def quantize_source(policy, env, iface: EnvInterface, observation_digits: int, config: QuantizeConfig, seed: int,
                    max_steps: int, progress: bool = True) -> tuple[QuantizedPolicySource, list[dict]]:
    """The ``quantize`` route's source for ``policy`` in ``env``: quantizers fitted on the policy's
    rollouts (seed ``seed``), inserted into a copy, finetuned (rounds from ``seed + 1``); and the
    finetuning's history."""
    _check_moore(policy, recurrent_module(policy), iface.observation_key)  # before any rollout
    oq, hq = fit_quantizers(policy, env, iface, (observation_digits, config.hidden_digits), config.episodes_per_round,
                            seed, max_steps)
    core, student = quantize_policy(policy, oq, hq, iface.actions, iface.observation_key, iface.action_key)
    history = finetune_quantized(policy, core, student, env, iface, config, seed + 1, max_steps, progress)
    core.eval()
    codes = QuantizedPolicy(oq, hq, iface.actions, {"observation": iface.observation_key, "action": iface.action_key})
    return QuantizedPolicySource(codes, core, student), history
