"""Per-cycle log: one fixed-layout numpy record per control cycle, written out of the hot loop.

Hot loop side
-------------
``CycleLogWriter.record`` is a preallocated 0-d structured array (dtype :func:`record_dtype`).
The loop fills it in place (``w.record["q"] = q`` or, cheaper, through the cached views in
``w.fields``: ``q_view = w.fields["q"]`` once, then ``q_view[:] = q`` every cycle) and calls
``w.push()``. ``push()`` copies the record into the next slot of a shared-memory ring
(``multiprocessing.shared_memory``) and publishes the new write index: no file I/O, no msgpack,
no syscall, no Python object allocated besides small ints. If the ring is full (writer stalled)
the record is dropped and counted (``w.dropped``), the loop never blocks.

A separate writer *process* (``python -m hil.cyclelog``, started by the constructor in ~0.3 s;
a process, because a writer *thread* would contend with the loop for the GIL) wakes every
``flush_interval_s``, copies everything published since its last visit into one chunk and hands
it to the OS with a single ``writev`` (no fsync). Create the writer *before*
``hilbase.rt.prepare_realtime(cpus=...)``: it inherits the CPU affinity of its parent (it resets an
inherited SCHED_FIFO itself). The shm name is unlinked as soon as both sides have mapped it, so
the segment cannot leak whatever kills the processes.

Why a shared-memory ring rather than a ``multiprocessing.Queue``: a push is a copy and an index
store, while ``Queue.put_nowait`` pickles in a feeder thread of the loop process that competes for
the GIL; ``python -m hil.bench_log`` measures both (figures in the README, "The 1 ms cycle").

File format (``.cyclelog``, msgpack stream, append-only)
--------------------------------------------------------
1. header map ``{"format": "hil-cyclelog", "version": 2, "dtype": [[name, "<f8"(, shape)], ...],
   "n_joints": n, "metadata": {...}}`` (``dtype`` = ``np.dtype.descr`` as lists);
2. zero or more chunks, each a msgpack ``bin`` (the writer always emits bin32) holding raw
   little-endian records back to back (length a multiple of ``itemsize``), one per flush;
3. on a clean finish, a footer map ``{"end": True, "records": N, "dropped": D,
   "max_chunk_records": M, "reason": "close" | "parent-exit" | "sigterm" | "fallback"}``.

The record payload is deterministic (same records -> same bytes); chunk boundaries depend on
flush timing, so whole files are byte-identical only when chunking is too (e.g. all records
pushed within one flush interval).

Loss on SIGKILL (no fsync; data handed to the OS survives a process kill, not a power cut)
------------------------------------------------------------------------------------------
* Loop process killed, writer alive (e.g. ``kill -9 <pid>``): the writer sees its pipe from
  the parent hit EOF, drains the whole ring and writes the footer (reason "parent-exit"):
  **0 pushed records lost** (only the record being filled, never pushed).
* Loop and writer killed together (process group / cgroup / OOM kill): the records pushed
  since the writer's last completed flush are lost: at most ``flush_interval_s`` + drain
  latency (writer wake-up + one writev, < 1 ms typical; VM scheduling hiccups of a few ms)
  -> **≈ 10-15 ms, i.e. ≲ 15 records at 1 kHz with the default 10 ms** (measured by
  tests/test_cyclelog.py over 23 group kills, 8 of them with both CPUs loaded: 0-10.8 ms,
  0-10 records). A write torn by the
  kill leaves a truncated last chunk: :func:`read_cycle_log` keeps every whole record in it and
  flags the log (``truncated=True``); only the record cut in two is lost.

Reading: :func:`read_cycle_log` raises only :class:`CycleLogError` (missing file, not a regular
file, not this format, a header that is not the layout of its version); a corrupt or torn tail after
a good header keeps every record before it and sets ``truncated``. Version 1 logs (written before the
per-joint ``al_state`` and ``al_status_code`` fields, 507 B a record for 6 joints) are read too: a
version-1 header with the version-1 layout, its records converted to this version's dtype with
``al_state`` = ``al_status_code`` = 0 (not recorded); ``header`` stays the file's. Record size:
525 B for 6 joints (:func:`record_dtype`).

Ordering note: the producer stores the slot, then the write index; the consumer loads the
index, then the slots. x86-64 (TSO) keeps these in order; on weakly ordered CPUs (ARM) this
relies on the index store being issued by a later C call than the copy, which is not a formal
barrier.
"""

