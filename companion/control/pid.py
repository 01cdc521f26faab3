"""Cascade PID baseline in the style of PX4's multicopter controllers, as pure step functions.

Five separable loops, outermost first (each usable alone, e.g. by the plant's autopilot for
PX4-like offboard position / velocity / acceleration / attitude / body-rate setpoints)::

    position_step         P on position            → velocity setpoint   (+ velocity ff)
    velocity_step         PID on velocity          → acceleration setpt. (+ acceleration ff)
    acceleration_to_thrust  a_sp, ψ_sp             → collective thrust + attitude quaternion
    attitude_step         P on quaternion error    → body-rate setpoint  (+ yaw-rate ff)
    rate_step             PID on body rates        → angular accel. α → torque τ = J α

``pid_cascade_step`` chains them; ``attitude_rate_step`` chains the last two. Loops with memory
take and return a frozen state object; none mutates its inputs.

Units differ from PX4 in one place (see :class:`PidGains`): PX4's rate loop outputs a
normalised torque, ours outputs an angular acceleration (rad/s²) that is multiplied by J, so
the rate gains are physical (P in 1/s, I in 1/s², D dimensionless) and the same numbers give the
same closed-loop dynamics on any airframe. PX4's gains map as ``K_ours ≈ K_px4 · τ_max / J``,
τ_max the airframe's torque authority about the axis at hover. For octo_x (arm 0.225 m,
3.01 N rotors, hover 1.37 N each, k_m = 0.016 m): τ_max ≈ 1.59 N·m roll/pitch, 0.17 N·m yaw,
so PX4's MC_ROLLRATE_P/I/D = 0.15/0.2/0.003 become ≈ 24 1/s, 32 1/s², 0.49 on J_x = 0.0098.

Hot paths work on Python floats (numpy's per-call overhead dominates on 3-vectors); the
public per-loop functions convert at their boundary. Non-finite inputs raise ValueError.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from companion.control.base import ControlOutput
from companion.control.vehicle import VehicleModel
from companion.geometry import GRAVITY_M_S2
from companion.params import ConfigError, ParamGroup, param
from companion.types import ActuatorCommand, StateEstimate, TrajectoryPoint, WrenchCommand

G = GRAVITY_M_S2
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)
NO_SATURATION: tuple[int, int, int] = (0, 0, 0)
# PX4's rate integrator fades out for large rate errors (i_factor = 1 − (e / 400°/s)²): a big
# error is a manoeuvre, not a disturbance.
_I_FADE_RAD_S = math.radians(400.0)


@dataclass(frozen=True)
class PidGains(ParamGroup):
    """Gains and limits; names and defaults follow PX4 (v1.14) where PX4 has the parameter.

    Position/velocity gains are PX4's own units (PX4's MPC_*_VEL_*_ACC already map to m/s²).
    Rate gains are *physical* (module docstring): PX4 defaults mapped with τ_max/J for the
    octo_x airframe, then checked on a rate loop with 25–40 ms motor lag, one-sample delay and
    the 30 Hz D-term filter: rate step overshoot 7–11 %, attitude step (MC_ROLL_P 6.5)
    overshoot 2–3 %, 5 % settling 0.25–0.27 s, still well damped at 3× the gains. PX4's yaw maps
    to a sluggish P ≈ 2 1/s (yaw authority is small), so the yaw rate gains are chosen instead:
    P 8 gives ζ ≈ 0.9 with a 40 ms lag (yaw attitude step: no overshoot, 0.65 s to 5 %).
    Names marked *ours* do not exist in PX4.
    """

    # -- position loop (P) -----------------------------------------------------------------
    xy_p: float = param("MPC_XY_P", 0.95, 0.0, 10.0, "1/s", "horizontal position P gain")
    z_p: float = param("MPC_Z_P", 1.0, 0.0, 10.0, "1/s", "vertical position P gain")
    xy_vel_max_m_s: float = param("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "m/s",
                                  "horizontal velocity setpoint limit (feedforward has priority)")
    z_vel_max_up_m_s: float = param("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "m/s",
                                    "maximum climb rate setpoint")
    z_vel_max_dn_m_s: float = param("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "m/s",
                                    "maximum descent rate setpoint")
    # -- velocity loop (PID) -> acceleration -----------------------------------------------
    xy_vel_p: float = param("MPC_XY_VEL_P_ACC", 1.8, 0.0, 20.0, "1/s",
                            "horizontal velocity P gain")
    xy_vel_i: float = param("MPC_XY_VEL_I_ACC", 0.4, 0.0, 20.0, "1/s^2",
                            "horizontal velocity I gain")
    xy_vel_d: float = param("MPC_XY_VEL_D_ACC", 0.2, 0.0, 5.0, "",
                            "horizontal velocity D gain (on the measured velocity)")
    z_vel_p: float = param("MPC_Z_VEL_P_ACC", 4.0, 0.0, 30.0, "1/s", "vertical velocity P gain")
    z_vel_i: float = param("MPC_Z_VEL_I_ACC", 2.0, 0.0, 30.0, "1/s^2", "vertical velocity I gain")
    z_vel_d: float = param("MPC_Z_VEL_D_ACC", 0.0, 0.0, 5.0, "",
                           "vertical velocity D gain (on the measured velocity)")
    vel_d_lp_hz: float = param("MPC_VELD_LP", 5.0, 0.5, 100.0, "Hz",
                               "low-pass cutoff of the velocity derivative (D term)")
    xy_vel_i_lim_m_s2: float = param("MPC_XY_VEL_I_LIM", 7.0, 0.0, 20.0, "m/s^2",
                                     "ours: horizontal velocity-integrator norm limit")
    z_vel_i_lim_m_s2: float = param("MPC_Z_VEL_I_LIM", 9.81, 0.0, 20.0, "m/s^2",
                                    "ours: vertical velocity-integrator limit (PX4: g)")
    # -- acceleration -> thrust and attitude -------------------------------------------------
    tilt_max_deg: float = param("MPC_TILT_MAX", 35.0, 20.0, 89.0, "deg",
                                "maximum tilt of the thrust vector")
    thr_min: float = param("MPC_THR_MIN", 0.12, 0.0, 1.0, "norm",
                           "minimum collective thrust, fraction of the vehicle's maximum")
    thr_max: float = param("MPC_THR_MAX", 1.0, 0.0, 1.0, "norm",
                           "maximum collective thrust, fraction of the vehicle's maximum")
    # -- attitude loop (P on the quaternion error) -----------------------------------------
    roll_p: float = param("MC_ROLL_P", 6.5, 0.0, 12.0, "1/s", "roll attitude P gain")
    pitch_p: float = param("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "pitch attitude P gain")
    yaw_p: float = param("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "yaw attitude P gain")
    yaw_weight: float = param("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "",
                              "share of the yaw error corrected with the tilt (tilt first)")
    roll_rate_max_deg_s: float = param("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s",
                                       "roll-rate setpoint limit")
    pitch_rate_max_deg_s: float = param("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s",
                                        "pitch-rate setpoint limit")
    yaw_rate_max_deg_s: float = param("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s",
                                      "yaw-rate setpoint limit")
    # -- rate loop (PID) -> angular acceleration (physical units, see class docstring) ------
    roll_rate_p: float = param("MC_ROLLRATE_P", 24.0, 0.0, 200.0, "1/s",
                               "roll-rate P gain (angular accel. per rate error)")
    roll_rate_i: float = param("MC_ROLLRATE_I", 32.0, 0.0, 500.0, "1/s^2", "roll-rate I gain")
    roll_rate_d: float = param("MC_ROLLRATE_D", 0.5, 0.0, 5.0, "", "roll-rate D gain")
    roll_int_lim: float = param("MC_RR_INT_LIM", 50.0, 0.0, 500.0, "rad/s^2",
                                "roll-rate integrator limit")
    pitch_rate_p: float = param("MC_PITCHRATE_P", 24.0, 0.0, 200.0, "1/s", "pitch-rate P gain")
    pitch_rate_i: float = param("MC_PITCHRATE_I", 32.0, 0.0, 500.0, "1/s^2", "pitch-rate I gain")
    pitch_rate_d: float = param("MC_PITCHRATE_D", 0.5, 0.0, 5.0, "", "pitch-rate D gain")
    pitch_int_lim: float = param("MC_PR_INT_LIM", 50.0, 0.0, 500.0, "rad/s^2",
                                 "pitch-rate integrator limit")
    yaw_rate_p: float = param("MC_YAWRATE_P", 8.0, 0.0, 200.0, "1/s", "yaw-rate P gain")
    yaw_rate_i: float = param("MC_YAWRATE_I", 5.0, 0.0, 500.0, "1/s^2", "yaw-rate I gain")
    yaw_rate_d: float = param("MC_YAWRATE_D", 0.0, 0.0, 5.0, "", "yaw-rate D gain")
    yaw_int_lim: float = param("MC_YR_INT_LIM", 5.0, 0.0, 500.0, "rad/s^2",
                               "yaw-rate integrator limit")
    dgyro_cutoff_hz: float = param("IMU_DGYRO_CUTOFF", 30.0, 1.0, 1000.0, "Hz",
                                   "low-pass cutoff of the rate derivative (D term)")
    gyro_comp: int = param("MC_GYRO_COMP", 0, 0, 1, "",
                           "ours: add ω × Jω to the torque (1) or not (0, PX4)", is_int=True)

    @cached_property
    def _k(self) -> _Derived:
        # Derived constants, once per gains object (frozen dataclass: cached in __dict__).
        t = math.radians(self.tilt_max_deg)
        w = self.yaw_weight
        return _Derived(
            cos_tilt=math.cos(t),
            sin_tilt=math.sin(t),
            tan_tilt=math.tan(t),
            rate_max=(math.radians(self.roll_rate_max_deg_s),
                      math.radians(self.pitch_rate_max_deg_s),
                      math.radians(self.yaw_rate_max_deg_s)),
            # PX4 divides the yaw gain by the weight so the small-error yaw gain is MC_YAW_P.
            att_p=(self.roll_p, self.pitch_p, self.yaw_p / w if w > 1e-4 else 0.0),
            arw_xy=2.0 / self.xy_vel_p if self.xy_vel_p > 0.0 else 0.0,
            tau_vel_d_s=1.0 / (2.0 * math.pi * self.vel_d_lp_hz),
            tau_rate_d_s=1.0 / (2.0 * math.pi * self.dgyro_cutoff_hz),
        )


@dataclass(frozen=True, slots=True)
class _Derived:
    cos_tilt: float
    sin_tilt: float
    tan_tilt: float
    rate_max: Vec3
    att_p: Vec3
    arw_xy: float
    tau_vel_d_s: float
    tau_rate_d_s: float


# ---------------------------------------------------------------------------------------------
# States and outputs
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class VelocityLoopState:
    """Velocity-loop memory (tuples: truly immutable, and cheap in the hot path).

    ``int_acc_ned_m_s2`` is the integrator (its negative estimates the specific-force
    disturbance); ``prev_vel_ned_m_s`` is None before the first step (D term starts at 0).
    """

    int_acc_ned_m_s2: Vec3 = ZERO3
    prev_vel_ned_m_s: Vec3 | None = None
    vel_dot_ned_m_s2: Vec3 = ZERO3  # low-pass filtered derivative of the measured velocity


@dataclass(frozen=True, slots=True)
class RateLoopState:
    """Rate-loop memory: integrator (rad/s²) and the measured-rate derivative filter."""

    int_acc_frd_rad_s2: Vec3 = ZERO3
    prev_omega_frd_rad_s: Vec3 | None = None
    omega_dot_frd_rad_s2: Vec3 = ZERO3  # low-pass filtered derivative of the measured rates


@dataclass(frozen=True, slots=True)
class PidState:
    """Whole-cascade memory. ``torque_saturation`` (per FRD axis: +1 the allocator could not
    give the requested positive torque, −1 negative, 0 none) comes from the previous step's
    allocation and freezes the rate integrators in that direction (PX4's saturation status)."""

    vel: VelocityLoopState = field(default_factory=VelocityLoopState)
    rate: RateLoopState = field(default_factory=RateLoopState)
    torque_saturation: tuple[int, int, int] = NO_SATURATION


@dataclass(frozen=True, slots=True)
class ThrustSetpoint:
    """Result of :func:`acceleration_to_thrust`.

    ``saturation`` is +1 if the collective hit its maximum, −1 its minimum, else 0;
    ``acc_achieved_ned_m_s2`` is what that thrust produces, ``g e3 − (T/m) b_z``.
    """

    thrust_n: float
    q_sp_wxyz: np.ndarray  # (4,)
    body_z_ned: np.ndarray  # (3,) unit; the thrust pushes along −body_z_ned
    acc_achieved_ned_m_s2: np.ndarray  # (3,)
    saturation: int
    tilt_limited: bool


@dataclass(frozen=True, slots=True)
class RateLoopOutput:
    """Angular-acceleration setpoint (rad/s², FRD) and the torque J α [+ ω×Jω] (N·m)."""

    ang_acc_sp_frd_rad_s2: np.ndarray  # (3,)
    torque_frd_nm: np.ndarray  # (3,)


@dataclass(frozen=True, slots=True)
class InnerLoopOutput:
    """Result of :func:`attitude_rate_step` (thrust is the setpoint clipped to the vehicle)."""

    thrust_n: float
    torque_frd_nm: np.ndarray  # (3,)
    rate_sp_frd_rad_s: np.ndarray  # (3,)
    ang_acc_sp_frd_rad_s2: np.ndarray  # (3,)


@dataclass(frozen=True, slots=True)
class PidOutput:
    """Result of :func:`pid_cascade_step`; all vectors float64."""

    thrust_n: float
    torque_frd_nm: np.ndarray  # (3,)
    euler_sp_rad: np.ndarray  # (3,) attitude setpoint as [roll, pitch, yaw]
    q_sp_wxyz: np.ndarray  # (4,) attitude setpoint
    rate_sp_frd_rad_s: np.ndarray  # (3,)
    acc_sp_ned_m_s2: np.ndarray  # (3,) requested by the velocity loop, before tilt/thrust limits
    vel_sp_ned_m_s: np.ndarray  # (3,)
    ang_acc_sp_frd_rad_s2: np.ndarray  # (3,)
    thrust_saturation: int  # +1 at max, −1 at min, 0 inside


# ---------------------------------------------------------------------------------------------
# Scalar kernels (private; floats in, tuples out)
# ---------------------------------------------------------------------------------------------


def _position(p: Vec3, p_sp: Vec3, v_ff: Vec3, g: PidGains) -> Vec3:
    vx = g.xy_p * (p_sp[0] - p[0])
    vy = g.xy_p * (p_sp[1] - p[1])
    fx, fy = v_ff[0], v_ff[1]
    vmax = g.xy_vel_max_m_s
    sx, sy = vx + fx, vy + fy
    if sx * sx + sy * sy > vmax * vmax:
        # Feedforward keeps priority (PX4's constrainXY): scale the P part so |ff + s·p| = vmax.
        ff2 = fx * fx + fy * fy
        if ff2 >= vmax * vmax:
            # (vmax = 0 with no feedforward: the limit is zero speed, not 0/0)
            k = vmax / math.sqrt(ff2) if ff2 > 0.0 else 0.0
            sx, sy = fx * k, fy * k
        else:
            a = vx * vx + vy * vy
            b = 2.0 * (vx * fx + vy * fy)
            c = ff2 - vmax * vmax  # < 0, so one positive root
            s = (-b + math.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
            sx, sy = fx + s * vx, fy + s * vy
    vz = g.z_p * (p_sp[2] - p[2]) + v_ff[2]
    vz = _clamp(vz, -g.z_vel_max_up_m_s, g.z_vel_max_dn_m_s)
    return (sx, sy, vz)


_LIMITS: dict[tuple[int, int], tuple[PidGains, VehicleModel, tuple[float, float]]] = {}


def _thrust_limits(g: PidGains, veh: VehicleModel) -> tuple[float, float]:
    """(t_min, t_max) in N, once per (gains, vehicle) pair (both frozen; keyed by identity)."""
    hit = _LIMITS.get((id(g), id(veh)))
    if hit is not None and hit[0] is g and hit[1] is veh:
        return hit[2]
    lims = _thrust_limits_uncached(g, veh)
    if len(_LIMITS) >= 64:
        _LIMITS.clear()
    _LIMITS[(id(g), id(veh))] = (g, veh, lims)
    return lims


def _thrust_limits_uncached(g: PidGains, veh: VehicleModel) -> tuple[float, float]:
    t_min = max(veh.min_thrust_n, g.thr_min * veh.max_thrust_n)
    t_max = min(veh.max_thrust_n, g.thr_max * veh.max_thrust_n)
    if not t_max > t_min:
        raise ConfigError(f"MPC_THR_MIN = {g.thr_min} / MPC_THR_MAX = {g.thr_max} with "
                          f"{veh.source} leave no thrust range ([{t_min:.3f}, {t_max:.3f}] N)")
    return t_min, t_max


def _thrust(ax: float, ay: float, az: float, k: _Derived, m: float, t_min: float,
            t_max: float) -> tuple[float, float, float, float, int, bool]:
    """(T, b_x, b_y, b_z, saturation, tilt_limited): body z from −(a − g e3), tilt-limited."""
    u = G - az  # upward specific thrust needed; ≤ 0 means "fall faster than g"
    h2 = ax * ax + ay * ay
    tilt_limited = False
    if u > 0.0 and h2 <= (u * k.tan_tilt) ** 2:
        n = math.sqrt(h2 + u * u)
        bx, by, bz = -ax / n, -ay / n, u / n
    elif h2 > 1e-12:
        s = k.sin_tilt / math.sqrt(h2)
        bx, by, bz = -ax * s, -ay * s, k.cos_tilt
        tilt_limited = True
    else:
        bx, by, bz = 0.0, 0.0, 1.0
    # Project so the vertical is met first (altitude priority), then clamp the collective.
    t = m * u / bz
    sat = 0
    if t >= t_max:
        t, sat = t_max, 1
    elif t <= t_min:
        t, sat = t_min, -1
    return t, bx, by, bz, sat, tilt_limited


def _bodyz_to_quat(bx: float, by: float, bz: float, yaw: float) -> Quat:
    """Attitude whose body z is b (unit, NED) and whose heading is ``yaw`` (PX4 bodyzToAttitude)."""
    s, c = math.sin(yaw), math.cos(yaw)
    # x_b = y_c × b with y_c = (−sin ψ, cos ψ, 0), the desired body-y direction for ψ.
    xx, xy, xz = c * bz, s * bz, -s * by - c * bx
    if bz < 0.0:  # inverted: keep the nose to the front
        xx, xy, xz = -xx, -xy, -xz
    if abs(bz) < 1e-6:  # thrust horizontal: heading undefined, pick x_b down
        xx, xy, xz = 0.0, 0.0, 1.0
    n = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / n, xy / n, xz / n
    yx, yy, yz = by * xz - bz * xy, bz * xx - bx * xz, bx * xy - by * xx  # y_b = b × x_b
    return _rot_cols_to_quat(xx, xy, xz, yx, yy, yz, bx, by, bz)


def _rot_cols_to_quat(r00: float, r10: float, r20: float, r01: float, r11: float, r21: float,
                      r02: float, r12: float, r22: float) -> Quat:
    """Unit quaternion (w ≥ 0) of the rotation matrix given column by column (Shepperd)."""
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    if q[0] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return q


def _qmul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _euler_to_quat(roll: float, pitch: float, yaw: float) -> Quat:
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _quat_to_euler(q: Quat) -> Vec3:
    w, x, y, z = q
    return (math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
            math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x)))),
            math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _attitude(q: Quat, qd: Quat, yaw_rate_ff: float, k: _Derived, yaw_weight: float) -> Vec3:
    """Body-rate setpoint from the quaternion error, tilt first, then ``yaw_weight`` of the yaw
    (reduced-attitude scheme of PX4's AttitudeControl / Brescianini et al. 2013)."""
    w, x, y, z = q
    dw, dx, dy, dz = qd
    # Body z axes (third columns of R) of the current and desired attitude, in NED.
    ezx, ezy, ezz = 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)
    fzx, fzy, fzz = (2.0 * (dx * dz + dw * dy), 2.0 * (dy * dz - dw * dx),
                     1.0 - 2.0 * (dx * dx + dy * dy))
    # Shortest world-frame rotation taking e_z onto the desired one (half-way quaternion).
    cw = 1.0 + ezx * fzx + ezy * fzy + ezz * fzz
    cx, cy, cz = ezy * fzz - ezz * fzy, ezz * fzx - ezx * fzz, ezx * fzy - ezy * fzx
    n = math.sqrt(cw * cw + cx * cx + cy * cy + cz * cz)
    if n < 1e-6 or abs(cx / n) > 1.0 - 1e-5 or abs(cy / n) > 1.0 - 1e-5:
        qd_red = qd  # thrust directions opposite: the full attitude error already says it all
    else:
        qd_red = _qmul((cw / n, cx / n, cy / n, cz / n), q)
    # Remaining (pure yaw) rotation from the reduced to the full setpoint; keep a share of it.
    rw, rx, ry, rz = qd_red
    mw, _, _, mz = _qmul((rw, -rx, -ry, -rz), qd)
    if mw < 0.0:
        mw, mz = -mw, -mz
    mw, mz = min(mw, 1.0), max(-1.0, min(mz, 1.0))
    qd_mix = _qmul(qd_red, (math.cos(yaw_weight * math.acos(mw)), 0.0, 0.0,
                            math.sin(yaw_weight * math.asin(mz))))
    ew, ex, ey, ez = _qmul((w, -x, -y, -z), qd_mix)
    if ew < 0.0:  # antipodal quaternion: take the short way round
        ex, ey, ez = -ex, -ey, -ez
    kr, kp, ky = k.att_p
    # Yaw-rate feedforward is about NED z: in FRD that is R^T e3, R's third row.
    p = 2.0 * ex * kr + yaw_rate_ff * 2.0 * (x * z - w * y)
    qq = 2.0 * ey * kp + yaw_rate_ff * 2.0 * (y * z + w * x)
    r = 2.0 * ez * ky + yaw_rate_ff * (1.0 - 2.0 * (x * x + y * y))
    lx, ly, lz = k.rate_max
    return (_clamp(p, -lx, lx), _clamp(qq, -ly, ly), _clamp(r, -lz, lz))


