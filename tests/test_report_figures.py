"""Figures and captions for reading (issue 29): every plot's axes labelled with units and a legend
where it shows several series; captions that say what is drawn; the diagrams drawn without
Graphviz; the y and z axes of a per-axis machine studied as the x axes are."""
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_a2.analysis.keymachine import KeyMooreMachine
from torchrl_a2.analysis.minimize import minimize
from torchrl_a2.analysis.moore import MooreMachine
from torchrl_a2.analysis.switching import analyse_cycles
from torchrl_a2.analysis.synthetic import synthetic_machine_data
from torchrl_a2.errors import ArtifactError
from torchrl_a2.report import build_report
from torchrl_a2.report.axes import axis_studies
from torchrl_a2.report.figures import (comparison_figure, learning_curve_figure, mode_phase_figure,
                                       synchronisation_figure, trajectory_figure)
from torchrl_a2.report.machine import cycle_lines

torch.set_num_threads(1)

FIXTURE = Path(__file__).parent / "data" / "run_5266490" / "run"  # a small run of the quantized DOB-net
PNG = b"\x89PNG\r\n\x1a\n"


def _series(ax) -> int:
    """The plotted series of ``ax``: its lines and point or wire collections."""
    return len(ax.lines) + len(ax.collections)


def assert_readable(fig, units: dict[str, str] | None = None) -> None:
    """Every Axes of ``fig`` has x and y (and z) labels and, with several series, a legend (its own or
    the figure's) whose entries are named; ``units`` maps "x"/"y"/"z" to a unit every such label names."""
    assert fig.axes
    for ax in fig.axes:
        labels = {"x": ax.get_xlabel(), "y": ax.get_ylabel()}
        if hasattr(ax, "get_zlabel"):
            labels["z"] = ax.get_zlabel()
        assert all(labels.values()), f"unlabelled axis in {labels} ({ax.get_title()!r})"
        for name, unit in (units or {}).items():
            assert unit in labels[name], f"{name} label {labels[name]!r} lacks {unit!r}"
        if _series(ax) >= 2:
            legends = [ax.get_legend()] if ax.get_legend() is not None else list(fig.legends)
            assert legends, f"no legend for the {_series(ax)} series of {ax.get_title()!r}"
            assert all(t.get_text() for lg in legends for t in lg.get_texts())


def _sync_episode(e: int, t: int = 40, per_axis: bool = False) -> dict:
    g = torch.Generator().manual_seed(e)
    ep = {"episode": e, "disturbance": torch.randn(t, 3, generator=g),
          "action": torch.randn(t, 3, generator=g).clamp(-2, 2), "key_steps": [0, 5, 9]}
    if per_axis:
        ep["key_steps_axis"] = [[0, 5, 9], [1, 2], [30]]
    return ep


def test_comparison_and_learning_curves_are_labelled_with_units():
    per_episode = {name: {"reward": -torch.rand(20) * 100, "regulation_error": torch.rand(20)}
                   for name in ("dobnet", "quantized", "dob-pd-lead", "pd")}
    assert_readable(comparison_figure(per_episode, "regulation_error"), {"y": "[m]"})
    assert_readable(comparison_figure(per_episode, "reward"))
    assert_readable(learning_curve_figure({"a": [(0, 2.0), (1, 1.0)], "b": [(0, 3.0), (2, 1.5)]},
                                          references={"DOB-net": 0.7}), {"x": "[min]"})


def test_trajectories_have_metre_axes_and_a_legend_of_policies_and_spheres():
    g = torch.Generator().manual_seed(0)
    examples = {name: {"states": torch.randn(4, 21, 6, generator=g) * 0.3} for name in ("dobnet", "quantized")}
    fig = trajectory_figure(examples, labels={"dobnet": "DOB-net", "quantized": "quantized DOB-net"})
    assert_readable(fig, {"x": "x [m]", "y": "y [m]", "z": "z [m]"})
    entries = [t.get_text() for t in fig.legends[0].get_texts()]
    assert entries == ["DOB-net: position", "quantized DOB-net: position", "DOB-net: sphere of radius R",
                       "quantized DOB-net: sphere of radius R"]


