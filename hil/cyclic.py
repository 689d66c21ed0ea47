"""The cyclic executive: one reference sample per cycle — measure, compute, send, log.

A loop over a :class:`Session` (scaling, link, rx, tx, scenario); it does not know which link it
drives. Two clocks (``session.clock`` or the ``clock`` argument; default ``[cycle].clock``):

* ``lockstep`` — the loop runs as fast as the link answers: each exchange advances the plant one
  period (deterministic; CI and ``hil compare``). Timing fields profile the loop; lateness, overrun
  and skipped are 0. /dev/cpu_dma_latency is held at 0 when permitted
  (``[cycle].lockstep_dma_latency``).
* ``realtime`` — the loop runs on a :class:`hil.clock.DeadlineClock`: deadline k+1 = deadline k +
  period, a sleep until ``spin_us`` before the deadline, then a spin. After an overrun the cycle
  runs at once for the last tick passed (late by less than a period: on a DC bus its frame still
  reaches the SYNC0 event ahead) and the ticks before it are skipped and counted, never caught up
  in a burst; the reference advances with the deadline grid (a skipped
  tick skips its reference sample: the plant runs on in real time), so ``cycle`` in the log is the
  grid tick index. A machine that does not hold the cycle (more than
  ``[cycle].max_skipped_fraction`` of a ``skip_window_s`` window skipped) ends the run
  (``DeadlineLost``) before the controller, sampling at a fraction of the rate its gains are made
  for, destabilises the arm: with Table 1's gains a drive overspeeded 1-2 s into every such run.

Start-up order, so that nothing slow happens once process data flows (a drive's watchdog is
100 ms, an EtherCAT SM watchdog as short): the process is prepared first (real time:
:class:`hilbase.rt.RealtimeProcess` — gc, SCHED_FIFO, affinity, mlockall, DMA latency, the
emulator tuned — and a dry run of the law), then ``bring_up()`` opens the link and enables the
drives, then the loop runs at once.

One cycle, the same order in both clocks (so lockstep results do not depend on the clock code):

    wake (realtime: at the deadline)                       lateness_ns = wake − deadline
    read:    inputs of the last exchange → SI, reference   read_ns
    compute: law.step, quantise to per mille (0x6072)      compute_ns
    write:   link.exchange(outputs)                        write_ns   (the round trip: it sends the
             outputs and brings back the inputs the next cycle reads)
    log:     field copies into the record                  cycle_ns = end of log copies − wake
    overrun = lateness_ns + cycle_ns > period (the work ended after the next deadline)

Pipelined real time (``[cycle].pipelined``, default true): as a TwinCAT task or a SOEM loop that
sends at the start of the cycle, a cycle reads the inputs that answer the PREVIOUS cycle's outputs
(they arrived while the loop slept), computes, and only sends; the round trip is no longer part of
the cycle's work. The price is one more cycle between a torque and its measured effect
(``CycleOptions.observer_delay_cycles``).

Lost frames: a cycle whose answer does not come (``FrameMissed``) holds the last inputs and logs
``frames_missed`` (consecutive count); after ``[cycle].max_missed_frames`` in a row the bus is
declared lost. Faults: a drive leaving Operation enabled (statusword, 0x603F), a lost bus, a lost
deadline, or an interrupt end the loop through :func:`react` — every drive quick-stopped (or disabled, per
``[faults].reaction``), the reaction cycles logged like the others — and the cause is re-raised.
"""

from __future__ import annotations

import contextlib
import copy
import os
import time
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from controller.cia402_master import DISABLE_VOLTAGE, QUICK_STOP, check_enabled
from controller.trajectory import ShiftedReference, run_steps
from hil.clock import DcPhaseServo, DeadlineClock
from hil.config import CLOCKS, CycleOptions, Scenario
from hil.console import as_console
from hil.cyclelog import CycleLogWriter
from hilbase.errors import ConfigError, HilError
from hilbase.rt import RealtimeProcess, format_settings, hold_dma_latency
from transport import cia402
from transport.errors import DriveFault, FrameMissed, LinkError, LinkLost
from transport.scaling import DriveScaling, TorqueQuantiser

STATUS_INTERVAL_S = 0.5
WARN_INTERVAL_S = 1.0
REACTION_MAX_CYCLES = 1000  # a quick-stop ramp of up to 1 s at 1 kHz
STOPPED_RAD_S = 0.01  # a joint slower than this has stopped


class Session(Protocol):
    """What :func:`track` needs: a link, the drives' scaling, one RxPDO and one TxPDO image."""

    scenario: Scenario
    link: object  # transport.link.Link
    scaling: DriveScaling
    rx: np.ndarray
    tx: np.ndarray


