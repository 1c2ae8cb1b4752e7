"""Acceptance: MAVSDK (the native 4.x binding, a client we did not write) flies a 5-vehicle `swarm-sim`.

The client side is used as against PX4 SITL: `udpin://0.0.0.0:14540+i`-style connection,
health wait, arm, takeoff, Offboard velocity, land. The offboard-loss failsafe is timed
from the exact last setpoint, so those setpoints come from a separate pymavlink source (a
companion) that is stopped at a known instant, while MAVSDK sets COM_OF_LOSS_T and
watches the flight mode. Every wait has a timeout that names what did not happen; on
any failure the simulator's stderr is appended. One simulator serves the module, each
test flies its own vehicle.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from companion.control.response import PX4_DEFAULT
from companion.link import px4
from tests.sim_helpers import mav, mavutil, start_sim, stop_sim

BASE = 32540  # uses base..base+44
VEHICLES = 5
SCENARIO = Path(__file__).resolve().parents[1] / "configs" / "scenarios" / "open-field.toml"
ALTITUDE_M = 5.0
MASK_VEL_YAW = 0x09C7  # SET_POSITION_TARGET_LOCAL_NED: velocity + yaw, as MAVSDK's VelocityNedYaw


@dataclass
class Sim:
    proc: object
    log: Path

    def tail(self, lines: int = 40) -> str:
        return "\n".join(self.log.read_text().splitlines()[-lines:]) if self.log.exists() else "(no log)"


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mavsdk-sim")
    proc = start_sim(tmp, SCENARIO, VEHICLES, BASE, "--truth-log", str(tmp / "truth.csv"))
    try:
        yield Sim(proc, tmp / "sim-stderr.log")
    finally:
        stop_sim(proc)


def run(sim: Sim, coro: Awaitable[None]) -> None:
    """asyncio.run, with the simulator's last words on any failure."""
    try:
        asyncio.run(coro)  # type: ignore[arg-type]
    except Exception as exc:
        alive = "running" if sim.proc.poll() is None else f"exited {sim.proc.returncode}"  # type: ignore[attr-defined]
        raise AssertionError(
            f"{type(exc).__name__}: {exc}\n--- swarm-sim ({alive}) stderr, last lines ---\n{sim.tail()}"
        ) from exc


# ---- waiting with a reason ---------------------------------------------------------------
async def within(what: str, seconds: float, aw: Awaitable):
    try:
        return await asyncio.wait_for(aw, seconds)
    except TimeoutError:
        raise AssertionError(f"timed out after {seconds:g} s waiting for {what}") from None


async def first(stream: AsyncIterator, pred: Callable[[object], bool] = lambda _: True):
    """The first item of a MAVSDK subscription that satisfies pred (the subscription is then closed)."""
    async with contextlib.aclosing(stream) as items:  # type: ignore[type-var]
        async for item in items:
            if pred(item):
                return item
    raise AssertionError("subscription ended")


class Latest:
    """Keeps the newest item of a subscription (and, for modes, every change with its arrival time)."""

    def __init__(self, stream: AsyncIterator) -> None:
        self.value = None
        self.changes: list[tuple[float, object]] = []
        self._task = asyncio.create_task(self._run(stream))

    async def _run(self, stream: AsyncIterator) -> None:
        async with contextlib.aclosing(stream) as items:  # type: ignore[type-var]
            async for item in items:
                if not self.changes or self.changes[-1][1] != item:
                    self.changes.append((time.monotonic(), item))
                self.value = item

    async def until(self, what: str, seconds: float, pred: Callable[[object], bool]):
        async def poll():
            while self.value is None or not pred(self.value):
                await asyncio.sleep(0.01)
            return self.value

        return await within(what, seconds, poll())

    async def close(self) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task


# ---- one vehicle through MAVSDK -----------------------------------------------------------------
@dataclass
class Drone:
    vehicle: int
    telemetry: TelemetryAsync
    action: ActionAsync
    offboard: OffboardAsync
    param: ParamAsync


@contextlib.asynccontextmanager
async def connect(vehicle: int) -> AsyncIterator[Drone]:
    url = f"udpin://0.0.0.0:{BASE + vehicle}"
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, f"no autopilot discovered on {url} within 10 s"
        assert await system.get_system_id() == vehicle + 1
        yield Drone(vehicle, TelemetryAsync(system), ActionAsync(system), OffboardAsync(system), ParamAsync(system))


