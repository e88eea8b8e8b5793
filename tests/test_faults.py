"""Faults a user meets, tried through the `sdmb` command line on the tiny smoke workspace of
tests/test_integrity.py: an artifact that is intact but not the job's (another method's, seed's,
task's or domain's, or trained under other settings), a NaN in a checkpoint, a JSON record that
is not JSON, settings that passed validation and crashed at training, a read-only results folder,
a negative seed, a params file that is a folder or binary, and a seed listed twice. Each stops
with one sentence and exit status 2.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
import yaml
from test_integrity import TASK, _record, one_sentence_error, only, sdmb, workspace  # noqa: F401  (the dataset, made once)

pytestmark = pytest.mark.slow

TRAINED = (("bc", 0), ("bc", 1), ("dt", 0), ("pssa", 0))


@pytest.fixture(scope="module")
def trained(workspace, tmp_path_factory) -> Path:  # noqa: F811
    """The workspace with a few runs trained for 50 steps (no evaluation points): the artifacts to swap and break."""
    workdir = tmp_path_factory.mktemp("faults") / "ws"
    shutil.copytree(workspace, workdir)
    edit_params(workdir, lambda smoke: smoke.update(train={"steps": 50, "eval_every": 1000, "log_every": 50},
                                                    evaluation={"episodes": 1}))
    for method, seed in TRAINED:
        result = sdmb(workdir, "train", TASK, method, str(seed))
        assert result.returncode == 0, result.stderr[-3000:]
    return workdir


@pytest.fixture
def ws(trained, tmp_path) -> Path:
    """A private copy of the trained workspace, free to break."""
    return Path(shutil.copytree(trained, tmp_path / "ws"))


def edit_params(workdir: Path, change, name: str = "params.yaml") -> Path:
    """Apply `change` to the smoke profile of workdir/params.yaml, written to workdir/name."""
    params = yaml.safe_load((workdir / "params.yaml").read_text())
    change(params["profiles"]["smoke"])
    (workdir / name).write_text(yaml.safe_dump(params, sort_keys=False))
    return workdir / name


def run_dir(ws: Path, method: str, seed: int) -> Path:
    return only(ws, f"**/checkpoints/{TASK}/{method}/seed{seed}/model.pt").parent


def move_run(ws: Path, source: tuple[str, int], target: tuple[str, int]) -> None:
    """Put one run's checkpoint folder (model.pt and the history.json that vouches for it) where another's belongs."""
    destination = run_dir(ws, *source).parent.parent / target[0] / f"seed{target[1]}"
    shutil.rmtree(destination, ignore_errors=True)
    shutil.copytree(run_dir(ws, *source), destination)


def rewrite_checkpoint(ws: Path, method: str, seed: int, change) -> None:
    """Change a checkpoint's payload and record its new hash: a file its own run could have written."""
    model = run_dir(ws, method, seed) / "model.pt"
    payload = torch.load(model, weights_only=True)
    change(payload)
    torch.save(payload, model)
    _record(model)


# -------------------------------------------------------------------------------------- identity
def test_dt_checkpoint_in_bcs_folder_is_refused(ws):
    move_run(ws, ("dt", 0), ("bc", 0))
    message = one_sentence_error(sdmb(ws, "evaluate", TASK, "bc", "0"))
    assert f"holds a dt model of {TASK} seed 0, not bc" in message
    assert f"remake it with `sdmb --profile smoke train {TASK} bc 0`" in message


def test_pssa_checkpoint_in_sdmbs_folder_is_refused_by_evaluate_and_energy(ws):
    move_run(ws, ("pssa", 0), ("sdmb", 0))
    for command in ("evaluate", "energy"):
        assert "holds a pssa model" in one_sentence_error(sdmb(ws, command, TASK, "sdmb", "0"))


def test_seed_1_checkpoint_in_seed_0s_folder_is_refused(ws):
    move_run(ws, ("bc", 1), ("bc", 0))
    assert f"holds a bc model of {TASK} seed 1, not bc of {TASK} seed 0" in one_sentence_error(
        sdmb(ws, "evaluate", TASK, "bc", "0"))


def test_checkpoint_trained_under_other_settings_is_refused_one_from_before_the_digest_is_not(ws):
    edit_params(ws, lambda smoke: smoke["train"].update(lr=5.0e-4))
    assert "was trained under other settings" in one_sentence_error(sdmb(ws, "evaluate", TASK, "bc", "0"))
    # The frozen checkpoints predate the digest: method, task and seed are all that can vouch for them.
    rewrite_checkpoint(ws, "bc", 0, lambda payload: payload["meta"].pop("training_settings_digest"))
    result = sdmb(ws, "evaluate", TASK, "bc", "0")
    assert result.returncode == 0, result.stderr[-3000:]


def test_medium_replay_dataset_moved_in_as_medium_is_refused_by_train_and_dataset(ws):
    made = sdmb(ws, "dataset", "pendulum-medium-replay")
    assert made.returncode == 0, made.stderr[-3000:]
    medium = only(ws, f"**/data/{TASK}/dataset.json").parent
    shutil.rmtree(medium)
    shutil.move(medium.parent / "pendulum-medium-replay", medium)
    for command in (("train", TASK, "bc", "0"), ("dataset", TASK)):
        message = one_sentence_error(sdmb(ws, *command))
        assert f"holds the dataset of task pendulum-medium-replay, not {TASK}" in message


