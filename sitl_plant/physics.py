"""6-DOF rigid-body physics of the SITL plant: a multirotor with rotor lag, drag and disturbances.

Frames and units: world NED (z down, gravity +z), body FRD, SI units, ``q_wxyz`` body→NED.
Equations (``R = R(q)`` body→NED, ``J`` diagonal)::

    ṗ = v
    m v̇ = m g e3 + R (F_rotor + F_drag + F_ext_frd) + F_ext_ned + m a_ext_ned
    q̇ = ½ q ⊗ [0, ω]
    J ω̇ = τ_rotor + τ_ext − ω × Jω + J α_ext

``F_rotor = [0, 0, −f]`` (thrust along −z_FRD). Drag acts per body axis on the air-relative
velocity ``v_rel = Rᵀ (v − wind)``: ``F_drag = −(c_lin ⊙ v_rel + c_quad ⊙ |v_rel| ⊙ v_rel)``
with element-wise ``|·|``. The ``rotors`` actuator model adds a first-order lag per rotor
(``tau_up_s`` when speeding up, ``tau_down_s`` when slowing down) integrated exactly, and
``[f, τ] = M ω²`` from :attr:`Airframe.effectiveness`; rotor inertia (gyroscopic and
reaction-torque effects of spinning up) is neglected. The ``ideal`` model applies the
commanded wrench directly, without limits, as the paper does.

Integration is fixed-step classic RK4 on ``(p, v, q, ω)``, then the quaternion is
renormalised. The optional ground is a plane ``z = ground_z_m`` the vehicle cannot pass: the
position is clamped, downward velocity zeroed, and horizontal velocity and body rates decay
with :data:`GROUND_DAMPING_TAU_S` while in contact (a deliberately simple contact model).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from companion.airframe import Airframe
from companion.geometry import GRAVITY_M_S2, euler_to_quat, quat_to_euler, quat_to_rotation
from companion.params import ConfigError
from companion.types import ActuatorCommand, WrenchCommand

ActuatorModel = Literal["rotors", "ideal"]

# Time constant (s) with which horizontal velocity and body rates decay while on the ground.
GROUND_DAMPING_TAU_S = 0.05


def _zeros3() -> np.ndarray:
    return np.zeros(3)


def _as_vec(x: np.ndarray | list[float], n: int, name: str) -> np.ndarray:
    a = np.array(x, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite, got {a}")
    return a


@dataclass(frozen=True, slots=True)
class RigidBodyState:
    """Ground-truth state of the vehicle.

    ``pos_ned_m`` (3,), ``vel_ned_m_s`` (3,), ``q_wxyz`` (4,) unit quaternion body→NED,
    ``omega_frd_rad_s`` (3,) body rates, ``rotor_omega_rad_s`` (N,) rotor speeds. Arrays are
    float64 and are never modified in place by the plant (treat them as read-only).
    """

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    q_wxyz: np.ndarray
    omega_frd_rad_s: np.ndarray
    rotor_omega_rad_s: np.ndarray

    @classmethod
    def from_euler(
        cls,
        pos_ned_m: np.ndarray | list[float],
        euler_rad: np.ndarray | list[float],
        rotor_omega_rad_s: np.ndarray | list[float],
        vel_ned_m_s: np.ndarray | list[float] | None = None,
        omega_frd_rad_s: np.ndarray | list[float] | None = None,
    ) -> RigidBodyState:
        """Validated state from ``[roll, pitch, yaw]`` (rad); velocity and rates default to 0."""
        rotors = np.array(rotor_omega_rad_s, dtype=float)
        if rotors.ndim != 1 or not np.all(np.isfinite(rotors)):
            raise ValueError(f"rotor_omega_rad_s: expected a finite (N,) array, got {rotors}")
        return cls(
            pos_ned_m=_as_vec(pos_ned_m, 3, "pos_ned_m"),
            vel_ned_m_s=_zeros3() if vel_ned_m_s is None else _as_vec(vel_ned_m_s, 3,
                                                                        "vel_ned_m_s"),
            q_wxyz=euler_to_quat(_as_vec(euler_rad, 3, "euler_rad")),
            omega_frd_rad_s=_zeros3() if omega_frd_rad_s is None else _as_vec(
                omega_frd_rad_s, 3, "omega_frd_rad_s"),
            rotor_omega_rad_s=rotors,
        )

    @classmethod
    def hover(
        cls, airframe: Airframe, pos_ned_m: np.ndarray | list[float], yaw_rad: float = 0.0
    ) -> RigidBodyState:
        """Level, at rest, every rotor at :attr:`Airframe.hover_omega_rad_s`."""
        return cls.from_euler(pos_ned_m, [0.0, 0.0, yaw_rad],
                              np.full(airframe.n_rotors, airframe.hover_omega_rad_s))

    @property
    def euler_rad(self) -> np.ndarray:
        """(3,) Z-Y-X ``[roll, pitch, yaw]`` in rad."""
        return quat_to_euler(self.q_wxyz)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) R body→NED."""
        return quat_to_rotation(self.q_wxyz)