@pytest.mark.parametrize("per_axis", [False, True])
def test_synchronisation_is_labelled_in_newtons_and_seconds_per_axis(per_axis):
    fig = synchronisation_figure([_sync_episode(0, per_axis=per_axis), _sync_episode(1, per_axis=per_axis)],
                                 dt=0.05, bound=2.0)
    assert len(fig.axes) == 6 and [ax.get_title() for ax in fig.axes[:3]] == ["x axis", "y axis", "z axis"]
    assert_readable(fig, {"x": "[s]", "y": "[N]"})
    assert fig.axes[0].get_ylabel().startswith("episode 0") and fig.axes[3].get_ylabel().startswith("episode 1")
    entries = [t.get_text() for t in fig.legends[0].get_texts()]
    assert entries == ["disturbance d", "negated control -u", "key state fires", "action bound +-2 N"]
    fired = [np.round(ax.collections[0].get_offsets()[:, 0] / 0.05).astype(int).tolist() for ax in fig.axes[:3]]
    assert fired == ([[0, 5, 9], [1, 2], [30]] if per_axis else [[0, 5, 9]] * 3)  # each axis's own firings


def test_hybrid_modes_are_labelled_per_axis_with_one_legend():
    g = torch.Generator().manual_seed(0)
    phase = torch.rand(3, 50, 3, generator=g) * 2 * np.pi
    modes = torch.randint(0, 3, (3, 50, 3), generator=g)
    fig = mode_phase_figure(phase, modes, modes.roll(1, 1))
    assert_readable(fig, {"x": "[rad]"})
    assert len(fig.legends[0].get_texts()) == 6


# --- the report ----------------------------------------------------------------------------------------
def _fixture_run(tmp_path) -> Path:
    root = tmp_path / "run"
    shutil.copytree(FIXTURE, root)
    return root


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_report_without_graphviz_still_shows_every_diagram(tmp_path, monkeypatch):
    root = _fixture_run(tmp_path)
    for svg in (root / "machine").rglob("*.svg"):  # an extract stage that ran without Graphviz
        svg.unlink()
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # and no Graphviz now: drawn by matplotlib
    text = build_report(root).read_text()
    assert "install Graphviz" not in text and "![KMMN](figures/kmmn.png)" in text
    assert "Drawn with matplotlib and networkx" in text
    drawn = [root / "figures" / "kmmn.png"] + [root / "figures" / "episodes" / f"episode_0{e}.png" for e in (0, 1)]
    for path in drawn:
        assert path.read_bytes()[:8] == PNG and path.stat().st_size > 5_000
        assert f"]({path.relative_to(root).as_posix()})" in text
    # another rebuild with the stage's SVGs back uses them, leaving no stale drawing behind
    shutil.copy(FIXTURE / "machine" / "kmmn.svg", root / "machine" / "kmmn.svg")
    text = build_report(root).read_text()
    assert "![KMMN](machine/kmmn.svg)" in text and not (root / "figures" / "kmmn.png").exists()
    assert "Drawn with matplotlib" in text  # the episodes still are


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_report_captions_say_what_is_drawn(tmp_path):
    root = _fixture_run(tmp_path)
    text = build_report(root).read_text()
    assert "## Continuous vs quantized DOB-net and the references" not in text
    assert "## Every policy on the same episodes" in text and "### Continuous vs quantized DOB-net" in text
    # no episode of the fixture converged: nothing is red, and the caption says so
    caption = next(line for line in text.splitlines() if line.startswith("Key-state switchings of the first"))
    assert not re.search(r"\bred\b", caption) and "nothing is highlighted" in caption
    assert "there is no strict cyclic pattern to list" in text and "| cyclic pattern (key states) |" not in text
    assert "| mean R [m] |" in text and "R [m]" in text
    assert "against time in s (dt = 0.05 s)" in text and "action bound +-2 N" in text
    assert "| cyclic episodes, by definition | episodes (one machine, all three axes) | paper |" in text
    assert "| per axis | x | y | z |" in text
    for name in ("synchronisation", "trajectories", "reward_comparison", "regulation_error_comparison"):
        assert (root / "figures" / f"{name}.png").read_bytes()[:8] == PNG


