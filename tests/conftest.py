import json
from pathlib import Path

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    # 2-core machines: one intra-op thread is much faster for these small ops (~10x here).
    torch.set_num_threads(1)
    yield


@pytest.fixture
def flush_to_zero():
    """Denormals flushed to zero (``torch.set_flush_denormal(True)``, as a user's script may do) for one
    test, in this process: a crash under it (SciPy's k-d tree died of SIGSEGV) fails the test's worker."""
    if not torch.set_flush_denormal(True):
        pytest.skip("this CPU cannot flush denormals to zero")
    try:
        assert torch.tensor([1e-40], dtype=torch.float32).item() == 0.0  # the flag took effect
        yield
    finally:
        torch.set_flush_denormal(False)


# Docstring examples that train for seconds: in the full suite, not in the quick `-m "not slow"` subset.
SLOW_DOCTESTS = {"torchrl_a2.training.coarse.train_coarse_codes", "torchrl_a2.training.qbn.refine_codebook"}


# Measured seconds of the longest tests (tests/record_durations.py writes it from a --durations run).
DURATIONS = Path(__file__).with_name("durations.json")
LONG = 5.0  # seconds: a test this long starts first


def _shares_a_fixture(item) -> bool:
    """Whether ``item`` uses a module-, class-, package- or session-scoped fixture of ours: moved
    away from its module, that fixture would be built twice."""
    defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    return any(d and d[-1].scope != "function" and "tests" in Path(str(d[-1].baseid or ".")).parts[:1]
               for d in defs.values())


def _longest_first(items: list) -> None:
    """Moves the long tests of ``durations.json`` to the front, longest first; the rest keep their
    order (and a long test that shares a module fixture stays with its module). xdist hands each
    worker a contiguous half and a worker that runs dry steals the tail of another's queue, so long
    tests started last left one core idle for up to a minute and a half at the end of a run."""
    seconds = json.loads(DURATIONS.read_text()) if DURATIONS.exists() else {}
    long = sorted((item for item in items if seconds.get(item.nodeid, 0.0) >= LONG and not _shares_a_fixture(item)),
                  key=lambda item: -seconds[item.nodeid])
    chosen = {id(item) for item in long}
    items[:] = long + [item for item in items if id(item) not in chosen]


def pytest_collection_modifyitems(config, items):
    for item in items:
        if isinstance(item, pytest.DoctestItem) and item.name in SLOW_DOCTESTS:
            item.add_marker(pytest.mark.slow)
    _longest_first(items)
