"""What each pipeline job asks a scheduler for: threads, memory, wall time and a GPU.

Derived from a profile's settings and step times measured with `tools/gpu-check` on the
developers' 2-core machine (one torch thread, other work running beside it: treat as scale).
A training step's cost grows with its *work*, parameters x batch x context x time steps; each
method's seconds per step is a straight line in that work through its two measured points (the
smoke and the reference sizes), so a profile with other sizes is interpolated, not guessed.

GPU time is not measured yet (no GPU was available): a GPU step is assumed to take the CPU
time divided by GPU_SPEEDUP, but never less than GPU_STEP_FLOOR_S (kernel launches dominate
small models). Run `python tools/gpu-check` on the cluster's GPU and replace both.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass

from sdmb.data.tasks import get_task
from sdmb.models.methods import Dims, MethodSpec, PolicyModel, build_config, get_method
from sdmb.pipeline.config import generation_settings, run_settings

# Each method's spec holds its seconds per training step (fp32, CPU, one torch thread) at the
# smoke, quick and reference (paper) sizes, as (work, seconds) (`MethodSpec.step_seconds`).
# Smoke and reference: `tools/gpu-check --threads 1`; quick: quick's committed runs' wall time /
# 4000 steps (out/quick/results/runs/hopper-medium/*/seed0, which include their 3 evaluation points).
# Work = parameters (Hopper's dimensions) x batch x context length x time steps.
WORK_DIMS = Dims(state_dim=11, action_dim=3, max_episode_steps=1000)

GPU_SPEEDUP = 20.0  # ASSUMED, one GPU against one CPU thread; measure with tools/gpu-check
GPU_STEP_FLOOR_S = 0.02  # ASSUMED per-step floor on a GPU (launch-bound small models)
GPU_WORTH_IT_H = 1.0  # ask for a GPU when a job would take longer than this on one CPU thread

ENV_STEP_S = 0.0005  # one environment step, worst case (Adroit ~2k steps/s, MuJoCo ~5k)
SAFETY = 2.0  # runtime requested = estimate x SAFETY + STARTUP_MIN (noisy measurements, slow nodes)
STARTUP_MIN = 5
# Peak resident memory, measured with Snakemake's benchmark files and /usr/bin/time -v:
BASE_MB = 1_500  # python + torch + mujoco + minari + a reference-size model training (measured 1.36 GB; smoke 0.35-0.52 GB)
BYTES_PER_TRANSITION = 1_200  # a loaded dataset (~100 float32 per transition, ~3 copies while loading)
D4RL_TRANSITIONS = 2_000_000  # the largest published dataset a task may load (medium-expert)
REPORT_MB = 4_000


@dataclass(frozen=True)
class JobResources:
    """One job's request; `as_snakemake()` is what a rule's `resources:` takes."""

    threads: int
    mem_mb: int
    runtime_min: int
    gpu: int = 0

    def as_snakemake(self) -> dict:
        resources = {"mem_mb": self.mem_mb, "runtime": self.runtime_min}
        return {**resources, "gpu": self.gpu} if self.gpu else resources


@functools.lru_cache(maxsize=None)
def _work_model(method: str, model_json: str) -> PolicyModel:
    """The method's model at WORK_DIMS, built once per size."""
    spec = get_method(method)
    return spec.build(build_config(spec, json.loads(model_json)), WORK_DIMS)


def _model(method: str, settings: dict) -> PolicyModel:
    return _work_model(method, json.dumps(settings["model"], sort_keys=True))


def training_work(method: str, settings: dict) -> float:
    """Parameters x batch x context x time steps: what a training step's cost grows with."""
    model = settings["model"]
    parameters = sum(p.numel() for p in _model(method, settings).parameters())
    context = _context_length(method, model)
    return parameters * int(settings["train"].get("batch_size", 64)) * context * int(model.get("time_steps", 1))


def _context_length(method: str, model: dict) -> int:
    spec = get_method(method)
    return int(getattr(build_config(spec, model), "context_length", 1))


def cpu_step_seconds(method: str, settings: dict) -> float:
    """Seconds per training step on one CPU thread: piecewise power law through the measured points.

    Small models are overhead-bound and large ones matmul-bound, so time is close to a straight
    line in log(work) vs log(seconds) between neighbouring sizes, not in work itself.
    """
    points = sorted(_measured_like(method).step_seconds)
    work = training_work(method, settings)
    if points[-1][0] <= points[0][0] * 1.01:  # one size measured (BC): its mean
        return sum(t for _, t in points) / len(points)
    below = [p for p in points if p[0] <= work]
    above = [p for p in points if p[0] > work]
    (w0, t0), (w1, t1) = (points[0], points[1]) if not below else (points[-2], points[-1]) if not above \
        else (below[-1], above[0])
    exponent = math.log(t1 / t0) / math.log(w1 / w0)
    return t0 * (work / w0) ** exponent


def _measured_like(method: str) -> MethodSpec:
    """The measured method whose cost curve stands for `method`, scaled by its own work.

    A variant (sdmb@beta=0.1) costs what its base costs at its sizes; an unmeasured method costs as
    its spec's `costs_as` says, else (a plugin, never measured here) as the built-in of its kind
    (spiking: PSSA, else DT).
    """
    spec = get_method(method)
    if spec.step_seconds:
        return spec
    return get_method(spec.costs_as or ("pssa" if spec.spiking else "dt"))


def gpu_step_seconds(method: str, settings: dict) -> float:
    return max(GPU_STEP_FLOOR_S, cpu_step_seconds(method, settings) / GPU_SPEEDUP)


