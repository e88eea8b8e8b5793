"""Behaviour policies and D4RL-protocol dataset generation, with stable-baselines3 and Minari.

D4RL made its MuJoCo datasets from one SAC run per environment: medium = a policy at about a
third of expert return, medium-replay = everything the learner collected up to that point,
expert = the best policy; medium-expert = medium + expert. This module does the same: one
training run per domain (`train_behaviour`, a frozen artefact in `behaviour/<domain>/`), then
stochastic rollouts of the saved policies recorded with Minari's DataCollector
(`generate_task_datasets`), so generated data load through the same `minari.load_dataset`.

Calibration: the medium snapshot is chosen so that the data it collects match D4RL's medium
dataset (its mean return, in the task registry), judged by stochastic rollouts, as the data
are collected, on enough episodes that the choice is not a lucky draw (`_Checkpoints`).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import importlib.metadata
import json
import shutil
import time
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import gymnasium as gym
import minari
import numpy as np
import torch
from minari import DataCollector
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.type_aliases import TrainFrequencyUnit
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from tqdm.auto import tqdm

from sdmb.core.errors import UserError
from sdmb.core.integrity import Record, file_hash, held_by_git, note_made, note_made_hash, restore_hint, verify_artifact
from sdmb.core.io import atomic_path, hashes_of, read_json, write_json
from sdmb.core.layout import BEHAVIOUR_RECORD
from sdmb.core.schema import Bool, Count, NonNegative, NonNegativeInt, Number, Text
from sdmb.data.datasets import minari_root
from sdmb.data.envs import make_env
from sdmb.data.observation_scaling import ObservationScaler, scaling_file
from sdmb.data.policy_zip import load_policy
from sdmb.data.tasks import D4RL_DATASETS, D4RL_REFERENCE, TASKS, Task

ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "ppo": PPO}

# Which behaviour datasets make up each generatable quality, in order (medium-expert = medium + expert).
QUALITY_PARTS = {
    "medium": ("medium",),
    "expert": ("expert",),
    "medium-expert": ("medium", "expert"),
    "medium-replay": ("medium-replay",),
}


LATER_KNOBS = {"stop_at_medium": False, "calibration_max_episodes": 0, "normalize": False}  # GenerationConfig fields newer than the frozen records, with their defaults


@dataclass(frozen=True)
class GenerationConfig:
    """Every knob of behaviour training and dataset generation; the defaults follow D4RL.

    D4RL: SAC, 1M training steps, 1M-step medium and expert datasets. PPO is ~20x faster per
    environment step on a CPU (Hopper-v5, one thread: ~1.3k vs ~60 steps/s) and is the
    documented choice for the CPU profiles (see SMOKE below and params.yaml).
    """

    algorithm: Text = "sac"  # "sac" (D4RL's protocol) or "ppo" (faster on CPU)
    total_timesteps: Count = 1_000_000  # the behaviour learner's budget of environment steps
    eval_every: Count = 10_000  # environment steps between evaluations (checkpoints)
    eval_episodes: Count = 10  # episodes per evaluation, the same seeds every time
    deterministic_eval: Bool = False  # False: judge the policy as it is rolled out (stochastically)
    medium_return: Number | None = None  # the medium data's target return; None: D4RL's medium dataset mean
    medium_fraction: NonNegative = 1 / 3  # where D4RL has no medium dataset: this fraction of the expert return
    calibration_episodes: Count = 50  # fresh stochastic episodes that measure a medium candidate
    calibration_window: NonNegative = 0.25  # a checkpoint within this fraction below the target is measured
    calibration_tolerance: NonNegative = 0.05  # the first measured checkpoint within this fraction of the target is medium
    # More rounds of calibration_episodes fresh episodes, up to this many in all, until the mean's 95% interval lies
    # inside or outside the tolerance band (0: one round). 50 episodes of a policy whose returns spread by ~900
    # (hopper at medium) put the mean only within +-250 of the truth: the data then miss the target by 10%.
    calibration_max_episodes: NonNegativeInt = 0
    expert_return: Number | None = None  # expert target where D4RL has none (the smoke domain)
    dataset_steps: Count = 1_000_000  # steps per medium / expert dataset (D4RL: 1M)
    random_episodes: Count = 100  # episodes of the random policy for the reference minimum (Minari's default)
    seed: NonNegativeInt = 0
    torch_threads: Count = 1  # SB3's small MLPs run fastest on one thread; leaves the other cores free
    hyperparameters: dict[str, Any] = field(default_factory=dict)  # passed to the SB3 constructor
    # Stop the learner once medium is settled: for profiles whose tasks need no expert data (medium and
    # medium-replay only). The first steps are the same either way; "expert" is then the best checkpoint so far.
    stop_at_medium: Bool = False
    # rl-zoo's `normalize: true`, which all its tuned MuJoCo PPO settings use: SB3's VecNormalize scales the
    # learner's observations and rewards by running statistics. Each checkpoint's observation statistics are saved
    # beside its policy as plain JSON (sdmb.data.observation_scaling) and applied whenever that policy acts.
    normalize: Bool = False

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise UserError(f"unknown behaviour algorithm '{self.algorithm}': choose one of {', '.join(ALGORITHMS)}.")
        positive = ("total_timesteps", "eval_every", "eval_episodes", "calibration_episodes", "dataset_steps",
                    "random_episodes", "torch_threads")
        for name in positive:
            if getattr(self, name) < 1:
                raise UserError(f"generation.{name} must be a positive integer, not {getattr(self, name)}.")
        if not 0 < self.medium_fraction <= 1:
            raise UserError(f"generation.medium_fraction must be in (0, 1], not {self.medium_fraction}.")
        if not 0 <= self.calibration_window < 1:
            raise UserError(f"generation.calibration_window must be in [0, 1), not {self.calibration_window}.")
        if not 0 <= self.calibration_tolerance < 1:
            raise UserError(f"generation.calibration_tolerance must be in [0, 1), not {self.calibration_tolerance}.")
        if 0 < self.calibration_max_episodes < self.calibration_episodes:
            raise UserError(f"generation.calibration_max_episodes ({self.calibration_max_episodes}) is below one round of "
                            f"calibration_episodes ({self.calibration_episodes}): raise it, or set 0 for one round.")

    def as_dict(self) -> dict[str, Any]:
        """The settings as they read back from JSON, so that stored and requested settings compare equal.

        A knob added after records were frozen appears only when set away from its default, so the
        records made before it (which lack it) still match the settings that made them.
        """
        settings = json.loads(json.dumps(dataclasses.asdict(self)))
        return {k: v for k, v in settings.items() if not (k in LATER_KNOBS and v == LATER_KNOBS[k])}

    def training_dict(self) -> dict[str, Any]:
        """The knobs that shape the training run (the rollout size does not)."""
        return {k: v for k, v in self.as_dict().items() if k != "dataset_steps"}


# The smoke domain (InvertedPendulum-v5, 200-step episodes, return <= 200): PPO reaches the
# medium threshold (67) after ~12k steps and 200 after ~30k, ~1.8k steps/s on one thread.
SMOKE = GenerationConfig(
    algorithm="ppo",
    total_timesteps=30_000,
    eval_every=2_000,
    eval_episodes=5,
    calibration_episodes=10,
    calibration_tolerance=0.25,  # InvertedPendulum's return jumps by tens between checkpoints
    expert_return=200.0,
    dataset_steps=10_000,
    random_episodes=20,
)


def generated_id(domain: str, part: str) -> str:
    """Minari id of a dataset made here; the `sdmb/` namespace keeps it apart from Minari's own."""
    return f"sdmb/{domain}/{part}-v0"


