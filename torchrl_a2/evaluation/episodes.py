"""Episodes -> metrics: per-episode reward and regulation error on fixed-seed episodes."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.utils import get_primers_from_module

from torchrl_a2.core.devices import on_device, resolve_device
from torchrl_a2.core.progress import StepProgress, rollout_bar
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig

__all__ = ["EvaluationResult", "evaluate", "evaluation_episodes", "regulation_error", "regulation_window",
           "make_policy_env", "state_trajectory"]


def make_policy_env(env: EnvBase, policy) -> TransformedEnv:
    """Wraps ``env`` with ``InitTracker`` and the policy's tensordict primers (recurrent states)."""
    primers = get_primers_from_module(policy, warn=False) if isinstance(policy, torch.nn.Module) else None
    transforms = [InitTracker()] + ([primers] if primers is not None else [])
    return TransformedEnv(env, Compose(*transforms))


def state_trajectory(rollout: TensorDictBase) -> torch.Tensor:
    """``x(t)`` for ``t = 0..T`` as [E, T + 1, 6] from a rollout [E, T]."""
    return torch.cat([rollout["observation"][:, :1], rollout["next", "observation"]], 1)


def regulation_error(states: torch.Tensor, start: int = 150, stop: int = 200) -> torch.Tensor:
    """``R = max ||x(t)||`` over ``start <= t <= stop`` from states [E, T + 1, 6] (the paper's regulation error)."""
    if states.dim() != 3 or states.shape[-1] != 6:
        raise ValueError(f"states must have shape [episodes, steps + 1, 6], got {tuple(states.shape)}")
    if states.shape[1] <= stop:
        raise ValueError(f"states cover t = 0..{states.shape[1] - 1}, need t up to {stop}")
    return states[:, start:stop + 1].norm(dim=-1).max(1).values


def regulation_window(steps: int) -> tuple[int, int]:
    """The steps ``(start, stop)`` over which :func:`evaluate` takes R in episodes of ``steps``
    steps: the last quarter, ``(150, 200)`` for the platform's 200.

    Examples:
        >>> regulation_window(200), regulation_window(40)
        ((150, 200), (30, 40))
    """
    return 150 * steps // 200, steps


def evaluation_episodes(episodes: int, seed: int = 0, config: PlatformConfig | None = None,
                        chunk: int = 0, device=None) -> DisturbedPlatformEnv:
    """The env of :func:`evaluate`'s chunk ``chunk`` of fixed-seed episodes (``episodes`` of them).

    Chunk ``i`` gets its own seed, so a chunk's episodes do not depend on the chunk size before it;
    code that runs a policy outside ``evaluate`` (e.g. through the differentiable step) uses this
    to get the same episodes.

    Examples:
        >>> evaluation_episodes(4, seed=0).batch_size
        torch.Size([4])
    """
    return DisturbedPlatformEnv(episodes, config, device=resolve_device(device), seed=seed * 1_000_003 + chunk)


@dataclass
class EvaluationResult:
    """Per-episode metrics of one policy on fixed-seed episodes.

    Attributes:
        reward: [E] summed reward per episode.
        regulation_error: [E] R per episode.
        rollout: the full rollout TensorDict [E, T] when trajectories were requested, else None.
    """

    reward: torch.Tensor
    regulation_error: torch.Tensor
    action_saturation: torch.Tensor
    rollout: TensorDictBase | None = None
    seed: int = 0
    meta: dict = field(default_factory=dict)

    def summary(self) -> dict:
        def stats(x: torch.Tensor) -> dict:
            x = x.double()
            return {
                "mean": x.mean().item(),
                "median": x.median().item(),
                "std": x.std().item() if x.numel() > 1 else 0.0,
                "q10": x.quantile(0.1).item(),
                "q90": x.quantile(0.9).item(),
            }

        return {
            "episodes": int(self.reward.numel()),
            "seed": self.seed,
            "reward": stats(self.reward),
            "regulation_error": stats(self.regulation_error),
            "saturated_fraction": self.action_saturation.double().mean().item(),
            **self.meta,
        }


