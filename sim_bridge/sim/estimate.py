"""The autopilot's estimate of where it is: truth plus a correlated error, at a positioning grade.

A companion never sees the truth, only what the autopilot's estimator says; the bundled
simulator and the evaluation plants report this estimate instead of their physics' state.
Per axis the error is the estimator's: its velocity error is a first-order Gauss-Markov
process (sigma_v, tau_v), and its position error is that velocity error integrated and pulled
back by the position fix (d p / dt = v - p / tau_p), so the position drifts the way the
reported velocity says and both are smooth, not white. tau_p follows from the stationary
sigmas (var p = sigma_v^2 tau_v tau_p^2 / (tau_v + tau_p)).

Grades (horizontal figures of the norm of the error; identified from PX4 v1.16.0 SIH,
`../shared/px4-sih/reference/velocity-steps-*.csv`, estimate minus truth with the constant
offset of the two origins removed: tests/test_estimate.py holds them against the recordings):
- `gps`: SIH with EKF2_GYR_NOISE 0.18, EKF2_ACC_NOISE 2.0: position p50 0.06 m p95 0.13 m,
  velocity p50 0.09 m/s; autocorrelation about 1-2 s.
- `gps-stock`: SIH with PX4's default EKF2: position p50 0.16-0.21 m p95 0.44-0.60 m,
  velocity p50 0.23-0.28 m/s; autocorrelation about 2.5-4.5 s. The error is worse along one
  horizontal direction than across it (the recordings: about 2.2 x), which is what makes its
  tail heavier than a round error's; the direction is drawn per vehicle.
- `rtk`: an RTK fix, centimetres (what the thesis' 1 m passages assume).
- `ideal`: no error, for tests that check geometry only.
`Reported` is what the autopilot says about that estimate on its onboard link: its EKF's covariance
(ODOMETRY, 30 Hz; ESTIMATOR_STATUS, 1 Hz) and the GNSS receiver's accuracies (GPS_RAW_INT).
Measured on SIH in flight (takeoff, then offboard legs like the reference's): position sigma
per axis 0.21 m with the EKF settings (its real error: 0.057 m along the worse axis) and 0.205 m
stock (real 0.24 m along the worse axis, 0.11 m across it); velocity sigma 0.17 m/s (real 0.09)
and 0.10 m/s stock (real 0.26: overconfident). With the EKF settings the 0.21 m is SIH's own
artefact: its simulated receiver claims accuracies about 5 x the noise it adds, and EKF2 takes the
claim as its floor. Stock, it is too small where it matters: a wall may lie across the worse axis,
whose direction the companion cannot know (on PX4 SIH stock a drone held by its margins at 2 x
0.205 m from a wall was 0.41 m off across it and touched it). Both simulated grades therefore
report the sigma of their error along its worse axis, as a receiver that tells the truth would
(`WORSE_AXIS`), and `swarm-sil --sitl px4` gives PX4 SIH's companions the same figure
(sim_bridge/sil/px4_sitl.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.errors import UserError


@dataclass(frozen=True)
class AxisError:
    """One axis' stationary error: position sigma (m), velocity sigma (m/s), velocity correlation time (s)."""

    sigma_p: float
    sigma_v: float
    tau_v: float

    @property
    def tau_p(self) -> float:
        """The position fix's pull-back time that gives sigma_p from the integrated velocity error."""
        if self.sigma_p == 0.0 or self.sigma_v == 0.0:
            return 1.0  # no error: any value, nothing is integrated
        q = self.sigma_v**2 * self.tau_v
        s2 = self.sigma_p**2
        return (s2 + math.sqrt(s2 * s2 + 4.0 * q * s2 * self.tau_v)) / (2.0 * q)


@dataclass(frozen=True)
class Reported:
    """What the autopilot reports about its estimate's accuracy."""

    sigma_h: float  # EKF position 1-sigma along each horizontal axis, m (ODOMETRY; eph = sqrt(2) sigma_h)
    sigma_v: float  # EKF vertical position 1-sigma, m
    sigma_vel: float  # EKF velocity 1-sigma per axis, m/s
    gps_h_acc: float  # the receiver's horizontal accuracy, m (GPS_RAW_INT h_acc)
    gps_v_acc: float  # m
    gps_vel_acc: float  # m/s


@dataclass(frozen=True)
class Grade:
    """A positioning grade: the error along the vehicle's worse and better horizontal axes, and vertically."""

    name: str
    major: AxisError
    minor: AxisError
    vertical: AxisError
    reported: Reported


