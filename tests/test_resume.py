"""`sdmb resume`: a long profile goes on, on a machine that has only the tree's committed records."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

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


def test_resume_remakes_the_data_then_only_the_missing_run(smoke_made_by_snakemake, tmp_path):
    """No data, no checkpoints (what git keeps of a tree) and one run's records not yet made: a plain
    `snakemake` would retrain every run; `sdmb resume` trains that run alone and ends in the records
    of the uninterrupted run (its scores, and the same weights)."""
    tree = copied(smoke_made_by_snakemake, tmp_path / "workflow")
    for made in ("data", "checkpoints"):
        shutil.rmtree(tree / "out/smoke" / made)
    missing = tree / SMOKE_RUNS / "bc/seed0"
    recorded = _scores(missing / "metrics.json")
    shutil.rmtree(missing)
    assert _planned(tree, "train") == 5  # the dataset job would update every run's input

    printed = run_in(["sdmb", "--profile", "smoke", "resume", "--cores", "2", "--batch", "1"], tree).stderr
    assert "4 of 5 runs recorded" in printed and "1 runs made and recorded now, 0 left" in printed
    trained = sorted(p.parent.relative_to(tree / "out/smoke/checkpoints").as_posix()
                     for p in (tree / "out/smoke/checkpoints").glob("*/*/seed*/model.pt"))
    assert trained == ["pendulum-medium/bc/seed0"]
    assert _scores(missing / "metrics.json") == recorded
    model = "out/smoke/checkpoints/pendulum-medium/bc/seed0/model.pt"
    assert weights_digest(tree / model) == weights_digest(smoke_made_by_snakemake / model)
    assert _planned(tree, "train") == 0 and _planned(tree, "tables") == 0


def test_resume_refuses_a_batch_of_no_runs(tmp_path):
    result = subprocess.run(["sdmb", "--profile", "smoke", "resume", "--batch", "0"], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip() == ("sdmb: error: sdmb resume: --cores and --batch must be at least 1 and --within a "
                                     "positive number of hours.")
