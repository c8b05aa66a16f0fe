"""Steps two to four of A²: fit (or train) OQ, train AQ, finetune the quantized net, make HQ, assemble.

Each sub-step leaves an artifact in the output directory (written atomically) and is skipped when
that artifact exists, so an interrupted ``quantize`` resumes where it stopped.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from torchrl_a2.checkpoint import atomic_write_json, load_checkpoint, save_checkpoint
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import load_dobnet
from torchrl_a2.modules.quantization import (QBN, BalancedTernaryQBN, action_quantizer, hidden_quantizer,
                                             observation_quantizer)
from torchrl_a2.quantized import QuantizedDOBNet, load_quantized, save_quantized
from torchrl_a2.training.a2c import ActorCriticConfig, train_actor_critic
from torchrl_a2.training.backprop import BackpropConfig, backprop_finetune, closed_loop_norms
from torchrl_a2.training.common import make_logger
from torchrl_a2.training.imitate import ImitationConfig, trainable_parameters, imitate
from torchrl_a2.training.qbn import (MAX_LISTED_CODE_WIDTH, collect_rollout_data, fit_balanced_ternary, refine_codebook,
                                    train_quantizer)

__all__ = ["QUANTIZE_DEFAULTS", "resolve_quantize_config", "quantize_dobnet", "train_qbn", "train_qbn_on", "make_action_quantizer"]

QUANTIZE_DEFAULTS = {
    "collect_episodes": 400, "collect_seed": 20000,
    # OQ and HQ: "balanced_ternary" (BalancedTernaryQBN, fitted: principal axes written in balanced-ternary
    # digits) or "qbn" / the QBN losses (the paper's trained autoencoders). The closed loop is sensitive to
    # every 1e-4 of HQ's MSE, and the observer differences velocities (OQ's error reaches the disturbance
    # estimate amplified by 1/dt); the fitted codes are near lossless where the trained QBNs cost R +18% (OQ)
    # and +78% to +86% (HQ as-is) (docs/reproduction.md). The widths are shared by both kinds: a QBN OQ did
    # best 128 wide (benchmarks/oq_variants.py), so set observation_code 128 with observation_quantizer "qbn".
    # HQ: 640 digits are 5 per unit of a 128-unit GRU (243 levels per principal axis; benchmarks/hq_sensitivity.py).
    "observation_quantizer": "balanced_ternary",
    "observation_code": 64, "action_code": 4, "hidden_code": 640,
    "hidden_cells": [128, 96],  # HQ's encoder widths (its decoder mirrors them): hidden_quantizer's default
    # AQ's encoder widths; its decoder mirrors them as HQ's does (one decoder layer, the paper's 5 linear
    # layers, fitted the 81 centroids worse: R 0.784 against 0.767 with AQ alone). After straight-through
    # training, Lloyd rounds (refine_codebook) move AQ's 81 decoded actions to the centroids of their
    # cells: R with AQ alone went 0.865 -> 0.77 on validation (docs/reproduction.md).
    "action_cells": [128, 128], "action_refine_rounds": 10, "action_refine_steps": 2000,
    "qbn_steps": 20000, "hidden_steps": 20000, "qbn_lr": 1e-3, "qbn_lr_min": 1e-5, "qbn_batch_size": 512,
    # Quantizers trained on standardized data (folded back in afterwards): OQ's velocities have the
    # smaller spread but matter most. AQ did better on raw actions.
    "standardize": ["observation"],
    # Step three: DAgger imitation of the continuous net (its own recipe, distillation), OQ trained with
    # the net (straight-through); "backprop" through the dynamics and "a2c"/"ppo" are the alternatives.
    # A list runs stages in order (e.g. imitation, then a short backprop); with Lloyd-refined AQ a
    # backprop polish made step three worse here (docs/reproduction.md).
    "finetune": {"method": "imitate", "rounds": 10, "train_quantizers": True},
    # HQs made and evaluated as-is (the paper's recursive loss, the plain loss for comparison, the fitted
    # quantizer), and the one the net keeps ("best": the most stable as-is on the validation episodes).
    "hidden_quantizers": ["balanced_ternary", "recursive", "mse"], "hidden_quantizer": "balanced_ternary",
    "eta": 10.0,
    # HQ data: the paper recorded 1000 episodes. Later rounds add the states the loop visits with HQ
    # inserted (quantization errors move the closed loop off the data HQ was trained on).
    "hidden_episodes": 1000, "hidden_rounds": 3,
    # Beyond the paper (which inserts HQ as-is): finetune the fully quantized net the same way, HQ inside the
    # recurrence; None inserts HQ as-is. With the fitted HQ the net is already where step three left it
    # (12 imitation rounds: validation R 0.769 -> 0.772); a trained QBN HQ needs it (e.g. {"method":
    # "imitate", "rounds": 12, "updates_per_round": 50, "batch_size": 64, "train_quantizers": True}: 1.78 -> 1.06).
    "finetune_full": None,
    "validation_episodes": 200, "validation_seed": 10_000, "seed": 0,
}
_ROLES = ("observation", "action", "hidden")
_OBSERVATION_KINDS = ("balanced_ternary", "qbn")
_HIDDEN_KINDS = ("balanced_ternary", "recursive", "mse")


def _summary(policy, platform, cfg) -> dict:
    s = evaluate(policy, platform, episodes=cfg["validation_episodes"], seed=cfg["validation_seed"]).summary()
    return {"R": s["regulation_error"]["mean"], "reward": s["reward"]["mean"], "episodes": s["episodes"]}


def _save_qbn(path: Path, qbn: QBN, **extra) -> None:
    save_checkpoint(path, "qbn", qbn.to_config(), {"state_dict": qbn.state_dict()}, **extra)


def _load_qbn(path: Path) -> QBN:
    return _load_trained_qbn(path)[0]


def _load_trained_qbn(path: Path) -> tuple[QBN, float]:
    """A quantizer saved by :func:`_save_qbn` and its train MSE."""
    payload = load_checkpoint(path, "qbn")
    qbn = QBN.from_config(payload["config"])
    qbn.load_state_dict(payload["state_dict"])
    return qbn, payload["train_mse"]


def make_action_quantizer(cfg: dict, code_width: int | None = None) -> QBN:
    """The untrained AQ of a quantize config (``code_width`` defaults to ``cfg["action_code"]``)."""
    cells = tuple(cfg["action_cells"]) if isinstance(cfg["action_cells"], (list, tuple)) else ()
    if not cells:
        raise ValueError(f"quantize.action_cells must list at least one width, got {cfg['action_cells']!r}")
    return action_quantizer(3, cfg["action_code"] if code_width is None else code_width, encoder_cells=cells,
                            decoder_cells=cells[::-1], seed=cfg["seed"])


def train_qbn(qbn: QBN, data, key: str, cfg: dict, seed: int = 0, progress: bool = True, logger=None,
              refine_rounds: int = 0) -> float:
    """Trains ``qbn`` on ``data[key]`` with a quantize config's QBN settings; returns its train MSE.

    ``refine_rounds > 0`` follows the training with that many :func:`refine_codebook` rounds of
    ``cfg["action_refine_steps"]`` steps (AQ).
    """
    mse = train_quantizer(qbn, data, key, steps=cfg["qbn_steps"], lr=cfg["qbn_lr"], lr_min=cfg["qbn_lr_min"],
                          batch_size=cfg["qbn_batch_size"], standardize=key in cfg["standardize"], seed=seed,
                          progress=progress, logger=logger)
    if refine_rounds:
        mse = refine_codebook(qbn, data, key, rounds=refine_rounds, steps=cfg["action_refine_steps"],
                              lr=cfg["qbn_lr"], batch_size=cfg["qbn_batch_size"], seed=seed, progress=progress,
                              logger=logger)
    return mse


def _check_quantizer(qbn: QBN, kind: str, code_width: int, where) -> None:
    """Refuses a reloaded quantizer whose kind or code width is not the config's (a resumed run)."""
    found = "balanced_ternary" if isinstance(qbn, BalancedTernaryQBN) else "qbn"
    if found != kind or qbn.code_width != code_width:
        raise ValueError(f"{where}: holds a {found} {qbn.role} quantizer of code width {qbn.code_width}, but the "
                         f"config asks for a {kind} one of code width {code_width}; remove the file or use "
                         f"another output directory (--force redoes the stage)")


