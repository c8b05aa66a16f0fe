"""Training an :class:`~torchrl_a2.modules.AxisMooreNet` by imitating a continuous DOB-net (DAgger).

Every iteration the machine regulates fresh episodes in the differentiable closed loop
(:func:`~torchrl_a2.training.closed_loop_norms`); the continuous net, run on the same observations
and applied actions, labels every step with its action, and the machine is fitted to those labels
(mean squared error), the gradient running through its states straight through their rounding and
not through the dynamics. A machine learned from the task loss alone (the gradient through the
dynamics) levels off near R 1.9 however many state units it has (``benchmarks/memory_bounds.py``);
the per-step labels carry what its memory has to hold. Once imitation has laid the memory out, a
finetune with the task loss added (``task_weight``: the smooth regulation error of
:func:`~torchrl_a2.training.backprop.regulation_loss`, the whole loss then differentiated through the
dynamics) regulates better than the teacher's labels alone take it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
import math
from pathlib import Path

import torch

from torchrl_a2.controllers.hybrid import axis_modes
from torchrl_a2.core.devices import on_device, resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import evaluation_episodes, regulation_window
from torchrl_a2.modules import AxisMooreNet, BalancedTernaryQuantizer, DOBNet
from torchrl_a2.training.backprop import BackpropConfig, closed_loop_norms, regulation_loss
from torchrl_a2.training.common import (ResumableState, evaluation_metrics, isolated_rng, make_logger, require_lr_range,
                                        require_positive)
from torchrl_a2.training.loop import CosineSchedule, LoopSettings, Recipe, train

__all__ = ["AxisImitationConfig", "imitate_axis_machine", "fit_axis_observation_quantizer", "fit_hybrid_machine_inputs"]

TASK = BackpropConfig()  # the task loss's temperature and max weight


@dataclass(frozen=True)
class AxisImitationConfig:
    """Recipe of :func:`imitate_axis_machine`.

    Args:
        iterations: gradient steps, each on ``episodes`` fresh closed-loop episodes of 200 steps.
        lr, lr_min: Adam's learning rate, cosine-decayed to ``lr_min``.
        grad_clip: gradient-norm clip.
        eval_every: iterations between evaluations (R on ``eval_episodes`` fixed episodes of
            ``eval_seed``, through the TorchRL env); the best evaluated machine is the one returned.
        checkpoint_every: iterations between resumable saves.
        seed: seeds the iterations' episodes (``seed * 1_000_003 + iteration``).
        mode_weight: for a net with modes (:class:`~torchrl_a2.modules.HybridMooreNet`), the weight
            of the cross-entropy of its mode against the teacher's regime
            (:func:`~torchrl_a2.controllers.hybrid.axis_modes` of the label) beside the action error.
        task_weight: weight of the task loss beside the imitation loss, 0 for none; above 0 the
            gradient runs through the dynamics too. The task loss is
            :func:`~torchrl_a2.training.backprop.regulation_loss` over R's window
            (:func:`~torchrl_a2.evaluation.regulation_window`), with :class:`BackpropConfig`'s
            temperature and max weight.
    """

    iterations: int = 1500
    episodes: int = 64
    lr: float = 1e-3
    lr_min: float = 5e-5
    grad_clip: float = 1.0
    eval_every: int = 100
    eval_episodes: int = 200
    eval_seed: int = 10_000
    checkpoint_every: int = 100
    seed: int = 0
    task_weight: float = 0.0
    mode_weight: float = 0.0

    def __post_init__(self):
        require_positive(self, "iterations", "episodes", "eval_every", "eval_episodes", "checkpoint_every")
        for name in ("task_weight", "mode_weight"):
            w = getattr(self, name)
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {w!r}")
        require_lr_range(self)


def fit_axis_observation_quantizer(teacher: DOBNet, code_width: int = 8, episodes: int = 200, seed: int = 2,
                                   platform: PlatformConfig | None = None) -> BalancedTernaryQuantizer:
    """A balanced-ternary OQ of one axis's ``[position, velocity]``, fitted on the closed loop of
    ``teacher`` (``episodes`` episodes of ``seed``, the three axes pooled).

    Examples:
        >>> from torchrl_a2.modules import DOBNetConfig
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> oq = fit_axis_observation_quantizer(net, code_width=6, episodes=4)
        >>> oq.in_features, oq.code_width
        (2, 6)
    """
    platform = platform if platform is not None else PlatformConfig()
    env = evaluation_episodes(episodes, seed=seed, config=platform, device=next(teacher.parameters()).device)
    seen = []

    def step(observation, prev_action, state):
        seen.append(observation)
        features, state = teacher.observe_sequence(observation.unsqueeze(1), prev_action.unsqueeze(1), state)
        return teacher.act(features[:, 0]), state

    with torch.no_grad():
        closed_loop_norms(step, env.reset()["observation"], env.disturbance_params, platform)
    x = torch.stack(seen, 1)
    axis = torch.stack([x[..., :3], x[..., 3:]], -1).reshape(-1, 2).cpu()
    return BalancedTernaryQuantizer.fit(axis, code_width, role="observation")


def _teacher_closed_loop(teacher: DOBNet, episodes: int, seed: int, platform: PlatformConfig):
    """``(observation [E, T, 6], applied action [E, T, 3])`` of ``teacher``'s closed loop."""
    env = evaluation_episodes(episodes, seed=seed, config=platform, device=next(teacher.parameters()).device)
    seen, applied = [], []
    bound = platform.bound_tensor(env.device)

    def step(observation, prev_action, state):
        seen.append(observation)
        features, state = teacher.observe_sequence(observation.unsqueeze(1), prev_action.unsqueeze(1), state)
        action = teacher.act(features[:, 0])
        applied.append(torch.maximum(torch.minimum(action, bound), -bound))
        return action, state

    with torch.no_grad():
        closed_loop_norms(step, env.reset()["observation"], env.disturbance_params, platform)
    return torch.stack(seen, 1).cpu(), torch.stack(applied, 1).cpu()


