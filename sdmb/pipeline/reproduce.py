"""Rerun a profile from nothing into its own tree and say how the rerun compares with the frozen one.

`sdmb reproduce` runs the whole pipeline with Snakemake into `reproductions/<profile>/` or `--into`
(never over the frozen results nor another profile's tree: `sdmb.pipeline.ownership`; never the tree it is
compared with), then `compare` writes `comparison.md` and `comparison.json` there:

- per dataset: is the data's sha256 the same (generation is deterministic on CPU; the manifest's record
  where the frozen data are absent);
- per run: last and best score, frozen and rerun, and their difference; is the checkpoint the
  same file, and does it hold the same weights (`sdmb.running.checkpoints.weights_digest`: a file also
  records the dataset and settings it was made from, which can change while the policy does
  not); from the frozen files, or in a fresh clone before `dvc pull` the manifest's records;
- per table cell (tables.csv): does the rerun's value fall inside the frozen 95% interval (the
  bootstrap interval where the table has one, else mean ± t(0.975, n-1) * std / sqrt(n) over seeds);
- one verdict line: bit-identical, statistically consistent, or how many cells fall outside.
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

from scipy import stats

from sdmb.core.cpu import CPU_SENSITIVE, kind, this_cpu
from sdmb.core.errors import UserError
from sdmb.core.io import read_json, sha256_of, write_json, write_text
from sdmb.core.layout import Paths
from sdmb.pipeline.calls import Pipeline
from sdmb.pipeline.stages import resolve
from sdmb.running.checkpoints import weights_digest

YES_NO = {None: "n/a", True: "yes", False: "no"}
CELL_KEYS = ("table", "task", "component", "statistic", "method", "protocol")


def reproduce(params_file: str, params: dict, profile: str, reference: Paths, into: str | None, cores: int,
              compare_only: bool = False) -> dict:
    """`sdmb reproduce`: rerun into a tree of the profile's own (never the reference tree), then compare."""
    rerun = resolve(params, profile, into or f"reproductions/{profile}")[1]
    _check_distinct(reference, rerun)
    _check_reference(reference, profile)  # up front: the rerun takes minutes to hours
    print(cpu_note(reference), file=sys.stderr)
    if not compare_only:
        Pipeline(params_file, profile, rerun.root, cores)(on_failure=f"the reproduction of profile '{profile}' failed: see "
                                                                    "the Snakemake log above; rerun the same command to resume.")
    return write_comparison(reference, rerun)


def recorded_cpus(tree: Paths) -> set[str]:
    """The CPUs the tree's runs record (metrics.json `cpu`); runs made before they recorded it add none."""
    return {cpu for run in tree.finished_runs() if (cpu := read_json(tree.metrics(*run)).get("cpu"))}


def cpu_note(reference: Paths) -> str:
    """Where the rerun runs, where the tree was made, and which stages may then differ."""
    here, there = this_cpu(), recorded_cpus(reference)
    made = ", ".join(sorted(there)) if there else "not recorded by its runs (the README names it)"
    if there and {kind(c) for c in there} == {kind(here)}:
        return f"sdmb: reproducing on {here}, the CPU kind the tree was made on ({made})."
    return (f"sdmb: reproducing on {here}; the tree was made on {made}. Across CPU kinds these may differ: "
            f"{CPU_SENSITIVE}.")


def _check_distinct(frozen: Paths, rerun: Paths) -> None:
    """A tree compared with itself is bit-identical by construction: refuse it."""
    if frozen.root.resolve() == rerun.root.resolve():
        raise UserError(f"the rerun tree {rerun.root} is the tree it would be compared with ({frozen.root}), which "
                        "proves nothing: pass --into a folder of its own, e.g. the default reproductions/<profile>.")


def _check_reference(reference: Paths, profile: str) -> None:
    if not reference.tables_csv.exists():
        build = "snakemake --cores 2 results/tables.md" if reference.committed else f"snakemake --cores 2 --config profile={profile}"
        raise UserError(f"no tables of profile '{profile}' to compare a rerun with at {reference.tables_csv}: build them "
                        f"first (`{build}`), or `dvc pull` them, then `sdmb --profile {profile} reproduce`.")


