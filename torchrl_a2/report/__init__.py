"""The run report: figures and ``report.md`` rebuilt from a run directory's artifacts alone."""
from __future__ import annotations

import json
from pathlib import Path


from torchrl_a2.artifacts import atomic_write_text, load_torch
from torchrl_a2.errors import MissingArtifact
from torchrl_a2.report.inputs import HYBRID_SUMMARY, MACHINE_SUMMARY, METRICS, read_checked_json, reading
from torchrl_a2.report.figures import comparison_figure, mode_phase_figure, synchronisation_figure, trajectory_figure

__all__ = ["build_report", "PAPER"]

#: The paper's numbers (Lu & Liu, A²), shown beside ours.
PAPER = {
    "reward_change": "-12%", "R_change": "+8%", "oq_aq_reward_change": "about -10%",
    "raw_states": 16931, "raw_observations": 15619, "actions_used": "80 of 81",
    "reduced_states": 114, "observation_groups": 2047, "key_states": 6, "cyclic_fraction": "about 70% (14 of 20)",
    "cyclic_patterns": 3,
}


def _pct(new: float, old: float) -> str:
    return f"{100.0 * (new - old) / abs(old):+.1f}%"


def _policy_table(metrics: dict) -> str:
    rows = ["| policy | mean R | median R | mean reward | median reward |", "| --- | ---: | ---: | ---: | ---: |"]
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
        "| comparison (same episodes) | reward change | R change | paper |",
        "| --- | ---: | ---: | --- |",
        f"| OQ + AQ (HQ removed) vs continuous | {_pct(qa['reward']['mean'], cr)} | "
        f"{_pct(qa['regulation_error']['mean'], cR)} | reward {PAPER['oq_aq_reward_change']} |",
        f"| fully quantized vs continuous | {_pct(q['reward']['mean'], cr)} | {_pct(q['regulation_error']['mean'], cR)} "
        f"| reward {PAPER['reward_change']}, R {PAPER['R_change']} |",
        "",
        "(A negative reward change means a higher cost; rewards are negative.)",
    ]


def _cycle_table(c: dict) -> list[str]:
    n = c["episodes"]
    rows = ["| cyclic episodes, by definition | episodes | paper |", "| --- | ---: | ---: |",
            f"| strict: the key sequence ends on two full repetitions of one cycle | {c['cyclic_episodes']} of {n} | - |"]
    if "paper_cyclic_episodes" in c:
        rows.append(f"| paper: the key sequence ends on a closed walk it goes around at least twice | "
                    f"{c['paper_cyclic_episodes']} of {n} | {PAPER['cyclic_fraction']} |")
    axis = c.get("axis")
    if axis:
        per = ", ".join(f"{'xyz'[k] if k < 3 else k} {v}" for k, v in enumerate(axis["cyclic_per_axis"]))
        rows.append(f"| per axis: every axis switches between its saturations at least {axis['min_switches']} times | "
                    f"{axis['n_cyclic']} of {axis['episodes']} (per axis: {per}) | - |")
        sat = ", ".join(f"{v:.0%}" for v in axis["saturated_fraction_per_axis"])
        mean = ", ".join(f"{v:.1f}" for v in axis["mean_switches_per_axis"])
        rows += ["", f"Steps at a saturation per axis: {sat}; mean switches between saturations per episode and "
                     f"axis: {mean}."]
    return rows


def _tree_warning(s: dict) -> list[str]:
    """The report's warning paragraph for a machine whose states are not revisited (none otherwise).

    A summary of schema 1 (no ``warnings``) gets the warning its sizes call for, as a new one would."""
    if "warnings" in s:
        warnings = s["warnings"]
    else:
        from torchrl_a2.extraction import tree_warning
        z = s["sizes"]
        steps = s["steps"] * s.get("axis_episodes", s["episodes"])
        warnings = [w for w in [tree_warning(z["raw_states"], steps, z["reduced_states"])] if w]
    return [line for w in warnings for line in (f"> **Warning.** {w}", "")]


