"""Up to date by content: what Snakemake's modification times should say, made true before it looks.

Snakemake decides what to rerun from file modification times, and neither `git clone` nor
`dvc pull` keeps them (treeverse/dvc#8602): on a fresh clone the committed runs look older or
newer than one another at random, and a pull makes every dataset and checkpoint look newer than
the metrics made from it, so a dry run plans the whole profile again. Content does not lie, so:

- `record` (Snakemake's `onsuccess`) writes `<results>/artifacts.json`: for every output of the
  DAG that Snakemake considered up to date, its sha256 and the sha256 of each of its inputs.
- `settle` (every Snakefile parse, before the DAG is built) gives each output whose content and
  inputs still hash as recorded a fixed old modification time, `BASE + depth`, increasing along
  the DAG, so Snakemake sees exactly the recorded state as up to date and anything changed since
  (a regenerated dataset, an edited file) as newer than what was made from it. An output missing
  from its folder (a killed job, a deleted file) is lost: nothing made from it counts as up to
  date, and the Snakefile's `all` asks for it, so a kill at any point and a rerun end in the tree
  an uninterrupted run makes.
- Settings stamps (`<results>/stamps/`) hold the values of the params.yaml keys each job reads,
  as the job graph declares them (sdmb/pipeline/jobs.py, whence DVC's `params` too). They are rewritten
  only when a value changes, so editing one method's hyperparameter makes exactly that method's
  jobs, and what depends on them, out of date, metadata or not; a changed stamp stays pending
  until a successful run records outputs made with it.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

from sdmb.core.io import read_json, sha256_of, write_json, write_text
from sdmb.core.layout import Paths
from sdmb.core.staging import recover_tables
from sdmb.pipeline.jobs import Graph, stamp_text

BASE = 978_307_200  # 2001-01-01T00:00:00Z: settled artifacts are dated BASE + their depth in the DAG


def write_stamps(graph: Graph) -> list[str]:
    """Write every settings stamp whose content changed or that is missing; return their names."""
    changed = []
    for name, content in graph.stamps().items():
        path = graph.stamp_path(name)
        text = json.dumps(content, indent=2, sort_keys=True) + "\n"
        if not path.exists() or path.read_text() != text:
            write_text(path, text)
            changed.append(name)
    return changed


@dataclass(frozen=True)
class _Step:
    """A job as Snakemake sees it: its outputs and every file it reads, its settings stamp included."""

    outputs: tuple[Path, ...]
    inputs: tuple[Path, ...]


def dag(graph: Graph) -> list[_Step]:
    """The Snakemake side of the job graph (sdmb/pipeline/jobs.py), in topological order."""
    return [_Step(job.outputs, graph.inputs_with_stamps(job)) for job in graph.jobs if "snakemake" in job.engines]


def _depths(dag: list[_Step]) -> dict[Path, int]:
    depth: dict[Path, int] = {}
    for job in dag:
        d = 1 + max((depth.get(i, 0) for i in job.inputs), default=0)
        for output in job.outputs:
            depth[output] = d
    return depth


# ------------------------------------------------------------------------------ record / settle
class _Hashes:
    """sha256 of files, trusting a settled file (its BASE + depth date and recorded size) without reading it."""

    def __init__(self, record: dict):
        self.record, self.cache = record, {}

    def __call__(self, path: Path, settled_mtime: int | None = None) -> str | None:
        if path in self.cache:
            return self.cache[path]
        try:
            stat = path.stat()
        except FileNotFoundError:
            return None
        entry = self.record.get(str(path))
        if entry and settled_mtime is not None and int(stat.st_mtime) == settled_mtime and stat.st_size == entry["size"]:
            digest = entry["sha256"]
        else:
            digest = sha256_of(path)
        self.cache[path] = digest
        return digest


def read_record(paths: Paths) -> dict:
    """The tree's record: output -> its hash, size and its inputs' hashes (empty where there is none)."""
    path = paths.record
    try:
        return read_json(path)["outputs"]
    except (FileNotFoundError, KeyError, ValueError, TypeError):
        return {}


def write_record(paths: Paths, profile_name: str, outputs: dict[str, dict]) -> None:
    write_json(paths.record, {
        "about": "sdmb/pipeline/freshness.py: outputs and the input hashes they were made from; `settle` dates them from it",
        "profile": profile_name, "outputs": outputs,
    })


def record(graph: Graph, vouched: bool = False) -> dict:
    """After a successful run: remember every up-to-date output with its and its inputs' hashes.

    Snakemake's run (`onsuccess`) judges an output up to date by its modification time, as Snakemake
    did. `vouched`: the last stage of `dvc repro`, which DVC runs only once every stage before it is up
    to date by its own record (dvc.lock), so every output whose inputs are all here is; the times of
    files DVC checked out or pulled say nothing."""
    paths, steps, previous = graph.paths, dag(graph), read_record(graph.paths)
    depth, hashes = _depths(steps), _Hashes(previous)
    kept: dict[str, dict] = {}
    for job in steps:
        for output in job.outputs:
            if not output.exists():
                continue
            digest = hashes(output, BASE + depth[output])
            present = [i for i in job.inputs if i.exists()]
            fresh = vouched or all(output.stat().st_mtime >= i.stat().st_mtime for i in present)
            upstream_ok = all(str(i) in kept or i not in depth for i in present)
            if fresh and upstream_ok and len(present) == len(job.inputs):
                kept[str(output)] = {"sha256": digest, "size": output.stat().st_size,
                                     "inputs": {str(i): hashes(i, BASE + depth.get(i, 0)) for i in present}}
            elif (old := previous.get(str(output))) and old["sha256"] == digest:
                kept[str(output)] = old  # made elsewhere (its inputs not here): keep what it was made from
    write_record(paths, graph.profile.name, kept)
    return kept


def settle(graph: Graph) -> dict:
    """Stamps written where settings changed; every job judged against the record, the up-to-date ones dated.

    A job is up to date when its outputs and inputs hash as recorded and nothing it reads is lost or
    out of date: its outputs get BASE + depth. A missing output whose folder is here is *lost* (a kill,
    a deletion; a folder that is absent never arrived, as in a clone without `dvc pull`): the Snakefile's
    `all` asks for it, because Snakemake skips a missing file whose dependents exist. Nothing made from
    a lost or out-of-date output is up to date, down the whole DAG. A stamp is *pending*, dated now so
    that what reads it stays older and reruns, while some recorded output was made with other settings
    (the record is rewritten only after a successful run, so a change outlives a kill), or when it
    changed and no recorded output reads it; every other stamp is dated BASE.
    """
    paths = graph.paths
    recover_tables(paths)  # a killed `sdmb tables`: its set whole or not at all (sdmb/core/staging.py), before it is judged
    changed = set(write_stamps(graph))
    steps, rec = dag(graph), read_record(paths)
    depth, hashes = _depths(steps), _Hashes(rec)
    stamps = {graph.stamp_path(name) for name in graph.stamps()}
    untrusted: set[Path] = set()  # lost or out-of-date outputs: nothing made from them is up to date
    settled, stale, lost = [], [], []
    for job in steps:
        present = [output for output in job.outputs if output.exists()]
        lost_here = [output for output in job.outputs if output not in present and output.parent.is_dir()]
        if not lost_here and not untrusted.intersection(job.inputs) and all(
                _as_recorded(output, rec.get(str(output)), job.inputs, hashes, depth) for output in present):
            for output in present:
                _date(output, BASE + depth[output])
                settled.append(str(output))
            continue
        untrusted.update(job.outputs)
        lost += map(str, lost_here)
        stale += map(str, present)
    pending = _pending(steps, rec, stamps, {graph.stamp_path(name) for name in changed}, hashes)
    for stamp in stamps:
        if stamp in pending:
            os.utime(stamp)  # now: newer than every output not yet made with it
        else:
            _date(stamp, BASE)
    return {"stamps_changed": sorted(changed), "settled": len(settled), "stale": stale, "lost": lost}


def _pending(dag: list[_Step], rec: dict, stamps: set[Path], changed: set[Path], hashes: _Hashes) -> set[Path]:
    """Stamps to date now: some recorded output, here or lost, was made with other contents of them,
    or they changed and no recorded output reads them."""
    made_with_other, read = set(), set()
    for job in dag:
        for output in job.outputs:
            if (entry := rec.get(str(output))) is None:
                continue
            for stamp in stamps.intersection(job.inputs):
                read.add(stamp)
                if entry["inputs"].get(str(stamp)) != hashes(stamp, BASE):
                    made_with_other.add(stamp)
    return made_with_other | (changed - read)


def _as_recorded(output: Path, entry: dict | None, inputs: tuple[Path, ...], hashes: _Hashes,
                 depth: dict[Path, int]) -> bool:
    """The output and every input here hash as recorded (an input that never arrived is not judged)."""
    if entry is None or hashes(output, BASE + depth[output]) != entry["sha256"]:
        return False
    return all((h := hashes(i, BASE + depth.get(i, 0))) is None or h == entry["inputs"].get(str(i)) for i in inputs)


def _date(path: Path, mtime: int) -> None:
    if path.exists() and int(path.stat().st_mtime) != mtime:
        os.utime(path, (mtime, mtime))


def vouched_for(graph: Graph) -> set[Path]:
    """The outputs the record vouches for under params.yaml as it is now, read only (nothing dated or written).

    An output counts when every output of its job is here and hashes as recorded, and every input is
    here, hashes as recorded and is itself vouched for when a job makes it. A settings stamp counts as
    params.yaml would write it now, not as its file holds it, so a setting edited since the run (no
    Snakemake parse since to rewrite the stamp) makes its jobs and everything made from them stale.
    Stricter than `settle`, which does not judge an input that never arrived: this is what `sdmb
    dvc-yaml` lets DVC commit, and DVC needs every file (sdmb/pipeline/dvc_stages.py)."""
    steps, rec = dag(graph), read_record(graph.paths)
    depth, hashes = _depths(steps), _Hashes(rec)
    settings = {graph.stamp_path(name): hashlib.sha256(stamp_text(content).encode()).hexdigest()
                for name, content in graph.stamps().items()}

    def as_recorded(path: Path, recorded: str | None) -> bool:
        return recorded is not None and (settings.get(path) or hashes(path, BASE + depth.get(path, 0))) == recorded

    vouched: set[Path] = set()
    for job in steps:
        entries = [rec.get(str(output)) for output in job.outputs]
        if all(entry is not None and as_recorded(output, entry["sha256"])
               and all(as_recorded(i, entry["inputs"].get(str(i))) and (i in vouched or i not in depth) for i in job.inputs)
               for output, entry in zip(job.outputs, entries)):
            vouched.update(job.outputs)
    return vouched


# ------------------------------------------------------------------------------------- restamp
def restamp(graph: Graph) -> dict:
    """Re-record an up-to-date tree under a new declaration of what its jobs read (sdmb/pipeline/jobs.py).

    When the job graph's stamps are spelled anew (other names, other keys) while the settings a
    tree was made with stay as they are, every recorded output would look out of date. This checks
    each recorded output and every input here against the record (its old stamps included: an
    output made with other settings stays out of date), writes the new stamps, removes the old
    ones, and records each checked output with its job's new inputs. Run once per tree, before the
    next Snakemake parse rewrites the stamps (`tools/restamp`).
    """
    paths, rec = graph.paths, read_record(graph.paths)
    hashes = _Hashes({})
    kept = {out: entry for out, entry in rec.items()
            if hashes(Path(out)) in (None, entry["sha256"])
            and all(hashes(Path(i)) in (None, h) for i, h in entry["inputs"].items())}
    stamps = {graph.stamp_path(name) for name in graph.stamps()}
    for old in paths.stamps.glob("*.json"):
        if old not in stamps:
            old.unlink()
    write_stamps(graph)
    hashes = _Hashes({})
    outputs: dict[str, dict] = {}
    for step in dag(graph):
        for output in map(str, step.outputs):
            if output not in kept:
                continue
            old = kept[output]["inputs"]
            inputs = {str(i): (hashes(i) if i in stamps else old.get(str(i)) or rec.get(str(i), {}).get("sha256")
                               or hashes(i)) for i in step.inputs}
            if None not in inputs.values():
                outputs[output] = {**kept[output], "inputs": inputs}
    write_json(paths.record, {**read_json(paths.record), "outputs": outputs})
    return {"kept": len(outputs), "dropped": sorted(set(rec) - set(outputs))}


def rerecord(graph: Graph, rules: set[str]) -> list[str]:
    """Record anew the outputs of the jobs of `rules` that were just rerun by hand (`sdmb tables`, `sdmb appendix`)
    in a tree that lacks some of its other outputs (the frozen tree without its datasets and checkpoints, whose
    records Snakemake's own `record` would drop); every other entry is kept as it is. Returns what it recorded."""
    rec, hashes, done = read_record(graph.paths), _Hashes({}), []
    for job in graph.jobs:
        if job.rule not in rules or "snakemake" not in job.engines:
            continue
        for output in filter(Path.exists, job.outputs):
            old = rec.get(str(output), {}).get("inputs", {})
            inputs = {str(i): hashes(i) or old.get(str(i)) for i in graph.inputs_with_stamps(job)}
            rec[str(output)] = {"sha256": hashes(output), "size": output.stat().st_size, "inputs": inputs}
            done.append(str(output))
    write_json(graph.paths.record, {**read_json(graph.paths.record), "outputs": rec})
    return done
