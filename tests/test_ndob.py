"""NDOB cascade: observers, closed-loop error dynamics on the ideal model, attitude extraction."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from companion.airframe import allocator, load_airframe, motor_model, vehicle_model
from companion.control.ndob import (
    CommandFilter,
    NdobController,
    NdobGains,
    attitude_init,
    attitude_step,
    limit_thrust_vector,
    position_init,
    position_step,
    thrust_vector_to_attitude,
)
from companion.geometry import GRAVITY_M_S2, euler_to_rotation
from companion.types import StateEstimate, TrajectoryPoint

AF = load_airframe("octo_x")
VEH = vehicle_model(AF)
G = GRAVITY_M_S2
E3 = np.array([0.0, 0.0, 1.0])


def est(p=(0, 0, 0), v=(0, 0, 0), eta=(0, 0, 0), w=(0, 0, 0), t=0.0):
    return StateEstimate(t, np.array(p, float), np.array(v, float), np.array(eta, float),
                         np.array(w, float))


def ref_at(p=(0, 0, 0), v=(0, 0, 0), a=(0, 0, 0), yaw=0.0):
    z = np.zeros(3)
    return TrajectoryPoint(np.array(p, float), np.array(v, float), np.array(a, float), z, yaw)


def test_position_observer_converges_with_time_constant_1_over_kp():
    """Constant d, constant u: d̂(t) = d (1 − e^{−k_p t})."""
    gains = NdobGains(kp=10.0)
    d = np.array([0.7, -0.4, 1.2])
    dt = 0.004
    u = np.array([0.3, -0.2, VEH.mass_kg * G])
    acc = G * E3 - u / VEH.mass_kg + d  # constant: v is exactly linear in t
    st = position_init(gains, est(), VEH)
    for k in range(1, 101):
        v = acc * k * dt
        st, out = position_step(st, est(v=v), ref_at(), u, dt, gains, VEH)
        expected = d * (1.0 - math.exp(-gains.kp * k * dt))
        np.testing.assert_allclose(out.d_p_hat_m_s2, expected, atol=1e-12 + 1e-9 * k)


def test_attitude_observer_converges_with_time_constant_1_over_keta():
    gains = NdobGains(keta=30.0)
    d = np.array([2.0, -1.0, 0.5])  # rad/s²
    tau = np.array([0.01, 0.02, -0.005])
    acc = tau / VEH.inertia_kg_m2 + d
    dt = 0.004
    cf = CommandFilter(gains.cf_wn, gains.cf_zeta, dt)
    st = attitude_init(gains, est(), np.zeros(3))
    for k in range(1, 60):
        w = acc * k * dt
        st, out = attitude_step(st, est(w=w), np.zeros(3), tau, dt, gains, VEH, cf)
        expected = d * (1.0 - math.exp(-gains.keta * k * dt))
        np.testing.assert_allclose(out.d_eta_hat_rad_s2, expected, atol=1e-9 * k)


def test_position_error_dynamics_match_closed_form_on_ideal_model():
    """On v̇ = g e3 − u/m + d (u applied exactly), z obeys ż1 = −K1 z1 + z2,
    ż2 = −z1 − K2 z2 + d̃ with d̃̇ = −K_p d̃ for constant d."""
    gains = NdobGains(k1=2.0, k2=3.0, kp=8.0, dp_max=0.0, tilt_max_deg=80.0)
    veh = type(VEH).from_numbers(VEH.mass_kg, VEH.inertia_kg_m2, 1e4, 0.0)
    d = np.array([0.5, -0.3, 0.8])
    p0 = np.array([0.3, -0.2, 0.1])
    dt = 1e-4
    n = 20000
    p, v = p0.copy(), np.zeros(3)
    st = position_init(gains, est(p=p, v=v), veh)
    u_prev = np.array([0, 0, veh.mass_kg * G])
    zs = []
    for _ in range(n):
        st, out = position_step(st, est(p=p, v=v), ref_at(), u_prev, dt, gains, veh)
        u_prev = out.u_ned_n
        a = G * E3 - u_prev / veh.mass_kg + d
        p = p + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
        zs.append(out.z1_m)
    # Closed form: linear system in (z1, z2, d̃) per axis.
    k1, k2, kp = gains.k1, gains.k2, gains.kp
    a_mat = np.array([[-k1, 1.0, 0.0], [-1.0, -k2, 1.0], [0.0, 0.0, -kp]])
    t_end = (n - 1) * dt
    for axis in range(3):
        x0 = [p0[axis], k1 * p0[axis], d[axis]]
        sol = solve_ivp(lambda t, x: a_mat @ x, (0, t_end), x0, t_eval=np.arange(n) * dt,
                        rtol=1e-10, atol=1e-12)
        z1_sim = np.array(zs)[:, axis]
        np.testing.assert_allclose(z1_sim, sol.y[0], atol=2e-3 * max(abs(p0[axis]), 0.1))


def test_attitude_error_dynamics_match_closed_form():
    """On the paper's simplified rotation (η̇ = ω, J ω̇ = τ + J d), constant η_d at rest in the
    filter: ζ̇1 = −K3 ζ1 + ζ2, ζ̇2 = −ζ1 − K4 ζ2 + d̃."""
    gains = NdobGains(k3=6.0, k4=5.0, keta=20.0, deta_max=0.0)
    dt = 1e-4
    cf = CommandFilter(gains.cf_wn, gains.cf_zeta, dt)
    eta_d = np.array([0.1, -0.05, 0.2])
    d = np.array([3.0, -2.0, 1.0])
    eta, w = np.zeros(3), np.zeros(3)
    st = attitude_init(gains, est(), eta_d)
    tau = np.zeros(3)
    z1 = []
    n = 15000
    for _ in range(n):
        st, out = attitude_step(st, est(eta=eta, w=w), eta_d, tau, dt, gains, VEH, cf)
        tau = out.torque_frd_nm
        acc = tau / VEH.inertia_kg_m2 + d
        eta = eta + w * dt + 0.5 * acc * dt * dt
        w = w + acc * dt
        z1.append(out.zeta1_rad)
    k3, k4, ke = gains.k3, gains.k4, gains.keta
    a_mat = np.array([[-k3, 1.0, 0.0], [-1.0, -k4, 1.0], [0.0, 0.0, -ke]])
    for axis in range(3):
        x0 = [-eta_d[axis], -k3 * eta_d[axis], d[axis]]
        sol = solve_ivp(lambda t, x: a_mat @ x, (0, (n - 1) * dt), x0, t_eval=np.arange(n) * dt,
                        rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.array(z1)[:, axis], sol.y[0], atol=3e-3 * abs(eta_d[axis]))


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5, math.pi])
def test_attitude_extraction_reproduces_thrust_vector(yaw):
    rng = np.random.default_rng(3)
    for _ in range(50):
        u = rng.normal(size=3) * np.array([4, 4, 2])
        u[2] = abs(u[2]) + 5.0
        f, eta = thrust_vector_to_attitude(u, yaw)
        np.testing.assert_allclose(f * euler_to_rotation(eta)[:, 2], u, atol=1e-12)
        assert eta[2] == yaw


def test_thrust_vector_limits_handle_downward_and_tilt():
    tilt = math.radians(30)
    u = limit_thrust_vector(np.array([10.0, 0.0, -3.0]), tilt, 2.0, 20.0)
    assert u[2] > 0
    assert math.atan2(math.hypot(u[0], u[1]), u[2]) <= tilt + 1e-12
    u = limit_thrust_vector(np.array([0.0, 30.0, 30.0]), math.radians(60), 0.0, 20.0)
    assert np.linalg.norm(u) <= 20.0 + 1e-12
    np.testing.assert_allclose(
        limit_thrust_vector(np.array([1.0, 2.0, 10.0]), tilt, 0.0, 20.0), [1, 2, 10]
    )


def test_command_filter_tracks_ramp_with_known_lag():
    wn, zeta, dt = 40.0, 1.0, 0.004
    cf = CommandFilter(wn, zeta, dt)
    x = cf.initial(np.zeros(3))
    rate = np.array([0.5, -0.3, 0.2])
    for k in range(1, 500):
        x, acc = cf.step(x, rate * k * dt)
    # steady ramp: lag = 2ζ/ωn, rate matched, acceleration → 0
    np.testing.assert_allclose(x[1], rate, rtol=1e-9)
    np.testing.assert_allclose(rate * 499 * dt - x[0], rate * 2 * zeta / wn, rtol=0.05)
    np.testing.assert_allclose(acc, 0.0, atol=1e-8)


def test_cascade_hover_is_equilibrium_and_rejects_nan():
    ctrl = NdobController(NdobGains(), VEH, allocator(AF), motor_model(AF, "rotors"), 0.004)
    e = est(p=(0, 0, -5))
    st = ctrl.init(e)
    for _ in range(10):
        st, out = ctrl.step(st, e, ref_at(p=(0, 0, -5)), 0.004)
    np.testing.assert_allclose(out.command.wrench.thrust_n, VEH.mass_kg * G, rtol=1e-9)
    np.testing.assert_allclose(out.command.wrench.torque_frd_nm, 0.0, atol=1e-9)
    np.testing.assert_allclose(out.command.rotor_omega_rad_s, AF.hover_omega_rad_s, rtol=1e-9)
    bad = est(p=(0, float("nan"), -5))
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.step(st, bad, ref_at(p=(0, 0, -5)), 0.004)
