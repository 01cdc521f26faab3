"""Mission microservice: lossy loopback transfers (MAVSDK mission_transfer_lossy style),
atomicity, validation codes, limits, target filtering, fence/rally types."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion.params import ConfigError
from sitl_plant.autopilot.mission import (
    DO_CHANGE_SPEED,
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    FRAME_MISSION,
    MISSION_TYPE_FENCE,
    MISSION_TYPE_MISSION,
    MISSION_TYPE_RALLY,
    NAV_FENCE_CIRCLE_EXCLUSION,
    NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    NAV_FENCE_RETURN_POINT,
    NAV_LAND,
    NAV_LOITER_TIME,
    NAV_RALLY_POINT,
    NAV_RETURN_TO_LAUNCH,
    NAV_TAKEOFF,
    NAV_WAYPOINT,
    Mission,
    MissionItem,
    MissionServer,
    check_mission,
)

NAN = math.nan
HOME_LAT_E7 = 473977420  # PX4 SITL default home 47.397742, 8.545594
HOME_LON_E7 = 85455940
GCS = (255, 190)
AP = (1, 1)
ACCEPTED = mavlink2.MAV_MISSION_ACCEPTED


# ------------------------------------------------------------------------------------------
# Test harness: a lossy, duplicating, reordering channel through real MAVLink encoders
# ------------------------------------------------------------------------------------------


class LossyChannel:
    """One direction of a UDP-like link: frames packed by a real MAVLink object, dropped with
    ``drop_p``, duplicated with ``dup_p``, delayed by U(0, max_delay_s) (so reordered), and
    decoded by another MAVLink object."""

    def __init__(self, src: tuple[int, int], rng: np.random.Generator, drop_p: float = 0.0,
                 dup_p: float = 0.0, max_delay_s: float = 0.0) -> None:
        self.tx = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
        self.rx = mavlink2.MAVLink(None, srcSystem=0, srcComponent=0)
        self.rng, self.drop_p, self.dup_p, self.max_delay_s = rng, drop_p, dup_p, max_delay_s
        self._queue: list[tuple[float, int, bytes]] = []
        self._n = 0
        self.sent = 0
        self.delivered_types: list[str] = []

    def send(self, msgs: list, now_s: float) -> None:
        for msg in msgs:
            frame = msg.pack(self.tx)
            self.sent += 1
            if self.rng.random() < self.drop_p:
                continue
            copies = 2 if self.rng.random() < self.dup_p else 1
            for _ in range(copies):
                delay = self.rng.random() * self.max_delay_s
                heapq.heappush(self._queue, (now_s + delay, self._n, frame))
                self._n += 1

    def receive(self, now_s: float) -> list:
        out = []
        while self._queue and self._queue[0][0] <= now_s:
            _, _, frame = heapq.heappop(self._queue)
            for m in self.rx.parse_buffer(frame) or []:
                out.append(m)
                self.delivered_types.append(m.get_type())
        return out


class MissionClient:
    """A ground-station side in MAVSDK's style: one transfer at a time, own retries
    (timeout_s × retries), answers any requested seq, checks mission_type on every message.

    In a download only the client retries (the autopilot just answers), so at 30 % loss each
    way a round trip fails 51 % of the time and MAVSDK's 5 retries give up on some item of a
    50-item mission about half the time; 12 retries make that ~1e-4 per transfer.
    """

    def __init__(self, me: tuple[int, int] = GCS, target: tuple[int, int] = AP,
                 timeout_s: float = 0.5, retries: int = 12) -> None:
        self.me, self.target, self.timeout_s, self.retries = me, target, timeout_s, retries
        self.done = True
        self.result: int | str | None = None
        self.items: list[MissionItem] = []
        self.mission_type = 0
        self._mode = ""
        self._last: list = []
        self._t_last = 0.0
        self._tries = 0
        self._count = 0
        self.wrong_type_seen = 0

    def _send(self, msgs: list, now_s: float) -> list:
        self._last, self._t_last, self._tries = msgs, now_s, 0
        return msgs

    def start_upload(self, items: list[MissionItem], mission_type: int, now_s: float) -> list:
        self.done, self.result, self._mode = False, None, "up"
        self.items, self.mission_type = list(items), mission_type
        return self._send([mavlink2.MAVLink_mission_count_message(
            *self.target, len(items), mission_type)], now_s)

    def start_download(self, mission_type: int, now_s: float) -> list:
        self.done, self.result, self._mode = False, None, "down"
        self.items, self.mission_type = [], mission_type
        return self._send([mavlink2.MAVLink_mission_request_list_message(
            *self.target, mission_type)], now_s)

    def _request(self, seq: int) -> object:
        return mavlink2.MAVLink_mission_request_int_message(*self.target, seq,
                                                            self.mission_type)

    def handle(self, msg, now_s: float) -> list:
        if self.done or msg.target_system not in (0, self.me[0]):
            return []
        t = msg.get_type()
        if hasattr(msg, "mission_type") and msg.mission_type != self.mission_type:
            self.wrong_type_seen += 1
            return []
        if t == "MISSION_ACK":
            self.done, self.result = True, msg.type
            return []
        if self._mode == "up" and t == "MISSION_REQUEST_INT" and msg.seq < len(self.items):
            return self._send([self.items[msg.seq].to_message(*self.target)], now_s)
        if self._mode == "down" and t == "MISSION_COUNT" and not self.items:
            self._count = msg.count
            if msg.count == 0:
                self.done, self.result = True, ACCEPTED
                return [mavlink2.MAVLink_mission_ack_message(*self.target, ACCEPTED,
                                                             self.mission_type)]
            return self._send([self._request(0)], now_s)
        if self._mode == "down" and t == "MISSION_ITEM_INT" and msg.seq == len(self.items):
            self.items.append(MissionItem.from_message(msg))
            if len(self.items) == self._count:
                self.done, self.result = True, ACCEPTED
                return [mavlink2.MAVLink_mission_ack_message(*self.target, ACCEPTED,
                                                             self.mission_type)]
            return self._send([self._request(len(self.items))], now_s)
        return []

    def poll(self, now_s: float) -> list:
        if self.done or now_s - self._t_last < self.timeout_s:
            return []
        self._tries += 1
        if self._tries > self.retries:
            self.done, self.result = True, "timeout"
            return []
        self._t_last = now_s
        return self._last


def run(server: MissionServer, client: MissionClient, up: LossyChannel, down: LossyChannel,
        first: list, t0_s: float, dt_s: float = 0.01, t_max_s: float = 120.0) -> float:
    """Step the loopback until the client's transfer ends; returns the end time."""
    t = t0_s
    up.send(first, t)
    while not client.done and t < t0_s + t_max_s:
        t += dt_s
        for msg in up.receive(t):
            down.send([m for m, _ in server.handle(msg, t)], t)
        down.send([m for m, _ in server.poll(t)], t)
        for msg in down.receive(t):
            up.send(client.handle(msg, t), t)
        up.send(client.poll(t), t)
    return t


