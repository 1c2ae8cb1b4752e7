"""Formation scale kappa and mode from the estimated passage width (DESIGN.md section 5).

The law, for passage width w_e, formation width w_f, body radius r and lambda > 2:
    kappa = 1                  when w_e >= w_f + 2r          (the formation fits)
    kappa = (w_e - 2r) / w_f   while lambda*r < w_e < w_f + 2r (shrink)
    tailgating (kappa = 0)     when w_e <= lambda*r          (single file)
No width estimate (a side of the passage not seen) counts as an unbounded width.

A lidar width is noisy (beam spacing, range noise, the nearest point hopping between
beams), so the raw law would flip modes every tick near lambda*r. What we chose:
- Enter tailgating at once when w_e <= lambda*r: going single file is the safe move
  and a late switch is what hits walls.
- Leave tailgating only after w_e > lambda*r + exit_band (0.4 m = 2r: more than the
  noise of a 5-degree scan at 3 m, 0.26 m) has held for exit_hold_s (0.5 s, five
  ticks at 10 Hz), so a single wide reading inside a choke does not re-form.
- kappa drops to a smaller target at once (the shape must fit now) but grows at no
  more than kappa_rise_rate (0.5 /s). A noisy width then gives the lower envelope
  of the law, which is the conservative side, and regrowth is smooth.
- On leaving tailgating kappa restarts at the law value, not at 0: a formation with
  kappa near 0 pulls every drone onto one point.
- A controller may set a kappa floor: below it the shrunk shape's nearest slots are closer
  than the controller keeps drones apart, so the drone goes single file there instead. The
  thesis' pentagon never reaches it before lambda*r; a ring of 15 at a 4 m wide passage
  mouth would (kappa 0.53, 0.75 m gaps) and the swarm stalled there, packed against the walls.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import Field

from companion.control.behaviours import AltitudeHold
from companion.control.types import Mode
from companion.control.width import WidthParams


@dataclass(frozen=True)
class ReconfigParams:
    lam: float = 12.0  # tailgating at or below lam * r
    exit_band: float = 0.4  # m: leave tailgating above lam * r + exit_band ...
    exit_hold_s: float = 0.5  # ... held this long
    kappa_rise_rate: float = 0.5  # 1/s, kappa's largest growth rate

    def __post_init__(self) -> None:
        if not self.lam > 2.0:
            raise ValueError("lam must be > 2 (a passage narrower than 2r fits no drone)")
        if self.exit_band < 0.0 or self.exit_hold_s < 0.0 or self.kappa_rise_rate <= 0.0:
            raise ValueError("exit_band and exit_hold_s must be >= 0, kappa_rise_rate > 0")


class ReconfigurationTuning(AltitudeHold):
    """The tuning every reconfiguring controller (ERC, PRC) shares: the single-file gap, the mode switch and the
    width's DBSCAN, on top of the altitude hold every controller has."""

    d_ref: float | None = Field(default=None, gt=0.0, description="gap behind the leader in single file, m (5r)")
    lam: float = Field(default=12.0, gt=2.0, description="tailgating when the width <= lam * r")
    exit_band: float = Field(default=0.4, ge=0.0, description="m above lam*r before leaving tailgating")
    exit_hold_s: float = Field(default=0.5, ge=0.0, description="the wide passage must hold this long, s")
    kappa_rise_rate: float = Field(default=0.5, gt=0.0, description="kappa's largest growth rate, 1/s")
    dbscan_eps: float = Field(default=0.4, gt=0.0, description="DBSCAN radius for grouping points, m")
    dbscan_min_samples: int = Field(default=2, ge=1)

    def gap(self, radius: float) -> float:
        return self.d_ref or 5.0 * radius

    def width_params(self) -> WidthParams:
        return WidthParams(eps=self.dbscan_eps, min_samples=self.dbscan_min_samples)

    def reconfig_params(self) -> ReconfigParams:
        return ReconfigParams(self.lam, self.exit_band, self.exit_hold_s, self.kappa_rise_rate)


def kappa_law(width: float | None, formation_width: float, radius: float) -> float:
    """The formation-mode scale for a width (no hysteresis), in [0, 1]."""
    if width is None or formation_width <= 0.0:
        return 1.0
    return min(1.0, max(0.0, (width - 2.0 * radius) / formation_width))


class Reconfiguration:
    """Mode and kappa of one drone, filtered over ticks. Owned by one controller instance."""

    def __init__(
        self, radius: float, formation_width: float, params: ReconfigParams | None = None, kappa_floor: float = 0.0
    ) -> None:
        self.radius = radius
        self.formation_width = formation_width
        self.params = params or ReconfigParams()
        self.kappa_floor = kappa_floor
        self.mode: Mode = "formation"
        self.kappa = 1.0
        self._wide_for = 0.0  # s the width has been above the exit threshold while tailgating

    @property
    def enter_width(self) -> float:
        """lam * r, or wider where the shape shrunk to fit would bring its slots closer than the
        controller keeps drones apart (kappa_floor): a large ring goes single file, not into a crush."""
        return max(self.params.lam * self.radius, self.kappa_floor * self.formation_width + 2.0 * self.radius)

    @property
    def exit_width(self) -> float:
        return self.enter_width + self.params.exit_band

    def update(self, width: float | None, dt: float) -> tuple[Mode, float]:
        """Advance by dt seconds with the latest width estimate (None: no passage seen)."""
        dt = max(0.0, dt)
        w = float("inf") if width is None else width
        if self.mode == "formation":
            if w <= self.enter_width:
                self.mode, self.kappa, self._wide_for = "tailgating", 0.0, 0.0
                return self.mode, self.kappa
            target = kappa_law(width, self.formation_width, self.radius)
            if target < self.kappa:
                self.kappa = target
            else:
                self.kappa = min(target, self.kappa + self.params.kappa_rise_rate * dt)
            return self.mode, self.kappa
        # tailgating
        self._wide_for = self._wide_for + dt if w > self.exit_width else 0.0
        if self._wide_for >= self.params.exit_hold_s and w > self.exit_width:
            self.mode = "formation"
            self.kappa = kappa_law(width, self.formation_width, self.radius)
        return self.mode, self.kappa
