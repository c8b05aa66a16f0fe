"""Export: DOT of the KMMN and of an episode's switchings, rendering, networkx graphs."""
import shutil
import subprocess

import networkx as nx
import numpy as np
import pytest
import torch

from torchrl_a2.analysis.diagrams import episode_to_dot, kmmn_to_dot, render, to_networkx, write_dot
from torchrl_a2.analysis.keymachine import KeyMooreMachine, KeyState, KeyTransition
from torchrl_a2.analysis.minimize import minimize
from torchrl_a2.analysis.moore import MooreMachine
from torchrl_a2.analysis.synthetic import synthetic_machine_data

torch.set_num_threads(1)

HAS_DOT = shutil.which("dot") is not None


@pytest.fixture(scope="module")
def kmmn():
    """Four key states; episode 0 converges to (1, 2, 3), episode 1 never converges."""
    keys = [KeyState(0, 0, 2, True, (0, 0, 0, 0), (0.0, 0.0, 0.0)),
            KeyState(1, 5, 2, False, (1, 1, 1, 1), (2.0, 2.0, 2.0)),
            KeyState(2, 7, 2, False, (-1, -1, -1, -1), (-2.0, -2.0, -1.996)),
            KeyState(3, 9, 2, False, (1, -1, 1, -1), (2.0, -2.0, 2.0))]
    visits = [[0, 1, 2, 3, 1, 2, 3, 1, 2, 3], [0, 2, 1, 3, 2]]
    transitions = [KeyTransition(0, 1, 1, 1, 0), KeyTransition(0, 2, 1, 1, 2), KeyTransition(1, 2, 3, 1, 0),
                   KeyTransition(2, 3, 3, 1, 1), KeyTransition(3, 1, 2, 1, 0), KeyTransition(2, 1, 1, 1, 0),
                   KeyTransition(1, 3, 1, 1, 0), KeyTransition(3, 2, 1, 1, 0)]
    structural = transitions + [KeyTransition(3, 0, 0, 0, 4)]
    return KeyMooreMachine(keys, attention=[2] * 10, initial_states=[0], episodes=[0, 1], threshold=1.0,
                           episode_key_visits=visits, episode_key_steps=[list(range(len(v))) for v in visits],
                           observed_transitions=transitions, structural_transitions=structural)


@pytest.fixture(scope="module")
def machines():
    synth = synthetic_machine_data(n_states=6, n_actions=4, n_symbols=4, n_episodes=30, n_steps=30,
                                   hidden_codes_per_state=5, observation_codes_per_symbol=5, seed=0)
    machine = MooreMachine.from_rollouts(synth.data)
    return machine, minimize(machine)


def edges_of(dot):
    return {(e.get_source(), e.get_destination()): e for e in dot.get_edges()}


def test_kmmn_dot_nodes_and_edges(kmmn):
    dot = kmmn_to_dot(kmmn, title="KMMN of run 1")
    nodes = {n.get_name(): n for n in dot.get_nodes()}
    assert set(nodes) == {"k0", "k1", "k2", "k3"}
    assert nodes["k0"].get("shape") == "doublecircle"
    assert all(nodes[k].get("shape") == "circle" for k in ("k1", "k2", "k3"))
    label = nodes["k2"].get("label")
    assert "K2" in label and "code [-1, -1, -1, -1]" in label and "a = [-2.00, -2.00, -2.00]" in label
    assert "(initial)" in nodes["k0"].get("label") and "(initial)" not in label
    edges = edges_of(dot)
    assert set(edges) == {(f"k{t.source}", f"k{t.target}") for t in kmmn.structural_transitions}
    assert edges[("k1", "k2")].get("label") == "3"
    assert float(edges[("k1", "k2")].get("penwidth")) > float(edges[("k3", "k1")].get("penwidth")) \
        > float(edges[("k0", "k1")].get("penwidth"))
    assert edges[("k3", "k0")].get("style") == "dashed"  # structural only
    assert edges[("k1", "k2")].get("style") is None
    text = dot.to_string()
    assert text.startswith("digraph kmmn {") and "KMMN of run 1" in text


