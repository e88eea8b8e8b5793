"""The committed results/ are what the pipeline regenerates from the committed runs."""

import csv
import shutil
from dataclasses import replace
from pathlib import Path

from sdmb.core.layout import Paths
from sdmb.pipeline.config import get_profile, load_params, profiles_built_on
from sdmb.pipeline.stages import plan, report_settings, stage_appendix
from sdmb.reports import build_tables
from sdmb.reports.published import committed_studies

ROOT = Path(__file__).resolve().parents[1]


def test_committed_tables_regenerate_from_the_committed_runs(tmp_path):
    params = load_params(ROOT / "params.yaml")
    profile = get_profile(params)
    frozen = Paths(ROOT / Paths.for_profile(params, profile.name).root)
    scratch = Paths(tmp_path)  # the committed runs, no datasets: they come from the runs' metrics
    scratch.results.mkdir()
    scratch.runs.symlink_to(frozen.runs)
    scratch.studies.symlink_to(frozen.studies)  # the claims read the published studies too
    settings = replace(report_settings(params, profile), reported_csv=ROOT / "paper/reported.csv")
    build_tables(scratch, plan(profile, frozen), settings, committed_studies(frozen))
    assert scratch.tables_md.read_text() == frozen.tables_md.read_text()
    assert scratch.tables_csv.read_text() == frozen.tables_csv.read_text()
    for made in (scratch.claims_md, scratch.claims_csv, *scratch.method_metrics_dir.glob("*.json")):
        assert made.read_text() == (frozen.root / made.relative_to(scratch.root)).read_text(), made.name


def test_committed_appendix_regenerates_from_the_committed_runs(tmp_path, monkeypatch):
    # The frozen tree in a scratch root (the runs linked, the figures and the paper's numbers copied),
    # with no datasets, so the appendix reads them from the runs' metrics, as the frozen tables do.
    (tmp_path / "results").mkdir()
    (tmp_path / "results/runs").symlink_to(ROOT / "results/runs")
    shutil.copytree(ROOT / "results/figures", tmp_path / "results/figures")
    (tmp_path / "paper").mkdir()
    shutil.copy(ROOT / "paper/reported.csv", tmp_path / "paper/reported.csv")
    monkeypatch.chdir(tmp_path)
    params = load_params(ROOT / "params.yaml")
    profile = get_profile(params)
    stage_appendix(params, profile, Paths(Path(".")))
    assert (tmp_path / "paper/appendix.tex").read_text() == (ROOT / "paper/appendix.tex").read_text()


def test_committed_runs_are_the_default_profile_and_complete():
    params = load_params(ROOT / "params.yaml")
    profile = get_profile(params)
    runs = list(csv.DictReader((ROOT / "results/runs.csv").open()))
    # a run adopted from the profile growing this one (docs/MUJOCO.md) says it was made there, with this one's settings
    assert {r["profile"] for r in runs if r["status"] == "ok"} <= {profile.name, *profiles_built_on(params["profiles"], profile.name)}
    done = {(r["task"], r["method"], int(r["seed"])) for r in runs if r["status"] == "ok"}
    assert done == {(t, m, s) for t in profile.tasks for m in profile.methods for s in profile.seeds}
