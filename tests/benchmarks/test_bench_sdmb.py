"""What the bottleneck costs beside the PSSA backbone: one training step each at the reference size.

Batch 64, K 20, width 256, 3 layers, T 4 (DESIGN.md). With --benchmark-disable (pyproject's
default) each runs once as a plain test; `pytest tests/benchmarks --benchmark-enable` times them,
and the group table gives the SDMB / PSSA ratio (the bottleneck_terms row is the extra alone).
"""

import pytest
import torch

from baselines.pssa import PSSA, PSSAConfig
from sdmb.method.bottleneck import SDMB, SDMBConfig
from sdmb.models.methods import Batch, Dims

BATCH, K, WIDTH, T = 64, 20, 256, 4
DIMS = Dims(state_dim=17, action_dim=6, max_episode_steps=1000)  # walker2d / halfcheetah sizes


@pytest.fixture(scope="module")
def batch() -> Batch:
    g = torch.Generator().manual_seed(0)
    mask = torch.ones(BATCH, K)
    mask[:8, :5] = 0  # a few windows that start near an episode's beginning
    return Batch(
        states=torch.randn(BATCH, K, DIMS.state_dim, generator=g) * mask[..., None],
        actions=(torch.rand(BATCH, K, DIMS.action_dim, generator=g) * 2 - 1) * mask[..., None],
        rewards=torch.rand(BATCH, K, generator=g) * mask,
        returns_to_go=torch.rand(BATCH, K, 1, generator=g) * 3 * mask[..., None],
        timesteps=torch.randint(0, DIMS.max_episode_steps, (BATCH, K), generator=g),
        mask=mask,
    )


def build(method: str):
    torch.manual_seed(0)
    sizes = dict(context_length=K, embed_dim=WIDTH, n_layer=3, time_steps=T)
    return SDMB(SDMBConfig(**sizes), DIMS) if method == "sdmb" else PSSA(PSSAConfig(**sizes), DIMS)


def training_step(model, optimizer, batch: Batch) -> dict:
    loss, terms = model.loss(batch, progress=0.5)  # mid-schedule: PTNorm blends LN and BN
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return terms


@pytest.mark.parametrize("method", ["pssa", "sdmb"])
def test_training_step(benchmark, batch, method):
    benchmark.group = f"training step: batch {BATCH}, K {K}, width {WIDTH}, T {T}"
    model = build(method)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    terms = benchmark.pedantic(training_step, args=(model, optimizer, batch), rounds=3, warmup_rounds=1)
    assert all(torch.isfinite(torch.tensor(v)) for v in terms.values())


def test_bottleneck_terms(benchmark, batch):
    """The extra work alone: the three Renyi entropies and the reward head, forward and backward."""
    benchmark.group = f"training step: batch {BATCH}, K {K}, width {WIDTH}, T {T}"
    model = build("sdmb")
    width = model.reward_head[0].in_features
    rates = (torch.randint(0, T + 1, (BATCH, K, width)) / T).requires_grad_(True)  # [B, K, 4D]

    def terms_forward_backward():
        terms = model.bottleneck_terms(rates, batch)
        sum(terms.values()).backward()

    benchmark.pedantic(terms_forward_backward, rounds=10, warmup_rounds=1)
    assert torch.isfinite(rates.grad).all()
