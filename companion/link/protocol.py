"""The one interface every autopilot link backend implements (pymavlink, MAVSDK).

The daemon talks to an `AutopilotLink` only: a frozen `VehicleState` in, ENU commands out.
Conversions (NED, AMSL, the dialect's mode numbers) happen behind it, in the backend.
Commands block until the autopilot answers (or gives up), so the daemon runs them on a
worker thread, never on its tick.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from companion.flight.state import FlightMode, VehicleState
from companion.link.dialect import Dialect


@dataclass(frozen=True)
class CommandResult:
    """How the autopilot answered a command: `result` the MAV_RESULT name ("ACCEPTED", "DENIED", ...),
    None when no answer came; `detail` what the backend adds (MAVSDK's own result)."""

    command: str  # what was asked: "arm", "takeoff", "set_mode guided" (the autopilot's mode name), ...
    result: str | None
    detail: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == "ACCEPTED"

    def describe(self) -> str:
        said = "no COMMAND_ACK" if self.result is None else self.result
        return f"{said} ({self.detail})" if self.detail else said


@dataclass(frozen=True)
class LinkCounters:
    """What the link dropped: bytes that did not parse, signing rejections, values no vehicle reports."""

    malformed: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    rejected: int = 0


class AutopilotLink(Protocol):
    dialect: Dialect
    target_system: int  # the autopilot's MAVLink system id, 0 until heard

    def state(self) -> VehicleState:
        """The latest snapshot; it never waits for the autopilot, so it can be taken every tick."""
        ...

    def counters(self) -> LinkCounters: ...

    def arm(self) -> CommandResult: ...

    def disarm(self) -> CommandResult: ...

    def takeoff(self, altitude_up_m: float) -> CommandResult:
        """Take off to `altitude_up_m` above the shared origin (the backend converts to what the autopilot takes)."""
        ...

    def land(self) -> CommandResult: ...

    def set_mode(self, mode: FlightMode) -> CommandResult:
        """Enter the dialect's mode for `mode` (ValueError for a role not in `dialect.commanded`)."""
        ...

    def send_velocity(self, velocity_enu: np.ndarray, yaw_enu: float) -> None:
        """One velocity setpoint (ENU, m/s) holding the heading `yaw_enu` (rad, counter-clockwise from east)."""
        ...

    def close(self) -> None: ...
