"""How well an extracted machine, run ALONE in the env, reproduces the policy it explains.

The machine acts (it never asks the policy); the policy runs alongside on the very observations of
the machine's loop (and the actions the machine applied), its recurrent state carried, and a step
*agrees* when both pick the same choice (the same discrete action, or the same level of each
continuous action entry). Only the steps of each episode up to its first end count. The policy's
own return is measured on the same episodes (same env seed) in its own closed loop.

Both loops run through :func:`run_episodes`: on the platform (a
:class:`~torchrl_a2.envs.PlatformConfig`) that is :func:`~torchrl_a2.evaluation.evaluate`'s own
fixed-seed episodes, and the record adds the regulation error R of both; in any other TorchRL env
it is :func:`~torchrl_a2.explain.envs.rollout_episodes`.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_a2.envs import PlatformConfig
from torchrl_a2.modules.moore_net import ActionLevels

from .envs import policy_env, rollout_episodes

__all__ = ["machine_fidelity", "episode_returns", "mean_return", "run_episodes", "same_level"]


class _Beside(TensorDictModuleBase):
    """The policy on the machine's observations (its action kept as ``policy_action``), then the machine acts."""

    def __init__(self, policy, machine, action_key):
        super().__init__()
        self.policy, self.machine, self.action_key = policy, machine, action_key
        self.in_keys = list(dict.fromkeys([*policy.in_keys, *machine.in_keys]))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, *machine.out_keys, "policy_action"]))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.policy(td)
        td.set("policy_action", td.get(self.action_key).clone())
        return self.machine(td)


def run_episodes(module, where, episodes: int, seed: int, max_steps: int) -> tuple[TensorDictBase, torch.Tensor | None]:
    """``module`` acting deterministically on ``episodes`` episodes of ``seed``: the rollout ``[E, T]``
    with ``valid`` (each row's steps up to its first end), and the regulation error ``[E]`` on the
    platform (``where`` a :class:`~torchrl_a2.envs.PlatformConfig`: :func:`~torchrl_a2.evaluation.evaluate`'s
    episodes, which never end early), else ``None`` (``where`` any TorchRL env)."""
    if isinstance(where, PlatformConfig):
        from torchrl_a2.evaluation import evaluate

        res = evaluate(module, where, episodes=episodes, seed=seed, return_trajectories=True)
        td = res.rollout
        td["valid"] = torch.ones(td.shape, dtype=torch.bool)
        return td, res.regulation_error
    return rollout_episodes(policy_env(where, module), module, episodes, seed, max_steps), None


def same_level(actions: ActionLevels):
    """``match(a, b) -> bool [..., k]``: whether two actions pick the same level of each entry."""
    def match(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return actions.index_of(_as_float(a, actions)) == actions.index_of(_as_float(b, actions))
    return match


def episode_returns(td) -> torch.Tensor:
    """The return of each row of a rollout ``[E, T]`` over its valid steps."""
    reward = td["next", "reward"].reshape(*td.shape, -1).sum(-1)
    return (reward * td["valid"]).sum(1)


def mean_return(module, env, episodes: int, seed: int, max_steps: int) -> float:
    """The mean return of ``module`` acting alone on ``episodes`` episodes of ``seed`` in ``env``; a
    NaN return is ``-inf``, so that it never wins a comparison of validation returns."""
    run, _ = run_episodes(module, env, episodes, seed, max_steps)
    value = float(episode_returns(run).double().mean())
    return value if value == value else -float("inf")


def _mean_ci(x: torch.Tensor) -> tuple[float, float, float]:
    """Mean and a normal 95% interval over the entries (episodes)."""
    x = x.double()
    mean = float(x.mean())
    half = 1.96 * float(x.std(unbiased=True)) / math.sqrt(len(x)) if len(x) > 1 else float("nan")
    return mean, mean - half, mean + half


def machine_fidelity(machine, policy, where, match, action_key, episodes: int, seed: int, max_steps: int) -> dict:
    """Agreement (with a 95% interval over episodes), fallback share and both returns on ``episodes``
    episodes from ``seed`` (see the module's docstring); on the platform also both R.

    ``machine``: a module writing ``action_key`` and ``machine_fallback`` (a
    :class:`~torchrl_a2.explain.MachinePolicy`, or one run per factor, whose fallback is per factor);
    ``match``: an :class:`~torchrl_a2.modules.moore_net.ActionLevels` or ``match(a, b) -> bool [..., k]``
    per action entry. A step agrees when every entry does; ``entry_agreement`` counts entries (for a
    machine shared by independent factors, one entry per factor: its own steps)."""
    match = same_level(match) if isinstance(match, ActionLevels) else match
    beside = _Beside(policy, machine, action_key)
    run, m_err = run_episodes(beside, where, episodes, seed, max_steps)
    valid = run["valid"]
    entries = match(run[action_key], run["policy_action"]).reshape(*valid.shape, -1)
    same = entries.all(-1)
    per_episode = (same & valid).sum(1).double() / valid.sum(1).clamp_min(1)
    agreement, low, high = _mean_ci(per_episode)
    steps = max(int(valid.sum()), 1)
    fell = run["machine_fallback"].reshape(*valid.shape, -1).double().mean(-1)
    own, p_err = run_episodes(policy, where, episodes, seed, max_steps)
    m_ret, p_ret = episode_returns(run), episode_returns(own)
    m_mean, p_mean = float(m_ret.double().mean()), float(p_ret.double().mean())
    out = {"episodes": episodes, "seed": seed, "steps": int(valid.sum()),
           "agreement": agreement, "agreement_ci95": [max(low, 0.0), min(high, 1.0)],
           "step_agreement": float((same & valid).sum()) / steps,
           "entry_agreement": float((entries & valid.unsqueeze(-1)).sum()) / (steps * entries.shape[-1]),
           "fallback": float((fell * valid).sum()) / steps, "machine_return": m_mean, "policy_return": p_mean,
           "return_ratio": m_mean / p_mean if p_mean != 0 else float("nan"),
           "machine_episode_length": float(valid.sum(1).double().mean()),
           "policy_episode_length": float(own["valid"].sum(1).double().mean())}
    if m_err is not None:
        out.update(R=float(m_err.mean()), policy_R=float(p_err.mean()))
    return out


def _as_float(action: torch.Tensor, actions: ActionLevels) -> torch.Tensor:
    return action if actions.kind == "categorical" else action.to(torch.float32)