def test_cycle_caption_names_red_only_where_a_cycle_is_drawn():
    s = {"cycles": {"episodes": 2, "cyclic_episodes": 1, "patterns": [{"cycle": [1, 2], "episodes": 1}]},
         "key": {"states": [0, 1, 2]}}
    lines = cycle_lines(s, None, {"episodes": ["machine/episodes/episode_00.svg"], "highlighted": ["episode_00"]})
    assert any("converged cycle is drawn in red (episode_00)" in line for line in lines)
    assert "| episodes (one machine, all three axes) | 1 -> 2 | 1 |" in lines
    lines = cycle_lines(s, None, {"episodes": ["machine/episodes/episode_00.svg"], "highlighted": []})
    assert not any(re.search(r"\bred\b", line) for line in lines)


# --- the y and z axes of a per-axis machine ------------------------------------------------------------
@pytest.fixture(scope="module")
def per_axis_machine(tmp_path_factory):
    """A reduced machine of 3 x 10 axis-episodes (x axes, then y, then z) and the summary the extract
    stage writes for its x axes."""
    synth = synthetic_machine_data(n_states=5, n_actions=3, n_symbols=2, n_episodes=30, n_steps=40,
                                   hidden_codes_per_state=3, observation_codes_per_symbol=3, seed=1)
    reduced = minimize(MooreMachine.from_rollouts(synth.data))
    machine_dir = tmp_path_factory.mktemp("machine")
    reduced.to_json(machine_dir / "reduced.json")
    key = KeyMooreMachine.from_machine(reduced, episodes=5, threshold=0.8)
    cycles = analyse_cycles(key)
    summary = {"per_axis": True, "episodes": 10,
               "key": {"threshold": 0.8, "episodes": 5, "states": key.to_dict()["key_states"]},
               "cycles": {**cycles.to_dict(), "episodes": 5, "cyclic_episodes": cycles.n_cyclic,
                          "paper_cyclic_episodes": cycles.n_recurrent}}
    return reduced, machine_dir, summary


def test_y_and_z_axes_are_keyed_and_cycled_as_the_x_axes(per_axis_machine):
    reduced, machine_dir, summary = per_axis_machine
    studies = axis_studies(machine_dir, summary)
    assert set(studies) == {"x", "y", "z"} and studies["x"]["key_states"] == len(summary["key"]["states"])
    for a, first in (("y", 10), ("z", 20)):
        key = KeyMooreMachine.from_machine(reduced, episodes=list(range(first, first + 5)), threshold=0.8)
        cycles = analyse_cycles(key)
        got = studies[a]
        assert (got["key_states"], got["cyclic_episodes"], got["paper_cyclic_episodes"], got["episodes"]) == \
            (key.n_key_states, cycles.n_cyclic, cycles.n_recurrent, 5)
        assert got["key_steps"][2] == [int(k) - 1 for k in key.key_steps(first + 2) if k >= 1]
    lines = cycle_lines(summary, studies, {"episodes": [], "highlighted": []})
    assert lines[2] == "| cyclic episodes, by definition | x axes | y axes | z axes | paper |"
    strict = next(line for line in lines if line.startswith("| strict"))
    assert strict.endswith(" | ".join(f"{studies[a]['cyclic_episodes']} of 5" for a in "xyz") + " | - |")
    keys = next(line for line in lines if line.startswith("| key states"))
    assert keys == "| key states | " + " | ".join(str(studies[a]["key_states"]) for a in "xyz") + " | 6 |"


def test_axis_studies_need_a_per_axis_machine_and_its_reduced_json(per_axis_machine, tmp_path):
    _, machine_dir, summary = per_axis_machine
    assert axis_studies(machine_dir, {**summary, "per_axis": False}) is None
    assert axis_studies(tmp_path, summary) is None  # reduced.json not written: the report says so
    lines = cycle_lines(summary, None, {"episodes": [], "highlighted": []})
    assert any("The y and z axes are not studied here" in line for line in lines)
    with pytest.raises(ArtifactError, match="reduced.json: .*30 episodes, not the 60 axis-episodes"):
        axis_studies(machine_dir, {**summary, "episodes": 20})
    (tmp_path / "reduced.json").write_text(json.dumps({"nothing": 1}))
    with pytest.raises(ArtifactError, match="reduced.json"):
        axis_studies(tmp_path, summary)
