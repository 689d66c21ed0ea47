"""The real-time loop (hil/cyclic.py): overrun and skip semantics against a scripted slow law, the
rate-limited warnings and the RT set-up report; a short real-time `hil run --clock realtime`
against the emulator process whose log has every timing field filled and consistent.

No speed is asserted (the machine is shared): only that the fields are there and agree."""

from __future__ import annotations

import gc
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.config import CycleOptions, load_scenario
from hil.console import StatusLine
from hil.cyclelog import CycleLogWriter, read_cycle_log
from hil.cyclic import LoopStats, track
from transport import pdo
from transport.errors import DriveFault
from transport.scaling import DriveScaling

REPO = Path(__file__).resolve().parent.parent
N = 6
PERIOD_NS = 1_000_000


class FakeLink:
    """Answers at once with drives in Operation enabled; optionally faults drive 2 at a call."""

    pipelined = False
    is_open = True

    def __init__(self, fault_at: int | None = None) -> None:
        self.n_drives = N
        self.calls = 0
        self.fault_at = fault_at
        self.tx = pdo.tx_image(N)
        self.tx["statusword"] = 0x0237

    def exchange(self, rx):
        self.calls += 1
        tx = self.tx.copy()
        if self.fault_at is not None and self.calls >= self.fault_at:
            tx["statusword"][2] = 0x0218
            tx["error_code"][2] = 0x8130
        return tx


class SlowLaw:
    """Zero torque; busy for `slow_s` on the listed step numbers (counted from reset)."""

    def __init__(self, slow_steps=(), slow_s: float = 0.0025) -> None:
        self.slow_steps, self.slow_s = set(slow_steps), slow_s
        self.k = 0
        self.d_hat = np.zeros(N)

    def reset(self, q, qd) -> None:
        self.k = 0

    def step(self, q, qd, q_d, qd_d, qdd_d):
        if self.k in self.slow_steps:
            end = time.perf_counter() + self.slow_s
            while time.perf_counter() < end:
                pass
        self.k += 1
        return np.zeros(N)

    def set_applied_torque(self, tau_applied) -> None:
        pass


class FakeReference:
    def __init__(self, steps: int) -> None:
        self.t_s = np.arange(steps) * 1e-3
        self.q = np.zeros((steps, N))

    def sample(self, k: int):
        k = min(k, len(self.t_s) - 1)
        return self.q[k], self.q[k], self.q[k]


class Console:
    """A progress object with the status/note/warn protocol; records what the loop says."""

    def __init__(self) -> None:
        self.notes, self.warns, self.statuses, self.fractions = [], [], [], []

    def __call__(self, fraction):
        self.fractions.append(fraction)

    def status(self, text):
        self.statuses.append(text)

    def note(self, text):
        self.notes.append(text)

    def warn(self, text):
        self.warns.append(text)


class FakeSession:
    def __init__(self, link, clock: str = "realtime") -> None:
        self.scenario = load_scenario()
        self.clock = clock
        self.link = link
        self.scaling = DriveScaling.from_lists([1000.0] * N, [100.0] * N, [65536.0] * N, [3000.0] * N)
        self.rx = pdo.rx_image(N)
        self.tx = link.exchange(self.rx)


def light_options() -> CycleOptions:
    """No mlockall (0.25 s, and it would lock the whole pytest process); SCHED_FIFO if root; the
    skipped-tick supervisor off (these overrun on purpose; a busy machine adds more)."""
    return CycleOptions(
        clock="realtime",
        rt_priority=80 if os.geteuid() == 0 else None,
        lock_memory=False,
        max_skipped_fraction=1.0,
    )


