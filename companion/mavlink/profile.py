"""What is autopilot-specific on the companion's MAVLink side, behind one small interface.

:class:`AutopilotProfile` is everything the offboard state machine and the companion's loops
must know about the autopilot they fly: its mode numbers (HEARTBEAT ``custom_mode`` and
DO_SET_MODE), how offboard control is entered, arming, how a collective thrust in N becomes
the autopilot's normalised thrust, and the setpoint messages (motors, attitude + thrust,
position/velocity/acceleration + yaw). :class:`Px4Profile` implements it for PX4 (and the
plant's PX4 emulation, docs/sitl-plant.md); an ArduPilot profile is an addition, not a rewrite.

The message encoders are pure functions that return pymavlink ``common`` (MAVLink 2) message
objects; addressing (``target``) and the sender's clock (``time_boot_ms`` / ``time_usec``) are
arguments. The shared plain types live here too: :class:`Command` (a COMMAND_LONG without
addressing), :class:`CommandAck`, :class:`Mode`.

PX4 conventions (/work/shared/protocol/px4-emulation.md):

* ``custom_mode = main << 16 | sub << 24``; OFFBOARD main 6, AUTO main 4 with sub LOITER 3
  (Hold), LAND 6, RTL 5, MISSION 4, TAKEOFF 2; POSCTL main 3. DO_SET_MODE (176): param1 =
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (+ SAFETY_ARMED when armed), param2 main, param3 sub.
* Offboard entry: stream setpoints faster than 2 Hz (PX4 refuses OFFBOARD otherwise), then
  DO_SET_MODE main 6; a stream gap longer than COM_OF_LOSS_T (1 s) triggers the failsafe.
* Arming: COMPONENT_ARM_DISARM (400) param1 1/0, param2 21196 forces (skips pre-arm checks).
* Thrust: PX4 treats SET_ATTITUDE_TARGET.thrust ∈ [0, 1] as normalised thrust, MPC_THR_HOVER
  of it hovering. The companion's model: ``T = t · m g / THR_HOVER`` ⇒
  ``t = T · THR_HOVER / (m g)``, clipped to [0, 1]; MPC_THR_HOVER is read from the autopilot
  (PARAM_REQUEST_READ) before attitude mode is used (:attr:`Px4Profile.required_params`).
* Motors (sitl-plant's convention, docs/sitl-plant.md): SET_ACTUATOR_CONTROL_TARGET group 0,
  ``controls[i] = (ω_i − ω_min)/(ω_max − ω_min)`` ∈ [0, 1] in the airframe's rotor order
  (unused entries 0). A real PX4 has no such offboard motor mode (its actuator offboard
  control was removed in v1.14): there this mode only runs against the plant.
* SET_ATTITUDE_TARGET type_mask 7 (ignore body rates: attitude + thrust), quaternion
  ``[w, x, y, z]`` body(FRD)→NED; SET_POSITION_TARGET_LOCAL_NED frame LOCAL_NED (1) with the
  type mask built from what is given (2552 position + yaw, 2503 velocity + yaw, 2496 position
  + velocity + yaw, 2048 position + velocity + acceleration + yaw).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from companion.airframe import Airframe
from companion.geometry import GRAVITY_M_S2
from companion.params import ConfigError
from companion.types import TrajectoryPoint

_F64 = np.dtype(np.float64)
M = mavlink2
NAN = float("nan")
Target = tuple[int, int]  # (target_system, target_component)

MAV_CMD_DO_SET_MODE: int = M.MAV_CMD_DO_SET_MODE  # 176
MAV_CMD_COMPONENT_ARM_DISARM: int = M.MAV_CMD_COMPONENT_ARM_DISARM  # 400
ARM_FORCE_MAGIC = 21196.0
MAX_ACTUATOR_CONTROLS = 8  # SET_ACTUATOR_CONTROL_TARGET.controls

# SET_ATTITUDE_TARGET.type_mask bits ("ignore ...")
ATT_IGNORE_ROLL_RATE = 1
ATT_IGNORE_PITCH_RATE = 2
ATT_IGNORE_YAW_RATE = 4
ATT_IGNORE_THRUST = 64
ATT_IGNORE_ATTITUDE = 128
ATT_MASK_ATTITUDE_THRUST = ATT_IGNORE_ROLL_RATE | ATT_IGNORE_PITCH_RATE | ATT_IGNORE_YAW_RATE  # 7
ATT_MASK_RATES_THRUST = ATT_IGNORE_ATTITUDE  # 128

# SET_POSITION_TARGET_LOCAL_NED.type_mask bits ("ignore ...")
POS_IGNORE_POSITION = 0b111
POS_IGNORE_VELOCITY = 0b111 << 3
POS_IGNORE_ACCELERATION = 0b111 << 6
POS_FORCE = 1 << 9
POS_IGNORE_YAW = 1 << 10
POS_IGNORE_YAW_RATE = 1 << 11


# ------------------------------------------------------------------------------------------
# Shared plain types
# ------------------------------------------------------------------------------------------


class Mode(enum.Enum):
    """Flight modes the companion reasons about, independent of the autopilot's numbering."""

    OFFBOARD = "offboard"  # PX4 OFFBOARD, ArduPilot GUIDED
    HOLD = "hold"  # PX4 AUTO.LOITER, ArduPilot LOITER/BRAKE
    LAND = "land"
    RTL = "rtl"
    MISSION = "mission"
    TAKEOFF = "takeoff"
    POSITION = "position"  # PX4 POSCTL (pilot), ArduPilot POSHOLD
    MANUAL = "manual"  # any stick mode
    OTHER = "other"  # anything else (and unknown numbers)


