"""The noise axis (sdmb/data/noise.py): noisy task names, deterministic derivation, evaluation noise, and
one noisy level end to end through the real pipeline (the `smoke-noise` profile)."""

import subprocess
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch
from minari.data_collector import EpisodeBuffer

from baselines.bc import BC, BCConfig
from sdmb.core.errors import UserError
from sdmb.core.io import read_json
from sdmb.core.layout import Paths
from sdmb.data.behaviour import generated_id
from sdmb.data.datasets import load_dataset, minari_root, record_dataset
from sdmb.data.noise import add_noise, derive_dataset
from sdmb.data.tasks import NoiseSpec, split_task_name
from sdmb.data.tasks import get_task
from sdmb.models.methods import Dims
from sdmb.running.evaluation import EvalSettings, rollout
from sdmb.running.trajectories import compute_normalization

REPO = Path(__file__).resolve().parents[1]
PARENT = "pendulum-medium"


def make_parent(data_root: Path, episodes: int = 6, seed: int = 0) -> dict:
    """A small clean dataset of the smoke task from a seeded random policy: seconds, not a behaviour policy."""
    task = get_task(PARENT)
    env = gym.make(task.env_id, max_episode_steps=task.max_episode_steps)
    env.action_space.seed(seed)
    buffers = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
        done = False
        while not done:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs), actions.append(action), rewards.append(reward)
            terminations.append(terminated), truncations.append(truncated)
            done = terminated or truncated
        buffers.append(EpisodeBuffer(id=k, observations=np.array(observations), actions=np.array(actions),
                                     rewards=rewards, terminations=terminations, truncations=truncations))
    folder = data_root / PARENT
    dataset_id = generated_id("pendulum", "medium")
    with minari_root(folder):
        minari.create_dataset_from_buffers(dataset_id, buffers, env=env.spec, algorithm_name="random",
                                           author="sdmb-bench tests", author_email="none", code_permalink="tests")
    return record_dataset(task, folder, [dataset_id], "generated", reference=(0.0, 200.0))


@pytest.fixture(scope="module")
def parent_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("noise") / "data"
    make_parent(root)
    return root


def test_noisy_task_names_resolve_to_their_parent():
    task = get_task("hopper-medium+obs0.1")
    parent = get_task("hopper-medium")
    assert (task.parent, task.noise, task.env_id, task.reference, task.targets) == (
        "hopper-medium", (NoiseSpec("obs", 0.1),), parent.env_id, parent.reference, parent.targets)
    assert not task.generatable and task.minari_ids == ()
    assert split_task_name("hopper-medium+obs0.2+act0.5")[1] == (NoiseSpec("obs", 0.2), NoiseSpec("act", 0.5))
    with pytest.raises(UserError, match="not obs<level> or act<level>"):
        get_task("hopper-medium+rew0.1")
    with pytest.raises(UserError, match="same data twice"):
        get_task("hopper-medium+obs0.1+obs0.2")
    with pytest.raises(UserError, match="unknown task 'hoppr-medium'"):
        get_task("hoppr-medium+obs0.1")


def test_noise_is_seeded_scaled_by_each_dimensions_std_and_clips_actions():
    rng = np.random.default_rng(1)
    episodes = [{"observations": rng.normal(size=(2000, 3)) * [1.0, 10.0, 0.0],
                 "actions": rng.uniform(-1, 1, size=(2000, 2))} for _ in range(2)]
    specs = (NoiseSpec("obs", 0.5), NoiseSpec("act", 0.2))
    first, second = add_noise(episodes, specs, 7, -np.ones(2), np.ones(2)), add_noise(episodes, specs, 7, -np.ones(2), np.ones(2))
    assert all(np.array_equal(a["observations"], b["observations"]) for a, b in zip(first, second))
    delta = np.concatenate([n["observations"] - e["observations"] for n, e in zip(first, episodes)])
    assert delta.std(0) == pytest.approx([0.5, 5.0, 0.0], rel=0.05, abs=1e-9)  # a constant dimension stays clean
    assert all(np.abs(n["actions"]).max() <= 1.0 for n in first)
    assert not np.array_equal(add_noise(episodes, specs, 8, -np.ones(2), np.ones(2))[0]["actions"], first[0]["actions"])