def links(seed: int, drop_p: float, dup_p: float = 0.05, max_delay_s: float = 0.02):
    rng = np.random.default_rng(seed)
    return (LossyChannel(GCS, rng, drop_p, dup_p, max_delay_s),
            LossyChannel(AP, rng, drop_p, dup_p, max_delay_s))


def survey(n: int, seed: int) -> list[MissionItem]:
    """A MAVSDK/QGC-like mission: takeoff, waypoints (NaN yaw, relative alt, frame 3 as MAVSDK
    sends), a speed change, a loiter, RTL."""
    rng = np.random.default_rng(seed)
    items = [MissionItem(0, FRAME_GLOBAL_RELATIVE_ALT_INT, NAV_TAKEOFF, 1, 1, NAN, 0.0, 0.0,
                         NAN, HOME_LAT_E7, HOME_LON_E7, 10.0)]
    while len(items) < n - 1:
        seq = len(items)
        if seq % 7 == 3:
            items.append(MissionItem(seq, FRAME_MISSION, DO_CHANGE_SPEED, 0, 1, 1.0,
                                     float(rng.uniform(1, 12)), -1.0, 0.0, 0, 0, 0.0))
        elif seq % 11 == 5:
            items.append(MissionItem(seq, FRAME_GLOBAL_RELATIVE_ALT, NAV_LOITER_TIME, 0, 1,
                                     float(rng.uniform(1, 30)), 0.0, 0.0, 0.0,
                                     HOME_LAT_E7 + int(rng.integers(-20000, 20000)),
                                     HOME_LON_E7 + int(rng.integers(-20000, 20000)), 15.0))
        else:
            items.append(MissionItem(
                seq, FRAME_GLOBAL_RELATIVE_ALT, NAV_WAYPOINT, 0, 1, float(rng.uniform(0, 5)),
                float(rng.uniform(0.5, 3)), 0.0, NAN if seq % 2 else float(rng.uniform(-180, 180)),
                HOME_LAT_E7 + int(rng.integers(-20000, 20000)),
                HOME_LON_E7 + int(rng.integers(-20000, 20000)), float(rng.uniform(5, 60))))
    items.append(MissionItem(n - 1, FRAME_MISSION, NAV_RETURN_TO_LAUNCH))
    return items[:n]


