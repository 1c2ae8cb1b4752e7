"""The flight core, tick by tick: lifecycle requests, hand-offs, controller fallbacks, bounds, and one tick for
the daemon and the evaluation (the same recorded inputs give the same commands through both set-ups)."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
import tomli_w

from companion.control.registry import make_controller
from companion.control.types import Decision, NeighbourState, Observation, controller_setup
from companion.daemon.config import load_config
from companion.daemon.runner import settings_of
from companion.flight.core import Answer, FlightCore, TickInputs
from companion.flight.lifecycle import PRIME_S, Phase
from companion.flight.settings import FlightSection, SafetySection, flight_settings
from companion.flight.state import FlightMode, VehicleState
from companion.geometry import polygon_edges
from companion.mission import FormationSpec, MissionSpec, VehicleSpec
from companion.scenario import SCENARIO_DIR, load_scenario, resolve_scenario
from sim_bridge.eval import harness
from sim_bridge.sil.launcher import SilOptions, companion_config

MISSION = MissionSpec(direction=(1.0, 0.0), speed=1.0, altitude=5.0, goal_line=20.0)
SETUP = controller_setup(0, 1, MISSION, FormationSpec(shape="line", spacing=1.0), VehicleSpec(), 0.1)


class Fixed:
    """A controller that always asks for the same velocity (or raises it, if it is an exception)."""

    name = "fixed"

    def __init__(self, velocity):
        self.velocity = velocity

    def decide(self, obs: Observation) -> Decision:
        if isinstance(self.velocity, Exception):
            raise self.velocity
        return Decision(np.asarray(self.velocity, dtype=float), obs.position[None, :], 0.1, "formation", 1.0)


def core(velocity=(1.0, 0.0, 0.0), phase=Phase.MISSION, safety=None, autostart=True, clock=lambda: 0.0):
    settings = flight_settings(
        SETUP, MISSION.goal_line, FlightSection(autostart=autostart), safety or SafetySection(filter=False)
    )
    return FlightCore(settings, Fixed(velocity), phase=phase, stopwatch=clock)


def vehicle(now, z=5.0, mode=FlightMode.OFFBOARD, armed=True, airborne=True, x=0.0):
    return VehicleState(now, mode, mode.value, armed, airborne, np.array([x, 0.0, z]), np.zeros(3))


def test_autostart_arms_takes_off_primes_then_asks_for_offboard_and_flies():
    c = core(phase=Phase.CONNECTING)
    ground = dict(z=0.0, mode=FlightMode.HOLD, armed=False, airborne=False)
    assert c.tick(TickInputs(0.0, 0.0, VehicleState())).requests == ()  # nothing heard: nothing asked
    c.tick(TickInputs(0.1, 0.1, vehicle(0.1, **ground)))
    assert c.phase == Phase.WAIT_HEALTHY
    c.tick(TickInputs(0.2, 0.2, vehicle(0.2, **ground)))
    assert c.phase == Phase.ARMING
    arm = c.tick(TickInputs(0.3, 0.3, vehicle(0.3, **ground))).requests
    assert [r.want.kind for r in arm] == ["arm"]
    assert c.tick(TickInputs(0.4, 0.4, vehicle(0.4, **ground))).requests == ()  # the answer is not in yet
    armed = dict(ground, armed=True)
    c.tick(TickInputs(0.5, 0.5, vehicle(0.5, **armed), answers=(Answer(arm[0].id, True, "ACCEPTED"),)))
    assert c.phase == Phase.TAKING_OFF
    takeoff = c.tick(TickInputs(0.6, 0.6, vehicle(0.6, **armed))).requests
    assert [(r.want.kind, r.want.altitude) for r in takeoff] == [("takeoff", 5.0)]
    c.tick(TickInputs(0.7, 0.7, vehicle(0.7, z=4.8, mode=FlightMode.HOLD)))
    assert c.phase == Phase.PRIMING
    prime = c.tick(TickInputs(0.8, 0.8, vehicle(0.8, mode=FlightMode.HOLD)))
    assert np.array_equal(prime.command, np.zeros(3))  # hover setpoints before offboard
    c.tick(TickInputs(0.7 + PRIME_S, 1.7, vehicle(1.7, mode=FlightMode.HOLD)))
    assert c.phase == Phase.ENTERING_OFFBOARD
    ask = c.tick(TickInputs(1.8, 1.8, vehicle(1.8, mode=FlightMode.HOLD))).requests
    assert [(r.want.kind, r.want.mode) for r in ask] == [("set_mode", FlightMode.OFFBOARD)]
    c.tick(TickInputs(1.9, 1.9, vehicle(1.9)))
    assert c.phase == Phase.ASSEMBLING  # a swarm of one is assembled at once
    flying = c.tick(TickInputs(2.0, 2.0, vehicle(2.0)))
    assert c.phase == Phase.MISSION
    assert np.allclose(flying.command, [1.0, 0.0, 0.0])  # as asked (PX4's integrator still empty: no shaping)


def three(phase=Phase.ASSEMBLING, assemble_timeout_s=45.0):
    setup = controller_setup(0, 3, MISSION, FormationSpec(shape="line", spacing=1.0), VehicleSpec(), 0.1)
    flight = FlightSection(autostart=True, assemble_timeout_s=assemble_timeout_s)
    return FlightCore(
        flight_settings(setup, MISSION.goal_line, flight, SafetySection()), Fixed((1.0, 0, 0)), phase=phase
    )


def peer(i, t, up, x=0.0):
    """Neighbour i heard at t: `up`, at altitude in offboard (or in its mission); else still on its way up."""
    return NeighbourState(i, t, np.array([x, 3.0 * i, 5.0]), np.zeros(3), starting=not up)


def test_the_mission_starts_only_once_every_drone_is_at_altitude_in_offboard():
    """PX4's takeoffs take 9-16 s: a drone up first holds where offboard began until the last one is up
    (drone 2 still climbing); then the mission starts."""
    c = three()
    held = c.tick(TickInputs(0.0, 0.0, vehicle(0.0), neighbours=(peer(1, 0.0, True), peer(2, 0.0, False))))
    assert c.phase == Phase.ASSEMBLING and np.allclose(held.command, 0.0)  # not the controller's 1 m/s
    drifted = c.tick(TickInputs(5.0, 5.0, vehicle(5.0, x=0.4), neighbours=(peer(1, 5.0, True), peer(2, 5.0, False))))
    assert c.phase == Phase.ASSEMBLING and drifted.command[0] < -0.3  # back to where it began
    c.tick(TickInputs(9.0, 9.0, vehicle(9.0), neighbours=(peer(1, 9.0, True), peer(2, 9.0, True))))
    assert c.phase == Phase.MISSION
    assert (
        c.tick(TickInputs(9.1, 9.1, vehicle(9.1), neighbours=(peer(1, 9.1, True), peer(2, 9.1, True)))).command[0] > 0.9
    )


def test_a_swarm_that_does_not_assemble_in_time_holds_and_says_which_drone_is_missing():
    c = three(assemble_timeout_s=20.0)
    c.tick(TickInputs(0.0, 0.0, vehicle(0.0), neighbours=(peer(1, 0.0, True), peer(2, 0.0, False))))
    tick = c.tick(TickInputs(20.5, 20.5, vehicle(20.5), neighbours=(peer(1, 20.5, True), peer(2, 20.5, False))))
    assert c.phase == Phase.FAILSAFE and tick.command is None
    assert [(r.want.kind, r.want.mode) for r in tick.requests] == [("set_mode", FlightMode.HOLD)]
    why = [e.fields["why"] for e in tick.events if e.kind == "phase"][0]
    assert "drone(s) 2 still on the way up" in why


def test_a_refused_command_is_logged_and_asked_again_only_after_the_retry_period():
    c = core(phase=Phase.ARMING)
    first = c.tick(TickInputs(0.0, 0.0, vehicle(0.0, armed=False, airborne=False, z=0.0))).requests
    refused = c.tick(
        TickInputs(
            0.1, 0.1, vehicle(0.1, armed=False, airborne=False, z=0.0), answers=(Answer(first[0].id, False, "DENIED"),)
        )
    )
    assert [(e.kind, e.fields["result"]) for e in refused.events] == [("command", "DENIED")]
    assert refused.requests == ()
    assert c.tick(TickInputs(0.6, 0.6, vehicle(0.6, armed=False, airborne=False, z=0.0))).requests == ()
    again = c.tick(TickInputs(1.2, 1.2, vehicle(1.2, armed=False, airborne=False, z=0.0))).requests
    assert [r.want.kind for r in again] == ["arm"]


def test_a_pilot_taking_the_vehicle_ends_the_commands_at_once():
    c = core()
    assert c.tick(TickInputs(0.0, 0.0, vehicle(0.0))).command is not None
    tick = c.tick(TickInputs(0.1, 0.1, vehicle(0.1, mode=FlightMode.POSITION)))
    assert c.phase == Phase.OVERRIDDEN and tick.command is None and tick.requests == ()
    assert c.tick(TickInputs(0.2, 0.2, vehicle(0.2))).command is None  # offboard again: still hands off


def test_an_autopilot_failsafe_during_the_takeoff_is_not_fought():
    """PX4 lands the vehicle (its own failsafe) during the takeoff it accepted: the companion lets go at once
    instead of timing the takeoff out and reporting it failed."""
    c = core(phase=Phase.TAKING_OFF)
    asked = c.tick(TickInputs(0.0, 0.0, vehicle(0.0, z=0.5, mode=FlightMode.TAKEOFF))).requests
    c.tick(TickInputs(0.1, 0.1, vehicle(0.1, z=1.0, mode=FlightMode.TAKEOFF), answers=(Answer(asked[0].id, True),)))
    tick = c.tick(TickInputs(0.5, 0.5, vehicle(0.5, z=3.0, mode=FlightMode.LAND)))
    assert c.phase == Phase.OVERRIDDEN and tick.command is None and tick.requests == ()


def test_the_boot_mode_before_the_takeoff_is_accepted_is_no_takeover():
    c = core(phase=Phase.TAKING_OFF)
    tick = c.tick(TickInputs(0.0, 0.0, vehicle(0.0, z=0.0, mode=FlightMode.POSITION, airborne=False)))
    assert c.phase == Phase.TAKING_OFF and [r.want.kind for r in tick.requests] == ["takeoff"]


def test_a_silent_autopilot_stops_the_commands():
    c = core()
    tick = c.tick(TickInputs(10.0, 10.0, vehicle(6.0)))  # last heartbeat 4 s ago (timeout 3 s)
    assert c.phase == Phase.LINK_LOST and tick.command is None


@pytest.mark.parametrize(
    ("controller", "clock_step", "status"),
    [
        (RuntimeError("solver exploded"), 0.0, "fallback-exception"),
        ((np.nan, 0.0, 0.0), 0.0, "fallback-nonfinite"),
        ((1.0, 0.0, 0.0), 0.25, "ok"),  # a decision that came 0.25 s late for a 0.1 s tick
    ],
)
def test_a_failing_controller_brakes_then_holds(controller, clock_step, status):
    clock = iter(np.arange(0.0, 100.0, clock_step) if clock_step else [0.0] * 1000)
    c = core(controller, clock=lambda: float(next(clock)))
    first = c.tick(TickInputs(0.0, 0.0, vehicle(0.0)))
    assert np.array_equal(first.command, np.zeros(3)) and first.record.status == status
    assert first.record.failsafe == "controller failed or overran: braking"
    assert (status == "fallback-exception") == any(e.kind == "controller_error" for e in first.events)
    now = 0.0
    while c.phase == Phase.MISSION and now < 3.0:
        now += 0.1
        tick = c.tick(TickInputs(now, now, vehicle(now)))
    assert c.phase == Phase.FAILSAFE and 1.0 < now < 1.3  # controller_fail_hold_s = 1 s
    assert [(r.want.kind, r.want.mode) for r in tick.requests] == [("set_mode", FlightMode.HOLD)]


def test_every_command_leaves_within_the_speed_limits():
    c = core((30.0, 40.0, -9.0), safety=SafetySection(filter=False, max_speed_mps=5.0, max_vertical_speed_mps=1.5))
    cmd = c.tick(TickInputs(0.0, 0.0, vehicle(0.0))).command
    assert np.allclose(cmd, [3.0, 4.0, -1.5])


def test_past_the_goal_line_it_asks_for_hold_and_is_done_when_holding():
    c = core()
    tick = c.tick(TickInputs(0.0, 0.0, vehicle(0.0, x=25.0)))
    assert c.phase == Phase.AT_GOAL and tick.command is None
    ask = c.tick(TickInputs(0.1, 0.1, vehicle(0.1, x=25.0))).requests
    assert [(r.want.kind, r.want.mode) for r in ask] == [("set_mode", FlightMode.HOLD)]
    c.tick(TickInputs(0.2, 0.2, vehicle(0.2, x=25.0, mode=FlightMode.HOLD)))
    assert c.phase == Phase.DONE


def test_an_operator_hold_is_honoured_with_a_request_and_a_verdict():
    c = core()
    tick = c.tick(TickInputs(0.0, 0.0, vehicle(0.0), operator=("hold",)))
    assert [v.accepted for v in tick.verdicts] == [True] and c.phase == Phase.HOLDING
    assert [(r.want.kind, r.want.mode) for r in tick.requests] == [("set_mode", FlightMode.HOLD)]
    assert tick.command is None


class Recording(FlightCore):
    """A core that keeps every input it was given and every command it answered with."""

    def tick(self, inp: TickInputs):
        out = super().tick(inp)
        self.inputs = [*getattr(self, "inputs", []), inp]
        self.commands = [*getattr(self, "commands", []), out.command]
        return out


def test_the_daemon_and_the_evaluation_fly_the_same_tick(tmp_path, monkeypatch):
    """A passage flown in the evaluation, its inputs replayed into cores set up as each daemon of a
    `swarm-sil run` of the scenario is (from its generated config file): the same commands, tick by tick."""
    scenario = harness.with_seed(load_scenario(resolve_scenario("thesis-passage-1")), 1)
    made: list[Recording] = []

    def recording(settings, controller, **kw):
        made.append(Recording(settings, controller, **{**kw, "stopwatch": lambda: 0.0}))
        return made[-1]

    monkeypatch.setattr(harness, "FlightCore", recording)
    flight = harness.fly(scenario, "erc", time_limit=25.0)
    assert flight.filtered.any() and flight.kappas.min() < 1.0  # the filter acted, the formation shrank
    opt = SilOptions(scenario, resolve_scenario("thesis-passage-1"), "erc", tmp_path)
    for i, evaluated in enumerate(made):
        path = tmp_path / f"drone-{i}.toml"
        path.write_text(tomli_w.dumps(companion_config(opt, i)))
        cfg = load_config(path)
        daemon = FlightCore(
            settings_of(cfg),
            make_controller(cfg.controller.name, settings_of(cfg).setup, cfg.controller.params),
            phase=Phase.MISSION,
            stopwatch=lambda: 0.0,
        )
        replayed = [daemon.tick(inp).command for inp in evaluated.inputs]
        assert len(replayed) == len(evaluated.commands) > 200
        for k, (a, b) in enumerate(zip(evaluated.commands, replayed, strict=True)):
            assert (a is None and b is None) or np.array_equal(a, b), (i, k, a, b)
    busiest = made[int(flight.filtered.sum(axis=0).argmax())]  # the replay can tell: without the filter, others
    unfiltered = FlightCore(
        harness.eval_settings(scenario, busiest.settings.setup, SafetySection(filter=False)),
        make_controller("erc", busiest.settings.setup),
        phase=Phase.MISSION,
        stopwatch=lambda: 0.0,
    )
    differs = [unfiltered.tick(inp).command for inp in busiest.inputs]
    assert any(not np.array_equal(a, b) for a, b in zip(busiest.commands, differs, strict=True) if a is not None)


def corridor_core(safety: SafetySection | None = None):
    """A drone 1 m before a corridor 1 m wide (walls from x = 1 on, at y = +-0.5), flying towards it."""
    walls = [np.array([[1.0, 0.5], [9.0, 0.5], [9.0, 3.0], [1.0, 3.0]]), np.array([[1.0, -0.5], [9.0, -0.5],
             [9.0, -3.0], [1.0, -3.0]])]  # fmt: skip
    settings = flight_settings(
        SETUP,
        MISSION.goal_line,
        FlightSection(autostart=True),
        safety or SafetySection(),
        virtual_edges=polygon_edges(walls),
    )
    return FlightCore(settings, Fixed((0.5, 0.0, 0.0)), phase=Phase.MISSION)


def test_a_gap_too_narrow_for_the_position_uncertainty_ends_in_a_reported_wait_before_it():
    """1 m is 0.5 m to spare for a 0.2 m drone with a 0.05 m margin: enough at a reported sigma of 0.05 m (0.2 m
    more each side), not at 0.2 m (0.8 m more): that drone waits where it is, before the walls, in offboard (no
    request), streaming its hold through the filter; the other failsafes and the operator still reach it."""
    fine = corridor_core()
    tick = fine.tick(TickInputs(0.0, 0.0, replace(vehicle(0.0), position_sigma=0.05)))
    assert fine.phase == Phase.MISSION and tick.command[0] > 0.0
    c = corridor_core()
    tick = c.tick(TickInputs(0.0, 0.0, replace(vehicle(0.0), position_sigma=0.2)))
    assert c.phase == Phase.WAITING and tick.requests == ()
    assert tick.command is not None and np.linalg.norm(tick.command) < 0.05
    why = [e.fields["why"] for e in tick.events if e.kind == "phase"][0]
    wide = re.match(r"passage ahead too narrow: ([\d.]+) m wide, 1.30 m needed with the position uncertainty", why)
    assert wide and 1.0 <= float(wide[1]) < 1.2, why  # (72 rays at 1 m see the entrance's corners to 0.15 m)
    carried = c.tick(TickInputs(0.1, 0.1, replace(vehicle(0.1, x=0.4), position_sigma=0.2)))
    assert c.phase == Phase.WAITING and carried.command[0] < -0.3, "braking on, it comes back to where it stopped"
    low = c.tick(TickInputs(0.2, 0.2, replace(vehicle(0.2, x=0.4), position_sigma=0.2, battery_pct=5.0)))
    assert c.phase == Phase.FAILSAFE and [r.want.kind for r in low.requests] == ["land"]
    other = corridor_core()
    other.tick(TickInputs(0.0, 0.0, replace(vehicle(0.0), position_sigma=0.2)))
    held = other.tick(TickInputs(0.1, 0.1, replace(vehicle(0.1), position_sigma=0.2), operator=("hold",)))
    assert other.phase == Phase.HOLDING and [(r.want.kind, r.want.mode) for r in held.requests] == [
        ("set_mode", FlightMode.HOLD)
    ]


def test_a_drone_that_hears_a_neighbour_waiting_before_a_gap_waits_too():
    """The swarm stops together: in the harness at gps-stock, drones pressing on towards those waiting pushed them
    4 m on into passage 1's funnel, one into its wall."""
    c = corridor_core()
    ahead = replace(peer(3, 0.0, True, x=1.5), waiting=True, cooperative=False)
    tick = c.tick(TickInputs(0.0, 0.0, replace(vehicle(0.0, x=-2.0), position_sigma=0.05), neighbours=(ahead,)))
    assert c.phase == Phase.WAITING and tick.requests == ()
    assert [e.fields["why"] for e in tick.events if e.kind == "phase"] == [
        "passage ahead too narrow: drone 3 waiting before it: wait"
    ]
    free = corridor_core()
    free.tick(
        TickInputs(0.0, 0.0, replace(vehicle(0.0, x=-2.0), position_sigma=0.05), neighbours=(peer(3, 0.0, True),))
    )
    assert free.phase == Phase.MISSION


