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
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from companion.bus import keys
from companion.bus.faults import BusFaults
from companion.bus.wire import StateMessage, WireEncodeError, WireError, decode_neighbour, encode_state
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
    "stale",  # arrived more than late_after s later than that drone's quickest recent message
    "seq_reset",  # accepted although seq went back: the sender restarted (see SwarmBus docstring)
    "internal_error",  # a bug in our callback, caught so Zenoh's thread survives
    "published",
    "publish_error",  # not sent: bus closed or zenoh refused
    "encode_error",  # not sent: our own message was invalid (non-finite value, K too large)
)

_OFFSET_WINDOW = 32  # samples per neighbour for the clock-offset estimate (~1.6 s at 20 Hz)


class BusConfigError(UserError):
    """The bus cannot start with this configuration (bad endpoint, port in use, bad swarm id)."""


class ZenohFileError(BusConfigError):
    """Zenoh cannot use a Zenoh config file; `reason` is its one-line cause, for callers naming their own key."""

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"zenoh config file {path}: {reason}")
        self.path, self.reason = str(path), reason


@dataclass
class _Neighbour:
    state: NeighbourState
    seq: int
    received_mono: float
    offsets: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=_OFFSET_WINDOW))


def read_zenoh_file(path: str | Path) -> zenoh.Config:
    """A Zenoh JSON5 (or JSON/YAML) config file as a zenoh.Config; ZenohFileError if zenoh cannot parse it."""
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ZenohFileError(path, zenoh_reason(exc)) from None


def check_zenoh_file(path: str | Path) -> None:
    """Parse `path` and open (then close) a session on it that touches no network.

    Why open: zenoh checks some sections only when a session starts (an access_control policy
    naming a missing rule parses, then fails to open), and `check-config` must catch those
    before a flight rather than at take-off."""
    config = read_zenoh_file(path)
    try:
        for key, value in (
            ("mode", "peer"),
            ("listen/endpoints", []),
            ("connect/endpoints", []),
            ("scouting/multicast/enabled", False),
            ("scouting/gossip/enabled", False),
        ):
            config.insert_json5(key, json.dumps(value))
        zenoh.open(config).close()
    except zenoh.ZError as exc:
        raise ZenohFileError(path, zenoh_reason(exc)) from None


