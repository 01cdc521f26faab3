"""Compiled EKF step (numba): the prediction, the F Jacobian, P = F P Fᵀ + Q and the updates.

:func:`companion.estimation.ekf.ekf_step` spends most of its ~45 µs in interpreter and numpy
per-call overhead (24×24 products, 6×24 Jacobians, filterpy's bookkeeping); this kernel does
the same arithmetic, in the same order, in one compiled call. The filterpy-based Python path
stays the reference (``ekf_step(..., compiled=False)``): ``tests/test_ekf_jit.py`` checks the
two agree to ~1e-12 over random states and sample sets, and over a whole flight.

What stays in Python, around the kernel: the sample checks (non-finite, absurd, too old), the
IMU input, Q for the step length (built by the filterpy object, cached per dt), the counters
and the frozen result. numba is imported on the first compiled step (no import-time cost);
``NUMBA_DISABLE_JIT=1`` runs this same source as Python.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import numpy as np

from companion.geometry import GRAVITY_M_S2

KIND_ATT = 1.0
KIND_POS = 2.0
# A row of the measurement table ``meas`` (k, 8): kind, age (s, already clamped / zeroed by
# the latency option), then the six measured values.
N_MEAS_COLS = 8

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_G = GRAVITY_M_S2  # a compile-time constant of the kernel


def _wrap(a: float) -> float:
    return _PI - (_PI - a) % _TWO_PI


# Products as loops that skip the sparse factor's zeros (H is 6×24 with ~20 entries, F the
# identity plus ~80): faster than a BLAS call at this size, and quicker to compile.
def _mul_sparse_left(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for a sparse ``a`` (m, n) and a dense ``b`` (n, k)."""
    out = np.zeros((a.shape[0], b.shape[1]))
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            aij = a[i, j]
            if aij != 0.0:
                for c in range(b.shape[1]):
                    out[i, c] += aij * b[j, c]
    return out


def _add_mul_sparse_right_t(x: np.ndarray, a: np.ndarray, out: np.ndarray) -> None:
    """out += x @ aᵀ for a dense ``x`` (m, n) and a sparse ``a`` (k, n); ``out`` (m, k).

    Worked as outᵀ += a xᵀ on transposed copies, so that the inner loop runs along rows
    (contiguous: vectorised) rather than down columns; each entry's sum is taken in the
    same order as column by column (j ascending), so the result is the same to the bit."""
    xt = x.T.copy()
    ot = out.T.copy()
    for k in range(a.shape[0]):
        for j in range(a.shape[1]):
            akj = a[k, j]
            if akj != 0.0:
                for i in range(xt.shape[1]):
                    ot[k, i] += xt[j, i] * akj
    out[:, :] = ot.T


