"""Scenario files (TOML, `configs/scenarios/`): a world and a mission, as data.

A scenario gives the obstacles (closed polygons in ENU metres), the mission, the
formation, the vehicles and how the swarm starts. The simulator, the SIL launcher
and the in-process harnesses all read scenarios through `load_scenario`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from companion.control.formation import formation_offsets, nearest_slots
from companion.errors import UserError
from companion.mission import FormationSpec, MissionSpec, Vec2, VehicleSpec
from companion.settings import KeyProblem, Strict, load_toml_model, parse_model

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "configs" / "scenarios"
DEFAULT_SCENARIO = SCENARIO_DIR / "thesis-passage-1.toml"

# Drones never start closer than this to each other (takeoff needs room), metres.
MIN_START_GAP = 1.0


class OriginSpec(Strict):
    lat_deg: float = Field(default=47.397742, ge=-90.0, le=90.0)
    lon_deg: float = Field(default=8.545594, ge=-180.0, le=180.0)
    alt_m: float = Field(default=488.0, ge=-500.0, le=9000.0)


class SwarmSpec(Strict):
    drones: int = Field(default=5, ge=1, le=64)
    start_center: Vec2 = (0.0, 0.0)
    start_spread: float = Field(default=1.5, ge=0.0, le=1000.0)
    seed: int = Field(default=1, ge=0, description="of the random starts")
    start_positions: list[Vec2] | None = Field(default=None, description="explicit starts, one per drone")
    slot_assignment: Literal["nearest", "by_id"] = Field(
        default="nearest",
        description="nearest: the slots closest to the starts (least total squared way); by_id: drone i in slot i",
    )


class WindSpec(Strict):
    """Read by the simulator only (a real drone meets the real wind)."""

    speed: float = Field(default=0.0, ge=0.0, le=25.0, description="steady wind, m/s")
    from_deg: float = Field(default=0.0, ge=0.0, le=360.0, description="where it blows from: 0 north, 90 east")
    turbulence: Literal["none", "light", "moderate", "severe"] = "none"


class PositioningSpec(Strict):
    """How well the vehicles know where they are: the simulator and the evaluation plants report their
    position with this grade's estimate error (sim_bridge.sim.estimate); scoring stays on the truth."""

    grade: Literal["rtk", "gps", "gps-stock", "ideal"] = Field(
        default="rtk",
        description="rtk: centimetres (an RTK fix); gps: PX4 on a plain GNSS fix (p95 0.13 m); "
        "gps-stock: PX4 SIH with stock EKF2 noise (p95 ~0.5 m); ideal: no error (geometry tests)",
    )


class ObstacleSpec(Strict):
    polygon: list[Vec2]

    @field_validator("polygon")
    @classmethod
    def _polygon(cls, v: list[Vec2]) -> list[Vec2]:
        if len(v) < 3:
            raise ValueError("a polygon needs at least 3 [x, y] vertices")
        if not np.all(np.isfinite(np.array(v))):
            raise ValueError("vertices must be finite numbers")
        return v


class Scenario(Strict):
    name: str = Field(min_length=1)
    description: str = ""
    origin: OriginSpec = OriginSpec()
    mission: MissionSpec
    formation: FormationSpec = FormationSpec()
    vehicle: VehicleSpec = VehicleSpec()
    swarm: SwarmSpec = SwarmSpec()
    obstacles: list[ObstacleSpec] = []
    wind: WindSpec = WindSpec()
    positioning: PositioningSpec = PositioningSpec()

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        n = self.swarm.drones
        counts = {
            "formation.offsets": len(self.formation.offsets or []) if self.formation.shape == "custom" else n,
            "swarm.start_positions": n if self.swarm.start_positions is None else len(self.swarm.start_positions),
            "formation.slots": n if self.formation.slots is None else len(self.formation.slots),
        }
        for key, count in counts.items():
            if count != n:
                raise KeyProblem(key, f"{count} entries for swarm.drones = {n} (one per drone)")
        return self

    def with_drones(self, n: int) -> Scenario:
        """The same scenario flown by n drones (custom shapes, explicit slots and starts must match)."""
        data = self.model_dump()
        data["swarm"]["drones"] = n
        return parse_model(Scenario, data, f"{self.name} with {n} drones")

    def with_positioning(self, grade: str | None) -> Scenario:
        """The same scenario at positioning `grade` (None: as declared), e.g. from a --positioning flag."""
        if grade is None:
            return self
        data = self.model_dump()
        data["positioning"]["grade"] = grade
        return parse_model(Scenario, data, f"--positioning {grade}")

    def polygons(self) -> list[np.ndarray]:
        return [np.array(o.polygon, dtype=float) for o in self.obstacles]

    def planned_formation(self) -> FormationSpec:
        """The formation as flown: its slots given, or assigned from the starts (swarm.slot_assignment)."""
        if self.formation.slots is not None or self.swarm.slot_assignment == "by_id":
            return self.formation
        slots = nearest_slots(self.start_positions(), self.formation, np.asarray(self.mission.u_ref))
        return self.formation.model_copy(update={"slots": slots})

    def offsets(self) -> np.ndarray:
        """(n, 2) [forward, left] offsets of each drone's slot, row i drone i's."""
        return formation_offsets(self.planned_formation(), self.swarm.drones)

    def start_positions(self) -> np.ndarray:
        """(n, 2) ENU start points: explicit, or seeded random within start_spread, kept apart."""
        if self.swarm.start_positions is not None:
            return np.array(self.swarm.start_positions, dtype=float)
        rng = np.random.default_rng(self.swarm.seed)
        centre = np.array(self.swarm.start_center, dtype=float)
        n = self.swarm.drones
        for spread in self.swarm.start_spread * np.array([1.0, 1.25, 1.5, 2.0, 3.0]) + 1e-9:
            pts: list[np.ndarray] = []
            for _ in range(200 * n):
                r = spread * np.sqrt(rng.uniform())
                a = rng.uniform(0.0, 2.0 * np.pi)
                p = centre + r * np.array([np.cos(a), np.sin(a)])
                if all(np.linalg.norm(p - q) >= MIN_START_GAP for q in pts):
                    pts.append(p)
                    if len(pts) == n:
                        return np.array(pts)
        # the spread cannot hold n drones: fall back to a grid around the centre
        side = int(np.ceil(np.sqrt(n)))
        grid = [centre + MIN_START_GAP * np.array([i % side, i // side]) for i in range(n)]
        return np.array(grid) - (np.mean(grid, axis=0) - centre)


def resolve_scenario(arg: str | None) -> Path:
    """A scenario file, or the bundled scenario of that name (None: the default one)."""
    if arg is None:
        return DEFAULT_SCENARIO
    path = Path(arg)
    if path.exists():
        return path
    bundled = SCENARIO_DIR / f"{arg}.toml"
    if bundled.exists():
        return bundled
    names = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
    raise UserError(f"scenario {arg!r}: no such file or bundled scenario (bundled: {names})")


def load_scenario(path: str | Path) -> Scenario:
    return load_toml_model(Scenario, Path(path))
