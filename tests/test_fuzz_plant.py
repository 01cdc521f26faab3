"""Fuzzing the plant's receive path (AutopilotServer in a PlantProcess, memory links): random
bytes, corrupted pymavlink frames, every message type with NaN / ±Inf / extreme fields, and
targeted invalid setpoints, commands, parameters and missions, on the ground and in offboard
flight. Checked after every control step (PlantRig): the actuator command is finite and
within the rotor limits, the vehicle state is finite, nothing escapes the loop. Invalid
commands are refused with the protocol's answer and a STATUSTEXT saying why.

Seeds are fixed (derandomize): the runs are reproducible. The @slow variants are the long
campaign reported in docs/reliability.md (tools/fuzz_campaign.py prints the tallies)."""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest
from fuzzutil import (
    COMPANION,
    GCS,
    NAN,
    PLANT,
    TALLY,
    PlantRig,
    f32,
    frames,
    messages,
    of,
    random_bytes,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from mavlink_bridge.params import param_set_message, shortest_float32

FAST = settings(derandomize=True, deadline=None, database=None, max_examples=150,
                suppress_health_check=list(HealthCheck))
SLOW = settings(FAST, max_examples=3000)

_rigs: dict[str, PlantRig] = {}


def rig(kind: str) -> PlantRig:
    """A shared rig, ``"ground"`` (disarmed) or ``"air"`` (hovering in OFFBOARD); rebuilt when
    a fuzz input (a valid disarm, a wild accepted setpoint) has ended the flight."""
    r = _rigs.get(kind)
    if r is not None and kind == "air":
        tel = r.tel
        if not (tel.armed and tel.custom_mode == 6 << 16) or r.proc.sim.state.pos_ned_m[2] > -1.0:
            r.close()
            r = None
            TALLY.outcomes["plant: air rig rebuilt"] += 1
    if r is None:
        r = _rigs[kind] = PlantRig()
        if kind == "air":
            r.fly_offboard()
    return r


def fresh() -> PlantRig:
    """A rig of its own (closed at exit), for the hand-written cases."""
    r = PlantRig()
    _fresh.append(r)
    return r


_fresh: list[PlantRig] = []


@pytest.fixture(autouse=True)
def _close_fresh():
    yield
    while _fresh:
        _fresh.pop().close()


def stepped(r: PlantRig, path: str, n: int) -> list:
    try:
        return r.step(n)
    except Exception:
        TALLY.crashes[path] += 1
        raise


# ------------------------------------------------------------------------------------------
# Oracles: independent statements of what is invalid (the server may refuse more)
# ------------------------------------------------------------------------------------------


def _fin(*v: float) -> bool:
    return all(math.isfinite(x) for x in v)


def setpoint_problem(msg) -> str | None:
    """Why an offboard setpoint addressed to us must be refused, None if it may be flown."""
    t, tm = msg.get_type(), getattr(msg, "type_mask", 0)
    if t == "SET_ATTITUDE_TARGET":
        if not (_fin(msg.thrust) and 0.0 <= msg.thrust <= 1.0):
            return f"thrust {msg.thrust}"
        if not tm & 0x80:
            if not _fin(*msg.q):
                return "non-finite quaternion"
            if abs(math.sqrt(sum(x * x for x in msg.q)) - 1.0) > 1e-3:
                return "non-unit quaternion"
            return None
        if tm & 7 == 7:
            return "neither attitude nor rates"
        if not _fin(msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate):
            return "non-finite rates"
        return None
    if t == "SET_POSITION_TARGET_LOCAL_NED":
        if msg.coordinate_frame not in (1, 7, 8, 9, 12):
            return f"frame {msg.coordinate_frame}"
        groups = [((msg.x, msg.y, msg.z), 0), ((msg.vx, msg.vy, msg.vz), 3),
                  ((msg.afx, msg.afy, msg.afz), 6)]
        used = [(v, b) for v, b in groups if (tm >> b) & 7 != 7]
        if not used:
            return "no position, velocity or acceleration"
        for v, b in used:
            if any(not (tm >> (b + k)) & 1 and not math.isfinite(v[k]) for k in range(3)):
                return "non-finite component"
        if not tm & (1 << 10) and not _fin(msg.yaw):
            return "non-finite yaw"
        if not tm & (1 << 11) and not _fin(msg.yaw_rate):
            return "non-finite yaw rate"
        return None
    if t == "SET_ACTUATOR_CONTROL_TARGET":
        if msg.group_mlx != 0:
            return "group"
        if not all(_fin(c) and 0.0 <= c <= 1.0 for c in msg.controls):
            return "controls outside [0, 1]"
        return None
    raise AssertionError(t)


SETPOINTS = (M.MAVLink_set_attitude_target_message,
             M.MAVLink_set_position_target_local_ned_message,
             M.MAVLink_set_actuator_control_target_message)


@st.composite
def setpoints(draw):
    """Setpoints addressed to the plant, mostly invalid: special floats in random fields."""
    cls = draw(st.sampled_from(SETPOINTS))
    if cls is M.MAVLink_set_attitude_target_message:
        q = draw(st.one_of(st.lists(f32(), min_size=4, max_size=4),
                           st.sampled_from([[0.0] * 4, [1.0, 0, 0, 0], [2.0, 0, 0, 0],
                                            [0.5, 0.5, 0.5, 0.5], [NAN, 0, 0, 0]])))
        thrust = draw(st.one_of(f32(), st.sampled_from([1.5, -0.1, 1.0001, -1e-7, 0.5])))
        return cls(0, 1, 1, draw(st.sampled_from([0, 7, 0x80, 0x87, 1, 0x81])), q,
                   draw(f32()), draw(f32()), draw(f32()), thrust)
    if cls is M.MAVLink_set_position_target_local_ned_message:
        mask = draw(st.sampled_from([0b0000_1111_1111_1000, 0b0000_1111_1100_0111,
                                     0b0000_1110_0011_1111, 0, 0b0000_1101_1111_1111,
                                     0b0000_1111_1111_1111, 0x0DF8]))
        v = [draw(st.one_of(f32(), st.floats(-5, 5, width=32))) for _ in range(11)]
        frame = draw(st.sampled_from([1, 1, 1, 7, 8, 12, 0, 3, 255]))
        return cls(0, 1, 1, frame, mask, *v)
    controls = draw(st.lists(st.one_of(f32(), st.floats(0, 1, width=32)), min_size=8,
                             max_size=8))
    return cls(0, draw(st.sampled_from([0, 0, 0, 1, 3])), 1, 1, controls)


# ------------------------------------------------------------------------------------------
# Untargeted: anything on any link, ground and air
# ------------------------------------------------------------------------------------------


def _fuzz_links(kind: str, inputs: list[tuple[str, bytes]], noise: bytes, steps: int) -> None:
    r = rig(kind)
    path = "plant"
    for k, (mutation, raw) in enumerate(inputs):
        conn = r.gcs if k % 2 else r.companion
        conn.transport.send(raw)
        TALLY.inputs[path] += 1
        TALLY.outcomes[f"plant: {mutation}"] += 1
    if noise:
        r.gcs.transport.send(noise)
        TALLY.inputs[path] += 1
    if kind == "air":
        r.companion.send(r.hold_setpoint())
    stepped(r, path, steps)


@FAST
@given(st.lists(frames(), min_size=1, max_size=6), random_bytes(), st.integers(1, 3))
def test_any_frame_on_the_ground(inputs, noise, steps):
    _fuzz_links("ground", inputs, noise, steps)


@FAST
@given(st.lists(frames(), min_size=1, max_size=6), random_bytes(), st.integers(1, 3))
def test_any_frame_in_offboard_flight(inputs, noise, steps):
    _fuzz_links("air", inputs, noise, steps)


@pytest.mark.slow
@SLOW
@given(st.lists(frames(), min_size=1, max_size=8), random_bytes(), st.integers(1, 3))
def test_any_frame_long_campaign(inputs, noise, steps):
    _fuzz_links("air", inputs, noise, steps)
    _fuzz_links("ground", inputs, noise, steps)


# ------------------------------------------------------------------------------------------
# Setpoints: invalid ones never reach the controller
# ------------------------------------------------------------------------------------------


def _setpoint_case(msg, sender: str) -> None:
    r = rig("air")
    conn = r.companion if sender == "companion" else r.gcs
    conn.send(r.hold_setpoint())
    stepped(r, "plant", 1)
    link = r.link("onboard" if sender == "companion" else "gcs")
    rejected0, t = link.stats["rejected"], r.proc.time_s
    n_text = len(r.companion_inbox)
    suppressed0 = r.server.texts.suppressed
    conn.send(msg)
    TALLY.inputs["plant"] += 1
    stepped(r, "plant", 1)
    accepted = r.server.state.ob_last_s == t
    why = setpoint_problem(msg)
    TALLY.outcomes[f"plant: setpoint {'refused' if why else 'valid'}"] += 1
    if why is not None:
        if accepted:
            TALLY.invalid_executed["plant"] += 1
        assert not accepted, f"{why}: {msg}"
        assert link.stats["rejected"] == rejected0 + 1
        texts = [m.text for m in of(r.companion_inbox[n_text:], "STATUSTEXT")]
        # said, or held back by the STATUSTEXT rate limit and counted for a later report
        assert any("setpoint rejected" in x for x in texts) or \
            r.server.texts.suppressed > suppressed0, texts
    # whatever it was, return to a hold before the next case
    for _ in range(3):
        conn.send(r.hold_setpoint())
        stepped(r, "plant", 2)


@FAST
@given(setpoints(), st.sampled_from(["companion", "gcs"]))
def test_invalid_setpoints_are_refused_in_flight(msg, sender):
    _setpoint_case(msg, sender)


@pytest.mark.slow
@SLOW
@given(setpoints(), st.sampled_from(["companion", "gcs"]))
def test_invalid_setpoints_long_campaign(msg, sender):
    _setpoint_case(msg, sender)


def test_setpoints_for_another_system_are_ignored():
    r = rig("air")
    t = r.proc.time_s
    r.companion.send(M.MAVLink_set_attitude_target_message(0, 7, 1, 0, [1, 0, 0, 0], 0, 0, 0,
                                                           0.9))
    r.step(1)
    assert r.server.state.ob_last_s != t


# ------------------------------------------------------------------------------------------
# Commands: one ACK each, invalid ones refused with a reason
# ------------------------------------------------------------------------------------------

C = M
COMMANDS = (C.MAV_CMD_COMPONENT_ARM_DISARM, C.MAV_CMD_NAV_TAKEOFF, C.MAV_CMD_DO_SET_MODE,
            C.MAV_CMD_DO_REPOSITION, C.MAV_CMD_DO_CHANGE_SPEED, C.MAV_CMD_MISSION_START,
            C.MAV_CMD_SET_MESSAGE_INTERVAL, C.MAV_CMD_REQUEST_MESSAGE,
            C.MAV_CMD_GET_MESSAGE_INTERVAL, C.MAV_CMD_NAV_RETURN_TO_LAUNCH, 31999, 0, 65535)


def command_problem(cmd: int, p: list[float], mission_len: int) -> str | None:
    """Why a COMMAND_LONG must be refused (None: it may be accepted)."""
    if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM and p[0] not in (0.0, 1.0):
        return "arm: param1 not 0/1"
    if cmd == C.MAV_CMD_DO_SET_MODE and not _fin(p[0], p[1]):
        return "set mode: NaN"
    if cmd == C.MAV_CMD_NAV_TAKEOFF and math.isinf(p[6]):  # (param4, yaw, is not used)
        return "takeoff: infinite"
    if cmd == C.MAV_CMD_DO_REPOSITION:
        if any(math.isinf(x) for x in (p[0], p[3], p[4], p[5], p[6])):
            return "reposition: infinite"
        if _fin(p[4]) and not -90 <= p[4] <= 90 or _fin(p[5]) and not -180 <= p[5] <= 180:
            return "reposition: impossible latitude/longitude"
    if cmd == C.MAV_CMD_DO_CHANGE_SPEED and not (p[1] in (-1.0, -2.0)
                                                  or _fin(p[1]) and p[1] > 0):
        return "change speed: bad speed"
    if cmd == C.MAV_CMD_SET_MESSAGE_INTERVAL and not _fin(p[0], p[1]):
        return "interval: NaN"
    if cmd == C.MAV_CMD_MISSION_START and _fin(p[0]) and not 0 <= p[0] < mission_len:
        return "mission start: no such item"
    if cmd in (31999, 0, 65535):
        return "unknown command"
    return None


def _command_case(kind: str, cmd: int, params: list[float], target: tuple[int, int],
                  sender: str) -> None:
    r = rig(kind)
    conn = r.companion if sender == "companion" else r.gcs
    inbox = r.companion_inbox if sender == "companion" else r.inbox
    n0 = len(inbox)
    armed0 = r.tel.armed
    mission_len = len(r.server.state.mission)
    conn.send(M.MAVLink_command_long_message(*target, cmd, 0, *params))
    TALLY.inputs["plant"] += 1
    if kind == "air":
        conn.send(r.hold_setpoint())
    stepped(r, "plant", 2)
    got = inbox[n0:]
    acks = [m for m in of(got, "COMMAND_ACK") if m.command == cmd]
    ours = target[0] in (0, 1) and target[1] in (0, 1, 190)
    if not ours:
        assert acks == []
        return
    assert len(acks) == 1, f"{len(acks)} ACKs for {cmd} {params}"
    ack = acks[0]
    assert (ack.target_system, ack.target_component) == (GCS if sender == "gcs" else COMPANION)
    assert ack.result in (0, 1, 2, 3, 4, 5, 6)
    why = command_problem(cmd, params, mission_len)
    TALLY.outcomes[f"plant: command result {ack.result}"] += 1
    if why is not None:
        if ack.result == M.MAV_RESULT_ACCEPTED:
            TALLY.invalid_executed["plant"] += 1
        assert ack.result != M.MAV_RESULT_ACCEPTED, f"{why}: {cmd} {params}"
        if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM:
            assert r.tel.armed == armed0
        said = [m.text for m in of(got, "STATUSTEXT")] + r.logs[-5:]
        assert said, f"no reason given for {cmd} {params}"
    if kind == "air":
        for _ in range(5):
            conn.send(r.hold_setpoint())
            stepped(r, "plant", 2)


def _params():
    return st.lists(st.one_of(f32(), st.sampled_from([0.0, 1.0, 6.0, 21196.0, 47.39, 8.54])),
                    min_size=7, max_size=7)


@FAST
@given(st.sampled_from(COMMANDS), _params(),
       st.sampled_from([(1, 1), (1, 1), (0, 0), (1, 0), (7, 1), (1, 42)]),
       st.sampled_from(["gcs", "companion"]), st.sampled_from(["ground", "air"]))
def test_commands_with_nan_and_huge_params(cmd, params, target, sender, kind):
    _command_case(kind, cmd, params, target, sender)


@pytest.mark.slow
@SLOW
@given(st.sampled_from(COMMANDS), _params(),
       st.sampled_from([(1, 1), (1, 1), (0, 0), (1, 0), (7, 1), (1, 42)]),
       st.sampled_from(["gcs", "companion"]), st.sampled_from(["ground", "air"]))
def test_commands_long_campaign(cmd, params, target, sender, kind):
    _command_case(kind, cmd, params, target, sender)


def test_hand_written_command_refusals():
    r = fresh()
    r.run(1.0)
    cases = [
        (C.MAV_CMD_COMPONENT_ARM_DISARM, [NAN, 0, 0, 0, 0, 0, 0], M.MAV_RESULT_DENIED),
        (C.MAV_CMD_COMPONENT_ARM_DISARM, [2.0, 0, 0, 0, 0, 0, 0], M.MAV_RESULT_DENIED),
        (C.MAV_CMD_DO_SET_MODE, [NAN, 6, 0, 0, 0, 0, 0], M.MAV_RESULT_DENIED),
        (C.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, 0, 0, 0, math.inf], M.MAV_RESULT_DENIED),
        (C.MAV_CMD_DO_CHANGE_SPEED, [1, NAN, 0, 0, 0, 0, 0], M.MAV_RESULT_DENIED),
        (C.MAV_CMD_DO_CHANGE_SPEED, [1, -5, 0, 0, 0, 0, 0], M.MAV_RESULT_DENIED),
        (C.MAV_CMD_SET_MESSAGE_INTERVAL, [30, 1.0, 0, 0, 0, 0, 0], M.MAV_RESULT_DENIED),
        (C.MAV_CMD_MISSION_START, [5, 0, 0, 0, 0, 0, 0], M.MAV_RESULT_DENIED),
        (31999, [0] * 7, M.MAV_RESULT_UNSUPPORTED),
    ]
    for cmd, p, result in cases:
        n0 = len(r.inbox)
        got = r.command(cmd, *p)
        acks = of(got, "COMMAND_ACK")
        assert [a.result for a in acks] == [result], (cmd, p, acks)
        if result != M.MAV_RESULT_UNSUPPORTED:
            assert of(r.inbox[n0:], "STATUSTEXT"), (cmd, p)
        else:
            assert "command 31999 unsupported" in "\n".join(r.logs)
    assert not r.tel.armed