def _velocity(st: VelocityLoopState, v_sp: Vec3, v: Vec3, a_ff: Vec3, dt: float, g: PidGains,
              m: float, t_min: float, t_max: float):  # noqa: ANN202 - private tuple bundle
    k = g._k
    vx, vy, vz = v
    ex, ey, ez = v_sp[0] - vx, v_sp[1] - vy, v_sp[2] - vz
    # D on the measured velocity, first-order low-pass (exact-ish discretisation a = dt/(dt+τ)).
    fx, fy, fz = st.vel_dot_ned_m_s2
    prev = st.prev_vel_ned_m_s
    if prev is not None:
        a = dt / (dt + k.tau_vel_d_s)
        fx += a * ((vx - prev[0]) / dt - fx)
        fy += a * ((vy - prev[1]) / dt - fy)
        fz += a * ((vz - prev[2]) / dt - fz)
    ix, iy, iz = st.int_acc_ned_m_s2
    kpxy, kdxy = g.xy_vel_p, g.xy_vel_d
    ax = kpxy * ex + ix - kdxy * fx + a_ff[0]
    ay = kpxy * ey + iy - kdxy * fy + a_ff[1]
    az = g.z_vel_p * ez + iz - g.z_vel_d * fz + a_ff[2]
    thr = _thrust(ax, ay, az, k, m, t_min, t_max)
    t, bx, by, _, sat, _ = thr
    # Anti-windup, vertical: conditional integration — do not integrate further into a
    # saturated collective (in NED, ez < 0 asks for more thrust).
    if (sat == 1 and ez < 0.0) or (sat == -1 and ez > 0.0):
        ez = 0.0
    # Horizontal: tracking anti-windup (PX4): bleed the integrator by what the tilt/thrust
    # limits could not produce, with gain 2/P.
    px, py = -(t / m) * bx, -(t / m) * by
    if px * px + py * py < ax * ax + ay * ay:
        ex -= k.arw_xy * (ax - px)
        ey -= k.arw_xy * (ay - py)
    ix += g.xy_vel_i * ex * dt
    iy += g.xy_vel_i * ey * dt
    iz += g.z_vel_i * ez * dt
    lim = g.xy_vel_i_lim_m_s2
    n2 = ix * ix + iy * iy
    if n2 > lim * lim:
        s = lim / math.sqrt(n2)
        ix, iy = ix * s, iy * s
    lz = g.z_vel_i_lim_m_s2
    iz = _clamp(iz, -lz, lz)
    new = VelocityLoopState((ix, iy, iz), (vx, vy, vz), (fx, fy, fz))
    return new, (ax, ay, az), thr


