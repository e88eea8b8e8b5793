"""The budget ladder's report: each baseline's level against its published score, and what the rungs decide."""

import csv
from pathlib import Path

import pandas as pd

from sdmb.reports.budget import build_budget, is_rung, read_baselines
from sdmb.reports.collect import RunRecord


def _record(task: str, method: str, seed: int, steps: int, schedule: str, last: float) -> RunRecord:
    evaluations = [{"step": s, "target": 3600.0, "normalized_mean": last * s / steps} for s in range(steps // 4, steps + 1, steps // 4)]
    evaluations.append({"step": steps, "target": 1800.0, "normalized_mean": last + 5})
    metrics = {"task": task, "method": method, "seed": seed, "profile": "ladder", "protocol": {"targets": [3600.0, 1800.0]},
               "evaluations": evaluations, "last": {"normalized_mean": last}, "best": {"normalized_mean": last + 5},
               "train": {"wall_time_s": steps / 20}, "cpu": "AMD EPYC (AVX2; 2 cores)",
               "config": {"model": {"embed_dim": 64}, "train": {"steps": steps, "schedule": schedule}}}
    return RunRecord(task, method, seed, Path("m.json"), Path("e.json"), metrics)


def test_the_ladders_rungs_are_a_baselines_budget_and_schedule_only():
    assert is_rung("dt") and is_rung("dt@steps=16000") and is_rung("pssa@steps=50000@schedule=cosine")
    assert not is_rung("sdmb@steps=16000") and not is_rung("pssa@bf16=false") and not is_rung("dt@embed_dim=128")


def test_the_report_names_the_first_budget_at_which_each_baseline_reaches_its_published_level(tmp_path):
    # hopper-medium: DT published 67.6, PSSA 58.3, BC 53.51 / 69.04 (CORL last / best)
    records = [_record("hopper-medium", "dt", 0, 4000, "linear-warmup", 30.0),
               _record("hopper-medium", "dt@steps=16000", 0, 16000, "linear-warmup", 57.0),  # best 62: 92%
               _record("hopper-medium", "dt@steps=16000@schedule=cosine", 0, 16000, "cosine", 62.0),  # 92%
               _record("hopper-medium", "pssa", 0, 4000, "cosine", 40.0),
               _record("hopper-medium", "pssa@steps=16000", 0, 16000, "cosine", 50.0),
               _record("hopper-medium", "bc", 0, 4000, "constant", 52.0), _record("hopper-medium", "bc", 1, 4000, "constant", 50.0)]
    written = build_budget(records, tmp_path)
    text = (tmp_path / "budget.md").read_text()
    assert "- `last`: BC first at 4,000 steps (constant) on hopper-medium; DT first at 16,000 steps (cosine) on " \
           "hopper-medium; PSSA at none of its measured budgets on hopper-medium (at most 86%); no measured budget " \
           "holds every baseline at its level." in text
    assert "| dt | cosine | 16,000 | 1 × 1 | 62.0 | 67.0 | 92% | 99% |" in text
    assert "- `best`: BC at none of its measured budgets on hopper-medium (at most 81%); DT first at 16,000 steps " \
           "(cosine, linear-warmup) on hopper-medium;" in text  # both schedules reach it at 16k under best
    assert "- 6 of the 6 rungs have fewer than 3 seeds (bc constant 4,000, " in text and "a first look, not a level." in text
    assert "| bc | constant | 4,000 | 1 × 2 | 51.0 | 56.0 | 95% | 81% ⚠ |" in text  # the mean over seeds, per protocol's source
    assert "CORL README (tinkoff-ai/CORL@022e449b)" in text and "AMD EPYC (AVX2; 2 cores)" in text
    assert (tmp_path / "figures/budget-hopper-medium.png") in written and (tmp_path / "figures/budget-hopper-medium.png").exists()
    frame = pd.read_csv(tmp_path / "budget.csv")
    assert len(frame) == 7 and set(frame["schedule"]) == {"linear-warmup", "cosine", "constant"}


def test_a_level_is_left_out_where_a_rung_ran_on_a_task_without_a_published_score(tmp_path):
    records = [_record("hopper-medium", "dt", 0, 4000, "linear-warmup", 67.6),
               _record("pendulum-medium", "dt", 0, 4000, "linear-warmup", 10.0)]
    build_budget(records, tmp_path)
    assert "| dt | linear-warmup | 4,000 | 2 × 1 | 38.8 | 43.8 | — | — |" in (tmp_path / "budget.md").read_text()


def test_rungs_are_compared_on_the_tasks_they_all_ran(tmp_path):
    # the frozen rung holds two tasks, the new one only hopper so far: both are read on hopper-medium alone
    records = [_record("hopper-medium", "dt", 0, 4000, "linear-warmup", 33.8),
               _record("walker2d-medium", "dt", 0, 4000, "linear-warmup", 74.0),
               _record("hopper-medium", "dt@steps=16000", 0, 16000, "linear-warmup", 67.6)]
    build_budget(records, tmp_path)
    text = (tmp_path / "budget.md").read_text()
    assert "| dt | linear-warmup | 4,000 | 1 × 1 | 33.8 | 38.8 | 50% ⚠ |" in text
    assert "| dt | linear-warmup | 16,000 | 1 × 1 | 67.6 | 72.6 | 100% |" in text
    assert "DT first at 16,000 steps (linear-warmup) on hopper-medium" in text
    assert "| walker2d-medium | dt | linear-warmup | 4,000 | 1 | 74.0 |" in text  # every rung still shown by task


def test_the_published_dt_and_pssa_scores_are_the_papers_table_1_columns():
    published = read_baselines()
    with open("paper/reported.csv", newline="") as handle:
        table1 = {(row["method"].lower(), row["task"]): float(row["mean"]) for row in csv.DictReader(handle) if row["table"] == "1"}
    rows = [(key, value) for key, value in published.items() if key[0] in ("dt", "pssa")]
    assert len(rows) == 8 and all(value.last == value.best == table1[key] for key, value in rows)
    assert {task for (_, task) in published} == {"hopper-medium", "walker2d-medium", "halfcheetah-medium", "hopper-medium-replay"}
