"""The MAVLink mission protocol for a vehicle that flies no missions: it always has an empty one.

Clients (MAVSDK, QGroundControl) download the mission, geofence and rally points on
connect; each answer echoes the request's mission_type, as the protocol requires.

- MISSION_REQUEST_LIST -> MISSION_COUNT 0.
- MISSION_CLEAR_ALL, or an upload of 0 items -> MISSION_ACK ACCEPTED.
- An upload of n > 0 items -> MISSION_ACK UNSUPPORTED and a STATUSTEXT saying so
  (the swarm is flown in offboard; nothing would execute a stored mission).
- A request for an item (there are none) -> MISSION_ACK INVALID_SEQUENCE.
- The client's MISSION_ACK closing a download needs no answer.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

MAV = mavlink
KINDS = ("MISSION_REQUEST_LIST", "MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_REQUEST_INT", "MISSION_REQUEST",
         "MISSION_ACK")  # fmt: skip


class MissionServer:
    """Answers one vehicle's mission messages; `notify(text, severity)` sends a STATUSTEXT."""

    def __init__(self, tx: mavlink.MAVLink, stats: Counter[str], notify: Callable[[str, int], None]) -> None:
        self.tx, self.stats, self.notify = tx, stats, notify

    def handle(self, kind: str, msg: mavlink.MAVLink_message) -> None:
        to = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = msg.mission_type
        self.stats["mission_messages"] += 1
        if kind == "MISSION_REQUEST_LIST":
            self.tx.send(self.tx.mission_count_encode(*to, 0, mission_type=mtype))
        elif kind == "MISSION_CLEAR_ALL" or (kind == "MISSION_COUNT" and msg.count == 0):
            self._ack(to, MAV.MAV_MISSION_ACCEPTED, mtype)
        elif kind == "MISSION_COUNT":
            self._ack(to, MAV.MAV_MISSION_UNSUPPORTED, mtype)
            self.notify(f"mission upload of {msg.count} items refused: no mission storage", MAV.MAV_SEVERITY_WARNING)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._ack(to, MAV.MAV_MISSION_INVALID_SEQUENCE, mtype)

    def _ack(self, to: tuple[int, int], result: int, mtype: int) -> None:
        self.tx.send(self.tx.mission_ack_encode(*to, result, mission_type=mtype))
