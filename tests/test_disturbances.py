"""Disturbance models: paper profile, Dryden wind and gusts, water jet, scenario builder."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.params import ConfigError
from sitl_plant.disturbances import (
    Composite,
    Gust,
    PaperProfile,
    PaperProfileConfig,
    WaterJet,
    WaterJetConfig,
    Wind,
    WindConfig,
    build_disturbance,
    dryden_filter,
    dryden_low_altitude,
    jet_force_n,
    sample_dryden,
)
from sitl_plant.physics import ExternalInputs

FIELDS = ("force_ned_n", "accel_ned_m_s2", "force_frd_n", "torque_frd_nm",
          "ang_accel_frd_rad_s2", "wind_ned_m_s")


def paper_formula(t: float, step_time: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """The paper's §3 d_p and d_η without noise, written out independently."""
    a, b = 0.1 * math.pi * t, math.pi * t
    dp = np.array([0.6 * math.sin(a) + 0.4 * math.cos(b),
                   0.5 * math.cos(a) + 0.5 * math.sin(b),
                   0.7 * math.sin(a) + 0.3 * math.cos(b)])
    de = np.array([0.5 * math.sin(a) + 0.4 * math.cos(b),
                   0.3 * math.cos(a) + 0.4 * math.sin(b),
                   0.5 * math.sin(a) + 0.3 * math.cos(b)])
    if t >= step_time:
        dp += [2.0, 2.0, 3.0]
        de += [0.9, 0.9, 0.9]
    return dp, de


def nonzero_fields(ext: ExternalInputs) -> set[str]:
    return {f for f in FIELDS if np.any(getattr(ext, f) != 0.0)}


# ---------------------------------------------------------------------------- paper profile


@pytest.mark.parametrize("t", [0.0, 0.37, 1.0, 3.3, 4.999, 5.0, 7.25, 19.9])
def test_paper_matches_closed_form_without_noise(t: float) -> None:
    prof = PaperProfile(PaperProfileConfig(noise=False), seed=0, duration_s=20.0)
    ext = prof.sample(t)
    dp, de = paper_formula(t)
    np.testing.assert_allclose(ext.accel_ned_m_s2, dp, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ext.ang_accel_frd_rad_s2, de, rtol=0, atol=1e-12)


def test_step_only_from_step_time() -> None:
    prof = PaperProfile(PaperProfileConfig(noise=False, sinusoids=False), seed=0, duration_s=10)
    for t in (0.0, 2.0, 4.9, 4.999999):
        assert not nonzero_fields(prof.sample(t))
    for t in (5.0, 5.001, 9.0, 12.0):
        ext = prof.sample(t)
        np.testing.assert_array_equal(ext.accel_ned_m_s2, [2.0, 2.0, 3.0])
        np.testing.assert_array_equal(ext.ang_accel_frd_rad_s2, [0.9, 0.9, 0.9])
    moved = PaperProfile(PaperProfileConfig(noise=False, sinusoids=False, step_time_s=2.0,
                                            step_p=(1.0, -1.0, 0.5)), seed=0, duration_s=10)
    assert not nonzero_fields(moved.sample(1.99))
    np.testing.assert_array_equal(moved.sample(2.0).accel_ned_m_s2, [1.0, -1.0, 0.5])


def test_readings_route_to_the_right_fields() -> None:
    acc = PaperProfile(PaperProfileConfig(reading="acceleration"), seed=3, duration_s=10)
    lit = PaperProfile(PaperProfileConfig(reading="literal"), seed=3, duration_s=10)
    for t in (0.5, 6.0):
        a, b = acc.sample(t), lit.sample(t)
        assert nonzero_fields(a) == {"accel_ned_m_s2", "ang_accel_frd_rad_s2"}
        assert nonzero_fields(b) == {"force_ned_n", "torque_frd_nm"}
        # Same numbers, only the meaning (and so the field) differs.
        np.testing.assert_array_equal(a.accel_ned_m_s2, b.force_ned_n)
        np.testing.assert_array_equal(a.ang_accel_frd_rad_s2, b.torque_frd_nm)


def test_scale_multiplies_everything() -> None:
    base = PaperProfile(PaperProfileConfig(), seed=7, duration_s=10)
    double = PaperProfile(PaperProfileConfig(scale=2.5), seed=7, duration_s=10)
    off = PaperProfile(PaperProfileConfig(scale=0.0), seed=7, duration_s=10)
    for t in (0.123, 4.0, 5.5, 9.99):
        np.testing.assert_allclose(double.sample(t).accel_ned_m_s2,
                                   2.5 * base.sample(t).accel_ned_m_s2, rtol=1e-12)
        np.testing.assert_allclose(double.sample(t).ang_accel_frd_rad_s2,
                                   2.5 * base.sample(t).ang_accel_frd_rad_s2, rtol=1e-12)
        assert not nonzero_fields(off.sample(t))


