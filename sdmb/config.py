"""params.yaml: the one source of configuration, read by the CLI, the Snakefile and DVC.

`load_params` reads the file and `validate_params` checks all of it before any work starts
(`get_profile` calls it, so the CLI and the Snakefile both do): types, ranges and unknown keys
at every level, each problem one `UserError` naming the key's path, e.g.
`profiles.smoke.train.steps: expected a positive integer, got 'abc'`. The allowed keys and
types of hyperparameters come from the config dataclasses themselves (TrainConfig,
GenerationConfig, each method's config), so a field added there is a valid key here at once;
the few sections no dataclass describes have the small dataclasses below. `Profile` is one
resolved profile; `run_settings` merges a method's reference hyperparameters with the
profile's overrides.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import yaml

from sdmb.errors import UserError, unknown
from sdmb.tasks import SOURCES
from sdmb.variants import parse as parse_variant

DEFAULT_PARAMS = Path("params.yaml")


def load_params(path: str | Path = DEFAULT_PARAMS) -> dict:
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path} not found: run sdmb from the repository root or pass --params PATH.")
    if not path.is_file():
        raise UserError(f"{path} is not a file: pass --params the path of a params.yaml.")
    try:
        params = yaml.safe_load(path.read_text())
    except UnicodeDecodeError:
        raise UserError(f"{path} is not a text file (not UTF-8): pass --params the path of a params.yaml.") from None
    except yaml.YAMLError as error:
        line = getattr(getattr(error, "problem_mark", None), "line", None)
        where = f" near line {line + 1}" if line is not None else ""
        raise UserError(f"{path} is not valid YAML{where}: fix the syntax there.") from None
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

    @property
    def energy_methods(self) -> tuple[str, ...]:
        from sdmb.methods import get_method

        return tuple(m for m in self.methods if parse_variant(m).base == "dt" or get_method(m).spiking)


def get_profile(params: dict, name: str | None = None) -> Profile:
    """One profile, after the whole of params.yaml passed `validate_params`."""
    validate_params(params)
    name = name or params["profile"]
    profiles = params["profiles"]
    if name not in profiles:
        raise unknown("profile", name, profiles, " (params.yaml 'profiles')")
    raw = resolve_profile(profiles, name)
    methods = list(raw["methods"]) + _swept_methods(params, name, raw)
    if len(set(methods)) != len(methods):
        twice = sorted({m for m in methods if methods.count(m) > 1})
        raise UserError(f"profile '{name}' runs {', '.join(twice)} twice (listed and swept?): list each method once.")
    sources = raw.get("dataset_sources", list(SOURCES))
    return Profile(name, tuple(raw["tasks"]), tuple(methods), tuple(raw["seeds"]), tuple(sources), raw)


def resolve_profile(profiles: dict, name: str, seen: tuple[str, ...] = ()) -> Any:
    """A profile's own keys deep-merged over its `base` profile's (recursively).

    Study profiles inherit the quick profile's data, models and protocol this way rather than
    through YAML aliases, which `dvc exp run -S` cannot edit (it rewrites only one of the nodes
    an alias shares).
    """
    raw = profiles[name]
    if not isinstance(raw, dict) or "base" not in raw:
        return raw
    base = raw["base"]
    if base not in profiles:
        raise UserError(f"profiles.{name}.base: '{base}' is not a profile: use one of {', '.join(profiles)}.")
    if base == name or base in seen:
        raise UserError(f"profiles.{name}.base: '{base}' leads back to '{name}': profiles cannot inherit in a circle.")
    own = {k: v for k, v in raw.items() if k != "base"}
    return deep_merge(resolve_profile(profiles, base, (*seen, name)), own)


def profile_bases(profiles: dict, name: str) -> list[str]:
    """The profiles `name` inherits from, nearest first."""
    chain = []
    while isinstance(profiles.get(name), dict) and (name := profiles[name].get("base")) and name not in chain:
        chain.append(name)
    return chain


def _swept_methods(params: dict, name: str, raw: dict) -> list[str]:
    """The variants a profile's `sweeps:` section expands into (sdmb/variants.py), after its listed methods."""
    from sdmb.variants import expand_sweeps

    probe = Profile(name, tuple(raw["tasks"]), (), tuple(raw["seeds"]), (), raw)

    def base_settings(base: str) -> dict:
        if base not in params["methods"]:
            raise UserError(f"profile '{name}' sweeps '{base}', which has no entry under 'methods' in params.yaml.")
        return run_settings(params, probe, base)

    return expand_sweeps(raw.get("sweeps"), name, base_settings)


