"""The companion's MAVLink side: CompanionLink against the real plant in process (lockstep,
in-memory links), the offboard state machine (plant flight and fake-input unit tests), the
mission download over a lossy link, the setpoint encoders through pymavlink's decoder."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from companion.airframe import load_airframe
from companion.geo import MapProjection
from companion.mavlink.link import (
    COMPANION_STREAMS,
    CompanionLink,
    StreamRequest,
    StreamRequests,
    StreamStatus,
    companion_connection,
)
from companion.mavlink.mission_client import (
    NAV_LAND,
    NAV_TAKEOFF,
    NAV_WAYPOINT,
    DownloadPhase,
    MissionClient,
    download_mission,
    waypoint_ned,
)
from companion.mavlink.offboard import (
    GotoPlan,
    OffboardConfig,
    OffboardInputs,
    OffboardMachine,
    Phase,
    SendCommand,
    Setpoint,
    SetpointKind,
    Status,
    hold_point,
)
from companion.mavlink.profile import (
    ATT_MASK_ATTITUDE_THRUST,
    CommandAck,
    Mode,
    Px4Profile,
    attitude_target_message,
    position_target_message,
)
from companion.params import ConfigError
from companion.trajectory import Hover
from companion.types import AttitudeSample, ImuSample, PositionSample, StateEstimate
from mavlink_bridge.connection import MavConnection, encode
from mavlink_bridge.transport import LinkImpairment, MemoryTransport
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.autopilot.mission import DO_CHANGE_SPEED, FRAME_GLOBAL_RELATIVE_ALT_INT, MissionItem
from sitl_plant.mav.process import PX4_HOME, LinkSpec, PlantProcess

AF = load_airframe("octo_x")
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_OFFBOARD = 6 << 16
ACCEPTED, TEMP_REJECTED, DENIED = (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_TEMPORARILY_REJECTED,
                                   M.MAV_RESULT_DENIED)


# ------------------------------------------------------------------------------------------
# Harness: the plant in process, a CompanionLink on its "onboard" link
# ------------------------------------------------------------------------------------------


class Rig:
    """Plant process + CompanionLink over in-memory links, one shared lockstep clock. The plant
    can be paused (``plant_running = False``) while the companion's clock goes on."""

    def __init__(self, *, loss: float = 0.0, seed: int = 0, gcs: bool = False,
                 stop_unread: frozenset[int] | None = None) -> None:
        self.k = 0
        self.dt = 0.004
        clock = self.now
        imp = LinkImpairment(loss=loss) if loss else None
        a, b = MemoryTransport.pair(imp, seed=seed, clock=clock)
        specs = [LinkSpec("onboard", "memory", "onboard")]
        transports = {"onboard": a}
        if gcs:
            g_plant, g_client = MemoryTransport.pair(clock=clock)
            specs.append(LinkSpec("gcs", "memory", "normal", True))
            transports["gcs"] = g_plant
            self.gcs = MavConnection(g_client, system_id=255, component_id=190, clock=clock)
        self.proc = PlantProcess("sitl", specs, home=GeoPoint(*PX4_HOME),
                                 transports=transports, log=lambda s: None)
        assert math.isclose(self.proc.scenario.control_dt_s, self.dt)
        self.logs: list[str] = []
        self.sent: list[bytes] = []
        self.link = CompanionLink(companion_connection(b, clock=clock), log=self.logs.append,
                                  stop_unread=stop_unread)
        send = self.link.conn.send

        def _send(msg, **kw):  # record the companion's frames
            data = send(msg, **kw)
            self.sent.append(data)
            return data

        self.link.conn.send = _send
        self.plant_running = True

    def now(self) -> float:
        return self.k * self.dt

    def advance(self) -> None:
        """One control step of the plant (if running) and of the clock; the link is not
        polled (for drivers that poll it themselves)."""
        if self.plant_running:
            self.proc.control_step()
        self.k += 1

    def tick(self):
        self.advance()
        return self.link.poll(self.now())

    def run(self, seconds: float) -> list:
        return [self.tick() for _ in range(round(seconds / self.dt))]

    def close(self) -> None:
        self.proc.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def samples_of(updates, cls):
    return [s for u in updates for s in u.samples if isinstance(s, cls)]


class Pilot:
    """A minimal companion: latest samples as the estimate, the offboard machine, position
    setpoints (the autopilot's cascade flies them)."""

    def __init__(self, rig: Rig, config: OffboardConfig) -> None:
        self.rig = rig
        self.profile = config.profile
        self.machine = OffboardMachine(config)
        self.state = self.machine.init()
        self.att: AttitudeSample | None = None
        self.pos: PositionSample | None = None
        self.statuses: list[str] = []
        self.phases: list[Phase] = [self.state.phase]
        self.commands: list[SendCommand] = []
        self.stop = False
        self.mute = False  # drop the setpoints (a driver not streaming yet)
        rig.link.request_params(self.profile.required_params, rig.now())

    def estimate(self) -> StateEstimate | None:
        if self.att is None or self.pos is None:
            return None
        return StateEstimate(self.pos.time_s, self.pos.pos_ned_m, self.pos.vel_ned_m_s,
                             self.att.euler_rad, self.att.omega_frd_rad_s)

    def step(self) -> None:
        rig = self.rig
        u = rig.tick()
        now = rig.now()
        for pv in u.param_values:
            self.profile = self.profile.with_param(pv.name, pv.value)
        for s in u.samples:
            if isinstance(s, AttitudeSample):
                self.att = s
            elif isinstance(s, PositionSample):
                self.pos = s
        ap = u.autopilot
        inp = OffboardInputs(
            heartbeat_fresh=u.heartbeat_fresh, armed=ap.armed if ap else False,
            mode=self.profile.decode_mode(ap.base_mode, ap.custom_mode) if ap else None,
            estimate=self.estimate(), samples_fresh=u.samples_fresh,
            link_ready=u.streams_ready and self.profile.ready, acks=u.acks,
            stop_requested=self.stop,
            autopilot_error=self.profile.check_autopilot(ap.autopilot) if ap else None)
        self.state, actions = self.machine.step(self.state, inp, now)
        for act in actions:
            if isinstance(act, Setpoint) and not self.mute:
                rig.link.send_setpoint(self.profile.position_setpoint(
                    act.reference, target=rig.link.target,
                    time_boot_ms=rig.link.time_boot_ms(now)))
            elif isinstance(act, SendCommand):
                self.commands.append(act)
                rig.link.send_command_long(act.command, act.confirmation)
            elif isinstance(act, Status):
                self.statuses.append(act.text)
        if self.state.phase is not self.phases[-1]:
            self.phases.append(self.state.phase)

    def run_until(self, phase: Phase, timeout_s: float) -> None:
        for _ in range(round(timeout_s / self.rig.dt)):
            self.step()
            if self.state.phase is phase or self.state.phase.terminal:
                return


