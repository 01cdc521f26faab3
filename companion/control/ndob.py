"""The paper's NDOB cascade (§2.1–2.3, Step 4) as pure step functions.

Units as NOTES.md settles them: the position observer estimates a *specific force* d_p (m/s²)
in ``v̇ = g e3 − u/m + d_p``; the attitude observer estimates an *angular acceleration* d_η
(rad/s²) in ``ω̇ = J⁻¹τ + d_η``. Both observers are discretised exactly for a zero-order-held
input (``z⁺ = a z + (1 − a) b``, ``a = e^{−k dt}``), so they are stable for any gain and step.

Position loop (paper §2.1), with z1 = p − p_d, z2 = v − ṗ_d + k1 z1::

    u = m [ z1 + k2 z2 + g e3 + d̂_p − p̈_d + k1 (v − ṗ_d) ]   ⇒  ż1 = −k1 z1 + z2,
                                                               ż2 = −z1 − k2 z2 + d̃_p

Attitude loop (§2.2) on the command-filtered setpoint η_c (η̇_c, η̈_c from the filter)::

    τ = J [ −ζ1 − k4 ζ2 + η̈_c − k3 (ω − η̇_c) − d̂_η ],   ζ1 = η − η_c, ζ2 = ω − η̇_c + k3 ζ1

The observers are fed what the actuators really produce (``NDOB_OBS_FEED = 1``): the thrust
and torque of the allocated, clipped rotor speeds after the companion's motor-lag model, the
thrust vector pointed along the *measured* body z axis. ``0`` feeds the commanded u and τ
(the paper's reading), kept for comparison (see docs/theory.md).

:meth:`NdobController.step` runs the whole cascade in one compiled call
(companion/control/ndob_jit.py) unless ``compiled=False``; the Python functions here are the
reference it is tested against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from companion.control import ndob_jit as _nj
from companion.control.allocation import Allocator, MotorModel, UnlimitedAllocator
from companion.control.base import ControlOutput, require_finite
from companion.control.vehicle import VehicleModel
from companion.frozen import builder
from companion.geometry import GRAVITY_M_S2
from companion.params import ParamGroup, param
from companion.types import (
    ActuatorCommand,
    StateEstimate,
    TrajectoryPoint,
    WrenchCommand,
    build_actuator_command,
    build_wrench,
)


@dataclass(frozen=True)
class NdobGains(ParamGroup):
    """Gains and limits of the NDOB cascade (all diagonal gains are scalar × I₃)."""

    k1: float = param("NDOB_K1", 4.0, 0.1, 50.0, "1/s", "position error gain K1")
    k2: float = param("NDOB_K2", 4.0, 0.1, 50.0, "1/s", "position virtual-velocity gain K2")
    kp: float = param("NDOB_KP", 20.0, 0.1, 200.0, "1/s", "position observer gain K_p")
    k3: float = param("NDOB_K3", 16.0, 0.1, 200.0, "1/s", "attitude error gain K3")
    k4: float = param("NDOB_K4", 16.0, 0.1, 200.0, "1/s", "attitude virtual-rate gain K4")
    keta: float = param("NDOB_KETA", 40.0, 0.1, 500.0, "1/s", "attitude observer gain K_eta")
    cf_wn: float = param("NDOB_CF_WN", 50.0, 1.0, 500.0, "rad/s",
                         "attitude command filter natural frequency")
    cf_zeta: float = param("NDOB_CF_ZETA", 1.0, 0.3, 2.0, "", "attitude command filter damping")
    tilt_max_deg: float = param("NDOB_TILT_MAX", 45.0, 5.0, 80.0, "deg", "maximum tilt of u")
    obs_feed: int = param("NDOB_OBS_FEED", 1, 0, 2, "",
                          "observer inputs: 0 commanded u, τ; 1 realised u, τ; "
                          "2 commanded u, realised τ", is_int=True)
    dp_max: float = param("NDOB_DP_MAX", 20.0, 0.0, 100.0, "m/s^2",
                          "clamp on |d_p estimate| per axis")
    deta_max: float = param("NDOB_DETA_MAX", 200.0, 0.0, 2000.0, "rad/s^2",
                            "clamp on |d_eta estimate| per axis")


def _observer_coeffs(k: float, dt_s: float) -> tuple[float, float, float]:
    """For ż = −k z + β(t) with β linear over [0, h]: z(h) = a z0 + c0 β0 + c1 (β1 − β0)."""
    a = math.exp(-k * dt_s)
    c0 = (1.0 - a) / k
    c1 = (dt_s - c0) / (k * dt_s)
    return a, c0, c1


# Hot paths work on Python floats: numpy's per-call overhead (~0.3–2 µs) dominates on
# 3-vectors. Arrays are converted once at the boundary (ndarray.tolist) and built once at the
# end; the per-(gains, vehicle, dt) constants are computed once and cached.
_PI = math.pi
_TWO_PI = 2.0 * math.pi


def _f3(v: np.ndarray) -> list[float]:
    """A (3,) array (or sequence) as three Python numbers."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    return [float(v[0]), float(v[1]), float(v[2])]


