"""Compiled NDOB cascade step (numba): :meth:`companion.control.ndob.NdobController.step`.

The Python step spends ~28 µs per call on scalar arithmetic in the interpreter. This kernel
does the same arithmetic, in the same order, compiled: observer inputs (``NDOB_OBS_FEED``),
the position loop (observer, law, thrust limits, Step 2), the attitude loop (observer,
command filter, law), the allocation (roll/pitch > thrust > yaw desaturation and final clip,
or the unlimited pass-through), the motor-lag prediction with the interval-mean (Simpson)
wrench, and the finiteness test of the inputs. The estimate and the reference come packed in
one float64 vector (np.concatenate converts whatever they are: lists, strided or read-only
views); the NdobState's own arrays, which this module and ndob.py make, are passed as they
are (typing an argument costs numba less than packing it); the constants come as one array.
The kernel returns one fresh output array, which the caller slices into the new state's
arrays (views of it, never of an older one).

``tests/test_ndob_jit.py`` checks it against the Python path (``NdobController(...,
compiled=False)``) to 1e-12 over random states, including saturating allocations. The last
ulp can differ: ``math.hypot`` (CPython's own algorithm vs libm) and the 4×N products
(numpy's BLAS vs a plain loop).

numba is imported when the first compiled controller is built (no import-time cost);
``NUMBA_DISABLE_JIT=1`` runs the same function as Python.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import numpy as np

# ---- layout of the packed estimate and reference ``e`` (np.concatenate order)
E_P, E_V, E_ETA, E_W = 0, 3, 6, 9  # estimate: pos, vel, euler, omega
E_RP, E_RV, E_RA = 12, 15, 18  # reference: pos, vel, acc
E_YAW, E_DT, E_FAP = 21, 22, 23  # reference yaw, dt, the state's realised thrust
N_E = 24

# ---- layout of the constant vector ``par`` (float64, one per controller and dt)
P_N, P_MODE, P_FEED, P_LAG = 0, 1, 2, 3  # rotors; 0 Allocator 1 unlimited; obs_feed; lag 0/1
P_POS = 4  # 13: m kp k1 k2 a c0 c1·kp² kp·g m·g dp_max uz_min tan(tilt) f_max
P_ATT = 17  # 10: jx jy jz keta k3 k4 a c0 c1·keta² deta_max
P_CF = 27  # 10: command filter Φx (4), Φu (2), Φr (2), wn², 2ζwn
P_LAGK = 37  # 4: a_up a_dn (dt), a_up a_dn (dt/2)
P_SHARE, P_LO, P_HI = 41, 42, 43  # M† thrust share, ω_min², ω_max²
P_ARR = 44  # M† columns τx, τy, τz (3n), M rows (4n), M† rows (4n)
MODE_LIMITED, MODE_UNLIMITED = 0.0, 1.0

# ---- layout of the output vector
O_STATUS, O_F, O_FA, O_FACH = 0, 1, 2, 3  # status (ST_*); f; realised f; achieved f
O_RPS, O_LAM, O_SHIFT = 4, 5, 6  # allocation rp_scale, yaw λ, thrust shifted 0/1
O_ZP, O_V, O_U = 7, 10, 13  # new z_p, vel (copy), u
O_ZE, O_W, O_CF = 16, 19, 22  # new z_eta, omega (copy), cf_x (9, rows η_c, η̇_c, η_d)
O_TAU, O_TQA, O_TQACH = 31, 34, 37  # requested τ, realised τ, achieved τ
O_EUL, O_DP, O_DETA = 40, 43, 46  # η_d, d̂_p, d̂_η
O_OMEGA = 49  # rotor command (n), then predicted rotor speeds (n)
N_OUT_FIXED = 49  # + 2n
ST_OK, ST_NON_FINITE, ST_SHAPE = 0.0, 1.0, 2.0  # non-finite input sum; wrong vector lengths

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def pack_constants(n_rotors: int, unlimited: bool, obs_feed: int, kpos: tuple, katt: tuple,
                   fk: tuple, lag: tuple | None, share: float, lo: float, hi: float,
                   pinv: np.ndarray, eff: np.ndarray) -> np.ndarray:
    """The ``par`` vector: the Python path's constant tuples (ndob._pos_consts,
    ndob._att_consts, CommandFilter._fk, the motor-lag coefficients) and the allocator's
    M† (N×4) and M (4×N) as float64, in the layout above."""
    n = int(n_rotors)
    par = np.zeros(P_ARR + 11 * n)
    par[P_N] = n
    par[P_MODE] = MODE_UNLIMITED if unlimited else MODE_LIMITED
    par[P_FEED] = obs_feed
    par[P_POS:P_POS + 13] = kpos
    par[P_ATT:P_ATT + 10] = katt
    par[P_CF:P_CF + 10] = fk
    if lag is not None:
        par[P_LAG] = 1.0
        par[P_LAGK:P_LAGK + 4] = lag
    par[P_SHARE], par[P_LO], par[P_HI] = share, lo, hi
    p = np.asarray(pinv, dtype=float)
    m = np.asarray(eff, dtype=float)
    if p.shape != (n, 4) or m.shape != (4, n):
        raise ValueError(f"ndob_jit: need M† ({n}, 4) and M (4, {n}), got {p.shape}, {m.shape}")
    par[P_ARR:P_ARR + 3 * n] = p[:, 1:4].T.ravel()
    par[P_ARR + 3 * n:P_ARR + 7 * n] = m.ravel()
    par[P_ARR + 7 * n:P_ARR + 11 * n] = p.ravel()
    return par


def _step_py(e: np.ndarray, z_p: np.ndarray, vel_prev: np.ndarray, u_prev: np.ndarray,
             z_eta: np.ndarray, omega_prev: np.ndarray, cf_x: np.ndarray,
             tq_applied: np.ndarray, tq_requested: np.ndarray, rotor_pred: np.ndarray,
             par: np.ndarray) -> np.ndarray:
    """The kernel's source (compiled by :func:`kernel`). ``e`` the packed estimate and
    reference (E_* layout), then the NdobState's arrays: z_p, vel_prev, u_prev, z_eta,
    omega_prev, cf_x (3, 3), torque applied and requested, rotor speeds (n); ``par`` as laid
    out above. Returns a new (N_OUT_FIXED + 2n,) array. Every expression mirrors the Python
    path in companion/control/ndob.py and allocation.py (same operands, same order)."""
    n = int(par[P_N])
    out = np.empty(N_OUT_FIXED + 2 * n)
    if (len(e) != N_E or len(z_p) != 3 or len(vel_prev) != 3 or len(u_prev) != 3
            or len(z_eta) != 3 or len(omega_prev) != 3 or cf_x.shape[0] != 3
            or cf_x.shape[1] != 3 or len(tq_applied) != 3 or len(tq_requested) != 3
            or len(rotor_pred) != n):
        out[O_STATUS] = ST_SHAPE
        return out
    pi = _PI
    two_pi = _TWO_PI
    px, py, pz = e[E_P], e[E_P + 1], e[E_P + 2]
    vx, vy, vz = e[E_V], e[E_V + 1], e[E_V + 2]
    eta0, eta1, eta2 = e[E_ETA], e[E_ETA + 1], e[E_ETA + 2]
    wx, wy, wz = e[E_W], e[E_W + 1], e[E_W + 2]
    rpx, rpy, rpz = e[E_RP], e[E_RP + 1], e[E_RP + 2]
    rvx, rvy, rvz = e[E_RV], e[E_RV + 1], e[E_RV + 2]
    rax, ray, raz = e[E_RA], e[E_RA + 1], e[E_RA + 2]
    yaw, dt, f_ap = e[E_YAW], e[E_DT], e[E_FAP]
    # The Python path's one-sum finiteness test (the caller names the culprit if it fails)
    s = (px + py + pz + vx + vy + vz + eta0 + eta1 + eta2 + wx + wy + wz + rpx + rpy + rpz
         + rvx + rvy + rvz + rax + ray + raz + yaw + dt)
    out[O_STATUS] = ST_OK if math.isfinite(s) else ST_NON_FINITE

    # ---- observer inputs (NDOB_OBS_FEED)
    feed = par[P_FEED]
    if feed == 1.0:
        cf, sf = math.cos(eta0), math.sin(eta0)
        ct, st = math.cos(eta1), math.sin(eta1)
        cp, sp = math.cos(eta2), math.sin(eta2)
        uax = f_ap * (cf * st * cp + sf * sp)
        uay = f_ap * (cf * st * sp - sf * cp)
        uaz = f_ap * (cf * ct)
    else:
        uax, uay, uaz = u_prev[0], u_prev[1], u_prev[2]
    if feed == 0.0:
        tax, tay, taz = tq_requested[0], tq_requested[1], tq_requested[2]
    else:
        tax, tay, taz = tq_applied[0], tq_applied[1], tq_applied[2]

    # ---- position loop (ndob._position_kernel)
    k = P_POS
    m, kp, k1, k2, a, c0, ckk = par[k], par[k + 1], par[k + 2], par[k + 3], par[k + 4], \
        par[k + 5], par[k + 6]
    kpg, mg, dp, uz_min, tan_t, f_max = par[k + 7], par[k + 8], par[k + 9], par[k + 10], \
        par[k + 11], par[k + 12]
    qx, qy, qz = vel_prev[0], vel_prev[1], vel_prev[2]
    zx = a * z_p[0] + c0 * (-kp * (kp * qx - uax / m)) - ckk * (vx - qx)
    zy = a * z_p[1] + c0 * (-kp * (kp * qy - uay / m)) - ckk * (vy - qy)
    zz = a * z_p[2] + c0 * (-kp * (kp * qz - uaz / m) - kpg) - ckk * (vz - qz)
    dx, dy, dz = zx + kp * vx, zy + kp * vy, zz + kp * vz
    if dp > 0.0:
        cx = -dp if dx < -dp else (dp if dx > dp else dx)
        cy = -dp if dy < -dp else (dp if dy > dp else dy)
        cz = -dp if dz < -dp else (dp if dz > dp else dz)
        zx, zy, zz = zx + (cx - dx), zy + (cy - dy), zz + (cz - dz)
        dx, dy, dz = cx, cy, cz
    z1x, z1y, z1z = px - rpx, py - rpy, pz - rpz
    ex, ey, ez = vx - rvx, vy - rvy, vz - rvz
    z2x, z2y, z2z = ex + k1 * z1x, ey + k1 * z1y, ez + k1 * z1z
    ux = m * (z1x + k2 * z2x + dx - rax + k1 * ex)
    uy = m * (z1y + k2 * z2y + dy - ray + k1 * ey)
    uz = m * (z1z + k2 * z2z + dz - raz + k1 * ez) + mg
    if uz < uz_min:
        uz = uz_min
    h = math.hypot(ux, uy)
    h_max = uz * tan_t
    if h > h_max:
        ux, uy = ux * h_max / h, uy * h_max / h
    nrm = math.sqrt(ux * ux + uy * uy + uz * uz)
    if nrm > f_max:
        sc = f_max / nrm
        ux, uy, uz = ux * sc, uy * sc, uz * sc
    cy_, sy_ = math.cos(yaw), math.sin(yaw)
    theta = math.atan2(ux * cy_ + uy * sy_, uz)
    phi = math.atan2(math.cos(theta) * (ux * sy_ - uy * cy_), uz)
    f = math.sqrt(ux * ux + uy * uy + uz * uz)
    out[O_ZP], out[O_ZP + 1], out[O_ZP + 2] = zx, zy, zz
    out[O_V], out[O_V + 1], out[O_V + 2] = vx, vy, vz
    out[O_U], out[O_U + 1], out[O_U + 2] = ux, uy, uz
    out[O_DP], out[O_DP + 1], out[O_DP + 2] = dx, dy, dz
    out[O_EUL], out[O_EUL + 1], out[O_EUL + 2] = phi, theta, yaw
    out[O_F] = f

    # ---- attitude loop (ndob._attitude_kernel with _filter_kernel)
    k = P_ATT
    jx, jy, jz, ke, k3, k4 = par[k], par[k + 1], par[k + 2], par[k + 3], par[k + 4], par[k + 5]
    a, c0, ckk, de = par[k + 6], par[k + 7], par[k + 8], par[k + 9]
    qx, qy, qz = omega_prev[0], omega_prev[1], omega_prev[2]
    zx = a * z_eta[0] + c0 * (-ke * (ke * qx + tax / jx)) - ckk * (wx - qx)
    zy = a * z_eta[1] + c0 * (-ke * (ke * qy + tay / jy)) - ckk * (wy - qy)
    zz = a * z_eta[2] + c0 * (-ke * (ke * qz + taz / jz)) - ckk * (wz - qz)
    dx, dy, dz = zx + ke * wx, zy + ke * wy, zz + ke * wz
    if de > 0.0:
        cx = -de if dx < -de else (de if dx > de else dx)
        cy = -de if dy < -de else (de if dy > de else dy)
        cz = -de if dz < -de else (de if dz > de else dz)
        zx, zy, zz = zx + (cx - dx), zy + (cy - dy), zz + (cz - dz)
        dx, dy, dz = cx, cy, cz
    # command filter
    k = P_CF
    x00, x01, x10, x11 = par[k], par[k + 1], par[k + 2], par[k + 3]
    pu0, pu1, pr0, pr1, wn2, zw2 = par[k + 4], par[k + 5], par[k + 6], par[k + 7], \
        par[k + 8], par[k + 9]
    fex, fey, fez = cf_x[0, 0], cf_x[0, 1], cf_x[0, 2]
    frx, fry, frz = cf_x[1, 0], cf_x[1, 1], cf_x[1, 2]
    fpx, fpy, fpz = cf_x[2, 0], cf_x[2, 1], cf_x[2, 2]
    gx = fex + (pi - (pi - (fpx - fex)) % two_pi)
    gy = fey + (pi - (pi - (fpy - fey)) % two_pi)
    gz = fez + (pi - (pi - (fpz - fez)) % two_pi)
    hx = fex + (pi - (pi - (phi - fex)) % two_pi)
    hy = fey + (pi - (pi - (theta - fey)) % two_pi)
    hz = fez + (pi - (pi - (yaw - fez)) % two_pi)
    ax = x00 * fex + x01 * frx + pu0 * gx + pr0 * (hx - gx)
    ay = x00 * fey + x01 * fry + pu0 * gy + pr0 * (hy - gy)
    az = x00 * fez + x01 * frz + pu0 * gz + pr0 * (hz - gz)
    bx = x10 * fex + x11 * frx + pu1 * gx + pr1 * (hx - gx)
    by = x10 * fey + x11 * fry + pu1 * gy + pr1 * (hy - gy)
    bz = x10 * fez + x11 * frz + pu1 * gz + pr1 * (hz - gz)
    ecx, ecy, ecz = pi - (pi - ax) % two_pi, pi - (pi - ay) % two_pi, pi - (pi - az) % two_pi
    accx, accy, accz = wn2 * (hx - ax) - zw2 * bx, wn2 * (hy - ay) - zw2 * by, \
        wn2 * (hz - az) - zw2 * bz
    # torque law
    e1x = pi - (pi - (eta0 - ecx)) % two_pi
    e1y = pi - (pi - (eta1 - ecy)) % two_pi
    e1z = pi - (pi - (eta2 - ecz)) % two_pi
    ewx, ewy, ewz = wx - bx, wy - by, wz - bz
    tx = jx * (-e1x - k4 * (ewx + k3 * e1x) + accx - k3 * ewx - dx)
    ty = jy * (-e1y - k4 * (ewy + k3 * e1y) + accy - k3 * ewy - dy)
    tz = jz * (-e1z - k4 * (ewz + k3 * e1z) + accz - k3 * ewz - dz)
    out[O_ZE], out[O_ZE + 1], out[O_ZE + 2] = zx, zy, zz
    out[O_W], out[O_W + 1], out[O_W + 2] = wx, wy, wz
    out[O_CF], out[O_CF + 1], out[O_CF + 2] = ecx, ecy, ecz
    out[O_CF + 3], out[O_CF + 4], out[O_CF + 5] = bx, by, bz
    out[O_CF + 6], out[O_CF + 7], out[O_CF + 8] = phi, theta, yaw
    out[O_DETA], out[O_DETA + 1], out[O_DETA + 2] = dx, dy, dz
    out[O_TAU], out[O_TAU + 1], out[O_TAU + 2] = tx, ty, tz

    # ---- allocation (allocation.Allocator.allocate / UnlimitedAllocator.allocate)
    c1o = P_ARR  # M† column τx; τy at +n, τz at +2n
    mo = P_ARR + 3 * n  # M rows
    po = P_ARR + 7 * n  # M† rows
    om = O_OMEGA
    sq = np.empty(n)
    if par[P_MODE] == MODE_UNLIMITED:
        for i in range(n):
            j = po + 4 * i
            v = par[j] * f + par[j + 1] * tx + par[j + 2] * ty + par[j + 3] * tz
            sq[i] = 0.0 if v < 0.0 else v  # np.maximum(v, 0): NaN passes
            out[om + i] = math.sqrt(sq[i])
        out[O_FACH] = f
        out[O_TQACH], out[O_TQACH + 1], out[O_TQACH + 2] = tx, ty, tz
        out[O_RPS], out[O_LAM], out[O_SHIFT] = 1.0, 1.0, 0.0
    else:
        lo, hi = par[P_LO], par[P_HI]
        rp = np.empty(n)
        rp_min = rp_max = 0.0
        for i in range(n):
            r = par[c1o + i] * tx + par[c1o + n + i] * ty
            rp[i] = r
            if i == 0:
                rp_min = rp_max = r
            else:  # min()/max() of a list: the first extreme is kept
                if r < rp_min:
                    rp_min = r
                if r > rp_max:
                    rp_max = r
        base = par[P_SHARE] * f
        spread = rp_max - rp_min
        rp_scale = 1.0
        if spread > hi - lo:
            rp_scale = (hi - lo) / spread
            for i in range(n):
                rp[i] = rp[i] * rp_scale
            rp_min *= rp_scale
            rp_max *= rp_scale
        # min(max(base, lo − rp_min), hi − rp_max) as the builtins compare
        shifted = base
        t = lo - rp_min
        if t > shifted:
            shifted = t
        t = hi - rp_max
        if t < shifted:
            shifted = t
        lam = 1.0
        sq_min = sq_max = 0.0
        for i in range(n):
            v = shifted + rp[i] + par[c1o + 2 * n + i] * tz
            sq[i] = v
            if i == 0:
                sq_min = sq_max = v
            else:
                if v < sq_min:
                    sq_min = v
                if v > sq_max:
                    sq_max = v
        if not (sq_min >= lo and sq_max <= hi):
            for i in range(n):
                yi = par[c1o + 2 * n + i] * tz
                if yi > 0.0:
                    q = (hi - (shifted + rp[i])) / yi
                    if q < lam:
                        lam = q
                elif yi < 0.0:
                    q = (lo - (shifted + rp[i])) / yi
                    if q < lam:
                        lam = q
            if lam < 0.0:
                lam = 0.0
            for i in range(n):
                v = shifted + rp[i] + lam * (par[c1o + 2 * n + i] * tz)
                sq[i] = lo if v < lo else (hi if v > hi else v)
        fa = mx = my = mz = 0.0
        for i in range(n):
            s2 = sq[i]
            fa += par[mo + i] * s2
            mx += par[mo + n + i] * s2
            my += par[mo + 2 * n + i] * s2
            mz += par[mo + 3 * n + i] * s2
            out[om + i] = math.sqrt(s2)
        out[O_FACH] = fa
        out[O_TQACH], out[O_TQACH + 1], out[O_TQACH + 2] = mx, my, mz
        out[O_RPS], out[O_LAM] = rp_scale, lam
        # not math.isclose(shifted, base, rel_tol=1e-12, abs_tol=1e-9)
        close = shifted == base
        if not close and math.isfinite(shifted) and math.isfinite(base):
            diff = abs(base - shifted)
            close = (diff <= abs(1e-12 * base) or diff <= abs(1e-12 * shifted)
                     or diff <= 1e-9)
        out[O_SHIFT] = 0.0 if close else 1.0

    # ---- motor lag: rotor speeds after dt, and the interval-mean wrench (Simpson on ω²)
    op = O_OMEGA + n
    if par[P_LAG] == 1.0:
        k = P_LAGK
        a_up, a_dn, h_up, h_dn = par[k], par[k + 1], par[k + 2], par[k + 3]
        fa = mx = my = mz = 0.0
        for i in range(n):
            w0 = rotor_pred[i]
            c = out[om + i]
            d = w0 - c
            if c >= w0:
                w1, wm = c + d * a_up, c + d * h_up
            else:
                w1, wm = c + d * a_dn, c + d * h_dn
            out[op + i] = w1
            ms = (w0 * w0 + 4.0 * wm * wm + w1 * w1) / 6.0
            fa += par[mo + i] * ms
            mx += par[mo + n + i] * ms
            my += par[mo + 2 * n + i] * ms
            mz += par[mo + 3 * n + i] * ms
        out[O_FA] = fa
        out[O_TQA], out[O_TQA + 1], out[O_TQA + 2] = mx, my, mz
    else:  # what the actuators produce is what the allocation achieved
        for i in range(n):
            out[op + i] = out[om + i]
        out[O_FA] = out[O_FACH]
        out[O_TQA], out[O_TQA + 1], out[O_TQA + 2] = \
            out[O_TQACH], out[O_TQACH + 1], out[O_TQACH + 2]
    return out


# One signature, compiled eagerly: C-contiguous, writable float64 arrays (what the Python and
# compiled steps and NdobController.init make). Anything else in a state (lists, strided or
# read-only views) is refused by the dispatcher; the caller then converts and retries (slow:
# numba's refusal costs ~0.4 ms, which is why the estimate and reference come packed).
_SIGNATURE = ("float64[::1](" + "float64[::1], " * 6 + "float64[:, ::1], "
              + "float64[::1], " * 3 + "float64[::1])")


@lru_cache(maxsize=1)
def kernel() -> Callable[..., Any]:
    """The compiled kernel (compiled, or loaded from the disk cache beside this module, on
    first use): ``kernel()(e, *state_arrays, par) -> out`` as :func:`_step_py`."""
    import numba  # noqa: PLC0415 - deferred: ~0.3 s to import, only compiled controllers

    return numba.njit(_SIGNATURE, cache=True, nogil=True)(_step_py)
