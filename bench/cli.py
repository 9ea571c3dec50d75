"""Command-line flags derived from a dataclass (a pipeline's recipe, a trainer's config).

`add_fields(parser, Recipe)` adds one flag per field, `--field-name`, typed from the field's
annotation (a bool is `--x/--no-x`, a tuple is comma-separated, `T | None` defaults to None, a
field with choices offers them), its default the dataclass's own unless `defaults` says
otherwise, its help the docstring under the field. `from_args(Recipe, args)` builds the
dataclass from the parsed flags; the dataclass checks the values itself (its bounds,
`agents.configs`), and a refusal is the parser's error, naming the flag. So a bench script
restates no setting, its default or its help. `command_flags` writes a dataclass back as the
flags that reproduce it, for the command line a script's section quotes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from agents.configs import OneOf
from app.web.job_forms import attribute_docs

T = TypeVar("T")


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _parts(hint: Any) -> tuple[Any, bool, tuple[Any, ...]]:
    """(the base type, whether None is allowed, the choices) of a field's annotation."""
    optional = False
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        arms = [arm for arm in typing.get_args(hint) if arm is not type(None)]
        optional = len(arms) < len(typing.get_args(hint))
        hint = arms[0]
    choices: tuple[Any, ...] = ()
    if typing.get_origin(hint) is Annotated:
        hint, *metadata = typing.get_args(hint)
        for item in metadata:
            if isinstance(item, OneOf):
                choices = item.choices
    if typing.get_origin(hint) is Literal:
        choices = typing.get_args(hint)
        hint = type(choices[0])
    return hint, optional, choices


def _parser_of(hint: Any) -> Callable[[str], Any]:
    """How a flag's text becomes the field's value."""
    base, _, _ = _parts(hint)
    if typing.get_origin(base) is tuple:
        item = _parser_of(typing.get_args(base)[0])
        return lambda text: tuple(item(part) for part in text.split(",") if part.strip())
    if typing.get_origin(base) is dict or base is dict:
        return json.loads
    if base in (int, float, str, Path):
        return base  # type: ignore[no-any-return]
    raise TypeError(f"no flag for a field of type {base!r}")


def add_fields(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    defaults: Mapping[str, Any] | None = None,
    helps: Mapping[str, str] | None = None,
    exclude: Iterable[str] = (),
) -> None:
    """A flag for every field of the dataclass `cls` but `exclude`; `defaults` and `helps`
    replace a field's own default or docstring where this script's differ."""
    hints = typing.get_type_hints(cls, include_extras=True)
    docs = attribute_docs(cls)
    defaults, helps, skipped = dict(defaults or {}), dict(helps or {}), set(exclude)
    group = parser.add_argument_group(f"{cls.__name__} (its fields)")
    for item in dataclasses.fields(cls):
        if item.name in skipped or not item.init:
            continue
        if item.name in defaults:
            default = defaults[item.name]
        elif item.default is not dataclasses.MISSING:
            default = item.default
        elif item.default_factory is not dataclasses.MISSING:
            default = item.default_factory()
        else:
            default = None
        hint = hints[item.name]
        base, _, choices = _parts(hint)
        text = helps.get(item.name, docs.get(item.name, ""))
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        text = f"{text} (default: {shown})".strip()
        if base is bool:
            group.add_argument(
                flag(item.name),
                dest=item.name,
                action=argparse.BooleanOptionalAction,
                default=default,
                help=text,
            )
            continue
        group.add_argument(
            flag(item.name),
            dest=item.name,
            type=_parser_of(hint),
            default=default,
            choices=choices or None,
            help=text.replace("%", "%%"),
        )


def from_args(
    cls: type[T], args: argparse.Namespace, parser: argparse.ArgumentParser | None = None
) -> T:
    """The dataclass of the parsed flags; a value it refuses is `parser.error` (else raised)."""
    names = {item.name for item in dataclasses.fields(cls)}  # type: ignore[arg-type]
    settings = {name: value for name, value in vars(args).items() if name in names}
    try:
        return cls(**settings)
    except ValueError as error:
        if parser is None:
            raise
        parser.error(str(error))


def flag_text(name: str, value: Any) -> str:
    """`--name value` as the parser reads it back (a tuple comma-separated, a bool
    `--name`/`--no-name`)."""
    if isinstance(value, bool):
        return flag(name) if value else "--no-" + flag(name).removeprefix("--")
    if isinstance(value, tuple):
        value = ",".join(map(str, value))
    return f"{flag(name)} {value}"


def command_flags(instance: Any, parser: argparse.ArgumentParser, shown: Iterable[str] = ()) -> str:
    """The flags of the dataclass `instance` that reproduce it with `parser`: those of `shown`
    always (in that order), then every other field with a flag whose value differs from the
    parser's default."""
    defaults = {action.dest: action.default for action in parser._actions}
    always = list(shown)
    changed = [
        item.name
        for item in dataclasses.fields(instance)
        if item.name in defaults
        and item.name not in always
        and getattr(instance, item.name) != defaults[item.name]
    ]
    return " ".join(flag_text(name, getattr(instance, name)) for name in [*always, *changed])


def check_range(
    parser: argparse.ArgumentParser, name: str, values: Iterable[float], low: float, high: float
) -> None:
    """`parser.error` naming the flag unless every one of `values` lies in [low, high]: the
    bounds of a bench's own knobs (clients, seconds), which no dataclass checks."""
    if not all(low <= value <= high for value in values):
        parser.error(f"{flag(name)} must be between {low:g} and {high:g}")
