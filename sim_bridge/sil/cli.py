"""`swarm-sil`: run a whole swarm in software-in-the-loop and score the flight.

    swarm-sil run [SCENARIO] [--drones N] [--controller NAME] [--out DIR] [--neighbour-range M] [--fault SPEC ...]
                  [--signing-key FILE] [--positioning GRADE] [--sitl swarm-sim|px4] [--sitl-dir DIR]
                  [--sitl-param NAME=VALUE ...] [--px4-defaults]
    swarm-sil faults [--kinds NAME,...] [--out DIR]
    swarm-sil eval [--scenarios NAME,...] [--controllers NAME,...] [--seeds 1-10] [--plant lagged] [--out DIR]
                   [--positioning GRADE]

`--sitl px4` flies real PX4 SITL (the SIH quadrotor, one instance per drone) from the PX4 build
directory DIR (a checkout's build/px4_sitl_default, or the unpacked ../shared/px4-sih tarball;
default $PX4_SITL_DIR) instead of the bundled swarm-sim (sim_bridge.sil.px4_sitl).

SCENARIO is a scenario file or the name of a bundled one (configs/scenarios/);
with no arguments the default scenario is flown by its 5 drones. Exit code 0 on a
successful flight, 1 on a failed one, 2 on bad input.

`--fault KIND@T[+DURATION][:key=value,...]` injects a fault T s after the swarm's start
(sim_bridge.sil.faults); `faults` flies the default scenario once per fault kind with PRC and
prints one Markdown row per fault (a measurement: exit code 0 when the flights ran).

`eval` flies a scenario x controller x seed grid in-process (sim_bridge.eval.grid) and
prints the thesis' Table 4.1 columns per cell. It is a measurement: exit code 0 when the
grid ran, whatever the flights' success; 2 on bad input.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from companion.control.registry import CONTROLLERS, FORMATION_CONTROLLERS
from companion.errors import UserError, run_cli
from companion.link import signing
from companion.scenario import DEFAULT_SCENARIO, load_scenario, resolve_scenario
from sim_bridge.sil.faults import EXAMPLES, KINDS, SIM_KINDS, parse_faults
from sim_bridge.sil.px4_sitl import PX4_ESTIMATE, SIH_EKF2, Px4Setup, check_ports, find_build, parse_params
from sim_bridge.sim.estimate import GRADE_NAMES, check_positioning

DEFAULT_CONTROLLER = "prc"
POSITIONING_HELP = f"the vehicles' position-estimate grade, one of {', '.join(GRADE_NAMES)} (default: the scenario's)"


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="swarm-sil", description="Software-in-the-loop swarm flights.")
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="fly one scenario with the simulator and one companion per drone")
    run.add_argument("scenario", nargs="?", default=None, help="scenario file or bundled scenario name")
    run.add_argument("--drones", type=int, default=None, help="number of drones (default: the scenario's)")
    run.add_argument("--controller", default=DEFAULT_CONTROLLER, help=f"one of {', '.join(CONTROLLERS)}")
    run.add_argument("--out", type=Path, default=None, help="output directory (default runs/<scenario>-<time>)")
    run.add_argument("--timeout", type=float, default=None, help="seconds before giving up (default: the scenario's)")
    run.add_argument("--mavlink-base-port", type=int, default=14540, help="vehicle i uses UDP base+i (PX4 SITL: 14540)")
    run.add_argument("--zenoh-base-port", type=int, default=17447, help="drone i's Zenoh peer listens on TCP base+i")
    run.add_argument(
        "--neighbour-range",
        type=float,
        default=None,
        metavar="M",
        help="the companions' zenoh.neighbour_range_m: only drones this close count (default: every one heard)",
    )
    run.add_argument(
        "--positioning",
        default=None,
        metavar="GRADE",
        help=POSITIONING_HELP,
    )
    run.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help=f"inject a fault: KIND@T[+DURATION][:key=value,...], KIND one of {', '.join(KINDS)}; e.g. {EXAMPLES}",
    )
    run.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing on every companion-vehicle link with this key (64 hex digits or 32 raw bytes)",
    )
    run.add_argument(
        "--sitl",
        choices=("swarm-sim", "px4"),
        default="swarm-sim",
        help="what flies the vehicles: the bundled swarm-sim (default) or real PX4 SITL with SIH",
    )
    run.add_argument(
        "--sitl-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="--sitl px4: PX4 build directory (bin/px4 + etc/: build/px4_sitl_default or the unpacked tarball;"
        " default $PX4_SITL_DIR)",
    )
    run.add_argument(
        "--sitl-param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="--sitl px4: set a PX4 parameter at boot (repeatable)",
    )
    run.add_argument(
        "--px4-defaults",
        action="store_true",
        help="--sitl px4: PX4's stock parameters (no EKF2 IMU-noise settings for SIH)",
    )
    fm = sub.add_parser("faults", help="the fault matrix: one default-scenario PRC flight per fault kind")
    fm.add_argument("--kinds", default=None, help=f"comma-separated, of {', '.join(KINDS)} (default: all)")
    fm.add_argument("--out", type=Path, default=None, help="output directory (default runs/faults-<time>)")
    fm.add_argument("--mavlink-base-port", type=int, default=14540, help="vehicle i uses UDP base+i")
    fm.add_argument("--zenoh-base-port", type=int, default=17447, help="drone i's Zenoh peer listens on TCP base+i")
    ev = sub.add_parser("eval", help="score a scenario x controller x seed grid in-process (fast, lockstep)")
    ev.add_argument(
        "--scenarios", default=None, help="comma-separated files or bundled names (default: thesis-passage-1,2)"
    )
    ev.add_argument(
        "--controllers",
        default=None,
        help=f"comma-separated, of {', '.join(CONTROLLERS)} (default: the thesis methods, {', '.join(FORMATION_CONTROLLERS)})",
    )
    ev.add_argument("--seeds", default="1-10", help="swarm seeds: 1-10, 1,4,7 or 3 (default 1-10)")
    ev.add_argument("--drones", default=None, help="swarm-size sweep, e.g. 4,5,7,10,15,20 (default: each scenario's)")
    ev.add_argument(
        "--plant",
        default="lagged",
        help="ideal (velocity = command), lagged (default: PX4's identified velocity response) or jsbsim (the simulator's vehicles)",
    )
    ev.add_argument("--positioning", default=None, metavar="GRADE", help=POSITIONING_HELP)
    ev.add_argument("--out", type=Path, default=None, help="output directory (default runs/eval-<time>)")
    ev.add_argument("--workers", type=int, default=None, help="processes (default: min(2, cpus))")
    ev.add_argument("--time-limit", type=float, default=None, help="simulated s per flight (default: the scenario's)")
    return ap.parse_args(argv)


def _summary(m: dict, out: Path) -> str:
    def f(key: str, fmt: str = "{:.3f}") -> str:
        v = m.get(key)
        return "n/a" if v is None else (fmt.format(v) if isinstance(v, float) else str(v))

    rows = [
        ("scenario", f("scenario")), ("controller", f("controller")), ("drones", f("drones")),
        ("autopilot", f("autopilot")),
        *([("PX4 EKF2", f("px4_ekf2")), ("PX4 real-time factor", f("px4_real_time_factor"))] if "px4" in m else []),
        ("positioning", f("positioning")),
        ("outcome", f("outcome")), ("success", f("success")), ("collisions", f("collisions")),
        ("min separation [m]", f("min_separation_m")), ("min obstacle clearance [m]", f("min_obstacle_clearance_m")),
        ("mean order", f("mean_order")), ("mean speed [m/s]", f("mean_speed_mps")),
        ("mean formation error [m]", f("mean_formation_error_m")), ("acceleration cost", f("acceleration_cost", "{:.1f}")),
        ("travel time [s]", f("travel_time_s", "{:.1f}")), ("metrics", str(out / "metrics.json")),
        ("report", str(out / m["report"]) if m.get("report") else "n/a"),
    ]  # fmt: skip
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _progress_line(p) -> str:
    modes = ", ".join(f"{m} {k}" for m, k in sorted(p.modes.items())) or "none in the mission yet"
    phases = ", ".join(f"{ph} {k}" for ph, k in sorted(p.phases.items()))
    sep = "—" if p.min_separation_m == float("inf") else f"{p.min_separation_m:.2f} m"
    clear = "—" if p.min_clearance_m == float("inf") else f"{p.min_clearance_m:.2f} m"
    return f"t {p.sim_time_s:5.1f} s | {modes} | phases: {phases} | min separation {sep}, clearance {clear}"


def _progress_printer():
    """On a terminal one line rewritten every second; in a log a line every 10 s."""
    tty = sys.stdout.isatty()
    last = [-float("inf")]

    def show(p) -> None:
        if tty:
            print("\r" + _progress_line(p)[:200].ljust(200), end="", flush=True)
        elif p.sim_time_s - last[0] >= 10.0:
            last[0] = p.sim_time_s
            print(_progress_line(p), flush=True)

    return show


def _main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    if args.command == "eval":
        from sim_bridge.eval.grid import main as evaluate

        return evaluate(args)
    if args.command == "faults":
        return _fault_matrix(args)
    check_positioning(args.positioning)
    path = resolve_scenario(args.scenario)
    scenario = load_scenario(path).with_positioning(args.positioning)
    if args.drones is not None:
        if not 1 <= args.drones <= 64:
            raise UserError(f"--drones {args.drones}: must be between 1 and 64")
        scenario = scenario.with_drones(args.drones)
    if args.controller not in CONTROLLERS:
        raise UserError(f"--controller {args.controller!r}: unknown; choose one of {', '.join(CONTROLLERS)}")
    _check_ports(args)
    if args.neighbour_range is not None and not args.neighbour_range > 0:
        raise UserError(f"--neighbour-range {args.neighbour_range}: must be a positive distance in metres")
    faults = parse_faults(args.fault, scenario.swarm.drones)
    if args.signing_key is not None:
        if faults:
            raise UserError("--signing-key: the fault injector's ground station does not sign; fly --fault without it")
        try:
            signing.read_key(args.signing_key)
        except signing.SigningKeyError as exc:
            raise UserError(f"--signing-key: {exc}") from None
    px4 = _px4_setup(args, faults)
    if px4 is not None and args.positioning is not None:
        raise UserError("--positioning: PX4 SITL flies its own estimate; --px4-defaults flies stock EKF2 instead")
    out = args.out or Path("runs") / f"{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    from sim_bridge.sil.launcher import SilOptions, run_sil

    grade = PX4_ESTIMATE if px4 is not None else scenario.positioning.grade
    print(
        f"swarm-sil: flying {scenario.name} with {scenario.swarm.drones} drones ({args.controller}), positioning"
        f" {grade}; output in {out}",
        flush=True,
    )
    if px4 is not None:
        ekf2 = (
            "PX4's stock parameters (--px4-defaults)"
            if px4.stock
            else "EKF2_GYR_NOISE 0.18, EKF2_ACC_NOISE 2.0 (SIH's IMU noise; --px4-defaults flies stock)"
        ) + (
            f", and the companions count on a position sigma of {px4.assumed_sigma} m (SIH's real error along its"
            f" worse axis; it reports {'0.205' if px4.stock else '0.21'} m)"
        )
        extra = {k: v for k, v in px4.params.items() if k not in SIH_EKF2 or px4.stock}
        print(f"swarm-sil: PX4 SITL (SIH) from {px4.root}; parameters: {ekf2}"
              + (f"; --sitl-param {extra}" if extra else ""), flush=True)  # fmt: skip
    metrics = run_sil(
        SilOptions(
            scenario=scenario,
            scenario_path=path,
            controller=args.controller,
            out=out,
            mavlink_base_port=args.mavlink_base_port,
            zenoh_base_port=args.zenoh_base_port,
            timeout_s=args.timeout,
            neighbour_range_m=args.neighbour_range,
            faults=faults,
            signing_key=args.signing_key,
            px4=px4,
        ),
        report=_progress_printer(),
    )
    if sys.stdout.isatty():
        print()
    print(_summary(metrics, out), flush=True)
    if metrics["outcome"] == "interrupted":
        return 130
    return 0 if metrics["success"] else 1


def _px4_setup(args: argparse.Namespace, faults: tuple) -> Px4Setup | None:
    """--sitl px4 and its flags, checked (bad input: one line naming the flag)."""
    if args.sitl != "px4":
        for flag, given in (("--sitl-dir", args.sitl_dir), ("--sitl-param", args.sitl_param), ("--px4-defaults", args.px4_defaults)):  # fmt: skip
            if given:
                raise UserError(f"{flag}: only with --sitl px4 (swarm-sim takes its parameters from the scenario)")
        return None
    if args.signing_key is not None:
        raise UserError("--signing-key: PX4 SITL is not set up to sign its link; fly --sitl px4 without it")
    if sim := [f.kind for f in faults if f.kind in SIM_KINDS]:
        raise UserError(f"--fault {sim[0]}: injected by swarm-sim, not available with --sitl px4")
    check_ports(args.mavlink_base_port)
    root = find_build(args.sitl_dir)
    return Px4Setup(root, parse_params(args.sitl_param, root, args.px4_defaults), args.px4_defaults)


def _check_ports(args: argparse.Namespace) -> None:
    for flag, port in (("--mavlink-base-port", args.mavlink_base_port), ("--zenoh-base-port", args.zenoh_base_port)):
        if not 1024 <= port <= 65000:
            raise UserError(f"{flag} {port}: must be between 1024 and 65000")


def _fault_matrix(args: argparse.Namespace) -> int:
    from sim_bridge.sil.fault_matrix import DEFAULT_FAULTS, run_matrix

    kinds = list(DEFAULT_FAULTS) if args.kinds is None else [k.strip() for k in args.kinds.split(",")]
    for k in kinds:
        if k not in DEFAULT_FAULTS:
            raise UserError(f"--kinds {args.kinds}: unknown kind {k!r}; choose of {', '.join(DEFAULT_FAULTS)}")
    _check_ports(args)
    out = args.out or Path("runs") / f"faults-{time.strftime('%Y%m%d-%H%M%S')}"
    scenario = load_scenario(DEFAULT_SCENARIO)
    text = run_matrix(scenario, DEFAULT_SCENARIO, out, kinds, args.mavlink_base_port, args.zenoh_base_port)
    print(text, flush=True)
    print(f"swarm-sil faults: table in {out / 'faults.md'}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> None:
    run_cli(lambda: _main(argv))


if __name__ == "__main__":
    main()