def _apply(x: np.ndarray, P: np.ndarray, y: np.ndarray, H: np.ndarray, R: np.ndarray,
           gate: float, res: np.ndarray) -> bool:
    """Kalman update in place (the arithmetic of ekf._Filter.apply); res ← (applied, NIS)."""
    n = x.shape[0]
    m = y.shape[0]
    hp = _mul_sparse_left(H, P)  # H P
    S = R.copy()  # H P Hᵀ + R
    _add_mul_sparse_right_t(hp, H, S)
    # Cholesky S = L Lᵀ (dposv's factorisation); not positive definite → not applied
    L = np.zeros((m, m))
    for j in range(m):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            res[0] = 0.0
            res[1] = math.inf
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, m):
            t = S[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    # sol = S⁻¹ [H P | y]: forward then backward substitution on the n + 1 columns
    b = np.empty((m, n + 1))
    b[:, :n] = hp
    b[:, n] = y
    # (each row at once, along the columns: the same operations in the same order as column
    # by column, with the inner loops contiguous)
    for i in range(m):
        for k in range(i):
            lik = L[i, k]
            for c in range(n + 1):
                b[i, c] -= lik * b[k, c]
        d = L[i, i]
        for c in range(n + 1):
            b[i, c] /= d
    for i in range(m - 1, -1, -1):
        for k in range(i + 1, m):
            lki = L[k, i]
            for c in range(n + 1):
                b[i, c] -= lki * b[k, c]
        d = L[i, i]
        for c in range(n + 1):
            b[i, c] /= d
    nis = 0.0
    for i in range(m):
        nis += y[i] * b[i, n]
    res[1] = nis
    if nis > gate:
        res[0] = 0.0
        return False
    # Kᵀ = S⁻¹ H P = b[:, :n];  x += Kᵀᵀ y,  P −= (H P)ᵀ Kᵀ, except the b_η rows and block:
    # b_η (states 18:21) is a consider state (Schmidt update), never corrected.
    for j in range(n):
        if 18 <= j < 21:
            continue
        t = 0.0
        for i in range(m):
            t += y[i] * b[i, j]
        x[j] += t
    # P[r, c] −= Σᵢ hp[i, r] b[i, c] (i ascending, from 0), a row at a time (contiguous)
    acc = np.empty(n)
    for r in range(n):
        acc[:] = 0.0
        for i in range(m):
            h = hp[i, r]
            for c in range(n):
                acc[c] += h * b[i, c]
        if 18 <= r < 21:
            for c in range(n):
                if not 18 <= c < 21:
                    P[r, c] -= acc[c]
        else:
            for c in range(n):
                P[r, c] -= acc[c]
    res[0] = 1.0
    return True


def _euler_rate_terms(phi: float, theta: float, w0: float, w1: float, w2: float,
                      out: np.ndarray) -> None:
    """ekf._euler_rate_terms into ``out`` (9 + 3 + 3 + 3,): W, W ω, ∂/∂φ, ∂/∂θ."""
    cf, sf = math.cos(phi), math.sin(phi)
    ict = 1.0 / math.cos(theta)
    tt = math.tan(theta)
    s = sf * w1 + cf * w2
    c = cf * w1 - sf * w2
    out[0], out[1], out[2] = 1.0, sf * tt, cf * tt
    out[3], out[4], out[5] = 0.0, cf, -sf
    out[6], out[7], out[8] = 0.0, sf * ict, cf * ict
    out[9], out[10], out[11] = w0 + s * tt, c, s * ict
    out[12], out[13], out[14] = c * tt, -s, c * ict
    out[15], out[16], out[17] = s * ict * ict, 0.0, s * tt * ict


def _rot_terms(phi: float, theta: float, psi: float, u0: float, u1: float, u2: float,
               out: np.ndarray) -> None:
    """ekf._rot_terms into ``out`` (9 + 3 + 9,): R, R u, ∂(R u)/∂η (row major)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    r00, r01, r02 = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
    r10, r11, r12 = ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp
    r20, r21, r22 = -st, sf * ct, cf * ct
    ru0 = r00 * u0 + r01 * u1 + r02 * u2
    ru1 = r10 * u0 + r11 * u1 + r12 * u2
    ru2 = r20 * u0 + r21 * u1 + r22 * u2
    out[0], out[1], out[2] = r00, r01, r02
    out[3], out[4], out[5] = r10, r11, r12
    out[6], out[7], out[8] = r20, r21, r22
    out[9], out[10], out[11] = ru0, ru1, ru2
    out[12], out[13], out[14] = r02 * u1 - r01 * u2, cp * ru2, -ru1
    out[15], out[16], out[17] = r12 * u1 - r11 * u2, sp * ru2, ru0
    out[18], out[19], out[20] = r22 * u1 - r21 * u2, -ct * u0 - sf * st * u1 - cf * st * u2, 0.0


def _predict(x: np.ndarray, P: np.ndarray, u: np.ndarray, dt: float, Q: np.ndarray,
             F: np.ndarray, et: np.ndarray, rt: np.ndarray) -> np.ndarray:
    """One prediction (ekf._Filter.predict_x, then filterpy's P = F P Fᵀ + Q); returns P."""
    h = 0.5 * dt
    hdt2 = h * dt
    phi, theta, psi = x[6], x[7], x[8]
    al0, al1, al2 = x[15], x[16], x[17]
    _euler_rate_terms(phi, theta, x[9] + h * al0, x[10] + h * al1, x[11] + h * al2, et)
    _rot_terms(phi + h * et[9], theta + h * et[10], psi + h * et[11],
               u[0] - x[12], u[1] - x[13], u[2] - x[14], rt)
    a0, a1, a2 = rt[9], rt[10], rt[11] + _G
    x[0] = x[0] + x[3] * dt + a0 * hdt2
    x[1] = x[1] + x[4] * dt + a1 * hdt2
    x[2] = x[2] + x[5] * dt + a2 * hdt2
    x[3] += a0 * dt
    x[4] += a1 * dt
    x[5] += a2 * dt
    x[6] = phi + et[9] * dt
    x[7] = theta + et[10] * dt
    x[8] = _wrap(psi + et[11] * dt)
    x[9] += al0 * dt
    x[10] += al1 * dt
    x[11] += al2 * dt

    # F = ∂f/∂x at the pre-step state (the entries ekf._Filter.predict_x writes)
    F[:, :] = 0.0
    for i in range(F.shape[0]):
        F[i, i] = 1.0
    for i in range(3):
        F[i, 3 + i] = dt
        F[9 + i, 15 + i] = dt
    wa, wb, wc, wd, we, wf = et[1], et[2], et[4], et[5], et[7], et[8]
    dp0, dp1, dp2 = et[12], et[13], et[14]
    dt0, dt2 = et[15], et[17]
    F[6, 6] = 1.0 + dt * dp0
    F[6, 7] = dt * dt0
    F[7, 6] = dt * dp1
    F[7, 7] = 1.0
    F[8, 6] = dt * dp2
    F[8, 7] = dt * dt2
    hdt = h * dt
    F[6, 9], F[6, 10], F[6, 11] = dt, dt * wa, dt * wb
    F[7, 9], F[7, 10], F[7, 11] = 0.0, dt * wc, dt * wd
    F[8, 9], F[8, 10], F[8, 11] = 0.0, dt * we, dt * wf
    F[6, 15], F[6, 16], F[6, 17] = hdt, hdt * wa, hdt * wb
    F[7, 15], F[7, 16], F[7, 17] = 0.0, hdt * wc, hdt * wd
    F[8, 15], F[8, 16], F[8, 17] = 0.0, hdt * we, hdt * wf
    for r in range(3):
        i = 3 * r
        j0, j1, j2 = rt[12 + i], rt[13 + i], rt[14 + i]
        jw1 = h * (j0 * wa + j1 * wc + j2 * we)
        jw2 = h * (j0 * wb + j1 * wd + j2 * wf)
        blk = (j0 + h * (j0 * dp0 + j1 * dp1 + j2 * dp2), j1 + h * (j0 * dt0 + j2 * dt2), j2,
               h * j0, jw1, jw2, -rt[i], -rt[i + 1], -rt[i + 2], h * h * j0, h * jw1, h * jw2)
        for c in range(12):
            F[r, 6 + c] = blk[c] * hdt2
            F[3 + r, 6 + c] = blk[c] * dt
    out = Q.copy()  # F P Fᵀ + Q
    _add_mul_sparse_right_t(_mul_sparse_left(F, P), F, out)
    return out


def _kernel_py(x0: np.ndarray, P0: np.ndarray, u: np.ndarray, dt: float, n_sub: int,
               Q: np.ndarray, meas: np.ndarray, r_att: np.ndarray, r_pos: np.ndarray,
               gate: float, res: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """The kernel's source (compiled by :func:`kernel`).

    ``x0`` (24,), ``P0`` (24, 24): the state (not modified); ``u`` (3,) held specific force
    FRD (m/s²); ``n_sub`` predictions of ``dt`` s each with noise ``Q`` (24, 24); then the rows
    of ``meas`` (k, 8) in order (kind, age, z(6)), with noises ``r_att``, ``r_pos`` (6, 6) and
    the NIS ``gate``; ``res`` (k, 2) ← (applied 0/1, NIS) per row. Returns (x, P, changed):
    new arrays, P symmetrised when ``changed`` (a prediction ran or an update applied).
    """
    n = x0.shape[0]
    x = x0.copy()
    P = P0.copy()
    F = np.empty((n, n))
    et = np.empty(18)
    rt = np.empty(21)
    changed = False
    for _ in range(n_sub):
        P = _predict(x, P, u, dt, Q, F, et, rt)
        changed = True
    H = np.zeros((6, n))
    y = np.empty(6)
    for k in range(meas.shape[0]):
        row = meas[k]
        lat = row[1]
        H[:, :] = 0.0
        if row[0] == KIND_ATT:
            phi, theta, psi = x[6], x[7], x[8]
            w0, w1, w2 = x[9], x[10], x[11]
            al0, al1, al2 = x[15], x[16], x[17]
            hl = 0.5 * lat
            _euler_rate_terms(phi, theta, w0 - hl * al0, w1 - hl * al1, w2 - hl * al2, et)
            wa, wb, wc, wd, we, wf = et[1], et[2], et[4], et[5], et[7], et[8]
            c2 = hl * lat
            H[0, 6], H[0, 7] = 1.0 - lat * et[12], -lat * et[15]
            H[1, 6], H[1, 7] = -lat * et[13], 1.0
            H[2, 6], H[2, 7], H[2, 8] = -lat * et[14], -lat * et[17], 1.0
            H[0, 9], H[0, 10], H[0, 11] = -lat, -lat * wa, -lat * wb
            H[1, 9], H[1, 10], H[1, 11] = 0.0, -lat * wc, -lat * wd
            H[2, 9], H[2, 10], H[2, 11] = 0.0, -lat * we, -lat * wf
            H[0, 15], H[0, 16], H[0, 17] = c2, c2 * wa, c2 * wb
            H[1, 15], H[1, 16], H[1, 17] = 0.0, c2 * wc, c2 * wd
            H[2, 15], H[2, 16], H[2, 17] = 0.0, c2 * we, c2 * wf
            for i in range(3):
                H[i, 18 + i] = 1.0
                H[3 + i, 9 + i] = 1.0
                H[3 + i, 21 + i] = 1.0
                H[3 + i, 15 + i] = -lat
            y[0] = row[2] - (phi - lat * et[9] + x[18])
            y[1] = row[3] - (theta - lat * et[10] + x[19])
            y[2] = _wrap(row[4] - (psi - lat * et[11] + x[20]))
            y[3] = row[5] - (w0 - lat * al0 + x[21])
            y[4] = row[6] - (w1 - lat * al1 + x[22])
            y[5] = row[7] - (w2 - lat * al2 + x[23])
            if _apply(x, P, y, H, r_att, gate, res[k]):
                x[8] = _wrap(x[8])
                changed = True
        else:
            for i in range(3):
                H[i, i] = 1.0
                H[3 + i, 3 + i] = 1.0
            if lat <= 0.0:
                for i in range(6):
                    y[i] = row[2 + i] - x[i]
            else:
                _rot_terms(x[6], x[7], x[8], u[0] - x[12], u[1] - x[13], u[2] - x[14], rt)
                a0, a1, a2 = rt[9], rt[10], rt[11] + _G
                hl2 = 0.5 * lat * lat
                for i in range(3):
                    H[i, 3 + i] = -lat
                    for j in range(3):
                        H[i, 6 + j] = rt[12 + 3 * i + j] * hl2
                        H[3 + i, 6 + j] = rt[12 + 3 * i + j] * -lat
                        H[i, 12 + j] = rt[3 * i + j] * -hl2
                        H[3 + i, 12 + j] = rt[3 * i + j] * lat
                y[0] = row[2] - (x[0] - lat * x[3] + hl2 * a0)
                y[1] = row[3] - (x[1] - lat * x[4] + hl2 * a1)
                y[2] = row[4] - (x[2] - lat * x[5] + hl2 * a2)
                y[3] = row[5] - (x[3] - lat * a0)
                y[4] = row[6] - (x[4] - lat * a1)
                y[5] = row[7] - (x[5] - lat * a2)
            if _apply(x, P, y, H, r_pos, gate, res[k]):
                changed = True
    if changed:
        P = P + P.T
        P *= 0.5
    return x, P, changed


@lru_cache(maxsize=1)
def kernel() -> Callable[..., Any]:
    """The compiled kernel (compiled on first use, cached on disk beside this module)."""
    import numba  # noqa: PLC0415 - deferred: ~0.3 s to import, only when a filter steps

    jit = numba.njit(cache=True, nogil=True)
    g = globals()
    # The helpers first, so that the kernel's source calls their compiled versions.
    for name in ("_wrap", "_mul_sparse_left", "_add_mul_sparse_right_t", "_apply",
                 "_euler_rate_terms", "_rot_terms", "_predict"):
        g[name] = jit(g[name])
    return jit(_kernel_py)
