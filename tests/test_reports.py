"""Reports: aggregation with known answers, and tables / figures / appendix / manifest from synthetic runs."""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from rliable import metrics as rly
from scipy.stats import norm
from scipy.stats import t as student_t

from sdmb.core.io import read_json, sha256_of, write_json
from sdmb.core.layout import Paths
from sdmb.reports import Plan, PlannedRun, ReportSettings, build_appendix, build_tables
from sdmb.reports.appendix import compile_pdf, escape
from sdmb.reports.collect import RunRecord, collect_runs, expects_energy, mean_of_last
from sdmb.reports.grids import Section, dataset_grid, energy_totals_grid, expert_levels_note, hyperparameter_grid
from sdmb.reports.markdown import _beside_d4rl
from sdmb.reports.report import DatasetInfo, assemble_report, dataset_infos
from sdmb.reports.statistics import (
                                     AGGREGATES,
                                     compute_aggregates,
                                     improvement_batch,
                                     interval_estimates,
                                     probability_of_improvement,
                                     )
from sdmb.reports.tables import data_caveats

REPORTED = Path(__file__).resolve().parents[1] / "paper" / "reported.csv"
REPS = 200  # bootstrap replicates in tests: enough for the known bounds below, fast


# ------------------------------------------------------------------------- statistics
def test_equal_seeds_collapse_every_interval_to_the_value():
    estimates = interval_estimates(np.full((3, 2), 42.0), reps=REPS)
    for name in ("IQM", "Mean", "Median"):
        assert (estimates[name].point, estimates[name].low, estimates[name].high) == (42.0, 42.0, 42.0)


def test_iqm_mean_median_by_hand():
    # 4 runs x 2 tasks; the 8 scores sorted are 0 1 2 3 4 5 6 100: the IQM drops 2 at each end.
    scores = np.array([[0.0, 4.0], [1.0, 5.0], [2.0, 6.0], [3.0, 100.0]])
    estimates = interval_estimates(scores, reps=REPS)
    assert estimates["IQM"].point == pytest.approx(3.5)
    assert estimates["Mean"].point == pytest.approx(121 / 8)
    assert estimates["Median"].point == pytest.approx(np.median([1.5, 28.75]))


def test_bootstrap_interval_bounds_by_hand():
    # Two runs, one task: the adjusted runs are 5 -+ 5 sqrt(2) (residuals times sqrt(n / (n - 1))), a resampled
    # mean is either of them or 5 with probability 1/4, 1/2, 1/4, so the 2.5% and 97.5% percentiles of 200
    # replicates are the extremes; with 1 degree of freedom the half-widths are widened by t_1 / z.
    estimates = interval_estimates(np.array([[0.0], [10.0]]), reps=REPS)
    half = 5 * math.sqrt(2) * student_t.ppf(0.975, 1) / norm.ppf(0.975)
    assert estimates["Mean"].point == 5.0
    assert (estimates["Mean"].low, estimates["Mean"].high) == pytest.approx((5 - half, 5 + half))


def test_optimality_gap_uses_the_0_100_scale():
    # rliable's default gamma = 1 would give 0 for every score above 1.
    assert interval_estimates(np.full((2, 2), 50.0), reps=REPS)["Optimality gap"].point == pytest.approx(50.0)
    assert interval_estimates(np.full((2, 2), 120.0), reps=REPS)["Optimality gap"].point == pytest.approx(0.0)
    mixed = np.array([[20.0, 150.0], [60.0, 100.0]])  # clipped at 100: gap = 100 - (20 + 100 + 60 + 100) / 4
    assert interval_estimates(mixed, reps=REPS)["Optimality gap"].point == pytest.approx(30.0)


def test_vectorised_statistics_equal_rliable():
    rng = np.random.default_rng(3)
    batch = rng.normal(50, 30, size=(6, 5, 4))  # [reps, runs, tasks]
    for name, (point, vectorised) in AGGREGATES.items():
        np.testing.assert_allclose(vectorised(batch), [point(b) for b in batch], err_msg=name)
    other = rng.integers(0, 5, size=(6, 3, 4)).astype(float)  # ties included
    ties = rng.integers(0, 5, size=(6, 5, 4)).astype(float)
    np.testing.assert_allclose(improvement_batch(ties, other),
                               [rly.probability_of_improvement(x, y) for x, y in zip(ties, other)])


def test_probability_of_improvement_of_a_dominating_method_is_one():
    worse = np.array([[10.0, 20.0], [11.0, 21.0], [12.0, 22.0]])
    better = worse + 50.0
    interval = probability_of_improvement(better, worse, reps=REPS)
    assert (interval.point, interval.low, interval.high) == (1.0, 1.0, 1.0)
    assert probability_of_improvement(worse, better, reps=REPS).point == 0.0
    assert probability_of_improvement(worse, worse, reps=REPS).point == 0.5


def test_bootstrap_is_reproducible_and_seeded():
    scores = np.random.default_rng(0).normal(50, 20, size=(5, 3))
    assert interval_estimates(scores, reps=REPS, seed=7) == interval_estimates(scores, reps=REPS, seed=7)
    assert interval_estimates(scores, reps=REPS, seed=7) != interval_estimates(scores, reps=REPS, seed=8)


def test_intervals_agree_with_rliable_library_when_it_imports():
    try:
        from rliable import library
    except Exception as error:  # rliable.library needs arch, which breaks under pandas 3 (arch 7)
        pytest.skip(f"rliable.library does not import here: {error}")
    scores = np.random.default_rng(1).normal(50, 20, size=(10, 4))
    ours = interval_estimates(scores, reps=5000)["IQM"]
    _, theirs = library.get_interval_estimates({"m": scores}, lambda s: np.array([rly.aggregate_iqm(s)]), reps=5000)
    assert ours.low == pytest.approx(theirs["m"][0, 0], abs=1.5) and ours.high == pytest.approx(theirs["m"][1, 0], abs=1.5)


