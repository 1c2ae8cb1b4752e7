"""The flight core's settings: the config sections it reads, and the fixed settings of one flight.

`FlightSection` and `SafetySection` are the `[flight]` and `[safety]` tables of a drone's config
(companion.daemon.config) and what every evaluation flies with (their defaults, as a SIL drone's
generated config has them). `FlightSettings` is everything one `FlightCore` needs, built by
`flight_settings` from those sections, so the daemon and an evaluation cannot set it up apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from companion.control.formation import formation_depth
from companion.control.response import PX4_DEFAULT, VelocityResponse
from companion.control.types import ControllerSetup
from companion.flight.failsafes import SafetyLimits
from companion.flight.state import FlightMode
from companion.geometry import polygon_problem
from companion.mission import Vec2
from companion.safety.filter import SafetyEnvelope
from companion.settings import KeyProblem, Strict

SCAN_MAX_AGE_S = 0.5  # an older range scan is no longer where the walls are
GOAL_CLEARANCE_M = 2.0  # past the line by the formation's depth and this, a drone stops without waiting


class FlightSection(Strict):
    autostart: bool = Field(default=False, description="arm and fly at once, without waiting for a start")
    at_goal: Literal["hold", "land"] = "hold"
    takeoff_timeout_s: float = Field(default=30.0, gt=0.0)
    assemble_timeout_s: float = Field(
        default=45.0, gt=0.0, le=600.0, description="the swarm must be at altitude in offboard within this, or hold"
    )
    clock: Literal["wall", "vehicle"] = Field(
        default="wall",
        description="what paces the control ticks: the wall clock, or the autopilot's (a SITL below real time)",
    )


class SafetySection(Strict):
    geofence: list[Vec2] | None = Field(default=None, description="polygon, shared-frame ENU metres")
    min_altitude_m: float = Field(default=1.0, ge=0.0, le=500.0)
    max_altitude_m: float = Field(default=120.0, gt=0.0, le=500.0)
    max_speed_mps: float = Field(default=5.0, gt=0.0, le=20.0)
    min_separation_m: float = Field(default=0.5, gt=0.0, le=50.0, description="centre to centre")
    battery_min_pct: float = Field(default=20.0, ge=0.0, le=100.0)
    on_low_battery: Literal["land", "rtl"] = "land"
    on_neighbours_lost: Literal["hold", "continue"] = "hold"
    controller_fail_hold_s: float = Field(default=1.0, ge=0.0, le=10.0, description="brake this long, then hold")
    # the safety filter (companion/safety/filter.py) every mission command passes
    filter: bool = Field(default=True, description="false only for flight tests of a controller alone")
    obstacle_margin_m: float = Field(default=0.05, ge=0.0, le=10.0, description="kept beyond the radius from walls")
    brake_accel_mps2: float = Field(default=2.0, gt=0.0, le=20.0, description="the braking the filter counts on")
    position_sigma_k: float = Field(
        default=2.0,
        ge=0.0,
        le=10.0,
        description="margins grow by this many sigmas of the autopilot's position estimate",
    )
    position_sigma_m: float | None = Field(
        default=None,
        ge=0.0,
        le=10.0,
        description="the position 1-sigma to count on, m, in place of the autopilot's report (one known to misreport)",
    )
    dead_time_s: float = Field(default=0.15, ge=0.0, le=5.0, description="a tick and the link")
    max_vertical_speed_mps: float = Field(default=1.5, gt=0.0, le=10.0)
    silent_growth_mps: float = Field(default=0.5, ge=0.0, le=20.0, description="a silent drone's disc grows so")
    silent_max_growth_m: float = Field(default=1.5, ge=0.0, le=50.0, description="... up to this")
    silent_forget_s: float = Field(default=30.0, ge=0.0, le=600.0, description="a silent drone is kept so long")

    @field_validator("geofence")
    @classmethod
    def _fence(cls, v: list[Vec2] | None) -> list[Vec2] | None:
        if v is not None and (problem := polygon_problem(v)):
            raise ValueError(problem)
        return v

    @model_validator(mode="after")
    def _altitudes(self) -> SafetySection:
        if self.min_altitude_m >= self.max_altitude_m:
            raise KeyProblem(
                "min_altitude_m",
                f"{self.min_altitude_m:g} m is not below safety.max_altitude_m = {self.max_altitude_m:g} m",
            )
        return self


@dataclass(frozen=True)
class FlightSettings:
    """Fixed for a flight (a replan swaps `setup`): what the lifecycle, the failsafes and the filter need."""

    setup: ControllerSetup
    goal_line: float
    flight: FlightSection
    limits: SafetyLimits
    envelope: SafetyEnvelope | None  # None: the safety filter is off (flight tests of a controller alone)
    max_speed: float  # every command is bounded to this (horizontal) and max_vertical_speed
    max_vertical_speed: float
    heartbeat_timeout_s: float
    arm_mode: FlightMode | None  # the mode to confirm before arming (ArduPilot: GUIDED); None: any
    use_autopilot_scan: bool  # take the autopilot's range scan (OBSTACLE_DISTANCE)
    virtual_edges: tuple[np.ndarray, np.ndarray] | None  # walls to see as if sensed (a rehearsal passage)

    @property
    def goal_margin(self) -> float:
        """How far past the goal line a drone stops without waiting for its neighbours."""
        return formation_depth(self.setup.offsets) + GOAL_CLEARANCE_M


def safety_limits(s: SafetySection) -> SafetyLimits:
    return SafetyLimits(
        geofence=np.array(s.geofence, dtype=float) if s.geofence else None,
        min_altitude_m=s.min_altitude_m,
        max_altitude_m=s.max_altitude_m,
        battery_min_pct=s.battery_min_pct,
        on_low_battery=s.on_low_battery,
        on_neighbours_lost=s.on_neighbours_lost,
        controller_fail_hold_s=s.controller_fail_hold_s,
    )


def safety_envelope(s: SafetySection, radius: float, response: VelocityResponse = PX4_DEFAULT) -> SafetyEnvelope:
    return SafetyEnvelope(
        radius=radius,
        min_separation=s.min_separation_m,
        obstacle_margin=s.obstacle_margin_m,
        max_speed=s.max_speed_mps,
        max_vertical_speed=s.max_vertical_speed_mps,
        brake_accel=s.brake_accel_mps2,
        response=response,
        dead_time=s.dead_time_s,
        sigma_k=s.position_sigma_k,
        assumed_sigma=s.position_sigma_m,
        geofence=np.array(s.geofence, dtype=float) if s.geofence else None,
        altitude_band=(s.min_altitude_m, s.max_altitude_m),
        silent_growth=s.silent_growth_mps,
        silent_max_growth=s.silent_max_growth_m,
    )


def flight_settings(
    setup: ControllerSetup,
    goal_line: float,
    flight: FlightSection,
    safety: SafetySection,
    *,
    heartbeat_timeout_s: float = 3.0,
    arm_mode: FlightMode | None = None,
    use_autopilot_scan: bool = True,
    virtual_edges: tuple[np.ndarray, np.ndarray] | None = None,
) -> FlightSettings:
    return FlightSettings(
        setup=setup,
        goal_line=goal_line,
        flight=flight,
        limits=safety_limits(safety),
        envelope=safety_envelope(safety, setup.radius, setup.response) if safety.filter else None,
        max_speed=safety.max_speed_mps,
        max_vertical_speed=safety.max_vertical_speed_mps,
        heartbeat_timeout_s=heartbeat_timeout_s,
        arm_mode=arm_mode,
        use_autopilot_scan=use_autopilot_scan,
        virtual_edges=virtual_edges,
    )
