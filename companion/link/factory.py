"""Open the autopilot link a configuration asks for: a backend (pymavlink or MAVSDK) speaking a dialect."""

from __future__ import annotations

from pathlib import Path

from companion.errors import UserError
from companion.frames import GeoOrigin
from companion.link import ardupilot, px4, signing
from companion.link.dialect import Dialect
from companion.link.mavlink_link import MavlinkLink
from companion.link.protocol import AutopilotLink

DIALECTS = {"px4": px4.DIALECT, "ardupilot": ardupilot.DIALECT}


def dialect_named(name: str) -> Dialect:
    """The dialect of `autopilot.dialect` (the config allows only these names)."""
    return DIALECTS[name]


def open_link(
    url: str,
    dialect: str,
    backend: str,
    source_system: int,
    origin: GeoOrigin,
    baud: int | None = None,
    tlog: Path | None = None,
    signing_key: Path | None = None,
) -> AutopilotLink:
    """`backend` "pymavlink" or "mavsdk" (loaded only when asked for); `dialect` a name of `DIALECTS`;
    `origin` the swarm's, which every position is relative to; `baud` for a serial `url`; `tlog` a file to
    record the MAVLink traffic in; `signing_key` a key file (`companion.link.signing.read_key`): sign what
    is sent, drop what the autopilot does not sign with it. Typed as the protocol, so mypy checks that both
    backends implement it."""
    if backend == "mavsdk":
        if signing_key is not None:  # the config refuses this with the fix (AutopilotSection)
            raise ValueError("the mavsdk backend cannot sign MAVLink")
        from companion.link.mavsdk_link import MavsdkLink

        return MavsdkLink(url, source_system, dialect_named(dialect), origin, baud=baud, tlog=tlog)
    if backend != "pymavlink":
        raise ValueError(f"autopilot.backend {backend!r} is not available")
    try:
        key = signing.read_key(signing_key) if signing_key is not None else None
    except signing.SigningKeyError as exc:
        raise UserError(f"autopilot.signing_key: {exc}") from None
    return MavlinkLink(url, source_system, dialect_named(dialect), origin, baud=baud, tlog=tlog, signing_key=key)