@dataclass(frozen=True, slots=True)
class Command:
    """A MAV_CMD without addressing: id, the seven params (NaN = "default", as MAVSDK), and a
    short name for logs and status texts."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    name: str = ""

    def __post_init__(self) -> None:
        if len(self.params) != 7:
            raise ValueError(f"Command {self.command}: 7 params expected, got {len(self.params)}")


@dataclass(frozen=True, slots=True)
class CommandAck:
    """A COMMAND_ACK addressed to us: command id, MAV_RESULT, and when it arrived (our clock)."""

    command: int
    result: int
    time_s: float
    progress: int = 0
    result_param2: int = 0

    @property
    def accepted(self) -> bool:
        return self.result == M.MAV_RESULT_ACCEPTED

    @property
    def in_progress(self) -> bool:
        return self.result == M.MAV_RESULT_IN_PROGRESS

    @property
    def temporary(self) -> bool:
        """TEMPORARILY_REJECTED: worth retrying."""
        return self.result == M.MAV_RESULT_TEMPORARILY_REJECTED


def result_name(result: int) -> str:
    """``MAV_RESULT`` name without the prefix (``"DENIED"``), or the number."""
    entry = M.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else str(result)


def command(cmd: int, *params: float, name: str = "") -> Command:
    """:class:`Command` with the given leading params, the rest NaN."""
    if len(params) > 7:
        raise ValueError(f"command {cmd}: at most 7 params, got {len(params)}")
    p = tuple(float(x) for x in params) + (NAN,) * (7 - len(params))
    return Command(cmd, p, name)  # type: ignore[arg-type]


class CommandOutcome(enum.Enum):
    """What :func:`command_step` decided about a pending command."""

    WAITING = "waiting"  # nothing to do yet
    RESEND = "resend"  # send it again now (the returned PendingCommand counts the attempt)
    ACCEPTED = "accepted"
    REFUSED = "refused"  # a final refusal, or TEMPORARILY_REJECTED on the last attempt
    NO_ACK = "no ack"  # no answer after the last attempt


_FINAL_REFUSALS = frozenset({M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED, M.MAV_RESULT_FAILED,
                             getattr(M, "MAV_RESULT_CANCELLED", 6)})


@dataclass(frozen=True, slots=True)
class PendingCommand:
    """A command sent and not yet decided: when it was last sent (our clock), how many times,
    and the last MAV_RESULT heard (−1 none) for the reason of a failure."""

    command: Command
    sent_s: float
    attempts: int = 1
    last_result: int = -1

    def reason(self) -> str:
        """Why it failed, for a status text (``"arm: DENIED"``, ``"arm: no ACK after 5"``)."""
        name = self.command.name or str(self.command.command)
        if self.last_result >= 0:
            return f"{name}: {result_name(self.last_result)}"
        return f"{name}: no ACK after {self.attempts}"


def command_step(pending: PendingCommand, acks: Sequence[CommandAck], now_s: float, *,
                 retry_s: float, max_attempts: int) -> tuple[PendingCommand, CommandOutcome]:
    """Advance one pending command (pure): ACKs for its id decide; TEMPORARILY_REJECTED and
    silence are retried every ``retry_s`` up to ``max_attempts`` sends; IN_PROGRESS restarts the
    wait. MAVLink has one outstanding command per id, so ACKs are matched by command id."""
    for ack in acks:
        if ack.command != pending.command.command:
            continue
        if ack.accepted:
            return replace(pending, last_result=ack.result), CommandOutcome.ACCEPTED
        if ack.in_progress:
            pending = replace(pending, sent_s=now_s, last_result=ack.result)
            continue
        pending = replace(pending, last_result=ack.result)
        if ack.result in _FINAL_REFUSALS or pending.attempts >= max_attempts:
            return pending, CommandOutcome.REFUSED
    if now_s - pending.sent_s < retry_s:
        return pending, CommandOutcome.WAITING
    if pending.attempts >= max_attempts:
        if pending.last_result == M.MAV_RESULT_TEMPORARILY_REJECTED:
            return pending, CommandOutcome.REFUSED
        return pending, CommandOutcome.NO_ACK
    return replace(pending, sent_s=now_s, attempts=pending.attempts + 1), CommandOutcome.RESEND


# ------------------------------------------------------------------------------------------
# Message encoders (pure)
# ------------------------------------------------------------------------------------------


def _finite(name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{name}: non-finite value {v!r}")


def actuator_controls_message(controls: Sequence[float], *, target: Target,
                              time_usec: int) -> Any:
    """SET_ACTUATOR_CONTROL_TARGET group 0 with ``controls`` (≤ 8 values in [0, 1], padded with
    zeros). Non-finite or out-of-range values raise ValueError (never sent)."""
    c = [float(x) for x in controls]
    if not 1 <= len(c) <= MAX_ACTUATOR_CONTROLS:
        raise ValueError(f"actuator controls: 1..{MAX_ACTUATOR_CONTROLS} values, got {len(c)}")
    if not math.isfinite(sum(c)):  # (one test for all: the usual case)
        _finite("actuator controls", *c)
    if min(c) < 0.0 or max(c) > 1.0:
        raise ValueError(f"actuator controls must be in [0, 1], got {c}")
    return _actuator_controls_checked(c, target, time_usec)


def _actuator_controls_checked(c: list[float], target: Target, time_usec: int) -> Any:
    """:func:`actuator_controls_message` for controls already checked: 1..8 Python floats
    in [0, 1] (the motor path checks them once, at 250 Hz)."""
    if len(c) < MAX_ACTUATOR_CONTROLS:
        c = c + [0.0] * (MAX_ACTUATOR_CONTROLS - len(c))
    return M.MAVLink_set_actuator_control_target_message(int(time_usec), 0, target[0],
                                                         target[1], c)


def attitude_target_message(q_wxyz: Sequence[float], thrust_norm: float, *, target: Target,
                            time_boot_ms: int,
                            body_rates_frd_rad_s: Sequence[float] | None = None) -> Any:
    """SET_ATTITUDE_TARGET: attitude ``q_wxyz`` (normalised here; body FRD → NED) and
    normalised thrust ∈ [0, 1]; type_mask 7 (rates ignored), or 0 with feed-forward
    ``body_rates_frd_rad_s``. Non-finite input or a zero quaternion raise ValueError."""
    q = [float(x) for x in q_wxyz]
    if len(q) != 4:
        raise ValueError(f"q_wxyz: 4 values expected, got {len(q)}")
    _finite("q_wxyz", *q)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if n < 1e-6:
        raise ValueError("q_wxyz: zero quaternion")
    q = [x / n for x in q]
    thr = float(thrust_norm)
    _finite("thrust", thr)
    if not 0.0 <= thr <= 1.0:
        raise ValueError(f"thrust {thr!r} not in [0, 1]")
    if body_rates_frd_rad_s is None:
        mask, rates = ATT_MASK_ATTITUDE_THRUST, (0.0, 0.0, 0.0)
    else:
        rates = tuple(float(x) for x in body_rates_frd_rad_s)
        if len(rates) != 3:
            raise ValueError(f"body rates: 3 values expected, got {len(rates)}")
        _finite("body rates", *rates)
        mask = 0
    return M.MAVLink_set_attitude_target_message(int(time_boot_ms), target[0], target[1], mask,
                                                 q, rates[0], rates[1], rates[2], thr)


def position_type_mask(position: bool, velocity: bool, acceleration: bool, yaw: bool,
                       yaw_rate: bool) -> int:
    """SET_POSITION_TARGET_LOCAL_NED.type_mask for the fields that are used."""
    if not (position or velocity or acceleration):
        raise ValueError("position target: needs a position, velocity or acceleration")
    mask = 0
    if not position:
        mask |= POS_IGNORE_POSITION
    if not velocity:
        mask |= POS_IGNORE_VELOCITY
    if not acceleration:
        mask |= POS_IGNORE_ACCELERATION
    if not yaw:
        mask |= POS_IGNORE_YAW
    if not yaw_rate:
        mask |= POS_IGNORE_YAW_RATE
    return mask


def position_target_message(*, target: Target, time_boot_ms: int,
                            pos_ned_m: Sequence[float] | None = None,
                            vel_ned_m_s: Sequence[float] | None = None,
                            acc_ned_m_s2: Sequence[float] | None = None,
                            yaw_rad: float | None = None,
                            yaw_rate_rad_s: float | None = None) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED; None = not used (type mask bit
    set, field sent as 0). Non-finite values raise ValueError."""
    vecs = []
    for name, v in (("position", pos_ned_m), ("velocity", vel_ned_m_s),
                    ("acceleration", acc_ned_m_s2)):
        if v is None:
            vecs.append((0.0, 0.0, 0.0))
            continue
        t = tuple(float(x) for x in v)
        if len(t) != 3:
            raise ValueError(f"{name}: 3 values expected, got {len(t)}")
        _finite(name, *t)
        vecs.append(t)
    yaw = 0.0 if yaw_rad is None else float(yaw_rad)
    rate = 0.0 if yaw_rate_rad_s is None else float(yaw_rate_rad_s)
    _finite("yaw", yaw, rate)
    mask = position_type_mask(pos_ned_m is not None, vel_ned_m_s is not None,
                              acc_ned_m_s2 is not None, yaw_rad is not None,
                              yaw_rate_rad_s is not None)
    (x, y, z), (vx, vy, vz), (ax, ay, az) = vecs
    return M.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms), target[0], target[1], M.MAV_FRAME_LOCAL_NED, mask,
        x, y, z, vx, vy, vz, ax, ay, az, yaw, rate)


