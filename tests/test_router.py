"""mavlink_bridge.router and the `mavlink-bridge` CLI: routing rules, de-duplication, seeded
impairment, statistics; in memory (fake clock), on UDP loopback and as a process in front of
`sitl-plant`. Ports are always the OS's free ones (bound to port 0), never MAVLink's defaults."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from companion.params import ConfigError
from mavlink_bridge.connection import MavConnection, encode
from mavlink_bridge.router import ImpairedTransport, Router, link_seed, write_json_atomic
from mavlink_bridge.transport import LinkImpairment, MemoryTransport, UdpTransport

IDS = {"autopilot": (1, 1), "gcs": (255, 190), "companion": (1, 191)}
MAV_CMD_REQUEST_MESSAGE = 512


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


def heartbeat(conn: MavConnection, autopilot: int = 12) -> bytes:
    return conn.send(conn.mav.heartbeat_encode(14, autopilot, 0, 0, 3))


def command_long(conn: MavConnection, target: tuple[int, int], command: int = 400) -> bytes:
    return conn.send(conn.mav.command_long_encode(*target, command, 0, 1, 0, 0, 0, 0, 0, 0))


class Net:
    """A router with three in-memory links and a client MavConnection at the far end of each."""

    def __init__(self, impairments: dict[str, LinkImpairment] | None = None, *, seed: int = 7,
                 **router_options: object) -> None:
        self.clock = FakeClock()
        self.clients: dict[str, MavConnection] = {}
        links = []
        for name, (sysid, compid) in IDS.items():
            far, near = MemoryTransport.pair(clock=self.clock, sleep=self.clock.sleep,
                                             names=(f"{name}-client", name))
            transport = near
            if impairments and name in impairments:
                transport = ImpairedTransport(near, impairments[name],
                                              seed=link_seed(seed, name), clock=self.clock)
            links.append((name, MavConnection(transport, system_id=0, component_id=0,
                                              clock=self.clock, accept_unknown=True)))
            self.clients[name] = MavConnection(far, system_id=sysid, component_id=compid,
                                               clock=self.clock)
        self.router = Router(links, clock=self.clock, sleep=self.clock.sleep,
                             **router_options)  # type: ignore[arg-type]

    def __getitem__(self, name: str) -> MavConnection:
        return self.clients[name]

    def deliver(self) -> dict[str, list[str]]:
        """Let the router forward what is pending; return what each client received (names)."""
        self.router.step(0.0)
        return {name: [rx.name for rx in c.poll()] for name, c in self.clients.items()}

    def hello(self) -> None:
        """Every client sends a heartbeat so the router learns where everyone lives."""
        for name in IDS:
            heartbeat(self.clients[name], 12 if name == "autopilot" else 8)
        self.deliver()


def test_heartbeat_reaches_every_other_link_byte_for_byte():
    net = Net()
    raw = heartbeat(net["autopilot"])
    net.router.step(0.0)
    got = {name: net[name].poll() for name in IDS}
    assert got["autopilot"] == []  # never back where it came from
    for name in ("gcs", "companion"):
        assert [rx.raw for rx in got[name]] == [raw]  # not re-encoded: seq, ids, CRC kept
        assert got[name][0].system_id == 1 and got[name][0].msg.autopilot == 12
    assert [(r.system_id, r.component_id, r.links) for r in net.router.routes] == [
        (1, 1, ("autopilot",))]


def test_targeted_messages_reach_only_their_target():
    net = Net()
    net.hello()
    assert {(r.system_id, r.component_id): r.links for r in net.router.routes} == {
        (1, 1): ("autopilot",), (1, 191): ("companion",), (255, 190): ("gcs",)}
    command_long(net["gcs"], (1, 1))
    assert net.deliver() == {"autopilot": ["COMMAND_LONG"], "gcs": [], "companion": []}
    ack = net["autopilot"].mav.command_ack_encode(400, 0, 0, 0, 255, 190)
    net["autopilot"].send(ack)
    assert net.deliver() == {"autopilot": [], "gcs": ["COMMAND_ACK"], "companion": []}
    ack = net["autopilot"].mav.command_ack_encode(400, 0, 0, 0, 255, 0)  # any component of 255
    net["autopilot"].send(ack)
    assert net.deliver() == {"autopilot": [], "gcs": ["COMMAND_ACK"], "companion": []}
    command_long(net["gcs"], (1, 191))
    assert net.deliver() == {"autopilot": [], "gcs": [], "companion": ["COMMAND_LONG"]}
    # the companion talks to the autopilot without the GCS hearing it
    command_long(net["companion"], (1, 1))
    assert net.deliver() == {"autopilot": ["COMMAND_LONG"], "gcs": [], "companion": []}


def test_component_broadcast_and_unseen_component_go_to_every_link_of_the_system():
    net = Net()
    net.hello()
    command_long(net["gcs"], (1, 0))
    assert net.deliver() == {"autopilot": ["COMMAND_LONG"], "gcs": [],
                             "companion": ["COMMAND_LONG"]}
    command_long(net["gcs"], (1, 100))  # a camera of system 1 that has not spoken yet
    assert net.deliver() == {"autopilot": ["COMMAND_LONG"], "gcs": [],
                             "companion": ["COMMAND_LONG"]}
    # broadcasts (no target field, or target 0) reach all others
    net["gcs"].send(net["gcs"].mav.param_request_list_encode(0, 0))
    assert net.deliver() == {"autopilot": ["PARAM_REQUEST_LIST"], "gcs": [],
                             "companion": ["PARAM_REQUEST_LIST"]}
    net["companion"].send(net["companion"].mav.statustext_encode(6, b"hello"))
    assert net.deliver() == {"autopilot": ["STATUSTEXT"], "gcs": ["STATUSTEXT"],
                             "companion": []}
    assert net.router.unknown_target_count == 0


@pytest.mark.parametrize("policy", ["flood", "drop"])
def test_unknown_target_is_flooded_or_dropped(policy):
    net = Net(unknown_target=policy)
    net.hello()
    command_long(net["gcs"], (42, 1))  # no system 42 anywhere
    expected = ["COMMAND_LONG"] if policy == "flood" else []
    assert net.deliver() == {"autopilot": expected, "gcs": [], "companion": expected}
    snap = net.router.snapshot()
    assert snap.unknown_target == 1 and snap.link("gcs").unknown_target == 1


def test_source_seen_on_a_link_is_not_sent_back_there():
    # the autopilot is reachable over two links (e.g. two radios): its frames reach the GCS once
    # and never go from one radio link to the other
    clock = FakeClock()
    ap_a, r_a = MemoryTransport.pair(clock=clock, names=("ap-a", "radio-a"))
    ap_b, r_b = MemoryTransport.pair(clock=clock, names=("ap-b", "radio-b"))
    gcs_far, r_g = MemoryTransport.pair(clock=clock, names=("gcs-client", "gcs"))
    router = Router([(n, MavConnection(t, system_id=0, component_id=0, clock=clock))
                     for n, t in (("radio-a", r_a), ("radio-b", r_b), ("gcs", r_g))], clock=clock)
    gcs = MavConnection(gcs_far, system_id=255, component_id=190, clock=clock)
    for seq in (9, 10):
        frame = encode(mavlink2.MAVLink_heartbeat_message(14, 12, 0, 0, 3, 3), seq=seq)
        ap_a.send(frame)
        ap_b.send(frame)  # the same frame over the second radio
        router.step(0.0)
        assert [rx.raw for rx in gcs.poll()] == [frame]
        # the first frame teaches the router that 1/1 lives behind radio-a only, so radio-b
        # gets it; from then on 1/1 is known on both and nothing crosses between them
        assert len(ap_b.recv()) == (1 if seq == 9 else 0) and ap_a.recv() == []
    assert router.duplicates == 2 and router.snapshot().link("radio-b").duplicates == 2
    heartbeat(gcs)
    router.step(0.0)
    assert len(ap_a.recv()) == 1 and len(ap_b.recv()) == 1  # the GCS reaches both radios


def test_duplicates_within_the_window_are_forwarded_once():
    net = Net(dedup_window_s=0.2)
    raw = heartbeat(net["autopilot"])
    net["autopilot"].transport.send(raw)  # the network duplicated it
    assert net.deliver()["gcs"] == ["HEARTBEAT"]
    net.clock.t = 0.1
    net["autopilot"].transport.send(raw)
    assert net.deliver()["gcs"] == []
    assert net.router.duplicates == 2
    net.clock.t = 0.5  # outside the window: a genuine repetition (seq wrapped) goes through
    net["autopilot"].transport.send(raw)
    assert net.deliver()["gcs"] == ["HEARTBEAT"]
    # frames differing only in seq are distinct messages
    heartbeat(net["autopilot"])
    heartbeat(net["autopilot"])
    assert net.deliver()["gcs"] == ["HEARTBEAT", "HEARTBEAT"]
    assert net.router.snapshot().link("autopilot").duplicates == 2


def test_identical_frames_after_a_sequence_wrap_are_not_duplicates():
    """A static message at a high rate (a lockstep plant on the ground): after 256 frames the
    sender's seq wraps and the same bytes come again within the window — a new message."""
    net = Net(dedup_window_s=0.2)
    ap = net["autopilot"]
    first = ap.send(ap.mav.heartbeat_encode(14, 12, 0, 0, 3))
    for _ in range(255):
        ap.send(ap.mav.system_time_encode(0, 1))  # 255 others: seq back to the first's
    again = ap.send(ap.mav.heartbeat_encode(14, 12, 0, 0, 3))
    assert again == first  # byte for byte, within the window (the fake clock stands still)
    got = net.deliver()["gcs"]
    assert got.count("HEARTBEAT") == 2 and len(got) == 257
    assert net.router.duplicates == 0
    ap.transport.send(again)  # but a network copy right after is still one
    assert net.deliver()["gcs"] == []
    assert net.router.duplicates == 1


