"""Vehicle state -> MAVLink messages, in PX4's frames and units.

Local messages are relative to the vehicle's own start point (its EKF origin), global
ones go through the scenario's geodetic origin, so the companion can only place drones
in the shared frame the way it must with a real PX4: from GLOBAL_POSITION_INT.

Health is what MAVSDK reads (MAVSDK `telemetry_impl.cpp`, `process_sys_status`): GPS
present and healthy in SYS_STATUS -> global and local position ok; PREARM_CHECK healthy
-> armable; gyro/accel/mag healthy -> calibrated; a HOME_POSITION received -> home ok.
A failed GPS clears its health bit, reports NO_FIX and stops GLOBAL_POSITION_INT; a failed
lidar clears PROXIMITY and stops OBSTACLE_DISTANCE (`available`).

Position and velocity are the vehicle's estimate (`Vehicle.reported_pos`), never the truth, and
its accuracy is said as PX4 v1.16 says it on the onboard link: ODOMETRY's covariance (30 Hz),
ESTIMATOR_STATUS (1 Hz) and GPS_RAW_INT's h_acc / v_acc / vel_acc, at the vehicle's grade.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from companion.frames import GeoOrigin, enu_to_ned
from sim_bridge.sim.lidar import INCREMENT_DEG, SECTORS, Lidar
from sim_bridge.sim.vehicle import Vehicle

MAV = mavlink
_INT16 = 32767

# What a PX4 v1.16 says about itself (AUTOPILOT_VERSION): MAVLink 2, offboard setpoints, commands.
CAPABILITIES = (
    MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | MAV.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255  # "v1.16.0 release"


_SENSORS = (
    MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | MAV.MAV_SYS_STATUS_SENSOR_3D_MAG
    | MAV.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | MAV.MAV_SYS_STATUS_SENSOR_GPS
    | MAV.MAV_SYS_STATUS_SENSOR_PROXIMITY
    | MAV.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | MAV.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | MAV.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | MAV.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | MAV.MAV_SYS_STATUS_SENSOR_BATTERY
    | MAV.MAV_SYS_STATUS_AHRS
    | MAV.MAV_SYS_STATUS_PREARM_CHECK
)
SATELLITES = 10
_UNUSED_CELL = 0xFFFF


_EKF_HEALTHY = 1023  # ESTIMATOR_STATUS flags PX4 SIH reports in flight: attitude, velocities, positions, pred_*


def _quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """w, x, y, z of the NED attitude (ZYX Euler)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def _i16(x: float) -> int:
    return max(-_INT16, min(_INT16, int(round(x))))


