"""The companion's configuration file (TOML), validated on load.

One file per drone, written by hand for a field deployment (`configs/field/`) or by
`swarm-sil` for the simulator. Mission, formation and vehicle sections have the same
keys as in scenario files. Every mistake is one line naming the key:
`drone-0.toml: zenoh.connect.1: not a Zenoh locator (...)`.

Two levels of checks:
- the schema (`CompanionConfig`): types, ranges, forms, cross-checks between keys;
- the host (`check_host`, run by `load_config`): the serial device, the signing key, the TLS
  files and the virtual obstacle file exist and are usable on this computer.

Relative file paths (`autopilot.signing_key`, `zenoh.tls.*`, `zenoh.config_file`, `obstacles.virtual_file`) are
relative to the config file; `log.dir` is relative to the working directory.
"""

from __future__ import annotations

import json
import os
import re
import stat
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tomli_w
from pydantic import AfterValidator, Field, PrivateAttr, ValidationInfo, field_validator, model_validator

from companion.bus.faults import FaultsSection
from companion.errors import UserError
from companion.flight.settings import FlightSection, SafetySection
from companion.frames import GeoOrigin
from companion.geometry import inside_any, polygon_problem
from companion.mission import FormationSpec, MissionSpec, Vec2, VehicleSpec
from companion.scenario import OriginSpec
from companion.settings import KeyProblem, Strict, load_toml_model, parse_model, read_toml

# --- autopilot connection -------------------------------------------------------------

URL_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, or a serial device path such as /dev/ttyAMA0"
STANDARD_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000, 2000000, 3000000)
_HOST = r"(?:[A-Za-z0-9](?:[A-Za-z0-9.-]*[A-Za-z0-9])?|\[[0-9A-Fa-f:.]+\])"
_NET_URL = re.compile(rf"^(udpin|udpout|tcp):({_HOST}):([0-9]{{1,5}})$")
_SERIAL = re.compile(r"^/[^\s,:]+$")


def is_serial_url(url: str) -> bool:
    return bool(_SERIAL.match(url))


class AutopilotSection(Strict):
    url: str = Field(default="udpin:0.0.0.0:14540", description=f"pymavlink connection: {URL_FORMS}")
    baud: int | None = Field(default=None, description="serial only: the autopilot port's baud rate")
    dialect: Literal["px4", "ardupilot"] = "px4"
    backend: Literal["pymavlink", "mavsdk"] = "pymavlink"
    heartbeat_timeout_s: float = Field(default=3.0, gt=0.0, le=60.0)
    signing_key: ConfigPath | None = Field(
        default=None,
        description="MAVLink 2 signing: a file with the 32-byte secret the autopilot has (64 hex digits, or raw)",
    )

    @field_validator("url")
    @classmethod
    def _url(cls, v: str) -> str:
        if is_serial_url(v):
            return v
        if v.startswith("/"):
            raise ValueError("a serial device path has no ',' ':' or spaces; the baud rate goes in autopilot.baud")
        m = _NET_URL.match(v)
        if not m:
            raise ValueError(f"not a MAVLink connection (allowed: {URL_FORMS})")
        if not 1 <= int(m[3]) <= 65535:
            raise ValueError(f"port {int(m[3])} is out of range (allowed: 1 to 65535)")
        return v

    @field_validator("baud")
    @classmethod
    def _baud(cls, v: int | None) -> int | None:
        if v is not None and v not in STANDARD_BAUDS:
            raise ValueError(f"not a standard baud rate (allowed: {', '.join(map(str, STANDARD_BAUDS))})")
        return v

    @model_validator(mode="after")
    def _baud_with_serial(self) -> AutopilotSection:
        if self.is_serial and self.baud is None:
            raise KeyProblem("baud", f"required with the serial autopilot.url {self.url!r} (e.g. 921600, 57600)")
        if not self.is_serial and self.baud is not None:
            raise KeyProblem("baud", f"only used with a serial autopilot.url, not {self.url!r} (remove it)")
        if self.signing_key is not None and self.backend == "mavsdk":
            raise KeyProblem(
                "signing_key",
                "the mavsdk backend cannot sign (mavsdk_server takes no key): use backend = 'pymavlink', or remove it",
            )
        return self

    @property
    def is_serial(self) -> bool:
        return is_serial_url(self.url)


