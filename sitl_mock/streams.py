"""Which message each link streams, at PX4's default rates, and how each is built.

Rates are those recorded from PX4 SITL on the onboard (API) link (shared/reference): a stream
set on PX4's `onboard` mavlink instance. The GCS link carries a smaller set, position and
attitude at 50 Hz as recorded. SET_MESSAGE_INTERVAL changes a rate per link, as PX4 does.
Builders take a `VehicleView` and return a pymavlink message; they never raise on odd state.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import development as mav  # common + CURRENT_MODE

from agents.frames import TangentPlane
from sitl_mock.px4 import (
    MAV_AUTOPILOT_PX4,
    MAV_TYPE_QUADROTOR,
    PREARM_CHECK_BIT,
    SENSORS_ENABLED,
    SENSORS_HEALTH,
    SENSORS_PRESENT,
    STANDARD_MODE,
    Mode,
    base_mode,
)

G = 9.80665

# message name -> default rate (Hz) on each link; 0 means "not streamed, on request only"
ONBOARD_RATES_HZ: dict[str, float] = {
    "ATTITUDE": 100.0, "HIGHRES_IMU": 50.0, "ATTITUDE_QUATERNION": 50.0,
    "GLOBAL_POSITION_INT": 50.0, "LOCAL_POSITION_NED": 30.0, "ODOMETRY": 30.0,
    "TIMESYNC": 10.0, "ALTITUDE": 10.0, "DISTANCE_SENSOR": 10.0, "ATTITUDE_TARGET": 10.0,
    "POSITION_TARGET_LOCAL_NED": 10.0, "SERVO_OUTPUT_RAW": 10.0, "VFR_HUD": 10.0,
    "POSITION_TARGET_GLOBAL_INT": 10.0, "GPS_RAW_INT": 8.0, "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0, "HEARTBEAT": 1.0, "SYSTEM_TIME": 1.0, "ESTIMATOR_STATUS": 1.0,
    "MISSION_CURRENT": 1.0, "SCALED_PRESSURE": 1.0, "OPEN_DRONE_ID_LOCATION": 1.0,
    "OPEN_DRONE_ID_SYSTEM": 1.0, "HOME_POSITION": 0.5, "BATTERY_STATUS": 0.5,
    "CURRENT_MODE": 0.5, "VIBRATION": 0.5,
}
GCS_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 50.0,
    "GLOBAL_POSITION_INT": 50.0, "LOCAL_POSITION_NED": 10.0, "VFR_HUD": 4.0,
    "GPS_RAW_INT": 1.0, "ALTITUDE": 1.0, "SYSTEM_TIME": 1.0, "HOME_POSITION": 0.5,
    "BATTERY_STATUS": 0.5, "CURRENT_MODE": 0.5,
}


@dataclass
class VehicleView:
    """What the builders read of one vehicle, refreshed every physics tick."""

    system_id: int
    mode: Mode
    armed: bool
    system_status: int
    landed_state: int
    armable: bool
    boot_s: float  # seconds since boot
    pos_enu_m: np.ndarray  # fleet ENU
    vel_enu_m_s: np.ndarray
    acc_enu_m_s2: np.ndarray
    yaw_enu_rad: float
    home_enu_m: np.ndarray
    datum: tuple[float, float, float]  # lat, lon, alt of the fleet frame's origin
    battery_frac: float
    target_enu_m: np.ndarray | None  # position target in AUTO modes
    intended_mode: Mode | None = None  # the user's mode (differs from `mode` in a failsafe)

    @property
    def time_boot_ms(self) -> int:
        return int(self.boot_s * 1000) & 0xFFFFFFFF

    @property
    def time_usec(self) -> int:
        return int(self.boot_s * 1e6)

    def local_ned(self) -> tuple[float, float, float]:
        d = self.pos_enu_m - self.home_enu_m
        return float(d[1]), float(d[0]), float(-d[2])

    def vel_ned(self) -> tuple[float, float, float]:
        v = self.vel_enu_m_s
        return float(v[1]), float(v[0]), float(-v[2])

    def yaw_ned(self) -> float:
        return (math.pi / 2 - self.yaw_enu_rad + math.pi) % (2 * math.pi) - math.pi

    def attitude(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) NED from the horizontal acceleration (a multicopter tilts)."""
        psi = self.yaw_ned()
        an, ae = float(self.acc_enu_m_s2[1]), float(self.acc_enu_m_s2[0])
        fwd = math.cos(psi) * an + math.sin(psi) * ae
        right = -math.sin(psi) * an + math.cos(psi) * ae
        return math.atan2(right, G), -math.atan2(fwd, G), psi

    def quaternion(self) -> list[float]:
        r, p, y = self.attitude()
        cr, sr, cp, sp, cy, sy = (math.cos(r / 2), math.sin(r / 2), math.cos(p / 2),
                                  math.sin(p / 2), math.cos(y / 2), math.sin(y / 2))
        return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]

    def geodetic(self, enu: np.ndarray | None = None) -> tuple[int, int, float]:
        if enu is None:  # the vehicle's own position: asked by several streams per tick
            cached = self.__dict__.get("_geo")
            if cached is None:
                cached = self.__dict__["_geo"] = self._geodetic(self.pos_enu_m)
            return cached
        return self._geodetic(enu)

    def _geodetic(self, enu: np.ndarray) -> tuple[int, int, float]:
        lat, lon, alt = _plane(self.datum).to_geodetic(float(enu[0]), float(enu[1]),
                                                       float(enu[2]))
        return round(lat * 1e7), round(lon * 1e7), alt


