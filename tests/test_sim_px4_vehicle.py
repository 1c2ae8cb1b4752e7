"""One simulated vehicle flown the way a companion flies PX4: arm, takeoff, offboard, failsafe, land."""

from __future__ import annotations

import socket
import time

import pytest

from companion.control.response import PX4_DEFAULT
from companion.link import px4
from companion.scenario import SCENARIO_DIR, load_scenario
from tests.flight_rig import TAKEOFF_MAX_S
from tests.sim_helpers import Client, mav, start_sim, stop_sim, wait_first_heartbeat

BASE = 24540


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sim")
    # nothing to fly into; exact positions (the sequence is under test, not the estimate)
    proc = start_sim(tmp, SCENARIO_DIR / "open-field.toml", 1, BASE, "--positioning", "ideal")
    yield proc
    stop_sim(proc)


@pytest.fixture
def client(sim):
    c = Client(BASE)
    wait_first_heartbeat(c)
    yield c
    c.close()


@pytest.mark.timeout(60)
def test_px4_flight_sequence(client):
    c = client
    hb = c.msg("HEARTBEAT")
    assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not c.armed()
    assert hb.custom_mode == px4.custom_mode_of("hold") and hb.system_status == mav.MAV_STATE_STANDBY
    assert c.msg("HEARTBEAT").get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1

    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    c.wait_for("armed heartbeat", c.armed, 2.0)

    origin_alt = load_scenario(SCENARIO_DIR / "open-field.toml").origin.alt_m
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, origin_alt + 5.0) == mav.MAV_RESULT_ACCEPTED
    c.wait_for("takeoff mode", lambda: c.mode() == "takeoff", 2.0)
    c.wait_for(
        "hold at 5 m",
        lambda: c.mode() == "hold" and abs(c.msg("GLOBAL_POSITION_INT").relative_alt - 5000) < 300,
        TAKEOFF_MAX_S,
    )
    c.pump(0.5)
    assert abs(c.msg("GLOBAL_POSITION_INT").relative_alt / 1000.0 - 5.0) < 0.3
    assert c.msg("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_IN_AIR

    # PX4 refuses offboard until setpoints stream
    assert c.set_mode("offboard") == mav.MAV_RESULT_TEMPORARILY_REJECTED
    c.pump(0.3)
    assert c.mode() == "hold"

    c.setpoint = (0.0, 0.0, 0.0, 0.0)
    c.pump(1.5)
    assert c.set_mode("offboard") == mav.MAV_RESULT_ACCEPTED
    c.wait_for("offboard mode", lambda: c.mode() == "offboard", 2.0)

    x0 = c.msg("LOCAL_POSITION_NED").x
    c.setpoint = (1.0, 0.0, 0.0, 0.0)
    c.pump(5.0)
    lp = c.msg("LOCAL_POSITION_NED")
    x, vx, _ = PX4_DEFAULT.discrete(5.0 - PX4_DEFAULT.delay)[1]  # PX4's identified response to the step, from rest
    assert abs(lp.x - x0 - x) < 0.4, lp
    assert abs(lp.vx - vx) < 0.1 and abs(lp.y) < 0.2

    c.setpoint = None
    stopped = time.monotonic()
    c.wait_for("offboard-loss failsafe to posctl", lambda: c.mode() == "posctl", 3.0)
    assert time.monotonic() - stopped < 1.5

    assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    c.wait_for("land mode", lambda: c.mode() == "land", 2.0)
    c.wait_for("landing state", lambda: c.msg("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_LANDING, 2.0)
    c.wait_for(
        "on the ground", lambda: c.msg("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_ON_GROUND, 12.0
    )
    c.wait_for("disarmed", lambda: not c.armed(), 3.0)
    assert abs(c.msg("GLOBAL_POSITION_INT").relative_alt) < 50


@pytest.mark.timeout(30)
def test_commands_and_junk(client):
    c = client
    # disarmed: any mode change is accepted, unknown commands are UNSUPPORTED
    assert c.set_mode("posctl") == mav.MAV_RESULT_ACCEPTED
    assert c.set_mode("hold") == mav.MAV_RESULT_ACCEPTED
    assert c.command(31000) == mav.MAV_RESULT_UNSUPPORTED
    assert (
        c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HOME_POSITION, 200000) == mav.MAV_RESULT_ACCEPTED
    )
    c.wait_for("HOME_POSITION stream", lambda: "HOME_POSITION" in c.latest, 2.0)
    assert c.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
    c.wait_for("AUTOPILOT_VERSION", lambda: "AUTOPILOT_VERSION" in c.latest, 2.0)
    assert c.msg("AUTOPILOT_VERSION").capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2

    # junk, truncated packets and commands for other systems are dropped; the link lives on
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        good = c.conn.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(
            c.conn.mav
        )
        other = c.conn.mav.command_long_encode(7, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(
            c.conn.mav
        )
        for junk in (
            b"\x00" * 40,
            b"\xfd\xff" + bytes(range(200)),
            good[:-5],
            bytes([0xFD]) + good[1:-3] + b"xyz",
            other,
        ):
            raw.sendto(junk, ("127.0.0.1", BASE + 40))
        c.pump(0.5)
        assert not c.armed()
    finally:
        raw.close()
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
    c.wait_for("disarmed", lambda: not c.armed(), 2.0)