def _qbn_artifact(path: Path, make: callable, kind: str, code_width: int) -> tuple[QBN, float]:
    """The quantizer saved at ``path`` and its train MSE, or ``make() -> (qbn, mse)`` saved there first.

    A reloaded quantizer must be of the config's ``kind`` and ``code_width`` (else ``ValueError``).
    """
    if path.exists():
        qbn, mse = _load_trained_qbn(path)
        _check_quantizer(qbn, kind, code_width, path)
        return qbn, mse
    qbn, mse = make()
    _save_qbn(path, qbn, train_mse=mse)
    return qbn, mse


def train_qbn_on(path: Path, make: callable, data, key: str, cfg: dict, seed: int = 0, progress: bool = True,
                 logger=None, refine_rounds: int = 0) -> tuple[QBN, float]:
    """:func:`train_qbn` on ``make()``, saved at ``path`` (or reloaded when ``path`` exists)."""
    def trained():
        qbn = make()
        return qbn, train_qbn(qbn, data, key, cfg, seed, progress, logger, refine_rounds)
    return _qbn_artifact(path, trained, "qbn", cfg[f"{key}_code"])


def closed_loop_hidden(qnet: QuantizedDOBNet, episodes: int, seed: int, platform: PlatformConfig) -> torch.Tensor:
    """GRU states (before HQ) that ``qnet`` visits in closed loop: [episodes * steps, L * H]."""
    env = DisturbedPlatformEnv(episodes, platform, seed=seed)
    td = env.reset()
    states: list = []
    with torch.no_grad():
        closed_loop_norms(lambda o, p, s: qnet.step(o, p, s, record=states), td["observation"],
                          env.disturbance_params, platform)
    return torch.cat(states)


