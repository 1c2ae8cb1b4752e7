"""One drone's daemon: read -> observe -> decide -> send, at a fixed rate.

Each tick takes a telemetry snapshot from the link, the live neighbours from the bus
and the latest range scan, asks the (pure) controller for a Decision, streams it to
the autopilot when the lifecycle says so, publishes this drone's state and writes a
line to the flight log. Commands that wait for an ACK run on a worker thread so a
slow autopilot never stalls the tick.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
from pydantic import ValidationError

from companion.bus.control_endpoint import DroneControl
from companion.bus.control_messages import PLAN_COMMANDS, Command, DroneStatus, encode
from companion.bus.faults import BusFaults
from companion.bus.wire import Health, StateMessage
from companion.bus.zenoh_bus import SwarmBus
from companion.control.formation import formation_depth
from companion.control.registry import make_controller
from companion.control.types import Controller, ControllerSetup, Decision, Observation, controller_setup
from companion.daemon.config import CompanionConfig, load_virtual_obstacles
from companion.daemon.failsafes import BRAKE, Action, Failsafes, SafetyLimits
from companion.daemon.flight_log import FlightLog
from companion.daemon.lifecycle import (
    OFFBOARD_EXPECTED,
    OPERATOR_HANDS_OFF,
    STREAMING,
    TERMINAL,
    Phase,
    operator_verdict,
)
from companion.frames import GeoOrigin
from companion.geometry import polygon_edges, ray_distances
from companion.link.factory import open_link
from companion.link.mavlink_link import CommandResult
from companion.link.obstacle_distance import obstacle_points
from companion.link.telemetry import Telemetry
from companion.mission import FormationSpec, MissionSpec
from companion.safety.filter import SafetyEnvelope, SafetyFilter
from companion.settings import KeyProblem, validation_message

PRIME_S = 1.0  # PX4 engages offboard only after about 1 s of setpoint stream
TAKEOFF_TOLERANCE_M = 0.3
SCAN_MAX_AGE_S = 0.5
RETRY_S = 1.0
LANDED_IN_AIR = 2  # MAV_LANDED_STATE_IN_AIR
VIRTUAL_RAYS = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)  # as the 72 sectors of OBSTACLE_DISTANCE


def setup_of(cfg: CompanionConfig) -> ControllerSetup:
    return controller_setup(
        cfg.drone_id, cfg.swarm.size, cfg.mission, cfg.formation, cfg.vehicle, 1.0 / cfg.controller.rate_hz
    )


def tls_files(cfg: CompanionConfig) -> tuple[str, str | None, str | None] | None:
    t = cfg.zenoh.tls
    if t is None:
        return None
    return str(t.root_ca), (str(t.cert) if t.cert else None), (str(t.key) if t.key else None)


def safety_limits(cfg: CompanionConfig) -> SafetyLimits:
    s = cfg.safety
    return SafetyLimits(
        geofence=np.array(s.geofence, dtype=float) if s.geofence else None,
        min_altitude_m=s.min_altitude_m,
        max_altitude_m=s.max_altitude_m,
        battery_min_pct=s.battery_min_pct,
        on_low_battery=s.on_low_battery,
        on_neighbours_lost=s.on_neighbours_lost,
        controller_fail_hold_s=s.controller_fail_hold_s,
    )


def safety_envelope(cfg: CompanionConfig) -> SafetyEnvelope:
    s = cfg.safety
    return SafetyEnvelope(
        radius=cfg.vehicle.radius,
        min_separation=s.min_separation_m,
        obstacle_margin=s.obstacle_margin_m,
        max_speed=s.max_speed_mps,
        max_vertical_speed=s.max_vertical_speed_mps,
        brake_accel=s.brake_accel_mps2,
        latency=s.response_s,
        dead_time=s.dead_time_s,
        geofence=np.array(s.geofence, dtype=float) if s.geofence else None,
        altitude_band=(s.min_altitude_m, s.max_altitude_m),
        silent_growth=s.silent_growth_mps,
        silent_max_growth=s.silent_max_growth_m,
    )


def progress(position: np.ndarray, mission: MissionSpec) -> float:
    """How far along u_ref a point is: the goal is reached at mission.goal_line."""
    return float(np.dot(position[:2], mission.u_ref))


class Companion:
    def __init__(self, cfg: CompanionConfig, controller: Controller):
        self.cfg = cfg
        self.origin = GeoOrigin(cfg.origin.lat_deg, cfg.origin.lon_deg, cfg.origin.alt_m)
        self.setup = setup_of(cfg)
        self.controller = controller
        self.heading = math.atan2(self.setup.u_ref[1], self.setup.u_ref[0])
        virtual = load_virtual_obstacles(cfg)
        self.virtual_edges = polygon_edges(virtual) if virtual else None
        self.log = FlightLog(cfg.log.dir, cfg.drone_id)
        ap = cfg.autopilot
        tlog = cfg.log.dir / f"drone-{cfg.drone_id}.tlog" if cfg.log.tlog else None
        self.link = open_link(
            ap.url, ap.dialect, ap.backend, cfg.drone_id + 1, baud=ap.baud, tlog=tlog, signing_key=ap.signing_key
        )
        self.dialect = self.link.dialect
        try:  # an open Zenoh session keeps the process from exiting: close what was opened if a later part fails
            self.bus = SwarmBus(
                swarm_id=cfg.swarm.id,
                drone_id=cfg.drone_id,
                listen=cfg.zenoh.listen,
                connect=cfg.zenoh.connect,
                multicast_scouting=cfg.zenoh.multicast_scouting,
                mode=cfg.zenoh.mode,
                multicast_interface=cfg.zenoh.multicast_interface,
                tls=tls_files(cfg),
                config_file=cfg.zenoh.config_file,
                late_after=cfg.zenoh.neighbour_timeout_s,
                faults=BusFaults(cfg.faults.inject, seed=cfg.drone_id) if cfg.faults.inject else None,
            )
            try:
                self.control = DroneControl(self.bus.session, cfg.swarm.id, cfg.drone_id)
            except BaseException:
                self.bus.close()
                raise
        except BaseException:
            self.link.close()
            self.log.close()
            raise
        self.failsafes = Failsafes(safety_limits(cfg), cfg.swarm.size)
        self.safety = SafetyFilter(safety_envelope(cfg)) if cfg.safety.filter else None
        self.interventions = 0
        self.phase = Phase.CONNECTING
        self.phase_since = time.monotonic()
        self._commands = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mavlink-cmd")
        self._pending: Future[CommandResult] | None = None
        self._next_try = 0.0
        self._takeoff_accepted = False
        self._seq = 0
        self.ticks = 0
        self.deadline_misses = 0
        self._last: Decision | None = None
        self._stop = threading.Event()
        # the hold/land distance past the goal line when neighbours are not all there yet
        self._goal_margin = formation_depth(self.setup.offsets) + 2.0
        self._plan_dump: tuple[CompanionConfig | None, dict, dict] = (None, {}, {})
        self._flew = False  # has flown the mission: once disarmed again, it stops publishing its state

    # --- lifecycle -------------------------------------------------------------------------
    def _enter(self, phase: Phase, why: str = "") -> None:
        self.log.write("phase", phase=phase.value, previous=self.phase.value, why=why)
        print(f"drone {self.cfg.drone_id}: {self.phase.value} -> {phase.value} {why}".rstrip(), flush=True)
        self.phase, self.phase_since = phase, time.monotonic()
        self._pending, self._next_try = None, 0.0

    def _command(self, fn, *args) -> CommandResult | None:
        """Start a command on the worker (once per retry period); return its result when it is in."""
        now = time.monotonic()
        if self._pending is None:
            if now < self._next_try:
                return None
            self._pending = self._commands.submit(fn, *args)
            return None
        if not self._pending.done():
            return None
        result = self._pending.result()
        self._pending, self._next_try = None, now + RETRY_S
        return result

    def _advance(self, tel: Telemetry, position: np.ndarray, at_goal: bool) -> None:
        now = time.monotonic()
        mode = self.dialect.mode_name(tel.custom_mode)
        flying = self.dialect.flying_mode
        link_ok = now - tel.heartbeat_at <= self.cfg.autopilot.heartbeat_timeout_s
        if self.phase == Phase.LINK_LOST:
            if link_ok:
                self._enter(Phase.WAIT_START, "autopilot link restored: flies again only on a fresh start")
            return
        if self.phase not in TERMINAL and self.phase != Phase.CONNECTING and not link_ok:
            self._enter(Phase.LINK_LOST, "autopilot heartbeat lost: not commanding")
            return
        if self.phase in OFFBOARD_EXPECTED and mode != flying:
            self._enter(Phase.OVERRIDDEN, f"vehicle left {flying} for {mode}: hands off")
            return
        p = self.phase
        if p == Phase.CONNECTING:
            if tel.heartbeat_at > -math.inf:
                self._enter(Phase.WAIT_HEALTHY, f"autopilot system {self.link.target_system}")
        elif p == Phase.WAIT_HEALTHY:
            if tel.has_position and (tel.armed or tel.landed_state == LANDED_IN_AIR):
                # e.g. this daemon restarted in flight: the vehicle is someone's (or its failsafe's) now
                self._enter(Phase.WAIT_START, "vehicle already armed or flying: flies only on a fresh start")
            elif tel.has_position:
                self._enter(Phase.WAIT_START if not self.cfg.flight.autostart else Phase.ARMING)
        elif p == Phase.ARMING:
            arm_mode = self.dialect.arm_mode
            if tel.armed:
                self._enter(Phase.TAKING_OFF)
            elif arm_mode is not None and mode != arm_mode:  # e.g. ArduPilot: GUIDED, seen in the heartbeat
                if (r := self._command(self.link.set_mode, arm_mode)) is not None and not r.accepted:
                    self.log.write("command", what=arm_mode, result=r.describe())
            elif (r := self._command(self.link.arm)) is not None and not r.accepted:
                self.log.write("command", what="arm", result=r.describe())
        elif p == Phase.TAKING_OFF:
            if position[2] >= self.cfg.mission.altitude - TAKEOFF_TOLERANCE_M:
                self._enter(Phase.PRIMING)
            elif now - self.phase_since > self.cfg.flight.takeoff_timeout_s:
                self._enter(Phase.FAILED, "take-off did not reach the mission altitude")
                self._commands.submit(self.link.land)
            elif self.dialect.arm_mode is not None and mode != self.dialect.arm_mode:
                self._command(self.link.set_mode, self.dialect.arm_mode)  # e.g. a late boot overwrite: back to GUIDED
            elif not self._takeoff_accepted:
                target = self.origin.alt_m + self.cfg.mission.altitude
                if (r := self._command(self.link.takeoff, target)) is not None:
                    self._takeoff_accepted = r.accepted
                    if not r.accepted:
                        self.log.write("command", what="takeoff", result=r.describe())
        elif p == Phase.PRIMING:
            if now - self.phase_since >= PRIME_S:
                self._enter(Phase.ENTERING_OFFBOARD)
        elif p == Phase.ENTERING_OFFBOARD:
            if mode == flying:
                self._enter(Phase.MISSION)
            elif (r := self._command(self.link.set_mode, flying)) is not None and not r.accepted:
                self.log.write("command", what=flying, result=r.describe())
        elif p == Phase.MISSION:
            if at_goal:
                self._enter(Phase.AT_GOAL, f"goal line passed; {self.cfg.flight.at_goal}")
        elif p in OPERATOR_HANDS_OFF:
            if not tel.armed and tel.landed_state != LANDED_IN_AIR:
                self._enter(Phase.WAIT_START, "landed and disarmed: waiting for a start")
        elif p == Phase.AT_GOAL:
            wanted = self.dialect.hold_mode if self.cfg.flight.at_goal == "hold" else "land"
            if mode == wanted:
                self._enter(Phase.DONE)
            elif wanted == "land":
                self._command(self.link.land)
            else:
                self._command(self.link.set_mode, wanted)

    def _goal_reached(self, position: np.ndarray, obs: Observation) -> bool:
        """Past the line, and either every neighbour is too or this drone is well clear of it."""
        mine = progress(position, self.cfg.mission)
        line = self.cfg.mission.goal_line
        if mine < line:
            return False
        if mine >= line + self._goal_margin:
            return True
        return all(progress(n.position, self.cfg.mission) >= line for n in obs.neighbours)

    # --- the tick --------------------------------------------------------------------------
    def tick(self) -> None:
        """read -> decide -> check failsafes -> advance the lifecycle -> send; each stage timed."""
        t0 = time.perf_counter()
        self.ticks += 1
        tel = self.link.telemetry()
        now = time.time()
        for command in self.control.take():
            self._operator(command, tel)
        if not tel.has_position:
            self._advance(tel, np.zeros(3), False)
            self._report(now, tel, None, None)
            return
        position, velocity = tel.position_enu(self.origin), tel.velocity_enu()
        scan_fresh = (
            self.cfg.obstacles.autopilot
            and tel.obstacle is not None
            and time.monotonic() - tel.obstacle_at < SCAN_MAX_AGE_S
        )
        points = obstacle_points(tel.obstacle, position, tel.yaw_enu) if scan_fresh else np.zeros((0, 2))
        if self.virtual_edges is not None:
            points = np.vstack([points, self._virtual_points(position)])
        obs = Observation(
            t=now,
            position=position,
            velocity=velocity,
            neighbours=self.bus.neighbours(
                time.monotonic(),
                self.cfg.zenoh.neighbour_timeout_s,
                around=position,
                within=self.cfg.zenoh.neighbour_range_m,
            ),
            obstacle_points=points,
        )
        t1 = time.perf_counter()
        decision = self._decide(obs)
        t2 = time.perf_counter()
        overran = t2 - t1 > self.setup.dt
        action = None
        if self.phase == Phase.MISSION:
            ok = decision.status == "ok" and not overran
            action = self.failsafes.check(time.monotonic(), position, tel.battery_pct, len(obs.neighbours), ok)
        if action is not None and action.kind != BRAKE:
            self._failsafe(action)
        else:
            self._advance(tel, position, self.phase == Phase.MISSION and self._goal_reached(position, obs))
        kept = None
        if self.phase == Phase.MISSION:
            command = np.zeros(3) if action is not None else decision.velocity  # a braking failsafe stops
            if self.safety is not None:  # whatever the controller or failsafe asked, the filter has the last word
                kept = self.safety.apply(obs, command, self._silent(position))
                command = kept.velocity
                self.interventions += kept.intervened
        elif self.phase in STREAMING:  # priming: hover in place until offboard is engaged
            command = np.zeros(3)
        else:
            command = None
        if command is not None:
            self.link.send_velocity(command, self.heading)
        self._flew |= self.phase == Phase.MISSION
        if tel.armed or not self._flew:  # disarmed after flying (landed, crashed): out of the formation
            self._publish(now, position, velocity, decision, tel)
        self._last = decision
        self._report(now, tel, position, velocity)
        t3 = time.perf_counter()
        self.log.write(
            "tick",
            phase=self.phase.value,
            mode=self.dialect.mode_name(tel.custom_mode),
            armed=tel.armed,
            p=position,
            v=velocity,
            cmd=command if command is not None else None,
            ctl_mode=decision.mode,
            kappa=decision.kappa,
            status=decision.status,
            failsafe=action.why if action is not None else None,
            filter=list(kept.bound) if kept is not None and kept.intervened else None,
            interventions=self.interventions,
            solve_ms=decision.solve_time_s * 1000.0,
            read_ms=(t1 - t0) * 1e3,
            decide_ms=(t2 - t1) * 1e3,
            send_ms=(t3 - t2) * 1e3,
            deadline_misses=self.deadline_misses,
            battery_pct=tel.battery_pct,
            neighbours=[n.drone_id for n in obs.neighbours],
            points=len(points),
            diag=decision.diagnostics,
        )

    def _failsafe(self, action: Action) -> None:
        """Ask the autopilot for the failsafe's mode, then keep hands off."""
        self._enter(Phase.FAILSAFE, action.why + f": {action.kind}")
        self._request(action.kind)

    def _request(self, kind: str) -> None:
        """Ask the autopilot for hold, land or RTL (on the command worker: the tick does not wait for the ACK)."""
        if kind == "land":
            self._commands.submit(self.link.land)
        else:
            self._commands.submit(self.link.set_mode, self.dialect.hold_mode if kind == "hold" else "rtl")

    # --- the operator ----------------------------------------------------------------------
    def _operator(self, command: Command, tel: Telemetry) -> None:
        """Act on one operator command and acknowledge it (the ack says what the drone did)."""
        if command.cmd in PLAN_COMMANDS:
            accepted, why = self._replan(command)
        else:
            verdict = operator_verdict(command.cmd, self.phase, tel.armed, tel.landed_state == LANDED_IN_AIR)
            accepted, why = verdict.accepted, verdict.why
            if verdict.phase is not None and verdict.phase != self.phase:
                self._enter(verdict.phase, f"operator {command.cmd}: {why}")
            if verdict.request is not None:
                self._request(verdict.request)
            if command.cmd == "start" and accepted and self.bus.faults is not None:
                self.bus.faults.start_clock()  # injected faults count from the swarm's start
        self.log.write("operator", cmd=command.cmd, id=command.id, args=command.args, accepted=accepted, why=why)
        self.control.ack(command, accepted, self.phase.value, why)

    def _replan(self, command: Command) -> tuple[bool, str]:
        """A new goal or formation: checked as a config file would be, then a fresh controller for it."""
        cfg = self.cfg
        try:
            if command.cmd == "goal":
                given = command.goal().model_dump(exclude_none=True)
                new = cfg.model_copy(
                    update={"mission": MissionSpec.model_validate({**cfg.mission.model_dump(), **given})}
                )
            else:
                given = command.formation().model_dump(exclude_none=True)
                base = cfg.formation.model_dump(exclude_none=True)
                if given.get("shape", "custom") != "custom":
                    base.pop("offsets", None)
                new = cfg.model_copy(update={"formation": FormationSpec.model_validate({**base, **given})})
            new._consistent()  # the file's cross-checks: altitude within the safety band, speeds, slots
            setup = setup_of(new)
            controller = make_controller(new.controller.name, setup, new.controller.params)
        except ValidationError as exc:
            return False, validation_message(command.cmd, exc)
        except KeyProblem as exc:
            return False, f"{exc.key}: {exc.message}"
        except ValueError as exc:
            return False, str(exc)
        self.cfg, self.setup, self.controller = new, setup, controller
        self.heading = math.atan2(setup.u_ref[1], setup.u_ref[0])
        self._goal_margin = formation_depth(setup.offsets) + 2.0
        return True, f"new {command.cmd}: {given}"

    def _report(self, now: float, tel: Telemetry, position, velocity) -> None:
        """The snapshot a status query gets until the next tick."""
        last = self._last
        heard = time.monotonic() - tel.heartbeat_at
        mission, formation = self._plan()
        status = DroneStatus(
            swarm=self.cfg.swarm.id,
            drone=self.cfg.drone_id,
            size=self.cfg.swarm.size,
            t=now,
            phase=self.phase.value,
            mode=self.dialect.mode_name(tel.custom_mode) if math.isfinite(heard) else "",
            armed=tel.armed,
            controller=self.cfg.controller.name,
            ctl_mode=last.mode if last else "formation",
            kappa=last.kappa if last else 1.0,
            position=tuple(position) if position is not None else None,
            velocity=tuple(velocity) if velocity is not None else None,
            battery_pct=tel.battery_pct,
            autopilot_heard_s=heard if math.isfinite(heard) else None,
            neighbours=[n.drone_id for n in self.bus.neighbours(time.monotonic(), self.cfg.zenoh.neighbour_timeout_s)],
            deadline_misses=self.deadline_misses,
            ticks=self.ticks,
            bus=self.bus.counters(),
            control=self.control.counters(),
            mission=mission,
            formation=formation,
        )
        self.control.set_status(encode(status))

    def _plan(self) -> tuple[dict, dict]:
        """The mission and formation as a status reports them, dumped once per plan (a replan replaces cfg)
        rather than every tick."""
        if self._plan_dump[0] is not self.cfg:
            mission = {**self.cfg.mission.model_dump(), "direction": list(self.cfg.mission.direction)}
            self._plan_dump = (self.cfg, mission, self.cfg.formation.model_dump(exclude_none=True))
        return self._plan_dump[1], self._plan_dump[2]

    def _silent(self, position: np.ndarray) -> tuple:
        """Neighbours heard before but not within the timeout: the filter keeps clear of where they may be."""
        z = self.cfg.zenoh
        return self.bus.silent(
            time.monotonic(), z.neighbour_timeout_s, self.cfg.safety.silent_forget_s, around=position,
            within=z.neighbour_range_m,
        )  # fmt: skip

    def _virtual_points(self, position: np.ndarray) -> np.ndarray:
        """What a range sensor would see of the virtual obstacles (a rehearsal passage in an open field)."""
        d = ray_distances(position, VIRTUAL_RAYS, self.virtual_edges, self.setup.sensing_range)
        hit = np.isfinite(d)
        return position[:2] + d[hit, None] * np.column_stack([np.cos(VIRTUAL_RAYS[hit]), np.sin(VIRTUAL_RAYS[hit])])

    def _decide(self, obs: Observation) -> Decision:
        """The controller's decision; if it raises, a braking command flagged as a fallback (never no command)."""
        try:
            return self.controller.decide(obs)
        except Exception as exc:  # noqa: BLE001 - a controller bug must not take the vehicle's setpoints away
            self.log.write("controller_error", error=f"{exc.__class__.__name__}: {exc}")
            return Decision(
                velocity=np.zeros(3),
                trajectory=obs.position[None, :].copy(),
                trajectory_dt=self.setup.dt,
                mode="formation",
                kappa=1.0,
                status="fallback-exception",
            )

    def _publish(self, now: float, position, velocity, decision: Decision, tel: Telemetry) -> None:
        health = Health.POSITION_OK
        if tel.armed:
            health |= Health.ARMED
        if self.dialect.mode_name(tel.custom_mode) == self.dialect.flying_mode:
            health |= Health.OFFBOARD
        if self.phase not in (Phase.LINK_LOST, Phase.CONNECTING):
            health |= Health.AUTOPILOT_LINK_OK
        if decision.status != "ok":
            health |= Health.CONTROLLER_FALLBACK
        if self.phase == Phase.MISSION:
            health |= Health.IN_MISSION
        if self.phase in (Phase.AT_GOAL, Phase.DONE):
            health |= Health.GOAL_REACHED
        self._seq += 1
        self.bus.publish(
            StateMessage(
                drone_id=self.cfg.drone_id,
                seq=self._seq,
                t=now,
                position=position,
                velocity=velocity,
                mode=decision.mode,
                kappa=decision.kappa,
                health=health,
                trajectory=decision.trajectory,
                trajectory_dt=decision.trajectory_dt,
            )
        )

    # --- the loop --------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> int:
        period = 1.0 / self.cfg.controller.rate_hz
        start = time.monotonic()
        next_at = start
        try:
            while not self._stop.is_set():
                self.tick()
                if duration_s is not None and time.monotonic() - start >= duration_s:
                    break
                next_at += period
                delay = next_at - time.monotonic()
                if delay < 0.0:
                    self.deadline_misses += 1
                    next_at = time.monotonic()
                else:
                    self._stop.wait(delay)
        finally:
            self.shutdown()
        return 0

    def stop(self) -> None:
        self._stop.set()

    def shutdown(self) -> None:
        """Leave the vehicle safe: if this companion was flying it in offboard, ask for hold."""
        if self.phase in STREAMING:
            result = self.link.set_mode(self.dialect.hold_mode)
            self.log.write("command", what="hold on shutdown", result=result.describe())
        tel = self.link.telemetry()
        link = {"malformed": tel.malformed, "unsigned": tel.unsigned, "bad_signature": tel.bad_signature}
        self.log.write(
            "shutdown", phase=self.phase.value, deadline_misses=self.deadline_misses, bus=self.bus.counters(), link=link
        )
        self._commands.shutdown(wait=False, cancel_futures=True)
        self.control.close()
        self.bus.close()
        self.link.close()
        self.log.close()
