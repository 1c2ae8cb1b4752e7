"""Wire format v1 of the drone state message (see WIRE_FORMAT.md, the normative spec).

Compact, fixed-order, little-endian, naturally aligned: a C struct reader or a
20-line decoder in any language can parse it. Decoding is strict (exact length,
finite numbers, known enum values) and every rejection raises a `WireError`
subclass whose `reason` names the counter the receiver should bump, so a bad
peer is visible in diagnostics instead of crashing or poisoning the controller.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from companion.control.types import Mode, NeighbourState

MAGIC = b"SW"
VERSION = 1
MAX_PAYLOAD_BYTES = 1024
MAX_TRAJECTORY_LEN = 64  # 56 + 64*12 = 824 bytes, comfortably under MAX_PAYLOAD_BYTES

# magic, version, flags, seq, t, drone_id, health, pos xyz, vel xyz, kappa, traj_dt, mode, K, reserved
# (every field naturally aligned, so a packed C struct and an unpacked one agree)
_HEADER = struct.Struct("<2sBBIdHHffffffffBBH")
HEADER_SIZE = _HEADER.size
TRAJECTORY_POINT_SIZE = 12  # 3 x float32
assert HEADER_SIZE == 56

_MODE_TO_CODE: dict[str, int] = {"formation": 0, "tailgating": 1}
_CODE_TO_MODE: dict[int, Mode] = {0: "formation", 1: "tailgating"}
_FLOAT32_MAX = float(np.finfo(np.float32).max)


class Health(enum.IntFlag):
    """Health bits (uint16). Unassigned bits are reserved: senders write 0, receivers ignore them."""

    ARMED = 1 << 0
    OFFBOARD = 1 << 1  # autopilot is in offboard (GUIDED) mode, i.e. following our setpoints
    AUTOPILOT_LINK_OK = 1 << 2  # autopilot heartbeats are fresh
    CONTROLLER_FALLBACK = 1 << 3  # this tick's command is a fallback, not the controller's solution
    IN_MISSION = 1 << 4  # mission started and not finished
    GOAL_REACHED = 1 << 5
    POSITION_OK = 1 << 6  # position is placed in the shared frame (trust it for separation)
    STARTING = 1 << 7  # started, on its way into the mission (arming, taking off, entering offboard): wait for it
    WAITING = 1 << 8  # waiting before a passage too narrow for its position uncertainty: the others wait too


class WireError(ValueError):
    """Base of all decode rejections; `reason` is the receiver's counter name."""

    reason = "malformed"


class MalformedPayload(WireError):
    """Length, enum or number invalid for a v1 message (includes non-finite floats)."""

    reason = "malformed"


class TruncatedPayload(MalformedPayload):
    """Shorter than the header or than the trajectory length it announces (a kind of malformed)."""


class BadMagic(MalformedPayload):
    """Does not start with our magic: garbage, or another protocol on our key (counted as malformed)."""


class ForeignVersion(WireError):
    """Our magic but a format version this build does not speak: a peer on another release.

    Kept apart from malformed so version skew in a fleet is visible as such."""

    reason = "foreign_version"


class OversizedPayload(WireError):
    """More than MAX_PAYLOAD_BYTES, or a trajectory longer than MAX_TRAJECTORY_LEN."""

    reason = "oversized"


class WireEncodeError(ValueError):
    """Our own message cannot be encoded (a bug upstream: non-finite value, id out of range, ...)."""


@dataclass(frozen=True, eq=False)
class StateMessage:
    """One drone's shared state at time t (shared clock, Unix seconds), in the shared ENU frame."""

    drone_id: int
    seq: int
    t: float
    position: np.ndarray  # (3,) m
    velocity: np.ndarray  # (3,) m/s
    mode: Mode = "formation"
    kappa: float = 1.0
    health: int = 0  # Health bits
    trajectory: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (K, 3) at t+(k+1)*dt
    trajectory_dt: float = 0.0

    def to_neighbour(self) -> NeighbourState:
        """The controller's view of this message (drops seq; of health, whether it is in its mission, starting or
        waiting)."""
        return _neighbour(
            self.drone_id,
            self.t,
            self.health,
            np.asarray(self.position, dtype=float).reshape(3),
            np.asarray(self.velocity, dtype=float).reshape(3),
            self.mode,
            float(self.kappa),
            np.asarray(self.trajectory, dtype=float).reshape(-1, 3),
            float(self.trajectory_dt),
        )


