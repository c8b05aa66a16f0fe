"""The report's machine sections (the Moore machine network, its key machine, cyclic switchings and
the machine as a policy) and their diagrams, from ``machine/``'s artifacts.

Diagrams are the extract stage's SVGs where Graphviz rendered them; where it did not, the report
draws them again from the ``.dot`` files into ``figures/`` (Graphviz where it is installed now,
matplotlib and networkx otherwise: :func:`~torchrl_a2.analysis.diagram_plot.render_or_draw`), so
no report lacks its diagrams.

Examples:
    >>> s = {"cycles": {"episodes": 4, "cyclic_episodes": 0, "patterns": []}, "key": {"states": [0]}}
    >>> cycle_lines(s, None, {"episodes": [], "highlighted": []})[-1]
    'No studied episode ends on two full repetitions of one cycle: there is no strict cyclic pattern to list.'
"""
from __future__ import annotations

import re
import shutil
from pathlib import Path

from torchrl_a2.errors import MissingArtifact
from torchrl_a2.report.inputs import reading

__all__ = ["PAPER", "machine_section", "draw_diagrams", "cycle_lines"]

#: The paper's numbers (Lu & Liu, A²), shown beside ours.
PAPER = {
    "reward_change": "-12%", "R_change": "+8%", "oq_aq_reward_change": "about -10%",
    "raw_states": 16931, "raw_observations": 15619, "actions_used": "80 of 81",
    "reduced_states": 114, "observation_groups": 2047, "key_states": 6, "cyclic_fraction": "about 70% (14 of 20)",
    "cyclic_patterns": 3,
}

#: What the machine policy does where it falls back, per ``MachinePolicy(fallback=...)``.
_FALLBACK_TEXT = {
    "recorded": "where the observation code was never recorded from the current state, it follows the transition "
                "recorded from that state whose code's OQ-decoded observation is nearest (a fallback).",
    "group": "an observation code never recorded is replaced by the nearest recorded code (OQ-decoded) whose "
             "observation group has a transition from the current state, and a transition never recorded keeps "
             "the state (fallbacks).",
}

_HIGHLIGHTED = re.compile(r"\bcolor=\"?red\"?")  # what episode_to_dot writes for a converged cycle


def _diagram(svg: Path, dot: Path, out: Path, run_dir: Path) -> tuple[str | None, str]:
    """The report's path of one diagram and who drew it: the extract stage's ``svg``, else ``dot``
    drawn to ``out`` (Graphviz, or matplotlib where it is missing); None where neither file is there."""
    from torchrl_a2.analysis.diagram_plot import read_dot, render_or_draw

    if svg.exists():
        return svg.relative_to(run_dir).as_posix(), "graphviz"
    if not dot.exists():
        return None, "none"
    with reading(dot):
        written = render_or_draw(read_dot(dot), out)
    return written.relative_to(run_dir).as_posix(), "graphviz" if written.suffix == ".svg" else "matplotlib"


def draw_diagrams(run_dir: Path) -> dict:
    """The key machine's and the episodes' diagrams of ``run_dir/machine``, drawn into
    ``run_dir/figures`` where the extract stage left no SVG. Returns ``{"kmmn": path or None,
    "drawn_by": "graphviz" | "matplotlib" | "none", "episodes": [paths], "highlighted": [the
    episodes' file stems whose diagram shows a converged cycle]}``, paths relative to ``run_dir``.

    Usage: ``draw_diagrams(Path("runs/demo"))["kmmn"]`` -> ``"machine/kmmn.svg"`` or ``"figures/kmmn.png"``."""
    machine, figs = run_dir / "machine", run_dir / "figures"
    for stale in (figs / "kmmn.svg", figs / "kmmn.png"):  # drawn again, or not at all, from this run's data
        stale.unlink(missing_ok=True)
    shutil.rmtree(figs / "episodes", ignore_errors=True)
    kmmn, drawn_by = _diagram(machine / "kmmn.svg", machine / "kmmn.dot", figs / "kmmn.svg", run_dir)
    episodes, highlighted = [], []
    for dot in sorted((machine / "episodes").glob("*.dot")):
        path, by = _diagram(dot.with_suffix(".svg"), dot, figs / "episodes" / f"{dot.stem}.svg", run_dir)
        episodes.append(path)
        drawn_by = "matplotlib" if by == "matplotlib" else drawn_by
        with reading(dot):
            if _HIGHLIGHTED.search(dot.read_text()):
                highlighted.append(dot.stem)
    return {"kmmn": kmmn, "drawn_by": drawn_by, "episodes": episodes, "highlighted": highlighted}