from __future__ import annotations

import argparse
import functools
import mmap
import os
import select
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from multiprocessing import shared_memory
from typing import Any

import msgpack
import numpy as np

from hilbase.errors import HilError
from hilbase.rt import helper_env

FORMAT = "hil-cyclelog"
VERSION = 2  # 2: per-joint al_state, al_status_code; version 1 logs are read (see Reading)
DEFAULT_CAPACITY = 4096  # slots: 4.1 s at 1 kHz (2 MB for 6 joints)

_F8_JOINT = ("q", "qd", "q_d", "qd_d", "qdd_d", "tau_cmd", "d_hat")
_PDO_JOINT = (
    ("controlword", "<u2"),
    ("target_torque", "<i2"),
    ("statusword", "<u2"),
    ("position_counts", "<i4"),
    ("velocity_counts", "<i4"),
    ("torque_actual", "<i2"),
    ("error_code", "<u2"),
)
_TIMING = ("lateness_ns", "read_ns", "compute_ns", "write_ns", "cycle_ns")


def record_dtype(n_joints: int, version: int = VERSION) -> np.dtype:
    """Packed little-endian structured dtype of one cycle record (525 B for 6 joints; format
    version 1, without the AL fields, 507 B)."""
    if n_joints < 1:
        raise ValueError("n_joints must be >= 1")
    n = int(n_joints)
    fields: list[tuple] = [("t_s", "<f8"), ("cycle", "<i8")]
    fields += [(k, "<f8", (n,)) for k in _F8_JOINT]
    fields += [(k, t, (n,)) for k, t in _PDO_JOINT]
    if version >= 2:
        # each drive's EtherCAT AL status (0x0130; 0 = not known) and AL status code (0x0134) as the
        # link knew them after this cycle's receive (transport/link.py)
        fields += [("al_state", "u1", (n,)), ("al_status_code", "<u2", (n,))]
    fields += [(k, "<i8") for k in _TIMING]
    # frames_missed: consecutive cycles without an answer (the inputs were held), 0 = answered
    fields += [("overrun", "u1"), ("skipped", "<i4"), ("frames_missed", "<u2")]
    return np.dtype(fields)


def field_names(dt: np.dtype) -> tuple[str, ...]:
    """The field names of a structured dtype (numpy types ``names`` as optional: None if unstructured)."""
    if dt.names is None:
        raise ValueError(f"dtype {dt} has no fields: a cycle record is a structured dtype")
    return dt.names


def _descr_to_lists(dt: np.dtype) -> list[list]:
    out = []
    for item in dt.descr:
        row: list[Any] = [item[0], item[1]]
        if len(item) > 2:
            row.append(list(item[2]))
        out.append(row)
    return out


def _dtype_from_lists(descr: Sequence[Sequence]) -> np.dtype:
    return np.dtype([(r[0], r[1], tuple(r[2])) if len(r) > 2 else (r[0], r[1]) for r in descr])


# ---------------------------------------------------------------------------------------------
# Encoding (shared by the writer process, the fallback path and offline tools)


def encode_header(n_joints: int, metadata: dict | None = None) -> bytes:
    hdr = {
        "format": FORMAT,
        "version": VERSION,
        "dtype": _descr_to_lists(record_dtype(n_joints)),
        "n_joints": int(n_joints),
        "metadata": dict(metadata or {}),
    }
    return msgpack.packb(hdr, use_bin_type=True)


def _bin32_header(nbytes: int) -> bytes:
    # Always bin32 so the chunk header size is fixed (5 B) and independent of chunk length.
    return b"\xc6" + nbytes.to_bytes(4, "big")


