"""The budget ladder: each baseline's score against its training steps and learning-rate schedule (issue 40).

    budget_frame    one row per finished baseline run: its steps and schedule (as recorded), last, best, seconds
    build_budget    <results>/budget.md + budget.csv + figures/budget-<task>.png|pdf

A verdict against a baseline is only as good as the baseline, so this report says, from the runs,
at which budget each of BC, DT and PSSA reaches its published level (paper/baselines.csv, a source
on every row) and at which none is reached. The steps and the schedule are read from each run's
recorded settings, so the frozen profile's own runs (its base tree) are the ladder's first rung.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure as MplFigure  # noqa: E402

from sdmb.core.io import atomic_path, write_text  # noqa: E402
from sdmb.models.variants import parse  # noqa: E402
from sdmb.reports.collect import RunRecord  # noqa: E402
from sdmb.reports.sensitivity import FORMATS, PAPER_SCALE, fmt_interval, save_figure  # noqa: E402

BASELINES_CSV = Path("paper/baselines.csv")
BASELINES = ("bc", "dt", "pssa")
LADDER_SETTINGS = {"steps", "schedule"}  # a variant changing only these is a rung of the ladder, not a sensitivity point
LEVEL = 90.0  # % of the published score that counts as "at its published level" (issue 40: within 10%)
PROTOCOLS = ("last", "best")


@dataclass(frozen=True)
class Published:
    """One baseline's published score on one task, under each protocol, with where it is printed."""

    last: float
    best: float
    source: str


def read_baselines(path: Path = BASELINES_CSV) -> dict[tuple[str, str], Published]:
    """(method, task) -> its published score; a source that prints one number gives it for both protocols."""
    with open(path, newline="") as handle:
        return {(row["method"], row["task"]): Published(float(row["last"]), float(row["best"]), row["source"])
                for row in csv.DictReader(handle)}


def is_rung(method: str) -> bool:
    """A baseline run with its own settings or with only its budget or schedule changed."""
    variant = parse(method)
    return variant.base in BASELINES and {key for key, _ in variant.changes} <= LADDER_SETTINGS


def budget_frame(records: list[RunRecord]) -> pd.DataFrame:
    """Per-seed rows of every finished rung: budget.csv."""
    rows = []
    for r in records:
        if not (r.ok and is_rung(r.method)):
            continue
        train = r.metrics["config"]["train"]
        rows.append({"task": r.task, "method": r.method, "base_method": parse(r.method).base,
                     "steps": int(train["steps"]), "schedule": train["schedule"], "seed": r.seed,
                     "profile": r.metrics.get("profile", ""), "score_last": r.score("last"),
                     "score_best": r.score("best"), "train_s": float(r.metrics["train"]["wall_time_s"]),
                     "cpu": r.metrics.get("cpu", "")})
    frame = pd.DataFrame(rows)
    return frame.sort_values(["base_method", "schedule", "steps", "task", "seed"]) if len(frame) else frame


def shared_tasks(frame: pd.DataFrame) -> dict[str, list[str]]:
    """Method -> the tasks every one of its rungs ran: its rungs are compared on these only, since a level over
    other tasks is another number (the frozen rungs hold every task, a new rung may hold one so far)."""
    shared = {}
    for base, part in frame.groupby("base_method"):
        sets = [set(rung["task"]) for _, rung in part.groupby(["schedule", "steps"])]
        shared[base] = sorted(set.intersection(*sets))
    return shared


def levels(frame: pd.DataFrame, published: dict[tuple[str, str], Published]) -> pd.DataFrame:
    """Per (method, schedule, steps): the mean over the method's shared tasks (each task's mean over its seeds),
    and that mean as a % of the published mean on the same tasks, under each protocol."""
    rows = []
    shared = shared_tasks(frame)
    for (base, schedule, steps), part in frame.groupby(["base_method", "schedule", "steps"], sort=True):
        tasks = shared[base]
        per_task = part[part["task"].isin(tasks)].groupby("task")[["score_last", "score_best"]].mean()
        row = {"method": base, "schedule": schedule, "steps": int(steps), "tasks": len(tasks),
               "task_names": ", ".join(tasks), "seeds": int(part["seed"].nunique()), "train_s": float(part["train_s"].mean())}
        cited = all((base, t) in published for t in tasks)
        for protocol in PROTOCOLS:
            row[protocol] = float(per_task[f"score_{protocol}"].mean()) if tasks else float("nan")
            reference = [getattr(published[(base, t)], protocol) for t in tasks] if cited else []
            row[f"level_{protocol}"] = float(100 * row[protocol] / np.mean(reference)) if reference else float("nan")
        rows.append(row)
    return pd.DataFrame(rows)