def dataclass_from(cls, values: dict, where: str):
    """`cls(**values)`, after checking every key and value against the dataclass's fields (see `check_fields`)."""
    check_fields(cls, values, where)
    try:
        return cls(**values)
    except (ValueError, TypeError) as error:  # the dataclass's own __post_init__ checks
        raise UserError(f"{where}: {error}; fix it in params.yaml.") from None
    except UserError as error:
        raise UserError(f"{where}: {error}") from None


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
    from sdmb.methods import get_method
    from sdmb.training import TrainConfig
    from sdmb.variants import apply

    variant = parse_variant(method)
    settings = deep_merge({"model": {}, "train": {}}, params["methods"][variant.base])
    settings = deep_merge(settings, {"train": profile.raw.get("train", {})})
    settings = deep_merge(settings, profile.raw.get("overrides", {}).get(variant.base, {}))
    if variant.is_variant:
        settings = deep_merge(settings, profile.raw.get("overrides", {}).get(method, {}))
        settings = apply(settings, variant, get_method(variant.base).config_cls, TrainConfig)
    settings["evaluation"] = deep_merge({"episodes": 10, "seed": 10_000}, profile.raw.get("evaluation", {}))
    settings["device"] = params.get("device", "auto")
    return settings


def training_settings(params: dict, profile: Profile, method: str) -> dict:
    """What a method's checkpoint depends on: its run settings less the final evaluation's, plus the
    evaluation settings that training's own evaluation points use.

    Snakemake's train stamp holds these (sdmb/freshness.py) and a checkpoint records their digest
    (sdmb/identity.py), so a checkpoint made under other settings is retrained, not evaluated.
    """
    settings = run_settings(params, profile, method)
    training = {k: v for k, v in settings.items() if k != "evaluation"}
    if settings["evaluation"].get("obs_noise"):  # the training-time evaluation points see it too (sdmb/noise.py)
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
@dataclass(frozen=True)
class PathSettings:
    """params.yaml `paths`: how sdmb/layout.py places each profile's tree."""

    frozen_profile: str  # owns the repository root (its outputs are committed)
    profiles_root: str  # every other profile writes under <profiles_root>/<profile>/


@dataclass(frozen=True)
class EnergySettings:
    """params.yaml `energy` (paper eq. 14; docs/ENERGY.md)."""

    e_mac_pj: float = 4.6
    e_ac_pj: float = 0.9
    episodes: int = 2
    max_steps: int = 200


@dataclass(frozen=True)
class EvaluationSettings:
    """A profile's `evaluation`: the final evaluation's episodes and the base of its seeds."""

    episodes: int = 10
    seed: int = 10_000
    obs_noise: float = 0.0  # observation noise at evaluation, times each dimension's dataset std (sdmb/noise.py)
    max_episode_steps: int | None = None  # a cap on evaluation episodes (miniature profiles only)

    def __post_init__(self) -> None:
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive integer or null, not {self.max_episode_steps}")


@dataclass(frozen=True)
class ProfileSettings:
    """The keys of one profile; the hyperparameter sections are checked against their own dataclasses."""

    tasks: list[str]
    seeds: list[int]
    methods: list[str]
    dataset_sources: list[str] = field(default_factory=lambda: list(SOURCES))
    train: dict[str, Any] = field(default_factory=dict)  # TrainConfig fields, for every method
    evaluation: dict[str, Any] = field(default_factory=dict)  # EvaluationSettings
    overrides: dict[str, Any] = field(default_factory=dict)  # <method>: {model, train}
    sweeps: dict[str, Any] = field(default_factory=dict)  # <method>: {<model key>: [values]} (sdmb/variants.py)
    generation: dict[str, Any] = field(default_factory=dict)  # {defaults, domains}: GenerationConfig fields
    bootstrap_reps: int = 2000


TOP_LEVEL = ("profile", "device", "paths", "energy", "generation", "methods", "profiles")
METHOD_SECTIONS = ("model", "train")
GENERATION_SECTIONS = ("defaults", "domains")
DEVICES = "'auto', 'cpu', 'cuda' or 'cuda:<index>'"
UNIONS = (Union, types.UnionType)  # `Optional[int]` and `int | None`


def validate_params(params: dict) -> None:
    """Check all of params.yaml; raise one UserError naming the first bad key by its path.

    Runs on every CLI call and Snakefile parse, so it only walks dicts and builds dataclasses.
    """
    from sdmb.behaviour import GenerationConfig
    from sdmb.training import TrainConfig

    _known_keys(params, TOP_LEVEL, "")
    _check_value(params.get("profile"), str, "profile", positive=False)
    device = params.get("device", "auto")
    if not (isinstance(device, str) and (device in ("auto", "cpu", "cuda") or _is_cuda_index(device))):
        raise UserError(f"device: expected {DEVICES}, got {device!r}.")
    _check_section(PathSettings, _section(params, "paths", "paths"), "paths")
    _check_section(EnergySettings, _section(params, "energy", "energy"), "energy")
    _check_generation(_section(params, "generation", "generation"), "generation", GenerationConfig)

    methods = _section(params, "methods", "methods")
    for method, entry in methods.items():
        _check_method_entry(method, entry, f"methods.{method}", TrainConfig)
    profiles = _section(params, "profiles", "profiles")
    for key in ("profile", "paths.frozen_profile"):
        value = params["profile"] if key == "profile" else params["paths"]["frozen_profile"]
        if value not in profiles:
            raise UserError(f"{key}: '{value}' is not one of the profiles ({', '.join(profiles)}).")
    for name in profiles:
        _check_profile(params, name, resolve_profile(profiles, name), TrainConfig, GenerationConfig)


