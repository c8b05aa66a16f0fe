"""Batched memory tasks whose minimal Moore machine is known.

:class:`MooreTaskEnv` asks for what any given Moore machine emits after each symbol, and
:func:`minimal_task_states` counts the states of the smallest machine that does so: a check of an
explanation on automata of one's own (:func:`random_moore_task` draws them). :class:`ModularCountEnv`
is one such task, the running sum of symbols mod ``m``:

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

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

__all__ = ["ModularCountEnv", "MooreTaskEnv", "MooreTaskOracle", "minimal_moore_states", "minimal_task_states", "random_moore_task"]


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


def _moore_tables(transitions, outputs, initial: int) -> tuple[np.ndarray, np.ndarray]:
    """``transitions [S, O]`` and ``outputs [S]`` as int64 arrays, checked; the error names the table."""
    t, out = np.asarray(transitions), np.asarray(outputs)
    if t.ndim != 2 or t.shape[0] < 1 or t.shape[1] < 1 or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"transitions must be an integer [states, symbols] table, got shape {t.shape}, dtype {t.dtype}")
    if out.shape != (t.shape[0],) or not np.issubdtype(out.dtype, np.integer):
        raise ValueError(f"outputs must be an integer [states] = [{t.shape[0]}] table, got shape {out.shape}, "
                         f"dtype {out.dtype}")
    if t.min() < 0 or t.max() >= t.shape[0]:
        raise ValueError(f"transitions must name states in [0, {t.shape[0]}), got values in [{t.min()}, {t.max()}]")
    if out.min() < 0:
        raise ValueError(f"outputs must be >= 0, got {out.min()}")
    if isinstance(initial, bool) or not isinstance(initial, (int, np.integer)) or not 0 <= initial < t.shape[0]:
        raise ValueError(f"initial must be an int state in [0, {t.shape[0]}), got {initial!r}")
    return t.astype(np.int64), out.astype(np.int64)


def _n_actions(outputs: np.ndarray, n_actions: int | None) -> int:
    """The number of actions: ``max(outputs) + 1`` unless given, and then more than every output."""
    if n_actions is None:
        return int(outputs.max()) + 1
    if isinstance(n_actions, bool) or not isinstance(n_actions, (int, np.integer)) or n_actions <= outputs.max():
        raise ValueError(f"n_actions must be an int > max(outputs) = {outputs.max()}, got {n_actions!r}")
    return int(n_actions)


def minimal_task_states(transitions, outputs, initial: int = 0) -> int:
    """The number of states of the minimal Moore machine that solves a :class:`MooreTaskEnv`.

    The machine reads then acts, so what it must tell apart are the states reachable after one
    symbol or more, compared by what they emit on every sequence (Moore's partition refinement).
    The initial state emits nothing: it adds a state only where no reachable class moves as it does
    on every symbol. An explanation of a policy that solves the task should find this many states.

    Examples:
        >>> minimal_task_states([[0, 1], [1, 0]], [0, 1])  # parity
        2
        >>> minimal_task_states([[0, 1], [1, 0], [0, 0]], [0, 1, 1], initial=2)  # it moves as no other state does
        3
        >>> minimal_task_states([[1, 1], [1, 1]], [0, 0], initial=0)  # a constant answer
        1
    """
    t, out = _moore_tables(transitions, outputs, initial)
    reach = np.zeros(len(out), dtype=bool)
    frontier = np.unique(t[int(initial)])
    while frontier.size:
        reach[frontier] = True
        nxt = np.unique(t[frontier])
        frontier = nxt[~reach[nxt]]
    states = np.flatnonzero(reach)
    cls = np.unique(out[states], return_inverse=True)[1]
    block = np.full(len(out), -1)
    while True:
        block[states] = cls
        signature = np.concatenate([cls[:, None], block[t[states]]], 1)
        refined = np.unique(signature, axis=0, return_inverse=True)[1].reshape(-1)
        if refined.max() == cls.max():
            break
        cls = refined
    rows = {tuple(r) for r in block[t[states]]}
    return int(cls.max()) + 1 + (tuple(block[t[int(initial)]]) not in rows)


def random_moore_task(n_states: int, n_symbols: int, n_outputs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(transitions, outputs)`` of a random Moore machine (initial state 0) that is its own minimal
    machine (:func:`minimal_task_states` is ``n_states``): drawn uniformly again, from the same
    ``seed``'s generator, until one is. :class:`MooreTaskEnv` takes it.

    Examples:
        >>> t, out = random_moore_task(4, 2, 2, seed=0)
        >>> t.shape, out.shape, minimal_task_states(t, out)
        ((4, 2), (4,), 4)
    """
    if n_states < 1 or n_symbols < 1 or n_outputs < 1:
        raise ValueError(f"n_states, n_symbols and n_outputs must be >= 1, got {n_states}, {n_symbols}, {n_outputs}")
    if n_states > 1 and n_outputs < 2:
        raise ValueError(f"with one output all {n_states} states are equivalent: n_outputs must be >= 2")
    rng = np.random.default_rng(seed)
    for _ in range(10_000):
        t = rng.integers(n_states, size=(n_states, n_symbols))
        out = rng.integers(n_outputs, size=n_states)
        if minimal_task_states(t, out) == n_states:
            return t, out
    raise ValueError(f"no minimal {n_states}-state machine over {n_symbols} symbols and {n_outputs} outputs "
                     f"drawn in 10,000 tries (seed {seed})")


class MooreTaskEnv(EnvBase):
    """Answer what a given Moore machine emits after each symbol; a batched, seeded TorchRL env.

    Each step shows one random symbol ``o_t`` (one-hot ``observation``, uniform over ``n_symbols``);
    the answer is ``outputs[q_t]`` with ``q_t = transitions[q_{t-1}, o_t]`` and ``q_{-1} = initial``:
    the machine reads, then acts. A one-hot ``action`` is paid 1 when right, 0 otherwise. Episodes end
    by a time limit after ``steps`` answers (``truncated``).

    Args:
        transitions: ``[states, symbols]`` integer table of next states.
        outputs: ``[states]`` integer table of answers; the env has ``max(outputs) + 1`` actions
            (``n_actions`` for more).
        initial: the state before the first symbol.
        batch_size, steps, seed, device: as for :class:`ModularCountEnv`.

    Examples:
        >>> t, out = random_moore_task(3, 2, 2, seed=1)
        >>> env = MooreTaskEnv(t, out, batch_size=4, steps=6, seed=0)
        >>> td = env.rollout(6, break_when_any_done=False)
        >>> td["observation"].shape, td["action"].shape, minimal_task_states(t, out)
        (torch.Size([4, 6, 2]), torch.Size([4, 6, 2]), 3)
    """

    _batch_locked = True

    def __init__(self, transitions, outputs, initial: int = 0, batch_size=1, steps: int = 20, seed: int | None = None,
                 device="cpu", n_actions: int | None = None):
        t, out = _moore_tables(transitions, outputs, initial)
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        n_actions = _n_actions(out, n_actions)
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.n_symbols, self.n_actions, self.steps, self.initial = t.shape[1], n_actions, steps, int(initial)
        self.transitions = torch.as_tensor(t, device=self.device)
        self.outputs = torch.as_tensor(out, device=self.device)
        self._generator = torch.Generator(device=self.device)
        self._make_specs()
        shape = self.batch_size
        self._symbol = torch.zeros(shape, dtype=torch.long, device=self.device)
        self._state = torch.zeros(shape, dtype=torch.long, device=self.device)
        self._count = torch.zeros(shape, dtype=torch.long, device=self.device)
        self.set_seed(0 if seed is None else seed)

    def _make_specs(self) -> None:
        b = tuple(self.batch_size)
        self.observation_spec = Composite(
            observation=Bounded(0.0, 1.0, shape=(*b, self.n_symbols), dtype=torch.float32, device=self.device),
            shape=b, device=self.device)
        self.action_spec = OneHot(self.n_actions, shape=(*b, self.n_actions), device=self.device)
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
        self._state = torch.where(mask, self.transitions[self.initial, symbol], self._state)
        self._count = torch.where(mask, 0, self._count)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict({"observation": self._observation(), "done": done, "terminated": done.clone(),
                           "truncated": done.clone()}, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        answer = tensordict["action"].to(torch.float32).argmax(-1)
        reward = (answer == self.outputs[self._state]).to(torch.float32).unsqueeze(-1)
        self._count = self._count + 1
        self._symbol = self._draw()
        self._state = self.transitions[self._state, self._symbol]
        out = {"observation": self._observation(), "reward": reward, **self._flags(self._count >= self.steps)}
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) if seed is not None else 0)