# ------------------------------------------------------------------------------------------
# The interface
# ------------------------------------------------------------------------------------------


class AutopilotProfile(Protocol):
    """The autopilot-specific part of the companion's MAVLink side (module docstring)."""

    name: str
    #: parameters to read from the autopilot before flying (e.g. PX4's MPC_THR_HOVER)
    required_params: tuple[str, ...]
    #: setpoints must stream faster than this before and while in offboard (Hz)
    offboard_min_rate_hz: float
    #: how long to stream setpoints before asking for the offboard mode (s)
    offboard_prestream_s: float
    supports_motor_commands: bool

    @property
    def ready(self) -> bool:
        """True once every required parameter is known."""
        ...

    def check_autopilot(self, autopilot: int) -> str | None:
        """Why a HEARTBEAT's MAV_AUTOPILOT does not fit this profile (None: it does)."""
        ...

    def decode_mode(self, base_mode: int, custom_mode: int) -> Mode:
        """The mode a HEARTBEAT reports."""
        ...

    def set_mode(self, mode: Mode, armed: bool) -> Command:
        """The command that selects ``mode`` (ValueError for a mode it cannot select)."""
        ...

    def arm(self, arm: bool, force: bool = False) -> Command:
        ...

    def with_param(self, name: str, value: float) -> AutopilotProfile:
        """Copy with a parameter read from the autopilot (unknown names are ignored)."""
        ...

    def thrust_norm(self, thrust_n: float) -> float:
        """The autopilot's normalised thrust for a collective thrust in N."""
        ...

    def motor_setpoint(self, omega_rad_s: Sequence[float], *, target: Target,
                       time_usec: int) -> Any:
        ...

    def attitude_setpoint(self, q_wxyz: Sequence[float], thrust_n: float, *, target: Target,
                          time_boot_ms: int) -> Any:
        ...

    def position_setpoint(self, reference: TrajectoryPoint, *, target: Target,
                          time_boot_ms: int, use_velocity: bool = True,
                          use_acceleration: bool = True) -> Any:
        ...


