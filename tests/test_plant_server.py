"""The plant's MAVLink side in process, in lockstep, over in-memory links: PX4's wire rules
(px4-emulation.md) checked message by message, and lockstep determinism of the telemetry."""

import math

import pytest
from pymavlink.dialects.v20 import common as M

from mavlink_bridge.connection import MavConnection
from mavlink_bridge.transport import MemoryTransport
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav import streams
from sitl_plant.mav.process import PX4_HOME, LinkSpec, PlantProcess

NAN = float("nan")


class Rig:
    """A plant process with one in-memory GCS link and a client connection on its far end."""

    def __init__(self, tmp_path=None, mode: str = "normal") -> None:
        a, b = MemoryTransport.pair(clock=lambda: self.proc.time_s if hasattr(self, "proc")
                                    else 0.0)
        tlog = None if tmp_path is None else str(tmp_path / "plant.tlog")
        self.proc = PlantProcess("sitl", [LinkSpec("gcs", "memory", mode, True)],
                                 home=GeoPoint(*PX4_HOME), transports={"gcs": a},
                                 tlog_path=tlog, log=lambda s: None)
        self.client = MavConnection(b, system_id=255, component_id=190)
        self.inbox: list = []

    def run(self, seconds: float) -> list:
        got = []
        for _ in range(round(seconds / self.proc.scenario.control_dt_s)):
            self.proc.control_step()
            got.extend(r.msg for r in self.client.poll(0.0))
        self.inbox.extend(got)
        return got

    def send(self, msg) -> None:
        self.client.send(msg)

    def command(self, cmd: int, *params: float, target: int = 1) -> list:
        p = list(params) + [NAN] * (7 - len(params))
        self.send(M.MAVLink_command_long_message(target, 1, cmd, 0, *p))
        return self.run(0.1)

    def close(self) -> None:
        self.proc.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def of(msgs, mtype):
    return [m for m in msgs if m.get_type() == mtype]


def test_heartbeat_identity_and_default_streams(rig):
    got = rig.run(2.0)
    hb = of(got, "HEARTBEAT")
    assert len(hb) in (2, 3)
    assert hb[0].autopilot == M.MAV_AUTOPILOT_PX4 and hb[0].type == M.MAV_TYPE_OCTOROTOR
    assert hb[0].get_srcComponent() == 1 and hb[0].get_srcSystem() == 1
    assert hb[0].base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb[0].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert 95 <= len(of(got, "ATTITUDE")) <= 101  # SITL GCS link: 50 Hz
    assert len(of(got, "EXTENDED_SYS_STATE")) == 2
    assert of(got, "EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    gp = of(got, "GLOBAL_POSITION_INT")[-1]
    assert abs(gp.lat * 1e-7 - PX4_HOME[0]) < 1e-5 and abs(gp.lon * 1e-7 - PX4_HOME[1]) < 1e-5
    assert abs(gp.alt * 1e-3 - PX4_HOME[2]) < 0.3


def test_command_ack_goes_to_the_sender_and_unknown_is_unsupported(rig):
    rig.run(0.5)
    got = rig.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    ack = of(got, "COMMAND_ACK")
    assert len(ack) == 1 and ack[0].result == M.MAV_RESULT_ACCEPTED
    assert (ack[0].target_system, ack[0].target_component) == (255, 190)
    ver = of(got, "AUTOPILOT_VERSION")
    assert len(ver) == 1 and ver[0].capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert ver[0].capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    got = rig.command(31999)
    assert [a.result for a in of(got, "COMMAND_ACK")] == [M.MAV_RESULT_UNSUPPORTED]
    got = rig.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, target=7)
    assert of(got, "COMMAND_ACK") == []  # not for us: silence


