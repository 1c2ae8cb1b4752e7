"""Injected bus faults on two real Zenoh sessions: a partition, a liar, loss and delay; and the config gate."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from companion.bus.faults import BusFaults, FaultWindow
from companion.bus.wire import StateMessage
from companion.bus.zenoh_bus import SwarmBus

PORT = 11900  # this file owns 11900..11919


def _pair(port: int, faults: BusFaults) -> tuple[SwarmBus, SwarmBus]:
    """Drone 0 (with the faults) and drone 1 (a healthy neighbour), connected on loopback."""
    a = SwarmBus("flt", 0, [f"tcp/127.0.0.1:{port}"], [], faults=faults)
    b = SwarmBus("flt", 1, [f"tcp/127.0.0.1:{port + 1}"], [f"tcp/127.0.0.1:{port}"])
    return a, b


def _state(drone: int, seq: int, x: float) -> StateMessage:
    traj = np.tile([x, 0.0, 5.0], (3, 1))
    return StateMessage(
        drone, seq, time.time(), np.array([x, 0.0, 5.0]), np.zeros(3), trajectory=traj, trajectory_dt=0.3
    )


def _exchange(a: SwarmBus, b: SwarmBus, seconds: float, start_seq: int = 1) -> int:
    """Both publish at 20 Hz for `seconds`; returns the next seq."""
    seq = start_seq
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        a.publish(_state(0, seq, 1.0))
        b.publish(_state(1, seq, 2.0))
        seq += 1
        time.sleep(0.05)
    return seq


@pytest.mark.timeout(60)
def test_partition_cuts_both_ways_then_heals_and_liar_shifts_position() -> None:
    faults = BusFaults(
        [
            FaultWindow(kind="partition", at_s=1.0, duration_s=1.5),
            FaultWindow(kind="liar", at_s=3.5, duration_s=5.0, offset_m=3.0),
        ]
    )
    a, b = _pair(PORT, faults)
    try:
        seq = _exchange(a, b, 0.8)  # the fault clock has not started: no fault yet
        assert [n.drone_id for n in b.neighbours(stale_after=0.3)] == [0]
        faults.start_clock()
        seq = _exchange(a, b, 1.2, seq)  # t 0..1.2: healthy
        assert [n.drone_id for n in a.neighbours(stale_after=0.3)] == [1]
        seq = _exchange(a, b, 1.2, seq)  # t 1.2..2.4: partitioned
        assert a.neighbours(stale_after=0.3) == () and b.neighbours(stale_after=0.3) == ()
        assert a.counters()["fault_cut_out"] > 0 and a.counters()["fault_cut_in"] > 0
        seq = _exchange(a, b, 1.6, seq)  # t 2.4..4.0: healed, then lying from 3.5
        (seen,) = b.neighbours(stale_after=0.3)
        assert seen.position[1] == pytest.approx(3.0) and seen.position[0] == pytest.approx(1.0)
        assert np.allclose(seen.trajectory[:, 1], 3.0)  # the predicted trajectory lies too
        (own_view,) = a.neighbours(stale_after=0.3)
        assert own_view.position[1] == pytest.approx(0.0)  # what drone 0 hears is true
    finally:
        a.close()
        b.close()


@pytest.mark.timeout(60)
def test_bus_loss_and_delay_on_what_a_drone_publishes() -> None:
    faults = BusFaults([FaultWindow(kind="bus", at_s=0.0, loss=0.5, delay_ms=400.0)], seed=3)
    a, b = _pair(PORT + 4, faults)
    try:
        _exchange(a, b, 0.8)
        faults.start_clock()
        base = b.counters()["accepted"]
        early = None
        for k, seq in enumerate(range(1000, 1040)):
            a.publish(_state(0, seq, 1.0))
            time.sleep(0.05)
            if k == 5:  # 0.3 s in: everything sent so far is still held back (400 ms)
                early = b.counters()["accepted"] - base
        time.sleep(0.8)
        got = b.counters()["accepted"] - base
        c = a.counters()
        assert early == 0
        assert c["fault_lost"] + c["fault_delayed"] == 40 and 10 <= c["fault_lost"] <= 30
        assert got == c["fault_delayed"]  # every delayed message arrived, none of the lost
    finally:
        a.close()
        b.close()


def test_faults_in_a_config_need_allow(tmp_path: Path) -> None:
    cfg = {
        "drone_id": 0,
        "swarm": {"id": "flt", "size": 2},
        "origin": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_m": 400.0},
        "mission": {"direction": [1.0, 0.0], "speed": 1.0, "altitude": 5.0, "goal_line": 20.0},
        "faults": {"inject": [{"kind": "partition", "at_s": 5.0, "duration_s": 3.0}]},
    }
    path = tmp_path / "drone-0.toml"
    path.write_text(tomli_w.dumps(cfg))
    proc = subprocess.run(
        [sys.executable, "-m", "companion.daemon.main", "check-config", str(path)], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"error: {path}: faults.allow: faults.inject is set but faults.allow is false:"
        " set it true only for a fault-injection test"
    ]