def _tree_warning(s: dict) -> list[str]:
    """The report's warning paragraph for a machine whose states are not revisited (none otherwise).

    A summary of schema 1 (no ``warnings``) gets the warning its sizes call for, as a new one would."""
    if "warnings" in s:
        warnings = s["warnings"]
    else:
        from torchrl_a2.explain.extraction import tree_warning
        z = s["sizes"]
        steps = s["steps"] * s.get("axis_episodes", s["episodes"])
        warnings = [w for w in [tree_warning(z["raw_states"], steps, z["reduced_states"])] if w]
    return [line for w in warnings for line in (f"> **Warning.** {w}", "")]


def _sizes_lines(s: dict) -> list[str]:
    """The "Moore machine network" section: what was recorded and the machine's sizes beside the paper's."""
    z = s["sizes"]
    net = s.get("net", "fully quantized DOB-net")
    recorded = f"Recorded from {s['episodes']} episodes x {s['steps']} steps of the {net}."
    if s.get("per_axis"):
        joint = s["distinct_codes_joint"]
        recorded += (f" One machine runs every axis, so each episode's x, y and z axes are three runs of it: "
                     f"{s['axis_episodes']} axis-episodes, codes counted per axis (jointly, the three axes' tuple "
                     f"at each step: {joint['hidden_code']} hidden, {joint['observation_code']} observation and "
                     f"{joint['action_code']} action codes). The key machine below is keyed on the x axes; the "
                     f"cycles are counted on every axis, each keyed on its own axis-episodes.")
    return [
        "## Moore machine network", "", recorded, "",
        "| quantity | ours | paper |", "| --- | ---: | ---: |",
        f"| distinct hidden codes (raw MMN states) | {z['raw_states']} | {PAPER['raw_states']} |",
        f"| distinct observation codes | {z['raw_observations']} | {PAPER['raw_observations']} |",
        f"| distinct action codes used | {z['actions_used']} of {z['action_code_space']} | {PAPER['actions_used']} |",
        f"| minimized states | {z['reduced_states']} (lower bound {z['state_lower_bound']}"
        f"{', proven minimal' if z['proven_minimal'] else ''}) | {PAPER['reduced_states']} |",
        f"| observation groups | {z['observation_groups']} (lower bound {z['observation_lower_bound']}"
        f"{', proven minimal' if z.get('observation_proven_minimal') else ''}) | {PAPER['observation_groups']} |",
        f"| reduced machine verified on the data | {'yes' if z['verified'] else 'NO'} | - |", "",
        *_tree_warning(s),
        f"Minimization took {z['minimize_seconds']:.1f} s.", "",
    ]


def _kmmn_caption(s: dict, images: dict) -> str:
    which = "the x axes' key machine" if s.get("per_axis") else "the key machine"
    text = (f"Diagram of {which}: one node per key state (K index, action code and a = the state's mean "
            "decoded action in N; double circle: the initial state), one edge per switching between key states "
            "observed in the studied episodes, labelled with how many times it was taken (wider: more often).")
    if images["drawn_by"] == "matplotlib":
        text += (" Drawn with matplotlib and networkx, Graphviz not being installed: a state's switchings to "
                 "itself are written in its node as `loop: n`.")
    return text


