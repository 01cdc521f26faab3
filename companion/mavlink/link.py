"""The companion's link to its autopilot: heartbeat, stream requests, decoded samples, ACKs.

:class:`CompanionLink` wraps a :class:`~mavlink_bridge.connection.MavConnection` whose ids are
the companion's (``MAV_COMP_ID_ONBOARD_COMPUTER`` = 191, see :func:`companion_connection`). All
time comes from the caller (``now_s``, any monotonic clock: the wall clock's monotonic time
in flight, simulation time in lockstep): the link never reads a clock. It

* sends HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID) every second;
* once the autopilot's HEARTBEAT is heard, asks for its streams with SET_MESSAGE_INTERVAL
  (:data:`COMPANION_STREAMS`: ATTITUDE 250 Hz, HIGHRES_IMU 250 Hz, LOCAL_POSITION_NED 50 Hz,
  HEARTBEAT at its default), one command at a time, each retried every ``retry_s`` until
  ACKed, at most ``max_attempts`` times; again after a heartbeat loss (a reboot forgets them);
* with ``stop_unread`` (a link of its own, as PX4's TELEM2 in onboard mode), stops each
  autopilot stream it does not read (SET_MESSAGE_INTERVAL interval −1, queued after the
  requests above, once per id): the onboard set's ATTITUDE_QUATERNION, GLOBAL_POSITION_INT,
  SERVO_OUTPUT_RAW… are most of the frames it would otherwise decode. Not on a link shared
  with a ground station, which would lose them;
* reads parameters by name (PARAM_REQUEST_READ, retried) for the profile (MPC_THR_HOVER);
* decodes ATTITUDE → :class:`~companion.types.AttitudeSample`, LOCAL_POSITION_NED →
  :class:`~companion.types.PositionSample`, HIGHRES_IMU → :class:`~companion.types.ImuSample`,
  rejecting (and counting by reason) non-finite, absurd, incomplete and stale samples;
* tracks the autopilot's HEARTBEAT (:class:`AutopilotStatus`), COMMAND_ACKs addressed to us,
  STATUSTEXT (logged), and link loss: nothing at all from the autopilot for
  ``heartbeat_timeout_s`` (3 s; any message counts, so that a lossy link is not taken for a
  lost one while its telemetry flows).

**The samples' clock is the autopilot's boot time in s**: ``time_s = time_boot_ms / 1e3``
(ATTITUDE, LOCAL_POSITION_NED) and ``time_usec / 1e6`` (HIGHRES_IMU, PX4 stamps it with its
boot-time clock too). It is the time the sample describes, as the EKF expects, and is never
compared with ``now_s``; freshness (``samples_fresh``) is judged on the arrival times in the
caller's clock. The 32-bit ms counter wraps after 49.7 days (not handled). A sample older than
the last one of its kind is "stale" (a duplicate or reordered datagram); one more than 1 s
older is taken as an autopilot reboot and restarts that stream's clock (counted).

The decisions are pure pieces usable without a link: :func:`decode_sample`,
:class:`StreamRequests` (stream-request progress), :class:`ParamFetch`; :class:`CompanionLink`
only wires them to the connection.
"""

from __future__ import annotations

import enum
import math
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from companion.frozen import builder
from companion.geometry import GRAVITY_M_S2
from companion.mavlink.profile import (
    Command,
    CommandAck,
    CommandOutcome,
    PendingCommand,
    command,
    command_step,
)
from companion.params import ConfigError
from companion.types import (
    AttitudeSample,
    ImuSample,
    Measurement,
    PositionSample,
    build_attitude_sample,
    build_imu_sample,
    build_position_sample,
)
from mavlink_bridge.connection import MavConnection, ReceivedMessage, timing_log
from mavlink_bridge.params import (
    MAV_PARAM_TYPE_REAL32,
    decode_param_value,
    param_name,
    shortest_float32,
)
from mavlink_bridge.transport import Transport

M = mavlink2
COMPANION_COMPONENT_ID: int = M.MAV_COMP_ID_ONBOARD_COMPUTER  # 191