def test_aggregates_use_common_tasks_and_rectangular_seeds():
    rows = [("a", "sdmb", s, 80.0 + s) for s in range(3)] + [("b", "sdmb", s, 60.0) for s in range(2)]
    rows += [("a", "pssa", s, 10.0) for s in range(3)] + [("b", "pssa", s, 20.0) for s in range(3)]
    rows += [("a", "sdmb-noentropy", 0, 5.0)]  # covers one of the two common tasks: left out, with a reason
    frame = pd.DataFrame([{"task": t, "method": m, "seed": s, "protocol": "last", "score": v} for t, m, s, v in rows])
    agg = compute_aggregates(frame, "last", reps=REPS)
    assert agg.tasks == ["a", "b"]
    assert agg.runs_per_task == {"pssa": 3, "sdmb": 2}
    assert agg.estimates["sdmb"]["Mean"].point == pytest.approx(np.mean([80, 81, 60, 60]))
    assert agg.improvement[("sdmb", "pssa")].point == 1.0
    assert "sdmb-noentropy" in agg.excluded


# ------------------------------------------------------------------------- synthetic runs
TASK_MR, TASK_DOOR, TASK_SMOKE, TASK_PEN = "hopper-medium-replay", "door-expert", "pendulum-medium", "pen-human"
METHODS = ("bc", "dt", "pssa", "sdmb", "sdmb-noentropy")
SEEDS = (0, 1, 2)
PEN_REASON = "needs the Minari dataset D4RL/pen/human-v2; run `sdmb dataset pen-human` online"
# Last-protocol scores per (task, method): SDMB strictly above every other method on every task.
LAST = {
    (task, method): [base + 10 * i + s * 5.0 for s in SEEDS]
    for task, base in ((TASK_MR, 30.0), (TASK_DOOR, 40.0), (TASK_SMOKE, 20.0))
    for i, method in enumerate(("bc", "dt", "pssa", "sdmb-noentropy", "sdmb"))
}
LAST[(TASK_MR, "sdmb")] = [80.0, 85.0, 90.0]
ENERGY = {"dt": 400.0, "pssa": 100.0, "sdmb": 50.0}
MISSING = [PlannedRun(TASK_MR, "dt", 2)] + [PlannedRun(TASK_DOOR, "bc", s) for s in SEEDS]
# The data helper's contract: metrics.json `dataset` carries the data's returns and D4RL's.
RETURNS_MR = {"mean": 470.0, "std": 300.0, "min": 10.0, "max": 3000.0, "normalized_mean": 15.07,
              "normalized_std": 9.2, "episodes": 2041}
D4RL_MR = {"return_mean": 467.3, "normalized_mean": 15.0, "episodes": 2041, "steps": 402000, "source": "D4RL paper"}
RETURNS_SMOKE = {"mean": -700.0, "std": 200.0, "min": -1500.0, "max": -100.0, "normalized_mean": 42.0,
                 "normalized_std": 11.0, "episodes": 50}
PARAMS = {
    "train": {"steps": 1000, "lr": 1e-4, "schedule": "cosine_warmup"},
    "methods": {"sdmb": {"beta": 0.01, "alpha": 2, "entropy_lambda": 0.1}, "dt": {"model": {"embed_dim": 64}}},
    "note": "50% of 10 & more_things #1",
}
GROWING = {"walker2d-medium": ("synthetic-next", "out/synthetic-next/results/tables.md")}  # built by another profile
SETTINGS = ReportSettings("synthetic", PARAMS, REPORTED, bootstrap_reps=REPS, growing=GROWING)


