"""The MAVLink parameter protocol over a vehicle's `Params`, as PX4 v1.16 answers it.

- PARAM_REQUEST_LIST: every parameter as PARAM_VALUE with its index and the count.
- PARAM_REQUEST_READ: by name (param_index -1) or by index.
- PARAM_SET: set, then PARAM_VALUE with the value now in force. A value `Params.set`
  refuses (out of range, not finite) leaves the parameter unchanged: PARAM_ERROR
  VALUE_OUT_OF_RANGE, the unchanged PARAM_VALUE and a STATUSTEXT with the reason.
- Unknown names and indices: PX4's STATUSTEXT ("[pm] unknown param: NAME" on a set,
  "[pm] unknown param ID: N" on a read by index) plus PARAM_ERROR DOES_NOT_EXIST, which
  MAVSDK (>= 3.11, `MavlinkParameterClient::process_param_error`) turns into an
  immediate error instead of a retry-and-timeout. PX4 itself sends no PARAM_ERROR.

INT32 parameters travel bytewise in the float field (PX4's encoding, and what MAVSDK
decodes for a PX4 autopilot: `ParamValue::set_from_mavlink_param_value_bytewise`).
"""

from __future__ import annotations

import struct
from collections import Counter
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.sim.params import INT, Params

MAV = mavlink
KINDS = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")


def to_wire(value: float, kind: int) -> float:
    """A parameter value as the float field carries it (int32: its bytes)."""
    if kind == INT:
        return struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
    return float(value)


def from_wire(field: float, kind: int) -> float:
    """The value a PARAM_SET float field means for a parameter of type `kind`."""
    if kind == INT:
        return float(struct.unpack("<i", struct.pack("<f", field))[0])
    return float(field)


class ParamServer:
    """Answers one vehicle's parameter messages; `notify(text, severity)` sends a STATUSTEXT."""

    def __init__(
        self, tx: mavlink.MAVLink, params: Params, stats: Counter[str], notify: Callable[[str, int], None]
    ) -> None:
        self.tx, self.params, self.stats, self.notify = tx, params, stats, notify

    def handle(self, kind: str, msg: mavlink.MAVLink_message) -> None:
        to = (msg.get_srcSystem(), msg.get_srcComponent())
        spec = self.params.spec()
        if kind == "PARAM_REQUEST_LIST":
            for i in range(len(spec)):
                self._send_value(i, to)
        elif kind == "PARAM_REQUEST_READ":
            index = msg.param_index if msg.param_index >= 0 else self._index(msg.param_id)
            if index is None or index >= len(spec):
                self._error(msg.param_id if msg.param_index < 0 else "", msg.param_index, to)
                if msg.param_index >= 0:
                    self.notify(f"[pm] unknown param ID: {msg.param_index}", MAV.MAV_SEVERITY_INFO)
            else:
                self._send_value(index, to)
        elif kind == "PARAM_SET":
            self._set(msg, to)

    def _index(self, name: str) -> int | None:
        return next((i for i, (px4, _attr, _meta) in enumerate(self.params.spec()) if px4 == name), None)

    def _set(self, msg: mavlink.MAVLink_message, to: tuple[int, int]) -> None:
        index = self._index(msg.param_id)
        if index is None:
            self._error(msg.param_id, -1, to)
            self.notify(f"[pm] unknown param: {msg.param_id}", MAV.MAV_SEVERITY_INFO)
            return
        name, _attr, meta = self.params.spec()[index]
        why = self.params.set(name, from_wire(msg.param_value, meta["type"]))
        if why is not None:
            self.stats["param_rejected"] += 1
            self._error(name, -1, to, MAV.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
            self._send_value(index, to)
            self.notify(f"param {why}", MAV.MAV_SEVERITY_WARNING)
            return
        self.stats["param_set"] += 1
        self._send_value(index, to)

    def _send_value(self, index: int, to: tuple[int, int]) -> None:
        spec = self.params.spec()
        name, _attr, meta = spec[index]
        value = to_wire(self.params.get(name), meta["type"])
        m = self.tx.param_value_encode(name.encode(), value, meta["type"], len(spec), index)
        self.tx.send(m)
        self.stats["param_values"] += 1

    def _error(
        self, name: str, index: int, to: tuple[int, int], error: int = MAV.MAV_PARAM_ERROR_DOES_NOT_EXIST
    ) -> None:
        if error == MAV.MAV_PARAM_ERROR_DOES_NOT_EXIST:
            self.stats["param_unknown"] += 1
        self.tx.send(self.tx.param_error_encode(to[0], to[1], name.encode(errors="replace")[:16], index, error))
