"""`swarm-companion`: run one drone of the swarm from its configuration file."""

from __future__ import annotations

import argparse
import signal

from companion.errors import UserError, run_cli


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="swarm-companion", description="Companion flight daemon for one swarm drone.")
    ap.add_argument("--config", required=True, help="the drone's TOML configuration file")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds (tests)")
    return ap.parse_args(argv)


def _main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    from companion.daemon.config import load_config

    cfg = load_config(args.config)
    from companion.control.registry import make_controller
    from companion.daemon.runner import Companion, controller_setup

    try:
        controller = make_controller(cfg.controller.name, controller_setup(cfg), cfg.controller.params)
    except ValueError as exc:  # an unknown controller or parameter name
        raise UserError(f"{args.config}: controller: {exc}") from None
    companion = Companion(cfg, controller)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: companion.stop())
    return companion.run(args.duration)


def main(argv: list[str] | None = None) -> None:
    run_cli(lambda: _main(argv))


if __name__ == "__main__":
    main()