def test_a_noisy_dataset_is_derived_deterministically_and_records_its_parent(parent_root, tmp_path):
    task, parent = get_task(f"{PARENT}+obs0.2"), get_task(PARENT)
    info = derive_dataset(task, parent, parent_root)
    parent_info = read_json(parent_root / PARENT / "dataset.json")
    assert info["derived_from"] == {"task": PARENT, "sha256": parent_info["sha256"]}
    assert info["noise"] == [{"on": "observations", "level": 0.2, "of": "each dimension's std in the parent dataset"}]
    assert info["source"] == "derived" and info["reference"] == parent_info["reference"]
    assert (info["episodes"], info["steps"]) == (parent_info["episodes"], parent_info["steps"])
    assert read_json(parent_root / task.name / "dataset.json") == info
    # the same parent gives the same bytes elsewhere; a kept copy is not rewritten
    other = tmp_path / "data"
    (other / PARENT).parent.mkdir(parents=True)
    subprocess.run(["cp", "-r", str(parent_root / PARENT), str(other / PARENT)], check=True)
    assert derive_dataset(task, parent, other)["sha256"] == info["sha256"]
    stamp = (parent_root / task.name / "dataset.json").stat().st_mtime_ns
    assert derive_dataset(task, parent, parent_root) == info
    assert (parent_root / task.name / "dataset.json").stat().st_mtime_ns == stamp
    clean, noisy = load_dataset(parent, parent_root), load_dataset(task, parent_root)
    for a, b in zip(clean.trajectories, noisy.trajectories):
        assert np.array_equal(a["actions"], b["actions"]) and np.array_equal(a["rewards"], b["rewards"])
        assert not np.array_equal(a["observations"], b["observations"])


def test_a_missing_parent_is_named_with_the_command_that_makes_it(tmp_path):
    with pytest.raises(UserError, match=f"run `sdmb dataset {PARENT}` first"):
        derive_dataset(get_task(f"{PARENT}+act0.1"), get_task(PARENT), tmp_path)


def test_evaluation_noise_is_seeded_per_episode(parent_root):
    task = get_task(PARENT)
    data = load_dataset(task, parent_root)
    normalization = compute_normalization(data.trajectories, data.action_low, data.action_high)
    torch.manual_seed(0)
    model = BC(BCConfig(hidden_dim=16), Dims(4, 1, task.max_episode_steps))

    def returns(noise: float, parallel=None) -> list[float]:
        settings = EvalSettings(3, 100, parallel=parallel, obs_noise=noise)
        return rollout(model, task, normalization, [None], settings, (0.0, 200.0))[0]["returns"]

    noisy = returns(0.5)
    assert noisy == returns(0.5) == returns(0.5, parallel=1)  # seeded per episode, whatever the batching
    assert noisy != returns(0.0)


def test_one_noisy_level_runs_end_to_end_through_snakemake(parent_root, tmp_path):
    """smoke-noise: the clean parent (made above) -> noisy_dataset -> train BC -> evaluate under eval noise -> tables."""
    root = tmp_path / "tree"
    (root / "data").mkdir(parents=True)
    subprocess.run(["cp", "-r", str(parent_root / PARENT), str(root / "data" / PARENT)], check=True)
    command = ["snakemake", "--cores", "1", "--config", "profile=smoke-noise", f"root={root}"]
    # the parent was made here, not by its rule: mark it up to date, as docs/STUDIES.md does for a copied dataset
    subprocess.run([*command, "--touch", str(root / "data" / PARENT / "dataset.json")], cwd=REPO, check=True,
                   capture_output=True)
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    noisy = f"{PARENT}+obs0.2"
    metrics = read_json(root / "results" / "runs" / noisy / "bc" / "seed0" / "metrics.json")
    assert metrics["dataset"]["sha256"] == read_json(root / "data" / noisy / "dataset.json")["sha256"]
    assert metrics["protocol"]["obs_noise"] == 0.1
    tables = (root / "results" / "tables.md").read_text()
    assert noisy in tables and "[Robustness to noise](robustness.md)" in tables
    assert "dataset obs" in (root / "results" / "robustness.md").read_text()
    again = subprocess.run(["snakemake", "-n", "--quiet", "rules", "--config", "profile=smoke-noise", f"root={root}"],
                           cwd=REPO, capture_output=True, text=True, check=True)
    assert "Nothing to be done" in again.stdout + again.stderr


def test_evaluation_noise_is_in_the_training_stamp_as_the_evaluation_points_see_it():
    from sdmb.pipeline.config import get_profile, load_params
    from sdmb.pipeline.jobs import Graph
    from sdmb.core.layout import Paths
    from sdmb.pipeline.stages import plan

    params = load_params(REPO / "params.yaml")

    def stamps(name):
        profile = get_profile(params, name)
        paths = Paths.for_profile(params, profile.name)
        return Graph(params, profile, paths, plan(profile, paths)).stamps()

    noisy = stamps("noise-eval0.2")
    assert noisy["train-pssa"]["profiles.noise-eval0.2.evaluation.obs_noise"] == 0.2
    assert noisy["evaluate"]["profiles.noise-eval0.2.evaluation"]["obs_noise"] == 0.2
    assert not any("obs_noise" in key for key in stamps("quick")["train-pssa"])  # clean profiles' stamps are unchanged


def test_the_noise_profile_plans_the_parent_once_and_each_noisy_dataset_from_it():
    from sdmb.pipeline.config import get_profile, load_params
    from sdmb.pipeline.dvc_stages import dvc_stages
    from sdmb.core.layout import Paths
    from sdmb.pipeline.stages import plan

    params = load_params(REPO / "params.yaml")
    profile = get_profile(params, "noise")
    paths = Paths.for_profile(params, profile.name)
    planned = plan(profile, paths)
    assert planned.dataset_tasks[0] == "hopper-medium" and len(planned.noisy_tasks) == 4
    assert planned.generated_tasks == ["hopper-medium"] and len(planned.runs) == 5 * 5 * 3
    stages = dvc_stages(params, profile, paths)["stages"]
    noisy = stages["dataset-hopper-medium_obs0_2"]
    assert noisy["cmd"].endswith("dataset hopper-medium+obs0.2")
    assert f"{paths.data}/hopper-medium" in noisy["deps"] and noisy["outs"] == [f"{paths.data}/hopper-medium+obs0.2"]


