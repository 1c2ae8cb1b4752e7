"""Injected bus faults, for fault-injection flights only: a partition, false positions, delay and loss.

A drone's `[faults]` config section switches them on, and only with `allow = true` (as PX4
accepts injected failures only with SYS_FAILURE_EN = 1), so a field config cannot carry one by
accident. Each window starts `at_s` seconds after this companion accepted the operator's start
(`start_clock`) and lasts `duration_s` (unset: until the end). The hooks sit at the bus's two
edges (what it publishes, what it hears) and nowhere else, so the controllers see only what a
real faulty network or a faulty neighbour would give them:
- partition: nothing goes out, nothing comes in (this drone's Zenoh traffic is cut);
- liar: this drone's published position and predicted trajectory are shifted `offset_m` north;
- bus: what this drone publishes is lost with probability `loss` and the rest delayed `delay_ms`.
"""

from __future__ import annotations

import dataclasses
import heapq
import random
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from companion.bus.wire import StateMessage
from companion.settings import KeyProblem, Strict


class FaultWindow(Strict):
    kind: Literal["partition", "liar", "bus"]
    at_s: float = Field(ge=0.0, le=3600.0, description="seconds after this drone accepted the start")
    duration_s: float | None = Field(default=None, gt=0.0, le=3600.0, description="unset: until the end")
    offset_m: float = Field(default=3.0, ge=0.0, le=50.0, description="liar: published position shifted north")
    delay_ms: float = Field(default=0.0, ge=0.0, le=5000.0, description="bus: every published message delayed")
    loss: float = Field(default=0.0, ge=0.0, le=1.0, description="bus: fraction of published messages lost")


class FaultsSection(Strict):
    allow: bool = Field(default=False, description="must be true for any injected fault (like PX4's SYS_FAILURE_EN)")
    inject: list[FaultWindow] = []

    @model_validator(mode="after")
    def _allowed(self) -> FaultsSection:
        if self.inject and not self.allow:
            raise KeyProblem(
                "allow", "faults.inject is set but faults.allow is false: set it true only for a fault-injection test"
            )
        return self


class BusFaults:
    """The active windows of one drone's `[faults]`, applied by SwarmBus at publish and receive."""

    def __init__(
        self, windows: list[FaultWindow], seed: int = 0, monotonic: Callable[[], float] = time.monotonic
    ) -> None:
        self.windows = list(windows)
        self._mono = monotonic
        self._epoch: float | None = None
        self._rng = random.Random(seed)
        self._lock = threading.Condition()
        self._queue: list[tuple[float, int, bytes, Callable[[bytes], None]]] = []
        self._n = 0
        self._worker: threading.Thread | None = None
        self._closed = False
        self.counts: Counter[str] = Counter()

    def start_clock(self) -> None:
        """The operator's start: the windows count from the first one (a later start, e.g. a resume, does not)."""
        if self._epoch is None:
            self._epoch = self._mono()

    def active(self, kind: str) -> FaultWindow | None:
        if self._epoch is None:
            return None
        t = self._mono() - self._epoch
        for w in self.windows:
            if w.kind == kind and w.at_s <= t and (w.duration_s is None or t < w.at_s + w.duration_s):
                return w
        return None

    def outgoing(self, msg: StateMessage) -> StateMessage:
        """The state as this drone will publish it: a liar's shifted north by offset_m."""
        w = self.active("liar")
        if w is None:
            return msg
        self.counts["fault_lied"] += 1
        shift = np.array([0.0, w.offset_m, 0.0])
        trajectory = np.asarray(msg.trajectory, dtype=float).reshape(-1, 3) + shift
        return dataclasses.replace(msg, position=np.asarray(msg.position) + shift, trajectory=trajectory)

    def send(self, payload: bytes, put: Callable[[bytes], None]) -> bool:
        """Put `payload` now, later or never; False when the fault swallowed it."""
        if self.active("partition") is not None:
            self.counts["fault_cut_out"] += 1
            return False
        w = self.active("bus")
        if w is not None and self._rng.random() < w.loss:
            self.counts["fault_lost"] += 1
            return False
        if w is None or w.delay_ms <= 0.0:
            put(payload)
            return True
        self.counts["fault_delayed"] += 1
        with self._lock:
            self._n += 1
            heapq.heappush(self._queue, (self._mono() + w.delay_ms / 1e3, self._n, payload, put))
            if self._worker is None:
                self._worker = threading.Thread(target=self._deliver, name="bus-fault-delay", daemon=True)
                self._worker.start()
            self._lock.notify()
        return True

    def drops_incoming(self) -> bool:
        """A partition: what a neighbour sent never reaches this drone (counted)."""
        if self.active("partition") is None:
            return False
        self.counts["fault_cut_in"] += 1
        return True

    def _deliver(self) -> None:
        with self._lock:
            while not self._closed:
                if not self._queue:
                    self._lock.wait()
                    continue
                due = self._queue[0][0] - self._mono()
                if due > 0.0:
                    self._lock.wait(due)
                    continue
                _, _, payload, put = heapq.heappop(self._queue)
                try:
                    put(payload)
                except Exception:  # noqa: BLE001 - the session closed under a delayed message: it is lost
                    self.counts["fault_lost"] += 1

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify()
