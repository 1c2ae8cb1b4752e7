"""The last-resort safety filter between any controller and the autopilot link.

The controller's velocity command is replaced by the nearest horizontal velocity (least
squares) that keeps every barrier: no pair of drones closes below the minimum separation,
no range point comes within r + margin, the geofence keeps the body inside, and the speed
limit holds. Each barrier with margin h > 0 allows an approach speed c(h) from which the
drone still stops in time: told to stop, the autopilot (`companion.control.response`: PX4's velocity
loop, its drag and integrator cancelled by the core's `ResponseShaper`, a lag T of 0.67 s after a
0.15 s delay with PX4's defaults) goes on for the delay and its lag sheds the rest, c tau in all with
tau = delay + T; only above the speed a T whose lag deceleration c / T the braking limit a caps does
(c - a T)^2 / (2 a) add. A barrier already crossed (h < 0) asks for moving back out at -h / tau.

- The barriers are on the estimated position, so they count on the rate it really moves at: the
  reported velocity plus `Observation.drift`, what the position lately did beyond it. PX4 SIH with the
  EKF2 settings: a drone whose estimate said it moved away from passage 1's upper wall at 0.25 m/s
  while its estimated position closed on it at 0.35 m/s went 0.04 m into it.
- The margins grow with the position uncertainty the autopilot reports (`Observation.position_sigma`):
  sigma_k sigma more from walls and the geofence, sigma_k sigma sqrt(2) more between two drones (the
  neighbour's estimate is taken to be as good as this one's), so a wall kept by the estimate is kept by
  the truth too.

- Neighbours share a pair's barrier (reciprocal, as ORCA): each makes half of the change in
  their relative velocity the barrier asks for; when the pair already closes faster than
  allowed, the drone takes it all (the other may not be filtering).
- A neighbour whose companion handed it to its autopilot (not `cooperative`: holding at the goal,
  landing, after an operator's hold) makes no room and brakes now: it is kept where braking at
  `brake_accel` from its last state takes it, and this drone takes the whole change.
- Range points count where they are nearest: a wall's points ahead along it are not in the
  way of a drone flying parallel to it, so only points nearer than the others within
  POINT_WINDOW_RAD of bearing (each wall's foot, a corner) are barriers.
- A neighbour gone silent is kept at its last known state: its autopilot keeps the last
  setpoint for `silent_coast_s` (PX4's COM_OF_LOSS_T), then brakes to a stop, and the
  barrier is widened by a disc growing at `silent_growth` m/s since it was last heard
  (up to `silent_max_growth`).
- A neighbour more than min_separation + vertical_clear above or below (for a silent one: when
  last heard, e.g. landing) is no barrier.
- The vertical speed is bounded apart: within the altitude band and the vertical limit.

Pure (Observation + command in, FilteredCommand out, nothing kept between ticks), so the
daemon, the SIL and the in-process harness run the same filter whatever the controller.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.control.response import PX4_DEFAULT, VelocityResponse
from companion.control.types import NeighbourState, Observation
from companion.geometry import closest_on_edges, inside_any, polygon_edges

SPEED_SIDES = 12  # the horizontal speed disc, as the inscribed polygon (exact within cos(pi/12) = 3.4 %)
FEASIBLE_TOL = 1e-9
RELAX_STEPS = 30
MAX_POINT_ROWS = 24  # the range points whose barriers bind most; the rest are behind them
POINT_WINDOW_RAD = math.radians(15.0)
VERTICAL_RESPONSE_S = 0.3  # PX4's vertical velocity loop is faster: 63 % of an up step in 0.28 s on SIH


@dataclass(frozen=True)
class SafetyEnvelope:
    """The limits the filter keeps; the daemon builds one from `[safety]` and `[vehicle]`."""

    radius: float = 0.2  # body radius r, m
    min_separation: float = 0.5  # centre to centre, m
    obstacle_margin: float = 0.05  # kept beyond r from every range point and the geofence, m
    max_speed: float = 5.0  # horizontal, m/s
    max_vertical_speed: float = 1.5  # m/s
    brake_accel: float = 2.0  # m/s^2
    response: VelocityResponse = PX4_DEFAULT  # the autopilot's velocity loop: how late a command takes hold
    dead_time: float = 0.15  # a tick and the link before a command acts, s
    sigma_k: float = 2.0  # margins grow by this many of the position estimate's reported sigmas
    assumed_sigma: float | None = None  # the sigma to count on instead of the autopilot's report (one known wrong)
    geofence: np.ndarray | None = None  # (k, 2) ENU polygon the body stays inside
    altitude_band: tuple[float, float] | None = None  # (min, max) m
    silent_coast_s: float = 1.0
    silent_growth: float = 0.5  # m/s
    silent_max_growth: float = 1.5  # m: an autopilot that lost its companion holds position, it does not wander
    vertical_clear: float = 1.0  # m beyond min_separation: a neighbour so far above or below is no barrier

    @property
    def latency(self) -> float:
        """The horizontal response time the barriers count on, s."""
        return self.response.latency


@dataclass(frozen=True)
class FilteredCommand:
    velocity: np.ndarray  # (3,) what is sent
    bound: tuple[str, ...]  # the barriers the command would have broken: "neighbour 3", "silent 2", "obstacle", ...

    @property
    def intervened(self) -> bool:
        return bool(self.bound)


def approach_speed(h: np.ndarray | float, brake: float, latency: float, lag: float = 0.0) -> np.ndarray:
    """c(h): the speed towards a barrier h metres away that still stops before it (negative: move out).

    Told to stop, the vehicle goes on for the delay (latency - lag) and its first-order lag then sheds the speed
    by itself: c latency in all, no braking phase on top. Only where the lag's first deceleration c / lag would
    exceed `brake` (c above brake lag) does braking at `brake` add (c - brake lag)^2 / (2 brake). lag 0 is a pure
    delay of `latency` then braking at `brake`: c latency + c^2 / (2 brake)."""
    h = np.asarray(h, dtype=float)
    ahead = np.maximum(h, 0.0)
    knee = brake * lag  # the fastest speed the lag sheds within the brake limit
    beyond = np.maximum(ahead - latency * knee, 0.0)
    fast = knee - brake * latency + np.sqrt((brake * latency) ** 2 + 2.0 * brake * beyond)
    inside = np.where(ahead <= latency * knee, ahead / max(latency, 1e-3), fast)
    return np.where(h >= 0.0, inside, h / max(latency, 1e-3))


def after_momentum(h: np.ndarray, closing_now: np.ndarray, env: SafetyEnvelope) -> np.ndarray:
    """The margin left once the present closing speed has carried the drone through the dead time: a barrier
    is judged from where the drone will be when a new command starts to act (c(h) covers the response)."""
    return h - np.maximum(closing_now, 0.0) * env.dead_time


def silent_state(s: NeighbourState, t: float, coast_s: float, brake: float) -> tuple[np.ndarray, np.ndarray]:
    """Where a neighbour last heard at s.t is now, and its velocity, (2,) each: coasting, then braking to a stop."""
    p, v = np.asarray(s.position, dtype=float)[:2], np.asarray(s.velocity, dtype=float)[:2]
    age = max(t - s.t, 0.0)
    coast = min(age, coast_s)
    p = p + v * coast
    speed = float(np.hypot(*v))
    if age <= coast_s or speed < 1e-9:
        return p, v if age <= coast_s else np.zeros(2)
    braking = min(age - coast_s, speed / brake)
    left = speed - brake * braking
    p = p + v / speed * (speed * braking - 0.5 * brake * braking * braking)
    return p, v / speed * left


class SafetyFilter:
    def __init__(self, envelope: SafetyEnvelope) -> None:
        self.env = envelope
        fence = envelope.geofence
        self._fence = (fence, polygon_edges([fence])) if fence is not None else None  # polygon, its edges
        angles = np.arange(SPEED_SIDES) * 2.0 * math.pi / SPEED_SIDES
        # -u.v >= -vmax cos(pi/K): inside the polygon inscribed in the speed disc
        self._speed_a = -np.column_stack([np.cos(angles), np.sin(angles)])
        self._speed_b = np.full(SPEED_SIDES, -envelope.max_speed * math.cos(math.pi / SPEED_SIDES))

    def apply(self, obs: Observation, command: np.ndarray, silent: Sequence[NeighbourState] = ()) -> FilteredCommand:
        cmd = np.asarray(command, dtype=float).reshape(3)
        if not np.all(np.isfinite(cmd)):
            cmd = np.zeros(3)
        p = np.asarray(obs.position, dtype=float)
        rows, labels = self._barriers(obs, p, silent)
        v0 = cmd[:2]
        bound = [labels[k] for k in np.flatnonzero(rows[0] @ v0 < rows[1] - 1e-6)]  # the speed rows always there
        vxy = v0 if not bound else self._nearest(v0, *rows, labels)
        vz, z_bound = self._vertical(float(cmd[2]), float(p[2]))
        if z_bound:
            bound.append(z_bound)
        return FilteredCommand(np.array([vxy[0], vxy[1], vz]), tuple(dict.fromkeys(bound)))

    # -- the barriers ---------------------------------------------------------------------

    def _barriers(
        self, obs: Observation, p: np.ndarray, silent: Sequence[NeighbourState]
    ) -> tuple[tuple[np.ndarray, np.ndarray], list[str]]:
        """The barrier rows a.v >= b (only those the speed limit does not already make redundant), labelled."""
        env = self.env
        A, b, labels = [], [], []
        drift = np.asarray(obs.drift, dtype=float)[:2]
        v_own = np.asarray(obs.velocity, dtype=float)[:2] + drift  # how fast the position the barriers use moves

        def add(normals: np.ndarray, lower: np.ndarray, label: str) -> None:
            """Rows on the position's rate: on the command that is n.v >= lower - n.drift."""
            lower = lower - normals @ drift
            keep = lower > -env.max_speed
            A.append(normals[keep])
            b.append(lower[keep])
            labels.extend([label] * int(keep.sum()))

        def speed(n: np.ndarray, h: np.ndarray, v_other: np.ndarray) -> np.ndarray:
            """c for barriers along n with margins h, closing now at -n.(v_own - v_other)."""
            closing = -(n @ v_own) + n @ v_other
            c = approach_speed(after_momentum(h, closing, env), env.brake_accel, env.latency, env.response.lag)
            # closing faster than allowed (a gust, a lagging response): ask for as much less again
            return c - np.maximum(closing - c, 0.0)

        def level(states: Sequence[NeighbourState]) -> list[NeighbourState]:
            return [s for s in states if abs(float(s.position[2]) - p[2]) <= env.min_separation + env.vertical_clear]

        sigma = env.sigma_k * obs.position_sigma if obs.position_sigma > 0.0 else 0.0  # (NaN: the link drops it)
        pair = env.min_separation + sigma * math.sqrt(2.0)
        wall = env.radius + env.obstacle_margin + sigma
        cooperating = [s for s in obs.neighbours if s.cooperative]
        for s in level(cooperating):
            n, h = _away(p[:2], np.asarray(s.position_at(obs.t), dtype=float)[None, :2], pair)
            v_j = np.asarray(s.velocity, dtype=float)[:2]
            c = speed(n, h, v_j)
            add(n, np.maximum(0.5 * (n @ v_own + n @ v_j - c), n @ v_j - c), f"neighbour {s.drone_id}")
        for s in level([s for s in obs.neighbours if not s.cooperative]):
            q, v_q = silent_state(s, obs.t, 0.0, env.brake_accel)  # its autopilot brakes from its last state
            n, h = _away(p[:2], q[None], pair)
            add(n, n @ v_q - speed(n, h, v_q), f"neighbour {s.drone_id}")
        for s in level(silent):
            q, v_q = silent_state(s, obs.t, env.silent_coast_s, env.brake_accel)
            grown = min(env.silent_growth * max(obs.t - s.t, 0.0), env.silent_max_growth)
            n, h = _away(p[:2], q[None], pair + grown)
            add(n, n @ v_q - speed(n, h, v_q), f"silent {s.drone_id}")
        pts = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
        pts = nearest_in_bearing(p[:2], pts[np.all(np.isfinite(pts), axis=1)], POINT_WINDOW_RAD)
        if len(pts):
            n, h = _away(p[:2], pts, wall)
            lower = -speed(n, h, np.zeros(2))
            top = np.argsort(lower)[-MAX_POINT_ROWS:]
            add(n[top], lower[top], "obstacle")
        if self._fence is not None:
            polygon, edges = self._fence
            q = closest_on_edges(p[None, :2], edges)[0]
            inside = bool(inside_any(p[None, :2], [polygon])[0])
            n, h = _away(p[:2], q, wall)
            if not inside:  # beyond the fence: the way back is towards it
                n, h = -n, -(h + 2.0 * wall)
            add(n, -speed(n, h, np.zeros(2)), "geofence")
        A.append(self._speed_a)
        b.append(self._speed_b)
        labels.extend(["speed"] * SPEED_SIDES)
        return (np.vstack(A), np.concatenate(b)), labels

    def _vertical(self, vz: float, z: float) -> tuple[float, str | None]:
        """vz within the band's barriers (a way back when outside it), then within the vertical limit."""
        env = self.env
        out = vz
        if env.altitude_band is not None:
            z_min, z_max = env.altitude_band
            out = min(out, float(approach_speed(z_max - z, env.brake_accel, VERTICAL_RESPONSE_S)))
            out = max(out, -float(approach_speed(z - z_min, env.brake_accel, VERTICAL_RESPONSE_S)))
        out = min(max(out, -env.max_vertical_speed), env.max_vertical_speed)
        return out, ("vertical" if abs(out - vz) > 1e-9 else None)

    # -- the projection -------------------------------------------------------------------

    def _nearest(self, v0: np.ndarray, A: np.ndarray, b: np.ndarray, labels: Sequence[str]) -> np.ndarray:
        """argmin |v - v0| over A v >= b; when no v keeps every barrier, the neighbours' barriers are relaxed
        first, by the least common amount that admits one (found by bisection), and only if that cannot do
        the walls' and the fence's too (never the speed limit). A neighbour runs its own filter and makes room; a
        wall does not (as ORCA keeps obstacles hard and relaxes agents): relaxing all alike let a drone boxed
        in by two neighbours in passage 1's funnel 0.07 m into the wall (swarm-sim, 5 drones, rtk)."""
        v = _nearest_feasible(v0, A, b)
        if v is not None:
            return v
        barrier = np.arange(len(b)) < len(b) - SPEED_SIDES
        agents = barrier & np.array([label.startswith(("neighbour", "silent")) for label in labels])
        if agents.any():
            # relaxed by their b plus the speed limit, the neighbours' rows bind no velocity the speed rows allow
            v = _relaxed(v0, A, b, agents, float(b[agents].max()) + self.env.max_speed + 1e-6)
            if v is not None:
                return v
        hi = max(float(b[barrier].max(initial=0.0)), 0.0) + 1e-6  # at hi, v = 0 keeps every row
        v = _relaxed(v0, A, b, barrier, hi)
        return v if v is not None else np.zeros(2)  # (v = 0 keeps every row at hi: not reached)


