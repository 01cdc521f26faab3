"""Link health: is the companion's link to the autopilot still good enough to fly on? Pure.

``monitor = LinkHealthMonitor(params)``; ``state = monitor.init()``; once per control step
``state, out = monitor.step(state, inputs, now_s)``. ``now_s`` is the companion's clock (the
one the link stamps arrivals with). Four conditions, each with its own hysteresis; the link
is *degraded* while any of them holds:

* **Round trip** (the feedback loop's delay: setpoints up, telemetry down). The monitor
  schedules a TIMESYNC request (``tc1 = 0``, ``ts1`` = our time in ns) every
  ``timesync_period_s`` (:attr:`LinkHealthOutput.timesync_request_ns`: the driver sends it);
  an answer (``tc1 ≠ 0``) echoing a pending ``ts1`` gives ``rtt = now − ts1``, as PX4's and
  MAVSDK's timesync do. ``rtt_count`` consecutive round trips above ``rtt_max_s`` set the
  condition, ``rtt_count`` consecutive ones below ``rtt_ok_s`` clear it. Lost requests or
  answers are no measurement (they are dropped after ``timesync_timeout_s``), so loss alone
  never looks like latency. With requests at period T and a constant round trip L > rtt_max,
  the first request at t0: degraded at ``t0 + (rtt_count − 1)·T + L`` (to a control step).
  ``rtt_count`` consecutive = the least of the last ``rtt_count`` round trips, so a packet
  reordered or jittered now and then (a long round trip among short ones) is no latency:
  with 10 % of the packets held 50 ms each way, 19 % of the round trips are long, 8 in a
  row happen once in ~6·10⁵ (once in ~3 h at 50 Hz).
* **Lag** (the downlink's delay growing): each attitude sample's ``arrival − autopilot time``
  is the clock offset plus its latency; its least value seen is the offset at the least
  latency (as the companion's clock offset estimate), forgotten at ``lag_forget`` s/s so a
  slow drift between the clocks is not taken for latency. ``lag = arrival − time − least``;
  every sample beyond ``lag_max_s`` for ``lag_time_s`` of arrival time sets, every one
  below ``lag_ok_s`` for as long clears (a duration, not a count: a burst of samples read
  at once after a stall of the loop is no evidence). A latency step of D > lag_max shows at
  the first delayed sample (D after the onset) and is declared ``lag_time_s`` later, to a
  sample period: ~D + 40 ms, sooner than ``rtt_count`` round trips. It cannot see uplink
  latency nor a latency there from the start: the round trip does (before OFFBOARD).
* **Loss**: an exponentially weighted ratio of lost attitude samples, ``α = 1/loss_window``
  per expected sample, the expected ones counted from the gaps in the samples' autopilot
  times (``sample_period_s``; a duplicate or reordered sample is rejected as stale by the
  link before it gets here, so reordering counts as loss). Above ``loss_max`` sets, below
  ``loss_ok`` clears.
* **Gap**: no attitude sample arrived for ``gap_max_s`` (once one has): set; the next sample
  clears it (a link that stopped, or a latency step beyond ``gap_max_s``).

The monitor only reports; what to do about it (hand back to the autopilot's Hold) is the
offboard machine's (:mod:`companion.mavlink.offboard`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.frozen import builder
from companion.params import ConfigError, ParamGroup, param

NAN = float("nan")


@dataclass(frozen=True, slots=True)
class LinkHealthParams(ParamGroup):
    """Thresholds of :class:`LinkHealthMonitor`, declared as parameters (``LH_*``: units,
    defaults, bounds); ``companion --link-health-param LH_X=V`` sets them."""

    rtt_max_s: float = param("LH_RTT_MAX", 0.05, 0.001, 5.0, "s",
                             "TIMESYNC round trip above which the link is degraded")
    rtt_ok_s: float = param("LH_RTT_OK", 0.03, 0.001, 5.0, "s",
                            "round trip below which it is good again (≤ LH_RTT_MAX)")
    rtt_count: int = param("LH_RTT_N", 8, 1, 100, "",
                           "consecutive round trips beyond a threshold to change state",
                           is_int=True)
    timesync_period_s: float = param("LH_TSYNC_T", 0.02, 0.004, 10.0, "s",
                                     "TIMESYNC request period")
    timesync_timeout_s: float = param("LH_TSYNC_TOUT", 2.0, 0.01, 60.0, "s",
                                      "an unanswered request is dropped after this long")
    loss_max: float = param("LH_LOSS_MAX", 0.5, 0.0, 1.0, "",
                            "attitude sample loss ratio above which the link is degraded")
    loss_ok: float = param("LH_LOSS_OK", 0.35, 0.0, 1.0, "",
                           "loss ratio below which it is good again (≤ LH_LOSS_MAX)")
    loss_window: int = param("LH_LOSS_N", 250, 1, 100_000, "",
                             "loss ratio averaging window, in expected samples (α = 1/N)",
                             is_int=True)
    sample_period_s: float = param("LH_ATT_T", 0.004, 1e-4, 1.0, "s",
                                   "expected attitude sample period (ATTITUDE at 250 Hz)")
    # default = the link's sample timeout, where the offboard machine's own "samples lost"
    # handback (checked first) acts; lower it to hand back to Hold sooner
    gap_max_s: float = param("LH_GAP_MAX", 0.5, 0.005, 10.0, "s",
                             "no attitude sample for this long: degraded")
    lag_max_s: float = param("LH_LAG_MAX", 0.025, 0.001, 5.0, "s",
                             "sample delay above the least seen beyond which degraded")
    lag_ok_s: float = param("LH_LAG_OK", 0.015, 0.001, 5.0, "s",
                            "sample delay below which it is good again (≤ LH_LAG_MAX)")
    lag_time_s: float = param("LH_LAG_T", 0.04, 0.0, 10.0, "s",
                              "time every sample stays beyond a lag threshold to change state")
    lag_forget: float = param("LH_LAG_FORGET", 0.002, 0.0, 1.0, "s/s",
                              "rate at which the least delay seen is forgotten (clock drift)")

    def __post_init__(self) -> None:
        ParamGroup.__post_init__(self)
        if self.rtt_ok_s > self.rtt_max_s:
            raise ConfigError(f"LinkHealthParams: rtt_ok_s (LH_RTT_OK) = {self.rtt_ok_s:g} s "
                              f"must be ≤ rtt_max_s (LH_RTT_MAX) = {self.rtt_max_s:g} s")
        if self.lag_ok_s > self.lag_max_s:
            raise ConfigError(f"LinkHealthParams: lag_ok_s (LH_LAG_OK) = {self.lag_ok_s:g} s "
                              f"must be ≤ lag_max_s (LH_LAG_MAX) = {self.lag_max_s:g} s")
        if self.loss_ok > self.loss_max:
            raise ConfigError(f"LinkHealthParams: loss_ok (LH_LOSS_OK) = {self.loss_ok:g} must "
                              f"be ≤ loss_max (LH_LOSS_MAX) = {self.loss_max:g}")


@dataclass(frozen=True, slots=True)
class LinkHealthInputs:
    """What the link saw since the last step: ``timesync_answers_ns``, the ``ts1`` of the
    TIMESYNC answers (``tc1 ≠ 0``) from the autopilot; ``attitude_times_s``, the autopilot
    times (s) of the attitude samples accepted, in arrival order. Samples and answers count
    as arrived at the step's ``now_s``."""

    timesync_answers_ns: tuple[int, ...] = ()
    attitude_times_s: tuple[float, ...] = ()


