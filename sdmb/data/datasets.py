"""A task's Minari datasets on disk: recording, hashing, verifying and loading them.

Each task's data lives in `data/<task>/`, a Minari datasets folder (it is
MINARI_DATASETS_PATH while Minari runs) holding one or more Minari datasets plus
`dataset.json`, written last, which records where the data came from, its hash, its size and
the reference returns of the normalised score. Whatever the source (sdmb/data/sources.py: a local
copy, D4RL's files, Minari's published datasets, local generation), loading is the same
`minari.load_dataset` path.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import importlib.util
import logging
import os
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator
from urllib.parse import urlparse

import minari
import numpy as np

from sdmb.core.errors import UserError
from sdmb.core.integrity import (CorruptArtifact, file_hash, held_by_git, made_here, manifest_dataset_sha256, not_frozen, note_made,
                                 note_made_hash, restore_hint)
from sdmb.core.io import atomic_path, hashes_of, read_json, sha256_of, write_json
from sdmb.core.layout import DATASET_INFO
from sdmb.data.tasks import Task, get_task

log = logging.getLogger(__name__)


@dataclass
class LoadedDataset:
    """A task's episodes as numpy arrays, ready for the trainers."""

    trajectories: list[dict[str, np.ndarray]]  # observations [L, S], actions [L, A], rewards, terminations, truncations [L]
    info: dict[str, Any]  # the dataset.json record
    observation_low: np.ndarray
    observation_high: np.ndarray
    action_low: np.ndarray
    action_high: np.ndarray

    @property
    def observation_dim(self) -> int:
        return int(self.observation_low.shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.action_low.shape[0])

    @property
    def num_steps(self) -> int:
        return sum(len(t["rewards"]) for t in self.trajectories)

    @property
    def reference(self) -> tuple[float, float]:
        low, high = self.info["reference"]
        return float(low), float(high)


def task_dir(task: Task | str, data_root: Path) -> Path:
    """`data_root/<task>`; a `data_root` that is already the task's own folder is taken as it is."""
    data_root = Path(data_root)
    name = as_task(task).name
    return data_root if data_root.name == name else data_root / name


@contextlib.contextmanager
def minari_root(path: Path, offline: bool = False) -> Iterator[Path]:
    """Point Minari at `path` (MINARI_DATASETS_PATH) for the block; optionally force Hugging Face offline.

    Minari reads the variable at call time (and DataCollector in its constructor), so every
    Minari call that reads or writes a task's data must run inside this block.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    overrides = {"MINARI_DATASETS_PATH": str(path.resolve())}
    if offline:
        overrides["HF_HUB_OFFLINE"] = "1"
    saved = {key: os.environ.get(key) for key in overrides}
    os.environ.update(overrides)
    try:
        yield path
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def dataset_hash(folder: Path, minari_ids: list[str]) -> str:
    """One content hash over the task's Minari datasets (their ids, file names and bytes)."""
    return _combined_hash({i: sha256_of(Path(folder) / i) for i in minari_ids})


def verify_dataset(folder: Path, info: dict[str, Any], restore: str) -> None:
    """Raise CorruptArtifact naming the first file of `folder` that git's record or dataset.json contradicts.

    Git first (sdmb.core.integrity): dvc.lock's md5 per file, the tree manifest's sha256 over the task's
    data; data it vouches for need no more. Else dataset.json's sha256 per Minari dataset (over its
    file names and bytes) and, since this check exists, per file. One read of each file checks all.
    """
    info_path = Path(folder) / DATASET_INFO
    read = {dataset_id: _read_part(Path(folder) / dataset_id, restore) for dataset_id in info["ids"]}
    if _held_by_manifest(folder, read, restore):
        return
    parts = {part["id"]: part for part in info.get("parts", [])}
    for dataset_id, (digest, files) in read.items():
        path = Path(folder) / dataset_id
        part = parts.get(dataset_id, {"sha256": info["sha256"] if len(info["ids"]) == 1 else None})
        for name, recorded in part.get("files", {}).items():
            if files.get(name) != recorded:
                problem = "is missing although" if name not in files else "does not match the sha256 recorded in"
                raise CorruptArtifact(f"{path / name} {problem} {info_path} (corrupted or truncated): {restore}.")
        if digest != part["sha256"]:
            raise CorruptArtifact(f"{path} does not match the sha256 recorded in {info_path} (corrupted, truncated or "
                                  f"changed files): {restore}.")
    if parts and _combined_hash({i: parts[i]["sha256"] for i in info["ids"]}) != info["sha256"]:
        raise CorruptArtifact(f"{info_path} is inconsistent (its parts do not make its sha256): {restore}.")


