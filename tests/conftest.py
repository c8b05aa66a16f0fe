import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    # 2-core machines: one intra-op thread is much faster for these small ops (~10x here).
    torch.set_num_threads(1)
    yield