_ID_ATTITUDE = M.MAVLINK_MSG_ID_ATTITUDE
_ID_LOCAL_POSITION_NED = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_ID_HIGHRES_IMU = M.MAVLINK_MSG_ID_HIGHRES_IMU
_ID_HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT
_ID_COMMAND_ACK = M.MAVLINK_MSG_ID_COMMAND_ACK
_ID_STATUSTEXT = M.MAVLINK_MSG_ID_STATUSTEXT
_ID_PARAM_VALUE = M.MAVLINK_MSG_ID_PARAM_VALUE
# what CompanionLink itself reads from the autopilot (never stopped with stop_unread)
_LINK_READS = frozenset((_ID_ATTITUDE, _ID_LOCAL_POSITION_NED, _ID_HIGHRES_IMU, _ID_HEARTBEAT,
                         _ID_COMMAND_ACK, _ID_STATUSTEXT, _ID_PARAM_VALUE))
_IMU_FIELDS = 0b111111  # HIGHRES_IMU.fields_updated: x/y/z acc and gyro
_REBOOT_JUMP_S = 1.0  # a sample this much older than the last one: the autopilot restarted


def companion_connection(transport: Transport, *, system_id: int = 1,
                         component_id: int = COMPANION_COMPONENT_ID,
                         clock: Callable[[], float] | None = None,
                         signing: Any = None, allow_sources: Any = None,
                         log: Callable[[str], None] | None = None) -> MavConnection:
    """A MavConnection with the companion's identity: the vehicle's system id (1) and
    MAV_COMP_ID_ONBOARD_COMPUTER (191). ``clock`` stamps received messages (default monotonic).
    ``signing`` (a :class:`mavlink_bridge.signing.SigningConfig`), ``allow_sources`` (a
    :class:`~mavlink_bridge.signing.SourceAllowList`) and ``log`` (their rejections) are passed
    to the MavConnection unchanged; None = off."""
    kwargs: dict[str, Any] = {} if clock is None else {"clock": clock}
    return MavConnection(transport, system_id=system_id, component_id=component_id,
                         signing=signing, allow_sources=allow_sources, log=log, **kwargs)


# ------------------------------------------------------------------------------------------
# Samples
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SampleLimits:
    """What a decoded sample may contain; beyond it the sample is rejected as absurd.

    Defaults: Euler roll/yaw within ±π (+ 1 mrad), pitch within ±π/2 (+ 1 mrad); rates up to
    35 rad/s (2000 °/s, a typical gyro's range); specific force up to 16 g; positions up to
    100 km from the origin; velocities up to 100 m/s.
    """

    max_rate_rad_s: float = 35.0
    max_accel_m_s2: float = 16.0 * GRAVITY_M_S2
    max_pos_m: float = 1e5
    max_vel_m_s: float = 100.0
    angle_margin_rad: float = 1e-3


class SampleReject(enum.Enum):
    NON_FINITE = "non-finite"
    ABSURD = "absurd"
    INCOMPLETE = "incomplete"  # HIGHRES_IMU without accel and gyro fields
    STALE = "stale"  # older than or as old as the last sample of its kind


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _within(limit: float, *values: float) -> bool:
    return all(-limit <= v <= limit for v in values)


