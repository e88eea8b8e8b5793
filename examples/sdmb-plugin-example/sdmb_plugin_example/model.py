"""A spiking MLP policy: the smallest spiking method that goes through every sdmb stage.

The input of one step, [s_t, R_t] (RvS-style return conditioning; BC-style on s_t alone with
`condition_on_returns: false`), is embedded once and repeated over T time steps, as PSSA does;
then n_hidden layers of LIF -> Linear -> LayerNorm, a last LIF, and the head on its spikes:

    x = LN(embed([s_t, R_t]))                      [N, D]      real input: MACs
    x = x repeated T times                         [T, N, D]
    x = LN(fc_i(LIF_i(x)))   for each hidden layer [T, N, D]   fc_i reads spikes: SOPs
    a = tanh(mean_T head(LIF_out(x)))              [N, A]      head reads spikes: SOPs

Every LIF is an `sdmb.models.spiking.LIF` registered as a submodule, so the shared firing-rate recorder
and the energy counter find it; each Linear after a LIF sees only 0/1 inputs, so the counter
charges it accumulates (SOPs), not multiply-accumulates. LayerNorm is not counted (as in the
paper); PSSA uses PTNorm instead, whose BatchNorm at evaluation is a per-feature affine map.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from sdmb.core.schema import Bool, Count, NonNegative
from sdmb.models.methods import Batch, Dims, PolicyModel
from sdmb.models.spiking import LIF


@dataclass
class SpikingMLPConfig:
    """params.yaml `methods.spiking-mlp.model`; an unknown key there is refused by name, and a value
    outside the range its type declares (sdmb.core.schema: Count >= 1, NonNegative >= 0) by its path."""

    hidden_dim: Count = 256  # D
    n_hidden: Count = 2  # LIF -> Linear -> LayerNorm layers
    time_steps: Count = 4  # T: the embedded input is repeated T times
    condition_on_returns: Bool = True  # input [s_t, R_t] and evaluation at every target return
    lif_decay: NonNegative = 0.25  # sdmb.models.spiking.LIF defaults (DSFormer's)
    lif_threshold: NonNegative = 0.5
    surrogate_width: NonNegative = 0.5


class SpikingLayer(nn.Module):
    """LIF -> Linear -> LayerNorm on [T, N, D]: the Linear reads spikes only."""

    def __init__(self, dim: int, config: SpikingMLPConfig):
        super().__init__()
        self.lif = LIF(config.lif_decay, config.lif_threshold, config.surrogate_width)
        self.fc = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [T, N, D] -> [T, N, D]
        return self.norm(self.fc(self.lif(x)))


class SpikingMLPPolicy(PolicyModel):
    """A PolicyModel on the last step of its window (K = 1, like BC: every window is one real step)."""

    context_length = 1
    # Table 4's components by module path (sdmb.running.energy.classify); without this, the counter's naming
    # convention would put `hidden.*` under "other" (counted in the total, in no component).
    energy_components = {"embed": "embedding", "hidden": "mlp", "head": "prediction-head"}

    def __init__(self, config: SpikingMLPConfig, dims: Dims):
        super().__init__()
        self.config = config
        self.uses_returns = config.condition_on_returns  # read by the evaluator on the instance
        D = config.hidden_dim
        self.embed = nn.Linear(dims.state_dim + int(config.condition_on_returns), D)
        self.embed_norm = nn.LayerNorm(D)
        self.hidden = nn.ModuleList([SpikingLayer(D, config) for _ in range(config.n_hidden)])
        self.out_lif = LIF(config.lif_decay, config.lif_threshold, config.surrogate_width)
        self.head = nn.Linear(D, dims.action_dim)

    def forward(self, states: torch.Tensor, returns_to_go: torch.Tensor) -> torch.Tensor:  # [N, S], [N, 1] -> [N, A]
        inputs = torch.cat([states, returns_to_go], dim=-1) if self.uses_returns else states
        x = self.embed_norm(self.embed(inputs))  # [N, D]
        x = x.expand(self.config.time_steps, *x.shape)  # [T, N, D]: the same input at every time step
        for layer in self.hidden:
            x = layer(x)
        return torch.tanh(self.head(self.out_lif(x)).mean(0))  # [N, A]: mean over T, as PSSA's head

    def loss(self, batch: Batch, progress: float) -> tuple[torch.Tensor, dict[str, float]]:
        # K = 1: the window's only step is real (the sampler's windows end on a real transition),
        # so no mask is needed; with K > 1, weight the loss by batch.mask (sdmb.models.helpers.masked_mse).
        predicted = self(batch.states[:, -1], batch.returns_to_go[:, -1])  # [B, A]
        loss = ((predicted - batch.actions[:, -1]) ** 2).mean()
        return loss, {"action_loss": loss.item()}

    @torch.no_grad()
    def act(self, states, actions, returns_to_go, timesteps, mask) -> torch.Tensor:  # [N, A] in [-1, 1]
        was_training = self.training
        self.eval()
        try:
            return self(states[:, -1], returns_to_go[:, -1])
        finally:
            self.train(was_training)
