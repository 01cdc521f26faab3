"""Closed-form checks of the SITL rigid-body plant (sitl_plant.physics)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.airframe import load_airframe
from companion.geometry import GRAVITY_M_S2 as G
from companion.geometry import euler_to_quat, quat_to_rotation
from companion.params import ConfigError
from companion.types import ActuatorCommand, WrenchCommand
from sitl_plant.physics import (
    GEAR_RADIUS_M,
    GROUND_FRICTION_MU,
    ExternalInputs,
    Plant,
    PlantOutput,
    RigidBodyState,
)

AF = load_airframe("octo_x")
AF_NODRAG = dataclasses.replace(AF, drag_linear_n_per_m_s=np.zeros(3),
                                drag_quadratic_n_per_m2_s2=np.zeros(3))
ZERO = ExternalInputs.zero()


def wrench_cmd(thrust_n: float, torque_frd_nm=(0.0, 0.0, 0.0), n_rotors: int = 8):
    return ActuatorCommand(rotor_omega_rad_s=np.zeros(n_rotors),
                           wrench=WrenchCommand(thrust_n, np.array(torque_frd_nm, dtype=float)))


def rotor_cmd(omega_rad_s) -> ActuatorCommand:
    w = np.array(omega_rad_s, dtype=float)
    f, tx, ty, tz = AF.effectiveness @ (w * w)
    return ActuatorCommand(rotor_omega_rad_s=w, wrench=WrenchCommand(f, np.array([tx, ty, tz])))


def run(plant: Plant, state: RigidBodyState, cmd: ActuatorCommand, ext: ExternalInputs,
        dt_s: float, n_steps: int) -> tuple[RigidBodyState, PlantOutput]:
    out = None
    for _ in range(n_steps):
        state, out = plant.step(state, cmd, ext, dt_s)
    return state, out


def state_vector(s: RigidBodyState) -> np.ndarray:
    return np.concatenate([s.pos_ned_m, s.vel_ned_m_s, s.q_wxyz, s.omega_frd_rad_s,
                           s.rotor_omega_rad_s])


# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw_rad", [0.0, 0.7])
def test_hover_equilibrium_with_rotors(yaw_rad):
    plant = Plant(AF, "rotors")
    s0 = RigidBodyState.hover(AF, [1.0, -2.0, -10.0], yaw_rad=yaw_rad)
    s, out = run(plant, s0, plant.hover_command(), ZERO, 1e-3, 1000)
    assert np.linalg.norm(s.pos_ned_m - s0.pos_ned_m) < 1e-9
    assert np.linalg.norm(s.vel_ned_m_s) < 1e-9
    assert np.allclose(s.q_wxyz, s0.q_wxyz, atol=1e-12)
    assert np.allclose(s.rotor_omega_rad_s, AF.hover_omega_rad_s, rtol=1e-12)
    assert np.allclose(out.specific_force_frd_m_s2, [0.0, 0.0, -G], atol=1e-9)
    assert out.thrust_n == pytest.approx(AF.mass_kg * G, rel=1e-12)
    assert np.allclose(out.torque_frd_nm, 0.0, atol=1e-12)
    assert not out.on_ground


def test_free_fall_is_exact_parabola_and_accelerometer_reads_zero():
    plant = Plant(AF_NODRAG, "ideal")
    z0 = -50.0
    s = RigidBodyState.hover(AF, [0.0, 0.0, z0])
    dt = 0.01
    for k in range(1, 101):
        s, out = plant.step(s, wrench_cmd(0.0), ZERO, dt)
        t = k * dt
        assert s.pos_ned_m[2] == pytest.approx(z0 + 0.5 * G * t * t, abs=1e-9)
        assert s.vel_ned_m_s[2] == pytest.approx(G * t, abs=1e-9)
    assert np.allclose(s.pos_ned_m[:2], 0.0, atol=1e-12)
    assert np.allclose(out.specific_force_frd_m_s2, 0.0, atol=1e-12)
    assert np.allclose(out.accel_ned_m_s2, [0.0, 0.0, G], atol=1e-12)


@pytest.mark.parametrize("angle_rad", [0.05, 0.3, -0.4])
@pytest.mark.parametrize("yaw_rad", [0.0, math.pi / 2, -2.0])
def test_tilt_sets_acceleration_direction(angle_rad, yaw_rad):
    plant = Plant(AF, "ideal")
    plant_nodrag = Plant(AF_NODRAG, "ideal")
    cmd = wrench_cmd(AF.mass_kg * G / math.cos(angle_rad))
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    a = G * math.tan(angle_rad)
    # Nose up (positive pitch) pushes backwards; right side down (positive roll) to the right.
    cases = {(0.0, angle_rad): -a * np.array([c, s, 0.0]),
             (angle_rad, 0.0): a * np.array([-s, c, 0.0])}
    for (roll, pitch), expected in cases.items():
        st = RigidBodyState.from_euler([0, 0, -5], [roll, pitch, yaw_rad], np.zeros(8))
        assert np.allclose(plant.evaluate(st, cmd, ZERO).accel_ned_m_s2, expected, atol=1e-12)
        h = 0.01  # and a real step agrees (without drag the acceleration stays constant)
        st1, _ = plant_nodrag.step(st, cmd, ZERO, h)
        assert np.allclose(st1.vel_ned_m_s / h, expected, atol=1e-12)


def test_tilt_examples_named_in_ned():
    plant = Plant(AF, "ideal")
    cmd = wrench_cmd(AF.mass_kg * G / math.cos(0.2))
    pitch_up = RigidBodyState.from_euler([0, 0, 0], [0, 0.2, 0], np.zeros(8))
    roll_right = RigidBodyState.from_euler([0, 0, 0], [0.2, 0, 0], np.zeros(8))
    assert plant.evaluate(pitch_up, cmd, ZERO).accel_ned_m_s2[0] < -1.0  # backwards (−x)
    assert plant.evaluate(roll_right, cmd, ZERO).accel_ned_m_s2[1] > 1.0  # east (+y)


# --------------------------------------------------------------------------------------------
ASYM = dataclasses.replace(AF_NODRAG, inertia_kg_m2=np.array([0.010, 0.020, 0.035]))


def _energy_and_momentum(s: RigidBodyState) -> tuple[float, np.ndarray]:
    j = ASYM.inertia_kg_m2
    w = s.omega_frd_rad_s
    return 0.5 * float(w @ (j * w)), quat_to_rotation(s.q_wxyz) @ (j * w)


def test_torque_free_asymmetric_body_conserves_energy_and_world_momentum():
    plant = Plant(ASYM, "ideal")
    # Spin about the intermediate axis with a small perturbation: it tumbles (Dzhanibekov).
    s = RigidBodyState.from_euler([0, 0, 0], [0.1, 0.2, 0.3], np.zeros(8),
                                  omega_frd_rad_s=[0.2, 6.0, 0.1])
    e0, l0 = _energy_and_momentum(s)
    wy_min = 6.0
    cmd = wrench_cmd(0.0)
    for _ in range(2000):
        s, _ = plant.step(s, cmd, ZERO, 1e-3)
        wy_min = min(wy_min, s.omega_frd_rad_s[1])
    e, l = _energy_and_momentum(s)
    assert wy_min < -4.0  # the spin really flipped: a nontrivial motion
    assert abs(e - e0) / e0 < 1e-10
    assert np.linalg.norm(l - l0) / np.linalg.norm(l0) < 1e-10
    assert abs(np.linalg.norm(s.q_wxyz) - 1.0) < 1e-14


def _maneuver(dt_s: float, duration_s: float = 0.4) -> np.ndarray:
    plant = Plant(AF, "rotors")
    s = RigidBodyState.from_euler([0, 0, -3], [0.2, -0.1, 0.5], np.full(8, 650.0),
                                  vel_ned_m_s=[1.0, -2.0, 0.5], omega_frd_rad_s=[0.5, -0.3, 1.0])
    cmd = rotor_cmd([900, 500, 800, 700, 400, 1000, 600, 750])
    ext = ExternalInputs(wind_ned_m_s=np.array([6.0, 4.0, -3.0]),
                         torque_frd_nm=np.array([0.01, -0.02, 0.005]),
                         force_frd_n=np.array([0.5, 0.0, -0.3]))
    s, _ = run(plant, s, cmd, ext, dt_s, round(duration_s / dt_s))
    return state_vector(s)


def test_rk4_convergence_order_is_four():
    x = {h: _maneuver(h) for h in (0.02, 0.01, 0.005)}
    e1 = np.linalg.norm(x[0.02] - x[0.01])
    e2 = np.linalg.norm(x[0.01] - x[0.005])
    assert e1 > 1e-9  # the maneuver is not trivially integrated exactly
    assert 12.0 < e1 / e2 < 20.0


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_constant_body_torque_from_rest(axis):
    plant = Plant(AF, "ideal")
    tau = np.zeros(3)
    tau[axis] = 0.03
    s = RigidBodyState.hover(AF, [0, 0, -5])
    s, out = run(plant, s, wrench_cmd(AF.mass_kg * G, tau), ZERO, 1e-3, 500)
    expected = tau / AF.inertia_kg_m2 * 0.5
    assert np.allclose(s.omega_frd_rad_s, expected, rtol=1e-12, atol=1e-15)
    assert np.allclose(out.ang_accel_frd_rad_s2, tau / AF.inertia_kg_m2, rtol=1e-12)
    # The same through the disturbance channels: external torque and angular acceleration.
    s2 = RigidBodyState.hover(AF, [0, 0, -5])
    ext = ExternalInputs(torque_frd_nm=0.5 * tau,
                         ang_accel_frd_rad_s2=0.5 * tau / AF.inertia_kg_m2)
    s2, _ = run(plant, s2, wrench_cmd(AF.mass_kg * G), ext, 1e-3, 500)
    assert np.allclose(s2.omega_frd_rad_s, expected, rtol=1e-12, atol=1e-15)


# --------------------------------------------------------------------------------------------
def test_motor_lag_is_exact_first_order_with_asymmetric_time_constants():
    plant = Plant(AF, "rotors")
    w0 = np.array([500.0, 500.0, 900.0, 900.0, 700.0, 700.0, 300.0, 300.0])
    wc = np.array([800.0, 5000.0, 400.0, 0.0, 700.0, 1000.0, 200.0, 800.0])
    target = np.clip(wc, AF.omega_min_rad_s, AF.omega_max_rad_s)
    assert target[1] == AF.omega_max_rad_s and target[3] == AF.omega_min_rad_s
    tau = np.where(target > w0, AF.tau_up_s, AF.tau_down_s)
    assert AF.tau_up_s != AF.tau_down_s
    s = RigidBodyState.from_euler([0, 0, -5], [0, 0, 0], w0)
    cmd = rotor_cmd(wc)
    dt = 1e-3
    for k in range(1, 101):
        s, out = plant.step(s, cmd, ZERO, dt)
        expected = target + (w0 - target) * np.exp(-k * dt / tau)
        assert np.allclose(s.rotor_omega_rad_s, expected, rtol=1e-12)
    w = s.rotor_omega_rad_s
    assert out.thrust_n == pytest.approx(AF.thrust_coeff_n_per_rad2_s2 * float(w @ w), rel=1e-12)
    # Exact integration: one long step equals many short ones.
    s_long, _ = plant.step(RigidBodyState.from_euler([0, 0, -5], [0, 0, 0], w0), cmd, ZERO, 0.1)
    assert np.allclose(s_long.rotor_omega_rad_s, w, rtol=1e-12)


def test_rotor_torque_signs_follow_effectiveness():
    plant = Plant(AF, "rotors")
    w = np.full(8, AF.hover_omega_rad_s)
    left = AF.rotor_pos_frd_m[:, 1] < 0
    w[left] *= 1.1  # left rotors push harder: roll right (positive roll, right side down)
    s = RigidBodyState.from_euler([0, 0, -5], [0, 0, 0], w)
    out = plant.evaluate(s, rotor_cmd(w), ZERO)
    assert out.ang_accel_frd_rad_s2[0] > 1.0
    f, tx, ty, tz = AF.effectiveness @ (w * w)
    assert out.thrust_n == pytest.approx(f)
    assert np.allclose(out.torque_frd_nm, [tx, ty, tz])
    assert np.allclose(out.ang_accel_frd_rad_s2, np.array([tx, ty, tz]) / AF.inertia_kg_m2)


def test_ideal_mode_passes_rotor_state_through():
    plant = Plant(AF, "ideal")
    s0 = RigidBodyState.from_euler([0, 0, -5], [0, 0, 0], np.arange(8.0) * 100)
    s1, out = plant.step(s0, wrench_cmd(3.0, (0.1, 0.2, 0.3)), ZERO, 0.01)
    assert np.array_equal(s1.rotor_omega_rad_s, s0.rotor_omega_rad_s)
    assert out.thrust_n == 3.0 and np.array_equal(out.torque_frd_nm, [0.1, 0.2, 0.3])


# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_drag_force_from_wind_on_a_held_vehicle(axis):
    plant = Plant(AF, "ideal")
    yaw = 0.6
    s = RigidBodyState.hover(AF, [0, 0, -5], yaw_rad=yaw)
    v = 4.0
    wind_frd = np.zeros(3)
    wind_frd[axis] = v
    ext = ExternalInputs(wind_ned_m_s=quat_to_rotation(s.q_wxyz) @ wind_frd)
    out = plant.evaluate(s, wrench_cmd(AF.mass_kg * G), ext)
    c_lin, c_quad = AF.drag_linear_n_per_m_s[axis], AF.drag_quadratic_n_per_m2_s2[axis]
    expected = np.zeros(3)
    expected[axis] = c_lin * v + c_quad * v * v  # along the wind
    assert np.allclose(out.drag_frd_n, expected, atol=1e-12)
    assert np.allclose(out.specific_force_frd_m_s2, expected / AF.mass_kg + [0, 0, -G],
                       atol=1e-12)


def test_horizontal_drift_reaches_wind_speed():
    plant = Plant(AF, "ideal")
    wind = np.array([5.0, -2.0, 0.0])
    s, out = run(plant, RigidBodyState.hover(AF, [0, 0, -5]), wrench_cmd(AF.mass_kg * G),
                 ExternalInputs(wind_ned_m_s=wind), 0.02, 3000)
    assert np.allclose(s.vel_ned_m_s, wind, atol=1e-4)
    assert np.allclose(out.drag_frd_n, 0.0, atol=1e-4)


def test_vertical_terminal_velocity():
    plant = Plant(AF, "ideal")
    c_lin, c_quad = AF.drag_linear_n_per_m_s[2], AF.drag_quadratic_n_per_m2_s2[2]
    mg = AF.mass_kg * G
    v_t = (-c_lin + math.sqrt(c_lin**2 + 4 * c_quad * mg)) / (2 * c_quad)
    s, out = run(plant, RigidBodyState.hover(AF, [0, 0, -500]), wrench_cmd(0.0), ZERO, 0.01, 2000)
    assert s.vel_ned_m_s[2] == pytest.approx(v_t, rel=1e-6)
    # At terminal speed drag carries the weight: the accelerometer reads −g as in hover.
    assert np.allclose(out.specific_force_frd_m_s2, [0, 0, -G], atol=1e-5)


# --------------------------------------------------------------------------------------------
def test_body_fixed_force_rotates_with_the_vehicle():
    plant = Plant(AF_NODRAG, "ideal")
    hover = wrench_cmd(AF.mass_kg * G)
    m = AF.mass_kg
    for yaw in (math.pi / 2, -0.8):
        s = RigidBodyState.hover(AF, [0, 0, -5], yaw_rad=yaw)
        ext = ExternalInputs(force_frd_n=np.array([2.0, 0.0, 0.0]))
        out = plant.evaluate(s, hover, ext)
        expected = 2.0 / m * np.array([math.cos(yaw), math.sin(yaw), 0.0])
        assert np.allclose(out.accel_ned_m_s2, expected, atol=1e-12)
        assert np.allclose(out.specific_force_frd_m_s2, [2.0 / m, 0.0, -G], atol=1e-12)
        s1, _ = plant.step(s, hover, ext, 0.5)  # constant force, no drag: exact parabola
        assert np.allclose(s1.pos_ned_m - s.pos_ned_m, 0.5 * expected * 0.25, atol=1e-12)
    # World-fixed force and specific-force disturbance on a yawed vehicle stay world-fixed,
    # and the accelerometer sees them in FRD.
    s = RigidBodyState.hover(AF, [0, 0, -5], yaw_rad=math.pi / 2)
    ext = ExternalInputs(force_ned_n=np.array([m * 1.0, 0.0, 0.0]),
                         accel_ned_m_s2=np.array([0.0, 0.5, 0.0]))
    out = plant.evaluate(s, hover, ext)
    assert np.allclose(out.accel_ned_m_s2, [1.0, 0.5, 0.0], atol=1e-12)
    # Body x points east, body y points south: NED [1, 0.5, 0] is FRD [0.5, −1, 0].
    assert np.allclose(out.specific_force_frd_m_s2, [0.5, -1.0, -G], atol=1e-12)


def test_body_torque_is_independent_of_yaw():
    plant = Plant(AF, "ideal")
    ext = ExternalInputs(torque_frd_nm=np.array([0.0, 0.01, 0.0]))
    for yaw in (0.0, 1.0, -2.5):
        s = RigidBodyState.hover(AF, [0, 0, -5], yaw_rad=yaw)
        out = plant.evaluate(s, wrench_cmd(AF.mass_kg * G), ext)
        assert np.allclose(out.ang_accel_frd_rad_s2, [0.0, 0.01 / AF.inertia_kg_m2[1], 0.0])


# --------------------------------------------------------------------------------------------
def _bad_inputs():
    hover = Plant(AF, "rotors").hover_command()
    w = hover.rotor_omega_rad_s.copy()
    w[3] = np.nan
    yield "rotor nan", dataclasses.replace(hover, rotor_omega_rad_s=w), ZERO
    w = hover.rotor_omega_rad_s.copy()
    w[0] = np.inf
    yield "rotor inf", dataclasses.replace(hover, rotor_omega_rad_s=w), ZERO
    yield "thrust nan", dataclasses.replace(
        hover, wrench=WrenchCommand(float("nan"), np.zeros(3))), ZERO
    yield "torque inf", dataclasses.replace(
        hover, wrench=WrenchCommand(1.0, np.array([0.0, -np.inf, 0.0]))), ZERO
    for name in ("force_ned_n", "accel_ned_m_s2", "force_frd_n", "torque_frd_nm",
                 "ang_accel_frd_rad_s2", "wind_ned_m_s"):
        yield name, hover, ExternalInputs(**{name: np.array([0.0, 0.0, np.nan])})


@pytest.mark.parametrize("actuators", ["rotors", "ideal"])
def test_non_finite_inputs_raise_and_leave_state_untouched(actuators):
    plant = Plant(AF, actuators)
    s = RigidBodyState.hover(AF, [0, 0, -5])
    before = state_vector(s).copy()
    for what, cmd, ext in _bad_inputs():
        with pytest.raises(ValueError, match="non-finite"):
            plant.step(s, cmd, ext, 1e-3)
        with pytest.raises(ValueError, match="non-finite"):
            plant.evaluate(s, cmd, ext)
        assert np.array_equal(state_vector(s), before), what
    for dt in (0.0, -1e-3, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="dt_s"):
            plant.step(s, plant.hover_command(), ZERO, dt)


def test_wrong_rotor_count_raises():
    plant = Plant(AF, "rotors")
    s = RigidBodyState.hover(AF, [0, 0, -5])
    with pytest.raises(ValueError, match="8 rotors"):
        plant.step(s, wrench_cmd(1.0, n_rotors=6), ZERO, 1e-3)


def test_divergence_is_reported_not_propagated():
    plant = Plant(AF, "ideal")
    s = RigidBodyState.from_euler([0, 0, 0], [0, 0, 0], np.zeros(8),
                                  omega_frd_rad_s=[1e3, 1e3, 1e3])
    with pytest.raises(ValueError, match="non-finite"):
        run(plant, s, wrench_cmd(0.0, (1e300, 0, 0)), ZERO, 10.0, 5)


def test_step_is_pure_and_deterministic():
    plant = Plant(AF, "rotors", ground_z_m=0.0)
    s = RigidBodyState.from_euler([0, 0, -2], [0.1, 0.2, 0.3], np.full(8, 600.0),
                                  vel_ned_m_s=[1, 2, 3], omega_frd_rad_s=[0.3, 0.2, 0.1])
    cmd = rotor_cmd(np.linspace(300, 1000, 8))
    ext = ExternalInputs(wind_ned_m_s=np.array([3.0, 1.0, 0.0]),
                         force_frd_n=np.array([0.0, 1.0, 0.0]))
    before = state_vector(s).copy()
    a_state, a_out = plant.step(s, cmd, ext, 0.004)
    b_state, b_out = plant.step(s, cmd, ext, 0.004)
    assert np.array_equal(state_vector(s), before)
    assert state_vector(a_state).tobytes() == state_vector(b_state).tobytes()
    for f in dataclasses.fields(PlantOutput):
        assert np.array_equal(getattr(a_out, f.name), getattr(b_out, f.name)), f.name
    # The step's output is the output at the new state.
    c_out = plant.evaluate(a_state, cmd, ext)
    for f in dataclasses.fields(PlantOutput):
        assert np.allclose(getattr(a_out, f.name), getattr(c_out, f.name), atol=1e-12), f.name


# --------------------------------------------------------------------------------------------
def test_ground_holds_a_resting_vehicle_and_accelerometer_reads_minus_g():
    plant = Plant(AF, "ideal", ground_z_m=0.0)
    s, out = run(plant, RigidBodyState.hover(AF, [0, 0, 0]), wrench_cmd(0.3 * AF.mass_kg * G),
                 ZERO, 1e-3, 200)
    assert s.pos_ned_m[2] == 0.0 and s.vel_ned_m_s[2] == 0.0
    assert out.on_ground
    assert np.allclose(out.specific_force_frd_m_s2, [0.0, 0.0, -G], atol=1e-12)
    assert np.allclose(out.accel_ned_m_s2, 0.0, atol=1e-12)


def test_ground_stops_a_falling_vehicle_and_allows_takeoff():
    plant = Plant(AF, "ideal", ground_z_m=-1.0)
    s = RigidBodyState.from_euler([0, 0, -3], [0, 0, 0], np.zeros(8), vel_ned_m_s=[1, 0, 0],
                                  omega_frd_rad_s=[0, 0, 1.0])
    s, out = run(plant, s, wrench_cmd(0.0), ZERO, 1e-3, 2000)
    assert out.on_ground and s.pos_ned_m[2] == -1.0 and s.vel_ned_m_s[2] == 0.0
    assert abs(s.vel_ned_m_s[0]) < 1e-3 and abs(s.omega_frd_rad_s[2]) < 1e-3  # damped
    s, out = run(plant, s, wrench_cmd(1.5 * AF.mass_kg * G), ZERO, 1e-3, 200)
    assert not out.on_ground and s.pos_ned_m[2] < -1.05


MU = GROUND_FRICTION_MU


def test_ground_rest_with_asymmetric_rotors_stays_level_and_reads_minus_g():
    # 90 % of hover thrust in all, but left/front rotors faster: a roll-right/pitch-up torque.
    w = np.full(8, AF.hover_omega_rad_s)
    pos = AF.rotor_pos_frd_m
    w *= 1.0 + 0.08 * np.sign(-pos[:, 1]) + 0.05 * np.sign(pos[:, 0])
    w *= math.sqrt(0.9 * AF.mass_kg * G / float(AF.effectiveness[0] @ (w * w)))
    cmd = rotor_cmd(w)
    f, tx, ty, tz = AF.effectiveness @ (w * w)
    assert f == pytest.approx(0.9 * AF.mass_kg * G, rel=1e-12)
    assert tx > 0.05 and ty > 0.03  # a real tipping torque
    n_force = AF.mass_kg * G - f
    assert abs(tz) < MU * n_force * GEAR_RADIUS_M  # yaw friction holds it too
    # Without a ground the same command tips the vehicle within 0.2 s.
    s_air, _ = run(Plant(AF, "rotors"), RigidBodyState.from_euler([0, 0, -5], [0, 0, 0.7], w),
                   cmd, ZERO, 1e-3, 200)
    assert abs(s_air.euler_rad[0]) > 0.1
    plant = Plant(AF, "rotors", ground_z_m=0.5)
    s0 = RigidBodyState.from_euler([1.0, 2.0, 0.5], [0, 0, 0.7], w)
    s = s0
    for _ in range(300):
        s, out = plant.step(s, cmd, ZERO, 1e-3)
        assert out.on_ground
        assert np.allclose(out.specific_force_frd_m_s2, [0.0, 0.0, -G], rtol=0, atol=1e-9)
        assert np.array_equal(out.accel_ned_m_s2, [0.0, 0.0, 0.0])
    assert np.array_equal(s.pos_ned_m, s0.pos_ned_m)
    assert np.array_equal(s.vel_ned_m_s, np.zeros(3))
    assert np.array_equal(s.q_wxyz, s0.q_wxyz)
    assert np.array_equal(s.omega_frd_rad_s, np.zeros(3))
    # evaluate() agrees: an ideal accelerometer on the ground reads −g, no false acceleration.
    out = plant.evaluate(s, cmd, ZERO)
    assert np.allclose(out.specific_force_frd_m_s2, [0.0, 0.0, -G], rtol=0, atol=1e-9)


@pytest.mark.parametrize("push_down_n", [0.0, 2.0])
def test_ground_lift_off_at_thrust_equal_to_weight(push_down_n):
    plant = Plant(AF_NODRAG, "ideal", ground_z_m=0.0)
    ext = ExternalInputs(force_ned_n=np.array([0.0, 0.0, push_down_n]))
    lift_thrust = AF.mass_kg * G + push_down_n  # closed form: N = mg + F − T = 0
    s = RigidBodyState.hover(AF, [0, 0, 0])
    dthrust = 1e-3
    thrust = lift_thrust - 0.5
    while True:
        s, out = plant.step(s, wrench_cmd(thrust), ext, 1e-3)
        if s.pos_ned_m[2] < 0.0:
            break
        assert thrust <= lift_thrust and out.on_ground
        thrust += dthrust
    assert lift_thrust < thrust <= lift_thrust + dthrust
    assert not out.on_ground and s.vel_ned_m_s[2] < 0.0


def test_ground_lift_off_with_rotor_lag():
    plant = Plant(AF, "rotors", ground_z_m=0.0)
    w_hover = AF.hover_omega_rad_s
    s = RigidBodyState.from_euler([0, 0, 0], [0, 0, 0], np.full(8, 0.8 * w_hover))
    cmd = rotor_cmd(np.full(8, 1.2 * w_hover))
    n_on_ground = 0
    while True:
        s_prev = s
        s, out = plant.step(s, cmd, ZERO, 1e-3)
        if s.pos_ned_m[2] < 0.0:
            break
        n_on_ground += 1
        assert n_on_ground < 200 and out.on_ground
    # Lift-off in the step in which the thrust crosses the weight.
    w_prev = s_prev.rotor_omega_rad_s
    assert AF.thrust_coeff_n_per_rad2_s2 * float(w_prev @ w_prev) < AF.mass_kg * G < out.thrust_n
    assert n_on_ground > 3


@pytest.mark.parametrize("yaw_rad", [0.0, 0.9])
def test_ground_sliding_under_a_horizontal_force(yaw_rad):
    plant = Plant(AF_NODRAG, "ideal", ground_z_m=0.0)
    m = AF.mass_kg
    thrust = 0.5 * m * G
    n = m * G - thrust
    s0 = RigidBodyState.hover(AF, [0, 0, 0], yaw_rad=yaw_rad)
    # Below static friction: it stays put.
    s, out = run(plant, s0, wrench_cmd(thrust), ExternalInputs(
        force_ned_n=np.array([0.0, 0.99 * MU * n, 0.0])), 1e-3, 100)
    assert np.array_equal(s.pos_ned_m, s0.pos_ned_m) and np.array_equal(s.vel_ned_m_s, [0, 0, 0])
    # Above: slides with (F − μN)/m from rest, exact parabola.
    direction = np.array([0.6, 0.8, 0.0])
    force = 1.6 * MU * n
    ext = ExternalInputs(force_ned_n=force * direction)
    a = (force - MU * n) / m
    s, out = run(plant, s0, wrench_cmd(thrust), ext, 1e-3, 400)
    t = 0.4
    assert np.allclose(s.vel_ned_m_s, a * t * direction, rtol=0, atol=1e-12)
    assert np.allclose(s.pos_ned_m, 0.5 * a * t * t * direction, rtol=0, atol=1e-12)
    assert np.allclose(out.accel_ned_m_s2, a * direction, atol=1e-9)
    # The accelerometer reads the net horizontal acceleration, rotated into FRD, and −g.
    c, sn = math.cos(yaw_rad), math.sin(yaw_rad)
    a_frd = a * np.array([c * 0.6 + sn * 0.8, -sn * 0.6 + c * 0.8, 0.0]) + [0.0, 0.0, -G]
    assert np.allclose(out.specific_force_frd_m_s2, a_frd, atol=1e-9)
    assert np.allclose(s.euler_rad, [0.0, 0.0, yaw_rad], atol=1e-15)


def test_ground_sliding_decelerates_with_kinetic_friction_and_stops():
    plant = Plant(AF_NODRAG, "ideal", ground_z_m=0.0)
    v0 = 2.0
    s = RigidBodyState.from_euler([0, 0, 0], [0, 0, 0], np.zeros(8), vel_ned_m_s=[0, v0, 0])
    decel = MU * G
    t_stop = v0 / decel
    dt = 1e-3
    for k in range(1, 600):
        s, out = plant.step(s, wrench_cmd(0.0), ZERO, dt)
        t = k * dt
        if t < t_stop:
            assert s.vel_ned_m_s[1] == pytest.approx(v0 - decel * t, abs=1e-9)
            assert out.specific_force_frd_m_s2[1] == pytest.approx(-decel, abs=1e-9)
    assert np.array_equal(s.vel_ned_m_s, [0, 0, 0])
    assert s.pos_ned_m[1] == pytest.approx(v0 * v0 / (2 * decel), abs=1e-9)
    assert np.allclose(out.specific_force_frd_m_s2, [0, 0, -G], atol=1e-12)


def test_ground_yaw_friction_torque():
    plant = Plant(AF_NODRAG, "ideal", ground_z_m=0.0)
    jz = AF.inertia_kg_m2[2]
    thrust = 0.6 * AF.mass_kg * G
    bound = MU * (AF.mass_kg * G - thrust) * GEAR_RADIUS_M
    s0 = RigidBodyState.hover(AF, [0, 0, 0], yaw_rad=0.3)
    s, _ = run(plant, s0, wrench_cmd(thrust, (0.5, -0.4, 0.95 * bound)), ZERO, 1e-3, 100)
    assert np.array_equal(s.q_wxyz, s0.q_wxyz)
    s, out = run(plant, s0, wrench_cmd(thrust, (0.0, 0.0, 2.0 * bound)), ZERO, 1e-3, 100)
    alpha = bound / jz
    assert s.omega_frd_rad_s[2] == pytest.approx(alpha * 0.1, rel=1e-9)
    assert s.euler_rad[2] == pytest.approx(0.3 + 0.5 * alpha * 0.01, rel=1e-9)
    assert out.ang_accel_frd_rad_s2[2] == pytest.approx(alpha, rel=1e-9)


def test_ground_touch_down_shows_an_accelerometer_spike():
    plant = Plant(AF_NODRAG, "ideal", ground_z_m=0.0)
    m = AF.mass_kg
    dt = 1e-3
    # Descending at 1 m/s with thrust = weight: constant speed until it meets the ground.
    s = RigidBodyState.from_euler([0, 0, -0.0105], [0.05, -0.03, 0.4], np.zeros(8),
                                  vel_ned_m_s=[0, 0, 1.0])
    cmd = wrench_cmd(m * G * 1.0)
    outs = []
    for _ in range(20):
        s, out = plant.step(s, cmd, ZERO, dt)
        outs.append(out)
    k = next(i for i, o in enumerate(outs) if o.on_ground)
    assert k == 10  # the step in which z crosses 0
    spike = outs[k].specific_force_frd_m_s2
    # Mean acceleration over that step: −(1 m/s)/dt; the force on the gear ≈ m·1/dt.
    assert spike[2] + G == pytest.approx(-1.0 / dt, rel=0.05)
    assert m * abs(spike[2] + G) == pytest.approx(m * 1.0 / dt, rel=0.05)
    before = outs[k - 1].specific_force_frd_m_s2
    assert abs(before[2]) < 2 * G  # no spike in flight
    for o in outs[k + 1:]:
        assert np.allclose(o.specific_force_frd_m_s2, [0, 0, -G], atol=1e-9)
    # The gear levelled it and kept the yaw; it rests where it landed.
    assert np.allclose(s.euler_rad[:2], 0.0, atol=1e-15)
    assert s.euler_rad[2] == pytest.approx(0.4, abs=1e-3)
    assert s.pos_ned_m[2] == 0.0 and np.array_equal(s.vel_ned_m_s, [0, 0, 0])


# --------------------------------------------------------------------------------------------
def test_external_inputs_compose_by_summation():
    a = ExternalInputs(force_ned_n=np.array([1.0, 0, 0]), wind_ned_m_s=np.array([0, 2.0, 0]))
    b = ExternalInputs(force_ned_n=np.array([0.5, 0, 0]), torque_frd_nm=np.array([0, 0, 0.1]))
    c = a + b
    assert np.array_equal(c.force_ned_n, [1.5, 0, 0])
    assert np.array_equal(c.wind_ned_m_s, [0, 2.0, 0])
    assert np.array_equal(c.torque_frd_nm, [0, 0, 0.1])
    z = ExternalInputs.zero()
    for f in dataclasses.fields(ExternalInputs):
        assert np.array_equal(getattr(z, f.name), np.zeros(3))
        assert np.array_equal(getattr(a + z, f.name), getattr(a, f.name))
    assert ExternalInputs.zero().force_ned_n is not ExternalInputs.zero().force_ned_n


def test_state_constructors():
    s = RigidBodyState.hover(AF, [1, 2, -3], yaw_rad=0.4)
    assert np.allclose(s.euler_rad, [0, 0, 0.4])
    assert np.allclose(s.q_wxyz, euler_to_quat(np.array([0, 0, 0.4])))
    assert np.allclose(s.rotation, quat_to_rotation(s.q_wxyz))
    assert s.rotor_omega_rad_s.shape == (8,)
    assert np.allclose(s.rotor_omega_rad_s, AF.hover_omega_rad_s)
    with pytest.raises(ValueError, match="pos_ned_m"):
        RigidBodyState.from_euler([0, 0], [0, 0, 0], np.zeros(8))
    with pytest.raises(ValueError, match="euler_rad"):
        RigidBodyState.from_euler([0, 0, 0], [0, np.nan, 0], np.zeros(8))


def test_plant_configuration_errors():
    with pytest.raises(ConfigError, match="actuators"):
        Plant(AF, "magic")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="ground_z_m"):
        Plant(AF, "rotors", ground_z_m=float("nan"))
    p = Plant(AF, "ideal", ground_z_m=2)
    assert p.ground_z_m == 2.0 and p.actuators == "ideal" and p.airframe is AF


# --------------------------------------------------------------------------------------------
# A straightforward numpy reference of the free-flight step (the equations of the module
# docstring, written the obvious way): the optimised scalar Plant.step must agree with it.
def _ref_quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


def _ref_wrench(af, w: np.ndarray) -> tuple[float, np.ndarray]:
    ftau = np.asarray(af.effectiveness) @ (w * w)
    return float(ftau[0]), ftau[1:]


def _ref_deriv(af, y: np.ndarray, thrust_n: float, torque: np.ndarray,
               ext: ExternalInputs) -> np.ndarray:
    v, q, w = y[3:6], y[6:10], y[10:13]
    m, j = af.mass_kg, np.asarray(af.inertia_kg_m2)
    r = quat_to_rotation(q)
    v_rel = r.T @ (v - ext.wind_ned_m_s)
    drag = -(af.drag_linear_n_per_m_s * v_rel + af.drag_quadratic_n_per_m2_s2 * np.abs(v_rel)
             * v_rel)
    f_body = np.array([0.0, 0.0, -thrust_n]) + drag + ext.force_frd_n
    acc = np.array([0.0, 0.0, G]) + (r @ f_body + ext.force_ned_n) / m + ext.accel_ned_m_s2
    qdot = 0.5 * _ref_quat_mul(q, np.concatenate([[0.0], w]))
    wdot = (torque + ext.torque_frd_nm - np.cross(w, j * w)) / j + ext.ang_accel_frd_rad_s2
    return np.concatenate([v, acc, qdot, wdot])


def _ref_step(af, actuators: str, s: RigidBodyState, cmd: ActuatorCommand,
              ext: ExternalInputs, h: float) -> tuple[np.ndarray, np.ndarray, dict]:
    y0 = np.concatenate([s.pos_ned_m, s.vel_ned_m_s, s.q_wxyz, s.omega_frd_rad_s])
    if actuators == "rotors":
        w0 = s.rotor_omega_rad_s
        wc = np.clip(cmd.rotor_omega_rad_s, af.omega_min_rad_s, af.omega_max_rad_s)
        tau = np.where(wc > w0, af.tau_up_s, af.tau_down_s)
        wrenches = [_ref_wrench(af, wc + (w0 - wc) * np.exp(-t / tau)) for t in (0, h / 2, h)]
        rotors = wc + (w0 - wc) * np.exp(-h / tau)
    else:
        wrenches = [(cmd.wrench.thrust_n, cmd.wrench.torque_frd_nm)] * 3
        rotors = s.rotor_omega_rad_s
    k1 = _ref_deriv(af, y0, *wrenches[0], ext)
    k2 = _ref_deriv(af, y0 + h / 2 * k1, *wrenches[1], ext)
    k3 = _ref_deriv(af, y0 + h / 2 * k2, *wrenches[1], ext)
    k4 = _ref_deriv(af, y0 + h * k3, *wrenches[2], ext)
    y = y0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    y[6:10] /= np.linalg.norm(y[6:10])
    d = _ref_deriv(af, y, *wrenches[2], ext)
    r = quat_to_rotation(y[6:10])
    v_rel = r.T @ (y[3:6] - ext.wind_ned_m_s)
    out = {
        "specific_force_frd_m_s2": r.T @ (d[3:6] - [0.0, 0.0, G]),
        "accel_ned_m_s2": d[3:6],
        "ang_accel_frd_rad_s2": d[10:13],
        "thrust_n": wrenches[2][0],
        "torque_frd_nm": wrenches[2][1],
        "drag_frd_n": -(af.drag_linear_n_per_m_s * v_rel
                        + af.drag_quadratic_n_per_m2_s2 * np.abs(v_rel) * v_rel),
    }
    return y, rotors, out


def _random_case(rng: np.random.Generator):
    s = RigidBodyState.from_euler(
        rng.uniform(-10, 10, 3), rng.uniform([-1.2, -1.2, -np.pi], [1.2, 1.2, np.pi]),
        rng.uniform(100, 1100, 8), vel_ned_m_s=rng.uniform(-8, 8, 3),
        omega_frd_rad_s=rng.uniform(-4, 4, 3))
    cmd = rotor_cmd(rng.uniform(0, 1300, 8))
    ext = ExternalInputs(*(rng.normal(0, sd, 3) for sd in (2.0, 1.0, 1.0, 0.05, 2.0, 6.0)))
    return s, cmd, ext


@pytest.mark.parametrize("actuators", ["rotors", "ideal"])
def test_step_matches_a_straightforward_numpy_reference(actuators):
    rng = np.random.default_rng(20261214)
    for case in range(200):
        s, cmd, ext = _random_case(rng)
        h = (1e-3, 4e-3, 0.02)[case % 3]
        plant = Plant(AF, actuators, ground_z_m=None if case % 2 else 50.0)  # ground far below
        s1, out = plant.step(s, cmd, ext, h)
        y_ref, rotors_ref, out_ref = _ref_step(AF, actuators, s, cmd, ext, h)
        y = np.concatenate([s1.pos_ned_m, s1.vel_ned_m_s, s1.q_wxyz, s1.omega_frd_rad_s])
        assert np.allclose(y, y_ref, rtol=1e-12, atol=1e-12), case
        assert np.allclose(s1.rotor_omega_rad_s, rotors_ref, rtol=1e-12, atol=0), case
        for name, ref in out_ref.items():
            assert np.allclose(getattr(out, name), ref, rtol=1e-12, atol=1e-11), (case, name)
        assert not out.on_ground


def test_flat_step_and_deferred_output_equal_step_bit_for_bit():
    rng = np.random.default_rng(7)
    on_ground = 0
    for case in range(60):
        s, cmd, ext = _random_case(rng)
        ground = float(s.pos_ned_m[2] + rng.uniform(-0.05, 0.2)) if case % 2 else None
        plant = Plant(AF, ("rotors", "ideal")[case % 3 == 0], ground_z_m=ground)
        s1, out = plant.step(s, cmd, ext, 1e-3)
        y, w = plant.flatten(s)
        y1, w1, pending = plant.flat_step(y, w, plant.check_command(cmd),
                                          plant.check_external(ext.values()), 1e-3)
        assert state_vector(plant.unflatten(y1, w1)).tobytes() == state_vector(s1).tobytes()
        out2 = plant.output_of(pending)
        for f in dataclasses.fields(PlantOutput):
            assert np.array_equal(getattr(out2, f.name), getattr(out, f.name)), f.name
        # the IMU's shortcut: the same floats, on the ground and in free flight; and the
        # output built after it (from the forces it computed) is the same output again
        assert plant.specific_force_of(pending) == tuple(out.specific_force_frd_m_s2.tolist())
        out3 = plant.output_of(pending)
        for f in dataclasses.fields(PlantOutput):
            assert np.array_equal(getattr(out3, f.name), getattr(out, f.name)), f.name
        on_ground += out.on_ground
    assert 5 <= on_ground <= 55  # both kinds of output were compared
    assert ExternalInputs.from_values(ext.values()).values() == ext.values()
    with pytest.raises(ValueError, match="non-finite"):
        plant.check_external((0.0,) * 17 + (math.nan,))
    with pytest.raises(ValueError, match="18"):
        plant.check_external((0.0,) * 3)
