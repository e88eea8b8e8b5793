"""The figures: learning curves, aggregate intervals, performance profiles, firing rates, energy.

Figures are drawn on `matplotlib.figure.Figure` objects (the Agg canvas, no pyplot state), and
each is written as PNG (for tables.md) and PDF (for the LaTeX appendix), without timestamps so
that an unchanged report rewrites identical files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: never open a window, whatever the environment says

import numpy as np  # noqa: E402
from matplotlib.figure import Figure as MplFigure  # noqa: E402
from rliable import plot_utils  # noqa: E402

from sdmb.io import atomic_path  # noqa: E402
from sdmb.reports.collect import learning_curve, order_methods  # noqa: E402
from sdmb.reports.paper import ENERGY_COMPONENTS, ENERGY_TASK, METHOD_ORDER, display_name  # noqa: E402

FORMATS = ("png", "pdf")
_PALETTE = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000")


def color(method: str) -> str:
    index = METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER)
    return _PALETTE[index % len(_PALETTE)]


@dataclass(frozen=True)
class Figure:
    """One figure of the report: its file stem under figures/ and what it shows."""

    stem: str
    title: str
    caption: str

    def path(self, figures_dir: str | os.PathLike, fmt: str) -> Path:
        return Path(figures_dir) / f"{self.stem}.{fmt}"


def figure_plan(report) -> list[tuple[Figure, callable]]:
    """Every figure the report has data for, with the function that draws it."""
    plan = []
    for task in dict.fromkeys(r.task for r in report.records if r.ok):
        plan.append((Figure(f"curves_{task}", f"Learning curves, {task}",
                            f"Normalised score at the primary target vs training step on {task}: "
                            "mean over seeds, band = one std."),
                     lambda task=task: _learning_curves(report, task)))
    for protocol, agg in report.aggregates.items():
        if agg.estimates:
            plan.append((Figure(f"aggregate_{protocol}", f"Aggregate scores ({protocol})",
                                f"IQM, mean, median and optimality gap (gamma = 100) over {len(agg.tasks)} tasks, "
                                f"protocol '{protocol}', with 95% stratified-bootstrap CIs."),
                         lambda agg=agg: _aggregate_intervals(agg)))
            plan.append((Figure(f"profile_{protocol}", f"Performance profiles ({protocol})",
                                f"Fraction of runs with normalised score above tau, protocol '{protocol}', "
                                "with 95% stratified-bootstrap bands."),
                         lambda agg=agg: _performance_profiles(agg)))
    for task in dict.fromkeys(r.task for r in report.records if r.ok and r.metrics.get("firing_rates")):
        plan.append((Figure(f"firing_rates_{task}", f"Firing rates, {task}",
                            f"Firing rate per spiking layer on {task}'s evaluation rollouts, mean +- std over seeds."),
                     lambda task=task: _firing_rates(report, task)))
    for table in report.energy:
        if any(c.summary for c in table.cells.values()):
            plan.append((Figure(f"energy_{table.task}", f"Energy breakdown, {table.task}",
                                f"Theoretical inference energy per component (uJ) on {table.task}, mean over seeds, "
                                f"beside the paper's {ENERGY_TASK} numbers (hatched)."),
                         lambda table=table: _energy_breakdown(table)))
    return plan


def write_figures(report, figures_dir: str | os.PathLike) -> list[Figure]:
    """Draw and write every figure; returns them in report order."""
    written = []
    for figure, draw in figure_plan(report):
        fig = draw()
        fig.suptitle(figure.title)
        for fmt in FORMATS:
            with atomic_path(figure.path(figures_dir, fmt)) as tmp:
                metadata = {"CreationDate": None} if fmt == "pdf" else {"Software": None}
                fig.savefig(tmp, format=fmt, dpi=150, bbox_inches="tight", metadata=metadata)
        written.append(figure)
    return written


def _learning_curves(report, task: str) -> MplFigure:
    fig = MplFigure(figsize=(6, 4))
    ax = fig.subplots()
    runs = [r for r in report.records if r.task == task and r.ok]
    for method in order_methods({r.method for r in runs}):
        curves = [learning_curve(r.metrics) for r in runs if r.method == method]
        steps = sorted(set.intersection(*(set(s) for s, _ in curves)))
        values = np.array([[dict(zip(s, v))[step] for step in steps] for s, v in curves])  # [seeds, steps]
        mean, std = values.mean(axis=0), values.std(axis=0)
        ax.plot(steps, mean, marker="o", ms=3, color=color(method), label=f"{display_name(method)} (n={len(curves)})")
        ax.fill_between(steps, mean - std, mean + std, color=color(method), alpha=0.2)
    ax.set_xlabel("training step")
    ax.set_ylabel("normalised score (primary target)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return fig


def _aggregate_intervals(agg) -> MplFigure:
    """rliable's interval plot (plot_utils.plot_interval_estimates), drawn on our own Figure."""
    methods = agg.methods
    names = list(next(iter(agg.estimates.values())))
    fig = MplFigure(figsize=(3.2 * len(names), 0.5 * len(methods) + 1.2))
    axes = np.atleast_1d(fig.subplots(1, len(names)))
    for ax, name in zip(axes, names):
        for row, method in enumerate(methods):
            interval = agg.estimates[method][name]
            ax.barh(row, interval.high - interval.low, left=interval.low, height=0.6, color=color(method), alpha=0.75)
            ax.vlines(interval.point, row - 0.3, row + 0.3, color="k", alpha=0.6)
        ax.set_yticks(range(len(methods)))
        ax.set_yticklabels([display_name(m) for m in methods] if ax is axes[0] else [])
        ax.tick_params(axis="y", length=0)
        ax.invert_yaxis()  # the paper's order, top to bottom
        ax.set_title(name + (" (gamma = 100)" if name == "Optimality gap" else ""), fontsize="medium")
        ax.grid(True, axis="x", alpha=0.3)
        ax.spines[["top", "right", "left"]].set_visible(False)
    fig.supxlabel("normalised score")
    return fig


