"""The studies' numbers read out in plain sentences. Sensitivity: which settings move SDMB's score and
energy, in which direction, and whether any of them meets the paper's claim against PSSA. Robustness:
how each method's score falls with each kind of noise, and whether SDMB's falls less than PSSA's.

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


def apart(a: Point, b: Point) -> bool:
    """The two 95% intervals do not overlap (never true without intervals)."""
    if any(math.isnan(v) for v in (a.low, a.high, b.low, b.high)):
        return False
    return a.low > b.high or b.low > a.high


def _direction(points: list[Point], numeric: bool, noun: str, axis: str = "it", values: str = "its values") -> str:
    if not numeric or len(points) < 3:
        return ""
    rho = stats.spearmanr(range(len(points)), [p.mean for p in points]).statistic
    if math.isnan(rho) or abs(rho) < TREND - 1e-9:  # rho of ranks is a ratio of integers: -0.8 may come out as -0.7999...
        return f"{noun} has no consistent direction along {axis}"
    return f"on the means, {noun} {'rises' if rho > 0 else 'falls'} as {axis} grows (Spearman rho {rho:+.2f} over {values})"


def _setting_sentence(setting: str, score: list[Point], energy: list[Point], numeric: bool) -> str:
    best, worst = max(score, key=lambda p: p.mean), min(score, key=lambda p: p.mean)
    low, high = min(energy, key=lambda p: p.mean), max(energy, key=lambda p: p.mean)
    parts = [f"**{setting}**: score (last) from {worst.mean:.1f} at {worst.label} to {best.mean:.1f} at {best.label}, "
             f"energy from {low.mean:.3f} µJ at {low.label} to {high.mean:.3f} µJ at {high.label}"]
    default = next((p for p in score if p.label.endswith("(default)")), None)
    if default is None:  # a profile of variants alone (`readings`): the base method's runs are another tree's
        parts.append("this profile has no run of the default to compare with")
    else:
        default_energy = next(p for p in energy if p.label.endswith("(default)"))
        moved = [p.label for p in score if p is not default and apart(p, default)]
        moved_energy = [p.label for p in energy if p is not default_energy and apart(p, default_energy)]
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


# ------------------------------------------------------------------------------------ robustness
def _drop_text(clean: Point, noisy: Point) -> str:
    change = noisy.mean - clean.mean
    relative = f" ({change / clean.mean:+.0%})" if clean.mean > 0 else ""
    return f"{change:+.1f}{relative}"


def robustness_findings(part: pd.DataFrame, kind: str, rows: dict[str, list[pd.Index]], levels: list[float],
                        base: str = "sdmb", reference: str = "pssa") -> list[str]:
    """Markdown lines for one noise kind: each method's change from clean per level, then SDMB against PSSA.

    `rows[method]` holds the method's rows of `part` at each of `levels` (clean first)."""
    lines = [f"### What the numbers say: {kind} noise", "",
             "Change of the mean score (last) from the clean task, absolute and relative; \"falls\" means the "
             "level's 95% t-interval lies below the clean one's.", ""]
    per_method: dict[str, list[Point]] = {}
    for method, method_rows in rows.items():
        points = _points(part, [(f"{lv:g}", r) for lv, r in zip(levels, method_rows)], "score_last")
        if math.isnan(points[0].mean):
            continue
        per_method[method] = points
        clean, noisy = points[0], [p for p in points[1:] if not math.isnan(p.mean)]
        if not noisy:
            lines.append(f"- **{method}**: clean {clean.text(1)}; no noisy level has a finished run yet.")
            continue
        changes = ", ".join(f"{p.label}: {_drop_text(clean, p)}" for p in noisy)
        fell = [p.label for p in noisy if apart(p, clean) and p.mean < clean.mean]
        rose = [p.label for p in noisy if apart(p, clean) and p.mean > clean.mean]
        verdict = (f"falls at {', '.join(fell)}" if fell else "no level is apart from clean") + \
                  (f"; rises at {', '.join(rose)}" if rose else "")
        trend = _direction([clean, *noisy], True, "the score", "the noise", "the levels")
        lines.append(f"- **{method}**: clean {clean.text(1)}; change at {changes}; {verdict}" + (f"; {trend}" if trend else "") + ".")
    if base in per_method and reference in per_method:
        b, r = per_method[base], per_method[reference]
        pairs = [(lv, bp, rp) for lv, bp, rp in zip(levels[1:], b[1:], r[1:]) if not math.isnan(bp.mean + rp.mean)]
        less_abs = [f"{lv:g}" for lv, bp, rp in pairs if bp.mean - b[0].mean > rp.mean - r[0].mean]
        less_rel = [f"{lv:g}" for lv, bp, rp in pairs
                    if b[0].mean > 0 and r[0].mean > 0 and bp.mean / b[0].mean > rp.mean / r[0].mean]
        above = [f"{lv:g}" for lv, bp, rp in pairs if apart(bp, rp) and bp.mean > rp.mean]
        below = [f"{lv:g}" for lv, bp, rp in pairs if apart(bp, rp) and bp.mean < rp.mean]
        sentence = (f"- **{base} against {reference}**: {base} loses less than {reference} in points at "
                    f"{', '.join(less_abs) or 'no level'} and keeps a larger fraction of its clean score at "
                    f"{', '.join(less_rel) or 'no level'} (of {len(pairs)} noisy levels); its score is apart from and "
                    f"above {reference}'s at {', '.join(above) or 'no level'}, below at {', '.join(below) or 'no level'}.")
        if pairs and b[0].mean > 0 and r[0].mean > 0:
            level, bp, rp = pairs[-1]
            sentence += (f" At the strongest level, {level:g}, {base} keeps {bp.mean / b[0].mean:.0%} of its clean score "
                         f"and {reference} {rp.mean / r[0].mean:.0%}.")
        if apart(b[0], r[0]) and b[0].mean < r[0].mean:
            sentence += (f" {base} starts far below {reference} on the clean task ({b[0].text(1)} against "
                         f"{r[0].text(1)}), so a smaller loss in points there says little about the bottleneck.")
        lines.append(sentence)
    return lines + [""]
