"""Real PX4 SITL for `swarm-sil run --sitl px4`: N instances of PX4's own firmware with its SIH quadrotor.

Instance i is drone i: its own working directory (parameters, dataman, logs), PX4's
standard ports for instance i (it sends the companion's link to UDP 14540+i, SIH's
ground truth to 19410+i), its home at drone i's scenario start converted with the
scenario's geodetic origin. SIH's simulated IMU is far noisier than EKF2's noise model,
which makes PX4's estimate wander by decimetres (../shared/px4-sih/README.md); the
launcher therefore flies EKF2_GYR_NOISE 0.18 and EKF2_ACC_NOISE 2.0 unless told to fly
stock parameters. Parameters reach PX4 through the airframe's `.post` file in a copy of
`etc/` (rcS sources it at boot, before anything arms), so the build stays untouched.

The truth does not come from the companions' view: `sim_bridge.sil.px4_truth` records
what SIH reports as ground truth, in the truth.csv every scoring step reads.
"""

from __future__ import annotations

import json
import lzma
import math
import os
import re
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.errors import UserError
from companion.frames import GeoOrigin
from companion.link.px4 import OFFBOARD_PORT_BASE
from companion.scenario import Scenario
from sim_bridge.sil.processes import ProcessGroup
from sim_bridge.sim.estimate import WORSE_AXIS

ENV_DIR = "PX4_SITL_DIR"
MODEL = "sihsim_quadx"
AIRFRAME = Path("init.d-posix") / "airframes" / "10040_sihsim_quadx"
# SIH's IMU noise against EKF2's model: measured on PX4 v1.16.0 SIH, p95 position error 0.44-0.60 m stock,
# 0.12-0.13 m with these (../shared/px4-sih/README.md); an artefact of the simulation, not of PX4
PX4_ESTIMATE = "PX4's own EKF2 estimate"  # what a PX4 SITL flight flies, whatever the scenario's grade says
SIH_EKF2 = {"EKF2_GYR_NOISE": "0.18", "EKF2_ACC_NOISE": "2.0"}
# PX4 v1.16.0 SITL bug, measured here: at arming, in about 1 instance of 6 (10 of 60, 3 at a time, arming only),
# every interval-scheduled work item stops for good (baro, mag, GPS and battery simulation, load_mon) while
# the callback-driven ones fly on, and some seconds later PX4 fails over to a blind land. With its online gyro
# calibration (which only runs disarmed and at rest) stopped at boot: 0 of 57. SIH's gyro needs no calibration.
SITL_STALL_WORKAROUND = ("gyro_calibration stop",)
READY_LINE = b"Ready for takeoff!"
READY_TIMEOUT_S = 60.0  # N instances booting at once on 2 cores; one alone takes about 3 s
TRUTH_PORT_BASE = 19410  # SIH sends HIL_STATE_QUATERNION of instance i to UDP 19410+i
_PARAM_NAME = re.compile(r"[A-Z][A-Z0-9_]{0,15}")
_BUILD_FIX = "give a PX4 build directory (PX4-Autopilot/build/px4_sitl_default after `make px4_sitl_default`, or the unpacked px4-sih tarball)"


@dataclass(frozen=True)
class Px4Setup:
    """Which PX4 to fly and with which parameters (NAME -> value as PX4's `param set` takes it)."""

    root: Path
    params: Mapping[str, str] = field(default_factory=dict)
    stock: bool = False  # --px4-defaults: no EKF2 override

    @property
    def binary(self) -> Path:
        return self.root / "bin" / "px4"

    @property
    def etc(self) -> Path:
        return self.root / "etc"

    @property
    def assumed_sigma(self) -> float:
        """The position sigma the companions count on (`[safety] position_sigma_m`): the error SIH's estimate
        really has along its worse axis, not what PX4 reports (0.21 m from its GPS' inflated claim with the EKF2
        settings; stock 0.205 m, under the 0.24 m along the worse axis; sim_bridge.sim.estimate)."""
        return WORSE_AXIS["gps-stock" if self.stock else "gps"].sigma_p

    def ekf2(self) -> str:
        """What the EKF2 noise parameters were, for people."""
        set_ = {k: v for k, v in self.params.items() if k.startswith("EKF2_")}
        return "stock (--px4-defaults)" if not set_ else ", ".join(f"{k} {v}" for k, v in sorted(set_.items()))