def encode_chunk(records: np.ndarray) -> bytes:
    raw = np.ascontiguousarray(records).tobytes()
    return _bin32_header(len(raw)) + raw


def encode_footer(records: int, dropped: int, max_chunk_records: int, reason: str) -> bytes:
    return msgpack.packb(
        {
            "end": True,
            "records": int(records),
            "dropped": int(dropped),
            "max_chunk_records": int(max_chunk_records),
            "reason": reason,
        }
    )


def write_cycle_log(
    path: str | os.PathLike, records: np.ndarray, metadata: dict | None = None, chunk_records: int = 1000
) -> None:
    """Offline writer (tests, conversions): same format as :class:`CycleLogWriter`."""
    n_joints = int(records.dtype["q"].shape[0])
    if records.dtype != record_dtype(n_joints):
        raise ValueError("records must have record_dtype(n_joints)")
    with open(path, "wb") as f:
        f.write(encode_header(n_joints, metadata))
        for i in range(0, len(records), chunk_records):
            f.write(encode_chunk(records[i : i + chunk_records]))
        f.write(encode_footer(len(records), 0, min(chunk_records, len(records)), "close"))


def _writev_all(fd: int, parts: list) -> int:
    """writev handling short writes; returns bytes written."""
    total = sum(len(p) for p in parts)
    done = os.writev(fd, parts)
    while done < total:  # rare: short write; finish the rest piecewise
        skip = done
        rest = []
        for p in parts:
            if skip >= len(p):
                skip -= len(p)
                continue
            rest.append(memoryview(p)[skip:])
            skip = 0
        done += os.writev(fd, rest)
    return total


# ---------------------------------------------------------------------------------------------
# Shared-memory single-producer / single-consumer ring

# Control block: u64 words; producer- and consumer-written words on separate cache lines.
_W = 0  # records published by the producer (monotonic count)
_DROP = 1  # records dropped by the producer (ring full)
_CLOSING = 2  # producer: 1 = close requested
_R = 8  # records consumed by the writer (monotonic count)
_STATE = 9  # writer: 0 starting, 1 running, 2 done
_FOFF = 10  # writer: file offset after the last complete chunk (for the fallback path)
_MAXCHUNK = 11  # writer: largest chunk so far (records) = ring high-water mark seen
_CTL_BYTES = 128
_ST_RUNNING, _ST_DONE = 1, 2


