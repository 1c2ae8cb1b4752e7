"""`swarm-companion bench prc`: PRC solve times against the authors' way (SciPy SLSQP), side by side.

Five drones fly a scripted pass along the thesis' passage 1 (the pentagon scaled by
the kappa law, single file where the width is at or below lam * r, state noise), each with its own PrcController fed a 72-beam scan of the
scenario's walls and its 4 neighbours' predicted trajectories; every decide() is timed
as a whole and for the NLP solve alone (with the choice of its start). The same
parameter vectors, from the same chosen start, are then solved by the reference (`prc/reference.py`: numpy cost, SLSQP, finite-difference
gradients) on a subset. `--compare` replays them through every solver variant of
`prc/solver.py` too. One core: BLAS/OpenMP pools at one thread, the process pinned.
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from companion.control.formation import formation_width  # noqa: E402
from companion.control.prc.controller import PrcController, PrcParams  # noqa: E402
from companion.control.prc.reference import cost as reference_cost  # noqa: E402
from companion.control.prc.reference import solve_slsqp  # noqa: E402
from companion.control.prc.solver import DEFAULT_VARIANT, VARIANTS, PrcSolver  # noqa: E402
from companion.control.reconfiguration import kappa_law  # noqa: E402
from companion.control.types import Decision, Mode, NeighbourState, Observation, controller_setup  # noqa: E402
from companion.errors import UserError  # noqa: E402
from companion.geometry import polygon_edges, ray_distances  # noqa: E402
from companion.mission import FormationSpec, MissionSpec, VehicleSpec  # noqa: E402
from companion.scenario import load_scenario  # noqa: E402

SCENARIO = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "thesis-passage-1.toml"


def _one_core() -> None:
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # pragma: no cover
        pass
    if hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        except OSError:  # pragma: no cover
            pass


def _pct(values: list[float]) -> tuple[float, float, float]:
    a = np.asarray(values) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def record(ticks: int, seed: int, solver: str) -> tuple[list[float], list[float], list[tuple], list[str]]:
    """Fly the scripted pass; decide() times, NLP times, (pvec, guess) of every solve, statuses."""
    sc = load_scenario(SCENARIO)
    n, dt = sc.swarm.drones, 0.1
    setups = [controller_setup(i, n, sc.mission, sc.planned_formation(), sc.vehicle, dt) for i in range(n)]
    ctrls = [PrcController(s, PrcParams(solver=solver)) for s in setups]
    captured: list[tuple] = []
    for c in ctrls:  # capture what each solve was asked, to replay it through other solvers
        inner = c.solver.solve

        def spy(pvec, guess, _inner=inner):
            captured.append((np.array(pvec), np.array(guess)))
            return _inner(pvec, guess)

        c.solver.solve = spy  # type: ignore[method-assign]  # spying on this instance's solve is the point
    rng = np.random.default_rng(seed)
    edges = polygon_edges(sc.polygons())
    angles = np.linspace(0.0, 2 * np.pi, 72, endpoint=False)
    slots = setups[0].offsets  # [forward, left], u_ref = +x here
    wf, radius, prm = formation_width(slots), sc.vehicle.radius, PrcParams()
    file_ = np.column_stack([-prm.gap(radius) * np.arange(n), np.zeros(n)])  # single file behind drone 0
    decide_t, nlp_t, statuses = [], [], []
    prev: list[Observation | None] = [None] * n
    decisions: list[Decision | None] = [None] * n
    for k in range(ticks):
        t = k * dt
        cx = -4.0 + 13.0 * k / max(ticks - 1, 1)  # x -4 .. 9: open, then the narrowing
        lower = np.interp(cx, [0.0, 5.0, 15.0], [1.0, 2.5, 2.5])
        upper = np.interp(cx, [0.0, 10.0, 15.0], [5.0, 3.5, 3.5])
        # the swarm as the thesis' law places it: the pentagon scaled by kappa, single file at or below lam * r
        width = upper - lower
        mode: Mode = "formation" if width > prm.lam * radius else "tailgating"
        kappa = kappa_law(width, wf, radius) if mode == "formation" else 0.0
        centre = np.array([cx, 0.5 * (lower + upper)])
        pos = centre + (kappa * slots if mode == "formation" else file_) + rng.normal(0.0, 0.05, slots.shape)
        vel = np.array([1.0, 0.0]) + rng.normal(0.0, 0.1, slots.shape)
        states = []
        for i in range(n):
            d = decisions[i]
            traj = d.trajectory if d is not None else np.zeros((0, 3))
            states.append(
                NeighbourState(i, t - dt, np.r_[pos[i] - dt * vel[i], 5.0], np.r_[vel[i], 0.0], mode, kappa, traj, 0.3)
            )
        for i, c in enumerate(ctrls):
            r = ray_distances(np.r_[pos[i], 5.0], angles, edges, sc.vehicle.sensing_range)
            hit = np.isfinite(r)
            pts = pos[i] + r[hit, None] * np.column_stack([np.cos(angles[hit]), np.sin(angles[hit])])
            obs = Observation(
                t,
                np.r_[pos[i], 5.0 + rng.normal(0, 0.02)],
                np.r_[vel[i], 0.0],
                tuple(s for j, s in enumerate(states) if j != i),
                pts,
            )
            t0 = time.perf_counter()
            dec = c.decide(obs)
            decide_t.append(time.perf_counter() - t0)
            nlp_t.append(dec.diagnostics.get("nlp_time_s", math.nan))
            statuses.append(dec.status)
            decisions[i] = dec
            prev[i] = obs
    return decide_t, nlp_t, captured, statuses


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="swarm-companion bench prc", description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=100, help="ticks of the scripted pass (x 5 drones solves)")
    ap.add_argument("--reference", type=int, default=20, help="solves replayed through the SLSQP reference")
    ap.add_argument("--solver", default=DEFAULT_VARIANT, help=f"variant: {', '.join(VARIANTS)}")
    ap.add_argument(
        "--compare",
        nargs="?",
        const="all",
        default=None,
        help="replay through every solver variant too (slow), or through the comma-separated ones named",
    )
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    _one_core()

    t_build = time.perf_counter()
    PrcController(controller_setup(0, 5, *_sections(), 0.1), PrcParams(solver=args.solver))  # compile/load
    build_s = time.perf_counter() - t_build
    decide_t, nlp_t, captured, statuses = record(args.ticks, args.seed, args.solver)
    ok = sum(s == "ok" for s in statuses)
    d50, d99, dmax = _pct(decide_t)
    n50, n99, nmax = _pct([x for x in nlp_t if math.isfinite(x)])
    kinds = {k: statuses.count(k) for k in sorted(set(statuses))}
    print(f"PRC {args.solver}: {len(decide_t)} decisions {kinds}, build/load {build_s:.2f} s")
    print(f"  decide()   p50 {d50:7.3f} ms  p99 {d99:7.3f} ms  max {dmax:7.3f} ms")
    print(f"  NLP solve  p50 {n50:7.3f} ms  p99 {n99:7.3f} ms  max {nmax:7.3f} ms")

    ctrl = PrcController(controller_setup(0, 5, *_sections(), 0.1), PrcParams(solver=args.solver))
    layout = ctrl.layout
    pick = np.linspace(0, len(captured) - 1, min(args.reference, len(captured))).astype(int)
    ref_t, gaps = [], []
    ours = PrcSolver(ctrl.problem, args.solver)
    for j in pick:
        pvec, guess = captured[j]
        u_ref, dt_ref, _ = solve_slsqp(pvec, layout, ours.start(pvec, guess)[0].T.ravel())  # the same start
        mine = ours.solve(pvec, guess)
        ref_t.append(dt_ref)
        c_ref, c_ours = reference_cost(u_ref, pvec, layout), reference_cost(mine.u.T.ravel(), pvec, layout)
        gaps.append((c_ours - c_ref) / max(abs(c_ref), 1e-9))
    r50, r99, rmax = _pct(ref_t)
    print(f"reference SLSQP (numpy cost, finite differences), {len(pick)} of the same solves:")
    print(f"  NLP solve  p50 {r50:7.3f} ms  p99 {r99:7.3f} ms  max {rmax:7.3f} ms")
    print(f"  our cost vs SLSQP's at the answers: median {np.median(gaps) * 100:+.2f} % (negative: ours lower)")
    ratio = r50 / n50 if n50 > 0 else math.inf
    print(f"ratio reference p50 / ours p50 = {ratio:.0f}x")

    table = {}
    if args.compare:
        print("solver variants on the same solves (NLP alone, warm-started as recorded):")
        names = list(VARIANTS) if args.compare == "all" else args.compare.split(",")
        unknown = [v for v in names if v not in VARIANTS]
        if unknown:
            raise UserError(f"--compare: unknown variant {unknown[0]!r}; allowed: {', '.join(VARIANTS)}")
        for name in names:
            t0 = time.perf_counter()
            sv = PrcSolver(ctrl.problem, name)
            build = time.perf_counter() - t0
            times, fails, costs = [], 0, []
            for pvec, guess in captured[:: max(1, len(captured) // 150)]:
                res = sv.solve(pvec, guess)
                times.append(res.solve_time_s)
                fails += not res.ok
                costs.append(reference_cost(res.u.T.ravel(), pvec, layout))
            p50, p99, mx = _pct(times)
            table[name] = {"p50_ms": p50, "p99_ms": p99, "max_ms": mx, "failed": fails, "mode": sv.mode}
            print(
                f"  {name:24s} {sv.mode:9s} p50 {p50:8.3f}  p99 {p99:8.3f}  max {mx:8.3f} ms  "
                f"failed {fails}/{len(times)}  mean cost {np.mean(costs):9.2f}  build {build:6.1f} s",
                flush=True,
            )
    out = {
        "solver": args.solver,
        "solver_mode": ctrl.solver.mode,
        "solves": len(decide_t),
        "ok": ok,
        "p50_ms": n50,
        "p99_ms": n99,
        "max_ms": nmax,
        "decide_p50_ms": d50,
        "decide_p99_ms": d99,
        "decide_max_ms": dmax,
        "reference_p50_ms": r50,
        "reference_p99_ms": r99,
        "reference_max_ms": rmax,
        "reference_solves": len(pick),
        "ratio": ratio,
        "decide_ratio": r50 / d50 if d50 > 0 else math.inf,
    }
    if table:
        out["variants"] = table
    print(json.dumps(out))
    return 0


def _sections() -> tuple[MissionSpec, FormationSpec, VehicleSpec]:
    sc = load_scenario(SCENARIO)
    return sc.mission, sc.planned_formation(), sc.vehicle


if __name__ == "__main__":
    import sys

    raise SystemExit(main(sys.argv[1:]))
