"""`sdmb resume`: a long profile goes on, on a machine that has only the tree's committed records."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from smoke_repo import ROOT, copied, run_in

from sdmb.running.checkpoints import weights_digest

SMOKE_RUNS = "out/smoke/results/runs/pendulum-medium"


def _planned(tree, rule: str) -> int:
    printed = run_in(["snakemake", "-n", "--cores", "2", "--config", "profile=smoke"], tree)
    found = re.search(rf"^{rule}\s+(\d+)$", printed.stdout + printed.stderr, re.MULTILINE)
    return int(found.group(1)) if found else 0


def _scores(metrics) -> dict:
    """A run's record less its wall times, which no two runs share."""
    def timeless(value):
        if isinstance(value, dict):
            return {k: timeless(v) for k, v in value.items() if k != "wall_time_s"}
        return [timeless(v) for v in value] if isinstance(value, list) else value
    return timeless(json.loads(metrics.read_text()))


def test_resume_remakes_the_data_then_only_the_missing_runs(smoke_made_by_snakemake, tmp_path):
    """No data, no checkpoints (what git keeps of a tree) and two runs' records not yet made: a plain
    `snakemake` would retrain every run; `sdmb resume` trains those two alone, a recorded batch each, and
    ends in the records of the uninterrupted run (its scores, and the same weights)."""
    tree = copied(smoke_made_by_snakemake, tmp_path / "workflow")
    for made in ("data", "checkpoints"):
        shutil.rmtree(tree / "out/smoke" / made)
    missing = {method: tree / SMOKE_RUNS / method / "seed0" for method in ("bc", "dt")}
    recorded = {method: _scores(folder / "metrics.json") for method, folder in missing.items()}
    for folder in missing.values():
        shutil.rmtree(folder)
    assert _planned(tree, "train") == 5  # the dataset job would update every run's input

    printed = run_in(["sdmb", "--profile", "smoke", "resume", "--cores", "2", "--batch", "1"], tree).stderr
    assert "3 of 5 runs recorded" in printed and "batch 2 of 2" in printed and "2 runs made and recorded now, 0 left" in printed

    trained = sorted(p.parent.relative_to(tree / "out/smoke/checkpoints").as_posix()
                     for p in (tree / "out/smoke/checkpoints").glob("*/*/seed*/model.pt"))
    assert trained == ["pendulum-medium/bc/seed0", "pendulum-medium/dt/seed0"]
    for method, folder in missing.items():
        assert _scores(folder / "metrics.json") == recorded[method]
        model = f"out/smoke/checkpoints/pendulum-medium/{method}/seed0/model.pt"
        assert weights_digest(tree / model) == weights_digest(smoke_made_by_snakemake / model)
    assert _planned(tree, "train") == 0 and _planned(tree, "tables") == 0


def test_resume_refuses_a_batch_of_no_runs(tmp_path):
    result = subprocess.run(["sdmb", "--profile", "smoke", "resume", "--batch", "0"], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip() == ("sdmb: error: sdmb resume: --cores and --batch must be at least 1 and --within a "
                                     "positive number of hours.")


class _Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class _Pipeline:
    """Stands in for the Snakefile's calls: each batch takes `batch_s` seconds of the clock."""

    def __init__(self, clock: _Clock, data_s: float, batch_s: float):
        self.clock, self.data_s, self.batch_s, self.calls, self.partial_tables = clock, data_s, batch_s, [], 0

    def __call__(self, targets=(), *, on_failure):
        targets = list(targets)
        self.calls.append([Path(t).parent.parent.name if t.name != "dataset.json" else "data" for t in targets][:1])
        self.clock.now += self.data_s if targets and targets[0].name == "dataset.json" else self.batch_s

    def tables_so_far(self):
        self.partial_tables += 1


def _smoke_plan(tmp_path, methods):
    from sdmb.core.layout import Paths
    from sdmb.core.plan import Plan, PlannedRun

    runs = [PlannedRun("pendulum-medium", method, 0) for method in methods]
    return Plan(runs, frozenset(runs), profile="smoke"), Paths(tmp_path)


def test_within_starts_no_batch_the_slowest_so_far_says_would_overrun(tmp_path):
    from sdmb.pipeline.resume import resume

    plan, paths = _smoke_plan(tmp_path, ["bc", "dt", "pssa", "sdmb"])
    clock = _Clock()
    pipeline = _Pipeline(clock, data_s=600, batch_s=1000)
    made = resume(pipeline, plan, paths, batch_size=1, within_hours=2800 / 3600, clock=clock)
    # data 600 s; batch 1 starts at 600 (no estimate yet), batch 2 at 1600 (+1000 <= 2800), batch 3 would end at 3600
    assert made == {"made": 2, "left": 2} and pipeline.calls == [["data"], ["bc"], ["dt"]]
    assert pipeline.partial_tables == 1  # the tables of what landed, for the commit between sessions


def test_without_a_limit_every_batch_runs_then_the_profile_s_own_target(tmp_path):
    from sdmb.pipeline.resume import resume

    plan, paths = _smoke_plan(tmp_path, ["bc", "dt", "pssa"])
    pipeline = _Pipeline(_Clock(), data_s=1, batch_s=1)
    assert resume(pipeline, plan, paths, batch_size=2, within_hours=None) == {"made": 3, "left": 0}
    assert pipeline.calls == [["data"], ["bc"], ["pssa"], []] and pipeline.partial_tables == 0


def test_tasks_makes_only_their_runs_and_leaves_the_profile_s_target_for_when_all_are_in(tmp_path):
    from sdmb.core.errors import UserError
    from sdmb.core.layout import Paths
    from sdmb.core.plan import Plan, PlannedRun
    from sdmb.pipeline.resume import resume

    runs = [PlannedRun(task, method, 0) for task in ("pendulum-medium", "pendulum-medium-replay") for method in ("bc", "dt")]
    plan, paths = Plan(runs, frozenset(runs), profile="smoke"), Paths(tmp_path)
    pipeline = _Pipeline(_Clock(), data_s=1, batch_s=1)
    made = resume(pipeline, plan, paths, batch_size=1, within_hours=None, tasks=["pendulum-medium-replay"])
    assert made == {"made": 2, "left": 2}  # the other task's two runs are still to come
    assert pipeline.calls == [["data"], ["bc"], ["dt"]] and pipeline.partial_tables == 1  # not the profile's own target
    with pytest.raises(UserError, match="hopper-medium is not a task of profile 'smoke'; name one of pendulum-medium, "):
        resume(pipeline, plan, paths, batch_size=1, within_hours=None, tasks=["hopper-medium"])


def test_a_growing_profile_whose_tasks_all_joined_its_base_runs_nothing(tmp_path, capsys):
    """mujoco-next once all nine tasks are frozen (docs/MUJOCO.md): no data, no batch, no tables of nothing."""
    from sdmb.core.layout import Paths
    from sdmb.core.plan import Plan
    from sdmb.pipeline.resume import resume

    pipeline = _Pipeline(_Clock(), data_s=1, batch_s=1)
    made = resume(pipeline, Plan([], frozenset(), profile="smoke-next"), Paths(tmp_path), batch_size=4, within_hours=2)
    assert made == {"made": 0, "left": 0} and pipeline.calls == [] and pipeline.partial_tables == 0
    assert "list a task under profiles.smoke-next.tasks" in capsys.readouterr().err
