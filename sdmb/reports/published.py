"""Study reports committed beside the frozen results: `results/studies/<profile>/`.

A study profile (sensitivity, noise, ...) runs in its own tree (`out/<profile>/`), never over the
frozen results. `sdmb --profile <study> publish-study` copies its reports (the .md, the per-seed
.csv, their figures) and a `source.json` saying where and from which commit they came into the
frozen tree, whose `tables.md` then links them (the tables stage lists what `committed_studies` finds).
"""

from __future__ import annotations

import datetime as dt
import shutil
import subprocess
from pathlib import Path

from sdmb.core.errors import UserError
from sdmb.core.io import atomic_path, read_json, write_json
from sdmb.core.layout import Paths
from sdmb.reports.sensitivity import robustness_across
from sdmb.reports.studies import REPORTS  # what a profile's tables stage writes beside its tables.md



def committed_studies(tree: Paths) -> list[str]:
    """`studies/<profile>/<report>` for every report published into `tree` (tables.md's link targets, without .md)."""
    return sorted(md.relative_to(tree.results).with_suffix("").as_posix()
                  for name in REPORTS for md in tree.studies.glob(f"*/{name}.md"))


def _commit() -> str | None:
    done = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    return done.stdout.strip() if done.returncode == 0 else None


def recorded_models(trees: list[Paths]) -> dict[str, dict]:
    """Method -> the model settings its runs recorded (metrics.json `config`): which reading of SDMB a study's
    `sdmb` is, whatever the frozen profile's `sdmb` is today (sdmb/reports/claims.py)."""
    models = {}
    for tree in trees:
        for task, method, seed in tree.finished_runs():
            if method not in models:  # one run per method says its settings: its seeds share them
                models[method] = (read_json(tree.metrics(task, method, seed)).get("config") or {}).get("model")
    return {method: model for method, model in models.items() if model is not None}


def study_source(frozen: Paths, name: str) -> dict:
    """A published study's source.json (`studies/<profile>/<report>` -> its folder's record); {} where it has none."""
    record = frozen.results / Path(name).parent / "source.json"
    return read_json(record) if record.exists() else {}


def publish_study(study: Paths, profile: str, frozen: Paths, merged: dict[str, Paths] | None = None,
                  base: str | None = None) -> list[Path]:
    """Copy `study`'s reports into `frozen.results/studies/<profile>/`, replacing an earlier copy whole.

    `merged` (profile -> tree) are other profiles' runs read into the same robustness report: the
    evaluation-noise levels are one profile each, the dataset-noise study another, and a reader
    wants them on one page. With them the robustness report is rebuilt over every tree, not copied.
    `base`: the profile whose data and settings the study shares, named beside its link (the frozen
    profile can change after a study is made on another's data).
    """
    merged = merged or {}
    if study.root.resolve() == frozen.root.resolve():
        raise UserError(f"profile '{profile}' is the frozen profile: its reports are already in {frozen.results}; "
                        "publish a study profile instead (e.g. `sdmb --profile sensitivity publish-study`).")
    for name, tree in merged.items():
        if not tree.runs.is_dir():
            raise UserError(f"profile '{name}' has no runs in {tree.runs}; "
                            f"run it first (snakemake --cores 2 --config profile={name}) or leave it out of --merge.")
    reports = [name for name in REPORTS if (study.results / f"{name}.md").exists() or (name == "robustness" and merged)]
    if not reports:
        raise UserError(f"{study.results} has no study report ({', '.join(f'{n}.md' for n in REPORTS)}); "
                        f"run the profile first: snakemake --cores 2 --config profile={profile}")
    dest = frozen.study_dir(profile)
    with atomic_path(dest) as tmp:
        (tmp / "figures").mkdir(parents=True)
        for name in reports:
            if name == "robustness" and merged:
                robustness_across([study, *merged.values()], tmp)
                continue
            for suffix in (".md", ".csv"):
                if (study.results / f"{name}{suffix}").exists():
                    shutil.copy2(study.results / f"{name}{suffix}", tmp / f"{name}{suffix}")
            for figure in sorted(study.figures.glob(f"{name}-*")):
                shutil.copy2(figure, tmp / "figures" / figure.name)
        write_json(tmp / "source.json", {
            "profile": profile, "tree": study.root.as_posix(), "commit": _commit(),
            "published": dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat(),
            "reports": reports, "merged": {name: tree.root.as_posix() for name, tree in merged.items()},
            "base": base, "models": recorded_models([study, *merged.values()]),
        })
    return sorted(dest.rglob("*"))