def upload(server, items, mission_type=0, seed=0, drop_p=0.0, t0_s=0.0):
    up, down = links(seed, drop_p)
    client = MissionClient()
    t = run(server, client, up, down, client.start_upload(items, mission_type, t0_s), t0_s)
    return client, t


def download(server, mission_type=0, seed=0, drop_p=0.0, t0_s=0.0):
    up, down = links(seed, drop_p)
    client = MissionClient()
    t = run(server, client, up, down, client.start_download(mission_type, t0_s), t0_s)
    return client, t


def wire(msg, src=GCS):
    """Encode and decode one message through real MAVLink objects."""
    tx = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return mavlink2.MAVLink(None).parse_buffer(msg.pack(tx))[0]


FIELDS = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3",
          "param4", "x", "y", "z", "mission_type")


def assert_same_items(got: list[MissionItem], want: list[MissionItem]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        for f in FIELDS:
            a, b = getattr(g, f), getattr(w, f)
            assert (a == b) or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), \
                (g.seq, f, a, b)


# ------------------------------------------------------------------------------------------
# Lossy round trips
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("n", "seed", "drop_p"), [(4, 1, 0.2), (17, 2, 0.25), (50, 3, 0.3),
                                                   (50, 4, 0.25), (33, 5, 0.3)])
def test_lossy_upload_then_download_round_trips(n, seed, drop_p):
    server = MissionServer()
    items = survey(n, seed)
    versions = []
    server_cb = MissionServer(on_change=lambda t, m: versions.append((t, len(m))))
    for srv in (server, server_cb):
        client, t = upload(srv, items, seed=seed, drop_p=drop_p)
        assert client.result == ACCEPTED and client.wrong_type_seen == 0
        assert list(srv.mission(0)) == items
        assert srv.version(0) == 1 and srv.active_uploads == ()
        got, _ = download(srv, seed=seed + 100, drop_p=drop_p, t0_s=t + 1.0)
        assert got.result == ACCEPTED and got.wrong_type_seen == 0
        assert_same_items(got.items, items)
    assert versions == [(0, n)]
    assert server.current_seq == 0  # the takeoff item had current = 1 and is seq 0
    assert server.mission(MISSION_TYPE_FENCE) == Mission(MISSION_TYPE_FENCE)


def test_lossless_transfer_uses_minimal_messages():
    server = MissionServer()
    up, down = links(0, 0.0, dup_p=0.0, max_delay_s=0.0)
    client = MissionClient()
    run(server, client, up, down, client.start_upload(survey(10, 0), 0, 0.0), 0.0)
    # COUNT + 10 items up; 10 requests + 1 ACK down
    assert (up.sent, down.sent) == (11, 11)
    assert down.delivered_types == ["MISSION_REQUEST_INT"] * 10 + ["MISSION_ACK"]


