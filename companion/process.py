"""The companion process: EKF + NDOB (or PID) flying an autopilot over MAVLink.

:class:`Companion` is fully configured at construction and owns one
:class:`~companion.mavlink.link.CompanionLink`. Each :meth:`Companion.step` (250 Hz):

1. ``link.poll(now)``: heartbeat out, streams requested, samples decoded;
2. the EKF (:func:`~companion.estimation.ekf.ekf_step`) on the new ATTITUDE /
   LOCAL_POSITION_NED / HIGHRES_IMU samples;
3. the :class:`~companion.mavlink.offboard.OffboardMachine` (OFFBOARD, arm, climb to the
   helix's start, fly, hand back);
4. for its Setpoint, per ``mode``:

   * ``position``: SET_POSITION_TARGET_LOCAL_NED (the autopilot's cascade flies it);
   * ``attitude``: the NDOB position loop in the companion (observer fed the last thrust along
     the *measured* body z axis), η_d → quaternion, thrust normalised with MPC_THR_HOVER →
     SET_ATTITUDE_TARGET (the autopilot's attitude loop inside); ``pid``: PX4-style cascade's
     attitude and thrust setpoint instead;
   * ``motors``: the whole cascade and allocation → SET_ACTUATOR_CONTROL_TARGET (plant only).

**Clocks.** ``now_s`` is the companion's clock (monotonic in :meth:`run`, simulation time in
lockstep tests). The samples carry the autopilot's boot time; the EKF runs in that clock at
``now_s + offset``, ``offset = max(sample.time_s − arrival now_s)`` over the samples (the
offset seen with the least latency), never before the filter's own time. With two clocks
(``run``, or ``shared_clock=False``) the held maximum is forgotten at ``OFFSET_FORGET_S_S``
(1 ms/s), so that an autopilot clock slower than ours (its crystal's drift: ~10⁻⁴) is
followed: an all-time maximum would make every sample look older and older, until the EKF
rejected them (``EKF_MAX_LAT``). Slowly: a latency that grows is still seen as the
samples' age, which the EKF compensates, for tens of seconds (a window of the last second
took a 50 ms latency step for a clock offset within a second). In lockstep, and in a
simulation that steps the companion on the autopilot's clock, the clocks are one.

**Trajectory.** The paper's helix (a_x 2 m, a_y 1 m, ω π/2 rad/s, climb 0.5 m/s) placed when
the first estimate exists: its start (t = 0) is ``climb_m`` above the vehicle's position.
"""

from __future__ import annotations

import argparse
import math
import select
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as M

from companion.airframe import allocator, load_airframe, motor_model, vehicle_model
from companion.control.ndob import (
    NdobController,
    NdobGains,
    position_init,
    position_step,
    thrust_vector_to_attitude,
)
from companion.control.pid import PidController, PidGains, PidState, pid_cascade_step
from companion.estimation.ekf import EkfConfig, EkfState, ekf_init, ekf_step, warm_up
from companion.flightlog import FlightLog
from companion.flightplan import load_flight_plan
from companion.frozen import builder
from companion.geo import GeoPoint, MapProjection
from companion.geometry import body_z_ned, euler_to_quat
from companion.linkhealth import (
    LinkHealthInputs,
    LinkHealthMonitor,
    LinkHealthParams,
    LinkHealthState,
)
from companion.mavlink.link import CompanionLink, LinkUpdate, companion_connection
from companion.mavlink.mission_client import READS as MISSION_CLIENT_READS
from companion.mavlink.mission_client import (
    DownloadPhase,
    MissionClient,
    MissionDownload,
    MissionPath,
    mission_path,
)
from companion.mavlink.offboard import (
    OffboardConfig,
    OffboardInputs,
    OffboardMachine,
    OffboardState,
    Phase,
    SendCommand,
    Setpoint,
    SetpointKind,
    Status,
)
from companion.mavlink.profile import Mode, Px4Profile, command
from companion.params import ConfigError, specs
from companion.threads import single_threaded_blas
from companion.trajectory import Helix, Trajectory
from companion.types import AttitudeSample, ImuSample, PositionSample, StateEstimate
from companion.waypoints import MinSnapTrajectory
from mavlink_bridge.cli import (
    Security,
    add_security_arguments,
    describe_security,
    security_counters,
    security_from_args,
)
from mavlink_bridge.connection import ReceivedMessage
from mavlink_bridge.params import ParamServer, ParamTable
from mavlink_bridge.sched import (
    add_rt_arguments,
    apply_rt_priority,
    freeze_startup_objects,
)
from mavlink_bridge.signing import SigningConfig, SourceAllowList
from mavlink_bridge.transport import Transport, TransportError, open_transport

MODES = ("motors", "attitude", "position")
CONTROLLERS = ("ndob", "pid")
CONTROL_DT_S = 0.004  # 250 Hz
_ACTIVE = (SetpointKind.GOTO, SetpointKind.TRAJECTORY)
# Motor-mode take-off (PX4: COM_SPOOLUP_TIME 1 s, then MPC_TKO_RAMP_T): idle, then a ramp of
# the collective (fractions of the hover thrust) until the vehicle has risen LIFTOFF_M.
LIFTOFF_M = 0.1
# s/s: the rate at which the clock offset's held maximum is forgotten ("Clocks"): 10× a
# crystal's drift, half the link monitor's lag forgetting (LH_LAG_FORGET)
OFFSET_FORGET_S_S = 1e-3
SPOOLUP_S = 1.0
TAKEOFF_RAMP_S = 1.5
IDLE_THRUST = 0.15
TAKEOFF_THRUST = 1.25
_ID_TIMESYNC = M.MAVLINK_MSG_ID_TIMESYNC
_ID_GPS_GLOBAL_ORIGIN = M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
_ID_EXTENDED_SYS_STATE = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
_CMD_REQUEST_MESSAGE = M.MAV_CMD_REQUEST_MESSAGE
# what the companion reads from the autopilot besides CompanionLink's own (stop_unread)
_READS = MISSION_CLIENT_READS | {
    _ID_TIMESYNC, _ID_GPS_GLOBAL_ORIGIN, _ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_READ, M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    M.MAVLINK_MSG_ID_PARAM_SET}


