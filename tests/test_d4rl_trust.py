"""`sdmb import-d4rl` checks a D4RL file as the harness checks the data it makes (issue 41, item 3).

Each file here is D4RL's layout with one thing crafted: NaN or inf values, strings where flags belong,
arrays whose bytes lie in other files (external links, external raw storage, virtual datasets), a
compound dtype, a group or a scalar where an array belongs, shapes too large to hold or not the task's,
and paths that are no regular file. Each must end in one `sdmb: error:` sentence naming what is wrong,
exit 2, and leave nothing under the tree's data/ nor in the temporary folder; so must a device too full
to hold the dataset (a real small tmpfs) and ENOSPC while writing. The crafted cases run the command
line's `main` in this process (a subprocess costs ~3.5 s of imports each); one of them, and the full-disk
case, run it as a subprocess, the way tests/test_d4rl.py does.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest

from sdmb import cli
from sdmb.core.errors import UserError
from test_d4rl import TASK, write_d4rl_file  # tests/ is on sys.path (no __init__.py)

ROOT = Path(__file__).resolve().parents[1]
ROWS = 347  # write_d4rl_file's rows: four episodes and an unfinished tail


@pytest.fixture
def place(tmp_path, monkeypatch) -> dict[str, Path]:
    """A tree to import into and a temporary folder of its own, both watched for leftovers."""
    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setenv("TMPDIR", str(temp))
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    return {"tree": tmp_path / "tree", "temp": temp, "files": tmp_path}


def import_d4rl(file: Path, tree: Path) -> list[str]:
    return ["--params", str(ROOT / "params.yaml"), "--profile", "smoke", "--root", str(tree), "import-d4rl", str(file), "--task", TASK]


def refused(file: Path, place: dict[str, Path], capsys) -> str:
    """The one sentence `sdmb import-d4rl FILE` ends with (exit 2, no traceback), nothing left behind."""
    with pytest.raises(SystemExit) as ended:
        cli.main(import_d4rl(file, place["tree"]))
    err = capsys.readouterr().err
    assert ended.value.code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sdmb: error: ") and "Traceback" not in err, err
    nothing_left(place)
    return lines[0]


def nothing_left(place: dict[str, Path]) -> None:
    data = place["tree"] / "data"
    assert not data.exists() or not any(data.iterdir()), list(data.iterdir())
    assert not any(place["temp"].iterdir()), list(place["temp"].iterdir())


def crafted(path: Path, **replace) -> Path:
    """D4RL's file of the smoke task, each array named in `replace` written instead by its writer (handle, key, original array)."""
    arrays = write_d4rl_file(path, drop=tuple(replace))
    with h5py.File(path, "a") as handle:
        for key, write in replace.items():
            write(handle, key, arrays[key])
    return path


def with_value(change):
    """A writer storing `change(original)`."""
    return lambda handle, key, original: handle.__setitem__(key, change(original))


def stored(value):
    """A writer storing `value` (an array, a scalar, or an h5py link) in the array's place."""
    return lambda handle, key, original: handle.__setitem__(key, value)


def planted(row: int, value: float, column: int | None = None):
    def change(array):
        array = array.copy()
        array[(row, column) if column is not None else row] = value
        return array
    return with_value(change)


def other_file(folder: Path) -> Path:
    """A second HDF5 file whose arrays a crafted file points at."""
    other = folder / "other.hdf5"
    with h5py.File(other, "w") as handle:
        handle["rewards"] = np.full(ROWS, 7.0, np.float32)
    return other


def test_nan_rewards_are_refused_naming_the_key_and_row(place, capsys):
    file = crafted(place["files"] / "f.hdf5", rewards=planted(123, np.nan))
    assert "its 'rewards' holds NaN or inf at row 123" in refused(file, place, capsys)


def test_inf_observations_are_refused_naming_the_key_and_row(place, capsys):
    file = crafted(place["files"] / "f.hdf5", observations=planted(40, np.inf, column=2))
    assert "its 'observations' holds NaN or inf at row 40" in refused(file, place, capsys)