def _check_profile(params: dict, name: str, raw: Any, train_config: type, generation_config: type) -> None:
    from sdmb.methods import get_method
    from sdmb.tasks import get_task

    where = f"profiles.{name}"
    raw = _mapping(raw, where)
    check_fields(ProfileSettings, raw, where)
    for key in ("tasks", "seeds", "methods"):
        if not raw[key]:
            raise UserError(f"{where}.{key}: expected a non-empty list, got [].")
    for i, task in enumerate(raw["tasks"]):
        _named(get_task, task, f"{where}.tasks[{i}]")
    for i, method in enumerate(raw["methods"]):
        _named(get_method, method, f"{where}.methods[{i}]")
        if parse_variant(method).base not in params["methods"]:
            raise UserError(f"{where}.methods[{i}]: '{method}' has no entry under 'methods': add its hyperparameters.")
    for i, seed in enumerate(raw["seeds"]):
        _check_value(seed, int, f"{where}.seeds[{i}]", non_negative=True)
    for key in ("tasks", "seeds"):
        _no_repeats(raw[key], f"{where}.{key}")
    for i, source in enumerate(raw.get("dataset_sources", [])):
        if source not in SOURCES:
            raise UserError(f"{where}.dataset_sources[{i}]: expected one of {', '.join(SOURCES)}, got {source!r}.")
    _check_section(train_config, raw.get("train", {}), f"{where}.train")
    _check_section(EvaluationSettings, raw.get("evaluation", {}), f"{where}.evaluation")
    for method, entry in _mapping(raw.get("overrides", {}), f"{where}.overrides").items():
        _check_method_entry(method, entry, f"{where}.overrides.{method}", train_config, partial=True)
    _check_generation(raw.get("generation", {}), f"{where}.generation", generation_config)
    # The merged settings, through each dataclass's own checks (which see combinations of values).
    profile = Profile(name, tuple(raw["tasks"]), tuple(raw["methods"]), tuple(raw["seeds"]), (), raw)
    for method in raw["methods"]:
        settings = run_settings(params, profile, method)
        dataclass_from(get_method(method).config_cls, settings["model"], f"{where} (method {method}): model")
        dataclass_from(train_config, settings["train"], f"{where} (method {method}): train")
    for domain in sorted({get_task(t).domain for t in raw["tasks"] if get_task(t).generatable}):
        dataclass_from(generation_config, generation_settings(params, profile, domain), f"{where} (generation for {domain})")


def _check_method_entry(method: str, entry: Any, where: str, train_config: type, partial: bool = False) -> None:
    """A method's settings; `partial` (a profile's overrides): each value alone, as the dataclasses'
    own checks of combinations (embed_dim and n_head) would read the other fields' defaults, not
    the values they merge with; `_check_profile` runs them on the merged settings."""
    from sdmb.methods import get_method

    spec = _named(get_method, method, where)
    entry = _mapping(entry, where)
    _known_keys(entry, METHOD_SECTIONS, where)
    check = check_fields if partial else _check_section
    check(spec.config_cls, entry.get("model", {}), f"{where}.model")
    check(train_config, entry.get("train", {}), f"{where}.train")


def _check_generation(section: Any, where: str, generation_config: type) -> None:
    from sdmb.tasks import TASKS

    section = _mapping(section, where)
    _known_keys(section, GENERATION_SECTIONS, where)
    _check_section(generation_config, section.get("defaults", {}), f"{where}.defaults")
    domains = sorted({t.domain for t in TASKS.values() if t.generatable})
    for domain, values in _mapping(section.get("domains", {}), f"{where}.domains").items():
        if domain not in domains:
            raise UserError(f"{where}.domains.{domain}: not a domain that can be generated (use {', '.join(domains)}).")
        _check_section(generation_config, values, f"{where}.domains.{domain}")


def _check_section(cls: type, values: Any, where: str) -> None:
    """check_fields, then the dataclass's own checks on these values over its defaults."""
    dataclass_from(cls, _mapping(values, where), where)


