"""Nothing lost when killed: SIGKILL of Snakemake's whole process group mid-run, then a rerun.

One uninterrupted run of a small smoke profile is the reference tree. Each scenario copies it,
makes some of its jobs run again (a deleted checkpoint, a changed hyperparameter), kills
Snakemake and every job under it while one of those jobs is running, unlocks, and checks that a
dry run plans the lost jobs and everything made from them, and that the rerun ends in the
reference tree: the same weights, the same scores, the same tables.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from sdmb.running.checkpoints import weights_digest
from smoke_repo import run_in, workspace
from test_pipeline import _planned

TASK = "pendulum-medium"
SMOKE = ("--config", "profile=smoke")
TREE = Path("out/smoke")  # the smoke profile's tree in a workspace
REPORTS = {"tables": 1, "appendix": 1, "all": 1}  # what a dry run plans after any run's last job

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """A committed workspace with a smaller smoke profile (BC and PSSA, 200 steps), run once without a kill."""
    workdir = workspace(tmp_path_factory.mktemp("reference"))
    params = yaml.safe_load((workdir / "params.yaml").read_text())
    smoke = params["profiles"]["smoke"]
    smoke["methods"] = ["bc", "pssa"]  # PSSA: a spiking method, so an energy job too
    smoke["generation"] = {"domains": {"pendulum": {"total_timesteps": 2048, "eval_every": 1024, "eval_episodes": 2,
                                                    "dataset_steps": 1000, "random_episodes": 2}}}
    smoke["train"] = {"steps": 200, "eval_every": 100, "eval_episodes": 1, "log_every": 50, "lr": 1.0e-3}
    smoke["evaluation"] = {"episodes": 2}
    params["energy"] = {**params["energy"], "episodes": 1, "max_steps": 50}
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    run_in(["git", "init", "-q"], workdir)
    run_in(["git", "add", "-A"], workdir)
    run_in(["git", "-c", "user.name=ci", "-c", "user.email=ci@localhost", "commit", "-qm", "reference"], workdir)
    run_in(["snakemake", "--cores", "2", *SMOKE], workdir)
    return workdir


def copy_of(reference: Path, into: Path) -> Path:
    shutil.copytree(reference, into, symlinks=True)  # modification times and Snakemake's metadata too
    return into


def checkpoint(workdir: Path, method: str) -> Path:
    return workdir / TREE / "checkpoints" / TASK / method / "seed0"


def run_dir(workdir: Path, method: str) -> Path:
    return workdir / TREE / "results" / "runs" / TASK / method / "seed0"


def kill_during(workdir: Path, started: Path) -> bool:
    """Run the smoke pipeline, SIGKILL its whole process group once `started` appears, unlock; was it running?"""
    started.unlink(missing_ok=True)
    process = subprocess.Popen(["snakemake", "--cores", "2", *SMOKE], cwd=workdir, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600  # a safety net against a hang, not a timing
    while not started.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    running = process.poll() is None
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:  # it had finished: nothing left to kill
        pass
    process.wait()
    run_in(["snakemake", "--unlock", *SMOKE], workdir)
    return running


def planned_methods(workdir: Path) -> set[str]:
    out = run_in(["snakemake", "-n", *SMOKE], workdir)
    return set(re.findall(r"method=([\w-]+)", out.stdout + out.stderr))


def outcome(workdir: Path) -> dict:
    """What an uninterrupted run is judged by: every policy's weights, every run's scores and energy, the tables."""
    root = workdir / TREE
    weights = {str(p.relative_to(root)): weights_digest(p) for p in sorted(root.glob("checkpoints/**/model.pt"))}
    scores = {str(p.relative_to(root)): {k: v for k, v in json.loads(p.read_text()).items()
                                         if k in ("evaluations", "last", "best", "firing_rates")}
              for p in sorted(root.glob("results/runs/**/metrics.json"))}
    energy = {str(p.relative_to(root)): json.loads(p.read_text())["energy_pj"]
              for p in sorted(root.glob("results/runs/**/energy.json"))}
    return {"weights": weights, "scores": scores, "energy": energy,
            "tables": (root / "results/tables.md").read_text()}


def test_a_deleted_checkpoint_plans_its_training_and_everything_made_from_it(reference, tmp_path):
    workdir = copy_of(reference, tmp_path / "ws")
    (checkpoint(workdir, "pssa") / "model.pt").unlink()
    assert _planned(workdir, *SMOKE) == {"train": 1, "evaluate": 1, "energy": 1, **REPORTS}  # PSSA's: BC has no energy


# ------------------------------------------------------------------ a kill at every stage, one after another
STAGES = {  # stage -> (the file that says its job is running, what a dry run must plan after the kill)
    "training": (lambda w: checkpoint(w, "pssa") / "state.pt", {"train": 1, "evaluate": 1, "energy": 1, **REPORTS}),
    "evaluation": (lambda w: run_dir(w, "pssa") / "evaluate.log", {"evaluate": 1, "energy": 1, **REPORTS}),
    "energy": (lambda w: run_dir(w, "pssa") / "energy.log", {"energy": 1, **REPORTS}),
    "tables": (lambda w: w / TREE / "results/logs/tables.log", REPORTS),
}


@pytest.fixture(scope="module")
def killed_at_every_stage(reference, tmp_path_factory) -> dict:
    """PSSA's checkpoint deleted, then the pipeline killed during each of its stages in turn, then run to the end.

    Each kill is followed by an unlock and a dry run, whose plan is kept; the run after one kill is the
    one the next kill stops, so the last run starts from what four kills left behind.
    """
    workdir = copy_of(reference, tmp_path_factory.mktemp("killed") / "ws")
    (checkpoint(workdir, "pssa") / "model.pt").unlink()
    plans = {}
    for stage, (started, _) in STAGES.items():
        running = kill_during(workdir, started(workdir))
        plans[stage] = _planned(workdir, *SMOKE) if running else f"never ran: {started(workdir)} did not appear"
    run_in(["snakemake", "--cores", "2", *SMOKE], workdir)
    return {"plans": plans, "workdir": workdir}


@pytest.mark.parametrize("stage", STAGES)
def test_a_kill_plans_the_killed_job_and_everything_after_it(killed_at_every_stage, stage):
    assert killed_at_every_stage["plans"][stage] == STAGES[stage][1]


def test_the_rerun_after_every_kill_ends_in_the_uninterrupted_tree(killed_at_every_stage, reference):
    workdir = killed_at_every_stage["workdir"]
    assert outcome(workdir) == outcome(reference)
    assert _planned(workdir, *SMOKE) == {}
    assert not (checkpoint(workdir, "pssa") / "state.pt").exists()


# ------------------------------------------------------------- a changed hyperparameter, killed in training
def test_a_changed_hyperparameter_killed_in_training_still_plans_that_methods_jobs(reference, tmp_path):
    """The reported fault: after the kill, the dry run said "Nothing to be done" and kept the old scores."""
    workdir = copy_of(reference, tmp_path / "ws")
    params_path = workdir / "params.yaml"
    original = params_path.read_text()
    params = yaml.safe_load(original)
    params["profiles"]["smoke"]["overrides"]["bc"] = {"train": {"lr": 5.0e-4}}
    params_path.write_text(yaml.safe_dump(params, sort_keys=False))
    bc_jobs = {"train": 1, "evaluate": 1, **REPORTS}  # BC has no energy job

    assert kill_during(workdir, run_dir(workdir, "bc") / "train.log")
    assert _planned(workdir, *SMOKE) == bc_jobs
    assert planned_methods(workdir) == {"bc"}

    params_path.write_text(original)  # back to the reference's settings: bc's checkpoint is still lost
    assert _planned(workdir, *SMOKE) == bc_jobs
    run_in(["snakemake", "--cores", "2", *SMOKE], workdir)
    assert outcome(workdir) == outcome(reference)
