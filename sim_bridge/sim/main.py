"""`swarm-sim`: N simulated PX4 (or, --autopilot ardupilot, ArduPilot Copter) vehicles on the PX4 SITL
ports, until SIGINT/SIGTERM or --duration.

`swarm-sim bench [--vehicles N]` times the simulation loop instead (`sim_bridge.bench.sim_speed`).

Prints one line `swarm-sim ready: N vehicles, ports A-B -> C-D` on stdout once every
socket is bound, so a launcher can wait for it; events and the exit summary go to stderr, the
summary's last line `swarm-sim: loop {JSON}` saying how well the loop kept real time
(`Simulator.loop_stats`).
Bad input is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from typing import NoReturn

from pydantic import ValidationError

from companion.errors import UserError, run_cli
from companion.link import signing
from companion.link.px4 import OFFBOARD_PORT_BASE
from companion.scenario import DEFAULT_SCENARIO, load_scenario
from companion.settings import validation_message
from sim_bridge.sim.estimate import GRADE_NAMES, check_positioning
from sim_bridge.sim.personality import PERSONALITIES
from sim_bridge.sim.simulator import Simulator, local_port_offset


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UserError(f"{message} (see swarm-sim --help)")


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = _Parser(prog="swarm-sim", description="N simulated PX4 multirotors behind MAVLink 2 over UDP (PX4 SITL ports).")
    p.add_argument(
        "--vehicles", "-n", type=int, default=None, help="number of vehicles (default: the scenario's swarm.drones)"
    )
    p.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="scenario TOML (default: %(default)s)")
    p.add_argument(
        "--base-port",
        type=int,
        default=OFFBOARD_PORT_BASE,
        help="vehicle i sends to base+i from base+40+i, from base+N+i beyond 40 vehicles (default: %(default)s)",
    )
    p.add_argument("--truth-log", default=None, help="write ground truth CSV (20 Hz) to this path")
    p.add_argument(
        "--duration", type=float, default=None, help="stop after this many seconds (default: run until SIGINT/SIGTERM)"
    )
    p.add_argument(
        "--gcs-port",
        type=int,
        default=None,
        help="also send every vehicle's MAVLink to this local UDP port, as PX4 SITL does to 14550 (default: off)",
    )
    p.add_argument(
        "--positioning",
        default=None,
        metavar="GRADE",
        help=f"the vehicles' position-estimate grade, one of {', '.join(GRADE_NAMES)} (default: the scenario's)",
    )
    p.add_argument(
        "--autopilot",
        choices=sorted(PERSONALITIES),
        default="px4",
        help="which autopilot the vehicles are: PX4 v1.16 or ArduPilot Copter 4.x (default: %(default)s)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a vehicle parameter before boot, e.g. SIM_BOOT_TIME=1 (ArduPilot); repeatable",
    )
    p.add_argument(
        "--cut-link",
        action="append",
        default=[],
        metavar="I:START:DURATION",
        help="cut vehicle I's MAVLink link (0-based index) START s after start for DURATION s; repeatable",
    )
    p.add_argument(
        "--signing-key",
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing: every vehicle signs with this 32-byte key (64 hex digits, or raw) and drops"
        " (and counts) what is not signed with it (default: off)",
    )
    return p.parse_args(argv)


def _cut_links(specs: list[str], n: int) -> list[tuple[int, float, float]]:
    """Parse --cut-link values; a bad one is a UserError naming it and the expected form."""
    cuts = []
    for spec in specs:
        fix = f"expected I:START:DURATION with 0 <= I < {n}, START >= 0 and DURATION > 0 seconds, e.g. 0:10:3"
        parts = spec.split(":")
        try:
            index, start, duration = int(parts[0]), float(parts[1]), float(parts[2])
        except (ValueError, IndexError):
            raise UserError(f"--cut-link {spec}: {fix}") from None
        if len(parts) != 3 or not (0 <= index < n and 0 <= start < math.inf and 0 < duration < math.inf):
            raise UserError(f"--cut-link {spec}: {fix}")
        cuts.append((index, start, duration))
    return cuts


def _param_values(specs: list[str]) -> dict[str, float]:
    """Parse --param NAME=VALUE values; the names and ranges are checked against the vehicle's parameters."""
    values = {}
    for spec in specs:
        name, sep, value = spec.partition("=")
        try:
            values[name.strip()] = float(value)
        except ValueError:
            raise UserError(f"--param {spec}: expected NAME=VALUE with a number, e.g. GUID_TIMEOUT=3") from None
        if not sep or not name.strip():
            raise UserError(f"--param {spec}: expected NAME=VALUE with a number, e.g. GUID_TIMEOUT=3")
    return values


def _main(argv: list[str] | None = None) -> int:
    a = _args(argv)
    check_positioning(a.positioning)
    scenario = load_scenario(a.scenario).with_positioning(a.positioning)
    n = scenario.swarm.drones if a.vehicles is None else a.vehicles
    if n < 1:
        raise UserError(f"--vehicles {n}: need at least 1 vehicle")
    if n > 64:
        raise UserError(f"--vehicles {n}: at most 64 vehicles (MAVLink system ids and ports)")
    if not 1024 <= a.base_port <= 65535 - local_port_offset(n) - n:
        raise UserError(
            f"--base-port {a.base_port}: must leave room for ports base..base+{local_port_offset(n) + n - 1} (1024..65535)"
        )
    if a.duration is not None and not a.duration > 0:
        raise UserError(f"--duration {a.duration}: must be a positive number of seconds")
    cuts = _cut_links(a.cut_link, n)
    if a.gcs_port is not None and not 1024 <= a.gcs_port <= 65535:
        raise UserError(f"--gcs-port {a.gcs_port}: must be a UDP port in 1024..65535, e.g. 14550")
    if n != scenario.swarm.drones:
        try:
            scenario = scenario.with_drones(n)
        except ValidationError as exc:  # explicit start positions or custom slots for another count
            raise UserError(validation_message(f"--vehicles {n} with {a.scenario}", exc)) from None

    try:
        key = signing.read_key(a.signing_key) if a.signing_key is not None else None
    except signing.SigningKeyError as exc:
        raise UserError(f"--signing-key: {exc}") from None
    sim = Simulator(
        scenario,
        a.base_port,
        truth_log=a.truth_log,
        log=lambda text: print(f"swarm-sim: {text}", file=sys.stderr, flush=True),
        gcs_port=a.gcs_port,
        personality=PERSONALITIES[a.autopilot],
        param_values=_param_values(a.param),
        signing_key=key,
    )
    for cut in cuts:
        sim.cut_link(*cut)
    sim.open()
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: sim.stop())
        print(sim.ready_line(), flush=True)
        print(f"swarm-sim: positioning grade {scenario.positioning.grade}", file=sys.stderr, flush=True)
        sim.run(a.duration)
    finally:
        sim.close()
    stats = ", ".join(f"{k} {v}" for k, v in sorted(sim.stats().items())) or "no traffic"
    print(f"swarm-sim: stopped ({stats})", file=sys.stderr, flush=True)
    print(f"swarm-sim: loop {json.dumps(sim.loop_stats())}", file=sys.stderr, flush=True)
    return 0


def main() -> None:
    if sys.argv[1:2] == ["bench"]:
        from sim_bridge.bench import sim_speed as bench

        run_cli(lambda: bench.main(sys.argv[2:]))
    run_cli(_main)


if __name__ == "__main__":
    main()
