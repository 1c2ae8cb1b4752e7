"""Formation shapes: slot offsets delta_i in the travel frame, and their rotation into ENU.

Offsets are [forward, left] metres, forward along u_ref. They are centred on their
mean, so the formation centre is the swarm's centroid.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from companion.mission import FormationSpec

# The authors' 5-drone V has arms that go back 1 m for every 0.5 m sideways.
_V_HALF_ANGLE = math.atan2(0.5, 1.0)


def formation_offsets(spec: FormationSpec, n: int) -> np.ndarray:
    """(n, 2) offsets [forward, left] of n drones' slots, centred; row i is drone i's (spec.slots)."""
    if n < 1:
        raise ValueError("a formation needs at least one drone")
    if spec.slots is not None and len(spec.slots) != n:
        raise ValueError(f"formation.slots has {len(spec.slots)} entries for {n} drones")
    k = np.arange(n)
    if spec.shape == "custom":
        assert spec.offsets is not None
        if len(spec.offsets) != n:
            raise ValueError(f"formation.offsets has {len(spec.offsets)} slots for {n} drones")
        raw = np.array(spec.offsets, dtype=float)
    elif spec.shape == "pentagon":
        # a regular n-gon of circumradius `spacing`, slot 0 at the front (the thesis' polygon); beyond five
        # slots the ring grows so neighbouring slots stay as far apart as the pentagon's (at 20 drones a
        # 1.2 m ring put them 0.38 m apart, inside two bodies, and the swarm-size sweep could not fly)
        radius = spec.spacing * (math.sin(math.pi / 5.0) / math.sin(math.pi / n) if n > 5 else 1.0)
        ang = 2.0 * math.pi * k / n
        raw = radius * np.column_stack([np.cos(ang), np.sin(ang)]) if n > 1 else np.zeros((1, 2))
    elif spec.shape == "v":
        row = np.ceil(k / 2.0)
        side = np.where(k % 2 == 1, 1.0, -1.0)
        raw = np.column_stack(
            [-row * spec.spacing * math.cos(_V_HALF_ANGLE), side * row * spec.spacing * math.sin(_V_HALF_ANGLE)]
        )
    else:  # line abreast is useless in a passage; "line" is single file along u_ref
        raw = np.column_stack([-k * spec.spacing, np.zeros(n)])
    raw = raw - raw.mean(axis=0)
    return raw if spec.slots is None else raw[np.asarray(spec.slots)]


def nearest_slots(starts: np.ndarray, spec: FormationSpec, u_ref: np.ndarray) -> list[int]:
    """The slot of each drone that makes the swarm's total squared way from its starts to the
    formation (centred on the starts' centroid) shortest: from random starts, drone i flying
    slot i crosses the swarm; this way each drone takes a slot on its own side."""
    pts = np.asarray(starts, dtype=float)[:, :2]
    slots = offsets_enu(formation_offsets(spec.model_copy(update={"slots": None}), len(pts)), u_ref)
    rel = pts - pts.mean(axis=0)
    drones, chosen = linear_sum_assignment(((rel[:, None, :] - slots[None]) ** 2).sum(axis=2))
    return [int(c) for _, c in sorted(zip(drones, chosen, strict=True))]


def rotation_to_enu(u_ref: np.ndarray) -> np.ndarray:
    """2x2 matrix taking [forward, left] to ENU [x, y] for travel direction u_ref."""
    ux, uy = float(u_ref[0]), float(u_ref[1])
    return np.array([[ux, -uy], [uy, ux]])


def offsets_enu(offsets: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
    return offsets @ rotation_to_enu(u_ref).T


def formation_width(offsets: np.ndarray) -> float:
    """Lateral extent w_f of the formation (across u_ref), metres."""
    left = offsets[:, 1]
    return float(left.max() - left.min())


def slot_gap(offsets: np.ndarray) -> float:
    """The smallest distance between two slots, m (inf for one slot)."""
    off = np.asarray(offsets, dtype=float)
    d = np.linalg.norm(off[:, None] - off[None], axis=-1)[~np.eye(len(off), dtype=bool)]
    return float(d.min()) if len(d) else float("inf")


def formation_depth(offsets: np.ndarray) -> float:
    """Extent along u_ref, metres."""
    fwd = offsets[:, 0]
    return float(fwd.max() - fwd.min())
