"""The emulator's shared-memory server: the same DriveEmulator and the same answers as the ZeroMQ
server (drive_emulator/zmq_server.py, whose request handling it shares), through the segment of
transport/shm_link.py for a controller on this machine.

Lockstep: each request with process data advances the plant one period and is answered with the
inputs sampled after it, or, lockstep_answer "before_step", with those sampled before it, the step
running once the reply is published, while the controller computes (the slot's sequence number
makes every request fresh: there are no retransmissions to recognise). With after_step, a server
that spins for its next request makes the next step ahead, while the controller computes, and
keeps it for the outputs that come if they command the same (DriveEmulator.step_ahead: the same
answers). Real time: the plant steps on the server's deadline clock; process data latch the outputs
and are answered at once with the latest inputs. The watchdogs are the ZeroMQ server's
(lockstep_watchdog_timeout_s, watchdog_timeout_s).

Faults (drive_emulator/faults.py) are the ZeroMQ server's, through the same process-data path
(EmulatorService.process_data): a lost frame or message is taken and never answered; a delayed
reply is published when it is due, from the serving loop (one reply waits at a time: a newer one
replaces it, the master would drop the older as stale); a stall stops the server, as it stops the
ZeroMQ one, and the master's latest request waiting in the slot is served right after it (over
ZeroMQ every queued one is); op_loss answers with a short working counter and the slaves out of
OP. The session's cycles are the link's, carried by each request.

The segment file is created at start and removed at stop; a stale one left by a dead server is
replaced, a live server's is refused.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np

from drive_emulator.emulator import DriveEmulator
from drive_emulator.faults import FaultSchedule
from drive_emulator.zmq_server import EmulatorService
from hilbase.errors import ConfigError
from transport import messages, pdo
from transport.shm_link import (
    DEFAULT_SPIN_US,
    KIND_MESSAGE,
    KIND_PDO,
    KIND_PDO_SHORT,
    MAGIC,
    REP_OFFSET,
    REQ_OFFSET,
    SEGMENT_BYTES,
    SLOT_BYTES,
    VERSION,
    W_CLIENT_WAITING,
    W_CLOSED,
    W_MAGIC,
    W_N_DRIVES,
    W_PLANT_CYCLE_HI,
    W_PLANT_CYCLE_LO,
    W_REP_KIND,
    W_REP_LEN,
    W_REP_SEQ,
    W_REP_WKC,
    W_REQ_CYCLE_HI,
    W_REQ_CYCLE_LO,
    W_REQ_KIND,
    W_REQ_LEN,
    W_REQ_SEQ,
    W_REQ_WRITING,
    W_SERVER_PID,
    W_SERVER_WAITING,
    W_VERSION,
    Segment,
    segment_path,
)

log = logging.getLogger("hil.emulator")
LOCKSTEP_POLL_S = 0.01  # the watchdog's resolution while no request comes
TAKE_TRIES = 100  # tries at a request slot being rewritten before the loop goes round (and back)
TAKE_RETRY_S = 1e-4


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _create_segment(endpoint: str) -> tuple[Segment, str]:
    path = segment_path(endpoint)
    if path.exists():
        try:
            with open(path, "rb") as handle:
                header = handle.read(12)
            pid = int.from_bytes(header[8:12], "little") if len(header) == 12 else 0
        except OSError:
            pid = 0
        if pid and pid != os.getpid() and _pid_alive(pid):
            raise ConfigError(f"{endpoint}: {path} is served by a running emulator (pid {pid})")
        path.unlink(missing_ok=True)  # left behind by a server that died
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
    try:
        os.ftruncate(fd, SEGMENT_BYTES)
        segment = Segment(fd)
    except BaseException:
        os.close(fd)
        path.unlink(missing_ok=True)
        raise
    return segment, str(path)


class ShmServer(EmulatorService):
    def __init__(
        self,
        emulator: DriveEmulator,
        endpoint: str,
        clock: str = "lockstep",
        spin_us: float = DEFAULT_SPIN_US,
        faults: FaultSchedule | None = None,
        lockstep_answer: str = "after_step",
    ):
        super().__init__(emulator, clock, faults, lockstep_answer)
        if not spin_us >= 0:
            raise ValueError(f"spin_us must be >= 0, got {spin_us}")
        # The step made ahead (EmulatorService) only while spinning for the next request: without the
        # spin the runs share the CPUs (hil sweep), and a step ahead would overlap nothing.
        self.steps_ahead = self.steps_ahead and spin_us > 0
        self.endpoint = endpoint
        self.spin_s = float(spin_us) * 1e-6
        self.segment, self.path = _create_segment(endpoint)
        self.closed = False
        words = self.segment.words
        words[W_VERSION] = VERSION
        words[W_SERVER_PID] = os.getpid()
        words[W_N_DRIVES] = self.n
        words[W_MAGIC] = MAGIC  # last: a link that sees it sees a complete header
        base = self.segment.mapping
        self._rx_slot: np.ndarray = np.frombuffer(base, pdo.RXPDO, self.n, REQ_OFFSET)
        self._tx_slot: np.ndarray = np.frombuffer(base, pdo.TXPDO, self.n, REP_OFFSET)
        self._tx_bytes = pdo.byte_view(self._tx_slot)
        self._rx = np.zeros(self.n, dtype=pdo.RXPDO)  # the outputs, copied out of the request slot
        # ... as bytes: a structured np.copyto of six records costs 1.2 µs, a byte copy 0.06 µs
        self._rx_bytes = pdo.byte_view(self._rx)
        self._rx_slot_bytes = pdo.byte_view(self._rx_slot)
        self._pdo_bytes = self._rx_slot.nbytes, self._tx_slot.nbytes  # a request's, a reply's
        # the emulator's own inputs, which process data are answered with (process_data), as bytes
        self._emulator_tx_bytes = pdo.byte_view(emulator.tx)
        self._seen = words[W_REQ_SEQ]
        self.requests = 0
        # a reply an injected delay holds: (due, monotonic s; seq, kind, payload, working counter)
        self._held: tuple[float, int, int, bytes, int] | None = None

    # -- one request -------------------------------------------------------------------------------
    def serve_one(self, now_s: float) -> bool:
        """Take the request in the slot and answer it: publish its reply, hold it for an injected
        delay, or, lost, never. False if it could not be taken (the link is writing it)."""
        taken = self._take()
        if taken is None:
            return False
        seq, kind, length, cycle, request = taken
        self.requests += 1
        if kind == KIND_PDO:
            outcome = self.process_data(self._rx, cycle, now_s)
            if outcome is None:
                return True  # lost on purpose (an injected fault)
            tx, lost_op = outcome
            if lost_op:
                wkc, entries = self.short_working_counter(lost_op)
                self._reply(seq, KIND_PDO_SHORT, np.array(entries, dtype="<u4").tobytes(), wkc)
            elif self._reply_delay_s:
                self._reply(seq, KIND_PDO, tx.tobytes(), 0)
            else:  # the cycle's path: straight into the reply slot
                self._held = None  # a newer reply than the one held: that one would be stale
                self._tx_bytes[:] = self._emulator_tx_bytes  # tx is the emulator's own (process_data)
                self._publish(seq, KIND_PDO, self._pdo_bytes[1])
            return True
        if request is not None:
            reply = self.handle(request, now_s)
            if reply is None:
                return True  # lost on purpose (an injected fault)
        else:
            self.errors += 1
            reply = messages.pack(
                {"type": "error", "error": f"request of kind {kind} with {length} bytes is malformed"}
            )
        if len(reply) > SLOT_BYTES:
            reply = messages.pack({"type": "error", "error": f"reply of {len(reply)} bytes too long"})
        self._reply(seq, KIND_MESSAGE, reply, 0)
        return True

    def _take(self):
        """Copy the request out of its slot under the seqlock → (seq, kind, length, cycle, message
        bytes or None); process data go to self._rx. None if the link kept writing (it is
        descheduled mid-write, or died there): tried again after the watchdog's turn."""
        words = self.segment.words
        for _ in range(TAKE_TRIES):
            writing = words[W_REQ_WRITING]
            if writing & 1:
                os.sched_yield()
                continue
            seq, kind, length = words[W_REQ_SEQ], words[W_REQ_KIND], words[W_REQ_LEN]
            cycle = words[W_REQ_CYCLE_LO] | words[W_REQ_CYCLE_HI] << 32
            request = None
            if kind == KIND_PDO and length == self._pdo_bytes[0]:
                self._rx_bytes[:] = self._rx_slot_bytes
            elif kind == KIND_MESSAGE and length <= SLOT_BYTES:
                request = bytes(self.segment.bytes[REQ_OFFSET : REQ_OFFSET + length])
            else:
                kind = 0  # malformed: answered with an error
            if words[W_REQ_WRITING] == writing:
                self._seen = seq
                return seq, kind, length, cycle, request
        return None

    def _reply(self, seq: int, kind: int, payload: bytes, wkc: int) -> None:
        """Publish a reply now, or hold it while an injected delay lasts."""
        if self._reply_delay_s:
            self._held = (time.monotonic() + self._reply_delay_s, seq, kind, payload, wkc)
            return
        self._held = None
        self._write_reply(seq, kind, payload, wkc)

    def _write_reply(self, seq: int, kind: int, payload: bytes, wkc: int) -> None:
        self.segment.bytes[REP_OFFSET : REP_OFFSET + len(payload)] = payload
        self.segment.words[W_REP_WKC] = wkc
        self._publish(seq, kind, len(payload))

    def _publish(self, seq: int, kind: int, length: int) -> None:
        segment = self.segment
        words = segment.words
        cycle = self.emulator.cycle
        words[W_PLANT_CYCLE_LO] = cycle & 0xFFFFFFFF
        words[W_PLANT_CYCLE_HI] = cycle >> 32
        words[W_REP_KIND] = kind
        words[W_REP_LEN] = length
        words[W_REP_SEQ] = seq  # last: the reply is whole when the link sees it
        if words[W_CLIENT_WAITING]:
            segment.futex.wake(W_REP_SEQ)

    def _release_held(self, now_s: float) -> float:
        """Publish the held reply if it is due → when the next one is (inf: none held)."""
        held = self._held
        if held is None:
            return float("inf")
        if now_s < held[0]:
            return held[0]
        self._held = None
        self._write_reply(*held[1:])
        return float("inf")

    def _wait_request(self, deadline_s: float) -> bool:
        """Serve the next request if one comes before deadline_s (monotonic) or a held reply is
        due; True if one came."""
        if self._held is not None:
            deadline_s = min(deadline_s, self._release_held(time.monotonic()))
        seq = self.segment.wait_change(
            W_REQ_SEQ, self._seen, W_SERVER_WAITING, self.spin_s, deadline_s, _always_alive
        )
        if seq is None:
            return False
        if not self.serve_one(time.monotonic()):
            time.sleep(TAKE_RETRY_S)  # a writer that died mid-write costs a poll, not a CPU
            return True
        self.after_reply()
        if self.segment.words[W_REQ_SEQ] != self._seen:
            # one came while this one was served (an injected stall): the latest outputs now, as
            # the ZeroMQ server drains its queue (a stop requested meanwhile would forget them)
            self.serve_one(time.monotonic())
            self.after_reply()
        return True

    # -- loop ----------------------------------------------------------------------------------------
    def serve(self) -> None:
        """Serve until stop() or SIGINT/SIGTERM (see install_signal_handlers)."""
        clock = time.monotonic
        if self.clock == "lockstep":
            while not self.stop_requested:
                self._wait_request(clock() + LOCKSTEP_POLL_S)
                self._watchdog(clock())
            return
        period_ns = int(round(self.emulator.period_s * 1e9))
        deadline_ns = time.monotonic_ns() + period_ns
        while not self.stop_requested:
            remaining_ns = deadline_ns - time.monotonic_ns()
            if remaining_ns > 0:
                self._wait_request(clock() + remaining_ns * 1e-9)
                continue
            missed = (-remaining_ns) // period_ns  # whole periods already over: skipped, not caught up
            self.skipped_ticks += missed
            deadline_ns += (missed + 1) * period_ns
            # What came first, as the ZeroMQ server does: a server whose steps run late would
            # otherwise step back to back and answer nothing (CI: 80 ms without an answer)
            if self.segment.words[W_REQ_SEQ] != self._seen:
                self.serve_one(time.monotonic())
            self._watchdog(clock())
            self.emulator.step()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.emulator.undo_step_ahead()  # the plant as the last reply left it (its cycle count too)
        segment = self.segment
        segment.words[W_CLOSED] = 1  # a waiting link sees LinkLost at once
        segment.futex.wake(W_REP_SEQ)
        del self._rx_slot, self._tx_slot, self._tx_bytes  # the views must go before the mapping can
        segment.close()
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        if self.faults is not None:
            self.faults.close()


def _always_alive() -> None:
    """The server outlives its controllers: a controller gone is the watchdog's business."""
