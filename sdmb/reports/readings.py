"""SDMB's readings of the paper (docs/SDMB.md): which runs are the paper's SDMB, read one way or another.

The paper leaves open what R_t is and whether the neuron parameters train; each reading is a method
of its own (`sdmb`, `sdmb-rtg`, or a variant such as `sdmb@train_neurons=false`), and every table
labels it by its reading. A reading is any method whose spec names the paper's "SDMB" as its paper
name; its table 3 partner is its spec's `ablation`, with the same variant changes.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from sdmb.models.methods import registered
from sdmb.models.variants import parse as parse_variant

PAPER_SDMB = "SDMB"  # reported.csv's name of the method whose readings these are


def is_reading(method: str) -> bool:
    """Whether `method` (or the method a variant is of) is the paper's SDMB under some reading."""
    spec = registered(parse_variant(method).base)
    return spec is not None and spec.paper_name == PAPER_SDMB


def ablation_of(method: str) -> str | None:
    """The reading's no-entropy partner: sdmb -> sdmb-noentropy, sdmb-rtg@x=y -> sdmb-rtg-noentropy@x=y."""
    variant = parse_variant(method)
    spec = registered(variant.base)
    if spec is None or not spec.ablation:
        return None
    return spec.ablation + method[len(variant.base):]


def readings(methods: Iterable[str]) -> list[str]:
    """The readings among `methods`, in their order."""
    return [m for m in dict.fromkeys(methods) if is_reading(m)]


def reading_label(model: Mapping[str, Any]) -> str:
    """An SDMB run's reading of the paper, from its model settings: what R_t is, whether the neuron parameters train."""
    target = "per-step reward r_t" if model.get("reward_target") == "reward" else "return-to-go"
    trained = str(model.get("train_neurons", False)).lower() in ("true", "1")
    return f"R_t = {target}, {'trained' if trained else 'fixed'} neuron parameters"


def comparison_pairs(methods: Iterable[str]) -> list[tuple[str, str]]:
    """P(X > Y)'s pairs: each reading against PSSA, DT and its own ablation."""
    methods = list(methods)
    pairs = []
    for reading in readings(methods):
        for other in ("pssa", "dt", ablation_of(reading)):
            if other in methods:
                pairs.append((reading, other))
    return pairs
