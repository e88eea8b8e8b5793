"""params.yaml: the one source of configuration, read by the CLI, the Snakefile and DVC.

`load_params` reads the file and `validate_params` checks all of it against its schema before any work starts
(`get_profile` calls it, so the CLI and the Snakefile both do): types, ranges and unknown keys
at every level, each problem one `UserError` naming the key's path, e.g.
`profiles.smoke.train.steps: expected a positive integer, got 'abc'`. The allowed keys and
types of hyperparameters come from the config dataclasses themselves (TrainConfig,
GenerationConfig, each method's config), so a field added there is a valid key here at once;
the other sections are the pydantic models of sdmb/core/schema.py. `Profile` is one
resolved profile; `run_settings` merges a method's reference hyperparameters with the
profile's overrides.

The behaviour module is imported where it is used (`validate_params`), so that `sdmb tasks` and
`sdmb methods`, which import this module but read no params.yaml, do not load Stable-Baselines3
and Minari.
"""

from __future__ import annotations

import collections
import copy
import functools
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sdmb.core.bounds import MAX_BASE_DEPTH, MAX_LIST, check_shape, load_yaml
from sdmb.core.errors import UserError, unknown
from sdmb.core.schema import Evaluation, Generation, MethodEntry, Params, ProfileSettings
from sdmb.core.validation import validate, validate_fields
from sdmb.data.tasks import TASKS, get_task
from sdmb.models.methods import get_method
from sdmb.models.variants import apply, expand_sweeps
from sdmb.models.variants import parse as parse_variant
from sdmb.running.training import TrainConfig

DEFAULT_PARAMS = Path("params.yaml")
RECORDED_EVALUATION = Evaluation().model_dump(include={"episodes", "seed"})  # every run's settings state these two


def load_params(path: str | Path = DEFAULT_PARAMS) -> dict:
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path} not found: run sdmb from the repository root or pass --params PATH.")
    if not path.is_file():
        raise UserError(f"{path} is not a file: pass --params the path of a params.yaml.")
    try:
        params = load_yaml(path.read_text(), str(path))
    except UnicodeDecodeError:
        raise UserError(f"{path} is not a text file (not UTF-8): pass --params the path of a params.yaml.") from None
    except yaml.YAMLError as error:
        line = getattr(getattr(error, "problem_mark", None), "line", None)
        where = f" near line {line + 1}" if line is not None else ""
        raise UserError(f"{path} is not valid YAML{where}: fix the syntax there.") from None
    except ValueError:  # an integer of thousands of digits (Python reads at most 4300)
        raise UserError(f"{path} holds a number too long to read: write it with fewer digits.") from None
    if not isinstance(params, dict):
        raise UserError(f"{path} must be a mapping of settings: see the README's params.yaml section.")
    for key in ("profile", "profiles", "methods", "paths"):
        if key not in params:
            raise UserError(f"{path} has no '{key}' section: restore it from the repository's params.yaml.")
    return params


@dataclass(frozen=True)
class Profile:
    """One profile of params.yaml, checked against the task and method registries."""

    name: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    dataset_sources: tuple[str, ...]
    raw: dict = field(repr=False, hash=False, compare=False)

    @functools.cached_property
    def settings(self) -> ProfileSettings:
        """The profile's own sections, typed and with their defaults (sdmb/core/schema.py): what stages read."""
        return validate(ProfileSettings, self.raw, f"profiles.{self.name}")

    @property
    def energy_methods(self) -> tuple[str, ...]:
        return tuple(m for m in self.methods if get_method(m).measures_energy)


def get_profile(params: dict, name: str | None = None) -> Profile:
    """One profile, after the whole of params.yaml passed `validate_params`."""
    validate_params(params)
    name = name or params["profile"]
    profiles = params["profiles"]
    if name not in profiles:
        raise unknown("profile", name, profiles, " (params.yaml 'profiles')")
    raw = resolve_profile(profiles, name)
    methods = list(raw["methods"]) + _swept_methods(params, name, raw)
    if len(methods) > MAX_LIST:
        raise UserError(f"profile '{name}' runs {len(methods):,} methods (listed and swept), more than {MAX_LIST:,}: "
                        "split the study into several profiles.")
    if len(set(methods)) != len(methods):
        twice = sorted(m for m, times in collections.Counter(methods).items() if times > 1)
        raise UserError(f"profile '{name}' runs {', '.join(twice)} twice (listed and swept?): list each method once.")
    sources = validate(ProfileSettings, raw, f"profiles.{name}").dataset_sources
    return Profile(name, tuple(raw["tasks"]), tuple(methods), tuple(raw["seeds"]), tuple(sources), raw)


