"""model.pt: everything needed to evaluate a policy later (weights, config, normalisation)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import torch

from sdmb.io import atomic_path
from sdmb.methods import Dims, PolicyModel, build_config, get_method
from sdmb.trajectories import Normalization


def save_checkpoint(path: Path, method: str, model: PolicyModel, model_config, dims: Dims,
                    normalization: Normalization, meta: dict) -> None:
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


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> tuple[PolicyModel, Normalization, dict]:
    """The model (in eval mode, on `device`), its normalisation, and the whole payload."""
    payload = torch.load(path, map_location="cpu", weights_only=False)
    spec = get_method(payload["method"])
    model = spec.build(build_config(spec, payload["model_config"]), Dims(**payload["dims"]))
    model.load_state_dict(payload["state_dict"])
    model.to(device).eval()
    return model, Normalization.from_dict(payload["normalization"]), payload
