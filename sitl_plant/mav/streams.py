"""Telemetry stream scheduling per link, with PX4's default rates and SET_MESSAGE_INTERVAL.

PX4 runs each MAVLink instance in a *mode* with its own default stream set; SITL's GCS link
is "normal" (plus 50 Hz position/attitude in SITL), the API/offboard and companion links are
"onboard". ``set_interval`` follows MAV_CMD_SET_MESSAGE_INTERVAL: −1 disables, 0 restores the
default, > 0 sets the interval in µs. Times are simulation seconds (scaled by --speed in real
time), never wall-clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

# MAVLink message ids (common.xml) used in the default sets.
HEARTBEAT, SYS_STATUS, GPS_RAW_INT, ATTITUDE, ATTITUDE_QUATERNION = 0, 1, 24, 30, 31
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, SERVO_OUTPUT_RAW, MISSION_CURRENT = 32, 33, 36, 42
VFR_HUD, HIGHRES_IMU, TIMESYNC, ALTITUDE, BATTERY_STATUS = 74, 105, 111, 141, 147
HOME_POSITION, EXTENDED_SYS_STATE, ACTUATOR_OUTPUT_STATUS = 242, 245, 375
AUTOPILOT_VERSION = 148
ATTITUDE_TARGET = 83

# Hz, per link mode (px4-emulation.md, "PX4 rates").
DEFAULT_RATES_HZ: dict[str, dict[int, float]] = {
    "normal": {
        HEARTBEAT: 1.0, SYS_STATUS: 1.0, EXTENDED_SYS_STATE: 1.0, ATTITUDE: 15.0,
        ATTITUDE_QUATERNION: 10.0, GLOBAL_POSITION_INT: 5.0, LOCAL_POSITION_NED: 1.0,
        GPS_RAW_INT: 5.0, HOME_POSITION: 0.5, BATTERY_STATUS: 0.5, VFR_HUD: 4.0,
        ALTITUDE: 1.0, MISSION_CURRENT: 1.0, SERVO_OUTPUT_RAW: 1.0, ATTITUDE_TARGET: 2.0,
    },
    "onboard": {
        HEARTBEAT: 1.0, SYS_STATUS: 5.0, EXTENDED_SYS_STATE: 5.0, HIGHRES_IMU: 50.0,
        ATTITUDE: 100.0, ATTITUDE_QUATERNION: 50.0, LOCAL_POSITION_NED: 30.0,
        GLOBAL_POSITION_INT: 50.0, GPS_RAW_INT: 5.0, HOME_POSITION: 0.5, BATTERY_STATUS: 0.5,
        VFR_HUD: 4.0, ALTITUDE: 1.0, MISSION_CURRENT: 1.0, SERVO_OUTPUT_RAW: 10.0,
        ACTUATOR_OUTPUT_STATUS: 10.0, ATTITUDE_TARGET: 10.0,
    },
}
# What SITL adds on its GCS link.
SITL_GCS_EXTRA_HZ = {ATTITUDE: 50.0, LOCAL_POSITION_NED: 50.0, GLOBAL_POSITION_INT: 50.0}
MAX_RATE_HZ = 1000.0


@dataclass
class StreamSchedule:
    """Per-link schedule: message id → interval (s) and next due time. Mutable, owned by one
    link of the plant process.

    ``phase_s`` (s, ≥ 0): the default streams start that long after the first :meth:`due`
    call. PX4 runs each MAVLink instance in its own thread, so two instances' streams are
    not in step; a phase keeps two links' streams of one rate off the same control step
    (a stream set by :meth:`set_interval` starts when it is set, as before).

    ``stagger_s`` (s, ≥ 0; the plant passes its control step): the k-th default stream (in
    the table's order) starts ``k · stagger_s`` later still, modulo its own interval, so the
    streams of one link are spread over the control steps instead of all falling due on the
    same ones (PX4's ``MavlinkStream::update`` gives each stream its own first send time
    "which will help spacing them out on the link scheduling"). The rates are unchanged."""

    mode: str
    sitl_extras: bool = False
    phase_s: float = 0.0
    stagger_s: float = 0.0
    _interval_s: dict[int, float] = field(default_factory=dict)
    _next_s: dict[int, float] = field(default_factory=dict)
    _first_s: dict[int, float] = field(default_factory=dict)  # default stream → start offset
    _earliest_s: float = -math.inf  # no message is due before this (due()'s fast path)

    def __post_init__(self) -> None:
        if self.mode not in DEFAULT_RATES_HZ:
            raise ValueError(f"stream mode {self.mode!r}: must be one of "
                             f"{sorted(DEFAULT_RATES_HZ)}")
        for what, v in (("phase", self.phase_s), ("stagger", self.stagger_s)):
            if not (isinstance(v, int | float) and 0.0 <= v < math.inf):
                raise ValueError(f"stream {what} {v!r}: must be a finite number >= 0 s")
        for k, (mid, rate) in enumerate(self.defaults().items()):
            iv = self._interval_s[mid] = 1.0 / rate
            off = math.fmod(k * self.stagger_s, iv)
            if iv - off < 1e-9:  # (k · stagger a whole number of intervals, but for rounding)
                off = 0.0
            self._first_s[mid] = self.phase_s + off

    def defaults(self) -> dict[int, float]:
        rates = dict(DEFAULT_RATES_HZ[self.mode])
        if self.sitl_extras:
            rates.update(SITL_GCS_EXTRA_HZ)
        return rates

    def interval_us(self, msg_id: int) -> int:
        """Current interval as MESSAGE_INTERVAL reports it (−1 = off)."""
        iv = self._interval_s.get(msg_id)
        return -1 if iv is None else round(iv * 1e6)

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics; raises ValueError on a non-finite or
        below-minimum interval (the caller answers DENIED)."""
        if not math.isfinite(interval_us):
            raise ValueError("interval is not finite")
        self._earliest_s = -math.inf
        if interval_us == -1:
            self._interval_s.pop(msg_id, None)
            self._next_s.pop(msg_id, None)
            return
        if interval_us == 0:
            rate = self.defaults().get(msg_id)
            if rate is None:
                self._interval_s.pop(msg_id, None)
                self._next_s.pop(msg_id, None)
                return
            iv = 1.0 / rate
        elif interval_us < 1e6 / MAX_RATE_HZ:
            raise ValueError(f"interval {interval_us:g} µs is below {1e6 / MAX_RATE_HZ:g} µs")
        else:
            iv = interval_us * 1e-6
        self._interval_s[msg_id] = iv
        self._next_s[msg_id] = now_s
        self._earliest_s = -math.inf

    def due(self, now_s: float) -> list[int]:
        """Message ids due at ``now_s``; each one's next time advances by its interval (no
        burst catch-up after a pause)."""
        if now_s + 1e-9 < self._earliest_s:
            return []
        out = []
        earliest = math.inf
        next_s = self._next_s
        for mid, iv in self._interval_s.items():
            nxt = next_s.get(mid)
            if nxt is None:  # (a default stream's first call)
                nxt = next_s[mid] = now_s + self._first_s[mid]
            if now_s + 1e-9 >= nxt:
                out.append(mid)
                nxt += iv
                if nxt <= now_s:
                    nxt = now_s + iv
                next_s[mid] = nxt
            if nxt < earliest:
                earliest = nxt
        self._earliest_s = earliest
        return out
