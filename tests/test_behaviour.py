"""D4RL-protocol generation of the smoke domain, for real, with a very small PPO budget."""

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import minari
import numpy as np
import pytest

from sdmb.core.errors import UserError
from sdmb.core.io import read_json
from sdmb.data.behaviour import SMOKE, GenerationConfig, _Checkpoints, generated_id, train_behaviour
from sdmb.data.datasets import load_dataset, minari_root, task_dir
from sdmb.data.sources import prepare_dataset
from sdmb.data.tasks import get_task

TINY = dataclasses.replace(
    SMOKE,
    total_timesteps=3_000,
    eval_every=1_000,
    eval_episodes=3,
    expert_return=15.0,  # threshold 5, about a random policy's return: reached at once, leaving room for a better expert
    calibration_tolerance=0.5,  # 2.5 around 5: a tiny learner's measured return lands there at once
    dataset_steps=300,
    random_episodes=5,
    hyperparameters={"n_steps": 500, "batch_size": 100, "n_epochs": 4},
)
SOURCES = ["local", "minari", "generate"]
QUALITIES = ("medium", "medium-expert", "medium-replay")


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    root = tmp_path_factory.mktemp("generation")
    seconds = {}
    for quality in QUALITIES:
        started = time.perf_counter()
        prepare_dataset(f"pendulum-{quality}", root / "data", SOURCES, TINY, root / "behaviour")
        seconds[quality] = time.perf_counter() - started
    return root, read_json(root / "behaviour" / "pendulum" / "training.json"), seconds


def test_training_keeps_the_calibrated_medium_and_the_best_checkpoint(generated):
    root, training, _ = generated
    home = root / "behaviour" / "pendulum"
    assert {p.name for p in home.iterdir()} >= {"medium.zip", "expert.zip", "training.json"}
    assert not (home / "candidate.zip").exists()
    curve = training["curve"]
    assert [c["step"] for c in curve[:3]] == [1_000, 2_000, 3_000]
    best = max(curve, key=lambda c: c["return"])
    assert training["expert"] == {"step": best["step"], "return": best["return"]}
    assert training["medium_target"] == pytest.approx(5.0)  # no D4RL dataset: a third of the expert return
    measured = [c for c in curve if "calibration_return" in c]
    target, tolerance = training["medium_target"], TINY.calibration_tolerance * training["medium_target"]
    within = [c for c in measured if abs(c["calibration_return"] - target) <= tolerance]
    chosen = within[0] if within else min(measured, key=lambda c: abs(c["calibration_return"] - target))
    assert training["medium"] == {"step": chosen["step"], "return": chosen["calibration_return"], "reached": bool(within)}
    assert training["replay"]["steps"] == (chosen["step"] if within else training["steps"])  # recorded up to the decision
    assert training["reference"] == [training["random_return"], best["return"]]
    assert training["config"] == TINY.training_dict()


def test_medium_replay_is_every_learner_transition_up_to_the_medium_point(generated):
    root, training, _ = generated
    replay = load_dataset("pendulum-medium-replay", root / "data")
    assert replay.num_steps == training["replay"]["steps"] < training["steps"]
    assert replay.info["ids"] == [generated_id("pendulum", "medium-replay")]
    # the episode running at the medium point is cut there, as a truncation
    assert replay.trajectories[-1]["truncations"][-1] or replay.trajectories[-1]["terminations"][-1]
    assert replay.info["returns"]["episodes"] == len(replay.trajectories)


