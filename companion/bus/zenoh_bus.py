"""SwarmBus: one real Zenoh session per drone, publishing our state and tracking neighbours'.

Why it looks like this:
- Explicit listen/connect endpoints are first-class because multicast discovery is
  slow or blocked on many WiFi networks; multicast scouting is opt-in.
- The receive callback runs on a Zenoh thread. It never raises into Zenoh: every
  payload is decoded, and anything untrustworthy is dropped and counted by reason,
  so a bad peer shows up in `counters()` rather than as a crash or a ghost neighbour.
- Staleness is judged by *our* monotonic receive time, not the sender's timestamp,
  so a neighbour with an offset clock is not expired (its offset is reported instead,
  in `clock_offsets()`, for the daemon to act on).
"""

from __future__ import annotations

import collections
import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from companion.bus import keys
from companion.bus.wire import StateMessage, WireEncodeError, WireError, decode_state, encode_state
from companion.control.types import NeighbourState
from companion.errors import UserError

COUNTER_NAMES = (
    "accepted",
    "malformed",
    "foreign_version",
    "oversized",
    "own_echo",  # a remote payload carrying our own drone id: a second drone configured with our id, or a replay
    "key_mismatch",  # payload drone id differs from the id in its key: misconfigured or spoofing peer
    "duplicate_or_old",  # seq <= last accepted from that id
    "seq_reset",  # accepted although seq went back: the sender restarted (see SwarmBus docstring)
    "internal_error",  # a bug in our callback, caught so Zenoh's thread survives
    "published",
    "publish_error",  # not sent: bus closed or zenoh refused
    "encode_error",  # not sent: our own message was invalid (non-finite value, K too large)
)

_OFFSET_WINDOW = 32  # samples per neighbour for the clock-offset estimate (~1.6 s at 20 Hz)


class BusConfigError(UserError):
    """The bus cannot start with this configuration (bad endpoint, port in use, bad swarm id)."""


@dataclass
class _Neighbour:
    state: NeighbourState
    seq: int
    received_mono: float
    offsets: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=_OFFSET_WINDOW))


def build_config(
    listen: Sequence[str],
    connect: Sequence[str],
    *,
    mode: str = "peer",
    multicast_scouting: bool = False,
    multicast_interface: str | None = None,
    gossip: bool = True,
    tls: tuple[str, str | None, str | None] | None = None,
) -> zenoh.Config:
    """The Zenoh config for a drone's session (kept separate so it can be inspected).

    `tls` = (root CA, certificate, private key) for `tls/` and `quic/` endpoints: the CA alone
    authenticates the peers; with this drone's certificate and key it is mutual TLS (a peer
    without a certificate from the CA cannot join)."""
    if mode not in ("peer", "client", "router"):
        raise BusConfigError(f"bus mode must be 'peer', 'client' or 'router', got {mode!r}")
    for name, eps in (("listen", listen), ("connect", connect)):
        if isinstance(eps, str) or not all(isinstance(e, str) and e for e in eps):
            raise BusConfigError(
                f"bus {name} must be a list of endpoint strings like 'tcp/127.0.0.1:7447', got {eps!r}"
            )
    config = zenoh.Config()
    try:
        config.insert_json5("mode", json.dumps(mode))
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        if multicast_interface:
            config.insert_json5("scouting/multicast/interface", json.dumps(multicast_interface))
        config.insert_json5("scouting/gossip/enabled", json.dumps(bool(gossip)))
        if tls is not None:
            root_ca, cert, key = tls
            config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(root_ca)))
            if cert is not None and key is not None:
                for side in ("listen", "connect"):
                    config.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(str(cert)))
                    config.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(str(key)))
                config.insert_json5("transport/link/tls/enable_mtls", "true")
    except zenoh.ZError as exc:
        raise BusConfigError(f"bus config rejected by zenoh: {_first_line(exc)}") from None
    return config


