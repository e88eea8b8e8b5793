"""DVC users' own tools on the smoke profile: `dvc metrics show`, `dvc plots show`, `dvc exp run -S`.

One `dvc repro` in a scratch git + DVC repository serves the slow tests; the experiment runs
last, since it changes the workspace. The fast ones check, without running anything, that the
committed summary.json and plot views are what the tables stage makes of the committed (frozen)
runs, and that `-S` can set any method's setting alone.
"""

import csv
import io
import json
import os
import re
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from smoke_repo import ROOT, copied, run_in

from sdmb.core.layout import Paths
from sdmb.pipeline.config import load_params
from sdmb.pipeline.dvc_plots import PLOTS
from sdmb.pipeline.dvc_stages import dvc_stages
from sdmb.pipeline.stages import _base_methods_only, _report_plan, report_settings, resolve
from sdmb.reports.plot_views import write_plot_views
from sdmb.reports.report import assemble_report
from sdmb.reports.summary import build_summary, method_metrics

SMOKE = "smoke"
# A smoke setting of one method: the experiment must rerun that method's stages and no other's.
EXPERIMENT = ("profiles.smoke.overrides.dt.model.embed_dim", 16, "dt")
SMOKE_VALUE = 32  # its value in params.yaml


def _path(entry: str | dict) -> str:
    """A dvc.yaml output's path (an entry with options is a one-key mapping)."""
    return entry if isinstance(entry, str) else next(iter(entry))


def _resolve(root: Path, profile_name: str | None):
    params = load_params(root / "params.yaml")
    return (params, *resolve(params, profile_name))


def _report(root: Path, profile_name: str | None):
    params, profile, paths = _resolve(root, profile_name)
    tree, settings = Paths(root / paths.root), report_settings(params, profile)
    plan = _base_methods_only(_report_plan(profile, tree))
    report = assemble_report(tree, plan, replace(settings, reported_csv=root / settings.reported_csv))
    return report, profile, paths


# ------------------------------------------------------------------ the committed frozen results
@pytest.fixture(scope="module")
def frozen():
    return _report(ROOT, None)


def test_committed_summary_is_the_tables_stages_summary_of_the_frozen_runs(frozen):
    report, _, paths = frozen
    committed = json.loads((ROOT / paths.results / "summary.json").read_text())
    assert committed == json.loads(json.dumps(build_summary(report))), \
        "results/summary.json is stale: run `sdmb tables` (or `dvc repro tables`) and commit it"


def test_each_methods_metrics_file_is_its_row_of_the_summary(frozen):
    report, profile, paths = frozen
    rows = method_metrics(build_summary(report))
    for method in profile.methods:
        committed = json.loads((ROOT / paths.results / "metrics" / f"{method}.json").read_text())
        assert committed == json.loads(json.dumps(rows[method])), f"results/metrics/{method}.json is stale: run `sdmb tables`"
    assert set(rows["pssa"]) == {"iqm", "energy_uj", "firing_rate"} and set(rows["pssa"]["iqm"]) == {"last", "best"}
    assert set(rows["bc"]) == {"iqm"}


def test_dvc_metrics_show_of_the_frozen_metrics_fits_100_columns(frozen, tmp_path):
    """The frozen profile's metrics files, as the tables stage writes them (the test above: as committed), at
    their paths in a scratch DVC repository that declares them as dvc.yaml does: its table fits a terminal."""
    report, profile, paths = frozen
    rows = method_metrics(build_summary(report))
    declared = [_path(entry) for entry in dvc_stages(load_params(ROOT / "params.yaml"), profile, paths)["stages"]["tables"]["metrics"]]
    for path in declared:
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text(json.dumps(rows[Path(path).stem]))
    (tmp_path / "dvc.yaml").write_text(yaml.safe_dump({"metrics": declared}))
    run_in(["dvc", "init", "--no-scm", "-q"], tmp_path)
    table = run_in(["dvc", "metrics", "show"], tmp_path, env={**os.environ, "COLUMNS": "100"}).stdout.splitlines()
    assert len(table) == 1 + len(declared) >= 1 + 5, table  # a header, then a row per method
    assert max(map(len, table)) <= 100, "\n".join(table)
    assert table[0].split() == ["Path", "energy_uj", "firing_rate", "iqm.best", "iqm.last"]


def test_committed_plot_views_are_the_tables_stages_views_of_the_frozen_runs(frozen, tmp_path):
    report, _, paths = frozen
    for written in write_plot_views(report, tmp_path / "plots"):
        committed = ROOT / paths.results / "plots" / written.name
        assert committed.read_text() == written.read_text(), f"{committed} is stale: run `sdmb tables` and commit it"


def test_summary_matches_the_aggregate_rows_of_tables_csv(frozen):
    """The same IQM and interval as tables.csv, to its 4 significant digits."""
    import pandas as pd

    report, _, paths = frozen
    summary = build_summary(report)
    rows = pd.read_csv(ROOT / paths.results / "tables.csv")
    iqm = rows[rows["statistic"] == "IQM"]
    assert len(iqm) > 0
    for row in iqm.itertuples():
        numbers = summary["aggregate"][row.protocol][row.method]
        assert numbers["iqm"] == pytest.approx(row.mean, rel=1e-3)
        assert (numbers["iqm_low"], numbers["iqm_high"]) == pytest.approx((row.ci_low, row.ci_high), rel=1e-3)


# ------------------------------------------------------------------------------ smoke, for real
@pytest.fixture(scope="module")
def repo(smoke_made_by_dvc, tmp_path_factory):
    """The shared smoke tree `dvc repro` made and git committed (out/smoke/ ignored, as a clone has it), in a
    copy of its own: the experiment changes it."""
    return copied(smoke_made_by_dvc, tmp_path_factory.mktemp("dvc-tools") / "workflow")