def fit_hybrid_machine_inputs(teacher: DOBNet, code_width: int = 9, episodes: int = 200, seed: int = 2,
                              platform: PlatformConfig | None = None):
    """What a :class:`~torchrl_a2.modules.HybridMooreNet` starts from, read off ``teacher``'s closed
    loop (``episodes`` episodes of ``seed``, the axes pooled): ``(OQ, scale, law)``, the balanced-ternary
    code of the scaled ``[q, v, d_hat]`` (scale: their standard deviations), and the least-squares law
    of the steps where the teacher is linear (:func:`~torchrl_a2.controllers.hybrid.axis_modes`).

    Examples:
        >>> from torchrl_a2.modules import DOBNetConfig
        >>> net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> oq, scale, law = fit_hybrid_machine_inputs(net, code_width=6, episodes=4)
        >>> oq.in_features, scale.shape, law.shape
        (3, torch.Size([3]), torch.Size([5]))
    """
    from torchrl_a2.controllers.classical import mass_matrix
    from torchrl_a2.controllers.hybrid import LINEAR, axis_modes, hybrid_features

    platform = platform if platform is not None else PlatformConfig()
    obs, applied = _teacher_closed_loop(teacher, episodes, seed, platform)
    prev = torch.cat([torch.zeros_like(applied[:, :1]), applied[:, :-1]], 1)
    z = hybrid_features(obs, prev, mass_matrix(platform.mass), torch.as_tensor(platform.gravity, dtype=torch.float32),
                        platform.dt)[:, 2:]  # the first two steps have no full observer history
    z = z.reshape(-1, 4)
    scale = z[:, :3].std(0).clamp_min(1e-6)
    oq = BalancedTernaryQuantizer.fit(z[:, :3] / scale, code_width, role="observation")
    linear = axis_modes(applied[:, 2:], float(platform.bound_tensor().min())).reshape(-1) == LINEAR
    if int(linear.sum()) < 10:
        raise ValueError(f"the teacher is linear on {int(linear.sum())} steps, too few to fit the law")
    x = torch.cat([z[linear], torch.ones(int(linear.sum()), 1)], 1).double()
    law = torch.linalg.lstsq(x, applied[:, 2:].reshape(-1)[linear].double()[:, None]).solution[:, 0].float()
    return oq, scale.float(), law


def _labelled_step(net, teacher: DOBNet, config: AxisImitationConfig, bound: torch.Tensor, losses: list):
    """The closed-loop step of :func:`imitate_axis_machine`: ``net`` acts, ``teacher`` labels the
    step (after the same observations and applied actions), the step's loss goes into ``losses``."""
    def step(observation, prev_action, carried):
        machine_state, teacher_state = (None, None) if carried is None else carried
        if not config.task_weight:  # imitation alone: not through the dynamics
            observation, prev_action = observation.detach(), prev_action.detach()
        with torch.no_grad():  # the label: the teacher's action after the same observations and actions
            features, teacher_state = teacher.observe_sequence(observation.detach().unsqueeze(1),
                                                               prev_action.detach().unsqueeze(1), teacher_state)
            target = torch.maximum(torch.minimum(teacher.act(features[:, 0]), bound), -bound)
        action, machine_state, codes = net.step(observation, prev_action, machine_state)
        loss = (action - target).pow(2).mean()
        if config.mode_weight:  # the mode's cross-entropy against the teacher's regime
            regime = axis_modes(target, float(bound.min()))
            loss = loss + config.mode_weight * torch.nn.functional.cross_entropy(
                codes["mode_logits"].reshape(-1, 3), regime.reshape(-1))
        losses.append(loss)
        return action, (machine_state, teacher_state)
    return step


