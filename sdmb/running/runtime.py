"""Where and how a run executes: device, seeds, threads, memory, and the versions it records."""

from __future__ import annotations

import ctypes
import functools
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
    retain_freed_memory()  # every job calls this first: its tensors reuse memory from here on


GLIBC_M_TRIM_THRESHOLD, GLIBC_M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (malloc.h)
HEAP_TENSOR_BYTES = 32 << 20  # tensors up to 32 MiB (glibc's largest mmap threshold) come from the heap
RETAINED_BYTES = 1 << 30  # up to 1 GiB of freed heap stays in the process


@functools.cache
def retain_freed_memory() -> bool:
    """Keep freed tensor memory in the process instead of handing it back to the OS (glibc only).

    glibc serves a large allocation (an activation, a gradient: 0.1-3 MB at the frozen sizes, up to
    21 MB at the reference size) with a fresh mmap, or trims the heap's top when it is freed, so the
    next step's tensor of the same size faults its pages in (and the kernel zeroes them) again:
    measured in fresh processes on one thread, 150-1,300 page faults per PSSA training step at the
    frozen sizes and 5,000-19,000 at the reference size, 1-2,600 with this; at the reference size that is
    1.1-1.2x less CPU time per step, and more wall time under load (tests/benchmarks/
    test_bench_spiking.py). Raising both thresholds keeps the pages: the same arithmetic on tensors
    as aligned as before (64 bytes), so the same bits (tests/test_fast_lif.py trains under both);
    the process keeps its peak heap until it exits, which a training job reaches anyway.
    A no-op (False) where the C library is not glibc (macOS, musl) or has no mallopt.
    """
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(GLIBC_M_MMAP_THRESHOLD, HEAP_TENSOR_BYTES)) and bool(mallopt(GLIBC_M_TRIM_THRESHOLD, RETAINED_BYTES))


def versions() -> dict[str, str]:
    found = {"python": platform.python_version()}
    for name in RECORDED_PACKAGES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found