def _make_hidden_quantizer(qnet: QuantizedDOBNet, cfg: dict, kind: str, platform: PlatformConfig, progress: bool,
                           log) -> tuple[QBN, float]:
    """HQ of one ``kind``: fitted on the OQ+AQ net's closed-loop states, or a QBN trained with that loss."""
    if kind == "balanced_ternary":
        data = closed_loop_hidden(qnet, cfg["hidden_episodes"], cfg["collect_seed"] + 1, platform)
        return fit_balanced_ternary(data, "hidden", cfg["hidden_code"], "hidden")
    return _train_hidden_quantizer(qnet, cfg, kind, platform, progress, log)


def _train_hidden_quantizer(qnet: QuantizedDOBNet, cfg: dict, loss: str, platform: PlatformConfig, progress: bool,
                            log) -> tuple[QBN, float]:
    """HQ on the OQ+AQ net's states, then on those plus the states the loop visits with this HQ inserted."""
    cells = tuple(cfg["hidden_cells"])
    hq = hidden_quantizer(qnet.net.config.hidden_size, cfg["hidden_code"], encoder_cells=cells,
                          decoder_cells=cells[::-1], seed=cfg["seed"])
    data = closed_loop_hidden(qnet, cfg["hidden_episodes"], cfg["collect_seed"] + 1, platform)
    mse = 0.0
    for r in range(cfg["hidden_rounds"]):
        if r:
            data = torch.cat([data, closed_loop_hidden(qnet.with_hidden(hq), cfg["hidden_episodes"],
                                                       cfg["collect_seed"] + 1 + r, platform)])
        mse = train_quantizer(hq, data, "hidden", steps=cfg["hidden_steps"], lr=cfg["qbn_lr"], lr_min=cfg["qbn_lr_min"],
                              batch_size=cfg["qbn_batch_size"], standardize="hidden" in cfg["standardize"],
                              seed=cfg["seed"] + r, loss=loss, eta=cfg["eta"], progress=progress, logger=log)
    return hq, mse


