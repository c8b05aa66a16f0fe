"""Clean installs, safe loading, seeds without side effects, early refusal and faults survived."""
import ast
import errno
import importlib
import json
import os
import pkgutil
import re
import signal
import subprocess
import sys
import textwrap
import time
import tomllib
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import torchrl_a2
from torchrl_a2.core.artifacts import ArtifactError, atomic_write_json, atomic_write_text, load_torch, save_torch
from torchrl_a2.core.checkpoint import CheckpointError, save_checkpoint
from torchrl_a2.envs import DisturbedPlatformEnv
from torchrl_a2.modules import DOBNet, DOBNetConfig, QBN, action_quantizer, hidden_quantizer, save_dobnet
from torchrl_a2.modules.quantization import BalancedTernaryQuantizer
from torchrl_a2.modules.quantized import QuantizedDOBNet, load_quantized, save_quantized

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = Path(torchrl_a2.__file__).parent
# Import names of the distributions pyproject declares (where they differ from the distribution name).
IMPORT_NAMES = {"python-sat": "pysat", "torch": "torch"}


# --- every import declared ---------------------------------------------------------------------
def test_every_module_of_the_package_imports():
    names = [m.name for m in pkgutil.walk_packages([str(PACKAGE)], prefix="torchrl_a2.")]
    assert len(names) > 30
    for name in names:
        importlib.import_module(name)


