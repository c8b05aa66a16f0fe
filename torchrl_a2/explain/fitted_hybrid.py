"""The hybrid controller read off a DOB-net: its per-axis modes, their switching and their feedback laws.

The DOB-net's control sits at saturation most of the time and switches axis by axis, with short
continuous corrections around each switch. :func:`fit_hybrid` reads that off the network's closed
loop as a :class:`~torchrl_a2.controllers.HybridController`:

* modes: per axis, saturated low, linear and saturated high (:func:`~torchrl_a2.controllers.hybrid.axis_modes`
  of the network's action). Per-axis modes rather than key states: the key machine's states are
  the corners of the action box, which these three modes per axis already name, and the extracted
  machine is not yet faithful enough to drive a controller (its fidelity is in ``machine/summary.json``);
* feedback: in the linear mode, an affine law fitted by least squares to the network's action on
  that axis's position, velocity, disturbance estimate and its change; in a saturated mode the
  saturation itself;
* switching: for each axis and each mode it leaves from, a multinomial logistic guard on the same
  features, fitted to the network's next mode.

The fit is then refined in ``rounds`` of imitation on the controller's own closed loop (DAgger:
the network, fed the controller's observations and previous actions, labels the steps), and the
round that regulates best on the validation episodes is kept. The network never acts.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from torchrl_a2.core.artifacts import SCHEMA_VERSION, atomic_write_json, save_torch
from torchrl_a2.core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_a2.core.devices import module_device, resolve_device
from torchrl_a2.controllers.classical import mass_matrix
from torchrl_a2.controllers.hybrid import AXIS_MODES, FEATURES, LINEAR, HybridController, axis_modes, hybrid_features
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.evaluation import evaluate, evaluation_episodes
from torchrl_a2.presets import check_int_options, config_from_section

__all__ = ["HybridConfig", "fit_affine_law", "fit_guards", "network_actions", "fit_hybrid", "run_hybrid",
           "save_hybrid", "load_hybrid", "load_hybrid_checkpoint"]

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class HybridConfig:
    """The hybrid stage's settings (a run config's ``hybrid`` section).

    Args:
        episodes: closed-loop episodes of the network recorded to fit on, and per imitation round.
        seed: their seed (round ``k`` records ``seed + k``).
        rounds: imitation rounds on the controller's own closed loop after the first fit.
        validation_episodes, validation_seed: the episodes that pick the round kept.
        level: the saturation level, a fraction of the bound, that makes a step saturated.
        min_steps: fewest recorded steps a mode needs to be fitted; fewer is refused.
        figure_episodes: episodes whose modes are kept for the report's figure.
        enabled: whether ``torchrl-a2 pipeline`` runs the stage (``torchrl-a2 hybrid`` always does).

    Examples:
        >>> HybridConfig.from_dict({"rounds": 1}).episodes
        400
        >>> HybridConfig(min_steps=0)
        Traceback (most recent call last):
        ...
        ValueError: hybrid.min_steps must be a positive int, got 0
    """

    episodes: int = 400
    seed: int = 40000
    rounds: int = 2
    validation_episodes: int = 200
    validation_seed: int = 10000
    level: float = 0.9
    min_steps: int = 50
    figure_episodes: int = 200
    enabled: bool = True

    @classmethod
    def from_dict(cls, section: dict | None) -> "HybridConfig":
        return config_from_section(cls, section, "hybrid")

    def __post_init__(self):
        check_int_options(self, "hybrid", positive=("episodes", "validation_episodes", "min_steps", "figure_episodes"),
                          non_negative=("seed", "rounds", "validation_seed"))
        if not isinstance(self.enabled, bool):
            raise ValueError(f"hybrid.enabled must be true or false, got {self.enabled!r}")
        if not 0 < float(self.level) < 1:
            raise ValueError(f"hybrid.level must be in (0, 1), got {self.level!r}")


def _count_check(count: int, min_steps: int, what: str) -> None:
    if count < min_steps:
        raise ValueError(f"{what} has {count} recorded steps, fewer than the {min_steps} needed to fit it "
                         f"(hybrid.min_steps): record more episodes (hybrid.episodes), or leave the stage out of "
                         f"the pipeline with \"hybrid\": {{\"enabled\": false}}")


def fit_affine_law(features: torch.Tensor, modes: torch.Tensor, actions: torch.Tensor, min_steps: int = 50):
    """Least-squares affine law ``[3, 5]`` of each axis's linear mode (gains on :data:`FEATURES`, offset).

    ``features`` [N, 3, 4], ``modes`` [N, 3], ``actions`` [N, 3]. The fit's quality is measured on
    the controller it goes into (``fit_hybrid``'s report).
    """
    law = torch.zeros(3, 5)
    for axis in range(3):
        mask = modes[:, axis] == LINEAR
        _count_check(int(mask.sum()), min_steps, f"axis {AXES[axis]}, mode {AXIS_MODES[LINEAR]!r},")
        x = torch.cat([features[mask, axis], torch.ones(int(mask.sum()), 1)], 1).double()
        y = actions[mask, axis].double()
        law[axis] = torch.linalg.lstsq(x, y[:, None]).solution[:, 0].float()
    return law


def fit_guards(features: torch.Tensor, prev_modes: torch.Tensor, modes: torch.Tensor, min_steps: int = 50,
               l2: float = 1e-4):
    """Multinomial logistic guards per axis and mode left: ``(weight [3, 3, 4, 3], bias [3, 3, 3])``.

    ``features`` [N, 3, 4] at step ``t``, ``prev_modes`` [N, 3] the modes at ``t - 1``, ``modes`` [N, 3]
    the modes to predict. Fitted by L-BFGS from zero on standardized features (deterministic).
    """
    weight, bias = torch.zeros(3, 3, 4, 3), torch.zeros(3, 3, 3)
    for axis in range(3):
        for mode in range(3):
            mask = prev_modes[:, axis] == mode
            _count_check(int(mask.sum()), min_steps, f"axis {AXES[axis]}, switching from {AXIS_MODES[mode]!r},")
            x, y = features[mask, axis].double(), modes[mask, axis]
            mu, sd = x.mean(0), x.std(0).clamp_min(1e-6)
            xn = (x - mu) / sd
            w = torch.zeros(4, 3, dtype=torch.float64, requires_grad=True)
            b = torch.zeros(3, dtype=torch.float64, requires_grad=True)
            opt = torch.optim.LBFGS([w, b], max_iter=200, line_search_fn="strong_wolfe")

            def closure():
                opt.zero_grad()
                loss = torch.nn.functional.cross_entropy(xn @ w + b, y) + l2 * (w ** 2).sum()
                loss.backward()
                return loss
            opt.step(closure)
            with torch.no_grad():
                weight[axis, mode] = (w / sd[:, None]).float()
                bias[axis, mode] = (b - (mu / sd) @ w).float()
    return weight, bias


@torch.no_grad()
def network_actions(net, observation: torch.Tensor, prev_action: torch.Tensor, bound: float) -> torch.Tensor:
    """The DOB-net's actions [E, T, 3] on given whole episodes (its memory from zero at each start),
    computed where the net lives and returned where the inputs are."""
    device = module_device(net) or observation.device
    features, _ = net.observe_sequence(observation.to(device), prev_action.to(device))
    return net.act(features).clamp(-bound, bound).to(observation.device)


def _bound(platform: PlatformConfig) -> float:
    bound = platform.bound_tensor()
    if not bool((bound == bound[0]).all()):
        raise ValueError(f"the hybrid controller needs one action_bound for every axis, got {platform.action_bound!r}")
    return float(bound[0])


class _Data:
    """Aggregated fitting data: features, previous modes, modes and actions, flattened over steps."""

    def __init__(self):
        self.parts = []

    def add(self, features, prev_modes, modes, actions):
        self.parts.append((features.flatten(0, 1), prev_modes.flatten(0, 1), modes.flatten(0, 1),
                           actions.flatten(0, 1)))

    def tensors(self):
        return [torch.cat(t) for t in zip(*self.parts)]


def _previous(modes: torch.Tensor) -> torch.Tensor:
    """Modes at ``t - 1`` ([E, T, 3]), the linear mode before the first step."""
    return torch.cat([torch.full_like(modes[:, :1], LINEAR), modes[:, :-1]], 1)


def fit_hybrid(net, config: HybridConfig | dict | None = None, platform: PlatformConfig | None = None,
               progress: bool = True, device=None) -> tuple[HybridController, dict]:
    """Reads a :class:`HybridController` off ``net`` (a DOB-net): ``(controller, fit report)``.

    The closed loops run on ``device`` (``cpu``, ``auto``, ``cuda[:N]``); the least-squares fits of
    the laws and guards run on the CPU, so the controller returned lives there.

    The report holds each round's validation R, the round kept, the kept law's residuals per axis
    and mode and its guards' accuracy per axis and mode left, both on the network's own closed loop.
    """
    cfg = config if isinstance(config, HybridConfig) else HybridConfig.from_dict(config)
    platform = platform if platform is not None else PlatformConfig()
    device = resolve_device(device)
    bound, mass = _bound(platform), mass_matrix(platform.mass)
    gravity = torch.as_tensor(platform.gravity, dtype=torch.float32)

    def features_of(td):
        return hybrid_features(td["observation"], td["prev_action"], mass, gravity, platform.dt)

    bar = tqdm(total=cfg.rounds + 1, desc="hybrid fit", disable=not progress)
    recorded = evaluate(net.policy, platform, cfg.episodes, cfg.seed, return_trajectories=True, device=device).rollout
    net_actions = recorded["action"].clamp(-bound, bound)
    net_modes = axis_modes(net_actions, bound, cfg.level)
    net_features = features_of(recorded)
    data = _Data()
    data.add(net_features, _previous(net_modes), net_modes, net_actions)
    rounds, best = [], None
    for k in range(cfg.rounds + 1):
        feats, prev, modes, actions = data.tensors()
        law = fit_affine_law(feats, modes, actions, cfg.min_steps)
        weight, bias = fit_guards(feats, prev, modes, cfg.min_steps)
        ctrl = HybridController(law, weight, bias, bound=bound, dt=platform.dt, mass=mass, gravity=gravity)
        val = evaluate(ctrl, platform, cfg.validation_episodes, cfg.validation_seed, device=device)
        r = float(val.regulation_error.mean())
        rounds.append({"round": k, "steps": int(feats.shape[0]), "validation_R": r,
                       "validation_reward": float(val.reward.mean())})
        if best is None or r < best[0]:
            best = (r, k, ctrl)
        bar.update()
        bar.set_postfix_str(f"round {k}: validation R {r:.3f}")
        if k == cfg.rounds:
            break
        own = evaluate(ctrl, platform, cfg.episodes, cfg.seed + k + 1, return_trajectories=True, device=device).rollout
        labels = network_actions(net, own["observation"], own["prev_action"], bound)
        data.add(features_of(own), _previous(own["mode"]), axis_modes(labels, bound, cfg.level), labels)
    bar.close()
    _, kept, ctrl = best
    # Fit quality of the kept controller on the network's own closed loop.
    flat = lambda t: t.flatten(0, 1)  # noqa: E731
    law_quality = _law_quality(ctrl, flat(net_features), flat(net_modes), flat(net_actions))
    guard_quality = _guard_quality(ctrl, flat(net_features), flat(_previous(net_modes)), flat(net_modes))
    report = {"rounds": rounds, "kept_round": kept, "law": law_quality, "guards": guard_quality,
              "recorded_episodes": cfg.episodes, "level": cfg.level,
              "net_mode_fraction": {AXES[a]: [float((net_modes[..., a] == m).double().mean()) for m in range(3)]
                                    for a in range(3)}}
    return ctrl, report


def _law_quality(ctrl: HybridController, features, modes, actions) -> list[dict]:
    """Per axis and mode: R² (linear mode), residual mean and standard deviation of the kept law
    against the network's action, on the network's own closed loop."""
    out = []
    predicted = ctrl.feedback(features, modes)
    for axis in range(3):
        for mode in range(3):
            mask = modes[:, axis] == mode
            y, p = actions[mask, axis].double(), predicted[mask, axis].double()
            row = {"axis": AXES[axis], "mode": AXIS_MODES[mode], "steps": int(mask.sum())}
            if mask.sum() > 1:
                res = y - p
                row.update(residual_mean=float(res.mean()), residual_std=float(res.std()),
                           r2=float(1 - (res ** 2).mean() / y.var()) if mode == LINEAR else None)
            out.append(row)
    return out


def _guard_quality(ctrl: HybridController, features, prev_modes, modes) -> list[dict]:
    """Per axis and mode left: how often the guard picks the network's next mode."""
    predicted = ctrl.switch(features, prev_modes)
    out = []
    for axis in range(3):
        for mode in range(3):
            mask = prev_modes[:, axis] == mode
            out.append({"axis": AXES[axis], "from": AXIS_MODES[mode], "steps": int(mask.sum()),
                        "accuracy": float((predicted[mask, axis] == modes[mask, axis]).double().mean())})
    return out


def disturbance_phase(episodes: int, seed: int, platform: PlatformConfig, keep: int) -> torch.Tensor:
    """Phase in [0, 2 pi) [keep, T, 3] of each axis's first sinusoid in the first ``keep`` of
    :func:`evaluate`'s ``episodes`` episodes of ``seed`` (``keep`` at most the first chunk's 1000)."""
    env = evaluation_episodes(min(1000, episodes), seed, platform, 0)  # the chunk evaluate ran
    env.reset()
    params = env.disturbance_params[:keep]
    t = torch.arange(platform.max_steps, dtype=torch.float32) * platform.dt
    arg = math.pi / params["period"][..., 0].unsqueeze(1) * t[None, :, None] + params["phase"][..., 0].unsqueeze(1)
    return torch.remainder(arg, 2 * math.pi)


def _switches(modes: torch.Tensor) -> torch.Tensor:
    """Mode changes per episode, all axes together ([E])."""
    return (modes[:, 1:] != modes[:, :-1]).sum((1, 2))


def run_hybrid(dobnet_path, out_dir, config: dict | None, platform: dict | None, evaluate_section: dict | None = None,
               evaluation_metrics: dict | None = None, progress: bool = True, device=None) -> dict:
    """The hybrid stage: fits the controller, runs it on the evaluation episodes (on ``device``),
    writes ``out_dir``.

    Writes ``controller.pt`` (:func:`load_hybrid`), ``modes.pt`` (the report figure's data) and
    ``summary.json`` (last): the fit, ``regulation_error`` and ``reward`` summaries like
    ``evaluation/metrics.json``'s, switches per episode, the mode agreement with the network,
    parameter counts, and the evaluation's rows beside it (``evaluation_metrics``).
    """
    from torchrl_a2.modules import load_dobnet

    cfg = HybridConfig.from_dict(config)
    platform_cfg = PlatformConfig.from_dict(platform or {})
    ev = evaluate_section or {}
    episodes, seed = int(ev.get("episodes", 1000)), int(ev.get("seed", 0))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(device)
    net, _ = load_dobnet(dobnet_path, device=device)
    t = time.perf_counter()
    ctrl, fit = fit_hybrid(net, cfg, platform_cfg, progress=progress, device=device)
    fit_s = time.perf_counter() - t
    save_hybrid(out / "controller.pt", ctrl, fit)
    t = time.perf_counter()
    res = evaluate(ctrl, platform_cfg, episodes, seed, return_trajectories=True, device=device)
    td = res.rollout
    net_modes = axis_modes(network_actions(net, td["observation"], td["prev_action"], ctrl.bound), ctrl.bound, cfg.level)
    modes = td["mode"]
    agreement = (modes == net_modes).double()
    n_fig = min(cfg.figure_episodes, episodes, 1000)
    save_torch(out / "modes.pt", {"phase": disturbance_phase(episodes, seed, platform_cfg, n_fig), "modes": modes[:n_fig],
                                  "network_modes": net_modes[:n_fig], "disturbance": td["disturbance"][:n_fig]})
    summary = {
        "schema_version": SCHEMA_VERSION, "episodes": episodes, "seed": seed, **res.summary(),
        "fit": fit, "fit_s": fit_s, "evaluate_s": time.perf_counter() - t,
        "switches_per_episode": float(_switches(modes).double().mean()),
        "network_switches_per_episode": float(_switches(net_modes).double().mean()),
        "mode_agreement": float(agreement.mean()),
        "mode_agreement_per_axis": {AXES[a]: float(agreement[..., a].mean()) for a in range(3)},
        "modes": {"per_axis": list(AXIS_MODES), "count": 3 * len(AXIS_MODES)},
        "features": list(FEATURES),
        "law": ctrl.law.tolist(),
        "guard_weight": ctrl.guard_weight.tolist(), "guard_bias": ctrl.guard_bias.tolist(),
        "parameters": {"hybrid": ctrl.parameter_count(),
                       "network": sum(p.numel() for p in net.policy.parameters())},
        "compared": {name: row for name, row in (evaluation_metrics or {}).get("policies", {}).items()},
    }
    atomic_write_json(out / "summary.json", summary)
    return summary


def save_hybrid(path, controller: HybridController, fit: dict | None = None) -> None:
    """Writes a hybrid controller checkpoint (loadable with ``weights_only=True``)."""
    state = controller.to_dict()
    save_checkpoint(path, "hybrid_controller", {"bound": state.pop("bound"), "dt": state.pop("dt")},
                    {"state": state}, fit=fit or {})


def load_hybrid(path, device=None) -> HybridController:
    """A :class:`HybridController` from :func:`save_hybrid`'s file, on ``device`` (other kinds refused
    by name)."""
    return load_hybrid_checkpoint(path, device)[0]


def load_hybrid_checkpoint(path, device=None) -> tuple[HybridController, dict]:
    """``(controller, payload)`` of :func:`save_hybrid`'s file (the checkpoint registry's loader)."""
    device = resolve_device(device)
    payload = load_checkpoint(path, "hybrid_controller")
    for name in ("bound", "dt"):  # what the controller computes with: refused by name, not silently cast
        value = payload["config"][name]
        if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
                or value <= 0):
            raise CheckpointError(f"{path}: field 'config.{name}' must be a finite number > 0, got {value!r}")
    state = payload["state"]
    for name in ("mass", "gravity"):
        if not isinstance(state[name], (int, float, list, tuple, torch.Tensor)) or isinstance(state[name], bool):
            raise CheckpointError(f"{path}: field 'state.{name}' must be a number or a tensor, got "
                                  f"{type(state[name]).__name__}")
    try:
        controller = HybridController.from_dict({**state, **payload["config"]})
    except (ValueError, TypeError, KeyError, RuntimeError, IndexError) as err:
        raise CheckpointError(f"{path}: field 'state' does not describe a hybrid controller: {err}") from err
    for name in ("mass", "gravity"):
        if not bool(torch.isfinite(getattr(controller, name)).all()):
            raise CheckpointError(f"{path}: field 'state.{name}' holds NaN or infinite values")
    if tuple(controller.gravity.shape) != (3,):
        raise CheckpointError(f"{path}: field 'state.gravity' must hold 3 numbers, got shape "
                              f"{list(controller.gravity.shape)}")
    return controller.to(device), payload
