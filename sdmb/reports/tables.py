"""What tables 1-4 hold: reproduced numbers beside the paper's, row by row, and their CSV form.

The rows are format-free (numbers and sentences); `markdown.py` and `appendix.py` render the
same rows, so tables.md, tables.csv and the LaTeX appendix cannot disagree.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from sdmb.core.plan import Plan, PlannedRun
from sdmb.data.tasks import STANDIN_SOURCE, TASKS
from sdmb.reports.collect import PROTOCOLS, RunRecord, expects_energy, order_methods
from sdmb.reports.paper import (
                                ENERGY_COMPONENTS,
                                ENERGY_TASK,
                                PAPER_ENERGY_REDUCTION_PCT,
                                PAPER_ONLY_METHODS,
                                SUITE_MEAN_TASK,
                                PaperValue,
                                Reported,
                                display_name,
                                paper_methods,
                                paper_name,
                                )
from sdmb.reports.readings import ablation_of, reading_label, readings
from sdmb.reports.statistics import Aggregates, Summary, summarize

MEAN_ROW = "mean"
ABLATION_METHODS = ("sdmb", "sdmb-noentropy", "pssa")
ABLATION_TASKS = ("door-expert", "door-human", "door-cloned")  # table 3 of the paper
NOT_IN_PAPER = "not in the paper"


# What a rendered table says where files are missing; tables.csv holds the whole sentence, with the paths.
MISSING_RUN = "missing run (see tables.csv)"
MISSING_ENERGY = "missing energy.json (see tables.csv)"


@dataclass
class ScoreRow:
    """One task (or the mean over tasks) and one method, under every protocol."""

    task: str
    method: str
    planned: int | None  # seeds the plan asked for; None: the profile does not run it
    per_seed: dict[str, dict[int, float]]  # protocol -> seed -> normalised score
    paper: PaperValue | None
    paper_note: str = ""  # said instead of a paper value
    note: str = ""  # why some or all seeds have no result (tables.csv's sentence, with the paths)
    runs_missing: bool = False  # every seed's metrics.json is missing: a table says MISSING_RUN, tables.csv the note
    is_mean: bool = False
    summaries: dict[str, Summary | None] = field(default_factory=dict)  # protocol -> over seeds
    paper_source: str = ""  # a mean row's: where the paper's mean comes from (its note says it too, for tables.csv)

    def __post_init__(self):
        for protocol in PROTOCOLS:
            self.summaries.setdefault(protocol, summarize(self.per_seed.get(protocol, {}).values()))

    @property
    def seeds(self) -> list[int]:
        return sorted(self.per_seed.get("last", {}))

    @property
    def last(self) -> Summary | None:
        return self.summaries["last"]

    @property
    def best(self) -> Summary | None:
        return self.summaries["best"]

    def summary(self, protocol: str) -> Summary | None:
        return self.summaries[protocol]

    def difference(self, protocol: str) -> float | None:
        summary = self.summary(protocol)
        if summary is None or self.paper is None or self.paper.mean is None:
            return None
        return summary.mean - self.paper.mean


@dataclass(frozen=True)
class DatasetAverage:
    """A task's data: the mean normalised episode return of the data trained on, beside D4RL's.

    What BC and DT imitate: a method that only matches it has learnt the data's average behaviour.
    """

    task: str
    mean: float | None  # normalised, over the dataset's episodes
    std: float | None
    episodes: int | None
    d4rl_mean: float | None  # D4RL's dataset of the same task, normalised
    d4rl_source: str = ""
    generated: bool = False  # made locally (D4RL protocol) rather than D4RL's own data
    note: str = ""  # why `mean` is missing
    d4rl_data: bool | None = None  # dataset.json's word on whether the data are D4RL's; None: not recorded


@dataclass
class ScoreTable:
    key: str  # "1", "2", "3" or "extra"
    title: str
    caption: str
    rows: list[ScoreRow]
    footnotes: list[str] = field(default_factory=list)
    # Paper-only baselines (CQL, FCNet, ...) on this table's tasks: task -> method -> value.
    paper_only: dict[str, dict[str, PaperValue | None]] = field(default_factory=dict)
    data: dict[str, DatasetAverage] = field(default_factory=dict)  # task -> its dataset's average

    @property
    def tasks(self) -> list[str]:
        """The tasks of the rows, in row order, without the mean row."""
        return list(dict.fromkeys(r.task for r in self.rows if not r.is_mean))

    @property
    def methods(self) -> list[str]:
        return list(dict.fromkeys(r.method for r in self.rows))

    @property
    def shows_data(self) -> bool:
        """Whether the table carries the dataset averages: it does wherever generated data were used."""
        return any(d.generated or d.mean is not None for d in self.data.values())

    def row(self, task: str, method: str) -> ScoreRow | None:
        return next((r for r in self.rows if r.task == task and r.method == method), None)


@dataclass
class EnergyCell:
    summary: Summary | None  # µJ over seeds
    paper: PaperValue | None  # the paper's hopper-medium-replay value
    note: str = ""

    def difference(self, comparable: bool) -> float | None:
        if not comparable or self.summary is None or self.paper is None or self.paper.mean is None:
            return None
        return self.summary.mean - self.paper.mean


@dataclass
class EnergyTable:
    """Table 4 for one task: µJ per component and method, and SDMB's reduction vs PSSA."""

    task: str
    methods: list[str]
    cells: dict[tuple[str, str], EnergyCell]  # (component, method) -> cell
    notes: dict[str, str]  # method -> why its energy is missing or partial (tables.csv's sentence)
    files_missing: set[str]  # the methods whose note is about missing files: a table says MISSING_ENERGY
    reductions: dict[str, Summary | None]  # SDMB reading -> % over seeds, paired by seed: 100 (1 - its total / PSSA's)
    paper_reduction_from_table: float | None  # the same from the paper's table 4 totals
    footnotes: list[str] = field(default_factory=list)  # what each SDMB reading is (reading_notes)

    @property
    def comparable(self) -> bool:
        """Whether the paper reports this very task (table 4 is hopper-medium-replay only)."""
        return self.task == ENERGY_TASK


