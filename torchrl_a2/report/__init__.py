"""The run report: figures and ``report.md`` rebuilt from a run directory's artifacts alone."""
from __future__ import annotations

import json
from pathlib import Path


from torchrl_a2.core.artifacts import atomic_write_text, load_torch
from torchrl_a2.report.axes import axis_studies
from torchrl_a2.report.inputs import (HYBRID_SUMMARY, MACHINE_SUMMARY, METRICS, check_fields, read_checked_json,
                                      reading)
from torchrl_a2.report.figures import comparison_figure, mode_phase_figure, synchronisation_figure, trajectory_figure
from torchrl_a2.report.hybrid_machine import MACHINE_HYBRID_SUMMARY, hybrid_machine_lines, machine_hybrid_lines
from torchrl_a2.report.machine import PAPER, draw_diagrams, machine_section

__all__ = ["build_report", "PAPER"]

def _pct(new: float, old: float) -> str:
    return f"{100.0 * (new - old) / abs(old):+.1f}%"


def _policy_table(metrics: dict) -> str:
    rows = ["| policy | mean R [m] | median R [m] | mean reward | median reward |",
            "| --- | ---: | ---: | ---: | ---: |"]
    for name, s in metrics["policies"].items():
        r, w = s["regulation_error"], s["reward"]
        rows.append(f"| {s['label']} | {r['mean']:.3f} | {r['median']:.3f} | {w['mean']:.1f} | {w['median']:.1f} |")
    return "\n".join(rows)


def _quantization_section(metrics: dict) -> list[str]:
    p = metrics["policies"]
    if not {"dobnet", "quantized", "quantized_oq_aq"} <= set(p):
        return []
    c, q, qa = p["dobnet"], p["quantized"], p["quantized_oq_aq"]
    cr, cR = c["reward"]["mean"], c["regulation_error"]["mean"]
    return [
        "### Continuous vs quantized DOB-net", "",
        "| comparison (same episodes) | reward change | R change | paper |",
        "| --- | ---: | ---: | --- |",
        f"| OQ + AQ (HQ removed) vs continuous | {_pct(qa['reward']['mean'], cr)} | "
        f"{_pct(qa['regulation_error']['mean'], cR)} | reward {PAPER['oq_aq_reward_change']} |",
        f"| fully quantized vs continuous | {_pct(q['reward']['mean'], cr)} | {_pct(q['regulation_error']['mean'], cR)} "
        f"| reward {PAPER['reward_change']}, R {PAPER['R_change']} |",
        "",
        "(A negative reward change means a higher cost; rewards are negative.)",
    ]


def _hybrid_law_table(s: dict) -> list[str]:
    """The hybrid controller's feedback law per axis and mode, with its fit on the network's closed loop."""
    fit, feats = s["fit"], s["features"]
    gains = ["| axis | mode | law | " + " | ".join(f"gain on {f}" for f in feats) + " | offset | R² | residual mean | "
             "residual std | steps |", "| --- | --- | --- |" + " ---: |" * (len(feats) + 5)]
    for row in fit["law"]:
        axis = "xyz".index(row["axis"])
        if row["mode"] == "linear":
            law = s["law"][axis]
            cells = [f"{g:+.3f}" for g in law[:-1]] + [f"{law[-1]:+.3f}"]
            r2 = f"{row['r2']:.3f}" if row.get("r2") is not None else "-"
            form = "clip(affine)"
        else:
            cells, r2 = ["0"] * len(feats) + [("+" if row["mode"].endswith("high") else "-") + "bound"], "-"
            form = "saturation"
        res = (f"{row['residual_mean']:+.3f} | {row['residual_std']:.3f}" if "residual_std" in row else "- | -")
        gains.append(f"| {row['axis']} | {row['mode']} | {form} | " + " | ".join(cells) + f" | {r2} | {res} | "
                     f"{row['steps']} |")
    return gains