def rollout_seconds(method: str, settings: dict, task_name: str, episodes: int) -> float:
    """One evaluation point: every target's episodes in one batch, one policy call per step."""
    task = get_task(task_name)
    uses_targets = _model(method, settings).uses_returns
    batch = episodes * (len(task.targets) if uses_targets else 1)
    forward = cpu_step_seconds(method, settings) / 3 * batch / int(settings["train"].get("batch_size", 64))
    return task.max_episode_steps * (forward + batch * ENV_STEP_S)


def _runtime_min(seconds: float) -> int:
    return STARTUP_MIN + math.ceil(seconds * SAFETY / 60)


def _dataset_mb(task_name: str, generation: dict | None) -> int:
    task = get_task(task_name)
    if generation is not None and task.generatable:
        transitions = int(generation.get("dataset_steps", D4RL_TRANSITIONS))
        transitions *= 2 if task.quality == "medium-expert" else 1
    else:
        transitions = D4RL_TRANSITIONS
    return math.ceil(transitions * BYTES_PER_TRANSITION / 2**20)


def _memory(task_name: str, generation: dict | None) -> int:
    return 512 * math.ceil((BASE_MB + _dataset_mb(task_name, generation)) / 512)


def train_resources(method: str, settings: dict, task_name: str, generation: dict | None = None) -> JobResources:
    """Training plus its evaluation points; on a GPU when a CPU thread would take over GPU_WORTH_IT_H.

    `generation` is the task's behaviour-generation settings when its data is made locally
    (its dataset size bounds the memory), None when it is a published dataset.
    """
    train = settings["train"]
    steps, eval_every = int(train["steps"]), int(train.get("eval_every", train["steps"]))
    evaluation = (max(0, math.ceil(steps / eval_every) - 1)
                  * rollout_seconds(method, settings, task_name, int(train.get("eval_episodes", 10))))
    cpu_s = steps * cpu_step_seconds(method, settings) + evaluation
    memory = _memory(task_name, generation)
    if cpu_s / 3600 <= GPU_WORTH_IT_H:
        return JobResources(threads=1, mem_mb=memory, runtime_min=_runtime_min(cpu_s))
    gpu_s = steps * gpu_step_seconds(method, settings) + evaluation
    return JobResources(threads=2, mem_mb=memory, runtime_min=_runtime_min(gpu_s), gpu=1)


def evaluate_resources(method: str, settings: dict, task_name: str) -> JobResources:
    """The final evaluation (and, alike, the energy count): rollouts, on the CPU."""
    seconds = rollout_seconds(method, settings, task_name, int(settings["evaluation"]["episodes"]))
    return JobResources(threads=1, mem_mb=512 * math.ceil(BASE_MB * 1.5 / 512), runtime_min=_runtime_min(seconds))


def dataset_resources(task_name: str, generation: dict | None) -> JobResources:
    """Generating from behaviour policies (~3k environment steps/s) or a published download."""
    if generation is not None and get_task(task_name).generatable:
        seconds = int(generation.get("dataset_steps", D4RL_TRANSITIONS)) * 2 * ENV_STEP_S
    else:
        seconds = 1800.0  # a download of up to a few GB
    return JobResources(threads=1, mem_mb=_memory(task_name, generation), runtime_min=_runtime_min(seconds))


# Behaviour-policy environment steps per second with updates and calibration, one thread (DESIGN.md costs).
# PPO measured on an AVX2 EPYC core: hopper ~500/s (SB3's 10 epochs of batch 64), walker2d ~275/s (rl-zoo's 20
# epochs of batch 32: 3627 s of CPU for 1M); the slower one, so that a cluster job is not killed at its limit.
BEHAVIOUR_STEPS_PER_S = {"sac": 55.0, "ppo": 250.0}


def behaviour_resources(generation: dict) -> JobResources:
    rate = BEHAVIOUR_STEPS_PER_S.get(generation.get("algorithm", "sac"), min(BEHAVIOUR_STEPS_PER_S.values()))
    seconds = int(generation.get("total_timesteps", 1_000_000)) / rate
    return JobResources(threads=1, mem_mb=2_048, runtime_min=_runtime_min(seconds))


def report_resources(runs: int, bootstrap_reps: int) -> JobResources:
    """Tables and appendix: bootstrap confidence intervals over every run (~1 s per 10^5 run-resamples)."""
    seconds = runs * bootstrap_reps / 1e5
    return JobResources(threads=1, mem_mb=REPORT_MB, runtime_min=_runtime_min(seconds))


class ProfileResources:
    """Every rule's request under one profile: what the Snakefile's `threads:` / `resources:` call."""

    def __init__(self, params: dict, profile, generated_tasks: list[str]):
        self._settings = {m: run_settings(params, profile, m) for m in profile.methods}
        self._generation = {t: generation_settings(params, profile, get_task(t).domain) for t in generated_tasks}
        self._domains = {get_task(t).domain: self._generation[t] for t in generated_tasks}
        self._report = report_resources(len(profile.tasks) * len(profile.methods) * len(profile.seeds),
                                        profile.settings.bootstrap_reps)

    @functools.lru_cache(maxsize=None)
    def train(self, task: str, method: str) -> JobResources:
        return train_resources(method, self._settings[method], task, self._generation.get(task))

    @functools.lru_cache(maxsize=None)
    def evaluate(self, task: str, method: str) -> JobResources:
        return evaluate_resources(method, self._settings[method], task)

    def dataset(self, task: str) -> JobResources:
        return dataset_resources(task, self._generation.get(task))

    def behaviour(self, domain: str) -> JobResources:
        return behaviour_resources(self._domains[domain])

    def report(self) -> JobResources:
        return self._report

    def check(self) -> JobResources:
        """The availability check: a few file lookups and one TCP connection."""
        return JobResources(threads=1, mem_mb=1_024, runtime_min=STARTUP_MIN)