def evaluate(
    policy,
    env_or_config: EnvBase | PlatformConfig | None = None,
    episodes: int = 1000,
    seed: int = 0,
    batch_size: int = 1000,
    return_trajectories: bool = False,
    deterministic: bool = True,
    device=None,
    progress: bool = False,
) -> EvaluationResult:
    """Runs ``episodes`` full episodes of ``policy`` and measures reward and regulation error.

    With a config (or ``None`` for the defaults) the episodes are drawn from ``seed`` in chunks of
    ``batch_size``: the same seed gives the same initial states and disturbance patterns whatever
    the policy, so policies compare on identical episodes. With an env, its own batch is used
    (``episodes`` must then be a multiple of it) after ``env.set_seed(seed)``.
    ``policy`` may also be a function ``env -> policy`` for policies bound to their env (the
    privileged teacher reads the env's true disturbance): it is called once per chunk.

    ``device`` (``cpu``, ``auto``, ``cuda[:N]``) is where the env steps and the policy runs: a
    policy whose parameters live elsewhere runs as a copy moved there (the caller's module is not
    moved). The episodes are the same on every device (the env draws them on a CPU generator) and
    the result's tensors are on the CPU. With an env, the env's own device is used.
    ``progress`` shows a bar over the env steps, with their rate and the time left.

    Examples:
        >>> from torchrl_a2.controllers import SaturatedPD
        >>> res = evaluate(SaturatedPD(), episodes=8, seed=0)
        >>> res.regulation_error.shape
        torch.Size([8])
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    make, chunk, steps, device = _episode_chunks(env_or_config, episodes, seed, batch_size, resolve_device(device))
    # Moved once (a copy when it lives elsewhere): every chunk runs the same module.
    policy = on_device(policy, device) if isinstance(policy, torch.nn.Module) else policy
    exploration = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with rollout_bar(episodes * steps, "evaluate", progress) as bar:
        chunks = [_run_chunk(policy, make(i, min(chunk, episodes - i * chunk)), exploration, return_trajectories, bar)
                  for i in range(math.ceil(episodes / chunk))]
    rewards, errors, saturation, rollouts = zip(*chunks)
    rollout = torch.cat(rollouts, 0) if return_trajectories else None
    return EvaluationResult(torch.cat(rewards).cpu(), torch.cat(errors).cpu(), torch.cat(saturation).cpu(), rollout, seed)


def _episode_chunks(env_or_config, episodes: int, seed: int, batch_size: int, device):
    """``(make, chunk, steps, device)``: ``make(i, n)`` is the env of chunk ``i`` (``n`` episodes),
    ``chunk`` the episodes per chunk, ``steps`` those of an episode and ``device`` where they run. An env is seeded here and reused by every
    chunk; a config gets fresh fixed-seed episodes per chunk (:func:`evaluation_episodes`)."""
    if isinstance(env_or_config, EnvBase):
        base = env_or_config
        device = base.device if base.device is not None else device
        chunk = base.batch_size.numel()
        if episodes % chunk:
            raise ValueError(f"episodes ({episodes}) must be a multiple of the env batch size ({chunk})")
        base.set_seed(seed)
        return (lambda i, n: base), chunk, _steps_of(base), device
    config = env_or_config if env_or_config is not None else PlatformConfig()
    if not isinstance(config, PlatformConfig):
        raise ValueError(f"env_or_config must be an EnvBase or a PlatformConfig, got {type(config).__name__}")
    make = lambda i, n: evaluation_episodes(n, seed, config, i, device)  # noqa: E731
    return make, min(batch_size, episodes), config.max_steps, device


def _steps_of(base_env: EnvBase) -> int:
    """The steps of one of ``base_env``'s episodes."""
    return base_env.config.max_steps if hasattr(base_env, "config") else 200


def _run_chunk(policy, base_env: EnvBase, exploration, keep_rollout: bool, bar: StepProgress):
    """One chunk's episodes: ``(reward [n], R [n], saturated fraction [n], rollout on the CPU or None)``."""
    # A function ``env -> policy`` is bound to this chunk's env (the privileged teacher reads it).
    chunk_policy = policy if isinstance(policy, torch.nn.Module) else policy(base_env)
    env = make_policy_env(base_env, chunk_policy)
    steps = _steps_of(base_env)
    target = bar.done + steps * base_env.batch_size.numel()
    with torch.no_grad(), set_exploration_type(exploration):
        td = env.rollout(steps, chunk_policy, break_when_any_done=False, callback=bar)
    bar.finish_rollout(target)
    reward = td["next", "reward"].sum((1, 2))
    error = regulation_error(state_trajectory(td), *regulation_window(steps))
    bound = td["next", "prev_action"].abs().amax().clamp_min(1e-6)
    saturation = (td["next", "prev_action"].abs() >= 0.999 * bound).float().mean((1, 2))
    return reward, error, saturation, (td.cpu() if keep_rollout else None)
