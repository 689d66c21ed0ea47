"""Best-effort real-time setup of the controller process, each step reported.

Order (as cyclictest, ros2_control's realtime_tools and Vulp set a process up):
1. ``gc.collect(); gc.freeze(); gc.disable()`` — always: a full collection can take tens of ms;
   frozen init-time objects are never scanned again and nothing collects in the loop.
2. SCHED_FIFO at ``priority`` (with SCHED_RESET_ON_FORK so helper processes spawned later,
   e.g. the cycle-log writer, start as SCHED_OTHER instead of competing with the loop).
   Applies to the calling thread. Needs root / CAP_SYS_NICE / RLIMIT_RTPRIO.
3. CPU affinity (``os.sched_setaffinity``).
4. ``mlockall(MCL_CURRENT | MCL_FUTURE)`` via ctypes: no page faults on loop memory.
5. Hold ``/dev/cpu_dma_latency`` open with a 32-bit 0 written: keeps CPUs out of deep C-states
   (biggest single win on this VM: p50 wake 100 -> 25 µs). The request lasts while the fd is
   open; the handle is kept in this module for the process life (``restore()`` closes it).
6. (extra, optional) ``PR_SET_TIMERSLACK``: only matters for SCHED_OTHER threads.

Nothing raises for lack of privileges: each step returns ``RtSetting(applied=False, detail=...)``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
import struct
from dataclasses import dataclass
from typing import Any

MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29
DMA_LATENCY_PATH = "/dev/cpu_dma_latency"


@dataclass(frozen=True)
class RtSetting:
    name: str
    applied: bool
    detail: str
    handle: Any = None  # e.g. the DmaLatencyHandle; None otherwise


class DmaLatencyHandle:
    """Open /dev/cpu_dma_latency fd; the PM-QoS request is dropped when closed."""

    def __init__(self, fd: int, value_us: int) -> None:
        self.fd: int | None = fd
        self.value_us = value_us

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    @property
    def closed(self) -> bool:
        return self.fd is None


_dma_handle: DmaLatencyHandle | None = None  # kept alive for the process life


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def _err(e: int | OSError) -> str:
    code = e.errno if isinstance(e, OSError) else e
    if code is None:
        return str(e)
    return errno.errorcode.get(code, str(code))


def _gc_step() -> RtSetting:
    gc.collect()
    gc.freeze()
    gc.disable()
    return RtSetting("gc", True, f"collected, froze {gc.get_freeze_count()} objects, disabled")


def _sched_step(priority: int | None) -> RtSetting:
    if priority is None:
        return RtSetting("sched_fifo", False, "not requested")
    try:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        if not lo <= priority <= hi:
            return RtSetting("sched_fifo", False, f"priority {priority} outside [{lo}, {hi}]")
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
        return RtSetting("sched_fifo", True, f"SCHED_FIFO priority {priority} (reset on fork)")
    except OSError as e:
        return RtSetting("sched_fifo", False, _err(e))
    except AttributeError:
        return RtSetting("sched_fifo", False, "unsupported on this platform")


def _affinity_step(cpus: list[int] | None) -> RtSetting:
    if cpus is None:
        return RtSetting("affinity", False, "not requested")
    try:
        os.sched_setaffinity(0, set(cpus))
        return RtSetting("affinity", True, f"CPUs {sorted(os.sched_getaffinity(0))}")
    except OSError as e:
        return RtSetting("affinity", False, f"{_err(e)} (cpus {sorted(cpus)})")
    except AttributeError:
        return RtSetting("affinity", False, "unsupported on this platform")


def _mlock_step(lock_memory: bool) -> RtSetting:
    if not lock_memory:
        return RtSetting("mlockall", False, "not requested")
    try:
        libc = _libc()
    except OSError as e:
        return RtSetting("mlockall", False, f"no libc ({e})")
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        return RtSetting("mlockall", False, _err(ctypes.get_errno()))
    return RtSetting("mlockall", True, "MCL_CURRENT|MCL_FUTURE")


def _dma_step(dma_latency: bool) -> RtSetting:
    global _dma_handle
    if not dma_latency:
        return RtSetting("cpu_dma_latency", False, "not requested")
    if _dma_handle is not None and not _dma_handle.closed:
        return RtSetting("cpu_dma_latency", True, "0 µs (already held)", _dma_handle)
    try:
        fd = os.open(DMA_LATENCY_PATH, os.O_WRONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return RtSetting("cpu_dma_latency", False, "no such file")
    except OSError as e:
        return RtSetting("cpu_dma_latency", False, _err(e))
    try:
        os.write(fd, struct.pack("=i", 0))  # binary s32, as cyclictest does
    except OSError as e:
        os.close(fd)
        return RtSetting("cpu_dma_latency", False, _err(e))
    _dma_handle = DmaLatencyHandle(fd, 0)
    return RtSetting("cpu_dma_latency", True, f"0 µs held (fd {fd})", _dma_handle)


def _slack_step(timer_slack_ns: int | None) -> RtSetting:
    if timer_slack_ns is None:
        return RtSetting("timer_slack", False, "not requested")
    try:
        libc = _libc()
        if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack_ns), 0, 0, 0) != 0:
            return RtSetting("timer_slack", False, _err(ctypes.get_errno()))
    except (OSError, AttributeError) as e:
        return RtSetting("timer_slack", False, str(e))
    return RtSetting("timer_slack", True, f"{timer_slack_ns} ns")


def prepare_realtime(
    priority: int | None = None,
    cpus: list[int] | None = None,
    lock_memory: bool = False,
    dma_latency: bool = False,
    timer_slack_ns: int | None = None,
) -> list[RtSetting]:
    """Apply the RT settings in the documented order; one RtSetting per step.

    Call after all initialisation (model loading, sockets, helper processes) and right
    before the loop, so gc.freeze() captures the init-time objects.
    """
    return [
        _gc_step(),
        _sched_step(priority),
        _affinity_step(cpus),
        _mlock_step(lock_memory),
        _dma_step(dma_latency),
        _slack_step(timer_slack_ns),
    ]


def restore() -> None:
    """Undo the process-wide parts: release the DMA-latency request, re-enable the GC.

    Scheduling policy, affinity and memory locks are left as they are (process exit clears
    them); call ``os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))`` if needed.
    """
    global _dma_handle
    if _dma_handle is not None:
        _dma_handle.close()
        _dma_handle = None
    gc.unfreeze()
    gc.enable()


def format_settings(settings: list[RtSetting]) -> str:
    """Start-up report, one line per setting."""
    w = max((len(s.name) for s in settings), default=0)
    return "\n".join(f"  {s.name:<{w}}  {'ON ' if s.applied else 'off'}  {s.detail}" for s in settings)


# ------------------------------------------------------------------------- threads and peers
def thread_ids(pid: int, main: bool) -> list[int]:
    """The process's main thread (if ``main``) and its ZeroMQ I/O threads ("ZMQbg/IO/n"): the
    threads an exchange passes through. Other threads (BLAS pools, ...) are left alone."""
    out = []
    for name in os.listdir(f"/proc/{pid}/task"):
        tid = int(name)
        if tid == pid:
            if main:
                out.append(tid)
            continue
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as handle:
                comm = handle.read().strip()
        except OSError:
            continue
        if comm.startswith("ZMQbg/IO"):
            out.append(tid)
    return out


def fifo_threads(tids: list[int], priority: int) -> tuple[int, str]:
    """SCHED_FIFO at ``priority`` for each thread id. Returns (threads set, first error)."""
    done, error = 0, ""
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            done += 1
        except OSError as e:
            error = error or _err(e)
    return done, error


def other_threads(tids: list[int]) -> None:
    """Back to SCHED_OTHER (threads that ended meanwhile are skipped)."""
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def tune_peer(pid: int | None, priority: int | None) -> RtSetting:
    """A peer process on this machine (the emulator hil started): all its threads at SCHED_FIFO
    ``priority`` and its timer slack at 1 ns (/proc/PID/timerslack_ns), so its 1 kHz plant clock
    and its answers are not queued behind ordinary processes. Needs root / CAP_SYS_NICE."""
    if pid is None:
        return RtSetting("emulator", False, "not started by hil (nothing to tune)")
    parts, ok = [], False
    try:
        with open(f"/proc/{pid}/timerslack_ns", "w") as handle:
            handle.write("1")
        parts.append("timer slack 1 ns")
        ok = True
    except OSError as error:
        parts.append(f"timer slack not set ({_err(error)})")
    if priority is None:
        parts.append("SCHED_FIFO not requested")
    else:
        try:
            tids, failure = thread_ids(pid, main=True), ""
        except OSError as error:
            tids, failure = [], _err(error)
        done, error_text = fifo_threads(tids, priority)
        error_text = error_text or failure
        ok = ok or done > 0
        parts.append(
            f"SCHED_FIFO {priority} on {done}/{len(tids)} threads (main, ZeroMQ I/O)"
            + (f" ({error_text})" if error_text else "")
        )
    return RtSetting("emulator", ok, f"pid {pid}: " + ", ".join(parts))


def hold_dma_latency() -> int | None:
    """Open /dev/cpu_dma_latency and request 0 µs (CPUs stay out of deep idle states while the fd
    is open). Returns the fd, or None when not permitted / not present. Every lockstep exchange
    wakes an idle CPU twice, so this alone speeds a lockstep run several times on a VM."""
    try:
        fd = os.open(DMA_LATENCY_PATH, os.O_WRONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        os.write(fd, struct.pack("=i", 0))
    except OSError:
        os.close(fd)
        return None
    return fd


class RealtimeProcess:
    """The process set-up of a real-time loop and its undo, as one context manager.

    On entry: :func:`prepare_realtime` (gc, SCHED_FIFO, affinity, mlockall, DMA latency, timer
    slack), then the peer process tuned (:func:`tune_peer`). ``promote_io_threads()`` raises the
    process's ZeroMQ I/O threads to the loop's priority once the link has created them. On exit
    it is undone: GC back on, DMA-latency request released, scheduling and affinity restored;
    memory stays locked until the process exits (munlockall cost the drives 30-56 ms of silence
    before their shutdown). ``settings`` lists each step, applied or not and why; none is an error.
    """

    def __init__(
        self,
        priority: int | None = None,
        cpus: list[int] | None = None,
        lock_memory: bool = False,
        dma_latency: bool = False,
        timer_slack_ns: int | None = None,
        peer_pid: int | None = None,
        peer_priority: int | None = None,
    ) -> None:
        self.priority, self.cpus, self.lock_memory = priority, cpus, lock_memory
        self.dma_latency, self.timer_slack_ns = dma_latency, timer_slack_ns
        self.peer = (peer_pid, peer_priority)
        self.settings: list[RtSetting] = []
        self._fifo_tids: list[int] = []
        self._saved: tuple | None = None

    def __enter__(self) -> RealtimeProcess:
        try:
            self._saved = (os.sched_getaffinity(0), os.sched_getscheduler(0), os.sched_getparam(0))
        except (AttributeError, OSError):
            self._saved = None
        self.settings = prepare_realtime(
            self.priority, self.cpus, self.lock_memory, self.dma_latency, self.timer_slack_ns
        )
        self.settings.append(tune_peer(*self.peer))
        return self

    def applied(self, name: str) -> bool:
        return any(s.name == name and s.applied for s in self.settings)

    def promote_io_threads(self) -> RtSetting:
        """SCHED_FIFO at the loop's priority for this process's ZeroMQ I/O threads (they carry
        every exchange); call once the link is open."""
        if not self.applied("sched_fifo"):
            setting = RtSetting("io_threads", False, "no SCHED_FIFO for the loop")
        else:
            import threading

            try:
                tids = [t for t in thread_ids(os.getpid(), main=False) if t != threading.get_native_id()]
            except OSError:
                tids = []
            done, error = fifo_threads(tids, self.priority or 1)
            self._fifo_tids = tids
            setting = RtSetting(
                "io_threads",
                done > 0,
                f"SCHED_FIFO {self.priority} on {done}/{len(tids)} ZeroMQ I/O threads"
                + (f" ({error})" if error else ""),
            )
        self.settings = [s for s in self.settings if s.name != "io_threads"] + [setting]
        return setting

    def __exit__(self, *exc) -> None:
        restore()  # releases the DMA-latency request, unfreezes and re-enables the GC
        other_threads(self._fifo_tids)
        if self._saved is not None:
            affinity, policy, param = self._saved
            try:
                if self.applied("sched_fifo"):
                    os.sched_setscheduler(0, policy, param)
                if self.applied("affinity"):
                    os.sched_setaffinity(0, affinity)
            except OSError:
                pass
        # Memory stays locked until the process exits: munlockall took 22 ms alone here, and this
        # runs right after the loop, before the drives' shutdown cycles; it left enabled drives
        # without a frame for 30-56 ms on the wire (their watchdog is 100 ms).


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def helper_env(base: dict | None = None) -> dict:
    """The environment for a Python process hil starts (the emulator, the cycle-log writer, a sweep
    case): one BLAS thread unless the user chose otherwise. numpy's OpenBLAS otherwise starts a
    thread per CPU at import, and they spin some 50 ms (measured): a writer started just before a
    lockstep run took a CPU from the two processes that spin for each other, and the run's first
    500 cycles cost three times as much. hil's arithmetic is six joints wide; BLAS threads never pay."""
    env = dict(os.environ if base is None else base)
    for name in BLAS_THREAD_VARIABLES:
        env.setdefault(name, "1")
    return env


def stop_on_signals(stop) -> None:
    """Call stop() on SIGINT and SIGTERM, so a serving loop can finish its cycle and exit cleanly."""
    import signal

    def handler(signum, frame):
        stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