async def take_off(d: Drone) -> None:
    await within(
        "telemetry health: global position and home position ok",
        30.0,
        first(d.telemetry.subscribe_health(), lambda h: h.is_global_position_ok and h.is_home_position_ok),
    )
    await d.action.arm()
    await d.action.set_takeoff_altitude(ALTITUDE_M)
    await d.action.takeoff()
    await within(
        f"relative altitude within 0.3 m of {ALTITUDE_M} m after takeoff",
        30.0,
        first(d.telemetry.subscribe_position(), lambda p: abs(p.relative_altitude_m - ALTITUDE_M) < 0.3),
    )


async def land(d: Drone) -> None:
    await d.action.land()
    await within("disarmed after landing", 40.0, first(d.telemetry.subscribe_armed(), lambda armed: not armed))


async def heading_deg(d: Drone) -> float:
    return (await within("a heading", 5.0, first(d.telemetry.subscribe_heading()))).heading_deg


# ---- flight: takeoff, 5 s of Offboard at 1 m/s north, land ------------------------------------------
async def _fly_north(vehicle: int) -> None:
    async with connect(vehicle) as d:
        await take_off(d)
        yaw = await heading_deg(d)
        pvn = Latest(d.telemetry.subscribe_position_velocity_ned())
        modes = Latest(d.telemetry.subscribe_flight_mode())
        try:
            await d.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, yaw))  # MAVSDK: a setpoint before start
            await d.offboard.start()
            await modes.until("flight mode OFFBOARD", 3.0, lambda m: m == FlightMode.OFFBOARD)
            start = await pvn.until("position_velocity_ned", 3.0, lambda _: True)
            await d.offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, yaw))
            await asyncio.sleep(5.0)
            end = pvn.value
            assert modes.value == FlightMode.OFFBOARD, f"left offboard while flying: {modes.changes}"
            north = end.position.north_m - start.position.north_m
            east = end.position.east_m - start.position.east_m
            expected = PX4_DEFAULT.discrete(5.0 - PX4_DEFAULT.delay)[1][0]  # PX4's identified response, from rest
            assert abs(north - expected) <= 0.5, f"moved {north:.2f} m north (east {east:.2f} m) in 5 s at 1 m/s"
            await d.offboard.stop()
            await modes.until("leaving OFFBOARD after offboard.stop()", 3.0, lambda m: m != FlightMode.OFFBOARD)
        finally:
            await pvn.close()
            await modes.close()
        await land(d)


@pytest.mark.timeout(150)
def test_mavsdk_flies_vehicle_0(sim):
    run(sim, _fly_north(0))


@pytest.mark.timeout(150)
def test_mavsdk_flies_vehicle_3(sim):
    run(sim, _fly_north(3))