def nearest_in_bearing(p: np.ndarray, pts: np.ndarray, window: float) -> np.ndarray:
    """The points no nearer point sees within `window` rad of bearing from p: each surface's closest points."""
    if len(pts) < 2:
        return pts
    d = pts - p
    bearing, dist = np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1])
    gap = np.abs((bearing[:, None] - bearing[None, :] + math.pi) % (2.0 * math.pi) - math.pi)
    nearer = (gap <= window) & (dist[None, :] < dist[:, None] - 1e-9)
    return pts[~nearer.any(axis=1)]


def _away(p: np.ndarray, q: np.ndarray, keep: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors from each (m, 2) point q to p, and the margins |p - q| - keep."""
    d = p[None, :] - q
    dist = np.hypot(d[:, 0], d[:, 1])
    n = np.where(dist[:, None] > 1e-9, d / np.maximum(dist, 1e-9)[:, None], np.array([1.0, 0.0]))
    return n, dist - keep


def _relaxed(v0: np.ndarray, A: np.ndarray, b: np.ndarray, soft: np.ndarray, hi: float) -> np.ndarray | None:
    """The nearest v to v0 with the `soft` rows relaxed by the least common amount up to `hi` that admits one
    (bisection), or None if even `hi` does not."""
    best = _nearest_feasible(v0, A, b - hi * soft)
    if best is None:
        return None
    lo = 0.0
    for _ in range(RELAX_STEPS):
        mid = 0.5 * (lo + hi)
        v = _nearest_feasible(v0, A, b - mid * soft)
        if v is None:
            lo = mid
        else:
            hi, best = mid, v
    return best


def _nearest_feasible(v0: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """The exact 2-D QP argmin |v - v0| s.t. A v >= b, or None if infeasible.

    In the plane the optimum is v0, v0 projected on one constraint line, or a vertex where two
    lines cross; all candidates are tried at once and the nearest feasible one kept."""
    norms = np.maximum((A * A).sum(axis=1), 1e-12)
    proj = v0 + ((b - A @ v0) / norms)[:, None] * A
    i, j = np.triu_indices(len(b), 1)
    det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
    ok = np.abs(det) > 1e-12
    i, j, det = i[ok], j[ok], det[ok]
    verts = np.column_stack([(b[i] * A[j, 1] - b[j] * A[i, 1]) / det, (A[i, 0] * b[j] - A[j, 0] * b[i]) / det])
    cands = np.vstack([v0[None], proj, verts])
    feasible = np.all(cands @ A.T >= b - FEASIBLE_TOL - 1e-9 * np.abs(b), axis=1)
    if not feasible.any():
        return None
    cands = cands[feasible]
    return cands[int(np.argmin(((cands - v0) ** 2).sum(axis=1)))]