def resolve_profile(profiles: dict, name: str) -> Any:
    """A profile's own keys deep-merged over its `base` profile's, and so on down its chain of bases.

    Study profiles inherit the quick profile's data, models and protocol this way rather than
    through YAML aliases, which `dvc exp run -S` cannot edit (it rewrites only one of the nodes
    an alias shares). The chain is read in a loop and at most MAX_BASE_DEPTH long.
    """
    chain = [name]  # the profile, then its bases, nearest first
    while isinstance(profiles[chain[-1]], dict) and "base" in profiles[chain[-1]]:
        child, base = chain[-1], profiles[chain[-1]]["base"]
        if not isinstance(base, str) or base not in profiles:
            raise UserError(f"profiles.{child}.base: '{base}' is not a profile: use one of {', '.join(map(str, profiles))}.")
        if base in chain:
            raise UserError(f"profiles.{child}.base: '{base}' leads back to '{child}': profiles cannot inherit in a circle.")
        if len(chain) > MAX_BASE_DEPTH:
            raise UserError(f"profiles.{name}.base: its chain of bases is more than {MAX_BASE_DEPTH} profiles long; "
                            "base it on a profile nearer the start of the chain.")
        chain.append(base)
    merged = profiles[chain[-1]]
    for child in reversed(chain[:-1]):
        merged = deep_merge(merged, {k: v for k, v in profiles[child].items() if k != "base"})
    return merged


def profile_bases(profiles: dict, name: str) -> list[str]:
    """The profiles `name` inherits from, nearest first."""
    chain = []
    while isinstance(profiles.get(name), dict) and (name := profiles[name].get("base")) and name not in chain:
        chain.append(name)
    return chain


def growing_profiles(params: dict, name: str) -> dict[str, list[str]]:
    """The profiles built on `name` (`base: name`) that hold paper tasks it lacks, each with those tasks:
    where the frozen profile's missing rows are being made (docs/MUJOCO.md, "Growing the frozen tree").

    It reads the task lists merged through `base` only: its callers hold a `Profile` of the same
    params.yaml, so the whole file was validated already (each Snakefile parse asks this).
    """
    profiles = params["profiles"]
    own = set(resolve_profile(profiles, name)["tasks"])
    grown = {}
    for child in profiles_built_on(profiles, name):
        missing = [t for t in resolve_profile(profiles, child)["tasks"]
                   if t not in own and TASKS.get(t) is not None and TASKS[t].paper_table]
        if missing:
            grown[child] = missing
    return grown


def profiles_built_on(profiles: dict, name: str) -> list[str]:
    """The profiles whose `base` is `name` (their own settings are its, but for what they set)."""
    return [child for child, raw in profiles.items() if isinstance(raw, dict) and raw.get("base") == name]


def _swept_methods(params: dict, name: str, raw: dict) -> list[str]:
    """The variants a profile's `sweeps:` section expands into (sdmb/models/variants.py), after its listed methods."""
    probe = Profile(name, tuple(raw["tasks"]), (), tuple(raw["seeds"]), (), raw)

    def base_settings(base: str) -> dict:
        if base not in params["methods"]:
            raise UserError(f"profile '{name}' sweeps '{base}', which has no entry under 'methods' in params.yaml.")
        return run_settings(params, probe, base)

    return expand_sweeps(raw.get("sweeps"), name, base_settings)


def deep_merge(base: dict, override: dict) -> dict:
    merged = copy.deepcopy(base)
    for key, value in (override or {}).items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def run_settings(params: dict, profile: Profile, method: str) -> dict:
    """{"model": {...}, "train": {...}, "evaluation": {...}} for one method under a profile.

    Order: the method's reference values, then the profile's `train` / `evaluation` (all
    methods), then the profile's `overrides.<method>`; a variant (`sdmb@beta=0.1`) is its base
    method's settings under the profile, then the profile's overrides of the variant itself,
    then the changes its name makes.
    """

    variant = parse_variant(method)
    settings = deep_merge({"model": {}, "train": {}}, params["methods"][variant.base])
    settings = deep_merge(settings, {"train": profile.raw.get("train", {})})
    settings = deep_merge(settings, profile.raw.get("overrides", {}).get(variant.base, {}))
    if variant.is_variant:
        settings = deep_merge(settings, profile.raw.get("overrides", {}).get(method, {}))
        settings = apply(settings, variant, get_method(variant.base).config_cls, TrainConfig)
    settings["evaluation"] = deep_merge(RECORDED_EVALUATION, profile.raw.get("evaluation", {}))
    settings["device"] = params.get("device", "auto")
    return settings


def training_settings(params: dict, profile: Profile, method: str) -> dict:
    """What a method's checkpoint depends on: its run settings less the final evaluation's, plus the
    evaluation settings that training's own evaluation points use.

    The train stamp holds the params.yaml keys they come from (sdmb/pipeline/jobs.py `training_keys`) and a
    checkpoint records their digest (sdmb/pipeline/identity.py), so a checkpoint made under other settings is
    retrained, not evaluated.
    """
    settings = run_settings(params, profile, method)
    training = {k: v for k, v in settings.items() if k != "evaluation"}
    if settings["evaluation"].get("obs_noise"):  # the training-time evaluation points see it too (sdmb/data/noise.py)
        training["evaluation_obs_noise"] = settings["evaluation"]["obs_noise"]
    if "max_episode_steps" in settings["evaluation"]:  # training's own evaluations use the cap too
        training["eval_max_episode_steps"] = settings["evaluation"]["max_episode_steps"]
    return training


