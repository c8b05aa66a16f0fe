"""``quantize_dobnet`` end to end on a tiny config: artifacts, metrics, resumption, bad options."""
import json

import pytest
import torch

from torchrl_a2.core.checkpoint import load_checkpoint
from torchrl_a2.modules import BalancedTernaryQuantizer, DOBNet, DOBNetConfig, save_dobnet
from torchrl_a2.modules.quantized import load_quantized
from torchrl_a2.training.quantize import quantize_dobnet

TINY_IMITATION = {"method": "imitate", "rounds": 1, "episodes_per_round": 4, "updates_per_round": 2, "batch_size": 2,
                  "eval_episodes": 2, "train_quantizers": True}
CONFIG = {"platform": {"max_steps": 20},
          "quantize": {"collect_episodes": 4, "observation_code": 8, "hidden_code": 6, "qbn_steps": 20,
                       "action_cells": [8], "action_refine_rounds": 1, "action_refine_steps": 5,
                       "hidden_steps": 20, "qbn_batch_size": 32, "hidden_episodes": 4, "hidden_rounds": 2,
                       "finetune": TINY_IMITATION, "finetune_full": TINY_IMITATION, "validation_episodes": 4}}


@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "dobnet.pt"
    save_dobnet(path, DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,)), max_steps=20))
    return path


@pytest.mark.slow  # 3-5 s: the quick subset stays near 90 s
def test_quantize_writes_every_artifact_and_resumes(tmp_path, checkpoint):
    out = tmp_path / "q"
    metrics = quantize_dobnet(checkpoint, out, CONFIG, logger=None, progress=False)
    for name in ("oq.pt", "aq.pt", "finetuned_oq_aq.pt", "hq_recursive.pt", "hq_mse.pt", "hq_balanced_ternary.pt",
                 "finetuned_full.pt", "quantized_dobnet.pt"):
        assert (out / name).is_file(), name
    assert {"continuous", "inserted_oq_aq", "finetuned_oq_aq", "full_recursive", "full_mse", "full_balanced_ternary",
            "full_finetuned"} <= set(metrics)
    assert metrics["hidden_quantizer_used"] == "balanced_ternary"
    qnet, payload = load_quantized(out / "quantized_dobnet.pt")
    assert isinstance(qnet.oq, BalancedTernaryQuantizer) and isinstance(qnet.hq, BalancedTernaryQuantizer)
    assert qnet.oq.code_width == 8 and qnet.hq.code_width == 6 and payload["recipe"]["finetune"] == TINY_IMITATION
    assert qnet.aq.encoder_cells == (8,) and qnet.aq.decoder_cells == (8,)
    assert json.loads((out / "quantize_metrics.json").read_text()) == metrics
    # A second call finds every artifact and trains nothing again.
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.pt") if p.name != "quantized_dobnet.pt"}
    assert quantize_dobnet(checkpoint, out, CONFIG, logger=None, progress=False) == metrics
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.pt") if p.name in stamps} == stamps


def test_quantize_refuses_unknown_options(tmp_path, checkpoint):
    with pytest.raises(ValueError, match="standardize.*'velocity'"):
        quantize_dobnet(checkpoint, tmp_path, {"quantize": {"standardize": ["velocity"]}}, logger=None, progress=False)
    with pytest.raises(ValueError, match="unknown quantize option.*'qbn_stepz'"):
        quantize_dobnet(checkpoint, tmp_path, {"quantize": {"qbn_stepz": 1}}, logger=None, progress=False)
    bad = {**CONFIG, "quantize": {**CONFIG["quantize"], "finetune": {"method": "sgd"}}}
    with pytest.raises(ValueError, match="imitate, backprop, a2c or ppo"):
        quantize_dobnet(checkpoint, tmp_path / "b", bad, logger=None, progress=False)
    # A typo in a later stage is refused up front, before hours of the earlier stages.
    typo = {**CONFIG, "quantize": {**CONFIG["quantize"],
                                   "finetune_full": [TINY_IMITATION, {"method": "backprop", "iteratons": 5}]}}
    with pytest.raises(ValueError, match=r"quantize.finetune_full\[1\] \(backprop\).*iteratons"):
        quantize_dobnet(checkpoint, tmp_path / "c", typo, logger=None, progress=False)
    assert not (tmp_path / "c" / "quantize_metrics.json").exists()
    for option, value, match in (("action_refine_rounds", -1, "action_refine_rounds must be a non-negative int"),
                                 ("action_refine_steps", 0, "action_refine_steps must be a positive int"),
                                 ("action_code", 11, "action_code must be at most 10"),
                                 ("action_cells", [], "action_cells must list at least one width"),
                                 ("action_cells", [8, 0], "layer widths must be positive"),
                                 ("observation_quantizer", "pca", "observation_quantizer must be one of"),
                                 ("hidden_quantizers", ["recursive", "pca"], "hidden_quantizers must list distinct"),
                                 ("hidden_quantizers", ["mse", "mse"], "hidden_quantizers must list distinct"),
                                 ("hidden_quantizers", ["mse"], "hidden_quantizer must be 'best' or one of"),
                                 ("observation_code", 91, r"observation_code must be an int in \[1, 90\]"),
                                 ("hidden_code", 121, r"hidden_code must be an int in \[1, 120\].*8 features")):
        bad = {**CONFIG, "quantize": {**CONFIG["quantize"], option: value}}
        with pytest.raises(ValueError, match=match):
            quantize_dobnet(checkpoint, tmp_path / "e", bad, logger=None, progress=False)
    assert not (tmp_path / "e" / "quantize_metrics.json").exists()
    zero = {**CONFIG, "quantize": {**CONFIG["quantize"], "finetune": {**TINY_IMITATION, "rounds": 0}}}
    with pytest.raises(ValueError, match=r"quantize.finetune \(imitate\): rounds"):
        quantize_dobnet(checkpoint, tmp_path / "d", zero, logger=None, progress=False)


