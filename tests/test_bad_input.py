"""A user's mistake gets one line naming the key and the fix, exit code 2, no traceback."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest
import tomli_w

from companion.scenario import DEFAULT_SCENARIO, load_scenario
from sim_bridge.sil.launcher import SilOptions, companion_config

GOOD_SCENARIO = DEFAULT_SCENARIO.read_text()


def run(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=60)


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


SCENARIO_MISTAKES = [
    # (what is wrong, how the file is changed, words the error must contain)
    ("missing key", lambda s: s.replace("goal_line = 22.0\n", ""), ["mission.goal_line", "missing"]),
    ("wrong type", lambda s: s.replace("speed = 1.0", 'speed = "fast"'), ["mission.speed"]),
    ("out of range", lambda s: s.replace("speed = 1.0", "speed = -1.0"), ["mission.speed", "greater than 0"]),
    ("unknown key", lambda s: s.replace("speed = 1.0", "sped = 1.0"), ["mission.sped", "unknown key"]),
    (
        "zero direction",
        lambda s: s.replace("direction = [1.0, 0.0]", "direction = [0.0, 0.0]"),
        ["mission.direction", "non-zero"],
    ),
    ("bad shape", lambda s: s.replace('shape = "pentagon"', 'shape = "circle"'), ["formation.shape"]),
    (
        "short polygon",
        lambda s: s.replace(
            "polygon = [[-8, -2], [0, -2], [0, 1], [5, 2.5], [15, 2.5], [20, -2]]", "polygon = [[0, 0], [1, 1]]"
        ),
        ["obstacles.0.polygon", "at least 3"],
    ),
    ("custom without offsets", lambda s: s.replace('shape = "pentagon"', 'shape = "custom"'), ["offsets"]),
    (
        "slots for 3 of 5 drones",
        lambda s: s.replace('shape = "pentagon"', 'shape = "pentagon"\nslots = [0, 1, 2]'),
        ["formation.slots: 3 entries for swarm.drones = 5"],
    ),
    (
        "unknown slot assignment",
        lambda s: s.replace("[swarm]", '[swarm]\nslot_assignment = "random"'),
        ["swarm.slot_assignment", "'nearest' or 'by_id'"],
    ),
    (
        "unknown positioning grade",
        lambda s: s.replace('grade = "rtk"', 'grade = "gnss"'),
        ["positioning.grade", "'rtk', 'gps', 'gps-stock' or 'ideal'"],
    ),
    ("not TOML", lambda s: s.replace("[mission]", "[mission"), ["not valid TOML"]),
]


@pytest.mark.parametrize("what,change,needles", SCENARIO_MISTAKES, ids=[m[0] for m in SCENARIO_MISTAKES])
def test_bad_scenario_one_line(tmp_path: Path, what: str, change, needles: list[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(change(GOOD_SCENARIO))
    assert bad.read_text() != GOOD_SCENARIO, "the mistake was not applied"
    assert_one_line_error(
        run("sim_bridge.sil.cli", "run", str(bad), "--out", str(tmp_path / "out")), str(bad), *needles
    )


def test_unknown_scenario_name_lists_bundled(tmp_path: Path) -> None:
    proc = run("sim_bridge.sil.cli", "run", "no-such-world", "--out", str(tmp_path / "out"))
    assert_one_line_error(proc, "no-such-world", "thesis-passage-1")


def test_sil_flag_mistakes(tmp_path: Path) -> None:
    assert_one_line_error(
        run("sim_bridge.sil.cli", "run", "--controller", "magic", "--out", str(tmp_path)), "--controller", "erc"
    )
    assert_one_line_error(run("sim_bridge.sil.cli", "run", "--drones", "0", "--out", str(tmp_path)), "--drones")
    assert_one_line_error(
        run("sim_bridge.sil.cli", "run", "--positioning", "gnss", "--out", str(tmp_path)), "--positioning", "gps-stock"
    )
    short = tmp_path / "key.hex"
    short.write_text("abcd")
    assert_one_line_error(
        run("sim_bridge.sil.cli", "run", "--signing-key", str(short), "--out", str(tmp_path)), "--signing-key", "64 hex"
    )
    short.write_text("ab" * 32)
    signed_faults = run(
        "sim_bridge.sil.cli", "run", "--signing-key", str(short), "--fault", "kill@5+2:drone=1", "--out", str(tmp_path)
    )
    assert_one_line_error(signed_faults, "--signing-key", "does not sign")


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "kind,flag", [(socket.SOCK_DGRAM, "--mavlink-base-port"), (socket.SOCK_STREAM, "--zenoh-base-port")]
)
def test_sil_port_in_use(tmp_path: Path, kind: int, flag: str) -> None:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        if kind == socket.SOCK_STREAM:
            s.listen()
        port = s.getsockname()[1]
        proc = run("sim_bridge.sil.cli", "run", flag, str(port), "--out", str(tmp_path))
    assert_one_line_error(proc, str(port), flag)


def _good_config(tmp_path: Path) -> dict:
    opt = SilOptions(
        scenario=load_scenario(DEFAULT_SCENARIO), scenario_path=DEFAULT_SCENARIO, controller="erc", out=tmp_path
    )
    return companion_config(opt, 0)


def _without(d: dict, section: str, key: str) -> dict:
    d[section].pop(key)
    return d


CONFIG_MISTAKES = [
    ("missing section", lambda d: {k: v for k, v in d.items() if k != "origin"}, ["origin", "missing"]),
    ("missing key", lambda d: _without(d, "swarm", "size"), ["swarm.size", "missing"]),
    ("wrong type", lambda d: {**d, "drone_id": "one"}, ["drone_id"]),
    ("unknown key", lambda d: {**d, "zenoh": {**d["zenoh"], "lisen": []}}, ["zenoh.lisen", "unknown key"]),
    ("latitude out of range", lambda d: {**d, "origin": {**d["origin"], "lat_deg": 123.0}}, ["origin.lat_deg"]),
    ("no slot for drone", lambda d: {**d, "drone_id": 9}, ["drone_id 9", "size 5"]),
    ("unknown controller", lambda d: {**d, "controller": {"name": "magic"}}, ["controller", "magic", "erc"]),
    ("rate too high", lambda d: {**d, "controller": {"name": "erc", "rate_hz": 1000.0}}, ["controller.rate_hz"]),
    ("bad at_goal", lambda d: {**d, "flight": {"at_goal": "crash"}}, ["flight.at_goal"]),
]


@pytest.mark.parametrize("what,change,needles", CONFIG_MISTAKES, ids=[m[0] for m in CONFIG_MISTAKES])
def test_bad_companion_config_one_line(tmp_path: Path, what: str, change, needles: list[str]) -> None:
    bad = tmp_path / "drone.toml"
    bad.write_text(tomli_w.dumps(change(_good_config(tmp_path))))
    assert_one_line_error(run("companion.daemon.main", "--config", str(bad), "--duration", "1"), str(bad), *needles)


def test_missing_config_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    assert_one_line_error(run("companion.daemon.main", "--config", str(missing)), str(missing), "not found")
