"""params.yaml is checked whole before any work starts: types, ranges and unknown keys at every level,
each refused with one sentence naming the key's path. Keys and types come from the config dataclasses."""

import copy
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from sdmb.core.errors import UserError
from sdmb.pipeline.config import get_profile, load_params, validate_params

ROOT = Path(__file__).resolve().parents[1]
PARAMS = load_params(ROOT / "params.yaml")


def refused(edit) -> str:
    params = copy.deepcopy(PARAMS)
    edit(params)
    with pytest.raises(UserError) as caught:
        validate_params(params)
    return str(caught.value)


def test_the_committed_params_are_valid():
    validate_params(PARAMS)
    for name in PARAMS["profiles"]:
        get_profile(PARAMS, name)


@pytest.mark.parametrize("edit, message", [
    # wrong types
    (lambda p: p["profiles"]["smoke"]["train"].update(steps="abc"),
     "profiles.smoke.train.steps: expected a positive integer, got 'abc'."),
    (lambda p: p["profiles"]["smoke"]["train"].update(bf16="yes"), "profiles.smoke.train.bf16: expected true or false or 'auto', got 'yes'."),
    (lambda p: p["methods"]["dt"]["model"].update(n_layer=2.5), "methods.dt.model.n_layer: expected a positive integer, got 2.5"),
    (lambda p: p["profiles"]["quick"].update(seeds=[0, "one"]), "profiles.quick.seeds: expected a list of integers"),
    (lambda p: p["profiles"]["smoke"]["train"].update(lr="1e-4"), "write 1.0e-4"),  # YAML 1.1 reads 1e-4 as text
    (lambda p: p["methods"].update(bc=[1, 2]), "methods.bc: expected a mapping of settings"),
    (lambda p: p.update(device="gpu"), "device: expected 'auto', 'cpu', 'cuda' or 'cuda:<index>', got 'gpu'"),
    # out of range
    (lambda p: p["methods"]["bc"]["train"].update(lr=-1), "methods.bc.train.lr: expected a non-negative number, got -1."),
    (lambda p: p["methods"]["bc"]["train"].update(lr=0), "methods.bc.train: lr must be positive"),
    (lambda p: p["profiles"]["smoke"]["train"].update(eval_every=0), "profiles.smoke.train.eval_every: expected a positive integer, got 0"),
    (lambda p: p["profiles"]["smoke"]["train"].update(warmup_fraction=1.5), "profiles.smoke.train: warmup_fraction must be in [0, 1]"),
    (lambda p: p["energy"].update(e_ac_pj=float("inf")), "energy.e_ac_pj: expected a non-negative number, got inf"),
    (lambda p: p["generation"]["domains"]["pendulum"].update(medium_fraction=2.0), "generation.domains.pendulum: generation.medium_fraction"),
    (lambda p: p["profiles"]["quick"]["generation"]["domains"]["hopper"].update(total_timesteps=-5),
     "profiles.quick.generation.domains.hopper.total_timesteps: expected a positive integer, got -5"),
    (lambda p: p["methods"]["sdmb"]["model"].update(bottleneck_tokens=1), "methods.sdmb.model: SDMB's bottleneck_tokens"),
    (lambda p: p["profiles"]["smoke"].update(tasks=[]), "profiles.smoke.tasks: expected a non-empty list"),
    (lambda p: p["profiles"]["smoke"].update(seeds=[0, -1]), "profiles.smoke.seeds[1]: expected a non-negative integer, got -1"),
    # unknown keys, at every level
    (lambda p: p.update(profils={}), "profils: unknown key"),
    (lambda p: p["paths"].update(cache="x"), "paths.cache: unknown key"),
    (lambda p: p["paths"].update(profiles_root=3), "paths.profiles_root: expected a string, got 3"),
    (lambda p: p["paths"].update(frozen_profile="qick"), "paths.frozen_profile: 'qick' is not one of the profiles"),
    (lambda p: p["profiles"]["smoke"].update(step=3), "profiles.smoke.step: unknown key"),
    (lambda p: p["profiles"]["smoke"]["train"].update(stpes=3), "profiles.smoke.train.stpes: unknown key"),
    (lambda p: p["profiles"]["smoke"]["overrides"]["dt"]["model"].update(embed=3), "profiles.smoke.overrides.dt.model.embed: unknown key"),
    (lambda p: p["profiles"]["smoke"]["overrides"].update(cql={}), "profiles.smoke.overrides.cql: unknown method 'cql'"),
    (lambda p: p["methods"]["bc"].update(optim={}), "methods.bc.optim: unknown key (allowed here: model, train)"),
    (lambda p: p["generation"]["domains"].update(pendulm={}), "generation.domains.pendulm: not a domain"),
    (lambda p: p["energy"].update(e_mac=1.0), "energy.e_mac: unknown key"),
    (lambda p: p["profiles"]["smoke"]["evaluation"].update(episode=3), "profiles.smoke.evaluation.episode: unknown key"),
    (lambda p: p["profiles"]["smoke"].update(tasks=["hoper-medium"]), "profiles.smoke.tasks[0]: unknown task 'hoper-medium'"),
    (lambda p: p.update(profile="huge"), "profile: 'huge' is not one of the profiles"),
])
def test_a_bad_value_is_named_by_its_path(edit, message):
    assert message in refused(edit)


