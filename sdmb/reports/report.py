"""Everything the tables, figures and appendix show, computed once from the files the stages wrote.

`assemble_report` is deterministic (the bootstrap has a fixed seed), so `sdmb tables` and
`sdmb appendix` print the same numbers even when run separately.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from sdmb.core.layout import Paths
from sdmb.core.plan import Plan
from sdmb.data.tasks import get_task, pooled_figures
from sdmb.reports.collect import PROTOCOLS, RunRecord, collect_runs, load_datasets, order_methods, scores_frame
from sdmb.reports.grids import flatten, format_value
from sdmb.reports.paper import Reported
from sdmb.reports.readings import comparison_pairs
from sdmb.reports.statistics import DEFAULT_REPS, DEFAULT_SEED, Aggregates, compute_aggregates
from sdmb.reports.tables import EnergyTable, ScoreTable, energy_tables, score_tables


@dataclass
class DatasetInfo:
    """What the header says about one task's dataset."""

    task: str
    source: str | None = None
    ids: list[str] = field(default_factory=list)
    sha256: str | None = None
    episodes: int | None = None
    steps: int | None = None
    reference: list[float] | None = None
    reference_source: str | None = None
    origin: str = ""  # "dataset.json", "metrics.json" or why there is none
    # The data's own episode returns: {mean, std, min, max, normalized_mean, normalized_std, episodes}.
    returns: dict | None = None
    # D4RL's dataset of the same task: {return_mean, normalized_mean, episodes, steps, source}; None
    # where D4RL has none or no stage has recorded it yet.
    d4rl: dict | None = None
    d4rl_data: bool | None = None  # whether the data are D4RL's own (dataset.json); None: not recorded
    lengths: dict | None = None  # episode-length quartiles {q25, median, q75}; None: not recorded (earlier data)
    action_bound_fraction: float | None = None  # action components at a bound (sdmb/data/datasets.py); None: not recorded
    expert_level: dict | None = None  # a generated expert half beside D4RL's expert data (sdmb.data.behaviour.expert_level)

    @property
    def source_label(self) -> str:
        """The source, saying so where the data are not D4RL's (Minari's mujoco/ re-collection, sdmb/data/d4rl.py)."""
        return (self.source or "") + (" (not D4RL's data)" if self.d4rl_data is False else "")


@dataclass(frozen=True)
class EpisodeCounts:
    """Evaluation episodes per target, as the runs' metrics.json record them (each sorted, distinct)."""

    final: list[int]  # protocol.eval_episodes: the final evaluation
    intermediate: list[int]  # protocol.train_eval_episodes: the evaluations during training

    def text(self) -> str:
        final = ", ".join(map(str, self.final)) or "—"
        if not self.intermediate:
            return f"{final} per target at the final evaluation"
        return (f"{final} per target at the final evaluation, "
                f"{', '.join(map(str, self.intermediate))} at the intermediate ones")


@dataclass
class Report:
    profile_name: str
    profile_config: Mapping[str, Any]
    plan: Plan
    records: list[RunRecord]
    datasets: dict[str, DatasetInfo]
    warnings: list[str]
    scores: pd.DataFrame  # task, method, seed, protocol, score
    tables: list[ScoreTable]
    energy: list[EnergyTable]
    aggregates: dict[str, Aggregates]  # protocol -> statistics
    settings: dict[str, dict[str, str]]  # method -> setting -> value (from the runs' config)
    episodes: EpisodeCounts
    bootstrap_reps: int
    bootstrap_seed: int

    def table(self, key: str) -> ScoreTable | None:
        return next((t for t in self.tables if t.key == key), None)

    @property
    def seeds(self) -> list[int]:
        return self.plan.seeds


@dataclass(frozen=True)
class ReportSettings:
    """How a profile's report is made, beside what it reports: its name and raw settings, the paper's
    numbers to compare with, and the bootstrap (fixed, so that the tables and the appendix agree)."""

    profile_name: str
    profile_config: Mapping[str, Any] = field(default_factory=dict)
    reported_csv: str | os.PathLike = "paper/reported.csv"
    bootstrap_reps: int = DEFAULT_REPS
    bootstrap_seed: int = DEFAULT_SEED
    # paper tasks the profile lacks that another profile builds for it: task -> (that profile, its tables)
    growing: Mapping[str, tuple[str, str]] = field(default_factory=dict)