def expert_target(domain: str, generation: GenerationConfig) -> float:
    """The expert return: D4RL's, else the configured one (medium's target is a fraction of it where D4RL has none)."""
    if domain in D4RL_REFERENCE:
        return D4RL_REFERENCE[domain][1]
    if generation.expert_return is None:
        raise UserError(f"domain '{domain}' has no D4RL expert return: set generation.expert_return for it in params.yaml.")
    return float(generation.expert_return)


def medium_target(domain: str, generation: GenerationConfig) -> float:
    """The mean return the medium data should have: set, else D4RL's medium dataset's, else a fraction of expert."""
    if generation.medium_return is not None:
        return float(generation.medium_return)
    if (domain, "medium") in D4RL_DATASETS:
        return D4RL_DATASETS[domain, "medium"].return_mean
    return expert_target(domain, generation) * generation.medium_fraction


def train_behaviour(domain: str, behaviour_root: Path, generation: GenerationConfig) -> dict[str, Any]:
    """Train the domain's behaviour learner once; return its record (training.json).

    Writes `behaviour_root/<domain>/`: medium.zip, expert.zip, the medium-replay Minari
    dataset under minari/, and training.json (the return curve and both checkpoints). The
    folder appears only when complete, so an existing one is reused as it is.
    """
    home = Path(behaviour_root) / domain
    if (home / BEHAVIOUR_RECORD).exists():
        held_by_git(home / BEHAVIOUR_RECORD, file_hash(home / BEHAVIOUR_RECORD), _restore(home, domain))
        record = read_json(home / BEHAVIOUR_RECORD)
        if record["config"] != generation.training_dict():
            raise UserError(
                f"{home} was trained with other generation settings than those requested: "
                "delete it to train again, or restore the settings."
            )
        return record
    if generation.stop_at_medium and domain not in D4RL_REFERENCE:
        raise UserError(f"generation.stop_at_medium is for domains with D4RL reference returns; '{domain}' has none, "
                        "so its normalised scores need the best return of the whole run: set stop_at_medium: false for it.")
    task = _domain_task(domain)
    target = expert_target(domain, generation)
    start = time.perf_counter()
    with atomic_path(home) as tmp, _torch_threads(generation.torch_threads):
        tmp.mkdir()
        set_random_seed(generation.seed)
        random_return = float(np.mean(_random_returns(task, generation)))
        with minari_root(tmp / "minari"):
            run = _learn(task, tmp, generation, target=medium_target(domain, generation))
            reference = reference_returns(domain, random_return, run.best["return"])
            # Only now is the best return known: give the replay its reference returns.
            replay = minari.load_dataset(generated_id(domain, "medium-replay"))
            replay.storage.update_metadata(_reference_metadata(reference, generation))
        wall = time.perf_counter() - start
        record = {
            "domain": domain,
            "env_id": task.env_id,
            "max_episode_steps": task.max_episode_steps,
            "config": generation.training_dict(),
            "expert_target": target,
            "medium_target": run.target,
            "random_return": random_return,
            "reference": list(reference),
            "medium": run.medium,
            "expert": run.best,
            "replay": {"id": replay.id, "episodes": replay.total_episodes, "steps": replay.total_steps},
            "curve": run.curve,
            "steps": run.num_timesteps,
            "wall_time_s": wall,
            "steps_per_s": run.num_timesteps / wall,
            "versions": _versions(),
            "files": hashes_of(tmp)[1],  # the policies and the replay, checked before each use
        }
        write_json(tmp / BEHAVIOUR_RECORD, record)
        note_made_hash(*record["files"].values())  # receipts: made here (sdmb.core.integrity)
        note_made(tmp / BEHAVIOUR_RECORD)
    return read_json(home / BEHAVIOUR_RECORD)


