"""Named method variants: `base@key=value[@key=value...]`, e.g. `sdmb@beta=0.1`, `sdmb@reward_target=reward`.

A variant is a method of its own everywhere a method name is used (checkpoint and results
folders, settings stamps, DVC stages, runs.csv), built by the base method with the named
settings changed. Values are read as YAML (`0.1` a float, `reward` a string, `null` None), so a
variant's name is its complete record. A profile's `sweeps:` section expands into one such
variant per value, one setting at a time around the base's defaults (`expand_sweeps`): a
sensitivity study is an ordinary profile whose method list holds the variants.

A name is a path component and a Snakemake wildcard value, so it keeps to letters, digits and
`_ . + - = @`; the bottleneck layer is named with a negative block index for "the last block"
(`blocks.-1.attn.attn_lif`) rather than `{last}`, whose braces Snakemake would read as a wildcard.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import Any

import yaml

from sdmb.core.errors import UserError
from sdmb.core.validation import validate_fields

SEPARATOR = "@"
_KEY = re.compile(r"[a-z_][a-z0-9_]*")
_VALUE = re.compile(r"[A-Za-z0-9_.+-]+")
SECTIONS = ("model", "train")  # where a variant's key may live, searched in this order


@dataclass(frozen=True)
class Variant:
    """A method name split into its base method and the settings it changes (in the name's order)."""

    name: str
    base: str
    changes: tuple[tuple[str, Any], ...] = ()

    @property
    def is_variant(self) -> bool:
        return bool(self.changes)

    @property
    def label(self) -> str:
        """`beta=0.1, lam=0`: what a table's row says the variant changes."""
        return ", ".join(f"{k}={format_value(v)}" for k, v in self.changes) or "default"


def format_value(value: Any) -> str:
    """The token that reads back as `value` under YAML typing (`1.0e-05`, not `1e-05`, a YAML string)."""
    if isinstance(value, bool) or value is None:
        return yaml.safe_dump(value).split("\n")[0]
    if isinstance(value, float):
        text = repr(value)
        return text if yaml.safe_load(text) == value and isinstance(yaml.safe_load(text), float) else \
            yaml.safe_dump(value).split("\n")[0]
    return str(value)


def parse(name: str) -> Variant:
    """Split `base@key=value@...`; a plain method name is a Variant without changes."""
    base, *parts = name.split(SEPARATOR)
    changes = []
    for part in parts:
        key, eq, token = part.partition("=")
        if not eq or not _KEY.fullmatch(key) or not _VALUE.fullmatch(token):
            raise UserError(
                f"method variant {name!r} has a malformed part {part!r}: write base@key=value with a lowercase key "
                "and a value of letters, digits and _ . + - (for the last block's layer use blocks.-1...)."
            )
        if key in dict(changes):
            raise UserError(f"method variant '{name}' sets '{key}' twice: keep one.")
        changes.append((key, yaml.safe_load(token)))
    return Variant(name, base, tuple(changes))


def make_name(base: str, changes: list[tuple[str, Any]]) -> str:
    return SEPARATOR.join([base, *(f"{k}={format_value(v)}" for k, v in changes)])


def apply(settings: dict, variant: Variant, config_cls: type, train_cls: type) -> dict:
    """The base method's resolved settings with the variant's changes, each in its section (model, then train:
    `config_cls` and `train_cls` are the method's and the trainer's config classes).

    A key that neither the method's config nor the trainer knows stops with a sentence naming the
    base method's settings, and a value its field refuses (`batch_size=1e20`, text to YAML) with the
    field's sentence; a float setting given as an integer (`beta=0`) stays a float.
    """
    if not variant.is_variant:
        return settings
    known = {"model": {f.name for f in dataclasses.fields(config_cls)},
             "train": {f.name for f in dataclasses.fields(train_cls)}}
    for key, value in variant.changes:
        section = next((s for s in SECTIONS if key in known[s]), None)
        if section is None:
            raise UserError(
                f"method variant '{variant.name}' sets '{key}', which is not a setting of '{variant.base}': "
                f"use one of its model settings ({', '.join(sorted(known['model']))}) "
                f"or training settings ({', '.join(sorted(known['train']))})."
            )
        cls = config_cls if section == "model" else train_cls
        current = settings[section].get(key, _default(cls, key))
        if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        validate_fields(cls, {key: value}, f"methods.{variant.name}.{section}")  # before anything sizes a job by it
        settings[section][key] = value
    return settings


def _default(cls: type, key: str) -> Any:
    field = next(f for f in dataclasses.fields(cls) if f.name == key)
    return field.default if field.default is not dataclasses.MISSING else None


def expand_sweeps(sweeps: dict | None, profile_name: str, base_settings) -> list[str]:
    """A profile's `sweeps: {base: {key: [values]}}` as variant names, one setting changed at a time.

    `base_settings(base)` gives the base method's resolved settings under the profile: a value
    equal to the base's own is the base method's run itself, so it makes no variant.
    """
    if not sweeps:
        return []
    if not isinstance(sweeps, dict):
        raise UserError(f"profile '{profile_name}' sweeps must map a method to {{setting: [values]}}: see docs/STUDIES.md.")
    names = []
    for base, axes in sweeps.items():
        if not isinstance(axes, dict) or not all(isinstance(v, list) and v for v in axes.values()):
            raise UserError(f"profile '{profile_name}' sweeps.{base} must map each setting to a non-empty list of values.")
        settings = base_settings(base)
        for key, values in axes.items():
            current = next((settings[s][key] for s in SECTIONS if key in settings[s]), _MISSING)
            for value in values:
                if value != current:
                    names.append(make_name(base, [(key, value)]))
    return names


_MISSING = object()
