"""One torch thread per test process: with two threads, any other load on a 2-core machine
slows PyTorch by 10-40x (measured), and these tests are small.

The suite runs one test file per worker process (pytest-xdist, `-n auto --dist loadfile` in
pyproject.toml: a file's module fixtures are built once). Benchmarks time one process alone, so
`--benchmark-enable` runs without workers (pytest-benchmark would otherwise disable itself).
"""

import pytest
import torch


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    if config.getoption("benchmark_enable", False) and config.pluginmanager.hasplugin("xdist"):
        config.option.numprocesses = 0
        config.option.dist = "no"


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