# --- file paths -------------------------------------------------------------------------


def _relative_to_config(v: Path | None, info: ValidationInfo) -> Path | None:
    """A relative path is relative to the config file (when the loader says where that is)."""
    if v is None:
        return None
    v = v.expanduser()
    base = (info.context or {}).get("base_dir")
    return v if v.is_absolute() or base is None else Path(base) / v


ConfigPath = Annotated[Path, AfterValidator(_relative_to_config)]


# --- Zenoh ------------------------------------------------------------------------------

LOCATOR_FORM = "PROTO/HOST:PORT with PROTO tcp, udp, tls or quic, e.g. tcp/192.168.10.11:7447"
_LOCATOR = re.compile(rf"^(tcp|udp|tls|quic)/({_HOST}):([0-9]{{1,5}})$")
_NIC = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")
ZENOH_FILE_SUFFIXES = (".json5", ".json", ".yaml", ".yml")  # what zenoh.Config.from_file documents


def check_locator(v: str) -> str:
    """`v` if it is an endpoint Zenoh can use; a ValueError showing the form if not (Zenoh itself retries bad ones quietly)."""
    m = _LOCATOR.match(v)
    if not m:
        raise ValueError(f"not a Zenoh locator (allowed: {LOCATOR_FORM})")
    if int(m[3]) > 65535:
        raise ValueError(f"port {int(m[3])} is out of range (allowed: 0 to 65535)")
    return v


Locator = Annotated[str, AfterValidator(check_locator)]


class ZenohTls(Strict):
    """TLS for `tls/` and `quic/` endpoints: root_ca alone authenticates the peers; all three is mutual TLS."""

    root_ca: ConfigPath | None = Field(
        default=None, description="CA certificate (PEM) the peers' certificates chain to"
    )
    cert: ConfigPath | None = Field(default=None, description="this drone's certificate (PEM)")
    key: ConfigPath | None = Field(default=None, description="this drone's private key (PEM)")

    @model_validator(mode="after")
    def _pairs(self) -> ZenohTls:
        if self.root_ca is None:
            raise KeyProblem("root_ca", "required in a zenoh.tls section (the CA the peers' certificates chain to)")
        if (self.cert is None) != (self.key is None):
            missing = "key" if self.key is None else "cert"
            raise KeyProblem(missing, "cert and key go together (mutual TLS needs root_ca, cert and key)")
        return self

    @property
    def mutual(self) -> bool:
        return self.cert is not None


class ZenohSection(Strict):
    mode: Literal["peer", "client"] = "peer"
    listen: list[Locator] = []
    connect: list[Locator] = []
    multicast_scouting: bool = False
    multicast_interface: str | None = Field(default=None, description="NIC for scouting, e.g. wlan0 (or 'auto')")
    tls: ZenohTls | None = None
    config_file: ConfigPath | None = Field(
        default=None,
        description="Zenoh's own JSON5 config (e.g. access_control) the session starts from; the keys here win",
    )
    neighbour_timeout_s: float = Field(default=1.0, gt=0.0, le=60.0)
    neighbour_range_m: float | None = Field(
        default=None, gt=0.0, le=10000.0, description="only neighbours this close (3-D) count; unset: all heard"
    )

    @field_validator("config_file")
    @classmethod
    def _zenoh_file(cls, v: Path | None) -> Path | None:
        if v is not None and v.suffix.lower() not in ZENOH_FILE_SUFFIXES:
            raise ValueError(
                f"a Zenoh config file ends in .json5 (or .json, .yaml), got {v.name!r}"
                " (it is Zenoh's own format, not TOML)"
            )
        return v

    @field_validator("multicast_interface")
    @classmethod
    def _nic(cls, v: str | None) -> str | None:
        if v is not None and not _NIC.match(v):
            raise ValueError("not a network interface name (allowed: a NIC name such as wlan0 or eth0, or 'auto')")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> ZenohSection:
        if self.mode == "client" and not self.connect:
            raise KeyProblem("connect", "client mode needs at least one endpoint to connect to (or use mode = 'peer')")
        if self.mode == "client" and self.listen:
            raise KeyProblem("listen", "a client does not listen (leave it empty, or use mode = 'peer')")
        if self.multicast_interface is not None and not self.multicast_scouting:
            raise KeyProblem("multicast_interface", "only used with multicast_scouting = true")
        secure = [e for e in [*self.listen, *self.connect] if e.startswith(("tls/", "quic/"))]
        if secure and self.tls is None:
            raise KeyProblem("tls", f"endpoint {secure[0]} needs [zenoh.tls] root_ca (and cert and key to listen)")
        if self.tls is not None and not secure:
            raise KeyProblem("tls", "set, but no listen or connect endpoint is tls/ or quic/ (the link would be plain)")
        listening = [e for e in self.listen if e.startswith(("tls/", "quic/"))]
        if listening and self.tls is not None and not self.tls.mutual:
            raise KeyProblem("tls.cert", f"required to listen on {listening[0]} (with tls.key)")
        return self


