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
renormalised.

Ground contact (optional plane ``z = ground_z_m``): a vehicle standing on its landing gear.
A step that starts on the plane (``z ≥ ground_z_m``, not moving up) is a *contact* step if the
non-contact vertical force (gravity + thrust + drag + external, NED, thrust averaged over the
step with the RK4 weights) presses it down, i.e. the normal force ``N ≥ 0``; otherwise the
vehicle lifts off and the step is free flight. In a contact step:

* z is held at the plane, v_z = 0; roll and pitch are held level and the roll/pitch rates are
  zero — the gear reacts any roll/pitch torque (simplification: the vehicle never tips over);
* horizontally, Coulomb friction with :data:`GROUND_FRICTION_MU` for both static and kinetic
  friction: at rest the vehicle stays put unless the horizontal force exceeds ``μ N``, then it
  slides against ``μ N``; a sliding vehicle stops when friction would reverse its velocity;
* yaw has the same friction law with the torque bound ``μ N r`` (``r`` =
  :data:`GEAR_RADIUS_M`);
* the motion within the step is integrated exactly for the step's constant forces.

A free-flight step that ends at or below the plane is a *touch-down*: z is clamped, v_z and the
roll/pitch rates are zeroed, the attitude levelled (yaw kept), and the contact impulse also
takes up to ``μ Δv_z`` of horizontal speed (and the matching yaw rate). For contact and
touch-down steps :class:`PlantOutput` reports the *mean* acceleration over the step,
``(v_end − v_start)/dt``, and the specific force from it: the accelerometer sees the contact
impulse (a landing at 1 m/s with dt = 1 ms reads a ~1000 m/s² spike) and, resting, reads
exactly ``[0, 0, −g]`` whatever the rotor speeds below lift-off. Free-flight steps cost the
same as without a ground.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from companion.airframe import Airframe
from companion.geometry import GRAVITY_M_S2, euler_to_quat, quat_to_euler, quat_to_rotation
from companion.params import ConfigError
from companion.types import ActuatorCommand, WrenchCommand

ActuatorModel = Literal["rotors", "ideal"]

# Coulomb friction coefficient of the landing gear on the ground, static = kinetic (rubber
# feet on concrete/roof membrane are ~0.5-0.8; the lower end keeps sliding possible).
GROUND_FRICTION_MU = 0.5
# Lever arm (m) of the gear's friction about the yaw axis: yaw friction torque ≤ μ N r.
GEAR_RADIUS_M = 0.3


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

    def values(self) -> tuple[float, ...]:
        """The 18 components as Python floats, fields in declaration order (for
        :meth:`Plant.check_external`)."""
        return (*self.force_ned_n.tolist(), *self.accel_ned_m_s2.tolist(),
                *self.force_frd_n.tolist(), *self.torque_frd_nm.tolist(),
                *self.ang_accel_frd_rad_s2.tolist(), *self.wind_ned_m_s.tolist())

    @classmethod
    def from_values(cls, v: tuple[float, ...]) -> ExternalInputs:
        """Inverse of :meth:`values` (fresh arrays)."""
        return cls(np.array(v[0:3]), np.array(v[3:6]), np.array(v[6:9]), np.array(v[9:12]),
                   np.array(v[12:15]), np.array(v[15:18]))


_EXT_FIELDS = ("force_ned_n", "accel_ned_m_s2", "force_frd_n", "torque_frd_nm",
               "ang_accel_frd_rad_s2", "wind_ned_m_s")
