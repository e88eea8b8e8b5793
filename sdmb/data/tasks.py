"""The task registry: every task of the paper plus the tiny smoke task.

Facts, not tunables: the Gymnasium environment, where the dataset comes from, the D4RL
reference returns for the normalised score, and the return-to-go targets of the reference
implementations (DT's `gym/experiment.py`, DSFormer's configs). Profiles in params.yaml pick
which tasks run.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from typing import Any

from sdmb.core.errors import UserError, unknown

# D4RL reference returns (d4rl/infos.py): (random policy, expert policy).
D4RL_REFERENCE = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "pen": (96.262799, 3076.8331),
    "door": (-56.512833, 2880.5693),
    "hammer": (-274.856578, 12794.1348),
    "relocate": (-6.425911, 4233.8778),
}

@dataclass(frozen=True)
class D4RLStats:
    """What D4RL's own dataset of a task holds: the targets a locally generated dataset is calibrated to."""

    return_mean: float  # mean undiscounted return of the dataset's episodes
    episodes: int  # episodes, a last unfinished one included
    steps: int | None  # transitions; None where no source gives them exactly
    source: str  # where each figure was read
    # The spread of the finished episodes' returns, where it has been measured (the tables show it beside
    # the data's own); not part of dataset.json's record, which the datasets' calibration reads.
    return_std: float | None = None
    return_min: float | None = None
    return_max: float | None = None
    spread_source: str = ""

    def as_dict(self, reference: tuple[float, float]) -> dict:
        """dataset.json's `d4rl` record: the figures and the mean normalised with `reference`."""
        low, high = reference
        return {
            "return_mean": self.return_mean,
            "normalized_mean": 100.0 * (self.return_mean - low) / (high - low),
            "episodes": self.episodes,
            "steps": self.steps,
            "source": self.source,
        }


_D4RL_SOURCE = (
    "episodes: TensorFlow Datasets' catalog of the D4RL v2 files (tensorflow/datasets@57fd938, "
    "docs/catalog/d4rl_mujoco_hopper.md, d4rl_mujoco_hopper/v2-{quality}, Splits 'train'); steps: the v2 file's "
    "transitions (D4RL: medium = 1M samples); return mean: the v2 file's episodes as DT's reference loader reads "
    "them (kzl/decision-transformer gym/experiment.py, 'Average return'), not found in a citable table here"
)
_LOADER_OUTPUT = ("DT's loader run on the v2 file, as printed in SiliHuang-ai/IDT@96e81ac gym/data/download_d4rl_datasets.py "
                  "(its closing output, lines 64-99: the finished episodes' returns)")
_LOADER_SOURCE = (
    "episodes: TensorFlow Datasets' catalog of the D4RL v2 files (tensorflow/datasets@57fd938, "
    "d4rl_mujoco_{domain}/v2-{quality}, Splits 'train'); steps: the v2 file's transitions; return mean: "
    + _LOADER_OUTPUT
)


def _spread(std: float, low: float, high: float) -> dict:
    return {"return_std": std, "return_min": low, "return_max": high, "spread_source": _LOADER_OUTPUT}


