"""SDMB on the PSSA backbone (sdmb/method/bottleneck.py): the loss terms, the entropy term, the ablation."""

import dataclasses
import math

import pytest
import torch

from baselines.pssa import PSSA, PSSAConfig
from sdmb.core.errors import UserError
from sdmb.method.bottleneck import SDMB, SDMBConfig, SDMBNoEntropyConfig, bottleneck_token_indices
from sdmb.models.methods import Batch, Dims, build_config, get_method

B, K, S, A = 32, 10, 11, 3
DIMS = Dims(state_dim=S, action_dim=A, max_episode_steps=1000)
SMALL = dict(context_length=K, embed_dim=32, n_layer=1)
TERMS = {"action_loss", "mi_input", "reward_nll", "entropy_z", "loss"}


def make_batch(seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, K)
    mask[:4, :3] = 0  # left padding, as the sampler makes at an episode's start
    return Batch(
        states=torch.randn(B, K, S, generator=g) * mask[..., None],
        actions=(torch.rand(B, K, A, generator=g) * 2 - 1) * mask[..., None],
        rewards=torch.rand(B, K, generator=g) * mask,
        returns_to_go=torch.rand(B, K, 1, generator=g) * 3 * mask[..., None],
        timesteps=torch.randint(0, 1000, (B, K), generator=g),
        mask=mask,
    )


def build(seed: int = 0, **fields) -> SDMB:
    torch.manual_seed(seed)
    return SDMB(SDMBConfig(**SMALL, **fields), DIMS)


@pytest.mark.parametrize(
    "fields",
    [{}, {"alpha": 1.0}, {"alpha": 1.5, "bottleneck_tokens": 48}, {"reward_target": "reward"},
     {"bottleneck_layer": "blocks.0.attn.q_lif"}],
)
def test_loss_terms_are_finite_and_combine_as_documented(fields):
    model = build(**fields)
    loss, terms = model.loss(make_batch(), progress=0.5)
    assert set(terms) == TERMS
    assert all(math.isfinite(v) for v in terms.values())
    c = model.config
    expected = terms["action_loss"] + c.beta * terms["mi_input"] + c.reward_weight * terms["reward_nll"] - c.lam * terms["entropy_z"]
    assert terms["loss"] == pytest.approx(expected, rel=1e-5)
    assert 0.0 <= terms["entropy_z"] <= math.log2(B) + 1e-4  # n = B tokens bounds the estimate
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    assert model.reward_head[0].weight.grad.abs().sum() > 0


def test_entropy_term_raises_the_entropy_of_the_bottleneck():
    """Same seed, same fixed batch, a short training: only lam differs (10x the default, to be clear of noise)."""
    batch = make_batch()

    def entropy_after_training(lam: float) -> float:
        model = build(lam=lam)
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
        for _ in range(30):
            loss, _ = model.loss(batch, progress=0.0)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            return model.loss(batch, progress=0.0)[1]["entropy_z"]

    without, with_entropy = entropy_after_training(0.0), entropy_after_training(0.01)
    assert with_entropy > without + 0.2  # measured: 3.57 vs 2.84 bits


def test_sdmb_noentropy_differs_from_sdmb_only_in_lam():
    sdmb, ablation = get_method("sdmb"), get_method("sdmb-noentropy")
    assert sdmb.spiking and ablation.spiking and sdmb.build is ablation.build
    full, no_entropy = dataclasses.asdict(SDMBConfig()), dataclasses.asdict(SDMBNoEntropyConfig())
    assert {k for k in full if full[k] != no_entropy[k]} == {"lam"}
    assert full["lam"] > 0 and no_entropy["lam"] == 0.0
    with pytest.raises(UserError, match="lam = 0"):
        build_config(ablation, {"lam": 0.01})

    # Same seed: the same weights, the same terms; only the total differs, by lam * H(Z).
    batch = make_batch()
    torch.manual_seed(0)
    a = SDMB(build_config(sdmb, SMALL), DIMS)
    torch.manual_seed(0)
    b = SDMB(build_config(ablation, SMALL), DIMS)
    _, terms_a = a.loss(batch, 0.5)
    _, terms_b = b.loss(batch, 0.5)
    for name in TERMS - {"loss"}:
        assert terms_a[name] == pytest.approx(terms_b[name], rel=1e-6)
    assert terms_b["loss"] - terms_a["loss"] == pytest.approx(a.config.lam * terms_a["entropy_z"], rel=1e-4)


def test_the_bottleneck_acts_only_in_training():
    """SDMB's policy is PSSA's: the same backbone weights (neuron parameters included) give the same actions."""
    torch.manual_seed(0)
    pssa = PSSA(PSSAConfig(**SMALL, train_neurons=SDMBConfig.train_neurons), DIMS)
    sdmb = build()
    assert set(sdmb.state_dict()) - set(pssa.state_dict()) == {k for k in sdmb.state_dict() if k.startswith("reward_head.")}
    sdmb.load_state_dict(pssa.state_dict(), strict=False)
    batch = make_batch()
    context = (batch.states, batch.actions, batch.returns_to_go, batch.timesteps, batch.mask)
    torch.testing.assert_close(sdmb.act(*context), pssa.act(*context))


def test_default_bottleneck_layer_is_the_backbones():
    model = SDMB(SDMBConfig(**{**SMALL, "n_layer": 2}), DIMS)
    assert model.bottleneck_layer == model.default_bottleneck_layer == "blocks.1.mlp.lif2"
    assert model.reward_head[0].in_features == 4 * 32  # the 4D-wide MLP hidden layer
    with pytest.raises(UserError, match="bottleneck_layer"):
        build(bottleneck_layer="blocks.9.mlp.lif2")


def test_token_selection_takes_a_fixed_number_of_real_tokens():
    mask = torch.ones(4, 5)
    mask[0, :2] = 0  # left padding
    mask[1, 3:] = 0  # right padding: the last real token is not the last slot
    last = bottleneck_token_indices(mask, None)
    torch.testing.assert_close(last, torch.tensor([4, 5 + 2, 10 + 4, 15 + 4]))
    subset = bottleneck_token_indices(mask, 12)
    assert subset.numel() == 12 and subset.unique().numel() == 12
    assert bool(mask.reshape(-1)[subset].all())
    with pytest.raises(UserError, match="fewer than"):
        bottleneck_token_indices(mask, 20)


@pytest.mark.parametrize("fields", [{"alpha": 0.0}, {"reward_target": "value"}, {"bottleneck_tokens": 1}])
def test_bad_settings_are_refused(fields):
    with pytest.raises(UserError):
        SDMBConfig(**fields)
