"""``--set PATH=VALUE`` and ``--print-config`` on every command that takes a preset or config."""
import json

import pytest

from torchrl_a2.pipeline.cli import main
from torchrl_a2.presets import load_preset
from torchrl_a2.presets.overrides import apply_overrides

COMMANDS = ["train", "quantize", "extract", "hybrid", "pipeline"]


def _printed(capsys, argv) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("command", COMMANDS)
def test_print_config_shows_the_overridden_config_and_runs_nothing(command, capsys, tmp_path):
    out = tmp_path / "run"
    config = _printed(capsys, [command, "--preset", "quick", "--out", str(out), "--print-config",
                               "--set", "train.backprop.lr=3e-4", "--set", "extract.episodes=50",
                               "--set", "hybrid.enabled=false", "--seed", "3"])
    assert config["train"]["backprop"]["lr"] == 3e-4 and config["extract"]["episodes"] == 50
    assert config["hybrid"] == {"enabled": False} and config["seed"] == 3
    assert not out.exists()  # nothing ran, nothing was written


def test_print_config_needs_no_out_and_shows_the_pipeline_default(capsys):
    config = _printed(capsys, ["pipeline", "--print-config", "--set", "evaluate.episodes=20"])
    assert config["source"] == "shipped" and config["evaluate"]["episodes"] == 20
    assert _printed(capsys, ["train", "--print-config"]) == load_preset("quick")


def test_out_still_required_to_run():
    with pytest.raises(SystemExit) as err:
        main(["extract"])
    assert err.value.code == 2


@pytest.mark.parametrize("override, message", [
    ("train.lr=3e-4", r"unknown field 'lr' in train; known: \['a2c', 'backprop'"),
    ("extract.episodes=abc", r"extract.episodes expects int, got str 'abc'"),
    ("extract.threshold=[1]", r"extract.threshold expects float, got list \[1\]"),
    ("hybrid.enabled=1", r"hybrid.enabled expects bool, got int 1"),
    ("nosuch=1", r"unknown field 'nosuch' in the config"),
    ("quantize.finetune.rounds=2.5", r"quantize.finetune.rounds expects int, got float 2.5"),
    ("extract.episodes.x=1", r"extract.episodes is a int, not a section|unknown field"),
    ("episodes", r"--set takes PATH=VALUE"),
    ("hybrid.level=2.0", r"hybrid.level must be in \(0, 1\)"),  # the right type, a bad value: the config's check
])
def test_wrong_override_exits_2_naming_the_field(override, message, capsys):
    assert main(["extract", "--print-config", "--set", override]) == 2
    import re
    err = capsys.readouterr().err
    assert re.search(message, err), err


def test_overrides_reach_options_the_preset_leaves_out_and_last_wins():
    config = apply_overrides(load_preset("quick"), ["train.backprop.grad_clip=1.0", "extract.episodes=5",
                                                    "extract.episodes=7", "platform.dt=0.1", "explain=quantized",
                                                    "platform.disturbance.amplitude=[1.0, 2]"])
    assert config["train"]["backprop"]["grad_clip"] == 1.0 and config["extract"]["episodes"] == 7
    assert config["platform"] == {"dt": 0.1, "disturbance": {"amplitude": [1.0, 2]}}
    assert config["explain"] == "quantized"
    assert load_preset("quick")["extract"]["episodes"] == 100  # the preset itself is untouched
