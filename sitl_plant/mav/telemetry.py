"""MAVLink telemetry messages built from the autopilot's telemetry snapshot (pymavlink).

Values come from the autopilot's estimator and the sensor models, never from ground truth.
Units follow common.xml (ms, µs, degE7, mm, cm/s, cdeg, mV, cA, ...); rounding is explicit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.types import ImuSample
from sitl_plant.mav import streams as ids

MAV_TYPE_OCTOROTOR = mavlink2.MAV_TYPE_OCTOROTOR  # 14
MAV_AUTOPILOT_PX4 = mavlink2.MAV_AUTOPILOT_PX4  # 12
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "1.15.0 release", PX4 layout
CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
# SYS_STATUS sensor bits the autopilot reports (present = enabled; health from the snapshot).
SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
)
PREARM_CHECK = mavlink2.MAV_SYS_STATUS_PREARM_CHECK  # 0x10000000


class Snapshot:
    """The autopilot's Telemetry and the latest raw IMU sample (for HIGHRES_IMU).

    :meth:`lazy` builds the Telemetry on first use of a field other than ``time_boot_s``,
    ``pos_ned_m``, ``vel_ned_m_s``, ``euler_rad``, ``omega_frd_rad_s`` and ``alt_amsl_m``
    (given at once) and ``position``, ``relative_alt_m`` and ``q_wxyz`` (made on first use,
    without the rest): most control steps publish only ATTITUDE, HIGHRES_IMU and
    LOCAL_POSITION_NED, every fifth one GLOBAL_POSITION_INT and ATTITUDE_QUATERNION too (the
    50 Hz streams), and the whole Telemetry costs ~40 µs."""

    __slots__ = ("_tel", "_make", "_geo", "_make_geo", "imu", "time_boot_s", "pos_ned_m",
                 "vel_ned_m_s", "euler_rad", "omega_frd_rad_s", "alt_amsl_m", "attitude_sp")

    def __init__(self, tel: Any, imu: ImuSample | None) -> None:
        self._tel, self._make, self.imu = tel, None, imu
        self.attitude_sp = tel.q_sp_wxyz is not None
        self._geo, self._make_geo = (tel.position, tel.relative_alt_m, tel.q_wxyz), None
        self.time_boot_s, self.pos_ned_m, self.vel_ned_m_s = (tel.time_boot_s, tel.pos_ned_m,
                                                              tel.vel_ned_m_s)
        self.euler_rad, self.omega_frd_rad_s = tel.euler_rad, tel.omega_frd_rad_s
        self.alt_amsl_m = tel.position.alt_amsl_m

    @classmethod
    def lazy(cls, make: Callable[[], Any], imu: ImuSample | None,
             kinematics: tuple[float, Any, Any, Any, Any, float],
             geodetic: Callable[[], tuple[Any, float, Any]] | None = None,
             attitude_sp: bool = True) -> Snapshot:
        """``make()`` builds the Telemetry when a field needs it; ``kinematics``: its
        (time_boot_s, pos_ned_m, vel_ned_m_s, euler_rad, omega_frd_rad_s,
        position.alt_amsl_m), the same values; ``geodetic()`` its (position, relative_alt_m,
        q_wxyz), the same values (None: taken from the whole Telemetry). ``attitude_sp``:
        False if the Telemetry's ``q_sp_wxyz`` is None (the attitude loop is not running),
        so that ATTITUDE_TARGET, which then says nothing, does not build it."""
        snap = cls.__new__(cls)
        snap._tel, snap._make, snap.imu = None, make, imu
        snap.attitude_sp = attitude_sp
        snap._geo, snap._make_geo = None, geodetic
        (snap.time_boot_s, snap.pos_ned_m, snap.vel_ned_m_s, snap.euler_rad,
         snap.omega_frd_rad_s, snap.alt_amsl_m) = kinematics
        return snap

    def _geodetic(self) -> tuple[Any, float, Any]:
        g = self._geo
        if g is None:
            tel, make = self._tel, self._make_geo
            if tel is not None or make is None:
                tel = self.tel
                g = (tel.position, tel.relative_alt_m, tel.q_wxyz)
            else:
                g = make()
            self._geo = g
        return g

    @property
    def position(self) -> Any:
        return self._geodetic()[0]

    @property
    def relative_alt_m(self) -> float:
        return self._geodetic()[1]

    @property
    def q_wxyz(self) -> Any:
        return self._geodetic()[2]

    @property
    def tel(self) -> Any:
        if self._tel is None:
            self._tel = self._make()
        return self._tel

    def __getattr__(self, name: str) -> Any:  # (only for names that are not slots above)
        return getattr(self.tel, name)


def _i(x: float, lo: int, hi: int) -> int:
    """Round and clamp into an integer field (non-finite → lo)."""
    if not math.isfinite(x):
        return lo
    return max(lo, min(hi, round(x)))


def heartbeat(t: Any) -> Any:
    return mavlink2.MAVLink_heartbeat_message(
        MAV_TYPE_OCTOROTOR, MAV_AUTOPILOT_PX4, t.base_mode, t.custom_mode, t.system_status, 3)


def autopilot_version(system_id: int) -> Any:
    uid = 0x4E444F42_00000000 | system_id  # "NDOB" + sysid: stable per vehicle
    return mavlink2.MAVLink_autopilot_version_message(
        CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, uid,
        bytes(18))


def build(msg_id: int, t: Any) -> Any | None:
    """The stream message ``msg_id`` from snapshot ``t`` (None if it has nothing to say).

    ``t`` is a :class:`Snapshot`: the autopilot core's Telemetry plus the last IMU sample."""
    fn = _BUILDERS.get(msg_id)
    return None if fn is None else fn(t)


