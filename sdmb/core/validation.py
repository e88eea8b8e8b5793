"""Values checked against a schema (a pydantic model or a config dataclass), refused in one sentence.

`validate(schema, values, where)` returns the typed object; a pydantic ValidationError becomes one
`UserError` in the form params.yaml's users read: `<key.path>: expected <what>, got <value>.`, where
<what> is read from the field's declared type and constraints (sdmb/core/schema.py), not from pydantic's
wording. Unknown keys name the keys allowed there.

A config dataclass (TrainConfig, a method's config, a plugin's too) is read through a model of its
fields, as strictly as the schema's sections, and then built from the values as written, so that
its own __post_init__ checks (combinations such as embed_dim and n_head) and the config a
checkpoint records (and hashes) see `lr: 1` as the int 1, as they did before pydantic.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from typing import Any, Union

import annotated_types
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from sdmb.core.bounds import key_path
from sdmb.core.errors import UserError
from sdmb.core.schema import Invalid

UNIONS = (Union, types.UnionType)  # `Optional[int]` and `int | None`
UNKNOWN_KEY = ("extra_forbidden", "unexpected_keyword_argument")
PAST_BOUND = ("too_long", "less_than", "less_than_equal")  # upper bounds: the ranges' lower bounds are in `describe`
FIELDS_CONFIG = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)  # as sdmb.core.schema.Section's


def validate(schema: Any, values: Any, where: str = "") -> Any:
    """`values` as a `schema` object, or one UserError naming the first bad key below `where`."""
    values = {} if values is None else values
    if not dataclasses.is_dataclass(schema):
        return _checked(schema, values, where)
    _checked(fields_model(schema), values, where)
    try:
        return schema(**values)
    except (ValueError, TypeError) as error:  # the dataclass's own __post_init__ checks
        raise UserError(f"{where}: {error}; fix it in params.yaml.") from None
    except UserError as error:
        raise UserError(f"{where}: {error}") from None


def validate_fields(cls: type, values: Any, where: str) -> None:
    """Each value alone against dataclass `cls`'s fields, none required and none of its own checks: for
    a profile's overrides, which are checked whole once merged with the values they override."""
    _checked(fields_model(cls, partial=True), {} if values is None else values, where)


@functools.lru_cache(maxsize=None)
def fields_model(cls: type, partial: bool = False) -> type[BaseModel]:
    """A pydantic model of dataclass `cls`'s fields: their types and defaults (optional, if `partial`)."""
    hints = typing.get_type_hints(cls, include_extras=True)
    fields = {f.name: (hints[f.name], None if partial else _default(f)) for f in dataclasses.fields(cls)}
    return create_model(cls.__name__, __config__=FIELDS_CONFIG, **fields)