@dataclass(frozen=True, slots=True)
class LinkHealthState:
    """Everything the monitor carries between steps (immutable)."""

    degraded: bool = False
    reason: str = ""  # the condition(s) that hold, "" when healthy
    changed_s: float = NAN  # when ``degraded`` last changed
    next_request_s: float = -math.inf
    pending_ns: tuple[int, ...] = ()  # requests sent, not answered yet (our time, ns)
    rtt_s: float = NAN  # the last round trip measured
    rtt_max_seen_s: float = 0.0
    rtt_measured: int = 0
    rtt_run: int = 0  # consecutive round trips beyond the threshold that would flip rtt_bad
    rtt_bad: bool = False
    loss: float = 0.0  # EWMA loss ratio of attitude samples
    loss_bad: bool = False
    lag_base_s: float = math.inf  # least arrival − autopilot time seen (forgetting), s
    lag_s: float = 0.0  # the last sample's delay above it
    lag_max_seen_s: float = 0.0
    lag_since_s: float = NAN  # arrival of the first of the samples beyond that threshold
    lag_bad: bool = False
    last_sample_s: float = NAN  # autopilot time of the last attitude sample
    last_arrival_s: float = NAN  # its arrival (our clock)
    gap_bad: bool = False


@dataclass(frozen=True, slots=True)
class LinkHealthOutput:
    """``timesync_request_ns``: send TIMESYNC(tc1 = 0, ts1 = this) now (None: not now);
    ``became_degraded`` / ``became_healthy``: the state changed at this step."""

    timesync_request_ns: int | None = None
    became_degraded: bool = False
    became_healthy: bool = False


_QUIET = LinkHealthOutput()  # nothing to send, nothing changed
_build_state = builder(LinkHealthState)  # the per-step state, without the frozen __init__


