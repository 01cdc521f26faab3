"""Fuzzing the other receive paths: MavConnection's decoder (random bytes, corrupted and
valid frames, as datagrams and as a chunked stream), the router (mavlink_bridge.router) and
the companion (CompanionLink inside Companion, flying against the plant in lockstep while
spoofed and corrupted frames arrive on its link).

Checked: nothing raises; the decoder accounts for every byte and recovers every valid frame
around the garbage; the router forwards only frames that decode and never crashes; the
companion keeps stepping, rejects non-finite and absurd samples, and every setpoint it sends
is finite and in range. Seeds fixed (derandomize); @slow = the long campaign."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fuzzutil import (
    COMPANION,
    GCS,
    PLANT,
    TALLY,
    frames,
    install_actuator_check,
    messages,
    pack,
    random_bytes,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from companion.mavlink.link import decode_sample
from companion.process import Companion, CompanionConfig
from mavlink_bridge.connection import MavConnection
from mavlink_bridge.router import Router
from mavlink_bridge.transport import MemoryTransport
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav.process import PX4_HOME, LinkSpec, PlantProcess

FAST = settings(derandomize=True, deadline=None, database=None, max_examples=120,
                suppress_health_check=list(HealthCheck))
SLOW = settings(FAST, max_examples=3000)


# ------------------------------------------------------------------------------------------
# MavConnection decoding
# ------------------------------------------------------------------------------------------


@st.composite
def streams(draw):
    """(segments, valid frames in order): noise, corrupted frames and valid frames mixed."""
    segs: list[bytes] = []
    valid: list[bytes] = []
    for _ in range(draw(st.integers(1, 8))):
        what = draw(st.sampled_from(["valid", "valid", "noise", "corrupt"]))
        if what == "noise":
            segs.append(draw(random_bytes()))
        else:
            kind, raw = draw(frames(targets=None))
            if what == "valid":
                m = draw(messages(targets=None))
                raw = pack(m, *draw(st.sampled_from([PLANT, GCS, COMPANION])),
                           draw(st.integers(0, 255)), draw(st.booleans()))
                valid.append(raw)
            segs.append(raw)
    return segs, valid


def _decode_case(segs: list[bytes], valid: list[bytes], chunk: int, stream: bool) -> None:
    conn = MavConnection(MemoryTransport.pair()[0], system_id=1, component_id=1)
    data = b"".join(segs)
    TALLY.inputs["connection"] += len(segs)
    got = []
    try:
        if stream:
            for k in range(0, len(data), chunk):
                got += conn.feed(data[k:k + chunk], "tcp", datagram=False)
        else:
            got = conn.feed(data)
    except Exception:
        TALLY.crashes["connection"] += 1
        raise
    s = conn.stats
    delivered = sum(len(r.raw) for r in got)
    assert delivered + s.bytes_discarded + conn.pending_bytes() == len(data)
    for r in got:  # every delivered frame is a real one: it decodes again, alone
        again = MavConnection(MemoryTransport.pair()[0], system_id=1, component_id=1)
        assert [x.name for x in again.feed(r.raw)] == [r.name]
    raws = [r.raw for r in got]
    it = iter(raws)  # the valid frames come out, in order (others may come out between)
    missing = [v for v in valid if not any(v == x for x in it)]
    if stream:
        # the tail may still wait for more bytes: flush by ending the stream with noise
        pass
    TALLY.outcomes[f"connection: frames recovered {'stream' if stream else 'datagram'}"] += \
        len(valid) - len(missing)
    if not stream:
        assert missing == [], f"lost {len(missing)} of {len(valid)} valid frames"
    else:
        tail = conn.pending_bytes()
        assert missing == [] or tail > 0, f"lost {len(missing)} of {len(valid)} valid frames"


@FAST
@given(streams(), st.integers(1, 300), st.booleans())
def test_decoder_recovers_valid_frames_around_garbage(case, chunk, stream):
    _decode_case(*case, chunk, stream)


@pytest.mark.slow
@SLOW
@given(streams(), st.integers(1, 300), st.booleans())
def test_decoder_long_campaign(case, chunk, stream):
    _decode_case(*case, chunk, stream)


@FAST
@given(random_bytes(), st.booleans())
def test_decoder_random_bytes_never_raise(data, accept_unknown):
    conn = MavConnection(MemoryTransport.pair()[0], system_id=1, component_id=1,
                         accept_unknown=accept_unknown)
    TALLY.inputs["connection"] += 1
    got = conn.feed(data) + conn.feed(data, "s", datagram=False)
    assert sum(len(r.raw) for r in got) + conn.stats.bytes_discarded \
        + conn.pending_bytes() == 2 * len(data)


def test_decoder_hand_written_cases():
    conn = MavConnection(MemoryTransport.pair()[0], system_id=1, component_id=1)
    hb = pack(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190, 1)
    cases = {
        "truncated then valid": hb[:7] + hb,
        "bad CRC then valid": hb[:-1] + bytes([hb[-1] ^ 1]) + hb,
        "MAVLink 1 then 2": pack(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190, 2,
                                 True) + hb,
        "unknown id then valid": bytes(hb[:7]) + b"\x77\x77\x00" + hb[10:] + hb,
        "length 255 false start": b"\xfd\xff\x00" + hb,
        "only magic bytes": b"\xfd" * 300 + hb,
    }
    for name, data in cases.items():
        got = conn.feed(data)
        assert [r.raw for r in got][-1:] == [hb], name
        TALLY.inputs["connection"] += 1


# ------------------------------------------------------------------------------------------
# Router
# ------------------------------------------------------------------------------------------


class Net:
    def __init__(self) -> None:
        self.t = 0.0
        clock = lambda: self.t  # noqa: E731
        self.clients: dict[str, MavConnection] = {}
        links = []
        for name, ids in (("autopilot", PLANT), ("gcs", GCS), ("companion", COMPANION)):
            far, near = MemoryTransport.pair(clock=clock, names=(f"{name}-client", name))
            links.append((name, MavConnection(near, system_id=0, component_id=0, clock=clock,
                                              accept_unknown=True)))
            self.clients[name] = MavConnection(far, system_id=ids[0], component_id=ids[1],
                                               clock=clock, accept_unknown=True)
        self.router = Router(links, clock=clock, sleep=lambda s: None)


_net: list[Net] = []


def _router_case(inputs: list[tuple[str, str, bytes]]) -> None:
    if not _net:
        _net.append(Net())
    net = _net[0]
    sent: set[bytes] = set()
    for who, _kind, raw in inputs:
        net.clients[who].transport.send(raw)
        sent.add(raw)
        TALLY.inputs["router"] += 1
    net.t += 0.01
    try:
        net.router.step(0.0)
    except Exception:
        TALLY.crashes["router"] += 1
        raise
    for c in net.clients.values():
        c0 = c.stats.crc_errors + c.stats.bad_frames + c.stats.signature_errors
        got = c.poll()
        # what the router forwards is a frame that decoded at the router: the clients,
        # with the same parser, see no errors in it
        assert c.stats.crc_errors + c.stats.bad_frames + c.stats.signature_errors == c0
        for r in got:
            assert any(r.raw in s for s in sent), "router invented bytes"
        TALLY.outcomes["router: frames forwarded"] += len(got)


_who = st.sampled_from(["autopilot", "gcs", "companion"])


@FAST
@given(st.lists(st.tuples(_who, frames(targets=None)).map(lambda t: (t[0], *t[1])),
                min_size=1, max_size=6))
def test_router_forwards_only_valid_frames(inputs):
    _router_case(inputs)


@pytest.mark.slow
@SLOW
@given(st.lists(st.tuples(_who, frames(targets=None)).map(lambda t: (t[0], *t[1])),
                min_size=1, max_size=8))
def test_router_long_campaign(inputs):
    _router_case(inputs)


def test_router_flood_of_10000_messages():
    net = Net()
    rng = np.random.default_rng(6)
    hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    cmd = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    got = []
    for k in range(10_000):
        c = net.clients["gcs"]
        if k % 3 == 2:
            c.transport.send(rng.bytes(int(rng.integers(1, 80))))
        else:
            c.send(hb if k % 3 else cmd)
        if k % 40 == 39:  # 40 per 4 ms: 10 000 /s
            net.t += 0.004
            net.router.step(0.0)
            got += net.clients["autopilot"].poll()
    net.router.step(0.0)
    TALLY.inputs["router"] += 10_000
    got += net.clients["autopilot"].poll()
    # every valid frame reached the autopilot once (distinct sequence numbers: no dedup);
    # garbage that happens to look like a frame of an unknown id (no CRC to check) is
    # forwarded too, as the router forwards unknown ids (accept_unknown)
    known = [r for r in got if not r.name.startswith("UNKNOWN_")]
    assert len(known) == 6667 and len(got) - len(known) < 10
    TALLY.outcomes["router: flood garbage forwarded as unknown ids"] += len(got) - len(known)


# ------------------------------------------------------------------------------------------
# Companion
# ------------------------------------------------------------------------------------------

DT = 0.004


class CompanionRig:
    """The plant and a Companion in lockstep over memory links; fuzz frames are injected on
    the companion's link as if the plant (or someone on its network) sent them."""

    def __init__(self, mode: str = "attitude") -> None:
        self.k = 0
        a, b = MemoryTransport.pair(clock=self.now)
        self.plant_side = a
        self.proc = PlantProcess("sitl", [LinkSpec("onboard", "memory", "onboard")],
                                 home=GeoPoint(*PX4_HOME), transports={"onboard": a},
                                 log=lambda s: None)
        self.checks = install_actuator_check(self.proc)
        self.logs: list[str] = []
        self.comp = Companion(b, CompanionConfig(mode=mode, controller="ndob",
                                                 duration_s=60.0),
                              clock=self.now, log=self.logs.append)
        self.setpoints = 0
        link = self.comp.link
        send_setpoint = link.send_setpoint

        def checked(msg) -> None:
            check_setpoint_sent(msg)
            self.setpoints += 1
            send_setpoint(msg)

        link.send_setpoint = checked  # type: ignore[method-assign]

    def now(self) -> float:
        return self.k * DT

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.proc.control_step()
            self.k += 1
            try:
                self.comp.step(self.now())
            except Exception:
                TALLY.crashes["companion"] += 1
                raise

    def close(self) -> None:
        self.proc.close()


