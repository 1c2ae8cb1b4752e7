"""With --gcs-port, one ground-station socket sees every vehicle and can command each, as with PX4 SITL's 14550."""

from __future__ import annotations

import socket
import time

from companion.scenario import SCENARIO_DIR
from tests.sim_helpers import mav, start_sim, stop_sim

BASE, GCS = 31540, 31650


def test_gcs_port_sees_all_vehicles_and_commands_one(tmp_path):
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", GCS))
    gcs.settimeout(0.2)
    proc = start_sim(tmp_path, SCENARIO_DIR / "open-field.toml", 3, BASE, "--gcs-port", str(GCS))
    parser = mav.MAVLink(None)
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=mav.MAV_COMP_ID_MISSIONPLANNER)
    try:
        addr_of: dict[int, tuple[str, int]] = {}
        acks: list[object] = []
        deadline = time.monotonic() + 5.0
        asked = False
        while time.monotonic() < deadline and not acks:
            try:
                data, addr = gcs.recvfrom(65535)
            except TimeoutError:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT":
                    addr_of[m.get_srcSystem()] = addr
                elif m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 2:
                    acks.append(m)
            if len(addr_of) == 3 and not asked:
                ask = enc.command_long_encode(2, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
                gcs.sendto(ask.pack(enc), addr_of[2])
                asked = True
        assert sorted(addr_of) == [1, 2, 3], f"heartbeats on the GCS port from systems {sorted(addr_of)}"
        assert len({a[1] for a in addr_of.values()}) == 3  # each vehicle from its own port
        assert acks and acks[0].command == mav.MAV_CMD_REQUEST_MESSAGE and acks[0].result == mav.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()
        stop_sim(proc)
