"""The one small interface every method implements, and the registry that names them.

A method is a `PolicyModel` (an `nn.Module`) built from a config dataclass and the task's
dimensions. The trainer only calls `loss`; the evaluator only calls `act`. Everything else
(data, schedules, checkpoints, evaluation, energy) is shared, so `baselines/dt.py` holds DT
and nothing else.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import nn

from sdmb.errors import UserError


@dataclass(frozen=True)
class Dims:
    """What a model needs to know about a task."""

    state_dim: int
    action_dim: int
    max_episode_steps: int


@dataclass
class Batch:
    """K-step context windows, left-padded; every tensor is on the training device.

    states are normalised with the dataset's statistics, actions are scaled to [-1, 1],
    returns_to_go are divided by the task's return scale; mask is 1 on real steps.
    """

    states: torch.Tensor  # [B, K, state_dim]
    actions: torch.Tensor  # [B, K, action_dim]
    rewards: torch.Tensor  # [B, K]
    returns_to_go: torch.Tensor  # [B, K, 1]
    timesteps: torch.Tensor  # [B, K] long
    mask: torch.Tensor  # [B, K] float

    def to(self, device: torch.device | str) -> "Batch":
        return Batch(**{f.name: getattr(self, f.name).to(device, non_blocking=True) for f in dataclasses.fields(self)})


class PolicyModel(nn.Module):
    """Base class of every method's model.

    Subclasses set `context_length` (K; 1 for BC) and implement `loss` and `act`.
    """

    context_length: int = 1
    uses_returns: bool = True  # conditioned on returns-to-go: evaluated at every target return

    def loss(self, batch: Batch, progress: float) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss on a batch and the named terms to log.

        progress is the fraction of training done (0 -> 1), for schedules inside the model
        such as PTNorm's LayerNorm -> BatchNorm blend.
        """
        raise NotImplementedError

    @torch.no_grad()
    def act(
        self,
        states: torch.Tensor,  # [N, K, state_dim]
        actions: torch.Tensor,  # [N, K, action_dim], the current step's action is zeros
        returns_to_go: torch.Tensor,  # [N, K, 1]
        timesteps: torch.Tensor,  # [N, K]
        mask: torch.Tensor,  # [N, K]
    ) -> torch.Tensor:  # [N, action_dim] in [-1, 1]
        """The action for the last step of each context."""
        raise NotImplementedError


@dataclass(frozen=True)
class MethodSpec:
    """A registered method: how to build its model and how it is trained."""

    name: str
    config_cls: type
    build: Callable[[Any, Dims], PolicyModel]
    spiking: bool = False  # has LIF layers: firing rates are recorded and energy counted in SOPs
    description: str = ""


_REGISTRY: dict[str, MethodSpec] = {}
# Modules that register methods on import; kept here so the registry is complete without
# importing every model at start-up.
_METHOD_MODULES = ("baselines.bc", "baselines.dt", "baselines.pssa", "sdmb.bottleneck")


def register(spec: MethodSpec) -> MethodSpec:
    _REGISTRY[spec.name] = spec
    return spec


def _load_all() -> None:
    for module in _METHOD_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as error:  # a method still being written is simply absent
            if error.name != module:
                raise


def available_methods() -> list[str]:
    _load_all()
    return sorted(_REGISTRY)


def get_method(name: str) -> MethodSpec:
    _load_all()
    if name not in _REGISTRY:
        raise UserError(f"unknown method '{name}': choose one of {', '.join(sorted(_REGISTRY))}.")
    return _REGISTRY[name]


def build_config(spec: MethodSpec, params: dict[str, Any]):
    """The method's config dataclass from params.yaml values, refusing unknown keys."""
    from sdmb.config import dataclass_from

    return dataclass_from(spec.config_cls, params, f"methods.{spec.name}.model")
