"""Where and how a run executes: device, seeds, threads, and the versions it records."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import random

import numpy as np
import torch

from sdmb.core.errors import UserError

RECORDED_PACKAGES = (
    "torch", "numpy", "mujoco", "gymnasium", "gymnasium-robotics", "minari",
    "stable-baselines3", "snakemake", "dvc", "rliable",
)


def pick_device(requested: str = "auto") -> torch.device:
    """CUDA when present (or asked for), else CPU: one code path for both.

    Under Slurm, `--gpus=1` sets CUDA_VISIBLE_DEVICES, so "cuda" is the card the job was given.
    """
    if requested == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(requested)
    except RuntimeError:
        raise UserError(f"params.yaml device '{requested}' is not a device: use auto, cpu, cuda or cuda:<index>.") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"params.yaml asks for device '{requested}' but torch sees no CUDA device: "
                        "set device: auto (or cpu), or run on a GPU node.")
    return device


def bf16_supported(device: torch.device | str) -> bool:
    """Whether bfloat16 matmuls run natively here (what `train.bf16: auto` turns on).

    CPU: AVX512-BF16 or AMX (emulated bf16 on older CPUs is slower than fp32); CUDA: compute
    capability 8.0 or newer (Ampere, Hopper).
    """
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported(including_emulation=False)
    return device.type == "cpu" and (torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def seed_everything(seed: int) -> torch.Generator:
    """Seed python, numpy and torch; return a torch generator for the run's own sampling."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def set_threads(declared: int) -> None:
    """Run on the threads the job declares (sdmb/pipeline/resources.py), whichever engine started it.

    The thread count changes the order of floating-point reductions, and so the weights: a job
    must not train other weights under `dvc repro` or a plain `sdmb train` than under Snakemake.
    SDMB_THREADS (or OMP_NUM_THREADS), when set, overrides the declaration: the Snakefile sets it
    to the same number, a scheduler that grants fewer cores sets it lower.
    """
    threads = os.environ.get("SDMB_THREADS") or os.environ.get("OMP_NUM_THREADS")
    torch.set_num_threads(max(1, int(threads)) if threads else declared)


def versions() -> dict[str, str]:
    found = {"python": platform.python_version()}
    for name in RECORDED_PACKAGES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found
