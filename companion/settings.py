"""Loading TOML files into validated models, with one-line errors that name the key.

The scenario loader and the companion's config loader both go through `load_toml_model`,
so every file a user writes fails the same way: `FILE: key.path: what is wrong`.
"""

from __future__ import annotations

import difflib
import tomllib
import types
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar, Union, get_args, get_origin

from pydantic import BaseModel, ConfigDict, ValidationError
from pydantic_core import ErrorDetails

from companion.errors import UserError

M = TypeVar("M", bound=BaseModel)


class Strict(BaseModel):
    """Base for file sections: unknown keys are errors (a typo must not pass silently)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class KeyProblem(ValueError):
    """Raised by a (cross-field) validator to blame one key: `key` is dotted, relative to the model validated.

    In a section's validator `KeyProblem("baud", ...)` reads `autopilot.baud: ...`; in the file's
    top-level validator `KeyProblem("safety.geofence", ...)` reads `safety.geofence: ...`.
    """

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key, self.message = key, message


def _describe(err: ErrorDetails) -> str:
    path = ".".join(str(p) for p in err["loc"]) or "(top level)"
    kind = err["type"]
    problem = (err.get("ctx") or {}).get("error")
    if isinstance(problem, KeyProblem):
        return f"{'.'.join([*(str(p) for p in err['loc']), problem.key])}: {problem.message}"
    if kind == "missing":
        return f"{path}: required key is missing"
    if kind == "extra_forbidden":
        return f"{path}: unknown key (check the spelling; see the bundled examples for the allowed keys)"
    if kind == "model_type":
        section = "" if not err["loc"] or isinstance(err["loc"][-1], int) else f", a [{path}] section"
        return f"{path}: must be a table of keys{section} (got {err.get('input')!r})"
    msg = err["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    got = err.get("input")
    shown = "" if isinstance(got, dict) else f" (got {got!r})"
    return f"{path}: {msg}{shown}"


def _strip_optional(t: Any) -> Any:
    if get_origin(t) in (Union, types.UnionType):
        rest = [a for a in get_args(t) if a is not type(None)]
        return rest[0] if len(rest) == 1 else None
    return t


def _allowed_keys(model: type[BaseModel] | None, loc: tuple) -> list[str]:
    """The keys the section at `loc` accepts (empty when the path cannot be followed)."""
    t: Any = model
    for part in loc:
        t = _strip_optional(t)
        if isinstance(part, int):
            args = get_args(t)
            t = args[0] if get_origin(t) in (list, tuple) and args else None
        elif isinstance(t, type) and issubclass(t, BaseModel) and part in t.model_fields:
            t = t.model_fields[part].annotation
        else:
            return []
    t = _strip_optional(t)
    return list(t.model_fields) if isinstance(t, type) and issubclass(t, BaseModel) else []


def _typo_hint(err: ErrorDetails, errors: Sequence[ErrorDetails], model: type[BaseModel] | None = None) -> str:
    """For an unknown key: the likely intended spelling (a missing key first) and the keys allowed there."""
    parent, name = err["loc"][:-1], str(err["loc"][-1])
    missing = [str(e["loc"][-1]) for e in errors if e["type"] == "missing" and e["loc"][:-1] == parent]
    allowed = _allowed_keys(model, parent)
    close = difflib.get_close_matches(name, missing, n=1) or difflib.get_close_matches(name, allowed, n=1)
    hints = ([f"did you mean {close[0]!r}?"] if close else []) + ([f"allowed: {', '.join(allowed)}"] if allowed else [])
    return f"{'.'.join(str(p) for p in err['loc'])}: unknown key ({' '.join(hints)})" if hints else ""


def validation_message(source: str, exc: ValidationError, model: type[BaseModel] | None = None) -> str:
    """One line for the most telling problem (an unknown key explains a missing one); the count of the rest."""
    errors = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")
    first = _typo_hint(errors[0], errors, model) if errors[0]["type"] == "extra_forbidden" else ""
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


def parse_model(model: type[M], data: dict, source: str, context: dict | None = None) -> M:
    """Validate `data`; `context` reaches the validators (e.g. `base_dir` for relative file paths)."""
    try:
        return model.model_validate(data, context=context)
    except ValidationError as exc:
        raise UserError(validation_message(source, exc, model)) from None


def load_toml_model(model: type[M], path: Path, context: dict | None = None) -> M:
    return parse_model(model, read_toml(Path(path)), str(path), context)