def _metrics(task: str, method: str, seed: int, last: float) -> dict:
    targets = [3600.0, 1800.0]
    evaluations = []
    for step, offset in ((500, -20.0), (1000, 0.0)):
        for target, extra in zip(targets, (0.0, 3.0)):
            value = last + offset + (extra if step == 1000 else 0.0)
            evaluations.append({"step": step, "target": target, "returns": [value * 10, value * 10],
                                "lengths": [100, 100], "normalized": [value, value], "normalized_mean": value})
    best = max(evaluations, key=lambda e: e["normalized_mean"])
    firing = None
    if method in ("pssa", "sdmb", "sdmb-noentropy"):
        scale = 0.5 if method == "sdmb" else 1.0
        firing = {f"blocks.{i}.attn.q_lif": {"rate": scale * (0.1 + 0.05 * i), "per_timestep": [0.1] * 4} for i in range(2)}
    dataset = {"id": f"local/{task}", "source": "generated", "sha256": f"sha-{task}" + "0" * 50,
               "reference": [-20.272305, 3234.3], "reference_source": "d4rl"}
    if task == TASK_MR:
        dataset.update(returns=RETURNS_MR, d4rl=D4RL_MR)
    return {
        "task": task, "method": method, "seed": seed, "profile": "synthetic",
        "dataset": dataset,
        "protocol": {"eval_episodes": 2, "train_eval_episodes": 1, "targets": targets, "return_scale": 1000.0,
                     "last": "...", "best": "..."},
        "evaluations": evaluations,
        "last": {"step": 1000, "target": targets[0], "normalized_mean": last, "return_mean": last * 10},
        "best": {"step": best["step"], "target": best["target"], "normalized_mean": best["normalized_mean"],
                 "return_mean": best["normalized_mean"] * 10},
        "firing_rates": firing,
        "train": {"steps": 1000, "wall_time_s": 1.0, "log": [{"step": 1000, "loss": 0.1}]},
        "evaluate": {"wall_time_s": 1.0},
        "config": {"model": {"embed_dim": 64, "n_layers": 2}, "train": {"batch_size": 16, "lr": 1e-4}},
        "versions": {"torch": "x"}, "device": "cpu",
    }


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("reports")
    runs, data, ckpt = root / "results" / "runs", root / "data", root / "checkpoints"  # the layout of sdmb.core.layout
    for task in (TASK_MR, TASK_DOOR, TASK_SMOKE):
        info = {"task": task, "source": "generated", "ids": [f"local/{task}"], "sha256": f"sha-{task}" + "0" * 50,
                "episodes": 10, "steps": 1000, "reference": [-20.272305, 3234.3], "reference_source": "d4rl"}
        if task == TASK_SMOKE:  # runs evaluated before metrics carried the returns: dataset.json still has them
            info["returns"] = RETURNS_SMOKE
        write_json(data / task / "dataset.json", info)
    planned = [PlannedRun(t, m, s) for t in (TASK_MR, TASK_DOOR, TASK_SMOKE) for m in METHODS for s in SEEDS]
    for run in planned:
        if run in MISSING:
            continue
        folder = runs / run.task / run.method / f"seed{run.seed}"
        write_json(folder / "metrics.json", _metrics(run.task, run.method, run.seed, LAST[(run.task, run.method)][run.seed]))
        (ckpt / run.task / run.method / f"seed{run.seed}").mkdir(parents=True, exist_ok=True)
        (ckpt / run.task / run.method / f"seed{run.seed}" / "model.pt").write_bytes(b"weights")
        if run.task == TASK_MR and run.method in ENERGY:
            total = ENERGY[run.method]
            parts = {"embedding": 0.9, "self-attention": 0.4 * total, "mlp": 0.6 * total - 1.1, "prediction-head": 0.2}
            write_json(folder / "energy.json", {"task": run.task, "method": run.method, "seed": run.seed,
                                                "components": {**parts, "total": total}, "counts": {},
                                                "firing_rates_source": "metrics.json"})
    plan = Plan(planned, frozenset(r for r in planned if r.task == TASK_MR and r.method in ("dt", "pssa", "sdmb", "sdmb-noentropy")),
                {TASK_PEN: PEN_REASON})
    paths = Paths(root)
    out = build_tables(paths, plan, SETTINGS)
    tex = build_appendix(paths, plan, SETTINGS)
    return {"root": root, "paths": paths, "runs": runs, "data": data, "ckpt": ckpt, "plan": plan, "out": out, "tex": tex,
            "md": out.tables_md.read_text()}


def _section(md: str, title: str, level: str = "##") -> str:
    start = md.index(f"{level} {title}")
    end = md.find(f"\n{level} ", start + len(level) + 1)
    return md[start: end if end != -1 else None]


def _row(section: str, task: str, method: str) -> list[str]:
    """A row of a long-format table (Task, Method, ...)."""
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[0] == task and cells[1] == method:
            return cells
    raise AssertionError(f"no row {task} / {method} in:\n{section}")


def _pivot(md: str, number: str) -> dict[str, dict[str, str]]:
    """Table <number> of tables.md as {row label: {column: cell}}; a paired column is '<method> paper'."""
    section = _section(md, f"Table {number}:", "###" if number[-1].isalpha() else "##")
    lines = [line for line in section.splitlines() if line.startswith("|")]
    header, owner = [], ""
    for name in (c.strip() for c in lines[0].strip("|").split("|")):
        header.append(f"{owner} {name}" if name in ("paper", "D4RL") else name)
        owner = name if name not in ("paper", "D4RL") else owner
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in lines[2:]]
    return {cells[0]: dict(zip(header, cells)) for cells in rows}


def _footnotes(md: str, number: str) -> str:
    section = _section(md, f"Table {number}:", "###" if number[-1].isalpha() else "##")
    return "\n".join(line for line in section.splitlines() if line.startswith("- "))


def test_pivoted_tables_have_the_paper_values_from_reported_csv(workspace):
    md, reported = workspace["md"], pd.read_csv(REPORTED)
    for table, task, number in ((1, TASK_MR, "1a"), (2, TASK_DOOR, "2a"), (2, TASK_PEN, "2a")):
        row = _pivot(md, number)[task]
        for method in ("BC", "DT", "PSSA", "SDMB"):
            paper = reported[(reported.table == table) & (reported.task == task) & (reported.method == method)].iloc[0]
            expected = f"{paper['mean']:.1f}" + ("" if pd.isna(paper["std"]) else f" ± {paper['std']:.1f}")
            assert row[f"{method} paper"].strip("*") == expected
    # Methods without a paper value in a table have one column, and every method has one.
    assert "SDMB w/o entropy" in _pivot(md, "1a")[TASK_MR] and "SDMB w/o entropy paper" not in _pivot(md, "1a")[TASK_MR]
    ablation = _pivot(md, "3a")
    assert list(_pivot(md, "3a")[TASK_DOOR])[1:] == ["Data", "Data D4RL", "SDMB", "SDMB paper", "SDMB w/o entropy",
                                                     "SDMB w/o entropy paper", "PSSA", "PSSA paper"]
    assert ablation[TASK_DOOR]["SDMB w/o entropy paper"] == "104.9"
    assert ablation["door-human"]["SDMB paper"] == "" and ablation["door-human"]["PSSA"] == ""
    assert list(ablation)[-1] == "mean (3 of 5 tasks)"  # it averages the three measured rows, not the paper-only two
    notes = _footnotes(md, "3a")
    assert "Blank in the paper (paper): door-human (SDMB)" in notes
    assert "Not in profile 'synthetic': door-human; door-cloned" in notes
    extra = _pivot(md, "Ea")[TASK_SMOKE]
    assert "SDMB paper" not in extra and extra["SDMB"] == "**65.0 ± 4.1**"


