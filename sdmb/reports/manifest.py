"""results/manifest.json: what produced these tables, by content hash, version and commit.

Enough to tell, later, whether two tables.md came from the same datasets, checkpoints, runs and
code: the sha256 of every input file, the package versions, the git commit and whether the
working tree had uncommitted changes.
"""

from __future__ import annotations

import datetime as dt
import os
import subprocess
from collections.abc import Iterable
from importlib import metadata
from pathlib import Path

from sdmb.io import sha256_of

PACKAGES = ("torch", "numpy", "mujoco", "gymnasium", "gymnasium-robotics", "minari", "stable-baselines3",
            "snakemake", "dvc", "rliable", "pandas", "matplotlib", "sdmb-bench")


def package_versions(packages: Iterable[str] = PACKAGES) -> dict[str, str | None]:
    out = {}
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_state(repo: str | os.PathLike | None = None) -> dict[str, object]:
    """The commit of the code and whether its tree is dirty; read-only (no index refresh, no locks)."""
    repo = Path(repo) if repo else Path(__file__).resolve().parent
    env = {**os.environ, "GIT_OPTIONAL_LOCKS": "0"}

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, env=env, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def _file_entry(path: Path) -> dict[str, str] | None:
    return {"path": str(path), "sha256": sha256_of(path)} if path.exists() else None


def _checkpoint_entry(path: Path) -> dict[str, str | None] | None:
    """The file's sha256 and its weights' (sdmb.checkpoints.weights_digest; None where it cannot be read)."""
    from sdmb.checkpoints import weights_digest
    from sdmb.integrity import CorruptArtifact

    entry = _file_entry(path)
    if entry is None:
        return None
    try:
        weights = weights_digest(path)
    except CorruptArtifact:
        weights = None
    return {**entry, "weights_sha256": weights}


def build_manifest(
    report,
    data_root: str | os.PathLike,
    checkpoints_root: str | os.PathLike,
    outputs: Iterable[str | os.PathLike] = (),
    now: dt.datetime | None = None,
) -> dict:
    """The manifest of a report: datasets, checkpoints, runs and the outputs written beside it."""
    datasets = {}
    for task, info in report.datasets.items():
        folder = Path(data_root) / task
        entry = {"sha256": info.sha256, "source": info.source, "ids": info.ids, "recorded_in": info.origin}
        if task in report.plan.unavailable:
            entry["unavailable"] = report.plan.unavailable[task]
        entry["dataset_json"] = _file_entry(folder / "dataset.json")
        datasets[task] = entry
    runs = {}
    for r in report.records:
        checkpoint = Path(checkpoints_root) / r.task / r.method / f"seed{r.seed}" / "model.pt"
        runs[r.key] = {
            "status": "ok" if r.ok else ("unavailable" if r.unavailable else "missing"),
            "note": r.note,
            "metrics": _file_entry(r.metrics_path),
            "energy": _file_entry(r.energy_path),
            "checkpoint": _checkpoint_entry(checkpoint),
            "dataset_sha256": (r.metrics.get("dataset") or {}).get("sha256") if r.ok else None,
        }
    return {
        "profile": report.profile_name,
        "created": (now or dt.datetime.now(dt.timezone.utc)).isoformat(timespec="seconds"),
        "git": git_state(),
        "versions": package_versions(),
        "bootstrap": {"reps": report.bootstrap_reps, "seed": report.bootstrap_seed},
        "datasets": datasets,
        "runs": runs,
        "outputs": {str(p): sha256_of(p) for p in map(Path, outputs) if p.exists()},
    }
