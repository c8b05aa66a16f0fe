"""What :func:`~torchrl_a2.explain.explain` needs to know of a user's env and policy, checked once.

Reads the env's specs (any TorchRL ``EnvBase``: ``GymEnv``, ``TransformedEnv``, batched or not) for
the vector observation and the action, and refuses what the explanation cannot handle, naming the
key and what is supported. Runs a policy deterministically in an env, one episode per env row.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, MultiCategorical, MultiOneHot, OneHot
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.utils import get_primers_from_module

from torchrl_a2.core.progress import rollout_bar
from torchrl_a2.errors import A2Error
from torchrl_a2.modules.moore_net import ActionLevels

__all__ = ["ExplainInputError", "EnvInterface", "read_env", "check_actions", "policy_env", "rollout_episodes",
           "valid_steps"]


class ExplainInputError(A2Error, ValueError):
    """An env, policy or option :func:`~torchrl_a2.explain.explain` cannot explain (the message says why)."""


@dataclass(frozen=True)
class EnvInterface:
    """The keys and the action choices of an env: its vector observation and its action."""

    observation_key: str
    observation_size: int
    action_key: str
    actions: ActionLevels
    batch: int


FLATTEN_HINT = ("flatten a Dict observation's entries into one float vector first (e.g. torchrl's "
                "CatTensors(in_keys=[...], out_key='observation')) and an image into features")


def _vector_observation(env: EnvBase, observation_key: str | None) -> tuple[str, int]:
    spec = env.observation_spec
    keys = [k for k in spec.keys(True, True) if not (isinstance(k, tuple) and k[0] == "next")]
    if observation_key is None:
        if "observation" not in spec.keys():
            raise ExplainInputError(f"the env has no 'observation' entry (it has {keys}): pass observation_key= "
                                    f"naming its float vector observation, or {FLATTEN_HINT}")
        observation_key = "observation"
    if observation_key not in spec.keys(True):
        raise ExplainInputError(f"the env has no observation entry {observation_key!r} (it has {keys})")
    leaf = spec[observation_key]
    if isinstance(leaf, Composite):  # a gymnasium Dict space, or a nested observation
        raise ExplainInputError(f"observation {observation_key!r} is a Dict (Composite) of "
                                f"{list(leaf.keys(True, True))}: only one float vector observation [*batch, D] is "
                                f"supported; {FLATTEN_HINT}")
    shape = leaf.shape[len(env.batch_size):]
    if len(shape) != 1 or not leaf.dtype.is_floating_point:
        raise ExplainInputError(
            f"observation {observation_key!r} has shape {list(shape)} and dtype {leaf.dtype}: only a float vector "
            f"observation [*batch, D] is supported ({FLATTEN_HINT}, e.g. with FlattenObservation)")
    return observation_key, int(shape[0])


#: Discrete specs that subclass the supported ones but hold several choices per step.
_MULTI = (MultiOneHot, MultiCategorical, Binary)
SUPPORTED_ACTIONS = ("supported are one-hot and categorical discrete actions (one choice of n >= 2 a step: a "
                     "one-hot of shape [n] or a categorical of shape []) and bounded float (Box) vector actions")


def _action_levels(env: EnvBase, levels: int) -> tuple[str, ActionLevels]:
    keys = list(env.action_keys)
    if len(keys) != 1:
        raise ExplainInputError(f"the env has {len(keys)} action entries {keys}; one action entry is supported")
    key = keys[0]
    spec = env.full_action_spec[key]
    shape = list(spec.shape[len(env.batch_size):])
    what = f"action {key!r} has a spec {type(spec).__name__} of shape {shape}"
    if isinstance(spec, _MULTI):
        raise ExplainInputError(f"{what}: several discrete choices a step cannot be quantized; {SUPPORTED_ACTIONS}")
    try:
        if isinstance(spec, OneHot) and len(shape) == 1:
            return key, ActionLevels("one_hot", n=int(shape[0]))
        if isinstance(spec, Categorical) and not shape:  # one int a step (the machine net writes no [1] axis)
            return key, ActionLevels("categorical", n=int(spec.n))
        if isinstance(spec, Bounded) and spec.dtype.is_floating_point and len(shape) == 1:
            low, high = spec.space.low, spec.space.high
            low, high = low.reshape(-1, low.shape[-1])[0], high.reshape(-1, high.shape[-1])[0]
            if not bool(torch.isfinite(low).all() and torch.isfinite(high).all()):
                raise ExplainInputError(f"action {key!r} is a Box with infinite bounds: bound it (e.g. ClipTransform)")
            return key, ActionLevels.box(low, high, levels)
    except ExplainInputError:
        raise
    except ValueError as err:  # ActionLevels' own check: fewer than 2 choices, or a Box with low >= high
        raise ExplainInputError(f"{what} that cannot be quantized: {err}") from err
    raise ExplainInputError(f"{what}: {SUPPORTED_ACTIONS}")


def read_env(env: EnvBase, observation_key: str | None = None, action_levels: int = 9) -> EnvInterface:
    """The observation and action of ``env``, refused by name where unsupported."""
    if not isinstance(env, EnvBase):
        raise ExplainInputError(f"env must be a TorchRL EnvBase (e.g. GymEnv('CartPole-v1')), got {type(env).__name__}")
    obs_key, size = _vector_observation(env, observation_key)
    action_key, actions = _action_levels(env, action_levels)
    return EnvInterface(obs_key, size, action_key, actions, max(int(env.batch_size.numel()), 1))


def check_actions(action: torch.Tensor, action_key) -> None:
    """Refuses NaN or infinite actions of the policy, naming the key and how many."""
    if action.is_floating_point() and not bool(torch.isfinite(action).all()):
        bad = int((~torch.isfinite(action)).sum())
        raise ExplainInputError(f"the policy wrote NaN or infinite values under {action_key!r} ({bad} of "
                                f"{action.numel()} entries): explain a policy whose actions are finite")


def policy_env(env: EnvBase, *modules) -> EnvBase:
    """``env`` with ``InitTracker`` and the primers of ``modules`` (recurrent states) where it lacks them."""
    transforms = [] if "is_init" in env.observation_spec.keys() else [InitTracker()]
    for module in modules:
        primers = get_primers_from_module(module, warn=False)
        parts = [] if primers is None else list(primers) if isinstance(primers, Compose) else [primers]
        for primer in parts:  # a module with several recurrent states has several primers
            if not all(k in env.observation_spec.keys(True) for k in primer.primers.keys(True)):
                transforms.append(primer)
    # auto_unwrap=False: a user's TransformedEnv is wrapped as it is, not taken apart
    return TransformedEnv(env, Compose(*transforms), auto_unwrap=False) if transforms else env


def valid_steps(td: TensorDict) -> torch.Tensor:
    """``[E, T]`` mask of each row's steps up to and including its first ``done``."""
    done = td["next", "done"].reshape(td.shape).long()
    return (done.cumsum(1) - done) == 0


