"""The smoke profile end to end, through real Snakemake and real DVC, in a scratch copy.

These are the README's main jobs on the tiny task: every stage runs for real (behaviour
policy, Minari dataset, training, rollouts, energy, tables), and a second invocation must
have nothing to do.
"""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WORKFLOW_FILES = ("Snakefile", "params.yaml", "paper/reported.csv")
PACKAGES = ("sdmb", "baselines")  # DVC stages depend on the sources

pytestmark = pytest.mark.slow


def _workspace(tmp_path: Path) -> Path:
    for name in WORKFLOW_FILES:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, tmp_path / name)
    for name in PACKAGES:
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def _run(cmd, cwd):
    result = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    assert result.returncode == 0, f"{' '.join(cmd)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def _check_tables(workdir: Path):
    tables = (workdir / "results/tables.md").read_text()
    assert "smoke" in tables
    for method in ("BC", "DT", "PSSA", "SDMB"):
        assert method in tables
    metrics = workdir / "results/runs/pendulum-medium/bc/seed0/metrics.json"
    assert metrics.exists()


@pytest.fixture(scope="module")
def snakemake_run(tmp_path_factory):
    workdir = _workspace(tmp_path_factory.mktemp("snakemake"))
    _run(["snakemake", "--cores", "2", "results/tables.md", "--config", "profile=smoke"], workdir)
    return workdir


def test_snakemake_smoke_builds_the_tables(snakemake_run):
    _check_tables(snakemake_run)


def test_second_snakemake_invocation_does_nothing(snakemake_run):
    result = _run(["snakemake", "--cores", "2", "-n", "results/tables.md", "--config", "profile=smoke"], snakemake_run)
    assert "Nothing to be done" in result.stdout + result.stderr


def test_dvc_repro_smoke_then_up_to_date(tmp_path):
    workdir = _workspace(tmp_path)
    _run(["git", "init", "-q"], workdir)
    _run(["dvc", "init", "-q"], workdir)
    _run(["dvc", "config", "core.analytics", "false"], workdir)
    _run(["sdmb", "--profile", "smoke", "dvc-yaml"], workdir)
    _run(["dvc", "repro"], workdir)
    _check_tables(workdir)
    status = _run(["dvc", "status"], workdir)
    assert "up to date" in status.stdout.lower()
