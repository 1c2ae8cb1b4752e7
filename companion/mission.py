"""What the swarm is asked to do: mission, formation and vehicle geometry.

These sections appear, with the same keys, in scenario files and in the companion's
field configuration, so they are declared once here.
"""

from __future__ import annotations

import math
import sys
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from companion.control.response import VelocityResponse
from companion.settings import Strict

# A coordinate past 1000 km is a typo (and squares of larger ones overflow where distances are compared).
MAX_COORDINATE = 1e6
Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
Vec2 = tuple[Coordinate, Coordinate]


class MissionSpec(Strict):
    direction: Vec2 = Field(description="u_ref, ENU (x east, y north); normalised on load")
    speed: float = Field(gt=0.0, le=15.0, description="v_ref, m/s")
    altitude: float = Field(gt=0.5, le=120.0, description="flight altitude above the swarm origin, m")
    goal_line: Coordinate = Field(description="done when <p, u_ref> >= goal_line, m")
    timeout_s: float = Field(default=240.0, gt=0.0, description="give up after this long in the SIL")

    @field_validator("direction")
    @classmethod
    def _unit(cls, v: Vec2) -> Vec2:
        n = math.hypot(*v)
        if not math.isfinite(n) or n < 1e-9:
            raise ValueError("must be a non-zero [x, y] vector")
        if abs(n - 1.0) <= 4.0 * sys.float_info.epsilon:
            return v  # already unit: dividing again could move the last digit (a saved config must load the same)
        return (v[0] / n, v[1] / n)

    @property
    def u_ref(self) -> np.ndarray:
        return np.array(self.direction, dtype=float)


class FormationSpec(Strict):
    shape: Literal["pentagon", "v", "line", "custom"] = "pentagon"
    spacing: float = Field(
        default=1.2, gt=0.0, le=50.0, description="circumradius (pentagon, grown past 5 slots) or neighbour spacing, m"
    )
    offsets: list[Vec2] | None = Field(default=None, description="custom shape: [forward, left] per slot, m")
    slots: list[int] | None = Field(
        default=None, description="the slot each drone flies (drone i in slot slots[i]); default drone i in slot i"
    )

    @model_validator(mode="after")
    def _custom_needs_offsets(self) -> FormationSpec:
        if self.shape == "custom" and not self.offsets:
            raise ValueError("shape 'custom' needs offsets = [[forward, left], ...], one per drone")
        if self.shape != "custom" and self.offsets is not None:
            raise ValueError("offsets are only used with shape = 'custom'")
        return self

    @field_validator("slots")
    @classmethod
    def _permutation(cls, v: list[int] | None) -> list[int] | None:
        if v is not None and sorted(v) != list(range(len(v))):
            raise ValueError(f"must list each slot 0..{len(v) - 1} once, got {v}")
        return v


class ResponseSpec(Strict):
    """The autopilot's horizontal velocity loop on this airframe (`companion.control.response`): PX4's gains as its
    parameters set them, the airframe's linear drag per unit mass, and the delay before a setpoint acts. The
    defaults are PX4 v1.16's on SIH's quadrotor; a vehicle tuned otherwise sets its own, so the filter and
    the predictive controllers brake as early as that vehicle needs."""

    vel_p_acc: float = Field(default=1.8, gt=0.0, le=20.0, description="MPC_XY_VEL_P_ACC, 1/s")
    vel_i_acc: float = Field(default=0.4, gt=0.0, le=60.0, description="MPC_XY_VEL_I_ACC, 1/s^2")
    vel_d_acc: float = Field(default=0.2, ge=0.0, le=2.0, description="MPC_XY_VEL_D_ACC")
    drag_per_mass: float = Field(default=1.0, ge=0.0, le=20.0, description="linear drag / mass, 1/s")
    delay_s: float = Field(default=0.15, ge=0.0, le=2.0, description="setpoint to thrust, s")

    def model(self) -> VelocityResponse:
        return VelocityResponse(self.vel_p_acc, self.vel_i_acc, self.vel_d_acc, self.drag_per_mass, self.delay_s)


class VehicleSpec(Strict):
    radius: float = Field(default=0.2, gt=0.0, le=5.0, description="body radius r, m")
    sensing_range: float = Field(default=3.0, gt=0.0, le=100.0, description="range sensor radius r_s, m")
    max_speed: float = Field(default=1.5, gt=0.0, le=20.0, description="v_max, m/s")
    max_accel: float = Field(default=2.0, gt=0.0, le=20.0, description="u_max, m/s^2")
    response: ResponseSpec = ResponseSpec()