# D4RL v2 dataset statistics, (domain, quality) -> (mean return, episodes, steps). Only the tasks whose
# three figures could be checked are listed (medium-expert, whose mean no source prints, is not); the others
# carry none (docs/DECISIONS.md).
D4RL_DATASETS = {
    # 2187 = 2186 finished episodes (what d4rl.sequence_dataset yields; issue 26 gives 2186 and returns with std 379,
    # min 316, max 3222) + the unfinished last one (sdmb/data/d4rl.py checks imported files against these).
    ("hopper", "medium"): D4RLStats(1422.06, 2187, 1_000_000, _D4RL_SOURCE.format(quality="medium"),
                                    return_std=379.0, return_min=316.0, return_max=3222.0,
                                    spread_source="the 2186 finished episodes of hopper_medium-v2.hdf5, as issue 26 measured them"),
    ("hopper", "medium-replay"): D4RLStats(467.30, 2041, 402_000, _D4RL_SOURCE.format(quality="medium-replay"),
                                           **_spread(511.03, -1.44, 3192.93)),
    ("hopper", "expert"): D4RLStats(3511.36, 1028, 1_000_000, _LOADER_SOURCE.format(domain="hopper", quality="expert"),
                                    **_spread(328.59, 1645.28, 3759.08)),
    ("walker2d", "medium"): D4RLStats(2852.09, 1191, 1_000_000, _LOADER_SOURCE.format(domain="walker2d", quality="medium"),
                                      **_spread(1095.44, -6.61, 4226.94)),
    ("walker2d", "medium-replay"): D4RLStats(682.70, 1093, 302_000,
                                             _LOADER_SOURCE.format(domain="walker2d", quality="medium-replay"),
                                             **_spread(895.96, -50.20, 4132.00)),
    ("walker2d", "expert"): D4RLStats(4920.51, 1001, 1_000_000, _LOADER_SOURCE.format(domain="walker2d", quality="expert"),
                                      **_spread(136.39, 763.42, 5011.69)),
    ("halfcheetah", "medium"): D4RLStats(4770.33, 1000, 1_000_000,
                                         _LOADER_SOURCE.format(domain="halfcheetah", quality="medium"),
                                         **_spread(355.75, -310.23, 5309.38)),
    ("halfcheetah", "medium-replay"): D4RLStats(3093.29, 202, 202_000,
                                                _LOADER_SOURCE.format(domain="halfcheetah", quality="medium-replay"),
                                                **_spread(1680.69, -638.49, 4985.14)),
    ("halfcheetah", "expert"): D4RLStats(10656.43, 1000, 1_000_000,
                                         _LOADER_SOURCE.format(domain="halfcheetah", quality="expert"),
                                         **_spread(441.68, 2045.83, 11252.04)),
}

# D4RL's medium-expert v2 file is its medium file cut after the last finished episode, then its expert file
# (D4RL scripts/generation/mujoco/stitch_dataset.py). TensorFlow Datasets' catalog counts its episodes
# (tensorflow/datasets docs/catalog/d4rl_mujoco_<domain>.md, v2-medium-expert, Splits 'train'): each is the
# expert file's count plus the medium file's finished episodes, which confirms that order.
_MEDIUM_EXPERT_EPISODES = {"hopper": 3214, "walker2d": 2191, "halfcheetah": 2000}


def stitched_medium_expert(domain: str) -> D4RLStats | None:
    """D4RL's medium-expert dataset of a domain, pooled from its medium and expert files' figures.

    No source prints them, so they are derived for the tables only: dataset.json's `d4rl` record, which
    calibration and the D4RL-file check read, stays None for medium-expert (D4RL_DATASETS lists no such task).
    """
    medium, expert = D4RL_DATASETS.get((domain, "medium")), D4RL_DATASETS.get((domain, "expert"))
    total = _MEDIUM_EXPERT_EPISODES.get(domain)
    if medium is None or expert is None or total is None:
        return None
    parts = ((total - expert.episodes, medium), (expert.episodes, expert))  # (episodes kept, figures)
    mean = sum(n * part.return_mean for n, part in parts) / total
    spread = {}
    if all(part.return_std is not None for _, part in parts):
        variance = sum(n * (part.return_std ** 2 + (part.return_mean - mean) ** 2) for n, part in parts) / total
        spread = {"return_std": math.sqrt(variance), "return_min": min(part.return_min for _, part in parts),
                  "return_max": max(part.return_max for _, part in parts),
                  "spread_source": "medium-expert: D4RL's medium and expert figures pooled (D4RL stitches the two "
                                   "files, scripts/generation/mujoco/stitch_dataset.py; episodes from TensorFlow "
                                   "Datasets' catalog)"}
    # Cut before an unfinished last episode, the medium file gives fewer steps than it holds, by an unpublished count.
    steps = medium.steps + expert.steps if parts[0][0] == medium.episodes else None
    source = (f"pooled from D4RL's {domain} medium and expert files' figures (mean weighted by episodes): D4RL "
              "concatenates the two (scripts/generation/mujoco/stitch_dataset.py); episodes: TensorFlow Datasets' "
              f"catalog (d4rl_mujoco_{domain}/v2-medium-expert)")
    return D4RLStats(mean, total, steps, source, **spread)


