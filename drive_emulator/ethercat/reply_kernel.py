"""The cyclic frame answered in compiled code: poll the socket, and when the frame comes, check it
against the frame plan, write its reply and send it, all before Python runs again.

    table = chain.reply_table()          # None when the plan cannot be answered here
    n, answered, empty_polls, read_ns, ready_ns = poll_and_answer(
        fd, until_ns, rx, tx, clock, last, last_n, polled_at_s, *table.args)

A real ESC answers from its SyncManager buffers as the frame passes; the emulated one did the same
in Python, 3 µs warm and 4–11 µs in the server's loop, most of what it added to a round trip
(README: EtherCAT, a compiled reply). What the kernel does is what EscChain._answer does: the
frame's length and every header byte but the datagrams' indices compared, the input SyncManagers'
bytes copied from the ESCs' memories, the DC system time of the reference clock when the plan
reads it (SOEM's FRMW of 0x0910: Esc.system_time_ns, the same arithmetic on the terms
Esc.clock_terms gives), the working counters added, the reply's source MAC set. The frame's
arrival, which that time is taken at, is the server's: when the frame came during the polls, the
poll that read it; when it was already waiting, `polled_at_s` (the poll before the window that saw
it come), and if that is unknown (< 0) the frame is left to Python, which asks the kernel's
timestamp. Anything else (another shape, a repeat of the last request, which the chain answers
from its last reply) comes back unanswered, read, for the Python path. The plan's writes (the
outputs, the other ESCs' DC time) stay where they were: EscChain.finish_frame, after the send.

Linux x86-64: recv, send and clock_gettime are called by name (numba ExternalFunction, so the
machine code caches like the other kernels); pointers pass as integers, as the C ABI has them.
"""

from __future__ import annotations

import dataclasses

import numba
import numpy as np
from numba import types

MSG_DONTWAIT = 0x40
CLOCK_MONOTONIC = 1
REG_DC_SYSTIME, REG_DC_OFFSET = 0x0910, 0x0920  # esc.py (this module stays free of the ESC model)
_recv = types.ExternalFunction("recv", types.intp(types.intc, types.uintp, types.uintp, types.intc))
_send = types.ExternalFunction("send", types.intp(types.intc, types.uintp, types.uintp, types.intc))
_clock_gettime = types.ExternalFunction("clock_gettime", types.intc(types.intc, types.uintp))


@dataclasses.dataclass(slots=True)
class ReplyTable:
    """A frame plan (chain.FramePlan) as arrays, for poll_and_answer."""

    length: int
    header_at: np.ndarray  # int64: the offsets of the header bytes compared
    header_bytes: np.ndarray  # uint8: their values
    copies: np.ndarray  # int64 rows (esc index, memory offset, frame offset, bytes)
    memories: tuple  # uint8 views of the ESCs' memories, by index
    counts: np.ndarray  # int64 rows (working-counter offset, counts added)
    reply_mac: np.ndarray  # uint8[6]: the reply's source MAC
    # The DC time read: int64 (reader's esc index, or -1 for none; its 8 bytes' offset in the frame),
    # float64 (Esc.clock_terms: pass delay s, clock start s, rate) and int64 [ns at start + correction]
    clock_read: np.ndarray = dataclasses.field(default_factory=lambda: np.array([-1, 0], np.int64))
    clock_model: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    clock_base_ns: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(1, np.int64))

    @property
    def args(self) -> tuple:
        return (
            self.length,
            self.header_at,
            self.header_bytes,
            self.copies,
            self.memories,
            self.counts,
            self.reply_mac,
            self.clock_read,
            self.clock_model,
            self.clock_base_ns,
        )


@numba.njit(cache=True, nogil=True)
def _now_ns(clock):
    _clock_gettime(CLOCK_MONOTONIC, clock.ctypes.data)
    return clock[0] * 1_000_000_000 + clock[1]


@numba.njit(cache=True, nogil=True)
def _matches(rx, n, last, last_n, length, header_at, header_bytes):
    if n != length:
        return False
    for i in range(header_at.size):
        if rx[header_at[i]] != header_bytes[i]:
            return False
    if last_n == n:  # a repeat gets the last reply again (EscChain.handle_frame), not a new one
        for i in range(n):
            if rx[i] != last[i]:
                return True
        return False
    return True


@numba.njit(cache=True, nogil=True)
def _system_time(memory, now_s, clock_model, clock_base_ns):
    """Esc.system_time_ns at the frame's arrival `now_s`: local_time_ns's arithmetic, operation for
    operation (so the same float rounding and the same truncation), plus the offset register."""
    elapsed_ns = (now_s + clock_model[0] - clock_model[1]) * 1e9 * clock_model[2]
    local = np.uint64(clock_base_ns[0] + np.int64(elapsed_ns))  # int() truncates toward 0, as here
    offset = np.uint64(0)
    for i in range(8):
        offset |= np.uint64(memory[REG_DC_OFFSET + i]) << np.uint64(8 * i)
    return local + offset  # modulo 2**64, as & U64


@numba.njit(cache=True, nogil=True)
def poll_and_answer(
    fd,
    until_ns,
    rx,
    tx,
    clock,
    last,
    last_n,
    polled_at_s,
    length,
    header_at,
    header_bytes,
    copies,
    memories,
    counts,
    reply_mac,
    clock_read,
    clock_model,
    clock_base_ns,
):
    """Poll `fd` (non-blocking) until a frame comes or CLOCK_MONOTONIC reaches `until_ns`; answer
    it into `tx` and send it if it is the planned frame and not a repeat of `last[:last_n]`.
    → (bytes read, 0 if none; answered; empty polls before it; ns when read; ns when the reply
    was ready)."""
    empty_polls = 0
    while True:
        n = _recv(fd, rx.ctypes.data, rx.size, MSG_DONTWAIT)
        read_ns = _now_ns(clock)
        if n > 0:
            break
        if read_ns >= until_ns:
            return 0, False, empty_polls, read_ns, read_ns
        empty_polls += 1
    if not _matches(rx, n, last, last_n, length, header_at, header_bytes):
        return n, False, empty_polls, read_ns, read_ns
    now_s = read_ns / 1e9 if empty_polls > 0 else polled_at_s  # the server's arrival time
    if clock_read[0] >= 0 and now_s < 0.0:
        return n, False, empty_polls, read_ns, read_ns
    tx[:n] = rx[:n]
    for k in range(copies.shape[0]):
        memory = memories[copies[k, 0]]
        source, target, size = copies[k, 1], copies[k, 2], copies[k, 3]
        tx[target : target + size] = memory[source : source + size]
    if clock_read[0] >= 0:  # as Esc.read of 0x0910: the register, then the reply, get the time
        memory = memories[clock_read[0]]
        system = _system_time(memory, now_s, clock_model, clock_base_ns)
        for i in range(8):
            byte = (system >> np.uint64(8 * i)) & np.uint64(0xFF)
            memory[REG_DC_SYSTIME + i] = byte
            tx[clock_read[1] + i] = byte
    for k in range(counts.shape[0]):
        at = counts[k, 0]
        wkc = (np.int64(tx[at]) | np.int64(tx[at + 1]) << 8) + counts[k, 1]
        tx[at] = wkc & 0xFF
        tx[at + 1] = (wkc >> 8) & 0xFF
    tx[6:12] = reply_mac
    ready_ns = _now_ns(clock)
    sent = _send(fd, tx.ctypes.data, n, 0)
    return n, sent == n, empty_polls, read_ns, ready_ns
