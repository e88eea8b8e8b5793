"""Study reports: what SDMB's coefficients (variants) and noise do to score, energy and the bottleneck.

    study_frame        one row per finished run: its setting, scores, energy, bottleneck terms, firing rates
    sensitivity        <results>/sensitivity.md + .csv + figures/sensitivity-*.png|pdf, for a profile with variants
    robustness         <results>/robustness.md + .csv + figures/robustness-*.png|pdf, for a profile with noise

Both are written beside tables.md, which links them; the main tables keep only the base methods.
Intervals are 95% Student-t intervals over seeds (few seeds: a bootstrap would understate them).
Every file states the scale its runs were made at, which is not the paper's.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure as MplFigure  # noqa: E402

from sdmb.core.io import atomic_path, write_text  # noqa: E402
from sdmb.core.layout import Paths  # noqa: E402
from sdmb.core.plan import Plan  # noqa: E402
from sdmb.data.tasks import split_task_name  # noqa: E402
from sdmb.models.variants import format_value, parse  # noqa: E402
from sdmb.reports.collect import RunRecord, collect_runs  # noqa: E402
from sdmb.reports.findings import findings, robustness_findings  # noqa: E402
from sdmb.reports.statistics import t_interval as interval  # noqa: E402

TERMS = ("action_loss", "mi_input", "reward_nll", "entropy_z")  # what SDMB's train.log records per log step
END_ENTRIES = 5  # "the end of training": the mean of the last 5 log entries (500 steps at log_every 100)
PAPER_SCALE = "embed 256, 3 blocks, K 20, T 4, 100k steps, batch 64 (DSFormer's reference)"
FORMATS = ("png", "pdf")
SIZE_SETTINGS = ("embed_dim", "n_layer", "context_length", "time_steps", "hidden_dim", "n_hidden")


# ------------------------------------------------------------------------------------------ rows
def study_frame(records: list[RunRecord]) -> pd.DataFrame:
    """Per-seed rows of every finished run: the study's CSV."""
    rows = []
    for r in records:
        if not r.ok:
            continue
        variant = parse(r.method)
        parent, noise = split_task_name(r.task)
        log = r.metrics.get("train", {}).get("log") or []
        end = log[-END_ENTRIES:]
        rates = r.metrics.get("firing_rates") or {}
        row = {
            "task": r.task, "parent_task": parent, "method": r.method, "base_method": variant.base,
            "setting": ",".join(k for k, _ in variant.changes), "value": variant.label if variant.is_variant else "",
            "data_noise": "+".join(s.part for s in noise), "eval_obs_noise": (r.metrics.get("protocol") or {}).get("obs_noise", 0.0),
            "seed": r.seed, "score_last": r.score("last"), "score_best": r.score("best"),
            "energy_uj": ((r.energy or {}).get("components") or {}).get("total"),
            **{t: float(np.mean([e[t] for e in end])) if end and t in end[-1] else None for t in TERMS},
            "mean_firing_rate": float(np.mean([v["rate"] for v in rates.values()])) if rates else None,
            **{f"rate:{layer}": v["rate"] for layer, v in rates.items()},
        }
        rows.append(row)
    return pd.DataFrame(rows)


def fmt_interval(values, digits: int = 1) -> str:
    mean, low, high = interval(values)
    if math.isnan(mean):
        return "—"
    if math.isnan(low):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def scale_sentence(records: list[RunRecord]) -> str:
    """The model sizes and steps the runs were made at, from their own recorded settings."""
    done = [r for r in records if r.ok]
    spiking = next((r for r in done if parse(r.method).base in ("sdmb", "pssa")), done[0] if done else None)
    if spiking is None:
        return "Scale: no run has finished yet."
    model, train = spiking.metrics["config"]["model"], spiking.metrics["config"]["train"]
    size = ", ".join(f"{k} {model[k]}" for k in SIZE_SETTINGS if k in model) or "the reference model sizes"
    profiles = " and ".join(f"'{p}'" for p in sorted({str(r.metrics.get("profile")) for r in done}))
    return (f"Scale: {size}; {train.get('steps')} training steps, batch {train.get('batch_size')} "
            f"(runs made by profile {profiles}). This is not the paper's scale ({PAPER_SCALE}): "
            "read these numbers as this harness's CPU-scale behaviour, not as a test of the paper's.")