def pooled_figures(task: Task) -> D4RLStats | None:
    """D4RL's figures of a task that registers none but whose file D4RL stitches from two that do (medium-expert)."""
    if task.d4rl is None and task.suite == "mujoco" and task.quality == "medium-expert":
        return stitched_medium_expert(task.domain)
    return None


def d4rl_figures(task: Task) -> D4RLStats | None:
    """D4RL's dataset of a task as the tables show it beside the data: registered, or pooled for medium-expert."""
    return task.d4rl if task.d4rl is not None else pooled_figures(task)


ENV_IDS = {
    "hopper": "Hopper-v5",
    "halfcheetah": "HalfCheetah-v5",
    "walker2d": "Walker2d-v5",
    "pen": "AdroitHandPen-v1",
    "door": "AdroitHandDoor-v1",
    "hammer": "AdroitHandHammer-v1",
    "relocate": "AdroitHandRelocate-v1",
    "pendulum": "InvertedPendulum-v5",
}

# Return-to-go targets and scales. MuJoCo: DT's reference targets (scale 1000); DSFormer adds
# a middle target for halfcheetah and walker2d. Adroit: DSFormer's targets (door at scale 100).
TARGETS = {
    "hopper": ((3600.0, 1800.0), 1000.0),
    "halfcheetah": ((12000.0, 9000.0, 6000.0), 1000.0),
    "walker2d": ((5000.0, 4000.0, 2500.0), 1000.0),
    "pen": ((12000.0, 6000.0), 1000.0),
    "door": ((2000.0, 1000.0, 500.0), 100.0),
    "hammer": ((12000.0, 6000.0, 3000.0), 1000.0),
    "relocate": ((3000.0, 1000.0), 1000.0),
    "pendulum": ((200.0, 100.0), 100.0),
}

# dataset.json `source` of a dataset made by sdmb/data/standins.py in a published dataset's Minari format.
STANDIN_SOURCE = "locally made D4RL-format stand-in"

MUJOCO_QUALITIES = ("medium", "medium-replay", "medium-expert")
ADROIT_QUALITIES = ("expert", "human", "cloned")


@dataclass(frozen=True)
class Task:
    """One benchmark task: an environment and a dataset quality."""

    name: str  # e.g. "hopper-medium-replay"
    domain: str  # "hopper", "door", ...
    quality: str  # "medium", "medium-replay", "medium-expert", "expert", "human", "cloned"
    suite: str  # "mujoco", "adroit" or "smoke"
    env_id: str
    max_episode_steps: int
    targets: tuple[float, ...]
    return_scale: float
    # Minari ids that supply this task, combined in order (medium-expert = medium + expert).
    minari_ids: tuple[str, ...] = ()
    # Whether the harness can generate the dataset locally (D4RL protocol, SB3 behaviour policies).
    generatable: bool = True
    reference: tuple[float, float] | None = None  # D4RL (min, max); None: the dataset's own
    d4rl: D4RLStats | None = None  # D4RL's dataset of this task: what generated data are calibrated to
    paper_table: int | None = None  # the paper's table that reports this task
    tags: tuple[str, ...] = field(default_factory=tuple)
    parent: str | None = None  # a noisy task (sdmb/data/noise.py): the clean task its dataset is derived from
    noise: tuple = ()  # its sdmb.data.noise.NoiseSpec parts

    def normalized_score(self, ret: float, reference: tuple[float, float]) -> float:
        """D4RL's score: 100 * (return - random) / (expert - random)."""
        low, high = reference
        return 100.0 * (ret - low) / (high - low)


def _mujoco(domain: str, quality: str) -> Task:
    env = {"hopper": "hopper", "halfcheetah": "halfcheetah", "walker2d": "walker2d"}[domain]
    parts = {"medium": ("medium",), "medium-expert": ("medium", "expert"), "medium-replay": ()}[quality]
    targets, scale = TARGETS[domain]
    return Task(
        name=f"{domain}-{quality}",
        domain=domain,
        quality=quality,
        suite="mujoco",
        env_id=ENV_IDS[domain],
        max_episode_steps=1000,
        targets=targets,
        return_scale=scale,
        minari_ids=tuple(f"mujoco/{env}/{p}-v0" for p in parts),
        generatable=True,
        reference=D4RL_REFERENCE[domain],
        d4rl=D4RL_DATASETS.get((domain, quality)),
        paper_table=1,
    )


