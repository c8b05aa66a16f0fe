"""Planted Moore machines observed through many raw codes: test and benchmark data.

A small *logical* machine (states, observation symbols, a random transition function, one
action per state) is hidden behind many raw codes: every logical state owns a pool of raw
hidden codes and every symbol a pool of raw observation codes, each drawn with a Zipf-like
skew (a few codes seen often, most rarely), as a quantized network's codes are. The raw
successor is a deterministic function of (raw state, raw observation), as for a real
network, so the data never contradicts itself.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_a2.keys import ACTION_CODE, HIDDEN_CODE, INITIAL_HIDDEN_CODE, OBSERVATION_CODE

from ._codes import unique_rows

__all__ = ["SyntheticMachine", "synthetic_machine_data"]


@dataclass
class SyntheticMachine:
    """The recorded data of a planted machine and the truth behind it.

    Attributes:
        data: rollouts ``[E, T]`` in the package's layout (``observation_code``,
            ``hidden_code``, ``action_code``, ``initial_hidden_code``, ``action``).
        n_states: number of logical states (the planted machine is minimal by construction:
            states sharing an action differ in the action of their successor on every symbol).
        transition: ``[n_states, n_symbols]`` logical successor.
        state_action: ``[n_states]`` index into ``action_codes``.
        action_codes: ``[n_actions, Da]``.
        hidden_pool, hidden_pool_state: all raw hidden codes and their logical state
            (the initial code, all zeros, is the last row, state -1).
        observation_pool, observation_pool_symbol: raw observation codes and their symbol.
        decode_action: maps action codes ``[*B, Da]`` to the ``action`` values of the data.
    """

    data: TensorDict
    n_states: int
    transition: np.ndarray
    state_action: np.ndarray
    action_codes: np.ndarray
    hidden_pool: np.ndarray
    hidden_pool_state: np.ndarray
    observation_pool: np.ndarray
    observation_pool_symbol: np.ndarray
    decode_action: Callable[[torch.Tensor], torch.Tensor]

    @property
    def n_actions(self) -> int:
        return len(np.unique(self.state_action))


def _random_unique_codes(rng: np.random.Generator, n: int, width: int, forbid_zero: bool) -> np.ndarray:
    codes = rng.integers(-1, 2, size=(n, width), dtype=np.int8)
    while True:
        uniq, inverse = unique_rows(codes)
        dup = np.ones(n, dtype=bool)
        dup[np.unique(inverse, return_index=True)[1]] = False
        if forbid_zero:
            dup |= ~codes.any(1)
        if not dup.any():
            return codes
        codes[dup] = rng.integers(-1, 2, size=(int(dup.sum()), width), dtype=np.int8)


def _zipf_cdf(n: int, exponent: float) -> np.ndarray:
    weights = 1.0 / np.arange(1, n + 1) ** exponent
    cdf = np.cumsum(weights)
    return cdf / cdf[-1]


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser: a fixed pseudo-random function of uint64 arrays."""
    x = x.astype(np.uint64)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _planted_machine(rng, n_states, n_actions, n_symbols):
    if n_actions > n_states:
        raise ValueError(f"n_actions ({n_actions}) cannot exceed n_states ({n_states})")
    state_action = np.concatenate([np.arange(n_actions),
                                   rng.permutation(np.resize(rng.permutation(n_actions), n_states - n_actions))])
    state_action = state_action[: n_states]
    transition = rng.integers(0, n_states, size=(n_states, n_symbols))
    # Distinguishability: a state sharing its action with earlier states moves, on every
    # symbol, to a state whose action differs from theirs, so any shared raw observation in
    # the data separates them and the planted machine is the minimum.
    for s in range(n_states):
        earlier = np.flatnonzero(state_action[:s] == state_action[s])
        if not len(earlier):
            continue
        for x in range(n_symbols):
            taken = set(state_action[transition[earlier, x]].tolist())
            allowed = np.flatnonzero(~np.isin(state_action, list(taken)))
            if not len(allowed):
                raise ValueError("too few actions to keep the planted machine minimal")
            transition[s, x] = rng.choice(allowed)
    return state_action, transition


