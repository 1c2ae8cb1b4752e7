"""MAVLink 2 signing on the companion-autopilot link: the companion's pymavlink link against the real
simulator process, both holding one key, while third sockets on the same UDP ports forge packets."""

from __future__ import annotations

import re
import secrets
import socket
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.frames import GeoOrigin
from companion.link import px4, signing
from companion.link.mavlink_link import MavlinkLink
from sim_bridge.simulator import local_port_offset
from tests.sim_helpers import start_sim, stop_sim

FLY_BASE, KEYS_BASE = 43540, 43560  # this file owns 43540..43609 (companion ports and the vehicles' base + 40 + i)
ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
SCENARIO = """
name = "signing"
[origin]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 488.0
[mission]
direction = [1.0, 0.0]
speed = 1.0
altitude = 5.0
goal_line = 30.0
[swarm]
drones = 2
start_positions = [[0.0, 0.0], [0.0, 4.0]]
"""
FORCE_DISARM = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 21196.0, 0.0, 0.0, 0.0, 0.0, 0.0)
PX4_LAND_MODE = 4 << 16 | 6 << 24


def _key_file(path: Path) -> Path:
    path.write_text(secrets.token_hex(32) + "\n")
    return path


class Forger:
    """A third UDP socket that sends as system 1 (no key, or another key) and notes whatever comes back."""

    def __init__(self, key: bytes | None = None, component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=component)
        if key is not None:
            signing.enable(self.mav, key, 7)
        self.sent = 0

    def send(self, msg: mavlink.MAVLink_message, port: int) -> None:
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", port))
        self.sent += 1

    def answers(self) -> int:
        n = 0
        while True:
            try:
                self.sock.recvfrom(65535)
            except BlockingIOError:
                return n
            n += 1

    def close(self) -> None:
        self.sock.close()


def _wait(what: str, ok: Callable[[], bool], timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not ok():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.05)


def _sim_counts(log: str) -> dict[str, int]:
    """The simulator's counters from its exit line `swarm-sim: stopped (name N, ...)`."""
    m = re.search(r"swarm-sim: stopped \((.*)\)", log)
    assert m, log
    return {name: int(n) for name, n in (item.rsplit(" ", 1) for item in m[1].split(", "))}


@pytest.mark.timeout(60)
def test_a_signed_link_flies_and_forged_packets_do_nothing(tmp_path: Path) -> None:
    key_file = _key_file(tmp_path / "mavlink.key")
    (tmp_path / "signing.toml").write_text(SCENARIO)
    sim = start_sim(tmp_path, tmp_path / "signing.toml", 2, FLY_BASE, "--signing-key", str(key_file))
    vehicle_port = FLY_BASE + local_port_offset(2)  # vehicle 1's
    link = MavlinkLink(f"udpin:127.0.0.1:{FLY_BASE}", 1, px4.DIALECT, signing_key=signing.read_key(key_file))
    unsigned, wrong_key = Forger(), Forger(secrets.token_bytes(32))
    spoofer = Forger(component=mavlink.MAV_COMP_ID_AUTOPILOT1)  # plays the autopilot to the companion
    try:
        _wait("a verified position from the signed vehicle", lambda: link.telemetry().has_position)
        start = link.telemetry().position_enu(ORIGIN)
        west_and_down = (0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x09C7, 0, 0, 0, 0.0, -2.0, 2.0, 0, 0, 0, 0.0, 0.0)

        def stream(seconds: float) -> None:
            """20 Hz: the companion asks for east and up; the forgers for west and down, and a forced disarm."""
            for _ in range(round(seconds * 20)):
                link.send_velocity(np.array([1.0, 0.0, 1.0]), 0.0)
                unsigned.send(mavlink.MAVLink_set_position_target_local_ned_message(*west_and_down), vehicle_port)
                wrong_key.send(mavlink.MAVLink_command_long_message(1, 1, *FORCE_DISARM), vehicle_port)
                time.sleep(0.05)

        stream(1.0)
        assert link.set_mode("offboard").accepted
        assert link.arm().accepted
        stream(3.0)
        tel = link.telemetry()
        moved = tel.position_enu(ORIGIN) - start
        assert tel.armed and px4.DIALECT.mode_name(tel.custom_mode) == "offboard", tel
        assert moved[0] > 1.0 and moved[2] > 1.0, f"the signed setpoints were not flown: moved {moved}"
        assert unsigned.answers() == 0 and wrong_key.answers() == 0  # no ACK, no telemetry: not even made the peer

        # the other way: forged autopilot messages to the companion (disarmed, in Land) change nothing
        landed = (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 1, PX4_LAND_MODE, mavlink.MAV_STATE_STANDBY)
        for _ in range(5):
            spoofer.send(mavlink.MAVLink_heartbeat_message(*landed, 3), FLY_BASE)
            link.send_velocity(np.array([1.0, 0.0, 0.0]), 0.0)
            time.sleep(0.05)
        _wait("the autopilot's next messages", lambda: link.telemetry().global_at > time.monotonic() - 0.1)
        tel = link.telemetry()
        assert tel.armed and px4.DIALECT.mode_name(tel.custom_mode) == "offboard", tel
        assert (tel.unsigned, tel.bad_signature, tel.malformed) == (5, 0, 0)
    finally:
        link.close()
        for f in (unsigned, wrong_key, spoofer):
            f.close()
        stop_sim(sim)
    log = (tmp_path / "sim-stderr.log").read_text()
    counts = _sim_counts(log)
    assert counts["unsigned"] == unsigned.sent and counts["bad_signature"] == wrong_key.sent, counts
    assert "dropped an unsigned SET_POSITION_TARGET_LOCAL_NED from system 1 at 127.0.0.1:" in log
    assert "dropped a badly signed COMMAND_LONG from system 1" in log
    assert "disarmed" not in log


