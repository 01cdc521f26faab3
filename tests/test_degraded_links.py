"""Degraded links: the companion's link health monitor and its handback to the autopilot's Hold.

Two rigs:

* in process (not slow): the plant (``PlantProcess``) and the ``Companion`` over an in-memory
  link, one simulated clock, alternating control steps; the link's impairment (loss,
  latency, jitter, duplicates, reordering, in *simulated* time) is switched on mid-flight.
  Deterministic for a seed.
* across processes (slow, real time): ``sitl-plant``, ``mavlink-bridge`` and ``companion``
  through :func:`sitl_plant.flight.fly_mavlink` with the bridge's impairments on the
  companion's path (``--link-*`` of ``sitl-flight``).

Bound used: 2 × the project's core floor of 0.05 m = 0.10 m (docs/results.md; the MAVLink
lockstep nominal is 0.0187 m in motor mode, 0.053 m in attitude mode).
"""

from __future__ import annotations

import json
import math
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from companion.linkhealth import LinkHealthParams
from companion.mavlink.offboard import Phase, SetpointKind
from companion.mavlink.profile import Mode
from companion.process import Companion, CompanionConfig
from mavlink_bridge.transport import LinkImpairment, MemoryTransport
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav.process import PX4_HOME, LinkSpec, PlantProcess

DT = 0.004
BOUND_M = 0.10  # 2 × the 0.05 m floor
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_OFFBOARD = 6 << 16
LATENCY = LinkImpairment(latency_s=0.05, jitter_s=0.01)
DEFAULT_HEALTH = LinkHealthParams()
SETTLE_S = 2.0  # Hold brakes from the trajectory's speed; drift is measured after this


class Rig:
    """Plant process + Companion over an in-memory link (both directions impaired alike,
    independent draws), one simulated clock; :meth:`impair` switches the impairment."""

    def __init__(self, config: CompanionConfig, *, seed: int = 1, scenario: str = "sitl",
                 scenario_start_s: float = 0.0, plant_seed: int | None = None,
                 tuned_pid: bool = False) -> None:
        self.k = 0
        a, b = MemoryTransport.pair(LinkImpairment(), seed=seed, clock=self.now)
        self.ends = (a, b)
        self.proc = PlantProcess(scenario, [LinkSpec("onboard", "memory", "onboard")],
                                 home=GeoPoint(*PX4_HOME), transports={"onboard": a},
                                 log=lambda s: None, scenario_start_s=scenario_start_s,
                                 seed=plant_seed, tuned_pid=tuned_pid)
        self.logs: list[str] = []
        self.comp = Companion(b, config, clock=self.now, log=self.logs.append)
        self.t: list[float] = []  # simulated time of each row below, s
        self.pos: list[np.ndarray] = []  # true position (3,), m
        self.err: list[float] = []  # |truth − reference| while streaming the trajectory, m
        self.t_traj: list[float] = []  # trajectory time of those rows (NaN elsewhere), s
        self.mode: list[int] = []  # the autopilot's custom_mode
        self.armed: list[bool] = []

    def now(self) -> float:
        return self.k * DT

    def impair(self, imp: LinkImpairment) -> None:
        for end in self.ends:
            end.impairment = imp

    def tick(self) -> None:
        self.proc.control_step()
        self.k += 1
        self.comp.step(self.now())
        ref = self.comp.reference
        truth = np.array(self.proc.sim.state.pos_ned_m, dtype=float)
        e = tt = math.nan
        if ref is not None and ref.kind is SetpointKind.TRAJECTORY and \
                self.comp.phase is Phase.FLY:
            e = float(np.linalg.norm(truth - ref.reference.pos_ned_m))
            tt = ref.t_traj_s if ref.t_traj_s is not None else math.nan
        tel = self.proc.server.autopilot.telemetry(self.proc.server.state)
        self.t.append(self.now())
        self.pos.append(truth)
        self.err.append(e)
        self.t_traj.append(tt)
        self.mode.append(tel.custom_mode)
        self.armed.append(tel.armed)

    def run_until(self, done, timeout_s: float) -> None:
        for _ in range(round(timeout_s / DT)):
            self.tick()
            if done():
                return
        raise AssertionError(f"timed out in {self.comp.phase}: {self.logs[-5:]}")

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / DT)):
            self.tick()

    def close(self) -> None:
        self.proc.close()


@dataclass(frozen=True)
class Outcome:
    """One in-process degraded-link flight (times in s of simulation, lengths in m)."""

    onset_s: float
    degraded_s: float  # the companion declared the link degraded (NaN: never)
    hold_s: float  # the autopilot's heartbeat mode became Hold (NaN: never)
    max_err_before_m: float  # |truth − reference| from the onset to the handback
    max_err_nominal_m: float  # the same over the FLY before the onset (from 1 s in)
    hold_brake_m: float  # largest distance from the position at the switch to Hold
    hold_drift_m: float  # largest distance from the mean position, SETTLE_S after the switch
    final_phase: Phase
    reason: str
    statuses: tuple[str, ...]

    @property
    def detection_s(self) -> float:
        return self.degraded_s - self.onset_s

    def line(self) -> str:
        return (f"detected after {self.detection_s:.3f} s, Hold {self.hold_s - self.onset_s:.3f}"
                f" s after onset, max e_p {self.max_err_before_m:.4f} m before handback "
                f"(nominal {self.max_err_nominal_m:.4f}), braking {self.hold_brake_m:.3f} m, "
                f"drift in Hold {self.hold_drift_m:.4f} m, "
                f"{self.final_phase.value} ({self.reason})")


