"""The dataset layer on real Minari files: round trip, hashing, concatenation, sources, messages."""

import dataclasses
import time
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

from sdmb.core.errors import UserError
from sdmb.data.behaviour import GenerationConfig
from sdmb.data.datasets import dataset_hash, load_dataset, minari_root, record_dataset, task_dir
from sdmb.data.sources import minari_reachable, prepare_dataset
from sdmb.data.tasks import get_task

PENDULUM = get_task("pendulum-medium")
MEDIUM_ID, EXPERT_ID = "sdmb/pendulum/medium-v0", "sdmb/pendulum/expert-v0"


def collect(folder: Path, dataset_id: str, episodes: int, seed: int) -> list[dict]:
    """Write a small Minari dataset of random actions with DataCollector; return what was stepped."""
    import minari

    expected = []
    with minari_root(folder):
        env = minari.DataCollector(gym.make("InvertedPendulum-v5", max_episode_steps=15))
        env.action_space.seed(seed)
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            steps = {k: [] for k in ("observations", "actions", "rewards", "terminations", "truncations")}
            done = False
            while not done:
                action = env.action_space.sample()
                steps["observations"].append(obs)
                steps["actions"].append(action)
                obs, reward, terminated, truncated, _ = env.step(action)
                for key, value in zip(("rewards", "terminations", "truncations"), (reward, terminated, truncated)):
                    steps[key].append(value)
                done = terminated or truncated
            expected.append({k: np.array(v) for k, v in steps.items()})
        with pytest.warns(UserWarning):  # Minari asks for author, e-mail, permalink...
            env.create_dataset(dataset_id=dataset_id, algorithm_name="random")
        env.close()
    return expected


@pytest.fixture
def medium(tmp_path):
    folder = task_dir(PENDULUM, tmp_path / "data")
    expected = collect(folder, MEDIUM_ID, episodes=3, seed=0)
    info = record_dataset(PENDULUM, folder, [MEDIUM_ID], "local", reference=(0.0, 15.0))
    return tmp_path / "data", expected, info


def test_round_trip_gives_back_exactly_the_stepped_arrays(medium):
    data_root, expected, info = medium
    data = load_dataset("pendulum-medium", data_root)
    assert len(data.trajectories) == len(expected) == info["episodes"] == 3
    for got, want in zip(data.trajectories, expected):
        assert set(got) == set(want)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
            assert got[key].shape[0] == len(want["rewards"])
    assert data.num_steps == info["steps"] == sum(len(e["rewards"]) for e in expected)
    assert (data.observation_dim, data.action_dim) == (4, 1)
    np.testing.assert_array_equal(data.action_low, [-3.0])
    np.testing.assert_array_equal(data.action_high, [3.0])
    assert info["reference"] == [0.0, 15.0] and info["reference_source"] == "dataset"
    assert data.info == info and info["ids"] == [MEDIUM_ID] and info["source"] == "local"


def test_dataset_json_records_the_episode_returns_raw_and_normalised(medium):
    _, expected, info = medium
    returns = np.array([e["rewards"].sum() for e in expected])
    assert info["returns"] == pytest.approx({
        "mean": returns.mean(), "std": returns.std(), "min": returns.min(), "max": returns.max(),
        "normalized_mean": 100 * returns.mean() / 15.0, "normalized_std": 100 * returns.std() / 15.0, "episodes": 3,
    })
    assert info["d4rl"] is None  # the smoke task has no D4RL dataset


def test_dataset_json_records_episode_lengths_and_the_actions_at_a_bound(medium):
    """Issue 26's statistics: length quartiles, and the share of action components at a bound, which
    clipped Gaussian actions pile up at and tanh-squashed ones (D4RL's SAC) almost never reach."""
    _, expected, info = medium
    lengths = [len(e["rewards"]) for e in expected]
    assert info["lengths"] == pytest.approx(dict(zip(("q25", "median", "q75"), np.percentile(lengths, [25, 50, 75]))))
    actions = np.concatenate([e["actions"] for e in expected])  # uniform on [-3, 3]: a bound within 0.006 is rare
    near = (np.abs(np.abs(actions) - 3.0) <= 0.006).mean()
    assert info["action_bound_fraction"] == pytest.approx(near)


def test_the_bound_fraction_counts_a_point_mass_at_the_bounds():
    from gymnasium.spaces import Box

    from sdmb.data.datasets import _at_bounds, _bounds

    bounds = _bounds(Box(-1.0, 1.0, shape=(2,)))
    clipped = np.clip(np.array([[0.3, 1.7], [-2.0, 0.0], [0.9985, -0.5]]), -1, 1)  # two clipped, one within 0.1% of the range
    assert (_at_bounds(clipped, *bounds).sum(), _at_bounds(clipped, *bounds).size) == (3, 6)
    assert (_at_bounds(np.zeros((4, 2)), *bounds).sum(), _at_bounds(np.zeros((4, 2)), *bounds).size) == (0, 8)
    assert _bounds(Box(-np.inf, np.inf, shape=(2,))) is None


