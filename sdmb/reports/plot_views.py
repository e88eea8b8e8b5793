"""<results>/plots/*.csv: long-form tables of what the runs logged, for `dvc plots show` and `dvc plots diff`.

One row per observation, the columns VIEWS names; dvc.yaml's top-level `plots:` (sdmb/pipeline/dvc_plots.py)
draws them with templates that colour by method and facet by task, so a view never needs
reshaping for a new method or task.

    curves.csv         every evaluation point: step, target (rank 1 = the primary target), score
    losses.csv         every logged training step: each loss term (SDMB's mi_input, reward_nll, entropy_z too)
    firing_rates.csv   each LIF layer's firing rate at the final evaluation
    score_energy.csv   each run's final score (protocol 'last') against its energy per inference
"""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from sdmb.core.io import atomic_path
from sdmb.reports.collect import RunRecord
from sdmb.reports.summary import energy_uj, mean_firing_rate

NOT_LOSSES = ("step", "lr")  # the training log's entries that are not loss terms


def curves(records: list[RunRecord]) -> list[dict]:
    rows = []
    for r in _complete(records):
        targets = (r.metrics.get("protocol") or {}).get("targets") or [None]
        for e in r.metrics["evaluations"]:
            rank = targets.index(e["target"]) + 1 if e["target"] in targets else None
            rows.append({**_key(r), "step": e["step"], "target_rank": rank, "target": e["target"],
                         "score": e["normalized_mean"]})
    return rows


def losses(records: list[RunRecord]) -> list[dict]:
    return [
        {**_key(r), "step": entry["step"], "term": term, "value": value}
        for r in _complete(records)
        for entry in (r.metrics.get("train") or {}).get("log", [])
        for term, value in entry.items()
        if term not in NOT_LOSSES
    ]


def firing_rates(records: list[RunRecord]) -> list[dict]:
    return [
        {**_key(r), "layer": layer, "rate": rate["rate"]}
        for r in _complete(records)
        for layer, rate in (r.metrics.get("firing_rates") or {}).items()
    ]


def score_energy(records: list[RunRecord]) -> list[dict]:
    return [
        {**_key(r), "energy_uj": energy_uj(r), "score": r.score("last"), "firing_rate": mean_firing_rate(r)}
        for r in _complete(records)
        if r.energy is not None
    ]


KEY = ["task", "method", "seed"]
VIEWS = {  # file name -> (rows from the records, columns)
    "curves.csv": (curves, [*KEY, "step", "target_rank", "target", "score"]),
    "losses.csv": (losses, [*KEY, "step", "term", "value"]),
    "firing_rates.csv": (firing_rates, [*KEY, "layer", "rate"]),
    "score_energy.csv": (score_energy, [*KEY, "energy_uj", "score", "firing_rate"]),
}


def write_plot_views(report, out_dir: str | os.PathLike) -> list[Path]:
    """Write every view into out_dir (replaced whole, so a view that is gone does not linger)."""
    out_dir = Path(out_dir)
    with atomic_path(out_dir) as tmp:
        tmp.mkdir()
        for name, (rows, columns) in VIEWS.items():
            frame = pd.DataFrame(rows(report.records), columns=columns)
            frame.to_csv(tmp / name, index=False, float_format="%.6g")
    return [out_dir / name for name in VIEWS]


def _complete(records: list[RunRecord]) -> list[RunRecord]:
    return [r for r in records if r.ok]


def _key(r: RunRecord) -> dict:
    return {"task": r.task, "method": r.method, "seed": r.seed}
