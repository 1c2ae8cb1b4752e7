"""MAVLink 2 message signing on one pymavlink `MAVLink` object: both ends of the companion-autopilot link use it.

The spec (https://mavlink.io/en/guide/message_signing.html): a 32-byte secret shared by the
two ends; every signed packet carries 13 bytes (link id, a 48-bit timestamp in 10 us since
2015-01-01, the first 6 bytes of SHA-256 over key + packet); a receiver drops a packet whose
signature does not match, or whose timestamp is not newer than the last one of its stream
(link id, system, component), or a new stream's timestamp more than a minute behind its own.
Unsigned packets are dropped too, except RADIO_STATUS, which the spec lets through unsigned
because telemetry radios inject it and cannot sign.

pymavlink does the cryptography and the replay check. Two things are added here:
- pymavlink records a stream's timestamp before it checks the signature, so one forged
  packet stamped far in the future would lock the real sender out; the record is undone
  when the signature fails (the C library checks the signature first);
- pymavlink only adds one per packet to the timestamp it sends with, so after a while it
  lags the clock and a peer that restarted would reject it as an old stream; `keep_time`
  moves it up to the clock (the spec: at least the wall clock, never backwards).
"""

from __future__ import annotations

import functools
import string
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

KEY_BYTES = 32
EPOCH_2015 = 1420070400  # the signing timestamp's epoch, in Unix seconds
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
REJECTED = "Invalid signature"  # the reason of the BAD_DATA pymavlink makes of a dropped packet
MAKE_KEY = "python3 -c 'import secrets; print(secrets.token_hex(32))' > FILE"


class SigningKeyError(ValueError):
    """The key file cannot be used; the message says why and how to make one."""


def read_key(path: str | Path) -> bytes:
    """The secret in `path`: 64 hexadecimal digits (surrounding whitespace ignored) or exactly 32 raw bytes."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"cannot read {path} ({exc.strerror or exc.__class__.__name__})") from None
    text = data.strip()
    is_hex = bool(text) and all(chr(c) in string.hexdigits for c in text)
    if is_hex and len(text) == 2 * KEY_BYTES:
        key = bytes.fromhex(text.decode("ascii"))
    elif len(data) == KEY_BYTES:
        key = data
    else:
        held = f"{len(text)} hex digits" if is_hex else f"{len(data)} bytes"
        raise SigningKeyError(
            f"{path} holds {held}: a key is {2 * KEY_BYTES} hex digits or {KEY_BYTES} raw bytes (make one with {MAKE_KEY})"
        )
    if not any(key):
        raise SigningKeyError(f"{path} is all zeros, which MAVLink reads as 'signing off' (make a key with {MAKE_KEY})")
    return key


def clock_timestamp() -> int:
    """Now as a signing timestamp: 10 us units since 2015-01-01."""
    return int((max(time.time(), EPOCH_2015) - EPOCH_2015) * 100_000)


def enable(mav: mavlink.MAVLink, key: bytes, link_id: int, streams: dict | None = None) -> None:
    """Sign what `mav` sends with `key` on `link_id`; drop what it parses unless signed with `key` (or RADIO_STATUS).

    `streams`: the last timestamp per stream, to share with a parser that replaces this one
    (the replay check must survive a reset)."""
    s = mav.signing
    s.secret_key, s.link_id, s.sign_outgoing = key, link_id, True
    s.timestamp = clock_timestamp()
    s.allow_unsigned_callback = _allow_unsigned
    if streams is not None:
        s.stream_timestamps = streams
    mav.check_signature = functools.partial(_check_signature, mav, mav.check_signature)


def keep_time(mav: mavlink.MAVLink) -> None:
    """Move the timestamp `mav` signs with up to the clock (never back)."""
    mav.signing.timestamp = max(mav.signing.timestamp, clock_timestamp())


def rejection(msg: mavlink.MAVLink_message) -> str | None:
    """For a BAD_DATA: "unsigned" or "bad_signature" if signing dropped it, None if it is malformed."""
    if msg.get_type() != "BAD_DATA" or msg.reason != REJECTED:
        return None
    return "bad_signature" if _signed(msg.data) else "unsigned"


def describe(msg: mavlink.MAVLink_message) -> str:
    """A packet signing dropped, for a log line: e.g. 'an unsigned COMMAND_LONG from system 245'."""
    data = msg.data
    if data[0] == mavlink.PROTOCOL_MARKER_V2:
        system, msg_id = data[5], data[7] | data[8] << 8 | data[9] << 16
    else:  # MAVLink 1 cannot be signed
        system, msg_id = data[3], data[5]
    kind = mavlink.mavlink_map.get(msg_id)
    name = kind.msgname if kind is not None else f"message {msg_id}"
    return f"{'a badly signed' if _signed(data) else 'an unsigned'} {name} from system {system}"


def _signed(data: bytes) -> bool:
    return data[0] == mavlink.PROTOCOL_MARKER_V2 and bool(data[2] & mavlink.MAVLINK_IFLAG_SIGNED)


def _allow_unsigned(_mav: mavlink.MAVLink, msg_id: int) -> bool:
    return msg_id in UNSIGNED_ALLOWED


def _check_signature(mav: mavlink.MAVLink, check, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    stream = (msgbuf[-13], src_system, src_component)
    before = mav.signing.stream_timestamps.get(stream)
    if check(msgbuf, src_system, src_component):
        return True
    if before is None:
        mav.signing.stream_timestamps.pop(stream, None)
    else:
        mav.signing.stream_timestamps[stream] = before
    return False
