"""Where a task's data come from: the dataset sources a profile lists, tried in its order.

Each source makes `data/<task>/` (sdmb/data/datasets.py records it) or says why it cannot: a local
copy, D4RL's own files (sdmb/data/d4rl.py), Minari's published datasets, a stand-in
(sdmb/data/standins.py) or the D4RL protocol run here (sdmb/data/behaviour.py). The sources build on the
storage in sdmb/data/datasets.py, and this module on them, so the imports run one way.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import socket
import threading
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import minari

from sdmb.core.errors import UserError
from sdmb.core.io import atomic_path, read_json
from sdmb.core.layout import DATASET_INFO
from sdmb.core.schema import SOURCES
from sdmb.data import d4rl
from sdmb.data.behaviour import GenerationConfig, generate_task_datasets
from sdmb.data.d4rl import minari_record
from sdmb.data.datasets import as_task, dataset_hash, minari_root, record_dataset, task_dir
from sdmb.data.standins import make_standin
from sdmb.data.tasks import STANDIN_SOURCE, Task

log = logging.getLogger(__name__)

# How long to wait for huggingface.co before treating the machine as offline.
REACHABILITY_TIMEOUT_S = 3.0


class _Unavailable(Exception):
    """A source cannot supply the dataset; the message says why (it ends up in the UserError)."""


def prepare_dataset(
    task: Task | str,
    data_root: Path,
    sources: list[str],
    generation: GenerationConfig,
    behaviour_root: Path,
) -> dict[str, Any]:
    """Make sure `data/<task>/` holds the task's data, trying `sources` in order; return dataset.json.

    "local": a complete copy is already there (dataset.json present and its hash matches);
    "d4rl": D4RL's own data: its v2 HDF5 file in D4RL's folder, converted (sdmb.data.d4rl), or for Adroit
            Minari's D4RL/ datasets;
    "minari": Minari's published datasets (found in the folder, else downloaded into it);
    "standin": a locally made stand-in in the published format (sdmb.data.standins), Adroit only;
    "generate": the D4RL protocol run here (sdmb.data.behaviour), when the task allows it.
    A stand-in already on disk is accepted only when "standin" is among `sources`.
    """
    task = as_task(task)
    unknown = [s for s in sources if s not in SOURCES]
    if unknown or not sources:
        raise UserError(f"unknown dataset sources {unknown or sources}: choose from {', '.join(SOURCES)}.")
    folder = task_dir(task, data_root)
    attempts = {"local": _from_local, "d4rl": _from_d4rl, "minari": _from_minari, "standin": _from_standin, "generate": _from_generation}
    reasons = []
    for source in sources:
        try:
            info = attempts[source](task, folder, generation, Path(behaviour_root))
            if info.get("source") == STANDIN_SOURCE and "standin" not in sources:
                raise _Unavailable(f"{folder} holds a {STANDIN_SOURCE}, which only a profile listing the 'standin' source accepts")
            return info
        except _Unavailable as why:
            log.info("%s: source %s unavailable: %s", task.name, source, why)
            reasons.append(f"{source}: {why}")
    raise UserError(
        f"no source could supply the dataset of task '{task.name}' ({'; '.join(reasons)}): "
        f"{fetch_hint(task, Path(data_root))} and rerun `sdmb dataset {task.name}`."
    )


def fetch_hint(task: Task, data_root: Path) -> str:
    """The command that fetches the task's data on a machine that is online."""
    if not task.minari_ids:
        return f"allow the 'generate' source for {task.name} (Minari publishes no {task.quality} dataset)"
    folder = task_dir(task, data_root)
    downloads = " && ".join(f"minari download {i}" for i in task.minari_ids)
    return f'fetch it with `pip install "minari[hf]" && export MINARI_DATASETS_PATH={folder} && {downloads}`'


def _from_local(task: Task, folder: Path, generation: GenerationConfig, behaviour_root: Path) -> dict[str, Any]:
    info_path = folder / DATASET_INFO
    if not info_path.exists():
        raise _Unavailable(f"{info_path} does not exist")
    info = read_json(info_path)
    ids = info.get("ids", [])
    if not all((folder / i).is_dir() for i in ids):
        raise _Unavailable(f"{folder} lacks some of {ids}")
    if dataset_hash(folder, ids) != info.get("sha256"):
        log.warning("%s: the data in %s no longer match dataset.json; preparing it again", task.name, folder)
        raise _Unavailable(f"the data in {folder} do not match the hash in dataset.json")
    if info.get("source") in ("generated", STANDIN_SOURCE) and info["generation"]["config"] != generation.as_dict():
        raise _Unavailable(f"{folder} was generated with different generation settings")
    return info