def test_zero_item_mission_upload_clears_and_downloads_empty():
    server = MissionServer()
    upload(server, survey(6, 0))
    assert len(server.mission()) == 6
    client, t = upload(server, [], seed=1, drop_p=0.2, t0_s=10.0)
    assert client.result == ACCEPTED
    assert len(server.mission()) == 0 and server.version(0) == 2
    got, _ = download(server, seed=2, drop_p=0.2, t0_s=t + 1.0)
    assert got.result == ACCEPTED and got.items == []
    msg = server.mission_current_message()
    assert (msg.total, msg.mission_state) == (0xFFFF, mavlink2.MISSION_STATE_NO_MISSION)


# ------------------------------------------------------------------------------------------
# Atomicity
# ------------------------------------------------------------------------------------------


def test_upload_abandoned_midway_times_out_and_keeps_old_mission():
    server = MissionServer(retry_timeout_s=0.5, max_retries=5)
    old = survey(8, 1)
    upload(server, old)
    peer = GCS
    out = server.handle(wire(mavlink2.MAVLink_mission_count_message(1, 1, 5, 0)), 100.0)
    assert out[0][0].get_type() == "MISSION_REQUEST_INT" and out[0][1] == peer
    new = survey(5, 9)
    for seq in range(3):  # the partner sends three items, then goes silent
        server.handle(wire(new[seq].to_message(1, 1)), 100.0 + 0.1 * seq)
    t_progress = 100.2
    requests, cancel_t = [], None
    t = t_progress
    while cancel_t is None and t < 110.0:
        t = round(t + 0.01, 2)
        res = server.poll_result(t)
        for msg, to in res.out:
            assert to == peer
            if msg.get_type() == "MISSION_REQUEST_INT":
                assert msg.seq == 3
                requests.append(t)
            else:
                assert msg.type == mavlink2.MAV_MISSION_OPERATION_CANCELLED
                cancel_t = t
                assert "timed out at item 3/5" in res.error
    assert len(requests) == 5  # max_retries re-requests, 0.5 s apart
    assert np.allclose(np.diff([t_progress, *requests]), 0.5)
    assert cancel_t == pytest.approx(t_progress + 6 * 0.5)
    assert list(server.mission()) == old and server.version(0) == 1
    assert server.active_uploads == ()


def test_upload_cancelled_by_partner_keeps_old_mission():
    server = MissionServer()
    old = survey(5, 2)
    upload(server, old)
    server.handle(wire(mavlink2.MAVLink_mission_count_message(1, 1, 4, 0)), 50.0)
    server.handle(wire(survey(4, 3)[0].to_message(1, 1)), 50.1)
    res = server.process(wire(mavlink2.MAVLink_mission_ack_message(
        1, 1, mavlink2.MAV_MISSION_OPERATION_CANCELLED, 0)), 50.2)
    assert res.out == () and "cancelled by the partner" in res.error
    assert list(server.mission()) == old and server.active_uploads == ()
    # the remaining items of the cancelled transfer are ignored
    assert server.handle(wire(survey(4, 3)[1].to_message(1, 1)), 50.3) == []


def test_lossy_upload_with_invalid_last_item_changes_nothing():
    server = MissionServer()
    old = survey(7, 4)
    upload(server, old)
    bad = survey(12, 5)
    bad[-1] = MissionItem(11, FRAME_MISSION, 177)  # DO_JUMP: not supported
    client, _ = upload(server, bad, seed=6, drop_p=0.25, t0_s=20.0)
    assert client.result == mavlink2.MAV_MISSION_UNSUPPORTED
    assert list(server.mission()) == old and server.version(0) == 1


# ------------------------------------------------------------------------------------------
# Validation codes
# ------------------------------------------------------------------------------------------

WP = MissionItem(0, FRAME_GLOBAL_RELATIVE_ALT, NAV_WAYPOINT, 0, 1, 0.0, 1.0, 0.0, NAN,
                 HOME_LAT_E7, HOME_LON_E7, 20.0)


def _wp(**kw) -> MissionItem:
    fields = {f: getattr(WP, f) for f in FIELDS} | {"seq": 1} | kw
    return MissionItem(**fields)


