"""The smoke profile end to end, through real Snakemake and real DVC, in a committed scratch copy.

These are the README's commands on the tiny task, exactly as written there: every stage runs for
real (behaviour policy, Minari dataset, training, rollouts, energy, tables) into the profile's own
tree, the committed frozen results stay untouched, and what Snakemake then plans is what content
says is out of date: nothing after a rerun, nothing after every modification time is scrambled
(a fresh clone, a `dvc pull`), exactly one method's jobs after one of its hyperparameters changes.
"""

import json
import os
import random
import re
import shutil
import sys
from pathlib import Path

import pytest

from smoke_repo import SMOKE, assert_same_runs, copied, run_in, workspace

ROOT = Path(__file__).resolve().parents[1]
SMOKE_TABLES = Path("out/smoke/results/tables.md")

pytestmark = pytest.mark.slow


def _planned(cwd, *args) -> dict[str, int]:
    """Rule name -> job count of a dry run (empty when there is nothing to do)."""
    out = run_in(["snakemake", "-n", *args], cwd)
    text = out.stdout + out.stderr
    if "Nothing to be done" in text:
        return {}
    table = text.split("Job stats:", 1)[1]
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\w+)\s+(\d+)$", table, re.M) if m.group(1) != "total"}


def _check_tables(tables: Path):
    text = tables.read_text()
    assert "smoke" in text
    for method in ("BC", "DT", "PSSA", "SDMB"):
        assert method in text
    assert (tables.parent / "runs/pendulum-medium/bc/seed0/metrics.json").exists()


@pytest.fixture(scope="module")
def smoke_clone(smoke_made_by_snakemake, tmp_path_factory):
    """This file's copy of the shared smoke tree made by the README's smoke command (its tests change it)."""
    return copied(smoke_made_by_snakemake, tmp_path_factory.mktemp("clone") / "workflow")


def test_smoke_command_builds_the_smoke_tables_in_its_own_tree(smoke_clone):
    _check_tables(smoke_clone / SMOKE_TABLES)
    assert (smoke_clone / "out/smoke/paper/appendix.tex").exists()


def test_timings_sum_every_expensive_job_per_stage(smoke_clone):
    out = run_in([sys.executable, "-m", "sdmb.cli", "--profile", "smoke", "timings"], smoke_clone).stdout
    rows = {line.split("|")[1].strip(): int(line.split("|")[2]) for line in out.splitlines()[2:] if line.startswith("|")}
    methods = ("bc", "dt", "pssa", "sdmb", "sdmb-noentropy")
    assert rows == {"behaviour": 1, "dataset": 1, **{f"train ({m})": 1 for m in methods}, "evaluate": 5, "energy": 4,
                    "**all jobs**": 16}
    assert "lower bound" in out.splitlines()[-1]  # the CPU column's caveat follows the table


def test_smoke_command_leaves_every_committed_file_untouched(smoke_clone):
    assert run_in(["git", "status", "--porcelain"], smoke_clone).stdout == ""


def test_second_invocation_does_nothing(smoke_clone):
    assert _planned(smoke_clone, "--config", "profile=smoke") == {}


def test_scrambled_modification_times_and_no_snakemake_metadata_are_still_up_to_date(smoke_clone):
    """What a fresh clone or a `dvc pull` does to the files: up to date is decided by content."""
    shutil.rmtree(smoke_clone / ".snakemake")
    rng = random.Random(0)
    for path in (smoke_clone / "out").rglob("*"):
        if path.is_file():
            stamp = 1_600_000_000 + rng.randrange(10**8)
            os.utime(path, (stamp, stamp))
    assert _planned(smoke_clone, "--config", "profile=smoke") == {}


def test_one_changed_hyperparameter_reruns_exactly_that_methods_jobs(smoke_clone):
    params = smoke_clone / "params.yaml"
    original = params.read_text()
    edited = original.replace("      dt: {model: {embed_dim: 32, n_layer: 1, context_length: 10}}",
                              "      dt: {model: {embed_dim: 32, n_layer: 1, context_length: 10}, train: {lr: 5.0e-4}}", 1)
    assert edited != original
    try:
        params.write_text(edited)
        planned = _planned(smoke_clone, "--config", "profile=smoke")
        out = run_in(["snakemake", "-n", "--config", "profile=smoke"], smoke_clone)
    finally:
        params.write_text(original)
    assert planned == {"train": 1, "evaluate": 1, "energy": 1, "tables": 1, "appendix": 1, "all": 1}
    assert set(re.findall(r"method=([\w-]+)", out.stdout + out.stderr)) == {"dt"}


@pytest.mark.skipif(not (ROOT / "results/artifacts.json").exists(),
                    reason="the committed frozen runs predate results/artifacts.json (they were made before the calibrated "
                           "data and 50-episode evaluation): regenerate them with `snakemake --cores 2 --forceall results/tables.md`")
def test_frozen_main_job_dry_run_plans_no_training(smoke_clone):
    planned = _planned(smoke_clone, "results/tables.md")
    assert not {"behaviour", "dataset", "train", "evaluate", "energy"} & set(planned), planned


def test_reproduce_reruns_the_smoke_profile_from_nothing_bit_identically(smoke_clone):
    out = run_in(["sdmb", "--profile", "smoke", "reproduce", "--into", "reproductions/smoke"], smoke_clone)
    verdict = out.stdout.strip().splitlines()[-1]
    assert verdict.startswith("bit-identical"), verdict
    comparison = (smoke_clone / "reproductions/smoke/comparison.md").read_text()
    assert "pendulum-medium/pssa/seed0" in comparison and "frozen 95% interval" in comparison
    assert run_in(["git", "status", "--porcelain"], smoke_clone).stdout == ""


