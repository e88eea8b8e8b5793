"""Making the real environments: MuJoCo v5 from Gymnasium, Adroit v1 from gymnasium-robotics."""

from __future__ import annotations

import warnings

import gymnasium as gym

from sdmb.data.tasks import Task

_ROBOTICS_REGISTERED = False


def _register_robotics() -> None:
    global _ROBOTICS_REGISTERED
    if not _ROBOTICS_REGISTERED:
        with warnings.catch_warnings():
            # gymnasium-robotics warns on import that the *Dense* Adroit rewards changed in 1.2.1;
            # the sparse-reward v1 tasks used here are the ones D4RL's Adroit datasets were made on.
            warnings.simplefilter("ignore")
            import gymnasium_robotics

            gym.register_envs(gymnasium_robotics)
        _ROBOTICS_REGISTERED = True


def make_env(task: Task, max_episode_steps: int | None = None) -> gym.Env:
    """The task's environment with its episode length (the smoke task shortens it), or `max_episode_steps`."""
    if task.suite == "adroit":
        _register_robotics()
    return gym.make(task.env_id, max_episode_steps=max_episode_steps or task.max_episode_steps)
