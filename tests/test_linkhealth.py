"""companion.linkhealth: closed-form detection times, hysteresis, loss ratio, gaps."""

from __future__ import annotations

import math

import pytest

from companion.linkhealth import (
    LinkHealthInputs,
    LinkHealthMonitor,
    LinkHealthParams,
    LinkHealthState,
)
from companion.params import ConfigError, specs

DT = 0.004


def _fly(mon: LinkHealthMonitor, rtt_of, t_end: float, *, st: LinkHealthState | None = None,
         t0: float = 0.0, lose=lambda k: False, samples: bool = True):
    """Step every DT from t0 to t_end; the autopilot answers request k after ``rtt_of(t)``
    (None: lost); an attitude sample per step unless ``lose(step)``. Returns the state and
    the times at which the state became degraded / healthy."""
    st = mon.init() if st is None else st
    answers: list[tuple[float, int]] = []  # (arrival, ts1)
    went_bad, went_good = [], []
    n = round((t_end - t0) / DT)
    for k in range(n + 1):
        now = t0 + k * DT
        due = tuple(ts for at, ts in answers if at <= now + 1e-12)
        answers = [(at, ts) for at, ts in answers if at > now + 1e-12]
        att = (now,) if samples and not lose(k) else ()
        st, out = mon.step(st, LinkHealthInputs(due, att), now)
        if out.timesync_request_ns is not None:
            r = rtt_of(now)
            if r is not None:
                answers.append((now + r, out.timesync_request_ns))
        if out.became_degraded:
            went_bad.append(now)
        if out.became_healthy:
            went_good.append(now)
    return st, went_bad, went_good


def test_constant_latency_above_threshold_degraded_at_closed_form_time() -> None:
    # requests at t = kT from 0, each answered after L > rtt_max: the N-th answer arrives at
    # (N - 1)T + L, rounded up to the next step
    p = LinkHealthParams(rtt_max_s=0.05, rtt_ok_s=0.03, rtt_count=5, timesync_period_s=0.1)
    L = 0.104
    st, bad, good = _fly(LinkHealthMonitor(p), lambda t: L, 2.0)
    expected = (p.rtt_count - 1) * p.timesync_period_s + L
    assert len(bad) == 1 and not good
    assert expected <= bad[0] < expected + DT + 1e-9
    assert st.degraded and st.rtt_bad and "rtt" in st.reason
    assert st.rtt_s == pytest.approx(L, abs=DT)
    assert not st.loss_bad and not st.gap_bad


def test_latency_below_threshold_never_degraded_and_pending_is_bounded() -> None:
    p = LinkHealthParams(rtt_max_s=0.05, rtt_ok_s=0.03, timesync_period_s=0.1)
    st, bad, _ = _fly(LinkHealthMonitor(p), lambda t: 0.048, 5.0)
    assert not bad and not st.degraded
    assert st.rtt_measured == pytest.approx(5.0 / p.timesync_period_s, abs=1)
    assert len(st.pending_ns) <= 1


def test_hysteresis_between_the_two_thresholds() -> None:
    # latency 0.1 s until t = 1 s, then 0.04 s (between rtt_ok and rtt_max: stays degraded),
    # then from t = 3 s 0.01 s: healthy again after N round trips below rtt_ok
    p = LinkHealthParams(rtt_max_s=0.05, rtt_ok_s=0.03, rtt_count=3, timesync_period_s=0.1)

    def rtt(t: float) -> float:
        return 0.1 if t < 1.0 else 0.04 if t < 3.0 else 0.01

    st, bad, good = _fly(LinkHealthMonitor(p), rtt, 5.0)
    assert len(bad) == 1 and bad[0] == pytest.approx(2 * 0.1 + 0.1, abs=DT + 1e-9)
    assert len(good) == 1
    # requests from 3.0 s (on the 4 ms grid, drifting by a step at most): the third one
    # (3.2 s) is answered at 3.21 s
    assert good[0] == pytest.approx(3.2 + 0.01, abs=2 * DT + 1e-9)
    assert not st.degraded


def test_isolated_spikes_and_lost_answers_are_not_latency() -> None:
    p = LinkHealthParams(rtt_max_s=0.05, rtt_count=3, timesync_period_s=0.1)
    n = {"k": 0}

    def rtt(t: float) -> float | None:
        n["k"] += 1
        k = n["k"]
        if k % 3 == 0:
            return None  # every third request or answer lost
        return 0.2 if k % 3 == 1 else 0.005  # spikes, never 3 in a row among the answered

    st, bad, _ = _fly(LinkHealthMonitor(p), rtt, 5.0)
    assert not bad and not st.degraded
    assert st.rtt_max_seen_s == pytest.approx(0.2, abs=DT)
    # unanswered requests are given up after timesync_timeout_s
    assert all(ts * 1e-9 >= 5.0 - p.timesync_timeout_s for ts in st.pending_ns)


