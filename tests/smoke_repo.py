"""A scratch git repository holding a smaller smoke pipeline (one method) run with `dvc repro` and committed,
and the bundle `sdmb artifacts export` makes of it: built once per test run and shared by every worker
(`shared_origin`; conftest.py's `smoke_origin` and `smoke_bundle` fixtures)."""

from __future__ import annotations

import fcntl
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


def shared_origin(base: Path) -> tuple[Path, Path]:
    """The frozen-smoke origin and its bundle under `base`, made by the first worker to ask; the others
    wait on a lock and reuse them. Tests copy or clone the origin before changing anything in it."""
    origin, bundle, done = base / "smoke-origin", base / "smoke-published" / "sdmb-smoke", base / "smoke-origin.done"
    with open(base / "smoke-origin.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if this worker dies
        if not done.exists():
            for stale in (origin, bundle.parent):
                shutil.rmtree(stale, ignore_errors=True)
            origin.mkdir()
            bundle.parent.mkdir()
            export_bundle(make_origin(origin, frozen=True), bundle)
            done.touch()
    return origin, bundle
