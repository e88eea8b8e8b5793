"""D4RL's own v2 files (`hopper_medium-v2.hdf5`, ...) converted into the Minari layout the harness reads.

D4RL ships a dataset as one HDF5 file of flat arrays (`observations`, `actions`, `rewards`,
`terminals`, `timeouts`, optional `next_observations`, `infos/*`, `metadata/*`); the harness
trains on Minari datasets. Importing splits the arrays into episodes exactly as D4RL's
`sequence_dataset` does, checks the file against D4RL's published figures for the task
(sdmb/data/tasks.py `D4RL_DATASETS`), and writes one Minari dataset plus dataset.json, so the data
load through `sdmb.data.datasets.load_dataset` like those of every other source. The file is read
with h5py as plain arrays (nothing is unpickled), and only as arrays the file holds itself, of the
task's shapes and numeric dtypes, checked finite chunk by chunk: an imported file is trusted no more
than data the harness makes.
"""

from __future__ import annotations

import errno
import math
import os
import shutil
import stat
from collections import Counter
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


def read_file(path: Path, task: Task, observation_space: Any, action_space: Any) -> dict[str, np.ndarray]:
    """The file's flat arrays as the import stores them, refused with one sentence unless they are D4RL's.

    Nothing is read before the file's layout is known to be plain: each array a dataset of the file itself
    (no external link, external raw storage or virtual dataset, so every byte read lies in the file the
    import hashes), of a numeric dtype (terminals and timeouts boolean or integer), of the task's shapes
    with one row count, and within READ_CAP_BYTES once read. The values are then read READ_ROWS rows
    at a time, each chunk checked: finite in the dtype it is stored as, flags 0 or 1.
    """
    import h5py

    path = Path(path)
    _regular_file(path, task)
    stored = {"observations": observation_space.dtype, "next_observations": observation_space.dtype,
              "actions": action_space.dtype, "rewards": np.dtype(np.float64), "terminals": np.dtype(bool),
              "timeouts": np.dtype(bool)}
    widths = {"observations": observation_space.shape[0], "next_observations": observation_space.shape[0],
              "actions": action_space.shape[0]}
    try:
        with h5py.File(path, "r") as handle:
            missing = [key for key in REQUIRED_KEYS if _link(handle, key) is None]
            if missing:
                raise UserError(f"{path} is not a D4RL v2 dataset (it lacks the keys {', '.join(missing)}): "
                                f"give the original file D4RL publishes for {task.name}.")
            keys = [key for key in (*REQUIRED_KEYS, "next_observations") if _link(handle, key) is not None]
            datasets = {key: _plain_dataset(handle, key, path, task) for key in keys}
            rows = _rows(datasets, widths, path, task)
            _within_cap(datasets, widths, stored, rows, path, task)
            return {key: _read_checked(dataset, key, stored[key], (rows, widths[key]) if key in widths else (rows,), path, task)
                    for key, dataset in datasets.items()}
    except OSError as error:
        raise UserError(f"{path} cannot be read as HDF5 ({error}): give the original D4RL file, re-downloaded if truncated.") from error


FLAG_KEYS = ("terminals", "timeouts")  # boolean, or integers 0 and 1
READ_ROWS = 65536  # rows read and checked at a time
# The most the arrays of one file may take once read (the import holds them about three times over while it
# cuts and writes episodes): D4RL's largest MuJoCo file (a medium-expert, 2M rows of 17 + 17 observation
# values and 6 actions, stored as float64 and float32) takes about 0.6 GiB.
READ_CAP_BYTES = 2 << 30
MAX_LINK_HOPS = 8  # soft links followed to reach one array