def test_a_d4rl_task_records_d4rl_statistics_beside_its_own(tmp_path):
    task = dataclasses.replace(get_task("hopper-medium"), env_id="InvertedPendulum-v5")  # any data will do
    folder = task_dir(task, tmp_path)
    expected = collect(folder, MEDIUM_ID, episodes=2, seed=3)
    info = record_dataset(task, folder, [MEDIUM_ID], "local")
    low, high = task.reference
    mean = np.mean([e["rewards"].sum() for e in expected])
    assert info["returns"]["normalized_mean"] == pytest.approx(100 * (mean - low) / (high - low))
    assert set(info["d4rl"]) == {"return_mean", "normalized_mean", "episodes", "steps", "source"}
    assert info["d4rl"]["return_mean"] == task.d4rl.return_mean and info["d4rl"]["source"]
    assert info["d4rl"]["normalized_mean"] == pytest.approx(44.3, abs=0.05)


def test_hash_is_stable_and_changes_with_the_data(medium):
    data_root, _, info = medium
    folder = task_dir(PENDULUM, data_root)
    assert dataset_hash(folder, [MEDIUM_ID]) == info["sha256"]
    load_dataset(PENDULUM, data_root)  # reading must not touch the files
    assert dataset_hash(folder, [MEDIUM_ID]) == info["sha256"]
    kept = prepare_dataset(PENDULUM, data_root, ["local"], GenerationConfig(), data_root / "behaviour")
    assert kept == info

    with h5py.File(folder / MEDIUM_ID / "data" / "main_data.hdf5", "r+") as file:
        file["episode_1/rewards"][0] += 1.0
    assert dataset_hash(folder, [MEDIUM_ID]) != info["sha256"]
    with pytest.raises(UserError, match="do not match the hash"):
        prepare_dataset(PENDULUM, data_root, ["local"], GenerationConfig(), data_root / "behaviour")


def test_medium_expert_is_medium_then_expert(tmp_path):
    task = get_task("pendulum-medium-expert")
    folder = task_dir(task, tmp_path)
    medium = collect(folder, MEDIUM_ID, episodes=2, seed=0)
    expert = collect(folder, EXPERT_ID, episodes=3, seed=100)
    info = record_dataset(task, folder, [MEDIUM_ID, EXPERT_ID], "local", reference=(0.0, 15.0))
    data = load_dataset(task, folder)  # the task's own folder is accepted too
    assert [p["id"] for p in info["parts"]] == [MEDIUM_ID, EXPERT_ID]
    assert info["episodes"] == len(data.trajectories) == 5
    for got, want in zip(data.trajectories, medium + expert):
        np.testing.assert_array_equal(got["observations"], want["observations"])
        np.testing.assert_array_equal(got["actions"], want["actions"])


def test_a_missing_dataset_says_how_to_make_it(tmp_path):
    with pytest.raises(UserError) as error:
        load_dataset(get_task("hopper-medium"), tmp_path / "data")
    message = str(error.value)
    assert "'hopper-medium'" in message and "`sdmb dataset hopper-medium`" in message
    assert message.endswith(".") and message.count(". ") == 0 and "\n" not in message


def test_offline_adroit_human_fails_at_once_with_the_fetch_command(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    started = time.perf_counter()
    with pytest.raises(UserError) as error:
        prepare_dataset("pen-human", tmp_path / "data", ["local", "minari", "generate"], GenerationConfig(), tmp_path / "behaviour")
    assert time.perf_counter() - started < 5
    message = str(error.value)
    assert f"MINARI_DATASETS_PATH={tmp_path / 'data' / 'pen-human'}" in message
    assert 'pip install "minari[hf]"' in message and "minari download D4RL/pen/human-v2" in message
    assert "cannot be generated" in message and "`sdmb dataset pen-human`" in message
    assert not (tmp_path / "behaviour").exists()  # nothing was trained for a task that cannot be generated


def test_minari_source_takes_a_dataset_already_in_the_folder_offline(tmp_path, monkeypatch):
    """What a user gets after `minari download` into data/<task>: Minari finds it, no network needed."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    published = "mujoco/invertedpendulum/medium-v0"
    task = dataclasses.replace(PENDULUM, minari_ids=(published,), reference=(0.0, 15.0))
    expected = collect(task_dir(task, tmp_path), published, episodes=2, seed=3)
    info = prepare_dataset(task, tmp_path, ["local", "minari"], GenerationConfig(), tmp_path / "behaviour")
    assert info["source"] == "local" and info["ids"] == [published]
    assert (tmp_path / task.name / "dataset.json").exists()
    assert load_dataset(task, tmp_path).num_steps == sum(len(e["rewards"]) for e in expected)


def test_unknown_sources_are_refused(tmp_path):
    with pytest.raises(UserError, match="unknown dataset sources"):
        prepare_dataset(PENDULUM, tmp_path, ["local", "cloud"], GenerationConfig(), tmp_path)


def test_reachability_is_decided_quickly(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert minari_reachable() is False
    monkeypatch.delenv("HF_HUB_OFFLINE")
    monkeypatch.setenv("HF_ENDPOINT", "https://sdmb-no-such-host.invalid")
    started = time.perf_counter()
    assert minari_reachable(timeout=2.0) is False
    assert time.perf_counter() - started < 2.5
