"""Training-step and inference cost of DT and PSSA at the reference sizes, and PSSA against a
straightforward port of DSFormer's code (which also checks that the optimised PSSA computes
the same function).

    pytest tests/benchmarks --benchmark-enable                 # timings (default: each runs once)
    pytest tests/benchmarks --benchmark-enable --benchmark-group-by=group

Sizes: DT batch 64, K 20, width 128, 3 layers; PSSA batch 64, K 20, width 256, 3 layers, T 4;
inference = one batched `act` call on N = 10 contexts. Hopper's dimensions (11, 3).
"""

import pytest
import torch
from torch import nn

from baselines.dt import DecisionTransformer, DTConfig
from baselines.pssa import PSSA, PSSAConfig
from sdmb.models.methods import Batch, Dims

DIMS = Dims(state_dim=11, action_dim=3, max_episode_steps=1000)


# ------------------------------------------------------------------------------------------------
# A straightforward port of DSFormer's PSSA (Wei-Nijuan/DecisionSpikeFormer,
# gym/models/decision_spikeformer_pssa.py, attn_type 3, norm_type 3): per-step LIF with autograd,
# permuted LN/BN modules, separate q/k/v, the positional einsum over heads. Only for reference.

THRESH, LENS = 0.5, 0.5


class ActFun(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u):
        ctx.save_for_backward(u)
        return (u > THRESH).to(u.dtype)

    @staticmethod
    def backward(ctx, g):
        (u,) = ctx.saved_tensors
        return g * ((u - THRESH).abs() < LENS).to(g.dtype) / (2 * LENS)


class LIFNode(nn.Module):
    def forward(self, x):  # [T, B, L, D]
        mem = x[0]
        spike = ActFun.apply(mem)
        outputs = [spike]
        for t in range(1, x.shape[0]):
            mem = mem * 0.25 * (1 - spike.detach()) + x[t]
            spike = ActFun.apply(mem)
            outputs.append(spike)
        return torch.stack(outputs, dim=0)