def _key_lines(machine_dir: Path, s: dict, studies: dict | None, images: dict) -> list[str]:
    """The "Key Moore machine" section: the key states, their table and the key machine's diagram."""
    key_states = machine_dir / "key_states.md"
    if not key_states.is_file():
        raise MissingArtifact(f"{key_states} is missing: the extract stage writes it with summary.json; rerun it")
    where = " (x axes)" if s.get("per_axis") else ""
    other = ""
    if studies:
        other = (f" Keyed the same way on their own axis-episodes, the y axes have {studies['y']['key_states']} "
                 f"and the z axes {studies['z']['key_states']} key states.")
    kmmn = images["kmmn"]
    return [
        "## Key Moore machine", "",
        f"Key states: attention (episodes visiting the state) >= {s['key']['threshold']:.0%} of "
        f"{s['key']['episodes']} studied episodes{where}; the initial state is always kept. "
        f"{len(s['key']['states'])} key states (paper: {PAPER['key_states']}).{other}", "",
        f"Key states{where}; action: the state's mean decoded action, in N.", "",
        key_states.read_text().strip(), "",
        "Threshold sweep (key states per threshold): " + ", ".join(f"{k}: {v}" for k, v in s["key"]["sweep"].items()),
        "",
        *([_kmmn_caption(s, images), "", f"![KMMN]({kmmn})"] if kmmn else
          ["(No key machine diagram: machine/kmmn.dot is missing; rerun the extract stage.)"]),
        "",
    ]


def _axis_columns(s: dict, studies: dict | None) -> list[tuple[str, dict]]:
    """The cycle table's columns: per axis where the machine runs each axis alone, else one column."""
    c = s["cycles"]
    if studies:
        return [(f"{a} axes", studies[a]) for a in ("x", "y", "z")]
    head = "x axes" if s.get("per_axis") else "episodes (one machine, all three axes)"
    return [(head, {"cyclic_episodes": c["cyclic_episodes"], "paper_cyclic_episodes": c.get("paper_cyclic_episodes"),
                    "episodes": c["episodes"], "key_states": len(s["key"]["states"]), "patterns": c["patterns"]})]


def _key_cycle_table(s: dict, studies: dict | None) -> list[str]:
    cols = _axis_columns(s, studies)
    row = lambda name, cells, paper: f"| {name} | " + " | ".join(cells) + f" | {paper} |"  # noqa: E731
    lines = ["| cyclic episodes, by definition | " + " | ".join(h for h, _ in cols) + " | paper |",
             "| --- |" + " ---: |" * (len(cols) + 1),
             row("strict: the key sequence ends on two full repetitions of one cycle",
                 [f"{v['cyclic_episodes']} of {v['episodes']}" for _, v in cols], "-")]
    if all(v.get("paper_cyclic_episodes") is not None for _, v in cols):
        lines.append(row("paper: the key sequence ends on a closed walk it goes around at least twice",
                         [f"{v['paper_cyclic_episodes']} of {v['episodes']}" for _, v in cols],
                         PAPER["cyclic_fraction"]))
    lines.append(row("key states", [str(v["key_states"]) for _, v in cols], PAPER["key_states"]))
    if s.get("per_axis") and not studies:
        lines += ["", "The y and z axes are not studied here: machine/reduced.json, which the report reads them off, "
                      "was not written (more raw states than extract.json_state_limit)."]
    return lines


def _switching_table(axis: dict) -> list[str]:
    """Per axis: how often its action switches between its saturations (no machine involved)."""
    n = axis["episodes"]
    cells = lambda vals: " | ".join(vals)  # noqa: E731
    return [
        f"Switching between saturations, read off the actions of the {n} studied episodes:", "",
        "| per axis | x | y | z |", "| --- | ---: | ---: | ---: |",
        f"| episodes whose axis switches between its saturations at least {axis['min_switches']} times | "
        + cells(f"{v} of {n}" for v in axis["cyclic_per_axis"]) + " |",
        "| steps at a saturation | " + cells(f"{v:.0%}" for v in axis["saturated_fraction_per_axis"]) + " |",
        "| mean switches between saturations per episode | "
        + cells(f"{v:.1f}" for v in axis["mean_switches_per_axis"]) + " |", "",
        f"Episodes in which every axis switches at least {axis['min_switches']} times: {axis['n_cyclic']} of {n}.",
    ]


