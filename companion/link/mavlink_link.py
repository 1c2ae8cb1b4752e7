"""The autopilot link over pymavlink: handshake, telemetry, commands and offboard setpoints.

One reader thread feeds a `Telemetry` (the `VehicleState` snapshot) and routes COMMAND_ACKs;
one heartbeat thread announces this companion (MAV_TYPE_ONBOARD_CONTROLLER, component 191)
at 1 Hz. Everything the daemon sends goes through the small methods below, in ENU and
metres above the shared origin, converted to NED and the dialect's altitudes here.

With a signing key (MAVLink 2 signing, `companion.link.signing`) everything sent is signed
and what the autopilot sends unsigned or badly signed is dropped and counted; the first
drop of each kind is also said on stderr, since a wrong key otherwise looks like a dead link.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from companion.errors import UserError  # noqa: E402
from companion.flight.state import FlightMode, VehicleState  # noqa: E402
from companion.frames import GeoOrigin, enu_to_ned, heading_ned  # noqa: E402
from companion.link import signing  # noqa: E402
from companion.link.dialect import Dialect  # noqa: E402
from companion.link.protocol import CommandResult, LinkCounters  # noqa: E402
from companion.link.telemetry import Telemetry  # noqa: E402
from companion.link.tlog import TlogWriter  # noqa: E402

mav = mavutil.mavlink

COMMAND_RETRIES = 3  # as MAVSDK: 3 tries, 0.5 s apart
COMMAND_TIMEOUT_S = 0.5
SIGNING_LINK_ID = 1  # not 0: pymavlink would adopt the autopilot's link id on a 0


def result_name(result: int) -> str:
    """A MAV_RESULT as `CommandResult` names it: 'ACCEPTED', 'DENIED', ...; 'MAV_RESULT 42' for a number
    this MAVLink does not define."""
    entry = mav.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else f"MAV_RESULT {result}"


class MavlinkLink:
    """A connection to one autopilot speaking `dialect`, e.g. url 'udpin:0.0.0.0:14540'; positions relative to
    `origin`; `signing_key`: 32 bytes."""

    def __init__(
        self,
        url: str,
        source_system: int,
        dialect: Dialect,
        origin: GeoOrigin,
        source_component: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER,
        baud: int | None = None,
        tlog: Path | None = None,
        signing_key: bytes | None = None,
    ):
        self.dialect, self.origin = dialect, origin
        try:
            self._conn = mavutil.mavlink_connection(
                url,
                baud=baud or 115200,
                source_system=source_system,
                source_component=source_component,
                autoreconnect=True,
            )
        except OSError as exc:
            raise UserError(
                f"autopilot.url {url!r}: cannot open ({exc.strerror or exc}); is the port in use?"
            ) from None
        self._conn.mav.robust_parsing = True
        self.signed = signing_key is not None
        if signing_key is not None:
            signing.enable(self._conn.mav, signing_key, SIGNING_LINK_ID)
        self._tlog = TlogWriter(tlog) if tlog is not None else None
        if self._tlog is not None:
            self._conn.mav.set_send_callback(lambda msg: self._tlog.record(bytes(msg.get_msgbuf())))
        self._send_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._telemetry = Telemetry(origin, dialect)
        self._acks: dict[int, int] = {}
        self._ack_cond = threading.Condition(self._state_lock)
        self.target_system = 0
        self._closing = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="mavlink-rx", daemon=True)
        self._heartbeat = threading.Thread(target=self._heartbeat_loop, name="mavlink-hb", daemon=True)
        self._reader.start()
        self._heartbeat.start()

    # --- receiving -------------------------------------------------------------------
    def _read_loop(self) -> None:
        while not self._closing.is_set():
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.1)
                if msg is not None:
                    self._handle(msg)
            except Exception:  # a broken datagram must not stop the link  # noqa: BLE001
                with self._state_lock:
                    self._telemetry.malformed += 1

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._drop(msg)
            return
        if self._tlog is not None:
            self._tlog.record(bytes(msg.get_msgbuf()))
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        with self._state_lock:
            if kind == "HEARTBEAT":
                if src_comp != mav.MAV_COMP_ID_AUTOPILOT1 or msg.type == mav.MAV_TYPE_GCS:
                    return
                self.target_system = self.target_system or src_sys
            if not self.target_system or src_sys != self.target_system:
                return
            if kind == "COMMAND_ACK":
                self._acks[msg.command] = msg.result
                self._ack_cond.notify_all()
            else:
                self._telemetry.apply(msg, time.monotonic())

    def _drop(self, msg) -> None:
        """Count a packet that did not parse, or that signing rejected (the first of each kind also said)."""
        why = signing.rejection(msg)
        with self._state_lock:
            t = self._telemetry
            if why is None:
                t.malformed += 1
                return
            setattr(t, why, getattr(t, why) + 1)
            first = getattr(t, why) == 1
        if first:
            fix = (
                "it is not signed with autopilot.signing_key (another key, or a forgery)"
                if why == "bad_signature"
                else "autopilot.signing_key is set, so the autopilot must sign with the same key"
            )
            print(f"autopilot link: dropped {signing.describe(msg)}: {fix}; every such message is dropped and counted",
                  file=sys.stderr, flush=True)  # fmt: skip

    def state(self) -> VehicleState:
        with self._state_lock:
            return self._telemetry.state

    def counters(self) -> LinkCounters:
        with self._state_lock:
            return self._telemetry.counters()

    # --- sending ---------------------------------------------------------------------
    def _send(self, fn_name: str, *args) -> None:
        with self._send_lock:
            if self.signed:
                signing.keep_time(self._conn.mav)
            try:
                getattr(self._conn.mav, fn_name)(*args)
            except OSError:
                pass  # link down: the heartbeat watchdog in the daemon notices

    def _heartbeat_loop(self) -> None:
        while not self._closing.wait(1.0):
            self._send(
                "heartbeat_send", mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE
            )

    def _command(self, what: str, command: int, *params: float) -> CommandResult:
        """COMMAND_LONG with retries until a COMMAND_ACK arrives (IN_PROGRESS waits further)."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(COMMAND_RETRIES):
            with self._state_lock:
                self._acks.pop(command, None)
            self._send("command_long_send", self.target_system, mav.MAV_COMP_ID_AUTOPILOT1, command, attempt, *p)
            deadline = time.monotonic() + COMMAND_TIMEOUT_S
            with self._ack_cond:
                while time.monotonic() < deadline:
                    result = self._acks.get(command)
                    if result is not None and result != mav.MAV_RESULT_IN_PROGRESS:
                        return CommandResult(what, result_name(result))
                    self._ack_cond.wait(max(0.0, deadline - time.monotonic()))
        return CommandResult(what, None)

    def arm(self) -> CommandResult:
        return self._command("arm", mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def disarm(self) -> CommandResult:
        return self._command("disarm", mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)

    def takeoff(self, altitude_up_m: float) -> CommandResult:
        """The dialect's param7 (PX4 AMSL, ArduPilot above home) for `altitude_up_m` above the shared origin."""
        home_up = self.state().home_up
        home_amsl = math.nan if home_up is None else self.origin.alt_m + home_up
        param7 = self.dialect.takeoff_param7(self.origin.alt_m + altitude_up_m, home_amsl)
        if not math.isfinite(param7):  # a NaN would be the autopilot's default altitude, not ours
            return CommandResult("takeoff", None, "home altitude not known yet")
        nan = math.nan
        return self._command("takeoff", mav.MAV_CMD_NAV_TAKEOFF, -1.0, 0.0, 0.0, nan, nan, nan, param7)

    def land(self) -> CommandResult:
        nan = math.nan
        return self._command("land", mav.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, nan, nan, nan, nan)

    def set_mode(self, mode: FlightMode) -> CommandResult:
        name, params = self.dialect.mode_command(mode)
        return self._command(f"set_mode {name}", mav.MAV_CMD_DO_SET_MODE, *params)

    def send_velocity(self, velocity_enu: np.ndarray, yaw_enu: float) -> None:
        """One offboard velocity setpoint (LOCAL_NED axes; origin-free), holding the given heading."""
        v = enu_to_ned(velocity_enu)
        yaw_ned = heading_ned(yaw_enu)
        boot_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
        self._send(
            "set_position_target_local_ned_send",
            boot_ms, self.target_system, mav.MAV_COMP_ID_AUTOPILOT1, mav.MAV_FRAME_LOCAL_NED,
            self.dialect.velocity_type_mask, 0.0, 0.0, 0.0, float(v[0]), float(v[1]), float(v[2]),
            0.0, 0.0, 0.0, yaw_ned, 0.0,
        )  # fmt: skip

    def close(self) -> None:
        self._closing.set()
        self._reader.join(timeout=1.0)
        self._heartbeat.join(timeout=1.5)
        try:
            self._conn.close()
        except OSError:
            pass
        if self._tlog is not None:
            self._tlog.close()