def test_episode_dot_highlights_converged_cycle(kmmn):
    dot = episode_to_dot(kmmn, 0)
    assert "cycle [1, 2, 3]" in dot.get("label")
    nodes = {n.get_name(): n for n in dot.get_nodes()}
    assert set(nodes) == {"k0", "k1", "k2", "k3"}
    assert [k for k, n in nodes.items() if n.get("color") == "red"] == ["k1", "k2", "k3"]
    edges = edges_of(dot)
    assert set(edges) == {("k0", "k1"), ("k1", "k2"), ("k2", "k3"), ("k3", "k1")}
    red = {p for p, e in edges.items() if e.get("color") == "red"}
    assert red == {("k1", "k2"), ("k2", "k3"), ("k3", "k1")}
    assert edges[("k1", "k2")].get("label") == "3" and edges[("k3", "k1")].get("label") == "2"


def test_episode_dot_without_cycle(kmmn):
    dot = episode_to_dot(kmmn, 1)
    assert "no converged cycle" in dot.get("label")
    assert "red" not in dot.to_string()
    assert set(edges_of(dot)) == {("k0", "k2"), ("k2", "k1"), ("k1", "k3"), ("k3", "k2")}
    # An explicit cycle is highlighted even when the episode did not converge to it.
    forced = episode_to_dot(kmmn, 1, cycle=[2, 1])
    red = {p for p, e in edges_of(forced).items() if e.get("color") == "red"}
    assert red == {("k1", "k2"), ("k2", "k1")}
    assert edges_of(forced)[("k1", "k2")].get("label") == "0"  # part of the cycle, never taken here
    assert "red" not in episode_to_dot(kmmn, 0, cycle=()).to_string()
    with pytest.raises(ValueError, match="episode 5 is not among the studied"):
        episode_to_dot(kmmn, 5)
    with pytest.raises(ValueError, match=r"outside 0..3"):
        episode_to_dot(kmmn, 0, cycle=[1, 7])


def test_write_dot(kmmn, tmp_path):
    path = write_dot(kmmn_to_dot(kmmn), tmp_path / "sub" / "kmmn.dot")
    assert path.read_text() == kmmn_to_dot(kmmn).to_string()
    assert [p.name for p in path.parent.iterdir()] == ["kmmn.dot"]  # no temporary file left
    assert path.stat().st_mode & 0o044 == 0o044  # readable by others, unlike a bare mkstemp file
    if HAS_DOT:  # Graphviz reads the file back with every edge (pydot's parser warns under pytest)
        canon = subprocess.run(["dot", "-Tcanon", str(path)], capture_output=True, text=True, check=True).stdout
        assert canon.count("->") == len(kmmn.transitions)


@pytest.mark.skipif(not HAS_DOT, reason="Graphviz 'dot' is not installed")
def test_render_svg_and_png(kmmn, tmp_path):
    svg = render(kmmn_to_dot(kmmn, title="KMMN"), tmp_path / "kmmn.svg")
    text = svg.read_text()
    assert "<svg" in text and "K3" in text and "KMMN" in text
    png = render(episode_to_dot(kmmn, 0), tmp_path / "episode0.png", format="png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode0.png", "kmmn.svg"]
    with pytest.raises(ValueError, match="format must be one of"):
        render(kmmn_to_dot(kmmn), tmp_path / "x.gif", format="gif")


def dense_kmmn(n_keys):
    """A KMMN whose key states are all connected: a hard layout for Graphviz 'dot'."""
    keys = [KeyState(i, i, 1, i == 0, (1, 0), (2.0, 0.0)) for i in range(n_keys)]
    transitions = [KeyTransition(i, j, 1 + (i * j) % 5, 1, 0) for i in range(n_keys) for j in range(n_keys)]
    return KeyMooreMachine(keys, attention=[1] * n_keys, initial_states=[0], episodes=[0], threshold=1.0,
                           episode_key_visits=[[0]], episode_key_steps=[[0]], observed_transitions=transitions)