def test_loss_ratio_converges_to_the_sample_loss_and_trips_with_hysteresis() -> None:
    p = LinkHealthParams(loss_max=0.5, loss_ok=0.35, loss_window=50)
    mon = LinkHealthMonitor(p)
    # 1 in 5 samples lost: the EWMA settles around 0.2 (± the last few draws' weight)
    st, bad, _ = _fly(mon, lambda t: 0.001, 3.0, lose=lambda k: k % 5 == 0)
    assert not bad and st.loss == pytest.approx(0.2, abs=0.05)
    # then 3 in 4 lost: above loss_max
    st, bad, _ = _fly(mon, lambda t: 0.001, 6.0, st=st, t0=3.0 + DT, lose=lambda k: k % 4 != 0)
    assert len(bad) == 1 and st.loss_bad and st.degraded
    # the EWMA from ~0.2 towards 0.75: closed form of the crossing, in expected samples,
    # 1 - (1 - a)^n (1 - 0.2) > ... approximately; it must have taken at least a few samples
    assert bad[0] - 3.0 > 10 * DT
    # 40 % loss: between the thresholds, stays degraded
    st, _, good = _fly(mon, lambda t: 0.001, 9.0, st=st, t0=6.0 + DT,
                       lose=lambda k: k % 5 in (0, 1))
    assert not good and st.degraded
    # no loss: healthy again
    st, _, good = _fly(mon, lambda t: 0.001, 12.0, st=st, t0=9.0 + DT)
    assert len(good) == 1 and not st.degraded and st.loss < p.loss_ok


def test_loss_ewma_closed_form() -> None:
    # one sample after a gap of m lost ones: loss = (1 - (1 - a)^m (1 - l0)) (1 - a)
    p = LinkHealthParams(loss_window=10, sample_period_s=0.004)
    mon = LinkHealthMonitor(p)
    st = mon.init()
    st, _ = mon.step(st, LinkHealthInputs((), (0.0,)), 0.0)
    st, _ = mon.step(st, LinkHealthInputs((), (0.004 * 7,)), 0.03)  # 6 lost, then one
    a = 0.1
    assert st.loss == pytest.approx((1 - (1 - a) ** 6) * (1 - a), rel=1e-12)


def test_gap_in_samples_degrades_and_next_sample_clears() -> None:
    p = LinkHealthParams(gap_max_s=0.3)
    mon = LinkHealthMonitor(p)
    st, bad, good = _fly(mon, lambda t: 0.001, 1.0)
    assert not bad
    st, bad, _ = _fly(mon, lambda t: 0.001, 1.5, st=st, t0=1.0 + DT, samples=False)
    assert len(bad) == 1 and bad[0] == pytest.approx(1.0 + 0.3, abs=2 * DT)
    assert st.gap_bad and "no samples" in st.reason
    st, _, good = _fly(mon, lambda t: 0.001, 1.6, st=st, t0=1.5 + DT)
    assert len(good) == 1 and good[0] == pytest.approx(1.5 + DT)
    # the 125 samples of the gap (1.004 .. 1.5 s) counted as lost, then 25 received
    a = 1 / p.loss_window
    assert st.loss == pytest.approx((1 - (1 - a) ** 125) * (1 - a) ** 25, rel=1e-6)
    assert st.loss < p.loss_max


def test_requests_scheduled_at_the_period_and_foreign_answers_ignored() -> None:
    p = LinkHealthParams(timesync_period_s=0.1)
    mon = LinkHealthMonitor(p)
    st = mon.init()
    sent = []
    for k in range(251):
        now = k * DT
        st, out = mon.step(st, LinkHealthInputs((123, 456)), now)
        if out.timesync_request_ns is not None:
            sent.append(out.timesync_request_ns * 1e-9)
    assert len(sent) == 11 and sent[1] - sent[0] == pytest.approx(0.1, abs=DT)
    assert st.rtt_measured == 0 and math.isnan(st.rtt_s)


