"""Sensor suite: rates, latency, noise, bias, determinism and configuration."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.geometry import euler_to_quat, quat_to_euler
from companion.params import ConfigError
from companion.types import AttitudeSample, ImuSample, PositionSample
from sitl_plant.physics import PlantOutput, RigidBodyState
from sitl_plant.sensors import (
    AttitudeSensorConfig,
    ImuSensorConfig,
    PositionSensorConfig,
    SensorConfig,
    SensorSuite,
    sensor_config_from_dict,
)

DT_S = 0.001
KINDS = (ImuSample, AttitudeSample, PositionSample)


def truth(t: float, moving: bool = True) -> tuple[RigidBodyState, PlantOutput]:
    """A smoothly varying (or constant) truth, so stale or mixed-up samples would show."""
    w = 1.0 if moving else 0.0
    euler = np.array([0.1 * math.sin(w * t), -0.2 * math.cos(w * 2 * t), 0.5 + w * 0.3 * t])
    state = RigidBodyState(
        pos_ned_m=np.array([1.0 + w * t, -2.0 * w * t * t, -3.0]),
        vel_ned_m_s=np.array([w * 1.0, -4.0 * w * t, 0.25]),
        q_wxyz=euler_to_quat(euler),
        omega_frd_rad_s=np.array([0.01, -0.02 + w * 0.1 * t, 0.3]),
        rotor_omega_rad_s=np.full(8, 600.0),
    )
    out = PlantOutput(
        specific_force_frd_m_s2=np.array([0.1 * w * t, -0.2, -9.81]),
        accel_ned_m_s2=np.zeros(3), ang_accel_frd_rad_s2=np.zeros(3), thrust_n=11.0,
        torque_frd_nm=np.zeros(3), drag_frd_n=np.zeros(3), on_ground=False,
    )
    return state, out


def run(suite: SensorSuite, duration_s: float, dt_s: float = DT_S, moving: bool = True
        ) -> list[tuple[float, object]]:
    """Poll at every step; return (release time, measurement) pairs."""
    got = []
    fixed = truth(0.0, moving=False) if not moving else None
    for n in range(int(round(duration_s / dt_s)) + 1):
        t = n * dt_s
        st, out = fixed if fixed is not None else truth(t)
        for m in suite.poll(t, st, out):
            got.append((t, m))
    return got


def of(kind: type, got: list) -> list:
    return [m for _, m in got if isinstance(m, kind)]


def test_rates_grid_and_release_order() -> None:
    got = run(SensorSuite(SensorConfig(), seed=1), 1.2)
    counts = {k: sum(1 for _, m in got if isinstance(m, k) and m.time_s < 1.0 - 1e-9)
              for k in KINDS}
    assert counts == {ImuSample: 250, AttitudeSample: 250, PositionSample: 25}
    for kind, rate in ((ImuSample, 250.0), (AttitudeSample, 250.0), (PositionSample, 25.0)):
        times = np.array([m.time_s for m in of(kind, got)])
        np.testing.assert_allclose(times, np.arange(len(times)) / rate, atol=1e-12)
    releases = [r for r, _ in got]
    assert releases == sorted(releases)
    pos_rate = dataclasses.replace(PositionSensorConfig(), rate_hz=50.0)
    got50 = run(SensorSuite(SensorConfig(position=pos_rate), seed=1), 1.0)
    assert sum(1 for m in of(PositionSample, got50) if m.time_s < 1.0 - 1e-9) == 50


def test_latency_is_release_time_minus_sample_time() -> None:
    got = run(SensorSuite(SensorConfig(), seed=1), 0.5)
    for kind, lat in ((ImuSample, 0.002), (AttitudeSample, 0.004), (PositionSample, 0.02)):
        delays = np.array([r - m.time_s for r, m in got if isinstance(m, kind)])
        np.testing.assert_allclose(delays, lat, atol=1e-9)
    # A latency off the physics grid is released at the first step after it.
    cfg = SensorConfig(imu=dataclasses.replace(ImuSensorConfig(), latency_s=0.0025))
    delays = [r - m.time_s for r, m in run(SensorSuite(cfg, seed=1), 0.2)
              if isinstance(m, ImuSample)]
    np.testing.assert_allclose(delays, 0.003, atol=1e-9)
    zero = SensorConfig(attitude=dataclasses.replace(AttitudeSensorConfig(), latency_s=0.0))
    assert all(r == pytest.approx(m.time_s, abs=1e-9) for r, m in run(SensorSuite(zero, seed=1),
                                                                       0.1)
               if isinstance(m, AttitudeSample))


def test_ideal_sensors_return_truth_at_sample_time_exactly() -> None:
    got = run(SensorSuite(SensorConfig.ideal(), seed=3), 1.0)
    assert len(got) > 500
    for _, m in got:
        st, out = truth(round(m.time_s / DT_S) * DT_S)
        if isinstance(m, ImuSample):
            np.testing.assert_array_equal(m.accel_frd_m_s2, out.specific_force_frd_m_s2)
            np.testing.assert_array_equal(m.gyro_frd_rad_s, st.omega_frd_rad_s)
        elif isinstance(m, AttitudeSample):
            np.testing.assert_array_equal(m.euler_rad, quat_to_euler(st.q_wxyz))
            np.testing.assert_array_equal(m.omega_frd_rad_s, st.omega_frd_rad_s)
        else:
            np.testing.assert_array_equal(m.pos_ned_m, st.pos_ned_m)
            np.testing.assert_array_equal(m.vel_ned_m_s, st.vel_ned_m_s)


def errors(got: list, kind: type) -> np.ndarray:
    """(N, 6) measurement − truth for a constant truth."""
    st, out = truth(0.0, moving=False)
    rows = []
    for m in of(kind, got):
        if kind is ImuSample:
            rows.append(np.r_[m.accel_frd_m_s2 - out.specific_force_frd_m_s2,
                              m.gyro_frd_rad_s - st.omega_frd_rad_s])
        elif kind is AttitudeSample:
            rows.append(np.r_[m.euler_rad - quat_to_euler(st.q_wxyz),
                              m.omega_frd_rad_s - st.omega_frd_rad_s])
        else:
            rows.append(np.r_[m.pos_ned_m - st.pos_ned_m, m.vel_ned_m_s - st.vel_ned_m_s])
    return np.array(rows)


def test_noise_std_and_bias() -> None:
    suite = SensorSuite(SensorConfig(), seed=5)
    got = run(suite, 40.0, moving=False)
    cases = (
        (ImuSample, [0.05] * 3 + [0.003] * 3,
         np.r_[suite.accel_bias_frd_m_s2, suite.gyro_bias_frd_rad_s]),
        (AttitudeSample, [0.002, 0.002, 0.005] + [0.005] * 3,
         np.r_[suite.attitude_euler_bias_rad, suite.attitude_rate_bias_rad_s]),
        (PositionSample, [0.01, 0.01, 0.02] + [0.02] * 3,
         np.r_[suite.position_bias_ned_m, suite.velocity_bias_ned_m_s]),
    )
    for kind, sigma, bias in cases:
        err = errors(got, kind)
        n = len(err)
        np.testing.assert_allclose(err.std(axis=0), sigma, rtol=0.1)
        np.testing.assert_allclose(err.mean(axis=0), bias, atol=4.5 * np.max(sigma) / math.sqrt(n))
    assert np.all(suite.position_bias_ned_m == 0.0)  # RTK default: no position bias
    assert np.any(suite.accel_bias_frd_m_s2 != 0.0)
    with pytest.raises(ValueError):
        suite.accel_bias_frd_m_s2[0] = 1.0


def test_bias_is_constant_when_noise_is_off() -> None:
    imu = dataclasses.replace(ImuSensorConfig(), accel_noise_m_s2=0.0, gyro_noise_rad_s=0.0,
                              accel_bias_m_s2=0.5, gyro_bias_rad_s=0.1)
    pos = dataclasses.replace(PositionSensorConfig(), pos_noise_h_m=0.0, pos_noise_v_m=0.0,
                              vel_noise_m_s=0.0, pos_bias_h_m=0.3, pos_bias_v_m=0.4)
    suite = SensorSuite(SensorConfig(imu=imu, position=pos), seed=2)
    got = run(suite, 2.0, moving=False)
    err = errors(got, ImuSample)
    np.testing.assert_allclose(err, np.tile(np.r_[suite.accel_bias_frd_m_s2,
                                                  suite.gyro_bias_frd_rad_s], (len(err), 1)),
                               atol=1e-12)
    perr = errors(got, PositionSample)[:, :3]
    np.testing.assert_allclose(perr, np.tile(suite.position_bias_ned_m, (len(perr), 1)),
                               atol=1e-12)
    assert abs(suite.position_bias_ned_m[2]) > 0


def flat(got: list) -> np.ndarray:
    rows = []
    for _, m in got:
        vals = [getattr(m, f.name) for f in dataclasses.fields(m)]
        rows.append(np.concatenate([np.atleast_1d(v) for v in vals]))
    return np.array(rows)


def test_deterministic_for_a_seed_and_independent_of_poll_step() -> None:
    a = flat(run(SensorSuite(SensorConfig(), seed=11), 0.5, moving=False))
    b = flat(run(SensorSuite(SensorConfig(), seed=11), 0.5, moving=False))
    c = flat(run(SensorSuite(SensorConfig(), seed=12), 0.5, moving=False))
    np.testing.assert_array_equal(a, b)
    assert a.shape == c.shape and not np.allclose(a, c)
    # Halving the physics step: same samples, same noise (per-sensor streams).
    fine = run(SensorSuite(SensorConfig(), seed=11), 0.5, dt_s=0.0005, moving=False)
    coarse = run(SensorSuite(SensorConfig(), seed=11), 0.5, moving=False)
    key = lambda got: sorted(((type(m).__name__, round(m.time_s, 9)), i)  # noqa: E731
                             for i, (_, m) in enumerate(got))
    fine_by = {k: flat([fine[i]])[0] for k, i in key(fine)}
    coarse_by = {k: flat([coarse[i]])[0] for k, i in key(coarse)}
    common = set(fine_by) & set(coarse_by)
    assert len(common) > 200
    for k in common:
        np.testing.assert_array_equal(fine_by[k], coarse_by[k])


def test_measurement_arrays_are_fresh() -> None:
    suite = SensorSuite(SensorConfig.ideal(), seed=0)
    st, out = truth(0.0)
    ms = suite.poll(0.0, st, out) + suite.poll(0.005, st, out) + suite.poll(0.02, st, out)
    assert {type(m) for m in ms} == set(KINDS)
    arrays = [getattr(m, f.name) for m in ms for f in dataclasses.fields(m)
              if isinstance(getattr(m, f.name), np.ndarray)]
    for i, x in enumerate(arrays):
        for y in arrays[i + 1:]:
            assert not np.shares_memory(x, y)
        for src in (st.pos_ned_m, st.vel_ned_m_s, st.omega_frd_rad_s,
                    out.specific_force_frd_m_s2):
            assert not np.shares_memory(x, src)


def test_angles_are_wrapped() -> None:
    att = dataclasses.replace(AttitudeSensorConfig(), euler_noise_yaw_rad=0.1)
    suite = SensorSuite(SensorConfig(attitude=att), seed=4)
    st = dataclasses.replace(truth(0.0)[0], q_wxyz=euler_to_quat(np.array([0.0, 0.0, math.pi])))
    out = truth(0.0)[1]
    yaws = []
    for n in range(2000):
        yaws += [m.euler_rad[2] for m in suite.poll(n * DT_S, st, out)
                 if isinstance(m, AttitudeSample)]
    yaws = np.array(yaws)
    assert np.all((yaws > -math.pi) & (yaws <= math.pi))
    assert np.any(yaws < 0) and np.any(yaws > 0)  # noise straddles ±π


def test_nothing_due_returns_empty() -> None:
    suite = SensorSuite(SensorConfig(), seed=0)
    st, out = truth(0.0)
    suite.poll(0.0, st, out)
    assert suite.poll(0.0005, st, out) == []
    assert suite.pending == 3  # all three taken at t = 0, none released yet
    assert any(isinstance(m, ImuSample) for m in suite.poll(0.002, st, out))


def test_grid_starts_at_first_poll_and_accepts_seed_sequence() -> None:
    suite = SensorSuite(SensorConfig.ideal(), seed=np.random.SeedSequence([3, 1]))
    st, out = truth(0.0)
    got = []
    for n in range(-1003, 200):  # a pre-roll from t = −1.003 s
        got += suite.poll(n * DT_S, st, out)
    imu_times = [m.time_s for m in got if isinstance(m, ImuSample)]
    pos_times = [m.time_s for m in got if isinstance(m, PositionSample)]
    assert imu_times[0] == pytest.approx(-1.0, abs=1e-12)
    np.testing.assert_allclose(np.diff(imu_times), 0.004, atol=1e-12)
    assert pos_times[0] == pytest.approx(-1.0, abs=1e-12)
    assert any(abs(t) < 1e-12 for t in pos_times)


def test_config_from_dict() -> None:
    cfg = sensor_config_from_dict({"position": {"rate_hz": 10}, "imu": {"latency_s": 0.0},
                                   "noise_scale": 0.5}, "s.toml")
    assert cfg.position.rate_hz == 10.0 and cfg.imu.latency_s == 0.0
    assert cfg.noise_scale == 0.5 and cfg.attitude == AttitudeSensorConfig()
    assert sensor_config_from_dict({}, "s.toml") == SensorConfig()
    half = SensorSuite(cfg, seed=1)
    full = SensorSuite(dataclasses.replace(cfg, noise_scale=1.0), seed=1)
    np.testing.assert_allclose(half.accel_bias_frd_m_s2, 0.5 * full.accel_bias_frd_m_s2)


@pytest.mark.parametrize(
    ("d", "needles"),
    [
        ({"gps": {}}, ["s.toml", "gps", "allowed"]),
        ({"position": {"rate_hz": 60}}, ["s.toml", "sensors.position", "rate_hz", "[10, 50]"]),
        ({"imu": {"accel_noise": 0.1}}, ["sensors.imu", "accel_noise", "accel_noise_m_s2"]),
        ({"attitude": {"latency_s": -0.1}}, ["latency_s", "[0, 0.5]"]),
        ({"attitude": 3}, ["sensors.attitude", "table"]),
        ({"noise_scale": 1000}, ["noise_scale", "[0, 100]"]),
        ({"noise_scale": True}, ["noise_scale"]),
    ],
)
def test_config_errors(d: dict, needles: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        sensor_config_from_dict(d, "s.toml")
    for needle in needles:
        assert needle in str(info.value), str(info.value)
