"""A MAVLink router in the manner of mavlink-router: one autopilot link shared by many clients.

:class:`Router` forwards every valid frame it receives on one link to the other links,
byte for byte (``ReceivedMessage.raw``: sequence numbers, signatures and unknown message ids
survive), following MAVLink's routing rules (https://mavlink.io/en/guide/routing.html):

* Learning: each frame's source (system id, component id) is recorded as living behind the
  link — and the peer on it — it came from.
* A frame without target fields, or with ``target_system`` 0, is a broadcast: it goes to every
  other link, except links where its own source was seen (they have it already: that is what
  breaks loops when one system is reachable over two links).
* A frame targeted at a known system goes only to the links where the target
  (``target_system``, ``target_component``) was seen, to the peer it was seen from; with
  ``target_component`` 0, or a component not seen yet, to the links where the system was seen.
* A frame targeted at a system never seen is flooded to all other links
  (``unknown_target="flood"``, the default: a command sent before the autopilot's first
  heartbeat still reaches it) or dropped and counted (``"drop"``, the routing guide's rule and
  mavlink-router's behaviour).
* Nothing is ever sent back on the link a frame came from, and the router emits nothing of its
  own (no heartbeat): it is transparent.
* Expiry (``peer_timeout_s``, default 10 s): a peer of a *listening* datagram link (udpin: its
  clients are learned, not configured) that has sent no valid frame for that long is
  forgotten — its routes, its per-source statistics in the link's connection, and its place
  in the transport's peers (``Transport.forget``; the transport keeps up to ``max_peers``
  addresses it heard, dead ones included, so a GCS that reconnects from a new port would
  otherwise get every broadcast at the old one too). A forgotten peer that speaks again is
  learned again. Checked once a
  second in :meth:`step`; configured links (udpout, TCP, serial, memory) never expire.

The target fields are looked up in pymavlink's field list of each message (every message with
a ``target_system`` field, and ``target_component`` when present). The source ids and the
message id are read from the raw header (pymavlink leaves them unset for unknown ids).

De-duplication: a frame whose exact bytes (header with sequence number, ids, payload, CRC,
signature) arrived within the last ``dedup_window_s`` — over another link, or duplicated by the
network — is dropped and counted, unless the sender has sent 256 other frames since (its 8-bit
sequence number wrapped, so an identical periodic frame is a new one: a static message at a
high rate, as in a lockstep simulation running faster than real time).

Impairment: :class:`ImpairedTransport` wraps any transport so that what it *sends* is lost,
delayed, duplicated or reordered with a seeded generator, as
:class:`~mavlink_bridge.transport.LinkImpairment` does for the in-memory transport; delayed
packets are released by :meth:`Router.step` on the router's clock.

Loop: :meth:`Router.step` selects on every link's file descriptors (no threads), waiting at
most until the next delayed packet is due, polls the readable links, routes, and releases due
packets. Sends never block (the transports drop and count what the OS does not take).
"""

from __future__ import annotations

import heapq
import json
import math
import os
import select
import time
import zlib
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from companion.fileio import write_text_atomic
from companion.params import ConfigError
from mavlink_bridge.connection import MavConnection, ReceivedMessage, write_batches
from mavlink_bridge.transport import (
    Clock,
    InjectedFaults,
    LinkImpairment,
    Peer,
    Received,
    Transport,
)

UnknownTarget = Literal["flood", "drop"]

_V2 = 0xFD
_NO_TARGET, _SYS_ONLY, _SYS_COMP = 0, 1, 2
_DRAW_BLOCK = 256  # impairment uniforms are drawn 4 × this many at a time (same stream)
_FDLESS_WAIT_S = 0.01  # longest select wait while a link has no descriptor (memory, TCP dialing)
_NO_IMPAIRMENT = LinkImpairment()


# ---------------------------------------------------------------------------------------
# impairment of any transport