class ModularCountEnv(MooreTaskEnv):
    """Answer the running sum of one-hot symbols mod ``modulus``; a batched, seeded TorchRL env.

    The :class:`MooreTaskEnv` of ``transitions[s, o] = (s + o) mod modulus``, ``outputs[s] = s``,
    from the state 0.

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

    def __init__(self, batch_size=1, n_symbols: int = 2, modulus: int = 2, steps: int = 20,
                 seed: int | None = None, device="cpu"):
        if n_symbols < 1 or modulus < 1 or steps < 1:
            raise ValueError("n_symbols, modulus and steps must be >= 1")
        transitions = (np.arange(modulus)[:, None] + np.arange(n_symbols)[None, :]) % modulus
        self.modulus = modulus
        super().__init__(transitions, np.arange(modulus), 0, batch_size, steps, seed, device)


class MooreTaskOracle(TensorDictModuleBase):
    """The policy that is right on every step of a :class:`MooreTaskEnv`: it runs the task's machine
    in its recurrent state ``task_state`` (a primer, so any TorchRL rollout or collector carries it).
    A reference policy whose minimal machine is known, for checking an explanation.

    Examples:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> t, out = random_moore_task(4, 2, 3, seed=0)
        >>> oracle = MooreTaskOracle(t, out)
        >>> env = TransformedEnv(MooreTaskEnv(t, out, batch_size=8, seed=0), InitTracker())
        >>> env.append_transform(oracle.make_tensordict_primer())
        TransformedEnv(...)
        >>> td = env.rollout(20, oracle, break_when_any_done=False)
        >>> bool((td["next", "reward"] == 1).all())
        True
    """

    in_keys = ["observation", "is_init", "task_state"]
    out_keys = ["action", ("next", "task_state")]

    def __init__(self, transitions, outputs, initial: int = 0, n_actions: int | None = None):
        super().__init__()
        t, out = _moore_tables(transitions, outputs, initial)
        self.register_buffer("transitions", torch.as_tensor(t))
        self.register_buffer("outputs", torch.as_tensor(out))
        self.initial, self.n_actions = int(initial), _n_actions(out, n_actions)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        state = td.get("task_state").long().squeeze(-1)
        state = torch.where(td["is_init"].squeeze(-1), torch.full_like(state, self.initial), state)
        state = self.transitions[state, td["observation"].argmax(-1)]
        td.set(("next", "task_state"), state.unsqueeze(-1).to(torch.float32))
        td.set("action", torch.nn.functional.one_hot(self.outputs[state], self.n_actions).to(torch.float32))
        return td

    def make_tensordict_primer(self):
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer(Composite(task_state=Unbounded(shape=(1,))), reset_key="_reset", expand_specs=True)