def test_components_sum_to_sample() -> None:
    prof = PaperProfile(PaperProfileConfig(), seed=11, duration_s=10)
    for t in (1.234, 6.789):
        c = prof.components(t)
        ext = prof.sample(t)
        np.testing.assert_allclose(c.sinusoid_p + c.noise_p + c.step_p, ext.accel_ned_m_s2,
                                   atol=1e-12)
        np.testing.assert_allclose(c.sinusoid_eta + c.noise_eta + c.step_eta,
                                   ext.ang_accel_frd_rad_s2, atol=1e-12)


def noise_only(seed: int, duration_s: float = 600.0, **kw: float) -> PaperProfile:
    cfg = PaperProfileConfig(sinusoids=False, step=False, **kw)
    return PaperProfile(cfg, seed=seed, duration_s=duration_s)


def test_noise_std_and_seeding() -> None:
    prof = noise_only(1, noise_std_p=0.05, noise_std_eta=0.2)
    seq = prof.noise_sequence  # 60 001 samples per channel
    np.testing.assert_allclose(seq[:, :3].std(axis=0), 0.05, rtol=0.03)
    np.testing.assert_allclose(seq[:, 3:].std(axis=0), 0.2, rtol=0.03)
    assert np.all(np.abs(seq.mean(axis=0)) < 4 * np.array([0.05] * 3 + [0.2] * 3) / 245)
    # White: adjacent grid samples uncorrelated; channels uncorrelated.
    assert abs(np.corrcoef(seq[:-1, 0], seq[1:, 0])[0, 1]) < 0.02
    assert abs(np.corrcoef(seq[:, 0], seq[:, 4])[0, 1]) < 0.02
    # Samples read through sample() are the sequence values.
    for k in (0, 17, 12345):
        np.testing.assert_array_equal(prof.sample(k * 0.01 + 0.004).accel_ned_m_s2, seq[k, :3])
    np.testing.assert_array_equal(noise_only(1).noise_sequence, noise_only(1).noise_sequence)
    assert not np.allclose(noise_only(1, 10).noise_sequence, noise_only(2, 10).noise_sequence)


