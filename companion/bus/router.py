"""A Zenoh router for client deployments: drones in `zenoh.mode = "client"` connect to it.

Why a router: on a WiFi network that isolates clients, or across several hops, a router
at a known address (the ground station) is the one endpoint every drone needs; it also
is the one place where Zenoh access control (from `--config`) sees and filters every
drone's traffic. It is a plain Zenoh session in router mode, so any Zenoh router
(zenohd) works as well; this one shares the bus's config handling and error lines.

python -m companion.bus.router --listen tcp/0.0.0.0:7447 [--config zenoh-acl.json5]
    [--tls-ca ca.pem --tls-cert router.pem --tls-key router-key.pem]
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import zenoh

from companion.bus.zenoh_bus import BusConfigError, ZenohFileError, build_config, check_zenoh_file, zenoh_reason
from companion.errors import UserError, run_cli

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"
_SECURE = ("tls/", "quic/")


def _ready_line(line: str) -> None:
    print(line, flush=True)


def check_listen(listen: Sequence[str]) -> None:
    """Each endpoint on its own, so the line names the bad one (zenoh would reject the list)."""
    if not listen:
        raise UserError(f"--listen: give at least one endpoint, e.g. {DEFAULT_LISTEN}")
    for ep in listen:
        try:
            zenoh.Config().insert_json5("listen/endpoints", json.dumps([ep]))
        except zenoh.ZError as exc:
            raise UserError(
                f"--listen {ep}: not a Zenoh endpoint ({zenoh_reason(exc).removesuffix(' (line 1, column 1)')});"
                f" e.g. {DEFAULT_LISTEN}"
            ) from None


def check_tls(listen: Sequence[str], tls: tuple[str, str, str] | None) -> None:
    """A router on tls/ or quic/ needs all three files (mutual TLS: the client certificates are what
    access control's cert_common_names match); TLS files without such an endpoint would leave the link plain."""
    secure = [ep for ep in listen if ep.startswith(_SECURE)]
    if secure and tls is None:
        raise UserError(f"--listen {secure[0]}: needs --tls-ca, --tls-cert and --tls-key (mutual TLS)")
    if tls is not None and not secure:
        raise UserError("--tls-*: given, but no --listen endpoint is tls/ or quic/ (the link would be plain)")
    if tls is not None:
        for flag, path in zip(("--tls-ca", "--tls-cert", "--tls-key"), tls, strict=True):
            if not Path(path).is_file():
                raise UserError(f"{flag}: file not found: {path}")


def run_router(
    listen: Sequence[str],
    config_file: str | Path | None = None,
    tls: tuple[str, str, str] | None = None,
    ready: Callable[[str], None] = _ready_line,
    stop: threading.Event | None = None,
) -> None:
    """Open a router-mode session, report `swarm router ready: listening on ...` through `ready`,
    serve until SIGINT/SIGTERM (or until `stop` is set, for callers off the main thread), close.

    `tls` = (root CA, certificate, key), mutual TLS. Bad input raises UserError (one line)."""
    listen = list(listen)
    check_listen(listen)
    check_tls(listen, tls)
    try:
        if config_file is not None:
            check_zenoh_file(config_file)  # so that an error opening the session below is the endpoints'
        config = build_config(listen, [], mode="router", tls=tls, base=config_file)
    except ZenohFileError as exc:
        raise UserError(f"--config {exc.path}: zenoh cannot use it: {exc.reason}") from None
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        reason = zenoh_reason(exc)
        hint = " (is another router running on that port?)" if "in use" in reason else ""
        raise UserError(f"--listen {', '.join(listen)}: the router cannot start: {reason}{hint}") from None
    # Zenoh's own log from here on (not before: bad input stays one line): errors by default,
    # RUST_LOG to see more, e.g. each access-control decision (see README).
    zenoh.init_log_from_env_or("error")
    stop = stop if stop is not None else threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        ready(f"swarm router ready: listening on {', '.join(listen)} (zid {session.zid()})")
        while not stop.wait(0.5):  # a timeout keeps the main thread responsive to signals
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        session.close()


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="swarm-ctl router",
        description="A Zenoh router for drones in zenoh.mode = 'client'. Runs until SIGINT/SIGTERM.",
    )
    ap.add_argument(
        "--listen", action="append", metavar="EP", help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN})"
    )
    ap.add_argument("--config", metavar="FILE", help="a Zenoh JSON5 config (e.g. access_control); --listen and TLS win")
    ap.add_argument("--tls-ca", metavar="PEM", help="CA the clients' certificates chain to (with tls/ endpoints)")
    ap.add_argument("--tls-cert", metavar="PEM", help="the router's certificate")
    ap.add_argument("--tls-key", metavar="PEM", help="the router's private key")
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """`swarm-ctl router ...` (and `python -m companion.bus.router`): 0 after SIGINT/SIGTERM; bad input
    raises UserError, which the caller's run_cli prints as one line with exit code 2."""
    args = _parse(argv)
    files = (args.tls_ca, args.tls_cert, args.tls_key)
    if any(files) and not all(files):
        missing = [f for f, v in zip(("--tls-ca", "--tls-cert", "--tls-key"), files, strict=True) if not v]
        raise UserError(f"{', '.join(missing)}: required with the other --tls-* flags (mutual TLS needs all three)")
    try:
        run_router(args.listen or [DEFAULT_LISTEN], args.config, files if all(files) else None)
    except BusConfigError as exc:  # anything build_config refuses
        raise UserError(f"router: {exc}") from None
    return 0


if __name__ == "__main__":
    run_cli(main)
