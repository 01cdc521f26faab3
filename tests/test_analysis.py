"""The bounds of companion.control.analysis against closed forms and simulation."""

import math

import numpy as np
from scipy.integrate import solve_ivp

from companion.control import analysis as an


def test_lyapunov_bound_is_above_the_tight_peak_gain():
    for gains in [(4.0, 4.0, 20.0), (2.0, 3.0, 8.0), (16.0, 16.0, 40.0)]:
        assert an.lyapunov_bound(*gains, 1.0) >= an.peak_gain(*gains)


def test_peak_gain_equals_dc_gain_for_positive_impulse_response():
    # For k_a = k_b = k the impulse response is non-negative when k_o is large, so ‖h‖₁ = H(0).
    k, ko = 4.0, 20.0
    dc = 1.0 / (ko * (k * k + 1.0))
    assert math.isclose(an.peak_gain(k, k, ko), dc, rel_tol=2e-3)


def test_simulated_worst_case_does_not_exceed_peak_gain():
    k_a, k_b, k_o = 4.0, 4.0, 20.0
    a = an.error_matrix(k_a, k_b, k_o)
    rng = np.random.default_rng(0)
    bound = an.peak_gain(k_a, k_b, k_o)
    for _ in range(5):
        freq = rng.uniform(0.2, 20.0)
        sol = solve_ivp(lambda t, x, f=freq: a @ x + np.array([0, 0, np.sign(np.sin(f * t))]),
                        (0, 20), [0, 0, 0], max_step=1e-3)
        assert np.max(np.abs(sol.y[0][sol.t > 5])) <= bound * 1.001


def test_step_peak_matches_simulation():
    k_a, k_b, k_o, d = 4.0, 4.0, 20.0, 3.0
    a = an.error_matrix(k_a, k_b, k_o)
    sol = solve_ivp(lambda t, x: a @ x, (0, 10), [0, 0, d], max_step=1e-3, rtol=1e-9)
    assert math.isclose(an.step_peak(k_a, k_b, k_o, d), np.max(np.abs(sol.y[0])), rel_tol=1e-3)