def test_keys_come_from_the_dataclasses(monkeypatch):
    """A field another change adds to TrainConfig is a valid key at once, with its type checked."""
    import sdmb.pipeline.config

    @dataclasses.dataclass
    class WithCompile(sdmb.pipeline.config.TrainConfig):
        compile: bool = False

    monkeypatch.setattr(sdmb.pipeline.config, "TrainConfig", WithCompile)
    params = copy.deepcopy(PARAMS)
    params["profiles"]["smoke"]["train"]["compile"] = True
    validate_params(params)
    params["profiles"]["smoke"]["train"]["compile"] = 3
    with pytest.raises(UserError, match=r"profiles\.smoke\.train\.compile: expected true or false, got 3"):
        validate_params(params)


def test_the_cli_refuses_a_malformed_params_file_in_one_sentence(tmp_path):
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["profiles"]["smoke"]["train"]["steps"] = "abc"
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    result = subprocess.run([sys.executable, "-m", "sdmb.cli", "--profile", "smoke", "plan"], cwd=tmp_path,
                            capture_output=True, text=True)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip() == "sdmb: error: profiles.smoke.train.steps: expected a positive integer, got 'abc'."


# ------------------------------------------------------------------------------------ the schema (issue 25)
def run_plan(tmp_path: Path, edit) -> subprocess.CompletedProcess:
    """`sdmb --profile smoke plan` on the repository's params.yaml after `edit`: the first thing a user runs."""
    params = copy.deepcopy(PARAMS)
    edit(params)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    return subprocess.run([sys.executable, "-m", "sdmb.cli", "--profile", "smoke", "plan"], cwd=tmp_path,
                          capture_output=True, text=True)


def test_only_a_growing_profile_may_be_left_without_tasks():
    """mujoco-next keeps its name once its tasks all joined mujoco: 1000-odd frozen runs' records name it."""
    params = copy.deepcopy(PARAMS)
    params["profiles"]["smoke-next"] = {"base": "smoke", "tasks": []}
    assert get_profile(params, "smoke-next").tasks == ()
    assert "only a profile growing its base (`base:`) is left without tasks" in refused(
        lambda p: p["profiles"]["smoke"].update(tasks=[]))


def test_an_evaluation_seed_of_zero_is_valid(tmp_path):
    """A range is what a field declares: evaluation.seed is a seed (>= 0), not a count that had to be >= 1."""
    result = run_plan(tmp_path, lambda p: p["profiles"]["quick"]["evaluation"].update(seed=0))
    assert result.returncode == 0, result.stderr
    params = load_params(tmp_path / "params.yaml")
    assert get_profile(params, "quick").settings.evaluation.seed == 0