ZERO_EXTERNAL_VALUES = (0.0,) * 18  # ExternalInputs.zero().values()
# A PlantOutput's (thrust_n, torque_frd_nm, specific_force_frd_m_s2, ang_accel_frd_rad_s2)
# as floats: what the per-step logs read (Plant.log_values_of)
OutputValues = tuple[float, tuple[float, float, float], tuple[float, float, float],
                     tuple[float, float, float]]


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
                 "_tau_down", "_deriv", "_yaw_arm", "_eff_cols", "_lag", "_jit",
                 "_steps_kernel", "_forces_of")

    def __init__(self, airframe: Airframe, actuators: ActuatorModel = "rotors",
                 ground_z_m: float | None = None, *, jit: bool = True) -> None:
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
        # Per rotor (∂f, ∂τx, ∂τy, ∂τz)/∂ω², for the scalar loop of _rotor_stages.
        self._eff_cols = tuple(tuple(col) for col in self._eff.T.tolist())
        self._lag = (math.nan, 0.0, 0.0, 0.0, 0.0)  # (h, lag factors) of the last step size
        self._wmin = float(airframe.omega_min_rad_s)
        self._wmax = float(airframe.omega_max_rad_s)
        self._tau_up = float(airframe.tau_up_s)
        self._tau_down = float(airframe.tau_down_s)
        self._deriv = _make_derivative(self._clin, self._cquad, self._gyro)
        # Yaw-rate change per unit of normal specific force through the gear's friction arm.
        self._yaw_arm = m * GEAR_RADIUS_M / jz
        # rotors mode: free flight through the compiled kernel (sitl_plant/physics_jit.py);
        # jit=False keeps the Python path (the reference the kernel is tested against)
        self._jit: tuple | None = None
        if jit and actuators == "rotors":
            self._jit = self._jit_setup()
        # the last specific_force_of: (its pending, the forces), for output_of of the same step
        self._forces_of: tuple = (None, None)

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
        new_state, pending = self.step_deferred(state, cmd, ext, dt_s)
        return new_state, self.output_of(pending)

    def output_of(self, pending: tuple) -> PlantOutput:
        """The :class:`PlantOutput` of a :meth:`step_deferred` step (pure; same result as
        :meth:`step`'s)."""
        if pending[0]:
            return self._finish_output(*pending[1])
        return self._output(*pending[1], forces=self._cached_forces(pending))

    def _cached_forces(self, pending: tuple) -> tuple[float, ...] | None:
        """The :meth:`_free_forces` that :meth:`specific_force_of` computed for ``pending``
        (the IMU sampled after that step), else None."""
        last = self._forces_of
        return last[1] if last[0] is pending else None

    def step_deferred(self, state: RigidBodyState, cmd: ActuatorCommand, ext: ExternalInputs,
                      dt_s: float) -> tuple[RigidBodyState, tuple]:
        """:meth:`step` without building the output: returns the new state and an opaque
        ``pending`` tuple for :meth:`output_of`. For callers that need the output only at
        some steps (sensors sample at a fraction of the physics rate): it saves ~3 µs."""
        y0, w0 = self.flatten(state)
        y, w, pending = self.flat_step(y0, w0, self.check_command(cmd),
                                       self._ext_constants(ext), dt_s)
        rotors = state.rotor_omega_rad_s if w is w0 else np.array(w)
        return RigidBodyState(
            pos_ned_m=np.array(y[0:3]), vel_ned_m_s=np.array(y[3:6]),
            q_wxyz=np.array(y[6:10]), omega_frd_rad_s=np.array(y[10:13]),
            rotor_omega_rad_s=rotors), pending

    # ---- the flat-state API: what `Simulation` uses to skip building objects per step ------
    def flatten(self, state: RigidBodyState) -> tuple[list[float], list[float]]:
        """Validated ``(y, w)``: ``y`` = p, v, q, ω (13 floats), ``w`` the rotor speeds."""
        return self._state_list(state), state.rotor_omega_rad_s.tolist()

    def unflatten(self, y: list[float], w: list[float]) -> RigidBodyState:
        """The :class:`RigidBodyState` of a flat ``(y, w)`` (fresh arrays)."""
        return RigidBodyState(
            pos_ned_m=np.array(y[0:3]), vel_ned_m_s=np.array(y[3:6]),
            q_wxyz=np.array(y[6:10]), omega_frd_rad_s=np.array(y[10:13]),
            rotor_omega_rad_s=np.array(w))

    def check_command(self, cmd: ActuatorCommand) -> tuple:
        """Validate ``cmd`` (raises ValueError as :meth:`step`); the opaque checked command
        for :meth:`flat_step` (valid while ``cmd``'s arrays are not modified)."""
        return self._check_cmd(cmd)

    def check_external(self, values: tuple[float, ...]) -> tuple:
        """Validate external inputs given as :meth:`ExternalInputs.values` (raises ValueError
        as :meth:`step`); the opaque checked inputs for :meth:`flat_step`."""
        if len(values) != 18:
            raise ValueError(f"Plant: external input values: expected 18, got {len(values)}")
        return self._ext_constants_of(values)

    def flat_step(self, y0: list[float], w0: list[float], checked_cmd: tuple,
                  checked_ext: tuple, dt_s: float) -> tuple[list[float], list[float], tuple]:
        """:meth:`step_deferred` on a flat state from :meth:`flatten` or a previous
        ``flat_step``, with the command and external inputs from :meth:`check_command` and
        :meth:`check_external` (inputs untouched). Returns ``(y, w, pending)``; ``w is w0`` in
        ``ideal`` mode."""
        jit = self._jit
        if jit is not None and 0.0 < dt_s < math.inf:
            kern, par, eff, out, n = jit
            c, aext = checked_ext
            wcs = checked_cmd[1]
            kern(np.array(y0 + w0 + wcs + list(c) + list(aext)), eff, par, float(dt_s), out)
            if out[0] == 0.0:  # free flight (else contact, or non-finite: the Python path)
                return self._kernel_result(out, n, checked_ext)
        return self._flat_step_py(y0, w0, checked_cmd, checked_ext, dt_s)

    def _kernel_result(self, out: np.ndarray, n: int, checked_ext: tuple
                       ) -> tuple[list[float], list[float], tuple]:
        """``(y, w, pending)`` of a free-flight kernel step from its ``out`` vector, made under
        ``checked_ext``."""
        o = out.tolist()
        c, (aex, aey, aez) = checked_ext
        im = self._inv_m
        ix, iy, iz = self._inv_j
        k = 14 + n
        f2, tx2, ty2, tz2 = o[k + 8:k + 12]
        u2 = (f2 * im, tx2 * ix + aex, ty2 * iy + aey, tz2 * iz + aez)
        vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = o[4:14]
        return (o[1:14], o[14:k],
                (False, (vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, u2, c, f2,
                         (tx2, ty2, tz2), False)))

    def flat_steps(self, y0: list[float], w0: list[float], checked_cmd: tuple,
                   checked_exts: Sequence[tuple], dt_s: float
                   ) -> tuple[list[float], list[float], tuple | None, int]:
        """Up to ``len(checked_exts)`` :meth:`flat_step` calls in one call of the compiled
        kernel (step ``j`` under ``checked_exts[j]``, the command held): for callers that read
        nothing between the steps. Returns ``(y, w, pending, done)``: the state after the
        ``done`` steps made, and the last one's ``pending`` — ``done`` < the count (``pending``
        None) at the first step that is not free flight, which the caller then makes with
        :meth:`flat_step`. The same arithmetic as ``done`` calls of :meth:`flat_step`. Without
        the kernel (``jit=False``, ideal actuators) it makes none (``done`` 0)."""
        jit = self._jit
        m = len(checked_exts)
        if jit is None or m == 0 or not 0.0 < dt_s < math.inf:
            return y0, w0, None, 0
        kern, par, eff, out, n = jit
        c, aext = checked_exts[0]
        inp = np.array(y0 + w0 + checked_cmd[1] + list(c) + list(aext))
        exts = np.array([(*c, *a) for c, a in checked_exts])
        done = self._steps_kernel(inp, exts, eff, par, float(dt_s), out)
        if done < m:
            y = inp.tolist()
            return y[0:13], y[13:13 + n], None, done
        return (*self._kernel_result(out, n, checked_exts[-1]), m)

    def _jit_setup(self) -> tuple:
        from sitl_plant import physics_jit as pj  # noqa: PLC0415 - numba only when stepped

        par = np.empty(pj.N_PAR)
        par[pj.P_INV_M] = self._inv_m
        par[pj.P_IX:pj.P_IZ + 1] = self._inv_j
        par[pj.P_CLX:pj.P_CLZ + 1] = self._clin
        par[pj.P_CQX:pj.P_CQZ + 1] = self._cquad
        par[pj.P_GX:pj.P_GZ + 1] = self._gyro
        par[pj.P_WMIN], par[pj.P_WMAX] = self._wmin, self._wmax
        par[pj.P_TAU_UP], par[pj.P_TAU_DN] = self._tau_up, self._tau_down
        par[pj.P_GROUND_Z] = math.nan if self._ground_z_m is None else self._ground_z_m
        eff = np.ascontiguousarray(self._eff.T)  # (n, 4)
        out = np.empty(1 + 13 + self._n + 12)
        kern = pj.kernel()
        # Compile (or load from the disk cache) now, not in the first step: a lockstep peer
        # or a real-time loop must not wait seconds for it.
        rest = np.zeros(13 + 2 * self._n + 12)
        rest[6] = 1.0  # q_w (state p, v, q, ω): a valid state at rest
        kern(rest, eff, par, 1e-3, out)
        self._steps_kernel = pj.steps_kernel()
        self._steps_kernel(rest.copy(), np.zeros((1, 12)), eff, par, 1e-3, out)
        return kern, par, eff, out, self._n

    def _flat_step_py(self, y0: list[float], w0: list[float], checked_cmd: tuple,
                      checked_ext: tuple, dt_s: float) -> tuple[list[float], list[float],
                                                                tuple]:
        """:meth:`flat_step` in Python (contact steps, non-finite results, ``jit=False``)."""
        # Scalar Python floats throughout: numpy's per-call overhead dominates on 3-vectors.
        if not 0.0 < dt_s < math.inf:
            raise ValueError(f"Plant.step: dt_s must be > 0 and finite, got {dt_s!r}")
        h = float(dt_s)
        c, (aex, aey, aez) = checked_ext
        wrench, wcs = checked_cmd
        im = self._inv_m
        ix, iy, iz = self._inv_j

        if self._actuators == "rotors":
            # Exact rotor speed at the RK4 stage times 0, h/2, h for the held command.
            (f0, tx0, ty0, tz0), (f1, tx1, ty1, tz1), (f2, tx2, ty2, tz2), rotor_end = (
                self._rotor_stages(w0, wcs, h))
        else:
            f0, (tx0, ty0, tz0) = wrench
            f1, tx1, ty1, tz1 = f2, tx2, ty2, tz2 = f0, tx0, ty0, tz0
            rotor_end = w0
        thrust_end, torque_end = f2, (tx2, ty2, tz2)
        # Stage inputs: thrust per mass and ω̇ from rotor + external torques.
        u0 = (f0 * im, tx0 * ix + aex, ty0 * iy + aey, tz0 * iz + aez)
        u1 = (f1 * im, tx1 * ix + aex, ty1 * iy + aey, tz1 * iz + aez)
        u2 = (f2 * im, tx2 * ix + aex, ty2 * iy + aey, tz2 * iz + aez)

        gz = self._ground_z_m
        if gz is not None and y0[2] >= gz and y0[5] >= 0.0:
            # On the ground at the start: thrust and yaw acceleration with the RK4 weights.
            thr = (u0[0] + 4.0 * u1[0] + u2[0]) / 6.0
            alz = (u0[3] + 4.0 * u1[3] + u2[3]) / 6.0
            res = self._contact_step(y0, thr, alz, c, h, gz)
            if res is not None:
                y_end, out = res
                return y_end, rotor_end, (True, (out, c, thrust_end, torque_end))
            # else the normal force would be negative: lift-off, free flight.

        # Classic RK4 on (p, v, q, ω), written out on scalars; ṗ = v needs no evaluation.
        d = self._deriv
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = y0
        hh = 0.5 * h
        a1x, a1y, a1z, e1w, e1x, e1y, e1z, b1x, b1y, b1z = d(
            vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, u0, c)
        v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
        a2x, a2y, a2z, e2w, e2x, e2y, e2z, b2x, b2y, b2z = d(
            v2x, v2y, v2z, qw + hh * e1w, qx + hh * e1x, qy + hh * e1y, qz + hh * e1z,
            wx + hh * b1x, wy + hh * b1y, wz + hh * b1z, u1, c)
        v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
        a3x, a3y, a3z, e3w, e3x, e3y, e3z, b3x, b3y, b3z = d(
            v3x, v3y, v3z, qw + hh * e2w, qx + hh * e2x, qy + hh * e2y, qz + hh * e2z,
            wx + hh * b2x, wy + hh * b2y, wz + hh * b2z, u1, c)
        v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
        a4x, a4y, a4z, e4w, e4x, e4y, e4z, b4x, b4y, b4z = d(
            v4x, v4y, v4z, qw + h * e3w, qx + h * e3x, qy + h * e3y, qz + h * e3z,
            wx + h * b3x, wy + h * b3y, wz + h * b3z, u2, c)
        h6 = h / 6.0
        px += h6 * (vx + 2.0 * (v2x + v3x) + v4x)
        py += h6 * (vy + 2.0 * (v2y + v3y) + v4y)
        pz += h6 * (vz + 2.0 * (v2z + v3z) + v4z)
        vx += h6 * (a1x + 2.0 * (a2x + a3x) + a4x)
        vy += h6 * (a1y + 2.0 * (a2y + a3y) + a4y)
        vz += h6 * (a1z + 2.0 * (a2z + a3z) + a4z)
        qw += h6 * (e1w + 2.0 * (e2w + e3w) + e4w)
        qx += h6 * (e1x + 2.0 * (e2x + e3x) + e4x)
        qy += h6 * (e1y + 2.0 * (e2y + e3y) + e4y)
        qz += h6 * (e1z + 2.0 * (e2z + e3z) + e4z)
        wx += h6 * (b1x + 2.0 * (b2x + b3x) + b4x)
        wy += h6 * (b1y + 2.0 * (b2y + b3y) + b4y)
        wz += h6 * (b1z + 2.0 * (b2z + b3z) + b4z)
        if not math.isfinite(px + py + pz + vx + vy + vz + qw + qx + qy + qz + wx + wy + wz):
            raise ValueError(f"Plant.step: the state became non-finite (dt_s = {h} s too large "
                             "for the dynamics?)")
        inv_norm = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw *= inv_norm
        qx *= inv_norm
        qy *= inv_norm
        qz *= inv_norm

        if gz is not None and pz >= gz:
            y_end, out = self._touch_down(
                y0, [px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz], h, gz)
            return y_end, rotor_end, (True, (out, c, thrust_end, torque_end))
        return ([px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz], rotor_end,
                (False, (vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, u2, c, thrust_end, torque_end,
                         False)))

    def _rotor_stages(self, w0s: list[float], wcs: list[float], h: float) -> tuple:
        """``(f, τx, τy, τz)`` at t = 0, h/2, h for the first-order lag of each rotor toward
        its clipped command (exact), and the rotor speeds at h as a list."""
        lag = self._lag
        if lag[0] != h:
            e_up = math.exp(-0.5 * h / self._tau_up)
            e_dn = math.exp(-0.5 * h / self._tau_down)
            lag = self._lag = (h, e_up, e_up * e_up, e_dn, e_dn * e_dn)
        _, e_up, e_up2, e_dn, e_dn2 = lag
        wmin, wmax = self._wmin, self._wmax
        f0 = f1 = f2 = x0 = x1 = x2 = y0 = y1 = y2 = z0 = z1 = z2 = 0.0
        w_end: list[float] = []
        for w, c, (kf, kx, ky, kz) in zip(w0s, wcs, self._eff_cols, strict=True):
            c = wmin if c < wmin else (wmax if c > wmax else c)
            d = w - c
            if c > w:
                wh, we = c + d * e_up, c + d * e_up2
            else:
                wh, we = c + d * e_dn, c + d * e_dn2
            w_end.append(we)
            s0, s1, s2 = w * w, wh * wh, we * we
            f0 += kf * s0
            f1 += kf * s1
            f2 += kf * s2
            x0 += kx * s0
            x1 += kx * s1
            x2 += kx * s2
            y0 += ky * s0
            y1 += ky * s1
            y2 += ky * s2
            z0 += kz * s0
            z1 += kz * s1
            z2 += kz * s2
        return (f0, x0, y0, z0), (f1, x1, y1, z1), (f2, x2, y2, z2), w_end

    def evaluate(self, state: RigidBodyState, cmd: ActuatorCommand,
                 ext: ExternalInputs) -> PlantOutput:
        """The :class:`PlantOutput` at ``state`` itself (no time advance).

        In ``rotors`` mode the wrench comes from ``state.rotor_omega_rad_s`` (the command only
        affects the future); in ``ideal`` mode from ``cmd.wrench``. Same validation as
        :meth:`step`. ``on_ground`` means ``z ≥ ground_z_m``; standing there (not moving up,
        N ≥ 0) the output holds the instantaneous contact and friction forces (a touch-down
        impulse exists only over a step: see :meth:`step`).
        """
        c, a_ext = self._ext_constants(ext)
        wrench, _ = self._check_cmd(cmd)
        y = self._state_list(state)
        if self._actuators == "rotors":
            w = state.rotor_omega_rad_s
            thrust, tx, ty, tz = (self._eff @ (w * w)).tolist()
            torque = (tx, ty, tz)
        else:
            thrust, torque = wrench
        u = self._stage(thrust, *torque, a_ext)
        gz = self._ground_z_m
        on_ground = gz is not None and y[2] >= gz
        if on_ground and y[5] >= 0.0:
            out = self._contact_accel(y, u[0], u[3], c)
            if out is not None:
                return self._finish_output(out, c, thrust, torque)
        return self._output(*y[3:], u, c, thrust, torque, on_ground)

    # ----------------------------------------------------------------------------------------
    def _ground_accel(self, vx: float, vy: float, qw: float, qz: float, thr: float,
                      c: tuple[float, ...]) -> tuple[float, float, float]:
        """Non-contact specific forces on a level vehicle on the ground (v_z = 0, yaw from
        ``(qw, qz)``): ``(n, a_x, a_y)`` with ``n`` the NED-down component incl. gravity (the
        normal force per mass the ground must supply; < 0 lifts off) and ``a_x, a_y`` the
        horizontal NED accelerations without friction (m/s²)."""
        windx, windy, windz, fbx, fby, fbz, anx, any_, anz = c
        clx, cly, clz = self._clin
        cqx, cqy, cqz = self._cquad
        r00 = 1.0 - 2.0 * qz * qz
        r10 = 2.0 * qw * qz  # R = [[r00, −r10, 0], [r10, r00, 0], [0, 0, 1]]
        ux, uy = vx - windx, vy - windy
        bx = r00 * ux + r10 * uy
        by = r00 * uy - r10 * ux
        bz = -windz
        sx = fbx - (clx + cqx * abs(bx)) * bx
        sy = fby - (cly + cqy * abs(by)) * by
        sz = fbz - thr - (clz + cqz * abs(bz)) * bz
        return sz + anz, r00 * sx - r10 * sy + anx, r10 * sx + r00 * sy + any_

    def _contact_step(self, y0: list[float], thr: float, alz: float, c: tuple[float, ...],
                      h: float, gz: float) -> tuple | None:
        """One step standing on the ground, or None if the vehicle lifts off (N < 0)."""
        px, py, _, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = y0
        if qx != 0.0 or qy != 0.0:  # arrived tilted: the gear levels it, yaw kept
            qw, qz = _level(qw, qx, qy, qz)
            qx = qy = 0.0
            moved = True
        else:
            moved = False
        n, ahx, ahy = self._ground_accel(vx, vy, qw, qz, thr, c)
        if n < 0.0:
            return None
        fr = GROUND_FRICTION_MU * n
        vx1, vy1, dx, dy = _coulomb(vx, vy, ahx, ahy, fr, h)
        wz1, _, dyaw, _ = _coulomb(wz, 0.0, alz, 0.0, fr * self._yaw_arm, h)
        if moved or dyaw != 0.0:
            yaw = 2.0 * math.atan2(qz, qw) + dyaw
            qw, qz = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
        inv_h = 1.0 / h
        out = (vx1, vy1, 0.0, qw, qz,
               (vx1 - vx) * inv_h, (vy1 - vy) * inv_h, -vz * inv_h,
               -wx * inv_h, -wy * inv_h, (wz1 - wz) * inv_h)
        return [px + dx, py + dy, gz, vx1, vy1, 0.0, qw, 0.0, 0.0, qz, 0.0, 0.0, wz1], out

    def _contact_accel(self, y: list[float], thr: float, alz: float,
                       c: tuple[float, ...]) -> tuple | None:
        """Instantaneous contact version of :meth:`_contact_step` (for :meth:`evaluate`)."""
        _, _, _, vx, vy, _, qw, qx, qy, qz, _, _, wz = y
        if qx != 0.0 or qy != 0.0:
            qw, qz = _level(qw, qx, qy, qz)
        n, ahx, ahy = self._ground_accel(vx, vy, qw, qz, thr, c)
        if n < 0.0:
            return None
        fr = GROUND_FRICTION_MU * n
        ax, ay = _coulomb_accel(vx, vy, ahx, ahy, fr)
        dwz, _ = _coulomb_accel(wz, 0.0, alz, 0.0, fr * self._yaw_arm)
        return (vx, vy, 0.0, qw, qz, ax, ay, 0.0, 0.0, 0.0, dwz)

    def _touch_down(self, y0: list[float], y: list[float], h: float,
                    gz: float) -> tuple[list[float], tuple]:
        """A free step ``y0 → y`` that ended at/below the ground: stop it there (see module)."""
        px, py, _, vx, vy, vz, qw, qx, qy, qz, _, _, wz = y
        dvz = vz if vz > 0.0 else 0.0  # the normal impulse per mass
        take = GROUND_FRICTION_MU * dvz  # the friction impulse it allows
        speed = math.hypot(vx, vy)
        if speed > 0.0:
            k = 1.0 - take / speed if take < speed else 0.0
            vx *= k
            vy *= k
        take_w = take * self._yaw_arm
        wz = 0.0 if take_w >= abs(wz) else wz - math.copysign(take_w, wz)
        qw, qz = _level(qw, qx, qy, qz)
        inv_h = 1.0 / h
        out = (vx, vy, 0.0, qw, qz,
               (vx - y0[3]) * inv_h, (vy - y0[4]) * inv_h, -y0[5] * inv_h,
               -y0[10] * inv_h, -y0[11] * inv_h, (wz - y0[12]) * inv_h)
        return [px, py, gz, vx, vy, 0.0, qw, 0.0, 0.0, qz, 0.0, 0.0, wz], out

    def _finish_output(self, out: tuple, c: tuple[float, ...], thrust_n: float,
                       torque: tuple[float, float, float]) -> PlantOutput:
        """PlantOutput of a level vehicle on the ground from
        ``(vx, vy, vz, qw, qz, a_ned (3), ω̇ (3))``: specific force = a − g e3 in FRD."""
        vx, vy, vz, qw, qz, ax, ay, az, dwx, dwy, dwz = out
        r00 = 1.0 - 2.0 * qz * qz
        r10 = 2.0 * qw * qz
        ux, uy, uz = vx - c[0], vy - c[1], vz - c[2]
        bx = r00 * ux + r10 * uy
        by = r00 * uy - r10 * ux
        m = self._m
        cl, cq = self._clin, self._cquad
        return PlantOutput(
            specific_force_frd_m_s2=np.array((r00 * ax + r10 * ay, r00 * ay - r10 * ax,
                                              az - GRAVITY_M_S2)),
            accel_ned_m_s2=np.array((ax, ay, az)),
            ang_accel_frd_rad_s2=np.array((dwx, dwy, dwz)),
            thrust_n=thrust_n,
            torque_frd_nm=np.array(torque),
            drag_frd_n=np.array((
                -m * (cl[0] + cq[0] * abs(bx)) * bx,
                -m * (cl[1] + cq[1] * abs(by)) * by,
                -m * (cl[2] + cq[2] * abs(uz)) * uz,
            )),
            on_ground=True,
        )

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
        if not isinstance(ext, ExternalInputs):
            raise TypeError(f"Plant: ext must be ExternalInputs, got {type(ext).__name__}")
        values = ext.values()
        if len(values) != 18:
            raise ValueError("Plant: every ExternalInputs field must have shape (3,)")
        return self._ext_constants_of(values)

    def _ext_constants_of(self, values: tuple[float, ...]) -> tuple[tuple[float, ...],
                                                                   tuple[float, float, float]]:
        (fnx, fny, fnz, anx, any_, anz, fbx, fby, fbz, tbx, tby, tbz, abx, aby, abz,
         wnx, wny, wnz) = values
        total = (fnx + fny + fnz + anx + any_ + anz + fbx + fby + fbz + tbx + tby + tbz
                 + abx + aby + abz + wnx + wny + wnz)
        if not math.isfinite(total):  # a NaN/Inf anywhere makes the sum non-finite
            bad = [f"{n}={list(values[3 * i:3 * i + 3])}" for i, n in enumerate(_EXT_FIELDS)
                   if not math.isfinite(sum(values[3 * i:3 * i + 3]))]
            raise ValueError(f"Plant: non-finite external input(s): {', '.join(bad)}")
        im = self._inv_m
        ix, iy, iz = self._inv_j
        c = (wnx, wny, wnz,
             fbx * im, fby * im, fbz * im,
             fnx * im + anx, fny * im + any_, GRAVITY_M_S2 + fnz * im + anz)
        return c, (tbx * ix + abx, tby * iy + aby, tbz * iz + abz)

    def _check_cmd(self, cmd: ActuatorCommand) -> tuple[tuple[float, tuple[float, float, float]],
                                                        list[float]]:
        """Validate ``cmd`` (both fields, whatever the mode); return the wrench as floats and
        the rotor commands as a list."""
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
        return (thrust, (tx, ty, tz)), w

    def _state_list(self, state: RigidBodyState) -> list[float]:
        y = (state.pos_ned_m.tolist() + state.vel_ned_m_s.tolist() + state.q_wxyz.tolist()
             + state.omega_frd_rad_s.tolist())
        if len(y) != 13:
            raise ValueError("Plant: state arrays must have shapes (3,), (3,), (4,), (3,)")
        if self._actuators == "rotors" and state.rotor_omega_rad_s.shape != (self._n,):
            raise ValueError(f"Plant: state.rotor_omega_rad_s must have shape ({self._n},), "
                             f"got {state.rotor_omega_rad_s.shape}")
        return y

    def _output(self, vx: float, vy: float, vz: float, qw: float, qx: float, qy: float,
                qz: float, wx: float, wy: float, wz: float,
                u: tuple[float, float, float, float], c: tuple[float, ...], thrust_n: float,
                torque: tuple[float, float, float], on_ground: bool,
                forces: tuple[float, ...] | None = None) -> PlantOutput:
        """Free-flight :class:`PlantOutput` at ``(v, q, ω)`` (q unit) with stage input ``u``
        (``forces``: :meth:`_free_forces` of these arguments, if already computed)."""
        anx, any_, anz = c[6:9]
        thr = u[0]
        (r00, r01, r02, r10, r11, r12, r20, r21, r22, sx, sy, sz, dx, dy, dz, sfx, sfy,
         sfz) = forces or self._free_forces(vx, vy, vz, qw, qx, qy, qz, c, thr)
        ax = r00 * sx + r01 * sy + r02 * sz + anx
        ay = r10 * sx + r11 * sy + r12 * sz + any_
        az = r20 * sx + r21 * sy + r22 * sz + anz
        m = self._m
        return PlantOutput(
            specific_force_frd_m_s2=np.array((sfx, sfy, sfz)),
            accel_ned_m_s2=np.array((ax, ay, az)),
            ang_accel_frd_rad_s2=np.array(self._ang_accel(u, wx, wy, wz)),
            thrust_n=thrust_n,
            torque_frd_nm=np.array(torque),
            drag_frd_n=np.array((-m * dx, -m * dy, -m * dz)),
            on_ground=on_ground,
        )

    def log_values_of(self, pending: tuple) -> OutputValues:
        """:data:`OutputValues` of ``output_of(pending)``, without building the output (the
        per-step logs' path: the same arithmetic, the same bits)."""
        if pending[0]:
            o = self._finish_output(*pending[1])
            sf, al = o.specific_force_frd_m_s2.tolist(), o.ang_accel_frd_rad_s2.tolist()
            return o.thrust_n, tuple(o.torque_frd_nm.tolist()), tuple(sf), tuple(al)
        vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, u, c, thrust_n, torque, _ = pending[1]
        f = self._cached_forces(pending) or self._free_forces(vx, vy, vz, qw, qx, qy, qz,
                                                              c, u[0])
        return thrust_n, torque, f[15:18], self._ang_accel(u, wx, wy, wz)

    def _ang_accel(self, u: tuple[float, float, float, float], wx: float, wy: float,
                   wz: float) -> tuple[float, float, float]:
        """ω̇ (FRD) of the free-flight output: the stage input's ω̇ and the gyroscopic term."""
        _, alx, aly, alz = u
        gx_, gy_, gz_ = self._gyro
        return alx - gx_ * wy * wz, aly - gy_ * wz * wx, alz - gz_ * wx * wy

    def specific_force_of(self, pending: tuple) -> tuple[float, float, float]:
        """``output_of(pending).specific_force_frd_m_s2`` (m/s², FRD) as floats, without
        building the rest of the output (the IMU's input at each sample)."""
        if pending[0]:
            sf = self._finish_output(*pending[1]).specific_force_frd_m_s2.tolist()
            return sf[0], sf[1], sf[2]
        vx, vy, vz, qw, qx, qy, qz, _, _, _, u, c = pending[1][:12]
        f = self._free_forces(vx, vy, vz, qw, qx, qy, qz, c, u[0])
        self._forces_of = (pending, f)  # output_of(pending), if asked next, reuses them
        return f[15:18]

    def _free_forces(self, vx: float, vy: float, vz: float, qw: float, qx: float, qy: float,
                     qz: float, c: tuple[float, ...], thr: float) -> tuple[float, ...]:
        """The body-to-NED rotation (9, row-major), the body force per mass without gravity
        and NED terms ``s`` (FRD), the drag per mass ``d`` (FRD) and the specific force (FRD)
        of the free-flight output at ``(v, q)`` (q unit) with thrust per mass ``thr``: 18
        floats, one arithmetic for :meth:`_output` and :meth:`specific_force_of`."""
        windx, windy, windz, fbx, fby, fbz, anx, any_, anz = c
        clx, cly, clz = self._clin
        cqx, cqy, cqz = self._cquad
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        sw_x, sw_y, sw_z = qw * qx, qw * qy, qw * qz
        r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - sw_z), 2.0 * (xz + sw_y)
        r10, r11, r12 = 2.0 * (xy + sw_z), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - sw_x)
        r20, r21, r22 = 2.0 * (xz - sw_y), 2.0 * (yz + sw_x), 1.0 - 2.0 * (xx + yy)
        ux, uy, uz = vx - windx, vy - windy, vz - windz
        bx = r00 * ux + r10 * uy + r20 * uz
        by = r01 * ux + r11 * uy + r21 * uz
        bz = r02 * ux + r12 * uy + r22 * uz
        dx = (clx + cqx * abs(bx)) * bx  # drag per mass, FRD
        dy = (cly + cqy * abs(by)) * by
        dz = (clz + cqz * abs(bz)) * bz
        sx, sy, sz = fbx - dx, fby - dy, fbz - thr - dz
        # Specific force = body forces + the non-gravitational part of the NED terms, in FRD.
        nz = anz - GRAVITY_M_S2
        return (r00, r01, r02, r10, r11, r12, r20, r21, r22, sx, sy, sz, dx, dy, dz,
                sx + r00 * anx + r10 * any_ + r20 * nz,
                sy + r01 * anx + r11 * any_ + r21 * nz,
                sz + r02 * anx + r12 * any_ + r22 * nz)


