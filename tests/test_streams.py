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