def _clip(x: float, lim: float) -> float:
    """np.clip(x, −lim, lim) for one float (NaN passes through)."""
    return -lim if x < -lim else (lim if x > lim else x)


_CONSTS: dict[tuple, tuple] = {}


def _cached(key: tuple, owners: tuple, build):  # noqa: ANN001, ANN202 - private helper
    """``build()`` once per key; keys hold ids, so the owners' identity is checked too."""
    hit = _CONSTS.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], owners, strict=True)):
        return hit[1]
    if len(_CONSTS) >= 64:
        _CONSTS.clear()
    k = build()
    _CONSTS[key] = (owners, k)
    return k


# ---------------------------------------------------------------- position loop (§2.1)

@dataclass(frozen=True, slots=True)
class PositionLoopState:
    z_p: np.ndarray  # (3,) observer internal state, m/s²
    vel_prev_ned_m_s: np.ndarray  # (3,) velocity at the previous step
    u_prev_ned_n: np.ndarray  # (3,) thrust vector f·R e3 applied over the last interval


@dataclass(frozen=True, slots=True)
class PositionLoopOutput:
    u_ned_n: np.ndarray  # (3,) thrust vector f·R(η_d) e3 after tilt/thrust limits
    thrust_n: float  # f = |u|
    euler_d_rad: np.ndarray  # (3,) [φ_d, θ_d, ψ_d]
    d_p_hat_m_s2: np.ndarray  # (3,)
    z1_m: np.ndarray  # (3,)
    z2_m_s: np.ndarray  # (3,)


def position_init(gains: NdobGains, est: StateEstimate, vehicle: VehicleModel) -> PositionLoopState:
    """Observer started at d̂_p = 0 and u = m g e3 (hover)."""
    v = np.array(est.vel_ned_m_s, dtype=float)
    return PositionLoopState(
        z_p=-gains.kp * v,
        vel_prev_ned_m_s=v,
        u_prev_ned_n=np.array([0.0, 0.0, vehicle.mass_kg * GRAVITY_M_S2]),
    )


def limit_thrust_vector(
    u: np.ndarray, tilt_max_rad: float, f_min: float, f_max: float
) -> np.ndarray:
    """Keep u within ``tilt_max`` of +z (NED down = thrust up) and its norm in [f_min, f_max].

    The vertical part has priority: u_z ≥ f_min·cos(tilt) (handles u_z ≤ 0, where the
    paper's arctan breaks), the horizontal part is shortened to fit the tilt cone, then the
    whole vector to f_max.
    """
    ux, uy, uz = float(u[0]), float(u[1]), float(u[2])
    uz = max(uz, f_min * math.cos(tilt_max_rad))
    h = math.hypot(ux, uy)
    h_max = uz * math.tan(tilt_max_rad)
    if h > h_max:
        ux, uy = ux * h_max / h, uy * h_max / h
    n = math.sqrt(ux * ux + uy * uy + uz * uz)
    if n > f_max:
        s = f_max / n
        ux, uy, uz = ux * s, uy * s, uz * s
    return np.array([ux, uy, uz])


def thrust_vector_to_attitude(u: np.ndarray, yaw_rad: float) -> tuple[float, np.ndarray]:
    """The paper's Step 2: f = |u| and [φ_d, θ_d, ψ_d] aligning R(η_d) e3 with u (u_z > 0)."""
    ux, uy, uz = _f3(u)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    theta = math.atan2(ux * c + uy * s, uz)
    phi = math.atan2(math.cos(theta) * (ux * s - uy * c), uz)
    return math.sqrt(ux * ux + uy * uy + uz * uz), np.array((phi, theta, float(yaw_rad)))


def _pos_consts(gains: NdobGains, vehicle: VehicleModel, dt_s: float) -> tuple:
    def build() -> tuple:
        m, kp = vehicle.mass_kg, gains.kp
        a, c0, c1 = _observer_coeffs(kp, dt_s)
        tilt = math.radians(gains.tilt_max_deg)
        return (m, kp, gains.k1, gains.k2, a, c0, c1 * kp * kp, kp * GRAVITY_M_S2,
                m * GRAVITY_M_S2, gains.dp_max, vehicle.min_thrust_n * math.cos(tilt),
                math.tan(tilt), vehicle.max_thrust_n)

    return _cached((id(gains), id(vehicle), dt_s), (gains, vehicle), build)


