"""Behaviour cloning: an MLP from the normalised state to a tanh action, trained with MSE.

As in CORL's `any_percent_bc.py` (100% of the data): 256-256 ReLU MLP, tanh output, MSE.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from sdmb.core.schema import Count, NonNegative
from sdmb.models.methods import Batch, Dims, MethodSpec, PolicyModel, register


@dataclass
class BCConfig:
    hidden_dim: Count = 256
    n_hidden: Count = 2
    dropout: NonNegative = 0.0


class BC(PolicyModel):
    context_length = 1
    uses_returns = False

    def __init__(self, config: BCConfig, dims: Dims):
        super().__init__()
        layers: list[nn.Module] = []
        width = dims.state_dim
        for _ in range(config.n_hidden):
            layers += [nn.Linear(width, config.hidden_dim), nn.ReLU(), nn.Dropout(config.dropout)]
            width = config.hidden_dim
        self.net = nn.Sequential(*layers, nn.Linear(width, dims.action_dim), nn.Tanh())

    def forward(self, states: torch.Tensor) -> torch.Tensor:  # [N, S] -> [N, A]
        return self.net(states)

    def loss(self, batch: Batch, progress: float) -> tuple[torch.Tensor, dict[str, float]]:
        predicted = self(batch.states[:, -1])  # [B, A]: K = 1, the window is the transition itself
        loss = ((predicted - batch.actions[:, -1]) ** 2).mean()
        return loss, {"action_loss": loss.item()}

    @torch.no_grad()
    def act(self, states, actions, returns_to_go, timesteps, mask) -> torch.Tensor:
        return self(states[:, -1])


register(
    MethodSpec(
        name="bc",
        config_cls=BCConfig,
        build=BC,
        description="behaviour cloning (MLP 256-256)",
        display_name="BC",
        order=1,
        paper_name="BC",
        energy=False,
        # (work, seconds) per training step at the smoke, quick and reference sizes (sdmb/pipeline/resources.py says how)
        step_seconds=((17_826_560, 0.0021), (17_826_560, 0.0025), (17_826_560, 0.0023)),
        sources=("baselines/bc.py",),
    )
)
