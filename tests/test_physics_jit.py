"""The compiled free-flight step (sitl_plant/physics_jit.py) against the Python path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.airframe import load_airframe
from companion.geometry import euler_to_quat
from companion.types import ActuatorCommand, WrenchCommand
from sitl_plant.physics import Plant, RigidBodyState

AF = load_airframe("octo_x")


def _random_case(rng: np.random.Generator) -> tuple[RigidBodyState, ActuatorCommand, tuple]:
    hover = math.sqrt(AF.mass_kg * 9.81 / float(np.sum(AF.effectiveness[0])))
    q = euler_to_quat(rng.uniform(-0.6, 0.6, 3) * np.array([1.0, 1.0, 5.0]))
    state = RigidBodyState(pos_ned_m=rng.uniform(-20, 20, 3) - [0, 0, 30],
                           vel_ned_m_s=rng.uniform(-8, 8, 3), q_wxyz=q,
                           omega_frd_rad_s=rng.uniform(-3, 3, 3),
                           rotor_omega_rad_s=hover * rng.uniform(0.3, 1.6, AF.n_rotors))
    # commands beyond both rotor limits too (the clip is part of the kernel)
    w = hover * rng.uniform(0.0, 2.5, AF.n_rotors)
    cmd = ActuatorCommand(rotor_omega_rad_s=w, wrench=WrenchCommand(0.0, np.zeros(3)))
    ext = tuple(rng.normal(0.0, 3.0, 18).tolist())
    return state, cmd, ext


@pytest.mark.parametrize("ground", [None, 0.0])
def test_kernel_matches_python_path(ground):
    rng = np.random.default_rng(7)
    fast = Plant(AF, "rotors", ground_z_m=ground, jit=True)
    slow = Plant(AF, "rotors", ground_z_m=ground, jit=False)
    worst = 0.0
    for _ in range(300):
        state, cmd, ext_values = _random_case(rng)
        dt = float(rng.choice([1e-3, 2.5e-4, 4e-3]))
        y, w = fast.flatten(state)
        a = fast.flat_step(y, w, fast.check_command(cmd), fast.check_external(ext_values), dt)
        b = slow.flat_step(y, w, slow.check_command(cmd), slow.check_external(ext_values), dt)
        assert a[2][0] == b[2][0]  # same contact decision
        worst = max(worst, float(np.max(np.abs(np.subtract(a[0], b[0])))),
                    float(np.max(np.abs(np.subtract(a[1], b[1])))))
        oa, ob = fast.output_of(a[2]), slow.output_of(b[2])
        for f in ("specific_force_frd_m_s2", "accel_ned_m_s2", "ang_accel_frd_rad_s2",
                  "torque_frd_nm", "drag_frd_n"):
            np.testing.assert_allclose(getattr(oa, f), getattr(ob, f), rtol=0, atol=1e-9)
        assert oa.thrust_n == pytest.approx(ob.thrust_n, abs=1e-9)
    assert worst < 1e-12


def test_kernel_contact_and_non_finite_take_the_python_path():
    fast = Plant(AF, "rotors", ground_z_m=0.0, jit=True)
    slow = Plant(AF, "rotors", ground_z_m=0.0, jit=False)
    s0 = RigidBodyState.hover(AF, [0.0, 0.0, 0.0])  # on the ground
    cmd = fast.hover_command()
    for p in (fast, slow):
        y, w = p.flatten(s0)
        r = p.flat_step(y, w, p.check_command(cmd), p.check_external((0.0,) * 18), 1e-3)
        assert r[2][0] is True  # the contact path answered
    ra = fast.flat_step(*fast.flatten(s0), fast.check_command(cmd),
                        fast.check_external((0.0,) * 18), 1e-3)
    rb = slow.flat_step(*slow.flatten(s0), slow.check_command(cmd),
                        slow.check_external((0.0,) * 18), 1e-3)
    assert ra[0] == rb[0] and ra[1] == rb[1]
    # a step too large for the dynamics: the same error as the Python path
    big = RigidBodyState.hover(AF, [0.0, 0.0, -50.0])
    big = RigidBodyState(big.pos_ned_m, big.vel_ned_m_s, big.q_wxyz, np.array([1e150, 0, 0]),
                         big.rotor_omega_rad_s)
    with pytest.raises(ValueError, match="non-finite"):
        fast.flat_step(*fast.flatten(big), fast.check_command(cmd),
                       fast.check_external((0.0,) * 18), 1.0)
