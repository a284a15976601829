"""The loop's clock: absolute deadlines, overruns counted once, re-phasing without a burst."""

from __future__ import annotations

import time

import pytest

from pneuservo.daemon.timer import RealTime, Simulated, Timer

MS = 1_000_000  # ns


def test_simulated_1000_cycles_land_exactly_on_the_grid():
    clock = Simulated(start=123)
    timer = Timer(0.001, clock)
    t_start = time.perf_counter()
    deadlines = []
    for _ in range(1000):
        timer.wait()
        deadlines.append(timer.deadline)
        assert timer.latency == 0 and not timer.overrun
    assert time.perf_counter() - t_start < 1.0  # no waiting on the wall clock
    assert deadlines == [123 + k * MS for k in range(1, 1001)]
    assert timer.elapsed() == pytest.approx(1.0, abs=1e-12)
    assert timer.overruns == 0 and timer.missed == 0 and timer.cycles == 1000


def test_work_within_the_period_does_not_drift():
    clock = Simulated()
    timer = Timer(0.001, clock)
    for k in range(1, 501):
        timer.wait()
        clock.advance(900_000)  # 0.9 ms of work: late wake never accumulates
        assert timer.deadline == k * MS
    assert timer.overruns == 0


def test_work_past_the_next_deadline_is_one_overrun_and_rephases():
    clock = Simulated()
    timer = Timer(0.001, clock)
    timer.wait()
    assert timer.deadline == 1 * MS
    clock.advance(3_500_000)  # the cycle ran 3.5 ms: slots at 2, 3 and 4 ms are gone
    timer.wait()
    assert timer.overrun and timer.overruns == 1
    assert timer.deadline == 5 * MS  # the first grid point after now (4.5 ms)
    assert timer.missed == 3 and timer.cycle == 5
    for k in range(6, 10):  # back on the grid, one slot per period: no catch-up burst
        timer.wait()
        assert timer.deadline == k * MS and not timer.overrun
    assert timer.overruns == 1


def test_work_exactly_to_the_next_deadline_is_not_an_overrun():
    clock = Simulated()
    timer = Timer(0.001, clock)
    timer.wait()
    clock.advance(MS)
    timer.wait()
    assert not timer.overrun and timer.deadline == 2 * MS


class LateWake(Simulated):
    """A sleep that returns ``late`` ns after the deadline once (an OS that did not run us)."""

    def __init__(self, late_at: int, late: int) -> None:
        super().__init__()
        self.late_at, self.late = late_at, late

    def sleep_until(self, deadline: int) -> int:
        super().sleep_until(deadline)
        if deadline == self.late_at:
            self.t += self.late
        return self.t


def test_a_wake_more_than_a_period_late_counts_once():
    timer = Timer(0.001, LateWake(late_at=3 * MS, late=2_400_000))
    for _ in range(3):
        timer.wait()
    assert timer.overrun and timer.overruns == 1
    assert timer.latency == 2_400_000
    assert timer.deadline == 5 * MS and timer.missed == 2  # the cycle belongs to the slot it woke in
    timer.wait()  # the work after the late wake took no time: the next slot is on time
    assert timer.deadline == 6 * MS and not timer.overrun and timer.overruns == 1


def test_real_policy_a_slow_cycle_is_an_overrun_and_no_burst():
    period = 2 * MS
    timer = Timer(period * 1e-9, RealTime(spin=2e-4))
    wakes, deadlines = [], []
    for k in range(30):
        timer.wait()
        wakes.append(timer.wake)
        deadlines.append(timer.deadline)
        if k == 10:
            time.sleep(0.0075)  # 3.75 periods of work
    assert timer.overruns >= 1
    assert timer.missed >= 3
    assert wakes[11] - wakes[10] >= 7_500_000  # the next cycle waited for the work, then a grid point
    assert deadlines[11] - deadlines[10] >= 4 * period  # the slots the work covered were skipped
    # re-phased onto the grid, never early, and no burst: one slot per cycle at most
    assert all((d - timer.t0) % period == 0 for d in deadlines)
    assert all(w >= d for w, d in zip(wakes, deadlines))
    assert all(b - a >= period for a, b in zip(deadlines, deadlines[1:]))


def test_real_policy_spin_reaches_the_deadline():
    timer = Timer(0.001, RealTime(spin=5e-4))
    for _ in range(50):
        timer.wait()
        assert timer.wake >= timer.deadline  # never early
    assert timer.deadline - timer.t0 == timer.cycle * MS


def test_real_policy_idle_work_runs_in_the_spin_s_first_half_only():
    """The rig's prefetch hook: called again while at least half the spin is left, not after;
    the wake still comes at the deadline, not before it."""
    spin = 4e-4
    calls: list[int] = []
    policy = RealTime(spin=spin, idle=lambda: calls.append(time.monotonic_ns()))
    timer = Timer(0.002, policy)
    seen = 0
    # A loaded machine's sleep can come back inside the spin's second half for 30 cycles in a
    # row (seen: 0 of 30): go on, up to 2 s, until 10 cycles had the time.
    for _ in range(1000):
        if seen >= 10:
            break
        calls.clear()
        timer.wait()
        assert timer.wake >= timer.deadline
        # each call but the last was followed by a clock read that was still before the stop
        assert all(c < timer.deadline - policy.idle_stop_ns for c in calls[:-1]), (timer.deadline, calls)
        seen += bool(calls)
    assert policy.idle_stop_ns == round(spin * 1e9) // 2  # the default share, half the spin
    assert seen >= 10  # a cycle whose sleep came back late has no time for it (host stalls)


def test_bad_arguments():
    with pytest.raises(ValueError):
        Timer(0.0, Simulated())
    with pytest.raises(ValueError):
        RealTime(spin=-1.0)


def test_sleep_latency_is_taken_before_the_spin_and_absent_without_a_sleep():
    spin = 5e-4
    timer = Timer(0.002, RealTime(spin=spin))
    slept = []
    for _ in range(20):
        timer.wait()
        slept.append(timer.sleep_latency)
        # the sleep asked to end spin before the deadline: its own latency counts from there,
        # and the spin then took the loop to the deadline, never short of it
        assert timer.wake >= timer.deadline
    assert sum(s >= 0 for s in slept) >= 10, slept  # a host stall may leave a cycle no time to sleep
    # the work runs into the spin window: no time is left to sleep (unless a host stall made
    # it an overrun, which re-phases to a later slot and sleeps: tried again then)
    timer = Timer(0.02, RealTime(spin=0.01))
    tried = []
    while len(tried) < 5 and not any(not overrun for overrun, _ in tried):
        timer.wait()
        time.sleep(0.012)
        timer.wait()
        tried.append((timer.overrun, timer.sleep_latency))
    assert all(sleep == -1 for overrun, sleep in tried if not overrun), tried
    assert not all(overrun for overrun, _ in tried), tried
