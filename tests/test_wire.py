"""Wire format v1: round trips, size budget, and that every bad payload fails with our own error."""

from __future__ import annotations

import struct
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.bus import wire
from companion.bus.wire import (
    BadMagic,
    ForeignVersion,
    Health,
    MalformedPayload,
    OversizedPayload,
    StateMessage,
    TruncatedPayload,
    WireEncodeError,
    WireError,
    decode_neighbour,
    decode_state,
    encode_state,
)
from companion.control.types import NeighbourState


def _msg(k: int = 15, **kw) -> StateMessage:
    rng = np.random.default_rng(k)
    base = dict(
        drone_id=4,
        seq=123456,
        t=1_760_000_000.125,
        position=np.array([1.5, -2.25, 3.0]),
        velocity=np.array([0.5, 0.0, -0.125]),
        mode="tailgating",
        kappa=0.75,
        health=int(Health.ARMED | Health.OFFBOARD | Health.POSITION_OK),
        trajectory=rng.uniform(-50, 50, size=(k, 3)).astype(np.float32).astype(float),
        trajectory_dt=0.3 if k else 0.0,
    )
    base.update(kw)
    return StateMessage(**base)


def _assert_same(a: StateMessage, b: StateMessage) -> None:
    assert (a.drone_id, a.seq, a.t, a.mode, a.health) == (b.drone_id, b.seq, b.t, b.mode, b.health)
    np.testing.assert_allclose(a.position, b.position, rtol=1e-6)
    np.testing.assert_allclose(a.velocity, b.velocity, rtol=1e-6)
    np.testing.assert_allclose(a.trajectory, b.trajectory, rtol=1e-6)
    assert a.kappa == pytest.approx(b.kappa, rel=1e-6)
    assert a.trajectory_dt == pytest.approx(b.trajectory_dt, rel=1e-6)


def test_round_trip_with_trajectory():
    m = _msg(15)
    out = decode_state(encode_state(m))
    _assert_same(m, out)
    assert out.trajectory.shape == (15, 3)
    assert out.t == m.t  # float64: the shared-clock timestamp survives exactly


def test_round_trip_without_trajectory():
    m = _msg(0, mode="formation", kappa=1.0, health=0)
    data = encode_state(m)
    assert len(data) == wire.HEADER_SIZE
    out = decode_state(data)
    _assert_same(m, out)
    assert out.trajectory.shape == (0, 3)


def test_k15_message_is_under_one_kibibyte():
    data = encode_state(_msg(15))
    assert len(data) == wire.encoded_size(15) < 1024
    assert wire.encoded_size(wire.MAX_TRAJECTORY_LEN) <= wire.MAX_PAYLOAD_BYTES


def test_layout_matches_the_documented_offsets():
    """Spot-check WIRE_FORMAT.md's table by reading fields at their documented offsets."""
    m = _msg(2)
    data = encode_state(m)
    assert data[0:2] == b"SW" and data[2] == 1 and data[3] == 0
    assert struct.unpack_from("<I", data, 4)[0] == m.seq
    assert struct.unpack_from("<d", data, 8)[0] == m.t
    assert struct.unpack_from("<HH", data, 16) == (m.drone_id, m.health)
    assert struct.unpack_from("<3f", data, 20) == pytest.approx(tuple(m.position))
    assert struct.unpack_from("<3f", data, 32) == pytest.approx(tuple(m.velocity))
    assert struct.unpack_from("<ff", data, 44) == pytest.approx((m.kappa, m.trajectory_dt))
    assert (data[52], data[53]) == (1, 2)  # tailgating, K = 2
    assert struct.unpack_from("<6f", data, 56) == pytest.approx(tuple(m.trajectory.reshape(-1)))


def test_to_neighbour_gives_the_controller_view():
    m = _msg(3)
    n = decode_state(encode_state(m)).to_neighbour()
    assert isinstance(n, NeighbourState)
    assert n.drone_id == 4 and n.mode == "tailgating" and n.kappa == pytest.approx(0.75)
    assert n.position.shape == (3,) and n.trajectory.shape == (3, 3)
    np.testing.assert_allclose(n.position_at(n.t + 0.3), m.trajectory[0], rtol=1e-6)
    assert not n.waiting and not n.cooperative
    data = encode_state(replace(m, health=int(Health.OFFBOARD | Health.WAITING)))
    for waiting in (decode_state(data).to_neighbour(), decode_neighbour(data)[0]):  # both receive paths
        assert waiting.waiting and not waiting.cooperative  # waiting before a gap: makes no room, the others wait


def test_truncated_payloads_raise_truncated():
    data = encode_state(_msg(15))
    for cut in (0, 1, 3, 10, wire.HEADER_SIZE - 1, wire.HEADER_SIZE, len(data) - 1):
        with pytest.raises(TruncatedPayload):
            decode_state(data[:cut])
    assert issubclass(TruncatedPayload, MalformedPayload)


def test_trailing_bytes_are_malformed():
    with pytest.raises(MalformedPayload):
        decode_state(encode_state(_msg(2)) + b"\x00")


