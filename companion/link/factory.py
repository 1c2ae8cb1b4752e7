"""Open the autopilot link a configuration asks for: a backend (pymavlink or MAVSDK) speaking a dialect."""

from __future__ import annotations

from companion.link.dialect import dialect_named
from companion.link.mavlink_link import MavlinkLink


def open_link(url: str, dialect: str, backend: str, source_system: int) -> MavlinkLink:
    """`backend` "pymavlink" (MAVSDK's joins it); `dialect` a name of `companion.link.dialect`."""
    if backend != "pymavlink":
        raise ValueError(f"autopilot.backend {backend!r} is not available")
    return MavlinkLink(url, source_system=source_system, dialect=dialect_named(dialect))
