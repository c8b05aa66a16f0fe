"""The one training loop of every recipe: a recipe supplies its data and its loss, :func:`train` the rest.

Written once here: the learning-rate schedule, the optimizer step with gradient clipping (and,
where asked, skipped when the loss or its gradient is not finite), logging through a TorchRL
logger, a tqdm bar (with its rate and time left), periodic evaluation, keeping the best evaluated
weights, early stopping, and a resumable state saved atomically (:class:`ResumableState`).

A recipe is a :class:`Recipe`: ``collect`` gathers an iteration's data (rollouts, a minibatch, a
collector's batch), ``loss`` turns it into the loss of one optimizer step, ``evaluate`` measures the
model; the other hooks are optional. The same loop runs distillation, imitation, DAgger, backprop
through the dynamics, coarse codes, quantizer training and A2C/PPO (whose data and losses stay
TorchRL's collectors, GAE and loss modules).

Examples:
    >>> import torch
    >>> class Line(Recipe):
    ...     name = "line"
    ...     def __init__(self, model):
    ...         self.model, self.x = model, torch.linspace(-1, 1, 32)[:, None]
    ...     def loss(self, data, iteration, update):
    ...         return (self.model(self.x) - 3 * self.x).pow(2).mean()
    >>> model = torch.nn.Linear(1, 1)
    >>> optimizer = torch.optim.Adam(model.parameters(), lr=0.1)
    >>> result = train(Line(model), model, optimizer, LoopSettings(iterations=200), progress=False)
    >>> round(model.weight.item(), 1), len(result.history)
    (3.0, 0)
"""
from __future__ import annotations

from dataclasses import dataclass, field
import time
from typing import Callable, Sequence

import torch
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_a2.training.common import ResumableState, cosine_lr, log_record

__all__ = ["Recipe", "LoopSettings", "TrainingResult", "CosineSchedule", "train", "RESERVED_STATE_KEYS"]

#: Keys of the resumable state that the loop (and :class:`ResumableState`) write; a recipe's
#: :meth:`Recipe.state_dict` must use others.
RESERVED_STATE_KEYS = frozenset({"iteration", "model", "optimizer", "torch_rng", "cuda_rng", "history", "elapsed",
                                 "best", "stale", "stopped", "schedule"})


class Recipe:
    """What a recipe supplies to :func:`train`; every hook but :meth:`loss` has a default.

    The loop calls, for each iteration ``i`` (0-based): ``collect(i)``, then ``loss(data, i, k)``
    for each of its ``updates`` optimizer steps ``k``, then ``after_updates(data, i)`` and
    ``record(data, i, losses, metrics)``; on evaluation iterations ``evaluate()``.
    """

    #: the prefix of the logged scalars (and the progress bar's label unless ``desc`` is given)
    name: str = "train"
    desc: str | None = None
    #: env steps simulated so far, where the recipe counts them: put in every record (and the log's step)
    frames: int | None = None

    def collect(self, iteration: int):
        """The iteration's data (``None`` by default: the loss finds its own)."""
        return None

    def loss(self, data, iteration: int, update: int) -> torch.Tensor | tuple[torch.Tensor, dict]:
        """The loss of one optimizer step, or ``(loss, metrics)`` with float metrics for the record."""
        raise NotImplementedError

    def after_updates(self, data, iteration: int) -> None:
        """Called after the iteration's optimizer steps (e.g. to push weights to a collector)."""

    def record(self, data, iteration: int, losses: list[float], metrics: dict) -> dict:
        """The fields of the iteration's record besides its counter and ``wall_s`` (by default
        :attr:`frames` where counted, the mean loss and the mean of every metric over the
        iteration's updates, and ``skipped_steps`` where the guard skipped some)."""
        frames = {} if self.frames is None else {"frames": self.frames}
        return {**frames, "loss": _mean(losses), **metrics}

    def log_step(self, record: dict, iteration: int) -> int:
        """The step a record is logged at: its ``frames`` where it has them, else its iteration (1-based)."""
        return record.get("frames", iteration + 1)

    def evaluate(self) -> dict:
        """The periodic evaluation's metrics (by default none)."""
        return {}

    def postfix(self, record: dict, summary: dict) -> dict:
        """What the progress bar shows after an iteration (``summary``: the best evaluated record
        with ``best``, else the last; the default reads ``record["loss"]``)."""
        return {"loss": f"{record['loss']:.4f}", "R": f"{summary.get('eval_R', float('nan')):.3f}"}

    def state_dict(self) -> dict:
        """What the resumable state keeps of the recipe beyond the model and the optimizer (RNGs,
        buffers), under keys other than :data:`RESERVED_STATE_KEYS`."""
        return {}

    def load_state_dict(self, payload: dict) -> None:
        """Restores what :meth:`state_dict` kept, from a resumed state's payload."""

    def close(self) -> None:
        """Releases what the recipe holds (a collector's processes); called however the loop ends."""