@pytest.mark.slow
def test_dvc_metrics_show_is_a_row_of_headline_numbers_per_method(repo):
    _, profile, paths = _resolve(repo, SMOKE)
    (workspace,) = json.loads(run_in(["dvc", "metrics", "show", "--json"], repo).stdout).values()
    for method in profile.methods:
        row = workspace["data"][str(paths.results / "metrics" / f"{method}.json")]["data"]
        assert all(isinstance(row["iqm"][p], float) for p in ("last", "best")), row
    table = run_in(["dvc", "metrics", "show"], repo, env={**os.environ, "COLUMNS": "100"}).stdout.splitlines()
    assert len(table) == 1 + len(profile.methods)  # a header, then a row per method
    assert max(map(len, table)) <= 100 and "iqm.last" in table[0], "\n".join(table)


@pytest.mark.slow
def test_dvc_plots_show_writes_html_with_every_plot(repo, tmp_path):
    _, profile, _ = _resolve(repo, SMOKE)
    run_in(["dvc", "plots", "show", "-o", str(tmp_path / "html")], repo)
    html = (tmp_path / "html" / "index.html").read_text()
    specs = [json.loads(s) for s in re.findall(r"var spec = (\{.*?\});\n", html, re.S)]
    assert [s["title"] for s in specs] == [p.title for p in PLOTS]
    spiking = set(profile.energy_methods) - {"dt"}
    drawn = {"curves.csv": set(profile.methods), "losses.csv": set(profile.methods),
             "firing_rates.csv": spiking, "score_energy.csv": set(profile.energy_methods)}
    for plot, spec in zip(PLOTS, specs):
        data = spec["data"]["values"]
        assert data and {plot.x, plot.y, "method", "rev"} <= set(data[0]), plot.name
        assert {d["method"] for d in data} == drawn[plot.view], plot.name
    images = re.findall(r"<img src=\"([^\"]+)\"", html)  # the tables' figures, drawn offline too
    assert all(any(i.endswith(f"figures_{name}.png") for i in images) for name in ("curves", "aggregates", "energy")), images
    losses = {d["term"] for d in specs[[p.view for p in PLOTS].index("losses.csv")]["data"]["values"]}
    assert {"action_loss", "mi_input", "reward_nll", "entropy_z"} <= losses


@pytest.mark.slow
def test_dvc_exp_run_reruns_only_the_changed_methods_stages(repo):
    key, value, method = EXPERIMENT
    result = run_in(["dvc", "exp", "run", "-n", "dt-narrow", "-S", f"{key}={value}"], repo)
    ran = set(re.findall(r"Running stage '([^']+)'", result.stdout + result.stderr))
    _, profile, _ = _resolve(repo, SMOKE)
    runs = [f"{t}-{method}-seed{s}" for t in profile.tasks for s in profile.seeds]
    assert ran == {f"{stage}-{r}" for r in runs for stage in ("train", "evaluate", "energy")} | {"tables", "appendix", "record"}
    shown = list(csv.DictReader(io.StringIO(run_in(["dvc", "exp", "show", "--csv"], repo).stdout)))
    baseline = next(row for row in shown if row["typ"] == "baseline" and row["rev"] != "workspace")
    experiment = next(row for row in shown if row["Experiment"] == "dt-narrow")
    assert (baseline[key], experiment[key]) == (str(SMOKE_VALUE), str(value))
    column = f"out/smoke/results/metrics/{method}.json:iqm.last"
    assert float(baseline[column]) >= 0 and float(experiment[column]) >= 0
    # the baseline's metrics come from git's revision, though out/ is git-ignored: DVC caches them
    diff = run_in(["dvc", "metrics", "diff", "HEAD"], repo)
    assert "failed to load" not in diff.stdout + diff.stderr
    assert re.search(rf"{method}\.json\s+iqm\.last\s+[\d.]+\s+[\d.]+", diff.stdout), diff.stdout


def test_the_experiments_setting_exists_in_the_smoke_profile():
    node = load_params(ROOT / "params.yaml")
    for part in EXPERIMENT[0].split("."):
        node = node[part]
    assert node == SMOKE_VALUE != EXPERIMENT[1]


def _leaves(node, prefix=""):
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _leaves(value, f"{prefix}{key}.")
    elif isinstance(node, (int, float)) and not isinstance(node, bool):
        yield prefix[:-1], node


def test_dvc_set_param_changes_exactly_the_key_it_names(tmp_path):
    """`dvc exp run -S` writes through params.yaml's YAML aliases: a method's setting must be its own.

    A bare alias (`sdmb: {model: *smoke_spiking}`) is one node shared by several methods, and DVC
    writes every key back in file order, so the last method's old value wins (treeverse/dvc#10984);
    a merge (`{<<: *smoke_spiking}`) gives each method its own node.
    """
    from dvc.utils.hydra import apply_overrides

    original = load_params(ROOT / "params.yaml")
    before = dict(_leaves(original))
    scope = {"methods": original["methods"], "profiles": {SMOKE: {"overrides": original["profiles"][SMOKE]["overrides"]}}}
    first_of_each_node = {key.rsplit(".", 1)[0]: (key, value) for key, value in reversed(list(_leaves(scope)))}
    for key, value in first_of_each_node.values():  # an alias is a whole node: one setting of each node tells
        copy = tmp_path / "params.yaml"
        copy.write_text((ROOT / "params.yaml").read_text())
        apply_overrides(copy, [f"{key}={value * 2 if value else 1}"])
        changed = {k for k, v in _leaves(load_params(copy)) if before.get(k) != v}
        assert changed == {key}, f"-S {key} changed {sorted(changed)}"
