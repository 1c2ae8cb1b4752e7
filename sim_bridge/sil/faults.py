"""Fault specs for `swarm-sil run --fault KIND@T[+DURATION][:key=value,...]`.

T and DURATION are seconds after the swarm was started (the operator's start command).
Who carries a fault out depends on where it happens on a real swarm:
- the launcher itself: `kill` (SIGKILL the drone's companion, start it again after DURATION);
- the simulator, over its ground-station port as PX4 SITL is driven (`failure gps off`):
  `gps`, `motor` and `mavlink` (MAV_CMD_INJECT_FAILURE), `gust` (the SIM_GUST_* parameters);
- the faulty drone's own companion, from the `[faults]` section the launcher writes into its
  config: `partition`, `liar`, `bus` (companion.bus.faults).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from companion.errors import UserError

TURBULENCE = ("none", "light", "moderate", "severe")  # SIM_GUST_TURB 0..3

# kind -> (allowed keys, the keys it needs, whether it needs a duration)
KINDS: dict[str, tuple[frozenset[str], frozenset[str], bool]] = {
    "kill": (frozenset({"drone"}), frozenset({"drone"}), True),
    "partition": (frozenset({"drone"}), frozenset({"drone"}), True),
    "mavlink": (frozenset({"drone"}), frozenset({"drone"}), True),
    "gps": (frozenset({"drone"}), frozenset({"drone"}), False),
    "motor": (frozenset({"drone", "motor"}), frozenset({"drone"}), False),
    "gust": (frozenset({"drone", "speed", "from_deg", "turbulence"}), frozenset({"speed"}), True),
    "liar": (frozenset({"drone", "offset"}), frozenset({"drone"}), True),
    "bus": (frozenset({"drone", "delay_ms", "loss"}), frozenset(), True),
}
SIM_KINDS = frozenset({"gps", "motor", "mavlink", "gust"})
COMPANION_KINDS = frozenset({"partition", "liar", "bus"})
# after these the drone is out of the flight by design (PX4 lands without a position; a quad falls on
# three rotors): it is not expected at the goal
LEAVES_SWARM = frozenset({"gps", "motor"})
EXAMPLES = "kill@12+3:drone=2, gps@15+10:drone=1, motor@20:drone=3,motor=1, gust@10+5:speed=6,from_deg=90"
_SPEC = re.compile(r"^(?P<kind>[a-z]+)@(?P<at>[^+:]+)(?:\+(?P<dur>[^:]+))?(?::(?P<keys>.*))?$")


@dataclass(frozen=True)
class Fault:
    kind: str
    at_s: float
    duration_s: float | None  # None: until the end of the flight
    drone: int | None  # None: every drone (gust, bus)
    params: dict[str, float | str] = field(default_factory=dict)
    spec: str = ""

    @property
    def end_s(self) -> float:
        return self.at_s + (self.duration_s if self.duration_s is not None else math.inf)

    def targets(self, drones: int) -> list[int]:
        return list(range(drones)) if self.drone is None else [self.drone]

    def one_drone(self) -> int:
        """The drone of a fault whose kind requires one (KINDS); ValueError for a swarm-wide one."""
        if self.drone is None:
            raise ValueError(f"{self.spec}: names no drone")
        return self.drone

    def companion_window(self) -> dict:
        """This fault as an entry of a companion's `[faults] inject` list (companion.bus.faults.FaultWindow)."""
        window: dict = {"kind": self.kind, "at_s": self.at_s, "duration_s": self.duration_s}
        if self.kind == "liar":
            window["offset_m"] = float(self.params.get("offset", 3.0))
        if self.kind == "bus":
            window["delay_ms"] = float(self.params.get("delay_ms", 0.0))
            window["loss"] = float(self.params.get("loss", 0.0))
        return window


def _number(spec: str, key: str, text: str, lo: float, hi: float, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not lo <= value <= hi:
        raise UserError(f"--fault {spec}: {key}={text} must be {what}")
    return value


def parse_fault(spec: str, drones: int) -> Fault:
    """One --fault value; a bad one is a UserError naming --fault, the bad part and what is allowed."""
    form = f"expected KIND@T[+DURATION][:key=value,...], KIND one of {', '.join(KINDS)}, e.g. {EXAMPLES}"
    m = _SPEC.match(spec.strip())
    if m is None:
        raise UserError(f"--fault {spec}: {form}")
    kind = m["kind"]
    if kind not in KINDS:
        raise UserError(f"--fault {spec}: unknown kind {kind!r}; {form}")
    allowed, needed, needs_duration = KINDS[kind]
    at = _number(spec, "T", m["at"], 0.0, 3600.0, "seconds after the start, 0 to 3600")
    duration = None
    if m["dur"] is not None:
        duration = _number(spec, "DURATION", m["dur"], 0.1, 3600.0, "seconds, 0.1 to 3600")
    elif needs_duration:
        raise UserError(f"--fault {spec}: {kind} needs a duration: {kind}@T+DURATION, e.g. {kind}@10+5")
    params: dict[str, float | str] = {}
    for item in filter(None, (m["keys"] or "").split(",")):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in allowed:
            raise UserError(f"--fault {spec}: {item!r} is not a key of {kind} (allowed: {', '.join(sorted(allowed))})")
        params[key] = value.strip()
    missing = needed - set(params)
    if missing:
        raise UserError(f"--fault {spec}: {kind} needs {', '.join(f'{k}=...' for k in sorted(missing))}")
    for key in ("drone", "motor"):
        if key in params and not str(params[key]).isdigit():
            raise UserError(f"--fault {spec}: {key}={params[key]} must be a whole number")
    drone = None
    if "drone" in params:
        drone = int(_number(spec, "drone", str(params.pop("drone")), 0, drones - 1, f"a drone id 0 to {drones - 1}"))
    limits = {
        "motor": (1, 4, "a motor 1 to 4"),
        "speed": (0.0, 30.0, "a wind speed 0 to 30 m/s"),
        "from_deg": (0.0, 360.0, "where it blows from, 0 to 360 degrees (0 north, 90 east)"),
        "offset": (0.0, 50.0, "metres 0 to 50"),
        "delay_ms": (0.0, 5000.0, "milliseconds 0 to 5000"),
        "loss": (0.0, 1.0, "a fraction 0 to 1"),
    }
    for key in list(params):
        if key == "turbulence":
            if params[key] not in TURBULENCE:
                raise UserError(f"--fault {spec}: turbulence={params[key]} must be one of {', '.join(TURBULENCE)}")
        else:
            params[key] = _number(spec, key, str(params[key]), *limits[key])
    return Fault(kind, at, duration, drone, params, spec)


def parse_faults(specs: list[str], drones: int) -> tuple[Fault, ...]:
    """Every --fault; one companion cannot be killed twice at once (its restart would race the next kill)."""
    faults = tuple(parse_fault(s, drones) for s in specs)
    kills = sorted((f for f in faults if f.kind == "kill"), key=lambda f: (f.drone, f.at_s))
    for a, b in zip(kills, kills[1:], strict=False):
        if a.drone == b.drone and b.at_s < a.end_s:
            raise UserError(
                f"--fault {b.spec}: drone {b.drone} is still down from {a.spec}; start it after {a.end_s:g} s"
            )
    return faults
