"""`swarm-sim --autopilot ardupilot`: the ArduPilot Copter rules a companion meets, over real UDP.

Each test starts its own simulator process because the rules under test happen at boot.
Boot and EKF delays are shortened with --param so the tests stay quick.
"""

from __future__ import annotations

import math
import time

import pytest

from companion.link import ardupilot
from companion.scenario import SCENARIO_DIR
from tests.flight_rig import TAKEOFF_MAX_S
from tests.sim_helpers import Client, mav, start_sim, stop_sim, wait_first_heartbeat

BOOT_BASE = 16540  # below the ephemeral range (32768..)
FLIGHT_BASE = 16560
FAILED = mav.MAV_RESULT_FAILED
ACCEPTED = mav.MAV_RESULT_ACCEPTED


def _ardupilot_sim(tmp_path, base: int, boot_s: float, ekf_s: float):
    return start_sim(
        tmp_path, SCENARIO_DIR / "open-field.toml", 1, base, "--autopilot", "ardupilot",
        "--param", f"SIM_BOOT_TIME={boot_s}", "--param", f"SIM_EKF_GPS_TIME={ekf_s}",
    )  # fmt: skip


def _speed(c: Client) -> float:
    lp = c.msg("LOCAL_POSITION_NED")
    return math.hypot(lp.vx, lp.vy)


def _moved(c: Client, seconds: float) -> tuple[float, float]:
    """Horizontal and vertical displacement (m) over the next `seconds`.

    Standing still is judged by position: the reported velocity carries the estimate's noise
    (+-0.2 m/s), so a speed threshold flickers while the vehicle is at rest.
    """
    a = c.msg("LOCAL_POSITION_NED")
    c.pump(seconds)
    b = c.msg("LOCAL_POSITION_NED")
    return math.hypot(b.x - a.x, b.y - a.y), abs(b.z - a.z)


@pytest.mark.timeout(30)
def test_boot_overwrites_mode_and_prearm_waits_for_gps(tmp_path):
    """A mode set while booting is lost to STABILIZE; arming is refused with PreArm text until the EKF has GPS."""
    started = time.monotonic()
    # (the boot is long enough for a simulator started on a busy machine, the suite's other worker flying)
    sim = _ardupilot_sim(tmp_path, BOOT_BASE, boot_s=4.0, ekf_s=7.0)
    c = Client(BOOT_BASE, dialect=ardupilot.DIALECT)
    try:
        wait_first_heartbeat(c)
        hb = c.msg("HEARTBEAT")
        assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA)
        assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and c.mode() == "stabilize"
        assert time.monotonic() - started < 4.0, "the simulator must be up well within its boot time"

        assert c.set_mode("guided") == ACCEPTED  # accepted while booting ...
        c.wait_for("GUIDED in the heartbeat", lambda: c.mode() == "guided", 1.0)
        c.wait_for("boot end: back to STABILIZE", lambda: c.mode() == "stabilize", 5.0)  # ... and overwritten
        assert c.msg("HEARTBEAT").custom_mode == ardupilot.CopterMode.STABILIZE

        assert c.set_mode("guided") == ACCEPTED
        c.wait_for("GUIDED in the heartbeat", lambda: c.mode() == "guided", 1.0)
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 5.0) == FAILED  # disarmed: no takeoff
        assert time.monotonic() - started < 6.5
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == FAILED
        text = c.msg("STATUSTEXT")
        assert text.text.startswith("PreArm: Need Position Estimate") and text.severity == mav.MAV_SEVERITY_CRITICAL
        assert not c.armed()

        deadline = time.monotonic() + 5.0
        while c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) != ACCEPTED:  # as the companion retries
            assert time.monotonic() < deadline, "arming still refused after SIM_EKF_GPS_TIME"
            c.pump(0.3)
        assert time.monotonic() - started >= 7.0
        c.wait_for("armed heartbeat", c.armed, 1.0)
        assert c.mode() == "guided"
    finally:
        c.close()
        stop_sim(sim)


@pytest.mark.timeout(60)
def test_guided_takeoff_velocity_and_timeout(tmp_path):
    """Takeoff in GUIDED (param7 above home); setpoints ignored until it is complete; stop GUID_TIMEOUT after the last."""
    sim = _ardupilot_sim(tmp_path, FLIGHT_BASE, boot_s=0.5, ekf_s=0.5)
    c = Client(FLIGHT_BASE, dialect=ardupilot.DIALECT)
    try:
        wait_first_heartbeat(c)
        c.pump(1.0)  # past SIM_BOOT_TIME and SIM_EKF_GPS_TIME
        assert c.mode() == "stabilize" and not c.armed()
        assert c.set_mode("guided") == ACCEPTED
        c.wait_for("GUIDED", lambda: c.mode() == "guided", 1.0)
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
        c.wait_for("armed", c.armed, 1.0)

        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 4.0) == ACCEPTED  # 4 m above home
        c.setpoint = (1.0, 0.0, 0.0, math.nan)  # north at 1 m/s, sent during the climb: ignored
        x0 = c.msg("LOCAL_POSITION_NED").x
        c.wait_for("4 m above home", lambda: c.msg("GLOBAL_POSITION_INT").relative_alt > 3700, TAKEOFF_MAX_S)
        assert c.mode() == "guided"
        assert abs(c.msg("LOCAL_POSITION_NED").x - x0) < 0.3, "a velocity setpoint during the takeoff was flown"
        # then the velocity is flown (the simulated loop answers as PX4's: 63 % of a step in about a second)
        c.wait_for("takeoff complete, then the velocity is flown", lambda: c.msg("LOCAL_POSITION_NED").vx > 0.63, 6.0)
        assert abs(c.msg("GLOBAL_POSITION_INT").relative_alt / 1000.0 - 4.0) < 0.3

        c.pump(1.0)
        c.setpoint = None
        last = time.monotonic()
        flying = _speed(c)
        c.pump(2.3)  # GUID_TIMEOUT (3 s) not over: still flying the last setpoint
        assert _speed(c) > 0.9 * flying and c.mode() == "guided"
        c.wait_for("braking after GUID_TIMEOUT", lambda: _speed(c) < 0.5 * flying, 4.0)
        assert 3.0 <= time.monotonic() - last <= 4.5
        assert c.mode() == "guided" and c.armed(), "the timeout stops the vehicle; it changes no mode"
        # PX4's velocity loop bleeds the last 0.1 m/s off slowly (../shared/px4-sih/README.md): wait for rest
        seconds = 0
        while (moved := _moved(c, 1.0))[0] >= 0.1:
            seconds += 1
            assert seconds < 12, f"still moving {moved[0]:.2f} m/s, 12 s after the stop"
        assert moved[1] < 0.15, "the stop changed the altitude"
        moved = _moved(c, 1.0)
        assert moved[0] < 0.2 and moved[1] < 0.15, f"moved {moved} m in the second after coming to rest"

        assert c.set_mode("loiter") == ACCEPTED
        c.wait_for("LOITER", lambda: c.mode() == "loiter", 1.0)
        assert c.command(mav.MAV_CMD_NAV_LAND) == ACCEPTED
        c.wait_for("LAND", lambda: c.mode() == "land", 1.0)
        c.wait_for("landed and disarmed", lambda: not c.armed(), 15.0)
        c.pump(0.5)
        assert c.mode() == "land", "ArduPilot stays in LAND after the landing"
    finally:
        c.close()
        stop_sim(sim)
