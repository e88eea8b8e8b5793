"""Trust nothing that arrives from outside (issue #24, points 1, 2 and 9), tried through the `sdmb` command line.

A behaviour policy zip never runs code; the hashes git holds (dvc.lock, the tree's
results/manifest.json) hold a tampered file whose record beside it was rewritten to match, while a
file this machine remade after a settings change is accepted; and `sdmb tables` in a fresh clone
keeps every record of the manifest and leaves the frozen tree byte-identical.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch
import yaml

from sdmb.core.integrity import file_hash
from tests.test_integrity import ROOT, TASK, copy, flip_middle, one_sentence_error, only, sdmb  # noqa: F401 (copy: a fixture)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """params.yaml with a smaller smoke profile (a 2k-step behaviour policy, BC alone, 100 steps) and its dataset."""
    workdir = tmp_path_factory.mktemp("trust")
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    smoke = params["profiles"]["smoke"]
    smoke["methods"] = ["bc"]
    smoke["generation"] = {"domains": {"pendulum": {"total_timesteps": 2048, "eval_every": 1024, "eval_episodes": 2,
                                                    "dataset_steps": 1000, "random_episodes": 2}}}
    smoke["train"] = {"steps": 100, "eval_every": 100, "eval_episodes": 1, "log_every": 50, "lr": 1.0e-3}
    smoke["evaluation"] = {"episodes": 1}
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (workdir / "paper").mkdir()
    shutil.copy(ROOT / "paper" / "reported.csv", workdir / "paper")
    made = sdmb(workdir, "dataset", TASK)
    assert made.returncode == 0, made.stderr[-3000:]
    return workdir


def set_smoke(workdir: Path, section: str, **settings) -> None:
    """Change settings of the smoke profile, as a user editing params.yaml does."""
    params = yaml.safe_load((workdir / "params.yaml").read_text())
    smoke = params["profiles"]["smoke"]
    if section == "generation":
        smoke["generation"]["domains"]["pendulum"].update(settings)
    else:
        smoke[section].update(settings)
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


# ------------------------------------------------------------------------- 1. policies run no code
class _RunsCode:
    """Unpickling this calls exec(), which writes the marker file: what a crafted policy zip does."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('code ran')",)