@dataclass(frozen=True, slots=True)
class ExternalInputs:
    """Disturbances held constant over one physics step; every field defaults to zero (3,).

    ``force_ned_n`` world-fixed force; ``accel_ned_m_s2`` specific force added straight to v̇
    (the paper's ``d_p``, reading 1); ``force_frd_n`` body-fixed force (e.g. water-jet
    reaction); ``torque_frd_nm`` body torque; ``ang_accel_frd_rad_s2`` added straight to ω̇ (the
    paper's ``d_η``, reading 1); ``wind_ned_m_s`` air velocity (drag acts on ``v − wind``).
    ``a + b`` composes two sources by summing every field.
    """

    force_ned_n: np.ndarray = field(default_factory=_zeros3)
    accel_ned_m_s2: np.ndarray = field(default_factory=_zeros3)
    force_frd_n: np.ndarray = field(default_factory=_zeros3)
    torque_frd_nm: np.ndarray = field(default_factory=_zeros3)
    ang_accel_frd_rad_s2: np.ndarray = field(default_factory=_zeros3)
    wind_ned_m_s: np.ndarray = field(default_factory=_zeros3)

    @classmethod
    def zero(cls) -> ExternalInputs:
        """No disturbance and still air."""
        return cls()

    def __add__(self, other: ExternalInputs) -> ExternalInputs:
        if not isinstance(other, ExternalInputs):
            return NotImplemented
        return ExternalInputs(
            force_ned_n=self.force_ned_n + other.force_ned_n,
            accel_ned_m_s2=self.accel_ned_m_s2 + other.accel_ned_m_s2,
            force_frd_n=self.force_frd_n + other.force_frd_n,
            torque_frd_nm=self.torque_frd_nm + other.torque_frd_nm,
            ang_accel_frd_rad_s2=self.ang_accel_frd_rad_s2 + other.ang_accel_frd_rad_s2,
            wind_ned_m_s=self.wind_ned_m_s + other.wind_ned_m_s,
        )


_EXT_FIELDS = ("force_ned_n", "accel_ned_m_s2", "force_frd_n", "torque_frd_nm",
               "ang_accel_frd_rad_s2", "wind_ned_m_s")


@dataclass(frozen=True, slots=True)
class PlantOutput:
    """What the plant produces at one instant (for :meth:`Plant.step`: the end of the step).

    ``specific_force_frd_m_s2`` (3,): all non-gravitational forces / m in FRD, disturbances and
    ground reaction included: an ideal accelerometer (hover ≈ ``[0, 0, −g]``).
    ``accel_ned_m_s2`` (3,): v̇, gravity included. ``ang_accel_frd_rad_s2`` (3,): ω̇.
    ``thrust_n``: realised collective thrust; ``torque_frd_nm`` (3,): realised rotor torque (the
    commanded wrench in ``ideal`` mode). ``drag_frd_n`` (3,): aerodynamic drag force in FRD.
    ``on_ground``: touching the ground plane.
    """

    specific_force_frd_m_s2: np.ndarray
    accel_ned_m_s2: np.ndarray
    ang_accel_frd_rad_s2: np.ndarray
    thrust_n: float
    torque_frd_nm: np.ndarray
    drag_frd_n: np.ndarray
    on_ground: bool


