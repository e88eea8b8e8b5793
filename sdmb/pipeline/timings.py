"""Where a profile's time went: its jobs' Snakemake benchmark files, summed per stage.

Every expensive rule writes `<name>.benchmark.tsv` (wall seconds `s`, `cpu_time`, peak memory):
behaviour and dataset jobs under `results/logs/`, training, evaluation and energy jobs in their
run folder. `sdmb timings` reads them back so a README's "Measured" section comes from the run
itself, not from a stopwatch: per stage (training split by method) the number of jobs, their
summed and largest wall time and their CPU time. The profile's own wall time is what a user
waits for; these sums say what it was spent on (with 2 cores, about twice the wall time).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from sdmb.core.layout import Paths

CPU_NOTE = ("CPU s comes from Snakemake's benchmark, which samples a job's processes every 0.5 s for its first ~15 s, "
            "then every 30 s: CPU spent after a job's last sample is not counted, so it is a lower bound "
            "(a 40 s evaluation reads ~15 s); the wall times are exact.")
RUN_STAGES = ("train", "evaluate", "energy")  # benchmark files inside runs/<task>/<method>/seed<k>/


@dataclass
class StageTime:
    stage: str
    jobs: int = 0
    wall_s: float = 0.0
    longest_s: float = 0.0
    cpu_s: float = 0.0

    def add(self, wall: float, cpu: float) -> None:
        self.jobs += 1
        self.wall_s += wall
        self.longest_s = max(self.longest_s, wall)
        self.cpu_s += cpu


def _read(path: Path) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one benchmark file (Snakemake writes one row per repeat; the last counts)."""
    with path.open() as handle:
        rows = list(csv.DictReader(handle, delimiter="\t"))
    if not rows:
        return 0.0, 0.0
    row = rows[-1]
    return float(row["s"]), float(row.get("cpu_time") or 0.0)


def _stage(path: Path, runs: Path) -> str:
    name = path.name.removesuffix(".benchmark.tsv")
    if path.is_relative_to(runs) and name in RUN_STAGES:
        method = path.parent.parent.name  # runs/<task>/<method>/seed<k>/
        return f"{name} ({method})" if name == "train" else name
    return name.split("-")[0]  # behaviour-<domain>, dataset-<task>, noisy_dataset-<task>


def stage_times(paths: Paths) -> list[StageTime]:
    """Per stage, in pipeline order, from every benchmark file in the profile's tree."""
    stages: dict[str, StageTime] = {}
    for path in sorted(paths.results.rglob("*.benchmark.tsv")):
        name = _stage(path, paths.runs)
        stages.setdefault(name, StageTime(name)).add(*_read(path))
    order = ["behaviour", "dataset", "noisy_dataset", "download"]
    return sorted(stages.values(), key=lambda s: (order.index(s.stage) if s.stage in order else len(order), s.stage))


def timings_markdown(paths: Paths) -> str:
    rows = stage_times(paths)
    if not rows:
        return f"no benchmark files under {paths.results}: run the profile with Snakemake first."
    total = StageTime("**all jobs**", sum(r.jobs for r in rows), sum(r.wall_s for r in rows),
                      max(r.longest_s for r in rows), sum(r.cpu_s for r in rows))
    lines = ["| stage | jobs | wall s, summed | longest job, s | CPU s, at least |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {r.stage} | {r.jobs} | {r.wall_s:.0f} | {r.longest_s:.0f} | {r.cpu_s:.0f} |" for r in [*rows, total]]
    return "\n".join(lines + ["", CPU_NOTE])
