"""Command-line options derived from a pydantic settings model, so each setting has one default,
one check and one help text: the model's field, its default and its docstring.

`add_model_options(parser, Model)` adds `--field-name` for every field (help from the field's
docstring, default from the model, shown but not applied: unset options stay None so that
environment variables still apply); `model_overrides(args, Model)` collects the options given.
Dict and tuple fields take JSON (`--ppo '{"batch_decisions": 512}'`, `--hidden '[64, 64]'`), lists
of names also commas (`--eval-settings standard,disturbance`),
unless a command gives a field a text form of its own (`TextOption`: `--tasks libero_object:0-2`).
The model's own fields come first in `--help`; fields it inherits from a base settings model (the
TLS options every server carries) follow, in a group titled by the base's `cli_group`.
"""

from __future__ import annotations

import argparse
import json
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, SecretStr, ValidationError


def _json(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from exc


def _of_text(annotation) -> bool:
    """A list or tuple of strings (or of Literal strings): no item could need JSON's quoting."""
    items = [a for a in typing.get_args(annotation) if a is not Ellipsis]
    return bool(items) and all(a is str or typing.get_origin(a) is typing.Literal for a in items)


def _json_or_commas(text: str) -> Any:
    """A list of names as JSON (`["a", "b"]`) or, as every other list option of the CLI takes
    them, comma-separated (`a,b`)."""
    return _json(text) if text.lstrip().startswith("[") else comma_separated(text)


def _kind(annotation) -> tuple[type | None, tuple | None]:
    """(argparse type, choices) for a field annotation."""
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return str, typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _kind(inner[0]) if len(inner) == 1 else (str, None)
    if origin in (tuple, list) and _of_text(annotation):
        return _json_or_commas, None
    if origin in (dict, tuple, list) or annotation in (dict, tuple, list):
        return _json, None
    if annotation in (int, float, str, Path):
        return annotation, None
    if annotation is bool:
        return bool, None
    return str, None


@dataclass(frozen=True)
class TextOption:
    """A field set on the command line in a text form of its own instead of JSON: `parse` turns
    the option's text into the field's value (its ValueError is the option's error), `show`
    writes a value in that form (the default in --help). `repeated`: the field is a list given
    one option per item, each parsed alone."""

    parse: Callable[[str], Any]
    show: Callable[[Any], str] = str
    metavar: str | None = None
    repeated: bool = False


def comma_separated(text: str) -> list[str]:
    """ "standard, disturbance" -> ["standard", "disturbance"] (empty items dropped)."""
    return [item.strip() for item in text.split(",") if item.strip()]


def _parsed_by(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    def convert(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as exc:  # argparse prints an ArgumentTypeError's message, not a ValueError's
            raise argparse.ArgumentTypeError(str(exc)) from None

    return convert


def _is_secret(annotation: Any) -> bool:
    return annotation is SecretStr or SecretStr in typing.get_args(annotation)


def add_model_options(
    parser: argparse.ArgumentParser,
    model: type[BaseModel],
    skip: tuple[str, ...] = (),
    flags: dict[str, str] | None = None,
    text: dict[str, TextOption] | None = None,
) -> None:
    """`flags` renames options (field -> flag, e.g. {"grace_s": "--grace"}); `skip` leaves fields
    out; `text` gives fields a text form of their own (`TextOption`). A secret field (SecretStr) is
    never an option: a command line is visible to every user of the machine (`ps`)."""
    for name, info, group in _ordered_fields(parser, model):
        if name in skip or _is_secret(info.annotation):
            continue
        flag = (flags or {}).get(name, "--" + name.replace("_", "-"))
        kind, choices = _kind(info.annotation)
        default = None if info.is_required() else info.get_default(call_default_factory=True)
        shown = default.get_secret_value() if hasattr(default, "get_secret_value") else default
        form = (text or {}).get(name)
        if form is not None and default is not None:
            shown = form.show(default)
        help_text = (info.description or "").replace("%", "%%") + f" (default: {shown})"
        if form is not None:
            group.add_argument(
                flag,
                dest=name,
                type=_parsed_by(form.parse),
                action="append" if form.repeated else "store",
                default=None,
                help=help_text,
                metavar=form.metavar or name.upper(),
            )
        elif info.is_required():
            help_text = (info.description or "").replace("%", "%%") + " (required)"
            group.add_argument(flag, dest=name, type=kind, choices=choices, required=True, help=help_text)
        elif kind is bool:
            group.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        else:
            group.add_argument(
                flag,
                dest=name,
                type=kind,
                choices=choices,
                default=None,
                help=help_text,
                metavar=None if choices else name.upper(),
            )


def _ordered_fields(parser: argparse.ArgumentParser, model: type[BaseModel]):
    """(name, field, where to add it) of every field: the model's own fields first, in declaration
    order, then those of each base model that names a `cli_group`, in an argument group of that
    title (pydantic lists inherited fields first, which would put e.g. TLS ahead of --port)."""
    groups, inherited = {}, {}
    for base in model.__mro__[1:]:
        title = getattr(base, "cli_group", None)
        if isinstance(title, str) and issubclass(base, BaseModel):
            for name in base.model_fields:
                inherited.setdefault(name, title)
    own = [(name, info, parser) for name, info in model.model_fields.items() if name not in inherited]
    rest = []
    for name, info in model.model_fields.items():
        if name in inherited:
            title = inherited[name]
            if title not in groups:
                groups[title] = parser.add_argument_group(title)
            rest.append((name, info, groups[title]))
    return own + rest


def model_overrides(args: argparse.Namespace, model: type[BaseModel]) -> dict[str, Any]:
    """The options of `model` that were given on the command line."""
    return {k: v for k, v in vars(args).items() if k in model.model_fields and v is not None}


def describe_validation_error(exc: ValidationError) -> str:
    """One line naming every bad field, for CLI error messages."""
    parts = []
    for e in exc.errors():
        message = e["msg"].removeprefix("Value error, ")
        parts.append(f"{'.'.join(map(str, e['loc']))}: {message}" if e["loc"] else message)
    return "; ".join(parts)


def name_flags(message: str, model: type[BaseModel], flags: dict[str, str] | None = None) -> str:
    """`message` with the model's field names, where a sentence states their problem ("episodes
    must be > 0", or pydantic's "call_timeout_s: Input should be ..."), replaced by the
    command-line flags that set them ("--episodes must be > 0")."""
    import re

    for name in model.model_fields:
        flag = (flags or {}).get(name, "--" + name.replace("_", "-"))
        message = re.sub(rf"(?<![\w.-]){re.escape(name)}(?=( must|=| \(|: ))", flag, message)
    return message