def _position_kernel(zp: list, vp: list, ua: list, v: list, p: list, rp: list, rv: list,
                     ra: list, yaw: float, k: tuple) -> tuple:
    """position_step on floats: (z_p, d̂_p, u_lim, f, φ_d, θ_d, z1, z2), vectors as tuples."""
    m, kp, k1, k2, a, c0, ckk, kpg, mg, dp, uz_min, tan_t, f_max = k
    vx, vy, vz = v
    wx, wy, wz = vp
    # Exact step of ż = −kp z + β(t), β = −kp (kp v + g e3 − u/m), for u held (ZOH, as the
    # actuators hold it) and v linear over the interval (exact for constant disturbances).
    zx = a * zp[0] + c0 * (-kp * (kp * wx - ua[0] / m)) - ckk * (vx - wx)
    zy = a * zp[1] + c0 * (-kp * (kp * wy - ua[1] / m)) - ckk * (vy - wy)
    zz = a * zp[2] + c0 * (-kp * (kp * wz - ua[2] / m) - kpg) - ckk * (vz - wz)
    dx, dy, dz = zx + kp * vx, zy + kp * vy, zz + kp * vz
    if dp > 0.0:  # clamp (as np.clip), keeping the observer consistent with it
        cx, cy, cz = _clip(dx, dp), _clip(dy, dp), _clip(dz, dp)
        zx, zy, zz = zx + (cx - dx), zy + (cy - dy), zz + (cz - dz)
        dx, dy, dz = cx, cy, cz
    z1x, z1y, z1z = p[0] - rp[0], p[1] - rp[1], p[2] - rp[2]
    ex, ey, ez = vx - rv[0], vy - rv[1], vz - rv[2]
    z2x, z2y, z2z = ex + k1 * z1x, ey + k1 * z1y, ez + k1 * z1z
    ux = m * (z1x + k2 * z2x + dx - ra[0] + k1 * ex)
    uy = m * (z1y + k2 * z2y + dy - ra[1] + k1 * ey)
    uz = m * (z1z + k2 * z2z + dz - ra[2] + k1 * ez) + mg
    # limit_thrust_vector, inlined
    if uz < uz_min:
        uz = uz_min
    h = math.hypot(ux, uy)
    h_max = uz * tan_t
    if h > h_max:
        ux, uy = ux * h_max / h, uy * h_max / h
    n = math.sqrt(ux * ux + uy * uy + uz * uz)
    if n > f_max:
        s = f_max / n
        ux, uy, uz = ux * s, uy * s, uz * s
    # thrust_vector_to_attitude, inlined
    c, s = math.cos(yaw), math.sin(yaw)
    theta = math.atan2(ux * c + uy * s, uz)
    phi = math.atan2(math.cos(theta) * (ux * s - uy * c), uz)
    f = math.sqrt(ux * ux + uy * uy + uz * uz)
    return ((zx, zy, zz), (dx, dy, dz), (ux, uy, uz), f, phi, theta,
            (z1x, z1y, z1z), (z2x, z2y, z2z))


def position_step(
    state: PositionLoopState,
    est: StateEstimate,
    ref: TrajectoryPoint,
    u_applied_ned_n: np.ndarray,
    dt_s: float,
    gains: NdobGains,
    vehicle: VehicleModel,
) -> tuple[PositionLoopState, PositionLoopOutput]:
    """Update the position NDO with the thrust vector that acted since the last step
    (``u_applied_ned_n``, N), then compute the virtual control u and η_d."""
    v = _f3(est.vel_ned_m_s)
    yaw = float(ref.yaw_rad)
    zp, d, u, f, phi, theta, z1, z2 = _position_kernel(
        _f3(state.z_p), _f3(state.vel_prev_ned_m_s), _f3(u_applied_ned_n), v,
        _f3(est.pos_ned_m), _f3(ref.pos_ned_m), _f3(ref.vel_ned_m_s), _f3(ref.acc_ned_m_s2),
        yaw, _pos_consts(gains, vehicle, dt_s),
    )
    u_lim = np.array(u)
    new_state = PositionLoopState(np.array(zp), np.array(v, dtype=float), u_lim)
    return new_state, PositionLoopOutput(u_lim, f, np.array((phi, theta, yaw)), np.array(d),
                                         np.array(z1), np.array(z2))


# ---------------------------------------------------------------- attitude loop (§2.2)

@dataclass(frozen=True, slots=True)
class AttitudeLoopState:
    z_eta: np.ndarray  # (3,) observer internal state, rad/s²
    omega_prev_frd_rad_s: np.ndarray  # (3,)
    cf_x: np.ndarray  # (3, 3) command filter: rows η_c, η̇_c, last input


@dataclass(frozen=True, slots=True)
class AttitudeLoopOutput:
    torque_frd_nm: np.ndarray  # (3,)
    euler_c_rad: np.ndarray  # (3,) filtered setpoint η_c
    euler_rate_c_rad_s: np.ndarray  # (3,) η̇_c
    euler_acc_c_rad_s2: np.ndarray  # (3,) η̈_c
    d_eta_hat_rad_s2: np.ndarray  # (3,)
    zeta1_rad: np.ndarray  # (3,)


