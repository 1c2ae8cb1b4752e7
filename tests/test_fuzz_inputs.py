"""Bad input, tried systematically (the properties `swarm-companion bench fuzz` measures, on a few hundred
examples each): the MAVLink receive path leaves the controller finite values, a damaged scenario or
config loads into usable values or fails with one line naming the key; and the crashes it found."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.errors import UserError
from companion.link.factory import dialect_named
from companion.link.mavlink_link import MavlinkLink, mav
from companion.link.obstacle_distance import obstacle_scan
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.bench.fuzz import (
    FIELD_DIR,
    ORIGIN,
    MavlinkReceiver,
    check_config_file,
    check_scenario_file,
    link_still_reads,
)
from sim_bridge.bench.mutate import BYTE_MUTATIONS, TREE_MUTATIONS, VALUES, eligible, mutate_bytes, mutate_tree

PORT = 11810  # 11810-11813: this file's UDP ports (the receiver, the link, the command's two)
FAST = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
ENC = mav.MAVLink(None, srcSystem=1, srcComponent=1)
FLOAT32 = st.floats(width=32)  # NaN and the infinities included
INT32 = st.integers(-(2**31), 2**31 - 1)
INT16 = st.integers(-(2**15), 2**15 - 1)
U16 = st.integers(0, 2**16 - 1)
POSITION = ENC.global_position_int_encode(0, 473977420, 85455940, 493000, 5000, 100, -50, 0, 0)

ABSURD = st.one_of(
    st.builds(lambda *f: ENC.attitude_encode(0, *f), *[FLOAT32] * 6),
    st.builds(lambda *f: ENC.local_position_ned_encode(0, *f), *[FLOAT32] * 6),
    st.builds(
        lambda lat, lon, alt, v: ENC.global_position_int_encode(0, lat, lon, alt, alt, *v, 0),
        INT32,
        INT32,
        INT32,
        st.tuples(INT16, INT16, INT16),
    ),
    st.builds(
        lambda d, inc, lo, hi, inc_f, offset, frame: ENC.obstacle_distance_encode(
            0, 0, d, inc, lo, hi, inc_f, offset, frame
        ),
        st.lists(st.sampled_from([0, 1, 300, 65534, 65535]) | U16, min_size=72, max_size=72),
        st.integers(0, 255),
        U16,
        U16,
        FLOAT32,
        FLOAT32,
        st.sampled_from([0, 1, 12, 255]),
    ),
    st.builds(lambda r: ENC.sys_status_encode(0, 0, 0, 0, 0, 0, r, 0, 0, 0, 0, 0, 0), st.integers(-128, 127)),
    st.builds(lambda b, c: ENC.heartbeat_encode(2, 12, b, c, 4), st.integers(0, 255), st.integers(0, 2**32 - 1)),
)


def frame(msg) -> bytes:
    return msg.pack(ENC)


@pytest.fixture
def receiver():
    r = MavlinkReceiver(PORT)
    yield r
    r.close()


# --- the MAVLink receive path -------------------------------------------------------------------


@pytest.mark.timeout(120)
def test_absurd_and_damaged_mavlink_leave_the_controller_finite_values(receiver: MavlinkReceiver) -> None:
    assert receiver.push(frame(POSITION)) is None  # a good fix first: bad values must not replace it
    outcomes = {"taken": 0, "dropped or rejected": 0}

    @settings(FAST, max_examples=400)
    @given(ABSURD, st.sampled_from([None, *BYTE_MUTATIONS]), st.floats(0, 1), st.integers(0, 255))
    def check(msg, mutation, where: float, value: int) -> None:
        data = frame(msg)
        if mutation is not None:
            data = mutate_bytes(data, mutation, where, value, frame(POSITION))
        # raises Crash if the controller would see a non-finite or out-of-range value
        outcomes["taken" if receiver.push(data) is None else "dropped or rejected"] += 1

    check()
    assert outcomes["taken"] > 0 and outcomes["dropped or rejected"] > 0
    s = receiver.telemetry["px4"].state
    assert s.position is not None and np.all(np.isfinite(s.position)) and math.isfinite(s.yaw)


def test_nan_yaw_and_latitude_past_the_pole_are_dropped_and_counted(receiver: MavlinkReceiver) -> None:
    receiver.push(frame(POSITION))
    receiver.push(frame(ENC.attitude_encode(0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0)))
    t = receiver.telemetry["px4"]
    before = t.rejected
    assert receiver.push(frame(ENC.attitude_encode(0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0))) == "ATTITUDE rejected"
    assert receiver.push(frame(ENC.global_position_int_encode(0, 2**31 - 1, 0, 0, 0, 0, 0, 0, 0))) == (
        "GLOBAL_POSITION_INT rejected"
    )
    assert t.rejected == before + 2
    s = t.state  # the last good values stay: heading 0.5 rad east of north, 5 m above the origin
    assert s.yaw == pytest.approx(math.pi / 2.0 - 0.5) and s.position == pytest.approx([0.0, 0.0, 5.0], abs=1e-6)


def test_battery_beyond_100_percent_is_not_taken(receiver: MavlinkReceiver) -> None:
    receiver.push(frame(ENC.sys_status_encode(0, 0, 0, 0, 0, 0, 55, 0, 0, 0, 0, 0, 0)))
    assert receiver.push(frame(ENC.sys_status_encode(0, 0, 0, 0, 0, 0, 120, 0, 0, 0, 0, 0, 0))) == "SYS_STATUS rejected"
    assert receiver.push(frame(ENC.sys_status_encode(0, 0, 0, 0, 0, 0, -1, 0, 0, 0, 0, 0, 0))) is None  # unknown
    assert receiver.telemetry["px4"].state.battery_pct == 55.0


@pytest.mark.parametrize("increment_f,offset", [(math.nan, 0.0), (math.inf, 0.0), (5.0, math.nan), (5.0, -math.inf)])
def test_obstacle_scan_with_non_finite_angles_gives_no_points(increment_f: float, offset: float) -> None:
    """Found by the fuzz: such a scan placed NaN obstacle points in front of the controller."""
    scan = ENC.obstacle_distance_encode(0, 0, [300] * 72, 5, 20, 1000, increment_f, offset, 1)
    assert obstacle_scan(scan.to_dict(), 0.0, 0.0).points(np.zeros(3)).shape == (0, 2)
    good = ENC.obstacle_distance_encode(0, 0, [300] * 72, 5, 20, 1000, 5.0, 0.0, 1)
    assert obstacle_scan(good.to_dict(), 0.0, 0.0).points(np.zeros(3)).shape == (72, 2)


@pytest.mark.timeout(60)
def test_running_link_survives_garbage_and_absurd_frames() -> None:
    """The link's own reader thread, on a real socket: after a burst of bad datagrams it still takes a position."""
    link = MavlinkLink(f"udpin:127.0.0.1:{PORT + 1}", 1, dialect_named("px4"), ORIGIN)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        heartbeat = frame(ENC.heartbeat_encode(2, 12, 0, 0, 4))  # the link follows the system that heartbeats
        burst = [heartbeat, b"\xfd" + bytes(range(40)), frame(POSITION)[:-3], b"", b"\xfe\x09" + bytes(20)]
        for data in burst * 50:
            tx.sendto(data, ("127.0.0.1", PORT + 1))
        assert link_still_reads(link, PORT + 1, tx)
        tx.sendto(frame(ENC.attitude_encode(0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0)), ("127.0.0.1", PORT + 1))
        deadline = time.monotonic() + 2.0
        while link.counters().rejected == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        counters = link.counters()
        assert counters.malformed > 0 and counters.rejected > 0 and math.isfinite(link.state().yaw)
    finally:
        tx.close()
        link.close()


