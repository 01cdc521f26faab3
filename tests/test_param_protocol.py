"""Parameter microservice: list (paced, lossy with re-requests), read, set (float, byte-wise
int incl. signalling-NaN bit patterns), refusals, target filtering, ParamTable semantics."""

from __future__ import annotations

import heapq
import math
import struct
from dataclasses import dataclass

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion.control.pid import PidGains
from companion.params import ConfigError, ParamGroup, param, specs
from sitl_plant.autopilot.params import (
    HAS_PARAM_ERROR,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    AutopilotParams,
    ParamServer,
    ParamTable,
    decode_param_value,
    param_set_message,
)

GCS = (255, 190)
AP = (1, 1)


@dataclass(frozen=True)
class WideInts(ParamGroup):
    """Test group: an int32 parameter over the full range (its bit patterns include sNaNs)."""

    code: int = param("TST_CODE", 0, -(2**31), 2**31 - 1, "", "any int32", is_int=True)
    gain: float = param("TST_GAIN", 1.5, -10.0, 10.0, "1/s", "a float")


def table() -> ParamTable:
    return ParamTable([AutopilotParams(), PidGains(), WideInts()])


def wire(msg, src=GCS):
    """Encode and decode one message through real MAVLink 2 objects."""
    tx = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return mavlink2.MAVLink(None).parse_buffer(msg.pack(tx))[0]


def send(server: ParamServer, msg, now_s: float = 0.0):
    """Server reply to ``msg``, both directions through the wire."""
    res = server.process(wire(msg), now_s)
    return [wire(m, AP) for m in res.messages], res


def of_type(msgs, name):
    return [m for m in msgs if m.get_type() == name]


# ------------------------------------------------------------------------------------------
# ParamTable and the autopilot group
# ------------------------------------------------------------------------------------------


def test_autopilot_params_are_distinct_from_pid_gains_and_documented():
    names = [s.name for s in specs(AutopilotParams)]
    assert len(names) == len(set(names))
    assert not set(names) & {s.name for s in specs(PidGains)}
    for s in specs(AutopilotParams):
        assert len(s.name) <= 16 and s.description and "\n" not in s.description
        assert s.min <= s.default <= s.max
    p = AutopilotParams()
    assert (p.takeoff_alt_m, p.rtl_return_alt_m, p.acc_rad_m, p.obl_rc_act) == (2.5, 30.0, 2.0, 0)
    assert (p.disarm_land_s, p.disarm_prflt_s, p.of_loss_t_s, p.sys_id) == (2.0, 10.0, 1.0, 1)


def test_table_indices_types_and_immutability():
    t = table()
    n_auto, n_pid = len(specs(AutopilotParams)), len(specs(PidGains))
    assert len(t) == n_auto + n_pid + 2
    assert [e.index for e in t] == list(range(len(t)))
    assert t.entry("MIS_TAKEOFF_ALT").index == 0
    assert t.entry(n_auto).name == specs(PidGains)[0].name  # groups in the given order
    assert t.entry("COM_OBL_RC_ACT").mav_type == MAV_PARAM_TYPE_INT32 == 6
    assert t.entry("MPC_XY_P").mav_type == MAV_PARAM_TYPE_REAL32 == 9
    t2 = t.set("MPC_XY_P", 1.5).set("NAV_ACC_RAD", 3.0)
    assert t.value("MPC_XY_P") == PidGains().xy_p and t2.group(PidGains).xy_p == 1.5
    assert t2.group(AutopilotParams).acc_rad_m == 3.0
    assert t2.groups[1] is t2.group(PidGains) and t2.groups[2] is t.groups[2]
    assert [e.index for e in t2] == [e.index for e in t]
    for bad in (("NO_SUCH", 1.0), ("MPC_THR_HOVER", 0.9), ("COM_OBL_RC_ACT", 2.5),
                ("COM_OBL_RC_ACT", True)):
        with pytest.raises(ConfigError):
            t.set(*bad)


def test_table_rejects_duplicates_and_classes():
    @dataclass(frozen=True)
    class Clash(ParamGroup):
        hover: float = param("MPC_THR_HOVER", 0.5, 0.1, 0.9, "norm", "duplicate")

    with pytest.raises(ConfigError, match="AutopilotParams and Clash"):
        ParamTable([AutopilotParams(), Clash()])
    with pytest.raises(ConfigError, match="instance"):
        ParamTable([AutopilotParams])


