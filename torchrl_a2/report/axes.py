"""The y and z axes of a per-axis machine, studied as the extract stage studies the x axes.

A per-axis Moore machine network runs one machine on every axis, and the extract stage keys it
on the x axes of its first ``key.episodes`` episodes (axis-episode ``e`` is episode ``e``'s x
axis, ``E + e`` its y axis, ``2 E + e`` its z axis, ``E`` the recorded episodes). The report reads
the y and z axes off the same reduced machine (``machine/reduced.json``) with the same threshold
and cycle definitions, so that every axis is studied; the x axis keeps the stage's own numbers.

Examples:
    >>> axis_studies(Path("nowhere"), {"per_axis": False}) is None
    True
"""
from __future__ import annotations

from pathlib import Path

from torchrl_a2.report.inputs import reading

__all__ = ["axis_studies", "AXES"]

AXES = ("x", "y", "z")


def _study(reduced, first: int, summary: dict) -> dict:
    """One axis's key machine and cycles: its axis-episodes ``first`` .. ``first + key.episodes - 1``."""
    from torchrl_a2.analysis.keymachine import KeyMooreMachine
    from torchrl_a2.analysis.switching import analyse_cycles

    n = summary["key"]["episodes"]
    key = KeyMooreMachine.from_machine(reduced, episodes=list(range(first, first + n)),
                                       threshold=summary["key"]["threshold"])
    cycles = analyse_cycles(key, summary["cycles"].get("min_repeats", 2))
    # positions in the state sequence: 0 is the initial state, k is step k - 1 (as synchronisation.pt)
    steps = [[int(k) - 1 for k in key.key_steps(first + e) if k >= 1] for e in range(n)]
    return {"key_states": key.n_key_states, "cyclic_episodes": cycles.n_cyclic,
            "paper_cyclic_episodes": cycles.n_recurrent, "episodes": n,
            "patterns": [{"cycle": list(c), "episodes": m} for c, m in cycles.patterns.items()],
            "key_steps": steps}


def axis_studies(machine_dir: Path, summary: dict) -> dict | None:
    """Per axis (``"x"``, ``"y"``, ``"z"``) of a per-axis machine: ``key_states``, ``cyclic_episodes``
    (strict), ``paper_cyclic_episodes``, ``episodes``, ``patterns`` and, for y and z, ``key_steps``
    (per studied episode, the steps at which a key state fires); None for a machine that is not
    per-axis, or one whose ``reduced.json`` was not written (above ``extract.json_state_limit``).

    Usage: ``axis_studies(run / "machine", read_checked_json(run / "machine/summary.json", ...))``.
    """
    if not summary.get("per_axis"):
        return None
    path = Path(machine_dir) / "reduced.json"
    if not path.is_file():
        return None
    from torchrl_a2.analysis.reduced import ReducedMooreMachine

    c = summary["cycles"]
    studies = {"x": {"key_states": len(summary["key"]["states"]), "cyclic_episodes": c["cyclic_episodes"],
                     "paper_cyclic_episodes": c.get("paper_cyclic_episodes"), "episodes": c["episodes"],
                     "patterns": c["patterns"]}}
    with reading(path):
        reduced = ReducedMooreMachine.from_json(path)
        if reduced.n_episodes < 3 * summary["episodes"]:
            raise ValueError(f"{reduced.n_episodes} episodes, not the {3 * summary['episodes']} axis-episodes of "
                             f"summary.json's {summary['episodes']} episodes")
        for a in (1, 2):
            studies[AXES[a]] = _study(reduced, a * summary["episodes"], summary)
    return studies