def find_build(given: Path | None, env: Mapping[str, str] = os.environ) -> Path:
    """The PX4 build directory of --sitl-dir (or $PX4_SITL_DIR), checked; UserError naming the flag and the fix."""
    if given is None:
        if not env.get(ENV_DIR):
            raise UserError(f"--sitl px4: no --sitl-dir given and ${ENV_DIR} is unset; {_BUILD_FIX}")
        given, flag = Path(env[ENV_DIR]), f"${ENV_DIR}"
    else:
        flag = "--sitl-dir"
    root = given.expanduser().resolve()
    if root.is_file() and root.name.endswith((".tar.xz", ".tar")):
        raise UserError(
            f"{flag} {given}: is the tarball itself; unpack it first (`tar -xJf {given}` or"
            f" `python3 -m tarfile -e {given} DIR`) and give the unpacked px4-sih-* directory"
        )
    if not root.is_dir():
        raise UserError(f"{flag} {given}: no such directory; {_BUILD_FIX}")
    binary = root / "bin" / "px4"
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        inner = sorted(p.parent.parent for p in root.glob("*/bin/px4"))
        hint = f"; did you mean {inner[0]}?" if inner else f"; {_BUILD_FIX}"
        raise UserError(f"{flag} {given}: no executable bin/px4 in it{hint}")
    for needed in (Path("init.d-posix") / "rcS", AIRFRAME):
        if not (root / "etc" / needed).is_file():
            raise UserError(
                f"{flag} {given}: etc/{needed} is missing (a broken or partial build, or one without SIH);"
                " rebuild with `make px4_sitl_default`"
            )
    return root


def _metadata(root: Path) -> dict[str, dict] | None:
    """PX4's parameter metadata of this build (etc/extras/parameters.json.xz), by name; None if it has none."""
    path = root / "etc" / "extras" / "parameters.json.xz"
    try:
        return {p["name"]: p for p in json.loads(lzma.decompress(path.read_bytes()))["parameters"]}
    except (OSError, ValueError, KeyError, lzma.LZMAError):
        return None


def parse_params(specs: Sequence[str], root: Path, stock: bool) -> dict[str, str]:
    """--sitl-param NAME=VALUE (repeatable) over the launcher's EKF2 settings (none with `stock`), checked
    against the build's parameter metadata where it has one (names, integer types; not PX4's advisory ranges,
    which the EKF2 settings exceed on purpose)."""
    known = _metadata(root)
    params = {} if stock else dict(SIH_EKF2)
    for spec in specs:
        name, sep, value = spec.partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not _PARAM_NAME.fullmatch(name):
            raise UserError(
                f"--sitl-param {spec!r}: give NAME=VALUE with a PX4 parameter name, e.g. MPC_XY_VEL_P_ACC=1.8"
            )
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            raise UserError(f"--sitl-param {spec!r}: the value must be a finite number, e.g. {name}=1.5")
        if known is not None:
            meta = known.get(name)
            if meta is None:
                raise UserError(f"--sitl-param {spec!r}: this PX4 build has no parameter {name}; check the name")
            if meta.get("type") == "Int32" and not number.is_integer():
                raise UserError(f"--sitl-param {spec!r}: {name} is an integer parameter; give a whole number")
        params[name] = value
    return params


def prepare_etc(setup: Px4Setup, out: Path) -> Path:
    """The etc/ PX4 boots from: a copy of the build's whose SIH airframe `.post` sets the parameters and stops
    what SITL_STALL_WORKAROUND names."""
    etc = out / "px4" / "etc"
    if etc.exists():
        shutil.rmtree(etc)
    shutil.copytree(setup.etc, etc, symlinks=True)
    post = etc / f"{AIRFRAME}.post"
    before = post.read_text() if post.exists() else ""
    params = "".join(f"param set {k} {v}\n" for k, v in setup.params.items())
    post.write_text(before + params + "".join(f"{line}\n" for line in SITL_STALL_WORKAROUND))
    return etc


def homes(scenario: Scenario) -> list[tuple[float, float, float]]:
    """PX4 home (lat, lon, alt AMSL) of instance i: drone i's scenario start, on the ground of the origin."""
    o = scenario.origin
    origin = GeoOrigin(o.lat_deg, o.lon_deg, o.alt_m)
    return [origin.to_geodetic(np.array([float(p[0]), float(p[1]), 0.0])) for p in scenario.start_positions()]


def home_report(scenario: Scenario, first: np.ndarray | None) -> dict:
    """Where each drone's home was asked for and where PX4 put it (its first truth sample; float32 lat/lon)."""
    asked = scenario.start_positions()
    report: dict = {"asked_enu": np.round(asked, 3).tolist()}
    if first is not None:
        report["reported_enu"] = np.round(first[:, :2], 3).tolist()
        report["offset_m"] = np.round(np.linalg.norm(first[:, :2] - asked, axis=1), 3).tolist()
    return report


