"""The companion's own failsafes, as one pure check per tick: what to do when something is wrong.

The autopilot's failsafes (offboard loss, its battery and geofence actions, RC) always win:
the daemon stops commanding the moment the vehicle leaves the flying mode. These are the
companion's, checked while it flies the mission, in order of severity:
- battery below the configured floor -> land or RTL (per config), hands off;
- geofence or altitude band left -> hold, hands off;
- the controller failing or overrunning its tick -> brake at once (the command is replaced by
  a stop), hold if it lasts longer than the configured time;
- every neighbour lost (after having had some) -> hold, or continue alone (per config);
- the passage ahead narrower than one drone needs with its position uncertainty (its body, the
  filter's margin and sigma_k reported sigmas on each side) -> wait before it: a gap the estimate says
  fits may not fit the truth, and a drone that squeezed in would trust walls it cannot place; and a
  neighbour waiting so -> wait too: the swarm stops together (the harness at gps-stock: drones pressing
  on into waiting ones pushed them 4 m on into passage 1's funnel, and one into its wall).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.geometry import inside_any


@dataclass(frozen=True)
class SafetyLimits:
    geofence: np.ndarray | None  # (k, 2) ENU polygon, None: no fence
    min_altitude_m: float
    max_altitude_m: float
    battery_min_pct: float
    on_low_battery: str  # "land" | "rtl"
    on_neighbours_lost: str  # "hold" | "continue"
    controller_fail_hold_s: float


@dataclass(frozen=True)
class Action:
    kind: str  # "land", "rtl", "hold" (hands off after it), "wait" (hold in offboard) or "brake" (this tick's command)
    why: str


BRAKE = "brake"
WAIT = "wait"
NARROW_GAP = "passage ahead too narrow:"  # the start of a narrow-gap wait's reason (the SIL's metrics look for it)


class Failsafes:
    """Remembers what needs time (how long the controller has been failing, whether neighbours were seen)."""

    def __init__(self, limits: SafetyLimits, swarm_size: int) -> None:
        self.limits = limits
        self.swarm_size = swarm_size
        self._failing_since: float | None = None
        self._had_neighbours = False

    def check(
        self,
        now: float,
        position: np.ndarray,
        battery_pct: float | None,
        neighbours: int,
        controller_ok: bool,
        gap: tuple[float, float] | None = None,
        waiting: tuple[int, ...] = (),
    ) -> Action | None:
        """`gap`: the passage width ahead and the width this drone needs to pass it, m (None: no passage);
        `waiting`: the neighbours waiting before a passage too narrow for them."""
        lim = self.limits
        if battery_pct is not None and battery_pct < lim.battery_min_pct:
            return Action(lim.on_low_battery, f"battery {battery_pct:.0f} % below {lim.battery_min_pct:g} %")
        if lim.geofence is not None and not inside_any(position[None, :2], [lim.geofence])[0]:
            return Action("hold", f"geofence left at ({position[0]:.1f}, {position[1]:.1f})")
        if not lim.min_altitude_m <= position[2] <= lim.max_altitude_m:
            band = f"{lim.min_altitude_m:g}..{lim.max_altitude_m:g} m"
            return Action("hold", f"altitude {position[2]:.1f} m outside {band}")
        if controller_ok:
            self._failing_since = None
        else:
            self._failing_since = now if self._failing_since is None else self._failing_since
            if now - self._failing_since > lim.controller_fail_hold_s:
                return Action("hold", f"controller failing for {now - self._failing_since:.1f} s")
            return Action(BRAKE, "controller failed or overran: braking")
        if gap is not None and gap[0] < gap[1]:
            return Action(
                WAIT, f"{NARROW_GAP} {gap[0]:.2f} m wide, {gap[1]:.2f} m needed with the position uncertainty"
            )
        if waiting:
            return Action(WAIT, f"{NARROW_GAP} drone {', '.join(map(str, waiting))} waiting before it")
        self._had_neighbours |= neighbours > 0
        if self.swarm_size > 1 and self._had_neighbours and neighbours == 0 and lim.on_neighbours_lost == "hold":
            return Action("hold", "every neighbour lost")
        return None
