"""params.yaml is checked whole before any work starts: types, ranges and unknown keys at every level,
each refused with one sentence naming the key's path. Keys and types come from the config dataclasses."""

import copy
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from sdmb.config import get_profile, load_params, validate_params
from sdmb.errors import UserError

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
    import sdmb.training

    @dataclasses.dataclass
    class WithCompile(sdmb.training.TrainConfig):
        compile: bool = False

    monkeypatch.setattr(sdmb.training, "TrainConfig", WithCompile)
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
