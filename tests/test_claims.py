"""The claims ledger: paired effects with a stratified interval and a Holm-corrected p decide each verdict."""

import numpy as np
import pandas as pd

from sdmb.reports.claims import (AS_STATED, CONTRADICTED, INCONCLUSIVE, NOT_TESTED, SUPPORTED, Source, _overall,
                                 ledger, reading_label, render_claims)
from sdmb.reports.findings import Point, apart
from sdmb.reports.statistics import t_interval

DEFAULTS = {"sdmb": {"reward_target": "return_to_go"}, "sdmb-noentropy": {"reward_target": "return_to_go"}}
TASKS = ("hopper-medium", "hopper-medium-replay", "walker2d-medium", "walker2d-medium-replay")
SEEDS = 3


def _frame(offsets: dict[str, float], tasks=TASKS, energy: dict[str, float] | None = None, seed_spread=20.0,
           noise=0.5) -> pd.DataFrame:
    """Runs whose score is a task level + a seed effect shared by every method + the method's offset + noise:
    the seed effect makes the methods' intervals overlap while their paired differences stay tight."""
    rng = np.random.default_rng(0)
    seed_effect = rng.normal(0, seed_spread, size=(len(tasks), SEEDS))
    rows = []
    for method, offset in offsets.items():
        for i, task in enumerate(tasks):
            for seed in range(SEEDS):
                score = 50 + 5 * i + seed_effect[i, seed] + offset + rng.normal(0, noise)
                rows.append({"task": task, "parent_task": task, "method": method, "seed": seed, "data_noise": "",
                             "eval_obs_noise": 0.0, "score_last": score, "score_best": score + 1,
                             "energy_uj": (energy or {}).get(method, 1.0) * (1 + rng.normal(0, 0.01))})
    return pd.DataFrame(rows)


def _verdicts(found, key):
    return {(m.reading, m.protocol): m.verdict for m in found[key]}


def test_the_paired_effect_decides_where_the_seed_intervals_overlap():
    frame = _frame({"sdmb": 3.0, "pssa": 0.0, "dt": 0.0})
    per_seed = {m: Point(m, *t_interval(frame[frame["method"] == m].groupby("seed")["score_last"].mean()))
                for m in ("sdmb", "pssa")}
    assert not apart(per_seed["sdmb"], per_seed["pssa"])  # the old rule's "inconclusive"
    found = ledger([Source("t", "t.md", frame)], DEFAULTS)
    rtg = reading_label(DEFAULTS["sdmb"])
    assert _verdicts(found, "mujoco-vs-pssa") == {(rtg, "last"): SUPPORTED, (rtg, "best"): SUPPORTED}
    effect = found["mujoco-vs-pssa"][0].effect
    assert effect.low < 3.0 < effect.high and effect.tasks == 4 and effect.seeds_per_task == 3
    assert _overall(found["adroit-vs-pssa"]) == NOT_TESTED  # no Adroit task in any source
    assert found["entropy"] == []  # no ablation runs


def test_an_effect_on_the_other_side_contradicts_and_one_short_of_the_claim_contradicts_it_as_stated():
    frame = _frame({"sdmb": -8.0, "pssa": 0.0, "sdmb-noentropy": -4.0})
    found = ledger([Source("t", "t.md", frame)], DEFAULTS)
    assert set(_verdicts(found, "mujoco-vs-pssa").values()) == {CONTRADICTED}
    assert set(_verdicts(found, "entropy").values()) == {CONTRADICTED}  # SDMB 4 below its ablation, claimed 5.9 above


def test_an_undecided_effect_short_of_the_claimed_size_is_contradicted_as_stated_else_inconclusive():
    frame = _frame({"sdmb": 0.0, "sdmb-noentropy": 0.0, "dt": 0.0}, noise=0.0)
    swing = np.tile([6.0, -6.0, 0.5], len(TASKS))  # SDMB - DT: +0.17 on average, spread +-6 over the seeds
    frame.loc[frame["method"] == "dt", ["score_last", "score_best"]] -= swing[:, None]
    near = np.tile([0.3, -0.3, 0.1], len(TASKS))  # SDMB - its ablation: ~0 with a tight spread
    frame.loc[frame["method"] == "sdmb-noentropy", ["score_last", "score_best"]] -= near[:, None]
    found = ledger([Source("t", "t.md", frame)], DEFAULTS)
    assert set(_verdicts(found, "mujoco-vs-dt").values()) == {INCONCLUSIVE}  # the claimed +0.7 is inside
    assert set(_verdicts(found, "entropy").values()) == {AS_STATED}  # the claimed +5.9 is far above


