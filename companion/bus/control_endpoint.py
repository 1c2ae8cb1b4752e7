"""A drone's end of operator control: commands in, acks out, status on query.

Zenoh's threads only queue and answer; the daemon's tick takes the queued commands
and decides (`take()`), so the lifecycle stays single-threaded. A command id seen
before is answered with the ack already given, without acting again: the operator
resends until every drone has answered, and a resent `start` must not start twice.
"""

from __future__ import annotations

import collections
import queue
import threading

import zenoh

from companion.bus import keys
from companion.bus.control_messages import Ack, Command, ControlError, decode_command, encode
from companion.bus.zenoh_bus import release

COUNTERS = (
    "commands",  # accepted for decision (for this drone, new id)
    "command_repeat",  # an id already answered: the same ack again
    "command_not_for_me",  # addressed to other drones
    "command_malformed",
    "command_foreign_swarm",
    "command_oversized",
    "status_queries",
    "internal_error",
)
_REMEMBERED = 64  # recent command ids and their acks


class DroneControl:
    """Subscribes to the swarm's command key, publishes acks, answers status queries with the latest snapshot."""

    def __init__(self, session: zenoh.Session, swarm_id: str, drone_id: int) -> None:
        self.swarm_id, self.drone_id = swarm_id, int(drone_id)
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self._acks: collections.OrderedDict[str, Ack | None] = collections.OrderedDict()
        self._counters = dict.fromkeys(COUNTERS, 0)
        self._status = b""
        self._status_key = keys.status_key(swarm_id, drone_id)
        # operator commands are rare and matter: reliable, blocking, above the state stream's priority
        self._ack_pub = session.declare_publisher(
            keys.ack_key(swarm_id, drone_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
        )
        self._sub = session.declare_subscriber(keys.command_key(swarm_id), self._on_command)
        self._queryable = session.declare_queryable(self._status_key, self._on_query)

    # -- Zenoh's threads ----------------------------------------------------------------------

    def _on_command(self, sample: zenoh.Sample) -> None:
        try:
            self.receive(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - nothing may escape into Zenoh's thread
            self._count("internal_error")

    def receive(self, payload: bytes) -> None:
        """Vet one command payload: queue it for the tick, re-ack a repeat, or count why it was dropped."""
        try:
            command = decode_command(payload, self.swarm_id)
        except ControlError as exc:
            self._count(exc.reason)
            return
        if not command.for_drone(self.drone_id):
            self._count("command_not_for_me")
            return
        with self._lock:
            if command.id in self._acks:
                self._counters["command_repeat"] += 1
                previous = self._acks[command.id]
            else:
                self._acks[command.id] = None  # taken, not yet decided
                while len(self._acks) > _REMEMBERED:
                    self._acks.popitem(last=False)
                self._counters["commands"] += 1
                self._queue.put(command)
                return
        if previous is not None:
            self._ack_pub.put(encode(previous))

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self._count("status_queries")
            if self._status:
                query.reply(self._status_key, self._status)
        except Exception:  # noqa: BLE001
            self._count("internal_error")

    # -- the daemon's tick ----------------------------------------------------------------------

    def take(self) -> list[Command]:
        """The commands that arrived since the last call, oldest first."""
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def ack(self, command: Command, accepted: bool, phase: str, why: str = "") -> Ack:
        ack = Ack(
            swarm=self.swarm_id, id=command.id, drone=self.drone_id, cmd=command.cmd, accepted=accepted,
            phase=phase, why=why,
        )  # fmt: skip
        with self._lock:
            self._acks[command.id] = ack
        self._ack_pub.put(encode(ack))
        return ack

    def set_status(self, payload: bytes) -> None:
        """The snapshot the next status query gets (encoded by the caller, on its thread)."""
        self._status = payload

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def _count(self, name: str) -> None:
        with self._lock:
            self._counters[name] = self._counters.get(name, 0) + 1

    def close(self) -> None:
        release(self._queryable, self._sub, self._ack_pub)
