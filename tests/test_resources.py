"""Per-job resources: derived from the profile's settings and the measured step times."""

import subprocess
import sys
from pathlib import Path

import pytest

from sdmb.core.layout import Paths
from sdmb.models.methods import builtin_methods, get_method
from sdmb.pipeline import resources
from sdmb.pipeline.config import get_profile, load_params, run_settings
from sdmb.pipeline.stages import plan

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def params():
    return load_params(ROOT / "params.yaml")


def test_measured_points_match_the_sizes_they_were_measured_at(params):
    """Recalibrate a spec's step_seconds (tools/gpu-check) when a model's size changes."""
    measured = {spec.name: spec.step_seconds for spec in builtin_methods() if spec.step_seconds}
    for index, name in enumerate(("smoke", "quick", "paper")):
        profile = get_profile(params, name)
        for method, points in measured.items():
            work = resources.training_work(method, run_settings(params, profile, method))
            assert points[index][0] == work, f"{method} at the {name} size: work {work}, measured at {points[index][0]}"


def test_step_time_interpolates_between_and_through_the_measured_points(params):
    profile = get_profile(params, "paper")
    settings = run_settings(params, profile, "pssa")
    assert resources.cpu_step_seconds("pssa", settings) == pytest.approx(get_method("pssa").step_seconds[2][1])
    wider = {**settings, "model": {**settings["model"], "embed_dim": 128}}
    (_, quick), (_, paper) = get_method("pssa").step_seconds[1:]
    assert quick < resources.cpu_step_seconds("pssa", wider) < paper


def test_paper_profile_asks_for_gpus_only_where_training_is_long(params):
    profile = get_profile(params, "paper")
    planned = plan(profile, Paths(ROOT / "out" / "paper"))
    jobs = resources.ProfileResources(params, profile, planned.generated_tasks)
    for method in ("dt", "pssa", "sdmb", "sdmb-noentropy"):
        request = jobs.train("hopper-medium", method)
        assert request.gpu == 1 and request.threads == 2
        assert request.runtime_min >= 100_000 * resources.gpu_step_seconds(method, run_settings(params, profile, method)) / 60
    assert jobs.train("hopper-medium", "bc").gpu == 0  # ~2 ms per step: minutes on one CPU thread
    assert jobs.evaluate("pen-human", "sdmb").gpu == 0
    assert jobs.train("pen-human", "sdmb").mem_mb >= resources.BASE_MB


def test_smoke_jobs_fit_the_local_test_node(params):
    profile = get_profile(params, "smoke")
    planned = plan(profile, Paths(ROOT / "out" / "smoke"))
    jobs = resources.ProfileResources(params, profile, planned.generated_tasks)
    for method in profile.methods:
        request = jobs.train("pendulum-medium", method)
        assert request.gpu == 0 and request.threads == 1 and request.mem_mb <= 4096 and request.runtime_min <= 30


def test_as_snakemake_names_the_plugins_resources():
    assert resources.JobResources(2, 4096, 90, gpu=1).as_snakemake() == {"mem_mb": 4096, "runtime": 90, "gpu": 1}
    assert "gpu" not in resources.JobResources(1, 1024, 10).as_snakemake()


def test_gpu_check_runs_its_cpu_subset_without_cuda():
    result = subprocess.run([sys.executable, str(ROOT / "tools/gpu-check"), "--profile", "smoke", "--steps", "4",
                             "--cpu-steps", "4", "--threads", "1", "--methods", "bc", "dt"],
                            capture_output=True, text=True, cwd=ROOT)
    assert "ms/step" in result.stdout
    import torch

    if torch.cuda.is_available():
        assert result.returncode == 0, result.stderr[-2000:]
    else:  # nothing failed, but nothing was compared: the status and the last line say so
        assert result.returncode == 3, result.stderr[-2000:]
        assert "no CUDA device" in result.stdout
        assert "skipped the forward and training agreement checks of bc, dt" in result.stdout.splitlines()[-1]
        assert "all checks passed" not in result.stdout


def test_gpu_check_agreement_path_runs_against_the_cpu():
    """The agreement checks' own code, on the CPU against itself (identical, so they must pass)."""
    result = subprocess.run([sys.executable, str(ROOT / "tools/gpu-check"), "--profile", "smoke", "--steps", "8",
                             "--cpu-steps", "8", "--threads", "1", "--methods", "pssa", "--device", "cpu"],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "relative gap 0.00e+00 (ok" in result.stdout


def test_a_behaviour_learner_asks_for_the_time_its_slowest_measured_domain_took(params):
    """walker2d's PPO took 3627 s of one core for its 1M steps (docs/MUJOCO.md): a cluster job asking for
    less would be killed at its limit."""
    profile = get_profile(params, "mujoco")
    planned = plan(profile, Paths(ROOT))
    jobs = resources.ProfileResources(params, profile, planned.generated_tasks)
    assert jobs.behaviour("walker2d").runtime_min >= 3627 / 60