def test_each_reading_is_measured_apart_and_a_coefficient_sweep_is_not_a_reading():
    frame = _frame({"sdmb": -30.0, "sdmb@reward_target=reward": 10.0, "sdmb@beta=0.1": 50.0, "pssa": 0.0})
    found = ledger([Source("t", "t.md", frame)], DEFAULTS)
    verdicts = _verdicts(found, "mujoco-vs-pssa")
    assert verdicts[("R_t = return-to-go, fixed neuron parameters", "last")] == CONTRADICTED
    assert verdicts[("R_t = per-step reward r_t, fixed neuron parameters", "last")] == SUPPORTED
    assert len(verdicts) == 4  # two readings x two protocols: beta=0.1 is a setting, not a reading
    assert "contradicted" in _overall(found["mujoco-vs-pssa"]) and "supported" in _overall(found["mujoco-vs-pssa"])


def test_the_energy_claim_needs_lower_energy_and_its_size():
    halved = _frame({"sdmb": 0.0, "pssa": 0.0}, tasks=("hopper-medium-replay",) * 1, energy={"sdmb": 0.5, "pssa": 1.0})
    found = ledger([Source("t", "t.md", halved)], DEFAULTS)
    [m] = found["energy"]
    assert abs(m.effect.point + 50) < 2 and m.effect.relative
    assert "-50." in render_claims(found, "t") or "-49." in render_claims(found, "t")
    same = _frame({"sdmb": 0.0, "pssa": 0.0}, tasks=("hopper-medium-replay",), energy={"sdmb": 1.01, "pssa": 1.0})
    [m] = ledger([Source("t", "t.md", same)], DEFAULTS)["energy"]
    assert m.verdict == AS_STATED  # +1% against the claimed -49.7%: its size is ruled out


def test_a_baseline_below_its_published_level_is_named_in_the_line():
    frame = _frame({"sdmb": 3.0, "pssa": -30.0})  # PSSA near 25-40 against the paper's 58-99 on these tasks
    found = ledger([Source("t", "t.md", frame)], DEFAULTS)
    text = render_claims(found, "t")
    assert all(m.baseline_level is not None and m.baseline_level < 90 for m in found["mujoco-vs-pssa"])
    assert "below its published level" in text and "seeds per task for 80% power" in text
    assert "Holm" in text
    assert "budget ladder" not in text  # no ladder committed: nothing to point to
    assert "[budget ladder](studies/ladder/budget.md)" in render_claims(found, "t", "studies/ladder/budget.md")


def test_the_first_source_that_measures_a_reading_is_the_one_shown():
    own = Source("own", "tables.md", _frame({"sdmb": -30.0, "pssa": 0.0}))
    study = Source("study", "s.md", _frame({"sdmb": 30.0, "sdmb@reward_target=reward": 10.0, "pssa": 0.0}))
    found = ledger([own, study], DEFAULTS)
    assert {(m.source, m.reading.split(",")[0]) for m in found["mujoco-vs-pssa"]} == {
        ("own", "R_t = return-to-go"), ("study", "R_t = per-step reward r_t")}
    assert "[1] [own](tables.md); [2] [study](s.md)" in render_claims(found, "t")


def test_a_study_is_read_with_the_settings_its_own_runs_had_not_the_trees():
    """A study made on quick's data, where `sdmb` was R_t = return-to-go, keeps that reading after the frozen
    profile's `sdmb` became the per-step reward one (its source.json records its runs' models)."""
    tree = {"sdmb": {"reward_target": "reward", "train_neurons": True}}
    study = Source("noise study", "n.md", _frame({"sdmb": 30.0, "pssa": 0.0}),
                   models={"sdmb": {"reward_target": "return_to_go"}})
    found = ledger([study], tree)
    assert {m.reading for m in found["mujoco-vs-pssa"]} == {"R_t = return-to-go, fixed neuron parameters"}
    unrecorded = Source("old study", "o.md", study.frame)
    assert {m.reading for m in ledger([unrecorded], tree)["mujoco-vs-pssa"]} == {
        "R_t = per-step reward r_t, trained neuron parameters"}
