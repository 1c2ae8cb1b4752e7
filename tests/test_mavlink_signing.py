"""MAVLink 2 signing on the companion-autopilot link: the companion's pymavlink link against the real
simulator process, both holding one key, while third sockets on the same UDP ports forge packets."""

from __future__ import annotations

import re
import secrets
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import tomli_w
from pymavlink.dialects.v20 import common as mavlink

from companion.flight_records import read_flight_log
from companion.frames import GeoOrigin
from companion.link import px4, signing
from companion.link.mavlink_link import MavlinkLink
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.sil.launcher import SilOptions, companion_config
from sim_bridge.sim.simulator import local_port_offset
from tests.procs import WAY_IN, start_companion, stop
from tests.sim_helpers import start_sim, stop_sim

FLY_BASE, KEYS_BASE, ZENOH_PORT = 19540, 19560, 19650  # this file owns 19540..19659 (vehicles bind base + 40 + i)
OPEN_FIELD = SCENARIO_DIR / "open-field.toml"
WEST_AND_DOWN = (0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x09C7, 0, 0, 0, 0.0, -2.0, 2.0, 0, 0, 0, 0.0, 0.0)
FORCE_DISARM = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 21196.0, 0.0, 0.0, 0.0, 0.0, 0.0)
LANDED = (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 1, 4 << 16 | 6 << 24, mavlink.MAV_STATE_STANDBY, 3)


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


def _phases(log: Path) -> list[str]:
    return [r["phase"] for r in read_flight_log(log) if r["kind"] == "phase"]


@pytest.mark.timeout(90)
def test_a_signed_companion_flies_while_forged_packets_do_nothing(tmp_path: Path) -> None:
    """The daemon with autopilot.signing_key arms, takes off and enters offboard; meanwhile unsigned setpoints
    and badly signed forced disarms go to the vehicle, and an unsigned 'disarmed, in Land' heartbeat to the
    companion (which, believed, would make it hand the vehicle over as overridden)."""
    key_file = _key_file(tmp_path / "mavlink.key")
    opt = SilOptions(load_scenario(OPEN_FIELD).with_drones(1), OPEN_FIELD, "erc", tmp_path,
                     mavlink_base_port=FLY_BASE, zenoh_base_port=ZENOH_PORT)  # fmt: skip
    sim = start_sim(tmp_path, OPEN_FIELD, 1, FLY_BASE, "--signing-key", str(key_file))
    cfg = companion_config(opt, 0, autostart=True)
    cfg["autopilot"]["signing_key"] = str(key_file)
    cfg["mission"]["altitude"] = 2.0  # a shorter climb
    companion = start_companion(cfg, tmp_path / "drone-0.toml")
    log = tmp_path / "logs" / "drone-0-flight.jsonl"
    vehicle_port = FLY_BASE + local_port_offset(1)
    unsigned, wrong_key = Forger(), Forger(secrets.token_bytes(32))
    spoofer = Forger(component=mavlink.MAV_COMP_ID_AUTOPILOT1)  # plays the autopilot to the companion
    try:
        phases: list[str] = []
        rounds, mission_at, end = 0, None, time.monotonic() + 45.0
        while mission_at is None or rounds < mission_at + 10:  # up to offboard, then half a second more
            assert time.monotonic() < end and companion.poll() is None, (phases, companion.poll())
            unsigned.send(mavlink.MAVLink_set_position_target_local_ned_message(*WEST_AND_DOWN), vehicle_port)
            wrong_key.send(mavlink.MAVLink_command_long_message(1, 1, *FORCE_DISARM), vehicle_port)
            if phases and rounds % 10 == 0:  # once the companion listens: 2 Hz
                spoofer.send(mavlink.MAVLink_heartbeat_message(*LANDED), FLY_BASE)
            time.sleep(0.05)
            rounds += 1
            if mission_at is None and rounds % 10 == 0:
                phases = _phases(log)
                mission_at = rounds if "mission" in phases else None
        assert unsigned.answers() == 0 and wrong_key.answers() == 0  # no ACK, no telemetry: not even made the peer
    finally:
        stop(companion)
        stop_sim(sim)
        for f in (unsigned, wrong_key, spoofer):
            f.close()
    records = read_flight_log(log)
    phases = [r["phase"] for r in records if r["kind"] == "phase"]
    assert phases[:7] == list(WAY_IN), phases
    assert records[-1]["kind"] == "shutdown"
    assert records[-1]["link"] == {"malformed": 0, "unsigned": spoofer.sent, "bad_signature": 0}, records[-1]
    sim_log = (tmp_path / "sim-stderr.log").read_text()
    counts = _sim_counts(sim_log)
    assert counts["unsigned"] == unsigned.sent and counts["bad_signature"] == wrong_key.sent, counts
    assert "dropped an unsigned SET_POSITION_TARGET_LOCAL_NED from system 1 at 127.0.0.1:" in sim_log
    assert "dropped a badly signed COMMAND_LONG from system 1" in sim_log
    assert "disarmed" not in sim_log