def fly_degraded(mode: str, imp: LinkImpairment, *, nominal_s: float = 3.0,
                 after_s: float = 6.0, seed: int = 1,
                 health: LinkHealthParams | None = DEFAULT_HEALTH) -> Outcome:
    """Fly the helix in ``mode``, ``nominal_s`` of FLY on a clean link, then ``imp`` for
    ``after_s`` (the companion hands back or keeps flying)."""
    rig = Rig(CompanionConfig(mode=mode, duration_s=nominal_s + after_s + 5.0,
                              link_health=health), seed=seed)
    try:
        rig.run_until(lambda: rig.comp.phase is Phase.FLY, 30.0)
        fly0 = rig.now()
        rig.run(nominal_s)
        onset = rig.now()
        i0 = len(rig.t)
        rig.impair(imp)
        rig.run(after_s)
    finally:
        rig.close()
    t = np.array(rig.t)
    err = np.array(rig.err)
    st = rig.comp.state
    degraded = st.degraded_s if st is not None else math.nan
    hold = np.array(rig.mode) == PX4_HOLD
    hold_i = next((i for i in range(i0, len(t)) if hold[i]), None)
    end_i = hold_i if hold_i is not None else len(t)
    before = err[i0:end_i]
    nominal = err[(t >= fly0 + 2.0) & (t < onset)]  # the metrics' window starts at 2 s
    brake = drift = math.nan
    if hold_i is not None:
        p = np.array(rig.pos[hold_i:])
        brake = float(np.max(np.linalg.norm(p - p[0], axis=1)))
        k = round(SETTLE_S / DT)
        if len(p) > k:
            drift = float(np.max(np.linalg.norm(p[k:] - p[k:].mean(axis=0), axis=1)))
    return Outcome(onset, degraded, t[hold_i] if hold_i is not None else math.nan,
                   float(np.nanmax(before)) if np.isfinite(before).any() else math.nan,
                   float(np.nanmax(nominal)), brake, drift, rig.comp.phase,
                   st.reason if st is not None else "", tuple(rig.comp.statuses))


# ------------------------------------------------------------------------------------------
# in process, simulated time (deterministic)
# ------------------------------------------------------------------------------------------


@pytest.mark.slow  # ~6 s: 14 s simulated in process
def test_latency_onset_in_motor_mode_declared_degraded_and_handed_back_to_hold() -> None:
    t0 = time.perf_counter()
    out = fly_degraded("motors", LATENCY, nominal_s=3.0, after_s=5.0)
    print(f"\nmotors, 50 ± 10 ms each way from FLY + 3 s: {out.line()} "
          f"[{time.perf_counter() - t0:.1f} s wall]")
    p = LinkHealthParams()
    # the downlink's lag: the first delayed sample arrives 50–60 ms after the onset, the
    # link is declared degraded lag_time_s later (to a sample)
    lo = 0.05 + p.lag_time_s
    assert lo - 1e-9 <= out.detection_s <= lo + 0.01 + 2 * DT, out.line()
    assert any(s.startswith("Link DEGRADED: lag") for s in out.statuses), out.statuses
    assert "Offboard: handback (link degraded)" in out.statuses
    assert out.final_phase is Phase.DONE and out.reason.startswith("hold")
    # the handback reaches the autopilot within a round trip (+ the heartbeat to see it)
    assert out.hold_s - out.degraded_s < 0.2
    assert out.max_err_before_m < BOUND_M, out.line()
    # Hold brakes from the helix's speed (up to ~3 m/s), then holds within the wander of the
    # autopilot's own position loop under the scenario's wind
    assert out.hold_brake_m < 2.0 and out.hold_drift_m < 0.15, out.line()


@pytest.mark.slow  # ~5 s
def test_loss_and_duplicates_keep_flying_within_the_bound_in_attitude_mode() -> None:
    imp = LinkImpairment(loss=0.2, duplicate=0.1)
    out = fly_degraded("attitude", imp, nominal_s=2.5, after_s=2.5)
    print(f"\nattitude, 20 % loss + 10 % duplicates: {out.line()}")
    assert math.isnan(out.degraded_s), out.line()
    assert out.max_err_before_m < BOUND_M, out.line()
    assert out.final_phase is Phase.FLY


def test_companion_does_not_take_control_over_a_degraded_link() -> None:
    # latency from the start: the round trips show it (the lag cannot: its least value
    # already holds the latency); the companion never streams nor asks for OFFBOARD, and
    # gives up at its connect timeout (30 s, not waited for here)
    rig = Rig(CompanionConfig(mode="attitude", duration_s=5.0))
    rig.impair(LATENCY)
    try:
        rig.run(4.0)
    finally:
        rig.close()
    hs = rig.comp.health_state
    assert hs is not None and hs.degraded and hs.rtt_bad and not hs.lag_bad
    assert 0.1 <= hs.rtt_s <= 0.125 + DT
    assert rig.comp.phase is Phase.CONNECTING and rig.comp.reference is None
    assert not any(rig.armed) and PX4_OFFBOARD not in rig.mode
    assert any("link degraded (rtt" in s for s in rig.logs), rig.logs