def _rate(st: RateLoopState, sp: Vec3, w: Vec3, dt: float, g: PidGains, veh: VehicleModel,
          sat: tuple[int, int, int]) -> tuple[RateLoopState, Vec3, Vec3]:
    wx, wy, wz = w
    ex, ey, ez = sp[0] - wx, sp[1] - wy, sp[2] - wz
    fx, fy, fz = st.omega_dot_frd_rad_s2
    prev = st.prev_omega_frd_rad_s
    if prev is not None:
        a = dt / (dt + g._k.tau_rate_d_s)
        fx += a * ((wx - prev[0]) / dt - fx)
        fy += a * ((wy - prev[1]) / dt - fy)
        fz += a * ((wz - prev[2]) / dt - fz)
    ix, iy, iz = st.int_acc_frd_rad_s2
    alx = g.roll_rate_p * ex + ix - g.roll_rate_d * fx
    aly = g.pitch_rate_p * ey + iy - g.pitch_rate_d * fy
    alz = g.yaw_rate_p * ez + iz - g.yaw_rate_d * fz
    ix = _rate_integrate(ix, ex, g.roll_rate_i, g.roll_int_lim, sat[0], dt)
    iy = _rate_integrate(iy, ey, g.pitch_rate_i, g.pitch_int_lim, sat[1], dt)
    iz = _rate_integrate(iz, ez, g.yaw_rate_i, g.yaw_int_lim, sat[2], dt)
    jx, jy, jz = veh.jx, veh.jy, veh.jz
    tx, ty, tz = jx * alx, jy * aly, jz * alz
    if g.gyro_comp:
        # J ω̇ = τ − ω × Jω: cancel the gyroscopic term.
        tx += wy * jz * wz - wz * jy * wy
        ty += wz * jx * wx - wx * jz * wz
        tz += wx * jy * wy - wy * jx * wx
    new = RateLoopState((ix, iy, iz), (wx, wy, wz), (fx, fy, fz))
    return new, (alx, aly, alz), (tx, ty, tz)