def test_unknown_message_ids_are_forwarded_untouched():
    net = Net()
    frame = bytearray(encode(mavlink2.MAVLink_heartbeat_message(14, 12, 0, 0, 3, 3), seq=3))
    frame[7:10] = (60000).to_bytes(3, "little")  # an id common.xml lacks: no CRC to check
    net["autopilot"].transport.send(bytes(frame))
    net.router.step(0.0)
    got = net["gcs"].transport.recv()
    assert [data for data, _ in got] == [bytes(frame)]


def _surviving_seqs(loss: float, n: int, seed: int) -> tuple[list[int], Router, MavConnection]:
    net = Net({"gcs": LinkImpairment(loss=loss)}, seed=seed)
    seqs = []
    for k in range(n):
        net.clock.t = 0.001 * k  # 1 kHz: identical heartbeats recur (seq wraps) after 0.256 s
        heartbeat(net["autopilot"])
        if k % 50 == 49:
            net.router.step(0.0)
            seqs += [rx.msg.get_seq() for rx in net["gcs"].poll()]
    return seqs, net.router, net["gcs"]


def test_injected_loss_is_seeded_and_counted_exactly():
    n, loss, seed = 1000, 0.2, 3
    seqs, router, gcs = _surviving_seqs(loss, n, seed)
    snap = router.snapshot()
    dropped = snap.link("gcs").injected_dropped
    # exact: the fate of the k-th packet is the k-th loss uniform of the link's stream
    draws = np.random.default_rng(link_seed(seed, "gcs")).random(4 * n)[0::4]
    assert dropped == int(np.sum(draws < loss))
    assert len(seqs) == n - dropped
    assert abs(dropped - loss * n) < 4 * (n * loss * (1 - loss)) ** 0.5
    assert snap.link("gcs").messages_out == n  # handed to the link; the impairment ate some
    assert snap.link("companion").injected_dropped == 0
    # sequence numbers travel untouched, so the client's loss estimate sees exactly the drops
    # (a loss after the last delivered frame is invisible to it)
    last_kept = int(np.nonzero(draws >= loss)[0][-1])
    src = gcs.stats.sources[("gcs", 1, 1)]
    assert src.lost == int(np.sum(draws[: last_kept + 1] < loss)) and src.duplicates == 0
    assert seqs == _surviving_seqs(loss, n, seed)[0]  # same seed, same input: same survivors
    assert seqs != _surviving_seqs(loss, n, seed + 1)[0]