def test_best_method_bold_protocols_and_mean_row(workspace):
    md = workspace["md"]
    last, best, last3 = (_pivot(md, n)[TASK_MR] for n in ("1a", "1b", "1c"))
    # last: 80, 85, 90 -> 85.0 ± 4.1 (population std), the best: bold; best: each seed's final secondary target, +3;
    # mean of the last 3 points at the primary target (here the 2 there are): (last - 20 + last) / 2.
    assert (last["SDMB"], best["SDMB"], last3["SDMB"]) == ("**85.0 ± 4.1**", "**88.0 ± 4.1**", "**75.0 ± 4.1**")
    assert last["PSSA"] == "55.0 ± 4.1" and last["SDMB paper"] == "**87.3 ± 24.1**"
    assert "As table 1a, under protocol 'best'" in _section(md, "Table 1b:", "###")
    mean = _pivot(md, "1a")["mean (1 task)"]
    assert mean["SDMB"] == "**85.0 ± 4.1**" and mean["SDMB paper"] == "**87.3**"
    csv = pd.read_csv(workspace["out"].tables_csv)
    rows = csv[(csv.table == "1") & (csv.task == TASK_MR) & (csv.method == "sdmb")].set_index("protocol")
    assert list(rows.index) == ["last", "best", "last3"]
    assert (rows.loc["last", "mean"], rows.loc["last3", "mean"]) == (pytest.approx(85.0), pytest.approx(75.0))
    assert rows.loc["last", "std"] == pytest.approx(np.std([80, 85, 90]))
    assert rows.loc["last", "difference"] == pytest.approx(85.0 - 87.3)
    long = _section(md, "Detail")
    assert _row(long, TASK_MR, "SDMB")[2:10] == ["3/3", "85.0 ± 4.1", "88.0 ± 4.1", "75.0 ± 4.1", "87.3 ± 24.1",
                                                  "-2.3", "+0.7", "-12.3"]
    assert "<details>" in long and "</details>" in long


def test_mean_of_last_points_at_the_primary_target():
    evaluations = [{"step": s, "target": t, "normalized_mean": v}
                   for s, v in ((1, 10.0), (2, 20.0), (3, 30.0), (4, 60.0)) for t in (3600.0, 1800.0)]
    evaluations = [dict(e, normalized_mean=e["normalized_mean"] + (100 if e["target"] == 1800.0 else 0)) for e in evaluations]
    metrics = {"protocol": {"targets": [3600.0, 1800.0]}, "evaluations": evaluations[::-1]}  # any order
    assert mean_of_last(metrics) == pytest.approx((20 + 30 + 60) / 3)
    assert mean_of_last(metrics, 1) == pytest.approx(60.0)


def test_dataset_averages_beside_d4rl_and_their_fallbacks(workspace):
    md = workspace["md"]
    row = _pivot(md, "1a")[TASK_MR]
    assert (row["Data"], row["Data D4RL"]) == ("15.1 ± 9.2", "15.0")  # from the runs' metrics.json
    extra = _pivot(md, "Ea")
    assert extra[TASK_SMOKE]["Data"] == "42.0 ± 11.0" and extra[TASK_SMOKE]["Data D4RL"] == ""  # from dataset.json
    door = _pivot(md, "2a")[TASK_DOOR]
    assert door["Data"] == "" and "rerun `sdmb evaluate`" in _footnotes(md, "2a")
    assert "Dataset unavailable" in _footnotes(md, "2a") and _pivot(md, "2a")[TASK_PEN]["Data"] == ""
    csv = pd.read_csv(workspace["out"].tables_csv)
    data = csv[(csv.method == "dataset average") & (csv.task == TASK_MR)].iloc[0]
    assert (data["mean"], data["paper_mean"]) == (pytest.approx(15.07), pytest.approx(15.0))
    assert "| hopper-medium-replay | generated |" in _section(md, "Setup")


def test_table_1_names_the_profile_building_its_missing_tasks(workspace):
    notes = _footnotes(workspace["md"], "1a")
    assert "Paper tasks not in profile 'synthetic': " in notes and "walker2d-medium" in notes
    assert ("Profile 'synthetic-next' is building walker2d-medium (docs/MUJOCO.md, \"Growing the frozen tree\")" in notes
            and "the runs so far: out/synthetic-next/results/tables.md." in notes)
    assert "is building" not in _footnotes(workspace["md"], "2a")  # no profile builds the Adroit tasks


def test_episode_counts_are_stated_for_final_and_intermediate_evaluations(workspace):
    text = "2 per target at the final evaluation, 1 at the intermediate ones"
    assert text in workspace["md"] and text in workspace["tex"].read_text()


def test_missing_and_unavailable_runs_leave_empty_cells_and_one_footnote(workspace):
    md = workspace["md"]
    assert _pivot(md, "1a")[TASK_MR]["DT"] == "42.5 ± 2.5†"
    assert "† Fewer seeds than planned: hopper-medium-replay (DT: 2 of 3 seeds)." in _footnotes(md, "1a")
    adroit = _pivot(md, "2a")
    assert adroit[TASK_DOOR]["BC"] == "" and adroit[TASK_PEN]["SDMB"] == ""
    notes = _footnotes(md, "2a")
    assert notes.count("Empty cells.") == 1 and "Missing run (see tables.csv): door-expert (BC)" in notes
    assert f"Dataset unavailable: {PEN_REASON}" in notes
    long = _section(md, "Detail")
    partial = _row(long, TASK_MR, "DT")
    assert partial[2] == "2/3" and "missing run: no metrics.json for seed2" in partial[-1]
    assert _row(long, TASK_PEN, "SDMB")[-1] == f"dataset unavailable: {PEN_REASON.replace('|', '')}"
    runs = pd.read_csv(workspace["out"].runs_csv)
    missing = runs[(runs.task == TASK_MR) & (runs.method == "dt") & (runs.seed == 2)]
    assert list(missing.status) == ["missing"] and "metrics.json not found" in missing.note.iloc[0]
    ok = runs[runs.status == "ok"]
    assert len(ok) == (len(METHODS) * len(SEEDS) * 3 - len(MISSING)) * 4  # 2 steps x 2 targets per run
    assert ok[ok.is_last].normalized_mean.sum() == pytest.approx(
        sum(v for (t, m), vals in LAST.items() for s, v in enumerate(vals) if PlannedRun(t, m, s) not in MISSING))