# ------------------------------------------------------------------------------ score tables
def score_tables(records: list[RunRecord], plan: Plan, reported: Reported, profile: str,
                 datasets: dict | None = None, growing: Mapping[str, tuple[str, str]] | None = None) -> list[ScoreTable]:
    """Tables 1, 2 and 3 and the tasks the paper does not have.

    datasets: task -> report.DatasetInfo, for the dataset averages.
    growing: task -> (the profile building it for this one, that profile's tables), named in the footnote.
    """
    by_run = _group(records)
    planned_tasks = plan.tasks
    methods = order_methods(r.method for r in plan.runs)
    tables = []
    for number, title, caption in (
        (1, "Table 1: MuJoCo", "Normalised scores on MuJoCo (D4RL), beside the paper's table 1."),
        (2, "Table 2: Adroit", "Normalised scores on Adroit (D4RL), beside the paper's table 2."),
    ):
        paper_tasks = reported.tasks(number)
        tasks = [t for t in paper_tasks if t in planned_tasks]
        # The paper's methods always, so its numbers stand beside whatever the profile ran (a paper method once: a
        # profile that runs another reading of SDMB only shows that one beside the paper's SDMB).
        covered = {paper_name(m) for m in methods}
        shown = order_methods(set(methods) | {m for m in paper_methods()
                                              if reported.get(number, paper_tasks[0], m) and paper_name(m) not in covered})
        rows = _task_rows(by_run, plan, reported, number, tasks, shown, not_planned=f"not in profile '{profile}'")
        rows += _mean_rows(rows, reported, number, tasks, shown, paper_tasks)
        footnotes = []
        skipped = [t for t in paper_tasks if t not in planned_tasks]
        if skipped:
            footnotes.append(_skipped_note(profile, skipped, growing or {}))
        footnotes += data_caveats(records, tasks) + (reading_notes(records, shown) if tasks else [])
        paper_only = {t: {m: reported.get(number, t, m) for m in PAPER_ONLY_METHODS} for t in tasks}
        tables.append(ScoreTable(str(number), title, caption, rows, footnotes, paper_only))
    tables.append(_ablation_table(by_run, plan, reported, profile))
    extra = [t for t in planned_tasks if TASKS.get(t) is None or TASKS[t].paper_table is None]
    if extra:
        rows = _task_rows(by_run, plan, reported, None, extra, methods)
        rows += _mean_rows(rows, reported, None, extra, methods, []) if len(extra) > 1 else []
        tables.append(ScoreTable(
            "extra", "Tasks not in the paper",
            "Normalised scores on tasks this harness adds (smoke and quick profiles); the paper has no numbers for them.",
            rows,
        ))
    for table in tables:
        table.data = {t: dataset_average(t, (datasets or {}).get(t), plan) for t in table.tasks}
    return tables