def _first_line(exc: BaseException) -> str:
    """Zenoh errors carry Rust source locations ('... at /root/.cargo/...'); users need only the reason."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    cut = text.find(" at /")
    return text[:cut] if cut > 0 else text


class SwarmBus:
    """This drone's endpoint on the swarm bus.

    `publish()` sends our StateMessage on `swarm/<swarm_id>/drone/<drone_id>/state`; a
    subscriber on `swarm/<swarm_id>/drone/*/state` fills the neighbour table that
    `neighbours()` reads. Thread-safe: the table is written on Zenoh's threads and read
    on the daemon's tick.

    Sequence rule: a message whose seq is <= the last accepted from that drone is dropped
    (duplicate_or_old), except when the sender evidently restarted (its counter began
    again): its timestamp is more than `seq_reset_after` s newer than the last accepted
    one, or we have heard nothing acceptable from it for `seq_reset_after` s. Such a
    message is accepted and counted as seq_reset.
    """

    def __init__(
        self,
        swarm_id: str,
        drone_id: int,
        listen: list[str],
        connect: list[str],
        multicast_scouting: bool = False,
        *,
        gossip: bool = True,
        mode: str = "peer",
        multicast_interface: str | None = None,
        tls: tuple[str, str | None, str | None] | None = None,
        seq_reset_after: float = 1.0,
        wall_clock: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        try:
            self._state_key = keys.state_key(swarm_id, drone_id)
            self._all_states_key = keys.all_states_key(swarm_id)
        except ValueError as exc:
            raise BusConfigError(f"bus swarm_id: {exc}") from None
        if not 0 <= int(drone_id) <= 0xFFFF:
            raise BusConfigError(f"bus drone_id must be in 0..65535, got {drone_id}")
        self.swarm_id = swarm_id
        self.drone_id = int(drone_id)
        self._seq_reset_after = float(seq_reset_after)
        self._wall = wall_clock
        self._mono = monotonic
        self._lock = threading.Lock()
        self._closed = False
        self._table: dict[int, _Neighbour] = {}
        self._counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)

        config = build_config(
            listen,
            connect,
            mode=mode,
            multicast_scouting=multicast_scouting,
            multicast_interface=multicast_interface,
            gossip=gossip,
            tls=tls,
        )
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise BusConfigError(
                f"bus could not open a zenoh session (listen={list(listen)}, connect={list(connect)}): {_first_line(exc)}"
            ) from None
        try:
            # State is latest-value-wins: drop rather than block the tick under congestion, and send
            # each sample at once (express) instead of batching, for latency. REAL_TIME priority is
            # left free for operator safety commands (land all).
            self._publisher = self._session.declare_publisher(
                self._state_key,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_HIGH,
                express=True,
            )
            # REMOTE: our own publications are not looped back, so own_echo counts only payloads
            # from another session carrying our id, i.e. a second drone configured with our id.
            self._subscriber = self._session.declare_subscriber(
                self._all_states_key, self._on_sample, allowed_origin=zenoh.Locality.REMOTE
            )
        except BaseException:
            self._session.close()
            raise

    # -- sending ---------------------------------------------------------------------------

    @property
    def state_key(self) -> str:
        return self._state_key

    def publish(self, msg: StateMessage) -> bool:
        """Send our state; False (and counted) if it was not sent.

        An unencodable message (NaN from a controller, too long a trajectory) is counted as
        encode_error and not sent rather than raised: a bus hiccup must not stop the flight
        loop, and neighbours then see us go stale, which is the safe reading."""
        if msg.drone_id != self.drone_id:
            raise ValueError(f"publishing drone {msg.drone_id}'s state on drone {self.drone_id}'s bus")
        try:
            payload = encode_state(msg)
        except WireEncodeError:
            self._count("encode_error")
            return False
        if self._closed:
            self._count("publish_error")
            return False
        try:
            self._publisher.put(payload)
        except zenoh.ZError:
            self._count("publish_error")
            return False
        self._count("published")
        return True

    # -- receiving (Zenoh's thread) -------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._receive(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - nothing may escape into Zenoh's thread
            try:
                self._count("internal_error")
            except Exception:  # noqa: BLE001
                pass

    def _receive(self, key: str, payload: bytes) -> None:
        """Decode, vet and file one payload; split out from the callback so it is testable without Zenoh."""
        received_mono = self._mono()
        received_wall = self._wall()
        if self._closed:
            return
        try:
            msg = decode_state(payload)
        except WireError as exc:
            self._count(exc.reason)
            return
        if msg.drone_id == self.drone_id:
            self._count("own_echo")
            return
        if keys.drone_id_from_state_key(key) != msg.drone_id:
            self._count("key_mismatch")
            return
        with self._lock:
            entry = self._table.get(msg.drone_id)
            if entry is not None and msg.seq <= entry.seq:
                restarted = (msg.t - entry.state.t > self._seq_reset_after) or (
                    received_mono - entry.received_mono > self._seq_reset_after
                )
                if not restarted:
                    self._counters["duplicate_or_old"] += 1
                    return
                self._counters["seq_reset"] += 1
            state = msg.to_neighbour()
            if entry is None:
                entry = _Neighbour(state=state, seq=msg.seq, received_mono=received_mono)
                self._table[msg.drone_id] = entry
            else:
                entry.state, entry.seq, entry.received_mono = state, msg.seq, received_mono
            entry.offsets.append(received_wall - msg.t)
            self._counters["accepted"] += 1

    def _count(self, name: str) -> None:
        with self._lock:
            self._counters[name] = self._counters.get(name, 0) + 1

    # -- reading -----------------------------------------------------------------------------

    def neighbours(self, now: float | None = None, stale_after: float = 0.5) -> tuple[NeighbourState, ...]:
        """Neighbours heard within `stale_after` s of `now` (a time.monotonic() reading; default: now), by id."""
        now = self._mono() if now is None else now
        with self._lock:
            fresh = [e.state for e in self._table.values() if now - e.received_mono <= stale_after]
        return tuple(sorted(fresh, key=lambda s: s.drone_id))

    def clock_offsets(self) -> dict[int, float]:
        """Per neighbour: our wall clock minus its timestamps, in s (min over recent samples, so ~offset + min latency).

        Positive means its clock is behind ours (or its messages are slow). Diagnostics only:
        the daemon decides what offset is too large."""
        with self._lock:
            return {i: min(e.offsets) for i, e in sorted(self._table.items()) if e.offsets}

    def last_heard(self) -> dict[int, float]:
        """Per known neighbour (fresh or not): monotonic time its last accepted message arrived."""
        with self._lock:
            return {i: e.received_mono for i, e in sorted(self._table.items())}

    def counters(self) -> dict[str, int]:
        """A snapshot of the receive/publish counters (see COUNTER_NAMES)."""
        with self._lock:
            return dict(self._counters)

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Undeclare and close the session; safe to call more than once."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for entity in (self._subscriber, self._publisher):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        try:
            self._session.close()
        except zenoh.ZError:
            pass

    def __enter__(self) -> SwarmBus:
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()
