"""What the methods' models share in `loss` and `act`: the masked loss and the eval-mode switch.

Kept apart from any one method so that PSSA and SDMB do not import DT to train.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn


def masked_mse(predicted: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the real steps and action dims (the reference's masked MSE)."""
    m = mask[..., None].to(predicted.dtype)  # [B, K, 1]
    return (((predicted - target) ** 2) * m).sum() / (m.sum() * target.shape[-1]).clamp(min=1.0)


@contextlib.contextmanager
def eval_mode(model: nn.Module):
    """Eval mode for the duration (no dropout, BatchNorm running statistics), then back."""
    was_training = model.training
    if not was_training:  # already evaluating (the evaluator sets it once): skip two walks of the module tree
        yield
        return
    model.eval()
    try:
        yield
    finally:
        model.train(was_training)
