"""A method is one module and its MethodSpec: every report, plan and request reads the spec, no other list.

The method here is built-in-like (PSSA's model under another name, with every fact a built-in
method declares) and is registered the way tests/test_plugins.py registers one: an entry point of
a distribution folder on PYTHONPATH. Its spec puts it first in the tables under its own display
name, declares a measured step time long enough to send its training to a GPU, and nothing
else in the package names it. Then the smoke profile (smaller, as tests/test_integrity.py's)
runs it through snakemake, as a user would.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from sdmb.models.methods import ENTRY_POINT_GROUP

ROOT = Path(__file__).resolve().parents[1]
TASK = "pendulum-medium"
METHOD = "pssa-first"
DISPLAY = "PSSA first"
WORKFLOW_FILES = ("Snakefile", "params.yaml", "paper/reported.csv")
PLUGIN = f'''
from baselines.pssa import PSSA, PSSAConfig
from sdmb.models.methods import MethodSpec

SPEC = MethodSpec(name="{METHOD}", config_cls=PSSAConfig, build=PSSA, spiking=True, description="PSSA, shown first",
                  display_name="{DISPLAY}", order=0, step_seconds=((1.0, 1000.0),))
'''


def _env(site: Path) -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> tuple[Path, dict]:
    """The workflow with a smaller smoke profile of BC and the new method, and the method installed."""
    root = tmp_path_factory.mktemp("method-spec")
    site = root / "site"
    (site / "pssa_first").mkdir(parents=True)
    (site / "pssa_first" / "__init__.py").write_text(PLUGIN)
    info = site / "pssa_first-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: pssa-first\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\n{METHOD} = pssa_first:SPEC\n")

    workdir = root / "workflow"
    for name in WORKFLOW_FILES:
        (workdir / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, workdir / name)
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["methods"][METHOD] = params["methods"]["pssa"]
    smoke = params["profiles"]["smoke"]
    smoke["methods"] = ["bc", METHOD]
    smoke["overrides"] = {METHOD: smoke["overrides"]["pssa"]}
    smoke["generation"] = {"domains": {"pendulum": {"total_timesteps": 2048, "eval_every": 1024, "eval_episodes": 2,
                                                    "dataset_steps": 1000, "random_episodes": 2}}}
    smoke["train"] = {"steps": 20, "eval_every": 10, "eval_episodes": 1, "log_every": 10, "lr": 1.0e-3}  # the reports, not the scores
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return workdir, _env(site)


def _snakemake(workdir: Path, env: dict, *args: str) -> str:
    result = subprocess.run(["snakemake", "--cores", "2", "--config", "profile=smoke", *args], cwd=workdir, env=env,
                            capture_output=True, text=True)
    assert result.returncode == 0, f"snakemake failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result.stdout + result.stderr


def _train_job_resources(dry_run: str, method: str) -> str:
    """The `resources:` line of the dry run's training job of `method`."""
    for job in re.split(r"\n(?=(?:local)?rule )", dry_run):
        if job.startswith("rule train") and f"/{method}/" in job:
            return next(line for line in job.splitlines() if line.strip().startswith("resources:"))
    raise AssertionError(f"no training job of {method} in the dry run:\n{dry_run[-3000:]}")


@pytest.mark.slow
def test_the_spec_alone_sets_column_order_display_name_energy_and_resources(workspace):
    workdir, env = workspace

    # Resources: its declared 1000 s per step make a GPU job; BC's own measured seconds do not.
    dry_run = _snakemake(workdir, env, "-n")
    assert "gpu=1" in _train_job_resources(dry_run, METHOD)
    assert "gpu=0" in _train_job_resources(dry_run, "bc")

    _snakemake(workdir, env)
    tables = next(p for p in workdir.glob("**/tables.md") if "/." not in str(p))
    text = tables.read_text()
    # Column order and display name: every table header names it, before BC (order 0 < BC's 1).
    headers = [line for line in text.splitlines() if line.startswith("|") and DISPLAY in line and "BC" in line]
    assert headers, text[:3000]
    assert all(line.index(DISPLAY) < line.index("| BC ") for line in headers), headers
    assert f"| {METHOD} " not in text  # never under its run name
    # Energy: measured (it spikes), in table 4 under its display name.
    assert next(workdir.glob(f"**/runs/{TASK}/{METHOD}/seed0/energy.json"), None) is not None
    energy = text[text.index("Table 4"):]
    assert DISPLAY in energy.split("\n\n## ")[0]


def test_a_builtin_methods_sources_are_its_specs_and_its_dvc_training_stage_declares_them():
    from sdmb.pipeline.config import get_profile, load_params
    from sdmb.pipeline.dvc_stages import dvc_stages
    from sdmb.core.layout import Paths
    from sdmb.models.methods import builtin_methods, method_sources

    params = load_params(ROOT / "params.yaml")
    quick = get_profile(params, "quick")
    stages = dvc_stages(params, quick, Paths.for_profile(params, "quick"))["stages"]
    for spec in builtin_methods():
        assert method_sources(spec.name) == list(spec.sources), spec.name
        if spec.name in quick.methods:
            assert set(spec.sources) <= set(stages[f"train-hopper-medium-{spec.name}-seed0"]["deps"]), spec.name
        assert all((ROOT / source).is_file() for source in spec.sources), spec.name