def _hybrid_section(s: dict, modes_drawn: bool) -> list[str]:
    """The report's hybrid controller section, from ``hybrid/summary.json`` (``s``, checked), with
    the modes figure where ``modes_drawn``."""
    fit, feats = s["fit"], s["features"]
    gains = _hybrid_law_table(s)
    guards = ["| axis | switching from | steps | guard picks the network's next mode |", "| --- | --- | ---: | ---: |"]
    guards += [f"| {g['axis']} | {g['from']} | {g['steps']} | {g['accuracy']:.1%} |" for g in fit["guards"]]
    compared = ["| policy | mean R [m] | median R [m] | mean reward | median reward |",
                "| --- | ---: | ---: | ---: | ---: |"]
    r, w = s["regulation_error"], s["reward"]
    compared.append(f"| **hybrid controller** ({s['parameters']['hybrid']} parameters) | {r['mean']:.3f} | "
                    f"{r['median']:.3f} | {w['mean']:.1f} | {w['median']:.1f} |")
    for name, row in s["compared"].items():
        r, w = row["regulation_error"], row["reward"]
        extra = f" ({s['parameters']['network']} parameters)" if name == "dobnet" else ""
        compared.append(f"| {row['label']}{extra} | {r['mean']:.3f} | {r['median']:.3f} | {w['mean']:.1f} | "
                        f"{w['median']:.1f} |")
    rounds = ", ".join(f"round {x['round']}: {x['validation_R']:.3f}" for x in fit["rounds"])
    agree = ", ".join(f"{k} {v:.1%}" for k, v in s["mode_agreement_per_axis"].items())
    return [
        "## Hybrid controller read off the network", "",
        "The DOB-net's control, read as a hybrid controller: each axis is in one of three modes (saturated low, "
        "linear, saturated high: where the network's action on that axis is at or beyond "
        f"{fit['level']:.0%} of the bound, or in between). The modes are read off the DOB-net itself, axis by "
        "axis, not off the extracted machine's states: the controller is fitted to the continuous network's "
        "closed loop whichever net the machine above explains.", "",
        "Switching rule, per axis i, from the mode xi_i(t-1) it is in: xi_i(t) = argmax over k of "
        "(w[i, xi_i(t-1), k] . z_i(t) + b[i, xi_i(t-1), k]), where z_i is the axis's "
        + ", ".join(feats) + " (the disturbance observer d_hat = M (v_t - v_{t-1}) / dt + g - u_{t-1} reads only "
        "what the network reads: the observation and the previous action). The first step starts from linear. "
        "The guards w, b and the laws are in `hybrid/summary.json` and `hybrid/controller.pt`.", "",
        f"Fitted to {fit['recorded_episodes']} closed-loop episodes of the network, then refined by imitation on "
        f"the controller's own closed loop (the network labels the steps it visits; it never acts). Validation R "
        f"per round: {rounds}; round {fit['kept_round']} kept.", "",
        "Feedback law per mode (the linear mode's law is clipped to the bound); fit quality on the network's own "
        "closed loop:", "",
        *gains, "",
        *guards, "",
        f"Closed loop on the same {s['episodes']} episodes (seed {s['seed']}) as every other policy:", "",
        *compared, "",
        f"Mode changes per episode (all axes): {s['switches_per_episode']:.1f} (the network's modes on the same "
        f"steps: {s['network_switches_per_episode']:.1f}). The controller's mode agrees with the network's "
        f"per-axis mode on {s['mode_agreement']:.1%} of the steps (per axis: {agree}), the network fed the "
        f"controller's observations and previous actions. {s['modes']['count']} modes in all "
        "(3 per axis; the axes switch independently).", "",
    ] + (["Modes against the disturbance's phase: per axis, the fraction of steps (0 to 1) in each mode against "
           "the phase in rad of the axis's first disturbance sinusoid; solid: the hybrid controller, dashed: the "
           "network's modes on the same steps.", "",
           "![modes against the disturbance phase](figures/hybrid_modes.png)", ""]
          if modes_drawn else [])


def build_report(run_dir) -> Path:
    """Writes ``figures/*.png`` and ``report.md`` of ``run_dir`` from its artifacts.

    Every JSON artifact read is checked first (:mod:`torchrl_a2.report.inputs`): a missing field or
    one of another kind is refused (:class:`~torchrl_a2.errors.ArtifactError`) naming the file and
    the field; so is a summary of a newer schema than this release reads. Diagrams the extract stage
    could not render (no Graphviz) are drawn into ``figures/`` (:func:`~torchrl_a2.report.machine.draw_diagrams`).

    Usage: ``build_report("runs/demo")`` -> ``Path("runs/demo") / "report.md"``."""
    run_dir = Path(run_dir)
    metrics_path = run_dir / "evaluation" / "metrics.json"
    metrics = read_checked_json(metrics_path, METRICS, "evaluation metrics", versioned=True)
    figs = run_dir / "figures"
    with reading(run_dir / "evaluation" / "episodes.pt"):
        _evaluation_figures(metrics, load_torch(run_dir / "evaluation" / "episodes.pt"), figs)
    with reading(run_dir / "config.json"):
        config = json.loads((run_dir / "config.json").read_text())
        config = config if isinstance(config, dict) else {}
        platform = _platform(config)
    with reading(metrics_path):
        lines = _evaluation_section(config, run_dir, metrics)
    machine_dir = run_dir / "machine"
    summary_path = machine_dir / "summary.json"
    (figs / "synchronisation.png").unlink(missing_ok=True)  # drawn again, or not at all, from this run's data
    if summary_path.exists():
        summary = read_checked_json(summary_path, MACHINE_SUMMARY, "machine summary", versioned=True)
        with reading(summary_path):
            studies = axis_studies(machine_dir, summary)
            drawn = _synchronisation(machine_dir / "synchronisation.pt", studies, figs, platform)
            glance = hybrid_machine_lines(machine_dir, summary, figs)
            at = lines.index("## Every policy on the same episodes") if glance else 0
            lines[at:at] = glance  # the readable diagram first
            lines += machine_section(machine_dir, summary, draw_diagrams(run_dir), studies,
                                     platform if drawn else None)
    lines += _hybrid_lines(run_dir / "hybrid", figs)
    path = run_dir / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _platform(config: dict) -> tuple[float, float]:
    """The run's step length dt [s] and (smallest) action bound [N]."""
    from torchrl_a2.envs.platform import PlatformConfig

    cfg = PlatformConfig.from_dict(config.get("platform") or {})
    return float(cfg.dt), float(cfg.bound_tensor().min())


