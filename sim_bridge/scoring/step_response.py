"""Velocity-step figures of a flight, the way the PX4 SIH reference recordings are summarised.

The reference (`../shared/px4-sih/reference/`, see its README) flies one vehicle through
fixed legs of offboard velocity setpoints (LEGS) and reports per leg, from ground truth and
in the vehicle's clock:
- a moving leg (commanded speed c > 0): t63 / t90, the time from the leg's start until the
  speed along the command first reaches 63 % / 90 % of c (None if never in the leg); the
  peak and the final speed along the command;
- a stop leg (c = 0): the horizontal distance between the positions at the leg's start and
  end (how far the vehicle still goes when told to stop), and the final horizontal speed.
Crossing times are interpolated between samples, so a 20 Hz truth log and PX4's 50 Hz
position stream are measured alike. Any frame works (the reference is NED, swarm-sim ENU)
as long as command, velocity and position share it and its third axis is vertical.

One code for both sides: `reference_trace` reads a reference CSV into the same samples
that a swarm-sim flight gives, and `compare` holds one against the other with the issue's
tolerances.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

Vec = tuple[float, float, float]

RISE_TOL = 0.15  # t63 / t90: relative
OVERSHOOT_TOL = 0.05  # peak / commanded - 1: absolute (5 percentage points)
STOP_TOL = 0.15  # stop distance: relative


@dataclass(frozen=True)
class Leg:
    """One leg of the reference manoeuvre: a velocity command held for a while (NED, m/s; wall s)."""

    name: str
    cmd_ned: Vec
    duration_s: float


_D = 0.7071
LEGS = (
    Leg("hover", (0.0, 0.0, 0.0), 3.0),
    Leg("north_1", (1.0, 0.0, 0.0), 8.0),
    Leg("stop_1", (0.0, 0.0, 0.0), 5.0),
    Leg("east_2", (0.0, 2.0, 0.0), 6.0),
    Leg("stop_2", (0.0, 0.0, 0.0), 5.0),
    Leg("south_0.5", (-0.5, 0.0, 0.0), 6.0),
    Leg("stop_3", (0.0, 0.0, 0.0), 4.0),
    Leg("diag_1", (_D, -_D, 0.0), 6.0),
    Leg("reverse_1", (-_D, _D, 0.0), 6.0),
    Leg("stop_4", (0.0, 0.0, 0.0), 5.0),
    Leg("up_0.5", (0.0, 0.0, -0.5), 4.0),
    Leg("stop_5", (0.0, 0.0, 0.0), 4.0),
)


@dataclass(frozen=True)
class Sample:
    """One instant of a flight: time (s), the leg flown, the commanded and true velocity, the true position."""

    t: float
    leg: str
    cmd: Vec
    vel: Vec
    pos: Vec


@dataclass(frozen=True)
class LegFigures:
    """A leg's figures (None where the leg has none); `commanded` is the commanded speed, m/s."""

    leg: str
    commanded: float
    t63_s: float | None = None
    t90_s: float | None = None
    peak_along: float | None = None
    end_speed_along: float | None = None
    stop_distance_m: float | None = None

    def overshoot(self) -> float | None:
        """Peak speed along the command over the commanded speed, minus 1."""
        return None if self.peak_along is None or self.commanded <= 0.0 else self.peak_along / self.commanded - 1.0


@dataclass(frozen=True)
class Check:
    """One figure of one leg held against PX4's: `ok` within the tolerance `limit` (said in words)."""

    leg: str
    figure: str
    ours: float | None
    px4: float
    ok: bool
    limit: str

    def line(self) -> str:
        if self.figure == "overshoot":  # a difference in percentage points, not a ratio
            ours = "missing" if self.ours is None else f"{self.ours:+.1%}"
            return f"{self.leg} overshoot: ours {ours} vs PX4 {self.px4:+.1%} ({self.limit})"
        ours = "missing" if self.ours is None else f"{self.ours:.3f}"
        ratio = "" if self.ours is None or self.px4 == 0.0 else f", ratio {self.ours / self.px4:.2f}"
        return f"{self.leg} {self.figure}: ours {ours} vs PX4 {self.px4:.3f}{ratio} ({self.limit})"


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _crossing(samples: Sequence[Sample], along: Sequence[float], level: float, t0: float) -> float | None:
    """When `along` first reaches `level`, interpolated with the sample before, s after t0."""
    for k, a in enumerate(along):
        if a >= level:
            if k == 0:
                return samples[0].t - t0
            prev, t_prev = along[k - 1], samples[k - 1].t
            return t_prev + (samples[k].t - t_prev) * (level - prev) / (a - prev) - t0
    return None


