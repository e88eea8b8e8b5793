"""The smoke profile's pipeline through a real Slurm: snakemake-executor-plugin-slurm against the
single-node cluster of tools/slurm-local-up (munge, MariaDB, slurmdbd, slurmctld, slurmd).

Skipped, with the reason, where that cluster cannot be had: not root, no plugin, apt or a
daemon failing. The smoke profile keeps one method here, PSSA (a spiking one, so that every rule
runs: behaviour, dataset, train, evaluate, energy, tables, appendix): each job Slurm schedules pays
sbatch, a job-step Snakemake and the plugin's status polling, and a second method would add only more
of the same rules. Its run must equal the shared smoke tree's. Checks that every job went through Slurm
(sacct lists it COMPLETED under the test's account) and that the tables were built; then stops the
daemons the script started.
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
METHODS = ("pssa",)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def slurm_coming_up():
    """tools/slurm-local-up started in the background: its apt install waits on the network while the
    shared smoke tree is built (the test asks for this fixture first). Yields a record that `local_slurm`
    completes; the daemons this script started are stopped once, by whichever fixture ends first."""
    if os.geteuid() != 0:
        pytest.skip("the local Slurm needs root (tools/slurm-local-up installs packages and starts daemons)")
    try:
        import snakemake_executor_plugin_slurm  # noqa: F401
    except ImportError:
        pytest.skip('snakemake-executor-plugin-slurm is not installed: pip install -c requirements.lock -e ".[slurm]"')
    cluster = {"already_up": Path(STATE, "slurmctld.pid").exists(), "started": time.perf_counter(), "down": False,
               "up": subprocess.Popen(["bash", str(ROOT / "tools/slurm-local-up")], stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True)}
    yield cluster
    if cluster["up"].returncode is None:  # the smoke tree's build failed before `local_slurm` waited for it
        cluster["up"].communicate()
    _down(cluster)


def _down(cluster: dict) -> None:
    """tools/slurm-local-down, once, unless the cluster was up before this test (someone else's)."""
    if cluster["already_up"] or cluster["down"] or cluster["up"].returncode != 0:
        return
    cluster["down"] = True
    subprocess.run(["bash", str(ROOT / "tools/slurm-local-down")], check=True)
    # a slurm.conf with no controller behind it costs every later `snakemake` start ~9 s (tools/slurm-local-down)
    conf = Path("/etc/slurm/slurm.conf")
    assert not (conf.exists() and "written by sdmb-bench" in conf.read_text()), f"slurm-local-down left {conf}"


@pytest.fixture(scope="module")
def local_slurm(slurm_coming_up):
    _, stderr = slurm_coming_up["up"].communicate()
    if slurm_coming_up["up"].returncode != 0:
        pytest.skip(f"tools/slurm-local-up could not start a local Slurm: {stderr.strip().splitlines()[-1:]}")
    print(f"local Slurm up in {time.perf_counter() - slurm_coming_up['started']:.1f} s (beside the smoke tree's build)")
    yield
    _down(slurm_coming_up)


def test_smoke_profile_runs_through_slurm(slurm_coming_up, smoke_made_by_snakemake, local_slurm, tmp_path):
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
    assert per_rule == {"behaviour": 1, "dataset": 1, "train": 1, "evaluate": 1, "energy": 1, "tables": 1,
                        "appendix": 1}, per_rule  # availability (and all) run on the submit host

    tables = (workdir / "out/smoke/results/tables.md").read_text()
    assert "PSSA" in tables
    assert (workdir / "out/smoke/results/runs/pendulum-medium/pssa/seed0/energy.json").exists()
    assert_same_runs(workdir, smoke_made_by_snakemake, expected=len(METHODS))  # each Slurm job ran on the threads it declares
