"""EKF: Jacobians, equivalence with filterpy's update, and consistency on a simulated flight.

The flight: the paper's helix p = [2 cos(πt/2), sin(πt/2), −0.5 t] (NED, up to π m/s and
4.9 m/s²) with the attitude a multirotor needs for it (body z along the thrust, yaw
0.4 sin(0.7 t)); ω and ω̇ follow from η(t) by central differences (exact to ~1e-8). Sensors
as in sitl_plant/sensors.py: IMU 250 Hz (2 ms late), ATTITUDE 250 Hz (4 ms), RTK position
25 Hz (20 ms), with the documented white noise and constant biases, seeded. The EKF runs at
250 Hz with each call receiving the samples delivered since the previous one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cache

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from companion.estimation import ekf
from companion.estimation.ekf import (
    IX_EULER_BIAS,
    N_CORE,
    N_X,
    EkfConfig,
    EkfState,
    ekf_init,
    ekf_step,
    nees,
    state_error,
)
from companion.geometry import GRAVITY_M_S2, euler_to_rotation
from companion.params import ConfigError
from companion.types import AttitudeSample, ImuSample, PositionSample

# The test flight's angular jerk is ~1 rad/s³ rms (3 max): the jerk noise is sized for it,
# and its velocity process noise only covers the IMU hold. Defaults are for real flight.
TEST_CONFIG = EkfConfig(ang_jerk_rad_s3=6.0, vel_pnoise=0.002)
N_RUNS = 6
DURATION_S = 20.0
T_SETTLE_S = 2.0  # statistics from here on (initial transient excluded)

W_HELIX = math.pi / 2.0
SIG_ACC, SIG_ACC_BIAS = 0.05, 0.02
SIG_EULER, SIG_EULER_BIAS = np.array([0.002, 0.002, 0.005]), 0.001
SIG_RATE, SIG_RATE_BIAS = 0.005, 0.001
SIG_POS, SIG_VEL = np.array([0.01, 0.01, 0.02]), 0.02
IMU_LAT_MS, ATT_LAT_MS, POS_LAT_MS, STEP_MS, POS_PERIOD_MS = 2, 4, 20, 4, 40


# ---------------------------------------------------------------------------------------------
# Truth


def _traj(t: np.ndarray):
    c, s = np.cos(W_HELIX * t), np.sin(W_HELIX * t)
    z = np.zeros_like(t)
    p = np.stack([2.0 * c, s, -0.5 * t], -1)
    v = np.stack([-2.0 * W_HELIX * s, W_HELIX * c, z - 0.5], -1)
    a = np.stack([-2.0 * W_HELIX**2 * c, -(W_HELIX**2) * s, z], -1)
    return p, v, a


def _euler(t: np.ndarray) -> np.ndarray:
    """Roll and pitch that point body z along −(a − g e3), for the yaw 0.4 sin(0.7 t)."""
    _, _, a = _traj(t)
    zb = -(a - np.array([0.0, 0.0, GRAVITY_M_S2]))
    zb /= np.linalg.norm(zb, axis=-1, keepdims=True)
    psi = 0.4 * np.sin(0.7 * t)
    cp, sp = np.cos(psi), np.sin(psi)
    z0 = cp * zb[..., 0] + sp * zb[..., 1]  # R_z(ψ)ᵀ zb = [cφ sθ, −sφ, cφ cθ]
    z1 = -sp * zb[..., 0] + cp * zb[..., 1]
    roll = np.arctan2(-z1, np.hypot(z0, zb[..., 2]))
    return np.stack([roll, np.arctan2(z0, zb[..., 2]), psi], -1)


def _omega(t: np.ndarray, h: float = 1e-5) -> np.ndarray:
    e = _euler(t)
    de = (_euler(t + h) - _euler(t - h)) / (2.0 * h)
    phi, th = e[..., 0], e[..., 1]
    return np.stack(
        [
            de[..., 0] - np.sin(th) * de[..., 2],
            np.cos(phi) * de[..., 1] + np.sin(phi) * np.cos(th) * de[..., 2],
            -np.sin(phi) * de[..., 1] + np.cos(phi) * np.cos(th) * de[..., 2],
        ],
        -1,
    )


def _specific_force(t: np.ndarray) -> np.ndarray:
    """Rᵀ(a − g e3) in FRD."""
    _, _, a = _traj(t)
    e = _euler(t)
    r = np.array([euler_to_rotation(ei) for ei in e])
    return np.einsum("nji,nj->ni", r, a - np.array([0.0, 0.0, GRAVITY_M_S2]))


def _truth(t: np.ndarray, b_a, b_e, b_w) -> np.ndarray:
    """(len(t), 24) true state in the EKF's layout."""
    p, v, _ = _traj(t)
    alpha = (_omega(t + 1e-4) - _omega(t - 1e-4)) / 2e-4
    ones = np.ones((t.shape[0], 1))
    return np.concatenate(
        [p, v, _euler(t), _omega(t), ones * b_a, alpha, ones * b_e, ones * b_w], -1
    )


