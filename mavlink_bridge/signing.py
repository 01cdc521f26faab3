"""MAVLink 2 message signing configuration and a source-system allow-list for commands.

Signing (MAVLink 2 spec, "Message Signing"): a signed frame carries a 13-byte block after its
CRC — ``link_id`` (1 byte), a 48-bit ``timestamp`` in 10 µs units since 2015-01-01 00:00 UTC
and the first 6 bytes of ``SHA-256(secret_key + frame[:-6])``. The receiver checks the hash
with its copy of the key and, per stream ``(link_id, system id, component id)``, that
timestamps only increase (a replayed frame repeats an old timestamp); a stream it has not seen
yet must not be more than one minute behind its own clock.

:class:`SigningConfig` holds the key and the policy; :class:`~mavlink_bridge.connection.
MavConnection` applies it (``signing=``). The key is read only from a file or an environment
variable (never a command-line literal, which ``ps`` and shell history would show); see
:func:`load_key` for the formats. :class:`SourceAllowList` restricts which system ids may
send commands (``allow_sources=`` of MavConnection).

Counters live in the connection's statistics (:class:`SigningStats`,
``ConnectionStats.filtered``).
"""

from __future__ import annotations

import binascii
import hashlib
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as _common

from companion.params import ConfigError

KEY_LEN = 32
SIGNATURE_LEN = 6
SIGNATURE_BLOCK_LEN = 13  # link_id (1) + timestamp (6) + signature (6)
#: Unix time of the MAVLink signing epoch, 2015-01-01 00:00:00 UTC
SIGNING_EPOCH_UNIX_S = 1_420_070_400
#: a new stream may start at most this far behind our own timestamp (10 µs units: 60 s)
NEW_STREAM_WINDOW = 6_000_000
_TS_MAX = (1 << 48) - 1

#: messages that change the vehicle's behaviour: what :class:`SourceAllowList` filters by
#: default (heartbeats, telemetry and read requests from anyone still get through)
COMMAND_MESSAGE_IDS: frozenset[int] = frozenset({
    _common.MAVLINK_MSG_ID_COMMAND_LONG,
    _common.MAVLINK_MSG_ID_COMMAND_INT,
    _common.MAVLINK_MSG_ID_SET_MODE,
    _common.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    _common.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
    _common.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
    _common.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
    _common.MAVLINK_MSG_ID_MANUAL_CONTROL,
    _common.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE,
    _common.MAVLINK_MSG_ID_PARAM_SET,
    _common.MAVLINK_MSG_ID_MISSION_COUNT,
    _common.MAVLINK_MSG_ID_MISSION_ITEM,
    _common.MAVLINK_MSG_ID_MISSION_ITEM_INT,
    _common.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
    _common.MAVLINK_MSG_ID_MISSION_SET_CURRENT,
    _common.MAVLINK_MSG_ID_MISSION_WRITE_PARTIAL_LIST,
    _common.MAVLINK_MSG_ID_SET_HOME_POSITION,
    _common.MAVLINK_MSG_ID_SET_GPS_GLOBAL_ORIGIN,
    _common.MAVLINK_MSG_ID_SETUP_SIGNING,
})


def signing_timestamp(unix_s: float) -> int:
    """The MAVLink signing timestamp (10 µs units since 2015-01-01 UTC) of a Unix time (s)."""
    return min(max(int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000), 0), _TS_MAX)


def parse_key(data: bytes, source: str) -> bytes:
    """The 32-byte key in ``data``: exactly 32 raw bytes, or 64 hex digits (surrounding
    whitespace and a ``0x`` prefix allowed). ConfigError naming ``source`` otherwise, or for the
    all-zero key (which means "signing off" in MAVLink's SETUP_SIGNING)."""
    if len(data) == KEY_LEN:
        key = bytes(data)
    else:
        text = data.strip()
        if text[:2] in (b"0x", b"0X"):
            text = text[2:]
        if len(text) != 2 * KEY_LEN:
            raise ConfigError(f"{source}: signing key must be {KEY_LEN} raw bytes or "
                              f"{2 * KEY_LEN} hex digits, got {len(data)} bytes")
        try:
            key = binascii.unhexlify(text)
        except (binascii.Error, ValueError):
            raise ConfigError(f"{source}: signing key is {2 * KEY_LEN} characters but not "
                              "hexadecimal") from None
    if key == bytes(KEY_LEN):
        raise ConfigError(f"{source}: signing key is all zeros (that disables signing)")
    return key


def load_key(*, path: str | os.PathLike[str] | None = None, env: str | None = None,
             environ: Mapping[str, str] | None = None) -> bytes:
    """Read the key from the file ``path`` (raw or hex) or the environment variable ``env``
    (hex), exactly one of them. ``environ`` replaces ``os.environ`` (tests)."""
    if (path is None) == (env is None):
        raise ConfigError("signing key: give exactly one of a key file or an environment "
                          "variable name")
    if path is not None:
        p = Path(path)
        try:
            data = p.read_bytes()
        except OSError as exc:
            raise ConfigError(f"signing key file {p}: cannot read ({exc.strerror})") from None
        return parse_key(data, f"signing key file {p}")
    assert env is not None
    values = os.environ if environ is None else environ
    if env not in values:
        raise ConfigError(f"signing key: environment variable {env} is not set")
    return parse_key(values[env].encode("utf-8", "replace"), f"environment variable {env}")


