"""One drone's daemon: the flight core (companion.flight.core) between the autopilot link and the swarm bus.

Each tick gathers the core's inputs — the vehicle's state from the link, the live and the
silent neighbours from the bus, the operator's commands, the answers to earlier autopilot
commands — runs one `FlightCore.tick`, and carries out what it says: stream the setpoint,
run the autopilot commands on a worker thread (so a slow autopilot never stalls the tick),
acknowledge the operator, publish this drone's state, write the flight log. A new goal or
formation from the operator is checked as a config file would be and handed to the core.

What paces the ticks (`[flight] clock`, `Pacer`): the controllers plan with a fixed dt (one
tick, 1 / controller.rate_hz), which is right only if the vehicle moves dt between ticks. On
real hardware the autopilot runs in real time, so the default is the wall clock: it needs
nothing from the link, and a lossy or late telemetry link cannot jitter the control rate.
A SITL in lockstep runs its vehicle below real time on a busy computer (PX4 SIH: 0.81-0.93
with 3 instances and 3 companions on 2 cores), so the SIL sets `clock = "vehicle"`: a tick
is due when the autopilot's clock (its position stamps) has advanced by dt, and the flight
is slower, not different. Only the pacing follows the vehicle: the core's `now` stays the
daemon's monotonic clock, so every timeout (heartbeat, neighbours, takeoff) and failsafe
keeps wall-clock meaning; and a vehicle clock that stops (autopilot hung, link lost)
or never comes (MAVSDK) falls back to wall-clock ticks, so those failsafes still fire.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

from pydantic import ValidationError

from companion.bus.control_endpoint import DroneControl
from companion.bus.control_messages import PLAN_COMMANDS, Command, DroneStatus, encode
from companion.bus.faults import BusFaults
from companion.bus.wire import Health, StateMessage
from companion.bus.zenoh_bus import SwarmBus
from companion.control.registry import make_controller
from companion.control.types import Controller, ControllerSetup, controller_setup
from companion.daemon.config import CompanionConfig, load_virtual_obstacles
from companion.daemon.flight_log import FlightLog
from companion.flight.core import Answer, FlightCore, Request, Tick, TickInputs
from companion.flight.lifecycle import ON_THE_WAY_UP, STREAMING, Phase
from companion.flight.settings import FlightSettings, flight_settings
from companion.flight.state import FlightMode, VehicleState
from companion.frames import GeoOrigin
from companion.geometry import polygon_edges
from companion.link.factory import dialect_named, open_link
from companion.link.protocol import AutopilotLink, CommandResult
from companion.mission import FormationSpec, MissionSpec
from companion.settings import KeyProblem, validation_message

VEHICLE_STALL_S = 0.3  # the vehicle's clock not advancing for this long (wall): tick on the wall clock
POLL_S = 0.005  # how often a vehicle-paced daemon looks at the vehicle's clock between ticks


class Pacer:
    """When the next tick is due, on the wall clock or (`follow_vehicle`) on the autopilot's clock."""

    def __init__(self, period: float, follow_vehicle: bool, now: float) -> None:
        self.period, self.follow = period, follow_vehicle
        self._wall = now  # the next tick by the wall clock
        self._vehicle: float | None = None  # ... by the vehicle's clock
        self._seen: tuple[float, float] | None = None  # (vehicle time, wall time when it was first seen)
        self._last = now  # when the last tick started (wall)

    def _vehicle_live(self, now: float, vehicle_time: float | None) -> bool:
        if not self.follow or vehicle_time is None:
            return False
        if self._seen is None or vehicle_time != self._seen[0]:
            self._seen = (vehicle_time, now)
        return now - self._seen[1] < VEHICLE_STALL_S

    def wait_s(self, now: float, vehicle_time: float | None) -> float:
        """0.0: tick now; otherwise how long to sleep before asking again."""
        if self._vehicle_live(now, vehicle_time):
            assert vehicle_time is not None
            due = self._vehicle is None or vehicle_time >= self._vehicle
            return 0.0 if due else POLL_S
        return max(0.0, self._wall - now, self._last + self.period - now if self.follow else 0.0)

    def ticked(self, started: float, now: float, vehicle_time: float | None) -> bool:
        """A tick that began at `started` is over: schedule the next; True if it is overdue already (a miss)."""
        self._last = started
        self._wall += self.period
        late = self._wall < now
        if late:
            self._wall = now
        if not self._vehicle_live(now, vehicle_time):
            self._vehicle = None
            return late
        assert vehicle_time is not None
        # from the schedule while it is kept (no drift); anew after a start, a stall or a clock reset (reboot)
        keep = self._vehicle is not None and self._vehicle - self.period <= vehicle_time < self._vehicle + self.period
        self._vehicle = (self._vehicle if keep and self._vehicle is not None else vehicle_time) + self.period
        if vehicle_time >= self._vehicle:
            self._vehicle = vehicle_time
            return True
        return False


def setup_of(cfg: CompanionConfig) -> ControllerSetup:
    return controller_setup(
        cfg.drone_id, cfg.swarm.size, cfg.mission, cfg.formation, cfg.vehicle, 1.0 / cfg.controller.rate_hz
    )


