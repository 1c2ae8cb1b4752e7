"""Zenoh key expressions of the swarm namespace, in one place so every publisher and
subscriber (and a third-party tool) agree. Everything lives under `swarm/<swarm_id>/`:
each drone's keys under `drone/<id>/` (so access control can give a drone its own
subtree), operator commands on `command`."""

from __future__ import annotations

_FORBIDDEN = set("/*$?#")


def check_swarm_id(swarm_id: str) -> str:
    """A swarm id must be one non-empty key chunk, else it would silently widen or split the namespace."""
    if not isinstance(swarm_id, str) or not swarm_id or _FORBIDDEN & set(swarm_id) or swarm_id.strip() != swarm_id:
        raise ValueError(
            f"swarm_id must be a non-empty name without '/', '*', '$', '?', '#' or edge spaces, got {swarm_id!r}"
        )
    return swarm_id


def state_key(swarm_id: str, drone_id: int) -> str:
    """Where drone `drone_id` publishes its StateMessage."""
    return f"swarm/{check_swarm_id(swarm_id)}/drone/{int(drone_id)}/state"


def all_states_key(swarm_id: str) -> str:
    """Matches every drone's state key in the swarm."""
    return f"swarm/{check_swarm_id(swarm_id)}/drone/*/state"


def command_key(swarm_id: str) -> str:
    """Where the operator publishes commands for the whole swarm (each names the drones it is for)."""
    return f"swarm/{check_swarm_id(swarm_id)}/command"


def ack_key(swarm_id: str, drone_id: int) -> str:
    """Where drone `drone_id` acknowledges commands."""
    return f"swarm/{check_swarm_id(swarm_id)}/drone/{int(drone_id)}/ack"


def all_acks_key(swarm_id: str) -> str:
    return f"swarm/{check_swarm_id(swarm_id)}/drone/*/ack"


def status_key(swarm_id: str, drone_id: int) -> str:
    """The queryable where drone `drone_id` answers status queries."""
    return f"swarm/{check_swarm_id(swarm_id)}/drone/{int(drone_id)}/status"


def all_status_key(swarm_id: str) -> str:
    return f"swarm/{check_swarm_id(swarm_id)}/drone/*/status"


def drone_id_from_key(key: str, leaf: str) -> int | None:
    """The drone id in `swarm/<s>/drone/<id>/<leaf>`, or None when the key is not of that form."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != "swarm" or parts[2] != "drone" or parts[4] != leaf:
        return None
    try:
        return int(parts[3])
    except ValueError:
        return None


def drone_id_from_state_key(key: str) -> int | None:
    """The drone id a state key claims, or None when the key is not a state key (lets us cross-check the payload)."""
    return drone_id_from_key(key, "state")
