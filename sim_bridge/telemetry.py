"""Vehicle state -> MAVLink messages, in PX4's frames and units.

Local messages are relative to the vehicle's own start point (its EKF origin), global
ones go through the scenario's geodetic origin, so the companion can only place drones
in the shared frame the way it must with a real PX4: from GLOBAL_POSITION_INT.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from companion.frames import GeoOrigin, enu_to_ned
from sim_bridge.lidar import INCREMENT_DEG, SECTORS, Lidar
from sim_bridge.vehicle import Vehicle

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
        }

    def _ms(self, now: float) -> int:
        return int((now - self.boot) * 1000.0) & 0xFFFFFFFF

    def heartbeat(self, now: float) -> mavlink.MAVLink_message:
        v = self.v
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0)
        status = MAV.MAV_STATE_ACTIVE if v.armed else MAV.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, base, v.custom_mode, status)

    def local_position_ned(self, now: float) -> mavlink.MAVLink_message:
        p, vel = self.v.local_ned()
        return self.mav.local_position_ned_encode(self._ms(now), *(float(x) for x in p), *(float(x) for x in vel))

    def global_position_int(self, now: float) -> mavlink.MAVLink_message:
        v = self.v
        lat, lon, alt = self.geo.to_geodetic(v.pos)
        vn, ve, vd = enu_to_ned(v.vel) * 100.0
        hdg = int(round(math.degrees(v.heading) * 100.0)) % 36000
        rel_mm = int(round((v.pos[2] - v.home[2]) * 1000.0))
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
        return self.mav.attitude_encode(self._ms(now), roll, pitch, yaw, 0.0, 0.0, self.v.yaw_rate)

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
