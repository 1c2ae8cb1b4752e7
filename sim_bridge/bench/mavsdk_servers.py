"""Can MAVSDK's autopilot-side plugins carry the simulator's MAVLink surface for many vehicles?

Before hand-writing protocol code we measure it: N MAVSDK instances configured as
autopilots (system id i + 1, one `udpout://` connection each) in one Python process, each
with TelemetryServer, ActionServer, ParamServer and MissionRawServer, publishing the
simulator's stream set (position, local position, attitude at 20 Hz, extended sys state
5 Hz, OBSTACLE_DISTANCE 10 Hz through MavlinkDirectServer, sys status and home 1 Hz;
MAVSDK sends HEARTBEAT itself). The publisher runs in a child process so its CPU time,
RSS and threads are MAVSDK's alone; this process receives with plain sockets and
pymavlink, answers with a GCS heartbeat like a companion, and counts what arrives.
The existing pymavlink path (`sim_bridge.sim.telemetry.Telemetry` producers + `MAVLink.send`)
is timed per message for comparison.

    .venv/bin/python -m sim_bridge.bench.mavsdk_servers --vehicles 1 10 50

One line per N, then one JSON object with every number.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import selectors
import socket
import statistics
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

MAV = mavlink
RATE_HZ = 20.0
# stream -> ticks of the 20 Hz loop between two publishes
EVERY = {"position": 1, "position_velocity_ned": 1, "attitude": 1, "obstacle_distance": 2, "extended_sys_state": 4,
         "sys_status": 20, "home": 20}  # fmt: skip
GCS_SYSID = 245


def _proc_status(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return 0


def _pct(samples: list[float], q: float) -> float:
    s = sorted(samples)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


# ---- the MAVSDK side (child process) ---------------------------------------------------
def _publisher(ports: list[int], duration: float, out: mp.Queue) -> None:
    from mavsdk import ComponentType, Configuration, LogLevel, Mavsdk, log_subscribe
    from mavsdk.plugins.action_server import ActionServer
    from mavsdk.plugins.mavlink_direct_server import MavlinkDirectServer, MavlinkMessage
    from mavsdk.plugins.mission_raw_server import MissionRawServer
    from mavsdk.plugins.param_server import ParamServer
    from mavsdk.plugins.telemetry_server import (
        AngularVelocityBody,
        Battery,
        EulerAngle,
        Heading,
        LandedState,
        Position,
        PositionNed,
        PositionVelocityNed,
        TelemetryServer,
        VelocityNed,
        VtolState,
    )

    from sim_bridge.sim.params import Params

    errors: Counter[str] = Counter()

    def on_log(level, message, _file, _line) -> bool:
        if level >= LogLevel.WARN:
            errors[message] += 1
        return True  # MAVSDK prints nothing itself

    log_subscribe(on_log)
    rss0, threads0 = _proc_status("VmRSS"), _proc_status("Threads")
    t_setup = time.perf_counter()
    vehicles = []
    for i, port in enumerate(ports):
        cfg = Configuration.create_with_component_type(ComponentType.AUTOPILOT)
        cfg.system_id = i + 1
        m = Mavsdk(cfg)
        m.add_any_connection_with_handle(f"udpout://127.0.0.1:{port}")
        sc = m.server_component()
        tel, act, par, mis, raw = (TelemetryServer(sc), ActionServer(sc), ParamServer(sc), MissionRawServer(sc),
                                   MavlinkDirectServer(sc))  # fmt: skip
        act.set_armable(True, True)
        act.set_disarmable(True, True)
        act.set_allow_takeoff(True)
        params = Params()
        for name, _attr, meta in params.spec():
            value = params.get(name)
            if meta["type"] == MAV.MAV_PARAM_TYPE_INT32:
                par.provide_param_int(name, int(value))
            else:
                par.provide_param_float(name, value)
        vehicles.append((m, cfg, sc, tel, act, par, mis, raw))
    setup_s = time.perf_counter() - t_setup
    rss_setup = _proc_status("VmRSS")

    pos, vel, hdg = Position(47.397742, 8.545594, 488.0, 5.0), VelocityNed(1.0, 0.0, 0.0), Heading(0.0)
    pvn = PositionVelocityNed(PositionNed(1.0, 2.0, -5.0), VelocityNed(1.0, 0.0, 0.0))
    att, rates = EulerAngle(1.0, 2.0, 90.0, 0), AngularVelocityBody(0.0, 0.0, 0.1)
    battery = Battery(12.1, 95.0)
    lidar_json = json.dumps({"time_usec": 0, "sensor_type": 0, "distances": [301] * 72, "increment": 5,
                             "min_distance": 10, "max_distance": 300, "increment_f": 5.0, "angle_offset": 0.0,
                             "frame": MAV.MAV_FRAME_LOCAL_NED})  # fmt: skip

    def calls(v):
        _, _, _, tel, _, _, _, raw = v
        sysid = v[1].system_id
        return {
            "position": lambda: tel.publish_position(pos, vel, hdg),
            "position_velocity_ned": lambda: tel.publish_position_velocity_ned(pvn),
            "attitude": lambda: tel.publish_attitude(att, rates),
            "obstacle_distance": lambda: raw.send_message(
                MavlinkMessage("OBSTACLE_DISTANCE", sysid, 1, 0, 0, lidar_json)
            ),
            "extended_sys_state": lambda: tel.publish_extended_sys_state(VtolState.MC, LandedState.IN_AIR),
            "sys_status": lambda: tel.publish_sys_status(battery, False, True, True, True, True),
            "home": lambda: tel.publish_home(pos),
        }

    table = [calls(v) for v in vehicles]
    lat: dict[str, list[float]] = {k: [] for k in EVERY}
    published: Counter[str] = Counter()
    late_ticks = 0
    cpu0, t0 = time.process_time(), time.monotonic()
    tick = 0
    while True:
        now = time.monotonic()
        if now - t0 >= duration:
            break
        for streams in table:
            for name, fn in streams.items():
                if tick % EVERY[name] == 0:
                    a = time.perf_counter()
                    fn()
                    lat[name].append(time.perf_counter() - a)
                    published[name] += 1
        tick += 1
        wait = t0 + tick / RATE_HZ - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        else:
            late_ticks += 1
    t1, cpu1 = time.monotonic(), time.process_time()
    rss1, threads1 = _proc_status("VmRSS"), _proc_status("Threads")
    for v in vehicles:
        v[0].destroy()
    out.put({"t0": t0, "t1": t1, "cpu_s": cpu1 - cpu0, "setup_s": setup_s, "late_ticks": late_ticks, "ticks": tick,
             "rss_base_kb": rss0, "rss_setup_kb": rss_setup, "rss_end_kb": rss1, "threads_base": threads0,
             "threads": threads1, "published": dict(published), "lat": lat, "log": dict(errors)})  # fmt: skip


# ---- the receiving side (this process) ----------------------------------------------
@dataclass
class _Link:
    """What this process heard from one vehicle."""

    parser: Any  # mavlink.MAVLink (pymavlink has no types)
    peer: tuple[str, int] | None = None  # the vehicle's address, once it has sent
    arrivals: list[tuple[float, str, int]] = field(default_factory=list)  # (t, message type, system id)
    last_seq: int | None = None
    seq_gaps: int = 0


def run_mavsdk_case(n: int, duration: float) -> dict:
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        socks.append(s)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    child = ctx.Process(target=_publisher, args=([s.getsockname()[1] for s in socks], duration, q), daemon=True)
    child.start()
    sel = selectors.DefaultSelector()
    gcs = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=MAV.MAV_COMP_ID_MISSIONPLANNER)
    hb = gcs.heartbeat_encode(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs)
    probes = [gcs.param_request_read_encode(i + 1, 1, b"COM_OF_LOSS_T", -1).pack(gcs) for i in range(n)]
    state: list[_Link] = []  # per vehicle
    for s in socks:
        p = mavlink.MAVLink(None)
        p.robust_parsing = True
        state.append(_Link(p))
        sel.register(s, selectors.EVENT_READ, len(state) - 1)
    sent_probes = 0
    next_hb = 0.0
    result = None
    try:
        while result is None:
            for key, _ in sel.select(0.05):
                i = key.data
                link = state[i]
                while True:
                    try:
                        data, addr = socks[i].recvfrom(65535)
                    except BlockingIOError:
                        break
                    now = time.monotonic()
                    link.peer = addr
                    for msg in link.parser.parse_buffer(data) or []:
                        link.arrivals.append((now, msg.get_type(), msg.get_srcSystem()))
                        if msg.get_type() == "BAD_DATA":
                            continue
                        if link.last_seq is not None:
                            link.seq_gaps += (msg.get_seq() - link.last_seq - 1) % 256
                        link.last_seq = msg.get_seq()
            now = time.monotonic()
            if now >= next_hb:  # a companion's 1 Hz heartbeat and a parameter read, as with PX4
                for s, link, probe in zip(socks, state, probes, strict=True):
                    if link.peer is not None:
                        s.sendto(hb, link.peer)
                        s.sendto(probe, link.peer)
                sent_probes += 1
                next_hb = now + 1.0
            if not q.empty() or not child.is_alive():
                result = q.get(timeout=30.0)
    finally:
        child.join(timeout=30.0)
        sel.close()
        for s in socks:
            s.close()
    span = result["t1"] - result["t0"]
    seen: Counter[str] = Counter()
    wrong_sysid = 0
    per_vehicle_pos = []
    answered = 0  # vehicles that answered at least half of the parameter reads
    corrupt = []  # system ids of the vehicles whose link carried undecodable frames
    for i, arrivals in enumerate(link.arrivals for link in state):
        answered += sum(1 for _, k, _ in arrivals if k == "PARAM_VALUE") >= sent_probes // 2
        if any(k == "BAD_DATA" for _, k, _ in arrivals):
            corrupt.append(i + 1)
        inside = [(k, sid) for t, k, sid in arrivals if result["t0"] <= t <= result["t1"] + 0.1]
        seen.update(k for k, _ in inside)
        wrong_sysid += sum(1 for k, sid in inside if sid != i + 1 and k != "BAD_DATA")
        per_vehicle_pos.append(sum(1 for k, _ in inside if k == "GLOBAL_POSITION_INT") / span)
    all_lat = [x for v in result["lat"].values() for x in v]
    return {
        "vehicles": n,
        "wall_s": span,
        "cpu_per_wall_s": result["cpu_s"] / span,
        "cpu_per_vehicle": result["cpu_s"] / span / n,
        "rss_mb_per_vehicle": (result["rss_end_kb"] - result["rss_base_kb"]) / 1024.0 / n,
        "rss_mb_total": result["rss_end_kb"] / 1024.0,
        "threads": result["threads"],
        "threads_per_vehicle": (result["threads"] - result["threads_base"]) / n,
        "setup_s": result["setup_s"],
        "late_ticks": result["late_ticks"],
        "ticks": result["ticks"],
        "call_p50_us": _pct(all_lat, 0.5) * 1e6,
        "call_p99_us": _pct(all_lat, 0.99) * 1e6,
        "call_us": {k: [round(_pct(v, 0.5) * 1e6, 1), round(_pct(v, 0.99) * 1e6, 1)] for k, v in result["lat"].items()},
        "published_hz_per_vehicle": {k: v / span / n for k, v in result["published"].items()},
        "received_hz_per_vehicle": {k: v / span / n for k, v in sorted(seen.items())},
        "received_position_hz_min": min(per_vehicle_pos),
        "wrong_sysid": wrong_sysid,
        "seq_gaps": sum(link.seq_gaps for link in state),
        "corrupt_links": corrupt,
        "param_read_answered": f"{answered}/{n}",
        "exitcode": child.exitcode,
        "mavsdk_log": result["log"],
    }


# ---- the existing pymavlink path ------------------------------------------------------
def pymavlink_cost(repeats: int = 2000) -> dict:
    """Per-message CPU of `Telemetry` producer + `MAVLink.send` over a UDP socket, and the per-vehicle load."""
    from companion.frames import GeoOrigin
    from sim_bridge.sim.lidar import Lidar
    from sim_bridge.sim.mavlink_endpoint import DEFAULT_INTERVALS
    from sim_bridge.sim.telemetry import Telemetry
    from sim_bridge.sim.vehicle import Vehicle

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setblocking(False)
    addr = sink.getsockname()

    class _Out:
        def write(self, buf: bytes) -> None:
            try:
                tx.sendto(buf, addr)
            except BlockingIOError:
                pass

    mav = mavlink.MAVLink(_Out(), srcSystem=1, srcComponent=MAV.MAV_COMP_ID_AUTOPILOT1)
    boot = time.monotonic()
    tel = Telemetry(mav, Vehicle((1.0, 2.0)), GeoOrigin(47.397742, 8.545594, 488.0), Lidar([], 3.0), boot)
    per_msg = {}
    for mid, produce in tel.producers.items():
        samples = []
        for _ in range(repeats):
            a = time.perf_counter()
            mav.send(produce(time.monotonic()))
            samples.append(time.perf_counter() - a)
            if len(samples) % 200 == 0:  # keep the sink's buffer from filling
                sink.setblocking(False)
                try:
                    while sink.recv(65535):
                        pass
                except BlockingIOError:
                    pass
        per_msg[MAV.mavlink_map[mid].msgname] = (statistics.median(samples), _pct(samples, 0.99))
    sink.close()
    tx.close()
    streams = {MAV.mavlink_map[mid].msgname: 1.0 / dt for mid, dt in DEFAULT_INTERVALS.items()}
    cpu = sum(hz * per_msg[name][0] for name, hz in streams.items())
    all_p50 = statistics.median(per_msg[name][0] for name in streams)
    return {
        "message_us": {k: [round(v[0] * 1e6, 1), round(v[1] * 1e6, 1)] for k, v in per_msg.items()},
        "streams_hz": streams,
        "cpu_per_vehicle": cpu,
        "msgs_hz_per_vehicle": sum(streams.values()),
        "median_message_us": all_p50 * 1e6,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="bench_mavsdk_servers", description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 10, 50])
    ap.add_argument("--duration", type=float, default=10.0, help="publishing time per N, s")
    a = ap.parse_args(argv)
    rows = []
    for n in a.vehicles:
        r = run_mavsdk_case(n, a.duration)
        rows.append(r)
        rx = r["received_hz_per_vehicle"]
        print(
            f"mavsdk N={n:3d}: call p50 {r['call_p50_us']:.1f} us p99 {r['call_p99_us']:.1f} us, "
            f"CPU {r['cpu_per_wall_s'] * 100:.1f} % ({r['cpu_per_vehicle'] * 100:.2f} %/vehicle), "
            f"RSS {r['rss_mb_per_vehicle']:.2f} MB/vehicle ({r['rss_mb_total']:.0f} MB), "
            f"threads {r['threads']} ({r['threads_per_vehicle']:.1f}/vehicle), "
            f"published {sum(r['published_hz_per_vehicle'].values()):.1f} Hz/vehicle, "
            f"received {sum(rx.values()):.1f} Hz/vehicle (GLOBAL_POSITION_INT {rx.get('GLOBAL_POSITION_INT', 0):.1f},"
            f" min {r['received_position_hz_min']:.1f}), late ticks {r['late_ticks']}/{r['ticks']}, "
            f"param reads answered {r['param_read_answered']}, seq gaps {r['seq_gaps']}, "
            f"BAD_DATA from {r['corrupt_links'] or 'none'}, exit {r['exitcode']}, "
            f"MAVSDK warnings/errors {sum(r['mavsdk_log'].values())}",
            flush=True,
        )
    py = pymavlink_cost()
    print(
        f"pymavlink Telemetry+send: median {py['median_message_us']:.1f} us/message, "
        f"{py['msgs_hz_per_vehicle']:.0f} msgs/s/vehicle -> CPU {py['cpu_per_vehicle'] * 100:.2f} %/vehicle "
        f"({py['cpu_per_vehicle'] * 5000:.1f} % for 50)",
        flush=True,
    )
    print(json.dumps({"mavsdk": rows, "pymavlink": py}))


if __name__ == "__main__":
    main()
