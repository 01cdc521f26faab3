"""MAVLink meaning for the emulated PX4 autopilot: commands, offboard setpoints, protocol
servers and telemetry, on any number of links (transport: mavlink_bridge).

Dispatch only: every decision is the autopilot core's (sitl_plant/autopilot/core.py), which
knows nothing of MAVLink; this module decodes, calls it, and encodes the answers the way PX4
does (px4-emulation.md): one COMMAND_ACK per command addressed to the sender, NaN command
params = defaults, UNSUPPORTED for anything unknown.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from companion.types import ImuSample
from mavlink_bridge.connection import MavConnection, ReceivedMessage, timing_log
from sitl_plant.autopilot import core
from sitl_plant.autopilot.mission import MissionServer
from sitl_plant.autopilot.modes import FlightMode, decode_main_sub
from sitl_plant.autopilot.params import ParamServer
from sitl_plant.mav import streams, telemetry

M = mavlink2
_ID_TIMESYNC = M.MAVLINK_MSG_ID_TIMESYNC
_OFFBOARD_IDS = frozenset((M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
                           M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
                           M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET))
ACCEPTED, TEMP_REJECTED, DENIED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_TEMPORARILY_REJECTED, \
    M.MAV_RESULT_DENIED
UNSUPPORTED, FAILED = M.MAV_RESULT_UNSUPPORTED, M.MAV_RESULT_FAILED
FORCE_MAGIC = 21196.0


@dataclass
class Link:
    """One MAVLink link of the plant: its connection and its telemetry schedule."""

    name: str
    conn: MavConnection
    streams: streams.StreamSchedule
    stats: dict[str, int] = field(default_factory=lambda: {"rejected": 0, "commands": 0})


def _nan(x: float) -> bool:
    return not math.isfinite(x)


STATUSTEXT_LEN = 50  # one STATUSTEXT chunk
_NO_DIGITS = str.maketrans("", "", "0123456789")
_UNBUILT = object()  # publish(): a message id not built yet this step (None: not available)


@dataclass
class _TextBucket:
    tokens: float
    t_s: float
    suppressed: int = 0
    last: tuple[int, str] = (0, "")  # the latest suppressed (severity, text)


class StatusTextLimiter:
    """Rate limit for STATUSTEXT, so a flood of bad input cannot become a flood of text.

    PX4 queues mavlink_log messages in a short uORB queue and drops what overflows it; here a
    token bucket per *text family* (the text without its digits, first 32 characters:
    "thrust_norm = 1.5" and "= 1.7" are one family) lets ``burst`` through, then
    ``rate_hz``; a shared bucket (``total_burst``, ``total_rate_hz``) caps all families
    together. Nothing disappears
    silently: a family's suppressed count goes out with its latest text as
    "<text> (N suppressed)" as soon as the buckets allow (:meth:`flush`, every step): each
    text sent stands for itself and N others not sent (texts + counts = texts offered).
    At most ``max_families`` families are tracked (idle ones are forgotten first; beyond
    that, new texts share one overflow family). Times are the plant's clock (s).
    """

    def __init__(self, burst: int = 5, rate_hz: float = 1.0, total_burst: int = 20,
                 total_rate_hz: float = 10.0, max_families: int = 256) -> None:
        if burst < 1 or rate_hz <= 0.0 or total_burst < 1 or total_rate_hz <= 0.0:
            raise ValueError("StatusTextLimiter: bursts must be ≥ 1 and rates > 0")
        self.burst, self.rate_hz = float(burst), float(rate_hz)
        self.total_burst, self.total_rate_hz = float(total_burst), float(total_rate_hz)
        self.max_families = max_families
        self._fam: dict[str, _TextBucket] = {}
        self._total = _TextBucket(self.total_burst, -math.inf)
        self._pending: set[str] = set()  # families with a suppressed count to report
        self.sent = 0
        self.suppressed = 0  # texts held back (a report later sends or counts each)

    @staticmethod
    def family(text: str) -> str:
        """Digits dropped, first 32 characters (callers cut texts to 50: a longer number
        must not make a new family). str.translate: ~0.3 µs, a regex ~5 µs."""
        return text.translate(_NO_DIGITS)[:32]

    def _refill(self, b: _TextBucket, now_s: float, cap: float, rate: float) -> None:
        if now_s > b.t_s:
            b.tokens = cap if b.t_s == -math.inf else min(cap, b.tokens + (now_s - b.t_s) * rate)
            b.t_s = now_s

    def _bucket(self, key: str, now_s: float) -> tuple[str, _TextBucket]:
        b = self._fam.get(key)
        if b is not None:
            return key, b
        if len(self._fam) >= self.max_families:
            for k, old in list(self._fam.items()):  # forget families that are idle and full
                self._refill(old, now_s, self.burst, self.rate_hz)
                if old.suppressed == 0 and old.tokens >= self.burst:
                    del self._fam[k]
            if len(self._fam) >= self.max_families:
                key = "\x00overflow"
                b = self._fam.get(key)
                if b is not None:
                    return key, b
        b = self._fam[key] = _TextBucket(self.burst, now_s)
        return key, b

    def offer(self, severity: int, text: str, now_s: float) -> list[tuple[int, str]]:
        """The (severity, text) pairs to send now for this text: itself, or nothing."""
        key, b = self._bucket(self.family(text), now_s)
        self._refill(b, now_s, self.burst, self.rate_hz)
        self._refill(self._total, now_s, self.total_burst, self.total_rate_hz)
        if b.tokens >= 1.0 and self._total.tokens >= 1.0:
            b.tokens -= 1.0
            self._total.tokens -= 1.0
            self.sent += 1
            if b.suppressed:  # say what was held back, with this one
                return [(severity, self._with_count(text, b, key))]
            return [(severity, text)]
        b.suppressed += 1
        b.last = (severity, text)
        self.suppressed += 1
        self._pending.add(key)
        return []

    def flush(self, now_s: float) -> list[tuple[int, str]]:
        """Reports of suppressed texts whose buckets have refilled (cheap when none)."""
        if not self._pending:
            return []
        out = []
        self._refill(self._total, now_s, self.total_burst, self.total_rate_hz)
        for key in sorted(self._pending):  # sorted: deterministic order
            b = self._fam.get(key)
            if b is None or b.suppressed == 0:
                self._pending.discard(key)
                continue
            self._refill(b, now_s, self.burst, self.rate_hz)
            if b.tokens < 1.0 or self._total.tokens < 1.0:
                continue
            b.tokens -= 1.0
            self._total.tokens -= 1.0
            self.sent += 1
            b.suppressed -= 1  # the latest one goes out now, late: it stands for itself
            out.append((b.last[0], self._with_count(b.last[1], b, key)))
        return out

    def _with_count(self, text: str, b: _TextBucket, key: str) -> str:
        n, b.suppressed = b.suppressed, 0
        self._pending.discard(key)
        if n == 0:
            return text
        suffix = f" ({n} suppressed)"
        return text[:max(STATUSTEXT_LEN - len(suffix), 0)] + suffix


class AutopilotServer:
    """Owns the autopilot state between control steps; links are polled by the process."""

    def __init__(
        self,
        autopilot: Any,
        state: Any,
        links: list[Link],
        params: ParamServer,
        missions: MissionServer,
        *,
        system_id: int = 1,
        component_id: int = 1,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.autopilot = autopilot
        self.state = state
        self.links = links
        self.params = params
        self.missions = missions
        self.system_id = system_id
        self.component_id = component_id
        self._log = log or (lambda s: None)
        self._mission_versions = {t: missions.version(t) for t in (0, 1, 2)}
        self._last_mission_current: tuple[int, int, int] | None = None
        self.imu: ImuSample | None = None  # latest raw IMU sample, for HIGHRES_IMU
        self.on_params: Callable[[Any], None] | None = None  # plant-side parameter groups
        self._unsupported_logged: set[int] = set()  # command ids answered UNSUPPORTED
        self.texts = StatusTextLimiter()  # STATUSTEXT rate limit (sent/suppressed counts)
        self._now_s = 0.0  # the latest time seen (poll/publish), for the limiter
        # TIMESYNC answers received (sysid, compid, ts1 ns, link name), for the lockstep peer
        # logic of the process; it clears the list.
        self.timesync_replies: list[tuple[int, int, int, str]] = []
        self.offboard_setpoints = 0  # offboard setpoints taken (the real-time catch-up)
        # benchmarks/realtime_loop.py only (NDOB_TIMING_DIR set): "p" rows (sim time, ATTITUDE
        # time_boot_ms or -1, monotonic wall time after the step's telemetry went out) and
        # "c" rows (sim time, frame seq, monotonic wall time an offboard setpoint was read)
        self._timing = timing_log("plant")

    def snapshot(self) -> telemetry.Snapshot:
        ap, st = self.autopilot, self.state
        return telemetry.Snapshot.lazy(lambda: ap.telemetry(st), self.imu,
                                       ap.kinematic_telemetry(st),
                                       lambda: ap.geodetic_telemetry(st),
                                       ap.attitude_sp_active(st))

    # ------------------------------------------------------------------ incoming
    def poll_links(self, now_s: float, ready: Collection[int] | None = None) -> None:
        """Read and handle what arrived on every link; ``ready``: the file descriptors
        ``select`` found readable (links with descriptors, none of them ready, are skipped:
        a read of an empty socket costs a system call and an exception)."""
        self._now_s = now_s
        for link in self.links:
            if ready is not None:
                fds = link.conn.transport.filenos()
                if fds and not any(fd in ready for fd in fds):
                    continue
            for rm in link.conn.poll(0.0):
                try:
                    self._dispatch(link, rm, now_s)
                except Exception as exc:  # a bad message must never take the plant down
                    link.stats["rejected"] += 1
                    self._log(f"{link.name}: {rm.name} rejected: {exc!r}")

    def _ours(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system_id) and tc in (0, self.component_id, 190)

    def _dispatch(self, link: Link, rm: ReceivedMessage, now_s: float) -> None:
        msg = rm.msg
        # the messages of every lockstep step first, by id (the setpoint and the answer to
        # the tick: two per step on the chain), then the rest by name
        mid = msg.get_msgId()
        if mid == _ID_TIMESYNC:
            self._timesync(link, rm, msg, now_s)
            return
        if mid in _OFFBOARD_IDS:
            self._offboard(link, msg, now_s)
            return
        mtype = msg.get_type()
        if mtype.startswith("PARAM_"):
            res = self.params.process(msg, now_s)
            self._send_pairs(link, rm, [(m, None) for m in res.messages])
            if res.error:
                self.statustext(M.MAV_SEVERITY_WARNING, res.error[:50])
            if res.changed:
                self.autopilot = self.autopilot.with_groups(self.params.table.groups)
                if self.on_params is not None:
                    self.on_params(self.params.table)
            return
        if mtype.startswith("MISSION_"):
            seq_before = self.missions.current_seq
            res = self.missions.process(msg, now_s)
            self._send_pairs(link, rm, res.out)
            if res.error:
                self.statustext(M.MAV_SEVERITY_WARNING, res.error[:50])
            self._sync_missions(seq_before, now_s)
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if self._ours(msg):
                link.stats["commands"] += 1
                try:
                    result, reason, extra = self._command(link, msg, mtype == "COMMAND_INT",
                                                          now_s)
                except Exception as exc:  # a bug must still answer, never leave a sender hanging
                    result, reason, extra = FAILED, f"command {msg.command} failed: {exc}", []
                    self._log(f"{link.name}: command {msg.command} raised {exc!r}")
                ack = M.MAVLink_command_ack_message(msg.command, result, 0, 0,
                                                    rm.system_id, rm.component_id)
                link.conn.send_to(ack, rm.peer)
                for m in extra:
                    link.conn.send_to(m, rm.peer)
                if reason and result != ACCEPTED:
                    self.statustext(M.MAV_SEVERITY_WARNING, reason[:50])
                elif result == UNSUPPORTED and msg.command not in self._unsupported_logged:
                    self._unsupported_logged.add(msg.command)  # once per id: floods stay quiet
                    self._log(f"{link.name}: command {msg.command} unsupported")
            return
        if mtype == "PING":
            if msg.target_system == 0:  # a request: answer it, addressed to the sender
                link.conn.send_to(M.MAVLink_ping_message(msg.time_usec, msg.seq, rm.system_id,
                                                         rm.component_id), rm.peer)
            return
        # HEARTBEAT and everything else: nothing to do (routing is the bridge's job).

    def _timesync(self, link: Link, rm: ReceivedMessage, msg: Any, now_s: float) -> None:
        if msg.tc1 == 0:
            # tc1 = 0 marks a request: an answer at t = 0 (lockstep's first step) says
            # 1 ns, or a lockstep peer would take it for the plant's tick
            link.conn.send_to(M.MAVLink_timesync_message(max(1, round(now_s * 1e9)),
                                                         msg.ts1), rm.peer)
        else:  # an answer to ours: the lockstep handshake (sitl_plant.mav.process)
            self.timesync_replies.append((rm.system_id, rm.component_id, int(msg.ts1),
                                          link.name))

    def _offboard(self, link: Link, msg: Any, now_s: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, SET_ATTITUDE_TARGET, SET_ACTUATOR_CONTROL_TARGET."""
        if self._timing is not None:
            self._timing.row("c", now_s, msg.get_seq(), time.monotonic())
        if self._ours(msg):
            try:
                target = _offboard_target(msg, lambda: self.autopilot.telemetry(self.state))
                if target is not None:
                    self.state = self.autopilot.set_offboard(self.state, target, t_s=now_s)
                    self.offboard_setpoints += 1
            except ValueError as exc:
                link.stats["rejected"] += 1
                self.statustext(M.MAV_SEVERITY_WARNING, f"setpoint rejected: {exc}"[:50])

    def _send_pairs(self, link: Link, rm: ReceivedMessage, pairs: list[tuple[Any, Any]]) -> None:
        # Protocol answers go back to the transport peer the request came from.
        for m, _partner in pairs:
            link.conn.send_to(m, rm.peer)

    def _apply(self, result: tuple[Any, core.CommandResult]) -> core.CommandResult:
        """Take the core's new state and publish the events the command caused."""
        self.state, res = result
        for ev in res.events:
            self._event(ev)
        return res

    def _sync_missions(self, seq_before: int, now_s: float) -> None:
        ap = self.autopilot
        for t, setter in ((0, ap.set_mission), (1, ap.set_fence)):
            v = self.missions.version(t)
            if v != self._mission_versions[t]:
                self._mission_versions[t] = v
                res = self._apply(setter(self.state, self.missions.mission(t), t_s=now_s))
                if not res.accepted:
                    self.statustext(M.MAV_SEVERITY_WARNING, res.reason[:50])
        self._mission_versions[2] = self.missions.version(2)
        cur = self.missions.current_seq
        if cur != seq_before:
            self._apply(ap.set_current(self.state, cur, t_s=now_s))

    # ------------------------------------------------------------------ commands
    def _command(self, link: Link, msg: Any, is_int: bool, now_s: float
                 ) -> tuple[int, str, list[Any]]:
        c = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        ap, st = self.autopilot, self.state
        if c == M.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, int(p[0]) if not _nan(p[0]) else -1)
        if c == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ACCEPTED, "", [telemetry.autopilot_version(self.system_id)]
        if c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if _nan(p[0]) or _nan(p[1]):
                return DENIED, "message interval: NaN", []
            try:
                link.streams.set_interval(int(p[0]), p[1], now_s)
            except ValueError as exc:
                return DENIED, str(exc), []
            return ACCEPTED, "", []
        if c == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0]) if not _nan(p[0]) else -1
            return ACCEPTED, "", [M.MAVLink_message_interval_message(
                mid, link.streams.interval_us(mid))]
        nan = float("nan")
        if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
            force = p[1] == FORCE_MAGIC
            if p[0] == 1.0:
                r = self._apply(ap.arm(st, force, t_s=now_s))
            elif p[0] == 0.0:
                r = self._apply(ap.disarm(st, force, t_s=now_s))
            else:
                return DENIED, "arm: param1 must be 0 or 1", []
            return r.result, "", []
        if c == M.MAV_CMD_NAV_TAKEOFF:
            z = msg.z if is_int else msg.param7  # AMSL altitude; NaN = MIS_TAKEOFF_ALT
            r = self._apply(ap.takeoff(st, float(z), t_s=now_s))  # ±Inf: the core denies it
            return r.result, "", []
        if c == M.MAV_CMD_NAV_LAND:
            r = self._apply(ap.land(st, t_s=now_s))
            return r.result, "", []
        if c == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            r = self._apply(ap.set_mode(st, FlightMode.AUTO_RTL, t_s=now_s))
            return r.result, "", []
        if c == M.MAV_CMD_DO_SET_MODE:
            if _nan(p[0]) or _nan(p[1]):
                return DENIED, "set mode: NaN", []
            if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return UNSUPPORTED, "set mode: only custom (PX4) modes", []
            try:
                mode = decode_main_sub(int(p[1]), 0 if _nan(p[2]) else int(p[2]))
            except ValueError as exc:
                return UNSUPPORTED, str(exc), []
            r = self._apply(ap.set_mode(st, mode, t_s=now_s))
            return r.result, "", []
        if c == M.MAV_CMD_DO_REPOSITION:
            if is_int:  # lat/lon degE7 in x/y (0, 0 = keep), altitude AMSL in z
                keep = msg.x == 0 and msg.y == 0
                lat, lon = (nan, nan) if keep else (msg.x * 1e-7, msg.y * 1e-7)
                alt = float(msg.z)
            else:
                lat, lon, alt = float(msg.param5), float(msg.param6), float(msg.param7)
            r = self._apply(ap.reposition(st, lat, lon, alt, float(p[3]), float(p[0]),
                                          t_s=now_s))
            return r.result, "", []
        if c == M.MAV_CMD_DO_CHANGE_SPEED:
            if _nan(p[1]):
                return DENIED, "change speed: NaN speed", []
            kind = 1 if _nan(p[0]) else int(p[0])
            r = self._apply(ap.change_speed(st, float(p[1]), kind, t_s=now_s))
            return r.result, "", []
        if c == M.MAV_CMD_MISSION_START:
            first = None if _nan(p[0]) else int(p[0])
            r = self._apply(ap.mission_start(st, first, t_s=now_s))
            return r.result, "", []
        return UNSUPPORTED, "", []

    def _request_message(self, link: Link, mid: int) -> tuple[int, str, list[Any]]:
        if mid == streams.AUTOPILOT_VERSION:
            return ACCEPTED, "", [telemetry.autopilot_version(self.system_id)]
        snap = self.snapshot()
        if mid == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            return ACCEPTED, "", [telemetry.gps_global_origin(self.autopilot.origin, snap)]
        if mid == streams.HEARTBEAT:
            return ACCEPTED, "", [telemetry.heartbeat(snap)]
        m = telemetry.build(mid, snap)
        if m is None:
            return DENIED, f"message {mid} not available", []
        return ACCEPTED, "", [m]

    # ------------------------------------------------------------------ outgoing
    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT on every link, through the rate limit (:class:`StatusTextLimiter`)."""
        for sev, txt in self.texts.offer(severity, text, self._now_s):
            self._send_text(sev, txt)

    def _send_text(self, severity: int, text: str) -> None:
        msg = M.MAVLink_statustext_message(severity, text.encode()[:STATUSTEXT_LEN], 0, 0)
        for link in self.links:
            link.conn.send(msg)
        self._log(f"STATUSTEXT {text}")

    def publish(self, now_s: float, events: list[Any], *, first: Collection[str] = (),
                then: Callable[[], None] | None = None) -> None:
        """Events of the last control step, then whatever telemetry is due on each link
        (each link's messages go out together: one datagram, not one per message).

        ``first`` (link names) are served and written before the other links are served;
        ``then()`` is called just before they are written (what it sends on them goes out
        with their telemetry). The lockstep plant sends its peer's tick there, so that the
        peer starts its step while the plant packs the ground station's telemetry."""
        links = self.links
        now = [link for link in links if not first or link.name in first]
        later = [link for link in links if first and link.name not in first]
        for link in links:
            link.conn.hold()
        unwritten = links
        built: dict[int, Any] = {}  # one message per id and step, packed for each link
        try:
            snap, changed = self._publish_common(now_s, events)
            for link in now:
                self._serve(link, now_s, snap, changed, built)
            if then is not None:
                then()
            if later:
                for link in now:
                    link.conn.flush()
                unwritten = later
                for link in later:
                    self._serve(link, now_s, snap, changed, built)
        finally:
            for link in unwritten:
                link.conn.flush()
        if self._timing is not None:
            att = built.get(streams.ATTITUDE)
            self._timing.row("p", now_s, -1 if att is None else att.time_boot_ms,
                             time.monotonic())

    def _publish_common(self, now_s: float, events: list[Any]) -> tuple[Any, bool]:
        """What goes to every link this step (events, STATUSTEXT, parameter and mission
        exchanges); the telemetry snapshot, and whether the mission progress changed."""
        self._now_s = now_s
        for ev in events:
            self._event(ev)
        for sev, txt in self.texts.flush(now_s):
            self._send_text(sev, txt)
        for m in self.params.poll(now_s):
            for link in self.links:
                link.conn.send(m)
        for m, _peer in self.missions.poll(now_s):
            for link in self.links:
                link.conn.send(m)
        snap = self.snapshot()
        st = self.state  # (the snapshot's mission fields, read without building it all)
        seq, total = st.mission_seq, len(st.mission)
        if total and 0 <= seq < total and seq != self.missions.current_seq:
            self.missions.set_current_seq(seq)  # the executor advanced
        mc = (seq, total, st.mission_state)
        changed = mc != self._last_mission_current
        self._last_mission_current = mc
        return snap, changed

    @staticmethod
    def _serve(link: Link, now_s: float, snap: Any, changed: bool,
               built: dict[int, Any]) -> None:
        """Send ``link`` the telemetry due on it (``built``: messages already built this
        step, by id; each is built once and packed for each link)."""
        due = link.streams.due(now_s)
        if changed and streams.MISSION_CURRENT not in due:
            due.append(streams.MISSION_CURRENT)
        for mid in due:
            m = built.get(mid, _UNBUILT)
            if m is _UNBUILT:
                m = built[mid] = telemetry.build(mid, snap)
            if m is not None:
                link.conn.send(m)

    def _event(self, ev: Any) -> None:
        if isinstance(ev, core.StatusText):
            self.statustext(ev.severity, ev.text)
        elif isinstance(ev, core.MissionItemReached):
            m = M.MAVLink_mission_item_reached_message(ev.seq)
            for link in self.links:
                link.conn.send(m)


def _offboard_target(msg: Any, telemetry: Callable[[], Any]) -> Any | None:
    """Decode an offboard setpoint message into the core's target type (type_mask rules).
    ``telemetry()`` is called only for body-frame setpoints (it costs ~0.1 ms: a setpoint
    flood must not make the loop late)."""
    mtype = msg.get_type()
    if mtype == "SET_POSITION_TARGET_LOCAL_NED":
        tm = msg.type_mask
        body = (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_FRD)
        if msg.coordinate_frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED,
                                        *body):
            raise ValueError(f"frame {msg.coordinate_frame} unsupported")
        pos = None if tm & 0b111 == 0b111 else np.array([msg.x, msg.y, msg.z], float)
        vel = None if tm & 0b111000 == 0b111000 else np.array([msg.vx, msg.vy, msg.vz], float)
        acc = None if tm & 0b111000000 == 0b111000000 else np.array([msg.afx, msg.afy, msg.afz],
                                                                       float)
        yaw = None if tm & (1 << 10) else float(msg.yaw)
        yaw_rate = None if tm & (1 << 11) else float(msg.yaw_rate)
        if msg.coordinate_frame in body:  # as PX4: body axes rotated by the heading only
            for name, v in (("pos_ned_m", pos), ("vel_ned_m_s", vel), ("acc_ned_m_s2", acc)):
                if v is not None and not math.isfinite(sum(v.tolist())):
                    # refused as the core refuses it, before the rotation computes with it
                    raise ValueError(f"{name}: non-finite value in {v.tolist()}")
            tel = telemetry()
            psi = float(tel.euler_rad[2])
            c, s = math.cos(psi), math.sin(psi)
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            vel = None if vel is None else rot @ vel
            acc = None if acc is None else rot @ acc
            if pos is not None:
                pos = np.asarray(tel.pos_ned_m, float) + rot @ pos
        return core.PositionTarget(pos, vel, acc, yaw, yaw_rate)
    if mtype == "SET_ATTITUDE_TARGET":
        tm = msg.type_mask
        q = None if tm & (1 << 7) else np.array(msg.q, float)
        rates = None if tm & 0b111 == 0b111 else np.array(
            [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate], float)
        if q is not None and tm & 0b111 == 0b111:
            rates = None
        return core.AttitudeTarget(q, rates if q is None else None, float(msg.thrust))
    if mtype == "SET_ACTUATOR_CONTROL_TARGET":
        if msg.group_mlx != 0:
            raise ValueError("actuator control group must be 0 (the eight motors)")
        return core.MotorTarget(tuple(msg.controls))
    return None
