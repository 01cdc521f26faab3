"""Byte transports for MAVLink links: UDP, TCP, serial and an in-memory pair for tests.

This layer moves bytes and knows nothing about MAVLink (framing and parsing live in
:mod:`mavlink_bridge.connection`). Every transport is non-blocking and thread-free: ``recv``
waits at most ``timeout_s`` (``select`` on the sockets) and returns whatever arrived, tagged
with the peer it came from; ``send`` never blocks and never raises for network trouble (a
refused or unreachable destination, a full buffer, no peer yet) — such writes are counted in
``stats`` like a lossy radio link would lose them. Using a closed transport raises
:class:`TransportError`, as does opening one on an address already in use.

Peers are hashable: the socket address tuple for UDP/TCP (``(host, port)``, or the 4-tuple
of IPv6), the device path for serial, the other end's name for memory transports.
``Transport.datagram`` says whether each received chunk is a whole number of frames (UDP,
memory) or a slice of a byte stream (TCP, serial); the connection layer parses accordingly.
"""

from __future__ import annotations

import errno
import heapq
import math
import select
import socket
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, Literal, Self

import numpy as np

from companion.params import ConfigError
from mavlink_bridge.urls import Endpoint, parse_endpoint

Peer = Hashable
Received = list[tuple[bytes, Peer]]
Clock = Callable[[], float]

_MAX_DATAGRAM = 65535
_MAX_BATCH = 1024  # datagrams/reads per recv call, so one flooding peer cannot stall a loop
_RECV_CHUNK = 65536
_TRANSIENT = (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR)


class TransportError(OSError):
    """A transport cannot be opened or used (address in use, bad device, closed transport).

    ``errno`` carries the underlying OS error number when there is one.
    """


def _error(message: str, cause: OSError | None = None) -> TransportError:
    err = TransportError(message)
    err.errno = cause.errno if cause is not None else None
    return err


@dataclass(slots=True)
class TransportStats:
    """Live counters of one transport (mutated in place by the transport that owns it)."""

    bytes_in: int = 0
    bytes_out: int = 0
    packets_in: int = 0  # datagrams, or stream reads for TCP/serial
    packets_out: int = 0  # writes handed to the OS (one per peer for a fan-out send)
    dropped_out: int = 0  # writes not sent: no peer yet, not connected, buffer full, closed peer
    errors: int = 0  # OS errors while sending or receiving (refused, unreachable, reset)
    foreign_in: int = 0  # datagrams a udpout transport dropped: not from its target
    last_error: str = ""