# ------------------------------------------------------------------------------------------
# CompanionLink against the plant
# ------------------------------------------------------------------------------------------


def test_streams_requested_acked_and_samples_decoded(rig):
    rig.run(1.0)
    assert rig.link.streams.all_accepted
    assert rig.link.streams.status == (StreamStatus.ACCEPTED,) * len(COMPANION_STREAMS)
    assert rig.link.heartbeat_fresh(rig.now())
    ups = rig.run(2.0)
    att = samples_of(ups, AttitudeSample)
    pos = samples_of(ups, PositionSample)
    imu = samples_of(ups, ImuSample)
    # 250/250/50 Hz as requested (the plant's control rate is 250 Hz)
    assert 495 <= len(att) <= 501 and 495 <= len(imu) <= 501 and 98 <= len(pos) <= 101
    assert rig.link.stats.rejected == {}
    # autopilot boot time: strictly increasing, 4 ms apart, and the plant's clock here
    t = np.array([s.time_s for s in att])
    assert np.all(np.diff(t) > 0) and np.allclose(np.diff(t), 0.004, atol=1.1e-3)
    assert abs(t[-1] - rig.proc.time_s) < 0.01
    # the vehicle stands level at the origin; the IMU reads −g along z_FRD
    assert max(abs(s.euler_rad[:2]).max() for s in att) < 0.05
    assert max(np.linalg.norm(s.pos_ned_m) for s in pos) < 0.1
    acc = np.mean([s.accel_frd_m_s2 for s in imu], axis=0)
    assert abs(acc[2] + 9.81) < 0.2 and np.hypot(acc[0], acc[1]) < 0.2
    # the autopilot is a PX4 in Hold, disarmed
    ap = rig.link.autopilot
    assert ap.autopilot == M.MAV_AUTOPILOT_PX4 and ap.custom_mode == PX4_HOLD and not ap.armed
    # our heartbeat: onboard controller, component 191, about 1 Hz
    dec = M.MAVLink(None)
    hbs = [m for m in (dec.decode(bytearray(f)) for f in rig.sent) if m.get_type() == "HEARTBEAT"]
    assert len(hbs) == 3  # first poll (4 ms), then every second
    assert {(h.type, h.autopilot, h.get_srcSystem(), h.get_srcComponent()) for h in hbs} == {
        (M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 1, 191)}


def test_parameter_read_for_the_profile(rig):
    rig.run(0.1)
    rig.link.request_params(("MPC_THR_HOVER", "COM_OF_LOSS_T"), rig.now())
    rig.run(0.2)
    assert rig.link.params.done
    assert rig.link.param_value("MPC_THR_HOVER") == 0.45  # snapped from float32
    prof = Px4Profile.for_airframe(AF).with_param("MPC_THR_HOVER", 0.45)
    assert prof.ready and math.isclose(prof.thrust_norm(AF.mass_kg * 9.81), 0.45)


def test_heartbeat_loss_detected_when_the_plant_stops_and_streams_rerequested(rig):
    rig.run(1.5)
    assert rig.link.heartbeat_fresh(rig.now()) and rig.link.streams.all_accepted
    sent_before = rig.link.stats.commands_out
    rig.plant_running = False
    last_heard = rig.now()  # the plant's last telemetry arrived at the last step
    fresh = [(u.time_s, u.heartbeat_fresh, u.samples_fresh) for u in rig.run(4.0)]
    lost_at = next(t for t, f, _ in fresh if not f)
    # heartbeat_timeout_s after the last message of any kind (not only the last heartbeat)
    assert math.isclose(lost_at - last_heard, 3.0, abs_tol=0.005)
    samples_lost_at = next(t for t, _, s in fresh if not s)
    assert samples_lost_at - 1.5 < 0.51
    assert rig.link.stats.heartbeat_losses == 1
    assert any("heartbeat lost" in s for s in rig.logs)
    rig.plant_running = True
    rig.run(1.0)
    assert rig.link.heartbeat_fresh(rig.now())
    assert any("regained" in s for s in rig.logs)
    assert rig.link.stats.commands_out == sent_before + len(COMPANION_STREAMS)
    assert rig.link.streams.all_accepted


