"""The emulated PX4 autopilot without MAVLink: what it estimates, decides and flies.

:class:`Autopilot` is an immutable configuration (airframe numbers, EKF config, PX4-style PID
gains, :class:`~sitl_plant.autopilot.params.AutopilotParams`, :class:`FlightParams`, the
battery model and the geodetic origin of the local frame) with pure methods over an explicit
frozen :class:`AutopilotState`::

    ap = Autopilot.from_scenario(scenario)
    st = ap.init(t_s=0.0)
    st, cmd, events = ap.step(st, samples, t_s)          # at the control rate (250 Hz)
    st, res = ap.arm(st, t_s=t)                         # commands: (state, CommandResult)
    st = ap.set_offboard(st, PositionTarget(pos_ned_m=(0, 0, -3)), t_s=t)   # ValueError if bad
    tel = ap.telemetry(st)

One control step: sensor samples → EKF (``companion.estimation.ekf``; telemetry and control use
its estimate, never ground truth) → commander (land detector, crash detector, auto-disarm,
failsafes) → navigator (flight mode → position/velocity/attitude/rate/motor setpoint) → the
PX4-style loops of ``companion.control.pid`` (the same code as the companion's baseline) →
allocation (``companion.control.allocation``) → :class:`~companion.types.ActuatorCommand`.
Events (status texts, mode/arming/landed-state changes, mission progress, failsafes) are
returned, not stored: the MAVLink side turns them into STATUSTEXT, MISSION_ITEM_REACHED,
MISSION_CURRENT, HEARTBEAT changes.

Behaviour (PX4 v1.14 where PX4 defines it; numbers are parameters):

* Arming: pre-arm checks (EKF initialised, attitude and position samples fresh, horizontal
  position σ < COM_ARM_POS_STD, battery above critical, inside the geofence, OFFBOARD needs
  fresh setpoints, AUTO_MISSION a mission); param2 = 21196 skips them. Home is set to the
  estimated position at arming (and at the first estimate on the ground). Disarm refused in
  the air unless forced. Auto-disarm COM_DISARM_LAND after landing, COM_DISARM_PRFLT after
  arming without take-off.
* Take-off (NAV_TAKEOFF, NaN altitude = MIS_TAKEOFF_ALT above home) climbs vertically at
  MPC_TKO_SPEED, then switches to Hold (AUTO_LOITER). Accepted disarmed too (PX4: the mode
  is selected and the climb starts at arming).
* Hold / POSCTL (no RC: hold) stop at the braking point and keep it. DO_REPOSITION flies
  there (cruise speed, facing the direction of travel unless a yaw is given) and holds.
* Land descends at MPC_Z_V_AUTO_DN above MPC_LAND_ALT1, MPC_LAND_SPEED below MPC_LAND_ALT2
  (linear between), velocity-controlled vertically, position-held horizontally.
* RTL: climb to max(current, RTL_RETURN_ALT) above home (capped below GF_MAX_VER_DIST), fly
  home, descend to RTL_DESCEND_ALT, wait RTL_LAND_DELAY (−1: stay), land.
* Mission: NAV_TAKEOFF, NAV_WAYPOINT (acceptance param2 or NAV_ACC_RAD horizontally and
  NAV_MC_ALT_RAD vertically, hold param1 s, yaw param4 deg or NaN = face the travel
  direction), NAV_LOITER_TIME, NAV_LAND, NAV_RETURN_TO_LAUNCH (switches to AUTO_RTL),
  DO_CHANGE_SPEED. Started on the ground, a take-off to max(MIS_TAKEOFF_ALT, first item
  altitude) is flown first. MissionItemReached when an item is done (after its hold time);
  at the end: Hold at the last waypoint, mission state COMPLETE.
* Offboard: :class:`PositionTarget` (position / velocity / acceleration, any combination,
  into the PID cascade directly, no smoothing, as PX4), :class:`AttitudeTarget` (attitude or
  body rates + normalised thrust ``T = thrust_norm · m g / MPC_THR_HOVER``, clipped to the
  vehicle's thrust range), :class:`MotorTarget` (``ω_i = ω_min + c_i (ω_max − ω_min)``, in the
  airframe's rotor order, flown only in OFFBOARD). OFFBOARD is refused unless the last setpoint
  is younger than COM_OF_LOSS_T (PX4's offboardCheck); none for COM_OF_LOSS_T while in
  OFFBOARD → COM_OBL_RC_ACT. Its manual-mode values (0 Position, default; 1, 2) need RC,
  which is never there: as PX4 since PR #26289 the manual-control-loss failsafe NAV_RCL_ACT
  takes over (default here 3 Land): Hold for COM_FAIL_ACT_T (5 s), then Land.
* Failsafe delay COM_FAIL_ACT_T (PX4 v1.14 ``FailsafeBase``): a failsafe whose action is Return
  or Land (manual-control loss, GF_ACTION 3/5, battery) switches to Hold first and acts when
  the delay has passed; a mode command in the meantime is a user takeover (the pending
  action is dropped); disarming drops it; a second failsafe during the delay keeps the
  deadline and the worse action; once in a failsafe's Return/Land, later ones act at once.
  Not delayed: warnings, Hold, Disarm/Terminate, and COM_OBL_RC_ACT 3/4/5 (PX4's mode fallback
  allows immediate takeover, so it has no delay).
* Failsafes: offboard loss; geofence (GF_MAX_HOR_DIST, GF_MAX_VER_DIST, fence polygons and
  circles) → GF_ACTION on the breach; battery low / critical / emergency → COM_LOW_BAT_ACT;
  crash (|roll| > FD_FAIL_R or |pitch| > FD_FAIL_P for FD_FAIL_R_TTRI, or an impact: the
  position stream's descent speed above FD_IMPACT_VZ dropping by FD_IMPACT_DV within
  FD_IMPACT_T) → disarm. Without RC the manual fallbacks (Position, Altitude, Stabilized)
  become Hold.
* Land detector (estimate only): airborne once LNDMC_TKO_HGT above the ground it stood on;
  landed when thrust < min + LNDMC_LOW_T_THR (hover − min), |v_z| < LNDMC_Z_VEL_MAX,
  |v_xy| < LNDMC_XY_VEL_MAX and |ω| < LNDMC_ROT_MAX for LNDMC_TRIG_TIME. Disarmed = landed.
  MAV_LANDED_STATE: ON_GROUND when landed, else TAKEOFF while taking off, LANDING while
  landing, IN_AIR.

Disarmed the rotors are commanded to 0 rad/s (the plant clips to ω_min); armed on the
ground they idle at ω_min.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from companion.airframe import Airframe, allocator, vehicle_model
from companion.control.pid import (
    PidGains,
    PidState,
    acceleration_to_thrust,
    attitude_step,
    pid_cascade_step,
    rate_step,
)
from companion.estimation.ekf import EkfConfig, EkfState, ekf_init, ekf_step
from companion.frozen import builder
from companion.geometry import GRAVITY_M_S2, euler_to_quat
from companion.params import ConfigError, ParamGroup, param
from companion.types import (
    ActuatorCommand,
    AttitudeSample,
    ImuSample,
    Measurement,
    PositionSample,
    StateEstimate,
    TrajectoryPoint,
    WrenchCommand,
    build_actuator_command,
)
from sitl_plant.autopilot.battery import (
    LEVEL_CRITICAL,
    LEVEL_EMERGENCY,
    LEVEL_LOW,
    BatteryModel,
    BatteryState,
    battery_step,
    load_power_w,
    warning_level,
)
from sitl_plant.autopilot.geo import PX4_SITL_HOME, GeoPoint, MapProjection
from sitl_plant.autopilot.mission import (
    DO_CHANGE_SPEED,
    MISSION_TYPE_FENCE,
    MISSION_TYPE_MISSION,
    NAV_LAND,
    NAV_LOITER_TIME,
    NAV_RETURN_TO_LAUNCH,
    NAV_TAKEOFF,
    NAV_WAYPOINT,
    Mission,
    MissionItem,
    check_mission,
)
from sitl_plant.autopilot.modes import FlightMode
from sitl_plant.autopilot.navigator import (
    ZERO3,
    FenceShape,
    Vec3,
    build_fence,
    fence_violation,
    item_position,
    stopping_point,
    traj_step,
    wrap_pi,
    yaw_step,
)
from sitl_plant.autopilot.params import AutopilotParams

if TYPE_CHECKING:
    from sitl_plant.scenario import Scenario

G = GRAVITY_M_S2
NAN = math.nan
INF = math.inf

RESULT_ACCEPTED: int = mavlink2.MAV_RESULT_ACCEPTED  # 0
RESULT_TEMPORARILY_REJECTED: int = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED  # 1
RESULT_DENIED: int = mavlink2.MAV_RESULT_DENIED  # 2
RESULT_UNSUPPORTED: int = mavlink2.MAV_RESULT_UNSUPPORTED  # 3
#: COMPONENT_ARM_DISARM param2 that forces arming/disarming (skips checks), as PX4.
FORCE_MAGIC = 21196

LANDED_ON_GROUND: int = mavlink2.MAV_LANDED_STATE_ON_GROUND  # 1
LANDED_IN_AIR: int = mavlink2.MAV_LANDED_STATE_IN_AIR  # 2
LANDED_TAKEOFF: int = mavlink2.MAV_LANDED_STATE_TAKEOFF  # 3
LANDED_LANDING: int = mavlink2.MAV_LANDED_STATE_LANDING  # 4

SEV_EMERGENCY: int = mavlink2.MAV_SEVERITY_EMERGENCY  # 0
SEV_CRITICAL: int = mavlink2.MAV_SEVERITY_CRITICAL  # 2
SEV_WARNING: int = mavlink2.MAV_SEVERITY_WARNING  # 4
SEV_NOTICE: int = mavlink2.MAV_SEVERITY_NOTICE  # 5
SEV_INFO: int = mavlink2.MAV_SEVERITY_INFO  # 6

MISSION_NO_MISSION: int = mavlink2.MISSION_STATE_NO_MISSION  # 1
MISSION_NOT_STARTED: int = mavlink2.MISSION_STATE_NOT_STARTED  # 2
MISSION_ACTIVE: int = mavlink2.MISSION_STATE_ACTIVE  # 3
MISSION_PAUSED: int = mavlink2.MISSION_STATE_PAUSED  # 4
MISSION_COMPLETE: int = mavlink2.MISSION_STATE_COMPLETE  # 5

# Navigator phases (AutopilotState.phase).
P_IDLE = 0  # on the ground (or disarmed)
P_HOLD = 1  # go to the goal and stay there (Hold, POSCTL, reposition, end of mission)
P_TAKEOFF = 2  # vertical climb to the goal
P_MISSION = 3  # fly to the current mission item's goal, then wait its hold time
P_RTL_CLIMB = 4
P_RTL_RETURN = 5
P_RTL_DESCEND = 6
P_RTL_LOITER = 7
P_LAND = 8  # descend at the goal's horizontal position
P_OFFBOARD = 9

# Heading policy of the auto phases.
YAW_KEEP = 0
YAW_FIXED = 1
YAW_TRAVEL = 2  # face the goal while more than _TRAVEL_YAW_MIN_M away (MPC_YAW_MODE 0)
_TRAVEL_YAW_MIN_M = 2.0

# Control kinds (which loops run).
CTL_OFF = 0  # disarmed: rotors 0
CTL_IDLE = 1  # armed on the ground: rotors at ω_min
CTL_POS = 2  # position (+ velocity, acceleration feedforward) through the whole cascade
CTL_ACC = 3  # acceleration setpoint → thrust and attitude → rates
CTL_ATT = 4  # attitude + thrust → rates
CTL_RATE = 5  # body rates + thrust
CTL_MOTOR = 6  # direct rotor commands

_OFFB_CLIMB_M = 0.3  # an offboard target this far above the ground (or climbing as fast)
_OFFB_CLIMB_ACC_M_S2 = 0.5  # ... or accelerating up this much takes the vehicle off
_HOME_SET_MAX_SPEED_M_S = 0.5


# ---------------------------------------------------------------------------------------------
# Parameters of ours (PX4 names where PX4 has the parameter)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlightParams(ParamGroup):
    """Setpoint limits, land and crash detector numbers not in AutopilotParams/PidGains.

    PX4 defaults (v1.14) where PX4 has the parameter; names marked *ours* do not exist there.
    """

    acc_hor_m_s2: float = param("MPC_ACC_HOR", 3.0, 1.0, 15.0, "m/s^2",
                                "horizontal acceleration of the auto-mode setpoints")
    acc_up_m_s2: float = param("MPC_ACC_UP_MAX", 4.0, 1.0, 15.0, "m/s^2",
                               "upward acceleration of the auto-mode setpoints")
    acc_down_m_s2: float = param("MPC_ACC_DOWN_MAX", 3.0, 1.0, 15.0, "m/s^2",
                                 "downward acceleration of the auto-mode setpoints")
    yaw_rate_auto_deg_s: float = param("MPC_YAWRAUTO_MAX", 45.0, 5.0, 360.0, "deg/s",
                                       "heading rate of the auto-mode setpoints")
    land_alt1_m: float = param("MPC_LAND_ALT1", 10.0, 0.0, 122.0, "m",
                               "above this height Land descends at MPC_Z_V_AUTO_DN")
    land_alt2_m: float = param("MPC_LAND_ALT2", 5.0, 0.0, 122.0, "m",
                               "below this height at MPC_LAND_SPEED (linear in between)")
    alt_acc_rad_m: float = param("NAV_MC_ALT_RAD", 0.8, 0.05, 10.0, "m",
                                 "vertical acceptance radius of mission items")
    tko_acc_m: float = param("NAV_TKO_ACC", 0.1, 0.02, 2.0, "m",
                             "ours: take-off done once this close to its altitude")
    lnd_z_vel_max_m_s: float = param("LNDMC_Z_VEL_MAX", 0.25, 0.05, 2.0, "m/s",
                                     "land detector: max vertical speed")
    lnd_xy_vel_max_m_s: float = param("LNDMC_XY_VEL_MAX", 1.5, 0.1, 5.0, "m/s",
                                      "land detector: max horizontal speed")
    lnd_rot_max_deg_s: float = param("LNDMC_ROT_MAX", 20.0, 1.0, 180.0, "deg/s",
                                     "land detector: max body rate")
    lnd_trig_time_s: float = param("LNDMC_TRIG_TIME", 1.0, 0.1, 10.0, "s",
                                   "land detector: conditions held this long")
    lnd_low_t_thr: float = param("LNDMC_LOW_T_THR", 0.3, 0.05, 0.95, "norm",
                                 "land detector: low thrust, share of [min thrust, hover]")
    tko_height_m: float = param("LNDMC_TKO_HGT", 0.25, 0.05, 5.0, "m",
                                "ours: airborne this high above the ground it stood on")
    fail_roll_deg: float = param("FD_FAIL_R", 60.0, 1.0, 180.0, "deg",
                                 "crash detector: roll limit")
    fail_pitch_deg: float = param("FD_FAIL_P", 60.0, 1.0, 180.0, "deg",
                                  "crash detector: pitch limit")
    fail_ttri_s: float = param("FD_FAIL_R_TTRI", 0.5, 0.02, 5.0, "s",
                               "crash detector: roll/pitch limit exceeded this long (PX4 0.3, "
                               "separate for pitch)")
    impact_dv_m_s: float = param("FD_IMPACT_DV", 3.5, 0.5, 50.0, "m/s",
                                 "ours: impact = descent speed lost this fast ...")
    impact_t_s: float = param("FD_IMPACT_T", 0.2, 0.02, 2.0, "s", "ours: ... within this time")
    impact_vz_m_s: float = param("FD_IMPACT_VZ", 2.0, 0.1, 50.0, "m/s",
                                 "ours: ... from at least this descent speed")
    pos_timeout_s: float = param("COM_POS_TOUT", 0.5, 0.05, 10.0, "s",
                                 "ours: position samples older than this: no position")
    att_timeout_s: float = param("COM_ATT_TOUT", 0.2, 0.01, 10.0, "s",
                                 "ours: attitude/IMU samples older than this: unhealthy")
    arm_pos_std_m: float = param("COM_ARM_POS_STD", 1.0, 0.01, 100.0, "m",
                                 "ours: arming needs the horizontal position σ below this")


# ---------------------------------------------------------------------------------------------
# Events and results
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StatusText:
    """A STATUSTEXT to send: MAV_SEVERITY and text."""

    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class ModeChanged:
    old: FlightMode
    new: FlightMode


@dataclass(frozen=True, slots=True)
class Armed:
    forced: bool


@dataclass(frozen=True, slots=True)
class Disarmed:
    reason: str  # "command", "forced", "landing", "preflight", "crash", "failsafe"


@dataclass(frozen=True, slots=True)
class MissionItemReached:
    seq: int


@dataclass(frozen=True, slots=True)
class MissionCurrentChanged:
    """Current item, mission size and MISSION_STATE (for MISSION_CURRENT on change)."""

    seq: int
    total: int
    mission_state: int


@dataclass(frozen=True, slots=True)
class LandedStateChanged:
    old: int  # MAV_LANDED_STATE
    new: int


@dataclass(frozen=True, slots=True)
class Failsafe:
    kind: str  # "offboard_loss", "geofence", "battery_low", "battery_critical",
    #            "battery_emergency", "crash"
    action: str  # "warning", "hold", "return", "land", "disarm", "none"


@dataclass(frozen=True, slots=True)
class HomeChanged:
    home: GeoPoint


Event = (StatusText | ModeChanged | Armed | Disarmed | MissionItemReached | MissionCurrentChanged
         | LandedStateChanged | Failsafe | HomeChanged)


@dataclass(frozen=True, slots=True)
class CommandResult:
    """Outcome of a command: MAV_RESULT, a readable reason (for STATUSTEXT), and the events the
    command caused (to be sent like those of :meth:`Autopilot.step`)."""

    result: int
    reason: str = ""
    events: tuple[Event, ...] = ()

    @property
    def accepted(self) -> bool:
        return self.result == RESULT_ACCEPTED


# ---------------------------------------------------------------------------------------------
# Offboard setpoints (transport-free)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PositionTarget:
    """SET_POSITION_TARGET_LOCAL_NED: any of position (m), velocity (m/s), acceleration (m/s²),
    all NED (3,), plus heading (rad) or heading rate (rad/s). None = not set.

    Position → position control with the others as feedforward; velocity without position →
    velocity control; acceleration alone → acceleration control. Heading: ``yaw_rad`` (with
    ``yaw_rate_rad_s`` as feedforward), else the rate alone turns the heading, else it is kept.
    """

    pos_ned_m: Any = None
    vel_ned_m_s: Any = None
    acc_ned_m_s2: Any = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """SET_ATTITUDE_TARGET: attitude ``q_wxyz`` (unit, body→NED) and/or body rates (rad/s, FRD),
    and normalised collective thrust in [0, 1]. With an attitude the rates are feedforward;
    without, the rates are flown. Thrust ``T = thrust_norm · m g / MPC_THR_HOVER`` (N), clipped
    to the vehicle's thrust range: MPC_THR_HOVER gives hover."""

    q_wxyz: Any = None
    body_rates_frd_rad_s: Any = None
    thrust_norm: float = 0.0


