"""MAVLink transports, endpoint URLs and the framing/parsing connection layer."""

from __future__ import annotations

import errno
import itertools
import math
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.connection import MavConnection, ReceivedMessage, SourceStats, encode
from mavlink_bridge.transport import (
    LinkImpairment,
    MemoryTransport,
    TcpTransport,
    Transport,
    TransportError,
    UdpTransport,
    open_transport,
)
from mavlink_bridge.urls import Endpoint, parse_endpoint

MAV = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)  # message factory only


def heartbeat(autopilot: int = mavlink2.MAV_AUTOPILOT_PX4) -> object:
    return MAV.heartbeat_encode(mavlink2.MAV_TYPE_OCTOROTOR, autopilot, 1, 0, 3)


def attitude(i: int = 0) -> object:
    return MAV.attitude_encode(10 * i, 0.1, -0.2, 3.0, 0.01, 0.02, -0.03)


def arm_command() -> object:
    nan = math.nan
    return MAV.command_long_encode(1, 1, 400, 0, 1.0, nan, nan, nan, nan, nan, nan)


@pytest.fixture
def opened() -> Iterator[list[Transport]]:
    """Transports registered here are closed after the test, pass or fail."""
    transports: list[Transport] = []
    yield transports
    for t in transports:
        t.close()


def poll_until(conn: MavConnection, count: int, timeout_s: float = 2.0) -> list[ReceivedMessage]:
    got: list[ReceivedMessage] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < count and time.monotonic() < deadline:
        got += conn.poll(0.02)
    return got


class FakeClock:
    def __init__(self) -> None:
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s

    def sleep(self, dt_s: float) -> None:
        self.t_s += dt_s


# ---------------------------------------------------------------------------------------
# URLs


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin://0.0.0.0:14540", Endpoint("udpin", "0.0.0.0", 14540)),
        ("udp://:14540", Endpoint("udpin", "127.0.0.1", 14540)),  # MAVSDK's old spelling
        ("udpin:0.0.0.0:14550", Endpoint("udpin", "0.0.0.0", 14550)),  # MAVProxy's
        ("udpout://127.0.0.1:14550", Endpoint("udpout", "127.0.0.1", 14550)),
        ("udpin://[::1]:14550", Endpoint("udpin", "::1", 14550)),
        ("udpin://127.0.0.1:0", Endpoint("udpin", "127.0.0.1", 0)),
        ("tcp://localhost:5760", Endpoint("tcp", "localhost", 5760)),
        ("tcpout://10.0.0.2:5760", Endpoint("tcp", "10.0.0.2", 5760)),
        ("TCPIN://0.0.0.0:5760", Endpoint("tcpin", "0.0.0.0", 5760)),
        ("serial:///dev/ttyUSB0:921600", Endpoint("serial", device="/dev/ttyUSB0", baud=921600)),
        ("serial:///dev/ttyACM0", Endpoint("serial", device="/dev/ttyACM0", baud=57600)),
        ("serial://COM3:115200", Endpoint("serial", device="COM3", baud=115200)),
    ],
)
def test_parse_endpoint_accepts_known_forms(url: str, expected: Endpoint) -> None:
    ep = parse_endpoint(url)
    assert ep == expected
    assert parse_endpoint(str(ep)) == ep  # the canonical URL parses back to the same thing


def test_endpoint_properties() -> None:
    assert parse_endpoint("udp://:14540").is_loopback
    assert not parse_endpoint("udpin://0.0.0.0:14540").is_loopback
    assert parse_endpoint("tcpin://127.0.0.1:1").listens
    assert not parse_endpoint("udpout://127.0.0.1:1").listens
    assert str(parse_endpoint("udpin://[::1]:5")) == "udpin://[::1]:5"


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("http://127.0.0.1:80", "unknown scheme 'http'"),
        ("/dev/ttyUSB0", "missing scheme"),
        ("udpin://127.0.0.1", "missing port"),
        ("udpin://127.0.0.1:", "missing port"),
        ("udpin://127.0.0.1:abc", "port 'abc' is not a number"),
        ("udpin://127.0.0.1:70000", "port 70000 out of range [0, 65535]"),
        ("udpout://127.0.0.1:0", "port 0 out of range [1, 65535]"),
        ("tcp://127.0.0.1:-5", "port '-5' is not a number"),
        ("udpin://::1:14550", "IPv6 addresses must be bracketed"),
        ("udpin://[::1:14550", "missing port"),
        ("udpin://[zz::1]:14550", "invalid IPv6 address"),
        ("udpin://bad host:1", "invalid host 'bad host'"),
        ("serial://:57600", "missing serial device"),
        ("serial:///dev/ttyS0:0", "baud rate 0 must be positive"),
    ],
)
def test_parse_endpoint_rejects_bad_urls(url: str, reason: str) -> None:
    with pytest.raises(ValueError) as info:
        parse_endpoint(url)
    text = str(info.value)
    assert repr(url) in text
    assert reason in text
    assert "accepted forms: udpin://HOST:PORT" in text and "serial:///dev/ttyX" in text


