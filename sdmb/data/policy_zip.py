"""Loading a stable-baselines3 policy zip without running anything it carries.

SB3's `load` unpickles (cloudpickle) every entry of the zip's `data` JSON marked `:serialized:`:
the policy class, the spaces, the schedules, buffers of the learning run. A crafted zip can
therefore run code the moment it is loaded, whatever hash vouches for it. Here the `data` JSON is
read with zipfile and json first; every serialized entry must be one the harness knows, and it is
handed to SB3's own `load` through `custom_objects` as a value built here (the spaces from the
task's environment, the policy class from the algorithm, schedules as the constants the harness
trains with), so SB3 never unpickles one, and its load path, seeding and RNG use stay as they are.
Any other serialized entry refuses the file. The `.pth` members are state dicts, which SB3 2.9
reads with `torch.load(weights_only=True)`; a pickle there that asks for more is refused too.
"""

from __future__ import annotations

import inspect
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
from stable_baselines3.common.base_class import BaseAlgorithm

from sdmb.core.integrity import CorruptArtifact, not_plain_data
from sdmb.data.envs import make_env
from sdmb.data.tasks import Task

SERIALIZED = ":serialized:"
# The state of a learning run: SB3 saves it, acting does not read it (the learner rebuilds it in learn()).
LEARNING_STATE = ("_last_obs", "_last_episode_starts", "_last_original_obs", "ep_info_buffer", "ep_success_buffer")
# Chosen by SB3 itself from the spaces when None, as when the harness trained the policy.
DEFAULT_CLASSES = ("rollout_buffer_class", "replay_buffer_class")
# Schedules and frequencies: SB3 rebuilds each from its constant at setup (lr_schedule from learning_rate).
CONSTANTS = {"lr_schedule": "learning_rate", "clip_range": "clip_range", "clip_range_vf": "clip_range_vf",
             "train_freq": "train_freq"}


def load_policy(path: Path, algorithm: type[BaseAlgorithm], task: Task, hyperparameters: dict[str, Any],
                restore: str) -> BaseAlgorithm:
    """SB3's `algorithm.load(path)` with every serialized entry replaced by the harness's own value.

    The spaces come from the task's environment; `hyperparameters` are those the policy was trained
    with (generation settings), for the schedules; `restore` says how to get a good copy, for the message.
    """
    serialized = _serialized_entries(path, restore)
    env = make_env(task)
    known = _replacements(algorithm, env, hyperparameters)
    env.close()
    unknown = sorted(set(serialized) - set(known))
    if unknown:
        raise CorruptArtifact(f"{path} carries pickled entries the harness does not know ({', '.join(unknown)}), which "
                              f"could run code, so it was not loaded: {restore}.")
    try:
        return algorithm.load(path, device="cpu", custom_objects={key: known[key] for key in serialized})
    except pickle.UnpicklingError as error:  # a .pth member: SB3 reads them with torch.load(weights_only=True)
        raise not_plain_data(path, "policy zip", error, restore) from None


def _serialized_entries(path: Path, restore: str) -> list[str]:
    """The top-level entries of the zip's `data` JSON that SB3 would unpickle."""
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CorruptArtifact(f"{path} is not a stable-baselines3 policy zip ({error}): {restore}.") from None
    if not isinstance(data, dict):
        raise CorruptArtifact(f"{path} is not a stable-baselines3 policy zip (its data is not a JSON object): {restore}.")
    return [key for key, value in data.items() if isinstance(value, dict) and SERIALIZED in value]


def _replacements(algorithm: type[BaseAlgorithm], env: gym.Env, hyperparameters: dict[str, Any]) -> dict[str, Any]:
    """The value the harness builds for each serialized entry it knows."""
    defaults = {name: p.default for name, p in inspect.signature(algorithm.__init__).parameters.items()
                if p.default is not inspect.Parameter.empty}
    settings = {**defaults, **hyperparameters}
    return {
        "policy_class": algorithm.policy_aliases["MlpPolicy"],
        "observation_space": env.observation_space,
        "action_space": env.action_space,
        **{entry: settings[name] for entry, name in CONSTANTS.items() if name in settings},
        **dict.fromkeys(DEFAULT_CLASSES + LEARNING_STATE),
    }
