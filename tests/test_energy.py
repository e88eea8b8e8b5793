"""MAC/SOP counting and energy (sdmb/running/energy.py): hand-computed counts, spikes, table 5, rollouts."""

import numpy as np
import pytest
import torch
from torch import nn

from baselines.dt import DecisionTransformer, DTConfig
from baselines.pssa import PSSA, PSSAConfig
from sdmb.data.tasks import get_task
from sdmb.models.methods import Batch, Dims, PolicyModel
from sdmb.models.spiking import LIF, PTNorm, capture_spikes, set_progress
from sdmb.running.checkpoints import load_checkpoint, save_checkpoint
from sdmb.running.energy import E_AC_PJ, E_MAC_PJ, classify, collect_contexts, measure_energy
from sdmb.running.evaluation import EvalSettings, rollout
from sdmb.running.trajectories import Normalization


# ---------------------------------------------------------------------------------------------- a tiny model
class Tiny(PolicyModel):
    """embed (real input: MACs) -> LIF over T steps -> blocks.0.mlp.fc1 (spikes: SOPs) -> mean over T -> head (MACs).

    Fixed weights: embed sends state (a, b) to (a, b, a + b), so a 1 in a state fires its neurons
    at every step (LIF threshold 0.5, x = 1 > 0.5 and the hard reset leaves u = x again).
    """

    context_length = 2

    def __init__(self, time_steps: int = 2):
        super().__init__()
        self.T = time_steps
        self.embed = nn.Linear(2, 3)
        self.lif = LIF()
        self.blocks = nn.ModuleList([nn.Module()])
        self.blocks[0].mlp = nn.Module()
        self.blocks[0].mlp.fc1 = nn.Linear(3, 4)
        self.head = nn.Linear(4, 1)
        with torch.no_grad():
            self.embed.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
            self.embed.bias.zero_()
            for layer in (self.blocks[0].mlp.fc1, self.head):
                layer.weight.fill_(0.1)
                layer.bias.fill_(0.3)

    @torch.no_grad()
    def act(self, states, actions, returns_to_go, timesteps, mask):
        x = self.embed(states)  # [B, K, 3]
        spikes = self.lif(x.expand(self.T, *x.shape))  # [T, B, K, 3]
        hidden = self.blocks[0].mlp.fc1(spikes).mean(0)  # [B, K, 4], real-valued
        return torch.tanh(self.head(hidden))[:, -1]


def tiny_context(states, batch: int = 3):
    states = torch.tensor(states, dtype=torch.float32).expand(batch, 2, 2)  # [B, K=2, 2]
    B = states.shape[0]
    return (states, torch.zeros(B, 2, 1), torch.zeros(B, 2, 1), torch.zeros(B, 2, dtype=torch.long), torch.ones(B, 2))


def test_counts_on_a_tiny_model_equal_hand_computed_numbers():
    # states [[1, .1], [.1, .1]]: embed gives [[1, .1, 1.1], [.1, .1, .2]] -> 2 neurons fire at both steps: 4 spikes
    result = measure_energy(Tiny(time_steps=2), [tiny_context([[1.0, 0.1], [0.1, 0.1]])])
    layers = result["per_layer"]
    assert layers["embed"] == pytest.approx({**layers["embed"], "input": "real", "mac": 2 * 2 * 3, "sop": 0.0})
    fc1 = layers["blocks.0.mlp.fc1"]
    assert (fc1["input"], fc1["dense"], fc1["mac"], fc1["sop"]) == ("spikes", 2 * 2 * 3 * 4, 0.0, 4 * 4)  # 4 spikes x fan-out 4
    assert fc1["input_rate"] == pytest.approx(4 / 12)
    assert (layers["head"]["mac"], layers["head"]["sop"]) == (2 * 4 * 1, 0.0)
    assert result["counts"]["total"] == {"mac": 12 + 8, "sop": 16}
    assert result["counts"]["mlp"] == {"mac": 0.0, "sop": 16}
    assert result["components"]["total"] == pytest.approx((20 * 4.6 + 16 * 0.9) * 1e-6)
    assert result["inference"]["inferences"] == 3  # per action: the batch of 3 windows is 3 inferences
    assert result["analytic"] is None  # table 5 covers DT and PSSA only


