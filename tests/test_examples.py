"""The examples run as a user would run them (tiny flags, so they cannot rot)."""
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pydot
import pytest

from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import BalancedTernaryQuantizer, load_dobnet
from torchrl_a2.quantized import load_quantized

ROOT = Path(__file__).resolve().parents[1]


def run(script: str, *args: str, cwd: Path) -> str:
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / script), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def _mean_r(out: str, name: str) -> float:
    match = re.search(re.escape(name) + r"\s*:?\s*(?:mean R\s*)?([\d.]+)", out)
    assert match, f"no R for {name!r} in:\n{out}"
    return float(match.group(1))


def test_train_dobnet_example(tmp_path):
    out = run("train_dobnet.py", "--out", str(tmp_path / "t"), "--rounds", "1", "--iterations", "2",
              "--episodes", "8", cwd=tmp_path)
    # The references on these 8 episodes (DOB + PD well ahead of saturated PD, as on 1000), and the
    # saved net reproduces the R the example printed (one round of training: no controller yet).
    assert 0.2 < _mean_r(out, "DOB + PD") < 0.8 * _mean_r(out, "saturated PD")
    net, _ = load_dobnet(tmp_path / "t" / "dobnet.pt")
    r = evaluate(net.policy, episodes=8, seed=0).summary()["regulation_error"]["mean"]
    assert r == pytest.approx(_mean_r(out, "DOB-net"), abs=1e-3) and 0 < r < 1e4


def test_evaluate_references_example(tmp_path):
    out = run("evaluate_references.py", cwd=tmp_path)
    assert "DOB + PD: mean R 1.409" in out  # the reference number on seed 0, 1000 episodes


def _check_quantized(path, trained: bool, out: str):
    qnet, _ = load_quantized(path)
    assert qnet.oq is not None and qnet.aq is not None and qnet.hq is not None
    assert isinstance(qnet.oq, BalancedTernaryQuantizer) != trained and qnet.aq.code_width == 4
    r = _mean_r(out, "fully quantized      R")
    continuous = _mean_r(out, "continuous DOB-net   R")
    assert 0.5 * continuous < r < 1e4  # a tiny recipe: the loop runs, R is at least the continuous net's order


def test_quantize_example(tmp_path):
    out = run("quantize_dobnet.py", "--out", str(tmp_path / "q"), "--episodes", "4", "--steps", "5",
              "--rounds", "1", "--eval-episodes", "8", "--imitation-episodes", "8", "--updates", "2", cwd=tmp_path)
    _check_quantized(tmp_path / "q" / "quantized_dobnet.pt", False, out)
    out = run("quantize_dobnet.py", "--out", str(tmp_path / "p"), "--episodes", "4", "--steps", "5",
              "--rounds", "1", "--eval-episodes", "8", "--imitation-episodes", "8", "--updates", "2", "--trained-oq-hq",
              cwd=tmp_path)
    _check_quantized(tmp_path / "p" / "quantized_dobnet.pt", True, out)


def test_extract_example(tmp_path):
    out = run("extract_machine.py", "--episodes", "12", "--key-episodes", "6", "--out", str(tmp_path / "x"),
              cwd=tmp_path)
    assert "verified on the data: True" in out
    states = re.search(r"states (\d+) -> (\d+) \(lower bound (\d+)", out)
    raw, reduced, lower = map(int, states.groups())
    assert lower <= reduced <= raw
    with warnings.catch_warnings():  # pyparsing's own deprecation notices while pydot parses
        warnings.simplefilter("ignore")
        graph = pydot.graph_from_dot_file(str(tmp_path / "x" / "kmmn.dot"))[0]
    nodes = [n for n in graph.get_nodes() if n.get_name() not in ("node", "edge", "graph", '"\\n"')]
    assert 1 <= len(nodes) <= reduced + 1


def test_hybrid_controller_example(tmp_path):
    out = run("hybrid_controller.py", "--episodes", "32", "--rounds", "1", "--eval-episodes", "32",
              "--out", str(tmp_path / "h.pt"), cwd=tmp_path)
    # Read off the net and fitted on 32 episodes, it still regulates better than DOB+PD, worse than the net.
    assert _mean_r(out, "DOB-net") < _mean_r(out, "hybrid controller") < _mean_r(out, "DOB + PD")
    from torchrl_a2.hybrid import load_hybrid
    ctrl = load_hybrid(tmp_path / "h.pt")
    assert evaluate(ctrl, episodes=32, seed=0).summary()["regulation_error"]["mean"] == pytest.approx(
        _mean_r(out, "hybrid controller"), abs=1e-3)
