"""Spiking layers shared by PSSA and SDMB: the LIF neuron, PTNorm, and spike recording.

    LIF                  multi-step leaky integrate-and-fire neuron (paper eqs. 1-3), inputs [T, ...];
                         optionally with Algorithm 1's trained decay and threshold
    capture_spikes       context manager: the (differentiable) spikes of chosen LIF layers
    FiringRateRecorder   context manager: spike counts per LIF layer and time step (eq. 7), no gradients
    PTNorm               LayerNorm -> BatchNorm blend of DSFormer ("PTBN"), scheduled by training progress

Every spiking layer in the project is an `LIF` instance, so the recorder here and the energy
counter (`sdmb/running/energy.py`) find them with `model.named_modules()`.
"""

from __future__ import annotations

import contextlib
import functools
import math
from typing import Iterator

import torch
import torch.nn.functional as F
from torch import nn

# ----------------------------------------------------------------------------------------------
# LIF neuron


def lif_forward(x: torch.Tensor, decay: float, threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Membrane potentials and spikes of eqs. 1-3 over the leading (time) dim.

    u[0] = x[0]; u[t] = decay * u[t-1] * (1 - s[t-1]) + x[t]; s[t] = (u[t] > threshold).
    Written with out= kernels only (no bool temporaries, no where/masked_fill, which are slow
    on CPU): two passes per time step for the recursion, then every step's spikes in one pass
    (the same comparisons, so the same bits, with T - 1 fewer kernel launches).
    """
    u = torch.empty_like(x, memory_format=torch.contiguous_format)  # [T, ...]
    keep = torch.empty_like(u[0])  # 1 - s[t-1]
    u[0].copy_(x[0])
    for t in range(1, x.shape[0]):
        torch.le(u[t - 1], threshold, out=keep)  # hard reset: the potential of a neuron that fired is dropped
        torch.addcmul(x[t], u[t - 1], keep, value=decay, out=u[t])
    s = torch.gt(u, threshold, out=torch.empty_like(u))  # [T, ...] spikes, exactly 0/1 in x's dtype
    return u, s


@functools.lru_cache(maxsize=64)
def _next_up(value: float, dtype: torch.dtype) -> float:
    """The next float above value in the precision comparisons run in (float32 for bf16/fp16)."""
    precision = torch.float64 if dtype == torch.float64 else torch.float32
    return torch.nextafter(torch.tensor(value, dtype=precision), torch.tensor(float("inf"), dtype=precision)).item()


class _LIFFunction(torch.autograd.Function):
    """Heaviside spikes forward, rectangular surrogate gradient backward (DSFormer's `ActFun`).

    d s / d u = 1 / (2 * width) on the open interval (threshold - width, threshold + width)
    (DSFormer: |u - threshold| < width with threshold 0.5, width 0.5, i.e. 1 on (0, 1); the two
    differ only within float rounding of the interval's ends). As in DSFormer's LIFNode the reset
    uses the detached spike: the gradient flows through the leak decay * (1 - s[t-1]), not
    through the reset decision.

    `decay` and `threshold` are numbers (DSFormer's constants) or 0-dim tensors that require a
    gradient (Algorithm 1's trained neuron parameters, `LIF(trainable=True)`); the forward pass is
    the same kernels with the same scalar either way, so a trained neuron at its initial values
    spikes exactly as the constant one.
    """

    @staticmethod
    def forward(ctx, x, decay, threshold, width: float):
        decay_value, threshold_value = float(decay), float(threshold)
        u, s = lif_forward(x, decay_value, threshold_value)
        ctx.save_for_backward(u)
        ctx.constants = (decay_value, threshold_value, width)
        return s

    @staticmethod
    def backward(ctx, grad_s):
        (u,) = ctx.saved_tensors
        decay, threshold, width = ctx.constants
        wants_decay, wants_threshold = ctx.needs_input_grad[1], ctx.needs_input_grad[2]
        grad_decay = u.new_zeros((), dtype=torch.float64) if wants_decay else None
        grad_threshold = u.new_zeros((), dtype=torch.float64) if wants_threshold else None
        # hardtanh_backward(g, u, lo, hi) = g where lo < u < hi, else 0: one fused pass per mask
        window = torch.ops.aten.hardtanh_backward
        below = _next_up(threshold, u.dtype)  # u < below  <=>  u <= threshold  <=>  s = 0
        # dL/du[t] = dL/ds[t] * surrogate(u[t]) + decay * (1 - s[t]) * dL/du[t+1]: the first term of every
        # step in one pass (it does not depend on the recursion), then the recursion step by step
        grad_x = window(grad_s.contiguous(), u, threshold - width, threshold + width)
        if width != 0.5:
            grad_x.mul_(0.5 / width)
        carry = torch.empty_like(u[0])
        for t in range(u.shape[0] - 1, -1, -1):
            if wants_threshold:  # ds[t]/d threshold = -surrogate(u[t])
                grad_threshold -= grad_x[t].sum(dtype=torch.float64)
            if t < u.shape[0] - 1:
                window(grad_x[t + 1], u[t], float("-inf"), below, grad_input=carry)
                if wants_decay:  # du[t+1]/d decay = u[t] * (1 - s[t])
                    grad_decay += torch.sum(carry * u[t], dtype=torch.float64)
                grad_x[t].add_(carry, alpha=decay)
        return grad_x, grad_decay, grad_threshold, None


class LIF(nn.Module):
    """Multi-step LIF neuron with hard reset (paper eqs. 1-3, U_reset = 0), inputs [T, ...].

        U[t] = H[t-1] + I[t]                          (1)   H[-1] = 0
        S[t] = Heaviside(U[t] - U_th)                 (2)
        H[t] = U_reset * S[t] + gamma * U[t] (1 - S[t])  (3)   U_reset = 0, gamma = decay

    i.e. u[t] = decay * u[t-1] * (1 - s[t-1]) + x[t]. Defaults are DSFormer's (`LIFNode`:
    decay 0.25, threshold 0.5, surrogate width 0.5). Returns spikes [T, ...] in x's dtype.

    `trainable=True` is Algorithm 1 (appendix A.4): the layer's decay and threshold are trained
    with the weights (lambda_h <- lambda_h - r dL/dlambda_h, the same for the threshold beta_h),
    as parameters that cannot leave their valid range and start exactly at the constants given:
    decay = sigmoid(logit(decay) + decay_raw) in (0, 1), threshold = threshold * exp(threshold_raw)
    > 0, both raws initialised to 0 (so no random draw, and the same spikes at step 0). Off, the
    layer has no parameters and its state dict is empty, as DSFormer's.

    Hooks: `capture_spikes` and `FiringRateRecorder` read the output with forward hooks, as
    does the energy counter; nothing is stored on the module itself.
    """

    def __init__(self, decay: float = 0.25, threshold: float = 0.5, surrogate_width: float = 0.5,
                 trainable: bool = False):
        super().__init__()
        self.initial_decay, self.initial_threshold = decay, threshold
        self.surrogate_width = surrogate_width
        self.trainable = trainable
        if trainable:
            self.decay_raw = nn.Parameter(torch.zeros(()))
            self.threshold_raw = nn.Parameter(torch.zeros(()))

    def _parameters_now(self) -> tuple[torch.Tensor | float, torch.Tensor | float]:
        """(decay, threshold): the constants, or float64 0-dim tensors of the trained parameters."""
        if not self.trainable:
            return self.initial_decay, self.initial_threshold
        logit = math.log(self.initial_decay / (1.0 - self.initial_decay))
        decay = torch.sigmoid(self.decay_raw.double() + logit)
        return decay, self.initial_threshold * torch.exp(self.threshold_raw.double())

    @property
    def decay(self) -> float:
        return float(torch.as_tensor(self._parameters_now()[0]).detach())

    @property
    def threshold(self) -> float:
        return float(torch.as_tensor(self._parameters_now()[1]).detach())

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [T, ...] -> [T, ...]
        decay, threshold = self._parameters_now()
        if torch.is_grad_enabled() and (x.requires_grad or self.trainable):
            return _LIFFunction.apply(x, decay, threshold, self.surrogate_width)
        return lif_forward(x, float(decay), float(threshold))[1]

    def extra_repr(self) -> str:
        trained = ", trainable" if self.trainable else ""
        return f"decay={self.decay:.6g}, threshold={self.threshold:.6g}, surrogate_width={self.surrogate_width}{trained}"


def neuron_parameters(model: nn.Module) -> dict[str, dict[str, float]]:
    """Each trainable LIF layer's decay and threshold now (a run records them: Algorithm 1's output)."""
    return {name: {"decay": m.decay, "threshold": m.threshold}
            for name, m in lif_layers(model).items() if m.trainable}


def lif_layers(model: nn.Module, names: list[str] | None = None) -> dict[str, LIF]:
    """The model's LIF modules by path name (all of them, or the named ones, checked)."""
    found = {name: m for name, m in model.named_modules() if isinstance(m, LIF)}
    if names is None:
        return found
    missing = [n for n in names if n not in found]
    if missing:
        raise KeyError(f"no LIF layer named {', '.join(missing)}; the model has {', '.join(found) or 'none'}")
    return {n: found[n] for n in names}


@contextlib.contextmanager
def capture_spikes(model: nn.Module, names: list[str] | None = None) -> Iterator[dict[str, list[torch.Tensor]]]:
    """Collect the output spikes [T, ...] of LIF layers, with their gradients, while inside.

        with capture_spikes(model, ["blocks.2.mlp.lif2"]) as spikes:
            actions = model.predict_actions(batch)
        rates = spikes["blocks.2.mlp.lif2"][-1].mean(0)   # firing rates [B, K, 4D], differentiable

    Each name maps to a list with one tensor per call of that layer (one per model forward).
    """
    captured: dict[str, list[torch.Tensor]] = {}
    handles = []
    for name, module in lif_layers(model, names).items():
        captured[name] = []
        handles.append(module.register_forward_hook(lambda _m, _i, out, _l=captured[name]: _l.append(out)))
    try:
        yield captured
    finally:
        for handle in handles:
            handle.remove()


class FiringRateRecorder:
    """Spike counts and element counts per LIF layer and time step, accumulated while inside.

        with FiringRateRecorder(model) as recorder:
            ... rollouts ...
        recorder.rates()  # {layer: {"rate": r, "per_timestep": [r_0, ..., r_{T-1}]}}

    rate = spikes / elements over all calls (eq. 7 averaged over neurons and inputs);
    per_timestep[t] = the same at time step t. Every element of the layer's input counts,
    padded context slots included (the network computes them too, as in DSFormer's own
    firing-rate bookkeeping). Counts stay on the model's device until `rates()`.
    """

    def __init__(self, model: nn.Module, names: list[str] | None = None):
        self.layers = lif_layers(model, names)
        self._spikes: dict[str, torch.Tensor] = {}  # [T] float64 spike counts
        self._elements: dict[str, int] = {}  # elements per time step, summed over calls
        self._handles: list = []

    def _hook(self, name: str):
        @torch.no_grad()
        def hook(_module, _inputs, spikes):
            # spikes are exactly 0/1: counting nonzeros is their exact sum, and 3x faster than a float64 sum
            counts = torch.count_nonzero(spikes.detach().reshape(spikes.shape[0], -1), dim=1).double()  # [T]
            if name in self._spikes:
                if self._spikes[name].shape != counts.shape:
                    raise ValueError(f"LIF layer {name} saw T={counts.numel()} after T={self._spikes[name].numel()}")
                self._spikes[name] += counts
            else:
                self._spikes[name] = counts
            self._elements[name] = self._elements.get(name, 0) + spikes[0].numel()

        return hook

    def __enter__(self) -> "FiringRateRecorder":
        self._handles = [m.register_forward_hook(self._hook(n)) for n, m in self.layers.items()]
        return self

    def __exit__(self, *exc) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []

    def reset(self) -> None:
        self._spikes.clear()
        self._elements.clear()

    def rates(self) -> dict[str, dict]:
        out = {}
        for name in self.layers:
            if name not in self._spikes:
                continue
            per_t = (self._spikes[name].cpu() / self._elements[name]).tolist()
            out[name] = {"rate": float(sum(per_t) / len(per_t)), "per_timestep": per_t}
        return out


# ----------------------------------------------------------------------------------------------
# PTNorm


def ptnorm_lambda(progress: float, warmup_fraction: float) -> float:
    """PTNorm's LayerNorm weight: 1 -> 0 linearly over the first `warmup_fraction` of training."""
    if warmup_fraction <= 0:
        return 0.0
    return min(1.0, max(0.0, 1.0 - progress / warmup_fraction))


class PTNorm(nn.Module):
    """Progressive LayerNorm -> BatchNorm ("PTBN" of DSFormer, `PTNorm` in its `gym/models/`).

        train: y = lambda * LN(x) + (1 - lambda) * BN(x),  lambda = 1 -> 0 over warmup_fraction
        eval:  y = BN(x) with running statistics (a per-token affine map: causal, spike-friendly)

    Both norms act on the feature (last) dim of x [..., dim]; BN's statistics are over every
    other dim (time steps, batch, positions), as DSFormer's BatchNorm2d over [T, D, L, B].
    `groups` > 1 normalises `groups` equal chunks of the features separately in the LN branch
    (the fused q|k|v projection: the same as three PTNorms); BN is per feature anyway.

    `rows` (optional) are the indices of the rows of x.reshape(-1, dim) that are real tokens:
    BN's batch statistics (and running statistics) then come from those rows only, and the
    other rows' BN output is 0. DSFormer includes padded slots in the statistics; here padding
    can then never influence a real token. `rows=None` uses every row (no gather, fastest).

    The schedule comes from `set_progress(progress)` (the model's `loss(batch, progress)` calls it);
    DSFormer counts forward calls instead. With lambda = 1 the BN branch only updates its
    running statistics (no gradient); with lambda = 0 the LN branch is skipped.
    """

    def __init__(self, dim: int, warmup_fraction: float = 0.1, groups: int = 1, eps: float = 1e-5, momentum=0.1):
        super().__init__()
        assert dim % groups == 0, f"dim {dim} is not a multiple of groups {groups}"
        self.dim, self.groups, self.eps = dim, groups, eps
        self.warmup_fraction = warmup_fraction
        self.ln_weight = nn.Parameter(torch.ones(dim))
        self.ln_bias = nn.Parameter(torch.zeros(dim))
        self.bn = nn.BatchNorm1d(dim, eps=eps, momentum=momentum)
        self.lam = 1.0  # plain attribute: recomputed from progress every training step

    def set_progress(self, progress: float) -> None:
        self.lam = ptnorm_lambda(progress, self.warmup_fraction)

    def layer_norm(self, x: torch.Tensor) -> torch.Tensor:
        if self.groups == 1:
            return F.layer_norm(x, (self.dim,), self.ln_weight, self.ln_bias, self.eps)
        chunks = x.unflatten(-1, (self.groups, self.dim // self.groups))
        y = F.layer_norm(chunks, (self.dim // self.groups,), eps=self.eps).flatten(-2)
        return torch.addcmul(self.ln_bias, y, self.ln_weight).to(x.dtype)

    def batch_norm(self, x: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
        flat = x.reshape(-1, self.dim)  # [N, dim]: BatchNorm1d's channels are the last dim, no permute
        bn = self.bn
        stats = (bn.running_mean, bn.running_var, bn.weight, bn.bias)
        if rows is None or not self.training:
            y = F.batch_norm(flat, *stats, self.training, bn.momentum, bn.eps)
        else:  # batch statistics (and running statistics) from the real rows; padded rows -> 0
            real = F.batch_norm(flat.index_select(0, rows), *stats, True, bn.momentum, bn.eps)
            y = flat.new_zeros(flat.shape).index_copy(0, rows, real)
        if self.training and bn.num_batches_tracked is not None:
            bn.num_batches_tracked.add_(1)
        return y.view(x.shape)

    def forward(self, x: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:  # [..., dim]
        if not self.training:
            return self.batch_norm(x, rows)
        lam = self.lam
        if lam >= 1.0:
            with torch.no_grad():  # running statistics keep tracking, as in DSFormer, for early evaluations
                self.batch_norm(x.detach(), rows)
            return self.layer_norm(x)
        if lam <= 0.0:
            return self.batch_norm(x, rows)
        bn = self.batch_norm(x, rows)
        return torch.lerp(bn, self.layer_norm(x).to(bn.dtype), lam)  # lam * LN + (1 - lam) * BN


def set_progress(model: nn.Module, progress: float) -> None:
    """Tell every PTNorm in the model how far training is (0 -> 1)."""
    for module in model.modules():
        if isinstance(module, PTNorm):
            module.set_progress(progress)