@dataclass(frozen=True)
class LoopSettings:
    """How :func:`train` runs a recipe.

    Args:
        iterations: iterations in all (a resumed run goes on from the one it reached).
        updates: optimizer steps an iteration.
        grad_clip: the gradient-norm clip of each of ``clip_groups`` (None: no clipping).
        eval_every: iterations between evaluations; the last iteration is always evaluated (None: never).
        checkpoint_every: iterations between resumable saves, and the last (None: no save, even with a state).
        log_every: iterations between logged records (and the last).
        counter: the record's name for the iteration reached (``"round"``, ``"iteration"``; None: none).
        best: ``(metric, "min" | "max")``: keep the weights of the best evaluation and end with them.
        patience: with ``best``, stop after this many evaluations without improvement (None: never).
        skip_nonfinite: skip a step whose loss or gradient norm is not finite (an exploding unroll's
            infinite gradient clips to NaN, and Adam would then make every weight NaN).
        unit: the progress bar's unit.
    """

    iterations: int
    updates: int = 1
    grad_clip: float | None = None
    eval_every: int | None = None
    checkpoint_every: int | None = None
    log_every: int = 1
    counter: str | None = "iteration"
    best: tuple[str, str] | None = None
    patience: int | None = None
    skip_nonfinite: bool = False
    unit: str = "it"

    def __post_init__(self):
        for name in ("iterations", "updates", "eval_every", "checkpoint_every", "log_every", "patience"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.best is not None and (len(self.best) != 2 or self.best[1] not in ("min", "max")):
            raise ValueError(f"best must be (metric, 'min' or 'max'), got {self.best!r}")
        if self.patience is not None and self.best is None:
            raise ValueError("patience counts evaluations without improvement: it needs best=(metric, mode)")
        if self.best is not None and self.eval_every is None:
            raise ValueError("best keeps the best evaluated weights: it needs eval_every")


@dataclass
class TrainingResult:
    """What :func:`train` returns: the last evaluated record (``summary``), every evaluated record
    (``history``), the best one (with ``best``), and whether ``patience`` ended the run."""

    summary: dict
    history: list
    best: dict | None = None
    stopped_early: bool = False
    iterations: int = 0
    best_state: dict | None = field(default=None, repr=False)


class CosineSchedule:
    """Cosine decay from ``lr`` to ``lr_min`` over ``total`` optimizer steps (a callable of the step).

    Examples:
        >>> s = CosineSchedule(1.0, 0.0, total=10)
        >>> s(0), s(5), s(10)
        (1.0, 0.5, 0.0)
    """

    def __init__(self, lr: float, lr_min: float, total: int):
        self.lr, self.lr_min, self.total = lr, lr_min, total

    def __call__(self, step: int) -> float:
        return cosine_lr(step, self.total, self.lr, self.lr_min)


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else float("nan")


def _better(value: float, best: dict | None, key: str, mode: str) -> bool:
    if value != value:  # a NaN evaluation is never the best
        return False
    if best is None:
        return True
    return value < best[key] if mode == "min" else value > best[key]


class _Stepper:
    """The optimizer step: schedule, zero_grad, backward, clip per group, (guarded) step."""

    def __init__(self, optimizer, clip_groups, settings: LoopSettings, schedule):
        self.optimizer, self.clip_groups, self.settings, self.schedule = optimizer, clip_groups, settings, schedule
        self.is_scheduler = isinstance(schedule, torch.optim.lr_scheduler.LRScheduler)

    def __call__(self, loss: torch.Tensor, step: int) -> bool:
        """One step on ``loss``; False where the guard skipped it."""
        if self.schedule is not None and not self.is_scheduler:
            rate = self.schedule(step)
            for group in self.optimizer.param_groups:
                group["lr"] = rate
        self.optimizer.zero_grad()
        loss.backward()
        clip, guard = self.settings.grad_clip, self.settings.skip_nonfinite
        # without clipping the guard still reads the gradient norm (an infinite bound clips nothing)
        norms = [torch.nn.utils.clip_grad_norm_(group, clip if clip is not None else float("inf"))
                 for group in self.clip_groups] if clip is not None or guard else []
        stepped = not guard or (bool(torch.isfinite(loss)) and all(bool(torch.isfinite(n)) for n in norms))
        if stepped:
            self.optimizer.step()
        if self.is_scheduler:
            self.schedule.step()
        return stepped


def _run_updates(recipe: Recipe, data, it: int, stepper: _Stepper, updates: int):
    losses, metrics, skipped = [], {}, 0
    for k in range(updates):
        out = recipe.loss(data, it, k)
        loss, extra = out if isinstance(out, tuple) else (out, {})
        skipped += not stepper(loss, it * updates + k)
        losses.append(loss.item())
        for key, value in extra.items():
            metrics.setdefault(key, []).append(value)
    metrics = {key: _mean(values) for key, values in metrics.items()}
    if skipped:  # said in the record only where the guard skipped a step
        metrics["skipped_steps"] = skipped
    return losses, metrics


class _Progress:
    """The run's state as the loop advances: history, best, patience, resumable saves."""

    def __init__(self, settings: LoopSettings, model, optimizer, state: ResumableState | None, schedule):
        self.settings, self.model, self.optimizer, self.state, self.schedule = settings, model, optimizer, state, schedule
        self.start, self.history, self.elapsed, self.best, self.stale, self.stopped = 0, [], 0.0, None, 0, False
        self.reached = 0

    def resume(self, recipe: Recipe) -> None:
        payload = self.state.load(self.model, self.optimizer)
        self.start, self.history, self.elapsed = payload["iteration"], payload["history"], payload["elapsed"]
        self.best, self.stale, self.stopped = payload.get("best"), payload.get("stale", 0), payload.get("stopped", False)
        self.reached = self.start
        if isinstance(self.schedule, torch.optim.lr_scheduler.LRScheduler) and "schedule" in payload:
            self.schedule.load_state_dict(payload["schedule"])
        recipe.load_state_dict(payload)

    def evaluated(self, record: dict) -> None:
        self.history.append(record)
        if self.settings.best is None:
            return
        key, mode = self.settings.best
        if key not in record:
            raise KeyError(f"best=({key!r}, {mode!r}) but the evaluation's record has {sorted(record)}")
        if _better(record[key], None if self.best is None else self.best["record"], key, mode):
            self.best = {"record": record,
                         "state_dict": {k: v.detach().clone() for k, v in self.model.state_dict().items()}}
            self.stale = 0
        else:
            self.stale += 1
            self.stopped = self.settings.patience is not None and self.stale >= self.settings.patience

    def save(self, iteration: int, wall: float, recipe: Recipe) -> None:
        extra = {"best": self.best, "stale": self.stale, "stopped": self.stopped} if self.settings.best else {}
        if isinstance(self.schedule, torch.optim.lr_scheduler.LRScheduler):
            extra["schedule"] = self.schedule.state_dict()
        own = recipe.state_dict()
        taken = sorted(set(own) & (RESERVED_STATE_KEYS | set(extra)))
        if taken:
            raise ValueError(f"{type(recipe).__name__}.state_dict() uses the loop's keys {taken}; name them otherwise")
        self.state.save(iteration, self.model, self.optimizer, history=self.history, elapsed=wall, **extra, **own)


def train(recipe: Recipe, model: torch.nn.Module, optimizer: torch.optim.Optimizer, settings: LoopSettings, *,
          clip_groups: Sequence[Sequence[torch.nn.Parameter]] | None = None,
          schedule: Callable[[int], float] | torch.optim.lr_scheduler.LRScheduler | None = None,
          state: ResumableState | None = None, resume: bool = True, logger: Logger | None = None,
          progress: bool = True, history: list | None = None) -> TrainingResult:
    """Runs ``recipe`` for ``settings.iterations`` iterations, training ``model`` with ``optimizer``.

    Args:
        clip_groups: parameter groups clipped apart (default: ``optimizer``'s parameters together).
        schedule: the learning rate of each optimizer step: a callable of the step, whose rate is set
            on every group before the step (groups with rates of their own need a torch scheduler),
            or a torch ``LRScheduler``, stepped after every optimizer step (a skipped one included).
        state: the resumable state, saved every ``checkpoint_every`` iterations and resumed when
            ``resume`` and the file exists (a state written for another config is refused).
        logger: every record is logged under ``recipe.name/`` at ``recipe.log_step`` (its ``frames``
            by default).
        history: the records a fresh run starts from (e.g. a pretraining's); a resumed run has its own.
    """
    if clip_groups is None:
        clip_groups = [[p for group in optimizer.param_groups for p in group["params"]]]
    stepper = _Stepper(optimizer, clip_groups, settings, schedule)
    run = _Progress(settings, model, optimizer, state, schedule)
    run.history = list(history or [])
    bar = None
    try:
        if state is not None and resume and state.exists():
            run.resume(recipe)
        summary = run.history[-1] if run.history else {}
        bar = tqdm(range(run.start, settings.iterations), desc=recipe.desc or recipe.name, disable=not progress,
                   initial=run.start, total=settings.iterations, unit=settings.unit)
        t0 = time.perf_counter() - run.elapsed
        for it in (() if run.stopped else bar):
            summary = _iteration(recipe, it, stepper, run, settings, summary, t0, logger, bar)
            run.reached = it + 1
            if run.stopped:
                break
    finally:
        if bar is not None:
            bar.close()
        recipe.close()
    if run.best is not None:
        model.load_state_dict(run.best["state_dict"])
    best = (None, None) if run.best is None else (run.best["record"], run.best["state_dict"])
    return TrainingResult(summary, run.history, best[0], run.stopped, run.reached, best[1])


def _iteration(recipe: Recipe, it: int, stepper: _Stepper, run: _Progress, settings: LoopSettings, summary: dict,
               t0: float, logger, bar) -> dict:
    """One iteration of :func:`train`: collect, update, record, evaluate, log, save; returns the summary."""
    data = recipe.collect(it)
    losses, metrics = _run_updates(recipe, data, it, stepper, settings.updates)
    recipe.after_updates(data, it)
    last = it + 1 == settings.iterations
    head = {settings.counter: it + 1} if settings.counter else {}
    fields = recipe.record(data, it, losses, metrics)
    record = {**head, **({"frames": fields.pop("frames")} if "frames" in fields else {}),
              "wall_s": time.perf_counter() - t0, **fields}
    evaluated = settings.eval_every is not None and ((it + 1) % settings.eval_every == 0 or last)
    if evaluated:
        record.update(recipe.evaluate())
        run.evaluated(record)
        summary = record
    last = last or run.stopped
    if logger is not None and ((it + 1) % settings.log_every == 0 or last or evaluated):
        log_record(logger, recipe.name, record, recipe.log_step(record, it))
    if (it + 1) % settings.log_every == 0 or last:
        bar.set_postfix(recipe.postfix(record, summary if settings.best is None or run.best is None
                                       else run.best["record"]))
    if run.state is not None and settings.checkpoint_every is not None and (
            (it + 1) % settings.checkpoint_every == 0 or last or run.stopped):
        run.save(it + 1, record["wall_s"], recipe)
    return summary