# ------------------------------------------------------------------------------------------
# List, read
# ------------------------------------------------------------------------------------------


def test_list_is_paced_and_returns_every_param_exactly_once():
    t = table()
    server = ParamServer(t, list_rate_hz=200.0, list_burst=10)
    first, _ = send(server, mavlink2.MAVLink_param_request_list_message(1, 1), 0.0)
    assert len(first) == 10 and server.listing
    got, now, per_poll = list(first), 0.0, []
    while server.listing:
        now += 0.02  # a 50 Hz transport loop
        out = [wire(m, AP) for m in server.poll(now)]
        per_poll.append(len(out))
        got += out
    assert max(per_poll) <= 10 and now <= 1.0
    assert now == pytest.approx((len(t) - 10) / 200.0, abs=0.03)  # the 200/s bucket rate
    assert sorted(m.param_index for m in got) == list(range(len(t)))
    for m in got:
        e = t.entry(m.param_index)
        assert (m.param_id, m.param_count, m.param_type) == (e.name, len(t), e.mav_type)
        want = t.value(e.index)
        assert decode_param_value(m) == (want if e.spec.is_int else pytest.approx(want, 1e-6))
    assert server.poll(now + 1.0) == []


def test_unpaced_list_and_restart():
    server = ParamServer(table(), list_rate_hz=math.inf)
    msgs, _ = send(server, mavlink2.MAVLink_param_request_list_message(0, 0), 0.0)
    assert len(msgs) == len(server.table) and not server.listing
    paced = ParamServer(table(), list_burst=5)
    send(paced, mavlink2.MAVLink_param_request_list_message(1, 1), 0.0)
    paced.poll(0.1)
    again, _ = send(paced, mavlink2.MAVLink_param_request_list_message(1, 1), 0.2)
    assert [m.param_index for m in again] == list(range(5))  # a new request restarts


def test_read_by_name_and_by_index():
    t = table()
    server = ParamServer(t)
    (m,), _ = send(server, mavlink2.MAVLink_param_request_read_message(
        1, 1, b"COM_DISARM_PRFLT", -1))  # 16 chars: no NUL terminator on the wire
    e = t.entry("COM_DISARM_PRFLT")
    assert (m.param_id, m.param_index, m.param_count) == ("COM_DISARM_PRFLT", e.index, len(t))
    assert decode_param_value(m) == 10.0
    (m,), _ = send(server, mavlink2.MAVLink_param_request_read_message(
        1, 1, b"IGNORED_NAME", t.entry("MAV_SYS_ID").index))
    assert (m.param_id, m.param_type, decode_param_value(m)) == ("MAV_SYS_ID", 6, 1)
    msgs, res = send(server, mavlink2.MAVLink_param_request_read_message(1, 1, b"NOPE", -1))
    assert of_type(msgs, "PARAM_VALUE") == [] and "NOPE" in res.error
    if HAS_PARAM_ERROR:
        (err,) = of_type(msgs, "PARAM_ERROR")
        assert err.error == mavlink2.MAV_PARAM_ERROR_DOES_NOT_EXIST
    msgs, res = send(server, mavlink2.MAVLink_param_request_read_message(1, 1, b"", len(t)))
    assert of_type(msgs, "PARAM_VALUE") == [] and res.error


# ------------------------------------------------------------------------------------------
# Set
# ------------------------------------------------------------------------------------------


def test_set_float_applies_echoes_and_notifies():
    changes = []
    server = ParamServer(table(), on_change=lambda t, n: changes.append((n, t.value(n))))
    (m,), res = send(server, param_set_message(1, 1, "MPC_XY_CRUISE", 7.3, 9))
    assert res.error is None and res.changed == ("MPC_XY_CRUISE",)
    assert m.get_type() == "PARAM_VALUE" and m.param_id == "MPC_XY_CRUISE"
    assert struct.pack("<f", m.param_value) == struct.pack("<f", 7.3)  # the client's bits
    assert server.table.group(AutopilotParams).xy_cruise_m_s == 7.3  # shortest decimal
    assert changes == [("MPC_XY_CRUISE", 7.3)]
    (m,), res = send(server, param_set_message(0, 0, "MPC_THR_HOVER", 0.8, 9))  # the bound
    assert res.error is None and server.table.value("MPC_THR_HOVER") == 0.8
    (m,), res = send(server, param_set_message(1, 1, "MC_ROLLRATE_P", 30.0, 9))
    assert server.table.group(PidGains).roll_rate_p == 30.0
    send(server, param_set_message(1, 1, "MPC_XY_CRUISE", 7.3, 9))  # same value again
    assert len(changes) == 3


