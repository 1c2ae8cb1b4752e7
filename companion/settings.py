"""Loading TOML files into validated models, with one-line errors that name the key.

The scenario loader and the companion's config loader both go through `load_toml_model`,
so every file a user writes fails the same way: `FILE: key.path: what is wrong`.
"""

from __future__ import annotations

import difflib
import tomllib
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from companion.errors import UserError

M = TypeVar("M", bound=BaseModel)


class Strict(BaseModel):
    """Base for file sections: unknown keys are errors (a typo must not pass silently)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def _describe(err: dict) -> str:
    path = ".".join(str(p) for p in err["loc"]) or "(top level)"
    kind = err["type"]
    if kind == "missing":
        return f"{path}: required key is missing"
    if kind == "extra_forbidden":
        return f"{path}: unknown key (check the spelling; see the bundled examples for the allowed keys)"
    msg = err["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    got = err.get("input")
    shown = "" if isinstance(got, dict) else f" (got {got!r})"
    return f"{path}: {msg}{shown}"


def _typo_hint(err: dict, errors: list[dict]) -> str:
    """For an unknown key next to a missing one, the likely intended spelling."""
    parent, name = err["loc"][:-1], str(err["loc"][-1])
    missing = [str(e["loc"][-1]) for e in errors if e["type"] == "missing" and e["loc"][:-1] == parent]
    close = difflib.get_close_matches(name, missing, n=1)
    return f"{'.'.join(str(p) for p in err['loc'])}: unknown key (did you mean {close[0]!r}?)" if close else ""


def validation_message(source: str, exc: ValidationError) -> str:
    """One line for the most telling problem (an unknown key explains a missing one); the count of the rest."""
    errors = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")
    first = _typo_hint(errors[0], errors) if errors[0]["type"] == "extra_forbidden" else ""
    first = first or _describe(errors[0])
    more = f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else ""
    return f"{source}: {first}{more}"


def read_toml(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read the file ({exc.__class__.__name__})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML: {exc}") from None


def parse_model(model: type[M], data: dict, source: str) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise UserError(validation_message(source, exc)) from None


def load_toml_model(model: type[M], path: Path) -> M:
    return parse_model(model, read_toml(Path(path)), str(path))
