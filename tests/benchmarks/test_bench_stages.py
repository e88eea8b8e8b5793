"""The stages users wait for: a training step of every method (quick and reference sizes),
evaluation throughput (episodes stepped together against one at a time), trajectory-batch
sampling, dataset loading and Snakemake's planning of the default profile.

    pytest tests/benchmarks --benchmark-enable --benchmark-group-by=group

Skipped in a plain `pytest` (tests/benchmarks/conftest.py). Sizes: `quick` is params.yaml's
quick profile (width 64, 2 layers, K 10; BC 256-256), `reference` the methods' reference sizes;
batch 64 (BC 256), Hopper's dimensions (11, 3), one torch thread (tests/conftest.py).
"""

from __future__ import annotations

import dataclasses
import resource
import shutil
import subprocess
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from sdmb.data.datasets import load_dataset, minari_root, record_dataset, task_dir
from sdmb.data.tasks import get_task
from sdmb.models.methods import Dims, build_config, get_method
from sdmb.pipeline.config import get_profile, load_params, run_settings
from sdmb.running.evaluation import EvalSettings, rollout
from sdmb.running.runtime import bf16_supported
from sdmb.running.training import TrainConfig, make_optimizer
from sdmb.running.trajectories import Normalization, TrajectorySampler

ROOT = Path(__file__).resolve().parents[2]
DIMS = Dims(state_dim=11, action_dim=3, max_episode_steps=1000)
METHODS = ["bc", "dt", "pssa", "sdmb", "sdmb-noentropy"]


def model_params(method: str, size: str) -> dict:
    """The method's model settings in the quick profile or at the reference size (the paper profile)."""
    params = load_params(ROOT / "params.yaml")
    return run_settings(params, get_profile(params, "quick" if size == "quick" else "paper"), method)["model"]


def build(method: str, size: str, dims: Dims = DIMS):
    spec = get_method(method)
    torch.manual_seed(0)
    return spec.build(build_config(spec, model_params(method, size)), dims)


def random_trajectories(n_steps: int, seed: int = 0, dims: Dims = DIMS) -> list[dict]:
    rng = np.random.default_rng(seed)
    trajectories, total = [], 0
    while total < n_steps:
        n = int(rng.integers(20, 400))
        trajectories.append({
            "observations": rng.normal(size=(n, dims.state_dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (n, dims.action_dim)).astype(np.float32),
            "rewards": rng.uniform(0, 3, n).astype(np.float32),
        })
        total += n
    return trajectories


def unit_normalization(dims: Dims = DIMS) -> Normalization:
    s, a = dims.state_dim, dims.action_dim
    return Normalization(np.zeros(s, np.float32), np.ones(s, np.float32), -np.ones(a, np.float32), np.ones(a, np.float32))


def sampler_for(context_length: int, n_steps: int = 20_000) -> TrajectorySampler:
    return TrajectorySampler(random_trajectories(n_steps), unit_normalization(), context_length, 1000.0, 1000)


# ------------------------------------------------------------------------------- training steps


@pytest.mark.parametrize("size", ["quick", "reference"])
@pytest.mark.parametrize("method", METHODS)
def test_bench_training_step(benchmark, method, size):
    """sample + loss + backward + clip + AdamW, as `sdmb.running.training.train` does, past PTNorm's warm-up (fp32)."""
    _bench_training_step(benchmark, method, size, bf16=False)


@pytest.mark.parametrize("size", ["quick", "reference"])
@pytest.mark.parametrize("method", ["dt", "pssa", "sdmb", "sdmb-noentropy"])
def test_bench_training_step_bf16(benchmark, method, size):
    """The same step under bf16 autocast: what `train.bf16: auto` picks where bf16 is native."""
    if not bf16_supported("cpu"):
        pytest.skip("this CPU has no native bf16 (AVX512-BF16 / AMX): `train.bf16: auto` stays fp32 here")
    _bench_training_step(benchmark, method, size, bf16=True)


def _bench_training_step(benchmark, method: str, size: str, bf16: bool) -> None:
    model = build(method, size).train()
    config = TrainConfig(steps=1000, batch_size=256 if method == "bc" else 64)
    optimizer = make_optimizer(model, config)
    sampler, generator = sampler_for(model.context_length), torch.Generator().manual_seed(0)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)

    def step() -> dict:
        with autocast:
            loss, terms = model.loss(sampler.sample(config.batch_size, generator), progress=0.5)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        return terms

    benchmark.group = f"training step ({size} size{', bf16' if bf16 else ''})"
    benchmark.extra_info["threads"] = torch.get_num_threads()
    rounds = 20 if size == "quick" else 3
    terms = benchmark.pedantic(step, rounds=rounds, iterations=1, warmup_rounds=2)
    assert all(np.isfinite(v) for v in terms.values())


