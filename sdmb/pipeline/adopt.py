"""A finished task moved from a profile built on the frozen one (`mujoco-next`) into the frozen tree.

The frozen profile grows task by task (docs/MUJOCO.md, "Growing the frozen tree"): a task's runs are
made in the growing profile's tree, whose settings are the frozen profile's own, and once all of them
are recorded the task joins the frozen profile. Joining is a move, not a rerun: the task's data,
checkpoints and runs go to the frozen tree's folders (its domain's behaviour policy is copied: the
growing profile's other tasks of that domain roll out from it too), and their records
(results/artifacts.json: each output's hash and its inputs') go with them, their paths rewritten, so
that the frozen tree's next Snakemake parse finds them up to date (sdmb/pipeline/freshness.py) and
runs only its tables. A record whose settings stamp differs from the frozen tree's is refused: those
runs were made with other settings than the frozen profile's.

Neither runs while a Snakemake run holds the growing tree (its locks, .snakemake/locks/): that run
writes the same record when each job ends, and one of the two writes would be lost.

Safe to stop at any line: the frozen record is written first (an entry whose file is not there yet is
a lost output, which plans its job), the folders are moved one `os.replace` each, and the growing
tree's record drops the moved entries last, so the same command run again finishes the move.

The other way, `borrow` copies a behaviour policy the frozen tree has into the growing tree, records
and all: the growing profile's medium-expert task of a domain the frozen tree already holds (hopper)
then rolls out from the same policy rather than training an identical one again (~34 min of a core).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path

from sdmb.core.errors import UserError
from sdmb.core.io import sha256_of
from sdmb.core.layout import Paths
from sdmb.data.tasks import get_task
from sdmb.pipeline.config import Profile
from sdmb.pipeline.freshness import read_record, write_record, write_stamps
from sdmb.pipeline.jobs import Graph
from sdmb.pipeline.resume import run_outputs
from sdmb.pipeline.stages import plan

def adopt(params: dict, frozen: Profile, frozen_paths: Paths, source: str, source_paths: Paths,
          tasks: Sequence[str]) -> list[Path]:
    """Move `tasks` (all their runs recorded in `source_paths`) into the frozen tree; returns the folders moved."""
    if not tasks:
        raise UserError("sdmb adopt: name the tasks to move, e.g. `sdmb adopt --from mujoco-next walker2d-medium`.")
    outside = [t for t in tasks if t not in frozen.tasks]
    if outside:
        raise UserError(f"sdmb adopt: {outside[0]} is not a task of profile '{frozen.name}': move it in params.yaml from "
                        f"profiles.{source}.tasks to profiles.{frozen.name}.tasks first.")
    _check_no_run(source_paths, "adopt")
    planned = plan(frozen, frozen_paths)
    write_stamps(Graph(params, frozen, frozen_paths, planned))  # the frozen tree's stamps for the new tasks' jobs
    theirs = read_record(source_paths)
    copies, moves = _folders(planned, tasks, frozen_paths, source_paths)
    if all(dst.exists() or not src.exists() for src, dst in moves):  # moved by an earlier call: only its records left
        print(f"sdmb: {', '.join(tasks)}: already in the frozen tree", flush=True)
    else:
        _check_complete(planned, tasks, source, source_paths, theirs)
    rewritten = {_moved(key, source_paths, frozen_paths): _entry(entry, source_paths, frozen_paths)
                 for key, entry in theirs.items() if _under(key, copies + moves)}
    _check_stamps(rewritten, source, frozen.name)
    ours = read_record(frozen_paths)
    clashes = [k for k, e in rewritten.items() if k in ours and ours[k]["sha256"] != e["sha256"]]
    if clashes:
        raise UserError(f"sdmb adopt: {clashes[0]} is in the frozen tree already, with other contents: "
                        "move it aside (or delete it) and run `sdmb adopt` again.")
    write_record(frozen_paths, frozen.name, {**ours, **rewritten})
    moved = _copy_missing(copies)  # the frozen tree may have a domain's policy already (hopper's, for hopper-medium-expert)
    for src, dst in moves:
        if src.exists() and not dst.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
            moved.append(dst)
    kept = {k: e for k, e in theirs.items() if not _under(k, moves)}
    write_record(source_paths, source, kept)
    return moved


def borrow(params: dict, growing: Profile, growing_paths: Paths, frozen: str, frozen_paths: Paths,
           domains: Sequence[str]) -> list[Path]:
    """Copy the frozen tree's behaviour policies of `domains` into the growing tree; returns what was copied."""
    _check_no_run(growing_paths, "borrow")
    planned = plan(growing, growing_paths)
    unplanned = [d for d in domains if d not in planned.behaviour_domains]
    if unplanned:
        raise UserError(f"sdmb borrow: profile '{growing.name}' trains no behaviour policy for {unplanned[0]}: "
                        f"name one of {', '.join(sorted(planned.behaviour_domains))}.")
    missing = [frozen_paths.behaviour_dir(d) for d in domains if not frozen_paths.behaviour_dir(d).is_dir()]
    if missing:
        raise UserError(f"sdmb borrow: {missing[0]} is not there: the frozen tree has no such policy to lend "
                        f"(`dvc pull` it, or let profile '{growing.name}' train its own).")
    write_stamps(Graph(params, growing, growing_paths, planned))
    copies = _behaviour_pairs(domains, frozen_paths, growing_paths)
    lent = {_moved(key, frozen_paths, growing_paths): _entry(entry, frozen_paths, growing_paths)
            for key, entry in read_record(frozen_paths).items() if _under(key, copies)}
    _check_stamps(lent, frozen, growing.name)
    write_record(growing_paths, growing.name, {**read_record(growing_paths), **lent})
    return _copy_missing(copies)


