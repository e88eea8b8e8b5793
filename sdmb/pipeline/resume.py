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

import subprocess
import sys
import time
from pathlib import Path

from sdmb.core.errors import UserError
from sdmb.core.layout import Paths
from sdmb.core.plan import Plan, PlannedRun
from sdmb.data.tasks import get_task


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


class Snakemake:
    """The Snakefile, called for some targets of one profile's tree."""

    def __init__(self, params_file: str, profile: str, root: str | None, cores: int):
        self.command = ["snakemake", "--cores", str(cores)]
        self.config = ["--configfile", params_file, "--config", f"profile={profile}",
                       *([f"root={root}"] if root is not None else [])]
        self.sdmb = [sys.executable, "-m", "sdmb.cli", "--params", params_file, "--profile", profile,
                     *(["--root", root] if root is not None else [])]

    def tables_so_far(self) -> None:
        """The tables of the runs recorded so far (the others listed as missing), for a commit between sessions;
        made outside Snakemake, so never recorded: the last batch's call makes the profile's own."""
        if subprocess.run([*self.sdmb, "tables"]).returncode:
            raise UserError("the tables of the runs made so far failed: see the message above; the runs stay recorded.")

    def __call__(self, targets: list[Path]) -> None:
        """Runs the targets (none: the profile's own target, its tables and appendix)."""
        command = [*self.command, *map(str, targets), *self.config]  # --config takes every word after it
        print("sdmb: " + " ".join(command), file=sys.stderr)
        if subprocess.run(command).returncode:
            raise UserError("a Snakemake call of `sdmb resume` failed: see its log above; after `snakemake --unlock` "
                            "the same `sdmb resume` goes on from the last recorded batch.")


def resume(snakemake: Snakemake, plan: Plan, paths: Paths, batch_size: int, within_hours: float | None,
           clock=time.monotonic) -> dict:
    """The data of the missing runs, then the runs in batches, then the tables; stops before a batch that would overrun."""
    deadline = None if within_hours is None else clock() + within_hours * 3600
    missing = missing_runs(plan, paths)
    done, slowest = 0, 0.0
    if missing:
        print(f"sdmb: {len(plan.runs) - len(missing)} of {len(plan.runs)} runs recorded; first the data of the "
              f"other {len(missing)}", file=sys.stderr)
        snakemake(datasets_for(missing, paths))
    todo = batches(missing, batch_size)
    for number, batch in enumerate(todo, 1):
        if deadline is not None and clock() + slowest > deadline:
            break
        names = ", ".join(f"{run.task}/{run.method}/seed{run.seed}" for run in batch)
        print(f"sdmb: batch {number} of {len(todo)}: {names}", file=sys.stderr)
        started = clock()
        snakemake([path for run in batch for path in run_outputs(plan, paths, run)])
        slowest = max(slowest, clock() - started)
        done += len(batch)
    left = len(missing) - done
    if left == 0:
        snakemake([])
    elif done:
        snakemake.tables_so_far()
    print(f"sdmb: {done} runs made and recorded now, {left} left" + ("; the tables and appendix are up to date" if not left
          else f": commit {paths.results} and run `sdmb --profile {plan.profile} resume` again to go on"), file=sys.stderr)
    return {"made": done, "left": left}