def save_figure(fig: MplFigure, figures_dir: Path, stem: str) -> list[Path]:
    paths = []
    for fmt in FORMATS:
        path = figures_dir / f"{stem}.{fmt}"
        with atomic_path(path) as tmp:
            metadata = {"CreationDate": None} if fmt == "pdf" else {"Software": None}
            fig.savefig(tmp, format=fmt, dpi=150, bbox_inches="tight", metadata=metadata)
        paths.append(path)
    return paths


def _errorbar(ax, x, groups: list, column: str, frame: pd.DataFrame, **style) -> None:
    means, lows, highs = zip(*(interval(frame.loc[g, column]) for g in groups))
    means, lows, highs = np.array(means), np.array(lows), np.array(highs)
    err = np.vstack([means - np.where(np.isnan(lows), means, lows), np.where(np.isnan(highs), means, highs) - means])
    ax.errorbar(x, means, yerr=err, marker="o", capsize=3, **style)


# ----------------------------------------------------------------------------------- sensitivity
def _axes(frame: pd.DataFrame, base: str, defaults: dict) -> dict[str, list[tuple[str, pd.Index]]]:
    """Setting -> [(value label, row index)] in value order, the base method's own runs as each axis's default point."""
    base_rows = frame.index[frame["method"] == base]
    own = frame[frame["base_method"] == base]  # the base method and its variants (the reference's variants are rows of their own)
    axes: dict[str, list[tuple[str, pd.Index]]] = {}
    for setting in [s for s in dict.fromkeys(own["setting"]) if s]:
        points = [(format_value(parse(m).changes[0][1]) if "," not in setting else parse(m).label,
                   frame.index[frame["method"] == m], parse(m).changes[0][1])
                  for m in dict.fromkeys(own.loc[own["setting"] == setting, "method"])]
        if len(base_rows):
            value = defaults.get(setting, "default")
            points.append((f"{format_value(value)} (default)", base_rows, value))
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for _, _, v in points)
        points.sort(key=lambda p: float(p[2]) if numeric else str(p[2]))
        axes[setting] = [(label, rows) for label, rows, _ in points]
    return axes


def base_defaults(records: list[RunRecord], base: str) -> dict:
    """The base method's own settings, from a finished run's recorded config: each axis's default point."""
    run = next((r for r in records if r.ok and r.method == base), None)
    if run is None:
        return {}
    return {**run.metrics["config"].get("train", {}), **run.metrics["config"].get("model", {})}


def build_sensitivity(records: list[RunRecord], out_dir: Path, base: str = "sdmb", reference: str = "pssa") -> list[Path]:
    """sensitivity.md, sensitivity.csv and its figures, from the base method's runs, its variants' and the reference's."""
    out_dir, figures_dir = Path(out_dir), Path(out_dir) / "figures"
    kept = [r for r in records if parse(r.method).base in (base, reference)]
    frame = study_frame(kept)
    csv = out_dir / "sensitivity.csv"
    with atomic_path(csv) as tmp:
        frame.to_csv(tmp, index=False, float_format="%.6g")
    written = [csv]
    lines = ["# Sensitivity of SDMB to its coefficients", "", scale_sentence(kept), "",
             f"One setting changed at a time around `{base}`'s defaults (the row marked default is `{base}` itself); "
             f"`{reference}` is the reference. Per-seed rows: [sensitivity.csv](sensitivity.csv). Scores are normalised "
             f"(last = final evaluation at the first target; best = max over evaluation points and targets); energy is "
             f"µJ per inference measured on evaluation rollouts; MI = I_alpha([S,A];Z), H = H_alpha(Z) in bits and the "
             f"reward term -log p(R|Z), each the mean of the last {END_ENTRIES} training-log entries; mean [95% t-interval] "
             "over seeds.", ""]
    if frame.empty:
        write_text(out_dir / "sensitivity.md", "\n".join(lines + ["No run has finished yet."]) + "\n")
        return written + [out_dir / "sensitivity.md"]
    header = "| setting | value | seeds | last | best | energy (µJ) | MI (bits) | H (bits) | reward term | mean firing rate |"
    ref_rows = frame.index[frame["method"] == reference]
    body = []
    if len(ref_rows):
        body.append(_table_row(reference, "—", frame, ref_rows))
    for variant in dict.fromkeys(frame.loc[(frame["base_method"] == reference) & (frame["method"] != reference), "method"]):
        body.append(_table_row(reference, parse(variant).label, frame, frame.index[frame["method"] == variant]))  # e.g. pssa, bf16=false
    axes = _axes(frame, base, base_defaults(kept, base))
    for setting, points in axes.items():
        body += [_table_row(setting, label, frame, rows) for label, rows in points]
    lines += [header, "|" + "---|" * 10, *body, ""]
    lines += findings(frame, axes, ref_rows, base, reference)
    figures = _sensitivity_figures(frame, axes, ref_rows, base, reference, figures_dir)
    for stem, caption in figures:
        lines += [f"![{caption}](figures/{stem}.png)", "", f"*{caption}*", ""]
        written += [figures_dir / f"{stem}.{fmt}" for fmt in FORMATS]
    write_text(out_dir / "sensitivity.md", "\n".join(lines))
    return written + [out_dir / "sensitivity.md"]