def test_params_declared_and_validated() -> None:
    names = {s.name for s in specs(LinkHealthParams)}
    assert {"LH_RTT_MAX", "LH_RTT_OK", "LH_RTT_N", "LH_LOSS_MAX", "LH_GAP_MAX"} <= names
    assert all(len(n) <= 16 for n in names)
    with pytest.raises(ConfigError, match="LH_RTT_OK"):
        LinkHealthParams(rtt_max_s=0.02, rtt_ok_s=0.03)
    with pytest.raises(ConfigError, match="LH_LOSS_OK"):
        LinkHealthParams(loss_max=0.2, loss_ok=0.3)
    with pytest.raises(ConfigError, match="rtt_max_s"):
        LinkHealthParams(rtt_max_s=-1.0)
    assert LinkHealthParams().with_param("LH_RTT_MAX", 0.08).rtt_max_s == 0.08


def _delayed(mon: LinkHealthMonitor, delay_of, t_end: float, *, st=None, t0: float = 0.0,
             offset_s: float = 1000.0, stall=None):
    """Samples made every DT at autopilot time τ arrive at τ + offset + delay_of(τ) on our
    clock (we step every DT, reading what has arrived); ``stall(now)`` true: the loop does
    not step (what arrives meanwhile is read at once afterwards). Returns state, times."""
    st = mon.init() if st is None else st
    made = 0
    bad, good = [], []
    n = round((t_end - t0) / DT)
    for k in range(n + 1):
        now = offset_s + t0 + k * DT
        if stall is not None and stall(now - offset_s):
            continue
        att = []
        while True:
            tau = (round(t0 / DT) + made) * DT
            if tau + offset_s + delay_of(tau) > now + 1e-12:
                break
            att.append(tau)
            made += 1
        st, out = mon.step(st, LinkHealthInputs((), tuple(att)), now)
        if out.became_degraded:
            bad.append(now - offset_s)
        if out.became_healthy:
            good.append(now - offset_s)
    return st, bad, good


def test_latency_step_on_the_downlink_declared_after_its_delay_plus_lag_time() -> None:
    # a constant clock offset (1000 s) and 2 ms of latency, then from t = 2 s 50 ms more:
    # the first delayed sample arrives at 2.05 s, every one after stays beyond lag_max, so
    # degraded at 2.05 + lag_time (to a step)
    p = LinkHealthParams(lag_max_s=0.025, lag_ok_s=0.015, lag_time_s=0.04, lag_forget=0.0)
    mon = LinkHealthMonitor(p)
    st, bad, good = _delayed(mon, lambda tau: 0.002 if tau < 2.0 else 0.052, 4.0)
    assert len(bad) == 1 and not good
    assert 2.05 + 0.04 - 1e-9 <= bad[0] <= 2.05 + 0.04 + 2 * DT
    assert st.lag_bad and st.reason.startswith("lag") and st.lag_s == pytest.approx(0.05, abs=DT)
    # back to 2 ms: healthy lag_time after the first sample below lag_ok
    st, bad, good = _delayed(mon, lambda tau: 0.002, 5.0, st=st, t0=4.0 + DT)
    assert len(good) == 1 and good[0] == pytest.approx(4.0 + DT + 0.002 + 0.04, abs=2 * DT)


def test_lag_ignores_a_stall_of_the_loop_and_a_latency_from_the_start() -> None:
    p = LinkHealthParams(lag_forget=0.0)
    # the loop stalls 100 ms: the samples of the stall are read at once, late, and then the
    # next ones on time; no duration beyond lag_max
    st, bad, _ = _delayed(LinkHealthMonitor(p), lambda tau: 0.002, 3.0,
                          stall=lambda t: 1.0 <= t < 1.1)
    assert not bad and st.lag_max_seen_s == pytest.approx(0.1, abs=2 * DT)
    # 80 ms of latency from the first sample: the least delay holds it, no lag
    st, bad, _ = _delayed(LinkHealthMonitor(p), lambda tau: 0.08, 3.0)
    assert not bad and st.lag_max_seen_s < 1e-9


def test_lag_forgets_a_slow_clock_drift() -> None:
    # the autopilot's clock runs 0.1 % slow: its samples look 1 ms/s later each second; with
    # lag_forget = 2 ms/s the least delay follows (lag bounded by ~DT), with 0 it grows
    drift = 1e-3
    st, bad, _ = _delayed(LinkHealthMonitor(LinkHealthParams(lag_forget=0.002)),
                          lambda tau: drift * tau, 40.0)
    assert not bad and st.lag_s < 0.005
    st, bad, _ = _delayed(LinkHealthMonitor(LinkHealthParams(lag_forget=0.0)),
                          lambda tau: drift * tau, 40.0)
    # 25 ms of lag after 25 s, declared lag_time later
    # (the arrival on the 4 ms step grid adds up to DT of delay: from 21 s)
    assert len(bad) == 1 and 25.0 - DT / drift <= bad[0] <= 25.0 + 0.05