def _default(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return Field(default_factory=f.default_factory)
    return ... if f.default is dataclasses.MISSING else f.default


def _checked(model: Any, values: Any, where: str) -> Any:
    try:
        return model.model_validate(values)
    except ValidationError as error:
        raise UserError(_sentence(model, values, error, where)) from None


# ------------------------------------------------------------------------------------- messages
def _sentence(schema: Any, values: Any, error: ValidationError, where: str) -> str:
    errors = error.errors(include_url=False)
    first = next((e for e in errors if e["type"] in UNKNOWN_KEY), errors[0])  # a misspelt key explains the rest
    value = first["input"]
    if first["type"] in UNKNOWN_KEY:
        _, section = _locate(schema, first["loc"][:-1], False)
        allowed = ", ".join(sorted(_field_names(_unwrap(section))))
        return f"{_path(where, first['loc'])}: unknown key (allowed here: {allowed}); remove it or fix its spelling."
    loc, hint = _locate(schema, first["loc"], first["type"].endswith("_type"))
    path = _path(where, loc)
    if len(loc) < len(first["loc"]) and first["type"].endswith("_type"):  # named at the list: show the list
        value = functools.reduce(lambda inner, key: inner[key], loc, values)
    if first["type"] == "missing":
        return f"{path}: missing; add it (see the repository's params.yaml)."
    if first["type"] == "too_short":
        return f"{path}: expected a non-empty list, got {value!r}."
    if first["type"] in PAST_BOUND:
        return _past_bound(path, first["type"], first.get("ctx", {}), value)
    refusal = first.get("ctx", {}).get("error")
    if isinstance(refusal, Invalid):
        return f"{_path(path, (refusal.key,)) if refusal.key else path}: {refusal.sentence}."
    if isinstance(refusal, (ValueError, AssertionError)):  # a config dataclass's own __post_init__ check
        return f"{path}: {refusal}; fix it in params.yaml."
    hint_text = " (YAML reads a number like 1e-4 as text: write 1.0e-4)" if _reads_as_number(value) else ""
    return f"{path}: expected {describe(hint)}, got {shown(value)}{hint_text}."


def _past_bound(path: str, kind: str, ctx: dict, value: Any) -> str:
    """A value beyond its field's upper bound or a list beyond its length (sdmb/core/schema.py): the bound,
    which the field's description (`a positive integer`) does not say."""
    if kind == "too_long":
        return f"{path}: lists {ctx['actual_length']:,} entries, more than the {ctx['max_length']:,} allowed; list fewer."
    bound = f"at most {ctx['le']:,}" if kind == "less_than_equal" else f"less than {ctx['lt']:,}"
    return f"{path}: expected {bound}, got {shown(value)}."


def shown(value: Any, limit: int = 80) -> str:
    """`value!r` for a message, cut short: a 100k-entry list or a 4000-digit number is not read whole."""
    try:
        text = repr(value)
    except ValueError:  # an integer past Python's 4300 digits of conversion
        return "a number of thousands of digits"
    return text if len(text) <= limit else f"{text[:limit - 20]}... ({len(text):,} characters)"


def _locate(schema: Any, loc: tuple, type_error: bool) -> tuple[tuple, Any]:
    """The part of `loc` that names keys, and the declared type there.

    A type error inside a list is the list's (`seeds: expected a list of integers`); a range
    error names its element (`seeds[1]: expected a non-negative integer`)."""
    hint, named = schema, []
    for key in loc:
        base = _unwrap(hint)
        origin = typing.get_origin(base)
        if _field_names(base) and key in _field_names(base):
            hint = _field_hints(base)[key]
        elif origin is dict:
            hint = typing.get_args(base)[1]
        elif origin is list and isinstance(key, int) and not type_error:
            hint = typing.get_args(base)[0]
        else:
            break  # a union member's tag, or the element of a list whose type is wrong
        named.append(key)
    return tuple(named), hint


def describe(hint: Any) -> str:
    """What a declared type accepts, in words: `a positive integer`, `true or false or 'auto'`."""
    base, low = _unwrap(hint), _lower_bound(hint)
    origin = typing.get_origin(base)
    if origin in UNIONS:
        members = [m for m in typing.get_args(base) if m is not type(None)]
        inner = " or ".join(describe(m) for m in members)
        return f"{inner} or null" if len(members) < len(typing.get_args(base)) else inner
    if origin is typing.Literal:
        choices = typing.get_args(base)
        return repr(choices[0]) if len(choices) == 1 else f"one of {', '.join(map(str, choices))}"
    if base is bool:
        return "true or false"
    if base is int:
        return "a positive integer" if low == 1 else "a non-negative integer" if low == 0 else "an integer"
    if base is float:
        return "a non-negative number" if low == 0 else "a number"
    if base is str:
        return "a string"
    if origin is list:
        element = describe(_unwrap(typing.get_args(base)[0]))
        return f"a list of {element.removeprefix('a ').removeprefix('an ')}s"
    if origin is dict or _field_names(base):
        return "a mapping of settings"
    return getattr(base, "__name__", str(base))


def _unwrap(hint: Any) -> Any:
    """`Annotated[T, ...]` -> T (nested)."""
    while typing.get_origin(hint) is typing.Annotated:
        hint = typing.get_args(hint)[0]
    return hint


def _lower_bound(hint: Any) -> Any:
    """The `ge` an `Annotated` type declares (its metadata, nested), or None."""
    while typing.get_origin(hint) is typing.Annotated:
        for meta in hint.__metadata__:
            for constraint in getattr(meta, "metadata", [meta]):
                if isinstance(constraint, annotated_types.Ge):
                    return constraint.ge
        hint = typing.get_args(hint)[0]
    return None


def _field_names(schema: Any) -> tuple[str, ...]:
    return tuple(schema.model_fields) if isinstance(schema, type) and issubclass(schema, BaseModel) else ()


def _field_hints(model: type[BaseModel]) -> dict[str, Any]:
    return {name: f.rebuild_annotation() for name, f in model.model_fields.items()}


def _path(where: str, loc: tuple) -> str:
    return functools.reduce(key_path, loc, where)


def _reads_as_number(value: Any) -> bool:
    if not isinstance(value, str):
        return False
    try:
        float(value)
    except ValueError:
        return False
    return True