def _synchronisation(sync: Path, studies: dict | None, figs: Path, platform: tuple[float, float]) -> bool:
    """Draws ``figures/synchronisation.png`` from ``machine/synchronisation.pt`` where it holds
    episodes, the y and z axes' key-state firings from ``studies`` where there are some; whether drawn."""
    if not sync.exists():
        return False
    with reading(sync):
        drawn = load_torch(sync)
        if not len(drawn):  # no episodes drawn with extract.diagram_episodes 0
            return False
        if studies:
            for ep in drawn:
                e = int(ep["episode"])
                ep["key_steps_axis"] = [ep["key_steps"]] + [
                    studies[a]["key_steps"][e] if e < len(studies[a]["key_steps"]) else [] for a in ("y", "z")]
        synchronisation_figure(drawn, figs / "synchronisation.png", dt=platform[0], bound=platform[1])
    return True


def _evaluation_figures(metrics: dict, episodes, figs: Path) -> None:
    """The comparison plots and example trajectories of ``evaluation/episodes.pt``."""
    labels = {k: v["label"] for k, v in metrics["policies"].items()}
    comparison_figure(episodes["per_episode"], "reward", figs / "reward_comparison.png", labels)
    comparison_figure(episodes["per_episode"], "regulation_error", figs / "regulation_error_comparison.png", labels)
    trajectory_figure(episodes["examples"], figs / "trajectories.png", labels=labels)


def _evaluation_section(config: dict, run_dir: Path, metrics: dict) -> list[str]:
    """The report's title and evaluation section."""
    return [
        f"# A² run report: {config.get('name', run_dir.name)}", "",
        config.get("description", ""), "",
        f"Rebuild with `torchrl-a2 report {run_dir}`. All policies ran on the same {metrics['episodes']} "
        f"episodes (seed {metrics['seed']}); R is the regulation error max ||x(t)|| over steps 150 <= t <= 200, "
        "in m (the platform's position is in m).", "",
        "## Every policy on the same episodes", "",
        "Closed loop of each evaluated policy: " + ", ".join(p["label"] for p in metrics["policies"].values())
        + ".", "",
        _policy_table(metrics), "",
        *_quantization_section(metrics), "",
        "Per-episode reward and regulation error R [m] of the first 100 episodes, continuous and quantized "
        "DOB-net, the references' means dashed (the paper's comparison plots):", "",
        "![reward](figures/reward_comparison.png)", "",
        "![regulation error](figures/regulation_error_comparison.png)", "",
        "Example trajectories: positions x, y, z [m] of four episodes, continuous vs quantized DOB-net, each with "
        "its sphere of radius R (its regulation error):", "",
        "![trajectories](figures/trajectories.png)", "",
    ]


def _hybrid_lines(hybrid_dir: Path, figs: Path) -> list[str]:
    """The hybrid section (and its modes figure) where the hybrid stage ran; none otherwise."""
    summary_path = hybrid_dir / "summary.json"
    if not summary_path.exists():
        return []
    summary = read_checked_json(summary_path, {}, "hybrid summary", versioned=True)  # read once, checked by kind
    if summary.get("kind") == "machine_hybrid":
        check_fields(summary, MACHINE_HYBRID_SUMMARY, summary_path)
        with reading(summary_path):
            return machine_hybrid_lines(summary)
    check_fields(summary, HYBRID_SUMMARY, summary_path)
    modes = hybrid_dir / "modes.pt"
    if modes.exists():
        with reading(modes):
            m = load_torch(modes)
            mode_phase_figure(m["phase"], m["modes"], m["network_modes"], figs / "hybrid_modes.png")
    with reading(summary_path):
        return _hybrid_section(summary, modes.exists())