# --- scenario and config files ------------------------------------------------------------------


def damaged(data: st.DataObject, tree: dict) -> dict:
    for _ in range(data.draw(st.integers(1, 3))):
        kind = data.draw(st.sampled_from(TREE_MUTATIONS))
        if places := eligible(tree, kind):
            tree = mutate_tree(tree, kind, data.draw(st.sampled_from(places)), data.draw(st.sampled_from(VALUES[kind])))
    return tree


SCENARIOS = {p.name: tomllib.loads(p.read_text()) for p in sorted(SCENARIO_DIR.glob("*.toml"))}
CONFIGS = {p.name: tomllib.loads(p.read_text()) for p in sorted(FIELD_DIR.glob("drone-*.toml"))}


@pytest.mark.parametrize("kind", ["scenario", "config"])
def test_damaged_files_load_or_name_the_key(kind: str) -> None:
    trees, check_file = (SCENARIOS, check_scenario_file) if kind == "scenario" else (CONFIGS, check_config_file)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{kind}.toml"
        (Path(tmp) / "obstacles").symlink_to(FIELD_DIR / "obstacles")  # the field configs name it relatively
        outcomes = {"loaded": 0, "refused": 0}

        @settings(FAST, max_examples=250)
        @given(st.data())
        def check(data: st.DataObject) -> None:
            path.write_text(tomli_w.dumps(damaged(data, trees[data.draw(st.sampled_from(sorted(trees)))])))
            outcomes["refused" if check_file(path) else "loaded"] += 1  # Crash if neither cleanly

        check()
    assert outcomes["loaded"] > 0 and outcomes["refused"] > 0


