"""The scalar hot paths (issue 5) against straightforward numpy references of the same maths.

The controllers' and the allocator's step functions work on Python floats for speed; the
references below are the plain numpy formulation they replaced. Every comparison is for one
step from the same input state (no accumulation), on seeded random inputs that reach the
clamps, the tilt and thrust limits, the allocator's saturation branches and the ±π wraps.
"""

import functools
import math

import numpy as np
import pytest
from scipy.linalg import expm

from companion.airframe import allocator, load_airframe, motor_model, vehicle_model
from companion.control.allocation import Allocator, MotorModel, UnlimitedAllocator
from companion.control.ndob import (
    AttitudeLoopState,
    CommandFilter,
    NdobController,
    NdobGains,
    NdobState,
    PositionLoopState,
    attitude_step,
    position_step,
    thrust_vector_to_attitude,
)
from companion.control.pid import PidController, PidGains, PidState, _clamp, pid_cascade_step
from companion.estimation.ekf import EkfConfig, _Filter
from companion.geometry import GRAVITY_M_S2, body_z_ned, euler_to_rotation, wrap_pi
from companion.types import StateEstimate, TrajectoryPoint

AF = load_airframe("octo_x")
VEH = vehicle_model(AF)
G = GRAVITY_M_S2
DT = 0.004
TOL = {"rtol": 1e-12, "atol": 1e-12}


# ---------------------------------------------------------------- numpy references

def ref_wrap(a):
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


def ref_allocate(al: Allocator, thrust: float, torque: np.ndarray):
    """(ω², λ, rp_scale, shifted, base) as the vectorised pseudo-inverse allocation."""
    lo, hi = al.omega_min_rad_s**2, al.omega_max_rad_s**2
    p = al.pinv
    rp = p[:, 1] * torque[0] + p[:, 2] * torque[1]
    yaw = p[:, 3] * torque[2]
    base = float(p[0, 0]) * thrust
    rp_min, rp_max = float(rp.min()), float(rp.max())
    rp_scale = 1.0
    if rp_max - rp_min > hi - lo:
        rp_scale = (hi - lo) / (rp_max - rp_min)
        rp, rp_min, rp_max = rp * rp_scale, rp_min * rp_scale, rp_max * rp_scale
    shifted = min(max(base, lo - rp_min), hi - rp_max)
    t = shifted + rp
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(yaw > 0, (hi - t) / yaw, np.where(yaw < 0, (lo - t) / yaw, np.inf))
    lam = max(min(1.0, float(bound.min())), 0.0)
    return np.clip(t + lam * yaw, lo, hi), lam, rp_scale, shifted, base


@functools.cache
def ref_filter_phi(wn: float, z: float, h: float) -> np.ndarray:
    a = np.zeros((4, 4))
    a[0, 1] = 1.0
    a[1, 0], a[1, 1], a[1, 2] = -wn * wn, -2.0 * z * wn, wn * wn
    a[2, 3] = 1.0
    return expm(a * h)


def ref_filter_step(cf: CommandFilter, x: np.ndarray, eta_d: np.ndarray):
    wn, z, h = cf.wn_rad_s, cf.zeta, cf.dt_s
    phi = ref_filter_phi(wn, z, h)
    eta_c, u_prev = x[0], x[2]
    u0 = eta_c + ref_wrap(u_prev - eta_c)
    u1 = eta_c + ref_wrap(eta_d - eta_c)
    xy = phi[:2, :2] @ x[:2] + np.outer(phi[:2, 2], u0) + np.outer(phi[:2, 3] / h, u1 - u0)
    acc = wn * wn * (u1 - xy[0]) - 2.0 * z * wn * xy[1]
    return np.array([ref_wrap(xy[0]), xy[1], eta_d]), acc


def ref_observer(k, dt, z, prev, cur, beta0):
    a = math.exp(-k * dt)
    c0 = (1.0 - a) / k
    c1 = (dt - c0) / (k * dt)
    z = a * z + c0 * beta0 - (c1 * k * k) * (cur - prev)
    return z, z + k * cur


