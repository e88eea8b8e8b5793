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

from sdmb.core.io import atomic_path  # noqa: E402
from sdmb.models.methods import builtin_methods  # noqa: E402
from sdmb.reports.collect import LAST_K, PROTOCOL_LABELS, learning_curve, order_methods  # noqa: E402
from sdmb.reports.paper import ENERGY_COMPONENTS, ENERGY_TASK, display_name  # noqa: E402

FORMATS = ("png", "pdf")
_PALETTE = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000")


def color(method: str) -> str:
    """A built-in method's colour by its place in the table order; every other method shares the next one."""
    order = [spec.name for spec in builtin_methods()]
    index = order.index(method) if method in order else len(order)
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
    """Every figure the report has data for, with the function that draws it: one grid per kind."""
    plan = []
    done = [r for r in report.records if r.ok]
    seeds = len(report.seeds)
    tasks = list(dict.fromkeys(r.task for r in done))
    if tasks:
        plan.append((Figure("curves", "Learning curves",
                            f"Normalised score at the primary (first) return-to-go target vs training step, one panel "
                            f"per task: mean over seeds (up to {seeds}), band = one std; evaluation episodes: "
                            f"{report.episodes.text()}. The protocols read these curves: 'last' its final point, "
                            f"'mean of last {LAST_K}' its last {LAST_K} points."),
                     lambda: _learning_curves(report, tasks)))
    aggregated = {p: agg for p, agg in report.aggregates.items() if agg.estimates}
    if aggregated:
        first = next(iter(aggregated.values()))
        protocols = ", ".join(f"'{PROTOCOL_LABELS[p]}'" for p in aggregated)
        plan.append((Figure("aggregates", "Aggregate scores",
                            f"IQM, mean, median and optimality gap (gamma = 100) over all runs of the "
                            f"{len(first.tasks)} common task(s), one row per protocol ({protocols}), "
                            f"with 95% stratified-bootstrap CIs ({report.bootstrap_reps} replicates)."),
                     lambda: _aggregate_intervals(aggregated)))
        plan.append((Figure("profiles", "Performance profiles",
                            f"Fraction of runs with normalised score above tau, one panel per protocol ({protocols}), "
                            f"over all runs of the common tasks, with 95% stratified-bootstrap bands."),
                     lambda: _performance_profiles(aggregated)))
    spiking = list(dict.fromkeys(r.task for r in done if r.metrics.get("firing_rates")))
    if spiking:
        plan.append((Figure("firing_rates", "Firing rates",
                            f"Firing rate per spiking layer on the evaluation rollouts of the final checkpoint, one "
                            f"panel per task, mean +- std over seeds (up to {seeds})."),
                     lambda: _firing_rates(report, spiking)))
    energy = [t for t in report.energy if any(c.summary for c in t.cells.values())]
    if energy:
        plan.append((Figure("energy", "Energy breakdown",
                            f"Theoretical inference energy per component (uJ per inference, paper eq. 14), one panel "
                            f"per task, mean over seeds (up to {seeds}), beside the paper's {ENERGY_TASK} numbers "
                            "(hatched)."),
                     lambda: _energy_breakdown(energy)))
    return plan


