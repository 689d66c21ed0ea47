"""Serve a DriveEmulator as a line of EtherCAT slaves on a network interface (AF_PACKET, 0x88A4).

    serve_ethercat(emulator, "hilecat1", clock="lockstep")

Use it on an interface you created for it (a veth end, see veth.py), never on a NIC cabled to real
drives. Needs CAP_NET_RAW (root). The master (pysoem/SOEM, unmodified) runs on the other veth end.

Clocks:
- lockstep: each LRW carrying outputs is answered at once, then advances the plant one period
  (deterministic, as fast as the master cycles; chain.py); the loop wakes at least every 2 ms for
  the SM watchdog and stop requests;
- realtime: the plant steps on its own deadline grid (period_s, absolute deadlines; missed ticks are
  skipped and counted in stats["skipped_ticks"], never caught up in a burst) with the latched
  outputs; frames are answered between steps, and a frame with fresh outputs is followed, once
  answered, by the step of the tick due within the next period (at most one period early, one step
  per tick, counted in stats["early_steps"]), so the next frame finds the server idle. At a tick the frames already queued are read before
  the SM watchdogs are judged, so a stall of the server itself is not blamed on the master. Drives
  with SYNC0 active act at their SYNC0 events (chain.sync0_events), which the loop also wakes for,
  again after reading what is queued.
In the real-time spin window the polls run in compiled code (reply_kernel.py), which answers the
cyclic frame itself when the chain's plan allows (no fault schedule; with a DC clock read when
the frame's arrival is known): the reply is on the wire before Python runs again, and the chain
takes the rest of the frame after it.
Injected faults (faults.py) reach the chain; a delayed reply is held here until it is due.
"""

from __future__ import annotations

import fcntl
import logging
import os
import select
import socket
import struct
import time
from collections.abc import Callable

import numpy as np

from drive_emulator.ethercat.chain import CLOCKS, EscChain
from drive_emulator.ethercat.frame import ETHERTYPE_ECAT
from drive_emulator.ethercat.reply_kernel import ReplyTable, poll_and_answer

log = logging.getLogger("hil.ethercat")
LOCKSTEP_POLL_S = 0.002
RCVBUF_BYTES = 1 << 20
# The kernel's receive time of the last frame read (Linux include/uapi/asm-generic/sockios.h; not
# in Python's socket module): when a frame reached the interface, so the ESCs see it then, not when
# Python woke up. Asked for with an ioctl after recv_into: measured 6 µs cheaper a frame on the
# 2-core VM than recvmsg_into with SO_TIMESTAMPNS ancillary data (16 against 22 µs, p50).
SIOCGSTAMPNS = 0x8907
TIMESPEC = struct.Struct("<qq")
NO_REQUEST = np.frombuffer(b"", dtype=np.uint8)  # reply_kernel's "last request" before there is one
# Real time: around the next cyclic frame (one period after the last) the server polls the socket
# instead of sleeping in select: a sleeping thread took 40-50 µs to run again after a frame arrived
# on the 2-core VM, which every frame's round trip paid (README). A window of this width, half of it
# before the frame is due; 0 sleeps at once. By default only at a real-time priority (a spinning
# SCHED_OTHER process loses its wake-up preference to the other work on its CPU) and on two CPUs
# or more (on one, the spin would keep the master from sending the frame it waits for).
REALTIME_SPIN_US = 200.0


def default_spin_us(clock: str, rt_priority: int | None) -> float:
    """The server's spin window when none is given: REALTIME_SPIN_US in real time at a SCHED_FIFO
    priority on two CPUs or more, else 0 (lockstep: the master waits for each reply, there is no
    cycle to expect)."""
    realtime = clock == "realtime" and rt_priority is not None
    return REALTIME_SPIN_US if realtime and len(os.sched_getaffinity(0)) >= 2 else 0.0


