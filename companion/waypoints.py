"""Smooth references through waypoints: piecewise minimum-snap polynomials (issue 4).

:class:`MinSnapTrajectory` turns an ordered list of NED waypoints (the uploaded mission, once the
MAVLink side has converted it) into a reference that passes exactly through every waypoint and
is analytic up to jerk, for the cascade's feed-forward (paper Assumption 1).

Method (Mellinger & Kumar 2011, in the unconstrained form of Richter, Bry & Roy 2013):

* Each segment is a degree-7 polynomial per axis in the normalised time ``s = τ/T ∈ [0, 1]``.
  Its 8 coefficients are fixed by position, velocity, acceleration and jerk at both ends
  (a Hermite basis), so sharing those 4 knot values between neighbours makes the path C³.
* For fixed segment times the snap integral ``Σ ∫ |x⁽⁴⁾|² dt`` is a quadratic form in the knot
  values. Positions and the boundary derivatives are fixed; the free interior velocities,
  accelerations and jerks minimise it by one sparse SPD solve (the same matrix for the three
  axes). The optimum is then C⁶ at interior waypoints (the Euler–Lagrange natural conditions).
* Straight gaps longer than ``0.5 v_max²/a_max`` get equally spaced virtual knots on the line.
  Without them a single degree-7 segment between distant waypoints cannot cruise (20 m rest to
  rest at 2 m/s takes 21.9 s instead of 12.4 s) and corners bulge by metres off the straight
  lines (a 5 m square: 1.8 m; with the knots: 0.06 m).
* The path is cut into *legs* at stops: the first and last waypoint and every waypoint with a
  hold time. A leg starts and ends at rest (zero velocity, acceleration and jerk), except for
  an optional start/end velocity at the very ends of the mission.

Time allocation, per leg: (1) a trapezoidal speed profile (``max_speed``, ½ ``max_acc``) along
the polyline's arc length gives each waypoint's arrival time, with floors for very short
segments (``0.5 √(d/a_max)``) and for end segments that must turn a non-zero end velocity.
(2) A few greedy moves on the *relative* times (stretch the segments whose ratio
``k = max(v_peak/v_max, √(a_peak/a_max))`` is high), each kept only if it shortens the leg once
scaled onto the limits. (3) The leg is scaled uniformly: at rest at both ends scaling all times
by ``k`` maps the optimum onto the optimum (velocity ×1/k, acceleration ×1/k², normalised
coefficients unchanged), so one step puts the binding peak on its limit (peaks per segment: a
49-point grid refined by golden-section search). With a moving end scaling is not exact (and
a leg made too long wanders off carrying that velocity): the shortest feasible scale is
searched on a grid and bisected; if none fits, construction raises.

Yaw: ``"fixed"`` holds ``yaw_rad``; ``"path"`` tracks the heading of the horizontal velocity
(held while that speed is below :data:`PATH_YAW_MIN_SPEED_M_S`) through a critically damped,
rate- and acceleration-limited second-order filter that looks ahead by its own ramp lag. The
filter is run once at construction on a 20 ms grid; sampling interpolates it exactly
(piecewise-constant yaw acceleration), so yaw, its rate and acceleration stay consistent.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from numpy.polynomial import polynomial as npoly

from companion.params import ConfigError
from companion.types import TrajectoryPoint

MERGE_TOL_M = 1e-3  # consecutive waypoints closer than this are one point (holds add up)
PATH_YAW_MIN_SPEED_M_S = 0.2  # below this horizontal speed "path" yaw holds the last heading

_NCOEF = 8  # degree 7: minimum snap
_NKNOT = 4  # knot values shared by neighbours: position, velocity, acceleration, jerk
_PEAK_SAMPLES = 49  # per segment: grid for the peak search, then golden-section steps
_GOLDEN_STEPS = 30
_ALLOC_ACC_FRACTION = 0.5  # of max_acc, for the initial trapezoid allocation
_REFINE_TRIES = 12  # greedy moves on the relative segment times
_SCALE_RANGE = (0.25, 16.0)  # uniform time scales tried for a leg with a moving end
_SCALE_STEPS = 25
_TURN_TIME_FACTOR = 3.0  # end segment ≥ this × (off-direction end velocity) / max_acc
_MAX_VIRTUAL_KNOTS = 3000  # about 1 s of construction; the spacing widens beyond
_LIMIT_MARGIN = 1.0 - 1e-6  # final peak = limit × margin
_YAW_DT_S = 0.02
_TWO_PI = 2.0 * math.pi
_WHERE = "MinSnapTrajectory.through"


@functools.cache  # constant matrices, built on first use (no import-time work)
def _basis() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``H`` (8×8): knot values ``[x, x', x'', x''']`` at s = 0 and s = 1 → coefficients of
    ``x(s) = Σ c_j s^j``; ``Q``: Gram matrix of ``∫₀¹ (x'''')² ds`` in the coefficients;
    ``K = Hᵀ Q H``: the same cost in the knot values."""
    b = np.zeros((_NCOEF, _NCOEF))
    for r in range(_NKNOT):
        b[r, r] = math.factorial(r)
        for k in range(r, _NCOEF):
            b[_NKNOT + r, k] = math.factorial(k) / math.factorial(k - r)
    h = np.linalg.inv(b)
    q = np.zeros((_NCOEF, _NCOEF))
    for j in range(4, _NCOEF):
        for k in range(4, _NCOEF):
            fj = math.factorial(j) / math.factorial(j - 4)
            fk = math.factorial(k) / math.factorial(k - 4)
            q[j, k] = fj * fk / (j + k - 7)
    k_mat = h.T @ q @ h
    return h, q, 0.5 * (k_mat + k_mat.T)