def ref_position(st, est, ref, u_applied, dt, g: NdobGains, veh):
    m, kp = veh.mass_kg, g.kp
    beta0 = -kp * (kp * st.vel_prev_ned_m_s - u_applied / m) - kp * G * np.array([0, 0, 1.0])
    z_p, d = ref_observer(kp, dt, st.z_p, st.vel_prev_ned_m_s, est.vel_ned_m_s, beta0)
    if g.dp_max > 0:
        c = np.clip(d, -g.dp_max, g.dp_max)
        z_p, d = z_p + (c - d), c
    z1 = est.pos_ned_m - ref.pos_ned_m
    ev = est.vel_ned_m_s - ref.vel_ned_m_s
    z2 = ev + g.k1 * z1
    u = m * (z1 + g.k2 * z2 + d - ref.acc_ned_m_s2 + g.k1 * ev) + m * G * np.array([0, 0, 1.0])
    tilt = math.radians(g.tilt_max_deg)
    u[2] = max(u[2], veh.min_thrust_n * math.cos(tilt))
    h = np.linalg.norm(u[:2])
    if h > u[2] * math.tan(tilt):
        u[:2] *= u[2] * math.tan(tilt) / h
    if np.linalg.norm(u) > veh.max_thrust_n:
        u *= veh.max_thrust_n / np.linalg.norm(u)
    f, euler_d = thrust_vector_to_attitude(u, ref.yaw_rad)
    return z_p, d, u, f, euler_d, z1, z2


def ref_attitude(st, est, euler_d, tau_applied, dt, g: NdobGains, veh, cf):
    j = veh.inertia_kg_m2
    w = est.omega_frd_rad_s
    beta0 = -g.keta * (g.keta * st.omega_prev_frd_rad_s + tau_applied / j)
    z_eta, d = ref_observer(g.keta, dt, st.z_eta, st.omega_prev_frd_rad_s, w, beta0)
    if g.deta_max > 0:
        c = np.clip(d, -g.deta_max, g.deta_max)
        z_eta, d = z_eta + (c - d), c
    cf_x, acc = ref_filter_step(cf, st.cf_x, euler_d)
    zeta1 = ref_wrap(est.euler_rad - cf_x[0])
    ew = w - cf_x[1]
    tau = j * (-zeta1 - g.k4 * (ew + g.k3 * zeta1) + acc - g.k3 * ew - d)
    return z_eta, d, cf_x, acc, tau, zeta1


def ref_ndob_step(ctrl: NdobController, st: NdobState, est, ref, dt):
    g = ctrl.gains
    if g.obs_feed == 1:
        u_applied = st.thrust_applied_n * euler_to_rotation(est.euler_rad)[:, 2]
    else:
        u_applied = st.pos.u_prev_ned_n
    tau_applied = st.torque_requested_frd_nm if g.obs_feed == 0 else st.torque_applied_frd_nm
    z_p, d_p, u, f, euler_d, _, _ = ref_position(st.pos, est, ref, u_applied, dt, g,
                                                 ctrl.vehicle)
    z_eta, d_eta, cf_x, _, tau, _ = ref_attitude(st.att, est, euler_d, tau_applied, dt, g,
                                                 ctrl.vehicle, ctrl.cmd_filter)
    al = ctrl.allocator
    if isinstance(al, Allocator):
        omega_sq = ref_allocate(al, f, tau)[0]
    else:
        omega_sq = np.maximum(np.linalg.pinv(al.effectiveness) @ np.r_[f, tau], 0.0)
    omega = np.sqrt(omega_sq)
    m = ctrl.motor
    if m.instantaneous:
        pred = omega
        realised = al.effectiveness @ omega_sq if isinstance(al, Allocator) else np.r_[f, tau]
    else:
        def lag(h):
            a = np.where(omega >= st.rotor_omega_pred_rad_s, math.exp(-h / m.tau_up_s),
                         math.exp(-h / m.tau_down_s))
            return omega + (st.rotor_omega_pred_rad_s - omega) * a
        pred, mid = lag(dt), lag(0.5 * dt)
        w0 = st.rotor_omega_pred_rad_s
        realised = al.effectiveness @ ((w0 * w0 + 4.0 * mid * mid + pred * pred) / 6.0)
    return {
        "z_p": z_p, "d_p": d_p, "u": u, "f": f, "euler_d": euler_d, "z_eta": z_eta,
        "d_eta": d_eta, "cf_x": cf_x, "tau": tau, "omega": omega, "pred": pred,
        "realised": realised,
    }


# ---------------------------------------------------------------- random inputs