def _regular_file(path: Path, task: Task) -> None:
    """Refuse a path that is missing, or a folder, device or FIFO, saying which it is (not that it does not exist)."""
    if not path.exists():
        raise UserError(f"{path} does not exist: give the path of a D4RL v2 file (e.g. ~/.d4rl/datasets/{file_name(task)}).")
    if not path.is_file():
        mode = path.stat().st_mode
        kind = ("a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
                else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a file")
        raise UserError(f"{path} is {kind}, not a regular HDF5 file: give the path of a D4RL v2 file "
                        f"(e.g. ~/.d4rl/datasets/{file_name(task)}).")


def _refusal(path: Path, task: Task, key: str, what: str) -> UserError:
    return UserError(f"{path} is not a plain D4RL v2 file (its '{key}' {what}): give the original file D4RL publishes for {task.name}.")


def _link(group: Any, name: str) -> Any:
    """The link `name` of `group` (h5py's HardLink, SoftLink, ExternalLink; USER_LINK for another kind), None if absent.

    Read with HDF5's link calls, which follow nothing: h5py's `in` and `get` would open an external link's file.
    """
    import h5py
    from h5py import h5l

    encoded = name.encode()
    if not group.id.links.exists(encoded):
        return None
    kind = group.id.links.get_info(encoded).type
    if kind == h5l.TYPE_HARD:
        return h5py.HardLink()
    if kind == h5l.TYPE_SOFT:
        return h5py.SoftLink(group.id.links.get_val(encoded).decode("utf-8", "replace"))
    if kind == h5l.TYPE_EXTERNAL:
        file, target = group.id.links.get_val(encoded)
        return h5py.ExternalLink(file.decode("utf-8", "replace"), target.decode("utf-8", "replace"))
    return USER_LINK


USER_LINK = "user-defined"


def _plain_dataset(handle: Any, key: str, path: Path, task: Task) -> Any:
    """The dataset at `key`, refused unless it lies in this file and holds a numeric array."""
    import h5py

    node = _follow(handle, key, path, task, key, hops=0)
    if not isinstance(node, h5py.Dataset):
        raise _refusal(path, task, key, f"is {'a group' if isinstance(node, h5py.Group) else 'not a dataset'}, where D4RL's file holds an array")
    if node.is_virtual:
        raise _refusal(path, task, key, "is a virtual dataset, whose bytes lie in other files")
    if node.external:
        raise _refusal(path, task, key, f"keeps its bytes outside the file, in {', '.join(str(f[0]) for f in node.external)}")
    if node.shape is None or node.ndim == 0:
        raise _refusal(path, task, key, "is a scalar, where D4RL's file holds an array")
    dtype = node.dtype
    kinds = "biu" if key in FLAG_KEYS else "fiu"
    if dtype.kind not in kinds or dtype.names is not None or dtype.subdtype is not None:
        wanted = "boolean or integer 0/1" if key in FLAG_KEYS else "numeric (float or integer)"
        raise _refusal(path, task, key, f"has dtype {_dtype_name(dtype)}, not a {wanted} one")
    return node


def _dtype_name(dtype: np.dtype) -> str:
    import h5py

    if h5py.check_string_dtype(dtype) is not None or dtype.kind in "SU":
        return "string"
    return "compound" if dtype.names is not None else str(dtype)


def _follow(handle: Any, name: str, path: Path, task: Task, key: str, hops: int) -> Any:
    """The object at `name`, reached through hard links and soft links inside the file only (never another file)."""
    import h5py

    node = handle["/"]
    for part in [p for p in name.split("/") if p]:
        if not isinstance(node, h5py.Group):
            raise _refusal(path, task, key, f"is a link to {name}, which does not exist")
        link = _link(node, part)
        if isinstance(link, h5py.ExternalLink):
            raise _refusal(path, task, key, f"is an external link to {link.filename}:{link.path}, another file")
        if isinstance(link, h5py.SoftLink):
            if hops >= MAX_LINK_HOPS:
                raise _refusal(path, task, key, f"is a chain of more than {MAX_LINK_HOPS} soft links")
            target = link.path if link.path.startswith("/") else f"{node.name.rstrip('/')}/{link.path}"
            node = _follow(handle, target, path, task, key, hops + 1)
        elif isinstance(link, h5py.HardLink):
            node = node[part]
        else:
            raise _refusal(path, task, key, f"is a link to {name}, which does not exist" if link is None
                           else "is a user-defined link, which HDF5 resolves by code of its own")
    return node


def _rows(datasets: dict[str, Any], widths: dict[str, int], path: Path, task: Task) -> int:
    """The one row count of the arrays (that of most of them), each declared shape checked against the task's before any is read."""
    lengths = Counter(dataset.shape[0] for dataset in datasets.values())  # observations first: it wins a tie
    rows = lengths.most_common(1)[0][0]
    for key, dataset in datasets.items():
        needed = (rows, widths[key]) if key in widths else (rows,)
        shape = tuple(dataset.shape)
        if shape != needed and not (key not in widths and shape == (rows, 1)):  # D4RL accepts [N, 1] rewards and flags
            # (d4rl/offline_env.py:108-113)
            others = "" if len(lengths) == 1 or shape[0] == rows else " (the rows of the other arrays)"
            raise UserError(f"{path} does not fit {task.name}: its '{key}' has shape {shape}, {task.env_id} needs "
                            f"{needed}{others}: give D4RL's file of this task, or name the right one with `--task`.")
    return rows


def _within_cap(datasets: dict[str, Any], widths: dict[str, int], stored: dict[str, np.dtype], rows: int, path: Path, task: Task) -> None:
    """Refuse, before reading, arrays too large to hold, or an uncompressed one whose declared rows the file does not store."""
    total = sum(rows * widths.get(key, 1) * stored[key].itemsize for key in datasets)
    if total > READ_CAP_BYTES:
        raise UserError(f"{path} declares {rows:,} rows, {total / 2**30:,.1f} GiB once read, more than the {READ_CAP_BYTES / 2**30:.0f} GiB "
                        f"an imported file may take (D4RL's largest takes 0.6 GiB): give the original file D4RL publishes for {task.name}.")
    for key, dataset in datasets.items():
        declared, kept = dataset.size * dataset.dtype.itemsize, dataset.id.get_storage_size()
        if dataset.id.get_create_plist().get_nfilters() == 0 and kept < declared:  # unfiltered: every byte is stored
            raise _refusal(path, task, key, f"declares {declared:,} bytes but the file stores {kept:,} of them")


def _read_checked(dataset: Any, key: str, dtype: np.dtype, shape: tuple[int, ...], path: Path, task: Task) -> np.ndarray:
    """The array read READ_ROWS rows at a time into `dtype`, refused at the first row that is not finite (flags: not 0 or 1)."""
    array = np.empty(shape, dtype)
    for start in range(0, shape[0], READ_ROWS):
        chunk = np.asarray(dataset[start:start + READ_ROWS]).reshape(-1, *shape[1:])
        if key in FLAG_KEYS:
            bad = (chunk != 0) & (chunk != 1)
            converted = chunk.astype(bool)
        else:
            with np.errstate(over="ignore", invalid="ignore"):  # a float64 beyond float32's range becomes inf: refused below
                converted = chunk.astype(dtype)
            bad = ~np.isfinite(converted)
        if bad.any():
            row = int(np.flatnonzero(bad.reshape(len(bad), -1).any(axis=1))[0])
            what = ("a value other than 0 or 1" if key in FLAG_KEYS else "NaN or inf" if not np.isfinite(chunk[row]).all()
                    else f"a value beyond the range of {dtype}, the dtype it is stored as,")
            raise _refusal(path, task, key, f"holds {what} at row {start + row:,}")
        array[start:start + len(chunk)] = converted
    return array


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
    """Convert the D4RL file at `path` into `folder` (the task's data folder, replaced whole); return dataset.json.

    dataset.json's `origin.sha256` is the file's own: it covers every byte the import reads, since
    read_file refuses external links, external raw storage and virtual datasets, the only ways an
    HDF5 file's arrays take bytes from elsewhere, and a file changed while it is read is refused.
    Nothing is written before the data are checked and the device has room for them; the temporary
    folder beside `folder` goes on every exit (sdmb.core.io.atomic_path).
    """
    # Minari and the environments load here, not at import: plan() reads this module's tables at every
    # Snakefile parse.
    import minari
    from minari.data_collector import EpisodeBuffer

    from sdmb.data.datasets import minari_root, record_dataset
    from sdmb.data.envs import make_env

    env = make_env(task)
    env.close()  # only its spaces and spec are needed
    _regular_file(Path(path), task)
    seen = _identity(path)
    arrays = read_file(path, task, env.observation_space, env.action_space)
    sha256 = sha256_of(path)
    if _identity(path) != seen:
        raise UserError(f"{path} changed while it was imported: import it again once nothing writes it.")
    split = split_episodes(arrays)
    del arrays
    if not split.episodes:
        raise UserError(f"{path} holds no finished episode (no row is a terminal or a timeout): give the original D4RL file.")
    returns = [float(episode["rewards"].sum()) for episode in split.episodes]
    if not np.all(np.isfinite(returns)):
        raise _refusal(path, task, "rewards", f"sum to an infinite return in episode {int(np.flatnonzero(~np.isfinite(returns))[0])}")
    check = check_published(task, split, path)
    _room_for(split, Path(folder), path)
    buffers = [EpisodeBuffer(id=k, **episode) for k, episode in enumerate(split.episodes)]  # already in the spaces' dtypes
    dataset_id = f"{ORIGIN}/{task.domain}/{task.quality}-v2"
    origin = {"kind": ORIGIN, "file": Path(path).name, "sha256": sha256, "transitions": split.transitions,
              "dropped_partial_episode_steps": split.dropped_steps,
              "last_next_observation": "the file's next_observations" if split.next_observations else "the last observation, repeated"}
    # a task D4RL gives no reference returns (the smoke task) is normalised by the file's lowest and highest episode return
    own_reference = None if publishes(task) else (min(returns), max(returns))
    try:
        with atomic_path(folder) as tmp:
            with minari_root(tmp):
                minari.create_dataset_from_buffers(
                    dataset_id, buffers, env=env.spec, eval_env=env.spec, observation_space=env.observation_space,
                    action_space=env.action_space, algorithm_name=f"D4RL {task.name}-v2",
                    author="D4RL (Fu et al. 2020), converted by sdmb-bench", author_email="none", code_permalink="sdmb/data/d4rl.py",
                    description=f"D4RL's {Path(path).name} (sha256 {sha256}) split into episodes as d4rl.sequence_dataset",
                )
            info = record_dataset(task, tmp, [dataset_id], SOURCE, own_reference,
                                  extra={"origin": origin, "d4rl_check": check, "d4rl_data": True})
    except OSError as error:
        if error.errno != errno.ENOSPC:
            raise
        raise UserError(f"no space left on device at {Path(folder).parent} while writing {task.name}'s dataset "
                        f"(nothing was kept): free space and rerun.") from error
    return info


def _identity(path: Path) -> tuple[int, ...]:
    """What changes when a file is replaced or written: device, inode, size, modification time."""
    found = os.stat(path)
    return found.st_dev, found.st_ino, found.st_size, found.st_mtime_ns


# What Minari writes for a dataset, measured (InvertedPendulum, 40k steps): 1.3x the arrays' bytes, plus 14.5 KiB per
# episode for its HDF5 groups and chunks. The import asks for more: 1.5x, 16 KiB per episode and 1 MiB.
OUTPUT_FACTOR, OUTPUT_PER_EPISODE, OUTPUT_MARGIN = 1.5, 16 << 10, 1 << 20


def _room_for(split: SplitFile, folder: Path, path: Path) -> None:
    """Refuse, before writing, a dataset the device cannot hold: HDF5 that runs out of space mid-write can crash the process."""
    arrays = sum(value.nbytes for episode in split.episodes for value in episode.values())
    needed = int(OUTPUT_FACTOR * arrays) + OUTPUT_PER_EPISODE * len(split.episodes) + OUTPUT_MARGIN
    place = folder
    while not place.exists():
        place = place.parent
    free = shutil.disk_usage(place).free
    if free < needed:
        raise UserError(f"no space left on device at {place} for {Path(path).name}'s {len(split.episodes):,} episodes "
                        f"(about {needed / 1e6:,.1f} MB needed, {free / 1e6:,.1f} MB free): free space and rerun.")
