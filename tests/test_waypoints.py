"""Minimum-snap waypoint trajectories: exact pass-through, smoothness, optimality, limits, yaw."""

import math

import numpy as np
import pytest
from numpy.polynomial import Polynomial

from companion.params import ConfigError
from companion.trajectory import Trajectory
from companion.waypoints import MERGE_TOL_M, MinSnapTrajectory

SQUARE = np.array([[0, 0, -5], [5, 0, -5], [5, 5, -6], [0, 5, -5], [0, 0, -5.0]])


def random_waypoints(seed: int, n: int = 7, half_width_m: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-half_width_m, half_width_m, (n, 3)) + np.array([0.0, 0.0, -15.0])


def wrap(a: float) -> float:
    return math.remainder(a, 2.0 * math.pi)


def dense_peaks(tr: MinSnapTrajectory, n: int = 20001) -> tuple[float, float]:
    v = a = 0.0
    for t in np.linspace(-1.0, tr.duration_s + 1.0, n):
        p = tr.sample(float(t))
        v = max(v, float(np.linalg.norm(p.vel_ned_m_s)))
        a = max(a, float(np.linalg.norm(p.acc_ned_m_s2)))
    return v, a


# --- exact pass-through and clamping ------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_passes_through_every_waypoint_at_its_time(seed):
    wp = random_waypoints(seed)
    holds = np.zeros(len(wp))
    holds[2] = 1.5
    tr = MinSnapTrajectory.through(wp, max_speed_m_s=3.0, max_acc_m_s2=2.0, hold_s=holds)
    assert tr.waypoint_times_s[0] == 0.0
    assert np.all(np.diff(tr.waypoint_times_s) > 0.0)
    assert tr.duration_s == pytest.approx(tr.waypoint_times_s[-1])
    for t, w in zip(tr.waypoint_times_s, wp, strict=True):
        assert np.abs(tr.sample(float(t)).pos_ned_m - w).max() < 1e-9
    # during the hold the vehicle sits on the waypoint
    t2 = tr.waypoint_times_s[2]
    assert np.abs(tr.sample(t2 + 1.0).pos_ned_m - wp[2]).max() < 1e-9


def test_clamps_before_start_and_after_end_at_rest():
    tr = MinSnapTrajectory.through(SQUARE, max_speed_m_s=2.0, max_acc_m_s2=1.5, hold_s=0.0)
    for t, w in ((-3.0, SQUARE[0]), (tr.duration_s + 0.01, SQUARE[-1]),
                 (tr.duration_s + 100.0, SQUARE[-1])):
        p = tr.sample(t)
        np.testing.assert_allclose(p.pos_ned_m, w, atol=1e-12)
        for d in (p.vel_ned_m_s, p.acc_ned_m_s2, p.jerk_ned_m_s3):
            np.testing.assert_array_equal(d, np.zeros(3))
    ref: Trajectory = tr  # satisfies the Trajectory protocol
    assert ref.sample(1.0).pos_ned_m.shape == (3,)


def test_consecutive_duplicates_are_merged_and_their_holds_add_up():
    wp = np.array([[0, 0, -5], [10, 0, -5], [10, 0, -5], [10, 10, -5.0]])
    tr = MinSnapTrajectory.through(wp, max_speed_m_s=2.0, max_acc_m_s2=1.5,
                                   hold_s=[0.0, 1.0, 2.0, 0.0])
    t = tr.waypoint_times_s
    assert t[2] == pytest.approx(t[1] + 1.0)  # the repeat "arrives" when the first hold ends
    assert t[3] > t[2] + 2.0
    for tk in (t[1], t[1] + 1.5, t[2] + 1.99):
        p = tr.sample(float(tk))
        np.testing.assert_allclose(p.pos_ned_m, wp[1], atol=1e-9)
        assert np.abs(p.vel_ned_m_s).max() < 1e-9
    # without holds a repeat is simply passed through (no stop)
    tr0 = MinSnapTrajectory.through(wp, max_speed_m_s=2.0, max_acc_m_s2=1.5)
    assert tr0.waypoint_times_s[1] == tr0.waypoint_times_s[2]
    assert np.linalg.norm(tr0.sample(float(tr0.waypoint_times_s[1])).vel_ned_m_s) > 0.1
    # a near-repeat within the merge tolerance is passed within that tolerance
    wp_near = wp.copy()
    wp_near[2, 0] += 0.5 * MERGE_TOL_M
    trn = MinSnapTrajectory.through(wp_near, max_speed_m_s=2.0, max_acc_m_s2=1.5)
    assert np.abs(trn.sample(float(trn.waypoint_times_s[2])).pos_ned_m - wp_near[2]).max() \
        <= MERGE_TOL_M