def check_ports(mavlink_base_port: int) -> None:
    if mavlink_base_port != OFFBOARD_PORT_BASE:
        raise UserError(
            f"--mavlink-base-port {mavlink_base_port}: PX4 SITL instance i sends to UDP {OFFBOARD_PORT_BASE}+i;"
            f" fly --sitl px4 with the default {OFFBOARD_PORT_BASE} (run concurrent SILs in their own network namespaces)"
        )


def start_instances(setup: Px4Setup, scenario: Scenario, out: Path, procs: ProcessGroup, nice: int = 0) -> dict:
    """Start one PX4 per drone (at `nice`, as the launcher runs swarm-sim: each stands in for an autopilot on its
    own board) and wait until each says it is ready for takeoff; UserError if one cannot."""
    etc = prepare_etc(setup, out)
    logs = []
    asked = homes(scenario)
    for i, (lat, lon, alt) in enumerate(asked):
        wd = out / "px4" / str(i)
        if wd.exists():
            shutil.rmtree(wd)
        wd.mkdir(parents=True)
        env = {**os.environ, "PX4_SIM_MODEL": MODEL, "PX4_HOME_LAT": f"{lat:.9f}", "PX4_HOME_LON": f"{lon:.9f}",
               "PX4_HOME_ALT": f"{alt:.3f}"}  # fmt: skip
        logs.append(wd / "out.log")
        procs.start_program(
            px4_name(i), [str(setup.binary), "-i", str(i), "-d", str(etc)], logs[-1], nice=nice, cwd=wd, env=env
        )
    t0 = time.monotonic()
    waiting = set(range(len(asked)))
    while waiting:
        for i in sorted(waiting):
            if READY_LINE in logs[i].read_bytes():
                waiting.discard(i)
        for name, code in procs.dead():
            raise UserError(
                f"--sitl-dir {setup.root}: {name} exited with code {code} before PX4 was ready"
                f" ({procs.log_tail(name)}); check that this PX4 build runs here"
            )
        if waiting and time.monotonic() - t0 > READY_TIMEOUT_S:
            raise UserError(
                f"--sitl-dir {setup.root}: PX4 of drones {sorted(waiting)} not ready for takeoff within"
                f" {READY_TIMEOUT_S:.0f} s (see {logs[min(waiting)]}); is the machine overloaded, or the build broken?"
            )
        time.sleep(0.2)
    return {"px4_ready_s": round(time.monotonic() - t0, 2), "px4_etc": str(etc)}


def px4_name(i: int) -> str:
    return f"px4-{i}"


def real_time_factor(raw: Path, n: int, window: tuple[float, float] | None) -> dict:
    """PX4's vehicle time over wall time per drone, from its own HIL_STATE_QUATERNION stamps (the recorder's
    raw log): over the whole run and inside `window` (wall clock, e.g. the mission)."""
    rows = np.loadtxt(raw, delimiter=",", skiprows=1, usecols=(0, 1, 2), ndmin=2) if raw.exists() else np.zeros((0, 3))

    def rtf(sel: np.ndarray) -> float | None:
        if sel.shape[0] < 2 or sel[-1, 0] - sel[0, 0] < 1.0:
            return None
        return round(float((sel[-1, 2] - sel[0, 2]) * 1e-6 / (sel[-1, 0] - sel[0, 0])), 4)

    whole, inside = [], []
    for i in range(n):
        mine = rows[rows[:, 1] == i]
        whole.append(rtf(mine))
        inside.append(rtf(mine[(mine[:, 0] >= window[0]) & (mine[:, 0] <= window[1])]) if window else None)
    return {"whole_run": whole, "mission": inside}


def flight_summary(
    setup: Px4Setup, scenario: Scenario, first: np.ndarray | None, raw: Path, window: tuple[float, float] | None
) -> dict:
    """What metrics.json says of PX4: its build, parameters, EKF2 settings, real-time factor (the mission's where
    every drone flew one, else the whole run's; the mean over drones) and where it put the homes."""
    rtf = real_time_factor(raw, scenario.swarm.drones, window)
    chosen = [v for v in rtf["mission"] if v is not None] or [v for v in rtf["whole_run"] if v is not None]
    return {
        "px4": {
            "dir": str(setup.root),
            "params": dict(setup.params),
            "boot_workaround": list(SITL_STALL_WORKAROUND),
            "real_time_factor": rtf,
            "homes": home_report(scenario, first),
        },
        "px4_ekf2": setup.ekf2(),
        "px4_real_time_factor": round(sum(chosen) / len(chosen), 4) if chosen else None,
    }
