"""Per-task summaries over seeds and rliable's aggregate statistics with stratified-bootstrap CIs.

The estimators are rliable's (`rliable.metrics`: IQM, mean, median, optimality gap, probability
of improvement; Agarwal et al. 2021). The bootstrap is rliable's stratified bootstrap (runs
resampled with replacement within each task, percentile 95% intervals), written here in numpy and
vectorised over replicates (a Python loop of Mann-Whitney tests costs minutes at 10^4 replicates;
tests/test_reports.py checks that each vectorised statistic equals rliable's on the same scores),
with the two small-sample corrections rliable lacks, since a task here has 3 seeds:

- resampling n runs gives the variance of a mean times (n - 1) / n, intervals sqrt(2/3) (~18%) too narrow
  at n = 3: the runs are drawn from each task's mean plus its residuals scaled by sqrt(n / (n - 1))
  (Davison & Hinkley 1997, sec. 3.3, adjusted residuals), whose bootstrap variance is the unbiased one;
- a percentile interval has normal tails, too short with few degrees of freedom: its half-widths are
  widened by t_df / z (df = the within-task degrees of freedom, tasks x (runs - 1)), which turns the
  interval of a mean into the stratified Student-t one.

This is the one interval method of the reports: tables.md's aggregates and P(X > Y), summary.json and
the claims ledger's paired effects (sdmb/reports/effects.py) all use `adjusted` and `widened`.

Scores are on the normalised 0-100 scale, so the optimality gap uses gamma = 100 (rliable's
default gamma = 1 assumes 0-1 scores and would clip every score above 1).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from rliable import metrics as rly
from scipy.stats import norm
from scipy.stats import t as student_t
from scipy.stats import trim_mean

from sdmb.reports.collect import order_methods

CONFIDENCE = 0.95
GAMMA = 100.0  # optimality-gap threshold on the 0-100 normalised scale
DEFAULT_REPS = 2000
DEFAULT_SEED = 0
# Methods the aggregate compares on one common set of tasks (the paper's main comparison).
CORE_METHODS = ("bc", "dt", "pssa", "sdmb")
DEFAULT_PAIRS = (("sdmb", "pssa"), ("sdmb", "dt"), ("sdmb", "sdmb-noentropy"))


@dataclass(frozen=True)
class Summary:
    """Mean and standard deviation over seeds (population std, ddof 0, as numpy and D4RL papers)."""

    mean: float
    std: float
    n: int


def summarize(values: Sequence[float]) -> Summary | None:
    values = np.asarray(list(values), dtype=float)
    if values.size == 0:
        return None
    return Summary(float(values.mean()), float(values.std()), int(values.size))


def t_interval(values) -> tuple[float, float, float]:
    """(mean, low, high): a 95% Student-t interval over seeds; one seed gives no interval (nan bounds)."""
    values = np.asarray([v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))], float)
    if values.size == 0:
        return (math.nan, math.nan, math.nan)
    mean = float(values.mean())
    if values.size < 2:
        return (mean, math.nan, math.nan)
    half = float(student_t.ppf(0.5 + CONFIDENCE / 2, values.size - 1) * values.std(ddof=1) / math.sqrt(values.size))
    return (mean, mean - half, mean + half)


@dataclass(frozen=True)
class Interval:
    """A point estimate with its bootstrap confidence interval."""

    point: float
    low: float
    high: float


# Each aggregate: (rliable's estimator for the point estimate, the same statistic over a batch of
# score matrices [reps, runs, tasks] -> [reps] for the bootstrap).
def _iqm_batch(x: np.ndarray) -> np.ndarray:
    return trim_mean(x.reshape(len(x), -1), proportiontocut=0.25, axis=1)


AGGREGATES: dict[str, tuple[Callable[[np.ndarray], float], Callable[[np.ndarray], np.ndarray]]] = {
    "IQM": (rly.aggregate_iqm, _iqm_batch),
    "Mean": (rly.aggregate_mean, lambda x: x.mean(axis=1).mean(axis=1)),
    "Median": (rly.aggregate_median, lambda x: np.median(x.mean(axis=1), axis=1)),
    "Optimality gap": (
        lambda s: rly.aggregate_optimality_gap(s, gamma=GAMMA),
        lambda x: GAMMA - np.minimum(x, GAMMA).reshape(len(x), -1).mean(axis=1),
    ),
}


def improvement_batch(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) averaged over tasks for batches x [reps, n, tasks], y [reps, m, tasks].

    The Mann-Whitney U statistic over n*m pairs, ties counting one half: what
    rliable.metrics.probability_of_improvement computes with scipy.
    """
    greater = (x[:, :, None, :] > y[:, None, :, :]).mean(axis=(1, 2))  # [reps, tasks]
    ties = (x[:, :, None, :] == y[:, None, :, :]).mean(axis=(1, 2))
    return (greater + 0.5 * ties).mean(axis=1)


