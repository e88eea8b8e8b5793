"""PSSA: DSFormer's spiking Decision Transformer with positional spiking self-attention
(Huang et al., CVPR 2025; reference code `Wei-Nijuan/DecisionSpikeFormer`,
`gym/models/decision_spikeformer_pssa.py`, run by `gym/gym.sh` with `model_type=pssa`).

One token per step, Linear([s_t, a_{t-1}, R_t]) + LayerNorm, repeated over T time steps; each
block is x += Attn(x); x += MLP(x) on [T, B, K, D] with LIF neurons (sdmb.models.spiking.LIF) in front
of every weight layer, so every matmul inside the blocks reads spikes:

    Attn: s = LIF(x); Q, K, V = LIF(PTNorm(W_{q,k,v} s))
          attn_i = sum_j P_ij (K_j * V_j),  P = learnable [K, K] (init 1) * causal * band |i-j| <= 7
          out = PTNorm(W_o LIF(Q * attn))                                  (no softmax, no QK^T)
    MLP:  PTNorm(fc2 LIF(PTNorm(fc1 LIF(x))))                               (fc1: D -> 4D)

then a final PTNorm, the mean over T, and Linear + tanh. Sizes are the reference run's
(gym.sh: embed 256; experiment.py: 3 layers, K 20; the model: T 4, window 8).

Where this departs from the reference (mathematics unchanged unless said):
- q_m | k_m | v_m are one Linear(D, 3D) (`qkv`) with one PTNorm over three feature groups:
  the same function and the same per-layer LN/BN as three separate ones, one matmul instead of three.
- The reference's heads are a reshape only (its positional matrix is shared by all heads), so
  there is no n_head here.
- Padded keys are dropped by folding the key mask into P ([B, K, K]), as the reference masks pos_bias.
- a_{t-1} of the first real step is 0 (the reference feeds the padding value: -10 in training,
  0 at evaluation). Our sampler and evaluator both pad with zeros, so this is only a guarantee.
- `bn_real_tokens_only` (default off, as the reference): on, BatchNorm's batch statistics come
  from real tokens only, so padded slots can never reach a real token; it gathers and scatters
  rows in every norm: +17% (fp32) to +23% (bf16) per training step, for ~1-5% of tokens.
- The reference builds `embed_timestep` but never adds it; `timestep_embedding` (default off) adds it.
- `train_neurons` (default off: DSFormer's released LIF has the constants decay 0.25, threshold 0.5)
  trains each LIF layer's decay and threshold with the weights, as the SDMB paper's Algorithm 1
  does (sdmb.models.spiking.LIF); it starts from the constants, so step 0 is the same model.

Speed (same function as the straightforward port, checked in tests/benchmarks): LIF is one
autograd Function with fused kernels (sdmb/models/spiking.py); norms act on the last dim (no permute
copies) and skip the branch whose weight is 0; Linear layers see [T*B*K, D] in one matmul; the
positional attention is one batched [K, K] @ [K, D] matmul. Under the trainer's bf16 autocast
(`TrainConfig.bf16`; spikes are exact in bf16) the residual stream and the head stay float32.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import nn

from sdmb.core.schema import Bool, Count, NonNegative, NonNegativeInt
from sdmb.models.helpers import eval_mode, masked_mse
from sdmb.models.methods import Batch, Dims, MethodSpec, PolicyModel, register
from sdmb.models.spiking import LIF, PTNorm, set_progress


@dataclass
class PSSAConfig:
    context_length: Count = 20  # K
    embed_dim: Count = 256  # D (gym.sh --embed_dim=256)
    n_layer: Count = 3  # experiment.py default
    time_steps: Count = 4  # T: the token sequence is repeated T times
    mlp_ratio: Count = 4  # fc1: D -> 4D
    attn_band: NonNegativeInt = 7  # query i reads keys j with 0 <= i - j <= attn_band (reference window_size 8)
    norm_warmup_fraction: NonNegative = 0.1  # PTNorm: LN -> BN over the first 10% of training (warmup_ratio)
    lif_decay: NonNegative = 0.25
    lif_threshold: NonNegative = 0.5
    surrogate_width: NonNegative = 0.5  # rectangular surrogate on |u - threshold| < width, height 1/(2 width)
    train_neurons: Bool = False  # Algorithm 1: each LIF layer's decay and threshold trained from the values above
    timestep_embedding: Bool = False  # the reference builds it but never adds it
    bn_real_tokens_only: Bool = False  # True: BN statistics skip padded slots (the reference counts them)


def make_lif(config: PSSAConfig) -> LIF:
    return LIF(config.lif_decay, config.lif_threshold, config.surrogate_width, trainable=config.train_neurons)


class Masks:
    """Padding, prepared once per forward for every layer: key mask for P, real rows for BN."""

    def __init__(self, mask: torch.Tensor, T: int, real_rows_for_bn: bool):  # mask [B, K], 1 = real
        self.keys: torch.Tensor | None = None  # [B, 1, K]: multiplies P's columns
        self.rows: torch.Tensor | None = None  # indices into x.reshape(-1, D) of x [T, B, K, D]
        if bool(mask.all()):
            return
        self.keys = mask[:, None, :]
        if real_rows_for_bn:
            real = mask.reshape(-1).nonzero().squeeze(1)  # [R] over B*K
            offsets = torch.arange(T, device=mask.device) * mask.numel()  # [T]
            self.rows = (offsets[:, None] + real[None, :]).reshape(-1)  # [T * R]


class PositionalSpikingAttention(nn.Module):
    """PSSA: attn_i = sum_j P_ij (K_j * V_j), computed as one [K, K] @ [K, D] matmul per (t, b)."""

    def __init__(self, config: PSSAConfig):
        super().__init__()
        D, K = config.embed_dim, config.context_length
        self.first_lif = make_lif(config)
        self.qkv = nn.Linear(D, 3 * D)  # q_m | k_m | v_m
        self.qkv_norm = PTNorm(3 * D, config.norm_warmup_fraction, groups=3)  # q_ln | k_ln | v_ln
        self.q_lif, self.k_lif, self.v_lif = make_lif(config), make_lif(config), make_lif(config)
        self.attn_lif = make_lif(config)
        self.proj = nn.Linear(D, D)  # last_m
        self.proj_norm = PTNorm(D, config.norm_warmup_fraction)  # last_ln
        self.proj_norm.is_shortcut = True  # feeds the residual: init scale threshold / sqrt(2)
        self.pos_bias = nn.Parameter(torch.ones(K, K))  # P, init ones as the reference
        lag = torch.arange(K)[:, None] - torch.arange(K)[None, :]  # i - j
        band = (lag >= 0) & (lag <= config.attn_band)  # causal * local
        self.register_buffer("band", band.float(), persistent=False)

    def forward(self, x: torch.Tensor, masks: Masks) -> torch.Tensor:  # [T, B, L, D]
        T, B, L, D = x.shape
        s = self.first_lif(x)  # [T, B, L, D] spikes
        q, k, v = self.qkv_norm(self.qkv(s), masks.rows).chunk(3, dim=-1)  # 3 x [T, B, L, D]
        q, k, v = self.q_lif(q), self.k_lif(k), self.v_lif(v)
        P = self.pos_bias[:L, :L] * self.band[:L, :L]  # [L, L]
        if masks.keys is not None:
            P = P * masks.keys  # [B, L, L]: padded keys contribute nothing
        P = P.expand(T, B, L, L).reshape(T * B, L, L)  # small; bmm avoids matmul's transposed copies of k * v
        attn = torch.bmm(P, (k * v).view(T * B, L, D)).view(T, B, L, D)  # attn_i = sum_j P_ij k_j v_j
        return self.proj_norm(self.proj(self.attn_lif(q * attn)), masks.rows)


class SpikingMLP(nn.Module):
    def __init__(self, config: PSSAConfig):
        super().__init__()
        D, H = config.embed_dim, config.mlp_ratio * config.embed_dim
        self.lif1 = make_lif(config)
        self.fc1 = nn.Linear(D, H)
        self.norm1 = PTNorm(H, config.norm_warmup_fraction)  # ln1
        self.lif2 = make_lif(config)  # the hidden layer: SDMB's default bottleneck Z
        self.fc2 = nn.Linear(H, D)
        self.norm2 = PTNorm(D, config.norm_warmup_fraction)  # ln2
        self.norm2.is_shortcut = True  # feeds the residual: init scale threshold / sqrt(2)

    def forward(self, x: torch.Tensor, masks: Masks) -> torch.Tensor:  # [T, B, L, D]
        h = self.norm1(self.fc1(self.lif1(x)), masks.rows)  # [T, B, L, 4D]
        return self.norm2(self.fc2(self.lif2(h)), masks.rows)


class SpikingBlock(nn.Module):
    def __init__(self, config: PSSAConfig):
        super().__init__()
        self.attn = PositionalSpikingAttention(config)
        self.mlp = SpikingMLP(config)

    def forward(self, x: torch.Tensor, masks: Masks) -> torch.Tensor:
        x = x + self.attn(x, masks)
        return x + self.mlp(x, masks)


def lif_layer_names(n_layer: int) -> list[str]:
    """The path of every LIF layer of a PSSA model with `n_layer` blocks (what SDMB's bottleneck_layer may name)."""
    return [f"blocks.{i}.{name}" for i in range(n_layer) for name in _block_lif_names()]


@functools.cache
def _block_lif_names() -> tuple[str, ...]:
    """One block's LIF layers, read from a block built once at the smallest width (the names do not
    depend on any setting) and outside the random streams, so a config check draws nothing a run would."""
    with torch.random.fork_rng(devices=[]):
        block = SpikingBlock(PSSAConfig(embed_dim=1, context_length=1))
    return tuple(name for name, module in block.named_modules() if isinstance(module, LIF))


class PSSA(PolicyModel):
    """DSFormer's PSSA model behind the PolicyModel interface.

    `predict_actions(batch)` -> [B, K, A] post-tanh actions in [-1, 1] (a_t from the token of step t,
    which saw s_<=t, a_<t, R_<=t). `encode(...)` -> [B, K, D] features before the head.
    `loss(batch, progress)` = masked MSE, after `set_progress(progress)` for PTNorm.
    SDMB subclasses this and reads `default_bottleneck_layer` with `sdmb.models.spiking.capture_spikes`.
    """

    BOTTLENECK_LAYER = "blocks.{last}.mlp.lif2"  # the last block's MLP hidden LIF layer (4D wide)

    def __init__(self, config: PSSAConfig, dims: Dims):
        super().__init__()
        self.config = config
        self.context_length = config.context_length
        self.max_timestep = dims.max_episode_steps
        D = config.embed_dim
        self.embed = nn.Linear(dims.state_dim + dims.action_dim + 1, D)  # [s_t, a_{t-1}, R_t] -> one token
        self.embed_timestep = nn.Embedding(dims.max_episode_steps, D) if config.timestep_embedding else None
        self.embed_ln = nn.LayerNorm(D)
        self.blocks = nn.ModuleList([SpikingBlock(config) for _ in range(config.n_layer)])
        self.final_norm = PTNorm(D, config.norm_warmup_fraction)  # new_spikformer.last_ln
        self.head = nn.Linear(D, dims.action_dim)  # + tanh
        self._init_weights(config.lif_threshold)

    def _init_weights(self, threshold: float) -> None:
        """DSFormer's `new_spikformer._init_weights`, on the blocks and the final norm only.

        Linear N(0, 0.02) with zero bias; norm scales = threshold (0.5), and threshold / sqrt(2) on
        the two norms that feed a residual ("we use at most 2 branches"); the embedding, its
        LayerNorm and the head keep PyTorch's default init, as in the reference.
        """
        for module in [*self.blocks.modules(), self.final_norm]:
            if isinstance(module, nn.Linear):
                nn.init.normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
            elif isinstance(module, PTNorm):
                scale = threshold / math.sqrt(2.0) if getattr(module, "is_shortcut", False) else threshold
                for weight, bias in ((module.ln_weight, module.ln_bias), (module.bn.weight, module.bn.bias)):
                    nn.init.constant_(weight, scale)
                    nn.init.zeros_(bias)

    @property
    def default_bottleneck_layer(self) -> str:
        return self.BOTTLENECK_LAYER.format(last=len(self.blocks) - 1)

    def set_progress(self, progress: float) -> None:
        set_progress(self, progress)

    def encode(
        self,
        states: torch.Tensor,  # [B, L, S]
        actions: torch.Tensor,  # [B, L, A]; a_t itself is never read for step t
        returns_to_go: torch.Tensor,  # [B, L, 1]
        timesteps: torch.Tensor,  # [B, L]
        mask: torch.Tensor,  # [B, L]
    ) -> torch.Tensor:  # [B, L, D]
        B, L, _ = states.shape
        T = self.config.time_steps
        previous = torch.cat([torch.zeros_like(actions[:, :1]), (actions * mask[..., None])[:, :-1]], dim=1)  # a_{t-1}
        tokens = self.embed(torch.cat([states, previous, returns_to_go], dim=-1))  # [B, L, D]
        if self.embed_timestep is not None:
            tokens = tokens + self.embed_timestep(timesteps.clamp(0, self.max_timestep - 1))
        x = self.embed_ln(tokens).to(self.head.weight.dtype)  # under bf16 autocast the residual stream stays float32
        x = x.expand(T, *tokens.shape)  # [T, B, L, D]: the same input at every time step
        masks = Masks(mask, T, self.config.bn_real_tokens_only and self.training)
        for block in self.blocks:
            x = block(x, masks)
        return self.final_norm(x, masks.rows).mean(0)  # [B, L, D]: mean over T

    def forward(self, states, actions, returns_to_go, timesteps, mask) -> torch.Tensor:  # [B, L, A] in [-1, 1]
        features = self.encode(states, actions, returns_to_go, timesteps, mask)
        with torch.autocast(features.device.type, enabled=False):  # the head (tiny) in float32 under autocast
            return torch.tanh(self.head(features.to(self.head.weight.dtype)))

    def predict_actions(self, batch: Batch) -> torch.Tensor:  # [B, K, A] post-tanh
        return self(batch.states, batch.actions, batch.returns_to_go, batch.timesteps, batch.mask)

    def action_loss(self, predicted: torch.Tensor, batch: Batch) -> torch.Tensor:
        return masked_mse(predicted, batch.actions, batch.mask)

    def loss(self, batch: Batch, progress: float) -> tuple[torch.Tensor, dict[str, float]]:
        self.set_progress(progress)
        loss = self.action_loss(self.predict_actions(batch), batch)
        return loss, {"action_loss": loss.item()}

    @torch.no_grad()
    def act(self, states, actions, returns_to_go, timesteps, mask) -> torch.Tensor:  # [N, A]
        with eval_mode(self):
            return self(states, actions, returns_to_go, timesteps, mask)[:, -1]


register(
    MethodSpec(
        name="pssa",
        config_cls=PSSAConfig,
        build=PSSA,
        spiking=True,
        description="DSFormer's spiking transformer with positional spiking self-attention",
        display_name="PSSA",
        order=3,
        paper_name="PSSA",
        # (work, seconds) per training step at the smoke, quick and reference sizes (sdmb/pipeline/resources.py says how)
        step_seconds=((37_455_360, 0.0109), (271_019_520, 0.0527), (12_295_470_080, 0.927)),
        sources=("baselines/pssa.py", "sdmb/models/spiking.py"),
    )
)