def _ms(t: Any) -> int:
    return _i(t.time_boot_s * 1e3, 0, 2**32 - 1)


def _us(t: Any) -> int:
    return _i(t.time_boot_s * 1e6, 0, 2**63 - 1)


def _sys_status(t: Any) -> Any:
    health = SENSORS
    for ok, bit in ((t.gyro_ok, mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO),
                    (t.accel_ok, mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL),
                    (t.mag_ok, mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG),
                    (t.gps_ok, mavlink2.MAV_SYS_STATUS_SENSOR_GPS),
                    (t.ekf_ok, mavlink2.MAV_SYS_STATUS_AHRS)):
        if not ok:
            health &= ~bit
    if t.battery_warning >= 2:
        health &= ~mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
    present = SENSORS | PREARM_CHECK
    enabled = SENSORS | PREARM_CHECK
    if t.prearm_ok:
        health |= PREARM_CHECK
    return mavlink2.MAVLink_sys_status_message(
        present, enabled, health, 250,
        _i(t.battery_voltage_v * 1e3, 0, 65535), _i(t.battery_current_a * 100, -1, 32767),
        _i(t.battery_remaining * 100, -1, 100), 0, 0, 0, 0, 0, 0, 0, 0, 0)


def _attitude(t: Any) -> Any:
    e, w = t.euler_rad, t.omega_frd_rad_s
    return mavlink2.MAVLink_attitude_message(_ms(t), float(e[0]), float(e[1]), float(e[2]),
                                             float(w[0]), float(w[1]), float(w[2]))


def _attitude_target(t: Any) -> Any | None:
    """ATTITUDE_TARGET: the attitude loop's setpoint and thrust (none while it is not
    running, e.g. disarmed or in rate control)."""
    if not t.attitude_sp:  # (known without the whole Telemetry: most steps in motor mode)
        return None
    q = t.q_sp_wxyz
    if q is None:
        return None
    thr = min(max(t.throttle, 0.0), 1.0)
    return mavlink2.MAVLink_attitude_target_message(
        _ms(t), 0b111, [float(x) for x in q], 0.0, 0.0, 0.0, float(thr))


def _attitude_quaternion(t: Any) -> Any:
    q, w = t.q_wxyz, t.omega_frd_rad_s
    return mavlink2.MAVLink_attitude_quaternion_message(
        _ms(t), float(q[0]), float(q[1]), float(q[2]), float(q[3]),
        float(w[0]), float(w[1]), float(w[2]), [0.0, 0.0, 0.0, 0.0])


def _local_position(t: Any) -> Any:
    p, v = t.pos_ned_m, t.vel_ned_m_s
    return mavlink2.MAVLink_local_position_ned_message(
        _ms(t), float(p[0]), float(p[1]), float(p[2]), float(v[0]), float(v[1]), float(v[2]))


def _heading_cdeg(t: Any) -> int:
    return _i(math.degrees(float(t.euler_rad[2])) % 360.0 * 100, 0, 35999)


def _global_position(t: Any) -> Any:
    g, v = t.position, t.vel_ned_m_s
    rel = t.relative_alt_m
    return mavlink2.MAVLink_global_position_int_message(
        _ms(t), g.lat_e7, g.lon_e7, _i(g.alt_amsl_m * 1e3, -2**31, 2**31 - 1),
        _i(rel * 1e3, -2**31, 2**31 - 1), _i(v[0] * 100, -32768, 32767),
        _i(v[1] * 100, -32768, 32767), _i(v[2] * 100, -32768, 32767), _heading_cdeg(t))


def _gps_raw(t: Any) -> Any:
    g, v = t.position, t.vel_ned_m_s
    speed = math.hypot(float(v[0]), float(v[1]))
    cog = math.degrees(math.atan2(float(v[1]), float(v[0]))) % 360.0 if speed > 0.2 else 0.0
    return mavlink2.MAVLink_gps_raw_int_message(
        _us(t), 6, g.lat_e7, g.lon_e7, _i(g.alt_amsl_m * 1e3, -2**31, 2**31 - 1), 30, 40,
        _i(speed * 100, 0, 65534), _i(cog * 100, 0, 35999), 16, 0, 10, 20, 20, 0, 0)


