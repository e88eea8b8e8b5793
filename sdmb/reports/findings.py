"""The sensitivity study's numbers read out in plain sentences: which settings move SDMB's score and energy,
in which direction, and whether any of them meets the paper's claim against PSSA.

The sentences are computed, not written by hand, so they follow the runs: a rerun with other numbers
says other things. Two settings "differ" only where their 95% t-intervals over seeds do not overlap
(with 3 seeds a conservative test: a difference it reports is large; one it does not may still exist).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pandas as pd
from scipy import stats

from sdmb.reports.statistics import t_interval as interval

TREND = 0.8  # |Spearman rho| of the means over the values' order at or above which a setting has a direction


@dataclass(frozen=True)
class Point:
    """One value of one setting: its label and the mean [low, high] of a column over its seeds."""

    label: str
    mean: float
    low: float
    high: float

    def text(self, digits: int) -> str:
        if math.isnan(self.low):
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def _numeric(labels: list[str]) -> bool:
    try:
        [float(label.removesuffix(" (default)")) for label in labels]
    except ValueError:
        return False
    return True


def _points(frame: pd.DataFrame, points: list[tuple[str, pd.Index]], column: str) -> list[Point]:
    return [Point(label, *interval(frame.loc[rows, column])) for label, rows in points]


def _apart(a: Point, b: Point) -> bool:
    """The two 95% intervals do not overlap (never true without intervals)."""
    if any(math.isnan(v) for v in (a.low, a.high, b.low, b.high)):
        return False
    return a.low > b.high or b.low > a.high


def _direction(points: list[Point], numeric: bool, noun: str) -> str:
    if not numeric or len(points) < 3:
        return ""
    rho = stats.spearmanr(range(len(points)), [p.mean for p in points]).statistic
    if math.isnan(rho) or abs(rho) < TREND:
        return f"{noun} has no consistent direction along it"
    return f"on the means, {noun} {'rises' if rho > 0 else 'falls'} as it grows (Spearman rho {rho:+.2f} over its values)"


def _setting_sentence(setting: str, score: list[Point], energy: list[Point], numeric: bool) -> str:
    default = next(p for p in score if p.label.endswith("(default)"))
    default_energy = next(p for p in energy if p.label.endswith("(default)"))
    best, worst = max(score, key=lambda p: p.mean), min(score, key=lambda p: p.mean)
    low, high = min(energy, key=lambda p: p.mean), max(energy, key=lambda p: p.mean)
    moved = [p.label for p in score if p is not default and _apart(p, default)]
    moved_energy = [p.label for p in energy if p is not default_energy and _apart(p, default_energy)]
    parts = [f"**{setting}**: score (last) from {worst.mean:.1f} at {worst.label} to {best.mean:.1f} at {best.label}, "
             f"energy from {low.mean:.3f} µJ at {low.label} to {high.mean:.3f} µJ at {high.label}"]
    parts.append(f"the score differs from the default at {', '.join(moved)}" if moved
                 else "no value's score interval is apart from the default's")
    parts.append(f"the energy differs from the default at {', '.join(moved_energy)}" if moved_energy
                 else "no value's energy interval is apart from the default's")
    trends = [t for t in (_direction(score, numeric, "the score"), _direction(energy, numeric, "the energy")) if t]
    return "- " + "; ".join(parts + trends) + "."


def findings(frame: pd.DataFrame, axes: dict[str, list[tuple[str, pd.Index]]], reference_rows: pd.Index,
             base: str, reference: str) -> list[str]:
    """Markdown lines: per setting what moves, then the best / lowest-energy settings and the claim check."""
    lines = ["## What the numbers say", "",
             "Computed from the table above. \"Differs\" means the two 95% t-intervals over seeds do not overlap.", ""]
    everything: list[tuple[str, Point, Point]] = []  # (name, score, energy) of the base and every variant
    for setting, points in axes.items():
        score, energy = _points(frame, points, "score_last"), _points(frame, points, "energy_uj")
        lines.append(_setting_sentence(setting, score, energy, _numeric([label for label, _ in points])))
        for (label, _), s, e in zip(points, score, energy):
            name = base if label.endswith("(default)") else f"{setting}={label}"
            everything.append((name, s, e))
    if not everything:
        return []
    unique = list({name: (name, s, e) for name, s, e in everything}.values())
    best = max(unique, key=lambda item: item[1].mean)
    cheapest = min(unique, key=lambda item: item[2].mean)
    lines += ["", f"- Best on score (last): `{best[0]}`, {best[1].text(1)}; "
                  f"lowest energy: `{cheapest[0]}`, {cheapest[2].text(3)} µJ per inference."]
    if len(reference_rows):
        ref_score = Point(reference, *interval(frame.loc[reference_rows, "score_last"]))
        ref_energy = Point(reference, *interval(frame.loc[reference_rows, "energy_uj"]))
        meets = [name for name, s, e in unique if s.mean >= ref_score.mean and e.mean < ref_energy.mean]
        lines.append(f"- `{reference}`: {ref_score.text(1)}, {ref_energy.text(3)} µJ. The paper's claim ({base} at or above "
                     f"{reference} with less energy) is met, on the means, by "
                     + (", ".join(f"`{m}`" for m in meets) if meets else "no setting") + " at this scale.")
    return lines + [""]