@pytest.mark.timeout(60)
def test_a_wrong_key_or_no_key_does_not_connect(tmp_path: Path) -> None:
    """Vehicle 1's companion (the daemon) has another key: it never connects and says why, once; vehicle 2's
    link has no key: it hears the signed vehicle (pymavlink without a key reads signed packets) but is not heard."""
    key_file = _key_file(tmp_path / "mavlink.key")
    scenario = load_scenario(OPEN_FIELD).with_drones(2)
    opt = SilOptions(scenario, OPEN_FIELD, "erc", tmp_path, mavlink_base_port=KEYS_BASE, zenoh_base_port=ZENOH_PORT)
    sim = start_sim(tmp_path, OPEN_FIELD, 2, KEYS_BASE, "--signing-key", str(key_file))
    cfg = companion_config(opt, 0, autostart=True)
    cfg["autopilot"]["signing_key"] = str(_key_file(tmp_path / "another.key"))
    cfg["zenoh"]["connect"] = []
    (tmp_path / "drone-0.toml").write_text(tomli_w.dumps(cfg))
    wrong = subprocess.Popen([sys.executable, "-m", "companion.daemon.main", "--config", str(tmp_path / "drone-0.toml"),
                              "--duration", "2.5"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    origin = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    unsigned = MavlinkLink(f"udpin:127.0.0.1:{KEYS_BASE + 1}", 2, px4.DIALECT, origin)
    try:
        _wait("vehicle 2's telemetry on the link without a key", lambda: unsigned.state().has_position)
        assert unsigned.arm().result is None  # the vehicle dropped every try: no COMMAND_ACK
        assert not unsigned.state().armed
        out, err = wrong.communicate(timeout=30)
    finally:
        unsigned.close()
        stop(wrong)
        stop_sim(sim)
    assert wrong.returncode == 0 and out == "", out  # no phase change: it stayed connecting
    said = [ln for ln in err.splitlines() if ln.startswith("autopilot link: ")]
    assert len(said) == 1, err  # once, not once per message
    assert said[0].startswith("autopilot link: dropped a badly signed ") and "from system 1: it is not signed with" \
        " autopilot.signing_key (another key, or a forgery)" in said[0], said[0]  # fmt: skip
    records = read_flight_log(tmp_path / "logs" / "drone-0-flight.jsonl")
    assert [r["kind"] for r in records if r["kind"] != "tick"] == ["shutdown"]
    assert records[-1]["phase"] == "connecting" and records[-1]["link"]["bad_signature"] > 50, records[-1]
    sim_log = (tmp_path / "sim-stderr.log").read_text()
    assert "vehicle 1: dropped a badly signed HEARTBEAT from system 1" in sim_log
    assert "vehicle 2: dropped an unsigned" in sim_log
    counts = _sim_counts(sim_log)
    assert counts["unsigned"] >= 3 and counts["bad_signature"] >= 1, counts  # 3 arm tries; heartbeats
    assert "armed" not in sim_log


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


def test_only_radio_status_passes_unsigned() -> None:
    """The spec's one exception: a telemetry radio injects RADIO_STATUS and cannot sign it."""
    radio = mavlink.MAVLink(None, 51, 68)  # a SiK radio's ids
    receiver = mavlink.MAVLink(None, 2, 1)
    receiver.robust_parsing = True
    signing.enable(receiver, secrets.token_bytes(32), 0)
    status = mavlink.MAVLink_radio_status_message(180, 170, 90, 40, 35, 0, 0)
    got = receiver.parse_buffer(status.pack(radio) + _heartbeat().pack(radio))
    assert [m.get_type() for m in got] == ["RADIO_STATUS", "BAD_DATA"]
    assert (
        signing.rejection(got[1]) == "unsigned" and signing.describe(got[1]) == "an unsigned HEARTBEAT from system 51"
    )


def test_a_key_file_is_64_hex_digits_or_32_raw_bytes(tmp_path: Path) -> None:
    key = secrets.token_bytes(32)
    (tmp_path / "hex").write_text(f"  {key.hex().upper()}\n")
    (tmp_path / "raw").write_bytes(key)
    assert signing.read_key(tmp_path / "hex") == signing.read_key(tmp_path / "raw") == key