def _machine_section(machine_dir: Path, s: dict) -> list[str]:
    """The report's machine sections, from ``summary.json`` (``s``, checked) and the files beside it."""
    z = s["sizes"]
    key_states = machine_dir / "key_states.md"
    if not key_states.is_file():
        raise MissingArtifact(f"{key_states} is missing: the extract stage writes it with summary.json; rerun it")
    net = s.get("net", "fully quantized DOB-net")
    recorded = f"Recorded from {s['episodes']} episodes x {s['steps']} steps of the {net}."
    if s.get("per_axis"):
        joint = s["distinct_codes_joint"]
        recorded += (f" One machine runs every axis, so each episode's x, y and z axes are three runs of it: "
                     f"{s['axis_episodes']} axis-episodes, codes counted per axis (jointly, the three axes' tuple "
                     f"at each step: {joint['hidden_code']} hidden, {joint['observation_code']} observation and "
                     f"{joint['action_code']} action codes). The key machine studies the x axes.")
    lines = [
        "## Moore machine network",
        "",
        recorded,
        "",
        "| quantity | ours | paper |", "| --- | ---: | ---: |",
        f"| distinct hidden codes (raw MMN states) | {z['raw_states']} | {PAPER['raw_states']} |",
        f"| distinct observation codes | {z['raw_observations']} | {PAPER['raw_observations']} |",
        f"| distinct action codes used | {z['actions_used']} of {z['action_code_space']} | {PAPER['actions_used']} |",
        f"| minimized states | {z['reduced_states']} (lower bound {z['state_lower_bound']}"
        f"{', proven minimal' if z['proven_minimal'] else ''}) | {PAPER['reduced_states']} |",
        f"| observation groups | {z['observation_groups']} (lower bound {z['observation_lower_bound']}"
        f"{', proven minimal' if z.get('observation_proven_minimal') else ''}) | {PAPER['observation_groups']} |",
        f"| reduced machine verified on the data | {'yes' if z['verified'] else 'NO'} | - |",
        "",
        *_tree_warning(s),
        f"Minimization took {z['minimize_seconds']:.1f} s.",
        "",
        "## Key Moore machine",
        "",
        f"Key states: attention (episodes visiting the state) >= {s['key']['threshold']:.0%} of "
        f"{s['key']['episodes']} studied episodes; the initial state is always kept. "
        f"{len(s['key']['states'])} key states (paper: {PAPER['key_states']}).",
        "",
        key_states.read_text().strip(),
        "",
        "Threshold sweep (key states per threshold): "
        + ", ".join(f"{k}: {v}" for k, v in s["key"]["sweep"].items()),
        "",
        "![KMMN](machine/kmmn.svg)" if (machine_dir / "kmmn.svg").exists() else "(KMMN diagram: machine/kmmn.dot; "
        "install Graphviz to render it)",
        "",
        "## Cyclic switchings",
        "",
        *_cycle_table(s["cycles"]),
        "",
        f"Distinct strict cyclic patterns: {len(s['cycles']['patterns'])} (paper: {PAPER['cyclic_patterns']}).",
        "",
        "| cyclic pattern (key states) | episodes |", "| --- | ---: |",
    ]
    lines += [f"| {' -> '.join(map(str, p['cycle']))} | {p['episodes']} |" for p in s["cycles"]["patterns"]]
    lines += ["", "Per-episode key-state transitions (converged cycle in red):", ""]
    for f in sorted((machine_dir / "episodes").glob("*.svg")):
        lines.append(f"![{f.stem}](machine/episodes/{f.name})")
    if (machine_dir.parent / "figures" / "synchronisation.png").exists():
        lines += ["", "Disturbance and the additive inverse of the control, key-state firings marked:", "",
                  "![synchronisation](figures/synchronisation.png)", ""]
    mp = s.get("machine_policy")
    if mp:
        lines += [
            "## The machine as a policy", "",
            "The reduced machine run closed-loop (encode the observation, follow the transition recorded for its "
            "code from the current state, decode the new state's action). It never asks the network: "
            + _FALLBACK_TEXT[mp.get("fallback", "group")]
            + " Measured on episodes the machine was not extracted from (seeds disjoint from the recorded ones), "
            "beside the network on the same episodes.", "",
            "| | machine | network |", "| --- | ---: | ---: |",
            f"| mean R | {mp['R']:.3f} | {mp['network_R']:.3f} |",
            f"| mean reward | {mp['reward']:.1f} | {mp['network_reward']:.1f} |",
            f"| step-level action agreement | {mp['action_agreement']:.1%} | - |",
            f"| steps needing a fallback | {mp['fallback_fraction']:.1%} | - |",
            f"| episodes | {mp['episodes']} | {mp['episodes']} |", "",
        ]
    return lines


def _hybrid_section(s: dict, modes_drawn: bool) -> list[str]:
    """The report's hybrid controller section, from ``hybrid/summary.json`` (``s``, checked), with
    the modes figure where ``modes_drawn``."""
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
    guards = ["| axis | switching from | steps | guard picks the network's next mode |", "| --- | --- | ---: | ---: |"]
    guards += [f"| {g['axis']} | {g['from']} | {g['steps']} | {g['accuracy']:.1%} |" for g in fit["guards"]]
    compared = ["| policy | mean R | median R | mean reward | median reward |", "| --- | ---: | ---: | ---: | ---: |"]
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
    ] + (["Modes against the disturbance's phase (first sinusoid of each axis):", "",
           "![modes against the disturbance phase](figures/hybrid_modes.png)", ""]
          if modes_drawn else [])