def adjusted(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Runs as their task's mean plus residuals scaled by sqrt(n / (n - 1)) along `axis` (n < 2: as they are)."""
    values = np.asarray(values, dtype=float)
    n = values.shape[axis]
    if n < 2:
        return values
    mean = values.mean(axis=axis, keepdims=True)
    return mean + math.sqrt(n / (n - 1)) * (values - mean)


def widened(point: float, replicates: np.ndarray, df: int, bounds: tuple[float, float] | None = None,
            size: float = CONFIDENCE) -> Interval:
    """The percentile interval of `replicates` about `point`, its half-widths times t_df / z (df < 1: no interval)."""
    if df < 1:
        return Interval(float(point), math.nan, math.nan)
    tail = 100 * (1 - size) / 2
    low, high = np.percentile(replicates, [tail, 100 - tail])
    factor = float(student_t.ppf(0.5 + size / 2, df) / norm.ppf(0.5 + size / 2))
    low, high = point - factor * (point - low), point + factor * (high - point)
    if bounds is not None:
        low, high = max(bounds[0], low), min(bounds[1], high)
    return Interval(float(point), float(low), float(high))


def _resample(scores: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """Stratified bootstrap of the adjusted runs: resampled with replacement within each task. [reps, runs, tasks]"""
    runs, tasks = scores.shape
    rows = rng.integers(0, runs, size=(reps, runs, tasks))
    return adjusted(scores)[rows, np.arange(tasks)]


def _df(scores: np.ndarray) -> int:
    runs, tasks = scores.shape
    return tasks * (runs - 1)


def interval_estimates(scores: np.ndarray, reps: int = DEFAULT_REPS, seed: int = DEFAULT_SEED) -> dict[str, Interval]:
    """Every aggregate of one method's scores [runs, tasks] with its 95% stratified-bootstrap CI."""
    scores = np.asarray(scores, dtype=float)
    samples = _resample(scores, reps, np.random.default_rng(seed))
    return {name: widened(point(scores), batch(samples), _df(scores)) for name, (point, batch) in AGGREGATES.items()}


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int = DEFAULT_REPS, seed: int = DEFAULT_SEED) -> Interval:
    """P(X > Y) with rliable's CI: the runs of X and of Y resampled independently within each task."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    rng = np.random.default_rng(seed)
    replicates = improvement_batch(_resample(x, reps, rng), _resample(y, reps, rng))
    return widened(rly.probability_of_improvement(x, y), replicates, min(_df(x), _df(y)), bounds=(0.0, 1.0))


def performance_profile(scores: np.ndarray, taus: np.ndarray, reps: int = DEFAULT_REPS, seed: int = DEFAULT_SEED):
    """rliable's score distribution: the fraction of runs (over all tasks) scoring above each tau.

    Returns (profile [taus], lower [taus], upper [taus]).
    """
    scores = np.asarray(scores, dtype=float)
    taus = np.asarray(taus, dtype=float)
    profile = (scores.reshape(-1)[None, :] > taus[:, None]).mean(axis=1)
    samples = _resample(scores, reps, np.random.default_rng(seed)).reshape(reps, -1)
    replicates = np.stack([(samples > tau).mean(axis=1) for tau in taus], axis=1)  # [reps, taus]
    tail = 100 * (1 - CONFIDENCE) / 2
    low, high = np.percentile(replicates, [tail, 100 - tail], axis=0)
    return profile, low, high


@dataclass
class Aggregates:
    """Aggregate statistics of one protocol over one common set of tasks."""

    protocol: str
    tasks: list[str]
    runs_per_task: dict[str, int]  # method -> seeds used per task (the fewest any task has)
    estimates: dict[str, dict[str, Interval]]  # method -> aggregate name -> interval
    improvement: dict[tuple[str, str], Interval]  # (x, y) -> P(X > Y)
    profiles: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # method -> (profile, low, high)
    taus: np.ndarray
    excluded: dict[str, str] = field(default_factory=dict)  # method -> why it is not aggregated
    dropped: dict[str, str] = field(default_factory=dict)  # task -> why it is not a common task

    @property
    def methods(self) -> list[str]:
        return list(self.estimates)


def score_matrices(scores: pd.DataFrame, protocol: str):
    """Per method a [runs, tasks] matrix over the tasks every compared method has run.

    The common tasks are those on which every core method (BC, DT, PSSA, SDMB) that ran at all
    has a run; another method is aggregated only if it covers them too. A task with more seeds
    than another contributes its lowest-numbered seeds, so the matrix is rectangular.

    Returns (tasks, {method: matrix}, {method: why excluded}, {task: why dropped}).
    """
    frame = scores[scores["protocol"] == protocol]
    methods = order_methods(frame["method"].unique())
    tasks_of = {m: set(frame.loc[frame["method"] == m, "task"]) for m in methods}
    core = [m for m in methods if m in CORE_METHODS] or methods
    common = set.intersection(*(tasks_of[m] for m in core)) if core else set()
    tasks = [t for t in dict.fromkeys(frame["task"]) if t in common]
    dropped = {
        t: "no run of " + ", ".join(m for m in core if t not in tasks_of[m])
        for t in dict.fromkeys(frame["task"]) if t not in common
    }
    matrices, excluded = {}, {}
    for method in methods:
        if not common or not common <= tasks_of[method]:
            excluded[method] = f"ran on {len(tasks_of[method] & common)} of the {len(common)} common tasks"
            continue
        per_task = [frame[(frame["method"] == method) & (frame["task"] == t)].sort_values("seed")["score"].to_numpy() for t in tasks]
        runs = min(len(v) for v in per_task)
        matrices[method] = np.stack([v[:runs] for v in per_task], axis=1)
    return tasks, matrices, excluded, dropped


def compute_aggregates(
    scores: pd.DataFrame,
    protocol: str,
    reps: int = DEFAULT_REPS,
    seed: int = DEFAULT_SEED,
    pairs: Sequence[tuple[str, str]] = DEFAULT_PAIRS,
    taus: np.ndarray | None = None,
) -> Aggregates:
    """IQM, mean, median and optimality gap per method, P(X > Y) per pair, performance profiles.

    Every bootstrap starts from the same seed, so a method's interval does not depend on which
    other methods ran.
    """
    tasks, matrices, excluded, dropped = score_matrices(scores, protocol)
    if taus is None:
        top = max([GAMMA] + [float(m.max()) for m in matrices.values()])
        taus = np.linspace(0.0, np.ceil(top / 10) * 10, 101)
    estimates = {m: interval_estimates(s, reps, seed) for m, s in matrices.items()}
    improvement = {
        (x, y): probability_of_improvement(matrices[x], matrices[y], reps, seed)
        for x, y in pairs
        if x in matrices and y in matrices
    }
    profiles = {m: performance_profile(s, taus, reps, seed) for m, s in matrices.items()}
    runs = {m: int(s.shape[0]) for m, s in matrices.items()}
    return Aggregates(protocol, tasks, runs, estimates, improvement, profiles, taus, excluded, dropped)


def per_task_summaries(scores: pd.DataFrame) -> Mapping[tuple[str, str, str], Summary]:
    """(task, method, protocol) -> mean and std over seeds."""
    out = {}
    for (task, method, protocol), group in scores.groupby(["task", "method", "protocol"], sort=False):
        out[(task, method, protocol)] = summarize(group["score"])
    return out