def test_a_funnel_too_narrow_ahead_ends_in_a_wait_as_soon_as_the_drone_sees_it():
    """Walls closing in from 1.5 m wide at x = 0 by 0.3 m per m; a 0.2 m drone with a 0.05 m margin and a 0.1 m
    sigma needs 0.9 m, which the funnel has at x = 2. At x = -1.5 the drone senses nothing under 1.05 m and
    flies on; hovering at x = 0.5, 1.35 m wide, it sees the part under 0.9 m and waits, 1.5 m before it: a
    wait in the funnel's narrow end would leave it only the margins the gap lacked (on PX4 SIH stock, a wall)."""
    walls = [np.array([[0.0, 0.75], [4.0, 0.15], [4.0, 3.0], [0.0, 3.0]]),
             np.array([[0.0, -0.75], [4.0, -0.15], [4.0, -3.0], [0.0, -3.0]])]  # fmt: skip

    def funnel_core() -> FlightCore:
        settings = flight_settings(
            SETUP, MISSION.goal_line, FlightSection(autostart=True), SafetySection(), virtual_edges=polygon_edges(walls)
        )
        return FlightCore(settings, Fixed((0.5, 0.0, 0.0)), phase=Phase.MISSION)

    far = funnel_core()
    tick = far.tick(TickInputs(0.0, 0.0, replace(vehicle(0.0, x=-1.5), position_sigma=0.1)))
    assert far.phase == Phase.MISSION and tick.command[0] > 0.0
    near = funnel_core()
    tick = near.tick(TickInputs(0.0, 0.0, replace(vehicle(0.0, x=0.5), position_sigma=0.1)))
    assert near.phase == Phase.WAITING
    why = [e.fields["why"] for e in tick.events if e.kind == "phase"][0]
    wide = re.match(r"passage ahead too narrow: ([\d.]+) m wide, 0.90 m needed", why)
    assert wide and float(wide[1]) < 0.9, why


