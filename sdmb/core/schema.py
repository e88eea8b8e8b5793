"""The schema of params.yaml: pydantic models of its sections and the constrained types every config uses.

Each range is written on its field (`Count`: an integer in [1, MAX_COUNT], `Seed`: in [0, 2^32),
`NonNegative`: a number >= 0, ...), and each default lives on its field, once; every integer is bounded
above and every list a profile multiplies into runs in length (the limits: sdmb/core/bounds.py). The
hyperparameter sections (`model`, `train`, `generation`) are described by the config dataclasses of
the code that uses them (TrainConfig, GenerationConfig, each method's config), whose fields use these
same types; sdmb/pipeline/config.py validates them through pydantic too. Numbers are read strictly, as
YAML wrote them: an integer field refuses true and 2.5, a number field accepts 3 but refuses '1e-4'
(text), NaN and infinity. A validator refuses a value with
`Invalid`, which sdmb/core/validation.py turns into the key's path and the sentence.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, Strict, StrictBool, StrictStr, field_validator, model_validator

from sdmb.core.bounds import MAX_BATCH, MAX_BOOTSTRAP, MAX_COUNT, MAX_LIST, SEED_LIMIT

# Where a task's data may come from, tried in a profile's `dataset_sources` order (sdmb/data/sources.py).
SOURCES = ("local", "d4rl", "minari", "standin", "generate")
DEVICES = "'auto', 'cpu', 'cuda' or 'cuda:<index>'"

Integer = Annotated[int, Strict()]
Count = Annotated[Integer, Field(ge=1, le=MAX_COUNT)]  # a number of steps, episodes, units
NonNegativeInt = Annotated[Integer, Field(ge=0, le=MAX_COUNT)]  # an index, a count that may be zero
Seed = Annotated[Integer, Field(ge=0, lt=SEED_LIMIT)]
BatchSize = Annotated[Integer, Field(ge=1, le=MAX_BATCH)]
Number = Annotated[float, Strict(), AllowInfNan(False)]  # an int is a number too; text, bools, NaN and inf are not
NonNegative = Annotated[Number, Field(ge=0)]
Bool = StrictBool
Text = StrictStr
Settings = dict[str, Any]  # a mapping whose keys another schema checks (a config dataclass, a method's name)


class Invalid(ValueError):
    """A validator's refusal: `sentence` follows the key's path; `key` extends that path below the field."""

    def __init__(self, sentence: str, key: str = "") -> None:
        super().__init__(sentence)
        self.sentence, self.key = sentence, key


class Section(BaseModel):
    """A section of params.yaml: unknown keys refused, nothing coerced."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Paths(Section):
    """`paths`: how sdmb/core/layout.py places each profile's tree."""

    frozen_profile: Text  # owns the repository root (its outputs are committed)
    profiles_root: Text  # every other profile writes under <profiles_root>/<profile>/


class Energy(Section):
    """`energy` (paper eq. 14; docs/ENERGY.md)."""

    e_mac_pj: NonNegative = 4.6  # 45 nm, 32-bit float multiply-accumulate (Horowitz 2014)
    e_ac_pj: NonNegative = 0.9  # 45 nm, 32-bit float accumulate
    episodes: Count = 2  # evaluation rollouts whose context windows (and firing rates) the counts are measured on
    max_steps: Count = 200  # policy calls sampled from those rollouts


class Evaluation(Section):
    """A profile's `evaluation`: the final evaluation's episodes and the base of its seeds."""

    episodes: Count = 10
    seed: Seed = 10_000
    obs_noise: NonNegative = 0.0  # observation noise at evaluation, times each dimension's dataset std (sdmb/data/noise.py)
    max_episode_steps: Count | None = None  # a cap on evaluation episodes (miniature profiles only)


class Generation(Section):
    """`generation` (and a profile's): GenerationConfig fields for every domain, then per domain."""

    defaults: Settings = {}
    domains: dict[str, Settings] = {}


class MethodEntry(Section):
    """`methods.<method>` (and a profile's `overrides.<method>`): its config's and TrainConfig's fields."""

    model: Settings = {}
    train: Settings = {}


class ProfileSettings(Section):
    """One profile, after `base` is resolved; `train` holds TrainConfig fields for every method."""

    # tasks: empty only in a profile growing its base, once its tasks all joined it (config._check_profile)
    tasks: Annotated[list[Text], Field(max_length=MAX_LIST)]
    seeds: Annotated[list[Seed], Field(min_length=1, max_length=MAX_LIST)]
    methods: Annotated[list[Text], Field(min_length=1, max_length=MAX_LIST)]
    dataset_sources: list[Literal[SOURCES]] = list(SOURCES)
    train: Settings = {}
    evaluation: Evaluation = Evaluation()
    overrides: dict[str, MethodEntry] = {}
    sweeps: dict[str, Settings] = {}  # <method>: {<model key>: [values]} (sdmb/models/variants.py)
    generation: Generation = Generation()
    bootstrap_reps: Annotated[Integer, Field(ge=1, le=MAX_BOOTSTRAP)] = 2000

    @field_validator("tasks", "seeds")
    @classmethod
    def _listed_once(cls, values: list) -> list:
        """A task or seed listed twice would run twice and count twice in every table (one pass, with a set)."""
        listed: set = set()
        for value in values:
            if value in listed:
                raise Invalid(f"{value!r} is listed twice; list each once")
            listed.add(value)
        return values


class Params(Section):
    """The whole file; each profile is checked as `ProfileSettings` once its `base` is resolved."""

    profile: Text
    device: Text = "auto"
    paths: Paths
    energy: Energy = Energy()
    generation: Generation = Generation()
    methods: dict[str, MethodEntry]
    profiles: dict[str, Settings]

    @field_validator("device")
    @classmethod
    def _known_device(cls, device: str) -> str:
        if not (device in ("auto", "cpu", "cuda") or (device.startswith("cuda:") and device[5:].isdigit())):
            raise Invalid(f"expected {DEVICES}, got {device!r}")
        return device

    @model_validator(mode="after")
    def _profiles_exist(self) -> Params:
        for key, value in (("profile", self.profile), ("paths.frozen_profile", self.paths.frozen_profile)):
            if value not in self.profiles:
                raise Invalid(f"'{value}' is not one of the profiles ({', '.join(self.profiles)})", key)
        return self