def settings_of(cfg: CompanionConfig) -> FlightSettings:
    """The core's settings from a drone's config (virtual obstacles loaded)."""
    virtual = load_virtual_obstacles(cfg)
    return flight_settings(
        setup_of(cfg),
        cfg.mission.goal_line,
        cfg.flight,
        cfg.safety,
        heartbeat_timeout_s=cfg.autopilot.heartbeat_timeout_s,
        arm_mode=dialect_named(cfg.autopilot.dialect).arm_mode,
        use_autopilot_scan=cfg.obstacles.autopilot,
        virtual_edges=polygon_edges(virtual) if virtual else None,
    )


def tls_files(cfg: CompanionConfig) -> tuple[str, str | None, str | None] | None:
    t = cfg.zenoh.tls
    if t is None:
        return None
    return str(t.root_ca), (str(t.cert) if t.cert else None), (str(t.key) if t.key else None)


class Companion:
    def __init__(self, cfg: CompanionConfig, controller: Controller):
        self.cfg = cfg
        self.origin = GeoOrigin(cfg.origin.lat_deg, cfg.origin.lon_deg, cfg.origin.alt_m)
        self.core = FlightCore(settings_of(cfg), controller, now=time.monotonic())
        self.log = FlightLog(cfg.log.dir, cfg.drone_id)
        ap = cfg.autopilot
        tlog = cfg.log.dir / f"drone-{cfg.drone_id}.tlog" if cfg.log.tlog else None
        self.link: AutopilotLink = open_link(
            ap.url, ap.dialect, ap.backend, cfg.drone_id + 1, self.origin, baud=ap.baud, tlog=tlog,
            signing_key=ap.signing_key,
        )  # fmt: skip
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
        self._commands = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mavlink-cmd")
        self._inflight: list[tuple[int, Future[CommandResult]]] = []
        self._seq = 0
        self.ticks = 0
        self.deadline_misses = 0
        self._stop = threading.Event()
        self._plan_dump: tuple[CompanionConfig | None, dict, dict] = (None, {}, {})

    @property
    def phase(self) -> Phase:
        return self.core.phase

    # --- the tick --------------------------------------------------------------------------
    def tick(self) -> None:
        """gather the inputs -> the core's tick -> carry it out; each stage timed."""
        t0 = time.perf_counter()
        self.ticks += 1
        now = time.monotonic()
        state = self.link.state()
        flight_cmds: list[Command] = []
        for command in self.control.take():
            if command.cmd in PLAN_COMMANDS:
                accepted, why = self._replan(command)
                self._ack(command, accepted, why)
            else:
                flight_cmds.append(command)
        z = self.cfg.zenoh
        around = state.position
        inputs = TickInputs(
            now=now,
            t=time.time(),
            vehicle=state,
            neighbours=self.bus.neighbours(now, z.neighbour_timeout_s, around=around, within=z.neighbour_range_m),
            silent=self.bus.silent(
                now, z.neighbour_timeout_s, self.cfg.safety.silent_forget_s, around=around, within=z.neighbour_range_m
            ),
            operator=tuple(c.cmd for c in flight_cmds),
            answers=self._answers(),
        )
        t1 = time.perf_counter()
        tick = self.core.tick(inputs)
        t2 = time.perf_counter()
        self._carry_out(tick, flight_cmds, state)
        t3 = time.perf_counter()
        if tick.record is not None:
            self.log.write(
                "tick",
                **tick.record.fields(),
                read_ms=(t1 - t0) * 1e3,
                send_ms=(t3 - t2) * 1e3,
                vehicle_time=state.vehicle_time,
                deadline_misses=self.deadline_misses,
            )

    def _carry_out(self, tick: Tick, flight_cmds: list[Command], state: VehicleState) -> None:
        for event in tick.events:
            self.log.write(event.kind, **event.fields)
            if event.kind == "phase":
                f = event.fields
                print(f"drone {self.cfg.drone_id}: {f['previous']} -> {f['phase']} {f['why']}".rstrip(), flush=True)
        for command, verdict in zip(flight_cmds, tick.verdicts, strict=True):
            if command.cmd == "start" and verdict.accepted and self.bus.faults is not None:
                self.bus.faults.start_clock()  # injected faults count from the swarm's start
            self._ack(command, verdict.accepted, verdict.why)
        for request in tick.requests:
            self._run(request)
        if tick.command is not None:
            self.link.send_velocity(tick.command, tick.heading)
        if tick.publish and tick.record is not None and tick.decision is not None:
            self._publish(tick, state)
        self._report(state)

    # --- autopilot commands, off the tick --------------------------------------------------
    def _run(self, request: Request) -> None:
        w, link = request.want, self.link
        if w.kind == "set_mode" and w.mode is not None:
            future = self._commands.submit(link.set_mode, w.mode)
        elif w.kind == "takeoff" and w.altitude is not None:
            future = self._commands.submit(link.takeoff, w.altitude)
        else:
            future = self._commands.submit(link.arm if w.kind == "arm" else link.land)
        self._inflight.append((request.id, future))

    def _answers(self) -> tuple[Answer, ...]:
        """The answers that came in since the last tick (a command that raised is a refusal that says why)."""
        done = [(i, f) for i, f in self._inflight if f.done()]
        self._inflight = [(i, f) for i, f in self._inflight if not f.done()]
        answers = []
        for i, f in done:
            try:
                result = f.result()
                answers.append(Answer(i, result.accepted, result.describe()))
            except Exception as exc:  # noqa: BLE001 - a link error is an answer, not a crash of the tick
                answers.append(Answer(i, False, f"{exc.__class__.__name__}: {exc}"))
        return tuple(answers)

    # --- the operator ----------------------------------------------------------------------
    def _ack(self, command: Command, accepted: bool, why: str) -> None:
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
            new.check_consistent()  # the file's cross-checks: altitude within the safety band, speeds, slots
            settings = settings_of(new)
            controller = make_controller(new.controller.name, settings.setup, new.controller.params)
        except ValidationError as exc:
            return False, validation_message(command.cmd, exc)
        except KeyProblem as exc:
            return False, f"{exc.key}: {exc.message}"
        except ValueError as exc:
            return False, str(exc)
        self.cfg = new
        self.core.replan(settings, controller)
        return True, f"new {command.cmd}: {given}"

    def _report(self, state: VehicleState) -> None:
        """The snapshot a status query gets until the next tick."""
        last = self.core.last
        heard = time.monotonic() - state.heartbeat_at
        mission, formation = self._plan()
        p, v = state.position, state.velocity
        status = DroneStatus(
            swarm=self.cfg.swarm.id,
            drone=self.cfg.drone_id,
            size=self.cfg.swarm.size,
            t=time.time(),
            phase=self.phase.value,
            mode=state.mode_name if state.heard else "",
            armed=state.armed,
            controller=self.cfg.controller.name,
            ctl_mode=last.mode if last else "formation",
            kappa=last.kappa if last else 1.0,
            position=(float(p[0]), float(p[1]), float(p[2])) if p is not None else None,
            velocity=(float(v[0]), float(v[1]), float(v[2])) if p is not None else None,
            battery_pct=state.battery_pct,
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

    def _publish(self, tick: Tick, state: VehicleState) -> None:
        record, decision = tick.record, tick.decision
        assert record is not None and decision is not None  # the caller checked: a tick with a position
        health = Health.POSITION_OK
        if state.armed:
            health |= Health.ARMED
        if state.mode == FlightMode.OFFBOARD:
            health |= Health.OFFBOARD
        if self.phase not in (Phase.LINK_LOST, Phase.CONNECTING):
            health |= Health.AUTOPILOT_LINK_OK
        if decision.status != "ok":
            health |= Health.CONTROLLER_FALLBACK
        if self.phase == Phase.MISSION:
            health |= Health.IN_MISSION
        if self.phase in ON_THE_WAY_UP:
            health |= Health.STARTING
        if self.phase == Phase.WAITING:
            health |= Health.WAITING
        if self.phase in (Phase.AT_GOAL, Phase.DONE):
            health |= Health.GOAL_REACHED
        self._seq += 1
        self.bus.publish(
            StateMessage(
                drone_id=self.cfg.drone_id,
                seq=self._seq,
                t=record.t,
                position=record.p,
                velocity=record.v,
                mode=decision.mode,
                kappa=decision.kappa,
                health=health,
                trajectory=decision.trajectory,
                trajectory_dt=decision.trajectory_dt,
            )
        )

    # --- the loop --------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> int:
        start = time.monotonic()
        pacer = Pacer(1.0 / self.cfg.controller.rate_hz, self.cfg.flight.clock == "vehicle", start)
        try:
            while not self._stop.is_set():
                began = time.monotonic()
                self.tick()
                if duration_s is not None and time.monotonic() - start >= duration_s:
                    break
                if pacer.ticked(began, time.monotonic(), self.link.state().vehicle_time):
                    self.deadline_misses += 1
                while (delay := pacer.wait_s(time.monotonic(), self.link.state().vehicle_time)) > 0.0:
                    if self._stop.wait(delay):
                        break
        finally:
            self.shutdown()
        return 0

    def stop(self) -> None:
        self._stop.set()

    def shutdown(self) -> None:
        """Leave the vehicle safe: if this companion was flying it in offboard, ask for hold."""
        if self.phase in STREAMING:
            result = self.link.set_mode(self.link.dialect.hold_mode)
            self.log.write("command", what="hold on shutdown", result=result.describe())
        c = self.link.counters()
        link = {"malformed": c.malformed, "unsigned": c.unsigned, "bad_signature": c.bad_signature}
        self.log.write(
            "shutdown", phase=self.phase.value, deadline_misses=self.deadline_misses, bus=self.bus.counters(), link=link
        )
        self._commands.shutdown(wait=False, cancel_futures=True)
        self.control.close()
        self.bus.close()
        self.link.close()
        self.log.close()
