"""The paper's reported numbers (paper/reported.csv) and the method names that link them to runs.

Runs name methods as the registry does (`sdmb-noentropy`); the paper's tables as the paper does
(`SDMB-noentropy`, shown as "SDMB w/o entropy"). Each method's spec (sdmb/models/methods.py) declares both
names; this module reads them.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import pandas as pd

from sdmb.core.errors import UserError
from sdmb.models.methods import builtin_methods, registered

# Baselines the paper reports but this harness does not reproduce.
PAPER_ONLY_METHODS = ("CQL", "FCNet", "SpikeGPT", "SpikeBert")

# Table 4's components, in the paper's order; "total" is their sum.
ENERGY_COMPONENTS = ("embedding", "self-attention", "mlp", "prediction-head", "total")
ENERGY_TASK = "hopper-medium-replay"  # the only task table 4 reports
# SDMB's energy reduction vs PSSA as the abstract and section 5.3 state it (table 4: 1 - 48.3 / 96.1).
PAPER_ENERGY_REDUCTION_PCT = 49.7

# The paper's per-suite mean rows in reported.csv.
SUITE_MEAN_TASK = {1: "mujoco-mean", 2: "adroit-mean", 3: "average"}


def display_name(method: str) -> str:
    """A run's method as the tables show it: its spec's display name, else the name itself (a variant)."""
    spec = registered(method)
    return (spec.display_name if spec else "") or method


def paper_name(method: str) -> str:
    """A run's method as reported.csv names it; a paper-only name (`CQL`) is itself."""
    spec = registered(method)
    return (spec.paper_name if spec else "") or method


def paper_methods() -> list[str]:
    """The built-in methods the paper reports, in table order, one per paper name (the first: `sdmb`, not its
    other readings); the rest of a paper column is reported.csv's."""
    first: dict[str, str] = {}
    for spec in builtin_methods():
        if spec.paper_name:
            first.setdefault(spec.paper_name, spec.name)
    return list(first.values())


@dataclass(frozen=True)
class PaperValue:
    """One number of the paper; mean is None where the paper leaves the cell blank."""

    mean: float | None
    std: float | None


class Reported:
    """Lookup of reported.csv by (table, task, run method name)."""

    def __init__(self, frame: pd.DataFrame):
        self._values: dict[tuple[int, str, str], PaperValue] = {}
        for row in frame.itertuples(index=False):
            self._values[(int(row.table), str(row.task), str(row.method))] = PaperValue(_num(row.mean), _num(row.std))

    @classmethod
    def from_csv(cls, path: str | os.PathLike) -> "Reported":
        try:
            frame = pd.read_csv(path)
        except FileNotFoundError:
            raise UserError(f"the paper's numbers '{path}' are missing: restore paper/reported.csv from the repository.")
        missing = {"table", "task", "method", "mean", "std"} - set(frame.columns)
        if missing:
            raise UserError(f"'{path}' lacks the column(s) {', '.join(sorted(missing))}: it needs table,task,method,mean,std.")
        return cls(frame)

    def get(self, table: int, task: str, method: str) -> PaperValue | None:
        """The paper's value; None when the paper does not report this (table, task, method) at all.

        `method` is a run name (`sdmb-noentropy`) or a paper-only name (`CQL`).
        """
        return self._values.get((table, task, paper_name(method)))

    def energy(self, component: str, method: str) -> PaperValue | None:
        return self.get(4, f"{ENERGY_TASK}:{component}", method)

    def tasks(self, table: int) -> list[str]:
        """The tasks of a table in the paper's row order, without the mean rows."""
        seen: dict[str, None] = {}
        for t, task, _ in self._values:
            if t == table and task != SUITE_MEAN_TASK.get(table):
                seen.setdefault(task, None)
        return list(seen)


def _num(value) -> float | None:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    return float(value)