@dataclass(frozen=True, slots=True)
class MotorTarget:
    """Direct rotor commands ``controls`` (N,) in [0, 1], airframe rotor order:
    ``ω_i = ω_min + c_i (ω_max − ω_min)``. Flown only in OFFBOARD."""

    controls: Any


_motor_target = builder(MotorTarget)  # every motor-mode setpoint (250 Hz)

OffboardTarget = PositionTarget | AttitudeTarget | MotorTarget


def _vec3(v: Any, name: str) -> Vec3 | None:
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected 3 numbers, got {v!r}") from None
    if a.shape != (3,):
        raise ValueError(f"{name}: expected 3 numbers, got shape {a.shape}")
    x, y, z = a.tolist()
    if not math.isfinite(x + y + z):
        raise ValueError(f"{name}: non-finite value in {a.tolist()}")
    return (x, y, z)


def _opt_scalar(v: Any, name: str) -> float | None:
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name}: non-finite value {v!r}")
    return f


def validate_target(target: OffboardTarget, n_rotors: int) -> OffboardTarget:
    """The target with its vectors as float tuples; ValueError (with the reason) if anything
    is missing, non-finite or out of range: nothing invalid can reach the actuators."""
    if isinstance(target, PositionTarget):
        p = _vec3(target.pos_ned_m, "pos_ned_m")
        v = _vec3(target.vel_ned_m_s, "vel_ned_m_s")
        a = _vec3(target.acc_ned_m_s2, "acc_ned_m_s2")
        if p is None and v is None and a is None:
            raise ValueError("PositionTarget: needs a position, velocity or acceleration")
        return PositionTarget(p, v, a, _opt_scalar(target.yaw_rad, "yaw_rad"),
                              _opt_scalar(target.yaw_rate_rad_s, "yaw_rate_rad_s"))
    if isinstance(target, AttitudeTarget):
        w = _vec3(target.body_rates_frd_rad_s, "body_rates_frd_rad_s")
        q = None
        if target.q_wxyz is not None:
            try:
                qa = np.asarray(target.q_wxyz, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"q_wxyz: expected 4 numbers, got {target.q_wxyz!r}") from None
            if qa.shape != (4,) or not np.all(np.isfinite(qa)):
                raise ValueError(f"q_wxyz: expected 4 finite numbers, got {target.q_wxyz!r}")
            n = float(np.sqrt(qa @ qa))
            if abs(n - 1.0) > 1e-3:
                raise ValueError(f"q_wxyz: not a unit quaternion (|q| = {n:.6f})")
            q = tuple((qa / n).tolist())
        if q is None and w is None:
            raise ValueError("AttitudeTarget: needs an attitude or body rates")
        thr = _opt_scalar(target.thrust_norm, "thrust_norm")
        if thr is None or not 0.0 <= thr <= 1.0:
            raise ValueError(f"thrust_norm = {target.thrust_norm!r}: must be in [0, 1]")
        return AttitudeTarget(q, w, thr)
    if isinstance(target, MotorTarget):
        # plain floats, not a numpy array: this runs for every setpoint (250 Hz), and numpy's
        # per-call overhead on 8 values was most of the plant's setpoint handling
        raw = target.controls
        try:
            c = tuple([float(x) for x in raw])
        except (TypeError, ValueError):
            raise ValueError(f"controls: expected {n_rotors} numbers (one per rotor), got "
                             f"{raw!r}") from None
        if len(c) != n_rotors:
            raise ValueError(f"controls: expected {n_rotors} values (one per rotor), got "
                             f"{len(c)}")
        for x in c:
            if not 0.0 <= x <= 1.0:
                if not all(map(math.isfinite, c)):
                    raise ValueError(f"controls: non-finite value in {list(c)}")
                raise ValueError(f"controls: must be in [0, 1], got {list(c)}")
        return _motor_target(c)
    raise ValueError(f"unknown offboard target {target!r}")


# ---------------------------------------------------------------------------------------------
# State and telemetry
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AutopilotState:
    """Everything the autopilot carries between calls (immutable; build with
    :meth:`Autopilot.init`). Vectors are float tuples, NED/FRD, SI units."""

    # -- time and estimation
    time_s: float = NAN  # time of the last step
    boot_time_s: float = 0.0
    ekf: EkfState | None = None
    estimate: StateEstimate | None = None
    init_att: AttitudeSample | None = None  # latest samples until the EKF is initialised
    init_pos: PositionSample | None = None
    last_att_s: float = -INF  # sample time of the newest attitude / position / IMU sample
    last_pos_s: float = -INF
    last_imu_s: float = -INF
    # -- commander
    armed: bool = False
    armed_time_s: float = NAN
    mode: FlightMode = FlightMode.AUTO_LOITER
    landed: bool = True
    landed_state: int = LANDED_ON_GROUND
    ground_z_m: float = NAN  # estimated z of the ground last stood on
    landed_since_s: float = NAN
    land_cand_s: float = NAN  # since when the landed conditions hold
    contact_s: float = NAN  # since when Land's descent is stopped (ground contact)
    took_off: bool = False  # airborne since arming
    home: GeoPoint = PX4_SITL_HOME
    home_ned_m: Vec3 = ZERO3
    home_set: bool = False
    fs_offboard: bool = False  # offboard-loss failsafe taken
    fs_pending_mode: FlightMode | None = None  # COM_FAIL_ACT_T: action after the Hold
    fs_pending_kind: str = ""  # the failsafe that set it (Failsafe.kind)
    fs_action_at_s: float = NAN  # when the pending action is taken
    fs_acting: bool = False  # the current mode is a failsafe's Return/Land (no more delays)
    fs_fence: bool = False  # outside the fence (breach reported)
    bat_level: int = 0  # battery warning level reported
    crashed: bool = False
    tilt_since_s: float = NAN
    vz_peak_m_s: float = 0.0
    vz_peak_s: float = -INF
    # -- navigator
    phase: int = P_IDLE
    phase_t0_s: float = 0.0
    goal_ned_m: Vec3 = ZERO3
    yaw_mode: int = YAW_KEEP
    goal_yaw_rad: float = 0.0
    sp_pos: Vec3 = ZERO3  # smoothed position setpoint of the auto phases
    sp_vel: Vec3 = ZERO3
    sp_yaw: float = 0.0
    hold_until_s: float = NAN
    speed_xy_m_s: float = NAN  # DO_CHANGE_SPEED overrides (NaN = parameter default)
    speed_up_m_s: float = NAN
    speed_dn_m_s: float = NAN
    # -- mission and fence
    mission: Mission = Mission(MISSION_TYPE_MISSION)
    mission_seq: int = 0
    mission_state: int = MISSION_NO_MISSION
    fence: Mission = Mission(MISSION_TYPE_FENCE)
    fence_shapes: tuple[FenceShape, ...] = ()
    # -- offboard input
    ob_target: OffboardTarget | None = None
    ob_last_s: float = -INF
    ob_prev_s: float = -INF
    # -- control
    pid: PidState = PidState()
    ctl_kind: int = CTL_OFF
    rotor_cmd_rad_s: tuple[float, ...] = ()
    thrust_cmd_n: float = 0.0
    q_sp_wxyz: tuple[float, float, float, float] | None = None  # attitude loop's setpoint
    # -- battery
    battery: BatteryState = BatteryState()