def dataset_average(task: str, info, plan: Plan) -> DatasetAverage:
    """The dataset average of one task from its DatasetInfo (None: nothing known of its data)."""
    if task in plan.unavailable:
        return DatasetAverage(task, None, None, None, None, note="dataset unavailable")
    if info is None or (getattr(info, "source", None) is None and not getattr(info, "returns", None)):
        return DatasetAverage(task, None, None, None, None, note="not run by this profile")
    returns = getattr(info, "returns", None) or {}
    d4rl = getattr(info, "d4rl", None) or {}
    mean = returns.get("normalized_mean")
    note = "" if mean is not None else "no return statistics of the data recorded yet (rerun `sdmb evaluate`)"
    return DatasetAverage(task, _float(mean), _float(returns.get("normalized_std")), returns.get("episodes"),
                          _float(d4rl.get("normalized_mean")), str(d4rl.get("source") or ""),
                          getattr(info, "source", None) == "generated", note, getattr(info, "d4rl_data", None))


def _float(value) -> float | None:
    return None if value is None else float(value)


def reading_notes(records: list[RunRecord], methods: list[str]) -> list[str]:
    """One footnote naming each SDMB reading's settings as its runs recorded them (docs/SDMB.md), so that no
    column is taken for the paper's method read the one way."""
    labels = {}
    for method in readings(methods):
        run = next((r for r in records if r.ok and r.method == method), None)
        if run is not None:
            labels[method] = reading_label(run.metrics.get("config", {}).get("model", {}))
    if not labels:
        return []
    named = "; ".join(f"{display_name(m)}: {label}" for m, label in labels.items())
    return [f"The paper's SDMB under each reading of its text (docs/SDMB.md, \"Where the paper is ambiguous\"): {named}. "
            "Each is set beside the paper's one SDMB number."]


def data_caveats(records: list[RunRecord], tasks: list[str]) -> list[str]:
    """Footnotes for rows that cannot be set beside the paper's: stand-in data, capped evaluation episodes."""
    mine = [r for r in records if r.ok and r.task in tasks]
    notes = []
    standins = sorted({r.task for r in mine if (r.metrics.get("dataset") or {}).get("source") == STANDIN_SOURCE})
    if standins:
        notes.append(f"{', '.join(standins)}: trained on a {STANDIN_SOURCE} (random-policy rollouts in the published "
                     "Minari format, sdmb/data/standins.py), not on the published data; not comparable with the paper.")
    below = sorted({r.task for r in mine if ((r.metrics.get("dataset") or {}).get("expert_level") or {}).get("reached") is False})
    if below:
        notes.append(f"{', '.join(below)}: the expert half of the data is below D4RL's expert level (the best policy the "
                     "learner's budget reached; the dataset table gives its level): not the paper's data.")
    caps = sorted({r.metrics["protocol"]["max_episode_steps"] for r in mine if "max_episode_steps" in r.metrics.get("protocol", {})})
    if caps:
        notes.append(f"Evaluation episodes capped at {', '.join(map(str, caps))} steps (the profile's evaluation.max_episode_steps): "
                     "returns are not on the D4RL scale the normalised score assumes.")
    return notes


def ablation_methods(planned: list[str]) -> list[str]:
    """Table 3's columns: each SDMB reading the plan runs beside its no-entropy run, then PSSA (the paper's three
    where the plan runs no ablation)."""
    pairs = [(m, ablation) for m in readings(planned) if (ablation := ablation_of(m)) in planned]
    return [m for pair in pairs for m in pair] + ["pssa"] if pairs else list(ABLATION_METHODS)


def _skipped_note(profile: str, skipped: list[str], growing: Mapping[str, tuple[str, str]]) -> str:
    """The paper's tasks a table lacks, and which profile is building each (its tables so far)."""
    builders = {}
    for task in skipped:
        if task in growing:
            builders.setdefault(growing[task], []).append(task)
    note = f"Paper tasks not in profile '{profile}': {', '.join(skipped)}."
    for (builder, tables), tasks in builders.items():
        which = "them" if len(tasks) == len(skipped) else ", ".join(tasks)
        note += (f" Profile '{builder}' is building {which} (docs/MUJOCO.md, \"Growing the frozen tree\"): each task "
                 f"joins this table once all its runs are recorded; the runs so far: {tables}.")
    return note