def test_clean_link_in_process_never_degraded() -> None:
    # the monitor's round trip in lockstep is one control step; nothing trips while flying
    rig = Rig(CompanionConfig(mode="attitude", duration_s=5.0))
    try:
        rig.run_until(lambda: rig.comp.phase is Phase.GOTO_START, 10.0)
    finally:
        rig.close()
    hs = rig.comp.health_state
    assert hs is not None and not hs.degraded and hs.rtt_measured >= 10
    assert hs.rtt_max_seen_s <= 2 * DT + 1e-9 and hs.loss < 0.05 and hs.lag_max_seen_s < 0.01


def test_samples_before_the_stream_requests_are_answered_are_not_taken_for_loss() -> None:
    # Everything the companion sends lost for 1.95 s (its stream requests retried, the last
    # attempt before it gives up gets through): meanwhile ATTITUDE comes at the autopilot's
    # default onboard rate, 100 Hz against the monitor's 250 Hz (LH_ATT_T), which is no loss
    # of the link (counted as such, the ratio passed LH_LOSS_MAX at 1.8 s); the monitor counts
    # samples once the requests are answered.
    rig = Rig(CompanionConfig(mode="attitude", duration_s=5.0))
    comp_end = rig.ends[1]
    comp_end.impairment = LinkImpairment(loss=1.0)
    try:
        rig.run(1.95)
        hs = rig.comp.health_state
        assert hs is not None and hs.loss == 0.0 and not hs.degraded
        assert rig.comp.link.stats.samples["attitude"] > 150  # they did come, at the default rate
        comp_end.impairment = LinkImpairment()
        rig.run_until(lambda: rig.comp.phase is Phase.GOTO_START, 10.0)
    finally:
        rig.close()
    hs = rig.comp.health_state
    assert hs is not None and not hs.degraded and hs.loss < 0.05, hs
    assert not any("link degraded" in s for s in rig.logs), rig.logs


# ------------------------------------------------------------------------------------------
# the offboard machine's reaction (pure)
# ------------------------------------------------------------------------------------------


def _machine(handback: Mode = Mode.LAND):
    from companion.airframe import load_airframe
    from companion.mavlink.offboard import OffboardConfig, OffboardMachine
    from companion.mavlink.profile import Px4Profile
    from companion.trajectory import Hover

    prof = Px4Profile.for_airframe(load_airframe("octo_x")).with_param("MPC_THR_HOVER", 0.45)
    return OffboardMachine(OffboardConfig(prof, Hover((0.0, 0.0, -2.0)), handback=handback))


def _inputs(mode: Mode, armed: bool, z: float = 0.0, **kw):
    from companion.mavlink.offboard import OffboardInputs
    from companion.types import StateEstimate

    est = StateEstimate(0.0, np.array([0.0, 0.0, z]), np.zeros(3), np.zeros(3), np.zeros(3))
    return OffboardInputs(heartbeat_fresh=True, armed=armed, mode=mode, estimate=est, **kw)


def test_machine_degraded_in_fly_hands_back_to_hold_whatever_the_handback() -> None:
    from companion.mavlink.offboard import OffboardState, SendCommand, Setpoint, Status

    m = _machine(handback=Mode.LAND)
    st = OffboardState(phase=Phase.FLY, since_s=0.0, started_s=0.0, last_step_s=0.0,
                       in_offboard=True, armed_seen=True, fly_t0_s=0.0)
    st, acts = m.step(st, _inputs(Mode.OFFBOARD, True, -2.0, link_degraded="lag 52 ms"), 1.0)
    texts = [a.text for a in acts if isinstance(a, Status)]
    assert texts[0] == "Link DEGRADED: lag 52 ms" and [a.severity for a in acts
                                                       if isinstance(a, Status)][0] == 2
    assert "Offboard: handback (link degraded)" in texts
    assert st.phase is Phase.HANDBACK and st.handback_mode is Mode.HOLD and st.degraded_s == 1.0
    cmds = [a for a in acts if isinstance(a, SendCommand)]
    # sent 3 times at once (a lossy link), the same command
    assert [c.confirmation for c in cmds] == [0, 1, 2]
    assert {c.command.params[:3] for c in cmds} == {(1.0 + 128.0, 4.0, 3.0)}  # AUTO.LOITER
    (sp,) = [a for a in acts if isinstance(a, Setpoint)]
    assert sp.kind is SetpointKind.HOLD and sp.reference.pos_ned_m[2] == -2.0
    # still degraded: no second declaration; Hold shown → DONE, streaming stops
    st, acts = m.step(st, _inputs(Mode.OFFBOARD, True, -2.0, link_degraded="lag 60 ms"), 1.004)
    assert st.phase is Phase.HANDBACK and not [a for a in acts if isinstance(a, Status)]
    st, acts = m.step(st, _inputs(Mode.HOLD, True, -2.0, link_degraded="lag 60 ms"), 1.1)
    assert st.phase is Phase.DONE and not [a for a in acts if isinstance(a, Setpoint)]


