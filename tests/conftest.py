"""One torch thread per test process: with two threads, any other load on a 2-core machine
slows PyTorch by 10-40x (measured), and these tests are small.

The suite runs one test file per worker process (pytest-xdist, `-n auto --dist loadfile` in
pyproject.toml: a file's module fixtures are built once). Benchmarks time one process alone, so
`--benchmark-enable` runs without workers (pytest-benchmark would otherwise disable itself).
"""

import os

import pytest
import torch

from smoke_repo import build_dvc_smoke, build_origin, build_smoke_clone, built_once


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    if config.getoption("benchmark_enable", False) and config.pluginmanager.hasplugin("xdist"):
        config.option.numprocesses = 0
        config.option.dist = "no"


# The longest files, slowest first (docs/TEST_TIMES.md: Slurm ~770 s, most of it waiting on apt and Slurm's status
# checks, and paper-mini ~550 s). With `--no-loadscope-reorder` (pyproject.toml) xdist hands files out in this
# order, so each worker starts on one and the short files fill in around them; by default it would start with the
# files holding the most tests and leave these single long files for last, one worker idle while the other
# finishes them. Slurm goes first: it builds the shared smoke tree while its apt install waits on the network,
# and the file xdist queues behind it (test_resume.py, one test that needs that tree) can wait.
SLOWEST_FIRST = ("test_slurm.py", "test_paper_mini.py", "test_resume.py", "test_pipeline.py", "test_kill.py",
                 "test_dvc_after_snakemake.py", "test_report_atomicity.py", "test_dvc_plots_offline.py", "test_escapes.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def shared_trees(tmp_path_factory):
    """Where the shared smoke trees live: this run's base temp, whose folder holds every xdist worker's."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # never a folder earlier runs used


@pytest.fixture(scope="session")
def smoke_made_by_snakemake(shared_trees):
    """A committed copy of the workflow and the frozen results, in which the README's smoke command has run."""
    return built_once(shared_trees, "smoke-snakemake", build_smoke_clone)


@pytest.fixture(scope="session")
def smoke_made_by_dvc(shared_trees):
    """The workflow in which `sdmb --profile smoke dvc-yaml` and `dvc repro` have run, as a user runs them."""
    return built_once(shared_trees, "smoke-dvc", build_dvc_smoke)


@pytest.fixture(scope="session")
def smoke_origin(shared_trees):
    """A committed git + DVC repository whose frozen profile is a smaller smoke (one method), run with `dvc repro`."""
    return built_once(shared_trees, "smoke-origin", build_origin) / "repo"


@pytest.fixture(scope="session")
def smoke_bundle(smoke_origin):
    """`sdmb artifacts export --tar` of `smoke_origin`: the folder, and its .tar.gz beside it."""
    return smoke_origin.parent / "published" / "sdmb-smoke"