def _ablation_table(by_run, plan: Plan, reported: Reported, profile: str) -> ScoreTable:
    """Table 3 on the tasks the ablation ran, plus the paper's door tasks beside them."""
    methods = ablation_methods(order_methods(r.method for r in plan.runs))
    ablations = {ablation_of(m) for m in readings(methods)}
    ran = [t for t in plan.tasks if any(r.method in ablations and r.task == t for r in plan.runs)]
    ran += [t for t in plan.unavailable if t in ABLATION_TASKS and t not in ran]
    tasks = ran + [t for t in ABLATION_TASKS if t not in ran]
    rows = _task_rows(by_run, plan, reported, 3, tasks, methods, not_planned=f"not in profile '{profile}'")
    rows += _mean_rows(rows, reported, 3, [t for t in tasks if t in ran], methods, list(ABLATION_TASKS))
    footnotes = reading_notes([r for rs in by_run.values() for r in rs], methods)
    if not ran:
        footnotes.append(f"Profile '{profile}' runs no ablation (SDMB w/o entropy); the paper's numbers are shown alone.")
    if any(t not in ABLATION_TASKS for t in ran):
        footnotes.append("The paper's ablation covers the door tasks only; other tasks are labelled 'not in the paper's ablation'.")
    return ScoreTable(
        "3", "Table 3: ablation of the entropy term",
        "SDMB, SDMB without the entropy term (lambda = 0) and PSSA, beside the paper's table 3 (door tasks).",
        rows, footnotes,
    )


def _group(records: list[RunRecord]) -> dict[tuple[str, str], list[RunRecord]]:
    out: dict[tuple[str, str], list[RunRecord]] = {}
    for r in records:
        out.setdefault((r.task, r.method), []).append(r)
    return out


def _task_rows(by_run, plan: Plan, reported: Reported, table: int | None, tasks, methods, not_planned: str = "") -> list[ScoreRow]:
    rows = []
    for task in tasks:
        for method in methods:
            runs = by_run.get((task, method), [])
            paper, paper_note = _paper_value(reported, table, task, method)
            done = [r for r in runs if r.ok]
            planned = len(runs)
            if not runs:
                if task in plan.unavailable:  # `sdmb plan` lists no runs for such a task
                    note, planned = f"dataset unavailable: {plan.unavailable[task]}", len(plan.seeds)
                elif not_planned:
                    note, planned = not_planned, None
                else:
                    continue  # the profile does not run this method on this task
            else:
                note = _missing_note(runs)
            per_seed = {p: {r.seed: r.score(p) for r in done} for p in PROTOCOLS}
            runs_missing = bool(runs) and not done and not any(r.unavailable for r in runs)
            rows.append(ScoreRow(task, method, planned, per_seed, paper, paper_note, note, runs_missing))
    return rows


def _missing_note(runs: list[RunRecord]) -> str:
    """Why some or all of a (task, method)'s seeds have no result, in one sentence."""
    missing = [r for r in runs if not r.ok]
    if not missing:
        return ""
    if any(r.unavailable for r in missing):
        return next(r.note for r in missing if r.unavailable)  # the task's dataset reason
    seeds = ", ".join(f"seed{r.seed}" for r in missing)
    note = f"missing run: no metrics.json for {seeds} in {missing[0].metrics_path.parent.parent}"
    return note if len(missing) == len(runs) else f"{len(runs) - len(missing)} of {len(runs)} seeds; {note}"


def _paper_value(reported: Reported, table: int | None, task: str, method: str) -> tuple[PaperValue | None, str]:
    if table is None:
        return None, NOT_IN_PAPER
    value = reported.get(table, task, method)
    if value is None:
        if table == 3 and task not in ABLATION_TASKS:
            return None, "not in the paper's ablation"
        return None, NOT_IN_PAPER
    if value.mean is None:
        return None, "blank in the paper"
    return value, ""


def _mean_rows(rows: list[ScoreRow], reported: Reported, table: int | None, tasks, methods, paper_tasks: list[str]) -> list[ScoreRow]:
    """Per method, the mean over the tasks it has results on, beside the paper's mean over the same tasks.

    The mean is the mean of the per-task means, as the paper's mean rows; the std is over seeds
    of the per-seed mean across those tasks, for the seeds that every one of them has.
    """
    out = []
    for method in methods:
        mine = [r for r in rows if r.method == method and r.task in tasks and r.last is not None]
        if not mine:
            continue
        names = [r.task for r in mine]
        common = sorted(set.intersection(*(set(r.seeds) for r in mine)))
        per_seed = {p: {s: float(np.mean([r.per_seed[p][s] for r in mine])) for s in common} for p in PROTOCOLS}
        summaries = {}
        for p in PROTOCOLS:
            spread = summarize(per_seed[p].values())
            summaries[p] = Summary(float(np.mean([r.summary(p).mean for r in mine])),
                                   spread.std if spread else float("nan"), len(common))
        paper, paper_note, source = _paper_mean(reported, table, names, method, paper_tasks)
        label = f"mean over {len(names)} task{'s' if len(names) != 1 else ''} ({', '.join(names)})"
        label += f"; paper: {source}" if source else ""
        out.append(ScoreRow(MEAN_ROW, method, max(r.planned or 0 for r in mine), per_seed, paper, paper_note,
                            label, is_mean=True, summaries=summaries, paper_source=source))
    return out