def test_machine_degraded_before_offboard_never_takes_control() -> None:
    from companion.mavlink.offboard import SendCommand, Setpoint

    m = _machine()
    st = m.init()
    for k in range(250):  # CONNECTING waits while degraded
        st, acts = m.step(st, _inputs(Mode.HOLD, False, link_degraded="rtt 110 ms"), k * DT)
        assert st.phase is Phase.CONNECTING and not acts
    st, _ = m.step(st, _inputs(Mode.HOLD, False), 1.0)
    assert st.phase is Phase.STREAMING
    st, acts = m.step(st, _inputs(Mode.HOLD, False, link_degraded="rtt 110 ms"), 1.004)
    assert st.phase is Phase.ABORTED and st.reason == "link degraded"
    assert not [a for a in acts if isinstance(a, SendCommand | Setpoint)]
    # and the connect timeout names the cause
    st = m.init()
    for k in range(round(30.5 / 0.1)):
        st, _ = m.step(st, _inputs(Mode.HOLD, False, link_degraded="rtt 110 ms"), k * 0.1)
    assert st.phase is Phase.ABORTED and st.reason == "link degraded"


# ------------------------------------------------------------------------------------------
# across processes, real time
# ------------------------------------------------------------------------------------------

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "sitl_plant" / "scenarios"
QUICK_START_S = 18.0  # the climb to the paper helix's start takes ~15 s
# Under 20 % loss each way the start-up exchanges are retried (presumably arming and mode,
# every 0.5 s): the climb ended up to 3.2 s after 18 s in 9 of 14 runs, and a vehicle that
# joins the moving reference late carries that transient into the metrics window (max e_p
# 0.059-0.104 m late, against 0.047-0.049 m in the runs on time).
LOSSY_START_S = 24.0


def short_paper(tmp_path: Path, duration_s: float) -> Path:
    text = (SCENARIO_DIR / "paper.toml").read_text(encoding="utf-8")
    text, n = re.subn(r"(?m)^duration_s = .*$", f"duration_s = {duration_s}", text)
    assert n == 1
    path = tmp_path / "paper_short.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _never_flew(truth_csv: Path) -> bool:
    from companion.flightlog import read_csv_rows
    from sitl_plant.truthlog import truth_columns

    _, cols, d = read_csv_rows(truth_csv, truth_columns(8))
    c = {k: i for i, k in enumerate(cols)}
    pos = d[:, c["pos_n_m"]:c["pos_d_m"] + 1]
    return bool(len(d) > 1000 and np.all(np.abs(pos) < 0.01))


@pytest.mark.slow  # real time, ~35 s: the companion waits its 30 s connect timeout
def test_latency_through_the_bridge_from_the_start_companion_refuses_to_fly(tmp_path):
    from sitl_plant.flight import FlightError, fly_mavlink
    from sitl_plant.scenario import load_scenario

    sc = load_scenario(short_paper(tmp_path, 10.0))  # the plant outlives the 30 s wait
    with pytest.raises(FlightError, match="exited with 1"):
        fly_mavlink(sc, "ndob", tmp_path / "f", realtime=True, link=LATENCY,
                    scenario_start_s=QUICK_START_S)
    log = (tmp_path / "f" / "companion.log").read_text(encoding="utf-8")
    assert "link degraded (rtt" in log and "aborted (link degraded)" in log, log[-600:]
    assert "Offboard: streaming" not in log and "Armed by" not in log
    assert _never_flew(tmp_path / "f" / "truth.csv")
    bridge = (tmp_path / "f" / "bridge.log").read_text(encoding="utf-8")
    assert "--latency-ms" in bridge and "companion=50" in bridge


@pytest.mark.slow  # real time, ~40 s
def test_attitude_mode_through_a_lossy_duplicating_reordering_bridge_stays_in_bound(tmp_path):
    """20 % loss, 10 % duplicates, 10 % reordered (50 ms), each way: attitude mode keeps
    the paper bound ×2 and the link monitor does not trip."""
    from sitl_plant.flight import fly_mavlink
    from sitl_plant.scenario import load_scenario

    sc = load_scenario(short_paper(tmp_path, 8.0))
    imp = LinkImpairment(loss=0.2, duplicate=0.1, reorder=0.1)
    run = fly_mavlink(sc, "ndob", tmp_path / "f", mode="attitude", realtime=True, link=imp,
                      scenario_start_s=LOSSY_START_S)
    log = (tmp_path / "f" / "companion.log").read_text(encoding="utf-8")
    m = run.metrics
    print(f"\nattitude, loss 20 % + dup 10 % + reorder 10 %, real time: max e_p "
          f"{m.max_pos_error_m:.4f} m, rms {m.rms_pos_error_m:.4f} m")
    assert "link degraded" not in log and "Offboard: done" in log, log[-600:]
    assert " s late" not in log, "on the helix after the scenario started: " + log[-600:]
    assert m.max_pos_error_m < BOUND_M
    stats = json.loads((tmp_path / "f" / "bridge_stats.json").read_text())
    assert "companion" in json.dumps(stats)


