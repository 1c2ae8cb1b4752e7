"""The "jsbsim" plant of `swarm-sil eval`: the simulator's vehicles, flown in-process on a lockstep clock.

The point-mass plants of `sim_bridge.eval.harness` say how a controller flies an idealised
vehicle; this one flies the vehicles `swarm-sim` serves (a JSBSim quadrotor each under the
PX4-like commander and position loop, `sim_bridge.sim.fleet` / `vehicle`), without MAVLink or
Zenoh, through the evaluation loop (`sim_bridge.eval.loop`): each drone's flight core runs the
daemon's whole lifecycle against its vehicle's commander — arm, take off to the mission
altitude, stream setpoints, switch to offboard, fly, hold past the goal — with its failsafes and
safety filter. The track (every 0.02 s physics tick, from the ground) and the controllers'
traces go through the SIL's scoring, whose mission starts at the first offboard sample. Walls
are not physical here, as in the harness: a drone inside one is scored as a collision.
"""

from __future__ import annotations

import time

import numpy as np

from companion.control.registry import make_controller
from companion.flight.core import Answer, FlightCore
from companion.flight.lifecycle import Phase, Want
from companion.flight.state import VehicleState
from companion.frames import GeoOrigin
from companion.link import px4
from companion.scenario import Scenario
from sim_bridge.eval.harness import eval_settings, setups_for, with_seed
from sim_bridge.eval.logged import LoggedFlight
from sim_bridge.eval.loop import StallWatch, fly_loop
from sim_bridge.scoring.truth import TruthTrack
from sim_bridge.sim.fleet import Fleet, Wind
from sim_bridge.sim.simulator import TICK_S
from sim_bridge.sim.vehicle import LandedState, Result, Vehicle

GEO = GeoOrigin(47.397742, 8.545594, 488.0)  # any origin: the flight is scored in ENU
DT = 0.1  # control period, s (5 physics ticks)


class JsbsimFleet:
    """The loop's plant: the simulator's fleet, its vehicles' commanders answering the cores' commands."""

    def __init__(self, vehicles: list[Vehicle]):
        self.vehicles = vehicles
        self.fleet = Fleet(vehicles, GEO, Wind())
        self.t = 0.0
        self.ts: list[float] = []
        self.ps: list[np.ndarray] = []
        self.vs: list[np.ndarray] = []
        self.modes: list[list[str]] = []
        self.armed: list[list[bool]] = []
        self._sample()

    def vehicle(self, i: int, now: float) -> VehicleState:
        v = self.vehicles[i]
        mode, name = px4.DIALECT.decode_mode(v.custom_mode)  # what its HEARTBEAT would say, read as the link does
        airborne = v.landed_state == LandedState.IN_AIR
        return VehicleState(now, mode, name, v.armed, airborne, v.pos.copy(), v.vel.copy(), v.heading)

    def carry_out(self, i: int, want: Want, now: float) -> Answer:
        v = self.vehicles[i]
        if want.kind == "arm":
            result = v.arm(now)
        elif want.kind == "takeoff":
            result = v.takeoff(now, want.altitude)
        elif want.kind == "land":
            result = v.set_mode("land", now)
        else:
            result = v.set_mode(str(want.mode), now)
        return Answer(0, result == Result.ACCEPTED, result.name)

    def setpoints(self, commands: list[np.ndarray | None], now: float) -> None:
        for v, c in zip(self.vehicles, commands, strict=True):
            if c is not None:
                v.velocity_setpoint(now, c)

    def run_until(self, t: float) -> None:
        while self.t < t - 1e-9:
            self.t += TICK_S
            self.fleet.run_until(self.t)
            self._sample()

    def _sample(self) -> None:
        self.ts.append(self.t)
        self.ps.append(np.array([v.pos for v in self.vehicles]))
        self.vs.append(np.array([v.vel for v in self.vehicles]))
        self.modes.append([v.mode for v in self.vehicles])
        self.armed.append([v.armed for v in self.vehicles])

    def track(self) -> TruthTrack:
        return TruthTrack(
            t=np.array(self.ts),
            position=np.array(self.ps),
            velocity=np.array(self.vs),
            mode=np.array(self.modes, dtype=object),
            armed=np.array(self.armed, dtype=bool),
        )


def fly_jsbsim(
    scenario: Scenario,
    controller: str,
    seed: int,
    time_limit: float | None = None,
    goal_margin_s: float = 0.5,
    plant: str = "jsbsim",
) -> LoggedFlight:
    """One flight from the ground, as the scoring reads it."""
    sc = with_seed(scenario, seed)
    setups = setups_for(sc, DT)
    cores = [
        FlightCore(
            eval_settings(sc, s), make_controller(controller, s), phase=Phase.WAIT_HEALTHY, stopwatch=time.thread_time
        )
        for s in setups
    ]  # decisions timed in CPU time, as the harness' (sim_bridge.eval.harness)
    fleet = JsbsimFleet([Vehicle(tuple(p)) for p in sc.start_positions()])
    run = fly_loop(
        sc,
        cores,
        fleet,
        DT,
        time_limit=sc.mission.timeout_s if time_limit is None else time_limit,
        goal_margin_s=goal_margin_s,
        stall=StallWatch(sc.mission.u_ref),
    )
    return LoggedFlight(sc, controller, plant, fleet.track(), run.traces(), DT, run.ended)
