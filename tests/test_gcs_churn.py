"""Ground stations that come and go or flood requests must not affect the flight (issue 6).

* STATUSTEXT rate limit of the plant (:class:`~sitl_plant.mav.server.StatusTextLimiter`):
  closed-form token-bucket timing, and a 10 000-message flood of invalid commands and
  setpoints through the plant: a handful of texts, every suppressed one counted in a later
  "(N suppressed)" report (conservation: texts + counts = invalid inputs), every command
  answered.
* Router expiry of learned udpin peers (real UDP sockets, the router on a fake clock).
* Across processes (slow): a lockstep flight with GCS clients connecting, disconnecting,
  reconnecting and one flooding PARAM_REQUEST_LIST / MISSION_REQUEST_LIST / COMMAND_LONG
  through the bridge, against the same flight without a GCS.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import Counter

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M
from test_flight_mavlink import QUICK_START_S, short_scenario
from test_plant_server import Rig

from mavlink_bridge.connection import MavConnection
from mavlink_bridge.router import Router
from mavlink_bridge.transport import MemoryTransport, UdpTransport
from sitl_plant.flight import fly_mavlink, free_udp_ports
from sitl_plant.mav.server import STATUSTEXT_LEN, StatusTextLimiter
from sitl_plant.scenario import load_scenario

SUPPRESSED = re.compile(r" \((\d+) suppressed\)$")


# ---------------------------------------------------------------------------------------------
# STATUSTEXT rate limit
# ---------------------------------------------------------------------------------------------


def test_limiter_burst_then_rate_then_report():
    lim = StatusTextLimiter(burst=5, rate_hz=1.0, total_burst=100, total_rate_hz=100.0)
    sent = [lim.offer(4, f"setpoint rejected: thrust_norm = {1 + k / 100}", 0.0)
            for k in range(50)]
    assert [len(s) for s in sent] == [1] * 5 + [0] * 45  # burst of 5 at t = 0
    assert lim.flush(0.5) == []  # half a token
    (sev, text), = lim.flush(1.0)  # one token per second: the report, with the latest text
    suffix = " (44 suppressed)"  # the latest (k = 49) is sent, 44 others are counted
    assert sev == 4 and text == "setpoint rejected: thrust_norm = 1.49"[:50 - len(suffix)] \
        + suffix
    assert lim.flush(5.0) == []  # nothing pending
    # 4 s of refill (capped at the burst): 4 pass, the 5th offer at t = 5 is held back
    out = [lim.offer(4, "setpoint rejected: thrust_norm = 2", 5.0) for _ in range(5)]
    assert [len(o) for o in out] == [1, 1, 1, 1, 0]
    # a text of the same family that does pass carries the count
    (_, text), = lim.offer(4, "setpoint rejected: thrust_norm = 3", 6.0)
    assert text.endswith("= 3 (1 suppressed)")
    assert (lim.sent, lim.suppressed) == (5 + 1 + 4 + 1, 45 + 1)
    # conservation: texts sent + their counts = texts offered (50 + 5 + 1)
    assert lim.sent + 44 + 1 == 56


def test_limiter_families_total_cap_and_length():
    lim = StatusTextLimiter(burst=2, rate_hz=1.0, total_burst=3, total_rate_hz=1.0)
    got = [lim.offer(4, t, 0.0) for t in ("a 1", "a 2", "b 1", "b 2")]
    # families "a #" and "b #": 2 + 1 pass before the shared bucket (3) is empty
    assert [len(g) for g in got] == [1, 1, 1, 0]
    long = "x" * 60
    lim2 = StatusTextLimiter(burst=1, rate_hz=1.0)
    for _ in range(3):
        lim2.offer(4, long, 0.0)
    (_, text), = lim2.flush(1.0)
    assert len(text) == STATUSTEXT_LEN and text.endswith(" (1 suppressed)")
    lim2.offer(4, long, 1.0)
    assert lim2.flush(2.0) == [(4, long)]  # one held back: sent late, as it was
    with pytest.raises(ValueError):
        StatusTextLimiter(burst=0)


def test_limiter_tracks_a_bounded_number_of_families():
    lim = StatusTextLimiter(burst=1, rate_hz=1.0, total_burst=10**6, total_rate_hz=1e6,
                            max_families=8)
    for k in range(1000):  # texts that share nothing: each its own family
        lim.offer(4, f"{chr(65 + k % 26)}{k:04x}"[::-1] + chr(97 + k // 26 % 26), float(k))
    assert len(lim._fam) <= 9  # 8 + the overflow family


def test_flood_of_10000_invalid_inputs_gives_a_few_statustexts_all_accounted_for():
    rig = Rig()
    try:
        rig.run(1.0)
        n_steps, per_step = 250, 40  # 10 000 in 1 s simulated
        k = 0
        for _ in range(n_steps):
            for _ in range(per_step // 2):
                rig.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM,
                                                        0, 2.0, 0, 0, 0, 0, 0, 0))
                rig.send(M.MAVLink_set_attitude_target_message(
                    0, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 1.0 + (k + 1) * 1e-4))
                k += 1
            rig.run(rig.proc.scenario.control_dt_s)
        rig.run(3.0)  # the reports of what was suppressed
        texts = [m.text for m in rig.inbox if m.get_type() == "STATUSTEXT"]
        acks = Counter(m.result for m in rig.inbox if m.get_type() == "COMMAND_ACK"
                       and m.command == M.MAV_CMD_COMPONENT_ARM_DISARM)
        assert acks == {M.MAV_RESULT_DENIED: 5000}  # every command answered
        fam = {"arm": [t for t in texts if t.startswith("arm: param1")],
               "sp": [t for t in texts if t.startswith("setpoint rejected: thrust")]}
        for name, ts in fam.items():
            accounted = sum(1 + int(m[1]) if (m := SUPPRESSED.search(t)) else 1 for t in ts)
            assert accounted == 5000, (name, ts)
            # burst 5, 1/s while flooding (1 s), then one report
            assert 2 <= len(ts) <= 5 + 1 + 2, ts
        assert len(texts) < 30, texts
        lim = rig.proc.server.texts
        assert lim.suppressed >= 9980 and lim.sent == len(texts)
    finally:
        rig.close()


# ---------------------------------------------------------------------------------------------
# Router: learned udpin peers expire
# ---------------------------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _hb(conn: MavConnection) -> None:
    conn.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))


def test_router_forgets_silent_udpin_peers_and_relearns_them():
    clock = FakeClock()
    ap_side, ap_far = MemoryTransport.pair()
    gcs_t = UdpTransport("127.0.0.1", 0, listen=True)
    port = gcs_t.local_address[1]
    router = Router([("autopilot", MavConnection(ap_side, system_id=0, component_id=0)),
                     ("gcs", MavConnection(gcs_t, system_id=0, component_id=0))],
                    clock=clock, sleep=lambda s: None, peer_timeout_s=10.0)
    autopilot = MavConnection(ap_far, system_id=1, component_id=1)
    clients = [MavConnection(UdpTransport("127.0.0.1", port, listen=False), system_id=255,
                             component_id=190) for _ in range(3)]
    try:
        def step() -> None:
            time.sleep(0.02)  # loopback delivery
            for _ in range(3):
                router.step(0.0)

        for c in clients:
            _hb(c)
        step()
        assert len(gcs_t.peers) == 3
        assert len(router._routes[(255, 190)][1]) == 3
        # clients 0 and 1 go away (closed: a GCS restarted on a new port); 2 stays, 1 Hz
        for c in clients[:2]:
            c.transport.close()
        for _ in range(11):
            clock.t += 1.0
            _hb(clients[2])
            step()
        assert router.expired_peers == 2
        assert list(router._routes[(255, 190)][1]) == [clients[2].transport.local_address]
        assert len(router.links[1].connection.stats.sources) == 1
        # a broadcast from the autopilot reaches the live client only (one datagram)
        before = gcs_t.stats.packets_out
        _hb(autopilot)
        step()
        assert gcs_t.stats.packets_out - before == 1
        assert clients[2].poll(0.2)
        snap = router.snapshot()
        assert snap.expired_peers == 2 and json.loads(snap.to_json())["expired_peers"] == 2
        # a new client is learned and served
        c3 = MavConnection(UdpTransport("127.0.0.1", port, listen=False), system_id=255,
                           component_id=190)
        clients.append(c3)
        _hb(c3)
        step()
        _hb(autopilot)
        step()
        assert any(r.msg.get_type() == "HEARTBEAT" for r in c3.poll(0.2))
        assert gcs_t.stats.packets_out - before == 3
    finally:
        for c in clients[2:]:
            c.transport.close()
        router.close()
        autopilot.transport.close()


# ---------------------------------------------------------------------------------------------
# Across processes: GCS churn and floods during a lockstep flight
# ---------------------------------------------------------------------------------------------


class GcsActivity:
    """Clients on the bridge's udpin GCS endpoint: short-lived ones (connect, heartbeats,
    read, close; a new port each time) and one flooder (PARAM_REQUEST_LIST,
    MISSION_REQUEST_LIST, COMMAND_LONG REQUEST_MESSAGE at ``rate_hz`` each)."""

    def __init__(self, port: int, rate_hz: float = 300.0) -> None:
        self.port, self.rate_hz = port, rate_hz
        self.stop = threading.Event()
        self.sessions = 0
        self.sent = Counter()
        self.received = Counter()
        self.errors: list[str] = []
        self._threads = [threading.Thread(target=self._churn, daemon=True),
                         threading.Thread(target=self._flood, daemon=True)]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def join(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(10)

    def _conn(self):
        return mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.port}", source_system=255,
                                          source_component=190)

    def _churn(self) -> None:
        try:
            while not self.stop.is_set():
                m = self._conn()
                self.sessions += 1
                end = time.monotonic() + 0.4
                while time.monotonic() < end and not self.stop.is_set():
                    m.mav.heartbeat_send(6, 8, 0, 0, 4)
                    self.sent["HEARTBEAT"] += 1
                    msg = m.recv_match(blocking=True, timeout=0.1)
                    if msg is not None:
                        self.received[msg.get_type()] += 1
                m.close()
                self.stop.wait(0.2)
        except Exception as exc:  # noqa: BLE001 - reported by the test
            self.errors.append(repr(exc))

    def _flood(self) -> None:
        try:
            m = self._conn()
            period = 1.0 / self.rate_hz
            nxt = time.monotonic()
            while not self.stop.is_set():
                m.mav.param_request_list_send(1, 1)
                m.mav.mission_request_list_send(1, 1, 0)
                m.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                        M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
                self.sent["flood"] += 3
                while (msg := m.recv_match(blocking=False)) is not None:
                    self.received[msg.get_type()] += 1
                nxt += period
                delay = nxt - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    nxt = time.monotonic()
            m.close()
        except Exception as exc:  # noqa: BLE001
            self.errors.append(repr(exc))


@pytest.mark.slow  # two lockstep flights across processes (~1 min); pytest -m slow
def test_gcs_churn_and_floods_do_not_affect_a_lockstep_flight(tmp_path):
    sc = load_scenario(short_scenario(tmp_path, duration_s=4.0))
    quiet = fly_mavlink(sc, "ndob", tmp_path / "quiet", scenario_start_s=QUICK_START_S)
    port = free_udp_ports(1)[0]
    gcs = GcsActivity(port)
    result: dict = {}

    def fly() -> None:
        try:
            result["run"] = fly_mavlink(sc, "ndob", tmp_path / "busy",
                                        scenario_start_s=QUICK_START_S,
                                        gcs_url=f"udpin://127.0.0.1:{port}")
        except Exception as exc:  # noqa: BLE001 - re-raised below
            result["error"] = exc

    flight = threading.Thread(target=fly)
    t0 = time.monotonic()
    flight.start()
    time.sleep(0.5)  # the bridge binds the GCS port
    gcs.start()
    flight.join(600)
    gcs.join()
    wall = time.monotonic() - t0
    assert "error" not in result, result.get("error")
    busy = result["run"]
    assert not gcs.errors, gcs.errors
    # no process died: every one stopped by SIGINT with exit 0
    assert quiet.exit_codes == busy.exit_codes == {"plant": 0, "bridge": 0, "companion": 0}
    a, b = quiet.metrics, busy.metrics
    same = ((tmp_path / "quiet" / "truth.csv").read_bytes()
            == (tmp_path / "busy" / "truth.csv").read_bytes())
    for x, y in ((a.max_pos_error_m, b.max_pos_error_m), (a.rms_pos_error_m, b.rms_pos_error_m),
                 (a.max_att_error_rad, b.max_att_error_rad)):
        assert abs(y - x) <= 0.01 * x + 1e-6, (a, b)
    # lockstep and requests that change no state: the same flight, bit for bit
    assert same
    # the bridge saw and served the traffic
    stats = json.loads((tmp_path / "busy" / "bridge_stats.json").read_text())
    g = stats["links"]["gcs"]
    assert g["messages_in"] >= 0.9 * sum(gcs.sent.values()), (g["messages_in"], gcs.sent)
    assert g["messages_out"] > 1000 and g["transport_errors"] == 0
    n_flood = gcs.sent["flood"]
    assert gcs.received["COMMAND_ACK"] > 0.5 * n_flood / 3
    assert gcs.received["PARAM_VALUE"] > 0 and gcs.received["MISSION_COUNT"] > 0
    assert gcs.sessions >= 5
    src_peers = {s["peer"] for s in g["sources"]}
    print(f"\nGCS: {gcs.sessions} sessions, {n_flood} flood messages "
          f"({n_flood / wall:.0f}/s over {wall:.0f} s wall), received {dict(gcs.received)}; "
          f"bridge gcs link in {g['messages_in']} out {g['messages_out']}, "
          f"{len(src_peers)} source peers in the final stats, expired "
          f"{stats.get('expired_peers')}; max pos error {a.max_pos_error_m:.5f} / "
          f"{b.max_pos_error_m:.5f} m, rms {a.rms_pos_error_m:.5f} / "
          f"{b.rms_pos_error_m:.5f} m; truth identical: {same}")
