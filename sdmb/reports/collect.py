"""Reading what the earlier stages wrote: the plan, every planned run's metrics and energy, datasets.

A planned run whose files are missing is kept, with a sentence that says why (the run did not
finish, or its dataset could not be had), so that no table row silently disappears.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sdmb.core.errors import UserError
from sdmb.core.io import read_json
from sdmb.core.layout import Paths
from sdmb.core.plan import Plan, PlannedRun
from sdmb.models.methods import registered
from sdmb.models.variants import parse

# How a run's learning curve becomes one score (every table, statistic and CSV row names its protocol):
#   last   the final evaluation at the primary (first) target
#   best   the maximum over evaluation points and targets (DSFormer's published protocol)
#   last3  the mean of the last LAST_K evaluation points at the primary target (a smoothed `last`)
PROTOCOLS = ("last", "best", "last3")
LAST_K = 3
PROTOCOL_LABELS = {"last": "last", "best": "best", "last3": f"mean of last {LAST_K}"}
# The protocols metrics.json stores itself; the others are computed from its evaluations.
STORED_PROTOCOLS = ("last", "best")
_METRICS_KEYS = ("task", "method", "seed", "evaluations", "last", "best")


def expects_energy(plan: Plan, run: PlannedRun) -> bool:
    """Whether the run has an energy.json coming: the plan says, else its (base) method's spec does."""
    if plan.energy_runs is not None:
        return run in plan.energy_runs
    spec = registered(parse(run.method).base)  # a variant is measured as its base method is
    return spec is not None and spec.measures_energy


def order_methods(methods: Iterable[str]) -> list[str]:
    """In their specs' `order` (the paper's), then the rest (variants, unknown names) alphabetically."""
    return sorted(set(methods), key=lambda m: (getattr(registered(m), "order", math.inf), m))


@dataclass
class RunRecord:
    """One planned run and what the stages left of it."""

    task: str
    method: str
    seed: int
    metrics_path: Path
    energy_path: Path
    metrics: dict | None = None
    energy: dict | None = None
    note: str = ""  # why metrics are missing; "" when the run is complete
    energy_note: str = ""  # why energy is missing, for a run that should have it
    unavailable: bool = False  # the task's dataset could not be had

    @property
    def ok(self) -> bool:
        return self.metrics is not None

    @property
    def key(self) -> str:
        return f"{self.task}/{self.method}/seed{self.seed}"

    def score(self, protocol: str) -> float:
        """The run's normalised score under one of PROTOCOLS."""
        if protocol == "last3":
            return mean_of_last(self.metrics, LAST_K)
        return float(self.metrics[protocol]["normalized_mean"])


def collect_runs(paths: Paths, plan: Plan) -> list[RunRecord]:
    """One record per planned run, in plan order; runs of unavailable tasks say why."""
    records = []
    for run in plan.runs:
        where = (run.task, run.method, run.seed)
        record = RunRecord(*where, paths.metrics(*where), paths.energy(*where))
        reason = plan.unavailable.get(run.task)
        if record.metrics_path.exists():
            record.metrics = _read_metrics(record)
        elif reason:
            record.note, record.unavailable = f"dataset unavailable: {reason}", True
        else:
            record.note = f"missing run: {record.metrics_path} not found"
        if expects_energy(plan, run):
            if record.energy_path.exists():
                record.energy = _read_checked(record.energy_path, record, ("components",))
            else:
                record.energy_note = record.note or f"missing energy: {record.energy_path} not found"
        records.append(record)
    return records


def _read_metrics(record: RunRecord) -> dict:
    metrics = _read_checked(record.metrics_path, record, _METRICS_KEYS)
    for protocol in STORED_PROTOCOLS:
        if not isinstance(metrics[protocol], Mapping) or "normalized_mean" not in metrics[protocol]:
            raise UserError(f"'{record.metrics_path}' has no '{protocol}.normalized_mean': rerun `sdmb evaluate`.")
    return metrics


