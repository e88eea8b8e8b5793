"""Paired effects: SDMB minus another method on the same (task, seed), as the claims ledger reports them.

Two runs with the same task and seed share their dataset, their evaluation seeds and their
initialisation seed, so the difference of their scores carries less noise than either score: the
ledger compares methods by that paired difference, never by whether two intervals over seeds overlap
(a far weaker test; docs/DECISIONS.md "Statistics that decide").

- **Effect**: the mean over tasks of each task's mean paired difference (every task weighs the same, as
  in table 1's mean row); for a relative quantity (energy), 100 x (the mean of SDMB's / the mean of the
  other's - 1).
- **Interval**: a task-stratified bootstrap (pairs resampled within each task), with the reports' one
  interval method and its small-sample corrections (sdmb/reports/statistics.py: adjusted residuals, so that
  3 seeds do not give intervals ~18% too narrow, and t_df / z widened tails).
- **p**: a stratified sign-flip permutation test of the mean difference: under "no difference", which of
  a pair's two runs is SDMB's is a coin toss. Exact over every sign pattern up to 2^16 pairs' patterns,
  else a seeded Monte Carlo draw; two-sided.
- **Seeds for 80% power**: from the pooled within-task standard deviation of the differences, the normal
  approximation n = ((z_0.975 + z_0.8) s / delta)^2 / tasks, at the observed effect and at the claimed one.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

from sdmb.reports.statistics import adjusted, widened

POWER = 0.8
ALPHA = 0.05
EXACT_UP_TO = 16  # pairs whose 2^n sign patterns are enumerated; more are drawn
MAX_SEEDS = 10_000  # a power estimate beyond this says "more than" rather than a number


@dataclass(frozen=True)
class Effect:
    """SDMB minus the other, paired by (task, seed)."""

    point: float
    low: float
    high: float
    p: float
    tasks: int
    pairs: int
    seeds_per_task: int  # the fewest any task has
    within_sd: float  # pooled within-task standard deviation of the paired differences (absolute units)
    scale: float  # absolute units per effect unit: 1, or the other's mean / 100 for a relative effect
    relative: bool

    def seeds_for_power(self, effect: float | None) -> int | None:
        """Seeds per task that give 80% power to a two-sided 5% test at `effect` (in the effect's units)."""
        if effect is None or effect == 0 or not math.isfinite(self.within_sd) or self.tasks == 0:
            return None
        if self.within_sd == 0:
            return 2
        z = norm.ppf(1 - ALPHA / 2) + norm.ppf(POWER)
        needed = (z * self.within_sd / abs(effect * self.scale)) ** 2 / self.tasks
        return max(2, min(MAX_SEEDS, math.ceil(needed)))


def _statistic(ours: list[np.ndarray], other: list[np.ndarray], relative: bool, axis: int = -1) -> np.ndarray:
    ours_mean = np.mean([o.mean(axis=axis) for o in ours], axis=0)
    other_mean = np.mean([t.mean(axis=axis) for t in other], axis=0)
    return 100 * (ours_mean / other_mean - 1) if relative else ours_mean - other_mean


def _sign_flip_p(differences: list[np.ndarray], reps: int, rng: np.random.Generator) -> float:
    """Two-sided p of the mean over tasks of each task's mean difference, under random signs per pair."""
    flat = np.concatenate(differences)
    weights = np.concatenate([np.full(len(d), 1 / (len(d) * len(differences))) for d in differences])
    terms = flat * weights
    observed = abs(terms.sum())
    if len(flat) <= EXACT_UP_TO:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=len(flat))))
        return float(np.mean(np.abs(signs @ terms) >= observed - 1e-12))
    signs = rng.choice((1.0, -1.0), size=(reps, len(flat)))
    return float((1 + np.sum(np.abs(signs @ terms) >= observed - 1e-12)) / (1 + reps))


def paired_effect(pairs: Mapping[str, tuple[Sequence[float], Sequence[float]]], relative: bool = False,
                  reps: int = 10_000, seed: int = 0) -> Effect | None:
    """The effect of SDMB over the other from `pairs`: task -> (SDMB's values, the other's), aligned by seed.

    None where no task has a pair. A task with one pair adds to the effect but not to its spread; with
    fewer than two pairs in every task there is no interval and no power (nan).
    """
    tasks = {t: (np.asarray(a, float), np.asarray(b, float)) for t, (a, b) in pairs.items() if len(a)}
    if not tasks:
        return None
    ours, other = [a for a, _ in tasks.values()], [b for _, b in tasks.values()]
    differences = [a - b for a, b in zip(ours, other)]
    point = float(_statistic(ours, other, relative))
    counts = [len(d) for d in differences]
    rng = np.random.default_rng(seed)
    p = _sign_flip_p(differences, reps, rng)
    spread = [d for d in differences if len(d) > 1]
    if spread:
        within = math.sqrt(sum(float(((d - d.mean()) ** 2).sum()) for d in spread) / sum(len(d) - 1 for d in spread))
        draws_ours, draws_other = [], []
        for a, b in zip(ours, other):
            if len(a) < 2:
                draws_ours.append(np.broadcast_to(a, (reps, len(a))))
                draws_other.append(np.broadcast_to(b, (reps, len(b))))
                continue
            rows = rng.integers(0, len(a), size=(reps, len(a)))
            draws_ours.append(adjusted(a)[rows])
            draws_other.append(adjusted(b)[rows])
        interval = widened(point, _statistic(draws_ours, draws_other, relative), sum(len(d) - 1 for d in spread))
        low, high = interval.low, interval.high
    else:
        within, low, high = math.nan, math.nan, math.nan
    scale = float(np.mean([b.mean() for b in other])) / 100 if relative else 1.0
    return Effect(point, low, high, p, len(tasks), sum(counts), min(counts), within, scale, relative)


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (step-down; monotone), in the order given."""
    order = sorted(range(len(p_values)), key=lambda i: p_values[i])
    adjusted, running = [0.0] * len(p_values), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p_values) - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted
