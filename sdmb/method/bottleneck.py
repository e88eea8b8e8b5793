"""SDMB: the PSSA backbone trained with the spiking decision-making bottleneck (paper sec. 4.2).

Z_t is the firing rate of one LIF layer at the token of step t (eq. 7: spikes averaged over the
T time steps), and the action loss is joined by the bottleneck of eqs. 6, 9 and 11:

    loss = action_loss                            masked MSE of a_t, as PSSA
         + beta          * I_alpha([S_t, A_t]; Z_t)   compression (eq. 6's beta, eq. 8)
         + reward_weight * -log p(R_t | Z_t)          relevance: maximises a lower bound on I(Z_t; R_t)
         - lam           * H_alpha(Z_t)               maximum entropy (eq. 9)

I_alpha and H_alpha are the matrix-based Renyi estimates of `sdmb.method.information` over a fixed
number of tokens per batch; p(R_t | Z_t) is a unit-variance Gaussian around a small head's
prediction of the standardised R_t, so -log p is half a squared error (up to a constant).
The bottleneck acts only in training: `act` is PSSA's, and the reward head is never called there.
See docs/SDMB.md for every default and the reading of the paper's two betas.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from baselines.pssa import PSSA, PSSAConfig, lif_layer_names
from sdmb.core.errors import UserError
from sdmb.core.schema import Bool, Count, Integer, NonNegative, Text
from sdmb.method.information import gram_matrix, joint_renyi_entropy, renyi_entropy, scaled_width
from sdmb.models.helpers import eval_mode
from sdmb.models.methods import Batch, Dims, MethodSpec, register
from sdmb.models.spiking import capture_spikes

REWARD_TARGETS = ("return_to_go", "reward")
Pins = tuple[str, str, dict[str, object]]
REWARD_HEAD_SEED_OFFSET = 7919  # the reward head's (and token draw's) stream: the run's seed + this


@dataclass
class SDMBConfig(PSSAConfig):
    """PSSA's fields plus the bottleneck's; the paper gives none of these (docs/SDMB.md says why each)."""

    alpha: NonNegative = 2.0  # Renyi order: 2 = tr(A^2), no eigendecomposition; 1 = von Neumann (Shannon)
    beta: NonNegative = 0.01  # weight of I_alpha([S_t, A_t]; Z_t) in bits (eq. 6's beta)
    reward_weight: NonNegative = 1.0  # weight of -log p(R_t | Z_t) (eq. 6: unit weight on I(Z; Y); eq. 11's beta)
    lam: NonNegative = 0.001  # weight of -H_alpha(Z_t) in bits (eq. 9's lambda); < beta keeps the net effect compressive
    bottleneck_layer: Text = "blocks.{last}.mlp.lif2"  # Z: the last block's MLP hidden LIF layer (4D wide)
    bottleneck_tokens: Integer | None = None  # n: None = the last real token of each window (n = batch size)
    input_width: NonNegative = 1.0  # sigma_x = input_width * sqrt(dim [s, a]): states are standardised
    rate_width: NonNegative = 0.25  # sigma_z = rate_width * sqrt(dim Z): rates are in [0, 1] and sparse
    reward_target: Text = "reward"  # R_t: the per-step reward r_t (the paper as written), or "return_to_go" (docs/SDMB.md)
    train_neurons: Bool = True  # Algorithm 1 trains each LIF layer's decay and threshold (PSSA keeps DSFormer's constants)
    reward_head_hidden: Count = 128  # p(R_t | Z_t): Linear(dim Z, hidden) - ReLU - Linear(hidden, 1)
    # A named reading or ablation is its name's promise: (method, what it is, the settings it fixes); a config that
    # breaks one is refused. SDMB itself fixes none: a variant that reads it otherwise carries its change in its name
    # (`sdmb@train_neurons=false`), and every profile's `sdmb` resolves to these defaults (tests/test_readings.py).
    PINNED: ClassVar[Pins] = ("sdmb", "SDMB", {})

    def __post_init__(self) -> None:
        if self.alpha <= 0:
            raise UserError(f"SDMB's alpha must be > 0, got {self.alpha}.")
        if self.reward_target not in REWARD_TARGETS:
            raise UserError(f"SDMB's reward_target must be one of {', '.join(REWARD_TARGETS)}, got '{self.reward_target}'.")
        if self.bottleneck_tokens is not None and self.bottleneck_tokens < 2:
            raise UserError(f"SDMB's bottleneck_tokens must be null or >= 2, got {self.bottleneck_tokens}.")
        layers = lif_layer_names(self.n_layer)
        if resolve_layer(self.bottleneck_layer, self.n_layer) not in layers:
            raise UserError(f"SDMB's bottleneck_layer '{self.bottleneck_layer}' is not a LIF layer of a {self.n_layer}-block "
                            f"model: name one of {', '.join(layers)} (or blocks.{{last}}.<layer>).")
        method, meaning, pins = self.PINNED
        for key, value in pins.items():
            if getattr(self, key) != value:
                raise UserError(f"{method} is {meaning} ({key} = {value}): remove {key} ({getattr(self, key)}) "
                                "from its parameters.")


@dataclass
class SDMBNoEntropyConfig(SDMBConfig):
    """The ablation of table 3: SDMB without L_entropy, i.e. lam = 0 and nothing else changed."""

    lam: NonNegative = 0.0
    PINNED: ClassVar[Pins] = ("sdmb-noentropy", "SDMB without the entropy term", {"lam": 0.0})


@dataclass
class SDMBReturnToGoConfig(SDMBConfig):
    """The other reading of R_t: the token's return-to-go (figure 1's input) as the bottleneck's target."""

    reward_target: Text = "return_to_go"
    PINNED: ClassVar[Pins] = ("sdmb-rtg", "SDMB with R_t read as the return-to-go", {"reward_target": "return_to_go"})


