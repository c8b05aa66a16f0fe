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
from matplotlib.lines import Line2D

from torchrl_a2.core.artifacts import atomic_write


__all__ = ["comparison_figure", "trajectory_figure", "synchronisation_figure", "learning_curve_figure",
           "mode_phase_figure", "METRIC_LABELS"]


def _new_axes(ax, figsize):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize)
    return fig, fig.add_subplot()


def _save(fig, path, tight: bool = True) -> Figure:
    if path is not None:
        path = Path(path)
        atomic_write(path, lambda f: fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=110,
                                                bbox_inches="tight" if tight else None))
    return fig


#: The axis labels, with units, of the metrics :func:`comparison_figure` plots.
METRIC_LABELS = {"reward": "episode reward (sum of the step rewards; no unit)",
                 "regulation_error": "regulation error R [m]"}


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
    ax.set_xlabel("episode (index)")
    ax.set_ylabel(METRIC_LABELS[metric])
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def _sphere_handles(drawn: list[tuple[str, str]]) -> list:
    """Legend handles of the trajectories ``drawn`` (label, colour) and their regulation-error spheres."""
    handles = [Line2D([], [], color=c, lw=1.0, label=f"{label}: position") for label, c in drawn]
    return handles + [Line2D([], [], color=c, lw=0.4, alpha=0.6, marker="o", mfc="none", ls="none",
                             label=f"{label}: sphere of radius R") for label, c in drawn]


def trajectory_figure(examples: dict, path: Path | None = None, episodes: int = 4, start: int | None = None, *,
                      fig=None, labels: dict | None = None) -> Figure:
    """Example 3-D position trajectories [m], continuous vs quantized, with their regulation-error spheres.

    ``start``: the first step of R's window (default: the evaluation's, step 150 of 200, scaled to the
    episode length); ``labels``: the policies' names in the legend (default their keys)."""
    labels = labels or {}
    fig = Figure(figsize=(4.5 * episodes, 4.8), layout="constrained") if fig is None else fig
    drawn = []
    u, v = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]
    for k in range(episodes):
        ax = fig.add_subplot(1, episodes, k + 1, projection="3d")
        drawn = []  # the last panel's policies name the legend's entries
        for name, color in (("dobnet", "C0"), ("quantized", "C3")):
            if name not in examples:
                continue
            states = examples[name]["states"][k].numpy()
            q = states[:, :3]
            ax.plot(q[:, 0], q[:, 1], q[:, 2], color=color, lw=0.8)
            lo = 150 * (len(states) - 1) // 200 if start is None else start
            r = np.linalg.norm(states[lo:], axis=-1).max()
            ax.plot_wireframe(r * np.cos(u) * np.sin(v), r * np.sin(u) * np.sin(v), r * np.cos(v), color=color,
                              lw=0.2, alpha=0.3)
            drawn.append((labels.get(name, name), color))
        ax.set_title(f"episode {k}", fontsize=8)
        for name, axis in zip("xyz", (ax.xaxis, ax.yaxis, ax.zaxis)):
            axis.set_label_text(f"{name} [m]", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_box_aspect(None, zoom=0.82)  # room for the z label
    if drawn:
        fig.legend(handles=_sphere_handles(drawn), loc="outside upper center", ncol=2 * len(drawn), fontsize=7)
    return _save(fig, path)


def _key_steps(ep: dict, axis: int) -> np.ndarray:
    # Per-axis firings where the episode has them (a per-axis machine), else the one machine's for all axes.
    per_axis = ep.get("key_steps_axis")
    return np.asarray(per_axis[axis] if per_axis is not None else ep["key_steps"], dtype=int)


def synchronisation_figure(episodes: list[dict], path: Path | None = None, dt: float = 0.05, *, fig=None,
                           bound: float = 2.0) -> Figure:
    """Disturbance force and the negated control [N] over time [s], key-state firings marked; one row
    per episode, one column per axis.

    ``episodes[i]`` holds ``disturbance`` [T, 3], ``action`` [T, 3] and ``key_steps`` (step indices at
    which a key state fires), or ``key_steps_axis`` (three such lists, one per axis, for a machine
    that runs on each axis alone); ``bound`` is the action bound [N] drawn dotted.
    """
    n = len(episodes)
    height, created = 1.9 * n + 1.0, fig is None  # inches
    if created:
        # margins fixed in inches: a constrained layout of 3 n axes cost 2-3 s a save (8 episodes)
        fig = Figure(figsize=(12, height))
        fig.subplots_adjust(left=0.07, right=0.99, bottom=0.45 / height, top=1 - 0.75 / height, hspace=0.38,
                            wspace=0.18)
    axes = fig.subplots(n, 3, sharex=True, squeeze=False)
    for i, ep in enumerate(episodes):
        d, a = np.asarray(ep["disturbance"]), np.asarray(ep["action"])
        t = np.arange(len(d)) * dt
        for axis in range(3):
            ax = axes[i, axis]
            ax.plot(t, d[:, axis], color="C0", lw=0.8, label="disturbance d")
            ax.plot(t, -a[:, axis], color="C3", lw=0.8, label="negated control -u")
            ks = _key_steps(ep, axis)
            ks = ks[(ks >= 0) & (ks < len(t))]
            ax.scatter(t[ks], -a[ks, axis], s=6, color="k", zorder=3, label="key state fires")
            ax.axhline(bound, color="grey", lw=0.5, ls=":", label=f"action bound +-{bound:g} N")
            ax.axhline(-bound, color="grey", lw=0.5, ls=":")
            if i == 0:
                ax.set_title("xyz"[axis] + " axis", fontsize=9)
            ax.set_ylabel((f"episode {ep.get('episode', i)}\n" if axis == 0 else "") + "force [N]", fontsize=7)
            ax.set_xlabel("time t [s]", fontsize=7)
            ax.tick_params(labelsize=6)
    place = dict(loc="outside upper center") if fig.get_layout_engine() is not None else dict(
        loc="upper center", bbox_to_anchor=(0.5, 1 - 0.05 / fig.get_figheight()))
    fig.legend(*axes[0, 0].get_legend_handles_labels(), ncol=4, fontsize=7, **place)
    return _save(fig, path, tight=not created)


def mode_phase_figure(phase, modes, network_modes=None, path: Path | None = None, bins: int = 24, *,
                      fig=None) -> Figure:
    """Per axis, the fraction of steps in each mode against the disturbance's phase [rad].

    ``phase`` [E, T, 3] in [0, 2 pi), ``modes`` [E, T, 3] (0 saturated low, 1 linear, 2 saturated
    high) of the hybrid controller; ``network_modes`` the network's on the same steps (dashed).
    """
    phase, modes = np.asarray(phase).reshape(-1, 3), np.asarray(modes).reshape(-1, 3)
    other = None if network_modes is None else np.asarray(network_modes).reshape(-1, 3)
    fig = Figure(figsize=(12, 3.4), layout="constrained") if fig is None else fig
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
        ax.set_ylabel("fraction of steps in the mode (0 to 1)")
        ax.set_xlim(0, 2 * np.pi)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside upper center", ncol=6 if other is not None else 3,
               fontsize=7)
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