def _legs(samples: Sequence[Sample]) -> list[list[Sample]]:
    """Consecutive runs of samples with the same leg name."""
    runs: list[list[Sample]] = []
    for s in samples:
        if not runs or runs[-1][0].leg != s.leg:
            runs.append([])
        runs[-1].append(s)
    return runs


def leg_figures(samples: Sequence[Sample], t_start: Mapping[str, float] | None = None) -> dict[str, LegFigures]:
    """The figures of every leg in a trace; `t_start` gives when a leg was commanded (default: its first sample)."""
    out: dict[str, LegFigures] = {}
    moved_before = False  # a stop leg's distance counts only after a moving leg
    for run in _legs(samples):
        first, last = run[0], run[-1]
        t0 = (t_start or {}).get(first.leg, first.t)
        speed = math.sqrt(_dot(first.cmd, first.cmd))
        if speed > 0.0:
            unit = (first.cmd[0] / speed, first.cmd[1] / speed, first.cmd[2] / speed)
            along = [_dot(unit, s.vel) for s in run]
            out[first.leg] = LegFigures(
                first.leg,
                speed,
                t63_s=_crossing(run, along, 0.63 * speed, t0),
                t90_s=_crossing(run, along, 0.9 * speed, t0),
                peak_along=max(along),
                end_speed_along=along[-1],
            )
            moved_before = True
        else:
            moved = math.hypot(last.pos[0] - first.pos[0], last.pos[1] - first.pos[1])
            end = math.hypot(last.vel[0], last.vel[1])
            stop = moved if moved_before else None
            out[first.leg] = LegFigures(first.leg, 0.0, end_speed_along=end, stop_distance_m=stop)
    return out


def reference_trace(path: Path) -> list[Sample]:
    """A reference CSV's ground truth in PX4's clock (tb_s), NED."""
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))

    def vec(r: dict[str, str], *keys: str) -> Vec:
        x, y, z = (float(r[k]) for k in keys)
        return (x, y, z)

    return [
        Sample(
            float(r["tb_s"]),
            r["leg"],
            vec(r, "cmd_vn", "cmd_ve", "cmd_vd"),
            vec(r, "truth_vn", "truth_ve", "truth_vd"),
            vec(r, "truth_n", "truth_e", "truth_d"),
        )
        for r in rows
    ]


def load_summary(path: Path) -> dict:
    """The reference summary.json (`median`: per leg, the median figures of the EKF-settings runs)."""
    with path.open(encoding="utf-8") as f:
        data: dict = json.load(f)
    return data


def _rel(ours: float | None, px4: float, tol: float) -> bool:
    return ours is not None and abs(ours - px4) <= tol * abs(px4)


def compare(ours: Mapping[str, LegFigures], median: Mapping[str, Mapping[str, float]]) -> list[Check]:
    """Every figure PX4 has for a leg, held against ours with the tolerances of issue 17."""
    checks: list[Check] = []
    commanded = {leg.name: math.sqrt(_dot(leg.cmd_ned, leg.cmd_ned)) for leg in LEGS}
    for leg, px4 in median.items():
        mine = ours.get(leg)
        for key, tol in (("t63_s", RISE_TOL), ("t90_s", RISE_TOL), ("stop_distance_m", STOP_TOL)):
            if px4.get(key) is not None:
                value = getattr(mine, key) if mine is not None else None
                checks.append(Check(leg, key, value, px4[key], _rel(value, px4[key], tol), f"within {tol:.0%}"))
        if px4.get("peak_along") is not None and commanded.get(leg, 0.0) > 0.0:
            target = px4["peak_along"] / commanded[leg] - 1.0
            over = mine.overshoot() if mine is not None else None
            ok = over is not None and abs(over - target) <= OVERSHOOT_TOL
            checks.append(Check(leg, "overshoot", over, target, ok, f"within {OVERSHOOT_TOL * 100:.0f} pp"))
    return checks
