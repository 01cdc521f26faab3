"""MAVLink framing over a :class:`~mavlink_bridge.transport.Transport`, with pymavlink.

:class:`MavConnection` encodes with one pymavlink ``MAVLink`` object (its sequence number,
``srcSystem``/``srcComponent`` and signing state) and decodes every frame with that object's
``decode``. Meaning (heartbeats, commands, missions) is for the layers above.

Framing. pymavlink's stream parser (``parse_char``) keeps one buffer per ``MAVLink`` object
and, on a bad CRC, throws away the whole candidate frame — so a truncated frame swallows the
start of the valid frame behind it, and its unknown-id frames are accepted without any
check. Here each peer has its own buffer (two peers' streams are never interleaved), candidate
frames are delimited from the three header bytes pymavlink reads too (magic, payload length,
signed flag) and handed to ``MAVLink.decode``, which checks length, CRC (with CRC_EXTRA) and
signature and unpacks the payload. After a rejected candidate the parser resynchronises on
the first magic byte inside it at which a valid frame starts; if there is none, the
candidate was one whole corrupted frame and is skipped as such (in a stream, the decision
waits until every candidate inside it is complete: at most one frame length, 280 bytes).
So every valid frame after noise, a truncated frame or a CRC error is recovered, and each
injected fault is counted once. In a stream, an incomplete candidate with a complete valid
frame inside it is taken for noise at once, so a false start never delays the frames behind
it (the price: a frame whose payload embeds a whole valid frame, as a tunnel might, is lost).

A frame with an id the dialect lacks carries no checkable CRC: it is accepted as
``UNKNOWN_<id>`` only when the next byte is a magic byte (or the data ends) and no valid frame
starts inside it, and delivered only with ``accept_unknown=True`` (a router forwards them).

Datagram transports (UDP, memory) carry whole frames: a frame cut by the end of a datagram is
counted as truncated, never completed from the next datagram. Stream transports (TCP,
serial) keep the incomplete tail for the next read.

Signing (``signing=``, a :class:`~mavlink_bridge.signing.SigningConfig`): every frame sent
is signed (MAVLink 2; ``force_mavlink1`` frames cannot be); a received frame with a wrong
signature is rejected, an unsigned one too when the config requires signing (unless its id is
in ``allow_unsigned``), and a validly signed one whose timestamp is not newer than the last of
its stream (link id, system id, component id) is a replay and dropped. The checks are made
here, not by pymavlink's ``check_signature``, which records a stream's timestamp *before*
checking the signature (so one forged frame with a far-future timestamp would make every
genuine frame after it look replayed). Rejections are counted by reason in
``stats.signing`` (each frame once) and, for bad signatures and unsigned frames, also in
``stats.signature_errors``. Without a config, ``connection.mav.signing`` is pymavlink's own
``MAVLinkSigning`` and works as in pymavlink (``secret_key`` set: ``decode`` checks).

``allow_sources`` (:class:`~mavlink_bridge.signing.SourceAllowList`): commands from system
ids not on the list are dropped before delivery and counted in ``stats.filtered`` (by id).
"""

from __future__ import annotations

import atexit
import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import common as _common

from companion.frozen import builder
from companion.params import ConfigError
from mavlink_bridge.signing import (
    NEW_STREAM_WINDOW,
    SigningConfig,
    SigningStats,
    SourceAllowList,
    signing_timestamp,
)
from mavlink_bridge.transport import Peer, Transport

MavMessage = Any  # a pymavlink MAVLink_message of the connection's dialect

_V1 = _common.PROTOCOL_MARKER_V1
_V2 = _common.PROTOCOL_MARKER_V2
_HEADER_V1 = _common.HEADER_LEN_V1
_HEADER_V2 = _common.HEADER_LEN_V2
_SIGNATURE_LEN = _common.MAVLINK_SIGNATURE_BLOCK_LEN
_SIGNED = _common.MAVLINK_IFLAG_SIGNED
_CRC_LEN = 2
_REORDER_WINDOW = 128  # a sequence number up to this far behind the newest is "late", not new