_FIELDS = tuple(f.name for f in fields(AutopilotState))
# Per-step scratch values of _Work (not part of the state).
_SCRATCH = ("events", "p", "v", "eul", "om", "meas_vz", "meas_vz_t", "req_kind", "req_p",
            "req_v", "req_a", "req_yaw", "req_yaw_rate", "req_q", "req_rates", "req_thrust",
            "req_omega")


@dataclass(frozen=True, slots=True)
class EkfAhead:
    """An EKF step made ahead of :meth:`Autopilot.step` (:meth:`Autopilot.estimate_ahead`):
    its inputs, compared by identity when it is taken, and its result."""

    ekf: EkfState
    measurements: Sequence[Measurement]
    t_s: float
    config: EkfConfig
    result: tuple[EkfState, StateEstimate]


class _Work:
    """Mutable copy of an AutopilotState used inside one call (the input stays untouched).

    ``_copy_in``/``freeze`` are generated (as dataclasses generates ``__init__``): a
    getattr/setattr loop over the 60 fields costs ~10 µs of the step budget, straight-line
    assignments ~2 µs.
    """

    __slots__ = _FIELDS + _SCRATCH

    def __init__(self, st: AutopilotState) -> None:
        _copy_in(self, st)
        self.events: list[Event] = []
        self.req_kind = CTL_OFF
        self.p = self.v = self.eul = self.om = ZERO3
        self.meas_vz = self.meas_vz_t = NAN

    def freeze(self) -> AutopilotState:
        return _freeze(self)


# AutopilotState(...) without the frozen __init__'s ~6 µs (companion/frozen.py): twice a step
_build_state = builder(AutopilotState)


def _generate_copiers() -> tuple[Any, Any]:
    src = ("def _copy_in(w, st):\n" + "".join(f"    w.{n} = st.{n}\n" for n in _FIELDS)
           + "def _freeze(w):\n    return AutopilotState("
           + ", ".join(f"w.{n}" for n in _FIELDS) + ")\n")
    ns: dict[str, Any] = {"AutopilotState": _build_state}
    exec(compile(src, "<autopilot-state-copy>", "exec"), ns)  # noqa: S102 - fixed source
    return ns["_copy_in"], ns["_freeze"]


_copy_in, _freeze = _generate_copiers()


def _generate_offboard_setter() -> Any:
    """``replace(st, ob_target=…, ob_prev_s=…, ob_last_s=…)`` as straight-line code: the
    generic replace of 60 fields costs ~20 µs per setpoint, this ~3 µs."""
    changed = ("ob_target", "ob_prev_s", "ob_last_s")
    src = ("def _set_ob(st, ob_target, ob_prev_s, ob_last_s):\n    return AutopilotState("
           + ", ".join(n if n in changed else f"st.{n}" for n in _FIELDS) + ")\n")
    ns: dict[str, Any] = {"AutopilotState": _build_state}
    exec(compile(src, "<autopilot-state-set-ob>", "exec"), ns)  # noqa: S102 - fixed source
    return ns["_set_ob"]


