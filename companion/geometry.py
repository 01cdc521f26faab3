"""Rotations and frame helpers. Frames: world = NED, body = FRD (x forward, y right, z down).

Euler angles are Z-Y-X (yaw ψ, pitch θ, roll φ), stored as ``[roll, pitch, yaw]`` in radians.
Quaternions are Hamilton, scalar first ``q_wxyz``, and rotate body vectors into NED:
``v_ned = R(q) v_frd``. Functions take and return ``numpy`` float64 arrays; scalar-heavy code
uses ``math`` because numpy's per-call overhead dominates for 3-vectors.
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY_M_S2 = 9.81
E3 = np.array([0.0, 0.0, 1.0])


def wrap_pi(angle_rad: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle (or array of angles) to (-π, π]."""
    if type(angle_rad) is float:  # fast path, same arithmetic as np.mod (Python float %)
        return math.pi - (math.pi - angle_rad) % (2.0 * math.pi)
    wrapped = np.pi - np.mod(np.pi - np.asarray(angle_rad, dtype=float), 2.0 * np.pi)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def euler_to_rotation(euler_rad: np.ndarray) -> np.ndarray:
    """R_body_to_ned (3×3) from ``[roll, pitch, yaw]``; the paper's R(η)."""
    phi, theta, psi = float(euler_rad[0]), float(euler_rad[1]), float(euler_rad[2])
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
            [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
            [-st, sf * ct, cf * ct],
        ]
    )


def body_z_ned(euler_rad: np.ndarray) -> np.ndarray:
    """R(η) e3 (3,): the body z axis in NED, the third column of :func:`euler_to_rotation`
    without building the 3×3 matrix (thrust acts along −body z: ``u = f · body_z_ned(η)``)."""
    phi, theta, psi = float(euler_rad[0]), float(euler_rad[1]), float(euler_rad[2])
    cf, sf = math.cos(phi), math.sin(phi)
    st = math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array((cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * math.cos(theta)))


def rotation_to_euler(r_body_to_ned: np.ndarray) -> np.ndarray:
    """``[roll, pitch, yaw]`` (rad) from R_body_to_ned; pitch clipped to [-π/2, π/2]."""
    r = r_body_to_ned
    pitch = -math.asin(max(-1.0, min(1.0, float(r[2, 0]))))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    return np.array([roll, pitch, yaw])


def quat_to_rotation(q_wxyz: np.ndarray) -> np.ndarray:
    """R_body_to_ned (3×3) from a unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = (float(c) for c in q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_to_quat(euler_rad: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` from Z-Y-X ``[roll, pitch, yaw]`` (rad)."""
    hr, hp, hy = 0.5 * float(euler_rad[0]), 0.5 * float(euler_rad[1]), 0.5 * float(euler_rad[2])
    cr, sr = math.cos(hr), math.sin(hr)
    cp, sp = math.cos(hp), math.sin(hp)
    cy, sy = math.cos(hy), math.sin(hy)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler(q_wxyz: np.ndarray) -> np.ndarray:
    """Z-Y-X ``[roll, pitch, yaw]`` (rad) from a unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = (float(c) for c in q_wxyz)
    return np.array(quat_to_euler_floats(w, x, y, z))


def quat_to_euler_floats(w: float, x: float, y: float,
                         z: float) -> tuple[float, float, float]:
    """:func:`quat_to_euler` on the four floats, as floats (for hot paths: no arrays)."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def euler_rate_matrix(euler_rad: np.ndarray) -> np.ndarray:
    """W(η) (3×3) with η̇ = W(η) ω_frd, for Z-Y-X Euler angles. Singular at pitch = ±π/2."""
    phi, theta = float(euler_rad[0]), float(euler_rad[1])
    sf, cf = math.sin(phi), math.cos(phi)
    ct, tt = math.cos(theta), math.tan(theta)
    return np.array(
        [
            [1.0, sf * tt, cf * tt],
            [0.0, cf, -sf],
            [0.0, sf / ct, cf / ct],
        ]
    )