class LN(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.ln = nn.LayerNorm(dim)

    def forward(self, x):  # T B L D
        x = self.ln(x.permute(2, 1, 0, 3).contiguous())  # L B T D
        return x.permute(2, 1, 0, 3).contiguous()


class BN(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.bn = nn.BatchNorm2d(dim)

    def forward(self, x):
        return self.bn(x.permute(0, 3, 2, 1)).permute(0, 3, 2, 1)  # statistics over T, L, B


class NaivePTNorm(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.norm1, self.norm2 = LN(dim), BN(dim)
        self.lam = 1.0

    def forward(self, x):
        if self.training:
            return self.lam * self.norm1(x) + (1 - self.lam) * self.norm2(x)
        return self.norm2(x)


class NaiveAttention(nn.Module):
    def __init__(self, dim, seq_len, window_size=8, heads=1):
        super().__init__()
        self.heads = heads
        self.q_m, self.k_m, self.v_m = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.q_ln, self.k_ln, self.v_ln = NaivePTNorm(dim), NaivePTNorm(dim), NaivePTNorm(dim)
        self.q_lif, self.k_lif, self.v_lif, self.attn_lif, self.first_lif = (LIFNode() for _ in range(5))
        self.last_m, self.last_ln = nn.Linear(dim, dim), NaivePTNorm(dim)
        self.pos_bias = nn.Parameter(torch.ones(seq_len, seq_len))
        ones = torch.ones(seq_len, seq_len, dtype=torch.bool)
        self.register_buffer("local_mask", torch.triu(torch.tril(ones, window_size - 1), -window_size + 1))

    def forward(self, x, attention_mask):  # T B L D
        L = x.size(2)
        pos_bias = (self.pos_bias[:L, :L] * self.local_mask[:L, :L]).unsqueeze(0).unsqueeze(0)
        causal = torch.tril(torch.ones(L, L, device=x.device)).view(1, 1, L, L)
        pos_bias = pos_bias.masked_fill(causal == 0, 0)
        pos_bias = pos_bias.masked_fill(attention_mask.view(x.shape[1], -1)[:, None, None, :] == 0, 0)
        x = self.first_lif(x)
        T, B, L, D = x.shape
        H = self.heads
        q = self.q_lif(self.q_ln(self.q_m(x)))
        q = q.reshape(T, B, L, H, D // H).permute(0, 1, 3, 2, 4).contiguous()
        q = q.permute(1, 2, 3, 0, 4).reshape(B, H, L, T * D // H)
        k = self.k_lif(self.k_ln(self.k_m(x)))
        v = self.v_lif(self.v_ln(self.v_m(x)))
        kv = (k * v).reshape(T, B, L, H, D // H).permute(1, 3, 2, 0, 4).reshape(B, H, L, T * D // H)
        attn = torch.einsum("bhij,bhjd->bhid", pos_bias, kv)
        x = (q * attn).reshape(B, H, L, T, D // H).permute(3, 0, 2, 1, 4).reshape(T, B, L, D)
        return self.last_ln(self.last_m(self.attn_lif(x)))


class NaiveMLP(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1, self.ln1, self.lif1 = nn.Linear(dim, hidden), NaivePTNorm(hidden), LIFNode()
        self.fc2, self.ln2, self.lif2 = nn.Linear(hidden, dim), NaivePTNorm(dim), LIFNode()

    def forward(self, x):
        return self.ln2(self.fc2(self.lif2(self.ln1(self.fc1(self.lif1(x))))))


class NaiveBlock(nn.Module):
    def __init__(self, dim, seq_len, window_size):
        super().__init__()
        self.attn, self.mlp = NaiveAttention(dim, seq_len, window_size), NaiveMLP(dim, 4 * dim)

    def forward(self, x, attention_mask):
        x = x + self.attn(x, attention_mask)
        return x + self.mlp(x)


class NaivePSSA(nn.Module):
    def __init__(self, config: PSSAConfig, dims: Dims):
        super().__init__()
        D, K = config.embed_dim, config.context_length
        self.T = config.time_steps
        self.embed = nn.Linear(dims.state_dim + dims.action_dim + 1, D)
        self.embed_ln = nn.LayerNorm(D)
        self.blocks = nn.ModuleList([NaiveBlock(D, K, config.attn_band + 1) for _ in range(config.n_layer)])
        self.last_ln = NaivePTNorm(D)
        self.predict_action = nn.Sequential(nn.Linear(D, dims.action_dim), nn.Tanh())

    def forward(self, states, actions, returns_to_go, timesteps, attention_mask):
        actions = torch.cat([torch.zeros_like(actions[:, 0:1]), actions[:, :-1]], dim=1)
        x = self.embed_ln(self.embed(torch.cat([states, actions, returns_to_go], dim=-1)))
        x = x.repeat(self.T, 1, 1, 1)  # T B L D
        for block in self.blocks:
            x = block(x, attention_mask)
        return self.predict_action(self.last_ln(x).mean(0))

    def set_lambda(self, lam):
        for m in self.modules():
            if isinstance(m, NaivePTNorm):
                m.lam = lam

    def load_from(self, model: PSSA) -> "NaivePSSA":
        """Copy the optimised model's weights (fused q|k|v split back into three)."""

        def ptnorm(naive: NaivePTNorm, norm, chunk=slice(None)):
            naive.norm1.ln.weight.copy_(norm.ln_weight[chunk]), naive.norm1.ln.bias.copy_(norm.ln_bias[chunk])
            for name in ("weight", "bias", "running_mean", "running_var"):
                getattr(naive.norm2.bn, name).copy_(getattr(norm.bn, name)[chunk])

        def linear(naive: nn.Linear, lin: nn.Linear, chunk=slice(None)):
            naive.weight.copy_(lin.weight[chunk]), naive.bias.copy_(lin.bias[chunk])

        with torch.no_grad():
            linear(self.embed, model.embed)
            self.embed_ln.load_state_dict(model.embed_ln.state_dict())
            D = model.config.embed_dim
            for naive, ours in zip(self.blocks, model.blocks):
                for i, (lin, norm) in enumerate([("q_m", "q_ln"), ("k_m", "k_ln"), ("v_m", "v_ln")]):
                    linear(getattr(naive.attn, lin), ours.attn.qkv, slice(i * D, (i + 1) * D))
                    ptnorm(getattr(naive.attn, norm), ours.attn.qkv_norm, slice(i * D, (i + 1) * D))
                linear(naive.attn.last_m, ours.attn.proj)
                ptnorm(naive.attn.last_ln, ours.attn.proj_norm)
                naive.attn.pos_bias.copy_(ours.attn.pos_bias)
                linear(naive.mlp.fc1, ours.mlp.fc1), ptnorm(naive.mlp.ln1, ours.mlp.norm1)
                linear(naive.mlp.fc2, ours.mlp.fc2), ptnorm(naive.mlp.ln2, ours.mlp.norm2)
            ptnorm(self.last_ln, model.final_norm)
            linear(self.predict_action[0], model.head)
        return self


# ------------------------------------------------------------------------------------------------


def make_batch(B: int, K: int, padded_windows: int = 3, seed: int = 0, dtype=torch.float32) -> Batch:
    """Random windows, a few left-padded as the sampler makes them at trajectory starts."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, K, dtype=dtype)
    for b in range(padded_windows):
        mask[b, : 2 + 5 * b] = 0.0
    return Batch(
        states=torch.randn(B, K, DIMS.state_dim, generator=g, dtype=dtype) * mask[..., None],
        actions=(torch.rand(B, K, DIMS.action_dim, generator=g, dtype=dtype) * 2 - 1) * mask[..., None],
        rewards=torch.zeros(B, K, dtype=dtype),
        returns_to_go=torch.rand(B, K, 1, generator=g, dtype=dtype) * 3 * mask[..., None],
        timesteps=(torch.arange(K).expand(B, K) + torch.randint(0, 900, (B, 1), generator=g)) * mask.long(),
        mask=mask,
    )


def reference_forward(model, batch):
    return model(batch.states, batch.actions, batch.returns_to_go, batch.timesteps, batch.mask)


@pytest.mark.parametrize("mode, lam", [("train", 1.0), ("train", 0.3), ("train", 0.0), ("eval", 0.0)])
def test_optimised_pssa_equals_the_straightforward_port(mode, lam):
    """Same weights, float64 (no spike can flip on rounding): same actions and same gradients."""
    torch.manual_seed(0)
    config = PSSAConfig(context_length=12, embed_dim=24, n_layer=2, attn_band=4)
    ours = PSSA(config, DIMS).double()
    with torch.no_grad():  # non-trivial norms, positional matrix and running statistics
        for name, p in ours.named_parameters():
            if "pos_bias" in name:
                p.uniform_(0.2, 1.5)
            elif p.ndim == 1 and ("bn" in name or "ln_" in name):
                p.uniform_(0.3, 1.2) if "weight" in name else p.uniform_(-0.3, 0.3)
        for m in ours.modules():
            if isinstance(m, nn.BatchNorm1d):
                m.running_mean.uniform_(-0.2, 0.2), m.running_var.uniform_(0.5, 2.0)
    naive = NaivePSSA(config, DIMS).double().load_from(ours)
    ours.train(mode == "train"), naive.train(mode == "train")
    ours.set_progress(config.norm_warmup_fraction * (1 - lam)), naive.set_lambda(lam)
    batch = make_batch(B=5, K=12, padded_windows=2, dtype=torch.float64)
    a_ours, a_naive = reference_forward(ours, batch), reference_forward(naive, batch)
    torch.testing.assert_close(a_ours, a_naive, rtol=1e-10, atol=1e-10)
    assert a_ours.std() > 0.01
    if mode == "train":
        (a_ours * batch.mask[..., None]).sum().backward()
        (a_naive * batch.mask[..., None]).sum().backward()
        b0 = ours.blocks[0]
        attn = naive.blocks[0].attn
        qkv_grad = torch.cat([attn.q_m.weight.grad, attn.k_m.weight.grad, attn.v_m.weight.grad])
        torch.testing.assert_close(b0.attn.qkv.weight.grad, qkv_grad, rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(b0.mlp.fc1.weight.grad, naive.blocks[0].mlp.fc1.weight.grad, rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(b0.attn.pos_bias.grad, naive.blocks[0].attn.pos_bias.grad, rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(ours.embed.weight.grad, naive.embed.weight.grad, rtol=1e-8, atol=1e-10)
        assert ours.embed.weight.grad.abs().sum() > 0
        for m_ours, m_naive in [(b0.mlp.norm1.bn, naive.blocks[0].mlp.ln1.norm2.bn)]:
            torch.testing.assert_close(m_ours.running_mean, m_naive.running_mean)
            torch.testing.assert_close(m_ours.running_var, m_naive.running_var)


# ------------------------------------------------------------------------------------------------
# Benchmarks at the reference sizes


def build(name: str):
    if name == "dt":
        return DecisionTransformer(DTConfig(), DIMS)
    if name == "pssa_naive":
        return NaivePSSA(PSSAConfig(), DIMS)
    return PSSA(PSSAConfig(), DIMS)


def train_step(model, batch: Batch, bf16: bool, progress: float = 0.5):
    """forward + backward + AdamW step, as the trainer does (PTNorm past its warm-up: pure BN)."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    if isinstance(model, NaivePSSA):
        model.set_lambda(0.0)

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            if isinstance(model, NaivePSSA):
                predicted = reference_forward(model, batch).float()
                m = batch.mask[..., None]
                loss = (((predicted - batch.actions) ** 2) * m).sum() / (m.sum() * DIMS.action_dim)
            else:
                loss, _ = model.loss(batch, progress)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.25)
        optimizer.step()

    return step


TRAIN_CASES = ["dt", "dt-bf16", "pssa", "pssa-bf16", "pssa_naive"]


@pytest.mark.parametrize("case", TRAIN_CASES)
def test_bench_train_step(benchmark, case):
    name, _, precision = case.partition("-")
    torch.manual_seed(0)
    model = build(name).train()
    step = train_step(model, make_batch(64, 20), bf16=precision == "bf16")
    if not benchmark.disabled:
        step()  # warm-up: allocations, AdamW state
    benchmark.group = "train step (batch 64, K 20)"
    benchmark.extra_info["threads"] = torch.get_num_threads()
    benchmark.pedantic(step, rounds=5, iterations=1, warmup_rounds=1)


@pytest.mark.parametrize("name", ["dt", "pssa", "pssa_naive"])
def test_bench_inference(benchmark, name):
    torch.manual_seed(0)
    model = build(name).eval()
    batch = make_batch(10, 20, padded_windows=2)
    if isinstance(model, NaivePSSA):
        call = lambda: reference_forward(model, batch)[:, -1]  # noqa: E731
    else:
        args = (batch.states, batch.actions, batch.returns_to_go, batch.timesteps, batch.mask)
        call = lambda: model.act(*args)  # noqa: E731
    with torch.no_grad():
        assert call().shape == (10, DIMS.action_dim)
        benchmark.group = "inference (act, N = 10 contexts, K 20)"
        benchmark.extra_info["threads"] = torch.get_num_threads()
        benchmark.pedantic(call, rounds=20, iterations=1, warmup_rounds=2)