def _float(text: str | None) -> float | None:
    try:
        value = float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _interval(row: dict) -> tuple[float, float] | None:
    low, high = _float(row.get("ci_low")), _float(row.get("ci_high"))
    if low is not None and high is not None:
        return low, high
    mean, std, n = _float(row.get("mean")), _float(row.get("std")), _float(row.get("n_seeds"))
    if mean is None:
        return None
    if std is None or n is None or n < 2:
        return mean, mean
    half = stats.t.ppf(0.975, int(n) - 1) * std / math.sqrt(n)
    return mean - half, mean + half


def _cells(path: Path) -> dict[tuple, dict]:
    if not path.exists():
        return {}
    with path.open() as handle:
        return {tuple(row.get(k, "") for k in CELL_KEYS): row for row in csv.DictReader(handle)}


def _recorded(paths: Paths) -> dict:
    """The tree's manifest (results/manifest.json): the hashes of its datasets and checkpoints even where
    the files themselves are absent, as in a fresh clone before `dvc pull`."""
    return read_json(paths.manifest) if paths.manifest.exists() else {}


def _runs(paths: Paths, manifest: dict) -> dict[str, dict]:
    recorded = manifest.get("runs", {})
    out = {}
    for run in paths.finished_runs():
        data = read_json(paths.metrics(*run))
        key = f"{data['task']}/{data['method']}/seed{data['seed']}"
        model = paths.model(data["task"], data["method"], data["seed"])
        entry = recorded.get(key, {}).get("checkpoint") or {}
        out[key] = {"last": data["last"]["normalized_mean"], "best": data["best"]["normalized_mean"],
                    "checkpoint": sha256_of(model) if model.exists() else entry.get("sha256"),
                    "weights": weights_digest(model) if model.exists() else entry.get("weights_sha256")}
    return out


def _datasets(paths: Paths, manifest: dict) -> dict[str, str | None]:
    found = {task: read_json(paths.dataset_info(task)).get("sha256") for task in paths.datasets_on_disk()}
    recorded = {task: entry.get("sha256") for task, entry in manifest.get("datasets", {}).items()}
    return {**recorded, **found}


def compare(frozen: Paths, rerun: Paths) -> dict:
    """The comparison record of `rerun` against `frozen` (two trees, each holding tables.csv and runs)."""
    _check_distinct(frozen, rerun)
    if not frozen.tables_csv.exists():
        raise UserError(f"no frozen tables at {frozen.tables_csv}: build them first (`snakemake --cores 2 results/tables.md`).")
    if not rerun.tables_csv.exists():
        raise UserError(f"no rerun tables at {rerun.tables_csv}: run `sdmb reproduce` first.")
    frozen_manifest, rerun_manifest = _recorded(frozen), _recorded(rerun)  # each read once
    frozen_data, rerun_data = _datasets(frozen, frozen_manifest), _datasets(rerun, rerun_manifest)
    datasets = {task: {"frozen": frozen_data.get(task), "rerun": sha, "equal": frozen_data.get(task) == sha}
                for task, sha in rerun_data.items()}
    frozen_runs, rerun_runs = _runs(frozen, frozen_manifest), _runs(rerun, rerun_manifest)
    runs = {}
    for key, new in rerun_runs.items():
        old = frozen_runs.get(key)
        if old is None:
            runs[key] = {"frozen": None, "rerun": new}
            continue
        runs[key] = {
            **{f"{p}_{side}": run[p] for p in ("last", "best") for side, run in (("frozen", old), ("rerun", new))},
            **{f"{p}_difference": new[p] - old[p] for p in ("last", "best")},
            "checkpoint_equal": _same(old["checkpoint"], new["checkpoint"]),  # the file
            "weights_equal": _same(old["weights"], new["weights"]),  # its tensors: the policy itself
        }
    frozen_cells, rerun_cells = _cells(frozen.tables_csv), _cells(rerun.tables_csv)
    cells = []
    for key, row in rerun_cells.items():
        value, old = _float(row.get("mean")), frozen_cells.get(key)
        interval = _interval(old) if old else None
        if value is None or interval is None:
            continue
        cells.append({**dict(zip(CELL_KEYS, key)), "frozen": _float(old.get("mean")), "rerun": value,
                      "low": interval[0], "high": interval[1], "inside": interval[0] - 1e-9 <= value <= interval[1] + 1e-9})
    return {"frozen_root": str(frozen.root), "rerun_root": str(rerun.root), "cpu": {
                "frozen": sorted(recorded_cpus(frozen)), "rerun": sorted(recorded_cpus(rerun))},
            "datasets": datasets, "runs": runs,
            "cells": cells, "verdict": _verdict(datasets, runs, cells)}