class Plant:
    """Deterministic fixed-step rigid-body plant; :meth:`step` is pure.

    ``actuators``: ``"rotors"`` (rotor-speed commands through a first-order lag, clipped to
    ``[omega_min, omega_max]``) or ``"ideal"`` (``cmd.wrench`` applied directly, rotor state
    passed through). ``ground_z_m``: NED z of the ground plane, or ``None`` for no ground.
    """

    __slots__ = ("_airframe", "_actuators", "_ground_z_m", "_n", "_m", "_inv_m", "_j",
                 "_inv_j", "_gyro", "_clin", "_cquad", "_eff", "_wmin", "_wmax", "_tau_up",
                 "_tau_down", "_deriv")

    def __init__(self, airframe: Airframe, actuators: ActuatorModel = "rotors",
                 ground_z_m: float | None = None) -> None:
        if actuators not in ("rotors", "ideal"):
            raise ConfigError(f"Plant: actuators = {actuators!r}: must be 'rotors' or 'ideal'")
        if ground_z_m is not None and (
            isinstance(ground_z_m, bool) or not isinstance(ground_z_m, int | float)
            or not math.isfinite(ground_z_m)
        ):
            raise ConfigError(f"Plant: ground_z_m = {ground_z_m!r}: must be a finite number "
                              "(NED z of the ground, m) or None")
        self._airframe = airframe
        self._actuators = actuators
        self._ground_z_m = None if ground_z_m is None else float(ground_z_m)
        self._n = airframe.n_rotors
        m = float(airframe.mass_kg)
        jx, jy, jz = (float(v) for v in airframe.inertia_kg_m2)
        self._m = m
        self._inv_m = 1.0 / m
        self._j = (jx, jy, jz)
        self._inv_j = (1.0 / jx, 1.0 / jy, 1.0 / jz)
        # (ω × Jω)_x / Jx = (Jz − Jy)/Jx · ωy ωz, and cyclic.
        self._gyro = ((jz - jy) / jx, (jx - jz) / jy, (jy - jx) / jz)
        # Drag coefficients divided by the mass: the derivative works in specific force.
        self._clin = tuple(float(c) / m for c in airframe.drag_linear_n_per_m_s)
        self._cquad = tuple(float(c) / m for c in airframe.drag_quadratic_n_per_m2_s2)
        self._eff = np.array(airframe.effectiveness, dtype=float)  # (4, N)
        self._wmin = float(airframe.omega_min_rad_s)
        self._wmax = float(airframe.omega_max_rad_s)
        self._tau_up = float(airframe.tau_up_s)
        self._tau_down = float(airframe.tau_down_s)
        self._deriv = _make_derivative(self._clin, self._cquad, self._gyro)

    @property
    def airframe(self) -> Airframe:
        return self._airframe

    @property
    def actuators(self) -> ActuatorModel:
        return self._actuators

    @property
    def ground_z_m(self) -> float | None:
        return self._ground_z_m

    def hover_command(self) -> ActuatorCommand:
        """Every rotor at hover speed; wrench ``[m g, 0, 0, 0]``."""
        af = self._airframe
        return ActuatorCommand(
            rotor_omega_rad_s=np.full(self._n, af.hover_omega_rad_s),
            wrench=WrenchCommand(thrust_n=self._m * GRAVITY_M_S2, torque_frd_nm=np.zeros(3)),
        )

    # ----------------------------------------------------------------------------------------
    def step(self, state: RigidBodyState, cmd: ActuatorCommand, ext: ExternalInputs,
             dt_s: float) -> tuple[RigidBodyState, PlantOutput]:
        """Advance ``state`` by ``dt_s`` (s) with ``cmd`` and ``ext`` held; inputs are untouched.

        Returns the state at ``t + dt_s`` and the :class:`PlantOutput` at that instant.
        Raises ValueError if ``dt_s`` is not positive and finite, or ``cmd``/``ext`` contain
        NaN/Inf (nothing non-finite ever reaches the state).
        """
        if not 0.0 < dt_s < math.inf:
            raise ValueError(f"Plant.step: dt_s must be > 0 and finite, got {dt_s!r}")
        h = float(dt_s)
        c, a_ext = self._ext_constants(ext)
        wrench = self._check_cmd(cmd)
        y0 = self._state_list(state)

        if self._actuators == "rotors":
            # Exact rotor speed at the RK4 stage times 0, h/2, h for the held command.
            w0 = state.rotor_omega_rad_s
            wc = np.minimum(np.maximum(cmd.rotor_omega_rad_s, self._wmin), self._wmax)
            e_up = math.exp(-0.5 * h / self._tau_up)
            e_dn = math.exp(-0.5 * h / self._tau_down)
            a_half = np.where(wc > w0, e_up, e_dn)
            d = w0 - wc
            w_half = wc + d * a_half
            w_end = wc + d * (a_half * a_half)
            sq = np.array((w0, w_half, w_end))
            sq *= sq
            (f0, f1, f2), (tx0, tx1, tx2), (ty0, ty1, ty2), (tz0, tz1, tz2) = (
                self._eff @ sq.T).tolist()
            u0 = self._stage(f0, tx0, ty0, tz0, a_ext)
            u1 = self._stage(f1, tx1, ty1, tz1, a_ext)
            u2 = self._stage(f2, tx2, ty2, tz2, a_ext)
            rotor_end = w_end
            thrust_end, torque_end = f2, (tx2, ty2, tz2)
        else:
            thrust_end, torque_end = wrench
            u0 = u1 = u2 = self._stage(thrust_end, *torque_end, a_ext)
            rotor_end = state.rotor_omega_rad_s

        # Hand-written classic RK4 on (p, v, q, ω): numpy overhead dominates on 13 scalars.
        f = self._deriv
        hh = 0.5 * h
        k1 = f(y0, u0, c)
        y = [a + hh * b for a, b in zip(y0, k1, strict=True)]
        k2 = f(y, u1, c)
        y = [a + hh * b for a, b in zip(y0, k2, strict=True)]
        k3 = f(y, u1, c)
        y = [a + h * b for a, b in zip(y0, k3, strict=True)]
        k4 = f(y, u2, c)
        h6 = h / 6.0
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = (
            a + h6 * (b1 + 2.0 * (b2 + b3) + b4)
            for a, b1, b2, b3, b4 in zip(y0, k1, k2, k3, k4, strict=True)
        )
        if not math.isfinite(px + py + pz + vx + vy + vz + qw + qx + qy + qz + wx + wy + wz):
            raise ValueError(f"Plant.step: the state became non-finite (dt_s = {h} s too large "
                             "for the dynamics?)")
        inv_norm = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw *= inv_norm
        qx *= inv_norm
        qy *= inv_norm
        qz *= inv_norm

        on_ground = False
        gz = self._ground_z_m
        if gz is not None and pz >= gz:
            on_ground = True
            pz = gz
            if vz > 0.0:
                vz = 0.0
            damp = math.exp(-h / GROUND_DAMPING_TAU_S)
            vx *= damp
            vy *= damp
            wx *= damp
            wy *= damp
            wz *= damp

        y_end = [px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz]
        new_state = RigidBodyState(
            pos_ned_m=np.array((px, py, pz)),
            vel_ned_m_s=np.array((vx, vy, vz)),
            q_wxyz=np.array((qw, qx, qy, qz)),
            omega_frd_rad_s=np.array((wx, wy, wz)),
            rotor_omega_rad_s=rotor_end,
        )
        out = self._output(y_end, self._stage(thrust_end, *torque_end, a_ext), c,
                           thrust_end, torque_end, on_ground)
        return new_state, out

    def evaluate(self, state: RigidBodyState, cmd: ActuatorCommand,
                 ext: ExternalInputs) -> PlantOutput:
        """The :class:`PlantOutput` at ``state`` itself (no time advance).

        In ``rotors`` mode the wrench comes from ``state.rotor_omega_rad_s`` (the command only
        affects the future); in ``ideal`` mode from ``cmd.wrench``. Same validation as
        :meth:`step`. ``on_ground`` means ``z ≥ ground_z_m``.
        """
        c, a_ext = self._ext_constants(ext)
        wrench = self._check_cmd(cmd)
        y = self._state_list(state)
        if self._actuators == "rotors":
            w = state.rotor_omega_rad_s
            thrust, tx, ty, tz = (self._eff @ (w * w)).tolist()
            torque = (tx, ty, tz)
        else:
            thrust, torque = wrench
        gz = self._ground_z_m
        on_ground = gz is not None and y[2] >= gz
        return self._output(y, self._stage(thrust, *torque, a_ext), c, thrust, torque,
                            on_ground)

    # ----------------------------------------------------------------------------------------
    def _stage(self, thrust_n: float, tx: float, ty: float, tz: float,
               a_ext: tuple[float, float, float]) -> tuple[float, float, float, float]:
        """Stage input for the derivative: (f/m, ω̇ from rotor torque + external terms)."""
        ix, iy, iz = self._inv_j
        return (thrust_n * self._inv_m, tx * ix + a_ext[0], ty * iy + a_ext[1],
                tz * iz + a_ext[2])

    def _ext_constants(self, ext: ExternalInputs) -> tuple[tuple[float, ...],
                                                           tuple[float, float, float]]:
        """Validate ``ext``; return the derivative's per-step constants and the external ω̇."""
        fnx, fny, fnz = ext.force_ned_n.tolist()
        anx, any_, anz = ext.accel_ned_m_s2.tolist()
        fbx, fby, fbz = ext.force_frd_n.tolist()
        tbx, tby, tbz = ext.torque_frd_nm.tolist()
        abx, aby, abz = ext.ang_accel_frd_rad_s2.tolist()
        wnx, wny, wnz = ext.wind_ned_m_s.tolist()
        total = (fnx + fny + fnz + anx + any_ + anz + fbx + fby + fbz + tbx + tby + tbz
                 + abx + aby + abz + wnx + wny + wnz)
        if not math.isfinite(total):  # a NaN/Inf anywhere makes the sum non-finite
            bad = [n for n in _EXT_FIELDS if not np.all(np.isfinite(getattr(ext, n)))]
            raise ValueError(f"Plant: non-finite external input(s) {bad}: "
                             + ", ".join(f"{n}={getattr(ext, n)}" for n in bad))
        im = self._inv_m
        ix, iy, iz = self._inv_j
        c = (wnx, wny, wnz,
             fbx * im, fby * im, fbz * im,
             fnx * im + anx, fny * im + any_, GRAVITY_M_S2 + fnz * im + anz)
        return c, (tbx * ix + abx, tby * iy + aby, tbz * iz + abz)

    def _check_cmd(self, cmd: ActuatorCommand) -> tuple[float, tuple[float, float, float]]:
        """Validate ``cmd`` (both fields, whatever the mode); return the wrench as floats."""
        thrust = float(cmd.wrench.thrust_n)
        tx, ty, tz = cmd.wrench.torque_frd_nm.tolist()
        if not math.isfinite(thrust + tx + ty + tz):
            raise ValueError(f"Plant: non-finite cmd.wrench: thrust_n={cmd.wrench.thrust_n}, "
                             f"torque_frd_nm={cmd.wrench.torque_frd_nm}")
        w = cmd.rotor_omega_rad_s.tolist()
        if not math.isfinite(sum(w)):
            raise ValueError(f"Plant: non-finite cmd.rotor_omega_rad_s: {cmd.rotor_omega_rad_s}")
        if self._actuators == "rotors" and len(w) != self._n:
            raise ValueError(f"Plant: cmd.rotor_omega_rad_s has {len(w)} entries, the "
                             f"airframe {self._airframe.name!r} has {self._n} rotors")
        return thrust, (tx, ty, tz)

    def _state_list(self, state: RigidBodyState) -> list[float]:
        y = (state.pos_ned_m.tolist() + state.vel_ned_m_s.tolist() + state.q_wxyz.tolist()
             + state.omega_frd_rad_s.tolist())
        if len(y) != 13:
            raise ValueError("Plant: state arrays must have shapes (3,), (3,), (4,), (3,)")
        if self._actuators == "rotors" and state.rotor_omega_rad_s.shape != (self._n,):
            raise ValueError(f"Plant: state.rotor_omega_rad_s must have shape ({self._n},), "
                             f"got {state.rotor_omega_rad_s.shape}")
        return y

    def _output(self, y: list[float], u: tuple[float, float, float, float],
                c: tuple[float, ...], thrust_n: float, torque: tuple[float, float, float],
                on_ground: bool) -> PlantOutput:
        _, _, _, vx, vy, vz, qw, qx, qy, qz, _, _, _ = y
        _, _, _, ax, ay, az, _, _, _, _, dwx, dwy, dwz = self._deriv(y, u, c)
        if on_ground and az > 0.0:
            az = 0.0  # the ground pushes back: its reaction is a non-gravitational force
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(qw, qx, qy, qz)
        # Specific force = (v̇ − g e3) in FRD.
        sx, sy, sz = ax, ay, az - GRAVITY_M_S2
        ux, uy, uz = vx - c[0], vy - c[1], vz - c[2]
        bx = r00 * ux + r10 * uy + r20 * uz
        by = r01 * ux + r11 * uy + r21 * uz
        bz = r02 * ux + r12 * uy + r22 * uz
        m = self._m
        cl, cq = self._clin, self._cquad
        return PlantOutput(
            specific_force_frd_m_s2=np.array((
                r00 * sx + r10 * sy + r20 * sz,
                r01 * sx + r11 * sy + r21 * sz,
                r02 * sx + r12 * sy + r22 * sz,
            )),
            accel_ned_m_s2=np.array((ax, ay, az)),
            ang_accel_frd_rad_s2=np.array((dwx, dwy, dwz)),
            thrust_n=thrust_n,
            torque_frd_nm=np.array(torque),
            drag_frd_n=np.array((
                -m * (cl[0] + cq[0] * abs(bx)) * bx,
                -m * (cl[1] + cq[1] * abs(by)) * by,
                -m * (cl[2] + cq[2] * abs(bz)) * bz,
            )),
            on_ground=on_ground,
        )


