"""The real-time loop: N vehicles, N MAVLink endpoints, one selector, one clock.

A single thread wakes for incoming datagrams (handled immediately, so setpoint timing is
what the client sent) and on a 50 Hz tick (PX4's position-control rate), which flies the
fleet up to the wall clock (JSBSim at 250 Hz, five steps a tick), checks contacts and
emits the streams. It logs how well it keeps real time every 10 s and on exit (`loop_stats`).
"""

from __future__ import annotations

import json
import math
import selectors
import time
from array import array
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from companion.errors import UserError
from companion.frames import GeoOrigin
from companion.link.px4 import VEHICLE_PORT_OFFSET
from companion.scenario import Scenario
from sim_bridge.sim.collisions import Contact, ContactDetector
from sim_bridge.sim.estimate import GRADES, EstimateError
from sim_bridge.sim.fleet import Fleet, Wind
from sim_bridge.sim.lidar import Lidar
from sim_bridge.sim.mavlink_endpoint import VehicleEndpoint
from sim_bridge.sim.params import Params
from sim_bridge.sim.personality import PX4, Personality
from sim_bridge.sim.truth_log import TruthLog
from sim_bridge.sim.vehicle import Vehicle

TICK_S = 0.02


def local_port_offset(vehicles: int) -> int:
    """Vehicle i sends from base + this + i. PX4 SITL's 40 (14580+i) up to 40 vehicles; beyond, the
    send-from ports would run into the companions' base+i (vehicle 40 would take drone 40's port), so
    they start right after them."""
    return max(VEHICLE_PORT_OFFSET, vehicles)


LOOP_WINDOW_S = 10.0  # how often run() logs how well it keeps real time


def _params(personality: Personality, values: Mapping[str, float]) -> Params:
    params = Params(autopilot=personality.name)
    for name, value in values.items():
        if (why := params.set(name, value)) is not None:
            raise UserError(f"--param {name}={value:g}: {why} (autopilot {personality.name})")
    return params


