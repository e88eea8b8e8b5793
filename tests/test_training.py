"""The shared trainer: schedules, learning, periodic evaluation, and resuming a stopped run."""

import numpy as np
import pytest
import torch

from baselines.bc import BC, BCConfig
from sdmb.models.methods import Dims
from sdmb.running.training import TrainConfig, lr_lambda, make_optimizer, train
from sdmb.running.trajectories import TrajectorySampler, compute_normalization


def _sampler():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(200, 3)).astype(np.float32)
    actions = np.tanh(states @ np.array([[0.5], [-1.0], [0.25]], dtype=np.float32))  # a learnable target
    trajs = [{"observations": states[i:i + 50], "actions": actions[i:i + 50], "rewards": np.ones(50)} for i in range(0, 200, 50)]
    norm = compute_normalization(trajs, [-1.0], [1.0])
    return TrajectorySampler(trajs, norm, context_length=1, return_scale=1.0, max_timestep=100)


def _model():
    torch.manual_seed(0)
    return BC(BCConfig(hidden_dim=32), Dims(3, 1, 100))


def _config(**kw):
    base = dict(steps=30, batch_size=32, lr=1e-2, weight_decay=0.0, schedule="constant", grad_clip=1.0,
                eval_every=10, eval_episodes=1, log_every=10)
    return TrainConfig(**{**base, **kw})


def test_warmup_then_cosine_and_linear_schedules():
    cosine = lr_lambda(TrainConfig(steps=100, warmup_fraction=0.1, schedule="cosine"))
    assert cosine(0) == pytest.approx(0.1) and cosine(9) == pytest.approx(1.0)
    assert cosine(55) == pytest.approx(0.5, abs=0.02) and cosine(100) == pytest.approx(0.0, abs=1e-6)
    linear = lr_lambda(TrainConfig(steps=100, warmup_fraction=0.1, schedule="linear-warmup"))
    assert linear(4) == pytest.approx(0.5) and linear(80) == 1.0
    with pytest.raises(ValueError, match="schedule"):
        TrainConfig(schedule="exponential")


def test_training_lowers_the_loss_and_evaluates_periodically(tmp_path):
    model, calls = _model(), []
    history = train(model, _sampler(), _config(steps=200), lambda step: calls.append(step) or [{"target": None}],
                    tmp_path, torch.Generator().manual_seed(0), show_progress=False)
    losses = [entry["action_loss"] for entry in history["log"]]
    assert losses[-1] < 0.2 * losses[0]
    assert calls == list(range(10, 200, 10))  # the final evaluation belongs to `sdmb evaluate`
    assert [e["step"] for e in history["evaluations"]] == calls and history["steps"] == 200


def test_a_stopped_run_resumes_where_it_stopped(tmp_path):
    whole = _model()
    train(whole, _sampler(), _config(), lambda step: [], tmp_path / "whole", torch.Generator().manual_seed(1), show_progress=False)

    def stop_at_20(step):
        if step == 20:
            raise KeyboardInterrupt
        return []

    resumed = _model()
    with pytest.raises(KeyboardInterrupt):
        train(resumed, _sampler(), _config(), stop_at_20, tmp_path / "resumed", torch.Generator().manual_seed(1),
              show_progress=False)
    assert (tmp_path / "resumed" / "state.pt").exists()  # saved at step 10
    resumed = _model()
    history = train(resumed, _sampler(), _config(), lambda step: [], tmp_path / "resumed",
                    torch.Generator().manual_seed(1), show_progress=False)
    assert history["steps"] == 30
    for a, b in zip(whole.parameters(), resumed.parameters()):
        torch.testing.assert_close(a, b)


def test_weight_decay_reaches_every_parameter_as_in_the_references():
    import baselines.dt  # noqa: F401  registers DT, whose token embeddings once escaped decay by name
    from sdmb.models.methods import get_method

    spec = get_method("dt")
    model = spec.build(spec.config_cls(embed_dim=16, n_layer=1, context_length=4), Dims(3, 1, 100))
    optimizer = make_optimizer(model, _config(weight_decay=1e-4))
    decayed = {id(p) for group in optimizer.param_groups if group["weight_decay"] == 1e-4 for p in group["params"]}
    assert decayed == {id(p) for p in model.parameters()}