def first_at_level(table: pd.DataFrame, protocol: str) -> dict[str, tuple[int, str] | None]:
    """Method -> the fewest measured steps at which it reaches LEVEL, with the schedules that do there, or None."""
    found = {}
    for method in BASELINES:
        part = table[(table["method"] == method) & (table[f"level_{protocol}"] >= LEVEL)]
        if part.empty:
            found[method] = None
            continue
        steps = int(part["steps"].min())
        found[method] = (steps, ", ".join(sorted(part.loc[part["steps"] == steps, "schedule"])))
    return found


def verdict_sentences(table: pd.DataFrame) -> list[str]:
    """What the ladder decides, computed: per protocol, each baseline's first budget at its level, and the
    budget at which all measured baselines are."""
    lines = []
    measured = [m for m in BASELINES if (table["method"] == m).any()]
    for protocol in PROTOCOLS:
        found = first_at_level(table, protocol)
        parts = []
        for method in measured:
            hit = found[method]
            best = table.loc[table["method"] == method, f"level_{protocol}"].max()
            on = table.loc[table["method"] == method, "task_names"].iloc[0]
            parts.append(f"{method.upper()} first at {hit[0]:,} steps ({hit[1]}) on {on}" if hit else
                         f"{method.upper()} at none of its measured budgets on {on} (at most {best:.0f}%)")
        reached = [found[m] for m in measured]
        whole = (f"all of {', '.join(m.upper() for m in measured)} from {max(h[0] for h in reached):,} steps"
                 if reached and all(reached) else "no measured budget holds every baseline at its level")
        lines.append(f"- `{protocol}`: {'; '.join(parts)}; {whole}.")
    few = table[table["seeds"] < 3]
    if len(few):
        lines.append(f"- {len(few)} of the {len(table)} rungs have fewer than 3 seeds ("
                     + ", ".join(f"{r.method} {r.schedule} {r.steps:,}" for r in few.itertuples())
                     + "): a first look, not a level.")
    return lines


def build_budget(records: list[RunRecord], out_dir: Path, published: dict | None = None) -> list[Path]:
    """budget.md, budget.csv and a figure per task, from every baseline rung among `records`."""
    published = read_baselines() if published is None else published
    out_dir, figures_dir = Path(out_dir), Path(out_dir) / "figures"
    kept = [r for r in records if r.ok and is_rung(r.method)]
    frame = budget_frame(kept)
    written = [out_dir / "budget.csv"]
    with atomic_path(written[0]) as tmp:
        frame.to_csv(tmp, index=False, float_format="%.6g")
    lines = ["# Budget ladder: each baseline against its training steps and schedule", "",
             _sizes(kept), "",
             f"Each rung is one baseline at one training budget and learning-rate schedule (the steps and schedule "
             f"its run recorded); the level is its mean score over the tasks it ran as a % of the published mean on "
             f"the same tasks (paper/baselines.csv: CORL's README for BC under each protocol, the DT paper for DT and "
             f"the paper's table 1 for PSSA, one number each). At its level = at least {LEVEL:.0f}%. "
             "Scores are normalised; last = final evaluation at the first target, best = max over evaluation points "
             "and targets. Per-seed rows: [budget.csv](budget.csv).", ""]
    if frame.empty:
        write_text(out_dir / "budget.md", "\n".join(lines + ["No baseline run has finished yet.", ""]))
        return written + [out_dir / "budget.md"]
    table = levels(frame, published)
    lines += ["## What it decides", "", *verdict_sentences(table), "",
              "Each method's rungs on the tasks all of them ran (each task's mean over its seeds, then over the tasks):", "",
              "| method | schedule | steps | tasks × seeds | last | best | level last | level best | train s / run |",
              "|" + "---|" * 9]
    for row in table.itertuples():
        cells = [row.method, row.schedule, f"{row.steps:,}", f"{row.tasks} × {row.seeds}", f"{row.last:.1f}",
                 f"{row.best:.1f}", _percent(row.level_last), _percent(row.level_best), f"{row.train_s:,.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## By task", "", "| task | method | schedule | steps | seeds | last | best | published last / best |",
              "|" + "---|" * 8]
    for (task, base, schedule, steps), part in frame.groupby(["task", "base_method", "schedule", "steps"], sort=True):
        reference = published.get((base, task))
        cited = f"{reference.last:.1f} / {reference.best:.1f}" if reference else "—"
        lines.append(f"| {task} | {base} | {schedule} | {steps:,} | {len(part)} | {fmt_interval(part['score_last'])} | "
                     f"{fmt_interval(part['score_best'])} | {cited} |")
    sources = sorted({p.source for (m, _), p in published.items() if m in set(frame["base_method"])})
    unrecorded = int((frame["cpu"].fillna("") == "").sum())
    lines += ["", "Sources: " + "; ".join(sources) + ".", "",
              "CPUs, as the runs recorded them: " + ", ".join(sorted({c for c in frame["cpu"].fillna("") if c}) or ["none"])
              + (f"; {unrecorded} runs made before metrics.json recorded its CPU (the frozen tree's: its README names "
                 "the CPU kind)" if unrecorded else "") + ".", ""]
    for task in sorted(set(frame["task"])):
        stem = f"budget-{task}"
        _curve_figure(task, [r for r in kept if r.task == task], published, figures_dir, stem)
        lines += [f"![{task}](figures/{stem}.png)", "",
                  f"*{task}: each rung's evaluation curve during training (first target, the training evaluations' "
                  f"episodes) and its final `last` (marker); dashed: the published level, dotted: {LEVEL:.0f}% of it.*", ""]
        written += [figures_dir / f"{stem}.{fmt}" for fmt in FORMATS]
    write_text(out_dir / "budget.md", "\n".join(lines))
    return written + [out_dir / "budget.md"]


