"""``device=`` on every training recipe: the CPU path is unchanged bit for bit, a bad device is refused
before any work, and (on a CUDA machine) each recipe trains there and writes files that load on the CPU."""
import pytest
import torch
from tensordict import TensorDictBase

from torchrl_a2.core.artifacts import load_torch
from torchrl_a2.envs import PlatformConfig
from torchrl_a2.modules import (DOBNet, DOBNetConfig, action_quantizer, hidden_quantizer, observation_quantizer,
                                save_dobnet)
from torchrl_a2.presets import load_preset
from torchrl_a2.modules.quantized import QuantizedDOBNet
from torchrl_a2.training import (ActorCriticConfig, BackpropConfig, CoarseCodeConfig, DistillConfig, ImitationConfig,
                                 backprop_finetune, distill, imitate, train_actor_critic, train_coarse_codes)
from torchrl_a2.training.qbn import collect_rollout_data, fit_balanced_ternary, train_quantizer
from torchrl_a2.training.quantize import QuantizeConfig, quantize_dobnet, train_qbn_on
from torchrl_a2.training.recipes import train_dobnet

SHORT = PlatformConfig(max_steps=20)
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def _net(aux=(0, 5)) -> DOBNet:
    torch.manual_seed(0)
    return DOBNet(DOBNetConfig(hidden_size=8, head_cells=(8,), critic_cells=(8,), aux_horizons=aux), max_steps=20)


# Each recipe on a tiny config: ``run(where, **device) -> (trained module or None, files it wrote)``.
def _a2c(where, **kw):
    net = _net()
    cfg = ActorCriticConfig(total_frames=80, envs=2, rollout_steps=20, eval_every=2, eval_episodes=2,
                            checkpoint_every=1)
    train_actor_critic(net.actor, net.critic, where, cfg, SHORT, eval_policy=net.policy, model=net, logger=None,
                       progress=False, **kw)
    return net, [where / "a2c_state.pt"]


def _distill(where, **kw):
    net = _net()
    cfg = DistillConfig(rounds=2, episodes_per_round=4, updates_per_round=2, batch_size=2, eval_every=2,
                        eval_episodes=2, teacher_horizon=10, checkpoint_every=1)
    distill(net, where, cfg, SHORT, logger=None, progress=False, **kw)
    return net, [where / "distill_state.pt"]


def _student():
    teacher = _net(aux=())
    torch.manual_seed(1)
    student = QuantizedDOBNet(_net(aux=()), observation_quantizer(6, 8, (16,), (16,), seed=0), action_quantizer(seed=0),
                              hidden_quantizer(8, 8, (16,), (16,), seed=0))
    return teacher, student


def _imitate(where, **kw):
    teacher, student = _student()
    cfg = ImitationConfig(rounds=2, episodes_per_round=4, updates_per_round=2, batch_size=2, eval_every=2,
                          eval_episodes=2, checkpoint_every=1, train_quantizers=True)
    imitate(student, teacher, where, cfg, SHORT, logger=None, progress=False, **kw)
    return student, [where / "imitate_state.pt"]


def _backprop(where, **kw):
    net = _net()
    cfg = BackpropConfig(iterations=2, episodes=4, lr=3e-3, window=(10, 20), eval_every=2, eval_episodes=2,
                         checkpoint_every=1)
    backprop_finetune(net, where, cfg, SHORT, logger=None, progress=False, **kw)
    return net, [where / "backprop_state.pt"]


def _coarse(where, **kw):
    cfg = CoarseCodeConfig(observation_code=3, hidden_code=4, pretrain_episodes=2, pretrain_steps=5, iterations=2,
                           ramp=1, episodes=2, window=(10, 20), eval_every=2, eval_episodes=2, checkpoint_every=1)
    qnet, _ = train_coarse_codes(_net(), action_quantizer(seed=0), where, cfg, SHORT, logger=None, progress=False, **kw)
    return qnet, [where / "coarse_state.pt"]


def _qbn(where, **kw):
    """Recording, QBN training (plain, standardized, recursive), Lloyd refinement, a balanced-ternary fit."""
    where.mkdir(parents=True, exist_ok=True)
    data = collect_rollout_data(_net().policy, 3, 0, SHORT, batch_size=2, **kw)
    cfg = QuantizeConfig.from_dict({"qbn_steps": 10, "qbn_batch_size": 16, "action_cells": [8],
                                    "action_refine_steps": 5, "standardize": ["action"]})
    aq, _ = train_qbn_on(where / "aq.pt", lambda: action_quantizer(3, 4, (8,), (8,), seed=0), data, "action", cfg,
                         progress=False, refine_rounds=1, **kw)
    hq = hidden_quantizer(8, 6, (16,), (16,), seed=0)
    train_quantizer(hq, data, "hidden", steps=10, loss="recursive", lr_min=1e-4, progress=False, **kw)
    bt, _ = fit_balanced_ternary(data, "hidden", 6, "hidden")
    return torch.nn.ModuleDict({"aq": aq, "hq": hq, "bt": bt}), [where / "aq.pt"]


