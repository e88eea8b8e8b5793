"""The two entry points the CLI calls: `sdmb tables` and `sdmb appendix`. Files in, files out.

    build_tables   -> <results>/tables.md, tables.csv, runs.csv, figures/*.png|pdf, manifest.json,
                      summary.json, metrics/<method>.json (DVC metrics), plots/*.csv (DVC plots),
                      claims.md and claims.csv (the paper's claims, measured)
    build_appendix -> <paper>/appendix.tex, and appendix.pdf beside it when asked and pdflatex
                      is installed

Both take the tree (sdmb.core.layout.Paths, the one authority on where each file lives), the plan and
the report's settings. build_tables writes its files as one set (sdmb/core/staging.py): into a staging copy
of the tree, then renamed in under a journal, so that a kill leaves the old tables or the new ones, never a
mix; both entry points first finish or discard a set a killed run left staged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from sdmb.core.io import atomic_path, write_text
from sdmb.core.layout import Paths
from sdmb.core.staging import TABLES, recover_tables, staged
from sdmb.core.plan import Plan
from sdmb.models.variants import parse as parse_variant
from sdmb.reports.appendix import compile_pdf, render_appendix
from sdmb.reports.claims import Source, write_claims
from sdmb.reports.published import study_source
from sdmb.reports.collect import runs_frame
from sdmb.reports.figures import figure_plan, write_figures
from sdmb.reports.manifest import update_manifest
from sdmb.reports.markdown import render_markdown
from sdmb.reports.plot_views import write_plot_views
from sdmb.reports.report import Report, ReportSettings, assemble_report
from sdmb.reports.sensitivity import study_frame
from sdmb.reports.summary import write_method_metrics, write_summary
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


STUDY_TITLES = {"sensitivity": "SDMB's settings, one at a time", "robustness": "Robustness to noise",
                "budget": "Each baseline against its training budget and schedule"}
CLAIM_REPORTS = ("sensitivity", "robustness")  # studies whose runs include SDMB's; the budget ladder runs baselines only


def _study_title(name: str, source: Mapping[str, Any] | None = None) -> str:
    """'studies/noise/robustness' -> 'Robustness to noise (profile `noise`, on profile `quick`'s data and settings)';
    a one-at-a-time study names the settings its variants change (its source.json's models); a report of this
    tree has no profile."""
    *folders, report = name.split("/")
    source = source or {}
    varied = dict.fromkeys(key for method in source.get("models", {}) for key, _ in parse_variant(method).changes)
    title = STUDY_TITLES.get(report, report) + (f": {', '.join(varied)}" if varied else "")
    made_on = f", on profile `{source['base']}`'s data and settings" if source.get("base") else ""
    return f"{title} (profile `{folders[-1]}`{made_on})" if folders else title


def _study_links(studies: dict[str, dict]) -> str:
    if not studies:
        return ""
    return "\n## Studies\n\n" + "".join(
        f"- [{_study_title(name, source)}]({name}.md) (per-seed rows: [{name}.csv]({name}.csv))\n"
        for name, source in studies.items())


def claim_sources(report, paths: Paths, studies: dict[str, dict]) -> list[Source]:
    """The runs the claims are measured on: this tree's, then every study's beside its tables, each study read
    with the model settings its own runs had (its source.json)."""
    sources = [Source(f"{report.profile_name} profile", "tables.md", study_frame(report.records))]
    for name, source in studies.items():
        csv = paths.results / f"{name}.csv"
        if csv.exists() and Path(name).name in CLAIM_REPORTS:
            sources.append(Source(f"{Path(name).parent.name or Path(name).name} study", f"{name}.md", pd.read_csv(csv),
                                  source.get("models")))
    return sources


def reading_defaults(report) -> dict[str, dict]:
    """Base method -> the model settings its runs recorded: what a study's variant changes."""
    return {r.method: r.metrics["config"]["model"] for r in report.records
            if r.ok and not parse_variant(r.method).is_variant and "config" in r.metrics}


def build_tables(paths: Paths, plan: Plan, settings: ReportSettings, studies: Sequence[str] = ()) -> TablesOutput:
    """Aggregate every planned run of the tree into its tables, per-seed CSV, figures and manifest, as one set.

    studies: the study reports written beside tables.md (sdmb/reports/studies.py), which it links to.
    """
    recover_tables(paths)  # stray temporary folders of an earlier version; `staged` recovers its own set
    with staged(paths.root, TABLES, whole=[paths.views]) as staging:
        report = assemble_report(paths, plan, settings)
        sources = {name: study_source(paths, name) for name in studies}  # each published study's source.json, read once
        out = Paths(staging)  # where each file is written; `paths` is where it lands, and where the inputs are read
        figures = write_figures(report, out.figures)
        _write_csv(runs_frame(report.records), out.runs_csv)
        _write_csv(tables_frame(report.tables, report.energy, report.aggregates), out.tables_csv)
        write_text(out.tables_md, render_markdown(report, figures, paths.figures.name) + _study_links(sources))
        summary = write_summary(report, out.summary)
        metrics = write_method_metrics(summary, out, plan.methods)
        views = write_plot_views(report, out.views)
        ladder = next((f"{name}.md" for name in studies if Path(name).name == "budget"), None)
        claims = write_claims(claim_sources(report, paths, sources), reading_defaults(report), report.profile_name,
                              out.claims_md, out.claims_csv, ladder)
        staged_figures = [f.path(out.figures, fmt) for f in figures for fmt in ("png", "pdf")]
        # The manifest last: it hashes the outputs above as well as the inputs, each under the path it lands at.
        written = [out.tables_md, out.tables_csv, out.runs_csv, *staged_figures, out.summary, *metrics, *views, *claims]
        update_manifest(paths, report, outputs={paths.root / f.relative_to(staging): f for f in written},
                        into=out.manifest)
    return TablesOutput(paths.tables_md, paths.tables_csv, paths.runs_csv, paths.manifest,
                        [f.path(paths.figures, fmt) for f in figures for fmt in ("png", "pdf")], report)


def build_appendix(paths: Paths, plan: Plan, settings: ReportSettings, params: Mapping[str, Any] | None = None,
                   build_pdf: bool = False) -> Path:
    """Write the tree's LaTeX appendix from the same numbers as build_tables (same runs, same bootstrap seed).

    params: the hyperparameters to list (default: the profile's raw settings). Figures are included
    from the tree's figures (build_tables writes them); one not yet built is marked as such.
    build_pdf: also run pdflatex, skipped silently when it is not installed.
    """
    recover_tables(paths)  # the tables and figures it reads: the old set or the new, whole
    report = assemble_report(paths, plan, settings)
    figures = [figure for figure, _ in figure_plan(report)]
    # The files the text points a reader to (build_tables writes them all).
    sources = {path.name: path.as_posix() for path in paths.tables_outputs()}
    write_text(paths.appendix, render_appendix(report, params, figures, paths.figures, paths.appendix, sources))
    if build_pdf:
        compile_pdf(paths.appendix)
    return paths.appendix
