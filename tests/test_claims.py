"""The claims ledger: one stated rule turns the runs into a verdict per claim and per SDMB reading."""

import pandas as pd

from sdmb.reports.claims import (CONTRADICTED, INCONCLUSIVE, NOT_TESTED, SUPPORTED, Source, _overall, ledger,
                                 reading_label, render_claims)

DEFAULTS = {"sdmb": {"reward_target": "return_to_go"}, "sdmb-noentropy": {"reward_target": "return_to_go"}}


def _frame(scores: dict[str, list[float]], task="hopper-medium", energy: dict[str, list[float]] | None = None) -> pd.DataFrame:
    rows = [{"task": task, "parent_task": task, "method": method, "seed": seed, "data_noise": "", "eval_obs_noise": 0.0,
             "score_last": score, "score_best": score + 1, "energy_uj": (energy or {}).get(method, [None] * 3)[seed]}
            for method, values in scores.items() for seed, score in enumerate(values)]
    return pd.DataFrame(rows)


def _verdicts(found, key):
    return {(m.reading, m.protocol): m.verdict for m in found[key]}


def test_apart_intervals_decide_and_overlapping_ones_do_not():
    frame = _frame({"sdmb": [80, 81, 82], "pssa": [50, 51, 52], "dt": [70, 90, 80]})
    found = ledger([Source("t", "t.md", frame)], DEFAULTS)
    rtg = reading_label(DEFAULTS["sdmb"])
    assert _verdicts(found, "mujoco-vs-pssa") == {(rtg, "last"): SUPPORTED, (rtg, "best"): SUPPORTED}
    assert set(_verdicts(found, "mujoco-vs-dt").values()) == {INCONCLUSIVE}
    assert _overall(found["adroit-vs-pssa"]) == NOT_TESTED  # no Adroit task in any source
    assert found["entropy"] == []  # no ablation runs


def test_each_reading_is_measured_apart_and_a_coefficient_sweep_is_not_a_reading():
    frame = _frame({"sdmb": [10, 11, 12], "sdmb@reward_target=reward": [80, 81, 82], "sdmb@beta=0.1": [99, 99, 99],
                    "pssa": [50, 51, 52]})
    found = ledger([Source("t", "t.md", frame)], DEFAULTS)
    verdicts = _verdicts(found, "mujoco-vs-pssa")
    assert verdicts[("R_t = return-to-go, fixed neuron parameters", "last")] == CONTRADICTED
    assert verdicts[("R_t = per-step reward r_t, fixed neuron parameters", "last")] == SUPPORTED
    assert len(verdicts) == 4  # two readings x two protocols: beta=0.1 is a setting, not a reading
    assert "contradicted" in _overall(found["mujoco-vs-pssa"]) and "supported" in _overall(found["mujoco-vs-pssa"])


def test_lower_energy_is_what_the_energy_claim_needs():
    frame = _frame({"sdmb": [1, 1, 1], "pssa": [1, 1, 1]}, task="hopper-medium-replay",
                   energy={"sdmb": [0.50, 0.52, 0.51], "pssa": [1.00, 1.02, 0.98]})
    found = ledger([Source("t", "t.md", frame)], DEFAULTS)
    assert [m.verdict for m in found["energy"]] == [SUPPORTED]
    assert "(-49.0%)" in render_claims(found, "t")


def test_the_first_source_that_measures_a_reading_is_the_one_shown():
    own = Source("own", "tables.md", _frame({"sdmb": [10, 11, 12], "pssa": [50, 51, 52]}))
    study = Source("study", "s.md", _frame({"sdmb": [80, 81, 82], "sdmb@reward_target=reward": [60, 61, 62],
                                             "pssa": [50, 51, 52]}))
    found = ledger([own, study], DEFAULTS)
    assert {(m.source, m.reading.split(",")[0]) for m in found["mujoco-vs-pssa"]} == {
        ("own", "R_t = return-to-go"), ("study", "R_t = per-step reward r_t")}


def test_a_study_is_read_with_the_settings_its_own_runs_had_not_the_trees():
    """A study made on quick's data, where `sdmb` was R_t = return-to-go, keeps that reading after the frozen
    profile's `sdmb` became the per-step reward one (its source.json records its runs' models)."""
    tree = {"sdmb": {"reward_target": "reward", "train_neurons": True}}
    study = Source("noise study", "n.md", _frame({"sdmb": [80, 81, 82], "pssa": [50, 51, 52]}),
                   models={"sdmb": {"reward_target": "return_to_go"}})
    found = ledger([study], tree)
    assert {m.reading for m in found["mujoco-vs-pssa"]} == {"R_t = return-to-go, fixed neuron parameters"}
    unrecorded = Source("old study", "o.md", study.frame)
    assert {m.reading for m in ledger([unrecorded], tree)["mujoco-vs-pssa"]} == {
        "R_t = per-step reward r_t, trained neuron parameters"}
