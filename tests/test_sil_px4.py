"""`swarm-sil run --sitl px4` flies real PX4 v1.16.0 SITL (SIH) from ../shared/px4-sih: a short 3-drone flight
scored on SIH's ground truth, a PX4 that dies mid-flight, a vehicle clock at half speed, and bad input.

The tarball is unpacked once per session ($PX4_SIH_DIR, default <repo>/../shared/px4-sih). Where it cannot
be used the tests fail with the reason: conformance to real PX4 is not optional. PX4's shell socket
/tmp/px4-sock-<instance> is shared across network namespaces; these tests use instances 0..2 only.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest

from companion.errors import UserError
from companion.frames import GeoOrigin
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.scoring.truth import read_truth
from sim_bridge.sil import cli
from sim_bridge.sil.px4_sitl import homes

REPO = Path(__file__).resolve().parent.parent
SHORT = SCENARIO_DIR / "px4-short.toml"


@pytest.fixture(scope="session")
def px4_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    shared = Path(os.environ.get("PX4_SIH_DIR", REPO.parent / "shared" / "px4-sih"))
    tarballs = sorted(shared.glob("px4-sih-*.tar.xz"))
    if not tarballs:
        pytest.fail(f"no PX4 SIH tarball (px4-sih-*.tar.xz) in {shared}: set $PX4_SIH_DIR to its directory")
    dest = tmp_path_factory.mktemp("px4")
    with tarfile.open(tarballs[-1]) as tar:
        tar.extractall(dest, filter="tar")
    found = sorted(dest.glob("*/bin/px4"))
    if not found:
        pytest.fail(f"{tarballs[-1]} holds no */bin/px4")
    root = found[0].parent.parent
    probe = subprocess.run([str(root / "bin" / "px4"), "-h"], capture_output=True, text=True, timeout=30)
    if "Usage" not in probe.stdout + probe.stderr:
        pytest.fail(f"{root}/bin/px4 does not run on this machine: {(probe.stdout + probe.stderr)[-300:]}")
    return root


def sil(*args: str, out: Path, env: dict | None = None, timeout: float = 200) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim_bridge.sil.cli", "run", *args, "--out", str(out)],
        capture_output=True, text=True, timeout=timeout, env=env,
    )  # fmt: skip


def ticks(out: Path, i: int) -> list[dict]:
    path = out / "logs" / f"drone-{i}-flight.jsonl"
    return [r for r in map(json.loads, path.read_text().splitlines()) if r.get("kind") == "tick"]


def leftovers(out: Path, px4: Path) -> list[str]:
    """Processes still running from this run: any with the run dir or the PX4 binary on its command line,
    or working in the run dir."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            cwd = os.readlink(proc / "cwd")
        except OSError:
            continue
        if str(out) in cmd or str(px4) in cmd or cwd.startswith(str(out)):
            found.append(f"{proc.name}: {cmd}")
    return found