def _clamp(x: float, lo: float, hi: float) -> float:
    """min(max(x, lo), hi) for lo ≤ hi, without the two builtin calls (NaN passes through)."""
    return lo if x < lo else (hi if x > hi else x)


def _rate_integrate(i: float, e: float, ki: float, lim: float, sat: int, dt: float) -> float:
    if (sat > 0 and e > 0.0) or (sat < 0 and e < 0.0):
        return i  # the allocator is already saturated this way: do not wind up
    r = e / _I_FADE_RAD_S
    f = 1.0 - r * r
    if f > 0.0:
        i += f * ki * e * dt
    return _clamp(i, -lim, lim)


# ---------------------------------------------------------------------------------------------
# Input conversion and checks
# ---------------------------------------------------------------------------------------------


def _v3(a: object, name: str) -> Vec3:
    """(3,) array-like → 3 floats, finite, else ValueError naming ``name``."""
    try:
        x, y, z = a.tolist() if isinstance(a, np.ndarray) else a  # type: ignore[union-attr]
        x, y, z = float(x), float(y), float(z)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected 3 numbers, got {a!r}") from None
    if not math.isfinite(x + y + z):
        raise ValueError(f"{name}: non-finite value in {a!r}")
    return x, y, z


def _quat(a: object, name: str) -> Quat:
    try:
        w, x, y, z = a.tolist() if isinstance(a, np.ndarray) else a  # type: ignore[union-attr]
        w, x, y, z = float(w), float(x), float(y), float(z)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected 4 numbers (w, x, y, z), got {a!r}") from None
    n2 = w * w + x * x + y * y + z * z
    if not math.isfinite(n2) or n2 < 1e-12:
        raise ValueError(f"{name}: not a usable quaternion: {a!r}")
    n = math.sqrt(n2)
    return w / n, x / n, y / n, z / n


