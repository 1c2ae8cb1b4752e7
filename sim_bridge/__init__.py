"""The bundled simulator: N PX4-like vehicles behind real MAVLink 2 over UDP, in one process.

It stands in for N PX4 SITL instances so the companion, the SIL launcher and the tests
can fly a swarm on one machine. Split by concern: `dynamics` (point mass), `vehicle`
(PX4 flight-mode semantics), `lidar` (2-D range sensor), `telemetry` (state -> MAVLink),
`mavlink_endpoint` (one UDP socket per vehicle), `truth_log` (ground truth CSV),
`simulator` (the real-time loop) and `sim_main` (the `swarm-sim` CLI).
"""