BAD_ITEMS = [
    (_wp(command=177), mavlink2.MAV_MISSION_UNSUPPORTED),  # DO_JUMP
    (_wp(command=NAV_RALLY_POINT), mavlink2.MAV_MISSION_UNSUPPORTED),  # rally cmd in mission
    (_wp(frame=mavlink2.MAV_FRAME_LOCAL_NED), mavlink2.MAV_MISSION_UNSUPPORTED_FRAME),
    (_wp(frame=mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT), mavlink2.MAV_MISSION_UNSUPPORTED_FRAME),
    (_wp(command=NAV_TAKEOFF, frame=FRAME_MISSION), mavlink2.MAV_MISSION_UNSUPPORTED_FRAME),
    (_wp(param1=-1.0), mavlink2.MAV_MISSION_INVALID_PARAM1),  # negative hold time
    (_wp(param2=math.inf), mavlink2.MAV_MISSION_INVALID_PARAM2),
    (_wp(param4=-math.inf), mavlink2.MAV_MISSION_INVALID_PARAM4),
    (_wp(x=910_000_000), mavlink2.MAV_MISSION_INVALID_PARAM5_X),
    (_wp(y=-1_800_000_001), mavlink2.MAV_MISSION_INVALID_PARAM6_Y),
    (_wp(z=NAN), mavlink2.MAV_MISSION_INVALID_PARAM7),
    (_wp(command=NAV_LOITER_TIME, param1=NAN), mavlink2.MAV_MISSION_INVALID_PARAM1),
    (_wp(command=NAV_LAND, param2=5.0), mavlink2.MAV_MISSION_INVALID_PARAM2),
    (_wp(command=DO_CHANGE_SPEED, frame=FRAME_MISSION, param1=7.0, param2=5.0),
     mavlink2.MAV_MISSION_INVALID_PARAM1),
    (_wp(command=DO_CHANGE_SPEED, frame=FRAME_MISSION, param1=1.0, param2=-3.0),
     mavlink2.MAV_MISSION_INVALID_PARAM2),
]


@pytest.mark.parametrize(("bad", "code"), BAD_ITEMS)
def test_impossible_item_is_nacked_with_its_result_code(bad, code):
    server = MissionServer()
    old = survey(4, 7)
    upload(server, old)
    server.handle(wire(mavlink2.MAVLink_mission_count_message(1, 1, 3, 0)), 1.0)
    assert server.handle(wire(WP.to_message(1, 1)), 1.1)[0][0].seq == 1
    res = server.process(wire(bad.to_message(1, 1)), 1.2)
    (ack, peer), = res.out
    assert ack.get_type() == "MISSION_ACK" and (ack.type, ack.mission_type) == (code, 0)
    assert (ack.target_system, ack.target_component) == GCS == peer
    assert res.error and "item 1" in res.error
    assert list(server.mission()) == old and server.active_uploads == ()


def test_valid_corner_cases_are_accepted():
    ok = [
        WP,  # NaN yaw
        _wp(seq=0, frame=FRAME_GLOBAL_INT, param1=NAN, param2=NAN),  # AMSL, NaN defaults
        _wp(seq=0, command=NAV_LAND, z=NAN, param4=NAN),  # land: altitude optional
        _wp(seq=0, command=NAV_RETURN_TO_LAUNCH, frame=FRAME_MISSION, x=0, y=0, z=0.0),
        _wp(seq=0, command=DO_CHANGE_SPEED, frame=FRAME_MISSION, param1=1.0, param2=-1.0),
        _wp(seq=0, x=-900_000_000, y=1_800_000_000),  # the poles / date line are in range
    ]
    for item in ok:
        assert check_mission(Mission(0, (item,))) is None, item


