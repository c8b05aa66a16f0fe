"""Standard TorchRL recurrent (GRU) policies, discrete or continuous, and the shipped ones trained by PPO.

These are policies the package did *not* build for explanation: plain TorchRL modules, trained by
``benchmarks/train_recurrent_ppo.py`` (TorchRL's ``Collector``, ``ClipPPOLoss`` and ``GAE``), on which
``explain(policy, env)`` is demonstrated. The layout, defined once in :func:`make_gru_policy`::

    ProbabilisticActor(                        # in_keys ["logits"], out_keys ["action"], OneHotCategorical
      TensorDictSequential(
        MLP  observation -> embed              # Linear + Tanh
        GRUModule  [embed, recurrent_state, is_init] -> [features, ("next", recurrent_state)]
        MLP  features -> logits))

Given a bounded float action spec (a Box), the actor is continuous instead, as in TorchRL's PPO
examples: the head writes ``loc``, ``AddStateIndependentNormalScale`` adds a learned ``scale``, and a
``TanhNormal`` squashed into the spec's bounds draws the action.

Under ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the actor picks the most likely action
(continuous: the squashed mean, ``low + (high - low) * (tanh(loc) + 1) / 2``).

Shipped: ``"parity_gru"`` (:class:`~torchrl_a2.envs.memory.ModularCountEnv`, 2 symbols mod 2, GRU 16),
``"masked_cartpole_gru"`` (CartPole-v1 with velocities hidden, GRU 32) and ``"masked_pendulum_gru"``
(Pendulum-v1 with the angular velocity hidden, continuous torque), see
:data:`~torchrl_a2.core.pretrained.PRETRAINED` and their payloads' ``metrics``.

Examples:
    >>> import torch
    >>> from torchrl.envs import ExplorationType, set_exploration_type
    >>> policy, make_env = load_recurrent_policy("parity_gru")
    >>> env = with_recurrent_transforms(make_env(num_envs=8, seed=123), policy)
    >>> with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
    ...     td = env.rollout(20, policy, break_when_any_done=False)
    >>> td["next", "reward"].mean().item() > 0.95
    True
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import Compose, EnvBase, ExplorationType, InitTracker, TransformedEnv, set_exploration_type
from torchrl.data import Bounded
from torchrl.modules import MLP, GRUModule, OneHotCategorical, ProbabilisticActor, TanhNormal

__all__ = ["GRUPolicyConfig", "parity_env", "masked_cartpole", "masked_pendulum", "make_gru_policy", "make_gru_critic", "make_task_env", "TASKS",
           "with_recurrent_transforms", "save_recurrent_policy", "load_recurrent_policy",
           "load_recurrent_checkpoint", "episode_returns", "KIND"]

#: The checkpoint kind of a recurrent policy.
KIND = "recurrent_policy"


@dataclass(frozen=True)
class GRUPolicyConfig:
    """What :func:`make_gru_policy` needs to rebuild a policy (stored in its checkpoint).

    ``action_bounds`` is ``()`` for one-hot actions, else ``(low, high)`` (one float per action entry,
    ``n_actions`` entries) of a continuous ``TanhNormal`` actor.
    """

    observation_size: int
    n_actions: int
    hidden_size: int
    embed_size: int = 32
    head_cells: tuple = field(default_factory=tuple)
    observation_key: str = "observation"
    state_key: str = "recurrent_state"
    action_bounds: tuple = ()


def _trunk(cfg: GRUPolicyConfig, prefix: str, out_size: int, out_key: str, backend: str) -> list:
    """embed MLP -> GRUModule -> head MLP, the keys prefixed by ``prefix`` (the critic's own)."""
    embed = TensorDictModule(MLP(in_features=cfg.observation_size, out_features=cfg.embed_size, num_cells=[],
                                 activation_class=nn.Tanh, activate_last_layer=True),
                             in_keys=[cfg.observation_key], out_keys=[f"{prefix}embed"])
    state = f"{prefix}{cfg.state_key}"
    gru = GRUModule(input_size=cfg.embed_size, hidden_size=cfg.hidden_size, recurrent_backend=backend,
                    in_keys=[f"{prefix}embed", state, "is_init"], out_keys=[f"{prefix}features", ("next", state)])
    head = TensorDictModule(MLP(in_features=cfg.hidden_size, out_features=out_size, num_cells=list(cfg.head_cells),
                                activation_class=nn.Tanh), in_keys=[f"{prefix}features"], out_keys=[out_key])
    return [embed, gru, head]


def make_gru_policy(observation_size: int, n_actions: int, hidden_size: int, embed_size: int = 32,
                    head_cells=(), observation_key: str = "observation", recurrent_backend: str = "pad",
                    spec=None) -> ProbabilisticActor:
    """A GRU policy over a vector observation with ``n_actions`` one-hot actions (the layout above).

    ``spec`` (the env's action spec) is optional; a bounded float spec (a Box of ``n_actions``
    entries) makes the policy continuous, a ``TanhNormal`` in the spec's bounds. ``recurrent_backend``
    is that of ``GRUModule`` ("pad": fast when ``is_init`` only starts sequences; "scan" with resets
    mid-sequence).

    Examples:
        >>> policy = make_gru_policy(2, 2, hidden_size=16)
        >>> policy.in_keys
        ['observation', 'recurrent_state', 'is_init']
        >>> [k for k in policy.out_keys if isinstance(k, str)]
        ['embed', 'features', 'logits', 'action', 'action_log_prob']
        >>> box = Bounded(-2.0, 2.0, shape=(1,))
        >>> [k for k in make_gru_policy(2, 1, hidden_size=16, spec=box).out_keys if isinstance(k, str)]
        ['embed', 'features', 'loc', 'scale', 'action', 'action_log_prob']
    """
    cfg = GRUPolicyConfig(observation_size, n_actions, hidden_size, embed_size, tuple(head_cells), observation_key,
                          action_bounds=_box_bounds(spec, n_actions))
    return _policy_from_config(cfg, recurrent_backend, spec)


def _box_bounds(spec, n_actions: int) -> tuple:
    """``(low, high)`` of a bounded float action spec (its first batch row), ``()`` for other specs."""
    if not (isinstance(spec, Bounded) and spec.dtype.is_floating_point):
        return ()
    low, high = (b.reshape(-1, n_actions)[0] for b in (spec.space.low, spec.space.high))
    return tuple(low.tolist()), tuple(high.tolist())


def _policy_from_config(cfg: GRUPolicyConfig, backend: str = "pad", spec=None) -> ProbabilisticActor:
    if cfg.action_bounds:
        return _continuous_policy(cfg, backend, spec)
    body = TensorDictSequential(*_trunk(cfg, "", cfg.n_actions, "logits", backend))
    actor = ProbabilisticActor(body, in_keys=["logits"], out_keys=["action"], spec=spec,
                               distribution_class=OneHotCategorical, return_log_prob=True,
                               default_interaction_type=ExplorationType.RANDOM)
    actor.config = cfg  # read by save_recurrent_policy
    return actor


def _continuous_policy(cfg: GRUPolicyConfig, backend: str, spec) -> ProbabilisticActor:
    """The trunk writing ``loc``, a state-independent learned ``scale``, a ``TanhNormal`` in the bounds."""
    scale = TensorDictModule(AddStateIndependentNormalScale(cfg.n_actions), in_keys=["loc"], out_keys=["loc", "scale"])
    body = TensorDictSequential(*_trunk(cfg, "", cfg.n_actions, "loc", backend), scale)
    low, high = (torch.tensor(b, dtype=torch.float32) for b in cfg.action_bounds)
    actor = ProbabilisticActor(body, in_keys=["loc", "scale"], out_keys=["action"], spec=spec,
                               distribution_class=TanhNormal, distribution_kwargs={"low": low, "high": high},
                               return_log_prob=True, default_interaction_type=ExplorationType.RANDOM)
    actor.config = cfg  # read by save_recurrent_policy
    return actor


def make_gru_critic(observation_size: int, hidden_size: int, embed_size: int = 32, head_cells=(),
                    observation_key: str = "observation", recurrent_backend: str = "pad") -> TensorDictSequential:
    """A separate GRU value network writing ``state_value`` (its keys prefixed ``critic_``).

    Examples:
        >>> make_gru_critic(2, 16).out_keys[-1]
        'state_value'
    """
    cfg = GRUPolicyConfig(observation_size, 1, hidden_size, embed_size, tuple(head_cells), observation_key)
    return TensorDictSequential(*_trunk(cfg, "critic_", 1, "state_value", recurrent_backend))


def with_recurrent_transforms(env: EnvBase, *modules) -> TransformedEnv:
    """``env`` with ``InitTracker`` and the recurrent-state primers of ``modules`` appended.

    A ``TransformedEnv`` is not nested: its transforms come first, then these (on its base env).
    """
    from torchrl.modules.utils import get_primers_from_module

    transforms = [InitTracker()]
    for module in modules:
        primer = get_primers_from_module(module)
        transforms += list(primer) if isinstance(primer, Compose) else [primer]
    return TransformedEnv(env, Compose(*transforms), auto_unwrap=True)  # one flat TransformedEnv


def _parity_env(num_envs: int = 1, seed: int | None = None, device="cpu", steps: int = 20):
    from torchrl_a2.envs.memory import ModularCountEnv
    return ModularCountEnv(num_envs, n_symbols=2, modulus=2, steps=steps, seed=seed, device=device)


def _masked_cartpole_env(num_envs: int = 1, seed: int | None = None, device="cpu"):
    from torchrl_a2.envs.masked import masked_cartpole_env
    return masked_cartpole_env(num_envs, seed=seed, device=device)


def _masked_pendulum_env(num_envs: int = 1, seed: int | None = None, device="cpu"):
    from torchrl_a2.envs.masked import masked_pendulum_env
    return masked_pendulum_env(num_envs, seed=seed, device=device)


def parity_env(num_envs: int = 16, seed: int | None = 0, device="cpu"):
    """The parity task's env, ``num_envs`` episodes side by side: a ``module:factory`` for
    ``torchrl-a2 explain --env torchrl_a2.modules.recurrent_policies:parity_env``."""
    return _parity_env(num_envs, seed=seed, device=device)


def masked_cartpole(num_envs: int = 16, seed: int | None = 0, device="cpu"):
    """Masked CartPole, ``num_envs`` episodes side by side: a ``module:factory`` for ``torchrl-a2 explain --env``."""
    return _masked_cartpole_env(num_envs, seed=seed, device=device)


def masked_pendulum(num_envs: int = 16, seed: int | None = 0, device="cpu"):
    """Masked Pendulum (continuous torque), ``num_envs`` episodes side by side: a ``module:factory`` for
    ``torchrl-a2 explain --env``."""
    return _masked_pendulum_env(num_envs, seed=seed, device=device)


#: Task name -> ``factory(num_envs, seed, device)`` of its plain env (no InitTracker, no primer).
TASKS: dict[str, Callable[..., EnvBase]] = {"parity": _parity_env, "masked_cartpole": _masked_cartpole_env,
                                            "masked_pendulum": _masked_pendulum_env}


def make_task_env(task: str, num_envs: int = 1, seed: int | None = None, device="cpu") -> EnvBase:
    """The plain env of a task of :data:`TASKS`, batch size ``[num_envs]``, seeded by ``seed``."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; available: {sorted(TASKS)}")
    return TASKS[task](num_envs=num_envs, seed=seed, device=device)


def save_recurrent_policy(path, policy: ProbabilisticActor, task: str, **extra) -> None:
    """Writes the policy's weights and config (weights only, loadable with ``weights_only=True``)."""
    from torchrl_a2.core.checkpoint import save_checkpoint

    net = asdict(policy.config)
    net["head_cells"] = list(net["head_cells"])
    if net["action_bounds"]:
        net["action_bounds"] = [list(b) for b in net["action_bounds"]]
    else:  # a discrete policy's config stays what it was before continuous actions existed
        del net["action_bounds"]
    config = {"net": net, "task": task}
    state = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    save_checkpoint(path, KIND, config, {"state_dict": state}, **extra)


def load_recurrent_checkpoint(path, device=None) -> tuple[ProbabilisticActor, dict]:
    """``(policy, payload)`` of :func:`save_recurrent_policy`'s file (the checkpoint registry's loader)."""
    from torchrl_a2.core.checkpoint import load_checkpoint

    payload = load_checkpoint(path, KIND)
    net = dict(payload["config"]["net"])
    net["head_cells"] = tuple(net.get("head_cells", ()))
    net["action_bounds"] = tuple(tuple(b) for b in net.get("action_bounds", ()))
    policy = _policy_from_config(GRUPolicyConfig(**net))
    policy.load_state_dict(payload["state_dict"])
    if device is not None:
        from torchrl_a2.core.devices import resolve_device
        policy = policy.to(resolve_device(device))
    return policy.eval(), payload


def load_recurrent_policy(name_or_path, device=None) -> tuple[ProbabilisticActor, Callable[..., EnvBase]]:
    """``(policy, make_env)`` of a shipped name (``"parity_gru"``, ``"masked_cartpole_gru"``,
    ``"masked_pendulum_gru"``) or a file.

    ``make_env(num_envs=1, seed=None, device="cpu")`` builds the task's plain env; the policy needs
    ``InitTracker`` and its primer on it (:func:`with_recurrent_transforms`, or a collector with
    ``auto_register_policy_transforms=True``).
    """
    from torchrl_a2.core.pretrained import PRETRAINED, pretrained_path

    path = pretrained_path(name_or_path) if name_or_path in PRETRAINED else Path(name_or_path)
    policy, payload = load_recurrent_checkpoint(path, device)
    task = payload["config"]["task"]

    def make_env(num_envs: int = 1, seed: int | None = None, device="cpu") -> EnvBase:
        return make_task_env(task, num_envs=num_envs, seed=seed, device=device)

    return policy, make_env


@torch.no_grad()
def episode_returns(policy, env: EnvBase, max_steps: int, deterministic: bool = True) -> torch.Tensor:
    """The return of the first episode of each row of a batched ``env`` (one per row), policy driven.

    ``env`` must carry the policy's transforms (:func:`with_recurrent_transforms`); ``max_steps`` must
    reach the episodes' end (their time limit). ``policy`` None: the env's uniformly random actions
    (drawn from torch's global generator), a reference.
    """
    kind = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with set_exploration_type(kind):
        td = env.rollout(max_steps, policy, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)
    before = (done.long().cumsum(-1) - done.long()) == 0  # steps up to and including the first done
    if not bool(done.any(-1).all()):
        raise ValueError(f"an episode did not end within max_steps={max_steps}")
    return (td["next", "reward"].squeeze(-1) * before).sum(-1)
