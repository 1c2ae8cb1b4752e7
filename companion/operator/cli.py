"""`swarm-ctl`: operate a running swarm over its Zenoh bus.

swarm-ctl status [--once] [--json]           every drone: phase, mode, κ, position, battery, link, misses
swarm-ctl start | hold | land | rtl          the whole swarm (or --drones 0,2); each drone acknowledges
swarm-ctl goal [--direction X Y] [--speed V] [--goal-line L] [--altitude A]
swarm-ctl formation [--shape S] [--spacing M]
swarm-ctl router [--listen EP] ...           a Zenoh router for client-mode deployments

Exit 0 when every drone acknowledged and accepted, 1 when one refused or did not answer,
2 on bad input. The defaults reach `swarm-sil run`'s swarm on this machine.
"""

from __future__ import annotations

import argparse
import sys
import time

from companion.bus.control_messages import FLIGHT_COMMANDS, Ack
from companion.errors import UserError, run_cli
from companion.operator.client import SwarmControl
from companion.operator.table import ack_table, status_table

SIL_ENDPOINT = "tcp/127.0.0.1:17447"


def _endpoint(text: str) -> str:
    from companion.daemon.config import check_locator

    try:
        return check_locator(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def _drones(text: str) -> list[int]:
    try:
        ids = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected drone ids like 0,2,3, got {text!r}") from None
    if not ids or ids[0] < 0:
        raise argparse.ArgumentTypeError(f"expected drone ids like 0,2,3, got {text!r}")
    return ids


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    bus = common.add_argument_group("swarm bus")
    bus.add_argument("--swarm", default="sil", help="swarm id (swarm.id of the drones' configs; default: sil)")
    bus.add_argument(
        "--connect",
        action="append",
        type=_endpoint,
        metavar="EP",
        help=f"a drone's or router's Zenoh endpoint, repeatable (default: {SIL_ENDPOINT}, swarm-sil's drone 0)",
    )
    bus.add_argument("--mode", choices=("peer", "client"), default="peer", help="client: through a router")
    bus.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file as the base (ACL, TLS, ...)")
    bus.add_argument("--tls-ca", metavar="PEM", help="root CA for tls/ endpoints")
    bus.add_argument("--tls-cert", metavar="PEM", help="operator certificate (mutual TLS)")
    bus.add_argument("--tls-key", metavar="PEM", help="operator private key (mutual TLS)")
    bus.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the drones' answers")

    ap = argparse.ArgumentParser(prog="swarm-ctl", description="Operate a running swarm over its Zenoh bus.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    st = sub.add_parser("status", parents=[common], help="a table of every drone (live on a terminal)")
    st.add_argument("--once", action="store_true", help="print once and exit (the default when not a terminal)")
    st.add_argument("--json", action="store_true", help="one JSON object per drone, one per line")
    for name in FLIGHT_COMMANDS:
        p = sub.add_parser(name, parents=[common], help=f"{name} every drone (or --drones)")
        p.add_argument("--drones", type=_drones, help="only these drone ids, e.g. 0,2")
    goal = sub.add_parser("goal", parents=[common], help="change the goal in flight (any of the mission's keys)")
    goal.add_argument("--direction", type=float, nargs=2, metavar=("X", "Y"), help="travel direction, ENU")
    goal.add_argument("--speed", type=float, help="m/s")
    goal.add_argument("--goal-line", type=float, help="m along the direction")
    goal.add_argument("--altitude", type=float, help="m above the swarm origin")
    goal.add_argument("--drones", type=_drones)
    form = sub.add_parser("formation", parents=[common], help="change the formation in flight")
    form.add_argument("--shape", choices=("pentagon", "v", "line"))
    form.add_argument("--spacing", type=float, help="m")
    form.add_argument("--drones", type=_drones)
    sub.add_parser("router", add_help=False, help="run a Zenoh router (swarm-ctl router --help)")
    return ap


def _control(args: argparse.Namespace) -> SwarmControl:
    if args.timeout <= 0:
        raise UserError(f"--timeout must be positive, got {args.timeout:g}")
    tls = None
    if args.tls_ca or args.tls_cert or args.tls_key:
        if not args.tls_ca or bool(args.tls_cert) != bool(args.tls_key):
            raise UserError("--tls-ca is required with TLS, and --tls-cert and --tls-key go together")
        tls = (args.tls_ca, args.tls_cert, args.tls_key)
    return SwarmControl(
        args.swarm, args.connect or [SIL_ENDPOINT], mode=args.mode, tls=tls, config_file=args.zenoh_config
    )


def _where(args: argparse.Namespace) -> str:
    return f"swarm {args.swarm!r} via {', '.join(args.connect or [SIL_ENDPOINT])}"


def _console():
    """A terminal's own width; piped or logged output is not wrapped into an unreadable 80 columns."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=220)


def _status(args: argparse.Namespace, ctl: SwarmControl) -> int:
    statuses = ctl.status(timeout=min(args.timeout, 2.0))
    if not statuses:
        print(f"no drone of {_where(args)} answered within {min(args.timeout, 2.0):g} s", file=sys.stderr)
        return 1
    if args.json:
        for s in statuses.values():
            print(s.model_dump_json())
        return 0
    console = _console()
    if args.once or not console.is_terminal:
        console.print(status_table(statuses, ctl.state_ages()))
        return 0
    from rich.live import Live

    with Live(status_table(statuses, ctl.state_ages()), console=console, refresh_per_second=2) as live:
        try:
            while True:
                time.sleep(1.0)
                live.update(status_table(ctl.status(timeout=1.0), ctl.state_ages()))
        except KeyboardInterrupt:
            return 0


def _args_of(args: argparse.Namespace) -> dict:
    if args.command == "goal":
        given = {
            "direction": args.direction,
            "speed": args.speed,
            "goal_line": args.goal_line,
            "altitude": args.altitude,
        }
    elif args.command == "formation":
        given = {"shape": args.shape, "spacing": args.spacing}
    else:
        return {}
    return {k: v for k, v in given.items() if v is not None}


def command(
    ctl: SwarmControl, name: str, drones: list[int] | None, args: dict, timeout: float
) -> dict[int, Ack | None]:
    """Send one command to `drones` (None: the whole swarm, as its drones report its size); each drone's ack,
    None for a drone that gave none."""
    try:
        cmd = ctl.command(name, drones, args)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if drones is not None:
        expect = set(drones)
    else:
        statuses = ctl.status(timeout=min(timeout, 2.0))
        if not statuses:
            return {}
        expect = set(statuses) | set(range(max(s.size for s in statuses.values())))
    acks = ctl.send(cmd, expect, timeout=timeout)
    return {i: acks.get(i) for i in sorted(expect | set(acks))}


def _command(args: argparse.Namespace, ctl: SwarmControl) -> int:
    acks = command(ctl, args.command, args.drones, _args_of(args), args.timeout)
    if not acks:
        print(f"no drone of {_where(args)} answered a status query: nothing to command", file=sys.stderr)
        return 1
    _console().print(ack_table(args.command, acks))
    return 0 if all(a is not None and a.accepted for a in acks.values()) else 1


def _main(argv: list[str]) -> int:
    if argv[:1] == ["router"]:
        from companion.bus.router import main as router_main

        return router_main(argv[1:])
    args = _parser().parse_args(argv)
    with _control(args) as ctl:
        if args.command == "status":
            return _status(args, ctl)
        return _command(args, ctl)


def main(argv: list[str] | None = None) -> None:
    run_cli(lambda: _main(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
