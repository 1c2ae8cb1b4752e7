"""The "jsbsim" plant of `swarm-sil eval`: the simulator's vehicles, flown in-process on a lockstep clock.

The point-mass plants of `sim_bridge.eval.harness` say how a controller flies an idealised
vehicle; this one flies the vehicles `swarm-sim` serves (a JSBSim quadrotor each under
the PX4-like commander and position loop, `sim_bridge.sim.fleet` / `vehicle`), without
MAVLink or Zenoh: arm and take off to the mission altitude, stream zero velocity for
PX4's offboard admission, switch to offboard, then the harness' control loop (10 Hz,
own true state, ray-cast lidar, neighbours one tick late) sends velocity setpoints.
The track (every 0.02 s physics tick, from the offboard switch) and the controllers'
traces go through the SIL's scoring. Walls are not physical here, as in the harness:
a drone inside one is scored as a collision. The flight ends as the harness' does: past
the goal line, stalled (`harness.StallWatch`) or at the time limit.
"""

from __future__ import annotations

import numpy as np

from companion.control.registry import make_controller
from companion.control.types import Observation
from companion.frames import GeoOrigin
from companion.geometry import polygon_edges
from companion.scenario import Scenario
from sim_bridge.eval.harness import StallWatch, _state, cast_rays, setups_for, with_seed
from sim_bridge.eval.logged import LoggedFlight
from sim_bridge.scoring.metrics import ControllerTrace
from sim_bridge.scoring.truth import TruthTrack
from sim_bridge.sim.fleet import Fleet, Wind
from sim_bridge.sim.simulator import TICK_S
from sim_bridge.sim.vehicle import Result, Vehicle

GEO = GeoOrigin(47.397742, 8.545594, 488.0)  # any origin: the flight is scored in ENU
DT = 0.1  # control period, s (5 physics ticks)
TAKEOFF_LIMIT_S = 20.0
ADMISSION_S = 1.2  # zero-velocity stream before offboard (PX4 wants a setpoint stream first)


def fly_jsbsim(
    scenario: Scenario,
    controller: str,
    seed: int,
    time_limit: float | None = None,
    goal_margin_s: float = 0.5,
    plant: str = "jsbsim",
) -> LoggedFlight:
    """One flight, as the scoring reads it."""
    sc = with_seed(scenario, seed)
    n = sc.swarm.drones
    vehicles = [Vehicle(tuple(p)) for p in sc.start_positions()]
    fleet = Fleet(vehicles, GEO, Wind())
    ctrls = [make_controller(controller, s) for s in setups_for(sc, DT)]
    alt, u_ref, goal = sc.mission.altitude, sc.mission.u_ref, sc.mission.goal_line
    t = 0.0

    def tick() -> None:
        nonlocal t
        t += TICK_S
        fleet.run_until(t)

    for v in vehicles:
        if v.arm(t) != Result.ACCEPTED or v.takeoff(t, alt) != Result.ACCEPTED:
            raise RuntimeError(f"vehicle refused arm/takeoff: {v.arming_blocker(t)}")
    while not all(v.mode == "hold" and abs(v.pos[2] - alt) < 0.15 for v in vehicles):
        if t > TAKEOFF_LIMIT_S:
            raise RuntimeError("vehicles did not reach the mission altitude")
        tick()
    steps = int(round(DT / TICK_S))
    for k in range(int(round(ADMISSION_S / TICK_S))):
        if k % steps == 0:
            for v in vehicles:
                v.velocity_setpoint(t, np.zeros(3))
        tick()
    for v in vehicles:
        if v.set_mode("offboard", t) != Result.ACCEPTED:
            raise RuntimeError("vehicle refused offboard")

    edges = polygon_edges(sc.polygons())
    angles = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
    dirs = np.column_stack([np.cos(angles), np.sin(angles)])
    limit = sc.mission.timeout_s if time_limit is None else time_limit
    t0 = t
    ts, ps, vs, modes, armed = [], [], [], [], []
    tick_t, kappas, tailgating, solve = [], [], [], []
    d_ref: list[float | None] = [None] * n
    seen: list = []
    crossed: float | None = None
    stall = StallWatch(u_ref)
    ended = "time limit"

    def sample() -> None:
        ts.append(t)
        ps.append(np.array([v.pos for v in vehicles]))
        vs.append(np.array([v.vel for v in vehicles]))
        modes.append([v.mode for v in vehicles])
        armed.append([v.armed for v in vehicles])

    sample()
    while True:
        pos = np.array([v.pos for v in vehicles])
        vel = np.array([v.vel for v in vehicles])
        ranges = cast_rays(pos, angles, edges, sc.vehicle.sensing_range)
        now, row_k, row_tg, row_s = [], [], [], []
        for i, (ctrl, v) in enumerate(zip(ctrls, vehicles, strict=True)):
            hit = np.isfinite(ranges[i])
            pts = pos[i, :2] + ranges[i, hit, None] * dirs[hit]
            dec = ctrl.decide(
                Observation(t, pos[i].copy(), vel[i].copy(), tuple(s for s in seen if s.drone_id != i), pts)
            )
            v.velocity_setpoint(t, np.asarray(dec.velocity, dtype=float))
            now.append(_state(i, t, pos[i].copy(), vel[i].copy(), dec))
            row_k.append(dec.kappa)
            row_tg.append(dec.mode == "tailgating")
            row_s.append(dec.solve_time_s)
            if d_ref[i] is None:
                d_ref[i] = dec.diagnostics.get("d_ref")
        seen = now  # neighbours see these one control tick late
        tick_t.append(t)
        kappas.append(row_k)
        tailgating.append(row_tg)
        solve.append(row_s)
        if crossed is None and np.all(pos[:, :2] @ u_ref >= goal):
            crossed = t
        if crossed is not None and t - crossed >= goal_margin_s - 1e-9:
            ended = "goal"
            break
        if crossed is None and stall.stalled(t - t0, pos):
            ended = "stalled"
            break
        if t - t0 >= limit - 1e-9:
            ended = "goal" if crossed is not None else "time limit"
            break
        for _ in range(steps):
            tick()
            sample()

    track = TruthTrack(
        t=np.array(ts),
        position=np.array(ps),
        velocity=np.array(vs),
        mode=np.array(modes, dtype=object),
        armed=np.array(armed, dtype=bool),
    )
    tt, kk, tg, ms = np.array(tick_t), np.array(kappas), np.array(tailgating), np.array(solve) * 1e3
    traces = [ControllerTrace(tt, kk[:, i].copy(), tg[:, i].copy(), d_ref[i], ms[:, i].copy()) for i in range(n)]
    return LoggedFlight(sc, controller, plant, track, traces, DT, ended)
