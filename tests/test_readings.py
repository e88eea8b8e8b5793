"""SDMB's readings of the paper (docs/SDMB.md) as methods of their own, and how the tables pair them."""

import pytest

from sdmb.core.errors import UserError
from sdmb.method.bottleneck import SDMBReturnToGoConfig, SDMBReturnToGoNoEntropyConfig
from sdmb.reports.readings import ablation_of, comparison_pairs, is_reading, readings
from sdmb.reports.tables import ABLATION_METHODS, ablation_methods


def test_both_readings_of_r_t_are_methods_and_their_variants_are_readings_too():
    assert readings(["bc", "pssa", "sdmb", "sdmb-rtg", "sdmb-noentropy", "sdmb@train_neurons=false"]) == [
        "sdmb", "sdmb-rtg", "sdmb@train_neurons=false"]
    assert not is_reading("sdmb-noentropy") and not is_reading("pssa") and not is_reading("unknown-plugin")
    assert ablation_of("sdmb") == "sdmb-noentropy" and ablation_of("sdmb-rtg") == "sdmb-rtg-noentropy"
    assert ablation_of("sdmb-rtg@train_neurons=false") == "sdmb-rtg-noentropy@train_neurons=false"
    assert ablation_of("pssa") is None


def test_a_named_reading_refuses_settings_that_break_its_name():
    with pytest.raises(UserError, match=r"sdmb-rtg is SDMB with R_t read as the return-to-go .*remove reward_target"):
        SDMBReturnToGoConfig(reward_target="reward")
    with pytest.raises(UserError, match="sdmb-rtg-noentropy"):
        SDMBReturnToGoNoEntropyConfig(lam=0.01)


def test_table_3_pairs_each_reading_with_its_ablation_then_pssa():
    methods = ["bc", "dt", "pssa", "sdmb", "sdmb-rtg", "sdmb-noentropy", "sdmb-rtg-noentropy"]
    assert ablation_methods(methods) == ["sdmb", "sdmb-noentropy", "sdmb-rtg", "sdmb-rtg-noentropy", "pssa"]
    assert ablation_methods(["bc", "pssa", "sdmb"]) == list(ABLATION_METHODS)  # no ablation planned: the paper's three


def test_the_readings_footnote_names_what_each_run_recorded():
    from sdmb.reports.tables import reading_notes

    class Run:
        ok = True

        def __init__(self, method, model):
            self.method, self.metrics = method, {"config": {"model": model}}

    runs = [Run("sdmb", {"reward_target": "return_to_go"}), Run("sdmb-rtg", {"reward_target": "return_to_go"}),
            Run("sdmb@reward_target=reward@train_neurons=true", {"reward_target": "reward", "train_neurons": True})]
    [note] = reading_notes(runs, ["pssa", "sdmb", "sdmb@reward_target=reward@train_neurons=true"])
    assert "SDMB: R_t = return-to-go, fixed neuron parameters" in note  # the run's own record, not the name
    assert "sdmb@reward_target=reward@train_neurons=true: R_t = per-step reward r_t, trained neuron parameters" in note
    assert "R=RTG" not in note  # a reading the table does not show is not named
    assert reading_notes(runs, ["bc", "pssa"]) == []


def test_each_reading_is_compared_with_pssa_dt_and_its_own_ablation():
    methods = ["bc", "dt", "pssa", "sdmb", "sdmb-rtg", "sdmb-noentropy", "sdmb-rtg-noentropy"]
    assert comparison_pairs(methods) == [("sdmb", "pssa"), ("sdmb", "dt"), ("sdmb", "sdmb-noentropy"),
                                         ("sdmb-rtg", "pssa"), ("sdmb-rtg", "dt"), ("sdmb-rtg", "sdmb-rtg-noentropy")]


def test_every_profiles_sdmb_is_the_paper_as_written_and_sdmb_rtg_the_return_to_go_reading():
    """One meaning per name (issue 40): `sdmb` resolves to R_t = the per-step reward with trained neuron
    parameters in every profile that runs it, as in the frozen profile; `sdmb-rtg` to the return-to-go reading."""
    import yaml

    from sdmb.pipeline.config import get_profile, training_settings
    from sdmb.reports.readings import reading_label

    params = yaml.safe_load(open("params.yaml"))
    frozen = params["paths"]["frozen_profile"]
    expected = {name: reading_label(training_settings(params, get_profile(params, frozen), name)["model"])
                for name in ("sdmb", "sdmb-rtg")}
    assert expected == {"sdmb": "R_t = per-step reward r_t, trained neuron parameters",
                        "sdmb-rtg": "R_t = return-to-go, trained neuron parameters"}
    seen = set()
    for name in params["profiles"]:
        profile = get_profile(params, name)
        for method in set(profile.methods) & set(expected) | {m for m in profile.methods if m.startswith("sdmb-noentropy")}:
            base = "sdmb" if method.startswith("sdmb-noentropy") else method
            model = training_settings(params, profile, method)["model"]
            assert reading_label(model) == expected[base], (name, method)
            seen.add(name)
    assert {"smoke", "quick", "paper", "paper-mini", "sensitivity", "noise", frozen} <= seen
