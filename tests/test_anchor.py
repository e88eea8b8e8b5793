"""The correctness anchor: SDMB with beta = reward_weight = lam = 0 is PSSA.

Same seed, same data, the shared trainer: the backbone starts from the same weights, the batches
are the same draws, and every step's gradient is PSSA's, so after training the weights and the
logged action losses agree bit for bit. The reward head is training-only and draws from its own
stream (sdmb/method/bottleneck.py), which is what makes this hold.
"""

import numpy as np
import pytest
import torch

from baselines.pssa import PSSA, PSSAConfig
from sdmb.method.bottleneck import SDMB, SDMBConfig
from sdmb.models.methods import Dims
from sdmb.running.runtime import seed_everything
from sdmb.running.training import TrainConfig, train
from sdmb.running.trajectories import TrajectorySampler, compute_normalization

DIMS = Dims(state_dim=4, action_dim=1, max_episode_steps=200)  # the smoke task's (InvertedPendulum) sizes
SMALL = dict(context_length=10, embed_dim=32, n_layer=1)
ZERO = dict(beta=0.0, reward_weight=0.0, lam=0.0)
TRAIN = TrainConfig(steps=36, batch_size=16, lr=1e-3, weight_decay=1e-4, schedule="cosine", warmup_fraction=0.1,
                    grad_clip=0.25, eval_every=1000, eval_episodes=1, log_every=6)


def _sampler() -> TrajectorySampler:
    rng = np.random.default_rng(0)
    trajs = []
    for length in (60, 45, 80, 30):
        states = rng.normal(size=(length, DIMS.state_dim)).astype(np.float32)
        actions = np.tanh(states[:, :1] - 0.5 * states[:, 1:2]).astype(np.float32)
        trajs.append({"observations": states, "actions": actions, "rewards": rng.uniform(0, 1, length)})
    norm = compute_normalization(trajs, [-1.0], [1.0])
    return TrajectorySampler(trajs, norm, context_length=10, return_scale=10.0, max_timestep=DIMS.max_episode_steps)


def _trained(build, seed: int, tmp_path, name: str):
    generator = seed_everything(seed)
    model = build()
    history = train(model, _sampler(), TRAIN, lambda step: [], tmp_path / name, generator, show_progress=False)
    return model, history


@pytest.mark.parametrize("sdmb_fields", [ZERO, {**ZERO, "bottleneck_layer": "blocks.-1.attn.attn_lif"}])
def test_sdmb_without_its_bottleneck_trains_to_pssas_weights_and_losses(tmp_path, sdmb_fields):
    pssa, pssa_history = _trained(lambda: PSSA(PSSAConfig(**SMALL), DIMS), 3, tmp_path, "pssa")
    constants = dict(train_neurons=False)  # PSSA's LIF; the trained case is the test below
    sdmb, sdmb_history = _trained(lambda: SDMB(SDMBConfig(**SMALL, **constants, **sdmb_fields), DIMS), 3, tmp_path, "sdmb")
    sdmb_weights = sdmb.state_dict()
    backbone = {k: v for k, v in sdmb_weights.items() if not k.startswith("reward_head.")}
    assert backbone.keys() == pssa.state_dict().keys()
    for key, value in pssa.state_dict().items():
        assert torch.equal(value, backbone[key]), key
    pssa_losses = [e["action_loss"] for e in pssa_history["log"]]
    assert pssa_losses == [e["action_loss"] for e in sdmb_history["log"]]
    assert [e["loss"] for e in sdmb_history["log"]] == pssa_losses  # the loss is the action loss, nothing added
    assert len(pssa_losses) == TRAIN.steps // TRAIN.log_every
    # the bottleneck's terms are still measured (a sensitivity study plots them at beta = 0)
    assert all(e["mi_input"] > 0 and e["entropy_z"] >= 0 for e in sdmb_history["log"])


def test_the_anchor_can_fail_any_nonzero_coefficient_changes_the_weights(tmp_path):
    pssa, _ = _trained(lambda: PSSA(PSSAConfig(**SMALL), DIMS), 3, tmp_path, "pssa")
    sdmb, _ = _trained(lambda: SDMB(SDMBConfig(**SMALL, **{**ZERO, "beta": 0.1}, train_neurons=False), DIMS), 3, tmp_path,
                       "sdmb")
    assert not torch.equal(pssa.state_dict()["head.weight"], sdmb.state_dict()["head.weight"])


def test_the_reward_head_leaves_the_runs_random_stream_where_pssa_leaves_it():
    seed_everything(5)
    PSSA(PSSAConfig(**SMALL), DIMS)
    after_pssa = torch.get_rng_state()
    seed_everything(5)
    SDMB(SDMBConfig(**SMALL), DIMS)
    assert torch.equal(after_pssa, torch.get_rng_state())


# ------------------------------------------------- Algorithm 1's trained neuron parameters (train_neurons)
NEURONS = dict(train_neurons=True)


def test_the_anchor_holds_with_trained_neuron_parameters_in_both(tmp_path):
    pssa, _ = _trained(lambda: PSSA(PSSAConfig(**SMALL, **NEURONS), DIMS), 3, tmp_path, "pssa")
    sdmb, _ = _trained(lambda: SDMB(SDMBConfig(**SMALL, **NEURONS, **ZERO), DIMS), 3, tmp_path, "sdmb")
    backbone = {k: v for k, v in sdmb.state_dict().items() if not k.startswith("reward_head.")}
    assert backbone.keys() == pssa.state_dict().keys()
    for key, value in pssa.state_dict().items():
        assert torch.equal(value, backbone[key]), key


def test_trained_neuron_parameters_move_in_training_and_are_recorded(tmp_path):
    from sdmb.models.spiking import neuron_parameters

    model, _ = _trained(lambda: SDMB(SDMBConfig(**SMALL, **NEURONS), DIMS), 3, tmp_path, "sdmb")
    recorded = neuron_parameters(model)
    assert set(recorded) == {n for n, m in model.named_modules() if type(m).__name__ == "LIF"}
    moved = [name for name, p in recorded.items() if (p["decay"], p["threshold"]) != (0.25, 0.5)]
    assert len(moved) == len(recorded), f"unmoved: {set(recorded) - set(moved)}"
    assert all(0 < p["decay"] < 1 and p["threshold"] > 0 for p in recorded.values())


def test_with_the_neuron_parameters_held_the_option_trains_todays_weights(tmp_path):
    """Trained neurons whose parameters get no update are exactly today's constant neurons, step for step."""

    def held():
        model = PSSA(PSSAConfig(**SMALL, **NEURONS), DIMS)
        for name, parameter in model.named_parameters():
            if name.endswith(("decay_raw", "threshold_raw")):
                parameter.requires_grad_(False)
        return model

    today, _ = _trained(lambda: PSSA(PSSAConfig(**SMALL), DIMS), 3, tmp_path, "today")
    option, _ = _trained(held, 3, tmp_path, "held")
    weights = {k: v for k, v in option.state_dict().items() if not k.endswith(("decay_raw", "threshold_raw"))}
    assert weights.keys() == today.state_dict().keys()
    for key, value in today.state_dict().items():
        assert torch.equal(value, weights[key]), key