@pytest.mark.timeout(240)
def test_three_drones_fly_real_px4_scored_on_its_ground_truth(tmp_path: Path, px4_dir: Path) -> None:
    out = tmp_path / "run"
    proc = sil("px4-short", "--sitl", "px4", "--sitl-dir", str(px4_dir), out=out)
    assert (out / "metrics.json").exists(), proc.stdout + proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}"
    # the launcher says which parameters PX4 flew
    assert "EKF2_GYR_NOISE 0.18, EKF2_ACC_NOISE 2.0" in proc.stdout
    assert m["autopilot"] == "px4-sitl" and "EKF2_GYR_NOISE 0.18" in m["px4_ekf2"]
    assert m["success"] is True and m["collisions"] == 0 and m["outcome"] == "all drones past the goal line"
    # by PX4's ground truth: nobody within r of a wall, no pair closer than 2r
    sc = load_scenario(SHORT)
    assert m["min_obstacle_clearance_m"] > 0.0 and m["min_separation_m"] >= 2 * sc.vehicle.radius
    # PX4's real-time factor, from its own clock, per drone
    rtf = m["px4"]["real_time_factor"]["mission"]
    assert len(rtf) == 3 and all(0.3 < r < 1.5 for r in rtf), rtf
    assert 0.3 < m["px4_real_time_factor"] < 1.5
    # the truth is SIH's: each drone starts where its PX4 home was put (float32 lat/lon: within 0.3 m)
    track = read_truth(out / "truth.csv", 3)
    o = sc.origin
    asked = np.array([GeoOrigin(o.lat_deg, o.lon_deg, o.alt_m).to_enu(*h)[:2] for h in homes(sc)])
    assert np.allclose(track.position[0, :, :2], asked, atol=0.3), (track.position[0], asked)
    assert all(d < 0.3 for d in m["px4"]["homes"]["offset_m"]), m["px4"]["homes"]
    assert (track.mode == "offboard").any(axis=0).all() and track.armed.any(axis=0).all()
    # no PX4 failed over: its interval-scheduled work stalled at arming in 1 instance of 6 without the workaround
    for i in range(3):
        log = (out / "px4" / str(i) / "out.log").read_text(errors="replace")
        assert "Failsafe activated" not in log and "No valid data from" not in log, (i, log[-2000:])
    assert m["px4"]["boot_workaround"] == ["gyro_calibration stop"]
    # the walls reached the companions as virtual obstacles (SIH has no range sensor)
    cfg = (out / "configs" / "drone-0.toml").read_text()
    assert "autopilot = false" in cfg and "obstacles.toml" in cfg and 'clock = "vehicle"' in cfg
    # ... and count on SIH's real position error, not the 0.21 m its receiver's claim makes PX4 report
    assert "position_sigma_m = 0.057" in cfg and m["position_sigma_assumed_m"] == 0.057
    assert "position sigma of 0.057 m" in proc.stdout
    # the companions ticked on PX4's clock: 0.1 s of vehicle time per tick, whatever the wall clock did
    for i in range(3):
        vt = [t["vehicle_time"] for t in ticks(out, i) if t.get("vehicle_time") is not None]
        assert len(vt) > 100 and abs(float(np.median(np.diff(vt))) - 0.1) < 0.011, i
    assert leftovers(out, px4_dir) == []


@pytest.mark.timeout(120)
def test_a_px4_that_dies_is_reported_and_everything_is_stopped(tmp_path: Path, px4_dir: Path) -> None:
    out = tmp_path / "run"
    run = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.sil.cli", "run", "px4-short", "--sitl", "px4", "--sitl-dir", str(px4_dir),
         "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        log = out / "px4" / "1" / "out.log"
        end = time.monotonic() + 60
        while not (log.exists() and b"Ready for takeoff!" in log.read_bytes()):
            assert time.monotonic() < end and run.poll() is None, "PX4 of drone 1 never got ready"
            time.sleep(0.2)
        pid = next(
            int(p.name)
            for p in Path("/proc").iterdir()
            if p.name.isdigit() and _cwd(p) == str(out / "px4" / "1") and b"px4" in (p / "comm").read_bytes()
        )
        time.sleep(3.0)  # into the companions' start
        os.kill(pid, signal.SIGKILL)
        stdout, stderr = run.communicate(timeout=90)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 1, stdout + stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["success"] is False
    assert "px4-1 (drone 1's PX4 SITL) exited with code -9" in m["outcome"] and str(log) in m["outcome"]
    assert "px4-1 (drone 1's PX4 SITL) exited with code -9" in stdout
    assert leftovers(out, px4_dir) == []


def _cwd(proc: Path) -> str:
    try:
        return os.readlink(proc / "cwd")
    except OSError:
        return ""