def assemble_report(paths: Paths, plan: Plan, settings: ReportSettings) -> Report:
    """The report of `plan`'s runs in the tree `paths`."""
    reported = Reported.from_csv(settings.reported_csv)
    records = collect_runs(paths, plan)
    datasets, warnings = dataset_infos(records, load_datasets(paths, plan.tasks), plan.tasks)
    scores = scores_frame(records)
    pairs = comparison_pairs(order_methods(scores["method"].unique())) if len(scores) else []
    aggregates = ({p: compute_aggregates(scores, p, settings.bootstrap_reps, settings.bootstrap_seed, pairs) for p in PROTOCOLS}
                  if len(scores) else {})
    return Report(
        profile_name=settings.profile_name,
        profile_config=dict(settings.profile_config),
        plan=plan,
        records=records,
        datasets=datasets,
        warnings=warnings,
        scores=scores,
        tables=score_tables(records, plan, reported, settings.profile_name, datasets, settings.growing),
        energy=energy_tables(records, plan, reported),
        aggregates=aggregates,
        settings=run_settings(records),
        episodes=episode_counts(records),
        bootstrap_reps=settings.bootstrap_reps,
        bootstrap_seed=settings.bootstrap_seed,
    )


def episode_counts(records: list[RunRecord]) -> EpisodeCounts:
    def counts(key: str) -> list[int]:
        return sorted({int(r.metrics["protocol"][key]) for r in records
                       if r.ok and (r.metrics.get("protocol") or {}).get(key) is not None})

    return EpisodeCounts(counts("eval_episodes"), counts("train_eval_episodes"))


def dataset_infos(records: list[RunRecord], files: dict[str, dict | None], tasks: list[str]) -> tuple[dict[str, DatasetInfo], list[str]]:
    """Each task's dataset from data/<task>/dataset.json, else from a run's metrics; and every mismatch."""
    infos, warnings = {}, []
    for task in tasks:
        data = files.get(task)
        runs = [r for r in records if r.task == task and r.ok]
        copied = [r.metrics.get("dataset") or {} for r in runs]  # the fields of dataset.json (sdmb evaluate copies them)
        if data is not None:
            info = _dataset_info(task, data, "dataset.json")
        elif runs:
            info = _dataset_info(task, copied[0], "metrics.json")
        else:
            info = DatasetInfo(task, origin="no dataset.json and no run")
        # Return statistics from the first record that has them: runs evaluated before they were
        # recorded have none, and then a dataset.json that has them still fills the cells.
        for key in ("returns", "lengths", "d4rl", "expert_level"):
            found = next((d[key] for d in [*copied, data or {}] if isinstance(d.get(key), Mapping)), None)
            setattr(info, key, dict(found) if found is not None else None)
        if info.d4rl is None and info.reference_source == "d4rl":
            info.d4rl = _pooled_d4rl(task, info.reference)
        info.action_bound_fraction = next((d["action_bound_fraction"] for d in [*copied, data or {}]
                                           if isinstance(d.get("action_bound_fraction"), (int, float))), None)
        infos[task] = info
        for r in runs:
            used = (r.metrics.get("dataset") or {}).get("sha256")
            if info.sha256 and used and used != info.sha256:
                warnings.append(f"{r.key} was evaluated on dataset sha256 {used[:12]}, but data/{task}/dataset.json "
                                f"says {info.sha256[:12]}: rerun it on the current dataset.")
            ref = (r.metrics.get("dataset") or {}).get("reference")
            if info.reference and ref and [float(x) for x in ref] != [float(x) for x in info.reference]:
                warnings.append(f"{r.key} normalised with reference {ref}, dataset.json says {info.reference}.")
    return infos, warnings


def _pooled_d4rl(task: str, reference) -> dict | None:
    """D4RL's figures where dataset.json records none but the tables can derive them (medium-expert)."""
    figures = pooled_figures(get_task(task))
    return None if figures is None or not reference else figures.as_dict(tuple(float(x) for x in reference))


def _dataset_info(task: str, d: Mapping, origin: str) -> DatasetInfo:
    return DatasetInfo(task, d.get("source"), list(d.get("ids") or []), d.get("sha256"), d.get("episodes"),
                       d.get("steps"), d.get("reference"), d.get("reference_source"), origin,
                       d4rl_data=d.get("d4rl_data"))


def run_settings(records: list[RunRecord]) -> dict[str, dict[str, str]]:
    """Per method, every setting of the runs' config (flattened), with 'varies' where runs differ."""
    values: dict[str, dict[str, list[str]]] = {}
    for r in records:
        if not r.ok:
            continue
        mine = values.setdefault(r.method, {})
        trained = r.metrics.get("train") or {}
        flat = {"steps": trained.get("steps")}
        flat.update(flatten(r.metrics.get("config") or {}))
        flat["train.bf16 used"] = trained.get("bf16")  # what `bf16: auto` became on the machine that trained
        for key, value in flat.items():
            if value is not None:
                seen = mine.setdefault(key, [])
                if format_value(value) not in seen:
                    seen.append(format_value(value))
    return {
        m: {k: v[0] if len(v) == 1 else "varies: " + " / ".join(v) for k, v in values[m].items()}
        for m in order_methods(values)
    }
