"""The spiking training step before and after the fast path, per method, at the frozen and the reference size.

    pytest tests/benchmarks/test_bench_spiking.py --benchmark-enable -n 0 --benchmark-group-by=group
    pytest ... --benchmark-timer=time.process_time      # CPU time: steadier on a machine others load

Each group is one size (batch 64, T 4; frozen = the mujoco profile's embed 64, 2 blocks, K 10;
reference = DSFormer's embed 256, 3 blocks, K 20) and holds PSSA and SDMB (trained neurons, R_t the
reward: the mujoco profile's SDMB) on both paths -- "before" is the step with the old LIF kernels
(tests/spiking_step.py's `reference_step`) -- and DSFormer's released model (test_bench_models.py's
straightforward port of its code) beside them. One torch thread, float32, as the frozen runs train.
Each row's extra_info names the CPU and the load.

Every row runs with freed memory retained (sdmb/running/runtime.py's `retain_freed_memory`): glibc's
default, whose mmap threshold adapts to the sizes a process frees, cannot be put back inside a
process once changed, so the allocator's share of the speed-up is measured in fresh processes, one
per path, alternated.
"""

import itertools
import os
import platform
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parents[1]))
from spiking_step import DIMS, FROZEN, REFERENCE, TrainingStep, build, reference_step, windows  # noqa: E402
from test_bench_models import NaivePSSA, reference_forward  # noqa: E402

from baselines.pssa import PSSAConfig  # noqa: E402
from sdmb.running.runtime import retain_freed_memory  # noqa: E402

SIZES = {"frozen": FROZEN, "reference": REFERENCE}
ROUNDS = {"frozen": 15, "reference": 3}
BATCH = 64


def cpu_model() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor()
    name = next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")), "?")
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    isa = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_tile") if f in flags]
    return f"{name} ({', '.join(isa)})"


class DSFormerStep(TrainingStep):
    """The port of DSFormer's own model, stepped as ours (PTNorm past its warm-up: pure BN; masked MSE)."""

    def __call__(self, batch) -> None:
        self.model.set_lambda(0.0)
        predicted = reference_forward(self.model, batch)
        m = batch.mask[..., None]
        self.update((((predicted - batch.actions) ** 2) * m).sum() / (m.sum() * DIMS.action_dim))


@pytest.mark.parametrize("size", ["frozen", "reference"])
@pytest.mark.parametrize("case", ["pssa-before", "pssa-after", "sdmb-before", "sdmb-after", "dsformer"])
def test_bench_spiking_train_step(benchmark, case, size):
    method, _, path = case.partition("-")
    sizes = SIZES[size]
    if method == "dsformer":
        torch.manual_seed(0)
        step = DSFormerStep(NaivePSSA(PSSAConfig(**sizes), DIMS), steps=4000)
    else:
        step = TrainingStep(build(method, sizes), steps=4000)
    step.step = 1000  # past PTNorm's warm-up, as most of a run's steps are
    batches = itertools.cycle(windows(8, BATCH, sizes["context_length"]))
    retain_freed_memory()
    benchmark.group = f"spiking train step, {size} (embed {sizes['embed_dim']}, {sizes['n_layer']} blocks, " \
                      f"K {sizes['context_length']}, T {sizes['time_steps']}, batch {BATCH})"
    benchmark.extra_info.update(cpu=cpu_model(), load=os.getloadavg()[0], threads=torch.get_num_threads())
    if path == "before":
        with reference_step(allocator=False):
            benchmark.pedantic(lambda: step(next(batches)), rounds=ROUNDS[size], iterations=1, warmup_rounds=2)
    else:
        benchmark.pedantic(lambda: step(next(batches)), rounds=ROUNDS[size], iterations=1, warmup_rounds=2)