class ShmRing:
    """SPSC ring of fixed-size records in ``multiprocessing.shared_memory``.

    Producer: :meth:`push` (non-blocking; drops and counts when full).
    Consumer: :meth:`pending_views` / :meth:`commit`. Indices are monotonic counts, slot =
    count % capacity; ``count_w - count_r`` is the fill level.
    """

    def __init__(self, dtype: np.dtype, capacity: int, name: str | None = None, create: bool = True) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.dtype = np.dtype(dtype)
        self.capacity = int(capacity)
        self.itemsize = self.dtype.itemsize
        size = _CTL_BYTES + self.capacity * self.itemsize
        self.shm: shared_memory.SharedMemory | None = None
        self._mm: mmap.mmap | None = None
        if create:
            self.shm = shared_memory.SharedMemory(create=True, size=size)
            self.name = self.shm.name
            # typeshed types buf as optional (None only after close()); a fresh segment has one
            assert self.shm.buf is not None
            buf: memoryview = self.shm.buf
        else:
            # Attach by mapping /dev/shm directly: SharedMemory(name) would register the segment
            # with this process's resource_tracker, which unlinks it at exit (CPython gh-82300).
            if name is None:
                raise ValueError("name required to attach")
            self.name = name.lstrip("/")
            fd = os.open(f"/dev/shm/{self.name}", os.O_RDWR)
            try:
                self._mm = mmap.mmap(fd, size)
            finally:
                os.close(fd)
            buf = memoryview(self._mm)
        self._buf = buf
        self._ctl_mv = buf[:_CTL_BYTES]
        self._ctl = self._ctl_mv.cast("Q")  # memoryview: fast int load/store, no numpy scalar
        self._data_mv = buf[_CTL_BYTES:size]
        self._slots = np.ndarray((self.capacity,), dtype=self.dtype, buffer=self._data_mv)
        if create:
            # Zero everything now: pre-faults every page, so the loop never takes a
            # first-touch page fault in push() (~1-2 µs each, one per 8 records otherwise).
            np.frombuffer(buf, dtype=np.uint8, count=size)[:] = 0
        # producer-local copies (the producer is the only writer of _W/_DROP)
        self._w = self._ctl[_W]
        self._r_seen = self._ctl[_R]
        self.dropped = self._ctl[_DROP]
        # consumer-local copy
        self._r = self._ctl[_R]
        self.closed = False

    # --- producer ---------------------------------------------------------------------------
    def push(self, rec: np.ndarray) -> bool:
        """Copy ``rec`` (0-d array of ``dtype``) into the ring. False (and counted) if full."""
        w = self._w
        cap = self.capacity
        if w - self._r_seen >= cap:
            self._r_seen = self._ctl[_R]  # only re-read the consumer index when needed
            if w - self._r_seen >= cap:
                self.dropped += 1
                self._ctl[_DROP] = self.dropped
                return False
        self._slots[w % cap] = rec  # ~0.1 µs for 525 B (numpy same-dtype copy)
        w += 1
        self._w = w
        self._ctl[_W] = w  # publish after the copy
        return True

    @property
    def pushed(self) -> int:
        return self._w

    def last(self, n: int) -> np.ndarray:
        """A copy of the last ``n`` records pushed (fewer if fewer were; the slots keep a record
        until the producer reuses them, whether or not the consumer has read it)."""
        w, cap = self._w, self.capacity
        n = max(0, min(n, w, cap))
        return self._slots[np.arange(w - n, w) % cap].copy()

    def request_close(self) -> None:
        self._ctl[_CLOSING] = 1

    # --- consumer ---------------------------------------------------------------------------
    def pending_views(self) -> tuple[int, list[memoryview]]:
        """(n, [1-2 memoryviews]) of records published but not yet committed."""
        w = self._ctl[_W]
        r = self._r
        n = w - r
        if n <= 0:
            return 0, []
        cap, sz = self.capacity, self.itemsize
        i0 = r % cap
        n1 = min(n, cap - i0)
        parts = [self._data_mv[i0 * sz : (i0 + n1) * sz]]
        if n > n1:
            parts.append(self._data_mv[0 : (n - n1) * sz])
        return n, parts

    def take_over_consumer(self) -> None:
        """Become the consumer from where the previous one stopped (writer died)."""
        self._r = self._ctl[_R]

    def commit(self, n: int) -> None:
        """Mark ``n`` records consumed (frees their slots for the producer)."""
        self._r += n
        self._ctl[_R] = self._r

    def ctl(self, i: int) -> int:
        return self._ctl[i]

    def set_ctl(self, i: int, v: int) -> None:
        self._ctl[i] = v

    def unlink(self) -> None:
        """Remove the segment's name; the memory lives on until every mapping is gone."""
        if self.shm is not None:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass
        else:
            try:
                os.unlink(f"/dev/shm/{self.name}")
            except FileNotFoundError:
                pass

    def close(self, unlink: bool = False) -> None:
        """Release buffer exports and unmap (optionally unlink first)."""
        if self.closed:
            return
        if unlink:
            self.unlink()
        del self._slots
        self._ctl.release()
        self._ctl_mv.release()
        self._data_mv.release()
        if self.shm is not None:
            self.shm.close()
        else:
            self._buf.release()
            assert self._mm is not None
            self._mm.close()
        self.closed = True


def _drain_to_fd(ring: ShmRing, fd: int, offset: int) -> tuple[int, int]:
    """Write every pending record as one chunk. Returns (records, new file offset)."""
    n, parts = ring.pending_views()
    if n == 0:
        return 0, offset
    try:
        offset += _writev_all(fd, [_bin32_header(n * ring.itemsize), *parts])
    finally:
        for p in parts:
            p.release()
    ring.commit(n)
    return n, offset