def _declared_imports() -> set[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = list(project["dependencies"]) + [d for ds in project["optional-dependencies"].values() for d in ds]
    names = {re.split(r"[<>=!\[ ;]", d, maxsplit=1)[0].strip().lower() for d in deps}
    return {IMPORT_NAMES.get(n, n.replace("-", "_")) for n in names}


def test_every_third_party_import_is_declared_in_pyproject():
    declared = _declared_imports()
    found = {}
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods = [node.module]
            else:
                continue
            for mod in mods:
                top = mod.split(".")[0]
                if top not in sys.stdlib_module_names and top != "torchrl_a2":
                    found.setdefault(top, str(path.relative_to(ROOT)))
    undeclared = {m: where for m, where in found.items() if m not in declared}
    assert not undeclared, f"imported but not declared in pyproject.toml: {undeclared}"
    assert {"scipy", "pysat", "torchrl", "tensordict"} <= set(found)


def test_missing_logger_extra_is_named(monkeypatch):
    from torchrl_a2.training import common
    monkeypatch.setattr(common.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ModuleNotFoundError, match=r"torchrl-a2\[tensorboard\]"):
        common.check_logger("tensorboard")
    with pytest.raises(ModuleNotFoundError, match=r"wandb logger needs the 'wandb' package: pip install wandb"):
        common.make_logger("wandb", ".", "demo")
    with pytest.raises(ValueError, match="unknown logger 'wandbb'"):
        common.check_logger("wandbb")


def test_a_users_logger_instance_receives_the_records(tmp_path):
    from torchrl.record.loggers import CSVLogger

    from torchrl_a2.modules import DOBNet, DOBNetConfig
    from torchrl_a2.training import BackpropConfig, backprop_finetune

    logger = CSVLogger(exp_name="mine", log_dir=str(tmp_path / "my_logs"))
    net = DOBNet(DOBNetConfig(hidden_size=4, head_cells=(4,)))
    backprop_finetune(net, tmp_path / "run", BackpropConfig(iterations=1, episodes=2, eval_episodes=2), logger=logger,
                      progress=False)
    logged = {p.name for p in (tmp_path / "my_logs").rglob("*.csv")}
    assert "backprop_loss.csv" in logged or any("loss" in n for n in logged)
    assert not (tmp_path / "run" / "logs").exists()  # nothing logged elsewhere


# --- checkpoints that cannot run code -----------------------------------------------------------
class _Payload:
    """Unpickling this object would create ``marker`` (what a crafted checkpoint would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def _crafted(path: Path, marker: Path) -> Path:
    torch.save({"format": "torchrl_a2", "kind": "quantized_dobnet", "config": _Payload(marker)}, path)
    return path


def test_crafted_checkpoint_is_refused_and_runs_nothing(tmp_path, capsys):
    marker = tmp_path / "marker"
    path = _crafted(tmp_path / "evil.pt", marker)
    with pytest.raises(CheckpointError, match="evil.pt.*other than tensors"):
        load_quantized(path)
    with pytest.raises(ArtifactError, match="evil.pt"):
        load_torch(path)
    assert not marker.exists()
    # The CLI's door: `torchrl-a2 evaluate --policy some.pt`.
    from torchrl_a2.pipeline.cli import main
    assert main(["evaluate", "--policy", str(path), "--episodes", "2"]) == 1  # the file cannot be used
    assert "evil.pt" in capsys.readouterr().err
    assert not marker.exists()
    # Unpickled without the guard, the same file does create the marker: the test can fail.
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_shipped_checkpoints_and_payloads_round_trip_safely(tmp_path):
    from tensordict import TensorDict
    from torchrl_a2.core.pretrained import load_pretrained
    assert type(load_pretrained("dobnet")).__name__ == "DOBNet"
    assert type(load_pretrained("quantized")).__name__ == "QuantizedDOBNet"
    td = TensorDict(a=torch.arange(6.).view(2, 3), nested=TensorDict(b=torch.ones(2, 1), batch_size=[2]), batch_size=[2])
    save_torch(tmp_path / "x.pt", {"td": td, "array": np.arange(3), "items": [1, (2.5, "s")]})
    back = load_torch(tmp_path / "x.pt")
    assert (back["td"] == td).all() and back["td"].batch_size == td.batch_size
    assert isinstance(back["array"], np.ndarray) and back["array"].tolist() == [0, 1, 2]
    assert back["items"] == [1, (2.5, "s")]


# --- seeds without side effects -------------------------------------------------------------------
def test_unseeded_env_leaves_the_global_generator_and_draws_its_own_seed():
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    a, b = DisturbedPlatformEnv(2), DisturbedPlatformEnv(2)
    assert torch.equal(torch.rand(3), expected)
    assert not torch.equal(a.reset()["observation"], b.reset()["observation"])


def test_training_recipes_leave_the_global_generator(tmp_path):
    from torchrl_a2.training.backprop import BackpropConfig, backprop_finetune
    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=(0,)))
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    backprop_finetune(net, tmp_path, BackpropConfig(iterations=1, episodes=2, eval_every=1, eval_episodes=2),
                      logger=None, progress=False)
    assert torch.equal(torch.rand(3), expected)


def test_gymnasium_twin_follows_np_random_seeding():
    env = gym.make("torchrl_a2/DisturbedPlatform-v0")
    first = env.reset(seed=7)[0]["observation"]
    assert np.array_equal(env.reset(seed=7)[0]["observation"], first)
    # Same episode as the TorchRL env with that seed.
    assert np.allclose(DisturbedPlatformEnv(1, seed=7).reset()["observation"][0].numpy(), first)
    fresh = [gym.make("torchrl_a2/DisturbedPlatform-v0").reset()[0]["observation"] for _ in range(2)]
    assert not np.array_equal(fresh[0], fresh[1])
    vec = gym.make_vec("torchrl_a2/DisturbedPlatform-v0", num_envs=3)
    obs = vec.reset()[0]["observation"]
    assert len({tuple(row) for row in obs.round(6).tolist()}) == 3
    seeded = vec.reset(seed=1)[0]["observation"]
    assert np.array_equal(vec.reset(seed=1)[0]["observation"], seeded)


# --- written files follow the umask -------------------------------------------------------------
@pytest.mark.parametrize("mask", [0o022, 0o077])
def test_written_files_follow_the_umask(tmp_path, mask):
    from torchrl_a2.analysis.diagrams import write_dot
    import pydot
    old = os.umask(mask)
    try:
        atomic_write_json(tmp_path / "a.json", {"x": 1})
        atomic_write_text(tmp_path / "r.md", "# report\n")
        save_checkpoint(tmp_path / "c.pt", "demo", {}, {"state_dict": {}})
        write_dot(pydot.Dot(), tmp_path / "g.dot")
        open(tmp_path / "plain", "w").close()
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert set(modes.values()) == {0o666 & ~mask}, modes


# --- refuse early, write nothing ------------------------------------------------------------------
def test_quantizer_widths_are_checked_at_insertion():
    from torchrl_a2.modules.graph import insert_quantizers
    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,)))
    with pytest.raises(ValueError, match="in_features=5.*'observation' with width 6"):
        insert_quantizers(net.policy, observation=QBN(5, 8, role="observation"))
    with pytest.raises(ValueError, match="in_features=4.*'action_mean' with width 3"):
        insert_quantizers(net.actor, action=QBN(4, 2, role="action"))
    with pytest.raises(ValueError, match="in_features=7"):
        insert_quantizers(net.policy, hidden=QBN(7, 4, role="hidden"))


TINY_IMITATION = {"method": "imitate", "rounds": 1, "episodes_per_round": 4, "updates_per_round": 2, "batch_size": 2,
                  "eval_episodes": 2, "train_quantizers": True}
TINY_QUANTIZE = {"collect_episodes": 4, "observation_code": 8, "hidden_code": 6, "qbn_steps": 20, "action_cells": [8],
                 "action_refine_rounds": 1, "action_refine_steps": 5, "hidden_steps": 20, "qbn_batch_size": 32,
                 "hidden_episodes": 4, "hidden_rounds": 1, "finetune": TINY_IMITATION, "finetune_full": None,
                 "validation_episodes": 4, "hidden_quantizers": ["balanced_ternary"],
                 "hidden_quantizer": "balanced_ternary"}
CONFIG = {"platform": {"max_steps": 20}, "quantize": TINY_QUANTIZE}


def test_resumed_quantize_refuses_a_quantizer_of_another_kind_or_width(tmp_path):
    from torchrl_a2.training.quantize import quantize_dobnet
    checkpoint = tmp_path / "dobnet.pt"
    save_dobnet(checkpoint, DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,)), max_steps=20))
    out = tmp_path / "q"
    out.mkdir()
    # An oq.pt left by a run with a 5-digit fitted OQ; this config asks for 8 digits.
    fitted = BalancedTernaryQuantizer.fit(torch.randn(64, 6), 5, "observation")
    save_checkpoint(out / "oq.pt", "qbn", fitted.to_config(), {"state_dict": fitted.state_dict()}, train_mse=0.0)
    with pytest.raises(ValueError, match="oq.pt.*balanced_ternary observation quantizer of code width 5.*code width 8"):
        quantize_dobnet(checkpoint, out, CONFIG, logger=None, progress=False)
    trained = QBN(6, 8, role="observation")
    save_checkpoint(out / "oq.pt", "qbn", trained.to_config(), {"state_dict": trained.state_dict()}, train_mse=0.0)
    with pytest.raises(ValueError, match="holds a qbn observation quantizer.*asks for a balanced_ternary"):
        quantize_dobnet(checkpoint, out, CONFIG, logger=None, progress=False)


def test_refused_stage_leaves_the_run_directory_untouched(tmp_path, capsys):
    from torchrl_a2.pipeline.cli import main
    out = tmp_path / "run"
    dobnet = tmp_path / "dobnet.pt"
    save_dobnet(dobnet, DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,))))
    assert main(["extract", "--out", str(out), "--checkpoint", str(dobnet), "--no-progress"]) == 1
    assert "'dobnet' checkpoint, expected 'quantized_dobnet'" in capsys.readouterr().err
    assert not out.exists()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"extract": {"episodes": 0}}))
    assert main(["extract", "--out", str(out), "--config", str(bad), "--no-progress"]) == 2
    assert "extract.episodes must be a positive int" in capsys.readouterr().err
    assert not out.exists()
    from torchrl_a2.pipeline import run_pipeline
    with pytest.raises(ValueError, match="train.distill: .*rounds"):
        run_pipeline(out, {"source": "cli", "train": {"stages": ["distill"], "distill": {"rounds": 0}}}, progress=False)
    assert not out.exists()


# --- the same seed gives the same numbers ------------------------------------------------------
TINY_TRAIN = {"stages": ["distill"], "distill": {"rounds": 1, "episodes_per_round": 4, "updates_per_round": 2,
                                                 "batch_size": 2, "eval_every": 1, "eval_episodes": 2,
                                                 "teacher_horizon": 10, "checkpoint_every": 1}}
TINY_EXTRACT = {"episodes": 6, "key_episodes": 4, "diagram_episodes": 2, "policy_episodes": 4,
                "minimize_time_limit": 5.0}


def _tiny_run_config():
    quantize = TINY_QUANTIZE
    return {"name": "tiny", "source": "cli", "platform": {"max_steps": 20},
            "net": {"hidden_size": 8, "head_cells": [8], "critic_cells": [8], "aux_horizons": [0]},
            "train": TINY_TRAIN, "quantize": quantize, "evaluate": {"episodes": 4, "seed": 0}, "extract": TINY_EXTRACT,
            "hybrid": {"enabled": False}}  # a net this small never saturates: no modes to fit


def _artifact_digests(root: Path) -> dict:
    """Digests of a run's artifacts, leaving out what holds wall times (logs, records, timing fields)."""
    from torchrl_a2.core.artifacts import file_digest
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if not path.is_file() or "logs" in path.parts or rel.startswith("stages/") or path.suffix == ".png":
            continue
        if path.suffix == ".pt" and path.name.endswith("_state.pt"):
            continue  # resumable training state: holds the elapsed wall time
        if path.suffix == ".pt":
            payload = load_torch(path)
            if isinstance(payload, dict) and "config" in payload:
                out[rel] = {k: v for k, v in payload.get("state_dict", {}).items()}
                continue
            out[rel] = file_digest(path)
        elif path.suffix == ".json":
            out[rel] = _without_times(json.loads(path.read_text()))
        elif path.name == "report.md":
            text = path.read_text().replace(str(root), "<run>")
            out[rel] = [ln for ln in text.splitlines() if "took" not in ln]
        else:
            out[rel] = file_digest(path)
    return out


def _without_times(obj):
    """A JSON value without the wall times it records (``timing``, ``*seconds*``, ``wall_s``)."""
    if isinstance(obj, dict):
        return {k: _without_times(v) for k, v in obj.items()
                if k != "timing" and "seconds" not in k and k not in ("wall_s", "elapsed")}
    if isinstance(obj, list):
        return [_without_times(v) for v in obj]
    return obj


def _same(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, dict) and x and all(isinstance(v, torch.Tensor) for v in x.values()):
            if x.keys() != y.keys() or not all(torch.equal(x[n], y[n]) for n in x):
                return False
        elif x != y:
            return False
    return True


@pytest.mark.slow
def test_same_seed_same_artifacts_and_another_seed_differs(tmp_path):
    from torchrl_a2.pipeline import run_pipeline
    config = {**_tiny_run_config(), "seed": 3}
    torch.manual_seed(1)
    run_pipeline(tmp_path / "a", config, logger=None, progress=False)
    torch.manual_seed(2)  # the user's global seed plays no part
    run_pipeline(tmp_path / "b", config, logger=None, progress=False)
    a, b = _artifact_digests(tmp_path / "a"), _artifact_digests(tmp_path / "b")
    assert {"train/dobnet.pt", "quantize/quantized_dobnet.pt", "machine/records/hidden_code.memmap", "report.md"} <= set(a)
    assert _same(a, b)
    run_pipeline(tmp_path / "c", {**config, "seed": 4}, logger=None, progress=False)
    c = _artifact_digests(tmp_path / "c")
    assert not torch.equal(a["train/dobnet.pt"]["observer.gru.weight_ih_l0"], c["train/dobnet.pt"]["observer.gru.weight_ih_l0"])
    assert a["machine/records/hidden_code.memmap"] != c["machine/records/hidden_code.memmap"]


# --- faults survived -------------------------------------------------------------------------------
def _tiny_checkpoints(tmp_path):
    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=(0,)))
    save_dobnet(tmp_path / "dobnet.pt", net)
    q = QuantizedDOBNet(net, BalancedTernaryQuantizer.fit(torch.randn(256, 6), 8, "observation"),
                        action_quantizer(3, 2, seed=0), hidden_quantizer(8, 6, (16,), (16,), seed=0))
    save_quantized(tmp_path / "quantized.pt", q)
    return tmp_path / "dobnet.pt", tmp_path / "quantized.pt"