class FaultRecovery(Protocol):
    """The bounded automatic fault reset mid-run ([faults].resettable_codes, max_fault_resets),
    what the runner gives :func:`track`: the policy, the enable sequence, the reference to resume on."""

    def refusal(self, tx: np.ndarray) -> str | None:
        """None if the drives' faults in ``tx`` may be reset now; else what to add to the error."""

    def rerun(self, q_rad: np.ndarray) -> Generator[None, None, Any]:
        """The reference to resume on from the measured pose (at rest), its sample 0 the first
        cycle after the re-enable (controller.trajectory.rerun_reference), computed in steps (the
        generator's return value; :func:`recover` runs a cycle after each)."""

    def enable(self, tx: np.ndarray, wait, on_cycle) -> np.ndarray:
        """Fault reset and enable sequence, ``wait()`` pacing and ``on_cycle(tx, missed)`` seeing
        each cycle; returns the last inputs. Raises DriveFault as the start-up enable does."""


class BusLost(LinkLost):
    """Too many consecutive cycles without an answer: the bus (or the emulator) is gone."""


class FollowingError(HilError):
    """A joint left its reference by more than ``[faults].max_following_error_deg`` (the master's
    plausibility check: in cyclic synchronous torque mode the drive cannot know the reference)."""


class DeadlineLost(HilError):
    """Real time: the machine does not hold the cycle (too many ticks of a window skipped). The
    controller would run at a fraction of its rate, with gains made for the full one."""


@dataclass
class LoopStats:
    """What one run of :func:`track` counted (totals; per-cycle values are in the log)."""

    clock: str
    cycles: int = 0  # cycles run (records pushed), reaction cycles included
    ticks: int = 0  # grid ticks covered (cycles + skipped)
    overruns: int = 0
    skipped: int = 0
    frames_missed: int = 0  # cycles whose answer did not come (inputs held)
    max_lateness_ns: int = 0
    max_cycle_ns: int = 0
    warnings: int = 0  # overrun warnings shown
    warnings_suppressed: int = 0  # overruns not warned about (rate limit)
    wall_s: float = 0.0
    settings: list = field(default_factory=list)  # hilbase.rt.RtSetting, realtime only
    stopped_by: str = ""  # why the loop ended early (the fault), "" when it ran to the end
    dc_phase: dict | None = None  # EtherCAT SYNC0, real time: dc_phase_summary() of the frames
    fault_resets: int = 0  # mid-run recoveries: reaction, fault reset, re-enable, resumed
    resumed_at: list = field(default_factory=list)  # grid tick of each resume (the rerun's tick 0)

    @property
    def overrun_fraction(self) -> float:
        return self.overruns / self.cycles if self.cycles else 0.0


def dc_phase_summary(phase_error_ns: np.ndarray, lead_ns: int, cycle_ns: int) -> dict:
    """The frames' phase against the SYNC0 grid (hil/clock.py DcPhaseServo.phase_error_ns), the
    first one, before the lock, left out: |error| p50/p99/max and the mean error, µs."""
    from hil.stats import percentiles

    errors = np.asarray(phase_error_ns[1:], dtype=np.float64) / 1e3
    stats: dict = (
        percentiles(np.abs(errors), (50, 99)) if errors.size else dict.fromkeys(("p50", "p99", "max"))
    )
    return {
        "send_offset_us": lead_ns / 1e3,
        "sync0_cycle_us": cycle_ns / 1e3,
        "frames": int(errors.size),
        "lock_step_us": float(phase_error_ns[0]) / 1e3 if len(phase_error_ns) else None,
        "abs_p50_us": stats["p50"],
        "abs_p99_us": stats["p99"],
        "abs_max_us": stats["max"],
        "mean_us": float(errors.mean()) if errors.size else None,
    }


def format_dc_phase(dc: dict) -> str:
    if not dc["frames"]:
        return "DC phase: no frame came back after the lock"
    return (
        f"DC phase (frame at the reference clock − (SYNC0 − {dc['send_offset_us']:g} µs)), "
        f"{dc['frames']} frames: |error| p50 {dc['abs_p50_us']:.1f} µs, p99 {dc['abs_p99_us']:.1f} µs, "
        f"max {dc['abs_max_us']:.1f} µs, mean {dc['mean_us']:+.1f} µs"
    )


