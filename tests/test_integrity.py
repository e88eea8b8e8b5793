"""Faults a user meets, tried for real through the `sdmb` command line on a tiny smoke workspace.

Flipped and truncated dataset files, a corrupted checkpoint, a checkpoint crafted to run code
when unpickled, a tampered behaviour policy, a NaN loss, and a training run killed with
SIGKILL: each stops with one sentence naming the file and the fix, or (the kill) resumes and
ends bit-identical to a run that was never interrupted.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from sdmb.core.errors import UserError
from sdmb.core.integrity import CorruptArtifact, file_hash
from sdmb.running.checkpoints import load_checkpoint, load_plain

ROOT = Path(__file__).resolve().parents[1]
TASK = "pendulum-medium"

pytestmark = pytest.mark.slow


def sdmb(workdir: Path, *args: str, **kwargs):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "sdmb.cli", "--profile", "smoke", *args], cwd=workdir, env=env,
                          capture_output=True, text=True, **kwargs)


def one_sentence_error(result) -> str:
    assert result.returncode == 2, result.stderr[-3000:]
    lines = [line for line in result.stderr.splitlines() if line.startswith("sdmb: error: ")]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr[-3000:]
    return lines[0]


def only(workdir: Path, pattern: str) -> Path:
    found = [p for p in workdir.glob(pattern) if "/." not in str(p.relative_to(workdir))]
    assert len(found) == 1, (pattern, found)
    return found[0]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """params.yaml with a smaller smoke profile (a 2k-step behaviour policy, 400 training steps) and its dataset."""
    workdir = tmp_path_factory.mktemp("integrity")
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    smoke = params["profiles"]["smoke"]
    smoke["generation"] = {"domains": {"pendulum": {"total_timesteps": 2048, "eval_every": 1024, "eval_episodes": 2,
                                                    "dataset_steps": 1000, "random_episodes": 2}}}
    smoke["train"] = {"steps": 400, "eval_every": 100, "eval_episodes": 1, "log_every": 50, "lr": 1.0e-3}
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    made = sdmb(workdir, "dataset", TASK)
    assert made.returncode == 0, made.stderr[-3000:]
    return workdir


@pytest.fixture
def copy(workspace, tmp_path) -> Path:
    """A private copy of the workspace, free to corrupt."""
    shutil.copytree(workspace, tmp_path / "ws")
    return tmp_path / "ws"


def flip_middle(path: Path, count: int = 64) -> None:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + count] = bytes(b ^ 0xFF for b in data[middle:middle + count])
    path.write_bytes(bytes(data))


# ----------------------------------------------------------------------------------- datasets
def test_64_flipped_bytes_in_the_hdf5_stop_training_naming_the_file(copy):
    hdf5 = only(copy, f"**/{TASK}/**/main_data.hdf5")
    flip_middle(hdf5)
    message = one_sentence_error(sdmb(copy, "train", TASK, "bc", "0"))
    assert str(hdf5.relative_to(copy)) in message and "does not match the sha256 recorded in" in message
    assert "dvc pull" in message and f"sdmb --profile smoke dataset {TASK}" in message


def test_a_truncated_hdf5_stops_training_before_h5py_reads_it(copy):
    hdf5 = only(copy, f"**/{TASK}/**/main_data.hdf5")
    with open(hdf5, "r+b") as handle:
        handle.truncate(hdf5.stat().st_size // 2)
    message = one_sentence_error(sdmb(copy, "train", TASK, "bc", "0"))
    assert str(hdf5.relative_to(copy)) in message and "corrupted or truncated" in message


def test_a_corrupted_dataset_is_remade_by_its_command(copy):
    info_path = only(copy, f"**/{TASK}/dataset.json")
    recorded = json.loads(info_path.read_text())["sha256"]
    flip_middle(only(copy, f"**/{TASK}/**/main_data.hdf5"))
    assert sdmb(copy, "dataset", TASK).returncode == 0
    assert json.loads(info_path.read_text())["sha256"] == recorded  # regenerated bit for bit from the policy
    assert sdmb(copy, "train", TASK, "bc", "0").returncode == 0


# -------------------------------------------------------------------------------- checkpoints
@pytest.fixture
def trained(copy) -> Path:
    result = sdmb(copy, "train", TASK, "bc", "0")
    assert result.returncode == 0, result.stderr[-3000:]
    return copy


def test_a_corrupted_checkpoint_is_refused_before_it_is_unpickled(trained):
    model = only(trained, f"**/{TASK}/bc/seed0/model.pt")
    flip_middle(model)
    message = one_sentence_error(sdmb(trained, "evaluate", TASK, "bc", "0"))
    assert str(model.relative_to(trained)) in message and "history.json" in message
    assert f"sdmb --profile smoke train {TASK} bc 0" in message


def test_a_truncated_checkpoint_with_a_matching_record_is_still_refused(trained):
    model = only(trained, f"**/{TASK}/bc/seed0/model.pt")
    with open(model, "r+b") as handle:
        handle.truncate(model.stat().st_size // 2)
    _record(model)
    message = one_sentence_error(sdmb(trained, "evaluate", TASK, "bc", "0"))
    assert "cannot be read as a checkpoint" in message


class _RunsCode:
    """Unpickling this calls exec(), which writes the marker file: what a malicious checkpoint does."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('code ran')",)


