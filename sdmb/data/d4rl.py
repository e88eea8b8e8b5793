"""D4RL's own v2 files (`hopper_medium-v2.hdf5`, ...) converted into the Minari layout the harness reads.

D4RL ships a dataset as one HDF5 file of flat arrays (`observations`, `actions`, `rewards`,
`terminals`, `timeouts`, optional `next_observations`, `infos/*`, `metadata/*`); the harness
trains on Minari datasets. Importing splits the arrays into episodes exactly as D4RL's
`sequence_dataset` does, checks the file against D4RL's published figures for the task
(sdmb/data/tasks.py `D4RL_DATASETS`), and writes one Minari dataset plus dataset.json, so the data
load through `sdmb.data.datasets.load_dataset` like those of every other source. The file is read
with h5py as plain arrays: nothing is unpickled.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sdmb.core.errors import UserError
from sdmb.core.io import atomic_path, sha256_of
from sdmb.data.tasks import TASKS, Task, get_task

SOURCE = "d4rl"  # dataset.json `source`, and the name of the source in a profile's dataset_sources
ORIGIN = "d4rl-hdf5"  # dataset.json `origin.kind`
# Where D4RL itself downloads its files (d4rl/offline_env.py:17, Farama-Foundation/D4RL@89141a6).
DATASET_DIR_VARIABLE = "D4RL_DATASET_DIR"
DEFAULT_DATASET_DIR = "~/.d4rl/datasets"
REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
# The mean return of a file's episodes may differ from D4RL's figure by float32 summation, not more.
RETURN_MEAN_TOLERANCE = 1e-3


@dataclass
class SplitFile:
    """A D4RL file's transitions cut into episodes, and what the cut left out."""

    episodes: list[dict[str, np.ndarray]]  # Minari's layout: L + 1 observations, L of everything else
    transitions: int  # rows in the file, the trailing partial episode included
    dropped_steps: int  # rows of the trailing episode that ends in neither a terminal nor a timeout
    next_observations: bool  # whether each episode's last next-observation came from the file


# The environment D4RL's MuJoCo v2 data and reference returns belong to, per domain: D4RL's own env
# classes derive from `gym.envs.mujoco.HopperEnv` etc. (d4rl/gym_mujoco/gym_envs.py:2, gym<0.24 per
# setup.py:63), gym's `Hopper-v2` entry point (gym/envs/__init__.py), on mujoco-py; v3 is the same model,
# reward and observation with make() kwargs. What Gymnasium's v5 changed that moves a return (the
# envs' "Version History" docstrings, e.g. gymnasium/envs/mujoco/hopper_v5.py); docs/DECISIONS.md has the table.
D4RL_ENVS = {"hopper": "Hopper-v2/v3", "halfcheetah": "HalfCheetah-v2/v3", "walker2d": "Walker2d-v2/v3"}
V5_CHANGES = {
    "hopper": "no survival reward once unhealthy",
    "halfcheetah": "no change to dynamics or reward",
    "walker2d": "no survival reward once unhealthy, equal foot friction",
}


def versions_note(task_names: list[str]) -> str:
    """The tables' footnote for D4RL's own data of these tasks: the versions they and their references come from ("" if none)."""
    tasks = [get_task(name) for name in task_names if get_task(name).domain in D4RL_ENVS]
    if not tasks:
        return ""
    changes = "; ".join(sorted({f"{D4RL_ENVS[t.domain]} -> {t.env_id}: {V5_CHANGES[t.domain]}" for t in tasks}))
    return (f"D4RL's data ({', '.join(t.name for t in tasks)}) and its reference returns come from gym's mujoco-py "
            f"environments, evaluated here on Gymnasium's v5 on the mujoco bindings ({changes}; docs/DECISIONS.md).")


def publishes(task: Task) -> bool:
    """Whether D4RL has a dataset of the task: it gives reference returns exactly for those (d4rl/infos.py)."""
    return task.reference is not None


def in_minari(task: Task) -> bool:
    """Whether Minari republishes D4RL's own data of the task (its `D4RL/` namespace: Adroit v2), which the d4rl source fetches.

    Minari's `mujoco/<env>/*-v0` are not: they were collected anew on Gymnasium v5 environments,
    so the d4rl source takes MuJoCo data only from D4RL's own files.
    """
    return bool(task.minari_ids) and all(i.startswith("D4RL/") for i in task.minari_ids)