def test_injected_latency_and_jitter_delay_delivery_on_the_router_clock():
    net = Net({"gcs": LinkImpairment(latency_s=0.040)})
    heartbeat(net["autopilot"])
    assert net.deliver() == {"autopilot": [], "gcs": [], "companion": ["HEARTBEAT"]}
    assert net.router.next_due_s() == pytest.approx(0.040)
    net.clock.t = 0.0399
    assert net.deliver()["gcs"] == []
    net.clock.t = 0.0400
    assert net.deliver()["gcs"] == ["HEARTBEAT"]
    assert net.router.next_due_s() == float("inf")

    net = Net({"gcs": LinkImpairment(latency_s=0.020, jitter_s=0.010, duplicate=0.5)})
    for _ in range(200):
        heartbeat(net["autopilot"])
    net.router.step(0.0)
    arrivals: list[float] = []
    while net.clock.t < 0.05:
        net.clock.t = round(net.clock.t + 0.0005, 6)
        net.router.step(0.0)
        arrivals += [net.clock.t] * len(net["gcs"].poll())
    faults = net.router.links[1].transport.faults
    assert len(arrivals) == 200 + faults.duplicated and 60 < faults.duplicated < 140
    assert 0.020 <= min(arrivals) and max(arrivals) <= 0.0305