def decode_sample(msg: Any, limits: SampleLimits = SampleLimits()
                  ) -> tuple[Measurement | None, SampleReject | None]:
    """(sample, None) for a sane ATTITUDE / LOCAL_POSITION_NED / HIGHRES_IMU, (None, reason)
    for a rejected one, (None, None) for any other message. Time: autopilot boot time in s."""
    mid = msg.get_msgId()
    if mid == _ID_ATTITUDE:  # the 250 Hz case, written out (no generator per check)
        r, p, y = msg.roll, msg.pitch, msg.yaw
        wr, wp, wy = msg.rollspeed, msg.pitchspeed, msg.yawspeed
        # float32 fields: a sum of six cannot overflow, so it is finite iff each one is
        if not math.isfinite(r + p + y + wr + wp + wy):
            return None, SampleReject.NON_FINITE
        m = limits.angle_margin_rad
        lim_a, lim_p, lim_w = math.pi + m, 0.5 * math.pi + m, limits.max_rate_rad_s
        if not (-lim_a <= r <= lim_a and -lim_a <= y <= lim_a and -lim_p <= p <= lim_p
                and -lim_w <= wr <= lim_w and -lim_w <= wp <= lim_w and -lim_w <= wy <= lim_w):
            return None, SampleReject.ABSURD
        return build_attitude_sample(msg.time_boot_ms / 1e3, np.array((r, p, y)),
                         np.array((wr, wp, wy))), None
    if mid == _ID_HIGHRES_IMU:  # 250 Hz too: written out as ATTITUDE
        if msg.fields_updated & _IMU_FIELDS != _IMU_FIELDS:
            return None, SampleReject.INCOMPLETE
        ax, ay, az = msg.xacc, msg.yacc, msg.zacc
        gx, gy, gz = msg.xgyro, msg.ygyro, msg.zgyro
        if not math.isfinite(ax + ay + az + gx + gy + gz):  # float32 fields, as above
            return None, SampleReject.NON_FINITE
        lim_a, lim_w = limits.max_accel_m_s2, limits.max_rate_rad_s
        if not (-lim_a <= ax <= lim_a and -lim_a <= ay <= lim_a and -lim_a <= az <= lim_a
                and -lim_w <= gx <= lim_w and -lim_w <= gy <= lim_w and -lim_w <= gz <= lim_w):
            return None, SampleReject.ABSURD
        return build_imu_sample(msg.time_usec / 1e6, np.array((ax, ay, az)),
                    np.array((gx, gy, gz))), None
    if mid == _ID_LOCAL_POSITION_NED:
        p, v = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)
        if not _finite(*p, *v):
            return None, SampleReject.NON_FINITE
        if not (_within(limits.max_pos_m, *p) and _within(limits.max_vel_m_s, *v)):
            return None, SampleReject.ABSURD
        return build_position_sample(msg.time_boot_ms / 1e3, np.array(p), np.array(v)), None
    return None, None


_KIND = {AttitudeSample: "attitude", PositionSample: "position", ImuSample: "imu"}


# ------------------------------------------------------------------------------------------
# Stream requests (pure)
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StreamRequest:
    """One stream the companion asks for: MAVLink message id and rate (Hz; 0 = the
    autopilot's default rate, SET_MESSAGE_INTERVAL interval 0; :data:`STREAM_OFF` = stop it,
    interval −1)."""

    msg_id: int
    rate_hz: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz)
                and (0.0 <= self.rate_hz <= 1000.0 or self.rate_hz == STREAM_OFF)):
            raise ConfigError(f"StreamRequest({self.msg_id}): rate {self.rate_hz!r} Hz not in "
                              "[0, 1000] (0 = default) nor -1 (off)")

    @classmethod
    def off(cls, msg_id: int) -> StreamRequest:
        """Stop the stream of ``msg_id`` (SET_MESSAGE_INTERVAL interval −1)."""
        return cls(int(msg_id), STREAM_OFF)

    @property
    def stops(self) -> bool:
        return self.rate_hz == STREAM_OFF

    @property
    def interval_us(self) -> float:
        if self.rate_hz == STREAM_OFF:
            return -1.0
        return 0.0 if self.rate_hz == 0.0 else round(1e6 / self.rate_hz)

    def command(self) -> Command:
        return command(M.MAV_CMD_SET_MESSAGE_INTERVAL, float(self.msg_id), self.interval_us,
                       name=f"interval {self.msg_id}")


STREAM_OFF = -1.0  # StreamRequest.rate_hz: stop the stream

COMPANION_STREAMS: tuple[StreamRequest, ...] = (
    StreamRequest(_ID_ATTITUDE, 250.0),
    StreamRequest(_ID_HIGHRES_IMU, 250.0),
    StreamRequest(_ID_LOCAL_POSITION_NED, 50.0),
    StreamRequest(_ID_HEARTBEAT, 0.0),
)


class StreamStatus(enum.Enum):
    PENDING = "pending"
    SENT = "sent"
    ACCEPTED = "accepted"
    REFUSED = "refused"
    NO_ACK = "no ack"