def cycle_lines(s: dict, studies: dict | None, images: dict) -> list[str]:
    """The "Cyclic switchings" section: cycles per definition and axis, the saturation switchings,
    the strict cyclic patterns (or that there are none) and the episodes' diagrams, captioned."""
    cols = _axis_columns(s, studies)
    patterns = [(h, p) for h, v in cols for p in v["patterns"]]
    lines = ["## Cyclic switchings", "", *_key_cycle_table(s, studies), ""]
    if s["cycles"].get("axis"):
        lines += [*_switching_table(s["cycles"]["axis"]), ""]
    lines += [f"Distinct strict cyclic patterns: {len({tuple(p['cycle']) for _, p in patterns})} "
              f"(paper: {PAPER['cyclic_patterns']}).", ""]
    if patterns:
        lines += ["| axes | cyclic pattern (key states) | episodes |", "| --- | --- | ---: |"]
        lines += [f"| {h} | {' -> '.join(map(str, p['cycle']))} | {p['episodes']} |" for h, p in patterns]
    else:
        lines.append("No studied episode ends on two full repetitions of one cycle: there is no strict cyclic "
                     "pattern to list.")
    return lines + _episode_lines(s, images)


def _episode_lines(s: dict, images: dict) -> list[str]:
    if not images["episodes"]:
        return []
    where = " (x axes)" if s.get("per_axis") else ""
    red = images["highlighted"]
    text = (f"Key-state switchings of the first {len(images['episodes'])} studied episodes{where}, one diagram each: "
            "the key states the episode visits and its switchings between them, labelled with how often each "
            "occurred. ")
    text += (f"An episode's converged cycle is drawn in red ({', '.join(red)})." if red else
             "No drawn episode converged to a strict cycle, so nothing is highlighted.")
    return ["", text, ""] + [f"![{Path(p).stem}]({p})" for p in images["episodes"]]


def _sync_lines(s: dict, dt: float, bound: float) -> list[str]:
    fires = ("a key state of that axis's own key machine (the x axes' above; the y and z axes' keyed the same way) "
             "fires" if s.get("per_axis") else "a key state of the machine (one machine for all three axes) fires")
    return ["", f"Synchronisation: the disturbance force d and the negated control -u, both in N, against time in s "
                f"(dt = {dt:g} s), one row per drawn episode and one column per axis; black dots: steps at which "
                f"{fires}; dotted: the action bound +-{bound:g} N. Where -u follows d, the control cancels the "
                "disturbance.", "",
            "![synchronisation](figures/synchronisation.png)", ""]


def _policy_lines(mp: dict | None) -> list[str]:
    if not mp:
        return []
    return [
        "## The machine as a policy", "",
        "The reduced machine run closed-loop (encode the observation, follow the transition recorded for its "
        "code from the current state, decode the new state's action). It never asks the network: "
        + _FALLBACK_TEXT[mp.get("fallback", "group")]
        + " Measured on episodes the machine was not extracted from (seeds disjoint from the recorded ones), "
        "beside the network on the same episodes.", "",
        "| | machine | network |", "| --- | ---: | ---: |",
        f"| mean R [m] | {mp['R']:.3f} | {mp['network_R']:.3f} |",
        f"| mean reward | {mp['reward']:.1f} | {mp['network_reward']:.1f} |",
        f"| step-level action agreement | {mp['action_agreement']:.1%} | - |",
        f"| steps needing a fallback | {mp['fallback_fraction']:.1%} | - |",
        f"| episodes | {mp['episodes']} | {mp['episodes']} |", "",
    ]


def machine_section(machine_dir: Path, s: dict, images: dict, studies: dict | None = None,
                    sync: tuple[float, float] | None = None) -> list[str]:
    """The report's machine sections, from ``summary.json`` (``s``, checked), the files beside it,
    the diagrams ``images`` (:func:`draw_diagrams`), the y and z axes' ``studies``
    (:func:`~torchrl_a2.report.axes.axis_studies`) and, where the synchronisation figure was drawn,
    ``sync = (dt, bound)``."""
    lines = _sizes_lines(s) + _key_lines(machine_dir, s, studies, images) + cycle_lines(s, studies, images)
    if sync is not None:
        lines += _sync_lines(s, *sync)
    return lines + _policy_lines(s.get("machine_policy"))
