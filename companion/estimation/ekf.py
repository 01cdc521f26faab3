"""Extended Kalman filter: ATTITUDE, LOCAL_POSITION_NED and IMU samples → :class:`StateEstimate`.

Built on :class:`filterpy.kalman.ExtendedKalmanFilter`: the nonlinear prediction overrides
``predict_x`` (which also fills the exact Jacobian ``F`` of the discrete step) and filterpy's
``predict`` propagates ``P = F P Fᵀ + Q``. The update is filterpy's EKF update written lean
(see :meth:`_Filter.apply`; a test checks it gives the same x and P as filterpy's).

State ``x`` (24,), slices ``IX_*``; the first 15 entries are the "core" state:

=====  =====  ================================================================
0:3    p      position NED (m)
3:6    v      velocity NED (m/s)
6:9    η      roll, pitch, yaw Z-Y-X (rad); yaw kept in (−π, π]
9:12   ω      body rates FRD (rad/s)
12:15  b_a    accelerometer bias FRD (m/s²)
15:18  α      body angular acceleration ω̇ (rad/s²), a random walk driven by jerk noise
18:21  b_η    bias of the ATTITUDE stream's Euler angles (rad)
21:24  b_ω    bias of the ATTITUDE stream's body rates (rad/s)
=====  =====  ================================================================

Why α: the rates arrive ``L`` = 4 ms late, so a filter without ω̇ lags by ``L ω̇`` and
integrates that lag into η (on the 1 rad/s² test flight: NEES 45 instead of 11, pitch error
2 mrad instead of 0.4). Why b_η, b_ω: the ATTITUDE stream (an autopilot's own estimate)
carries ~1 mrad of constant error; without these states the filter averages 250 Hz samples,
believes η to ~0.3 mrad and is inconsistent. b_ω is well observed (η is measured) and is
estimated. b_η is a *consider* state (Schmidt update: kept in P, never corrected): tilt,
b_η and the horizontal b_a trade off almost exactly (1 mrad ≈ 0.01 m/s²), and estimating
b_η let small model errors drag the estimate along that direction (NEES of b_a ~3× dof).

Process model over a step ``dt`` (``h = dt/2``; specific force ``f`` from the IMU, held)::

    ω_m = ω + h α                    η_m = η + h W(η) ω_m          (mid-step rate, attitude)
    a   = R(η_m)(f − b_a) + g e3
    p⁺ = p + v dt + ½ a dt²          v⁺ = v + a dt
    η⁺ = η + W(η) ω_m dt             ω⁺ = ω + α dt                 α⁺ = α,  b⁺ = b

Measurements carry their sample time ``time_s``; the filter runs at ``t_s ≥ time_s`` and the
age ``L = t_s − time_s`` is compensated by expanding ``h`` around the filter time::

    ATTITUDE:            z = [η − L W(η)(ω − ½ L α) + b_η,   ω − L α + b_ω]  (yaw residual wrapped)
    LOCAL_POSITION_NED:  z = [p − L v + ½ L² a,              v − L a]

The IMU gyro is not used (the ATTITUDE rates and the α state carry the rotation).
The pitch ±90° singularity of W(η) is not handled (a multirotor never gets there).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.linalg.lapack import dposv as _dposv
from scipy.stats import chi2

from companion.estimation import ekf_jit as _jit
from companion.frozen import builder
from companion.geometry import GRAVITY_M_S2
from companion.params import ParamGroup, param
from companion.types import AttitudeSample, ImuSample, Measurement, PositionSample, StateEstimate

N_X = 24
N_CORE = 15
IX_POS = slice(0, 3)
IX_VEL = slice(3, 6)
IX_EULER = slice(6, 9)
IX_OMEGA = slice(9, 12)
IX_ACC_BIAS = slice(12, 15)
IX_ANG_ACC = slice(15, 18)
IX_EULER_BIAS = slice(18, 21)
IX_RATE_BIAS = slice(21, 24)
_YAW = 8

_TWO_PI = 2.0 * math.pi
_F64 = np.dtype(np.float64)
_G = GRAVITY_M_S2
# Sanity limits: a sample outside them is "absurd" and rejected (not applied, counted).
_MAX_POS_M = 1.0e5
_MAX_VEL_M_S = 100.0
_MAX_RATE_RAD_S = 35.0  # 2000 deg/s, a typical gyro range
_MAX_ACCEL_M_S2 = 160.0  # 16 g
_TIME_SLACK_S = 1.0e-6  # tolerated "sample from the future" (rounding of time stamps)


def _flat(rows: range, cols: range) -> list[int]:
    return [r * N_X + c for r in rows for c in cols]


# Entries of F and H_att that change every step, in the order they are written.
_F_ETA_IDX = np.array(
    _flat(range(6, 9), range(6, 8)) + _flat(range(6, 9), range(9, 12))
    + _flat(range(6, 9), range(15, 18))
)
_H_ATT_IDX = np.array(
    _flat(range(0, 3), range(6, 8)) + _flat(range(0, 3), range(9, 12))
    + _flat(range(0, 3), range(15, 18)) + [3 * N_X + 15, 4 * N_X + 16, 5 * N_X + 17]
)


@dataclass(frozen=True)
class EkfConfig(ParamGroup):
    """Noise model and options of the EKF. Defaults match the SITL sensor models."""

    acc_noise_m_s2: float = param(
        "EKF_ACC_NOISE", 0.05, 1e-4, 10.0, "m/s^2", "accelerometer white noise, 1 sigma per sample"
    )
    acc_bias_init_m_s2: float = param(
        "EKF_ACCB_INIT", 0.02, 1e-5, 5.0, "m/s^2", "initial 1 sigma of the accelerometer bias"
    )
    acc_bias_rw: float = param(
        "EKF_ACCB_RW", 1e-4, 0.0, 1.0, "m/s^2/sqrt(s)", "accelerometer bias random walk"
    )
    ang_jerk_rad_s3: float = param(
        "EKF_ANG_JERK", 100.0, 0.01, 1e5, "rad/s^3",
        "1 sigma angular jerk, held over a step (drives the angular-acceleration random walk)",
    )
    ang_acc_init_rad_s2: float = param(
        "EKF_ANGACC_INIT", 10.0, 1e-3, 1e4, "rad/s^2", "initial 1 sigma of the angular acceleration"
    )
    vel_pnoise: float = param(
        "EKF_VEL_PNOISE", 0.005, 0.0, 10.0, "m/s/sqrt(s)",
        "extra velocity process noise (IMU hold, latency and model errors)",
    )
    euler_pnoise: float = param(
        "EKF_ATT_PNOISE", 1e-4, 0.0, 1.0, "rad/sqrt(s)", "extra attitude process noise"
    )
    rp_noise_rad: float = param(
        "EKF_RP_NOISE", 0.002, 1e-5, 1.0, "rad", "ATTITUDE roll/pitch white noise, 1 sigma"
    )
    yaw_noise_rad: float = param(
        "EKF_YAW_NOISE", 0.005, 1e-5, 1.0, "rad", "ATTITUDE yaw white noise, 1 sigma"
    )
    rate_noise_rad_s: float = param(
        "EKF_RATE_NOISE", 0.005, 1e-5, 1.0, "rad/s", "ATTITUDE body-rate white noise, 1 sigma"
    )
    euler_bias_init_rad: float = param(
        "EKF_ATTB_INIT", 0.001, 1e-6, 0.5, "rad", "initial 1 sigma of the ATTITUDE angle bias"
    )
    euler_bias_rw: float = param(
        "EKF_ATTB_RW", 1e-5, 0.0, 0.1, "rad/sqrt(s)", "ATTITUDE angle bias random walk"
    )
    rate_bias_init_rad_s: float = param(
        "EKF_RATEB_INIT", 0.001, 1e-6, 0.5, "rad/s", "initial 1 sigma of the ATTITUDE rate bias"
    )
    rate_bias_rw: float = param(
        "EKF_RATEB_RW", 1e-5, 0.0, 0.1, "rad/s/sqrt(s)", "ATTITUDE rate bias random walk"
    )
    hpos_noise_m: float = param(
        "EKF_HPOS_NOISE", 0.01, 1e-4, 100.0, "m", "horizontal position white noise, 1 sigma"
    )
    vpos_noise_m: float = param(
        "EKF_VPOS_NOISE", 0.02, 1e-4, 100.0, "m", "vertical position white noise, 1 sigma"
    )
    vel_noise_m_s: float = param(
        "EKF_VEL_NOISE", 0.02, 1e-4, 10.0, "m/s", "NED velocity white noise, 1 sigma"
    )
    latency_comp: int = param(
        "EKF_LAT_COMP", 1, 0, 1, "", "1: compensate each sample's age in h(x); 0: ignore it",
        is_int=True,
    )
    nis_gate_prob: float = param(
        "EKF_NIS_GATE", 0.0, 0.0, 0.999999, "",
        "chi-square gate probability on the NIS of each update (0: gate off)",
    )
    max_latency_s: float = param(
        "EKF_MAX_LAT", 0.5, 0.0, 10.0, "s", "samples older than this are rejected"
    )
    max_dt_s: float = param("EKF_MAX_DT", 0.01, 1e-4, 1.0, "s", "longest prediction sub-step")


@dataclass(frozen=True, slots=True)
class EkfState:
    """Everything the filter carries from one call to the next (treat as immutable).

    ``x`` (24,) and ``P`` (24, 24) are read-only arrays when produced by this module;
    ``last_accel_frd_m_s2`` (3,) is the specific force used as input for the last prediction.
    ``nis_*`` is the normalised innovation squared of the last attitude/position update
    (``nan`` before the first one); counters count applied, rejected (non-finite, absurd or
    too old) and gated (NIS above the gate, only when ``EKF_NIS_GATE`` > 0) samples.
    """

    time_s: float
    x: np.ndarray
    P: np.ndarray
    last_accel_frd_m_s2: np.ndarray
    n_att_applied: int = 0
    n_pos_applied: int = 0
    n_att_rejected: int = 0
    n_pos_rejected: int = 0
    n_imu_rejected: int = 0
    n_att_gated: int = 0
    n_pos_gated: int = 0
    nis_att: float = math.nan
    nis_pos: float = math.nan


# --------------------------------------------------------------------------------------------
# Model pieces (scalar math: numpy's per-call overhead dominates on 3-vectors)


def _rot_terms(phi: float, theta: float, psi: float, u: tuple[float, float, float]):
    """R(η) as a 9-tuple (row major), R u, and J = ∂(R u)/∂η (9-tuple, row major)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    u0, u1, u2 = u
    r00, r01, r02 = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
    r10, r11, r12 = ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp
    r20, r21, r22 = -st, sf * ct, cf * ct
    ru0 = r00 * u0 + r01 * u1 + r02 * u2
    ru1 = r10 * u0 + r11 * u1 + r12 * u2
    ru2 = r20 * u0 + r21 * u1 + r22 * u2
    # ∂R/∂φ = R [e1]×, ∂R/∂θ = Rz Ry [e2]× Rx, ∂R/∂ψ = [e3]× R, written out:
    jac = (
        r02 * u1 - r01 * u2, cp * ru2, -ru1,
        r12 * u1 - r11 * u2, sp * ru2, ru0,
        r22 * u1 - r21 * u2, -ct * u0 - sf * st * u1 - cf * st * u2, 0.0,
    )
    return (r00, r01, r02, r10, r11, r12, r20, r21, r22), (ru0, ru1, ru2), jac


