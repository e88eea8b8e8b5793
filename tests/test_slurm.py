"""The smoke profile's pipeline through a real Slurm: snakemake-executor-plugin-slurm against the
single-node cluster of tools/slurm-local-up (munge, MariaDB, slurmdbd, slurmctld, slurmd).

Skipped, with the reason, where that cluster cannot be had: not root, no plugin, apt or a
daemon failing. The smoke profile keeps two of its methods here, BC and PSSA (a spiking one, so that
every rule runs: behaviour, dataset, train, evaluate, energy, tables, appendix), which halves the jobs
Slurm schedules (each pays sbatch, a job-step Snakemake and the plugin's status polling); their runs
must equal the full smoke tree's. Checks that every job went through Slurm (sacct lists it COMPLETED
under the test's account) and that the tables were built; then stops the daemons the script started.
"""

import os
import shutil
import subprocess
import time
import uuid
from pathlib import Path

import pytest
import yaml

from smoke_repo import assert_same_runs, workspace

ROOT = Path(__file__).resolve().parents[1]
PROFILE = "profiles/slurm-local"
STATE = "/run/sdmb-slurm"
METHODS = ("bc", "pssa")

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def local_slurm():
    if os.geteuid() != 0:
        pytest.skip("the local Slurm needs root (tools/slurm-local-up installs packages and starts daemons)")
    try:
        import snakemake_executor_plugin_slurm  # noqa: F401
    except ImportError:
        pytest.skip('snakemake-executor-plugin-slurm is not installed: pip install -c requirements.lock -e ".[slurm]"')
    already_up = Path(STATE, "slurmctld.pid").exists()
    started = time.perf_counter()
    up = subprocess.run(["bash", str(ROOT / "tools/slurm-local-up")], capture_output=True, text=True)
    if up.returncode != 0:
        pytest.skip(f"tools/slurm-local-up could not start a local Slurm: {up.stderr.strip().splitlines()[-1:]}")
    print(f"local Slurm up in {time.perf_counter() - started:.1f} s")
    yield
    if not already_up:  # leave a cluster someone else started running
        subprocess.run(["bash", str(ROOT / "tools/slurm-local-down")], check=True)
        # a slurm.conf with no controller behind it costs every later `snakemake` start ~9 s (tools/slurm-local-down)
        conf = Path("/etc/slurm/slurm.conf")
        assert not (conf.exists() and "written by sdmb-bench" in conf.read_text()), f"slurm-local-down left {conf}"


def test_smoke_profile_runs_through_slurm(local_slurm, smoke_made_by_snakemake, tmp_path):
    workdir = workspace(tmp_path)
    shutil.copytree(ROOT / PROFILE, workdir / PROFILE)
    params = yaml.safe_load((workdir / "params.yaml").read_text())
    params["profiles"]["smoke"]["methods"] = list(METHODS)
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    prefix = f"sdmb{uuid.uuid4().hex[:8]}"  # names this test's jobs in sacct
    started = time.perf_counter()
    result = subprocess.run(
        ["snakemake", "--workflow-profile", PROFILE, "--config", "profile=smoke",
         "--slurm-jobname-prefix", prefix],
        cwd=workdir, capture_output=True, text=True,
    )
    assert result.returncode == 0, f"snakemake --executor slurm failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    print(f"smoke profile through Slurm in {time.perf_counter() - started:.0f} s")

    sacct = subprocess.run(["sacct", "-X", "-n", "-P", "--starttime", "now-1hour", "--format=JobName,State,Account,Comment"],
                           capture_output=True, text=True, check=True).stdout
    jobs = [line.split("|") for line in sacct.splitlines() if line.startswith(prefix)]
    assert jobs and all(state == "COMPLETED" and account == "sdmb" for _, state, account, _ in jobs), sacct
    per_rule = {}
    for *_, comment in jobs:  # rule_<rule>[_wildcards_...]
        rule = comment.removeprefix("rule_").split("_wildcards_")[0]
        per_rule[rule] = per_rule.get(rule, 0) + 1
    assert per_rule == {"behaviour": 1, "dataset": 1, "train": 2, "evaluate": 2, "energy": 1, "tables": 1,
                        "appendix": 1}, per_rule  # availability (and all) run on the submit host

    tables = (workdir / "out/smoke/results/tables.md").read_text()
    for method in ("BC", "PSSA"):
        assert method in tables
    assert (workdir / "out/smoke/results/runs/pendulum-medium/bc/seed0/metrics.json").exists()
    assert_same_runs(workdir, smoke_made_by_snakemake, expected=len(METHODS))  # each Slurm job ran on the threads it declares
