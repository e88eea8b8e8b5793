"""The trainer every method shares: AdamW, warm-up + schedule, clipping, periodic evaluation.

Resumable: at every evaluation point the full state (model, optimiser, scheduler, every RNG,
history) is saved atomically to `state.pt` in the run's folder, and a restarted run (even one
killed with SIGKILL) continues from it and ends bit-identical to an uninterrupted one. The
state is plain data, read back with `torch.load(weights_only=True)`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import torch
from tqdm import tqdm

from sdmb.core.errors import UserError
from sdmb.core.schema import BatchSize, Bool, Count, NonNegative, Text
from sdmb.models.methods import PolicyModel
from sdmb.running.checkpoints import load_plain, save_plain
from sdmb.running.runtime import bf16_supported
from sdmb.running.trajectories import TrajectorySampler

log = logging.getLogger(__name__)

SCHEDULES = ("constant", "linear-warmup", "cosine")


@dataclass
class TrainConfig:
    steps: Count = 100_000
    batch_size: BatchSize = 64
    lr: NonNegative = 1e-4
    weight_decay: NonNegative = 1e-4
    warmup_fraction: NonNegative = 0.1  # DT: 10k of 100k steps; DSFormer: 10% of training
    schedule: Text = "linear-warmup"  # DT: warm-up then constant; DSFormer: warm-up then cosine
    grad_clip: NonNegative = 0.25  # 0 disables clipping
    eval_every: Count = 10_000  # evaluation points during training (the final one is `sdmb evaluate`)
    eval_episodes: Count = 10
    log_every: Count = 100
    bf16: Bool | Literal["auto"] = False  # autocast matmuls to bfloat16 (spikes are exact in bf16); "auto": where native (runtime.py)

    def __post_init__(self):
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, not '{self.schedule}'")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, not {self.lr}")
        if not 0 <= self.warmup_fraction <= 1:
            raise ValueError(f"warmup_fraction must be in [0, 1], not {self.warmup_fraction}")


class TrainingDiverged(UserError):
    """The loss became NaN or infinite."""


def lr_lambda(config: TrainConfig) -> Callable[[int], float]:
    warmup = max(1, int(config.warmup_fraction * config.steps))

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        if config.schedule == "cosine":
            progress = (step - warmup) / max(1, config.steps - warmup)
            return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
        return 1.0

    return factor if config.schedule != "constant" else (lambda step: 1.0)


def make_optimizer(model: PolicyModel, config: TrainConfig) -> torch.optim.Optimizer:
    """AdamW with weight decay on every parameter, as DT's, CORL's and DSFormer's reference code (docs/DECISIONS.md)."""
    parameters = [p for p in model.parameters() if p.requires_grad]
    # foreach: one kernel per state tensor kind over all parameters, bitwise the same as the per-parameter loop
    return torch.optim.AdamW(parameters, lr=config.lr, weight_decay=config.weight_decay, foreach=True)


