"""PX4 flight modes and their MAVLink ``custom_mode`` encoding (transport-free).

PX4 packs its mode into HEARTBEAT.custom_mode as ``main << 16 | sub << 24`` (``px4_custom_mode``
union: bytes 2 and 3 of the uint32). Main modes: MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4, ACRO 5,
OFFBOARD 6, STABILIZED 7 (RATTITUDE 8 is obsolete); AUTO's sub modes: READY 1, TAKEOFF 2,
LOITER 3 (Hold), MISSION 4, RTL 5, LAND 6 (7 RTGS, 8 FOLLOW_TARGET, 9 PRECLAND are not
emulated). DO_SET_MODE carries the same numbers as param2 (main) and param3 (sub).

The emulated autopilot has no RC input, so only the modes that fly without sticks are
implemented (:data:`IMPLEMENTED`); POSCTL then holds position like AUTO_LOITER does.
"""

from __future__ import annotations

import enum

MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7

SUB_NONE = 0
SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6


class FlightMode(enum.Enum):
    """PX4 modes by PX4's names; the value is ``(main, sub)`` (sub 0 for non-AUTO modes)."""

    MANUAL = (MAIN_MANUAL, SUB_NONE)
    ALTCTL = (MAIN_ALTCTL, SUB_NONE)
    POSCTL = (MAIN_POSCTL, SUB_NONE)
    AUTO_READY = (MAIN_AUTO, SUB_AUTO_READY)
    AUTO_TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
    AUTO_LOITER = (MAIN_AUTO, SUB_AUTO_LOITER)
    AUTO_MISSION = (MAIN_AUTO, SUB_AUTO_MISSION)
    AUTO_RTL = (MAIN_AUTO, SUB_AUTO_RTL)
    AUTO_LAND = (MAIN_AUTO, SUB_AUTO_LAND)
    ACRO = (MAIN_ACRO, SUB_NONE)
    OFFBOARD = (MAIN_OFFBOARD, SUB_NONE)
    STABILIZED = (MAIN_STABILIZED, SUB_NONE)

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode: ``main << 16 | sub << 24``."""
        return encode_custom_mode(self)

    @property
    def implemented(self) -> bool:
        """True if the emulated autopilot can fly this mode (others are refused)."""
        return self in IMPLEMENTED


#: Modes the emulated autopilot flies. The manual ones (MANUAL, ALTCTL, STABILIZED, ACRO) need
#: sticks; AUTO_READY is PX4's idle placeholder that no client selects.
IMPLEMENTED: frozenset[FlightMode] = frozenset({
    FlightMode.POSCTL, FlightMode.AUTO_TAKEOFF, FlightMode.AUTO_LOITER, FlightMode.AUTO_MISSION,
    FlightMode.AUTO_RTL, FlightMode.AUTO_LAND, FlightMode.OFFBOARD,
})

_BY_VALUE = {m.value: m for m in FlightMode}


def encode_custom_mode(mode: FlightMode) -> int:
    """``custom_mode`` (uint32) of ``mode``: ``main << 16 | sub << 24``."""
    main, sub = mode.value
    return (main << 16) | (sub << 24)


def decode_main_sub(main: int, sub: int = SUB_NONE) -> FlightMode:
    """Mode from DO_SET_MODE's (param2 main, param3 sub). For a non-AUTO main mode the sub mode
    is ignored (PX4 does the same); AUTO needs a known sub mode. Unknown → ValueError."""
    main, sub = int(main), int(sub)
    if main != MAIN_AUTO:
        sub = SUB_NONE
    mode = _BY_VALUE.get((main, sub))
    if mode is None:
        raise ValueError(f"unknown PX4 mode main {main}, sub {sub}")
    return mode


def decode_custom_mode(custom_mode: int) -> FlightMode:
    """Inverse of :func:`encode_custom_mode` (the low 16 bits are ignored). Unknown → ValueError."""
    c = int(custom_mode)
    if not 0 <= c <= 0xFFFFFFFF:
        raise ValueError(f"custom_mode {custom_mode!r} is not a uint32")
    return decode_main_sub((c >> 16) & 0xFF, (c >> 24) & 0xFF)