def test_reposition_to_an_impossible_latitude_is_denied():
    r = rig("air")
    for lat, lon in ((91.0, 8.5), (47.4, 181.0), (-1e30, 8.5)):
        n0 = len(r.companion_inbox)
        suppressed0 = r.server.texts.suppressed
        got = r.command(C.MAV_CMD_DO_REPOSITION, -1, 0, 0, NAN, lat, lon, 500.0,
                        conn=r.companion)
        del got
        acks = of(r.companion_inbox[n0:], "COMMAND_ACK")
        assert [a.result for a in acks] == [M.MAV_RESULT_DENIED], (lat, lon)
        # the reason is told, or counted by the STATUSTEXT rate limit (the shared rig may
        # have had this family of texts from the fuzz inputs before)
        assert any("latitude" in m.text or "longitude" in m.text
                   for m in of(r.companion_inbox[n0:], "STATUSTEXT")) or (
            r.server.texts.suppressed > suppressed0)


# ------------------------------------------------------------------------------------------
# Parameters
# ------------------------------------------------------------------------------------------


def _param_case(index: int, value: float, type_ok: bool) -> None:
    r = rig("ground")
    table = r.server.params.table
    e = table.entries[index % len(table)]
    old = table.value(e.index)
    mav_type = e.mav_type if type_ok else (9 if e.mav_type == 6 else 6)
    n0 = len(r.inbox)
    suppressed0 = r.server.texts.suppressed
    if e.spec.is_int and type_ok:
        # an INT32 parameter carries its int bits; send what the float would truncate to
        v = int(value) if math.isfinite(value) and abs(value) < 2**31 else 2**31 - 1
        msg = param_set_message(1, 1, e.name, v, mav_type)
    else:
        msg = param_set_message(1, 1, e.name, value, 9) if mav_type == 9 else \
            param_set_message(1, 1, e.name, 7, 6)
        # a REAL32 value is snapped to the shortest decimal of its float32, as the plant does
        # (0.03f = 0.0299999993 is 0.03: at BAT_EMERGEN_THR's minimum, so valid)
        v = shortest_float32(value) if mav_type == 9 else 7
    r.gcs.send(msg)
    TALLY.inputs["plant"] += 1
    stepped(r, "plant", 1)
    new = r.server.params.table.value(e.index)
    valid = type_ok and math.isfinite(v) and e.spec.min <= v <= e.spec.max
    got = r.inbox[n0:]
    TALLY.outcomes[f"plant: PARAM_SET {'valid' if valid else 'refused'}"] += 1
    if not valid:
        if new != old:
            TALLY.invalid_executed["plant"] += 1
        assert new == old, (e.name, v, old, new)
        assert of(got, "PARAM_ERROR"), (e.name, v)
        assert of(got, "STATUSTEXT") or r.server.texts.suppressed > suppressed0  # rate limit
        assert [m.param_value for m in of(got, "PARAM_VALUE")]  # the unchanged value again
    else:
        # put it back: a valid random value may disable the vehicle for the next cases
        r.gcs.send(param_set_message(1, 1, e.name, old, e.mav_type))
        stepped(r, "plant", 1)