def _same(old: str | None, new: str | None) -> bool | None:
    return None if old is None or new is None else old == new


def _verdict(datasets: dict, runs: dict, cells: list[dict]) -> str:
    identical = [r for r in runs.values() if r.get("last_difference") == 0 and r.get("best_difference") == 0]
    equal_data = [d for d in datasets.values() if d["equal"]]
    outside = [c for c in cells if not c["inside"]]
    data = f"{len(equal_data)}/{len(datasets)} datasets hash-identical"
    scores = f"{len(identical)}/{len(runs)} runs score-identical"
    if len(equal_data) == len(datasets) and len(identical) == len(runs) and runs:
        return f"bit-identical: {data}, {scores}."
    if not outside:
        return f"statistically consistent: {data}, {scores}, all {len(cells)} table cells inside the frozen 95% intervals."
    return f"differs: {data}, {scores}, {len(outside)} of {len(cells)} table cells outside the frozen 95% intervals."


def _fmt(value) -> str:
    return "" if value is None else f"{value:.2f}" if isinstance(value, float) else str(value)


def render(result: dict) -> str:
    lines = [f"# Reproduction: the rerun in `{result['rerun_root']}` against the frozen tree `{result['frozen_root']}`", "",
             "Frozen hashes come from the files where they are present, else from the frozen tree's "
             "results/manifest.json (a fresh clone before `dvc pull` has the records, not the files).", "",
             f"**Verdict:** {result['verdict']}", "",
             f"CPUs: frozen {', '.join(result['cpu']['frozen']) or 'not recorded'}; rerun "
             f"{', '.join(result['cpu']['rerun']) or 'not recorded'} (sdmb/core/cpu.py: which stages follow the CPU kind).",
             "", "## Datasets", "", "| task | frozen sha256 | rerun sha256 | equal |",
             "|---|---|---|---|"]
    lines += [f"| {t} | `{(d['frozen'] or '')[:12]}` | `{(d['rerun'] or '')[:12]}` | {'yes' if d['equal'] else 'no'} |"
              for t, d in result["datasets"].items()]
    lines += ["", "## Runs (normalised score)", "",
              "| run | last frozen | last rerun | diff | best frozen | best rerun | diff | same checkpoint file | same weights |",
              "|---|---|---|---|---|---|---|---|---|"]
    for key, r in result["runs"].items():
        if r.get("frozen", True) is None:
            lines.append(f"| {key} | not in the frozen tree | | | | | | | |")
            continue
        lines.append("| " + " | ".join([key] + [_fmt(r[k]) for k in (
            "last_frozen", "last_rerun", "last_difference", "best_frozen", "best_rerun", "best_difference")]
            + [YES_NO[r["checkpoint_equal"]], YES_NO[r["weights_equal"]]]) + " |")
    lines += ["", "## Table cells", "", "| table | task | component | statistic | method | protocol | frozen | rerun | frozen 95% interval | inside |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join([c[k] for k in CELL_KEYS] + [_fmt(c["frozen"]), _fmt(c["rerun"]),
                                                              f"[{c['low']:.2f}, {c['high']:.2f}]", "yes" if c["inside"] else "**no**"]) + " |"
              for c in result["cells"]]
    return "\n".join(lines) + "\n"


def write_comparison(frozen: Paths, rerun: Paths) -> dict:
    result = compare(frozen, rerun)
    write_json(rerun.root / "comparison.json", result)
    write_text(rerun.root / "comparison.md", render(result))
    return result
