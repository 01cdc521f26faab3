"""Shared by the receive-path fuzz tests (test_fuzz_*.py) and tools/fuzz_campaign.py.

Inputs are pymavlink-packed frames (never hand-packed): hypothesis strategies draw a message
class and field values (NaN, ±Inf, extremes, random), pymavlink packs it, and a mutation may
then corrupt the packed bytes (truncate, flip bytes, bad CRC, unknown id, garbage around it).
:class:`PlantRig` is a PlantProcess on memory links whose actuator command and vehicle state
are checked after every control step; :class:`Tally` counts inputs and outcomes per path.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from mavlink_bridge.connection import MavConnection, encode
from mavlink_bridge.transport import MemoryTransport
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav.process import PX4_HOME, LinkSpec, PlantProcess

NAN, INF = float("nan"), float("inf")
PLANT = (1, 1)
GCS = (255, 190)
COMPANION = (1, 191)

SPECIAL_F32 = (NAN, INF, -INF, 0.0, -0.0, 1.0, -1.0, 0.5, 1.0000001, -1e-38, 1e-45,
               3.4028234e38, -3.4028234e38, 1e9, -1e9, 2.0, 21196.0, 65535.0, 1e30)
_INT_RANGES = {
    "uint8_t": (0, 0xFF), "int8_t": (-0x80, 0x7F), "uint16_t": (0, 0xFFFF),
    "int16_t": (-0x8000, 0x7FFF), "uint32_t": (0, 0xFFFFFFFF),
    "int32_t": (-0x80000000, 0x7FFFFFFF), "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}
#: the messages the plant, the companion and the router act on, drawn more often
INTERESTING = (
    M.MAVLink_set_attitude_target_message, M.MAVLink_set_position_target_local_ned_message,
    M.MAVLink_set_actuator_control_target_message, M.MAVLink_command_long_message,
    M.MAVLink_command_int_message, M.MAVLink_param_set_message,
    M.MAVLink_param_request_read_message, M.MAVLink_param_request_list_message,
    M.MAVLink_mission_count_message, M.MAVLink_mission_item_int_message,
    M.MAVLink_mission_item_message, M.MAVLink_mission_request_int_message,
    M.MAVLink_mission_request_list_message, M.MAVLink_mission_ack_message,
    M.MAVLink_mission_clear_all_message, M.MAVLink_mission_set_current_message,
    M.MAVLink_heartbeat_message, M.MAVLink_ping_message, M.MAVLink_timesync_message,
    M.MAVLink_attitude_message, M.MAVLink_local_position_ned_message,
    M.MAVLink_highres_imu_message, M.MAVLink_param_value_message,
    M.MAVLink_command_ack_message, M.MAVLink_statustext_message,
)
ALL_CLASSES = tuple(sorted(M.mavlink_map.values(), key=lambda c: c.id))


def f32() -> st.SearchStrategy[float]:
    return st.one_of(st.sampled_from(SPECIAL_F32), st.floats(width=32))


def _field(ftype: str, length: int, name: str, targets: tuple[int, int] | None
           ) -> st.SearchStrategy[Any]:
    if targets is not None and name == "target_system":
        return st.one_of(st.just(targets[0]), st.just(0), st.integers(0, 255))
    if targets is not None and name == "target_component":
        return st.one_of(st.just(targets[1]), st.just(0), st.integers(0, 255))
    if ftype == "char":
        return st.binary(max_size=length)
    if ftype == "float":
        base = f32()
    elif ftype == "double":
        base = st.one_of(st.sampled_from(SPECIAL_F32), st.floats())
    else:
        lo, hi = _INT_RANGES[ftype]
        base = st.one_of(st.sampled_from([lo, hi, 0, 1]), st.integers(lo, hi))
    if length:
        return st.lists(base, min_size=length, max_size=length)
    return base


@st.composite
def messages(draw: st.DrawFn, classes: tuple[type, ...] | None = None,
             targets: tuple[int, int] | None = PLANT) -> Any:
    """A message object with drawn fields; ``targets`` is favoured for target fields."""
    cls = draw(st.sampled_from(classes)) if classes else draw(st.one_of(
        st.sampled_from(INTERESTING), st.sampled_from(ALL_CLASSES)))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # wire order
    vals = [draw(_field(t, lengths[name], name, targets))
            for name, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
    return cls(*vals)


MUTATIONS = ("none", "none", "none", "mavlink1", "truncate", "flip", "crc", "unknown_id",
             "garbage_before", "garbage_after", "two_frames", "bad_flags", "length")


def pack(msg: Any, sysid: int, compid: int, seq: int = 0, v1: bool = False) -> bytes:
    """pymavlink's bytes of ``msg`` (MAVLink 1 only for ids < 256)."""
    return encode(msg, system_id=sysid, component_id=compid, seq=seq,
                  force_mavlink1=v1 and type(msg).id < 256)  # (some messages have an "id" field)


