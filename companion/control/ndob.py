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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from companion.control.allocation import Allocator, MotorModel, UnlimitedAllocator
from companion.control.base import ControlOutput, require_finite
from companion.control.vehicle import VehicleModel
from companion.geometry import GRAVITY_M_S2, euler_to_rotation, wrap_pi
from companion.params import ParamGroup, param
from companion.types import ActuatorCommand, StateEstimate, TrajectoryPoint, WrenchCommand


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
    ux, uy, uz = float(u[0]), float(u[1]), float(u[2])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    theta = math.atan2(ux * c + uy * s, uz)
    phi = math.atan2(math.cos(theta) * (ux * s - uy * c), uz)
    return math.sqrt(ux * ux + uy * uy + uz * uz), np.array([phi, theta, yaw_rad])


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
    m, kp, k1, k2 = vehicle.mass_kg, gains.kp, gains.k1, gains.k2
    v = est.vel_ned_m_s
    # Exact step of ż = −kp z + β(t), β = −kp (kp v + g e3 − u/m), for u held (ZOH, as the
    # actuators hold it) and v linear over the interval (exact for constant disturbances).
    a, c0, c1 = _observer_coeffs(kp, dt_s)
    beta0 = -kp * (kp * state.vel_prev_ned_m_s - u_applied_ned_n / m)
    beta0[2] -= kp * GRAVITY_M_S2
    z_p = a * state.z_p + c0 * beta0 - (c1 * kp * kp) * (v - state.vel_prev_ned_m_s)
    d_hat = z_p + kp * v
    if gains.dp_max > 0.0:
        clipped = np.clip(d_hat, -gains.dp_max, gains.dp_max)
        z_p = z_p + (clipped - d_hat)  # keep the observer consistent with the clamp
        d_hat = clipped
    z1 = est.pos_ned_m - ref.pos_ned_m
    ev = v - ref.vel_ned_m_s
    z2 = ev + k1 * z1
    u = m * (z1 + k2 * z2 + d_hat - ref.acc_ned_m_s2 + k1 * ev)
    u[2] += m * GRAVITY_M_S2
    u_lim = limit_thrust_vector(
        u, math.radians(gains.tilt_max_deg), vehicle.min_thrust_n, vehicle.max_thrust_n
    )
    f, euler_d = thrust_vector_to_attitude(u_lim, ref.yaw_rad)
    new_state = PositionLoopState(z_p=z_p, vel_prev_ned_m_s=v.copy(), u_prev_ned_n=u_lim)
    return new_state, PositionLoopOutput(u_lim, f, euler_d, d_hat, z1, z2)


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

    @staticmethod
    def initial(eta_rad: np.ndarray) -> np.ndarray:
        """Filter state at rest at ``eta_rad``."""
        x = np.zeros((3, 3))
        x[0] = eta_rad
        x[2] = eta_rad
        return x

    def step(self, x: np.ndarray, eta_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance the (3,3) state one dt to input η_d (3,); returns (new state, η̈_c (3,))."""
        eta_c, u_prev = x[0], x[2]
        u0 = eta_c + wrap_pi(u_prev - eta_c)  # continuous-angle inputs near η_c
        u1 = eta_c + wrap_pi(eta_d - eta_c)
        xy = self._phi_x @ x[:2] + np.outer(self._phi_u, u0) + np.outer(self._phi_r, u1 - u0)
        wn, z = self.wn_rad_s, self.zeta
        acc = wn * wn * (u1 - xy[0]) - 2.0 * z * wn * xy[1]
        x_new = np.empty((3, 3))
        x_new[0] = wrap_pi(xy[0])
        x_new[1] = xy[1]
        x_new[2] = eta_d
        return x_new, acc


def attitude_init(
    gains: NdobGains, est: StateEstimate, euler_d_rad: np.ndarray
) -> AttitudeLoopState:
    w = np.array(est.omega_frd_rad_s, dtype=float)
    return AttitudeLoopState(z_eta=-gains.keta * w, omega_prev_frd_rad_s=w,
                             cf_x=CommandFilter.initial(euler_d_rad))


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
    j = vehicle.inertia_kg_m2
    ke, k3, k4 = gains.keta, gains.k3, gains.k4
    w = est.omega_frd_rad_s
    a, c0, c1 = _observer_coeffs(ke, dt_s)  # same exact step as the position observer
    beta0 = -ke * (ke * state.omega_prev_frd_rad_s + torque_applied_frd_nm / j)
    z_eta = a * state.z_eta + c0 * beta0 - (c1 * ke * ke) * (w - state.omega_prev_frd_rad_s)
    d_hat = z_eta + ke * w
    if gains.deta_max > 0.0:
        clipped = np.clip(d_hat, -gains.deta_max, gains.deta_max)
        z_eta = z_eta + (clipped - d_hat)
        d_hat = clipped
    cf_x, eta_acc_c = cmd_filter.step(state.cf_x, euler_d_rad)
    eta_c, eta_rate_c = cf_x[0], cf_x[1]
    zeta1 = wrap_pi(est.euler_rad - eta_c)
    ew = w - eta_rate_c
    zeta2 = ew + k3 * zeta1
    tau = j * (-zeta1 - k4 * zeta2 + eta_acc_c - k3 * ew - d_hat)
    new_state = AttitudeLoopState(z_eta=z_eta, omega_prev_frd_rad_s=w.copy(), cf_x=cf_x)
    return new_state, AttitudeLoopOutput(tau, eta_c.copy(), eta_rate_c.copy(), eta_acc_c,
                                         d_hat, zeta1)


# ---------------------------------------------------------------- the cascade (§2.3)

@dataclass(frozen=True, slots=True)
class NdobState:
    pos: PositionLoopState
    att: AttitudeLoopState
    rotor_omega_pred_rad_s: np.ndarray  # (N,) companion's model of the rotor speeds
    thrust_applied_n: float  # realised collective over the last interval
    torque_applied_frd_nm: np.ndarray  # (3,) realised torque over the last interval
    torque_requested_frd_nm: np.ndarray  # (3,) the torque law's output of the last step


@dataclass(frozen=True)
class NdobController:
    """Steps 1–4 of §2.3: position NDO + law, η_d and f, attitude NDO + law, allocation."""

    gains: NdobGains
    vehicle: VehicleModel
    allocator: Allocator | UnlimitedAllocator
    motor: MotorModel
    dt_s: float
    name: str = "ndob"

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "cmd_filter", CommandFilter(self.gains.cf_wn, self.gains.cf_zeta, self.dt_s)
        )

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
        require_finite("ndob.step", est.pos_ned_m, est.vel_ned_m_s, est.euler_rad,
                       est.omega_frd_rad_s, ref.pos_ned_m, ref.vel_ned_m_s, ref.acc_ned_m_s2,
                       ref.yaw_rad, dt_s)
        g = self.gains
        # Observer inputs (NDOB_OBS_FEED): realised = what the rotors made, the thrust along
        # the measured body z axis; commanded = what the laws asked for last step.
        if g.obs_feed == 1:
            u_applied = state.thrust_applied_n * euler_to_rotation(est.euler_rad)[:, 2]
        else:
            u_applied = state.pos.u_prev_ned_n
        if g.obs_feed == 0:
            tau_applied = state.torque_requested_frd_nm
        else:
            tau_applied = state.torque_applied_frd_nm
        pos_state, pos_out = position_step(
            state.pos, est, ref, u_applied, dt_s, g, self.vehicle
        )
        att_state, att_out = attitude_step(
            state.att, est, pos_out.euler_d_rad, tau_applied, dt_s, g, self.vehicle,
            self.cmd_filter,
        )
        alloc = self.allocator.allocate(pos_out.thrust_n, att_out.torque_frd_nm)
        if self.motor.instantaneous:
            # No lag: what the actuators produce is what the allocation achieved.
            rotor_pred = alloc.omega_rad_s
            realised = alloc.achieved
        else:
            w0, cmd = state.rotor_omega_pred_rad_s, alloc.omega_rad_s
            rotor_pred = self.motor.predict(w0, cmd, dt_s)
            w_mid = self.motor.predict(w0, cmd, 0.5 * dt_s)
            # Interval-mean wrench (Simpson on ω², to which the wrench is linear).
            realised = self.allocator.wrench_of(
                np.sqrt((w0 * w0 + 4.0 * w_mid * w_mid + rotor_pred * rotor_pred) / 6.0)
            )
        new_state = NdobState(pos_state, att_state, rotor_pred, realised.thrust_n,
                              realised.torque_frd_nm, att_out.torque_frd_nm)
        out = ControlOutput(
            command=ActuatorCommand(alloc.omega_rad_s, alloc.achieved),
            requested=WrenchCommand(pos_out.thrust_n, att_out.torque_frd_nm),
            euler_sp_rad=pos_out.euler_d_rad,
            d_p_hat_m_s2=pos_out.d_p_hat_m_s2,
            d_eta_hat_rad_s2=att_out.d_eta_hat_rad_s2,
        )
        return new_state, out