# ------------------------------------------------------------------------------------------
# PX4
# ------------------------------------------------------------------------------------------

PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 5, 6, 7
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION, PX4_SUB_RTL, PX4_SUB_LAND = 2, 3, 4, 5, 6

_PX4_AUTO_SUB = {PX4_SUB_TAKEOFF: Mode.TAKEOFF, PX4_SUB_LOITER: Mode.HOLD,
                 PX4_SUB_MISSION: Mode.MISSION, PX4_SUB_RTL: Mode.RTL, PX4_SUB_LAND: Mode.LAND}
_PX4_MAIN = {PX4_MAIN_MANUAL: Mode.MANUAL, PX4_MAIN_ALTCTL: Mode.MANUAL,
             PX4_MAIN_POSCTL: Mode.POSITION, PX4_MAIN_ACRO: Mode.MANUAL,
             PX4_MAIN_OFFBOARD: Mode.OFFBOARD, PX4_MAIN_STABILIZED: Mode.MANUAL}
_PX4_SELECT = {Mode.OFFBOARD: (PX4_MAIN_OFFBOARD, 0), Mode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_LOITER),
               Mode.LAND: (PX4_MAIN_AUTO, PX4_SUB_LAND), Mode.RTL: (PX4_MAIN_AUTO, PX4_SUB_RTL),
               Mode.MISSION: (PX4_MAIN_AUTO, PX4_SUB_MISSION),
               Mode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
               Mode.POSITION: (PX4_MAIN_POSCTL, 0)}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of PX4 mode (main, sub)."""
    return (int(main) << 16) | (int(sub) << 24)


@dataclass(frozen=True, slots=True)
class Px4Profile:
    """PX4 (and sitl-plant). Build with :meth:`for_airframe`; ``thr_hover`` (MPC_THR_HOVER) comes
    from the autopilot via :meth:`with_param` before :meth:`thrust_norm` can be used.

    ``mass_kg`` is the companion's vehicle model (the same number the NDOB cascade uses), so
    ``thrust_norm(m g) == thr_hover``; ``omega_min/max_rad_s`` and ``n_rotors`` encode motor
    commands (sitl-plant only).
    """

    mass_kg: float
    omega_min_rad_s: float
    omega_max_rad_s: float
    n_rotors: int
    thr_hover: float | None = None
    gravity_m_s2: float = GRAVITY_M_S2
    name: str = "px4"
    required_params: tuple[str, ...] = ("MPC_THR_HOVER",)
    offboard_min_rate_hz: float = 2.0
    offboard_prestream_s: float = 1.0
    supports_motor_commands: bool = True  # sitl-plant's extension; a real PX4 refuses
    _inv_mg: float = field(init=False, repr=False, default=0.0)
    _inv_span: float = field(init=False, repr=False, default=0.0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mass_kg) and self.mass_kg > 0.0):
            raise ConfigError(f"Px4Profile.mass_kg = {self.mass_kg!r}: must be > 0 kg")
        if not 0.0 <= self.omega_min_rad_s < self.omega_max_rad_s:
            raise ConfigError("Px4Profile: need 0 ≤ omega_min_rad_s < omega_max_rad_s, got "
                              f"{self.omega_min_rad_s!r}, {self.omega_max_rad_s!r}")
        if not 1 <= self.n_rotors <= MAX_ACTUATOR_CONTROLS:
            raise ConfigError(f"Px4Profile.n_rotors = {self.n_rotors!r}: must be in "
                              f"[1, {MAX_ACTUATOR_CONTROLS}] (SET_ACTUATOR_CONTROL_TARGET)")
        if self.thr_hover is not None and not 0.05 <= self.thr_hover <= 0.95:
            raise ConfigError(f"Px4Profile: MPC_THR_HOVER = {self.thr_hover!r} must be in "
                              "[0.05, 0.95]")
        object.__setattr__(self, "_inv_mg", 1.0 / (self.mass_kg * self.gravity_m_s2))
        object.__setattr__(self, "_inv_span", 1.0 / (self.omega_max_rad_s - self.omega_min_rad_s))

    @classmethod
    def for_airframe(cls, airframe: Airframe, *, mass_kg: float | None = None) -> Px4Profile:
        """Profile for the companion's airframe (``mass_kg`` overrides the airframe's)."""
        return cls(mass_kg=airframe.mass_kg if mass_kg is None else mass_kg,
                   omega_min_rad_s=airframe.omega_min_rad_s,
                   omega_max_rad_s=airframe.omega_max_rad_s, n_rotors=airframe.n_rotors)

    @property
    def ready(self) -> bool:
        return self.thr_hover is not None

    def with_param(self, name: str, value: float) -> Px4Profile:
        if name == "MPC_THR_HOVER":
            return replace(self, thr_hover=float(value))
        return self

    # -- identity and modes ------------------------------------------------------------------

    def check_autopilot(self, autopilot: int) -> str | None:
        if autopilot != M.MAV_AUTOPILOT_PX4:
            return f"autopilot type {autopilot} is not PX4 ({M.MAV_AUTOPILOT_PX4})"
        return None

    def decode_mode(self, base_mode: int, custom_mode: int) -> Mode:
        if not base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Mode.OTHER
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main == PX4_MAIN_AUTO:
            return _PX4_AUTO_SUB.get(sub, Mode.OTHER)
        return _PX4_MAIN.get(main, Mode.OTHER)

    def set_mode(self, mode: Mode, armed: bool) -> Command:
        sel = _PX4_SELECT.get(mode)
        if sel is None:
            raise ValueError(f"PX4 profile cannot select mode {mode.value}")
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return command(MAV_CMD_DO_SET_MODE, base, sel[0], sel[1], name=f"mode {mode.value}")

    def arm(self, arm: bool, force: bool = False) -> Command:
        return command(MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0,
                       ARM_FORCE_MAGIC if force else 0.0, name="arm" if arm else "disarm")

    # -- thrust and setpoints ------------------------------------------------------------------

    def thrust_norm(self, thrust_n: float) -> float:
        """``t = T · THR_HOVER / (m g)`` clipped to [0, 1]; RuntimeError before MPC_THR_HOVER is
        known, ValueError for a non-finite thrust."""
        if self.thr_hover is None:
            raise RuntimeError("Px4Profile.thrust_norm: MPC_THR_HOVER not read from the "
                               "autopilot yet")
        t = float(thrust_n)
        if not math.isfinite(t):
            raise ValueError(f"thrust_n = {thrust_n!r} is not finite")
        return min(max(t * self.thr_hover * self._inv_mg, 0.0), 1.0)

    def thrust_n(self, thrust_norm: float) -> float:
        """Inverse of :meth:`thrust_norm` (N) inside (0, 1)."""
        if self.thr_hover is None:
            raise RuntimeError("Px4Profile.thrust_n: MPC_THR_HOVER not read yet")
        return float(thrust_norm) / (self.thr_hover * self._inv_mg)

    def motor_controls(self, omega_rad_s: Sequence[float]) -> np.ndarray:
        """(N,) controls ``(ω − ω_min)/(ω_max − ω_min)`` clipped to [0, 1] (ValueError if the
        count differs from ``n_rotors`` or a value is non-finite)."""
        return np.array(self._motor_controls(omega_rad_s))

    def _motor_controls(self, omega_rad_s: Sequence[float]) -> list[float]:
        # Python floats: numpy's per-call overhead dominates on 8 values (this runs at 250 Hz)
        arr = type(omega_rad_s) is np.ndarray
        w = omega_rad_s.tolist() if arr else omega_rad_s
        if not (arr and omega_rad_s.dtype == _F64 and omega_rad_s.ndim == 1):
            try:  # (a float64 vector's tolist() is Python floats already: the usual case)
                w = [float(x) for x in w]
            except (TypeError, ValueError):
                w = []
        if len(w) != self.n_rotors or (arr and omega_rad_s.ndim != 1):
            raise ValueError(f"motor command: {self.n_rotors} rotor speeds expected, got shape "
                             f"{np.shape(omega_rad_s)}")
        if not math.isfinite(sum(w)) and not all(map(math.isfinite, w)):  # (sum: fast path)
            raise ValueError(f"motor command: non-finite rotor speed in {w}")
        lo, k = self.omega_min_rad_s, self._inv_span
        return [0.0 if (c := (x - lo) * k) < 0.0 else (1.0 if c > 1.0 else c) for x in w]

    def motor_setpoint(self, omega_rad_s: Sequence[float], *, target: Target,
                       time_usec: int) -> Any:
        c = self._motor_controls(omega_rad_s)  # checked: finite, one per rotor, in [0, 1]
        if not 1 <= len(c) <= MAX_ACTUATOR_CONTROLS:  # (more rotors than the group has)
            return actuator_controls_message(c, target=target, time_usec=time_usec)  # raises
        return _actuator_controls_checked(c, target, time_usec)

    def attitude_setpoint(self, q_wxyz: Sequence[float], thrust_n: float, *, target: Target,
                          time_boot_ms: int) -> Any:
        return attitude_target_message(q_wxyz, self.thrust_norm(thrust_n), target=target,
                                       time_boot_ms=time_boot_ms)

    def position_setpoint(self, reference: TrajectoryPoint, *, target: Target,
                          time_boot_ms: int, use_velocity: bool = True,
                          use_acceleration: bool = True) -> Any:
        """Position + (velocity, acceleration as feed-forward) + yaw (+ yaw rate) from a
        reference point: the autopilot's own cascade flies it."""
        return position_target_message(
            target=target, time_boot_ms=time_boot_ms, pos_ned_m=reference.pos_ned_m,
            vel_ned_m_s=reference.vel_ned_m_s if use_velocity else None,
            acc_ned_m_s2=reference.acc_ned_m_s2 if use_acceleration else None,
            yaw_rad=reference.yaw_rad, yaw_rate_rad_s=reference.yaw_rate_rad_s)