def test_a_frozen_tree_without_its_files_compares_by_its_manifests_hashes(smoke_clone, tmp_path):
    """A fresh clone before `dvc pull`: the frozen results and manifest, no datasets or checkpoints."""
    from sdmb.core.layout import Paths
    from sdmb.pipeline.reproduce import compare

    rerun = Paths(smoke_clone / "reproductions/smoke")
    if not (rerun.results / "tables.csv").exists():
        run_in(["sdmb", "--profile", "smoke", "reproduce", "--into", "reproductions/smoke"], smoke_clone)
    frozen = Paths(tmp_path / "frozen")
    shutil.copytree(smoke_clone / "out/smoke/results", frozen.results)
    result = compare(frozen, rerun)
    assert result["verdict"].startswith("bit-identical"), result["verdict"]
    assert result["datasets"] and all(d["equal"] for d in result["datasets"].values())
    assert result["runs"] and all(r["checkpoint_equal"] and r["weights_equal"] for r in result["runs"].values())


@pytest.fixture(scope="module")
def dvc_smoke(smoke_made_by_dvc, tmp_path_factory):
    """This file's copy of the shared smoke tree made by `dvc repro`, as a user runs it (no thread setting of their own)."""
    return copied(smoke_made_by_dvc, tmp_path_factory.mktemp("dvc") / "workflow")


def test_dvc_repro_smoke_then_up_to_date(dvc_smoke):
    _check_tables(dvc_smoke / SMOKE_TABLES)
    status = run_in(["dvc", "status"], dvc_smoke)
    assert "up to date" in status.stdout.lower()


def test_snakemake_and_dvc_repro_make_the_same_weights_and_scores(smoke_clone, dvc_smoke):
    """One pipeline, one result: each job runs on the threads it declares, whichever engine starts it."""
    assert_same_runs(smoke_clone, dvc_smoke)


# An edit of params.yaml -> the jobs it makes out of date, the same under both engines (sdmb/pipeline/jobs.py).
EDITS = {
    "evaluation-seed": ("    evaluation: {episodes: 5}\n", "    evaluation: {episodes: 5, seed: 7}\n",
                        {"train": 5, "evaluate": 5, "energy": 4, "tables": 1, "appendix": 1}),
    "energy": ("  e_ac_pj: 0.9 ", "  e_ac_pj: 0.8 ", {"energy": 4, "tables": 1, "appendix": 1}),
    "another-profile": ("    train: {steps: 4000,", "    train: {steps: 4001,", {}),
}


@pytest.mark.parametrize("edit", EDITS)
def test_an_edited_setting_plans_the_same_jobs_under_snakemake_and_dvc(smoke_clone, dvc_smoke, edit):
    from sdmb.pipeline.config import get_profile, load_params
    from sdmb.pipeline.jobs import Graph
    from sdmb.core.layout import Paths
    from sdmb.pipeline.stages import plan

    old, new, expected = EDITS[edit]
    planned, direct = {}, set()
    for workdir in (smoke_clone, dvc_smoke):
        params, stages = workdir / "params.yaml", workdir / "dvc.yaml"
        original, original_stages = params.read_text(), stages.read_text() if stages.exists() else None
        assert original.count(old) == 1
        try:
            params.write_text(original.replace(old, new))
            if workdir == smoke_clone:
                planned = _planned(workdir, "--config", "profile=smoke")
            else:  # as the README says: after editing params.yaml, `sdmb dvc-yaml` (a key added is a param added)
                run_in(["sdmb", "--profile", "smoke", "dvc-yaml"], workdir)
                status = json.loads(run_in(["dvc", "status", "--json"], workdir).stdout or "{}")
                direct = {name for name, changes in status.items()  # a changed param is a changed dep, params.yaml
                          if any("params.yaml" in c.get("changed deps", {}) for c in changes if isinstance(c, dict))}
        finally:
            params.write_text(original)
            if original_stages is not None:
                stages.write_text(original_stages)
    planned.pop("all", None)
    assert planned == expected
    params = load_params(dvc_smoke / "params.yaml")
    profile = get_profile(params, "smoke")
    paths = Paths.for_profile(params, "smoke")
    graph = Graph(params, profile, paths, plan(profile, paths))
    made, downstream = set(), {}
    for job in graph.jobs:  # what `dvc repro` runs: the changed stages and every stage downstream of them
        if job.name in direct or made.intersection(job.inputs):
            made.update(job.outputs)
            downstream[job.rule] = downstream.get(job.rule, 0) + 1
    assert downstream.pop("record", 0) == (1 if expected else 0)  # DVC's last stage reads every key
    assert downstream == expected


def test_a_tree_dvc_repro_made_is_up_to_date_for_snakemake(dvc_smoke):
    """`dvc repro`'s last stage writes the stamps and the record Snakemake's own run leaves."""
    assert _planned(dvc_smoke, "--config", "profile=smoke") == {}


def test_a_tree_snakemake_made_is_up_to_date_for_dvc(smoke_clone, tmp_path):
    """Snakemake's run ends with `dvc commit` of the stages it made, when dvc.yaml is the profile's."""
    tree = copied(smoke_clone, tmp_path / "tree")
    for cmd in (["dvc", "init", "-q"], ["dvc", "config", "core.analytics", "false"], ["sdmb", "--profile", "smoke", "dvc-yaml"]):
        run_in(cmd, tree)
    (tree / "out/smoke/paper/appendix.tex").unlink()  # something for Snakemake to run, so that its run ends
    run_in(SMOKE, tree)
    assert "up to date" in run_in(["dvc", "status"], tree).stdout.lower()
    assert _planned(tree, "--config", "profile=smoke") == {}
