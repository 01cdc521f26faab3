"""The offboard state machine a real PX4 requires, transport-free and pure.

``OffboardMachine(config)`` is immutable; ``state = machine.init()`` and, once per control
step, ``state, actions = machine.step(state, inputs, now_s)``. ``inputs`` is what the link saw
(autopilot heartbeat: fresh, armed, mode; the COMMAND_ACKs of this step; sample freshness; the
companion's estimate; a stop request); ``actions`` are what to do now: :class:`SendCommand`
(COMMAND_LONG with its confirmation count), :class:`Setpoint` (the reference to stream this
step — the driver turns it into a position setpoint, or runs its controller on it and sends
attitude or motor commands; no Setpoint = stop streaming) and :class:`Status` (for STATUSTEXT
and logs, on every phase change). ``now_s`` is the companion's clock (monotonic or lockstep),
the same one the link uses.

Phases (any of them can end in ABORTED; see "Errors")::

    CONNECTING → STREAMING → REQUEST_OFFBOARD → ARMING → GOTO_START → FLY → HANDBACK → DONE

* CONNECTING: until the autopilot's heartbeat is fresh, the link is ready (streams ACKed,
  profile parameters read), samples flow and an estimate exists (``connect_timeout_s``).
* STREAMING: hold setpoints at the position of entry for ``prestream_s`` (PX4 refuses OFFBOARD
  without a stream above 2 Hz); a gap in the steps longer than 1/``offboard_min_rate_hz``
  restarts the count.
* REQUEST_OFFBOARD: DO_SET_MODE OFFBOARD until the heartbeat shows it. Each command is retried
  every ``retry_s`` (no ACK or TEMPORARILY_REJECTED) up to ``max_attempts`` sends; an ACCEPTED
  command must show in the heartbeat within ``confirm_timeout_s`` or it is sent again.
* ARMING: if not armed, arm (same rules) until the heartbeat shows armed.
* GOTO_START: a rest-to-rest minimum-jerk path (quintic, speed ≤ ``goto_speed_m_s``,
  acceleration ≤ ``goto_acc_m_s2``) to the trajectory's start: climb first (vertical leg), then
  the horizontal leg with the yaw turn; descend last when the start is lower. Then hold the
  start until within ``accept_radius_m`` and slower than ``accept_speed_m_s`` for ``settle_s``
  (as the in-process runner's pre-roll holds ``p_d(0)``).
  With ``start_at_s``, the settled start is held until that time.
* FLY: ``trajectory.sample(now − t_fly0)`` for ``duration_s`` (None: until stopped);
  ``t_fly0`` is ``start_at_s`` when given and met, else the moment the start was settled.
* HANDBACK: hold the current position and select ``handback`` (HOLD or LAND) until the
  heartbeat shows it → DONE.

Degraded link (``link_degraded``, from :mod:`companion.linkhealth`: round trip, loss or gaps
beyond its thresholds): a STATUSTEXT "Link DEGRADED: …" (MAV_SEVERITY_CRITICAL), then, once
OFFBOARD was requested, HANDBACK to ``degraded_handback`` (HOLD: the autopilot's own position
hold, which needs no link) whatever ``handback`` says; the stream goes on until the heartbeat
shows the mode, then stops (DONE). CONNECTING waits for a healthy link (until
``connect_timeout_s``: ABORTED); STREAMING → ABORTED (nothing to hand back). A handback
already under way is not changed.

Errors: autopilot heartbeat lost (after CONNECTING) → ABORTED, streaming stops so the
autopilot's own offboard-loss failsafe (COM_OF_LOSS_T → COM_OBL_RC_ACT) takes over; mode
changed by someone else once in OFFBOARD (failsafe, pilot, ground station), or disarmed in
flight → ABORTED (never fight the other party); OFFBOARD refused → ABORTED; arming refused,
samples lost in flight, start not reached in time, or a stop request → HANDBACK (a stop before
OFFBOARD → ABORTED: there is nothing to hand back); handback refused or timed out → ABORTED.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

import numpy as np

from companion.frozen import builder
from companion.geometry import wrap_pi
from companion.mavlink.profile import (
    AutopilotProfile,
    Command,
    CommandAck,
    CommandOutcome,
    Mode,
    PendingCommand,
    command_step,
)
from companion.params import ConfigError
from companion.trajectory import Trajectory
from companion.types import StateEstimate, TrajectoryPoint

NAN = float("nan")
SEV_CRITICAL, SEV_ERROR, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 3, 4, 5, 6  # MAV_SEVERITY
STATUS_MAX_CHARS = 50  # STATUSTEXT.text
_PEAK_VEL = 1.875  # quintic min-jerk: max ds/dτ
_PEAK_ACC = 10.0 / math.sqrt(3.0)  # 5.7735: max d²s/dτ²
_MIN_SEGMENT_S = 0.5
_MIN_MOVE_M = 1e-3
_MIN_TURN_RAD = 1e-3


class Phase(enum.Enum):
    CONNECTING = "connecting"
    STREAMING = "streaming"
    REQUEST_OFFBOARD = "request offboard"
    ARMING = "arming"
    GOTO_START = "goto start"
    FLY = "fly"
    HANDBACK = "handback"
    DONE = "done"
    ABORTED = "aborted"

    @property
    def terminal(self) -> bool:
        return self in _TERMINAL


_TERMINAL = frozenset((Phase.DONE, Phase.ABORTED))


class SetpointKind(enum.Enum):
    HOLD = "hold"  # a fixed point (streaming before offboard, handback)
    GOTO = "goto"  # the path to the trajectory's start
    TRAJECTORY = "trajectory"  # the trajectory itself


# ------------------------------------------------------------------------------------------
# Actions and inputs
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SendCommand:
    command: Command
    confirmation: int = 0  # 0 first, +1 per resend (COMMAND_LONG.confirmation)


@dataclass(frozen=True, slots=True)
class Setpoint:
    """Stream this reference now; ``t_traj_s`` is the trajectory time in FLY (else None)."""

    kind: SetpointKind
    reference: TrajectoryPoint
    t_traj_s: float | None = None


@dataclass(frozen=True, slots=True)
class Status:
    severity: int  # MAV_SEVERITY
    text: str  # ≤ 50 characters


Action = SendCommand | Setpoint | Status


@dataclass(frozen=True, slots=True)
class OffboardInputs:
    """What the machine sees at one step. ``mode``/``armed`` from the autopilot's last
    HEARTBEAT (None/False before one); ``acks`` the COMMAND_ACKs that arrived since the last
    step; ``samples_fresh`` from the link's arrival times; ``link_ready``: streams ACKed and
    profile parameters read; ``autopilot_error``: the profile's objection to the autopilot;
    ``link_degraded``: why the link monitor finds the link degraded (None: healthy, or not
    monitored)."""

    heartbeat_fresh: bool
    armed: bool
    mode: Mode | None
    estimate: StateEstimate | None
    samples_fresh: bool = True
    link_ready: bool = True
    acks: tuple[CommandAck, ...] = ()
    stop_requested: bool = False
    autopilot_error: str | None = None
    link_degraded: str | None = None
    fault: str | None = None  # the companion's own controller failed (e.g. non-finite input)


# ------------------------------------------------------------------------------------------
# The path to the start (pure)
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Segment:
    t0_s: float
    duration_s: float
    p0: tuple[float, float, float]
    dp: tuple[float, float, float]
    yaw0_rad: float
    dyaw_rad: float


@dataclass(frozen=True, slots=True)
class GotoPlan:
    """Rest-to-rest minimum-jerk legs (quintic ``s = 10τ³ − 15τ⁴ + 6τ⁵``) from a hold point to
    a goal; :meth:`sample` gives position, velocity, acceleration, jerk and yaw (rate,
    acceleration) at ``t_s`` after its start, the goal after :attr:`duration_s`."""

    segments: tuple[_Segment, ...]
    goal: tuple[float, float, float]
    goal_yaw_rad: float
    duration_s: float

    @classmethod
    def plan(cls, start: TrajectoryPoint, goal: TrajectoryPoint, *, speed_m_s: float,
             acc_m_s2: float, yaw_rate_rad_s: float = 0.5) -> GotoPlan:
        p0 = tuple(float(x) for x in start.pos_ned_m)
        p1 = tuple(float(x) for x in goal.pos_ned_m)
        yaw0, yaw1 = float(start.yaw_rad), float(goal.yaw_rad)
        dyaw = float(wrap_pi(yaw1 - yaw0))
        up = p1[2] < p0[2]
        vertical = (p0[0], p0[1], p1[2]) if up else (p1[0], p1[1], p0[2])
        legs = [(p0, vertical, False), (vertical, p1, True)] if up else \
            [(p0, vertical, True), (vertical, p1, False)]
        # the yaw turn rides on the horizontal leg
        segments: list[_Segment] = []
        t, yaw = 0.0, yaw0
        for a, b, turns in legs:
            dp = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
            d = math.sqrt(dp[0] ** 2 + dp[1] ** 2 + dp[2] ** 2)
            turn = dyaw if turns else 0.0
            if d < _MIN_MOVE_M and abs(turn) < _MIN_TURN_RAD:
                continue
            dur = max(_MIN_SEGMENT_S, _PEAK_VEL * d / speed_m_s,
                      math.sqrt(_PEAK_ACC * d / acc_m_s2), _PEAK_VEL * abs(turn) / yaw_rate_rad_s)
            segments.append(_Segment(t, dur, a, dp, yaw, turn))
            t += dur
            yaw += turn
        return cls(tuple(segments), p1, float(wrap_pi(yaw0 + dyaw)), t)

    def sample(self, t_s: float) -> TrajectoryPoint:
        seg = None
        for s in self.segments:
            if t_s < s.t0_s + s.duration_s:
                seg = s
                break
        if seg is None:
            z = np.zeros(3)
            return TrajectoryPoint(np.array(self.goal), z, z.copy(), z.copy(), self.goal_yaw_rad)
        T = seg.duration_s
        u = min(max((t_s - seg.t0_s) / T, 0.0), 1.0)
        u2, u3 = u * u, u * u * u
        s = u3 * (10.0 - 15.0 * u + 6.0 * u2)
        ds = 30.0 * u2 * (1.0 - u) ** 2 / T
        dds = (60.0 * u - 180.0 * u2 + 120.0 * u3) / (T * T)
        ddds = (60.0 - 360.0 * u + 360.0 * u2) / (T * T * T)
        dp = np.array(seg.dp)
        return TrajectoryPoint(np.array(seg.p0) + s * dp, ds * dp, dds * dp, ddds * dp,
                               float(wrap_pi(seg.yaw0_rad + s * seg.dyaw_rad)),
                               ds * seg.dyaw_rad, dds * seg.dyaw_rad)


def hold_point(pos_ned_m: np.ndarray, yaw_rad: float) -> TrajectoryPoint:
    """A reference at rest at ``pos_ned_m`` (3,) heading ``yaw_rad``."""
    z = np.zeros(3)
    return TrajectoryPoint(np.array(pos_ned_m, dtype=float), z, z.copy(), z.copy(),
                           float(yaw_rad))


# ------------------------------------------------------------------------------------------
# The machine
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class OffboardConfig:
    """Configuration of :class:`OffboardMachine` (times in s of the companion's clock)."""

    profile: AutopilotProfile
    trajectory: Trajectory
    duration_s: float | None = None  # FLY this long (None: until stop_requested)
    # FLY starts at this time of the companion's clock (trajectory t = now − start_at_s), the
    # start reached and settled by then; None: as soon as settled. A run aligned with a timed
    # experiment (the plant's disturbance profile) uses it.
    start_at_s: float | None = None
    handback: Mode = Mode.HOLD  # HOLD or LAND
    arm: bool = True  # arm if the autopilot is not armed (else: hand back)
    prestream_s: float | None = None  # None: the profile's (PX4 1 s)
    retry_s: float = 0.5
    max_attempts: int = 5
    confirm_timeout_s: float = 3.0  # ACCEPTED → heartbeat shows it (1 Hz heartbeats + loss)
    connect_timeout_s: float = 30.0
    goto_speed_m_s: float = 1.0
    goto_acc_m_s2: float = 1.0
    goto_yaw_rate_rad_s: float = 0.5
    accept_radius_m: float = 0.2
    accept_speed_m_s: float = 0.3
    settle_s: float = 0.5
    goto_timeout_s: float = 20.0  # beyond the path's own duration
    handback_timeout_s: float = 10.0
    degraded_handback: Mode = Mode.HOLD  # where a degraded link hands back (HOLD or LAND)
    # the degraded handback's command goes out this many times at once (confirmation 0, 1,
    # …): on a lossy link a lost command costs retry_s, and the companion's controller flies
    # meanwhile over the degraded link (20 % loss: all 3 lost 0.8 % of the time)
    degraded_command_copies: int = 3

    def __post_init__(self) -> None:
        for name in ("handback", "degraded_handback"):
            if getattr(self, name) not in (Mode.HOLD, Mode.LAND):
                raise ConfigError(f"OffboardConfig.{name} = {getattr(self, name)!r}: must be "
                                  "HOLD or LAND")
        for name in ("retry_s", "confirm_timeout_s", "connect_timeout_s", "goto_speed_m_s",
                     "goto_acc_m_s2", "goto_yaw_rate_rad_s", "accept_radius_m",
                     "accept_speed_m_s", "handback_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"OffboardConfig.{name} = {v!r}: must be > 0")
        for name in ("settle_s", "goto_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"OffboardConfig.{name} = {v!r}: must be ≥ 0")
        if self.prestream_s is not None and not (math.isfinite(self.prestream_s)
                                                 and self.prestream_s >= 0.0):
            raise ConfigError(f"OffboardConfig.prestream_s = {self.prestream_s!r}: must be ≥ 0")
        if self.duration_s is not None and not (math.isfinite(self.duration_s)
                                                and self.duration_s > 0.0):
            raise ConfigError(f"OffboardConfig.duration_s = {self.duration_s!r}: must be > 0")
        if self.start_at_s is not None and not math.isfinite(self.start_at_s):
            raise ConfigError(f"OffboardConfig.start_at_s = {self.start_at_s!r}: must be finite")
        if not 1 <= self.degraded_command_copies <= 10:
            raise ConfigError(f"OffboardConfig.degraded_command_copies = "
                              f"{self.degraded_command_copies!r}: must be in [1, 10]")
        if self.max_attempts < 1:
            raise ConfigError(f"OffboardConfig.max_attempts = {self.max_attempts!r}: must be ≥ 1")


@dataclass(frozen=True, slots=True)
class OffboardState:
    """Everything the machine carries between steps (immutable)."""

    phase: Phase = Phase.CONNECTING
    since_s: float = NAN  # entry time of the phase
    started_s: float = NAN  # first step
    last_step_s: float = NAN
    stream_since_s: float = NAN  # uninterrupted setpoint stream since
    pending: PendingCommand | None = None
    accepted_s: float = NAN  # the pending command was ACCEPTED; waiting for the heartbeat
    in_offboard: bool = False  # the heartbeat showed OFFBOARD after our request
    armed_seen: bool = False  # the heartbeat showed armed (ARMING done or already armed)
    hold: TrajectoryPoint | None = None
    plan: GotoPlan | None = None
    settled_since_s: float = NAN
    fly_t0_s: float = NAN
    reason: str = ""  # why the last error transition happened ("" = none)
    handback_mode: Mode | None = None  # what HANDBACK selects (None: config.handback)
    degraded_s: float = NAN  # when the link was declared degraded (NaN: never)


_build_state = builder(OffboardState)
_setpoint = builder(Setpoint)  # FLY's setpoint, at every step


def _with_last_step(st: OffboardState, now_s: float) -> OffboardState:
    """``replace(st, last_step_s=now_s)``, built directly (companion/frozen.py): it runs every
    step, and ``dataclasses.replace`` costs ~4 µs more (tests/test_companion_mavlink.py
    checks that both give the same state)."""
    return _build_state(st.phase, st.since_s, st.started_s, now_s, st.stream_since_s,
                         st.pending, st.accepted_s, st.in_offboard, st.armed_seen, st.hold,
                         st.plan, st.settled_since_s, st.fly_t0_s, st.reason, st.handback_mode,
                         st.degraded_s)


class OffboardMachine:
    """The offboard state machine (module docstring): immutable configuration, pure methods."""

    def __init__(self, config: OffboardConfig) -> None:
        self.config = config
        p = config.profile
        self.prestream_s = p.offboard_prestream_s if config.prestream_s is None \
            else config.prestream_s
        self.max_gap_s = 1.0 / p.offboard_min_rate_hz
        self.start_point = config.trajectory.sample(0.0)

    def init(self) -> OffboardState:
        return OffboardState()

    # -- helpers ---------------------------------------------------------------------------

    def _to(self, st: OffboardState, phase: Phase, now_s: float, out: list[Action], *,
            reason: str = "", severity: int = SEV_INFO, **changes: object) -> OffboardState:
        text = f"Offboard: {phase.value}" + (f" ({reason})" if reason else "")
        out.append(Status(severity, text[:STATUS_MAX_CHARS]))
        return replace(st, phase=phase, since_s=now_s, pending=None, accepted_s=NAN,
                       reason=reason or st.reason, **changes)

    def _send(self, st: OffboardState, cmd: Command, now_s: float,
              out: list[Action]) -> OffboardState:
        out.append(SendCommand(cmd, 0))
        return replace(st, pending=PendingCommand(cmd, now_s), accepted_s=NAN)

    def _progress(self, st: OffboardState, inp: OffboardInputs, now_s: float, confirmed: bool,
                  out: list[Action]) -> tuple[OffboardState, str | None]:
        """Advance the pending command; (state, failure reason or None)."""
        cfg = self.config
        if st.pending is None or confirmed:
            return st, None
        if st.accepted_s == st.accepted_s:  # ACCEPTED: waiting for the heartbeat to show it
            if now_s - st.accepted_s < cfg.confirm_timeout_s:
                return st, None
            if st.pending.attempts >= cfg.max_attempts:
                return st, f"{st.pending.command.name}: accepted, not in heartbeat"
            p = replace(st.pending, sent_s=now_s, attempts=st.pending.attempts + 1)
            out.append(SendCommand(p.command, p.attempts - 1))
            return replace(st, pending=p, accepted_s=NAN), None
        p, outcome = command_step(st.pending, inp.acks, now_s, retry_s=cfg.retry_s,
                                  max_attempts=cfg.max_attempts)
        if outcome is CommandOutcome.RESEND:
            out.append(SendCommand(p.command, p.attempts - 1))
        elif outcome is CommandOutcome.ACCEPTED:
            return replace(st, pending=p, accepted_s=now_s), None
        elif outcome in (CommandOutcome.REFUSED, CommandOutcome.NO_ACK):
            return replace(st, pending=p), p.reason()
        return replace(st, pending=p), None

    def _hold_here(self, st: OffboardState, inp: OffboardInputs) -> TrajectoryPoint:
        if inp.estimate is not None:
            return hold_point(inp.estimate.pos_ned_m, float(inp.estimate.euler_rad[2]))
        if st.hold is not None:
            return st.hold
        return self.start_point

    def _handback(self, st: OffboardState, inp: OffboardInputs, now_s: float,
                  out: list[Action], reason: str, severity: int,
                  mode: Mode | None = None) -> OffboardState:
        target = self.config.handback if mode is None else mode
        st = self._to(st, Phase.HANDBACK, now_s, out, reason=reason, severity=severity,
                      hold=self._hold_here(st, inp), handback_mode=target)
        if inp.mode is target:
            return self._to(st, Phase.DONE, now_s, out, reason=f"{inp.mode.value} already")
        return self._send(st, self.config.profile.set_mode(target, inp.armed), now_s, out)

    # -- the step --------------------------------------------------------------------------

    def step(self, state: OffboardState, inputs: OffboardInputs,
             now_s: float) -> tuple[OffboardState, tuple[Action, ...]]:
        """One control step (see the module docstring); pure."""
        cfg = self.config
        out: list[Action] = []
        st = state
        if st.phase in _TERMINAL:
            return st, ()
        if st.started_s != st.started_s:
            st = replace(st, started_s=now_s, since_s=now_s)
        gap = now_s - st.last_step_s if st.last_step_s == st.last_step_s else 0.0
        st = _with_last_step(st, now_s)
        if gap > self.max_gap_s:
            st = replace(st, stream_since_s=now_s)  # the setpoint stream was interrupted
        ph = st.phase
        mode = inputs.mode

        # -- errors that apply in several phases ---------------------------------------------
        if ph is not Phase.CONNECTING:
            if not inputs.heartbeat_fresh:
                return self._to(st, Phase.ABORTED, now_s, out, reason="heartbeat lost",
                                severity=SEV_ERROR), tuple(out)
            if st.in_offboard and ph is not Phase.HANDBACK and mode is not Mode.OFFBOARD:
                name = mode.value if mode is not None else "unknown"
                return self._to(st, Phase.ABORTED, now_s, out, reason=f"mode changed: {name}",
                                severity=SEV_ERROR), tuple(out)
            if st.armed_seen and ph in (Phase.GOTO_START, Phase.FLY) and not inputs.armed:
                return self._to(st, Phase.ABORTED, now_s, out, reason="disarmed",
                                severity=SEV_ERROR), tuple(out)
        if inputs.stop_requested and ph is not Phase.HANDBACK:
            if ph in (Phase.CONNECTING, Phase.STREAMING):
                return self._to(st, Phase.ABORTED, now_s, out, reason="stopped",
                                severity=SEV_WARNING), tuple(out)
            st = self._handback(st, inputs, now_s, out, "stop requested", SEV_WARNING)
            return st, self._emit(st, now_s, out)
        if ph in (Phase.GOTO_START, Phase.FLY) and not inputs.samples_fresh:
            st = self._handback(st, inputs, now_s, out, "samples lost", SEV_WARNING)
            return st, self._emit(st, now_s, out)
        bad = inputs.link_degraded if inputs.fault is None else inputs.fault
        if bad is not None and ph not in (Phase.CONNECTING, Phase.HANDBACK):
            what = "link degraded" if inputs.fault is None else "controller fault"
            out.append(Status(SEV_CRITICAL, (f"Link DEGRADED: {bad}" if inputs.fault is None
                                             else f"FAULT: {bad}")[:STATUS_MAX_CHARS]))
            st = replace(st, degraded_s=now_s)
            if ph is Phase.STREAMING:
                return self._to(st, Phase.ABORTED, now_s, out, reason=what,
                                severity=SEV_ERROR), tuple(out)
            st = self._handback(st, inputs, now_s, out, what, SEV_CRITICAL,
                                cfg.degraded_handback)
            if st.pending is not None:
                out.extend(SendCommand(st.pending.command, k)
                           for k in range(1, cfg.degraded_command_copies))
            return st, self._emit(st, now_s, out)

        # -- the phases --------------------------------------------------------------------
        if ph is Phase.CONNECTING:
            if inputs.autopilot_error is not None:
                return self._to(st, Phase.ABORTED, now_s, out, reason=inputs.autopilot_error,
                                severity=SEV_ERROR), tuple(out)
            if (inputs.heartbeat_fresh and inputs.link_ready and inputs.samples_fresh
                    and inputs.estimate is not None and inputs.link_degraded is None):
                st = self._to(st, Phase.STREAMING, now_s, out, hold=self._hold_here(st, inputs),
                              stream_since_s=now_s)
            elif now_s - st.started_s >= cfg.connect_timeout_s:
                what = ("no heartbeat" if not inputs.heartbeat_fresh else
                        "link not ready" if not inputs.link_ready else
                        "no samples" if not inputs.samples_fresh or inputs.estimate is None
                        else "link degraded")
                return self._to(st, Phase.ABORTED, now_s, out, reason=what,
                                severity=SEV_ERROR), tuple(out)
        elif ph is Phase.STREAMING:
            if now_s - st.stream_since_s >= self.prestream_s:
                st = self._to(st, Phase.REQUEST_OFFBOARD, now_s, out)
                if mode is not Mode.OFFBOARD:
                    st = self._send(st, cfg.profile.set_mode(Mode.OFFBOARD, inputs.armed),
                                    now_s, out)
        elif ph is Phase.REQUEST_OFFBOARD:
            if mode is Mode.OFFBOARD:
                st = replace(st, in_offboard=True)
                st = self._after_offboard(st, inputs, now_s, out)
            else:
                st, fail = self._progress(st, inputs, now_s, False, out)
                if fail is not None:
                    return self._to(st, Phase.ABORTED, now_s, out, reason=fail,
                                    severity=SEV_ERROR), tuple(out)
        elif ph is Phase.ARMING:
            if inputs.armed:
                st = self._goto(replace(st, armed_seen=True), inputs, now_s, out)
            else:
                st, fail = self._progress(st, inputs, now_s, False, out)
                if fail is not None:
                    st = self._handback(st, inputs, now_s, out, fail, SEV_WARNING)
        elif ph is Phase.GOTO_START:
            assert st.plan is not None
            t = now_s - st.since_s
            if t >= st.plan.duration_s:
                est = inputs.estimate
                ok = est is not None and _near(est, self.start_point, cfg.accept_radius_m,
                                               cfg.accept_speed_m_s)
                if not ok:
                    st = replace(st, settled_since_s=NAN)
                elif st.settled_since_s != st.settled_since_s:
                    st = replace(st, settled_since_s=now_s)
                at = cfg.start_at_s
                if ok and now_s - st.settled_since_s >= cfg.settle_s:
                    if at is None or now_s >= at:
                        late = at is not None and now_s > at + 0.5 * cfg.settle_s
                        if late:
                            out.append(Status(SEV_WARNING, f"start {now_s - at:.1f} s late"))
                        st = self._to(st, Phase.FLY, now_s, out,
                                      fly_t0_s=now_s if at is None or late else at)
                elif t > st.plan.duration_s + cfg.goto_timeout_s:
                    st = self._handback(st, inputs, now_s, out, "start not reached",
                                        SEV_WARNING)
        elif ph is Phase.FLY:
            if cfg.duration_s is not None and now_s - st.fly_t0_s >= cfg.duration_s:
                st = self._handback(st, inputs, now_s, out, "trajectory done", SEV_INFO)
        elif ph is Phase.HANDBACK:
            target = cfg.handback if st.handback_mode is None else st.handback_mode
            if mode is target or (not inputs.armed and st.armed_seen):
                st = self._to(st, Phase.DONE, now_s, out,
                              reason=f"{mode.value if mode else 'unknown'}, "
                                     f"{'armed' if inputs.armed else 'disarmed'}")
            elif st.in_offboard and mode not in (Mode.OFFBOARD, None):
                st = self._to(st, Phase.ABORTED, now_s, out, reason=f"mode changed: {mode.value}",
                              severity=SEV_ERROR)
            elif now_s - st.since_s > cfg.handback_timeout_s:
                st = self._to(st, Phase.ABORTED, now_s, out, reason="handback timed out",
                              severity=SEV_ERROR)
            else:
                st, fail = self._progress(st, inputs, now_s, False, out)
                if fail is not None:
                    st = self._to(st, Phase.ABORTED, now_s, out, reason=fail,
                                  severity=SEV_ERROR)
        return st, self._emit(st, now_s, out)

    def _after_offboard(self, st: OffboardState, inp: OffboardInputs, now_s: float,
                        out: list[Action]) -> OffboardState:
        if inp.armed:
            return self._goto(replace(st, armed_seen=True), inp, now_s, out)
        if not self.config.arm:
            return self._handback(st, inp, now_s, out, "not armed", SEV_WARNING)
        st = self._to(st, Phase.ARMING, now_s, out)
        return self._send(st, self.config.profile.arm(True), now_s, out)

    def _goto(self, st: OffboardState, inp: OffboardInputs, now_s: float,
              out: list[Action]) -> OffboardState:
        cfg = self.config
        start = st.hold if st.hold is not None else self._hold_here(st, inp)
        plan = GotoPlan.plan(start, self.start_point, speed_m_s=cfg.goto_speed_m_s,
                             acc_m_s2=cfg.goto_acc_m_s2, yaw_rate_rad_s=cfg.goto_yaw_rate_rad_s)
        return self._to(st, Phase.GOTO_START, now_s, out, plan=plan, settled_since_s=NAN)

    def _emit(self, st: OffboardState, now_s: float, out: list[Action]) -> tuple[Action, ...]:
        """Append this step's setpoint (none in CONNECTING and the terminal phases)."""
        ph = st.phase
        if ph in (Phase.STREAMING, Phase.REQUEST_OFFBOARD, Phase.ARMING, Phase.HANDBACK):
            assert st.hold is not None
            out.append(Setpoint(SetpointKind.HOLD, st.hold))
        elif ph is Phase.GOTO_START:
            assert st.plan is not None
            out.append(Setpoint(SetpointKind.GOTO, st.plan.sample(now_s - st.since_s)))
        elif ph is Phase.FLY:
            t = now_s - st.fly_t0_s
            out.append(_setpoint(SetpointKind.TRAJECTORY, self.config.trajectory.sample(t), t))
        return tuple(out)


def _near(est: StateEstimate, ref: TrajectoryPoint, radius_m: float, speed_m_s: float) -> bool:
    p, r, v = est.pos_ned_m, ref.pos_ned_m, est.vel_ned_m_s
    d2 = (p[0] - r[0]) ** 2 + (p[1] - r[1]) ** 2 + (p[2] - r[2]) ** 2
    return d2 <= radius_m * radius_m and v[0] ** 2 + v[1] ** 2 + v[2] ** 2 <= speed_m_s ** 2
