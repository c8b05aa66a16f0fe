import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    # 2-core machines: one intra-op thread is much faster for these small ops (~10x here).
    torch.set_num_threads(1)
    yield


# Docstring examples that train for seconds: in the full suite, not in the quick `-m "not slow"` subset.
SLOW_DOCTESTS = {"torchrl_a2.training.coarse.train_coarse_codes", "torchrl_a2.training.qbn.refine_codebook"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if isinstance(item, pytest.DoctestItem) and item.name in SLOW_DOCTESTS:
            item.add_marker(pytest.mark.slow)
