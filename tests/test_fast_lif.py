"""The fast spiking step trains the same bits as the step it replaced (tests/spiking_step.py).

The frozen checkpoints stay reproducible only if every weight after every step is the same float:
these train PSSA and SDMB (its trained neurons, whose decay is no power of two, and its bottleneck)
with both paths from one seed, in float32 on one thread, and compare every state-dict tensor with
torch.equal. The last test shows the comparison notices a change as small as the surrogate's width.
"""

import contextlib
import sys
from pathlib import Path

import pytest
import torch

from sdmb.models.spiking import LIF
from sdmb.running.runtime import retain_freed_memory

sys.path.insert(0, str(Path(__file__).parent))
from spiking_step import SMOKE, TrainingStep, build, reference_step, windows  # noqa: E402

STEPS, BATCH = 10, 16


def trained_state(method: str, **changes) -> dict[str, torch.Tensor]:
    """The trainer's step (AdamW, cosine warm-up, clipping at 0.25) for STEPS steps from seed 0;
    PTNorm passes from LN through the blend to BN on the way."""
    step = TrainingStep(build(method, SMOKE, **changes), STEPS, lr=1e-3, batch_size=BATCH)
    for batch in windows(STEPS, BATCH, SMOKE["context_length"]):
        step(batch)
    return {k: v.detach().clone() for k, v in step.model.state_dict().items()}


def differing(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> list[str]:
    assert a.keys() == b.keys()
    return [k for k in a if not torch.equal(a[k], b[k])]


@pytest.mark.parametrize("method", ["pssa", "sdmb"])
def test_fast_step_trains_bit_identical_weights(method):
    retain_freed_memory()
    with reference_step():
        reference = trained_state(method)
    fast = trained_state(method)
    assert differing(reference, fast) == []
    start = {k: v.detach().clone() for k, v in build(method, SMOKE).train().state_dict().items()}
    moved = differing(start, fast)
    assert any("qkv.weight" in k for k in moved) and any("running_var" in k for k in moved)
    if method == "sdmb":  # Algorithm 1's neuron parameters moved: the float64 decay path was exercised
        assert any(k.endswith("decay_raw") for k in moved) and any(k.endswith("threshold_raw") for k in moved)


@pytest.mark.parametrize("width", [0.5, 0.3])
def test_fast_lif_gives_the_reference_bits_forward_and_backward(width):
    """One trained LIF layer (decay sigmoid(...) in float64, no power of two), a surrogate other than 1."""
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 6, 5, 33, generator=g) * 0.7 + 0.3  # 33: a vector tail in every kernel
    grad = torch.randn(4, 6, 5, 33, generator=g)
    results = []
    for path in ("reference", "fast"):
        lif = LIF(decay=0.3, threshold=0.45, surrogate_width=width, trainable=True)
        with torch.no_grad():
            lif.decay_raw.fill_(0.137), lif.threshold_raw.fill_(-0.05)
        xi = x.clone().requires_grad_(True)
        with reference_step(allocator=False) if path == "reference" else contextlib.nullcontext():
            spikes = lif(xi)
            spikes.backward(grad)
        results.append((spikes, xi.grad, lif.decay_raw.grad, lif.threshold_raw.grad))
    for reference, fast in zip(*results):
        assert torch.equal(reference, fast)
    assert 0 < results[1][0].mean() < 1 and results[1][2] != 0


def test_the_comparison_sees_a_different_surrogate_width():
    """The bit-identity check can fail: a surrogate of width 0.45 instead of 0.5 trains other weights."""
    with reference_step():
        reference = trained_state("pssa")
    other = trained_state("pssa", surrogate_width=0.45)
    assert any("blocks.0" in k for k in differing(reference, other))