def _from_d4rl(task: Task, folder: Path, generation: GenerationConfig, behaviour_root: Path) -> dict[str, Any]:
    if d4rl.in_minari(task):  # Adroit: D4RL's v2 data are Minari's D4RL/ datasets
        return _from_minari(task, folder, generation, behaviour_root)
    path = d4rl.dataset_dir() / d4rl.file_name(task)
    if not path.is_file():
        raise _Unavailable(f"{path} does not exist (D4RL's folder: ${d4rl.DATASET_DIR_VARIABLE}, else {d4rl.DEFAULT_DATASET_DIR})")
    return d4rl.import_file(path, task, folder)


def _from_minari(task: Task, folder: Path, generation: GenerationConfig, behaviour_root: Path) -> dict[str, Any]:
    if not task.minari_ids:
        raise _Unavailable(f"Minari publishes no {task.quality} dataset of {task.domain}")
    missing = [i for i in task.minari_ids if not (folder / i / "data").is_dir()]
    offline = False
    if missing:
        if importlib.util.find_spec("huggingface_hub") is None:
            raise _Unavailable('downloading needs `pip install "minari[hf]"`')
        offline = not minari_reachable()
        if offline:
            raise _Unavailable("huggingface.co cannot be reached")
    with minari_root(folder, offline=offline):
        for dataset_id in task.minari_ids:
            try:
                data = minari.load_dataset(dataset_id, download=True)
            except Exception as error:  # network, hub and version errors all mean "not from here"
                raise _Unavailable(f"minari could not supply {dataset_id}: {error}") from error
            if STANDIN_SOURCE in str(data.storage.metadata.get("algorithm_name", "")):  # never pass one off as published
                raise _Unavailable(f"{folder / dataset_id} is a {STANDIN_SOURCE}, not Minari's published data: delete {folder} to download it")
    return record_dataset(task, folder, list(task.minari_ids), source="minari" if missing else "local",
                          extra=minari_record(task))


def _from_generation(task: Task, folder: Path, generation: GenerationConfig, behaviour_root: Path) -> dict[str, Any]:
    if not task.generatable:
        raise _Unavailable(f"{task.quality} data derive from human demonstrations and cannot be generated")
    with atomic_path(folder) as tmp:
        made = generate_task_datasets(task, tmp, behaviour_root, generation)
        extra = {"expert_level": made["expert_level"]} if "expert_level" in made else None
        info = record_dataset(task, tmp, made["ids"], "generated", made["reference"], made["generation"], extra)
    return info


def _from_standin(task: Task, folder: Path, generation: GenerationConfig, behaviour_root: Path) -> dict[str, Any]:
    if task.suite != "adroit":
        raise _Unavailable("stand-ins exist only for the Adroit tasks")
    with atomic_path(folder) as tmp:
        made = make_standin(task, tmp, steps=generation.dataset_steps, seed=generation.seed)
        info = record_dataset(task, tmp, list(task.minari_ids), STANDIN_SOURCE,
                              generation={**made, "config": generation.as_dict()})
    return info


def minari_reachable(timeout: float = REACHABILITY_TIMEOUT_S) -> bool:
    """Whether Minari's remote, the Hugging Face hub, answers a TCP connection within `timeout` seconds.

    Checked up front because a blocked machine otherwise waits ~23 s in huggingface_hub's
    retries; the DNS lookup runs in a thread so that it, too, is bounded by `timeout`.
    """
    if os.environ.get("HF_HUB_OFFLINE", "").lower() in ("1", "true", "yes"):
        return False
    host = urlparse(os.environ.get("HF_ENDPOINT", "https://huggingface.co")).hostname or "huggingface.co"
    answer: list[bool] = []

    def connect() -> None:
        try:
            socket.create_connection((host, 443), timeout=timeout).close()
            answer.append(True)
        except OSError:
            answer.append(False)

    probe = threading.Thread(target=connect, daemon=True)
    probe.start()
    probe.join(timeout)
    return bool(answer and answer[0])