@dataclass(frozen=True)
class CommandFilter:
    """Critically damped (by default) second-order filter giving η_c, η̇_c, η̈_c from η_d.

    ``η̈_c = ωn² (η_d − η_c) − 2 ζ ωn η̇_c``, discretised exactly for an input that is linear
    between samples (first-order hold, via the matrix exponential of the system augmented
    with the input and its slope): a ramp is followed with η̇_c exact and η̈_c = 0, where a
    zero-order hold would leave a sawtooth bias in η̈_c. Yaw is filtered on the wrapped
    difference so that a ±π crossing does not whip it round. State (3, 3): rows η_c, η̇_c,
    and the previous input.
    """

    wn_rad_s: float
    zeta: float
    dt_s: float

    def __post_init__(self) -> None:
        wn, z, h = self.wn_rad_s, self.zeta, self.dt_s
        a = np.zeros((4, 4))
        a[0, 1] = 1.0
        a[1, 0], a[1, 1], a[1, 2] = -wn * wn, -2.0 * z * wn, wn * wn
        a[2, 3] = 1.0  # input u̇ = r, ṙ = 0 over the interval
        phi = expm(a * h)
        object.__setattr__(self, "_phi_x", phi[:2, :2].copy())
        object.__setattr__(self, "_phi_u", phi[:2, 2].copy())
        object.__setattr__(self, "_phi_r", phi[:2, 3].copy() / h)  # per unit input change
        (x00, x01), (x10, x11) = self._phi_x.tolist()
        (u0, u1), (r0, r1) = self._phi_u.tolist(), self._phi_r.tolist()
        object.__setattr__(self, "_fk", (x00, x01, x10, x11, u0, u1, r0, r1, wn * wn,
                                         2.0 * z * wn))

    @staticmethod
    def initial(eta_rad: np.ndarray) -> np.ndarray:
        """Filter state at rest at ``eta_rad``."""
        x = np.zeros((3, 3))
        x[0] = eta_rad
        x[2] = eta_rad
        return x

    def step(self, x: np.ndarray, eta_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance the (3,3) state one dt to input η_d (3,); returns (new state, η̈_c (3,))."""
        ed = _f3(eta_d)
        eta_c, rate_c, acc = _filter_kernel(np.asarray(x, dtype=float).tolist(), ed, self._fk)
        return np.array((eta_c, rate_c, ed), dtype=float), np.array(acc)


def _filter_kernel(x: list, eta_d: list, fk: tuple) -> tuple[tuple, tuple, tuple]:
    """CommandFilter.step on floats: x the state rows, returns (η_c, η̇_c, η̈_c) tuples."""
    (ex, ey, ez), (rx, ry, rz), (px, py, pz) = x
    dx, dy, dz = eta_d
    x00, x01, x10, x11, pu0, pu1, pr0, pr1, wn2, zw2 = fk
    pi, two_pi = _PI, _TWO_PI
    # continuous-angle inputs near η_c: previous (u0) and new (u1)
    ux, uy, uz = (ex + (pi - (pi - (px - ex)) % two_pi), ey + (pi - (pi - (py - ey)) % two_pi),
                  ez + (pi - (pi - (pz - ez)) % two_pi))
    vx, vy, vz = (ex + (pi - (pi - (dx - ex)) % two_pi), ey + (pi - (pi - (dy - ey)) % two_pi),
                  ez + (pi - (pi - (dz - ez)) % two_pi))
    # [η_c, η̇_c]⁺ = Φx [η_c, η̇_c] + Φu u0 + Φr (u1 − u0)
    ax = x00 * ex + x01 * rx + pu0 * ux + pr0 * (vx - ux)
    ay = x00 * ey + x01 * ry + pu0 * uy + pr0 * (vy - uy)
    az = x00 * ez + x01 * rz + pu0 * uz + pr0 * (vz - uz)
    bx = x10 * ex + x11 * rx + pu1 * ux + pr1 * (vx - ux)
    by = x10 * ey + x11 * ry + pu1 * uy + pr1 * (vy - uy)
    bz = x10 * ez + x11 * rz + pu1 * uz + pr1 * (vz - uz)
    return ((pi - (pi - ax) % two_pi, pi - (pi - ay) % two_pi, pi - (pi - az) % two_pi),
            (bx, by, bz),
            (wn2 * (vx - ax) - zw2 * bx, wn2 * (vy - ay) - zw2 * by, wn2 * (vz - az) - zw2 * bz))


def attitude_init(
    gains: NdobGains, est: StateEstimate, euler_d_rad: np.ndarray
) -> AttitudeLoopState:
    w = np.array(est.omega_frd_rad_s, dtype=float)
    return AttitudeLoopState(z_eta=-gains.keta * w, omega_prev_frd_rad_s=w,
                             cf_x=CommandFilter.initial(euler_d_rad))


def _att_consts(gains: NdobGains, vehicle: VehicleModel, dt_s: float) -> tuple:
    def build() -> tuple:
        ke = gains.keta
        a, c0, c1 = _observer_coeffs(ke, dt_s)
        return (vehicle.jx, vehicle.jy, vehicle.jz, ke, gains.k3, gains.k4, a, c0,
                c1 * ke * ke, gains.deta_max)

    return _cached((id(gains), id(vehicle), dt_s, "att"), (gains, vehicle), build)


def _attitude_kernel(ze: list, wp: list, ta: list, w: list, eta: list, cf_x: list,
                     eta_d: list, k: tuple, fk: tuple) -> tuple:
    """attitude_step on floats: (z_η, d̂_η, η_c, η̇_c, η̈_c, τ, ζ1)."""
    jx, jy, jz, ke, k3, k4, a, c0, ckk, de = k
    wx, wy, wz = w
    qx, qy, qz = wp
    zx = a * ze[0] + c0 * (-ke * (ke * qx + ta[0] / jx)) - ckk * (wx - qx)
    zy = a * ze[1] + c0 * (-ke * (ke * qy + ta[1] / jy)) - ckk * (wy - qy)
    zz = a * ze[2] + c0 * (-ke * (ke * qz + ta[2] / jz)) - ckk * (wz - qz)
    dx, dy, dz = zx + ke * wx, zy + ke * wy, zz + ke * wz
    if de > 0.0:
        cx, cy, cz = _clip(dx, de), _clip(dy, de), _clip(dz, de)
        zx, zy, zz = zx + (cx - dx), zy + (cy - dy), zz + (cz - dz)
        dx, dy, dz = cx, cy, cz
    eta_c, rate_c, acc = _filter_kernel(cf_x, eta_d, fk)
    pi, two_pi = _PI, _TWO_PI
    e1x = pi - (pi - (eta[0] - eta_c[0])) % two_pi
    e1y = pi - (pi - (eta[1] - eta_c[1])) % two_pi
    e1z = pi - (pi - (eta[2] - eta_c[2])) % two_pi
    ewx, ewy, ewz = wx - rate_c[0], wy - rate_c[1], wz - rate_c[2]
    tx = jx * (-e1x - k4 * (ewx + k3 * e1x) + acc[0] - k3 * ewx - dx)
    ty = jy * (-e1y - k4 * (ewy + k3 * e1y) + acc[1] - k3 * ewy - dy)
    tz = jz * (-e1z - k4 * (ewz + k3 * e1z) + acc[2] - k3 * ewz - dz)
    return (zx, zy, zz), (dx, dy, dz), eta_c, rate_c, acc, (tx, ty, tz), (e1x, e1y, e1z)


def attitude_step(
    state: AttitudeLoopState,
    est: StateEstimate,
    euler_d_rad: np.ndarray,
    torque_applied_frd_nm: np.ndarray,
    dt_s: float,
    gains: NdobGains,
    vehicle: VehicleModel,
    cmd_filter: CommandFilter,
) -> tuple[AttitudeLoopState, AttitudeLoopOutput]:
    """Update the attitude NDO with the torque that acted since the last step, filter η_d,
    and compute the torque law."""
    w = _f3(est.omega_frd_rad_s)
    ed = _f3(euler_d_rad)
    ze, d, eta_c, rate_c, acc, tau, z1 = _attitude_kernel(
        _f3(state.z_eta), _f3(state.omega_prev_frd_rad_s), _f3(torque_applied_frd_nm), w,
        _f3(est.euler_rad), state.cf_x.tolist(), ed, _att_consts(gains, vehicle, dt_s),
        cmd_filter._fk,
    )
    new_state = AttitudeLoopState(np.array(ze), np.array(w, dtype=float),
                                  np.array((eta_c, rate_c, ed), dtype=float))
    return new_state, AttitudeLoopOutput(np.array(tau), np.array(eta_c), np.array(rate_c),
                                         np.array(acc), np.array(d), np.array(z1))


# ---------------------------------------------------------------- the cascade (§2.3)

@dataclass(frozen=True, slots=True)
class NdobState:
    pos: PositionLoopState
    att: AttitudeLoopState
    rotor_omega_pred_rad_s: np.ndarray  # (N,) companion's model of the rotor speeds
    thrust_applied_n: float  # realised collective over the last interval
    torque_applied_frd_nm: np.ndarray  # (3,) realised torque over the last interval
    torque_requested_frd_nm: np.ndarray  # (3,) the torque law's output of the last step


# Slices of the compiled kernel's output (ndob_jit's layout) for the new state's arrays.
_O_HEAD = slice(0, _nj.O_FACH + 1)  # status, f, realised f, achieved f
_O_ZP = slice(_nj.O_ZP, _nj.O_ZP + 3)
_O_V = slice(_nj.O_V, _nj.O_V + 3)
_O_U = slice(_nj.O_U, _nj.O_U + 3)
_O_ZE = slice(_nj.O_ZE, _nj.O_ZE + 3)
_O_W = slice(_nj.O_W, _nj.O_W + 3)
_O_CF = slice(_nj.O_CF, _nj.O_CF + 9)
_O_TAU = slice(_nj.O_TAU, _nj.O_TAU + 3)
_O_TQA = slice(_nj.O_TQA, _nj.O_TQA + 3)
_O_TQACH = slice(_nj.O_TQACH, _nj.O_TQACH + 3)
_O_EUL = slice(_nj.O_EUL, _nj.O_EUL + 3)
_O_DP = slice(_nj.O_DP, _nj.O_DP + 3)
_O_DETA = slice(_nj.O_DETA, _nj.O_DETA + 3)


def _as_kernel_args(args: tuple) -> tuple:
    """The compiled step's arguments as its signature wants them: fresh C-contiguous float64
    arrays (1-D; cf_x, the 7th, 2-D)."""
    try:
        vecs = [np.array(a, dtype=np.float64, order="C") for a in args[1:10]]
    except (TypeError, ValueError) as e:
        raise ValueError(f"ndob.step: state arrays must be float vectors: {e}") from e
    if vecs[5].ndim != 2 or any(v.ndim != 1 for i, v in enumerate(vecs) if i != 5):
        raise ValueError("ndob.step: expected (3,) vectors, cf_x (3, 3) and (N,) rotor speeds")
    return (args[0], *vecs, args[10])


@dataclass(frozen=True)
class NdobController:
    """Steps 1–4 of §2.3: position NDO + law, η_d and f, attitude NDO + law, allocation.

    ``compiled`` (default): :meth:`step` runs as one numba kernel (companion/control/
    ndob_jit.py, the same arithmetic in the same order: ≤ 1e-13 apart); ``False``, or
    an allocator other than :class:`Allocator` / :class:`UnlimitedAllocator`: the Python path,
    the reference. Either way each step returns new arrays (the compiled path: views of one
    fresh buffer), never shared with an earlier state.
    """

    gains: NdobGains
    vehicle: VehicleModel
    allocator: Allocator | UnlimitedAllocator
    motor: MotorModel
    dt_s: float
    name: str = "ndob"
    compiled: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "cmd_filter", CommandFilter(self.gains.cf_wn, self.gains.cf_zeta, self.dt_s)
        )
        object.__setattr__(self, "_k_dt", (float(self.dt_s), self._consts(float(self.dt_s))))
        eff = getattr(self.allocator, "effectiveness", None)  # M, for the realised wrench
        object.__setattr__(self, "_eff", eff if isinstance(eff, np.ndarray) else None)
        object.__setattr__(self, "_jit", self._jit_setup() if self.compiled else None)

    @property
    def is_compiled(self) -> bool:
        """True when :meth:`step` runs the compiled kernel."""
        return self._jit is not None

    def _jit_setup(self) -> tuple | None:
        """(dt, par, lag-free, ω and predicted-ω output slices), or None when only the
        Python path knows the allocator. Compiles (or loads) the kernel now, not in a step."""
        if type(self.allocator) not in (Allocator, UnlimitedAllocator) or self._eff is None:
            return None
        _nj.kernel()
        n = int(self._eff.shape[1])
        o = _nj.O_OMEGA
        return (self._k_dt[0], self._jit_par(self._k_dt[1]), self.motor.instantaneous,
                slice(o, o + n), slice(o + n, o + 2 * n))

    def _jit_par(self, consts: tuple) -> np.ndarray:
        """The kernel's constant vector for the :meth:`_consts` of one dt."""
        al = self.allocator
        kpos, katt, lag = consts
        if type(al) is UnlimitedAllocator:
            share = lo = hi = 0.0
        else:  # as Allocator.__post_init__ computes them
            share = float(al.pinv[0, 0])
            lo, hi = float(al.omega_min_rad_s) ** 2, float(al.omega_max_rad_s) ** 2
        return _nj.pack_constants(self._eff.shape[1], type(al) is UnlimitedAllocator,
                                  self.gains.obs_feed, kpos, katt, self.cmd_filter._fk, lag,
                                  share, lo, hi, al.pinv, self._eff)

    def _consts(self, dt: float) -> tuple:
        """Per-dt constants: position, attitude, motor-lag coefficients (full and half step)."""
        m = self.motor
        lag = None if m.instantaneous else m.coefficients(dt) + m.coefficients(0.5 * dt)
        return (_pos_consts(self.gains, self.vehicle, dt),
                _att_consts(self.gains, self.vehicle, dt), lag)

    def init(self, est: StateEstimate) -> NdobState:
        require_finite("ndob.init", est.pos_ned_m, est.vel_ned_m_s, est.euler_rad,
                       est.omega_frd_rad_s)
        hover = self.allocator.allocate(self.vehicle.mass_kg * GRAVITY_M_S2, np.zeros(3))
        euler_d = np.array([0.0, 0.0, float(est.euler_rad[2])])
        return NdobState(
            pos=position_init(self.gains, est, self.vehicle),
            att=attitude_init(self.gains, est, euler_d),
            rotor_omega_pred_rad_s=hover.omega_rad_s,
            thrust_applied_n=hover.achieved.thrust_n,
            torque_applied_frd_nm=hover.achieved.torque_frd_nm,
            torque_requested_frd_nm=np.zeros(3),
        )

    def step(
        self, state: NdobState, est: StateEstimate, ref: TrajectoryPoint, dt_s: float
    ) -> tuple[NdobState, ControlOutput]:
        """One control step of ``dt_s`` s: the new state and the rotor commands."""
        jit = self._jit
        if jit is None:
            return self._step_py(state, est, ref, dt_s)
        dt0, par, lagless, s_omega, s_pred = jit
        dt = float(dt_s)
        if dt != dt0:  # as the Python path: inputs checked before the constants are built
            self._check_finite(est, ref, dt_s)
            par = self._jit_par(self._consts(dt))
        pst, att = state.pos, state.att
        # The estimate and reference packed (ndob_jit's E_* layout): one conversion of
        # whatever they are; the state's arrays (made here) go as they are.
        e = np.concatenate((est.pos_ned_m, est.vel_ned_m_s, est.euler_rad, est.omega_frd_rad_s,
                            ref.pos_ned_m, ref.vel_ned_m_s, ref.acc_ned_m_s2,
                            (ref.yaw_rad, dt, state.thrust_applied_n)), dtype=np.float64)
        args = (e, pst.z_p, pst.vel_prev_ned_m_s, pst.u_prev_ned_n, att.z_eta,
                att.omega_prev_frd_rad_s, att.cf_x, state.torque_applied_frd_nm,
                state.torque_requested_frd_nm, state.rotor_omega_pred_rad_s, par)
        kern = _nj.kernel()
        try:
            out = kern(*args)
        except TypeError:  # a state array not C-contiguous writable float64: convert (slow)
            out = kern(*_as_kernel_args(args))
        status, f, f_applied, f_achieved = out[_O_HEAD].tolist()
        if status != _nj.ST_OK:
            if status == _nj.ST_SHAPE:
                raise ValueError("ndob.step: expected (3,) vectors, cf_x (3, 3) and "
                                 f"{s_omega.stop - s_omega.start} rotor speeds")
            # the one-sum test failed: name the culprit (or it was only an overflow)
            self._check_finite(est, ref, dt_s)
        tau = out[_O_TAU]
        omega = out[s_omega]
        # the seven result objects built without the frozen __init__'s cost (companion/frozen.py)
        achieved = build_wrench(f_achieved, out[_O_TQACH])
        if lagless:  # as the Python path: the realised wrench is the achieved one
            rotor_pred, tq_applied = omega, achieved.torque_frd_nm
        else:
            rotor_pred, tq_applied = out[s_pred], out[_O_TQA]
        new_state = _ndob_state(
            _pos_state(out[_O_ZP], out[_O_V], out[_O_U]),
            _att_state(out[_O_ZE], out[_O_W], out[_O_CF].reshape(3, 3)),
            rotor_pred, f_applied, tq_applied, tau,
        )
        return new_state, _output(
            command=build_actuator_command(omega, achieved),
            requested=build_wrench(f, tau),
            euler_sp_rad=out[_O_EUL],
            d_p_hat_m_s2=out[_O_DP],
            d_eta_hat_rad_s2=out[_O_DETA],
        )

    @staticmethod
    def _check_finite(est: StateEstimate, ref: TrajectoryPoint, dt_s: float) -> None:
        require_finite("ndob.step", est.pos_ned_m, est.vel_ned_m_s, est.euler_rad,
                       est.omega_frd_rad_s, ref.pos_ned_m, ref.vel_ned_m_s, ref.acc_ned_m_s2,
                       ref.yaw_rad, dt_s)

    def _step_py(
        self, state: NdobState, est: StateEstimate, ref: TrajectoryPoint, dt_s: float
    ) -> tuple[NdobState, ControlOutput]:
        """:meth:`step` in Python: the reference of the compiled kernel."""
        p, v = _f3(est.pos_ned_m), _f3(est.vel_ned_m_s)
        eta, w = _f3(est.euler_rad), _f3(est.omega_frd_rad_s)
        rp, rv, ra = _f3(ref.pos_ned_m), _f3(ref.vel_ned_m_s), _f3(ref.acc_ned_m_s2)
        yaw, dt = float(ref.yaw_rad), float(dt_s)
        # One finiteness test for all inputs (NaN/inf propagate through the sum); the slow
        # per-array check only runs, and names the culprit, when it fails.
        if not math.isfinite(p[0] + p[1] + p[2] + v[0] + v[1] + v[2] + eta[0] + eta[1] + eta[2]
                             + w[0] + w[1] + w[2] + rp[0] + rp[1] + rp[2] + rv[0] + rv[1] + rv[2]
                             + ra[0] + ra[1] + ra[2] + yaw + dt):
            self._check_finite(est, ref, dt_s)
        dt0, k = self._k_dt
        kpos, katt, lag = k if dt == dt0 else self._consts(dt)
        g = self.gains
        # Observer inputs (NDOB_OBS_FEED): realised = what the rotors made, the thrust along
        # the measured body z axis; commanded = what the laws asked for last step.
        if g.obs_feed == 1:
            f_ap = state.thrust_applied_n
            cf, sf = math.cos(eta[0]), math.sin(eta[0])
            ct, st = math.cos(eta[1]), math.sin(eta[1])
            cp, sp = math.cos(eta[2]), math.sin(eta[2])
            # f · R(η) e3, the third column of geometry.euler_to_rotation
            u_applied = (f_ap * (cf * st * cp + sf * sp), f_ap * (cf * st * sp - sf * cp),
                         f_ap * (cf * ct))
        else:
            u_applied = _f3(state.pos.u_prev_ned_n)
        if g.obs_feed == 0:
            tau_applied = _f3(state.torque_requested_frd_nm)
        else:
            tau_applied = _f3(state.torque_applied_frd_nm)
        pst, att = state.pos, state.att  # arrays made by this module: tolist() directly
        zp, d_p, u, f, phi_d, theta_d, _, _ = _position_kernel(
            pst.z_p.tolist(), pst.vel_prev_ned_m_s.tolist(), u_applied, v, p, rp, rv, ra, yaw,
            kpos)
        euler_d = (phi_d, theta_d, yaw)
        ze, d_eta, eta_c, rate_c, _, tau, _ = _attitude_kernel(
            att.z_eta.tolist(), att.omega_prev_frd_rad_s.tolist(), tau_applied, w, eta,
            att.cf_x.tolist(), euler_d, katt, self.cmd_filter._fk)
        tau_arr = np.array(tau)
        alloc = self.allocator.allocate(f, tau_arr)
        if lag is None:
            # No lag: what the actuators produce is what the allocation achieved.
            rotor_pred = alloc.omega_rad_s
            realised = alloc.achieved
        else:
            # MotorModel.predict over dt and dt/2 per rotor, and the interval-mean wrench
            # (Simpson on ω², to which the wrench is linear).
            a_up, a_dn, h_up, h_dn = lag
            pred, mean_sq = [], []
            add_pred, add_sq = pred.append, mean_sq.append
            for w0, c in zip(state.rotor_omega_pred_rad_s.tolist(),
                             alloc.omega_rad_s.tolist(), strict=True):
                d = w0 - c
                if c >= w0:
                    w1, wm = c + d * a_up, c + d * h_up
                else:
                    w1, wm = c + d * a_dn, c + d * h_dn
                add_pred(w1)
                add_sq((w0 * w0 + 4.0 * wm * wm + w1 * w1) / 6.0)
            rotor_pred = np.array(pred)
            eff = self._eff
            if eff is not None:
                wr = (eff @ np.array(mean_sq)).tolist()
                realised = WrenchCommand(wr[0], np.array(wr[1:4]))
            else:
                realised = self.allocator.wrench_of(np.sqrt(np.array(mean_sq)))
        new_state = NdobState(
            PositionLoopState(np.array(zp), np.array(v), np.array(u)),
            AttitudeLoopState(np.array(ze), np.array(w),
                              np.array(eta_c + rate_c + euler_d).reshape(3, 3)),
            rotor_pred, realised.thrust_n, realised.torque_frd_nm, tau_arr,
        )
        out = ControlOutput(
            command=ActuatorCommand(alloc.omega_rad_s, alloc.achieved),
            requested=WrenchCommand(f, tau_arr),
            euler_sp_rad=np.array(euler_d),
            d_p_hat_m_s2=np.array(d_p),
            d_eta_hat_rad_s2=np.array(d_eta),
        )
        return new_state, out


# the compiled step's result objects (NdobController.step), built by companion/frozen.py
_output = builder(ControlOutput)
_ndob_state = builder(NdobState)
_pos_state = builder(PositionLoopState)
_att_state = builder(AttitudeLoopState)
