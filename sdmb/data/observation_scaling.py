"""A behaviour policy's observation scaling, kept as plain data beside its policy zip.

rl-zoo's tuned MuJoCo PPO settings learn under SB3's `VecNormalize` (`normalize: true`): the
policy sees observations scaled by running statistics, so it acts well only on observations
scaled the same way. VecNormalize saves itself by pickling the whole wrapper, which loaders here
never read (sdmb.data.policy_zip); what acting needs is four numbers per dimension and two
constants, so each checkpoint's statistics are written as JSON, hashed with the policy in
training.json, and applied whenever that policy acts (its evaluations and its rollouts).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdmb.core.integrity import CorruptArtifact
from sdmb.core.io import read_json, write_json


def scaling_file(part: str) -> str:
    """The statistics' file beside `<part>.zip`."""
    return f"{part}.scaling.json"


@dataclass(frozen=True)
class ObservationScaler:
    """VecNormalize's observation transform, frozen: clip((obs - mean) / sqrt(var + epsilon), -clip, clip)."""

    mean: np.ndarray
    var: np.ndarray
    epsilon: float
    clip: float

    @classmethod
    def of(cls, model) -> "ObservationScaler | None":
        """The statistics the learner acts with now, or None where it learns on raw observations."""
        venv = model.get_vec_normalize_env() if hasattr(model, "get_vec_normalize_env") else None
        if venv is None or not venv.norm_obs:
            return None
        return cls(venv.obs_rms.mean.copy(), venv.obs_rms.var.copy(), float(venv.epsilon), float(venv.clip_obs))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        scaled = (np.asarray(obs, dtype=np.float64) - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(scaled, -self.clip, self.clip).astype(np.float32)  # VecNormalize's dtype

    def save(self, path: Path) -> None:
        write_json(path, {"mean": self.mean.tolist(), "var": self.var.tolist(), "epsilon": self.epsilon,
                          "clip": self.clip})

    @classmethod
    def load(cls, path: Path, dims: int, restore: str) -> "ObservationScaler":
        """The statistics of `path` for observations of `dims` dimensions; anything else is refused."""
        data = read_json(path)
        try:
            mean, var = (np.asarray(data[key], dtype=np.float64) for key in ("mean", "var"))
            epsilon, clip = float(data["epsilon"]), float(data["clip"])
        except (KeyError, TypeError, ValueError):
            raise CorruptArtifact(f"{path} is not a policy's observation scaling (mean, var, epsilon, clip): {restore}.") from None
        if mean.shape != (dims,) or var.shape != (dims,) or not (np.all(np.isfinite(mean)) and np.all(var >= 0)
                                                                   and epsilon > 0 and clip > 0):
            raise CorruptArtifact(f"{path} holds no valid statistics for this task's {dims}-dimensional observations "
                                  f"(it has {mean.size} means, {var.size} variances): {restore}.")
        return cls(mean, var, epsilon, clip)