def open_socket(ifname: str) -> socket.socket:
    """Raw EtherCAT socket bound to `ifname` (non-blocking)."""
    try:
        sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETHERTYPE_ECAT))
    except PermissionError:
        raise PermissionError("raw EtherCAT socket needs CAP_NET_RAW (run as root)") from None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        sock.bind((ifname, ETHERTYPE_ECAT))
    except OSError as error:
        sock.close()
        raise OSError(f"cannot bind an EtherCAT socket to {ifname!r}: {error}") from None
    sock.setblocking(False)
    return sock


class FrameWait:
    """Waits for a frame on a socket: sleeping in select, but polling while a window of `spin_s`
    is open around the frame expected next (half of it before; REALTIME_SPIN_US)."""

    def __init__(self, sock: socket.socket, spin_s: float):
        self.sock = sock
        self.spin_s = spin_s
        self._from_s = self._until_s = 0.0
        # When a poll of the window saw the frame waiting (monotonic s), None if select woke for
        # it: the frame arrived since the poll before, a few µs at most.
        self.polled_at_s: float | None = None
        # The polls of the window, until a monotonic time; → whether a frame came. Default: select
        # with no timeout, in a loop (the server's answers the cyclic frame too: reply_kernel).
        self.poll_until: Callable[[float], bool] | None = None

    def expect(self, due_s: float) -> None:
        """The next frame is due at `due_s` (monotonic s): open the window around it."""
        if self.spin_s:
            self._from_s = due_s - self.spin_s / 2
            self._until_s = self._from_s + self.spin_s

    def select(self, timeout_s: float) -> bool:
        try:
            readable, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        except InterruptedError:
            return False
        return bool(readable)

    def wait(self, timeout_s: float) -> bool:
        """Whether a frame is waiting, within `timeout_s`."""
        self.polled_at_s = None
        now = time.monotonic()
        end = now + timeout_s
        if now >= self._until_s or end <= self._from_s:
            return self.select(timeout_s)
        if now < self._from_s and self.select(self._from_s - now):
            return True
        stop = min(end, self._until_s)
        if (self.poll_until or self.select_polls)(stop):
            return True
        return end > stop and self.select(end - time.monotonic())

    def select_polls(self, stop_s: float) -> bool:
        """The window's default polls: select with no timeout until `stop_s`; → whether a frame came."""
        empty_polls = 0
        while (now := time.monotonic()) < stop_s:
            if self.select(0.0):
                if empty_polls:  # not already waiting when the polls began
                    self.polled_at_s = now
                return True
            empty_polls += 1
        return False


class AnswerTimes:
    """How long each process-data frame (a planned one) took from read to reply ready to send (ns),
    over the last `size` of them: what the emulated ESCs add to a cyclic round trip (a bare echo's
    is the floor). The bring-up's frames are left out: in a short bench they were most of the
    frames, answered in Python, and made the median."""

    def __init__(self, size: int = 1 << 16):
        self._ns = np.zeros(size, dtype=np.int64)
        self._count = 0

    def record(self, ns: int) -> None:
        self._ns[self._count % self._ns.size] = ns
        self._count += 1

    def summary(self) -> dict:
        """{"answer_p50_us", "answer_p99_us", "answer_max_us"} over the frames kept (empty if none)."""
        kept = self._ns[: min(self._count, self._ns.size)] / 1e3
        if not kept.size:
            return {}
        p50, p99 = np.percentile(kept, [50, 99])
        return {"answer_p50_us": float(p50), "answer_p99_us": float(p99), "answer_max_us": float(kept.max())}