def _performance_profiles(agg) -> MplFigure:
    fig = MplFigure(figsize=(6, 4))
    ax = fig.subplots()
    profiles = {display_name(m): p[0] for m, p in agg.profiles.items()}
    cis = {display_name(m): (p[1], p[2]) for m, p in agg.profiles.items()}
    colors = {display_name(m): color(m) for m in agg.profiles}
    plot_utils.plot_performance_profiles(
        profiles, agg.taus, performance_profile_cis=cis, colors=colors, ax=ax,
        xlabel=r"normalised score $\tau$", ylabel=r"fraction of runs with score $> \tau$",
        labelsize="medium", ticklabelsize="small",
    )
    ax.legend(fontsize="small")
    return fig


def _firing_rates(report, task: str) -> MplFigure:
    runs = [r for r in report.records if r.task == task and r.ok and r.metrics.get("firing_rates")]
    methods = order_methods({r.method for r in runs})
    layers = list(dict.fromkeys(layer for r in runs for layer in r.metrics["firing_rates"]))
    fig = MplFigure(figsize=(max(6, 0.5 * len(layers) * len(methods)), 4))
    ax = fig.subplots()
    width = 0.8 / len(methods)
    for i, method in enumerate(methods):
        rates = np.array([[r.metrics["firing_rates"].get(layer, {}).get("rate", np.nan) for layer in layers]
                          for r in runs if r.method == method], dtype=float)  # [seeds, layers]
        x = np.arange(len(layers)) + (i - (len(methods) - 1) / 2) * width
        ax.bar(x, np.nanmean(rates, axis=0), width, yerr=np.nanstd(rates, axis=0), capsize=2,
               color=color(method), label=f"{display_name(method)} (n={len(rates)})")
    ax.set_xticks(np.arange(len(layers)))
    ax.set_xticklabels(layers, rotation=60, ha="right", fontsize="x-small")
    ax.set_ylabel("firing rate (spikes per neuron per time step)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize="small")
    return fig


def _energy_breakdown(table) -> MplFigure:
    parts = [c for c in ENERGY_COMPONENTS if c != "total"]
    bars = []  # (label, method, [uJ per part], from the paper?)
    for method in table.methods:
        mine = [table.cells[(p, method)].summary for p in parts]
        if all(s is not None for s in mine):
            bars.append((display_name(method), method, [s.mean for s in mine], False))
        paper = [table.cells[(p, method)].paper for p in parts]
        if all(v is not None and v.mean is not None for v in paper):
            bars.append((f"{display_name(method)}\n(paper)", method, [v.mean for v in paper], True))
    fig = MplFigure(figsize=(max(5, 1.0 * len(bars)), 4))
    ax = fig.subplots()
    shades = dict(zip(parts, ("#4C72B0", "#DD8452", "#55A868", "#C44E52")))
    for x, (_, _, values, paper) in enumerate(bars):
        bottom = 0.0
        for part, value in zip(parts, values):
            ax.bar(x, value, 0.7, bottom=bottom, color=shades[part], hatch="//" if paper else None,
                   edgecolor="k", linewidth=0.5, label=part if x == 0 else None)
            bottom += value
    ax.set_xticks(range(len(bars)))
    ax.set_xticklabels([b[0] for b in bars], fontsize="small")
    ax.set_ylabel("energy per inference (uJ)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize="x-small")
    return fig