def _solve_leg(points: np.ndarray, dur_s: np.ndarray, v0: np.ndarray,
               v1: np.ndarray) -> np.ndarray:
    """Minimum-snap coefficients for one leg.

    ``points`` (m+1, 3) NED m, ``dur_s`` (m,) segment durations, ``v0``/``v1`` (3,) end
    velocities (accelerations and jerks at the ends are zero). Returns (m, 3, 8): per segment and
    axis the coefficients of ``x(s)``, ``s = τ/T``.
    """
    h, _, k_hat = _basis()
    m = dur_s.size
    tc = float(dur_s.mean())  # knot derivatives are scaled by tc^r to keep the system balanced
    lam = dur_s / tc
    lp = lam[:, None] ** np.arange(_NKNOT)
    scale = np.hstack([lp, lp])  # (m, 8): scaled knot value → d^r x / ds^r on the segment
    nk = m + 1
    y = np.zeros((nk, _NKNOT, 3))
    y[:, 0, :] = points
    y[0, 1, :] = v0 * tc
    y[-1, 1, :] = v1 * tc
    if m > 1:
        blocks = (lam ** -7.0)[:, None, None] * (scale[:, :, None] * k_hat * scale[:, None, :])
        idx = _NKNOT * np.arange(m)[:, None] + np.arange(2 * _NKNOT)
        rows = np.broadcast_to(idx[:, :, None], blocks.shape).ravel()
        cols = np.broadcast_to(idx[:, None, :], blocks.shape).ravel()
        nv = _NKNOT * nk
        k_glob = scipy.sparse.csr_matrix((blocks.ravel(), (rows, cols)), shape=(nv, nv))
        free = np.zeros((nk, _NKNOT), dtype=bool)
        free[1:-1, 1:] = True
        free = free.ravel()
        y_flat = y.reshape(nv, 3)  # a view: writing the free rows fills y
        k_free = k_glob[free]
        k_ff = k_free[:, free]
        rhs = -(k_free[:, ~free] @ y_flat[~free])
        # Jacobi scaling: segment times of very different lengths spread λ⁻⁷ over decades
        d = 1.0 / np.sqrt(k_ff.diagonal())
        dm = scipy.sparse.diags(d)
        lu = scipy.sparse.linalg.splu((dm @ k_ff @ dm).tocsc())
        y_flat[free] = d[:, None] * lu.solve(d[:, None] * rhs)
    b = np.concatenate([y[:-1], y[1:]], axis=1) * scale[:, :, None]  # (m, 8, 3)
    return np.einsum("jk,mkx->mxj", h, b)


def _deriv_coefs(c: np.ndarray, order: int) -> np.ndarray:
    """Coefficients (…, 8−order) of ``d^order x / ds^order`` from those of ``x(s)`` (…, 8)."""
    n = c.shape[-1]
    fac = np.array([math.factorial(j) / math.factorial(j - order) for j in range(order, n)])
    return c[..., order:] * fac