def learner_steps(model: BaseAlgorithm, total_timesteps: int) -> int:
    """The environment steps SB3's learn(total_timesteps) really takes: it collects whole rollouts (PPO's n_steps,
    an off-policy learner's train_freq steps, per environment) until it has total_timesteps, so it ends on the
    first multiple of a rollout at or past them (PPO's 2048 x 15 = 30720 for 30000)."""
    if isinstance(model, OnPolicyAlgorithm):
        per_env = model.n_steps
    else:  # an off-policy learner's n_steps is its n-step return, not its rollout
        frequency = getattr(model, "train_freq", None)
        per_env = frequency.frequency if getattr(frequency, "unit", None) == TrainFrequencyUnit.STEP else 1
    rollout = per_env * model.n_envs
    return -(-total_timesteps // rollout) * rollout


def _learn(task: Task, folder: Path, generation: GenerationConfig, target: float) -> _Checkpoints:
    """Run the SB3 learner on a recorded environment; the callback keeps checkpoints and the replay."""
    recorder = _Recorder(make_env(task), seed=generation.seed)
    learner_env = DummyVecEnv([lambda: Monitor(recorder)])  # the recorder sees raw observations and rewards
    if generation.normalize:
        learner_env = VecNormalize(learner_env, gamma=generation.hyperparameters.get("gamma", 0.99))
    evaluate = _Evaluator(task, generation, generation.eval_episodes, "evaluation")
    calibrate = _Evaluator(task, generation, generation.calibration_episodes, "calibration")
    checkpoints = _Checkpoints(folder, recorder, evaluate, calibrate, target, generation, task.domain)
    try:
        algorithm = ALGORITHMS[generation.algorithm]
        # a copy: SB3's off-policy algorithms write `use_sde` into the policy_kwargs they are given, which would
        # then be recorded as requested and fail the dataset stage's check of the settings
        model = algorithm("MlpPolicy", learner_env, seed=generation.seed, device="cpu", verbose=0,
                          **copy.deepcopy(generation.hyperparameters))
        checkpoints.bar.total = learner_steps(model, generation.total_timesteps)
        model.learn(total_timesteps=generation.total_timesteps, callback=checkpoints)
        checkpoints.finish()
    finally:
        checkpoints.bar.close()
        learner_env.close()
        evaluate.env.close()
        calibrate.env.close()
    return checkpoints


def generate_task_datasets(task: Task, folder: Path, behaviour_root: Path, generation: GenerationConfig) -> dict[str, Any]:
    """Write the task's Minari datasets into `folder` from the domain's behaviour run.

    Returns the ids (in loading order), the reference returns and the generation details that
    dataset.json records. Each rollout has a fixed seed per policy, so the medium half of
    medium-expert is exactly the medium dataset, as in D4RL.
    """
    if task.quality not in QUALITY_PARTS:
        raise UserError(f"task '{task.name}' cannot be generated: its {task.quality} data come only from Minari.")
    training = train_behaviour(task.domain, behaviour_root, generation)
    home = Path(behaviour_root) / task.domain
    ids = []
    for part in QUALITY_PARTS[task.quality]:
        dataset_id = generated_id(task.domain, part)
        if part == "medium-replay":
            shutil.copytree(verified_replay(home, dataset_id, training), Path(folder) / dataset_id)
        else:
            _rollout(home, part, training, folder, generation)
        ids.append(dataset_id)
    details = {
        "algorithm": generation.algorithm,
        "total_timesteps": generation.total_timesteps,
        "dataset_steps": generation.dataset_steps,
        "random_return": training["random_return"],
        "expert_target": training["expert_target"],
        "medium_target": training["medium_target"],
        "medium": training["medium"],
        "expert": training["expert"],
        "replay": training["replay"],
        "curve": training["curve"],
        "config": generation.as_dict(),
    }
    made = {"ids": ids, "reference": tuple(training["reference"]), "generation": details}
    if "expert" in QUALITY_PARTS[task.quality]:
        made["expert_level"] = expert_level(task, folder, training, generation)
    return made


def expert_level(task: Task, folder: Path, training: dict[str, Any], generation: GenerationConfig) -> dict[str, Any]:
    """The expert half's level beside D4RL's expert data: a 2-core budget may stop short of D4RL's expert
    (HalfCheetah's 10,656), and then the tables say whose expert it is rather than pass it for D4RL's.

    `reached`: the expert rollouts' mean return is within calibration_tolerance below the target (D4RL's
    expert data mean where D4RL has one, else the domain's expert return).
    """
    with minari_root(folder):
        data = minari.load_dataset(generated_id(task.domain, "expert"))
        returns = [float(np.sum(e.rewards)) for e in data.iterate_episodes()]
    reference = tuple(training["reference"])
    d4rl = D4RL_DATASETS.get((task.domain, "expert"))
    target = d4rl.return_mean if d4rl is not None else float(training["expert_target"])
    mean = float(np.mean(returns))
    return {
        "return_mean": mean, "normalized_mean": task.normalized_score(mean, reference), "episodes": len(returns),
        "policy": {"step": training["expert"]["step"], "return": training["expert"]["return"],
                   "learner_steps": training["steps"], "algorithm": generation.algorithm},
        "target_return": target, "target_normalized": task.normalized_score(target, reference),
        "target_source": "D4RL's expert data" if d4rl is not None else "the domain's expert return",
        "reached": bool(mean >= (1.0 - generation.calibration_tolerance) * target),
    }


def reference_returns(domain: str, random_return: float, best_return: float) -> tuple[float, float]:
    """D4RL's reference returns where they exist, else this run's (random policy, best policy)."""
    if domain in D4RL_REFERENCE:
        return D4RL_REFERENCE[domain]
    return (random_return, best_return)


class _Recorder(DataCollector):
    """A DataCollector that seeds every episode from its own generator and can stop recording.

    DataCollector seeds unseeded resets from `secrets`, and SB3's vector env resets without a
    seed; drawing the seeds from a seeded generator keeps the data reproducible while each
    episode's seed is still stored in the dataset. `recording = False` passes steps through,
    so the learner goes on after its medium-replay data are written.
    """

    def __init__(self, env: gym.Env, seed: int):
        super().__init__(env)
        self._seeds = np.random.default_rng(seed)
        self.recording = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None:
            seed = int(self._seeds.integers(2**63))
        if not self.recording:
            return self.env.reset(seed=seed, options=options)
        return super().reset(seed=seed, options=options)

    def step(self, action):
        if not self.recording:
            return self.env.step(action)
        return super().step(action)

    def write(self, dataset_id: str, description: str, generation: GenerationConfig, reference: tuple[float, float] | None):
        """Write what was recorded as a Minari dataset (an unfinished episode is cut as truncated)."""
        extra = {} if reference is None else _reference_metadata(reference, generation)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"`(author_email|code_permalink)` is set to None")
            self.create_dataset(
                dataset_id=dataset_id,
                eval_env=self.env.spec,
                algorithm_name=generation.algorithm,
                author="sdmb-bench",
                description=description,
                requirements=[f"{name}=={importlib.metadata.version(name)}" for name in ("gymnasium", "mujoco")],
                **extra,
            )