def _rotation(qw: float, qx: float, qy: float,
              qz: float) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Row-major entries of R(q) body→NED (q assumed unit)."""
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    wx, wy, wz = qw * qx, qw * qy, qw * qz
    return (1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy),
            2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx),
            2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy))


def _make_derivative(clin: tuple[float, ...], cquad: tuple[float, ...],
                     gyro: tuple[float, float, float]) -> Callable[..., tuple[float, ...]]:
    """Build ``ẏ = f(y, u, c)`` for y = (p, v, q, ω) (13 floats), with the plant constants bound.

    ``u = (f/m, αx, αy, αz)``: thrust per mass and ω̇ from rotor + external torques.
    ``c = (wind_ned (3), body specific force (3), NED acceleration incl. gravity (3))``.
    """
    clx, cly, clz = clin
    cqx, cqy, cqz = cquad
    gx_, gy_, gz_ = gyro

    def deriv(y: list[float], u: tuple[float, float, float, float],
              c: tuple[float, ...]) -> tuple[float, ...]:
        _, _, _, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = y
        thr, alx, aly, alz = u
        windx, windy, windz, fbx, fby, fbz, anx, any_, anz = c
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        sw_x, sw_y, sw_z = qw * qx, qw * qy, qw * qz
        r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - sw_z), 2.0 * (xz + sw_y)
        r10, r11, r12 = 2.0 * (xy + sw_z), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - sw_x)
        r20, r21, r22 = 2.0 * (xz - sw_y), 2.0 * (yz + sw_x), 1.0 - 2.0 * (xx + yy)
        # Air-relative velocity in FRD, then specific force in FRD (rotor + drag + ext).
        ux, uy, uz = vx - windx, vy - windy, vz - windz
        bx = r00 * ux + r10 * uy + r20 * uz
        by = r01 * ux + r11 * uy + r21 * uz
        bz = r02 * ux + r12 * uy + r22 * uz
        sx = fbx - (clx + cqx * abs(bx)) * bx
        sy = fby - (cly + cqy * abs(by)) * by
        sz = fbz - thr - (clz + cqz * abs(bz)) * bz
        return (
            vx, vy, vz,
            r00 * sx + r01 * sy + r02 * sz + anx,
            r10 * sx + r11 * sy + r12 * sz + any_,
            r20 * sx + r21 * sy + r22 * sz + anz,
            0.5 * (-qx * wx - qy * wy - qz * wz),
            0.5 * (qw * wx + qy * wz - qz * wy),
            0.5 * (qw * wy - qx * wz + qz * wx),
            0.5 * (qw * wz + qx * wy - qy * wx),
            alx - gx_ * wy * wz,
            aly - gy_ * wz * wx,
            alz - gz_ * wx * wy,
        )

    return deriv
