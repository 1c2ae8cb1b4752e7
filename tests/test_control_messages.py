"""Operator control messages (CONTROL.md): strict decoding, per-reason counting, one ack per command id,
and what each flight command does in each lifecycle phase."""

from __future__ import annotations

import json
import threading

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.bus import keys
from companion.bus.control_endpoint import COUNTERS, DroneControl
from companion.bus.control_messages import (
    Ack,
    ControlError,
    DroneStatus,
    decode_ack,
    decode_command,
    decode_status,
    encode,
    new_command,
)
from companion.flight.lifecycle import Phase, operator_verdict

SWARM = "alpha"


def raw(**fields) -> bytes:
    base = {"v": 1, "swarm": SWARM, "id": "abc123", "cmd": "hold", "drones": None, "args": {}}
    return json.dumps({**base, **fields}).encode()


def test_commands_acks_and_status_round_trip() -> None:
    cmd = new_command(SWARM, "goal", [0, 2], {"direction": [0.0, 2.0], "goal_line": 30.0})
    back = decode_command(encode(cmd), SWARM)
    assert back == cmd and back.for_drone(2) and not back.for_drone(1)
    assert back.goal().direction == (0.0, 2.0)  # normalised by the drone, against its mission
    ack = Ack(swarm=SWARM, id=cmd.id, drone=2, cmd="goal", accepted=False, phase="mission", why="x")
    assert decode_ack(encode(ack)) == ack
    status = DroneStatus(
        swarm=SWARM, drone=1, size=3, t=1.0, phase="wait_start", mode="hold", armed=False, controller="prc",
        ctl_mode="formation", kappa=1.0, position=None, velocity=(0.0, 0.0, 0.0), battery_pct=None,
        autopilot_heard_s=0.1, neighbours=[0, 2], deadline_misses=0, ticks=5, bus={"accepted": 3}, control={},
        mission={"speed": 1.0}, formation={"shape": "v"},
    )  # fmt: skip
    assert decode_status(encode(status)) == status


@pytest.mark.parametrize(
    ("payload", "reason", "words"),
    [
        (b"x" * 5000, "command_oversized", "5000 bytes"),
        (b"\xff\xfe", "command_malformed", "not JSON"),
        (b"[1, 2]", "command_malformed", "not a JSON object"),
        (raw(cmd="explode"), "command_malformed", "cmd"),
        (raw(colour="red"), "command_malformed", "colour"),
        (raw(v=2), "command_malformed", "v"),
        (raw(id="has space"), "command_malformed", "id"),
        (raw(swarm="beta"), "command_foreign_swarm", "'beta'"),
        (raw(args={"speed": 1.0}), "command_malformed", "takes no arguments"),
        (raw(cmd="goal", args={}), "command_malformed", "at least one"),
        (raw(cmd="goal", args={"altitude": 500.0}), "command_malformed", "altitude"),
        (raw(cmd="goal", args={"speed": "fast"}), "command_malformed", "speed"),
        (raw(cmd="formation", args={"shape": "custom"}), "command_malformed", "offsets"),
        (raw(cmd="formation", args={"spacing": -1}), "command_malformed", "spacing"),
    ],
)
def test_bad_commands_are_refused_with_the_reason_and_the_key(payload: bytes, reason: str, words: str) -> None:
    with pytest.raises(ControlError) as exc:
        decode_command(payload, SWARM)
    assert exc.value.reason == reason and words in str(exc.value)


