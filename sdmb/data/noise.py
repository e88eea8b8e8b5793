"""The noise axis: noisy datasets derived from clean ones, and observation noise at evaluation.

A derived task is its parent's name plus one or more noise parts, e.g. `hopper-medium+obs0.1`
(Gaussian noise on the dataset's observations, 0.1 of each dimension's standard deviation in
the dataset) or `hopper-medium+act0.2` (on its actions, clipped to the action bounds). Its
dataset is made from the parent's, deterministically: the noise generator is seeded from the
derived name, so the same parent always gives the same bytes, and its `dataset.json` records
the parent's hash and the noise spec. It lives in its own data folder, versioned like any other.

Evaluation-time observation noise is a profile's `evaluation: {obs_noise: 0.1}`: the same
fraction of the dataset's per-dimension std, added to what the policy sees (never to the
environment's state), from a generator seeded per episode (`episode_noise`).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any

import numpy as np

from sdmb.core.errors import UserError
from sdmb.core.io import atomic_path, read_json
from sdmb.core.layout import DATASET_INFO
from sdmb.data.datasets import dataset_hash, minari_root, record_dataset, task_dir
from sdmb.data.tasks import KINDS, NoiseSpec

LEVELS = (0.0, 0.1, 0.2, 0.5)  # the study's named levels (issue 11): fractions of each dimension's std
SOURCE = "derived"


def noise_seed(task_name: str) -> int:
    """The derived dataset's noise seed: a function of its name alone, so derivation is repeatable."""
    return int.from_bytes(hashlib.sha256(task_name.encode()).digest()[:8], "little")


def dataset_std(episodes: list[dict[str, np.ndarray]], key: str) -> np.ndarray:
    """Per-dimension std over every step of the dataset (a dimension that never moves gets no noise)."""
    return np.concatenate([e[key] for e in episodes]).std(axis=0)


def add_noise(episodes: list[dict[str, np.ndarray]], specs: tuple[NoiseSpec, ...], seed: int,
              action_low: np.ndarray, action_high: np.ndarray) -> list[dict[str, np.ndarray]]:
    """The episodes with each spec's Gaussian noise; noisy actions are clipped to the action bounds."""
    rng = np.random.default_rng(seed)
    noisy = [dict(e) for e in episodes]
    for spec in specs:
        key = KINDS[spec.kind]
        std = dataset_std(episodes, key) * spec.level
        for episode in noisy:
            values = episode[key] + rng.standard_normal(episode[key].shape) * std
            if spec.kind == "act":
                values = np.clip(values, action_low, action_high)
            episode[key] = values.astype(episode[key].dtype)
    return noisy


def derive_dataset(task, parent, data_root: Path) -> dict[str, Any]:
    """Write the derived task's Minari datasets and dataset.json from its parent's; return dataset.json.

    A copy already there whose record names the parent's current hash and this spec is kept.
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    parent_folder, folder = task_dir(parent, data_root), task_dir(task, data_root)
    parent_info_path = parent_folder / DATASET_INFO
    if not parent_info_path.exists():
        raise UserError(f"the noisy task '{task.name}' is made from '{parent.name}', whose dataset is missing: "
                        f"run `sdmb dataset {parent.name}` first.")
    parent_info = read_json(parent_info_path)
    record = {"task": parent.name, "sha256": parent_info["sha256"]}
    specs = [s.as_dict() for s in task.noise]
    info_path = folder / DATASET_INFO
    if info_path.exists():
        existing = read_json(info_path)
        if (existing.get("derived_from") == record and existing.get("noise") == specs
                and dataset_hash(folder, existing["ids"]) == existing.get("sha256")):
            return existing

    seed = noise_seed(task.name)
    with minari_root(parent_folder):
        parents = [minari.load_dataset(i) for i in parent_info["ids"]]
        episodes = [[_episode(e) for e in data.iterate_episodes()] for data in parents]
        spaces = [(data.observation_space, data.action_space, data.env_spec) for data in parents]
    flat = [e for part in episodes for e in part]
    noisy = add_noise(flat, task.noise, seed, np.asarray(spaces[0][1].low), np.asarray(spaces[0][1].high))
    with atomic_path(folder) as tmp:
        with minari_root(tmp):
            start = 0
            for dataset_id, part, (obs_space, act_space, env_spec) in zip(parent_info["ids"], episodes, spaces):
                buffers = [EpisodeBuffer(id=k, observations=e["observations"], actions=e["actions"],
                                         rewards=e["rewards"], terminations=e["terminations"],
                                         truncations=e["truncations"])
                           for k, e in enumerate(noisy[start:start + len(part)])]
                start += len(part)
                minari.create_dataset_from_buffers(
                    dataset_id, buffers, env=env_spec, observation_space=obs_space,
                    action_space=act_space, algorithm_name=f"{parent.name} + noise", author="sdmb-bench",
                    author_email="none", code_permalink="sdmb/data/noise.py",
                    description=f"{parent.name} with Gaussian noise {'+'.join(s.part for s in task.noise)} (sdmb/data/noise.py)",
                )
        info = record_dataset(task, tmp, list(parent_info["ids"]), SOURCE, tuple(parent_info["reference"]),
                              parent_info.get("generation"),
                              extra={"derived_from": record, "noise": specs, "noise_seed": seed})
    return info


def _episode(episode) -> dict[str, Any]:
    """A Minari episode as arrays, keeping its L + 1 observations."""
    return {"observations": np.asarray(episode.observations), "actions": np.asarray(episode.actions),
            "rewards": np.asarray(episode.rewards), "terminations": np.asarray(episode.terminations),
            "truncations": np.asarray(episode.truncations)}


# ------------------------------------------------------------------------------------- evaluation
def episode_noise(seed: int, level: float):
    """The observation-noise draw of one evaluation episode (seeded by the episode's seed), or None for level 0.

    The policy sees normalised states ((s - mean) / std with the dataset's std), so noise of `level`
    times each dimension's std is `level` times a standard normal there.
    """
    if level == 0:
        return None
    rng = np.random.default_rng([seed, 0x0B5])  # its own stream: the environment's seed is untouched
    return lambda shape: level * rng.standard_normal(shape)