def _level(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float]:
    """``(qw, qz)`` of the level attitude with the yaw of ``q`` (Z-Y-X yaw kept)."""
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return math.cos(0.5 * yaw), math.sin(0.5 * yaw)


def _coulomb(vx: float, vy: float, ax: float, ay: float, bound: float,
             h: float) -> tuple[float, float, float, float]:
    """Step ``h`` of a point with velocity ``v`` under a held acceleration ``a`` and Coulomb
    friction of magnitude ``bound`` (same units as ``a``; static = kinetic).

    Sliding: friction opposes ``v`` (direction held over the step); if it would reverse ``v``
    the point stops there, then stays (``|a| ≤ bound``) or slides off along ``a``. At rest it
    moves only if ``|a| > bound``. Exact for a straight-line motion. Returns
    ``(v_end_x, v_end_y, displacement_x, displacement_y)``.
    """
    t = dx = dy = 0.0
    speed = math.hypot(vx, vy)
    if speed > 0.0:
        kx = ax - bound * vx / speed
        ky = ay - bound * vy / speed
        vx1, vy1 = vx + h * kx, vy + h * ky
        if vx1 * vx + vy1 * vy > 0.0:
            return vx1, vy1, h * (vx + 0.5 * h * kx), h * (vy + 0.5 * h * ky)
        t = -speed * speed / (kx * vx + ky * vy)  # when its speed along v vanishes, ≤ h
        dx, dy = t * (vx + 0.5 * t * kx), t * (vy + 0.5 * t * ky)
    a = math.hypot(ax, ay)
    if a <= bound:
        return 0.0, 0.0, dx, dy
    k = 1.0 - bound / a
    r = h - t
    return r * k * ax, r * k * ay, dx + 0.5 * r * r * k * ax, dy + 0.5 * r * r * k * ay