def _adroit(domain: str, quality: str) -> Task:
    targets, scale = TARGETS[domain]
    return Task(
        name=f"{domain}-{quality}",
        domain=domain,
        quality=quality,
        suite="adroit",
        env_id=ENV_IDS[domain],
        max_episode_steps=200 if domain != "pen" else 100,
        targets=targets,
        return_scale=scale,
        minari_ids=(f"D4RL/{domain}/{quality}-v2",),
        # Human demonstrations (and the BC policies cloned from them) cannot be made locally.
        generatable=quality == "expert",
        reference=D4RL_REFERENCE[domain],
        paper_table=2,
    )


def _smoke(quality: str) -> Task:
    targets, scale = TARGETS["pendulum"]
    return Task(
        name=f"pendulum-{quality}",
        domain="pendulum",
        quality=quality,
        suite="smoke",
        env_id=ENV_IDS["pendulum"],
        max_episode_steps=200,  # shortened from 1000 so that the smoke profile runs in minutes
        targets=targets,
        return_scale=scale,
        minari_ids=(),
        generatable=True,
        reference=None,
        paper_table=None,
    )


def _build_registry() -> dict[str, Task]:
    tasks = [_mujoco(d, q) for d in ("halfcheetah", "hopper", "walker2d") for q in MUJOCO_QUALITIES]
    tasks += [_adroit(d, q) for d in ("pen", "door", "hammer", "relocate") for q in ADROIT_QUALITIES]
    tasks += [_smoke(q) for q in ("medium", "medium-replay", "medium-expert")]
    return {t.name: t for t in tasks}


TASKS: dict[str, Task] = _build_registry()
PAPER_TASKS = tuple(name for name, t in TASKS.items() if t.paper_table is not None)


def get_task(name: str) -> Task:
    """A registered task, or a noisy task derived from one (`hopper-medium+obs0.1`, sdmb/data/noise.py)."""
    if "+" in name:
        return _noisy(name)
    if name not in TASKS:
        raise unknown("task", name, TASKS, ", optionally with noise parts (e.g. hopper-medium+obs0.1)")
    return TASKS[name]


# A noisy task's name: its clean parent's, then one part per kind of noise (sdmb/data/noise.py derives its data).
KINDS = {"obs": "observations", "act": "actions"}
_PART = re.compile(r"(obs|act)(\d+(?:\.\d+)?)")


@dataclass(frozen=True)
class NoiseSpec:
    kind: str  # "obs" or "act"
    level: float  # noise std as a fraction of each dimension's std in the parent dataset

    @property
    def part(self) -> str:
        return f"{self.kind}{self.level:g}"

    def as_dict(self) -> dict[str, Any]:
        return {"on": KINDS[self.kind], "level": self.level, "of": "each dimension's std in the parent dataset"}


def split_task_name(name: str) -> tuple[str, tuple[NoiseSpec, ...]]:
    """`hopper-medium+obs0.1+act0.2` -> ("hopper-medium", (obs 0.1, act 0.2)); a clean name -> (name, ())."""
    parent, *parts = name.split("+")
    specs = []
    for part in parts:
        match = _PART.fullmatch(part)
        if not match:
            raise UserError(f"task '{name}' has a noise part '{part}' that is not obs<level> or act<level> "
                            f"(e.g. {parent}+obs0.1): fix its name in params.yaml.")
        specs.append(NoiseSpec(match.group(1), float(match.group(2))))
    kinds = [s.kind for s in specs]
    if len(set(kinds)) != len(kinds):
        raise UserError(f"task '{name}' adds noise to the same data twice: keep one part per kind.")
    return parent, tuple(specs)


def _noisy(name: str) -> Task:
    """The parent's task under the derived name: same environment, targets and reference; made only from the parent."""
    parent_name, specs = split_task_name(name)
    parent = get_task(parent_name)
    return replace(parent, name=name, minari_ids=(), generatable=False, parent=parent.name, noise=specs,
                   tags=(*parent.tags, "noisy"))
