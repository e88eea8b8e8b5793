"""params.yaml, dvc.yaml and the Snakefile describe one pipeline."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from sdmb.core.layout import Paths
from sdmb.pipeline.config import get_profile, load_params, run_settings
from sdmb.pipeline.dvc_plots import PLOTS, render_template, templates
from sdmb.pipeline.dvc_stages import render
from sdmb.pipeline.jobs import Graph
from sdmb.pipeline.stages import plan
from sdmb.reports.plot_views import VIEWS

ROOT = Path(__file__).resolve().parents[1]


def _params():
    return load_params(ROOT / "params.yaml")


def test_committed_dvc_yaml_is_generated_from_params_yaml():
    params = _params()
    profile = get_profile(params)
    expected = render(params, profile, Paths.for_profile(params, profile.name))
    assert (ROOT / "dvc.yaml").read_text() == expected, "dvc.yaml is stale: run `sdmb dvc-yaml` and commit it"
    for name, spec in templates().items():
        path = ROOT / ".dvc" / "plots" / f"{name}.json"
        assert path.read_text() == render_template(spec), f"{path} is stale: run `sdmb dvc-yaml` and commit it"


def test_every_plot_draws_a_view_with_its_axes_and_template():
    for plot in PLOTS:
        columns = VIEWS[plot.view][1]
        assert {plot.x, plot.y, "task", "method"} <= set(columns), plot
        assert plot.template in templates()


def test_each_stage_declares_the_params_of_its_own_method_and_profile_only():
    params = _params()
    profile = get_profile(params, "smoke")
    paths = Paths.for_profile(params, profile.name)
    dvc = yaml.safe_load(render(params, profile, paths))
    for name, stage in dvc["stages"].items():
        keys = stage.get("params", [])
        assert all(isinstance(k, str) for k in keys) and not any(k.startswith("profiles.quick") for k in keys), name
        if name.startswith("train-"):
            method = next(m for m in sorted(profile.methods, key=len, reverse=True) if f"-{m}-seed" in name)
            assert [k for k in keys if k.startswith("methods.")] == [f"methods.{method}"], name
            assert "profiles.smoke.overrides" not in keys, name
            assert [k for k in keys if k.startswith("profiles.smoke.overrides.")] in ([], [f"profiles.smoke.overrides.{method}"])
    assert "generation.domains.pendulum" in dvc["stages"]["behaviour-pendulum"]["params"]
    assert dvc["stages"]["tables"]["metrics"] == [f"{paths.results}/metrics/{m}.json" for m in profile.methods]


def test_a_tree_outside_git_has_every_output_cached_by_dvc_and_the_frozen_tree_commits_its_small_ones():
    """out/<profile>/ is git-ignored: DVC must hold its metrics and tables, or `dvc metrics diff HEAD`,
    `dvc exp show` and a bundle would find none of them at another revision."""
    params = _params()
    smoke = yaml.safe_load(render(params, get_profile(params, "smoke"), Paths.for_profile(params, "smoke")))
    assert "cache: false" not in yaml.safe_dump(smoke)
    frozen = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    assert frozen["tables"]["metrics"][0] == {"results/metrics/bc.json": {"cache": False}}
    assert {"results/artifacts.json": {"cache": False}} in frozen["record"]["outs"]


def test_dvc_repros_last_stage_reads_every_output_and_every_key_of_the_other_stages():
    """What it records is what Snakemake tracks (the jobs' outputs), so it must rerun when any of them changes."""
    params = _params()
    profile = get_profile(params)
    paths = Paths.for_profile(params, profile.name)
    graph = Graph(params, profile, paths, plan(profile, paths))
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    record = stages.pop("record")
    tracked = {t for job in graph.jobs if job.rule != "record" for t in job.tracked}
    for job in graph.jobs:
        if "dvc" in job.engines and job.rule != "record":
            for output in job.outputs:
                home = next(t for t in tracked if output == t or output.is_relative_to(t))
                assert str(home) in record["deps"], output
    assert {k for stage in stages.values() for k in stage.get("params", [])} == set(record["params"])


def test_dvc_stages_cover_every_run_of_the_default_profile():
    params = _params()
    profile = get_profile(params)
    p = plan(profile, Paths.for_profile(params, profile.name))
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    for run in p.runs:
        key = f"{run.task}-{run.method}-seed{run.seed}"
        assert f"train-{key}" in stages and f"evaluate-{key}" in stages
    assert sum(name.startswith("energy-") for name in stages) == len(p.energy_runs)
    assert {"tables", "appendix"} <= set(stages)


def test_every_profile_resolves_and_sdmb_noentropy_only_drops_the_entropy_term():
    params = _params()
    for name in params["profiles"]:
        profile = get_profile(params, name)
        sdmb = run_settings(params, profile, "sdmb")
        ablation = run_settings(params, profile, "sdmb-noentropy")
        assert ablation["model"]["lam"] == 0.0 and sdmb["model"]["lam"] > 0
        assert {k: v for k, v in ablation["model"].items() if k != "lam"} == {k: v for k, v in sdmb["model"].items() if k != "lam"}
        assert ablation["train"] == sdmb["train"]


def test_the_smoke_profile_runs_every_method_on_one_tiny_task():
    profile = get_profile(_params(), "smoke")
    assert profile.tasks == ("pendulum-medium",) and profile.seeds == (0,)
    assert set(profile.methods) == {"bc", "dt", "pssa", "sdmb", "sdmb-noentropy"}


def test_paper_profile_plans_every_task_offline_and_reports_adroit_human_and_cloned_as_unavailable(monkeypatch, tmp_path):
    import sdmb.data.sources
    from sdmb.pipeline.stages import unavailable_tasks

    monkeypatch.setattr(sdmb.data.sources, "minari_reachable", lambda *a, **k: False)
    params = _params()
    paths = Paths(tmp_path)
    profile = get_profile(params, "paper")
    p = plan(profile, paths)
    assert len(p.tasks) == 21 and len(p.runs) == 525  # the DAG does not depend on the network
    unavailable = unavailable_tasks(profile, paths)
    assert set(unavailable) == {f"{d}-{q}" for d in ("pen", "door", "hammer", "relocate") for q in ("human", "cloned")}
    assert "minari download D4RL/pen/human-v2" in unavailable["pen-human"]
    assert set(unavailable) <= set(p.download_tasks)


def test_dvc_lock_records_the_committed_package_sources():
    """A source change that changes no output is relocked (tools/relock-sources); one that does is a regeneration."""
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: the committed sources are what the check reads")
    result = subprocess.run([sys.executable, str(ROOT / "tools/relock-sources"), "--check"], cwd=ROOT,
                            capture_output=True, text=True)
    assert result.returncode == 0, f"stale source hashes in dvc.lock (run tools/relock-sources):\n{result.stdout}"


def test_dvc_lock_holds_every_stage_as_the_committed_files_are():
    """What a fresh clone's `dvc repro --dry --allow-missing` says: every stage, the record stage included, is up
    to date with dvc.lock (only the files a clone has not pulled are missing)."""
    if not (ROOT / ".git").exists() or not (ROOT / ".dvc").is_dir():
        pytest.skip("not a git + DVC checkout")
    result = subprocess.run(["dvc", "repro", "--dry", "--allow-missing"], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0 and "Data and pipelines are up to date." in result.stdout, \
        f"dvc.lock is stale (tools/relock-sources --restage / dvc commit):\n{result.stdout[-2000:]}{result.stderr[-1000:]}"