class _Evaluator:
    """Returns of a policy over the same seeded episodes each time, so checkpoints compare fairly."""

    def __init__(self, task: Task, generation: GenerationConfig, episodes: int, purpose: str):
        self.env = make_env(task)
        self.episodes = episodes
        self.seed = _derived_seed(generation.seed, purpose)
        self.deterministic = generation.deterministic_eval

    def __call__(self, model: BaseAlgorithm, start: int = 0) -> list[float]:
        """The returns of `episodes` episodes from the `start`-th seed on (a later round measures new episodes)."""
        scale = ObservationScaler.of(model) or (lambda obs: obs)
        act = lambda obs: model.predict(scale(obs), deterministic=self.deterministic)[0]  # noqa: E731
        return _episode_returns(self.env, act, self.episodes, self.seed + start)


class _Checkpoints(BaseCallback):
    """Evaluates the learner periodically: keeps the calibrated medium and the best checkpoint.

    Every `eval_every` steps the policy is evaluated on `eval_episodes` seeded stochastic
    episodes (the curve; the best one is the expert). A checkpoint whose mean comes within
    `calibration_window` below the medium target is measured again on `calibration_episodes`
    fresh episodes: selecting on one noisy estimate and measuring with the same one would keep
    lucky draws (the data then fall short of the target). The first measured checkpoint within
    `calibration_tolerance` of the target is medium (a learner's return jumps between
    evaluations: the first one past the target can overshoot it by far); the medium-replay
    dataset (everything recorded so far) is written then, and recording stops. If none comes
    within tolerance, the measured checkpoint closest to the target (else the best one) is
    medium, with `reached: false`, and the replay holds everything the learner collected.
    """

    def __init__(
        self, folder: Path, recorder: _Recorder, evaluate: _Evaluator, calibrate: _Evaluator, target: float,
        generation: GenerationConfig, domain: str,
    ):
        super().__init__()
        self.folder, self.recorder, self.evaluate, self.calibrate = folder, recorder, evaluate, calibrate
        self.target, self.generation, self.domain = target, generation, domain
        self.curve: list[dict[str, float]] = []
        self.best: dict[str, Any] = {"step": 0, "return": -np.inf}
        self.medium: dict[str, Any] | None = None
        self.candidate: dict[str, Any] | None = None  # the measured checkpoint closest to the target so far
        self.next_eval = generation.eval_every
        desc = f"behaviour {domain} ({generation.algorithm})"
        self.bar = tqdm(total=generation.total_timesteps, desc=desc, unit="step", mininterval=2)

    def _on_step(self) -> bool:
        if self.num_timesteps > self.bar.total:  # a schedule learner_steps cannot foresee: never past the total
            self.bar.total = self.num_timesteps
        self.bar.update(self.num_timesteps - self.bar.n)
        if self.num_timesteps >= self.next_eval:
            self.next_eval += self.generation.eval_every
            self._checkpoint()
        return not (self.generation.stop_at_medium and self.medium is not None)  # False stops SB3's learn()

    def _checkpoint(self) -> None:
        returns = self.evaluate(self.model)
        mean = float(np.mean(returns))
        point = {"step": self.num_timesteps, "return": mean, "return_std": float(np.std(returns))}
        self.bar.set_postfix(ret=f"{mean:.0f}", best=f"{max(mean, self.best['return']):.0f}")
        if mean > self.best["return"]:
            self.best = {"step": self.num_timesteps, "return": mean}
            self._save("expert")
        if self.medium is None and mean >= self.target * (1 - self.generation.calibration_window):
            measured = self.calibrated()
            point |= {"calibration_return": float(np.mean(measured)), "calibration_std": float(np.std(measured))}
            if self.generation.calibration_max_episodes:
                point["calibration_episodes"] = len(measured)
            self._consider({"step": self.num_timesteps, "return": point["calibration_return"]})
        self.curve.append(point)

    def calibrated(self) -> list[float]:
        """Calibration returns, a round at a time until the mean's 95% interval is inside or outside the band."""
        returns = self.calibrate(self.model)
        while len(returns) < self.generation.calibration_max_episodes and not self._decided(returns):
            returns += self.calibrate(self.model, start=len(returns))
        return returns

    def _decided(self, returns: list[float]) -> bool:
        half = 1.96 * float(np.std(returns, ddof=1)) / np.sqrt(len(returns))
        gap, band = abs(float(np.mean(returns)) - self.target), self.generation.calibration_tolerance * abs(self.target)
        return gap + half <= band or gap - half > band

    def _consider(self, measured: dict[str, Any]) -> None:
        """Settle medium at the first measured checkpoint within tolerance of the target; else keep the closest."""
        if self.medium is not None:
            return
        gap = abs(measured["return"] - self.target)
        if gap <= self.generation.calibration_tolerance * abs(self.target):
            self._save("medium")
            for name in _policy_files("candidate"):
                (self.folder / name).unlink(missing_ok=True)
            self._settle({**measured, "reached": True})
        elif self.candidate is None or gap < abs(self.candidate["return"] - self.target):
            self.candidate = measured
            self._save("candidate")

    def finish(self) -> None:
        """Evaluate the final policy too; if no measured checkpoint came within tolerance, the closest one is medium."""
        self.bar.close()
        if not self.curve or self.curve[-1]["step"] != self.num_timesteps:
            self._checkpoint()
        if self.medium is None:
            self.settle_on_closest()

    def settle_on_closest(self) -> None:
        """Medium = the measured checkpoint closest to the target (else the best one); the replay is the whole history."""
        if self.candidate is not None:
            for source, target in self._files_of("candidate", "medium"):
                source.replace(target)
            self._settle({**self.candidate, "reached": False})
        else:
            for source, target in self._files_of("expert", "medium"):
                shutil.copyfile(source, target)
            self._settle({**self.best, "reached": False})

    def _files_of(self, source: str, target: str) -> list[tuple[Path, Path]]:
        """(source file, target file) for each file the `source` checkpoint has (_policy_files)."""
        pairs = zip(_policy_files(source), _policy_files(target))
        return [(self.folder / s, self.folder / t) for s, t in pairs if (self.folder / s).exists()]

    def _save(self, part: str) -> None:
        """The policy as it is now, with the observation scaling it acts under where it learns normalised."""
        self.model.save(self.folder / f"{part}.zip")
        scaler = ObservationScaler.of(self.model)
        if scaler is not None:
            scaler.save(self.folder / scaling_file(part))

    def _settle(self, medium: dict[str, Any]) -> None:
        self.medium = medium
        self._write_replay()

    def _write_replay(self) -> None:
        algorithm = self.generation.algorithm.upper()
        description = f"Every transition the {algorithm} learner collected up to its medium checkpoint (D4RL's medium-replay)."
        self.recorder.write(generated_id(self.domain, "medium-replay"), description, self.generation, reference=None)
        self.recorder.recording = False