def _read_part(path: Path, restore: str) -> tuple[str | None, dict[str, str]]:
    """hashes_of one Minari dataset, each file checked against dvc.lock's md5 where it records one."""
    digest, files = hashes_of(path) if path.is_dir() else (None, {})
    for name, sha256 in files.items():
        held_by_git(path / name, sha256, restore)
    return digest, files


def _held_by_manifest(folder: Path, read: dict[str, tuple[str | None, dict[str, str]]], restore: str) -> bool:
    """Whether the tree's manifest records these data and they match; CorruptArtifact where they do not
    and this machine did not make every file."""
    record = manifest_dataset_sha256(folder)
    if record is None or any(digest is None for digest, _ in read.values()):
        return False
    if _combined_hash({i: digest for i, (digest, _) in read.items()}) == record.digest:
        return True
    if all(made_here(sha256) for _, files in read.values() for sha256 in files.values()):
        return False
    raise not_frozen(Path(folder), record.where, restore)


def _combined_hash(part_hashes: dict[str, str]) -> str:
    return hashlib.sha256("".join(f"{i}:{h}\n" for i, h in part_hashes.items()).encode()).hexdigest()


def record_dataset(
    task: Task | str,
    folder: Path,
    minari_ids: list[str],
    source: str,
    reference: tuple[float, float] | None = None,
    generation: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Describe the Minari datasets in `folder` and write `dataset.json` (last, atomically).

    `extra` adds fields to the record (a noisy dataset's parent and noise spec, sdmb/data/noise.py).

    `reference` is needed only when the task has no D4RL reference returns; it is then the
    dataset's own (random-policy mean return, best behaviour-policy return).
    """
    task = as_task(task)
    if task.reference is not None:
        reference, reference_source = task.reference, "d4rl"
    elif reference is not None:
        reference_source = "dataset"
    else:
        raise ValueError(f"task {task.name} has no D4RL reference returns: pass the dataset's own")
    parts, returns, lengths = [], [], []
    near, components = 0, 0  # action components at a bound, of all of them
    with minari_root(folder):
        for dataset_id in minari_ids:
            data = minari.load_dataset(dataset_id)
            digest, files = hashes_of(Path(folder) / dataset_id)
            parts.append({"id": dataset_id, "sha256": digest, "episodes": data.total_episodes, "steps": data.total_steps,
                          "files": files})
            bounds = _bounds(data.action_space)
            for episode in data.iterate_episodes():
                returns.append(float(np.sum(episode.rewards)))
                lengths.append(len(episode.rewards))
                if bounds is not None:
                    at_bound = _at_bounds(np.asarray(episode.actions), *bounds)
                    near, components = near + int(at_bound.sum()), components + at_bound.size
    reference = (float(reference[0]), float(reference[1]))
    info = {
        "task": task.name,
        "source": source,
        "ids": list(minari_ids),
        "sha256": _combined_hash({p["id"]: p["sha256"] for p in parts}),
        "episodes": sum(p["episodes"] for p in parts),
        "steps": sum(p["steps"] for p in parts),
        "reference": list(reference),
        "reference_source": reference_source,
        "returns": return_statistics(task, returns, reference),
        "lengths": dict(zip(("q25", "median", "q75"), (float(q) for q in np.percentile(lengths, [25, 50, 75])))),
        # action components within 0.1% of the range from a bound: clipped Gaussian actions pile up there
        # (point masses); tanh-squashed ones, as D4RL's SAC took them, almost never reach it
        "action_bound_fraction": near / components if components else None,
        "d4rl": None if task.d4rl is None else task.d4rl.as_dict(reference),
        "parts": parts,
        "generation": generation,
        "versions": {name: importlib.metadata.version(name) for name in ("minari", "gymnasium", "mujoco")},
        **(extra or {}),
    }
    write_json(Path(folder) / DATASET_INFO, info)
    if source != "local":  # sdmb made or downloaded these bytes (a "local" folder came from elsewhere): receipts
        note_made_hash(*(sha256 for part in parts for sha256 in part["files"].values()))
        note_made(Path(folder) / DATASET_INFO)
    return info


BOUND_TOLERANCE = 1e-3  # of the action range: "at a bound" in dataset.json's action_bound_fraction


def _bounds(space: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(low, high) of a box action space; None for a discrete or unbounded one, which has no bounds to pile up at."""
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None or not np.all(np.isfinite(low)) or not np.all(np.isfinite(high)):
        return None
    return low, high


def _at_bounds(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Which action components lie within BOUND_TOLERANCE of the range from a bound."""
    margin = BOUND_TOLERANCE * (high - low)
    return (actions <= low + margin) | (actions >= high - margin)


def return_statistics(task: Task, returns: list[float], reference: tuple[float, float]) -> dict[str, Any]:
    """The episode returns of a dataset, raw and normalised: what a policy that imitates it would score."""
    raw = np.asarray(returns, dtype=float)
    normalized = np.array([task.normalized_score(r, reference) for r in raw])
    return {
        "mean": float(raw.mean()),
        "std": float(raw.std()),
        "min": float(raw.min()),
        "max": float(raw.max()),
        "normalized_mean": float(normalized.mean()),
        "normalized_std": float(normalized.std()),
        "episodes": int(raw.size),
    }


def load_dataset(task: Task | str, data_root: Path, remake: str | None = None) -> LoadedDataset:
    """Load every episode of the task's Minari datasets, in the order dataset.json lists them.

    medium-expert lists medium then expert, so its episodes are the two concatenated, as in D4RL.
    The files are first checked against dataset.json's sha256 (one read of each file), so a
    corrupted or truncated copy stops here, naming the file, before h5py parses it; `remake`
    is the command that makes the dataset again, for the message.
    """
    task = as_task(task)
    folder = task_dir(task, data_root)
    info_path = folder / DATASET_INFO
    remake = remake or f"sdmb dataset {task.name}"
    if not info_path.exists():
        raise UserError(
            f"the dataset of task '{task.name}' is missing ({info_path} does not exist): make it with `{remake}`."
        )
    restore = restore_hint(remake, folder)
    held_by_git(info_path, file_hash(info_path), restore)
    info = read_json(info_path)
    verify_dataset(folder, info, restore)
    trajectories: list[dict[str, np.ndarray]] = []
    spaces = []
    with minari_root(folder):
        for dataset_id in info["ids"]:
            try:
                data = minari.load_dataset(dataset_id)
            except (FileNotFoundError, ValueError) as error:
                raise UserError(f"the dataset of task '{task.name}' is incomplete ({error}): {restore}.") from error
            spaces.append((data.observation_space, data.action_space))
            trajectories.extend(_episode_arrays(episode) for episode in data.iterate_episodes())
    _refuse_non_finite(task, folder, info, trajectories, remake)
    observation_space, action_space = spaces[0]
    if any(s != spaces[0] for s in spaces[1:]):
        raise ValueError(f"the Minari datasets of {task.name} have different spaces: {spaces}")
    return LoadedDataset(
        trajectories=trajectories,
        info=info,
        observation_low=np.asarray(observation_space.low),
        observation_high=np.asarray(observation_space.high),
        action_low=np.asarray(action_space.low),
        action_high=np.asarray(action_space.high),
    )


FINITE_KEYS = ("observations", "actions", "rewards")


def _refuse_non_finite(task: Task, folder: Path, info: dict[str, Any], trajectories: list[dict[str, np.ndarray]], remake: str) -> None:
    """Refuse data holding NaN or inf, whatever their source: one NaN reward makes every score NaN, silently."""
    reference = info.get("reference")
    if not (isinstance(reference, list) and len(reference) == 2 and all(isinstance(r, (int, float)) and np.isfinite(r) for r in reference)):
        raise UserError(f"the dataset of task '{task.name}' ({folder}) records the reference returns {reference}, not two finite "
                        f"numbers: remake it from finite data with `{remake}`.")
    for number, trajectory in enumerate(trajectories):
        for key in FINITE_KEYS:
            finite = np.isfinite(trajectory[key])
            if not finite.all():
                step = int(np.flatnonzero(~finite.reshape(len(finite), -1).all(axis=1))[0])
                raise UserError(f"the dataset of task '{task.name}' ({folder}) holds NaN or inf in its '{key}' (episode {number}, "
                                f"step {step}): remake it from finite data with `{remake}`.")


def _episode_arrays(episode: minari.EpisodeData) -> dict[str, np.ndarray]:
    # Minari stores L + 1 observations (the last next-observation); the trainers want one per action.
    return {
        "observations": np.asarray(episode.observations)[:-1],
        "actions": np.asarray(episode.actions),
        "rewards": np.asarray(episode.rewards),
        "terminations": np.asarray(episode.terminations),
        "truncations": np.asarray(episode.truncations),
    }


def as_task(task: Task | str) -> Task:
    return task if isinstance(task, Task) else get_task(task)
