"""DT and PSSA behind the PolicyModel interface: registry, causality, padding, learning, act."""

import pytest
import torch

from baselines.dt import DecisionTransformer, DTConfig
from baselines.pssa import PSSA, PSSAConfig
from sdmb.models.methods import Batch, Dims, build_config, get_method
from sdmb.models.spiking import LIF, FiringRateRecorder, capture_spikes

DIMS = Dims(state_dim=5, action_dim=2, max_episode_steps=100)
K = 8


def small_dt(**overrides) -> DecisionTransformer:
    return DecisionTransformer(DTConfig(**{"context_length": K, "embed_dim": 32, "n_layer": 2, **overrides}), DIMS)


def small_pssa(**overrides) -> PSSA:
    return PSSA(PSSAConfig(**{"context_length": K, "embed_dim": 32, "n_layer": 2, "attn_band": 3, **overrides}), DIMS)


def make_batch(B: int = 6, padded: int = 0, seed: int = 0, dtype=torch.float64) -> Batch:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, K, dtype=dtype)
    mask[0, :padded] = 0.0  # left padding in the first window
    states = torch.randn(B, K, DIMS.state_dim, generator=g, dtype=dtype) * mask[..., None]
    actions = (torch.rand(B, K, DIMS.action_dim, generator=g, dtype=dtype) * 2 - 1) * mask[..., None]
    rtg = torch.rand(B, K, 1, generator=g, dtype=dtype) * mask[..., None]
    timesteps = (torch.arange(K).expand(B, K) + torch.randint(0, 50, (B, 1), generator=g)) * mask.long()
    return Batch(states, actions, torch.zeros(B, K, dtype=dtype), rtg, timesteps, mask)


def predict(model, batch: Batch, seed: int = 0) -> torch.Tensor:
    torch.manual_seed(seed)  # the same dropout masks on every call
    return model.predict_actions(batch)


def changed(batch: Batch, field: str, step: int, row: int = 1) -> Batch:
    out = Batch(**{k: v.clone() for k, v in batch.__dict__.items()})
    getattr(out, field)[row, step] += 3 if field == "timesteps" else 0.7
    return out


MODELS = {"dt": small_dt, "pssa": small_pssa}


