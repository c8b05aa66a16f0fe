"""A privileged teacher: receding-horizon box-constrained QP told the true future disturbance.

Minimises ``sum_k ||x_k||^2`` over the next ``horizon`` steps subject to ``|u| <= bound``. The cost
is quadratic and the axes decouple (scalar mass), so each axis is a small box QP, solved batched by
ADMM with a precomputed ``(P + rho I)^-1`` and warm-started from the previous plan shifted by one.
It is a training aid (DAgger labels) and a yardstick; it sees what no deployable policy may see.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_a2.envs import PlatformConfig

__all__ = ["RecedingHorizonTeacher", "TeacherPolicy"]


class RecedingHorizonTeacher:
    """Batched ADMM solver of the per-axis box QP.

    Args:
        config: the platform (scalar mass required: the axes must decouple).
        horizon: steps planned ahead.
        iterations: ADMM iterations per call once warm.
        first_iterations: iterations at an episode's first step (cold start).
        rho: ADMM penalty.

    It plans on the device of the observations it is given (its matrices are copied there once).

    Examples:
        >>> from torchrl_a2.envs import DisturbedPlatformEnv
        >>> env = DisturbedPlatformEnv(2, seed=0)
        >>> teacher = RecedingHorizonTeacher(env.config, horizon=20)
        >>> td = env.reset()
        >>> u = teacher(td["observation"], td["step_count"], env.disturbance_params)
        >>> u.shape, bool(u.abs().max() <= 2.0)
        (torch.Size([2, 3]), True)
    """

    def __init__(self, config: PlatformConfig | None = None, horizon: int = 100, iterations: int = 5,
                 first_iterations: int = 150, rho: float = 1.0):
        self.config = config = config if config is not None else PlatformConfig()
        mass = torch.as_tensor(config.mass, dtype=torch.float64)
        if mass.numel() != 1:
            raise ValueError("RecedingHorizonTeacher needs a scalar mass (the axes must decouple)")
        if horizon < 1 or iterations < 1 or first_iterations < 1 or rho <= 0:
            raise ValueError("horizon, iterations, first_iterations and rho must be positive")
        self.horizon, self.iterations, self.first_iterations, self.rho = horizon, iterations, first_iterations, rho
        dt, H = config.dt, horizon
        k = torch.arange(1, H + 1, dtype=torch.float64).view(-1, 1)
        j = torch.arange(H, dtype=torch.float64).view(1, -1)
        lower = (j < k).double()
        inv_m = 1.0 / float(mass)
        # States q_1..q_H, v_1..v_H are affine in the forces: x = free + G f.
        gq = dt * dt * (k - j - 0.5) * lower * inv_m
        gv = dt * lower * inv_m
        self.G = torch.cat([gq, gv], 0).float()  # [2H, H]
        P = (self.G.T @ self.G).double()
        self.K = torch.linalg.inv(P + rho * torch.eye(H, dtype=torch.float64)).float()
        self.k_dt = (k.flatten() * dt).float()
        self.gravity = torch.as_tensor(config.gravity, dtype=torch.float32)
        self._z = self._w = None
        self._on = {}  # device -> (G, K, k_dt, gravity, bound) there

    def _constants(self, device: torch.device) -> tuple[torch.Tensor, ...]:
        """The solver's matrices on ``device`` (the CPU ones themselves on the CPU)."""
        if device not in self._on:
            self._on[device] = tuple(t.to(device) for t in (self.G, self.K, self.k_dt, self.gravity,
                                                             self.config.bound_tensor()))
        return self._on[device]

    def reset(self) -> None:
        """Forgets the warm start (called automatically when a batch starts at step 0)."""
        self._z = self._w = None

    def future_disturbance(self, step: torch.Tensor, params: TensorDictBase) -> torch.Tensor:
        """``d`` at steps ``step .. step + H - 1`` as [B, 3, H]."""
        ahead = torch.arange(self.horizon, device=step.device).view(1, -1)
        t = (step.view(-1, 1).float() + ahead) * self.config.dt  # [B, H]
        return self.config.disturbance.value(params, t).transpose(1, 2)

    @torch.no_grad()
    def __call__(self, observation: torch.Tensor, step_count: torch.Tensor, params: TensorDictBase) -> torch.Tensor:
        B = observation.shape[0]
        G, K, k_dt, gravity, bound = self._constants(observation.device)
        bound = bound.view(1, 3, 1)
        q0, v0 = observation[:, :3].unsqueeze(-1), observation[:, 3:].unsqueeze(-1)  # [B, 3, 1]
        d = self.future_disturbance(step_count, params) - gravity.view(1, 3, 1)  # [B, 3, H]
        free = torch.cat([q0 + v0 * k_dt, v0.expand(-1, -1, self.horizon)], -1)  # [B, 3, 2H]
        e = free + d @ G.T
        c = e @ G  # gradient of 0.5 ||e + G u||^2 at u = 0
        cold = (self._z is None or self._z.shape[0] != B or self._z.device != observation.device
                or bool((step_count == 0).all()))
        if cold:
            z = torch.zeros(B, 3, self.horizon, device=observation.device)
            w = torch.zeros_like(z)
            iters = self.first_iterations
        else:
            z = torch.cat([self._z[..., 1:], self._z[..., -1:]], -1)
            w = torch.cat([self._w[..., 1:], self._w[..., -1:]], -1)
            iters = self.iterations
            fresh = (step_count.view(-1) == 0)
            if fresh.any():  # rows just reset get a cold start in the same batch
                z[fresh] = 0.0
                w[fresh] = 0.0
                iters = max(iters, self.first_iterations)
        for _ in range(iters):
            u = (self.rho * (z - w) - c) @ K.T
            z = torch.maximum(torch.minimum(u + w, bound), -bound)
            w = w + u - z
        self._z, self._w = z, w
        return z[..., 0]


class TeacherPolicy(TensorDictModuleBase):
    """The teacher as a TensorDict policy bound to one env (it reads the env's true disturbance).

    Examples:
        >>> from torchrl_a2.envs import DisturbedPlatformEnv
        >>> env = DisturbedPlatformEnv(2, seed=0)
        >>> td = env.rollout(3, TeacherPolicy(env, horizon=20))
        >>> td["action"].shape
        torch.Size([2, 3, 3])
    """

    in_keys = ["observation", "step_count"]
    out_keys = ["action"]

    def __init__(self, env, **teacher_kwargs):
        super().__init__()
        self.env = env
        self.teacher = RecedingHorizonTeacher(env.config, **teacher_kwargs)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self.teacher(tensordict["observation"], tensordict["step_count"], self.env.disturbance_params)
        tensordict.set("action", action)
        return tensordict
