"""Context windows over offline trajectories, shared by every method.

All trajectories are concatenated into flat tensors on the training device, so a batch is
a handful of vectorised gathers (no Python loop over the batch), on CPU or GPU alike.

Sampling departs slightly from the DT reference (`gym/experiment.py`), which picks a start
index and pads short windows at trajectory ends: here the window's *last* step is drawn
uniformly over all transitions (so trajectories are drawn in proportion to their length) and
the window reaches back K-1 steps, left-padded at the trajectory start. Left padding then
appears exactly where it does during evaluation: at the start of an episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sdmb.models.methods import Batch


@dataclass(frozen=True)
class Normalization:
    """Dataset statistics a policy needs at evaluation: stored in every checkpoint."""

    state_mean: np.ndarray  # [state_dim]
    state_std: np.ndarray  # [state_dim]
    action_low: np.ndarray  # [action_dim]
    action_high: np.ndarray  # [action_dim]

    def normalize_states(self, states):
        return (states - self.state_mean) / self.state_std

    def scale_actions(self, actions):
        """Environment actions -> [-1, 1]."""
        return 2.0 * (actions - self.action_low) / (self.action_high - self.action_low) - 1.0

    def unscale_actions(self, actions):
        """[-1, 1] -> environment actions."""
        return self.action_low + 0.5 * (actions + 1.0) * (self.action_high - self.action_low)

    def to_dict(self) -> dict:
        return {k: np.asarray(v, dtype=np.float64).tolist() for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, data: dict) -> "Normalization":
        return cls(**{k: np.asarray(v, dtype=np.float32) for k, v in data.items()})


def returns_to_go(rewards: np.ndarray) -> np.ndarray:
    """Undiscounted reward-to-go at each step (DT uses discount 1)."""
    return np.cumsum(rewards[::-1])[::-1].copy()


def compute_normalization(trajectories: list[dict], action_low, action_high) -> Normalization:
    states = np.concatenate([t["observations"] for t in trajectories]).astype(np.float64)
    return Normalization(
        state_mean=states.mean(0).astype(np.float32),
        state_std=(states.std(0) + 1e-6).astype(np.float32),
        action_low=np.asarray(action_low, dtype=np.float32),
        action_high=np.asarray(action_high, dtype=np.float32),
    )


class TrajectorySampler:
    """Draws `Batch`es of K-step windows from a list of trajectories."""

    def __init__(
        self,
        trajectories: list[dict],
        normalization: Normalization,
        context_length: int,
        return_scale: float,
        max_timestep: int,
        device: torch.device | str = "cpu",
    ):
        if not trajectories:
            raise ValueError("no trajectories to sample from")
        self.context_length = context_length
        lengths = np.array([len(t["rewards"]) for t in trajectories])
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        as_tensor = lambda a, dtype=torch.float32: torch.as_tensor(np.asarray(a), dtype=dtype, device=device)  # noqa: E731
        states = np.concatenate([t["observations"] for t in trajectories])
        actions = np.concatenate([t["actions"] for t in trajectories])
        rewards = np.concatenate([t["rewards"] for t in trajectories])
        rtg = np.concatenate([returns_to_go(np.asarray(t["rewards"], dtype=np.float64)) for t in trajectories])
        clipped = np.clip(actions, normalization.action_low, normalization.action_high)
        self.states = as_tensor(normalization.normalize_states(states))  # [N, S]
        self.actions = as_tensor(normalization.scale_actions(clipped))  # [N, A]
        self.rewards = as_tensor(rewards)  # [N]
        self.rtg = as_tensor(rtg / return_scale)  # [N]
        self.traj_start = as_tensor(np.repeat(starts, lengths), torch.long)  # [N]: first index of its trajectory
        self.timesteps_all = as_tensor(np.concatenate([np.arange(n) for n in lengths]).clip(max=max_timestep - 1), torch.long)
        self.num_transitions = int(lengths.sum())
        self.device = device

    def window(self, ends: torch.Tensor) -> Batch:
        """The K-step windows that end at the given flat indices."""
        K = self.context_length
        offsets = torch.arange(-K + 1, 1, device=ends.device)  # [K]
        idx = ends[:, None] + offsets[None, :]  # [B, K]
        valid = idx >= self.traj_start[ends][:, None]  # [B, K]: inside the same trajectory
        idx = torch.where(valid, idx, ends[:, None])  # padded slots read a real row, then get zeroed
        mask = valid.float()
        return Batch(
            states=self.states[idx] * mask[..., None],
            actions=self.actions[idx] * mask[..., None],
            rewards=self.rewards[idx] * mask,
            returns_to_go=(self.rtg[idx] * mask)[..., None],
            timesteps=torch.where(valid, self.timesteps_all[idx], torch.zeros_like(idx)),
            mask=mask,
        )

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        ends = torch.randint(self.num_transitions, (batch_size,), generator=generator).to(self.device)
        return self.window(ends)