def _fmt_addr(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


class Transport(ABC):
    """A bidirectional byte link to zero or more peers.

    Subclasses implement :meth:`send_to`, :meth:`recv`, :attr:`peers`, :meth:`_close` and
    :meth:`filenos`. Use as a context manager or call :meth:`close`.
    """

    datagram: bool = True

    def __init__(self) -> None:
        self.stats = TransportStats()
        self._closed = False

    # -- the interface -------------------------------------------------------------------
    def send(self, data: bytes) -> None:
        """Write ``data`` to every current peer (none yet: counted in ``stats.dropped_out``)."""
        self._check_open()
        peers = self.peers
        if not peers:
            self.stats.dropped_out += 1
            return
        for peer in peers:
            self.send_to(data, peer)

    @abstractmethod
    def send_to(self, data: bytes, peer: Peer) -> None:
        """Write ``data`` to one peer (an unknown or departed peer: counted as dropped)."""

    @abstractmethod
    def recv(self, timeout_s: float = 0.0) -> Received:
        """Return the chunks received so far as ``[(data, peer), ...]``, oldest first.

        Waits up to ``timeout_s`` seconds for the first chunk; 0 polls without blocking.
        """

    @property
    @abstractmethod
    def peers(self) -> tuple[Peer, ...]:
        """The peers a :meth:`send` currently reaches."""

    def filenos(self) -> list[int]:
        """File descriptors to ``select`` on for readability (may change over time)."""
        return []

    def forget(self, peer: Peer) -> None:
        """Drop a learned ``peer`` from :attr:`peers` until it is heard again (a listening
        datagram link's clients; configured peers are never dropped: nothing to do)."""
        return None

    def fileno(self) -> int:
        """The single file descriptor of this transport, for ``select``.

        Raises TransportError when there is none (memory) or several (TCP server).
        """
        fds = self.filenos()
        if len(fds) != 1:
            raise _error(f"{type(self).__name__} has {len(fds)} file descriptors; use filenos()")
        return fds[0]

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Release the OS resources; idempotent."""
        if not self._closed:
            self._closed = True
            self._close()

    @abstractmethod
    def _close(self) -> None: ...

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # a forgotten transport must not keep its port bound until interpreter exit
        try:
            self.close()
        except Exception:  # never raise from a finaliser (e.g. after a failed __init__)
            pass

    # -- helpers -------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise _error(f"{type(self).__name__} is closed")

    def _count_error(self, exc: OSError) -> None:
        self.stats.errors += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"


# ---------------------------------------------------------------------------------------
# sockets


def _resolve(host: str, port: int, socktype: int, passive: bool) -> tuple[int, tuple[Any, ...]]:
    """(family, sockaddr) for host:port, preferring IPv4 (what PX4 and MAVSDK use)."""
    flags = socket.AI_PASSIVE if passive else 0
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_UNSPEC, socktype, 0, flags)
    except socket.gaierror as exc:
        raise _error(f"cannot resolve host {host!r}: {exc.strerror}", None) from exc
    infos.sort(key=lambda info: info[0] != socket.AF_INET)
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


def _bind(sock: socket.socket, sockaddr: tuple[Any, ...], host: str, port: int) -> None:
    try:
        sock.bind(sockaddr)
    except OSError as exc:
        sock.close()
        where = _fmt_addr(host, port)
        if exc.errno == errno.EADDRINUSE:
            raise _error(f"address {where} already in use", exc) from None
        raise _error(f"cannot bind {where}: {exc.strerror or exc}", exc) from None


class UdpTransport(Transport):
    """UDP link, in MAVSDK/MAVProxy's two modes.

    ``listen=True`` (udpin): bind ``host:port`` and learn peers from the source address of
    what arrives (MAVSDK and PX4 answer "whoever talked to us"); :meth:`send` fans out to all
    known peers, :meth:`send_to` reaches one. At most ``max_peers`` are kept (the least
    recently heard is forgotten first); with ``peer_timeout_s`` a peer silent for that long
    is forgotten. ``listen=False`` (udpout): datagrams go to ``host:port`` with ``sendto``, from
    ``local_address`` or an ephemeral port on the address that routes there, and only what
    comes back from ``host:port`` is received (the rest is counted in ``stats.foreign_in``) —
    PX4 SITL's "bind 18570, send to 14550" is ``UdpTransport("127.0.0.1", 14550,
    listen=False, local_address=("127.0.0.1", 18570))``. The socket is not ``connect``-ed, as
    PX4's and pymavlink's are not: a target nobody listens on (a ground station not started)
    then costs nothing, where a connected socket gets each ICMP "port unreachable" back as an
    error that wakes its reader and fails the next send.
    """

    datagram = True

    def __init__(
        self,
        host: str,
        port: int,
        *,
        listen: bool,
        local_address: tuple[str, int] | None = None,
        max_peers: int = 16,
        peer_timeout_s: float | None = None,
        clock: Clock = time.monotonic,
    ) -> None:
        super().__init__()
        if max_peers < 1:
            raise ConfigError(f"UdpTransport: max_peers = {max_peers} must be >= 1")
        self.listen = listen
        self._clock = clock
        self._max_peers = max_peers
        self._peer_timeout_s = peer_timeout_s
        self._peers: dict[Peer, float] = {}  # peer -> last heard (clock s), oldest first
        self._last_peer: Peer | None = None
        self._buf = bytearray(_MAX_DATAGRAM)
        self._view = memoryview(self._buf)
        family, sockaddr = _resolve(host, port, socket.SOCK_DGRAM, passive=listen)
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setblocking(False)
        if listen:
            _bind(sock, sockaddr, host, port)
        else:
            # A probe socket, connected, finds the route (and refuses an unreachable target
            # now): ours is bound to the probe's local address, as connect() would bind it.
            probe = socket.socket(family, socket.SOCK_DGRAM)
            try:
                probe.connect(sockaddr)
                route = probe.getsockname()
            except OSError as exc:
                sock.close()
                raise _error(f"cannot reach {_fmt_addr(host, port)}: {exc.strerror}", exc) from None
            finally:
                probe.close()
            if local_address is not None:
                _, laddr = _resolve(*local_address, socket.SOCK_DGRAM, passive=True)
                _bind(sock, laddr, *local_address)
            else:
                _bind(sock, (route[0], 0, *route[2:]), route[0], 0)
            self._target: Peer = sockaddr
            self._target_hp = sockaddr[:2]  # (host, port): what a reply's source must be
        self._sock = sock

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port); useful after binding port 0."""
        addr = self._sock.getsockname()
        return addr[0], addr[1]

    @property
    def last_peer(self) -> Peer | None:
        """The peer heard most recently (udpin), or the target (udpout)."""
        return self._last_peer if self.listen else self._target

    @property
    def peers(self) -> tuple[Peer, ...]:
        if not self.listen:
            return (self._target,)
        self._expire()
        return tuple(self._peers)

    def add_peer(self, peer: Peer) -> None:
        """Make ``peer`` (a socket address tuple) a send target before it has spoken (udpin)."""
        self._touch(peer)

    def forget(self, peer: Peer) -> None:
        if self.listen:
            self._peers.pop(peer, None)

    def filenos(self) -> list[int]:
        return [] if self._closed else [self._sock.fileno()]

    def send(self, data: bytes) -> None:
        if not self.listen:
            self._check_open()
            self._send(data, self._target)
            return
        super().send(data)

    def send_to(self, data: bytes, peer: Peer) -> None:
        self._check_open()
        self._send(data, peer if self.listen else self._target)

    def _send(self, data: bytes, peer: Peer) -> None:
        try:
            n = self._sock.sendto(data, peer)
        except BlockingIOError:
            self.stats.dropped_out += 1
            return
        except OSError as exc:  # refused (ICMP from a dead udpout target), unreachable, ...
            self._count_error(exc)
            self.stats.dropped_out += 1
            return
        self.stats.packets_out += 1
        self.stats.bytes_out += n

    def recv(self, timeout_s: float = 0.0) -> Received:
        self._check_open()
        sock = self._sock
        if timeout_s > 0.0:
            readable, _, _ = select.select([sock], [], [], timeout_s)
            if not readable:
                return []
        out: Received = []
        buf, view = self._buf, self._view
        stats = self.stats
        for _ in range(_MAX_BATCH):
            try:
                n, addr = sock.recvfrom_into(buf)
            except BlockingIOError:
                break
            except InterruptedError:
                continue
            except OSError as exc:  # ECONNREFUSED after sending to a closed udpout port
                self._count_error(exc)
                continue
            if self.listen:
                self._touch(addr)
            elif addr[:2] != self._target_hp:  # udpout: only the target's replies
                stats.foreign_in += 1
                continue
            stats.packets_in += 1
            stats.bytes_in += n
            out.append((bytes(view[:n]), addr))
        return out

    def _touch(self, peer: Peer) -> None:
        peers = self._peers
        if peer in peers:
            del peers[peer]  # re-insert at the end: dict order = least recently heard first
        elif len(peers) >= self._max_peers:
            del peers[next(iter(peers))]
        peers[peer] = self._clock()
        self._last_peer = peer

    def _expire(self) -> None:
        if self._peer_timeout_s is None or not self._peers:
            return
        horizon = self._clock() - self._peer_timeout_s
        for peer in [p for p, t in self._peers.items() if t < horizon]:
            del self._peers[peer]

    def _close(self) -> None:
        self._sock.close()


