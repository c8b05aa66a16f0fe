"""How well an extracted machine, run ALONE in the env, reproduces the policy it explains.

The machine acts (it never asks the policy); the policy runs alongside on the very observations of
the machine's loop, its recurrent state carried, and a step *agrees* when both pick the same choice
(the same discrete action, or the same level of each continuous action entry). Only the steps of
each episode up to its first end count. The policy's own return is measured on the same episodes
(same env seed) in its own closed loop.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_a2.modules.moore_net import ActionLevels

from .envs import policy_env, rollout_episodes

__all__ = ["machine_fidelity", "episode_returns"]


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


def episode_returns(td) -> torch.Tensor:
    """The return of each row of a rollout ``[E, T]`` over its valid steps."""
    reward = td["next", "reward"].reshape(*td.shape, -1).sum(-1)
    return (reward * td["valid"]).sum(1)


def _mean_ci(x: torch.Tensor) -> tuple[float, float, float]:
    """Mean and a normal 95% interval over the entries (episodes)."""
    x = x.double()
    mean = float(x.mean())
    half = 1.96 * float(x.std(unbiased=True)) / math.sqrt(len(x)) if len(x) > 1 else float("nan")
    return mean, mean - half, mean + half


def machine_fidelity(machine, policy, env, actions: ActionLevels, action_key, episodes: int, seed: int,
                     max_steps: int) -> dict:
    """Agreement (with a 95% interval over episodes), fallback share and both returns on ``episodes``
    episodes from ``seed`` (see the module's docstring). ``machine`` is a
    :class:`~torchrl_a2.analysis.MachinePolicy` (or any module writing ``machine_fallback``)."""
    beside = _Beside(policy, machine, action_key)
    run = rollout_episodes(policy_env(env, beside), beside, episodes, seed, max_steps)
    valid = run["valid"]
    same = (actions.index_of(_as_float(run[action_key], actions)) ==
            actions.index_of(_as_float(run["policy_action"], actions))).all(-1).reshape(valid.shape)
    per_episode = (same & valid).sum(1).double() / valid.sum(1).clamp_min(1)
    agreement, low, high = _mean_ci(per_episode)
    fallback = float((run["machine_fallback"].reshape(valid.shape) & valid).sum()) / max(int(valid.sum()), 1)
    own = rollout_episodes(policy_env(env, policy), policy, episodes, seed, max_steps)
    m_ret, p_ret = episode_returns(run), episode_returns(own)
    m_mean, p_mean = float(m_ret.double().mean()), float(p_ret.double().mean())
    return {"episodes": episodes, "seed": seed, "steps": int(valid.sum()),
            "agreement": agreement, "agreement_ci95": [max(low, 0.0), min(high, 1.0)],
            "step_agreement": float((same & valid).sum()) / max(int(valid.sum()), 1),
            "fallback": fallback, "machine_return": m_mean, "policy_return": p_mean,
            "return_ratio": m_mean / p_mean if p_mean != 0 else float("nan"),
            "machine_episode_length": float(valid.sum(1).double().mean()),
            "policy_episode_length": float(own["valid"].sum(1).double().mean())}


def _as_float(action: torch.Tensor, actions: ActionLevels) -> torch.Tensor:
    return action if actions.kind == "categorical" else action.to(torch.float32)