def test_home_position_on_request_and_message_interval(rig):
    rig.run(0.3)
    got = rig.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert of(got, "COMMAND_ACK")[0].result == M.MAV_RESULT_ACCEPTED
    home = of(got, "HOME_POSITION")[0]
    assert abs(home.latitude * 1e-7 - PX4_HOME[0]) < 1e-6
    assert math.hypot(home.x, home.y) < 0.1  # home is where it stands, at the local origin
    got = rig.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    origin = of(got, "GPS_GLOBAL_ORIGIN")[0]
    assert (origin.latitude, origin.longitude) == (round(PX4_HOME[0] * 1e7),
                                                   round(PX4_HOME[1] * 1e7))
    ack = of(rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, 4000),
             "COMMAND_ACK")
    assert ack[0].result == M.MAV_RESULT_ACCEPTED
    n = len(of(rig.run(1.0), "HIGHRES_IMU"))
    assert 245 <= n <= 251
    ack = of(rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, NAN),
             "COMMAND_ACK")
    assert ack[0].result == M.MAV_RESULT_DENIED


def test_ping_is_answered_with_targets(rig):
    rig.send(M.MAVLink_ping_message(123456, 7, 0, 0))
    pongs = of(rig.run(0.05), "PING")
    assert len(pongs) == 1 and pongs[0].seq == 7 and pongs[0].time_usec == 123456
    assert (pongs[0].target_system, pongs[0].target_component) == (255, 190)


def test_arm_takeoff_nan_params_hold_and_land(rig):
    rig.run(1.0)  # EKF initialised, position valid
    ack = of(rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0), "COMMAND_ACK")
    assert ack[0].result == M.MAV_RESULT_ACCEPTED
    ack = of(rig.command(M.MAV_CMD_NAV_TAKEOFF), "COMMAND_ACK")  # all params NaN
    assert ack[0].result == M.MAV_RESULT_ACCEPTED
    got = rig.run(8.0)
    alt = of(got, "GLOBAL_POSITION_INT")[-1].relative_alt * 1e-3
    assert abs(alt - 2.5) < 0.2  # MIS_TAKEOFF_ALT
    hb = of(got, "HEARTBEAT")[-1]
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER (Hold)
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert of(got, "EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_IN_AIR
    ack = of(rig.command(M.MAV_CMD_NAV_LAND), "COMMAND_ACK")
    assert ack[0].result == M.MAV_RESULT_ACCEPTED
    got = rig.run(12.0)
    assert of(got, "EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert not of(got, "HEARTBEAT")[-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED  # auto-disarm


def test_set_mode_and_refusals(rig):
    rig.run(1.0)
    # OFFBOARD without setpoints first: refused (PX4 rule).
    ack = of(rig.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0), "COMMAND_ACK")
    assert ack[0].result in (M.MAV_RESULT_TEMPORARILY_REJECTED, M.MAV_RESULT_DENIED)
    assert any("ffboard" in m.text for m in of(rig.inbox, "STATUSTEXT"))
    # A mode that does not exist.
    ack = of(rig.command(M.MAV_CMD_DO_SET_MODE, 1, 42, 0), "COMMAND_ACK")
    assert ack[0].result != M.MAV_RESULT_ACCEPTED


def test_offboard_nan_setpoint_is_rejected_and_nothing_moves(rig):
    rig.run(1.0)
    q = [1.0, 0.0, 0.0, 0.0]
    rig.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 0b00000111, q, 0, 0, 0, NAN))
    got = rig.run(0.2)
    assert any("rejected" in m.text for m in of(got, "STATUSTEXT"))
    rig.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 0b00000111, q, 0, 0, 0, 1.5))
    got = rig.run(0.2)
    assert any("rejected" in m.text for m in of(got, "STATUSTEXT"))
    assert math.isclose(of(got, "GLOBAL_POSITION_INT")[-1].relative_alt * 1e-3, 0.0, abs_tol=0.1)


class _Tel:
    def __init__(self, yaw_rad: float) -> None:
        self.euler_rad = (0.0, 0.0, yaw_rad)
        self.pos_ned_m = (10.0, -5.0, -3.0)


