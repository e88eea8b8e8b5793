"""The task registry: the paper's 21 tasks, their environments, references and targets."""

import pytest

from sdmb.core.errors import UserError
from sdmb.data.envs import make_env
from sdmb.data.tasks import D4RL_DATASETS, PAPER_TASKS, TASKS, d4rl_figures, get_task


def test_the_papers_21_tasks_are_registered():
    assert len(PAPER_TASKS) == 21
    assert sum(TASKS[t].suite == "mujoco" for t in PAPER_TASKS) == 9
    assert sum(TASKS[t].suite == "adroit" for t in PAPER_TASKS) == 12


def test_d4rl_reference_scores_and_normalisation():
    hopper = get_task("hopper-medium-replay")
    assert hopper.reference == (-20.272305, 3234.3)
    assert hopper.normalized_score(3234.3, hopper.reference) == pytest.approx(100.0)
    assert hopper.normalized_score(-20.272305, hopper.reference) == pytest.approx(0.0)
    assert get_task("door-cloned").reference == (-56.512833, 2880.5693)


def test_sources():
    assert get_task("hopper-medium-expert").minari_ids == ("mujoco/hopper/medium-v0", "mujoco/hopper/expert-v0")
    assert get_task("hopper-medium-replay").minari_ids == ()  # Minari publishes no medium-replay
    assert get_task("pen-human").minari_ids == ("D4RL/pen/human-v2",)
    assert not get_task("pen-human").generatable and get_task("pen-expert").generatable


def test_targets_follow_the_reference_implementations():
    assert get_task("hopper-medium").targets == (3600.0, 1800.0)
    assert get_task("door-expert").targets == (2000.0, 1000.0, 500.0) and get_task("door-expert").return_scale == 100.0


@pytest.mark.parametrize("name", ["hopper-medium", "walker2d-medium", "halfcheetah-medium", "pen-expert", "door-expert",
                                  "hammer-expert", "relocate-expert", "pendulum-medium"])
def test_environments_exist_with_the_registered_episode_length(name):
    task = get_task(name)
    env = make_env(task)
    try:
        assert env.spec.max_episode_steps == task.max_episode_steps
        obs, _ = env.reset(seed=0)
        assert obs.ndim == 1
    finally:
        env.close()


def test_unknown_task_is_a_user_error():
    with pytest.raises(UserError, match="unknown task 'hoper-medium'"):
        get_task("hoper-medium")


def test_d4rl_dataset_statistics_of_the_generated_hopper_tasks():
    medium, replay = get_task("hopper-medium").d4rl, get_task("hopper-medium-replay").d4rl
    reference = get_task("hopper-medium").reference
    assert medium.as_dict(reference)["normalized_mean"] == pytest.approx(44.3, abs=0.05)
    assert replay.as_dict(reference)["normalized_mean"] == pytest.approx(15.0, abs=0.05)
    assert (medium.episodes, medium.steps, replay.episodes, replay.steps) == (2187, 1_000_000, 2041, 402_000)
    assert "tensorflow/datasets" in medium.source and "v2-medium-replay" in replay.source
    assert get_task("pendulum-medium").d4rl is None and get_task("pen-human").d4rl is None


@pytest.mark.parametrize("domain", ["hopper", "walker2d", "halfcheetah"])
def test_d4rls_medium_expert_figures_are_its_medium_and_expert_files_pooled(domain):
    """D4RL stitches its medium file (cut after its last finished episode) and its expert file: the pooled figures
    sit between the parts, spread wider than either, and never enter dataset.json (the task registers none)."""
    task = get_task(f"{domain}-medium-expert")
    medium, expert, pooled = D4RL_DATASETS[domain, "medium"], D4RL_DATASETS[domain, "expert"], d4rl_figures(task)
    assert task.d4rl is None and d4rl_figures(get_task(f"{domain}-medium")) is D4RL_DATASETS[domain, "medium"]
    kept = pooled.episodes - expert.episodes  # TFDS's count: the medium file's finished episodes + the expert file's
    assert kept in (medium.episodes - 1, medium.episodes)
    assert pooled.return_mean == pytest.approx((kept * medium.return_mean + expert.episodes * expert.return_mean)
                                               / pooled.episodes)
    assert pooled.return_std > max(medium.return_std, expert.return_std)
    assert (pooled.return_min, pooled.return_max) == (min(medium.return_min, expert.return_min),
                                                      max(medium.return_max, expert.return_max))
    assert pooled.steps == (2_000_000 if kept == medium.episodes else None)  # the cut drops an unpublished count
    assert "stitch_dataset.py" in pooled.source and f"d4rl_mujoco_{domain}/v2-medium-expert" in pooled.source
    assert d4rl_figures(get_task("pendulum-medium")) is None and d4rl_figures(get_task("pen-expert")) is None