class _SwitchedBridge:
    """The bridge's Router in a thread of the test, its companion and autopilot links
    impaired by an ImpairedTransport whose impairment :meth:`impair` switches mid-flight (the
    ``mavlink-bridge`` process sets it once at start); a third link ``monitor`` (udpout) lets
    the test watch every frame and send as a ground station."""

    def __init__(self, p_onboard: int, p_comp: int, p_mon: int) -> None:
        from mavlink_bridge.connection import MavConnection
        from mavlink_bridge.router import ImpairedTransport, Router
        from mavlink_bridge.transport import open_transport

        # not the default impairment (that one is a pass-through): every packet drawn for,
        # none affected until impair()
        idle = LinkImpairment(reorder_delay_s=0.0501)
        self.impaired = [
            ImpairedTransport(open_transport(f"udpin://127.0.0.1:{p_onboard}"), idle,
                              seed=[1, 1]),
            ImpairedTransport(open_transport(f"udpin://127.0.0.1:{p_comp}"), idle,
                              seed=[1, 2])]
        mon = open_transport(f"udpout://127.0.0.1:{p_mon}")
        conns = [(name, MavConnection(t, system_id=0, component_id=0, accept_unknown=True))
                 for name, t in (("autopilot", self.impaired[0]),
                                 ("companion", self.impaired[1]), ("monitor", mon))]
        self.router = Router(conns)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        self.router.run(stop=self._stop.is_set, max_wait_s=0.01)

    def impair(self, imp: LinkImpairment) -> None:
        for t in self.impaired:
            t.impairment = imp

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for link in self.router.links:
            link.transport.close()