class Simulator:
    """Owns the vehicles and their sockets; `open`, then `run` until `stop` or a duration."""

    def __init__(
        self,
        scenario: Scenario,
        base_port: int,
        truth_log: str | Path | None = None,
        log: Callable[[str], None] | None = None,
        gcs_port: int | None = None,
        personality: Personality = PX4,
        param_values: Mapping[str, float] | None = None,
        signing_key: bytes | None = None,
    ) -> None:
        """`personality`: which autopilot each vehicle is; `param_values`: parameters set before boot
        (e.g. SIM_BOOT_TIME), by MAVLink name; a refused one raises UserError; `signing_key`: every
        vehicle signs with it and acts only on what is signed with it (MAVLink 2 signing)."""
        self.scenario = scenario
        self.base_port = base_port
        self._truth_path = truth_log
        self.truth: TruthLog | None = None
        self._log = log or (lambda _text: None)
        self._stop = False
        self._boot = boot = time.monotonic()
        geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
        lidar = Lidar(scenario.polygons(), scenario.vehicle.sensing_range)
        ux, uy = scenario.mission.u_ref
        heading = math.atan2(ux, uy)  # face the travel direction (NED yaw from north)
        self.vehicles: list[Vehicle] = []
        self.endpoints: list[VehicleEndpoint] = []
        starts = scenario.start_positions()
        n = len(starts)
        grade = GRADES[scenario.positioning.grade]
        for i, start in enumerate(starts):
            estimate = EstimateError(grade, (scenario.swarm.seed, i))
            v = Vehicle(
                start, _params(personality, param_values or {}), heading, personality=personality, boot_time=boot,
                estimate=estimate,
            )  # fmt: skip
            ep = VehicleEndpoint(i, v, lidar, geo, base_port, boot, on_event=self._say_for(i + 1), gcs_port=gcs_port,
                                 signing_key=signing_key)  # fmt: skip
            ep.local = (ep.local[0], base_port + local_port_offset(n) + i)  # bound in open()
            v.on_event = ep.vehicle_event  # vehicle events: the log and a STATUSTEXT to the client
            self.vehicles.append(v)
            self.endpoints.append(ep)
        w = scenario.wind
        self.fleet = Fleet(self.vehicles, geo, Wind.from_heading(w.speed, w.from_deg, w.turbulence), clock=boot)
        self.contacts = ContactDetector(scenario.polygons(), scenario.vehicle.radius)
        self.contact_log: list[Contact] = []
        self._tick_s = array("d")  # each tick's compute time, for loop_stats
        self._late: list[float] = []  # monotonic times of ticks that came a whole period late
        self._run_wall = (0.0, 0.0)  # monotonic start and end of run()
        self._dropped0 = 0.0

    def _say_for(self, sysid: int) -> Callable[[str], None]:
        return lambda text: self._log(f"vehicle {sysid}: {text}")

    def cut_link(self, index: int, start_s: float, duration_s: float) -> None:
        """Cut vehicle `index`'s MAVLink link from `start_s` after start for `duration_s` seconds."""
        self.endpoints[index].cut_link(self._boot + start_s, duration_s)

    def open(self) -> None:
        """Bind every socket (all or none) and open the truth log; raises UserError."""
        try:
            for ep in self.endpoints:
                ep.open()
            if self._truth_path is not None:
                self.truth = TruthLog(self._truth_path)
        except BaseException:
            self.close()
            raise

    def ready_line(self) -> str:
        n, b, off = len(self.endpoints), self.base_port, self.endpoints[0].local[1] - self.base_port
        return f"swarm-sim ready: {n} vehicles, ports {b + off}-{b + off + n - 1} -> {b}-{b + n - 1}"

    def stop(self) -> None:
        self._stop = True

    def run(self, duration: float | None = None) -> None:
        sel = selectors.DefaultSelector()
        for ep in self.endpoints:
            sel.register(ep.bound(), selectors.EVENT_READ, ep)
        start = next_tick = time.monotonic()
        self._run_wall = (start, start)
        window = (start, 0, 0, self.fleet.dropped_s)  # since when: ticks, late ticks, dropped physics
        try:
            while not self._stop:
                events = sel.select(max(0.0, next_tick - time.monotonic()))
                if events:
                    arrived = time.monotonic()
                    if arrived - self.fleet.t >= TICK_S:
                        self.step(arrived)  # a late loop flies up to now first: a setpoint never acts before it came
                    for key, _ in events:
                        key.data.receive(arrived)
                now = time.monotonic()
                if now < next_tick:
                    continue
                self.tick(now)
                self._tick_s.append(time.monotonic() - now)
                if len(self._tick_s) == 1:  # the first tick catches up from boot: that gap is not the loop's
                    self._dropped0 = self.fleet.dropped_s
                    window = (*window[:3], self._dropped0)
                next_tick += TICK_S
                if next_tick < now:  # a whole tick late: the loop could not keep up
                    self._late.append(now)
                    next_tick = now + TICK_S
                if now - window[0] >= LOOP_WINDOW_S:
                    self._log("loop-window " + json.dumps(self._window_stats(window, now)))
                    window = (now, len(self._tick_s), len(self._late), self.fleet.dropped_s)
                if duration is not None and now - start >= duration:
                    break
        finally:
            sel.close()
            self._run_wall = (start, time.monotonic())

    def tick(self, now: float) -> None:
        """Fly up to `now` (monotonic clock), crash what touched, send what is due."""
        self.step(now)
        self.send_streams(now)
        if self.truth is not None:
            self.truth.maybe_record(time.time(), self.vehicles)

    def step(self, now: float) -> None:
        """The step loop: physics and flight control up to `now`, then contacts."""
        self.fleet.run_until(now)
        self._check_contacts(now)

    def send_streams(self, now: float) -> None:
        for ep in self.endpoints:
            ep.send_due(now)

    def _check_contacts(self, now: float) -> None:
        for c in self.contacts.check(now, np.array([v.pos for v in self.vehicles])):
            self.contact_log.append(c)
            self._log(
                f"t={now - self._boot:.2f} s contact: {c.kind}, vehicles {[i + 1 for i in c.ids]}, {c.distance:.2f} m"
            )
            for i in c.ids:
                self.vehicles[i].crash(c.describe(i))

    def stats(self) -> Counter[str]:
        total: Counter[str] = Counter()
        for ep in self.endpoints:
            total.update(ep.stats)
        return total

    def _window_stats(self, since: tuple[float, int, int, float], end: float) -> dict[str, float]:
        """The loop from `since` (a time, the tick and late-tick counts and dropped physics then) to `end`."""
        t0, k0, late0, dropped0 = since
        wall = end - t0
        ticks = np.frombuffer(self._tick_s, dtype=float)[k0:]
        if not len(ticks) or wall <= 0.0:
            return {"t": round(time.time(), 2), "wall_s": round(wall, 2), "ticks": 0}
        return {
            "t": round(time.time(), 2),  # wall clock at the window's end, to line it up with the flight logs
            "wall_s": round(wall, 2),
            "real_time_factor": round(1.0 - (self.fleet.dropped_s - dropped0) / wall, 4),
            "ticks": len(ticks),
            "late_ticks": len(self._late) - late0,
            "tick_ms_p50": round(float(np.percentile(ticks, 50)) * 1e3, 3),
            "tick_ms_p99": round(float(np.percentile(ticks, 99)) * 1e3, 3),
            "tick_ms_max": round(float(ticks.max()) * 1e3, 3),
            "busy": round(float(ticks.sum()) / wall, 4),
        }

    def loop_stats(self) -> dict[str, float]:
        """How well the last run() kept real time: physics time over wall time (below 1 only where stalls
        were skipped), ticks a whole period late, each tick's wall time (compute, and waiting for a core
        on a loaded machine) and the loop's busy share. run() logs the same every LOOP_WINDOW_S."""
        return self._window_stats((self._run_wall[0], 0, 0, self._dropped0), self._run_wall[1])

    def close(self) -> None:
        if self.truth is not None:
            self.truth.close()
        for ep in self.endpoints:
            ep.close()