def test_medium_and_expert_are_stochastic_rollouts_and_medium_expert_joins_them(generated):
    root, training, _ = generated
    medium = load_dataset("pendulum-medium", root / "data")
    both = load_dataset("pendulum-medium-expert", root / "data")
    assert medium.num_steps == TINY.dataset_steps and both.num_steps == 2 * TINY.dataset_steps
    assert [p["steps"] for p in both.info["parts"]] == [TINY.dataset_steps] * 2
    assert medium.info["parts"][0]["sha256"] == both.info["parts"][0]["sha256"]  # the same seeded rollout
    for got, want in zip(both.trajectories, medium.trajectories):
        np.testing.assert_array_equal(got["actions"], want["actions"])
    actions = np.concatenate([t["actions"] for t in both.trajectories])
    assert actions.min() >= -3.0 and actions.max() <= 3.0 and np.unique(actions).size > 10
    for data in (medium, both):
        assert data.info["source"] == "generated" and data.info["reference_source"] == "dataset"
        assert data.info["reference"] == training["reference"]
        assert data.info["generation"]["algorithm"] == "ppo"
        assert data.info["generation"]["config"] == TINY.as_dict()
    assert "expert_level" not in medium.info  # only data with an expert half say how expert it is
    level = both.info["expert_level"]
    expert_returns = [float(np.sum(t["rewards"])) for t in both.trajectories[len(medium.trajectories):]]
    low, high = training["reference"]
    assert level["return_mean"] == pytest.approx(np.mean(expert_returns)) and level["episodes"] == len(expert_returns)
    assert level["normalized_mean"] == pytest.approx(100 * (np.mean(expert_returns) - low) / (high - low))
    assert level["target_return"] == TINY.expert_return and level["target_source"] == "the domain's expert return"
    assert level["reached"] == (np.mean(expert_returns) >= (1 - TINY.calibration_tolerance) * TINY.expert_return)
    assert level["policy"] == {"step": training["expert"]["step"], "return": training["expert"]["return"],
                               "learner_steps": training["steps"], "algorithm": "ppo"}


def test_minari_normalises_with_the_same_reference(generated):
    root, training, _ = generated
    low, high = training["reference"]
    for quality in QUALITIES:
        task = get_task(f"pendulum-{quality}")
        with minari_root(task_dir(task, root / "data")):
            for dataset_id in read_json(task_dir(task, root / "data") / "dataset.json")["ids"]:
                scores = minari.get_normalized_score(minari.load_dataset(dataset_id), np.array([low, high]))
                np.testing.assert_allclose(scores, [0.0, 1.0])


def test_everything_is_reused_once_made(generated):
    root, training, _ = generated
    files = [p for p in root.rglob("*") if p.is_file()]
    stamps = {p: os.stat(p).st_mtime_ns for p in files}
    started = time.perf_counter()
    assert train_behaviour("pendulum", root / "behaviour", TINY) == training
    for quality in QUALITIES:
        assert prepare_dataset(f"pendulum-{quality}", root / "data", SOURCES, TINY, root / "behaviour")["source"] == "generated"
    assert time.perf_counter() - started < 5
    assert {p: os.stat(p).st_mtime_ns for p in root.rglob("*") if p.is_file()} == stamps


def _train_in_own_process(home: Path, stop_at_medium: bool) -> dict:
    """The pipeline trains each domain in a fresh process (a second learner in one process draws differently).
    Pendulum is given D4RL-style fixed reference returns (0, TINY's expert 15), as Hopper has."""
    code = ("import dataclasses, sys; sys.path.insert(0, 'tests'); from test_behaviour import TINY; "
            "from sdmb.data.tasks import D4RL_REFERENCE; D4RL_REFERENCE['pendulum'] = (0.0, 15.0); "
            "from sdmb.data.behaviour import train_behaviour; "
            f"train_behaviour('pendulum', {str(home)!r}, dataclasses.replace(TINY, stop_at_medium={stop_at_medium}))")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, cwd=Path(__file__).parents[1])
    return read_json(home / "pendulum" / "training.json")