def rollout_episodes(env: EnvBase, module, episodes: int, seed: int | None, max_steps: int) -> TensorDict:
    """``episodes`` episodes of ``module`` acting deterministically in ``env`` (``env`` already has
    the module's primers), as one ``[E, T]`` TensorDict with ``valid`` (:func:`valid_steps`).
    ``env.set_seed(seed)`` first. Refuses episodes that do not end within ``max_steps``."""
    n = max(int(env.batch_size.numel()), 1)
    if episodes % n:
        raise ExplainInputError(f"episodes ({episodes}) must be a multiple of the env's batch size ({n})")
    if seed is not None:
        env.set_seed(seed)
    chunks = []
    with rollout_bar(episodes * max_steps) as bar, torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in range(episodes // n):
            td = (env.rollout(max_steps, module, callback=bar) if n == 1
                  else _rollout_until_every_row_ended(env, module, max_steps, bar))
            bar.finish_rollout((i + 1) * n * max_steps)
            chunks.append(td.reshape(n, td.shape[-1]))
    steps = max(c.shape[-1] for c in chunks)
    chunks = [_pad(c, steps) for c in chunks]
    td = torch.cat(chunks, 0)
    td["valid"] = valid_steps(td) & td["_pad_valid"]
    if not bool((td["next", "done"].reshape(td.shape) & td["_pad_valid"]).any()):
        raise ExplainInputError(f"no episode ended within max_steps={max_steps}: an env whose episodes never end "
                                "needs a step cap (e.g. torchrl's StepCounter(max_steps) transform) or a larger "
                                "max_steps")
    return td


def _rollout_until_every_row_ended(env: EnvBase, module, max_steps: int, bar) -> TensorDictBase:
    """``env.rollout(max_steps, module, break_when_any_done=False)``, stopped at the step where every
    row has ended once: what comes after is masked out, and with a step cap far above the episodes'
    length (1000 against parity's 20 steps) it was most of the work. TorchRL's rollout either stops at
    the first end, runs on to ``max_steps``, or (``break_when_all_done``) stops stepping ended rows
    without resetting them, which an env such as gymnasium's vector env refuses; so this is its
    loop, stepping and resetting done rows as it does, with that one stop added."""
    carry, steps, ended = env.reset(), [], None
    for t in range(max_steps):
        carry.update(module(carry))
        if t == max_steps - 1:  # the last step is not reset, as in TorchRL's rollout
            step = env.step(carry)
        else:
            step, carry = env.step_and_maybe_reset(carry)
        steps.append(step)
        bar(env, step)
        done = step["next", "done"].reshape(env.batch_size)
        ended = done if ended is None else ended | done.to(ended.device)
        if bool(ended.all()):
            break
    # as TorchRL's rollout stacks (lazily where steps hold different keys, e.g. entries only a reset writes)
    return LazyStackedTensorDict.maybe_dense_stack(steps, len(env.batch_size))


def _pad(td: TensorDict, steps: int) -> TensorDict:
    """``td`` ``[N, t]`` padded to ``[N, steps]`` by repeating its last step, ``_pad_valid`` marking the real ones."""
    n, t = td.shape
    td = td.clone()
    td["_pad_valid"] = torch.ones(n, t, dtype=torch.bool)
    if t == steps:
        return td
    tail = td[:, -1:].expand(n, steps - t).clone()
    tail["_pad_valid"] = torch.zeros(n, steps - t, dtype=torch.bool)
    return torch.cat([td, tail], 1)
