"""PSSA's and SDMB's training step as the trainer runs it, on the fast path and on the path it replaced.

    step = TrainingStep(build("sdmb", FROZEN))       # sdmb/running/training.py's step, on synthetic windows
    with reference_step():                           # the old LIF kernels, glibc's initial thresholds
        step(batch)

The reference is the spiking step as it was before the fast path (sdmb-bench 3c0016e): the oracle
the fast path must match bit for bit (tests/test_fast_lif.py) and the "before" of the benchmarks
(tests/benchmarks/test_bench_spiking.py).

The LIF below is sdmb/models/spiking.py's `lif_forward` and `_LIFFunction` at that commit, verbatim
but for their names; `reference_step` swaps them in for the module's own and, with `allocator`, puts
glibc's mmap and trim thresholds back to their initial 128 KiB (the fast path keeps freed memory:
sdmb/running/runtime.py), so a test also sees that the allocator cannot change a bit. (glibc's
default raises those thresholds as a process frees large blocks; no mallopt call restores that.)
"""

from __future__ import annotations

import contextlib
import ctypes

import torch

from baselines.pssa import PSSA, PSSAConfig
from sdmb.method.bottleneck import SDMB, SDMBConfig
from sdmb.models import spiking
from sdmb.models.methods import Batch, Dims
from sdmb.running import runtime
from sdmb.running.training import TrainConfig, lr_lambda, make_optimizer

DIMS = Dims(state_dim=11, action_dim=3, max_episode_steps=1000)  # hopper's
SMOKE = dict(embed_dim=32, n_layer=1, context_length=10, time_steps=4)  # params.yaml's smoke sizes
FROZEN = dict(embed_dim=64, n_layer=2, context_length=10, time_steps=4)  # the mujoco profile's (quick's) sizes
REFERENCE = dict(embed_dim=256, n_layer=3, context_length=20, time_steps=4)  # DSFormer's gym.sh / experiment.py

GLIBC_DEFAULT_THRESHOLD = 128 * 1024  # M_MMAP_THRESHOLD's and M_TRIM_THRESHOLD's initial values (mallopt(3))


def reference_lif_forward(x: torch.Tensor, decay: float, threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Membrane potentials and spikes of eqs. 1-3 over the leading (time) dim.

    u[0] = x[0]; u[t] = decay * u[t-1] * (1 - s[t-1]) + x[t]; s[t] = (u[t] > threshold).
    Written with out= kernels only (no bool temporaries, no where/masked_fill, which are slow
    on CPU): three passes over the data per time step.
    """
    u = torch.empty_like(x, memory_format=torch.contiguous_format)  # [T, ...]
    s = torch.empty_like(u)  # [T, ...] spikes, exactly 0/1 in x's dtype
    keep = torch.empty_like(u[0])  # 1 - s[t-1]
    u[0].copy_(x[0])
    torch.gt(u[0], threshold, out=s[0])
    for t in range(1, x.shape[0]):
        torch.le(u[t - 1], threshold, out=keep)  # hard reset: the potential of a neuron that fired is dropped
        torch.addcmul(x[t], u[t - 1], keep, value=decay, out=u[t])
        torch.gt(u[t], threshold, out=s[t])
    return u, s


class ReferenceLIFFunction(torch.autograd.Function):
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
        u, s = reference_lif_forward(x, decay_value, threshold_value)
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
        below = spiking._next_up(threshold, u.dtype)  # u < below  <=>  u <= threshold  <=>  s = 0
        grad_s = grad_s.contiguous()
        grad_x = torch.empty_like(u)
        carry = torch.empty_like(u[0])
        for t in range(u.shape[0] - 1, -1, -1):
            # dL/du[t] = dL/ds[t] * surrogate(u[t]) + decay * (1 - s[t]) * dL/du[t+1]
            window(grad_s[t], u[t], threshold - width, threshold + width, grad_input=grad_x[t])
            if width != 0.5:
                grad_x[t].mul_(0.5 / width)
            if wants_threshold:  # ds[t]/d threshold = -surrogate(u[t])
                grad_threshold -= grad_x[t].sum(dtype=torch.float64)
            if t < u.shape[0] - 1:
                window(grad_x[t + 1], u[t], float("-inf"), below, grad_input=carry)
                if wants_decay:  # du[t+1]/d decay = u[t] * (1 - s[t])
                    grad_decay += torch.sum(carry * u[t], dtype=torch.float64)
                grad_x[t].add_(carry, alpha=decay)
        return grad_x, grad_decay, grad_threshold, None



def _set_allocator(mmap_threshold: int, trim_threshold: int) -> None:
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return
    mallopt(runtime.GLIBC_M_MMAP_THRESHOLD, mmap_threshold)
    mallopt(runtime.GLIBC_M_TRIM_THRESHOLD, trim_threshold)


@contextlib.contextmanager
def reference_step(allocator: bool = True):
    """The old LIF (and, with `allocator`, glibc's initial thresholds) while inside; the fast path after."""
    saved = spiking.lif_forward, spiking._LIFFunction
    spiking.lif_forward, spiking._LIFFunction = reference_lif_forward, ReferenceLIFFunction
    if allocator:
        _set_allocator(GLIBC_DEFAULT_THRESHOLD, GLIBC_DEFAULT_THRESHOLD)
    try:
        yield
    finally:
        spiking.lif_forward, spiking._LIFFunction = saved
        if allocator:
            _set_allocator(runtime.HEAP_TENSOR_BYTES, runtime.RETAINED_BYTES)


def build(method: str, sizes: dict, **changes):
    """PSSA, or SDMB as the mujoco profile trains it (R_t = the reward, Algorithm 1's trained neurons), from seed 0."""
    torch.manual_seed(0)
    if method == "pssa":
        return PSSA(PSSAConfig(**sizes, **changes), DIMS)
    return SDMB(SDMBConfig(**sizes, reward_target="reward", train_neurons=True, **changes), DIMS)


def windows(count: int, batch_size: int, context_length: int, seed: int = 0) -> list[Batch]:
    """Random context windows, a few left-padded as the sampler makes them at episode starts."""
    g = torch.Generator().manual_seed(seed)
    shape = (batch_size, context_length)
    out = []
    for _ in range(count):
        mask = torch.ones(shape)
        mask[: max(1, batch_size // 8), :4] = 0
        out.append(Batch(states=torch.randn(*shape, DIMS.state_dim, generator=g) * mask[..., None],
                         actions=(torch.rand(*shape, DIMS.action_dim, generator=g) * 2 - 1) * mask[..., None],
                         rewards=torch.rand(shape, generator=g) * mask,
                         returns_to_go=torch.rand(*shape, 1, generator=g) * 3 * mask[..., None],
                         timesteps=torch.randint(0, DIMS.max_episode_steps, shape, generator=g), mask=mask))
    return out


class TrainingStep:
    """sdmb/running/training.py's step: loss at progress step / steps, AdamW (foreach), clipping, the schedule."""

    def __init__(self, model, steps: int, lr: float = 1e-4, batch_size: int = 64):
        self.model = model.train()
        self.config = TrainConfig(steps=steps, batch_size=batch_size, lr=lr, schedule="cosine", grad_clip=0.25)
        self.optimizer = make_optimizer(model, self.config)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lr_lambda(self.config))
        self.step = 0

    def __call__(self, batch: Batch) -> None:
        loss, _ = self.model.loss(batch, progress=self.step / self.config.steps)
        self.update(loss)

    def update(self, loss: torch.Tensor) -> None:
        """The trainer's update: gradients, clipping, the optimiser and the schedule's step."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
