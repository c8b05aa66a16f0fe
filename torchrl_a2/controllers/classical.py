"""Classical reference controllers as TensorDict policies (usable by ``env.rollout`` and collectors)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

__all__ = ["ZeroController", "SaturatedPD", "DisturbanceObserverPD", "TUNED_LEAD_DOB_PD", "lead_dob_pd",
           "observer_estimate", "mass_matrix"]


def mass_matrix(mass) -> torch.Tensor:
    """``M`` as a float32 [3, 3] tensor from a scalar mass or a 3x3 inertia matrix (nested lists).

    Examples:
        >>> mass_matrix(2.0).diagonal().tolist()
        [2.0, 2.0, 2.0]
    """
    m = torch.as_tensor(mass, dtype=torch.float32)
    return torch.eye(3) * m if m.numel() == 1 else m.reshape(3, 3)


def observer_estimate(velocity: torch.Tensor, prev_velocity: torch.Tensor, prev_action: torch.Tensor,
                      mass: torch.Tensor, gravity: torch.Tensor, dt: float) -> torch.Tensor:
    """The disturbance observer: ``d_hat = M (v_t - v_{t-1}) / dt + g - u_{t-1}``.

    The force that explains the last velocity change (exact, one step late, under the zero-order
    hold). ``mass`` is [3, 3], ``gravity`` [3]; the inputs broadcast over any leading dimensions.

    Examples:
        >>> v0, v1, u = torch.zeros(3), torch.tensor([0.1, 0.0, 0.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> observer_estimate(v1, v0, u, torch.eye(3), torch.zeros(3), 0.05).tolist()
        [1.0, 0.0, 0.0]
    """
    return (velocity - prev_velocity) @ mass.T / dt + gravity - prev_action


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

    ``lead`` ``L > 0`` extrapolates the estimate ``L`` steps ahead, ``d_hat + L (d_hat_t - d_hat_{t-1})``,
    which makes up for the estimate's one-step delay and the saturation's lag on a sinusoidal
    disturbance; the previous estimate is carried under ``("dob", "estimate")``, and the lead starts
    once two estimates exist (``step_count >= 2``). :data:`TUNED_LEAD_DOB_PD` holds the gains and lead
    tuned on validation episodes (``benchmarks/tune_dob_pd.py``), ``make_reference("dob-pd-lead")``.

    Examples:
        >>> from torchrl_a2.envs import DisturbedPlatformEnv
        >>> from torchrl_a2.evaluation import make_policy_env
        >>> policy = DisturbanceObserverPD()
        >>> env = make_policy_env(DisturbedPlatformEnv(1, seed=0), policy)  # carries the observer's state
        >>> td = env.rollout(5, policy)
        >>> est, true = td["disturbance_estimate"][0, 2], td["disturbance"][0, 1]
        >>> bool(torch.allclose(est, true, atol=1e-3))
        True
    """

    state_key = ("dob", "velocity")
    estimate_key = ("dob", "estimate")

    def __init__(self, kp: float = 0.25, kd: float = 1.0, bound: float = 2.0, dt: float = 0.05,
                 mass: float = 1.0, gravity=(0.0, 0.0, 0.0), lead: float = 0.0):
        super().__init__()
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if not lead >= 0:
            raise ValueError(f"lead must be >= 0 steps, got {lead}")
        self.kp, self.kd, self.bound, self.dt, self.lead = float(kp), float(kd), float(bound), float(dt), float(lead)
        self.register_buffer("mass", mass_matrix(mass))
        self.register_buffer("gravity", torch.as_tensor(gravity, dtype=torch.float32))
        self.in_keys = ["observation", "prev_action", "step_count", self.state_key]
        self.out_keys = ["action", "disturbance_estimate", ("next", *self.state_key)]
        if self.lead:
            self.in_keys.append(self.estimate_key)
            self.out_keys.append(("next", *self.estimate_key))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        q, v = obs[..., :3], obs[..., 3:6]
        prev_v = tensordict.get(self.state_key, None)
        first = tensordict.get("step_count", None)
        if prev_v is None:
            prev_v, first = v, torch.ones_like(v[..., :1], dtype=torch.bool)
        else:
            first = torch.zeros_like(v[..., :1], dtype=torch.bool) if first is None else first == 0
        d_hat = observer_estimate(v, prev_v, tensordict.get("prev_action"), self.mass, self.gravity, self.dt)
        d_hat = torch.where(first, torch.zeros_like(d_hat), d_hat)
        target = d_hat
        if self.lead:
            prev_d = tensordict.get(self.estimate_key, None)
            count = tensordict.get("step_count", None)
            if prev_d is not None and count is not None:
                ready = count >= 2  # two estimates exist: the first one is a placeholder zero
                target = d_hat + torch.where(ready, self.lead * (d_hat - prev_d), torch.zeros_like(d_hat))
            tensordict.set(("next", *self.estimate_key), d_hat.clone())
        u = -target - self.kp * q - self.kd * v
        tensordict.set("action", _saturate(u, self.bound))
        tensordict.set("disturbance_estimate", d_hat)
        tensordict.set(("next", *self.state_key), v.clone())
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer declaring the observer's state, for collectors."""
        keys = [self.state_key] + ([self.estimate_key] if self.lead else [])
        return TensorDictPrimer(Composite({k: Unbounded(shape=(3,)) for k in keys}), reset_key="_reset",
                                expand_specs=True)


#: DOB+PD with a lead, tuned on 200 validation episodes (seed 10000) by ``benchmarks/tune_dob_pd.py``:
#: natural frequency, damping (kp = omega_n ** 2, kd = 2 zeta omega_n) and lead in steps.
TUNED_LEAD_DOB_PD = {"omega_n": 0.6, "zeta": 1.0, "lead": 4.0}


def lead_dob_pd(omega_n: float | None = None, zeta: float | None = None, lead: float | None = None,
                **kwargs) -> DisturbanceObserverPD:
    """The tuned DOB+PD with lead (:data:`TUNED_LEAD_DOB_PD`), any of its three numbers overridden.

    Examples:
        >>> ctrl = lead_dob_pd()
        >>> round(ctrl.kp, 3), round(ctrl.kd, 3), ctrl.lead
        (0.36, 1.2, 4.0)
    """
    tuned = TUNED_LEAD_DOB_PD
    w = tuned["omega_n"] if omega_n is None else float(omega_n)
    z = tuned["zeta"] if zeta is None else float(zeta)
    return DisturbanceObserverPD(kp=w * w, kd=2 * z * w, lead=tuned["lead"] if lead is None else float(lead), **kwargs)