@dataclass(frozen=True, slots=True)
class CompanionConfig:
    """What the companion flies and how (times in s, lengths in m)."""

    mode: str = "motors"  # motors | attitude | position
    controller: str = "ndob"  # ndob | pid
    airframe: str = "octo_x"
    duration_s: float | None = None  # FLY this long (None: until stopped)
    handback: Mode = Mode.HOLD
    climb_m: float = 2.0  # the helix starts this far above the first estimate
    helix_amp_x_m: float = 2.0
    helix_amp_y_m: float = 1.0
    helix_omega_rad_s: float = math.pi / 2.0
    helix_climb_m_s: float = 0.5
    dt_s: float = CONTROL_DT_S
    # A given trajectory (absolute local NED, e.g. a scenario's [trajectory]) replaces the
    # helix placed relative to the vehicle; "mission" (trajectory_source) the uploaded mission.
    trajectory: Trajectory | None = None
    trajectory_source: str = "helix"  # helix | given | mission
    start_at_s: float | None = None  # FLY from this autopilot time (see OffboardConfig)
    ndob_gains: NdobGains = NdobGains()
    pid_gains: PidGains = PidGains()
    mission_speed_m_s: float = 1.0
    mission_acc_m_s2: float = 1.0
    # link health thresholds (companion/linkhealth.py); None: not monitored
    link_health: LinkHealthParams | None = LinkHealthParams()
    # the link is the companion's own (PX4's TELEM2, onboard mode): stop the autopilot's
    # streams it does not read (CompanionLink stop_unread); never on a shared link
    stop_unread_streams: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"CompanionConfig.mode = {self.mode!r}: one of {', '.join(MODES)}")
        if self.controller not in CONTROLLERS:
            raise ConfigError(f"CompanionConfig.controller = {self.controller!r}: one of "
                              f"{', '.join(CONTROLLERS)}")
        if not (math.isfinite(self.dt_s) and 1e-4 <= self.dt_s <= 0.1):
            raise ConfigError(f"CompanionConfig.dt_s = {self.dt_s!r}: must be in [1e-4, 0.1] s")
        if self.trajectory_source not in ("helix", "given", "mission"):
            raise ConfigError(f"CompanionConfig.trajectory_source = {self.trajectory_source!r}: "
                              "one of helix, given, mission")
        if (self.trajectory is not None) != (self.trajectory_source == "given"):
            raise ConfigError("CompanionConfig: trajectory given iff trajectory_source is 'given'")
        if self.start_at_s is not None and not (math.isfinite(self.start_at_s)
                                                and self.start_at_s >= 0.0):
            raise ConfigError(f"CompanionConfig.start_at_s = {self.start_at_s!r}: must be ≥ 0 s")
        for name in ("mission_speed_m_s", "mission_acc_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.05 <= v <= 20.0):
                raise ConfigError(f"CompanionConfig.{name} = {v!r}: must be in [0.05, 20]")
        if not (math.isfinite(self.climb_m) and 0.0 <= self.climb_m <= 50.0):
            raise ConfigError(f"CompanionConfig.climb_m = {self.climb_m!r}: must be in [0, 50]")


class Companion:
    """One companion on one transport (module docstring). ``clock`` stamps received messages
    (default monotonic; the simulation clock in lockstep); ``log`` gets one-line strings;
    ``log_path``: the flight log CSV (:mod:`companion.flightlog`), written as it goes;
    ``signing`` / ``allow_sources``: MAVLink 2 signing and the command allow-list of the link
    (:mod:`mavlink_bridge.signing`); ``log_thread``: the flight log is written by a background
    thread (``False``: in the loop, for lockstep). ``shared_clock``: ``clock`` is the
    autopilot's own (the default when a clock is given: a simulation stepping both), so the
    clock offset is not forgotten ("Clocks"); ``False`` for a clock of our own."""

    def __init__(self, transport: Transport, config: CompanionConfig = CompanionConfig(), *,
                 clock: Callable[[], float] | None = None,
                 log: Callable[[str], None] | None = None,
                 log_path: Path | None = None,
                 signing: SigningConfig | None = None,
                 allow_sources: SourceAllowList | None = None,
                 log_thread: bool = True, shared_clock: bool | None = None) -> None:
        self.config = config
        # two clocks (ours, the autopilot's): the offset's held maximum is forgotten
        self._forget_offset = not (clock is not None if shared_clock is None else shared_clock)
        self._log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self._tick_s = 0.0  # lockstep: the autopilot's last tick (the connection's clock)
        self._lockstep = False
        self._streams_were_ready = False  # the link monitor counts samples from then on
        # The link monitor steps after the step's command is out (off the input-to-command
        # path); its verdict counts from the next step. In lockstep what it sends (a TIMESYNC
        # request) waits for the next step's datagram, so the run stays deterministic.
        self._degraded: str | None = None
        self._next_sends: list = []
        self.link = CompanionLink(
            companion_connection(transport, clock=clock or self._clock, signing=signing,
                                 allow_sources=allow_sources, log=self._log), log=self._log,
            stop_unread=_READS if config.stop_unread_streams else None)
        self._wall_clock = clock is None
        self.airframe = load_airframe(config.airframe)
        self.vehicle = vehicle_model(self.airframe)
        self.profile = Px4Profile.for_airframe(self.airframe)
        self.ekf_config = EkfConfig()
        self.ndob_gains = config.ndob_gains
        self.pid_gains = config.pid_gains
        alloc = allocator(self.airframe, "rotors")
        self.ndob = NdobController(self.ndob_gains, self.vehicle, alloc,
                                   motor_model(self.airframe, "rotors"), config.dt_s)
        self.pid = PidController(self.pid_gains, self.vehicle, alloc)
        self._alloc = alloc
        # The controller gains are parameters of the companion component, so a ground station
        # (through the bridge) reads and tunes them live, within their declared bounds.
        conn = self.link.conn
        self.params = ParamServer(ParamTable((self.ndob_gains, self.pid_gains)),
                                  sysid=conn.system_id, compid=conn.component_id)
        self.machine: OffboardMachine | None = None  # built once the first estimate exists
        self.state: OffboardState | None = None
        self.ekf: EkfState | None = None
        self.estimate: StateEstimate | None = None
        self.reference: Setpoint | None = None  # the last setpoint streamed
        self.trajectory: Trajectory | None = None
        self.mission: MissionPath | None = None
        self.stop_requested = False
        self.fatal: str | None = None  # gave up before OFFBOARD (e.g. no mission)
        self.fault_reason: str | None = None  # the controller failed: hand back, never again
        self.steps = 0
        self.statuses: list[str] = []
        self._ctrl: object | None = None  # controller state while active (GOTO/FLY/HANDBACK)
        self._thrust_prev_n = self.vehicle.mass_kg * 9.81  # attitude mode: last thrust sent
        self._offset_s = -math.inf  # autopilot clock − companion clock (least latency)
        self._offset_now_s = 0.0  # our time at the last estimate step (the forgetting)
        self._att: AttitudeSample | None = None
        self._pos: PositionSample | None = None
        self._imu: ImuSample | None = None
        self._params_requested = False
        self._started_s = math.nan
        self._out: tuple | None = None  # what the controller produced this step (for the log)
        self._ground_z_m = 0.0  # motors mode: NED z where the vehicle was armed
        self._armed_s: float | None = None  # motors mode: take-off started (on the ground)
        self._airborne = False
        self._landed_state = M.MAV_LANDED_STATE_UNDEFINED  # EXTENDED_SYS_STATE, last heard
        self._mission_client: MissionClient | None = None
        self._mission_dl: MissionDownload | None = None
        self._origin: GeoPoint | None = None
        self._origin_asked_s = -math.inf
        self.flight_log = FlightLog(log_path, _PHASES, background=log_thread) \
            if log_path is not None else None
        warm_up()  # the compiled EKF step now, not in a lockstep step (the plant waits 3 s)
        # link health: TIMESYNC round trips, sample loss and gaps (degraded → Hold)
        lh = config.link_health
        self.health = LinkHealthMonitor(lh) if lh is not None else None
        self.health_state: LinkHealthState | None = \
            self.health.init() if self.health is not None else None
        self._timesync_answers: list[int] = []
        self._log_row: tuple | None = None  # the last step's flight-log row, not written yet
        self._ap_seen: tuple = (None, None, None, None)  # _control's decoded heartbeat

    def _clock(self) -> float:
        return self._tick_s if self._lockstep else time.monotonic()

    # -- state -----------------------------------------------------------------------------

    @property
    def phase(self) -> Phase:
        if self.fatal is not None and self.state is None:
            return Phase.ABORTED
        return Phase.CONNECTING if self.state is None else self.state.phase

    @property
    def finished(self) -> bool:
        return self.phase.terminal

    # -- the step --------------------------------------------------------------------------

    def step(self, now_s: float, received: Sequence[ReceivedMessage] | None = None) -> None:
        """One control step at ``now_s`` (companion clock, s): receive (``received``: messages
        already read from the connection, else read here), estimate, decide, send; then
        the link monitor and the flight-log row."""
        u = self._receive(now_s, received)
        self._control(u, now_s)
        self._after_command(u, now_s)
        self._write_log()

    def _after_command(self, u: LinkUpdate, now_s: float) -> None:
        """What is not on the path from the samples to the command: the link monitor's step
        on this step's arrivals (its verdict is the next step's ``link_degraded``)."""
        self._degraded = self._link_health(u, now_s)

    def _receive(self, now_s: float, received: Sequence[ReceivedMessage] | None) -> LinkUpdate:
        if self._started_s != self._started_s:
            self._started_s = now_s
        link = self.link
        if not self._params_requested:
            link.request_params(self.profile.required_params, now_s)
            self._params_requested = True
        u = link.poll(now_s, received)
        for pv in u.param_values:
            if pv.name in self.profile.required_params:
                try:
                    self.profile = self.profile.with_param(pv.name, float(pv.value))
                except ConfigError as exc:  # e.g. MPC_THR_HOVER 5.0: keep the old value
                    self._log(f"companion: autopilot parameter refused: {exc}")
        self._serve_params(u.messages, now_s)
        for msg in u.messages:
            mid = msg.get_msgId()
            if mid == _ID_TIMESYNC and msg.tc1 == 0 and not self._lockstep:
                # answered as MAVSDK and PX4 do (in lockstep the loop answers after the step)
                link.send(M.MAVLink_timesync_message(max(1, round(now_s * 1e9)), msg.ts1))
            elif mid == _ID_TIMESYNC and msg.tc1 != 0 and _source(msg) == link.target:
                self._timesync_answers.append(int(msg.ts1))  # an answer to our request
            elif mid == _ID_GPS_GLOBAL_ORIGIN and _source(msg) == link.target:
                try:
                    self._origin = GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7,
                                            msg.altitude * 1e-3)
                except ValueError as exc:  # e.g. latitude 200°: refused, the origin kept
                    link.stats.rejected["gps origin: invalid"] += 1
                    self._log(f"companion: GPS_GLOBAL_ORIGIN refused: {exc}")
            elif mid == _ID_EXTENDED_SYS_STATE and _source(msg) == link.target:
                self._landed_state = int(msg.landed_state)
        return u

    def _control(self, u: LinkUpdate, now_s: float) -> None:
        link = self.link
        if self._next_sends:  # (lockstep: the link monitor's, from the last step)
            for m in self._next_sends:
                link.send(m)
            self._next_sends.clear()
        self._estimate(u.samples, now_s)
        degraded = self._degraded
        if self.machine is None:
            if self.fatal is not None:
                return
            if self.estimate is None:
                if now_s - self._started_s > 30.0 and self.state is None:
                    self._fail("no estimate after 30 s")
                return
            if self.config.trajectory_source == "mission" and not self._mission_ready(u, now_s):
                return
            self._build_machine(self.estimate)
        assert self.machine is not None and self.state is not None
        ap = u.autopilot
        seen = self._ap_seen  # (status, profile, mode, error): a new status once a second
        if seen[0] is not ap or seen[1] is not self.profile:
            prof = self.profile
            seen = self._ap_seen = (
                ap, prof, prof.decode_mode(ap.base_mode, ap.custom_mode) if ap else None,
                prof.check_autopilot(ap.autopilot) if ap else None)
        inp = _build_inputs(  # (OffboardInputs: every field, by name)
            heartbeat_fresh=u.heartbeat_fresh, armed=ap.armed if ap else False, mode=seen[2],
            estimate=self.estimate, samples_fresh=u.samples_fresh,
            link_ready=u.streams_ready and self.profile.ready, acks=u.acks,
            stop_requested=self.stop_requested, autopilot_error=seen[3],
            link_degraded=degraded, fault=self.fault_reason)
        self.state, actions = self.machine.step(self.state, inp, now_s)
        self._out = None
        sp_sent: Setpoint | None = None
        for act in actions:
            if isinstance(act, Setpoint):
                try:
                    self._setpoint(act, now_s)
                except ValueError as exc:
                    # e.g. a diverged estimate: nothing is sent this step, and the machine
                    # hands back to the autopilot's Hold next step (as for a degraded link)
                    if self.fault_reason is None:
                        self.fault_reason = str(exc)[:80]
                        self._log(f"companion: controller fault: {exc}")
                sp_sent = act
            elif isinstance(act, SendCommand):
                link.send_command_long(act.command, act.confirmation)
            elif isinstance(act, Status):
                self.statuses.append(act.text)
                link.send(M.MAVLink_statustext_message(act.severity, act.text.encode(), 0, 0))
                self._log(f"companion: {act.text}")
        if self.flight_log is not None and sp_sent is not None and self.estimate is not None:
            o = self._out or (None, math.nan, None, None, None)
            self._log_row = (now_s + (self._offset_s if self._wall_clock else 0.0),
                             _PHASES.index(self.state.phase.value), sp_sent.t_traj_s,
                             sp_sent.reference, self.estimate, *o)
        self.steps += 1

    def _write_log(self) -> None:
        """Write the flight-log row of the last step (lockstep: after the step's answer is
        out, so that the plant steps meanwhile; the row's values are immutable)."""
        if self._log_row is not None:
            assert self.flight_log is not None
            row, self._log_row = self._log_row, None
            self.flight_log.step(*row)

    def _link_health(self, u: LinkUpdate, now_s: float) -> str | None:
        """Step the link monitor (TIMESYNC request out when due); the reason the link is
        degraded, or None."""
        if self.health is None or self.health_state is None or self.finished:
            return None  # (done or aborted: nothing more is sent but the heartbeat)
        # Attitude samples count from the moment our stream requests were answered: before,
        # ATTITUDE comes at the autopilot's default rate, which the monitor's loss ratio
        # (against LH_ATT_T) would take for loss (a lost request, retried, can make that
        # last a second and more).
        if not self._streams_were_ready:
            self._streams_were_ready = u.streams_ready
        times = tuple(s.time_s for s in u.samples if isinstance(s, AttitudeSample)) \
            if self._streams_were_ready else ()
        self.health_state, out = self.health.step(
            self.health_state, LinkHealthInputs(tuple(self._timesync_answers), times), now_s)
        self._timesync_answers.clear()
        st = self.health_state
        if out.timesync_request_ns is not None:
            req = M.MAVLink_timesync_message(0, out.timesync_request_ns)
            if self._lockstep:
                self._next_sends.append(req)
            else:
                self.link.send(req)
        if out.became_degraded:
            self._log(f"companion: link degraded ({st.reason}) after {st.rtt_measured} "
                      f"round trips, last {st.rtt_s * 1e3:.1f} ms")
        elif out.became_healthy:
            self._log(f"companion: link healthy again (rtt {st.rtt_s * 1e3:.1f} ms, loss "
                      f"{100 * st.loss:.0f} %)")
        return st.reason if st.degraded else None

    def _fail(self, reason: str) -> None:
        self.fatal = reason
        self._log(f"companion: {reason}")
        self.statuses.append(reason)
        self.link.send(M.MAVLink_statustext_message(3, reason.encode()[:50], 0, 0))

    def _mission_ready(self, u: LinkUpdate, now_s: float) -> bool:
        """Download the mission and the local origin; True once the path is built."""
        link = self.link
        if not u.heartbeat_fresh:
            return False
        if self._origin is None and now_s - self._origin_asked_s >= 1.0:
            link.send_command_long(command(_CMD_REQUEST_MESSAGE, float(_ID_GPS_GLOBAL_ORIGIN),
                                           name="REQUEST_MESSAGE"))
            self._origin_asked_s = now_s
        if self._mission_client is None:
            self._mission_client = MissionClient(
                target=link.target, own=(link.conn.system_id, link.conn.component_id))
            self._mission_dl, out = self._mission_client.start(now_s)
        else:
            assert self._mission_dl is not None
            self._mission_dl, out = self._mission_client.step(self._mission_dl, u.messages,
                                                              now_s)
        for m in out:
            link.send(m)
        dl = self._mission_dl
        assert dl is not None
        if dl.phase is DownloadPhase.FAILED:
            self._fail(f"mission download failed: {dl.reason}")
            return False
        if dl.phase is not DownloadPhase.DONE or self._origin is None:
            return False
        try:
            assert self.estimate is not None
            self.mission = mission_path(dl.waypoints, MapProjection(self._origin),
                                        self.estimate.pos_ned_m)
        except ValueError as exc:
            self._fail(f"mission not flyable: {exc}")
            return False
        self._log(f"companion: mission of {len(dl.waypoints)} item(s) downloaded, "
                  f"{len(self.mission.points_ned_m)} point(s) to fly")
        return True

    def _serve_params(self, messages: tuple, now_s: float) -> None:
        """PARAM_* addressed to this component; a change takes effect at the next step (the
        controllers are rebuilt with the new gains and keep their state)."""
        out: list = []
        for msg in messages:
            if msg.get_type().startswith("PARAM_"):
                res = self.params.process(msg, now_s)
                out.extend(res.messages)
                if res.error:
                    self._log(f"companion: {res.error}")
                    out.append(M.MAVLink_statustext_message(
                        4, res.error.encode()[:50], 0, 0))
                if res.changed:
                    self._apply_gains(self.params.table)
        out.extend(self.params.poll(now_s))
        for m in out:
            self.link.send(m)

    def _apply_gains(self, table: ParamTable) -> None:
        self.ndob_gains = table.group(NdobGains)
        self.pid_gains = table.group(PidGains)
        self.ndob = NdobController(self.ndob_gains, self.vehicle, self._alloc,
                                   motor_model(self.airframe, "rotors"), self.config.dt_s)
        self.pid = PidController(self.pid_gains, self.vehicle, self._alloc)

    def _estimate(self, samples: tuple, now_s: float) -> None:
        off = self._offset_s
        if self._forget_offset:  # two clocks: follow a drift ("Clocks")
            off -= OFFSET_FORGET_S_S * (now_s - self._offset_now_s)
            self._offset_now_s = now_s
        for s in samples:
            if s.time_s - now_s > off:  # (max() and a store per sample, written out)
                off = s.time_s - now_s
            if isinstance(s, AttitudeSample):
                self._att = s
            elif isinstance(s, PositionSample):
                self._pos = s
            else:
                self._imu = s
        self._offset_s = off
        if self.ekf is None:
            if self._att is None or self._pos is None:
                return
            self.ekf = ekf_init(self.ekf_config, self._att, self._pos, self._imu)
            samples = ()
        t = max(now_s + self._offset_s, self.ekf.time_s)
        self.ekf, self.estimate = ekf_step(self.ekf, samples, t, self.ekf_config)

    def _build_machine(self, est: StateEstimate) -> None:
        c = self.config
        handback = c.handback
        if c.trajectory_source == "given":
            assert c.trajectory is not None
            traj: Trajectory = c.trajectory
        elif c.trajectory_source == "mission":
            assert self.mission is not None
            mp = self.mission
            traj = MinSnapTrajectory.through(
                np.array(mp.points_ned_m), max_speed_m_s=c.mission_speed_m_s,
                max_acc_m_s2=c.mission_acc_m_s2, hold_s=np.array(mp.hold_s),
                yaw_rad=float(est.euler_rad[2]))
            if mp.ends_with is not None:
                handback = Mode.LAND
        else:
            p = est.pos_ned_m
            # helix start (t = 0) at origin + [a_x, 0, 0]: put it climb_m above the vehicle
            origin = (float(p[0]) - c.helix_amp_x_m, float(p[1]), float(p[2]) - c.climb_m)
            traj = Helix(origin, c.helix_amp_x_m, c.helix_amp_y_m, c.helix_omega_rad_s,
                         c.helix_climb_m_s, float(est.euler_rad[2]))
        duration = c.duration_s
        if duration is None and isinstance(traj, MinSnapTrajectory):
            duration = traj.duration_s
        self.trajectory = traj
        self.machine = OffboardMachine(OffboardConfig(self.profile, traj, duration_s=duration,
                                                      handback=handback,
                                                      start_at_s=self._start_at()))
        self.state = self.machine.init()

    def _start_at(self) -> float | None:
        """``start_at_s`` is in the autopilot's clock; the machine runs in ours."""
        at = self.config.start_at_s
        if at is None:
            return None
        return at - (self._offset_s if self._wall_clock else 0.0)

    # -- setpoints ---------------------------------------------------------------------------

    def _setpoint(self, sp: Setpoint, now_s: float) -> None:
        self.reference = sp
        link, c, est = self.link, self.config, self.estimate
        tgt = link.target
        if self.fault_reason is not None and c.mode != "position":
            return  # the controller failed: the autopilot's Hold flies, nothing from us
        if c.mode == "position" or est is None:
            link.send_setpoint(self.profile.position_setpoint(
                sp.reference, target=tgt, time_boot_ms=link.time_boot_ms(now_s)))
            return
        # the controllers run (and integrate) only once armed and on the way; before that
        # they are held at their initial state on the current estimate
        active = sp.kind in _ACTIVE or (sp.kind is SetpointKind.HOLD and self._ctrl is not None)
        ap = link.autopilot
        if not (active and ap is not None and ap.armed):
            self._ctrl = None
        dt = c.dt_s
        if c.mode == "motors":
            armed = ap is not None and ap.armed
            # until airborne: idle (the autopilot may arm before its heartbeat tells us),
            # then the take-off ramp
            if not self._airborne and self._takeoff(est, now_s, tgt, link, armed):
                return
            ctl = self.ndob if c.controller == "ndob" else self.pid
            st = self._ctrl if self._ctrl is not None else ctl.init(est)
            st, out = ctl.step(st, est, sp.reference, dt)  # type: ignore[arg-type]
            self._ctrl = st if armed else None
            if not armed:
                self._airborne = False
            req = out.requested
            self._out = (out.euler_sp_rad, req.thrust_n, req.torque_frd_nm, out.d_p_hat_m_s2,
                         out.d_eta_hat_rad_s2)
            link.send_setpoint(self.profile.motor_setpoint(
                out.command.rotor_omega_rad_s, target=tgt, time_usec=link.time_usec(now_s)))
            return
        # attitude mode
        if c.controller == "ndob":
            st = self._ctrl if self._ctrl is not None else position_init(
                self.ndob_gains, est, self.vehicle)
            u_applied = self._thrust_prev_n * body_z_ned(est.euler_rad)
            st, out = position_step(st, est, sp.reference, u_applied, dt, self.ndob_gains,
                                    self.vehicle)
            thrust_n, euler_d = thrust_vector_to_attitude(out.u_ned_n, sp.reference.yaw_rad)
            q = euler_to_quat(euler_d)
            self._out = (euler_d, thrust_n, None, out.d_p_hat_m_s2, None)
        else:
            st = self._ctrl if self._ctrl is not None else PidState()
            st, pout = pid_cascade_step(st, est, sp.reference, dt, self.pid_gains,
                                        self.vehicle)
            thrust_n, q = pout.thrust_n, pout.q_sp_wxyz
            self._out = (pout.euler_sp_rad, thrust_n, None, None, None)
        self._ctrl = st if ap is not None and ap.armed else None
        # what the autopilot will make of it: the normalised thrust, clipped to [0, 1]
        self._thrust_prev_n = self.profile.thrust_n(self.profile.thrust_norm(thrust_n))
        link.send_setpoint(self.profile.attitude_setpoint(
            q, thrust_n, target=tgt, time_boot_ms=link.time_boot_ms(now_s)))

    def _takeoff(self, est: StateEstimate, now_s: float, tgt: tuple[int, int],
                 link: CompanionLink, armed: bool) -> bool:
        """Motor mode on the ground, as PX4's spool-up and take-off ramp: equal rotors (no
        torque: the gear keeps the vehicle level) at idle for ``SPOOLUP_S``, then the
        collective ramped up until the vehicle has risen ``LIFTOFF_M``; the controller (its
        observers started fresh) takes over from there. The observers are not run on the
        ground: they would take the gear's reaction for a disturbance and wind up against it.
        Returns False once airborne."""
        if not armed:
            self._armed_s = None
        elif self._armed_s is None:
            if self._landed_state == M.MAV_LANDED_STATE_IN_AIR:
                # taking over a vehicle already flying (e.g. in Hold after another session):
                # no take-off, the cascade (observers fresh) from here
                self._airborne = True
                self._ctrl = None
                self._log("companion: taking over in the air")
                return False
            self._armed_s = now_s
            self._ground_z_m = float(est.pos_ned_m[2])
        if armed and float(est.pos_ned_m[2]) < self._ground_z_m - LIFTOFF_M:
            self._airborne = True
            self._armed_s = None
            self._ctrl = None
            self._log("companion: airborne")
            return False
        hover = self.vehicle.mass_kg * 9.81
        t = now_s - self._armed_s if self._armed_s is not None else 0.0
        ramp = min(max((t - SPOOLUP_S) / TAKEOFF_RAMP_S, 0.0), 1.0)
        thrust = hover * (IDLE_THRUST + (TAKEOFF_THRUST - IDLE_THRUST) * ramp)
        alloc = self._alloc.allocate(thrust, np.zeros(3))
        self._out = (np.array([0.0, 0.0, float(est.euler_rad[2])]), thrust, np.zeros(3),
                     None, None)
        link.send_setpoint(self.profile.motor_setpoint(
            alloc.omega_rad_s, target=tgt, time_usec=link.time_usec(now_s)))
        return True

    # -- loops -------------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Hand back (or abort before OFFBOARD) at the next step."""
        self.stop_requested = True

    def close(self) -> None:
        if self.flight_log is not None:
            self._write_log()
            self.flight_log.close()

    def run(self, *, stop: Callable[[], bool] = lambda: False, timeout_s: float | None = None,
            clock: Callable[[], float] = time.monotonic) -> Phase:
        """Real time: step when a new ATTITUDE sample arrives (not a duplicated or late one),
        as PX4's controllers run on each new sensor sample, so a sample waits for no timer
        (the plant sends each control step's telemetry as one datagram). With no sample for
        ``1.5·dt`` the loop steps on its own clock every ``dt`` (the link and offboard
        timeouts go on); ``stop()`` true → hand back. ``timeout_s`` (from the start): stop
        requested, then 10 s more for the handback. Returns the final phase."""
        dt = self.config.dt_s
        conn = self.link.conn
        t0 = clock()
        nxt = t0  # the next step on our own clock, while no samples come
        buf: list[ReceivedMessage] = []
        on_samples = 0
        while not self.finished:
            now = clock()
            if not self.stop_requested and (stop() or (timeout_s is not None
                                                         and now - t0 > timeout_s)):
                self.request_stop()
            if self.stop_requested and self.machine is None:
                break  # nothing flown, nothing to hand back
            if timeout_s is not None and now - t0 > timeout_s + 10.0:
                self._log("companion: handback did not finish")
                break
            fds = conn.transport.filenos()
            if now < nxt:
                if fds:
                    select.select(fds, [], [], nxt - now)
                else:
                    time.sleep(min(nxt - now, dt))
            self.link.begin_cycle()
            fresh = False
            for rm in conn.poll(0.0):
                buf.append(rm)
                # each step integrates dt, so a stale (duplicated, reordered) datagram must
                # not add a step
                fresh = fresh or self.link.brings_new_attitude(rm)
            now = clock()
            if fresh or now >= nxt:
                self.step(now, buf)
                buf = []
                if fresh:
                    on_samples += 1
                    nxt = now + 1.5 * dt  # the samples' own rate paces us meanwhile
                else:
                    nxt = max(nxt + dt, now - dt)  # far behind (suspended?): resynchronise
        self._log(f"companion: {self.steps} steps, {on_samples} on arrival of samples")
        return self.phase

    def run_lockstep(self, *, stop: Callable[[], bool] = lambda: False,
                     stall_s: float = 5.0, wall: Callable[[], float] = time.monotonic) -> Phase:
        """Step once per autopilot tick: the plant (``sitl-plant --lockstep-peer``) sends
        TIMESYNC(tc1 = 0, ts1 = its time in ns) after each control step's telemetry and waits
        for our answer (TIMESYNC tc1 ≠ 0, ts1 echoed), sent after this step's setpoints. Our
        clock is then the autopilot's (deterministic runs). A tick repeated (the plant resends
        while waiting for us) is answered again but not stepped. No tick for ``stall_s`` of
        wall time (the plant stopped or died): the clock goes on with the wall clock from the
        last tick, so the heartbeat timeout and the handback rules apply as in real time."""
        self._lockstep = True
        self._forget_offset = False  # the autopilot's ticks are our clock
        conn = self.link.conn
        target = self.link.target
        buf: list[ReceivedMessage] = []
        last_tick: float | None = None
        first_tick: float | None = None
        last_wall = wall()
        next_free = -math.inf
        next_hello = -math.inf
        dt = self.config.dt_s
        stepped: LinkUpdate | None = None  # this tick's arrivals, once stepped on
        while not self.finished:
            if last_tick is None and wall() >= next_hello:
                # a router's udpin endpoint learns us only when we speak first
                conn.send(M.MAVLink_heartbeat_message(
                    M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                    M.MAV_STATE_ACTIVE, 3))
                next_hello = wall() + 1.0
            if stop() and not self.stop_requested:
                self.request_stop()
            if self.stop_requested and self.machine is None:
                break
            fds = conn.transport.filenos()
            if fds:
                select.select(fds, [], [], 0.02)
            self.link.begin_cycle()
            rms = conn.poll(0.0)
            ticks: list[int] = []
            for rm in rms:
                msg = rm.msg
                if (msg.get_msgId() == _ID_TIMESYNC and msg.tc1 == 0
                        and (rm.system_id, rm.component_id) == target):
                    ticks.append(int(msg.ts1))
                else:
                    buf.append(rm)
            now_w = wall()
            if ticks:
                t = ticks[-1] * 1e-9
                conn.hold()  # the step's setpoints and the answer go out as one datagram
                try:
                    if last_tick is None or t > last_tick:
                        if last_tick is None:
                            # what came before the first tick (the plant waiting for us, its
                            # clock not started: its heartbeats meanwhile) is heard or not
                            # depending on start-up timing, so it is not heard at all
                            buf = []
                        self._tick_s = max(t, self._tick_s)
                        stepped = self._receive(self._tick_s, buf)
                        self._control(stepped, self._tick_s)
                        buf = []
                        if last_tick is None:
                            first_tick = t
                        last_tick = t
                    elif t == first_tick:
                        # the first tick again, after the plant's first step: what came
                        # meanwhile may include what the plant sent while waiting for our
                        # first answer (a resent tick, a wall-clock heartbeat), whose arrival
                        # after our first step depends on timing: not heard either
                        buf = []
                    for ts1 in dict.fromkeys(ticks):
                        conn.send(M.MAVLink_timesync_message(
                            max(1, round(self._tick_s * 1e9)), ts1))
                finally:
                    conn.flush()
                if stepped is not None:  # the plant steps meanwhile
                    self._after_command(stepped, self._tick_s)
                    stepped = None
                self._write_log()
                last_wall = now_w
            elif last_tick is not None and now_w - last_wall > stall_s:
                now = last_tick + (now_w - last_wall)
                if now >= next_free:
                    self._tick_s = max(now, self._tick_s)
                    self.step(self._tick_s, buf)
                    buf = []
                    next_free = now + dt
        return self.phase


