"""`swarm-ctl` drives a 3-drone SIL: real simulator, three companion processes, the CLI as its own process.

The drones start without autostart, so nothing flies until `swarm-ctl start`; every
command is acknowledged by every drone, and the vehicles do what was asked (status and
the autopilot's mode show it). A goal the drones' safety limits forbid is refused by
each drone with the reason; a malformed one never leaves the operator's machine.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.operator.client import SwarmControl
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.sil.launcher import SilOptions, companion_config
from tests.procs import start_companion, start_sim, stop

BASE, ZENOH = 15540, 15447  # below the ephemeral range (32768..)
N = 3
SWARM = "ctl-test"


def ctl(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "companion.operator.cli", *args, "--swarm", SWARM, "--connect",
           f"tcp/127.0.0.1:{ZENOH}"]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def wait_phases(c: SwarmControl, want: set[str], timeout: float) -> dict:
    statuses = c.wait_for(lambda s: len(s) == N and all(x.phase in want for x in s.values()), timeout)
    assert len(statuses) == N and all(s.phase in want for s in statuses.values()), {
        i: (s.phase, s.mode) for i, s in statuses.items()
    }
    return statuses


@pytest.mark.timeout(150)
def test_swarm_ctl_starts_holds_and_lands_a_three_drone_sil(tmp_path: Path) -> None:
    scenario = SCENARIO_DIR / "open-field.toml"
    base = load_scenario(scenario)
    sc = base.model_copy(update={"swarm": base.swarm.model_copy(update={"drones": N})})
    opt = SilOptions(sc, scenario, "erc", tmp_path, mavlink_base_port=BASE, zenoh_base_port=ZENOH, swarm_id=SWARM)
    sim = start_sim(scenario, N, BASE)
    companions = []
    try:
        for i in range(N):
            cfg = companion_config(opt, i)
            cfg["flight"]["autostart"] = False
            cfg["mission"]["goal_line"] = 80.0  # far: the flight ends by command
            companions.append(start_companion(cfg, tmp_path / f"drone-{i}.toml"))
        with SwarmControl(SWARM, [f"tcp/127.0.0.1:{ZENOH + i}" for i in range(N)]) as c:
            wait_phases(c, {"wait_start"}, 40.0)
            time.sleep(2.0)
            assert all(s.phase == "wait_start" and not s.armed for s in c.status().values()), "flew without a start"

            status = ctl("status", "--once")
            assert status.returncode == 0, status.stderr
            assert "wait_start" in status.stdout and f"{N}/{N} drone(s)" in status.stdout

            started = ctl("start")
            assert started.returncode == 0, started.stdout + started.stderr
            assert f"start: {N}/{N} accepted" in started.stdout
            flying = wait_phases(c, {"mission"}, 40.0)
            assert all(s.armed and s.mode == "offboard" for s in flying.values())

            # a goal outside the drones' safety band: each drone refuses it and says why
            low = ctl("goal", "--altitude", "0.8")
            assert low.returncode == 1 and f"goal: 0/{N} accepted" in low.stdout, low.stdout
            assert "safety" in low.stdout
            bad = ctl("goal", "--altitude", "500")
            assert bad.returncode == 2 and "altitude" in bad.stderr and "Traceback" not in bad.stderr

            slower = ctl("goal", "--speed", "0.8", "--goal-line", "90")
            assert slower.returncode == 0 and f"goal: {N}/{N} accepted" in slower.stdout, slower.stdout
            assert all(s.mission["speed"] == 0.8 and s.mission["goal_line"] == 90.0 for s in c.status().values())

            reshaped = ctl("formation", "--shape", "line", "--spacing", "1.5")
            assert reshaped.returncode == 0, reshaped.stdout
            assert all(s.formation["shape"] == "line" for s in c.status().values())

            held = ctl("hold")
            assert held.returncode == 0 and f"hold: {N}/{N} accepted" in held.stdout, held.stdout
            holding = wait_phases(c, {"holding"}, 10.0)
            time.sleep(1.5)
            holding = c.status()
            assert all(s.mode == "hold" for s in holding.values()), {i: s.mode for i, s in holding.items()}

            landed = ctl("land")
            assert landed.returncode == 0 and f"land: {N}/{N} accepted" in landed.stdout, landed.stdout
            down = wait_phases(c, {"wait_start"}, 40.0)
            assert all(not s.armed and s.position[2] < 0.3 for s in down.values())
            assert all(s.control["commands"] == 6 for s in down.values()), [s.control for s in down.values()]
    finally:
        stop(*companions)
        stop(sim)
    assert all(p.returncode == 0 for p in companions), [p.stderr.read() for p in companions if p.stderr]


@pytest.mark.parametrize(
    ("args", "code", "needle"),
    [
        (["status", "--connect", "tcp/127.0.0.1:notaport"], 2, "not a Zenoh locator"),
        (["start", "--swarm", "a/b"], 2, "swarm"),
        (["start", "--drones", "x,1"], 2, "drone ids"),
        (["formation", "--spacing", "-2"], 2, "spacing"),
        (["hold", "--tls-cert", "c.pem"], 2, "--tls-ca"),
        (["status", "--connect", "tcp/127.0.0.1:9", "--timeout", "0.5"], 1, "no drone of swarm 'sil' via"),
    ],
)
def test_swarm_ctl_mistakes_get_one_line(args: list[str], code: int, needle: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "companion.operator.cli", *args], capture_output=True, text=True)
    assert proc.returncode == code, proc.stdout + proc.stderr
    last = proc.stderr.strip().splitlines()[-1]  # argparse's mistakes come after its usage lines
    assert needle in last and "Traceback" not in proc.stderr