def test_energy_table_has_components_in_rows_and_methods_in_columns(workspace):
    md = workspace["md"]
    table = _pivot(md, "4")
    assert table["total"]["SDMB"] == "50.0 ± 0.0" and table["total"]["SDMB paper"] == "48.3"
    assert table["total"]["DT"] == "400.0 ± 0.0" and table["total"]["DT paper"] == "410.5"
    saving = table["SDMB total vs PSSA's"]
    assert saving["SDMB"] == "50.0 ± 0.0% below" and saving["SDMB paper"] == "49.7% below"
    assert table["embedding"]["SDMB w/o entropy"] == "" and "SDMB w/o entropy paper" not in table["embedding"]
    assert "Missing energy.json (see tables.csv): column SDMB w/o entropy" in _footnotes(md, "4")
    long = _section(md, "Detail")
    assert ("Total energy against PSSA's: SDMB 50.0 ± 0.0% below (n = 3), saving Δ +0.3 points against the paper's "
            "(paper: SDMB 49.7% below; 49.7% below from its table 4).") in long
    assert "| total | 400.0 ± 0.0 | 410.5 | -10.5 |" in long



def test_energy_totals_have_a_row_per_task_and_the_papers_row_last(workspace):
    """Table 4b, the appendix's energy for every task: one total per method and task, the paper's row last."""
    report = assemble_report(workspace["paths"], workspace["plan"], SETTINGS)
    first = report.energy[0]
    other = dataclasses.replace(first, task="walker2d-medium")
    grid = energy_totals_grid([first, other])
    labels = [f"{c.group} {c.label}".strip() for c in grid.columns]
    assert labels[:4] == ["Task", "total (µJ) DT", "total (µJ) PSSA", "total (µJ) SDMB"]
    assert "SDMB total vs PSSA's SDMB" in labels
    rows = {r[0].text: [c.text for c in r[1:]] for r in grid.rows}
    assert list(rows) == [TASK_MR, "walker2d-medium", f"paper ({TASK_MR})"]
    assert rows[TASK_MR][:3] == ["400.0 ± 0.0", "100.0 ± 0.0", "50.0 ± 0.0"] == rows["walker2d-medium"][:3]
    assert rows[f"paper ({TASK_MR})"][:3] == ["410.5", "96.1", "48.3"] and rows[f"paper ({TASK_MR})"][-1] == "49.7% below"
    assert grid.rules == {2} and any("SDMB w/o entropy" in f for f in grid.footnotes)


def test_an_expert_half_below_d4rls_is_named_in_the_dataset_table_and_the_score_tables():
    """Issue 27: where a 2-core budget stops short of D4RL's expert, no table passes the data for D4RL's."""
    level = {"return_mean": 5500.2, "normalized_mean": 46.9, "episodes": 1000, "target_return": 10656.43,
             "target_normalized": 88.1, "target_source": "D4RL's expert data", "reached": False,
             "policy": {"step": 980000, "return": 5567.9, "learner_steps": 1000448, "algorithm": "ppo"}}
    task = "halfcheetah-medium-expert"
    report = SimpleNamespace(datasets={task: DatasetInfo(task, "generated", expert_level=level)},
                             plan=Plan([], frozenset(), {}))
    notes = " ".join(dataset_grid(report).footnotes)
    assert (f"Expert level: {task}, expert half 5500.2 (norm. 46.9) against D4RL's expert data 10656.4 (norm. 88.1), "
            "not reached: the best policy of 1000448 PPO learner steps (its step 980000) stands in for D4RL's expert.") in notes
    assert expert_levels_note(report.datasets) in notes and expert_levels_note({"hopper-medium": DatasetInfo("hopper-medium")}) == ""
    run = RunRecord(task, "bc", 0, Path("m.json"), Path("e.json"), metrics={"dataset": {"expert_level": level}, "protocol": {}})
    assert any(n.startswith(f"{task}: the expert half of the data is below D4RL's expert level") for n in data_caveats([run], [task]))
    reached = RunRecord(task, "bc", 0, Path("m.json"), Path("e.json"),
                        metrics={"dataset": {"expert_level": {**level, "reached": True}}, "protocol": {}})
    assert data_caveats([reached], [task]) == []

