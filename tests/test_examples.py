"""The examples run as a user would run them: at their true defaults (each about a minute or less
here), writing only under ``--out`` (the working directory stays empty)."""
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pydot
import pytest

from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import BalancedTernaryQuantizer, load_dobnet
from torchrl_a2.modules.quantized import load_quantized

ROOT = Path(__file__).resolve().parents[1]


def run(script: str, *args: str, tmp_path: Path) -> str:
    """Runs ``examples/<script>`` from an empty working directory, which must stay empty."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / script), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=600, env={"OMP_NUM_THREADS": "1", "RL_WARNINGS": "False",
                                                       "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not list(cwd.iterdir()), f"{script} wrote outside --out: {sorted(p.name for p in cwd.iterdir())}"
    return proc.stdout


def _mean_r(out: str, name: str) -> float:
    match = re.search(re.escape(name) + r"\s*:?\s*(?:mean R\s*)?([\d.]+)", out)
    assert match, f"no R for {name!r} in:\n{out}"
    return float(match.group(1))


@pytest.mark.slow
def test_train_dobnet_example(tmp_path):
    out = run("train_dobnet.py", "--out", str(tmp_path / "t"), tmp_path=tmp_path)
    # The references on these 200 episodes (DOB + PD well ahead of saturated PD, as on 1000), and the
    # saved net reproduces the R the example printed.
    assert 0.2 < _mean_r(out, "DOB + PD") < 0.8 * _mean_r(out, "saturated PD")
    net, _ = load_dobnet(tmp_path / "t" / "dobnet.pt")
    r = evaluate(net.policy, episodes=200, seed=0).summary()["regulation_error"]["mean"]
    assert r == pytest.approx(_mean_r(out, "DOB-net"), abs=1e-3) and 0 < r < 1e4


@pytest.mark.slow  # 6 s: the not-slow subset stays under 90 s
def test_evaluate_references_example(tmp_path):
    out = run("evaluate_references.py", "--out", str(tmp_path / "e"), tmp_path=tmp_path)
    assert "DOB + PD: mean R 1.409" in out  # the reference number on seed 0, 1000 episodes
    assert (tmp_path / "e" / "references.json").is_file()


def _check_quantized(path, trained: bool, out: str):
    qnet, _ = load_quantized(path)
    assert qnet.oq is not None and qnet.aq is not None and qnet.hq is not None
    assert isinstance(qnet.oq, BalancedTernaryQuantizer) != trained and qnet.aq.code_width == 4
    r = _mean_r(out, "fully quantized      R")
    continuous = _mean_r(out, "continuous DOB-net   R")
    assert 0.5 * continuous < r < 1e4  # the loop runs, R is at least the continuous net's order


@pytest.mark.slow
def test_quantize_example(tmp_path):
    out = run("quantize_dobnet.py", "--out", str(tmp_path / "q"), tmp_path=tmp_path)
    _check_quantized(tmp_path / "q" / "quantized_dobnet.pt", False, out)


@pytest.mark.slow  # 17 s
def test_quantize_example_trained_quantizers_tiny(tmp_path):
    out = run("quantize_dobnet.py", "--out", str(tmp_path / "p"), "--episodes", "4", "--steps", "5",
              "--rounds", "1", "--eval-episodes", "8", "--imitation-episodes", "8", "--updates", "2", "--trained-oq-hq",
              tmp_path=tmp_path)
    _check_quantized(tmp_path / "p" / "quantized_dobnet.pt", True, out)


@pytest.mark.slow
def test_extract_example(tmp_path):
    out = run("extract_machine.py", "--out", str(tmp_path / "x"), tmp_path=tmp_path)
    assert "verified on the data: True" in out
    # The default recording (400 episodes of the near-lossless net) is a tree of itself: 80001 raw
    # states for 80000 steps (measured); the example says so, with what it means and what to do.
    assert "warning: Not a finite-state explanation: the machine has 80001 raw states for 80000 recorded" in out
    assert "coarser codes" in out
    states = re.search(r"states (\d+) -> (\d+) \(lower bound (\d+)", out)
    raw, reduced, lower = map(int, states.groups())
    assert lower <= reduced <= raw
    with warnings.catch_warnings():  # pyparsing's own deprecation notices while pydot parses
        warnings.simplefilter("ignore")
        graph = pydot.graph_from_dot_file(str(tmp_path / "x" / "kmmn.dot"))[0]
    nodes = [n for n in graph.get_nodes() if n.get_name() not in ("node", "edge", "graph", '"\\n"')]
    assert 1 <= len(nodes) <= reduced + 1


@pytest.mark.slow
def test_hybrid_controller_example(tmp_path):
    out = run("hybrid_controller.py", "--out", str(tmp_path / "h"), tmp_path=tmp_path)
    # Read off the net, it regulates better than DOB+PD, worse than the net (1000 fixed-seed episodes).
    assert _mean_r(out, "DOB-net") < _mean_r(out, "hybrid controller") < _mean_r(out, "DOB + PD")
    from torchrl_a2.explain.fitted_hybrid import load_hybrid
    ctrl = load_hybrid(tmp_path / "h" / "controller.pt")
    assert evaluate(ctrl, episodes=200, seed=0).summary()["regulation_error"]["mean"] < _mean_r(out, "DOB + PD")