def test_stopping_at_medium_keeps_the_same_medium_and_replay_in_fewer_steps(tmp_path):
    assert "stop_at_medium" not in TINY.as_dict()  # records made before the knob still match
    with pytest.raises(UserError, match="has none"):  # without fixed references the best return of the run normalises
        train_behaviour("pendulum", tmp_path, dataclasses.replace(TINY, stop_at_medium=True))
    full, stopped = (_train_in_own_process(tmp_path / str(stop), stop) for stop in (False, True))
    assert stopped["config"]["stop_at_medium"] is True
    assert full["medium"]["reached"] and stopped["medium"] == full["medium"]
    assert stopped["steps"] == stopped["medium"]["step"] < full["steps"]
    replay = [name for name in full["files"] if name.startswith("minari/")]
    assert replay and {n: stopped["files"][n] for n in replay} == {n: full["files"][n] for n in replay}


class _Saver:
    """Stands in for the SB3 model: `save` writes a file naming the step it was taken at."""

    def __init__(self):
        self.step = 0

    def save(self, path):
        Path(path).write_text(str(self.step))


@pytest.mark.parametrize("measured, chosen, within", [
    ((1000.0,), 0, True), ((950.0, 800.0, 1500.0), 0, True),  # within 5% of the target: settled at once
    ((1500.0, 1030.0, 990.0), 1, True),                       # an overshoot is passed over for a closer one
    ((900.0, 1500.0), 0, False), ((600.0, 1100.0), 1, False),  # none within: the closest measured, at the end
])
def test_medium_is_the_first_measured_checkpoint_within_tolerance_else_the_closest(tmp_path, measured, chosen, within):
    written = []
    recorder = SimpleNamespace(write=lambda *args, **kwargs: written.append(args[0]), recording=True)
    five_percent = dataclasses.replace(TINY, calibration_tolerance=0.05)
    checkpoints = _Checkpoints(tmp_path, recorder, None, None, 1000.0, five_percent, "pendulum")
    checkpoints.bar.close()
    model = checkpoints.model = _Saver()
    for step, value in enumerate(measured, start=1):
        model.step = step
        checkpoints._consider({"step": step, "return": value})
    assert (checkpoints.medium is not None) == within
    if not within:
        checkpoints.settle_on_closest()
    assert checkpoints.medium == {"step": chosen + 1, "return": measured[chosen], "reached": within}
    assert (tmp_path / "medium.zip").read_text() == str(chosen + 1)  # the chosen checkpoint's weights
    assert written == [generated_id("pendulum", "medium-replay")] and not recorder.recording
    assert not (tmp_path / "candidate.zip").exists()


@pytest.mark.parametrize("spread, rounds", [
    (10.0, 1),     # 1000 +- 10 around a target of 1000: inside the 5% band after one round
    (1000.0, 4),   # +-1000: the interval's half-width 1.96 * 1000 / sqrt(n) first fits the band (50) near n 1600
    (None, 1),     # 1500 +- 10: outside the band after one round
])
def test_calibration_measures_in_rounds_until_the_band_decides(tmp_path, spread, rounds):
    """Rounds of 400 fresh episodes, up to 2000 in all, each round's seeds after the last one's."""
    starts = []

    def calibrate(model, start=0):
        starts.append(start)
        centre, width = (1500.0, 10.0) if spread is None else (1000.0, spread)
        return [centre + width * (-1) ** i for i in range(400)]

    rounds_of_400 = dataclasses.replace(TINY, calibration_tolerance=0.05, calibration_episodes=400,
                                        calibration_max_episodes=2000)
    checkpoints = _Checkpoints(tmp_path, None, None, calibrate, 1000.0, rounds_of_400, "pendulum")
    checkpoints.bar.close()
    checkpoints.model = _Saver()
    assert len(checkpoints.calibrated()) == 400 * rounds and starts == [400 * k for k in range(rounds)]


def test_one_round_of_calibration_by_default_and_a_cap_below_a_round_refused():
    assert GenerationConfig().calibration_max_episodes == 0 and "calibration_max_episodes" not in GenerationConfig().as_dict()
    with pytest.raises(UserError, match="below one round of calibration_episodes"):
        GenerationConfig(calibration_episodes=50, calibration_max_episodes=20)