class CycleMonitor:
    """Real-time bookkeeping of the loop: overruns, maxima, rate-limited warnings (one a second,
    the rest counted) and a live status line every half second."""

    def __init__(self, stats: LoopStats, console, period_s: float, steps: int) -> None:
        self.stats, self.console = stats, console
        self.period_ns = int(round(period_s * 1e9))
        self.period_s, self.steps = period_s, steps
        self.win_late = self.win_cyc = 0
        self.next_status = self.next_warn = 0
        self.suppressed = 0

    def cycle(self, k: int, n: int, late: int, cyc: int, parts: tuple[int, int, int], now_ns: int) -> bool:
        """Account one cycle; returns whether it overran."""
        stats = self.stats
        if late > self.win_late:
            self.win_late = late
        if cyc > self.win_cyc:
            self.win_cyc = cyc
        over = late + cyc > self.period_ns
        if over:
            stats.overruns += 1
            if now_ns >= self.next_warn:
                extra = f" (+{self.suppressed} not shown)" if self.suppressed else ""
                read, compute, write = (p / 1e3 for p in parts)
                self.console.warn(
                    f"overrun at cycle {k}: {cyc / 1e3:.0f} µs of work after a {late / 1e3:.0f} µs late "
                    f"wake (read {read:.0f}, compute {compute:.0f}, write {write:.0f} µs); "
                    f"{stats.overruns} overruns, {stats.skipped} ticks skipped so far{extra}"
                )
                stats.warnings += 1
                stats.warnings_suppressed += self.suppressed
                self.suppressed = 0
                self.next_warn = now_ns + int(WARN_INTERVAL_S * 1e9)
            else:
                self.suppressed += 1
        if now_ns >= self.next_status:
            self._flush()
            self.console.status(
                f"{(k + 1) * self.period_s:6.1f}/{self.steps * self.period_s:.1f} s  late max "
                f"{self.last_late / 1e3:5.0f} µs  cycle max {self.last_cyc / 1e3:5.0f} µs  overruns "
                f"{stats.overruns} ({100.0 * stats.overruns / max(n, 1):.3f} %)  skipped {stats.skipped}"
            )
            self.next_status = now_ns + int(STATUS_INTERVAL_S * 1e9)
        return over

    def _flush(self) -> None:
        stats = self.stats
        stats.max_lateness_ns = max(stats.max_lateness_ns, self.win_late)
        stats.max_cycle_ns = max(stats.max_cycle_ns, self.win_cyc)
        self.last_late, self.last_cyc = self.win_late, self.win_cyc
        self.win_late = self.win_cyc = 0

    def finish(self) -> None:
        self._flush()
        self.stats.warnings_suppressed += self.suppressed
        self.suppressed = 0


def sync0_servo(link, period_s: float) -> DcPhaseServo | None:
    """The servo that keeps a real-time master's frames on the bus's SYNC0 grid (None: no SYNC0)."""
    sync0 = getattr(link, "dc_sync0", None)
    if sync0 is None:
        return None
    start_ns, cycle_ns = sync0
    if cycle_ns != int(round(period_s * 1e9)):
        raise ConfigError(
            f"SYNC0 cycle {cycle_ns} ns (bus.sync0_cycle_ns) differs from the loop's period "
            f"{period_s * 1e9:.0f} ns: the loop cannot follow SYNC0"
        )
    return DcPhaseServo(cycle_ns, start_ns, link.dc_lead_ns)


def session_clock(session, clock: str | None = None) -> str:
    """The clock a session runs on: the argument, else ``session.clock``, else the scenario's."""
    mode = clock or getattr(session, "clock", None) or session.scenario.cycle.clock
    if mode not in CLOCKS:
        raise ConfigError(f"clock = {mode!r}; expected one of {CLOCKS}")
    return mode


def _warm_up(law, reference) -> None:
    """Three dry steps on a copy of the law: first calls initialise libraries lazily (LAPACK's
    thread pool: 8 ms on the first call after mlockall)."""
    try:
        shadow = copy.deepcopy(law)
    except Exception:  # noqa: BLE001 - a law that cannot be copied just gets no warm-up
        return
    q_d, qd_d, qdd_d = reference.sample(0)
    shadow.reset(q_d, qd_d)
    for _ in range(3):
        shadow.set_applied_torque(shadow.step(q_d, qd_d, q_d, qd_d, qdd_d))


@contextlib.contextmanager
def process_setup(session, law, reference, opts: CycleOptions, mode: str):
    """The process prepared for the loop, undone after: real time → RealtimeProcess + warm-up;
    lockstep → the DMA-latency request alone. Yields the RealtimeProcess (None in lockstep)."""
    if mode != "realtime":
        dma_fd = hold_dma_latency() if opts.lockstep_dma_latency else None
        try:
            yield None
        finally:
            if dma_fd is not None:
                os.close(dma_fd)
        return
    process = getattr(getattr(session, "emulator", None), "process", None)
    with RealtimeProcess(
        priority=opts.rt_priority,
        cpus=opts.cpus,
        lock_memory=opts.lock_memory,
        dma_latency=opts.dma_latency,
        timer_slack_ns=opts.timer_slack_ns,
        peer_pid=process.pid if process is not None else None,
        peer_priority=opts.emulator_priority,
    ) as rt:
        _warm_up(law, reference)
        yield rt