class EthercatServer:
    def __init__(
        self,
        emulator,
        ifname: str,
        clock: str = "lockstep",
        watchdog_timeout_s: float = 0.1,
        description=None,
        layout=None,
        estop_line=None,
        faults=None,
        spin_us: float = 0.0,
    ):
        if clock not in CLOCKS:
            raise ValueError(f"clock = {clock!r}; expected one of {CLOCKS}")
        if not spin_us >= 0:
            raise ValueError(f"spin_us must be >= 0, got {spin_us}")
        self.emulator = emulator
        self.ifname = ifname
        self.clock = clock
        self.chain = EscChain(
            emulator,
            clock=clock,
            watchdog_timeout_s=watchdog_timeout_s,
            description=description,
            layout=layout,
            estop_line=estop_line,
            faults=faults,
        )
        self._delayed: list[tuple[float, bytes]] = []  # (due, monotonic s; reply)
        self.sock = open_socket(ifname)
        self.stop_requested = False
        self._buf = bytearray(9216)  # a jumbo frame is received whole (and then rejected as malformed)
        self._stamp = bytearray(TIMESPEC.size)
        self._frames = FrameWait(self.sock, spin_us * 1e-6)
        self._last_arrival_s = 0.0
        self.answer_times = AnswerTimes()
        # The window's polls in compiled code, which answers the cyclic frame itself (reply_kernel)
        self._rx = np.frombuffer(self._buf, dtype=np.uint8)
        self._txbuf = bytearray(len(self._buf))
        self._tx = np.frombuffer(self._txbuf, dtype=np.uint8)
        self._clock = np.zeros(2, dtype=np.int64)
        self._held: tuple | None = None  # (n, answered, empty polls, read ns, ready ns) of the kernel's frame
        if spin_us:
            self._frames.poll_until = self._poll_answering
            self._compile_reply_kernel()

    @property
    def stats(self):
        return self.chain.stats

    def _compile_reply_kernel(self) -> None:
        """Compile (or load) the kernel for this chain's memories now, not at the first cyclic frame:
        a compile there would outlast the SM watchdog. fd -1 and a past deadline: one failed recv."""
        table = ReplyTable(
            0,
            np.zeros(0, np.int64),
            np.zeros(0, np.uint8),
            np.zeros((0, 4), np.int64),
            tuple(np.frombuffer(esc.mem, dtype=np.uint8) for esc in self.chain.escs),
            np.zeros((0, 2), np.int64),
            np.zeros(6, np.uint8),
        )
        poll_and_answer(-1, 0, self._rx, self._tx, self._clock, NO_REQUEST, 0, -1.0, *table.args)

    def _poll_answering(self, stop_s: float) -> bool:
        """FrameWait's polls until `stop_s`, in reply_kernel when the chain's frame plan allows it
        (the frame is then answered there, and _serve_pending takes what it did)."""
        table = self.chain.reply_table()
        if table is None:
            return self._frames.select_polls(stop_s)
        self.chain.finish_frame()  # nothing may be owed when the kernel answers from the ESCs' memories
        last = self.chain.last_request
        held = poll_and_answer(
            self.sock.fileno(),
            int(stop_s * 1e9),
            self._rx,
            self._tx,
            self._clock,
            NO_REQUEST if last is None else np.frombuffer(last, dtype=np.uint8),
            0 if last is None else len(last),
            -1.0 if self._frames.polled_at_s is None else self._frames.polled_at_s,
            *table.args,
        )
        if not held[0]:
            return False
        self._held = held
        return True

    def _serve_pending(self, limit: int = 64) -> int:
        """Answer the frames waiting on the socket (at most `limit`), without blocking."""
        served = 0
        view = memoryview(self._buf)
        polled_at_s, self._frames.polled_at_s = self._frames.polled_at_s, None
        held, self._held = self._held, None
        while served < limit:
            if held is not None:  # the kernel read it: answered there, or left to the path below
                n, answered, empty_polls, read_ns, ready_ns = held
                held = None
                if empty_polls:  # not already waiting when the polls began: read when it came
                    polled_at_s = read_ns / 1e9
                if answered:
                    served += 1
                    self._last_arrival_s = polled_at_s if polled_at_s is not None else self._arrival_s()
                    self.answer_times.record(ready_ns - read_ns)
                    self.chain.took_reply(bytes(view[:n]), bytes(self._txbuf[:n]), self._last_arrival_s)
                    self.chain.finish_frame()  # the plant's work once the reply is on the wire
                    polled_at_s = None
                    continue
            else:
                try:
                    n = self.sock.recv_into(self._buf)
                except BlockingIOError:
                    break
                except InterruptedError:
                    continue
                except OSError as error:  # interface down or gone: count, back off, keep serving
                    self.chain.stats["recv_errors"] += 1
                    if self.chain.stats["recv_errors"] in (1, 10, 100, 1000):
                        log.warning(
                            "receive on %s failed (%d times): %s",
                            self.ifname,
                            self.chain.stats["recv_errors"],
                            error,
                        )
                    time.sleep(0.01)
                    break
            read_ns = time.perf_counter_ns()
            # A frame a poll saw arrive: its arrival is known to the poll's µs without the ioctl
            # (3 µs a frame on the 2-core VM, on the round trip).
            if served == 0 and polled_at_s is not None:
                arrival_s = polled_at_s
            else:
                arrival_s = self._arrival_s()
            served += 1
            self._last_arrival_s = arrival_s
            reply = self.chain.handle_frame(view[:n], arrival_s=arrival_s)
            if reply is not None and self.chain.reply_delay_s:
                self._delayed.append((time.monotonic() + self.chain.reply_delay_s, reply))
            elif reply is not None:
                if self.chain.finish_owed:
                    self.answer_times.record(time.perf_counter_ns() - read_ns)
                try:
                    self.sock.send(reply)
                except OSError as error:  # e.g. the peer end went down
                    self.chain.stats["send_errors"] += 1
                    log.debug("send failed: %s", error)
            self.chain.finish_frame()  # the plant's work once the reply is on the wire
        return served

    def _arrival_s(self) -> float:
        """The kernel's receive time of the frame just read, on the monotonic clock (now if the
        kernel has none: the first frame, whose ioctl switches the socket's timestamps on)."""
        now_monotonic = time.monotonic()
        try:
            fcntl.ioctl(self.sock, SIOCGSTAMPNS, self._stamp)
        except OSError:  # ENOENT: no timestamp yet
            return now_monotonic
        seconds, nanoseconds = TIMESPEC.unpack(self._stamp)
        if not seconds:
            return now_monotonic
        return min(now_monotonic, seconds + nanoseconds * 1e-9 - time.time() + now_monotonic)

    def _send_delayed(self) -> float:
        """Send the held replies that are due; → seconds until the next one (1 s if none)."""
        now = time.monotonic()
        while self._delayed and self._delayed[0][0] <= now:
            try:
                self.sock.send(self._delayed.pop(0)[1])
            except OSError:
                self.chain.stats["send_errors"] += 1
        return self._delayed[0][0] - now if self._delayed else 1.0

    def _expect_next_frame(self) -> None:
        """A cyclic frame just came: the next is due one period after it (the master's cycle is
        the plant's period)."""
        self._frames.expect(self._last_arrival_s + self.emulator.period_s)

    def serve(self, stop_event=None) -> dict:
        """Serve until stop(), `stop_event.is_set()` or a signal (install_signal_handlers)."""
        chain = self.chain
        cpu_start_s = time.process_time()
        period_ns = int(round(self.emulator.period_s * 1e9))
        deadline_ns = time.monotonic_ns() + period_ns
        log.info("EtherCAT: %d ESCs on %s, clock %s", chain.n, self.ifname, self.clock)
        while not self.stop_requested and not (stop_event is not None and stop_event.is_set()):
            due_s = self._send_delayed() if self._delayed else 1.0
            if self.clock == "lockstep":
                if self._frames.wait(min(LOCKSTEP_POLL_S, due_s)):
                    self._serve_pending()
                chain.poll()
                continue
            now_ns = time.monotonic_ns()
            sync0_in_s = chain.next_sync0_s() - now_ns / 1e9
            if sync0_in_s <= 0:
                self._serve_pending(limit=8)  # what is queued arrived before the event
                chain.sync0_events()
                continue
            remaining_ns = deadline_ns - now_ns
            if remaining_ns > 0:
                if self._frames.wait(min(remaining_ns / 1e9, due_s, sync0_in_s)):
                    self._serve_pending(limit=8)
                    fresh = chain.take_fresh_outputs()
                    if fresh:
                        self._expect_next_frame()
                    if fresh and deadline_ns - time.monotonic_ns() <= period_ns:
                        # Answered; now the period that is due before the next frame, at most one
                        # period early: the drives work between frames (a frame then does not
                        # wait for a plant step), and the plant still steps once per tick.
                        deadline_ns += period_ns
                        chain.stats["early_steps"] += 1
                        chain.step_plant()
                        chain.poll()
                continue
            missed = (-remaining_ns) // period_ns
            if missed:
                chain.stats["skipped_ticks"] += missed
            deadline_ns += (missed + 1) * period_ns
            self._serve_pending(limit=8)  # what is queued first: then the watchdogs judge the master
            chain.step_plant()
            chain.poll()
        return {
            **chain.stats,
            **{k: sum(v) for k, v in chain.sync_counters().items()},
            **self.answer_times.summary(),
            "cpu_s": time.process_time() - cpu_start_s,  # what serving cost, spin included
        }

    def stop(self) -> None:
        self.stop_requested = True

    def install_signal_handlers(self) -> None:
        from hilbase.rt import stop_on_signals

        stop_on_signals(self.stop)

    def close(self) -> None:
        self.sock.close()


