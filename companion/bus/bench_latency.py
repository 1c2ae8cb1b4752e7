"""Benchmark: publish-to-accept latency between two SwarmBus sessions on loopback.

`python -m companion.bus.bench_latency [--rate 20] [--seconds 10] [--port 27600]`

Measures from just before `publish()` to the end of the receiver's decode-and-file
step (the moment a neighbour is visible to `neighbours()`), both sessions in this
process so one monotonic clock times both ends. Prints p50/p90/p99/max in ms.
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np

from companion.bus.wire import StateMessage, encode_state
from companion.bus.zenoh_bus import SwarmBus


class _TimedBus(SwarmBus):
    """A receiving bus that notes when each seq from drone 0 has been filed."""

    def __init__(self, *args, **kwargs) -> None:
        self.arrivals: dict[int, float] = {}
        self._arrivals_lock = threading.Lock()
        super().__init__(*args, **kwargs)

    def _receive(self, key: str, payload: bytes) -> None:
        super()._receive(key, payload)
        done = time.monotonic()
        seq = int.from_bytes(payload[4:8], "little") if len(payload) >= 8 else -1
        with self._arrivals_lock:
            self.arrivals.setdefault(seq, done)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=20.0, help="publish rate, Hz")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--port", type=int, default=27600, help="uses this port and the next")
    ap.add_argument("--horizon", type=int, default=15, help="trajectory points per message")
    args = ap.parse_args()

    a_ep, b_ep = f"tcp/127.0.0.1:{args.port}", f"tcp/127.0.0.1:{args.port + 1}"
    with SwarmBus("bench", 0, [a_ep], [b_ep]) as sender, _TimedBus("bench", 1, [b_ep], [a_ep]) as receiver:
        traj = np.cumsum(np.full((args.horizon, 3), 0.03), axis=0)
        sent: dict[int, float] = {}
        seq = 0
        # Warm up until the receiver is matched, so start-up does not count as latency.
        while not receiver.arrivals:
            seq += 1
            sender.publish(
                StateMessage(0, seq, time.time(), np.zeros(3), np.zeros(3), trajectory=traj, trajectory_dt=0.3)
            )
            time.sleep(0.05)
        warm = seq
        period = 1.0 / args.rate
        next_t = time.monotonic()
        end = next_t + args.seconds
        size = 0
        while next_t < end:
            seq += 1
            msg = StateMessage(0, seq, time.time(), np.zeros(3), np.zeros(3), trajectory=traj, trajectory_dt=0.3)
            size = len(encode_state(msg))
            sent[seq] = time.monotonic()
            sender.publish(msg)
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        time.sleep(0.2)
        lat = np.array([(receiver.arrivals[s] - t0) * 1e3 for s, t0 in sent.items() if s in receiver.arrivals])
        lost = len(sent) - len(lat)
        counters = receiver.counters()
    p50, p90, p99 = np.percentile(lat, [50, 90, 99])
    print(
        f"{len(sent)} msgs of {size} B at {args.rate:g} Hz (after {warm} warm-up): "
        f"latency p50 {p50:.3f} ms, p90 {p90:.3f} ms, p99 {p99:.3f} ms, max {lat.max():.3f} ms; lost {lost}"
    )
    print(f"receiver counters: {counters}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
