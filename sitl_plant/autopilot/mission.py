"""Mission storage and the MAVLink mission microservice as PX4 speaks it (transport-free).

* :class:`MissionItem` — one MISSION_ITEM_INT, float fields held as float32 (what the wire
  carries), NaN-tolerant equality. :class:`Mission` — the items of one mission type
  (0 mission, 1 geofence, 2 rally points).
* :func:`check_item` / :func:`check_mission` — what the emulated autopilot can execute; a
  refusal carries the MAV_MISSION_RESULT code and a reason.
* :class:`MissionServer` — per-partner state machines for upload (MISSION_COUNT →
  MISSION_REQUEST_INT … → MISSION_ACK), download (MISSION_REQUEST_LIST → MISSION_COUNT,
  MISSION_REQUEST_INT → MISSION_ITEM_INT, ended by the partner's MISSION_ACK),
  MISSION_CLEAR_ALL and MISSION_SET_CURRENT. Replies are ``(message, peer)`` pairs, peer =
  (sysid, compid) the message is addressed to, or None for broadcast. Time is injected.

Protocol choices (PX4 behaviour unless noted; see /work/shared/protocol/px4-emulation.md):

* Upload is atomic: the stored mission changes only when the last item arrived and the whole
  mission is valid; a NACK, a timeout or the partner's cancel leave it untouched. Count 0
  clears. Counts above ``max_items`` (1000) get MAV_MISSION_NO_SPACE.
* The request for the next item is re-sent every ``retry_timeout_s`` (0.5 s, as MAVSDK;
  PX4 uses 0.25 s); after ``max_retries`` (9) re-requests without hearing anything from the
  partner (5 s, PX4's protocol timeout) the upload is abandoned with
  MAV_MISSION_OPERATION_CANCELLED (PX4 only logs "operation timeout"). Any item or COUNT
  from the partner resets the count, so the autopilot outlasts a client still retrying.
  Measured (tests' lossy loopback, 50 items, 100 seeds, 30 % loss each way): with 5
  re-requests on both sides 7 % of uploads fail, with 9 on both none; against a client
  with MAVSDK's 5 × 0.5 s the remaining 5 % (0 % at 25 % loss) are the client giving up.
* An item is accepted only if its seq is the one requested; a copy of an earlier item
  re-sends the current request (at most every retry_timeout_s / 2, so channel duplicates do
  not double the traffic). After an upload ended, a copy of the item that decided it (the
  last one, or the refused one) gets the same ACK/NACK again, for ``protocol_timeout_s``
  (PX4 re-ACKs the last item and NACKs other strays with MAV_MISSION_ERROR).
* A repeated MISSION_COUNT with the same count and type re-sends the current request instead
  of restarting (PX4 re-requests at seq 0 and NACKs "busy" later); a different count restarts.
* MISSION_ITEM and MISSION_REQUEST (float variants) get MAV_MISSION_UNSUPPORTED: only the
  _INT protocol is spoken (AUTOPILOT_VERSION advertises MISSION_INT).
* Downloads answer from a snapshot taken at MISSION_REQUEST_LIST, so a concurrent upload by
  another partner cannot mix two missions; a request out of range gets
  MAV_MISSION_INVALID_SEQUENCE (PX4: MAV_MISSION_ERROR).
* MISSION_SET_CURRENT with a seq outside the mission sends nothing and returns a reason for
  STATUSTEXT (PX4: "WPM: WP CURR CMD: Not in list").
* Accepted targets: target_system 0 or ours; target_component 0, ours or
  MAV_COMP_ID_MISSIONPLANNER (190), as PX4.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.params import ConfigError

Peer = tuple[int, int]
Outgoing = tuple[Any, Peer | None]

MISSION_TYPE_MISSION = mavlink2.MAV_MISSION_TYPE_MISSION  # 0
MISSION_TYPE_FENCE = mavlink2.MAV_MISSION_TYPE_FENCE  # 1
MISSION_TYPE_RALLY = mavlink2.MAV_MISSION_TYPE_RALLY  # 2
MISSION_TYPE_ALL = mavlink2.MAV_MISSION_TYPE_ALL  # 255, MISSION_CLEAR_ALL only
MISSION_TYPES = (MISSION_TYPE_MISSION, MISSION_TYPE_FENCE, MISSION_TYPE_RALLY)

NAV_WAYPOINT = 16
NAV_LOITER_TIME = 19
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
DO_CHANGE_SPEED = 178
NAV_FENCE_RETURN_POINT = 5000
NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
NAV_FENCE_CIRCLE_INCLUSION = 5003
NAV_FENCE_CIRCLE_EXCLUSION = 5004
NAV_RALLY_POINT = 5100

FRAME_GLOBAL = mavlink2.MAV_FRAME_GLOBAL  # 0, AMSL
FRAME_MISSION = mavlink2.MAV_FRAME_MISSION  # 2, DO_ commands
FRAME_GLOBAL_RELATIVE_ALT = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT  # 3, what MAVSDK sends
FRAME_GLOBAL_INT = mavlink2.MAV_FRAME_GLOBAL_INT  # 5, AMSL
FRAME_GLOBAL_RELATIVE_ALT_INT = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT  # 6

DEFAULT_MAX_ITEMS = 1000

_GLOBAL_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT,
                            FRAME_GLOBAL_RELATIVE_ALT_INT})
_ANY_FRAME = _GLOBAL_FRAMES | {FRAME_MISSION}
_RELATIVE_FRAMES = frozenset({FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT})
_LAT_MAX_E7 = 900_000_000
_LON_MAX_E7 = 1_800_000_000
_ALT_MAX_M = 100_000.0
_F32 = struct.Struct("<f")
_COMP_ID_MISSIONPLANNER = mavlink2.MAV_COMP_ID_MISSIONPLANNER  # 190

_ID_COUNT = mavlink2.MAVLINK_MSG_ID_MISSION_COUNT
_ID_ITEM_INT = mavlink2.MAVLINK_MSG_ID_MISSION_ITEM_INT
_ID_ITEM = mavlink2.MAVLINK_MSG_ID_MISSION_ITEM
_ID_REQUEST_LIST = mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST
_ID_REQUEST_INT = mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_INT
_ID_REQUEST = mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST
_ID_ACK = mavlink2.MAVLINK_MSG_ID_MISSION_ACK
_ID_CLEAR_ALL = mavlink2.MAVLINK_MSG_ID_MISSION_CLEAR_ALL
_ID_SET_CURRENT = mavlink2.MAVLINK_MSG_ID_MISSION_SET_CURRENT
_HANDLED = frozenset({_ID_COUNT, _ID_ITEM_INT, _ID_ITEM, _ID_REQUEST_LIST, _ID_REQUEST_INT,
                      _ID_REQUEST, _ID_ACK, _ID_CLEAR_ALL, _ID_SET_CURRENT})

_R = mavlink2  # MAV_MISSION_RESULT values
_INVALID_PARAM = (None, _R.MAV_MISSION_INVALID_PARAM1, _R.MAV_MISSION_INVALID_PARAM2,
                  _R.MAV_MISSION_INVALID_PARAM3, _R.MAV_MISSION_INVALID_PARAM4)
_CURRENT_FIELDS = frozenset(mavlink2.MAVLink_mission_current_message.fieldnames)


def _f32(v: float) -> float:
    """``v`` rounded to float32 (NaN stays NaN); too large for float32 → ValueError."""
    try:
        return _F32.unpack(_F32.pack(v))[0]
    except OverflowError:
        raise ValueError(f"{v!r} does not fit a float32 mission field") from None


def _key(v: float) -> Any:
    return "nan" if v != v else v


# ------------------------------------------------------------------------------------------
# Items and missions
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class MissionItem:
    """One MISSION_ITEM_INT. ``x``/``y``: latitude/longitude × 1e7 for global frames (the raw
    int param5/param6 otherwise), ``z`` altitude in m (frame 0/5 AMSL, 3/6 above home).

    Float fields are rounded to float32 on construction, so an item equals its wire
    round-trip; equality treats NaN (= "default" in MAVLink) as equal to NaN.
    """

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION_TYPE_MISSION

    def __post_init__(self) -> None:
        for name, lo, hi in (("seq", 0, 0xFFFF), ("frame", 0, 0xFF), ("command", 0, 0xFFFF),
                             ("current", 0, 0xFF), ("autocontinue", 0, 0xFF),
                             ("x", -(2**31), 2**31 - 1), ("y", -(2**31), 2**31 - 1),
                             ("mission_type", 0, 0xFF)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"MissionItem.{name} = {v!r}: must be an int in [{lo}, {hi}]")
        for name in ("param1", "param2", "param3", "param4", "z"):
            object.__setattr__(self, name, _f32(float(getattr(self, name))))

    def _cmp(self) -> tuple[Any, ...]:
        return (self.seq, self.frame, self.command, self.current, self.autocontinue,
                _key(self.param1), _key(self.param2), _key(self.param3), _key(self.param4),
                self.x, self.y, _key(self.z), self.mission_type)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MissionItem):
            return NotImplemented
        return self._cmp() == other._cmp()

    def __hash__(self) -> int:
        return hash(self._cmp())

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7

    @property
    def alt_is_relative(self) -> bool:
        """True when ``z`` is above home (frames 3 and 6), False for AMSL (0 and 5)."""
        return self.frame in _RELATIVE_FRAMES

    @classmethod
    def from_message(cls, msg: Any) -> MissionItem:
        """From a decoded MISSION_ITEM_INT (mission_type defaults to 0 on MAVLink 1)."""
        return cls(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                   msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z,
                   getattr(msg, "mission_type", MISSION_TYPE_MISSION))

    def to_message(self, target_system: int, target_component: int) -> Any:
        """MISSION_ITEM_INT addressed to (target_system, target_component)."""
        return mavlink2.MAVLink_mission_item_int_message(
            target_system, target_component, self.seq, self.frame, self.command, self.current,
            self.autocontinue, self.param1, self.param2, self.param3, self.param4, self.x,
            self.y, self.z, self.mission_type)


@dataclass(frozen=True, slots=True)
class Mission:
    """The items of one mission type; item ``i`` has ``seq == i`` and the same mission_type."""

    mission_type: int = MISSION_TYPE_MISSION
    items: tuple[MissionItem, ...] = ()

    def __post_init__(self) -> None:
        if self.mission_type not in MISSION_TYPES:
            raise ValueError(f"Mission.mission_type = {self.mission_type!r}: must be 0, 1 or 2")
        object.__setattr__(self, "items", tuple(self.items))
        for i, item in enumerate(self.items):
            if item.seq != i or item.mission_type != self.mission_type:
                raise ValueError(f"Mission item {i}: seq {item.seq}, mission_type "
                                 f"{item.mission_type}; expected seq {i}, type "
                                 f"{self.mission_type}")

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self) -> Iterator[MissionItem]:
        return iter(self.items)

    def __getitem__(self, seq: int) -> MissionItem:
        return self.items[seq]


# ------------------------------------------------------------------------------------------
# Validation
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Rejection:
    """Why an item or mission is refused: MAV_MISSION_RESULT code and a readable reason."""

    result: int
    reason: str


def _nan_or_finite(v: float) -> bool:
    return not math.isinf(v)


def _nan_or_nonneg(v: float) -> bool:
    return v != v or (math.isfinite(v) and v >= 0.0)


def _nonneg(v: float) -> bool:
    return math.isfinite(v) and v >= 0.0


def _positive(v: float) -> bool:
    return math.isfinite(v) and v > 0.0


def _precision_land(v: float) -> bool:
    return v != v or v in (0.0, 1.0, 2.0)


def _speed_type(v: float) -> bool:
    return v in (0.0, 1.0, 2.0, 3.0)  # airspeed, ground speed, climb, descent


def _speed(v: float) -> bool:
    return math.isfinite(v) and (v >= 0.0 or v in (-1.0, -2.0))  # −1 no change, −2 default


def _vertex_count(v: float) -> bool:
    return math.isfinite(v) and v == int(v) and v >= 3.0


# (description, predicate, expectation) per param1..param4; None = ignored by the autopilot.
_Rule = tuple[str, Callable[[float], bool], str] | None
_ANGLE = ("yaw deg", _nan_or_finite, "NaN (default) or finite")
_IGNORED: tuple[_Rule, _Rule, _Rule, _Rule] = (None, None, None, None)


@dataclass(frozen=True, slots=True)
class _CommandSpec:
    mission_type: int
    frames: frozenset[int]
    params: tuple[_Rule, _Rule, _Rule, _Rule]
    position: bool  # x/y are lat/lon × 1e7
    altitude: str  # "required" (finite z), "optional" (NaN allowed), "ignored"


_COMMANDS: dict[int, _CommandSpec] = {
    NAV_WAYPOINT: _CommandSpec(MISSION_TYPE_MISSION, _GLOBAL_FRAMES, (
        ("hold time s", _nan_or_nonneg, "NaN or ≥ 0"),
        ("acceptance radius m", _nan_or_nonneg, "NaN or ≥ 0"),
        ("pass radius m", _nan_or_finite, "NaN or finite"), _ANGLE), True, "required"),
    NAV_LOITER_TIME: _CommandSpec(MISSION_TYPE_MISSION, _GLOBAL_FRAMES, (
        ("loiter time s", _nonneg, "finite and ≥ 0"),
        ("heading required", _nan_or_finite, "NaN or finite"),
        ("radius m", _nan_or_finite, "NaN or finite"),
        ("xtrack location", _nan_or_finite, "NaN or finite")), True, "required"),
    NAV_RETURN_TO_LAUNCH: _CommandSpec(MISSION_TYPE_MISSION, _ANY_FRAME, _IGNORED, False,
                                       "ignored"),
    NAV_LAND: _CommandSpec(MISSION_TYPE_MISSION, _GLOBAL_FRAMES, (
        ("abort altitude m", _nan_or_finite, "NaN or finite"),
        ("precision land mode", _precision_land, "NaN, 0, 1 or 2"), None, _ANGLE), True,
        "optional"),
    NAV_TAKEOFF: _CommandSpec(MISSION_TYPE_MISSION, _GLOBAL_FRAMES, (
        ("pitch deg", _nan_or_finite, "NaN or finite"), None, None, _ANGLE), True,
        "required"),
    DO_CHANGE_SPEED: _CommandSpec(MISSION_TYPE_MISSION, _ANY_FRAME, (
        ("speed type", _speed_type, "0, 1, 2 or 3"),
        ("speed m/s", _speed, "≥ 0, −1 (no change) or −2 (default)"),
        ("throttle %", _nan_or_finite, "NaN or finite"), None), False, "ignored"),
    NAV_FENCE_RETURN_POINT: _CommandSpec(MISSION_TYPE_FENCE, _GLOBAL_FRAMES, _IGNORED, True,
                                         "required"),
    NAV_FENCE_POLYGON_VERTEX_INCLUSION: _CommandSpec(MISSION_TYPE_FENCE, _GLOBAL_FRAMES, (
        ("vertex count", _vertex_count, "an integer ≥ 3"),
        ("inclusion group", _nan_or_finite, "NaN or finite"), None, None), True, "ignored"),
    NAV_FENCE_POLYGON_VERTEX_EXCLUSION: _CommandSpec(MISSION_TYPE_FENCE, _GLOBAL_FRAMES, (
        ("vertex count", _vertex_count, "an integer ≥ 3"), None, None, None), True,
        "ignored"),
    NAV_FENCE_CIRCLE_INCLUSION: _CommandSpec(MISSION_TYPE_FENCE, _GLOBAL_FRAMES, (
        ("radius m", _positive, "finite and > 0"),
        ("inclusion group", _nan_or_finite, "NaN or finite"), None, None), True, "ignored"),
    NAV_FENCE_CIRCLE_EXCLUSION: _CommandSpec(MISSION_TYPE_FENCE, _GLOBAL_FRAMES, (
        ("radius m", _positive, "finite and > 0"), None, None, None), True, "ignored"),
    NAV_RALLY_POINT: _CommandSpec(MISSION_TYPE_RALLY, _GLOBAL_FRAMES, _IGNORED, True,
                                  "required"),
}

_TYPE_NAMES = {MISSION_TYPE_MISSION: "mission", MISSION_TYPE_FENCE: "fence",
               MISSION_TYPE_RALLY: "rally"}


def _command_name(command: int) -> str:
    entry = mavlink2.enums.get("MAV_CMD", {}).get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else str(command)


def supported_commands(mission_type: int) -> frozenset[int]:
    """MAV_CMD values accepted for ``mission_type``."""
    return frozenset(c for c, s in _COMMANDS.items() if s.mission_type == mission_type)


def check_item(item: MissionItem) -> Rejection | None:
    """None if the autopilot can execute ``item``, else the MAV_MISSION_RESULT and why."""
    where = f"item {item.seq}"
    if item.mission_type not in MISSION_TYPES:
        return Rejection(_R.MAV_MISSION_UNSUPPORTED,
                         f"{where}: mission_type {item.mission_type} not supported")
    spec = _COMMANDS.get(item.command)
    name = _command_name(item.command)
    tname = _TYPE_NAMES[item.mission_type]
    if spec is None or spec.mission_type != item.mission_type:
        return Rejection(_R.MAV_MISSION_UNSUPPORTED,
                         f"{where}: command {item.command} ({name}) not supported in a {tname}"
                         f" (supported: {sorted(supported_commands(item.mission_type))})")
    if item.frame not in spec.frames:
        return Rejection(_R.MAV_MISSION_UNSUPPORTED_FRAME,
                         f"{where}: frame {item.frame} not supported for {name} "
                         f"(allowed: {sorted(spec.frames)})")
    params = (item.param1, item.param2, item.param3, item.param4)
    for i, rule in enumerate(spec.params, start=1):
        if rule is not None and not rule[1](params[i - 1]):
            return Rejection(_INVALID_PARAM[i], f"{where}: {name} param{i} ({rule[0]}) = "
                                                f"{params[i - 1]!r} must be {rule[2]}")
    if spec.position:
        if not -_LAT_MAX_E7 <= item.x <= _LAT_MAX_E7:
            return Rejection(_R.MAV_MISSION_INVALID_PARAM5_X,
                             f"{where}: latitude {item.x * 1e-7:.7f}° not in [-90, 90]")
        if not -_LON_MAX_E7 <= item.y <= _LON_MAX_E7:
            return Rejection(_R.MAV_MISSION_INVALID_PARAM6_Y,
                             f"{where}: longitude {item.y * 1e-7:.7f}° not in [-180, 180]")
    z = item.z
    if spec.altitude != "ignored" and not (spec.altitude == "optional" and z != z):
        if not (math.isfinite(z) and abs(z) <= _ALT_MAX_M):
            return Rejection(_R.MAV_MISSION_INVALID_PARAM7,
                             f"{where}: {name} altitude {z!r} m must be finite and within "
                             f"±{_ALT_MAX_M:g} m")
    return None


def check_mission(mission: Mission) -> Rejection | None:
    """Every item (:func:`check_item`) plus whole-mission rules: a fence polygon's vertex
    count (param1) must equal the number of consecutive vertices of that polygon."""
    for item in mission.items:
        rej = check_item(item)
        if rej is not None:
            return rej
    items = mission.items
    i = 0
    while i < len(items):
        first = items[i]
        if first.command in (NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                             NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            n = int(first.param1)
            run = items[i:i + n]
            if len(run) < n or any(v.command != first.command or v.param1 != first.param1
                                   for v in run):
                return Rejection(_R.MAV_MISSION_INVALID_PARAM1,
                                 f"item {i}: fence polygon declares {n} vertices but they do "
                                 f"not follow as items {i}..{i + n - 1}")
            i += n
        else:
            i += 1
    return None


# ------------------------------------------------------------------------------------------
# Server
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MissionResult:
    """What one message (or one poll) produced.

    ``out``: ``(message, peer)`` pairs to send (peer None = broadcast); ``changed``: mission
    types whose stored mission was replaced; ``error``: readable reason of a refusal or an
    abandoned transfer (for STATUSTEXT), None otherwise.
    """

    out: tuple[Outgoing, ...] = ()
    changed: tuple[int, ...] = ()
    error: str | None = None


_NOTHING = MissionResult()


@dataclass(slots=True)
class _Upload:
    mission_type: int
    count: int
    items: list[MissionItem]
    last_sent_s: float
    retries: int = 0


@dataclass(slots=True)
class _Download:
    mission: Mission
    last_s: float


@dataclass(slots=True)
class _Completed:
    """Outcome of a finished upload, repeated if the partner repeats the deciding item."""

    mission_type: int
    last_seq: int  # the item whose arrival decided the outcome
    result: int
    time_s: float


class MissionServer:
    """Mission microservice of the emulated autopilot (see module docstring for choices).

    State (explicit, inspectable): the stored :class:`Mission` per type with a version
    counter, ``current_seq``, ``mission_state``/``mission_mode`` (set by the executor, sent
    in MISSION_CURRENT), ``uploads_enabled`` (False → MISSION_COUNT gets MAV_MISSION_DENIED)
    and the per-partner transfers. ``on_change(mission_type, mission)`` is called whenever a
    stored mission is replaced.
    """

    def __init__(self, *, sysid: int = 1, compid: int = 1, retry_timeout_s: float = 0.5,
                 max_retries: int = 9, protocol_timeout_s: float = 5.0,
                 max_items: int = DEFAULT_MAX_ITEMS,
                 on_change: Callable[[int, Mission], None] | None = None) -> None:
        if not (1 <= sysid <= 255 and 1 <= compid <= 255):
            raise ConfigError(f"MissionServer: sysid {sysid} / compid {compid} not in [1, 255]")
        if not (retry_timeout_s > 0.0 and protocol_timeout_s > 0.0):
            raise ConfigError("MissionServer: retry_timeout_s and protocol_timeout_s must be > 0")
        if max_retries < 0 or not 1 <= max_items <= 0xFFFF:
            raise ConfigError(f"MissionServer: max_retries {max_retries} must be ≥ 0 and "
                              f"max_items {max_items} in [1, 65535]")
        self.sysid = sysid
        self.compid = compid
        self.retry_timeout_s = float(retry_timeout_s)
        self.max_retries = int(max_retries)
        self.protocol_timeout_s = float(protocol_timeout_s)
        self.max_items = int(max_items)
        self.uploads_enabled = True
        self.mission_state: int = mavlink2.MISSION_STATE_NOT_STARTED
        self.mission_mode: int = 0  # 0 unknown, 1 in mission mode, 2 suspended
        self._on_change = on_change
        self._missions = {t: Mission(t) for t in MISSION_TYPES}
        self._versions = dict.fromkeys(MISSION_TYPES, 0)
        self._current_seq = 0
        self._uploads: dict[Peer, _Upload] = {}
        self._downloads: dict[Peer, _Download] = {}
        self._completed: dict[Peer, _Completed] = {}

    # -- stored missions ---------------------------------------------------------------------

    def mission(self, mission_type: int = MISSION_TYPE_MISSION) -> Mission:
        return self._missions[mission_type]

    def version(self, mission_type: int = MISSION_TYPE_MISSION) -> int:
        """Incremented each time the stored mission of that type is replaced (also cleared)."""
        return self._versions[mission_type]

    @property
    def current_seq(self) -> int:
        return self._current_seq

    def set_current_seq(self, seq: int) -> None:
        """Set the current mission item (the executor advancing); ValueError if out of range."""
        n = len(self._missions[MISSION_TYPE_MISSION])
        if not 0 <= seq < max(n, 1):
            raise ValueError(f"current seq {seq} not in [0, {n - 1}]")
        self._current_seq = seq

    def set_mission(self, mission: Mission) -> None:
        """Replace a stored mission locally (e.g. from a scenario); refused → ConfigError."""
        rej = check_mission(mission)
        if rej is not None:
            raise ConfigError(f"mission ({_TYPE_NAMES[mission.mission_type]}): {rej.reason}")
        self._commit(mission)

    @property
    def active_uploads(self) -> tuple[Peer, ...]:
        return tuple(self._uploads)

    @property
    def active_downloads(self) -> tuple[Peer, ...]:
        return tuple(self._downloads)

    def mission_current_message(self) -> Any:
        """MISSION_CURRENT (broadcast): seq, and where the dialect has them total (65535 when
        there is no mission, per MAVLink), mission_state (NO_MISSION when empty) and
        mission_mode."""
        n = len(self._missions[MISSION_TYPE_MISSION])
        kwargs: dict[str, int] = {}
        if "total" in _CURRENT_FIELDS:
            kwargs["total"] = n if n else 0xFFFF
        if "mission_state" in _CURRENT_FIELDS:
            kwargs["mission_state"] = (self.mission_state if n
                                       else mavlink2.MISSION_STATE_NO_MISSION)
        if "mission_mode" in _CURRENT_FIELDS:
            kwargs["mission_mode"] = self.mission_mode
        return mavlink2.MAVLink_mission_current_message(self._current_seq, **kwargs)

    # -- inputs --------------------------------------------------------------------------------

    def handle(self, msg: Any, now_s: float) -> list[Outgoing]:
        """``(message, peer)`` pairs to send in reply (see :meth:`process` for reasons)."""
        return list(self.process(msg, now_s).out)

    def poll(self, now_s: float) -> list[Outgoing]:
        """Retries and timeouts due at ``now_s`` (see :meth:`poll_result` for reasons)."""
        return list(self.poll_result(now_s).out)

    def process(self, msg: Any, now_s: float) -> MissionResult:
        """React to one decoded message; messages not for the mission service are ignored."""
        mid = msg.id
        if mid not in _HANDLED:
            return _NOTHING
        ts, tc = msg.target_system, msg.target_component
        if (ts != 0 and ts != self.sysid) or tc not in (0, self.compid, _COMP_ID_MISSIONPLANNER):
            return _NOTHING
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if mid == _ID_ITEM_INT:
            return self._on_item(peer, MissionItem.from_message(msg), now_s)
        if mid == _ID_REQUEST_INT:
            return self._on_request(peer, msg.seq, msg.mission_type, now_s)
        if mid == _ID_COUNT:
            return self._on_count(peer, msg.count, msg.mission_type, now_s)
        if mid == _ID_REQUEST_LIST:
            return self._on_request_list(peer, msg.mission_type, now_s)
        if mid == _ID_ACK:
            return self._on_ack(peer, msg.type, msg.mission_type)
        if mid == _ID_CLEAR_ALL:
            return self._on_clear_all(peer, msg.mission_type)
        if mid == _ID_SET_CURRENT:
            return self._on_set_current(msg.seq)
        # MISSION_ITEM / MISSION_REQUEST: float protocol, not spoken
        up = self._uploads.pop(peer, None) if mid == _ID_ITEM else None
        what = "MISSION_ITEM" if mid == _ID_ITEM else "MISSION_REQUEST"
        return MissionResult((self._ack(peer, _R.MAV_MISSION_UNSUPPORTED, msg.mission_type),),
                             error=f"{what} from {peer} not supported (use the _INT variant)"
                                   + ("; upload abandoned" if up is not None else ""))

    def poll_result(self, now_s: float) -> MissionResult:
        """Re-send due requests, abandon uploads out of retries, forget stale transfers."""
        if not (self._uploads or self._downloads or self._completed):
            return _NOTHING  # (the plant polls every step; usually no transfer is open)
        out: list[Outgoing] = []
        errors: list[str] = []
        for peer, up in list(self._uploads.items()):
            if now_s - up.last_sent_s < self.retry_timeout_s:
                continue
            if up.retries >= self.max_retries:
                del self._uploads[peer]
                out.append(self._ack(peer, _R.MAV_MISSION_OPERATION_CANCELLED, up.mission_type))
                errors.append(f"{_TYPE_NAMES[up.mission_type]} upload from {peer} timed out "
                              f"at item {len(up.items)}/{up.count}")
                continue
            up.retries += 1
            up.last_sent_s = now_s
            out.append(self._request(peer, len(up.items), up.mission_type))
        for peer, dl in list(self._downloads.items()):
            if now_s - dl.last_s > self.protocol_timeout_s:
                del self._downloads[peer]
        for peer, done in list(self._completed.items()):
            if now_s - done.time_s > self.protocol_timeout_s:
                del self._completed[peer]
        return MissionResult(tuple(out), error="; ".join(errors) or None)

    # -- message builders ----------------------------------------------------------------------

    @staticmethod
    def _ack(peer: Peer, result: int, mission_type: int) -> Outgoing:
        return (mavlink2.MAVLink_mission_ack_message(peer[0], peer[1], result, mission_type),
                peer)

    @staticmethod
    def _request(peer: Peer, seq: int, mission_type: int) -> Outgoing:
        return (mavlink2.MAVLink_mission_request_int_message(peer[0], peer[1], seq,
                                                             mission_type), peer)

    # -- upload ----------------------------------------------------------------------------------

    def _on_count(self, peer: Peer, count: int, mission_type: int, now_s: float) -> MissionResult:
        if mission_type not in MISSION_TYPES:
            return MissionResult((self._ack(peer, _R.MAV_MISSION_UNSUPPORTED, mission_type),),
                                 error=f"MISSION_COUNT: mission_type {mission_type} not "
                                       f"supported")
        up = self._uploads.get(peer)
        if up is not None and up.mission_type == mission_type and up.count == count:
            # our request was lost (or this COUNT is a stale copy): ask again
            up.last_sent_s = now_s
            up.retries = 0
            return MissionResult((self._request(peer, len(up.items), mission_type),))
        self._uploads.pop(peer, None)
        self._completed.pop(peer, None)
        tname = _TYPE_NAMES[mission_type]
        if not self.uploads_enabled:
            return MissionResult((self._ack(peer, _R.MAV_MISSION_DENIED, mission_type),),
                                 error=f"{tname} upload from {peer} denied: uploads disabled")
        if count > self.max_items:
            return MissionResult((self._ack(peer, _R.MAV_MISSION_NO_SPACE, mission_type),),
                                 error=f"{tname} upload from {peer}: {count} items, at most "
                                       f"{self.max_items}")
        if count == 0:
            self._commit(Mission(mission_type))
            return MissionResult((self._ack(peer, _R.MAV_MISSION_ACCEPTED, mission_type),),
                                 changed=(mission_type,))
        self._uploads[peer] = _Upload(mission_type, count, [], now_s)
        return MissionResult((self._request(peer, 0, mission_type),))

    def _on_item(self, peer: Peer, item: MissionItem, now_s: float) -> MissionResult:
        up = self._uploads.get(peer)
        if up is None:
            done = self._completed.get(peer)
            if (done is not None and done.mission_type == item.mission_type
                    and item.seq == done.last_seq):
                # our final ACK/NACK was lost and the partner repeats the deciding item
                return MissionResult((self._ack(peer, done.result, item.mission_type),))
            return _NOTHING
        if item.mission_type != up.mission_type:
            return _NOTHING
        expected = len(up.items)
        up.retries = 0  # the partner is alive: keep trying as long as it does
        if item.seq < expected:
            # the partner repeats an item: our request for `expected` was probably lost
            if now_s - up.last_sent_s >= 0.5 * self.retry_timeout_s:
                up.last_sent_s = now_s
                return MissionResult((self._request(peer, expected, up.mission_type),))
            return _NOTHING
        if item.seq > expected:
            return _NOTHING  # out of order: the request for `expected` will be repeated
        tname = _TYPE_NAMES[up.mission_type]
        rej = check_item(item)
        if rej is not None:
            del self._uploads[peer]
            self._completed[peer] = _Completed(up.mission_type, item.seq, rej.result, now_s)
            return MissionResult((self._ack(peer, rej.result, up.mission_type),),
                                 error=f"{tname} upload refused: {rej.reason}")
        up.items.append(item)
        up.last_sent_s = now_s
        if len(up.items) < up.count:
            return MissionResult((self._request(peer, expected + 1, up.mission_type),))
        del self._uploads[peer]
        mission = Mission(up.mission_type, tuple(up.items))
        rej = check_mission(mission)
        result = _R.MAV_MISSION_ACCEPTED if rej is None else rej.result
        self._completed[peer] = _Completed(up.mission_type, item.seq, result, now_s)
        if rej is not None:
            return MissionResult((self._ack(peer, rej.result, up.mission_type),),
                                 error=f"{tname} upload refused: {rej.reason}")
        self._commit(mission)
        return MissionResult((self._ack(peer, _R.MAV_MISSION_ACCEPTED, up.mission_type),),
                             changed=(up.mission_type,))

    # -- download --------------------------------------------------------------------------------

    def _on_request_list(self, peer: Peer, mission_type: int, now_s: float) -> MissionResult:
        if mission_type not in MISSION_TYPES:
            return MissionResult((self._ack(peer, _R.MAV_MISSION_UNSUPPORTED, mission_type),),
                                 error=f"MISSION_REQUEST_LIST: mission_type {mission_type} "
                                       f"not supported")
        mission = self._missions[mission_type]
        self._downloads[peer] = _Download(mission, now_s)
        return MissionResult(((mavlink2.MAVLink_mission_count_message(
            peer[0], peer[1], len(mission), mission_type), peer),))

    def _on_request(self, peer: Peer, seq: int, mission_type: int, now_s: float) -> MissionResult:
        if mission_type not in MISSION_TYPES:
            return MissionResult((self._ack(peer, _R.MAV_MISSION_UNSUPPORTED, mission_type),),
                                 error=f"MISSION_REQUEST_INT: mission_type {mission_type} "
                                       f"not supported")
        dl = self._downloads.get(peer)
        if dl is not None and dl.mission.mission_type == mission_type:
            dl.last_s = now_s
            mission = dl.mission
        else:
            mission = self._missions[mission_type]
        if not 0 <= seq < len(mission):
            return MissionResult((self._ack(peer, _R.MAV_MISSION_INVALID_SEQUENCE,
                                            mission_type),),
                                 error=f"MISSION_REQUEST_INT seq {seq}: {len(mission)} items")
        return MissionResult(((mission[seq].to_message(peer[0], peer[1]), peer),))

    def _on_ack(self, peer: Peer, result: int, mission_type: int) -> MissionResult:
        dl = self._downloads.get(peer)
        if dl is not None and dl.mission.mission_type == mission_type:
            del self._downloads[peer]  # the partner ends its download (any result)
        up = self._uploads.get(peer)
        if up is not None and up.mission_type == mission_type:
            del self._uploads[peer]
            return MissionResult(error=f"{_TYPE_NAMES[mission_type]} upload from {peer} "
                                       f"cancelled by the partner (result {result})")
        return _NOTHING

    # -- clear / current ---------------------------------------------------------------------------

    def _on_clear_all(self, peer: Peer, mission_type: int) -> MissionResult:
        if mission_type == MISSION_TYPE_ALL:
            types: tuple[int, ...] = MISSION_TYPES
        elif mission_type in MISSION_TYPES:
            types = (mission_type,)
        else:
            return MissionResult((self._ack(peer, _R.MAV_MISSION_UNSUPPORTED, mission_type),),
                                 error=f"MISSION_CLEAR_ALL: mission_type {mission_type} not "
                                       f"supported")
        for t in types:
            self._commit(Mission(t))
        return MissionResult((self._ack(peer, _R.MAV_MISSION_ACCEPTED, mission_type),),
                             changed=types)

    def _on_set_current(self, seq: int) -> MissionResult:
        n = len(self._missions[MISSION_TYPE_MISSION])
        if not 0 <= seq < n:
            return MissionResult(error=f"MISSION_SET_CURRENT seq {seq} not in mission "
                                       f"({n} items)")
        self._current_seq = seq
        return MissionResult(((self.mission_current_message(), None),))

    def _commit(self, mission: Mission) -> None:
        t = mission.mission_type
        self._missions[t] = mission
        self._versions[t] += 1
        if t == MISSION_TYPE_MISSION:
            self._current_seq = next((i.seq for i in mission.items if i.current), 0)
            if len(mission):
                self.mission_state = mavlink2.MISSION_STATE_NOT_STARTED
        if self._on_change is not None:
            self._on_change(t, mission)
