"""Mission download from the autopilot (MISSION_INT protocol), pure, plus a small driver.

``MissionClient`` is immutable configuration with pure methods over a frozen
:class:`MissionDownload`::

    client = MissionClient(target=(1, 1), own=(1, 191))
    dl, out = client.start(now_s)                 # MISSION_REQUEST_LIST
    dl, out = client.step(dl, messages, now_s)    # every loop: received messages → replies
    dl.phase is DownloadPhase.DONE → dl.waypoints

Protocol (as MAVSDK and PX4, px4-emulation.md): MISSION_REQUEST_LIST → MISSION_COUNT, then
MISSION_REQUEST_INT for each seq → MISSION_ITEM_INT, then our MISSION_ACK ACCEPTED. The
outstanding request (the list request or the current item's) is re-sent every ``retry_s``
(0.5 s) while nothing useful arrives, at most ``max_retries`` times in a row (10: over a link
losing 20 % each way one request-answer round trip fails with p = 0.36, ten in a row with
p ≈ 4·10⁻⁵); then the download fails and a MISSION_ACK OPERATION_CANCELLED tells the autopilot.
Messages count only when they come from the target and are addressed to us (or to 0); items
out of sequence and copies are ignored. A MISSION_ACK with an error from the autopilot ends the
download (FAILED, with the MAV_MISSION_RESULT name).

Items become :class:`MissionWaypoint` for the commands the companion flies: NAV_WAYPOINT (16),
NAV_RETURN_TO_LAUNCH (20), NAV_LAND (21), NAV_TAKEOFF (22); the others (DO_CHANGE_SPEED …)
are listed in ``ignored`` as (seq, command). :func:`waypoint_ned` converts a waypoint to the
local NED frame with PX4's projection (:mod:`companion.geo`).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.geo import MapProjection
from companion.params import ConfigError

if TYPE_CHECKING:
    from companion.mavlink.link import CompanionLink

M = mavlink2
NAN = float("nan")

NAV_WAYPOINT = M.MAV_CMD_NAV_WAYPOINT  # 16
NAV_RETURN_TO_LAUNCH = M.MAV_CMD_NAV_RETURN_TO_LAUNCH  # 20
NAV_LAND = M.MAV_CMD_NAV_LAND  # 21
NAV_TAKEOFF = M.MAV_CMD_NAV_TAKEOFF  # 22
RECOGNISED_COMMANDS = frozenset({NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF})

FRAME_GLOBAL = M.MAV_FRAME_GLOBAL  # 0, AMSL
FRAME_GLOBAL_RELATIVE_ALT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT  # 3, above home (MAVSDK)
FRAME_GLOBAL_INT = M.MAV_FRAME_GLOBAL_INT  # 5, AMSL
FRAME_GLOBAL_RELATIVE_ALT_INT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT  # 6, above home
_AMSL_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_INT})
_RELATIVE_FRAMES = frozenset({FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT})

_ID_COUNT = M.MAVLINK_MSG_ID_MISSION_COUNT
_ID_ITEM_INT = M.MAVLINK_MSG_ID_MISSION_ITEM_INT
_ID_ACK = M.MAVLINK_MSG_ID_MISSION_ACK
READS = frozenset((_ID_COUNT, _ID_ITEM_INT, _ID_ACK))  # the ids a download reads


# ------------------------------------------------------------------------------------------
# Waypoints
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MissionWaypoint:
    """One mission item the companion flies, in the units of the mission protocol.

    ``lat_deg``/``lon_deg``: WGS84 (NaN = "where the vehicle is", MAVLink's 0/0 for take-off,
    land and RTL); ``alt_m``: AMSL (frames 0, 5) or above home (frames 3, 6), NaN when the
    item gives none; ``hold_s`` (NAV_WAYPOINT param1), ``accept_radius_m`` (param2, NaN = the
    autopilot's default), ``yaw_deg`` (param4, NaN = unspecified).
    """

    seq: int
    command: int
    frame: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    hold_s: float = 0.0
    accept_radius_m: float = NAN
    yaw_deg: float = NAN

    @property
    def alt_is_relative(self) -> bool:
        return self.frame in _RELATIVE_FRAMES

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.lat_deg) and math.isfinite(self.lon_deg)

    @classmethod
    def from_item(cls, msg: Any) -> MissionWaypoint | None:
        """From a decoded MISSION_ITEM_INT; None for a command the companion does not fly."""
        cmd = msg.command
        if cmd not in RECOGNISED_COMMANDS:
            return None
        x, y = int(msg.x), int(msg.y)
        here = x == 0 and y == 0 and cmd != NAV_WAYPOINT
        lat, lon = (NAN, NAN) if here or cmd == NAV_RETURN_TO_LAUNCH else (x * 1e-7, y * 1e-7)
        alt = NAN if cmd == NAV_RETURN_TO_LAUNCH else float(msg.z)
        hold = float(msg.param1) if cmd == NAV_WAYPOINT and math.isfinite(msg.param1) else 0.0
        radius = float(msg.param2) if cmd == NAV_WAYPOINT else NAN
        yaw = float(msg.param4) if cmd != NAV_RETURN_TO_LAUNCH else NAN
        return cls(int(msg.seq), int(cmd), int(msg.frame), lat, lon, alt, max(hold, 0.0),
                   radius, yaw)


def waypoint_ned(wp: MissionWaypoint, projection: MapProjection,
                 home_alt_amsl_m: float | None = None) -> tuple[float, float, float]:
    """NED position (m) of ``wp`` about ``projection.ref`` (the local frame's origin: NED z = 0
    at ``ref.alt_amsl_m``). Relative altitudes are above ``home_alt_amsl_m`` (default: the
    origin's). Components the item leaves open (NaN lat/lon or altitude) come back NaN; other
    frames (terrain, local) raise ValueError."""
    if wp.frame not in _AMSL_FRAMES | _RELATIVE_FRAMES:
        raise ValueError(f"mission item {wp.seq}: frame {wp.frame} not supported (global "
                         "frames 0, 3, 5, 6 only)")
    n, e = projection.project(wp.lat_deg, wp.lon_deg) if wp.has_position else (NAN, NAN)
    ref = projection.ref.alt_amsl_m
    if wp.alt_is_relative:
        amsl = (ref if home_alt_amsl_m is None else home_alt_amsl_m) + wp.alt_m
    else:
        amsl = wp.alt_m
    return n, e, ref - amsl


# ------------------------------------------------------------------------------------------
# The download state machine
# ------------------------------------------------------------------------------------------


class DownloadPhase(enum.Enum):
    REQUEST_LIST = "request list"  # waiting for MISSION_COUNT
    REQUEST_ITEMS = "request items"  # waiting for MISSION_ITEM_INT ``next_seq``
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class MissionDownload:
    """Progress of one download (immutable). ``waypoints`` and ``ignored`` grow in seq order;
    ``count`` is −1 until MISSION_COUNT arrived; ``reason`` says why it FAILED."""

    phase: DownloadPhase
    mission_type: int
    sent_s: float
    retries: int = 0
    count: int = -1
    next_seq: int = 0
    waypoints: tuple[MissionWaypoint, ...] = ()
    ignored: tuple[tuple[int, int], ...] = ()
    reason: str = ""
    requests_sent: int = 1

    @property
    def finished(self) -> bool:
        return self.phase in (DownloadPhase.DONE, DownloadPhase.FAILED)


def _mission_result_name(result: int) -> str:
    entry = M.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name.removeprefix("MAV_MISSION_") if entry is not None else str(result)


class MissionClient:
    """Mission download client (module docstring). ``target``: the autopilot (sysid, compid);
    ``own``: the companion's ids, which the autopilot addresses its answers to."""

    def __init__(self, *, target: tuple[int, int] = (1, 1), own: tuple[int, int] = (1, 191),
                 retry_s: float = 0.5, max_retries: int = 10,
                 mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> None:
        if not (math.isfinite(retry_s) and retry_s > 0.0):
            raise ConfigError(f"MissionClient: retry_s = {retry_s!r} must be > 0 s")
        if max_retries < 0:
            raise ConfigError(f"MissionClient: max_retries = {max_retries!r} must be ≥ 0")
        if mission_type not in (0, 1, 2):
            raise ConfigError(f"MissionClient: mission_type {mission_type!r} must be 0, 1 or 2")
        self.target = target
        self.own = own
        self.retry_s = float(retry_s)
        self.max_retries = int(max_retries)
        self.mission_type = mission_type

    # -- messages ----------------------------------------------------------------------------

    def _request_list(self) -> Any:
        return M.MAVLink_mission_request_list_message(*self.target, self.mission_type)

    def _request(self, seq: int) -> Any:
        return M.MAVLink_mission_request_int_message(*self.target, seq, self.mission_type)

    def _ack(self, result: int) -> Any:
        return M.MAVLink_mission_ack_message(*self.target, result, self.mission_type)

    def _for_us(self, msg: Any) -> bool:
        hdr = msg.get_header()
        if (hdr.srcSystem, hdr.srcComponent) != self.target:
            return False
        ts, tc = msg.target_system, msg.target_component
        return (ts in (0, self.own[0]) and tc in (0, self.own[1])
                and getattr(msg, "mission_type", 0) == self.mission_type)

    # -- the machine -------------------------------------------------------------------------

    def start(self, now_s: float) -> tuple[MissionDownload, tuple[Any, ...]]:
        """A new download and its MISSION_REQUEST_LIST."""
        return (MissionDownload(DownloadPhase.REQUEST_LIST, self.mission_type, now_s),
                (self._request_list(),))

    def cancel(self, dl: MissionDownload, reason: str) -> tuple[MissionDownload, tuple[Any, ...]]:
        """Give up (e.g. the caller's timeout): FAILED, and MISSION_ACK OPERATION_CANCELLED."""
        if dl.finished:
            return dl, ()
        return (replace(dl, phase=DownloadPhase.FAILED, reason=reason),
                (self._ack(M.MAV_MISSION_OPERATION_CANCELLED),))

    def step(self, dl: MissionDownload, messages: Sequence[Any],
             now_s: float) -> tuple[MissionDownload, tuple[Any, ...]]:
        """Take the received messages (others are ignored), then retry if due (pure)."""
        out: list[Any] = []
        for msg in messages:
            if dl.finished:
                break
            mid = msg.get_msgId()
            if mid not in (_ID_COUNT, _ID_ITEM_INT, _ID_ACK) or not self._for_us(msg):
                continue
            if mid == _ID_ACK:
                if msg.type != M.MAV_MISSION_ACCEPTED:
                    dl = replace(dl, phase=DownloadPhase.FAILED,
                                 reason=f"autopilot: {_mission_result_name(msg.type)}")
                continue
            if mid == _ID_COUNT:
                if dl.phase is not DownloadPhase.REQUEST_LIST:
                    continue  # a copy, or the answer to a repeated list request
                if msg.count == 0:
                    dl = replace(dl, phase=DownloadPhase.DONE, count=0)
                    out.append(self._ack(M.MAV_MISSION_ACCEPTED))
                    continue
                dl = replace(dl, phase=DownloadPhase.REQUEST_ITEMS, count=int(msg.count),
                             next_seq=0, retries=0, sent_s=now_s,
                             requests_sent=dl.requests_sent + 1)
                out.append(self._request(0))
                continue
            # MISSION_ITEM_INT
            if dl.phase is not DownloadPhase.REQUEST_ITEMS or msg.seq != dl.next_seq:
                continue
            wp = MissionWaypoint.from_item(msg)
            dl = replace(dl, next_seq=dl.next_seq + 1, retries=0, sent_s=now_s,
                         waypoints=dl.waypoints + ((wp,) if wp is not None else ()),
                         ignored=dl.ignored + (((int(msg.seq), int(msg.command)),)
                                               if wp is None else ()))
            if dl.next_seq >= dl.count:
                dl = replace(dl, phase=DownloadPhase.DONE)
                out.append(self._ack(M.MAV_MISSION_ACCEPTED))
            else:
                dl = replace(dl, requests_sent=dl.requests_sent + 1)
                out.append(self._request(dl.next_seq))
        if dl.finished or now_s - dl.sent_s < self.retry_s:
            return dl, tuple(out)
        if dl.retries >= self.max_retries:
            what = ("MISSION_COUNT" if dl.phase is DownloadPhase.REQUEST_LIST
                    else f"item {dl.next_seq}/{dl.count}")
            failed, cancel = self.cancel(dl, f"no {what} after {dl.retries + 1} requests")
            return failed, tuple(out) + cancel
        dl = replace(dl, retries=dl.retries + 1, sent_s=now_s, requests_sent=dl.requests_sent + 1)
        out.append(self._request_list() if dl.phase is DownloadPhase.REQUEST_LIST
                   else self._request(dl.next_seq))
        return dl, tuple(out)


# ------------------------------------------------------------------------------------------
# Driver
# ------------------------------------------------------------------------------------------


def download_mission(link: CompanionLink, clock: Callable[[], float], *,
                     wait: Callable[[], None], timeout_s: float = 30.0,
                     client: MissionClient | None = None) -> MissionDownload:
    """Download the mission over ``link``, blocking: ``wait()`` between polls (real time: a
    short sleep; lockstep: one plant step), ``clock()`` the link's time. Returns the finished
    :class:`MissionDownload` (FAILED with reason "timeout" after ``timeout_s``)."""
    if client is None:
        client = MissionClient(target=link.target,
                               own=(link.conn.system_id, link.conn.component_id))
    now = clock()
    deadline = now + timeout_s
    dl, out = client.start(now)
    for m in out:
        link.send(m)
    while not dl.finished:
        wait()
        now = clock()
        update = link.poll(now)
        dl, out = client.step(dl, update.messages, now)
        if not dl.finished and now > deadline:
            dl, cancel = client.cancel(dl, "timeout")
            out = out + cancel
        for m in out:
            link.send(m)
    return dl


# ------------------------------------------------------------------------------------------
# Waypoints → the smooth reference
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MissionPath:
    """What the companion flies for a downloaded mission: the NED points (m) the path passes,
    their hold times (s), the item each came from, and whether the mission ends in a landing
    (NAV_LAND or NAV_RETURN_TO_LAUNCH: the companion hands back to LAND / RTL there)."""

    points_ned_m: tuple[tuple[float, float, float], ...]
    hold_s: tuple[float, ...]
    seqs: tuple[int, ...]
    ends_with: int | None  # NAV_LAND, NAV_RETURN_TO_LAUNCH or None


def mission_path(waypoints: Sequence[MissionWaypoint], projection: MapProjection,
                 here_ned_m: Sequence[float]) -> MissionPath:
    """The points a downloaded mission passes, in local NED (m).

    NAV_TAKEOFF: the point straight above ``here_ned_m`` at its altitude (the path's start,
    which the companion climbs to); NAV_WAYPOINT: its position (a NaN altitude keeps the
    previous one); NAV_LAND and NAV_RETURN_TO_LAUNCH end the path (the companion hands back to
    LAND there). Raises ValueError for fewer than two points or an unsupported frame."""
    pts: list[tuple[float, float, float]] = []
    holds: list[float] = []
    seqs: list[int] = []
    ends: int | None = None
    cur = tuple(float(x) for x in here_ned_m)
    for wp in waypoints:
        if wp.command in (NAV_LAND, NAV_RETURN_TO_LAUNCH):
            ends = wp.command
            break
        n, e, d = waypoint_ned(wp, projection)
        p = (n if math.isfinite(n) else cur[0], e if math.isfinite(e) else cur[1],
             d if math.isfinite(d) else cur[2])
        if wp.command == NAV_TAKEOFF:
            p = (cur[0], cur[1], p[2])  # straight up (the companion's climb to the start)
        pts.append(p)
        holds.append(wp.hold_s)
        seqs.append(wp.seq)
        cur = p
    if len(pts) < 2:
        raise ValueError(f"mission has {len(pts)} flyable point(s); at least 2 are needed")
    return MissionPath(tuple(pts), tuple(holds), tuple(seqs), ends)