def rewrite_zip(policy: Path, members: dict[str, bytes]) -> None:
    """Replace members of the policy zip, rewrite its sha256 in training.json (as whoever controls a remote can),
    and delete the dataset, which must then be made from the policy again."""
    with zipfile.ZipFile(policy) as archive:
        members = {**{name: archive.read(name) for name in archive.namelist()}, **members}
    with zipfile.ZipFile(policy, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    training_path = policy.parent / "training.json"
    training = json.loads(training_path.read_text())
    training["files"]["medium.zip"] = file_hash(policy)
    training_path.write_text(json.dumps(training))
    shutil.rmtree(policy.parents[2] / TASK)  # data/behaviour/<domain>/medium.zip -> data/<task>


def craft_policy(workdir: Path, entry: str, marker: Path) -> Path:
    """medium.zip with `entry` of its data JSON a cloudpickle payload that would write `marker`."""
    policy = only(workdir, "**/behaviour/pendulum/medium.zip")
    with zipfile.ZipFile(policy) as archive:
        data = json.loads(archive.read("data"))
    data[entry] = {":type:": "<class 'object'>", ":serialized:": base64.b64encode(pickle.dumps(_RunsCode(marker))).decode()}
    rewrite_zip(policy, {"data": json.dumps(data).encode()})
    return policy


def test_a_policy_zip_with_an_unknown_pickled_entry_is_refused_and_runs_nothing(copy, tmp_path):
    marker = tmp_path / "marker"
    policy = craft_policy(copy, "hook", marker)
    message = one_sentence_error(sdmb(copy, "dataset", TASK))
    assert str(policy.relative_to(copy)) in message and "(hook)" in message and "not loaded" in message
    assert not marker.exists()


def test_a_pickled_entry_the_harness_knows_is_replaced_never_unpickled(copy, tmp_path):
    marker = tmp_path / "marker"
    craft_policy(copy, "policy_class", marker)
    made = sdmb(copy, "dataset", TASK)
    assert made.returncode == 0, made.stderr[-3000:]
    assert not marker.exists()


def test_a_policy_zip_whose_tensor_file_would_run_code_is_refused(copy, tmp_path):
    marker = tmp_path / "marker"
    policy = only(copy, "**/behaviour/pendulum/medium.zip")
    tensors = io.BytesIO()
    torch.save({"weights": _RunsCode(marker)}, tensors)
    rewrite_zip(policy, {"policy.pth": tensors.getvalue()})
    message = one_sentence_error(sdmb(copy, "dataset", TASK))
    assert str(policy.relative_to(copy)) in message and "`exec`" in message and "not loaded" in message
    assert not marker.exists()


def test_the_safe_loader_rolls_out_the_dataset_plain_sb3_load_rolls_out(workspace, tmp_path, monkeypatch):
    from sdmb.data import behaviour
    from sdmb.data.datasets import dataset_hash

    monkeypatch.chdir(tmp_path)
    home = only(workspace, "**/behaviour/pendulum/training.json").parent
    training = json.loads((home / "training.json").read_text())
    generation = behaviour.GenerationConfig(**training["config"], dataset_steps=1000)
    dataset_id = behaviour.generated_id("pendulum", "medium")
    behaviour._rollout(home, "medium", training, tmp_path / "safe", generation)
    plain = lambda path, algorithm, task, hyperparameters, restore: algorithm.load(path, device="cpu")  # noqa: E731
    monkeypatch.setattr(behaviour, "load_policy", plain)
    behaviour._rollout(home, "medium", training, tmp_path / "plain", generation)
    safe = dataset_hash(tmp_path / "safe", [dataset_id])
    assert safe == dataset_hash(tmp_path / "plain", [dataset_id])
    made = json.loads(only(workspace, f"**/{TASK}/dataset.json").read_text())
    assert safe == made["sha256"]  # and the one `sdmb dataset` made


# ------------------------------------------------------------------- 2. git's record comes first
def lock_dataset(workdir: Path) -> Path:
    """dvc.lock and the DVC cache's `.dir` listing for the task's data folder, as `dvc commit` writes them."""
    folder = only(workdir, f"**/{TASK}/dataset.json").parent
    entries = [{"md5": file_hash(p, "md5"), "relpath": p.relative_to(folder).as_posix()}
               for p in sorted(folder.rglob("*")) if p.is_file()]
    listing = json.dumps(entries).encode()
    md5 = hashlib.md5(listing).hexdigest() + ".dir"
    cache = workdir / ".dvc/cache/files/md5" / md5[:2]
    cache.mkdir(parents=True)
    (cache / md5[2:]).write_bytes(listing)
    stage = {"cmd": f"sdmb --profile smoke dataset {TASK}",
             "outs": [{"path": folder.relative_to(workdir).as_posix(), "hash": "md5", "md5": md5}]}
    (workdir / "dvc.lock").write_text(yaml.safe_dump({"schema": "2.0", "stages": {f"dataset-{TASK}": stage}}))
    return folder


def tamper_dataset(folder: Path) -> None:
    """Flip bytes of the HDF5 and rewrite dataset.json to match, as whoever controls a remote can."""
    from sdmb.core.io import hashes_of

    hdf5 = only(folder, "**/main_data.hdf5")
    flip_middle(hdf5)
    info = json.loads((folder / "dataset.json").read_text())
    for part in info["parts"]:
        part["sha256"], part["files"] = hashes_of(folder / part["id"])
    info["sha256"] = hashlib.sha256("".join(f"{p['id']}:{p['sha256']}\n" for p in info["parts"]).encode()).hexdigest()
    (folder / "dataset.json").write_text(json.dumps(info))


def test_dvc_lock_holds_a_tampered_dataset_and_accepts_one_remade_after_a_settings_change(copy):
    folder = lock_dataset(copy)
    tamper_dataset(folder)
    message = one_sentence_error(sdmb(copy, "train", TASK, "bc", "0"))
    assert str(folder.relative_to(copy)) in message and "dvc.lock" in message and "did not make it" in message
    assert "verify true" in message and f"delete {folder.relative_to(copy)}" in message

    set_smoke(copy, "generation", dataset_steps=800)  # the data are no longer the frozen ones: remade here
    assert sdmb(copy, "dataset", TASK).returncode == 0
    trained = sdmb(copy, "train", TASK, "bc", "0")
    assert trained.returncode == 0, trained.stderr[-3000:]


def test_the_manifest_holds_a_tampered_checkpoint_and_accepts_one_retrained_after_a_settings_change(copy):
    for stage in ("train", "evaluate"):
        assert sdmb(copy, stage, TASK, "bc", "0").returncode == 0
    assert sdmb(copy, "tables").returncode == 0  # the tree's manifest now records the checkpoint
    manifest_path = only(copy, "**/results/manifest.json")
    recorded = json.loads(manifest_path.read_text())["runs"][f"{TASK}/bc/seed0"]["checkpoint"]["sha256"]

    model = only(copy, f"**/{TASK}/bc/seed0/model.pt")
    payload = torch.load(model, weights_only=True)
    next(iter(payload["state_dict"].values())).add_(1.0)  # other weights, same plain-data format
    torch.save(payload, model)
    history_path = model.parent / "history.json"
    history = json.loads(history_path.read_text())
    history["checkpoint"]["sha256"] = file_hash(model)  # the record beside it rewritten to match
    history_path.write_text(json.dumps(history))
    message = one_sentence_error(sdmb(copy, "evaluate", TASK, "bc", "0"))
    assert str(model.relative_to(copy)) in message and "manifest.json" in message and "did not make it" in message
    assert sdmb(copy, "tables").returncode == 0
    assert json.loads(manifest_path.read_text())["runs"][f"{TASK}/bc/seed0"]["checkpoint"]["sha256"] == recorded

    set_smoke(copy, "train", lr=2.0e-3)  # a changed hyperparameter: the retrained checkpoint is not the frozen one
    for stage in ("train", "evaluate"):
        done = sdmb(copy, stage, TASK, "bc", "0")
        assert done.returncode == 0, done.stderr[-3000:]
    assert sdmb(copy, "tables").returncode == 0
    assert json.loads(manifest_path.read_text())["runs"][f"{TASK}/bc/seed0"]["checkpoint"]["sha256"] == file_hash(model)


# -------------------------------------------------------------- 3. the trust root never erases itself
def test_tables_in_a_fresh_clone_keep_every_record_and_leave_the_frozen_tree_byte_identical(tmp_path):
    """The committed results/ without data/ or checkpoints/, as `git clone` leaves them before `dvc pull`."""
    clone = tmp_path / "clone"
    shutil.copytree(ROOT / "results", clone / "results")
    (clone / "paper").mkdir()
    shutil.copy(ROOT / "params.yaml", clone)
    shutil.copy(ROOT / "paper" / "reported.csv", clone / "paper")
    frozen = yaml.safe_load((ROOT / "params.yaml").read_text())["paths"]["frozen_profile"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "sdmb.cli", "--profile", frozen, "tables"], cwd=clone, env=env,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    changed = [p.relative_to(clone).as_posix() for p in sorted((clone / "results").rglob("*")) if p.is_file()
               and p.read_bytes() != (ROOT / p.relative_to(clone)).read_bytes()]
    assert changed == []
    added = {p.relative_to(clone).as_posix() for p in (clone / "results").rglob("*") if p.is_file()}
    assert all((ROOT / name).is_file() for name in added)



def test_dvc_lock_is_read_from_where_the_process_is_now(tmp_path, monkeypatch):
    """A process that changes directory (a test run, a reproduction) reads the dvc.lock there, not one it read before."""
    from sdmb.core.integrity import locked_md5

    for name, md5 in (("a", "0" * 32), ("b", "1" * 32)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "dvc.lock").write_text(
            f"schema: '2.0'\nstages:\n  s:\n    cmd: x\n    outs:\n    - path: model.pt\n      hash: md5\n      md5: '{md5}'\n")
    monkeypatch.chdir(tmp_path / "a")
    assert locked_md5("model.pt") == "0" * 32
    monkeypatch.chdir(tmp_path / "b")
    assert locked_md5("model.pt") == "1" * 32
