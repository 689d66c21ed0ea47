"""DeadlineClock against a fake time source (deterministic, no real sleeping)."""

from __future__ import annotations

import gc
import os
import time

import numpy as np
import pytest

from hil.clock import DcPhaseServo, DeadlineClock
from hilbase.rt import RtSetting, format_settings, prepare_realtime, restore

P = 1_000_000  # 1 ms


class FakeTime:
    """Fake monotonic clock: sleep_s advances it; each now_ns() read advances it by `step`
    (models the time a spin iteration takes)."""

    def __init__(self, t0: int = 5_000_000_123, step: int = 0) -> None:
        self.t = t0
        self.step = step
        self.now_calls = 0
        self.sleeps: list[float] = []

    def now_ns(self) -> int:
        self.now_calls += 1
        v = self.t
        self.t += self.step
        return v

    def sleep_s(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += max(1, round(s * 1e9))

    def work(self, ns: int) -> None:
        self.t += ns


def make(step: int = 0, spin_ns: int = 0) -> tuple[FakeTime, DeadlineClock]:
    ft = FakeTime(step=step)
    return ft, DeadlineClock(P, now_ns=ft.now_ns, sleep_s=ft.sleep_s, spin_ns=spin_ns)


def test_no_drift_over_a_million_ticks() -> None:
    ft, clk = make(step=30_000, spin_ns=100_000)  # 30 µs per clock read: a few spins
    t0 = ft.t
    clk.start()
    rng = np.random.default_rng(0)
    works = rng.integers(0, 800_000, size=1000).tolist()  # random work < period
    n = 1_000_000
    for k in range(n):
        info = clk.wait()
        if info.deadline_ns != t0 + (k + 1) * P:  # exact grid, checked every tick
            pytest.fail(f"tick {k}: deadline {info.deadline_ns} != {t0 + (k + 1) * P}")
        if not 0 <= info.lateness_ns <= 30_000 or info.skipped:
            pytest.fail(f"tick {k}: lateness {info.lateness_ns} skipped {info.skipped}")
        ft.work(works[k % 1000])
    assert clk.ticks == n
    assert clk.skipped_total == 0
    assert clk.next_deadline_ns == t0 + (n + 1) * P


def test_overrun_runs_the_last_tick_passed_at_once_and_skips_the_rest() -> None:
    ft, clk = make()
    t0 = ft.t
    clk.start()
    info = clk.wait()
    assert (info.deadline_ns, info.skipped) == (t0 + P, 0)
    # Work takes 2.5 periods: the first wait after it comes at +3.5P, with +2P and +3P passed: +2P
    # skipped, +3P run at once (0.5P late); then +4P is passed too, and so on.
    deadlines, skips, lateness = [], [], []
    for _ in range(5):
        ft.work(int(2.5 * P))
        info = clk.wait()
        deadlines.append(info.deadline_ns - t0)
        skips.append(info.skipped)
        lateness.append(info.lateness_ns)
        assert info.woke_ns >= info.deadline_ns and info.lateness_ns < P
    assert deadlines == [3 * P, 6 * P, 8 * P, 11 * P, 13 * P]  # same grid
    assert skips == [1, 2, 1, 2, 1]
    assert lateness == [P // 2, 0, P // 2, 0, P // 2]
    assert clk.skipped_total == 7
    assert len(ft.sleeps) == 1  # none of them slept: each ran at once
    # Back to short work: exactly one wake per period, nothing caught up.
    last = info.deadline_ns
    woke = []
    for _ in range(10):
        ft.work(P // 10)
        info = clk.wait()
        assert info.skipped == 0
        assert info.deadline_ns == last + P
        last = info.deadline_ns
        woke.append(info.woke_ns)
    assert np.all(np.diff(woke) == P)
    assert clk.skipped_total == 7
    assert clk.ticks == 16


def test_exact_multiple_overrun_lands_on_tick() -> None:
    ft, clk = make()
    t0 = ft.t
    clk.start()
    clk.wait()  # woke at t0 + P
    ft.work(3 * P)  # now == t0 + 4P exactly: +2P, +3P missed
    info = clk.wait()
    assert info.skipped == 2
    assert info.deadline_ns == t0 + 4 * P
    assert info.lateness_ns == 0
    assert len(ft.sleeps) == 1  # the second wait did not sleep


def test_slightly_late_call_runs_late_and_skips_none() -> None:
    """A cycle that ended just after the next deadline: the next one runs at once, 1 ns late (its
    frame still reaches the SYNC0 event its tick was for), nothing skipped."""
    ft, clk = make()
    t0 = ft.t
    clk.start()
    clk.wait()
    ft.work(P + 1)  # 1 ns past the next deadline
    info = clk.wait()
    assert (info.skipped, info.deadline_ns, info.lateness_ns) == (0, t0 + 2 * P, 1)
    assert clk.wait().deadline_ns == t0 + 3 * P  # then the grid as before


def test_spin_behaviour() -> None:
    ft, clk = make(step=1_000, spin_ns=100_000)  # 1 µs per clock read
    t0 = ft.t
    clk.start()
    before = ft.now_calls
    info = clk.wait()
    # one sleep of (remaining - spin), then ~spin/step reads of the clock
    assert len(ft.sleeps) == 1
    assert abs(ft.sleeps[0] - (P - 100_000 - 1_000) * 1e-9) < 2e-9
    spins = ft.now_calls - before
    assert 95 <= spins <= 105
    assert info.deadline_ns == t0 + P and 0 <= info.lateness_ns < 1_000
    # Called inside the spin window: no sleep at all, pure spin.
    ft.work(P - 50_000 - (ft.t - info.deadline_ns))  # 50 µs before the next deadline
    n_sleeps = len(ft.sleeps)
    info = clk.wait()
    assert len(ft.sleeps) == n_sleeps
    assert info.deadline_ns == t0 + 2 * P


def test_spin_zero_only_sleeps() -> None:
    ft, clk = make(step=0, spin_ns=0)
    t0 = ft.t
    clk.start()
    before = ft.now_calls
    info = clk.wait()
    assert ft.now_calls - before == 2  # one read before, one after the sleep
    assert ft.sleeps == [pytest.approx(P * 1e-9)]
    assert info.deadline_ns == t0 + P and info.lateness_ns == 0


def test_early_wake_sleeps_again() -> None:
    ft = FakeTime()

    def short_sleep(s: float) -> None:  # a sleep that returns at half the time asked
        ft.t += max(1, round(s * 1e9 / 2))

    clk = DeadlineClock(P, now_ns=ft.now_ns, sleep_s=short_sleep, spin_ns=0)
    clk.start()
    info = clk.wait()
    assert info.lateness_ns >= 0


def test_wake_info_is_reused_and_auto_start() -> None:
    ft, clk = make()
    a = clk.wait()  # auto-start
    b = clk.wait()
    assert a is b
    assert clk.ticks == 2


def test_adjust_moves_the_grid() -> None:
    ft, clk = make()
    first = clk.start()
    clk.adjust(-300)
    assert clk.wait().deadline_ns == first - 300
    assert clk.wait().deadline_ns == first - 300 + P  # the grid moved, not one deadline


def test_continue_grid_keeps_the_phase_and_counts_no_skip() -> None:
    """A hand-over (the enable's grid to the loop, on a DC bus): the next cycle runs at once for
    the last tick of the same grid passed, at the phase adjust() gave it; the ticks passed are not
    skipped."""
    ft, clk = make()
    first = clk.start()
    clk.adjust(-300)
    clk.wait()
    ft.work(3 * P + 1000)  # the hand-over took three periods and a µs
    clk.continue_grid()
    info = clk.wait()
    assert info.deadline_ns == first - 300 + 3 * P  # on the grid, the last tick passed
    assert info.lateness_ns == 1000 and info.skipped == 0 and clk.skipped_total == 0
    assert clk.wait().deadline_ns == first - 300 + 4 * P
    ft2, fresh = make()
    fresh.start()
    fresh.wait()
    ft2.work(3 * P + 1000)
    assert fresh.wait().skipped == 2  # without it: an overrun, counted


def _dc_run(drift_ppm: float, cycles: int, follow: bool, jitter_ns: int = 0, seed: int = 1) -> np.ndarray:
    """The pipelined loop against a synthetic reference clock: wake at the deadline, take the DC
    time the previous frame brought back, correct the clock, work, send. DC time = an arbitrary
    epoch + host time scaled by (1 + drift) + a frame latency with jitter. Returns each frame's
    phase error (ns)."""
    rng = np.random.default_rng(seed)
    ft, clk = make()
    servo = DcPhaseServo(P, sync0_start_ns=123_456_789, lead_ns=400_000)
    dc0 = 987_654_321_000

    def dc_time(host_ns: int) -> int:
        return dc0 + round(host_ns * (1 + drift_ppm * 1e-6)) + 30_000 + int(rng.integers(0, jitter_ns + 1))

    errors, previous = [], None
    clk.start()
    for _ in range(cycles):
        clk.wait()
        if previous is not None:
            correction = servo.update(previous)
            errors.append(servo.phase_error_ns)
            if follow:
                clk.adjust(correction)
        ft.work(60_000 + int(rng.integers(0, jitter_ns + 1)))  # read + compute
        previous = dc_time(ft.now_ns())  # the frame goes out
    return np.array(errors)


@pytest.mark.parametrize("drift_ppm", [-80.0, 0.0, 25.0, 100.0])
def test_dc_servo_follows_a_drifting_reference_clock(drift_ppm: float) -> None:
    errors = _dc_run(drift_ppm, 3000, follow=True)
    assert abs(errors[0]) > 10_000  # it started off the target
    assert np.abs(errors[-1000:]).max() <= 1_000  # and holds it within 1 µs
    assert not np.any(np.abs(errors[200:]) > 20_000)  # locked within 200 cycles, never lost


def test_dc_servo_with_jitter_holds_the_mean_phase() -> None:
    errors = _dc_run(50.0, 4000, follow=True, jitter_ns=50_000)
    tail = errors[-2000:]
    assert abs(float(np.mean(tail))) < 5_000
    assert np.abs(tail).max() < 100_000


def test_without_the_servo_the_phase_walks_away() -> None:
    errors = _dc_run(100.0, 3000, follow=False)
    # 100 ppm of a 1 ms cycle: 100 ns a cycle, 0.3 ms over the run
    assert np.ptp(errors) > 250_000


def test_dc_phase_error_wraps_and_steps_later() -> None:
    servo = DcPhaseServo(P, sync0_start_ns=1_000, lead_ns=200_000)
    assert servo.phase_error(1_000 - 200_000) == 0
    assert servo.phase_error(1_000 - 200_000 + 10) == 10
    assert servo.phase_error(1_000 - 200_000 - 10) == -10
    assert servo.phase_error(1_000 - 200_000 + 7 * P + 600_000) == -400_000
    assert servo.update(1_000 - 200_000 + 600_000) == 400_000  # the step is always later
    with pytest.raises(ValueError, match="lead_ns = 1000000"):
        DcPhaseServo(P, 0, P)


def test_real_clock_smoke() -> None:
    clk = DeadlineClock(2_000_000, spin_ns=200_000)
    first = clk.start()
    for _ in range(20):
        info = clk.wait()
        assert (info.deadline_ns - first) % 2_000_000 == 0  # on the grid, even if skipped
        assert info.woke_ns >= info.deadline_ns
    assert clk.ticks == 20
    assert time.monotonic_ns() >= first + 19 * 2_000_000


# --- hilbase.rt (kept here: the RT set-up belongs with the loop clock) -------------------------


def test_nothing_requested_only_gc() -> None:
    try:
        s = prepare_realtime()
        assert [x.name for x in s] == [
            "gc",
            "sched_fifo",
            "affinity",
            "mlockall",
            "cpu_dma_latency",
            "timer_slack",
        ]
        assert s[0].applied and not gc.isenabled()
        assert all(not x.applied and x.detail == "not requested" for x in s[1:])
        txt = format_settings(s)
        assert "gc" in txt and "not requested" in txt and len(txt.splitlines()) == 6
    finally:
        restore()
    assert gc.isenabled()


def test_affinity_to_current_cpu_set() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    try:
        s = {x.name: x for x in prepare_realtime(cpus=cpus)}
        assert s["affinity"].applied, s["affinity"].detail
        assert sorted(os.sched_getaffinity(0)) == cpus
    finally:
        restore()


def test_unavailable_cpu_reported_not_raised() -> None:
    try:
        s = {x.name: x for x in prepare_realtime(cpus=[4096])}
        assert not s["affinity"].applied and "EINVAL" in s["affinity"].detail
    finally:
        restore()


def test_format_settings() -> None:
    txt = format_settings([RtSetting("sched_fifo", False, "EPERM"), RtSetting("gc", True, "disabled")])
    assert txt.splitlines()[0].split() == ["sched_fifo", "off", "EPERM"]
    assert txt.splitlines()[1].split()[:2] == ["gc", "ON"]


class _DcLink:
    """What CyclePacing reads of an EtherCAT link with SYNC0 (transport/ethercat_link.py)."""

    dc_sync0 = (7_000_000, P)  # SYNC0 start (ns of DC system time), cycle
    dc_lead_ns = 500_000
    dc_time_ns = 7_000_000 + 50 * P - 500_000 + 200_000  # frames 200 µs later than the target


def test_the_real_time_enable_is_paced_one_exchange_a_period_on_the_sync0_phase():
    """hil.runner.CyclePacing: the start-up enable's wait() holds one exchange a period (back to
    back, a DC drive's enable ran out of cycles before its first SYNC0 event) and steps the grid
    onto SYNC0's phase from the first frame's DC time, as the loop's servo does."""
    from hil.runner import CyclePacing

    pacing = CyclePacing(_DcLink(), 0.001, spin_us=50)
    start = time.monotonic()
    pacing()  # no frame yet: the grid as it starts
    first = pacing.clock.next_deadline_ns
    pacing()  # the frame 200 µs late: the first step moves the grid 800 µs later (never earlier)
    assert (pacing.clock.next_deadline_ns - first) % P == P - 200_000  # ticks a stall skips aside
    for _ in range(8):
        pacing()
    assert time.monotonic() - start >= 9 * 0.001  # ten waits: nine periods at least
    assert CyclePacing(object(), 0.001, 50).servo is None  # no SYNC0: paced on the period only