def minari_record(task: Task) -> dict[str, Any]:
    """dataset.json fields of data from Minari: whether they are D4RL's, so the tables can say so."""
    if in_minari(task):
        return {"d4rl_data": True, "d4rl_data_note": "D4RL's data, converted by Minari (D4RL/ namespace)"}
    return {"d4rl_data": False, "d4rl_data_note": "Minari's own re-collection on Gymnasium v5 environments, not D4RL's data"}


def dataset_dir() -> Path:
    """The folder D4RL keeps its files in: $D4RL_DATASET_DIR, else ~/.d4rl/datasets."""
    return Path(os.environ.get(DATASET_DIR_VARIABLE) or DEFAULT_DATASET_DIR).expanduser()


def file_name(task: Task) -> str:
    """D4RL's name of the task's v2 file: `hopper_medium_replay-v2.hdf5` (d4rl/infos.py:297-300)."""
    return f"{task.domain}_{task.quality.replace('-', '_')}-v2.hdf5"


def task_of_file(path: Path) -> Task:
    """The task a file's D4RL name stands for (`walker2d_medium_expert-v2.hdf5` -> walker2d-medium-expert)."""
    names = {file_name(task): task for task in TASKS.values()}
    if Path(path).name not in names:
        raise UserError(f"{Path(path).name} is not the name of a D4RL v2 file of a registered task (e.g. "
                        f"hopper_medium-v2.hdf5): name the task with `--task TASK`.")
    return names[Path(path).name]


def read_file(path: Path, task: Task, observation_dim: int, action_dim: int) -> dict[str, np.ndarray]:
    """The file's flat arrays, refused with one sentence unless they have D4RL's keys and the task's shapes."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path} does not exist: give the path of a D4RL v2 file (e.g. ~/.d4rl/datasets/{file_name(task)}).")
    try:
        with h5py.File(path, "r") as handle:
            missing = [key for key in REQUIRED_KEYS if key not in handle]
            if missing:
                raise UserError(f"{path} is not a D4RL v2 dataset (it lacks the keys {', '.join(missing)}): "
                                f"give the original file D4RL publishes for {task.name}.")
            arrays = {key: np.asarray(handle[key][()]) for key in (*REQUIRED_KEYS, "next_observations") if key in handle}
    except OSError as error:
        raise UserError(f"{path} cannot be read as HDF5 ({error}): give the original D4RL file, re-downloaded if truncated.") from error
    rows = len(arrays["rewards"])
    expected = {"observations": (rows, observation_dim), "next_observations": (rows, observation_dim),
                "actions": (rows, action_dim), "rewards": (rows,), "terminals": (rows,), "timeouts": (rows,)}
    for key, array in arrays.items():
        if array.ndim == 2 and array.shape[1] == 1 and expected[key] == (rows,):
            arrays[key] = array = array[:, 0]  # D4RL accepts [N, 1] rewards and terminals (d4rl/offline_env.py:108-113)
        if array.shape != expected[key]:
            raise UserError(f"{path} does not fit {task.name}: its '{key}' has shape {array.shape}, {task.env_id} needs "
                            f"{expected[key]}: give D4RL's file of this task, or name the right one with `--task`.")
    return arrays


def split_episodes(arrays: dict[str, np.ndarray]) -> SplitFile:
    """Cut the rows into episodes as D4RL's `sequence_dataset` does (d4rl/__init__.py:143-191, D4RL@89141a6).

    An episode ends at the row where `terminals[i] or timeouts[i]` (line 183) and that row is its
    last transition; rows after the last such row are never yielded, so the trailing partial
    episode is dropped (and counted here). The next observation of an episode's last step is
    `next_observations[i]` where the file has them: `observations[i + 1]` is already the next
    episode's reset, after a timeout as after a terminal. Without them the last observation is
    repeated (the trainers never read it: sdmb.data.datasets keeps one observation per action).
    """
    terminals, timeouts = arrays["terminals"].astype(bool), arrays["timeouts"].astype(bool)
    ends = np.flatnonzero(terminals | timeouts)
    following = arrays.get("next_observations", arrays["observations"])
    episodes, start = [], 0
    for end in ends:
        steps = slice(start, end + 1)
        episodes.append({
            "observations": np.concatenate([arrays["observations"][steps], following[end:end + 1]]),
            "actions": arrays["actions"][steps],
            "rewards": arrays["rewards"][steps].astype(np.float64),
            "terminations": terminals[steps],
            "truncations": timeouts[steps],
        })
        start = end + 1
    rows = len(terminals)
    return SplitFile(episodes, rows, rows - start, "next_observations" in arrays)


def check_published(task: Task, split: SplitFile, path: Path) -> dict[str, Any]:
    """Refuse a file whose size or mean return is not D4RL's for the task; return what was compared.

    D4RL_DATASETS counts episodes as TensorFlow Datasets does, a trailing partial one included.
    """
    if task.d4rl is None:
        return {"checked": False, "why": f"no published figures of D4RL's {task.name} are registered (sdmb/data/tasks.py)"}
    published = task.d4rl
    episodes = len(split.episodes) + (split.dropped_steps > 0)
    mean = float(np.mean([episode["rewards"].sum() for episode in split.episodes])) if split.episodes else math.nan
    found = {"steps": split.transitions, "episodes": episodes, "return_mean": mean}
    wanted = {"steps": published.steps, "episodes": published.episodes, "return_mean": published.return_mean}
    for key, value in found.items():
        same = math.isclose(value, wanted[key], rel_tol=RETURN_MEAN_TOLERANCE) if key == "return_mean" else value == wanted[key]
        if not same:
            raise UserError(f"{path} is not D4RL's {task.name}-v2: its {key.replace('_', ' ')} is {value:,.2f} where D4RL's "
                            f"is {wanted[key]:,.2f} ({published.source}): give the original file D4RL publishes.")
    return {"checked": True, "found": found, "published": wanted, "source": published.source}


def import_into(path: Path, task_name: str | None, data_root: Path) -> dict[str, Any]:
    """`sdmb import-d4rl`: convert the file into `data_root/<task>/`, the task named or read from D4RL's file name."""
    task = get_task(task_name) if task_name else task_of_file(path)
    if task.parent is not None:
        raise UserError(f"'{task.name}' is a noisy task, made from its parent's data: import into '{task.parent}' instead.")
    return import_file(path, task, Path(data_root) / task.name)


