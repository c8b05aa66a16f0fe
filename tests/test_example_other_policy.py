"""examples/analyze_other_policy.py runs end to end (tiny flags) and its extracted machine verifies."""
import os
import re
import subprocess
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "analyze_other_policy.py"
TINY = ["--frames", "1024", "--num-envs", "4", "--rollout-len", "32", "--epochs", "1", "--max-steps", "60",
        "--eval-episodes", "4", "--qbn-episodes", "4", "--qbn-steps", "50", "--episodes", "8", "--time-limit", "5"]


def test_example_other_policy_runs_and_verifies(tmp_path):
    env = {**os.environ, "RL_WARNINGS": "False", "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, str(EXAMPLE), *TINY, "--out", str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    out = result.stdout
    for label in ("random actions", "GRU policy, trained", "GRU policy + OQ + HQ (quantized)"):
        assert re.search(re.escape(label) + r".*mean return\s+[\d.]+", out), out
    assert re.search(r"raw machine:\s+\d+ states", out), out
    assert re.search(r"reduced machine: \d+ states", out), out
    assert "verification: verified: all" in out, out
