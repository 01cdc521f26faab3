"""Cascade PID (companion.control.pid): closed-form checks per loop, then a closed loop."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from companion.control.pid import (
    PidController,
    PidGains,
    PidState,
    RateLoopState,
    VelocityLoopState,
    _bodyz_to_quat,
    acceleration_to_thrust,
    attitude_rate_step,
    attitude_step,
    pid_cascade_step,
    position_step,
    rate_step,
    velocity_step,
)
from companion.control.vehicle import VehicleModel
from companion.geometry import (
    GRAVITY_M_S2,
    euler_to_quat,
    quat_to_euler,
    quat_to_rotation,
)
from companion.params import ConfigError, specs
from companion.types import StateEstimate, TrajectoryPoint, WrenchCommand

G = GRAVITY_M_S2
J = np.array([0.0098, 0.0092, 0.0179])
M = 1.117
DT = 0.004
VEH = VehicleModel.from_numbers(M, J, 24.1, 0.0, source="test")
GAINS = PidGains()
Z3 = np.zeros(3)
Q_LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def _est(pos=Z3, vel=Z3, euler=Z3, omega=Z3, t=0.0) -> StateEstimate:
    return StateEstimate(t, np.array(pos, float), np.array(vel, float), np.array(euler, float),
                         np.array(omega, float))


def _ref(pos=Z3, vel=Z3, acc=Z3, yaw=0.0, yaw_rate=0.0) -> TrajectoryPoint:
    return TrajectoryPoint(np.array(pos, float), np.array(vel, float), np.array(acc, float),
                           np.zeros(3), yaw, yaw_rate)


# --- parameters and vehicle ---------------------------------------------------------------


def test_params_are_px4_named_unique_and_short():
    names = [s.name for s in specs(PidGains)]
    assert len(names) == len(set(names))
    assert all(len(n) <= 16 for n in names)
    p = GAINS.as_params()
    assert p["MPC_XY_P"] == 0.95 and p["MPC_Z_VEL_P_ACC"] == 4.0 and p["MPC_TILT_MAX"] == 35.0
    assert p["MC_ROLL_P"] == 6.5 and p["MC_YAW_WEIGHT"] == 0.4 and p["MC_ROLLRATE_MAX"] == 220.0
    assert GAINS.with_param("MPC_XY_P", 2.0).xy_p == 2.0
    with pytest.raises(ConfigError, match="MPC_TILT_MAX"):
        GAINS.with_param("MPC_TILT_MAX", 95.0)


def test_vehicle_model_validates():
    assert VEH.jx == 0.0098 and VEH.hover_thrust_n == pytest.approx(M * G)
    with pytest.raises(ConfigError, match="inertia_kg_m2"):
        VehicleModel.from_numbers(M, [0.01, 0.01], 24.1)
    with pytest.raises(ConfigError, match="cannot lift"):
        VehicleModel.from_numbers(M, J, 5.0)
    with pytest.raises(ConfigError, match="min_thrust_n"):
        VehicleModel.from_numbers(M, J, 24.1, 30.0)


# --- whole cascade: hover -------------------------------------------------------------------


def test_hover_at_reference_gives_weight_no_torque_level_setpoint():
    state = PidState()
    est, ref = _est(pos=[1.0, -2.0, -3.0]), _ref(pos=[1.0, -2.0, -3.0])
    for _ in range(3):  # also once the D terms have a previous sample
        state, out = pid_cascade_step(state, est, ref, DT, GAINS, VEH)
        assert out.thrust_n == pytest.approx(M * G, rel=1e-12)
        np.testing.assert_allclose(out.torque_frd_nm, 0.0, atol=1e-12)
        np.testing.assert_allclose(out.euler_sp_rad, 0.0, atol=1e-12)
        np.testing.assert_allclose(out.q_sp_wxyz, Q_LEVEL, atol=1e-12)
        np.testing.assert_allclose(out.rate_sp_frd_rad_s, 0.0, atol=1e-12)
        assert out.thrust_saturation == 0
    for a in (out.torque_frd_nm, out.euler_sp_rad, out.rate_sp_frd_rad_s, out.acc_sp_ned_m_s2):
        assert a.shape == (3,) and a.dtype == np.float64
    assert out.q_sp_wxyz.shape == (4,)


def test_hover_keeps_reference_yaw():
    _, out = pid_cascade_step(PidState(), _est(euler=[0, 0, 2.0]), _ref(yaw=2.0), DT, GAINS, VEH)
    np.testing.assert_allclose(out.euler_sp_rad, [0.0, 0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(out.torque_frd_nm, 0.0, atol=1e-12)


# --- acceleration -> thrust and attitude ----------------------------------------------------


@pytest.mark.parametrize("a", [0.5, 3.0, 6.0])
def test_north_acceleration_pitches_nose_down(a):
    sp = acceleration_to_thrust(np.array([a, 0.0, 0.0]), 0.0, GAINS, VEH)
    roll, pitch, yaw = quat_to_euler(sp.q_sp_wxyz)
    assert pitch < 0.0 and math.tan(-pitch) == pytest.approx(a / G, rel=1e-12)
    assert roll == pytest.approx(0.0, abs=1e-12) and yaw == pytest.approx(0.0, abs=1e-12)
    assert sp.thrust_n == pytest.approx(M * math.hypot(a, G), rel=1e-12)
    np.testing.assert_allclose(sp.acc_achieved_ned_m_s2, [a, 0.0, 0.0], atol=1e-12)
    # The quaternion's body z is the reported thrust axis.
    np.testing.assert_allclose(quat_to_rotation(sp.q_sp_wxyz)[:, 2], sp.body_z_ned, atol=1e-12)


def test_east_acceleration_rolls_right_and_heading_is_respected():
    sp = acceleration_to_thrust(np.array([0.0, 2.0, 0.0]), 0.0, GAINS, VEH)
    roll, pitch, _ = quat_to_euler(sp.q_sp_wxyz)
    assert roll > 0.0 and math.tan(roll) == pytest.approx(2.0 / G, rel=1e-12)
    assert pitch == pytest.approx(0.0, abs=1e-12)
    # Nose east, accelerate north (to the left): roll left; the heading is the setpoint.
    sp = acceleration_to_thrust(np.array([2.0, 0.0, 0.0]), math.pi / 2, GAINS, VEH)
    roll, pitch, yaw = quat_to_euler(sp.q_sp_wxyz)
    assert roll == pytest.approx(-math.atan(2.0 / G), rel=1e-9)
    assert pitch == pytest.approx(0.0, abs=1e-9) and yaw == pytest.approx(math.pi / 2)


def test_tilt_limit_clamps_and_keeps_vertical():
    a = np.array([-30.0, -30.0, 0.0])  # far beyond 35° (south-west)
    sp = acceleration_to_thrust(a, 0.0, GAINS, VEH)
    tilt = math.acos(sp.body_z_ned[2])
    assert sp.tilt_limited and tilt == pytest.approx(math.radians(GAINS.tilt_max_deg), rel=1e-12)
    assert sp.body_z_ned[0] == pytest.approx(sp.body_z_ned[1])  # direction kept
    assert sp.body_z_ned[0] > 0.0  # accelerate south-west: body z leans north-east
    assert sp.acc_achieved_ned_m_s2[2] == pytest.approx(0.0, abs=1e-12)  # altitude held
    assert sp.thrust_n == pytest.approx(M * G / math.cos(math.radians(35.0)), rel=1e-12)


def test_collective_thrust_limits():
    up = acceleration_to_thrust(np.array([0.0, 0.0, -30.0]), 0.0, GAINS, VEH)
    assert up.saturation == 1 and up.thrust_n == pytest.approx(VEH.max_thrust_n)
    down = acceleration_to_thrust(np.array([1.0, 0.0, 2.0 * G]), 0.0, GAINS, VEH)
    assert down.saturation == -1
    assert down.thrust_n == pytest.approx(GAINS.thr_min * VEH.max_thrust_n)
    with pytest.raises(ConfigError, match="MPC_THR_MIN"):
        acceleration_to_thrust(Z3, 0.0, dataclasses.replace(GAINS, thr_min=0.6, thr_max=0.5),
                               VEH)


# --- position loop --------------------------------------------------------------------------


def test_position_p_and_velocity_limits():
    v = position_step(np.array([0.1, -0.2, 0.3]), Z3, Z3, GAINS)
    np.testing.assert_allclose(v, [0.095, -0.19, 0.3], rtol=1e-12)
    v = position_step(np.array([100.0, 100.0, 0.0]), Z3, Z3, GAINS)
    assert np.hypot(v[0], v[1]) == pytest.approx(GAINS.xy_vel_max_m_s) and v[0] == v[1]
    # Feedforward keeps priority: east ff intact, the P part is what gets cut.
    v = position_step(np.array([100.0, 0.0, 0.0]), Z3, np.array([0.0, 5.0, 0.0]), GAINS)
    assert v[1] == pytest.approx(5.0) and np.hypot(v[0], v[1]) == pytest.approx(12.0)
    v = position_step(Z3, Z3, np.array([0.0, 30.0, 0.0]), GAINS)
    np.testing.assert_allclose(v, [0.0, 12.0, 0.0])
    assert position_step(np.array([0, 0, -50.0]), Z3, Z3, GAINS)[2] == -GAINS.z_vel_max_up_m_s
    assert position_step(np.array([0, 0, 50.0]), Z3, Z3, GAINS)[2] == GAINS.z_vel_max_dn_m_s


# --- velocity loop --------------------------------------------------------------------------


def test_velocity_pid_closed_form_and_d_on_measurement():
    st = VelocityLoopState()
    st, a = velocity_step(st, np.array([1.0, 0.0, -0.5]), Z3, np.array([0.1, 0, 0]), DT,
                          GAINS, VEH)
    np.testing.assert_allclose(a, [1.8 + 0.1, 0.0, -2.0], rtol=1e-12)  # first step: no D
    np.testing.assert_allclose(st.int_acc_ned_m_s2, [0.4 * DT, 0.0, -1.0 * DT], rtol=1e-12)
    # Setpoint jumps, measurement constant: D on measurement gives no kick.
    st2, a2 = velocity_step(st, np.array([3.0, 0.0, -0.5]), Z3, Z3, DT, GAINS, VEH)
    assert a2[0] == pytest.approx(1.8 * 3.0 + 0.4 * DT)
    # Measured velocity rises: the D term opposes it (filtered: a fraction of D·Δv/dt).
    _, a3 = velocity_step(st, np.array([1.0, 0.0, -0.5]), np.array([0.04, 0, 0]), Z3, DT,
                          GAINS, VEH)
    alpha = DT / (DT + 1.0 / (2 * math.pi * GAINS.vel_d_lp_hz))
    expect = 1.8 * 0.96 + 0.4 * DT - 0.2 * alpha * 0.04 / DT
    assert a3[0] == pytest.approx(expect, rel=1e-12)


def test_velocity_integrator_stops_growing_when_thrust_saturated():
    st = VelocityLoopState()
    climb_fast = np.array([0.0, 0.0, -5.0])  # P alone asks −20 m/s²: beyond T_max
    for _ in range(500):
        st, a = velocity_step(st, climb_fast, Z3, Z3, DT, GAINS, VEH)
    assert acceleration_to_thrust(a, 0.0, GAINS, VEH).saturation == 1
    assert st.int_acc_ned_m_s2[2] == 0.0
    st = VelocityLoopState()  # same time, unsaturated: it does grow
    for _ in range(500):
        st, _ = velocity_step(st, np.array([0.0, 0.0, -0.5]), Z3, Z3, DT, GAINS, VEH)
    assert st.int_acc_ned_m_s2[2] == pytest.approx(-GAINS.z_vel_i * 0.5 * 500 * DT)
    st = VelocityLoopState()  # at minimum thrust, descending harder does not wind up either
    veh = VehicleModel.from_numbers(M, J, 24.1, 10.0)
    for _ in range(500):
        st, _ = velocity_step(st, np.array([0.0, 0.0, 1.5]), Z3, Z3, DT, GAINS, veh)
    assert st.int_acc_ned_m_s2[2] == 0.0


def test_velocity_integrator_bounded_when_tilt_limited():
    st = VelocityLoopState()
    ki, e, t = GAINS.xy_vel_i, 10.0, 10.0  # plain integration would reach 40 m/s² (clamp 7)
    for _ in range(int(t / DT)):
        st, _ = velocity_step(st, np.array([e, 0.0, 0.0]), Z3, Z3, DT, GAINS, VEH)
    a_lim = G * math.tan(math.radians(GAINS.tilt_max_deg))
    # Tracking anti-windup equilibrium: I = a_lim − P e / 2 (bleeds instead of winding up).
    assert st.int_acc_ned_m_s2[0] == pytest.approx(a_lim - GAINS.xy_vel_p * e / 2, abs=0.05)
    assert abs(st.int_acc_ned_m_s2[0]) < 0.5 * min(ki * e * t, GAINS.xy_vel_i_lim_m_s2)


# --- attitude loop --------------------------------------------------------------------------


@pytest.mark.parametrize("e", [0.01, 0.2])
def test_roll_error_gives_roll_rate_of_right_sign(e):
    w = attitude_step(Q_LEVEL, euler_to_quat(np.array([e, 0, 0])), GAINS)
    np.testing.assert_allclose(w, [GAINS.roll_p * 2 * math.sin(e / 2), 0, 0], atol=1e-12)
    w = attitude_step(euler_to_quat(np.array([e, 0, 0])), Q_LEVEL, GAINS)  # rolled right
    assert w[0] == pytest.approx(-GAINS.roll_p * 2 * math.sin(e / 2), rel=1e-12)
    w = attitude_step(Q_LEVEL, euler_to_quat(np.array([0, -e, 0])), GAINS)  # nose down
    assert w[1] == pytest.approx(-GAINS.pitch_p * 2 * math.sin(e / 2), rel=1e-12)


@pytest.mark.parametrize("psi", [0.01, 1.0])
def test_yaw_error_uses_yaw_weight(psi):
    w = attitude_step(Q_LEVEL, euler_to_quat(np.array([0, 0, psi])), GAINS)
    yw = GAINS.yaw_weight
    expect = GAINS.yaw_p / yw * 2 * math.sin(yw * psi / 2)  # → MC_YAW_P ψ for small ψ
    np.testing.assert_allclose(w, [0.0, 0.0, expect], atol=1e-12)
    if psi < 0.1:
        assert w[2] == pytest.approx(GAINS.yaw_p * psi, rel=1e-4)
    # Tilt first: with a large yaw error too, the roll demand is the pure-roll one.
    both = attitude_step(Q_LEVEL, euler_to_quat(np.array([0.1, 0, psi])), GAINS)
    roll_only = attitude_step(Q_LEVEL, euler_to_quat(np.array([0.1, 0, 0])), GAINS)
    assert np.hypot(both[0], both[1]) == pytest.approx(roll_only[0], rel=1e-6)
    # Zero weight: yaw is not corrected at all.
    w0 = attitude_step(Q_LEVEL, euler_to_quat(np.array([0, 0, psi])),
                       dataclasses.replace(GAINS, yaw_weight=0.0))
    np.testing.assert_allclose(w0, 0.0, atol=1e-12)


def test_attitude_rate_limits_and_yaw_rate_feedforward():
    w = attitude_step(Q_LEVEL, euler_to_quat(np.array([1.2, -1.2, 0])), GAINS)
    assert w[0] == pytest.approx(math.radians(220)) and w[1] == pytest.approx(-math.radians(220))
    q = euler_to_quat(np.array([0.3, 0.0, 0.5]))
    w = attitude_step(q, q, GAINS, yaw_rate_ff_rad_s=0.7)  # NED-z rate seen in FRD
    np.testing.assert_allclose(w, [0.0, 0.7 * math.sin(0.3), 0.7 * math.cos(0.3)], atol=1e-12)


# --- rate loop ------------------------------------------------------------------------------


def test_rate_p_only_gives_j_kp_error():
    g = dataclasses.replace(GAINS, roll_rate_i=0.0, pitch_rate_i=0.0, yaw_rate_i=0.0,
                            roll_rate_d=0.0, pitch_rate_d=0.0, yaw_rate_d=0.0)
    err = np.array([0.3, -0.2, 0.5])
    omega = np.array([0.1, 0.1, -0.1])
    st, out = rate_step(RateLoopState(), omega + err, omega, DT, g, VEH)
    kp = np.array([g.roll_rate_p, g.pitch_rate_p, g.yaw_rate_p])
    np.testing.assert_allclose(out.torque_frd_nm, J * kp * err, rtol=1e-12)
    np.testing.assert_allclose(out.ang_acc_sp_frd_rad_s2, kp * err, rtol=1e-12)
    _, out2 = rate_step(st, omega + err, omega, DT, g, VEH)  # no I, no D: same again
    np.testing.assert_allclose(out2.torque_frd_nm, out.torque_frd_nm, rtol=1e-12)
    # Gyroscopic compensation adds ω × Jω.
    _, out3 = rate_step(RateLoopState(), omega + err, omega, DT,
                        dataclasses.replace(g, gyro_comp=1), VEH)
    np.testing.assert_allclose(out3.torque_frd_nm - out.torque_frd_nm,
                               np.cross(omega, J * omega), atol=1e-15)


def test_rate_integrator_limits_and_saturation_freeze():
    st = RateLoopState()
    err = np.array([1.0, -1.0, 1.0])
    for _ in range(5000):
        st, _ = rate_step(st, err, Z3, DT, GAINS, VEH)
    np.testing.assert_allclose(st.int_acc_frd_rad_s2,
                               [GAINS.roll_int_lim, -GAINS.pitch_int_lim, GAINS.yaw_int_lim])
    st0 = RateLoopState()
    st1, _ = rate_step(st0, err, Z3, DT, GAINS, VEH, torque_saturation=(1, -1, -1))
    assert st1.int_acc_frd_rad_s2[:2] == (0.0, 0.0)  # saturated the way the error pushes
    assert st1.int_acc_frd_rad_s2[2] > 0.0  # saturated the other way: integrates


def test_attitude_rate_entry_clips_thrust():
    st, out = attitude_rate_step(RateLoopState(), Q_LEVEL, Z3, euler_to_quat(np.array([0.1, 0,
                                 0])), 100.0, DT, GAINS, VEH)
    assert out.thrust_n == VEH.max_thrust_n
    assert out.rate_sp_frd_rad_s[0] > 0.0 and out.torque_frd_nm[0] > 0.0


# --- robustness: bad input, purity ----------------------------------------------------------


@pytest.mark.parametrize("where", ["pos", "vel", "euler", "omega", "ref_pos", "ref_vel",
                                   "ref_acc", "yaw", "dt"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_input_raises(where, bad):
    est, ref, dt = _est(), _ref(), DT
    arr = np.array([0.0, bad, 0.0])
    if where in ("pos", "vel", "euler", "omega"):
        est = dataclasses.replace(est, **{f: arr for f in est.__dataclass_fields__
                                          if f.startswith(where)})
    elif where.startswith("ref_"):
        key = where[4:]
        ref = dataclasses.replace(ref, **{f: arr for f in ref.__dataclass_fields__
                                          if f.startswith(key)})
    elif where == "yaw":
        ref = dataclasses.replace(ref, yaw_rad=bad)
    else:
        dt = bad
    with pytest.raises(ValueError):
        pid_cascade_step(PidState(), est, ref, dt, GAINS, VEH)
    with pytest.raises(ValueError):
        rate_step(RateLoopState(), arr, Z3, DT, GAINS, VEH)
    with pytest.raises(ValueError):
        attitude_step(np.array([1.0, bad, 0, 0]), Q_LEVEL, GAINS)


def test_inputs_not_mutated_and_state_reused():
    est = _est(pos=[0.1, 0.2, -1.0], vel=[0.3, 0, 0], euler=[0.05, -0.02, 0.3],
               omega=[0.1, -0.2, 0.05])
    ref = _ref(pos=[1, 0, -2], vel=[0.5, 0, 0], acc=[0.1, 0, 0], yaw=0.2, yaw_rate=0.1)
    copies = [a.copy() for a in (est.pos_ned_m, est.vel_ned_m_s, est.euler_rad,
                                 est.omega_frd_rad_s, ref.pos_ned_m, ref.vel_ned_m_s)]
    s0 = PidState()
    s1, o1 = pid_cascade_step(s0, est, ref, DT, GAINS, VEH)
    _, o1b = pid_cascade_step(s0, est, ref, DT, GAINS, VEH)  # same inputs, same result
    np.testing.assert_array_equal(o1.torque_frd_nm, o1b.torque_frd_nm)
    assert s0 == PidState() and s1 != s0
    for c, a in zip(copies, (est.pos_ned_m, est.vel_ned_m_s, est.euler_rad,
                             est.omega_frd_rad_s, ref.pos_ned_m, ref.vel_ned_m_s), strict=True):
        np.testing.assert_array_equal(c, a)


def test_controller_wrapper_feeds_back_torque_saturation():
    class ClipYaw:  # fake allocator: yaw torque limited to ±0.01 N·m
        def allocate(self, thrust_n, torque):
            ach = np.array([torque[0], torque[1], np.clip(torque[2], -0.01, 0.01)])
            return type("A", (), {"omega_rad_s": np.full(8, 500.0),
                                  "achieved": WrenchCommand(thrust_n, ach)})()

    ctrl = PidController(GAINS, VEH, ClipYaw())
    st = ctrl.init(_est())
    st, out = ctrl.step(st, _est(), _ref(yaw=1.0), DT)
    assert st.torque_saturation == (0, 0, 1)
    assert out.requested.torque_frd_nm[2] > 0.01 and out.command.wrench.torque_frd_nm[2] == 0.01
    z_int = st.rate.int_acc_frd_rad_s2[2]
    st, _ = ctrl.step(st, _est(), _ref(yaw=1.0), DT)
    assert st.rate.int_acc_frd_rad_s2[2] == z_int  # frozen while saturated


# --- closed loop on an inline rigid body ----------------------------------------------------


def _fly(ref: TrajectoryPoint, t_end_s: float, dist_m_s2=Z3, gains=GAINS) -> np.ndarray:
    """Rigid body, ideal actuators, Euler steps of dt/2: returns (N, 4) [x, y, z, yaw]."""
    p, v, w = np.zeros(3), np.zeros(3), np.zeros(3)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    st, log, h = PidState(), [], DT / 2
    for k in range(int(round(t_end_s / DT))):
        st, out = pid_cascade_step(st, _est(p, v, quat_to_euler(q), w, k * DT), ref, DT,
                                   gains, VEH)
        for _ in range(2):
            acc = np.array([0, 0, G]) - out.thrust_n / M * quat_to_rotation(q)[:, 2] + dist_m_s2
            w_dot = (out.torque_frd_nm - np.cross(w, J * w)) / J
            qw, qx, qy, qz = q
            q_dot = 0.5 * np.array([-qx * w[0] - qy * w[1] - qz * w[2],
                                    qw * w[0] + qy * w[2] - qz * w[1],
                                    qw * w[1] - qx * w[2] + qz * w[0],
                                    qw * w[2] + qx * w[1] - qy * w[0]])
            p, v, w = p + h * v, v + h * acc, w + h * w_dot
            q = q + h * q_dot
            q = q / np.linalg.norm(q)
        log.append([*p, quat_to_euler(q)[2]])
    return np.array(log)


def _settling_time(x: np.ndarray, target: float, band: float) -> float:
    outside = np.nonzero(np.abs(x - target) > band)[0]
    return 0.0 if outside.size == 0 else (outside[-1] + 1) * DT


def test_closed_loop_position_step():
    log = _fly(_ref(pos=[1.0, 0.0, -1.0], yaw=0.5), 8.0)
    x, z, yaw = log[:, 0], -log[:, 2], log[:, 3]
    # PX4 defaults: horizontal ζ ≈ 0.7 outer pair plus the velocity integrator's slow pole.
    assert x.max() - 1.0 < 0.20
    assert _settling_time(x, 1.0, 0.05) < 4.5
    assert -z.min() < 0.05 and z.max() - 1.0 < 0.05  # vertical: no overshoot to speak of
    assert _settling_time(z, 1.0, 0.05) < 3.0
    assert _settling_time(yaw, 0.5, 0.025) < 3.0
    assert np.abs(log[:, 1]).max() < 0.01  # little cross-coupling into east (yaw turns)
    np.testing.assert_allclose(log[-1, :3], [1.0, 0.0, -1.0], atol=0.02)


def test_closed_loop_integral_removes_constant_disturbance():
    d = np.array([1.0, -1.0, 0.5])  # specific force, m/s²
    log = _fly(_ref(), 25.0, dist_m_s2=d)
    np.testing.assert_allclose(log[-1, :3], 0.0, atol=5e-3)
    # Without I the error settles at d / (K_pos K_vel) per axis (closed form).
    no_i = dataclasses.replace(GAINS, xy_vel_i=0.0, z_vel_i=0.0)
    log = _fly(_ref(), 12.0, dist_m_s2=d, gains=no_i)
    expect = d / np.array([GAINS.xy_p * GAINS.xy_vel_p, GAINS.xy_p * GAINS.xy_vel_p,
                           GAINS.z_p * GAINS.z_vel_p])
    np.testing.assert_allclose(log[-1, :3], expect, rtol=0.02)


# --- properties over random inputs ----------------------------------------------------------

_finite = hst.floats(-50.0, 50.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(hst.tuples(_finite, _finite, _finite), hst.floats(-10.0, 10.0))
def test_thrust_stage_respects_limits(acc, yaw):
    sp = acceleration_to_thrust(np.array(acc), yaw, GAINS, VEH)
    b = sp.body_z_ned
    assert np.linalg.norm(b) == pytest.approx(1.0)
    assert b[2] >= math.cos(math.radians(GAINS.tilt_max_deg)) - 1e-12
    assert GAINS.thr_min * VEH.max_thrust_n <= sp.thrust_n <= VEH.max_thrust_n
    np.testing.assert_allclose(quat_to_rotation(sp.q_sp_wxyz)[:, 2], b, atol=1e-9)
    assert np.all(np.isfinite(sp.q_sp_wxyz))


_angle = hst.floats(-math.pi, math.pi, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(hst.tuples(_angle, _angle, _angle), hst.tuples(_angle, _angle, _angle))
def test_attitude_loop_finite_and_limited(e_now, e_sp):
    w = attitude_step(euler_to_quat(np.array(e_now)), euler_to_quat(np.array(e_sp)), GAINS)
    lim = np.radians([GAINS.roll_rate_max_deg_s, GAINS.pitch_rate_max_deg_s,
                      GAINS.yaw_rate_max_deg_s])
    assert np.all(np.isfinite(w)) and np.all(np.abs(w) <= lim + 1e-12)


def test_attitude_loop_degenerate_cases():
    flipped = euler_to_quat(np.array([math.pi, 0.0, 0.0]))  # thrust axes opposite
    w = attitude_step(Q_LEVEL, flipped, GAINS)
    assert np.all(np.isfinite(w)) and abs(w[0]) == pytest.approx(math.radians(220))
    for b in ([0.0, 0.0, -1.0], [1.0, 0.0, 0.0]):  # inverted, horizontal thrust
        q = np.array(_bodyz_to_quat(*b, 0.3))
        np.testing.assert_allclose(quat_to_rotation(q)[:, 2], b, atol=1e-12)
