"""The smoke trees the suite shares: each is built once per test run, by the first xdist worker that
asks for it, and reused by every other (`built_once`; the session fixtures in conftest.py). A test
that changes a tree works in its own copy (`copied`).

- the README's smoke command run in a committed copy of the workflow (`build_smoke_clone`);
- the smoke profile made by `dvc repro`, as a user runs it (`build_dvc_smoke`);
- a smaller smoke pipeline (one method) as a scratch repository's frozen profile, run with `dvc repro`
  and committed, and the bundle `sdmb artifacts export` makes of it (`build_origin`).
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
WORKFLOW_FILES = ("Snakefile", "params.yaml", "paper/reported.csv", ".dvcignore")
PACKAGES = ("sdmb", "baselines")  # DVC stages depend on the sources
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
WORKSPACE_FILES = ("Snakefile", "params.yaml", ".gitignore", "paper/reported.csv")
WORKSPACE_TREES = (*PACKAGES, "results")  # and the frozen results, to keep intact
SMOKE = ["snakemake", "--cores", "2", "--config", "profile=smoke"]  # the README's smoke command


def run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """`run_in` with this checkout's package on PYTHONPATH, for the scratch repositories' `python -m sdmb.cli`."""
    return run_in(cmd, cwd, env=ENV)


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


def workspace(folder: Path) -> Path:
    """A copy of the workflow as a clone has it: its files, the package sources and the frozen results."""
    for name in WORKSPACE_FILES:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, folder / name)
    for name in WORKSPACE_TREES:
        shutil.copytree(ROOT / name, folder / name, ignore=shutil.ignore_patterns("__pycache__", "logs", "*.log"))
    return folder


def run_in(cmd, cwd, **kwargs) -> subprocess.CompletedProcess:
    """`cmd` in `cwd` with the environment a user has; its output in the failure message."""
    result = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, **kwargs)
    assert result.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def build_smoke_clone(folder: Path) -> None:
    """The workflow committed in git, then the README's smoke command run in it."""
    workspace(folder)
    for cmd in (["git", "init", "-q"], ["git", "add", "-A"],
                ["git", "-c", "user.name=ci", "-c", "user.email=ci@localhost", "commit", "-qm", "clone"], SMOKE):
        run_in(cmd, folder)


def build_dvc_smoke(folder: Path) -> None:
    """The workflow under git and DVC, then `sdmb --profile smoke dvc-yaml`, `dvc repro` (no thread setting of
    ours) and `git commit`, as the README's worked example has it: out/smoke/ stays git-ignored."""
    workspace(folder)
    for cmd in (["git", "init", "-q"], ["git", "config", "user.email", "ci@example.org"], ["git", "config", "user.name", "CI"],
                ["dvc", "init", "-q"], ["dvc", "config", "core.analytics", "false"],
                ["sdmb", "--profile", "smoke", "dvc-yaml"], ["dvc", "repro"], ["git", "add", "-A"],
                ["git", "commit", "-qm", "smoke made by dvc repro"]):
        run_in(cmd, folder)


def build_origin(folder: Path) -> None:
    export_bundle(make_origin(folder / "repo", frozen=True), folder / "published" / "sdmb-smoke")


def built_once(base: Path, name: str, build: Callable[[Path], object]) -> Path:
    """`base/name`, made by `build` in the first worker to ask; the others wait on a lock and reuse it.
    Trees are shared read-only: a test that changes one works in a copy of it."""
    folder, done = base / name, base / f"{name}.done"
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if this worker dies
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


def copied(tree: Path, dest: Path) -> Path:
    """A copy of a shared tree, modification times kept, to change freely."""
    shutil.copytree(tree, dest, symlinks=True)
    return dest


def assert_same_runs(tree: Path, other: Path, expected: int = 5) -> None:
    """One pipeline, one result: every smoke run of `tree` has the weights and scores of `other`'s."""
    from sdmb.running.checkpoints import weights_digest

    runs = sorted((tree / "out/smoke/results/runs").glob("*/*/seed*/metrics.json"))
    assert len(runs) == expected
    for metrics in runs:
        run = metrics.parent.relative_to(tree / "out/smoke/results/runs")
        model = Path("out/smoke/checkpoints") / run / "model.pt"
        assert weights_digest(tree / model) == weights_digest(other / model), run
        made = [json.loads((t / "out/smoke/results/runs" / run / "metrics.json").read_text()) for t in (tree, other)]
        assert (made[0]["last"], made[0]["best"]) == (made[1]["last"], made[1]["best"]), run