def test_unread_streams_are_stopped_on_the_companions_own_link_only() -> None:
    keep = frozenset({M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE})
    rig = Rig(gcs=True, stop_unread=keep)
    try:
        onboard = next(ln for ln in rig.proc.server.links if ln.name == "onboard")
        before = set(onboard.streams.defaults())
        progress = []
        for _ in range(25):
            progress.append((rig.tick().streams_ready, rig.link.streams.done))
        # the streams asked for come first: ready before the stops are all answered
        assert (True, False) in progress and progress[-1] == (True, True)
        ups = rig.run(2.9)  # every onboard stream (0.5 Hz at the slowest) has been heard
        assert rig.link.streams.done and rig.link.streams.all_accepted
        reads = {M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_HIGHRES_IMU,
                 M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_HEARTBEAT} | keep
        stopped = {i for i in before - reads if onboard.streams.interval_us(i) == -1}
        # all but ATTITUDE_TARGET (sent in attitude offboard only, so never heard here)
        assert stopped == before - reads - {M.MAVLINK_MSG_ID_ATTITUDE_TARGET}
        assert M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in stopped and len(stopped) >= 10
        assert rig.link.stats.streams_stopped == len(stopped)
        assert sum("not read here" in s for s in rig.logs) == len(stopped)
        # from now on only what is read arrives, and the samples flow as before
        rig.gcs.poll()
        ups = rig.run(2.0)
        ids = {m.get_msgId() for u in ups for m in u.messages}
        assert not ids & stopped, ids & stopped
        assert len(samples_of(ups, AttitudeSample)) >= 495
        assert M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE in ids
        # the ground station's link keeps its streams
        gcs_ids = {rm.msg.get_msgId() for rm in rig.gcs.poll()}
        assert M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in gcs_ids
    finally:
        rig.close()


def test_stream_request_off_and_its_bounds() -> None:
    off = StreamRequest.off(M.MAVLINK_MSG_ID_VFR_HUD)
    assert off.stops and off.interval_us == -1.0
    assert off.command().params[:2] == (float(M.MAVLINK_MSG_ID_VFR_HUD), -1.0)
    assert StreamRequest(M.MAVLINK_MSG_ID_ATTITUDE, 250.0).interval_us == 4000
    for bad in (-0.5, -2.0, 1000.5, math.nan):
        with pytest.raises(ConfigError, match="StreamRequest"):
            StreamRequest(M.MAVLINK_MSG_ID_ATTITUDE, bad)
    reqs = StreamRequests.start(COMPANION_STREAMS[:1]).with_request(off)
    assert not reqs.ready and reqs.requests[-1] is off
    reqs = replace(reqs, status=(StreamStatus.ACCEPTED, StreamStatus.SENT))
    assert reqs.ready and not reqs.done


def test_the_machines_per_step_state_copy_is_dataclasses_replace() -> None:
    from dataclasses import fields

    from companion.mavlink.offboard import OffboardState, _with_last_step

    # every field set to something other than its default, so that a field the copy
    # forgets (or takes in the wrong order) shows
    values = dict(phase=Phase.FLY, since_s=1.0, started_s=2.0, last_step_s=3.0,
                  stream_since_s=4.0, pending="p", accepted_s=5.0, in_offboard=True,
                  armed_seen=True, hold="h", plan="plan", settled_since_s=6.0, fly_t0_s=7.0,
                  reason="r", handback_mode=Mode.LAND, degraded_s=8.0)
    assert [f.name for f in fields(OffboardState)] == list(values)
    st = OffboardState(**values)
    assert _with_last_step(st, 9.5) == replace(st, last_step_s=9.5)


class FakeAutopilot:
    """The far end of a memory link speaking as system 1 component 1 (for link unit tests)."""

    def __init__(self) -> None:
        self.t = 0.0
        a, b = MemoryTransport.pair(clock=lambda: self.t)
        self.conn = MavConnection(a, system_id=1, component_id=1, clock=lambda: self.t)
        self.link = CompanionLink(companion_connection(b, clock=lambda: self.t))

    def heartbeat(self) -> None:
        self.conn.send(M.MAVLink_heartbeat_message(14, M.MAV_AUTOPILOT_PX4, 1, PX4_HOLD, 3, 3))

    def received(self) -> list:
        return [r.msg for r in self.conn.poll(0.0)]