#: What the machine policy does where it falls back, per ``MachinePolicy(fallback=...)``.
_FALLBACK_TEXT = {
    "recorded": "where the observation code was never recorded from the current state, it follows the transition "
                "recorded from that state whose code's OQ-decoded observation is nearest (a fallback).",
    "group": "an observation code never recorded is replaced by the nearest recorded code (OQ-decoded) whose "
             "observation group has a transition from the current state, and a transition never recorded keeps "
             "the state (fallbacks).",
}


def build_report(run_dir) -> Path:
    """Writes ``figures/*.png`` and ``report.md`` of ``run_dir`` from its artifacts.

    Every JSON artifact read is checked first (:mod:`torchrl_a2.report.inputs`): a missing field or
    one of another kind is refused (:class:`~torchrl_a2.errors.ArtifactError`) naming the file and
    the field; so is a summary of a newer schema than this release reads."""
    run_dir = Path(run_dir)
    metrics_path = run_dir / "evaluation" / "metrics.json"
    metrics = read_checked_json(metrics_path, METRICS, "evaluation metrics", versioned=True)
    figs = run_dir / "figures"
    with reading(run_dir / "evaluation" / "episodes.pt"):
        _evaluation_figures(metrics, load_torch(run_dir / "evaluation" / "episodes.pt"), figs)
    machine_dir = run_dir / "machine"
    sync = machine_dir / "synchronisation.pt"
    (figs / "synchronisation.png").unlink(missing_ok=True)  # drawn again, or not at all, from this run's data
    if sync.exists():
        with reading(sync):
            drawn = load_torch(sync)
            if len(drawn):  # no episodes drawn with extract.diagram_episodes 0
                synchronisation_figure(drawn, figs / "synchronisation.png")
    with reading(run_dir / "config.json"):
        config = json.loads((run_dir / "config.json").read_text())
    with reading(metrics_path):
        lines = _evaluation_section(config if isinstance(config, dict) else {}, run_dir, metrics)
    summary_path = machine_dir / "summary.json"
    if summary_path.exists():
        summary = read_checked_json(summary_path, MACHINE_SUMMARY, "machine summary", versioned=True)
        with reading(summary_path):
            lines += _machine_section(machine_dir, summary)
    lines += _hybrid_lines(run_dir / "hybrid", figs)
    path = run_dir / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _evaluation_figures(metrics: dict, episodes, figs: Path) -> None:
    """The comparison plots and example trajectories of ``evaluation/episodes.pt``."""
    labels = {k: v["label"] for k, v in metrics["policies"].items()}
    comparison_figure(episodes["per_episode"], "reward", figs / "reward_comparison.png", labels)
    comparison_figure(episodes["per_episode"], "regulation_error", figs / "regulation_error_comparison.png", labels)
    trajectory_figure(episodes["examples"], figs / "trajectories.png")


def _evaluation_section(config: dict, run_dir: Path, metrics: dict) -> list[str]:
    """The report's title and evaluation section."""
    return [
        f"# A² run report: {config.get('name', run_dir.name)}", "",
        config.get("description", ""), "",
        f"Rebuild with `torchrl-a2 report {run_dir}`. All policies ran on the same {metrics['episodes']} "
        f"episodes (seed {metrics['seed']}); R is the regulation error max ||x(t)|| over 150 <= t <= 200.", "",
        "## Continuous vs quantized DOB-net and the references", "",
        _policy_table(metrics), "",
        *_quantization_section(metrics), "",
        "Per-episode reward and regulation error of the first 100 episodes (the paper's comparison plots):", "",
        "![reward](figures/reward_comparison.png)", "",
        "![regulation error](figures/regulation_error_comparison.png)", "",
        "Example trajectories (positions), continuous vs quantized, with spheres of radius R:", "",
        "![trajectories](figures/trajectories.png)", "",
    ]


def _hybrid_lines(hybrid_dir: Path, figs: Path) -> list[str]:
    """The hybrid section (and its modes figure) where the hybrid stage ran; none otherwise."""
    summary_path = hybrid_dir / "summary.json"
    if not summary_path.exists():
        return []
    summary = read_checked_json(summary_path, HYBRID_SUMMARY, "hybrid summary", versioned=True)
    modes = hybrid_dir / "modes.pt"
    if modes.exists():
        with reading(modes):
            m = load_torch(modes)
            mode_phase_figure(m["phase"], m["modes"], m["network_modes"], figs / "hybrid_modes.png")
    with reading(summary_path):
        return _hybrid_section(summary, modes.exists())
