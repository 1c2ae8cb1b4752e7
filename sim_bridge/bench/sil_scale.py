"""How large a swarm the full multi-process SIL carries at real time on this machine.

    python -m sim_bridge.bench.sil_scale --drones 5,10,20,30,50 [--controller prc] [--scenario open-field]

Each N is one real `swarm-sil run` (the simulator and N companion processes, real sockets),
one after the other. The numbers come from the run itself: deadline misses and tick times
from the companions' flight logs and the simulator's loop line (both summarised in
`metrics.json` under `realtime`), startup and success from `metrics.json`. Only CPU and
memory are measured from outside, by reading /proc for the run's process tree every second
(a thread-level breakdown every few seconds), because a process cannot see the others.
CPU % is over the window in which every drone was in its mission, else any drone (100 % = one core).

The load average before and after each run is printed with it: on a shared machine other
work inflates misses and CPU, and the table is only comparable at a similar load.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import tomli_w

from companion.errors import UserError, run_cli
from companion.scenario import load_scenario, resolve_scenario

CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE = os.sysconf("SC_PAGE_SIZE")
SAMPLE_S = 1.0
THREAD_SAMPLE_EVERY = 3  # thread-level breakdown every third sample: thousands of /proc files at N = 50
COLUMNS = (
    "drones", "controller", "formation", "range_m", "success", "outcome", "mission_miss_pct", "miss_pct", "worst_drone_miss_pct",
    "tick_ms_p50", "tick_ms_p99", "sim_rtf", "sim_late_pct", "sim_busy", "sim_tick_ms_p99", "cpu_total_pct",
    "cpu_sim_pct", "cpu_companion_mean_pct", "rss_total_mb", "startup_s", "travel_time_s", "load_before", "load_after",
)  # fmt: skip


def _stat(path: str) -> tuple[str, float] | None:
    """(comm, CPU seconds) of a /proc stat file, None if the process or thread is gone."""
    try:
        text = Path(path).read_text()
    except OSError:
        return None
    comm = text[text.index("(") + 1 : text.rindex(")")]
    fields = text[text.rindex(")") + 2 :].split()
    return comm, (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _role(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "gone"
    text = b" ".join(cmd).decode(errors="replace")
    if "sim_bridge.sim.main" in text:
        return "sim"
    if "companion.daemon.main" in text:
        return "companion"
    if "sim_bridge.sil.cli" in text:
        return "launcher"
    return "other"  # e.g. gcc compiling the PRC solver on a cold cache


class TreeSampler:
    """CPU seconds and RSS of a process and its descendants, sampled from /proc."""

    def __init__(self, root: int) -> None:
        self.root = root
        self.roles: dict[int, str] = {}
        self.cpu: dict[int, float] = {}  # pid -> latest CPU s (kept after it exits)
        self.timeline: list[tuple[float, dict[str, float]]] = []  # (wall time, CPU s by role)
        self.threads: list[tuple[float, dict[tuple[str, str], float]]] = []  # (wall, CPU s by (role, thread))
        self.peak_rss: dict[str, float] = defaultdict(float)  # role -> peak of the summed RSS, bytes
        self._n = 0

    def sample(self) -> None:
        pids, todo = [], [self.root]
        while todo:
            pid = todo.pop()
            pids.append(pid)
            todo += _children(pid)
        rss: dict[str, float] = defaultdict(float)
        threads: dict[tuple[str, str], float] = defaultdict(float)
        with_threads = self._n % THREAD_SAMPLE_EVERY == 0
        for pid in pids:
            role = _role(pid)  # again each time: a child shows its parent's command until it execs
            if role == "gone":
                continue
            self.roles[pid] = role
            st = _stat(f"/proc/{pid}/stat")
            if st is None:
                continue
            self.cpu[pid] = st[1]
            try:
                rss[role] += int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE
            except OSError:
                pass
            if with_threads:
                for tid in os.listdir(f"/proc/{pid}/task") if os.path.isdir(f"/proc/{pid}/task") else []:
                    if (ts := _stat(f"/proc/{pid}/task/{tid}/stat")) is not None:
                        threads[(role, re.sub(r"\d+", "N", ts[0]))] += ts[1]
        for role, v in rss.items():
            self.peak_rss[role] = max(self.peak_rss[role], v)
        self.peak_rss["total"] = max(self.peak_rss["total"], sum(rss.values()))
        by_role: dict[str, float] = defaultdict(float)
        for pid, c in self.cpu.items():
            by_role[self.roles[pid]] += c
        now = time.time()
        self.timeline.append((now, dict(by_role)))
        if with_threads:
            self.threads.append((now, dict(threads)))
        self._n += 1

    @staticmethod
    def _between(series: list, a: float, b: float) -> tuple[float, dict, dict] | None:
        inside = [(t, v) for t, v in series if a <= t <= b]
        if len(inside) < 2:
            return None
        (t0, v0), (t1, v1) = inside[0], inside[-1]
        return t1 - t0, v0, v1

    def cpu_pct(self, a: float, b: float) -> dict[str, float]:
        """CPU % by role between wall times a and b (100 = one core)."""
        span = self._between(self.timeline, a, b)
        if span is None:
            return {}
        dt, v0, v1 = span
        return {role: 100.0 * (v1[role] - v0.get(role, 0.0)) / dt for role in v1}

    def thread_pct(self, a: float, b: float) -> dict[tuple[str, str], float]:
        span = self._between(self.threads, a, b)
        if span is None:
            return {}
        dt, v0, v1 = span
        return {k: 100.0 * (v1[k] - v0.get(k, 0.0)) / dt for k in v1}


def grid_scenario(path: Path, n: int, out: Path) -> Path:
    """The scenario flown by n drones in a grid at its formation spacing, starting in their slots.

    The bundled shapes keep their size as n grows (a pentagon is a ring of radius `spacing`: at 20
    drones its slots are 0.38 m apart, less than two radii), so at scale a flight would fail by
    geometry, not by time. Rows of ceil(sqrt(n)) across the travel direction, one spacing apart, and
    starts in the slots (around the scenario's start centre) make the flight a test of keeping the
    formation in real time, not of forming up 50 drones from a random scatter."""
    sc = load_scenario(path)
    cols = math.ceil(math.sqrt(n))
    d = sc.formation.spacing
    slots = [[-(k // cols) * d, ((cols - 1) / 2 - k % cols) * d] for k in range(n)]  # [forward, left]
    ux, uy = sc.mission.u_ref
    cx, cy = sc.swarm.start_center
    starts = [[cx + f * ux - left * uy, cy + f * uy + left * ux] for f, left in slots]
    data = sc.model_dump(exclude_none=True)
    data["name"] = f"{sc.name}-grid-{n}"
    data["formation"] = {"shape": "custom", "spacing": d, "offsets": slots}
    data["swarm"] = {**data["swarm"], "drones": n, "start_positions": starts}
    data["swarm"].pop("start_spread", None)
    data["mission"]["direction"] = list(data["mission"]["direction"])
    target = out / f"{data['name']}.toml"
    target.write_text(tomli_w.dumps(data))
    load_scenario(target)  # as swarm-sil run will: a mistake here is ours
    return target


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def fly(n: int, args: argparse.Namespace, out: Path) -> tuple[dict, dict]:
    """One `swarm-sil run` with n drones; its row and the CPU breakdown by (role, thread)."""
    out.mkdir(parents=True, exist_ok=True)
    scenario = resolve_scenario(args.scenario)
    if args.formation == "grid":
        scenario = grid_scenario(scenario, n, out.parent)
    cmd = [
        sys.executable, "-m", "sim_bridge.sil.cli", "run", str(scenario), "--drones", str(n),
        "--controller", args.controller, "--out", str(out),
        "--mavlink-base-port", str(args.mavlink_base_port), "--zenoh-base-port", str(args.zenoh_base_port),
        *(["--neighbour-range", str(args.neighbour_range)] if args.neighbour_range else []),
        *(["--timeout", str(args.timeout)] if args.timeout else []), *args.extra,
    ]  # fmt: skip
    load_before = _load()
    with (out.parent / f"{out.name}.log").open("w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        sampler = TreeSampler(proc.pid)
        try:
            while proc.poll() is None:
                sampler.sample()
                time.sleep(SAMPLE_S)
        except KeyboardInterrupt:
            proc.terminate()  # the launcher stops its children and still writes its metrics
            proc.wait()
            raise
    row: dict = {
        "drones": n,
        "controller": args.controller,
        "formation": args.formation,
        "range_m": args.neighbour_range,
        "load_before": load_before,
        "load_after": _load(),
    }
    metrics_path = out / "metrics.json"
    if not metrics_path.exists():
        return {**row, "success": False, "outcome": f"no metrics.json (exit {proc.returncode})"}, {}
    m = json.loads(metrics_path.read_text())
    comp, sim = m["realtime"]["companion"], m["realtime"]["sim_mission"] or {}
    # CPU over the window in which every drone flew; if they never all did (e.g. held by their overrun
    # failsafe one by one), over the window in which any did
    window = m["realtime"]["mission_window"] or m["realtime"].get("any_mission_window")
    cpu = sampler.cpu_pct(*window) if window else {}
    threads = sampler.thread_pct(*window) if window else {}
    row.update(
        success=m["success"], outcome=m["outcome"], travel_time_s=m.get("travel_time_s"),
        mission_miss_pct=comp["mission_miss_pct"], miss_pct=comp["miss_pct"],
        worst_drone_miss_pct=comp["worst_drone_miss_pct"], tick_ms_p50=comp["tick_ms_p50"],
        tick_ms_p99=comp["tick_ms_p99"], sim_rtf=sim.get("real_time_factor"), sim_late_pct=sim.get("late_pct"),
        sim_busy=sim.get("busy"), sim_tick_ms_p99=sim.get("tick_ms_p99_worst_window"),
        cpu_total_pct=round(sum(cpu.values()), 1) if cpu else None,
        cpu_sim_pct=round(cpu["sim"], 1) if "sim" in cpu else None,
        cpu_companion_mean_pct=round(cpu["companion"] / n, 2) if "companion" in cpu else None,
        rss_total_mb=round(sampler.peak_rss["total"] / 2**20), startup_s=m["start"].get("startup_s"),
    )  # fmt: skip
    return row, threads


def _cell(v: object) -> str:
    if v is None:
        return "—"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _table(rows: list[dict]) -> str:
    head = "| " + " | ".join(COLUMNS) + " |"
    rule = "|" + "|".join("---" for _ in COLUMNS) + "|"
    return "\n".join([head, rule, *("| " + " | ".join(_cell(r.get(c)) for c in COLUMNS) + " |" for r in rows)])


def _breakdown(n: int, threads: dict[tuple[str, str], float], top: int = 12) -> str:
    lines = [f"CPU by thread, N = {n}, mission window (% of one core; companion rows summed over the drones):"]
    for (role, name), pct in sorted(threads.items(), key=lambda kv: -kv[1])[:top]:
        lines.append(f"  {pct:7.1f} %  {role:<9} {name}")
    return "\n".join(lines)


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.bench.sil_scale", description=__doc__.split("\n\n")[0])
    ap.add_argument("--drones", default="5,10,20,30,50", help="comma-separated swarm sizes (default %(default)s)")
    ap.add_argument("--controller", default="prc")
    ap.add_argument("--scenario", default="open-field")
    ap.add_argument("--out", type=Path, default=None, help="default runs/bench-scale-<controller>-<time>")
    ap.add_argument(
        "--formation",
        choices=("grid", "scenario"),
        default="grid",
        help="grid (default: rows at the scenario's spacing, starting in the slots; see grid_scenario) or"
        " the scenario's own shape and starts",
    )
    ap.add_argument("--neighbour-range", type=float, default=None, help="swarm-sil run --neighbour-range, m")
    ap.add_argument("--timeout", type=float, default=None, help="per flight, s (default: the scenario's)")
    ap.add_argument("--mavlink-base-port", type=int, default=24540)
    ap.add_argument("--zenoh-base-port", type=int, default=27447)
    ap.add_argument("extra", nargs="*", help="after --: more `swarm-sil run` flags")
    args = ap.parse_args(argv)
    try:
        args.sizes = [int(x) for x in args.drones.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--drones {args.drones}: expected comma-separated integers, e.g. 5,10,20") from None
    if not args.sizes or not all(1 <= k <= 64 for k in args.sizes):
        raise UserError(f"--drones {args.drones}: each size must be between 1 and 64")
    return args


def _main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    out = args.out or Path("runs") / f"bench-scale-{args.controller}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    rows, notes = [], []
    for n in args.sizes:
        print(f"bench_scale: {n} drones ({args.controller}), load {_load()} ...", flush=True)
        row, threads = fly(n, args, out / f"n{n:02d}")
        rows.append(row)
        notes.append(_breakdown(n, threads))
        print(_table([row]).splitlines()[-1], flush=True)
        with (out / "scale.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, COLUMNS, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
    text = _table(rows) + "\n\n" + "\n\n".join(notes) + "\n"
    (out / "scale.md").write_text(text)
    (out / "scale.json").write_text(json.dumps(rows, indent=2) + "\n")
    print("\n" + text + f"\n(written to {out}/scale.md, scale.csv, scale.json)", flush=True)
    return 0


def main(argv: list[str] | None = None) -> None:
    run_cli(lambda: _main(argv))


if __name__ == "__main__":
    main()