def _scalar(v: object, name: str) -> float:
    try:
        f = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name}: non-finite value {v!r}")
    return f


def _dt(dt_s: object) -> float:
    dt = _scalar(dt_s, "dt_s")
    if dt <= 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    return dt


def _sat3(s: object) -> tuple[int, int, int]:
    if s is None:
        return NO_SATURATION
    a, b, c = s  # type: ignore[misc]
    return (int(np.sign(a)), int(np.sign(b)), int(np.sign(c)))


def _arr(t: tuple[float, ...]) -> np.ndarray:
    return np.array(t)


# ---------------------------------------------------------------------------------------------
# Public loops
# ---------------------------------------------------------------------------------------------


def position_step(pos_sp_ned_m: np.ndarray, pos_ned_m: np.ndarray, vel_ff_ned_m_s: np.ndarray,
                  gains: PidGains) -> np.ndarray:
    """Loop 1 (stateless): ``v_sp = K_p (p_sp − p) + v_ff`` (3,) m/s, NED.

    Horizontal norm limited to MPC_XY_VEL_MAX with the feedforward kept first; vertical
    limited to [−MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN] (NED: negative is up).
    """
    return _arr(_position(_v3(pos_ned_m, "pos_ned_m"), _v3(pos_sp_ned_m, "pos_sp_ned_m"),
                          _v3(vel_ff_ned_m_s, "vel_ff_ned_m_s"), gains))