def _paper_mean(reported: Reported, table: int | None, tasks: list[str], method: str,
                paper_tasks: list[str]) -> tuple[PaperValue | None, str, str]:
    """The paper's mean comparable with ours: (value, note instead of a value, where the value comes from)."""
    if table is None:
        return None, NOT_IN_PAPER, ""
    suite = reported.get(table, SUITE_MEAN_TASK[table], method)
    if set(tasks) == set(paper_tasks) and suite is not None and suite.mean is not None:
        return PaperValue(suite.mean, None), "", f"its reported mean over all {len(paper_tasks)} tasks"
    values = [reported.get(table, t, method) for t in tasks]
    if any(v is None for v in values):
        return None, NOT_IN_PAPER if all(v is None for v in values) else "the paper lacks some of these tasks", ""
    if any(v.mean is None for v in values):
        return None, "the paper leaves one of these cells blank", ""
    return PaperValue(float(np.mean([v.mean for v in values])), None), "", "the mean of its values on the same tasks"


# ------------------------------------------------------------------------------ energy table
def energy_tables(records: list[RunRecord], plan: Plan, reported: Reported) -> list[EnergyTable]:
    """Table 4 per task that has energy runs; the paper's numbers are hopper-medium-replay's."""
    expected = [r for r in records if expects_energy(plan, PlannedRun(r.task, r.method, r.seed))]
    tasks = list(dict.fromkeys(r.task for r in expected))
    paper_methods = [m for m in ("dt", "pssa", "sdmb") if reported.energy("total", m) is not None]
    paper_pssa, paper_sdmb = reported.energy("total", "pssa"), reported.energy("total", "sdmb")
    paper_reduction = None
    if paper_pssa and paper_sdmb and paper_pssa.mean and paper_sdmb.mean is not None:
        paper_reduction = 100.0 * (1.0 - paper_sdmb.mean / paper_pssa.mean)
    out = []
    for task in tasks or [ENERGY_TASK]:
        runs = [r for r in expected if r.task == task]
        methods = order_methods({r.method for r in runs} | set(paper_methods))
        cells, notes, files_missing = {}, {}, set()
        for method in methods:
            mine = [r for r in runs if r.method == method]
            done = [r for r in mine if r.energy is not None]
            missing = [r for r in mine if r.energy is None]
            if not mine:
                notes[method] = "not run by this profile" if tasks else "the profile has no energy runs"
            elif missing:
                notes[method] = _missing_energy_note(mine, missing)
                if not any(r.unavailable for r in missing):  # an unavailable dataset says why itself
                    files_missing.add(method)
            for component in ENERGY_COMPONENTS:
                values = [float(r.energy["components"][component]) for r in done if component in r.energy["components"]]
                cells[(component, method)] = EnergyCell(summarize(values), reported.energy(component, method))
        reductions = _reductions(runs, readings(methods)) if "pssa" in methods else {}
        out.append(EnergyTable(task, methods, cells, notes, files_missing, reductions, paper_reduction,
                               reading_notes(runs, methods)))
    return out


def _missing_energy_note(runs: list[RunRecord], missing: list[RunRecord]) -> str:
    prefix = "" if len(missing) == len(runs) else f"{len(runs) - len(missing)} of {len(runs)} seeds; "
    if any(not r.ok for r in missing):  # no metrics either: say why the run is missing
        return prefix + _missing_note(missing)
    seeds = ", ".join(f"seed{r.seed}" for r in missing)
    return f"{prefix}missing energy: no energy.json for {seeds} in {missing[0].energy_path.parent.parent}"