def _sizes(records: list[RunRecord]) -> str:
    """Each baseline's model sizes as its runs recorded them: the ladder changes the budget, never the model."""
    sizes = {}
    for r in records:
        model = r.metrics["config"].get("model") or {}
        sizes.setdefault(parse(r.method).base, ", ".join(f"{k} {v}" for k, v in model.items() if k != "dropout"))
    return ("Model sizes, as recorded: " + "; ".join(f"{m} {s}" for m, s in sorted(sizes.items())) +
            f". Not the paper's scale ({PAPER_SCALE}): a baseline's level here is at this harness's CPU-scale sizes.")


def _percent(value: float) -> str:
    if np.isnan(value):
        return "—"
    return f"{value:.0f}%" + (" ⚠" if value < LEVEL else "")


COLOURS = {"bc": "tab:green", "dt": "tab:blue", "pssa": "tab:orange"}
SCHEDULE_STYLES = {"constant": ("-", "s"), "linear-warmup": ("--", "o"), "cosine": ("-.", "^")}


def _curve_figure(task: str, runs: list[RunRecord], published: dict, figures_dir: Path, stem: str) -> None:
    figure = MplFigure(figsize=(7.5, 4.2))
    ax = figure.subplots()
    labelled = set()
    for r in sorted(runs, key=lambda r: (r.method, r.seed)):
        base, train = parse(r.method).base, r.metrics["config"]["train"]
        targets = (r.metrics.get("protocol") or {}).get("targets")
        points = [(e["step"], e["normalized_mean"]) for e in r.metrics["evaluations"]
                  if not targets or e.get("target") == targets[0]]
        line, marker = SCHEDULE_STYLES.get(train["schedule"], (":", "x"))
        if points:
            ax.plot(*zip(*points), linestyle=line, linewidth=1, alpha=0.6, color=COLOURS[base])
        key = (base, train["schedule"])
        ax.plot([int(train["steps"])], [r.score("last")], marker=marker, linestyle="none", color=COLOURS[base],
                label=None if key in labelled else f"{base}, {train['schedule']}")
        labelled.add(key)
    for base, colour in COLOURS.items():
        reference = published.get((base, task))
        if reference is not None and any(parse(r.method).base == base for r in runs):
            ax.axhline(reference.last, color=colour, linestyle="--", linewidth=0.8)
            ax.axhline(LEVEL / 100 * reference.last, color=colour, linestyle=":", linewidth=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("training steps")
    ax.set_ylabel("normalised score")
    ax.set_title(task)
    ax.legend(fontsize=6, ncols=2, loc="best")
    save_figure(figure, figures_dir, stem)