@pytest.mark.parametrize("value", [4, 0x7F800001, 0x7FBFFFFF, -5_000_000, -1, 2**31 - 1,
                                   -(2**31), 0])
def test_set_int_bytewise_keeps_every_bit_pattern(value):
    server = ParamServer(table())
    name = "COM_OBL_RC_ACT" if value == 4 else "TST_CODE"
    req = param_set_message(1, 1, name, value, MAV_PARAM_TYPE_INT32)
    frame = req.pack(mavlink2.MAVLink(None, srcSystem=255, srcComponent=190))
    assert frame[10:14] == struct.pack("<i", value)  # byte-wise on the wire
    received = mavlink2.MAVLink(None).parse_buffer(frame)[0]
    res = server.process(received, 0.0)
    assert res.error is None and server.table.value(name) == value
    (echo,) = res.messages
    out = echo.pack(mavlink2.MAVLink(None, srcSystem=1, srcComponent=1))
    assert out[10:14] == struct.pack("<i", value)
    back = mavlink2.MAVLink(None).parse_buffer(out)[0]
    assert (back.param_id, back.param_type, decode_param_value(back)) == (name, 6, value)


def test_out_of_range_set_is_refused_and_old_value_echoed():
    server = ParamServer(table())
    old = server.table.value("MPC_THR_HOVER")
    msgs, res = send(server, param_set_message(1, 1, "MPC_THR_HOVER", 0.9, 9))
    (val,) = of_type(msgs, "PARAM_VALUE")
    assert val.param_id == "MPC_THR_HOVER" and val.param_value == pytest.approx(old, 1e-7)
    assert server.table.value("MPC_THR_HOVER") == old and res.changed == ()
    assert "0.8" in res.error and "MPC_THR_HOVER" in res.error
    if HAS_PARAM_ERROR:
        (err,) = of_type(msgs, "PARAM_ERROR")
        assert (err.target_system, err.target_component) == GCS
        assert (err.param_id, err.error) == ("MPC_THR_HOVER",
                                             mavlink2.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
    for name, value, ptype in (("COM_OBL_RC_ACT", 8, 6), ("COM_OBL_RC_ACT", 3.0, 9),
                               ("MPC_XY_P", math.nan, 9), ("NAV_ACC_RAD", math.inf, 9)):
        before = server.table.value(name)
        msgs, res = send(server, param_set_message(1, 1, name, value, ptype))
        assert res.error and server.table.value(name) == before
        (val,) = of_type(msgs, "PARAM_VALUE")
        assert val.param_type == server.table.entry(name).mav_type
        assert decode_param_value(val) == pytest.approx(before, 1e-6)


def test_unknown_name_refused_without_param_value():
    server = ParamServer(table())
    msgs, res = send(server, param_set_message(1, 1, "NOT_A_PARAM", 1.0, 9))
    assert of_type(msgs, "PARAM_VALUE") == [] and "NOT_A_PARAM" in res.error
    if HAS_PARAM_ERROR:
        (err,) = msgs
        assert err.error == mavlink2.MAV_PARAM_ERROR_DOES_NOT_EXIST


@pytest.mark.parametrize(("target", "answered"), [((1, 1), True), ((0, 0), True),
                                                  ((1, 0), True), ((2, 1), False),
                                                  ((1, 190), False), ((7, 0), False)])
def test_only_requests_for_us_or_broadcast_are_answered(target, answered):
    server = ParamServer(table(), sysid=1, compid=1)
    for msg in (mavlink2.MAVLink_param_request_list_message(*target),
                mavlink2.MAVLink_param_request_read_message(*target, b"MAV_SYS_ID", -1),
                param_set_message(*target, "NAV_ACC_RAD", 4.0, 9)):
        msgs, _ = send(server, msg)
        assert bool(msgs) == answered, msg.get_type()
    assert server.table.value("NAV_ACC_RAD") == (4.0 if answered else 2.0)


def test_local_set_returns_broadcast_value():
    server = ParamServer(table())
    (m,) = server.set("RTL_RETURN_ALT", 45.0)
    assert wire(m, AP).param_value == 45.0 and server.table.value("RTL_RETURN_ALT") == 45.0
    with pytest.raises(ConfigError):
        server.set("RTL_RETURN_ALT", 1000.0)


# ------------------------------------------------------------------------------------------
# Lossy list retrieval with re-requests (what MAVSDK and QGC do)
# ------------------------------------------------------------------------------------------


class LossyChannel:
    """Drops (p), duplicates and delays (reorders) frames between real MAVLink objects."""

    def __init__(self, src, rng, drop_p, dup_p=0.05, max_delay_s=0.02) -> None:
        self.tx = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
        self.rx = mavlink2.MAVLink(None)
        self.rng, self.drop_p, self.dup_p, self.max_delay_s = rng, drop_p, dup_p, max_delay_s
        self._q: list[tuple[float, int, bytes]] = []
        self._n = 0

    def send(self, msgs, now_s: float) -> None:
        for msg in msgs:
            frame = msg.pack(self.tx)
            if self.rng.random() < self.drop_p:
                continue
            for _ in range(2 if self.rng.random() < self.dup_p else 1):
                heapq.heappush(self._q, (now_s + self.rng.random() * self.max_delay_s,
                                         self._n, frame))
                self._n += 1

    def receive(self, now_s: float) -> list:
        out = []
        while self._q and self._q[0][0] <= now_s:
            out += self.rx.parse_buffer(heapq.heappop(self._q)[2]) or []
        return out


class ParamClient:
    """List all, then re-request missing indices by PARAM_REQUEST_READ after a quiet gap."""

    def __init__(self, quiet_s: float = 0.3, batch: int = 5) -> None:
        self.values: dict[int, tuple[str, int, float | int]] = {}
        self.count: int | None = None
        self.quiet_s, self.batch = quiet_s, batch
        self._t_rx = self._t_req = 0.0
        self.rereads = 0

    def start(self, now_s: float) -> list:
        self._t_req = now_s
        return [mavlink2.MAVLink_param_request_list_message(*AP)]

    def handle(self, msg, now_s: float) -> None:
        if msg.get_type() == "PARAM_VALUE":
            self.count = msg.param_count
            self.values[msg.param_index] = (msg.param_id, msg.param_type,
                                            decode_param_value(msg))
            self._t_rx = now_s

    @property
    def done(self) -> bool:
        return self.count is not None and len(self.values) == self.count

    def poll(self, now_s: float) -> list:
        if self.done or now_s - max(self._t_rx, self._t_req) < self.quiet_s:
            return []
        self._t_req = now_s
        if self.count is None:
            return self.start(now_s)
        missing = [i for i in range(self.count) if i not in self.values][:self.batch]
        self.rereads += len(missing)
        return [mavlink2.MAVLink_param_request_read_message(*AP, b"", i) for i in missing]


@pytest.mark.parametrize(("seed", "drop_p"), [(1, 0.2), (2, 0.3), (3, 0.25)])
def test_lossy_list_with_rereads_ends_with_the_full_set(seed, drop_p):
    t = table()
    server = ParamServer(t)
    rng = np.random.default_rng(seed)
    up, down = LossyChannel(GCS, rng, drop_p), LossyChannel(AP, rng, drop_p)
    client = ParamClient()
    now = 0.0
    up.send(client.start(now), now)
    while not client.done and now < 30.0:
        now += 0.01
        for msg in up.receive(now):
            down.send(server.handle(msg, now), now)
        down.send(server.poll(now), now)
        for msg in down.receive(now):
            client.handle(msg, now)
        up.send(client.poll(now), now)
    assert client.done and client.rereads > 0
    for i, (name, ptype, value) in client.values.items():
        e = t.entry(i)
        assert (name, ptype) == (e.name, e.mav_type)
        assert value == (t.value(i) if e.spec.is_int else pytest.approx(t.value(i), 1e-6))