def test_overruns_skip_ticks_and_warnings_are_rate_limited(tmp_path):
    steps = 1500
    slow = (200, 300, 1000)  # 2.5 ms of work: each overruns and skips 2-3 ticks
    session, law, console = FakeSession(FakeLink()), SlowLaw(slow), Console()
    policy = os.sched_getscheduler(0)
    with CycleLogWriter(tmp_path / "rt.cyclelog", N, {"period_s": 0.001}) as writer:
        stats = track(session, law, FakeReference(steps), writer, console, options=light_options())
    log = read_cycle_log(tmp_path / "rt.cyclelog")
    assert isinstance(stats, LoopStats) and stats.clock == "realtime"
    # the RT set-up was reported, each setting applied or not with a reason, and undone after
    text = console.notes[0]
    for name in (
        "gc",
        "sched_fifo",
        "affinity",
        "mlockall",
        "cpu_dma_latency",
        "io_threads",
        "emulator",
        "spin tail",
    ):
        assert name in text, name
    assert {s.name for s in stats.settings} >= {"gc", "sched_fifo", "cpu_dma_latency", "emulator"}
    assert all(s.detail for s in stats.settings)
    assert gc.isenabled() and os.sched_getscheduler(0) == policy
    # counters agree with the log
    assert stats.cycles == len(log) and stats.cycles + stats.skipped == stats.ticks >= steps
    assert stats.overruns == int(log["overrun"].sum())
    assert stats.skipped >= int(log["skipped"].sum())  # ticks skipped past the end have no record
    # overrun ⇔ the work ended after the next deadline; a skipped tick advances the reference index
    over = log["lateness_ns"] + log["cycle_ns"] > PERIOD_NS
    assert np.array_equal(log["overrun"].astype(bool), over)
    assert np.array_equal(np.diff(log["cycle"]), 1 + log["skipped"][1:])
    assert log["skipped"][0] == 0
    for r in slow:  # record index = law step index
        assert log["overrun"][r] and log["compute_ns"][r] >= 2_500_000
        # the next cycle runs at once for the last tick passed (late), the ones before it skipped
        assert log["skipped"][r + 1] >= 1, log["skipped"][r - 1 : r + 3]
        assert 0 < log["lateness_ns"][r + 1] < PERIOD_NS, log["lateness_ns"][r - 1 : r + 3]
    # no catch-up burst: one record for all the ticks passed, on the grid
    assert np.all(log["cycle"][1:] > log["cycle"][:-1])
    # warnings: at most one a second (300 follows 200 within 0.1 s: suppressed), the rest counted
    assert 1 <= len(console.warns) <= int(stats.wall_s) + 2, console.warns
    assert all(w.startswith("overrun at cycle ") for w in console.warns)
    assert len(console.warns) + stats.warnings_suppressed == stats.overruns >= len(slow)
    assert len(console.warns) < stats.overruns
    assert console.statuses and "overruns" in console.statuses[-1]
    assert console.fractions[-1] == 1.0 and "real time:" in console.notes[-1]


def test_lockstep_logs_no_lateness_no_overruns(tmp_path):
    session, law = FakeSession(FakeLink(), clock="lockstep"), SlowLaw((10,), slow_s=0.002)
    with CycleLogWriter(tmp_path / "ls.cyclelog", N, {}) as writer:
        stats = track(session, law, FakeReference(100), writer)
    log = read_cycle_log(tmp_path / "ls.cyclelog")
    assert stats.clock == "lockstep" and stats.cycles == 100 and stats.settings == []
    assert np.array_equal(log["cycle"], np.arange(100))
    assert not log["lateness_ns"].any() and not log["overrun"].any() and not log["skipped"].any()
    assert np.all(log["cycle_ns"] >= log["read_ns"] + log["compute_ns"] + log["write_ns"])
    assert log["compute_ns"][10] >= 2_000_000


def test_a_drive_leaving_operation_enabled_stops_the_loop_and_restores(tmp_path):
    session = FakeSession(FakeLink(fault_at=50))
    with CycleLogWriter(tmp_path / "f.cyclelog", N, {}) as writer:
        with pytest.raises(DriveFault, match="left Operation enabled"):
            track(session, SlowLaw(), FakeReference(1000), writer, options=light_options())
    assert gc.isenabled()


def test_a_stopped_real_time_run_leaves_sync0_supervision_after_its_reaction(tmp_path):
    """A DC bus: after a drive fault the reaction stops every drive and the bus goes to SAFE-OP at
    once (DriveSession.leave_sync0_supervision), before the milliseconds of the run's exit: left in
    OP, every DC drive added a sync error to the fault (configs/ethercat_dc.toml, 2 of 2 runs)."""
    calls = []

    class StoppingLink(FakeLink):
        def exchange(self, rx):
            calls.append(int(rx["controlword"][0]))
            return super().exchange(rx)

    session = FakeSession(StoppingLink(fault_at=50))
    session.leave_sync0_supervision = lambda: calls.append("safe-op")
    with CycleLogWriter(tmp_path / "f.cyclelog", N, {}) as writer:
        with pytest.raises(DriveFault, match="left Operation enabled"):
            track(session, SlowLaw(), FakeReference(1000), writer, options=light_options())
    assert calls.count("safe-op") == 1 and calls[-1] == "safe-op"
    assert calls[-2] in (0x0002, 0x0000)  # after the reaction's frames (quick stop, disable voltage)