@pytest.mark.timeout(120)
def test_a_vehicle_at_half_speed_gives_the_controller_its_dt_of_vehicle_time(tmp_path: Path, px4_dir: Path) -> None:
    """PX4 at PX4_SIM_SPEED_FACTOR 0.5: the companion ticks every 0.1 s of PX4's time, 0.2 s of the wall's."""
    out = tmp_path / "run"
    env = {**os.environ, "PX4_SIM_SPEED_FACTOR": "0.5"}
    # 10 s of the wall's: some 50 ticks at 0.2 s, after a boot that takes longer on a busy machine
    sil("px4-short", "--drones", "1", "--timeout", "10", "--sitl", "px4", "--sitl-dir", str(px4_dir), out=out, env=env)
    timed = [t for t in ticks(out, 0) if t.get("vehicle_time") is not None]
    assert len(timed) > 30
    vehicle = np.diff([t["vehicle_time"] for t in timed])
    wall = np.diff([t["t"] for t in timed])
    assert abs(float(np.median(vehicle)) - 0.1) < 0.011
    assert float(np.median(wall)) > 0.17  # the wall clock alone would give 0.1
    assert leftovers(out, px4_dir) == []


def _error(argv: list[str]) -> str:
    with pytest.raises(UserError) as err:
        cli._main(["run", "px4-short", "--out", "/nonexistent/never-written", *argv])
    return str(err.value)


def test_bad_px4_input_names_the_flag_and_the_fix(tmp_path: Path, px4_dir: Path, monkeypatch) -> None:
    monkeypatch.delenv("PX4_SITL_DIR", raising=False)
    assert "$PX4_SITL_DIR is unset" in _error(["--sitl", "px4"])
    assert "--sitl-dir" in (e := _error(["--sitl", "px4", "--sitl-dir", str(tmp_path / "nope")])) and "no such" in e
    tarball = tmp_path / "px4-sih-v1.16.0-linux-x86_64.tar.xz"
    tarball.write_bytes(b"")
    assert "unpack it first" in _error(["--sitl", "px4", "--sitl-dir", str(tarball)])
    # the directory the tarball was unpacked into, not the build inside it
    assert f"did you mean {px4_dir}" in _error(["--sitl", "px4", "--sitl-dir", str(px4_dir.parent)])
    broken = tmp_path / "broken"
    (broken / "bin").mkdir(parents=True)
    (broken / "bin" / "px4").symlink_to(px4_dir / "bin" / "px4")
    assert "etc/init.d-posix/rcS is missing" in _error(["--sitl", "px4", "--sitl-dir", str(broken)])
    monkeypatch.setenv("PX4_SITL_DIR", str(px4_dir))
    for spec, words in (("EKF2_GYR_NOISE", "NAME=VALUE"), ("NO_SUCH_PARAM=1", "no parameter NO_SUCH_PARAM"),
                        ("MPC_XY_VEL_P_ACC=fast", "finite number"), ("COM_RC_IN_MODE=1.5", "integer")):  # fmt: skip
        assert spec in (e := _error(["--sitl", "px4", "--sitl-param", spec])) and words in e, e
    assert "--mavlink-base-port" in _error(["--sitl", "px4", "--mavlink-base-port", "20540"])
    assert "only with --sitl px4" in _error(["--px4-defaults"])
    assert "--fault" in _error(["--sitl", "px4", "--fault", "gps@5:drone=1"])


def test_a_px4_that_cannot_start_is_one_line_and_exit_2(tmp_path: Path, px4_dir: Path) -> None:
    """A build whose bin/px4 exits at once (wrong platform, missing library): one line, exit 2, nothing left."""
    fake = tmp_path / "fake"
    (fake / "bin").mkdir(parents=True)
    (fake / "etc").symlink_to(px4_dir / "etc")
    (fake / "bin" / "px4").write_text("#!/bin/sh\necho 'px4: cannot execute: required file not found' >&2\nexit 126\n")
    (fake / "bin" / "px4").chmod(0o755)
    out = tmp_path / "run"
    proc = sil("px4-short", "--sitl", "px4", "--sitl-dir", str(fake), out=out, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--sitl-dir" in lines[0] and "exited with code 126" in lines[0], proc.stderr
    assert "required file not found" in lines[0]
    assert leftovers(out, fake) == []
