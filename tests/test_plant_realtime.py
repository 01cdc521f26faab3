"""The plant's real-time pacing (``PlantProcess.run`` without lockstep) on an injected clock:
the wall clock's schedule is kept; steps missed in a stall are made up, each starting
CATCH_UP_GAP periods after the last one ended, so that a controller has time to answer
each."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from mavlink_bridge.transport import MemoryTransport
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav.process import (
    CATCH_UP_BACKLOG,
    CATCH_UP_GAP,
    PX4_HOME,
    LinkSpec,
    PlantProcess,
)

STEP_COST_S = 2e-4  # wall time each control step takes on the fake clock


class FakeWall:
    """A monotonic clock that moves only when the loop sleeps or a step runs."""

    def __init__(self, oversleep: tuple[int, float] = (-1, 0.0)) -> None:
        self.now_s = 100.0
        self.n_sleeps = 0
        self.oversleep = oversleep  # (the sleep call, from 0, that lasts longer, by s)
        self.answer_at_s = float("inf")  # when the controller's next setpoint comes
        self.on_answer: Callable[[], None] = lambda: None

    def __call__(self) -> float:
        return self.now_s

    def sleep(self, s: float) -> None:
        assert s > 0.0
        if self.answer_at_s <= self.now_s + s:  # woken by the setpoint's arrival
            self.now_s = self.answer_at_s
            self.answer_at_s = float("inf")
            self.on_answer()
            return
        self.now_s += s + (self.oversleep[1] if self.n_sleeps == self.oversleep[0] else 0.0)
        self.n_sleeps += 1


def paced_run(stall_at: int, stall_s: float, n_steps: int = 60, speed: float = 1.0,
              oversleep: tuple[int, float] = (-1, 0.0), answer_s: float | None = None
              ) -> tuple[PlantProcess, np.ndarray, float, float]:
    """``n_steps`` real-time steps on a fake clock, step ``stall_at`` taking ``stall_s``
    longer, the sleep before step ``oversleep[0]`` lasting ``oversleep[1]`` s longer; with
    ``answer_s``, a controller's setpoint taken ``answer_s`` after each step's end:
    (plant, wall time at the start of each step (s), period (wall s), start (s))."""
    wall = FakeWall(oversleep)
    a, _b = MemoryTransport.pair(clock=wall)
    logs: list[str] = []
    proc = PlantProcess("sitl", [LinkSpec("onboard", "memory", "onboard")],
                        home=GeoPoint(*PX4_HOME), transports={"onboard": a}, log=logs.append)
    starts: list[float] = []
    step = proc.control_step

    def timed_step() -> None:
        starts.append(wall())
        step()
        wall.now_s += STEP_COST_S + (stall_s if len(starts) == stall_at + 1 else 0.0)
        if answer_s is not None:
            wall.answer_at_s = wall.now_s + answer_s

    def answer() -> None:
        proc.server.offboard_setpoints += 1  # (what _offboard counts for a setpoint taken)

    wall.on_answer = answer

    proc.control_step = timed_step  # type: ignore[method-assign]
    t_start = wall()
    try:
        proc.run(speed=speed, lockstep=False, duration_s=n_steps * proc.scenario.control_dt_s,
                 stop=lambda: False, clock=wall, sleep=wall.sleep)
    finally:
        proc.close()
    return proc, np.array(starts), proc.scenario.control_dt_s / speed, t_start



def period_default() -> float:
    """The control period (wall s) of the default scenario at 1×."""
    return paced_run(0, 0.0, n_steps=2)[2]

@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_steps_missed_in_a_stall_are_made_up_half_a_period_after_the_last(speed):
    k, stall = 20, 2.3  # step k takes 2.3 periods more: the next 2 steps' deadlines pass
    proc0, starts0, period, t0 = paced_run(k, 0.0, speed=speed)
    grid = t0 + period * np.arange(1, starts0.size + 1)  # the wall clock's schedule
    assert proc0.catch_up_steps == 0 and np.allclose(starts0, grid)
    proc, starts, _, t1 = paced_run(k, stall * period, speed=speed)
    assert t1 == t0
    gaps = np.diff(starts)
    # the stalled step's successor CATCH_UP_GAP periods after the stalled step ended (its
    # own deadline long past), and so every step until the schedule is reached again
    gap = CATCH_UP_GAP * period + STEP_COST_S  # start to start while catching up
    assert gaps[k] == pytest.approx(stall * period + gap)
    late = starts - grid
    behind = np.nonzero(late > 1e-9)[0]
    assert behind[0] == k + 1
    assert np.allclose(gaps[k + 1:behind[-1]], gap)
    # the backlog shrinks by period − gap a step, from 1.3 periods + the gap
    n_catch = behind[-1] - behind[0] + 1
    assert n_catch == int(np.ceil(late[k + 1] / (period - gap)))
    assert proc.catch_up_steps == n_catch
    # on schedule again: the simulation is not behind the wall clock
    assert np.allclose(starts[behind[-1] + 1:], grid[behind[-1] + 1:])
    assert np.all(gaps - STEP_COST_S >= CATCH_UP_GAP * period - 1e-12)


def test_a_wake_late_by_under_half_a_period_keeps_the_schedule():
    k = 20
    period = period_default()
    proc, starts, _, t0 = paced_run(0, 0.0, oversleep=(k, 0.3 * period))
    grid = t0 + period * np.arange(1, starts.size + 1)
    gaps = np.diff(starts)
    # step k woke 0.3 period late; from its end, 0.7 period less its cost to the next
    # deadline, over CATCH_UP_GAP: the schedule is kept
    assert gaps[k - 1] == pytest.approx(1.3 * period)
    assert gaps[k] == pytest.approx(0.7 * period)
    assert proc.catch_up_steps == 0 and proc.late_wakes == 0
    assert np.allclose(np.delete(starts, k), np.delete(grid, k))


def test_a_wake_late_by_over_half_a_period_gives_the_controller_that_much_more():
    # the stall came while the plant waited: the controller, paused as well, may have been
    # in the middle of its answer; the step waits CATCH_UP_GAP periods more after waking
    k = 20
    period = period_default()
    proc, starts, _, t0 = paced_run(0, 0.0, oversleep=(k, 2.7 * period))
    grid = t0 + period * np.arange(1, starts.size + 1)
    assert proc.late_wakes == 1
    assert starts[k] - grid[k] == pytest.approx((2.7 + CATCH_UP_GAP) * period)
    gaps = np.diff(starts)
    assert np.all(gaps - STEP_COST_S >= CATCH_UP_GAP * period - 1e-12)
    assert proc.catch_up_steps > 0
    assert np.allclose(starts[-5:], grid[-5:])  # the schedule reached again
    assert np.allclose(starts[:k], grid[:k])


def test_a_made_up_step_starts_when_the_answer_to_the_last_has_come():
    k, stall = 20, 2.3
    period = period_default()
    answer = 0.1 * period  # the controller's answer, after each step's telemetry
    proc, starts, _, t0 = paced_run(k, stall * period, answer_s=answer)
    grid = t0 + period * np.arange(1, starts.size + 1)
    gaps = np.diff(starts)
    late = starts - grid
    behind = np.nonzero(late > 1e-9)[0]
    # while behind, every step starts as the answer to the last one comes
    assert np.allclose(gaps[k + 1:behind[-1]], STEP_COST_S + answer)
    # out of the stall: the answers do not hurry a step that is on time
    assert np.allclose(starts[:k + 1], grid[:k + 1])
    assert np.allclose(starts[behind[-1] + 1:], grid[behind[-1] + 1:])
    # (and the step that reaches the schedule again: its time came before the answer)
    assert proc.catch_up_steps == behind.size + 1


def test_far_behind_the_steps_run_back_to_back_then_paced():
    # a long stall: the samples must not stay late for as long as a paced catch-up takes
    # (a link monitor would take it for latency); back to back until CATCH_UP_BACKLOG
    # periods behind, then paced
    k, stall = 20, 9.3
    proc, starts, period, t0 = paced_run(k, stall * period_default(), n_steps=80)
    grid = t0 + period * np.arange(1, starts.size + 1)
    gaps = np.diff(starts)
    late = (starts - grid) / period
    burst = np.nonzero(np.isclose(gaps, STEP_COST_S))[0]
    assert burst[0] == k + 1 and np.all(np.diff(burst) == 1)
    assert np.all(late[burst] > CATCH_UP_BACKLOG)  # each of them began that far behind
    # the next began within the bound (then waited its paced gap)
    assert late[burst[-1] + 1] <= CATCH_UP_BACKLOG + CATCH_UP_GAP + 2 * STEP_COST_S / period + 1e-6
    paced = gaps[burst[-1] + 1:]
    paced = paced[~np.isclose(paced, period)]
    assert paced.size > 0 and np.allclose(paced, CATCH_UP_GAP * period + STEP_COST_S)
    assert np.allclose(starts[-5:], grid[-5:])

