"""`sdmb tables` writes its report set as one unit (sdmb/core/staging.py): killed at any point, the next start
finds the whole old set or the whole new one, and no temporary file.

The real case: the committed quick tree copied to a scratch folder, one run's metrics removed so that the new
set differs from the committed one, `sdmb tables` killed with SIGKILL after its k-th rename for several k
(its staged writes, the journal, the commit's renames), each followed by the recovery every next command runs.
A unit case kills the staging protocol itself at every one of its steps, in process.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from sdmb.core.layout import Paths
from sdmb.core.staging import JOURNAL, recover, recover_tables, staged, staging_dir

REPO = Path(__file__).resolve().parents[1]
TREE = Path("out/quick")
REMOVED_RUN = TREE / "results/runs/hopper-medium/bc/seed2/metrics.json"
SET = ("tables.md", "tables.csv", "runs.csv", "summary.json", "claims.md", "claims.csv", "manifest.json",
       "figures/*", "plots/*", "metrics/*")  # under results/: what `sdmb tables` writes
RENAME_DELAY_S = 0.1  # each rename waits this long first, so a kill lands between two renames

# `sdmb tables` with every os.replace logged (the target, one line) before it happens, a little later.
SLOWED_TABLES = f"""
import os, sys, time
log, real = open(sys.argv[1], "a", buffering=1), os.replace
def logged(source, target, *args, **kwargs):
    log.write(f"{{target}}\\n")
    time.sleep({RENAME_DELAY_S})
    return real(source, target, *args, **kwargs)