def _short_label(method: str, base: str) -> str:
    """'sdmb@bottleneck_layer=blocks.-1.attn.attn_lif' -> 'bottleneck_layer=attn_lif': the key stays one short line."""
    if method == base or not method.startswith(f"{base}@"):
        return method
    return ", ".join(f"{k}={str(format_value(v)).rsplit('.', 1)[-1] if k == 'bottleneck_layer' else format_value(v)}"
                     for k, v in parse(method).changes)


def _table_row(setting: str, label: str, frame: pd.DataFrame, rows) -> str:
    part = frame.loc[rows]
    cells = [setting, label, str(len(part)), fmt_interval(part["score_last"]), fmt_interval(part["score_best"]),
             fmt_interval(part["energy_uj"], 3), *(fmt_interval(part[t], 3) for t in ("mi_input", "entropy_z", "reward_nll")),
             fmt_interval(part["mean_firing_rate"], 3)]
    return "| " + " | ".join(cells) + " |"


def _sensitivity_figures(frame, axes, ref_rows, base, reference, figures_dir) -> list[tuple[str, str]]:
    out = []
    if not axes:
        return out
    n = len(axes)
    metrics = [("score_last", "score, last"), ("score_best", "score, best"), ("energy_uj", "energy (µJ / inference)")]
    terms = [("mi_input", "I([S,A]; Z) (bits)"), ("entropy_z", "H(Z) (bits)"), ("reward_nll", "reward term")]
    for stem, rows, caption in (
        ("sensitivity-score-energy", metrics, f"Score (last, best) and energy per inference against each of {base}'s "
         f"settings, mean and 95% t-interval over seeds; dashed: {reference}."),
        ("sensitivity-terms", terms, f"{base}'s bottleneck terms at the end of training against each setting."),
    ):
        fig = MplFigure(figsize=(3.2 * n, 2.6 * len(rows)))
        grid = fig.subplots(len(rows), n, squeeze=False)
        for j, (setting, points) in enumerate(axes.items()):
            labels = [label for label, _ in points]
            for i, (column, name) in enumerate(rows):
                ax = grid[i][j]
                _errorbar(ax, np.arange(len(points)), [idx for _, idx in points], column, frame, color="#009E73")
                if len(ref_rows) and column in ("score_last", "score_best", "energy_uj"):
                    ax.axhline(interval(frame.loc[ref_rows, column])[0], ls="--", color="#E69F00", lw=1)
                ax.set_xticks(np.arange(len(points)), labels, rotation=30, ha="right", fontsize=7)
                ax.set_ylabel(name if j == 0 else "", fontsize=8)
                if i == 0:
                    ax.set_title(setting, fontsize=9)
        save_figure(fig, figures_dir, stem)
        out.append((stem, caption))
    fig = MplFigure(figsize=(8.0, 4.2))
    ax = fig.subplots()
    methods = list(dict.fromkeys(frame["method"]))
    number = 0
    for method in methods:
        part = frame[frame["method"] == method]
        x, y = interval(part["energy_uj"]), interval(part["score_last"])
        if math.isnan(x[0]) or math.isnan(y[0]):
            continue
        number += 1  # points sit close together: a number beside each, its setting in the key (labels would overlap)
        colour = "#E69F00" if method == reference else ("#0072B2" if method == base else "#009E73")
        ax.errorbar([x[0]], [y[0]], xerr=None if math.isnan(x[1]) else [[x[0] - x[1]], [x[2] - x[0]]],
                    yerr=None if math.isnan(y[1]) else [[y[0] - y[1]], [y[2] - y[0]]], fmt="o", color=colour, capsize=2,
                    label=f"{number}  {_short_label(method, base)}")
        ax.annotate(str(number), (x[0], y[0]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0), handlelength=0.8, frameon=False)
    ax.set_xlabel("energy (µJ / inference)")
    ax.set_ylabel("normalised score, last")
    save_figure(fig, figures_dir, "sensitivity-scatter")
    out.append(("sensitivity-scatter", f"Score (last) against energy per inference: {reference} (orange), {base} "
                                       "(blue) and every variant (green), mean and 95% t-interval over seeds. "
                                       "The paper's claim is the upper left of the reference: higher score, less energy."))
    layers = [c for c in frame if c.startswith("rate:")]
    if layers:
        fig = MplFigure(figsize=(max(5.0, 0.45 * len(layers)), 3.6))
        ax = fig.subplots()
        for method in methods:
            part = frame[frame["method"] == method]
            colour = "#E69F00" if method == reference else ("#0072B2" if method == base else "#009E73")
            ax.plot(range(len(layers)), part[layers].mean().to_numpy(), marker=".", lw=1, color=colour,
                    alpha=1.0 if method in (base, reference) else 0.5)
        ax.set_xticks(range(len(layers)), [c.removeprefix("rate:") for c in layers], rotation=60, ha="right", fontsize=6)
        ax.set_ylabel("firing rate")
        save_figure(fig, figures_dir, "sensitivity-firing-rates")
        out.append(("sensitivity-firing-rates", f"Firing rate per LIF layer (mean over seeds): {reference} (orange), "
                                                f"{base} (blue), variants (green)."))
    return out


