"""Method variants (sdmb/models/variants.py): parsing, settings, sweeps, stamps, DVC stage names, the Snakemake plan."""

import json
import re
import subprocess
from pathlib import Path

import pytest

from sdmb.core.errors import UserError
from sdmb.core.layout import Paths
from sdmb.models.methods import get_method
from sdmb.models.variants import format_value, make_name, parse
from sdmb.pipeline.config import get_profile, load_params, run_settings
from sdmb.pipeline.dvc_stages import dvc_stages
from sdmb.pipeline.jobs import Graph
from sdmb.pipeline.stages import plan

REPO = Path(__file__).resolve().parents[1]
PARAMS = load_params(REPO / "params.yaml")
SENSITIVITY = get_profile(PARAMS, "sensitivity")
SWEPT = [
    "sdmb@beta=0", "sdmb@beta=0.001", "sdmb@beta=0.1", "sdmb@beta=1",
    "sdmb@lam=0", "sdmb@lam=0.01", "sdmb@lam=0.1",
    "sdmb@reward_weight=0", "sdmb@reward_weight=0.1",
    "sdmb@reward_target=return_to_go",  # the default is the paper as written, R_t = the reward
    "sdmb@bottleneck_layer=blocks.-1.attn.attn_lif", "sdmb@bottleneck_layer=blocks.-1.attn.q_lif",
]


def test_names_parse_with_yaml_typing():
    assert parse("sdmb").changes == () and not parse("sdmb").is_variant
    variant = parse("sdmb@beta=0.1@reward_target=reward@bottleneck_tokens=null")
    assert variant.base == "sdmb"
    assert variant.changes == (("beta", 0.1), ("reward_target", "reward"), ("bottleneck_tokens", None))
    assert isinstance(parse("sdmb@lam=1.0e-05").changes[0][1], float)
    assert variant.label == "beta=0.1, reward_target=reward, bottleneck_tokens=null"


@pytest.mark.parametrize("value", [0.1, 1e-05, 0.001, 1, 0, "reward", True, None, 2.5e-7])
def test_a_generated_name_reads_back_as_its_value(value):
    assert parse(make_name("sdmb", [("beta", value)])).changes == (("beta", value),)
    assert "{" not in format_value(value)


@pytest.mark.parametrize("name, words", [
    ("sdmb@beta", "malformed part 'beta'"),
    ("sdmb@bottleneck_layer=blocks.{last}.attn.q_lif", "blocks.-1"),
    ("sdmb@Beta=1", "malformed"),
    ("sdmb@beta=1@beta=2", "sets 'beta' twice"),
])
def test_malformed_names_are_refused_in_one_sentence(name, words):
    with pytest.raises(UserError, match=re.escape(words)):
        parse(name)


def test_a_variant_is_built_by_its_base_method():
    assert get_method("sdmb@beta=0.1") is get_method("sdmb")
    with pytest.raises(UserError, match="unknown method 'nosuch'"):
        get_method("nosuch@beta=1")


def test_settings_are_the_bases_under_the_profile_with_the_named_changes():
    base = run_settings(PARAMS, SENSITIVITY, "sdmb")
    variant = run_settings(PARAMS, SENSITIVITY, "sdmb@beta=0")
    assert variant["model"]["beta"] == 0.0 and isinstance(variant["model"]["beta"], float)  # stays a float
    assert {k: v for k, v in variant["model"].items() if k != "beta"} == {k: v for k, v in base["model"].items() if k != "beta"}
    assert variant["model"]["embed_dim"] == 64  # the profile's CPU size, as the base
    assert run_settings(PARAMS, SENSITIVITY, "pssa@lr=0.001")["train"]["lr"] == 0.001  # a trainer setting
    assert run_settings(PARAMS, SENSITIVITY, "sdmb@reward_target=reward")["model"]["reward_target"] == "reward"