@functools.lru_cache(maxsize=8)
def _plane(datum: tuple[float, float, float]) -> TangentPlane:
    return TangentPlane(*datum)


def heartbeat(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_heartbeat_message(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4,
                                         base_mode(v.mode, v.armed), int(v.mode),
                                         v.system_status, 3)


def sys_status(v: VehicleView) -> mav.MAVLink_message:
    health = SENSORS_HEALTH if v.armable else SENSORS_HEALTH & ~PREARM_CHECK_BIT
    volt = int(14000 + 2200 * v.battery_frac)
    return mav.MAVLink_sys_status_message(
        SENSORS_PRESENT, SENSORS_ENABLED, health, 150, volt, -100 if not v.armed else 1000,
        round(100 * v.battery_frac), 0, 0, 0, 0, 0, 0, 0, 0, 1)


def global_position_int_fields(v: VehicleView) -> tuple:
    """GLOBAL_POSITION_INT's fields in wire order (the stream every agent reads at its control
    rate: `Link.send_fields` packs them without a pymavlink message object)."""
    lat, lon, alt = v.geodetic()
    vn, ve, vd = v.vel_ned()
    rel = float(v.pos_enu_m[2] - v.home_enu_m[2])
    hdg = int(math.degrees(v.yaw_ned()) % 360 * 100)
    return (v.time_boot_ms, lat, lon, int(alt * 1000), int(rel * 1000), int(vn * 100),
            int(ve * 100), int(vd * 100), hdg)


def global_position_int(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_global_position_int_message(*global_position_int_fields(v))


def local_position_ned(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_local_position_ned_message(v.time_boot_ms, *v.local_ned(), *v.vel_ned())


def attitude(v: VehicleView) -> mav.MAVLink_message:
    r, p, y = v.attitude()
    return mav.MAVLink_attitude_message(v.time_boot_ms, r, p, y, 0.0, 0.0, 0.0)


def attitude_quaternion(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_attitude_quaternion_message(v.time_boot_ms, *v.quaternion(), 0.0, 0.0,
                                                   0.0, [0.0, 0.0, 0.0, 0.0])


def highres_imu(v: VehicleView) -> mav.MAVLink_message:
    a = v.acc_enu_m_s2
    return mav.MAVLink_highres_imu_message(
        v.time_usec, float(a[1]), float(a[0]), -G - float(a[2]), 0.0, 0.0, 0.0, 0.21, 0.02,
        0.43, 955.7, 0.0, v.geodetic()[2], 15.0, 511, 0)


def odometry(v: VehicleView) -> mav.MAVLink_message:
    cov = [float("nan")] * 21
    return mav.MAVLink_odometry_message(v.time_usec, 1, 1, *v.local_ned(), v.quaternion(),
                                        *v.vel_ned(), 0.0, 0.0, 0.0, cov, cov, 0, 8, 0)


def altitude(v: VehicleView) -> mav.MAVLink_message:
    alt = v.geodetic()[2]
    rel = float(v.pos_enu_m[2] - v.home_enu_m[2])
    agl = max(0.0, float(v.pos_enu_m[2]))
    return mav.MAVLink_altitude_message(v.time_usec, alt, alt, rel, rel, agl, agl)


def vfr_hud(v: VehicleView) -> mav.MAVLink_message:
    gs = math.hypot(v.vel_enu_m_s[0], v.vel_enu_m_s[1])
    hdg = int(math.degrees(v.yaw_ned()) % 360)
    return mav.MAVLink_vfr_hud_message(float("nan"), gs, hdg, 40 if v.armed else 0,
                                       v.geodetic()[2], float(v.vel_enu_m_s[2]))


def gps_raw_int(v: VehicleView) -> mav.MAVLink_message:
    lat, lon, alt = v.geodetic()
    gs = math.hypot(v.vel_enu_m_s[0], v.vel_enu_m_s[1])
    cog = int(math.degrees(math.atan2(v.vel_enu_m_s[0], v.vel_enu_m_s[1])) % 360 * 100)
    return mav.MAVLink_gps_raw_int_message(v.time_usec, 3, lat, lon, int(alt * 1000), 70, 110,
                                           int(gs * 100), cog, 10, int(alt * 1000), 900, 1780,
                                           400, 0, 0)


def extended_sys_state(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_extended_sys_state_message(0, v.landed_state)


def home_position(v: VehicleView) -> mav.MAVLink_message:
    lat, lon, alt = v.geodetic(v.home_enu_m)
    return mav.MAVLink_home_position_message(lat, lon, int(alt * 1000), 0.0, 0.0, 0.0,
                                             [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, v.time_usec)


def battery_status(v: VehicleView) -> mav.MAVLink_message:
    mv = int(14000 + 2200 * v.battery_frac)
    return mav.MAVLink_battery_status_message(
        0, 1, 1, 32767, [mv] + [65535] * 9, -100 if not v.armed else 1000, -1, -1,
        round(100 * v.battery_frac), 0, 1, [0, 0, 0, 0], 0, 0)


def system_time(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_system_time_message(int(time.time() * 1e6), v.time_boot_ms)


def timesync(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_timesync_message(0, int(v.boot_s * 1e9))


def distance_sensor(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_distance_sensor_message(v.time_boot_ms, 0, 10000, 0, 0, 0, 25, 0)


def attitude_target(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_attitude_target_message(v.time_boot_ms, 0, v.quaternion(), 0.0, 0.0,
                                               0.0, 0.4 if v.armed else 0.001)


def position_target_local_ned(v: VehicleView) -> mav.MAVLink_message:
    nan = float("nan")
    return mav.MAVLink_position_target_local_ned_message(
        v.time_boot_ms, 1, 63, nan, nan, nan, nan, nan, nan, 0.0, 0.0, 100.0, v.yaw_ned(), 0.0)


def position_target_global_int(v: VehicleView) -> mav.MAVLink_message | None:
    if v.target_enu_m is None or not v.armed or v.mode in (Mode.OFFBOARD, Mode.POSCTL):
        return None
    lat, lon, alt = v.geodetic(v.target_enu_m)
    nan = float("nan")
    return mav.MAVLink_position_target_global_int_message(
        v.time_boot_ms, 5, 0, lat, lon, alt, nan, nan, nan, 0.0, 0.0, 100.0, v.yaw_ned(), 0.0)


def servo_output_raw(v: VehicleView) -> mav.MAVLink_message:
    pwm = 1500 if v.armed else 900
    return mav.MAVLink_servo_output_raw_message(v.time_usec & 0xFFFFFFFF, 0,
                                                *([pwm] * 4 + [900] * 12))


def estimator_status(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_estimator_status_message(v.time_usec, 1023, 0.05, 0.05, 0.02, 0.07,
                                                0.01, float("nan"), 0.29, 0.07)


def mission_current(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_mission_current_message(0, 65535, 1, 2)


def scaled_pressure(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_scaled_pressure_message(v.time_boot_ms, 955.8, 0.0, 1500, 0)


def odid_location(v: VehicleView) -> mav.MAVLink_message:
    lat, lon, alt = v.geodetic()
    return mav.MAVLink_open_drone_id_location_message(
        0, 0, [0] * 20, 2 if v.armed else 1, 0, 0, 0, lat, lon, alt, alt, 0,
        float(v.pos_enu_m[2]), 12, 5, 0, 3, 65535.0, 0)


def odid_system(v: VehicleView) -> mav.MAVLink_message:
    lat, lon, alt = v.geodetic(v.home_enu_m)
    return mav.MAVLink_open_drone_id_system_message(0, 0, [0] * 20, 0, 0, lat, lon, 1, 0,
                                                    -1000.0, -1000.0, 0, 0, alt, 0)


def current_mode(v: VehicleView) -> mav.MAVLink_message:
    intended = v.mode if v.intended_mode is None else v.intended_mode
    return mav.MAVLink_current_mode_message(STANDARD_MODE.get(v.mode, 0), int(v.mode),
                                            int(intended))


def vibration(v: VehicleView) -> mav.MAVLink_message:
    return mav.MAVLink_vibration_message(v.time_usec, 0.0, 0.09, 1.34, 0, 0, 0)


def autopilot_version(v: VehicleView) -> mav.MAVLink_message:
    custom = [0, 0, 0, 111, 59, 62, 231, 2]
    return mav.MAVLink_autopilot_version_message(
        59647, 17891328, 17891328, 101854463, 1, custom, custom, [0] * 8, 0, 0,
        0x4D4F434B00000000 + v.system_id, [0] * 18)


BUILDERS: dict[str, Callable[[VehicleView], mav.MAVLink_message | None]] = {
    "HEARTBEAT": heartbeat, "SYS_STATUS": sys_status,
    "GLOBAL_POSITION_INT": global_position_int, "LOCAL_POSITION_NED": local_position_ned,
    "ATTITUDE": attitude, "ATTITUDE_QUATERNION": attitude_quaternion,
    "HIGHRES_IMU": highres_imu, "ODOMETRY": odometry, "ALTITUDE": altitude,
    "VFR_HUD": vfr_hud, "GPS_RAW_INT": gps_raw_int, "EXTENDED_SYS_STATE": extended_sys_state,
    "HOME_POSITION": home_position, "BATTERY_STATUS": battery_status,
    "SYSTEM_TIME": system_time, "TIMESYNC": timesync, "DISTANCE_SENSOR": distance_sensor,
    "ATTITUDE_TARGET": attitude_target, "POSITION_TARGET_LOCAL_NED": position_target_local_ned,
    "POSITION_TARGET_GLOBAL_INT": position_target_global_int,
    "SERVO_OUTPUT_RAW": servo_output_raw, "ESTIMATOR_STATUS": estimator_status,
    "MISSION_CURRENT": mission_current, "SCALED_PRESSURE": scaled_pressure,
    "OPEN_DRONE_ID_LOCATION": odid_location, "OPEN_DRONE_ID_SYSTEM": odid_system,
    "CURRENT_MODE": current_mode, "VIBRATION": vibration,
    "AUTOPILOT_VERSION": autopilot_version,
}
# streams whose fields `Link.send_fields` packs directly (unsigned links), by name: (id, fields)
FAST_BUILDERS: dict[str, tuple[int, Callable[[VehicleView], tuple]]] = {
    "GLOBAL_POSITION_INT": (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, global_position_int_fields),
}
NAME_BY_ID: dict[int, str] = {
    mav.mavlink_map[k].msgname.upper() and k: mav.mavlink_map[k].msgname
    for k in mav.mavlink_map if mav.mavlink_map[k].msgname in BUILDERS
}
ID_BY_NAME: dict[str, int] = {v: k for k, v in NAME_BY_ID.items()}
