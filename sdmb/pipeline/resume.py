"""Go on with a long profile on any machine that has the tree's committed records, a batch at a time.

A profile of many hours (the nine MuJoCo tasks: issue 27) is built across sessions on machines
that keep nothing but what git keeps: the runs' records (metrics.json, energy.json, the tree's
results/artifacts.json and stamps), never the data or the checkpoints. A plain `snakemake` there
would start again from nothing (measured on the smoke profile: a clone holding four of its five runs
planned all 19 jobs), for two reasons, and `sdmb resume` takes each away:

1. A missing run needs its dataset, which is not there, so Snakemake plans the dataset job, and
   then every job after it, the finished runs' too ("input files updated by another job").
   So the data come first, in a Snakemake call of their own. Generation is deterministic; the
   remade datasets hash as recorded, and the next call settles them together with the finished runs
   (sdmb/pipeline/freshness.py), so only the missing runs are planned (the same clone: 6 jobs).
2. The record is written when a Snakemake call succeeds (`onsuccess`), so a machine stopped in
   the middle of one long call loses the record of every run that call finished. So the runs go in
   batches, a call each, and `within` starts no batch that the slowest batch so far says would
   not end in time.

Each call is the Snakefile's own, so this adds no way of making an output: only an order.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

from sdmb.core.errors import UserError
from sdmb.core.layout import Paths
from sdmb.core.plan import Plan, PlannedRun
from sdmb.data.tasks import get_task
from sdmb.pipeline.calls import Pipeline


FAILED = ("a Snakemake call of `sdmb resume` failed: see its log above; after `snakemake --unlock` the same "
          "`sdmb resume` goes on from the last recorded batch.")


def run_outputs(plan: Plan, paths: Paths, run: PlannedRun) -> list[Path]:
    """What a finished run leaves in the committed records: its metrics, and its energy where it is counted."""
    outputs = [paths.metrics(run.task, run.method, run.seed)]
    if plan.energy_runs is None or run in plan.energy_runs:
        outputs.append(paths.energy(run.task, run.method, run.seed))
    return outputs


def missing_runs(plan: Plan, paths: Paths) -> list[PlannedRun]:
    """The planned runs, in the profile's order (tasks first), of which some record is not there yet."""
    return [run for run in plan.runs if not all(path.exists() for path in run_outputs(plan, paths, run))]


def datasets_for(runs: list[PlannedRun], paths: Paths) -> list[Path]:
    """The dataset records the runs read, a noisy task's clean parent before it."""
    tasks = dict.fromkeys(t for run in runs for t in (get_task(run.task).parent, run.task) if t is not None)
    return [paths.dataset_info(task) for task in tasks]


def batches(runs: list[PlannedRun], size: int) -> list[list[PlannedRun]]:
    return [runs[start:start + size] for start in range(0, len(runs), size)]


def resume(pipeline: Pipeline, plan: Plan, paths: Paths, batch_size: int, within_hours: float | None,
           clock=time.monotonic, tasks: Sequence[str] = ()) -> dict:
    """The data of the missing runs, then the runs in batches, then the tables; stops before a batch that would overrun.

    tasks: only these tasks' runs now (a profile's cheaper rows first: docs/MUJOCO.md), the others left for later."""
    unknown = [t for t in tasks if t not in plan.tasks]
    if unknown:
        raise UserError(f"sdmb resume --tasks: {unknown[0]} is not a task of profile '{plan.profile}'; "
                        f"name one of {', '.join(plan.tasks)}.")
    if not plan.runs:  # a growing profile whose tasks all joined its base (docs/MUJOCO.md)
        print(f"sdmb: profile '{plan.profile}' has no runs to make: list a task under profiles.{plan.profile}.tasks "
              "to grow it again.", file=sys.stderr)
        return {"made": 0, "left": 0}
    deadline = None if within_hours is None else clock() + within_hours * 3600
    every = missing_runs(plan, paths)
    missing = [run for run in every if not tasks or run.task in tasks]
    done, slowest = 0, 0.0
    if missing:
        now = f"{len(missing)} of the other {len(every)}" if len(missing) < len(every) else f"the other {len(missing)}"
        print(f"sdmb: {len(plan.runs) - len(every)} of {len(plan.runs)} runs recorded; first the data of {now}",
              file=sys.stderr)
        pipeline(datasets_for(missing, paths), on_failure=FAILED)
    todo = batches(missing, batch_size)
    for number, batch in enumerate(todo, 1):
        if deadline is not None and clock() + slowest > deadline:
            break
        names = ", ".join(f"{run.task}/{run.method}/seed{run.seed}" for run in batch)
        print(f"sdmb: batch {number} of {len(todo)}: {names}", file=sys.stderr)
        started = clock()
        pipeline([path for run in batch for path in run_outputs(plan, paths, run)], on_failure=FAILED)
        slowest = max(slowest, clock() - started)
        done += len(batch)
    left = len(every) - done
    if left == 0:
        pipeline(on_failure=FAILED)
    elif done:
        pipeline.tables_so_far()
    print(f"sdmb: {done} runs made and recorded now, {left} left" + ("; the tables and appendix are up to date" if not left
          else f": commit {paths.results} and run `sdmb --profile {plan.profile} resume` again to go on"), file=sys.stderr)
    return {"made": done, "left": left}