def synthetic_machine_data(
    n_states: int = 100,
    n_actions: int = 80,
    n_symbols: int = 16,
    n_episodes: int = 400,
    n_steps: int = 200,
    hidden_codes_per_state: int = 400,
    observation_codes_per_symbol: int = 1800,
    zipf_exponent: float = 1.0,
    hidden_width: int = 32,
    observation_width: int = 64,
    action_width: int = 4,
    initial_state: bool = True,
    seed: int = 0,
) -> SyntheticMachine:
    """Rollouts of a planted minimal Moore machine seen through sparse, skewed raw codes.

    The defaults give data of the A² paper's size: 400 episodes x 200 steps, about 17,000
    distinct raw hidden codes (each seen about 5 times on average, the commonest code of a
    state far more often), about 16,000 raw observation codes and 80 actions, hiding a
    minimal machine of 100 states over 16 observation symbols.

    Each state draws the symbol it reads next from its own Dirichlet(0.5) preference, so
    the logical machine itself is only partly exercised per state.

    Args:
        n_states, n_actions, n_symbols: size of the planted machine.
        n_episodes, n_steps: size of the recorded data.
        hidden_codes_per_state, observation_codes_per_symbol: raw code pool sizes.
        zipf_exponent: skew of the raw code frequencies within a pool.
        hidden_width, observation_width, action_width: code widths.
        initial_state: record ``initial_hidden_code`` (all zeros, behaving like state 0,
            with no recorded action) before step 0.
        seed: seed of every random choice.

    Examples:
        >>> synth = synthetic_machine_data(n_states=6, n_actions=4, n_episodes=3, n_steps=5, seed=1)
        >>> synth.data.batch_size
        torch.Size([3, 5])
    """
    if 3 ** action_width < n_actions:
        raise ValueError(f"action_width {action_width} gives only {3 ** action_width} codes for {n_actions} actions")
    rng = np.random.default_rng(seed)
    state_action, transition = _planted_machine(rng, n_states, n_actions, n_symbols)
    digits = rng.choice(3 ** action_width, size=n_actions, replace=False)
    action_codes = np.stack([(digits // 3 ** k) % 3 for k in range(action_width)], 1).astype(np.int8) - 1
    symbol_pref = rng.dirichlet(np.full(n_symbols, 0.5), size=n_states).cumsum(1)
    symbol_pref[:, -1] = 1.0
    pools = _raw_pools(rng, n_states, n_symbols, hidden_codes_per_state, observation_codes_per_symbol,
                       hidden_width, observation_width, zipf_exponent)
    hidden_ids, obs_ids = _walk(rng, pools, symbol_pref, transition, n_episodes, n_steps)
    action_index = state_action[pools.hidden_state[hidden_ids]]
    data = _recorded_data(pools, hidden_ids, obs_ids, action_codes[action_index], initial_state)
    return SyntheticMachine(data, n_states, transition, state_action, action_codes, pools.hidden,
                            pools.hidden_state, pools.observation, pools.observation_symbol, _decode_action)


@dataclass
class _Pools:
    """The raw code pools of a planted machine and how the walk draws from them."""

    hidden: np.ndarray  # every raw hidden code, the initial (all zeros) last
    hidden_state: np.ndarray  # the logical state of each (-1 for the initial code)
    observation: np.ndarray
    observation_symbol: np.ndarray
    hidden_perm: np.ndarray  # [n_states, per state]: a random order of each state's pool
    observation_perm: np.ndarray  # [n_symbols, per symbol]
    hidden_cdf: np.ndarray  # the Zipf-like skew within a state's pool
    observation_cdf: np.ndarray
    salt: np.uint64  # of the deterministic raw successor


def _raw_pools(rng, n_states, n_symbols, hidden_codes_per_state, observation_codes_per_symbol,
               hidden_width, observation_width, zipf_exponent) -> _Pools:
    """Draws each state's pool of raw hidden codes and each symbol's pool of raw observation codes."""
    n_hidden_pool = n_states * hidden_codes_per_state
    hidden_pool = _random_unique_codes(rng, n_hidden_pool, hidden_width, forbid_zero=True)
    hidden_pool = np.concatenate([hidden_pool, np.zeros((1, hidden_width), dtype=np.int8)])
    hidden_pool_state = np.concatenate([np.repeat(np.arange(n_states), hidden_codes_per_state), [-1]])
    observation_pool = _random_unique_codes(rng, n_symbols * observation_codes_per_symbol, observation_width, False)
    observation_pool_symbol = np.repeat(np.arange(n_symbols), observation_codes_per_symbol)
    # A random order of each pool, so that frequent codes are not the lowest raw ids.
    hidden_perm = rng.permuted(np.arange(n_hidden_pool).reshape(n_states, -1), axis=1)
    obs_perm = rng.permuted(np.arange(len(observation_pool)).reshape(n_symbols, -1), axis=1)
    return _Pools(hidden_pool, hidden_pool_state, observation_pool, observation_pool_symbol, hidden_perm, obs_perm,
                  _zipf_cdf(hidden_codes_per_state, zipf_exponent),
                  _zipf_cdf(observation_codes_per_symbol, zipf_exponent), np.uint64(rng.integers(1, 2 ** 62)))


def _walk(rng, pools: _Pools, symbol_pref, transition, n_episodes: int, n_steps: int):
    """The raw hidden and observation ids ``[n_episodes, n_steps]`` of the recorded episodes."""
    hidden_ids = np.empty((n_episodes, n_steps), dtype=np.int64)
    obs_ids = np.empty((n_episodes, n_steps), dtype=np.int64)
    logical = np.zeros(n_episodes, dtype=np.int64)  # the initial code behaves like state 0
    raw = np.full(n_episodes, len(pools.hidden) - 1, dtype=np.int64)
    n_obs_pool = np.uint64(len(pools.observation))
    per_state = pools.hidden_perm.shape[1]
    for t in range(n_steps):
        symbol = (rng.random(n_episodes)[:, None] > symbol_pref[logical]).sum(1)
        obs = pools.observation_perm[symbol, np.searchsorted(pools.observation_cdf, rng.random(n_episodes))]
        logical = transition[logical, symbol]
        # The raw successor depends only on (raw state, raw observation): deterministic.
        u = _mix64(raw.astype(np.uint64) * n_obs_pool + obs.astype(np.uint64) + pools.salt)
        u = (u >> np.uint64(11)).astype(np.float64) / float(2 ** 53)
        raw = pools.hidden_perm[logical, np.minimum(np.searchsorted(pools.hidden_cdf, u), per_state - 1)]
        hidden_ids[:, t], obs_ids[:, t] = raw, obs
    return hidden_ids, obs_ids


def _decode_action(code: torch.Tensor) -> torch.Tensor:
    """A stand-in decoder: 2 N per trit on the first three trits."""
    code = torch.as_tensor(code, dtype=torch.float32)
    out = 2.0 * code[..., :3]
    if out.shape[-1] < 3:
        out = torch.cat([out, out.new_zeros(out.shape[:-1] + (3 - out.shape[-1],))], -1)
    return out


def _recorded_data(pools: _Pools, hidden_ids, obs_ids, action_codes: np.ndarray, initial_state: bool) -> TensorDict:
    """The rollouts ``[E, T]`` in the package's layout, from the raw ids and the emitted action codes."""
    n_episodes, n_steps = hidden_ids.shape
    action_code = torch.from_numpy(action_codes)
    fields = {
        OBSERVATION_CODE: torch.from_numpy(pools.observation[obs_ids]),
        HIDDEN_CODE: torch.from_numpy(pools.hidden[hidden_ids]),
        ACTION_CODE: action_code,
        "action": _decode_action(action_code),
    }
    if initial_state:
        # [E, T] TensorDicts hold per-episode codes expanded over the steps (step 0 is read).
        hidden_width = pools.hidden.shape[1]
        fields[INITIAL_HIDDEN_CODE] = torch.zeros(n_episodes, 1, hidden_width, dtype=torch.int8).expand(
            n_episodes, n_steps, hidden_width)
    return TensorDict(fields, batch_size=[n_episodes, n_steps])