def _body_setpoint(frame: int, x: float, vx: float, mask: int = 0b110_000_000) -> object:
    # position and velocity used, acceleration ignored (PX4's type_mask bits)
    return M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, x, 0.0, 0.0, vx, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_body_frame_setpoints_rotate_by_the_heading_and_non_finite_ones_are_refused():
    import warnings

    from sitl_plant.mav.server import _offboard_target

    yaw = math.pi / 2  # heading east: body forward is +east
    tgt = _offboard_target(_body_setpoint(M.MAV_FRAME_BODY_OFFSET_NED, 2.0, 1.5),
                           lambda: _Tel(yaw))
    assert tgt.pos_ned_m == pytest.approx([10.0, -3.0, -3.0], abs=1e-12)
    assert tgt.vel_ned_m_s == pytest.approx([0.0, 1.5, 0.0], abs=1e-12)
    calls = []
    for bad in (math.inf, NAN):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no numpy warning on the way to the refusal
            with pytest.raises(ValueError, match="vel_ned_m_s: non-finite"):
                _offboard_target(_body_setpoint(M.MAV_FRAME_BODY_NED, 1.0, bad),
                                 lambda: calls.append(1) or _Tel(yaw))
    assert calls == []  # refused before the telemetry is asked for


def test_garbage_on_the_link_changes_nothing(rig):
    rig.run(0.2)
    rig.client.transport.send(bytes(range(256)) * 4)
    rig.client.transport.send(b"\xfd\x09\x00\x00\x00\xff\xbe\x00\x00\x00" + b"\x00" * 11)
    got = rig.run(1.0)
    assert len(of(got, "HEARTBEAT")) >= 1
    stats = rig.proc.server.links[0].conn.stats
    assert stats.bad_frames + stats.bytes_discarded > 0


def test_lockstep_telemetry_is_byte_identical(tmp_path):
    logs = []
    for k in range(2):
        d = tmp_path / str(k)
        d.mkdir()
        r = Rig(d)
        r.run(1.0)
        r.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0)
        r.command(M.MAV_CMD_NAV_TAKEOFF)
        r.run(3.0)
        r.close()
        logs.append((d / "plant.tlog").read_bytes())
    assert len(logs[0]) > 20_000
    assert logs[0] == logs[1]