os.replace = logged
from sdmb.cli import main
sys.argv = ["sdmb", "--profile", "quick", "tables"]
main()
"""


def _workspace(where: Path) -> Path:
    """params.yaml (quick's bootstrap cut to 200 replicates, for speed), the paper's numbers, the quick tree."""
    where.mkdir(parents=True)
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["profiles"]["quick"]["bootstrap_reps"] = 200
    (where / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    shutil.copytree(REPO / "paper", where / "paper")
    shutil.copytree(REPO / TREE, where / TREE)
    (where / REMOVED_RUN).unlink()
    return where


def report_set(workdir: Path) -> dict[str, str]:
    """Each file of the set -> its sha256 (the manifest's without its bookkeeping: when and from which commit)."""
    results = workdir / TREE / "results"
    found = {}
    for pattern in SET:
        for path in sorted(results.glob(pattern)):
            data = path.read_bytes()
            if path.name == "manifest.json":
                data = json.dumps({k: v for k, v in json.loads(data).items() if k not in ("created", "git")}).encode()
            found[str(path.relative_to(results))] = hashlib.sha256(data).hexdigest()
    return found


def leftovers(workdir: Path) -> list[str]:
    tree = workdir / TREE
    return sorted(str(p.relative_to(tree)) for p in tree.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".sdmb-staging"))


def slowed_tables(workdir: Path, log: Path, kill_after: int | None = None) -> bool:
    """Run `sdmb tables` with logged renames; SIGKILL it once `kill_after` renames are logged. Was it killed?"""
    process = subprocess.Popen([sys.executable, "-c", SLOWED_TABLES, str(log)], cwd=workdir, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300  # a safety net against a hang, not a timing
    while kill_after is not None and process.poll() is None and time.monotonic() < deadline:
        if log.exists() and len(log.read_text().splitlines()) >= kill_after:
            os.killpg(process.pid, signal.SIGKILL)
            break
        time.sleep(0.01)
    _, err = process.communicate(timeout=300)
    if process.returncode not in (0, -signal.SIGKILL):
        raise AssertionError(f"sdmb tables failed ({process.returncode}): {err.decode()[-2000:]}")
    return process.returncode == -signal.SIGKILL


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> dict:
    """The committed set (old), and the set and rename log of one uninterrupted run (new)."""
    scratch = tmp_path_factory.mktemp("atomicity")
    pristine = _workspace(scratch / "pristine")
    done = shutil.copytree(pristine, scratch / "uninterrupted")
    log = scratch / "uninterrupted.log"
    assert not slowed_tables(done, log)
    renames = log.read_text().splitlines()
    old, new = report_set(pristine), report_set(done)
    assert leftovers(done) == []
    assert [k for k in old if old[k] != new.get(k)], "the new set must differ from the old one for the test to mean anything"
    return {"pristine": pristine, "old": old, "new": new, "renames": renames, "scratch": scratch}


def _kill_points(renames: list[str]) -> dict[str, int]:
    """Rename counts to kill after: during the staged writes, at the journal, and through the commit."""
    journal = next(i for i, target in enumerate(renames) if target.endswith(JOURNAL)) + 1
    commit = len(renames) - journal  # the renames onto the tree
    return {"first staged write": 1, "halfway through the staged writes": journal // 2, "journal being written": journal,
            "halfway through the commit": journal + commit // 2, "last commit rename": len(renames)}


# Three real kills, one per phase (staging, the journal, the commit); every single step of the protocol is killed
# in process below (test_the_staged_set_killed_at_each_step_recovers_to_old_or_new), which costs no process each.
POINTS = ("halfway through the staged writes", "journal being written", "halfway through the commit")


@pytest.mark.slow
@pytest.mark.parametrize("point", POINTS)
def test_a_killed_tables_leaves_the_old_set_or_the_new_one_never_a_mix(sets, point, tmp_path):
    workdir = shutil.copytree(sets["pristine"], tmp_path / "ws")
    assert slowed_tables(workdir, tmp_path / "renames.log", _kill_points(sets["renames"])[point])
    killed = report_set(workdir)
    in_commit = point in ("halfway through the commit", "last commit rename")
    if in_commit:  # the kill landed in the commit: its journal says so
        assert (staging_dir(workdir / TREE, "tables") / JOURNAL).is_file()
    if point == "halfway through the commit":  # and without the recovery the tree would be a mix (the fault)
        assert killed not in (sets["old"], sets["new"])
    assert recover_tables(Paths(workdir / TREE)) in ("rolled forward", "rolled back")  # what the next command runs first
    recovered = report_set(workdir)
    assert recovered == (sets["new"] if in_commit else sets["old"]), point
    assert leftovers(workdir) == []


@pytest.mark.slow
def test_tables_after_a_kill_ends_in_the_uninterrupted_set(sets, tmp_path):
    """The next `sdmb tables` itself recovers, then writes: the set an uninterrupted run writes."""
    workdir = shutil.copytree(sets["pristine"], tmp_path / "ws")
    points = _kill_points(sets["renames"])
    assert slowed_tables(workdir, tmp_path / "killed.log", points["halfway through the commit"])
    done = subprocess.run(["sdmb", "--profile", "quick", "tables"], cwd=workdir, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert report_set(workdir) == sets["new"]
    assert leftovers(workdir) == []


# ----------------------------------------------------------------- the protocol, killed at each of its steps
class Killed(BaseException):
    """A kill, in process: nothing catches it (finally blocks do run, which a real kill's would not)."""


def _old_tree(root: Path) -> None:
    shutil.rmtree(root, ignore_errors=True)
    for name, text in {"a.txt": "old a", "sub/b.txt": "old b", "views/gone.csv": "old view", "views/c.csv": "old c"}.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


NEW = {"a.txt": "new a", "sub/b.txt": "new b", "views/c.csv": "new c"}  # views/ is owned whole: gone.csv goes
OLD = {"a.txt": "old a", "sub/b.txt": "old b", "views/gone.csv": "old view", "views/c.csv": "old c"}


def _write_new(root: Path) -> None:
    with staged(root, "set", whole=[root / "views"]) as staging:
        for name, text in NEW.items():
            (staging / name).parent.mkdir(parents=True, exist_ok=True)
            (staging / name).write_text(text)


def _contents(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): p.read_text() for p in root.rglob("*") if p.is_file()}


def _counting(monkeypatch, kill_at: int | None) -> list[str]:
    """Count every step that changes the tree (renames, unlinks, folder removals); raise Killed at step `kill_at`."""
    steps: list[str] = []
    for module, name in ((os, "replace"), (os, "unlink"), (shutil, "rmtree")):
        real = getattr(module, name)

        def step(*args, _real=real, _name=name, **kwargs):
            steps.append(_name)
            if len(steps) == kill_at:
                raise Killed
            return _real(*args, **kwargs)

        monkeypatch.setattr(module, name, step)
    return steps


def test_the_staged_set_killed_at_each_step_recovers_to_old_or_new(tmp_path, monkeypatch):
    root = tmp_path / "tree"
    steps_of_a_run = _counting_run(root, monkeypatch)
    assert _contents(root) == NEW and steps_of_a_run > 0
    for kill_at in range(1, steps_of_a_run + 1):
        _old_tree(root)
        with monkeypatch.context() as patched:
            _counting(patched, kill_at)
            with pytest.raises(Killed):
                _write_new(root)
        recover(root, "set")
        assert _contents(root) in (OLD, NEW), kill_at
        assert not staging_dir(root, "set").exists(), kill_at


def _counting_run(root: Path, monkeypatch) -> int:
    _old_tree(root)
    with monkeypatch.context() as patched:
        steps = _counting(patched, None)
        _write_new(root)
    return len(steps)


def test_a_staging_folder_without_a_journal_is_rolled_back_and_a_live_one_left_alone(tmp_path):
    import fcntl

    root = tmp_path / "tree"
    _old_tree(root)
    (staging_dir(root, "set") / "a.txt").parent.mkdir(parents=True)
    (staging_dir(root, "set") / "a.txt").write_text("half-written")
    fd = os.open(root, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # a writer still at work
        assert recover(root, "set") == "busy" and staging_dir(root, "set").exists()
    finally:
        os.close(fd)
    assert recover(root, "set") == "rolled back"
    assert _contents(root) == OLD