def test_a_wall_across_the_travel_line_is_not_taken_for_a_gap_too_narrow():
    """PX4 SIH, passage 2, 3 drones: drone 2, at the start area's upper corner, faced the wall where the passage
    steps down to 3.5 m and waited, "0.00 m wide", stopping the swarm: the returns of the wall above it and of
    the one ahead, thinned out at the corner, made two clusters, both left of its way. Only a gap its way runs
    through counts, and the drone flies on."""
    walls = [
        np.asarray(o.polygon, dtype=float) for o in load_scenario(SCENARIO_DIR / "thesis-passage-2.toml").obstacles
    ]
    settings = flight_settings(
        SETUP, MISSION.goal_line, FlightSection(autostart=True), SafetySection(), virtual_edges=polygon_edges(walls)
    )
    c = FlightCore(settings, Fixed((0.5, 0.0, 0.0)), phase=Phase.MISSION)
    at_corner = VehicleState(0.0, FlightMode.OFFBOARD, "offboard", True, True, np.array([-2.79, 7.05, 5.0]),
                             np.array([0.93, 0.07, 0.0]), position_sigma=0.057)  # fmt: skip
    c.tick(TickInputs(0.0, 0.0, at_corner))
    assert c.phase == Phase.MISSION


def test_a_configured_position_sigma_replaces_the_autopilots_report():
    """PX4 SIH reports 0.21 m with an estimate good to 0.05 m: told `position_sigma_m = 0.05` the drone flies the
    1 m corridor; an autopilot reporting 0.05 m over a configured 0.2 m still holds before it."""
    told = corridor_core(SafetySection(position_sigma_m=0.05))
    tick = told.tick(TickInputs(0.0, 0.0, replace(vehicle(0.0), position_sigma=0.21)))
    assert told.phase == Phase.MISSION and tick.command[0] > 0.0
    assert tick.record is not None and tick.record.sigma == 0.05  # the flight log says which sigma was flown
    careful = corridor_core(SafetySection(position_sigma_m=0.2))
    careful.tick(TickInputs(0.0, 0.0, replace(vehicle(0.0), position_sigma=0.05)))
    assert careful.phase == Phase.WAITING
