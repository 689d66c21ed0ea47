"""The controller's link to the drive emulator through shared memory, for two processes on one machine.

One file in /dev/shm (``shm://NAME`` → /dev/shm/NAME), created by the emulator's server
(drive_emulator/shm_server.py), mapped by both processes. It holds one request slot and one reply
slot, each guarded by a 32-bit sequence number: the writer fills the slot, then stores the new
sequence number; the reader waits until the number changes, then reads the slot. One request is
outstanding at a time (a ping-pong, as a cyclic exchange is), so a slot is never written while the
other side reads it.

The request slot is a seqlock: the link makes the ``writing`` counter odd, writes the slot, makes
the counter even again, then stores the new sequence number; the server copies the slot out and keeps the copy only
if the counter was even and unchanged around it. So the link never waits to write: a request the
server has not taken yet (it is stalled, or still working on the previous one) is replaced by the
newer one — the latest outputs win, as in an EtherCAT SyncManager's three-buffer mode — and the
replaced frame is lost (FrameMissed when its answer does not come). An injected delay or stall
holds the reply, never the master's next cycle. Each request carries the link's cycle number
since its hello, so the server counts a session's cycles as the master does, replaced ones
included.

Hand-off: the waiter spins on the sequence number for ``spin_us`` (default_spin_us: 500 µs in
lockstep on two CPUs, else 0; ~1 µs round trip when both processes are on a CPU, a yield every 64
loads), then sleeps in futex(2) on it in slices of at most 1 ms, having
raised its ``waiting`` flag; the writer calls futex wake only when the flag is up. Between the
writer's store and its flag load x86 may reorder (no fence is reachable from Python), so a wake-up
can be lost: the sleeper then wakes at the end of its slice — bounded, never a hang.

A dead peer: the server's pid is in the header; the link holds a pidfd (pidfd_open(2)) on it, which
becomes readable the moment the process exits (a zombie included). It is polled after every sleep
slice, so an emulator that dies surfaces as LinkLost within ~1 ms of waiting. A server that stops
cleanly sets the header's ``closed`` flag (LinkLost at once).

Process data travel as the raw PDO images (transport/pdo.py), no framing; every other request
(hello, SDO, set_payload, stats) is the ZeroMQ link's msgpack message (transport/messages.py) in the
slot, so both links speak the same protocol above the hand-off. A process-data reply with a short
working counter (an injected op_loss) has its own kind: the counter in the header, and in the slot
[slave, AL status, AL status code] of each slave out of OP as little-endian 32-bit words.

Memory ordering: the slot is written before its sequence number and read after it; x86-64 keeps
stores in order and loads in order (TSO), which is what this relies on. Other architectures would
need fences this module does not have; it refuses to run there.
"""

from __future__ import annotations

import ctypes
import fcntl
import mmap
import os
import platform
import select
import sys
import time
from pathlib import Path

import numpy as np

from transport import al, messages, pdo
from transport.errors import FrameMissed, LinkError, LinkLost, SdoAbort

