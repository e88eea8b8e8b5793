"""results/manifest.json: what produced these tables, by content hash, version and commit.

Enough to tell, later, whether two tables.md came from the same datasets, checkpoints, runs and
code: the sha256 of every input file, the package versions, the git commit and whether the
working tree had uncommitted changes.

The frozen tree's manifest is part of the trust root (sdmb.core.integrity), so it never erases itself:
a record of a file this command cannot see (a fresh clone before `dvc pull`) is kept as it was,
and only a file this machine made (a receipt) may change its record; a file that differs from its
record without one keeps the record, with a warning. A manifest whose records did not change is
not rewritten, so a fresh clone's `sdmb tables` leaves it byte-identical.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import subprocess
from collections.abc import Iterable, Mapping
from importlib import metadata
from pathlib import Path

from sdmb.core.integrity import CorruptArtifact, made_here
from sdmb.core.io import read_json, sha256_of, write_json
from sdmb.core.layout import Paths
from sdmb.running.checkpoints import weights_digest

log = logging.getLogger(__name__)
BOOKKEEPING = ("created", "git")  # about the command that wrote the manifest, not about what it records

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


Outputs = Iterable[str | os.PathLike] | Mapping[str | os.PathLike, str | os.PathLike]


def update_manifest(paths: Paths, report, outputs: Outputs = (), into: str | os.PathLike | None = None) -> dict:
    """Write the report's manifest, keeping the records of the one in the tree (see the module's docstring).

    outputs: the files it records, or {path recorded: file holding its content} for a set written elsewhere
    before it lands (sdmb/core/staging.py); into: where to write it (default: the tree's manifest), only
    when its records changed."""
    previous = read_json(paths.manifest) if paths.manifest.exists() else {}
    manifest = build_manifest(report, paths, outputs, previous=previous)
    if _records(manifest) != _records(previous):
        write_json(into or paths.manifest, manifest)
    return manifest


def _content_files(outputs: Outputs) -> list[tuple[Path, Path]]:
    """(path recorded, file to hash) of each output."""
    pairs = outputs.items() if isinstance(outputs, Mapping) else ((p, p) for p in outputs)
    return [(Path(p), Path(f)) for p, f in pairs]


def _records(manifest: dict) -> dict:
    """What a manifest records, as it reads back from JSON."""
    return json.loads(json.dumps({k: v for k, v in manifest.items() if k not in BOOKKEEPING}))


def _file_entry(path: Path) -> dict[str, str] | None:
    return {"path": str(path), "sha256": sha256_of(path)} if path.exists() else None


def _checkpoint_entry(path: Path) -> dict[str, str | None] | None:
    """The file's sha256 and its weights' (sdmb.running.checkpoints.weights_digest; None where it cannot be read)."""
    entry = _file_entry(path)
    if entry is None:
        return None
    try:
        weights = weights_digest(path)
    except CorruptArtifact:
        weights = None
    return {**entry, "weights_sha256": weights}


def _kept(path: Path, previous: dict | None, entry_of) -> dict | None:
    """The record of `path`: `entry_of(path)` where the file may replace `previous`, else `previous` as it was."""
    if not path.exists():
        return previous
    if previous is None:
        return entry_of(path)
    sha256 = sha256_of(path)
    if sha256 == previous.get("sha256"):
        return previous
    if not made_here(sha256):
        log.warning("%s differs from its record in the manifest and was not made here: the record is kept", path)
        return previous
    return entry_of(path)


def build_manifest(
    report,
    paths: Paths,
    outputs: Outputs = (),
    now: dt.datetime | None = None,
    previous: dict | None = None,
) -> dict:
    """The manifest of a report: datasets, checkpoints, runs and the outputs written beside it.

    `previous`: the manifest this one replaces, whose records stand where no file here can change them.
    """
    previous = previous or {}
    datasets = {}
    for task, info in report.datasets.items():
        dataset_json = paths.dataset_info(task)
        before = previous.get("datasets", {}).get(task) or {}
        entry = {"sha256": info.sha256, "source": info.source, "ids": info.ids, "recorded_in": info.origin}
        if task in report.plan.unavailable:
            entry["unavailable"] = report.plan.unavailable[task]
        if not dataset_json.exists() and before:  # not here to read: what it recorded stands
            entry |= {key: before.get(key) for key in ("sha256", "recorded_in")}
        entry["dataset_json"] = _kept(dataset_json, before.get("dataset_json"), _file_entry)
        datasets[task] = entry
    runs = {}
    for r in report.records:
        checkpoint = paths.model(r.task, r.method, r.seed)
        before = previous.get("runs", {}).get(r.key) or {}
        runs[r.key] = {
            "status": "ok" if r.ok else ("unavailable" if r.unavailable else "missing"),
            "note": r.note,
            "metrics": _file_entry(r.metrics_path),
            "energy": _file_entry(r.energy_path),
            "checkpoint": _kept(checkpoint, before.get("checkpoint"), _checkpoint_entry),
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
        "outputs": {str(p): sha256_of(f) for p, f in _content_files(outputs) if f.exists()},
    }