def _rollout(home: Path, part: str, training: dict[str, Any], folder: Path, generation: GenerationConfig) -> None:
    """Record `dataset_steps` steps of the saved `part` policy, acting stochastically as D4RL does."""
    dataset_id = generated_id(training["domain"], part)
    seed = _derived_seed(generation.seed, part)
    with minari_root(folder), _torch_threads(generation.torch_threads):
        set_random_seed(seed)
        task = _domain_task(training["domain"])
        model = load_policy(verified_policy(home, part, training), ALGORITHMS[generation.algorithm], task,
                            generation.hyperparameters, _restore(home, training["domain"]))
        recorder = _Recorder(make_env(task), seed=seed)
        try:
            scale = _scaler(home, part, training, recorder.observation_space) if generation.normalize else (lambda obs: obs)
            obs, _ = recorder.reset()
            for _ in tqdm(range(generation.dataset_steps), desc=dataset_id, unit="step", mininterval=2.0):
                obs, _, terminated, truncated, _ = recorder.step(model.predict(scale(obs), deterministic=False)[0])
                if terminated or truncated:
                    obs, _ = recorder.reset()
            algorithm = generation.algorithm.upper()
            description = f"{generation.dataset_steps} steps of the {part} {algorithm} policy, acting stochastically (D4RL)."
            recorder.write(dataset_id, description, generation, reference=tuple(training["reference"]))
        finally:
            recorder.close()