def test_run_releases_delayed_packets_on_an_injected_clock():
    net = Net({"gcs": LinkImpairment(latency_s=0.25)})
    heartbeat(net["autopilot"])
    net.router.run(duration_s=0.2)
    assert net["gcs"].poll() == [] and net.clock.t == pytest.approx(0.2)
    net.router.run(duration_s=0.1)
    assert [rx.name for rx in net["gcs"].poll()] == ["HEARTBEAT"]
    assert 0.25 <= net.clock.t <= 0.3 + 1e-9


def test_snapshot_rates_sources_and_json(tmp_path):
    net = Net()
    net.hello()
    for k in range(10):
        net.clock.t = 0.1 * (k + 1)
        heartbeat(net["autopilot"])
        net.deliver()
    snap = net.router.snapshot()
    ap = snap.link("autopilot")
    assert ap.messages_in == 11 and dict(ap.rates_in_hz)["HEARTBEAT"] == pytest.approx(11.0)
    gcs = snap.link("gcs")  # 11 autopilot heartbeats + the companion's hello
    assert gcs.messages_out == 12 and gcs.bytes_out == 12 * 21
    assert [(s.system_id, s.component_id, s.received, s.lost) for s in ap.sources] == [
        (1, 1, 11, 0)]
    path = tmp_path / "stats.json"
    write_json_atomic(path, snap.to_json())
    data = json.loads(path.read_text())
    assert data["links"]["gcs"]["messages_out"] == 12
    assert data["links"]["autopilot"]["rates_in_hz"]["HEARTBEAT"] == pytest.approx(11.0)
    assert {"system_id": 255, "component_id": 190, "links": ["gcs"]} in data["routes"]
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind
    net.clock.t = 2.0
    assert net.router.snapshot().link("autopilot").rates_in_hz == ()  # nothing since


def test_router_configuration_errors():
    a, b = MemoryTransport.pair()
    conn = MavConnection(a, system_id=0, component_id=0)
    with pytest.raises(ConfigError, match="at least 2 links"):
        Router([("x", conn)])
    with pytest.raises(ConfigError, match="given twice"):
        Router([("x", conn), ("x", MavConnection(b, system_id=0, component_id=0))])
    with pytest.raises(ConfigError, match="dedup_window_s"):
        Router([("x", conn), ("y", MavConnection(b, system_id=0, component_id=0))],
               dedup_window_s=-1.0)


# ---------------------------------------------------------------------------------------------
# real UDP loopback


def _udp_client(port: int, sysid: int, compid: int) -> MavConnection:
    return MavConnection(UdpTransport("127.0.0.1", port, listen=False), system_id=sysid,
                         component_id=compid)


