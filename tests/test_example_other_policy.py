"""examples/analyze_other_policy.py runs end to end at its true defaults (about a minute) and its extracted
machine verifies (a run on tiny flags as well bought nothing this one does not check)."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "analyze_other_policy.py"


def _run(tmp_path, *flags) -> str:
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    env = {"RL_WARNINGS": "False", "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    result = subprocess.run([sys.executable, str(EXAMPLE), *flags, "--out", str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=600, cwd=cwd, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert not list(cwd.iterdir()), "the example wrote outside --out"
    assert (tmp_path / "out" / "kmmn.dot").is_file()
    out = result.stdout
    for label in ("random actions", "GRU policy, trained", "GRU policy + OQ + HQ (quantized)"):
        assert re.search(re.escape(label) + r".*mean return\s+[\d.]+", out), out
    assert re.search(r"raw machine:\s+\d+ states", out), out
    assert re.search(r"reduced machine: \d+ states", out), out
    assert "verification: verified: all" in out, out
    return out


@pytest.mark.slow
def test_example_other_policy_at_its_defaults(tmp_path):
    out = _run(tmp_path)
    trained = float(re.search(r"GRU policy, trained.*mean return\s+([\d.]+)", out).group(1))
    assert trained > 100  # 20k PPO frames: well above random actions (about 20)