# reasons a candidate frame is rejected
_BAD, _CRC, _SIGNATURE, _UNSIGNED = 1, 2, 3, 4
# _resync results that are not an index
_NONE, _WAIT = -1, -2


@dataclass(frozen=True, slots=True)
class ReceivedMessage:
    """One decoded message: the pymavlink object, who sent it, when, and its exact bytes.

    ``time_s`` is the connection clock (monotonic seconds) at the poll that received it;
    ``raw`` is the whole frame as received (MAVLink 1 or 2, signature included), e.g. for a
    router to forward untouched.
    """

    msg: MavMessage
    peer: Peer
    time_s: float
    raw: bytes

    @property
    def name(self) -> str:
        """Message name, e.g. ``"HEARTBEAT"`` (``"UNKNOWN_<id>"`` for unknown ids)."""
        return self.msg.get_type()

    @property
    def system_id(self) -> int:
        return self.msg.get_srcSystem()

    @property
    def component_id(self) -> int:
        return self.msg.get_srcComponent()


_received = builder(ReceivedMessage)  # every frame: without the frozen __init__'s cost


@dataclass(slots=True)
class SourceStats:
    """Sequence accounting for one (peer, system id, component id) source.

    ``lost`` counts sequence numbers skipped, minus those that later arrived late
    (``out_of_order``); ``duplicates`` are sequence numbers seen twice within the window.
    """

    received: int = 0
    lost: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    last_seq: int = -1
    _seen: int = field(default=0, repr=False)  # bit k: seq last_seq - k was received

    @property
    def loss_ratio(self) -> float:
        """lost / (received + lost), 0 before anything arrived."""
        total = self.received + self.lost
        return self.lost / total if total else 0.0

    def update(self, seq: int) -> None:
        self.received += 1
        if self.last_seq < 0:
            self.last_seq, self._seen = seq, 1
            return
        ahead = (seq - self.last_seq) & 0xFF
        if ahead == 0:
            self.duplicates += 1
        elif ahead < 256 - _REORDER_WINDOW:
            self.lost += ahead - 1
            self._seen = ((self._seen << ahead) | 1) & ((1 << _REORDER_WINDOW) - 1)
            self.last_seq = seq
        else:
            behind = 256 - ahead
            bit = 1 << behind
            if self._seen & bit:
                self.duplicates += 1
            else:
                self._seen |= bit
                self.out_of_order += 1
                self.lost = max(self.lost - 1, 0)


@dataclass(slots=True)
class ConnectionStats:
    """Live counters of one connection (mutated in place).

    Every received byte ends up in a delivered frame, in ``bytes_discarded`` or (streams only)
    in a peer's pending buffer. Each rejected candidate frame is one event in ``crc_errors``,
    ``bad_frames`` (truncated, bad length or flags, or a false start in noise) or
    ``signature_errors``; ``unknown_ids`` counts well-formed frames with an id the dialect
    lacks (discarded unless ``accept_unknown``). ``signing``: signing counters by reason
    (replays are valid frames, dropped at delivery); ``filtered``: frames dropped by the
    source allow-list, by system id.
    """

    messages_in: Counter[str] = field(default_factory=Counter)
    messages_out: Counter[str] = field(default_factory=Counter)
    bytes_discarded: int = 0
    bad_frames: int = 0
    crc_errors: int = 0
    signature_errors: int = 0
    unknown_ids: int = 0
    sources: dict[tuple[Peer, int, int], SourceStats] = field(default_factory=dict)
    signing: SigningStats = field(default_factory=SigningStats)
    filtered: Counter[int] = field(default_factory=Counter)

    @property
    def received(self) -> int:
        """Messages delivered."""
        return sum(self.messages_in.values())

    @property
    def sent(self) -> int:
        return sum(self.messages_out.values())

    def loss_ratio(self, system_id: int | None = None, component_id: int | None = None) -> float:
        """Estimated loss over the sources matching the ids given (None = any)."""
        lost = received = 0
        for (_, sys_id, comp_id), src in self.sources.items():
            if system_id is not None and sys_id != system_id:
                continue
            if component_id is not None and comp_id != component_id:
                continue
            lost += src.lost
            received += src.received
        return lost / (lost + received) if lost + received else 0.0