def _writer_main(
    shm_name: str,
    path: str,
    itemsize: int,
    capacity: int,
    flush_interval_s: float,
    parent_pid: int,
    wake_fd: int = 0,
) -> str:
    """Writer process body: drain the ring every flush_interval_s until close or parent exit.

    ``wake_fd`` is the read end of a pipe from the parent (stdin): a byte = "close requested,
    wake up"; EOF = the parent is gone (even after SIGKILL). Returns the footer reason.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the loop, which closes us
    stop = {"sigterm": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("sigterm", True))
    try:  # never compete with the loop at RT priority (if inherited without RESET_ON_FORK)
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    ring = ShmRing(np.dtype((np.void, itemsize)), capacity, name=shm_name, create=False)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND)
    offset = os.fstat(fd).st_size
    ring.set_ctl(_FOFF, offset)
    ring.set_ctl(_STATE, _ST_RUNNING)
    total, max_chunk = 0, 0
    reason = "close"

    def drain() -> None:
        nonlocal total, max_chunk, offset
        n, offset = _drain_to_fd(ring, fd, offset)
        if n:
            total += n
            max_chunk = max(max_chunk, n)
            ring.set_ctl(_FOFF, offset)
            ring.set_ctl(_MAXCHUNK, max_chunk)

    try:
        while True:
            closing = ring.ctl(_CLOSING)  # read before draining: nothing pushed after
            drain()
            if closing:
                break
            if stop["sigterm"]:
                reason = "sigterm"
            elif os.getppid() != parent_pid:
                reason = "parent-exit"
            else:
                # Sleep one flush interval; wakes early on the close byte or on EOF.
                try:
                    rd, _, _ = select.select([wake_fd], [], [], flush_interval_s)
                except InterruptedError:
                    rd = []
                if not rd or os.read(wake_fd, 64):
                    continue  # timeout, or close byte (flag re-read)
                reason = "parent-exit"  # EOF: parent died
                if ring.ctl(_CLOSING):
                    reason = "close"
            drain()  # final drain (parent gone / terminating)
            break
        os.write(fd, encode_footer(total, ring.ctl(_DROP), max_chunk, reason))
        ring.set_ctl(_STATE, _ST_DONE)
    finally:
        os.close(fd)
        ring.close()
    return reason


def _cli(argv: list[str] | None = None) -> int:
    """Entry point of the writer process (``python -m hil.cyclelog --shm ...``)."""
    ap = argparse.ArgumentParser(description="hil cycle-log writer process (internal)")
    ap.add_argument("--shm", required=True)
    ap.add_argument("--path", required=True)
    ap.add_argument("--itemsize", type=int, required=True)
    ap.add_argument("--capacity", type=int, required=True)
    ap.add_argument("--flush", type=float, required=True)
    ap.add_argument("--parent", type=int, required=True)
    a = ap.parse_args(argv)
    _writer_main(a.shm, a.path, a.itemsize, a.capacity, a.flush, a.parent, sys.stdin.fileno())
    return 0


class CycleLogWriter:
    """Per-cycle logger; see module docstring. Use as a context manager or call close()."""

    def __init__(
        self,
        path: str | os.PathLike,
        n_joints: int,
        metadata: dict | None = None,
        flush_interval_s: float = 0.01,
        capacity: int = DEFAULT_CAPACITY,
        start_timeout_s: float = 30.0,
    ) -> None:
        self.path = os.path.abspath(path)
        self.n_joints = int(n_joints)
        self.dtype = record_dtype(self.n_joints)
        self.flush_interval_s = float(flush_interval_s)
        self.closed = False
        self.footer_reason: str | None = None
        # staging record filled by the loop; persistent views avoid per-cycle view objects
        self.record: np.ndarray = np.zeros((), dtype=self.dtype)
        self.fields: dict[str, np.ndarray] = {k: self.record[k] for k in field_names(self.dtype)}
        with open(self.path, "wb") as f:  # header first, so the file is always valid
            f.write(encode_header(self.n_joints, metadata))
        self._ring = ShmRing(self.dtype, capacity)
        # Writer = plain subprocess (not multiprocessing spawn: no re-import of __main__, works
        # from any script). stdin is the wake/EOF pipe; close_fds so no other child holds it.
        try:
            self._proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "hil.cyclelog",
                    "--shm",
                    self._ring.name,
                    "--path",
                    self.path,
                    "--itemsize",
                    str(self.dtype.itemsize),
                    "--capacity",
                    str(self._ring.capacity),
                    "--flush",
                    repr(self.flush_interval_s),
                    "--parent",
                    str(os.getpid()),
                ],
                stdin=subprocess.PIPE,
                close_fds=True,
                env=helper_env(),
            )
        except BaseException:
            self._ring.close(unlink=True)
            raise
        t_end = time.monotonic() + start_timeout_s
        while self._ring.ctl(_STATE) < _ST_RUNNING:  # surface start-up errors here, not later
            if self._proc.poll() is not None:
                self._ring.close(unlink=True)
                raise RuntimeError(f"cycle-log writer failed to start (exit {self._proc.returncode})")
            if time.monotonic() > t_end:
                self._proc.kill()
                self._ring.close(unlink=True)
                raise RuntimeError("cycle-log writer did not start in time")
            time.sleep(0.002)
        # Both processes have it mapped: drop the name now, so the segment can never leak
        # (the kernel frees it when the last mapping goes, whatever kills us).
        self._ring.unlink()

    # --- hot loop ---------------------------------------------------------------------------
    def push(self) -> bool:
        """Hand the current ``record`` to the writer. Non-blocking; False = dropped (ring full)."""
        return self._ring.push(self.record)

    @property
    def dropped(self) -> int:
        return self._ring.dropped

    @property
    def pushed(self) -> int:
        return self._ring.pushed

    @property
    def capacity(self) -> int:
        return self._ring.capacity

    def last(self, n: int) -> np.ndarray:
        """The last ``n`` records logged, from memory (an error message's look back)."""
        return self._ring.last(n)

    # --- outside the loop -------------------------------------------------------------------
    def writer_alive(self) -> bool:
        return self._proc.poll() is None

    @property
    def writer_pid(self) -> int:
        return self._proc.pid

    def backlog(self) -> int:
        """Records pushed but not yet written (ring fill level)."""
        return self._ring.pushed - self._ring.ctl(_R)

    def close(self, timeout_s: float = 10.0) -> None:
        """Drain the ring, write the footer, stop the writer, free the shared memory."""
        if self.closed:
            return
        self.closed = True
        self._ring.request_close()
        try:
            assert self._proc.stdin is not None
            self._proc.stdin.write(b"c")  # wake the writer now
            self._proc.stdin.flush()
        except (OSError, ValueError):
            pass
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(2.0)
        try:
            self._proc.stdin.close()  # type: ignore[union-attr]
        except OSError:
            pass
        if self._ring.ctl(_STATE) == _ST_DONE and self._ring.ctl(_R) == self._ring.pushed:
            self.footer_reason = "close"
        else:  # writer died or left early: finish here
            self._fallback_drain()
        self._ring.close()

    def _fallback_drain(self) -> None:
        """Writer died: cut any torn chunk/footer and drain what is left from this process."""
        good = self._ring.ctl(_FOFF)  # end of the last complete chunk (0: writer never ran)
        with open(self.path, "r+b") as f:
            if good:
                f.truncate(good)
            fd = f.fileno()
            os.lseek(fd, 0, os.SEEK_END)
            self._ring.take_over_consumer()
            n, _ = _drain_to_fd(self._ring, fd, good)
            done = self._ring.ctl(_R)
            os.write(fd, encode_footer(done, self.dropped, n, "fallback"))
        self.footer_reason = "fallback"

    def __enter__(self) -> CycleLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# Reader


class CycleLog:
    """A read log: ``.records`` structured array, ``log["q"]`` / ``log.q`` -> (N, n) arrays."""

    def __init__(
        self,
        header: dict,
        records: np.ndarray,
        truncated: bool,
        footer: dict | None,
        chunks: int,
        path: str | os.PathLike = "<cycle log>",
    ) -> None:
        self.path = path
        self.header = header
        self.metadata: dict = header.get("metadata", {})
        self.n_joints: int = int(header["n_joints"])
        self.records = records
        self.truncated = truncated  # a torn/corrupt trailing chunk was skipped
        self.footer = footer  # None if the writer never finished (killed)
        self.chunks = chunks

    @property
    def complete(self) -> bool:
        """True if the writer finished cleanly (footer present)."""
        return self.footer is not None

    @property
    def dropped(self) -> int | None:
        return None if self.footer is None else int(self.footer.get("dropped", 0))

    @property
    def fields(self) -> tuple[str, ...]:
        return field_names(self.records.dtype)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.records[name]

    def __getattr__(self, name: str) -> np.ndarray:
        recs = self.__dict__.get("records")
        if recs is not None and name in recs.dtype.names:
            return recs[name]
        raise AttributeError(name)

    def __iter__(self) -> Iterator[str]:
        return iter(field_names(self.records.dtype))


class CycleLogError(HilError, ValueError):
    """A file that is not a readable cycle log (missing, not a regular file, not this format, a
    corrupt header); the message names the file and what is wrong. The reader raises nothing else."""


# Bounds on what a header may declare (a hostile file must not make the reader allocate at will).
MAX_JOINTS = 64
_MSGPACK_ERRORS = (ValueError, TypeError, msgpack.UnpackException, msgpack.ExtraData)  # ValueError
# covers msgpack's FormatError, StackError and UnicodeDecodeError; TypeError an unhashable map key.
_BIN_TAGS = {0xC4: 1, 0xC5: 2, 0xC6: 4}  # msgpack bin8/16/32: bytes of the length field


def _unpack_one(buf: Any, off: int) -> tuple[Any, int] | None:
    """Unpack one msgpack object at ``off``; None if the buffer ends inside it (torn).

    Raises the msgpack/codec error of a malformed object (the caller turns it into corruption)."""
    size = len(buf)
    step = 4096
    while True:
        end = min(size, off + step)
        u = msgpack.Unpacker(raw=False, strict_map_key=False, max_buffer_size=max(end - off, 1))
        u.feed(buf[off:end])
        try:
            obj = u.unpack()
            return obj, off + u.tell()
        except msgpack.OutOfData:
            if end >= size:
                return None
            step *= 4


def show_value(value: Any) -> str:
    """A short one-line repr of a value read from a file (which may be huge or deeply nested)."""
    try:
        text = repr(value)
    except RecursionError:
        text = f"<a deeply nested {type(value).__name__}>"
    return text if len(text) <= 60 else text[:57] + "..."


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


READ_VERSIONS = (1, VERSION)


@functools.lru_cache(maxsize=2 * MAX_JOINTS)
def _layout(n_joints: int, version: int = VERSION) -> tuple[np.dtype, list[list]]:
    """record_dtype(n, version) and its header form, computed once (callers do not mutate)."""
    dt = record_dtype(n_joints, version)
    return dt, _descr_to_lists(dt)


def _check_header(path: Any, header: Any) -> np.dtype:
    """The record dtype a header declares, which must be its version's layout."""
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise CycleLogError(f"{path}: not a {FORMAT} file (bad or torn header)")
    version = header.get("version")
    if not (type(version) is int and version in READ_VERSIONS):
        raise CycleLogError(
            f"{path}: header version = {show_value(version)}; this hil reads versions "
            + " and ".join(map(str, READ_VERSIONS))
        )
    n = header.get("n_joints")
    if not (isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= MAX_JOINTS):
        raise CycleLogError(
            f"{path}: header n_joints = {show_value(n)}; expected an integer in 1..{MAX_JOINTS}"
        )
    if not isinstance(header.get("metadata", {}), dict):
        raise CycleLogError(f"{path}: header metadata is a {type(header['metadata']).__name__}, not a map")
    expected, descr = _layout(n, version)
    if header.get("dtype") != descr:
        raise CycleLogError(
            f"{path}: header dtype is not the record layout of format version {version} for {n} joints"
        )
    return expected


def _upgrade(records: np.ndarray, n_joints: int) -> np.ndarray:
    """Version-1 records in this version's dtype: every field copied, al_state and al_status_code 0
    (version 1 did not record them: "not known")."""
    out = np.zeros(len(records), dtype=record_dtype(n_joints))
    for name in field_names(records.dtype):
        out[name] = records[name]
    return out


def _valid_footer(obj: Any) -> bool:
    return (
        isinstance(obj, dict)
        and obj.get("end") is True
        and _is_count(obj.get("records"))
        and _is_count(obj.get("dropped", 0))
    )


def read_cycle_log(path: str | os.PathLike) -> CycleLog:
    """Read a cycle log. A torn tail (the writer killed mid-write) keeps every whole record before
    the tear; a torn or corrupt tail is flagged (``truncated``). Raises only :class:`CycleLogError`."""
    try:
        st = os.stat(path)
    except (OSError, ValueError) as error:  # ValueError: a NUL byte in the path
        raise CycleLogError(f"{path}: cannot read: {getattr(error, 'strerror', None) or error}") from None
    if not stat.S_ISREG(st.st_mode):
        raise CycleLogError(f"{path}: not a regular file (a cycle log is a file written by hil run)")
    if st.st_size == 0:
        raise CycleLogError(f"{path}: empty file, not a cycle log")
    try:
        with open(path, "rb") as f:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError) as error:
        raise CycleLogError(f"{path}: cannot read: {getattr(error, 'strerror', None) or error}") from None
    try:
        return _parse(path, mm)
    finally:
        mm.close()