_PHASES = tuple(p.value for p in Phase)
_build_inputs = builder(OffboardInputs)  # every step: without the frozen __init__'s cost


def _source(msg: Any) -> tuple[int, int]:
    return msg.get_srcSystem(), msg.get_srcComponent()


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=(
        "Fly a trajectory in OFFBOARD over MAVLink: EKF + NDOB (or PID) on the companion."))
    p.add_argument("--connect", required=True, metavar="URL",
                   help="autopilot link, e.g. udpin://127.0.0.1:14030 (sitl-plant --onboard)")
    p.add_argument("--mode", choices=MODES, default="motors")
    p.add_argument("--controller", choices=CONTROLLERS, default="ndob")
    p.add_argument("--trajectory", default="helix", metavar="helix|mission|FILE.toml",
                   help="the paper's helix placed above the vehicle (default), the mission "
                        "uploaded to the autopilot (minimum-snap through its waypoints), or "
                        "a file's [trajectory] table (absolute local NED; a scenario file)")
    p.add_argument("--gains", default=None, metavar="FILE.toml",
                   help="[controller.ndob] / [controller.pid] gains (e.g. a scenario file)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="fly S seconds, then hand back (default: a mission's length, else "
                        "until Ctrl-C)")
    p.add_argument("--start-at", type=float, default=None, metavar="S",
                   help="start the trajectory at this autopilot time (s since its boot), "
                        "holding its start until then")
    p.add_argument("--handback", choices=("hold", "land"), default="hold")
    p.add_argument("--speed", type=float, default=1.0, metavar="M_S",
                   help="mission cruise speed limit (default 1 m/s)")
    p.add_argument("--airframe", default="octo_x")
    p.add_argument("--lockstep", action="store_true",
                   help="step on the plant's TIMESYNC ticks (sitl-plant --lockstep-peer)")
    p.add_argument("--log", type=Path, default=None, metavar="CSV",
                   help="flight log, one row per control step, written as it goes")
    p.add_argument("--reconnect", action="store_true",
                   help="after an abort because the autopilot was lost, wait for it again "
                        "and fly again (a fresh start: OFFBOARD, arm, climb, fly), until "
                        "stopped; the n-th session after the first logs to CSV.n")
    p.add_argument("--stop-unread-streams", action="store_true",
                   help="the link is the companion's own (as PX4's TELEM2 in onboard mode): "
                        "stop the autopilot's streams it does not read (SET_MESSAGE_INTERVAL "
                        "-1), most of what it would decode each step; not on a link shared "
                        "with a ground station, which would lose them")
    p.add_argument("--no-link-health", action="store_true",
                   help="do not monitor the link (TIMESYNC round trip, sample loss and gaps; "
                        "by default a degraded link hands back to Hold)")
    p.add_argument("--link-health-param", action="append", default=[], metavar="LH_X=V",
                   help="a link health threshold (LH_RTT_MAX, LH_RTT_OK, LH_RTT_N, LH_LOSS_MAX, "
                        "... in SI units; repeatable)")
    add_rt_arguments(p)
    add_security_arguments(p, "the autopilot link")
    return p


def link_health_from_args(args: argparse.Namespace) -> LinkHealthParams | None:
    """The link health thresholds the command line asks for (None: not monitored)."""
    if args.no_link_health:
        if args.link_health_param:
            raise ConfigError("--link-health-param with --no-link-health")
        return None
    fields = {spec.name: spec.field for spec in specs(LinkHealthParams)}
    values: dict[str, float] = {}
    for text in args.link_health_param:
        name, sep, value = text.partition("=")
        try:
            v = float(value)
        except ValueError:
            raise ConfigError(f"--link-health-param {text!r}: expected NAME=NUMBER") from None
        if not sep or name.strip() not in fields:
            raise ConfigError(f"--link-health-param {text!r}: expected NAME=NUMBER, NAME one "
                              f"of {', '.join(fields)}")
        values[fields[name.strip()]] = int(v) if v.is_integer() else v
    return LinkHealthParams.from_mapping(values, "--link-health-param")


#: abort reasons after which ``--reconnect`` starts again: the autopilot went away
RECONNECT_REASONS = frozenset({"heartbeat lost", "no estimate after 30 s"})
#: ... and any abort while nothing had come from the autopilot for this long (s), after it
#: had spoken: a dead autopilot's samples stop first, so the handback to Hold they cause can
#: give up for want of an ACK ("mode hold: no ACK after 5") at the moment the heartbeat
#: times out (both ~3 s after), and either abort is the autopilot's going away
AUTOPILOT_GONE_S = 1.0


def should_reconnect(phase: Phase, reason: str, silent_s: float) -> bool:
    """``--reconnect``: start a new session after this end (``silent_s``: how long nothing
    had come from the autopilot then, :meth:`CompanionLink.silent_s`)?"""
    return phase is Phase.ABORTED and (
        reason in RECONNECT_REASONS or AUTOPILOT_GONE_S <= silent_s < math.inf)


def _session_log(path: Path | None, session: int) -> Path | None:
    """The flight log of the ``session``-th session (0: ``path`` itself, n: ``path.n``)."""
    if path is None or session == 0:
        return path
    return path.with_name(f"{path.name}.{session}")


def config_from_args(args: argparse.Namespace) -> CompanionConfig:
    """The CompanionConfig the command line asks for (ConfigError on bad values)."""
    for name in ("duration", "start_at", "speed"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v >= 0.0):
            raise ConfigError(f"--{name.replace('_', '-')} {v!r}: must be a finite number ≥ 0")
    if args.duration is not None and args.duration <= 0.0:
        raise ConfigError(f"--duration {args.duration!r}: must be > 0 s")
    kw: dict[str, Any] = {}
    if args.gains is not None:
        plan = load_flight_plan(args.gains)
        kw.update(ndob_gains=plan.ndob, pid_gains=plan.pid)
    if args.trajectory in ("helix", "mission"):
        kw["trajectory_source"] = args.trajectory
    else:
        plan = load_flight_plan(args.trajectory)
        if plan.trajectory is None:
            raise ConfigError(f"{plan.source}: no [trajectory] table to fly")
        kw.update(trajectory=plan.trajectory, trajectory_source="given")
    return CompanionConfig(mode=args.mode, controller=args.controller, airframe=args.airframe,
                           duration_s=args.duration, start_at_s=args.start_at,
                           mission_speed_m_s=args.speed,
                           handback=Mode.HOLD if args.handback == "hold" else Mode.LAND,
                           link_health=link_health_from_args(args),
                           stop_unread_streams=args.stop_unread_streams, **kw)


def _reason(comp: Companion) -> str:
    return comp.state.reason if comp.state is not None else (comp.fatal or "not connected")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        sec: Security = security_from_args(args)
        transport = open_transport(args.connect)
        try:
            # last: a refusal leaves nothing open
            sched = apply_rt_priority(args.rt_priority, lockstep=args.lockstep,
                                      cpus=args.cpus)
        except ConfigError:
            transport.close()
            raise
    except (ConfigError, TransportError, ValueError) as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return 2
    flag = {"stop": False}

    def _stop(signum: int, _frame: object) -> None:
        flag["stop"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    comp: Companion | None = None
    session = 0
    try:
        while True:
            # --reconnect: a fresh Companion per session on the same transport (a restarted
            # autopilot is a new flight: streams, parameters, OFFBOARD and arming again)
            comp = Companion(transport, cfg, log_path=_session_log(args.log, session),
                             signing=sec.signing, allow_sources=sec.allow_sources,
                             log_thread=not args.lockstep)
            comp._log(f"companion: {args.connect}, mode {cfg.mode}, controller "
                      f"{cfg.controller}, trajectory {args.trajectory}"
                      + (", lockstep" if args.lockstep else "")
                      + f"; {describe_security(sec)}; {sched}"
                      + (f"; session {session}" if args.reconnect else ""))
            single_threaded_blas()
            freeze_startup_objects()
            if args.lockstep:
                phase = comp.run_lockstep(stop=lambda: flag["stop"])
            else:
                phase = comp.run(stop=lambda: flag["stop"])
            silent = comp.link.silent_s(comp._clock())
            comp.close()
            if not (args.reconnect and not flag["stop"]
                    and should_reconnect(phase, _reason(comp), silent)):
                break
            comp._log(f"companion: {phase.value} ({_reason(comp)}; nothing from the "
                      f"autopilot for {silent:.1f} s): --reconnect, waiting for the "
                      "autopilot again")
            if sec.signing is not None or sec.allow_sources is not None:
                comp._log(security_counters("companion", comp.link.conn.stats))
            session += 1
    finally:
        if comp is not None:
            comp.close()
        transport.close()
        for s, h in old.items():
            signal.signal(s, h)
    assert comp is not None
    if sec.signing is not None or sec.allow_sources is not None:
        comp._log(security_counters("companion", comp.link.conn.stats))
    reason = _reason(comp)
    comp._log(f"companion: {phase.value}" + (f" ({reason})" if reason else ""))
    if phase is Phase.DONE or (flag["stop"] and (comp.machine is None or reason == "stopped")):
        return 0
    return 1


if __name__ == "__main__":
    sys.exit(main())
