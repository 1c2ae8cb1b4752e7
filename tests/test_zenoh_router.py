"""The swarm's Zenoh router (`python -m companion.bus.router`, `swarm-ctl router`): drones in client
mode that know only the router's address see each other; bad input is one line, exit 2."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from companion.bus.wire import StateMessage
from companion.bus.zenoh_bus import SwarmBus
from tests.router_proc import start_router, stop_router

SWARM = "router-test"
PORT = 13500  # this file owns 13500..13599 (below the ephemeral range, 32768..)


def _state(drone_id: int, seq: int) -> StateMessage:
    p = np.array([float(drone_id), 0.0, 5.0])
    return StateMessage(drone_id=drone_id, seq=seq, t=time.time(), position=p, velocity=np.zeros(3),
                        trajectory=np.tile(p, (3, 1)), trajectory_dt=0.1)  # fmt: skip


@pytest.mark.timeout(60)
def test_client_drones_meet_through_the_router_and_sigterm_stops_it() -> None:
    router = start_router("--listen", f"tcp/127.0.0.1:{PORT}")
    buses: list[SwarmBus] = []
    try:
        buses = [SwarmBus(SWARM, i, [], [f"tcp/127.0.0.1:{PORT}"], mode="client") for i in range(3)]
        end, seq = time.monotonic() + 10.0, 0
        while time.monotonic() < end:
            seq += 1
            for b in buses:
                b.publish(_state(b.drone_id, seq))
            time.sleep(0.05)
            if all(len(b.neighbours(stale_after=1.0)) == 2 for b in buses):
                break
        for b in buses:
            seen = [n.drone_id for n in b.neighbours(stale_after=1.0)]
            assert seen == sorted({0, 1, 2} - {b.drone_id}), (b.drone_id, seen, b.counters())
            assert b.counters()["own_echo"] == 0
    finally:
        for b in buses:
            b.close()
        t0 = time.monotonic()
        code = stop_router(router)
    assert code == 0, router.stderr.read() if router.stderr else ""
    assert time.monotonic() - t0 < 3.0, "the router must exit promptly on SIGTERM"


@pytest.mark.timeout(60)
def test_port_in_use_is_one_line_exit_2() -> None:
    holder = start_router("--listen", f"tcp/127.0.0.1:{PORT + 1}")
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "companion.bus.router", "--listen", f"tcp/127.0.0.1:{PORT + 1}"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    finally:
        stop_router(holder)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"error: --listen tcp/127.0.0.1:{PORT + 1}: ") and "already in use" in lines[0]
    assert "cargo" not in lines[0] and "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--listen", "7447"], "--listen 7447: not a Zenoh endpoint"),
        (["--listen", f"tls/127.0.0.1:{PORT + 2}"], f"--listen tls/127.0.0.1:{PORT + 2}: needs --tls-ca, --tls-cert"),
        (["--tls-ca", "ca.pem"], "--tls-cert, --tls-key: required"),
        (["--config", "/nonexistent/zenoh.json5"], "--config /nonexistent/zenoh.json5: zenoh cannot use it"),
    ],
)
def test_bad_router_input_is_a_user_error(argv: list[str], needle: str) -> None:
    from companion.bus.router import main
    from companion.errors import UserError

    with pytest.raises(UserError) as err:
        main(argv)
    assert str(err.value).startswith(needle) and "\n" not in str(err.value)