def test_actions_beyond_the_stored_dtype_are_refused(place, capsys):
    """float64 actions of 1e300 become inf as the action space's float32: refused, not imported as inf."""
    file = crafted(place["files"] / "f.hdf5", actions=with_value(lambda a: np.where(np.arange(len(a))[:, None] == 9, 1e300, a.astype(np.float64))))
    assert "its 'actions' holds a value beyond the range of float32, the dtype it is stored as, at row 9" in refused(file, place, capsys)


def test_string_terminals_are_refused(place, capsys):
    file = crafted(place["files"] / "f.hdf5", terminals=with_value(lambda t: np.array([str(bool(v)).encode() for v in t])))
    assert "its 'terminals' has dtype string, not a boolean or integer 0/1 one" in refused(file, place, capsys)


def test_integer_flags_other_than_0_or_1_are_refused(place, capsys):
    file = crafted(place["files"] / "f.hdf5", timeouts=with_value(lambda t: np.where(np.arange(len(t)) == 77, 2, t).astype(np.int8)))
    assert "its 'timeouts' holds a value other than 0 or 1 at row 77" in refused(file, place, capsys)


def test_integer_flags_of_0_and_1_import_as_booleans(place, capsys):
    """What D4RL's own loader accepts still imports: terminals stored as 0/1 integers, rewards as [N, 1]."""
    file = crafted(place["files"] / "f.hdf5", terminals=with_value(lambda t: t.astype(np.int64)),
                   rewards=with_value(lambda r: r[:, None]))
    assert cli.run(import_d4rl(file, place["tree"])) == 0
    info = json.loads((place["tree"] / "data" / TASK / "dataset.json").read_text())
    assert info["episodes"] == 4 and info["origin"]["transitions"] == ROWS


def test_an_external_link_is_refused(place, capsys):
    other = other_file(place["files"])
    file = crafted(place["files"] / "f.hdf5", rewards=stored(h5py.ExternalLink(str(other), "/rewards")))
    assert f"its 'rewards' is an external link to {other}:/rewards, another file" in refused(file, place, capsys)


def test_a_soft_link_through_an_external_link_is_refused(place, capsys):
    """A soft link stays inside the file, but its path may cross an external link: it is walked, never opened."""
    other = other_file(place["files"])

    def write(handle, key, _):
        handle["elsewhere"] = h5py.ExternalLink(str(other), "/")
        handle[key] = h5py.SoftLink("/elsewhere/rewards")
    assert "its 'rewards' is an external link to" in refused(crafted(place["files"] / "f.hdf5", rewards=write), place, capsys)


def test_a_dangling_soft_link_is_refused(place, capsys):
    file = crafted(place["files"] / "f.hdf5", rewards=stored(h5py.SoftLink("/nowhere")))
    assert "its 'rewards' is a link to /nowhere, which does not exist" in refused(file, place, capsys)


def test_external_raw_storage_is_refused(place, capsys):
    """Raw storage in another file (here stand-in bytes for /etc/passwd): its bytes would be the rewards."""
    outside = place["files"] / "passwd"
    outside.write_bytes(b"root:x:0:0:root:/root:/bin/bash\n" * 64)
    file = crafted(place["files"] / "f.hdf5",
                   rewards=lambda h, k, _: h.create_dataset(k, (ROWS,), "f4", external=[(str(outside), 0, ROWS * 4)]))
    assert f"its 'rewards' keeps its bytes outside the file, in {outside}" in refused(file, place, capsys)


def test_a_virtual_dataset_is_refused(place, capsys):
    other = other_file(place["files"])

    def write(handle, key, _):
        layout = h5py.VirtualLayout(shape=(ROWS,), dtype="f4")
        layout[:] = h5py.VirtualSource(str(other), "rewards", shape=(ROWS,))
        handle.create_virtual_dataset(key, layout)
    assert "its 'rewards' is a virtual dataset" in refused(crafted(place["files"] / "f.hdf5", rewards=write), place, capsys)


def test_a_compound_dtype_is_refused(place, capsys):
    file = crafted(place["files"] / "f.hdf5", rewards=stored(np.zeros(ROWS, [("a", "f4"), ("b", "f4")])))
    assert "its 'rewards' has dtype compound, not a numeric (float or integer) one" in refused(file, place, capsys)