def test_silent_spikes_cost_nothing_and_doubling_the_rate_doubles_the_sops():
    model = Tiny(time_steps=2)
    silent = measure_energy(model, [tiny_context([[-1.0, 0.1], [0.1, -1.0]])])  # embed < 0.5 everywhere: no spike
    once = measure_energy(model, [tiny_context([[1.0, 0.1], [0.1, 0.1]])])  # 2 neurons x 2 steps fire
    twice = measure_energy(model, [tiny_context([[1.0, 0.1], [1.0, 0.1]])])  # 4 neurons x 2 steps fire
    fc1 = lambda r: r["per_layer"]["blocks.0.mlp.fc1"]  # noqa: E731
    assert fc1(silent)["input"] == "spikes" and fc1(silent)["sop"] == 0 and silent["components"]["mlp"] == 0.0
    assert fc1(twice)["input_rate"] == pytest.approx(2 * fc1(once)["input_rate"])
    assert fc1(twice)["sop"] == 2 * fc1(once)["sop"] == 32
    assert twice["counts"]["total"]["mac"] == once["counts"]["total"]["mac"]  # real-valued layers do not change


def test_one_real_valued_call_makes_a_layer_a_mac_layer():
    """The binary check is over every call: a layer is a spike layer only if all its inputs were 0/1."""
    model = Tiny()
    real = tiny_context([[0.3, 0.0], [0.0, 0.0]])
    result = measure_energy(model, [tiny_context([[1.0, 0.0], [0.0, 1.0]]), real])
    assert result["per_layer"]["blocks.0.mlp.fc1"]["input"] == "spikes"  # LIF output: binary on both calls
    zeros = (torch.zeros(3, 2, 2), *real[1:])  # an all-zero (binary) embedding input on one call only
    result = measure_energy(model, [zeros, real])
    assert result["per_layer"]["embed"]["input"] == "real" and result["per_layer"]["embed"]["mac"] == 12


# ---------------------------------------------------------------------------------------------- DT and PSSA
S, A, K = 11, 3, 8
DIMS = Dims(state_dim=S, action_dim=A, max_episode_steps=1000)


def random_contexts(calls=3, batch=4, seed=0) -> list[Batch]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(calls):
        mask = torch.ones(batch, K)
        mask[0, :3] = 0  # a window from an episode's start: left padding
        out.append(Batch(
            states=torch.randn(batch, K, S, generator=g) * mask[..., None],
            actions=(torch.rand(batch, K, A, generator=g) * 2 - 1) * mask[..., None],
            rewards=torch.zeros(batch, K),
            returns_to_go=torch.rand(batch, K, 1, generator=g) * 3,
            timesteps=torch.randint(0, 1000, (batch, K), generator=g),
            mask=mask,
        ))
    return out


def through_checkpoint(tmp_path, method, model, config):
    norm = Normalization(np.zeros(S, np.float32), np.ones(S, np.float32), -np.ones(A, np.float32), np.ones(A, np.float32))
    save_checkpoint(tmp_path / "model.pt", method, model, config, DIMS, norm, {})
    return load_checkpoint(tmp_path / "model.pt")[0]


def calibrated_pssa(config: PSSAConfig) -> PSSA:
    """A random PSSA whose BatchNorm statistics are those of data (one train-mode forward, no optimiser).

    With the initial statistics (mean 0, var 1) Q, K and V of a random PSSA almost never fire;
    calibrated, they fire at ~15%, so the attention function's SOPs are really exercised.
    """
    torch.manual_seed(0)
    model = PSSA(config, DIMS)
    set_progress(model, 1.0)  # BN only
    norms = [m.bn for m in model.modules() if isinstance(m, PTNorm)]
    for bn in norms:
        bn.momentum = 1.0  # running statistics := this batch's
    model.train()
    with torch.no_grad():
        model.predict_actions(random_contexts(calls=1, batch=32, seed=1)[0])
    for bn in norms:
        bn.momentum = 0.1
    return model.eval()