def velocity_step(
    state: VelocityLoopState,
    vel_sp_ned_m_s: np.ndarray,
    vel_ned_m_s: np.ndarray,
    acc_ff_ned_m_s2: np.ndarray,
    dt_s: float,
    gains: PidGains,
    vehicle: VehicleModel,
) -> tuple[VelocityLoopState, np.ndarray]:
    """Loop 2: PID on velocity → acceleration setpoint (3,) m/s², NED, before thrust limits.

    ``a_sp = P e + I − D v̇_f + a_ff`` with e = v_sp − v and v̇_f the measured velocity's
    derivative low-passed at MPC_VELD_LP. The integrator does not grow into a saturated
    collective (vertical) and is bled by what the tilt/thrust limits cut (horizontal), using
    the same limits as :func:`acceleration_to_thrust` (so it needs the vehicle).
    """
    t_min, t_max = _thrust_limits(gains, vehicle)
    new, acc, _ = _velocity(state, _v3(vel_sp_ned_m_s, "vel_sp_ned_m_s"),
                            _v3(vel_ned_m_s, "vel_ned_m_s"),
                            _v3(acc_ff_ned_m_s2, "acc_ff_ned_m_s2"), _dt(dt_s), gains,
                            vehicle.mass_kg, t_min, t_max)
    return new, _arr(acc)


