"""Progress of long steps: a tqdm bar with its rate and time left, also as a TorchRL rollout callback.

:class:`StepProgress` counts env steps (a batched env's step counts once per episode in the batch),
so a bar over rollouts shows steps a second and the time left; it is the ``callback`` of
:meth:`~torchrl.envs.EnvBase.rollout`. The package's rollouts (``evaluate``, ``explain``'s recording
and fidelity) show one when asked, or when run inside :func:`progress_of`, as TorchRL's
``set_exploration_type`` sets a mode for the rollouts inside it.

Examples:
    >>> bar = StepProgress(total=6, desc="demo", enabled=False)
    >>> bar.advance(4); bar.advance(2); bar.close()
    >>> bar.done
    6
"""
from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar

from tqdm.auto import tqdm

__all__ = ["StepProgress", "progress_of", "rollout_bar"]

_LABEL: ContextVar[str | None] = ContextVar("torchrl_a2_progress", default=None)


class StepProgress:
    """A bar over ``total`` steps; call it as a rollout callback (``env.rollout(..., callback=bar)``).

    Args:
        total: the steps to come (episodes x steps per episode).
        desc: the bar's label.
        enabled: False gives a silent bar (the counts are kept).
        unit: what a step is called on the bar.
    """

    def __init__(self, total: int, desc: str, enabled: bool = True, unit: str = "step"):
        self.bar = tqdm(total=total, desc=desc, disable=not enabled, unit=unit, unit_scale=True)
        self.done = 0

    def advance(self, n: int) -> None:
        """Counts ``n`` steps done."""
        self.done += n
        self.bar.update(n)

    def __call__(self, env, tensordict) -> None:
        self.advance(max(int(env.batch_size.numel()), 1))

    def finish_rollout(self, steps: int) -> None:
        """Tops the count up to ``steps`` after a rollout: TorchRL skips the callback on the last step,
        and an episode that ends early skips the rest."""
        if self.done < steps:
            self.advance(steps - self.done)

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> "StepProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()  # closed however the rollouts end



@contextmanager
def progress_of(label: str, enabled: bool = True):
    """Rollouts run inside show a bar labelled ``label`` (``enabled`` False: as outside).

    Examples:
        >>> with progress_of("record", enabled=False):
        ...     rollout_bar(10).bar.disable
        True
    """
    token = _LABEL.set(label if enabled else _LABEL.get())
    try:
        yield
    finally:
        _LABEL.reset(token)


def rollout_bar(total: int, label: str | None = None, enabled: bool = False) -> StepProgress:
    """The bar of a rollout of ``total`` steps: shown when ``enabled`` or inside :func:`progress_of`
    (whose label wins)."""
    active = _LABEL.get()
    return StepProgress(total, active or label or "rollout", enabled or active is not None)