def test_a_never_reached_threshold_is_recorded_and_medium_falls_back_to_the_best(tmp_path):
    unreachable = dataclasses.replace(TINY, total_timesteps=1_000, eval_every=500, expert_return=1e6)
    training = train_behaviour("pendulum", tmp_path, unreachable)
    assert training["medium"] == {**training["expert"], "reached": False}
    assert training["replay"]["steps"] == training["steps"]  # the replay is the learner's whole history
    assert [c["step"] for c in training["curve"]] == [500, 1_000]


def test_other_training_settings_are_refused_not_silently_reused(generated):
    root, _, _ = generated
    with pytest.raises(UserError, match="delete it to train again"):
        train_behaviour("pendulum", root / "behaviour", dataclasses.replace(TINY, seed=1))


def test_offline_minari_falls_back_to_generation(generated, tmp_path, monkeypatch):
    root, _, _ = generated
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    task = dataclasses.replace(get_task("pendulum-medium"), minari_ids=("mujoco/invertedpendulum/medium-v0",))
    info = prepare_dataset(task, tmp_path, ["local", "minari", "generate"], TINY, root / "behaviour")
    assert info["source"] == "generated"
    assert info["sha256"] == read_json(root / "data" / "pendulum-medium" / "dataset.json")["sha256"]  # reproducible


def test_settings_are_checked(tmp_path):
    with pytest.raises(UserError, match="unknown behaviour algorithm"):
        GenerationConfig(algorithm="dqn")
    with pytest.raises(UserError, match="calibration_window"):
        GenerationConfig(calibration_window=1.0)
    with pytest.raises(UserError, match="calibration_tolerance"):
        GenerationConfig(calibration_tolerance=-0.1)
    with pytest.raises(UserError, match="expert_return"):
        train_behaviour("pendulum", tmp_path, dataclasses.replace(TINY, expert_return=None))
    assert not (tmp_path / "pendulum").exists()


def test_the_learner_gets_a_copy_of_the_hyperparameters(monkeypatch, tmp_path):
    """SB3's SAC writes `use_sde` into the policy_kwargs it is given: the settings recorded (and later checked
    by the dataset stage) must stay the ones requested."""
    import sdmb.data.behaviour as behaviour

    class Built(Exception):
        pass

    def sac_like(policy, env, policy_kwargs=None, **kwargs):
        policy_kwargs["use_sde"] = False
        raise Built

    monkeypatch.setitem(behaviour.ALGORITHMS, "sac", sac_like)
    requested = {"policy_kwargs": {"net_arch": [64, 64]}}
    generation = GenerationConfig(algorithm="sac", hyperparameters={"policy_kwargs": {"net_arch": [64, 64]}})
    with pytest.raises(Built):
        behaviour._learn(get_task("pendulum-medium"), tmp_path, generation, target=1.0)
    assert generation.hyperparameters == requested


