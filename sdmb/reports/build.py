"""The two entry points the CLI calls: `sdmb tables` and `sdmb appendix`. Files in, files out.

    build_tables   -> <out_dir>/tables.md, tables.csv, runs.csv, figures/*.png|pdf, manifest.json,
                      summary.json (DVC metrics), plots/*.csv (DVC plots)
    build_appendix -> <out_path> (paper/appendix.tex), and appendix.pdf beside it when asked and
                      pdflatex is installed
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sdmb.io import atomic_path, write_text
from sdmb.reports.appendix import compile_pdf, render_appendix
from sdmb.reports.collect import runs_frame
from sdmb.reports.figures import figure_plan, write_figures
from sdmb.reports.manifest import update_manifest
from sdmb.reports.markdown import render_markdown
from sdmb.reports.plot_views import write_plot_views
from sdmb.reports.report import Report, assemble_report
from sdmb.reports.statistics import DEFAULT_REPS, DEFAULT_SEED
from sdmb.reports.summary import write_summary
from sdmb.reports.tables import tables_frame


@dataclass
class TablesOutput:
    """What build_tables wrote."""

    tables_md: Path
    tables_csv: Path
    runs_csv: Path
    manifest: Path
    figures: list[Path]
    report: Report


def _write_csv(frame, path: Path) -> None:
    with atomic_path(path) as tmp:
        frame.to_csv(tmp, index=False, float_format="%.6g")


STUDY_TITLES = {"sensitivity": "SDMB's coefficients, one at a time", "robustness": "Robustness to noise"}


def _study_title(name: str) -> str:
    """'studies/noise/robustness' -> 'Robustness to noise (profile `noise`)'; a report of this tree has no profile."""
    *folders, report = name.split("/")
    title = STUDY_TITLES.get(report, report)
    return f"{title} (profile `{folders[-1]}`)" if folders else title


def _study_links(studies: Sequence[str]) -> str:
    if not studies:
        return ""
    return "\n## Studies\n\n" + "".join(f"- [{_study_title(name)}]({name}.md) (per-seed rows: [{name}.csv]({name}.csv))\n"
                                         for name in studies)


def build_tables(
    runs_root: str | os.PathLike,
    data_root: str | os.PathLike,
    checkpoints_root: str | os.PathLike,
    plan: Any,
    profile_name: str,
    profile_config: Mapping[str, Any] | None,
    out_dir: str | os.PathLike,
    reported_csv: str | os.PathLike,
    bootstrap_reps: int = DEFAULT_REPS,
    bootstrap_seed: int = DEFAULT_SEED,
    studies: Sequence[str] = (),
) -> TablesOutput:
    """Aggregate every planned run into the tables, the per-seed CSV, the figures and the manifest.

    plan: a `Plan`, `sdmb plan`'s dict ({"runs": [{task, method, seed}], "unavailable": {task: reason}})
    or a list of {task, method, seed}; None reports whatever runs are on disk. studies: the study
    reports written beside tables.md (sdmb/reports/sensitivity.py), which it links to.
    """
    out_dir = Path(out_dir)
    report = assemble_report(runs_root, data_root, plan, profile_name, profile_config, reported_csv,
                             bootstrap_reps, bootstrap_seed)
    figures_dir = out_dir / "figures"
    figures = write_figures(report, figures_dir)
    paths = TablesOutput(out_dir / "tables.md", out_dir / "tables.csv", out_dir / "runs.csv",
                         out_dir / "manifest.json", [f.path(figures_dir, fmt) for f in figures for fmt in ("png", "pdf")],
                         report)
    _write_csv(runs_frame(report.records), paths.runs_csv)
    _write_csv(tables_frame(report.tables, report.energy, report.aggregates), paths.tables_csv)
    write_text(paths.tables_md, render_markdown(report, figures, "figures") + _study_links(studies))
    write_summary(report, out_dir / "summary.json")
    views = write_plot_views(report, out_dir / "plots")
    # The manifest last: it hashes the outputs above as well as the inputs.
    update_manifest(paths.manifest, report, data_root, checkpoints_root,
                    outputs=[paths.tables_md, paths.tables_csv, paths.runs_csv, *paths.figures, out_dir / "summary.json",
                             *views])
    return paths


def build_appendix(
    runs_root: str | os.PathLike,
    data_root: str | os.PathLike,
    plan: Any,
    profile_name: str,
    profile_config: Mapping[str, Any] | None,
    reported_csv: str | os.PathLike,
    figures_dir: str | os.PathLike,
    out_path: str | os.PathLike,
    params: Mapping[str, Any] | None = None,
    bootstrap_reps: int = DEFAULT_REPS,
    bootstrap_seed: int = DEFAULT_SEED,
    build_pdf: bool = False,
) -> Path:
    """Write the LaTeX appendix from the same numbers as build_tables (same runs, same bootstrap seed).

    params: the hyperparameters to list (default: profile_config, the resolved profile). Figures are
    included from figures_dir (build_tables writes them); one not yet built is marked as such.
    build_pdf: also run pdflatex, skipped silently when it is not installed.
    """
    report = assemble_report(runs_root, data_root, plan, profile_name, profile_config, reported_csv,
                             bootstrap_reps, bootstrap_seed)
    figures = [figure for figure, _ in figure_plan(report)]
    out_path = Path(out_path)
    # The files the text points a reader to lie beside the figures (build_tables writes them all).
    sources = {name: (Path(figures_dir).parent / name).as_posix()
               for name in ("tables.md", "tables.csv", "runs.csv", "manifest.json")}
    write_text(out_path, render_appendix(report, params, figures, figures_dir, out_path, sources))
    if build_pdf:
        compile_pdf(out_path)
    return out_path
