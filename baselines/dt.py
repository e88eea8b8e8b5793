"""Decision Transformer (Chen et al. 2021), as in the reference code `kzl/decision-transformer`,
`gym/decision_transformer/models/decision_transformer.py` + `trajectory_gpt2.py`.

Tokens (R_1, s_1, a_1, R_2, s_2, a_2, ...): 3K tokens, a learned timestep embedding added to
each, LayerNorm on the embeddings, causal pre-LN GPT-2 blocks, the action predicted from each
state token with tanh, MSE on the real (unpadded) steps. The blocks are written here in
nanoGPT's size with `scaled_dot_product_attention` (no `transformers` dependency).

Under the trainer's bf16 autocast (`TrainConfig.bf16`) the matmuls and attention run in bf16;
the residual stream and the head stay float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from sdmb.core.schema import Count, NonNegative, Number, Text
from sdmb.models.helpers import eval_mode, masked_mse
from sdmb.models.methods import Batch, Dims, MethodSpec, PolicyModel, register


@dataclass
class DTConfig:
    context_length: Count = 20  # K: 3K tokens
    embed_dim: Count = 128
    n_layer: Count = 3
    n_head: Count = 1
    mlp_ratio: Count = 4  # n_inner = 4 * embed_dim in the reference
    dropout: NonNegative = 0.1  # embedding, attention and residual dropout (GPT-2's embd/attn/resid_pdrop)
    activation: Text = "relu"  # the reference's --activation_function default (GPT-2's own is gelu)
    pad_attention_bias: Number = -1e4  # added to scores of padded keys, as HF GPT-2's attention_mask

    def __post_init__(self) -> None:  # combinations params.yaml's per-key checks cannot see
        if self.embed_dim % self.n_head:
            raise ValueError(f"embed_dim ({self.embed_dim}) must be a multiple of n_head ({self.n_head}): "
                             "each head takes an equal share of it")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), not {self.dropout}")


ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU, "tanh": nn.Tanh}


class CausalSelfAttention(nn.Module):
    def __init__(self, config: DTConfig):
        super().__init__()
        assert config.embed_dim % config.n_head == 0
        self.n_head = config.n_head
        self.c_attn = nn.Linear(config.embed_dim, 3 * config.embed_dim)
        self.c_proj = nn.Linear(config.embed_dim, config.embed_dim)
        self.attn_dropout = config.dropout
        self.resid_dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None) -> torch.Tensor:  # [B, L, D]
        B, L, D = x.shape
        q, k, v = self.c_attn(x).split(D, dim=2)
        q, k, v = (t.view(B, L, self.n_head, D // self.n_head).transpose(1, 2) for t in (q, k, v))  # [B, H, L, D/H]
        y = F.scaled_dot_product_attention(
            q, k, v,
            attn_mask=attn_mask,
            dropout_p=self.attn_dropout if self.training else 0.0,
            is_causal=attn_mask is None,  # scale 1/sqrt(D/H), as GPT-2's scale=True
        )
        y = y.transpose(1, 2).reshape(B, L, D)
        return self.resid_dropout(self.c_proj(y))


class MLP(nn.Module):
    def __init__(self, config: DTConfig):
        super().__init__()
        self.c_fc = nn.Linear(config.embed_dim, config.mlp_ratio * config.embed_dim)
        self.act = ACTIVATIONS[config.activation]()
        self.c_proj = nn.Linear(config.mlp_ratio * config.embed_dim, config.embed_dim)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.c_proj(self.act(self.c_fc(x))))


class Block(nn.Module):
    """GPT-2 block: pre-LN attention and MLP, each with a residual."""

    def __init__(self, config: DTConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.embed_dim)
        self.attn = CausalSelfAttention(config)
        self.ln_2 = nn.LayerNorm(config.embed_dim)
        self.mlp = MLP(config)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), attn_mask)
        return x + self.mlp(self.ln_2(x))


class DecisionTransformer(PolicyModel):
    def __init__(self, config: DTConfig, dims: Dims):
        super().__init__()
        if config.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, not '{config.activation}'")
        self.config = config
        self.context_length = config.context_length
        self.max_timestep = dims.max_episode_steps
        D = config.embed_dim
        self.embed_timestep = nn.Embedding(dims.max_episode_steps, D)
        self.embed_return = nn.Linear(1, D)
        self.embed_state = nn.Linear(dims.state_dim, D)
        self.embed_action = nn.Linear(dims.action_dim, D)
        self.embed_ln = nn.LayerNorm(D)  # LayerNorm and dropout on the embeddings, as in the reference
        self.drop = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList([Block(config) for _ in range(config.n_layer)])
        self.ln_f = nn.LayerNorm(D)
        self.predict_action = nn.Linear(D, dims.action_dim)
        # GPT-2's init (trajectory_gpt2's GPT2PreTrainedModel._init_weights: N(0, 0.02), no scaled
        # c_proj) on the transformer only; the reference's embeddings and head keep PyTorch's default.
        for module in [*self.blocks.modules(), self.ln_f]:
            if isinstance(module, nn.Linear):
                nn.init.normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def attention_mask(self, mask: torch.Tensor) -> torch.Tensor | None:
        """[B, 1, 3L, 3L] additive mask: -inf above the diagonal, pad_attention_bias on padded keys."""
        if bool(mask.all()):
            return None  # SDPA's is_causal fast path
        L3 = 3 * mask.shape[1]
        causal = torch.ones(L3, L3, dtype=torch.bool, device=mask.device).tril()
        bias = torch.zeros(L3, L3, device=mask.device).masked_fill(~causal, float("-inf"))  # [3L, 3L]
        padded = (1.0 - mask).repeat_interleave(3, dim=1) * self.config.pad_attention_bias  # [B, 3L]
        # the key itself is never -inf, so padded query rows stay finite (they are never read)
        return bias + padded[:, None, None, :]

    def forward(
        self,
        states: torch.Tensor,  # [B, L, S]
        actions: torch.Tensor,  # [B, L, A]
        returns_to_go: torch.Tensor,  # [B, L, 1]
        timesteps: torch.Tensor,  # [B, L]
        mask: torch.Tensor,  # [B, L]
    ) -> torch.Tensor:  # [B, L, A] actions in [-1, 1], predicted from each state token
        B, L, _ = states.shape
        D = self.config.embed_dim
        time = self.embed_timestep(timesteps.clamp(0, self.max_timestep - 1))  # [B, L, D]
        r = self.embed_return(returns_to_go) + time  # time embeddings are added to every token, as in the reference
        s = self.embed_state(states) + time
        a = self.embed_action(actions) + time
        tokens = torch.stack((r, s, a), dim=2)  # [B, L, 3, D]
        tokens = tokens.reshape(B, 3 * L, D)  # [B, 3L, D]: (R_1, s_1, a_1, R_2, ...)
        x = self.drop(self.embed_ln(tokens)).to(self.ln_f.weight.dtype)  # float32 residual stream under bf16 autocast
        attn_mask = self.attention_mask(mask)  # autocast casts it with q, k, v
        for block in self.blocks:
            x = block(x, attn_mask)
        x = self.ln_f(x).reshape(B, L, 3, D)[:, :, 1]  # s_t's token: a_t sees R_<=t, s_<=t, a_<t
        with torch.autocast(x.device.type, enabled=False):  # the head (tiny) in float32 under autocast
            return torch.tanh(self.predict_action(x.to(self.predict_action.weight.dtype)))

    def predict_actions(self, batch: Batch) -> torch.Tensor:  # [B, K, A]
        return self(batch.states, batch.actions, batch.returns_to_go, batch.timesteps, batch.mask)

    def loss(self, batch: Batch, progress: float) -> tuple[torch.Tensor, dict[str, float]]:
        predicted = self.predict_actions(batch)
        loss = masked_mse(predicted, batch.actions, batch.mask)
        return loss, {"action_loss": loss.item()}

    @torch.no_grad()
    def act(self, states, actions, returns_to_go, timesteps, mask) -> torch.Tensor:  # [N, A]
        with eval_mode(self):
            return self(states, actions, returns_to_go, timesteps, mask)[:, -1]


register(
    MethodSpec(
        name="dt",
        config_cls=DTConfig,
        build=DecisionTransformer,
        spiking=False,
        description="Decision Transformer (GPT-2 blocks, 3K tokens)",
        display_name="DT",
        order=2,
        paper_name="DT",
        energy=True,  # table 4's dense reference
        # (work, seconds) per training step at the smoke, quick and reference sizes (sdmb/pipeline/resources.py says how)
        step_seconds=((29_124_480, 0.0078), (105_965_440, 0.0317), (929_304_320, 0.393)),
        sources=("baselines/dt.py",),
    )
)
