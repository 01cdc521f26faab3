"""Compiled free-flight step of the rotor plant (numba): the hot loop of every simulation.

:meth:`sitl_plant.physics.Plant.flat_step` spends ~10 µs of interpreter overhead per 1 kHz
step on scalar arithmetic; this kernel does the same arithmetic, in the same order, compiled
(~1 µs). It covers the rotor lag stages and the RK4 step in free flight; the ground contact
(on the ground at the start, or touching down during the step) stays in Python, which the
kernel signals. ``tests/test_physics_jit.py`` checks it against the Python path
(``Plant(..., jit=False)``) to 1e-12 over random states, commands and inputs.

numba is imported when a plant is first built with ``jit=True`` (no import-time cost for
processes that never step a plant); ``NUMBA_DISABLE_JIT=1`` runs the same function as Python.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import numpy as np

# Layout of the float64 parameter vector ``par`` (built once per plant).
P_INV_M, P_IX, P_IY, P_IZ = 0, 1, 2, 3
P_CLX, P_CLY, P_CLZ, P_CQX, P_CQY, P_CQZ = 4, 5, 6, 7, 8, 9
P_GX, P_GY, P_GZ = 10, 11, 12
P_WMIN, P_WMAX, P_TAU_UP, P_TAU_DN = 13, 14, 15, 16
P_GROUND_Z = 17  # NaN: no ground
N_PAR = 18

# Layout of the output vector: status, state (13), rotor speeds (n), then the wrench at the
# three RK4 stage times (f, τx, τy, τz) × 3.
ST_FREE, ST_ON_GROUND, ST_TOUCH_DOWN, ST_NON_FINITE = 0.0, 1.0, 2.0, 3.0


def _step_py(inp: np.ndarray, eff: np.ndarray, par: np.ndarray, h: float,
             out: np.ndarray) -> None:
    """The kernel's source (compiled by :func:`kernel`). ``inp`` packs, in this order, the
    state (13: p v q ω), the rotor speeds (n, rad/s), the rotor commands (n, rad/s), ``c``
    (9: wind, body specific force, NED acceleration incl. gravity) and the external ω̇ (3):
    one array conversion per call instead of five. ``eff`` (n, 4) per rotor (kf, kx, ky, kz)
    with f, τ = eff·ω²; ``par`` (N_PAR,); ``h`` s; ``out`` (1 + 13 + n + 12,) written."""
    n = eff.shape[0]
    y0 = inp[0:13]
    w0 = inp[13:13 + n]
    wc = inp[13 + n:13 + 2 * n]
    c = inp[13 + 2 * n:22 + 2 * n]
    aext = inp[22 + 2 * n:25 + 2 * n]
    e_up = math.exp(-0.5 * h / par[P_TAU_UP])
    e_dn = math.exp(-0.5 * h / par[P_TAU_DN])
    e_up2 = e_up * e_up
    e_dn2 = e_dn * e_dn
    wmin = par[P_WMIN]
    wmax = par[P_WMAX]
    f0 = f1 = f2 = x0 = x1 = x2 = q0 = q1 = q2 = z0 = z1 = z2 = 0.0
    for i in range(n):
        w = w0[i]
        cmd = wc[i]
        cmd = wmin if cmd < wmin else (wmax if cmd > wmax else cmd)
        d = w - cmd
        if cmd > w:
            wh = cmd + d * e_up
            we = cmd + d * e_up2
        else:
            wh = cmd + d * e_dn
            we = cmd + d * e_dn2
        out[14 + i] = we
        s0 = w * w
        s1 = wh * wh
        s2 = we * we
        kf = eff[i, 0]
        kx = eff[i, 1]
        ky = eff[i, 2]
        kz = eff[i, 3]
        f0 += kf * s0
        f1 += kf * s1
        f2 += kf * s2
        x0 += kx * s0
        x1 += kx * s1
        x2 += kx * s2
        q0 += ky * s0
        q1 += ky * s1
        q2 += ky * s2
        z0 += kz * s0
        z1 += kz * s1
        z2 += kz * s2
    k = 14 + n
    out[k], out[k + 1], out[k + 2], out[k + 3] = f0, x0, q0, z0
    out[k + 4], out[k + 5], out[k + 6], out[k + 7] = f1, x1, q1, z1
    out[k + 8], out[k + 9], out[k + 10], out[k + 11] = f2, x2, q2, z2

    im, ix, iy, iz = par[P_INV_M], par[P_IX], par[P_IY], par[P_IZ]
    aex, aey, aez = aext[0], aext[1], aext[2]
    u0t, u0x, u0y, u0z = f0 * im, x0 * ix + aex, q0 * iy + aey, z0 * iz + aez
    u1t, u1x, u1y, u1z = f1 * im, x1 * ix + aex, q1 * iy + aey, z1 * iz + aez
    u2t, u2x, u2y, u2z = f2 * im, x2 * ix + aex, q2 * iy + aey, z2 * iz + aez
    gz = par[P_GROUND_Z]
    if gz == gz and y0[2] >= gz and y0[5] >= 0.0:
        out[0] = ST_ON_GROUND
        return

    clx, cly, clz = par[P_CLX], par[P_CLY], par[P_CLZ]
    cqx, cqy, cqz = par[P_CQX], par[P_CQY], par[P_CQZ]
    gx_, gy_, gz_ = par[P_GX], par[P_GY], par[P_GZ]
    windx, windy, windz = c[0], c[1], c[2]
    fbx, fby, fbz = c[3], c[4], c[5]
    anx, any_, anz = c[6], c[7], c[8]

    px, py, pz = y0[0], y0[1], y0[2]
    vx, vy, vz = y0[3], y0[4], y0[5]
    qw, qx, qy, qz = y0[6], y0[7], y0[8], y0[9]
    wx, wy, wz = y0[10], y0[11], y0[12]
    hh = 0.5 * h

    # The same derivative as physics._make_derivative, written out for the four stages.
    # stage values (v̇, q̇, ω̇ and the stage velocity) × 4 stages: one allocation, row views
    stg = np.empty((13, 4))
    ax_ = stg[0]
    ay_ = stg[1]
    az_ = stg[2]
    ew_ = stg[3]
    ex_ = stg[4]
    ey_ = stg[5]
    ez_ = stg[6]
    bx_ = stg[7]
    by_ = stg[8]
    bz_ = stg[9]
    svx = stg[10]
    svy = stg[11]
    svz = stg[12]
    sv_x, sv_y, sv_z = vx, vy, vz
    sq_w, sq_x, sq_y, sq_z = qw, qx, qy, qz
    so_x, so_y, so_z = wx, wy, wz
    for s in range(4):
        if s == 0:
            thr, alx, aly, alz = u0t, u0x, u0y, u0z
        elif s == 3:
            thr, alx, aly, alz = u2t, u2x, u2y, u2z
        else:
            thr, alx, aly, alz = u1t, u1x, u1y, u1z
        if s > 0:
            g = h if s == 3 else hh
            sv_x, sv_y, sv_z = vx + g * ax_[s - 1], vy + g * ay_[s - 1], vz + g * az_[s - 1]
            sq_w = qw + g * ew_[s - 1]
            sq_x = qx + g * ex_[s - 1]
            sq_y = qy + g * ey_[s - 1]
            sq_z = qz + g * ez_[s - 1]
            so_x, so_y, so_z = wx + g * bx_[s - 1], wy + g * by_[s - 1], wz + g * bz_[s - 1]
        svx[s], svy[s], svz[s] = sv_x, sv_y, sv_z
        xx, yy, zz = sq_x * sq_x, sq_y * sq_y, sq_z * sq_z
        xy, xz, yz = sq_x * sq_y, sq_x * sq_z, sq_y * sq_z
        sw_x, sw_y, sw_z = sq_w * sq_x, sq_w * sq_y, sq_w * sq_z
        r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - sw_z), 2.0 * (xz + sw_y)
        r10, r11, r12 = 2.0 * (xy + sw_z), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - sw_x)
        r20, r21, r22 = 2.0 * (xz - sw_y), 2.0 * (yz + sw_x), 1.0 - 2.0 * (xx + yy)
        ux, uy, uz = sv_x - windx, sv_y - windy, sv_z - windz
        bx = r00 * ux + r10 * uy + r20 * uz
        by = r01 * ux + r11 * uy + r21 * uz
        bz = r02 * ux + r12 * uy + r22 * uz
        sx = fbx - (clx + cqx * abs(bx)) * bx
        sy = fby - (cly + cqy * abs(by)) * by
        sz = fbz - thr - (clz + cqz * abs(bz)) * bz
        ax_[s] = r00 * sx + r01 * sy + r02 * sz + anx
        ay_[s] = r10 * sx + r11 * sy + r12 * sz + any_
        az_[s] = r20 * sx + r21 * sy + r22 * sz + anz
        ew_[s] = 0.5 * (-sq_x * so_x - sq_y * so_y - sq_z * so_z)
        ex_[s] = 0.5 * (sq_w * so_x + sq_y * so_z - sq_z * so_y)
        ey_[s] = 0.5 * (sq_w * so_y - sq_x * so_z + sq_z * so_x)
        ez_[s] = 0.5 * (sq_w * so_z + sq_x * so_y - sq_y * so_x)
        bx_[s] = alx - gx_ * so_y * so_z
        by_[s] = aly - gy_ * so_z * so_x
        bz_[s] = alz - gz_ * so_x * so_y

    h6 = h / 6.0
    px += h6 * (svx[0] + 2.0 * (svx[1] + svx[2]) + svx[3])
    py += h6 * (svy[0] + 2.0 * (svy[1] + svy[2]) + svy[3])
    pz += h6 * (svz[0] + 2.0 * (svz[1] + svz[2]) + svz[3])
    vx += h6 * (ax_[0] + 2.0 * (ax_[1] + ax_[2]) + ax_[3])
    vy += h6 * (ay_[0] + 2.0 * (ay_[1] + ay_[2]) + ay_[3])
    vz += h6 * (az_[0] + 2.0 * (az_[1] + az_[2]) + az_[3])
    qw += h6 * (ew_[0] + 2.0 * (ew_[1] + ew_[2]) + ew_[3])
    qx += h6 * (ex_[0] + 2.0 * (ex_[1] + ex_[2]) + ex_[3])
    qy += h6 * (ey_[0] + 2.0 * (ey_[1] + ey_[2]) + ey_[3])
    qz += h6 * (ez_[0] + 2.0 * (ez_[1] + ez_[2]) + ez_[3])
    wx += h6 * (bx_[0] + 2.0 * (bx_[1] + bx_[2]) + bx_[3])
    wy += h6 * (by_[0] + 2.0 * (by_[1] + by_[2]) + by_[3])
    wz += h6 * (bz_[0] + 2.0 * (bz_[1] + bz_[2]) + bz_[3])
    if not math.isfinite(px + py + pz + vx + vy + vz + qw + qx + qy + qz + wx + wy + wz):
        out[0] = ST_NON_FINITE
        return
    inv_norm = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    out[1], out[2], out[3] = px, py, pz
    out[4], out[5], out[6] = vx, vy, vz
    out[7], out[8], out[9], out[10] = qw * inv_norm, qx * inv_norm, qy * inv_norm, qz * inv_norm
    out[11], out[12], out[13] = wx, wy, wz
    out[0] = ST_TOUCH_DOWN if gz == gz and pz >= gz else ST_FREE


@lru_cache(maxsize=1)
def kernel() -> Callable[..., Any]:
    """The compiled kernel (compiled on first use, cached on disk beside this module)."""
    import numba  # noqa: PLC0415 - deferred: ~0.3 s to import, only plants that step need it

    return numba.njit(cache=True, nogil=True)(_step_py)


def _steps_py(inp: np.ndarray, exts: np.ndarray, eff: np.ndarray, par: np.ndarray, h: float,
              out: np.ndarray) -> int:
    """Up to ``len(exts)`` free-flight steps of :func:`_step_py` in one call: step ``j`` runs
    with the external constants ``exts[j]`` (c (9), then ω̇ (3)), and its end state becomes the
    next one's start (``inp``'s state and rotor speeds, updated in place). Stops at the first
    step that is not free flight (contact, non-finite): returns the number of steps done,
    ``inp`` then holds the state before that step. ``out`` is the last step's, as for one
    step. The same arithmetic as that many calls of the one-step kernel."""
    n = eff.shape[0]
    k = 13 + 2 * n
    for j in range(exts.shape[0]):
        for i in range(12):
            inp[k + i] = exts[j, i]
        _STEP(inp, eff, par, h, out)
        if out[0] != ST_FREE:
            return j
        for i in range(13 + n):
            inp[i] = out[1 + i]
    return exts.shape[0]


_STEP: Any = None  # the compiled one-step kernel, called by the compiled _steps_py


@lru_cache(maxsize=1)
def steps_kernel() -> Callable[..., Any]:
    """The compiled multi-step kernel (:func:`_steps_py`; cached on disk as :func:`kernel`)."""
    import numba  # noqa: PLC0415

    global _STEP
    _STEP = kernel()
    return numba.njit(cache=True, nogil=True)(_steps_py)