def test_dt_is_all_macs_and_equals_table_5(tmp_path):
    config = DTConfig(context_length=K, embed_dim=16, n_layer=2, n_head=2)
    torch.manual_seed(0)
    model = through_checkpoint(tmp_path, "dt", DecisionTransformer(config, DIMS), config)
    result = measure_energy(model, random_contexts())
    assert all(c["sop"] == 0 for c in result["counts"].values())
    assert all(layer["input"] == "real" for layer in result["per_layer"].values())
    assert result["components"]["total"] == pytest.approx(E_MAC_PJ * result["counts"]["total"]["mac"] * 1e-6)
    assert result["firing_rates"] == {}
    D, N, L, H = 16, 3 * K, 2, 2  # hand-computed, per inference
    by_hand = {"embedding": (1 + S + A) * D * K,
               "self-attention": L * (3 * D * D * N + (2 * D * N * N + 3 * H * N * N) + D * D * N),
               "mlp": L * 8 * D * D * N, "prediction-head": A * D * K}
    assert {c: result["counts"][c]["mac"] for c in by_hand} == by_hand
    assert result["agreement"]["agree"], result["agreement"]
    assert result["analytic"]["rows"]["f_qkv"]["mac"] == L * (2 * D + 3 * H) * N * N


def test_pssa_counter_agrees_with_table_5_on_measured_rates(tmp_path):
    config = PSSAConfig(context_length=K, embed_dim=32, n_layer=2, time_steps=4)
    model = through_checkpoint(tmp_path, "pssa", calibrated_pssa(config), config)
    contexts = random_contexts()
    result = measure_energy(model, contexts)
    assert result["agreement"]["agree"], result["agreement"]
    layers, counts = result["per_layer"], result["counts"]
    assert counts["embedding"]["sop"] == 0 and counts["prediction-head"]["sop"] == 0  # real-valued inputs: MACs
    assert counts["self-attention"]["mac"] == 0 and counts["mlp"]["mac"] == 0  # every block layer reads spikes
    assert {name for name, l in layers.items() if l["input"] == "real"} == {"embed", "head"}

    # the attention function, independently: SOPs = spikes of K*V x the L queries they reach
    names = [f"blocks.{i}.attn.{n}" for i in range(2) for n in ("k_lif", "v_lif")]
    with capture_spikes(model, names) as spikes:
        for batch in contexts:
            model.act(batch.states, batch.actions, batch.returns_to_go, batch.timesteps, batch.mask)
    inferences = sum(b.states.shape[0] for b in contexts)
    for i in range(2):
        kv = [k * v for k, v in zip(spikes[f"blocks.{i}.attn.k_lif"], spikes[f"blocks.{i}.attn.v_lif"])]
        nonzero = sum(int(x.count_nonzero()) for x in kv)
        assert nonzero > 0
        assert layers[f"blocks.{i}.attn.f(Q,K,V)"]["sop"] == pytest.approx(nonzero * K / inferences)
        R_hat = nonzero / sum(x.numel() for x in kv)
        assert result["analytic"]["rates"][f"blocks.{i}"]["hat"] == pytest.approx(R_hat)

    # SOP = firing rate x T x dense ops, with the recorder's rate of the LIF feeding the layer
    fc2_rate = result["firing_rates"]["blocks.1.mlp.lif2"]["rate"]
    assert layers["blocks.1.mlp.fc2"]["sop"] == pytest.approx(fc2_rate * layers["blocks.1.mlp.fc2"]["dense"])
    assert layers["blocks.1.mlp.fc2"]["dense"] == 4 * 4 * 32 * 32 * K  # T x 4D^2 x N
    assert 0 < fc2_rate < 1