MAGIC = 0x534C4948  # "HILS" little-endian
VERSION = 2  # 2: the request seqlock and cycle, short working counters
SHM_DIR = Path("/dev/shm")
SLOT_BYTES = messages.MAX_MESSAGE_BYTES
# Header: 32-bit words.
W_MAGIC, W_VERSION, W_SERVER_PID, W_CLIENT_PID = 0, 1, 2, 3
W_REQ_SEQ, W_REP_SEQ = 4, 5  # futex words
W_SERVER_WAITING, W_CLIENT_WAITING = 6, 7
W_CLOSED, W_N_DRIVES = 8, 9
W_REQ_KIND, W_REQ_LEN, W_REP_KIND, W_REP_LEN = 10, 11, 12, 13
W_PLANT_CYCLE_LO, W_PLANT_CYCLE_HI = 14, 15
W_REQ_WRITING = 16  # the request slot's seqlock counter: odd while the link writes it
W_REQ_CYCLE_LO, W_REQ_CYCLE_HI = 17, 18  # the link's process-data cycle since its hello
W_REP_WKC = 19  # the working counter of a KIND_PDO_SHORT reply
HEADER_BYTES = 128
REQ_OFFSET = HEADER_BYTES
REP_OFFSET = REQ_OFFSET + SLOT_BYTES
SEGMENT_BYTES = REP_OFFSET + SLOT_BYTES
KIND_PDO, KIND_MESSAGE, KIND_PDO_SHORT = 1, 2, 3
SEQ_MASK = 0xFFFFFFFF
SLICE_S = 1e-3  # longest sleep between peer checks
# A link or server made without a spin sleeps at once; hil's own runs take default_spin_us().
DEFAULT_SPIN_US = 0.0
# In lockstep each side waits while the other computes. Where both processes have a CPU, a waiter
# that spins hands off in microseconds against a futex wake-up's tens to hundreds (lockstep 1.4-2.3x
# real time without, 2.8-4.5x with, on the 2-core VM: README). The spin yields the CPU every 64
# loads, so other work on a busy machine still runs. In real time the answer is waiting when the
# loop reads it, and the server would spin at every tick: no spin.
LOCKSTEP_SPIN_US = 500.0


def default_spin_us(clock: str) -> float:
    """[transport].spin_us when unset: LOCKSTEP_SPIN_US in lockstep on two CPUs or more, else 0."""
    return LOCKSTEP_SPIN_US if clock == "lockstep" and len(os.sched_getaffinity(0)) >= 2 else 0.0


_FUTEX_WAIT, _FUTEX_WAKE = 0, 1  # shared (not FUTEX_PRIVATE): the word is in a shared mapping
_SYS_FUTEX = {"x86_64": 202}
# Where this link runs: Linux (futex, pidfd, /dev/shm) on x86-64 (its memory ordering).
SHM_SUPPORTED = sys.platform == "linux" and platform.machine() in _SYS_FUTEX
_EAGAIN, _ETIMEDOUT, _EINTR = 11, 110, 4


def segment_path(endpoint: str) -> Path:
    """``shm://NAME`` → /dev/shm/NAME (NAME without slashes)."""
    if not endpoint.startswith("shm://"):
        raise ValueError(f"shared-memory endpoint {endpoint!r} must look like shm://NAME")
    name = endpoint[len("shm://") :]
    if not name or "/" in name or name in (".", ".."):
        raise ValueError(f"shared-memory endpoint {endpoint!r}: NAME must be a plain file name")
    return SHM_DIR / name


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class Futex:
    """futex(2) wait/wake on 32-bit words of a shared mapping, through libc's syscall()."""

    def __init__(self, mapping: mmap.mmap) -> None:
        machine = platform.machine()
        if machine not in _SYS_FUTEX:
            raise LinkError(f"the shared-memory link needs x86-64 (its memory ordering); this is {machine}")
        libc = ctypes.CDLL(None, use_errno=True)
        self._syscall = libc.syscall
        self._syscall.restype = ctypes.c_long
        self._number = _SYS_FUTEX[machine]
        self._base = ctypes.addressof(ctypes.c_char.from_buffer(mapping))
        self._timespec = _Timespec()
        self._timespec_ref = ctypes.byref(self._timespec)

    def wait(self, word: int, expected: int, timeout_s: float) -> None:
        """Sleep while words[word] == expected, at most timeout_s (returns early on a wake, a
        signal, or a changed value; the caller re-checks)."""
        ns = max(int(timeout_s * 1e9), 1000)
        self._timespec.tv_sec, self._timespec.tv_nsec = divmod(ns, 1_000_000_000)
        self._syscall(
            self._number,
            ctypes.c_void_p(self._base + 4 * word),
            _FUTEX_WAIT,
            ctypes.c_uint32(expected),
            self._timespec_ref,
            None,
            0,
        )

    def wake(self, word: int) -> None:
        self._syscall(self._number, ctypes.c_void_p(self._base + 4 * word), _FUTEX_WAKE, 1, None, None, 0)

    def release(self) -> None:
        """Drop the buffer export (mmap.close() refuses while ctypes holds one)."""
        self._base = 0