TINY_IMITATION = {"method": "imitate", "rounds": 1, "episodes_per_round": 4, "updates_per_round": 2, "batch_size": 2,
                  "eval_episodes": 2, "train_quantizers": True}
QUANTIZE = {"platform": {"max_steps": 20},
            "quantize": {"collect_episodes": 4, "observation_code": 8, "hidden_code": 6, "qbn_steps": 10,
                         "action_cells": [8], "action_refine_rounds": 1, "action_refine_steps": 5,
                         "hidden_steps": 10, "qbn_batch_size": 32, "hidden_episodes": 2, "hidden_rounds": 2,
                         "hidden_quantizers": ["balanced_ternary", "recursive"],
                         "finetune": TINY_IMITATION,
                         "finetune_full": {"method": "backprop", "iterations": 1, "episodes": 2, "eval_episodes": 2,
                                           "window": (10, 20)},
                         "validation_episodes": 2}}


def _quantize(where, **kw):
    where.mkdir(parents=True, exist_ok=True)
    save_dobnet(where / "dobnet.pt", _net(aux=()), SHORT.to_dict())
    quantize_dobnet(where / "dobnet.pt", where / "q", QUANTIZE, logger=None, progress=False, **kw)
    return None, sorted((where / "q").glob("*.pt"))


def _train(where, **kw):
    preset = load_preset("quick")
    preset["platform"] = {"max_steps": 20}
    preset["net"] = {"hidden_size": 8, "head_cells": [8], "critic_cells": [8], "aux_horizons": [0]}
    preset["train"]["stages"] = ["distill", "backprop", "a2c"]
    preset["train"]["distill"] = {"rounds": 1, "episodes_per_round": 4, "updates_per_round": 2, "batch_size": 2,
                                  "eval_episodes": 2, "teacher_horizon": 10}
    preset["train"]["backprop"] = {"iterations": 1, "episodes": 2, "window": [10, 20], "eval_episodes": 2}
    preset["train"]["a2c"] = {"total_frames": 40, "envs": 2, "rollout_steps": 20, "eval_episodes": 2}
    preset["evaluate"] = {"episodes": 2, "seed": 0}
    net, _ = train_dobnet(preset, where, logger=None, progress=False, **kw)
    return net, [where / "dobnet.pt", where / "distill_state.pt", where / "backprop_state.pt", where / "a2c_state.pt"]


RECIPES = {"a2c": _a2c, "distill": _distill, "imitate": _imitate, "backprop": _backprop, "coarse": _coarse,
           "qbn": _qbn, "quantize": _quantize, "train_dobnet": _train}


def _tensors(obj, where=""):
    """``{path: tensor}`` of every tensor in a loaded file (nested dicts, lists, TensorDicts)."""
    if isinstance(obj, TensorDictBase):
        obj = obj.to_dict()
    if isinstance(obj, torch.Tensor):
        return {where: obj}
    out = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(_tensors(v, f"{where}.{k}"))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out.update(_tensors(v, f"{where}[{i}]"))
    return out


@pytest.mark.parametrize("recipe", [pytest.param(r, marks=pytest.mark.slow) if r == "quantize" else r  # 4 s
                                    for r in sorted(RECIPES)])
