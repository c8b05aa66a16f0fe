"""Steps two to four of A²: fit (or train) OQ, train AQ, finetune the quantized net, make HQ, assemble.

Each sub-step leaves an artifact in the output directory (written atomically) and is skipped when
that artifact exists, so an interrupted ``quantize`` resumes where it stopped.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from torchrl_a2.core.artifacts import atomic_write_json
from torchrl_a2.core.devices import resolve_device
from torchrl_a2.envs import DisturbedPlatformEnv, PlatformConfig
from torchrl_a2.evaluation import evaluate
from torchrl_a2.modules import DOBNet, load_dobnet
from torchrl_a2.modules.quantization import (QBN, BalancedTernaryQuantizer, Quantizer, action_quantizer,
                                             hidden_quantizer, load_quantizer, observation_quantizer, save_quantizer)
from torchrl_a2.presets import check_int_options, config_from_section
from torchrl_a2.modules.quantized import QuantizedDOBNet, load_quantized, save_quantized
from torchrl_a2.training.a2c import ActorCriticConfig, train_actor_critic
from torchrl_a2.training.backprop import BackpropConfig, backprop_finetune, closed_loop_norms
from torchrl_a2.training.common import make_logger
from torchrl_a2.training.imitate import ImitationConfig, trainable_parameters, imitate
from torchrl_a2.training.qbn import (MAX_LISTED_CODE_WIDTH, collect_rollout_data, fit_balanced_ternary, refine_codebook,
                                    train_quantizer)

__all__ = ["QuantizeConfig", "resolve_quantize_config", "quantize_dobnet", "train_qbn", "train_qbn_on", "make_action_quantizer"]

@dataclass(frozen=True)
class QuantizeConfig:
    """The recipe of steps two to four (a run config's ``quantize`` section), checked once.

    What each setting was chosen against, and what the alternatives measured, is in
    docs/reproduction.md (section "The recipe").

    Args:
        collect_episodes, collect_seed: continuous-net episodes recorded for OQ and AQ.
        observation_quantizer: OQ's kind, ``"balanced_ternary"`` (fitted, near lossless) or ``"qbn"``
            (the paper's trained autoencoder).
        observation_code, action_code, hidden_code: the code widths (ternary units or digits) of OQ,
            AQ and HQ: the code budget.
        hidden_cells, action_cells: encoder widths of a trained HQ and of AQ (decoders mirror them).
        action_refine_rounds, action_refine_steps: Lloyd rounds on AQ's codebook after training.
        qbn_steps, hidden_steps, qbn_lr, qbn_lr_min, qbn_batch_size: QBN training.
        standardize: roles whose QBN trains on standardized data (the scaling is folded back in).
        finetune: step three (the OQ + AQ net finetuned): one method's options or a list of them
            (``imitate``, ``backprop``, ``a2c``, ``ppo``).
        hidden_quantizers: the HQ kinds made and evaluated as-is, among ``"balanced_ternary"``,
            ``"recursive"`` (the paper's loss) and ``"mse"``.
        hidden_quantizer: the HQ the net keeps, or ``"best"`` (lowest validation R as-is).
        eta: weight of the recursive loss's second term.
        hidden_episodes, hidden_rounds: closed-loop episodes per HQ data round, and the rounds.
        finetune_full: finetuning of the fully quantized net (``None``: HQ inserted as-is).
        validation_episodes, validation_seed: the episodes every sub-step is measured on.
        seed: seeds the quantizers' initialisation and training.

    Examples:
        >>> QuantizeConfig.from_dict({"hidden_code": 128}).hidden_code
        128
        >>> QuantizeConfig.from_dict({"hidden_code": 0})
        Traceback (most recent call last):
        ...
        ValueError: quantize.hidden_code must be a positive int, got 0
    """

    collect_episodes: int = 400
    collect_seed: int = 20000
    observation_quantizer: str = "balanced_ternary"
    observation_code: int = 64
    action_code: int = 4
    hidden_code: int = 640
    hidden_cells: tuple = (128, 96)
    action_cells: tuple = (128, 128)
    action_refine_rounds: int = 10
    action_refine_steps: int = 2000
    qbn_steps: int = 20000
    hidden_steps: int = 20000
    qbn_lr: float = 1e-3
    qbn_lr_min: float = 1e-5
    qbn_batch_size: int = 512
    standardize: tuple = ("observation",)
    finetune: dict | list = field(default_factory=lambda: {"method": "imitate", "rounds": 10, "train_quantizers": True})
    hidden_quantizers: tuple = ("balanced_ternary", "recursive", "mse")
    hidden_quantizer: str = "balanced_ternary"
    eta: float = 10.0
    hidden_episodes: int = 1000
    hidden_rounds: int = 3
    finetune_full: dict | list | None = None
    validation_episodes: int = 200
    validation_seed: int = 10_000
    seed: int = 0

    @classmethod
    def from_dict(cls, section: dict | None) -> "QuantizeConfig":
        """A config from a ``quantize`` section (missing keys take the defaults); unknown keys refused."""
        return config_from_section(cls, section, "quantize")

    def to_dict(self) -> dict:
        return asdict(self)

    def __post_init__(self):
        _check_quantize_config(self)


_ROLES = ("observation", "action", "hidden")
_OBSERVATION_KINDS = ("balanced_ternary", "qbn")
_HIDDEN_KINDS = ("balanced_ternary", "recursive", "mse")


def _summary(policy, platform, cfg, device=None) -> dict:
    s = evaluate(policy, platform, episodes=cfg.validation_episodes, seed=cfg.validation_seed, device=device).summary()
    return {"R": s["regulation_error"]["mean"], "reward": s["reward"]["mean"], "episodes": s["episodes"]}


def _load_trained_qbn(path: Path, device=None) -> tuple[Quantizer, float]:
    """A quantizer saved with its train MSE (:func:`save_quantizer`), on ``device``."""
    qbn, payload = load_quantizer(path, device)
    return qbn, payload["train_mse"]


def make_action_quantizer(cfg: QuantizeConfig, code_width: int | None = None) -> QBN:
    """The untrained AQ of a quantize config (``code_width`` defaults to ``cfg.action_code``)."""
    cells = tuple(cfg.action_cells) if isinstance(cfg.action_cells, (list, tuple)) else ()
    if not cells:
        raise ValueError(f"quantize.action_cells must list at least one width, got {cfg.action_cells!r}")
    return action_quantizer(3, cfg.action_code if code_width is None else code_width, encoder_cells=cells,
                            decoder_cells=cells[::-1], seed=cfg.seed)


def train_qbn(qbn: QBN, data, key: str, cfg: QuantizeConfig, seed: int = 0, progress: bool = True, logger=None,
              refine_rounds: int = 0, device=None) -> float:
    """Trains ``qbn`` on ``data[key]`` with a quantize config's QBN settings; returns its train MSE.

    ``refine_rounds > 0`` follows the training with that many :func:`refine_codebook` rounds of
    ``cfg.action_refine_steps`` steps (AQ). ``device``: where the QBN trains (moved there in place;
    ``cpu``, ``auto``, ``cuda[:N]``); CPU results are unchanged.
    """
    mse = train_quantizer(qbn, data, key, steps=cfg.qbn_steps, lr=cfg.qbn_lr, lr_min=cfg.qbn_lr_min,
                          batch_size=cfg.qbn_batch_size, standardize=key in cfg.standardize, seed=seed,
                          progress=progress, logger=logger, device=device)
    if refine_rounds:
        mse = refine_codebook(qbn, data, key, rounds=refine_rounds, steps=cfg.action_refine_steps,
                              lr=cfg.qbn_lr, batch_size=cfg.qbn_batch_size, seed=seed, progress=progress,
                              logger=logger, device=device)
    return mse


def _check_quantizer(qbn: Quantizer, kind: str, code_width: int, where) -> None:
    """Refuses a reloaded quantizer whose kind or code width is not the config's (a resumed run)."""
    found = qbn.kind
    if found != kind or qbn.code_width != code_width:
        raise ValueError(f"{where}: holds a {found} {qbn.role} quantizer of code width {qbn.code_width}, but the "
                         f"config asks for a {kind} one of code width {code_width}; remove the file or use "
                         f"another output directory (--force redoes the stage)")


def _qbn_artifact(path: Path, make: callable, kind: str, code_width: int, device=None) -> tuple[Quantizer, float]:
    """The quantizer saved at ``path`` and its train MSE, or ``make() -> (qbn, mse)`` saved there first.

    A reloaded quantizer must be of the config's ``kind`` and ``code_width`` (else ``ValueError``).
    It is returned on ``device``; the file holds CPU tensors wherever it was made (``save_checkpoint``).
    """
    if path.exists():
        qbn, mse = _load_trained_qbn(path, device)
        _check_quantizer(qbn, kind, code_width, path)
        return qbn, mse
    qbn, mse = make()
    save_quantizer(path, qbn, train_mse=mse)
    return qbn.to(device), mse


def train_qbn_on(path: Path, make: callable, data, key: str, cfg: QuantizeConfig, seed: int = 0, progress: bool = True,
                 logger=None, refine_rounds: int = 0, device=None) -> tuple[QBN, float]:
    """:func:`train_qbn` on ``make()``, saved at ``path`` (or reloaded when ``path`` exists), on ``device``."""
    def trained():
        qbn = make()
        return qbn, train_qbn(qbn, data, key, cfg, seed, progress, logger, refine_rounds, device)
    return _qbn_artifact(path, trained, "qbn", getattr(cfg, f"{key}_code"), device)


def closed_loop_hidden(qnet: QuantizedDOBNet, episodes: int, seed: int, platform: PlatformConfig,
                       device=None) -> torch.Tensor:
    """GRU states (before HQ) that ``qnet`` visits in closed loop: [episodes * steps, L * H], on ``device``
    (where ``qnet`` must live)."""
    env = DisturbedPlatformEnv(episodes, platform, device=resolve_device(device), seed=seed)
    td = env.reset()
    states: list = []
    # The GRU's own output at each step, before HQ reads it: the data HQ learns.
    hook = qnet.net.observer.gru.register_forward_hook(
        lambda module, args, out: states.append(out[1].transpose(0, 1).flatten(-2).detach()))
    try:
        with torch.no_grad():
            closed_loop_norms(qnet.step, td["observation"], env.disturbance_params, platform)
    finally:
        hook.remove()
    return torch.cat(states)


def _make_hidden_quantizer(qnet: QuantizedDOBNet, cfg: QuantizeConfig, kind: str, platform: PlatformConfig, progress: bool,
                           log, device=None) -> tuple[Quantizer, float]:
    """HQ of one ``kind``: fitted on the OQ+AQ net's closed-loop states, or a QBN trained with that loss."""
    if kind == "balanced_ternary":
        data = closed_loop_hidden(qnet, cfg.hidden_episodes, cfg.collect_seed + 1, platform, device)
        return fit_balanced_ternary(data, "hidden", cfg.hidden_code, "hidden")
    return _train_hidden_quantizer(qnet, cfg, kind, platform, progress, log, device)


def _train_hidden_quantizer(qnet: QuantizedDOBNet, cfg: QuantizeConfig, loss: str, platform: PlatformConfig, progress: bool,
                            log, device=None) -> tuple[QBN, float]:
    """HQ on the OQ+AQ net's states, then on those plus the states the loop visits with this HQ inserted."""
    cells = tuple(cfg.hidden_cells)
    # Initialised on the CPU (the same weights on every device), then moved where the loop runs.
    hq = hidden_quantizer(qnet.net.config.hidden_size, cfg.hidden_code, encoder_cells=cells,
                          decoder_cells=cells[::-1], seed=cfg.seed).to(device)
    data = closed_loop_hidden(qnet, cfg.hidden_episodes, cfg.collect_seed + 1, platform, device)
    mse = 0.0
    for r in range(cfg.hidden_rounds):
        if r:
            data = torch.cat([data, closed_loop_hidden(qnet.with_hidden(hq), cfg.hidden_episodes,
                                                       cfg.collect_seed + 1 + r, platform, device)])
        mse = train_quantizer(hq, data, "hidden", steps=cfg.hidden_steps, lr=cfg.qbn_lr, lr_min=cfg.qbn_lr_min,
                              batch_size=cfg.qbn_batch_size, standardize="hidden" in cfg.standardize,
                              seed=cfg.seed + r, loss=loss, eta=cfg.eta, progress=progress, logger=log,
                              device=device)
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
              teacher, device=None) -> None:
    """Finetunes a quantized net in place, stage by stage of a :func:`_finetune_plan`: ``imitate``
    (DAgger on the continuous ``teacher``), ``backprop`` (through the dynamics) or ``a2c``/``ppo``,
    on ``device`` (``qnet`` is moved there in place)."""
    qnet.to(device)  # before its parameters are listed and its graphs built
    for name, method, config, extra in plan:
        if method == "imitate":
            imitate(qnet, teacher, out_dir, config, platform, logger=logger, progress=progress, name=name,
                    device=device)
        elif method == "backprop":
            backprop_finetune(qnet, out_dir, config, platform, step_fn=qnet.step, policy=qnet.policy,
                              params=trainable_parameters(qnet, extra["train_quantizers"]), logger=logger,
                              progress=progress, name=name, device=device)
        else:
            train_actor_critic(qnet.actor, qnet.critic, out_dir, config, platform, eval_policy=qnet.policy,
                               model=qnet, logger=logger, progress=progress, name=name,
                               state_config={"net": qnet.net.config.to_dict()}, device=device)


def _check_quantize_config(cfg: "QuantizeConfig") -> None:
    """Every option of ``cfg``, checked (``ValueError`` naming ``quantize.<option>``)."""
    check_int_options(cfg, "quantize", positive=("observation_code", "action_code", "hidden_code", "collect_episodes",
                                                 "qbn_steps", "hidden_steps", "qbn_batch_size", "hidden_episodes",
                                                 "hidden_rounds", "validation_episodes"))
    bad_roles = [r for r in cfg.standardize if r not in _ROLES]
    if bad_roles:
        raise ValueError(f"quantize.standardize names unknown quantizer(s) {bad_roles}; choose from {list(_ROLES)}")
    if cfg.observation_quantizer not in _OBSERVATION_KINDS:
        raise ValueError(f"quantize.observation_quantizer must be one of {list(_OBSERVATION_KINDS)}, "
                         f"got {cfg.observation_quantizer!r}")
    kinds = cfg.hidden_quantizers
    if (not isinstance(kinds, (list, tuple)) or not kinds or any(k not in _HIDDEN_KINDS for k in kinds)
            or len(set(kinds)) != len(kinds)):
        raise ValueError(f"quantize.hidden_quantizers must list distinct kinds among {list(_HIDDEN_KINDS)}, got {kinds!r}")
    if cfg.hidden_quantizer != "best" and cfg.hidden_quantizer not in kinds:
        raise ValueError(f"quantize.hidden_quantizer must be 'best' or one of quantize.hidden_quantizers {list(kinds)}, "
                         f"got {cfg.hidden_quantizer!r}")
    if not isinstance(cfg.action_refine_rounds, int) or cfg.action_refine_rounds < 0:
        raise ValueError("quantize.action_refine_rounds must be a non-negative int, "
                         f"got {cfg.action_refine_rounds!r}")
    if not isinstance(cfg.action_refine_steps, int) or cfg.action_refine_steps < 1:
        raise ValueError(f"quantize.action_refine_steps must be a positive int, got {cfg.action_refine_steps!r}")
    if cfg.action_refine_rounds and cfg.action_code > MAX_LISTED_CODE_WIDTH:
        raise ValueError(f"quantize.action_refine_rounds lists all 3**action_code codes: action_code must be at "
                         f"most {MAX_LISTED_CODE_WIDTH} with it, got {cfg.action_code}")
    make_action_quantizer(cfg)  # refuses bad AQ widths before any training
    if not cfg.finetune:
        raise ValueError("quantize.finetune must name step three's finetuning, got nothing")
    for name in ("finetune", "finetune_full"):
        if getattr(cfg, name):
            _finetune_plan(getattr(cfg, name), name)


def resolve_quantize_config(config: dict) -> "QuantizeConfig":
    """A run config's ``quantize`` section as a checked :class:`QuantizeConfig`; nothing is trained or
    written. (The fitted widths that depend on the DOB-net's size are checked by
    :func:`quantize_dobnet` once it has the net.)
    """
    return QuantizeConfig.from_dict(config.get("quantize", {}))


def quantize_dobnet(checkpoint, out_dir, config: dict, logger: str | None = "csv", progress: bool = True,
                    device=None) -> dict:
    """Runs steps two to four from a DOB-net checkpoint; writes ``quantized_dobnet.pt`` and metrics.

    ``config`` is a run config (its ``quantize`` and ``platform`` sections are used).

    Args:
        device: where the env, the nets, the quantizers and the recorded data live (``cpu``,
            ``auto``, ``cuda[:N]``); CPU results are unchanged. Every file written holds CPU tensors,
            so a run's artifacts do not depend on where it ran (and a CPU run resumes a GPU one).
    """
    run, net, plans = _start_quantize(checkpoint, out_dir, config, logger, progress, resolve_device(device))
    if "continuous" not in run.metrics:
        run.note("continuous", run.summary(net.policy))
    qnet = _oq_aq_net(run, net, plans["finetune"])
    hidden = _hidden_quantizers(run, qnet)
    choice = _choose_hidden_quantizer(run, hidden)
    full = qnet.with_hidden(hidden[choice])
    if run.cfg.finetune_full:
        full = _finetune_full(run, full, plans["finetune_full"], choice)
    save_quantized(run.out_dir / "quantized_dobnet.pt", full, metrics=run.metrics, recipe=run.cfg.to_dict(),
                   source_checkpoint=str(checkpoint))
    return run.metrics


@dataclass(frozen=True)
class _QuantizeRun:
    """What the sub-steps of :func:`quantize_dobnet` share, and the metrics measured so far (read
    back from ``quantize_metrics.json``: a resumed run skips what they hold)."""

    out_dir: Path
    cfg: QuantizeConfig
    platform: PlatformConfig
    logger: str | None  # the kind of logger, for the finetunings (each makes its own)
    log: object  # the quantize stage's own logger, for the quantizers' training
    progress: bool
    device: torch.device
    teacher: DOBNet
    metrics: dict = field(init=False)

    def __post_init__(self):
        path = self.metrics_path
        object.__setattr__(self, "metrics", json.loads(path.read_text()) if path.exists() else {})

    @property
    def metrics_path(self) -> Path:
        return self.out_dir / "quantize_metrics.json"

    def note(self, key: str, value) -> None:
        """Records ``metrics[key]``, the file rewritten at once: an interrupted run keeps what it measured."""
        self.metrics[key] = value
        atomic_write_json(self.metrics_path, self.metrics)

    def summary(self, policy) -> dict:
        return _summary(policy, self.platform, self.cfg, self.device)

    def finetune(self, qnet: QuantizedDOBNet, plan) -> None:
        _finetune(qnet, self.out_dir, plan, self.platform, self.logger, self.progress, self.teacher, self.device)


def _start_quantize(checkpoint, out_dir, config: dict, logger, progress: bool, device):
    """``(run, net, plans)``: the run's settings and metrics so far, the DOB-net to quantize and the
    finetuning plans, every option checked before anything is trained."""
    out_dir = Path(out_dir)
    cfg = resolve_quantize_config(config)
    plans = {name: _finetune_plan(getattr(cfg, name), name) if getattr(cfg, name) else None
             for name in ("finetune", "finetune_full")}
    out_dir.mkdir(parents=True, exist_ok=True)
    platform = PlatformConfig.from_dict(config.get("platform", {}))
    log = make_logger(logger, out_dir / "logs", "quantize")
    net, _ = load_dobnet(checkpoint, device=device)
    # The continuous net the finetunings imitate; ``net`` is finetuned in place.
    teacher, _ = load_dobnet(checkpoint, device=device)
    _check_fitted_widths(cfg, net.config.hidden_size)
    return _QuantizeRun(out_dir, cfg, platform, logger, log, progress, device, teacher), net, plans


def _check_fitted_widths(cfg: QuantizeConfig, hidden_size: int) -> None:
    """Refuses a balanced-ternary code wider than the quantizer can fit (``max_digits`` per feature),
    before any training: the widths depend on the DOB-net's size, unknown to the config."""
    fitted = [(role, width, code) for role, width, code, used in (
        ("observation", 6, "observation_code", cfg.observation_quantizer == "balanced_ternary"),
        ("hidden", hidden_size, "hidden_code", "balanced_ternary" in cfg.hidden_quantizers)) if used]
    for role, width, code in fitted:
        if not isinstance(getattr(cfg, code), int) or not 1 <= getattr(cfg, code) <= BalancedTernaryQuantizer.max_digits * width:
            raise ValueError(f"quantize.{code} must be an int in [1, {BalancedTernaryQuantizer.max_digits * width}] for the "
                             f"balanced-ternary {role} quantizer ({BalancedTernaryQuantizer.max_digits} digits for each of "
                             f"{width} features), got {getattr(cfg, code)!r}")


def _oq_aq_net(run: _QuantizeRun, net, plan) -> QuantizedDOBNet:
    """Steps two and three: OQ and AQ inserted into ``net``, the quantized net finetuned and saved
    as ``finetuned_oq_aq.pt``; reloaded from there (its quantizers checked) when it exists."""
    cfg, finetuned_path = run.cfg, run.out_dir / "finetuned_oq_aq.pt"
    if not finetuned_path.exists():
        qnet = QuantizedDOBNet(net, *_observation_and_action_quantizers(run, net))
        if "inserted_oq_aq" not in run.metrics:
            run.note("inserted_oq_aq", run.summary(qnet.policy))
        # Step three: finetune the whole quantized net (straight-through gradients through rounding).
        run.finetune(qnet, plan)
        save_quantized(finetuned_path, qnet)
    qnet, _ = load_quantized(finetuned_path, run.device)
    _check_quantizer(qnet.oq, cfg.observation_quantizer, cfg.observation_code, finetuned_path)
    _check_quantizer(qnet.aq, "qbn", cfg.action_code, finetuned_path)
    if "finetuned_oq_aq" not in run.metrics:
        run.note("finetuned_oq_aq", run.summary(qnet.policy))
    return qnet


def _observation_and_action_quantizers(run: _QuantizeRun, net) -> tuple[Quantizer, QBN]:
    """Step two: OQ and AQ on the continuous net's observations and actions (each reloaded when saved)."""
    cfg, out_dir, device = run.cfg, run.out_dir, run.device
    # Recorded only when a quantizer is still to train (a resumed run reloads both).
    data = None if (out_dir / "oq.pt").exists() and (out_dir / "aq.pt").exists() else collect_rollout_data(
        net.policy, cfg.collect_episodes, cfg.collect_seed, run.platform, keys=("observation", "action"),
        progress=run.progress, device=device)
    if cfg.observation_quantizer == "balanced_ternary":
        oq, oq_mse = _qbn_artifact(out_dir / "oq.pt", lambda: fit_balanced_ternary(
            data, "observation", cfg.observation_code, "observation"), "balanced_ternary",
            cfg.observation_code, device)
    else:
        oq, oq_mse = train_qbn_on(out_dir / "oq.pt", lambda: observation_quantizer(6, cfg.observation_code,
                                  seed=cfg.seed), data, "observation", cfg, seed=cfg.seed,
                                  progress=run.progress, logger=run.log, device=device)
    aq, aq_mse = train_qbn_on(out_dir / "aq.pt", lambda: make_action_quantizer(cfg), data, "action", cfg,
                              seed=cfg.seed, progress=run.progress, logger=run.log,
                              refine_rounds=cfg.action_refine_rounds, device=device)
    run.note("train_mse", {"observation": oq_mse, "action": aq_mse})
    return oq, aq


def _saved_kind(hidden_kind: str) -> str:
    """The quantizer kind an HQ of ``hidden_kind`` is saved as: the trained ones are QBNs."""
    return "balanced_ternary" if hidden_kind == "balanced_ternary" else "qbn"


def _hidden_quantizers(run: _QuantizeRun, qnet: QuantizedDOBNet) -> dict[str, Quantizer]:
    """Step four: each HQ kind made on the finetuned quantized net (reloaded when saved) and
    measured inserted as-is, by kind."""
    cfg, hidden = run.cfg, {}
    for kind in cfg.hidden_quantizers:
        hq, mse = _qbn_artifact(run.out_dir / f"hq_{kind}.pt",
                                lambda: _make_hidden_quantizer(qnet, cfg, kind, run.platform, run.progress, run.log,
                                                               run.device),
                                _saved_kind(kind), cfg.hidden_code, run.device)
        hidden[kind] = hq
        if f"full_{kind}" not in run.metrics:
            run.note(f"full_{kind}", {**run.summary(qnet.with_hidden(hq).policy), "train_mse": mse})
    return hidden


def _choose_hidden_quantizer(run: _QuantizeRun, hidden: dict) -> str:
    """The HQ kind the net keeps: the config's, or for ``"best"`` the lowest validation R as-is."""
    choice = run.cfg.hidden_quantizer
    if choice == "best":
        choice = min(hidden, key=lambda k: run.metrics[f"full_{k}"]["R"])
    run.note("hidden_quantizer_used", choice)
    return choice


def _finetune_full(run: _QuantizeRun, full: QuantizedDOBNet, plan, choice: str) -> QuantizedDOBNet:
    """The fully quantized net finetuned and saved as ``finetuned_full.pt``; reloaded from there (its
    HQ checked against the ``choice`` of kind) when it exists."""
    full_path = run.out_dir / "finetuned_full.pt"
    if not full_path.exists():
        run.finetune(full, plan)
        save_quantized(full_path, full)
    full, _ = load_quantized(full_path, run.device)
    _check_quantizer(full.hq, _saved_kind(choice), run.cfg.hidden_code, full_path)
    if "full_finetuned" not in run.metrics:
        run.note("full_finetuned", run.summary(full.policy))
    return full