def random_case(rng, strong: bool):
    """A random estimate, reference and controller state; ``strong`` reaches the limits."""
    s = 3.0 if strong else 0.3
    est = StateEstimate(
        0.0, rng.normal(0, s, 3), rng.normal(0, s, 3),
        np.r_[rng.normal(0, 0.3 * s, 2), rng.uniform(-math.pi, math.pi)],
        rng.normal(0, s, 3),
    )
    ref = TrajectoryPoint(rng.normal(0, s, 3), rng.normal(0, s, 3), rng.normal(0, s, 3),
                          np.zeros(3), float(rng.uniform(-math.pi, math.pi)))
    eta_c = np.r_[rng.normal(0, 0.2, 2), rng.uniform(-math.pi, math.pi)]
    cf_x = np.array([eta_c, rng.normal(0, s, 3),
                     eta_c + rng.normal(0, 0.05, 3) + [0, 0, 2 * math.pi * rng.integers(-1, 2)]])
    pos = PositionLoopState(rng.normal(0, 10 * s, 3), est.vel_ned_m_s + rng.normal(0, 0.1, 3),
                            np.r_[rng.normal(0, 2 * s, 2), VEH.mass_kg * G + rng.normal(0, s)])
    att = AttitudeLoopState(rng.normal(0, 100 * s, 3),
                            est.omega_frd_rad_s + rng.normal(0, 0.1, 3), cf_x)
    rotors = rng.uniform(AF.omega_min_rad_s, AF.omega_max_rad_s, AF.n_rotors)
    st = NdobState(pos, att, rotors, float(VEH.mass_kg * G * rng.uniform(0.5, 1.5)),
                   rng.normal(0, 0.3 * s, 3), rng.normal(0, 0.3 * s, 3))
    return est, ref, st


def close(a, b):
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), **TOL)


# ---------------------------------------------------------------- tests

def test_allocate_matches_vectorised_reference_in_every_branch():
    al = allocator(AF)
    rng = np.random.default_rng(11)
    seen = set()
    for i in range(3000):
        f = float(rng.uniform(-10.0, 45.0))
        tq = rng.normal(0.0, [0.05, 0.05, 0.01] if i % 2 else [1.5, 1.5, 0.3])
        a = al.allocate(f, tq)
        omega_sq, lam, rp_scale, shifted, base = ref_allocate(al, f, tq)
        close(a.omega_rad_s, np.sqrt(omega_sq))
        close(a.achieved.thrust_n, (al.effectiveness @ omega_sq)[0])
        close(a.achieved.torque_frd_nm, (al.effectiveness @ omega_sq)[1:])
        assert a.yaw_scale == pytest.approx(lam, rel=1e-12, abs=1e-12)
        assert a.rp_scale == pytest.approx(rp_scale, rel=1e-12)
        assert a.thrust_shifted == (not math.isclose(shifted, base, rel_tol=1e-12,
                                                     abs_tol=1e-9))
        seen.add((lam == 1.0, rp_scale == 1.0, a.thrust_shifted))
    assert len(seen) >= 4  # the saturation branches were all reached


def test_unlimited_allocator_passes_the_wrench_through():
    al = UnlimitedAllocator(AF.effectiveness)
    a = al.allocate(15.0, [0.1, -0.2, 0.03])
    assert a.achieved.thrust_n == 15.0
    np.testing.assert_array_equal(a.achieved.torque_frd_nm, [0.1, -0.2, 0.03])
    close(a.omega_rad_s, np.sqrt(np.maximum(np.linalg.pinv(AF.effectiveness)
                                            @ [15.0, 0.1, -0.2, 0.03], 0.0)))


def test_command_filter_matches_reference_across_wraps():
    cf = CommandFilter(50.0, 1.0, DT)
    rng = np.random.default_rng(5)
    for _ in range(500):
        x = rng.normal(0, 2.0, (3, 3))
        x[2] += 2 * math.pi * rng.integers(-2, 3, 3)  # inputs a turn (or two) away
        eta_d = rng.uniform(-4.0, 4.0, 3)
        x_new, acc = cf.step(x, eta_d)
        x_ref, acc_ref = ref_filter_step(cf, x, eta_d)
        close(x_new, x_ref)
        close(acc, acc_ref)