def build_config(
    listen: Sequence[str],
    connect: Sequence[str],
    *,
    mode: str = "peer",
    multicast_scouting: bool = False,
    multicast_interface: str | None = None,
    gossip: bool = True,
    tls: tuple[str | None, str | None, str | None] | None = None,
    base: str | Path | None = None,
) -> zenoh.Config:
    """The Zenoh config for a drone's session (kept separate so it can be inspected).

    `base`: a Zenoh config file the config starts from, so a team can bring any Zenoh setting
    we do not model (access_control above all); the keys given here (mode, endpoints,
    scouting, TLS files) are written over the file's.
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
    config = zenoh.Config() if base is None else read_zenoh_file(base)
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
            if root_ca is not None:
                config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(root_ca)))
            if cert is not None and key is not None:
                for side in ("listen", "connect"):
                    config.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(str(cert)))
                    config.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(str(key)))
                config.insert_json5("transport/link/tls/enable_mtls", json.dumps(root_ca is not None))
    except zenoh.ZError as exc:
        raise BusConfigError(f"bus config rejected by zenoh: {zenoh_reason(exc)}") from None
    return config


_RUST_SOURCE = re.compile(r"\s+at /\S+?\.rs:\d+\.?")
_SERDE_MESSAGE = re.compile(
    r'(?:msg|message): "((?:[^"\\]|\\.)*)"(?:, location: Some\(Location \{ line: (\d+), column: (\d+))?'
)
_PEST_LOCATION = re.compile(r"-->\s*(\d+):(\d+)")


def release(*entities: Any, session: zenoh.Session | None = None) -> None:
    """Undeclare Zenoh entities, then close `session`, ignoring what is already gone: shutdown must not fail."""
    for entity in entities:
        try:
            entity.undeclare()
        except zenoh.ZError:
            pass
    if session is not None:
        try:
            session.close()
        except zenoh.ZError:
            pass


def zenoh_reason(exc: BaseException) -> str:
    """Zenoh's reason in one line, for users: no Rust source locations ('... at /root/.cargo/...'),
    serde's `Message { msg: "...", location: ... }` reduced to its text and line, a JSON5 syntax
    error's drawing reduced to its line, column and expectation."""
    text = str(exc) or type(exc).__name__
    if m := _SERDE_MESSAGE.search(text):
        reason = m[1].encode().decode("unicode_escape")
        reason = _RUST_SOURCE.sub("", reason).rstrip(".")
        return f"{reason} (line {m[2]}, column {m[3]})" if m[2] else reason
    if m := _PEST_LOCATION.search(text):
        expected = [ln.strip(" =") for ln in text.splitlines() if ln.strip().startswith("= ")]
        what = _RUST_SOURCE.sub("", expected[0]).rstrip(".") if expected else "syntax error"
        return f"JSON5 syntax error at line {m[1]}, column {m[2]}: {what}"
    text = _RUST_SOURCE.sub("", text)
    return " ".join(text.split()).rstrip(".")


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

    Lateness rule: a message that arrives more than `late_after` s later than that drone's
    quickest recent message (its receive time minus its stamp, against the minimum over the
    last samples) is dropped as stale: it was held up on the way (a congested mesh, a
    buffering link) and says where the drone was, not where it is. Its lateness still enters
    the window, so a sender whose clock stepped back is accepted again once the window has
    moved on (32 messages).

    `config_file`: a Zenoh config file the session's config starts from (see build_config).
    `faults`: injected faults for a fault-injection flight (companion.bus.faults), applied to what
    is published and heard; their counters join `counters()`.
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
        config_file: str | Path | None = None,
        seq_reset_after: float = 1.0,
        late_after: float = 1.0,
        wall_clock: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
        faults: BusFaults | None = None,
    ) -> None:
        self.faults = faults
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
        self._late_after = float(late_after)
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
            base=config_file,
        )
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise BusConfigError(
                f"bus could not open a zenoh session (listen={list(listen)}, connect={list(connect)}): {zenoh_reason(exc)}"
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

    @property
    def session(self) -> zenoh.Session:
        """The drone's Zenoh session, for other entities on the same link (operator control);
        SwarmBus still owns it: it closes it in close()."""
        return self._session

    def publish(self, msg: StateMessage) -> bool:
        """Send our state; False (and counted) if it was not sent.

        An unencodable message (NaN from a controller, too long a trajectory) is counted as
        encode_error and not sent rather than raised: a bus hiccup must not stop the flight
        loop, and neighbours then see us go stale, which is the safe reading."""
        if msg.drone_id != self.drone_id:
            raise ValueError(f"publishing drone {msg.drone_id}'s state on drone {self.drone_id}'s bus")
        if self.faults is not None:
            msg = self.faults.outgoing(msg)
        try:
            payload = encode_state(msg)
        except WireEncodeError:
            self._count("encode_error")
            return False
        if self._closed:
            self._count("publish_error")
            return False
        try:
            if self.faults is None:
                self._publisher.put(payload)
            elif not self.faults.send(payload, self._publisher.put):
                return False  # swallowed by an injected fault (counted there)
        except zenoh.ZError:
            self._count("publish_error")
            return False
        self._count("published")
        return True

    # -- receiving (Zenoh's thread) -------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self.faults is not None and self.faults.drops_incoming():
            return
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
            state, seq = decode_neighbour(payload)
        except WireError as exc:
            self._count(exc.reason)
            return
        if state.drone_id == self.drone_id:
            self._count("own_echo")
            return
        if keys.drone_id_from_state_key(key) != state.drone_id:
            self._count("key_mismatch")
            return
        with self._lock:
            entry = self._table.get(state.drone_id)
            if entry is not None and seq <= entry.seq:
                restarted = (state.t - entry.state.t > self._seq_reset_after) or (
                    received_mono - entry.received_mono > self._seq_reset_after
                )
                if not restarted:
                    self._counters["duplicate_or_old"] += 1
                    return
                self._counters["seq_reset"] += 1
            lateness = received_wall - state.t
            if entry is not None and entry.offsets and lateness - min(entry.offsets) > self._late_after:
                entry.offsets.append(lateness)
                self._counters["stale"] += 1
                return
            if entry is None:
                entry = _Neighbour(state=state, seq=seq, received_mono=received_mono)
                self._table[state.drone_id] = entry
            else:
                entry.state, entry.seq, entry.received_mono = state, seq, received_mono
            entry.offsets.append(lateness)
            self._counters["accepted"] += 1

    def _count(self, name: str) -> None:
        with self._lock:
            self._counters[name] = self._counters.get(name, 0) + 1

    # -- reading -----------------------------------------------------------------------------

    def neighbours(
        self,
        now: float | None = None,
        stale_after: float = 0.5,
        *,
        around: np.ndarray | None = None,
        within: float | None = None,
    ) -> tuple[NeighbourState, ...]:
        """Neighbours heard within `stale_after` s of `now` (a time.monotonic() reading; default: now), by id.

        With `within` (metres) and `around` (this drone's ENU position), only those whose last
        position is within that 3-D distance: the one-hop neighbourhood of a communication
        range, as the controllers assume, although the bus may carry the whole swarm."""
        return self._heard(now, -math.inf, stale_after, around, within)

    def silent(
        self,
        now: float | None = None,
        stale_after: float = 0.5,
        forget_after: float = 30.0,
        *,
        around: np.ndarray | None = None,
        within: float | None = None,
    ) -> tuple[NeighbourState, ...]:
        """The last states of neighbours heard before but not within `stale_after` s (up to `forget_after` s
        ago), by id: a drone that went silent may still be there, and the safety filter keeps clear of it."""
        return self._heard(now, stale_after, forget_after, around, within)

    def _heard(
        self, now: float | None, after: float, until: float, around: np.ndarray | None, within: float | None
    ) -> tuple[NeighbourState, ...]:
        """Last states received more than `after` and at most `until` s before now, optionally near `around`."""
        now = self._mono() if now is None else now
        if within is not None:
            if around is None:
                raise ValueError("neighbours(within=...) needs around=, this drone's position")
            centre = np.asarray(around, dtype=float).reshape(3)
        with self._lock:
            heard = [e.state for e in self._table.values() if after < now - e.received_mono <= until]
        if within is not None:
            heard = [s for s in heard if float(np.linalg.norm(s.position - centre)) <= within]
        return tuple(sorted(heard, key=lambda s: s.drone_id))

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
            counters = dict(self._counters)
        return counters if self.faults is None else {**counters, **self.faults.counts}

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
        if self.faults is not None:
            self.faults.close()
        release(self._subscriber, self._publisher, session=self._session)

    def __enter__(self) -> SwarmBus:
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()