def test_huge_count_refused_with_no_space():
    server = MissionServer(max_items=1000)
    res = server.process(wire(mavlink2.MAVLink_mission_count_message(1, 1, 1001, 0)), 0.0)
    (ack, _), = res.out
    assert ack.type == mavlink2.MAV_MISSION_NO_SPACE and "1001" in res.error
    assert server.active_uploads == ()
    out = server.handle(wire(mavlink2.MAVLink_mission_count_message(1, 1, 1000, 0)), 0.0)
    assert out[0][0].get_type() == "MISSION_REQUEST_INT" and out[0][0].seq == 0
    out = server.handle(wire(mavlink2.MAVLink_mission_count_message(1, 1, 65535, 1)), 0.0)
    assert out[0][0].type == mavlink2.MAV_MISSION_NO_SPACE and out[0][0].mission_type == 1


def test_uploads_disabled_are_denied():
    server = MissionServer()
    server.uploads_enabled = False
    out = server.handle(wire(mavlink2.MAVLink_mission_count_message(1, 1, 3, 0)), 0.0)
    assert out[0][0].type == mavlink2.MAV_MISSION_DENIED


def test_fence_polygon_vertex_count_must_match_the_vertices():
    v = MissionItem(0, FRAME_GLOBAL_INT, NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 1, 4.0, 0.0,
                    0.0, 0.0, HOME_LAT_E7, HOME_LON_E7, 0.0, MISSION_TYPE_FENCE)
    three = Mission(MISSION_TYPE_FENCE, tuple(_replace(v, seq=i) for i in range(3)))
    rej = check_mission(three)
    assert rej.result == mavlink2.MAV_MISSION_INVALID_PARAM1 and "4 vertices" in rej.reason
    two = Mission(MISSION_TYPE_FENCE, tuple(_replace(v, seq=i, param1=2.0) for i in range(2)))
    assert check_mission(two).result == mavlink2.MAV_MISSION_INVALID_PARAM1
    with pytest.raises(ConfigError, match="fence"):
        MissionServer().set_mission(three)


def _replace(item: MissionItem, **kw) -> MissionItem:
    return MissionItem(**({f: getattr(item, f) for f in FIELDS} | kw))


# ------------------------------------------------------------------------------------------
# Float protocol, targets, duplicates, current item
# ------------------------------------------------------------------------------------------


def test_plain_mission_request_and_item_get_unsupported():
    server = MissionServer()
    upload(server, survey(3, 0))
    res = server.process(wire(mavlink2.MAVLink_mission_request_message(1, 1, 0, 0)), 1.0)
    (ack, peer), = res.out
    assert ack.type == mavlink2.MAV_MISSION_UNSUPPORTED and peer == GCS
    server.handle(wire(mavlink2.MAVLink_mission_count_message(1, 1, 1, 0)), 2.0)
    item = mavlink2.MAVLink_mission_item_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, 47.39,
                                                 8.54, 10.0, 0)
    (ack, _), = server.handle(wire(item), 2.1)
    assert ack.type == mavlink2.MAV_MISSION_UNSUPPORTED and server.active_uploads == ()
    assert len(server.mission()) == 3


@pytest.mark.parametrize(("target", "answered"), [((1, 1), True), ((0, 0), True),
                                                  ((1, 0), True), ((1, 190), True),
                                                  ((2, 1), False), ((1, 5), False),
                                                  ((0, 42), False)])
def test_only_messages_targeted_at_us_or_broadcast_are_answered(target, answered):
    server = MissionServer(sysid=1, compid=1)
    msgs = [mavlink2.MAVLink_mission_count_message(*target, 2, 0),
            mavlink2.MAVLink_mission_request_list_message(*target, 0),
            mavlink2.MAVLink_mission_clear_all_message(*target, 0),
            mavlink2.MAVLink_mission_request_int_message(*target, 0, 0)]
    for m in msgs:
        assert bool(server.handle(wire(m), 0.0)) == answered, m.get_type()


def test_duplicated_last_item_after_completion_is_reacked_once_more():
    server = MissionServer()
    items = survey(3, 0)
    server.handle(wire(mavlink2.MAVLink_mission_count_message(1, 1, 3, 0)), 0.0)
    for it in items:
        out = server.handle(wire(it.to_message(1, 1)), 0.1)
    assert out[0][0].type == ACCEPTED
    again = server.handle(wire(items[-1].to_message(1, 1)), 0.6)
    assert again[0][0].get_type() == "MISSION_ACK" and again[0][0].type == ACCEPTED
    assert server.version(0) == 1  # nothing stored twice
    assert server.handle(wire(items[0].to_message(1, 1)), 0.7) == []


