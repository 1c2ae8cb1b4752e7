"""A simulator-side link cut: for its duration nothing reaches the vehicle and nothing leaves it."""

from __future__ import annotations

import pytest

from tests.protocol_rig import MAV, Rig, of_kind

BASE = 30400
TICK = 0.02


@pytest.fixture
def rig():
    r = Rig(BASE)
    yield r
    r.close()


def test_cut_link_drops_both_ways_then_recovers(rig):
    rig.ep.cut_link(1.0, 2.0)
    assert of_kind(rig.pump(0.5, streams=True), "HEARTBEAT")  # t = 0.5: up

    rig.now = 1.0
    heard = []
    for _ in range(50):  # t = 1.0 .. 2.0 s: down
        heard += rig.pump(TICK, streams=True)
    rig.send(rig.enc.command_long_encode(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    heard += rig.pump(TICK, streams=True)
    assert heard == [] and not rig.vehicle.armed
    assert rig.ep.stats["cut_rx"] == 1 and rig.ep.stats["cut_tx"] > 50

    rig.now = 3.0  # the window is [1, 3): up again
    result, back = rig.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert result == MAV.MAV_RESULT_ACCEPTED and rig.vehicle.armed
    assert of_kind(rig.pump(TICK, streams=True) + rig.pump(1.0, streams=True), "HEARTBEAT")