@pytest.mark.parametrize("strong", [False, True])
def test_position_and_attitude_steps_match_reference(strong):
    g = NdobGains(dp_max=2.0 if strong else 20.0, deta_max=50.0 if strong else 200.0)
    cf = CommandFilter(g.cf_wn, g.cf_zeta, DT)
    rng = np.random.default_rng(7 + strong)
    for _ in range(300):
        est, ref, st = random_case(rng, strong)
        u_app = st.pos.u_prev_ned_n
        p_st, p_out = position_step(st.pos, est, ref, u_app, DT, g, VEH)
        z_p, d, u, f, euler_d, z1, z2 = ref_position(st.pos, est, ref, u_app, DT, g, VEH)
        for got, want in [(p_st.z_p, z_p), (p_out.d_p_hat_m_s2, d), (p_out.u_ned_n, u),
                          (p_st.u_prev_ned_n, u), (p_out.thrust_n, f),
                          (p_out.euler_d_rad, euler_d), (p_out.z1_m, z1), (p_out.z2_m_s, z2),
                          (p_st.vel_prev_ned_m_s, est.vel_ned_m_s)]:
            close(got, want)
        tau_app = st.torque_applied_frd_nm
        a_st, a_out = attitude_step(st.att, est, euler_d, tau_app, DT, g, VEH, cf)
        z_eta, d_eta, cf_x, acc, tau, zeta1 = ref_attitude(st.att, est, euler_d, tau_app, DT,
                                                           g, VEH, cf)
        for got, want in [(a_st.z_eta, z_eta), (a_out.d_eta_hat_rad_s2, d_eta),
                          (a_st.cf_x, cf_x), (a_out.euler_c_rad, cf_x[0]),
                          (a_out.euler_rate_c_rad_s, cf_x[1]), (a_out.euler_acc_c_rad_s2, acc),
                          (a_out.torque_frd_nm, tau), (a_out.zeta1_rad, zeta1)]:
            close(got, want)


@pytest.mark.parametrize("feed", [0, 1, 2])
@pytest.mark.parametrize("actuators", ["rotors", "ideal"])
def test_ndob_controller_step_matches_reference(feed, actuators):
    g = NdobGains(obs_feed=feed, dp_max=3.0)
    ctrl = NdobController(g, VEH, allocator(AF, actuators), motor_model(AF, actuators), DT)
    rng = np.random.default_rng(17 + feed)
    for i in range(200):
        est, ref, st = random_case(rng, strong=i % 3 == 0)
        new, out = ctrl.step(st, est, ref, DT)
        want = ref_ndob_step(ctrl, st, est, ref, DT)
        close(new.pos.z_p, want["z_p"])
        close(out.d_p_hat_m_s2, want["d_p"])
        close(new.pos.u_prev_ned_n, want["u"])
        close(out.requested.thrust_n, want["f"])
        close(out.euler_sp_rad, want["euler_d"])
        close(new.att.z_eta, want["z_eta"])
        close(out.d_eta_hat_rad_s2, want["d_eta"])
        close(new.att.cf_x, want["cf_x"])
        close(out.requested.torque_frd_nm, want["tau"])
        close(new.torque_requested_frd_nm, want["tau"])
        close(out.command.rotor_omega_rad_s, want["omega"])
        close(new.rotor_omega_pred_rad_s, want["pred"])
        close(new.thrust_applied_n, want["realised"][0])
        close(new.torque_applied_frd_nm, want["realised"][1:])


def test_ndob_step_at_another_dt_uses_that_dt():
    ctrl = NdobController(NdobGains(), VEH, allocator(AF), motor_model(AF, "rotors"), DT)
    rng = np.random.default_rng(3)
    est, ref, st = random_case(rng, strong=False)
    new, _ = ctrl.step(st, est, ref, 2 * DT)
    want = ref_ndob_step(ctrl, st, est, ref, 2 * DT)
    close(new.pos.z_p, want["z_p"])
    close(new.att.z_eta, want["z_eta"])
    close(new.rotor_omega_pred_rad_s, want["pred"])


def test_ndob_step_names_the_non_finite_input():
    ctrl = NdobController(NdobGains(), VEH, allocator(AF), motor_model(AF, "rotors"), DT)
    est, ref, st = random_case(np.random.default_rng(1), strong=False)
    for bad in (StateEstimate(0.0, est.pos_ned_m, est.vel_ned_m_s, est.euler_rad,
                              np.array([0.0, math.inf, 0.0])),
                StateEstimate(0.0, est.pos_ned_m, np.array([math.nan, 0, 0]), est.euler_rad,
                              est.omega_frd_rad_s)):
        with pytest.raises(ValueError, match="non-finite"):
            ctrl.step(st, bad, ref, DT)
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.step(st, est, TrajectoryPoint(ref.pos_ned_m, ref.vel_ned_m_s, ref.acc_ned_m_s2,
                                           ref.jerk_ned_m_s3, math.nan), DT)


