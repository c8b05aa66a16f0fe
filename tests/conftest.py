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


def pytest_collection_modifyitems(config, items):
    for item in items:
        if isinstance(item, pytest.DoctestItem) and item.name in SLOW_DOCTESTS:
            item.add_marker(pytest.mark.slow)