def _read_checked(path: Path, record: RunRecord, keys: tuple[str, ...]) -> dict:
    """Read a run's JSON file, refusing one that is malformed or belongs to another run."""
    try:
        data = read_json(path)
    except json.JSONDecodeError as error:
        raise UserError(f"'{path}' is not valid JSON ({error}): delete it and rerun its stage.")
    missing = [k for k in keys if k not in data]
    if missing:
        raise UserError(f"'{path}' lacks {', '.join(missing)}: it was written by another version; rerun its stage.")
    for name in ("task", "method", "seed"):
        if name in data and str(data[name]) != str(getattr(record, name)):
            raise UserError(f"'{path}' says {name} = {data[name]!r} but lies in the folder of {record.key}: move or rerun it.")
    return data


def load_datasets(paths: Paths, tasks: Iterable[str]) -> dict[str, dict | None]:
    """Each task's dataset.json, None where there is none."""
    return {task: read_json(paths.dataset_info(task)) if paths.dataset_info(task).exists() else None for task in tasks}


def scores_frame(records: Iterable[RunRecord]) -> pd.DataFrame:
    """One row per completed run and protocol: task, method, seed, protocol, score."""
    rows = [
        {"task": r.task, "method": r.method, "seed": r.seed, "protocol": p, "score": r.score(p)}
        for r in records
        if r.ok
        for p in PROTOCOLS
    ]
    return pd.DataFrame(rows, columns=["task", "method", "seed", "protocol", "score"])


RUNS_COLUMNS = [
    "task", "method", "seed", "status", "note", "profile", "step", "target", "primary_target",
    "is_last", "is_best", "normalized_mean", "normalized_std", "return_mean", "return_std",
    "length_mean", "episodes", "dataset_sha256",
]


def runs_frame(records: Iterable[RunRecord]) -> pd.DataFrame:
    """results/runs.csv: one row per task, method, seed, evaluation point and target.

    A run without metrics keeps one row whose status and note say why.
    """
    rows = []
    for r in records:
        if not r.ok:
            status = "unavailable" if r.unavailable else "missing"
            rows.append({"task": r.task, "method": r.method, "seed": r.seed, "status": status, "note": r.note})
            continue
        m = r.metrics
        targets = (m.get("protocol") or {}).get("targets") or []
        primary = targets[0] if targets else None
        last, best = m["last"], m["best"]
        for ev in m["evaluations"]:
            returns = np.asarray(ev.get("returns", []), dtype=float)
            normalized = np.asarray(ev.get("normalized", []), dtype=float)
            lengths = np.asarray(ev.get("lengths", []), dtype=float)
            rows.append({
                "task": r.task, "method": r.method, "seed": r.seed, "status": "ok", "note": "",
                "profile": m.get("profile"), "step": ev["step"], "target": ev["target"],
                "primary_target": _same_target(ev["target"], primary) if targets else True,
                "is_last": _same_point(ev, last), "is_best": _same_point(ev, best),
                "normalized_mean": ev["normalized_mean"],
                "normalized_std": float(normalized.std()) if normalized.size else None,
                "return_mean": float(returns.mean()) if returns.size else None,
                "return_std": float(returns.std()) if returns.size else None,
                "length_mean": float(lengths.mean()) if lengths.size else None,
                "episodes": int(returns.size),
                "dataset_sha256": (m.get("dataset") or {}).get("sha256"),
            })
    return pd.DataFrame(rows, columns=RUNS_COLUMNS)


def _same_target(a, b) -> bool:
    """Targets are floats, or None for an unconditioned policy (BC)."""
    return (a is None and b is None) or (a is not None and b is not None and float(a) == float(b))


def _same_point(evaluation: Mapping, point: Mapping) -> bool:
    return evaluation["step"] == point.get("step") and _same_target(evaluation["target"], point.get("target"))


def mean_of_last(metrics: Mapping, k: int = LAST_K) -> float:
    """The mean normalised score of the last k evaluation points at the primary target.

    Fewer points than k (a short run): the mean of those there are, as CORL's logs do.
    """
    _, values = learning_curve(metrics)
    return float(np.mean(values[-k:]))


def learning_curve(metrics: Mapping) -> tuple[list[int], list[float]]:
    """Steps and normalised scores of the primary (first) target, in step order."""
    targets = (metrics.get("protocol") or {}).get("targets") or []
    evaluations = metrics["evaluations"]
    primary = targets[0] if targets else evaluations[0]["target"]
    points = sorted((e["step"], e["normalized_mean"]) for e in evaluations if _same_target(e["target"], primary))
    return [s for s, _ in points], [v for _, v in points]