def _check_ids(name: str, ids: Iterable[int], hi: int) -> frozenset[int]:
    out = frozenset(ids)
    for v in out:
        if not (isinstance(v, int) and 0 <= v <= hi):
            raise ConfigError(f"{name}: {v!r} must be an integer in [0, {hi}]")
    return out


@dataclass(frozen=True, slots=True)
class SigningConfig:
    """Signing of one connection.

    ``key``: 32 bytes (never printed: ``repr`` hides it); ``link_id`` (0..255) goes into every
    signed frame sent; ``require``: reject unsigned frames (else they are accepted; a frame
    with a *wrong* signature is rejected either way); ``allow_unsigned``: message ids accepted
    unsigned even when ``require`` (e.g. RADIO_STATUS, 109, which radios inject);
    ``source``: where the key came from, for messages. Build with :meth:`from_file` or
    :meth:`from_env`.
    """

    key: bytes = field(repr=False)
    link_id: int = 0
    require: bool = True
    allow_unsigned: frozenset[int] = frozenset()
    source: str = ""

    def __post_init__(self) -> None:
        where = self.source or "SigningConfig"
        if not isinstance(self.key, bytes) or len(self.key) != KEY_LEN:
            raise ConfigError(f"{where}: key must be {KEY_LEN} bytes")
        if self.key == bytes(KEY_LEN):
            raise ConfigError(f"{where}: key is all zeros (that disables signing)")
        if not (isinstance(self.link_id, int) and 0 <= self.link_id <= 255):
            raise ConfigError(f"{where}: link_id = {self.link_id!r} must be in [0, 255]")
        object.__setattr__(self, "allow_unsigned",
                           _check_ids(f"{where}: allow_unsigned", self.allow_unsigned, 0xFFFFFF))

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], *, link_id: int = 0, require: bool = True,
                  allow_unsigned: Iterable[int] = ()) -> SigningConfig:
        """Key from a file: 32 raw bytes or 64 hex digits."""
        return cls(load_key(path=path), link_id, require, frozenset(allow_unsigned),
                   f"key file {path}")

    @classmethod
    def from_env(cls, name: str, *, link_id: int = 0, require: bool = True,
                 allow_unsigned: Iterable[int] = (),
                 environ: Mapping[str, str] | None = None) -> SigningConfig:
        """Key from the environment variable ``name``: 64 hex digits."""
        return cls(load_key(env=name, environ=environ), link_id, require,
                   frozenset(allow_unsigned), f"environment variable {name}")

    def signature(self, frame_without_signature: bytes | bytearray | memoryview) -> bytes:
        """The 6 signature bytes of a frame (everything up to and including the timestamp)."""
        return hashlib.sha256(self.key + bytes(frame_without_signature)).digest()[:SIGNATURE_LEN]


@dataclass(frozen=True, slots=True)
class SourceAllowList:
    """Which source system ids may send ``message_ids`` (default: the commands,
    :data:`COMMAND_MESSAGE_IDS`; ``None`` = every message). Frames that fail are dropped by
    the connection and counted per system id in ``ConnectionStats.filtered``."""

    system_ids: frozenset[int]
    message_ids: frozenset[int] | None = COMMAND_MESSAGE_IDS

    def __post_init__(self) -> None:
        ids = _check_ids("SourceAllowList.system_ids", self.system_ids, 255)
        if not ids:
            raise ConfigError("SourceAllowList.system_ids: empty (nobody could command)")
        object.__setattr__(self, "system_ids", ids)
        if self.message_ids is not None:
            object.__setattr__(self, "message_ids", _check_ids(
                "SourceAllowList.message_ids", self.message_ids, 0xFFFFFF))

    @classmethod
    def parse(cls, text: str, source: str = "allow-list") -> SourceAllowList:
        """From ``"1,245,255"`` (commas or spaces); ConfigError naming ``source``."""
        try:
            ids = frozenset(int(t) for t in text.replace(",", " ").split())
        except ValueError:
            raise ConfigError(f"{source}: {text!r} must be system ids (0..255) separated by "
                              "commas") from None
        try:
            return cls(ids)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    def admits(self, msg_id: int, system_id: int) -> bool:
        """True if a message ``msg_id`` from ``system_id`` may pass."""
        if self.message_ids is not None and msg_id not in self.message_ids:
            return True
        return system_id in self.system_ids


@dataclass(slots=True)
class SigningStats:
    """Signing counters of one connection (mutated in place). Rejections by reason:
    ``unsigned`` (unsigned while required), ``bad_signature`` (wrong key or altered frame),
    ``replayed`` (timestamp not newer than the stream's last, or a new stream more than a
    minute old)."""

    signed_out: int = 0
    signed_in: int = 0  # accepted with a valid signature
    unsigned_in: int = 0  # accepted without one (not required, or an allow_unsigned id)
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0

    @property
    def rejected(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed
