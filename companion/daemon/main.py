"""`swarm-companion`: run one drone of the swarm from its configuration file.

swarm-companion --config FILE        fly this drone
swarm-companion check-config FILE    validate a config; print it with every default filled in (TOML)
swarm-companion bench NAME [...]     benchmarks and measurements: `bench prc`, `bench fuzz`, `bench bad-input`
"""

from __future__ import annotations

import argparse
import os
import signal
import sys

# One control loop, one thread: numeric libraries must not spread over the companion
# computer's cores (their thread pools only add jitter to a 10 Hz tick of small solves).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from companion.errors import UserError, run_cli  # noqa: E402 - after the thread limits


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
    from companion.daemon.runner import Companion, setup_of

    controller = make_controller(
        cfg.controller.name, setup_of(cfg), cfg.controller.params
    )  # name, params: checked on load
    companion = Companion(cfg, controller)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: companion.stop())
    return companion.run(args.duration)


def _check_config(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="swarm-companion check-config",
        description="Validate a drone's configuration on this computer (devices, TLS and obstacle files too);"
        " print it with every default filled in, as TOML. Exit 0 if it is usable, 2 if not.",
    )
    ap.add_argument("file", help="the drone's TOML configuration file")
    args = ap.parse_args(argv)
    from companion.daemon.config import load_config, load_virtual_obstacles, resolved_toml

    cfg = load_config(args.file)
    obstacles = load_virtual_obstacles(cfg)
    print(f"# {args.file}: OK. Resolved configuration, every default filled in.")
    if cfg.obstacles.virtual_file is not None:
        print(f"# virtual obstacles: {len(obstacles)} polygon(s) from {cfg.obstacles.virtual_file}")
    print(resolved_toml(cfg), end="", flush=True)
    return 0


BENCH_GROUP = "swarm_companion.bench"  # entry points: the benchmarks ship with the tools (sim_bridge.bench), not here


def _bench(argv: list[str]) -> int:
    """Run a benchmark registered under BENCH_GROUP: measuring the flight code is not the flight code's job."""
    from importlib.metadata import entry_points

    benches = {ep.name: ep for ep in entry_points(group=BENCH_GROUP)}
    if not argv or argv[0] not in benches:
        names = ", ".join(sorted(benches)) or "none installed"
        raise UserError(f"bench: name one of {names} (e.g. swarm-companion bench prc)")
    return benches[argv[0]].load()(argv[1:])


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["bench"]:
        run_cli(lambda: _bench(args[1:]))
    if args[:1] == ["check-config"]:
        run_cli(lambda: _check_config(args[1:]))
    run_cli(lambda: _main(args))


if __name__ == "__main__":
    main()