@dataclass
class SDMBReturnToGoNoEntropyConfig(SDMBReturnToGoConfig):
    """Table 3's ablation of the return-to-go reading."""

    lam: NonNegative = 0.0
    PINNED: ClassVar[Pins] = ("sdmb-rtg-noentropy", "the return-to-go reading without the entropy term",
                              {"reward_target": "return_to_go", "lam": 0.0})


def resolve_layer(name: str, n_layer: int) -> str:
    """`blocks.{last}.x` and `blocks.-1.x` (a variant's spelling, sdmb/models/variants.py) -> `blocks.<n_layer - 1>.x`."""
    name = name.format(last=n_layer - 1)
    return re.sub(r"(?<=blocks\.)-(\d+)(?=\.)", lambda m: str(n_layer - int(m.group(1))), name)


def bottleneck_token_indices(mask: torch.Tensor, n: int | None, generator: torch.Generator | None = None) -> torch.Tensor:
    """Flat indices into [B * K] of the tokens the Gram matrices are built on -> [n].

    None: the last real token of each window (n = B). Windows are drawn independently, so these
    are close to i.i.d. samples, and the last token is the one whose action is taken at
    evaluation. An int: that many real tokens drawn without replacement (n fixed whatever the
    padding); a batch with fewer real tokens is a setting to fix, hence UserError.
    """
    B, K = mask.shape
    real = mask > 0  # [B, K]
    if n is None:
        if not bool(real.any(1).all()):
            raise ValueError("a window without real tokens")
        last = K - 1 - real.flip(1).float().argmax(1)  # [B]: the last real position of each window
        return torch.arange(B, device=mask.device) * K + last
    flat = real.reshape(-1).nonzero().squeeze(1)  # [R]
    if flat.numel() < n:
        raise UserError(f"a batch has {flat.numel()} real tokens, fewer than SDMB's bottleneck_tokens ({n}): lower it or use null.")
    order = torch.randperm(flat.numel(), generator=generator)  # the model's own stream: the run's RNG untouched
    return flat[order.to(mask.device)[:n]]