@st.composite
def frames(draw: st.DrawFn, classes: tuple[type, ...] | None = None,
           sources: tuple[tuple[int, int], ...] = (GCS, COMPANION),
           targets: tuple[int, int] | None = PLANT) -> tuple[str, bytes]:
    """(mutation, datagram): a packed frame, maybe corrupted (see MUTATIONS)."""
    msg = draw(messages(classes, targets))
    sysid, compid = draw(st.one_of(st.sampled_from(sources), st.tuples(
        st.integers(0, 255), st.integers(0, 255))))
    seq = draw(st.integers(0, 255))
    kind = draw(st.sampled_from(MUTATIONS))
    raw = bytearray(pack(msg, sysid, compid, seq, kind == "mavlink1"))
    if kind == "truncate":
        raw = raw[:draw(st.integers(0, len(raw) - 1))]
    elif kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            k = draw(st.integers(0, len(raw) - 1))
            raw[k] ^= draw(st.integers(1, 255))
    elif kind == "crc":
        raw[-1] ^= 0x5A
    elif kind == "unknown_id" and raw[0] == 0xFD:
        unused = draw(st.integers(0, 0xFFFFFF).filter(lambda i: i not in M.mavlink_map))
        raw[7:10] = unused.to_bytes(3, "little")
    elif kind == "garbage_before":
        raw = bytearray(draw(st.binary(max_size=64))) + raw
    elif kind == "garbage_after":
        raw += draw(st.binary(max_size=64))
    elif kind == "two_frames":
        other = draw(messages(classes, targets))
        raw += pack(other, sysid, compid, (seq + 1) & 0xFF)
    elif kind == "bad_flags" and raw[0] == 0xFD:
        raw[2] |= draw(st.integers(2, 255))
    elif kind == "length":
        raw[1] = draw(st.integers(0, 255))
    return kind, bytes(raw)


def random_bytes() -> st.SearchStrategy[bytes]:
    """Noise, biased towards MAVLink magic bytes so the parser sees false starts."""
    return st.one_of(st.binary(max_size=600), st.lists(
        st.sampled_from([0xFD, 0xFE, 0x00, 0xFF, 0x01, 0x09]), max_size=300).map(bytes))


@dataclass
class Tally:
    """Per receive path: inputs tried, crashes, invalid commands executed, and outcomes."""

    inputs: Counter[str] = field(default_factory=Counter)
    crashes: Counter[str] = field(default_factory=Counter)
    invalid_executed: Counter[str] = field(default_factory=Counter)
    outcomes: Counter[str] = field(default_factory=Counter)  # "path: what happened"


TALLY = Tally()  # filled by every fuzz test of the session (printed by tools/fuzz_campaign.py)


# -------------------------------------------------------------------------------------------
# The plant in process
# -------------------------------------------------------------------------------------------


def _finite_array(a: Any) -> bool:
    return bool(np.all(np.isfinite(np.asarray(a, dtype=float))))


class Inbox(list):
    """Received messages; ``len`` counts all ever received and slices by those counts keep
    working while old messages are dropped (long campaigns would otherwise hold millions)."""

    def __init__(self, keep: int = 2000) -> None:
        super().__init__()
        self.dropped = 0
        self.keep = keep

    def __len__(self) -> int:
        return self.dropped + super().__len__()

    def extend(self, items: Any) -> None:
        super().extend(items)
        n = super().__len__()
        if n > 2 * self.keep:
            super().__delitem__(slice(0, n - self.keep))
            self.dropped += n - self.keep

    def __getitem__(self, k: Any) -> Any:
        if isinstance(k, slice):
            start = 0 if k.start is None else k.start - self.dropped
            assert start >= 0 and k.stop is None and k.step is None, "slice out of the window"
            return list.__getitem__(self, slice(start, None))
        return list.__getitem__(self, k)  # negative indices: the newest


@dataclass
class ActuatorCheck:
    """Counts the actuator commands checked by :func:`install_actuator_check`."""

    w_min: float
    w_max: float
    commands: int = 0


