"""Controllers by name, so configs and harnesses pick one with a string.

`make_controller("erc", setup, {"k_form": 0.5})`. Parameters are checked here: an
unknown key or a bad value is a ValueError that names the key.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ValidationError

from companion.control.erc import ErcController, ErcParams
from companion.control.pfc import PfcController, PfcParams
from companion.control.prc import PrcController, PrcParams
from companion.control.straight import StraightController, StraightParams
from companion.control.types import Controller, ControllerSetup
from companion.control.vshape import VshapeController, VshapeParams
from companion.settings import validation_message

# name -> (parameter model, factory)
_FACTORIES: dict[str, tuple[type[BaseModel], Callable[[ControllerSetup, Any], Controller]]] = {
    "erc": (ErcParams, ErcController),
    "prc": (PrcParams, PrcController),
    "vshape": (VshapeParams, VshapeController),
    "pfc": (PfcParams, PfcController),
    "straight": (StraightParams, StraightController),
}
CONTROLLERS: tuple[str, ...] = tuple(_FACTORIES)
# the thesis' methods, compared by `eval` by default (`straight` only tests the safety filter)
FORMATION_CONTROLLERS: tuple[str, ...] = ("erc", "prc", "vshape", "pfc")


def check_params(name: str, params: dict | None = None) -> BaseModel:
    """The named controller's parameters, parsed; a ValueError naming the controller or the key if not."""
    if name not in _FACTORIES:
        raise ValueError(f"unknown controller {name!r}; allowed: {', '.join(CONTROLLERS)}")
    model = _FACTORIES[name][0]
    given = dict(params or {})
    unknown = sorted(set(given) - set(model.model_fields))
    if unknown:
        raise ValueError(f"{name}: unknown parameter {unknown[0]!r}; allowed: {', '.join(sorted(model.model_fields))}")
    try:
        return model.model_validate(given)
    except ValidationError as exc:
        raise ValueError(validation_message(f"{name} parameters", exc)) from None


def make_controller(name: str, setup: ControllerSetup, params: dict | None = None) -> Controller:
    """A new controller instance for one drone."""
    parsed = check_params(name, params)
    return _FACTORIES[name][1](setup, parsed)