def _record(model: Path) -> None:
    """Rewrite history.json's hash to match the file, as an attacker who controls the remote could."""
    history_path = model.parent / "history.json"
    history = json.loads(history_path.read_text())
    history["checkpoint"]["sha256"] = file_hash(model)
    history_path.write_text(json.dumps(history))


def test_a_checkpoint_that_runs_code_on_unpickling_is_refused(trained, tmp_path):
    model = only(trained, f"**/{TASK}/bc/seed0/model.pt")
    marker = tmp_path / "marker"
    payload = torch.load(model, weights_only=True)
    payload["meta"]["hook"] = _RunsCode(marker)
    torch.save(payload, model)
    _record(model)

    message = one_sentence_error(sdmb(trained, "evaluate", TASK, "bc", "0"))
    assert "is not a plain-data checkpoint" in message and "`exec`" in message and "not loaded" in message
    with pytest.raises(CorruptArtifact, match="plain-data"):
        load_checkpoint(model)
    assert not marker.exists()
    torch.load(model, weights_only=False)  # the file is a real threat: an ordinary unpickler runs it
    assert marker.read_text() == "code ran"


# ------------------------------------------------------------------------------ behaviour policies
def test_a_tampered_behaviour_policy_is_refused_before_sb3_unpickles_it(copy):
    policy = only(copy, "**/behaviour/pendulum/medium.zip")
    flip_middle(policy, count=16)
    shutil.rmtree(only(copy, f"**/{TASK}/dataset.json").parent)  # the dataset must be made from the policy again
    message = one_sentence_error(sdmb(copy, "dataset", TASK))
    assert str(policy.relative_to(copy)) in message and "training.json" in message and "dvc pull" in message