def test_an_unknown_setting_names_the_base_methods_settings():
    with pytest.raises(UserError) as error:
        run_settings(PARAMS, SENSITIVITY, "sdmb@gamma=0.5")
    message = str(error.value)
    assert "'gamma', which is not a setting of 'sdmb'" in message and "beta" in message and "lr" in message
    assert message.count(".") >= 1 and "\n" not in message


def test_the_sensitivity_profile_expands_one_setting_at_a_time():
    assert SENSITIVITY.methods == ("pssa", "sdmb", *SWEPT)  # the defaults' values are `sdmb` itself
    assert SENSITIVITY.energy_methods == SENSITIVITY.methods


def test_a_method_listed_and_swept_is_refused():
    params = {**PARAMS, "profiles": {**PARAMS["profiles"],
                                     "twice": {**PARAMS["profiles"]["sensitivity"], "methods": ["sdmb", "sdmb@beta=0"]}}}
    with pytest.raises(UserError, match="twice"):
        get_profile(params, "twice")


def test_each_variant_has_its_own_settings_stamp():
    """Its name holds what it changes (sdmb/models/variants.py): its stamp holds the keys its base method reads."""
    paths = Paths.for_profile(PARAMS, SENSITIVITY.name)
    stamps = Graph(PARAMS, SENSITIVITY, paths, plan(SENSITIVITY, paths)).stamps()
    assert {f"train-{m}" for m in SENSITIVITY.methods} <= set(stamps)
    assert stamps["train-sdmb@beta=0"] == stamps["train-sdmb"] and "methods.sdmb" in stamps["train-sdmb@beta=0"]


def test_variant_folders_never_meet_the_base_methods():
    paths = Paths.for_profile(PARAMS, SENSITIVITY.name)
    folders = {paths.checkpoint_dir("hopper-medium", m, 0) for m in SENSITIVITY.methods}
    assert len(folders) == len(SENSITIVITY.methods)


def test_dvc_stage_names_keep_to_dvcs_characters():
    paths = Paths.for_profile(PARAMS, SENSITIVITY.name)
    stages = dvc_stages(PARAMS, SENSITIVITY, paths)["stages"]
    assert all(re.fullmatch(r"[A-Za-z0-9_-]+", name) for name in stages)  # '@' is DVC's foreach separator
    train = stages["train-hopper-medium-sdmb_beta_0_1-seed0"]  # "@", "=", "." become "_"
    assert train["cmd"].endswith("train hopper-medium sdmb@beta=0.1 0")
    assert "methods.sdmb" in train["params"] and "sdmb/models/variants.py" in train["deps"]
    assert sum(name.startswith("train-") for name in stages) == 14 * 3


def test_snakemake_plans_every_variants_jobs(tmp_path):
    out = subprocess.run(["snakemake", "-n", "--quiet", "rules", "--config", "profile=sensitivity", f"root={tmp_path}"],
                         cwd=REPO, capture_output=True, text=True, check=True).stdout
    counts = dict(re.findall(r"^(\w+)\s+(\d+)$", out, re.M))
    runs = 14 * 3  # pssa, sdmb and 12 variants on hopper-medium, 3 seeds
    assert {k: int(counts[k]) for k in ("train", "evaluate", "energy", "dataset", "behaviour")} == {
        "train": runs, "evaluate": runs, "energy": runs, "dataset": 1, "behaviour": 1}


def _record(tmp_path, method: str, seed: int, score: float, beta: float):
    from sdmb.reports.collect import RunRecord

    log = [{"step": 100 * k, "action_loss": 0.3, "mi_input": 1.0 + beta, "reward_nll": 0.1, "entropy_z": 2.0 - beta}
           for k in range(1, 8)]
    metrics = {"last": {"normalized_mean": score}, "best": {"normalized_mean": score + 10}, "profile": "sensitivity",
               "evaluations": [], "train": {"log": log}, "protocol": {"targets": [3600.0]},
               "firing_rates": {"blocks.0.mlp.lif2": {"rate": 0.1 + beta}, "blocks.1.mlp.lif2": {"rate": 0.2}},
               "config": {"model": {"embed_dim": 64, "n_layer": 2, "context_length": 10, "time_steps": 4, "beta": beta},
                          "train": {"steps": 4000, "batch_size": 64}}}
    energy = {"components": {"total": 1.0 + beta}}
    return RunRecord("hopper-medium", method, seed, tmp_path / "m.json", tmp_path / "e.json", metrics, energy)