@pytest.fixture(autouse=True)
def one_thread():
    """Small models run fastest on one thread, and a busy 2-core machine makes OpenMP's spinning
    threads 10-40x slower; restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_methods_are_registered_and_built_from_params():
    dt, pssa = get_method("dt"), get_method("pssa")
    assert not dt.spiking and pssa.spiking
    model = dt.build(build_config(dt, {"embed_dim": 16, "n_layer": 1}), DIMS)
    assert isinstance(model, DecisionTransformer) and model.context_length == 20
    model = pssa.build(build_config(pssa, {"embed_dim": 16, "n_layer": 1}), DIMS)
    assert isinstance(model, PSSA) and model.context_length == 20
    assert DTConfig() == DTConfig(20, 128, 3, 1, 4, 0.1, "relu")
    config = PSSAConfig()
    assert (config.embed_dim, config.time_steps, config.attn_band, config.n_layer) == (256, 4, 7, 3)


def test_pssa_lif_layers_are_named_and_the_bottleneck_layer_exists():
    model = small_pssa()
    lifs = [name for name, m in model.named_modules() if isinstance(m, LIF)]
    per_block = ["attn.first_lif", "attn.q_lif", "attn.k_lif", "attn.v_lif", "attn.attn_lif", "mlp.lif1", "mlp.lif2"]
    assert lifs == [f"blocks.{i}.{n}" for i in range(2) for n in per_block]
    assert model.default_bottleneck_layer == "blocks.1.mlp.lif2"
    batch = make_batch(dtype=torch.float32)
    with capture_spikes(model, [model.default_bottleneck_layer]) as spikes:
        model.predict_actions(batch)
    z = spikes["blocks.1.mlp.lif2"][0]
    assert z.shape == (4, 6, K, 4 * 32) and z.requires_grad  # [T, B, K, 4D]
    assert set(z.unique().tolist()) <= {0.0, 1.0}


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_models_are_causal(name, mode):
    torch.manual_seed(0)
    model = (small_dt() if name == "dt" else small_pssa(timestep_embedding=True)).double()
    model.train(mode == "train")
    if name == "pssa":
        model.set_progress(0.0)  # lambda = 1: pure LayerNorm in training (BN's batch statistics mix tokens)
    batch = make_batch()
    base = predict(model, batch)
    j = 5
    for field in ("states", "returns_to_go", "timesteps"):
        out = predict(model, changed(batch, field, j))
        torch.testing.assert_close(out[:, :j], base[:, :j], rtol=0, atol=0)  # nothing earlier moves
        assert not torch.allclose(out[1, j:], base[1, j:])  # and the change is seen from step j on
    out = predict(model, changed(batch, "actions", j))  # a_j only reaches steps after j
    torch.testing.assert_close(out[:, : j + 1], base[:, : j + 1], rtol=0, atol=0)
    assert not torch.allclose(out[1, j + 1 :], base[1, j + 1 :])


def test_pssa_ignores_timesteps_as_the_reference_unless_asked():
    batch = make_batch()
    model = small_pssa().double().eval()
    with torch.no_grad():
        assert torch.equal(model.predict_actions(changed(batch, "timesteps", 5)), model.predict_actions(batch))


@pytest.mark.parametrize(
    "name, mode, overrides",
    [("dt", "eval", {}), ("dt", "train", {}), ("pssa", "eval", {}), ("pssa", "train", {"bn_real_tokens_only": True})],
)
def test_padding_never_reaches_real_steps(name, mode, overrides):
    torch.manual_seed(0)
    model = MODELS[name](**overrides).double()
    model.train(mode == "train")
    if name == "pssa":
        model.set_progress(0.05)  # LN and BN blended, BN over real tokens only
    batch = make_batch(padded=3)
    base = predict(model, batch)
    noisy = Batch(**{k: v.clone() for k, v in batch.__dict__.items()})
    noisy.states[0, :3] = 5.0
    noisy.actions[0, :3] = -10.0  # the reference's pad value
    noisy.returns_to_go[0, :3] = 3.0
    out = predict(model, noisy)
    torch.testing.assert_close(out[0, 3:], base[0, 3:], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out[1:], base[1:], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", MODELS)
def test_learning_drives_the_action_loss_down_on_a_fixed_batch(name):
    torch.manual_seed(0)
    model = MODELS[name](dropout=0.0) if name == "dt" else MODELS[name]()
    batch = make_batch(B=16, padded=2, dtype=torch.float32)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    steps = 150
    for step in range(steps):
        loss, terms = model.loss(batch, progress=step / steps)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(terms["action_loss"])
    assert losses[-1] < 0.25 * losses[0], (losses[0], losses[-1])


@pytest.mark.parametrize("name", MODELS)
def test_act_is_the_last_step_in_eval_mode_and_keeps_the_mode(name):
    torch.manual_seed(0)
    model = MODELS[name]()
    batch = make_batch(B=3, padded=4, dtype=torch.float32)
    model.train()
    action = model.act(batch.states, batch.actions, batch.returns_to_go, batch.timesteps, batch.mask)
    assert model.training and action.shape == (3, DIMS.action_dim) and action.abs().max() <= 1
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(action, model.predict_actions(batch)[:, -1])


def test_loss_is_the_masked_mse_and_pssa_schedules_ptnorm():
    torch.manual_seed(0)
    model = small_pssa()
    batch = make_batch(B=4, padded=3, dtype=torch.float32)
    loss, terms = model.loss(batch, progress=0.05)
    assert [m.lam for m in model.modules() if hasattr(m, "lam")] == [pytest.approx(0.5)] * (4 * 2 + 1)
    model.eval()
    with torch.no_grad():
        model.train()
        torch.manual_seed(0)
        predicted = model.predict_actions(batch)
    m = batch.mask[..., None]
    expected = (((predicted - batch.actions) ** 2) * m).sum() / (m.sum() * DIMS.action_dim)
    assert terms["action_loss"] == pytest.approx(expected.item(), rel=1e-5)


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("progress", [0.0, 0.05, 0.5])  # PTNorm: pure LN, blended, pure BN
def test_bf16_autocast_trains_and_predicts_float32(name, progress):
    torch.manual_seed(0)
    model = MODELS[name]()
    batch = make_batch(padded=3, dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = model.loss(batch, progress=progress)
        predicted = model.predict_actions(batch)
    loss.backward()
    assert predicted.dtype == torch.float32 and torch.isfinite(loss)
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())


def test_firing_rates_of_a_pssa_rollout_call():
    model = small_pssa().eval()
    batch = make_batch(B=3, dtype=torch.float32)
    with FiringRateRecorder(model) as recorder:
        model.act(batch.states, batch.actions, batch.returns_to_go, batch.timesteps, batch.mask)
    rates = recorder.rates()
    assert len(rates) == 14 and all(len(r["per_timestep"]) == 4 and 0 <= r["rate"] <= 1 for r in rates.values())