# ---------------------------------------------------------------------------------------------
# Simulated flight


@dataclass(frozen=True)
class Flight:
    err: np.ndarray  # (n, 24) x̂ − x at each call
    sig: np.ndarray  # (n, 24) sqrt(diag P)
    nees15: np.ndarray  # (n,)
    nees24: np.ndarray  # (n,)
    nis_att: np.ndarray  # one per applied attitude update
    nis_pos: np.ndarray
    speed_m_s: np.ndarray  # (n,) true speed at each call
    raw_euler_err: np.ndarray  # (n, 3) error of the ATTITUDE samples themselves
    raw_rate_err: np.ndarray
    b_a: np.ndarray
    b_e: np.ndarray
    final: EkfState
    t_s: np.ndarray


def _fly(seed: int, config: EkfConfig = TEST_CONFIG, duration_s: float = DURATION_S) -> Flight:
    rng = np.random.default_rng(seed)
    b_a = rng.normal(0.0, SIG_ACC_BIAS, 3)
    b_e = rng.normal(0.0, SIG_EULER_BIAS, 3)
    b_w = rng.normal(0.0, SIG_RATE_BIAS, 3)
    n = int(round(duration_s * 1000 / STEP_MS))
    k = np.arange(1, n + 1)
    t_call = k * STEP_MS / 1000.0
    # Sample times on the 1 ms grid; each sample reaches the EKF call at sample time + latency.
    t_imu = (k * STEP_MS - IMU_LAT_MS) / 1000.0
    t_att = (k * STEP_MS - ATT_LAT_MS) / 1000.0
    t_pos = np.arange(0, n * STEP_MS // POS_PERIOD_MS + 1) * POS_PERIOD_MS / 1000.0
    f_imu = _specific_force(t_imu) + b_a + rng.normal(0.0, SIG_ACC, (n, 3))
    eta_true, w_true = _euler(t_att), _omega(t_att)
    e_att = eta_true + b_e + rng.normal(0.0, 1.0, (n, 3)) * SIG_EULER
    w_att = w_true + b_w + rng.normal(0.0, SIG_RATE, (n, 3))
    p_true, v_true, _ = _traj(t_pos)
    p_pos = p_true + rng.normal(0.0, 1.0, p_true.shape) * SIG_POS
    v_pos = v_true + rng.normal(0.0, SIG_VEL, v_true.shape)

    z0 = np.zeros(1)
    att0 = AttitudeSample(0.0, _euler(z0)[0] + b_e + rng.normal(0, 1, 3) * SIG_EULER,
                          _omega(z0)[0] + b_w + rng.normal(0, SIG_RATE, 3))
    state = ekf_init(config, att0, PositionSample(0.0, p_pos[0], v_pos[0]))
    truth = _truth(t_call, b_a, b_e, b_w)

    err = np.empty((n, N_X))
    sig = np.empty((n, N_X))
    nees15, nees24 = np.empty(n), np.empty(n)
    nis_att, nis_pos = [], []
    zero3 = np.zeros(3)
    for i in range(n):
        meas = [
            ImuSample(float(t_imu[i]), f_imu[i], zero3),
            AttitudeSample(float(t_att[i]), e_att[i], w_att[i]),
        ]
        ms_pos = int(k[i]) * STEP_MS - POS_LAT_MS
        if ms_pos > 0 and ms_pos % POS_PERIOD_MS == 0:
            j = ms_pos // POS_PERIOD_MS
            meas.append(PositionSample(float(t_pos[j]), p_pos[j], v_pos[j]))
        n_att, n_pos = state.n_att_applied, state.n_pos_applied
        state, _ = ekf_step(state, meas, float(t_call[i]), config)
        if state.n_att_applied > n_att:
            nis_att.append(state.nis_att)
        if state.n_pos_applied > n_pos:
            nis_pos.append(state.nis_pos)
        err[i] = state_error(state, truth[i])
        sig[i] = np.sqrt(np.diag(state.P))
        nees15[i] = nees(state, truth[i, :N_CORE])
        nees24[i] = nees(state, truth[i])
    _, v_call, _ = _traj(t_call)
    return Flight(
        err, sig, nees15, nees24, np.array(nis_att), np.array(nis_pos),
        np.linalg.norm(v_call, axis=1), e_att - eta_true, w_att - w_true,
        b_a, b_e, state, t_call,
    )


@cache
def _flights() -> tuple[Flight, ...]:
    return tuple(_fly(seed) for seed in range(N_RUNS))


def _settled(f: Flight) -> slice:
    return slice(int(T_SETTLE_S * 1000 / STEP_MS), None)


# ---------------------------------------------------------------------------------------------
# Jacobians and the update


def _random_state(rng: np.random.Generator) -> np.ndarray:
    x = rng.normal(0.0, 0.5, N_X)
    x[6:9] = rng.uniform([-0.6, -0.6, -3.0], [0.6, 0.6, 3.0])
    x[15:18] = rng.normal(0.0, 5.0, 3)
    return x


def _central_diff(fun, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(x.shape[0]):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((fun(x + d) - fun(x - d)) / (2.0 * eps))
    return np.array(cols).T


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_predict_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    kf = ekf._filter_for(TEST_CONFIG)
    kf.set_dt(0.004)
    x = _random_state(rng)
    u = np.array([0.5, -0.3, -9.0]) + rng.normal(0, 1, 3)

    def step(xx):
        kf.x = xx.copy()
        kf.predict_x(u)
        return kf.x.copy()

    step(x)
    f_analytic = kf.F.copy()
    f_numeric = _central_diff(step, x)
    np.testing.assert_allclose(f_analytic, f_numeric, rtol=0, atol=1e-8)
    # The state-dependent blocks are really there (not trivially identity).
    assert np.abs(f_analytic[3:6, 6:9]).max() > 1e-3


@pytest.mark.parametrize("lat", [0.0, 0.004, 0.02])
def test_measurement_jacobians_match_finite_differences(lat):
    rng = np.random.default_rng(7)
    kf = ekf._filter_for(TEST_CONFIG)
    x = _random_state(rng)
    z = list(rng.normal(0.0, 0.3, 6))
    u = np.array([0.3, 0.2, -9.5])

    def h_att(xx):
        kf.x = xx
        return -kf.attitude_residual(z, lat)

    def h_pos(xx):
        kf.x = xx
        return -kf.position_residual(z, lat, u)

    h_att(x)
    np.testing.assert_allclose(kf.h_att, _central_diff(h_att, x), rtol=0, atol=1e-8)
    h_pos(x)
    np.testing.assert_allclose(kf.h_pos, _central_diff(h_pos, x), rtol=0, atol=1e-8)


def _random_cov(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(0.0, 0.05, (N_X, N_X))
    return a @ a.T + 1e-4 * np.eye(N_X)


@pytest.mark.parametrize("sensor", ["att", "pos"])
def test_update_equals_filterpy_when_consider_states_are_uncorrelated(sensor):
    """Our lean update = filterpy's ExtendedKalmanFilter.update (Joseph form) when b_η has
    zero covariance (then the Schmidt gain rows of b_η vanish anyway)."""
    rng = np.random.default_rng(3)
    kf = ekf._filter_for(TEST_CONFIG)
    x = _random_state(rng)
    p = _random_cov(rng)
    p[IX_EULER_BIAS, :] = 0.0
    p[:, IX_EULER_BIAS] = 0.0
    z = list(rng.normal(0.0, 0.3, 6))
    kf.x, kf.P = x, p
    if sensor == "att":
        y = kf.attitude_residual(z, 0.004)
        h, r = kf.h_att.copy(), kf.r_att
    else:
        y = kf.position_residual(z, 0.02, np.array([0.1, 0.0, -9.8]))
        h, r = kf.h_pos.copy(), kf.r_pos
    applied, nis = kf.apply(y, h, r)
    assert applied

    ref = ExtendedKalmanFilter(dim_x=N_X, dim_z=6)
    ref.x, ref.P = x.copy(), p.copy()
    hz = np.zeros(6)  # residual = z − h(x) = y with these stand-ins
    ref.update(y, lambda _x: h, lambda _x: hz, R=r)
    np.testing.assert_allclose(kf.x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(kf.P, ref.P, rtol=0, atol=1e-12)
    assert nis == pytest.approx(float(ref.y @ ref.SI @ ref.y), rel=1e-9)


def test_schmidt_update_leaves_consider_state_and_its_covariance():
    """With correlations, the update equals the Joseph form with the b_η gain rows zeroed."""
    rng = np.random.default_rng(4)
    kf = ekf._filter_for(TEST_CONFIG)
    x, p = _random_state(rng), _random_cov(rng)
    kf.x, kf.P = x, p
    y = kf.attitude_residual(list(rng.normal(0.0, 0.3, 6)), 0.004)
    h, r = kf.h_att.copy(), kf.r_att
    kf.apply(y, h, r)
    k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    k[IX_EULER_BIAS, :] = 0.0
    ikh = np.eye(N_X) - k @ h
    np.testing.assert_allclose(kf.x, x + k @ y, atol=1e-12)
    np.testing.assert_allclose(kf.P, ikh @ p @ ikh.T + k @ r @ k.T, atol=1e-12)
    np.testing.assert_array_equal(kf.x[IX_EULER_BIAS], x[IX_EULER_BIAS])
    np.testing.assert_allclose(kf.P[IX_EULER_BIAS, IX_EULER_BIAS], p[IX_EULER_BIAS, IX_EULER_BIAS],
                               atol=1e-15)


# ---------------------------------------------------------------------------------------------
# Consistency on the simulated flight


def test_nees_is_consistent_over_monte_carlo_runs():
    """NEES of the 15 core states (p, v, η, ω, b_a), N_RUNS seeded runs, t ≥ 2 s.

    Asserted: (1) the MC- and time-averaged NEES lies in [0.8, 1.2]·15 (a documented band:
    the time samples are strongly correlated, so no χ² bound applies to the time average);
    (2) at ≥ 90 % of the instants the MC-averaged NEES lies in the two-sided 99 % interval of
    χ²(N_RUNS·15)/N_RUNS (96-99.9 % seen over three seed sets).
    """
    flights = _flights()
    ne = np.array([f.nees15[_settled(f)] for f in flights])
    mean = float(ne.mean())
    assert 0.8 * N_CORE <= mean <= 1.2 * N_CORE, mean
    lo, hi = chi2.ppf([0.005, 0.995], N_RUNS * N_CORE) / N_RUNS
    per_t = ne.mean(axis=0)
    frac_inside = float(np.mean((per_t >= lo) & (per_t <= hi)))
    assert frac_inside >= 0.90, frac_inside
    # All 24 states (incl. α and the biases) are not overconfident either.
    ne24 = float(np.mean([f.nees24[_settled(f)].mean() for f in flights]))
    assert 0.6 * N_X <= ne24 <= 1.2 * N_X, ne24


def test_nis_is_consistent():
    """NIS (6 dof) of the attitude and position updates, pooled over the runs (t > 0).

    Asserted: (1) the fraction of NIS samples above the χ²(6) 95 % quantile is in
    [2 %, 10 %] for both sensors (4.4-5.0 % seen); (2) the mean NIS lies in a documented
    band: [0.95, 1.05]·6 for the attitude, [0.9, 1.1]·6 for the position updates. The
    strict two-sided 95 % bound of χ²(N·6)/N (±0.04 for the attitude's 30 000 samples) holds
    for these seeds (5.998) but not for every set of six (5.86 for seeds 100-105): the runs
    differ by more than white innovations would, through their bias draws. The position
    mean is ~3 % low (5.83-6.00): the α random walk overstates the smooth flight's rotational
    uncertainty, which the 25 Hz velocity innovations see.
    """
    flights = _flights()
    q95 = chi2.ppf(0.95, 6)
    for name, band in (("nis_att", 0.05), ("nis_pos", 0.10)):
        nis = np.concatenate([getattr(f, name) for f in flights])
        assert np.all(np.isfinite(nis))
        frac = float(np.mean(nis > q95))
        assert 0.02 <= frac <= 0.10, (name, frac)
        mean = float(nis.mean())
        assert (1.0 - band) * 6 <= mean <= (1.0 + band) * 6, (name, mean)


def test_errors_are_well_below_the_raw_sensor_noise():
    flights = _flights()
    err = np.concatenate([f.err[_settled(f)] for f in flights])
    rms = np.sqrt(np.mean(err**2, axis=0))
    assert np.linalg.norm(rms[0:3]) < 0.01  # position, 3-D RMS < 1 cm (RTK: 2.4 cm)
    assert np.linalg.norm(rms[3:6]) < 0.02  # velocity, 3-D RMS < 2 cm/s (RTK: 3.5 cm/s)
    raw_eta = np.concatenate([f.raw_euler_err[_settled(f)] for f in flights])
    raw_w = np.concatenate([f.raw_rate_err[_settled(f)] for f in flights])
    rms_raw_eta = np.sqrt(np.mean(raw_eta**2, axis=0))
    assert np.all(rms[6:8] < 0.5 * rms_raw_eta[0:2]), (rms[6:9], rms_raw_eta)  # 0.37 seen
    assert rms[8] < 0.25 * rms_raw_eta[2]  # 0.13 seen
    assert np.all(rms[9:12] < 0.6 * np.sqrt(np.mean(raw_w**2, axis=0)))  # 0.43 seen


def test_default_config_is_accurate_on_the_test_flight():
    f = _fly(1, EkfConfig(), duration_s=8.0)
    s = _settled(f)
    rms = np.sqrt(np.mean(f.err[s] ** 2, axis=0))
    assert np.linalg.norm(rms[0:3]) < 0.01 and np.linalg.norm(rms[3:6]) < 0.02
    assert np.linalg.norm(rms[6:9]) < 0.5 * np.sqrt(np.mean(f.raw_euler_err[s] ** 2) * 3)
    assert np.linalg.norm(rms[9:12]) < np.sqrt(np.mean(f.raw_rate_err[s] ** 2) * 3)
    # Conservative for this gentle flight (its jerk noise is sized for aggressive flight).
    assert 0.4 * N_CORE <= f.nees15[s].mean() <= 1.2 * N_CORE


def test_accel_bias_converges():
    flights = _flights()
    errs = np.array([f.err[-1, 12:15] for f in flights])
    sig = np.array([f.sig[-1, 12:15] for f in flights])
    truth = np.array([f.b_a for f in flights])
    assert np.all(np.abs(errs) <= 3.5 * sig), (errs, sig)
    assert np.all(np.abs(errs[:, 2]) < 0.005)  # vertical: well observed
    # Horizontal: tilt and accelerometer bias trade off (1 mrad of ATTITUDE bias ≈ 0.01 m/s²).
    assert np.all(np.abs(errs[:, :2]) < 0.02)
    assert np.sqrt(np.mean(errs**2)) < 0.5 * np.sqrt(np.mean(truth**2))


def test_latency_compensation_reduces_error_in_fast_flight():
    on = _flights()[0]
    off = _fly(0, dataclasses.replace(TEST_CONFIG, latency_comp=0), duration_s=8.0)
    fast_on = (on.speed_m_s > 2.5) & (on.t_s >= T_SETTLE_S) & (on.t_s <= 8.0)
    fast_off = (off.speed_m_s > 2.5) & (off.t_s >= T_SETTLE_S)
    rms_on = np.sqrt(np.mean(np.sum(on.err[fast_on, 0:3] ** 2, axis=1)))
    rms_off = np.sqrt(np.mean(np.sum(off.err[fast_off, 0:3] ** 2, axis=1)))
    assert rms_on < 0.01
    assert rms_on < 0.3 * rms_off, (rms_on, rms_off)


# ---------------------------------------------------------------------------------------------
# API behaviour


def _initial() -> EkfState:
    att = AttitudeSample(0.0, np.array([0.05, -0.02, 3.1]), np.array([0.1, 0.0, -0.2]))
    pos = PositionSample(0.0, np.array([1.0, 2.0, -3.0]), np.array([0.5, 0.0, 0.1]))
    return ekf_init(TEST_CONFIG, att, pos)


def _imu(t: float) -> ImuSample:
    return ImuSample(t, np.array([0.0, 0.0, -GRAVITY_M_S2]), np.zeros(3))


def test_bad_position_sample_is_rejected_and_leaves_x_and_p_unchanged():
    s0 = _initial()
    ref, _ = ekf_step(s0, [_imu(0.002)], 0.004, TEST_CONFIG)
    bad = [
        PositionSample(0.0, np.array([np.nan, 0.0, 0.0]), np.zeros(3)),
        PositionSample(0.0, np.zeros(3), np.array([0.0, np.inf, 0.0])),
        PositionSample(0.0, np.array([1e6, 0.0, 0.0]), np.zeros(3)),  # absurd
        PositionSample(0.010, np.zeros(3), np.zeros(3)),  # from the future
        PositionSample(float("nan"), np.zeros(3), np.zeros(3)),
        PositionSample(0.0, np.zeros(2), np.zeros(3)),  # wrong shape
    ]
    s1, _ = ekf_step(s0, [_imu(0.002), *bad], 0.004, TEST_CONFIG)
    assert s1.n_pos_rejected == len(bad) and s1.n_pos_applied == 0
    np.testing.assert_array_equal(s1.x, ref.x)
    np.testing.assert_array_equal(s1.P, ref.P)
    assert np.isnan(s1.nis_pos)


def test_bad_attitude_and_imu_samples_are_rejected():
    s0 = _initial()
    bad_att = AttitudeSample(0.0, np.array([0.0, np.nan, 0.0]), np.zeros(3))
    fast_att = AttitudeSample(0.0, np.zeros(3), np.array([0.0, 100.0, 0.0]))
    bad_imu = ImuSample(0.002, np.array([np.nan, 0.0, -9.8]), np.zeros(3))
    s1, _ = ekf_step(s0, [bad_imu, bad_att, fast_att], 0.004, TEST_CONFIG)
    assert (s1.n_att_rejected, s1.n_imu_rejected, s1.n_att_applied) == (2, 1, 0)
    np.testing.assert_array_equal(s1.last_accel_frd_m_s2, s0.last_accel_frd_m_s2)
    assert np.all(np.isfinite(s1.x)) and np.all(np.isfinite(s1.P))


def test_nis_gate_drops_an_outlier_and_counts_it():
    cfg = dataclasses.replace(TEST_CONFIG, nis_gate_prob=0.999)
    s0 = ekf_init(cfg, AttitudeSample(0.0, np.zeros(3), np.zeros(3)),
                  PositionSample(0.0, np.zeros(3), np.zeros(3)))
    good = PositionSample(0.0, np.array([0.005, 0.0, 0.0]), np.zeros(3))
    outlier = PositionSample(0.0, np.array([1.0, 0.0, 0.0]), np.zeros(3))
    ref, _ = ekf_step(s0, [_imu(0.002)], 0.004, cfg)
    s1, _ = ekf_step(s0, [_imu(0.002), outlier], 0.004, cfg)
    assert s1.n_pos_gated == 1 and s1.n_pos_applied == 0 and s1.nis_pos > chi2.ppf(0.999, 6)
    np.testing.assert_array_equal(s1.x, ref.x)
    np.testing.assert_array_equal(s1.P, ref.P)
    s2, _ = ekf_step(s0, [_imu(0.002), good], 0.004, cfg)
    assert s2.n_pos_applied == 1 and s2.n_pos_gated == 0


def test_step_is_pure_and_results_are_read_only():
    s0 = _initial()
    x0, p0 = s0.x.copy(), s0.P.copy()
    meas = [_imu(0.002), AttitudeSample(0.0, np.array([0.05, -0.02, 3.1]), np.zeros(3)),
            PositionSample(0.0, np.array([1.0, 2.0, -3.0]), np.zeros(3))]
    s1, est1 = ekf_step(s0, meas, 0.004, TEST_CONFIG)
    s2, est2 = ekf_step(s0, meas, 0.004, TEST_CONFIG)
    np.testing.assert_array_equal(s0.x, x0)
    np.testing.assert_array_equal(s0.P, p0)
    np.testing.assert_array_equal(s1.x, s2.x)
    np.testing.assert_array_equal(s1.P, s2.P)
    assert s1.x is not s2.x and not np.shares_memory(s1.x, s0.x)
    assert not np.shares_memory(s1.P, s0.P)
    np.testing.assert_array_equal(s1.P, s1.P.T)
    for arr in (s1.x, s1.P, s1.last_accel_frd_m_s2, est1.pos_ned_m, est1.euler_rad):
        with pytest.raises(ValueError):
            arr[0] = 0.0
    meas[2].pos_ned_m[0] = 99.0  # the caller's arrays stay the caller's
    np.testing.assert_array_equal(s1.x, s2.x)
    assert est1.time_s == 0.004 and est2.omega_frd_rad_s.shape == (3,)


def test_hover_without_updates_stays_put_and_substeps_long_gaps():
    s0 = _initial()
    s1, est = ekf_step(s0, [_imu(0.01)], 0.2, TEST_CONFIG)  # 20 sub-steps of 10 ms
    np.testing.assert_allclose(est.pos_ned_m, s0.x[0:3] + 0.2 * s0.x[3:6], atol=0.02)
    assert np.all(np.diag(s1.P) >= np.diag(s0.P) - 1e-15)  # uncertainty only grows
    with pytest.raises(ValueError):
        ekf_step(s1, [], 0.1, TEST_CONFIG)


def test_yaw_residual_and_state_are_wrapped():
    att = AttitudeSample(0.0, np.array([0.0, 0.0, math.pi - 0.001]), np.zeros(3))
    s0 = ekf_init(TEST_CONFIG, att, PositionSample(0.0, np.zeros(3), np.zeros(3)))
    # The next sample says yaw = −π + 0.003: 0.004 rad away, not 2π.
    nxt = AttitudeSample(0.004, np.array([0.0, 0.0, -math.pi + 0.003]), np.zeros(3))
    s1, est = ekf_step(s0, [nxt], 0.004, TEST_CONFIG)
    assert s1.nis_att < 20.0
    assert -math.pi < est.euler_rad[2] <= math.pi
    assert abs(ekf._wrap(est.euler_rad[2] - math.pi)) < 0.005


def test_config_parameters_are_declared_and_validated():
    params = TEST_CONFIG.as_params()
    assert all(name.startswith("EKF_") and len(name) <= 16 for name in params)
    assert params["EKF_ACC_NOISE"] == 0.05
    with pytest.raises(ConfigError):
        EkfConfig.from_mapping({"acc_noise_m_s2": -1.0}, "test.toml")
    with pytest.raises(ConfigError):
        TEST_CONFIG.with_param("EKF_LAT_COMP", 2)