def test_realtime_options_from_the_cycle_table():
    opts = CycleOptions.from_table(
        {
            "spin_us": 50,
            "rt_priority": 70,
            "cpus": [1],
            "lock_memory": False,
            "dma_latency": False,
            "emulator_rt_priority": 60,
        }
    )
    assert (
        opts.spin_us,
        opts.rt_priority,
        opts.cpus,
        opts.lock_memory,
        opts.dma_latency,
        opts.emulator_priority,
    ) == (50.0, 70, [1], False, False, 60)
    assert CycleOptions.from_table({"rt_priority": 0}).rt_priority is None
    defaults = CycleOptions.from_table({})
    assert defaults.rt_priority == 80 and defaults.lock_memory and defaults.dma_latency
    for bad in (
        {"spin_us": -1},
        {"rt_priority": 100},
        {"rt_priority": True},
        {"cpus": []},
        {"cpus": [-1]},
        {"lock_memory": "yes"},
    ):
        with pytest.raises(ValueError, match="cycle."):
            CycleOptions.from_table(bad)


def test_status_line_on_a_pipe_prints_plain_lines_sparingly():
    stream = io.StringIO()
    line = StatusLine("rt", stream, plain_interval_s=60.0)
    line(0.1)
    line.status("first")
    line.status("second")  # within the interval: not printed
    line.warn("overrun")
    line(1.0)
    text = stream.getvalue()
    assert "\r" not in text
    assert text.splitlines() == ["rt: first", "warning: overrun", "rt: done. second"]


def write_short_config(tmp_path) -> Path:
    """The 3.7 s reference with IDC's gentle gains: the timing fields are tested, not tracking, and on
    a machine that does not hold the 1 ms cycle Table 1's gains go unstable
    (tests/data/realtime_gentle.toml says why)."""
    path = tmp_path / "short.toml"
    path.write_text(f'base = "{REPO / "tests" / "data" / "realtime_gentle.toml"}"\n')
    return path


def test_hil_run_clock_realtime_fills_every_timing_field(tmp_path):
    config, log_path = write_short_config(tmp_path), tmp_path / "rt.cyclelog"
    started = time.monotonic()
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "run",
            str(config),
            "--clock",
            "realtime",
            "--controller",
            "idc",
            "--log",
            str(log_path),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    wall = time.monotonic() - started
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout)
    assert len(result["rmse_deg"]) == N and all(np.isfinite(result["rmse_deg"]))
    assert "real-time set-up" in out.stderr and "cpu_dma_latency" in out.stderr
    log = read_cycle_log(log_path)
    n = len(log)
    ticks = int(log["cycle"][-1]) + 1
    assert n + int(log["skipped"].sum()) == ticks >= 3600  # the reference's 3.7 s, on the grid
    assert np.array_equal(np.diff(log["cycle"]), 1 + log["skipped"][1:])
    # every timing field filled: a real wake has a lateness, every part took time
    assert np.all(log["lateness_ns"] >= 0) and np.count_nonzero(log["lateness_ns"]) > n // 2
    for name in ("read_ns", "compute_ns", "write_ns", "cycle_ns"):
        assert np.all(log[name] > 0), name
    assert np.all(log["cycle_ns"] >= log["read_ns"] + log["compute_ns"] + log["write_ns"])
    over = log["lateness_ns"] + log["cycle_ns"] > PERIOD_NS
    assert np.array_equal(log["overrun"].astype(bool), over)
    assert log.dropped == 0
    late, cyc = log["lateness_ns"] / 1e3, log["cycle_ns"] / 1e3
    print(
        f"\nreal-time run ({wall:.1f} s wall): {n} cycles, lateness p50/p99/max "
        f"{np.percentile(late, 50):.1f}/{np.percentile(late, 99):.1f}/{late.max():.0f} µs, cycle "
        f"p50/p99/max {np.percentile(cyc, 50):.0f}/{np.percentile(cyc, 99):.0f}/{cyc.max():.0f} µs, "
        f"overruns {int(log['overrun'].sum())}, skipped {int(log['skipped'].sum())}"
    )


def test_the_processes_hil_starts_run_one_blas_thread(tmp_path, monkeypatch):
    """The cycle-log writer (started just before a run's loop) gets one BLAS thread, so numpy's
    OpenBLAS does not start a thread per CPU that spins through the loop's first cycles; a
    user's own choice stands."""
    from hilbase.rt import helper_env

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with CycleLogWriter(tmp_path / "a.cyclelog", 2) as writer:
        environ = Path(f"/proc/{writer.writer_pid}/environ").read_bytes().split(b"\0")
        threads = len(os.listdir(f"/proc/{writer.writer_pid}/task"))
    assert b"OPENBLAS_NUM_THREADS=1" in environ
    assert threads == 1  # numpy imported, no BLAS pool
    assert helper_env({"OPENBLAS_NUM_THREADS": "4"})["OPENBLAS_NUM_THREADS"] == "4"