# ------------------------------------------------------------------------------ normalised learners
def test_the_observation_scaler_is_vecnormalizes_transform_and_survives_its_file(tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from sdmb.core.integrity import CorruptArtifact
    from sdmb.data.envs import make_env
    from sdmb.data.observation_scaling import ObservationScaler

    venv = VecNormalize(DummyVecEnv([lambda: make_env(get_task("pendulum-medium"))]))
    venv.reset()
    for _ in range(50):  # running statistics away from (0, 1)
        venv.step(np.array([venv.action_space.sample()]))
    scaler = ObservationScaler.of(SimpleNamespace(get_vec_normalize_env=lambda: venv))
    obs = np.random.default_rng(0).normal(size=(4, 4)) * 3
    np.testing.assert_array_equal(scaler(obs), venv.normalize_obs(obs))
    scaler.save(tmp_path / "medium.scaling.json")
    again = ObservationScaler.load(tmp_path / "medium.scaling.json", 4, "restore it")
    np.testing.assert_array_equal(again(obs), scaler(obs))
    assert ObservationScaler.of(SimpleNamespace(get_vec_normalize_env=lambda: None)) is None
    with pytest.raises(CorruptArtifact, match="11-dimensional observations .it has 4 means"):
        ObservationScaler.load(tmp_path / "medium.scaling.json", 11, "restore it")
    (tmp_path / "bad.json").write_text('{"mean": [0, 0, 0, 0]}')
    with pytest.raises(CorruptArtifact, match="not a policy's observation scaling"):
        ObservationScaler.load(tmp_path / "bad.json", 4, "restore it")


def test_a_normalising_learner_keeps_each_policys_scaling_and_its_rollouts_check_it(tmp_path):
    from sdmb.core.integrity import CorruptArtifact

    normalised = dataclasses.replace(TINY, normalize=True)
    assert "normalize" not in TINY.as_dict() and normalised.as_dict()["normalize"] is True  # old records match
    info = prepare_dataset("pendulum-medium", tmp_path / "data", SOURCES, normalised, tmp_path / "behaviour")
    home = tmp_path / "behaviour" / "pendulum"
    training = read_json(home / "training.json")
    assert {"medium.scaling.json", "expert.scaling.json"} <= set(training["files"]) and info["steps"] == TINY.dataset_steps
    assert not list(home.glob("candidate*"))
    scaling = read_json(home / "medium.scaling.json")
    assert any(abs(m) > 1e-3 for m in scaling["mean"]) and any(abs(v - 1) > 1e-3 for v in scaling["var"])  # learned
    # A rollout reads the scaling only once it matches its recorded hash.
    scaling["mean"][0] += 1.0
    (home / "medium.scaling.json").write_text(json.dumps(scaling))
    with pytest.raises(CorruptArtifact, match="medium.scaling.json"):
        prepare_dataset("pendulum-medium", tmp_path / "other", SOURCES, normalised, tmp_path / "behaviour")


# ------------------------------------------------------------------------------ the progress bar
def test_the_bars_total_is_the_steps_the_learner_really_takes(tmp_path):
    """SB3 collects whole rollouts until it has total_timesteps: PPO's 384-step rollouts make 1000 steps 1152, and
    the bar's total says so from the start (it ran to 30720/30000 on the smoke domain)."""
    import sdmb.data.behaviour as behaviour

    totals = []
    update = behaviour.tqdm.update

    def watched(bar, n=1):  # the total the bar shows at each update
        totals.append(bar.total)
        return update(bar, n)

    generation = dataclasses.replace(TINY, total_timesteps=1000, eval_every=10_000, eval_episodes=1,
                                     calibration_episodes=2, hyperparameters={"n_steps": 384, "batch_size": 128,
                                                                              "n_epochs": 1})
    with pytest.MonkeyPatch.context() as patch, minari_root(tmp_path / "minari"):  # the replay is written there
        patch.setattr(behaviour.tqdm, "update", watched)
        run = behaviour._learn(get_task("pendulum-medium"), tmp_path, generation, target=1.0)
    assert run.num_timesteps == 1152 and run.bar.n == 1152
    assert set(totals) == {1152}


@pytest.mark.parametrize("algorithm, settings, total, taken", [
    ("ppo", {"n_steps": 64, "batch_size": 32, "n_epochs": 1}, 300, 320),
    ("sac", {"train_freq": (7, "step"), "learning_starts": 1_000}, 300, 301),
    ("sac", {"learning_starts": 1_000}, 300, 300),
])
def test_learner_steps_equal_what_sb3_takes(algorithm, settings, total, taken):
    import gymnasium as gym

    from sdmb.data.behaviour import ALGORITHMS, learner_steps

    model = ALGORITHMS[algorithm]("MlpPolicy", gym.make("Pendulum-v1"), device="cpu", seed=0, **settings)
    assert learner_steps(model, total) == taken
    model.learn(total)
    assert model.num_timesteps == taken
