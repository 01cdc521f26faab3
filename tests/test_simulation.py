"""The Simulation's fast path (flat state, lazy state/output/ext, disturbance values) flies
exactly what the plain object API flies."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sitl_plant.physics import PlantOutput, RigidBodyState
from sitl_plant.runner import build_controller, truth_estimate
from sitl_plant.scenario import load_scenario
from sitl_plant.sensors import SensorSuite
from sitl_plant.sim import Simulation


def _vec(s: RigidBodyState) -> bytes:
    return np.concatenate([s.pos_ned_m, s.vel_ned_m_s, s.q_wxyz, s.omega_frd_rad_s,
                           s.rotor_omega_rad_s]).tobytes()


@pytest.mark.parametrize("ground", [False, True])
def test_simulation_matches_plant_step_and_sensor_poll_bit_for_bit(ground):
    sc = load_scenario("paper")
    kw = {"ground_z_m": -4.9} if ground else {}  # the helix starts at z = -5: it will land
    sim = Simulation(sc, preroll_steps=40, **kw)
    ctrl = build_controller("pid", sc)
    st = ctrl.init(truth_estimate(0.0, sim.state))
    # The reference: the same plant, disturbance model and sensor seeds, objects every step.
    plant = sim.plant
    dist = sc.disturbance(seed=sim.seed)
    sensors = SensorSuite(sc.sensors, seed=np.random.SeedSequence([sim.seed, 1]))
    s_ref = sim.state
    landed = False
    for k in range(600):
        if k % sc.control_every == 0:
            st, out = ctrl.step(st, truth_estimate(sim.time_s, sim.state),
                                sc.trajectory.sample(max(sim.time_s, 0.0)), sc.control_dt_s)
            cmd = out.command
            if ground and k > 100:  # idle the rotors: it falls onto the ground
                cmd = dataclasses.replace(cmd, rotor_omega_rad_s=np.full(8, 200.0))
        t = sim.time_s
        ext = dist.sample(t) if t >= 0.0 else sim.ext
        s_ref, o_ref = plant.step(s_ref, cmd, ext, sim.dt_s)
        released_ref = sensors.poll(t + sim.dt_s, s_ref, o_ref)
        released = sim.step(cmd)
        assert _vec(sim.state) == _vec(s_ref), k
        for f in dataclasses.fields(PlantOutput):
            assert np.array_equal(getattr(sim.output, f.name), getattr(o_ref, f.name)), f.name
        assert sim.ext.values() == ext.values()
        # the logs' flat path: the same floats as the objects'
        assert sim.output_values() == (o_ref.thrust_n, tuple(o_ref.torque_frd_nm.tolist()),
                                       tuple(o_ref.specific_force_frd_m_s2.tolist()),
                                       tuple(o_ref.ang_accel_frd_rad_s2.tolist())), k
        assert sim.truth_values()[2] == ext.values()
        assert len(released) == len(released_ref)
        for a, b in zip(released, released_ref, strict=True):
            assert type(a) is type(b) and a.time_s == b.time_s
            for f in dataclasses.fields(a):
                assert np.array_equal(getattr(a, f.name), getattr(b, f.name)), f.name
        landed = landed or bool(o_ref.on_ground)
    assert landed == ground


def test_paper_profile_sample_values_equal_sample():
    sc = load_scenario("paper")
    d = sc.disturbance(seed=3)
    for t in np.linspace(0.0, 25.0, 997):
        assert d.sample_values(float(t)) == d.sample(float(t)).values()


def test_composite_sample_values_equal_sample():
    from sitl_plant.disturbances import Composite, PaperProfile, PaperProfileConfig
    none = Composite([])
    assert none.sample_values(1.0) == none.sample(1.0).values() == (0.0,) * 18
    with pytest.raises(ValueError, match="≥ 0"):
        none.sample_values(-0.1)
    two = Composite([PaperProfile(PaperProfileConfig(), seed=1, duration_s=25.0),
                     PaperProfile(PaperProfileConfig(scale=0.5), seed=2, duration_s=25.0)])
    for t in np.linspace(0.0, 25.0, 397):
        assert two.sample_values(float(t)) == two.sample(float(t)).values()


def test_advance_validates_the_command_once_and_changes_nothing_on_error():
    sc = load_scenario("paper")
    sim = Simulation(sc)
    cmd = sim.plant.hover_command()
    bad = dataclasses.replace(cmd, rotor_omega_rad_s=np.full(8, np.nan))
    before = _vec(sim.state)
    with pytest.raises(ValueError, match="non-finite"):
        sim.advance(bad, 4)
    assert _vec(sim.state) == before and sim.step_index == 0
    sim.advance(cmd, 4)
    assert sim.step_index == 4


@pytest.mark.parametrize("ground", [False, True])
def test_advance_batches_quiet_steps_and_flies_the_same_bit_for_bit(ground):
    """advance() runs the physics steps after which the sensors have nothing to do in one
    kernel call (Plant.flat_steps): the same states, outputs and samples as plant.step and
    sensors.poll step by step, through the pre-roll, the disturbances and ground contact."""
    sc = load_scenario("paper")
    kw = {"ground_z_m": -4.9} if ground else {}
    sim = Simulation(sc, preroll_steps=40, **kw)
    ctrl = build_controller("pid", sc)
    st = ctrl.init(truth_estimate(0.0, sim.state))
    plant = sim.plant
    dist = sc.disturbance(seed=sim.seed)
    sensors = SensorSuite(sc.sensors, seed=np.random.SeedSequence([sim.seed, 1]))
    s_ref = sim.state
    o_ref = None
    batched = 0
    flat_steps = plant.flat_steps

    def counting(*a, **k):
        nonlocal batched
        res = flat_steps(*a, **k)
        batched += res[3]
        return res

    sim.plant = _Counting(plant, counting)
    landed = False
    for k in range(300):
        st, out = ctrl.step(st, truth_estimate(sim.time_s, sim.state),
                            sc.trajectory.sample(max(sim.time_s, 0.0)), sc.control_dt_s)
        cmd = out.command
        if ground and k > 25:  # idle the rotors: it falls onto the ground
            cmd = dataclasses.replace(cmd, rotor_omega_rad_s=np.full(8, 200.0))
        released_ref = []
        t0 = sim.time_s
        for j in range(sc.control_every):
            t = (sim.step_index - sim._i0 + j) * sim.dt_s
            ext = dist.sample(t) if t >= 0.0 else sim.ext
            s_ref, o_ref = plant.step(s_ref, cmd, ext, sim.dt_s)
            released_ref += sensors.poll((sim.step_index - sim._i0 + j + 1) * sim.dt_s,
                                         s_ref, o_ref)
            landed = landed or bool(o_ref.on_ground)
        assert sim.time_s == t0
        released = sim.advance(cmd, sc.control_every)
        assert _vec(sim.state) == _vec(s_ref), k
        for f in dataclasses.fields(PlantOutput):
            assert np.array_equal(getattr(sim.output, f.name), getattr(o_ref, f.name)), f.name
        assert len(released) == len(released_ref), k
        for a, b in zip(released, released_ref, strict=True):
            assert type(a) is type(b) and a.time_s == b.time_s
            for f in dataclasses.fields(a):
                assert np.array_equal(getattr(a, f.name), getattr(b, f.name)), f.name
    assert landed == ground
    assert batched > (100 if ground else 300)  # through the batch, not one by one


class _Counting:
    """A plant whose flat_steps is wrapped (the Plant has slots: it cannot be patched)."""

    def __init__(self, plant, flat_steps) -> None:
        self._plant, self.flat_steps = plant, flat_steps

    def __getattr__(self, name):
        return getattr(self._plant, name)


def test_external_inputs_made_ahead_fly_the_same_and_a_switch_discards_them():
    """Simulation.external_ahead (the lockstep plant's, while its peer steps) gives advance()
    the same inputs it would compute itself; a disturbance switch in between discards them
    (the switched models act at once)."""
    sc = load_scenario("paper")
    runs = []
    for ahead in (False, True):
        sim = Simulation(sc, preroll_steps=10, scenario_start_s=0.0)
        ctrl = build_controller("pid", sc)
        st = ctrl.init(truth_estimate(0.0, sim.state))
        states, samples = [], []
        for k in range(150):
            st, out = ctrl.step(st, truth_estimate(sim.time_s, sim.state),
                                sc.trajectory.sample(max(sim.time_s, 0.0)), sc.control_dt_s)
            if ahead:
                sim.external_ahead(sc.control_every)
            if k == 100:  # the paper profile off from here: what was made ahead is stale
                sim.set_switches(dataclasses.replace(sim.switches, paper=0))
            samples += [(type(m).__name__, m.time_s, *np.concatenate(
                [np.ravel(getattr(m, f.name)) for f in dataclasses.fields(m)[1:]]).tolist())
                for m in sim.advance(out.command, sc.control_every)]
            states.append(_vec(sim.state) + np.array(sim.ext.values()).tobytes())
        runs.append((states, samples))
    assert runs[0][0] == runs[1][0] and runs[0][1] == runs[1][1]
    # the switch did act: the paper scenario has no other disturbance, so its inputs are 0
    assert not np.array(sim.ext.values()).any()


def test_truth_values_hold_the_state_and_external_inputs_bit_for_bit():
    """The per-step logs read Simulation.truth_values instead of building state and ext:
    the same floats, and a truth row made from them that agrees with the objects (the lumped
    disturbances against R(q) (f_sp + f/m e3) and ω̇ − J⁻¹ τ, worked out here with numpy)."""
    from companion.geometry import quat_to_rotation
    from sitl_plant.truthlog import truth_columns, truth_row

    sc = load_scenario("paper")
    sim = Simulation(sc, preroll_steps=40)
    af = sc.airframe
    ctrl = build_controller("pid", sc)
    st = ctrl.init(truth_estimate(0.0, sim.state))
    cols = truth_columns(af.n_rotors)
    for k in range(150):
        st, out = ctrl.step(st, truth_estimate(sim.time_s, sim.state),
                            sc.trajectory.sample(max(sim.time_s, 0.0)), sc.control_dt_s)
        sim.advance(out.command, sc.control_every)
        y, w, ext = sim.truth_values()
        s, po = sim.state, sim.output
        assert np.array(y + w).tobytes() == _vec(s), k
        assert ext == sim.ext.values(), k
        row = dict(zip(cols, truth_row(sim.time_s, sim, (1.0, 0.0, 0.0, 0.0)), strict=True))
        got = [row[c] for c in cols[1:13]] + [row[f"rotor{i}_rad_s"] for i in range(8)]
        expect = np.concatenate([s.pos_ned_m, s.vel_ned_m_s, s.euler_rad, s.omega_frd_rad_s,
                                 s.rotor_omega_rad_s])
        assert np.array(got).tobytes() == expect.tobytes(), k
        assert [row[f"wind_{a}_m_s"] for a in "ned"] == sim.ext.wind_ned_m_s.tolist()
        dp = quat_to_rotation(s.q_wxyz) @ (po.specific_force_frd_m_s2
                                           + [0.0, 0.0, po.thrust_n / af.mass_kg])
        deta = po.ang_accel_frd_rad_s2 - po.torque_frd_nm / af.inertia_kg_m2
        np.testing.assert_allclose([row[f"dp_true_{a}_m_s2"] for a in "ned"], dp,
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose([row[f"deta_true_{a}_rad_s2"] for a in "xyz"], deta,
                                   rtol=1e-12, atol=1e-12)
    assert sim.time_s > 0.5  # the paper's disturbances were on for most of it
    assert np.any(np.abs(deta) > 0.1)