def install_actuator_check(proc: PlantProcess) -> ActuatorCheck:
    """Wrap ``proc.sim.advance``: every actuator command the plant's autopilot hands to the
    simulation must be finite with each rotor off (0) or within [ω_min, ω_max], and the
    vehicle state after it finite; else AssertionError (raised out of control_step)."""
    ap = proc.server.autopilot
    chk = ActuatorCheck(float(ap._wmin), float(ap._wmax))
    sim = proc.sim
    advance = sim.advance

    def checked_advance(cmd: Any, n: int) -> Any:
        w = np.asarray(cmd.rotor_omega_rad_s, dtype=float)
        wr = cmd.wrench
        assert w.shape == (8,) and _finite_array(w), f"rotor command {w}"
        on = (w >= chk.w_min - 1e-9) & (w <= chk.w_max + 1e-9)
        assert np.all(on | (w == 0.0)), \
            f"rotor command {w} neither off nor in [{chk.w_min}, {chk.w_max}]"
        assert math.isfinite(wr.thrust_n) and _finite_array(wr.torque_frd_nm), f"{wr}"
        chk.commands += 1
        out = advance(cmd, n)
        st = sim.state
        for name in ("pos_ned_m", "vel_ned_m_s", "q_wxyz", "omega_frd_rad_s",
                     "rotor_omega_rad_s"):
            assert _finite_array(getattr(st, name)), f"vehicle {name} = {getattr(st, name)}"
        return out

    sim.advance = checked_advance  # type: ignore[method-assign]
    return chk


class PlantRig:
    """A PlantProcess with a GCS link and a companion (onboard) link, both in memory, with a
    client connection on the far end of each. Every actuator command handed to the
    simulation is checked (finite, rotor speeds within the airframe's [ω_min, ω_max]) and so
    is the vehicle state after every step: a violation raises AssertionError at once.
    Rotors are either off (0, disarmed) or within [ω_min, ω_max]."""

    def __init__(self) -> None:
        self.logs: list[str] = []
        self.proc: PlantProcess | None = None
        a, b = MemoryTransport.pair(clock=self._now, names=("plant-gcs", "gcs"))
        c, d = MemoryTransport.pair(clock=self._now, names=("plant-onboard", "companion"))
        self.proc = PlantProcess(
            "sitl", [LinkSpec("gcs", "memory", "normal", True),
                     LinkSpec("onboard", "memory", "onboard")],
            home=GeoPoint(*PX4_HOME), transports={"gcs": a, "onboard": c},
            log=self.logs.append)
        self.gcs = MavConnection(b, system_id=GCS[0], component_id=GCS[1], clock=self._now)
        self.companion = MavConnection(d, system_id=COMPANION[0], component_id=COMPANION[1],
                                       clock=self._now)
        self.checks = install_actuator_check(self.proc)
        self.inbox = Inbox()  # what the GCS client received
        self.companion_inbox = Inbox()  # what the companion client received

    def _now(self) -> float:
        return self.proc.time_s if self.proc is not None else 0.0

    @property
    def server(self) -> Any:
        return self.proc.server

    @property
    def tel(self) -> Any:
        return self.server.autopilot.telemetry(self.server.state)

    def link(self, name: str) -> Any:
        return next(lk for lk in self.server.links if lk.name == name)

    def step(self, n: int = 1) -> list[Any]:
        """n control steps; returns what the GCS client received (the companion's is kept in
        ``companion_inbox``)."""
        got: list[Any] = []
        for _ in range(n):
            self.proc.control_step()
            got.extend(r.msg for r in self.gcs.poll(0.0))
            self.companion_inbox.extend(r.msg for r in self.companion.poll(0.0))
        self.inbox.extend(got)
        return got

    def run(self, seconds: float) -> list[Any]:
        return self.step(round(seconds / self.proc.scenario.control_dt_s))

    def command(self, cmd: int, *params: float, conn: MavConnection | None = None,
                steps: int = 2) -> list[Any]:
        p = list(params) + [NAN] * (7 - len(params))
        (conn or self.gcs).send(M.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        return self.step(steps)

    def hold_setpoint(self) -> Any:
        """A valid position setpoint: hold the current estimate's position."""
        p = self.tel.pos_ned_m
        return M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b0000_1111_1111_1000, p[0], p[1], p[2],
            0, 0, 0, 0, 0, 0, 0, 0)

    def fly_offboard(self, altitude_m: float = 3.0) -> None:
        """Arm, climb under offboard position control and hover ``altitude_m`` up."""
        self.run(1.0)
        sp = M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b0000_1111_1111_1000, 0, 0, -altitude_m,
            0, 0, 0, 0, 0, 0, 0, 0)
        for _ in range(30):
            self.companion.send(sp)
            self.step(5)
        acks = [m for m in self.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, conn=self.companion)
                if m.get_type() == "COMMAND_ACK"]
        del acks
        self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, conn=self.companion)
        for _ in range(120):
            self.companion.send(sp)
            self.step(5)
        tel = self.tel
        assert tel.armed and tel.custom_mode == 6 << 16, (tel.custom_mode, self.logs[-5:])
        assert abs(self.proc.sim.state.pos_ned_m[2] + altitude_m) < 0.5

    def close(self) -> None:
        self.proc.close()


def of(msgs: list[Any], mtype: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == mtype]


def pack_f32(x: float) -> float:
    """x as a float32 round trip (what the receiver decodes)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]