Pairs = list[tuple[Path, Path]]


def _folders(planned, tasks: Sequence[str], frozen: Paths, source: Paths) -> tuple[Pairs, Pairs]:
    """(source, destination) of what is copied (the domains' behaviour policies) and of what is moved (each
    task's dataset, checkpoints, runs and benchmark files)."""
    domains = dict.fromkeys(get_task(t).domain for t in tasks if get_task(t).domain in planned.behaviour_domains)
    copies = _behaviour_pairs(domains, source, frozen)
    moves = []
    for task in tasks:
        moves += [(source.dataset_dir(task), frozen.dataset_dir(task)),
                  (source.benchmark(f"dataset-{task}"), frozen.benchmark(f"dataset-{task}")),
                  (source.checkpoints / task, frozen.checkpoints / task), (source.runs / task, frozen.runs / task)]
    return copies, moves


def _behaviour_pairs(domains, source: Paths, destination: Paths) -> Pairs:
    """(source, destination) of each domain's behaviour policy folder and of its benchmark file."""
    return [pair for d in domains for pair in ((source.behaviour_dir(d), destination.behaviour_dir(d)),
                                               (source.benchmark(f"behaviour-{d}"), destination.benchmark(f"behaviour-{d}")))]


def _copy_missing(copies: Pairs) -> list[Path]:
    """Copy each source whose destination is not there yet (one already there must be the same); returns those copied."""
    copied = []
    for src, dst in copies:
        if dst.exists():
            _check_same(src, dst)
        elif src.exists():
            _copy(src, dst)
            copied.append(dst)
    return copied


def _copy(src: Path, dst: Path) -> None:
    """A whole copy or none: into a sibling first, then renamed."""
    partial = dst.with_name(dst.name + ".adopting")
    if partial.is_dir():  # left by a stopped call
        shutil.rmtree(partial)
    partial.unlink(missing_ok=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src, partial) if src.is_dir() else shutil.copy2(src, partial)
    os.replace(partial, dst)


def _check_no_run(tree: Paths, command: str) -> None:
    """No Snakemake run in this folder holds a file of the tree (its lock files name each job's inputs and outputs)."""
    root = f"{tree.root.as_posix().rstrip('/')}/"
    for lock in sorted(Path(".snakemake/locks").glob("*.lock")):
        if any(line.startswith(root) for line in lock.read_text(errors="replace").splitlines()):
            raise UserError(f"sdmb {command}: a Snakemake run holds {tree.root} ({lock}): let it end, or if none is "
                            f"running (a killed one leaves its locks), `snakemake --unlock`, then run `sdmb {command}` again.")


def _check_complete(planned, tasks: Sequence[str], source: str, source_paths: Paths, theirs: dict) -> None:
    """Every planned run of the tasks has its records and checkpoints in the growing tree."""
    for task in tasks:
        runs = [r for r in planned.runs if r.task == task]
        done = [r for r in runs if all(str(p) in theirs and p.exists() for p in (
            *run_outputs(planned, source_paths, r), source_paths.model(r.task, r.method, r.seed)))]
        if len(done) < len(runs):
            raise UserError(f"sdmb adopt: {task} has {len(done)} of its {len(runs)} runs recorded, with their checkpoints, in "
                            f"{source_paths.root}: "
                            f"finish them there first (`sdmb --profile {source} resume --tasks {task}`, with the task "
                            f"still in profiles.{source}.tasks).")


def _check_stamps(rewritten: dict[str, dict], source: str, frozen: str) -> None:
    """Each moved output was made with the settings the frozen tree's stamp holds now."""
    for output, entry in rewritten.items():
        for path, digest in entry["inputs"].items():
            if "/stamps/" in path and (not Path(path).exists() or sha256_of(path) != digest):
                raise UserError(f"sdmb: {output} was made with other settings than profile '{frozen}' has "
                                f"({path} differs from what '{source}' recorded): rerun it under '{frozen}'.")


def _check_same(src: Path, dst: Path) -> None:
    files = sorted(p.relative_to(src) for p in src.rglob("*") if p.is_file()) if src.is_dir() else [Path()]
    if any(not (dst / f).is_file() or sha256_of(dst / f) != sha256_of(src / f) for f in files):
        raise UserError(f"sdmb: {dst} is there already, with other contents than {src}: "
                        "move one of them aside and run the command again.")


def _under(key: str, moves: Pairs) -> bool:
    path = Path(key)
    return any(path == src or src in path.parents for src, _ in moves)


def _moved(key: str, source: Paths, frozen: Paths) -> str:
    """A path of the growing tree as the frozen tree names it (a stamp: the frozen tree's own stamp)."""
    path = Path(key)
    return str(frozen.root / path.relative_to(source.root)) if source.root in path.parents else key


def _entry(entry: dict, source: Paths, frozen: Paths) -> dict:
    return {**entry, "inputs": {_moved(k, source, frozen): v for k, v in entry["inputs"].items()}}