_set_ob = _generate_offboard_setter()


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Snapshot for HEARTBEAT, SYS_STATUS, ATTITUDE(_QUATERNION), LOCAL/GLOBAL_POSITION, VFR_HUD,
    BATTERY_STATUS, EXTENDED_SYS_STATE, HOME_POSITION, MISSION_CURRENT and SERVO_OUTPUT_RAW.

    Kinematics come from the EKF estimate (zeros and ``estimate_valid`` False before it
    exists). ``battery_remaining`` 0..1; ``rotor_controls`` the commands normalised to
    [0, 1] over [ω_min, ω_max] (SERVO_OUTPUT_RAW: 1000 + 1000 c µs); ``heading_deg`` 0..360.
    """

    time_boot_s: float
    estimate_valid: bool
    pos_ned_m: np.ndarray  # (3,)
    vel_ned_m_s: np.ndarray  # (3,)
    euler_rad: np.ndarray  # (3,)
    q_wxyz: np.ndarray  # (4,)
    omega_frd_rad_s: np.ndarray  # (3,)
    position: GeoPoint
    relative_alt_m: float  # above home
    home: GeoPoint
    home_ned_m: np.ndarray  # (3,)
    home_valid: bool
    armed: bool
    mode: FlightMode
    custom_mode: int
    base_mode: int
    system_status: int  # MAV_STATE
    landed_state: int  # MAV_LANDED_STATE
    battery_voltage_v: float
    battery_current_a: float
    battery_remaining: float
    battery_consumed_mah: float
    battery_warning: int  # 0 none, 1 low, 2 critical, 3 emergency
    mission_seq: int
    mission_total: int
    mission_state: int  # MISSION_STATE
    prearm_ok: bool
    prearm_reason: str
    gyro_ok: bool
    accel_ok: bool
    mag_ok: bool
    gps_ok: bool
    ekf_ok: bool
    rotor_omega_rad_s: np.ndarray  # (N,) commanded
    rotor_controls: np.ndarray  # (N,) in [0, 1]
    thrust_n: float  # commanded collective
    throttle: float  # thrust / maximum thrust
    ground_speed_m_s: float
    heading_deg: float
    climb_rate_m_s: float  # positive up
    offboard_lost: bool
    geofence_breached: bool
    crashed: bool
    q_sp_wxyz: np.ndarray | None = None  # (4,) the attitude loop's setpoint (None: rate/off)


def _t3(a: np.ndarray) -> Vec3:
    x, y, z = a.tolist()
    return (x, y, z)


# ---------------------------------------------------------------------------------------------
# The autopilot
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Autopilot:
    """Configuration of the emulated autopilot and its pure methods (module docstring).

    Change parameters with :meth:`with_groups` (or ``dataclasses.replace``): the derived
    constants are rebuilt; existing states stay valid for the same airframe.
    """

    airframe: Airframe
    ekf_config: EkfConfig = field(default_factory=EkfConfig)
    gains: PidGains = field(default_factory=PidGains)
    params: AutopilotParams = field(default_factory=AutopilotParams)
    flight: FlightParams = field(default_factory=FlightParams)
    battery_model: BatteryModel = field(default_factory=BatteryModel)
    origin: GeoPoint = PX4_SITL_HOME  # geodetic position of the local NED origin
    actuators: str = "rotors"
    control_dt_s: float = 0.004

    def __post_init__(self) -> None:
        af = self.airframe
        if not (math.isfinite(self.control_dt_s) and 1e-4 <= self.control_dt_s <= 0.1):
            raise ConfigError(f"Autopilot: control_dt_s = {self.control_dt_s!r}: must be in "
                              "[0.0001, 0.1] s")
        veh = vehicle_model(af)
        s = object.__setattr__
        s(self, "_veh", veh)
        s(self, "_alloc", allocator(af, self.actuators))
        s(self, "_proj", MapProjection(self.origin))
        s(self, "_n", af.n_rotors)
        s(self, "_wmin", af.omega_min_rad_s)
        s(self, "_wmax", af.omega_max_rad_s)
        t_min = max(veh.min_thrust_n, self.gains.thr_min * veh.max_thrust_n)
        hover = veh.hover_thrust_n
        s(self, "_hover_n", hover)
        s(self, "_thr_low_n", t_min + self.flight.lnd_low_t_thr * (hover - t_min))
        w_idle = np.full(af.n_rotors, af.omega_min_rad_s)
        s(self, "_idle_cmd", ActuatorCommand(w_idle, self._alloc.wrench_of(w_idle)))
        s(self, "_off_cmd", ActuatorCommand(np.zeros(af.n_rotors),
                                            WrenchCommand(0.0, np.zeros(3))))
        f = self.flight
        s(self, "_fail_r", math.radians(f.fail_roll_deg))
        s(self, "_fail_p", math.radians(f.fail_pitch_deg))
        s(self, "_rot_max", math.radians(f.lnd_rot_max_deg_s))
        s(self, "_yaw_rate_auto", math.radians(f.yaw_rate_auto_deg_s))
        s(self, "_zero3", np.zeros(3))

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def from_scenario(cls, scenario: Scenario, *, gains: PidGains | None = None,
                      params: AutopilotParams | None = None,
                      flight: FlightParams | None = None,
                      battery_model: BatteryModel | None = None,
                      origin: GeoPoint = PX4_SITL_HOME) -> Autopilot:
        """The autopilot of a scenario's vehicle: its airframe, actuators, EKF config and
        control rate. ``gains`` default to PX4's (``PidGains()``), not the scenario's tuned
        baseline: the emulated PX4 starts from its own defaults."""
        return cls(scenario.airframe, scenario.ekf, gains or PidGains(),
                   params or AutopilotParams(), flight or FlightParams(),
                   battery_model or BatteryModel(), origin, scenario.actuators,
                   scenario.control_dt_s)

    def param_groups(self) -> tuple[ParamGroup, ...]:
        """The parameter groups a ground station may read and set (for a ParamTable)."""
        return (self.params, self.gains, self.flight, self.battery_model, self.ekf_config)

    def with_groups(self, groups: Sequence[ParamGroup]) -> Autopilot:
        """Copy with the given parameter groups replacing those of the same type."""
        kw: dict[str, Any] = {}
        for g in groups:
            for name in ("params", "gains", "flight", "battery_model", "ekf_config"):
                if type(g) is type(getattr(self, name)):
                    kw[name] = g
        return replace(self, **kw)

    def init(self, t_s: float = 0.0) -> AutopilotState:
        """Power-on state at ``t_s``: disarmed, Hold, no estimate yet, home = the origin."""
        return AutopilotState(time_s=NAN, boot_time_s=float(t_s),
                              home=self.origin, rotor_cmd_rad_s=(0.0,) * self._n,
                              phase_t0_s=float(t_s),
                              battery=BatteryState(voltage_v=self._bat_v_full()))

    def _bat_v_full(self) -> float:
        p = self.params
        return p.bat_n_cells * (p.bat_v_empty_v + (p.bat_v_charged_v - p.bat_v_empty_v))

    # =========================================================================================
    # The control step
    # =========================================================================================

    def estimate_ahead(self, state: AutopilotState, measurements: Sequence[Measurement],
                       t_s: float) -> EkfAhead | None:
        """The EKF step that :meth:`step` will make at ``t_s`` with these samples, made now;
        pass it to that :meth:`step` as ``ahead``. The lockstep plant makes it while its peer
        steps: the estimate does not depend on the setpoints the peer sends, only the
        control does. ``step`` takes it only if the filter, the samples (the same list), the
        time and the configuration are still the ones it was made with (else, e.g. after a
        parameter change, it steps the filter itself): the result is the same either way.
        None if there is no filter yet (its start is left to ``step``)."""
        ekf = state.ekf
        t = float(t_s)
        if ekf is None or not math.isfinite(t):
            return None
        t = max(t, ekf.time_s)
        return EkfAhead(ekf, measurements, t, self.ekf_config,
                        ekf_step(ekf, measurements, t, self.ekf_config))

    def step(self, state: AutopilotState, measurements: Sequence[Measurement],
             t_s: float, *, ahead: EkfAhead | None = None
             ) -> tuple[AutopilotState, ActuatorCommand, list[Event]]:
        """One control step at ``t_s`` with the samples released since the last step
        (``ahead``: its EKF step made beforehand, see :meth:`estimate_ahead`).

        Returns the new state, the rotor command to hold until the next step, and the events.
        Raises ValueError if ``t_s`` is not finite or earlier than the last step.
        """
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"Autopilot.step: t_s = {t_s!r} is not finite")
        if t < state.time_s - 1e-9:
            raise ValueError(f"Autopilot.step: t_s = {t} is before the last step "
                             f"{state.time_s}")
        w = _Work(state)
        self._estimate(w, measurements, t, ahead)
        est = w.estimate
        w.req_kind = CTL_IDLE if w.armed else CTL_OFF
        if est is not None:
            w.p, w.v = _t3(est.pos_ned_m), _t3(est.vel_ned_m_s)
            w.eul, w.om = _t3(est.euler_rad), _t3(est.omega_frd_rad_s)
            if not w.home_set and not w.armed:
                self._maybe_set_home(w, t)
            self._land_detector(w, t)
            if w.armed:
                self._crash_detector(w, t)
            if w.armed:
                self._auto_disarm(w, t)
            self._battery_checks(w, t)
            if w.armed:
                self._failsafes(w, t)
            self._navigate(w, t)
            self._update_landed_state(w)
        cmd = self._control(w, est)
        self._battery_update(w, t, state.time_s)
        w.time_s = t
        return w.freeze(), cmd, w.events

    # -- estimation ---------------------------------------------------------------------------

    def _estimate(self, w: _Work, ms: Sequence[Measurement], t: float,
                  ahead: EkfAhead | None = None) -> None:
        for m in ms:
            if isinstance(m, ImuSample):
                if m.time_s > w.last_imu_s:
                    w.last_imu_s = m.time_s
            elif isinstance(m, AttitudeSample):
                if m.time_s > w.last_att_s:
                    w.last_att_s = m.time_s
                if w.ekf is None:
                    w.init_att = m
            elif isinstance(m, PositionSample):
                if m.time_s > w.last_pos_s:
                    w.last_pos_s = m.time_s
                    w.meas_vz, w.meas_vz_t = float(m.vel_ned_m_s[2]), m.time_s
                if w.ekf is None:
                    w.init_pos = m
        if w.ekf is None:
            if w.init_att is None or w.init_pos is None:
                return
            try:
                ekf = ekf_init(self.ekf_config, w.init_att, w.init_pos)
            except ValueError:
                return  # an absurd first sample: wait for the next pair
            t0 = ekf.time_s
            ms = [m for m in ms if m.time_s > t0]
            w.init_att = w.init_pos = None
            w.ekf = ekf
        t = max(t, w.ekf.time_s)
        if (ahead is not None and ahead.ekf is w.ekf and ahead.measurements is ms
                and ahead.t_s == t and ahead.config is self.ekf_config):
            w.ekf, w.estimate = ahead.result
        else:
            w.ekf, w.estimate = ekf_step(w.ekf, ms, t, self.ekf_config)

    def _att_ok(self, st: AutopilotState | _Work, t: float) -> bool:
        return t - st.last_att_s <= self.flight.att_timeout_s

    def _imu_ok(self, st: AutopilotState | _Work, t: float) -> bool:
        return t - st.last_imu_s <= self.flight.att_timeout_s

    def _pos_ok(self, st: AutopilotState | _Work, t: float) -> bool:
        if st.ekf is None or t - st.last_pos_s > self.flight.pos_timeout_s:
            return False
        p = st.ekf.P
        # on the variance: a diverged filter's covariance can be negative or NaN (not OK)
        var = float(p[0, 0] + p[1, 1])
        return 0.0 <= var < self.flight.arm_pos_std_m ** 2

    def _maybe_set_home(self, w: _Work, t: float) -> None:
        vx, vy, vz = w.v
        if (self._pos_ok(w, t)
                and vx * vx + vy * vy + vz * vz < _HOME_SET_MAX_SPEED_M_S**2):
            self._set_home(w)

    def _set_home(self, w: _Work) -> None:
        w.home_ned_m = w.p
        w.home = self._proj.to_geo(w.p)
        w.home_set = True
        w.events.append(HomeChanged(w.home))

    # -- commander: land and crash detection, auto-disarm, failsafes -------------------------

    def _land_detector(self, w: _Work, t: float) -> None:
        f = self.flight
        z = w.p[2]
        if not w.armed:
            landed = True
        elif w.landed:
            landed = not (w.ground_z_m - z > f.tko_height_m)
        else:
            vx, vy, vz = w.v
            ox, oy, oz = w.om
            cand = (w.thrust_cmd_n < self._thr_low_n and abs(vz) < f.lnd_z_vel_max_m_s
                    and vx * vx + vy * vy < f.lnd_xy_vel_max_m_s**2
                    and ox * ox + oy * oy + oz * oz < self._rot_max**2)
            if cand:
                if w.land_cand_s != w.land_cand_s:  # NaN: conditions just started to hold
                    w.land_cand_s = t
                landed = t - w.land_cand_s >= f.lnd_trig_time_s
            else:
                w.land_cand_s = NAN
                landed = False
        if landed:
            g = w.ground_z_m
            # The ground under the vehicle: follow the estimate slowly (noise) while at rest.
            if g != g or not w.landed:
                w.ground_z_m = z
            elif abs(w.v[2]) < 0.1:
                w.ground_z_m = g + 0.01 * (z - g)
        if landed == w.landed:
            return
        w.landed = landed
        w.land_cand_s = NAN
        if landed:
            w.landed_since_s = t
            w.ground_z_m = z
            self._on_touchdown(w, t)
        else:
            w.took_off = True

    def _on_touchdown(self, w: _Work, t: float) -> None:
        if w.mode is FlightMode.AUTO_MISSION and w.phase == P_LAND:
            w.events.append(MissionItemReached(w.mission_seq))
            self._set_progress(w, w.mission_seq, MISSION_COMPLETE)
        if w.armed:
            w.events.append(StatusText(SEV_INFO, "Landing detected"))
        w.phase = P_IDLE
        w.phase_t0_s = t

    def _update_landed_state(self, w: _Work) -> None:
        if w.landed:
            ls = LANDED_ON_GROUND
        elif w.mode is FlightMode.AUTO_TAKEOFF or w.phase == P_TAKEOFF:
            ls = LANDED_TAKEOFF
        elif w.phase == P_LAND:
            ls = LANDED_LANDING
        else:
            ls = LANDED_IN_AIR
        if ls != w.landed_state:
            w.events.append(LandedStateChanged(w.landed_state, ls))
            w.landed_state = ls

    def _crash_detector(self, w: _Work, t: float) -> None:
        if w.landed:
            w.tilt_since_s = NAN
            w.vz_peak_m_s, w.vz_peak_s = 0.0, -INF
            return
        f = self.flight
        roll, pitch, _ = w.eul
        if abs(roll) > self._fail_r or abs(pitch) > self._fail_p:
            if w.tilt_since_s != w.tilt_since_s:
                w.tilt_since_s = t
            elif t - w.tilt_since_s >= f.fail_ttri_s:
                self._crash(w, t, f"attitude failure (roll {math.degrees(roll):.0f}°, pitch "
                                  f"{math.degrees(pitch):.0f}°)")
                return
        else:
            w.tilt_since_s = NAN
        # Impact: on the position stream's own vertical velocity. A crash stops the vehicle
        # faster than any thrust can, so the EKF (which trusts its accelerometer model)
        # takes a second to follow; the measured velocity shows it at once.
        vz, ts = w.meas_vz, w.meas_vz_t
        if vz != vz:
            return
        if vz >= w.vz_peak_m_s or ts - w.vz_peak_s > f.impact_t_s:
            w.vz_peak_m_s, w.vz_peak_s = vz, ts
        elif w.vz_peak_m_s > f.impact_vz_m_s and w.vz_peak_m_s - vz > f.impact_dv_m_s:
            self._crash(w, t, f"impact (descent {w.vz_peak_m_s:.1f} m/s stopped)")

    def _crash(self, w: _Work, t: float, why: str) -> None:
        w.crashed = True
        w.events.append(StatusText(SEV_EMERGENCY, f"crash detected: {why}"))
        w.events.append(Failsafe("crash", "disarm"))
        self._do_disarm(w, t, "crash", "Disarmed: crash detected")

    def _auto_disarm(self, w: _Work, t: float) -> None:
        if not w.landed:
            return
        p = self.params
        if w.took_off:
            if p.disarm_land_s > 0.0 and t - w.landed_since_s >= p.disarm_land_s:
                self._do_disarm(w, t, "landing", "Disarmed by landing")
        elif p.disarm_prflt_s > 0.0 and t - w.armed_time_s >= p.disarm_prflt_s:
            self._do_disarm(w, t, "preflight", "Disarmed by auto preflight disarming")

    def _do_disarm(self, w: _Work, t: float, reason: str, text: str) -> None:
        w.armed = False
        w.fs_pending_mode, w.fs_pending_kind, w.fs_action_at_s = None, "", NAN
        w.fs_acting = False
        w.landed = True
        w.land_cand_s = NAN
        w.landed_since_s = t
        w.phase = P_IDLE
        w.phase_t0_s = t
        w.req_kind = CTL_OFF
        w.speed_xy_m_s = w.speed_up_m_s = w.speed_dn_m_s = NAN
        if w.mission_state == MISSION_ACTIVE:
            self._set_progress(w, w.mission_seq, MISSION_PAUSED)
        w.events.append(Disarmed(reason))
        w.events.append(StatusText(SEV_INFO, text))

    def _battery_checks(self, w: _Work, t: float) -> None:
        p = self.params
        level = warning_level(w.battery.soc, p) if p.bat_capacity_mah > 0.0 else 0
        if level <= w.bat_level:
            return
        w.bat_level = level
        in_air = w.armed and not w.landed
        act = p.low_bat_act
        if level == LEVEL_LOW:
            w.events.append(StatusText(SEV_WARNING, "Low battery level! Return advised"))
            w.events.append(Failsafe("battery_low", "warning"))
            return
        mode = None
        if in_air and act in (2, 3):
            mode = (FlightMode.AUTO_RTL if act == 3 and level == LEVEL_CRITICAL
                    else FlightMode.AUTO_LAND)
        kind = "battery_critical" if level == LEVEL_CRITICAL else "battery_emergency"
        if level == LEVEL_CRITICAL:
            text = "Critical battery level!" + {None: " Land now",
                                                 FlightMode.AUTO_RTL: " Executing RTL",
                                                 FlightMode.AUTO_LAND: " Landing"}[mode]
            sev = SEV_CRITICAL
        else:
            text = "Dangerous battery level!" + (" Landing immediately" if mode else " Land now")
            sev = SEV_EMERGENCY
        w.events.append(StatusText(sev, text))
        if mode is not None and w.mode is not mode and w.mode is not FlightMode.AUTO_LAND:
            self._failsafe_action(w, t, kind, mode, delayed=True)
        else:
            w.events.append(Failsafe(kind, _ACTION_NAMES[mode]))

    def _failsafes(self, w: _Work, t: float) -> None:
        p = self.params
        # A delayed action (COM_FAIL_ACT_T) whose Hold is over.
        if w.fs_pending_mode is not None and t >= w.fs_action_at_s:
            mode, kind = w.fs_pending_mode, w.fs_pending_kind
            w.events.append(StatusText(SEV_WARNING, f"Failsafe: {_CAUSE_TEXT.get(kind, kind)}, "
                                                    f"switching to {_MODE_NAMES[mode]}"))
            w.events.append(Failsafe(kind, _ACTION_NAMES[mode]))
            self._switch_mode(w, mode, t)
            w.fs_acting = True
        # Offboard loss.
        if w.mode is FlightMode.OFFBOARD and t - w.ob_last_s > p.of_loss_t_s:
            w.fs_offboard = True
            act = p.obl_rc_act
            if act in _OBL_NEEDS_RC:
                # Position/Altitude/Stabilized need RC; there is none: manual-control loss.
                mode, delayed = _RCL_ACTION.get(p.rcl_act, FlightMode.AUTO_LOITER), True
            else:
                mode, delayed = _OBL_ACTION.get(act, FlightMode.AUTO_LOITER), False
            if mode is None:
                w.events.append(StatusText(SEV_CRITICAL, "Offboard lost: disarming"))
                w.events.append(Failsafe("offboard_loss", "disarm"))
                self._do_disarm(w, t, "failsafe", "Disarmed: offboard lost")
                return
            self._failsafe_action(w, t, "offboard_loss", mode, delayed)
        # Geofence.
        if w.landed:
            return
        why = fence_violation(w.fence_shapes, w.p, w.home_ned_m, p.gf_max_hor_dist_m,
                              p.gf_max_ver_dist_m)
        if why is None:
            w.fs_fence = False
            return
        if w.fs_fence:
            return
        w.fs_fence = True
        act = p.gf_action
        if act == 0:
            return
        w.events.append(StatusText(SEV_CRITICAL if act > 1 else SEV_WARNING,
                                   f"Geofence breached: {why}"))
        if act == 4:
            w.events.append(Failsafe("geofence", "disarm"))
            self._do_disarm(w, t, "failsafe", "Disarmed: geofence termination")
            return
        mode = _GF_ACTION.get(act)
        if mode is not None and w.mode is not mode and w.mode is not FlightMode.AUTO_LAND:
            self._failsafe_action(w, t, "geofence", mode, delayed=True)
        else:
            w.events.append(Failsafe("geofence", _ACTION_NAMES[mode]))

    def _failsafe_action(self, w: _Work, t: float, kind: str, mode: FlightMode,
                         delayed: bool) -> None:
        """Take failsafe ``mode`` (Hold, Return or Land) for ``kind``; with ``delayed`` a
        Return/Land is preceded by Hold for COM_FAIL_ACT_T (PX4: only if > 0.1 s, and not
        when already in a failsafe's Return/Land)."""
        delay = self.params.fail_act_t_s
        cause = _CAUSE_TEXT.get(kind, kind)
        name = _MODE_NAMES[mode]
        if w.fs_pending_mode is not None:
            # Already holding for another failsafe: keep its deadline, take the worse action.
            if _SEVERITY[mode] > _SEVERITY[w.fs_pending_mode]:
                w.fs_pending_mode, w.fs_pending_kind = mode, kind
            w.events.append(StatusText(SEV_WARNING, f"{cause}: switching to "
                                       f"{_MODE_NAMES[w.fs_pending_mode]} in "
                                       f"{max(w.fs_action_at_s - t, 0.0):.0f} seconds"))
            w.events.append(Failsafe(kind, "hold"))
            return
        if (delayed and mode is not FlightMode.AUTO_LOITER and delay > _FAIL_ACT_T_MIN_S
                and not w.fs_acting):
            w.events.append(StatusText(SEV_CRITICAL, f"Failsafe activated: entering Hold for "
                                                     f"{delay:.0f} seconds"))
            w.events.append(StatusText(SEV_WARNING, f"{cause}: switching to {name} in "
                                                    f"{delay:.0f} seconds"))
            w.events.append(Failsafe(kind, "hold"))
            self._switch_mode(w, FlightMode.AUTO_LOITER, t)
            w.fs_pending_mode, w.fs_pending_kind, w.fs_action_at_s = mode, kind, t + delay
            return
        w.events.append(StatusText(SEV_WARNING, f"Failsafe: {cause}, switching to {name}"))
        w.events.append(Failsafe(kind, _ACTION_NAMES[mode]))
        if w.mode is not mode:
            self._switch_mode(w, mode, t)
        w.fs_acting = mode is not FlightMode.AUTO_LOITER

    # -- navigator ----------------------------------------------------------------------------

    def _switch_mode(self, w: _Work, mode: FlightMode, t: float,
                     goal: Vec3 | None = None) -> None:
        """Enter ``mode`` (setpoints restart from the estimate); emits ModeChanged."""
        old = w.mode
        # Any mode change ends a failsafe's Hold delay (a command: user takeover, as PX4).
        w.fs_pending_mode, w.fs_pending_kind, w.fs_action_at_s = None, "", NAN
        w.fs_acting = False
        if old is FlightMode.AUTO_MISSION and mode is not old and w.mission_state == MISSION_ACTIVE:
            self._set_progress(w, w.mission_seq, MISSION_PAUSED)
        w.mode = mode
        if mode is not old:
            w.events.append(ModeChanged(old, mode))
        self._enter(w, mode, t, goal)

    def _enter(self, w: _Work, mode: FlightMode, t: float, goal: Vec3 | None) -> None:
        est_ok = w.estimate is not None
        if est_ok:
            p, v, yaw = w.p, w.v, w.eul[2]
            w.sp_pos, w.sp_vel, w.sp_yaw = p, v, yaw
        else:
            p = v = ZERO3
        w.yaw_mode = YAW_KEEP
        w.hold_until_s = NAN
        w.phase_t0_s = t
        w.contact_s = NAN
        in_air = w.armed and not w.landed
        f = self.flight
        if mode is FlightMode.OFFBOARD:
            w.phase = P_OFFBOARD
            w.fs_offboard = False
        elif mode is FlightMode.AUTO_TAKEOFF:
            w.phase = P_TAKEOFF
            w.goal_ned_m = goal if goal is not None else (
                p[0], p[1], w.home_ned_m[2] - self.params.takeoff_alt_m)
        elif not in_air:
            w.phase = P_IDLE
            if mode is FlightMode.AUTO_MISSION:
                self._mission_activate(w)
        elif mode is FlightMode.AUTO_MISSION:
            self._mission_activate(w)
            self._mission_start_item(w, t)
        elif mode is FlightMode.AUTO_RTL:
            self._rtl_begin(w, t)
        elif mode is FlightMode.AUTO_LAND:
            w.phase = P_LAND
            sp = stopping_point(p, v, f.acc_hor_m_s2, f.acc_down_m_s2)
            w.goal_ned_m = goal if goal is not None else (sp[0], sp[1], p[2])
        else:  # AUTO_LOITER, POSCTL: hold
            w.phase = P_HOLD
            if goal is not None:
                w.goal_ned_m = goal
                w.yaw_mode = YAW_TRAVEL
            else:
                w.goal_ned_m = stopping_point(p, v, f.acc_hor_m_s2,
                                              f.acc_up_m_s2 if v[2] < 0 else f.acc_down_m_s2)

    def _speeds(self, w: _Work) -> tuple[float, float, float]:
        p, g = self.params, self.gains
        sxy = w.speed_xy_m_s if w.speed_xy_m_s == w.speed_xy_m_s else p.xy_cruise_m_s
        sup = w.speed_up_m_s if w.speed_up_m_s == w.speed_up_m_s else p.z_v_auto_up_m_s
        sdn = w.speed_dn_m_s if w.speed_dn_m_s == w.speed_dn_m_s else p.z_v_auto_dn_m_s
        return (min(sxy, g.xy_vel_max_m_s), min(sup, g.z_vel_max_up_m_s),
                min(sdn, g.z_vel_max_dn_m_s))

    def _fly_to_goal(self, w: _Work, dt: float, v_up: float | None = None) -> bool:
        """Advance the smoothed setpoint towards the goal; request position control."""
        f = self.flight
        vxy, vup, vdn = self._speeds(w)
        if v_up is not None:
            vup = v_up
        a_z = f.acc_up_m_s2 if w.goal_ned_m[2] < w.sp_pos[2] else f.acc_down_m_s2
        v0 = w.sp_vel
        w.sp_pos, w.sp_vel, arrived = traj_step(w.sp_pos, v0, w.goal_ned_m, vxy, vup, vdn,
                                                f.acc_hor_m_s2, a_z, dt)
        self._auto_yaw(w, dt)
        w.req_kind = CTL_POS
        v1 = w.sp_vel
        # The setpoint's acceleration as feedforward (PX4's trajectory feeds it too).
        w.req_p, w.req_v = w.sp_pos, v1
        w.req_a = ((v1[0] - v0[0]) / dt, (v1[1] - v0[1]) / dt, (v1[2] - v0[2]) / dt)
        return arrived

    def _auto_yaw(self, w: _Work, dt: float) -> None:
        target = w.sp_yaw
        if w.yaw_mode == YAW_FIXED:
            target = w.goal_yaw_rad
        elif w.yaw_mode == YAW_TRAVEL:
            dn, de = w.goal_ned_m[0] - w.p[0], w.goal_ned_m[1] - w.p[1]
            if dn * dn + de * de > _TRAVEL_YAW_MIN_M**2:
                target = math.atan2(de, dn)
        w.sp_yaw, rate = yaw_step(w.sp_yaw, target, self._yaw_rate_auto, dt)
        w.req_yaw, w.req_yaw_rate = w.sp_yaw, rate

    def _horizontal_dist(self, w: _Work) -> float:
        return math.hypot(w.goal_ned_m[0] - w.p[0], w.goal_ned_m[1] - w.p[1])

    def _navigate(self, w: _Work, t: float) -> None:
        dt = self.control_dt_s
        if not w.armed:
            w.sp_pos, w.sp_vel, w.sp_yaw = w.p, ZERO3, w.eul[2]
            return
        if w.phase == P_IDLE and w.landed:
            if w.mode is FlightMode.AUTO_MISSION:
                self._mission_ground_start(w, t)
            elif w.mode is FlightMode.AUTO_TAKEOFF:  # armed again in Takeoff: climb
                self._enter(w, FlightMode.AUTO_TAKEOFF, t, None)
        ph = w.phase
        if ph == P_IDLE:
            w.req_kind = CTL_IDLE
            w.sp_pos, w.sp_vel, w.sp_yaw = w.p, ZERO3, w.eul[2]
        elif ph == P_HOLD:
            self._fly_to_goal(w, dt)
        elif ph == P_TAKEOFF:
            arrived = self._fly_to_goal(w, dt, self.params.tko_speed_m_s)
            if arrived and abs(w.p[2] - w.goal_ned_m[2]) < self.flight.tko_acc_m:
                self._takeoff_done(w, t)
        elif ph == P_MISSION:
            self._fly_to_goal(w, dt)
            self._mission_check_item(w, t)
        elif ph in (P_RTL_CLIMB, P_RTL_RETURN, P_RTL_DESCEND, P_RTL_LOITER):
            self._rtl_step(w, t, dt)
        elif ph == P_LAND:
            self._land_step(w, t, dt)
        elif ph == P_OFFBOARD:
            self._offboard_step(w, dt)

    def _takeoff_done(self, w: _Work, t: float) -> None:
        if w.mode is FlightMode.AUTO_MISSION:
            if (w.mission_seq < len(w.mission)
                    and w.mission[w.mission_seq].command == NAV_TAKEOFF):
                self._mission_item_done(w, t)
            else:
                self._mission_start_item(w, t)
            return
        goal, yaw_mode, yaw = w.goal_ned_m, w.yaw_mode, w.goal_yaw_rad
        self._switch_mode(w, FlightMode.AUTO_LOITER, t)
        # Hold where the take-off was going (not the braking point: the setpoint is there).
        w.goal_ned_m, w.yaw_mode, w.goal_yaw_rad = goal, yaw_mode, yaw
        w.sp_pos, w.sp_vel = goal, ZERO3

    def _land_step(self, w: _Work, t: float, dt: float) -> None:
        f, p = self.flight, self.params
        # Ground contact (PX4's land detector stages): the descent has stopped although it is
        # commanded → after a third of LNDMC_TRIG_TIME "maybe landed": idle thrust, so the
        # land detector can confirm (a vehicle still in the air would sink and reset this).
        if (t - w.phase_t0_s > 1.0 and abs(w.v[2]) < f.lnd_z_vel_max_m_s
                and w.thrust_cmd_n < self._hover_n):
            if w.contact_s != w.contact_s:
                w.contact_s = t
            if t - w.contact_s >= f.lnd_trig_time_s / 3.0:
                w.req_kind = CTL_IDLE
                return
        else:
            w.contact_s = NAN
        h = w.home_ned_m[2] - w.p[2]
        if h <= f.land_alt2_m:
            speed = p.land_speed_m_s
        elif h >= f.land_alt1_m or f.land_alt1_m <= f.land_alt2_m:
            speed = p.z_v_auto_dn_m_s
        else:
            r = (h - f.land_alt2_m) / (f.land_alt1_m - f.land_alt2_m)
            speed = p.land_speed_m_s + r * (p.z_v_auto_dn_m_s - p.land_speed_m_s)
        # Horizontal: smoothed setpoint to the goal; vertical: velocity control (position
        # setpoint on the estimate), as PX4's land.
        z = w.p[2]
        vxy, vup, vdn = self._speeds(w)
        pos, vel, _ = traj_step((w.sp_pos[0], w.sp_pos[1], z), (w.sp_vel[0], w.sp_vel[1], 0.0),
                                (w.goal_ned_m[0], w.goal_ned_m[1], z), vxy, vup, vdn,
                                f.acc_hor_m_s2, f.acc_down_m_s2, dt)
        w.sp_pos, w.sp_vel = (pos[0], pos[1], z), (vel[0], vel[1], speed)
        self._auto_yaw(w, dt)
        w.req_kind = CTL_POS
        w.req_p, w.req_v, w.req_a = w.sp_pos, w.sp_vel, ZERO3

    # -- RTL -----------------------------------------------------------------------------------

    def _rtl_begin(self, w: _Work, t: float) -> None:
        p = self.params
        h_now = w.home_ned_m[2] - w.p[2]
        h_ret = max(h_now, p.rtl_return_alt_m)
        if p.gf_max_ver_dist_m > 0.0:
            h_ret = min(h_ret, max(p.gf_max_ver_dist_m - 1.0, 0.5 * p.gf_max_ver_dist_m))
        f = self.flight
        sp = stopping_point(w.p, w.v, f.acc_hor_m_s2, f.acc_down_m_s2)
        w.phase = P_RTL_CLIMB
        w.phase_t0_s = t
        w.goal_ned_m = (sp[0], sp[1], w.home_ned_m[2] - h_ret)
        w.yaw_mode = YAW_KEEP

    def _rtl_step(self, w: _Work, t: float, dt: float) -> None:
        arrived = self._fly_to_goal(w, dt)
        ph = w.phase
        home = w.home_ned_m
        p = self.params
        if ph == P_RTL_CLIMB:
            if arrived:
                w.phase, w.phase_t0_s = P_RTL_RETURN, t
                w.goal_ned_m = (home[0], home[1], w.goal_ned_m[2])
                w.yaw_mode = YAW_TRAVEL
                w.events.append(StatusText(SEV_INFO, "RTL: return at "
                                           f"{home[2] - w.goal_ned_m[2]:.0f} m above home"))
        elif ph == P_RTL_RETURN:
            if arrived:
                w.phase, w.phase_t0_s = P_RTL_DESCEND, t
                w.goal_ned_m = (home[0], home[1],
                                max(w.goal_ned_m[2], home[2] - p.rtl_descend_alt_m))
                w.yaw_mode = YAW_KEEP
        elif ph == P_RTL_DESCEND:
            if arrived:
                w.phase, w.phase_t0_s = P_RTL_LOITER, t
                w.hold_until_s = t + p.rtl_land_delay_s if p.rtl_land_delay_s >= 0.0 else INF
        elif ph == P_RTL_LOITER and t >= w.hold_until_s:
            w.phase, w.phase_t0_s, w.contact_s = P_LAND, t, NAN
            w.goal_ned_m = (home[0], home[1], w.goal_ned_m[2])
            w.events.append(StatusText(SEV_INFO, "RTL: landing"))

    # -- mission ------------------------------------------------------------------------------

    def _set_progress(self, w: _Work, seq: int, mission_state: int) -> None:
        if seq != w.mission_seq or mission_state != w.mission_state:
            w.mission_seq, w.mission_state = seq, mission_state
            w.events.append(MissionCurrentChanged(seq, len(w.mission), mission_state))

    def _mission_activate(self, w: _Work) -> None:
        seq = w.mission_seq
        if w.mission_state == MISSION_COMPLETE or seq >= len(w.mission):
            seq = 0  # a finished mission starts again from the beginning
        self._set_progress(w, seq, MISSION_ACTIVE)

    def _mission_ground_start(self, w: _Work, t: float) -> None:
        """Armed on the ground in AUTO_MISSION: take off first (to the take-off item's
        altitude, or max(MIS_TAKEOFF_ALT, the first item's altitude)). A finished mission
        stays finished (re-select the mode to fly it again)."""
        if w.mission_state == MISSION_COMPLETE or w.mission_seq >= len(w.mission):
            return
        self._set_progress(w, w.mission_seq, MISSION_ACTIVE)
        item = w.mission[w.mission_seq]
        home_z = w.home_ned_m[2]
        z = home_z - self.params.takeoff_alt_m
        if item.command in (NAV_TAKEOFF, NAV_WAYPOINT, NAV_LOITER_TIME):
            zi = self._item_goal(w, item)[2]
            z = zi if item.command == NAV_TAKEOFF else min(z, zi)
        w.phase, w.phase_t0_s = P_TAKEOFF, t
        w.goal_ned_m = (w.p[0], w.p[1], min(z, home_z - self.flight.tko_height_m - 0.5))
        w.yaw_mode = YAW_KEEP
        w.sp_pos, w.sp_vel, w.sp_yaw = w.p, ZERO3, w.eul[2]

    def _item_goal(self, w: _Work, item: MissionItem) -> Vec3:
        return item_position(item, self._proj, w.home.alt_amsl_m, w.sp_pos)

    def _mission_start_item(self, w: _Work, t: float) -> None:
        """Fly the current item; non-positional items are done at once."""
        while True:
            seq = w.mission_seq
            if seq >= len(w.mission):
                self._mission_finished(w, t)
                return
            item = w.mission[seq]
            cmd = item.command
            w.hold_until_s = NAN
            w.phase_t0_s = t
            if cmd in (NAV_WAYPOINT, NAV_LOITER_TIME):
                w.phase = P_MISSION
                w.goal_ned_m = self._item_goal(w, item)
                yaw = item.param4
                if cmd == NAV_WAYPOINT and math.isfinite(yaw):
                    w.yaw_mode, w.goal_yaw_rad = YAW_FIXED, wrap_pi(math.radians(yaw))
                else:
                    w.yaw_mode = YAW_TRAVEL
                return
            if cmd == NAV_TAKEOFF:
                goal = self._item_goal(w, item)
                if w.p[2] <= goal[2]:  # already higher than the take-off altitude
                    w.events.append(MissionItemReached(seq))
                    self._set_progress(w, seq + 1, MISSION_ACTIVE)
                    continue
                w.phase = P_TAKEOFF
                w.goal_ned_m = (w.sp_pos[0], w.sp_pos[1], goal[2])
                w.yaw_mode = YAW_KEEP
                return
            if cmd == NAV_LAND:
                goal = self._item_goal(w, item)
                w.phase = P_MISSION  # fly to the point at the current altitude, then land
                w.goal_ned_m = (goal[0], goal[1], w.sp_pos[2])
                w.yaw_mode = YAW_TRAVEL
                return
            if cmd == NAV_RETURN_TO_LAUNCH:
                w.events.append(MissionItemReached(seq))
                self._set_progress(w, seq, MISSION_COMPLETE)
                w.mode, old = FlightMode.AUTO_RTL, w.mode
                w.events.append(ModeChanged(old, FlightMode.AUTO_RTL))
                self._rtl_begin(w, t)
                return
            if cmd == DO_CHANGE_SPEED:
                self._apply_speed(w, item.param2, int(item.param1))
            w.events.append(MissionItemReached(seq))
            if seq + 1 >= len(w.mission):
                self._mission_finished(w, t)
                return
            self._set_progress(w, seq + 1, MISSION_ACTIVE)

    def _mission_finished(self, w: _Work, t: float) -> None:
        """End of the mission: hold at the last goal (PX4 loiters at the last waypoint)."""
        self._set_progress(w, min(w.mission_seq, max(len(w.mission) - 1, 0)), MISSION_COMPLETE)
        w.events.append(StatusText(SEV_INFO, "Mission finished, loitering"))
        if w.phase not in (P_MISSION, P_TAKEOFF, P_HOLD):  # no waypoint flown: stop here
            f = self.flight
            w.goal_ned_m = stopping_point(w.p, w.v, f.acc_hor_m_s2, f.acc_down_m_s2)
        w.phase, w.phase_t0_s = P_HOLD, t
        w.yaw_mode = YAW_KEEP

    def _mission_check_item(self, w: _Work, t: float) -> None:
        seq = w.mission_seq
        if seq >= len(w.mission):
            return
        item = w.mission[seq]
        f, p = self.flight, self.params
        if item.command == NAV_LAND:
            if w.sp_pos[:2] == w.goal_ned_m[:2] and w.sp_vel == ZERO3:
                w.phase, w.phase_t0_s, w.contact_s = P_LAND, t, NAN
            return
        if w.hold_until_s != w.hold_until_s:  # not reached yet
            acc = p.acc_rad_m
            if item.command == NAV_WAYPOINT and item.param2 > 0.0:
                acc = float(item.param2)
            if (self._horizontal_dist(w) <= acc
                    and abs(w.p[2] - w.goal_ned_m[2]) <= f.alt_acc_rad_m):
                hold = item.param1 if math.isfinite(item.param1) else 0.0
                w.hold_until_s = t + max(hold, 0.0)
        if t >= w.hold_until_s:
            self._mission_item_done(w, t)

    def _mission_item_done(self, w: _Work, t: float) -> None:
        seq = w.mission_seq
        w.events.append(MissionItemReached(seq))
        if seq + 1 >= len(w.mission):
            self._mission_finished(w, t)
            return
        self._set_progress(w, seq + 1, MISSION_ACTIVE)
        self._mission_start_item(w, t)

    def _apply_speed(self, w: _Work, speed: float, speed_type: int) -> None:
        if not math.isfinite(speed) or speed == -1.0:
            return
        value = NAN if speed == -2.0 else float(speed)
        if speed_type in (0, 1):
            w.speed_xy_m_s = value
        elif speed_type == 2:
            w.speed_up_m_s = value
        elif speed_type == 3:
            w.speed_dn_m_s = value

    # -- offboard -----------------------------------------------------------------------------

    def _offboard_step(self, w: _Work, dt: float) -> None:
        tg = w.ob_target
        if tg is None:
            w.req_kind = CTL_IDLE if w.landed else CTL_POS
            w.req_p, w.req_v, w.req_a = w.sp_pos, ZERO3, ZERO3
            w.req_yaw, w.req_yaw_rate = w.sp_yaw, 0.0
            return
        if isinstance(tg, MotorTarget):
            w.req_kind = CTL_MOTOR
            w.req_omega = tg.controls
            return
        if isinstance(tg, AttitudeTarget):
            w.req_kind = CTL_ATT if tg.q_wxyz is not None else CTL_RATE
            w.req_q, w.req_rates = tg.q_wxyz, tg.body_rates_frd_rad_s
            w.req_thrust = tg.thrust_norm * self._hover_n / self.params.thr_hover
            w.sp_pos, w.sp_vel, w.sp_yaw = w.p, ZERO3, w.eul[2]
            return
        # PositionTarget
        if tg.yaw_rad is not None:
            w.sp_yaw = wrap_pi(tg.yaw_rad)
            rate = tg.yaw_rate_rad_s or 0.0
        elif tg.yaw_rate_rad_s is not None:
            rate = tg.yaw_rate_rad_s
            w.sp_yaw = wrap_pi(w.sp_yaw + rate * dt)
        else:
            rate = 0.0
        w.req_yaw, w.req_yaw_rate = w.sp_yaw, rate
        if w.landed and not self._offboard_wants_air(w, tg):
            w.req_kind = CTL_IDLE
            w.sp_pos = w.p
            return
        if tg.pos_ned_m is None and tg.vel_ned_m_s is None:
            w.req_kind = CTL_ACC
            w.req_a = tg.acc_ned_m_s2
            w.sp_pos, w.sp_vel = w.p, w.v
            return
        w.req_kind = CTL_POS
        w.req_p = tg.pos_ned_m if tg.pos_ned_m is not None else w.p
        w.req_v = tg.vel_ned_m_s if tg.vel_ned_m_s is not None else ZERO3
        w.req_a = tg.acc_ned_m_s2 if tg.acc_ned_m_s2 is not None else ZERO3
        w.sp_pos, w.sp_vel = w.req_p, w.req_v

    def _offboard_wants_air(self, w: _Work, tg: PositionTarget) -> bool:
        if tg.pos_ned_m is not None:
            return tg.pos_ned_m[2] < w.ground_z_m - _OFFB_CLIMB_M
        if tg.vel_ned_m_s is not None:
            return tg.vel_ned_m_s[2] < -_OFFB_CLIMB_M
        return tg.acc_ned_m_s2 is not None and tg.acc_ned_m_s2[2] < -_OFFB_CLIMB_ACC_M_S2

    def _offboard_fresh(self, st: AutopilotState, t: float) -> bool:
        # PX4's offboardCheck: OFFBOARD is available while the last setpoint is younger than
        # COM_OF_LOSS_T (one setpoint suffices; MAVSDK sends one, then DO_SET_MODE at once).
        # The "> 2 Hz" of the docs is what keeps it fresh afterwards.
        return st.ob_target is not None and t - st.ob_last_s <= self.params.of_loss_t_s

    # -- control -------------------------------------------------------------------------------

    def _control(self, w: _Work, est: StateEstimate | None) -> ActuatorCommand:
        kind = w.req_kind
        if kind >= CTL_POS and kind != CTL_MOTOR and est is None:
            kind = CTL_IDLE
        if kind != w.ctl_kind:
            w.pid = PidState()  # fresh integrators when the loops in use change
            w.ctl_kind = kind
        if kind == CTL_OFF:
            cmd = self._off_cmd
        elif kind == CTL_IDLE:
            cmd = self._idle_cmd
        elif kind == CTL_MOTOR:
            # every control step of a motor-mode flight: the speeds on Python floats (the same
            # IEEE operations as wmin + c·span on arrays), one array for the command
            wmin, span = self._wmin, self._wmax - self._wmin
            om = [wmin + x * span for x in w.req_omega]
            omega = np.array(om)
            cmd = build_actuator_command(omega, self._alloc.wrench_of(omega))
        else:
            assert est is not None
            try:
                cmd = self._loops(w, est, kind)
            except (ValueError, ArithmeticError) as exc:  # a non-finite estimate; a division
                # by zero in a loop (e.g. MPC_XY_VEL_MAX = 0): never command it, never crash
                w.events.append(StatusText(SEV_CRITICAL, f"control error: {exc}"))
                w.pid = PidState()
                cmd = self._idle_cmd if w.armed else self._off_cmd
        w.thrust_cmd_n = cmd.wrench.thrust_n
        w.rotor_cmd_rad_s = tuple(cmd.rotor_omega_rad_s.tolist())
        return cmd

    def _loops(self, w: _Work, est: StateEstimate, kind: int) -> ActuatorCommand:
        g, veh, dt = self.gains, self._veh, self.control_dt_s
        pid = w.pid
        if kind == CTL_POS:
            z = self._zero3
            ref = TrajectoryPoint(np.array(w.req_p), np.array(w.req_v), np.array(w.req_a), z,
                                  w.req_yaw, w.req_yaw_rate)
            pid, out = pid_cascade_step(pid, est, ref, dt, g, veh)
            thrust, torque = out.thrust_n, out.torque_frd_nm
            w.q_sp_wxyz = tuple(out.q_sp_wxyz.tolist())
        else:
            q = euler_to_quat(est.euler_rad)
            rates_ff = ZERO3
            if kind == CTL_ACC:
                ts = acceleration_to_thrust(np.array(w.req_a), w.req_yaw, g, veh)
                thrust, q_sp, yaw_rate = ts.thrust_n, ts.q_sp_wxyz, w.req_yaw_rate
            else:
                thrust = min(max(w.req_thrust, veh.min_thrust_n), veh.max_thrust_n)
                q_sp, yaw_rate = w.req_q, 0.0
                if w.req_rates is not None:
                    rates_ff = w.req_rates
            w.q_sp_wxyz = None if kind == CTL_RATE else tuple(float(x) for x in q_sp)
            if kind == CTL_RATE:
                rate_sp = np.array(rates_ff)
            else:
                rate_sp = attitude_step(q, np.asarray(q_sp), g, yaw_rate) + np.array(rates_ff)
            rate_state, rout = rate_step(pid.rate, rate_sp, est.omega_frd_rad_s, dt, g, veh,
                                         pid.torque_saturation)
            pid = PidState(pid.vel, rate_state, pid.torque_saturation)
            torque = rout.torque_frd_nm
        alloc = self._alloc.allocate(thrust, torque)
        ach = alloc.achieved.torque_frd_nm.tolist()
        sat = tuple(1 if r - a > 1e-6 else (-1 if a - r > 1e-6 else 0)
                    for r, a in zip(torque.tolist(), ach, strict=True))
        w.pid = PidState(pid.vel, pid.rate, sat)  # type: ignore[arg-type]
        return ActuatorCommand(alloc.omega_rad_s, alloc.achieved)

    def _battery_update(self, w: _Work, t: float, t_prev: float) -> None:
        dt = t - t_prev if t_prev == t_prev else self.control_dt_s
        if dt <= 0.0:
            return
        power = load_power_w(w.thrust_cmd_n, self._hover_n, w.armed, self.battery_model)
        w.battery = battery_step(w.battery, power, min(dt, 1.0), self.params, self.battery_model)

    # =========================================================================================
    # Commands
    # =========================================================================================

    def prearm_failures(self, state: AutopilotState, t_s: float) -> list[str]:
        """Why arming would be refused now (empty: armable)."""
        out: list[str] = []
        if state.ekf is None:
            out.append("EKF not initialised")
        else:
            if not self._att_ok(state, t_s) or not self._imu_ok(state, t_s):
                out.append("attitude/IMU data missing")
            if not self._pos_ok(state, t_s):
                out.append("no position estimate")
        p = self.params
        if p.bat_capacity_mah > 0.0 and state.battery.soc < p.bat_crit_thr:
            out.append("battery critically low")
        if state.estimate is not None and fence_violation(
                state.fence_shapes, _t3(state.estimate.pos_ned_m), state.home_ned_m,
                p.gf_max_hor_dist_m, p.gf_max_ver_dist_m) is not None:
            out.append("vehicle outside geofence")
        if state.mode is FlightMode.OFFBOARD and not self._offboard_fresh(state, t_s):
            out.append("no offboard setpoints")
        if state.mode is FlightMode.AUTO_MISSION and not len(state.mission):
            out.append("no mission")
        return out

    def arm(self, state: AutopilotState, force: bool = False, *,
            t_s: float) -> tuple[AutopilotState, CommandResult]:
        """COMPONENT_ARM_DISARM param1 = 1 (``force``: param2 = 21196, skips the checks)."""
        if state.armed:
            return state, CommandResult(RESULT_ACCEPTED, "already armed")
        if not force:
            fails = self.prearm_failures(state, t_s)
            if fails:
                text = f"Arming denied: {fails[0]}"
                return state, CommandResult(RESULT_TEMPORARILY_REJECTED, text,
                                            (StatusText(SEV_CRITICAL, text),))
        w = _Work(state)
        w.armed = True
        w.armed_time_s = t_s
        w.took_off = False
        w.landed = True
        w.landed_since_s = t_s
        w.land_cand_s = w.tilt_since_s = NAN
        w.vz_peak_m_s, w.vz_peak_s = 0.0, -INF
        w.crashed = w.fs_offboard = w.fs_fence = False
        w.pid = PidState()
        if state.estimate is not None:
            w.p = _t3(state.estimate.pos_ned_m)
            w.ground_z_m = w.p[2]
            self._set_home(w)
        w.events.append(Armed(force))
        w.events.append(StatusText(SEV_INFO, "Armed by external command"
                                   + (" (forced)" if force else "")))
        return w.freeze(), CommandResult(RESULT_ACCEPTED, "", tuple(w.events))

    def disarm(self, state: AutopilotState, force: bool = False, *,
               t_s: float) -> tuple[AutopilotState, CommandResult]:
        """COMPONENT_ARM_DISARM param1 = 0; refused in the air unless ``force`` (21196)."""
        if not state.armed:
            return state, CommandResult(RESULT_ACCEPTED, "already disarmed")
        if not state.landed and not force:
            text = "Disarming denied: not landed"
            return state, CommandResult(RESULT_DENIED, text, (StatusText(SEV_CRITICAL, text),))
        w = _Work(state)
        self._do_disarm(w, t_s, "forced" if force else "command",
                        "Disarmed by external command" + (" (forced)" if force else ""))
        return w.freeze(), CommandResult(RESULT_ACCEPTED, "", tuple(w.events))

    def _refuse(self, state: AutopilotState, result: int,
                text: str) -> tuple[AutopilotState, CommandResult]:
        return state, CommandResult(result, text, (StatusText(SEV_CRITICAL, text),))

    def _work_for_command(self, state: AutopilotState) -> _Work:
        w = _Work(state)
        if state.estimate is not None:
            est = state.estimate
            w.p, w.v = _t3(est.pos_ned_m), _t3(est.vel_ned_m_s)
            w.eul, w.om = _t3(est.euler_rad), _t3(est.omega_frd_rad_s)
        return w

    def _done(self, w: _Work, reason: str = "") -> tuple[AutopilotState, CommandResult]:
        return w.freeze(), CommandResult(RESULT_ACCEPTED, reason, tuple(w.events))

    def takeoff(self, state: AutopilotState, altitude_amsl_m: float = NAN,
                lat_deg: float = NAN, lon_deg: float = NAN, yaw_deg: float = NAN, *,
                t_s: float) -> tuple[AutopilotState, CommandResult]:
        """NAV_TAKEOFF: climb vertically to ``altitude_amsl_m`` (param7; NaN = MIS_TAKEOFF_ALT
        above home), heading ``yaw_deg`` (param4; NaN = keep), then Hold. ``lat_deg`` and
        ``lon_deg`` are ignored (a multicopter takes off where it stands)."""
        del lat_deg, lon_deg
        if state.estimate is None or not self._pos_ok(state, t_s):
            return self._refuse(state, RESULT_TEMPORARILY_REJECTED,
                                "Takeoff denied: no position estimate")
        if math.isinf(altitude_amsl_m) or math.isinf(yaw_deg):
            return self._refuse(state, RESULT_DENIED, "Takeoff denied: infinite parameter")
        w = self._work_for_command(state)
        home_z = w.home_ned_m[2]
        if altitude_amsl_m != altitude_amsl_m:
            z = home_z - self.params.takeoff_alt_m
        else:
            z = self.origin.alt_amsl_m - altitude_amsl_m
        if home_z - z < self.flight.tko_height_m + 0.5:
            return self._refuse(state, RESULT_DENIED,
                                f"Takeoff denied: altitude {home_z - z:.1f} m above home too low")
        if math.isfinite(yaw_deg):
            w.yaw_mode, w.goal_yaw_rad = YAW_FIXED, wrap_pi(math.radians(yaw_deg))
        in_air = state.armed and not state.landed
        if in_air and w.p[2] <= z:
            w.events.append(StatusText(SEV_INFO, "Already higher than takeoff altitude"))
            self._switch_mode(w, FlightMode.AUTO_LOITER, t_s)
            return self._done(w)
        yaw_mode, yaw = w.yaw_mode, w.goal_yaw_rad
        self._switch_mode(w, FlightMode.AUTO_TAKEOFF, t_s, goal=(w.p[0], w.p[1], z))
        w.yaw_mode, w.goal_yaw_rad = yaw_mode, yaw
        return self._done(w)

    def land(self, state: AutopilotState, lat_deg: float = NAN, lon_deg: float = NAN, *,
             t_s: float) -> tuple[AutopilotState, CommandResult]:
        """NAV_LAND: descend and land at (``lat_deg``, ``lon_deg``), NaN = where it is."""
        if state.estimate is None:
            return self._refuse(state, RESULT_TEMPORARILY_REJECTED,
                                "Land denied: no position estimate")
        w = self._work_for_command(state)
        goal = None
        if math.isfinite(lat_deg) and math.isfinite(lon_deg):
            n, e = self._proj.project(lat_deg, lon_deg)
            goal = (n, e, w.p[2])
        self._switch_mode(w, FlightMode.AUTO_LAND, t_s, goal=goal)
        return self._done(w)

    def set_mode(self, state: AutopilotState, mode: FlightMode, *,
                 t_s: float) -> tuple[AutopilotState, CommandResult]:
        """DO_SET_MODE. Unimplemented modes → DENIED; OFFBOARD without a setpoint younger than
        COM_OF_LOSS_T and modes needing a position without one → TEMPORARILY_REJECTED;
        AUTO_MISSION without a mission → DENIED. The same mode again is accepted as is."""
        if not isinstance(mode, FlightMode):
            raise TypeError(f"set_mode: expected a FlightMode, got {mode!r}")
        name = _MODE_NAMES.get(mode, mode.name)
        if not mode.implemented:
            return self._refuse(state, RESULT_DENIED,
                                f"Switching to {name} is not supported (no RC input)")
        if mode is state.mode and state.fs_pending_mode is None and not (
                mode is FlightMode.AUTO_MISSION and state.mission_state != MISSION_ACTIVE):
            return state, CommandResult(RESULT_ACCEPTED, "already in this mode")
        if mode is FlightMode.OFFBOARD:
            if not self._offboard_fresh(state, t_s):
                return self._refuse(state, RESULT_TEMPORARILY_REJECTED,
                                    "Switching to Offboard is currently not available: no "
                                    "setpoints")
            tg = state.ob_target
            needs_pos = isinstance(tg, PositionTarget)
        else:
            needs_pos = True
        if needs_pos and (state.estimate is None or not self._pos_ok(state, t_s)):
            return self._refuse(state, RESULT_TEMPORARILY_REJECTED,
                                f"Switching to {name} is currently not available: no position")
        if mode is FlightMode.AUTO_MISSION and not len(state.mission):
            return self._refuse(state, RESULT_DENIED, "Mission rejected: no mission")
        w = self._work_for_command(state)
        self._switch_mode(w, mode, t_s)
        return self._done(w)

    def reposition(self, state: AutopilotState, lat_deg: float = NAN, lon_deg: float = NAN,
                   alt_amsl_m: float = NAN, yaw_rad: float = NAN,
                   ground_speed_m_s: float = NAN, *,
                   t_s: float) -> tuple[AutopilotState, CommandResult]:
        """DO_REPOSITION: fly to (lat, lon, alt AMSL) and hold there (AUTO_LOITER); NaN keeps
        the current coordinate; ``yaw_rad`` NaN = face the direction of travel;
        ``ground_speed_m_s`` > 0 sets the speed. Refused on the ground and outside the fence."""
        vals = (lat_deg, lon_deg, alt_amsl_m, yaw_rad, ground_speed_m_s)
        if any(math.isinf(v) for v in vals):
            return self._refuse(state, RESULT_DENIED, "Reposition denied: infinite parameter")
        if not (lat_deg != lat_deg or -90.0 <= lat_deg <= 90.0) \
                or not (lon_deg != lon_deg or -180.0 <= lon_deg <= 180.0):
            return self._refuse(state, RESULT_DENIED, f"Reposition denied: latitude {lat_deg:g}"
                                f" / longitude {lon_deg:g} outside ±90° / ±180°")
        if not state.armed or state.landed or state.estimate is None:
            return self._refuse(state, RESULT_TEMPORARILY_REJECTED,
                                "Reposition denied: not flying")
        w = self._work_for_command(state)
        base = w.goal_ned_m if w.phase == P_HOLD else w.p
        if math.isfinite(lat_deg) and math.isfinite(lon_deg):
            n, e = self._proj.project(lat_deg, lon_deg)
        else:
            n, e = base[0], base[1]
        z = self.origin.alt_amsl_m - alt_amsl_m if math.isfinite(alt_amsl_m) else base[2]
        goal = (n, e, z)
        p = self.params
        why = fence_violation(w.fence_shapes, goal, w.home_ned_m, p.gf_max_hor_dist_m,
                              p.gf_max_ver_dist_m)
        if why is not None:
            return self._refuse(state, RESULT_DENIED, f"Reposition denied: target {why}")
        self._switch_mode(w, FlightMode.AUTO_LOITER, t_s, goal=goal)
        if math.isfinite(yaw_rad):
            w.yaw_mode, w.goal_yaw_rad = YAW_FIXED, wrap_pi(yaw_rad)
        if math.isfinite(ground_speed_m_s) and ground_speed_m_s > 0.0:
            w.speed_xy_m_s = ground_speed_m_s
        return self._done(w)

    def change_speed(self, state: AutopilotState, speed_m_s: float, speed_type: int = 1, *,
                     t_s: float) -> tuple[AutopilotState, CommandResult]:
        """DO_CHANGE_SPEED: ``speed_type`` 0/1 horizontal, 2 climb, 3 descent; ``speed_m_s``
        > 0, −1 no change, −2 back to the parameter default."""
        del t_s
        if speed_type not in (0, 1, 2, 3):
            return self._refuse(state, RESULT_DENIED, f"Change speed: type {speed_type} unknown")
        if not (speed_m_s in (-1.0, -2.0) or (math.isfinite(speed_m_s) and speed_m_s > 0.0)):
            return self._refuse(state, RESULT_DENIED,
                                f"Change speed: {speed_m_s!r} m/s must be > 0, −1 or −2")
        w = _Work(state)
        self._apply_speed(w, speed_m_s, speed_type)
        return self._done(w)

    def mission_start(self, state: AutopilotState, first_seq: int | None = None, *,
                      t_s: float) -> tuple[AutopilotState, CommandResult]:
        """MISSION_START (param1 first item, None/NaN = the current one) → AUTO_MISSION."""
        if not len(state.mission):
            return self._refuse(state, RESULT_DENIED, "Mission rejected: no mission")
        if first_seq is not None and not (0 <= first_seq < len(state.mission)):
            return self._refuse(state, RESULT_DENIED,
                                f"Mission start: item {first_seq} not in the mission")
        st = state
        if first_seq is not None:
            st, res = self.set_current(state, first_seq, t_s=t_s)
            if not res.accepted:
                return state, res
        if st.mode is FlightMode.AUTO_MISSION:
            w = self._work_for_command(st)
            self._switch_mode(w, FlightMode.AUTO_MISSION, t_s)
            return self._done(w)
        return self.set_mode(st, FlightMode.AUTO_MISSION, t_s=t_s)

    def set_mission(self, state: AutopilotState, mission: Mission, *,
                    t_s: float) -> tuple[AutopilotState, CommandResult]:
        """Replace the mission (after an upload or clear). The current item is the one flagged
        ``current`` or 0; a mission flown now restarts from it; an empty one in AUTO_MISSION
        switches to Hold."""
        if mission.mission_type != MISSION_TYPE_MISSION:
            return self._refuse(state, RESULT_DENIED, "set_mission: not a mission (type 0)")
        rej = check_mission(mission)
        if rej is not None:
            return self._refuse(state, RESULT_DENIED, f"Mission rejected: {rej.reason}")
        w = self._work_for_command(state)
        w.mission = mission
        seq = next((i.seq for i in mission.items if i.current), 0)
        w.mission_seq = -1  # force the change event
        self._set_progress(w, seq, MISSION_NOT_STARTED if len(mission) else MISSION_NO_MISSION)
        if w.mode is FlightMode.AUTO_MISSION:
            if not len(mission):
                self._switch_mode(w, FlightMode.AUTO_LOITER, t_s)
            elif w.armed and not w.landed:
                self._switch_mode(w, FlightMode.AUTO_MISSION, t_s)
            else:
                self._mission_activate(w)
        return self._done(w)

    def set_fence(self, state: AutopilotState, fence: Mission, *,
                  t_s: float) -> tuple[AutopilotState, CommandResult]:
        """Replace the geofence (mission_type 1: polygons and circles, inclusion/exclusion)."""
        del t_s
        if fence.mission_type != MISSION_TYPE_FENCE:
            return self._refuse(state, RESULT_DENIED, "set_fence: not a fence (type 1)")
        rej = check_mission(fence)
        if rej is not None:
            return self._refuse(state, RESULT_DENIED, f"Geofence rejected: {rej.reason}")
        w = _Work(state)
        w.fence = fence
        w.fence_shapes = build_fence(fence, self._proj)
        w.fs_fence = False
        return self._done(w)

    def set_current(self, state: AutopilotState, seq: int, *,
                    t_s: float) -> tuple[AutopilotState, CommandResult]:
        """MISSION_SET_CURRENT: continue the mission at ``seq`` (flown at once in AUTO_MISSION)."""
        n = len(state.mission)
        if not 0 <= seq < n:
            return self._refuse(state, RESULT_DENIED, f"WP CURR CMD: item {seq} not in list "
                                                      f"({n} items)")
        w = self._work_for_command(state)
        active = w.mode is FlightMode.AUTO_MISSION and w.armed and not w.landed
        self._set_progress(w, seq, MISSION_ACTIVE if active else (
            MISSION_NOT_STARTED if w.mission_state == MISSION_COMPLETE else w.mission_state))
        if active:
            w.sp_pos, w.sp_vel = w.p, w.v
            self._mission_start_item(w, t_s)
        return self._done(w)

    def set_offboard(self, state: AutopilotState, target: OffboardTarget, *,
                     t_s: float) -> AutopilotState:
        """Store an offboard setpoint received at ``t_s`` (flown in OFFBOARD). Raises
        ValueError with the reason for an invalid one (the caller refuses it; the state is
        unchanged)."""
        tg = validate_target(target, self._n)
        return _set_ob(state, tg, state.ob_last_s, float(t_s))

    # =========================================================================================
    # Telemetry
    # =========================================================================================

    def kinematic_telemetry(self, state: AutopilotState
                            ) -> tuple[float, Vec3, Vec3, Vec3, Vec3, float]:
        """(time_boot_s, pos_ned_m, vel_ned_m_s, euler_rad, omega_frd_rad_s,
        position.alt_amsl_m) of :meth:`telemetry` (the same values; the vectors as tuples of
        floats, what the encoders read: no arrays made at every step), without the rest."""
        t = state.time_s if state.time_s == state.time_s else state.boot_time_s
        est = state.estimate
        if est is None:
            return (t - state.boot_time_s, ZERO3, ZERO3, ZERO3, ZERO3, state.home.alt_amsl_m)
        p = _t3(est.pos_ned_m)
        return (t - state.boot_time_s, p, _t3(est.vel_ned_m_s), _t3(est.euler_rad),
                _t3(est.omega_frd_rad_s), self._proj.ref.alt_amsl_m - p[2])

    def geodetic_telemetry(self, state: AutopilotState) -> tuple[GeoPoint, float, np.ndarray]:
        """(position, relative_alt_m, q_wxyz) of :meth:`telemetry` (the same values), without
        the rest (GLOBAL_POSITION_INT, GPS_RAW_INT and ATTITUDE_QUATERNION need no more)."""
        est = state.estimate
        if est is None:  # (before the estimate: home, at its height, level)
            return state.home, state.home_ned_m[2] - 0.0, np.array([1.0, 0.0, 0.0, 0.0])
        p = np.array(est.pos_ned_m)
        return (self._proj.to_geo(p), state.home_ned_m[2] - float(p[2]),
                euler_to_quat(np.array(est.euler_rad)))

    @staticmethod
    def attitude_sp_active(state: AutopilotState) -> bool:
        """Whether :meth:`telemetry` has an attitude setpoint (``q_sp_wxyz`` not None: the
        attitude loop runs, armed), without building it."""
        return state.q_sp_wxyz is not None and state.armed

    def telemetry(self, state: AutopilotState) -> Telemetry:
        """Snapshot of what a PX4 reports (estimate-based), at the state's time."""
        t = state.time_s if state.time_s == state.time_s else state.boot_time_s
        est = state.estimate
        if est is not None:
            p = np.array(est.pos_ned_m)
            v = np.array(est.vel_ned_m_s)
            eul = np.array(est.euler_rad)
            om = np.array(est.omega_frd_rad_s)
        else:
            p, v, eul, om = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
        position, relative_alt_m, q = self.geodetic_telemetry(state)
        fails = self.prearm_failures(state, t)
        att_ok = self._att_ok(state, t)
        imu_ok = self._imu_ok(state, t)
        pos_ok = self._pos_ok(state, t)
        if state.crashed or state.bat_level >= LEVEL_EMERGENCY:
            status = mavlink2.MAV_STATE_EMERGENCY
        elif state.armed and (state.fs_offboard or state.fs_fence
                              or state.bat_level >= LEVEL_CRITICAL):
            status = mavlink2.MAV_STATE_CRITICAL
        elif state.armed:
            status = mavlink2.MAV_STATE_ACTIVE
        else:
            status = mavlink2.MAV_STATE_STANDBY
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if state.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        omega = np.array(state.rotor_cmd_rad_s) if state.rotor_cmd_rad_s else np.zeros(self._n)
        if state.armed:  # (np.minimum/maximum: np.clip costs several µs on 8 values)
            controls = np.minimum(np.maximum(
                (omega - self._wmin) / (self._wmax - self._wmin), 0.0), 1.0)
        else:
            controls = np.zeros(self._n)
        bat = state.battery
        hdg = math.degrees(float(eul[2])) % 360.0
        return Telemetry(
            time_boot_s=t - state.boot_time_s,
            estimate_valid=est is not None,
            pos_ned_m=p, vel_ned_m_s=v, euler_rad=eul, q_wxyz=q, omega_frd_rad_s=om,
            position=position, relative_alt_m=relative_alt_m,
            home=state.home, home_ned_m=np.array(state.home_ned_m), home_valid=state.home_set,
            armed=state.armed, mode=state.mode, custom_mode=state.mode.custom_mode,
            base_mode=base, system_status=status, landed_state=state.landed_state,
            battery_voltage_v=bat.voltage_v, battery_current_a=bat.current_a,
            battery_remaining=bat.soc, battery_consumed_mah=bat.consumed_mah,
            battery_warning=state.bat_level,
            mission_seq=state.mission_seq, mission_total=len(state.mission),
            mission_state=state.mission_state,
            prearm_ok=not fails, prearm_reason=fails[0] if fails else "",
            gyro_ok=imu_ok, accel_ok=imu_ok, mag_ok=att_ok, gps_ok=pos_ok,
            ekf_ok=state.ekf is not None and att_ok and pos_ok,
            rotor_omega_rad_s=omega, rotor_controls=controls,
            thrust_n=state.thrust_cmd_n, throttle=state.thrust_cmd_n / self._veh.max_thrust_n,
            ground_speed_m_s=math.hypot(float(v[0]), float(v[1])), heading_deg=hdg,
            climb_rate_m_s=-float(v[2]),
            offboard_lost=state.fs_offboard, geofence_breached=state.fs_fence,
            crashed=state.crashed,
            q_sp_wxyz=np.array(state.q_sp_wxyz) if self.attitude_sp_active(state) else None,
        )


_MODE_NAMES = {
    FlightMode.MANUAL: "Manual", FlightMode.ALTCTL: "Altitude", FlightMode.POSCTL: "Position",
    FlightMode.AUTO_READY: "Ready", FlightMode.AUTO_TAKEOFF: "Takeoff",
    FlightMode.AUTO_LOITER: "Hold", FlightMode.AUTO_MISSION: "Mission",
    FlightMode.AUTO_RTL: "Return", FlightMode.AUTO_LAND: "Land", FlightMode.ACRO: "Acro",
    FlightMode.OFFBOARD: "Offboard", FlightMode.STABILIZED: "Stabilized",
}
_ACTION_NAMES: dict[FlightMode | None, str] = {
    None: "warning", FlightMode.AUTO_LOITER: "hold", FlightMode.AUTO_RTL: "return",
    FlightMode.AUTO_LAND: "land",
}
# COM_OBL_RC_ACT: 0 Position, 1 Altitude, 2 Stabilized need RC (none here → NAV_RCL_ACT);
# 3 Return, 4 Land, 5 Hold; 6 Terminate and 7 Disarm (None) disarm.
_OBL_NEEDS_RC = (0, 1, 2)
_OBL_ACTION: dict[int, FlightMode | None] = {
    3: FlightMode.AUTO_RTL, 4: FlightMode.AUTO_LAND, 5: FlightMode.AUTO_LOITER, 6: None, 7: None,
}
# NAV_RCL_ACT: 0 Disabled (stays in Position without sticks: holds), 1 Hold, 2 Return, 3 Land,
# 5 Terminate and 6 Disarm (None).
_RCL_ACTION: dict[int, FlightMode | None] = {
    0: FlightMode.AUTO_LOITER, 1: FlightMode.AUTO_LOITER, 2: FlightMode.AUTO_RTL,
    3: FlightMode.AUTO_LAND, 4: FlightMode.AUTO_LOITER, 5: None, 6: None,
}
# PX4 FailsafeBase: COM_FAIL_ACT_T at or below 0.1 s means no Hold delay.
_FAIL_ACT_T_MIN_S = 0.1
_SEVERITY = {FlightMode.AUTO_LOITER: 1, FlightMode.AUTO_RTL: 2, FlightMode.AUTO_LAND: 3}
_CAUSE_TEXT = {
    "offboard_loss": "offboard lost", "geofence": "geofence breached",
    "battery_critical": "critical battery", "battery_emergency": "emergency battery",
}
# GF_ACTION: 1 Warning (None), 2 Hold, 3 Return, 5 Land (0 None and 4 Terminate handled apart).
_GF_ACTION: dict[int, FlightMode | None] = {
    1: None, 2: FlightMode.AUTO_LOITER, 3: FlightMode.AUTO_RTL, 5: FlightMode.AUTO_LAND,
}
