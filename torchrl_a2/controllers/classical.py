"""Classical reference controllers as TensorDict policies (usable by ``env.rollout`` and collectors)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

__all__ = ["ZeroController", "SaturatedPD", "DisturbanceObserverPD"]


def _saturate(u: torch.Tensor, bound: float) -> torch.Tensor:
    return u.clamp(-bound, bound)


class ZeroController(TensorDictModuleBase):
    """Applies no control: ``action = 0``.

    Examples:
        >>> from torchrl_a2.envs import DisturbedPlatformEnv
        >>> td = DisturbedPlatformEnv(2, seed=0).rollout(3, ZeroController())
        >>> td["action"].abs().sum().item()
        0.0
    """

    in_keys = ["observation"]
    out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        tensordict.set("action", obs.new_zeros(*obs.shape[:-1], 3))
        return tensordict


class SaturatedPD(TensorDictModuleBase):
    """``u = clip(-kp q - kd v)``; defaults ``omega_n = 1, zeta = 2`` (kp 1.0, kd 4.0).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.tensor([[1.0, 0, 0, 0, 0, 0]]), batch_size=[1])
        >>> SaturatedPD()(td)["action"]
        tensor([[-1., -0., -0.]])
    """

    in_keys = ["observation"]
    out_keys = ["action"]

    def __init__(self, kp: float = 1.0, kd: float = 4.0, bound: float = 2.0):
        super().__init__()
        self.kp, self.kd, self.bound = float(kp), float(kd), float(bound)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        u = -self.kp * obs[..., :3] - self.kd * obs[..., 3:6]
        tensordict.set("action", _saturate(u, self.bound))
        return tensordict


class DisturbanceObserverPD(TensorDictModuleBase):
    """Disturbance observer + PD: ``u = clip(-d_hat - kp q - kd v)``.

    ``d_hat = M (v_t - v_{t-1}) / dt + g - u_{t-1}`` is the force that explains the last velocity
    change (exact, one step late, under the zero-order hold). Defaults ``omega_n = 0.5, zeta = 1``
    (kp 0.25, kd 1.0). The previous velocity is carried as policy state under
    ``("dob", "velocity")`` (written to ``("next", ...)`` like a recurrent state); at the first step
    of an episode (``step_count == 0`` or the key absent) the estimate is zero.
    Writes ``action`` and ``disturbance_estimate``.

    Examples:
        >>> from torchrl_a2.envs import DisturbedPlatformEnv
        >>> env = DisturbedPlatformEnv(1, seed=0)
        >>> td = env.rollout(5, DisturbanceObserverPD())
        >>> est, true = td["disturbance_estimate"][0, 2], td["disturbance"][0, 1]
        >>> bool(torch.allclose(est, true, atol=1e-3))
        True
    """

    state_key = ("dob", "velocity")

    def __init__(self, kp: float = 0.25, kd: float = 1.0, bound: float = 2.0, dt: float = 0.05,
                 mass: float = 1.0, gravity=(0.0, 0.0, 0.0)):
        super().__init__()
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.kp, self.kd, self.bound, self.dt = float(kp), float(kd), float(bound), float(dt)
        m = torch.as_tensor(mass, dtype=torch.float32)
        self.register_buffer("mass", torch.eye(3) * m if m.numel() == 1 else m.reshape(3, 3))
        self.register_buffer("gravity", torch.as_tensor(gravity, dtype=torch.float32))
        self.in_keys = ["observation", "prev_action", "step_count", self.state_key]
        self.out_keys = ["action", "disturbance_estimate", ("next", *self.state_key)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        q, v = obs[..., :3], obs[..., 3:6]
        prev_v = tensordict.get(self.state_key, None)
        first = tensordict.get("step_count", None)
        if prev_v is None:
            prev_v, first = v, torch.ones_like(v[..., :1], dtype=torch.bool)
        else:
            first = torch.zeros_like(v[..., :1], dtype=torch.bool) if first is None else first == 0
        d_hat = (v - prev_v) @ self.mass.T / self.dt + self.gravity - tensordict.get("prev_action")
        d_hat = torch.where(first, torch.zeros_like(d_hat), d_hat)
        u = -d_hat - self.kp * q - self.kd * v
        tensordict.set("action", _saturate(u, self.bound))
        tensordict.set("disturbance_estimate", d_hat)
        tensordict.set(("next", *self.state_key), v.clone())
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer declaring the observer's state, for collectors."""
        return TensorDictPrimer(Composite({self.state_key: Unbounded(shape=(3,))}), reset_key="_reset", expand_specs=True)