def _check_dialect(dialect: ModuleType) -> None:
    for name in ("MAVLink", "MAVError", "MAVLink_unknown"):
        if not hasattr(dialect, name):
            raise ConfigError(f"dialect {dialect.__name__}: not a pymavlink dialect (no {name})")
    if getattr(dialect, "WIRE_PROTOCOL_VERSION", "") != "2.0":
        raise ConfigError(
            f"dialect {dialect.__name__}: needs a pymavlink.dialects.v20 module (MAVLink 2), "
            f"got wire protocol {getattr(dialect, 'WIRE_PROTOCOL_VERSION', '?')}"
        )


def _check_id(name: str, value: int) -> None:
    if not (isinstance(value, int) and 0 <= value <= 255):
        raise ConfigError(f"MavConnection: {name} = {value!r} must be an integer in [0, 255]")


def encode(
    msg: MavMessage,
    *,
    system_id: int = 1,
    component_id: int = 1,
    seq: int = 0,
    dialect: ModuleType = _common,
    force_mavlink1: bool = False,
) -> bytes:
    """The wire bytes of ``msg`` packed by pymavlink with the given header (for tests, tools)."""
    mav = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.seq = seq & 0xFF
    return bytes(msg.pack(mav, force_mavlink1=force_mavlink1))


def _next_magic(buf: bytearray, start: int, stop: int) -> int:
    """Index of the first MAVLink 1 or 2 start byte in buf[start:stop], else ``stop``."""
    a = buf.find(_V2, start, stop)
    b = buf.find(_V1, start, stop)
    if a < 0:
        return stop if b < 0 else b
    return a if b < 0 or a < b else b


def _frame_len(buf: bytearray, i: int, n: int) -> int | None:
    """Length of the frame starting with a magic byte at ``i``, None while the header is short."""
    if buf[i] == _V2:
        if n - i < 3:
            return None
        sig = _SIGNATURE_LEN if buf[i + 2] & _SIGNED else 0
        return _HEADER_V2 + buf[i + 1] + _CRC_LEN + sig
    if n - i < 2:
        return None
    return _HEADER_V1 + buf[i + 1] + _CRC_LEN


TIMING_ENV = "NDOB_TIMING_DIR"


class TimingLog:
    """Off-by-default measurement aid (benchmarks/realtime_loop.py): CSV rows of
    CLOCK_MONOTONIC wall times, comparable across processes of one machine. Made by
    :func:`timing_log` only when the environment variable ``NDOB_TIMING_DIR`` names a folder."""

    def __init__(self, path: str) -> None:
        self._fh = open(path, "w", encoding="utf-8")  # noqa: SIM115 - closed at exit
        atexit.register(self._fh.close)

    def row(self, *values: object) -> None:
        self._fh.write(",".join(map(str, values)) + "\n")


def timing_log(name: str) -> TimingLog | None:
    """``$NDOB_TIMING_DIR/<name>_timing.csv`` if that variable is set, else None."""
    folder = os.environ.get(TIMING_ENV)
    return TimingLog(os.path.join(folder, f"{name}_timing.csv")) if folder else None


BATCH_BYTES = 1400  # a UDP payload that no Ethernet path fragments (1500-byte MTU)


def write_batches(transport: Transport, frames: list[tuple[Peer | None, bytes]]) -> None:
    """Write ``frames`` ((peer or None = every peer, frame) in order) to ``transport``,
    consecutive frames for one destination joined into writes of at most BATCH_BYTES."""
    k, n = 0, len(frames)
    while k < n:
        peer, data = frames[k]
        k += 1
        if k < n and frames[k][0] == peer and len(data) + len(frames[k][1]) <= BATCH_BYTES:
            parts, size = [data], len(data)
            while k < n and frames[k][0] == peer and size + len(frames[k][1]) <= BATCH_BYTES:
                parts.append(frames[k][1])
                size += len(frames[k][1])
                k += 1
            data = b"".join(parts)
        if peer is None:
            transport.send(data)
        else:
            transport.send_to(data, peer)