def test_motor_coefficients_match_predict():
    mm = MotorModel(0.025, 0.04)
    w0 = np.array([500.0, 800.0, 300.0, 300.0])
    cmd = np.array([800.0, 500.0, 300.0, 200.0])
    a_up, a_dn = mm.coefficients(0.01)
    a = np.where(cmd >= w0, a_up, a_dn)
    np.testing.assert_array_equal(cmd + (w0 - cmd) * a, mm.predict(w0, cmd, 0.01))


def test_clamp_and_wrap_are_the_builtin_and_numpy_expressions():
    vals = [-2.0, -1.0, -0.0, 0.0, 0.5, 1.0, 3.0, math.inf, -math.inf]
    for x in vals:
        for lo, hi in [(-1.0, 1.0), (-0.0, 0.0), (0.0, 2.0)]:
            assert math.copysign(1, _clamp(x, lo, hi)) == math.copysign(1, min(max(x, lo), hi))
            assert _clamp(x, lo, hi) == min(max(x, lo), hi)
    assert math.isnan(_clamp(math.nan, -1.0, 1.0))
    xs = np.random.default_rng(2).uniform(-40.0, 40.0, 2000)
    np.testing.assert_array_equal([wrap_pi(float(x)) for x in xs], wrap_pi(xs))
    assert wrap_pi(math.pi) == math.pi and wrap_pi(-math.pi) == math.pi


def test_body_z_is_the_third_column_of_the_rotation():
    for eta in np.random.default_rng(8).uniform(-3.2, 3.2, (200, 3)):
        np.testing.assert_array_equal(body_z_ned(eta), euler_to_rotation(eta)[:, 2])


def test_pid_controller_step_matches_cascade_plus_allocation():
    gains = PidGains()
    al = allocator(AF)
    ctrl = PidController(gains, VEH, al)
    rng = np.random.default_rng(23)
    st = PidState()
    for i in range(300):
        est, ref, _ = random_case(rng, strong=i % 4 == 0)
        new, out = ctrl.step(st, est, ref, DT)
        want_st, want = pid_cascade_step(st, est, ref, DT, gains, VEH)
        a = al.allocate(want.thrust_n, want.torque_frd_nm)
        sat = tuple(int(np.sign(r - q)) if abs(r - q) > ctrl.sat_tol_nm else 0
                    for r, q in zip(want.torque_frd_nm, a.achieved.torque_frd_nm, strict=True))
        assert new.torque_saturation == sat
        assert new.vel == want_st.vel and new.rate == want_st.rate
        np.testing.assert_array_equal(out.command.rotor_omega_rad_s, a.omega_rad_s)
        np.testing.assert_array_equal(out.requested.torque_frd_nm, want.torque_frd_nm)
        st = new


def test_pid_thrust_limits_follow_the_gains_object():
    est, ref, _ = random_case(np.random.default_rng(4), strong=True)
    lo = pid_cascade_step(PidState(), est, ref, DT, PidGains(thr_max=0.5), VEH)[1]
    hi = pid_cascade_step(PidState(), est, ref, DT, PidGains(thr_max=1.0), VEH)[1]
    assert lo.thrust_n <= 0.5 * VEH.max_thrust_n + 1e-9
    assert hi.thrust_n >= lo.thrust_n


def test_ekf_jacobian_follows_a_change_of_step_length():
    """F's dt-dependent block scale is refreshed by set_dt: a filter that switched dt gives the
    same x and F as a fresh one."""
    cfg = EkfConfig()
    rng = np.random.default_rng(9)
    x = np.r_[rng.normal(0, 1, 6), rng.normal(0, 0.2, 3), rng.normal(0, 1, 15)]
    u = np.array([0.3, -0.2, -9.7])
    a, b = _Filter(cfg), _Filter(cfg)
    a.set_dt(0.004)
    a.x = x
    a.predict_x(u)
    a.set_dt(0.0025)
    a.x = x
    a.predict_x(u)
    b.set_dt(0.0025)
    b.x = x
    b.predict_x(u)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.F, b.F)
    assert np.count_nonzero(b.F[0:6, 6:18]) > 30
