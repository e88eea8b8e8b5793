"""model.pt: everything needed to evaluate a policy later (weights, config, normalisation).

A checkpoint is plain data (tensors, dicts, lists, strings, numbers) and is read with
`torch.load(weights_only=True)`, which refuses any pickle that asks to build other objects
or call functions: a checkpoint from a public remote cannot run code. Its sha256 is recorded
in the run's history.json and checked before it is read.
"""

from __future__ import annotations

import hashlib
import pickle
import re
from dataclasses import asdict
from pathlib import Path

import torch

from sdmb.errors import UserError
from sdmb.integrity import CorruptArtifact, file_hash, locked_md5, restore_hint, verify_file
from sdmb.io import atomic_path, read_json
from sdmb.methods import Dims, PolicyModel, build_config, get_method
from sdmb.trajectories import Normalization

HISTORY = "history.json"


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
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
        return file_hash(tmp)


def load_plain(path: Path, map_location="cpu", restore: str = "restore it with `dvc pull`") -> dict:
    """torch.load with weights_only=True; a pickle that would run code or a broken file is a UserError."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(error))
        asks = f"`{found.group(1)}`" if found else "objects beyond tensors and plain data"
        raise CorruptArtifact(
            f"{path} is not a plain-data checkpoint (its pickle asks for {asks}, which could run code), so it was "
            f"not loaded: {restore}."
        ) from None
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


def load_run_checkpoint(ckpt_dir: Path, device: torch.device | str = "cpu", remake: str | None = None):
    """load_checkpoint of `ckpt_dir/model.pt` after checking it against the hash the run recorded.

    The hash is history.json's; a run made before it was recorded there is checked against
    dvc.lock. A checkpoint with neither is refused: nothing vouches for it.
    """
    path = Path(ckpt_dir) / "model.pt"
    restore = restore_hint(remake)
    if not path.exists():
        raise UserError(f"no checkpoint at {path}: run `{remake}` first." if remake else f"no checkpoint at {path}.")
    history_path = Path(ckpt_dir) / HISTORY
    recorded = (read_json(history_path).get("checkpoint") or {}).get("sha256") if history_path.exists() else None
    if recorded:
        verify_file(path, recorded, str(history_path), restore)
    elif locked := locked_md5(path):
        verify_file(path, locked, "dvc.lock", restore, algorithm="md5")
    else:
        raise CorruptArtifact(f"{path} has no recorded hash (neither {history_path} nor dvc.lock records it): {restore}.")
    return load_checkpoint(path, device, restore)