def _neighbour(
    drone_id: int,
    t: float,
    health: int,
    position: np.ndarray,
    velocity: np.ndarray,
    mode: Mode,
    kappa: float,
    trajectory: np.ndarray,
    trajectory_dt: float,
) -> NeighbourState:
    h = Health(health & 0xFFFF)
    return NeighbourState(
        drone_id, t, position, velocity, mode, kappa, trajectory, trajectory_dt,
        cooperative=Health.IN_MISSION in h, starting=Health.STARTING in h, waiting=Health.WAITING in h,
    )  # fmt: skip


def encoded_size(trajectory_len: int) -> int:
    """Bytes on the wire for a message with `trajectory_len` predicted points."""
    return HEADER_SIZE + TRAJECTORY_POINT_SIZE * trajectory_len


def _vec3(name: str, value: ArrayLike) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,):
        raise WireEncodeError(f"{name} must have 3 components, got shape {np.shape(value)}")
    return v


def encode_state(msg: StateMessage) -> bytes:
    """Serialize `msg` in format v1. Raises WireEncodeError rather than send something peers will drop."""
    if not 0 <= int(msg.drone_id) <= 0xFFFF:
        raise WireEncodeError(f"drone_id must fit uint16, got {msg.drone_id}")
    if not 0 <= int(msg.seq) <= 0xFFFFFFFF:
        raise WireEncodeError(f"seq must fit uint32, got {msg.seq}")
    if not 0 <= int(msg.health) <= 0xFFFF:
        raise WireEncodeError(f"health must fit uint16, got {msg.health}")
    if msg.mode not in _MODE_TO_CODE:
        raise WireEncodeError(f"mode must be one of {sorted(_MODE_TO_CODE)}, got {msg.mode!r}")
    if not math.isfinite(msg.t):
        raise WireEncodeError(f"t must be finite, got {msg.t!r}")
    pos = _vec3("position", msg.position)
    vel = _vec3("velocity", msg.velocity)
    traj = np.asarray(msg.trajectory, dtype=np.float64)
    if traj.size == 0:
        traj = traj.reshape(0, 3)
    if traj.ndim != 2 or traj.shape[1] != 3:
        raise WireEncodeError(f"trajectory must be (K, 3), got shape {traj.shape}")
    k = traj.shape[0]
    if k > MAX_TRAJECTORY_LEN:
        raise WireEncodeError(f"trajectory has {k} points, at most {MAX_TRAJECTORY_LEN} allowed")
    numbers = np.concatenate((pos, vel, (float(msg.kappa), float(msg.trajectory_dt)), traj.reshape(-1)))
    if not (np.all(np.isfinite(numbers)) and np.all(np.abs(numbers) <= _FLOAT32_MAX)):
        raise WireEncodeError(
            "position, velocity, kappa, trajectory_dt and trajectory must be finite and within float32 range"
        )
    if msg.trajectory_dt < 0.0 or (k > 0 and msg.trajectory_dt <= 0.0):
        raise WireEncodeError(f"trajectory_dt must be > 0 with a trajectory (>= 0 without), got {msg.trajectory_dt}")
    header = _HEADER.pack(
        MAGIC,
        VERSION,
        0,  # flags: none defined in v1
        int(msg.seq),
        float(msg.t),
        int(msg.drone_id),
        int(msg.health),
        *pos.tolist(),
        *vel.tolist(),
        float(msg.kappa),
        float(msg.trajectory_dt),
        _MODE_TO_CODE[msg.mode],
        k,
        0,  # reserved
    )
    return header + traj.astype("<f4").tobytes()