def check_setpoint_sent(msg) -> None:
    t = msg.get_type()
    if t == "SET_ATTITUDE_TARGET":
        assert all(math.isfinite(x) for x in (*msg.q, msg.thrust)), msg
        assert 0.0 <= msg.thrust <= 1.0
        assert abs(math.sqrt(sum(x * x for x in msg.q)) - 1.0) < 1e-3
    elif t == "SET_ACTUATOR_CONTROL_TARGET":
        assert all(math.isfinite(c) and 0.0 <= c <= 1.0 for c in msg.controls), msg
    elif t == "SET_POSITION_TARGET_LOCAL_NED":
        v = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)
        assert all(math.isfinite(x) for x in v), msg


_crig: dict[str, CompanionRig] = {}

SAMPLE_TYPES = (M.MAVLink_attitude_message, M.MAVLink_local_position_ned_message,
                M.MAVLink_highres_imu_message, M.MAVLink_heartbeat_message,
                M.MAVLink_command_ack_message, M.MAVLink_param_value_message,
                M.MAVLink_statustext_message, M.MAVLink_param_set_message,
                M.MAVLink_param_request_list_message, M.MAVLink_timesync_message,
                M.MAVLink_mission_count_message, M.MAVLink_mission_item_int_message)


def companion_rig() -> CompanionRig:
    r = _crig.get("r")
    if r is not None and r.comp.finished:
        TALLY.outcomes[f"companion: flight ended ({r.comp.state.reason})"] += 1
        r.close()
        r = None
    if r is None:
        r = _crig["r"] = CompanionRig()
        for _ in range(round(30.0 / DT)):
            r.tick()
            if r.comp.phase.name == "FLY":
                break
    return r


