"""Allocation: M8 pseudo-inverse round trip and the saturation priority (yaw gives way first)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.airframe import load_airframe
from companion.control.allocation import Allocator, MotorModel

AF = load_airframe("octo_x")
ALLOC = Allocator(AF.effectiveness, AF.omega_min_rad_s, AF.omega_max_rad_s)
HOVER_N = AF.mass_kg * 9.81


def test_pinv_is_right_inverse_of_m8():
    m = AF.effectiveness
    np.testing.assert_allclose(m @ ALLOC.pinv, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(ALLOC.pinv, np.linalg.pinv(m))


def test_octo_x_layout_signs():
    m = AF.effectiveness
    # Rotor 0 (front right, ccw): lifts the right side -> negative roll, front -> positive pitch,
    # ccw reaction -> positive yaw.
    assert m[1, 0] < 0 and m[2, 0] > 0 and m[3, 0] > 0
    # Torques sum to zero for equal speeds (symmetric X).
    np.testing.assert_allclose(m[1:] @ np.ones(8), 0.0, atol=1e-15)


@pytest.mark.parametrize(
    "thrust,torque",
    [(HOVER_N, [0.0, 0.0, 0.0]), (HOVER_N, [0.3, -0.2, 0.05]), (15.0, [-0.3, 0.2, -0.03])],
)
def test_round_trip_when_feasible(thrust, torque):
    a = ALLOC.allocate(thrust, np.array(torque))
    assert a.rp_scale == 1.0 and a.yaw_scale == 1.0 and not a.thrust_shifted
    np.testing.assert_allclose(a.achieved.thrust_n, thrust, rtol=1e-12)
    np.testing.assert_allclose(a.achieved.torque_frd_nm, torque, atol=1e-12)


def test_yaw_gives_way_first():
    # 0.5 N·m of yaw is far beyond the ~0.18 N·m an octocopter of this size can make.
    a = ALLOC.allocate(HOVER_N, np.array([0.2, 0.1, 0.5]))
    assert 0.0 < a.yaw_scale < 1.0
    np.testing.assert_allclose(a.achieved.thrust_n, HOVER_N, rtol=1e-9)
    np.testing.assert_allclose(a.achieved.torque_frd_nm[:2], [0.2, 0.1], atol=1e-9)
    np.testing.assert_allclose(a.achieved.torque_frd_nm[2], 0.5 * a.yaw_scale, rtol=1e-9)
    # Yaw got all the room there was: at least one rotor sits on a limit.
    w = a.omega_rad_s
    assert np.isclose(w, AF.omega_max_rad_s).any() or np.isclose(w, AF.omega_min_rad_s).any()


def test_thrust_shifts_to_keep_roll_at_high_collective():
    f = 0.95 * AF.max_thrust_n
    a = ALLOC.allocate(f, np.array([0.8, 0.0, 0.0]))
    assert a.thrust_shifted and a.rp_scale == 1.0
    np.testing.assert_allclose(a.achieved.torque_frd_nm[0], 0.8, rtol=1e-9)
    assert a.achieved.thrust_n < f


def test_impossible_roll_is_scaled_and_rotors_stay_in_range():
    a = ALLOC.allocate(HOVER_N, np.array([5.0, 0.0, 0.1]))
    assert a.rp_scale < 1.0 and a.yaw_scale == 0.0
    assert np.all(a.omega_rad_s <= AF.omega_max_rad_s + 1e-9)
    assert np.all(a.omega_rad_s >= AF.omega_min_rad_s - 1e-9)
    assert a.achieved.torque_frd_nm[0] > 1.0  # as much roll as the rotors can make


@settings(max_examples=300, deadline=None)
@given(
    f=st.floats(-10.0, 40.0),
    tx=st.floats(-5.0, 5.0),
    ty=st.floats(-5.0, 5.0),
    tz=st.floats(-1.0, 1.0),
)
def test_any_request_stays_within_rotor_limits_and_keeps_sign(f, tx, ty, tz):
    a = ALLOC.allocate(f, np.array([tx, ty, tz]))
    assert np.all(np.isfinite(a.omega_rad_s))
    assert np.all(a.omega_rad_s <= AF.omega_max_rad_s * (1 + 1e-12))
    assert np.all(a.omega_rad_s >= AF.omega_min_rad_s * (1 - 1e-12))
    # Roll/pitch are never reversed, yaw never overshoots the request.
    req = np.array([tx, ty, tz])
    got = a.achieved.torque_frd_nm
    for i in range(2):
        assert got[i] * req[i] >= -1e-6
    assert abs(got[2]) <= abs(tz) + 1e-6


def test_motor_model_exponential_up_and_down():
    mm = MotorModel(tau_up_s=0.025, tau_down_s=0.04)
    w0 = np.full(8, 500.0)
    cmd = np.array([800.0] * 4 + [200.0] * 4)
    w = mm.predict(w0, cmd, 0.01)
    np.testing.assert_allclose(w[:4], 800 + (500 - 800) * np.exp(-0.01 / 0.025))
    np.testing.assert_allclose(w[4:], 200 + (500 - 200) * np.exp(-0.01 / 0.04))
    np.testing.assert_array_equal(MotorModel().predict(w0, cmd, 0.01), cmd)


def test_asymmetric_layout_rejected():
    m = AF.effectiveness.copy()
    m[0, 0] *= 2.0
    with pytest.raises(ValueError, match="symmetric"):
        Allocator(m, 100.0, 1100.0)
