"""Mutations for the fuzz command: of bytes (bus payloads, MAVLink frames) and of TOML trees (scenarios, configs).

Each mutation is explicit data (a kind, a place, a value), so the seeded fuzz command and
the hypothesis tests draw from the same set and a failing case can be printed and replayed.
"""

from __future__ import annotations

import copy
import math
import random
import struct
from typing import Any

# float32 numbers a buggy sender produces
ODD_FLOATS = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, 0.0, -0.0, -1.0, 1e9)
_TYPED_OVER = "=[]{}\"'#.,\n x0-"

# --- bytes ----------------------------------------------------------------------------------

BYTE_MUTATIONS = ("flip", "set", "truncate", "append", "delete", "splice", "odd_float")


def mutate_bytes(data: bytes, kind: str, where: float, value: int, other: bytes = b"") -> bytes:
    """`data` changed by one mutation at relative position `where` (0..1); `value` is a byte or a count."""
    b = bytearray(data)
    i = min(int(where * len(b)), max(len(b) - 1, 0))
    if kind == "flip" and b:
        b[i] ^= 1 << (value % 8)
    elif kind == "set" and b:
        b[i] = value % 256
    elif kind == "truncate":
        del b[i:]
    elif kind == "append":
        b += bytes((value * 31 + k * 17) % 256 for k in range(value % 64 + 1))
    elif kind == "delete":
        del b[i : i + value % 8 + 1]
    elif kind == "splice":
        b = b[:i] + other[i:]
    elif kind == "odd_float":
        i -= i % 4  # an aligned float32 field
        b[i : i + 4] = struct.pack("<f", ODD_FLOATS[value % len(ODD_FLOATS)] if value % 3 else math.inf)[: len(b) - i]
    return bytes(b)


def random_mutated(rng: random.Random, data: bytes, pool: list[bytes]) -> bytes:
    """One to three seeded mutations of `data` (splices take a second sample from `pool`)."""
    for _ in range(rng.randint(1, 3)):
        data = mutate_bytes(data, rng.choice(BYTE_MUTATIONS), rng.random(), rng.randrange(256), rng.choice(pool))
    return data


def random_bytes(rng: random.Random, max_len: int, prefixes: tuple[bytes, ...] = ()) -> bytes:
    """Noise of any length, sometimes after a prefix that gets it past a first check (a magic, a start byte)."""
    body = rng.randbytes(rng.randrange(max_len + 1))
    return rng.choice(prefixes) + body if prefixes and rng.random() < 0.5 else body


# --- TOML trees -----------------------------------------------------------------------------

TREE_MUTATIONS = ("delete", "wrong_type", "out_of_range", "non_finite", "unknown_key", "typo_key", "resize", "swap")
VALUES: dict[str, tuple] = {
    "delete": (None,),
    "wrong_type": ("fast", True, [], {}, [1, "a"], {"x": 1}, 7, -2.5, "", [[0, 0], [1]]),
    "out_of_range": (-1, 0, -1e9, 1e9, 2**63 - 1, -(2**63), 1e308, 0.5, 65536, 254, 100000),
    "non_finite": (math.nan, math.inf, -math.inf),
    "unknown_key": ("extra", "spedd", "Speed", "x", "drones_"),
    "typo_key": (0, 1, 2, 3),
    "resize": (0, 1, 2, 3, 70),
    "swap": (0, 1, 2),
}

Path_ = tuple[str | int, ...]


def paths(tree: Any, prefix: Path_ = ()) -> list[Path_]:
    """Every place in the tree: each table key, each list item, depth first."""
    out: list[Path_] = []
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    for k, v in items:
        out.append((*prefix, k))
        out += paths(v, (*prefix, k))
    return out


def eligible(tree: dict, kind: str) -> list[Path_]:
    """The places a mutation of this kind applies to."""
    everywhere = paths(tree)
    at = {p: _get(tree, p) for p in everywhere}
    if kind in ("out_of_range", "non_finite"):
        return [p for p in everywhere if isinstance(at[p], int | float) and not isinstance(at[p], bool)]
    if kind == "unknown_key":
        return [(), *(p for p in everywhere if isinstance(at[p], dict))]
    if kind == "typo_key":
        return [p for p in everywhere if isinstance(p[-1], str)]
    if kind in ("resize", "swap"):
        return [p for p in everywhere if isinstance(at[p], list) and at[p]]
    return everywhere


def _get(tree: Any, path: Path_) -> Any:
    for k in path:
        tree = tree[k]
    return tree


def mutate_tree(tree: dict, kind: str, path: Path_, value: Any) -> dict:
    """A changed deep copy of `tree`: `kind` (TREE_MUTATIONS) at `path` (one of `eligible`) with `value` (VALUES)."""
    tree = copy.deepcopy(tree)
    if kind == "unknown_key":  # the one kind that also applies at the root, path ()
        _get(tree, path)[value] = 1.0
        return tree
    parent, key = _get(tree, path[:-1]), path[-1]
    if kind == "delete":
        del parent[key]
    elif kind in ("wrong_type", "out_of_range", "non_finite"):
        parent[key] = copy.deepcopy(value)
    elif kind == "typo_key":
        name = str(key)
        i = value % len(name)
        parent[name[:i] + name[i + 1 :] if len(name) > 1 else name + "_"] = parent.pop(key)
    elif kind == "resize":
        items = parent[key]
        parent[key] = (items * (value // len(items) + 1))[:value]
    elif kind == "swap":
        items = parent[key]
        i, j = value % len(items), (value + 1) % len(items)
        items[i], items[j] = items[j], items[i]  # e.g. a polygon's vertices: now self-intersecting
    return tree


def random_tree_mutation(rng: random.Random, tree: dict) -> tuple[str, Path_, Any]:
    """A seeded (kind, path, value) that `mutate_tree` can apply to `tree`."""
    while True:
        kind = rng.choice(TREE_MUTATIONS)
        if places := eligible(tree, kind):
            return kind, rng.choice(places), rng.choice(VALUES[kind])


TEXT_MUTATIONS = ("drop_line", "repeat_line", "set_char", "cut")


def mutate_text(text: str, kind: str, where: float, value: int) -> str:
    """The file's text changed by hand, badly: a line lost or pasted twice, a character typed over, a cut file."""
    lines = text.splitlines(keepends=True)
    i = min(int(where * len(lines)), len(lines) - 1)
    if kind == "drop_line":
        del lines[i]
    elif kind == "repeat_line":
        lines.insert(i, lines[i])
    elif kind == "set_char":
        j = min(int(where * len(text)), len(text) - 1)
        return text[:j] + _TYPED_OVER[value % len(_TYPED_OVER)] + text[j + 1 :]
    elif kind == "cut":
        return text[: int(where * len(text))]
    return "".join(lines)