def serve_ethercat(
    emulator,
    ifname: str,
    clock: str = "lockstep",
    stop_event=None,
    *,
    watchdog_timeout_s: float = 0.1,
    install_signal_handlers: bool = False,
    ready_event=None,
    rt_priority: int | None = None,
    description=None,
    layout=None,
    estop_line=None,
    faults=None,
    spin_us: float | None = None,
    dma_latency: bool | None = None,
) -> dict:
    """Serve `emulator` on `ifname` until stopped; returns the counters (frames, replies, malformed,
    duplicates, plant_steps, skipped_ticks, watchdog_trips, ...). `description`: the drive profile
    (a DeviceDescription, e.g. from esi.load_esi; default the CST drive); `layout`: slave kinds in bus
    order (device.load_bus_layout; default one drive per joint); `estop_line`: the I/O terminal's
    e-stop input (anything with is_set()); `spin_us`: the real-time spin window (None:
    default_spin_us, on with `rt_priority`). `ready_event` (optional) is set
    once the socket is bound. The process's garbage collector is frozen and disabled for the loop
    (hilbase.rt.prepare_realtime); `rt_priority` also asks for SCHED_FIFO at that priority (root).
    `dma_latency` (default: in real time) holds /dev/cpu_dma_latency at 0 while serving, as `hil
    run`'s loop does: the request is machine-wide, so a master that does not hold it (another
    pysoem program) gets idle CPUs that poll instead of halting, and a round trip half as long on a
    VM (README: EtherCAT, idle CPUs that poll)."""
    server = EthercatServer(
        emulator,
        ifname,
        clock=clock,
        watchdog_timeout_s=watchdog_timeout_s,
        description=description,
        layout=layout,
        estop_line=estop_line,
        faults=faults,
        spin_us=default_spin_us(clock, rt_priority) if spin_us is None else spin_us,
    )
    if install_signal_handlers:
        server.install_signal_handlers()
    from hilbase.rt import format_settings, prepare_realtime, restore

    settings = prepare_realtime(
        priority=rt_priority, dma_latency=clock == "realtime" if dma_latency is None else dma_latency
    )
    log.info("EtherCAT server real-time settings:\n%s", format_settings(settings))
    try:
        if ready_event is not None:
            ready_event.set()
        stats = server.serve(stop_event)
    finally:
        server.close()
        restore()
    log.info("EtherCAT server on %s stopped: %s", ifname, stats)
    return stats
