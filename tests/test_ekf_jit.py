"""The compiled EKF step (companion/estimation/ekf_jit.py) against the filterpy reference path.

Both run the same arithmetic; BLAS and the 6×6 Cholesky may round differently, so results
agree to ~1e-12 relative, not bit for bit. Cases are drawn from a seeded generator: states
across the flight envelope, covariances from a real flight plus random SPD perturbations,
sample sets with rejections, gating, several prediction sub-steps and none.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.estimation.ekf import (
    N_X,
    EkfConfig,
    EkfState,
    ekf_init,
    ekf_step,
)
from companion.types import AttitudeSample, ImuSample, PositionSample

CONFIGS = (
    EkfConfig(),
    EkfConfig(nis_gate_prob=0.99),  # gate on: some random samples are outliers
    EkfConfig(latency_comp=0),
    EkfConfig(max_dt_s=0.001),  # several sub-steps per call
)


def _random_state(rng: np.random.Generator) -> EkfState:
    x = np.empty(N_X)
    x[0:3] = rng.normal(0.0, 5.0, 3)
    x[3:6] = rng.normal(0.0, 2.0, 3)
    x[6:8] = rng.uniform(-0.7, 0.7, 2)
    x[8] = rng.uniform(-math.pi, math.pi)
    x[9:12] = rng.normal(0.0, 1.0, 3)
    x[12:15] = rng.normal(0.0, 0.05, 3)
    x[15:18] = rng.normal(0.0, 3.0, 3)
    x[18:24] = rng.normal(0.0, 0.002, 6)
    base = ekf_init(EkfConfig(), AttitudeSample(0.0, x[6:9], x[9:12]),
                    PositionSample(0.0, x[0:3], x[3:6]))
    a = rng.normal(0.0, 1e-3, (N_X, 3))
    p = base.P + a @ a.T  # stays SPD, with correlations across all blocks
    x.flags.writeable = False
    p.flags.writeable = False
    acc = np.array([0.0, 0.0, -9.81]) + rng.normal(0.0, 1.0, 3)
    acc.flags.writeable = False
    return EkfState(1.0, x, p, acc)


def _random_samples(rng: np.random.Generator, s: EkfState, t_s: float) -> list:
    out: list = []
    for _ in range(rng.integers(0, 3)):
        out.append(ImuSample(t_s - 0.002, np.array([0.0, 0.0, -9.81]) + rng.normal(0, 2, 3),
                             np.zeros(3)))
    for _ in range(rng.integers(0, 4)):
        kind = rng.integers(0, 6)
        age = rng.uniform(-0.001, 0.03)  # some from the future: rejected
        t = t_s - age
        if kind == 0:  # non-finite: rejected
            out.append(AttitudeSample(t, np.array([np.nan, 0.0, 0.0]), np.zeros(3)))
        elif kind in (1, 2, 3):  # near the state at the sample time; kind 3 an outlier
            e = s.x[6:9] - age * s.x[9:12] + rng.normal(0.0, 0.002 if kind < 3 else 0.5, 3)
            e[2] = math.pi - (math.pi - e[2]) % (2 * math.pi)
            e[1] = min(max(e[1], -1.5), 1.5)
            out.append(AttitudeSample(t, e, s.x[9:12] - age * s.x[15:18]
                                      + rng.normal(0.0, 0.005, 3)))
        else:
            p = s.x[0:3] - age * s.x[3:6] + rng.normal(0.0, 0.01 if kind < 5 else 2, 3)
            out.append(PositionSample(t, p, s.x[3:6] + rng.normal(0.0, 0.02, 3)))
    return out


def _close(a: np.ndarray, b: np.ndarray, rel: float = 1e-10) -> float:
    """max |a − b| relative to max |a| (the arrays' own scale)."""
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(a))), 1e-300))


@pytest.mark.parametrize("config", CONFIGS, ids=["default", "gate", "no-latcomp", "substeps"])
def test_compiled_step_matches_filterpy_path(config: EkfConfig):
    rng = np.random.default_rng(20261214)
    n_applied = n_gated = n_rejected = 0
    for _ in range(150):
        s0 = _random_state(rng)
        t_s = s0.time_s + float(rng.choice([0.0, 0.001, 0.004, 0.0123]))
        meas = _random_samples(rng, s0, t_s)
        a, ea = ekf_step(s0, meas, t_s, config, compiled=False)
        b, eb = ekf_step(s0, meas, t_s, config, compiled=True)
        assert _close(a.x, b.x) < 1e-12
        assert _close(a.P, b.P) < 1e-12
        np.testing.assert_array_equal(b.P, b.P.T)
        for f in ("time_s", "n_att_applied", "n_pos_applied", "n_att_rejected",
                  "n_pos_rejected", "n_imu_rejected", "n_att_gated", "n_pos_gated"):
            assert getattr(a, f) == getattr(b, f), f
        for f in ("nis_att", "nis_pos"):
            va, vb = getattr(a, f), getattr(b, f)
            assert (math.isnan(va) and math.isnan(vb)) or math.isclose(va, vb, rel_tol=1e-9)
        np.testing.assert_array_equal(a.last_accel_frd_m_s2, b.last_accel_frd_m_s2)
        np.testing.assert_array_equal(eb.pos_ned_m, b.x[0:3])
        assert not b.x.flags.writeable and not b.P.flags.writeable
        assert not np.shares_memory(b.x, s0.x) or b.x is s0.x
        n_applied += b.n_att_applied + b.n_pos_applied
        n_gated += b.n_att_gated + b.n_pos_gated
        n_rejected += b.n_att_rejected + b.n_pos_rejected
    # the cases exercised every branch
    assert n_applied > 50 and n_rejected > 20
    if config.nis_gate_prob > 0:
        assert n_gated > 5