# ---------------------------------------------------------------------------------------
# UDP


def test_udp_loopback_both_directions(opened: list[Transport]) -> None:
    server = open_transport("udpin://127.0.0.1:0")
    opened.append(server)
    client = open_transport(f"udpout://127.0.0.1:{server.local_address[1]}")
    opened.append(client)
    vehicle = MavConnection(server, system_id=1, component_id=1)
    gcs = MavConnection(client, system_id=245, component_id=190)

    assert vehicle.poll() == []  # nothing yet, and no peer to answer
    vehicle.send(heartbeat())
    assert server.stats.dropped_out == 1

    gcs.send(MAV.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    gcs.send(arm_command())
    got = poll_until(vehicle, 2)
    assert [r.name for r in got] == ["HEARTBEAT", "COMMAND_LONG"]
    cmd = got[1].msg
    assert cmd.command == 400 and cmd.param1 == 1.0
    assert all(math.isnan(getattr(cmd, f"param{k}")) for k in range(2, 8))
    assert (got[0].system_id, got[0].component_id) == (245, 190)
    assert got[0].peer == client.local_address
    assert got[1].raw == encode(arm_command(), system_id=245, component_id=190, seq=1)

    vehicle.send(heartbeat())
    vehicle.send(MAV.command_long_encode(245, 190, 512, 0, 148.0, *([math.nan] * 6)))
    back = poll_until(gcs, 2)
    assert [r.name for r in back] == ["HEARTBEAT", "COMMAND_LONG"]
    hb = back[0].msg
    assert (hb.type, hb.autopilot) == (mavlink2.MAV_TYPE_OCTOROTOR, mavlink2.MAV_AUTOPILOT_PX4)
    assert back[0].system_id == 1 and back[0].raw[0] == 0xFD
    assert math.isnan(back[1].msg.param7) and back[1].msg.param1 == 148.0
    assert vehicle.stats.messages_out == {"HEARTBEAT": 2, "COMMAND_LONG": 1}
    assert gcs.stats.messages_in == {"HEARTBEAT": 1, "COMMAND_LONG": 1}
    assert gcs.stats.loss_ratio() == 0.0
    assert server.stats.packets_in == 2 and client.stats.packets_in == 2


def test_udpin_tracks_several_peers(opened: list[Transport]) -> None:
    clock = FakeClock()
    server = UdpTransport("127.0.0.1", 0, listen=True, max_peers=3, peer_timeout_s=5.0,
                          clock=clock)
    opened.append(server)
    port = server.local_address[1]
    clients = [UdpTransport("127.0.0.1", port, listen=False) for _ in range(2)]
    opened.extend(clients)
    vehicle = MavConnection(server, system_id=1, component_id=1)
    gcs = [MavConnection(c, system_id=255, component_id=190 + k) for k, c in enumerate(clients)]

    for g in gcs:
        g.send(heartbeat(mavlink2.MAV_AUTOPILOT_INVALID))
    got = poll_until(vehicle, 2)
    addrs = [c.local_address for c in clients]
    assert {r.peer for r in got} == set(addrs) == set(server.peers)
    assert server.last_peer == got[-1].peer
    assert len(vehicle.stats.sources) == 2  # keyed by peer and ids

    vehicle.send(heartbeat())  # fan-out to both
    assert [len(poll_until(g, 1)) for g in gcs] == [1, 1]
    vehicle.send_to(heartbeat(), addrs[1])  # one only
    assert len(poll_until(gcs[1], 1)) == 1
    assert gcs[0].poll(0.05) == []

    clock.t_s = 4.0
    gcs[1].send(heartbeat(mavlink2.MAV_AUTOPILOT_INVALID))
    poll_until(vehicle, 1)
    clock.t_s = 6.0  # the first client has been silent for 6 s > 5 s
    assert server.peers == (addrs[1],)


def test_udpin_forgets_least_recent_peer_beyond_max(opened: list[Transport]) -> None:
    server = UdpTransport("127.0.0.1", 0, listen=True, max_peers=2)
    opened.append(server)
    clients = [UdpTransport("127.0.0.1", server.local_address[1], listen=False) for _ in range(3)]
    opened.extend(clients)
    for c in clients:
        c.send(b"x")
        deadline = time.monotonic() + 2.0
        while not server.recv(0.02) and time.monotonic() < deadline:
            pass
    assert server.peers == (clients[1].local_address, clients[2].local_address)


def test_address_in_use_is_a_clear_error(opened: list[Transport]) -> None:
    first = open_transport("udpin://127.0.0.1:0")
    opened.append(first)
    port = first.local_address[1]
    with pytest.raises(TransportError) as info:
        open_transport(f"udpin://127.0.0.1:{port}")
    assert str(info.value) == f"address 127.0.0.1:{port} already in use"
    assert isinstance(info.value, OSError) and info.value.errno == errno.EADDRINUSE

    server = open_transport("tcpin://127.0.0.1:0")
    opened.append(server)
    tcp_port = server.local_address[1]
    with pytest.raises(TransportError, match=f"^address 127.0.0.1:{tcp_port} already in use$"):
        TcpTransport("127.0.0.1", tcp_port, listen=True)


def test_closed_transport_and_missing_serial_device(opened: list[Transport]) -> None:
    t = open_transport("udpin://127.0.0.1:0")
    t.close()
    t.close()  # idempotent
    with pytest.raises(TransportError, match="closed"):
        t.send(b"x")
    with pytest.raises(TransportError, match="closed"):
        t.recv()
    with pytest.raises(TransportError, match="cannot open serial device /dev/nonexistent-tty"):
        open_transport("serial:///dev/nonexistent-tty:921600")


def test_udpout_to_a_dead_port_costs_nothing(opened: list[Transport]) -> None:
    """A udpout target nobody listens on (a ground station not started): the kernel answers
    each datagram with ICMP port unreachable. As PX4's and pymavlink's unconnected sockets,
    ours sees none of it: every send goes out, no error is counted, and the socket never
    turns readable (a connected one would wake its reader with ECONNREFUSED each time, and
    fail the next send)."""
    import select

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    dead_port = probe.getsockname()[1]
    probe.close()  # nobody listens there now: the kernel answers ICMP port unreachable
    out = open_transport(f"udpout://127.0.0.1:{dead_port}")
    opened.append(out)
    assert isinstance(out, UdpTransport) and out.local_address[0] == "127.0.0.1"
    fd = out.filenos()[0]
    for _ in range(5):
        out.send(b"\xfd" * 10)
        assert select.select([fd], [], [], 0.02)[0] == []
        assert out.recv(0.0) == []
    assert out.stats.packets_out == 5 and out.stats.dropped_out == 0
    assert out.stats.errors == 0 and out.stats.last_error == ""


def test_udpout_takes_only_its_targets_datagrams(opened: list[Transport]) -> None:
    """The udpout socket is not connected, so anyone can reach its port: only what comes
    from the target is received; the rest is counted and dropped."""
    target = UdpTransport("127.0.0.1", 0, listen=True)
    opened.append(target)
    out = UdpTransport("127.0.0.1", target.local_address[1], listen=False)
    opened.append(out)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        stranger.sendto(b"not from the target", out.local_address)
        out.send(b"hello")
        deadline = time.monotonic() + 2.0
        while not target.peers and time.monotonic() < deadline:
            target.recv(0.05)
        target.send(b"reply")
        got: list = []
        while not got and time.monotonic() < deadline:
            got = out.recv(0.05)
    finally:
        stranger.close()
    assert got == [(b"reply", ("127.0.0.1", target.local_address[1]))]
    assert out.stats.foreign_in == 1 and out.stats.packets_in == 1


# ---------------------------------------------------------------------------------------
# TCP


def test_tcp_client_server_exchange_and_reconnect(opened: list[Transport]) -> None:
    server = TcpTransport("127.0.0.1", 0, listen=True)
    opened.append(server)
    port = server.local_address[1]
    client = open_transport(f"tcp://127.0.0.1:{port}", reconnect_interval_s=0.05)
    opened.append(client)
    assert isinstance(client, TcpTransport) and client.wait_connected(2.0)
    vehicle = MavConnection(server, system_id=1, component_id=1)
    gcs = MavConnection(client, system_id=255, component_id=190)

    gcs.send(arm_command())
    got = poll_until(vehicle, 1)
    assert [r.name for r in got] == ["COMMAND_LONG"] and math.isnan(got[0].msg.param2)
    assert server.peers == (got[0].peer,)
    for i in range(20):
        vehicle.send(attitude(i))
    back = poll_until(gcs, 20)
    assert [r.msg.time_boot_ms for r in back] == [10 * i for i in range(20)]

    # a frame split over two writes is reassembled from the byte stream
    frame = encode(heartbeat(), system_id=1, component_id=1, seq=20)
    server.send(frame[:7])
    time.sleep(0.01)
    assert gcs.poll(0.05) == [] and gcs.pending_bytes() == 7
    server.send(frame[7:])
    assert [r.raw for r in poll_until(gcs, 1)] == [frame]

    # the server goes away and comes back on the same port: the client reconnects
    server.close()
    deadline = time.monotonic() + 2.0
    while client.connected and time.monotonic() < deadline:
        client.recv(0.02)
    assert not client.connected
    gcs.send(heartbeat())  # dropped while disconnected, not raised
    assert client.stats.dropped_out >= 1
    server2 = TcpTransport("127.0.0.1", port, listen=True)
    opened.append(server2)
    assert client.wait_connected(2.0) and client.connects == 2
    gcs.send(heartbeat(mavlink2.MAV_AUTOPILOT_INVALID))
    assert [r.name for r in poll_until(MavConnection(server2, system_id=1, component_id=1), 1)] \
        == ["HEARTBEAT"]


def test_tcp_server_serves_several_clients(opened: list[Transport]) -> None:
    server = open_transport("tcpin://127.0.0.1:0")
    opened.append(server)
    clients = [TcpTransport("127.0.0.1", server.local_address[1], listen=False)
               for _ in range(2)]
    opened.extend(clients)
    assert all(c.wait_connected(2.0) for c in clients)
    vehicle = MavConnection(server, system_id=1, component_id=1)
    gcs = [MavConnection(c, system_id=255, component_id=190 + k) for k, c in enumerate(clients)]
    for g in gcs:
        g.send(heartbeat(mavlink2.MAV_AUTOPILOT_INVALID))
    got = poll_until(vehicle, 2)
    assert sorted(r.component_id for r in got) == [190, 191]
    assert set(server.peers) == {r.peer for r in got} and len(server.peers) == 2
    with pytest.raises(TransportError, match="3 file descriptors"):
        server.fileno()  # two clients + listener: select on filenos() instead
    vehicle.send(attitude(5))
    assert [poll_until(g, 1)[0].msg.time_boot_ms for g in gcs] == [50, 50]
    peer_191 = next(r.peer for r in got if r.component_id == 191)
    vehicle.send_to(attitude(6), peer_191)
    assert poll_until(gcs[1], 1)[0].msg.time_boot_ms == 60 and gcs[0].poll(0.05) == []


def test_tcp_client_gives_up_after_max_attempts(opened: list[Transport]) -> None:
    probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    client = TcpTransport("127.0.0.1", port, listen=False, reconnect_interval_s=0.0,
                          max_reconnect_attempts=2)
    opened.append(client)
    assert not client.wait_connected(0.3)
    assert client.stats.errors == 3  # first attempt + 2 retries, all refused
    assert "ECONNREFUSED" in client.stats.last_error


# ---------------------------------------------------------------------------------------
# memory transport with faults


def test_memory_pair_is_clean_by_default() -> None:
    a, b = MemoryTransport.pair()
    ca = MavConnection(a, system_id=1, component_id=1)
    cb = MavConnection(b, system_id=2, component_id=1)
    ca.send(heartbeat())
    got = cb.poll()
    assert [r.name for r in got] == ["HEARTBEAT"] and got[0].peer == "a"
    b.close()
    ca.send(heartbeat())  # to a closed peer: dropped, counted
    assert a.stats.dropped_out == 1 and a.peers == ()


def test_memory_loss_and_reordering_follow_the_seed() -> None:
    n, loss, reorder = 2000, 0.3, 0.1
    clock = FakeClock()
    imp = LinkImpairment(loss=loss, reorder=reorder, latency_s=0.002, jitter_s=0.001,
                         reorder_delay_s=0.02)
    a, b = MemoryTransport.pair(imp, seed=7, clock=clock, sleep=clock.sleep)
    tx = MavConnection(a, system_id=1, component_id=1, clock=clock)
    rx = MavConnection(b, system_id=255, component_id=190, clock=clock)
    received: list[int] = []
    for i in range(n):
        tx.send(attitude(i))
        clock.t_s += 0.001
        received += [r.msg.time_boot_ms // 10 for r in rx.poll()]
    clock.t_s += 1.0
    received += [r.msg.time_boot_ms // 10 for r in rx.poll()]

    # the same seed drives the same four uniforms per packet: recompute the expectation
    u = np.random.default_rng([7, 0]).random((n, 4))
    expected_lost = int(np.sum(u[:, 0] < loss))
    assert a.faults.dropped == expected_lost
    assert a.faults.reordered == int(np.sum((u[:, 0] >= loss) & (u[:, 2] < reorder)))
    assert abs(expected_lost - loss * n) < 4.0 * math.sqrt(n * loss * (1 - loss))
    assert sorted(received) == [i for i in range(n) if u[i, 0] >= loss]
    assert received != sorted(received)  # reordering happened
    src = rx.stats.sources[("a", 1, 1)]
    assert src.out_of_order > 0
    # sequence accounting recovers the loss (late packets are not counted lost); only
    # packets dropped at the very end, with nothing after them, go unnoticed
    trailing = len(list(itertools.takewhile(lambda x: x < loss, u[::-1, 0])))
    assert src.lost == expected_lost - trailing
    assert rx.stats.loss_ratio() == pytest.approx(loss, abs=0.04)


def test_memory_duplicates_are_counted_by_sequence() -> None:
    a, b = MemoryTransport.pair(LinkImpairment(duplicate=0.25), seed=3)
    tx = MavConnection(a, system_id=1, component_id=1)
    rx = MavConnection(b, system_id=2, component_id=1)
    for _ in range(400):
        tx.send(heartbeat())
    got = rx.poll()
    assert len(got) == 400 + a.faults.duplicated and a.faults.duplicated > 50
    src = rx.stats.sources[("a", 1, 1)]
    assert (src.duplicates, src.lost, src.out_of_order) == (a.faults.duplicated, 0, 0)


def test_retry_loop_gets_every_command_through_a_lossy_link() -> None:
    clock = FakeClock()
    imp = LinkImpairment(loss=0.3, reorder=0.2, latency_s=0.005, reorder_delay_s=0.03)
    a, b = MemoryTransport.pair(imp, seed=11, clock=clock, sleep=clock.sleep)
    gcs = MavConnection(a, system_id=245, component_id=190, clock=clock)
    vehicle = MavConnection(b, system_id=1, component_id=1, clock=clock)
    acked: set[int] = set()
    attempts = 0
    for cmd_id in range(100, 160):  # MAVSDK-style: resend every 0.5 s... here every 20 ms
        for _ in range(50):
            attempts += 1
            gcs.send(MAV.command_long_encode(1, 1, cmd_id, 0, *([math.nan] * 7)))
            deadline = clock.t_s + 0.02
            while clock.t_s < deadline and cmd_id not in acked:
                for r in vehicle.poll(0.002):
                    vehicle.send(MAV.command_ack_encode(r.msg.command, 0))
                acked.update(r.msg.command for r in gcs.poll(0.002))
            if cmd_id in acked:
                break
    assert acked == set(range(100, 160))
    # a round trip survives with p = 0.7² ≈ 0.49, so about twice as many attempts as commands
    assert 60 < attempts < 60 * 3.5


def test_link_impairment_validation() -> None:
    with pytest.raises(ValueError, match=r"loss = 1.5: must be in \[0, 1\]"):
        LinkImpairment(loss=1.5)
    with pytest.raises(ValueError, match="latency_s"):
        LinkImpairment(latency_s=-1.0)


# ---------------------------------------------------------------------------------------
# parser robustness


def valid_frames(count: int, rng: np.random.Generator) -> list[bytes]:
    """A mix of MAVLink 2 HEARTBEAT/ATTITUDE/COMMAND_LONG frames and MAVLink 1 HEARTBEATs."""
    frames = []
    for seq in range(count):
        kind = int(rng.integers(4))
        msg = [heartbeat(), attitude(seq), arm_command(), heartbeat()][kind]
        frames.append(encode(msg, system_id=1, component_id=1, seq=seq, force_mavlink1=kind == 3))
    return frames


def receiver() -> MavConnection:
    return MavConnection(MemoryTransport.pair()[0], system_id=255, component_id=190)


def test_parser_survives_random_bytes() -> None:
    rng = np.random.default_rng(2024)
    rx = receiver()
    total = decoded_bytes = 0
    for _ in range(10_000):
        junk = rng.integers(0, 256, size=int(rng.integers(0, 64)), dtype=np.uint8).tobytes()
        total += len(junk)
        got = rx.feed(junk)
        decoded_bytes += sum(len(r.raw) for r in got)
    # a random string passes CRC_EXTRA by chance about once in 65536 candidates
    assert rx.stats.received <= 2
    assert rx.stats.bytes_discarded + decoded_bytes == total
    assert rx.stats.bad_frames + rx.stats.crc_errors > 100


@pytest.mark.parametrize("datagram", [True, False])
def test_parser_recovers_every_valid_frame_between_faults(datagram: bool) -> None:
    rng = np.random.default_rng(5)
    frames = valid_frames(600, rng)
    stream = bytearray()
    injected = {"noise_bytes": 0, "truncated": 0, "crc": 0, "unknown": 0}
    unknown_frame = encode(ardupilotmega.MAVLink_ahrs_message(0, 0, 0, 0, 0, 0, 0),
                           system_id=1, component_id=1, dialect=ardupilotmega)
    for k, frame in enumerate(frames[:-10]):  # the last frames stay clean (stream tail)
        fault = k % 5
        if fault == 1:  # noise without start bytes between frames
            noise = bytes(int(b) for b in rng.integers(0, 0xFD, size=int(rng.integers(1, 30))))
            stream += noise
            injected["noise_bytes"] += len(noise)
        elif fault == 2:  # a frame cut short
            other = frames[int(rng.integers(len(frames)))]
            stream += other[: int(rng.integers(1, len(other) - 1))]
            injected["truncated"] += 1
        elif fault == 3:  # a frame with a flipped CRC bit
            bad = bytearray(frames[int(rng.integers(len(frames)))])
            bad[-1 - int(rng.integers(2))] ^= 1 << int(rng.integers(8))
            stream += bad
            injected["crc"] += 1
        elif fault == 4 and k % 25 == 4:  # an id the common dialect does not have
            stream += unknown_frame
            injected["unknown"] += 1
        stream += frame
    for frame in frames[-10:]:
        stream += frame

    rx = receiver()
    got: list[ReceivedMessage] = []
    if datagram:
        got = rx.feed(bytes(stream))
    else:  # arbitrary read boundaries, as TCP or a serial port deliver them
        cuts = np.sort(rng.integers(0, len(stream), size=300))
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(stream)], strict=True):
            got += rx.feed(bytes(stream[lo:hi]), datagram=False)
        assert rx.pending_bytes() == 0

    assert [r.raw for r in got] == frames
    assert sum(1 for r in got if r.raw[0] == 0xFE) > 100  # MAVLink 1 frames decoded too
    s = rx.stats
    assert s.crc_errors == injected["crc"]
    assert s.bad_frames == injected["truncated"]
    assert s.unknown_ids == injected["unknown"]
    assert s.bytes_discarded == len(stream) - sum(len(f) for f in frames)
    assert s.messages_in["HEARTBEAT"] + s.messages_in["ATTITUDE"] \
        + s.messages_in["COMMAND_LONG"] == len(frames)
    src = s.sources[("feed", 1, 1)]
    assert (src.received, src.lost, src.duplicates) == (600, 0, 0)


def test_parser_handles_noise_with_start_bytes_between_frames() -> None:
    rng = np.random.default_rng(9)
    frames = valid_frames(2000, rng)
    rx = receiver()
    got: list[ReceivedMessage] = []
    for frame in frames:
        junk = rng.integers(0, 256, size=int(rng.integers(0, 40)), dtype=np.uint8).tobytes()
        got += rx.feed(junk + frame, datagram=False)  # one long stream
    # every frame arrives, in order, as soon as its last byte has (nothing held back by a
    # false start in the noise before it); with this seed no noise passes the CRC by chance
    assert [r.raw for r in got] == frames
    assert rx.pending_bytes() == 0
    assert rx.stats.bad_frames + rx.stats.crc_errors + rx.stats.unknown_ids > 100


def test_unknown_ids_delivered_when_accepted_and_decoded_by_a_wider_dialect() -> None:
    frame = encode(ardupilotmega.MAVLink_ahrs_message(0.1, 0, 0, 0, 0, 0.5, 0.25),
                   system_id=1, component_id=1, dialect=ardupilotmega)
    hb = encode(heartbeat())
    router = MavConnection(MemoryTransport.pair()[0], system_id=1, component_id=2,
                           accept_unknown=True)
    got = router.feed(frame + hb)
    assert [r.name for r in got] == ["UNKNOWN_163", "HEARTBEAT"] and got[0].raw == frame
    wide = MavConnection(MemoryTransport.pair()[0], system_id=1, component_id=2,
                         dialect=ardupilotmega)
    (r,) = wide.feed(frame)
    assert r.name == "AHRS" and r.msg.error_yaw == pytest.approx(0.25)


def test_streams_of_two_peers_are_not_interleaved() -> None:
    rx = receiver()
    f1 = encode(attitude(1), system_id=1, component_id=1)
    f2 = encode(heartbeat(), system_id=2, component_id=1)
    assert rx.feed(f1[:10], "p1", datagram=False) == []
    assert rx.feed(f2[:5], "p2", datagram=False) == []
    (r2,) = rx.feed(f2[5:], "p2", datagram=False)
    (r1,) = rx.feed(f1[10:], "p1", datagram=False)
    assert (r1.raw, r1.peer, r2.raw, r2.peer) == (f1, "p1", f2, "p2")
    assert rx.stats.bad_frames == rx.stats.crc_errors == 0


def test_datagram_cut_frame_is_not_completed_by_the_next_datagram() -> None:
    rx = receiver()
    f = encode(attitude(3))
    assert rx.feed(f[:12]) == [] and rx.stats.bad_frames == 1
    assert rx.feed(f[12:]) == []
    assert [r.raw for r in rx.feed(f)] == [f]
    assert rx.stats.bytes_discarded == len(f)


def test_source_stats_sequence_accounting() -> None:
    s = SourceStats()
    for seq in [250, 251, 252, 253, 254, 255, 0, 1]:  # wraps without loss
        s.update(seq)
    assert (s.received, s.lost) == (8, 0)
    for seq in [2, 5, 3, 4, 4, 9]:  # 3 and 4 late, 4 twice, 6..8 lost
        s.update(seq)
    assert (s.lost, s.out_of_order, s.duplicates) == (3, 2, 1)
    assert s.loss_ratio == pytest.approx(3 / 17)


def test_connection_rejects_bad_ids_and_v1_dialect() -> None:
    from pymavlink.dialects.v10 import common as v10

    t = MemoryTransport.pair()[0]
    with pytest.raises(ValueError, match=r"system_id = 256 must be an integer in \[0, 255\]"):
        MavConnection(t, system_id=256, component_id=1)
    with pytest.raises(ValueError, match="needs a pymavlink.dialects.v20 module"):
        MavConnection(t, system_id=1, component_id=1, dialect=v10)


def test_signing_hooks_pass_through_pymavlink() -> None:
    a, b = MemoryTransport.pair()
    tx = MavConnection(a, system_id=1, component_id=1)
    rx = MavConnection(b, system_id=2, component_id=1)
    for c in (tx, rx):
        c.mav.signing.secret_key = bytes(range(32))
        c.mav.signing.timestamp = 1
    tx.mav.signing.sign_outgoing = True
    tx.send(heartbeat())
    (r,) = rx.poll()
    assert r.msg.get_signed() and len(r.raw) == 21 + 13  # signature block delimited
    rx.mav.signing.secret_key = bytes(32)  # wrong key: rejected and counted, not delivered
    tx.send(heartbeat())
    assert rx.poll() == [] and rx.stats.signature_errors == 1 and rx.stats.crc_errors == 0
