"""D4RL's own v2 HDF5 files, imported through the `sdmb` command line (sdmb/data/d4rl.py).

The files are written here in D4RL's exact layout (h5py: flat `observations`, `actions`,
`rewards`, `terminals`, `timeouts`, `next_observations`, `infos/*`, `metadata/*`), a few hundred
transitions with the smoke task's InvertedPendulum shapes or Hopper's. Episodes must be cut as
d4rl.sequence_dataset cuts them, the trailing unfinished episode dropped and counted, a file
that is not the task's refused with one sentence, and the result must train through `sdmb train`.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from sdmb.data.datasets import load_dataset
from test_integrity import one_sentence_error  # tests/ is on sys.path (no __init__.py): one check of the CLI's contract

ROOT = Path(__file__).resolve().parents[1]
TASK = "pendulum-medium"
# Episode lengths, alternately ending in a terminal and in a timeout, then 37 unfinished steps.
LENGTHS, TAIL = (50, 80, 120, 60), 37
DIMS = {"pendulum": (4, 1), "hopper": (11, 3)}

pytestmark = pytest.mark.slow


def write_d4rl_file(path: Path, domain: str = "pendulum", drop: tuple[str, ...] = (), dims: tuple[int, int] | None = None) -> dict:
    """A D4RL v2 file: next_observations[i] = observations[i + 1] inside an episode, a true final state at its end."""
    obs_dim, act_dim = dims or DIMS[domain]
    rng = np.random.default_rng(0)
    rows = sum(LENGTHS) + TAIL
    ends = np.cumsum(LENGTHS) - 1
    terminals, timeouts = np.zeros(rows, bool), np.zeros(rows, bool)
    terminals[ends[0::2]], timeouts[ends[1::2]] = True, True
    observations = rng.standard_normal((rows, obs_dim)).astype(np.float32)
    next_observations = np.concatenate([observations[1:], rng.standard_normal((1, obs_dim)).astype(np.float32)])
    next_observations[ends] = rng.standard_normal((len(ends), obs_dim)).astype(np.float32) + 10.0
    arrays = {"observations": observations, "actions": rng.uniform(-1, 1, (rows, act_dim)).astype(np.float32),
              "rewards": rng.uniform(0, 1, rows).astype(np.float32), "terminals": terminals, "timeouts": timeouts,
              "next_observations": next_observations}
    with h5py.File(path, "w") as handle:
        for key, value in arrays.items():
            if key not in drop:
                handle[key] = value
        handle["infos/qpos"] = np.zeros((rows, 2), np.float32)
        handle["infos/action_log_probs"] = np.zeros(rows, np.float32)
        handle["metadata/algorithm"] = "SAC"
        handle["metadata/policy/fc0/weight"] = np.zeros((2, 2), np.float32)
    return arrays


def sdmb(workdir: Path, *args: str, env: dict | None = None):
    environ = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-m", "sdmb.cli", "--profile", "smoke", *args], cwd=workdir, env=environ,
                          capture_output=True, text=True)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """params.yaml with a smaller smoke profile (30 training steps, no generation) and D4RL's file of its task, imported."""
    workdir = tmp_path_factory.mktemp("d4rl")
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    smoke = params["profiles"]["smoke"]
    smoke["tasks"] = [TASK, "hopper-medium", "halfcheetah-medium-expert"]  # the last two for the tables' test
    smoke["dataset_sources"] = ["local", "d4rl"]
    smoke["train"] = {"steps": 30, "eval_every": 30, "eval_episodes": 1, "log_every": 10, "lr": 1.0e-3}
    smoke["evaluation"] = {"episodes": 1}
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    smoke["dataset_sources"] = ["local", "minari"]
    (workdir / "params-minari.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (workdir / "paper").mkdir()
    shutil.copy(ROOT / "paper" / "reported.csv", workdir / "paper")
    write_d4rl_file(workdir / "pendulum_medium-v2.hdf5")
    made = sdmb(workdir, "import-d4rl", "pendulum_medium-v2.hdf5")  # the task read from D4RL's file name
    assert made.returncode == 0, made.stderr[-3000:]
    return workdir


def data_folder(workdir: Path, task: str = TASK) -> Path:
    return workdir / "out" / "smoke" / "data" / task


def test_episodes_end_at_terminals_and_timeouts_and_the_unfinished_tail_is_dropped(workspace):
    arrays = write_d4rl_file(workspace / "expected.hdf5")
    data = load_dataset(TASK, data_folder(workspace))
    assert [len(t["rewards"]) for t in data.trajectories] == list(LENGTHS)
    assert [bool(t["terminations"][-1]) for t in data.trajectories] == [True, False, True, False]
    assert [bool(t["truncations"][-1]) for t in data.trajectories] == [False, True, False, True]
    assert not any(t["terminations"][:-1].any() or t["truncations"][:-1].any() for t in data.trajectories)
    np.testing.assert_array_equal(np.concatenate([t["actions"] for t in data.trajectories]), arrays["actions"][:sum(LENGTHS)])
    info = data.info
    assert (info["source"], info["episodes"], info["steps"]) == ("d4rl", len(LENGTHS), sum(LENGTHS))
    assert info["origin"]["kind"] == "d4rl-hdf5" and info["origin"]["file"] == "pendulum_medium-v2.hdf5"
    assert info["origin"]["dropped_partial_episode_steps"] == TAIL and info["origin"]["transitions"] == sum(LENGTHS) + TAIL
    assert info["d4rl_data"] is True


def test_the_last_next_observation_of_an_episode_is_d4rls_not_the_next_reset(workspace):
    import minari

    from sdmb.data.datasets import minari_root

    arrays = write_d4rl_file(workspace / "expected.hdf5")
    ends = np.cumsum(LENGTHS) - 1
    info = json.loads((data_folder(workspace) / "dataset.json").read_text())
    with minari_root(data_folder(workspace)):
        episodes = list(minari.load_dataset(info["ids"][0]).iterate_episodes())
    for episode, end in zip(episodes, ends):
        np.testing.assert_allclose(episode.observations[-1], arrays["next_observations"][end])
        assert not np.allclose(episode.observations[-1], arrays["observations"][end + 1])


def test_the_file_sha256_is_recorded(workspace):
    import hashlib

    info = json.loads((data_folder(workspace) / "dataset.json").read_text())
    expected = hashlib.sha256((workspace / "pendulum_medium-v2.hdf5").read_bytes()).hexdigest()
    assert info["origin"]["sha256"] == expected


def test_sdmb_dataset_import_d4rl_is_the_same_conversion(workspace, tmp_path):
    """The issue's spelling, `sdmb dataset import-d4rl FILE`, converts as `sdmb import-d4rl FILE` does."""
    other = tmp_path / "other"
    shutil.copytree(workspace, other, ignore=shutil.ignore_patterns("out"))
    made = sdmb(other, "dataset", "import-d4rl", "pendulum_medium-v2.hdf5", "--task", TASK)
    assert made.returncode == 0, made.stderr[-3000:]
    assert json.loads((data_folder(other) / "dataset.json").read_text())["sha256"] == \
        json.loads((data_folder(workspace) / "dataset.json").read_text())["sha256"]
    line = one_sentence_error(sdmb(other, "dataset", "import-d4rl"))
    assert "needs D4RL's file" in line
    line = one_sentence_error(sdmb(other, "dataset", TASK, "pendulum_medium-v2.hdf5"))
    assert "takes no file" in line and "sdmb dataset import-d4rl FILE" in line


def test_a_file_with_the_wrong_shapes_is_refused(workspace, tmp_path):
    write_d4rl_file(tmp_path / "pendulum.hdf5")
    line = one_sentence_error(sdmb(workspace, "import-d4rl", str(tmp_path / "pendulum.hdf5"), "--task", "hopper-medium"))
    assert "does not fit hopper-medium" in line and "'observations' has shape (347, 4)" in line, line
    assert not data_folder(workspace, "hopper-medium").exists()


def test_a_file_without_d4rls_keys_is_refused(workspace, tmp_path):
    write_d4rl_file(tmp_path / "pendulum_medium-v2.hdf5", drop=("timeouts",))
    line = one_sentence_error(sdmb(workspace, "import-d4rl", str(tmp_path / "pendulum_medium-v2.hdf5")))
    assert "is not a D4RL v2 dataset (it lacks the keys timeouts)" in line, line


def test_a_file_of_the_wrong_size_is_not_d4rls_dataset(workspace, tmp_path):
    write_d4rl_file(tmp_path / "hopper_medium-v2.hdf5", domain="hopper")
    line = one_sentence_error(sdmb(workspace, "import-d4rl", str(tmp_path / "hopper_medium-v2.hdf5")))
    assert "is not D4RL's hopper-medium-v2: its steps is 347.00 where D4RL's is 1,000,000.00" in line, line


def test_the_d4rl_source_finds_the_file_in_d4rls_folder(workspace, tmp_path):
    folder = tmp_path / "d4rl-datasets"
    folder.mkdir()
    write_d4rl_file(folder / "pendulum_medium-v2.hdf5")
    made = sdmb(workspace, "--root", str(tmp_path / "tree"), "dataset", TASK, env={"D4RL_DATASET_DIR": str(folder)})
    assert made.returncode == 0, made.stderr[-3000:]
    info = json.loads((tmp_path / "tree" / "data" / TASK / "dataset.json").read_text())
    assert info["source"] == "d4rl" and info["origin"]["file"] == "pendulum_medium-v2.hdf5"


def test_the_paper_profile_takes_d4rls_files_before_generation_and_minaris_mujoco_only_when_listed():
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    assert params["profiles"]["paper"]["dataset_sources"] == ["local", "d4rl", "generate"]
    planned = subprocess.run([sys.executable, "-m", "sdmb.cli", "--profile", "paper", "plan"], cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"},
                             capture_output=True, text=True)
    assert planned.returncode == 0, planned.stderr[-3000:]
    plan = json.loads(planned.stdout)
    assert not [t for t in plan["generated_tasks"] if t.startswith(("hopper", "walker2d", "halfcheetah"))]
    assert {"pen-human", "door-cloned"} <= set(plan["download_tasks"])


def test_an_imported_dataset_trains_through_sdmb_train(workspace):
    trained = sdmb(workspace, "train", TASK, "bc", "0")
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert (workspace / "out" / "smoke" / "checkpoints" / TASK / "bc" / "seed0" / "model.pt").is_file()


def write_minari_mujoco_copy(folder: Path) -> None:
    """What `minari download mujoco/hopper/medium-v0` leaves in the task's folder (three short Hopper-v5 episodes)."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    from sdmb.data.datasets import minari_root

    rng, spec = np.random.default_rng(1), gym.spec("Hopper-v5")
    buffers = [EpisodeBuffer(id=k, observations=rng.standard_normal((21, 11)), actions=rng.uniform(-1, 1, (20, 3)).astype(np.float32),
                             rewards=rng.uniform(0, 1, 20), terminations=np.arange(20) == 19, truncations=np.zeros(20, bool))
               for k in range(3)]
    with minari_root(folder):
        minari.create_dataset_from_buffers("mujoco/hopper/medium-v0", buffers, env=spec, eval_env=spec, algorithm_name="SAC",
                                           author="Farama", author_email="none", code_permalink="none",
                                           description="a stand-in for the downloaded dataset")


def test_the_tables_say_whose_data_each_dataset_is(workspace):
    write_minari_mujoco_copy(data_folder(workspace, "hopper-medium"))
    made = sdmb(workspace, "--params", "params-minari.yaml", "dataset", "hopper-medium")
    assert made.returncode == 0, made.stderr[-3000:]
    assert json.loads((data_folder(workspace, "hopper-medium") / "dataset.json").read_text())["d4rl_data"] is False
    write_d4rl_file(workspace / "halfcheetah_medium_expert-v2.hdf5", dims=(17, 6))  # D4RL's figures of it are not registered
    assert sdmb(workspace, "import-d4rl", "halfcheetah_medium_expert-v2.hdf5").returncode == 0
    tables = sdmb(workspace, "tables")
    assert tables.returncode == 0, tables.stderr[-3000:]
    text = (workspace / "out" / "smoke" / "results" / "tables.md").read_text()
    assert "| hopper-medium | local (not D4RL's data) |" in text
    assert "Data: Minari's re-collection on Gymnasium v5, not D4RL's (hopper-medium)" in text
    assert ("D4RL's data (halfcheetah-medium-expert) and its reference returns come from gym's mujoco-py environments, "
            "evaluated here on Gymnasium's v5") in text and "HalfCheetah-v2/v3 -> HalfCheetah-v5" in text