def test_wrong_magic_is_malformed_and_wrong_version_is_foreign():
    data = bytearray(encode_state(_msg(1)))
    with pytest.raises(BadMagic) as err:
        decode_state(b"XX" + bytes(data[2:]))
    assert err.value.reason == "malformed"
    data[2] = 2
    with pytest.raises(ForeignVersion):
        decode_state(bytes(data))
    assert ForeignVersion.reason == "foreign_version"


def test_oversized_payload_and_oversized_trajectory():
    with pytest.raises(OversizedPayload):
        decode_state(encode_state(_msg(15)) + bytes(1024))
    data = bytearray(encode_state(_msg(0)))
    data[53] = wire.MAX_TRAJECTORY_LEN + 1  # K claims more points than allowed
    with pytest.raises(OversizedPayload):
        decode_state(bytes(data) + bytes(12 * (wire.MAX_TRAJECTORY_LEN + 1)))
    with pytest.raises(WireEncodeError):
        encode_state(_msg(wire.MAX_TRAJECTORY_LEN + 1))
    assert OversizedPayload.reason == "oversized"


@pytest.mark.parametrize(
    "offset,fmt", [(8, "<d"), (20, "<f"), (36, "<f"), (44, "<f"), (48, "<f"), (56 + 12 * 7 + 4, "<f")]
)
@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_numbers_are_malformed(offset, fmt, value):
    data = bytearray(encode_state(_msg(15)))
    struct.pack_into(fmt, data, offset, value)
    with pytest.raises(MalformedPayload):
        decode_state(bytes(data))


def test_unknown_mode_and_bad_trajectory_dt_are_malformed():
    data = bytearray(encode_state(_msg(3)))
    data[52] = 7
    with pytest.raises(MalformedPayload):
        decode_state(bytes(data))
    data = bytearray(encode_state(_msg(3)))
    struct.pack_into("<f", data, 48, 0.0)  # a trajectory with no time step
    with pytest.raises(MalformedPayload):
        decode_state(bytes(data))


def test_encode_rejects_what_peers_would_drop():
    for bad in (
        dict(position=np.array([np.nan, 0, 0])),
        dict(velocity=np.array([1e39, 0, 0])),  # beyond float32
        dict(kappa=float("inf")),
        dict(t=float("nan")),
        dict(drone_id=70000),
        dict(seq=-1),
        dict(mode="hover"),
        dict(position=np.zeros(2)),
        dict(trajectory=np.zeros((3, 2))),
    ):
        with pytest.raises(WireEncodeError):
            encode_state(_msg(3, **bad))


def test_reserved_flags_and_bits_are_ignored():
    data = bytearray(encode_state(_msg(1)))
    data[3] = 0xFF  # flags
    data[54:56] = b"\xff\xff"  # reserved
    struct.pack_into("<H", data, 18, 0xFFFF)  # all health bits, including reserved ones
    out = decode_state(bytes(data))
    assert out.health == 0xFFFF and Health.GOAL_REACHED in Health(out.health & 0x7F)


_VALID = [encode_state(_msg(k)) for k in (0, 1, 15)]


@settings(max_examples=600, deadline=None)
@given(st.binary(max_size=1500))
def test_random_bytes_only_raise_wire_errors(data):
    try:
        out = decode_state(data)
    except WireError as exc:
        assert exc.reason in ("malformed", "foreign_version", "oversized")
    else:
        assert isinstance(out, StateMessage)


@settings(max_examples=1500, deadline=None)
@given(
    base=st.sampled_from(_VALID),
    edits=st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), max_size=8),
    cut=st.one_of(st.none(), st.integers(0, 1100)),
    tail=st.binary(max_size=40),
)
def test_mutated_valid_payloads_only_raise_wire_errors(base, edits, cut, tail):
    data = bytearray(base)
    for pos, byte in edits:
        data[pos % len(data)] = byte
    if cut is not None:
        data = data[:cut]
    data += tail
    try:
        out = decode_state(bytes(data))
    except WireError:
        return
    # Anything accepted must be something the controller can use safely.
    assert np.all(np.isfinite(out.position)) and np.all(np.isfinite(out.trajectory))
    assert out.mode in ("formation", "tailgating") and out.trajectory.shape[1] == 3
    decode_state(encode_state(out))  # and it re-encodes


def test_the_example_in_wire_format_md_decodes_as_documented():
    """Keeps the third-party spec honest: its hex dump is what the code produces and accepts."""
    from pathlib import Path

    doc = (Path(wire.__file__).parent / "WIRE_FORMAT.md").read_text()
    dump = doc.split("## 7. Example", 1)[1].split("```")[1]
    data = bytes.fromhex(" ".join(line[6:] for line in dump.strip().splitlines()))
    m = decode_state(data)
    assert (m.drone_id, m.seq, m.t, m.mode, m.health) == (3, 42, 1760000000.5, "tailgating", 0x57)
    np.testing.assert_allclose(m.position, [1.5, -2.0, 5.0])
    np.testing.assert_allclose(m.trajectory, [[1.8, -1.925, 5.0], [2.1, -1.85, 5.0]], rtol=1e-6)
    assert encode_state(m) == data
