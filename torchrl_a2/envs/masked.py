"""Partially observed envs by masking a vector observation: :class:`SelectObservationEntries`.

The classic memory benchmark is CartPole with its velocities hidden: the agent sees the cart position
and the pole angle (entries 0 and 2) and must infer the velocities from their history, which a
recurrent policy can do and a feed-forward one cannot. :func:`masked_cartpole_env` builds it.
Its continuous-action counterpart is Pendulum-v1 with the angular velocity hidden (the agent sees
``[cos θ, sin θ]`` and swings the pole up with a torque in [-2, 2]): :func:`masked_pendulum_env`.

Measured here (2 cores, 1 thread, 200-step random rollouts): ``GymWrapper`` over gymnasium's
synchronous vector env (``gym.make_vec(..., vectorization_mode="sync")`` with autoreset disabled, so
that TorchRL resets rows itself) ran ~15k env-steps/s with 16 envs and ~32k with 64; ``SerialEnv``
of 16 or 64 ``GymEnv`` ran ~4-5k; ``GymEnv("CartPole-v1", num_envs=N)`` uses an ``AsyncVectorEnv``
(one subprocess per env): 1.3k steps/s with 16 envs, and it took a minute or more to start.
Gymnasium's fully vectorized ``CartPoleVectorEnv`` only autoresets on the next step, which
``GymWrapper`` refuses.

Examples:
    >>> env = masked_cartpole_env(num_envs=4, seed=0)
    >>> env.observation_spec["observation"].shape
    torch.Size([4, 2])
    >>> td = env.rollout(10, break_when_any_done=False)
    >>> td["observation"].shape
    torch.Size([4, 10, 2])
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, TensorSpec, Unbounded
from torchrl.envs import ObservationTransform, TransformedEnv
from torchrl.envs.transforms.transforms import _apply_to_composite

__all__ = ["SelectObservationEntries", "masked_cartpole_env", "masked_pendulum_env", "CARTPOLE_VISIBLE",
           "PENDULUM_VISIBLE"]

#: The entries of CartPole-v1's observation left visible: cart position and pole angle.
CARTPOLE_VISIBLE = (0, 2)
#: The entries of Pendulum-v1's observation left visible: cos θ and sin θ (the angular velocity hidden).
PENDULUM_VISIBLE = (0, 1)


class SelectObservationEntries(ObservationTransform):
    """Keeps only the entries ``indices`` of the last dimension of a vector observation.

    The observation spec is updated: its last dimension becomes ``len(indices)`` and a
    :class:`~torchrl.data.Bounded` spec keeps the bounds of the kept entries.

    Args:
        indices: the entries kept, in this order.
        in_key: the observation key (read and, unless ``out_key`` is given, overwritten).
        out_key: where the selected entries are written (default ``in_key``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = SelectObservationEntries([0, 2])
        >>> t(TensorDict(observation=torch.arange(8.).reshape(2, 4), batch_size=[2]))["observation"]
        tensor([[0., 2.],
                [4., 6.]])
        >>> from torchrl.data import Bounded
        >>> t.transform_observation_spec(Bounded(-torch.ones(4), torch.ones(4) * 3, shape=(4,))).shape
        torch.Size([2])
    """

    def __init__(self, indices: Sequence[int], in_key="observation", out_key=None):
        indices = torch.as_tensor(list(indices), dtype=torch.long)
        if indices.ndim != 1 or indices.numel() == 0:
            raise ValueError(f"indices must be a non-empty list of ints, got {indices.tolist()}")
        super().__init__(in_keys=[in_key], out_keys=[in_key if out_key is None else out_key])
        self.register_buffer("indices", indices)

    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        return observation.index_select(-1, self.indices.to(observation.device))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    @_apply_to_composite
    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        size = observation_spec.shape[-1]
        if int(self.indices.max()) >= size or int(self.indices.min()) < -size:
            raise ValueError(f"indices {self.indices.tolist()} out of range for an observation of size {size}")
        shape = (*observation_spec.shape[:-1], self.indices.numel())
        kw = dict(shape=shape, dtype=observation_spec.dtype, device=observation_spec.device)
        if isinstance(observation_spec, Bounded):
            low, high = observation_spec.space.low, observation_spec.space.high
            return Bounded(self._apply_transform(low), self._apply_transform(high), **kw)
        return Unbounded(**kw)


def masked_cartpole_env(num_envs: int = 1, seed: int | None = None, device="cpu",
                        visible: Sequence[int] = CARTPOLE_VISIBLE) -> TransformedEnv:
    """CartPole-v1 with only the entries ``visible`` of its observation shown (velocities hidden).

    ``num_envs`` CartPoles run as one batched env (batch size ``[num_envs]``): a ``GymWrapper`` over
    gymnasium's synchronous vector env with its autoreset disabled, so TorchRL resets the rows that
    are done (partial resets) and the 500-step time limit sets ``truncated``. ``seed`` seeds it
    (``env.set_seed``). The action is one-hot (2 actions), the reward 1 per step.

    Examples:
        >>> env = masked_cartpole_env(num_envs=2, seed=3)
        >>> env.action_spec.shape, env.batch_size
        (torch.Size([2, 2]), torch.Size([2]))
    """
    return _masked_gym_env("CartPole-v1", num_envs, seed, device, visible)


def masked_pendulum_env(num_envs: int = 1, seed: int | None = None, device="cpu",
                        visible: Sequence[int] = PENDULUM_VISIBLE) -> TransformedEnv:
    """Pendulum-v1 with only the entries ``visible`` of its observation shown (angular velocity hidden).

    Batched as :func:`masked_cartpole_env` (partial resets by TorchRL; the 200-step time limit sets
    ``truncated``). The action is a bounded float torque of shape ``[1]`` in [-2, 2]; the reward is
    ``-(θ² + 0.1 θ̇² + 0.001 u²)`` per step, so returns are negative (about -150 is good).

    Examples:
        >>> env = masked_pendulum_env(num_envs=2, seed=3)
        >>> env.observation_spec["observation"].shape, env.action_spec.shape
        (torch.Size([2, 2]), torch.Size([2, 1]))
        >>> env.action_spec.space.high[0].item()
        2.0
    """
    return _masked_gym_env("Pendulum-v1", num_envs, seed, device, visible)


def _masked_gym_env(name: str, num_envs: int, seed: int | None, device, visible: Sequence[int]) -> TransformedEnv:
    import gymnasium as gym
    from torchrl.envs import GymWrapper

    # A synchronous vector env without autoreset: TorchRL resets the done rows itself (see above).
    vec = gym.make_vec(name, num_envs=num_envs, vectorization_mode="sync",
                       vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.DISABLED})
    env = TransformedEnv(GymWrapper(vec, device=device), SelectObservationEntries(visible))
    if seed is not None:
        env.set_seed(seed)
    return env
