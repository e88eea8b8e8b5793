"""The LIF neuron, spike capture, the firing-rate recorder and PTNorm (sdmb/models/spiking.py)."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from sdmb.models.spiking import LIF, FiringRateRecorder, PTNorm, capture_spikes, lif_forward, ptnorm_lambda, set_progress


def naive_lif(x: torch.Tensor, decay=0.25, threshold=0.5, width=0.5) -> torch.Tensor:
    """DSFormer's LIFNode + ActFun, step by step with autograd (the reference to match)."""

    class Act(torch.autograd.Function):
        @staticmethod
        def forward(ctx, u):
            ctx.save_for_backward(u)
            return (u > threshold).to(u.dtype)

        @staticmethod
        def backward(ctx, g):
            (u,) = ctx.saved_tensors
            return g * ((u - threshold).abs() < width).to(g.dtype) / (2 * width)

    mem = x[0]
    spike = Act.apply(mem)
    out = [spike]
    for t in range(1, x.shape[0]):
        mem = mem * decay * (1 - spike.detach()) + x[t]
        spike = Act.apply(mem)
        out.append(spike)
    return torch.stack(out)


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors: one thread is fastest, and immune to a busy machine's OpenMP spinning."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ---------------------------------------------------------------------------------------------- LIF


def test_lif_reproduces_equations_1_to_3_by_hand():
    # two neurons over T = 4; decay 0.25, threshold 0.5, hard reset to 0
    x = torch.tensor([[0.3, 0.6], [0.3, 0.6], [0.6, 0.2], [0.1, 0.48]], dtype=torch.float64)  # [T, 2]
    # neuron 0: u = 0.3 | 0.25*0.3 + 0.3 = 0.375 | 0.25*0.375 + 0.6 = 0.69375 (fires) | 0 + 0.1 (reset)
    # neuron 1: u = 0.6 (fires) | 0 + 0.6 (fires) | 0 + 0.2 | 0.25*0.2 + 0.48 = 0.53 (fires)
    u_expected = torch.tensor([[0.3, 0.6], [0.375, 0.6], [0.69375, 0.2], [0.1, 0.53]], dtype=torch.float64)
    s_expected = torch.tensor([[0, 1], [0, 1], [1, 0], [0, 1]], dtype=torch.float64)
    u, s = lif_forward(x, decay=0.25, threshold=0.5)
    torch.testing.assert_close(u, u_expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(s, s_expected, rtol=0, atol=0)
    torch.testing.assert_close(LIF()(x), s_expected, rtol=0, atol=0)
    torch.testing.assert_close(LIF()(x.requires_grad_()), s_expected, rtol=0, atol=0)  # autograd path


def test_lif_threshold_is_strict_and_decay_is_a_parameter():
    x = torch.tensor([[0.5], [0.2]], dtype=torch.float64)
    u, s = lif_forward(x, decay=0.5, threshold=0.5)
    assert s[0].item() == 0.0  # u == threshold does not fire
    assert u[1].item() == pytest.approx(0.5 * 0.5 + 0.2)  # no spike: the potential leaks with decay 0.5


def test_surrogate_gradient_is_rectangular_on_the_open_interval():
    u = torch.tensor([[-0.2, 0.0, 0.01, 0.5, 0.99, 1.0, 1.3]], dtype=torch.float64, requires_grad=True)  # T = 1
    LIF()(u).sum().backward()
    assert u.grad.tolist() == [[0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0]]
    u.grad = None
    LIF(surrogate_width=0.25)(u).sum().backward()  # height 1 / (2 * 0.25) = 2 on (0.25, 0.75)
    assert u.grad.tolist() == [[0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0]]


def test_gradient_through_the_leak_but_not_through_the_reset():
    # x0 = 0.2: no spike at t = 0, u1 = 0.25 * 0.2 + 0.5 = 0.55 -> d s1 / d x0 = surrogate(u1) * decay = 0.25
    # x0 = 0.7: spike at t = 0, the reset blocks the path -> d s1 / d x0 = 0; d s0 / d x0 = 1
    x = torch.tensor([[0.2, 0.7], [0.5, 0.5]], dtype=torch.float64, requires_grad=True)
    s = LIF()(x)
    (grad_s1,) = torch.autograd.grad(s[1].sum(), x, retain_graph=True)
    assert grad_s1.tolist() == [[0.25, 0.0], [1.0, 1.0]]
    (grad_s0,) = torch.autograd.grad(s[0].sum(), x)
    assert grad_s0.tolist() == [[1.0, 1.0], [0.0, 0.0]]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_lif_matches_the_step_by_step_reference(dtype):
    torch.manual_seed(0)
    x = torch.randn(4, 3, 7, 33, dtype=dtype, requires_grad=True)
    weights = torch.randn(4, 3, 7, 33, dtype=dtype)
    ours = LIF()(x)
    (grad_ours,) = torch.autograd.grad((ours * weights).sum(), x)
    reference = naive_lif(x)
    (grad_reference,) = torch.autograd.grad((reference * weights).sum(), x)
    assert torch.equal(ours, reference)
    torch.testing.assert_close(grad_ours, grad_reference, rtol=0, atol=1e-6)
    assert 0.05 < ours.mean().item() < 0.6  # a test that fires


def test_lif_accepts_strided_views_and_bf16():
    torch.manual_seed(0)
    fused = torch.randn(4, 5, 3 * 8, requires_grad=True)
    q = fused[..., :8]  # a chunk of a fused projection, not contiguous
    assert not q.is_contiguous()
    s = LIF()(q)
    assert torch.equal(s, naive_lif(q.detach()))
    s.sum().backward()
    assert fused.grad[..., 8:].abs().sum() == 0 and fused.grad[..., :8].abs().sum() > 0
    spikes = LIF()(torch.randn(4, 10, dtype=torch.bfloat16))
    assert spikes.dtype == torch.bfloat16 and set(spikes.unique().tolist()) <= {0.0, 1.0}


# ------------------------------------------------------------------------------ capture and recording


class Tiny(nn.Module):
    """x -> LIF -> Linear -> LIF, on [T, B, D]."""

    def __init__(self):
        super().__init__()
        self.a = LIF()
        self.fc = nn.Linear(3, 2)
        self.b = LIF()

    def forward(self, x):
        return self.b(self.fc(self.a(x)))


def test_capture_spikes_keeps_gradients_and_names_layers():
    torch.manual_seed(0)
    model = Tiny()
    x = torch.rand(4, 5, 3) * 1.5
    with capture_spikes(model, ["b"]) as spikes:
        model(x)
    assert list(spikes) == ["b"] and len(spikes["b"]) == 1 and spikes["b"][0].shape == (4, 5, 2)
    rates = spikes["b"][0].mean(0)  # firing rates [B, D], as SDMB reads them
    rates.sum().backward()
    assert model.fc.weight.grad is not None
    with capture_spikes(model) as everything:  # names=None: every LIF layer
        model(x)
        model(x)
    assert sorted(everything) == ["a", "b"] and len(everything["a"]) == 2
    model(x)  # hooks are gone after the block
    assert len(everything["a"]) == 2
    with pytest.raises(KeyError, match="no LIF layer named fc"):
        with capture_spikes(model, ["fc"]):
            pass


def test_firing_rate_recorder_counts_what_a_hand_count_gives():
    torch.manual_seed(0)
    model = Tiny()
    inputs = [torch.rand(4, 5, 3) * 1.5, torch.rand(4, 2, 3) * 1.5]  # two calls, different batch sizes
    with torch.no_grad():
        by_hand = {"a": [], "b": []}
        for x in inputs:
            sa = naive_lif(x)
            by_hand["a"].append(sa)
            by_hand["b"].append(naive_lif(model.fc(sa)))
        with FiringRateRecorder(model) as recorder:
            for x in inputs:
                model(x)
        model(inputs[0])  # after the block: not counted
    rates = recorder.rates()
    for name, spikes in by_hand.items():
        counts = sum(s.sum(dim=(1, 2)).double() for s in spikes)  # [T]
        elements = sum(s[0].numel() for s in spikes)
        assert rates[name]["per_timestep"] == pytest.approx((counts / elements).tolist(), abs=1e-12)
        assert rates[name]["rate"] == pytest.approx(counts.sum().item() / (4 * elements), abs=1e-12)
    assert 0 < rates["a"]["rate"] < 1


# ------------------------------------------------------------------------------------------ PTNorm


def test_ptnorm_lambda_schedule():
    assert ptnorm_lambda(0.0, 0.1) == 1.0
    assert ptnorm_lambda(0.05, 0.1) == pytest.approx(0.5)
    assert ptnorm_lambda(0.1, 0.1) == 0.0
    assert ptnorm_lambda(0.7, 0.1) == 0.0
    assert ptnorm_lambda(0.3, 0.0) == 0.0  # no warm-up: BN throughout


def _reference_norms(norm: PTNorm, x: torch.Tensor, running: tuple[torch.Tensor, torch.Tensor]):
    flat = x.reshape(-1, norm.dim)
    ln = F.layer_norm(x, (norm.dim,), norm.ln_weight, norm.ln_bias, norm.eps)
    mean, var = running[0].clone(), running[1].clone()
    bn = F.batch_norm(flat, mean, var, norm.bn.weight, norm.bn.bias, True, 0.1, norm.eps).view(x.shape)
    return ln, bn, (mean, var)


def test_ptnorm_blends_ln_and_bn_on_its_schedule_and_is_bn_at_eval():
    torch.manual_seed(0)
    norm = PTNorm(6, warmup_fraction=0.1)
    with torch.no_grad():
        norm.ln_weight.uniform_(0.5, 1.5), norm.bn.weight.uniform_(0.5, 1.5), norm.bn.bias.uniform_(-1, 1)
    x = torch.randn(4, 3, 5, 6) * 2 + 1  # [T, B, K, D]
    for progress, lam in [(0.0, 1.0), (0.03, 0.7), (0.1, 0.0), (0.5, 0.0)]:
        running = (norm.bn.running_mean.clone(), norm.bn.running_var.clone())
        ln, bn, updated = _reference_norms(norm, x, running)
        set_progress(norm, progress)
        assert norm.lam == pytest.approx(lam)
        torch.testing.assert_close(norm(x), lam * ln + (1 - lam) * bn)
        torch.testing.assert_close(norm.bn.running_mean, updated[0])  # running statistics track even at lambda = 1
        torch.testing.assert_close(norm.bn.running_var, updated[1])
    norm.eval()
    set_progress(norm, 0.0)  # the schedule does not matter at eval
    bn = norm.bn
    expected = F.batch_norm(x.reshape(-1, 6), bn.running_mean, bn.running_var, bn.weight, bn.bias, False)
    torch.testing.assert_close(norm(x), expected.view(x.shape))
    other = x.clone()
    other[:, 1:] = 100.0  # at eval each token is normalised on its own
    torch.testing.assert_close(norm(other)[:, 0], norm(x)[:, 0])


def test_ptnorm_groups_equal_separate_layer_norms():
    torch.manual_seed(0)
    fused = PTNorm(12, groups=3)
    with torch.no_grad():
        fused.ln_weight.uniform_(0.5, 1.5), fused.ln_bias.uniform_(-1, 1)
    x = torch.randn(2, 4, 12)
    groups = zip(x.chunk(3, -1), fused.ln_weight.chunk(3), fused.ln_bias.chunk(3))
    expected = torch.cat([F.layer_norm(c, (4,), w, b, 1e-5) for c, w, b in groups], dim=-1)
    set_progress(fused, 0.0)
    torch.testing.assert_close(fused(x), expected)


def test_ptnorm_rows_take_batch_statistics_from_real_tokens_only():
    torch.manual_seed(0)
    norm = PTNorm(5)
    set_progress(norm, 1.0)  # pure BN
    x = torch.randn(4, 3, 6, 5)  # [T, B, K, D]
    rows = torch.arange(x.numel() // 5).view(4, 18)[:, 4:].reshape(-1)  # the first 4 slots of every step are padding
    y = norm(x, rows)
    real = x.reshape(-1, 5)[rows]
    expected = F.batch_norm(real, torch.zeros(5), torch.ones(5), norm.bn.weight, norm.bn.bias, True)
    torch.testing.assert_close(y.reshape(-1, 5)[rows], expected)
    assert torch.all(y.reshape(-1, 5)[torch.arange(4)] == 0)
    x2 = x.clone()
    x2.reshape(-1, 5)[torch.arange(4)] = 1e3  # padding changes nothing real
    torch.testing.assert_close(norm(x2, rows).reshape(-1, 5)[rows], expected)


# ------------------------------------------------------------ Algorithm 1's trained neuron parameters


class _Spike(torch.autograd.Function):
    """Heaviside of v = u - threshold, rectangular surrogate of half-width 0.5: the reference below."""

    @staticmethod
    def forward(ctx, v):
        ctx.save_for_backward(v)
        return (v > 0).to(v.dtype)

    @staticmethod
    def backward(ctx, g):
        (v,) = ctx.saved_tensors
        return g * (v.abs() < 0.5).to(g.dtype)


def test_trained_neuron_gradients_match_autograd_through_the_equations():
    """d/d decay and d/d threshold of eqs. 1-3, step by step with autograd, against LIF(trainable=True)."""
    torch.manual_seed(0)
    x = torch.randn(4, 3, 5, 17, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(4, 3, 5, 17, dtype=torch.float64)
    lif = LIF(trainable=True).double()
    with torch.no_grad():
        lif.decay_raw.fill_(0.3)
        lif.threshold_raw.fill_(-0.2)
    ours = lif(x)
    grads = torch.autograd.grad((ours * weights).sum(), [x, lif.decay_raw, lif.threshold_raw])

    decay_raw, threshold_raw = (p.detach().clone().requires_grad_() for p in (lif.decay_raw, lif.threshold_raw))
    decay = torch.sigmoid(decay_raw + torch.logit(torch.tensor(0.25, dtype=torch.float64)))
    threshold = 0.5 * torch.exp(threshold_raw)
    mem = x[0]
    spikes = [_Spike.apply(mem - threshold)]
    for t in range(1, x.shape[0]):
        mem = decay * mem * (1 - spikes[-1].detach()) + x[t]
        spikes.append(_Spike.apply(mem - threshold))
    reference = torch.stack(spikes)
    expected = torch.autograd.grad((reference * weights).sum(), [x, decay_raw, threshold_raw])

    assert torch.equal(ours, reference)
    for got, want in zip(grads, expected):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)
    assert grads[1].abs() > 0 and grads[2].abs() > 0  # both neuron parameters get a gradient
    assert lif.decay == pytest.approx(float(decay.detach())) and lif.threshold == pytest.approx(float(threshold.detach()))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_trained_neurons_start_exactly_at_the_constants(dtype):
    torch.manual_seed(1)
    x = torch.randn(4, 6, 32).to(dtype).requires_grad_()
    fixed, trained = LIF(), LIF(trainable=True)
    assert (trained.decay, trained.threshold) == (0.25, 0.5)
    s_fixed, s_trained = fixed(x), trained(x)
    assert torch.equal(s_fixed, s_trained)
    weights = torch.randn_like(s_fixed)
    (g_fixed,) = torch.autograd.grad((s_fixed * weights).sum(), x)
    (g_trained,) = torch.autograd.grad((s_trained * weights).sum(), x)
    assert torch.equal(g_fixed, g_trained)
    assert dict(fixed.named_parameters()) == {}  # off: no parameters, the state dict of today's models


def test_pssa_attention_passes_no_gradient_below_its_output_projection():
    """DSFormer's attention feeds attn_lif with q * (P @ (k * v)): spikes times sums of spikes times P (ones
    at init), so whole numbers, each at |u - threshold| >= 0.5, where the rectangular surrogate is 0. So Q, K,
    V, their norm, P and the attention's neurons get no gradient, and only the output projection learns; and
    AdamW's decoupled decay of P (lr 1e-4 x weight decay 1e-4 per step) rounds away in float32, so P stays 1.
    The same holds in DSFormer's reference code (gym/models/decision_spikeformer_pssa.py: `ActFun` with
    thresh = lens = 0.5, `pos_bias` ones). docs/SPIKING.md."""
    from test_anchor import DIMS, _sampler

    from baselines.pssa import PSSA, PSSAConfig

    torch.manual_seed(0)
    model = PSSA(PSSAConfig(context_length=10, embed_dim=64, n_layer=2, train_neurons=True), DIMS)  # quick's size
    loss, _ = model.loss(_sampler().sample(64, torch.Generator().manual_seed(0)), 0.5)
    loss.backward()
    grads = {name: p.grad for name, p in model.named_parameters() if ".attn." in name and p.grad is not None}
    below = [n for n in grads if not n.split(".attn.")[1].startswith(("proj.", "proj_norm."))]
    assert below and all(torch.count_nonzero(grads[n]) == 0 for n in below)
    assert all(torch.count_nonzero(grads[n]) > 0 for n in grads if ".attn.proj.weight" in n)
    assert torch.ones(()) * (1 - 1e-4 * 1e-4) == 1.0