def test_a_group_where_an_array_belongs_is_refused(place, capsys):
    file = crafted(place["files"] / "f.hdf5", actions=lambda h, k, _: h.create_group(k).__setitem__("x", np.zeros(ROWS)))
    assert "its 'actions' is a group, where D4RL's file holds an array" in refused(file, place, capsys)


def test_a_scalar_where_an_array_belongs_is_refused(place, capsys):
    file = crafted(place["files"] / "f.hdf5", rewards=stored(1.0))
    assert "its 'rewards' is a scalar, where D4RL's file holds an array" in refused(file, place, capsys)


def test_a_huge_declared_shape_is_refused_before_any_read(place, capsys, monkeypatch):
    """(2^34, 4) observations and 2^34 rows of everything else, chunked, never written: a few KB on disk, 256+ GiB read."""
    def huge(handle, key, _):
        width = {"observations": 4, "next_observations": 4, "actions": 1}.get(key)
        handle.create_dataset(key, (2**34, width) if width else (2**34,), bool if key in ("terminals", "timeouts") else "f4",
                              chunks=(1024, width) if width else (1024,))
    keys = ("observations", "next_observations", "actions", "rewards", "terminals", "timeouts")
    file = crafted(place["files"] / "f.hdf5", **dict.fromkeys(keys, huge))
    assert file.stat().st_size < 100_000
    monkeypatch.setattr(h5py.Dataset, "__getitem__", lambda *a: pytest.fail("an array was read"))
    line = refused(file, place, capsys)
    assert "declares 17,179,869,184 rows" in line and "GiB an imported file may take" in line, line


def test_a_huge_declared_observations_array_is_refused_by_its_shape(place, capsys):
    file = crafted(place["files"] / "f.hdf5", observations=lambda h, k, _: h.create_dataset(k, (2**34, 4), "f4", chunks=(1024, 4)))
    assert "its 'observations' has shape (17179869184, 4), InvertedPendulum-v5 needs (347, 4)" in refused(file, place, capsys)


def test_an_uncompressed_array_the_file_does_not_store_is_refused(place, capsys):
    """Declared rows of an unfiltered dataset that were never written would read as fill values: not data."""
    file = crafted(place["files"] / "f.hdf5", rewards=lambda h, k, _: h.create_dataset(k, (ROWS,), "f4"))
    assert f"its 'rewards' declares {ROWS * 4:,} bytes but the file stores 0 of them" in refused(file, place, capsys)


def test_a_wrong_length_rewards_array_is_named(place, capsys):
    file = crafted(place["files"] / "f.hdf5", rewards=with_value(lambda r: np.concatenate([r, r[:5]])))
    line = refused(file, place, capsys)
    assert f"its 'rewards' has shape ({ROWS + 5},), InvertedPendulum-v5 needs ({ROWS},) (the rows of the other arrays)" in line, line


@pytest.mark.parametrize("kind", ["device", "folder", "FIFO"])
def test_a_path_that_is_no_regular_file_is_said_to_be_so(place, capsys, kind):
    if kind == "device":
        path = Path("/dev/zero")
    elif kind == "folder":
        path = place["files"] / "folder.hdf5"
        path.mkdir()
    else:
        path = place["files"] / "fifo.hdf5"
        os.mkfifo(path)
    line = refused(path, place, capsys)
    assert f"{path} is a {kind}, not a regular HDF5 file" in line and "does not exist" not in line, line


def test_enospc_while_writing_is_one_sentence_and_leaves_nothing(place, capsys, monkeypatch):
    import minari

    def full(*args, **kwargs):
        (Path(os.environ["MINARI_DATASETS_PATH"]) / "half-written.hdf5").write_bytes(b"\0" * 1000)
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(minari, "create_dataset_from_buffers", full)
    line = refused(crafted(place["files"] / "f.hdf5"), place, capsys)
    assert f"no space left on device at {place['tree'] / 'data'}" in line and "free space and rerun" in line, line


def test_a_file_changed_while_it_is_imported_is_refused(place, capsys, monkeypatch):
    """The recorded sha256 must be of the bytes read: a file rewritten between the read and the hash is not imported."""
    from sdmb.data import d4rl

    hash_of = d4rl.sha256_of

    def written_meanwhile(path):
        with open(path, "ab") as handle:
            handle.write(b"\0")
        return hash_of(path)
    monkeypatch.setattr(d4rl, "sha256_of", written_meanwhile)
    assert "changed while it was imported" in refused(crafted(place["files"] / "f.hdf5"), place, capsys)