@FAST
@given(st.integers(0, 10_000), st.one_of(f32(), st.floats(-1e6, 1e6, width=32)),
       st.booleans())
def test_param_set_nan_out_of_range_and_wrong_type(index, value, type_ok):
    _param_case(index, value, type_ok)


@pytest.mark.slow
@SLOW
@given(st.integers(0, 10_000), st.one_of(f32(), st.floats(-1e6, 1e6, width=32)),
       st.booleans())
def test_param_set_long_campaign(index, value, type_ok):
    _param_case(index, value, type_ok)


def test_param_set_to_the_float32_of_a_bound_is_valid():
    """Found by the long campaign: BAT_EMERGEN_THR (minimum 0.03) set to 0.03f, which is
    0.0299999993 as a double. The plant snaps a REAL32 to the shortest decimal of its float32
    (0.03) and accepts it; the case's oracle must judge it the same way (it once called it
    invalid, and the value it then left set made the campaign's replay inconsistent)."""
    r = rig("ground")
    table = r.server.params.table
    index = next(i for i, e in enumerate(table.entries) if e.name == "BAT_EMERGEN_THR")
    e = table.entries[index]
    value = float(np.float32(e.spec.min))
    assert value < e.spec.min  # the double below the bound: the case this is about
    before = table.value(e.index)
    _param_case(index, value, True)  # judged valid: set, then put back
    assert r.server.params.table.value(e.index) == before
    r.gcs.send(param_set_message(1, 1, e.name, value, 9))
    stepped(r, "plant", 1)
    assert r.server.params.table.value(e.index) == e.spec.min  # taken, as 0.03
    r.gcs.send(param_set_message(1, 1, e.name, before, e.mav_type))
    stepped(r, "plant", 1)
    assert r.server.params.table.value(e.index) == before


