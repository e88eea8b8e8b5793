"""Online evaluation: many seeded episodes at once, one batched policy call per step.

Every (target return, episode) pair is one environment in a single batch, so a model is
called once per time step however many targets and episodes are evaluated. Episodes all
start together; an environment that finishes drops out of the batch. Episode i of every
target is reset with seed + i whatever the batching (`EvalSettings.parallel`), and each
episode keeps its own left-padded context window, so batching changes nothing but float
rounding (tests/test_evaluation.py runs the same episodes one at a time).

A non-finite observation or action stops the rollout (one check of the batch per step), naming
the run, the episode and the step: a NaN would otherwise reach MuJoCo and come back as a score.

A tqdm bar on stderr counts the finished episodes, like training's bar counts steps; its postfix
names the step the batch is at, since batched episodes of a task without early termination all end
together. Inside training's bar (an intermediate evaluation) it is cleared when done.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from sdmb.core.errors import UserError
from sdmb.data.envs import make_env
from sdmb.data.noise import episode_noise
from sdmb.data.tasks import Task
from sdmb.models.methods import PolicyModel
from sdmb.models.spiking import FiringRateRecorder
from sdmb.running.trajectories import Normalization


@dataclass(frozen=True)
class EvalSettings:
    episodes: int
    seed: int  # episode i of every target is reset with seed + i: the same starts for every target
    parallel: int | None = None  # episodes stepped together: None = all (target, episode) pairs; 1 = one at a time
    obs_noise: float = 0.0  # Gaussian noise on what the policy observes, times each dimension's dataset std (sdmb/data/noise.py)
    # Episodes end (truncated) after this many steps; None: the task's own time limit. Only a
    # miniature profile sets it (params.yaml `paper-mini`): its scores are then not D4RL's scale.
    max_episode_steps: int | None = None

    def __post_init__(self) -> None:
        if self.parallel is not None and self.parallel < 1:
            raise ValueError(f"parallel must be None or >= 1, got {self.parallel}")
        if self.obs_noise < 0:
            raise ValueError(f"obs_noise must be >= 0, got {self.obs_noise}")


class NonFiniteRollout(UserError):
    """An observation or action became NaN or infinite during an evaluation rollout."""


class _NonFinite(Exception):
    """Raised inside the batched loop: which episode of the chunk, at which step, what was not finite."""

    def __init__(self, episode: int, step: int, what: str):
        super().__init__(episode, step, what)
        self.episode, self.step, self.what = episode, step, what


def _require_finite(values: np.ndarray, live: np.ndarray, step: int, what: str) -> None:
    """values [m, ...]: row j belongs to episode live[j] of the chunk."""
    if not np.isfinite(values).all():
        row = np.flatnonzero(~np.isfinite(values).reshape(len(values), -1).all(1))[0]
        raise _NonFinite(int(live[row]), step, what)


def episode_seeds(settings: EvalSettings) -> list[int]:
    return [settings.seed + i for i in range(settings.episodes)]


@torch.no_grad()
def rollout(
    model: PolicyModel,
    task: Task,
    normalization: Normalization,
    targets: list[float | None],
    settings: EvalSettings,
    reference: tuple[float, float],
    device: torch.device | str = "cpu",
    firing_rates: dict | None = None,
    run: str = "the policy",
    show_progress: bool = True,
) -> list[dict]:
    """Run `settings.episodes` episodes per target; one result dict per target.

    With `firing_rates` (a dict), the LIF layers' rates over the whole rollout are recorded
    into it; target None means an unconditioned policy (BC). `run` names the policy in the
    NonFiniteRollout a NaN observation or action raises; show_progress: the episodes' bar on stderr.
    """
    model.eval()
    horizon = min(task.max_episode_steps, settings.max_episode_steps or task.max_episode_steps)
    jobs = [(ti, seed) for ti in range(len(targets)) for seed in episode_seeds(settings)]
    chunk = settings.parallel or len(jobs)
    returns, lengths = np.zeros(len(jobs)), np.zeros(len(jobs), dtype=int)
    recorder = _recorder(model, firing_rates)
    bar = tqdm(total=len(jobs), desc=f"evaluate {run}", unit="episode", mininterval=2, leave=None,
               disable=not show_progress)
    with recorder, bar:
        for first in range(0, len(jobs), chunk):
            part = slice(first, first + chunk)
            starts = [(targets[ti] or 0.0) / task.return_scale for ti, _ in jobs[part]]
            try:
                returns[part], lengths[part] = _episodes(
                    model, task, normalization, starts, [seed for _, seed in jobs[part]], device, settings.obs_noise, horizon,
                    bar,
                )
            except _NonFinite as fault:
                ti, seed = jobs[first + fault.episode]
                at_target = "" if targets[ti] is None else f" at target {targets[ti]}"
                raise NonFiniteRollout(
                    f"{run} met a non-finite {fault.what} at step {fault.step} of episode {seed - settings.seed}"
                    f"{at_target} (reset seed {seed}): its checkpoint or dataset holds NaN or infinite values; "
                    "check the dataset and retrain the run."
                ) from None
    if firing_rates is not None:
        firing_rates.update(recorder.rates())

    results = []
    for ti, target in enumerate(targets):
        rows = [i for i, (tj, _) in enumerate(jobs) if tj == ti]
        normalized = [task.normalized_score(returns[i], reference) for i in rows]
        results.append(
            {
                "target": target,
                "returns": returns[rows].tolist(),
                "lengths": lengths[rows].tolist(),
                "normalized": normalized,
                "normalized_mean": float(np.mean(normalized)),
                "return_mean": float(np.mean(returns[rows])),
            }
        )
    return results


def _episodes(
    model: PolicyModel,
    task: Task,
    normalization: Normalization,
    start_returns: list[float],  # scaled return-to-go each episode starts from
    seeds: list[int],
    device: torch.device | str,
    obs_noise: float = 0.0,
    horizon: int | None = None,  # steps after which an episode is cut (None: the task's time limit)
    bar: tqdm | None = None,  # advanced by one per finished episode
) -> tuple[np.ndarray, np.ndarray]:
    """Step one environment per seed together until all are done -> (returns, lengths).

    With `obs_noise`, each episode's observations reach the policy with noise from its own
    seeded stream (sdmb.data.noise.episode_noise), so batching changes nothing here either.

    The histories of live episodes are the first rows of preallocated buffers, so each step's
    windows are views (no gather); when episodes finish, the buffers are compacted once.
    """
    K, H, n = model.context_length, horizon or task.max_episode_steps, len(seeds)
    envs = [make_env(task) for _ in range(n)]
    obs = np.stack([env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)])
    noise = [episode_noise(seed, obs_noise) for seed in seeds]
    state_dim, action_dim = obs.shape[1], int(np.prod(envs[0].action_space.shape))

    # Histories with K-1 steps of left padding, so every window is a plain slice.
    states = torch.zeros(n, H + K, state_dim, device=device)
    actions = torch.zeros(n, H + K, action_dim, device=device)
    rtg = torch.zeros(n, H + K, 1, device=device)
    timesteps = torch.zeros(n, H + K, dtype=torch.long, device=device)
    mask = torch.zeros(n, H + K, device=device)
    rtg[:, K - 1, 0] = torch.tensor(start_returns, device=device)
    scale = task.return_scale

    returns, lengths = np.zeros(n), np.zeros(n, dtype=int)
    live = np.arange(n)  # live[j] = the episode whose history is row j of the buffers
    for t in range(H):
        m, pos, window = len(live), t + K - 1, slice(t, t + K)  # pos: this step's slot in the padded history
        seen = normalization.normalize_states(obs[live])
        _require_finite(seen, live, t, "observation")
        if obs_noise:
            seen = seen + np.stack([noise[i](seen.shape[1:]) for i in live])
        states[:m, pos] = torch.as_tensor(seen, dtype=torch.float32).to(device)
        timesteps[:m, pos] = t
        mask[:m, pos] = 1.0
        context = [b[:m, window].contiguous() for b in (states, actions, rtg, timesteps, mask)]  # [m, K, ...]
        action = model.act(*context).clamp(-1.0, 1.0)  # [m, A] in [-1, 1]
        actions[:m, pos] = action
        env_actions = normalization.unscale_actions(action.float().cpu().numpy())
        _require_finite(env_actions, live, t, "action")
        rewards, done = np.zeros(m), np.zeros(m, dtype=bool)
        for j, i in enumerate(live):
            obs_i, rewards[j], terminated, truncated, _ = envs[i].step(env_actions[j])
            obs[i], done[j] = obs_i, terminated or truncated
        returns[live] += rewards
        lengths[live] += 1
        rtg[:m, pos + 1, 0] = rtg[:m, pos, 0] - torch.as_tensor(rewards, dtype=torch.float32).to(device) / scale
        if bar is not None:
            bar.set_postfix_str(f"step {t + 1}/{H}", refresh=False)
            bar.update(int(done.sum()) if t + 1 < H else m)  # update(0) still redraws once mininterval has passed
        if done.any():
            keep = np.flatnonzero(~done)
            live = live[keep]
            if not len(live):
                break
            rows = torch.as_tensor(keep, device=device)
            for buffer in (states, actions, rtg, timesteps, mask):  # the live rows first, in order
                buffer[: len(keep)] = buffer[rows]
    for env in envs:
        env.close()
    return returns, lengths


class _NoRecorder(contextlib.nullcontext):
    def rates(self) -> dict:
        return {}


def _recorder(model: PolicyModel, firing_rates: dict | None):
    if firing_rates is None:
        return _NoRecorder()
    return FiringRateRecorder(model)