@pytest.mark.slow  # real time, ~50 s
def test_latency_onset_across_processes_hands_back_to_hold_which_holds_then_lands(tmp_path):
    """Attitude mode through the bridge; 3 s into the paper trajectory 50 ± 10 ms each way:
    the companion declares the link degraded (STATUSTEXT), PX4 Hold takes over and holds;
    a ground station then lands it."""
    from netutil import free_udp_ports, kill_groups, start_logged
    from pymavlink.dialects.v20 import common as M

    from companion.mavlink.profile import Px4Profile
    from mavlink_bridge.connection import MavConnection
    from mavlink_bridge.transport import open_transport
    from sitl_plant.flight import _script, join_logs
    from sitl_plant.scenario import load_scenario

    src = short_paper(tmp_path, 20.0)
    sc = load_scenario(src)
    p_onboard, p_comp, p_mon, p_gcs, p_api = free_udp_ports(5)
    mon = MavConnection(open_transport(f"udpin://127.0.0.1:{p_mon}"), system_id=255,
                        component_id=190)
    # a ground station on the plant's own GCS link: watches the mode (heartbeats asked at
    # 10 Hz) and lands the vehicle at the end
    gcs = MavConnection(open_transport(f"udpin://127.0.0.1:{p_gcs}"), system_id=255,
                        component_id=190)
    bridge = _SwitchedBridge(p_onboard, p_comp, p_mon)
    plant = start_logged([*_script("sitl-plant"), "--scenario", str(src),
                          "--onboard", f"udpout://127.0.0.1:{p_onboard}",
                          "--gcs", f"udpout://127.0.0.1:{p_gcs}",
                          "--api", f"udpout://127.0.0.1:{p_api}",
                          "--truth", str(tmp_path / "truth.csv"),
                          "--scenario-start", f"{QUICK_START_S:g}", "--tuned-pid",
                          "--duration", "120"], tmp_path / "plant.log")
    comp = start_logged([*_script("companion"), "--connect", f"udpout://127.0.0.1:{p_comp}",
                         "--mode", "attitude", "--trajectory", str(src),
                         "--start-at", f"{QUICK_START_S:g}", "--duration", "20",
                         "--log", str(tmp_path / "companion.csv")], tmp_path / "companion.log")
    onset_at = QUICK_START_S + 3.0
    ev: dict[str, float] = {}
    ap_t = 0.0  # the autopilot's time, from its ATTITUDE stream, s
    land_sent = False
    asked_s = -math.inf
    hb_fast = False
    prof = Px4Profile.for_airframe(sc.airframe)
    deadline = time.monotonic() + 90.0
    try:
        while time.monotonic() < deadline:
            for rm in mon.poll(0.05):
                m = rm.msg
                kind = m.get_type()
                src_ids = (rm.system_id, rm.component_id)
                if kind == "ATTITUDE" and src_ids == (1, 1):
                    ap_t = max(ap_t, m.time_boot_ms * 1e-3)
                elif kind == "STATUSTEXT" and src_ids == (1, 191) and "DEGRADED" in m.text:
                    ev.setdefault("degraded", ap_t)
            for rm in gcs.poll(0.0):
                m = rm.msg
                if m.get_type() == "COMMAND_ACK" and m.command == 511:
                    hb_fast = m.result == M.MAV_RESULT_ACCEPTED
                elif m.get_type() == "HEARTBEAT" and (rm.system_id, rm.component_id) == (1, 1):
                    if "onset" in ev and m.custom_mode == PX4_HOLD:
                        ev.setdefault("hold", ap_t)
                    if land_sent and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
                        ev.setdefault("disarmed", ap_t)
            if not hb_fast and gcs.transport.peers and time.monotonic() - asked_s > 1.0:
                gcs.send(M.MAVLink_command_long_message(1, 1, 511, 0, 0.0, 1e5, 0, 0, 0, 0, 0))
                asked_s = time.monotonic()
            if "onset" not in ev and ap_t >= onset_at:
                bridge.impair(LATENCY)
                ev["onset"] = ap_t
            if "hold" in ev and not land_sent and ap_t >= ev["hold"] + 8.0:
                cmd = prof.set_mode(Mode.LAND, True)
                p = cmd.params
                gcs.send(M.MAVLink_command_long_message(1, 1, cmd.command, 0, *p))
                land_sent = True
                ev["land"] = ap_t
            if ("disarmed" in ev or plant.poll() is not None
                    or (land_sent and ap_t >= ev["land"] + 15.0)):
                break
    finally:
        kill_groups(comp)
        kill_groups(plant)
        bridge.close()
        mon.transport.close()
        gcs.transport.close()
    text = (tmp_path / "companion.log").read_text(encoding="utf-8")
    assert {"onset", "degraded", "hold", "land"} <= set(ev), (ev, text[-800:])
    detect = ev["degraded"] - ev["onset"]
    log = join_logs(sc, tmp_path / "truth.csv", tmp_path / "companion.csv")
    from companion.flightlog import read_csv_rows
    from sitl_plant.truthlog import truth_columns

    _, cols, truth = read_csv_rows(tmp_path / "truth.csv", truth_columns(8))
    c = {k: i for i, k in enumerate(cols)}
    tt = truth[:, 0]
    pos = truth[:, c["pos_n_m"]:c["pos_d_m"] + 1]
    in_hold = (tt >= ev["hold"] + SETTLE_S) & (tt < ev["land"])
    drift = float(np.max(np.linalg.norm(pos[in_hold] - pos[in_hold].mean(0), axis=1)))
    e = log.col("pos_err_m")
    t_traj = log.col("t_s")
    win = t_traj >= 2.0
    max_before = float(e[win].max())
    end = truth[-1]
    last = tt >= tt[-1] - 2.0
    vel = truth[last, c["vel_n_m_s"]:c["vel_d_m_s"] + 1]
    print(f"\nattitude, 50 ± 10 ms from trajectory t = 3 s, real time: detected "
          f"{detect:.3f} s after onset, Hold {ev['hold'] - ev['onset']:.3f} s after, max e_p "
          f"{max_before:.4f} m (t ≥ 2 s up to the handback), drift in Hold {drift:.3f} m, "
          f"on the ground at z = {end[c['pos_d_m']]:.3f} m, roll {end[c['roll_rad']]:.3f}, "
          + (f"disarmed {ev['disarmed'] - ev['land']:.1f} s after LAND" if "disarmed" in ev
             else "not disarmed 15 s after LAND")
          + f", ground speed at the end {float(np.hypot(*vel[-1, :2])):.2f} m/s")
    assert "Link DEGRADED" in text and "handback (link degraded)" in text
    # the lag condition (downlink): ~ latency + lag_time_s; real time adds the loop's
    # and the monitor's own delays
    assert 0.05 <= detect <= 0.5, ev
    assert hb_fast, "the plant did not take HEARTBEAT at 10 Hz on its GCS link"
    assert ev["hold"] - ev["degraded"] <= 0.5, ev
    assert max_before < 0.2  # real time on a shared machine: late steps
    assert drift < 0.3
    # touched down upright. Not asserted: at rest and disarmed — under the paper's
    # disturbances, which go on on the ground, the plant's autopilot in LAND does not detect
    # the landing; its rotors wind up (some saturate) and the vehicle slides (docs note)
    assert abs(end[c["pos_d_m"]]) < 0.05 and abs(end[c["roll_rad"]]) < 0.1
    assert float(np.max(np.abs(vel[:, 2]))) < 0.05


# ------------------------------------------------------------------------------------------
# the paper scenario in process (simulated time): the table of docs (doc_degraded)
# ------------------------------------------------------------------------------------------

PAPER_START_S = 25.0  # as sitl-flight: take-off, climb and settle before the trajectory
IMPAIRMENTS = {
    "loss20": LinkImpairment(loss=0.2),
    "lat50": LATENCY,
    "dup10": LinkImpairment(duplicate=0.1),
    "reo10": LinkImpairment(reorder=0.1),
    "all": LinkImpairment(loss=0.2, latency_s=0.05, jitter_s=0.01, duplicate=0.1, reorder=0.1),
}