def test_repeated_count_rerequests_instead_of_restarting():
    server = MissionServer()
    items = survey(4, 0)
    count = wire(mavlink2.MAVLink_mission_count_message(1, 1, 4, 0))
    server.handle(count, 0.0)
    server.handle(wire(items[0].to_message(1, 1)), 0.1)
    server.handle(wire(items[1].to_message(1, 1)), 0.2)
    (req, _), = server.handle(count, 0.3)
    assert req.seq == 2
    (req, _), = server.handle(wire(mavlink2.MAVLink_mission_count_message(1, 1, 3, 0)), 0.4)
    assert req.seq == 0  # a different count is a new upload


def test_set_current_and_mission_current_fields():
    server = MissionServer()
    upload(server, survey(6, 0))
    (msg, peer), = server.handle(wire(mavlink2.MAVLink_mission_set_current_message(1, 1, 4)),
                                 1.0)
    assert peer is None and msg.get_type() == "MISSION_CURRENT"
    assert (msg.seq, msg.total, msg.mission_state) == (4, 6, mavlink2.MISSION_STATE_NOT_STARTED)
    assert server.current_seq == 4
    res = server.process(wire(mavlink2.MAVLink_mission_set_current_message(1, 1, 6)), 1.1)
    assert res.out == () and "not in mission" in res.error and server.current_seq == 4
    server.mission_state = mavlink2.MISSION_STATE_COMPLETE
    server.mission_mode = 1
    decoded = wire(server.mission_current_message(), AP)
    assert (decoded.seq, decoded.total, decoded.mission_state, decoded.mission_mode) == \
        (4, 6, mavlink2.MISSION_STATE_COMPLETE, 1)
    with pytest.raises(ValueError):
        server.set_current_seq(6)


def test_download_request_out_of_range_is_invalid_sequence():
    server = MissionServer()
    upload(server, survey(3, 0))
    server.handle(wire(mavlink2.MAVLink_mission_request_list_message(1, 1, 0)), 1.0)
    (ack, _), = server.handle(wire(mavlink2.MAVLink_mission_request_int_message(1, 1, 3, 0)),
                              1.1)
    assert ack.type == mavlink2.MAV_MISSION_INVALID_SEQUENCE


def test_download_serves_the_snapshot_taken_at_request_list():
    server = MissionServer()
    a = survey(4, 0)
    upload(server, a)
    gcs2 = (250, 1)
    server.handle(wire(mavlink2.MAVLink_mission_request_list_message(1, 1, 0)), 1.0)
    server.set_mission(Mission(0, tuple(survey(5, 1))))  # someone replaces it meanwhile
    (item, _), = server.handle(wire(mavlink2.MAVLink_mission_request_int_message(1, 1, 3, 0)),
                               1.1)
    assert MissionItem.from_message(item) == a[3]
    (item, _), = server.handle(wire(mavlink2.MAVLink_mission_request_int_message(1, 1, 3, 0),
                                    gcs2), 1.2)
    assert MissionItem.from_message(item) == survey(5, 1)[3]


# ------------------------------------------------------------------------------------------
# Fence and rally
# ------------------------------------------------------------------------------------------