def _panels(n: int, width: float, height: float, max_columns: int = 3):
    """A grid of n panels, at most max_columns wide; unused axes hidden. Returns (figure, axes)."""
    columns = min(n, max_columns)
    rows = -(-n // columns)
    fig = MplFigure(figsize=(width * columns, height * rows))
    axes = np.atleast_1d(fig.subplots(rows, columns, squeeze=False)).reshape(-1)
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, list(axes[:n])


def write_figures(report, figures_dir: str | os.PathLike) -> list[Figure]:
    """Draw and write every figure; returns them in report order."""
    written = []
    for figure, draw in figure_plan(report):
        fig = draw()
        for fmt in FORMATS:
            with atomic_path(figure.path(figures_dir, fmt)) as tmp:
                metadata = {"CreationDate": None} if fmt == "pdf" else {"Software": None}
                fig.savefig(tmp, format=fmt, dpi=150, bbox_inches="tight", metadata=metadata)
        written.append(figure)
    return written


def _learning_curves(report, tasks: list[str]) -> MplFigure:
    fig, axes = _panels(len(tasks), 3.6, 2.8)
    for ax, task in zip(axes, tasks):
        runs = [r for r in report.records if r.task == task and r.ok]
        for method in order_methods({r.method for r in runs}):
            curves = [learning_curve(r.metrics) for r in runs if r.method == method]
            steps = sorted(set.intersection(*(set(s) for s, _ in curves)))
            values = np.array([[dict(zip(s, v))[step] for step in steps] for s, v in curves])  # [seeds, steps]
            mean, std = values.mean(axis=0), values.std(axis=0)
            ax.plot(steps, mean, marker="o", ms=3, color=color(method), label=f"{display_name(method)} (n={len(curves)})")
            ax.fill_between(steps, mean - std, mean + std, color=color(method), alpha=0.2)
        ax.set_title(task, fontsize="medium")
        ax.set_xlabel("training step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small")
    axes[0].set_ylabel("normalised score")
    fig.tight_layout()
    return fig


def _aggregate_intervals(aggregates: dict) -> MplFigure:
    """rliable's interval plot (plot_utils.plot_interval_estimates), drawn on our own Figure: a row per protocol."""
    first = next(iter(aggregates.values()))
    names = list(next(iter(first.estimates.values())))
    methods = list(dict.fromkeys(m for agg in aggregates.values() for m in agg.methods))
    fig = MplFigure(figsize=(2.0 * len(names), (0.3 * len(methods) + 0.8) * len(aggregates)))
    axes = np.atleast_2d(fig.subplots(len(aggregates), len(names), squeeze=False))
    for row_axes, (protocol, agg) in zip(axes, aggregates.items()):
        for ax, name in zip(row_axes, names):
            for row, method in enumerate(methods):
                if method not in agg.estimates:
                    continue
                interval = agg.estimates[method][name]
                ax.barh(row, interval.high - interval.low, left=interval.low, height=0.6, color=color(method), alpha=0.75)
                ax.vlines(interval.point, row - 0.3, row + 0.3, color="k", alpha=0.6)
            ax.set_yticks(range(len(methods)))
            ax.set_yticklabels([display_name(m) for m in methods] if ax is row_axes[0] else [], fontsize="small")
            ax.tick_params(axis="y", length=0)
            ax.tick_params(axis="x", labelsize="small")
            ax.set_ylim(len(methods) - 0.5, -0.5)  # the paper's order, top to bottom
            title = name + (" (gamma = 100)" if name == "Optimality gap" else "")
            ax.set_title(f"{title}, {PROTOCOL_LABELS[protocol]}", fontsize="small")
            ax.grid(True, axis="x", alpha=0.3)
            ax.spines[["top", "right", "left"]].set_visible(False)
    fig.supxlabel("normalised score", fontsize="small")
    fig.tight_layout()
    return fig


def _performance_profiles(aggregates: dict) -> MplFigure:
    fig, axes = _panels(len(aggregates), 3.6, 2.8)
    for ax, (protocol, agg) in zip(axes, aggregates.items()):
        profiles = {display_name(m): p[0] for m, p in agg.profiles.items()}
        cis = {display_name(m): (p[1], p[2]) for m, p in agg.profiles.items()}
        colors = {display_name(m): color(m) for m in agg.profiles}
        plot_utils.plot_performance_profiles(
            profiles, agg.taus, performance_profile_cis=cis, colors=colors, ax=ax,
            xlabel=r"normalised score $\tau$", ylabel=r"fraction of runs with score $> \tau$" if ax is axes[0] else "",
            labelsize="small", ticklabelsize="x-small",
        )
        ax.set_title(PROTOCOL_LABELS[protocol], fontsize="medium")
        ax.legend(fontsize="x-small")
    fig.tight_layout()
    return fig


def _firing_rates(report, tasks: list[str]) -> MplFigure:
    runs_of = {t: [r for r in report.records if r.task == t and r.ok and r.metrics.get("firing_rates")] for t in tasks}
    layers_of = {t: list(dict.fromkeys(layer for r in runs for layer in r.metrics["firing_rates"])) for t, runs in runs_of.items()}
    most = max(len(v) for v in layers_of.values())
    fig, axes = _panels(len(tasks), max(3.6, 0.22 * most * 3), 3.2, max_columns=2)
    for ax, task in zip(axes, tasks):
        runs, layers = runs_of[task], layers_of[task]
        methods = order_methods({r.method for r in runs})
        width = 0.8 / len(methods)
        for i, method in enumerate(methods):
            rates = np.array([[r.metrics["firing_rates"].get(layer, {}).get("rate", np.nan) for layer in layers]
                              for r in runs if r.method == method], dtype=float)  # [seeds, layers]
            x = np.arange(len(layers)) + (i - (len(methods) - 1) / 2) * width
            ax.bar(x, np.nanmean(rates, axis=0), width, yerr=np.nanstd(rates, axis=0), capsize=1.5,
                   color=color(method), label=f"{display_name(method)} (n={len(rates)})")
        ax.set_xticks(np.arange(len(layers)))
        ax.set_xticklabels(layers, rotation=70, ha="right", fontsize=5)
        ax.set_title(task, fontsize="medium")
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize="x-small")
    axes[0].set_ylabel("firing rate (spikes / neuron / step)", fontsize="small")
    fig.tight_layout()
    return fig


def _energy_breakdown(tables: list) -> MplFigure:
    parts = [c for c in ENERGY_COMPONENTS if c != "total"]
    shades = dict(zip(parts, ("#4C72B0", "#DD8452", "#55A868", "#C44E52")))
    fig, axes = _panels(len(tables), 3.6, 2.8)
    for ax, table in zip(axes, tables):
        bars = []  # (label, [uJ per part], from the paper?)
        for method in table.methods:
            mine = [table.cells[(p, method)].summary for p in parts]
            if all(s is not None for s in mine):
                bars.append((display_name(method), [s.mean for s in mine], False))
            paper = [table.cells[(p, method)].paper for p in parts]
            if all(v is not None and v.mean is not None for v in paper):
                bars.append((f"{display_name(method)}\n(paper)", [v.mean for v in paper], True))
        for x, (_, values, paper) in enumerate(bars):
            bottom = 0.0
            for part, value in zip(parts, values):
                ax.bar(x, value, 0.7, bottom=bottom, color=shades[part], hatch="//" if paper else None,
                       edgecolor="k", linewidth=0.5, label=part if x == 0 else None)
                bottom += value
        ax.set_xticks(range(len(bars)))
        ax.set_xticklabels([b[0] for b in bars], fontsize="x-small")
        ax.set_yscale("log")  # the paper's reference-sized models cost ~100x the CPU-sized ones
        ax.set_title(table.task, fontsize="medium")
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize="x-small")
    axes[0].set_ylabel("energy per inference (uJ, log)", fontsize="small")
    fig.tight_layout()
    return fig
