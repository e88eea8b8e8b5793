"""summary.json: the headline numbers of a profile, as DVC metrics.

`dvc metrics show` prints it, `dvc metrics diff` and `dvc exp show` compare it between commits
and experiments, so it holds numbers only, nested a few levels deep (DVC flattens the keys to
`aggregate.last.sdmb.iqm`), each rounded to 4 significant digits:

    aggregate.<protocol>.<method>.{iqm, iqm_low, iqm_high, mean, mean_low, mean_high}
        rliable's IQM and mean over the common tasks, with their 95% stratified-bootstrap
        intervals: the same numbers as tables.md
    task.<task>.<protocol>.<method>     mean normalised score over seeds
    energy_uj.<method>                  total energy per inference (µJ), mean over runs: the
                                        spiking methods and DT, the methods with an energy.json
    firing_rate.<method>                mean firing rate of the LIF layers at the final
                                        evaluation (unweighted over layers), mean over runs

Every protocol the report aggregates appears (last, best, and any the reports add).

`dvc metrics show` prints one row per metrics file, a column per flattened key: summary.json alone
would be one row of ~140 columns, and a column per task made seven rows of ~40 (611 characters a
line for the frozen profile). So DVC's metrics are one small file per method
(`results/metrics/<method>.json`, `method_metrics`) holding a few headline numbers, and the table it
prints, a row per method, fits a 100-column terminal (tests/test_dvc_metrics.py):

    iqm.{last, best}                    the IQM over the common tasks (its interval: summary.json)
    energy_uj, firing_rate              as above, for the methods that have them

Every other number (each task's mean, the intervals, the means) stays in summary.json beside them,
which DVC does not declare as metrics: `dvc metrics show --json results/summary.json` reads it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from sdmb.core.io import write_json
from sdmb.reports.collect import RunRecord, order_methods

SIGNIFICANT_DIGITS = 4
AGGREGATES = {"iqm": "IQM", "mean": "Mean"}  # summary key -> statistics.AGGREGATES name


def rounded(value: float) -> float:
    """`value` to SIGNIFICANT_DIGITS significant digits: a diff then shows changes, not float noise."""
    if not math.isfinite(value) or value == 0:
        return float(value)
    return round(float(value), SIGNIFICANT_DIGITS - 1 - math.floor(math.log10(abs(value))))


def build_summary(report) -> dict:
    return {
        "aggregate": _aggregates(report),
        "task": _task_means(report),
        "energy_uj": _per_method(report.records, energy_uj),
        "firing_rate": _per_method(report.records, mean_firing_rate),
    }


def write_summary(report, path: str | os.PathLike) -> dict:
    summary = build_summary(report)
    write_json(path, summary)
    return summary


METRICS_PROTOCOLS = ("last", "best")  # the columns of `dvc metrics show`; every protocol stays in summary.json


def method_metrics(summary: dict) -> dict[str, dict]:
    """Method -> its row of `dvc metrics show`, taken from the summary: its headline numbers only."""
    rows: dict[str, dict] = {}
    for protocol in METRICS_PROTOCOLS:
        for method, numbers in summary["aggregate"].get(protocol, {}).items():
            rows.setdefault(method, {}).setdefault("iqm", {})[protocol] = numbers["iqm"]
    for key in ("energy_uj", "firing_rate"):
        for method, value in summary[key].items():
            rows.setdefault(method, {})[key] = value
    return rows


def write_method_metrics(summary: dict, paths, methods) -> list[Path]:
    """One metrics file per method of the profile (a method without runs yet: an empty one, so that
    DVC finds every file it declares)."""
    rows = method_metrics(summary)
    written = [paths.method_metrics(method) for method in methods]
    for method, path in zip(methods, written):
        write_json(path, rows.get(method, {}))
    return written


def _aggregates(report) -> dict:
    out = {}
    for protocol, aggregates in report.aggregates.items():
        out[protocol] = {}
        for method, estimates in aggregates.estimates.items():
            numbers = {}
            for key, name in AGGREGATES.items():
                interval = estimates[name]
                numbers.update({key: rounded(interval.point), f"{key}_low": rounded(interval.low),
                                f"{key}_high": rounded(interval.high)})
            out[protocol][method] = numbers
    return out


def _task_means(report) -> dict:
    out: dict[str, dict] = {}
    means = report.scores.groupby(["task", "protocol", "method"], sort=False)["score"].mean()
    for (task, protocol, method), mean in means.items():
        out.setdefault(task, {}).setdefault(protocol, {})[method] = rounded(mean)
    return out


def _per_method(records: Iterable[RunRecord], value) -> dict:
    """Per method, the mean of `value(record)` over its runs that have one."""
    values: dict[str, list[float]] = {}
    for record in records:
        v = value(record)
        if v is not None:
            values.setdefault(record.method, []).append(v)
    return {m: rounded(float(np.mean(values[m]))) for m in order_methods(values)}


def energy_uj(record: RunRecord) -> float | None:
    """Total energy per inference of a run, None without an energy.json."""
    return float(record.energy["components"]["total"]) if record.energy is not None else None


def mean_firing_rate(record: RunRecord) -> float | None:
    """The mean of a run's LIF layers' rates at its final evaluation, None for a non-spiking method."""
    rates = (record.metrics or {}).get("firing_rates")
    return float(np.mean([layer["rate"] for layer in rates.values()])) if rates else None
