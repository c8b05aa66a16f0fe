"""Matplotlib figures of a run, each a function of the run's artifacts.

Every function draws into the ``ax`` (or, for multi-panel figures, the ``fig``) it is given, or
into a new :class:`matplotlib.figure.Figure`, saves it atomically when a ``path`` is given, and
returns the figure. Nothing here selects a backend: new figures are plain ``Figure`` objects, which
save to files headless, and a user's own pyplot figures and axes work as given.

Examples:
    >>> import torch
    >>> fig = comparison_figure({"dobnet": {"reward": torch.tensor([-200.0, -190.0])}}, "reward")
    >>> type(fig).__name__, len(fig.axes)
    ('Figure', 1)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from torchrl_a2.artifacts import atomic_write


__all__ = ["comparison_figure", "trajectory_figure", "synchronisation_figure", "learning_curve_figure",
           "mode_phase_figure"]


def _new_axes(ax, figsize):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize)
    return fig, fig.add_subplot()


def _save(fig, path) -> Figure:
    if path is not None:
        path = Path(path)
        atomic_write(path, lambda f: fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=110,
                                                bbox_inches="tight"))
    return fig


def comparison_figure(per_episode: dict, metric: str, path: Path | None = None, labels: dict | None = None,
                      show: int = 100, *, ax=None) -> Figure:
    """The paper's comparison plot: ``metric`` per episode, continuous vs quantized, references as lines."""
    labels = labels or {}
    fig, ax = _new_axes(ax, (8, 3.6))
    for name, style in (("dobnet", dict(color="C0", marker="o")), ("quantized", dict(color="C3", marker="x"))):
        if name in per_episode:
            y = per_episode[name][metric][:show].numpy()
            ax.plot(np.arange(len(y)), y, lw=0.8, ms=3, label=labels.get(name, name), **style)
    for name, color in (("dob-pd-lead", "C1"), ("dob-pd", "C2"), ("pd", "C7")):  # references: their means
        if name in per_episode:
            ax.axhline(per_episode[name][metric].mean().item(), color=color, ls="--", lw=1,
                       label=f"{labels.get(name, name)} (mean)")
    ax.set_xlabel("episode")
    ax.set_ylabel({"reward": "episode reward", "regulation_error": "regulation error R"}[metric])
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def trajectory_figure(examples: dict, path: Path | None = None, episodes: int = 4, start: int | None = None, *,
                      fig=None) -> Figure:
    """Example 3-D position trajectories, continuous vs quantized, with their regulation-error spheres.

    ``start``: the first step of R's window (default: the evaluation's, step 150 of 200, scaled to the
    episode length)."""
    fig = Figure(figsize=(4 * episodes, 4)) if fig is None else fig
    u, v = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]
    for k in range(episodes):
        ax = fig.add_subplot(1, episodes, k + 1, projection="3d")
        for name, color in (("dobnet", "C0"), ("quantized", "C3")):
            if name not in examples:
                continue
            states = examples[name]["states"][k].numpy()
            q = states[:, :3]
            ax.plot(q[:, 0], q[:, 1], q[:, 2], color=color, lw=0.8, label=name)
            lo = 150 * (len(states) - 1) // 200 if start is None else start
            r = np.linalg.norm(states[lo:], axis=-1).max()
            ax.plot_wireframe(r * np.cos(u) * np.sin(v), r * np.sin(u) * np.sin(v), r * np.cos(v), color=color,
                              lw=0.2, alpha=0.3)
        ax.set_title(f"episode {k}", fontsize=8)
        ax.tick_params(labelsize=6)
        if k == 0:
            ax.legend(fontsize=7)
    return _save(fig, path)