def _coulomb_accel(vx: float, vy: float, ax: float, ay: float,
                   bound: float) -> tuple[float, float]:
    """Instantaneous acceleration of :func:`_coulomb`'s point."""
    speed = math.hypot(vx, vy)
    if speed > 0.0:
        return ax - bound * vx / speed, ay - bound * vy / speed
    a = math.hypot(ax, ay)
    if a <= bound:
        return 0.0, 0.0
    k = 1.0 - bound / a
    return k * ax, k * ay


def _make_derivative(clin: tuple[float, ...], cquad: tuple[float, ...],
                     gyro: tuple[float, float, float]) -> Callable[..., tuple[float, ...]]:
    """Build ``(v̇, q̇, ω̇) = f(v, q, ω, u, c)`` on scalars (ṗ = v is left to the caller), the
    plant constants bound.

    ``u = (f/m, αx, αy, αz)``: thrust per mass and ω̇ from rotor + external torques.
    ``c = (wind_ned (3), body specific force (3), NED acceleration incl. gravity (3))``.
    Returns 10 floats: v̇ (3), q̇ (4, w x y z), ω̇ (3).
    """
    clx, cly, clz = clin
    cqx, cqy, cqz = cquad
    gx_, gy_, gz_ = gyro

    def deriv(vx: float, vy: float, vz: float, qw: float, qx: float, qy: float, qz: float,
              wx: float, wy: float, wz: float, u: tuple[float, float, float, float],
              c: tuple[float, ...]) -> tuple[float, ...]:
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