def test_behaviour_policy_of_another_domain_is_refused(ws):
    record = only(ws, "**/behaviour/pendulum/training.json")
    record.write_text(json.dumps({**json.loads(record.read_text()), "domain": "hopper"}))
    message = one_sentence_error(sdmb(ws, "behaviour", "pendulum"))
    assert "holds the behaviour policy of domain hopper, not pendulum" in message


# ------------------------------------------------------------------------------------ finite or stop
def test_nan_in_the_state_normalisation_stops_evaluation_at_load(ws):
    rewrite_checkpoint(ws, "bc", 0, lambda payload: payload["normalization"]["state_mean"].__setitem__(0, float("nan")))
    message = one_sentence_error(sdmb(ws, "evaluate", TASK, "bc", "0"))
    assert "model.pt holds non-finite values in its normalisation (state_mean)" in message
    assert not list(ws.glob(f"**/runs/{TASK}/bc/seed0/metrics.json"))


def _nan_weights(payload: dict) -> None:
    for tensor in payload["state_dict"].values():
        if tensor.is_floating_point():
            tensor.fill_(float("nan"))


@pytest.mark.parametrize("command,method", [("evaluate", "bc"), ("energy", "dt")])
def test_nan_actions_stop_the_rollout_naming_run_episode_and_step(ws, command, method):
    rewrite_checkpoint(ws, method, 0, _nan_weights)
    message = one_sentence_error(sdmb(ws, command, TASK, method, "0"))
    assert f"run {TASK}/{method}/seed0 met a non-finite action at step 0 of episode 0" in message


# ------------------------------------------------------------------------------ unreadable records
@pytest.mark.parametrize("record,command", [
    (f"**/data/{TASK}/dataset.json", ("train", TASK, "bc", "0")),
    (f"**/checkpoints/{TASK}/bc/seed0/history.json", ("evaluate", TASK, "bc", "0")),
    ("**/behaviour/pendulum/training.json", ("behaviour", "pendulum")),
])
def test_a_record_that_is_not_json_is_named(ws, record, command):
    path = only(ws, record)
    path.write_text(path.read_text()[:40])
    message = one_sentence_error(sdmb(ws, *command))
    assert f"{path.relative_to(ws)} is not valid JSON" in message


# --------------------------------------------------------------------------------- bad settings
@pytest.mark.parametrize("change,named", [
    (lambda smoke: smoke["overrides"]["dt"]["model"].update(embed_dim=33, n_head=2), "embed_dim (33) must be a multiple of n_head (2)"),
    (lambda smoke: smoke["overrides"]["dt"]["model"].update(dropout=1.5), "dropout must be in [0, 1), not 1.5"),
    (lambda smoke: smoke["overrides"]["sdmb"]["model"].update(bottleneck_layer="blocks.0.mlp.lif3"),
     "bottleneck_layer 'blocks.0.mlp.lif3' is not a LIF layer"),
    (lambda smoke: smoke["evaluation"].update(max_episode_steps=0), "max_episode_steps: expected a positive integer or null"),
    (lambda smoke: smoke.update(seeds=[0, 0]), "profiles.smoke.seeds: 0 is listed twice"),
], ids=["n_head", "dropout", "bottleneck_layer", "max_episode_steps", "seeds"])
def test_settings_that_would_crash_or_miscount_are_refused_when_params_yaml_is_loaded(workspace, change, named):  # noqa: F811
    edit_params(workspace, change, "bad.yaml")
    message = one_sentence_error(sdmb(workspace, "--params", "bad.yaml", "plan"))  # plan does no work: the load refuses
    assert message.startswith("sdmb: error: profiles.smoke") and named in message


@pytest.mark.parametrize("make", [lambda path: path.mkdir(), lambda path: path.write_bytes(bytes(range(256)) * 4)],
                         ids=["folder", "binary"])
def test_a_params_file_that_is_a_folder_or_binary_is_refused(workspace, tmp_path, make):  # noqa: F811
    make(tmp_path / "params")
    message = one_sentence_error(sdmb(workspace, "--params", str(tmp_path / "params"), "plan"))
    assert str(tmp_path / "params") in message


def test_a_negative_seed_is_refused(workspace):  # noqa: F811
    assert "the seed must be a non-negative integer, not '-1'" in one_sentence_error(
        sdmb(workspace, "train", TASK, "bc", "-1"))


@pytest.fixture
def read_only(tmp_path):
    """Make folders read-only for the test; root ignores permissions, so there the folder is made immutable too."""
    made = []

    def make(folder: Path) -> None:
        folder.chmod(0o555)
        made.append(folder)
        if os.geteuid() == 0 and subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode:
            pytest.skip("running as root on a file system without chattr: a folder cannot be made read-only")

    yield make
    for folder in made:
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(folder)], capture_output=True)
        folder.chmod(0o755)


def test_a_read_only_results_folder_is_named(ws, read_only):
    results = ws / "out" / "smoke" / "results"  # the smoke profile's tree (sdmb/core/layout.py)
    results.mkdir(parents=True, exist_ok=True)
    read_only(results)
    message = one_sentence_error(sdmb(ws, "evaluate", TASK, "bc", "0"))
    assert f"{results.relative_to(ws)} is not writable" in message