def test_device_cpu_is_the_default_bit_for_bit(recipe, tmp_path):
    """``device="cpu"`` trains the same weights and writes the same files as no device at all."""
    default, files = RECIPES[recipe](tmp_path / "default")
    on_cpu, cpu_files = RECIPES[recipe](tmp_path / "cpu", device="cpu")
    assert [f.name for f in files] == [f.name for f in cpu_files] and files
    if default is not None:
        a, b = default.state_dict(), on_cpu.state_dict()
        assert a.keys() == b.keys()
        assert all(b[k].device.type == "cpu" and torch.equal(a[k], b[k]) for k in a), recipe
    for f, g in zip(files, cpu_files):
        a, b = _tensors(load_torch(f)), _tensors(load_torch(g))
        assert a.keys() == b.keys(), f.name
        assert all(a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a), f.name


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_bad_devices_are_refused_before_any_work(recipe, tmp_path):
    with pytest.raises(ValueError, match="device"):
        RECIPES[recipe](tmp_path / "tpu", device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA"):
            RECIPES[recipe](tmp_path / "cuda", device="cuda")
    for run in ("tpu", "cuda"):  # nothing trained, nothing written
        assert not (tmp_path / run).exists() or not list((tmp_path / run).rglob("*state.pt"))
        assert not list((tmp_path / run).rglob("q/*.pt")) and not (tmp_path / run / "aq.pt").exists()


def test_recipes_refuse_bad_devices_before_making_the_run_dir(tmp_path):
    net = _net()
    with pytest.raises(ValueError, match="device must be"):
        distill(net, tmp_path / "d", DistillConfig(), device="tpu")
    with pytest.raises(ValueError, match="device must be"):
        quantize_dobnet(tmp_path / "missing.pt", tmp_path / "q", QUANTIZE, device="npu")
    assert not (tmp_path / "d").exists() and not (tmp_path / "q").exists()


@CUDA
@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_recipes_train_on_cuda_and_write_cpu_files(recipe, tmp_path):
    module, files = RECIPES[recipe](tmp_path / "gpu", device="cuda")
    if module is not None:
        assert all(p.device.type == "cuda" for p in module.parameters()), recipe
    assert files
    for f in files:
        assert f.is_file(), f.name
        payload = torch.load(f, map_location="cpu", weights_only=True)
        assert payload["format"] == "torchrl_a2"
        # Saved on the CPU: loaded without a map_location, no tensor comes back on the GPU.
        found = _tensors(torch.load(f, weights_only=True))
        assert found and all(t.device.type == "cpu" for t in found.values()), f.name


@CUDA
def test_a_cuda_run_resumes_to_the_same_weights(tmp_path, monkeypatch):
    """The replay indices are drawn on CUDA's generator, whose state the resumable state keeps."""
    from torchrl_a2.training import DAggerPolicy

    cfg = DistillConfig(rounds=2, episodes_per_round=4, updates_per_round=4, batch_size=2, eval_every=2,
                        eval_episodes=2, teacher_horizon=10, checkpoint_every=1)
    straight = _net()
    distill(straight, tmp_path / "a", cfg, SHORT, logger=None, progress=False, device="cuda")
    original, calls = DAggerPolicy.forward, {"n": 0}

    def interrupt(self, td):  # the second round's first step
        if self.beta < 1.0 and calls["n"] == 0:
            calls["n"] += 1
            raise KeyboardInterrupt
        return original(self, td)

    monkeypatch.setattr(DAggerPolicy, "forward", interrupt)
    with pytest.raises(KeyboardInterrupt):
        distill(_net(), tmp_path / "b", cfg, SHORT, logger=None, progress=False, device="cuda")
    monkeypatch.setattr(DAggerPolicy, "forward", original)
    assert "cuda_rng" in load_torch(tmp_path / "b" / "distill_state.pt")
    resumed = _net()
    distill(resumed, tmp_path / "b", cfg, SHORT, logger=None, progress=False, device="cuda")
    for (name, p), q in zip(straight.named_parameters(), resumed.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5, msg=name)
    # ... and the file a GPU run wrote resumes on the CPU.
    on_cpu = _net()
    distill(on_cpu, tmp_path / "b", cfg, SHORT, logger=None, progress=False)
    assert all(p.device.type == "cpu" for p in on_cpu.parameters())


@CUDA
def test_a_cuda_recipe_leaves_the_callers_cuda_generator_alone(tmp_path):
    """The recipe reseeds CUDA's generator and draws its exploration noise there, inside a fork."""
    net = _net()
    cfg = ActorCriticConfig(total_frames=40, envs=2, rollout_steps=20, eval_episodes=2)
    torch.cuda.manual_seed_all(123)
    before = torch.cuda.get_rng_state()
    train_actor_critic(net.actor, net.critic, tmp_path, cfg, SHORT, model=net, logger=None, progress=False,
                       device="cuda")
    assert torch.equal(torch.cuda.get_rng_state(), before)


@pytest.mark.skipif(torch.cuda.is_available(), reason="auto is the CPU only without CUDA")
def test_auto_without_cuda_is_the_cpu(tmp_path):
    default, _ = _backprop(tmp_path / "default")
    auto, _ = _backprop(tmp_path / "auto", device="auto")
    assert all(torch.equal(v, auto.state_dict()[k]) for k, v in default.state_dict().items())
