"""One torch thread per test process: with two threads, any other load on a 2-core machine
slows PyTorch by 10-40x (measured), and these tests are small.

The suite runs one test file per worker process (pytest-xdist, `-n auto --dist loadfile` in
pyproject.toml: a file's module fixtures are built once). Benchmarks time one process alone, so
`--benchmark-enable` runs without workers (pytest-benchmark would otherwise disable itself).
"""

import pytest
import torch

from smoke_repo import shared_origin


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


@pytest.fixture(scope="session")
def _smoke_origin_and_bundle(tmp_path_factory):
    # every xdist worker's base temp lies in one folder (xdist's documented way to share a fixture)
    return shared_origin(tmp_path_factory.getbasetemp().parent)


@pytest.fixture(scope="session")
def smoke_origin(_smoke_origin_and_bundle):
    """A committed git + DVC repository whose frozen profile is a smaller smoke (one method), run with `dvc repro`."""
    return _smoke_origin_and_bundle[0]


@pytest.fixture(scope="session")
def smoke_bundle(_smoke_origin_and_bundle):
    """`sdmb artifacts export --tar` of `smoke_origin`: the folder, and its .tar.gz beside it."""
    return _smoke_origin_and_bundle[1]