def acceleration_to_thrust(acc_sp_ned_m_s2: np.ndarray, yaw_sp_rad: float, gains: PidGains,
                           vehicle: VehicleModel) -> ThrustSetpoint:
    """Loop 3 (stateless): acceleration setpoint (m/s², NED) and heading → thrust and attitude.

    Body z along −(a_sp − g e3), tilted at most MPC_TILT_MAX (the horizontal part gives way);
    collective ``T = m (g − a_z) / b_z`` so the vertical is met first, clamped to
    [max(min_thrust_n, MPC_THR_MIN·T_max), MPC_THR_MAX·T_max]. Unlimited, T = m |a_sp − g e3|.
    """
    ax, ay, az = _v3(acc_sp_ned_m_s2, "acc_sp_ned_m_s2")
    yaw = _scalar(yaw_sp_rad, "yaw_sp_rad")
    t_min, t_max = _thrust_limits(gains, vehicle)
    m = vehicle.mass_kg
    t, bx, by, bz, sat, tl = _thrust(ax, ay, az, gains._k, m, t_min, t_max)
    q = _bodyz_to_quat(bx, by, bz, yaw)
    return ThrustSetpoint(t, _arr(q), _arr((bx, by, bz)),
                          _arr((-t / m * bx, -t / m * by, G - t / m * bz)), sat, tl)


def attitude_step(q_wxyz: np.ndarray, q_sp_wxyz: np.ndarray, gains: PidGains,
                  yaw_rate_ff_rad_s: float = 0.0) -> np.ndarray:
    """Loop 4 (stateless): body-rate setpoint (3,) rad/s, FRD, from the quaternion error.

    Small errors give ``ω_sp = [MC_ROLL_P e_roll, MC_PITCH_P e_pitch, MC_YAW_P e_yaw]``
    (e = 2 sin(angle/2) × axis). The tilt is corrected first; only MC_YAW_WEIGHT of a yaw
    error is blended in. ``yaw_rate_ff_rad_s`` is about NED z. Each axis clipped to MC_*RATE_MAX.
    """
    return _arr(_attitude(_quat(q_wxyz, "q_wxyz"), _quat(q_sp_wxyz, "q_sp_wxyz"),
                          _scalar(yaw_rate_ff_rad_s, "yaw_rate_ff_rad_s"), gains._k,
                          gains.yaw_weight))


def rate_step(
    state: RateLoopState,
    rate_sp_frd_rad_s: np.ndarray,
    omega_frd_rad_s: np.ndarray,
    dt_s: float,
    gains: PidGains,
    vehicle: VehicleModel,
    torque_saturation: tuple[int, int, int] | None = None,
) -> tuple[RateLoopState, RateLoopOutput]:
    """Loop 5: PID on body rates → angular acceleration α (rad/s²) → torque J α (N·m), FRD.

    ``α = P e + I − D ω̇_f``, D on the measured rates low-passed at IMU_DGYRO_CUTOFF. The
    integrator fades for |e| → 400°/s, is clamped to MC_*_INT_LIM, and freezes in the direction
    given by ``torque_saturation`` (sign per axis, from the allocator). MC_GYRO_COMP = 1 adds ω×Jω.
    """
    new, al, tq = _rate(state, _v3(rate_sp_frd_rad_s, "rate_sp_frd_rad_s"),
                        _v3(omega_frd_rad_s, "omega_frd_rad_s"), _dt(dt_s), gains, vehicle,
                        _sat3(torque_saturation))
    return new, RateLoopOutput(_arr(al), _arr(tq))


def attitude_rate_step(
    state: RateLoopState,
    q_wxyz: np.ndarray,
    omega_frd_rad_s: np.ndarray,
    q_sp_wxyz: np.ndarray,
    thrust_sp_n: float,
    dt_s: float,
    gains: PidGains,
    vehicle: VehicleModel,
    yaw_rate_ff_rad_s: float = 0.0,
    torque_saturation: tuple[int, int, int] | None = None,
) -> tuple[RateLoopState, InnerLoopOutput]:
    """Loops 4 + 5 from an attitude and thrust setpoint (offboard SET_ATTITUDE_TARGET).

    The thrust setpoint (N) is passed through, clipped to the vehicle's [min, max]."""
    rate_sp = _attitude(_quat(q_wxyz, "q_wxyz"), _quat(q_sp_wxyz, "q_sp_wxyz"),
                        _scalar(yaw_rate_ff_rad_s, "yaw_rate_ff_rad_s"), gains._k,
                        gains.yaw_weight)
    t = _scalar(thrust_sp_n, "thrust_sp_n")
    t = min(max(t, vehicle.min_thrust_n), vehicle.max_thrust_n)
    new, al, tq = _rate(state, rate_sp, _v3(omega_frd_rad_s, "omega_frd_rad_s"), _dt(dt_s),
                        gains, vehicle, _sat3(torque_saturation))
    return new, InnerLoopOutput(t, _arr(tq), _arr(rate_sp), _arr(al))