# --- control, flight, obstacles, safety, log ----------------------------------------------


class ControllerSection(Strict):
    name: str = "prc"
    rate_hz: float = Field(default=10.0, ge=1.0, le=50.0, description="control loop rate")
    params: dict[str, Any] = {}

    @model_validator(mode="after")
    def _known(self) -> ControllerSection:
        """What the daemon would refuse at start, refused by check-config too."""
        from companion.control.registry import CONTROLLERS, check_params  # the controllers only when checked

        if self.name not in CONTROLLERS:
            raise KeyProblem("name", f"unknown controller {self.name!r} (allowed: {', '.join(CONTROLLERS)})")
        try:
            check_params(self.name, self.params)
        except ValueError as exc:
            raise KeyProblem("params", str(exc)) from None
        return self


class ObstaclesSection(Strict):
    autopilot: bool = Field(default=True, description="OBSTACLE_DISTANCE from the autopilot (its range sensor)")
    virtual_file: ConfigPath | None = Field(default=None, description="TOML or JSON file of virtual obstacle polygons")


class LogSection(Strict):
    dir: Path = Path("logs")
    tlog: bool = Field(default=False, description="also record the MAVLink traffic as a .tlog")


# --- the file ------------------------------------------------------------------------------


class SwarmSection(Strict):
    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    size: int = Field(ge=1, le=64, description="number of drones (formation slots)")