@dataclass(frozen=True, slots=True)
class StreamRequests:
    """Progress of the stream requests (immutable): one SET_MESSAGE_INTERVAL outstanding at a
    time (ACKs carry only the command id), each retried by :func:`command_step`."""

    requests: tuple[StreamRequest, ...]
    status: tuple[StreamStatus, ...]
    pending: PendingCommand | None = None

    @classmethod
    def start(cls, requests: Sequence[StreamRequest]) -> StreamRequests:
        reqs = tuple(requests)
        return cls(reqs, (StreamStatus.PENDING,) * len(reqs))

    @property
    def done(self) -> bool:
        """No request left to send or answer (accepted or given up)."""
        status = self.status  # (runs every step: `in` on the tuple, no generator)
        return StreamStatus.PENDING not in status and StreamStatus.SENT not in status

    @property
    def ready(self) -> bool:
        """Every stream asked for (not the stops) is accepted or given up: a stop still
        outstanding does not hold the flight back."""
        return self.done or all(s not in (StreamStatus.PENDING, StreamStatus.SENT)
                                for r, s in zip(self.requests, self.status, strict=True)
                                if not r.stops)

    @property
    def all_accepted(self) -> bool:
        return all(s is StreamStatus.ACCEPTED for s in self.status)

    def with_request(self, request: StreamRequest) -> StreamRequests:
        """One more request, sent after those before it."""
        return replace(self, requests=self.requests + (request,),
                       status=self.status + (StreamStatus.PENDING,))

    def step(self, acks: Sequence[CommandAck], now_s: float, *, retry_s: float,
             max_attempts: int) -> tuple[StreamRequests, tuple[tuple[Command, int], ...]]:
        """New progress and the ``(command, confirmation)`` pairs to send now."""
        st = self
        out: list[tuple[Command, int]] = []
        if st.pending is not None:
            i = st.status.index(StreamStatus.SENT)
            pending, outcome = command_step(st.pending, acks, now_s, retry_s=retry_s,
                                            max_attempts=max_attempts)
            if outcome is CommandOutcome.RESEND:
                return replace(st, pending=pending), ((pending.command, pending.attempts - 1),)
            if outcome is CommandOutcome.WAITING:
                return replace(st, pending=pending), ()
            final = {CommandOutcome.ACCEPTED: StreamStatus.ACCEPTED,
                     CommandOutcome.REFUSED: StreamStatus.REFUSED}.get(outcome,
                                                                        StreamStatus.NO_ACK)
            status = st.status[:i] + (final,) + st.status[i + 1:]
            st = replace(st, status=status, pending=None)
        if StreamStatus.PENDING in st.status:
            i = st.status.index(StreamStatus.PENDING)
            cmd = st.requests[i].command()
            status = st.status[:i] + (StreamStatus.SENT,) + st.status[i + 1:]
            st = replace(st, status=status, pending=PendingCommand(cmd, now_s))
            out.append((cmd, 0))
        return st, tuple(out)


# ------------------------------------------------------------------------------------------
# Parameter reads (pure)
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ParamValue:
    """A PARAM_VALUE from the autopilot: name, value (int for INT32), MAV_PARAM_TYPE."""

    name: str
    value: float | int
    param_type: int


@dataclass(frozen=True, slots=True)
class ParamFetch:
    """Reading named parameters (immutable): every missing name is re-requested each
    ``retry_s``, at most ``max_attempts`` times; ``values`` follow ``names`` (None = not yet)."""

    names: tuple[str, ...]
    values: tuple[float | int | None, ...]
    retry_s: float = 0.5
    max_attempts: int = 5
    sent_s: float = -math.inf
    attempts: int = 0

    @classmethod
    def start(cls, names: Sequence[str], *, retry_s: float = 0.5,
              max_attempts: int = 5) -> ParamFetch:
        names = tuple(names)
        for n in names:
            if not 1 <= len(n) <= 16:
                raise ConfigError(f"ParamFetch: parameter name {n!r} must have 1..16 chars")
        return cls(names, (None,) * len(names), retry_s, max_attempts)

    @property
    def done(self) -> bool:
        return all(v is not None for v in self.values)

    def failed(self, now_s: float) -> bool:
        """Some value still missing after the last attempt's wait."""
        return (not self.done and self.attempts >= self.max_attempts
                and now_s - self.sent_s >= self.retry_s)

    def value(self, name: str) -> float | int | None:
        return self.values[self.names.index(name)] if name in self.names else None

    def step(self, received: Sequence[ParamValue], now_s: float
             ) -> tuple[ParamFetch, tuple[str, ...]]:
        """New progress and the names to request now."""
        vals = list(self.values)
        for pv in received:
            if pv.name in self.names:
                vals[self.names.index(pv.name)] = pv.value
        st = replace(self, values=tuple(vals))
        missing = tuple(n for n, v in zip(st.names, vals, strict=True) if v is None)
        if not missing or now_s - st.sent_s < st.retry_s or st.attempts >= st.max_attempts:
            return st, ()
        return replace(st, sent_s=now_s, attempts=st.attempts + 1), missing


