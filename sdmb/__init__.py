"""sdmb-bench: a reproducibility harness for Spiking Decision Making Bottleneck offline RL."""

import os

# The same float32 bits on every x86 CPU: MKL (torch's CPU BLAS) and ATen's vectorised kernels each pick a code
# path per CPU (AVX2, AVX512, AMX), and paths sum in different orders, so a behaviour policy or a model trained on
# one CPU kind drifts from the same run on another. Both are pinned to their AVX2 paths, which every x86 CPU of the
# last decade has, before torch loads (docs/DECISIONS.md, "The same bits on every CPU"). Export either variable to
# choose otherwise (e.g. MKL_CBWR=AUTO for MKL's fastest path on this CPU).
os.environ.setdefault("MKL_CBWR", "AVX2")
os.environ.setdefault("ATEN_CPU_CAPABILITY", "avx2")

__version__ = "0.1.0"
