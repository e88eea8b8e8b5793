"""Locally made stand-ins for Minari's published D4RL Adroit datasets, in exactly their format.

The Adroit human and cloned datasets come only from Minari (`D4RL/<env>/<level>-v2`, on the
Hugging Face hub), so on a machine without network the Adroit half of the paper profile never
runs. A stand-in lets it run anyway, honestly labelled: a Minari dataset with the published id,
observation and action spaces, environment spec (the gymnasium-robotics `AdroitHand*-v1` env
with the time limit the published dataset records) and reference-score metadata
(`ref_min_score`, `ref_max_score`, `num_episodes_average_score`, Minari's keys), but filled with
rollouts of a seeded uniform-random policy made here. Everything downstream of the download (the
Minari loading code, the Adroit environments, the D4RL reference scores, table 2) then runs
without a network. Its description, author, algorithm name, namespace metadata and the task's
dataset.json (`source`: STANDIN_SOURCE) all say what it is; only a profile that lists the
`standin` dataset source accepts one (params.yaml `paper-mini`).
"""

from __future__ import annotations

import importlib.metadata
import warnings
from pathlib import Path
from typing import Any

import minari
import numpy as np
from minari import DataCollector, StepDataCallback
from minari.namespace import update_namespace_metadata
from tqdm.auto import tqdm

from sdmb.core.errors import UserError
from sdmb.data.datasets import minari_root
from sdmb.data.envs import make_env
from sdmb.data.tasks import D4RL_REFERENCE, STANDIN_SOURCE, Task

POLICY = "uniform random actions (a seeded stand-in policy, not the published data's)"

# The time limit in each published dataset's env spec. D4RL's pen ran 100-step episodes and its
# reference scores are for those; Minari's pen datasets were recorded with 200 and their metadata
# now say so (Farama-Foundation/Minari#286), while ref_min/ref_max_score stayed D4RL's
# (Farama-Foundation/Minari#303, open). docs/DECISIONS.md says what the harness does about it.
PUBLISHED_MAX_EPISODE_STEPS = {"pen": 200, "door": 200, "hammer": 200, "relocate": 200}
# The published spaces, as `minari show D4RL/<env>/<level>-v2` lists them: Box(-inf, inf, (obs,)), Box(-1, 1, (act,)).
PUBLISHED_SPACE_SHAPES = {"pen": (45, 24), "door": (39, 28), "hammer": (46, 26), "relocate": (39, 30)}


def make_standin(task: Task, folder: Path, steps: int, seed: int) -> dict[str, Any]:
    """Write the task's `D4RL/<env>/<level>-v2` stand-in into the Minari folder `folder`; return its details.

    `steps` transitions of uniformly random actions in the published env spec, episodes seeded
    from `seed`; the last episode is cut (truncated) at `steps`, as Minari's own collectors do.
    """
    if task.suite != "adroit":
        raise UserError(f"stand-ins exist only for the Adroit tasks, not '{task.name}': use the 'generate' source for it.")
    (dataset_id,) = task.minari_ids
    rng = np.random.default_rng(seed)
    with minari_root(folder), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"`(author_email|code_permalink|eval_env)` is set to None")
        env = make_env(task, max_episode_steps=PUBLISHED_MAX_EPISODE_STEPS[task.domain])
        env.action_space.seed(seed)
        collector = DataCollector(env, step_data_callback=_SuccessInfo, record_infos=True)
        try:
            collector.reset(seed=int(rng.integers(2**31)))
            for _ in tqdm(range(steps), desc=f"stand-in {dataset_id}", unit="step", mininterval=2.0):
                _, _, terminated, truncated, _ = collector.step(env.action_space.sample())
                if terminated or truncated:
                    collector.reset(seed=int(rng.integers(2**31)))
            low, high = D4RL_REFERENCE[task.domain]
            collector.create_dataset(
                dataset_id=dataset_id,
                algorithm_name=f"{STANDIN_SOURCE}: {POLICY}",
                author="sdmb-bench",
                description=(
                    f"A {STANDIN_SOURCE}, NOT Minari's published {dataset_id}: {steps} steps of {POLICY} in "
                    f"{task.env_id}, made by sdmb/data/standins.py so that the pipeline runs without a network. "
                    "The id, spaces, env spec and reference scores (D4RL's) are the published dataset's."
                ),
                ref_min_score=float(low),
                ref_max_score=float(high),
                requirements=[f"{n}=={importlib.metadata.version(n)}" for n in ("gymnasium-robotics", "mujoco")],
            )
        finally:
            collector.close()
        for namespace in ("D4RL", f"D4RL/{task.domain}"):
            update_namespace_metadata(namespace, description=f"{STANDIN_SOURCE}s made by sdmb-bench, not Minari's D4RL datasets.")
        check_published_format(task, minari.load_dataset(dataset_id))
    return {"policy": POLICY, "steps": steps, "seed": seed, "env_max_episode_steps": PUBLISHED_MAX_EPISODE_STEPS[task.domain]}


class _SuccessInfo(StepDataCallback):
    """Infos with `success` at every step, reset included, as the published datasets' generation callback makes them.

    That callback (minari-dataset-generation-scripts, scripts/adroit/utils.py) also adds the
    simulator state to the step data; Minari 0.5's episode buffer keeps only the standard keys,
    so a stand-in holds none (the harness reads observations, actions, rewards and flags only).
    """

    def __call__(self, env, **kwargs):
        data = super().__call__(env, **kwargs)
        data["info"].setdefault("success", False)  # a reset's info has no success flag
        return data


def check_published_format(task: Task, dataset: minari.MinariDataset) -> None:
    """Fail unless `dataset` has the published dataset's id, spaces, env spec and reference-score metadata."""
    (dataset_id,) = task.minari_ids
    obs_dim, act_dim = PUBLISHED_SPACE_SHAPES[task.domain]
    metadata = dataset.storage.metadata
    low, high = D4RL_REFERENCE[task.domain]
    spec = dataset.spec.env_spec
    problems = [
        what for what, ok in (
            (f"id {dataset.id}", dataset.id == dataset_id),
            (f"observation space {dataset.observation_space}", dataset.observation_space.shape == (obs_dim,)),
            (f"action space {dataset.action_space}", dataset.action_space.shape == (act_dim,)
             and np.all(dataset.action_space.low == -1.0) and np.all(dataset.action_space.high == 1.0)),
            (f"env spec {spec and spec.id} / {spec and spec.max_episode_steps}",
             spec is not None and spec.id == task.env_id and spec.max_episode_steps == PUBLISHED_MAX_EPISODE_STEPS[task.domain]),
            (f"reference scores {metadata.get('ref_min_score')} / {metadata.get('ref_max_score')}",
             metadata.get("ref_min_score") == low and metadata.get("ref_max_score") == high),
        ) if not ok
    ]
    if problems:
        raise ValueError(f"{dataset_id} stand-in differs from the published format: {'; '.join(problems)}")