# --- smoothness, boundary conditions, optimality ------------------------------------------

@pytest.mark.parametrize("seed", [3, 4])
def test_interior_knots_are_c3_and_min_snap_makes_them_c6(seed):
    tr = MinSnapTrajectory.through(random_waypoints(seed), max_speed_m_s=3.0, max_acc_m_s2=2.0)
    jumps7 = []
    for tk in tr.waypoint_times_s[1:-1]:
        for r in range(1, 7):
            left = tr.derivative_ned(float(tk), r, from_left=True)
            right = tr.derivative_ned(float(tk), r)
            # C³ by construction; snap, crackle, pop continuous is the optimality condition
            assert np.abs(left - right).max() < 1e-6 * max(1.0, np.abs(right).max()), (tk, r)
        jumps7.append(np.abs(tr.derivative_ned(float(tk), 7, from_left=True)
                             - tr.derivative_ned(float(tk), 7)).max())
    assert max(jumps7) > 1e-4  # the 7th derivative does jump: the check above can fail


def test_rest_at_start_end_and_during_holds():
    holds = [0.5, 0.0, 2.0, 0.0, 1.0]
    tr = MinSnapTrajectory.through(SQUARE, max_speed_m_s=2.0, max_acc_m_s2=1.5, hold_s=holds)
    t = tr.waypoint_times_s
    times = [0.0, 0.25, t[0] + 0.5, t[2], t[2] + 1.0, t[2] + 2.0, t[4], t[4] + 0.5,
             tr.duration_s]
    for tk in times:
        p = tr.sample(float(tk))
        for d in (p.vel_ned_m_s, p.acc_ned_m_s2, p.jerk_ned_m_s3):
            assert np.abs(d).max() < 1e-9, tk
    # just after leaving a stop the vehicle moves towards the next waypoint
    p = tr.sample(float(t[2] + 2.0 + 0.5))
    assert np.dot(p.vel_ned_m_s, SQUARE[3] - SQUARE[2]) > 0.0


def _hermite7(d0: np.ndarray, d1: np.ndarray, dur_s: float) -> Polynomial:
    """Degree-7 polynomial in τ ∈ [0, T] with the given [x, x', x'', x'''] at both ends."""
    a = np.zeros((8, 8))
    for r in range(4):
        for k in range(r, 8):
            f = math.factorial(k) / math.factorial(k - r)
            a[r, k] = f if k == r else 0.0
            a[4 + r, k] = f * dur_s ** (k - r)
    return Polynomial(np.linalg.solve(a, np.concatenate([d0, d1])))


def _snap_integral(knot_derivs: np.ndarray, knot_times: np.ndarray) -> float:
    """Σ axes Σ segments ∫ (x'''')² for the piecewise Hermite path through ``knot_derivs``
    (K, 4, 3), computed independently of the module."""
    total = 0.0
    for i in range(len(knot_times) - 1):
        dur = float(knot_times[i + 1] - knot_times[i])
        for ax in range(3):
            snap = _hermite7(knot_derivs[i, :, ax], knot_derivs[i + 1, :, ax], dur).deriv(4)
            total += float((snap * snap).integ()(dur))
    return total