class ImpairedTransport(Transport):
    """A transport whose outgoing packets pass through a seeded :class:`LinkImpairment`.

    Per packet and peer, four uniforms (loss, jitter, reorder, duplicate — the order
    :class:`~mavlink_bridge.transport.MemoryTransport` uses) are drawn from
    ``numpy.random.default_rng(seed)``, whatever the outcome, so for a seed and the same
    sequence of sends the fate of every packet is fixed. A packet with zero total delay is
    written at once; a delayed one is held until :meth:`release` is called at or after its due
    time (``clock`` seconds). Receiving is untouched. ``stats`` are the inner transport's (what
    reached the OS); what the impairment did is in ``faults``.
    """

    def __init__(
        self,
        inner: Transport,
        impairment: LinkImpairment,
        *,
        seed: int | Sequence[int] = 0,
        clock: Clock = time.monotonic,
    ) -> None:
        super().__init__()
        self.inner = inner
        self.impairment = impairment
        self.datagram = inner.datagram
        self.stats = inner.stats
        self.faults = InjectedFaults()
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._draws: list[float] = []
        self._next_draw = 0
        self._held: list[tuple[float, int, bytes, Peer]] = []  # heap by due time, then order
        self._order = 0
        self._passthrough = impairment == _NO_IMPAIRMENT

    @property
    def peers(self) -> tuple[Peer, ...]:
        return self.inner.peers

    def forget(self, peer: Peer) -> None:
        self.inner.forget(peer)

    @property
    def in_flight(self) -> int:
        """Packets held for a later release."""
        return len(self._held)

    @property
    def next_due_s(self) -> float:
        """Clock time at which the next held packet is due (``inf`` when none is held)."""
        return self._held[0][0] if self._held else math.inf

    def filenos(self) -> list[int]:
        return self.inner.filenos()

    def send(self, data: bytes) -> None:
        self._check_open()
        if self._passthrough:
            self.inner.send(data)
            return
        peers = self.inner.peers
        if not peers:
            self.inner.send(data)  # the inner transport counts it as dropped (no peer)
            return
        for peer in peers:
            self.send_to(data, peer)

    def send_to(self, data: bytes, peer: Peer) -> None:
        self._check_open()
        if self._passthrough:
            self.inner.send_to(data, peer)
            return
        imp = self.impairment
        u_loss, u_jitter, u_reorder, u_dup = self._uniforms()
        if u_loss < imp.loss:
            self.faults.dropped += 1
            return
        delay = imp.latency_s + imp.jitter_s * u_jitter
        if u_reorder < imp.reorder:
            delay += imp.reorder_delay_s
            self.faults.reordered += 1
        copies = 1
        if u_dup < imp.duplicate:
            self.faults.duplicated += 1
            copies = 2
        if delay <= 0.0:
            for _ in range(copies):
                self.inner.send_to(data, peer)
            return
        due = self._clock() + delay
        for _ in range(copies):
            self._order += 1
            heapq.heappush(self._held, (due, self._order, bytes(data), peer))

    def release(self, now_s: float | None = None) -> int:
        """Write the held packets due at ``now_s`` (default: the clock); return how many."""
        held = self._held
        if not held or self._closed:
            return 0
        now = self._clock() if now_s is None else now_s
        n = 0
        while held and held[0][0] <= now:
            _, _, data, peer = heapq.heappop(held)
            self.inner.send_to(data, peer)
            n += 1
        return n

    def recv(self, timeout_s: float = 0.0) -> Received:
        self._check_open()
        return self.inner.recv(timeout_s)

    def _uniforms(self) -> tuple[float, float, float, float]:
        i = self._next_draw
        if i + 4 > len(self._draws):
            # one block = the same numbers as successive rng.random(4) calls
            self._draws = self._rng.random(4 * _DRAW_BLOCK).tolist()
            i = 0
        self._next_draw = i + 4
        d = self._draws
        return d[i], d[i + 1], d[i + 2], d[i + 3]

    def _close(self) -> None:
        self._held.clear()
        self.inner.close()


def link_seed(seed: int, name: str) -> list[int]:
    """The impairment seed of link ``name`` under the run seed ``seed`` (stable per name)."""
    return [seed, zlib.crc32(name.encode())]


# ---------------------------------------------------------------------------------------
# statistics