def _finetune_plan(options, name: str) -> list[tuple[str, str, object, dict]]:
    """``quantize.<name>`` as ``(stage name, method, config, extra)`` per stage, every config built
    up front so a bad option is refused before any training.

    ``options`` is one method's options or a list of them, run in order; stage ``i > 0`` keeps
    its resumable state under ``<name>_stage<i>``.
    """
    stages = [options] if isinstance(options, dict) else options
    if not isinstance(stages, (list, tuple)) or not stages or not all(isinstance(s, dict) for s in stages):
        raise ValueError(f"quantize.{name} must be a dict of options or a non-empty list of them, got {options!r}")
    plan = []
    for i, stage in enumerate(stages):
        ft, extra = dict(stage), {}
        method = ft.pop("method", "imitate")
        where = f"quantize.{name}" + (f"[{i}]" if len(stages) > 1 else "")
        if method not in ("imitate", "backprop", "a2c", "ppo"):
            raise ValueError(f"{where}: finetune method must be imitate, backprop, a2c or ppo, got {method!r}")
        try:
            if method == "imitate":
                config = ImitationConfig(**ft)
            elif method == "backprop":
                # The quantizers stay fixed by default: straight-through gradients through the rounding,
                # compounded over the loop's 200 steps, made it diverge (docs/reproduction.md).
                extra["train_quantizers"] = ft.pop("train_quantizers", False)
                ft.setdefault("lr", 3e-5)
                ft.setdefault("eval_every", max(1, ft.get("iterations", 300) // 3))
                config = BackpropConfig(**ft)
            else:
                ft.setdefault("algorithm", method)
                config = ActorCriticConfig(**ft)
        except (TypeError, ValueError) as err:  # an option the method's config lacks, or a bad value
            raise ValueError(f"{where} ({method}): {err}") from err
        plan.append((name if i == 0 else f"{name}_stage{i}", method, config, extra))
    return plan


def _finetune(qnet: QuantizedDOBNet, out_dir: Path, plan, platform: PlatformConfig, logger, progress: bool,
              teacher) -> None:
    """Finetunes a quantized net in place, stage by stage of a :func:`_finetune_plan`: ``imitate``
    (DAgger on the continuous ``teacher``), ``backprop`` (through the dynamics) or ``a2c``/``ppo``."""
    for name, method, config, extra in plan:
        if method == "imitate":
            imitate(qnet, teacher, out_dir, config, platform, logger=logger, progress=progress, name=name)
        elif method == "backprop":
            backprop_finetune(qnet, out_dir, config, platform, step_fn=qnet.step, policy=qnet.policy,
                              params=trainable_parameters(qnet, extra["train_quantizers"]), logger=logger,
                              progress=progress, name=name)
        else:
            train_actor_critic(qnet.actor, qnet.critic, out_dir, config, platform, eval_policy=qnet.policy,
                               model=qnet, logger=logger, progress=progress, name=name,
                               state_config={"net": qnet.net.config.to_dict()})


def resolve_quantize_config(config: dict) -> dict:
    """A run config's ``quantize`` section over :data:`QUANTIZE_DEFAULTS`, every option checked.

    Raises ``ValueError`` naming the option; nothing is trained or written. (The fitted widths that
    depend on the DOB-net's size are checked by :func:`quantize_dobnet` once it has the net.)
    """
    cfg = {**QUANTIZE_DEFAULTS, **config.get("quantize", {})}
    unknown = set(cfg) - set(QUANTIZE_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown quantize option(s) {sorted(unknown)}; known: {sorted(QUANTIZE_DEFAULTS)}")
    for code in ("observation_code", "action_code", "hidden_code"):
        if not isinstance(cfg[code], int) or isinstance(cfg[code], bool) or cfg[code] < 1:
            raise ValueError(f"quantize.{code} must be a positive int, got {cfg[code]!r}")
    bad_roles = [r for r in cfg["standardize"] if r not in _ROLES]
    if bad_roles:
        raise ValueError(f"quantize.standardize names unknown quantizer(s) {bad_roles}; choose from {list(_ROLES)}")
    if cfg["observation_quantizer"] not in _OBSERVATION_KINDS:
        raise ValueError(f"quantize.observation_quantizer must be one of {list(_OBSERVATION_KINDS)}, "
                         f"got {cfg['observation_quantizer']!r}")
    kinds = cfg["hidden_quantizers"]
    if (not isinstance(kinds, (list, tuple)) or not kinds or any(k not in _HIDDEN_KINDS for k in kinds)
            or len(set(kinds)) != len(kinds)):
        raise ValueError(f"quantize.hidden_quantizers must list distinct kinds among {list(_HIDDEN_KINDS)}, got {kinds!r}")
    if cfg["hidden_quantizer"] != "best" and cfg["hidden_quantizer"] not in kinds:
        raise ValueError(f"quantize.hidden_quantizer must be 'best' or one of quantize.hidden_quantizers {list(kinds)}, "
                         f"got {cfg['hidden_quantizer']!r}")
    if not isinstance(cfg["action_refine_rounds"], int) or cfg["action_refine_rounds"] < 0:
        raise ValueError("quantize.action_refine_rounds must be a non-negative int, "
                         f"got {cfg['action_refine_rounds']!r}")
    if not isinstance(cfg["action_refine_steps"], int) or cfg["action_refine_steps"] < 1:
        raise ValueError(f"quantize.action_refine_steps must be a positive int, got {cfg['action_refine_steps']!r}")
    if cfg["action_refine_rounds"] and cfg["action_code"] > MAX_LISTED_CODE_WIDTH:
        raise ValueError(f"quantize.action_refine_rounds lists all 3**action_code codes: action_code must be at "
                         f"most {MAX_LISTED_CODE_WIDTH} with it, got {cfg['action_code']}")
    make_action_quantizer(cfg)  # refuses bad AQ widths before any training
    if not cfg["finetune"]:
        raise ValueError("quantize.finetune must name step three's finetuning, got nothing")
    for name in ("finetune", "finetune_full"):
        if cfg[name]:
            _finetune_plan(cfg[name], name)
    return cfg


def quantize_dobnet(checkpoint, out_dir, config: dict, logger: str | None = "csv", progress: bool = True) -> dict:
    """Runs steps two to four from a DOB-net checkpoint; writes ``quantized_dobnet.pt`` and metrics.

    ``config`` is a run config (its ``quantize`` and ``platform`` sections are used).
    """
    out_dir = Path(out_dir)
    cfg = resolve_quantize_config(config)
    kinds = cfg["hidden_quantizers"]
    plans = {name: _finetune_plan(cfg[name], name) if cfg[name] else None for name in ("finetune", "finetune_full")}
    out_dir.mkdir(parents=True, exist_ok=True)
    platform = PlatformConfig.from_dict(config.get("platform", {}))
    log = make_logger(logger, out_dir / "logs", "quantize")
    net, _ = load_dobnet(checkpoint)
    teacher, _ = load_dobnet(checkpoint)  # the continuous net the finetunings imitate; ``net`` is finetuned in place
    fitted = [(role, width, code) for role, width, code, used in (
        ("observation", 6, "observation_code", cfg["observation_quantizer"] == "balanced_ternary"),
        ("hidden", net.config.hidden_size, "hidden_code", "balanced_ternary" in kinds)) if used]
    for role, width, code in fitted:  # before any training: a fitted code has at most max_digits per feature
        if not isinstance(cfg[code], int) or not 1 <= cfg[code] <= BalancedTernaryQBN.max_digits * width:
            raise ValueError(f"quantize.{code} must be an int in [1, {BalancedTernaryQBN.max_digits * width}] for the "
                             f"balanced-ternary {role} quantizer ({BalancedTernaryQBN.max_digits} digits for each of "
                             f"{width} features), got {cfg[code]!r}")
    metrics_path = out_dir / "quantize_metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}

    def note(key, value):
        metrics[key] = value
        atomic_write_json(metrics_path, metrics)

    if "continuous" not in metrics:
        note("continuous", _summary(net.policy, platform, cfg))
    # Step two: observations and actions of the continuous net, then OQ and AQ.
    finetuned_path = out_dir / "finetuned_oq_aq.pt"
    if not finetuned_path.exists():
        # Recorded only when a quantizer is still to train (a resumed run reloads both).
        data = None if (out_dir / "oq.pt").exists() and (out_dir / "aq.pt").exists() else collect_rollout_data(
            net.policy, cfg["collect_episodes"], cfg["collect_seed"], platform, keys=("observation", "action"),
            progress=progress)
        if cfg["observation_quantizer"] == "balanced_ternary":
            oq, oq_mse = _qbn_artifact(out_dir / "oq.pt", lambda: fit_balanced_ternary(
                data, "observation", cfg["observation_code"], "observation"), "balanced_ternary",
                cfg["observation_code"])
        else:
            oq, oq_mse = train_qbn_on(out_dir / "oq.pt", lambda: observation_quantizer(6, cfg["observation_code"],
                                      seed=cfg["seed"]), data, "observation", cfg, seed=cfg["seed"],
                                      progress=progress, logger=log)
        aq, aq_mse = train_qbn_on(out_dir / "aq.pt", lambda: make_action_quantizer(cfg), data, "action", cfg,
                                  seed=cfg["seed"], progress=progress, logger=log,
                                  refine_rounds=cfg["action_refine_rounds"])
        note("train_mse", {"observation": oq_mse, "action": aq_mse})
        qnet = QuantizedDOBNet(net, oq, aq)
        if "inserted_oq_aq" not in metrics:
            note("inserted_oq_aq", _summary(qnet.policy, platform, cfg))
        # Step three: finetune the whole quantized net (straight-through gradients through rounding).
        _finetune(qnet, out_dir, plans["finetune"], platform, logger, progress, teacher)
        save_quantized(finetuned_path, qnet)
    qnet, _ = load_quantized(finetuned_path)
    _check_quantizer(qnet.oq, cfg["observation_quantizer"], cfg["observation_code"], finetuned_path)
    _check_quantizer(qnet.aq, "qbn", cfg["action_code"], finetuned_path)
    if "finetuned_oq_aq" not in metrics:
        note("finetuned_oq_aq", _summary(qnet.policy, platform, cfg))
    # Step four: hidden states of the finetuned quantized net, then each HQ kind, inserted as-is.
    hidden = {}
    for kind in kinds:
        hq, mse = _qbn_artifact(out_dir / f"hq_{kind}.pt",
                                lambda: _make_hidden_quantizer(qnet, cfg, kind, platform, progress, log),
                                "balanced_ternary" if kind == "balanced_ternary" else "qbn", cfg["hidden_code"])
        hidden[kind] = hq
        if f"full_{kind}" not in metrics:
            note(f"full_{kind}", {**_summary(qnet.with_hidden(hq).policy, platform, cfg), "train_mse": mse})
    choice = cfg["hidden_quantizer"]
    if choice == "best":
        choice = min(hidden, key=lambda k: metrics[f"full_{k}"]["R"])
    note("hidden_quantizer_used", choice)
    full = qnet.with_hidden(hidden[choice])
    if cfg["finetune_full"]:
        full_path = out_dir / "finetuned_full.pt"
        if not full_path.exists():
            _finetune(full, out_dir, plans["finetune_full"], platform, logger, progress, teacher)
            save_quantized(full_path, full)
        full, _ = load_quantized(full_path)
        _check_quantizer(full.hq, "balanced_ternary" if choice == "balanced_ternary" else "qbn", cfg["hidden_code"],
                         full_path)
        if "full_finetuned" not in metrics:
            note("full_finetuned", _summary(full.policy, platform, cfg))
    save_quantized(out_dir / "quantized_dobnet.pt", full, metrics=metrics, recipe=cfg,
                   source_checkpoint=str(checkpoint))
    return metrics
