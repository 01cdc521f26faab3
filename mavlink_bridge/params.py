"""The MAVLink parameter protocol over parameters declared once with :mod:`companion.params`.

Transport-free (the links live in :mod:`mavlink_bridge.transport` and
:mod:`mavlink_bridge.connection`); shared by the emulated autopilot (sitl_plant, which adds its
own ``AutopilotParams``) and the companion, which serves its controller gains the same way.

* :class:`ParamTable` — an immutable index over a sequence of ParamGroup *instances*: stable
  indices in declaration order, MAVLink types (INT32 for ``is_int``, REAL32 otherwise), and
  ``set`` returning a new table whose ``groups`` are the updated instances.
* :class:`ParamServer` — PARAM_REQUEST_LIST (paced by :meth:`ParamServer.poll`),
  PARAM_REQUEST_READ (by name with index −1, or by index) and PARAM_SET, answered with
  pymavlink ``common`` (MAVLink 2) message objects. Time is injected (``now_s``).
* Byte-wise helpers for both sides: :func:`encode_param_bytes`, :func:`decode_param_bytes`,
  :func:`decode_param_value` (received PARAM_VALUE/PARAM_SET), :func:`param_value_message`,
  :func:`param_set_message` (exact bits on the wire), :func:`param_name` (the param_id text).

Wire details (docs: /work/shared/protocol/px4-emulation.md):

* INT32 values travel *byte-wise* inside the float field (PX4 advertises
  PARAM_ENCODE_BYTEWISE). Unpacking that field to a Python float quiets signalling-NaN bit
  patterns (0x7F800001 arrives as 0x7FC00001, also when packing), so received values are read
  from the raw frame (``get_msgbuf()``) and outgoing INT32 PARAM_VALUEs are a subclass whose
  ``pack`` writes the 4 raw bytes.
* A REAL32 value arrives as the nearest float32; it is snapped to the shortest decimal that
  has the same float32 (0.8f → 0.8) so a set to a bound (MPC_THR_HOVER = 0.8) is accepted and
  the echo carries exactly the client's bits.
* A refused PARAM_SET keeps the old value and echoes it in PARAM_VALUE (that is how PX4 and
  MAVSDK detect failure), adds PARAM_ERROR when the dialect has it and returns a reason the
  caller can send as STATUSTEXT. An unknown name gets PARAM_ERROR only (PX4 stays silent).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from pymavlink.dialects.v20 import common as mavlink2

from companion.params import ConfigError, ParamGroup, ParamSpec, specs

MAV_PARAM_TYPE_INT32: int = mavlink2.MAV_PARAM_TYPE_INT32  # 6
MAV_PARAM_TYPE_REAL32: int = mavlink2.MAV_PARAM_TYPE_REAL32  # 9
#: PARAM_ERROR is a recent MAVLink 2 addition; older pymavlink releases lack it.
HAS_PARAM_ERROR: bool = hasattr(mavlink2, "MAVLink_param_error_message")
INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1

_FLT_MAX = 3.4028234663852886e38
_F32 = struct.Struct("<f")
_I32 = struct.Struct("<i")
_ID_PARAM_REQUEST_READ = mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_READ
_ID_PARAM_REQUEST_LIST = mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_LIST
_ID_PARAM_SET = mavlink2.MAVLINK_MSG_ID_PARAM_SET
_MAVLINK2_MAGIC = 0xFD
_MAVLINK1_MAGIC = 0xFE

G = TypeVar("G", bound=ParamGroup)


# ------------------------------------------------------------------------------------------
# Parameter table
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ParamEntry:
    """One parameter of a :class:`ParamTable`: index, declaration and owning group."""

    index: int
    spec: ParamSpec
    group_index: int

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def mav_type(self) -> int:
        """MAV_PARAM_TYPE on the wire: INT32 (6) for ``is_int``, REAL32 (9) otherwise."""
        return MAV_PARAM_TYPE_INT32 if self.spec.is_int else MAV_PARAM_TYPE_REAL32


class ParamTable:
    """Immutable index over ParamGroup instances; :meth:`set` returns a new table.

    Indices follow declaration order (groups in the given order, fields in class order) and
    never change for a table and the tables derived from it by :meth:`set`.
    """

    __slots__ = ("_groups", "_entries", "_by_name")

    def __init__(self, groups: Sequence[ParamGroup]) -> None:
        groups = tuple(groups)
        entries: list[ParamEntry] = []
        by_name: dict[str, ParamEntry] = {}
        owner: dict[str, str] = {}
        for gi, group in enumerate(groups):
            if isinstance(group, type) or not isinstance(group, ParamGroup):
                raise ConfigError(
                    f"ParamTable: group {gi} must be a ParamGroup instance, got {group!r}")
            gname = type(group).__name__
            for spec in specs(type(group)):
                if spec.name in by_name:
                    raise ConfigError(f"ParamTable: parameter {spec.name} is declared by both "
                                      f"{owner[spec.name]} and {gname}")
                lo, hi = (INT32_MIN, INT32_MAX) if spec.is_int else (-_FLT_MAX, _FLT_MAX)
                if not (lo <= spec.min <= spec.max <= hi):
                    raise ConfigError(f"ParamTable: {gname}.{spec.field} ({spec.name}) bounds "
                                      f"[{spec.min:g}, {spec.max:g}] do not fit the wire type")
                entry = ParamEntry(len(entries), spec, gi)
                entries.append(entry)
                by_name[spec.name] = entry
                owner[spec.name] = gname
        if len(entries) > 0xFFFF:
            raise ConfigError(f"ParamTable: {len(entries)} parameters, at most 65535 allowed")
        self._groups = groups
        self._entries = tuple(entries)
        self._by_name = by_name

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __iter__(self) -> Iterator[ParamEntry]:
        return iter(self._entries)

    @property
    def groups(self) -> tuple[ParamGroup, ...]:
        """The (updated) ParamGroup instances, in construction order."""
        return self._groups

    @property
    def entries(self) -> tuple[ParamEntry, ...]:
        return self._entries

    def entry(self, key: str | int) -> ParamEntry:
        """Entry by MAVLink name or by index; unknown keys raise ConfigError."""
        if isinstance(key, str):
            e = self._by_name.get(key)
            if e is None:
                raise ConfigError(f"unknown parameter {key!r}")
            return e
        if isinstance(key, bool) or not isinstance(key, int) or not 0 <= key < len(self._entries):
            raise ConfigError(f"parameter index {key!r} not in [0, {len(self._entries) - 1}]")
        return self._entries[key]

    def value(self, key: str | int) -> float | int:
        """Current value (int for INT32 parameters) by name or index."""
        e = self.entry(key)
        return getattr(self._groups[e.group_index], e.spec.field)

    def group(self, cls: type[G]) -> G:
        """The instance of group class ``cls`` (e.g. ``table.group(PidGains)``)."""
        for g in self._groups:
            if type(g) is cls:
                return g
        raise ConfigError(f"ParamTable has no group {cls.__name__}")

    def set(self, name: str, value: float | int) -> ParamTable:
        """New table with ``name`` set; unknown name, wrong type or out of range → ConfigError."""
        e = self.entry(name)
        groups = list(self._groups)
        groups[e.group_index] = groups[e.group_index].with_param(name, value)
        new = object.__new__(ParamTable)
        new._groups = tuple(groups)
        new._entries = self._entries
        new._by_name = self._by_name
        return new


# ------------------------------------------------------------------------------------------
# Wire encoding
# ------------------------------------------------------------------------------------------


def encode_param_bytes(value: float | int, mav_type: int) -> bytes:
    """The 4 bytes of the PARAM_VALUE/PARAM_SET float field for ``value`` (byte-wise INT32)."""
    if mav_type == MAV_PARAM_TYPE_INT32:
        return _I32.pack(int(value))
    if mav_type == MAV_PARAM_TYPE_REAL32:
        return _F32.pack(float(value))
    raise ValueError(f"unsupported MAV_PARAM_TYPE {mav_type}")


def decode_param_bytes(raw: bytes, mav_type: int) -> float | int:
    """Inverse of :func:`encode_param_bytes` (INT32 → int, REAL32 → float)."""
    if mav_type == MAV_PARAM_TYPE_INT32:
        return _I32.unpack(raw)[0]
    if mav_type == MAV_PARAM_TYPE_REAL32:
        return _F32.unpack(raw)[0]
    raise ValueError(f"unsupported MAV_PARAM_TYPE {mav_type}")


def param_value_field(msg: Any) -> bytes:
    """Raw 4 bytes of the value field of a PARAM_SET or PARAM_VALUE message.

    Read from the received frame when there is one (MAVLink 2 header 10 bytes, v1 6 bytes;
    the value is the first payload field, truncated trailing zeros are restored), else from
    the bytes a :func:`param_set_message`/PARAM_VALUE built here carries, else from the
    float attribute (exact except for signalling-NaN patterns).
    """
    raw = getattr(msg, "raw_value", None)
    if raw is not None:
        return raw
    buf = msg.get_msgbuf()
    if buf is not None and len(buf) >= 8:
        magic = buf[0]
        if magic == _MAVLINK2_MAGIC and len(buf) >= 12:
            hdr, msgid = 10, buf[7] | (buf[8] << 8) | (buf[9] << 16)
        elif magic == _MAVLINK1_MAGIC:
            hdr, msgid = 6, buf[5]
        else:
            hdr, msgid = 0, -1
        if msgid == msg.id and len(buf) >= hdr + buf[1]:
            return bytes(buf[hdr:hdr + min(buf[1], 4)]).ljust(4, b"\0")
    return _F32.pack(msg.param_value)


def decode_param_value(msg: Any, mav_type: int | None = None) -> float | int:
    """Value of a received PARAM_SET/PARAM_VALUE, byte-wise for INT32 (type from the message)."""
    return decode_param_bytes(param_value_field(msg),
                              msg.param_type if mav_type is None else mav_type)


def _pack_payload(msg: Any, mav: Any, payload: bytes, force_mavlink1: bool) -> bytes:
    base = mavlink2.MAVLink_message
    if hasattr(base, "_pack"):  # pymavlink ≥ 2.4.4x
        return msg._pack(mav, msg.crc_extra, payload, force_mavlink1=force_mavlink1)
    return base.pack(msg, mav, msg.crc_extra, payload, force_mavlink1=force_mavlink1)


class _RawParamValue(mavlink2.MAVLink_param_value_message):
    """PARAM_VALUE whose value field is packed from 4 raw bytes (no float round-trip)."""

    _raw_struct = struct.Struct("<4sHH16sB")  # = PARAM_VALUE's "<fHH16sB" with raw value

    def __init__(self, param_id: bytes, raw: bytes, param_type: int, param_count: int,
                 param_index: int) -> None:
        super().__init__(param_id, _F32.unpack(raw)[0], param_type, param_count, param_index)
        self.raw_value = raw

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self._raw_struct.pack(self.raw_value, self.param_count, self.param_index,
                                        self._param_id_raw, self.param_type)
        return _pack_payload(self, mav, payload, force_mavlink1)


class _RawParamSet(mavlink2.MAVLink_param_set_message):
    """PARAM_SET whose value field is packed from 4 raw bytes (for clients and tests)."""

    _raw_struct = struct.Struct("<4sBB16sB")  # = PARAM_SET's "<fBB16sB" with raw value

    def __init__(self, target_system: int, target_component: int, param_id: bytes, raw: bytes,
                 param_type: int) -> None:
        super().__init__(target_system, target_component, param_id, _F32.unpack(raw)[0],
                         param_type)
        self.raw_value = raw

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self._raw_struct.pack(self.raw_value, self.target_system,
                                        self.target_component, self._param_id_raw,
                                        self.param_type)
        return _pack_payload(self, mav, payload, force_mavlink1)


def param_value_message(name: str, value: float | int, mav_type: int, param_count: int,
                        param_index: int) -> Any:
    """PARAM_VALUE for ``value`` (INT32 byte-wise with exact bits)."""
    return _RawParamValue(name.encode("ascii"), encode_param_bytes(value, mav_type), mav_type,
                          param_count, param_index)


def param_set_message(target_system: int, target_component: int, name: str,
                      value: float | int, mav_type: int) -> Any:
    """PARAM_SET for ``value`` (INT32 byte-wise with exact bits) — the client side."""
    return _RawParamSet(target_system, target_component, name.encode("ascii"),
                        encode_param_bytes(value, mav_type), mav_type)


def param_name(param_id: Any) -> str:
    """The text of a PARAM_* ``param_id`` field (bytes or str, NUL-padded or not)."""
    if isinstance(param_id, bytes | bytearray):
        param_id = bytes(param_id).decode("ascii", errors="replace")
    return str(param_id).split("\0", 1)[0]


def shortest_float32(v: float) -> float:
    """Shortest decimal with the same float32 as ``v`` (0.800000011920929 → 0.8)."""
    bits = _F32.pack(v)
    for digits in range(1, 10):
        c = float(f"{v:.{digits}g}")
        try:
            if _F32.pack(c) == bits:
                return c
        except OverflowError:
            continue
    return v


# ------------------------------------------------------------------------------------------
# Server
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ParamResult:
    """What one received message produced.

    ``messages``: to send (PARAM_VALUE broadcast, PARAM_ERROR addressed to the requester);
    ``changed``: names whose value changed; ``error``: human-readable reason of a refusal
    (for STATUSTEXT), None when all went well.
    """

    messages: tuple[Any, ...] = ()
    changed: tuple[str, ...] = ()
    error: str | None = None


_NOTHING = ParamResult()


class ParamServer:
    """MAVLink parameter microservice (PX4 flavour) over a :class:`ParamTable`.

    State: the current table and the progress of a PARAM_REQUEST_LIST stream. The list is
    paced by a token bucket: up to ``list_burst`` messages at once, refilled at
    ``list_rate_hz`` (``math.inf`` sends the whole list at once). Throughput is therefore
    min(list_rate_hz, list_burst × poll rate): call :meth:`poll` at ≥ 20 Hz.
    ``on_change(table, name)`` is called after a successful change.
    """

    def __init__(self, table: ParamTable, *, sysid: int = 1, compid: int = 1,
                 list_rate_hz: float = 200.0, list_burst: int = 10,
                 on_change: Callable[[ParamTable, str], None] | None = None) -> None:
        if not (1 <= sysid <= 255 and 1 <= compid <= 255):
            raise ConfigError(f"ParamServer: sysid {sysid} / compid {compid} not in [1, 255]")
        if not list_rate_hz > 0.0:
            raise ConfigError(f"ParamServer: list_rate_hz = {list_rate_hz!r} must be > 0")
        if list_burst < 1:
            raise ConfigError(f"ParamServer: list_burst = {list_burst!r} must be ≥ 1")
        self._table = table
        self.sysid = sysid
        self.compid = compid
        self._rate_hz = float(list_rate_hz)
        self._burst = int(list_burst)
        self._on_change = on_change
        self._list_next: int | None = None  # next index of a running list stream
        self._tokens = 0.0
        self._last_s = 0.0

    @property
    def table(self) -> ParamTable:
        return self._table

    @property
    def listing(self) -> bool:
        """True while a PARAM_REQUEST_LIST stream is being sent."""
        return self._list_next is not None

    def set_table(self, table: ParamTable) -> None:
        """Replace the table (e.g. a new scenario); a running list stream is stopped."""
        self._table = table
        self._list_next = None

    # -- inputs ----------------------------------------------------------------------------

    def handle(self, msg: Any, now_s: float) -> list[Any]:
        """Messages to send in reply to ``msg`` (see :meth:`process` for the reasons)."""
        return list(self.process(msg, now_s).messages)

    def process(self, msg: Any, now_s: float) -> ParamResult:
        """React to one decoded message; messages not for the parameter service are ignored."""
        mid = msg.id
        if mid not in (_ID_PARAM_REQUEST_LIST, _ID_PARAM_REQUEST_READ, _ID_PARAM_SET):
            return _NOTHING
        ts, tc = msg.target_system, msg.target_component
        if (ts != 0 and ts != self.sysid) or (tc != 0 and tc != self.compid):
            return _NOTHING
        if mid == _ID_PARAM_REQUEST_LIST:
            if self._list_next is None:  # a repeated request restarts the list but does not
                self._tokens = float(self._burst)  # refill the bucket: a flood of requests
                self._last_s = now_s  # gets no more than list_rate_hz answers
            self._list_next = 0
            return ParamResult(tuple(self._drain(now_s)))
        if mid == _ID_PARAM_REQUEST_READ:
            return self._read(msg)
        return self._set_from(msg)

    def poll(self, now_s: float) -> list[Any]:
        """Next paced part of a running list stream (empty when none)."""
        if self._list_next is None:
            return []
        return self._drain(now_s)

    # -- outputs usable by the autopilot ------------------------------------------------------

    def value_message(self, key: str | int) -> Any:
        """PARAM_VALUE of one parameter (by name or index), e.g. to announce a local change."""
        e = self._table.entry(key)
        return param_value_message(e.name, self._table.value(e.index), e.mav_type,
                                   len(self._table), e.index)

    def set(self, name: str, value: float | int) -> list[Any]:
        """Change a parameter locally; returns the PARAM_VALUE to broadcast (PX4 does)."""
        old = self._table.value(name)
        self._table = self._table.set(name, value)
        if self._table.value(name) != old and self._on_change is not None:
            self._on_change(self._table, name)
        return [self.value_message(name)]

    # -- internals -----------------------------------------------------------------------------

    def _drain(self, now_s: float) -> list[Any]:
        n_total = len(self._table)
        start = self._list_next
        assert start is not None
        if math.isinf(self._rate_hz):
            n = n_total - start
        else:
            dt = max(0.0, now_s - self._last_s)
            self._tokens = min(float(self._burst), self._tokens + dt * self._rate_hz)
            n = min(int(self._tokens), n_total - start)
            self._tokens -= n
        self._last_s = now_s
        out = [self.value_message(i) for i in range(start, start + n)]
        self._list_next = None if start + n >= n_total else start + n
        return out

    def _error(self, msg: Any, name: str, index: int, code: int) -> tuple[Any, ...]:
        if not HAS_PARAM_ERROR:
            return ()
        return (mavlink2.MAVLink_param_error_message(
            msg.get_srcSystem(), msg.get_srcComponent(), name.encode("ascii", "replace")[:16],
            index, code),)

    def _read(self, msg: Any) -> ParamResult:
        index = msg.param_index
        name = param_name(msg.param_id)
        try:
            e = self._table.entry(index if index >= 0 else name)
        except ConfigError as exc:
            return ParamResult(self._error(msg, name, index,
                                           mavlink2.MAV_PARAM_ERROR_DOES_NOT_EXIST),
                               error=f"PARAM_REQUEST_READ: {exc}")
        return ParamResult((self.value_message(e.index),))

    def _set_from(self, msg: Any) -> ParamResult:
        name = param_name(msg.param_id)
        if name not in self._table:
            return ParamResult(self._error(msg, name, -1, mavlink2.MAV_PARAM_ERROR_DOES_NOT_EXIST),
                               error=f"PARAM_SET: unknown parameter {name!r}")
        e = self._table.entry(name)
        refused = self._error(msg, name, e.index, mavlink2.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
        if msg.param_type != e.mav_type:
            return ParamResult((self.value_message(e.index), *refused),
                               error=f"PARAM_SET {name}: type {msg.param_type} sent, parameter "
                                     f"is {'INT32' if e.spec.is_int else 'REAL32'}")
        value = decode_param_bytes(param_value_field(msg), e.mav_type)
        if not e.spec.is_int and math.isfinite(value):
            value = shortest_float32(value)
        old = self._table.value(e.index)
        try:
            self._table = self._table.set(name, value)
        except ConfigError as exc:
            return ParamResult((self.value_message(e.index), *refused),
                               error=f"PARAM_SET refused: {exc}")
        changed = (name,) if self._table.value(e.index) != old else ()
        if changed and self._on_change is not None:
            self._on_change(self._table, name)
        return ParamResult((self.value_message(e.index),), changed)
