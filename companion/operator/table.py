"""The tables swarm-ctl prints: the swarm's status, and the acks to one command."""

from __future__ import annotations

from rich.table import Table

from companion.bus.control_messages import Ack, DroneStatus

_DROPS = ("malformed", "foreign_version", "oversized", "own_echo", "key_mismatch", "stale", "internal_error")


def _age(seconds: float | None) -> str:
    return "never" if seconds is None else f"{seconds:.1f} s"


def status_table(statuses: dict[int, DroneStatus], heard: dict[int, float]) -> Table:
    """One row per drone of the swarm, answering or not. `heard`: seconds since this session last heard each
    drone's state."""
    size = max((s.size for s in statuses.values()), default=0)
    title = f"swarm {next(iter(statuses.values())).swarm!r}: {len(statuses)}/{size} drone(s)" if statuses else ""
    t = Table(title=title or "no drones")
    for col in ("drone", "phase", "mode", "armed", "κ", "ctl", "position (ENU, m)", "battery", "autopilot",
                "state heard", "nbrs", "misses", "bus drops"):  # fmt: skip
        t.add_column(col, justify="right" if col in ("drone", "κ", "nbrs", "misses", "bus drops") else "left")
    for i, s in statuses.items():
        pos = "—" if s.position is None else "({:.1f}, {:.1f}, {:.1f})".format(*s.position)
        battery = "—" if s.battery_pct is None else f"{s.battery_pct:.0f} %"
        drops = sum(s.bus.get(k, 0) for k in _DROPS)
        t.add_row(
            str(i), s.phase, s.mode or "—", "yes" if s.armed else "no", f"{s.kappa:.2f}", s.ctl_mode, pos, battery,
            _age(s.autopilot_heard_s), _age(heard.get(i)), str(len(s.neighbours)), str(s.deadline_misses), str(drops),
        )  # fmt: skip
    for i in sorted(set(range(size)) - set(statuses)):
        t.add_row(str(i), "NO ANSWER", *["—"] * 7, _age(heard.get(i)), "—", "—", "—")
    return t


def ack_table(command: str, acks: dict[int, Ack | None]) -> Table:
    t = Table(title=f"{command}: {sum(1 for a in acks.values() if a and a.accepted)}/{len(acks)} accepted")
    for col in ("drone", "answer", "phase", "why"):
        t.add_column(col)
    for i, a in acks.items():
        if a is None:
            t.add_row(str(i), "no answer", "—", "no ack within the timeout")
        else:
            t.add_row(str(i), "accepted" if a.accepted else "REFUSED", a.phase, a.why)
    return t