@pytest.mark.parametrize("spacing_m", [math.inf, None])  # without / with virtual knots
def test_minimum_snap_beats_perturbed_feasible_paths(spacing_m):
    tr = MinSnapTrajectory.through(random_waypoints(5, n=6), max_speed_m_s=3.0,
                                   max_acc_m_s2=2.0, max_knot_spacing_m=spacing_m)
    knots = tr.segment_times_s  # no holds: every segment boundary is a knot
    assert len(knots) == 6 if spacing_m == math.inf else len(knots) > 6
    derivs = np.array([[tr.derivative_ned(float(t), r) for r in range(4)] for t in knots])
    j0 = _snap_integral(derivs, knots)
    assert j0 == pytest.approx(tr.snap_cost(), rel=1e-6)
    rng = np.random.default_rng(11)
    for _ in range(5):
        delta = np.zeros_like(derivs)
        # the free variables: velocity, acceleration, jerk at interior knots
        delta[1:-1, 1:, :] = rng.normal(size=delta[1:-1, 1:, :].shape) * [[0.1], [0.1], [0.1]]
        j_plus = _snap_integral(derivs + delta, knots)
        j_minus = _snap_integral(derivs - delta, knots)
        assert j_plus > j0 and j_minus > j0
        # stationarity: the first-order term vanishes, so ±δ cost the same
        assert abs(j_plus - j_minus) < 1e-4 * (j_plus - j0)


def test_collinear_waypoints_stay_on_the_line():
    direction = np.array([2.0, -1.0, 0.5]) / math.sqrt(5.25)
    dist = np.array([0.0, 1.0, 4.0, 4.5, 9.0, 15.0])
    wp = np.array([1.0, 2.0, -10.0]) + dist[:, None] * direction
    tr = MinSnapTrajectory.through(wp, max_speed_m_s=2.0, max_acc_m_s2=1.0)
    for t in np.linspace(0.0, tr.duration_s, 2001):
        p = tr.sample(float(t))
        off = p.pos_ned_m - wp[0]
        assert np.linalg.norm(off - np.dot(off, direction) * direction) < 1e-9
        assert np.linalg.norm(np.cross(p.vel_ned_m_s, direction)) < 1e-9


# --- limits and time allocation -------------------------------------------------------------

@pytest.mark.parametrize("seed,vmax,amax", [(6, 3.0, 2.0), (7, 1.0, 0.5), (8, 5.0, 4.0),
                                            (9, 2.0, 3.0)])
def test_speed_and_acceleration_limits_hold_on_dense_sampling(seed, vmax, amax):
    wp = random_waypoints(seed, n=8)
    tr = MinSnapTrajectory.through(wp, max_speed_m_s=vmax, max_acc_m_s2=amax,
                                   hold_s=[0, 0, 0, 1.0, 0, 0, 0, 0])
    v, a = dense_peaks(tr)
    assert v <= vmax * 1.001 and a <= amax * 1.001
    assert tr.peak_speed_m_s <= vmax and tr.peak_acc_m_s2 <= amax
    # the allocation is tight: each leg is scaled until one limit binds
    assert max(v / vmax, a / amax) > 0.99


@pytest.mark.parametrize("n", [2, 11])
def test_time_allocation_is_not_wasteful_on_a_straight_line(n):
    # 20 m rest to rest at 2 m/s, 1.5 m/s²: a trapezoid needs 20/2 + 2/1.5 = 11.33 s (one
    # degree-7 segment alone would need 21.9 s: the virtual knots let the path cruise)
    wp = np.c_[np.linspace(0.0, 20.0, n), np.zeros(n), np.full(n, -5.0)]
    tr = MinSnapTrajectory.through(wp, max_speed_m_s=2.0, max_acc_m_s2=1.5)
    assert 11.33 < tr.duration_s < 1.15 * 11.34


