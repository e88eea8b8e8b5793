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
from sdmb.reports.paper import ENERGY_COMPONENTS, ENERGY_TASK, PAPER_ENERGY_REDUCTION_PCT, display_name  # noqa: E402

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
                            f"Theoretical inference energy per component (uJ per inference, paper eq. 14, linear axis) "
                            f"of each method on {_shown_energy(energy).task}, mean over seeds (up to {seeds}, bars = one std), beside the "
                            f"paper's table 4 ({ENERGY_TASK}, hatched, its own axis: its models are larger)"
                            + ("; right: each SDMB reading's total energy vs PSSA's on every task (paired by seed), "
                               f"beside the paper's {PAPER_ENERGY_REDUCTION_PCT}% below. Every task's components are in "
                               "tables.md." if len(_compared_energy(energy)) > 1 else ".")),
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
    """rliable's interval plot (plot_utils.plot_interval_estimates), drawn on our own Figure: a row per protocol,
    each headed by its protocol, the statistic named over each column."""
    first = next(iter(aggregates.values()))
    names = list(next(iter(first.estimates.values())))
    methods = list(dict.fromkeys(m for agg in aggregates.values() for m in agg.methods))
    fig = MplFigure(figsize=(1.2 + 2.1 * len(names), (0.28 * len(methods) + 1.0) * len(aggregates)), layout="constrained")
    for subfig, (protocol, agg) in zip(np.atleast_1d(fig.subfigures(len(aggregates), 1)), aggregates.items()):
        subfig.suptitle(f"protocol '{PROTOCOL_LABELS[protocol]}'", fontsize="small", fontweight="bold")
        row_axes = subfig.subplots(1, len(names), squeeze=False)[0]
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
            ax.set_title(name + (" (γ = 100)" if name == "Optimality gap" else ""), fontsize="small")
            ax.grid(True, axis="x", alpha=0.3)
            ax.spines[["top", "right", "left"]].set_visible(False)
    fig.supxlabel("normalised score", fontsize="small")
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


def _shown_energy(tables: list):
    """The task whose components the energy figure draws: the paper's table 4 task, else the first."""
    return next((t for t in tables if t.comparable), tables[0])


def _compared_energy(tables: list) -> list:
    """The tasks with an SDMB reading's total set against PSSA's."""
    return [t for t in tables if any(s is not None for s in t.reductions.values())]


def _energy_breakdown(tables: list) -> MplFigure:
    """Per-component energy as grouped bars on a linear axis: this harness's runs on the paper's task (else the
    first), the paper's table 4 beside it on its own axis (its models are ~100x larger), and where several tasks
    ran, each SDMB reading's total against PSSA's per task: the one number that differs between tasks."""
    parts = [c for c in ENERGY_COMPONENTS if c != "total"]
    shown = _shown_energy(tables)
    ours = {m: [shown.cells[(p, m)].summary for p in parts] for m in shown.methods}
    ours = {m: s for m, s in ours.items() if all(x is not None for x in s)}
    paper = {m: [shown.cells[(p, m)].paper for p in parts] for m in shown.methods}
    paper = {m: [v.mean for v in values] for m, values in paper.items()
             if all(v is not None and v.mean is not None for v in values)}
    compared = _compared_energy(tables)
    panels = [p for p in ("ours", "paper", "tasks") if {"ours": ours, "paper": paper, "tasks": len(compared) > 1}[p]]
    group = lambda methods: max(0.8, 0.13 * len(methods))  # noqa: E731  inches per component: its label fits
    widths = {"ours": 0.6 + len(parts) * group(ours), "paper": 0.6 + len(parts) * group(paper), "tasks": 3.4}
    fig = MplFigure(figsize=(sum(widths[p] for p in panels), 3.6), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False, width_ratios=[widths[p] for p in panels])[0]
    handles = {}
    for ax, panel in zip(axes, panels):
        if panel == "tasks":
            _energy_against_pssa(ax, compared, handles)
            continue
        values = ours if panel == "ours" else paper
        width = 0.8 / len(values)
        for i, (method, summaries) in enumerate(values.items()):
            means = [s.mean for s in summaries] if panel == "ours" else summaries
            spread = [s.std if s.n > 1 else 0.0 for s in summaries] if panel == "ours" else []
            x = np.arange(len(parts)) + (i - (len(values) - 1) / 2) * width
            bars = ax.bar(x, means, width, yerr=spread if any(spread) else None, capsize=1.5, color=color(method),
                          edgecolor="k", linewidth=0.4, hatch="//" if panel == "paper" else None,
                          error_kw={"linewidth": 0.6})
            ax.bar_label(bars, labels=[f"{v:.3g}" for v in means], rotation=90, padding=2, fontsize=5)
            handles.setdefault(display_name(method), bars)
        ax.set_xticks(np.arange(len(parts)))
        ax.set_xticklabels([p.replace("-", "-\n") for p in parts], fontsize="x-small")  # no label runs into the next
        ax.tick_params(axis="y", labelsize="x-small")
        ax.set_ylim(0, ax.get_ylim()[1] * 1.25)  # room for the value labels
        ax.set_ylabel("energy per inference (µJ)", fontsize="small")
        ax.grid(True, axis="y", alpha=0.3)
        ax.set_title(f"this harness: {shown.task}" if panel == "ours" else f"the paper's table 4: {ENERGY_TASK}",
                     fontsize="small")
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncol=min(len(handles), 6),
               fontsize="x-small", frameon=False)
    return fig


def _energy_against_pssa(ax, tables: list, handles: dict) -> None:
    """Each SDMB reading's total energy relative to PSSA's (paired by seed), per task, beside the paper's."""
    readings = list(dict.fromkeys(m for t in tables for m in t.reductions))
    height = 0.8 / len(readings)
    for i, method in enumerate(readings):
        y = np.arange(len(tables)) + (i - (len(readings) - 1) / 2) * height
        found = [t.reductions.get(method) for t in tables]
        means = [-s.mean if s is not None else np.nan for s in found]  # relative total: minus the saving
        spread = [s.std if s is not None and s.n > 1 else 0.0 for s in found]
        bars = ax.barh(y, means, height, xerr=spread if any(spread) else None, capsize=1.5, color=color(method),
                       edgecolor="k", linewidth=0.4, error_kw={"linewidth": 0.6})
        handles.setdefault(display_name(method), bars)
    ax.axvline(0, color="k", linewidth=0.6)
    ax.axvline(-PAPER_ENERGY_REDUCTION_PCT, color="k", linestyle="--", linewidth=0.8)
    ax.annotate(f"paper: {PAPER_ENERGY_REDUCTION_PCT}% below", (-PAPER_ENERGY_REDUCTION_PCT, 1.0),
                xycoords=("data", "axes fraction"), xytext=(2, -2), textcoords="offset points", va="top", fontsize=5)
    ax.set_yticks(np.arange(len(tables)))
    ax.set_yticklabels([t.task for t in tables], fontsize="x-small")
    ax.set_ylim(len(tables) - 0.5, -0.5)
    ax.tick_params(axis="x", labelsize="x-small")
    ax.set_xlabel("total energy vs PSSA's (%; < 0: below)", fontsize="small")
    ax.grid(True, axis="x", alpha=0.3)
    ax.set_title("SDMB's total vs PSSA's, per task", fontsize="small")
