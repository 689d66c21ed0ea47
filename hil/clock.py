"""Absolute-deadline cycle clock for the 1 ms control loop.

Semantics (as rt-tests cyclictest.c timerthread, ros2_control's controller_manager and Vulp's
SynchronousClock do it):

* Deadlines lie on a fixed grid ``t0 + k*period`` with ``t0 = now`` at :meth:`DeadlineClock.start`.
  The next deadline is always *previous deadline + period*, never *now + period*, so wake-up
  lateness never accumulates into drift.
* ``wait()`` sleeps until ``spin_ns`` before the deadline, then busy-spins on ``now_ns()`` up to
  the deadline (hybrid wait: a sleep alone wakes tens of µs late — cyclictest's p50 is 23 µs on
  the 2-core VM of the README's "The 1 ms cycle" — and the spin tail brings the loop's p50 lateness
  to 0.1 µs there; spin costs ``spin_ns/period`` of a core, keep it short).
* Overrun: if, when ``wait()`` is called, ``now`` is already past the pending deadline, the cycle
  runs at once for the last grid tick passed (late by less than a period); the ticks before it are
  skipped and counted (``skipped``/``skipped_total``). One cycle for all the ticks passed, never a
  burst. Not cyclictest's rule (it waits for the next tick): on an EtherCAT bus with distributed
  clocks the frame sent at once still reaches the SYNC0 event ahead, which a frame sent a period
  later misses; a drive faults on the second such miss (0x10F1:02, the SSC's counter: +3 a miss,
  limit 4), so waiting turned one stall of over a period into a sync error.
* ``lateness_ns = woke_ns - deadline_ns`` (cyclictest definition of latency).
* ``adjust(ns)`` moves the grid (the pending deadline and every later one) by ``ns``: the input
  through which :class:`DcPhaseServo` makes the loop follow an EtherCAT reference clock.

No allocation per call beyond ints/one float for the sleep argument: ``wait()`` returns the same
:class:`WakeInfo` object each time (overwritten in place; copy fields out if you need them later).
"""

from __future__ import annotations

import time
from collections.abc import Callable


class WakeInfo:
    """Result of one :meth:`DeadlineClock.wait`; one instance reused for every call."""

    __slots__ = ("deadline_ns", "woke_ns", "lateness_ns", "skipped")

    def __init__(self) -> None:
        self.deadline_ns: int = 0
        self.woke_ns: int = 0
        self.lateness_ns: int = 0
        self.skipped: int = 0  # ticks skipped before this deadline (0 when on time)

    def __repr__(self) -> str:
        return (
            f"WakeInfo(deadline_ns={self.deadline_ns}, woke_ns={self.woke_ns}, "
            f"lateness_ns={self.lateness_ns}, skipped={self.skipped})"
        )


class DeadlineClock:
    """Periodic clock on an absolute deadline grid; after an overrun, the last tick passed runs late.

    ``now_ns`` and ``sleep_s`` are injectable so tests can drive a fake time source.
    """

    __slots__ = (
        "period_ns",
        "spin_ns",
        "_now",
        "_sleep",
        "_next",
        "_info",
        "ticks",
        "skipped_total",
        "started",
    )

    def __init__(
        self,
        period_ns: int,
        now_ns: Callable[[], int] = time.monotonic_ns,
        sleep_s: Callable[[float], object] = time.sleep,
        spin_ns: int = 100_000,
    ) -> None:
        if period_ns <= 0:
            raise ValueError("period_ns must be > 0")
        if spin_ns < 0:
            raise ValueError("spin_ns must be >= 0")
        self.period_ns = int(period_ns)
        self.spin_ns = int(spin_ns)
        self._now = now_ns
        self._sleep = sleep_s
        self._next = 0  # pending deadline (ns, same clock as now_ns)
        self._info = WakeInfo()
        self.ticks = 0  # deadlines waited for (i.e. wait() calls)
        self.skipped_total = 0  # grid ticks skipped because of overruns
        self.started = False

    def start(self) -> int:
        """Arm the clock: first deadline = now + period. Returns that deadline."""
        self._next = self._now() + self.period_ns
        self.ticks = 0
        self.skipped_total = 0
        self.started = True
        return self._next

    def continue_grid(self) -> None:
        """Go on with the grid as it is (its phase, e.g. locked onto SYNC0 by :meth:`adjust`): the
        next :meth:`wait` is for the pending deadline or, if that is past, runs at once for the last
        tick passed, as after an overrun; but the ticks passed since the last wait are a hand-over to
        another user of the clock, not an overrun, and are not counted as skipped."""
        now = self._now()
        if self._next < now:
            self._next += (now - self._next) // self.period_ns * self.period_ns
        self.ticks = 0
        self.skipped_total = 0
        self.started = True

    @property
    def last_wake(self) -> WakeInfo:
        """What the last :meth:`wait` returned (the same object, overwritten by the next)."""
        return self._info

    @property
    def next_deadline_ns(self) -> int:
        """Deadline the next :meth:`wait` will target if no overrun happens."""
        return self._next

    def adjust(self, correction_ns: int) -> None:
        """Move the grid by ``correction_ns`` from the pending deadline on (a correction of the
        loop's phase, e.g. :meth:`DcPhaseServo.update`'s)."""
        self._next += int(correction_ns)

    def remaining_ns(self) -> int:
        """Time left until the pending deadline (negative = already late)."""
        return self._next - self._now()

    def wait(self) -> WakeInfo:
        """Block until the next deadline on the grid; see module docstring for overrun rules."""
        if not self.started:
            self.start()
        now_ns = self._now
        period = self.period_ns
        spin = self.spin_ns
        deadline = self._next
        now = now_ns()
        skipped = 0
        if now > deadline:
            # Overrun: run now for the last tick passed; the ones before it are skipped.
            skipped = (now - deadline) // period
            deadline += skipped * period
            self.skipped_total += skipped
        # Sleep to (deadline - spin), then spin. Loop because a sleep may return early
        # (with spin_ns == 0 we simply sleep again instead of spinning).
        while True:
            rem = deadline - now
            if rem <= 0:
                break
            if rem > spin:
                self._sleep((rem - spin) * 1e-9)
            now = now_ns()
        info = self._info
        info.deadline_ns = deadline
        info.woke_ns = now
        info.lateness_ns = now - deadline
        info.skipped = skipped
        self._next = deadline + period
        self.ticks += 1
        return info


