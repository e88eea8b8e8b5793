"""Which study reports a profile's runs call for, written beside its tables.md (which links them).

    sensitivity   SDMB's and PSSA's settings changed one at a time (sdmb/reports/sensitivity.py)
    robustness    noise in the data or at evaluation (sdmb/reports/sensitivity.py)
    budget        a baseline's training steps or schedule changed: the budget ladder (sdmb/reports/budget.py)
"""

from __future__ import annotations

from sdmb.core.layout import Paths
from sdmb.core.plan import Plan
from sdmb.models.variants import parse
from sdmb.reports.budget import build_budget, is_rung
from sdmb.reports.collect import RunRecord, collect_runs
from sdmb.reports.sensitivity import build_robustness, build_sensitivity

REPORTS = ("sensitivity", "robustness", "budget")


def study_links(records: list[RunRecord]) -> list[str]:
    """Which study reports a profile's runs call for: variants -> sensitivity or budget, noise -> robustness."""
    variants = [r.method for r in records if parse(r.method).is_variant]
    links = []
    if any(not is_rung(m) for m in variants):
        links.append("sensitivity")
    if any("+" in r.task or (r.ok and (r.metrics.get("protocol") or {}).get("obs_noise")) for r in records):
        links.append("robustness")
    if any(is_rung(m) for m in variants):
        links.append("budget")
    return links


def write_studies(paths: Paths, plan: Plan, base: Paths | None = None) -> list[str]:
    """Every study report a profile's plan calls for, written beside tables.md; returns their names (for its links).

    base: the tree of the profile this one is built on; its runs of the same tasks with a baseline's own
    settings are the budget ladder's first rung (the frozen runs themselves, not made again)."""
    records = collect_runs(paths, plan)
    names = study_links(records)
    if "sensitivity" in names:
        build_sensitivity([r for r in records if not is_rung(r.method) or not parse(r.method).is_variant], paths.results)
    if "robustness" in names:
        build_robustness(records, paths.results)
    if "budget" in names:
        borrowed = [] if base is None else [r for r in collect_runs(base, Plan.discover(base))
                                           if r.task in plan.tasks and is_rung(r.method)]
        build_budget(records + borrowed, paths.results)
    return names
