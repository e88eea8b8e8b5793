"""Reports: aggregation with known answers, and tables / figures / appendix / manifest from synthetic runs."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rliable import metrics as rly

from sdmb.io import read_json, sha256_of, write_json
from sdmb.reports import Plan, PlannedRun, build_appendix, build_tables
from sdmb.reports.appendix import escape
from sdmb.reports.collect import collect_runs
from sdmb.reports.statistics import (
    AGGREGATES,
    compute_aggregates,
    improvement_batch,
    interval_estimates,
    probability_of_improvement,
)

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
    # Two runs, one task: a resampled mean is 0, 5 or 10 with probability 1/4, 1/2, 1/4, so the
    # 2.5% and 97.5% percentiles of 200 replicates are the extremes.
    estimates = interval_estimates(np.array([[0.0], [10.0]]), reps=REPS)
    assert (estimates["Mean"].point, estimates["Mean"].low, estimates["Mean"].high) == (5.0, 0.0, 10.0)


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
PARAMS = {
    "train": {"steps": 1000, "lr": 1e-4, "schedule": "cosine_warmup"},
    "methods": {"sdmb": {"beta": 0.01, "alpha": 2, "entropy_lambda": 0.1}, "dt": {"model": {"embed_dim": 64}}},
    "note": "50% of 10 & more_things #1",
}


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
    return {
        "task": task, "method": method, "seed": seed, "profile": "synthetic",
        "dataset": {"id": f"local/{task}", "source": "generated", "sha256": f"sha-{task}" + "0" * 50,
                    "reference": [-20.272305, 3234.3], "reference_source": "d4rl"},
        "protocol": {"eval_episodes": 2, "targets": targets, "return_scale": 1000.0, "last": "...", "best": "..."},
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
    runs, data, ckpt = root / "results" / "runs", root / "data", root / "checkpoints"
    for task in (TASK_MR, TASK_DOOR, TASK_SMOKE):
        write_json(data / task / "dataset.json", {
            "task": task, "source": "generated", "ids": [f"local/{task}"], "sha256": f"sha-{task}" + "0" * 50,
            "episodes": 10, "steps": 1000, "reference": [-20.272305, 3234.3], "reference_source": "d4rl"})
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
    plan = {"runs": [{"task": r.task, "method": r.method, "seed": r.seed} for r in planned],
            "unavailable": {TASK_PEN: PEN_REASON},
            "energy_runs": [{"task": r.task, "method": r.method, "seed": r.seed} for r in planned
                            if r.task == TASK_MR and r.method in ("dt", "pssa", "sdmb", "sdmb-noentropy")]}
    out = build_tables(runs, data, ckpt, plan, "synthetic", PARAMS, root / "results", REPORTED, bootstrap_reps=REPS)
    paper_dir = root / "paper"
    tex = build_appendix(runs, data, plan, "synthetic", PARAMS, REPORTED, root / "results" / "figures",
                         paper_dir / "appendix.tex", bootstrap_reps=REPS)
    return {"root": root, "runs": runs, "data": data, "ckpt": ckpt, "plan": plan, "out": out, "tex": tex,
            "md": out.tables_md.read_text()}


def _section(md: str, title: str) -> str:
    start = md.index(f"## {title}")
    end = md.find("\n## ", start + 3)
    return md[start: end if end != -1 else None]


def _row(section: str, task: str, method: str) -> list[str]:
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[0] == task and cells[1] == method:
            return cells
    raise AssertionError(f"no row {task} / {method} in:\n{section}")


def test_tables_md_has_the_paper_values_from_reported_csv(workspace):
    md, reported = workspace["md"], pd.read_csv(REPORTED)
    names = {"BC": "BC", "DT": "DT", "PSSA": "PSSA", "SDMB": "SDMB"}
    for table, task, title in ((1, TASK_MR, "Table 1"), (2, TASK_DOOR, "Table 2"), (2, TASK_PEN, "Table 2")):
        section = _section(md, title)
        for paper_name, shown in names.items():
            row = reported[(reported.table == table) & (reported.task == task) & (reported.method == paper_name)].iloc[0]
            expected = f"{row['mean']:.1f}" + ("" if pd.isna(row["std"]) else f" ± {row['std']:.1f}")
            assert _row(section, task, shown)[5] == expected
    ablation = _section(md, "Table 3")
    assert _row(ablation, TASK_DOOR, "SDMB w/o entropy")[5] == "104.9"
    assert _row(ablation, "door-human", "SDMB")[5] == "blank in the paper"
    assert _row(ablation, "door-human", "PSSA")[8] == "not in profile 'synthetic'"
    assert _row(_section(md, "Tasks not in the paper"), TASK_SMOKE, "SDMB")[5] == "not in the paper"


def test_reproduced_means_std_and_differences(workspace):
    cells = _row(_section(workspace["md"], "Table 1"), TASK_MR, "SDMB")
    # last: 80, 85, 90 -> 85.0 ± 4.1 (population std); best: each seed's final secondary target, +3.
    assert cells[2:5] == ["3/3", "85.0 ± 4.1", "88.0 ± 4.1"]
    assert cells[6:8] == ["-2.3", "+0.7"]  # paper 87.3
    csv = pd.read_csv(workspace["out"].tables_csv)
    row = csv[(csv.table == "1") & (csv.task == TASK_MR) & (csv.method == "sdmb") & (csv.protocol == "last")].iloc[0]
    assert (row["mean"], row["paper_mean"]) == (pytest.approx(85.0), pytest.approx(87.3))
    assert row["std"] == pytest.approx(np.std([80, 85, 90]))
    assert row["difference"] == pytest.approx(85.0 - 87.3)


def test_missing_and_unavailable_runs_keep_a_row_that_says_why(workspace):
    md = workspace["md"]
    partial = _row(_section(md, "Table 1"), TASK_MR, "DT")
    assert partial[2] == "2/3" and "missing run: no metrics.json for seed2" in partial[8]
    absent = _row(_section(md, "Table 2"), TASK_DOOR, "BC")
    assert absent[2] == "0/3" and absent[3] == "—" and absent[8].startswith("missing run")
    for method in ("BC", "DT", "PSSA", "SDMB"):
        assert _row(_section(md, "Table 2"), TASK_PEN, method)[8] == f"dataset unavailable: {PEN_REASON.replace('|', '')}"
    runs = pd.read_csv(workspace["out"].runs_csv)
    missing = runs[(runs.task == TASK_MR) & (runs.method == "dt") & (runs.seed == 2)]
    assert list(missing.status) == ["missing"] and "metrics.json not found" in missing.note.iloc[0]
    ok = runs[runs.status == "ok"]
    assert len(ok) == (len(METHODS) * len(SEEDS) * 3 - len(MISSING)) * 4  # 2 steps x 2 targets per run
    assert ok[ok.is_last].normalized_mean.sum() == pytest.approx(
        sum(v for (t, m), vals in LAST.items() for s, v in enumerate(vals) if PlannedRun(t, m, s) not in MISSING))


def test_energy_table_and_reduction(workspace):
    section = _section(workspace["md"], "Table 4")
    total = next(line for line in section.splitlines() if line.startswith("| total"))
    assert "| 50.0 ± 0.0 | 48.3 | +1.7 |" in total
    assert "| 400.0 ± 0.0 | 410.5 | -10.5 |" in total
    assert "50.0% ± 0.0 (n=3) (paper: 49.7%; 49.7% from its table 4; Δ +0.3 points)" in section
    assert "missing energy" in section  # sdmb-noentropy was planned an energy run and has none


def test_aggregates_in_tables_md(workspace):
    section = _section(workspace["md"], "Aggregate statistics")
    # BC has no door-expert run, so the common tasks are the other two, and the table says so.
    assert "over 2 task(s): hopper-medium-replay, pendulum-medium" in section
    assert "- door-expert left out of the aggregate: no run of bc." in section
    assert "| SDMB | PSSA | 1.00 [1.00, 1.00] |" in section and "| SDMB | DT | 1.00 [1.00, 1.00] |" in section
    # Mean of SDMB's last scores on the two tasks: (80 + 85 + 90 + 60 + 65 + 70) / 6.
    assert "| SDMB | 3 | 75.0 [" in section and "| 25.0 [" in section  # optimality gap = 100 - 75


def test_figures_are_written_and_linked(workspace):
    figures = Path(workspace["out"].tables_md).parent / "figures"
    stems = [f"curves_{TASK_MR}", "aggregate_last", "aggregate_best", "profile_last", "profile_best",
             f"firing_rates_{TASK_MR}", f"energy_{TASK_MR}"]
    for stem in stems:
        for fmt in ("png", "pdf"):
            path = figures / f"{stem}.{fmt}"
            assert path.exists() and path.stat().st_size > 1000, path
        assert f"(figures/{stem}.png)" in workspace["md"]
    assert (figures / f"{stems[0]}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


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
    again = build_tables(w["runs"], w["data"], w["ckpt"], w["plan"], "synthetic", PARAMS, tmp_path, REPORTED,
                         bootstrap_reps=REPS)
    assert again.tables_md.read_text() == w["md"]
    assert again.tables_csv.read_bytes() == w["out"].tables_csv.read_bytes()


def test_appendix_has_every_table_and_hyperparameter(workspace):
    tex = workspace["tex"].read_text()
    for number in (1, 2, 3, 4):
        assert rf"\setcounter{{table}}{{{number - 1}}}" in tex and rf"\label{{tab:table{number}}}" in tex
    for caption in ("MuJoCo. Normalised scores", "Adroit. Normalised scores", "ablation of the entropy term",
                    "Energy consumption per component"):
        assert caption in tex
    for key, value in (("steps", "1000"), ("lr", "0.0001"), ("schedule", r"cosine\_warmup"),
                       ("sdmb.beta", "0.01"), ("sdmb.alpha", "2"), ("sdmb.entropy\\_lambda", "0.1"),
                       ("dt.model.embed\\_dim", "64"), ("note", r"50\% of 10 \& more\_things \#1")):
        assert f"{key} & {value} \\\\" in tex, key
    assert "E_{\\mathrm{MAC}} = 4.6" in tex and "E_{\\mathrm{AC}} = 0.9" in tex
    assert "87.3 $\\pm$ 24.1" in tex and "49.7\\%" in tex
    for path in re.findall(r"\\includegraphics\[[^]]*\]\{([^}]*)\}", tex):
        assert path.startswith("../results/figures/") and (workspace["tex"].parent / path).exists()
    assert all(ord(c) < 128 for c in tex)


def test_escape_handles_latex_specials():
    assert escape("a_b & 50% #1 {x} ~ ^ \\") == r"a\_b \& 50\% \#1 \{x\} \textasciitilde{} \textasciicircum{} \textbackslash{}"
    assert escape("1.0 ± 0.2 µJ Δ") == r"1.0 $\pm$ 0.2 $\mu$J $\Delta$"


@pytest.mark.skipif(shutil.which("pdflatex") is None, reason="pdflatex is not installed")
def test_appendix_compiles_with_pdflatex(workspace):
    from sdmb.reports.appendix import compile_pdf

    pdf = compile_pdf(workspace["tex"])
    assert pdf.exists() and pdf.read_bytes()[:4] == b"%PDF"


def test_plan_forms_and_discovery(workspace):
    as_list = Plan.coerce([{"task": "a", "method": "dt", "seed": 0}, {"task": "b", "reason": "no data"}])
    assert as_list.runs == [PlannedRun("a", "dt", 0)] and as_list.unavailable == {"b": "no data"}
    found = Plan.discover(workspace["runs"])
    assert PlannedRun(TASK_MR, "sdmb", 0) in found.runs and PlannedRun(TASK_MR, "dt", 2) not in found.runs
    records = collect_runs(workspace["runs"], Plan.coerce(workspace["plan"]))
    assert sum(not r.ok for r in records) == len(MISSING)


def test_a_smoke_sized_report_and_an_empty_one(tmp_path):
    # One seed of two methods on the smoke task, and a planned run with nothing on disk.
    runs = tmp_path / "runs"
    for method in ("bc", "dt"):
        write_json(runs / TASK_SMOKE / method / "seed0" / "metrics.json", _metrics(TASK_SMOKE, method, 0, 40.0))
    plan = [{"task": TASK_SMOKE, "method": m, "seed": 0} for m in ("bc", "dt")]
    out = build_tables(runs, tmp_path / "data", tmp_path / "ckpt", plan, "smoke", {}, tmp_path / "out", REPORTED,
                       bootstrap_reps=REPS)
    md = out.tables_md.read_text()
    assert _row(_section(md, "Tasks not in the paper"), TASK_SMOKE, "DT")[2:5] == ["1/1", "40.0 ± 0.0", "43.0 ± 0.0"]
    assert "| DT | 1 | 40.0 [40.0, 40.0] |" in _section(md, "Aggregate statistics")
    assert "No task of this table is in the profile." in _section(md, "Table 1")
    assert "energy.json for seed0" in _section(md, "Table 4")  # dt is an energy method by default
    empty = build_tables(tmp_path / "none", tmp_path / "data", tmp_path / "ckpt", plan, "smoke", {}, tmp_path / "e",
                         REPORTED, bootstrap_reps=REPS)
    text = empty.tables_md.read_text()
    assert "missing run: no metrics.json for seed0" in text and "No figure: no run has finished yet." in text
    tex = build_appendix(tmp_path / "none", tmp_path / "data", plan, "smoke", {}, REPORTED, tmp_path / "e" / "figures",
                         tmp_path / "paper" / "appendix.tex", bootstrap_reps=REPS)
    assert r"\label{tab:table4}" in tex.read_text()