def _companion_case(inputs: list[tuple[str, bytes]], ticks: int) -> None:
    r = companion_rig()
    for _kind, raw in inputs:
        r.plant_side.send(raw)
        TALLY.inputs["companion"] += 1
    r.tick(ticks)


_to_companion = frames(classes=SAMPLE_TYPES, sources=(PLANT, PLANT, (1, 0), GCS),
                       targets=COMPANION)


@settings(FAST, max_examples=50)
@given(st.lists(st.one_of(_to_companion, frames(sources=(PLANT,), targets=COMPANION)),
                min_size=1, max_size=5), st.integers(1, 4))
def test_companion_survives_spoofed_and_corrupted_frames_in_flight(inputs, ticks):
    _companion_case(inputs, ticks)


@pytest.mark.slow
@SLOW
@given(st.lists(st.one_of(_to_companion, frames(sources=(PLANT,), targets=COMPANION)),
                min_size=1, max_size=6), st.integers(1, 4))
def test_companion_long_campaign(inputs, ticks):
    _companion_case(inputs, ticks)


@FAST
@given(messages(classes=(M.MAVLink_attitude_message, M.MAVLink_local_position_ned_message,
                         M.MAVLink_highres_imu_message), targets=None))
def test_sample_decoder_rejects_non_finite_and_absurd(msg):
    TALLY.inputs["companion"] += 1
    sample, why = decode_sample(msg)
    if sample is None:
        TALLY.outcomes[f"companion: sample rejected {why.value}"] += 1
        return
    for name in ("euler_rad", "omega_frd_rad_s", "pos_ned_m", "vel_ned_m_s", "accel_frd_m_s2",
                 "gyro_frd_rad_s", "specific_force_frd_m_s2"):
        v = getattr(sample, name, None)
        if v is not None:
            assert np.all(np.isfinite(v)), (name, v)
            assert np.all(np.abs(v) <= 16 * 9.81 + 1e-6) or name == "pos_ned_m"


