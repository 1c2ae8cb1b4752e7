"""Open the autopilot link a configuration asks for: a backend (pymavlink or MAVSDK) speaking a dialect."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from companion.link.dialect import dialect_named
from companion.link.mavlink_link import MavlinkLink

if TYPE_CHECKING:
    from companion.link.mavsdk_link import MavsdkLink


def open_link(
    url: str, dialect: str, backend: str, source_system: int, baud: int | None = None, tlog: Path | None = None
) -> MavlinkLink | MavsdkLink:
    """`backend` "pymavlink" or "mavsdk" (loaded only when asked for); `dialect` a name of `companion.link.dialect`;
    `baud` for a serial `url`; `tlog` a file to record the MAVLink traffic in."""
    if backend == "mavsdk":
        from companion.link.mavsdk_link import MavsdkLink

        return MavsdkLink(url, source_system=source_system, dialect=dialect_named(dialect), baud=baud, tlog=tlog)
    if backend != "pymavlink":
        raise ValueError(f"autopilot.backend {backend!r} is not available")
    return MavlinkLink(url, source_system=source_system, dialect=dialect_named(dialect), baud=baud, tlog=tlog)