class LinkHealthMonitor:
    """The link health monitor (module docstring): immutable parameters, pure methods."""

    def __init__(self, params: LinkHealthParams = LinkHealthParams()) -> None:
        self.params = params
        self._alpha = 1.0 / params.loss_window
        self._keep = 1.0 - self._alpha

    def init(self) -> LinkHealthState:
        return LinkHealthState()

    def step(self, state: LinkHealthState, inputs: LinkHealthInputs,
             now_s: float) -> tuple[LinkHealthState, LinkHealthOutput]:
        """One step at ``now_s`` (s, the companion's clock); pure."""
        p = self.params
        st = state
        # -- round trips -------------------------------------------------------------------
        pending = st.pending_ns
        rtt, run, bad, n, top = st.rtt_s, st.rtt_run, st.rtt_bad, st.rtt_measured, \
            st.rtt_max_seen_s
        for ts1 in inputs.timesync_answers_ns:
            if ts1 not in pending:
                continue  # not ours, a duplicate, or given up on
            pending = tuple(x for x in pending if x != ts1)
            rtt = max(0.0, now_s - ts1 * 1e-9)
            n += 1
            top = max(top, rtt)
            beyond = rtt <= p.rtt_ok_s if bad else rtt > p.rtt_max_s
            run = run + 1 if beyond else 0
            if run >= p.rtt_count:
                bad, run = not bad, 0
        oldest = now_s - p.timesync_timeout_s
        pending = tuple(x for x in pending if x * 1e-9 >= oldest)
        request = None
        nxt = st.next_request_s
        if now_s >= nxt:
            request = max(1, round(now_s * 1e9))
            if request not in pending:
                pending = (*pending, request)
            nxt = nxt + p.timesync_period_s
            if nxt <= now_s:
                nxt = now_s + p.timesync_period_s
        # -- loss and gaps -------------------------------------------------------------------
        loss, last_t, last_arr, gap_bad = st.loss, st.last_sample_s, st.last_arrival_s, \
            st.gap_bad
        base, lag, lag_top, lag_since, lag_bad = st.lag_base_s, st.lag_s, st.lag_max_seen_s, \
            st.lag_since_s, st.lag_bad
        if inputs.attitude_times_s and last_arr == last_arr:
            base += p.lag_forget * (now_s - last_arr)
        for t in inputs.attitude_times_s:
            d = now_s - t
            if d < base:
                base = d
            lag = d - base
            lag_top = max(lag_top, lag)
            beyond = lag <= p.lag_ok_s if lag_bad else lag > p.lag_max_s
            if not beyond:
                lag_since = NAN
            elif lag_since != lag_since:
                lag_since = now_s
            if lag_since == lag_since and now_s - lag_since >= p.lag_time_s:
                lag_bad, lag_since = not lag_bad, NAN
            if last_t == last_t:
                missed = max(0, round((t - last_t) / p.sample_period_s) - 1)
                # ``missed`` samples lost (x = 1), then this one received (x = 0)
                keep_m = self._keep ** missed
                loss = (1.0 - keep_m * (1.0 - loss)) * self._keep
            last_t, last_arr = t, now_s
        if inputs.attitude_times_s:
            gap_bad = False
        elif last_arr == last_arr and now_s - last_arr > p.gap_max_s:
            gap_bad = True
        loss_bad = loss > (p.loss_ok if st.loss_bad else p.loss_max)
        # -- verdict ---------------------------------------------------------------------------
        why = []
        if bad:
            why.append(f"rtt {rtt * 1e3:.0f} ms")
        if lag_bad:
            why.append(f"lag {lag * 1e3:.0f} ms")
        if loss_bad:
            why.append(f"loss {100.0 * loss:.0f} %")
        if gap_bad:
            why.append(f"no samples {now_s - last_arr:.1f} s")
        degraded = bool(why)
        changed = degraded != st.degraded
        # built directly (dataclasses.replace costs several µs more per step), every field
        st = _build_state(
            degraded=degraded, reason=", ".join(why) if why else "",
            changed_s=now_s if changed else st.changed_s, next_request_s=nxt,
            pending_ns=pending, rtt_s=rtt, rtt_max_seen_s=top, rtt_measured=n, rtt_run=run,
            rtt_bad=bad, loss=loss, loss_bad=loss_bad, lag_base_s=base, lag_s=lag,
            lag_max_seen_s=lag_top, lag_since_s=lag_since, lag_bad=lag_bad,
            last_sample_s=last_t, last_arrival_s=last_arr, gap_bad=gap_bad)
        if request is None and not changed:
            return st, _QUIET  # (most steps: no object to build)
        return st, LinkHealthOutput(request, changed and degraded, changed and not degraded)