def train(
    model: PolicyModel,
    sampler: TrajectorySampler,
    config: TrainConfig,
    evaluate: Callable[[int], list[dict]],
    run_dir: Path,
    generator: torch.Generator,
    show_progress: bool = True,
    fingerprint: dict | None = None,
) -> dict:
    """Train for `config.steps`, evaluating every `eval_every` steps; return the history.

    `fingerprint` names what else the run depends on (model settings, dataset hash): a saved
    state made under another fingerprint or config is not resumed but started over.
    """
    device = sampler.device
    optimizer = make_optimizer(model, config)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(config))
    history = {"log": [], "evaluations": [], "wall_time_s": 0.0, "config": asdict(config)}
    step = 0
    running: dict[str, float] = {}
    state_path = Path(run_dir) / "state.pt"
    fingerprint = json.loads(json.dumps({"train": asdict(config), "run": fingerprint}))
    if state_path.exists():
        state = _load_state(state_path)
        if state is not None and state["fingerprint"] == fingerprint:
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            generator.set_state(state["generator"])
            _set_global_rng(state["rng"])
            history, step, running = json.loads(state["history"]), state["step"], state["running"]
            log.info("resuming %s at step %d", run_dir, step)
        elif state is not None:
            log.warning("%s was saved under other settings: training from the start", state_path)

    use_bf16 = bf16_supported(device) if config.bf16 == "auto" else config.bf16
    history["bf16"] = use_bf16  # what "auto" became on this machine: the tables say which runs used it
    history["threads"] = torch.get_num_threads()  # what the job ran on: the count its declaration set (sdmb/running/runtime.py)
    autocast = (
        torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
        if use_bf16
        else contextlib.nullcontext()
    )
    started = time.perf_counter() - history["wall_time_s"]
    bar = tqdm(total=config.steps, initial=step, desc="train", unit="step", disable=not show_progress, mininterval=2)
    model.train()
    while step < config.steps:
        batch = sampler.sample(config.batch_size, generator)
        with autocast:
            loss, terms = model.loss(batch, progress=step / config.steps)
        if not torch.isfinite(loss):
            raise TrainingDiverged(_divergence(run_dir, step + 1, config.steps, loss, terms))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        scheduler.step()
        step += 1
        bar.update(1)
        for key, value in terms.items():
            running[key] = running.get(key, 0.0) + value
        if step % config.log_every == 0 or step == config.steps:
            count = config.log_every if step % config.log_every == 0 else step % config.log_every
            entry = {"step": step, "lr": scheduler.get_last_lr()[0], **{k: v / count for k, v in running.items()}}
            history["log"].append(entry)
            bar.set_postfix({k: f"{v:.4g}" for k, v in entry.items() if k not in ("step", "lr")}, refresh=False)
            running = {}
        if step % config.eval_every == 0 and step < config.steps:
            for result in evaluate(step):
                history["evaluations"].append({"step": step, **result})
            model.train()
            history["wall_time_s"] = time.perf_counter() - started
            _save_state(state_path, model, optimizer, scheduler, generator, history, step, running, fingerprint)
    bar.close()
    history["wall_time_s"] = time.perf_counter() - started
    history["steps"] = step
    return history


def _divergence(run_dir, step: int, steps: int, loss: torch.Tensor, terms: dict[str, float]) -> str:
    values = ", ".join(f"{k}={v:.4g}" for k, v in terms.items()) or "no terms logged"
    return (f"training in {run_dir} stopped at step {step} of {steps}: the loss is {loss.item():.4g} ({values}); "
            "lower train.lr in params.yaml, or check the dataset for NaN or infinite values.")


def _save_state(path, model, optimizer, scheduler, generator, history, step, running, fingerprint) -> None:
    """Everything a restarted run needs, as plain data (tensors, dicts, lists, strings, numbers)."""
    state = {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "generator": generator.get_state(),
        "rng": _global_rng(),
        "history": json.dumps(history, default=lambda v: v.tolist()),  # numpy scalars -> plain numbers
        "step": step,
        "running": running,
        "fingerprint": fingerprint,
    }
    save_plain(state, path)


def _load_state(path: Path) -> dict | None:
    """The saved state (on the CPU, where RNG states live), or None if it cannot be read: the run starts over."""
    try:
        state = load_plain(path, map_location="cpu")
    except UserError as error:
        log.warning("%s; training from the start", error)
        return None
    return state if isinstance(state, dict) and "fingerprint" in state else None


def _global_rng() -> dict:
    """torch, CUDA, numpy and python RNG states in a form torch.load(weights_only=True) accepts."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": pos,
                  "has_gauss": has_gauss, "gauss": gauss},
        "python": [version, list(internal), gauss_next],
    }


def _set_global_rng(rng: dict) -> None:
    torch.set_rng_state(rng["torch"])  # dropout and any in-model sampling
    if rng["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    n = rng["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    version, internal, gauss_next = rng["python"]
    random.setstate((version, tuple(internal), gauss_next))
