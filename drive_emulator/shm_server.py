"""The emulator's shared-memory server: the same DriveEmulator and the same answers as the ZeroMQ
server (drive_emulator/zmq_server.py, whose request handling it shares), through the segment of
transport/shm_link.py for a controller on this machine.

Lockstep: each request with process data advances the plant one period and is answered with the
inputs sampled after it (the slot's sequence number makes every request fresh: there are no
retransmissions to recognise). Real time: the plant steps on the server's deadline clock; process
data latch the outputs and are answered at once with the latest inputs. The watchdogs are the
ZeroMQ server's (lockstep_watchdog_timeout_s, watchdog_timeout_s).

The segment file is created at start and removed at stop; a stale one left by a dead server is
replaced, a live server's is refused.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np

from drive_emulator.emulator import DriveEmulator
from drive_emulator.zmq_server import EmulatorService
from hilbase.errors import ConfigError
from transport import messages, pdo
from transport.shm_link import (
    DEFAULT_SPIN_US,
    KIND_MESSAGE,
    KIND_PDO,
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
    W_REQ_KIND,
    W_REQ_LEN,
    W_REQ_SEQ,
    W_SERVER_PID,
    W_SERVER_WAITING,
    W_VERSION,
    Segment,
    segment_path,
)

log = logging.getLogger("hil.emulator")
LOCKSTEP_POLL_S = 0.01  # the watchdog's resolution while no request comes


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
    ):
        super().__init__(emulator, clock)
        if not spin_us >= 0:
            raise ValueError(f"spin_us must be >= 0, got {spin_us}")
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
        self._tx_bytes = self._tx_slot.view(np.uint8).data
        self._seen = words[W_REQ_SEQ]
        self.requests = 0

    # -- one request -------------------------------------------------------------------------------
    def serve_one(self, seq: int, now_s: float) -> None:
        """Answer request seq (already in the request slot) and publish the reply."""
        segment = self.segment
        words = segment.words
        kind, length = words[W_REQ_KIND], words[W_REQ_LEN]
        if kind == KIND_PDO and length == self._rx_slot.nbytes:
            self.last_fresh_s = now_s
            emulator = self.emulator
            emulator.set_outputs(self._rx_slot)
            if self.clock == "lockstep":
                emulator.step()
            pdo.write_image(self._tx_bytes, emulator.tx)
            cycle = emulator.cycle
            words[W_PLANT_CYCLE_LO] = cycle & 0xFFFFFFFF
            words[W_PLANT_CYCLE_HI] = cycle >> 32
            words[W_REP_KIND] = KIND_PDO
            words[W_REP_LEN] = self._tx_slot.nbytes
        else:
            if kind == KIND_MESSAGE and length <= SLOT_BYTES:
                answer = self.handle(bytes(segment.bytes[REQ_OFFSET : REQ_OFFSET + length]), now_s)
                # handle() loses a reply only by an injected fault; a ShmServer has no fault schedule
                # (SHM_HAS_NO_FAULTS)
                assert answer is not None
                reply = answer
            else:
                self.errors += 1
                reply = messages.pack(
                    {"type": "error", "error": f"request of kind {kind} with {length} bytes is malformed"}
                )
            if len(reply) > SLOT_BYTES:
                reply = messages.pack({"type": "error", "error": f"reply of {len(reply)} bytes too long"})
            segment.bytes[REP_OFFSET : REP_OFFSET + len(reply)] = reply
            words[W_REP_KIND] = KIND_MESSAGE
            words[W_REP_LEN] = len(reply)
        self.requests += 1
        words[W_REP_SEQ] = seq
        if words[W_CLIENT_WAITING]:
            segment.futex.wake(W_REP_SEQ)

    def _wait_request(self, deadline_s: float) -> bool:
        """Serve the next request if one comes before deadline_s (monotonic); True if one came."""
        seq = self.segment.wait_change(
            W_REQ_SEQ, self._seen, W_SERVER_WAITING, self.spin_s, deadline_s, _always_alive
        )
        if seq is None:
            return False
        self._seen = seq
        self.serve_one(seq, time.monotonic())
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
            self.emulator.step()
            self._watchdog(clock())

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        segment = self.segment
        segment.words[W_CLOSED] = 1  # a waiting link sees LinkLost at once
        segment.futex.wake(W_REP_SEQ)
        del self._rx_slot, self._tx_slot, self._tx_bytes  # the views must go before the mapping can
        segment.close()
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass


def _always_alive() -> None:
    """The server outlives its controllers: a controller gone is the watchdog's business."""