@dataclass(slots=True)
class LinkCounters:
    """Live counters of one router link (mutated in place by the router)."""

    messages_in: int = 0  # valid frames received (duplicates included)
    bytes_in: int = 0
    messages_out: int = 0  # frames handed to the link (one per frame, whatever the peer count)
    bytes_out: int = 0
    duplicates: int = 0  # frames received here and dropped as duplicates
    unknown_target: int = 0  # frames received here addressed to a system never seen


@dataclass(frozen=True, slots=True)
class SourceSnapshot:
    """Sequence accounting of one source as received on a link (MavConnection's SourceStats)."""

    peer: str
    system_id: int
    component_id: int
    received: int
    lost: int
    duplicates: int
    out_of_order: int
    loss_ratio: float


@dataclass(frozen=True, slots=True)
class LinkSnapshot:
    """One link's statistics at a snapshot; rates are over the snapshot interval (Hz)."""

    name: str
    url: str
    messages_in: int
    bytes_in: int
    messages_out: int
    bytes_out: int
    duplicates: int
    unknown_target: int
    injected_dropped: int
    injected_duplicated: int
    injected_reordered: int
    held: int
    transport_dropped_out: int
    transport_errors: int
    last_error: str
    crc_errors: int
    bad_frames: int
    bytes_discarded: int
    rates_in_hz: tuple[tuple[str, float], ...]  # (message name, rate), by descending rate
    sources: tuple[SourceSnapshot, ...]

    def to_dict(self) -> dict[str, Any]:
        d = {name: getattr(self, name) for name in self.__slots__}
        d["rates_in_hz"] = {name: rate for name, rate in self.rates_in_hz}
        d["sources"] = [{k: getattr(s, k) for k in s.__slots__} for s in self.sources]
        return d


@dataclass(frozen=True, slots=True)
class RouteSnapshot:
    """Where one source (system id, component id) was seen."""

    system_id: int
    component_id: int
    links: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class RouterSnapshot:
    """The router's statistics at clock time ``time_s``, over the last ``interval_s``."""

    time_s: float
    uptime_s: float
    interval_s: float
    messages_in: int
    forwarded: int  # frame × link handoffs
    duplicates: int
    unknown_target: int
    links: tuple[LinkSnapshot, ...]
    routes: tuple[RouteSnapshot, ...]
    expired_peers: int = 0  # learned peers forgotten after peer_timeout_s of silence

    def link(self, name: str) -> LinkSnapshot:
        """The snapshot of link ``name`` (KeyError if there is none)."""
        for snap in self.links:
            if snap.name == name:
                return snap
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        return {
            "time_s": self.time_s,
            "uptime_s": self.uptime_s,
            "interval_s": self.interval_s,
            "messages_in": self.messages_in,
            "forwarded": self.forwarded,
            "duplicates": self.duplicates,
            "unknown_target": self.unknown_target,
            "expired_peers": self.expired_peers,
            "links": {s.name: s.to_dict() for s in self.links},
            "routes": [
                {"system_id": r.system_id, "component_id": r.component_id, "links": list(r.links)}
                for r in self.routes
            ],
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, sort_keys=False)