class Segment:
    """The mapped file: header words, two slots, the hand-off. Used by link and server alike."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.mapping = mmap.mmap(fd, SEGMENT_BYTES, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        self.bytes = memoryview(self.mapping)
        self.words = self.bytes[:HEADER_BYTES].cast("I")
        self.futex = Futex(self.mapping)

    def wait_change(self, word: int, old: int, waiting_word: int, spin_s: float, deadline_s: float, alive):
        """Wait until words[word] != old; spin first, then futex slices. Returns the new value, or
        None at deadline_s (monotonic). ``alive()`` is called after every sleep: it raises to stop."""
        words = self.words
        value = words[word]
        if value != old:
            return value
        clock = time.monotonic
        now = clock()
        spin_until = min(now + spin_s, deadline_s)
        yield_cpu = os.sched_yield
        while now < spin_until:
            for _ in range(64):  # a clock read per 64 loads
                value = words[word]
                if value != old:
                    return value
            yield_cpu()
            now = clock()
        wait = self.futex.wait
        while True:
            remaining = deadline_s - now
            if remaining <= 0:
                return None
            words[waiting_word] = 1
            value = words[word]
            if value == old:
                wait(word, old, min(remaining, SLICE_S))
                value = words[word]
            words[waiting_word] = 0
            if value != old:
                return value
            alive()
            now = clock()

    def close(self) -> None:
        self.futex.release()
        self.words.release()
        self.bytes.release()
        try:
            self.mapping.close()
        except BufferError:  # a numpy view handed out still exports the buffer: the GC unmaps it
            pass
        os.close(self.fd)


def plant_cycle(words) -> int:
    return words[W_PLANT_CYCLE_LO] | words[W_PLANT_CYCLE_HI] << 32


class ShmLink:
    """Link (transport/link.py) to `hil emulate --transport shm` on this machine.

    timeout_s: how long an answer may take before FrameMissed (the peer alive) — lockstep's plant
    step is inside it. spin_us: how long to spin before sleeping in futex; spinning makes the hand-off
    about 1 µs instead of a wake-up's tens of µs, at the price of a busy CPU while waiting.
    """

    pipelined = True

    def __init__(self, endpoint: str, timeout_s: float = 2.0, spin_us: float = DEFAULT_SPIN_US):
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        if not spin_us >= 0:
            raise ValueError(f"spin_us must be >= 0, got {spin_us}")
        self.endpoint = endpoint
        self.path = segment_path(endpoint)
        self.timeout_s = float(timeout_s)
        self.timeout_ms = int(timeout_s * 1000)
        # How long a process-data answer may take before FrameMissed (the late answer is dropped
        # before the next request goes out); the runner sets one period in real time, as for ZeroMQ.
        self.pdo_timeout_ns = int(timeout_s * 1e9)
        self.spin_s = float(spin_us) * 1e-6
        self.segment: Segment | None = None
        self.pidfd: int | None = None
        self.server_pid = 0
        self.n_drives = 0
        self.drive_names: list[str] = []
        self.info: dict = {}
        self.seq = 0  # last request sequence number sent
        self.answered = True  # the last request's reply has been taken (or dropped)
        self.cycle = 0  # process data sent since the hello (the server's session cycles)
        self.sdo_seq = 0
        self.stale_replies = 0
        self._rx_slot: np.ndarray | None = None
        self._tx_slot: np.ndarray | None = None
        self._rx_bytes: memoryview | None = None  # the request slot's bytes (pdo.write_image)
        # per drive, AL status and AL status code (transport/link.py): 0 until the first answer
        self.al_state = np.zeros(0, dtype=np.uint8)
        self.al_status_code = np.zeros(0, dtype=np.uint16)
        self._al_all_op = False  # al_state says OP for every drive, codes 0

    @property
    def is_open(self) -> bool:
        return self.segment is not None

    @property
    def answer_timeout_s(self) -> float:
        """How long receive()/exchange() wait for a cycle's answer (transport/link.py)."""
        return self.pdo_timeout_ns / 1e9

    @answer_timeout_s.setter
    def answer_timeout_s(self, seconds: float) -> None:
        self.pdo_timeout_ns = int(seconds * 1e9)

    # -- opening ---------------------------------------------------------------------------------
    def open(self) -> None:
        if self.segment is not None:
            return
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CLOEXEC)
        except FileNotFoundError:
            raise LinkError(
                f"{self.endpoint}: {self.path} does not exist; is the emulator running "
                "(hil emulate --transport shm)?"
            ) from None
        try:
            if os.fstat(fd).st_size < SEGMENT_BYTES:
                raise LinkError(f"{self.endpoint}: {self.path} is not a hil shared-memory segment")
            try:  # one controller at a time; released by the kernel when this process exits
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise LinkError(f"{self.endpoint}: another controller holds this emulator") from None
            segment = Segment(fd)
        except BaseException:
            os.close(fd)
            raise
        words = segment.words
        try:
            if words[W_MAGIC] != MAGIC or words[W_VERSION] != VERSION:
                raise LinkError(
                    f"{self.endpoint}: segment version {words[W_VERSION]}, this link {VERSION}; update one side"
                )
            self.server_pid = words[W_SERVER_PID]
            try:
                self.pidfd = os.pidfd_open(self.server_pid)
            except ProcessLookupError:
                raise LinkLost(f"{self.endpoint}: the emulator (pid {self.server_pid}) is gone") from None
            self.segment = segment
            self._check_alive()
            words[W_CLIENT_PID] = os.getpid()
            self.seq = words[W_REQ_SEQ]
            self.answered = True
            self.cycle = 0
            if words[W_REQ_WRITING] & 1:  # a previous controller died writing a request
                words[W_REQ_WRITING] += 1
            self.info = self._message({"type": "hello"})
            if self.info.get("protocol") != messages.PROTOCOL_VERSION:
                raise LinkError(
                    f"{self.endpoint}: emulator speaks protocol {self.info.get('protocol')}, "
                    f"this link {messages.PROTOCOL_VERSION}; update one side"
                )
            self.n_drives = int(self.info["n_drives"])
            self.drive_names = list(self.info["drive_names"])
            # lockstep: does a reply carry the inputs after the step its outputs make, or before (as an ESC)
            self.lockstep_answer = str(self.info.get("lockstep_answer", "after_step"))
            base = segment.mapping
            self._rx_slot = np.frombuffer(base, pdo.RXPDO, self.n_drives, REQ_OFFSET)
            self._tx_slot = np.frombuffer(base, pdo.TXPDO, self.n_drives, REP_OFFSET)
            self._rx_bytes = pdo.byte_view(self._rx_slot)
            self.al_state = np.zeros(self.n_drives, dtype=np.uint8)
            self.al_status_code = np.zeros(self.n_drives, dtype=np.uint16)
            self._al_all_op = False
        except BaseException:
            if self.segment is segment:
                self.close()
            else:
                if self.pidfd is not None:
                    os.close(self.pidfd)
                    self.pidfd = None
                segment.close()
            raise

    # -- hand-off --------------------------------------------------------------------------------
    def _open_segment(self) -> Segment:
        segment = self.segment
        if segment is None:
            raise LinkError("link is not open: call open() first")
        return segment

    def _check_alive(self) -> None:
        segment = self._open_segment()
        if segment.words[W_CLOSED]:
            raise LinkLost(f"{self.endpoint}: the emulator stopped")
        if self.pidfd is not None and select.select([self.pidfd], [], [], 0)[0]:
            raise LinkLost(f"{self.endpoint}: the emulator process is gone (pid {self.server_pid})")

    def _wait_reply(self, timeout_s: float) -> bool:
        """Wait for the reply to request self.seq; True when it is in the reply slot."""
        segment = self._open_segment()
        seq = self.seq
        value = segment.words[W_REP_SEQ]
        if value == seq:
            return True
        deadline = time.monotonic() + timeout_s
        while True:
            value = segment.wait_change(
                W_REP_SEQ, value, W_CLIENT_WAITING, self.spin_s, deadline, self._check_alive
            )
            if value is None:
                self._check_alive()
                return False
            if value == seq:
                return True

    def _abandon(self) -> None:
        """The last request's reply is awaited no more (one that comes later is never read)."""
        self.answered = True
        if self._open_segment().words[W_REP_SEQ] != self.seq:
            self.stale_replies += 1

    def _begin_request(self) -> None:
        """Before the slot is written: the last reply is awaited no more, the seqlock odd."""
        words = self._open_segment().words
        if not self.answered:
            self._abandon()
        words[W_REQ_WRITING] += 1

    def _post(self, kind: int, length: int) -> None:
        """After the slot is written: its header, the seqlock even, then the new sequence number
        (a server woken by it finds the request whole)."""
        segment = self._open_segment()
        words = segment.words
        words[W_REQ_KIND] = kind
        words[W_REQ_LEN] = length
        cycle = self.cycle
        words[W_REQ_CYCLE_LO] = cycle & 0xFFFFFFFF
        words[W_REQ_CYCLE_HI] = cycle >> 32
        words[W_REQ_WRITING] += 1
        self.seq = seq = (self.seq + 1) & SEQ_MASK
        self.answered = False
        words[W_REQ_SEQ] = seq
        if words[W_SERVER_WAITING]:
            segment.futex.wake(W_REQ_SEQ)

    def _message(self, message: dict) -> dict:
        """A msgpack request through the slots (hello, SDO, emulator requests)."""
        self._check_alive()
        data = messages.pack(message)
        if len(data) > SLOT_BYTES:
            raise LinkError(f"{message['type']} request of {len(data)} bytes exceeds {SLOT_BYTES}")
        segment = self._open_segment()
        self._begin_request()
        segment.bytes[REQ_OFFSET : REQ_OFFSET + len(data)] = data
        self._post(KIND_MESSAGE, len(data))
        if not self._wait_reply(self.timeout_s):
            raise FrameMissed(f"{self.endpoint}: no answer to {message['type']} within {self.timeout_s:g} s")
        self.answered = True
        words = segment.words
        length = words[W_REP_LEN]
        if words[W_REP_KIND] != KIND_MESSAGE or length > SLOT_BYTES:
            raise LinkError(f"{self.endpoint}: malformed reply to {message['type']}")
        reply = messages.unpack(bytes(segment.bytes[REP_OFFSET : REP_OFFSET + length]))
        if reply.get("type") == "error":
            raise LinkError(f"{self.endpoint}: emulator refused {message['type']}: {reply.get('error')}")
        return reply

    # -- acyclic ---------------------------------------------------------------------------------
    def _sdo(self, message: dict) -> dict:
        self.sdo_seq += 1
        message["seq"] = self.sdo_seq
        reply = self._message(message)
        if not reply.get("ok"):
            raise SdoAbort(
                int(reply.get("abort", 0x08000000)),
                message["index"],
                message["sub"],
                message["drive"],
                detail=str(reply.get("detail", "")),
            )
        return reply

    def read_parameter(self, drive: int, index: int, subindex: int = 0):
        return self._sdo({"type": "sdo_read", "drive": drive, "index": index, "sub": subindex})["value"]

    def write_parameter(self, drive: int, index: int, subindex: int, value: int) -> None:
        self._sdo({"type": "sdo_write", "drive": drive, "index": index, "sub": subindex, "value": int(value)})

    def emulator_request(self, message: dict) -> dict:
        """Emulator-only requests (set_payload, stats): not part of a drive's interface."""
        self.sdo_seq += 1
        message["seq"] = self.sdo_seq
        return self._message(message)

    # -- cyclic ----------------------------------------------------------------------------------
    def exchange(self, rx: np.ndarray) -> np.ndarray:
        self.send(rx)
        return self.receive()

    def send(self, rx: np.ndarray) -> None:
        """The first half of a cycle: the outputs into the request slot."""
        slot, slot_bytes = self._rx_slot, self._rx_bytes
        if slot is None or slot_bytes is None:
            raise LinkError("link is not open: call open() first")
        if self._open_segment().words[W_CLOSED]:
            raise LinkLost(f"{self.endpoint}: the emulator stopped")
        self._begin_request()
        pdo.write_image(slot_bytes, rx)
        self.cycle += 1
        self._post(KIND_PDO, slot.nbytes)

    def receive(self) -> np.ndarray:
        """The inputs answering the last send() (a copy: the slot is rewritten next cycle)."""
        if self.answered:
            raise LinkError("receive() without a send() before it")
        if not self._wait_reply(self.pdo_timeout_ns * 1e-9):
            raise FrameMissed(f"{self.endpoint}: no process data within {self.pdo_timeout_ns / 1e6:g} ms")
        self.answered = True
        segment = self._open_segment()
        words = segment.words
        kind = words[W_REP_KIND]
        if kind == KIND_PDO_SHORT:
            self._out_of_op(words[W_REP_WKC], words[W_REP_LEN])
        if kind != KIND_PDO or self._tx_slot is None:
            length = min(words[W_REP_LEN], SLOT_BYTES)
            try:
                error = messages.unpack(bytes(segment.bytes[REP_OFFSET : REP_OFFSET + length]))
            except messages.MessageError as bad:
                error = {"error": str(bad)}
            raise LinkError(f"{self.endpoint}: emulator refused process data: {error.get('error')}")
        # A full working counter: every drive exchanged process data, so every one is in OP; no
        # answer (FrameMissed above) keeps the last known states.
        if not self._al_all_op:  # the arrays are rewritten only when they change
            al.record_out_of_op([], self.al_state, self.al_status_code)
            self._al_all_op = True
        return pdo.copy_image(self._tx_slot)

    def _out_of_op(self, wkc: int, length: int) -> None:
        """A short working counter: the slaves it names are out of OP (recorded), FrameMissed."""
        segment = self._open_segment()
        words = np.frombuffer(segment.mapping, np.uint32, min(length, SLOT_BYTES) // 4, REP_OFFSET)
        entries = [tuple(int(v) for v in words[i : i + 3]) for i in range(0, len(words) - 2, 3)]
        del words  # a view of the mapping would keep it from closing
        self._al_all_op = False
        states = al.record_out_of_op(entries, self.al_state, self.al_status_code)
        expected = 3 * self.n_drives
        raise FrameMissed(
            f"{self.endpoint}: request {self.seq}: working counter {wkc}, expected {expected}"
            + (f" ({'; '.join(states)})" if states else ""),
            working_counter=wkc,
            expected=expected,
        )

    @property
    def plant_cycle(self) -> int:
        """The emulator's plant cycle stamped on the last reply."""
        return plant_cycle(self.segment.words) if self.segment is not None else 0

    def close(self) -> None:
        segment, self.segment = self.segment, None
        self._rx_slot = self._tx_slot = self._rx_bytes = None
        if self.pidfd is not None:
            os.close(self.pidfd)
            self.pidfd = None
        if segment is not None:
            if segment.words[W_CLIENT_PID] == os.getpid():
                segment.words[W_CLIENT_PID] = 0
            segment.close()  # closing the fd releases the controller lock