def _distance_to_polyline(p: np.ndarray, wp: np.ndarray) -> float:
    best = math.inf
    for a, b in zip(wp[:-1], wp[1:], strict=True):
        ab = b - a
        u = min(max(float((p - a) @ ab / (ab @ ab)), 0.0), 1.0)
        best = min(best, float(np.linalg.norm(p - a - u * ab)))
    return best


def test_path_stays_near_the_straight_legs():
    # an insulator-string style pattern at cleaning speed, and a larger square
    for wp, vmax, amax, tol_m in (
        (np.array([[0, 0, -10], [0, 0, -12], [1, 0, -12], [1, 0, -10], [2, 0, -10.0]]),
         0.5, 0.5, 0.05),
        (SQUARE, 2.0, 1.5, 0.1),
    ):
        tr = MinSnapTrajectory.through(wp, max_speed_m_s=vmax, max_acc_m_s2=amax)
        dev = max(_distance_to_polyline(tr.sample(float(t)).pos_ned_m, wp)
                  for t in np.linspace(0.0, tr.duration_s, 3001))
        assert dev < tol_m
        # without virtual knots the same square bulges by metres
    tr_free = MinSnapTrajectory.through(SQUARE, max_speed_m_s=2.0, max_acc_m_s2=1.5,
                                        max_knot_spacing_m=math.inf)
    assert max(_distance_to_polyline(tr_free.sample(float(t)).pos_ned_m, SQUARE)
               for t in np.linspace(0.0, tr_free.duration_s, 3001)) > 1.0


def test_start_and_end_velocity_are_honoured():
    wp = np.array([[0, 0, -5], [10, 0, -5], [10, 10, -5.0]])
    v0, v1 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.5, 0.0])
    tr = MinSnapTrajectory.through(wp, max_speed_m_s=2.0, max_acc_m_s2=1.5,
                                   start_vel_ned_m_s=v0, end_vel_ned_m_s=v1)
    np.testing.assert_allclose(tr.sample(0.0).vel_ned_m_s, v0, atol=1e-9)
    np.testing.assert_allclose(tr.sample(tr.duration_s).vel_ned_m_s, v1, atol=1e-9)
    np.testing.assert_allclose(tr.sample(0.0).acc_ned_m_s2, 0.0, atol=1e-9)
    v, a = dense_peaks(tr)
    assert v <= 2.0 * 1.001 and a <= 1.5 * 1.001


# --- yaw --------------------------------------------------------------------------------------

def test_fixed_yaw_is_constant_and_wrapped():
    tr = MinSnapTrajectory.through(SQUARE, max_speed_m_s=2.0, max_acc_m_s2=1.5,
                                   yaw_rad=3.0 * math.pi / 2.0)
    for t in (-1.0, 0.0, 3.0, tr.duration_s + 1.0):
        p = tr.sample(t)
        assert p.yaw_rad == pytest.approx(-math.pi / 2.0)
        assert p.yaw_rate_rad_s == 0.0 and p.yaw_acc_rad_s2 == 0.0


def test_path_yaw_follows_the_heading_within_its_limits():
    # east 30 m, stop 3 s, then west (heading ±π: checks the wrap) 30 m
    wp = np.array([[0, 0, -5], [0, 30, -5], [0, 0, -5.0]])
    rate_max = 0.5
    tr = MinSnapTrajectory.through(wp, max_speed_m_s=2.0, max_acc_m_s2=1.0, yaw_mode="path",
                                   yaw_rad=0.0, hold_s=[0, 3.0, 0], yaw_rate_max_rad_s=rate_max)
    t1 = tr.waypoint_times_s[1]
    assert tr.sample(0.0).yaw_rad == 0.0  # initial yaw while still slow
    assert abs(wrap(tr.sample(0.5 * t1).yaw_rad - math.pi / 2.0)) < 1e-3
    t_back = 0.5 * (tr.waypoint_times_s[1] + 3.0 + tr.duration_s)
    assert abs(wrap(tr.sample(t_back).yaw_rad + math.pi / 2.0)) < 1e-3
    # after the end the last heading is held
    end = tr.sample(tr.duration_s + 30.0)
    assert abs(wrap(end.yaw_rad + math.pi / 2.0)) < 1e-3 and end.yaw_rate_rad_s == 0.0
    # limits, wrapping and consistency of yaw, rate and acceleration
    dt = 1e-3
    prev = tr.sample(0.0)
    for t in np.arange(dt, tr.duration_s + 10.0, dt):
        p = tr.sample(float(t))
        assert -math.pi < p.yaw_rad <= math.pi
        assert abs(p.yaw_rate_rad_s) <= rate_max + 1e-12
        assert abs(p.yaw_acc_rad_s2) <= 2.0 + 1e-12
        rate_fd = wrap(p.yaw_rad - prev.yaw_rad) / dt
        assert abs(rate_fd - 0.5 * (p.yaw_rate_rad_s + prev.yaw_rate_rad_s)) < 1e-6
        prev = p