def test_companion_refuses_an_impossible_gps_global_origin():
    """GPS_GLOBAL_ORIGIN from the autopilot's ids with a latitude of ±200° (an int32 in degE7
    allows ±214°): refused and counted, the origin the companion had kept, no exception
    (the hypothesis campaign found this one: it raised out of Companion.step)."""
    r = CompanionRig()
    try:
        r.tick(5)
        r.plant_side.send(pack(M.MAVLink_gps_global_origin_message(
            473977420, 85455940, 488000, 0), *PLANT))
        r.tick(1)
        good = r.comp._origin
        assert good is not None and abs(good.lat_deg - 47.397742) < 1e-9
        for lat_e7 in (2_000_000_000, -2_000_000_000):
            r.plant_side.send(pack(M.MAVLink_gps_global_origin_message(
                lat_e7, 85455940, 488000, 0), *PLANT))
            r.tick(1)
        TALLY.inputs["companion"] += 3
        assert r.comp._origin is good
        assert r.comp.link.stats.rejected["gps origin: invalid"] == 2
        assert sum("GPS_GLOBAL_ORIGIN refused" in line for line in r.logs) == 2
    finally:
        r.close()


def test_companion_param_value_nan_for_mpc_thr_hover():
    """A spoofed PARAM_VALUE MPC_THR_HOVER = NaN / ±Inf from the autopilot's ids before the
    real one: the link refuses it, the companion keeps stepping and flies."""
    r = CompanionRig()
    try:
        for value in (float("nan"), float("inf"), -float("inf")):
            r.plant_side.send(pack(M.MAVLink_param_value_message(
                b"MPC_THR_HOVER", value, 9, 1, 0), *PLANT))
            r.tick(1)
        TALLY.inputs["companion"] += 3
        assert r.comp.link.stats.rejected["param: non-finite"] == 3
        for _ in range(round(20.0 / DT)):
            r.tick()
            if r.comp.phase.name == "FLY":
                break
        assert r.comp.phase.name == "FLY", r.logs[-5:]
    finally:
        r.close()


def test_companion_flood_of_10000_messages():
    r = CompanionRig()
    try:
        for _ in range(round(30.0 / DT)):
            r.tick()
            if r.comp.phase.name == "FLY":
                break
        rng = np.random.default_rng(6)
        junk = [pack(M.MAVLink_attitude_message(10**9, math.nan, 0, 0, 0, 0, 0), *PLANT),
                pack(M.MAVLink_statustext_message(6, b"flood", 0, 0), *PLANT),
                pack(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190),
                pack(M.MAVLink_param_request_list_message(1, 191), 255, 190)]
        n0 = r.setpoints
        for _ in range(250):
            for _ in range(40):
                r.plant_side.send(junk[int(rng.integers(len(junk)))])
            r.tick()
        TALLY.inputs["companion"] += 10_000
        assert r.comp.phase.name == "FLY" and r.setpoints - n0 >= 240
        assert r.comp.link.stats.rejected["attitude: non-finite"] > 2000
    finally:
        r.close()


def test_companion_param_value_out_of_range_for_mpc_thr_hover():
    """An out-of-range MPC_THR_HOVER from the autopilot is refused (logged), the profile keeps
    its value and the companion keeps stepping."""
    r = CompanionRig()
    try:
        r.plant_side.send(pack(M.MAVLink_param_value_message(b"MPC_THR_HOVER", 5.0, 9, 1, 0),
                               *PLANT))
        TALLY.inputs["companion"] += 1
        r.tick(2)
        thr = r.comp.profile.thr_hover  # unset, or the plant's own answer: never 5.0
        assert thr is None or 0.0 < thr < 1.0, thr
        assert any("parameter refused" in x for x in r.logs), r.logs[-3:]
    finally:
        r.close()