def test_lockstep_tick_goes_out_with_the_peers_telemetry_before_the_gcs_is_served():
    """With a lockstep peer, each step's datagram to the peer (its telemetry, then the tick)
    is written before the ground station's telemetry is packed, so that the peer steps while
    the plant serves the other links; every link still gets what is due on it."""
    clock = {"t": 0.0}
    wire: list[tuple[str, bytes, int]] = []  # (link, datagram, GCS frames packed so far)
    ob_plant, ob_peer = MemoryTransport.pair(clock=lambda: clock["t"])
    gcs_plant, gcs_far = MemoryTransport.pair(clock=lambda: clock["t"])
    peer = MavConnection(ob_peer, system_id=1, component_id=191)
    gcs = MavConnection(gcs_far, system_id=255, component_id=190)

    def recorded(name, transport):
        send = transport.send

        def rec(data: bytes) -> None:
            wire.append((name, bytes(data), proc.server.links[1].conn.mav.seq))
            send(data)
            if name == "onboard":  # the peer answers each tick at once (same thread)
                for rm in peer.poll(0.0):
                    if rm.msg.get_type() == "TIMESYNC" and rm.msg.tc1 == 0:
                        peer.send(M.MAVLink_timesync_message(max(1, rm.msg.ts1), rm.msg.ts1))
        transport.send = rec
        return transport

    proc = PlantProcess("sitl", [LinkSpec("onboard", "memory", "onboard"),
                                 LinkSpec("gcs", "memory", "normal", True)],
                        home=GeoPoint(*PX4_HOME),
                        transports={"onboard": recorded("onboard", ob_plant),
                                    "gcs": recorded("gcs", gcs_plant)},
                        lockstep_peer=(1, 191), log=lambda s: None)
    try:
        steps = 100
        for _ in range(steps):
            proc.control_step()
            clock["t"] = proc.time_s
        assert proc.peer_engaged and proc.peer_stalls == 0
        got_gcs = [r.msg.get_type() for r in gcs.poll(0.0)]
    finally:
        proc.close()
    decoder = MavConnection(MemoryTransport.pair()[0], system_id=9, component_id=9)

    def types(data: bytes) -> list[str]:
        return [r.msg.get_type() for r in decoder.feed(data)]

    # once the peer has answered, each step writes one datagram to it, its telemetry then
    # the tick last; the GCS's messages of that step are packed only after it is written
    later = wire[len(wire) // 2:]
    assert sum(name == "onboard" for name, _, _ in later) >= 40
    assert sum(name == "gcs" for name, _, _ in later) >= 10
    for k, (name, data, _) in enumerate(later):
        got = types(data)
        if name == "onboard":
            assert got[-1] == "TIMESYNC" and "TIMESYNC" not in got[:-1]
        else:
            assert "TIMESYNC" not in got  # the GCS gets no tick
            prev_name, _, packed_before = later[k - 1]
            assert prev_name == "onboard"
            assert data[4] == packed_before  # its first frame was packed after the tick went
    assert got_gcs.count("ATTITUDE") >= 10  # the GCS still gets its streams
    assert "HEARTBEAT" in got_gcs


def test_the_lazy_telemetry_snapshot_builds_the_same_messages():
    """The server's snapshot builds the autopilot's whole Telemetry only when a message
    needs more than the kinematic and geodetic fields: every stream message is the same as
    from the whole Telemetry, before the estimate exists, on the ground and in flight, and
    the 250 and 50 Hz streams build no whole Telemetry, nor ATTITUDE_TARGET without an
    attitude setpoint."""
    from sitl_plant.mav import telemetry
    from sitl_plant.mav.telemetry import _BUILDERS, Snapshot

    r = Rig()
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    light = {streams.ATTITUDE, streams.HIGHRES_IMU, streams.LOCAL_POSITION_NED,
             streams.GLOBAL_POSITION_INT, streams.ATTITUDE_QUATERNION, streams.GPS_RAW_INT}
    targets: list[bool] = []  # ATTITUDE_TARGET had something to say, per snapshot
    try:
        checked = 0
        for step in range(3):
            srv = r.proc.server
            lazy = srv.snapshot()
            eager = Snapshot(srv.autopilot.telemetry(srv.state), srv.imu)
            for mid in _BUILDERS:
                a, b = telemetry.build(mid, lazy), telemetry.build(mid, eager)
                assert (a is None) == (b is None), mid
                if a is not None:
                    assert a.pack(mav) == b.pack(mav), a.get_type()
                    checked += 1
                # each message from a fresh snapshot too (the lazy fields made on their own,
                # not read from a Telemetry an earlier message built)
                fresh = srv.snapshot()
                c = telemetry.build(mid, fresh)
                assert (c is None) == (b is None), mid
                if c is not None:
                    assert c.pack(mav) == b.pack(mav), c.get_type()
                if mid in light:  # the 250 and 50 Hz streams: no whole Telemetry built
                    assert fresh._tel is None, mid
                if mid == streams.ATTITUDE_TARGET:  # nothing to say: nothing built for it
                    targets.append(b is not None)
                    if b is None:
                        assert fresh._tel is None
            if step == 0:
                r.run(1.0)
                r.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0)
                r.command(M.MAV_CMD_NAV_TAKEOFF)
            r.run(3.0)
        assert checked >= 3 * (len(_BUILDERS) - 2)
        assert targets == [False, True, True]  # disarmed, then the attitude loop running
    finally:
        r.close()