class _AxisImitationRecipe(Recipe):
    """Fresh closed-loop episodes each iteration; the loss is the mean per-step imitation error (and,
    weighted, the task loss through the dynamics)."""

    def __init__(self, net, teacher: DOBNet, config: AxisImitationConfig, platform: PlatformConfig, name: str,
                 device: torch.device):
        self.net, self.config, self.platform, self.name, self.device = net, config, platform, name, device
        self.losses: list[torch.Tensor] = []
        self.step = _labelled_step(net, teacher, config, platform.bound_tensor(device), self.losses)

    def loss(self, data, iteration: int, update: int) -> torch.Tensor:
        config, platform = self.config, self.platform
        env = DisturbedPlatformEnv(config.episodes, platform, device=self.device,
                                   seed=config.seed * 1_000_003 + iteration)
        self.losses.clear()
        self.frames = (iteration + 1) * config.episodes * platform.max_steps
        norms = closed_loop_norms(self.step, env.reset()["observation"], env.disturbance_params, platform)
        loss = torch.stack(self.losses).mean()
        if config.task_weight:
            window = regulation_window(platform.max_steps)
            loss = loss + config.task_weight * regulation_loss(norms, window, TASK.temperature, TASK.max_weight)
        return loss

    def evaluate(self) -> dict:
        with torch.no_grad():
            return evaluation_metrics(self.net.policy, self.platform, self.config.eval_episodes,
                                      self.config.eval_seed, self.device)


@isolated_rng
def imitate_axis_machine(net: AxisMooreNet, teacher: DOBNet, run_dir, config: AxisImitationConfig | None = None,
                         platform: PlatformConfig | None = None, logger: str | None = "csv", progress: bool = True,
                         resume: bool = True, name: str = "axis_imitation", device=None) -> dict:
    """Trains ``net`` in place to act as ``teacher`` does (left unchanged); returns the best evaluation.

    Writes ``run_dir/<name>_state.pt`` (resumable, atomic) and logs under ``run_dir/logs``. At the
    end ``net`` holds the weights of its best evaluation (lowest R).

    Examples:
        >>> import tempfile
        >>> from torchrl_a2.modules import AxisMooreNetConfig, DOBNetConfig
        >>> teacher = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
        >>> oq = fit_axis_observation_quantizer(teacher, code_width=6, episodes=4)
        >>> net = AxisMooreNet(oq, AxisMooreNetConfig(state_units=3, cells=(16,), action_cells=(8,)))
        >>> cfg = AxisImitationConfig(iterations=2, episodes=4, eval_every=1, eval_episodes=4)
        >>> out = imitate_axis_machine(net, teacher, tempfile.mkdtemp(), cfg, logger=None, progress=False)
        >>> out["iteration"] in (1, 2), sorted(out)[:2]
        (True, ['episodes', 'eval_R'])
    """
    device = resolve_device(device)
    config = config if config is not None else AxisImitationConfig()
    platform = platform if platform is not None else PlatformConfig()
    net.to(device)
    teacher = on_device(teacher, device)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    state = ResumableState(run_dir / f"{name}_state.pt", f"{name}_state",
                           {name: asdict(config), "net": net.config.to_dict(), "observation": net.oq.to_config(),
                            "platform": platform.to_dict()}, device)
    params = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=config.lr)
    torch.manual_seed(config.seed)
    settings = LoopSettings(config.iterations, 1, config.grad_clip, config.eval_every, config.checkpoint_every,
                            best=("eval_R", "min"))
    result = train(_AxisImitationRecipe(net, teacher, config, platform, name, device), net, optimizer, settings,
                   schedule=CosineSchedule(config.lr, config.lr_min, config.iterations),
                   state=state, resume=resume, logger=make_logger(logger, run_dir / "logs", name), progress=progress)
    if result.best is None:
        raise RuntimeError(f"{name}: no evaluation was recorded (iterations {config.iterations})")
    return {**result.best, "history": result.history}  # ``net`` holds the best weights
