"""Operator control messages v1 (CONTROL.md is the normative spec): commands, per-drone acks, status.

JSON (UTF-8) rather than a packed layout: these are a few messages a minute, read by
people and by ground-station scripts in any language, so legibility beats bytes. Parsing
is strict (unknown keys, wrong types and out-of-range values are errors) and every
rejection raises a `ControlError` whose `reason` names the receiver's counter, as for
the state message.
"""

from __future__ import annotations

import json
import secrets
from typing import Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from companion.mission import FormationSpec, Vec2
from companion.settings import validation_message

CONTROL_VERSION: Final = 1
MAX_CONTROL_BYTES = 4096
FLIGHT_COMMANDS = ("start", "hold", "land", "rtl")
PLAN_COMMANDS = ("goal", "formation")
CommandName = Literal["start", "hold", "land", "rtl", "goal", "formation"]


class ControlError(ValueError):
    """A control payload we cannot act on; `reason` is the counter it is counted under."""

    reason = "command_malformed"


class ForeignSwarm(ControlError):
    """A well-formed command for another swarm (two swarms sharing a mesh, or a mistyped --swarm)."""

    reason = "command_foreign_swarm"


class OversizedControl(ControlError):
    reason = "command_oversized"


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class GoalArgs(_Message):
    """A new goal: any of the mission's keys; the rest stay as they are."""

    direction: Vec2 | None = None
    speed: float | None = Field(default=None, gt=0.0, le=15.0)
    goal_line: float | None = Field(default=None, allow_inf_nan=False)
    altitude: float | None = Field(default=None, gt=0.5, le=120.0)


class FormationArgs(_Message):
    """A new formation: shape and/or spacing (custom shapes need one offset per drone)."""

    shape: Literal["pentagon", "v", "line", "custom"] | None = None
    spacing: float | None = Field(default=None, gt=0.0, le=50.0)
    offsets: list[Vec2] | None = None


_ARGS: dict[str, type[_Message] | None] = {"goal": GoalArgs, "formation": FormationArgs}


class Command(_Message):
    """What `swarm-ctl` publishes on `swarm/<swarm>/command`; `drones` None means every drone."""

    v: Literal[1] = CONTROL_VERSION
    swarm: str
    id: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")
    cmd: CommandName
    drones: list[int] | None = None
    args: dict[str, Any] = {}

    def for_drone(self, drone_id: int) -> bool:
        return self.drones is None or drone_id in self.drones

    def goal(self) -> GoalArgs:
        return GoalArgs.model_validate(self.args)

    def formation(self) -> FormationArgs:
        return FormationArgs.model_validate(self.args)


class Ack(_Message):
    """One drone's answer to one command, on `swarm/<swarm>/drone/<id>/ack`."""

    v: Literal[1] = CONTROL_VERSION
    swarm: str
    id: str
    drone: int
    cmd: CommandName
    accepted: bool
    phase: str  # the drone's lifecycle phase after acting on it
    why: str = ""


class DroneStatus(_Message):
    """A drone's reply to a status query on `swarm/<swarm>/drone/<id>/status` (see CONTROL.md §4)."""

    v: Literal[1] = CONTROL_VERSION
    swarm: str
    drone: int
    size: int  # the swarm's size (drone ids are 0..size-1): lets the operator notice a drone that does not answer
    t: float  # wall clock of the snapshot, Unix s
    phase: str
    mode: str  # the autopilot's flight mode
    armed: bool
    controller: str
    ctl_mode: str  # formation | tailgating
    kappa: float
    position: tuple[float, float, float] | None  # ENU, shared frame; None until the autopilot has a fix
    velocity: tuple[float, float, float] | None
    battery_pct: float | None
    autopilot_heard_s: float | None  # age of the last autopilot heartbeat; None: never heard
    neighbours: list[int]
    deadline_misses: int
    ticks: int
    bus: dict[str, int]  # the state bus's counters
    control: dict[str, int]  # this endpoint's command counters
    mission: dict[str, Any]
    formation: dict[str, Any]


def new_command(swarm: str, cmd: str, drones: list[int] | None = None, args: dict | None = None) -> Command:
    """A command with a fresh id (drones answer a repeated id with the same ack, so resending is safe)."""
    # validated from a dict: `cmd` is the operator's string, which the model checks against CommandName
    command = Command.model_validate(
        {"swarm": swarm, "id": secrets.token_hex(8), "cmd": cmd, "drones": drones, "args": args or {}}
    )
    check_args(command)
    return command


def check_args(command: Command) -> None:
    """ValueError naming the argument when `args` do not fit the command."""
    model = _ARGS.get(command.cmd)
    if model is None:
        if command.args:
            raise ValueError(f"{command.cmd} takes no arguments, got {sorted(command.args)}")
        return
    try:
        parsed = model.model_validate(command.args)
    except ValidationError as exc:
        raise ValueError(validation_message(f"{command.cmd}", exc, model)) from None
    if not parsed.model_dump(exclude_none=True):
        raise ValueError(f"{command.cmd} needs at least one of: {', '.join(model.model_fields)}")
    if isinstance(parsed, FormationArgs) and parsed.shape is not None:
        # the same rule as a config file's [formation] section
        try:
            FormationSpec.model_validate(parsed.model_dump(exclude_none=True))
        except ValidationError as exc:
            raise ValueError(validation_message("formation", exc, FormationSpec)) from None


def encode(message: _Message) -> bytes:
    return message.model_dump_json(exclude_none=False).encode()


def _parse(payload: bytes, model: type[_Message]) -> Any:
    if len(payload) > MAX_CONTROL_BYTES:
        raise OversizedControl(f"{len(payload)} bytes > {MAX_CONTROL_BYTES}")
    try:
        data = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ControlError(f"not JSON: {exc.__class__.__name__}") from None
    if not isinstance(data, dict):
        raise ControlError("not a JSON object")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ControlError(validation_message(model.__name__, exc, model)) from None


def decode_command(payload: bytes, swarm_id: str) -> Command:
    """A command for this swarm, or a ControlError (malformed, oversized, foreign swarm, bad arguments)."""
    command = _parse(payload, Command)
    if command.swarm != swarm_id:
        raise ForeignSwarm(f"for swarm {command.swarm!r}, this is {swarm_id!r}")
    try:
        check_args(command)
    except ValueError as exc:
        raise ControlError(str(exc)) from None
    return command


def decode_ack(payload: bytes) -> Ack:
    return _parse(payload, Ack)


def decode_status(payload: bytes) -> DroneStatus:
    return _parse(payload, DroneStatus)