def test_noise_zero_order_hold_on_grid() -> None:
    prof = noise_only(5, duration_s=2.0, noise_sample_s=0.01)
    seq = prof.noise_sequence
    # A 1 kHz physics clock n·dt, including points that land a rounding error below k·Ts.
    for n in range(0, 2000):
        t = n * 0.001
        np.testing.assert_array_equal(prof.sample(t).accel_ned_m_s2, seq[n // 10, :3])
    # Values change at the grid points and only there.
    assert np.all(prof.sample(0.29).accel_ned_m_s2 == seq[29, :3])
    assert np.all(prof.sample(0.2899).accel_ned_m_s2 == seq[28, :3])


def test_beyond_duration_holds_last_value_and_negative_time_raises() -> None:
    prof = noise_only(5, duration_s=1.0)
    last = prof.noise_sequence[-1, :3]
    for t in (1.0, 1.5, 100.0):
        np.testing.assert_array_equal(prof.sample(t).accel_ned_m_s2, last)
    with pytest.raises(ValueError):
        prof.sample(-0.001)


def test_sample_arrays_are_fresh() -> None:
    prof = PaperProfile(PaperProfileConfig(), seed=0, duration_s=1.0)
    a = prof.sample(0.5)
    a.accel_ned_m_s2[:] = 99.0
    assert np.all(prof.sample(0.5).accel_ned_m_s2 != 99.0)
    with pytest.raises(ValueError):
        a.force_ned_n[0] = 1.0  # the shared zero is read-only


# ---------------------------------------------------------------------------- wind


def autocorr(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x) * len(x) / (len(x) - lag))


def test_dryden_std_and_correlation_match_length_scales() -> None:
    cfg = WindConfig(turbulence="explicit", sigma_u_m_s=1.2, sigma_v_m_s=0.8, sigma_w_m_s=0.5,
                     length_u_m=20.0, length_v_m=20.0, length_w_m=10.0, airspeed_m_s=10.0,
                     sample_s=0.05)
    wind = Wind(cfg, seed=42, duration_s=3000.0)
    uvw = wind.turbulence_uvw_m_s
    np.testing.assert_allclose(uvw.std(axis=0), [1.2, 0.8, 0.5], rtol=0.15)
    # v and w decorrelate fast enough here for a tighter check (≈ 2 % standard error).
    np.testing.assert_allclose(uvw.std(axis=0)[1:], [0.8, 0.5], rtol=0.05)
    # u: R(τ) = σ² exp(−Vτ/L) → e^{-1} at τ = L/V = 2 s (40 samples).
    assert autocorr(uvw[:, 0], 40) == pytest.approx(math.exp(-1.0), abs=0.08)
    assert autocorr(uvw[:, 0], 80) == pytest.approx(math.exp(-2.0), abs=0.08)
    # v, w: R(τ) = σ² exp(−x)(1 − x/2), x = Vτ/L → e^{-1}/2 at τ = L/V.
    assert autocorr(uvw[:, 1], 40) == pytest.approx(0.5 * math.exp(-1.0), abs=0.08)
    assert autocorr(uvw[:, 2], 20) == pytest.approx(0.5 * math.exp(-1.0), abs=0.08)
    assert autocorr(uvw[:, 2], 40) == pytest.approx(0.0, abs=0.08)  # zero crossing at x = 2
    # Axes are independent.
    assert abs(np.corrcoef(uvw[:, 0], uvw[:, 1])[0, 1]) < 0.1


@pytest.mark.parametrize("axis", ["u", "w"])
def test_dryden_discretisation_is_exact_for_coarse_steps(axis: str) -> None:
    # Sample time 5× the filter time constant: a ZOH-input discretisation would get the
    # variance badly wrong, the exact (Van Loan) one keeps σ² and R(Ts).
    sigma, length, v, ts = 0.7, 2.0, 10.0, 1.0
    num, den = dryden_filter(sigma, length, v, axis)
    y = sample_dryden(num, den, ts, 40000, np.random.default_rng(0))
    assert y.std() == pytest.approx(sigma, rel=0.03)
    x = v * ts / length
    expected = math.exp(-x) if axis == "u" else math.exp(-x) * (1 - x / 2)
    assert autocorr(y, 1) == pytest.approx(expected, abs=0.02)


def test_dryden_low_altitude_formulas() -> None:
    sigma, length = dryden_low_altitude(5.0, 5.0)
    h = 5.0 / 0.3048
    base = 0.177 + 0.000823 * h
    assert sigma[2] == pytest.approx(0.5)
    assert sigma[0] == sigma[1] == pytest.approx(0.5 / base**0.4)
    assert length[2] == pytest.approx(5.0)
    assert length[0] == length[1] == pytest.approx(h / base**1.2 * 0.3048)
    # Below 10 ft the altitude is clamped.
    _, low = dryden_low_altitude(1.0, 5.0)
    assert low[2] == pytest.approx(3.048)
    wind = Wind(WindConfig(altitude_m=5.0, wind_speed_6m_m_s=5.0), seed=0, duration_s=1.0)
    np.testing.assert_allclose(wind.sigma_uvw_m_s, sigma)


def test_turbulence_axes_follow_mean_wind_and_hold() -> None:
    cfg = WindConfig(mean_ned_m_s=(0.0, 3.0, 0.0), turbulence="explicit", sigma_u_m_s=1.0,
                     sigma_v_m_s=0.0, sigma_w_m_s=0.0, sample_s=0.01)
    wind = Wind(cfg, seed=1, duration_s=5.0)
    east = np.array([wind.wind_ned_m_s(0.001 * n) for n in range(5000)])
    assert np.all(np.abs(east[:, 0]) < 1e-12) and np.all(east[:, 2] == 0.0)
    assert east[:, 1].std() > 0.01
    u = wind.turbulence_uvw_m_s[:, 0]
    np.testing.assert_allclose(east[::10, 1], 3.0 + u[:500], atol=1e-12)  # ZOH on the grid
    np.testing.assert_array_equal(wind.wind_ned_m_s(50.0), wind.wind_ned_m_s(5.0))


def test_wind_seeded() -> None:
    def w(seed: int) -> np.ndarray:
        return Wind(WindConfig(), seed=seed, duration_s=10.0).turbulence_uvw_m_s

    np.testing.assert_array_equal(w(3), w(3))
    assert not np.allclose(w(3), w(4))


def test_gust_one_minus_cosine() -> None:
    gust = Gust(start_s=2.0, duration_s=1.0, amplitude_ned_m_s=(4.0, -2.0, 1.0))
    wind = Wind(WindConfig(turbulence="off", gusts=(gust,)), seed=0, duration_s=5.0)
    amp = np.array([4.0, -2.0, 1.0])
    np.testing.assert_allclose(wind.sample(2.5).wind_ned_m_s, amp, atol=1e-12)  # peak
    np.testing.assert_allclose(wind.wind_ned_m_s(2.25), amp * 0.5, atol=1e-12)
    np.testing.assert_allclose(wind.wind_ned_m_s(2.1), amp * 0.5 * (1 - math.cos(0.2 * math.pi)),
                               atol=1e-12)
    for t in (0.0, 1.99, 3.01, 4.0):
        np.testing.assert_array_equal(wind.wind_ned_m_s(t), np.zeros(3))
    assert nonzero_fields(wind.sample(2.5)) == {"wind_ned_m_s"}


# ---------------------------------------------------------------------------- water jet


def test_jet_force_magnitude_matches_rule_of_thumb() -> None:
    for q, p in ((3.0, 15.0), (6.0, 30.0), (1.0, 100.0)):
        assert jet_force_n(q, p) == pytest.approx(0.236 * q * math.sqrt(p), rel=2e-3)
    assert jet_force_n(3.0, 15.0) == pytest.approx(2.74, abs=0.01)
    assert jet_force_n(6.0, 30.0) == pytest.approx(7.7, abs=0.05)
    assert jet_force_n(3.0, 15.0, velocity_coeff=0.9) == pytest.approx(0.9 * 2.7386, rel=1e-4)


def test_jet_direction_and_torque() -> None:
    axis = np.array([0.0, 1.0, 1.0])
    r = np.array([0.3, -0.05, 0.1])
    jet = WaterJet(WaterJetConfig(nozzle_axis_frd=tuple(axis), nozzle_pos_frd_m=tuple(r),
                                  valve=((0.0, math.inf),), ramp_s=0.0))
    ext = jet.sample(1.0)
    f = ext.force_frd_n
    assert math.sqrt(f @ f) == pytest.approx(jet_force_n(3.0, 15.0), rel=1e-12)
    np.testing.assert_allclose(f / math.sqrt(f @ f), -axis / math.sqrt(2.0), atol=1e-12)
    np.testing.assert_allclose(ext.torque_frd_nm, np.cross(r, f), atol=1e-12)
    assert nonzero_fields(ext) == {"force_frd_n", "torque_frd_nm"}
    default = WaterJet().sample(10.0)  # forward jet pushes backward
    assert default.force_frd_n[0] < 0 and default.force_frd_n[1:].tolist() == [0.0, 0.0]


@pytest.mark.parametrize("shape", ["cosine", "linear"])
def test_jet_valve_ramps(shape: str) -> None:
    ramp = 0.4
    jet = WaterJet(WaterJetConfig(valve=((1.0, 3.0), (5.0, 6.0)), ramp_s=ramp,
                                  ramp_shape=shape))

    def expected(s: float) -> float:
        s = min(max(s, 0.0), 1.0)
        return 0.5 * (1 - math.cos(math.pi * s)) if shape == "cosine" else s

    for dt in (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5):
        assert jet.level(1.0 + dt) == pytest.approx(expected(dt / ramp), abs=1e-12)
        assert jet.level(3.0 + dt) == pytest.approx(1.0 - expected(dt / ramp), abs=1e-12)
    assert jet.level(0.99) == 0.0 and jet.level(2.0) == 1.0 and jet.level(4.0) == 0.0
    assert jet.level(5.5) == 1.0 and jet.level(6.5) == 0.0
    f_full = jet.full_force_frd_n
    np.testing.assert_allclose(jet.sample(1.2).force_frd_n, expected(0.5) * f_full, atol=1e-12)
    assert not nonzero_fields(jet.sample(0.5))


def test_jet_short_pulse_is_continuous() -> None:
    jet = WaterJet(WaterJetConfig(valve=((1.0, 1.1),), ramp_s=0.4))
    levels = [jet.level(1.0 + 0.001 * n) for n in range(600)]
    assert max(levels) < 0.5  # never fully open
    assert max(abs(a - b) for a, b in zip(levels, levels[1:], strict=False)) < 0.01
    assert levels[-1] == 0.0


# ---------------------------------------------------------------------------- builder


def test_build_routes_and_sums() -> None:
    tables = [
        {"type": "paper", "reading": "acceleration", "noise": False},
        {"type": "wind", "mean_ned_m_s": [1.0, 0.0, 0.0], "turbulence": "off"},
        {"type": "jet", "flow_l_min": 6.0, "pressure_bar": 30.0, "valve": [[0.0, 10.0]],
         "ramp_s": 0.0},
    ]
    dist = build_disturbance(tables, seed=1, duration_s=10.0, source="s.toml")
    assert isinstance(dist, Composite)
    ext = dist.sample(6.0)
    dp, de = paper_formula(6.0)
    np.testing.assert_allclose(ext.accel_ned_m_s2, dp, atol=1e-12)
    np.testing.assert_allclose(ext.ang_accel_frd_rad_s2, de, atol=1e-12)
    np.testing.assert_allclose(ext.wind_ned_m_s, [1.0, 0.0, 0.0])
    assert ext.force_frd_n[0] == pytest.approx(-jet_force_n(6.0, 30.0))
    empty = build_disturbance([], seed=1, duration_s=1.0, source="s.toml")
    assert not nonzero_fields(empty.sample(0.5))
    single = build_disturbance(tables[:1], seed=1, duration_s=10.0, source="s.toml")
    assert isinstance(single, PaperProfile)


def test_build_seeds_are_independent_per_model() -> None:
    paper = {"type": "paper"}
    a = build_disturbance([paper], seed=9, duration_s=5.0, source="x")
    b = build_disturbance([paper, {"type": "wind"}], seed=9, duration_s=5.0, source="x")
    c = build_disturbance([paper, paper], seed=9, duration_s=5.0, source="x")
    d = build_disturbance([paper], seed=10, duration_s=5.0, source="x")
    assert isinstance(a, PaperProfile) and isinstance(b, Composite) and isinstance(c, Composite)
    np.testing.assert_array_equal(a.noise_sequence, b.models[0].noise_sequence)
    assert not np.allclose(c.models[0].noise_sequence, c.models[1].noise_sequence)
    assert not np.allclose(a.noise_sequence, d.noise_sequence)


@pytest.mark.parametrize(
    ("tables", "needles"),
    [
        ([{"type": "tornado"}], ["scn.toml", "disturbance[0]", "type", "'paper'"]),
        ([{}], ["disturbance[0]", "type"]),
        ([{"type": "paper"}, {"type": "paper", "noise_std": 1.0}],
         ["disturbance[1]", "noise_std", "allowed", "noise_std_p"]),
        ([{"type": "paper", "noise_std_p": 20.0}],
         ["disturbance[0]", "noise_std_p", "[0, 10]"]),
        ([{"type": "paper", "reading": "newton"}], ["reading", "'literal'"]),
        ([{"type": "paper", "step_p": [1.0, 2.0]}], ["step_p", "3 numbers"]),
        ([{"type": "paper", "step_eta": [1.0, 2.0, 1e3]}], ["step_eta[2]", "[-100, 100]"]),
        ([{"type": "paper", "noise": 1}], ["noise", "true or false"]),
        ([{"type": "wind", "sigma_u_m_s": 1.0}], ["sigma_u_m_s", "turbulence = 'altitude'"]),
        ([{"type": "wind", "airspeed_m_s": -1.0}], ["airspeed_m_s", "[0, 100]"]),
        ([{"type": "wind", "gusts": [{"start_s": 1.0, "duration_s": 0.0,
                                      "amplitude_ned_m_s": [1, 0, 0]}]}],
         ["gusts[0].duration_s", "[0.01, 1000]"]),
        ([{"type": "wind", "gusts": [{"start_s": 1.0, "amplitude_ned_m_s": [1, 0, 0]}]}],
         ["gusts[0]", "duration_s"]),
        ([{"type": "jet", "pressure_bar": 900.0}], ["pressure_bar", "[0, 500]", "bar"]),
        ([{"type": "jet", "ramp_s": 9.0}], ["ramp_s", "[0, 5]"]),
        ([{"type": "jet", "valve": [[2.0, 1.0]]}], ["valve[0]", "close_s"]),
        ([{"type": "jet", "valve": [[0.0, 3.0], [2.0, 4.0]]}], ["valve[1]", "previous"]),
        ([{"type": "jet", "nozzle_axis_frd": [0.0, 0.0, 0.0]}],
         ["disturbance[0]", "nozzle_axis_frd", "non-zero"]),
    ],
)
def test_build_errors_name_source_field_and_range(tables: list, needles: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        build_disturbance(tables, seed=0, duration_s=10.0, source="scn.toml")
    msg = str(info.value)
    assert "scn.toml" in msg
    for needle in needles:
        assert needle in msg, msg


def test_direct_construction_validates() -> None:
    with pytest.raises(ConfigError, match="noise_std_eta"):
        PaperProfileConfig(noise_std_eta=-1.0)
    with pytest.raises(ConfigError, match="mean_ned_m_s"):
        WindConfig(mean_ned_m_s=(1.0, 2.0))
    cfg = WaterJetConfig(nozzle_pos_frd_m=np.array([0.1, 0.0, 0.0]))
    assert cfg.nozzle_pos_frd_m == (0.1, 0.0, 0.0)