def standardized(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """(values - mean) / std over the weighted (real) entries, statistics detached: a task-free scale."""
    total = weights.sum().clamp_min(1.0)
    mean = (values * weights).sum() / total
    std = ((((values - mean) ** 2) * weights).sum() / total).sqrt()
    return (values - mean.detach()) / (std.detach() + 1e-6)


class SDMB(PSSA):
    """PSSA plus the bottleneck loss on the firing rates of `config.bottleneck_layer`."""

    def __init__(self, config: SDMBConfig, dims: Dims):
        super().__init__(config, dims)  # the backbone first, from the run's RNG exactly as PSSA draws it
        self.bottleneck_layer = resolve_layer(config.bottleneck_layer, config.n_layer)  # one it has: SDMBConfig checks
        width = self._bottleneck_width(dims)
        # The training-only head draws from its own stream, so the RNG that samples batches (and every
        # later draw) is where PSSA's is: SDMB with beta = reward_weight = lam = 0 trains as PSSA.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(torch.initial_seed() + REWARD_HEAD_SEED_OFFSET)
            self.reward_head = nn.Sequential(  # training only: p(R_t | Z_t)'s mean
                nn.Linear(width, config.reward_head_hidden), nn.ReLU(), nn.Linear(config.reward_head_hidden, 1)
            )
        self._token_generator = torch.Generator().manual_seed(torch.initial_seed() + REWARD_HEAD_SEED_OFFSET + 1)

    def _bottleneck_width(self, dims: Dims) -> int:
        """Neurons of the bottleneck layer, from one single-token forward (eval mode: no BN update)."""
        one = lambda d: torch.zeros(1, 1, d)  # noqa: E731
        with torch.no_grad(), eval_mode(self), capture_spikes(self, [self.bottleneck_layer]) as spikes:
            self(one(dims.state_dim), one(dims.action_dim), one(1), torch.zeros(1, 1, dtype=torch.long), torch.ones(1, 1))
        return spikes[self.bottleneck_layer][-1].shape[-1]

    def loss(self, batch: Batch, progress: float) -> tuple[torch.Tensor, dict[str, float]]:
        self.set_progress(progress)
        with capture_spikes(self, [self.bottleneck_layer]) as spikes:
            predicted = self.predict_actions(batch)  # [B, K, A]
        rates = spikes[self.bottleneck_layer][-1].mean(0)  # [B, K, Dz]: eq. 7, differentiable
        terms = {"action_loss": self.action_loss(predicted, batch), **self.bottleneck_terms(rates, batch)}
        c = self.config
        weighted = [(c.beta, terms["mi_input"]), (c.reward_weight, terms["reward_nll"]), (-c.lam, terms["entropy_z"])]
        loss = terms["action_loss"]
        for weight, term in weighted:  # a zero weight adds nothing, not 0 * term: its gradient is exactly PSSA's
            if weight != 0:
                loss = loss + weight * term
        terms["loss"] = loss
        logged = torch.stack([t.detach().float() for t in terms.values()]).tolist()  # one device sync
        return loss, dict(zip(terms, logged))

    def bottleneck_terms(self, rates: torch.Tensor, batch: Batch) -> dict[str, torch.Tensor]:
        """I_alpha([S, A]; Z) and H_alpha(Z) in bits on n tokens; -log p(R | Z) on every real token.

        rates [B, K, Dz]. H(Z) is the S(A_z) that I already needs, so the three terms cost three
        Renyi entropies of [n, n] matrices and the reward head.
        """
        c = self.config
        index = bottleneck_token_indices(batch.mask, c.bottleneck_tokens, self._token_generator)  # [n]
        x = torch.cat([batch.states, batch.actions], dim=-1).flatten(0, 1)[index]  # [n, S + A]
        z = rates.flatten(0, 1)[index]  # [n, Dz]
        a_x = gram_matrix(x, scaled_width(x.shape[-1], c.input_width))  # [n, n]; data: no gradient
        a_z = gram_matrix(z, scaled_width(z.shape[-1], c.rate_width))  # [n, n]
        h_x, h_z = renyi_entropy(a_x, c.alpha), renyi_entropy(a_z, c.alpha)
        h_xz = joint_renyi_entropy(a_x, a_z, c.alpha)
        target = batch.returns_to_go[..., 0] if c.reward_target == "return_to_go" else batch.rewards  # [B, K]
        target = standardized(target, batch.mask)
        predicted = self.reward_head(rates).squeeze(-1).float()  # [B, K]
        reward_nll = 0.5 * (((predicted - target) ** 2) * batch.mask).sum() / batch.mask.sum().clamp_min(1.0)
        return {"mi_input": h_x + h_z - h_xz, "reward_nll": reward_nll, "entropy_z": h_z}


# What both SDMB methods' training depends on beyond the shared trainer.
SOURCES = ("baselines/pssa.py", "sdmb/models/spiking.py", "sdmb/method/bottleneck.py", "sdmb/method/information.py")
register(
    MethodSpec(
        name="sdmb",
        config_cls=SDMBConfig,
        build=SDMB,
        spiking=True,
        description="PSSA + spiking decision-making bottleneck (Renyi MI compression, reward relevance, max entropy); "
                    "its reading of R_t and of the neurons: params.yaml",
        display_name="SDMB",
        ablation="sdmb-noentropy",
        order=4,
        paper_name="SDMB",
        # (work, seconds) per training step at the smoke, quick and reference sizes (sdmb/pipeline/resources.py says how);
        # remeasured for the paper-as-written reading (trained neurons) with tools/gpu-check on a 2-core AMD EPYC
        # (AVX-512, AVX512-BF16), one thread, idle
        step_seconds=((80_092_160, 0.0152), (355_635_200, 0.0507), (12_968_089_600, 1.175)),
        sources=SOURCES,
    )
)
register(
    MethodSpec(
        name="sdmb-noentropy",
        config_cls=SDMBNoEntropyConfig,
        build=SDMB,
        spiking=True,
        description="SDMB without the maximum-entropy term (lam = 0; table 3's ablation)",
        display_name="SDMB w/o entropy",
        order=5,  # the ablation, after the methods it ablates
        paper_name="SDMB-noentropy",
        costs_as="sdmb",  # lam = 0 drops one term, not one matmul
        sources=SOURCES,
    )
)
register(
    MethodSpec(
        name="sdmb-rtg",
        config_cls=SDMBReturnToGoConfig,
        build=SDMB,
        spiking=True,
        description="SDMB with R_t read as the token's return-to-go (figure 1's input), nothing else changed",
        display_name="SDMB (R=RTG)",
        ablation="sdmb-rtg-noentropy",
        order=4.5,  # beside the reading it is the alternative to
        paper_name="SDMB",  # the same method of the paper, read otherwise
        costs_as="sdmb",  # the same model; only the reward head's target differs
        sources=SOURCES,
    )
)
register(
    MethodSpec(
        name="sdmb-rtg-noentropy",
        config_cls=SDMBReturnToGoNoEntropyConfig,
        build=SDMB,
        spiking=True,
        description="the return-to-go reading of SDMB without the maximum-entropy term (lam = 0; table 3's ablation)",
        display_name="SDMB w/o entropy (R=RTG)",
        order=5.5,
        paper_name="SDMB-noentropy",
        costs_as="sdmb",
        sources=SOURCES,
    )
)
