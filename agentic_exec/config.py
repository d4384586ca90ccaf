"""The one style of every settings object in agentic-exec: a frozen pydantic model, validated
once, on construction.

Each field carries its default, its type (pydantic checks and converts it) and its docstring,
which is also the help text of the command-line option derived from it
(`agentic_exec.settings_cli`). Checks across fields go in `check()`, which returns the problems
found; all of them are reported together as one ValueError ("invalid <Name>: ...", a
pydantic ValidationError, which is a ValueError). Unknown fields are an error: a misspelt
setting must not be silently ignored.
"""

from __future__ import annotations

import json
import os
import types
import typing
from collections.abc import Mapping
from typing import Any, Self

from pydantic import BaseModel, ConfigDict, model_validator


def setting_changes(before: Mapping[str, Any], now: Mapping[str, Any], free: tuple[str, ...] = ()) -> str:
    """ "name: old then, new now" for every setting outside `free` whose value differs between two
    settings dicts (a key missing on one side counts as None), comma-separated; "" when none do.
    What a resumed run names when it refuses to continue a run of other settings."""
    changed = sorted(k for k in {*before, *now} if k not in free and before.get(k) != now.get(k))
    return ", ".join(f"{k}: {before.get(k)!r} then, {now.get(k)!r} now" for k in changed)


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True, validate_default=True)

    def check(self) -> list[str]:
        """Problems across fields, as sentences naming the fields; empty when all is well."""
        return []

    @model_validator(mode="after")
    def _checked(self) -> Self:
        problems = self.check()
        if problems:
            raise ValueError(f"invalid {type(self).__name__}: " + "; ".join(problems))
        return self

    def replace(self, **changes: Any) -> Self:
        """A copy with `changes`, validated like a new object."""
        return type(self)(**{**{k: getattr(self, k) for k in type(self).model_fields}, **changes})

    def to_dict(self) -> dict:
        """JSON-able form; `type(self)(**to_dict())` gives an equal object."""
        return self.model_dump(mode="json")

    @classmethod
    def values_from_env(cls, prefix: str, environ: Mapping[str, str] | None = None) -> dict[str, Any]:
        """The fields set by `<prefix><FIELD>` environment variables (docker compose sets these):
        dict, list and tuple fields take JSON, an optional field takes "" or "none" for None.
        An unknown variable with the prefix is an error: a misspelt setting must not be silently
        ignored."""
        environ = os.environ if environ is None else environ
        values: dict[str, Any] = {}
        for key, raw in environ.items():
            if not key.startswith(prefix):
                continue
            name = key[len(prefix) :].lower()
            if name not in cls.model_fields:
                known = ", ".join(prefix + f.upper() for f in cls.model_fields)
                raise ValueError(f"unknown setting {key}; known: {known}")
            annotation = cls.model_fields[name].annotation
            args = typing.get_args(annotation)
            optional = typing.get_origin(annotation) in (typing.Union, types.UnionType) and type(None) in args
            inner = [a for a in args if a is not type(None)] if optional else [annotation]
            if optional and raw.strip().lower() in ("", "none"):
                values[name] = None
            elif any(typing.get_origin(a) in (dict, list, tuple) or a in (dict, list, tuple) for a in inner):
                try:
                    values[name] = json.loads(raw)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{key} must be JSON: {exc}") from exc
            else:
                values[name] = raw
        return values