def _reductions(runs: list[RunRecord], readings: list[str]) -> dict[str, Summary | None]:
    """Each SDMB reading's total energy below PSSA's, in %, paired by seed."""
    totals = {(r.method, r.seed): float(r.energy["components"]["total"]) for r in runs if r.energy is not None}
    pssa = {s for m, s in totals if m == "pssa"}
    return {reading: summarize(100.0 * (1.0 - totals[(reading, s)] / totals[("pssa", s)])
                               for s in sorted({s for m, s in totals if m == reading} & pssa))
            for reading in readings}


# ------------------------------------------------------------------------------ CSV
CSV_COLUMNS = [
    "table", "task", "component", "statistic", "method", "protocol", "n_seeds", "n_planned",
    "mean", "std", "ci_low", "ci_high", "paper_mean", "paper_std", "difference", "paper_note", "note",
]


DATASET_AVERAGE = "dataset average"


def tables_frame(scores: list[ScoreTable], energy: list[EnergyTable], aggregates: dict[str, Aggregates]) -> pd.DataFrame:
    """results/tables.csv: every number of tables.md in long form, one row per cell."""
    rows = []
    for table in scores:
        for data in table.data.values() if table.shows_data else ():
            rows.append({
                "table": table.key, "task": data.task, "method": DATASET_AVERAGE,
                "statistic": "mean over the dataset's episodes", "n_seeds": 0,
                "mean": data.mean, "std": data.std, "paper_mean": data.d4rl_mean,
                "difference": None if data.mean is None or data.d4rl_mean is None else data.mean - data.d4rl_mean,
                "paper_note": f"D4RL's dataset ({data.d4rl_source})" if data.d4rl_source else "",
                "note": data.note or f"{data.episodes} episodes",
            })
        for row in table.rows:
            for protocol in PROTOCOLS:
                summary = row.summary(protocol)
                rows.append({
                    "table": table.key, "task": row.task, "method": row.method, "protocol": protocol,
                    "statistic": "mean over tasks" if row.is_mean else "mean over seeds",
                    "n_seeds": len(row.seeds), "n_planned": row.planned,
                    "mean": _get(summary, "mean"), "std": _get(summary, "std"),
                    "paper_mean": _get(row.paper, "mean"), "paper_std": _get(row.paper, "std"),
                    "difference": row.difference(protocol), "paper_note": row.paper_note, "note": row.note,
                })
    for table in energy:
        paper_note = "" if table.comparable else f"paper value is {ENERGY_TASK}'s"
        for (component, method), cell in table.cells.items():
            rows.append({
                "table": "4", "task": table.task, "component": component, "statistic": "energy (uJ)",
                "method": method, "n_seeds": _get(cell.summary, "n") or 0,
                "mean": _get(cell.summary, "mean"), "std": _get(cell.summary, "std"),
                "paper_mean": _get(cell.paper, "mean"), "paper_std": _get(cell.paper, "std"),
                "difference": cell.difference(table.comparable), "paper_note": paper_note if cell.paper else NOT_IN_PAPER,
                "note": table.notes.get(method, ""),
            })
        for method, reduction in table.reductions.items():
            rows.append({
                "table": "4", "task": table.task, "component": "total", "statistic": "reduction vs PSSA (%)",
                "method": method, "n_seeds": _get(reduction, "n") or 0,
                "mean": _get(reduction, "mean"), "std": _get(reduction, "std"),
                "paper_mean": PAPER_ENERGY_REDUCTION_PCT,
                "difference": None if reduction is None else reduction.mean - PAPER_ENERGY_REDUCTION_PCT,
                "paper_note": "abstract and section 5.3", "note": "",
            })
    for protocol, agg in aggregates.items():
        for method, estimates in agg.estimates.items():
            for name, interval in estimates.items():
                rows.append({
                    "table": "aggregate", "task": f"{len(agg.tasks)} tasks", "statistic": name, "method": method,
                    "protocol": protocol, "n_seeds": agg.runs_per_task[method],
                    "mean": interval.point, "ci_low": interval.low, "ci_high": interval.high,
                    "note": ", ".join(agg.tasks),
                })
        for (x, y), interval in agg.improvement.items():
            rows.append({
                "table": "aggregate", "task": f"{len(agg.tasks)} tasks", "statistic": "P(X > Y)",
                "method": f"{x} > {y}", "protocol": protocol,
                "mean": interval.point, "ci_low": interval.low, "ci_high": interval.high,
                "note": ", ".join(agg.tasks),
            })
    return pd.DataFrame(rows, columns=CSV_COLUMNS)


def _get(obj, name):
    return None if obj is None else getattr(obj, name)