def _write_run(results, profile: str, task: str, method: str, seed: int, score: float, noise: float = 0.0) -> None:
    import json

    metrics = {"task": task, "method": method, "seed": seed, "profile": profile, "evaluations": [],
               "last": {"normalized_mean": score}, "best": {"normalized_mean": score},
               "protocol": {"targets": [None], "obs_noise": noise}, "train": {"log": []},
               "config": {"model": {"hidden_dim": 256, "n_hidden": 2}, "train": {"steps": 4000, "batch_size": 256}}}
    folder = results / "runs" / task / method / f"seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "metrics.json").write_text(json.dumps(metrics))


def test_one_robustness_report_reads_several_profiles_trees(tmp_path):
    from sdmb.reports.sensitivity import robustness_across

    trees = []
    for profile, task, noise, score in (("noise", "hopper-medium", 0.0, 50.0), ("noise", "hopper-medium+obs0.2", 0.0, 40.0),
                                        ("noise-eval0.2", "hopper-medium", 0.2, 30.0)):
        tree = Paths(tmp_path / profile)
        trees.append(tree)
        for seed in (0, 1):
            _write_run(tree.results, profile, task, "bc", seed, score + seed, noise)
    robustness_across(list(dict.fromkeys(trees)), tmp_path / "all")  # two tasks share the noise tree
    text = (tmp_path / "all" / "robustness.md").read_text()
    assert "## dataset obs" in text and "## evaluation obs" in text
    assert "| bc | 50.5 [" in text and "| 40.5 [" in text and "| 30.5 [" in text
    assert (tmp_path / "all" / "figures" / "robustness-dataset-obs.png").exists()


def test_the_robustness_findings_say_which_method_falls_and_whether_sdmb_falls_less(tmp_path):
    from sdmb.reports.sensitivity import robustness_across

    tree = Paths(tmp_path / "noise")
    for seed, jitter in enumerate((-1.0, 0.0, 1.0)):
        for task, pssa, sdmb in (("hopper-medium", 60.0, 20.0), ("hopper-medium+obs0.5", 30.0, 18.0)):
            _write_run(tree.results, "noise", task, "pssa", seed, pssa + jitter)
            _write_run(tree.results, "noise", task, "sdmb", seed, sdmb + jitter)
    robustness_across([tree], tmp_path / "all")
    text = (tmp_path / "all" / "robustness.md").read_text()
    assert "### What the numbers say: dataset obs noise" in text
    assert "**pssa**: clean 60.0 [" in text and "0.5: -30.0 (-50%); falls at 0.5." in text
    assert "**sdmb**: clean 20.0 [" in text and "0.5: -2.0 (-10%); no level is apart from clean." in text
    assert "sdmb loses less than pssa in points at 0.5 and keeps a larger fraction of its clean score at 0.5" in text
    assert "below at 0.5" in text and "starts far below pssa on the clean task" in text
    assert "At the strongest level, 0.5, sdmb keeps 90% of its clean score and pssa 50%." in text


def test_a_published_noise_study_merges_the_evaluation_noise_profiles_into_one_report(tmp_path):
    import json

    from sdmb.core.errors import UserError
    from sdmb.core.layout import Paths
    from sdmb.reports.published import publish_study
    from sdmb.reports.sensitivity import robustness_across

    noise, evaluation, frozen = Paths(tmp_path / "noise"), Paths(tmp_path / "noise-eval0.2"), Paths(tmp_path / "frozen")
    for seed in (0, 1):
        _write_run(noise.results, "noise", "hopper-medium", "bc", seed, 50.0 + seed)
        _write_run(noise.results, "noise", "hopper-medium+obs0.2", "bc", seed, 40.0 + seed)
    robustness_across([noise], noise.results)  # what the noise profile's tables stage writes
    assert "## evaluation obs" not in (noise.results / "robustness.md").read_text()
    with pytest.raises(UserError, match="has no runs"):
        publish_study(noise, "noise", frozen, {"noise-eval0.2": evaluation})
    for seed in (0, 1):
        _write_run(evaluation.results, "noise-eval0.2", "hopper-medium", "bc", seed, 30.0 + seed, noise=0.2)
    publish_study(noise, "noise", frozen, {"noise-eval0.2": evaluation})
    dest = frozen.study_dir("noise")
    text = (dest / "robustness.md").read_text()
    assert "## dataset obs" in text and "## evaluation obs" in text and "| 30.5 [" in text
    assert (dest / "figures" / "robustness-evaluation-obs.png").exists()
    assert json.loads((dest / "source.json").read_text())["merged"] == {"noise-eval0.2": evaluation.root.as_posix()}
