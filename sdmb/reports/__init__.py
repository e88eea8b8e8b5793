"""Reports: runs -> tables.md / tables.csv / runs.csv / figures / manifest.json, and the LaTeX appendix.

    collect     reading the plan, metrics.json, energy.json and dataset.json
    paper       the paper's reported numbers and method names
    statistics  per-task summaries and rliable aggregates with stratified-bootstrap CIs
    tables      what tables 1-4 hold, and tables.csv
    report      everything above, computed once
    grids       the paper's layouts: tables as grids of formatted cells, with one footnote for empty cells
    markdown    tables.md
    figures     learning curves, aggregates, profiles, firing rates, energy
    appendix    paper/appendix.tex
    manifest    manifest.json: hashes, versions, commit
    build       the entry points
"""

from sdmb.core.plan import Plan, PlannedRun
from sdmb.reports.build import TablesOutput, build_appendix, build_tables
from sdmb.reports.report import ReportSettings

__all__ = ["Plan", "PlannedRun", "ReportSettings", "TablesOutput", "build_appendix", "build_tables"]
