"""Context windows on hand-made trajectories: exact returns-to-go, padding, masks, sampling."""

import numpy as np
import pytest
import torch

from sdmb.running.trajectories import Normalization, TrajectorySampler, compute_normalization, returns_to_go


def _trajectories():
    return [
        {  # length 3
            "observations": np.array([[0.0, 10.0], [1.0, 11.0], [2.0, 12.0]], dtype=np.float32),
            "actions": np.array([[-2.0], [0.0], [2.0]], dtype=np.float32),
            "rewards": np.array([1.0, 2.0, 3.0]),
        },
        {  # length 2
            "observations": np.array([[3.0, 13.0], [4.0, 14.0]], dtype=np.float32),
            "actions": np.array([[1.0], [-1.0]], dtype=np.float32),
            "rewards": np.array([5.0, 7.0]),
        },
    ]


def _sampler(K=3, scale=10.0):
    trajs = _trajectories()
    norm = compute_normalization(trajs, action_low=[-2.0], action_high=[2.0])
    return TrajectorySampler(trajs, norm, K, scale, max_timestep=1000), norm


def test_returns_to_go_are_exact():
    np.testing.assert_allclose(returns_to_go(np.array([1.0, 2.0, 3.0])), [6.0, 5.0, 3.0])


def test_window_at_trajectory_start_is_left_padded_with_mask():
    sampler, _ = _sampler()
    batch = sampler.window(torch.tensor([0]))  # first step of the first trajectory
    assert batch.mask.tolist() == [[0.0, 0.0, 1.0]]
    assert batch.returns_to_go[0, :, 0].tolist() == pytest.approx([0.0, 0.0, 0.6])
    assert batch.timesteps.tolist() == [[0, 0, 0]]
    assert torch.all(batch.states[0, :2] == 0) and torch.all(batch.actions[0, :2] == 0)


def test_window_never_crosses_into_the_previous_trajectory():
    sampler, norm = _sampler()
    batch = sampler.window(torch.tensor([4]))  # second step of the second trajectory
    assert batch.mask.tolist() == [[0.0, 1.0, 1.0]]
    assert batch.returns_to_go[0, :, 0].tolist() == pytest.approx([0.0, 1.2, 0.7])
    assert batch.timesteps.tolist() == [[0, 0, 1]]
    assert batch.rewards.tolist() == [[0.0, 5.0, 7.0]]
    expected = norm.normalize_states(np.array([[3.0, 13.0], [4.0, 14.0]]))
    np.testing.assert_allclose(batch.states[0, 1:].numpy(), expected, rtol=1e-5)


def test_full_window_and_action_scaling():
    sampler, _ = _sampler()
    batch = sampler.window(torch.tensor([2]))
    assert batch.mask.tolist() == [[1.0, 1.0, 1.0]]
    assert batch.returns_to_go[0, :, 0].tolist() == pytest.approx([0.6, 0.5, 0.3])
    assert batch.actions[0, :, 0].tolist() == pytest.approx([-1.0, 0.0, 1.0])  # [-2, 2] -> [-1, 1]
    assert batch.timesteps.tolist() == [[0, 1, 2]]


def test_normalization_statistics_and_action_round_trip():
    _, norm = _sampler()
    np.testing.assert_allclose(norm.state_mean, [2.0, 12.0], rtol=1e-6)
    np.testing.assert_allclose(norm.state_std, [np.sqrt(2.0) + 1e-6] * 2, rtol=1e-5)
    actions = np.array([[-2.0], [0.5], [2.0]])
    np.testing.assert_allclose(norm.unscale_actions(norm.scale_actions(actions)), actions, rtol=1e-6)
    restored = Normalization.from_dict(norm.to_dict())
    np.testing.assert_allclose(restored.state_std, norm.state_std)


def test_sampling_is_proportional_to_trajectory_length():
    sampler, _ = _sampler(K=1)
    batch = sampler.sample(30_000, torch.Generator().manual_seed(0))
    from_first = (batch.timesteps[:, -1] <= 2) & (batch.rewards[:, -1] <= 3.0)
    assert from_first.float().mean().item() == pytest.approx(3 / 5, abs=0.02)
    assert torch.all(batch.mask == 1)


def test_sampling_is_seeded():
    sampler, _ = _sampler()
    a = sampler.sample(16, torch.Generator().manual_seed(3))
    b = sampler.sample(16, torch.Generator().manual_seed(3))
    assert torch.equal(a.states, b.states) and torch.equal(a.timesteps, b.timesteps)