class DcPhaseServo:
    """Keeps the master's frames at a fixed phase of the EtherCAT SYNC0 grid, as SOEM's
    ``ec_sync()`` does in test/linux/red_test/red_test.c and simple_test (SOEM 1.4).

    SYNC0 fires at DC system times ``sync0_start_ns + k * cycle_ns`` (SOEM ethercatdc.c
    ``ecx_dcsync0``: a whole multiple of the cycle plus the shift). The target: each frame passes the
    reference clock ``lead_ns`` before a SYNC0 event. Input of :meth:`update`: the DC system time the
    last frame brought back (SOEM ``ec_DCtime``, pysoem ``master.dc_time``: the reference clock's
    0x0910 read by the frame's FRMW); output: the correction for :meth:`DeadlineClock.adjust`.

    ``phase_error_ns`` = (frame's DC time) − (SYNC0 − lead), wrapped into [−cycle/2, cycle/2). The
    first measurement steps the grid onto the target at once (always later, by less than a cycle,
    so no tick is skipped for it); after that a PI: correction = −(kp·e + ki·Σe), each error
    clamped to ±``clamp_ns`` (one frame held up by a stall does not throw the grid). SOEM's
    ``ec_sync`` is the same loop with kp = 0.01 and a sign integrator (±1/20 ns a cycle); the
    integral is what follows the drift between the host's clock and the reference clock.
    """

    __slots__ = (
        "cycle_ns",
        "sync0_start_ns",
        "lead_ns",
        "kp",
        "ki",
        "clamp_ns",
        "integral_ns",
        "locked",
        "phase_error_ns",
    )

    def __init__(
        self,
        cycle_ns: int,
        sync0_start_ns: int,
        lead_ns: int,
        kp: float = 0.1,
        ki: float = 0.005,
        clamp_ns: int | None = None,
    ) -> None:
        if cycle_ns <= 0:
            raise ValueError(f"cycle_ns = {cycle_ns}: must be > 0")
        if not 0 <= lead_ns < cycle_ns:
            raise ValueError(f"lead_ns = {lead_ns}: must be in [0, cycle_ns = {cycle_ns})")
        self.cycle_ns = int(cycle_ns)
        self.sync0_start_ns = int(sync0_start_ns)
        self.lead_ns = int(lead_ns)
        self.kp, self.ki = float(kp), float(ki)
        self.clamp_ns = int(clamp_ns) if clamp_ns is not None else self.cycle_ns // 10
        self.integral_ns = 0.0
        self.locked = False
        self.phase_error_ns = 0

    def phase_error(self, dc_time_ns: int) -> int:
        """Where a frame seen at DC time ``dc_time_ns`` is against its target, ns (+ = late)."""
        cycle = self.cycle_ns
        error = (int(dc_time_ns) - self.sync0_start_ns + self.lead_ns) % cycle
        return error - cycle if error >= cycle // 2 else error

    def update(self, dc_time_ns: int) -> int:
        """One frame's DC time in, the correction of the next deadline (ns) out."""
        error = self.phase_error(dc_time_ns)
        self.phase_error_ns = error
        if not self.locked:
            self.locked = True
            return -error % self.cycle_ns  # step onto the target; later, never earlier
        clamp = self.clamp_ns
        error = -clamp if error < -clamp else clamp if error > clamp else error
        self.integral_ns += self.ki * error
        return -round(self.kp * error + self.integral_ns)
