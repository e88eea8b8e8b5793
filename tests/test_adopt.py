"""`sdmb adopt`: a task whose runs a profile built on another one made moves into that one's tree, up to date;
`sdmb borrow`: the other way, a behaviour policy the frozen tree has, so the growing tree does not train it again.

The shared smoke tree plays the growing profile's (`smoke-next`, `base: smoke`, as mujoco-next is built on
mujoco): its runs were made with smoke's own settings, so once moved, smoke's tree holds them as made there
and Snakemake plans only the tables.
"""

import json
import re
import shutil
import subprocess

import yaml

from smoke_repo import copied, run_in

TASK = "pendulum-medium"


def _growing_tree(smoke_made_by_snakemake, tmp_path):
    """A copy of the shared smoke tree as profile `smoke-next` would have made it (its records name it)."""
    workdir = copied(smoke_made_by_snakemake, tmp_path / "workflow")
    params = yaml.safe_load((workdir / "params.yaml").read_text())
    params["profiles"]["smoke-next"] = {"base": "smoke", "tasks": [TASK]}
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    shutil.move(workdir / "out/smoke", workdir / "out/smoke-next")
    for record in ("artifacts.json", "manifest.json"):
        path = workdir / "out/smoke-next/results" / record
        path.write_text(path.read_text().replace("out/smoke/", "out/smoke-next/")
                        .replace('"profile": "smoke"', '"profile": "smoke-next"'))
    return workdir


def _planned(workdir) -> set[str]:
    return _planned_for(workdir, "smoke")


def _planned_for(workdir, profile: str) -> set[str]:
    """The rules `snakemake -n` would run for the profile's tree."""
    out = run_in(["snakemake", "-n", "--config", f"profile={profile}"], workdir)
    text = out.stdout + out.stderr
    return set() if "Nothing to be done" in text else {
        m.group(1) for m in re.finditer(r"^(\w+)\s+\d+$", text.split("Job stats:", 1)[1], re.M)} - {"total"}


def test_an_adopted_task_is_up_to_date_in_its_new_tree_and_a_second_call_moves_nothing(smoke_made_by_snakemake, tmp_path):
    workdir = _growing_tree(smoke_made_by_snakemake, tmp_path)
    out = run_in(["sdmb", "--profile", "smoke", "adopt", "--from", "smoke-next", TASK], workdir)
    assert out.stdout.startswith("moved 6 folders into out/smoke")  # behaviour (copied) + its benchmark, data, checkpoints, runs, dataset benchmark
    smoke, growing = workdir / "out/smoke", workdir / "out/smoke-next"
    assert (smoke / f"results/runs/{TASK}/pssa/seed0/metrics.json").exists() and not (growing / f"results/runs/{TASK}").exists()
    assert (smoke / "data/behaviour/pendulum/training.json").exists() and (growing / "data/behaviour/pendulum").exists()
    record = json.loads((smoke / "results/artifacts.json").read_text())
    assert record["profile"] == "smoke" and not any("smoke-next" in k or any("smoke-next" in i for i in e["inputs"])
                                                    for k, e in record["outputs"].items())
    assert _planned(workdir) <= {"tables", "appendix", "availability", "all"}  # no data, no training, no evaluation
    again = run_in(["sdmb", "--profile", "smoke", "adopt", "--from", "smoke-next", TASK], workdir)
    assert "already in the frozen tree" in again.stdout and again.stdout.rstrip().endswith(
        "moved 0 folders into out/smoke; now `sdmb dvc-yaml` and `snakemake --cores 2 results/tables.md`")


def test_adopt_refuses_a_task_with_runs_missing_made_with_other_settings_or_held_by_a_run(smoke_made_by_snakemake, tmp_path):
    workdir = _growing_tree(smoke_made_by_snakemake, tmp_path)
    command = ["sdmb", "--profile", "smoke", "adopt", "--from", "smoke-next", TASK]
    metrics = workdir / f"out/smoke-next/results/runs/{TASK}/dt/seed0/metrics.json"
    kept = metrics.read_bytes()
    metrics.unlink()
    refused = subprocess.run(command, cwd=workdir, capture_output=True, text=True)
    assert refused.returncode == 2 and refused.stderr.strip() == (
        f"sdmb: error: sdmb adopt: {TASK} has 4 of its 5 runs recorded, with their checkpoints, in out/smoke-next: finish them there first "
        f"(`sdmb --profile smoke-next resume --tasks {TASK}`, with the task still in profiles.smoke-next.tasks).")
    metrics.write_bytes(kept)
    params = workdir / "params.yaml"  # smoke's learning rate changed since smoke-next's runs were made
    original = params.read_text()
    edited = yaml.safe_load(original)
    edited["profiles"]["smoke"]["train"]["lr"] = 2.0e-3
    params.write_text(yaml.safe_dump(edited, sort_keys=False))
    refused = subprocess.run(command, cwd=workdir, capture_output=True, text=True)
    assert refused.returncode == 2 and "was made with other settings than profile 'smoke'" in refused.stderr
    assert not (workdir / "out/smoke/results/runs").exists()  # nothing moved
    params.write_text(original)
    lock = workdir / ".snakemake/locks/0.output.lock"  # a resume of smoke-next still running: it writes the same record
    lock.parent.mkdir(parents=True, exist_ok=True)
    lock.write_text(f"out/smoke-next/results/runs/{TASK}/dt/seed0/metrics.json\n")
    refused = subprocess.run(command, cwd=workdir, capture_output=True, text=True)
    assert refused.returncode == 2 and refused.stderr.strip() == (
        "sdmb: error: sdmb adopt: a Snakemake run holds out/smoke-next (.snakemake/locks/0.output.lock): let it end, or if "
        "none is running (a killed one leaves its locks), `snakemake --unlock`, then run `sdmb adopt` again.")
    lock.unlink()
    assert run_in(command, workdir).stdout.startswith("moved 6 folders into out/smoke")


def test_a_borrowed_behaviour_policy_is_not_trained_again_in_the_growing_tree(smoke_made_by_snakemake, tmp_path):
    workdir = copied(smoke_made_by_snakemake, tmp_path / "workflow")  # out/smoke: the frozen tree, with pendulum's policy
    params = yaml.safe_load((workdir / "params.yaml").read_text())
    params["profiles"]["smoke-next"] = {"base": "smoke", "tasks": [TASK]}
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    planned = _planned_for(workdir, "smoke-next")
    assert "behaviour" in planned
    out = run_in(["sdmb", "--profile", "smoke-next", "borrow", "pendulum"], workdir)
    assert out.stdout.strip() == "copied 2 into out/smoke-next from profile 'smoke'"  # the policy's folder and its benchmark
    assert _planned_for(workdir, "smoke-next") == planned - {"behaviour"}  # its dataset rolls out from the borrowed policy
    again = run_in(["sdmb", "--profile", "smoke-next", "borrow", "pendulum"], workdir)
    assert again.stdout.strip() == "copied 0 into out/smoke-next from profile 'smoke'"
    refused = subprocess.run(["sdmb", "--profile", "smoke-next", "borrow", "hopper"], cwd=workdir, capture_output=True, text=True)
    assert refused.returncode == 2 and refused.stderr.strip() == (
        "sdmb: error: sdmb borrow: profile 'smoke-next' trains no behaviour policy for hopper: name one of pendulum.")
