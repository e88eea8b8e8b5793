"""Online evaluation: batched rollouts equal one-at-a-time rollouts, seeded, normalised."""

import numpy as np
import pytest
import torch

from baselines.bc import BC, BCConfig
from baselines.dt import DecisionTransformer, DTConfig
from baselines.pssa import PSSA, PSSAConfig
from sdmb.data.envs import make_env
from sdmb.data.tasks import get_task
from sdmb.models.methods import Dims, PolicyModel
from sdmb.running.evaluation import EvalSettings, rollout
from sdmb.running.trajectories import Normalization

TASK = get_task("pendulum-medium")
REFERENCE = (0.0, 200.0)


def _normalization():
    return Normalization(
        state_mean=np.zeros(4, np.float32), state_std=np.ones(4, np.float32),
        action_low=np.array([-3.0], np.float32), action_high=np.array([3.0], np.float32),
    )


def _policy(seed=0) -> BC:
    torch.manual_seed(seed)
    return BC(BCConfig(hidden_dim=16), Dims(4, 1, TASK.max_episode_steps))


def _single_episode(model, seed):
    env = make_env(TASK)
    obs, _ = env.reset(seed=seed)
    total, steps, done = 0.0, 0, False
    while not done:
        with torch.no_grad():
            action = model(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
        obs, reward, terminated, truncated, _ = env.step(3.0 * action)
        total, steps, done = total + reward, steps + 1, terminated or truncated
    return total, steps


def test_batched_rollout_equals_one_episode_at_a_time():
    model = _policy()
    results = rollout(model, TASK, _normalization(), [None], EvalSettings(episodes=4, seed=7), REFERENCE)
    expected = [_single_episode(model, 7 + i) for i in range(4)]
    assert results[0]["returns"] == pytest.approx([r for r, _ in expected])
    assert results[0]["lengths"] == [n for _, n in expected]
    assert results[0]["normalized"] == pytest.approx([100 * r / 200.0 for r, _ in expected])


def _small_model(method: str):
    torch.manual_seed(0)
    dims = Dims(4, 1, TASK.max_episode_steps)
    if method == "dt":
        return DecisionTransformer(DTConfig(context_length=5, embed_dim=16, n_layer=1), dims)
    if method == "pssa":
        return PSSA(PSSAConfig(context_length=5, embed_dim=16, n_layer=1), dims)
    return _policy(seed=1)  # its episodes end at different steps


@pytest.mark.parametrize("method", ["bc", "dt", "pssa"])
def test_episodes_stepped_together_equal_episodes_one_at_a_time(method):
    """Same seeds, same windows: batching changes only float rounding (BLAS's matrix-vector path
    for a batch of one), so lengths and firing rates are equal and returns equal to ~1e-6."""
    model = _small_model(method)
    targets = [None] if method == "bc" else [150.0, 60.0]
    runs = {}
    for parallel in (None, 1, 4):  # all 10 episodes at once; one at a time; chunks of 4, 4 and 2
        rates = {} if method == "pssa" else None
        settings = EvalSettings(episodes=5, seed=11, parallel=parallel)
        runs[parallel] = (rollout(model, TASK, _normalization(), targets, settings, REFERENCE, firing_rates=rates), rates)
    (together, rates), (alone, rates_alone) = runs[None], runs[1]
    assert len({n for r in together for n in r["lengths"]}) > 1  # episodes end at different steps: compaction is exercised
    for parallel in (1, 4):
        results, rates_p = runs[parallel]
        for a, b in zip(together, results):
            assert a["target"] == b["target"] and a["lengths"] == b["lengths"]
            assert a["returns"] == pytest.approx(b["returns"], rel=1e-5)
        assert rates_p == rates
    if method == "pssa":
        assert any(r["rate"] > 0.0 for r in rates.values())  # spikes were counted, so the equality says something


def test_rollouts_are_seeded_and_one_result_per_target():
    model = _policy()
    a = rollout(model, TASK, _normalization(), [200.0, 100.0], EvalSettings(episodes=3, seed=1), REFERENCE)
    b = rollout(model, TASK, _normalization(), [200.0, 100.0], EvalSettings(episodes=3, seed=1), REFERENCE)
    assert [r["target"] for r in a] == [200.0, 100.0]
    assert a == b
    assert all(len(r["returns"]) == 3 for r in a)


class _ContextProbe(PolicyModel):
    """Records the windows it is given; acts with zeros."""

    context_length = 3

    def __init__(self):
        super().__init__()
        self.calls = []

    def act(self, states, actions, returns_to_go, timesteps, mask):
        self.calls.append((returns_to_go.clone(), timesteps.clone(), mask.clone(), actions.clone()))
        return torch.zeros(states.shape[0], 1)


def test_context_windows_are_left_padded_and_returns_to_go_decrease():
    probe = _ContextProbe()
    rollout(probe, TASK, _normalization(), [150.0], EvalSettings(episodes=2, seed=0), REFERENCE)
    rtg0, t0, mask0, _ = probe.calls[0]
    assert mask0.tolist() == [[0, 0, 1]] * 2
    assert rtg0[:, -1, 0].tolist() == pytest.approx([1.5, 1.5])  # 150 / return scale 100
    rtg2, t2, mask2, actions2 = probe.calls[2]
    assert mask2.tolist() == [[1, 1, 1]] * 2
    assert t2.tolist() == [[0, 1, 2]] * 2
    # InvertedPendulum pays 1 per step alive: the return-to-go drops by 1/100 per step.
    assert rtg2[0, :, 0].tolist() == pytest.approx([1.5, 1.49, 1.48])
    assert torch.all(actions2[:, -1] == 0)  # the current step's action is not known yet


def test_evaluation_shows_a_bar_over_its_episodes_on_stderr(capsys):
    """Every (target, episode) is counted once it ends, cut episodes included; the bar names the run."""
    model = _small_model("bc")
    settings = EvalSettings(episodes=3, seed=0, max_episode_steps=3)  # every episode cut at 3 steps: still counted
    rollout(model, TASK, _normalization(), [None, None], settings, REFERENCE, run="pendulum-medium/bc/seed0")
    bar = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert "evaluate pendulum-medium/bc/seed0" in bar and "6/6" in bar and "episode" in bar and "step 3/3" in bar
    rollout(model, TASK, _normalization(), [None], settings, REFERENCE, show_progress=False)
    assert capsys.readouterr().err == ""