class Telemetry:
    """Builds the messages one vehicle sends; `mav` is its MAVLink 2 encoder."""

    def __init__(self, mav: mavlink.MAVLink, vehicle: Vehicle, geo: GeoOrigin, lidar: Lidar, boot_time: float) -> None:
        self.mav, self.v, self.geo, self.lidar, self.boot = mav, vehicle, geo, lidar, boot_time
        self.producers = {
            MAV.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position_ned,
            MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_int,
            MAV.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.extended_sys_state,
            MAV.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: self.obstacle_distance,
            MAV.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
            MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            MAV.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
            MAV.MAVLINK_MSG_ID_BATTERY_STATUS: self.battery_status,
            MAV.MAVLINK_MSG_ID_GPS_RAW_INT: self.gps_raw_int,
            MAV.MAVLINK_MSG_ID_ODOMETRY: self.odometry,
            MAV.MAVLINK_MSG_ID_ESTIMATOR_STATUS: self.estimator_status,
        }

    def available(self, mid: int) -> bool:
        """Whether the vehicle can produce message `mid` now (a failed sensor's messages stop)."""
        if mid == MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            return self.v.position_fix
        if mid == MAV.MAVLINK_MSG_ID_OBSTACLE_DISTANCE:
            return "lidar" not in self.v.failures
        return mid in self.producers

    def _ms(self, now: float) -> int:
        return int((now - self.boot) * 1000.0) & 0xFFFFFFFF

    def heartbeat(self, now: float) -> mavlink.MAVLink_message:
        v = self.v
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0)
        status = MAV.MAV_STATE_ACTIVE if v.armed else MAV.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(MAV.MAV_TYPE_QUADROTOR, v.personality.autopilot, base, v.custom_mode, status)

    def local_position_ned(self, now: float) -> mavlink.MAVLink_message:
        p, vel = self.v.local_ned()
        return self.mav.local_position_ned_encode(self._ms(now), *(float(x) for x in p), *(float(x) for x in vel))

    def global_position_int(self, now: float) -> mavlink.MAVLink_message:
        v = self.v
        pos = v.reported_pos
        lat, lon, alt = self.geo.to_geodetic(pos)
        vn, ve, vd = enu_to_ned(v.reported_vel) * 100.0
        hdg = int(round(math.degrees(v.heading) * 100.0)) % 36000
        rel_mm = int(round((pos[2] - v.home[2]) * 1000.0))
        return self.mav.global_position_int_encode(
            self._ms(now),
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000.0)),
            rel_mm,
            _i16(vn),
            _i16(ve),
            _i16(vd),
            hdg,
        )

    def attitude(self, now: float) -> mavlink.MAVLink_message:
        roll, pitch, yaw = self.v.attitude()
        p, q, r = (float(x) for x in self.v.body.rates)
        return self.mav.attitude_encode(self._ms(now), roll, pitch, yaw, p, q, r)

    def extended_sys_state(self, now: float) -> mavlink.MAVLink_message:
        return self.mav.extended_sys_state_encode(MAV.MAV_VTOL_STATE_MC, int(self.v.landed_state))

    def obstacle_distance(self, now: float) -> mavlink.MAVLink_message:
        lid = self.lidar
        assert SECTORS == 72  # the message carries exactly 72 distances
        return self.mav.obstacle_distance_encode(
            int((now - self.boot) * 1e6),
            MAV.MAV_DISTANCE_SENSOR_LASER,
            lid.distances_cm(self.v.pos),
            int(INCREMENT_DEG),
            lid.min_cm,
            lid.max_cm,
            increment_f=INCREMENT_DEG,
            angle_offset=0.0,
            frame=MAV.MAV_FRAME_LOCAL_NED,
        )

    def home_position(self, now: float) -> mavlink.MAVLink_message:
        v = self.v
        lat, lon, alt = self.geo.to_geodetic(v.home)
        return self.mav.home_position_encode(
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000.0)),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            time_usec=int((now - self.boot) * 1e6),
        )

    def autopilot_version(self, now: float) -> mavlink.MAVLink_message:
        uid = 0x5357_4152_4D00 + self.mav.srcSystem  # stable per vehicle: "SWARM" + system id
        return self.mav.autopilot_version_encode(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid
        )

    def sys_status(self, now: float) -> mavlink.MAVLink_message:
        v, bat = self.v, self.v.battery
        health = _SENSORS
        if not v.position_fix:
            health &= ~MAV.MAV_SYS_STATUS_SENSOR_GPS
        if "lidar" in v.failures:
            health &= ~MAV.MAV_SYS_STATUS_SENSOR_PROXIMITY
        if v.motors_failed():
            health &= ~MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        if v.preflight_failure() is not None:
            health &= ~MAV.MAV_SYS_STATUS_PREARM_CHECK
        return self.mav.sys_status_encode(
            _SENSORS,
            _SENSORS,
            health,
            0,
            int(round(bat.voltage_v * 1000.0)),
            int(round(bat.current_a * 100.0)),
            int(round(bat.remaining * 100.0)),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def battery_status(self, now: float) -> mavlink.MAVLink_message:
        v, bat = self.v, self.v.battery
        cell_mv = int(round(bat.voltage_v / bat.cells * 1000.0))
        cells = [cell_mv] * min(bat.cells, 10) + [_UNUSED_CELL] * (10 - min(bat.cells, 10))
        left_mah = bat.remaining * bat.capacity_mah
        state = (
            MAV.MAV_BATTERY_CHARGE_STATE_CRITICAL
            if bat.remaining < v.params.battery_critical
            else MAV.MAV_BATTERY_CHARGE_STATE_LOW
            if bat.remaining < v.params.battery_low
            else MAV.MAV_BATTERY_CHARGE_STATE_OK
        )
        return self.mav.battery_status_encode(
            0,
            MAV.MAV_BATTERY_FUNCTION_ALL,
            MAV.MAV_BATTERY_TYPE_LIPO,
            _INT16,  # temperature unknown
            cells,
            int(round(bat.current_a * 100.0)),
            int(round(bat.capacity_mah - left_mah)),
            -1,  # energy consumed unknown
            int(round(bat.remaining * 100.0)),
            time_remaining=int(left_mah * 3.6 / bat.current_a) if bat.current_a > 0 else 0,
            charge_state=state,
        )

    def gps_raw_int(self, now: float) -> mavlink.MAVLink_message:
        v = self.v
        usec = int((now - self.boot) * 1e6)
        if not v.position_fix:
            return self.mav.gps_raw_int_encode(
                usec, MAV.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 0xFFFF, 0xFFFF, 0xFFFF, 0xFFFF, 0
            )
        lat, lon, alt = self.geo.to_geodetic(v.reported_pos)
        vel = v.reported_vel
        vn, ve = float(vel[1]), float(vel[0])
        cog = int(round(math.degrees(math.atan2(ve, vn)) * 100.0)) % 36000
        acc = v.estimate.grade.reported
        return self.mav.gps_raw_int_encode(
            usec,
            MAV.GPS_FIX_TYPE_3D_FIX,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000.0)),
            80,  # HDOP 0.8
            120,  # VDOP 1.2
            int(round(math.hypot(vn, ve) * 100.0)),
            cog,
            SATELLITES,
            alt_ellipsoid=int(round(alt * 1000.0)),
            h_acc=int(round(acc.gps_h_acc * 1000.0)),
            v_acc=int(round(acc.gps_v_acc * 1000.0)),
            vel_acc=int(round(acc.gps_vel_acc * 1000.0)),
        )

    def odometry(self, now: float) -> mavlink.MAVLink_message:
        """PX4's ODOMETRY: the local estimate (NED, MAV_FRAME_LOCAL_NED), the EKF's variances on the diagonals
        (row-major upper triangles, NaN off them, as PX4 fills them)."""
        v, acc = self.v, self.v.estimate.grade.reported
        p, vel = v.local_ned()
        pose = [math.nan] * 21
        pose[0] = pose[6] = acc.sigma_h**2
        pose[11] = acc.sigma_v**2
        twist = [math.nan] * 21
        twist[0] = twist[6] = twist[11] = acc.sigma_vel**2
        roll, pitch, yaw = v.attitude()
        q = _quaternion(roll, pitch, yaw)
        rates = (float(x) for x in v.body.rates)
        return self.mav.odometry_encode(
            int((now - self.boot) * 1e6),
            MAV.MAV_FRAME_LOCAL_NED,
            MAV.MAV_FRAME_LOCAL_NED,  # PX4 v1.16 sends the velocity in the local frame too
            *(float(x) for x in p),
            q,
            *(float(x) for x in vel),
            *rates,
            pose,
            twist,
            estimator_type=MAV.MAV_ESTIMATOR_TYPE_AUTOPILOT,
        )

    def estimator_status(self, now: float) -> mavlink.MAVLink_message:
        """ESTIMATOR_STATUS: PX4's eph = sqrt(var_north + var_east) and epv (the test ratios all well inside 1)."""
        acc = self.v.estimate.grade.reported
        return self.mav.estimator_status_encode(
            int((now - self.boot) * 1e6), _EKF_HEALTHY, 0.05, 0.05, 0.05, 0.1, 0.0, math.nan,
            math.sqrt(2.0) * acc.sigma_h, acc.sigma_v,
        )  # fmt: skip