def _parse(path: Any, mm: mmap.mmap) -> CycleLog:
    size = len(mm)
    try:
        got = _unpack_one(mm, 0)
    except _MSGPACK_ERRORS:
        got = None
    if got is None:
        raise CycleLogError(f"{path}: not a {FORMAT} file (bad or torn header)")
    header, off = got
    dt = _check_header(path, header)
    isz = dt.itemsize
    parts: list[np.ndarray] = []
    footer: dict | None = None
    truncated = False
    while off < size:
        if footer is not None:  # the writer writes nothing after its footer
            truncated = True
            break
        tag = mm[off]
        if tag in _BIN_TAGS:  # a chunk of records
            start = off + 1 + _BIN_TAGS[tag]
            if start > size:  # torn inside the chunk header
                truncated = True
                break
            n = int.from_bytes(mm[off + 1 : start], "big")
            if n % isz:  # a length no writer produces: corrupt from here
                truncated = True
                break
            whole = min(n, (size - start) // isz * isz)  # torn chunk: its whole records count
            if whole:
                parts.append(np.frombuffer(mm, dtype=dt, count=whole // isz, offset=start))
            if whole < n:
                truncated = True
                break
            off = start + n
            continue
        try:  # the footer, or something no writer writes
            got = _unpack_one(mm, off)
        except _MSGPACK_ERRORS:
            got = None
        if got is None or not _valid_footer(got[0]):
            truncated = True
            break
        footer, off = got
    n_chunks = len(parts)
    if len(parts) == 1:
        records = parts[0].copy()  # out of the mmap
    else:
        records = np.concatenate(parts) if parts else np.zeros(0, dtype=dt)  # copies out of the mmap
    del parts  # release the mmap's exports before it is closed
    if header["version"] != VERSION:
        records = _upgrade(records, int(header["n_joints"]))
    return CycleLog(header, records, truncated, footer, n_chunks, path)


if __name__ == "__main__":
    raise SystemExit(_cli())