def _euler_rate_terms(phi: float, theta: float, w0: float, w1: float, w2: float):
    """W(η) (9-tuple), W ω, and the φ- and θ-columns of ∂(W ω)/∂η (the ψ-column is 0)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ict = 1.0 / math.cos(theta)
    tt = math.tan(theta)
    s = sf * w1 + cf * w2
    c = cf * w1 - sf * w2
    wmat = (1.0, sf * tt, cf * tt, 0.0, cf, -sf, 0.0, sf * ict, cf * ict)
    wom = (w0 + s * tt, c, s * ict)
    d_phi = (c * tt, -s, c * ict)
    d_theta = (s * ict * ict, 0.0, s * tt * ict)
    return wmat, wom, d_phi, d_theta


def _wrap(angle: float) -> float:
    """Wrap to (−π, π]."""
    return math.pi - (math.pi - angle) % _TWO_PI


class _Filter(ExtendedKalmanFilter):
    """filterpy EKF with the nonlinear prediction; one instance per config (see _filter_for).

    It holds no state between calls: :func:`ekf_step` loads ``x``/``P`` from the EkfState
    each time and takes the results back (so the cache is not thread-safe: one thread per
    config object). ``F``, ``Q``, the ``H`` buffers and the solver's
    right-hand side are scratch arrays overwritten in place; x and P are never written in
    place (every operation on them makes a new array), so loaded read-only arrays are safe.
    """

    def __init__(self, config: EkfConfig) -> None:
        super().__init__(dim_x=N_X, dim_z=6, dim_u=3)
        c = config
        self.config = c
        self.dt = 0.0
        self.F = np.eye(N_X)
        self._f_flat = self.F.reshape(-1)  # view for the per-step fill
        self._f_blk = self.F[0:6, 6:18].reshape(2, 3, 12)  # view: [0:3] and [3:6] rows
        assert np.shares_memory(self._f_blk, self.F)
        self._f_coef = np.zeros((2, 1, 1))  # [½dt², dt] of _coef_dt (predict_x)
        self._coef_dt = math.nan
        self._q_dt = -1.0
        self.Q = np.zeros((N_X, N_X))
        self.R = np.diag(
            [c.rp_noise_rad**2, c.rp_noise_rad**2, c.yaw_noise_rad**2]
            + [c.rate_noise_rad_s**2] * 3
        )
        self.r_att = self.R
        self.r_pos = np.diag(
            [c.hpos_noise_m**2, c.hpos_noise_m**2, c.vpos_noise_m**2] + [c.vel_noise_m_s**2] * 3
        )
        self.h_att = np.zeros((6, N_X))
        self._h_att_flat = self.h_att.reshape(-1)
        self.h_att[0:3, IX_EULER_BIAS] = np.eye(3)
        self.h_att[2, 8] = 1.0
        self.h_att[3:6, IX_OMEGA] = np.eye(3)
        self.h_att[3:6, IX_RATE_BIAS] = np.eye(3)
        self.h_pos = np.zeros((6, N_X))
        self.h_pos[0:3, IX_POS] = np.eye(3)
        self.h_pos[3:6, IX_VEL] = np.eye(3)
        self._rhs = np.zeros((6, N_X + 1))  # [H P | y] for the Cholesky solve
        self.gate = chi2.ppf(c.nis_gate_prob, 6) if c.nis_gate_prob > 0.0 else math.inf

    # -- prediction ----------------------------------------------------------------------
    def set_dt(self, dt: float) -> None:
        """Set the step length; refresh the dt-only parts of F and Q when it changed."""
        self.dt = dt
        if abs(dt - self._q_dt) <= 1e-12:
            return
        self._q_dt = dt
        c = self.config
        F, q = self.F, self.Q
        q[:] = 0.0
        sa2 = c.acc_noise_m_s2**2
        qv2 = c.vel_pnoise**2
        sj2 = (c.ang_jerk_rad_s3 * dt) ** 2  # per-step variance of the α increment
        for i in range(3):
            F[i, 3 + i] = dt
            F[9 + i, 15 + i] = dt
            # A held white accelerometer sample over dt, plus a continuous velocity noise.
            q[i, i] = sa2 * dt**4 / 4.0 + qv2 * dt**3 / 3.0
            q[i, 3 + i] = q[3 + i, i] = sa2 * dt**3 / 2.0 + qv2 * dt**2 / 2.0
            q[3 + i, 3 + i] = sa2 * dt**2 + qv2 * dt
            q[6 + i, 6 + i] = c.euler_pnoise**2 * dt
            # A held angular jerk over dt: α gains j dt, ω gains ½ j dt².
            q[9 + i, 9 + i] = 0.25 * sj2 * dt * dt
            q[9 + i, 15 + i] = q[15 + i, 9 + i] = 0.5 * sj2 * dt
            q[15 + i, 15 + i] = sj2
            q[12 + i, 12 + i] = c.acc_bias_rw**2 * dt
            q[18 + i, 18 + i] = c.euler_bias_rw**2 * dt
            q[21 + i, 21 + i] = c.rate_bias_rw**2 * dt

    def predict_x(self, u: np.ndarray = 0) -> None:  # type: ignore[override]
        """x ← f(x, u) for the held specific force ``u`` (FRD, m/s²); also sets F = ∂f/∂x.

        The force is rotated with the mid-step attitude η_m (the body turns while the sample
        is held; R(η) at the start would bias a by ½dt |ω| |f|). F is the exact Jacobian of
        this discrete map at the pre-step x (tests compare it with finite differences).
        """
        dt = self.dt
        h = 0.5 * dt
        hdt2 = h * dt
        if dt != self._coef_dt:  # scale of F's a-rows block, for this very dt
            self._coef_dt = dt
            self._f_coef[:, 0, 0] = (hdt2, dt)
        xl = self.x.tolist()
        p0, p1, p2, v0, v1, v2, phi, theta, psi, w0, w1, w2, b0, b1, b2, al0, al1, al2 = xl[:18]
        f0, f1, f2 = u.tolist()
        wm, wom, dph, dth = _euler_rate_terms(phi, theta, w0 + h * al0, w1 + h * al1, w2 + h * al2)
        rm, ru, jm = _rot_terms(
            phi + h * wom[0], theta + h * wom[1], psi + h * wom[2], (f0 - b0, f1 - b1, f2 - b2)
        )
        a0, a1, a2 = ru[0], ru[1], ru[2] + _G

        # Python lists, converted to arrays once: numpy's per-call (and per-item) overhead
        # dominates at this size.
        xl[0:12] = (
            p0 + v0 * dt + a0 * hdt2, p1 + v1 * dt + a1 * hdt2, p2 + v2 * dt + a2 * hdt2,
            v0 + a0 * dt, v1 + a1 * dt, v2 + a2 * dt,
            phi + wom[0] * dt, theta + wom[1] * dt, _wrap(psi + wom[2] * dt),
            w0 + al0 * dt, w1 + al1 * dt, w2 + al2 * dt,
        )
        self.x = np.array(xl)

        # The entries of F that change: first the η rows (_F_ETA_IDX order), then
        # ∂a/∂[η, ω, b_a, α] row by row: J_m (I + h D), h J_m W, −R_m, h² J_m W.
        _, wa, wb, _, wc, wd, _, we, wf = wm
        dp0, dp1, dp2 = dph
        dt0, _, dt2 = dth  # ∂(Wω)/∂θ has a zero middle entry
        hdt = h * dt
        vals = [
            1.0 + dt * dp0, dt * dt0,
            dt * dp1, 1.0,
            dt * dp2, dt * dt2,
            dt, dt * wa, dt * wb, 0.0, dt * wc, dt * wd, 0.0, dt * we, dt * wf,
            hdt, hdt * wa, hdt * wb, 0.0, hdt * wc, hdt * wd, 0.0, hdt * we, hdt * wf,
        ]
        for i in (0, 3, 6):
            j0, j1, j2 = jm[i], jm[i + 1], jm[i + 2]
            jw1 = h * (j0 * wa + j1 * wc + j2 * we)
            jw2 = h * (j0 * wb + j1 * wd + j2 * wf)
            vals += (
                j0 + h * (j0 * dp0 + j1 * dp1 + j2 * dp2), j1 + h * (j0 * dt0 + j2 * dt2), j2,
                h * j0, jw1, jw2,
                -rm[i], -rm[i + 1], -rm[i + 2],
                h * h * j0, h * jw1, h * jw2,
            )
        v = np.array(vals)
        self._f_flat[_F_ETA_IDX] = v[:24]
        # F[0:3, 6:18] = blk·½dt², F[3:6, 6:18] = blk·dt in one ufunc call on a view of F
        np.multiply(v[24:].reshape(3, 12), self._f_coef, out=self._f_blk)

    # -- measurement models: each returns the residual z − h(x) and fills its H --------------
    def attitude_residual(self, z: tuple[float, ...], lat: float) -> np.ndarray:
        """y for an ATTITUDE sample ``z`` = (roll, pitch, yaw, p, q, r) of age ``lat`` (s)."""
        phi, theta, psi, w0, w1, w2, _, _, _, al0, al1, al2, be0, be1, be2, bw0, bw1, bw2 = (
            self.x[6:24].tolist()
        )
        hl = 0.5 * lat
        wm, wom, dph, dth = _euler_rate_terms(
            phi, theta, w0 - hl * al0, w1 - hl * al1, w2 - hl * al2
        )
        _, wa, wb, _, wc, wd, _, we, wf = wm
        c2 = hl * lat  # ½ L²
        self._h_att_flat[_H_ATT_IDX] = (
            1.0 - lat * dph[0], -lat * dth[0],
            -lat * dph[1], 1.0,
            -lat * dph[2], -lat * dth[2],
            -lat, -lat * wa, -lat * wb, 0.0, -lat * wc, -lat * wd, 0.0, -lat * we, -lat * wf,
            c2, c2 * wa, c2 * wb, 0.0, c2 * wc, c2 * wd, 0.0, c2 * we, c2 * wf,
            -lat, -lat, -lat,
        )
        return np.array([
            z[0] - (phi - lat * wom[0] + be0),
            z[1] - (theta - lat * wom[1] + be1),
            _wrap(z[2] - (psi - lat * wom[2] + be2)),
            z[3] - (w0 - lat * al0 + bw0),
            z[4] - (w1 - lat * al1 + bw1),
            z[5] - (w2 - lat * al2 + bw2),
        ])

    def position_residual(self, z: tuple[float, ...], lat: float, accel: np.ndarray) -> np.ndarray:
        """y for a position sample ``z`` = (p_ned, v_ned) of age ``lat`` (s), input ``accel``."""
        p0, p1, p2, v0, v1, v2, phi, theta, psi, _, _, _, b0, b1, b2 = self.x[0:15].tolist()
        h = self.h_pos
        if lat <= 0.0:
            h[0:3, 3:6] = 0.0
            h[:, 6:9] = 0.0
            h[:, 12:15] = 0.0
            return np.array([z[0] - p0, z[1] - p1, z[2] - p2, z[3] - v0, z[4] - v1, z[5] - v2])
        f0, f1, f2 = accel.tolist()
        rm, ru, ja = _rot_terms(phi, theta, psi, (f0 - b0, f1 - b1, f2 - b2))
        a0, a1, a2 = ru[0], ru[1], ru[2] + _G
        hl2 = 0.5 * lat * lat
        ja_a = np.array(ja).reshape(3, 3)
        r_a = np.array(rm).reshape(3, 3)
        h[0, 3] = h[1, 4] = h[2, 5] = -lat
        h[0:3, 6:9] = ja_a * hl2
        h[3:6, 6:9] = ja_a * -lat
        h[0:3, 12:15] = r_a * -hl2
        h[3:6, 12:15] = r_a * lat
        return np.array([
            z[0] - (p0 - lat * v0 + hl2 * a0),
            z[1] - (p1 - lat * v1 + hl2 * a1),
            z[2] - (p2 - lat * v2 + hl2 * a2),
            z[3] - (v0 - lat * a0),
            z[4] - (v1 - lat * a1),
            z[5] - (v2 - lat * a2),
        ])

    def apply(self, y: np.ndarray, h: np.ndarray, r: np.ndarray) -> tuple[bool, float]:
        """Kalman update with residual ``y``, Jacobian ``h`` and noise ``r``: (applied, NIS).

        Same result as filterpy's ``ExtendedKalmanFilter.update`` without its per-call costs
        (scipy ``inv`` with input checks, deepcopy of z, copies of x and P, Joseph form:
        about 25 µs of the 50 µs budget): one Cholesky solve gives the gain and the NIS,
        and P ← P − P Hᵀ S⁻¹ H P (symmetrised in ekf_step). Not applied (x, P untouched)
        if S is not positive definite or the NIS exceeds the gate.
        """
        p = self.P
        hp = h.dot(p)  # H P = (P Hᵀ)ᵀ, P symmetric
        s = hp.dot(h.T)
        s += r
        b = self._rhs
        b[:, :N_X] = hp
        b[:, N_X] = y
        _, sol, info = _dposv(s, b)
        if info != 0:
            return False, math.inf
        nis = float(y.dot(sol[:, N_X]))
        if nis > self.gate:
            return False, nis
        gain_t = sol[:, :N_X]  # Kᵀ = S⁻¹ H P
        dx = y.dot(gain_t)
        dp = hp.T.dot(gain_t)  # P Hᵀ S⁻¹ H P
        # Schmidt update: b_η is a consider state (not estimated, covariance kept honest):
        # K's b_η rows are zero, which leaves its own block of P unchanged.
        dx[IX_EULER_BIAS] = 0.0
        dp[IX_EULER_BIAS, IX_EULER_BIAS] = 0.0
        self.y, self.S = y, s
        self.x = self.x + dx
        self.P = p - dp
        return True, nis


# One scratch filter per config and thread: ekf_step stays pure for its callers, and runs in
# threads of one process (a Dask worker) must not share the filterpy object's buffers.
_LOCAL = threading.local()


def _filter_for(config: EkfConfig) -> _Filter:
    """The scratch filter for ``config``, built once per thread (keyed by identity: hashing
    is slow)."""
    last: tuple[EkfConfig, _Filter] | None = getattr(_LOCAL, "last", None)
    if last is not None and last[0] is config:  # the usual case: one filter steps
        return last[1]
    filters: dict[int, tuple[EkfConfig, _Filter]] | None = getattr(_LOCAL, "filters", None)
    if filters is None:
        filters = _LOCAL.filters = {}
    entry = filters.get(id(config))
    if entry is None or entry[0] is not config:
        if len(filters) >= 32:
            filters.clear()
        entry = (config, _Filter(config))
        filters[id(config)] = entry
    _LOCAL.last = entry
    return entry[1]


# --------------------------------------------------------------------------------------------
# Sample checks: the six values as floats, or None if a value is non-finite or absurd.


def _vec3(a: np.ndarray) -> list[float] | None:
    """The three entries as floats, or None for a wrong shape or a non-finite entry."""
    if type(a) is np.ndarray and a.dtype == _F64:
        v = a.tolist()  # the usual case: no conversion needed
    else:
        try:
            v = np.asarray(a, dtype=float).tolist()
        except (TypeError, ValueError):
            return None
    if not isinstance(v, list) or len(v) != 3 or not isinstance(v[0], float):
        return None
    # One check for all three: a sum is finite iff every term is (overflow needs |x| > 1e307).
    return v if math.isfinite(v[0] + v[1] + v[2]) else None


def _attitude_values(s: AttitudeSample) -> list[float] | None:
    e = _vec3(s.euler_rad)
    w = _vec3(s.omega_frd_rad_s)
    if e is None or w is None or not math.isfinite(s.time_s):
        return None
    if (
        abs(e[0]) > math.pi + 1e-9
        or abs(e[1]) > 0.5 * math.pi + 1e-9
        or abs(e[2]) > _TWO_PI
        or max(abs(w[0]), abs(w[1]), abs(w[2])) > _MAX_RATE_RAD_S
    ):
        return None
    return e + w


def _position_values(s: PositionSample) -> list[float] | None:
    p = _vec3(s.pos_ned_m)
    v = _vec3(s.vel_ned_m_s)
    if p is None or v is None or not math.isfinite(s.time_s):
        return None
    if (
        max(abs(p[0]), abs(p[1]), abs(p[2])) > _MAX_POS_M
        or max(abs(v[0]), abs(v[1]), abs(v[2])) > _MAX_VEL_M_S
    ):
        return None
    return p + v


def _imu_accel(s: ImuSample) -> np.ndarray | None:
    """The specific force (the gyro is not used, so not checked either)."""
    a = _vec3(s.accel_frd_m_s2)
    if a is None or not math.isfinite(s.time_s):
        return None
    if max(abs(a[0]), abs(a[1]), abs(a[2])) > _MAX_ACCEL_M_S2:
        return None
    return np.array(a)


def _ro_view(a: np.ndarray) -> np.ndarray:
    """``a`` if read-only, else a read-only view of it."""
    if not a.flags.writeable:
        return a
    v = a.view()
    v.setflags(write=False)  # (the method: ~0.15 µs less than the flags object)
    return v


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------------------------------
# Public API


def ekf_init(
    config: EkfConfig,
    first_attitude: AttitudeSample,
    first_position: PositionSample,
    first_imu: ImuSample | None = None,
) -> EkfState:
    """Initial state from one ATTITUDE and one position sample (and optionally an IMU sample).

    The filter time is the later of the two sample times; the earlier sample is extrapolated
    to it (first order). α and the biases start at zero with their configured 1σ; η and b_η
    (ω and b_ω) start correlated as the measurement implies (η = z − b − noise). Without an
    IMU sample the input starts at hover, specific force R(η)ᵀ(−g e3).
    Raises ValueError for a non-finite or absurd sample.
    """
    za = _attitude_values(first_attitude)
    zp = _position_values(first_position)
    if za is None:
        raise ValueError("ekf_init: first_attitude has non-finite or out-of-range fields")
    if zp is None:
        raise ValueError("ekf_init: first_position has non-finite or out-of-range fields")
    c = config
    t0 = max(first_attitude.time_s, first_position.time_s)
    la = t0 - first_attitude.time_s
    lp = t0 - first_position.time_s
    phi, theta, psi = za[0:3]
    accel = _imu_accel(first_imu) if first_imu is not None else None
    if accel is None:
        rm, _, _ = _rot_terms(phi, theta, psi, (0.0, 0.0, 0.0))
        accel = -_G * np.array(rm[6:9])  # Rᵀ(−g e3): the third row of R
    _, wom, _, _ = _euler_rate_terms(phi, theta, za[3], za[4], za[5])
    x = np.zeros(N_X)
    x[0:3] = [zp[i] + lp * zp[3 + i] for i in range(3)]
    x[3:6] = zp[3:6]
    x[6:9] = [za[i] + la * wom[i] for i in range(3)]
    x[_YAW] = _wrap(float(x[_YAW]))
    x[9:12] = za[3:6]

    s_acc = 5.0  # 1σ of the unknown acceleration over the extrapolation (m/s²)
    sb_e2, sb_w2 = c.euler_bias_init_rad**2, c.rate_bias_init_rad_s**2
    s_al = c.ang_acc_init_rad_s2
    p = np.zeros((N_X, N_X))
    for i, s2 in enumerate((c.hpos_noise_m**2, c.hpos_noise_m**2, c.vpos_noise_m**2)):
        p[i, i] = s2 + (lp * c.vel_noise_m_s) ** 2 + (0.5 * s_acc * lp * lp) ** 2
        p[3 + i, 3 + i] = c.vel_noise_m_s**2 + (s_acc * lp) ** 2
    for i, s2 in enumerate((c.rp_noise_rad**2, c.rp_noise_rad**2, c.yaw_noise_rad**2)):
        p[6 + i, 6 + i] = s2 + sb_e2 + (la * (c.rate_noise_rad_s + s_al * la)) ** 2
        p[6 + i, 18 + i] = p[18 + i, 6 + i] = -sb_e2
        p[18 + i, 18 + i] = sb_e2
        p[9 + i, 9 + i] = c.rate_noise_rad_s**2 + sb_w2 + (s_al * la) ** 2
        p[9 + i, 21 + i] = p[21 + i, 9 + i] = -sb_w2
        p[21 + i, 21 + i] = sb_w2
        p[12 + i, 12 + i] = c.acc_bias_init_m_s2**2
        p[15 + i, 15 + i] = s_al**2
    return EkfState(time_s=float(t0), x=_frozen(x), P=_frozen(p),
                    last_accel_frd_m_s2=_frozen(accel))


def ekf_step(
    state: EkfState, measurements: Sequence[Measurement], t_s: float, config: EkfConfig,
    *, compiled: bool = True,
) -> tuple[EkfState, StateEstimate]:
    """Predict from ``state.time_s`` to ``t_s`` and apply the samples in ``measurements``.

    The valid IMU samples among ``measurements`` (their mean, usually just one) set the
    specific-force input for this prediction; without any, the previous input is held.
    Attitude and position samples are then applied in order, each with its age
    ``t_s − sample.time_s`` compensated (``EKF_LAT_COMP``). A sample with a non-finite or
    absurd field, from the future or older than ``EKF_MAX_LAT`` is rejected and counted;
    with ``EKF_NIS_GATE`` > 0 one whose NIS exceeds the χ²(6) gate is dropped and counted.

    Pure function of its arguments: ``state`` is not modified and shares no writable array
    with the result. Raises ValueError if ``t_s`` is before ``state.time_s``.
    ``compiled`` runs the prediction and the updates in one compiled call
    (:mod:`companion.estimation.ekf_jit`, the same arithmetic); ``False`` runs the filterpy
    path, the reference it is tested against.
    """
    dt_total = t_s - state.time_s
    if not dt_total >= -_TIME_SLACK_S:
        raise ValueError(f"ekf_step: t_s = {t_s!r} is before the state time {state.time_s!r}")
    kf = _filter_for(config)
    # Input: mean of the valid IMU samples delivered with this call.
    accel = state.last_accel_frd_m_s2
    n_imu_rej = state.n_imu_rejected
    acc_sum = None
    n_imu = 0
    for m in measurements:
        if isinstance(m, ImuSample):
            a = _imu_accel(m)
            if a is None:
                n_imu_rej += 1
            else:
                acc_sum = a if acc_sum is None else acc_sum + a
                n_imu += 1
    if n_imu:
        accel = _frozen(acc_sum / n_imu if n_imu > 1 else acc_sum)

    n_sub = 0
    if dt_total > 0.0:
        n_sub = max(1, math.ceil(dt_total / config.max_dt_s - 1e-9))
        kf.set_dt(dt_total / n_sub)
    t_filter = max(float(t_s), state.time_s)
    rows, n_att_rej, n_pos_rej = _checked_rows(state, measurements, t_filter, config)
    if compiled:
        x, p, results = _updates_compiled(state, kf, accel, n_sub, rows)
    else:
        x, p, results = _updates_filterpy(state, kf, accel, n_sub, rows)

    n_att_ok, n_pos_ok = state.n_att_applied, state.n_pos_applied
    n_att_gate, n_pos_gate = state.n_att_gated, state.n_pos_gated
    nis_att, nis_pos = state.nis_att, state.nis_pos
    for row, (applied, nis) in zip(rows, results, strict=True):
        if row[0] == _jit.KIND_ATT:
            nis_att = nis
            if applied:
                n_att_ok += 1
            else:
                n_att_gate += 1
        else:
            nis_pos = nis
            if applied:
                n_pos_ok += 1
            else:
                n_pos_gate += 1
    new_state = _build_state(
        t_filter, x, p, accel, n_att_ok, n_pos_ok, n_att_rej, n_pos_rej, n_imu_rej,
        n_att_gate, n_pos_gate, nis_att, nis_pos,
    )
    # state_estimate(new_state), inlined: x is read-only here
    return new_state, _build_estimate(t_filter, x[0:3], x[3:6], x[6:9], x[9:12])


def _checked_rows(state: EkfState, measurements: Sequence[Measurement], t_filter: float,
                  config: EkfConfig) -> tuple[list[list[float]], int, int]:
    """The attitude and position samples to apply, in order, as rows (kind, age used, z(6))
    of the kernel's measurement table, and the updated rejection counts (attitude,
    position): non-finite or absurd, from the future, or older than ``EKF_MAX_LAT``."""
    n_att_rej, n_pos_rej = state.n_att_rejected, state.n_pos_rejected
    lat_comp = config.latency_comp == 1
    max_lat = config.max_latency_s
    rows: list[list[float]] = []
    for m in measurements:
        if isinstance(m, AttitudeSample):
            kind, z = _jit.KIND_ATT, _attitude_values(m)
        elif isinstance(m, PositionSample):
            kind, z = _jit.KIND_POS, _position_values(m)
        else:
            continue
        lat = t_filter - m.time_s
        if z is None or lat < -_TIME_SLACK_S or lat > max_lat:
            if kind == _jit.KIND_ATT:
                n_att_rej += 1
            else:
                n_pos_rej += 1
            continue
        rows.append([kind, (lat if lat > 0.0 else 0.0) if lat_comp else 0.0, *z])
    return rows, n_att_rej, n_pos_rej


def _updates_filterpy(state: EkfState, kf: _Filter, accel: np.ndarray, n_sub: int,
                      rows: list[list[float]]
                      ) -> tuple[np.ndarray, np.ndarray, list[tuple[bool, float]]]:
    """The prediction and the updates on the filterpy object (the reference path):
    read-only (x, P) not sharing a writable array with ``state``, and (applied, NIS) per
    row."""
    kf.x, kf.P = state.x, state.P
    for _ in range(n_sub):
        kf.predict(u=accel)
    results = []
    for kind, lat, *z in rows:
        if kind == _jit.KIND_ATT:
            y = kf.attitude_residual(z, lat)
            applied, nis = kf.apply(y, kf.h_att, kf.r_att)
            if applied:
                kf.x[_YAW] = _wrap(float(kf.x[_YAW]))
        else:
            y = kf.position_residual(z, lat, accel)
            applied, nis = kf.apply(y, kf.h_pos, kf.r_pos)
        results.append((applied, nis))
    x, p = kf.x, kf.P
    kf.x, kf.P = state.x, state.P  # the shared filter must not hold the result's arrays
    if x is not state.x:
        _frozen(x)
    elif x.flags.writeable:  # a hand-made input state: do not share its writable array
        x = _frozen(x.copy())
    if p is not state.P:
        p = p + p.T
        p *= 0.5
        _frozen(p)
    elif p.flags.writeable:
        p = _frozen(p.copy())
    return x, p, results


_build_state = builder(EkfState)  # the per-step state, without the frozen __init__'s cost
_build_estimate = builder(StateEstimate)
_NO_ROWS = np.zeros((0, _jit.N_MEAS_COLS))
_NO_RES = np.zeros((0, 2))


def _updates_compiled(state: EkfState, kf: _Filter, accel: np.ndarray, n_sub: int,
                      rows: list[list[float]]
                      ) -> tuple[np.ndarray, np.ndarray, list[tuple[bool, float]]]:
    """:func:`_updates_filterpy` in one call of the compiled kernel (the same arithmetic)."""
    if rows:
        meas = np.array(rows)
        res = np.empty((len(rows), 2))
    else:
        meas, res = _NO_ROWS, _NO_RES
    # Read-only inputs always (a writable one would compile a second specialisation).
    x, p, changed = _jit.kernel()(_ro_view(state.x), _ro_view(state.P), _ro_view(accel),
                                  kf.dt, n_sub, kf.Q, meas, kf.r_att, kf.r_pos,
                                  float(kf.gate), res)
    if changed:
        x.setflags(write=False)
        p.setflags(write=False)
    else:  # nothing happened: the input arrays (copied if the caller's were writable)
        x = state.x if not state.x.flags.writeable else _frozen(state.x.copy())
        p = state.P if not state.P.flags.writeable else _frozen(state.P.copy())
    return x, p, [(a == 1.0, nis) for a, nis in res.tolist()] if rows else []


def warm_up() -> None:
    """Compile (or load from numba's disk cache) the compiled step now, with the argument
    types :func:`ekf_step` passes, instead of in the first step: seconds on a fresh install,
    ~0.5 s from the cache, which a lockstep peer or a real-time loop must not wait for."""
    cfg = EkfConfig()
    z3 = np.zeros(3)
    s0 = ekf_init(cfg, AttitudeSample(0.0, z3, z3), PositionSample(0.0, z3, z3))
    ekf_step(s0, [AttitudeSample(0.001, z3, z3), PositionSample(0.001, z3, z3)], 0.002, cfg)


def state_estimate(state: EkfState) -> StateEstimate:
    """The controllers' view of ``state`` (read-only views into ``state.x``)."""
    x = state.x
    if x.flags.writeable:
        x = _frozen(x.copy())
    return StateEstimate(state.time_s, x[0:3], x[3:6], x[6:9], x[9:12])


def state_error(state: EkfState, truth_x: np.ndarray) -> np.ndarray:
    """x − truth over the first ``len(truth_x)`` states (15, 18 or 24), yaw difference wrapped."""
    truth = np.asarray(truth_x, dtype=float)
    e = state.x[: truth.shape[0]] - truth
    e[_YAW] = _wrap(float(e[_YAW]))
    return e


def nees(state: EkfState, truth_x: np.ndarray) -> float:
    """Normalised estimation error squared eᵀ P⁻¹ e over the first ``len(truth_x)`` states.

    Pass the 15 core states (p, v, η, ω, b_a), 18 (core and α) or all 24; the marginal
    covariance is used. For a consistent filter its expectation is ``len(truth_x)``.
    """
    e = state_error(state, truth_x)
    n = e.shape[0]
    return float(e @ np.linalg.solve(state.P[:n, :n], e))