def test_nothing_to_do_returns_the_inputs_and_copies_writable_ones():
    rng = np.random.default_rng(7)
    s0 = _random_state(rng)
    b, _ = ekf_step(s0, [], s0.time_s, EkfConfig())
    assert b.x is s0.x and b.P is s0.P  # read-only inputs are shared, as on the Python path
    w = dataclasses.replace(s0, x=s0.x.copy(), P=s0.P.copy())
    c, _ = ekf_step(w, [], w.time_s, EkfConfig())
    assert c.x is not w.x and not c.x.flags.writeable
    np.testing.assert_array_equal(c.P, w.P)
    w.x[0] = 123.0  # the caller's array stays the caller's
    assert c.x[0] != 123.0


def test_a_not_positive_definite_innovation_is_not_applied_on_either_path():
    rng = np.random.default_rng(3)
    s0 = _random_state(rng)
    p = np.zeros((N_X, N_X))
    cfg = EkfConfig(rp_noise_rad=1e-5, yaw_noise_rad=1e-5, rate_noise_rad_s=1e-5)
    p[6, 6] = -1.0  # a broken covariance: S has a negative pivot
    s_bad = dataclasses.replace(s0, P=p)
    att = AttitudeSample(s0.time_s, s0.x[6:9], s0.x[9:12])
    a, _ = ekf_step(s_bad, [att], s0.time_s, cfg, compiled=False)
    b, _ = ekf_step(s_bad, [att], s0.time_s, cfg, compiled=True)
    assert a.n_att_applied == b.n_att_applied == 0
    assert a.n_att_gated == b.n_att_gated == 1
    assert a.nis_att == b.nis_att == math.inf


def test_a_flight_stays_together():
    """Ten seconds of 250 Hz steps on the paper's helix samples: the two paths, each fed
    its own output, stay within 1e-9 of each other (the filter contracts rounding)."""
    import test_ekf as te  # noqa: PLC0415 - the flight generator of the EKF tests

    orig = te.ekf_step
    try:
        te.ekf_step = lambda *a, **k: orig(*a, **k, compiled=False)
        ref = te._fly(11, duration_s=10.0)
    finally:
        te.ekf_step = orig
    got = te._fly(11, duration_s=10.0)
    assert float(np.max(np.abs(ref.err - got.err))) < 1e-9
    assert _close(ref.final.P, got.final.P) < 1e-9
    assert ref.final.n_att_applied == got.final.n_att_applied == 2500


def test_row_wise_product_is_bitwise_the_column_wise_one():
    """The kernel's out += x aᵀ runs along rows (vectorised) but takes each entry's sum in
    the order of the plain column-wise loop written here: the same bits, on a sparse factor
    with F's shape (the identity plus scattered entries), on a dense one, and on H P's
    shapes (6 × 24 against a 6 × 24 factor, into 6 × 6)."""
    from companion.estimation import ekf_jit  # noqa: PLC0415 - after kernel() compiled it

    def reference(x: np.ndarray, a: np.ndarray, out: np.ndarray) -> None:
        for k in range(a.shape[0]):
            for j in range(a.shape[1]):
                if a[k, j] != 0.0:
                    for i in range(x.shape[0]):
                        out[i, k] += x[i, j] * a[k, j]

    ekf_jit.kernel()
    rng = np.random.default_rng(14)
    for m, k, density in ((N_X, N_X, 0.15), (N_X, N_X, 1.0), (6, 6, 0.2)):
        for _ in range(10):
            x = rng.normal(size=(m, N_X))
            a = rng.normal(size=(k, N_X)) * (rng.random((k, N_X)) < density)
            if k == N_X:
                a += np.eye(N_X)
            q = rng.normal(size=(m, k))
            want, got = q.copy(), q.copy()
            reference(x, a, want)
            ekf_jit._add_mul_sparse_right_t(x, a, got)
            np.testing.assert_array_equal(got, want)
            assert not np.array_equal(got, q)