def verified_policy(home: Path, part: str, training: dict[str, Any]) -> Path:
    """`home/<part>.zip`, once it matches its recorded hash (sdmb.data.policy_zip then loads it without unpickling)."""
    return verified_file(home, f"{part}.zip", training)


def _scaler(home: Path, part: str, training: dict[str, Any], space: gym.Space) -> ObservationScaler:
    """The observation scaling saved with the `part` policy, once it matches its recorded hash."""
    path = verified_file(home, scaling_file(part), training)
    return ObservationScaler.load(path, int(np.prod(space.shape)), _restore(home, training["domain"]))


def _policy_files(part: str) -> tuple[str, str]:
    """A checkpoint's files: the policy zip and, where it learned normalised, its observation scaling."""
    return f"{part}.zip", scaling_file(part)


def verified_replay(home: Path, dataset_id: str, training: dict[str, Any]) -> Path:
    """The medium-replay Minari dataset the learner recorded, once each of its files matches its recorded hash."""
    folder = Path(home) / "minari" / dataset_id
    prefix = f"minari/{dataset_id}/"
    on_disk = {p.relative_to(home).as_posix() for p in folder.rglob("*") if p.is_file()}
    for relative in sorted(on_disk | {k for k in training.get("files", {}) if k.startswith(prefix)}):
        verified_file(home, relative, training)
    return folder