def pid_cascade_step(
    state: PidState,
    est: StateEstimate,
    ref: TrajectoryPoint,
    dt_s: float,
    gains: PidGains,
    vehicle: VehicleModel,
) -> tuple[PidState, PidOutput]:
    """All five loops: estimate + reference → thrust (N) and torque (N·m, FRD).

    Uses the reference's position, velocity (ff), acceleration (ff), yaw and yaw rate (ff);
    jerk and yaw acceleration are only checked. Raises ValueError on any non-finite field.
    """
    p = _v3(est.pos_ned_m, "est.pos_ned_m")
    v = _v3(est.vel_ned_m_s, "est.vel_ned_m_s")
    roll, pitch, yaw = _v3(est.euler_rad, "est.euler_rad")
    w = _v3(est.omega_frd_rad_s, "est.omega_frd_rad_s")
    p_sp = _v3(ref.pos_ned_m, "ref.pos_ned_m")
    v_ff = _v3(ref.vel_ned_m_s, "ref.vel_ned_m_s")
    a_ff = _v3(ref.acc_ned_m_s2, "ref.acc_ned_m_s2")
    _v3(ref.jerk_ned_m_s3, "ref.jerk_ned_m_s3")
    yaw_sp = _scalar(ref.yaw_rad, "ref.yaw_rad")
    yaw_rate_ff = _scalar(ref.yaw_rate_rad_s, "ref.yaw_rate_rad_s")
    _scalar(ref.yaw_acc_rad_s2, "ref.yaw_acc_rad_s2")
    _scalar(est.time_s, "est.time_s")
    dt = _dt(dt_s)

    k = gains._k
    m = vehicle.mass_kg
    t_min, t_max = _thrust_limits(gains, vehicle)
    v_sp = _position(p, p_sp, v_ff, gains)
    vel_state, acc_sp, (t, bx, by, bz, sat, _) = _velocity(
        state.vel, v_sp, v, a_ff, dt, gains, m, t_min, t_max)
    q_sp = _bodyz_to_quat(bx, by, bz, yaw_sp)
    q = _euler_to_quat(roll, pitch, yaw)
    rate_sp = _attitude(q, q_sp, yaw_rate_ff, k, gains.yaw_weight)
    rate_state, alpha, torque = _rate(state.rate, rate_sp, w, dt, gains, vehicle,
                                      state.torque_saturation)
    array = np.array
    out = PidOutput(t, array(torque), array(_quat_to_euler(q_sp)), array(q_sp), array(rate_sp),
                    array(acc_sp), array(v_sp), array(alpha), sat)
    return PidState(vel_state, rate_state, state.torque_saturation), out


# ---------------------------------------------------------------------------------------------
# Controller wrapper (companion.control.base.Controller protocol)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PidController:
    """The cascade plus allocation, as the companion's ``pid`` controller.

    ``allocator`` needs ``allocate(thrust_n, torque_frd_nm)`` returning an object with
    ``omega_rad_s`` and ``achieved`` (a WrenchCommand), as companion.control.allocation's.
    The per-axis sign of (requested − achieved) torque is fed back as the rate integrators'
    saturation status. The PID has no disturbance observer: ``d_p_hat``/``d_eta_hat`` are zero
    (its integrators, which absorb constant disturbances, are in the state).
    """

    gains: PidGains
    vehicle: VehicleModel
    allocator: object
    name: str = "pid"
    sat_tol_nm: float = 1e-6

    def init(self, est: StateEstimate) -> PidState:
        """Fresh state (integrators zero; D terms start at zero on the first step)."""
        return PidState()

    def step(self, state: PidState, est: StateEstimate, ref: TrajectoryPoint,
             dt_s: float) -> tuple[PidState, ControlOutput]:
        new, out = pid_cascade_step(state, est, ref, dt_s, self.gains, self.vehicle)
        alloc = self.allocator.allocate(out.thrust_n, out.torque_frd_nm)  # type: ignore[attr-defined]
        rx, ry, rz = out.torque_frd_nm.tolist()
        ax, ay, az = np.asarray(alloc.achieved.torque_frd_nm).tolist()
        tol = self.sat_tol_nm
        sat = (1 if rx - ax > tol else (-1 if ax - rx > tol else 0),
               1 if ry - ay > tol else (-1 if ay - ry > tol else 0),
               1 if rz - az > tol else (-1 if az - rz > tol else 0))
        return PidState(new.vel, new.rate, sat), ControlOutput(
            ActuatorCommand(alloc.omega_rad_s, alloc.achieved),
            WrenchCommand(out.thrust_n, out.torque_frd_nm),
            out.euler_sp_rad,
            np.zeros(3),
            np.zeros(3),
        )