def fly_paper(mode: str, imp: LinkImpairment | None, *, onset_traj_s: float | None = None,
              health: bool = True, after_s: float = 8.0) -> dict:
    """The paper scenario as ``sitl-flight`` flies it (scenario's seed, trajectory, tuned
    autopilot PID; the scenario's NDOB gains in motor mode), plant and companion in process
    on one simulated clock; ``imp`` on the link from the start, or from trajectory time
    ``onset_traj_s`` for ``after_s``. Paper metrics over t ≥ 2 s minus [5, 6) s."""
    from companion.flightplan import load_flight_plan
    from sitl_plant.scenario import load_scenario

    sc = load_scenario("paper")
    plan = load_flight_plan(sc.source)
    kw = {"ndob_gains": plan.ndob, "pid_gains": plan.pid} if mode == "motors" else {}
    cfg = CompanionConfig(mode=mode, trajectory=plan.trajectory, trajectory_source="given",
                          start_at_s=PAPER_START_S, duration_s=sc.run.duration_s,
                          link_health=DEFAULT_HEALTH if health else None, **kw)
    rig = Rig(cfg, scenario=sc.source, scenario_start_s=PAPER_START_S, plant_seed=sc.run.seed,
              tuned_pid=True)
    end_s = PAPER_START_S + sc.run.duration_s
    onset = math.nan
    raised = None
    try:
        if onset_traj_s is None:
            if imp is not None:
                rig.impair(imp)
            # (+ 4 s: on a lossy link the 1 Hz heartbeat showing Hold may come late)
            rig.run_until(lambda: rig.comp.finished or rig.now() > end_s + 4.0, end_s + 10.0)
        else:
            rig.run_until(lambda: rig.now() >= PAPER_START_S + onset_traj_s, end_s)
            onset = rig.now()
            assert imp is not None
            rig.impair(imp)
            rig.run(after_s)
    except ValueError as exc:  # raised out of Companion.step: its process would die
        raised = str(exc)
    finally:
        rig.close()
    t, tt, e = np.array(rig.t), np.array(rig.t_traj), np.array(rig.err)
    w = (tt >= 2.0) & ~((tt >= 5.0) & (tt < 6.0)) & np.isfinite(e)
    st, hs = rig.comp.state, rig.comp.health_state
    r: dict = {"phase": rig.comp.phase, "reason": st.reason if st else "", "raised": raised,
               "flew": bool(w.any()), "armed_end": rig.armed[-1],
               "ever_armed": any(rig.armed)}
    if w.any():
        r["max_ep"] = float(e[w].max())
        r["rms_ep"] = float(np.sqrt(np.mean(e[w] ** 2)))
    if onset_traj_s is not None:
        i0 = int(np.searchsorted(t, onset))
        r["after_onset_max_ep"] = float(np.nanmax(e[i0:])) if np.isfinite(e[i0:]).any() \
            else math.nan
        r["detect_s"] = st.degraded_s - onset if st is not None else math.nan
        hold = np.array(rig.mode) == PX4_HOLD
        hi = next((i for i in range(i0, len(t)) if hold[i]), None)
        if hi is not None:
            r["hold_s"] = float(t[hi] - onset)
            before = e[i0:hi]
            r["before_hold_max_ep"] = float(np.nanmax(before)) if np.isfinite(before).any() \
                else 0.0
            p = np.array(rig.pos[hi:])
            r["brake_m"] = float(np.max(np.linalg.norm(p - p[0], axis=1)))
            q = p[round(SETTLE_S / DT):]
            r["hold_drift_m"] = float(np.max(np.linalg.norm(q - q.mean(axis=0), axis=1)))
    if hs is not None:
        r["rtt_max_ms"] = hs.rtt_max_seen_s * 1e3
        r["lag_max_ms"] = hs.lag_max_seen_s * 1e3
        r["loss"] = hs.loss
    return r


def _fmt(mode: str, case: str, r: dict) -> str:
    keys = ("max_ep", "rms_ep", "after_onset_max_ep", "detect_s", "hold_s",
            "before_hold_max_ep", "brake_m", "hold_drift_m", "rtt_max_ms", "lag_max_ms", "loss")
    vals = ", ".join(f"{k} {r[k]:.4g}" for k in keys if k in r)
    return (f"\npaper {mode} {case}: {r['phase'].value} ({r['reason']}), {vals}"
            + (f", raised {r['raised'][:60]!r}" if r["raised"] else ""))


@pytest.mark.slow  # ~10–20 s each
@pytest.mark.parametrize("mode", ["motors", "attitude"])
@pytest.mark.parametrize("case", ["loss20", "dup10", "reo10"])
def test_paper_within_twice_the_bound_under_loss_duplicates_reordering(mode, case) -> None:
    """From the start, link monitor on: it must not trip, and NDOB keeps the bound."""
    r = fly_paper(mode, IMPAIRMENTS[case])
    print(_fmt(mode, case, r))
    assert r["phase"] is Phase.DONE and r["reason"].startswith("hold"), r
    assert r["max_ep"] < BOUND_M


