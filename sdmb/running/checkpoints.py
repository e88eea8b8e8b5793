"""model.pt: everything needed to evaluate a policy later (weights, config, normalisation).

A checkpoint is plain data (tensors, dicts, lists, strings, numbers) and is read with
`torch.load(weights_only=True)`, which refuses any pickle that asks to build other objects
or call functions: a checkpoint from a public remote cannot run code. Its sha256 is recorded
in the run's history.json and checked before it is read.
"""

from __future__ import annotations

import errno
import hashlib
import os
import pickle
from dataclasses import asdict
from pathlib import Path

import torch

from sdmb.core.errors import UserError
from sdmb.core.integrity import (CorruptArtifact, Record, file_hash, held_by_git, not_plain_data, note_made, note_made_hash,
                                 restore_hint, verify_artifact)
from sdmb.core.io import atomic_path, read_json, write_json
from sdmb.core.layout import HISTORY, MODEL
from sdmb.models.methods import Dims, PolicyModel, build_config, get_method
from sdmb.running.trajectories import Normalization

WRITE_FAILURES = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO)  # a full disk or quota, a too-large file
TORCH_WRITE_FAILURES = ("file write failed", "PytorchStreamWriter failed", "unexpected pos")  # torch's words for them


def save_checkpoint(path: Path, method: str, model: PolicyModel, model_config, dims: Dims,
                    normalization: Normalization, meta: dict) -> str:
    """Write model.pt atomically; return its sha256 (the run records it in history.json)."""
    payload = {
        "method": method,
        "model_config": asdict(model_config),
        "dims": asdict(dims),
        "normalization": normalization.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": meta,
    }
    digest = save_plain(payload, path)
    note_made_hash(digest)  # made here: later stages accept it even where it differs from git's record
    return digest


def save_plain(payload: dict, path: Path) -> str:
    """torch.save to `path` atomically; return its sha256. A write that fails (a full disk: torch's
    RuntimeError or an OSError) is one UserError, and atomic_path leaves no partial file behind."""
    try:
        with atomic_path(path) as tmp:
            torch.save(payload, tmp)
            return file_hash(tmp)
    except (RuntimeError, OSError) as error:
        if isinstance(error, OSError) and error.errno not in WRITE_FAILURES:
            raise
        if isinstance(error, RuntimeError) and not any(sign in str(error) for sign in TORCH_WRITE_FAILURES):
            raise
        reason = os.strerror(error.errno) if isinstance(error, OSError) else "torch could not write it, as on a full disk"
        raise UserError(f"cannot save {path} ({reason}): free space on its disk (or pass another --root) "
                        "and run the command again.") from None


def load_plain(path: Path, map_location="cpu", restore: str = "restore it with `dvc pull`") -> dict:
    """torch.load with weights_only=True; a pickle that would run code or a broken file is a UserError."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        raise not_plain_data(path, "checkpoint", error, restore) from None
    except (RuntimeError, EOFError, OSError) as error:
        reason = str(error).splitlines()[0].split(". ")[0]  # torch's first sentence names the fault
        raise CorruptArtifact(f"{path} cannot be read as a checkpoint ({reason}): {restore}.") from None


def weights_digest(path: Path) -> str:
    """sha256 of a checkpoint's tensors alone (names, dtypes, shapes, bytes), not of its file.

    Two files that differ only in their metadata (the dataset record, the settings they were made
    under) hold the same policy exactly when this agrees: what a reproduction needs to know.
    """
    state = load_plain(Path(path))["state_dict"]
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def load_checkpoint(path: Path, device: torch.device | str = "cpu", restore: str = "restore it with `dvc pull`"):
    """The model (in eval mode, on `device`), its normalisation, and the whole payload."""
    payload = load_plain(Path(path), "cpu", restore)
    spec = get_method(payload["method"])
    model = spec.build(build_config(spec, payload["model_config"]), Dims(**payload["dims"]))
    model.load_state_dict(payload["state_dict"])
    model.to(device).eval()
    return model, Normalization.from_dict(payload["normalization"]), payload


def write_history(ckpt_dir: Path, history: dict, checkpoint_sha256: str) -> None:
    """Write the run's history.json, which records model.pt's sha256, and leave a receipt for it (sdmb.core.integrity)."""
    path = Path(ckpt_dir) / HISTORY
    write_json(path, {**history, "checkpoint": {"file": MODEL, "sha256": checkpoint_sha256}})
    note_made(path)


def load_run_checkpoint(ckpt_dir: Path, device: torch.device | str = "cpu", remake: str | None = None):
    """load_checkpoint of `ckpt_dir/model.pt` after checking it and its history.json against their hashes.

    Git's record (dvc.lock, the tree's manifest) comes first; history.json's sha256 applies where git
    records none or this machine made the file (sdmb.core.integrity). A checkpoint nothing vouches for is refused.
    """
    path = Path(ckpt_dir) / MODEL
    restore = restore_hint(remake, ckpt_dir)
    if not path.exists():
        raise UserError(f"no checkpoint at {path}: run `{remake}` first." if remake else f"no checkpoint at {path}.")
    history_path = Path(ckpt_dir) / HISTORY
    if history_path.exists():
        held_by_git(history_path, file_hash(history_path), restore)  # it records model.pt's hash: read only once vouched for
    recorded = (read_json(history_path).get("checkpoint") or {}).get("sha256") if history_path.exists() else None
    verify_artifact(path, Record(recorded, str(history_path)), restore)
    return load_checkpoint(path, device, restore)