# ---- offboard-loss failsafe -------------------------------------------------------------------------
class Companion:
    """Offboard velocity setpoints at 20 Hz from a separate MAVLink source, stopped at a known instant."""

    def __init__(self, vehicle: int) -> None:
        self.target = vehicle + 1
        port = BASE + px4.VEHICLE_PORT_OFFSET + vehicle
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=246, source_component=191)
        self.last_setpoint: float | None = None
        self._task: asyncio.Task | None = None

    def start(self, yaw_rad: float) -> None:
        self._task = asyncio.create_task(self._stream(yaw_rad))

    async def _stream(self, yaw_rad: float) -> None:
        while True:
            self.conn.mav.set_position_target_local_ned_send(
                0, self.target, 1, mav.MAV_FRAME_LOCAL_NED, MASK_VEL_YAW, 0, 0, 0, 0.0, 0.0, 0.0, 0, 0, 0, yaw_rad, 0
            )
            self.last_setpoint = time.monotonic()
            await asyncio.sleep(0.05)

    async def stop(self) -> float | None:
        """Stop the stream at once (idempotent); returns the time of the last setpoint sent."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        return self.last_setpoint

    def request_offboard(self) -> None:
        """DO_SET_MODE offboard, as a companion sends it (its ACK goes to PX4's one partner, MAVSDK)."""
        self.conn.mav.command_long_send(
            self.target, 1, mav.MAV_CMD_DO_SET_MODE, 0, *px4.set_mode_params("offboard"), 0, 0, 0, 0
        )

    def close(self) -> None:
        self.conn.close()


async def _offboard_loss(vehicle: int, loss_s: float | None) -> None:
    """Fly, enter Offboard on companion setpoints, cut them, time the fallback to Position mode."""
    async with connect(vehicle) as d:
        if loss_s is not None:
            await d.param.set_param_float("COM_OF_LOSS_T", loss_s)
        timeout_s = await d.param.get_param_float("COM_OF_LOSS_T")
        assert math.isclose(timeout_s, 1.0 if loss_s is None else loss_s, abs_tol=1e-6), timeout_s
        await take_off(d)
        yaw = math.radians(await heading_deg(d))
        modes = Latest(d.telemetry.subscribe_flight_mode())
        companion = Companion(vehicle)
        try:
            companion.start(yaw)
            await asyncio.sleep(1.5)  # setpoints stream before the switch, as PX4 requires
            for _ in range(3):  # a command is resent until its effect shows, as MAVLink senders retry
                companion.request_offboard()
                with contextlib.suppress(AssertionError):
                    await modes.until("flight mode OFFBOARD", 1.0, lambda m: m == FlightMode.OFFBOARD)
                    break
            assert modes.value == FlightMode.OFFBOARD, f"no OFFBOARD after 3 DO_SET_MODE: {modes.changes}"
            await asyncio.sleep(2.0)
            assert modes.value == FlightMode.OFFBOARD, f"left offboard while setpoints streamed: {modes.changes}"
            last = await companion.stop()
            assert last is not None
            await modes.until(
                f"leaving OFFBOARD after the setpoints stopped (COM_OF_LOSS_T {timeout_s:g} s)",
                timeout_s + 3.0,
                lambda m: m != FlightMode.OFFBOARD,
            )
            left_at, mode = next((t, m) for t, m in modes.changes if t > last and m != FlightMode.OFFBOARD)
            delay = left_at - last
            assert mode == FlightMode.POSCTL, f"fell back to {mode!r}, PX4 (COM_OBL_RC_ACT 0) goes to Position"
            assert timeout_s <= delay <= timeout_s + 0.7, f"left offboard {delay:.3f} s after the last setpoint"
        finally:
            await modes.close()
            await companion.stop()
            companion.close()
        await land(d)


@pytest.mark.timeout(150)
def test_offboard_loss_after_com_of_loss_t_set_by_mavsdk(sim):
    run(sim, _offboard_loss(1, 0.5))


@pytest.mark.timeout(150)
def test_offboard_loss_after_default_com_of_loss_t(sim):
    run(sim, _offboard_loss(2, None))


# ---- low-battery failsafe ------------------------------------------------------------------------------
async def _battery_runs_out(vehicle: int) -> None:
    async with connect(vehicle) as d:
        await d.param.set_param_float("SIM_BAT_DRAIN", 25.0)  # PX4 SITL's battery simulation parameters
        await d.param.set_param_float("SIM_BAT_MIN_PCT", 5.0)
        await d.param.set_param_int("COM_LOW_BAT_ACT", 2)  # land at critical (PX4 SITL's default 3: RTL)
        await take_off(d)
        battery = Latest(d.telemetry.subscribe_battery())
        modes = Latest(d.telemetry.subscribe_flight_mode())
        try:
            await modes.until("LAND after the battery went critical", 40.0, lambda m: m == FlightMode.LAND)
            left = battery.value.remaining_percent
            # BAT_CRIT_THR is 7 %; BATTERY_STATUS comes at 1 Hz while this drain takes 4 % a second
            assert left < 12.0, f"landed with {left:.1f} % left"
        finally:
            await battery.close()
            await modes.close()
        await within("disarmed after the failsafe landing", 40.0, first(d.telemetry.subscribe_armed(), lambda a: not a))
        with pytest.raises(Exception, match="DENIED|denied"):
            await d.action.arm()  # PX4 refuses to arm on a critical battery


@pytest.mark.timeout(150)
def test_mavsdk_sees_the_low_battery_failsafe_land(sim):
    run(sim, _battery_runs_out(4))
