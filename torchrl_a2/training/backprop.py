"""Finetuning by backpropagation through the known dynamics (analytic policy gradient).

The policy still sees only its own inputs; the loss differentiates the closed loop through
:func:`~torchrl_a2.envs.platform_step`: mean ``||x||`` over the episode plus a soft maximum of
``||x||`` over the regulation window, i.e. the reward and a smooth regulation error.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import torch

from torchrl_a2.core.devices import resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig, platform_step
from torchrl_a2.training.common import ResumableState, evaluation_metrics, isolated_rng, make_logger, require_positive
from torchrl_a2.training.loop import CosineSchedule, LoopSettings, Recipe, train

__all__ = ["BackpropConfig", "closed_loop_norms", "regulation_loss", "backprop_finetune"]


@dataclass(frozen=True)
class BackpropConfig:
    """Recipe of the analytic-policy-gradient finetuning."""

    iterations: int = 1500
    episodes: int = 256
    lr: float = 3e-4
    lr_min: float = 1e-5
    window: tuple[int, int] = (150, 200)
    max_weight: float = 1.0
    temperature: float = 0.05
    grad_clip: float = 1.0
    eval_every: int = 100
    eval_episodes: int = 200
    eval_seed: int = 10_000
    checkpoint_every: int = 50
    seed: int = 1

    def __post_init__(self):
        require_positive(self, "iterations", "episodes", "eval_every", "checkpoint_every")
        if not 0 <= self.window[0] <= self.window[1]:
            raise ValueError(f"window must satisfy 0 <= start <= stop, got {self.window}")
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")


def closed_loop_norms(step_fn: Callable, observation: torch.Tensor, params, platform: PlatformConfig) -> torch.Tensor:
    """Differentiable closed-loop rollout: ``||x(t)||`` for t = 0..T as [E, T + 1].

    ``step_fn(observation, prev_action, state) -> (action, state)`` is the policy step (state None
    at t = 0); the env's saturation is applied to its action.
    """
    bound = platform.bound_tensor(observation.device)
    inv_m = platform.inverse_mass(observation.device)
    gravity = torch.as_tensor(platform.gravity, dtype=observation.dtype, device=observation.device)
    q, v = observation[:, :3], observation[:, 3:]
    prev = torch.zeros_like(q)
    state, norms = None, [observation.norm(dim=-1)]
    for k in range(platform.max_steps):
        action, state = step_fn(torch.cat([q, v], -1), prev, state)
        u = torch.maximum(torch.minimum(action, bound), -bound)
        t = torch.full((q.shape[0],), k * platform.dt, device=q.device)
        q, v = platform_step(q, v, u + platform.disturbance.value(params, t), platform.dt, inv_m, gravity)
        prev = u
        norms.append(torch.cat([q, v], -1).norm(dim=-1))
    return torch.stack(norms, 1)


def regulation_loss(norms: torch.Tensor, window: tuple[int, int], temperature: float,
                    max_weight: float = 1.0) -> torch.Tensor:
    """Mean ``||x||`` over t = 1..T plus ``max_weight`` times a soft maximum of ``||x||`` over
    ``window`` (inclusive; the smooth regulation error), from :func:`closed_loop_norms`' ``[E, T + 1]``.

    Examples:
        >>> round(regulation_loss(torch.tensor([[9.0, 1.0, 3.0]]), (1, 2), temperature=1e-3).item(), 3)
        5.0
    """
    lo, hi = window
    soft_max = temperature * torch.logsumexp(norms[:, lo:hi + 1] / temperature, dim=1)
    return norms[:, 1:].mean() + max_weight * soft_max.mean()


def _dobnet_step(net):
    def step(observation, prev_action, state):
        features, state = net.observe_sequence(observation.unsqueeze(1), prev_action.unsqueeze(1), state)
        return net.act(features[:, 0]), state
    return step


class _BackpropRecipe(Recipe):
    """Fresh episodes each iteration; the loss is :func:`regulation_loss` of the differentiable closed loop."""

    def __init__(self, step_fn: Callable, policy, config: BackpropConfig, platform: PlatformConfig, name: str,
                 device: torch.device):
        self.step_fn, self.policy, self.config, self.platform = step_fn, policy, config, platform
        self.name, self.device, self.frames = name, device, 0
        self.env = DisturbedPlatformEnv(config.episodes, platform, device=device, seed=config.seed)

    def loss(self, data, iteration: int, update: int):
        td = self.env.reset()
        norms = closed_loop_norms(self.step_fn, td["observation"], self.env.disturbance_params, self.platform)
        self.frames += norms.shape[0] * self.platform.max_steps
        lo, hi = self.config.window
        loss = regulation_loss(norms, self.config.window, self.config.temperature, self.config.max_weight)
        return loss, {"train_R": norms[:, lo:hi + 1].max(1).values.mean().item()}

    def evaluate(self) -> dict:
        return evaluation_metrics(self.policy, self.platform, self.config.eval_episodes, self.config.eval_seed,
                                  self.device)

    def postfix(self, record: dict, summary: dict) -> dict:
        return {"loss": f"{record['loss']:.3f}", "R": f"{summary.get('eval_R', float('nan')):.3f}"}

    def state_dict(self) -> dict:
        return {"frames": self.frames, "env_rng": self.env._generator.get_state()}

    def load_state_dict(self, payload: dict) -> None:
        self.frames = payload["frames"]
        self.env._generator.set_state(payload["env_rng"])


@isolated_rng
def backprop_finetune(net, run_dir, config: BackpropConfig | None = None, platform: PlatformConfig | None = None,
                      step_fn: Callable | None = None, policy=None, params=None, logger: str | None = "csv",
                      progress: bool = True, resume: bool = True, name: str = "backprop", device=None) -> dict:
    """Finetunes ``net`` in place through the dynamics; returns the last evaluation summary.

    ``step_fn`` defaults to the DOB-net's own step (``net.observe_sequence`` + ``net.act``);
    ``policy`` (the TensorDict policy evaluated periodically) defaults to ``net.policy``;
    ``params``, the parameters updated, to every parameter of ``net`` that requires grad.

    Args:
        device: where the env and the net live (``cpu``, ``auto``, ``cuda[:N]``); CPU results are
            unchanged. ``net`` is moved there in place (``step_fn`` and ``policy``
            must run on ``net``'s modules, as the defaults do).

    Examples:
        >>> import tempfile
        >>> from torchrl_a2.modules import DOBNet, DOBNetConfig
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> cfg = BackpropConfig(iterations=1, episodes=2, eval_episodes=2)
        >>> out = backprop_finetune(net, tempfile.mkdtemp(), cfg, logger=None, progress=False)
        >>> "eval_R" in out
        True
    """
    device = resolve_device(device)
    config = config if config is not None else BackpropConfig()
    platform = platform if platform is not None else PlatformConfig()
    net.to(device)
    step_fn = step_fn if step_fn is not None else _dobnet_step(net)
    policy = policy if policy is not None else net.policy
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    net_config = net.config.to_dict() if hasattr(net, "config") and hasattr(net.config, "to_dict") else {}
    state_config = {name: asdict(config), "net": net_config, "platform": platform.to_dict()}
    if params is None:
        params = [p for p in net.parameters() if p.requires_grad]
    else:  # a state saved while other parameters were updated is not resumed
        params = list(params)
        state_config["updated_tensors"] = len(params)
    state = ResumableState(run_dir / f"{name}_state.pt", f"{name}_state", state_config, device)
    optimizer = torch.optim.Adam(params, lr=config.lr)
    torch.manual_seed(config.seed)
    recipe = _BackpropRecipe(step_fn, policy, config, platform, name, device)
    settings = LoopSettings(config.iterations, 1, config.grad_clip, config.eval_every, config.checkpoint_every)
    return train(recipe, net, optimizer, settings,
                 schedule=CosineSchedule(config.lr, config.lr_min, config.iterations), state=state, resume=resume,
                 logger=make_logger(logger, run_dir / "logs", name), progress=progress).summary
