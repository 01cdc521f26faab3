"""The companion's controller gains as MAVLink parameters of its component (191)."""

from pymavlink.dialects.v20 import common as M

from companion.process import Companion
from mavlink_bridge.connection import MavConnection
from mavlink_bridge.params import decode_param_value
from mavlink_bridge.transport import MemoryTransport


def rig():
    clock = {"t": 0.0}
    a, b = MemoryTransport.pair(clock=lambda: clock["t"])
    comp = Companion(a, clock=lambda: clock["t"], log=lambda s: None)
    gcs = MavConnection(b, system_id=255, component_id=190)

    def run(seconds: float) -> list:
        got = []
        for _ in range(round(seconds / 0.004)):
            clock["t"] += 0.004
            comp.step(clock["t"])
            got.extend(r.msg for r in gcs.poll(0.0))
        return got

    return comp, gcs, run


def values(msgs):
    return {m.param_id: decode_param_value(m) for m in msgs if m.get_type() == "PARAM_VALUE"}


def test_gcs_lists_reads_and_sets_companion_gains():
    comp, gcs, run = rig()
    gcs.send(M.MAVLink_param_request_list_message(1, 191))
    got = values(run(1.0))
    assert got["NDOB_K1"] == comp.ndob_gains.k1 and "MPC_XY_P" in got
    assert len(got) == len(comp.params.table)
    gcs.send(M.MAVLink_param_set_message(1, 191, b"NDOB_KP", 33.0, M.MAV_PARAM_TYPE_REAL32))
    got = values(run(0.1))
    assert got["NDOB_KP"] == 33.0
    assert comp.ndob_gains.kp == 33.0 and comp.ndob.gains.kp == 33.0  # in force


def test_out_of_range_gain_is_refused_and_old_value_kept():
    comp, gcs, run = rig()
    old = comp.ndob_gains.k3
    gcs.send(M.MAVLink_param_set_message(1, 191, b"NDOB_K3", -5.0, M.MAV_PARAM_TYPE_REAL32))
    msgs = run(0.1)
    assert values(msgs)["NDOB_K3"] == old and comp.ndob.gains.k3 == old
    assert any(m.get_type() == "STATUSTEXT" for m in msgs)


def test_requests_for_the_autopilot_are_not_answered_by_the_companion():
    comp, gcs, run = rig()
    gcs.send(M.MAVLink_param_request_read_message(1, 1, b"NDOB_K1", -1))
    assert values(run(0.1)) == {}
