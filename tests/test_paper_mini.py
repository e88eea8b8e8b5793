"""The paper profile in miniature (params.yaml `paper-mini`), end to end through Snakemake.

Its rules, task list (one MuJoCo task per domain and per level, one Adroit task per level), reference model
sizes and method settings, with tiny behaviour policies, datasets, step counts and capped
evaluation episodes, run without a network into out/paper-mini/ of a scratch copy: Walker2d and
HalfCheetah data generation, the Adroit path (Minari loading of `D4RL/<env>/<level>-v2`, the
Adroit environments, D4RL reference scores) on locally made stand-ins, and tables 1 and 2.
"""

import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import minari
import pandas as pd
import pytest

from sdmb.core.errors import UserError
from sdmb.core.io import read_json
from sdmb.data.behaviour import GenerationConfig
from sdmb.data.datasets import load_dataset, minari_root
from sdmb.data.sources import prepare_dataset
from sdmb.data.standins import PUBLISHED_MAX_EPISODE_STEPS, check_published_format
from sdmb.data.tasks import D4RL_REFERENCE, STANDIN_SOURCE, get_task

ROOT = Path(__file__).resolve().parents[1]
WORKFLOW = ("Snakefile", "params.yaml", "paper/reported.csv")
PACKAGES = ("sdmb", "baselines")
COMMAND = ["snakemake", "--cores", "2", "--config", "profile=paper-mini"]
TREE = Path("out/paper-mini")
MUJOCO = ["halfcheetah-medium-expert", "hopper-medium-replay", "walker2d-medium"]  # one per domain and per level
ADROIT = ["pen-human", "door-cloned", "hammer-expert"]
METHODS = ["bc", "dt", "pssa", "sdmb"]  # the paper profile's but sdmb-noentropy, sdmb's code with lam = 0
CAP = 30  # params.yaml paper-mini evaluation.max_episode_steps


# ------------------------------------------------------------------------------ stand-ins alone
def test_standin_has_the_published_format_and_only_a_standin_profile_accepts_it(tmp_path):
    task = get_task("door-cloned")
    config = GenerationConfig(dataset_steps=300, seed=3)
    info = prepare_dataset(task, tmp_path / task.name, ["local", "standin"], config, tmp_path / "behaviour")
    assert info["source"] == STANDIN_SOURCE and info["ids"] == ["D4RL/door/cloned-v2"] and info["steps"] == 300
    assert info["reference"] == list(D4RL_REFERENCE["door"]) and info["reference_source"] == "d4rl"
    with minari_root(tmp_path / task.name):
        dataset = minari.load_dataset("D4RL/door/cloned-v2")
        check_published_format(task, dataset)
        assert "NOT Minari's published" in dataset.storage.metadata["description"]
        assert dataset.recover_environment().spec.max_episode_steps == PUBLISHED_MAX_EPISODE_STEPS["door"]
    assert load_dataset(task, tmp_path / task.name).num_steps == 300
    # The `local` source finds it again, but a profile that does not list `standin` refuses it.
    assert prepare_dataset(task, tmp_path / task.name, ["local", "standin"], config, tmp_path)["sha256"] == info["sha256"]
    with pytest.raises(UserError, match="stand-in"):
        prepare_dataset(task, tmp_path / task.name, ["local", "minari"], config, tmp_path)


def test_standins_exist_only_for_adroit(tmp_path):
    with pytest.raises(UserError, match="stand-ins exist only for the Adroit tasks"):
        prepare_dataset("hopper-medium", tmp_path / "hopper-medium", ["standin"], GenerationConfig(), tmp_path)


# ------------------------------------------------------------------------------ the whole profile
@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    """A scratch copy of the workflow in which the paper-mini command has run; (folder, wall seconds)."""
    workdir = tmp_path_factory.mktemp("paper-mini")
    for name in WORKFLOW:
        (workdir / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, workdir / name)
    for name in PACKAGES:
        shutil.copytree(ROOT / name, workdir / name, ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}  # no network: the Adroit data must come from the stand-ins
    started = time.perf_counter()
    result = subprocess.run(COMMAND, cwd=workdir, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - started
    assert result.returncode == 0, f"{' '.join(COMMAND)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    print(f"\npaper-mini pipeline: {wall:.0f} s wall")
    return workdir, wall


@pytest.mark.slow
def test_tables_1_and_2_are_filled_for_every_task_and_method_of_the_profile(mini):
    workdir, _ = mini
    cells = pd.read_csv(workdir / TREE / "results/tables.csv")
    scored = cells[(cells["table"].astype(str) == "1") & cells["mean"].notna()]
    assert set(scored["task"]) == {*MUJOCO, "mean"}  # the other six rows say "not in profile"; the mujoco profile fills them
    for table, tasks in (("1", MUJOCO), ("2", ADROIT)):
        rows = cells[(cells["table"].astype(str) == table) & (cells["statistic"] == "mean over seeds")]
        for task in tasks:
            for method in METHODS:
                for protocol in ("last", "best"):
                    row = rows[(rows["task"] == task) & (rows["method"] == method) & (rows["protocol"] == protocol)]
                    assert len(row) == 1, f"table {table} has {len(row)} rows for {task}/{method}/{protocol}"
                    assert row["n_seeds"].item() == 1 and math.isfinite(row["mean"].item()), row.to_dict("records")
    tables = (workdir / TREE / "results/tables.md").read_text()
    assert STANDIN_SOURCE in tables and f"capped at {CAP} steps" in tables
    assert (workdir / TREE / "paper/appendix.tex").exists()


@pytest.mark.slow
def test_adroit_runs_used_the_standins_and_d4rl_reference_scores(mini):
    workdir, _ = mini
    for task in ADROIT:
        domain = get_task(task).domain
        info = read_json(workdir / TREE / "data" / task / "dataset.json")
        assert info["source"] == STANDIN_SOURCE and info["ids"] == list(get_task(task).minari_ids)
        metrics = read_json(workdir / TREE / "results/runs" / task / "sdmb/seed0/metrics.json")
        assert metrics["dataset"]["reference"] == list(D4RL_REFERENCE[domain])
        assert metrics["firing_rates"] and (workdir / TREE / "results/runs" / task / "sdmb/seed0/energy.json").exists()
    # pen is evaluated with D4RL's 100-step episodes (its reference scores' length), capped here at 50.
    pen = read_json(workdir / TREE / "results/runs/pen-human/dt/seed0/metrics.json")
    assert max(max(e["lengths"]) for e in pen["evaluations"]) <= min(CAP, get_task("pen-human").max_episode_steps)


@pytest.mark.slow
def test_mujoco_data_were_generated_for_every_domain_and_evaluations_capped(mini):
    workdir, _ = mini
    for domain in ("halfcheetah", "hopper", "walker2d"):
        training = read_json(workdir / TREE / f"data/behaviour/{domain}/training.json")
        assert training["config"]["algorithm"] == "ppo" and training["steps"] >= 1024
    for task in MUJOCO:
        assert read_json(workdir / TREE / "data" / task / "dataset.json")["source"] == "generated"
        metrics = read_json(workdir / TREE / "results/runs" / task / "pssa/seed0/metrics.json")
        assert metrics["protocol"]["max_episode_steps"] == CAP
        assert max(max(e["lengths"]) for e in metrics["evaluations"]) <= CAP
        assert metrics["config"]["model"]["embed_dim"] == 256  # the reference size, no CPU override