# ------------------------------------------------------------------------------------ robustness
def build_robustness(records: list[RunRecord], out_dir: Path) -> list[Path]:
    """robustness.md, robustness.csv and a figure: score against noise level per method, and SDMB's terms."""
    out_dir, figures_dir = Path(out_dir), Path(out_dir) / "figures"
    frame = study_frame(records)
    csv = out_dir / "robustness.csv"
    with atomic_path(csv) as tmp:
        frame.to_csv(tmp, index=False, float_format="%.6g")
    lines = ["# Robustness to noise", "", scale_sentence(records), "",
             "Gaussian noise on the dataset's observations (obs) or actions (act) at a fraction of each dimension's "
             "std in the clean dataset (sdmb/data/noise.py); level 0 is the clean task. Evaluation-time observation noise: "
             "`eval_obs_noise`. Normalised score, last protocol, mean [95% t-interval] over seeds. "
             "Per-seed rows: [robustness.csv](robustness.csv).", ""]
    if frame.empty:
        write_text(out_dir / "robustness.md", "\n".join(lines + ["No run has finished yet."]) + "\n")
        return [csv, out_dir / "robustness.md"]
    frame["kind"], frame["level"] = zip(*(_kind_level(n, e) for n, e in zip(frame["data_noise"], frame["eval_obs_noise"])))
    methods = list(dict.fromkeys(frame["method"]))
    written = [csv]
    for kind in sorted(set(frame["kind"]) - {"clean"}):
        part = frame[(frame["kind"] == kind) | (frame["kind"] == "clean")]
        levels = sorted(set(part["level"]))
        lines += [f"## {kind}", "", "| method | " + " | ".join(f"{lv:g}" for lv in levels) + " |",
                  "|---|" + "---|" * len(levels)]
        rows = {method: [part.index[(part["method"] == method) & (part["level"] == lv)] for lv in levels] for method in methods}
        for method in methods:
            lines.append(f"| {method} | " + " | ".join(fmt_interval(part.loc[r, "score_last"]) for r in rows[method]) + " |")
        lines.append("")
        sdmb_rows = rows.get("sdmb", [])
        if any(len(r) for r in sdmb_rows):
            same_models = (" The evaluation-noise levels evaluate the same trained models, so only the firing rate "
                           "(measured in the evaluation episodes) can change.") if kind.startswith("evaluation") else ""
            lines += [f"SDMB's bottleneck terms at the end of training ({kind} noise).{same_models}", "",
                      "| term | " + " | ".join(f"{lv:g}" for lv in levels) + " |", "|---|" + "---|" * len(levels)]
            for term in ("mi_input", "entropy_z", "reward_nll", "mean_firing_rate"):
                lines.append(f"| {term} | " + " | ".join(fmt_interval(part.loc[r, term].dropna(), 3) for r in sdmb_rows) + " |")
            lines.append("")
        fig = MplFigure(figsize=(9, 3.4))
        score_ax, terms_ax = fig.subplots(1, 2)
        spread = 0.012 * max(levels)  # methods side by side at each level, so their intervals do not hide each other
        for k, method in enumerate(methods):
            shifted = [lv + (k - (len(methods) - 1) / 2) * spread for lv in levels]
            _errorbar(score_ax, shifted, rows[method], "score_last", part, label=method)
        score_ax.set_xticks(levels, [f"{lv:g}" for lv in levels])
        score_ax.set_xlabel(f"{kind} noise (fraction of std)")
        score_ax.set_ylabel("normalised score, last")
        score_ax.legend(fontsize=7)
        if sdmb_rows and all(len(r) for r in sdmb_rows):
            for term in ("mi_input", "entropy_z", "reward_nll"):
                _errorbar(terms_ax, levels, sdmb_rows, term, part, label=term)
            terms_ax.legend(fontsize=7)
        else:
            terms_ax.text(0.5, 0.5, "no SDMB run at every level", ha="center", va="center", transform=terms_ax.transAxes)
        terms_ax.set_xticks(levels, [f"{lv:g}" for lv in levels])
        terms_ax.set_xlabel(f"{kind} noise (fraction of std)")
        terms_ax.set_ylabel("SDMB's terms, end of training")
        stem = "robustness-" + re.sub(r"[^a-z0-9]+", "-", kind)
        save_figure(fig, figures_dir, stem)
        caption = (f"Left: normalised score (last) against {kind} noise level per method; right: SDMB's bottleneck "
                   "terms at the end of training. Mean and 95% t-interval over seeds.")
        lines += [f"![{caption}](figures/{stem}.png)", "", f"*{caption}*", ""]
        lines += robustness_findings(part, kind, rows, levels)
        written += [figures_dir / f"{stem}.{fmt}" for fmt in FORMATS]
    write_text(out_dir / "robustness.md", "\n".join(lines))
    return written + [out_dir / "robustness.md"]


def _kind_level(data_noise: str, eval_noise: float) -> tuple[str, float]:
    """Which noise a run has (one kind per run in these studies) and its level; clean runs are level 0 of every kind."""
    if data_noise:
        parts = data_noise.split("+")
        kind = "dataset " + "+".join(p.rstrip("0123456789.") for p in parts)
        return kind, float(parts[0].lstrip("obsact"))
    if eval_noise:
        return "evaluation obs", float(eval_noise)
    return "clean", 0.0


def robustness_across(trees: list[Paths], out_dir: Path) -> list[Path]:
    """One robustness report over several profiles' trees (the noise profile and the noise-eval ones):
    every run found in each, side by side by noise kind and level."""
    records = [r for tree in trees for r in collect_runs(tree, Plan.discover(tree))]
    return build_robustness(records, out_dir)
