"""The report's first section for a hybrid Moore machine network: its modes at a glance, checked.

Reads ``machine/summary.json``'s ``hybrid_machine`` entry (written by
:meth:`~torchrl_a2.explain.hybrid.HybridMachineSource.write_run_extras`) and copies the mode diagram into
``figures/``. Usage: ``hybrid_machine_lines(run_dir / "machine", summary, run_dir / "figures")``.
"""
from __future__ import annotations

import shutil
from pathlib import Path

__all__ = ["hybrid_machine_lines"]


def _share(entry: dict) -> str:
    lo, hi = entry["ci95"]
    return f"{entry['share']:.2%} (95% CI {lo:.2%} to {hi:.2%})"


def _fidelity_table(f: dict) -> list[str]:
    return [
        f"| held-out check ({f['episodes']} episodes of seed {f['seed']}, none used to extract or fit) | value |",
        "| --- | --- |",
        f"| R of the hybrid controller (the machine alone switching) [m] | {f['R']:.3f} |",
        f"| R of the network it was extracted from [m] | {f['net_R']:.3f} |",
        f"| R of the DOB-net it imitates [m] | {f['dobnet_R']:.3f} |",
        f"| modes agreeing with the network's, run alongside on the same observations | {_share(f['net_agreement'])} |",
        f"| steps on a (state, observation code) pair never recorded or queried (fallback) | {_share(f['fallback'])} |",
        f"| modes agreeing with the DOB-net's regime on the hybrid's own loop | "
        f"{_share(f['regime_agreement_on_hybrid_loop'])} |",
        f"| the machine's modes agreeing with the DOB-net's regime on the DOB-net's own rollouts | "
        f"{_share(f['regime_agreement_on_dobnet_rollouts'])} |",
    ]


_GUARD_NAMES = {"u_lin": "the linear law's output u_lin [N]", "q": "the position q [m]", "v": "the velocity v [m/s]"}


def _guards_read(names) -> str:
    """``"the linear law's output u_lin [N], the position q [m] and the velocity v [m/s]"``."""
    words = [_GUARD_NAMES.get(str(n), f"`{n}`") for n in names]
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


def _diagram_lines(h: dict, machine_dir: Path, figs: Path) -> list[str]:
    d = h["mode_diagram"]
    figs.mkdir(parents=True, exist_ok=True)
    src = machine_dir / d["figure"]
    if not src.exists():
        return [f"(mode diagram {src} missing: rerun the extract stage)", ""]
    shutil.copyfile(src, figs / d["figure"])
    held = d["held_out"]
    return [
        f"![the machine's modes]({'figures/' + d['figure']})", "",
        d["caption"], "",
        f"The diagram merges every state of the key machine that emits the same mode into one node "
        f"({d['nodes']} nodes covering {d['coverage']:.1%} of the recorded steps); its guards read "
        f"{_guards_read(d.get('guards_read', ['u_lin']))}. Run as a predictor on the held-out episodes, it gives the machine's next "
        f"mode on {held['one_step']:.1%} of the steps from the machine's current mode, and running on its own "
        f"from the first mode it matches the machine's whole mode sequence on {held['free_running']:.1%} of the "
        f"steps (never switching would match {held['persistence']:.1%} one step ahead). "
        + (f"The cycle drawn is the one {held['cycle_episodes']} of the {held['studied_axis_episodes']} studied "
           "axis-episodes end on (the last two repetitions of their switchings alike). " if d.get("cycle") else
           "No studied axis-episode ends on a repeated cycle of modes. ")
        + "The full machine is "
        "`machine/reduced.json`; the key machine of each axis `machine/kmmn.json` (x), `kmmn_y.json`, `kmmn_z.json`.",
        "",
    ]


def hybrid_machine_lines(machine_dir: Path, summary: dict, figs: Path) -> list[str]:
    """The section's markdown lines; none when the summary is not a hybrid machine network's."""
    h = summary.get("hybrid_machine")
    if not isinstance(h, dict):
        return []
    per_axis = ", ".join(f"{a} {n} of {summary['key']['episodes']}" for a, n in zip("xyz", h["paper_cyclic_per_axis"]))
    keys = ", ".join(f"{a} {n}" for a, n in zip("xyz", h["key_states_per_axis"]))
    comp = h["completion"]
    return [
        "## The explanation at a glance: a hybrid controller whose switching is the extracted machine", "",
        f"One Moore machine, shared by the three axes, chooses each axis's mode from its state and the code of "
        f"the axis's position, velocity and disturbance-observer estimate; the mode's law acts (-bound, the affine "
        f"law, +bound). Its {summary['sizes']['reduced_states']} states (proven minimal: "
        f"{summary['sizes']['proven_minimal']}) come from {comp['recorded_states']} recorded and "
        f"{comp['queried_states']} queried states ({comp['recorded_transitions']} recorded and "
        f"{comp['queried_transitions']} queried transitions); key states per axis: {keys}; episodes converging "
        f"to a cycle in the paper's sense, per axis: {per_axis}.", "",
        *_diagram_lines(h, machine_dir, figs),
        *_fidelity_table(h["fidelity"]), "",
        "The disturbance and the control it meets, key-state firings marked, are in the synchronisation figure "
        "below (the machine's key machine section).", "",
    ]


#: The fields of a machine-driven hybrid stage's ``hybrid/summary.json`` the report reads.
MACHINE_HYBRID_SUMMARY = {
    "kind": str, "episodes": int, "seed": int, "regulation_error": {"mean": float, "median": float},
    "reward": {"mean": float, "median": float}, "fallback": float, "mode_shares": [float],
    "switches_per_episode": float, "law": [float],
    "compared": {"*": {"label": str, "regulation_error": {"mean": float, "median": float},
                       "reward": {"mean": float, "median": float}}},
}


def _row(label: str, s: dict, lead: float | None) -> str:
    r = s["regulation_error"]
    vs = f"{1 - r['mean'] / lead:+.1%}" if lead else "-"
    return f"| {label} | {r['mean']:.3f} | {r['median']:.3f} | {s['reward']['mean']:.1f} | {vs} |"


def machine_hybrid_lines(s: dict) -> list[str]:
    """The hybrid section of a machine-driven hybrid stage (``s``: its checked ``summary.json``)."""
    lead = s["compared"].get("dob-pd-lead", {}).get("regulation_error", {}).get("mean")
    k = s["law"]
    shares = ", ".join(f"{name} {x:.1%}" for name, x in zip(("saturated low", "linear", "saturated high"),
                                                            s["mode_shares"]))
    return [
        "## The hybrid controller whose switching is the extracted machine", "",
        f"The machine extracted above, run alone, chooses each axis's mode; in the linear mode the law "
        f"u = clip({k[0]:+.2f} q {k[1]:+.2f} v {k[2]:+.2f} d_hat {k[3]:+.2f} delta_d_hat {k[4]:+.2f}) N acts "
        f"(q in m, v in m/s, d_hat the disturbance observer's estimate in N). The same {s['episodes']} episodes "
        f"(seed {s['seed']}) as every policy above:", "",
        "| policy | mean R [m] | median R [m] | mean reward | R better than DOB + PD with lead |",
        "| --- | ---: | ---: | ---: | ---: |",
        _row("**hybrid controller, the machine switching**", s, lead),
        *(_row(c["label"], c, lead) for c in s["compared"].values()), "",
        f"Its modes: {shares} of the steps; {s['switches_per_episode']:.1f} switches an episode (all axes); "
        f"{s['fallback']:.2%} of the axis-steps on a (state, code) pair the machine never recorded or was "
        "queried on (it then follows the recorded transition of the nearest code).", "",
    ]
