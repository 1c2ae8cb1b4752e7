"""The operator's session on the swarm bus: status queries, commands and their per-drone acks.

Used by `swarm-ctl` and by the SIL launcher (which starts every drone with it). The
session only listens; it never publishes state, so it is not anyone's neighbour.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from companion.bus import keys
from companion.bus.control_messages import (
    Ack,
    Command,
    ControlError,
    DroneStatus,
    decode_ack,
    decode_status,
    encode,
    new_command,
)
from companion.bus.zenoh_bus import BusConfigError, build_config, release, zenoh_reason


class SwarmControl:
    """One Zenoh session for operating swarm `swarm_id`: `status()`, `send()`, `state_ages()`."""

    def __init__(
        self,
        swarm_id: str,
        connect: Sequence[str],
        *,
        listen: Sequence[str] = (),
        mode: str = "peer",
        tls: tuple[str, str | None, str | None] | None = None,
        config_file: str | Path | None = None,
    ) -> None:
        try:
            self.swarm_id = keys.check_swarm_id(swarm_id)
        except ValueError as exc:
            raise BusConfigError(f"--swarm: {exc}") from None
        config = build_config(list(listen), list(connect), mode=mode, tls=tls, base=config_file)
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise BusConfigError(
                f"cannot open a zenoh session (connect={list(connect)}): {zenoh_reason(exc)}"
            ) from None
        self._cond = threading.Condition()
        self._acks: dict[str, dict[int, Ack]] = {}
        self._heard: dict[int, float] = {}
        self.dropped = 0  # acks we could not parse
        self._publisher = self._session.declare_publisher(
            keys.command_key(swarm_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
        )
        self._ack_sub = self._session.declare_subscriber(keys.all_acks_key(swarm_id), self._on_ack)
        self._state_sub = self._session.declare_subscriber(keys.all_states_key(swarm_id), self._on_state)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = decode_ack(sample.payload.to_bytes())
        except ControlError:
            self.dropped += 1
            return
        with self._cond:
            if ack.id in self._acks:
                self._acks[ack.id][ack.drone] = ack
                self._cond.notify_all()

    def _on_state(self, sample: zenoh.Sample) -> None:
        drone = keys.drone_id_from_state_key(str(sample.key_expr))
        if drone is not None:
            with self._cond:
                self._heard[drone] = time.monotonic()

    def status(self, timeout: float = 1.0) -> dict[int, DroneStatus]:
        """Every drone that answers a status query within `timeout` s, by drone id.

        Queries again until every drone of the swarm (ids below the size they report) has
        answered or the time is up: a fresh session reaches the drones it was not told about
        only once Zenoh's gossip has connected it to them, a moment after it opened."""
        out: dict[int, DroneStatus] = {}
        end = time.monotonic() + timeout
        while True:
            for reply in self._session.get(
                keys.all_status_key(self.swarm_id), timeout=max(0.05, end - time.monotonic())
            ):
                if reply.ok is None:
                    continue
                try:
                    status = decode_status(reply.ok.payload.to_bytes())
                except ControlError:
                    self.dropped += 1
                    continue
                if keys.drone_id_from_key(str(reply.ok.key_expr), "status") == status.drone:
                    out[status.drone] = status
            size = max((s.size for s in out.values()), default=None)
            if (size is not None and set(range(size)) <= set(out)) or time.monotonic() >= end:
                return dict(sorted(out.items()))
            time.sleep(0.1)

    def state_ages(self) -> dict[int, float]:
        """Seconds since each drone's state was last heard by this session."""
        now = time.monotonic()
        with self._cond:
            return {i: now - t for i, t in sorted(self._heard.items())}

    def command(self, cmd: str, drones: list[int] | None = None, args: dict | None = None) -> Command:
        """A validated command for this swarm (ValueError naming the bad argument)."""
        return new_command(self.swarm_id, cmd, drones, args)

    def send(self, command: Command, expect: set[int], timeout: float = 5.0, resend_s: float = 0.5) -> dict[int, Ack]:
        """Publish `command` until every drone in `expect` has acknowledged it, or `timeout`; the acks by drone."""
        with self._cond:
            self._acks[command.id] = {}
        payload = encode(command)
        end = time.monotonic() + timeout
        try:
            while True:
                self._publisher.put(payload)
                resend_at = min(end, time.monotonic() + resend_s)
                with self._cond:
                    while not expect <= set(self._acks[command.id]) and time.monotonic() < resend_at:
                        self._cond.wait(resend_at - time.monotonic())
                    if expect <= set(self._acks[command.id]) or time.monotonic() >= end:
                        return dict(sorted(self._acks[command.id].items()))
        finally:
            with self._cond:
                self._acks.pop(command.id, None)

    def wait_for(self, predicate, timeout: float, poll_s: float = 0.5) -> dict[int, DroneStatus]:
        """Poll status until `predicate(statuses)` holds; the last statuses either way."""
        end = time.monotonic() + timeout
        while True:
            statuses = self.status(timeout=min(1.0, max(0.1, end - time.monotonic())))
            if predicate(statuses) or time.monotonic() >= end:
                return statuses
            time.sleep(poll_s)

    def close(self) -> None:
        release(self._state_sub, self._ack_sub, self._publisher, session=self._session)

    def __enter__(self) -> SwarmControl:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