def test_param_set_unknown_name_and_for_another_component():
    r = fresh()
    r.gcs.send(param_set_message(1, 1, "NO_SUCH_PARAM", 1.0, 9))
    got = r.step(1)
    assert [m.error for m in of(got, "PARAM_ERROR")] == [M.MAV_PARAM_ERROR_DOES_NOT_EXIST]
    r.gcs.send(param_set_message(1, 99, "MPC_THR_HOVER", NAN, 9))
    assert of(r.step(1), "PARAM_ERROR") == []  # not addressed to the autopilot: silence


# ------------------------------------------------------------------------------------------
# Missions
# ------------------------------------------------------------------------------------------


def _upload(r: PlantRig, items: list, mission_type: int = 0) -> list:
    """Upload ``items`` (MISSION_ITEM_INT messages) as a client would; return the ACKs."""
    n0 = len(r.inbox)
    r.gcs.send(M.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    TALLY.inputs["plant"] += 1
    for _ in range(len(items) + 2):
        got = r.step(1)
        for req in of(got, "MISSION_REQUEST_INT"):
            if 0 <= req.seq < len(items):
                r.gcs.send(items[req.seq])
                TALLY.inputs["plant"] += 1
        if of(r.inbox[n0:], "MISSION_ACK"):
            break
    return of(r.inbox[n0:], "MISSION_ACK")


@st.composite
def mission_items(draw, n: int):
    cmds = st.sampled_from([16, 16, 17, 19, 20, 21, 22, 178, 5000, 5001, 5003, 5004, 1, 300,
                            65535])
    out = []
    for seq in range(n):
        out.append(M.MAVLink_mission_item_int_message(
            1, 1, seq, draw(st.sampled_from([3, 3, 0, 6, 5, 1, 255])), draw(cmds), 0, 1,
            *[draw(f32()) for _ in range(4)],
            draw(st.one_of(st.integers(-2**31, 2**31 - 1), st.just(473977420))),
            draw(st.one_of(st.integers(-2**31, 2**31 - 1), st.just(85455940))),
            draw(f32()), 0))
    return out


def _mission_case(items) -> None:
    r = rig("ground")
    before = r.server.missions.mission(0)
    acks = _upload(r, items)
    assert len(acks) == 1, acks
    result = acks[0].type
    TALLY.outcomes[f"plant: mission ack {result}"] += 1
    if result != M.MAV_MISSION_ACCEPTED:
        assert r.server.missions.mission(0) == before
        assert r.logs and "STATUSTEXT" in r.logs[-1]


@FAST
@given(st.integers(1, 4).flatmap(mission_items))
def test_impossible_mission_items_are_refused(items):
    _mission_case(items)


@pytest.mark.slow
@settings(SLOW, max_examples=600)
@given(st.integers(1, 6).flatmap(mission_items))
def test_mission_items_long_campaign(items):
    _mission_case(items)


def test_huge_mission_counts_get_no_space():
    r = fresh()
    for count, mtype in ((65535, 0), (1001, 0), (40000, 1), (65535, 2)):
        n0 = len(r.inbox)
        r.gcs.send(M.MAVLink_mission_count_message(1, 1, count, mtype))
        r.step(2)
        acks = of(r.inbox[n0:], "MISSION_ACK")
        assert [a.type for a in acks] == [M.MAV_MISSION_NO_SPACE], (count, mtype, acks)
        assert of(r.inbox[n0:], "STATUSTEXT")
        assert not of(r.inbox[n0:], "MISSION_REQUEST_INT")
    r.gcs.send(M.MAVLink_mission_count_message(1, 1, 5, 7))  # no such mission type
    acks = of(r.step(2), "MISSION_ACK")
    assert acks and acks[0].type != M.MAV_MISSION_ACCEPTED


def test_impossible_items_hand_written():
    r = fresh()
    wp = 16  # NAV_WAYPOINT
    home = (473977420, 85455940)
    bad = [
        (M.MAVLink_mission_item_int_message(1, 1, 0, 6, wp, 0, 1, 0, 0, 0, NAN, 950000000,
                                            home[1], 10, 0), M.MAV_MISSION_INVALID_PARAM5_X),
        (M.MAVLink_mission_item_int_message(1, 1, 0, 6, wp, 0, 1, 0, 0, 0, NAN, home[0],
                                            1900000000, 10, 0), M.MAV_MISSION_INVALID_PARAM6_Y),
        (M.MAVLink_mission_item_int_message(1, 1, 0, 6, wp, 0, 1, 0, 0, 0, NAN, *home,
                                            math.inf, 0), None),
        (M.MAVLink_mission_item_int_message(1, 1, 0, 6, 31000, 0, 1, 0, 0, 0, NAN, *home,
                                            10, 0), M.MAV_MISSION_UNSUPPORTED),
        (M.MAVLink_mission_item_int_message(1, 1, 0, 77, wp, 0, 1, 0, 0, 0, NAN, *home,
                                            10, 0), M.MAV_MISSION_UNSUPPORTED_FRAME),
    ]
    before = r.server.missions.mission(0)  # (the rig is shared: earlier fuzz may have set one)
    for item, code in bad:
        acks = _upload(r, [item])
        assert len(acks) == 1 and acks[0].type != M.MAV_MISSION_ACCEPTED, item
        if code is not None:
            assert acks[0].type == code, (item, acks[0].type)
    assert r.server.missions.mission(0) == before


# ------------------------------------------------------------------------------------------
# Floods
# ------------------------------------------------------------------------------------------


# a flooded step's calls over a quiet step's: 4.21 (3751 / 891), the same in every run
RATIO_BOUND = 5.0


def test_flood_of_10000_messages_in_one_second_in_flight():
    """10 000 frames in 1 s of simulation (40 per 4 ms step, mixed: garbage, commands,
    parameter and mission requests, invalid setpoints) on both links while hovering in
    OFFBOARD: every command is answered, the vehicle holds its position, and a flooded
    step does a bounded multiple of a quiet one's work (quiet steps just before and after;
    the plant's step and the two clients' decoding of the answers included).

    The work is counted, not timed: the Python and C function calls of the step
    (``sys.setprofile``), the same on any machine for this seed. A CPU-time bound failed
    whole-suite runs as the machine's load moved it (the ratio 3.8 alone, 10 beside a
    benchmark); a flood handled worse than linearly (a re-parse per frame, an amplified
    answer) shows in the count as it did in the time. The CPU times go to the tally."""
    r = rig("air")
    pos0 = r.proc.sim.state.pos_ned_m.copy()
    rng = np.random.default_rng(6)
    bad_att = M.MAVLink_set_attitude_target_message(0, 1, 1, 0, [0, 0, 0, 0], 0, 0, 0, 1.5)
    bad_pos = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0xDF8, NAN, 0, 0,
                                                              0, 0, 0, 0, 0, 0, 0, 0)
    msgs = [M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
            M.MAVLink_command_long_message(1, 1, C.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0,
                                           0, 0),
            M.MAVLink_command_long_message(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0),
            M.MAVLink_param_request_read_message(1, 1, b"MPC_THR_HOVER", -1),
            M.MAVLink_param_request_list_message(1, 1),
            M.MAVLink_mission_request_list_message(1, 1, 0),
            M.MAVLink_mission_count_message(1, 1, 65535, 0), bad_att, bad_pos]
    calls = [0]

    def count(_frame: object, event: str, _arg: object) -> None:
        if event in ("call", "c_call"):
            calls[0] += 1

    def counted_step() -> tuple[int, float, list]:
        """One plant step: the calls it made, its CPU time (this thread's) and what came."""
        calls[0] = 0
        t = time.thread_time()
        sys.setprofile(count)
        try:
            got = stepped(r, "plant", 1)
        finally:
            sys.setprofile(None)
        return calls[0], time.thread_time() - t, got

    def quiet(n: int) -> list[int]:
        out = []
        for _ in range(n):
            r.companion.send(r.hold_setpoint())
            out.append(counted_step()[0])
        return out

    quiet_calls = quiet(100)
    flood_calls, costs = [], []
    sent = commands = 0
    acks = 0
    for _ in range(250):
        for _ in range(20):
            m = msgs[int(rng.integers(len(msgs)))]
            commands += m.get_type() == "COMMAND_LONG"
            r.gcs.send(m)
            r.gcs.transport.send(rng.bytes(int(rng.integers(1, 60))))
            sent += 2
        r.companion.send(r.hold_setpoint())
        n_calls, cost, got = counted_step()
        flood_calls.append(n_calls)
        costs.append(cost)
        acks += len(of(got, "COMMAND_ACK"))
    TALLY.inputs["plant"] += sent
    assert sent == 10_000
    assert acks == commands
    tel = r.tel
    assert tel.armed and tel.custom_mode == 6 << 16
    assert np.linalg.norm(r.proc.sim.state.pos_ned_m - pos0) < 0.3
    quiet_calls += quiet(100)
    ratio = float(np.mean(flood_calls) / np.mean(quiet_calls))
    mean_ms, p99_ms = 1e3 * np.mean(costs), 1e3 * np.percentile(costs, 99)
    TALLY.outcomes[f"plant: flood step {np.mean(flood_calls):.0f} calls, quiet "
                   f"{np.mean(quiet_calls):.0f} (ratio {ratio:.1f}); flood step CPU (profiled) "
                   f"mean {mean_ms:.2f} ms p99 {p99_ms:.2f} ms"] += 1
    assert ratio < RATIO_BOUND, (np.mean(flood_calls), np.mean(quiet_calls))