@pytest.mark.parametrize(
    ("command", "phase", "armed", "airborne", "accepted", "then", "asks"),
    [
        ("start", Phase.WAIT_START, False, False, True, Phase.ARMING, None),
        ("start", Phase.WAIT_START, True, True, True, Phase.PRIMING, None),  # a daemon restarted in flight
        ("start", Phase.HOLDING, True, True, True, Phase.PRIMING, None),
        ("start", Phase.DONE, True, True, True, Phase.PRIMING, None),  # a new goal after the last one
        ("start", Phase.MISSION, True, True, True, None, None),  # already flying: nothing changes
        ("start", Phase.OVERRIDDEN, True, True, False, None, None),  # never takes a vehicle back
        ("start", Phase.FAILED, True, True, False, None, None),
        ("start", Phase.LINK_LOST, True, True, False, None, None),
        ("hold", Phase.MISSION, True, True, True, Phase.HOLDING, "hold"),
        ("hold", Phase.OVERRIDDEN, True, True, True, Phase.HOLDING, "hold"),  # the operator may always hold
        ("hold", Phase.ARMING, False, False, True, Phase.WAIT_START, None),  # cancels the start
        ("hold", Phase.TAKING_OFF, True, False, True, Phase.LANDING, "land"),  # armed on the ground: land
        ("land", Phase.FAILSAFE, True, True, True, Phase.LANDING, "land"),
        ("land", Phase.WAIT_START, False, False, True, None, None),
        ("rtl", Phase.MISSION, True, True, True, Phase.RETURNING, "rtl"),
        ("rtl", Phase.CONNECTING, True, True, False, None, None),
    ],
)
def test_what_each_flight_command_does_in_each_phase(command, phase, armed, airborne, accepted, then, asks):
    verdict = operator_verdict(command, phase, armed, airborne)
    assert (verdict.accepted, verdict.phase, verdict.request) == (accepted, then, asks), verdict.why
    assert verdict.why


@pytest.fixture(scope="module")
def endpoint():
    """A drone's control endpoint on a real Zenoh session (no network: local delivery only)."""
    config = zenoh.Config()
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    control = DroneControl(session, SWARM, 3)
    acks: list[Ack] = []
    lock = threading.Lock()

    def on_ack(sample: zenoh.Sample) -> None:
        with lock:
            acks.append(decode_ack(sample.payload.to_bytes()))

    sub = session.declare_subscriber(keys.ack_key(SWARM, 3), on_ack)
    yield control, acks
    sub.undeclare()
    control.close()
    session.close()


def test_a_repeated_command_id_is_acted_on_once_and_answered_again(endpoint) -> None:
    control, acks = endpoint
    cmd = new_command(SWARM, "land", [3])
    control.receive(encode(cmd))
    control.receive(encode(cmd))  # the operator resending before the tick answered: nothing to re-ack yet
    assert control.take() == [cmd] and control.take() == []
    control.ack(cmd, True, "landing", "land requested")
    control.receive(encode(cmd))  # resent after the ack: the same ack again, not a second landing
    assert control.take() == []
    deadline = threading.Event()
    for _ in range(50):
        if len([a for a in acks if a.id == cmd.id]) >= 2:
            break
        deadline.wait(0.02)
    mine = [a for a in acks if a.id == cmd.id]
    assert len(mine) == 2 and mine[0] == mine[1] and mine[0].phase == "landing"
    assert control.counters()["command_repeat"] == 2
    control.receive(encode(new_command(SWARM, "land", [1, 2])))
    assert control.take() == [] and control.counters()["command_not_for_me"] == 1


_VALID = [
    encode(new_command(SWARM, "start")),
    encode(new_command(SWARM, "goal", [3], {"speed": 1.5, "goal_line": 40.0})),
    encode(new_command(SWARM, "formation", None, {"shape": "line", "spacing": 2.0})),
]


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    payload=st.one_of(
        st.binary(max_size=5000),
        st.tuples(st.sampled_from(_VALID), st.integers(0, 300), st.binary(min_size=1, max_size=4)).map(
            lambda t: t[0][: t[1]] + t[2] + t[0][t[1] + len(t[2]) :]
        ),
        st.dictionaries(st.sampled_from(["v", "swarm", "id", "cmd", "drones", "args", "x"]),
                        st.one_of(st.none(), st.integers(), st.text(max_size=8), st.lists(st.integers(), max_size=3),
                                  st.dictionaries(st.text(max_size=6), st.floats(), max_size=3)),
                        max_size=7).map(lambda d: json.dumps(d).encode()),
    )
)  # fmt: skip
def test_fuzzed_commands_are_counted_once_under_one_reason_and_never_raise(endpoint, payload: bytes) -> None:
    control, _ = endpoint
    before = control.counters()
    control.receive(payload)
    control.take()
    after = control.counters()
    changed = {k: after[k] - before[k] for k in COUNTERS if after[k] != before[k]}
    assert len(changed) == 1 and next(iter(changed.values())) == 1, changed
    assert "internal_error" not in changed