def test_path_yaw_holds_the_last_heading_while_slow():
    wp = np.array([[0, 0, -5], [10, 10, -5], [20, 10, -5.0]])
    tr = MinSnapTrajectory.through(wp, max_speed_m_s=2.0, max_acc_m_s2=1.0, yaw_mode="path",
                                   yaw_rad=1.0, hold_s=[5.0, 0.0, 0.0])
    # during the 5 s hold at the start, before the look-ahead sees motion, yaw stays at 1 rad
    assert tr.sample(1.0).yaw_rad == pytest.approx(1.0)
    assert tr.sample(1.0).yaw_rate_rad_s == 0.0


# --- validation ---------------------------------------------------------------------------------

@pytest.mark.parametrize("waypoints,kwargs,match", [
    ([[0, 0, 0]], {}, "at least 2 waypoints"),
    ([[0, 0, 0], [0, 0, 0]], {}, "distinct"),
    ([[0, 0, 0], [1, 0]], {}, "shape"),
    ([[0, 0, 0], [1, np.nan, 0]], {}, r"waypoints_ned_m\[1\] is not finite"),
    ([[0, 0, 0], [1, 0, np.inf]], {}, "not finite"),
    ([[0, 0, 0], [1, 0, 0]], {"max_speed_m_s": 0.0}, "max_speed_m_s"),
    ([[0, 0, 0], [1, 0, 0]], {"max_acc_m_s2": -1.0}, "max_acc_m_s2"),
    ([[0, 0, 0], [1, 0, 0]], {"max_acc_m_s2": math.nan}, "max_acc_m_s2"),
    ([[0, 0, 0], [1, 0, 0]], {"hold_s": [0.0, -1.0]}, "hold_s"),
    ([[0, 0, 0], [1, 0, 0]], {"hold_s": [0.0, 1.0, 2.0]}, "hold_s"),
    ([[0, 0, 0], [1, 0, 0]], {"yaw_mode": "heading"}, "yaw_mode"),
    ([[0, 0, 0], [1, 0, 0]], {"max_knot_spacing_m": 0.0}, "max_knot_spacing_m"),
    ([[0, 0, 0], [1, 0, 0]], {"start_vel_ned_m_s": [5.0, 0, 0]}, "exceeds"),
    ([[0, 0, 0], [1, 0, 0]], {"start_vel_ned_m_s": 1.0}, "start_vel_ned_m_s"),
    ([[0, 0, 0], [1, 0, 0]], {"end_vel_ned_m_s": [1.0, 0.0, 0.0], "hold_s": [0.0, 2.0]},
     "end_vel_ned_m_s"),
])
def test_bad_arguments_raise_with_the_reason(waypoints, kwargs, match):
    args = {"max_speed_m_s": 2.0, "max_acc_m_s2": 1.0} | kwargs
    with pytest.raises(ConfigError, match=match):
        MinSnapTrajectory.through(waypoints, **args)
    assert issubclass(ConfigError, ValueError)