_PIPELINE_SCRIPT = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    import torchrl_a2.pipeline.stages as pipeline
    dobnet, quantized, out, config = sys.argv[1:5]
    pipeline._shipped = lambda name: Path(dobnet if name == "dobnet" else quantized)
    pipeline.run_pipeline(out, json.loads(config), progress=False)
""")


def _shipped_config(extract):
    from torchrl_a2.pipeline import default_config
    config = default_config("quantized")
    config["platform"] = {"max_steps": 40}
    config["evaluate"] = {"episodes": 4, "seed": 0}
    config["extract"] = extract
    config["hybrid"] = {"enabled": False}  # the tiny random net never saturates: no modes to fit
    return config


@pytest.mark.slow
def test_pipeline_killed_during_extraction_resumes_to_the_same_report(tmp_path, monkeypatch):
    dpath, qpath = _tiny_checkpoints(tmp_path)
    config = _shipped_config({**TINY_EXTRACT, "episodes": 100, "policy_episodes": 50})
    script = tmp_path / "run.py"
    script.write_text(_PIPELINE_SCRIPT)
    args = [sys.executable, str(script), str(dpath), str(qpath)]
    import torchrl_a2.pipeline.stages as pipeline
    monkeypatch.setattr(pipeline, "_shipped", lambda name: dpath if name == "dobnet" else qpath)
    pipeline.run_pipeline(tmp_path / "whole", config, progress=False)
    killed = tmp_path / "killed"
    proc = subprocess.Popen([*args, str(killed), json.dumps(config)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not (killed / "machine" / "records" / "meta.json").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (killed / "stages" / "extract.json").exists()  # evaluate, run beside it, may have ended
    assert not (killed / "report.md").exists()
    pipeline.run_pipeline(killed, config, progress=False)  # resumed here: the killed run was a process of its own
    whole, resumed = _artifact_digests(tmp_path / "whole"), _artifact_digests(killed)
    assert _same(whole, resumed) and whole["report.md"]


@pytest.mark.slow
def test_corrupted_artifact_is_detected_and_the_stage_redone_or_refused(tmp_path, monkeypatch, capsys):
    import torchrl_a2.pipeline.stages as pipeline
    dpath, qpath = _tiny_checkpoints(tmp_path)
    monkeypatch.setattr(pipeline, "_shipped", lambda name: dpath if name == "dobnet" else qpath)
    config = _shipped_config(TINY_EXTRACT)
    out = tmp_path / "run"
    pipeline.run_pipeline(out, config, progress=False)
    before = _artifact_digests(out)
    records = out / "machine" / "records" / "hidden_code.memmap"
    records.write_bytes(records.read_bytes()[: records.stat().st_size // 2])  # cut in half
    from torchrl_a2.analysis import load_records
    with pytest.raises(ArtifactError, match="hidden_code.memmap is truncated"):
        load_records(records.parent)
    capsys.readouterr()
    pipeline.run_pipeline(out, config, progress=False)
    assert "machine/records/hidden_code.memmap no longer match" in capsys.readouterr().out
    assert _same(_artifact_digests(out), before)
    # The report stage alone refuses a damaged input by name instead of drawing from it.
    episodes = out / "evaluation" / "episodes.pt"
    episodes.write_bytes(episodes.read_bytes()[:100])
    with pytest.raises(ValueError, match="episodes.pt does not match the checksum"):
        pipeline.stage_report(pipeline.Run(out, json.loads((out / "config.json").read_text())))
    from torchrl_a2.pipeline.cli import main
    assert main(["report", str(out)]) == 1
    assert "episodes.pt does not match" in capsys.readouterr().err


def test_a_write_that_fails_midway_leaves_the_previous_file(tmp_path, monkeypatch):
    from torchrl_a2.core import artifacts
    path = tmp_path / "metrics.json"
    atomic_write_json(path, {"old": True})
    save_checkpoint(tmp_path / "net.pt", "demo", {"v": 1}, {"state_dict": {"w": torch.ones(3)}})
    old_bytes = (tmp_path / "net.pt").read_bytes()

    def disk_full(f, *args, **kwargs):
        f.write(b"half a file")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        artifacts.atomic_write(path, disk_full)
    monkeypatch.setattr(torch, "save", lambda obj, f: disk_full(f))
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(tmp_path / "net.pt", "demo", {"v": 2}, {"state_dict": {"w": torch.zeros(3)}})
    assert json.loads(path.read_text()) == {"old": True}
    assert (tmp_path / "net.pt").read_bytes() == old_bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json", "net.pt"]  # no temporary file left


@pytest.mark.slow
def test_figures_choose_no_backend_and_draw_into_given_axes(tmp_path):
    import subprocess
    import sys

    code = ("import matplotlib, torchrl_a2.report.figures, torchrl_a2.report; "
            "import sys; print('pyplot' in sys.modules)")
    env = {**__import__("os").environ, "MPLBACKEND": ""}
    env.pop("MPLBACKEND")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "False"  # importing the report selects no backend and loads no pyplot
    from matplotlib.figure import Figure

    from torchrl_a2.report.figures import comparison_figure, synchronisation_figure

    fig = Figure()
    ax = fig.add_subplot(2, 1, 2)
    per_episode = {"dobnet": {"reward": torch.tensor([-200.0, -190.0])}, "pd": {"reward": torch.tensor([-500.0, -520.0])}}
    assert comparison_figure(per_episode, "reward", ax=ax) is fig and len(ax.lines) == 2
    ep = {"disturbance": torch.zeros(10, 3), "action": torch.ones(10, 3), "key_steps": [2, 5]}
    saved = synchronisation_figure([ep], tmp_path / "sync.png")
    assert isinstance(saved, Figure) and (tmp_path / "sync.png").stat().st_size > 0


def test_exit_codes_are_the_same_for_the_same_kind_of_error_in_every_command(tmp_path, capsys):
    from torchrl_a2.pipeline.cli import main

    missing = str(tmp_path / "missing.pt")
    out = str(tmp_path / "run")
    # a path that does not exist: the command line is wrong (2), whichever command reads it
    assert main(["evaluate", "--policy", missing, "--episodes", "2"]) == 2
    assert main(["extract", "--out", out, "--checkpoint", missing, "--no-progress"]) == 2
    assert main(["quantize", "--out", out, "--checkpoint", missing, "--no-progress"]) == 2
    assert main(["pipeline", "--out", out, "--config", str(tmp_path / "missing.json"), "--no-progress"]) == 2
    # a file that exists but cannot be used (1)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert main(["evaluate", "--policy", str(junk), "--episodes", "2"]) == 1
    assert main(["extract", "--out", out, "--checkpoint", str(junk), "--no-progress"]) == 1
    # not a run directory: the command line is wrong (2); a run whose earlier stage has not run (1)
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    (tmp_path / "empty" / "config.json").write_text(json.dumps({"name": "empty"}))
    assert main(["report", str(tmp_path / "empty")]) == 1
    # argparse's usage errors (2)
    with pytest.raises(SystemExit) as exc:
        main(["train", "--out", out, "--preset", "nope"])
    assert exc.value.code == 2
    capsys.readouterr()
