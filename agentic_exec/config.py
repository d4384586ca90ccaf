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

from typing import Any, Self

from pydantic import BaseModel, ConfigDict, model_validator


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