# ------------------------------------------------------------------------------------------
# The link
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AutopilotStatus:
    """The autopilot's last HEARTBEAT and when it arrived (``time_s``, the caller's clock)."""

    system_id: int
    component_id: int
    autopilot: int  # MAV_AUTOPILOT
    vehicle_type: int  # MAV_TYPE
    base_mode: int
    custom_mode: int
    system_status: int  # MAV_STATE
    time_s: float

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True, slots=True)
class StatusText:
    severity: int  # MAV_SEVERITY
    text: str
    system_id: int
    component_id: int


@dataclass(frozen=True, slots=True)
class LinkUpdate:
    """What one :meth:`CompanionLink.poll` received, and the link's state at ``time_s``.

    ``samples`` are in arrival order (sane ones only); ``acks`` are the COMMAND_ACKs addressed
    to us; ``messages`` is everything else received (any source: mission and parameter
    protocols, other components), untouched, for the layers above.
    """

    time_s: float
    samples: tuple[Measurement, ...]
    acks: tuple[CommandAck, ...]
    heartbeat_fresh: bool
    autopilot: AutopilotStatus | None
    samples_fresh: bool
    streams_ready: bool
    status_texts: tuple[StatusText, ...] = ()
    param_values: tuple[ParamValue, ...] = ()
    messages: tuple[Any, ...] = ()


_build_update = builder(LinkUpdate)  # every step: without the frozen __init__'s cost


@dataclass(slots=True)
class LinkStats:
    """Live counters of a CompanionLink (mutated in place)."""

    samples: Counter[str] = field(default_factory=Counter)  # accepted, by kind
    rejected: Counter[str] = field(default_factory=Counter)  # by "kind: reason"
    clock_resets: int = 0  # sample clock jumped back > 1 s (autopilot reboot)
    heartbeats_in: int = 0
    heartbeats_out: int = 0
    heartbeat_losses: int = 0
    acks: int = 0
    commands_out: int = 0
    setpoints_out: int = 0
    status_texts: int = 0
    streams_stopped: int = 0  # SET_MESSAGE_INTERVAL −1 asked for (stop_unread)