def settings_digest(settings: Any) -> str:
    """A short hash of resolved settings: Snakemake reruns a job when it changes."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def generation_settings(params: dict, profile: Profile, domain: str) -> dict:
    """Behaviour-policy settings for one domain: defaults, then the profile's, then per-domain."""
    generation = params.get("generation", {})
    merged = deep_merge(generation.get("defaults", {}), generation.get("domains", {}).get(domain, {}))
    profile_gen = profile.raw.get("generation", {})
    merged = deep_merge(merged, profile_gen.get("defaults", {}))
    return deep_merge(merged, profile_gen.get("domains", {}).get(domain, {}))


# ------------------------------------------------------------------------------------ validation
def validate_params(params: dict) -> Params:
    """Check all of params.yaml against its schema (sdmb/core/schema.py); raise one UserError naming the
    first bad key by its path. Runs on every CLI call and Snakefile parse.

    The models check each section's keys, types and ranges; the registries name tasks and methods;
    the config dataclasses check the hyperparameters, each value alone where it is written and
    then, with their own cross-field checks, the settings each profile's runs merge.
    """
    check_shape(params)  # first: aliases and nesting bounded before anything walks the settings (sdmb/core/bounds.py)
    from sdmb.data.behaviour import GenerationConfig  # defers Stable-Baselines3 and Minari to the commands that check params

    valid = validate(Params, params)
    _check_generation(valid.generation, "generation", GenerationConfig)
    for method, entry in valid.methods.items():
        _check_method_entry(method, entry, f"methods.{method}", TrainConfig, whole=True)
    for name in valid.profiles:
        _check_profile(params, name, resolve_profile(params["profiles"], name), TrainConfig, GenerationConfig)
    return valid


def _check_profile(params: dict, name: str, raw: Any, train_config: type, generation_config: type) -> None:
    where = f"profiles.{name}"
    settings = validate(ProfileSettings, raw, where)
    if not settings.tasks and "base" not in params["profiles"][name]:
        raise UserError(f"{where}.tasks: expected a non-empty list, got []; only a profile growing its base "
                        "(`base:`) is left without tasks, once they all joined it.")
    for i, task in enumerate(settings.tasks):
        _named(get_task, task, f"{where}.tasks[{i}]")
    for i, method in enumerate(settings.methods):
        _named(get_method, method, f"{where}.methods[{i}]")
        if parse_variant(method).base not in params["methods"]:
            raise UserError(f"{where}.methods[{i}]: '{method}' has no entry under 'methods': add its hyperparameters.")
    validate(train_config, settings.train, f"{where}.train")
    for method, entry in settings.overrides.items():
        _check_method_entry(method, entry, f"{where}.overrides.{method}", train_config, whole=False)
    _check_generation(settings.generation, f"{where}.generation", generation_config)
    # The merged settings, through each dataclass's own checks (which see combinations of values).
    profile = Profile(name, tuple(settings.tasks), tuple(settings.methods), tuple(settings.seeds), (), raw)
    for method in settings.methods:
        merged = run_settings(params, profile, method)
        validate(get_method(method).config_cls, merged["model"], f"{where} (method {method}): model")
        validate(train_config, merged["train"], f"{where} (method {method}): train")
    for domain in sorted({get_task(t).domain for t in settings.tasks if get_task(t).generatable}):
        validate(generation_config, generation_settings(params, profile, domain), f"{where} (generation for {domain})")


def _check_method_entry(method: str, entry: MethodEntry, where: str, train_config: type, whole: bool) -> None:
    """A method's settings; not `whole` (a profile's overrides): each value alone, as the dataclasses'
    own checks of combinations (embed_dim and n_head) would read the other fields' defaults, not
    the values they merge with; `_check_profile` runs them on the merged settings."""

    spec = _named(get_method, method, where)
    check = validate if whole else validate_fields
    check(spec.config_cls, entry.model, f"{where}.model")
    check(train_config, entry.train, f"{where}.train")


def _check_generation(section: Generation, where: str, generation_config: type) -> None:
    validate(generation_config, section.defaults, f"{where}.defaults")
    domains = sorted({t.domain for t in TASKS.values() if t.generatable})
    for domain, values in section.domains.items():
        if domain not in domains:
            raise UserError(f"{where}.domains.{domain}: not a domain that can be generated (use {', '.join(domains)}).")
        validate(generation_config, values, f"{where}.domains.{domain}")


def _named(lookup, name: Any, where: str):
    """A registry lookup (task, method) whose UserError names the key's path."""
    try:
        return lookup(name)
    except UserError as error:
        raise UserError(f"{where}: {error}") from None
