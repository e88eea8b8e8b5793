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
- Settings stamps (`<results>/stamps/`) carry each job's resolved settings from params.yaml.
  They are rewritten only when the settings change, so editing one method's hyperparameter makes
  exactly that method's jobs, and what depends on them, out of date, metadata or not; a changed
  stamp stays pending until a successful run records outputs made with it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from sdmb.config import Profile, generation_settings, run_settings, training_settings
from sdmb.io import read_json, sha256_of, write_json, write_text
from sdmb.layout import Paths
from sdmb.tasks import get_task

BASE = 978_307_200  # 2001-01-01T00:00:00Z: settled artifacts are dated BASE + their depth in the DAG
RECORD = "artifacts.json"


@dataclass(frozen=True)
class Job:
    rule: str
    outputs: tuple[Path, ...]
    inputs: tuple[Path, ...]


# ------------------------------------------------------------------------------------- settings
def stamp_contents(params: dict, profile: Profile, plan: dict) -> dict[str, dict]:
    """Stamp name -> the settings the jobs reading it depend on (nothing else, so nothing else reruns them)."""
    stamps = {f"generation-{d}": {"generation": generation_settings(params, profile, d),
                                  "dataset_sources": list(profile.dataset_sources)}
              for d in sorted({get_task(t).domain for t in plan["tasks"]})}
    for method in profile.methods:
        stamps[f"train-{method}"] = training_settings(params, profile, method)
    stamps["evaluation"] = run_settings(params, profile, profile.methods[0])["evaluation"]
    stamps["energy"] = params.get("energy", {})
    stamps["report"] = {k: profile.raw.get(k) for k in ("bootstrap_reps",)}
    return stamps


def stamp_path(paths: Paths, name: str) -> Path:
    return paths.stamps / f"{name}.json"


def write_stamps(paths: Paths, contents: dict[str, dict]) -> list[str]:
    """Write every stamp (of `stamp_contents`) whose settings changed or that is missing; return their names."""
    changed = []
    for name, content in contents.items():
        path = stamp_path(paths, name)
        text = json.dumps(content, indent=2, sort_keys=True) + "\n"
        if not path.exists() or path.read_text() != text:
            write_text(path, text)
            changed.append(name)
    return changed


# ------------------------------------------------------------------------------------------ DAG
def jobs(profile: Profile, paths: Paths, plan: dict) -> list[Job]:
    """The profile's DAG as the Snakefile builds it, in topological order."""
    stamp = lambda name: stamp_path(paths, name)  # noqa: E731
    out: list[Job] = []
    for domain in plan["behaviour_domains"]:
        out.append(Job("behaviour", (paths.behaviour_info(domain),), (stamp(f"generation-{domain}"),)))
    for task in plan["dataset_tasks"]:
        if task in plan["noisy_tasks"]:  # derived from its parent's dataset alone (sdmb/noise.py)
            out.append(Job("noisy_dataset", (paths.dataset_info(task),), (paths.dataset_info(get_task(task).parent),)))
            continue
        domain = get_task(task).domain
        upstream = (paths.behaviour_info(domain),) if task in plan["generated_tasks"] else ()
        out.append(Job("dataset", (paths.dataset_info(task),), (*upstream, stamp(f"generation-{domain}"))))
    for run in plan["runs"]:
        key = (run["task"], run["method"], run["seed"])
        out.append(Job("train", (paths.model(*key), paths.history(*key)),
                       (paths.dataset_info(run["task"]), stamp(f"train-{run['method']}"))))
        out.append(Job("evaluate", (paths.metrics(*key),), (paths.model(*key), stamp("evaluation"))))
    for run in plan["energy_runs"]:
        key = (run["task"], run["method"], run["seed"])
        out.append(Job("energy", (paths.energy(*key),), (paths.model(*key), paths.metrics(*key), stamp("energy"))))
    out.append(Job("availability", (paths.availability,), ()))
    out.append(Job("tables", tuple(paths.tables_outputs()),
                   (paths.availability, *tables_inputs(paths, plan), stamp("report"))))
    out.append(Job("appendix", (paths.appendix,), (paths.results / "tables.md", stamp("report"))))
    return out


def tables_inputs(paths: Paths, plan: dict) -> list[Path]:
    return [paths.metrics(r["task"], r["method"], r["seed"]) for r in plan["runs"]] + [
        paths.energy(r["task"], r["method"], r["seed"]) for r in plan["energy_runs"]
    ]


def _depths(dag: list[Job]) -> dict[Path, int]:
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


def _read_record(paths: Paths) -> dict:
    path = paths.results / RECORD
    try:
        return read_json(path)["outputs"]
    except (FileNotFoundError, KeyError, ValueError, TypeError):
        return {}


def record(profile: Profile, paths: Paths, plan: dict) -> dict:
    """After a successful run: remember every up-to-date output with its and its inputs' hashes."""
    dag, previous = jobs(profile, paths, plan), _read_record(paths)
    depth, hashes = _depths(dag), _Hashes(previous)
    kept: dict[str, dict] = {}
    for job in dag:
        for output in job.outputs:
            if not output.exists():
                continue
            digest = hashes(output, BASE + depth[output])
            present = [i for i in job.inputs if i.exists()]
            fresh = all(output.stat().st_mtime >= i.stat().st_mtime for i in present)
            upstream_ok = all(str(i) in kept or i not in depth for i in present)
            if fresh and upstream_ok and len(present) == len(job.inputs):
                kept[str(output)] = {"sha256": digest, "size": output.stat().st_size,
                                     "inputs": {str(i): hashes(i, BASE + depth.get(i, 0)) for i in present}}
            elif (old := previous.get(str(output))) and old["sha256"] == digest:
                kept[str(output)] = old  # made elsewhere (its inputs not here): keep what it was made from
    write_json(paths.results / RECORD, {
        "about": "sdmb/freshness.py: outputs and the input hashes they were made from; `settle` dates them from it",
        "profile": profile.name, "outputs": kept,
    })
    return kept


def settle(params: dict, profile: Profile, paths: Paths, plan: dict) -> dict:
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
    contents = stamp_contents(params, profile, plan)
    changed = set(write_stamps(paths, contents))
    dag, rec = jobs(profile, paths, plan), _read_record(paths)
    depth, hashes = _depths(dag), _Hashes(rec)
    stamps = {stamp_path(paths, name) for name in contents}
    untrusted: set[Path] = set()  # lost or out-of-date outputs: nothing made from them is up to date
    settled, stale, lost = [], [], []
    for job in dag:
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
    pending = _pending(dag, rec, stamps, {stamp_path(paths, name) for name in changed}, hashes)
    for stamp in stamps:
        if stamp in pending:
            os.utime(stamp)  # now: newer than every output not yet made with it
        else:
            _date(stamp, BASE)
    return {"stamps_changed": sorted(changed), "settled": len(settled), "stale": stale, "lost": lost}


def _pending(dag: list[Job], rec: dict, stamps: set[Path], changed: set[Path], hashes: _Hashes) -> set[Path]:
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