class CompanionLink:
    """The companion's side of one autopilot link (module docstring). Not thread-safe: one loop
    owns it. ``log`` receives STATUSTEXTs and link events as one-line strings.
    ``stop_unread``: the message ids the layers above read from the autopilot (besides the
    link's own); every other id it sends gets its stream stopped. None: nothing stopped."""

    def __init__(self, conn: MavConnection, *, target_system: int = 1,
                 target_component: int = 1,
                 streams: Sequence[StreamRequest] = COMPANION_STREAMS,
                 heartbeat_timeout_s: float = 3.0, heartbeat_period_s: float = 1.0,
                 sample_timeout_s: float = 0.5, retry_s: float = 0.5, max_attempts: int = 5,
                 limits: SampleLimits = SampleLimits(), system_status: int = M.MAV_STATE_ACTIVE,
                 stop_unread: Iterable[int] | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        for name, v in (("heartbeat_timeout_s", heartbeat_timeout_s),
                        ("heartbeat_period_s", heartbeat_period_s),
                        ("sample_timeout_s", sample_timeout_s), ("retry_s", retry_s)):
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"CompanionLink: {name} = {v!r} must be > 0 s")
        if max_attempts < 1:
            raise ConfigError(f"CompanionLink: max_attempts = {max_attempts!r} must be ≥ 1")
        self.conn = conn
        self.target = (int(target_system), int(target_component))
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.sample_timeout_s = float(sample_timeout_s)
        self.retry_s = float(retry_s)
        self.max_attempts = int(max_attempts)
        self.limits = limits
        self.system_status = system_status
        self.stats = LinkStats()
        self._log = log or (lambda s: None)
        self._stream_list = tuple(streams)
        self._streams = StreamRequests.start(self._stream_list)
        # stop_unread: the ids the layers above read from the autopilot; any other message
        # id from it gets its stream stopped, once per heartbeat session (None: keep all)
        self._reads: frozenset[int] | None = None if stop_unread is None else \
            frozenset(stop_unread) | _LINK_READS | {r.msg_id for r in self._stream_list}
        self._stopped: set[int] = set()
        self._params: ParamFetch | None = None
        # (object, its done, its ready): both are immutable, and asked about at every step
        self._streams_flags: tuple[StreamRequests | None, bool, bool] = (None, False, False)
        self._params_flags: tuple[ParamFetch | None, bool] = (None, False)
        self._autopilot: AutopilotStatus | None = None
        self._fresh = False
        self._boot_s: float | None = None
        self._next_hb_s = -math.inf
        self._heard_s = -math.inf  # last message of any kind from the autopilot
        self._last_time: dict[str, float] = {}  # sample clock per kind (autopilot boot s)
        self._last_arrival: dict[str, float] = {}  # arrival per kind (caller's clock)
        # benchmarks/realtime_loop.py only (NDOB_TIMING_DIR set): one row per setpoint sent
        # (newest ATTITUDE time_boot_ms, frame seq, monotonic wall time sent, cycle s: from
        # the poll that began the step to the setpoint sent)
        self._timing = timing_log("companion")
        self._cycle_t0 = 0.0
        self._att_ms = -1

    # -- state -----------------------------------------------------------------------------

    @property
    def target_system(self) -> int:
        return self.target[0]

    @property
    def target_component(self) -> int:
        return self.target[1]

    @property
    def autopilot(self) -> AutopilotStatus | None:
        return self._autopilot

    @property
    def streams(self) -> StreamRequests:
        return self._streams

    @property
    def params(self) -> ParamFetch | None:
        return self._params

    def param_value(self, name: str) -> float | int | None:
        return None if self._params is None else self._params.value(name)

    def silent_s(self, now_s: float) -> float:
        """How long (s) nothing has come from the autopilot; inf if nothing ever came."""
        return now_s - self._heard_s

    def heartbeat_fresh(self, now_s: float) -> bool:
        """The autopilot is alive: its heartbeat was heard, and it (any message from it) was
        heard within ``heartbeat_timeout_s`` — a lossy link that drops three 1 Hz heartbeats
        in a row while 250 Hz telemetry gets through is not a lost link."""
        return self._autopilot is not None and now_s - self._heard_s <= self.heartbeat_timeout_s

    def samples_fresh(self, now_s: float) -> bool:
        """Attitude and position samples both arrived within ``sample_timeout_s``."""
        arr = self._last_arrival
        att, pos = arr.get("attitude"), arr.get("position")
        return (att is not None and pos is not None and now_s - att <= self.sample_timeout_s
                and now_s - pos <= self.sample_timeout_s)

    def time_boot_ms(self, now_s: float) -> int:
        """The companion's own boot time in ms (for time_boot_ms fields of what it sends)."""
        if self._boot_s is None:
            self._boot_s = now_s
        return max(0, round((now_s - self._boot_s) * 1e3)) & 0xFFFFFFFF

    def time_usec(self, now_s: float) -> int:
        if self._boot_s is None:
            self._boot_s = now_s
        return max(0, round((now_s - self._boot_s) * 1e6))

    # -- sending -----------------------------------------------------------------------------

    def send_command_long(self, cmd: Command, confirmation: int = 0) -> None:
        """COMMAND_LONG ``cmd`` to the autopilot (``confirmation``: 0 first, +1 per resend)."""
        p = cmd.params
        self.conn.send(M.MAVLink_command_long_message(
            self.target[0], self.target[1], cmd.command, min(max(confirmation, 0), 255),
            p[0], p[1], p[2], p[3], p[4], p[5], p[6]))
        self.stats.commands_out += 1

    def send_setpoint(self, msg: Any) -> None:
        """Send a setpoint message built by an :class:`AutopilotProfile` (counted)."""
        if self._timing is None:
            self.conn.send(msg)
        else:
            seq = self.conn.mav.seq
            self.conn.send(msg)
            now = time.monotonic()
            self._timing.row(self._att_ms, seq, now, now - self._cycle_t0)
        self.stats.setpoints_out += 1

    def send(self, msg: Any) -> None:
        self.conn.send(msg)

    def _is_new(self, kind: str, time_s: float) -> bool:
        """A sample of ``kind`` at autopilot time ``time_s`` is taken: newer than the last
        one taken, or so much older that the autopilot restarted (else it is stale: a
        duplicate or a late, reordered datagram)."""
        last = self._last_time.get(kind)
        return last is None or time_s > last or time_s < last - _REBOOT_JUMP_S

    def brings_new_attitude(self, rm: ReceivedMessage) -> bool:
        """``rm`` is an ATTITUDE from the autopilot that :meth:`poll` will take as new (the
        real-time loop steps on these; a stale one must not add a step)."""
        msg = rm.msg
        return (msg.get_msgId() == _ID_ATTITUDE
                and (rm.system_id, rm.component_id) == self.target
                and self._is_new("attitude", msg.time_boot_ms / 1e3))

    def begin_cycle(self) -> None:
        """Timing hooks only: the cycle starts now (the caller is about to read and decode
        what arrived and pass it to :meth:`poll` as ``received``)."""
        if self._timing is not None:
            self._cycle_t0 = time.monotonic()

    def request_params(self, names: Sequence[str], now_s: float) -> None:
        """Start reading ``names`` (PARAM_REQUEST_READ, retried in :meth:`poll`)."""
        self._params = ParamFetch.start(names, retry_s=self.retry_s,
                                        max_attempts=self.max_attempts)
        self._param_step((), now_s)

    def _param_step(self, received: Sequence[ParamValue], now_s: float) -> None:
        if self._params is None:
            return
        self._params, ask = self._params.step(received, now_s)
        for name in ask:
            self.conn.send(M.MAVLink_param_request_read_message(
                self.target[0], self.target[1], name.encode("ascii"), -1))

    # -- receiving ---------------------------------------------------------------------------

    def poll(self, now_s: float, received: Sequence[ReceivedMessage] | None = None
             ) -> LinkUpdate:
        """Receive and decode what arrived, send what is due (heartbeat, retries).
        ``received``: messages the caller already read from the connection (lockstep, where
        the loop looks for the autopilot's tick first) instead of reading it here."""
        if self._timing is not None and received is None:
            self._cycle_t0 = time.monotonic()
        if self._boot_s is None:
            self._boot_s = now_s
        samples: list[Measurement] = []
        acks: list[CommandAck] = []
        texts: list[StatusText] = []
        pvals: list[ParamValue] = []
        others: list[Any] = []
        unread: list[Any] = []  # from the autopilot, for no one here (stop_unread)
        tgt_sys, tgt_comp = self.target
        for rm in self.conn.poll(0.0) if received is None else received:
            msg = rm.msg
            mid = msg.get_msgId()
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            from_target = src == self.target
            if from_target:
                # heard when it was received (a message read during a lockstep stall, e.g.
                # the last one of a plant killed mid-step, is not news at the resume)
                heard = rm.time_s if rm.time_s < now_s else now_s
                if heard > self._heard_s:
                    self._heard_s = heard
            if from_target and mid in (_ID_ATTITUDE, _ID_LOCAL_POSITION_NED, _ID_HIGHRES_IMU):
                self._take_sample(msg, now_s, samples)
            elif mid == _ID_HEARTBEAT:
                if from_target and msg.autopilot != M.MAV_AUTOPILOT_INVALID:
                    self.stats.heartbeats_in += 1
                    self._autopilot = AutopilotStatus(
                        tgt_sys, tgt_comp, msg.autopilot, msg.type, msg.base_mode,
                        msg.custom_mode, msg.system_status, now_s)
                else:
                    others.append(msg)
            elif mid == _ID_COMMAND_ACK and from_target:
                ts, tc = msg.target_system, msg.target_component
                if ts in (0, self.conn.system_id) and tc in (0, self.conn.component_id):
                    self.stats.acks += 1
                    acks.append(CommandAck(msg.command, msg.result, now_s, msg.progress,
                                           msg.result_param2))
            elif mid == _ID_STATUSTEXT:
                text = msg.text
                if isinstance(text, bytes | bytearray):
                    text = bytes(text).split(b"\0", 1)[0].decode("utf-8", "replace")
                st = StatusText(msg.severity, str(text).rstrip("\0"), *src)
                texts.append(st)
                self.stats.status_texts += 1
                self._log(f"STATUSTEXT {src[0]}/{src[1]} [{st.severity}] {st.text}")
            elif mid == _ID_PARAM_VALUE and from_target:
                try:
                    value = decode_param_value(msg)
                except ValueError:  # a MAV_PARAM_TYPE we cannot read
                    self.stats.rejected["param: bad type"] += 1
                    continue
                if not math.isfinite(value):  # never useful, and it would poison the profile
                    self.stats.rejected["param: non-finite"] += 1
                    self._log(f"PARAM_VALUE {param_name(msg.param_id)} = {value} refused")
                    continue
                if msg.param_type == MAV_PARAM_TYPE_REAL32:
                    value = shortest_float32(value)  # 0.44999998807907104 → 0.45
                pvals.append(ParamValue(param_name(msg.param_id), value, msg.param_type))
            else:
                others.append(msg)
                if from_target and self._reads is not None and mid not in self._reads:
                    unread.append(msg)
        fresh = self.heartbeat_fresh(now_s)
        if fresh and not self._fresh:
            self._log(f"autopilot {tgt_sys}/{tgt_comp} heartbeat "
                      + ("regained" if self.stats.heartbeat_losses else "heard"))
            self._streams = StreamRequests.start(self._stream_list)  # (re)request after loss
            self._stopped.clear()
        elif self._fresh and not fresh:
            self.stats.heartbeat_losses += 1
            self._log(f"autopilot {tgt_sys}/{tgt_comp} heartbeat lost "
                      f"(none for {self.heartbeat_timeout_s:g} s)")
        self._fresh = fresh
        if fresh:
            for msg in unread:  # (after a (re)start of the requests, which forgets them)
                if msg.get_msgId() not in self._stopped:
                    self._stop_stream(msg.get_msgId(), msg.get_type())
            if acks or not self._stream_flags()[1]:  # (a finished exchange: nothing to do)
                self._streams, cmds = self._streams.step(acks, now_s, retry_s=self.retry_s,
                                                         max_attempts=self.max_attempts)
                for cmd, conf in cmds:
                    self.send_command_long(cmd, conf)
            if pvals or (self._params is not None and not self._params_done()):
                self._param_step(pvals, now_s)
        if now_s >= self._next_hb_s:
            self.conn.send(M.MAVLink_heartbeat_message(
                M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                self.system_status, 3))
            self.stats.heartbeats_out += 1
            nxt = self._next_hb_s + self.heartbeat_period_s
            self._next_hb_s = nxt if nxt > now_s else now_s + self.heartbeat_period_s
        return _build_update(now_s, tuple(samples), tuple(acks), fresh, self._autopilot,
                             self.samples_fresh(now_s), self._stream_flags()[2], tuple(texts),
                             tuple(pvals), tuple(others))

    def _stream_flags(self) -> tuple[StreamRequests | None, bool, bool]:
        """(requests, done, ready) of the stream requests, worked out again only when they
        changed (they are immutable)."""
        f = self._streams_flags
        if f[0] is not self._streams:
            s = self._streams
            f = self._streams_flags = (s, s.done, s.ready)
        return f

    def _params_done(self) -> bool:
        """``self._params.done`` (a fetch is running), worked out again only when the fetch
        changed (it is immutable)."""
        p, f = self._params, self._params_flags
        assert p is not None
        if f[0] is not p:
            f = self._params_flags = (p, p.done)
        return f[1]

    def _stop_stream(self, msg_id: int, name: str) -> None:
        """Ask the autopilot to stop sending ``msg_id`` (queued after the other requests)."""
        self._stopped.add(msg_id)
        self._streams = self._streams.with_request(StreamRequest.off(msg_id))
        self.stats.streams_stopped += 1
        self._log(f"stopping the autopilot's {name} stream (not read here)")

    def _take_sample(self, msg: Any, now_s: float, out: list[Measurement]) -> None:
        sample, why = decode_sample(msg, self.limits)
        if sample is None:
            kind = {_ID_ATTITUDE: "attitude", _ID_LOCAL_POSITION_NED: "position"}.get(
                msg.get_msgId(), "imu")
            self.stats.rejected[f"{kind}: {why.value if why else '?'}"] += 1
            return
        kind = _KIND[type(sample)]
        t = sample.time_s
        last = self._last_time.get(kind)
        if last is not None:
            if not (t > last or t < last - _REBOOT_JUMP_S):  # not _is_new (inlined: 250 Hz)
                self.stats.rejected[f"{kind}: {SampleReject.STALE.value}"] += 1
                return
            if t <= last:
                self.stats.clock_resets += 1
                self._log(f"{kind} clock went back {last - t:.3f} s: autopilot restarted?")
        self._last_time[kind] = t
        self._last_arrival[kind] = now_s
        if kind == "attitude":
            self._att_ms = msg.time_boot_ms
        self.stats.samples[kind] += 1
        out.append(sample)
