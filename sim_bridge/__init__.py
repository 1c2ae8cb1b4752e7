"""The bundled simulator: N PX4-like vehicles behind real MAVLink 2 over UDP, in one process.

It stands in for N PX4 SITL instances so the companion, the SIL launcher and the tests
can fly a swarm on one machine. Split by concern: `vehicle` (PX4's commander and
navigator: modes, failsafes), `flight_control` (PX4's position controller), `fleet`
(JSBSim physics of every vehicle, `jsbsim/aircraft/quadrotor` the airframe with the inner
loops), `params` (the PX4 parameters), `collisions`, `battery`, `lidar` (2-D range
sensor), `telemetry` (state -> MAVLink),
`mavlink_endpoint` (one UDP socket per vehicle), `truth_log` (ground truth CSV),
`simulator` (the real-time loop) and `sim_main` (the `swarm-sim` CLI).
"""