def test_all_message_types_once_each():
    """Every message of the dialect, with drawn fields, once, to the plant (smoke)."""
    r = rig("ground")

    @settings(FAST, max_examples=400)
    @given(messages(targets=PLANT))
    def one(msg):
        r.gcs.transport.send(bytes(msg.pack(M.MAVLink(None, 255, 190))))
        TALLY.inputs["plant"] += 1
        stepped(r, "plant", 1)

    one()


def _zero_speed_limit_in_flight() -> PlantRig:
    r = fresh()
    r.fly_offboard()
    r.gcs.send(param_set_message(1, 1, "MPC_XY_VEL_MAX", 0.0, 9))  # in its range [0, 20]
    sp = r.hold_setpoint()
    sp.x += 1.0  # a horizontal position error: the velocity limit is used
    for _ in range(50):
        r.companion.send(sp)
        stepped(r, "plant", 5)
    return r


def test_zero_horizontal_speed_limit_does_not_crash_the_plant():
    """Found by the campaign: MPC_XY_VEL_MAX = 0 (allowed by its declared range) made the
    position loop divide by zero (companion/control/pid.py _position) and the exception left
    Autopilot.step, killing the plant. The core now catches it (STATUSTEXT, idle) and the
    loop goes on; and the division itself is guarded in pid.py (next test)."""
    r = _zero_speed_limit_in_flight()
    assert r.server.params.table.value("MPC_XY_VEL_MAX") == 0.0
    TALLY.inputs["plant"] += 251


def test_zero_horizontal_speed_limit_keeps_hovering():
    r = _zero_speed_limit_in_flight()
    assert not [x for x in r.logs if "control error" in x], r.logs[-3:]
    assert r.tel.armed and abs(r.proc.sim.state.pos_ned_m[2] + 3.0) < 0.5