def test_the_sensitivity_report_puts_each_value_of_a_setting_in_order_beside_the_default(tmp_path):
    from sdmb.reports.sensitivity import build_sensitivity

    records = [_record(tmp_path, m, s, score + s, beta) for s in (0, 1, 2)
               for m, score, beta in (("pssa", 40.0, 0.0), ("sdmb", 20.0, 0.01), ("sdmb@beta=0", 30.0, 0.0),
                                      ("sdmb@beta=1", 5.0, 1.0), ("pssa@bf16=false", 50.0, 0.0))]
    written = build_sensitivity(records, tmp_path)
    text = (tmp_path / "sensitivity.md").read_text()
    assert "not the paper's scale" in text and "embed_dim 64" in text and "4000 training steps" in text
    rows = [line for line in text.splitlines() if line.startswith("| beta")]
    assert [r.split(" | ")[1] for r in rows] == ["0", "0.01 (default)", "1"]
    assert rows[0].split(" | ")[3].startswith("31.0 [")  # mean of 30, 31, 32 with its t-interval
    assert "| pssa | — | 3 | 41.0 [" in text
    assert "| pssa | bf16=false | 3 | 51.0 [" in text  # a variant of the reference is its own row, not on sdmb's axes
    assert not [line for line in text.splitlines() if line.startswith("| bf16")]
    import pandas as pd

    frame = pd.read_csv(tmp_path / "sensitivity.csv")
    assert len(frame) == 15 and set(frame["base_method"]) == {"pssa", "sdmb"}
    assert frame.loc[frame["method"] == "sdmb@beta=1", "mi_input"].iloc[0] == 2.0
    for stem in ("sensitivity-score-energy", "sensitivity-terms", "sensitivity-scatter", "sensitivity-firing-rates"):
        assert (tmp_path / "figures" / f"{stem}.png") in written and (tmp_path / "figures" / f"{stem}.png").exists()


def test_every_method_of_the_sensitivity_profile_builds_its_model():
    from sdmb.models.methods import Dims, build_config

    dims = Dims(11, 3, 1000)  # hopper's
    layers = set()
    for method in SENSITIVITY.methods:
        spec = get_method(method)
        model = spec.build(build_config(spec, run_settings(PARAMS, SENSITIVITY, method)["model"]), dims)
        layers.add(getattr(model, "bottleneck_layer", None))
    assert layers == {None, "blocks.1.mlp.lif2", "blocks.1.attn.attn_lif", "blocks.1.attn.q_lif"}



def test_the_findings_name_a_setting_that_meets_the_papers_claim(tmp_path):
    from sdmb.reports.sensitivity import build_sensitivity

    # sdmb@lam=0.1 scores above pssa with less energy (energy = 1 + beta in _record)
    records = [_record(tmp_path, m, s, score + s, beta) for s in (0, 1, 2)
               for m, score, beta in (("pssa", 40.0, 0.0), ("sdmb", 20.0, 0.01), ("sdmb@lam=0.1", 60.0, -0.5),
                                      ("sdmb@beta=0", 30.0, 0.0), ("sdmb@beta=1", 5.0, 1.0))]
    build_sensitivity(records, tmp_path)
    text = (tmp_path / "sensitivity.md").read_text()
    findings = text[text.index("## What the numbers say"):]
    assert "**beta**: score (last) from 6.0 at 1 to 31.0 at 0" in findings
    assert "on the means, the score falls as it grows" in findings and "the energy rises as it grows" in findings
    assert "Best on score (last): `lam=0.1`, 61.0 [" in findings
    assert "lowest energy: `lam=0.1`" in findings
    assert "is met, on the means, by `lam=0.1` at this scale" in findings


