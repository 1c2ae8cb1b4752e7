"""The PX4 parameters a simulated vehicle honours: one table, read by the flight stack, served by MAVLink.

Every field carries its PX4 name, range and type, so the parameter protocol, the mode
logic and the cascaded controller read the same values and a client's PARAM_SET takes
effect at once. Defaults are what PX4 v1.16.0 SITL with the SIH quadrotor (airframe 10040)
reports: PX4's own definitions (ranges from src/modules/mc_pos_control/*_params.c and the
commander's, navigator's and battery's), with what that airframe's startup scripts set
(rc.mc_defaults: RTL_RETURN_ALT 30; SITL's rcS: COM_LOW_BAT_ACT 3). A SIL or test that needs
another value sets it as a user would: `swarm-sim --param NAME=VALUE` or PARAM_SET.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

REAL = mavlink.MAV_PARAM_TYPE_REAL32
INT = mavlink.MAV_PARAM_TYPE_INT32


def _p(px4: str, default: float, lo: float, hi: float, kind: int = REAL, scale: float = 1.0) -> Any:
    """A field shown to MAVLink as `px4` (value * scale: e.g. degrees for an angle kept in radians)."""
    return field(default=default, metadata={"px4": px4, "min": lo, "max": hi, "type": kind, "scale": scale})


def _ap(name: str, default: float, lo: float, hi: float, kind: int = REAL) -> Any:
    """A parameter of the ArduPilot personality only (served, and settable, only with --autopilot ardupilot)."""
    return field(
        default=default, metadata={"px4": name, "min": lo, "max": hi, "type": kind, "scale": 1.0, "only": "ardupilot"}
    )


_DEG = math.degrees(1.0)


@dataclass
class Params:
    """Mutable on purpose: PARAM_SET changes a vehicle's behaviour in flight, as on PX4."""

    # commander / navigator
    takeoff_alt: float = _p("MIS_TAKEOFF_ALT", 2.5, 0.0, 80.0)  # m above home when takeoff param7 is NaN
    takeoff_speed: float = _p("MPC_TKO_SPEED", 1.5, 1.0, 5.0)  # m/s
    takeoff_ramp_s: float = _p("MPC_TKO_RAMP_T", 3.0, 0.0, 5.0)  # s: the climb-rate limit ramps up this long
    spoolup_s: float = _p("COM_SPOOLUP_TIME", 1.0, 0.0, 30.0)  # s after arming before a takeoff may start
    takeoff_alt_rad: float = _p("NAV_MC_ALT_RAD", 0.8, 0.05, 5.0)  # m: the takeoff is done this close below
    land_speed: float = _p("MPC_LAND_SPEED", 0.7, 0.6, 4.0)  # m/s
    disarm_preflight_s: float = _p("COM_DISARM_PRFLT", 10.0, -1.0, 30.0)
    disarm_land_s: float = _p("COM_DISARM_LAND", 2.0, -1.0, 30.0)  # landed in a non-landing mode
    offboard_loss_s: float = _p("COM_OF_LOSS_T", 1.0, 0.0, 60.0)
    offboard_loss_action: int = _p(
        "COM_OBL_RC_ACT", 0, 0, 7, INT
    )  # 0 position, 1 altitude, 2 manual, 3 rtl, 4 land, 5 hold
    rtl_alt: float = _p("RTL_RETURN_ALT", 30.0, 0.0, 150.0)  # m: 60 in RTL's definition, 30 from rc.mc_defaults
    failure_injection: int = _p("SYS_FAILURE_EN", 0, 0, 1, INT)  # MAV_CMD_INJECT_FAILURE accepted only when 1
    battery_low: float = _p("BAT_LOW_THR", 0.15, 0.12, 0.5)  # fraction of capacity: warn
    battery_critical: float = _p("BAT_CRIT_THR", 0.07, 0.05, 0.5)  # fraction: failsafe action
    battery_action: int = _p("COM_LOW_BAT_ACT", 3, 0, 3, INT)  # 0 warn, 2 land, 3 rtl at critical (SITL's rcS: 3)
    battery_drain_s: float = _p("SIM_BAT_DRAIN", 60.0, 0.0, 86400.0)  # PX4 SITL's battery simulator: empty
    # the pack in this many armed seconds, stopping at SIM_BAT_MIN_PCT (0, ours: drain with thrust instead)
    battery_min_pct: float = _p("SIM_BAT_MIN_PCT", 50.0, 0.0, 100.0)
    # ours, after ArduPilot SITL's SIM_WIND_*: a gust blowing on top of the scenario's wind while set,
    # e.g. by a fault-injection flight over the GCS port (PARAM_SET); turbulence 0 keeps the scenario's
    gust_speed: float = _p("SIM_GUST_SPD", 0.0, 0.0, 30.0)  # m/s
    gust_from_deg: float = _p("SIM_GUST_DIR", 0.0, 0.0, 360.0)  # where it blows from: 0 north, 90 east
    gust_turbulence: int = _p("SIM_GUST_TURB", 0, 0, 3, INT)  # 1 light, 2 moderate, 3 severe
    # multicopter position control (mc_pos_control), ENU inside, limits as in PX4
    cruise_speed: float = _p("MPC_XY_CRUISE", 5.0, 3.0, 20.0)  # auto-mode horizontal speed
    max_speed_xy: float = _p("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0)
    max_speed_up: float = _p("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0)
    max_speed_down: float = _p("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0)
    auto_speed_up: float = _p("MPC_Z_V_AUTO_UP", 3.0, 0.5, 8.0)  # auto modes' climb rate
    auto_speed_down: float = _p("MPC_Z_V_AUTO_DN", 1.5, 0.5, 4.0)
    max_accel_xy: float = _p("MPC_ACC_HOR_MAX", 5.0, 2.0, 15.0)  # manual modes' (offboard: only the tilt limits)
    max_accel_up: float = _p("MPC_ACC_UP_MAX", 4.0, 2.0, 15.0)  # auto modes' trajectory
    max_accel_down: float = _p("MPC_ACC_DOWN_MAX", 3.0, 2.0, 15.0)
    jerk_auto: float = _p("MPC_JERK_AUTO", 4.0, 1.0, 80.0)  # auto modes' trajectory, m/s^3
    tilt_max: float = _p("MPC_TILTMAX_AIR", math.radians(45.0), math.radians(20.0), math.radians(89.0), scale=_DEG)
    tilt_max_takeoff: float = _p(
        "MPC_TILTMAX_LND", math.radians(12.0), math.radians(5.0), math.radians(89.0), scale=_DEG
    )  # during the takeoff ramp
    pos_gain_xy: float = _p("MPC_XY_P", 0.95, 0.0, 2.0)
    pos_gain_z: float = _p("MPC_Z_P", 1.0, 0.1, 1.5)
    vel_p_xy: float = _p("MPC_XY_VEL_P_ACC", 1.8, 1.2, 5.0)
    vel_i_xy: float = _p("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0)
    vel_d_xy: float = _p("MPC_XY_VEL_D_ACC", 0.2, 0.1, 2.0)
    vel_p_z: float = _p("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0)
    vel_i_z: float = _p("MPC_Z_VEL_I_ACC", 2.0, 0.2, 3.0)
    vel_d_z: float = _p("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0)
    vel_deriv_lp_hz: float = _p("MPC_VELD_LP", 5.0, 0.0, 10.0)  # low pass of the velocity derivative (D term)
    hover_thrust: float = _p("MPC_THR_HOVER", 0.5, 0.1, 0.8)  # SIH's airframe really hovers at 0.49
    use_hover_estimator: int = _p("MPC_USE_HTE", 1, 0, 1, INT)  # estimate the hover thrust in flight
    thrust_min: float = _p("MPC_THR_MIN", 0.12, 0.05, 0.5)
    thrust_max: float = _p("MPC_THR_MAX", 1.0, 0.0, 1.0)
    thrust_xy_margin: float = _p("MPC_THR_XY_MARG", 0.3, 0.0, 0.5)  # kept for horizontal control
    yaw_gain: float = _p("MC_YAW_P", 2.8, 0.0, 5.0)
    max_yaw_rate: float = _p("MPC_YAWRAUTO_MAX", math.radians(45.0), math.radians(5.0), math.radians(360.0), scale=_DEG)
    # ArduPilot Copter personality (`sim_bridge.sim.personality`); ArduPilot's names where it has them
    guided_timeout_s: float = _ap("GUID_TIMEOUT", 3.0, 0.1, 5.0)  # GUIDED stops this long after the last setpoint
    initial_mode: int = _ap("INITIAL_MODE", 0, 0, 28, INT)  # Copter mode number entered when boot ends (STABILIZE)
    boot_s: float = _ap("SIM_BOOT_TIME", 3.0, 0.0, 60.0)  # ours: a mode set before this is overwritten
    ekf_gps_s: float = _ap("SIM_EKF_GPS_TIME", 10.0, 0.0, 300.0)  # ours: the EKF uses GPS (arming allowed) from here
    autopilot: str = field(default="px4", metadata={})  # whose parameters `spec` serves: "px4" or "ardupilot"

    def spec(self) -> list[tuple[str, str, dict]]:
        """(MAVLink name, attribute, metadata) in a fixed order: PARAM_VALUE's param_index; this autopilot's only."""
        return [
            (f.metadata["px4"], f.name, dict(f.metadata))
            for f in fields(self)
            if "px4" in f.metadata and f.metadata.get("only", self.autopilot) == self.autopilot
        ]

    def get(self, px4_name: str) -> float:
        """The value in PX4's units of a parameter spec() lists (KeyError for any other name)."""
        for name, attr, meta in self.spec():
            if name == px4_name:
                return float(getattr(self, attr)) * meta["scale"]
        raise KeyError(px4_name)

    def set(self, px4_name: str, value: float) -> str | None:
        """Set from a MAVLink value (in PX4's units); returns why not, or None when set."""
        for name, attr, meta in self.spec():
            if name != px4_name:
                continue
            if not math.isfinite(value):
                return f"{name}: not a finite number"
            internal = value / meta["scale"]
            if not meta["min"] - 1e-9 <= internal <= meta["max"] + 1e-9:
                lo, hi = meta["min"] * meta["scale"], meta["max"] * meta["scale"]
                return f"{name}: {value:g} outside {lo:g}..{hi:g}"
            setattr(self, attr, int(round(internal)) if meta["type"] == INT else float(internal))
            return None
        return f"{px4_name}: unknown parameter"
