"""A scratch git repository holding a smaller smoke pipeline (one method) run with `dvc repro` and committed,
and the bundle `sdmb artifacts export` makes of it: each artifact test file builds one (module fixtures)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
WORKFLOW_FILES = ("Snakefile", "params.yaml", "paper/reported.csv", ".dvcignore")
PACKAGES = ("sdmb", "baselines")  # DVC stages depend on the sources
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "SDMB_THREADS": "1"}


def run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=ENV)
    assert result.returncode == 0, f"{' '.join(cmd)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def sdmb(*args: str) -> list[str]:
    return [sys.executable, "-m", "sdmb.cli", "--profile", "smoke", *args]


def make_origin(repo: Path, frozen: bool = False) -> Path:
    """`repo` as a committed git + DVC repository of the smoke pipeline; with `frozen`, smoke is the frozen
    profile (the repository root's tree, under the committed .gitignore), as quick is in this repository."""
    for name in WORKFLOW_FILES + ((".gitignore",) if frozen else ()):
        (repo / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, repo / name)
    for name in PACKAGES:
        shutil.copytree(ROOT / name, repo / name, ignore=shutil.ignore_patterns("__pycache__"))
    params = yaml.safe_load((repo / "params.yaml").read_text())
    smoke = params["profiles"]["smoke"]
    smoke["methods"] = ["bc"]
    smoke["generation"] = {"domains": {"pendulum": {"total_timesteps": 2048, "eval_every": 1024, "eval_episodes": 2,
                                                    "dataset_steps": 1000, "random_episodes": 2}}}
    smoke["train"] = {"steps": 100, "eval_every": 50, "eval_episodes": 1, "log_every": 50}
    if frozen:
        params["paths"]["frozen_profile"] = "smoke"
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    for cmd in (["git", "init", "-q"], ["git", "config", "user.email", "ci@example.org"], ["git", "config", "user.name", "CI"],
                ["dvc", "init", "-q"], ["dvc", "config", "core.analytics", "false"], sdmb("dvc-yaml"), ["dvc", "repro", "-q"],
                ["git", "add", "-A"], ["git", "commit", "-qm", "smoke results"]):
        run(cmd, repo)
    return repo


def export_bundle(origin: Path, dest: Path) -> Path:
    """`sdmb artifacts export --tar dest` in `origin`: the folder `dest` and `dest`.tar.gz beside it."""
    printed = run(sdmb("artifacts", "export", "--tar", str(dest)), origin).stdout
    assert "objects" in printed and "README.md" in printed
    return dest
