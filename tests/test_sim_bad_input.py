"""A user's mistake given to swarm-sim: one line on stderr naming the problem, exit code 2, no traceback."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

BASE = 27540
GOOD_MISSION = 'name = "x"\n[mission]\ndirection = [1.0, 0.0]\nspeed = 1.0\naltitude = 3.0\ngoal_line = 20.0\n'


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim_bridge.sim.main", *args], capture_output=True, text=True, timeout=30
    )


def _one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("text", "needles"),
    [
        (GOOD_MISSION.replace("speed = 1.0\n", ""), ("mission.speed", "missing")),
        (GOOD_MISSION.replace("speed = 1.0", 'speed = "fast"'), ("mission.speed", "fast")),
        (GOOD_MISSION.replace("speed = 1.0", "sped = 1.0"), ("mission.sped", "unknown key")),
        (GOOD_MISSION + "[swarm]\ndrones = 2\nstart_positions = [[0.0, 0.0]]\n", ("start_positions",)),
        ("name = [unclosed", ("not valid TOML",)),
    ],
    ids=["missing-key", "wrong-type", "unknown-key", "inconsistent", "not-toml"],
)
def test_bad_scenario(tmp_path, text, needles):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    _one_line_error(_run("--scenario", str(path), "--base-port", str(BASE), "--duration", "1"), str(path), *needles)


@pytest.mark.timeout(30)
def test_missing_scenario_file(tmp_path):
    _one_line_error(_run("--scenario", str(tmp_path / "nope.toml")), "nope.toml", "not found")


@pytest.mark.timeout(30)
def test_port_in_use():
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", BASE + 40 + 1))  # vehicle 2's port
    try:
        line = _one_line_error(
            _run("--vehicles", "3", "--base-port", str(BASE), "--duration", "1"),
            str(BASE + 41),
            "in use",
            "--base-port",
        )
    finally:
        blocker.close()
    assert "vehicle 2" in line


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--vehicles", "0"), "--vehicles"),
        (("--vehicles", "two"), "--vehicles"),
        (("--base-port", "80"), "--base-port"),
        (("--bogus",), "--bogus"),
        (("--vehicles", "2", "--cut-link", "2:1:3"), "--cut-link 2:1:3"),
        (("--cut-link", "0:5"), "I:START:DURATION"),
        (("--cut-link", "0:-1:3"), "START >= 0"),
        (("--cut-link", "0:1:0", "--cut-link", "0:1:1"), "DURATION > 0"),
        (("--gcs-port", "80"), "--gcs-port 80"),
        (("--positioning", "gnss"), "--positioning"),
        (("--signing-key", "/nonexistent/mavlink.key"), "--signing-key: cannot read /nonexistent/mavlink.key"),
    ],
    ids=[
        "zero-vehicles",
        "not-a-number",
        "low-port",
        "unknown-flag",
        "cut-index",
        "cut-form",
        "cut-start",
        "cut-zero",
        "gcs-port",
        "positioning",
        "signing-key",
    ],
)
def test_bad_flags(args, needle):
    _one_line_error(_run(*args, "--duration", "1"), needle)