def _highres_imu(t: Any) -> Any:
    if t.imu is None:
        return None  # no IMU sample yet
    a, g = t.imu.accel_frd_m_s2, t.imu.gyro_frd_rad_s
    return mavlink2.MAVLink_highres_imu_message(
        round(t.imu.time_s * 1e6) & (2**64 - 1), float(a[0]), float(a[1]), float(a[2]),
        float(g[0]), float(g[1]), float(g[2]),
        0.21, 0.0, 0.43, 1013.25, 0.0, float(t.alt_amsl_m), 20.0,
        0b111111 | (1 << 9) | (1 << 11) | (1 << 12), 0)


def _extended_sys_state(t: Any) -> Any:
    return mavlink2.MAVLink_extended_sys_state_message(mavlink2.MAV_VTOL_STATE_UNDEFINED,
                                                       t.landed_state)


def home_position(t: Any) -> Any:
    h, x = t.home, t.home_ned_m  # home in the local frame too: x, y, z (m, NED)
    return mavlink2.MAVLink_home_position_message(
        h.lat_e7, h.lon_e7, _i(h.alt_amsl_m * 1e3, -2**31, 2**31 - 1),
        float(x[0]), float(x[1]), float(x[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, _us(t))


def gps_global_origin(origin: Any, t: Any) -> Any:
    """GPS_GLOBAL_ORIGIN: the geodetic position of the local NED frame's origin."""
    return mavlink2.MAVLink_gps_global_origin_message(
        origin.lat_e7, origin.lon_e7, _i(origin.alt_amsl_m * 1e3, -2**31, 2**31 - 1), _us(t))


def _battery(t: Any) -> Any:
    # Cell voltages unknown: the total in cell 0, the rest UINT16_MAX (common.xml).
    voltages = [_i(t.battery_voltage_v * 1e3, 0, 65534)] + [65535] * 9
    charge = (mavlink2.MAV_BATTERY_CHARGE_STATE_OK, mavlink2.MAV_BATTERY_CHARGE_STATE_LOW,
              mavlink2.MAV_BATTERY_CHARGE_STATE_CRITICAL,
              mavlink2.MAV_BATTERY_CHARGE_STATE_EMERGENCY)[max(0, min(3, t.battery_warning))]
    return mavlink2.MAVLink_battery_status_message(
        0, mavlink2.MAV_BATTERY_FUNCTION_ALL, mavlink2.MAV_BATTERY_TYPE_LIPO, 2500,
        voltages, _i(t.battery_current_a * 100, -1, 32767),
        _i(t.battery_consumed_mah, -1, 2**31 - 1), -1, _i(t.battery_remaining * 100, -1, 100),
        0, charge, [0, 0, 0, 0], 0, 0)


def _vfr_hud(t: Any) -> Any:
    v = t.vel_ned_m_s
    gs = math.hypot(float(v[0]), float(v[1]))
    return mavlink2.MAVLink_vfr_hud_message(
        gs, gs, _heading_cdeg(t) // 100, _i(t.throttle * 100, 0, 100),
        float(t.position.alt_amsl_m), float(-v[2]))


def _altitude(t: Any) -> Any:
    amsl = float(t.position.alt_amsl_m)
    rel = amsl - t.home.alt_amsl_m
    return mavlink2.MAVLink_altitude_message(
        _us(t), amsl, amsl, float(-t.pos_ned_m[2]), rel, float("nan"), float("nan"))


def _mission_current(t: Any) -> Any:
    return mavlink2.MAVLink_mission_current_message(
        t.mission_seq, t.mission_total, t.mission_state, 0)


def _servo_output(t: Any) -> Any:
    pwm = [_i(1000 + 1000 * float(c), 1000, 2000) for c in t.rotor_controls[:8]]
    pwm += [0] * (16 - len(pwm))
    return mavlink2.MAVLink_servo_output_raw_message(_us(t) & 0xFFFFFFFF, 0, *pwm)


def _actuator_output(t: Any) -> Any:
    vals = [float(c) for c in t.rotor_controls[:8]]
    return mavlink2.MAVLink_actuator_output_status_message(
        _us(t), (1 << len(vals)) - 1, vals + [0.0] * (32 - len(vals)))


_BUILDERS = {
    ids.SYS_STATUS: _sys_status, ids.ATTITUDE: _attitude,
    ids.ATTITUDE_QUATERNION: _attitude_quaternion, ids.LOCAL_POSITION_NED: _local_position,
    ids.ATTITUDE_TARGET: _attitude_target,
    ids.GLOBAL_POSITION_INT: _global_position, ids.GPS_RAW_INT: _gps_raw,
    ids.HIGHRES_IMU: _highres_imu, ids.EXTENDED_SYS_STATE: _extended_sys_state,
    ids.HOME_POSITION: home_position, ids.BATTERY_STATUS: _battery, ids.VFR_HUD: _vfr_hud,
    ids.ALTITUDE: _altitude, ids.MISSION_CURRENT: _mission_current,
    ids.SERVO_OUTPUT_RAW: _servo_output, ids.ACTUATOR_OUTPUT_STATUS: _actuator_output,
    ids.HEARTBEAT: heartbeat,
}