def test_a_published_study_is_copied_whole_and_linked_from_the_frozen_tables(tmp_path):
    from sdmb.core.errors import UserError
    from sdmb.core.layout import Paths
    from sdmb.reports.published import committed_studies, publish_study
    from sdmb.reports.sensitivity import build_sensitivity

    study, frozen = Paths(tmp_path / "out/sensitivity"), Paths(tmp_path / "frozen")
    with pytest.raises(UserError, match="has no study report"):
        publish_study(study, "sensitivity", frozen)
    records = [_record(tmp_path, m, s, 10.0 + s, beta) for s in (0, 1) for m, beta in (("sdmb", 0.01), ("sdmb@beta=0", 0.0))]
    build_sensitivity(records, study.results)
    (study.results / "figures/other-figure.png").write_bytes(b"not a study's")
    written = publish_study(study, "sensitivity", frozen)
    dest = frozen.study_dir("sensitivity")
    assert {p.relative_to(dest).as_posix() for p in written if p.is_file()} >= {
        "sensitivity.md", "sensitivity.csv", "source.json", "figures/sensitivity-scatter.png"}
    assert not (dest / "figures/other-figure.png").exists()
    assert committed_studies(frozen) == ["studies/sensitivity/sensitivity"]
    run = study.runs / "hopper-medium/sdmb@beta=0/seed0/metrics.json"  # each method's model as its runs recorded it
    run.parent.mkdir(parents=True)
    run.write_text(json.dumps({"config": {"model": {"beta": 0.0, "reward_target": "return_to_go"}}}))
    publish_study(study, "sensitivity", frozen, base="quick")
    source = json.loads((dest / "source.json").read_text())
    assert source["base"] == "quick" and source["models"] == {"sdmb@beta=0": {"beta": 0.0, "reward_target": "return_to_go"}}
    (dest / "stale.txt").write_text("from an earlier copy")
    publish_study(study, "sensitivity", frozen)
    assert not (dest / "stale.txt").exists()  # replaced whole
    with pytest.raises(UserError, match="is the frozen profile"):
        publish_study(frozen, "quick", frozen)


def test_a_report_without_a_plan_reads_a_variants_energy_as_its_base_methods():
    from sdmb.core.layout import Paths
    from sdmb.core.plan import Plan, PlannedRun
    from sdmb.reports.collect import expects_energy

    plan = Plan.discover(Paths(Path("nowhere")))
    assert expects_energy(plan, PlannedRun("hopper-medium", "sdmb@beta=0", 0))
    assert not expects_energy(plan, PlannedRun("hopper-medium", "bc", 0))


def test_a_setting_without_its_default_run_is_described_without_a_comparison():
    """The `readings` profile holds variants alone (sdmb@train_neurons=false, ...): its base runs are the mujoco tree's."""
    from sdmb.reports.findings import Point, _setting_sentence

    score = [Point("false", 68.7, 40.6, 96.8)]
    energy = [Point("false", 0.999, 0.944, 1.054)]
    sentence = _setting_sentence("train_neurons", score, energy, numeric=False)
    assert sentence.startswith("- **train_neurons**: score (last) from 68.7 at false to 68.7 at false")
    assert "no run of the default to compare with" in sentence


def test_a_published_study_is_linked_by_the_settings_its_variants_change_and_the_profile_it_was_made_on():
    from sdmb.reports.build import _study_title

    source = {"base": "mujoco", "models": {"pssa": {}, "sdmb@train_neurons=false": {}, "sdmb-rtg@train_neurons=false": {}}}
    assert _study_title("studies/readings/sensitivity", source) == (
        "SDMB's settings, one at a time: train_neurons (profile `readings`, on profile `mujoco`'s data and settings)")
    assert _study_title("sensitivity") == "SDMB's settings, one at a time"  # a report of this tree itself