def test_energy_parameters_scale_the_energy():
    model = calibrated_pssa(PSSAConfig(context_length=K, embed_dim=16, n_layer=1))
    base = measure_energy(model, random_contexts(calls=1))
    cheap = measure_energy(model, random_contexts(calls=1), e_mac_pj=2 * E_MAC_PJ, e_ac_pj=0.0)
    assert cheap["components"]["mlp"] == 0.0
    assert cheap["components"]["embedding"] == pytest.approx(2 * base["components"]["embedding"])
    assert base["components"]["total"] == pytest.approx(sum(base["components"][c] for c in
                                                            ("embedding", "self-attention", "mlp", "prediction-head")))
    assert base["components"]["mlp"] == pytest.approx(E_AC_PJ * base["counts"]["mlp"]["sop"] * 1e-6)


def test_components_follow_the_papers_grouping():
    assert classify("embed_state") == ("embedding", "embedding")
    assert classify("blocks.2.attn.c_attn") == ("self-attention", "qkv")
    assert classify("blocks.0.attn.c_proj") == ("self-attention", "attn_linear")
    assert classify("blocks.0.mlp.c_proj") == ("mlp", "mlp_linear2")
    assert classify("blocks.1.attn.q*attn") == ("self-attention", "f_qkv_gating")
    assert classify("predict_action") == ("prediction-head", "prediction_head")
    assert classify("reward_head.0") == ("other", "reward_head.0")


# ---------------------------------------------------------------------------------------------- rollouts
TASK = get_task("pendulum-medium")
PENDULUM = Dims(4, 1, TASK.max_episode_steps)


def _pendulum_pssa():
    """A tiny PSSA on the smoke task, its normalisation and one target's rollout settings."""
    norm = Normalization(np.zeros(4, np.float32), np.ones(4, np.float32), np.array([-3.0], np.float32),
                         np.array([3.0], np.float32))
    torch.manual_seed(0)
    model = PSSA(PSSAConfig(context_length=4, embed_dim=16, n_layer=1), PENDULUM).eval()
    return model, norm, dict(target=200.0, episodes=2, seed=3, reference=(0.0, 200.0))


def test_contexts_are_the_evaluation_windows_and_rates_are_the_rollouts():
    model, norm, settings = _pendulum_pssa()
    contexts = collect_contexts(model, TASK, norm, max_steps=10_000, **settings)
    assert "act" not in model.__dict__  # the recording wrapper is gone
    rates: dict = {}
    results = rollout(model, TASK, norm, [200.0], EvalSettings(2, 3), (0.0, 200.0), firing_rates=rates)
    assert len(contexts) == max(results[0]["lengths"])  # one policy call per step while any episode runs
    assert all(c[0].shape[1:] == (4, 4) for c in contexts)
    measured = measure_energy(model, contexts)
    assert measured["firing_rates"].keys() == rates.keys()
    for name, rate in rates.items():  # every call kept: the rates are exactly the rollout's
        assert measured["firing_rates"][name]["rate"] == pytest.approx(rate["rate"])
    assert measured["inference"]["inferences"] == sum(results[0]["lengths"])

    sampled = collect_contexts(model, TASK, norm, max_steps=5, **settings)
    assert len(sampled) == 5 and measure_energy(model, sampled)["agreement"]["agree"]


def test_sdmb_costs_what_its_pssa_network_costs():
    """SDMB's inference network is PSSA's: the reward head is training-only and never counted."""
    from sdmb.method.bottleneck import SDMB, SDMBConfig

    torch.manual_seed(0)
    model = SDMB(SDMBConfig(context_length=K, embed_dim=16, n_layer=1), DIMS)
    result = measure_energy(model, random_contexts(calls=1))
    assert not any(name.startswith("reward_head") for name in result["per_layer"])
    assert result["analytic"]["model"] == "pssa" and result["agreement"]["agree"]


def test_energy_rollouts_end_at_the_profiles_episode_cap():
    """`max_episode_steps` caps the energy rollouts as it caps the evaluation's (paper-mini's 30 steps)."""
    model, norm, settings = _pendulum_pssa()
    uncapped = collect_contexts(model, TASK, norm, max_steps=10_000, **settings)
    capped = collect_contexts(model, TASK, norm, max_steps=10_000, max_episode_steps=3, **settings)
    assert len(uncapped) > 3 and len(capped) == 3  # one policy call per step while any episode runs