def import_file(path: Path, task: Task, folder: Path) -> dict[str, Any]:
    """Convert the D4RL file at `path` into `folder` (the task's data folder, replaced whole); return dataset.json."""
    # Minari and the environments load here, not at import: plan() reads this module's tables at every
    # Snakefile parse.
    import minari
    from minari.data_collector import EpisodeBuffer

    from sdmb.data.datasets import minari_root, record_dataset
    from sdmb.data.envs import make_env

    env = make_env(task)
    env.close()  # only its spaces and spec are needed
    arrays = read_file(path, task, env.observation_space.shape[0], env.action_space.shape[0])
    split = split_episodes(arrays)
    if not split.episodes:
        raise UserError(f"{path} holds no finished episode (no row is a terminal or a timeout): give the original D4RL file.")
    check = check_published(task, split, path)
    spaces = {"observations": env.observation_space.dtype, "actions": env.action_space.dtype}
    buffers = [EpisodeBuffer(id=k, **{key: value.astype(spaces[key]) if key in spaces else value for key, value in e.items()})
               for k, e in enumerate(split.episodes)]
    dataset_id = f"{ORIGIN}/{task.domain}/{task.quality}-v2"
    origin = {"kind": ORIGIN, "file": Path(path).name, "sha256": sha256_of(path), "transitions": split.transitions,
              "dropped_partial_episode_steps": split.dropped_steps,
              "last_next_observation": "the file's next_observations" if split.next_observations else "the last observation, repeated"}
    own_reference = None if publishes(task) else _episode_return_range(split)
    with atomic_path(folder) as tmp:
        with minari_root(tmp):
            minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env.spec, eval_env=env.spec, observation_space=env.observation_space, action_space=env.action_space,
                algorithm_name=f"D4RL {task.name}-v2", author="D4RL (Fu et al. 2020), converted by sdmb-bench",
                author_email="none", code_permalink="sdmb/data/d4rl.py",
                description=f"D4RL's {Path(path).name} (sha256 {origin['sha256']}) split into episodes as d4rl.sequence_dataset",
            )
        info = record_dataset(task, tmp, [dataset_id], SOURCE, own_reference,
                              extra={"origin": origin, "d4rl_check": check, "d4rl_data": True})
    return info


def _episode_return_range(split: SplitFile) -> tuple[float, float]:
    """A task D4RL gives no reference returns (the smoke task) is normalised by the file's lowest and highest episode return."""
    returns = [float(episode["rewards"].sum()) for episode in split.episodes]
    return min(returns), max(returns)