def track(
    session,
    law,
    reference,
    writer: CycleLogWriter,
    progress=None,
    *,
    clock: str | None = None,
    cycles: int | None = None,
    options: CycleOptions | None = None,
    bring_up=None,
    reaction: str = "quick_stop",
    recovery: FaultRecovery | None = None,
) -> LoopStats:
    """The cyclic loop: measure, compute, send, log — one reference sample per cycle.

    ``cycles``: grid ticks to run (default: the reference's length; beyond its end the reference
    holds its last sample). ``options``: default the scenario's ``[cycle]``. ``bring_up``: called
    once the process is prepared, right before the first cycle (open the link, enable the drives).
    A drive leaving Operation enabled (DriveFault), a lost bus (BusLost) or an interrupt ends the
    loop after :func:`react` has stopped every drive (``reaction``: quick_stop | disable); the cause
    is re-raised, ``stats.stopped_by`` names it. With ``recovery``, a drive fault it allows is
    reacted to the same way, then reset, every drive enabled again and the loop resumed on the
    reference ``recovery.rerun`` gives (:func:`recover`); ``stats.fault_resets`` counts them.
    """
    mode = session_clock(session, clock)
    opts = options if options is not None else session.scenario.cycle
    console = as_console(progress)
    steps = int(cycles) if cycles is not None else len(reference.t_s)
    stats = LoopStats(clock=mode)
    started = time.monotonic_ns()
    with process_setup(session, law, reference, opts, mode) as rt:
        if bring_up is not None:
            bring_up()
        if rt is not None:
            rt.promote_io_threads()
            stats.settings = rt.settings
            console.note(
                "real-time set-up:\n"
                + format_settings(rt.settings)
                + f"\n  spin tail        {opts.spin_us:g} µs before each deadline"
            )
        loop = _Loop(session, law, reference, writer, opts, mode, stats, console, progress, steps)
        started = time.monotonic_ns()
        try:
            while True:
                try:
                    loop.run()
                    break
                except DriveFault as fault:
                    if recovery is None:
                        raise
                    refusal = recovery.refusal(session.tx)
                    if refusal is not None:
                        if refusal:
                            fault.args = (f"{fault}; {refusal}",)
                        raise
                    recover(loop, recovery, reaction)
            shut_down = getattr(session, "shut_down", None)
            if mode == "realtime" and shut_down is not None:
                # the frames go on at once, on the loop's grid (DriveSession.shut_down): on a DC bus
                # the 2.7 ms (measured) that finish() and the summary took were two SYNC0 events missed
                loop.take_answer()
                shut_down()
        except (DriveFault, LinkError, DeadlineLost, FollowingError, KeyboardInterrupt) as stop:
            stats.stopped_by = _describe(stop)
            if not isinstance(stop, LinkLost) or isinstance(stop, BusLost):
                react(loop, reaction)  # a peer known dead gets no frames: its watchdog stops it
            _explain(stop, session.link)  # first: the sync error counters' reads take the emergencies
            leave_sync0_supervision = getattr(session, "leave_sync0_supervision", None)
            if mode == "realtime" and leave_sync0_supervision is not None and not isinstance(stop, LinkLost):
                leave_sync0_supervision()  # the drives are stopped: no sync error on top (DC)
            raise
        finally:
            stats.wall_s = (time.monotonic_ns() - started) / 1e9
            loop.finish()
    if mode == "realtime":
        console.note(
            f"real time: {stats.cycles} cycles in {stats.wall_s:.1f} s, overruns {stats.overruns} "
            f"({100.0 * stats.overrun_fraction:.3f} %), skipped ticks {stats.skipped}, frames missed "
            f"{stats.frames_missed}, max lateness {stats.max_lateness_ns / 1e3:.0f} µs, max cycle "
            f"{stats.max_cycle_ns / 1e3:.0f} µs"
        )
        if stats.dc_phase is not None:
            console.note(format_dc_phase(stats.dc_phase))
    if progress is not None:
        progress(1.0)
    return stats


def _describe(stop: BaseException) -> str:
    return "interrupted" if isinstance(stop, KeyboardInterrupt) else f"{type(stop).__name__}: {stop}"