def check_fields(cls: type, values: Any, where: str) -> None:
    """Check `values` against the fields of dataclass `cls`: known keys, required keys, types, signs.

    Types come from the field annotations (int, float, bool, str, X | None, list[...], dict[...]).
    Signs come from the defaults: a number whose default is >= 0 must be >= 0 (so `lr: -1` is
    refused), and an integer whose default is >= 1 (a count or a size) must be >= 1. Finer
    ranges belong to the dataclass's own __post_init__, which `dataclass_from` runs.
    """
    values = _mapping(values, where)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    _known_keys(values, fields, where)
    hints = _type_hints(cls)
    for name, f in fields.items():
        path = f"{where}.{name}" if where else name
        if name not in values:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise UserError(f"{path}: missing; add it (see the repository's params.yaml).")
            continue
        default = None if f.default is dataclasses.MISSING else f.default
        _check_value(values[name], hints[name], path, positive=_is_count(default), non_negative=_non_negative(default))


@functools.lru_cache(maxsize=None)
def _type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_count(default: Any) -> bool:
    return isinstance(default, int) and not isinstance(default, bool) and default >= 1


def _non_negative(default: Any) -> bool:
    return isinstance(default, (int, float)) and not isinstance(default, bool) and default >= 0


def _check_value(value: Any, hint: Any, path: str, positive: bool = False, non_negative: bool = False) -> None:
    if not _matches(value, hint):
        hint_text = _describe(hint, positive, non_negative)
        extra = ""
        if isinstance(value, str) and _parses_as_number(value):
            extra = " (YAML reads a number like 1e-4 as text: write 1.0e-4)"
        raise UserError(f"{path}: expected {hint_text}, got {value!r}{extra}.")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    if not math.isfinite(value) or (positive and value < 1) or (non_negative and value < 0):
        raise UserError(f"{path}: expected {_describe(hint, positive, non_negative)}, got {value!r}.")


def _matches(value: Any, hint: Any) -> bool:
    if hint is Any:
        return True
    origin = typing.get_origin(hint)
    if origin in UNIONS:
        return any(_matches(value, member) for member in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if origin is typing.Literal:
        return any(value == choice and type(value) is type(choice) for choice in typing.get_args(hint))
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint in (str, Path):
        return isinstance(value, str)
    if origin in (list, tuple) or hint in (list, tuple):
        args = typing.get_args(hint)
        return isinstance(value, list) and all(_matches(v, args[0]) for v in value) if args else isinstance(value, list)
    if origin is dict or hint is dict:
        return isinstance(value, dict)
    return isinstance(value, hint) if isinstance(hint, type) else True


def _describe(hint: Any, positive: bool, non_negative: bool) -> str:
    if typing.get_origin(hint) in UNIONS:
        members = [m for m in typing.get_args(hint) if m is not type(None)]
        inner = " or ".join(_describe(m, positive, non_negative) for m in members)
        return f"{inner} or null" if len(members) < len(typing.get_args(hint)) else inner
    if hint is int:
        return "a positive integer" if positive else "a non-negative integer" if non_negative else "an integer"
    if hint is float:
        return "a non-negative number" if non_negative else "a number"
    if hint is bool:
        return "true or false"
    if typing.get_origin(hint) is typing.Literal:
        return " or ".join(repr(choice) for choice in typing.get_args(hint))
    if hint in (str, Path):
        return "a string"
    if typing.get_origin(hint) in (list, tuple):
        args = typing.get_args(hint)
        return f"a list of {_describe(args[0], False, False).removeprefix('a ').removeprefix('an ')}s" if args else "a list"
    if typing.get_origin(hint) is dict or hint is dict:
        return "a mapping"
    return getattr(hint, "__name__", str(hint))


def _known_keys(values: dict, allowed, where: str) -> None:
    unknown = [k for k in values if k not in allowed]
    if unknown:
        path = f"{where}.{unknown[0]}" if where else str(unknown[0])
        raise UserError(f"{path}: unknown key (allowed here: {', '.join(sorted(allowed))}); remove it or fix its spelling.")


def _no_repeats(values: list, where: str) -> None:
    """A task or seed listed twice would run twice and count twice in every table."""
    repeated = [v for i, v in enumerate(values) if v in values[:i]]
    if repeated:
        raise UserError(f"{where}: {repeated[0]!r} is listed twice; list each once.")


def _mapping(value: Any, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise UserError(f"{where}: expected a mapping of settings, got {value!r}.")
    return value


def _section(params: dict, key: str, where: str) -> dict:
    return _mapping(params.get(key, {}), where)


def _named(lookup, name: Any, where: str):
    """A registry lookup (task, method) whose UserError names the key's path."""
    try:
        return lookup(name)
    except UserError as error:
        raise UserError(f"{where}: {error}") from None


def _is_cuda_index(device: str) -> bool:
    return device.startswith("cuda:") and device[5:].isdigit()


def _parses_as_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