class CompanionConfig(Strict):
    drone_id: int = Field(
        ge=0, le=253, description="also this drone's formation slot, unless formation.slots assigns another"
    )
    swarm: SwarmSection
    autopilot: AutopilotSection = AutopilotSection()
    origin: OriginSpec
    zenoh: ZenohSection = ZenohSection()
    mission: MissionSpec
    formation: FormationSpec = FormationSpec()
    vehicle: VehicleSpec = VehicleSpec()
    controller: ControllerSection = ControllerSection()
    flight: FlightSection = FlightSection()
    obstacles: ObstaclesSection = ObstaclesSection()
    safety: SafetySection = SafetySection()
    log: LogSection = LogSection()
    faults: FaultsSection = FaultsSection()  # fault-injection flights only (companion.bus.faults)

    _source: str = PrivateAttr(default="config")  # the file it was loaded from, for error lines

    @property
    def source(self) -> str:
        return self._source

    @model_validator(mode="after")
    def _consistent(self) -> CompanionConfig:
        self.check_consistent()
        return self

    def check_consistent(self) -> None:
        """The cross-checks between sections (KeyProblem names the key); also run on an operator's replan."""
        if self.drone_id >= self.swarm.size:
            raise KeyProblem(
                "drone_id",
                f"drone_id {self.drone_id} has no formation slot in a swarm of size {self.swarm.size}"
                f" (allowed: 0 to {self.swarm.size - 1})",
            )
        if self.formation.shape == "custom" and len(self.formation.offsets or []) != self.swarm.size:
            raise KeyProblem(
                "formation.offsets",
                f"{len(self.formation.offsets or [])} slots for swarm.size = {self.swarm.size} (one per drone)",
            )
        if self.formation.slots is not None and len(self.formation.slots) != self.swarm.size:
            raise KeyProblem(
                "formation.slots",
                f"{len(self.formation.slots)} entries for swarm.size = {self.swarm.size} (one slot per drone)",
            )
        s, m = self.safety, self.mission
        if not s.min_altitude_m <= m.altitude <= s.max_altitude_m:
            raise KeyProblem(
                "mission.altitude",
                f"{m.altitude:g} m is outside the safety limits"
                f" (allowed: safety.min_altitude_m {s.min_altitude_m:g} to safety.max_altitude_m {s.max_altitude_m:g})",
            )
        if s.max_speed_mps < m.speed:
            raise KeyProblem(
                "safety.max_speed_mps", f"{s.max_speed_mps:g} m/s is below mission.speed = {m.speed:g} m/s"
            )
        if s.max_speed_mps < self.vehicle.max_speed:
            raise KeyProblem(
                "safety.max_speed_mps",
                f"{s.max_speed_mps:g} m/s is below vehicle.max_speed = {self.vehicle.max_speed:g} m/s,"
                " the controller's own limit (raise it or lower vehicle.max_speed)",
            )
        if s.min_separation_m < 2.0 * self.vehicle.radius:
            raise KeyProblem(
                "safety.min_separation_m",
                f"{s.min_separation_m:g} m lets bodies touch (allowed: at least 2 x vehicle.radius ="
                f" {2.0 * self.vehicle.radius:g} m)",
            )
        if s.geofence is not None and not inside_any(np.zeros((1, 2)), [np.array(s.geofence, float)])[0]:
            raise KeyProblem(
                "safety.geofence",
                "excludes the swarm origin (0, 0), where the swarm starts (the polygon must contain it)",
            )


# --- virtual obstacles ---------------------------------------------------------------------

VIRTUAL_RANGE_M = 5000.0  # a vertex farther than this from the origin is a typo (lat/lon swapped, wrong origin)


class VirtualObstacle(Strict):
    name: str = ""
    polygon: list[Vec2] = Field(description="[x, y] ENU metres (frame enu) or [lat, lon] degrees (frame geodetic)")

    @field_validator("polygon")
    @classmethod
    def _polygon(cls, v: list[Vec2]) -> list[Vec2]:
        if problem := polygon_problem(v, area=False):  # the area once in metres, after the frame conversion
            raise ValueError(problem)
        return v


class VirtualObstacleFile(Strict):
    frame: Literal["enu", "geodetic"] = Field(description="enu: shared-frame metres; geodetic: [lat, lon] degrees")
    description: str = ""
    obstacles: list[VirtualObstacle] = Field(min_length=1)


def _read_obstacle_file(path: Path) -> dict:
    if path.suffix.lower() != ".json":
        return read_toml(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read the file ({exc.__class__.__name__})") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: (top level): must be an object with frame and obstacles")
    return data


def load_virtual_obstacles(cfg: CompanionConfig) -> list[np.ndarray]:
    """The virtual obstacles of `obstacles.virtual_file` as (V, 2) ENU polygons (shared frame, metres)."""
    path = cfg.obstacles.virtual_file
    if path is None:
        return []
    if not path.is_file():
        raise UserError(f"{cfg.source}: obstacles.virtual_file: file not found: {path}")
    spec = parse_model(VirtualObstacleFile, _read_obstacle_file(path), str(path))
    origin = GeoOrigin(cfg.origin.lat_deg, cfg.origin.lon_deg, cfg.origin.alt_m)
    polygons = []
    for i, obstacle in enumerate(spec.obstacles):
        pts = []
        for j, (a, b) in enumerate(obstacle.polygon):
            where = f"{path}: obstacles.{i}.polygon.{j}"
            if spec.frame == "geodetic":
                if not (-90.0 <= a <= 90.0 and -180.0 <= b <= 180.0):
                    raise UserError(f"{where}: not a [lat, lon] pair in degrees (got [{a}, {b}])")
                pts.append(origin.to_enu(a, b, origin.alt_m)[:2])
            else:
                pts.append(np.array([a, b], dtype=float))
            if (d := float(np.hypot(*pts[-1]))) > VIRTUAL_RANGE_M:
                raise UserError(
                    f"{where}: {d / 1000.0:.1f} km from the swarm origin (allowed: within"
                    f" {VIRTUAL_RANGE_M / 1000.0:g} km; is the origin right, are lat and lon swapped?)"
                )
        if problem := polygon_problem(np.array(pts)):
            raise UserError(f"{path}: obstacles.{i}.polygon: {problem}")
        polygons.append(np.array(pts))
    return polygons