@pytest.mark.parametrize("edit, message", [
    # a bad range, at the key's path (the evaluation cap was named at its section, the seed called a count)
    (lambda p: p["profiles"]["smoke"]["evaluation"].update(seed=-1),
     "profiles.smoke.evaluation.seed: expected a non-negative integer, got -1."),
    (lambda p: p["profiles"]["smoke"]["evaluation"].update(max_episode_steps=0),
     "profiles.smoke.evaluation.max_episode_steps: expected a positive integer or null, got 0."),
    # a bad type: every section of settings is "a mapping of settings"
    (lambda p: p["profiles"]["smoke"].update(train=[1]), "profiles.smoke.train: expected a mapping of settings, got [1]."),
    # an unknown key names the keys of its model
    (lambda p: p["energy"].update(e_mac=1.0),
     "energy.e_mac: unknown key (allowed here: e_ac_pj, e_mac_pj, episodes, max_steps); remove it or fix its spelling."),
])
def test_the_cli_names_a_fault_by_its_path_in_one_sentence(tmp_path, edit, message):
    result = run_plan(tmp_path, edit)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip() == f"sdmb: error: {message}"


def test_cross_field_checks_live_in_the_models():
    from pydantic import ValidationError

    from sdmb.core.schema import Params, ProfileSettings
    from sdmb.core.validation import validate

    twice = {"tasks": ["pendulum-medium"], "seeds": [0, 0], "methods": ["bc"]}
    with pytest.raises(ValidationError):
        ProfileSettings.model_validate(twice)
    with pytest.raises(UserError, match=r"^profiles\.x\.seeds: 0 is listed twice; list each once\.$"):
        validate(ProfileSettings, twice, "profiles.x")
    with pytest.raises(UserError, match=r"^paths\.frozen_profile: 'qick' is not one of the profiles"):
        validate(Params, {**PARAMS, "paths": {**PARAMS["paths"], "frozen_profile": "qick"}})


def test_the_stages_read_the_typed_settings_and_their_defaults():
    """Each default lives once, on its model: a profile that sets only some keys gets the rest from there."""
    from sdmb.core.schema import Energy, Evaluation

    assert get_profile(PARAMS, "smoke").settings.evaluation == Evaluation(episodes=5)
    assert Evaluation(episodes=5).seed == 10_000 and Evaluation().max_episode_steps is None
    assert validate_params({k: v for k, v in PARAMS.items() if k != "energy"}).energy == Energy()
    assert (Energy().e_mac_pj, Energy().e_ac_pj, Energy().episodes, Energy().max_steps) == (4.6, 0.9, 2, 200)


def test_resolved_settings_are_unchanged_for_every_profile_and_method():
    """run_settings / training_settings / generation_settings are hashed into stamps, checkpoints and
    metrics.json: for every profile they resolve to exactly what ebe45cc's hand-written validator let
    through (tests/data/resolved_settings.json, the ordered JSON's digests)."""
    import hashlib
    import json

    from sdmb.pipeline.config import generation_settings, run_settings, training_settings
    from sdmb.data.tasks import get_task

    def ordered(settings) -> str:
        return hashlib.sha256(json.dumps(settings).encode()).hexdigest()[:16]

    found = {}
    for name in PARAMS["profiles"]:
        profile = get_profile(PARAMS, name)
        for method in profile.methods:
            found[f"{name} {method} run"] = ordered(run_settings(PARAMS, profile, method))
            found[f"{name} {method} train"] = ordered(training_settings(PARAMS, profile, method))
        for domain in sorted({get_task(t).domain for t in profile.tasks if get_task(t).generatable}):
            found[f"{name} {domain} generation"] = ordered(generation_settings(PARAMS, profile, domain))
    assert found == json.loads((ROOT / "tests" / "data" / "resolved_settings.json").read_text())


def test_every_table_1_task_is_in_the_frozen_profile():
    """Table 1 whole (issue 27): the frozen profile runs the paper's nine MuJoCo tasks, and nothing grows it now."""
    from sdmb.data.tasks import TASKS
    from sdmb.pipeline.config import growing_profiles

    frozen = PARAMS["paths"]["frozen_profile"]
    table_1 = {name for name, task in TASKS.items() if task.paper_table == 1}
    assert len(table_1) == 9 and table_1 <= set(get_profile(PARAMS, frozen).tasks)
    assert growing_profiles(PARAMS, frozen) == {}