@pytest.mark.slow  # ~10 s each
@pytest.mark.parametrize("mode", ["motors", "attitude"])
@pytest.mark.parametrize("case", ["lat50", "all"])
def test_paper_latency_onset_declared_degraded_and_held(mode, case) -> None:
    """50 ± 10 ms each way (alone, or with 20 % loss, 10 % duplicates and reordering) from
    trajectory t = 3 s: declared degraded within ~0.1 s, Hold within ~0.16 s, the error before
    the handback within the bound, the vehicle held."""
    r = fly_paper(mode, IMPAIRMENTS[case], onset_traj_s=3.0)
    print(_fmt(mode, case, r))
    assert r["phase"] is Phase.DONE and r["reason"] == "hold, armed", r
    lo = 0.05 + DEFAULT_HEALTH.lag_time_s
    assert lo - 1e-9 <= r["detect_s"] <= lo + 0.01 + 2 * DT
    assert r["hold_s"] - r["detect_s"] <= 0.06 + 0.01 + 2 * DT  # uplink latency + a step
    assert r["before_hold_max_ep"] < BOUND_M
    assert r["brake_m"] < 2.5 and r["hold_drift_m"] < 0.2 and r["armed_end"]


@pytest.mark.slow  # ~10 s each
@pytest.mark.parametrize("mode", ["motors", "attitude"])
def test_paper_latency_onset_without_the_monitor_leaves_the_bound(mode) -> None:
    """Why the monitor: without it the same onset takes NDOB out of the bound (attitude:
    an oscillation of the position loop; motors: divergence, until the non-finite estimate
    is a controller fault: the companion does not die, it hands back to Hold)."""
    r = fly_paper(mode, LATENCY, onset_traj_s=3.0, health=False)
    print(_fmt(mode, "lat50, no monitor", r))
    assert r["after_onset_max_ep"] > 3 * BOUND_M, r
    assert r["raised"] is None, r  # nothing raised out of Companion.step
    if mode == "motors":
        # handed back: Hold confirmed, or the diverged vehicle disarmed by the autopilot (on
        # the ground) before it was (DONE comes only from the handback)
        assert r["phase"] is Phase.DONE, r
        assert r["reason"].startswith("hold") or r["reason"].endswith("disarmed"), r


# ------------------------------------------------------------------------------------------
# the options
# ------------------------------------------------------------------------------------------


def test_sitl_flight_link_options_validated(capsys) -> None:
    from sitl_plant.cli import main

    for argv, msg in ((["--link-loss", "1"], "--link-loss 1.0: must be in [0, 1)"),
                      (["--link-reorder", "-0.1"], "--link-reorder -0.1"),
                      (["--link-jitter-ms", "nan"], "--link-jitter-ms nan"),
                      (["--link-latency-ms", "50"], "need --realtime"),
                      (["--link-loss", "0.2", "--inproc"], "not with --inproc"),
                      (["--link-loss", "0.2", "--link-seed", "-1"], "--link-seed -1"),
                      (["--link-loss", "0.2", "--companion-link", "direct"],
                       "not with --companion-link direct"),
                      (["--inproc", "--companion-link", "direct"], "are for MAVLink runs")):
        assert main(argv) == 2, argv
        assert msg in capsys.readouterr().err, argv


def test_link_impairment_becomes_bridge_options_per_direction() -> None:
    from companion.params import ConfigError
    from sitl_plant.flight import link_impairment_args

    imp = LinkImpairment(loss=0.2, latency_s=0.05, jitter_s=0.01, duplicate=0.1, reorder=0.1)
    args = link_impairment_args(imp, "both", seed=7)
    pairs = list(zip(args[::2], args[1::2], strict=True))
    assert ("--loss", "companion=0.2") in pairs and ("--loss", "autopilot=0.2") in pairs
    assert ("--latency-ms", "companion=50") in pairs and ("--jitter-ms", "autopilot=10") in pairs
    assert ("--duplicate", "companion=0.1") in pairs and ("--reorder", "autopilot=0.1") in pairs
    assert pairs[-1] == ("--seed", "7")
    down = link_impairment_args(LinkImpairment(loss=0.2), "to-companion")
    assert down == ["--loss", "companion=0.2", "--seed", "1"]
    assert link_impairment_args(LinkImpairment(), "both") == []
    with pytest.raises(ConfigError, match="link direction"):
        link_impairment_args(imp, "sideways")
    # and the bridge accepts them
    from mavlink_bridge.cli import _parser, link_specs

    ns = _parser().parse_args(["--autopilot", "udpin://127.0.0.1:1", "--endpoint",
                               "companion=udpin://127.0.0.1:2", *args])
    specs = {s.name: s.impairment for s in link_specs(ns)}
    assert specs["companion"] == specs["autopilot"] == imp


def test_companion_link_health_options(capsys) -> None:
    from companion.process import main

    assert main(["--connect", "udpin://127.0.0.1:1", "--link-health-param", "LH_RTT_MAX=0.01"]
                ) == 2
    assert "LH_RTT_OK" in capsys.readouterr().err  # 0.03 > 0.01: named
    assert main(["--connect", "udpin://127.0.0.1:1", "--link-health-param", "LH_NOPE=1"]) == 2
    assert "LH_RTT_MAX" in capsys.readouterr().err
    assert main(["--connect", "udpin://127.0.0.1:1", "--no-link-health",
                 "--link-health-param", "LH_RTT_N=3"]) == 2