def fence_items() -> list[MissionItem]:
    corners = [(HOME_LAT_E7 + 30000, HOME_LON_E7 - 30000), (HOME_LAT_E7 + 30000,
               HOME_LON_E7 + 30000), (HOME_LAT_E7 - 30000, HOME_LON_E7 + 30000),
               (HOME_LAT_E7 - 30000, HOME_LON_E7 - 30000)]
    items = [MissionItem(i, FRAME_GLOBAL_INT, NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 1, 4.0,
                         0.0, 0.0, 0.0, la, lo, 0.0, MISSION_TYPE_FENCE)
             for i, (la, lo) in enumerate(corners)]
    items.append(MissionItem(4, FRAME_GLOBAL_INT, NAV_FENCE_CIRCLE_EXCLUSION, 0, 1, 12.5, 0.0,
                             0.0, 0.0, HOME_LAT_E7 + 1000, HOME_LON_E7, 0.0, MISSION_TYPE_FENCE))
    items.append(MissionItem(5, FRAME_GLOBAL_RELATIVE_ALT_INT, NAV_FENCE_RETURN_POINT, 0, 1,
                             0.0, 0.0, 0.0, 0.0, HOME_LAT_E7, HOME_LON_E7, 20.0,
                             MISSION_TYPE_FENCE))
    return items


def test_fence_and_rally_uploads_are_separate_and_retrievable():
    server = MissionServer()
    mission = survey(5, 0)
    upload(server, mission)
    fence = fence_items()
    client, t = upload(server, fence, MISSION_TYPE_FENCE, seed=11, drop_p=0.25, t0_s=5.0)
    assert client.result == ACCEPTED and client.wrong_type_seen == 0
    rally = [MissionItem(i, FRAME_GLOBAL_RELATIVE_ALT_INT, NAV_RALLY_POINT, 0, 1, 0, 0, 0, 0,
                         HOME_LAT_E7 + 500 * i, HOME_LON_E7, 15.0, MISSION_TYPE_RALLY)
             for i in range(3)]
    client, t = upload(server, rally, MISSION_TYPE_RALLY, seed=12, drop_p=0.25, t0_s=t + 1)
    assert client.result == ACCEPTED
    assert (server.version(0), server.version(1), server.version(2)) == (1, 1, 1)
    assert list(server.mission(0)) == mission
    for mtype, want in ((MISSION_TYPE_FENCE, fence), (MISSION_TYPE_RALLY, rally),
                        (MISSION_TYPE_MISSION, mission)):
        got, t = download(server, mtype, seed=20 + mtype, drop_p=0.25, t0_s=t + 1)
        assert got.result == ACCEPTED and got.wrong_type_seen == 0
        assert_same_items(got.items, want)
    # a waypoint is not a fence item
    client, _ = upload(server, [_replace(mission[1], seq=0, mission_type=1)], 1, t0_s=t + 1)
    assert client.result == mavlink2.MAV_MISSION_UNSUPPORTED and len(server.mission(1)) == 6


def test_clear_all_per_type_and_all_types():
    server = MissionServer()
    upload(server, survey(4, 0))
    upload(server, fence_items(), MISSION_TYPE_FENCE)
    (ack, _), = server.handle(wire(mavlink2.MAVLink_mission_clear_all_message(1, 1, 1)), 1.0)
    assert (ack.type, ack.mission_type) == (ACCEPTED, 1)
    assert len(server.mission(1)) == 0 and len(server.mission(0)) == 4
    res = server.process(wire(mavlink2.MAVLink_mission_clear_all_message(
        1, 1, mavlink2.MAV_MISSION_TYPE_ALL)), 2.0)
    assert res.out[0][0].mission_type == 255 and res.changed == (0, 1, 2)
    assert all(len(server.mission(t)) == 0 for t in (0, 1, 2))


# ------------------------------------------------------------------------------------------
# Items
# ------------------------------------------------------------------------------------------


def test_item_is_float32_and_nan_equal_and_survives_the_wire():
    item = _wp(param1=0.1, param4=NAN, z=12.345678)
    assert item.param1 != 0.1 and abs(item.param1 - 0.1) < 1e-8  # float32 of 0.1
    back = MissionItem.from_message(wire(item.to_message(1, 1)))
    assert back == item and hash(back) == hash(item)
    assert back != _replace(item, param4=0.0)
    assert item.alt_is_relative and not _replace(item, frame=FRAME_GLOBAL_INT).alt_is_relative
    assert item.lat_deg == pytest.approx(47.397742)
    with pytest.raises(ValueError):
        MissionItem(70000, 3, 16)
    with pytest.raises(ValueError):
        Mission(0, (_wp(seq=1),))  # seq must equal the index