def _wait(conn: MavConnection, name: str, timeout_s: float, router: Router | None = None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if router is not None:
            router.step(0.002)
        for rx in conn.poll(0.0 if router is not None else 0.01):
            if rx.name == name:
                return rx
    return None


def test_udp_loopback_routing_and_latency():
    transports = {name: UdpTransport("127.0.0.1", 0, listen=True) for name in IDS}
    impaired = ImpairedTransport(transports["gcs"], LinkImpairment(latency_s=0.030), seed=1)
    links = [(name, MavConnection(impaired if name == "gcs" else t, system_id=0,
                                  component_id=0)) for name, t in transports.items()]
    router = Router(links)
    clients = {name: _udp_client(t.local_address[1], *IDS[name])
               for name, t in transports.items()}
    try:
        for name in IDS:  # udpin links learn their clients from what they send
            heartbeat(clients[name])
        deadline = time.monotonic() + 2.0
        while len(router.routes) < 3 and time.monotonic() < deadline:
            router.step(0.01)
        assert len(router.routes) == 3
        for _ in range(50):
            router.step(0.002)
        for c in clients.values():
            c.poll()
        command_long(clients["gcs"], (1, 1))
        assert _wait(clients["autopilot"], "COMMAND_LONG", 1.0, router) is not None
        delays = []
        for _ in range(10):
            t0 = time.monotonic()
            clients["autopilot"].send(clients["autopilot"].mav.command_ack_encode(
                400, 0, 0, 0, 255, 190))
            rx = _wait(clients["gcs"], "COMMAND_ACK", 1.0, router)
            assert rx is not None
            delays.append(time.monotonic() - t0)
        assert 0.030 <= min(delays) and float(np.median(delays)) < 0.060
        for _ in range(20):
            router.step(0.002)
        assert clients["companion"].poll() == []  # saw none of the targeted traffic
        snap = router.snapshot()
        assert snap.link("companion").messages_out == 2  # the two hello heartbeats only
        assert snap.link("gcs").messages_out == 2 + 10
    finally:
        router.close()
        for c in clients.values():
            c.transport.close()


# ---------------------------------------------------------------------------------------------
# the process

BRIDGE = [sys.executable, "-m", "mavlink_bridge.cli"]
SITL_PLANT = Path(sys.executable).parent / "sitl-plant"


def _bound_ports(line: str) -> dict[str, int]:
    return {m[1]: int(m[2]) for m in re.finditer(r"(\w+)=\S+ \(bound 127\.0\.0\.1:(\d+)\)", line)}


def _start_bridge(*args: str) -> tuple[subprocess.Popen[str], dict[str, int]]:
    proc = subprocess.Popen([*BRIDGE, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    line = proc.stderr.readline() if proc.stderr else ""
    ports = _bound_ports(line)
    if not ports:
        proc.kill()
        raise AssertionError(f"bridge did not start: {line}{proc.communicate()[1]}")
    return proc, ports


def _stop(proc: subprocess.Popen[str], sig: int = signal.SIGINT) -> tuple[int, str]:
    try:
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, err


def test_cli_forwards_writes_stats_and_stops_on_sigint(tmp_path):
    stats = tmp_path / "bridge.json"
    proc, ports = _start_bridge("--autopilot", "udpin://127.0.0.1:0", "--endpoint",
                                "gcs=udpin://127.0.0.1:0", "--stats-interval", "0.2",
                                "--stats-file", str(stats), "--loss", "gcs=0.0")
    autopilot = _udp_client(ports["autopilot"], 1, 1)
    gcs = _udp_client(ports["gcs"], 255, 190)
    try:
        got = None
        deadline = time.monotonic() + 5.0
        while got is None and time.monotonic() < deadline:
            heartbeat(autopilot)
            heartbeat(gcs, 6)
            got = _wait(gcs, "HEARTBEAT", 0.05)
        assert got is not None and got.system_id == 1 and got.msg.autopilot == 12
        command_long(gcs, (1, 1), MAV_CMD_REQUEST_MESSAGE)
        rx = _wait(autopilot, "COMMAND_LONG", 2.0)
        assert rx is not None and rx.msg.command == MAV_CMD_REQUEST_MESSAGE
        time.sleep(0.5)
        data = json.loads(stats.read_text())
        assert data["links"]["autopilot"]["messages_in"] >= 1
        assert data["links"]["gcs"]["messages_out"] >= 1
    finally:
        code, err = _stop(proc)
        autopilot.transport.close()
        gcs.transport.close()
    assert code == 0, err
    assert "stopped" in err and "Traceback" not in err
    final = json.loads(stats.read_text())
    assert final["links"]["gcs"]["messages_in"] >= 2  # heartbeat(s) and the command


def test_cli_routes_while_a_statistics_write_is_held(tmp_path, monkeypatch):
    """The statistics file is written off the routing loop: with one write held (an fsync
    on a busy disk took up to 5.6 ms here; held here for as long as the test likes), frames
    still go through. In the loop, the held write stopped all forwarding."""
    import threading

    import mavlink_bridge.router as router_mod
    from mavlink_bridge import cli
    from sitl_plant.flight import free_udp_ports

    real_write = router_mod.write_json_atomic
    learned, writing, release = threading.Event(), threading.Event(), threading.Event()

    def held_write(path, text):
        if learned.is_set() and not writing.is_set():
            writing.set()
            release.wait(5.0)
        real_write(path, text)

    monkeypatch.setattr(router_mod, "write_json_atomic", held_write)
    pa, pg = free_udp_ports(2)
    stats = tmp_path / "bridge.json"
    result: dict[str, int] = {}

    def drive() -> None:
        autopilot, gcs = _udp_client(pa, 1, 1), _udp_client(pg, 255, 190)
        try:
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and _wait(gcs, "HEARTBEAT", 0.05) is None:
                heartbeat(autopilot)
                heartbeat(gcs, 6)
            learned.set()
            if not writing.wait(5.0):
                return
            while gcs.poll(0.02):  # what was forwarded before the write began
                pass
            n = 0
            for _ in range(10):  # 0.5 s with the write held
                heartbeat(autopilot)
                if _wait(gcs, "HEARTBEAT", 0.05) is not None:
                    n += 1
            result["during"] = n
        finally:
            release.set()
            autopilot.transport.close()
            gcs.transport.close()

    helper = threading.Thread(target=drive)
    helper.start()
    try:
        code = cli.main(["--autopilot", f"udpin://127.0.0.1:{pa}", "--endpoint",
                         f"gcs=udpin://127.0.0.1:{pg}", "--stats-interval", "0.2",
                         "--stats-file", str(stats), "--duration", "3"])
    finally:
        release.set()
        helper.join(10.0)
    assert code == 0
    assert writing.is_set(), "no statistics write began after the peers were learned"
    assert result.get("during", 0) >= 8, result  # forwarded while the write was held
    final = json.loads(stats.read_text())  # the last report, written before main returned
    assert final["links"]["gcs"]["messages_out"] >= 10


def test_cli_port_in_use_and_bad_arguments_exit_2():
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    try:
        res = subprocess.run([*BRIDGE, "--autopilot", "udpin://127.0.0.1:0", "--endpoint",
                              f"gcs=udpin://127.0.0.1:{port}"], capture_output=True, text=True,
                             timeout=20)
    finally:
        busy.close()
    assert res.returncode == 2
    assert f"link gcs (udpin://127.0.0.1:{port}): address 127.0.0.1:{port} already in use" \
        in res.stderr and "Traceback" not in res.stderr
    for args, text in ((["--autopilot", "udpin://127.0.0.1:0"], "at least one --endpoint"),
                       (["--autopilot", "udp://nowhere", "--endpoint",
                         "gcs=udpout://127.0.0.1:9"], "udp://nowhere"),
                       (["--autopilot", "udpin://127.0.0.1:0", "--endpoint",
                         "gcs=udpout://127.0.0.1:9", "--loss", "radio=0.2"], "no link named")):
        res = subprocess.run([*BRIDGE, *args], capture_output=True, text=True, timeout=20)
        assert res.returncode == 2 and text in res.stderr and "Traceback" not in res.stderr


def test_bridge_in_front_of_sitl_plant():
    proc, ports = _start_bridge("--autopilot", "udpin://127.0.0.1:0", "--endpoint",
                                "gcs=udpin://127.0.0.1:0", "--stats-interval", "0")
    sinks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    for s in sinks:
        s.bind(("127.0.0.1", 0))
    plant = subprocess.Popen([str(SITL_PLANT), "--gcs", f"udpout://127.0.0.1:{ports['autopilot']}",
                              "--api", f"udpout://127.0.0.1:{sinks[0].getsockname()[1]}",
                              "--onboard", f"udpout://127.0.0.1:{sinks[1].getsockname()[1]}",
                              "--duration", "25"], stderr=subprocess.PIPE, text=True)
    client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ports['gcs']}", source_system=255,
                                        source_component=190)
    try:
        hb = None
        deadline = time.monotonic() + 10.0
        while hb is None and time.monotonic() < deadline:
            client.mav.heartbeat_send(6, 8, 0, 0, 4)  # a GCS speaks first on udpin
            hb = client.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        assert hb is not None and hb.autopilot == 12 and hb.get_srcSystem() == 1
        ack = None
        deadline = time.monotonic() + 5.0
        while ack is None and time.monotonic() < deadline:
            client.mav.command_long_send(1, 1, MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
            ack = client.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        assert ack is not None and ack.command == MAV_CMD_REQUEST_MESSAGE and ack.result == 0
        assert ack.target_system == 255
        version = client.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=2.0)
        assert version is not None
    finally:
        code, err = _stop(proc, signal.SIGTERM)
        plant.send_signal(signal.SIGINT)
        try:
            plant.communicate(timeout=10)
        finally:
            if plant.poll() is None:
                plant.kill()
                plant.communicate()
        client.close()
        for s in sinks:
            s.close()
    assert code == 0, err