class _Outbox:
    """Bounded byte queue for stream writes: whole packets are queued or dropped, never cut."""

    __slots__ = ("buf", "limit")

    def __init__(self, limit: int) -> None:
        self.buf = bytearray()
        self.limit = limit

    def push(self, data: bytes) -> bool:
        if len(self.buf) + len(data) > self.limit:
            return False
        self.buf += data
        return True

    def flush(self, write: Callable[[bytes | bytearray | memoryview], int | None]) -> int:
        """Write as much as the OS accepts; return the byte count written."""
        if not self.buf:
            return 0
        n = write(self.buf) or 0
        del self.buf[:n]
        return n


class _TcpPeer:
    __slots__ = ("sock", "outbox", "addr")

    def __init__(self, sock: socket.socket, addr: Peer, limit: int) -> None:
        self.sock = sock
        self.addr = addr
        self.outbox = _Outbox(limit)


class TcpTransport(Transport):
    """TCP link: a client that reconnects, or a server accepting up to ``max_clients``.

    Client (``listen=False``): connects without blocking; after a refusal or a closed
    connection it retries every ``reconnect_interval_s``, giving up after
    ``max_reconnect_attempts`` consecutive failed retries (None = never). Writes while not
    connected are dropped (counted), as on a radio link. Server (``listen=True``): accepts
    clients as they come; each is a peer. Writes are queued per connection up to
    ``max_pending_bytes`` (whole packets, so the byte stream never carries a cut frame) and
    flushed on every send/recv.
    """

    datagram = False

    def __init__(
        self,
        host: str,
        port: int,
        *,
        listen: bool,
        reconnect_interval_s: float = 1.0,
        max_reconnect_attempts: int | None = None,
        max_clients: int = 8,
        max_pending_bytes: int = 256 * 1024,
        clock: Clock = time.monotonic,
    ) -> None:
        super().__init__()
        self.listen = listen
        self._host, self._port = host, port
        self._clock = clock
        self._interval_s = reconnect_interval_s
        self._max_attempts = max_reconnect_attempts
        self._max_clients = max_clients
        self._limit = max_pending_bytes
        self._conns: dict[Peer, _TcpPeer] = {}
        self._family, self._sockaddr = _resolve(host, port, socket.SOCK_STREAM, passive=listen)
        self._listener: socket.socket | None = None
        self._connecting: socket.socket | None = None
        self._failures = 0
        self._next_attempt_s = -math.inf
        self.connects = 0  # successful client connections (1 + reconnections)
        if listen:
            sock = socket.socket(self._family, socket.SOCK_STREAM)
            # lets a restarted server rebind while old connections sit in TIME_WAIT; a live
            # listener on the port still makes bind fail with EADDRINUSE
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            _bind(sock, self._sockaddr, host, port)
            sock.listen(max_clients)
            sock.setblocking(False)
            self._listener = sock
        else:
            self._service()

    @property
    def local_address(self) -> tuple[str, int] | None:
        """Server: the bound (host, port). Client: the local end when connected, else None."""
        sock = self._listener
        if sock is None:
            conn = next(iter(self._conns.values()), None)
            sock = conn.sock if conn is not None else None
        if sock is None:
            return None
        addr = sock.getsockname()
        return addr[0], addr[1]

    @property
    def connected(self) -> bool:
        return bool(self._conns)

    @property
    def peers(self) -> tuple[Peer, ...]:
        return tuple(self._conns)

    def filenos(self) -> list[int]:
        if self._closed:
            return []
        fds = [c.sock.fileno() for c in self._conns.values()]
        if self._listener is not None:
            fds.append(self._listener.fileno())
        return fds

    def wait_connected(self, timeout_s: float) -> bool:
        """Client: block up to ``timeout_s`` until connected; return whether it is."""
        deadline = time.monotonic() + timeout_s
        while not self._conns:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return False
            self._service(wait_s=min(remaining, 0.05))
        return True

    def send(self, data: bytes) -> None:
        self._check_open()
        self._service()  # a pending connection may have completed since the last call
        super().send(data)

    def send_to(self, data: bytes, peer: Peer) -> None:
        self._check_open()
        conn = self._conns.get(peer)
        if conn is None or not conn.outbox.push(data):
            self.stats.dropped_out += 1
            return
        self.stats.packets_out += 1
        self._flush(conn)

    def recv(self, timeout_s: float = 0.0) -> Received:
        self._check_open()
        deadline = time.monotonic() + timeout_s
        while True:
            self._service()
            fds = self.filenos()
            remaining = max(deadline - time.monotonic(), 0.0)
            if self._connecting is not None and remaining > 0.0 and not self._conns:
                self._service(wait_s=remaining)
                continue
            if fds:
                readable, _, _ = select.select(fds, [], [], remaining)
            else:
                if remaining > 0.0 and not self.listen:
                    time.sleep(min(remaining, 0.01))  # waiting for the next reconnect attempt
                    continue
                readable = []
            out = self._read(readable)
            if out or remaining <= 0.0:
                return out

    def _read(self, readable: list[Any]) -> Received:
        out: Received = []
        if self._listener is not None and self._listener.fileno() in readable:
            self._accept()
        for addr, conn in list(self._conns.items()):
            if conn.sock.fileno() not in readable:
                continue
            for _ in range(_MAX_BATCH):
                try:
                    data = conn.sock.recv(_RECV_CHUNK)
                except BlockingIOError:
                    break
                except InterruptedError:
                    continue
                except OSError as exc:
                    self._count_error(exc)
                    self._drop(addr)
                    break
                if not data:  # orderly shutdown by the peer
                    self._drop(addr)
                    break
                self.stats.packets_in += 1
                self.stats.bytes_in += len(data)
                out.append((data, addr))
        return out

    def _flush(self, conn: _TcpPeer) -> None:
        try:
            self.stats.bytes_out += conn.outbox.flush(conn.sock.send)
        except BlockingIOError:
            pass
        except OSError as exc:
            self._count_error(exc)
            self._drop(conn.addr)

    def _service(self, wait_s: float = 0.0) -> None:
        """Accept clients / advance the client connection; flush queued writes."""
        if self._closed:
            return
        if self.listen:
            self._accept()
        elif not self._conns:
            self._advance_connect(wait_s)
        for conn in list(self._conns.values()):
            if conn.outbox.buf:
                self._flush(conn)

    def _accept(self) -> None:
        assert self._listener is not None
        for _ in range(self._max_clients + 1):
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._count_error(exc)
                return
            if len(self._conns) >= self._max_clients:
                sock.close()
                self.stats.errors += 1
                self.stats.last_error = f"refused client {addr}: max_clients reached"
                continue
            self._adopt(sock, addr)

    def _adopt(self, sock: socket.socket, addr: Peer) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # MAVLink is latency-bound
        self._conns[addr] = _TcpPeer(sock, addr, self._limit)

    def _advance_connect(self, wait_s: float) -> None:
        if self._connecting is None:
            if self._max_attempts is not None and self._failures > self._max_attempts:
                return
            if self._clock() < self._next_attempt_s:
                return
            sock = socket.socket(self._family, socket.SOCK_STREAM)
            sock.setblocking(False)
            err = sock.connect_ex(self._sockaddr)
            if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
                self._connect_failed(sock, err)
                return
            self._connecting = sock
        sock = self._connecting
        _, writable, _ = select.select([], [sock], [], wait_s)
        if not writable:
            return
        err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        self._connecting = None
        if err:
            self._connect_failed(sock, err)
            return
        self._failures = 0
        self.connects += 1
        self._adopt(sock, self._sockaddr)

    def _connect_failed(self, sock: socket.socket, err: int) -> None:
        sock.close()
        self._failures += 1
        self.stats.errors += 1
        where = _fmt_addr(self._host, self._port)
        self.stats.last_error = f"connect {where}: {errno.errorcode.get(err, err)}"
        self._next_attempt_s = self._clock() + self._interval_s

    def _drop(self, addr: Peer) -> None:
        conn = self._conns.pop(addr, None)
        if conn is not None:
            conn.sock.close()
            if not self.listen:
                self._next_attempt_s = self._clock() + self._interval_s

    def _close(self) -> None:
        for conn in self._conns.values():
            conn.sock.close()
        self._conns.clear()
        if self._connecting is not None:
            self._connecting.close()
            self._connecting = None
        if self._listener is not None:
            self._listener.close()


