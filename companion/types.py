"""Data exchanged between the plant's sensors, the estimator, the controllers and the actuators.

Every field name carries its unit and frame: world frame NED, body frame FRD, SI units,
Euler angles ``[roll, pitch, yaw]`` Z-Y-X in rad, quaternions ``q_wxyz`` body→NED.
Vectors are ``numpy`` float64 arrays of the stated shape. These classes are transport-free:
the MAVLink side (``mavlink_bridge``, the plant's autopilot) translates to and from them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.frozen import builder

N_ROTORS = 8


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """What an autopilot reports as ATTITUDE: its attitude and body rates, sampled at ``time_s``."""

    time_s: float
    euler_rad: np.ndarray  # (3,) roll, pitch, yaw
    omega_frd_rad_s: np.ndarray  # (3,) body rates p, q, r


@dataclass(frozen=True, slots=True)
class PositionSample:
    """LOCAL_POSITION_NED-like sample: position and velocity in NED, sampled at ``time_s``."""

    time_s: float
    pos_ned_m: np.ndarray  # (3,)
    vel_ned_m_s: np.ndarray  # (3,)


@dataclass(frozen=True, slots=True)
class ImuSample:
    """HIGHRES_IMU-like sample: specific force (accelerometer) and gyro, both in FRD."""

    time_s: float
    accel_frd_m_s2: np.ndarray  # (3,) specific force: hover reads ≈ [0, 0, -g]
    gyro_frd_rad_s: np.ndarray  # (3,)


Measurement = AttitudeSample | PositionSample | ImuSample


@dataclass(frozen=True, slots=True)
class StateEstimate:
    """The controllers' view of the vehicle (from the EKF, or ground truth when it is off)."""

    time_s: float
    pos_ned_m: np.ndarray  # (3,)
    vel_ned_m_s: np.ndarray  # (3,)
    euler_rad: np.ndarray  # (3,) roll, pitch, yaw
    omega_frd_rad_s: np.ndarray  # (3,)


@dataclass(frozen=True, slots=True)
class TrajectoryPoint:
    """Reference at one instant: position and its first three derivatives in NED, and yaw."""

    pos_ned_m: np.ndarray  # (3,)
    vel_ned_m_s: np.ndarray  # (3,)
    acc_ned_m_s2: np.ndarray  # (3,)
    jerk_ned_m_s3: np.ndarray  # (3,)
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    yaw_acc_rad_s2: float = 0.0


@dataclass(frozen=True, slots=True)
class WrenchCommand:
    """Collective thrust along −z_FRD and body torque: what the ``ideal`` actuators apply."""

    thrust_n: float
    torque_frd_nm: np.ndarray  # (3,)


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """What a controller sends to the actuators each control step.

    ``rotor_omega_rad_s`` are the eight rotor-speed commands after allocation and clipping
    (used by the ``rotors`` actuator model); ``wrench`` is what those speeds produce in steady
    state (used directly by the ``ideal`` actuator model, and logged).
    """

    rotor_omega_rad_s: np.ndarray  # (8,)
    wrench: WrenchCommand


# Fast constructors (companion/frozen.py: every field, in order, without the frozen
# __init__'s per-field cost) of the types that the plant, the link and the controllers build
# at every step; one per type, for all of them.
build_attitude_sample = builder(AttitudeSample)
build_position_sample = builder(PositionSample)
build_imu_sample = builder(ImuSample)
build_trajectory_point = builder(TrajectoryPoint)
build_wrench = builder(WrenchCommand)
build_actuator_command = builder(ActuatorCommand)