def verified_file(home: Path, relative: str, training: dict[str, Any]) -> Path:
    """`home/relative` once it matches git's record for it (sdmb.core.integrity), else the hash training.json records."""
    path = Path(home) / relative
    local = Record(training.get("files", {}).get(relative), str(Path(home) / BEHAVIOUR_RECORD))
    verify_artifact(path, local, _restore(home, training["domain"]))
    return path


def _restore(home: Path, domain: str) -> str:
    return restore_hint(f"sdmb behaviour {domain}", home)


def _random_returns(task: Task, generation: GenerationConfig) -> list[float]:
    env = make_env(task)
    env.action_space.seed(generation.seed)
    act = lambda obs: env.action_space.sample()  # noqa: E731
    return _episode_returns(env, act, generation.random_episodes, _derived_seed(generation.seed, "random"))


def _episode_returns(env: gym.Env, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int) -> list[float]:
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def _reference_metadata(reference: tuple[float, float], generation: GenerationConfig) -> dict[str, Any]:
    # Minari's names, so that minari.get_normalized_score works on the dataset.
    low, high = reference
    return {"ref_min_score": float(low), "ref_max_score": float(high), "num_episodes_average_score": generation.random_episodes}


def _domain_task(domain: str) -> Task:
    """Any task of the domain: they share the environment and its episode length."""
    for task in TASKS.values():
        if task.domain == domain:
            return task
    domains = sorted({t.domain for t in TASKS.values()})
    raise UserError(f"unknown domain '{domain}': choose one of {', '.join(domains)}.")


def _derived_seed(seed: int, purpose: str) -> int:
    """A seed for one purpose (evaluation, each rollout), independent of the others."""
    return int(np.random.SeedSequence([seed, zlib.crc32(purpose.encode())]).generate_state(1)[0])


@contextlib.contextmanager
def _torch_threads(threads: int) -> Iterator[None]:
    saved = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(saved)


def _versions() -> dict[str, str]:
    return {name: importlib.metadata.version(name) for name in ("stable-baselines3", "torch", "gymnasium", "mujoco", "minari")}
