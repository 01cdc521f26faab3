"""Telemetry stream schedule: PX4 default rates and SET_MESSAGE_INTERVAL semantics."""

import pytest

from sitl_plant.mav import streams as s


def count(sched: s.StreamSchedule, msg_id: int, seconds: float, dt: float = 0.001) -> int:
    n = 0
    for k in range(round(seconds / dt)):
        n += msg_id in sched.due(k * dt)
    return n


def test_default_rates_per_mode():
    gcs = s.StreamSchedule("normal")
    assert count(gcs, s.ATTITUDE, 2.0) == 30  # 15 Hz
    assert count(s.StreamSchedule("normal"), s.HOME_POSITION, 4.0) == 2  # 0.5 Hz
    onboard = s.StreamSchedule("onboard")
    assert count(onboard, s.HIGHRES_IMU, 1.0) == 50
    assert s.HIGHRES_IMU not in s.StreamSchedule("normal").defaults()
    assert count(s.StreamSchedule("normal", sitl_extras=True), s.ATTITUDE, 1.0) == 50


def test_set_message_interval_semantics():
    sch = s.StreamSchedule("normal")
    sch.set_interval(s.HIGHRES_IMU, 4000, 0.0)  # 250 Hz
    assert sch.interval_us(s.HIGHRES_IMU) == 4000
    assert count(sch, s.HIGHRES_IMU, 1.0) == 250
    sch.set_interval(s.ATTITUDE, -1, 0.0)
    assert sch.interval_us(s.ATTITUDE) == -1 and count(sch, s.ATTITUDE, 1.0) == 0
    sch.set_interval(s.ATTITUDE, 0, 0.0)  # back to default
    assert sch.interval_us(s.ATTITUDE) == round(1e6 / 15)
    with pytest.raises(ValueError):
        sch.set_interval(s.ATTITUDE, float("nan"), 0.0)
    with pytest.raises(ValueError):
        sch.set_interval(s.ATTITUDE, 10, 0.0)  # 100 kHz: refused, old value kept
    assert sch.interval_us(s.ATTITUDE) == round(1e6 / 15)
    with pytest.raises(ValueError):
        s.StreamSchedule("loud")


def test_no_burst_after_a_pause():
    sch = s.StreamSchedule("normal")
    assert s.ATTITUDE in sch.due(0.0)
    assert sch.due(10.0).count(s.ATTITUDE) == 1  # one message, not 150 queued ones


def test_a_phase_starts_the_default_streams_later_and_keeps_their_rates():
    """The API link's schedule (phase 8 ms) and the GCS link's: the same rates, but their
    50 Hz streams never fall on the same 4 ms control step; a stream set by
    SET_MESSAGE_INTERVAL starts when it is set, whatever the phase."""
    from sitl_plant.mav.process import API_STREAM_PHASE_S, DEFAULT_LINKS

    assert DEFAULT_LINKS[1].name == "api" and DEFAULT_LINKS[1].phase_s == API_STREAM_PHASE_S
    gcs = s.StreamSchedule("normal", sitl_extras=True)
    api = s.StreamSchedule("onboard", phase_s=API_STREAM_PHASE_S)
    steps_gcs, steps_api = set(), set()
    for k in range(500):  # 2 s of 4 ms control steps
        if s.GLOBAL_POSITION_INT in gcs.due(k * 0.004):
            steps_gcs.add(k)
        if s.GLOBAL_POSITION_INT in api.due(k * 0.004):
            steps_api.add(k)
    assert len(steps_gcs) == len(steps_api) == 100  # 50 Hz each
    assert min(steps_gcs) == 0 and min(steps_api) == 2  # 8 ms later
    assert not steps_gcs & steps_api
    late = s.StreamSchedule("onboard", phase_s=0.5)
    assert late.due(0.0) == [] and s.HEARTBEAT in late.due(0.5)
    late.set_interval(s.ATTITUDE, 4000, 0.6)
    assert s.ATTITUDE in late.due(0.6)
    for bad in (-0.001, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="phase"):
            s.StreamSchedule("normal", phase_s=bad)


def test_a_stagger_spreads_a_links_default_streams_over_the_control_steps():
    """With ``stagger_s`` (the plant's control step) the k-th default stream starts k steps
    late, modulo its interval: every rate stays as it was, the GCS link's three 50 Hz streams
    fall on three different control steps of five, and no step carries as many messages as
    the busiest one without the stagger."""
    dt = 0.004
    plain = s.StreamSchedule("normal", sitl_extras=True)
    spread = s.StreamSchedule("normal", sitl_extras=True, stagger_s=dt)
    counts_plain: dict[int, int] = {}
    counts_spread: dict[int, int] = {}
    per_step_plain, per_step_spread = [], []
    first: dict[int, int] = {}
    for k in range(2500):  # 10 s
        a, b = plain.due(k * dt), spread.due(k * dt)
        per_step_plain.append(len(a))
        per_step_spread.append(len(b))
        for mid in a:
            counts_plain[mid] = counts_plain.get(mid, 0) + 1
        for mid in b:
            counts_spread[mid] = counts_spread.get(mid, 0) + 1
            first.setdefault(mid, k)
    # the same number of each message over 10 s, give or take the one a late start misses
    assert counts_plain.keys() == counts_spread.keys()
    for mid, n in counts_plain.items():
        assert n - 1 <= counts_spread[mid] <= n, mid
    order = list(spread.defaults())
    for mid in order:  # k-th stream: k steps late, modulo its interval (in steps)
        period_steps = round(1.0 / spread.defaults()[mid] / dt)
        assert first[mid] == order.index(mid) % period_steps, mid
    fifty = [mid for mid, hz in spread.defaults().items() if hz == 50.0]
    assert len(fifty) == 3 and len({first[mid] % 5 for mid in fifty}) == 3
    assert max(per_step_spread) < max(per_step_plain)
    for bad in (-0.004, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="stagger"):
            s.StreamSchedule("normal", stagger_s=bad)


def test_the_plant_staggers_every_links_default_streams():
    """sitl-plant's GCS, API and companion links stagger their default streams by the
    control step (on the companion's link, in step, the 1, 5 and 10 Hz streams all fell on
    the whole-second step)."""
    from mavlink_bridge.transport import MemoryTransport
    from sitl_plant.autopilot.geo import GeoPoint
    from sitl_plant.mav.process import DEFAULT_LINKS, PX4_HOME, PlantProcess

    assert [spec.stagger for spec in DEFAULT_LINKS] == [True, True, True]
    ends = {spec.name: MemoryTransport.pair()[0] for spec in DEFAULT_LINKS}
    proc = PlantProcess("paper", list(DEFAULT_LINKS), home=GeoPoint(*PX4_HOME), transports=ends,
                        log=lambda line: None)
    try:
        got = {link.name: link.streams.stagger_s for link in proc.server.links}
    finally:
        proc.close()
    dt = proc.scenario.control_dt_s
    assert got == {"gcs": dt, "api": dt, "onboard": dt}
    # the companion's link over 2 s: the same messages, at most 3 a step instead of 17
    for stagger, busiest in ((0.0, 17), (dt, 3)):
        sched = s.StreamSchedule("onboard", stagger_s=stagger)
        per_step = [len(sched.due(k * dt)) for k in range(500)]
        assert max(per_step) == busiest and sum(per_step) == 666