class _Loop:
    """The state of one run of the loop, shared by the cycles and the fault reaction."""

    def __init__(self, session, law, reference, writer, opts, mode, stats, console, progress, steps):
        self.session, self.law, self.reference, self.writer = session, law, reference, writer
        self.opts, self.mode, self.stats, self.console = opts, mode, stats, console
        self.progress, self.steps = progress, steps
        self.realtime = mode == "realtime"
        self.period_s = float(opts.period_s)
        self.k = 0  # grid tick = reference index
        self.pending = False  # a send() whose answer is still to be received (pipelined)
        self.missed = 0  # consecutive cycles without an answer
        self.clock = None
        if self.realtime:
            self.clock = DeadlineClock(int(round(self.period_s * 1e9)), spin_ns=int(opts.spin_us * 1000))
        # EtherCAT with SYNC0, real time: the grid follows the reference clock (DcPhaseServo), each
        # frame's phase error kept for the run's summary
        self.dc = sync0_servo(session.link, self.period_s) if self.realtime else None
        pacing = getattr(session, "pacing", None)
        # A DC bus: the enable's grid and servo go on, already on SYNC0's phase. A grid of its own
        # started the loop at any phase and its servo's first step moved it up to a cycle later:
        # with the hand-over's gap, two SYNC0 events without outputs, a sync error (SAFE-OP) in
        # 4 of 9 real-time starts of configs/ethercat_dc.toml on the 2-core VM.
        self.grid_handed_over = self.dc is not None and pacing is not None and pacing.servo is not None
        if self.grid_handed_over:
            self.clock, self.dc = pacing.clock, pacing.servo
            self.clock.spin_ns = int(opts.spin_us * 1000)
        if self.dc is not None:
            self.dc_phase_ns = np.zeros(steps, dtype=np.int64)
            self.dc_frames = 0
        faults = session.scenario.faults
        self.following_limit_deg = faults.max_following_error_deg
        self.following_limit_rad = float(np.deg2rad(faults.max_following_error_deg))
        # the skipped-tick supervisor: a tumbling window of grid ticks and what it skipped
        self.window_ticks = max(1, int(round(opts.skip_window_s / self.period_s)))
        self.window_start = 0
        self.window_skipped = 0
        self.skip_limit = (
            int(opts.max_skipped_fraction * self.window_ticks) if opts.max_skipped_fraction < 1.0 else None
        )

    def _following_error(self, k: int, error_rad: np.ndarray) -> None:
        """Raise FollowingError if a joint's |error| is over the limit (the loop asks only when the
        error vector's norm is)."""
        j = int(np.argmax(error_rad))
        if error_rad[j] <= self.following_limit_rad:
            return
        names = self.session.scenario.joint_names
        raise FollowingError(
            f"cycle {k}: joint {j} ({names[j]}) is {np.rad2deg(error_rad[j]):.2f}° from its reference "
            f"(limit [faults].max_following_error_deg = {self.following_limit_deg:g}°): following error"
        )

    def _skipped(self, skipped: int) -> None:
        """Ticks the loop woke too late for; too many in one window ends the run (DeadlineLost)."""
        if self.k - skipped - self.window_start >= self.window_ticks:
            self.window_start, self.window_skipped = self.k - skipped, 0
        self.window_skipped += skipped
        if self.skip_limit is not None and self.window_skipped > self.skip_limit:
            ticks = self.k - self.window_start
            raise DeadlineLost(
                f"cycle {self.k}: {self.window_skipped} of the last {ticks} ticks skipped "
                f"(limit [cycle].max_skipped_fraction = {self.opts.max_skipped_fraction:g} of "
                f"skip_window_s = {self.opts.skip_window_s:g} s): this machine does not hold the "
                f"{self.period_s * 1e3:g} ms cycle, and the controller's gains are made for it "
                "(hil bench measures the machine)"
            )

    def _miss(self, error: FrameMissed) -> None:
        """A cycle without an answer: the last inputs are held; too many in a row is a lost bus."""
        self.missed += 1
        self.stats.frames_missed += 1
        if self.missed > self.opts.max_missed_frames:
            raise _bus_lost(self, "", error) from None

    def run(self) -> None:
        session, law, stats = self.session, self.law, self.stats
        link, rx, scaling = session.link, session.rx, session.scaling
        pipelined = self.opts.runs_pipelined(self.mode) and link.pipelined
        realtime, steps, period_s = self.realtime, self.steps, self.period_s
        counts_per_rad = np.array(scaling.counts_per_rad, dtype=np.float64)
        quantise = TorqueQuantiser(scaling)
        divide, now, sample = np.divide, time.monotonic_ns, self.reference.sample
        record = _Record(self.writer, link)
        monitor = CycleMonitor(stats, self.console, period_s, steps)
        self.monitor = monitor
        report_every = max(1, steps // 50)
        progress = self.progress
        status_ok = b""  # statuswords last checked to be Operation enabled
        tx = session.tx
        # following error: |e|² > limit² first (a dot, 2.6 µs here), the per-joint max only then
        # (7 µs); no joint can exceed the limit unless the whole error vector does
        following_limit_sq, error_rad = self.following_limit_rad**2, np.zeros(len(counts_per_rad))
        subtract = np.subtract
        law.reset(divide(tx["position"], counts_per_rad), divide(tx["velocity"], counts_per_rad))
        if realtime and self.grid_handed_over:  # the first cycle after the enable's
            self.grid_handed_over = False
            self.clock.continue_grid()
        elif realtime and not self.clock.started:  # resumed after a fault reset: the same grid
            self.clock.start()
        while self.k < steps:
            # wait
            if realtime:
                info = self.clock.wait()
                t0, late, skipped = info.woke_ns, info.lateness_ns, info.skipped
                if skipped:
                    stats.skipped += skipped
                    self.k += skipped
                    self._skipped(skipped)  # the reaction's records start after the gap
                    if self.k >= steps:
                        break
            else:
                t0, late, skipped = now(), 0, 0
            k = self.k
            # read (a missed answer holds the last inputs)
            if self.pending:
                self.pending = False
                try:
                    tx = link.receive()
                    self.missed = 0
                    if self.dc is not None:
                        self._follow_dc(link)
                except FrameMissed as miss:
                    self._miss(miss)
            q = divide(tx["position"], counts_per_rad)
            qd = divide(tx["velocity"], counts_per_rad)
            q_d, qd_d, qdd_d = sample(k)
            t1 = now()
            # compute
            tau = law.step(q, qd, q_d, qd_d, qdd_d)
            permille = quantise(tau)
            law.set_applied_torque(quantise.applied_nm)  # the torque the drive is sent
            rx["target_torque"] = permille
            t2 = now()
            # write (and, not pipelined, bring back the next inputs)
            if pipelined:
                link.send(rx)
                self.pending = True
                tx_new = tx  # the inputs this cycle used
            else:
                try:
                    tx_new = link.exchange(rx)
                    self.missed = 0
                    if self.dc is not None:
                        self._follow_dc(link)
                except FrameMissed as miss:
                    tx_new = tx
                    self._miss(miss)
            t3 = now()
            # log
            record.fill(k * period_s, k, q, qd, q_d, qd_d, qdd_d, tau, law.d_hat, rx, permille, tx_new)
            record.timing(t1 - t0, t2 - t1, t3 - t2, late, skipped, self.missed)
            t4 = now()
            cyc = t4 - t0
            over = realtime and monitor.cycle(k, stats.cycles + 1, late, cyc, (t1 - t0, t2 - t1, t3 - t2), t4)
            record.finish(cyc, over)
            stats.cycles += 1
            self.k += 1
            tx = tx_new
            session.tx = tx
            # check: a drive that left Operation enabled ends the run (after its record is logged)
            sw = tx["statusword"]
            swb = sw.tobytes()
            if swb != status_ok:
                check_enabled(sw, tx["error_code"])
                status_ok = swb
            subtract(q_d, q, out=error_rad)
            if error_rad.dot(error_rad) > following_limit_sq:
                self._following_error(k, np.abs(error_rad))
            if progress is not None and self.k % report_every == 0:
                progress(min(self.k / steps, 1.0))

    def _follow_dc(self, link) -> None:
        """The frame that came back says where the loop is against SYNC0: correct the grid."""
        dc = self.dc
        assert dc is not None and self.clock is not None
        self.clock.adjust(dc.update(link.dc_time_ns))
        if self.dc_frames < len(self.dc_phase_ns):
            self.dc_phase_ns[self.dc_frames] = dc.phase_error_ns
            self.dc_frames += 1

    def take_answer(self) -> None:
        """Take a pending answer (so the session's inputs are the last ones)."""
        if self.pending:
            self.pending = False
            try:
                self.session.tx = self.session.link.receive()
            except LinkError:
                pass  # already leaving; the session's exit handles the link

    def finish(self) -> None:
        """take_answer(), and close the counters."""
        self.take_answer()
        self.stats.ticks = self.k
        if self.dc is not None:
            self.stats.dc_phase = dc_phase_summary(
                self.dc_phase_ns[: self.dc_frames], self.dc.lead_ns, self.dc.cycle_ns
            )
        monitor = getattr(self, "monitor", None)
        if monitor is not None:
            monitor.finish()


class _Record:
    """Cached views of the log record's fields (no dict lookups in the loop), and the link's AL
    state arrays they copy (a link without them: 0, not known)."""

    def __init__(self, writer: CycleLogWriter, link) -> None:
        f = writer.fields
        self.push = writer.push
        self.al, self.al_code = f["al_state"], f["al_status_code"]
        n = len(self.al)
        self.link_al = getattr(link, "al_state", np.zeros(n, dtype=np.uint8))
        self.link_al_code = getattr(link, "al_status_code", np.zeros(n, dtype=np.uint16))
        (
            self.t,
            self.cycle,
            self.q,
            self.qd,
            self.qr,
            self.qdr,
            self.qddr,
            self.tau,
            self.dhat,
            self.cw,
            self.tt,
            self.sw,
            self.pos,
            self.vel,
            self.tq,
            self.err,
        ) = (
            f[k]
            for k in (
                "t_s",
                "cycle",
                "q",
                "qd",
                "q_d",
                "qd_d",
                "qdd_d",
                "tau_cmd",
                "d_hat",
                "controlword",
                "target_torque",
                "statusword",
                "position_counts",
                "velocity_counts",
                "torque_actual",
                "error_code",
            )
        )
        self.read, self.comp, self.write, self.late, self.skip, self.missed = (
            f[k] for k in ("read_ns", "compute_ns", "write_ns", "lateness_ns", "skipped", "frames_missed")
        )
        self.cyc, self.over = f["cycle_ns"], f["overrun"]

    def fill(self, t_s, k, q, qd, q_d, qd_d, qdd_d, tau, d_hat, rx, permille, tx) -> None:
        self.t[...] = t_s
        self.cycle[...] = k
        self.q[...] = q
        self.qd[...] = qd
        self.qr[...] = q_d
        self.qdr[...] = qd_d
        self.qddr[...] = qdd_d
        self.tau[...] = tau
        self.dhat[...] = d_hat
        self.cw[...] = rx["controlword"]
        self.tt[...] = permille
        self.sw[...] = tx["statusword"]
        self.pos[...] = tx["position"]
        self.vel[...] = tx["velocity"]
        self.tq[...] = tx["torque_actual"]
        self.err[...] = tx["error_code"]
        self.al[...] = self.link_al  # as the last receive left them (answered or missed)
        self.al_code[...] = self.link_al_code

    def timing(self, read_ns, compute_ns, write_ns, late_ns, skipped, missed) -> None:
        self.read[...] = read_ns
        self.comp[...] = compute_ns
        self.write[...] = write_ns
        self.late[...] = late_ns
        self.skip[...] = skipped
        self.missed[...] = missed

    def finish(self, cycle_ns, overrun) -> None:
        self.cyc[...] = cycle_ns
        self.over[...] = overrun
        self.push()


def _stopped(statusword: int, velocity_rad_s: float) -> bool:
    """The quick stop has done its work: torque off, or a quick-stop ramp that has ended."""
    try:
        state = cia402.state_from_statusword(statusword)
    except ValueError:
        return False
    if state == cia402.State.OPERATION_ENABLED:
        return False
    return state != cia402.State.QUICK_STOP_ACTIVE or abs(velocity_rad_s) < STOPPED_RAD_S


def _disabled(statusword: int, velocity_rad_s: float) -> bool:
    """Torque off and brake on: Switch on disabled (or Fault, whose reaction brakes)."""
    try:
        state = cia402.state_from_statusword(statusword)
    except ValueError:
        return False
    return state in (cia402.State.SWITCH_ON_DISABLED, cia402.State.FAULT)


def stop_drives(link, rx, tx, scaling, reaction="quick_stop", max_missed=3, wait=None, on_cycle=None):
    """Bring every drive to a safe state over the link: quick stop until each has stopped (or left
    Operation enabled on its own), then disable voltage until each is Switch on disabled (brake on)
    or in Fault; ``reaction = "disable"`` disables at once. ``wait()`` paces the cycles (real time),
    ``on_cycle(tx, missed)`` sees each. Misses are held as in the loop; a bus that stays silent, or
    a lost link, ends it early (the drives' own watchdog takes over). Returns the last inputs."""
    counts_per_rad = np.array(scaling.counts_per_rad, dtype=np.float64)
    rx["target_torque"] = 0
    phases = [(DISABLE_VOLTAGE, 50, _disabled)]
    if reaction == "quick_stop":
        phases.insert(0, (QUICK_STOP, REACTION_MAX_CYCLES, _stopped))
    missed = 0
    for controlword, limit, done in phases:
        rx["controlword"] = controlword
        for _ in range(limit):
            qd = tx["velocity"] / counts_per_rad
            if all(done(int(s), float(v)) for s, v in zip(tx["statusword"], qd)):
                break
            if wait is not None:
                wait()
            try:
                tx = link.exchange(rx)
                missed = 0
            except FrameMissed:
                missed += 1
            except LinkError:
                return tx
            if on_cycle is not None:
                on_cycle(tx, missed)
            if missed > max_missed:
                return tx
    return tx


def _explain(stop: BaseException, link) -> None:
    """After the reaction (these reads cost frames), what the bus adds to the cause: which slave
    left OP and why (a lost EtherCAT bus), the drives' CoE emergencies (a drive fault)."""
    describe_states = getattr(link, "describe_states", None)
    read_emergencies = getattr(link, "read_emergencies", None)
    if isinstance(stop, BusLost) and describe_states is not None:
        stop.args = (f"{stop}; now {describe_states()}",)
    elif isinstance(stop, DriveFault) and read_emergencies is not None:
        emergencies = read_emergencies()
        if emergencies:
            stop.args = (f"{stop}; emergencies: {'; '.join(emergencies)}",)


def react(loop: _Loop, reaction: str = "quick_stop") -> None:
    """The fault reaction of a running loop: :func:`stop_drives`, each cycle logged like the others
    (reference held where the loop stopped, torque 0)."""
    session = loop.session
    if not session.link.is_open:
        return
    loop.take_answer()  # the counters after the frames (finish()'s DC phase summary: 0.2 ms for 8 701 frames)
    log_cycle = _held_cycle_logger(loop)
    wait = loop.clock.wait if loop.clock is not None else None
    session.tx = stop_drives(
        session.link,
        session.rx,
        session.tx,
        session.scaling,
        reaction,
        loop.opts.max_missed_frames,
        wait,
        log_cycle,
    )


def _held_cycle_logger(loop: _Loop):
    """``on_cycle(tx, missed)`` for the cycles the master runs outside the law (reaction, fault
    reset, re-enable): each logged like the others, on the next grid tick, the reference held
    where the loop stopped, the torque the drives were sent; on a DC bus the grid follows SYNC0."""
    session = loop.session
    record = _Record(loop.writer, session.link)
    counts_per_rad = np.array(session.scaling.counts_per_rad, dtype=np.float64)
    nm_per_permille = np.array(session.scaling.nm_per_permille, dtype=np.float64)
    zero = np.zeros(len(session.rx))
    q_hold = loop.reference.sample(max(0, min(loop.k, loop.steps - 1)))[0]

    def log_cycle(tx, missed):
        t0 = time.monotonic_ns()
        session.tx = tx  # current even if what runs these cycles raises (the reaction then sees it)
        late = skipped = 0
        if loop.clock is not None:  # real time: this cycle's wake, its ticks skipped on the grid
            late, skipped = loop.clock.last_wake.lateness_ns, loop.clock.last_wake.skipped
            loop.k += skipped
            loop.stats.skipped += skipped
        q, qd = tx["position"] / counts_per_rad, tx["velocity"] / counts_per_rad
        rx = session.rx
        tau = rx["target_torque"] * nm_per_permille
        record.fill(
            loop.k * loop.period_s, loop.k, q, qd, q_hold, zero, zero, tau, zero, rx, rx["target_torque"], tx
        )
        record.timing(0, 0, 0, late, skipped, missed)
        record.finish(time.monotonic_ns() - t0, False)
        loop.stats.cycles += 1
        loop.stats.frames_missed += missed > 0
        loop.missed = missed
        loop.k += 1
        if missed == 0 and loop.dc is not None:
            # a DC bus: the grid goes on following SYNC0, as in the loop (reaction to resume took
            # 0.94 s on configs/ethercat_dc.toml: at 100 ppm of drift, 94 µs of phase)
            loop._follow_dc(session.link)

    return log_cycle


def recover(loop: _Loop, recovery: FaultRecovery, reaction: str = "quick_stop") -> None:
    """A drive fault the policy allows to reset, mid-run: the reaction to every drive (quick stop,
    then disable: every brake holds), the resume reference computed from the measured pose while
    the brakes hold (:func:`_held_while`), the fault reset and the enable sequence of every drive,
    then the loop goes on with that reference from the next grid tick. Every cycle is logged. A
    fault that recurs beyond the bound raises DriveFault from the enable."""
    session = loop.session
    react(loop, reaction)
    if not session.link.is_open:
        raise LinkLost("the link closed during the fault reaction")
    if loop.missed > loop.opts.max_missed_frames:  # the reaction ended on a silent bus
        raise _bus_lost(loop, " in the fault reaction")
    counts_per_rad = np.array(session.scaling.counts_per_rad, dtype=np.float64)
    rerun = _held_while(loop, recovery.rerun(session.tx["position"] / counts_per_rad))
    wait = loop.clock.wait if loop.clock is not None else None
    session.tx = recovery.enable(session.tx, wait, _held_cycle_logger(loop))
    loop.stats.fault_resets += 1
    loop.stats.resumed_at.append(loop.k)
    loop.reference = ShiftedReference(rerun, loop.k)
    loop.steps = loop.k + rerun.n_samples
    loop.missed = 0
    loop.console.note(
        f"fault reset {loop.stats.fault_resets}: every drive enabled again; resumed at cycle {loop.k} "
        f"on a re-approach to the curve's start and the curve again ({rerun.n_samples} cycles)"
    )


def _held_while(loop: _Loop, steps: Generator[None, None, Any]) -> Any:
    """Run a computation made of steps (controller.trajectory.run_steps) between cycles that hold
    the drives as the reaction left them (its last controlword, torque 0), one cycle after each
    step, on the loop's grid and logged; its return value. Real time only: the resume reference
    takes ~6 ms, and a drive synchronised on SYNC0 faults after two events without a frame (a sync
    error: AL SAFE-OP, no reset in the process data). In lockstep the plant waits for the frames;
    no cycle runs and the log is as without this."""
    if loop.clock is None:
        return run_steps(steps)
    session = loop.session
    log_cycle = _held_cycle_logger(loop)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value
        loop.clock.wait()
        try:
            session.tx = session.link.exchange(session.rx)
            missed = 0
        except FrameMissed as miss:
            missed = loop.missed + 1
            if missed > loop.opts.max_missed_frames:
                raise _bus_lost(loop, " while holding", miss, missed) from None
        log_cycle(session.tx, missed)


def _bus_lost(loop: _Loop, where: str, last: FrameMissed | None = None, missed: int | None = None) -> BusLost:
    """The lost bus: too many consecutive cycles without an answer (``where`` they were)."""
    missed = loop.missed if missed is None else missed
    return BusLost(
        f"cycle {loop.k}: {missed} consecutive cycles without an answer{where} "
        f"(limit [cycle].max_missed_frames = {loop.opts.max_missed_frames})"
        + ("" if last is None else f"; last: {last}")
        + _longest_gap(loop, missed)
    )


# The cycles before a silence in which the stall that caused it lies: a DC drive leaves OP after
# two SYNC0 events without outputs within a few cycles (the SSC's counter: +3 a miss, -1 a good
# cycle, the error at 4, so a miss is forgotten after 3 good cycles), then the frames come back
# short (the EtherCAT bench looks back as far).
CYCLES_BEFORE_SILENCE = 8


def _longest_gap(loop: _Loop, missed: int) -> str:
    """Real time: the longest time between the wakes of two cycles logged among the silence and
    the few before it (a cycle's wake is its tick on the grid plus its lateness; a stall anywhere,
    asleep or in the exchange, lies between two wakes): about a period when the master was on time."""
    if loop.clock is None:
        return ""
    records = loop.writer.last(missed + CYCLES_BEFORE_SILENCE)
    if records.size < 2:
        return ""
    wake_ns = records["cycle"] * round(loop.period_s * 1e9) + records["lateness_ns"]
    i = int(np.argmax(np.diff(wake_ns)))
    cycles = records["cycle"]
    return (
        f"; the longest time between two wakes of the {records.size} cycles logged before: "
        f"{(wake_ns[i + 1] - wake_ns[i]) / 1e3:.0f} µs (cycle {cycles[i]} to {cycles[i + 1]})"
    )