def _sq_norm_at(d: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``|Σ_j d[m, :, j] s_m^j|²`` per segment m (Horner; d (m, 3, L), s (m,))."""
    val = d[:, :, -1]
    for j in range(d.shape[2] - 2, -1, -1):
        val = val * s[:, None] + d[:, :, j]
    return (val * val).sum(axis=1)


def _peak_norms(c: np.ndarray, dur_s: np.ndarray, order: int) -> np.ndarray:
    """Per segment, max over s ∈ [0, 1] of ``|d^order x/dt^order|`` (m,): a 49-point grid,
    then a golden-section search in the bracket round the best sample (never below the grid's
    maximum; a degree ≤ 12 square has at most 11 extrema, far fewer than the grid points)."""
    d = _deriv_coefs(c, order)
    s = np.linspace(0.0, 1.0, _PEAK_SAMPLES)
    grid = (d @ (s[None, :] ** np.arange(d.shape[2])[:, None]))  # (m, 3, S)
    grid = (grid * grid).sum(axis=1)
    best_i = grid.argmax(axis=1)
    lo = s[np.maximum(best_i - 1, 0)]
    hi = s[np.minimum(best_i + 1, s.size - 1)]
    g = 0.5 * (math.sqrt(5.0) - 1.0)
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = _sq_norm_at(d, x1), _sq_norm_at(d, x2)
    for _ in range(_GOLDEN_STEPS):
        left = f1 > f2  # the maximum lies in [lo, x2]
        lo, hi = np.where(left, lo, x1), np.where(left, x2, hi)
        x_new = np.where(left, hi - g * (hi - lo), lo + g * (hi - lo))
        f_new = _sq_norm_at(d, x_new)
        x1, x2 = np.where(left, x_new, x2), np.where(left, x1, x_new)
        f1, f2 = np.where(left, f_new, f2), np.where(left, f1, f_new)
    peak = np.maximum(grid.max(axis=1), np.maximum(f1, f2))
    return np.sqrt(peak) / dur_s**order


def _peaks(c: np.ndarray, dur_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-segment peak speed (m/s) and acceleration magnitude (m/s²), (m,) each."""
    return _peak_norms(c, dur_s, 1), _peak_norms(c, dur_s, 2)


def _trapezoid_durations(seg_len_m: np.ndarray, u0: float, u1: float, vmax: float,
                         amax: float) -> np.ndarray:
    """Segment durations from a trapezoidal speed profile along the leg's arc length: from
    speed ``u0`` up to at most ``vmax`` and down to ``u1`` with ``amax``."""
    total = float(seg_len_m.sum())
    vp = max(min(vmax, math.sqrt(amax * total + 0.5 * (u0 * u0 + u1 * u1))), u0, u1)
    s1 = (vp * vp - u0 * u0) / (2.0 * amax)
    s3 = (vp * vp - u1 * u1) / (2.0 * amax)
    arc = np.concatenate([[0.0], np.cumsum(seg_len_m)])
    if s1 + s3 > total * (1.0 + 1e-12):  # cannot reach u1 in time: the stretch loop decides
        return seg_len_m / max(0.5 * (u0 + u1), 1e-3)
    t1 = (vp - u0) / amax
    t_total = t1 + (total - s1 - s3) / vp + (vp - u1) / amax
    t = np.empty_like(arc)
    for i, s in enumerate(arc):
        if s <= s1:
            t[i] = (math.sqrt(u0 * u0 + 2.0 * amax * s) - u0) / amax
        elif s <= total - s3:
            t[i] = t1 + (s - s1) / vp
        else:
            t[i] = t_total - (math.sqrt(u1 * u1 + 2.0 * amax * max(total - s, 0.0)) - u1) / amax
    return np.diff(t)


def _limit_ratios(c: np.ndarray, dur_s: np.ndarray, vmax: float, amax: float) -> np.ndarray:
    """Per segment, the uniform time scale that would put its peaks on the limits."""
    vpk, apk = _peaks(c, dur_s)
    return np.maximum(vpk / vmax, np.sqrt(apk / amax))


def _plan_leg(points: np.ndarray, v0: np.ndarray, v1: np.ndarray, vmax: float,
              amax: float) -> tuple[np.ndarray, np.ndarray]:
    """Durations (m,) and coefficients (m, 3, 8) of one leg within the limits."""
    seg_len = np.linalg.norm(np.diff(points, axis=0), axis=1)
    u0, u1 = float(np.linalg.norm(v0)), float(np.linalg.norm(v1))
    # The profile uses half the acceleration: a smooth polynomial pinned to a trapezoid's
    # timing overshoots its acceleration steps (measured: shorter legs once scaled). The floor
    # keeps very short segments from being crossed at cruise speed: through a turn right
    # after one the polynomial would have to whip round (and the whole leg slow down).
    dur = np.maximum(_trapezoid_durations(seg_len, u0, u1, vmax, _ALLOC_ACC_FRACTION * amax),
                     0.5 * np.sqrt(seg_len / amax))
    # an end velocity off the segment's direction has to be turned within that segment
    for i, v, u in ((0, v0, (points[1] - points[0]) / seg_len[0]),
                    (-1, v1, (points[-1] - points[-2]) / seg_len[-1])):
        off = float(np.linalg.norm(v - max(float(v @ u), 0.0) * u))
        dur[i] = max(dur[i], _TURN_TIME_FACTOR * off / amax)
    c = _solve_leg(points, dur, v0, v1)
    # Greedy refinement of the *relative* times: the leg's duration once scaled onto the
    # limits is max(k)·ΣT (exactly so for a leg at rest at both ends); a move is kept only if
    # it shortens that (stretching one segment alone often makes the polynomial bulge and
    # speed up, so nothing is taken on trust).
    k = _limit_ratios(c, dur, vmax, amax)
    best, step = float(k.max() * dur.sum()), 0.5
    for _ in range(_REFINE_TRIES):
        if step < 0.03 or dur.size < 2:
            break
        for cand in (dur * (k / math.exp(float(np.log(k).mean()))) ** step,
                     dur * np.where(k >= 0.98 * k.max(), 1.0 + step, 1.0)):
            c_new = _solve_leg(points, cand, v0, v1)
            k_new = _limit_ratios(c_new, cand, vmax, amax)
            total = float(k_new.max() * cand.sum())
            if total < best * (1.0 - 1e-3):
                dur, c, k, best = cand, c_new, k_new, total
                break
        else:
            step *= 0.5
    if u0 == 0.0 and u1 == 0.0:
        # at rest at both ends uniform scaling is exact (the optimum maps onto the optimum and
        # the normalised coefficients do not change): put the exact binding peak on the limit
        return dur * (float(k.max()) / _LIMIT_MARGIN), c
    # A moving end: scaling is no longer exact, and a leg made too long wanders off (it must
    # still carry the end velocity), so search the uniform scale: the shortest that fits.
    def ratio(scale: float) -> tuple[float, np.ndarray, np.ndarray]:
        d = dur * scale
        cs = _solve_leg(points, d, v0, v1)
        return float(_limit_ratios(cs, d, vmax, amax).max()), d, cs

    grid = np.geomspace(_SCALE_RANGE[0], _SCALE_RANGE[1], _SCALE_STEPS)
    ratios = []
    for i, sc in enumerate(grid):
        ratios.append(ratio(float(sc))[0])
        if ratios[-1] <= 1.0:
            hi = float(sc)
            lo = float(grid[i - 1]) if i > 0 else 0.5 * hi
            break
    else:
        raise ConfigError(
            f"{_WHERE}: cannot meet max_speed_m_s = {vmax:g} and max_acc_m_s2 = {amax:g} with "
            f"a start/end velocity of {max(u0, u1):g} m/s (at best {min(ratios):.3g}× over a "
            "limit); lower the end velocities or move the waypoints apart"
        )
    _, d_hi, c_hi = ratio(hi)
    for _ in range(10):  # bisect towards the shortest feasible scale
        mid = math.sqrt(lo * hi)
        r, d_mid, c_mid = ratio(mid)
        if r <= 1.0:
            hi, d_hi, c_hi = mid, d_mid, c_mid
        else:
            lo = mid
    return d_hi, c_hi


def _knot_fractions(length_m: float, spacing_m: float) -> np.ndarray:
    """Knots of a straight gap of ``length_m`` as fractions in (0, 1], ending at 1: equal
    pieces no longer than ``spacing_m``. (Knots only near the ends do not work: a long middle
    segment is cheap in snap, ``∝ T⁻⁷``, so the optimum lets it bulge far off the line.)"""
    n = max(1, math.ceil(length_m / spacing_m))
    return np.arange(1, n + 1) / n


def _vector3(value: float | Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        if float(arr) != 0.0:
            raise ConfigError(f"{_WHERE}: {name} must be 0 or a (3,) NED vector, got {value!r}")
        return np.zeros(3)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{_WHERE}: {name} must be a finite (3,) NED vector, got {value!r}")
    return arr.copy()


def _positive(value: float, name: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ConfigError(f"{_WHERE}: {name} = {value!r}: must be finite and > 0")
    return v


@dataclass(frozen=True, slots=True, eq=False)
class MinSnapTrajectory:
    """Minimum-snap reference through NED waypoints; build it with :meth:`through`.

    Public fields: ``waypoints_ned_m`` (N, 3) as given; ``waypoint_times_s`` (N,) arrival time
    at each (a merged repeat arrives when the previous copy's hold ends); ``hold_s`` (N,);
    ``duration_s`` (arrival at the last waypoint plus its hold); the limits; ``peak_speed_m_s``
    and ``peak_acc_m_s2`` (maxima of the result, found per segment by a grid and a
    golden-section search); ``yaw_mode`` and ``yaw_rad``.
    """

    waypoints_ned_m: np.ndarray
    waypoint_times_s: np.ndarray
    hold_s: np.ndarray
    duration_s: float
    max_speed_m_s: float
    max_acc_m_s2: float
    peak_speed_m_s: float
    peak_acc_m_s2: float
    yaw_mode: str
    yaw_rad: float
    _seg_t0: tuple[float, ...] = field(repr=False)  # segment start times, s
    _seg_dur: np.ndarray = field(repr=False)  # (S,) s
    _seg_inv: tuple[float, ...] = field(repr=False)  # 1 / duration
    _coef: np.ndarray = field(repr=False)  # (S, 3, 8) coefficients of x(s), s = τ/T
    _eval: np.ndarray = field(repr=False)  # (S, 12, 8): rows r*3+axis = d^r x/dt^r in s^j
    _yaw_table: np.ndarray | None = field(repr=False)  # (K, 3) yaw, rate, acc on the grid
    _end_ned_m: tuple[float, float, float] = field(repr=False)

    @classmethod
    def through(
        cls,
        waypoints_ned_m: np.ndarray | Sequence[Sequence[float]],
        *,
        max_speed_m_s: float,
        max_acc_m_s2: float,
        start_vel_ned_m_s: float | Sequence[float] | np.ndarray = 0.0,
        end_vel_ned_m_s: float | Sequence[float] | np.ndarray = 0.0,
        yaw_mode: str = "fixed",
        yaw_rad: float = 0.0,
        hold_s: float | Sequence[float] | np.ndarray = 0.0,
        yaw_rate_max_rad_s: float = 1.0,
        yaw_acc_max_rad_s2: float = 2.0,
        yaw_bandwidth_rad_s: float = 2.0,
        max_knot_spacing_m: float | None = None,
    ) -> MinSnapTrajectory:
        """Plan the trajectory.

        ``waypoints_ned_m`` (N ≥ 2, 3) in NED m; limits in m/s and m/s² (magnitudes of the 3-D
        vectors); ``start_vel_ned_m_s``/``end_vel_ned_m_s`` 0 or (3,) NED m/s at the first/last
        waypoint (acceleration and jerk there are zero; non-zero only without a hold there;
        one that cannot be turned within the first/last segment raises: brake first; after
        ``duration_s`` the reference is at rest regardless, so hand over at the end);
        ``hold_s`` scalar or (N,) s: the vehicle stops at a waypoint with a hold. ``yaw_mode``
        ``"fixed"`` (``yaw_rad`` throughout) or ``"path"`` (``yaw_rad`` is the initial yaw, then
        the heading of travel, filtered with ``yaw_bandwidth_rad_s`` and the yaw limits).
        Consecutive waypoints within :data:`MERGE_TOL_M` are merged. Straight legs longer than
        ``max_knot_spacing_m`` (default ``0.5 max_speed²/max_acc``, widened so that there are
        at most 3000 knots in all; ``math.inf``: none) get equally spaced virtual knots on the
        line: the result is minimum-snap through those too, which keeps it near the straight
        lines between waypoints and lets it cruise.
        Raises ConfigError (a ValueError) naming the bad argument.
        """
        try:
            wp = np.array(waypoints_ned_m, dtype=float)
        except (TypeError, ValueError) as exc:  # ragged or non-numeric
            raise ConfigError(f"{_WHERE}: waypoints_ned_m must be an (N, 3) array of numbers: "
                              f"{exc}") from exc
        if wp.ndim != 2 or wp.shape[1] != 3:
            raise ConfigError(f"{_WHERE}: waypoints_ned_m must have shape (N, 3), got {wp.shape}")
        n = wp.shape[0]
        if n < 2:
            raise ConfigError(f"{_WHERE}: need at least 2 waypoints, got {n}")
        if not np.all(np.isfinite(wp)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(wp), axis=1))[0])
            raise ConfigError(f"{_WHERE}: waypoints_ned_m[{bad}] is not finite: {wp[bad]}")
        vmax = _positive(max_speed_m_s, "max_speed_m_s")
        amax = _positive(max_acc_m_s2, "max_acc_m_s2")
        v_start = _vector3(start_vel_ned_m_s, "start_vel_ned_m_s")
        v_end = _vector3(end_vel_ned_m_s, "end_vel_ned_m_s")
        for name, v in (("start_vel_ned_m_s", v_start), ("end_vel_ned_m_s", v_end)):
            if float(np.linalg.norm(v)) > vmax:
                raise ConfigError(f"{_WHERE}: |{name}| = {np.linalg.norm(v):g} m/s exceeds "
                                  f"max_speed_m_s = {vmax:g}")
        holds = np.array(hold_s, dtype=float)
        if holds.ndim == 0:
            holds = np.full(n, float(holds))
        if holds.shape != (n,):
            raise ConfigError(f"{_WHERE}: hold_s must be a scalar or have {n} entries, "
                              f"got shape {holds.shape}")
        if not np.all(np.isfinite(holds) & (holds >= 0.0)):
            raise ConfigError(f"{_WHERE}: hold_s must be finite and >= 0 s, got {holds}")
        if yaw_mode not in ("fixed", "path"):
            raise ConfigError(f"{_WHERE}: yaw_mode = {yaw_mode!r}: allowed 'fixed', 'path'")
        if not math.isfinite(float(yaw_rad)):
            raise ConfigError(f"{_WHERE}: yaw_rad = {yaw_rad!r}: must be finite")
        if max_knot_spacing_m is None:
            spacing = 0.5 * vmax * vmax / amax
        else:
            spacing = float(max_knot_spacing_m)
            if not spacing > 0.0:  # math.inf is allowed: no virtual knots
                raise ConfigError(f"{_WHERE}: max_knot_spacing_m = {max_knot_spacing_m!r}: "
                                  "must be > 0 (or None, or math.inf)")
        if yaw_mode == "path":
            _positive(yaw_rate_max_rad_s, "yaw_rate_max_rad_s")
            _positive(yaw_acc_max_rad_s2, "yaw_acc_max_rad_s2")
            _positive(yaw_bandwidth_rad_s, "yaw_bandwidth_rad_s")

        # merge consecutive repeats: group[g] lists the input indices of merged point g
        groups: list[list[int]] = [[0]]
        for i in range(1, n):
            if float(np.linalg.norm(wp[i] - wp[groups[-1][0]])) <= MERGE_TOL_M:
                groups[-1].append(i)
            else:
                groups.append([i])
        if len(groups) < 2:
            raise ConfigError(f"{_WHERE}: need at least 2 distinct waypoints (more than "
                              f"{MERGE_TOL_M:g} m apart), all {n} coincide")
        pts = wp[[g[0] for g in groups]]
        mhold = np.array([holds[g].sum() for g in groups])
        if mhold[0] > 0.0 and np.any(v_start != 0.0):
            raise ConfigError(f"{_WHERE}: start_vel_ned_m_s must be 0 with a hold at the first "
                              "waypoint")
        if mhold[-1] > 0.0 and np.any(v_end != 0.0):
            raise ConfigError(f"{_WHERE}: end_vel_ned_m_s must be 0 with a hold at the last "
                              "waypoint")

        # legs between stops; gap i joins merged points i and i+1 and is split into n_sub[i]
        # equal collinear pieces (virtual knots) so the path stays close to the straight line
        m_pts = pts.shape[0]
        gap_len = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        spacing = max(spacing, float(gap_len.sum()) / _MAX_VIRTUAL_KNOTS)  # bounds build time
        n_sub = [_knot_fractions(float(d), spacing).size for d in gap_len]
        stops = sorted({0, m_pts - 1} | {i for i in range(m_pts) if mhold[i] > 0.0})
        gap_dur: list[np.ndarray] = []
        gap_coef: list[np.ndarray] = []
        for a, b in zip(stops[:-1], stops[1:], strict=True):
            va = v_start if a == 0 else np.zeros(3)
            vb = v_end if b == m_pts - 1 else np.zeros(3)
            knots = [pts[a:a + 1]]
            for i in range(a, b):
                frac = _knot_fractions(float(gap_len[i]), spacing)[:, None]
                knots.append(pts[i] + frac * (pts[i + 1] - pts[i]))
            knots_arr = np.concatenate(knots)
            knots_arr[-1] = pts[b]  # exact, whatever the rounding of the fractions
            dur, coef = _plan_leg(knots_arr, va, vb, vmax, amax)
            cut = np.cumsum([0] + n_sub[a:b])
            gap_dur += [dur[cut[j]:cut[j + 1]] for j in range(b - a)]
            gap_coef += [coef[cut[j]:cut[j + 1]] for j in range(b - a)]

        # segment table in time order: hold (constant) segments and polynomial segments
        t0s: list[float] = []
        durs: list[float] = []
        coefs: list[np.ndarray] = []
        arrival = np.empty(m_pts)
        t = 0.0
        for i in range(m_pts):
            arrival[i] = t
            if mhold[i] > 0.0:
                c_hold = np.zeros((3, _NCOEF))
                c_hold[:, 0] = pts[i]
                t0s.append(t)
                durs.append(float(mhold[i]))
                coefs.append(c_hold)
                t += float(mhold[i])
            if i < m_pts - 1:
                for d_sub, c_sub in zip(gap_dur[i], gap_coef[i], strict=True):
                    t0s.append(t)
                    durs.append(float(d_sub))
                    coefs.append(c_sub)
                    t += float(d_sub)
        duration = t
        seg_dur = np.array(durs)
        coef = np.array(coefs)
        ev = np.zeros((len(durs), 4 * 3, _NCOEF))
        for r in range(4):
            ev[:, 3 * r:3 * r + 3, :_NCOEF - r] = (_deriv_coefs(coef, r)
                                                    / (seg_dur**r)[:, None, None])

        times = np.empty(n)
        for g, idx in enumerate(groups):
            tk = arrival[g]
            for i in idx:
                times[i] = tk
                tk += holds[i]

        moving = seg_dur > 0.0
        vpk_seg, apk_seg = _peaks(coef[moving], seg_dur[moving])
        vpk, apk = float(vpk_seg.max()), float(apk_seg.max())

        out = cls(
            waypoints_ned_m=wp, waypoint_times_s=times, hold_s=holds, duration_s=duration,
            max_speed_m_s=vmax, max_acc_m_s2=amax, peak_speed_m_s=vpk, peak_acc_m_s2=apk,
            yaw_mode=yaw_mode, yaw_rad=float(yaw_rad), _seg_t0=tuple(t0s), _seg_dur=seg_dur,
            _seg_inv=tuple(1.0 / d for d in durs), _coef=coef, _eval=ev, _yaw_table=None,
            _end_ned_m=(float(pts[-1, 0]), float(pts[-1, 1]), float(pts[-1, 2])),
        )
        if yaw_mode == "path":
            table = out._path_yaw(float(yaw_rad), float(yaw_rate_max_rad_s),
                                  float(yaw_acc_max_rad_s2), float(yaw_bandwidth_rad_s))
            object.__setattr__(out, "_yaw_table", table)  # still under construction
        return out

    # --- evaluation -----------------------------------------------------------------------

    def sample(self, t_s: float) -> TrajectoryPoint:
        """Reference at ``t_s`` (s): position, velocity, acceleration, jerk (NED) and yaw.

        Before 0 the first waypoint at rest, after ``duration_s`` the last one at rest.
        """
        yaw, yaw_rate, yaw_acc = self._yaw_at(t_s)
        if t_s < 0.0 or t_s > self.duration_s:
            if t_s < 0.0:
                pos = self._coef[0, :, 0].copy()
            else:
                pos = np.array(self._end_ned_m)
            z = np.zeros(3)
            return TrajectoryPoint(pos, z, z.copy(), z.copy(), yaw, yaw_rate, yaw_acc)
        i = bisect.bisect_right(self._seg_t0, t_s) - 1
        s = (t_s - self._seg_t0[i]) * self._seg_inv[i]
        s2 = s * s
        s4 = s2 * s2
        out = self._eval[i] @ np.array((1.0, s, s2, s2 * s, s4, s4 * s, s4 * s2, s4 * s2 * s))
        return TrajectoryPoint(out[0:3], out[3:6], out[6:9], out[9:12], yaw, yaw_rate, yaw_acc)

    def derivative_ned(self, t_s: float, order: int, *, from_left: bool = False) -> np.ndarray:
        """``d^order p / dt^order`` (3,) NED at ``t_s`` for order 0…7 (SI units). At a knot the
        right-hand limit, or the left-hand one with ``from_left``. Clamped like :meth:`sample`.
        Not for hot loops."""
        if not 0 <= order < _NCOEF:
            raise ValueError(f"order must be in 0..7, got {order}")
        if t_s < 0.0 or t_s > self.duration_s:
            return self.sample(t_s).pos_ned_m if order == 0 else np.zeros(3)
        if from_left and t_s > 0.0:
            i = bisect.bisect_left(self._seg_t0, t_s) - 1
        else:
            i = min(bisect.bisect_right(self._seg_t0, t_s) - 1, len(self._seg_t0) - 1)
        s = (t_s - self._seg_t0[i]) * self._seg_inv[i]
        d = _deriv_coefs(self._coef[i], order)
        return npoly.polyval(s, d.T) * self._seg_inv[i] ** order

    def snap_cost(self) -> float:
        """``∫₀^T |d⁴p/dt⁴|² dt`` over the whole trajectory, m²/s⁷ (the minimised objective)."""
        q = _basis()[1]
        per_seg = np.einsum("sxj,jk,sxk->s", self._coef, q, self._coef)
        return float((per_seg / self._seg_dur**7).sum())

    @property
    def segment_times_s(self) -> np.ndarray:
        """Start times (S+1,) of the segments, hold segments included, then ``duration_s``."""
        return np.append(np.array(self._seg_t0), self.duration_s)

    def _yaw_at(self, t_s: float) -> tuple[float, float, float]:
        table = self._yaw_table
        if table is None:
            return math.pi - (math.pi - self.yaw_rad) % _TWO_PI, 0.0, 0.0
        if t_s <= 0.0:
            psi, rate, acc = float(table[0, 0]), 0.0, 0.0
        else:
            k = int(t_s / _YAW_DT_S)
            if k >= table.shape[0] - 1:
                psi, rate, acc = float(table[-1, 0]), 0.0, 0.0
            else:
                tau = t_s - k * _YAW_DT_S
                p0, r0, acc = table[k]
                psi = float(p0 + r0 * tau + 0.5 * acc * tau * tau)
                rate, acc = float(r0 + acc * tau), float(acc)
        return math.pi - (math.pi - psi) % _TWO_PI, rate, acc

    def _velocity_many(self, ts: np.ndarray) -> np.ndarray:
        """Velocity (K, 3) at times ``ts`` clipped to [0, duration]."""
        tt = np.clip(ts, 0.0, self.duration_s)
        t0 = np.array(self._seg_t0)
        idx = np.clip(np.searchsorted(t0, tt, side="right") - 1, 0, t0.size - 1)
        s = (tt - t0[idx]) / self._seg_dur[idx]
        pw = s[:, None] ** np.arange(_NCOEF)
        return np.einsum("kxj,kj->kx", self._eval[idx, 3:6, :], pw)

    def _path_yaw(self, yaw0: float, rate_max: float, acc_max: float,
                  omega: float) -> np.ndarray:
        """Run the heading filter on the grid; rows ``[yaw, yaw_rate, yaw_acc]`` (unwrapped)."""
        lead_s = 2.0 / omega  # a critically damped 2nd-order filter lags a ramp by 2/ω
        settle_s = math.pi / rate_max + 10.0 / omega
        n = int(math.ceil((self.duration_s + settle_s) / _YAW_DT_S)) + 1
        ts = np.arange(n) * _YAW_DT_S + lead_s
        v = self._velocity_many(ts)
        speed = np.hypot(v[:, 0], v[:, 1])
        heading = np.where(speed > PATH_YAW_MIN_SPEED_M_S, np.arctan2(v[:, 1], v[:, 0]), np.nan)
        # hold the last valid heading (initially yaw0), then unwrap relative to yaw0
        raw = np.concatenate([[yaw0], heading])
        valid = ~np.isnan(raw)
        raw = raw[np.maximum.accumulate(np.where(valid, np.arange(raw.size), 0))]
        target = np.unwrap(raw)[1:]
        psi, rate, dt = yaw0, 0.0, _YAW_DT_S
        w2, two_w, half_dt2 = omega * omega, 2.0 * omega, 0.5 * dt * dt
        rows = []  # plain floats: this loop runs once per 20 ms of the mission
        for tgt in target.tolist():
            u = w2 * (tgt - psi) - two_w * rate
            # acceleration limit, and the rate limit expressed as one on this step's acceleration
            u = min(max(u, -acc_max, (-rate_max - rate) / dt), acc_max, (rate_max - rate) / dt)
            rows.append((psi, rate, u))
            psi += rate * dt + u * half_dt2
            rate += u * dt
        return np.array(rows)
