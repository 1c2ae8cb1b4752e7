"""The companion's configuration file (TOML), validated on load.

One file per drone. Mission, formation and vehicle sections have the same keys as
in scenario files. Errors name the key: `drone.toml: zenoh.listen: ...`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from companion.mission import FormationSpec, MissionSpec, VehicleSpec
from companion.scenario import OriginSpec
from companion.settings import Strict, load_toml_model


class SwarmSection(Strict):
    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    size: int = Field(ge=1, le=64, description="number of drones (formation slots)")


class AutopilotSection(Strict):
    url: str = Field(default="udpin:0.0.0.0:14540", description="pymavlink connection string")
    dialect: Literal["px4", "ardupilot"] = "px4"
    backend: Literal["pymavlink", "mavsdk"] = "pymavlink"
    heartbeat_timeout_s: float = Field(default=3.0, gt=0.0, le=60.0)


class ZenohSection(Strict):
    mode: Literal["peer"] = "peer"
    listen: list[str] = []
    connect: list[str] = []
    multicast_scouting: bool = False
    neighbour_timeout_s: float = Field(default=1.0, gt=0.0, le=60.0)


class ControllerSection(Strict):
    name: str = "prc"
    rate_hz: float = Field(default=10.0, ge=1.0, le=100.0)
    params: dict[str, Any] = {}


class FlightSection(Strict):
    autostart: bool = True
    at_goal: Literal["hold", "land"] = "hold"
    takeoff_timeout_s: float = Field(default=30.0, gt=0.0)


class LogSection(Strict):
    dir: Path = Path("logs")


class CompanionConfig(Strict):
    drone_id: int = Field(ge=0, le=253, description="also this drone's formation slot")
    swarm: SwarmSection
    autopilot: AutopilotSection = AutopilotSection()
    origin: OriginSpec
    zenoh: ZenohSection = ZenohSection()
    mission: MissionSpec
    formation: FormationSpec = FormationSpec()
    vehicle: VehicleSpec = VehicleSpec()
    controller: ControllerSection = ControllerSection()
    flight: FlightSection = FlightSection()
    log: LogSection = LogSection()

    @model_validator(mode="after")
    def _slot_exists(self) -> CompanionConfig:
        if self.drone_id >= self.swarm.size:
            raise ValueError(f"drone_id {self.drone_id} has no formation slot in a swarm of size {self.swarm.size}")
        if self.formation.shape == "custom" and len(self.formation.offsets or []) != self.swarm.size:
            raise ValueError(
                f"formation.offsets has {len(self.formation.offsets or [])} slots for swarm.size = {self.swarm.size}"
            )
        return self


def load_config(path: str | Path) -> CompanionConfig:
    return load_toml_model(CompanionConfig, Path(path))