def _decode(data: bytes | bytearray | memoryview) -> tuple:
    """The checked fields of a v1 state message: (drone_id, seq, t, health, (3,) position, (3,) velocity, mode,
    kappa, (K, 3) trajectory, trajectory_dt); a WireError subclass (never anything else) if it is not one."""
    n = len(data)
    if n > MAX_PAYLOAD_BYTES:
        raise OversizedPayload(f"payload of {n} bytes exceeds {MAX_PAYLOAD_BYTES}")
    if n < 3:
        raise TruncatedPayload(f"payload of {n} bytes is shorter than the 3-byte magic and version")
    if bytes(data[0:2]) != MAGIC:
        raise BadMagic(f"magic {bytes(data[0:2])!r} is not {MAGIC!r}")
    if data[2] != VERSION:
        raise ForeignVersion(f"format version {data[2]} is not {VERSION}")
    if n < HEADER_SIZE:
        raise TruncatedPayload(f"payload of {n} bytes is shorter than the {HEADER_SIZE}-byte header")
    (
        _magic,
        _version,
        _flags,
        seq,
        t,
        drone_id,
        health,
        px,
        py,
        pz,
        vx,
        vy,
        vz,
        kappa,
        traj_dt,
        mode_code,
        k,
        _reserved,
    ) = _HEADER.unpack_from(data, 0)
    if k > MAX_TRAJECTORY_LEN:
        raise OversizedPayload(f"trajectory of {k} points exceeds {MAX_TRAJECTORY_LEN}")
    expected = HEADER_SIZE + TRAJECTORY_POINT_SIZE * k
    if n < expected:
        raise TruncatedPayload(f"payload of {n} bytes is shorter than the {expected} its {k}-point trajectory needs")
    if n > expected:
        raise MalformedPayload(f"payload of {n} bytes has {n - expected} trailing bytes after a {k}-point trajectory")
    mode = _CODE_TO_MODE.get(mode_code)
    if mode is None:
        raise MalformedPayload(f"unknown mode code {mode_code}")
    # the float32 fields are at most 3.4e38 each, so their sum overflows only through an inf or a NaN among them
    if not (math.isfinite(t) and math.isfinite(px + py + pz + vx + vy + vz + kappa + traj_dt)):
        raise MalformedPayload("non-finite number in header")
    if traj_dt < 0.0 or (k > 0 and traj_dt <= 0.0):
        raise MalformedPayload(f"trajectory_dt {traj_dt} invalid for a {k}-point trajectory")
    raw = np.frombuffer(data, dtype="<f4", count=3 * k, offset=HEADER_SIZE)
    # Check before widening: casting a signalling NaN warns, and warnings may be errors.
    if not np.isfinite(raw).all():
        raise MalformedPayload("non-finite number in trajectory")
    traj = raw.astype(np.float64).reshape(k, 3)
    return drone_id, seq, t, health, np.array((px, py, pz)), np.array((vx, vy, vz)), mode, kappa, traj, traj_dt


def decode_state(data: bytes | bytearray | memoryview) -> StateMessage:
    """Parse a v1 state message; raise a WireError subclass (never anything else) if it is not one."""
    drone_id, seq, t, health, pos, vel, mode, kappa, traj, traj_dt = _decode(data)
    return StateMessage(
        drone_id=drone_id,
        seq=seq,
        t=t,
        position=pos,
        velocity=vel,
        mode=mode,
        kappa=kappa,
        health=health,
        trajectory=traj,
        trajectory_dt=traj_dt,
    )


def decode_neighbour(data: bytes | bytearray | memoryview) -> tuple[NeighbourState, int]:
    """`decode_state(data).to_neighbour()` and the message's seq, without the StateMessage in between
    (the receive path does this for every neighbour's every message); the same checks and WireErrors."""
    drone_id, seq, t, health, pos, vel, mode, kappa, traj, traj_dt = _decode(data)
    return _neighbour(drone_id, t, health, pos, vel, mode, kappa, traj, traj_dt), seq