def synchronisation_figure(episodes: list[dict], path: Path | None = None, dt: float = 0.05, *, fig=None) -> Figure:
    """Disturbance and the additive inverse of the control over time, key-state firings marked.

    ``episodes[i]`` holds ``disturbance`` [T, 3], ``action`` [T, 3], ``key_steps`` (step indices at
    which a key state fires) and ``key_labels``.
    """
    n = len(episodes)
    fig = Figure(figsize=(12, 1.6 * n + 0.5)) if fig is None else fig
    axes = fig.subplots(n, 3, sharex=True, squeeze=False)
    for i, ep in enumerate(episodes):
        d, a = np.asarray(ep["disturbance"]), np.asarray(ep["action"])
        t = np.arange(len(d)) * dt
        for axis in range(3):
            ax = axes[i, axis]
            ax.plot(t, d[:, axis], color="C0", lw=0.8, label="disturbance d")
            ax.plot(t, -a[:, axis], color="C3", lw=0.8, label="-u")
            ks = np.asarray(ep["key_steps"], dtype=int)
            if len(ks):
                ax.scatter(t[ks], -a[ks, axis], s=6, color="k", zorder=3, label="key state")
            ax.axhline(2.0, color="grey", lw=0.5, ls=":")
            ax.axhline(-2.0, color="grey", lw=0.5, ls=":")
            if i == 0:
                ax.set_title("xyz"[axis] + " axis", fontsize=9)
            if axis == 0:
                ax.set_ylabel(f"ep {ep.get('episode', i)}", fontsize=8)
            ax.tick_params(labelsize=6)
    axes[0, 0].legend(fontsize=6, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    return _save(fig, path)


def mode_phase_figure(phase, modes, network_modes=None, path: Path | None = None, bins: int = 24, *,
                      fig=None) -> Figure:
    """Per axis, the fraction of steps in each mode against the disturbance's phase.

    ``phase`` [E, T, 3] in [0, 2 pi), ``modes`` [E, T, 3] (0 saturated low, 1 linear, 2 saturated
    high) of the hybrid controller; ``network_modes`` the network's on the same steps (dashed).
    """
    phase, modes = np.asarray(phase).reshape(-1, 3), np.asarray(modes).reshape(-1, 3)
    other = None if network_modes is None else np.asarray(network_modes).reshape(-1, 3)
    fig = Figure(figsize=(12, 3)) if fig is None else fig
    axes = fig.subplots(1, 3, sharey=True, squeeze=False)[0]
    edges = np.linspace(0, 2 * np.pi, bins + 1)
    centers = (edges[:-1] + edges[1:]) / 2
    names = ("saturated low", "linear", "saturated high")
    for axis, ax in enumerate(axes):
        which = np.clip(np.digitize(phase[:, axis], edges) - 1, 0, bins - 1)
        count = np.bincount(which, minlength=bins).clip(min=1)
        for m, color in zip(range(3), ("C0", "C2", "C3")):
            frac = np.bincount(which, weights=modes[:, axis] == m, minlength=bins) / count
            ax.plot(centers, frac, color=color, label=f"hybrid: {names[m]}")
            if other is not None:
                frac = np.bincount(which, weights=other[:, axis] == m, minlength=bins) / count
                ax.plot(centers, frac, color=color, ls="--", lw=0.8, label=f"network: {names[m]}")
        ax.set_title("xyz"[axis] + " axis", fontsize=9)
        ax.set_xlabel("disturbance phase [rad]")
        ax.set_xlim(0, 2 * np.pi)
    axes[0].set_ylabel("fraction of steps")
    axes[-1].legend(fontsize=6, loc="center right")
    return _save(fig, path)


def learning_curve_figure(curves: dict[str, list[tuple[float, float]]], path: Path | None = None,
                          references: dict | None = None, xlabel: str = "wall time [min]", *, ax=None) -> Figure:
    """Evaluation R over training for several recipes, references as horizontal lines."""
    fig, ax = _new_axes(ax, (6, 3.6))
    for name, points in curves.items():
        x, y = zip(*points)
        ax.plot(x, y, marker="o", ms=3, label=name)
    for name, value in (references or {}).items():
        ax.axhline(value, ls="--", lw=1, color="grey")
        ax.text(ax.get_xlim()[1] if ax.lines else 0, value, f" {name}", va="center", fontsize=7)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mean regulation error R (eval episodes)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    return _save(fig, path)
