"""One torch thread per test process: with two threads, any other load on a 2-core machine
slows PyTorch by 10-40x (measured), and these tests are small."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