class MavConnection:
    """MAVLink messages over a transport: encode and send, receive and decode.

    ``system_id``/``component_id`` (0..255) go into every frame sent (PX4's autopilot is 1/1,
    MAVSDK 245/190, QGroundControl 255/190). ``dialect`` is a ``pymavlink.dialects.v20``
    module (``common`` by default; ``all`` or ``development`` for more ids). ``clock`` stamps
    received messages (monotonic seconds). The sequence number is one counter for the link,
    as in pymavlink: a peer reached with :meth:`send_to` only makes the others see a gap.
    Not thread-safe: one loop owns a connection and its transport.

    ``signing`` / ``allow_sources``: see the module docstring; ``signing_clock`` is the Unix
    time (s) the signing timestamps come from (wall clock: timestamps must keep increasing
    across restarts, so never a simulation clock that restarts at 0); ``log`` receives a line
    for the first signing or allow-list rejection of each kind per source, then every 1000th.
    """

    def __init__(
        self,
        transport: Transport,
        *,
        system_id: int,
        component_id: int,
        dialect: ModuleType = _common,
        clock: Callable[[], float] = time.monotonic,
        accept_unknown: bool = False,
        signing: SigningConfig | None = None,
        allow_sources: SourceAllowList | None = None,
        signing_clock: Callable[[], float] = time.time,
        log: Callable[[str], None] | None = None,
    ) -> None:
        _check_dialect(dialect)
        _check_id("system_id", system_id)
        _check_id("component_id", component_id)
        self.transport = transport
        self.dialect = dialect
        self.accept_unknown = accept_unknown
        self.stats = ConnectionStats()
        self._clock = clock
        # file=None: pymavlink's MAVLink.send (which writes to it) is never used, only pack
        self._mav = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav_error = dialect.MAVError
        self._unknown = dialect.MAVLink_unknown
        self._streams: dict[Peer, bytearray] = {}  # stream transports: pending bytes per peer
        self.signing = signing
        self.allow_sources = allow_sources
        self._signing_clock = signing_clock
        self._log = log
        self._rejects: Counter[tuple[str, int]] = Counter()  # (reason, sysid): for the log
        self._sign_streams: dict[tuple[int, int, int], int] = {}  # last timestamp per stream
        self._rx = self._mav  # decoder: pymavlink's own signing checks unless we make them
        self._held: list[tuple[Peer | None, bytes]] | None = None  # frames between hold/flush
        self._hold_depth = 0
        if signing is not None:
            self._rx = dialect.MAVLink(None)  # no key: it only skips the signature block
            sg = self._mav.signing
            sg.secret_key, sg.link_id, sg.sign_outgoing = signing.key, signing.link_id, True
            sg.timestamp = signing_timestamp(signing_clock())

    @property
    def mav(self) -> Any:
        """The pymavlink ``MAVLink`` object: ``*_encode`` factories, ``seq``, ``signing``."""
        return self._mav

    @property
    def system_id(self) -> int:
        return self._mav.srcSystem

    @property
    def component_id(self) -> int:
        return self._mav.srcComponent

    # -- sending -------------------------------------------------------------------------
    def encode(self, msg: MavMessage, *, force_mavlink1: bool = False) -> bytes:
        """Pack ``msg`` with this connection's ids and next sequence number (consumes it)."""
        mav = self._mav
        if self.signing is not None and not force_mavlink1:
            now = signing_timestamp(self._signing_clock())
            if now > mav.signing.timestamp:  # else keep counting up from the last one sent
                mav.signing.timestamp = now
            self.stats.signing.signed_out += 1
        data = msg.pack(mav, force_mavlink1=force_mavlink1)
        mav.seq = (mav.seq + 1) & 0xFF
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(data)
        self.stats.messages_out[msg.get_type()] += 1
        return data

    def send(self, msg: MavMessage, *, force_mavlink1: bool = False) -> bytes:
        """Encode ``msg`` and write it to every peer of the transport; return the frame."""
        data = self.encode(msg, force_mavlink1=force_mavlink1)
        if self._held is None:
            self.transport.send(data)
        else:
            self._held.append((None, data))
        return data

    def send_to(self, msg: MavMessage, peer: Peer, *, force_mavlink1: bool = False) -> bytes:
        """Encode ``msg`` and write it to one peer; return the frame."""
        data = self.encode(msg, force_mavlink1=force_mavlink1)
        if self._held is None:
            self.transport.send_to(data, peer)
        else:
            self._held.append((peer, data))
        return data

    def hold(self) -> None:
        """Collect what is sent from now on until the matching :meth:`flush` (frames are
        encoded, and their sequence numbers taken, at once). Calls nest: only the outermost
        flush writes."""
        if self._held is None:
            self._held = []
        self._hold_depth += 1

    def flush(self) -> None:
        """End a :meth:`hold`; the outermost one writes the frames collected, in order.
        Consecutive frames for the same destination go out as one write: one datagram of
        several frames (at most :data:`BATCH_BYTES`), as PX4 packs its UDP telemetry — on
        loopback each send wakes the receiver, the largest cost of a lockstep chain."""
        if self._hold_depth > 1:
            self._hold_depth -= 1
            return
        self._hold_depth = 0
        held, self._held = self._held, None
        if held:
            write_batches(self.transport, held)

    # -- receiving -----------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.0) -> list[ReceivedMessage]:
        """Read what the transport has (waiting up to ``timeout_s`` for it) and decode it.

        Returns the valid messages in arrival order; everything else is counted in ``stats``.
        """
        chunks = self.transport.recv(timeout_s)
        if not chunks:
            return []
        now = self._clock()
        out: list[ReceivedMessage] = []
        if self.transport.datagram:
            for data, peer in chunks:
                self._parse(bytearray(data), True, peer, now, out)
            return out
        streams = self._streams
        for data, peer in chunks:
            buf = streams.get(peer)
            if buf is None:
                buf = streams[peer] = bytearray(data)
            else:
                buf += data
            used = self._parse(buf, False, peer, now, out)
            del buf[:used]
        if len(streams) > len(self.transport.peers):
            self._forget_departed()
        return out

    def feed(
        self, data: bytes, peer: Peer = "feed", *, datagram: bool = True
    ) -> list[ReceivedMessage]:
        """Decode ``data`` as if received from ``peer`` (tests, log replay); no transport I/O.

        ``datagram=False`` treats successive calls for one peer as a byte stream.
        """
        out: list[ReceivedMessage] = []
        now = self._clock()
        if datagram:
            self._parse(bytearray(data), True, peer, now, out)
            return out
        buf = self._streams.setdefault(peer, bytearray())
        buf += data
        used = self._parse(buf, False, peer, now, out)
        del buf[:used]
        return out

    def pending_bytes(self) -> int:
        """Bytes held in stream buffers waiting for the rest of a frame."""
        return sum(len(b) for b in self._streams.values())

    def _forget_departed(self) -> None:
        live = set(self.transport.peers)
        for peer in [p for p in self._streams if p not in live]:
            self.stats.bytes_discarded += len(self._streams.pop(peer))

    def _decode(self, buf: bytearray, i: int, flen: int) -> tuple[MavMessage | None, int]:
        """(message, 0) if buf[i:i+flen] decodes, else (None, reason)."""
        if buf[i] == _V2 and buf[i + 2] & ~_SIGNED:
            return None, _BAD  # an incompatibility flag we do not implement
        try:
            msg = self._rx.decode(buf[i : i + flen])
            if self.signing is None:
                return msg, 0
            return self._check_signed(msg, buf, i, flen)
        except self._mav_error as exc:
            text = str(exc)
            if "CRC" in text:
                return None, _CRC
            if "signature" in text:
                return None, _SIGNATURE
            return None, _BAD
        except Exception:  # noqa: BLE001 - hostile bytes must never crash the link
            return None, _BAD

    def _check_signed(
        self, msg: MavMessage, buf: bytearray, i: int, flen: int
    ) -> tuple[MavMessage | None, int]:
        """Stateless signing checks of a decoded frame (the replay check is at delivery)."""
        cfg = self.signing
        assert cfg is not None
        if buf[i] == _V2 and buf[i + 2] & _SIGNED:
            end = i + flen
            if cfg.signature(buf[i : end - 6]) != buf[end - 6 : end]:
                return None, _SIGNATURE
            return msg, 0
        if cfg.require and msg.get_msgId() not in cfg.allow_unsigned:
            return None, _UNSIGNED
        return msg, 0

    def _reject(self, reason: str, sysid: int, detail: str) -> None:
        n = self._rejects[reason, sysid] = self._rejects[reason, sysid] + 1
        if self._log is not None and (n == 1 or n % 1000 == 0):
            self._log(f"mavlink: {reason} from system {sysid} dropped ({detail}; {n} so far)")

    def _resync(
        self, buf: bytearray, lo: int, hi: int, n: int, final: bool
    ) -> tuple[int, MavMessage | None, int]:
        """Where to resume after a rejected candidate spanning buf[lo - 1:hi].

        Returns (index, message, length) of the first magic byte in buf[lo:hi] at which a
        valid known frame starts; else (_WAIT, None, 0) if, in a stream, some candidate there
        is still incomplete (decide when it is complete); else (_NONE, None, 0).
        """
        unknown = self._unknown
        incomplete = False
        p = _next_magic(buf, lo, hi)
        while p < hi:
            flen = _frame_len(buf, p, n)
            if flen is None or p + flen > n:
                incomplete = True
            else:
                msg, _ = self._decode(buf, p, flen)
                if msg is not None and not isinstance(msg, unknown):
                    return p, msg, flen
            p = _next_magic(buf, p + 1, hi)
        return (_WAIT if incomplete and not final else _NONE), None, 0

    def _parse(
        self, buf: bytearray, final: bool, peer: Peer, now: float, out: list[ReceivedMessage]
    ) -> int:
        """Decode the frames in ``buf`` into ``out``; return the number of bytes consumed.

        ``final``: no more bytes will follow (a datagram), so an incomplete frame is bad;
        otherwise (a stream) parsing stops where more bytes are needed to decide.
        """
        stats = self.stats
        unknown = self._unknown
        n = len(buf)
        i = 0
        cached: tuple[int, MavMessage | None, int] = (_NONE, None, 0)  # from the last _resync
        while i < n:
            c = buf[i]
            if c != _V2 and c != _V1:
                j = _next_magic(buf, i + 1, n)
                stats.bytes_discarded += j - i
                i = j
                continue
            if cached[0] == i and cached[1] is not None:
                msg, flen, reason = cached[1], cached[2], 0
            else:
                flen_or_none = _frame_len(buf, i, n)
                if flen_or_none is None or i + flen_or_none > n:
                    if final:
                        msg, flen, reason = None, n - i, _BAD  # cut by the datagram's end
                    else:
                        # a complete valid frame inside means this start is noise: do not
                        # hold that frame back until the false length has arrived
                        cached = self._resync(buf, i + 1, n, n, True)
                        if cached[0] < 0:
                            break  # wait for the rest of the frame
                        stats.bad_frames += 1
                        stats.bytes_discarded += cached[0] - i
                        i = cached[0]
                        continue
                else:
                    flen = flen_or_none
                    msg, reason = self._decode(buf, i, flen)
            end = i + flen
            inner: tuple[int, MavMessage | None, int] | None = None
            if msg is not None and isinstance(msg, unknown):
                # no CRC to check: believe it only if it ends where a frame could begin and
                # no valid frame starts inside it
                if end == n and not final:
                    break  # the next byte decides
                inner = self._resync(buf, i + 1, end, n, final)
                if inner[0] == _WAIT:
                    break
                if inner[0] == _NONE and (end == n or buf[end] == _V2 or buf[end] == _V1):
                    stats.unknown_ids += 1
                    if not self.accept_unknown:
                        stats.bytes_discarded += flen
                        i = end
                        continue
                else:
                    msg, reason = None, _BAD
            if msg is not None:
                self._deliver(msg, buf, i, end, peer, now, out)
                i = end
                continue
            cached = inner if inner is not None else self._resync(buf, i + 1, end, n, final)
            p = cached[0]
            if p == _WAIT:
                break  # count this candidate once, when the bytes inside it are complete
            if p == _NONE:  # one whole corrupted frame
                if reason == _CRC:
                    stats.crc_errors += 1
                elif reason == _SIGNATURE or reason == _UNSIGNED:
                    stats.signature_errors += 1
                    sysid = buf[i + 5] if buf[i] == _V2 else buf[i + 3]
                    if reason == _SIGNATURE:
                        stats.signing.bad_signature += 1
                        self._reject("bad signature", sysid, "wrong key or altered frame")
                    else:
                        stats.signing.unsigned += 1
                        self._reject("unsigned frame", sysid, "signing is required")
                else:
                    stats.bad_frames += 1
                stats.bytes_discarded += flen
                i = end
            else:  # a truncated frame or a false start: resume at the frame inside it
                stats.bad_frames += 1
                stats.bytes_discarded += p - i
                i = p
        return i

    def _deliver(
        self,
        msg: MavMessage,
        buf: bytearray,
        i: int,
        end: int,
        peer: Peer,
        now: float,
        out: list[ReceivedMessage],
    ) -> None:
        header = msg.get_header()
        if self.signing is not None or self.allow_sources is not None:
            if not self._admit(msg, buf, i, end):
                self.stats.bytes_discarded += end - i
                return
        key = (peer, header.srcSystem, header.srcComponent)
        src = self.stats.sources.get(key)
        if src is None:
            src = self.stats.sources[key] = SourceStats()
        src.update(header.seq)
        self.stats.messages_in[msg.get_type()] += 1
        out.append(_received(msg, peer, now, bytes(buf[i:end])))

    def _admit(self, msg: MavMessage, buf: bytearray, i: int, end: int) -> bool:
        """Replay check of a signed frame (records its timestamp), then the allow-list."""
        stats = self.stats
        v2 = buf[i] == _V2
        # ids from the frame itself: pymavlink leaves them 0 in an unknown-id message's header
        sysid = buf[i + 5] if v2 else buf[i + 3]
        if self.signing is not None:
            if v2 and buf[i + 2] & _SIGNED:
                link_id = buf[end - 13]
                ts = int.from_bytes(buf[end - 12 : end - 6], "little")
                stream = (link_id, sysid, buf[i + 6])
                last = self._sign_streams.get(stream)
                own = self._mav.signing
                if (ts <= last) if last is not None else (ts + NEW_STREAM_WINDOW < own.timestamp):
                    stats.signing.replayed += 1
                    self._reject("replayed frame", sysid, f"link {link_id} timestamp {ts} "
                                 + (f"not after {last}" if last is not None else "too old"))
                    return False
                self._sign_streams[stream] = ts
                if ts > own.timestamp:
                    own.timestamp = ts  # as pymavlink: never sign with an older timestamp
                stats.signing.signed_in += 1
                msg._signed, msg._link_id = True, link_id  # as pymavlink's decode marks it
            else:
                stats.signing.unsigned_in += 1
        allow = self.allow_sources
        if allow is not None and not allow.admits(msg.get_msgId(), sysid):
            stats.filtered[sysid] += 1
            self._reject("command", sysid, f"{msg.get_type()}: system id not on the allow-list")
            return False
        return True
