"""The fixed-rate scheduler: absolute deadlines (no drift), overruns skipped and counted."""

from __future__ import annotations

from athena_hil.shell.timebase import FixedRateScheduler, MonotonicClock, SteppedClock

PERIOD_NS = 1_000_000


def test_deadlines_are_absolute_multiples_of_the_period():
    clock = SteppedClock(start_ns=5)
    sched = FixedRateScheduler(clock, PERIOD_NS, 0, start_ns=PERIOD_NS)
    deadlines = []
    for _ in range(1000):
        wake = sched.wait()
        deadlines.append(wake.deadline_ns)
        clock.stall(PERIOD_NS // 3)           # compute time never shifts the next deadline
        assert not sched.end_cycle()
    assert deadlines == [PERIOD_NS * (n + 1) for n in range(1000)]
    assert sched.overruns == 0 and sched.skipped_deadlines == 0


def test_an_overrun_skips_the_missed_deadlines_without_a_burst():
    clock = SteppedClock()
    sched = FixedRateScheduler(clock, PERIOD_NS, 0, start_ns=0)
    sched.wait()
    clock.stall(3 * PERIOD_NS + 1)            # the cycle ran into the fourth period
    assert sched.end_cycle()
    wake = sched.wait()
    assert wake.deadline_ns == 4 * PERIOD_NS  # the next future deadline, not 1, 2, 3 in a row
    assert (sched.overruns, sched.skipped_deadlines, sched.overruns_in_a_row) == (1, 3, 1)
    assert not sched.end_cycle()
    assert sched.overruns_in_a_row == 0


def test_consecutive_overruns_are_counted_in_a_row():
    clock = SteppedClock()
    sched = FixedRateScheduler(clock, PERIOD_NS, 0, start_ns=0)
    for n in range(1, 4):
        sched.wait()
        clock.stall(2 * PERIOD_NS)
        assert sched.end_cycle() and sched.overruns_in_a_row == n


def test_real_clock_wakes_at_or_after_the_deadline():
    clock = MonotonicClock()
    start = clock.now_ns() + PERIOD_NS
    sched = FixedRateScheduler(clock, PERIOD_NS, 200_000, start_ns=start)
    previous = None
    for _ in range(20):
        wake = sched.wait()
        # On the grid and increasing (a loaded machine may skip deadlines, never shift them).
        assert (wake.deadline_ns - start) % PERIOD_NS == 0
        assert previous is None or wake.deadline_ns > previous
        assert wake.wake_ns >= wake.deadline_ns   # never early (the spin finishes the sleep)
        previous = wake.deadline_ns
        sched.end_cycle()
