"""Checking an artifact against the hash git holds for it, then against the record beside it.

The trust root is what git holds: `dvc.lock` (a file output's md5 directly, a file inside a folder
output through the folder's `.dir` listing in the DVC cache, itself checked against its md5 name)
and the tree's `results/manifest.json` (the sha256 of every checkpoint, dataset and `dataset.json`
it was built from). The record written beside a file (`dataset.json`, `history.json`,
`training.json`) travels with the file through a remote, so whoever can replace the file can
rewrite it: it is a convenience that catches flipped bytes and truncated copies, not a defence.

The rule: where git records an artifact, the file must match git's record, unless this machine
made the file itself. Every sdmb job that writes an artifact leaves a receipt, the file's sha256
under `.sdmb/made/` of the working directory (the repository root, where Snakemake and DVC run
jobs; git-ignored and outside every artifact folder, so neither `git clone`, `dvc pull` nor a
copied bundle brings one). A job that remakes an artifact in the frozen tree (a changed
hyperparameter, a CPU whose bf16 differs) therefore writes a file that differs from git's record
and that the next stage still accepts, checked against the record beside it; a pulled, copied or
tampered file has no receipt and is held to git's record. Where git records nothing (every
profile but the frozen one before its first `sdmb tables`), the record beside the file decides.

Why receipts, not "git's record holds while the settings are the frozen ones": settings do not
pin the bytes (`bf16: auto`, `device: auto` resolve per machine), so a settings rule either
refuses a legitimate remake or stops holding pulled files to git wherever the machine resolves
differently. What receipts do not protect against: someone who can write into the working tree
(they can write a receipt, or edit dvc.lock and the code); an artifact git does not record.
A mismatch says how to get the frozen file (a verified `dvc pull`) or how to remake it after
deleting the bad copy, never a command that would open the bad file.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import yaml

from sdmb.core.errors import UserError
from sdmb.core.layout import DATASET_INFO, Paths

DVC_LOCK = Path("dvc.lock")
DVC_CACHE = Path(".dvc/cache/files/md5")
RECEIPTS = Path(".sdmb/made")
VERIFIED_PULL = "`dvc remote modify bundle verify true && dvc pull` from the published bundle (docs/ARTIFACTS.md)"


class CorruptArtifact(UserError):
    """A file does not match the hash recorded for it."""


class Record(NamedTuple):
    """A hash of a file and where it is written down."""

    digest: str | None
    where: str
    algorithm: str = "sha256"


def file_hash(path: str | os.PathLike, algorithm: str = "sha256") -> str:
    digest = hashlib.new(algorithm)
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def verify_artifact(path: Path, local: Record, restore: str) -> None:
    """Check `path` against git's record (unless this machine made it), else against `local`, the record beside it
    (`local.digest` None: it records no hash, and git's record is the only one, receipt or not).

    `restore` says how to get a good copy; it must not name a command that opens this file.
    """
    path = Path(path)
    if not path.is_file():
        raise CorruptArtifact(f"{path} is missing: {restore}.")
    sha256 = file_hash(path)
    if held_by_git(path, sha256, restore, receipts=local.digest is not None):
        return
    if local.digest is None:
        raise CorruptArtifact(f"{path} has no recorded hash (neither {local.where} nor git records it), so it was not "
                              f"read: {restore}.")
    if sha256 != local.digest:
        raise CorruptArtifact(f"{path} does not match the sha256 recorded in {local.where} (corrupted or truncated): {restore}.")


def held_by_git(path: Path, sha256: str, restore: str, receipts: bool = True) -> bool:
    """True when git records `path` and the file matches; False when git records nothing or this machine
    made the file (the record beside it decides then; `receipts=False` where there is none beside it);
    CorruptArtifact when git's record says otherwise."""
    held = git_records(path)
    if not held or (receipts and made_here(sha256)):
        return False
    for record in held:
        if (sha256 if record.algorithm == "sha256" else file_hash(path, record.algorithm)) != record.digest:
            raise not_frozen(path, record.where, restore)
    return True


def not_frozen(path: Path, where: str, restore: str) -> CorruptArtifact:
    return CorruptArtifact(f"{path} is not the file that {where} in git records (tampered with, corrupted or replaced), "
                           f"and this machine did not make it: {restore}.")


def restore_hint(remake: str | None, folder: str | os.PathLike | None = None) -> str:
    """How to get a good copy: a verified `dvc pull`, or deleting the bad copy and remaking it with `remake`.

    The bad copy is deleted first so that the remaking command never opens it.
    """
    fix = f"get the recorded one with {VERIFIED_PULL}"
    if not remake:
        return fix
    return f"{fix}, or delete {folder} and remake it with `{remake}`" if folder else f"{fix}, or remake it with `{remake}`"


# ------------------------------------------------------------------------------------- receipts
def note_made(*paths: str | os.PathLike) -> None:
    """Leave a receipt for each file this machine just wrote: its sha256 under `.sdmb/made/`."""
    note_made_hash(*(file_hash(path) for path in paths))


def note_made_hash(*sha256s: str) -> None:
    """note_made for files whose sha256 the writer has already computed."""
    RECEIPTS.mkdir(parents=True, exist_ok=True)
    for sha256 in sha256s:
        (RECEIPTS / sha256).touch()


def made_here(sha256: str) -> bool:
    """Whether an sdmb job on this machine wrote a file with this sha256."""
    return (RECEIPTS / sha256).is_file()


# -------------------------------------------------------------------------------- git's records
def git_records(path: str | os.PathLike) -> list[Record]:
    """What git holds about the file `path`: its md5 in dvc.lock and its sha256 in its tree's manifest."""
    records = []
    if md5 := locked_md5(path):
        records.append(Record(md5, str(DVC_LOCK), "md5"))
    manifest = tree_manifest(path)
    if manifest and (sha256 := manifest_file_records(str(manifest)).get(_relative(path))):
        records.append(Record(sha256, str(manifest)))
    return records


def tree_manifest(path: str | os.PathLike) -> Path | None:
    """The manifest of the tree `path` lies in: the nearest `results/manifest.json` above it."""
    manifests = (Paths(folder).manifest for folder in Path(_relative(path)).parents)
    return next((manifest for manifest in manifests if manifest.is_file()), None)


def manifest_file_records(manifest: str) -> dict[str, str]:
    """relpath -> sha256 of every checkpoint and dataset.json the manifest records."""
    data = _read_manifest(manifest, os.stat(manifest).st_mtime_ns)
    entries = [run.get("checkpoint") for run in data.get("runs", {}).values()]
    entries += [dataset.get("dataset_json") for dataset in data.get("datasets", {}).values()]
    return {_relative(e["path"]): e["sha256"] for e in entries if e and e.get("sha256")}


def manifest_dataset_sha256(folder: str | os.PathLike) -> Record | None:
    """The sha256 over a task's Minari datasets (`dataset_hash`) that its tree's manifest records."""
    manifest = tree_manifest(Path(folder) / DATASET_INFO)
    if manifest is None:
        return None
    entry = _read_manifest(str(manifest), os.stat(manifest).st_mtime_ns).get("datasets", {}).get(Path(folder).name) or {}
    return Record(entry["sha256"], str(manifest)) if entry.get("sha256") else None


@lru_cache(maxsize=8)
def _read_manifest(manifest: str, mtime_ns: int) -> dict:
    return json.loads(Path(manifest).read_text())


def locked_md5(path: str | os.PathLike, lock: Path = DVC_LOCK, cache: Path = DVC_CACHE) -> str | None:
    """The md5 that dvc.lock (through the DVC cache for folder outputs) records for `path`, or None."""
    path = _relative(path)
    try:  # keyed by where and when: a process that changes directory, or a rewritten dvc.lock, reads the right one
        outs = _locked_outs(str(Path(lock).resolve()), os.stat(lock).st_mtime_ns)
    except FileNotFoundError:
        return None
    for out, md5 in outs.items():
        if out == path:
            return None if md5.endswith(".dir") else md5
        if path.startswith(out + "/") and md5.endswith(".dir"):
            return _dir_listing(md5, cache).get(path[len(out) + 1:])
    return None


def _relative(path: str | os.PathLike) -> str:
    return Path(os.path.relpath(Path(path).resolve(), Path.cwd())).as_posix()


@lru_cache(maxsize=4)
def _locked_outs(lock: str, mtime_ns: int) -> dict[str, str]:
    stages = (yaml.load(Path(lock).read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader)) or {}).get("stages", {})
    return {out["path"]: out["md5"] for stage in stages.values() for out in stage.get("outs", []) if "md5" in out}


def _dir_listing(md5: str, cache: Path) -> dict[str, str]:
    """relpath -> md5 of a folder output, from its `.dir` object, if the cache holds an intact one."""
    listing = Path(cache) / md5[:2] / md5[2:]
    if not listing.is_file() or file_hash(listing, "md5") != md5.removesuffix(".dir"):
        return {}
    return {entry["relpath"]: entry["md5"] for entry in json.loads(listing.read_text())}


def not_plain_data(path: Path, kind: str, error: pickle.UnpicklingError, restore: str) -> CorruptArtifact:
    """The refusal of a pickle that `torch.load(weights_only=True)` stopped, naming what it asked for."""
    found = re.search(r"Unsupported global: GLOBAL (\S+)", str(error))
    asks = f"`{found.group(1)}`" if found else "objects beyond tensors and plain data"
    return CorruptArtifact(f"{path} is not a plain-data {kind} (its pickle asks for {asks}, which could run code), so it "
                           f"was not loaded: {restore}.")
