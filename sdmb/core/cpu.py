"""The CPU a run is made on, in the terms reproduction depends on: its model and its widest vector extensions.

float32 kernels follow the vector code path MKL and oneDNN pick (AVX2 or AVX-512), bf16 autocast follows
AVX512-BF16 / AMX, and SB3's PPO updates are float32 matmuls too: two CPUs of one kind give the same bits,
two kinds may not (measured before the AVX2 pins of `sdmb/__init__.py`: quick's hopper learner picked its medium
checkpoint at 180k-240k steps on an AVX2 AMD EPYC, at 260k on the AMX machine that made out/quick/). Every run records its CPU (metrics.json
`cpu`), and `sdmb reproduce` says where the rerun's differs.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

# /proc/cpuinfo flag -> the name reproduction cares about, widest first
EXTENSIONS = (("amx_tile", "AMX"), ("avx512_bf16", "AVX512-BF16"), ("avx512f", "AVX-512"), ("avx2", "AVX2"))
# The stages whose bits can follow the CPU kind, and why (docs/DECISIONS.md, "float32 and bf16 across CPUs")
CPU_SENSITIVE = ("behaviour learners (SB3's float32 updates pick their checkpoints from returns the kernels move), "
                 "so the datasets rolled out from them; bf16 training (the spiking methods' `bf16: auto`); float32 "
                 "training under the AVX2 pins of `sdmb/__init__.py` is expected to give the same bits (docs/DECISIONS.md)")


def this_cpu(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """`AMD EPYC (AVX2; 2 cores)`: the model, the widest extensions present, and the cores this process may use."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model in ("", platform.machine(), platform.processor()):
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:  # not Linux: the model alone
        pass
    present = [name for flag, name in EXTENSIONS if flag in flags] or ["no AVX2"]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{model} ({', '.join(present)}; {cores} cores)"


def kind(description: str) -> str:
    """What two CPUs must share to give the same bits: the extensions of `this_cpu`'s description."""
    inside = description.rpartition("(")[2]
    return inside.split(";")[0].strip() if inside else description