class SerialTransport(Transport):
    """Serial port via pyserial (imported on first use), raw, non-blocking.

    The device is the only peer. Writes are queued up to ``max_pending_bytes`` (whole packets).
    """

    datagram = False

    def __init__(self, device: str, baud: int, *, max_pending_bytes: int = 64 * 1024) -> None:
        super().__init__()
        try:
            import serial  # pyserial, a MAVProxy dependency; optional for everything else
        except ImportError as exc:
            raise _error("serial endpoints need pyserial (pip install pyserial)") from exc
        try:
            self._port = serial.Serial(device, baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise _error(f"cannot open serial device {device} at {baud} baud: {exc}") from None
        self.device = device
        self._outbox = _Outbox(max_pending_bytes)

    @property
    def peers(self) -> tuple[Peer, ...]:
        return (self.device,)

    def filenos(self) -> list[int]:
        return [] if self._closed else [self._port.fileno()]

    def send_to(self, data: bytes, peer: Peer) -> None:
        self._check_open()
        if not self._outbox.push(data):
            self.stats.dropped_out += 1
            return
        self.stats.packets_out += 1
        self._flush()

    def _flush(self) -> None:
        try:
            self.stats.bytes_out += self._outbox.flush(self._port.write)
        except OSError as exc:  # serial.SerialException is an OSError
            self._count_error(exc)

    def recv(self, timeout_s: float = 0.0) -> Received:
        self._check_open()
        self._flush()
        if timeout_s > 0.0:
            select.select([self._port.fileno()], [], [], timeout_s)
        try:
            data = self._port.read(max(self._port.in_waiting, 1))
        except OSError as exc:
            self._count_error(exc)
            return []
        if not data:
            return []
        self.stats.packets_in += 1
        self.stats.bytes_in += len(data)
        return [(bytes(data), self.device)]

    def _close(self) -> None:
        self._port.close()


# ---------------------------------------------------------------------------------------
# in-memory pair


@dataclass(frozen=True, slots=True)
class LinkImpairment:
    """Faults a :class:`MemoryTransport` applies to each packet, per direction.

    Each packet is lost with probability ``loss``; a packet that survives is delivered after
    ``latency_s + jitter_s·U[0,1)``, plus ``reorder_delay_s`` with probability ``reorder``
    (which lets later packets overtake it), and a second copy is delivered with probability
    ``duplicate``. Four uniforms are drawn per packet, whatever the outcome, so a seed fixes
    the fate of the n-th packet.
    """

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    reorder_delay_s: float = 0.05

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            value = getattr(self, name)
            if not (0.0 <= value <= 1.0):
                raise ConfigError(f"LinkImpairment.{name} = {value!r}: must be in [0, 1]")
        for name in ("latency_s", "jitter_s", "reorder_delay_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"LinkImpairment.{name} = {value!r}: must be >= 0 s")


@dataclass(slots=True)
class InjectedFaults:
    """What a MemoryTransport's impairment did to the packets it sent."""

    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0


class MemoryTransport(Transport):
    """One end of an in-process link; make both ends with :meth:`pair`.

    Single-threaded: ``recv(timeout_s)`` calls ``sleep`` (real or injected) only while it
    waits for a packet that is already in flight or for the timeout. With an injected
    ``clock`` and a ``sleep`` that advances it, runs are deterministic and instantaneous.
    """

    def __init__(
        self,
        name: str,
        impairment: LinkImpairment,
        rng: np.random.Generator,
        clock: Clock,
        sleep: Callable[[float], None],
        stream: bool,
    ) -> None:
        super().__init__()
        self.name = name
        self.datagram = not stream
        self.impairment = impairment
        self.faults = InjectedFaults()
        self._rng = rng
        self._clock = clock
        self._sleep = sleep
        self._other: MemoryTransport | None = None
        self._inbox: list[tuple[float, int, bytes, Peer]] = []  # heap by due time, then order
        self._order = 0

    @classmethod
    def pair(
        cls,
        impairment: LinkImpairment | None = None,
        *,
        seed: int = 0,
        clock: Clock = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        names: tuple[str, str] = ("a", "b"),
        stream: bool = False,
    ) -> tuple[MemoryTransport, MemoryTransport]:
        """Two connected ends; ``impairment`` applies to both directions (independent draws).

        ``stream=True`` marks the ends as byte streams (like TCP/serial) for the parser.
        """
        imp = impairment if impairment is not None else LinkImpairment()
        a = cls(names[0], imp, np.random.default_rng([seed, 0]), clock, sleep, stream)
        b = cls(names[1], imp, np.random.default_rng([seed, 1]), clock, sleep, stream)
        a._other, b._other = b, a
        return a, b

    @property
    def peers(self) -> tuple[Peer, ...]:
        other = self._other
        return () if other is None or other._closed else (other.name,)

    @property
    def in_flight(self) -> int:
        """Packets sent to this end and not yet received."""
        return len(self._inbox)

    def send_to(self, data: bytes, peer: Peer) -> None:
        self._check_open()
        other = self._other
        if other is None or other._closed or peer != other.name:
            self.stats.dropped_out += 1
            return
        self.stats.packets_out += 1
        self.stats.bytes_out += len(data)
        imp = self.impairment
        u_loss, u_jitter, u_reorder, u_dup = self._rng.random(4)
        if u_loss < imp.loss:
            self.faults.dropped += 1
            return
        due = self._clock() + imp.latency_s + imp.jitter_s * u_jitter
        if u_reorder < imp.reorder:
            due += imp.reorder_delay_s
            self.faults.reordered += 1
        data = bytes(data)
        other._deliver(due, data, self.name)
        if u_dup < imp.duplicate:
            self.faults.duplicated += 1
            other._deliver(due, data, self.name)

    def _deliver(self, due_s: float, data: bytes, peer: Peer) -> None:
        self._order += 1
        heapq.heappush(self._inbox, (due_s, self._order, data, peer))

    def recv(self, timeout_s: float = 0.0) -> Received:
        self._check_open()
        now = self._clock()
        inbox = self._inbox
        if timeout_s > 0.0 and (not inbox or inbox[0][0] > now):
            wait = timeout_s if not inbox else min(timeout_s, inbox[0][0] - now)
            self._sleep(wait)
            now = self._clock()
        out: Received = []
        while inbox and inbox[0][0] <= now and len(out) < _MAX_BATCH:
            _, _, data, peer = heapq.heappop(inbox)
            self.stats.packets_in += 1
            self.stats.bytes_in += len(data)
            out.append((data, peer))
        return out

    def _close(self) -> None:
        self._inbox.clear()


# ---------------------------------------------------------------------------------------


def open_transport(endpoint: Endpoint | str, **options: Any) -> Transport:
    """Open the transport an endpoint (or URL, see :mod:`mavlink_bridge.urls`) describes.

    ``options`` go to the transport's constructor (e.g. ``max_peers``, ``local_address``,
    ``reconnect_interval_s``). Raises ConfigError for a bad URL, TransportError when the
    address is in use or the device cannot be opened.
    """
    ep = parse_endpoint(endpoint) if isinstance(endpoint, str) else endpoint
    kind: Literal["udpin", "udpout", "tcp", "tcpin", "serial"] = ep.kind
    if kind in ("udpin", "udpout"):
        return UdpTransport(ep.host, ep.port, listen=kind == "udpin", **options)
    if kind in ("tcp", "tcpin"):
        return TcpTransport(ep.host, ep.port, listen=kind == "tcpin", **options)
    assert ep.device is not None
    return SerialTransport(ep.device, ep.baud, **options)
