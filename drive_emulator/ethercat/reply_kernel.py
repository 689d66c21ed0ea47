"""The cyclic frame answered in compiled code: poll the socket, and when the frame comes, check it
against the frame plan, write its reply and send it, all before Python runs again.

    table = chain.reply_table()          # None when the plan cannot be answered here
    n, answered, empty_polls, read_ns, ready_ns = poll_and_answer(fd, until_ns, rx, tx, clock, *table.args)

A real ESC answers from its SyncManager buffers as the frame passes; the emulated one did the same
in Python, 3 µs warm and 4–11 µs in the server's loop, most of what it added to a round trip
(README: EtherCAT, a compiled reply). What the kernel does is what EscChain._answer does for a plan
without a DC clock read: the frame's length and every header byte but the datagrams' indices
compared, the input SyncManagers' bytes copied from the ESCs' memories, the working counters
added, the reply's source MAC set. Anything else (another shape, a repeat of the last request,
which the chain answers from its last reply) comes back unanswered, read, for the Python path.
The plan's writes (the outputs) stay where they were: EscChain.finish_frame, after the send.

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
def poll_and_answer(
    fd,
    until_ns,
    rx,
    tx,
    clock,
    last,
    last_n,
    length,
    header_at,
    header_bytes,
    copies,
    memories,
    counts,
    reply_mac,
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
    tx[:n] = rx[:n]
    for k in range(copies.shape[0]):
        memory = memories[copies[k, 0]]
        source, target, size = copies[k, 1], copies[k, 2], copies[k, 3]
        tx[target : target + size] = memory[source : source + size]
    for k in range(counts.shape[0]):
        at = counts[k, 0]
        wkc = (np.int64(tx[at]) | np.int64(tx[at + 1]) << 8) + counts[k, 1]
        tx[at] = wkc & 0xFF
        tx[at + 1] = (wkc >> 8) & 0xFF
    tx[6:12] = reply_mac
    ready_ns = _now_ns(clock)
    sent = _send(fd, tx.ctypes.data, n, 0)
    return n, sent == n, empty_polls, read_ns, ready_ns