def test_a_medium_expert_dataset_is_shown_beside_d4rls_pooled_figures():
    """Issue 27: dataset.json records no D4RL figures for medium-expert; the tables pool its medium and expert files'."""
    task = "hopper-medium-expert"
    recorded = {"source": "generated", "episodes": 3465, "steps": 2_000_000, "reference": [-20.272305, 3234.3],
                "reference_source": "d4rl", "d4rl": None,
                "returns": {"mean": 1783.8, "std": 817.9, "min": 171.9, "max": 3317.4, "normalized_mean": 55.4}}
    infos, _ = dataset_infos([], {task: recorded}, [task])
    assert infos[task].d4rl["normalized_mean"] == pytest.approx(64.85, abs=0.01) and infos[task].d4rl["episodes"] == 3214
    report = SimpleNamespace(datasets=infos, plan=Plan([], frozenset(), {}))
    row = next(r for r in dataset_grid(report).rows if r[0].text == task)
    assert [c.text for c in row][6:8] == ["55.4", "64.9"]
    assert f"| {task} | 3465 / 3214 | 2000000 / — | 1784 / 2090 | 818 / 1040 |" in _beside_d4rl(report)
    assert "medium-expert: D4RL's medium and expert figures pooled" in _beside_d4rl(report)


def test_aggregates_in_tables_md(workspace):
    section = _section(workspace["md"], "Aggregate statistics")
    # BC has no door-expert run, so the common tasks are the other two, and the table says so.
    assert "over 2 task(s): hopper-medium-replay, pendulum-medium" in section
    assert "- door-expert left out of the aggregate: no run of bc." in section
    assert "| SDMB | PSSA | 1.00 [1.00, 1.00] |" in section and "| SDMB | DT | 1.00 [1.00, 1.00] |" in section
    # Mean of SDMB's last scores on the two tasks: (80 + 85 + 90 + 60 + 65 + 70) / 6.
    assert "| SDMB | 3 | 75.0 [" in section and "| 25.0 [" in section  # optimality gap = 100 - 75
    assert "### Protocol `mean of last 3`" in section


