"""The physics of every simulated vehicle: one JSBSim model and one position controller each.

A tick (`run_until`) is: the commanders' targets -> PX4-like position control of each
vehicle (`flight_control`) -> the attitude/rate/motor loops and rigid-body dynamics in
JSBSim at PHYSICS_HZ (C++, `jsbsim/aircraft/quadrotor`) -> state read back into each
vehicle's `BodyState` -> each commander's `update`. Only a handful of properties cross the
Python boundary per vehicle and tick, which is what keeps 50 vehicles faster than real time.
Wind and turbulence are JSBSim's (the airframe's drag is how they push the vehicle); a vehicle's
SIM_GUST_* parameters add a gust (and turbulence) on top of the steady wind while they are set.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import jsbsim
import numpy as np

from companion.frames import GeoOrigin
from sim_bridge.sim.flight_control import AttitudeCommand, PositionControl
from sim_bridge.sim.vehicle import MOTORS, Vehicle

PHYSICS_HZ = 250.0
MODEL_ROOT = Path(__file__).resolve().parent / "jsbsim"
MODEL = "quadrotor"
FT = 0.3048
REST_HEIGHT = 0.0588  # where the vehicle is dropped: centre of gravity above the ground on its feet, m
SETTLE_STEPS = 125  # let each vehicle settle on its feet before the clock starts
ON_GROUND_Z = 0.03  # feet within this of the ground and barely moving: landed
MAX_STEPS = 125  # after a stall, integrate at most 0.5 s per tick
# MIL-F-8785C turbulence severity (JSBSim's milspec table: 3 light, 4 moderate, 6 severe)
TURBULENCE = {"none": 0, "light": 3, "moderate": 4, "severe": 6}

_STATE = (
    "position/lat-geod-deg",
    "position/long-gc-deg",
    "position/h-sl-meters",
    "velocities/v-north-fps",
    "velocities/v-east-fps",
    "velocities/v-down-fps",
    "attitude/phi-rad",
    "attitude/theta-rad",
    "attitude/psi-rad",
    "velocities/p-rad_sec",
    "velocities/q-rad_sec",
    "velocities/r-rad_sec",
    "fcs/thrust-norm",
)
_COMMAND = ("fcs/roll-sp-rad", "fcs/pitch-sp-rad", "fcs/yaw-rate-sp-rps", "fcs/thrust-sp", "fcs/armed")


@dataclass(frozen=True)
class Wind:
    """Steady wind (ENU velocity of the air, m/s) and turbulence severity (a key of TURBULENCE)."""

    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: str = "none"

    @staticmethod
    def from_heading(speed: float, from_deg: float, turbulence: str = "none") -> Wind:
        """Meteorological convention: `from_deg` is where the wind blows from (0 north, 90 east)."""
        to = math.radians(from_deg + 180.0)
        return Wind((speed * math.sin(to), speed * math.cos(to), 0.0), turbulence)


class Fleet:
    """N JSBSim quadrotors flying the targets of N `Vehicle` commanders."""

    def __init__(self, vehicles: Sequence[Vehicle], geo: GeoOrigin, wind: Wind = Wind(), clock: float = 0.0) -> None:
        self.vehicles = list(vehicles)
        self.t = clock  # the time the physics has reached
        self.dropped_s = 0.0  # clock time skipped after stalls (not integrated): real time lost
        self.geo = geo
        self.controls = [PositionControl() for _ in self.vehicles]
        self._fdms = [self._load(i, v, wind) for i, v in enumerate(self.vehicles)]
        self._props = [[_node(f, name) for name in _STATE] for f in self._fdms]
        self._cmd = [[_node(f, name) for name in _COMMAND] for f in self._fdms]
        self._motor_ok = [[_node(f, f"fcs/motor-ok[{m}]") for m in range(MOTORS)] for f in self._fdms]
        self._failed: list[tuple[int, ...]] = [()] * len(self.vehicles)
        self.wind = wind
        self._gusts = [(0.0, 0.0, 0)] * len(self.vehicles)  # the SIM_GUST_* values applied
        self._rest = [self._settle(f, props) for f, props in zip(self._fdms, self._props, strict=True)]
        self._read(0.0)

    def _load(self, index: int, v: Vehicle, wind: Wind) -> jsbsim.FGFDMExec:
        jsbsim.FGJSBBase().debug_lvl = 0  # no banner on stdout: swarm-sim's first line is its ready line
        fdm = jsbsim.FGFDMExec(str(MODEL_ROOT))
        if not fdm.load_model(MODEL):
            raise RuntimeError(f"JSBSim could not load {MODEL_ROOT / 'aircraft' / MODEL}")
        fdm.set_dt(1.0 / PHYSICS_HZ)
        lat, lon, _ = self.geo.to_geodetic(v.home)
        fdm["ic/lat-geod-deg"], fdm["ic/long-gc-deg"] = lat, lon
        fdm["ic/terrain-elevation-ft"] = (self.geo.alt_m + v.home[2]) / FT
        fdm["ic/h-agl-ft"] = REST_HEIGHT / FT
        fdm["ic/psi-true-deg"] = math.degrees(v.heading)
        fdm["simulation/randomseed"] = index + 1  # turbulence differs between vehicles, repeatably
        fdm.run_ic()
        _set_wind(fdm, wind)
        return fdm

    def _gust(self, i: int, v: Vehicle) -> None:
        """Apply vehicle i's SIM_GUST_* parameters when they changed: the gust adds to the steady wind."""
        p = v.params
        gust = (p.gust_speed, p.gust_from_deg, p.gust_turbulence)
        if gust == self._gusts[i]:
            return
        self._gusts[i] = gust
        g = Wind.from_heading(gust[0], gust[1]).velocity
        turbulence = list(TURBULENCE)[gust[2]] if gust[2] else self.wind.turbulence
        w = self.wind.velocity
        _set_wind(self._fdms[i], Wind((w[0] + g[0], w[1] + g[1], w[2] + g[2]), turbulence))

    def _settle(self, fdm: jsbsim.FGFDMExec, props: list[jsbsim.FGPropertyNode]) -> float:
        """Sit the vehicle on its feet; its height then is the shared frame's z = 0 (ground level)."""
        for _ in range(SETTLE_STEPS):
            fdm.run()
        return props[2].get_double_value() - self.geo.alt_m

    def run_until(self, now: float) -> None:
        """Fly whole physics steps up to clock time `now` (at most MAX_STEPS: a stall is skipped, not
        replayed), then tick the commanders."""
        steps = math.floor((now - self.t) * PHYSICS_HZ + 1e-6)
        if steps < 1:
            return
        if steps > MAX_STEPS:
            self.dropped_s += now - self.t - MAX_STEPS / PHYSICS_HZ
        self.t = now if steps > MAX_STEPS else self.t + steps / PHYSICS_HZ
        steps = min(steps, MAX_STEPS)
        h = steps / PHYSICS_HZ
        for i, v in enumerate(self.vehicles):
            self._gust(i, v)
            b = v.body
            cmd = self.controls[i].step(
                v.target(), v.params, b.pos.tolist(), b.vel.tolist(), b.acc.tolist(), float(b.att[2]), b.on_ground, h
            )
            self._command(i, v, cmd)
        for _ in range(steps):
            for fdm in self._fdms:
                fdm.run()
        self._read(h)
        for v in self.vehicles:
            v.update(now)

    def _command(self, i: int, v: Vehicle, cmd: AttitudeCommand) -> None:
        r, p, y, t, armed = self._cmd[i]
        r.set_double_value(cmd.roll)
        p.set_double_value(cmd.pitch)
        y.set_double_value(cmd.yaw_rate)
        t.set_double_value(cmd.thrust)
        armed.set_double_value(1.0 if v.armed else 0.0)
        failed = tuple(v.motors_failed())
        if failed != self._failed[i]:
            self._failed[i] = failed
            for m, node in enumerate(self._motor_ok[i]):
                node.set_double_value(0.0 if m in failed else 1.0)

    def _read(self, h: float) -> None:
        for v, props, rest in zip(self.vehicles, self._props, self._rest, strict=True):
            lat, lon, alt, vn, ve, vd, phi, theta, psi, p, q, r, thrust = (n.get_double_value() for n in props)
            b = v.body
            pos = self.geo.to_enu(lat, lon, alt)
            pos[2] -= rest
            vel = np.array([ve * FT, vn * FT, -vd * FT])
            b.acc = (vel - b.vel) / h if h > 0.0 else np.zeros(3)
            b.pos, b.vel = pos, vel
            b.att = np.array([phi, theta, _wrap(psi)])
            b.rates = np.array([p, q, r])
            b.thrust = thrust
            b.on_ground = pos[2] < ON_GROUND_Z and abs(vel[2]) < 0.3


def _node(fdm: jsbsim.FGFDMExec, name: str) -> jsbsim.FGPropertyNode:
    """A property node of the model: a missing one fails the load, not the first tick (get_node gives None)."""
    node = fdm.get_property_manager().get_node(name)
    if node is None:
        raise RuntimeError(f"JSBSim model {MODEL} has no property {name}")
    return node


def _set_wind(fdm: jsbsim.FGFDMExec, wind: Wind) -> None:
    we, wn, wu = wind.velocity
    fdm["atmosphere/wind-north-fps"], fdm["atmosphere/wind-east-fps"] = wn / FT, we / FT
    fdm["atmosphere/wind-down-fps"] = -wu / FT
    severity = TURBULENCE[wind.turbulence]
    fdm["atmosphere/turb-type"] = 3 if severity else 0  # ttMilspec (Dryden), or none
    if severity:
        fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = math.hypot(we, wn) / FT
        fdm["atmosphere/turbulence/milspec/severity"] = severity


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
