"""Snakemake first, then DVC: `sdmb dvc-yaml` records the tree Snakemake made, so `dvc repro` reruns nothing.

It commits exactly the stages whose outputs Snakemake's record vouches for under params.yaml as it
is now (sdmb/pipeline/dvc_stages.py `commit_vouched`): an output changed since, and a setting edited
since, leave their stages and everything downstream to `dvc repro`. In a git clone of the README's
smoke run (the shared tree, copied), with DVC initialised after Snakemake ran, as a user would.
"""

import json
import re
from pathlib import Path

import pytest

from smoke_repo import copied, run_in

from sdmb.core.layout import Paths
from sdmb.pipeline.config import get_profile, load_params
from sdmb.pipeline.jobs import Graph
from sdmb.pipeline.stages import plan

# A smoke setting of one method (dvc's own -S writer edits it): its stages and what reads them must rerun.
SETTING = "profiles.smoke.overrides.dt.model.embed_dim=16"
DVC_YAML = ["sdmb", "--profile", "smoke", "dvc-yaml"]


def _graph(tree: Path) -> Graph:
    params = load_params(tree / "params.yaml")
    profile, paths = get_profile(params, "smoke"), Paths.for_profile(params, "smoke")
    return Graph(params, profile, paths, plan(profile, paths))


def _with_downstream(graph: Graph, first: set[str]) -> set[str]:
    """The DVC stages `first` names and every stage that reads what they make."""
    made, names = set(), set()
    for job in graph.jobs:
        if "dvc" in job.engines and (job.name in first or made.intersection(job.inputs)):
            made.update(job.outputs)
            names.add(job.name)
    return names


def _would_run(tree: Path) -> set[str]:
    """What `dvc repro` would run: the changed stages and, as a real run would, everything downstream."""
    dry = run_in(["dvc", "repro", "--dry", "--force-downstream"], tree)
    return set(re.findall(r"Running stage '([^']+)'", dry.stdout + dry.stderr))


@pytest.mark.slow
def test_dvc_repro_after_snakemake_and_dvc_yaml_runs_nothing_but_what_changed(smoke_made_by_snakemake, tmp_path):
    tree = copied(smoke_made_by_snakemake, tmp_path / "clone")
    for cmd in (["dvc", "init", "-q"], ["dvc", "config", "core.analytics", "false"]):
        run_in(cmd, tree)
    graph = _graph(tree)
    stages = {job.name for job in graph.jobs if "dvc" in job.engines}

    # an output changed since Snakemake made it: its stage and what reads it are not committed
    evaluate = next(job for job in graph.jobs if job.rule == "evaluate")
    metrics = tree / evaluate.outputs[0]
    original = metrics.read_bytes()
    metrics.write_bytes(original + b"\n")
    printed = run_in(DVC_YAML, tree).stdout
    stale = _with_downstream(graph, {evaluate.name})
    assert f"committed {len(stages - stale)} stages" in printed
    assert _would_run(tree) == stale

    # as Snakemake made it: every stage is committed, `dvc repro` has nothing to run
    metrics.write_bytes(original)
    assert "committed" in run_in(DVC_YAML, tree).stdout
    assert json.loads(run_in(["dvc", "status", "--json"], tree).stdout or "{}") == {}
    dry = run_in(["dvc", "repro", "--dry"], tree)
    assert "Running stage" not in dry.stdout + dry.stderr and "up to date" in dry.stdout, dry.stdout

    # one method's setting edited: `sdmb dvc-yaml` again commits none of what reads it
    from dvc.utils.hydra import apply_overrides

    apply_overrides(tree / "params.yaml", [SETTING])
    assert "committed" not in run_in(DVC_YAML, tree).stdout
    key = SETTING.split("=")[0]
    reading = {job.name for job in graph.jobs if any(key == k or key.startswith(f"{k}.") for k in job.keys)}
    assert {name for name in reading if "-dt-" in name} == {j.name for j in graph.jobs if j.rule == "train" and "-dt-" in j.name}
    expected = _with_downstream(graph, reading)
    assert _would_run(tree) == expected
    assert {dict(job.wildcards).get("method") for job in graph.jobs if job.name in expected} == {"dt", None}  # no other method's runs