def test_a_corrupted_medium_replay_is_not_copied_into_a_new_dataset(copy):
    params = yaml.safe_load((copy / "params.yaml").read_text())
    params["profiles"]["smoke"]["tasks"] = ["pendulum-medium-replay"]
    (copy / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    replay = only(copy, "**/behaviour/pendulum/minari/**/medium-replay-v0/data/main_data.hdf5")
    flip_middle(replay)
    message = one_sentence_error(sdmb(copy, "dataset", "pendulum-medium-replay"))
    assert str(replay.relative_to(copy)) in message and "training.json" in message
    assert not list(copy.glob("**/pendulum-medium-replay/dataset.json"))


def test_a_behaviour_policy_without_a_recorded_hash_is_not_unpickled(copy):
    training_path = only(copy, "**/behaviour/pendulum/training.json")
    training = json.loads(training_path.read_text())
    del training["files"]
    training_path.write_text(json.dumps(training))
    shutil.rmtree(only(copy, f"**/{TASK}/dataset.json").parent)
    message = one_sentence_error(sdmb(copy, "dataset", TASK))
    assert "medium.zip has no recorded hash" in message and "not read" in message


# --------------------------------------------------------------------------------------- NaN loss
def test_a_nan_loss_stops_training_with_the_step_and_the_terms(tmp_path):
    from sdmb.running.training import TrainConfig, TrainingDiverged, train

    model = _tiny_bc()
    honest = model.loss
    calls = []

    def diverging(batch, progress):
        calls.append(progress)
        loss, terms = honest(batch, progress)
        if len(calls) >= 7:  # step 7 blows up
            loss = loss * float("nan")
            terms = {**terms, "action_loss": float("nan")}
        return loss, terms

    model.loss = diverging
    config = TrainConfig(steps=20, batch_size=8, eval_every=5, log_every=5, schedule="constant")
    with pytest.raises(TrainingDiverged) as caught:
        train(model, _sampler(), config, lambda step: [], tmp_path, torch.Generator().manual_seed(0), show_progress=False)
    message = str(caught.value)
    assert isinstance(caught.value, UserError)
    assert "stopped at step 7 of 20" in message and "the loss is nan" in message and "action_loss=nan" in message
    assert load_plain(tmp_path / "state.pt")["step"] == 5  # the last good state stays for a resume
    assert all(torch.isfinite(p).all() for p in model.parameters())  # the NaN step was never applied


# -------------------------------------------------------------------------------- kill -9, resume
def test_a_run_killed_with_sigkill_resumes_and_ends_bit_identical(workspace, tmp_path):
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    shutil.copytree(workspace, whole)
    shutil.copytree(workspace, killed)
    assert sdmb(whole, "train", TASK, "dt", "0").returncode == 0

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    process = subprocess.Popen([sys.executable, "-m", "sdmb.cli", "--profile", "smoke", "train", TASK, "dt", "0"],
                               cwd=killed, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not list(killed.glob(f"**/{TASK}/dt/seed0/state.pt")) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL
    state = only(killed, f"**/{TASK}/dt/seed0/state.pt")
    stopped_at = load_plain(state)["step"]
    assert 0 < stopped_at < 400
    assert not list(killed.glob(f"**/{TASK}/dt/seed0/model.pt"))  # nothing a later stage would take as done
    assert not list(killed.glob(f"**/{TASK}/dt/seed0/history.json"))

    resumed = sdmb(killed, "train", TASK, "dt", "0")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert re.search(r"(\d+)/400", resumed.stderr).group(1) == str(stopped_at)  # its bar starts there: resumed
    assert not state.exists()

    a, b = (torch.load(only(w, f"**/{TASK}/dt/seed0/model.pt"), weights_only=True) for w in (whole, killed))
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key in a["state_dict"]:
        assert torch.equal(a["state_dict"][key], b["state_dict"][key]), key
    ha, hb = (json.loads(only(w, f"**/{TASK}/dt/seed0/history.json").read_text()) for w in (whole, killed))
    for history in (ha, hb):
        history.pop("wall_time_s")
    assert ha == hb  # losses, evaluations (returns, firing rates), and the checkpoint's sha256: bit for bit


def test_a_state_saved_under_other_settings_is_not_resumed(tmp_path):
    from sdmb.running.training import TrainConfig, train

    config = TrainConfig(steps=30, batch_size=8, eval_every=10, log_every=10, schedule="constant")

    def stop_at_20(step):
        if step == 20:
            raise KeyboardInterrupt
        return []

    with pytest.raises(KeyboardInterrupt):
        train(_tiny_bc(), _sampler(), config, stop_at_20, tmp_path, torch.Generator().manual_seed(1),
              show_progress=False, fingerprint={"lr": 1})
    assert load_plain(tmp_path / "state.pt")["step"] == 10
    calls: list[int] = []
    history = train(_tiny_bc(), _sampler(), config, lambda step: calls.append(step) or [], tmp_path,
                    torch.Generator().manual_seed(1), show_progress=False, fingerprint={"lr": 2})
    assert calls == [10, 20] and history["steps"] == 30  # started over: evaluated at 10 again


def _tiny_bc():
    from baselines.bc import BC, BCConfig
    from sdmb.models.methods import Dims

    torch.manual_seed(0)
    return BC(BCConfig(hidden_dim=8), Dims(3, 1, 100))


def _sampler():
    import numpy as np

    from sdmb.running.trajectories import TrajectorySampler, compute_normalization

    rng = np.random.default_rng(0)
    states = rng.normal(size=(100, 3)).astype(np.float32)
    trajs = [{"observations": states[i:i + 50], "actions": np.tanh(states[i:i + 50, :1]), "rewards": np.ones(50)}
             for i in (0, 50)]
    return TrajectorySampler(trajs, compute_normalization(trajs, [-1.0], [1.0]), context_length=1, return_scale=1.0,
                             max_timestep=100)


def test_weights_digest_tells_the_same_policy_in_files_that_differ_only_in_metadata(tmp_path):
    import numpy as np

    from baselines.bc import BC, BCConfig
    from sdmb.running.checkpoints import save_checkpoint, weights_digest
    from sdmb.models.methods import Dims
    from sdmb.running.trajectories import Normalization

    torch.manual_seed(0)
    dims, config = Dims(state_dim=3, action_dim=2, max_episode_steps=10), BCConfig(hidden_dim=8, n_hidden=1)
    model = BC(config, dims)
    norm = Normalization(np.zeros(3, np.float32), np.ones(3, np.float32), -np.ones(2, np.float32), np.ones(2, np.float32))
    paths = [tmp_path / f"{name}.pt" for name in ("a", "b", "c")]
    save_checkpoint(paths[0], "bc", model, config, dims, norm, {"dataset": {"curve": [1, 2, 3]}})
    save_checkpoint(paths[1], "bc", model, config, dims, norm, {"dataset": {"curve": [1, 2]}})  # the record only
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] += 1e-6  # one weight, by a hair
    save_checkpoint(paths[2], "bc", model, config, dims, norm, {"dataset": {"curve": [1, 2, 3]}})
    files, weights = [file_hash(p) for p in paths], [weights_digest(p) for p in paths]
    assert files[0] != files[1] and weights[0] == weights[1]
    assert weights[2] != weights[0]


# ------------------------------------------------------------- Algorithm 1's trained neuron parameters
def test_a_run_with_trained_neurons_records_each_layers_decay_and_threshold(copy):
    method = "sdmb@train_neurons=true"
    for stage in ("train", "evaluate"):
        done = sdmb(copy, stage, TASK, method, "0")
        assert done.returncode == 0, done.stderr[-3000:]
    metrics = json.loads(only(copy, f"**/runs/{TASK}/{method}/seed0/metrics.json").read_text())
    recorded = metrics["neuron_parameters"]
    assert set(recorded) == set(metrics["firing_rates"])  # every LIF layer of the model
    assert all(0 < p["decay"] < 1 and p["threshold"] > 0 for p in recorded.values())
    assert any((p["decay"], p["threshold"]) != (0.25, 0.5) for p in recorded.values())  # trained: they moved


# ------------------------------------------------------------------ one result, whichever engine runs it
def test_a_job_started_without_snakemakes_thread_setting_trains_the_same_weights(copy, tmp_path):
    """`dvc repro` and a plain `sdmb train` set no SDMB_THREADS: the job still runs on the threads it declares."""
    from sdmb.running.checkpoints import weights_digest

    plain = tmp_path / "plain"
    shutil.copytree(copy, plain)
    env = {k: v for k, v in os.environ.items() if k not in ("SDMB_THREADS", "OMP_NUM_THREADS")}
    env["PYTHONPATH"] = str(ROOT)
    started = subprocess.run([sys.executable, "-m", "sdmb.cli", "--profile", "smoke", "train", TASK, "bc", "0"],
                             cwd=plain, env=env, capture_output=True, text=True)
    assert started.returncode == 0, started.stderr[-3000:]
    history = json.loads(only(plain, f"**/{TASK}/bc/seed0/history.json").read_text())
    assert history["threads"] == 1  # what the job declares (sdmb/pipeline/resources.py), not torch's default of every core
    assert sdmb(copy, "train", TASK, "bc", "0").returncode == 0  # as the Snakefile runs it: SDMB_THREADS=1
    digests = {weights_digest(only(w, f"**/{TASK}/bc/seed0/model.pt")) for w in (plain, copy)}
    assert len(digests) == 1