_NONE = AxisError(0.0, 0.0, 1.0)
# PX4 SIH's real position error along the worse horizontal axis (sigma, measured), with the EKF settings and stock
WORSE_AXIS = {"gps": AxisError(0.057, 0.11, 0.85), "gps-stock": AxisError(0.24, 0.31, 2.7)}
_SIH_GPS = {"gps_h_acc": 0.9, "gps_v_acc": 1.78, "gps_vel_acc": 0.4}  # SIH's receiver (SensorGpsSim), as PX4 relays it
GRADES: dict[str, Grade] = {
    g.name: g
    for g in (
        Grade("ideal", _NONE, _NONE, _NONE, Reported(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
        # an RTK fixed solution: ~1 cm; what its EKF reports is assumed, not measured (no RTK in SIH)
        Grade(
            "rtk",
            AxisError(0.01, 0.02, 1.0),
            AxisError(0.01, 0.02, 1.0),
            AxisError(0.02, 0.02, 1.0),
            Reported(0.02, 0.03, 0.03, 0.014, 0.02, 0.05),
        ),
        # PX4 SIH with EKF2_GYR_NOISE 0.18, EKF2_ACC_NOISE 2.0; reported: its error's position sigma along the
        # worse axis (SIH says 0.21 m, its receiver's inflated claim), the rest as it said in flight there
        Grade(
            "gps",
            WORSE_AXIS["gps"],
            AxisError(0.047, 0.05, 0.85),
            AxisError(0.13, 0.107, 2.7),
            Reported(WORSE_AXIS["gps"].sigma_p, 0.30, 0.167, **_SIH_GPS),
        ),
        # PX4 SIH with stock EKF2; reported: its error's position sigma along the worse axis (SIH says 0.205 m)
        Grade(
            "gps-stock",
            WORSE_AXIS["gps-stock"],
            AxisError(0.11, 0.13, 2.7),
            AxisError(0.34, 0.16, 3.9),
            Reported(WORSE_AXIS["gps-stock"].sigma_p, 0.30, 0.095, **_SIH_GPS),
        ),
    )
}
GRADE_NAMES = tuple(GRADES)


class EstimateError:
    """One vehicle's estimate error, stepped on the simulation's clock; seeded, so a run repeats."""

    def __init__(self, grade: Grade, seed: int | tuple[int, ...]) -> None:
        """`seed`: e.g. (scenario seed, vehicle index), so vehicles differ and a run repeats."""
        self.grade = grade
        rng = np.random.default_rng(seed)
        self._rng = rng
        axes = (grade.major, grade.minor, grade.vertical)
        self._sp = np.array([a.sigma_p for a in axes])
        self._sv = np.array([a.sigma_v for a in axes])
        self._tv = np.array([a.tau_v for a in axes])
        self._tp = np.array([a.tau_p for a in axes])
        c = math.cos(a := rng.uniform(0.0, 2.0 * math.pi))
        s = math.sin(a)
        self._rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # principal axes -> ENU
        # start in the stationary joint distribution: corr(p, v) = sqrt(tau_v / (tau_v + tau_p))
        rho = np.sqrt(self._tv / (self._tv + self._tp))
        z1, z2 = rng.standard_normal(3), rng.standard_normal(3)
        self._v = self._sv * z1
        self._p = self._sp * (rho * z1 + np.sqrt(1.0 - rho**2) * z2)

    def step(self, dt: float) -> None:
        """Advance by dt seconds (exact for the velocity error; the position integrates it over the step)."""
        if dt <= 0.0 or not self._sv.any():  # ideal: nothing moves (and no time spent on it)
            return
        a = np.exp(-dt / self._tv)
        b = np.exp(-dt / self._tp)
        v0 = self._v
        self._v = a * v0 + self._sv * np.sqrt(1.0 - a * a) * self._rng.standard_normal(3)
        self._p = b * self._p + self._tp * (1.0 - b) * 0.5 * (v0 + self._v)

    @property
    def position(self) -> np.ndarray:
        """(3,) ENU position error, m: reported = truth + this."""
        return self._rot @ self._p

    @property
    def velocity(self) -> np.ndarray:
        """(3,) ENU velocity error, m/s."""
        return self._rot @ self._v


def check_positioning(grade: str | None) -> None:
    """A --positioning flag's value: None (the scenario's) or a grade; otherwise one line naming the grades."""
    if grade is not None and grade not in GRADES:
        raise UserError(f"--positioning {grade!r}: unknown grade; choose one of {', '.join(GRADES)}")
