"""Clocks and the fixed-rate scheduler (the imperative shell's notion of time).

The loop takes a clock.  :class:`MonotonicClock` is real time (CLOCK_MONOTONIC,
absolute deadlines, hybrid sleep-then-spin).  :class:`SteppedClock` jumps to
each deadline at once, so the same loop runs as fast as the CPU allows and
deterministically (tests, batch tools).  Deadlines are absolute multiples of the
period from the start, so there is no drift; a cycle that ends after the next
deadline is an overrun, and the deadlines it missed are skipped, never caught
up in a burst (as cyclictest counts them).
"""

from __future__ import annotations

import time
from dataclasses import dataclass


class MonotonicClock:
    """Real time on CLOCK_MONOTONIC, in integer nanoseconds."""

    stepped = False

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int, spin_margin_ns: int) -> int:
        """Sleep until ``deadline_ns - spin_margin_ns``, then spin to the deadline; return wake time."""
        remaining_ns = deadline_ns - spin_margin_ns - time.monotonic_ns()
        if remaining_ns > 0:
            time.sleep(remaining_ns / 1e9)
        now = time.monotonic_ns()
        while now < deadline_ns:
            now = time.monotonic_ns()
        return now

    def stall(self, duration_ns: int) -> None:
        """Busy-wait ``duration_ns`` (fault injection: a stalled control PC)."""
        end = time.monotonic_ns() + duration_ns
        while time.monotonic_ns() < end:
            pass


class SteppedClock:
    """Simulated time: sleeping jumps to the deadline, computing takes no time."""

    stepped = True

    def __init__(self, start_ns: int = 0):
        self._now_ns = start_ns

    def now_ns(self) -> int:
        return self._now_ns

    def sleep_until(self, deadline_ns: int, spin_margin_ns: int) -> int:
        self._now_ns = max(self._now_ns, deadline_ns)
        return self._now_ns

    def stall(self, duration_ns: int) -> None:
        self._now_ns += duration_ns


@dataclass
class Wake:
    """One scheduled wake-up: its deadline and when the loop actually woke."""
    deadline_ns: int
    wake_ns: int


class FixedRateScheduler:
    """Absolute deadlines ``start + n * period`` with overrun skipping."""

    def __init__(self, clock, period_ns: int, spin_margin_ns: int, start_ns: int):
        self.clock = clock
        self.period_ns = period_ns
        self.spin_margin_ns = spin_margin_ns
        self.next_deadline_ns = start_ns
        self.overruns = 0              # cycles that ended after the next deadline
        self.skipped_deadlines = 0     # deadlines never served because of overruns
        self.overruns_in_a_row = 0

    def wait(self) -> Wake:
        """Block until the next deadline and return it with the wake time."""
        deadline = self.next_deadline_ns
        wake = self.clock.sleep_until(deadline, self.spin_margin_ns)
        self.next_deadline_ns = deadline + self.period_ns
        return Wake(deadline, wake)

    def end_cycle(self) -> bool:
        """Account for the cycle just finished; return True if it overran."""
        now = self.clock.now_ns()
        if now <= self.next_deadline_ns:
            self.overruns_in_a_row = 0
            return False
        late_ns = now - self.next_deadline_ns
        missed = -(-late_ns // self.period_ns)        # ceil: deadlines already passed
        self.next_deadline_ns += missed * self.period_ns
        self.overruns += 1
        self.overruns_in_a_row += 1
        self.skipped_deadlines += missed
        return True