def sdmb(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    environ = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-m", "sdmb.cli", *args], cwd=ROOT, env=environ, capture_output=True, text=True)


def one_sentence(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 2, (result.returncode, result.stderr[-3000:])
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sdmb: error: ") and "Traceback" not in result.stderr, result.stderr[-3000:]
    return lines[0]


def test_the_command_refuses_an_external_link_as_a_process(place):
    other = other_file(place["files"])
    file = crafted(place["files"] / "f.hdf5", rewards=stored(h5py.ExternalLink(str(other), "/rewards")))
    line = one_sentence(sdmb(*import_d4rl(file, place["tree"]), env={"TMPDIR": str(place["temp"])}))
    assert "its 'rewards' is an external link to" in line
    nothing_left(place)


def long_episodes_file(path: Path, rows: int) -> None:
    """The smoke task's shapes, episodes of 1000 steps: `rows` of them take about 46 bytes each once imported."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as handle:
        handle["observations"] = rng.standard_normal((rows, 4)).astype(np.float32)
        handle["actions"] = rng.uniform(-1, 1, (rows, 1)).astype(np.float32)
        handle["rewards"] = rng.uniform(0, 1, rows).astype(np.float32)
        handle["terminals"] = np.arange(rows) % 1000 == 999
        handle["timeouts"] = np.zeros(rows, bool)


@pytest.fixture
def small_disk(tmp_path):
    """A 2 MB tmpfs (root only; elsewhere the ENOSPC test above stands in)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"a tmpfs cannot be mounted here ({made.stderr.strip() or 'mount failed'}): needs root")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_device_too_full_for_the_dataset_is_refused_before_writing(place, small_disk):
    """Before this check HDF5 wrote until ENOSPC and the process died of SIGSEGV, its temporary folder left filling the disk."""
    file = place["files"] / "long.hdf5"
    long_episodes_file(file, 60_000)  # about 4 MB to write, 2 MB free
    tree = small_disk / "tree"
    line = one_sentence(sdmb(*import_d4rl(file, tree), env={"TMPDIR": str(place["temp"])}))
    assert f"no space left on device at {small_disk}" in line and "free space and rerun" in line, line
    nothing_left({**place, "tree": tree})
    assert shutil.disk_usage(small_disk).used < 100_000


def test_a_dataset_with_a_nan_reward_is_refused_by_the_training_loader(tmp_path):
    """Whatever its source (here a local Minari copy, its hashes right): NaN data or references never reach a trainer."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    from sdmb.data.datasets import load_dataset, minari_root, record_dataset

    folder = tmp_path / "data" / TASK
    rng, spec = np.random.default_rng(2), gym.spec("InvertedPendulum-v5")
    rewards = [rng.uniform(0, 1, 20) for _ in range(3)]
    rewards[1][13] = np.nan
    buffers = [EpisodeBuffer(id=k, observations=rng.standard_normal((21, 4)), actions=rng.uniform(-1, 1, (20, 1)).astype(np.float32),
                             rewards=rewards[k], terminations=np.arange(20) == 19, truncations=np.zeros(20, bool)) for k in range(3)]
    with minari_root(folder):
        minari.create_dataset_from_buffers("local/pendulum/nan-v0", buffers, env=spec, eval_env=spec, algorithm_name="none",
                                           author="none", author_email="none", code_permalink="none", description="a NaN reward")
    record_dataset(TASK, folder, ["local/pendulum/nan-v0"], "local", reference=(0.0, float("nan")))
    with pytest.raises(UserError, match=rf"the dataset of task '{TASK}' \(.*\) records the reference returns \[0.0, nan\], not two finite"):
        load_dataset(TASK, folder)
    record_dataset(TASK, folder, ["local/pendulum/nan-v0"], "local", reference=(0.0, 20.0))
    with pytest.raises(UserError, match=rf"the dataset of task '{TASK}' \(.*\) holds NaN or inf in its 'rewards' \(episode 1, step 13\)"):
        load_dataset(TASK, folder)
