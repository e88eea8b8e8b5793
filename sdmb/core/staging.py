"""A set of files that replaces the previous set as one unit: staged beside the tree, renamed in under a journal.

`sdmb tables` writes a dozen files (tables.md and .csv, runs.csv, summary.json, claims, figures, plot views,
per-method metrics, manifest.json). Written one by one, a kill midway left a new tables.md beside the old
manifest, and the figures' temporary folders behind. Instead the whole set is written under one staging
folder inside the tree's root, `<root>/.sdmb-staging-<name>/`, which mirrors the tree (`results/tables.md`
there is `results/tables.md` here) and shares its file system, so each move is one rename. Then:

1. the journal, `journal.json` in the staging folder and written atomically, names every staged file and
   every file the set drops (a folder the set owns whole, such as the plot views, keeps no stale file);
2. each staged file is renamed onto its place, each dropped file unlinked;
3. the journal is deleted, then the staging folder.

`recover` runs before anything reads or writes the set again (every `sdmb tables` and `sdmb appendix`, and
the Snakefile's freshness check before it judges the tree): a journal means step 2 had begun, so it is done
again (roll forward: only the files still staged move, so doing it twice is harmless); a staging folder
without one never committed, so it is deleted (roll back). After a kill at any point the next command finds
the whole old set or the whole new one, and no temporary file: atomic_path's and matplotlib's temporary
folders lie in the staging folder. An advisory lock (flock) on the root folder lets one writer at a time stage
a set, and keeps `recover` away from a staging folder whose writer is still alive.

A kill is what this guards against; a power cut would also need every staged file flushed (fsync), which a
report that `sdmb tables` remakes in seconds does not warrant.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

from sdmb.core.io import read_json, write_json
from sdmb.core.layout import Paths

JOURNAL = "journal.json"
TABLES = "tables"  # the set `sdmb tables` writes (sdmb/reports/build.py)


def staging_dir(root: str | os.PathLike, name: str) -> Path:
    return Path(root) / f".sdmb-staging-{name}"


@contextlib.contextmanager
def staged(root: str | os.PathLike, name: str, whole: Iterable[str | os.PathLike] = ()) -> Iterator[Path]:
    """Yield a staging folder that mirrors `root`; when the block succeeds, its files replace theirs as one unit.

    whole: folders of the tree (paths under `root`) that the set owns entirely: their files the set does not
    hold are removed with the same commit. A block that fails leaves the tree as it was.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with _locked(root, wait=True):
        staging = staging_dir(root, name)
        _recover(staging, root)  # an earlier run's, killed
        staging.mkdir()
        try:
            yield staging
            files = sorted(p.relative_to(staging) for p in staging.rglob("*") if p.is_file() or p.is_symlink())
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        kept = set(files)
        dropped = sorted({f.relative_to(root) for folder in map(Path, whole) if folder.is_dir()
                          for f in folder.rglob("*") if f.is_file() and f.relative_to(root) not in kept})
        write_json(staging / JOURNAL, {"files": [f.as_posix() for f in files], "remove": [f.as_posix() for f in dropped]})
        _recover(staging, root)  # the commit is the roll-forward a later start would do


def recover(root: str | os.PathLike, name: str) -> str | None:
    """Finish or undo a set a killed writer left staged (the module's docstring); what was done, if anything.

    A staging folder whose writer still holds the lock is left alone ("busy")."""
    root, staging = Path(root), staging_dir(root, name)
    if not staging.exists():
        return None
    with _locked(root, wait=False) as held:
        return _recover(staging, root) if held else "busy"


def _recover(staging: Path, root: Path) -> str | None:
    if not staging.exists():
        return None
    journal = staging / JOURNAL
    done = "rolled back"
    if journal.is_file():
        record = read_json(journal)
        for name in record["files"]:
            source, target = staging / name, root / name
            if source.is_file() or source.is_symlink():  # not yet moved
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(source, target)
        for name in record["remove"]:
            (root / name).unlink(missing_ok=True)
        journal.unlink()
        done = "rolled forward"
    shutil.rmtree(staging)
    return done


@contextlib.contextmanager
def _locked(root: Path, wait: bool) -> Iterator[bool]:
    """flock on the root folder: whether it is held (always, when waiting). A file system without locks
    (some network mounts) goes unguarded rather than refusing."""
    fd = os.open(root, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            held = True
        except OSError as error:
            held = error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN)
        yield held
    finally:
        os.close(fd)


def recover_tables(paths: Paths) -> str | None:
    """`recover` for the set `sdmb tables` writes, and the temporary folders an earlier version's kill left beside it."""
    done = recover(paths.root, TABLES)
    if done != "busy":
        for output in [*paths.tables_written(), paths.method_metrics_dir]:
            leftovers = [*output.parent.glob(f".{output.name}.*.tmp"), *(output.glob(".*.tmp") if output.is_dir() else [])]
            for leftover in leftovers:
                shutil.rmtree(leftover, ignore_errors=True)
    return done