# --- loading ----------------------------------------------------------------------------------


def check_host(cfg: CompanionConfig) -> None:
    """What the schema cannot know: the serial device, the TLS and Zenoh files and the virtual obstacles on this computer."""
    ap = cfg.autopilot
    if ap.is_serial:
        try:
            mode = os.stat(ap.url).st_mode
        except FileNotFoundError:
            raise UserError(
                f"{cfg.source}: autopilot.url: serial device {ap.url} does not exist"
                " (is the autopilot connected? see ls /dev/serial/by-id/)"
            ) from None
        except OSError as exc:
            raise UserError(f"{cfg.source}: autopilot.url: cannot use {ap.url} ({exc.strerror})") from None
        if not stat.S_ISCHR(mode):
            raise UserError(f"{cfg.source}: autopilot.url: {ap.url} is not a serial device (not a character device)")
        if not os.access(ap.url, os.R_OK | os.W_OK):
            raise UserError(
                f"{cfg.source}: autopilot.url: no permission to open {ap.url} (add the user to the dialout group)"
            )
    if ap.signing_key is not None:
        from companion.link.signing import SigningKeyError, read_key  # pymavlink only when signing

        try:
            read_key(ap.signing_key)
        except SigningKeyError as exc:
            raise UserError(f"{cfg.source}: autopilot.signing_key: {exc}") from None
    tls = cfg.zenoh.tls
    if tls is not None:
        for key in ("root_ca", "cert", "key"):
            p = getattr(tls, key)
            if p is not None and not p.is_file():
                raise UserError(f"{cfg.source}: zenoh.tls.{key}: file not found: {p}")
    if (zfile := cfg.zenoh.config_file) is not None:
        if not zfile.is_file():
            raise UserError(f"{cfg.source}: zenoh.config_file: file not found: {zfile}")
        from companion.bus.zenoh_bus import ZenohFileError, check_zenoh_file  # zenoh only when a file is named

        try:
            check_zenoh_file(zfile)
        except ZenohFileError as exc:
            raise UserError(f"{cfg.source}: zenoh.config_file: zenoh cannot use {zfile}: {exc.reason}") from None
    load_virtual_obstacles(cfg)


def load_config(path: str | Path, host_checks: bool = True) -> CompanionConfig:
    """Load and validate a config; `host_checks` also checks the devices and files it names on this computer."""
    path = Path(path)
    cfg = load_toml_model(CompanionConfig, path, context={"base_dir": path.resolve().parent})
    cfg._source = str(path)
    if host_checks:
        check_host(cfg)
    return cfg


def _toml_key(k: str) -> str:
    return tomli_w.dumps({k: 0}).rsplit(" = ", 1)[0]


def _toml_value(v: Any) -> str:
    """One value on one line (tomli_w spreads every array over many lines)."""
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return tomli_w.dumps({"v": v})[len("v = ") :].rstrip("\n")


def _toml_table(data: dict, prefix: str) -> list[str]:
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            name = prefix + _toml_key(k)
            lines += ["", f"[{name}]", *_toml_table(v, name + ".")]
    return lines


def resolved_toml(cfg: CompanionConfig) -> str:
    """The configuration with every default filled in, as TOML (it loads back to the same configuration)."""
    return "\n".join(_toml_table(cfg.model_dump(mode="json", exclude_none=True), "")) + "\n"
