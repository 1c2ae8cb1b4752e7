"""Leader choice and desired positions, on plain arrays as a scorer would call them."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.formation import formation_offsets, nearest_slots, offsets_enu
from companion.control.references import (
    desired_position,
    formation_reference,
    leader_index,
    swarm_references,
    tailgating_reference,
)
from companion.mission import FormationSpec
from tests.controller_rig import scenario

U = np.array([1.0, 0.0])
OFFSETS = formation_offsets(FormationSpec(shape="pentagon", spacing=1.2), 5)


def test_leader_is_the_nearest_ahead_along_travel():
    me = np.array([0.0, 0.0])
    nbrs = np.array([[3.0, 0.0], [0.5, 2.0], [-1.0, 0.0], [1.0, -0.2]])
    assert leader_index(me, nbrs, U) == 1  # 0.5 ahead, even though 2 m to the side
    assert leader_index(me, nbrs[[0, 2, 3]], U) == 2
    assert leader_index(me, nbrs[[2]], U) is None  # nobody ahead: this drone leads
    assert leader_index(me, np.zeros((0, 2)), U) is None
    # travel north: "ahead" is +y
    assert leader_index(me, nbrs, np.array([0.0, 1.0])) == 1
    assert leader_index(me, nbrs[[0, 2, 3]], np.array([0.0, 1.0])) is None


def test_leader_accepts_3d_positions():
    assert leader_index(np.array([0.0, 0.0, 5.0]), np.array([[1.0, 0.0, 5.0], [2.0, 0.0, 5.0]]), U) == 0


def test_formation_reference_is_the_own_slot_when_neighbours_hold_theirs():
    centre = np.array([4.0, 3.0])
    for u in (U, np.array([np.sqrt(0.5), np.sqrt(0.5)])):
        slots = centre + offsets_enu(OFFSETS, u)
        for i in range(5):
            others = [j for j in range(5) if j != i]
            ref = formation_reference(i, slots[others], others, OFFSETS, u, 1.0)
            assert ref == pytest.approx(slots[i])


def test_formation_reference_scales_with_kappa():
    slots = offsets_enu(OFFSETS, U)
    others = [1, 2, 3, 4]
    half = formation_reference(0, 0.5 * slots[others], others, OFFSETS, U, 0.5)
    assert half == pytest.approx(0.5 * slots[0])
    # kappa = 0: everyone's reference is the neighbours' mean
    assert formation_reference(0, slots[others], others, OFFSETS, U, 0.0) == pytest.approx(slots[others].mean(axis=0))


def test_formation_reference_without_usable_neighbours():
    assert formation_reference(0, np.zeros((0, 2)), [], OFFSETS, U, 1.0) is None
    assert formation_reference(0, np.array([[1.0, 1.0]]), [7], OFFSETS, U, 1.0) is None  # no slot for id 7
    ref = formation_reference(0, np.array([[1.0, 1.0], [2.0, 2.0]]), [7, 1], OFFSETS, U, 1.0)
    assert ref == pytest.approx(np.array([2.0, 2.0]) + offsets_enu(OFFSETS, U)[0] - offsets_enu(OFFSETS, U)[1])


def test_tailgating_reference_is_behind_the_leader():
    assert tailgating_reference(np.array([5.0, 3.0, 5.0]), U, 1.0) == pytest.approx([4.0, 3.0])
    assert tailgating_reference(np.array([5.0, 3.0]), np.array([0.0, 1.0]), 0.6) == pytest.approx([5.0, 2.4])


def test_desired_position_by_mode():
    me = np.array([0.0, 3.0])
    nbrs = np.array([[1.5, 2.8], [-2.0, 3.0]])
    ids = [1, 2]
    tail = desired_position("tailgating", me, 0, nbrs, ids, OFFSETS, U, 0.0, 1.0)
    assert tail == pytest.approx([0.5, 2.8])
    assert desired_position("tailgating", np.array([5.0, 3.0]), 0, nbrs, ids, OFFSETS, U, 0.0, 1.0) is None
    form = desired_position("formation", me, 0, nbrs, ids, OFFSETS, U, 1.0, 1.0)
    assert form == pytest.approx(formation_reference(0, nbrs, ids, OFFSETS, U, 1.0))


def test_swarm_references_give_zero_error_on_the_shape():
    truth = np.array([10.0, -2.0]) + offsets_enu(OFFSETS, U)
    refs = swarm_references(truth, OFFSETS, U)
    assert np.linalg.norm(refs - truth, axis=1).max() < 1e-12
    # a line flying single file: in tailgating the front drone has no reference
    line = np.column_stack([-np.arange(5.0), np.zeros(5)])
    refs = swarm_references(line, OFFSETS, U, 0.0, ["tailgating"] * 5, d_ref=1.0)
    assert np.isnan(refs[0]).all()
    assert np.linalg.norm(refs[1:] - line[1:], axis=1).max() < 1e-12


def test_a_ring_of_many_drones_keeps_the_pentagons_slot_distance():
    spec = FormationSpec(shape="pentagon", spacing=1.2)
    assert np.allclose(np.linalg.norm(formation_offsets(spec, 5), axis=1), 1.2)  # the thesis' pentagon as it was
    pentagon_gap = 2.0 * 1.2 * np.sin(np.pi / 5.0)
    for n in (7, 10, 20, 64):
        slots = formation_offsets(spec, n)
        gaps = np.linalg.norm(slots[:, None] - slots[None], axis=-1)[~np.eye(n, dtype=bool)]
        assert gaps.min() == pytest.approx(pentagon_gap), n


def test_each_drone_gets_the_slot_nearest_its_start_and_flies_it():
    spec = FormationSpec(shape="pentagon", spacing=1.2)
    north = np.array([0.0, 1.0])
    placed = [3, 0, 4, 1, 2]  # drone i stands at slot placed[i] (travel north), 10 m from the origin, a bit off
    starts = offsets_enu(formation_offsets(spec, 5), north)[placed] + [10.0, -4.0] + 0.2 * np.sin(np.arange(5))[:, None]
    assert nearest_slots(starts, spec, north) == placed
    flown = formation_offsets(spec.model_copy(update={"slots": placed}), 5)
    assert np.array_equal(flown, formation_offsets(spec, 5)[placed])  # row i: drone i's slot


def test_from_random_starts_nearest_slots_shorten_the_way_to_the_formation():
    sc = scenario("open-field")
    way = {}
    for rule in ("by_id", "nearest"):
        planned = sc.model_copy(update={"swarm": sc.swarm.model_copy(update={"slot_assignment": rule})})
        starts = planned.start_positions()
        slots = offsets_enu(planned.offsets(), sc.mission.u_ref) + starts.mean(axis=0)
        way[rule] = np.linalg.norm(starts - slots, axis=1).sum()
    assert way["nearest"] < 0.7 * way["by_id"], way
