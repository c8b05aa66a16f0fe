"""The examples run as a user would run them (tiny flags, so they cannot rot)."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(script: str, *args: str, cwd: Path) -> str:
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / script), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_train_dobnet_example(tmp_path):
    out = run("train_dobnet.py", "--out", str(tmp_path / "t"), "--rounds", "1", "--iterations", "2",
              "--episodes", "8", cwd=tmp_path)
    assert "DOB-net: mean R" in out and (tmp_path / "t" / "dobnet.pt").exists()


def test_evaluate_references_example(tmp_path):
    out = run("evaluate_references.py", cwd=tmp_path)
    assert "DOB + PD: mean R 1.409" in out  # the reference number on seed 0, 1000 episodes


def test_quantize_example(tmp_path):
    out = run("quantize_dobnet.py", "--out", str(tmp_path / "q"), "--episodes", "4", "--steps", "5",
              "--rounds", "1", cwd=tmp_path)
    assert "fully quantized      R" in out and (tmp_path / "q" / "quantized_dobnet.pt").exists()
    out = run("quantize_dobnet.py", "--out", str(tmp_path / "p"), "--episodes", "4", "--steps", "5",
              "--rounds", "1", "--trained-oq-hq", cwd=tmp_path)
    assert "fully quantized      R" in out and (tmp_path / "p" / "quantized_dobnet.pt").exists()


def test_extract_example(tmp_path):
    out = run("extract_machine.py", "--episodes", "12", "--key-episodes", "6", "--out", str(tmp_path / "x"),
              cwd=tmp_path)
    assert "verified on the data: True" in out and (tmp_path / "x" / "kmmn.dot").exists()
