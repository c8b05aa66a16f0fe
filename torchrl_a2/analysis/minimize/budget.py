"""Work budgets: how much a step of :func:`~torchrl_a2.analysis.minimize` may do, counted in operations.

A budget counted in seconds binds at a different point on a slower or busier machine, so the same
recording could give another machine. A :class:`WorkBudget` counts operations instead (merge
attempts, candidate moves, clique growth steps, SAT conflicts) and keeps the seconds only as a
safety net; :meth:`WorkBudget.record` says which of the two, if any, bound.

Examples:
    >>> budget = WorkBudget(operations=3, seconds=60.0)
    >>> steps = 0
    >>> while not budget.exhausted():
    ...     steps += 1
    ...     budget.spend()
    >>> steps, budget.record()["bound"]
    (4, 'operations')
"""
from __future__ import annotations

import time

__all__ = ["WorkBudget", "check_work_limit"]


def check_work_limit(name: str, value) -> None:
    """Refuses a work limit that is not a positive int (or None: no operation limit), naming it."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"{name} must be a positive integer (operations) or None, got {value!r}")


class WorkBudget:
    """Operations and seconds one step may spend; exhausted by whichever runs out first.

    Args:
        operations: the operation limit (None: none; then only the seconds bind, and the
            result may depend on the machine's speed).
        seconds: the wall-clock safety net, from now.
    """

    def __init__(self, operations: int | None, seconds: float):
        self.operations = operations
        self.seconds = float(seconds)
        self.deadline = time.perf_counter() + self.seconds
        self.used = 0
        self.bound: str | None = None

    def spend(self, n: int = 1) -> None:
        """Counts ``n`` operations done."""
        self.used += int(n)

    def exhausted(self) -> bool:
        """True when the operations or the seconds have run out. Asked before more work: the first
        limit found spent is kept as :attr:`bound` (work that finished within its step never sets it)."""
        if self.bound is None:
            if self.operations is not None and self.used > self.operations:
                self.bound = "operations"
            elif time.perf_counter() > self.deadline:
                self.bound = "time"
        return self.bound is not None

    def remaining_operations(self) -> int | None:
        return None if self.operations is None else max(self.operations - self.used, 0)

    def remaining_seconds(self) -> float:
        return self.deadline - time.perf_counter()

    def record(self) -> dict:
        """What was spent and what bound (``None``, ``"operations"`` or ``"time"``), for ``stats``."""
        return {"operations": self.used, "operation_limit": self.operations, "seconds_limit": self.seconds,
                "bound": self.bound}
