"""A batched memory task whose minimal Moore machine is known: the running sum of symbols mod ``m``.

Each step the env shows one random symbol ``o_t`` in ``{0, ..., n_symbols - 1}`` as a one-hot
``observation``; the agent must answer with ``(o_0 + ... + o_t) mod modulus`` (the symbol it sees now
included) as a one-hot ``action``, and is paid 1 when right, 0 otherwise. Episodes end by a time limit
after ``steps`` answers (``truncated``; ``terminated`` stays False, so GAE bootstraps). With the
defaults (2 symbols, modulus 2) the task is the parity of the bits seen so far.

A policy solving it must remember the running sum, and nothing else: that is the point of the task.
An explanation of a good policy should find :func:`minimal_moore_states` states.

Examples:
    >>> import torch
    >>> from torchrl.envs.utils import check_env_specs
    >>> env = ModularCountEnv(batch_size=4, steps=5, seed=0)
    >>> check_env_specs(env)
    >>> td = env.rollout(5, break_when_any_done=False)
    >>> td["observation"].shape, td["action"].shape, td["next", "reward"].shape
    (torch.Size([4, 5, 2]), torch.Size([4, 5, 2]), torch.Size([4, 5, 1]))
    >>> bool(td["next", "truncated"][:, -1].all()), bool(td["next", "terminated"].any())
    (True, False)
    >>> # the reward is 1 exactly where the action is the parity of the symbols seen so far
    >>> answer = td["observation"].argmax(-1).cumsum(-1) % 2
    >>> paid = td["next", "reward"].squeeze(-1) == 1
    >>> bool((paid == (td["action"].long().argmax(-1) == answer)).all())
    True
    >>> minimal_moore_states(2, 2), minimal_moore_states(3, 4), minimal_moore_states(1, 5)
    (2, 4, 1)
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

__all__ = ["ModularCountEnv", "minimal_moore_states"]


def minimal_moore_states(n_symbols: int = 2, modulus: int = 2) -> int:
    """The number of states of the minimal Moore machine that solves :class:`ModularCountEnv`.

    The machine reads then acts: ``h_t = delta(h_{t-1}, o_t)``, ``a_t = lambda(h_t)``. Its states are
    the residues the running sum can take, ``delta(s, o) = (s + o) mod m`` and ``lambda(s) = s``:
    residues with different outputs are distinct, so none merge. The initial state (before any
    symbol, emitting nothing) moves on ``o`` exactly as the residue 0 does, so it is equivalent to 0
    and adds no state. The reachable residues are the multiples of ``g = gcd(1, ..., n_symbols - 1, m)``
    i.e. all ``m`` of them as soon as the symbol 1 exists; with a single symbol (0) the sum stays 0.

    Examples:
        >>> minimal_moore_states(2, 2)  # parity
        2
        >>> minimal_moore_states(5, 3)
        3
        >>> minimal_moore_states(1, 4)  # only the symbol 0: one state
        1
    """
    if n_symbols < 1 or modulus < 1:
        raise ValueError(f"n_symbols and modulus must be >= 1, got {n_symbols} and {modulus}")
    g = modulus
    for symbol in range(1, n_symbols):
        g = math.gcd(g, symbol)
    return modulus // g


class ModularCountEnv(EnvBase):
    """Answer the running sum of one-hot symbols mod ``modulus``; a batched, seeded TorchRL env.

    Args:
        batch_size: the number of independent episodes run side by side (an int or a shape).
        n_symbols: the alphabet size of the observation (one-hot, float, ``[*B, n_symbols]``).
        modulus: the number of actions (one-hot ``action``, ``[*B, modulus]``).
        steps: the answers in an episode; the last one sets ``truncated``.
        seed: seeds the env's own ``torch.Generator`` (the global RNG is never touched).
        device: where the env's tensors live.

    Keys: ``observation``, ``action``, ``("next", "reward")`` (1. right, 0. wrong), ``done``,
    ``terminated`` (always False), ``truncated``. Partial resets (``"_reset"``) are supported.

    Examples:
        >>> env = ModularCountEnv(batch_size=3, n_symbols=3, modulus=3, steps=4, seed=1)
        >>> td = env.rollout(4, break_when_any_done=False)
        >>> td["next", "reward"].sum(1).shape
        torch.Size([3, 1])
        >>> a = ModularCountEnv(2, seed=7).rollout(20, break_when_any_done=False)["observation"]
        >>> b = ModularCountEnv(2, seed=7).rollout(20, break_when_any_done=False)["observation"]
        >>> bool((a == b).all())
        True
    """

    _batch_locked = True

    def __init__(self, batch_size=1, n_symbols: int = 2, modulus: int = 2, steps: int = 20,
                 seed: int | None = None, device="cpu"):
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        if n_symbols < 1 or modulus < 1 or steps < 1:
            raise ValueError("n_symbols, modulus and steps must be >= 1")
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.n_symbols, self.modulus, self.steps = n_symbols, modulus, steps
        self._generator = torch.Generator(device=self.device)
        self._make_specs()
        shape = self.batch_size
        self._symbol = torch.zeros(shape, dtype=torch.long, device=self.device)
        self._total = torch.zeros(shape, dtype=torch.long, device=self.device)
        self._count = torch.zeros(shape, dtype=torch.long, device=self.device)
        self.set_seed(0 if seed is None else seed)

    def _make_specs(self) -> None:
        b = tuple(self.batch_size)
        self.observation_spec = Composite(
            observation=Bounded(0.0, 1.0, shape=(*b, self.n_symbols), dtype=torch.float32, device=self.device),
            shape=b, device=self.device)
        self.action_spec = OneHot(self.modulus, shape=(*b, self.modulus), device=self.device)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=torch.float32, device=self.device)
        flags = {k: Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device)
                 for k in ("done", "terminated", "truncated")}
        self.done_spec = Composite(**flags, shape=b, device=self.device)

    def _draw(self) -> torch.Tensor:
        return torch.randint(self.n_symbols, self.batch_size, generator=self._generator, device=self.device)

    def _observation(self) -> torch.Tensor:
        return torch.nn.functional.one_hot(self._symbol, self.n_symbols).to(torch.float32)

    def _flags(self, truncated: torch.Tensor) -> dict:
        truncated = truncated.unsqueeze(-1)
        return {"done": truncated.clone(), "terminated": torch.zeros_like(truncated), "truncated": truncated}

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask = torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(self.batch_size)
        symbol = self._draw()
        self._symbol = torch.where(mask, symbol, self._symbol)
        self._total = torch.where(mask, symbol % self.modulus, self._total)
        self._count = torch.where(mask, 0, self._count)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict({"observation": self._observation(), "done": done, "terminated": done.clone(),
                           "truncated": done.clone()}, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        answer = tensordict["action"].to(torch.float32).argmax(-1)
        reward = (answer == self._total).to(torch.float32).unsqueeze(-1)
        self._count = self._count + 1
        self._symbol = self._draw()
        self._total = (self._total + self._symbol) % self.modulus
        out = {"observation": self._observation(), "reward": reward, **self._flags(self._count >= self.steps)}
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) if seed is not None else 0)