@pytest.mark.timeout(60)
def test_a_wrong_key_or_no_key_does_not_connect(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    key_file = _key_file(tmp_path / "mavlink.key")
    (tmp_path / "signing.toml").write_text(SCENARIO)
    sim = start_sim(tmp_path, tmp_path / "signing.toml", 2, KEYS_BASE, "--signing-key", str(key_file))
    wrong = MavlinkLink(f"udpin:127.0.0.1:{KEYS_BASE}", 1, px4.DIALECT, signing_key=secrets.token_bytes(32))
    unsigned = MavlinkLink(f"udpin:127.0.0.1:{KEYS_BASE + 1}", 2, px4.DIALECT)  # no key: hears, is not heard
    try:
        _wait("vehicle 2's telemetry on the link without a key", lambda: unsigned.telemetry().has_position)
        assert unsigned.arm().result is None  # the vehicle dropped every try: no COMMAND_ACK
        tel = wrong.telemetry()
        assert wrong.target_system == 0 and tel.heartbeat_at == -np.inf and not tel.has_position
        assert tel.bad_signature > 20 and tel.unsigned == 0, tel
        assert not unsigned.telemetry().armed
    finally:
        wrong.close()
        unsigned.close()
        stop_sim(sim)
    said = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("autopilot link: ")]
    assert len(said) == 1, said  # once, not once per message
    assert (
        "dropped a badly signed" in said[0] and "from system 1: it is not signed with autopilot.signing_key" in said[0]
    )
    log = (tmp_path / "sim-stderr.log").read_text()
    assert "vehicle 1: dropped a badly signed HEARTBEAT from system 1" in log
    assert "vehicle 2: dropped an unsigned" in log
    counts = _sim_counts(log)
    assert counts["unsigned"] >= 3 and counts["bad_signature"] >= 1, counts  # 3 arm tries and heartbeats
    assert "armed" not in log


def _heartbeat() -> mavlink.MAVLink_heartbeat_message:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
    )


def test_a_forgery_stamped_in_the_future_does_not_lock_out_the_real_sender() -> None:
    """pymavlink alone would record the forgery's timestamp for the stream and then drop every genuine packet as old."""
    key = secrets.token_bytes(32)
    genuine, forger = mavlink.MAVLink(None, 1, 191), mavlink.MAVLink(None, 1, 191)
    signing.enable(genuine, key, 1)
    signing.enable(forger, secrets.token_bytes(32), 1)  # the same stream: link 1, system 1, component 191
    forger.signing.timestamp = 2**48 - 16
    receiver = mavlink.MAVLink(None, 2, 1)
    receiver.robust_parsing = True
    signing.enable(receiver, key, 0)
    forged = receiver.parse_buffer(_heartbeat().pack(forger))
    assert [signing.rejection(m) for m in forged] == ["bad_signature"]
    packet = _heartbeat().pack(genuine)
    assert [m.get_type() for m in receiver.parse_buffer(packet)] == ["HEARTBEAT"]
    assert [signing.rejection(m) for m in receiver.parse_buffer(packet)] == ["bad_signature"]  # a replay


def test_a_key_file_is_64_hex_digits_or_32_raw_bytes(tmp_path: Path) -> None:
    key = secrets.token_bytes(32)
    (tmp_path / "hex").write_text(f"  {key.hex().upper()}\n")
    (tmp_path / "raw").write_bytes(key)
    assert signing.read_key(tmp_path / "hex") == signing.read_key(tmp_path / "raw") == key