@pytest.mark.parametrize("method", ["dt", "pssa"])
def test_bench_inference_quick(benchmark, method):
    """One batched `act` call on 10 contexts at the quick size (the evaluator's call per step)."""
    model = build(method, "quick").eval()
    batch = sampler_for(model.context_length).sample(10, torch.Generator().manual_seed(0))
    args = (batch.states, batch.actions, batch.returns_to_go, batch.timesteps, batch.mask)
    benchmark.group = "inference (act, N = 10 contexts, quick size)"
    actions = benchmark.pedantic(lambda: model.act(*args), rounds=50, iterations=1, warmup_rounds=3)
    assert actions.shape == (10, DIMS.action_dim)


# ---------------------------------------------------------------------------------- evaluation

EVAL_STEPS = 100  # HalfCheetah never terminates: every episode is exactly this long


@pytest.mark.parametrize("parallel", [None, 1], ids=["10-at-once", "one-at-a-time"])
def test_bench_evaluation_throughput(benchmark, parallel):
    """10 PSSA episodes (quick size) at one target; extra_info['env_steps_per_s'] is the figure."""
    task = dataclasses.replace(get_task("halfcheetah-medium"), max_episode_steps=EVAL_STEPS)
    dims = Dims(17, 6, EVAL_STEPS)
    model = build("pssa", "quick", dims)
    settings = EvalSettings(episodes=10, seed=0, parallel=parallel)

    def evaluate() -> list[dict]:
        return rollout(model, task, unit_normalization(dims), [6000.0], settings, (0.0, 1.0), firing_rates={})

    benchmark.group = "evaluation: 10 PSSA episodes of 100 steps (quick size)"
    results = benchmark.pedantic(evaluate, rounds=2, iterations=1, warmup_rounds=0)
    steps = sum(results[0]["lengths"])
    assert steps == 10 * EVAL_STEPS
    benchmark.extra_info["env_steps_per_s"] = steps / benchmark.stats.stats.mean


# ------------------------------------------------------------------------------------ the data


@pytest.mark.parametrize("context_length", [10, 20])
def test_bench_trajectory_sampling(benchmark, context_length):
    """One batch of 64 K-step windows from 100k transitions (the trainer's per-step sampling)."""
    sampler = sampler_for(context_length, n_steps=100_000)
    generator = torch.Generator().manual_seed(0)
    benchmark.group = "trajectory-batch sampling (batch 64)"
    batch = benchmark.pedantic(lambda: sampler.sample(64, generator), rounds=200, iterations=1, warmup_rounds=5)
    assert batch.states.shape == (64, context_length, DIMS.state_dim)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    """A real Minari dataset of 30 random InvertedPendulum episodes (up to 100 steps) with dataset.json."""
    import minari

    task = get_task("pendulum-medium")
    data_root = tmp_path_factory.mktemp("data")
    folder = task_dir(task, data_root)
    dataset_id = "sdmb/pendulum/bench-v0"
    with minari_root(folder):
        env = minari.DataCollector(gym.make("InvertedPendulum-v5", max_episode_steps=100))
        env.action_space.seed(0)
        for episode in range(30):
            env.reset(seed=episode)
            done = False
            while not done:
                _, _, terminated, truncated, _ = env.step(env.action_space.sample() * 0.1)
                done = terminated or truncated
        with pytest.warns(UserWarning):  # Minari asks for author, e-mail, permalink...
            env.create_dataset(dataset_id=dataset_id, algorithm_name="random")
        env.close()
    record_dataset(task, folder, [dataset_id], "local", reference=(0.0, 100.0))
    return data_root


def test_bench_dataset_loading(benchmark, small_dataset):
    benchmark.group = "dataset loading (Minari, 30 episodes)"
    data = benchmark.pedantic(lambda: load_dataset("pendulum-medium", small_dataset), rounds=5, iterations=1)
    assert len(data.trajectories) == 30


# ------------------------------------------------------------------------------------ pipeline


def children_cpu_time() -> float:
    """CPU seconds of this process's finished children: the timer for a benchmark that runs a subprocess
    (the suite's `time.process_time` sees none of a child's work: the baselines before 0003 record 0.0)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


@pytest.mark.benchmark(timer=children_cpu_time)  # pedantic rounds only: a constant timer never calibrates
def test_bench_snakemake_dry_run(benchmark, tmp_path):
    """`snakemake -n` of the default profile: parsing, the DAG and the up-to-date checks it repeats on every call.

    Run in a copy of the project, because planning writes the settings stamps under results/.
    Timed by the child's CPU time; `extra_info['wall_s']` has the wall time, which a Slurm client
    with no controller to answer adds ~9 s to (docs/CLUSTER.md).
    """
    if shutil.which("snakemake") is None:
        pytest.skip("snakemake is not installed")
    project = tmp_path / "project"
    shutil.copytree(ROOT, project, ignore=shutil.ignore_patterns(".git", ".snakemake", ".benchmarks", "out", "__pycache__"))
    command = ["snakemake", "-n", "--quiet", "--cores", "2"]

    walls = []

    def dry_run() -> subprocess.CompletedProcess:
        started = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True, cwd=project)
        walls.append(time.perf_counter() - started)
        return done

    benchmark.group = "snakemake -n (default profile)"
    done = benchmark.pedantic(dry_run, rounds=2, iterations=1)
    benchmark.extra_info["wall_s"] = min(walls)
    assert done.returncode == 0, done.stderr[-2000:]