def test_link_rejects_bad_samples_and_foreign_acks():
    fa = FakeAutopilot()
    fa.heartbeat()
    send = fa.conn.send
    send(M.MAVLink_attitude_message(100, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    send(M.MAVLink_attitude_message(104, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))
    send(M.MAVLink_attitude_message(108, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # roll > π
    send(M.MAVLink_attitude_message(100, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))  # duplicate
    send(M.MAVLink_attitude_message(112, 0.0, 0.0, 0.0, 0.0, 0.0, 50.0))  # 50 rad/s
    send(M.MAVLink_local_position_ned_message(100, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
    send(M.MAVLink_local_position_ned_message(120, 1e7, 2.0, -3.0, 0.0, 0.0, 0.0))
    imu = (0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4, 1013.0, 0.0, 488.0, 20.0)
    send(M.MAVLink_highres_imu_message(100_000, *imu, 0b111111))
    send(M.MAVLink_highres_imu_message(104_000, *imu, 0b000111))  # no gyro
    send(M.MAVLink_highres_imu_message(108_000, 0.0, 0.0, -300.0, *imu[3:], 0b111111))
    send(M.MAVLink_command_ack_message(511, ACCEPTED, 0, 0, 1, 191))
    send(M.MAVLink_command_ack_message(400, ACCEPTED, 0, 0, 1, 42))  # for another component
    send(M.MAVLink_statustext_message(4, b"Hello companion", 0, 0))
    u = fa.link.poll(0.0)
    kinds = [(type(s).__name__, s.time_s) for s in u.samples]
    assert kinds == [("AttitudeSample", 0.1), ("PositionSample", 0.1), ("ImuSample", 0.1)]
    assert dict(fa.link.stats.rejected) == {
        "attitude: non-finite": 1, "attitude: absurd": 2, "attitude: stale": 1,
        "position: absurd": 1, "imu: incomplete": 1, "imu: absurd": 1}
    assert [(a.command, a.result) for a in u.acks] == [(511, ACCEPTED)]
    assert [t.text for t in u.status_texts] == ["Hello companion"]
    assert u.heartbeat_fresh and u.autopilot.custom_mode == PX4_HOLD
    # a sample clock more than 1 s behind: an autopilot restart, accepted and counted
    send(M.MAVLink_attitude_message(5000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    send(M.MAVLink_attitude_message(10, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    u = fa.link.poll(0.008)
    assert [s.time_s for s in u.samples] == [5.0, 0.01] and fa.link.stats.clock_resets == 1


def test_stream_requests_retry_temporary_rejections_then_give_up_on_silence():
    fa = FakeAutopilot()
    fa.heartbeat()
    fa.link.poll(0.0)  # heartbeat heard → first SET_MESSAGE_INTERVAL
    conf = []
    for k in range(1, 200):
        fa.t = k * 0.1
        for m in fa.received():
            if m.get_type() == "COMMAND_LONG" and m.command == 511:
                conf.append((int(m.param1), m.confirmation))
                if int(m.param1) == M.MAVLINK_MSG_ID_ATTITUDE:  # refused twice, then ok
                    res = TEMP_REJECTED if m.confirmation < 2 else ACCEPTED
                    fa.conn.send(M.MAVLink_command_ack_message(511, res, 0, 0, 1, 191))
                elif int(m.param1) == M.MAVLINK_MSG_ID_HIGHRES_IMU:
                    fa.conn.send(M.MAVLink_command_ack_message(511, DENIED, 0, 0, 1, 191))
                # LOCAL_POSITION_NED and HEARTBEAT: never answered
        if k % 10 == 0:
            fa.heartbeat()
        fa.link.poll(fa.t)
        if fa.link.streams.done:
            break
    att, imu, lpos, hb = (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_HIGHRES_IMU,
                          M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_HEARTBEAT)
    assert conf == [(att, 0), (att, 1), (att, 2), (imu, 0)] + [(lpos, i) for i in range(5)] \
        + [(hb, i) for i in range(5)]
    assert fa.link.streams.status == (StreamStatus.ACCEPTED, StreamStatus.REFUSED,
                                      StreamStatus.NO_ACK, StreamStatus.NO_ACK)
    assert not fa.link.streams.all_accepted


# ------------------------------------------------------------------------------------------
# The offboard state machine against the plant
# ------------------------------------------------------------------------------------------


def test_offboard_takes_the_plant_up_to_2_m_holds_and_hands_back_to_hold(rig):
    cfg = OffboardConfig(Px4Profile.for_airframe(AF), Hover((0.0, 0.0, -2.0)), duration_s=3.0)
    pilot = Pilot(rig, cfg)
    pilot.run_until(Phase.FLY, 15.0)
    assert pilot.phases == [Phase.CONNECTING, Phase.STREAMING, Phase.REQUEST_OFFBOARD,
                            Phase.ARMING, Phase.GOTO_START, Phase.FLY]
    tel = rig.proc.server.autopilot.telemetry(rig.proc.server.state)
    assert tel.armed and tel.custom_mode == PX4_OFFBOARD
    assert abs(rig.proc.sim.state.pos_ned_m[2] + 2.0) < 0.2
    assert pilot.profile.thr_hover == 0.45
    zs, vs = [], []
    for _ in range(round(2.9 / rig.dt)):  # FLY: hold the hover point
        pilot.step()
        zs.append(rig.proc.sim.state.pos_ned_m.copy())
        vs.append(np.linalg.norm(rig.proc.sim.state.vel_ned_m_s))
    zs = np.array(zs)
    assert pilot.state.phase is Phase.FLY
    assert np.abs(zs[:, 2] + 2.0).max() < 0.1 and np.hypot(zs[:, 0], zs[:, 1]).max() < 0.1
    assert max(vs) < 0.3
    pilot.run_until(Phase.DONE, 5.0)
    assert pilot.state.phase is Phase.DONE and pilot.phases[-2:] == [Phase.HANDBACK, Phase.DONE]
    rig.run(1.0)
    tel = rig.proc.server.autopilot.telemetry(rig.proc.server.state)
    assert tel.custom_mode == PX4_HOLD and tel.armed
    assert abs(tel.pos_ned_m[2] + 2.0) < 0.15  # Hold keeps it there
    assert rig.link.autopilot.custom_mode == PX4_HOLD  # and the heartbeat says so
    # one status per phase change, each fit for a STATUSTEXT
    assert len(pilot.statuses) == len(pilot.phases) - 1
    assert all(len(s) <= 50 for s in pilot.statuses)
    assert pilot.statuses[-2] == "Offboard: handback (trajectory done)"
    # what was commanded: OFFBOARD, arm, HOLD — each once (the plant answered at once)
    cmds = [(c.command.command, *c.command.params[:2]) for c in pilot.commands]
    assert cmds == [(176, 1.0, 6.0), (400, 1.0, 0.0), (176, 129.0, 4.0)]
    assert [c.confirmation for c in pilot.commands] == [0, 0, 0]


def test_offboard_requested_before_any_setpoint_is_refused_then_retried(rig):
    """The setpoints do not reach the plant until the first DO_SET_MODE went out: the plant
    answers TEMPORARILY_REJECTED ("no setpoints"), the retry 0.5 s later is accepted."""
    cfg = OffboardConfig(Px4Profile.for_airframe(AF), Hover((0.0, 0.0, -1.0)), duration_s=1.0)
    pilot = Pilot(rig, cfg)
    pilot.mute = True
    pilot.run_until(Phase.REQUEST_OFFBOARD, 5.0)
    assert pilot.state.phase is Phase.REQUEST_OFFBOARD and len(pilot.commands) == 1
    pilot.mute = False
    pilot.run_until(Phase.ARMING, 5.0)
    assert pilot.state.phase is Phase.ARMING
    modes = [c for c in pilot.commands if c.command.command == 176]
    assert [c.confirmation for c in modes] == [0, 1]
    assert any("Offboard is currently not available" in s for s in rig.logs)


# ------------------------------------------------------------------------------------------
# The offboard state machine with fake inputs
# ------------------------------------------------------------------------------------------


def _est(z: float = 0.0) -> StateEstimate:
    z3 = np.zeros(3)
    return StateEstimate(0.0, np.array([0.0, 0.0, z]), z3, z3, z3)


class Fake:
    """Drive an OffboardMachine by hand, 4 ms per step."""

    def __init__(self, **cfg) -> None:
        prof = Px4Profile.for_airframe(AF).with_param("MPC_THR_HOVER", 0.45)
        cfg.setdefault("trajectory", Hover((0.0, 0.0, -2.0)))
        self.m = OffboardMachine(OffboardConfig(prof, **cfg))
        self.st = self.m.init()
        self.t = 0.0
        self.armed, self.mode, self.z = False, Mode.HOLD, 0.0
        self.fresh = True
        self.actions: list = []

    def step(self, acks=(), **kw):
        inp = OffboardInputs(kw.pop("heartbeat_fresh", self.fresh), self.armed, self.mode,
                             _est(self.z), acks=tuple(CommandAck(c, r, self.t) for c, r in acks),
                             **kw)
        self.st, acts = self.m.step(self.st, inp, self.t)
        self.t += 0.004
        self.actions = list(acts)
        return self.actions

    def commands(self):
        return [a for a in self.actions if isinstance(a, SendCommand)]

    def setpoints(self):
        return [a for a in self.actions if isinstance(a, Setpoint)]

    def until(self, phase: Phase, limit_s: float = 30.0, **kw):
        for _ in range(round(limit_s / 0.004)):
            self.step(**kw)
            if self.st.phase is phase:
                return
        raise AssertionError(f"never reached {phase}, stuck in {self.st.phase}")

    def to_fly(self):
        self.until(Phase.REQUEST_OFFBOARD)
        self.mode = Mode.OFFBOARD
        self.step(acks=[(176, ACCEPTED)])
        assert self.st.phase is Phase.ARMING
        self.armed = True
        self.step(acks=[(400, ACCEPTED)])
        assert self.st.phase is Phase.GOTO_START
        self.z = -2.0  # as if flown there
        self.until(Phase.FLY)


def test_offboard_refused_after_bounded_retries_aborts():
    f = Fake(max_attempts=3, retry_s=0.5)
    f.until(Phase.STREAMING)
    assert f.setpoints() and f.setpoints()[0].kind is SetpointKind.HOLD
    f.until(Phase.REQUEST_OFFBOARD)
    sends = [(round(f.t - 0.004, 3), f.commands()[0].confirmation)]
    assert f.commands()[0].command.params[:3] == (1.0, 6.0, 0.0)
    for _ in range(round(3.0 / 0.004)):
        acks = [(176, TEMP_REJECTED)] if f.commands() else []
        f.step(acks=acks)
        sends += [(round(f.t - 0.004, 3), c.confirmation) for c in f.commands()]
        if f.st.phase.terminal:
            break
    # rejected at once each time; resent every retry_s, three sends in all
    assert [c for _, c in sends] == [0, 1, 2]
    assert np.allclose(np.diff([t for t, _ in sends]), 0.5, atol=0.005)
    assert f.st.phase is Phase.ABORTED and "TEMPORARILY_REJECTED" in f.st.reason
    assert not f.setpoints()  # streaming stops
    assert f.step() == []  # and stays stopped


def test_offboard_denied_aborts_at_once_and_accepted_needs_the_heartbeat():
    f = Fake()
    f.until(Phase.REQUEST_OFFBOARD)
    f.step(acks=[(176, DENIED)])
    assert f.st.phase is Phase.ABORTED and f.st.reason == "mode offboard: DENIED"
    assert any(isinstance(a, Status) and "DENIED" in a.text for a in f.actions)

    f = Fake(max_attempts=2, confirm_timeout_s=1.0)
    f.until(Phase.REQUEST_OFFBOARD)
    f.step(acks=[(176, ACCEPTED)])  # accepted, but the heartbeat keeps saying HOLD
    n_cmds = 0
    for _ in range(round(2.5 / 0.004)):
        f.step(acks=[(176, ACCEPTED)] if f.commands() else [])
        n_cmds += len(f.commands())
        if f.st.phase.terminal:
            break
    assert n_cmds == 1 and f.st.phase is Phase.ABORTED and "not in heartbeat" in f.st.reason


def test_mode_change_by_someone_else_aborts_and_stop_hands_back():
    f = Fake()
    f.to_fly()
    assert f.setpoints()[0].kind is SetpointKind.TRAJECTORY
    f.mode = Mode.RTL  # a failsafe
    f.step()
    assert f.st.phase is Phase.ABORTED and f.st.reason == "mode changed: rtl"
    assert not f.commands() and not f.setpoints()  # never fight it

    f = Fake(handback=Mode.LAND)
    f.to_fly()
    f.step(stop_requested=True)
    assert f.st.phase is Phase.HANDBACK and f.st.reason == "stop requested"
    (cmd,) = f.commands()
    assert cmd.command.params[:3] == (1.0 + 128.0, 4.0, 6.0)  # AUTO.LAND, armed
    hold = f.setpoints()[0]
    assert hold.kind is SetpointKind.HOLD and hold.reference.pos_ned_m[2] == -2.0
    f.step(stop_requested=True, acks=[(176, ACCEPTED)])
    f.mode = Mode.LAND
    f.step(stop_requested=True)
    assert f.st.phase is Phase.DONE and not f.setpoints()

    f = Fake()
    f.until(Phase.STREAMING)
    f.step(stop_requested=True)
    assert f.st.phase is Phase.ABORTED and f.st.reason == "stopped"


def test_heartbeat_loss_aborts_samples_loss_and_arming_refusal_hand_back():
    f = Fake()
    f.to_fly()
    f.step(heartbeat_fresh=False)
    assert f.st.phase is Phase.ABORTED and f.st.reason == "heartbeat lost"
    assert not f.setpoints()

    f = Fake()
    f.to_fly()
    f.step(samples_fresh=False)
    assert f.st.phase is Phase.HANDBACK and f.st.reason == "samples lost"

    f = Fake()
    f.until(Phase.REQUEST_OFFBOARD)
    f.mode = Mode.OFFBOARD
    f.step(acks=[(176, ACCEPTED)])
    f.step(acks=[(400, DENIED)])
    assert f.st.phase is Phase.HANDBACK and f.st.reason == "arm: DENIED"
    assert f.commands()[0].command.params[:3] == (1.0, 4.0, 3.0)  # HOLD, disarmed

    f = Fake()
    f.to_fly()
    f.armed = False  # e.g. the crash detector
    f.step()
    assert f.st.phase is Phase.ABORTED and f.st.reason == "disarmed"


def test_fly_ends_after_duration_and_connecting_times_out():
    f = Fake(duration_s=2.0)
    f.to_fly()
    t0 = f.t
    f.until(Phase.HANDBACK)
    assert math.isclose(f.t - t0, 2.0, abs_tol=0.01) and f.st.reason == "trajectory done"
    f = Fake(connect_timeout_s=1.0)
    f.until(Phase.ABORTED, heartbeat_fresh=False)
    assert f.st.reason == "no heartbeat" and math.isclose(f.t, 1.0, abs_tol=0.01)


def test_start_at_holds_the_start_until_then_and_times_the_trajectory_from_it():
    f = Fake(start_at_s=12.0)
    f.to_fly()
    assert f.st.phase is Phase.FLY and 12.0 <= f.t <= 12.01  # held at the start until 12 s
    assert f.st.fly_t0_s == 12.0  # trajectory time is now − 12 s exactly
    sp = f.setpoints()[0]
    assert sp.kind is SetpointKind.TRAJECTORY and math.isclose(sp.t_traj_s, f.t - 0.004 - 12.0,
                                                               abs_tol=1e-9)
    late = Fake(start_at_s=0.5)  # passed before the start was reached: starts when settled
    late.to_fly()
    assert late.st.fly_t0_s > 0.5 + 0.25
    assert any(isinstance(a, Status) and "late" in a.text for a in late.actions)


def test_goto_plan_climbs_first_and_respects_the_limits():
    start = hold_point(np.array([0.0, 0.0, 0.0]), 0.0)
    goal = hold_point(np.array([3.0, -4.0, -2.0]), math.pi / 2)
    plan = GotoPlan.plan(start, goal, speed_m_s=1.0, acc_m_s2=1.0, yaw_rate_rad_s=0.5)
    ts = np.arange(0.0, plan.duration_s + 0.5, 0.002)
    pts = [plan.sample(t) for t in ts]
    p = np.array([q.pos_ned_m for q in pts])
    v = np.array([q.vel_ned_m_s for q in pts])
    assert np.allclose(p[0], 0.0) and np.allclose(p[-1], goal.pos_ned_m)
    assert np.allclose(v[0], 0.0) and np.allclose(v[-1], 0.0)
    assert np.linalg.norm(v, axis=1).max() <= 1.0 + 1e-9
    acc = np.array([q.acc_ned_m_s2 for q in pts])
    assert np.linalg.norm(acc, axis=1).max() <= 1.0 + 1e-6
    # the velocity is the derivative of the position (continuity, no jumps)
    assert np.allclose(np.gradient(p, ts, axis=0), v, atol=2e-3)
    climbing = p[:, 2] > -2.0 + 1e-9
    assert np.allclose(p[climbing][:, :2], 0.0)  # vertical leg first
    yaw = np.array([q.yaw_rad for q in pts])
    assert yaw[0] == 0.0 and math.isclose(yaw[-1], math.pi / 2)
    assert np.all(yaw[climbing] == 0.0)  # the turn happens on the horizontal leg
    # a lower start: horizontal first, descent last
    plan = GotoPlan.plan(hold_point(np.array([0.0, 0.0, -5.0]), 0.0),
                         hold_point(np.array([2.0, 0.0, -2.0]), 0.0), speed_m_s=1.0,
                         acc_m_s2=1.0)
    mid = plan.sample(plan.segments[0].duration_s * 0.99)
    assert mid.pos_ned_m[2] == -5.0 and mid.pos_ned_m[0] > 1.9


# ------------------------------------------------------------------------------------------
# Mission download
# ------------------------------------------------------------------------------------------


def _upload(rig: Rig, items: list[MissionItem]) -> None:
    """Test-side uploader on the clean GCS link: COUNT, answer each REQUEST_INT, wait for ACK."""
    gcs = rig.gcs
    gcs.send(M.MAVLink_mission_count_message(1, 1, len(items), 0))
    for _ in range(500):
        rig.tick()
        for r in gcs.poll(0.0):
            m = r.msg
            if m.get_type() == "MISSION_REQUEST_INT":
                gcs.send(items[m.seq].to_message(1, 1))
            elif m.get_type() == "MISSION_ACK":
                assert m.type == M.MAV_MISSION_ACCEPTED
                return
    raise AssertionError("upload did not finish")


def test_mission_upload_then_lossy_download_returns_the_items():
    rig = Rig(loss=0.2, seed=7, gcs=True)
    try:
        proj = MapProjection(GeoPoint(*PX4_HOME))
        targets = [(0.0, 0.0, 3.0), (10.0, 5.0, 4.0), (-6.0, 12.0, 5.5), (3.0, -8.0, 2.0)]
        geo = [proj.reproject(n, e) for n, e, _ in targets]
        rel = FRAME_GLOBAL_RELATIVE_ALT_INT

        def e7(x):
            return round(x * 1e7)

        items = [MissionItem(0, rel, NAV_TAKEOFF, param4=math.nan, x=0, y=0, z=3.0)]
        items += [MissionItem(i, rel, NAV_WAYPOINT, param1=float(i), param2=0.5,
                              param4=30.0 * i, x=e7(geo[i][0]), y=e7(geo[i][1]),
                              z=targets[i][2]) for i in (1, 2)]
        items += [MissionItem(3, rel, DO_CHANGE_SPEED, param1=1.0, param2=2.0)]
        items += [MissionItem(4, rel, NAV_WAYPOINT, param1=0.0, param2=math.nan,
                              param4=math.nan, x=e7(geo[3][0]), y=e7(geo[3][1]), z=2.0)]
        items += [MissionItem(5, rel, NAV_LAND, param4=math.nan, x=e7(geo[3][0]),
                              y=e7(geo[3][1]), z=0.0)]
        rig.run(0.5)
        _upload(rig, items)
        dl = download_mission(rig.link, rig.now, wait=rig.advance, timeout_s=30.0)
        assert dl.phase is DownloadPhase.DONE, dl.reason
        assert dl.count == 6 and dl.ignored == ((3, DO_CHANGE_SPEED),)
        assert rig.link.conn.transport.faults.dropped > 0  # the link really lost packets
        assert dl.requests_sent > 7  # …and requests were repeated
        wps = {w.seq: w for w in dl.waypoints}
        assert [w.command for w in dl.waypoints] == [NAV_TAKEOFF, NAV_WAYPOINT, NAV_WAYPOINT,
                                                     NAV_WAYPOINT, NAV_LAND]
        assert math.isnan(wps[0].lat_deg) and wps[0].alt_m == 3.0  # take-off "here"
        for seq, it in ((1, items[1]), (2, items[2]), (4, items[4]), (5, items[5])):
            w = wps[seq]
            assert (w.frame, w.lat_deg, w.lon_deg) == (rel, it.x * 1e-7, it.y * 1e-7)
            assert w.alt_m == it.z and w.alt_is_relative
        assert (wps[1].hold_s, wps[1].accept_radius_m, wps[1].yaw_deg) == (1.0, 0.5, 30.0)
        assert (wps[2].hold_s, wps[2].yaw_deg) == (2.0, 60.0)
        assert math.isnan(wps[4].accept_radius_m) and math.isnan(wps[4].yaw_deg)
        # back to the local frame: within 1 cm (1e-7 deg ≈ 1.1 cm of latitude)
        for seq, idx in ((1, 1), (2, 2), (4, 3)):
            n, e, d = waypoint_ned(wps[seq], proj)
            assert math.hypot(n - targets[idx][0], e - targets[idx][1]) < 0.01
            assert math.isclose(d, -targets[idx][2], abs_tol=1e-6)
        # relative altitudes count from home, not from the origin
        assert math.isclose(waypoint_ned(wps[1], proj, PX4_HOME[2] + 1.0)[2], -5.0)
    finally:
        rig.close()


def test_mission_client_gives_up_and_reports_autopilot_errors():
    client = MissionClient(target=(1, 1), own=(1, 191), retry_s=0.5, max_retries=3)
    dl, out = client.start(0.0)
    assert [m.get_type() for m in out] == ["MISSION_REQUEST_LIST"]
    sent, k = 1, 0
    while not dl.finished:
        k += 1
        dl, out = client.step(dl, [], k * 0.1)
        sent += sum(m.get_type() == "MISSION_REQUEST_LIST" for m in out)
    assert dl.phase is DownloadPhase.FAILED and sent == 4 and k in (20, 21)
    assert out[-1].get_type() == "MISSION_ACK" and out[-1].type == M.MAV_MISSION_OPERATION_CANCELLED

    def from_ap(msg):
        msg.pack(M.MAVLink(None, srcSystem=1, srcComponent=1))  # sets the header
        return msg

    dl, _ = client.start(0.0)
    dl, out = client.step(dl, [from_ap(M.MAVLink_mission_count_message(1, 191, 2, 0))], 0.1)
    assert dl.phase is DownloadPhase.REQUEST_ITEMS and out[0].seq == 0
    # an answer for someone else and an item out of order change nothing
    other = from_ap(M.MAVLink_mission_count_message(1, 42, 5, 0))
    late = from_ap(M.MAVLink_mission_item_int_message(1, 191, 1, 6, 16, 0, 1, 0, 0, 0, 0,
                                                      1, 1, 1.0, 0))
    dl, out = client.step(dl, [other, late], 0.2)
    assert (dl.count, dl.next_seq, out) == (2, 0, ())
    nack = from_ap(M.MAVLink_mission_ack_message(1, 191, M.MAV_MISSION_INVALID_SEQUENCE, 0))
    dl, _ = client.step(dl, [nack], 0.3)
    assert dl.phase is DownloadPhase.FAILED and dl.reason == "autopilot: INVALID_SEQUENCE"


# ------------------------------------------------------------------------------------------
# Encoders through pymavlink's decoder
# ------------------------------------------------------------------------------------------


def _roundtrip(msg):
    return M.MAVLink(None).decode(bytearray(encode(msg, system_id=1, component_id=191)))


def test_motor_command_encoder_round_trips():
    prof = Px4Profile.for_airframe(AF)
    w = np.linspace(AF.omega_min_rad_s, AF.omega_max_rad_s, AF.n_rotors)
    w[0], w[1] = 50.0, 1200.0  # clipped to the range
    got = _roundtrip(prof.motor_setpoint(w, target=(1, 1), time_usec=123_456_789))
    assert got.get_type() == "SET_ACTUATOR_CONTROL_TARGET"
    assert (got.group_mlx, got.target_system, got.target_component, got.time_usec) == (
        0, 1, 1, 123_456_789)
    expect = np.clip((w - 100.0) / 1000.0, 0.0, 1.0)
    assert np.allclose(got.controls, expect, atol=1e-7) and got.controls[0] == 0.0
    assert got.controls[1] == 1.0
    # back to rotor speeds as the plant does: ω = ω_min + c (ω_max − ω_min)
    w_back = 100.0 + np.array(got.controls) * 1000.0
    assert np.allclose(w_back[2:], w[2:], atol=1e-3)
    with pytest.raises(ValueError):
        prof.motor_setpoint(w[:7], target=(1, 1), time_usec=0)
    with pytest.raises(ValueError):
        prof.motor_setpoint(np.full(8, math.nan), target=(1, 1), time_usec=0)


def test_attitude_target_encoder_round_trips_with_normalised_thrust():
    prof = Px4Profile.for_airframe(AF)
    with pytest.raises(RuntimeError):
        prof.thrust_norm(10.0)  # MPC_THR_HOVER not read yet
    prof = prof.with_param("MPC_THR_HOVER", 0.45)
    mg = AF.mass_kg * 9.81
    assert math.isclose(prof.thrust_norm(mg), 0.45)
    assert math.isclose(prof.thrust_norm(1.5 * mg), 0.675)
    assert prof.thrust_norm(-1.0) == 0.0 and prof.thrust_norm(10 * mg) == 1.0
    assert math.isclose(prof.thrust_n(prof.thrust_norm(12.0)), 12.0)
    q = np.array([0.9, 0.1, -0.2, 0.3])  # not unit: normalised by the encoder
    got = _roundtrip(prof.attitude_setpoint(q, 1.2 * mg, target=(1, 1), time_boot_ms=4242))
    assert got.get_type() == "SET_ATTITUDE_TARGET" and got.type_mask == ATT_MASK_ATTITUDE_THRUST
    assert got.type_mask == 7 and got.time_boot_ms == 4242
    assert np.allclose(got.q, q / np.linalg.norm(q), atol=1e-7)
    assert math.isclose(got.thrust, 0.54, rel_tol=1e-6)
    with pytest.raises(ValueError):
        attitude_target_message([1.0, 0.0, 0.0, 0.0], math.nan, target=(1, 1), time_boot_ms=0)
    with pytest.raises(ValueError):
        attitude_target_message([0.0, 0.0, 0.0, 0.0], 0.5, target=(1, 1), time_boot_ms=0)


def test_position_target_type_masks_match_px4():
    t = (1, 1)
    p, v, a = (1.0, 2.0, -3.0), (0.1, 0.2, 0.3), (0.0, 0.0, -0.5)
    cases = [(dict(pos_ned_m=p, yaw_rad=0.5), 2552), (dict(vel_ned_m_s=v, yaw_rad=0.5), 2503),
             (dict(pos_ned_m=p, vel_ned_m_s=v, yaw_rad=0.5), 2496),
             (dict(pos_ned_m=p, vel_ned_m_s=v, acc_ned_m_s2=a, yaw_rad=0.5), 2048)]
    for kw, mask in cases:
        got = _roundtrip(position_target_message(target=t, time_boot_ms=7, **kw))
        assert got.type_mask == mask and got.coordinate_frame == M.MAV_FRAME_LOCAL_NED
        assert math.isclose(got.yaw, 0.5, rel_tol=1e-7)
    ref = Hover((1.0, 2.0, -3.0), yaw_rad=0.25).sample(0.0)
    got = _roundtrip(Px4Profile.for_airframe(AF).position_setpoint(ref, target=t,
                                                                   time_boot_ms=9))
    assert got.type_mask == 0 and (got.x, got.y, got.z) == (1.0, 2.0, -3.0)
    with pytest.raises(ValueError):
        position_target_message(target=t, time_boot_ms=0, yaw_rad=0.0)
    with pytest.raises(ValueError):
        position_target_message(target=t, time_boot_ms=0, pos_ned_m=(math.inf, 0.0, 0.0))