@pytest.mark.skipif(not HAS_DOT or shutil.which("sfdp") is None, reason="Graphviz is not installed")
def test_render_dense_graph(tmp_path):
    dense = kmmn_to_dot(dense_kmmn(16))
    assert len(dense.get_edges()) == 256
    assert "<svg" in render(dense, tmp_path / "dense.svg").read_text()  # auto: sfdp above 150 edges
    with pytest.raises(RuntimeError, match=r"Graphviz 'dot' did not lay out the graph \(1600 edges\) within 0.5 s"):
        render(kmmn_to_dot(dense_kmmn(40)), tmp_path / "slow.svg", prog="dot", timeout=0.5)
    assert not (tmp_path / "slow.svg").exists()
    assert len(kmmn_to_dot(dense_kmmn(16), min_count=5).get_edges()) == sum(
        1 + (i * j) % 5 >= 5 for i in range(16) for j in range(16))
    with pytest.raises(RuntimeError, match="'nosuchlayout' was not found"):
        render(dense, tmp_path / "x.svg", prog="nosuchlayout")


def test_render_without_graphviz(kmmn, tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(RuntimeError, match=r"Graphviz 'dot' was not found on PATH; install it \(e.g. apt-get "
                                           r"install graphviz\) or use the .dot file"):
        render(kmmn_to_dot(kmmn), tmp_path / "kmmn.svg")
    assert not (tmp_path / "kmmn.svg").exists()
    assert write_dot(kmmn_to_dot(kmmn), tmp_path / "kmmn.dot").exists()  # DOT needs no Graphviz


def test_networkx_of_moore_machine(machines):
    machine, _ = machines
    graph = to_networkx(machine)
    assert isinstance(graph, nx.MultiDiGraph)
    assert graph.number_of_nodes() == machine.n_states
    assert graph.number_of_edges() == machine.n_transitions
    s, o, d, c = (int(machine.transition_state[0]), int(machine.transition_observation[0]),
                  int(machine.transition_next[0]), int(machine.transition_count[0]))
    assert graph.edges[s, d, o] == {"observation": o, "count": c}
    assert sum(c for _, _, c in graph.edges(data="count")) == int(machine.transition_count.sum())
    assert graph.nodes[0]["initial"] and graph.nodes[0]["action"] == int(machine.state_action[0])


def test_networkx_of_reduced_machine(machines):
    _, reduced = machines
    graph = to_networkx(reduced)
    assert isinstance(graph, nx.MultiDiGraph)
    assert graph.number_of_nodes() == reduced.n_states
    assert graph.number_of_edges() == int((reduced.transition >= 0).sum())
    g, x = map(int, np.argwhere(reduced.transition >= 0)[0])
    assert graph.edges[g, int(reduced.transition[g, x]), x]["count"] == int(reduced.transition_count[g, x])
    assert [n for n, init in graph.nodes(data="initial") if init] == reduced.initial_groups.tolist()


def test_networkx_of_kmmn(kmmn, machines):
    graph = to_networkx(kmmn)
    assert isinstance(graph, nx.DiGraph) and not graph.is_multigraph()
    assert graph.number_of_nodes() == 4 and graph.number_of_edges() == len(kmmn.structural_transitions)
    assert graph.edges[1, 2]["count"] == 3 and graph.edges[3, 0]["min_relays"] == 4
    assert graph.nodes[0]["initial"] and graph.nodes[2]["action_code"] == "-1,-1,-1,-1"
    _, reduced = machines
    built = KeyMooreMachine.from_machine(reduced)
    built_graph = to_networkx(built)
    assert built_graph.number_of_nodes() == built.n_key_states
    assert built_graph.number_of_edges() == len(built.observed_transitions)
    assert set(built_graph.edges) == {(t.source, t.target) for t in built.observed_transitions}
    with pytest.raises(TypeError, match="to_networkx"):
        to_networkx("not a machine")


def test_graphml_round_trip_of_every_machine(kmmn, machines, tmp_path):
    machine, reduced = machines
    for name, m in (("raw", machine), ("reduced", reduced), ("key", kmmn)):
        graph = to_networkx(m)
        path = tmp_path / f"{name}.graphml"
        nx.write_graphml(graph, path)
        back = nx.read_graphml(path, node_type=int)
        assert back.number_of_nodes() == graph.number_of_nodes()
        assert back.number_of_edges() == graph.number_of_edges()
    assert nx.read_graphml(tmp_path / "key.graphml", node_type=int).nodes[2]["action_code"] == "-1,-1,-1,-1"


def test_dot_of_raw_and_reduced_machines_and_its_cap(kmmn, machines):
    from torchrl_a2.analysis.diagrams import machine_to_dot

    machine, reduced = machines
    for m in (machine, reduced):
        dot = machine_to_dot(m, title="machine")
        assert len(dot.get_nodes()) == len(m.state_actions)
        total = sum(int(e.get("label")) for e in dot.get_edges())
        assert total == int(m.edges().count.sum())
    with pytest.raises(ValueError, match=rf"has {machine.n_states} states, more than max_states=2"):
        machine_to_dot(machine, max_states=2)
    with pytest.raises(TypeError, match="machine_to_dot"):
        kmmn_to_dot(reduced)
    with pytest.raises(TypeError, match="kmmn_to_dot"):
        machine_to_dot(kmmn)


def test_aalpy_round_trip(machines):
    pytest.importorskip("aalpy")
    from aalpy.automata import MooreMachine as AalpyMooreMachine

    from torchrl_a2.analysis import MooreMachine, from_aalpy, to_aalpy

    machine, reduced = machines
    for m in (machine, reduced):
        automaton = to_aalpy(m)
        assert isinstance(automaton, AalpyMooreMachine) and automaton.size == len(m.state_actions)
        back = from_aalpy(automaton)
        assert isinstance(back, MooreMachine) and back.n_states == len(m.state_actions)
        assert back.n_transitions == len(m.edges().count)
        # The same machine: every state's output and successors agree with the original's (initial first).
        again = to_aalpy(back)
        setup, setup_again = automaton.to_state_setup(), again.to_state_setup()
        assert sorted(map(str, (out for out, _ in setup.values()))) == sorted(map(str, (out for out, _ in setup_again.values())))
        assert sum(len(t) for _, t in setup.values()) == sum(len(t) for _, t in setup_again.values())
    # the raw machine keeps its codes: every recorded transition and action is there, under the same codes
    back = from_aalpy(to_aalpy(machine))
    state_of = {tuple(c): i for i, c in enumerate(back.hidden_codes)}
    obs_of = {tuple(c): j for j, c in enumerate(back.observation_codes)}
    src, obs, dst, _ = machine.edges()
    for s_, o_, d_ in zip(src, obs, dst):
        s2 = state_of[tuple(machine.hidden_codes[s_])]
        assert back.successor(s2, obs_of[tuple(machine.observation_codes[o_])]) == state_of[tuple(machine.hidden_codes[d_])]
    for s_ in range(machine.n_states):
        a, b = machine.state_action_code(s_), back.state_action_code(state_of[tuple(machine.hidden_codes[s_])])
        assert (a is None and b is None) or np.array_equal(a, b)
    assert back.initial_states.tolist() == [state_of[tuple(machine.hidden_codes[machine.initial_states[0]])]]


def test_missing_aalpy_names_the_extra(machines, monkeypatch):
    import builtins

    from torchrl_a2.analysis import to_aalpy

    real_import = builtins.__import__

    def no_aalpy(name, *args, **kwargs):
        if name.startswith("aalpy"):
            raise ImportError("No module named 'aalpy'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_aalpy)
    with pytest.raises(ImportError, match=r"pip install 'torchrl-a2\[aalpy\]'"):
        to_aalpy(machines[1])


# --- drawn without Graphviz (matplotlib + networkx; issue 29) -------------------------------------------
def _texts(fig) -> list[str]:
    return [t.get_text() for ax in fig.axes for t in ax.texts] + [t.get_text() for t in fig.texts]


def test_draw_dot_keeps_the_labels_of_nodes_and_edges_and_writes_a_caption(kmmn, tmp_path):
    from torchrl_a2.analysis.diagram_plot import DEFAULT_CAPTION, draw_dot, has_highlight

    dot = kmmn_to_dot(kmmn, title="KMMN of run 1")
    fig = draw_dot(dot, tmp_path / "kmmn.png")
    texts = _texts(fig)
    for key in kmmn.key_states:  # every node with its action
        node = next(t for t in texts if t.startswith(f"K{key.index}"))
        assert "a = [" + ", ".join(f"{v:.2f}" for v in key.action) + "]" in node
    observed = {str(t.count) for t in kmmn.transitions if t.source != t.target}
    assert observed <= set(texts)  # every edge label drawn
    assert fig.axes[0].get_title() == "KMMN of run 1" and DEFAULT_CAPTION in texts
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "never observed (structural)" in legend and "converged cycle" not in legend  # nothing red here
    assert not has_highlight(dot)
    assert (tmp_path / "kmmn.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "kmmn.png").stat().st_size > 10_000
    svg = tmp_path / "kmmn.svg"
    draw_dot(dot, svg, caption="the key machine")
    assert "<svg" in svg.read_text() and svg.stat().st_size > 10_000


def test_draw_dot_of_an_episode_shows_its_cycle_in_red(kmmn, tmp_path):
    from matplotlib.colors import to_hex

    from torchrl_a2.analysis.diagram_plot import draw_dot, has_highlight

    dot = episode_to_dot(kmmn, 0)
    assert has_highlight(dot) and not has_highlight(episode_to_dot(kmmn, 1))
    fig = draw_dot(dot)
    legend = fig.axes[0].get_legend()
    assert "converged cycle" in [t.get_text() for t in legend.get_texts()]
    red = [t.get_text() for t in fig.axes[0].texts if to_hex(t.get_color()) == to_hex("red")]
    assert {t.split("\n")[0] for t in red} >= {"K1", "K2", "K3"}  # the cycle's nodes and edge labels in red
    assert "cycle [1, 2, 3]" in fig.axes[0].get_title()


def test_draw_dot_writes_self_loops_into_their_node(tmp_path):
    from torchrl_a2.analysis.diagram_plot import draw_dot, read_dot

    path = tmp_path / "loop.dot"
    path.write_text('digraph g {\nlabel="two states";\na [label="A\\na = [1.00]"];\nb [label="B"];\n'
                    'a -> a [label=7];\na -> b [label=2, color=red];\n}\n')
    fig = draw_dot(read_dot(path))
    texts = _texts(fig)
    assert "A\na = [1.00]\nloop: 7" in texts and "2" in texts and fig.axes[0].get_title() == "two states"
    (tmp_path / "empty.dot").write_text("not a graph")
    with pytest.raises(ValueError, match="holds no DOT graph"):
        read_dot(tmp_path / "empty.dot")


def test_render_or_draw_falls_back_to_matplotlib_without_graphviz(kmmn, tmp_path, monkeypatch):
    from torchrl_a2.analysis.diagram_plot import render_or_draw

    if HAS_DOT:
        assert render_or_draw(kmmn_to_dot(kmmn), tmp_path / "with" / "kmmn.svg") == tmp_path / "with" / "kmmn.svg"
        assert "<svg" in (tmp_path / "with" / "kmmn.svg").read_text()
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # no Graphviz 'dot'
    out = render_or_draw(kmmn_to_dot(kmmn), tmp_path / "without" / "kmmn.svg")
    assert out == tmp_path / "without" / "kmmn.png"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert sorted(p.name for p in out.parent.iterdir()) == ["kmmn.png"]