def write_json_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write the JSON ``text`` to ``path`` atomically (never torn)."""
    write_text_atomic(path, text)


def _fmt_peer(peer: Peer) -> str:
    if isinstance(peer, tuple) and len(peer) >= 2:
        host, port = peer[0], peer[1]
        return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"
    return str(peer)


# ---------------------------------------------------------------------------------------
# the router


@dataclass(slots=True)
class RouterLink:
    """One link of the router: a name, its connection (for parsing) and counters."""

    name: str
    connection: MavConnection
    url: str = ""
    counters: LinkCounters = field(default_factory=LinkCounters)

    @property
    def transport(self) -> Transport:
        return self.connection.transport


class Router:
    """Routes raw MAVLink frames between links (see the module docstring for the rules).

    ``links``: ``(name, connection)`` pairs, names unique; the connections only parse (the
    router never encodes), so their ids do not matter — give them ``accept_unknown=True`` to
    forward ids the dialect lacks. Connections on an :class:`ImpairedTransport` get their held
    packets released by :meth:`step`. ``clock``: monotonic seconds; ``sleep`` waits when no
    link has a descriptor (memory links; inject both for deterministic tests). ``urls``: link
    name → URL, for the statistics.
    """

    def __init__(
        self,
        links: Iterable[tuple[str, MavConnection]],
        *,
        dedup_window_s: float = 0.2,
        unknown_target: UnknownTarget = "flood",
        clock: Clock = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        urls: dict[str, str] | None = None,
        peer_timeout_s: float | None = 10.0,
    ) -> None:
        self.links: list[RouterLink] = []
        for name, conn in links:
            if any(link.name == name for link in self.links):
                raise ConfigError(f"Router: link name {name!r} given twice")
            url = (urls or {}).get(name, "")
            self.links.append(RouterLink(name, conn, url))
        if len(self.links) < 2:
            raise ConfigError(f"Router: needs at least 2 links, got {len(self.links)}")
        dialects = {link.connection.dialect.__name__ for link in self.links}
        if len(dialects) != 1:
            raise ConfigError(f"Router: all links need the same dialect, got {sorted(dialects)}")
        if not (math.isfinite(dedup_window_s) and 0.0 <= dedup_window_s <= 2.0):
            raise ConfigError(f"Router: dedup_window_s = {dedup_window_s!r} must be in [0, 2] s")
        if unknown_target not in ("flood", "drop"):
            raise ConfigError(f"Router: unknown_target = {unknown_target!r}: 'flood' or 'drop'")
        if peer_timeout_s is not None and not (math.isfinite(peer_timeout_s)
                                               and peer_timeout_s > 0.0):
            raise ConfigError(f"Router: peer_timeout_s = {peer_timeout_s!r} must be > 0 s "
                              f"(or None: never)")
        self.peer_timeout_s = peer_timeout_s
        self.dedup_window_s = dedup_window_s
        self.unknown_target: UnknownTarget = unknown_target
        self._clock = clock
        self._sleep = sleep
        self._start_s = clock()
        self._last_snapshot_s = self._start_s
        self._last_counts: list[Counter[str]] = [Counter() for _ in self.links]
        # (sysid, compid) -> {link index: {peer: None}} (ordered sets of the peers heard from)
        self._routes: dict[tuple[int, int], dict[int, dict[Peer, None]]] = {}
        # sysid -> {link index: {peer: None}} (ordered sets)
        self._systems: dict[int, dict[int, dict[Peer, None]]] = {}
        self._seen: dict[bytes, tuple[float, int]] = {}  # frame → (time, sender's count)
        self._frames_from: dict[tuple[int, int], int] = {}  # frames forwarded per source
        self._seen_order: deque[tuple[float, bytes]] = deque()
        self._impaired = [
            (i, link.transport)
            for i, link in enumerate(self.links)
            if isinstance(link.transport, ImpairedTransport)
        ]
        self._targets = self._target_table(self.links)
        # links whose frames of one step may share a datagram (an impaired link drops,
        # delays and duplicates frame by frame, so it gets them one by one)
        self._batchable = [
            not (isinstance(link.transport, ImpairedTransport) and not link.transport._passthrough)
            for link in self.links
        ]
        self._batch: list[list[tuple[Peer | None, bytes]]] | None = None  # during step()
        # peer expiry (listening datagram links only: their peers are learned)
        self._learns_peers = [
            bool(getattr(getattr(link.transport, "inner", link.transport), "listen", False))
            and link.transport.datagram
            for link in self.links
        ]
        self._heard: dict[tuple[int, Peer], float] = {}  # (link, peer) -> last valid frame
        self._next_expiry_s = self._start_s + 1.0
        self.expired_peers = 0
        self.messages_in = 0
        self.forwarded = 0
        self.duplicates = 0
        self.unknown_target_count = 0

    @staticmethod
    def _target_table(links: list[RouterLink]) -> dict[int, int]:
        """msgid -> _SYS_ONLY / _SYS_COMP (absent: no target) from pymavlink's field lists."""
        table: dict[int, int] = {}
        for msgid, cls in links[0].connection.dialect.mavlink_map.items():
            names = cls.fieldnames
            if "target_system" in names:
                table[msgid] = _SYS_COMP if "target_component" in names else _SYS_ONLY
        return table

    # -- routing ---------------------------------------------------------------------------
    def route(self, src: int, rx: ReceivedMessage) -> int:
        """Route one frame received on link index ``src``; return how many links it went to."""
        raw = rx.raw
        link = self.links[src]
        counters = link.counters
        counters.messages_in += 1
        counters.bytes_in += len(raw)
        self.messages_in += 1

        if raw[0] == _V2:
            sysid, compid = raw[5], raw[6]
            msgid = raw[7] | raw[8] << 8 | raw[9] << 16
        else:
            sysid, compid, msgid = raw[3], raw[4], raw[5]
        key = (sysid, compid)
        if self._learns_peers[src]:
            self._heard[(src, rx.peer)] = self._clock()  # the router's clock
        sources = self._routes.get(key)
        peers = sources.get(src) if sources is not None else None
        if peers is None or rx.peer not in peers:
            # duplicates teach routes too: the source is reachable over this link
            sources = self._learn(key, src, rx.peer)

        window = self.dedup_window_s
        if window > 0.0:
            now = self._clock()
            seen = self._seen
            n = self._frames_from.get(key, 0)
            prev = seen.get(raw)
            # a copy, unless the sender has since sent 256 other frames (its sequence number
            # wrapped: an identical periodic frame, e.g. a static message at a high rate)
            if prev is not None and now - prev[0] <= window and n - prev[1] < 256:
                counters.duplicates += 1
                self.duplicates += 1
                return 0
            self._frames_from[key] = n + 1
            self._expire_seen(now - window)
            seen[raw] = (now, n)
            self._seen_order.append((now, raw))

        kind = self._targets.get(msgid, _NO_TARGET)
        target_sys = rx.msg.target_system if kind else 0
        if target_sys != 0:
            target_comp = rx.msg.target_component if kind == _SYS_COMP else 0
            found = self._routes.get((target_sys, target_comp)) if target_comp else None
            if found:
                n = 0
                for i, peers in found.items():
                    if i != src:
                        self._send_to(i, raw, peers)
                        n += 1
                return n
            systems = self._systems.get(target_sys)
            if systems:
                n = 0
                for i, peers in systems.items():
                    if i != src:
                        self._send_to(i, raw, peers)
                        n += 1
                return n
            counters.unknown_target += 1
            self.unknown_target_count += 1
            if self.unknown_target == "drop":
                return 0
        # broadcast: every link but those where the source lives (the incoming one included)
        n = 0
        for i, out in enumerate(self.links):
            if i in sources:
                continue
            batch = self._batch
            if batch is not None and self._batchable[i]:
                batch[i].append((None, raw))
            else:
                out.transport.send(raw)
            c = out.counters
            c.messages_out += 1
            c.bytes_out += len(raw)
            n += 1
        self.forwarded += n
        return n

    def _send_to(self, i: int, raw: bytes, peers: Iterable[Peer]) -> None:
        out = self.links[i]
        batch = self._batch
        if batch is not None and self._batchable[i]:
            batch[i].extend((peer, raw) for peer in peers)
        else:
            transport = out.transport
            for peer in peers:
                transport.send_to(raw, peer)
        c = out.counters
        c.messages_out += 1
        c.bytes_out += len(raw)
        self.forwarded += 1

    def _learn(self, key: tuple[int, int], src: int, peer: Peer) -> dict[int, dict[Peer, None]]:
        """Record that ``key`` lives behind link ``src`` at ``peer``; forget the peers the
        link's transport has dropped (a UDP client that restarted on a new port)."""
        live = set(self.links[src].transport.peers)
        live.add(peer)
        for table in (self._routes, self._systems):
            for k in list(table):
                where = table[k]
                peers = where.get(src)
                if peers is None or all(p in live for p in peers):
                    continue
                for p in [p for p in peers if p not in live]:
                    del peers[p]
                if not peers:
                    del where[src]
                if not where:
                    del table[k]
        sources = self._routes.setdefault(key, {})
        sources.setdefault(src, {})[peer] = None
        if key[0] != 0:
            self._systems.setdefault(key[0], {}).setdefault(src, {})[peer] = None
        return sources

    # -- expiry of learned peers -------------------------------------------------------------
    def expire_peers(self, now_s: float | None = None) -> int:
        """Forget the peers of listening datagram links silent for ``peer_timeout_s``
        (routes, per-source statistics, broadcasts); return how many (see module docstring).
        Called by :meth:`step` once a second."""
        if self.peer_timeout_s is None:
            return 0
        now = self._clock() if now_s is None else now_s
        # a peer the transport (re)learned from datagrams with no valid frame yet: its
        # silence counts from now
        for i, learns in enumerate(self._learns_peers):
            if learns:
                for peer in self.links[i].transport.peers:
                    self._heard.setdefault((i, peer), now)
        horizon = now - self.peer_timeout_s
        stale = [k for k, t in self._heard.items() if t < horizon]
        for i, peer in stale:
            del self._heard[(i, peer)]
            self.links[i].transport.forget(peer)  # broadcasts no longer reach it
            self._forget(i, peer)
        self.expired_peers += len(stale)
        return len(stale)

    def _forget(self, i: int, peer: Peer) -> None:
        for table in (self._routes, self._systems):
            for k in list(table):
                where = table[k]
                peers = where.get(i)
                if peers is None or peer not in peers:
                    continue
                del peers[peer]
                if not peers:
                    del where[i]
                if not where:
                    del table[k]
                    if table is self._routes:
                        self._frames_from.pop(k, None)
        sources = self.links[i].connection.stats.sources
        for k in [k for k in sources if k[0] == peer]:
            del sources[k]

    def _expire_seen(self, horizon_s: float) -> None:
        order, seen = self._seen_order, self._seen
        while order and order[0][0] < horizon_s:
            t, raw = order.popleft()
            prev = seen.get(raw)
            if prev is not None and prev[0] == t:
                del seen[raw]

    # -- the loop --------------------------------------------------------------------------
    def next_due_s(self) -> float:
        """Clock time of the next held (delayed) packet on any link, ``inf`` if none."""
        return min((t.next_due_s for _, t in self._impaired), default=math.inf)

    def release_due(self, now_s: float | None = None) -> int:
        """Send the delayed packets that are due; return how many were sent."""
        if not self._impaired:
            return 0
        now = self._clock() if now_s is None else now_s
        return sum(t.release(now) for _, t in self._impaired)

    def step(self, timeout_s: float = 0.0) -> int:
        """One iteration: wait up to ``timeout_s`` (less if a delayed packet falls due) for
        input on any link, route what arrived, release due packets; return frames received."""
        now = self._clock()
        self.release_due(now)
        wait = max(min(timeout_s, self.next_due_s() - now), 0.0)
        fd_link: dict[int, int] = {}
        fdless: list[int] = []
        for i, link in enumerate(self.links):
            fds = link.transport.filenos()
            if not fds:
                fdless.append(i)
            for fd in fds:
                fd_link[fd] = i
        if fdless:
            wait = min(wait, _FDLESS_WAIT_S)
        ready: set[int] = set(fdless)
        if fd_link:
            readable, _, _ = select.select(list(fd_link), [], [], wait)
            ready.update(fd_link[fd] for fd in readable)
        elif wait > 0.0:
            self._sleep(wait)  # memory links only: nothing to select on
        if self.peer_timeout_s is not None and now >= self._next_expiry_s:
            self._next_expiry_s = now + 1.0
            self.expire_peers(now)
        n = 0
        # what one step routes to a link goes out together (write_batches: one datagram of
        # several frames per destination rather than a send system call per frame)
        self._batch = batch = [[] for _ in self.links]
        try:
            for i in sorted(ready):
                for rx in self.links[i].connection.poll(0.0):
                    self.route(i, rx)
                    n += 1
        finally:
            self._batch = None
            for i, frames in enumerate(batch):
                if frames:
                    write_batches(self.links[i].transport, frames)
        self.release_due()
        return n

    def run(
        self,
        *,
        duration_s: float | None = None,
        stop: Callable[[], bool] | None = None,
        max_wait_s: float = 0.1,
    ) -> None:
        """Step until ``stop()`` is true or ``duration_s`` (clock s) has passed.

        ``stop`` is checked at least every ``max_wait_s`` (signal handlers set a flag).
        """
        end = math.inf if duration_s is None else self._clock() + duration_s
        while not (stop is not None and stop()):
            now = self._clock()
            if now >= end:
                return
            self.step(min(max_wait_s, end - now))

    # -- statistics and state ----------------------------------------------------------------
    @property
    def routes(self) -> tuple[RouteSnapshot, ...]:
        """Every source seen, with the links it was seen on, sorted by (sysid, compid)."""
        return tuple(
            RouteSnapshot(s, c, tuple(self.links[i].name for i in sorted(where)))
            for (s, c), where in sorted(self._routes.items())
        )

    def snapshot(self) -> RouterSnapshot:
        """Statistics now; per-message rates cover the time since the previous snapshot."""
        now = self._clock()
        interval = now - self._last_snapshot_s
        links = []
        for i, link in enumerate(self.links):
            conn_stats = link.connection.stats
            counts = Counter(conn_stats.messages_in)
            delta = counts - self._last_counts[i]
            self._last_counts[i] = counts
            rates = tuple(
                (name, n / interval if interval > 0 else 0.0) for name, n in delta.most_common()
            )
            transport = link.transport
            faults = getattr(transport, "faults", None) or InjectedFaults()
            held = transport.in_flight if isinstance(transport, ImpairedTransport) else 0
            sources = tuple(
                SourceSnapshot(
                    _fmt_peer(peer), sysid, compid, s.received, s.lost, s.duplicates,
                    s.out_of_order, s.loss_ratio,
                )
                for (peer, sysid, compid), s in conn_stats.sources.items()
            )
            c, ts = link.counters, transport.stats
            links.append(
                LinkSnapshot(
                    link.name, link.url, c.messages_in, c.bytes_in, c.messages_out, c.bytes_out,
                    c.duplicates, c.unknown_target, faults.dropped, faults.duplicated,
                    faults.reordered, held, ts.dropped_out, ts.errors, ts.last_error,
                    conn_stats.crc_errors, conn_stats.bad_frames, conn_stats.bytes_discarded,
                    rates, sources,
                )
            )
        self._last_snapshot_s = now
        return RouterSnapshot(
            now, now - self._start_s, interval, self.messages_in, self.forwarded,
            self.duplicates, self.unknown_target_count, tuple(links), self.routes,
            self.expired_peers,
        )

    def close(self) -> None:
        """Close every link's transport (idempotent)."""
        for link in self.links:
            link.transport.close()


def format_snapshot(snap: RouterSnapshot, top: int = 4) -> str:
    """A few human-readable lines: one per link, with its busiest messages."""
    lines = [
        f"[{snap.uptime_s:8.1f} s] in {snap.messages_in}  forwarded {snap.forwarded}  "
        f"duplicates {snap.duplicates}  unknown-target {snap.unknown_target}"
    ]
    for s in snap.links:
        worst = max((src.loss_ratio for src in s.sources), default=0.0)
        busiest = ", ".join(f"{name} {rate:.1f}" for name, rate in s.rates_in_hz[:top])
        injected = (
            f"  injected: -{s.injected_dropped} +{s.injected_duplicated} "
            f"~{s.injected_reordered}"
            if s.injected_dropped or s.injected_duplicated or s.injected_reordered
            else ""
        )
        lines.append(
            f"  {s.name:<10} in {s.messages_in:>7} ({s.bytes_in / 1000:.1f} kB)  "
            f"out {s.messages_out:>7} ({s.bytes_out / 1000:.1f} kB)  dup {s.duplicates}  "
            f"loss {100 * worst:.1f}%{injected}  [{busiest}]"
        )
    return "\n".join(lines)