def test_quantize_with_the_papers_trained_oq_and_the_best_hq(tmp_path, checkpoint):
    config = {**CONFIG, "quantize": {**CONFIG["quantize"], "observation_quantizer": "qbn", "finetune_full": None,
                                     "hidden_quantizers": ["recursive", "mse"], "hidden_quantizer": "best"}}
    metrics = quantize_dobnet(checkpoint, tmp_path / "q", config, logger=None, progress=False)
    best = min(("recursive", "mse"), key=lambda k: metrics[f"full_{k}"]["R"])
    assert metrics["hidden_quantizer_used"] == best and "full_balanced_ternary" not in metrics
    assert not (tmp_path / "q" / "hq_balanced_ternary.pt").exists() and not (tmp_path / "q" / "finetuned_full.pt").exists()
    qnet, _ = load_quantized(tmp_path / "q" / "quantized_dobnet.pt")
    kept = load_checkpoint(tmp_path / "q" / f"hq_{best}.pt", "qbn")["state_dict"]
    assert all(torch.equal(qnet.hq.state_dict()[k], v) for k, v in kept.items())  # the net carries that HQ
    assert not isinstance(qnet.oq, BalancedTernaryQuantizer) and not isinstance(qnet.hq, BalancedTernaryQuantizer)
    assert qnet.oq.encoder_cells == (128, 128)  # the paper's trained OQ shape


def test_finetune_stages_run_in_order_and_backprop_keeps_the_quantizers(tmp_path):
    import copy

    import torch

    from torchrl_a2.envs import PlatformConfig
    from torchrl_a2.modules import action_quantizer, hidden_quantizer, observation_quantizer
    from torchrl_a2.modules.quantized import QuantizedDOBNet
    from torchrl_a2.training.quantize import _finetune, _finetune_plan

    net = DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,)), max_steps=20)
    teacher = copy.deepcopy(net)
    qnet = QuantizedDOBNet(net, observation_quantizer(6, 8, (16,), (16,), seed=0), action_quantizer(seed=0),
                           hidden_quantizer(8, 6, (16,), (16,), seed=0))
    quantizers = {k: v.clone() for k, v in qnet.state_dict().items() if not k.startswith("net.")}
    head = {k: v.clone() for k, v in qnet.net.state_dict().items()}
    stages = [{**TINY_IMITATION, "train_quantizers": False},
              {"method": "backprop", "iterations": 2, "episodes": 4, "lr": 1e-3, "eval_episodes": 2,
               "window": (10, 20)}]
    _finetune(qnet, tmp_path, _finetune_plan(stages, "finetune_full"), PlatformConfig(max_steps=20), None, False,
              teacher)
    assert (tmp_path / "finetune_full_state.pt").is_file() and (tmp_path / "finetune_full_stage1_state.pt").is_file()
    for k, v in qnet.state_dict().items():
        if k in quantizers:
            torch.testing.assert_close(v, quantizers[k])
    assert any(not torch.equal(v, head[k]) for k, v in qnet.net.state_dict().items())
    with pytest.raises(ValueError, match="quantize.finetune_full must be a dict"):
        _finetune_plan("imitate", "finetune_full")
