"""Is this artifact the one its job asks for? A checkpoint, dataset or behaviour policy checked
against the job before it is used.

A hash proves a file is intact, not that it is the right file: DT's model.pt copied into
`bc/seed0`, seed 1's into `seed0`, or the medium-replay dataset moved in as `medium` all pass
their hash checks. Each artifact records what it is (a checkpoint its method, task, seed and
the digest of the settings that trained it; dataset.json its task; a behaviour policy's
training.json its domain), and the stage that reads it compares that record with its own job.
A checkpoint's normalisation is checked here too: a NaN in it would reach every observation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sdmb.core.errors import UserError
from sdmb.core.io import read_json
from sdmb.core.layout import BEHAVIOUR_RECORD
from sdmb.pipeline.config import settings_digest

SETTINGS_DIGEST = "training_settings_digest"  # the checkpoint meta key


class WrongArtifact(UserError):
    """An intact artifact that is not the one the job asks for."""


def checkpoint_meta(training_settings: dict) -> dict:
    """What stage_train adds to a checkpoint's meta so a later job can tell it was trained under its settings."""
    return {SETTINGS_DIGEST: settings_digest(training_settings)}


def check_checkpoint(path: Path, payload: dict, method: str, task: str, seed: int, training_settings: dict,
                     remake: str) -> None:
    """Refuse a checkpoint of another method, task, seed or training settings than the job's.

    Checkpoints made before the settings digest was recorded (quick's committed tree's, whose meta
    holds task, seed, profile, settings, dataset and device) are accepted when method, task and seed
    match: nothing else in them can be compared with params.yaml as it stands.
    """
    meta = payload.get("meta", {})
    held = (payload.get("method"), meta.get("task"), meta.get("seed"))
    if held != (method, task, seed):
        raise WrongArtifact(f"{path} holds a {held[0]} model of {held[1]} seed {held[2]}, not {method} of {task} "
                            f"seed {seed}: remake it with `{remake}`.")
    recorded, expected = meta.get(SETTINGS_DIGEST), settings_digest(training_settings)
    if recorded is not None and recorded != expected:
        raise WrongArtifact(f"{path} was trained under other settings than params.yaml gives {method} now (settings "
                            f"digest {recorded}, not {expected}): remake it with `{remake}`.")
    _check_finite_normalization(path, payload.get("normalization", {}), remake)


def _check_finite_normalization(path: Path, normalization: dict, remake: str) -> None:
    """A NaN in the stored statistics would turn every observation or action it touches into NaN."""
    for name, values in normalization.items():
        if not np.isfinite(np.asarray(values, dtype=np.float64)).all():
            raise WrongArtifact(f"{path} holds non-finite values in its normalisation ({name}): remake it with `{remake}`.")


def check_dataset(folder: Path, info: dict, task: str, remake: str) -> None:
    """Refuse a dataset.json of another task (a record from before dataset.json named its task is accepted)."""
    held = info.get("task", task)
    if held != task:
        raise WrongArtifact(f"{Path(folder) / 'dataset.json'} holds the dataset of task {held}, not {task}: "
                            f"delete {folder} and remake it with `{remake}`.")


def check_behaviour(home: Path, domain: str, remake: str) -> None:
    """Refuse a behaviour policy folder trained for another domain (nothing to check until one exists)."""
    record = Path(home) / BEHAVIOUR_RECORD
    if not record.exists():
        return
    held = read_json(record).get("domain", domain)
    if held != domain:
        raise WrongArtifact(f"{record} holds the behaviour policy of domain {held}, not {domain}: "
                            f"delete {home} and remake it with `{remake}`.")
