"""Paired effects and the reports' one interval method: exact where they can be, calibrated where they cannot."""

import math

import numpy as np
import pytest
from scipy.stats import t as student_t

from sdmb.reports.effects import holm, paired_effect
from sdmb.reports.statistics import interval_estimates


def test_the_sign_flip_p_is_exact_for_few_pairs():
    # four pairs all favouring SDMB: 2 of the 16 sign patterns are as extreme (two-sided)
    effect = paired_effect({"a": ([2, 3], [1, 1]), "b": ([5, 6], [4, 4])})
    assert effect.p == pytest.approx(2 / 16)
    assert effect.point == pytest.approx(1.5) and effect.pairs == 4 and effect.tasks == 2


def test_tasks_weigh_the_same_whatever_their_seeds():
    effect = paired_effect({"a": ([1, 1, 1, 1], [0, 0, 0, 0]), "b": ([3, 3], [0, 0])})
    assert effect.point == pytest.approx(2.0)


def _stratified_t_halfwidth(differences: np.ndarray) -> float:
    tasks, seeds = differences.shape
    var = (differences.var(axis=1, ddof=1) / seeds).sum() / tasks ** 2
    return float(student_t.ppf(0.975, tasks * (seeds - 1)) * math.sqrt(var))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_interval_matches_the_stratified_t_interval_at_three_seeds(seed):
    rng = np.random.default_rng(seed)
    ours, other = rng.normal(5, 3, size=(9, 3)), rng.normal(0, 3, size=(9, 3))
    effect = paired_effect({str(t): (ours[t], other[t]) for t in range(9)}, reps=20_000)
    ratio = (effect.high - effect.low) / 2 / _stratified_t_halfwidth(ours - other)
    assert 0.88 < ratio < 1.12  # an uncorrected percentile bootstrap comes out ~0.77 here (sqrt(2/3) x z/t)


def test_the_aggregate_intervals_use_the_same_correction():
    rng = np.random.default_rng(3)
    scores = rng.normal(50, 5, size=(3, 9))
    mean = interval_estimates(scores, reps=20_000)["Mean"]
    half = student_t.ppf(0.975, 18) * math.sqrt((scores.var(axis=0, ddof=1) / 3).sum() / 81)
    assert 0.88 < (mean.high - mean.low) / 2 / half < 1.12


def test_relative_effects_are_percentages_of_the_others_mean():
    effect = paired_effect({"e": ([0.5, 0.51, 0.49], [1.0, 1.01, 0.99])}, relative=True)
    assert effect.point == pytest.approx(-50, abs=0.1) and effect.relative
    assert effect.low < -50 < effect.high


def test_seeds_for_power_grow_as_the_effect_shrinks():
    effect = paired_effect({str(t): (np.array([1.0, 2.0, 3.0]) + t, np.array([0.0, 0.5, 1.0]) + t) for t in range(4)})
    small, large = effect.seeds_for_power(0.1), effect.seeds_for_power(5.0)
    assert small > large >= 2 and effect.seeds_for_power(None) is None


def test_one_seed_gives_no_interval():
    effect = paired_effect({"a": ([1], [0]), "b": ([2], [0])})
    assert math.isnan(effect.low) and effect.seeds_for_power(1.0) is None


def test_holm_is_step_down_and_monotone():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5]) == [0.5]