@pytest.mark.parametrize(
    "section,key,value,line",
    [
        ("swarm", "start_center", [1e308, 3.0], "swarm.start_center.0: Input should be less than or equal to 1000000"),
        ("swarm", "seed", -1, "swarm.seed: Input should be greater than or equal to 0"),
        ("mission", "goal_line", math.inf, "mission.goal_line: Input should be a finite number"),
        ("formation", "spacing", math.nan, "formation.spacing: Input should be a finite number"),
    ],
)
def test_scenario_values_the_fuzz_found_crashing_are_refused(
    tmp_path: Path, section: str, key: str, value: object, line: str
) -> None:
    """These loaded and then crashed (an infeasible slot assignment, numpy's seed) or reached the flight as NaN."""
    tree = SCENARIOS["thesis-passage-1.toml"]
    path = tmp_path / "s.toml"
    path.write_text(tomli_w.dumps({**tree, section: {**tree[section], key: value}}))
    with pytest.raises(UserError) as err:
        load_scenario(path)
    assert str(err.value).startswith(f"{path}: {line} (got ")


def test_a_saved_unit_direction_loads_unchanged(tmp_path: Path) -> None:
    """Found by the fuzz: check-config printed a direction that loaded back one digit different."""
    tree = SCENARIOS["thesis-passage-1.toml"]
    path = tmp_path / "s.toml"
    diagonal = (0.7071067811865475, 0.7071067811865475)
    path.write_text(tomli_w.dumps({**tree, "mission": {**tree["mission"], "direction": list(diagonal)}}))
    assert load_scenario(path).mission.direction == diagonal


@pytest.mark.timeout(120)
def test_fuzz_command_prints_a_row_per_target() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge.bench.fuzz", "--cases", "100", "--port", str(PORT + 2)],
        capture_output=True,
        text=True,
        timeout=110,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = {ln.split()[0]: ln.split()[1:] for ln in proc.stdout.splitlines()[2:]}
    assert sorted(rows) == ["bus", "config", "mavlink", "scenario"]
    for cases, accepted, rejected, crashes, *_ in rows.values():
        assert (cases, crashes) == ("100", "0") and int(accepted) + int(rejected) == 100