def test_figures_are_grids_written_and_linked(workspace):
    figures = Path(workspace["out"].tables_md).parent / "figures"
    for stem in ("curves", "aggregates", "profiles", "firing_rates", "energy"):
        for fmt in ("png", "pdf"):
            path = figures / f"{stem}.{fmt}"
            assert path.exists() and path.stat().st_size > 1000, path
        assert f"(figures/{stem}.png)" in workspace["md"]
    assert (figures / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tex = workspace["tex"].read_text()
    assert "one panel per task: mean over seeds (up to 3)" in tex and "one row per protocol" in tex


def _drawn(fig):
    """The figure laid out as when saved, and its renderer, for the extents of what it shows."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()
    return fig.canvas.get_renderer()


def _overlapping(texts, renderer) -> list[tuple[str, str]]:
    boxes = [(t.get_text(), t.get_window_extent(renderer)) for t in texts if t.get_visible() and t.get_text()]
    return [(a, b) for i, (a, box) in enumerate(boxes) for b, other in boxes[i + 1:] if box.overlaps(other)]


def test_energy_figure_groups_components_on_linear_axes_with_the_legend_outside(workspace):
    from sdmb.reports.figures import _energy_breakdown
    from sdmb.reports.paper import ENERGY_COMPONENTS
    from sdmb.reports.statistics import Summary

    report = assemble_report(workspace["paths"], workspace["plan"], SETTINGS)
    first = report.energy[0]
    other = dataclasses.replace(first, task="walker2d-medium", reductions={"sdmb": Summary(-29.0, 2.0, 3)})
    fig = _energy_breakdown([first, other])
    renderer = _drawn(fig)
    ours, paper, tasks = fig.axes  # the paper's task's components, the paper's table 4, SDMB vs PSSA per task
    parts = [c for c in ENERGY_COMPONENTS if c != "total"]
    measured = [m for m in first.methods if first.cells[("total", m)].summary is not None]  # SDMB w/o entropy has none
    assert [ax.get_yscale() for ax in fig.axes] == ["linear"] * 3
    bars = [p for p in ours.patches]
    assert len(bars) == len(parts) * len(measured) and {b.get_y() for b in bars} == {0.0}  # side by side, not stacked
    assert sorted(b.get_height() for b in bars) == pytest.approx(sorted(
        first.cells[(p, m)].summary.mean for p in parts for m in measured))
    assert len(paper.patches) == len(parts) * 3  # DT, PSSA and SDMB have paper values
    assert [t.get_text() for t in tasks.get_yticklabels()] == [TASK_MR, "walker2d-medium"]
    assert sorted(b.get_width() for b in tasks.patches) == pytest.approx([-50.0, 29.0])  # relative totals: minus the saving
    assert all(ax.get_legend() is None for ax in fig.axes) and len(fig.legends) == 1
    legend = fig.legends[0].get_window_extent(renderer)
    assert not any(legend.overlaps(ax.get_window_extent(renderer)) for ax in fig.axes)
    for ax in fig.axes:
        assert _overlapping(ax.get_xticklabels() + ax.get_yticklabels(), renderer) == [], ax.get_title()


def test_aggregate_figure_titles_do_not_overlap(workspace):
    from sdmb.reports.figures import _aggregate_intervals

    report = assemble_report(workspace["paths"], workspace["plan"], SETTINGS)
    fig = _aggregate_intervals({p: a for p, a in report.aggregates.items() if a.estimates})
    renderer = _drawn(fig)
    titles = [ax.title for ax in fig.axes] + [sub._suptitle for sub in fig.subfigs]
    assert _overlapping(titles, renderer) == []
    assert len(fig.subfigs) == 3 and {t.get_text() for t in titles} >= {"IQM", "Optimality gap (γ = 100)", "protocol 'best'"}


def test_manifest_hashes_inputs_and_outputs(workspace):
    manifest = read_json(workspace["out"].manifest)
    assert manifest["profile"] == "synthetic" and set(manifest["git"]) == {"commit", "dirty"}
    for package in ("torch", "numpy", "mujoco", "gymnasium", "gymnasium-robotics", "minari", "stable-baselines3",
                    "snakemake", "dvc", "rliable"):
        assert package in manifest["versions"]
    assert manifest["datasets"][TASK_MR]["sha256"] == f"sha-{TASK_MR}" + "0" * 50
    assert manifest["datasets"][TASK_PEN]["unavailable"] == PEN_REASON
    run = manifest["runs"][f"{TASK_MR}/sdmb/seed0"]
    metrics = workspace["runs"] / TASK_MR / "sdmb" / "seed0" / "metrics.json"
    assert run["metrics"]["sha256"] == sha256_of(metrics)
    assert run["energy"]["sha256"] == sha256_of(metrics.parent / "energy.json")
    assert run["checkpoint"]["sha256"] == sha256_of(workspace["ckpt"] / TASK_MR / "sdmb" / "seed0" / "model.pt")
    assert manifest["runs"][f"{TASK_MR}/dt/seed2"]["status"] == "missing"
    assert manifest["outputs"][str(workspace["out"].tables_md)] == sha256_of(workspace["out"].tables_md)


def test_rebuild_is_deterministic(workspace, tmp_path):
    w = workspace
    for folder in ("data", "checkpoints", "results/runs"):  # the same inputs in another tree
        (tmp_path / folder).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / folder).symlink_to(w["root"] / folder)
    again = build_tables(Paths(tmp_path), w["plan"], SETTINGS)
    in_workspace = lambda path: path.read_text().replace(str(tmp_path), str(w["root"]))  # noqa: E731  notes name the runs' folder
    assert in_workspace(again.tables_md) == w["md"]
    assert in_workspace(again.tables_csv) == w["out"].tables_csv.read_text()


def test_appendix_has_every_table_in_the_papers_layout(workspace):
    tex = workspace["tex"].read_text()
    for number in ("1a", "1b", "1c", "2a", "3a", "3c", "4", "A1", "A2", "A3"):
        assert rf"\tablenumber{{{number}}}" in tex, number
    assert r"\multicolumn{2}{c}{SDMB} & \multicolumn{1}{c}{}" not in tex  # single columns have no group
    assert r"\cmidrule(lr){4-5}" in tex and "ours & paper" in tex
    assert r"\textbf{87.3 $\pm$ 24.1}" in tex and r"42.5 $\pm$ 2.5$^\dagger$" in tex
    assert "E_{\\mathrm{MAC}} = 4.6" in tex and r"\toprule" in tex and r"\bottomrule" in tex
    assert r"50\% of 10 \& more\_things \#1" in tex
    assert (workspace["root"] / "results" / "tables.csv").as_posix().replace("_", r"\_") in tex.replace(r"/\allowbreak{}", "/")
    folders = re.search(r"\\graphicspath\{((?:\{[^}]*\})+)\}", tex).group(1)[1:-1].split("}{")
    assert folders[0] == "../results/figures/"  # from the .tex's folder first, then from the folders above it
    for name in re.findall(r"\\includegraphics\[[^]]*\]\{([^}]*)\}", tex):
        assert "/" not in name and (workspace["tex"].parent / folders[0] / name).exists()
    assert all(ord(c) < 128 for c in tex)


def test_headings_name_their_table(workspace):
    for line in workspace["md"].splitlines():
        if line.startswith("#"):
            assert line.count("(") == line.count(")") and not re.match(r"#+ Table \w+: \w+\)", line), line


def test_one_seed_shows_its_value_alone_and_a_saving_says_its_direction():
    from sdmb.reports.grids import fmt_energy, fmt_saving, fmt_summary
    from sdmb.reports.statistics import Summary

    assert (fmt_summary(Summary(40.0, 0.0, 1)), fmt_summary(Summary(40.0, 0.0, 3))) == ("40.0", "40.0 ± 0.0")
    assert (fmt_energy(Summary(0.9, 0.0, 1)), fmt_energy(Summary(0.9, 0.01, 2))) == ("0.9", "0.9 ± 0.01")
    assert (fmt_saving(Summary(-29.0, 0.0, 1)), fmt_saving(Summary(49.7, 2.5, 3))) == ("29.0% above", "49.7 ± 2.5% below")


def test_a_total_above_pssas_reads_above_not_a_negative_saving(workspace):
    from sdmb.reports.grids import SAVING_LABEL, energy_grid
    from sdmb.reports.statistics import Summary

    report = assemble_report(workspace["paths"], workspace["plan"], SETTINGS)
    above = dataclasses.replace(report.energy[0], reductions={"sdmb": Summary(-29.0, 3.7, 3)})
    grid = energy_grid([above])
    row = next(r for r in grid.rows if not isinstance(r, Section) and r[0].text == SAVING_LABEL)
    assert [c.text for c in row if c.text][1:] == ["29.0 ± 3.7% above", "49.7% below"]


def test_the_appendix_sets_symbols_as_math_and_punctuates_its_protocols(workspace):
    tex = workspace["tex"].read_text()
    assert escape("R_t = return-to-go, max_episode_steps") == r"$R_t$ = return-to-go, max\_episode\_steps"
    assert "$R_t$ = return-to-go" in tex and r"R\_t" not in tex  # the reading footnote
    assert ".;" not in tex and "scores.;" not in tex
    assert escape("rerun `sdmb evaluate`") == r"rerun \texttt{sdmb evaluate}" and not re.search(r"`[^`]+`", tex)


@pytest.mark.skipif(shutil.which("pdflatex") is None, reason="pdflatex is not installed")
def test_the_appendix_finds_its_figures_from_the_tree_root_as_from_its_own_folder(workspace, tmp_path):
    """pdflatex resolves graphics against the folder it runs in: `pdflatex paper/appendix.tex` from the root too."""
    compiled = compile_pdf(workspace["tex"], tmp_path / "appendix.pdf", run_from=workspace["root"])
    assert compiled.pdf.read_bytes()[:4] == b"%PDF" and "not found" not in compiled.log
    assert compiled.pages == compile_pdf(workspace["tex"], tmp_path / "beside.pdf").pages


def test_hyperparameters_state_shared_settings_once_and_mark_overrides():
    params = {
        "profile": {"tasks": ["hopper-medium"], "seeds": [0, 1], "train": {"steps": 400},
                    "overrides": {"dt": {"model": {"embed_dim": 64}}}},
        "methods": {
            "bc": {"model": {"hidden_dim": 256}, "train": {"steps": 400, "lr": 1e-3}},
            "dt": {"model": {"embed_dim": 64, "n_layer": 3}, "train": {"steps": 400, "lr": 1e-4}},
            "newmethod": {"model": {"width": 7}, "train": {"steps": 400, "lr": 1e-4}},
        },
        "generation": {"hopper": {"algorithm": "ppo", "steps": 300}, "walker2d": {"algorithm": "ppo", "steps": 900}},
        "energy": {"e_mac_pj": 4.6},
    }
    grid = hyperparameter_grid(params, "quick")
    assert [c.label for c in grid.columns] == ["Setting", "BC", "DT", "newmethod"]
    sections = [r.text for r in grid.rows if isinstance(r, Section)]
    assert sections == ["Shared by every method", "Per method", "Profile", "Generation", "Energy"]
    rows = {r[0].text: r[1:] for r in grid.rows if not isinstance(r, Section)}
    steps = rows["train.steps"]
    assert len(steps) == 1 and steps[0].span == 3 and steps[0].text == "400" and steps[0].mark == "*"
    assert [c.text for c in rows["train.lr"]] == ["0.001", "0.0001", "0.0001"]  # differs: one cell per method
    assert [(c.text, c.mark) for c in rows["model.embed_dim"]] == [("", ""), ("64", "*"), ("", "")]
    assert rows["algorithm"][0].text == "ppo" and rows["steps"][0].text == "hopper: 300; walker2d: 900"
    assert rows["seeds"][0].text == "[0, 1]" and "overrides" not in rows


def test_escape_handles_latex_specials():
    assert escape("a_b & 50% #1 {x} ~ ^ \\") == r"a\_b \& 50\% \#1 \{x\} \textasciitilde{} \textasciicircum{} \textbackslash{}"
    assert escape("1.0 ± 0.2 µJ Δ †") == r"1.0 $\pm$ 0.2 $\mu$J $\Delta$ $^\dagger$"


@pytest.mark.skipif(shutil.which("pdflatex") is None, reason="pdflatex is not installed")
def test_appendix_compiles_with_pdflatex_without_overfull_boxes(workspace, tmp_path):
    compiled = compile_pdf(workspace["tex"], tmp_path / "appendix.pdf")
    assert compiled.pdf.read_bytes()[:4] == b"%PDF" and compiled.pages >= 1
    assert [p for p in compiled.overfull if p > 1.0] == [], compiled.overfull


def test_the_plan_with_unavailable_tasks_and_discovery(workspace):
    plan = Plan([PlannedRun("a", "dt", 0)], frozenset()).with_unavailable({"b": "no data"})
    assert plan.runs == [PlannedRun("a", "dt", 0)] and plan.unavailable == {"b": "no data"} and plan.tasks == ["a", "b"]
    assert not expects_energy(plan, PlannedRun("a", "dt", 0))
    found = Plan.discover(workspace["paths"])
    assert PlannedRun(TASK_MR, "sdmb", 0) in found.runs and PlannedRun(TASK_MR, "dt", 2) not in found.runs
    records = collect_runs(workspace["paths"], workspace["plan"])
    assert sum(not r.ok for r in records) == len(MISSING)


def test_a_smoke_sized_report_with_a_plugin_method_and_an_empty_one(tmp_path):
    # One seed of two methods and a method the paper does not have on the smoke task, and a
    # planned run with nothing on disk.
    paths, methods = Paths(tmp_path), ("bc", "dt", "newmethod")
    for method in methods:
        write_json(paths.metrics(TASK_SMOKE, method, 0), _metrics(TASK_SMOKE, method, 0, 40.0))
    plan = Plan([PlannedRun(TASK_SMOKE, m, 0) for m in methods])
    settings = ReportSettings("smoke", {}, REPORTED, bootstrap_reps=REPS)
    out = build_tables(paths, plan, settings)
    md = out.tables_md.read_text()
    row = _pivot(md, "Ea")[TASK_SMOKE]
    assert (row["DT"], row["newmethod"]) == ("40.0", "40.0")  # a tie: nothing in bold; one seed: no "± 0.0"
    assert _pivot(md, "Eb")[TASK_SMOKE]["DT"] == "43.0"
    assert "### Table Ea: Tasks not in the paper (protocol: last)" in md  # not "### Table Ea: last)"
    assert "one seed per cell (n = 1: its value alone, no spread)" in _section(md, "Table Ea:", "###")
    assert "| DT | 1 | 40.0 (one run per task: no CI) |" in _section(md, "Aggregate statistics")
    assert "No task of this table is in the profile." in _section(md, "Table 1")
    assert "Missing energy.json (see tables.csv): column DT" in _footnotes(md, "4")  # dt is an energy method
    empty_tree = Paths(tmp_path / "empty")
    empty = build_tables(empty_tree, plan, settings)
    text = empty.tables_md.read_text()
    assert "missing run: no metrics.json for seed0" in text and "No figure: no run has finished yet." in text
    tex = build_appendix(empty_tree, plan, settings)
    assert r"\tablenumber{4}" in tex.read_text()
    if shutil.which("pdflatex"):
        assert compile_pdf(tex, tmp_path / "empty.pdf").pages >= 1
