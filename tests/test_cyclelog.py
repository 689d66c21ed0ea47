from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from hil.cyclelog import (
    CycleLogError,
    CycleLogWriter,
    ShmRing,
    encode_chunk,
    encode_header,
    read_cycle_log,
    record_dtype,
    write_cycle_log,
)

N_J = 6


def random_records(n: int, n_joints: int = N_J, seed: int = 0) -> np.ndarray:
    """Records with every byte random (also exercises every field)."""
    dt = record_dtype(n_joints)
    raw = np.random.default_rng(seed).integers(0, 256, size=n * dt.itemsize, dtype=np.uint8)
    recs = raw.view(dt).copy()
    recs["t_s"] = np.arange(n) * 1e-3  # keep floats finite for readable failures
    recs["cycle"] = np.arange(n)
    return recs


def v1_dtype(n_joints: int) -> np.dtype:
    """The record of format version 1, as hil wrote it before the AL fields (507 B for 6 joints)."""
    j = (n_joints,)
    f8 = [(k, "<f8", j) for k in ("q", "qd", "q_d", "qd_d", "qdd_d", "tau_cmd", "d_hat")]
    pdo = [("controlword", "<u2", j), ("target_torque", "<i2", j), ("statusword", "<u2", j)]
    pdo += [("position_counts", "<i4", j), ("velocity_counts", "<i4", j), ("torque_actual", "<i2", j)]
    pdo += [("error_code", "<u2", j)]
    timing = [(k, "<i8") for k in ("lateness_ns", "read_ns", "compute_ns", "write_ns", "cycle_ns")]
    tail = [("overrun", "u1"), ("skipped", "<i4"), ("frames_missed", "<u2")]
    return np.dtype([("t_s", "<f8"), ("cycle", "<i8"), *f8, *pdo, *timing, *tail])


def descr_lists(dt: np.dtype) -> list[list]:
    """A dtype as a header's "dtype" holds it: [name, type(, shape)] per field."""
    return [[d[0], d[1], list(d[2])] if len(d) > 2 else [d[0], d[1]] for d in dt.descr]


def write_v1_log(path: Path, records: np.ndarray, metadata: dict) -> None:
    """A version-1 log as the version-1 writer wrote it: header, one chunk, footer."""
    n = int(records.dtype["q"].shape[0])
    header = {"format": "hil-cyclelog", "version": 1, "dtype": descr_lists(records.dtype), "n_joints": n}
    footer = {"end": True, "records": len(records), "dropped": 0, "max_chunk_records": len(records)}
    path.write_bytes(
        msgpack.packb({**header, "metadata": metadata}, use_bin_type=True)
        + encode_chunk(records)
        + msgpack.packb({**footer, "reason": "close"})
    )


def test_a_version_1_log_is_read_with_the_al_fields_not_known(tmp_path: Path) -> None:
    assert v1_dtype(6).itemsize == 507
    raw = np.random.default_rng(1).integers(0, 256, size=40 * v1_dtype(3).itemsize, dtype=np.uint8)
    old = raw.view(v1_dtype(3)).copy()
    path = tmp_path / "v1.cyclelog"
    write_v1_log(path, old, {"scenario": "old"})
    log = read_cycle_log(path)
    assert log.records.dtype == record_dtype(3) and len(log) == 40
    assert log.complete and not log.truncated and log.header["version"] == 1
    assert log.metadata == {"scenario": "old"}
    for name in old.dtype.names:
        assert log[name].tobytes() == old[name].tobytes(), name
    assert not log["al_state"].any() and not log["al_status_code"].any()  # not recorded: 0


def shm_names() -> set[str]:
    return {n for n in os.listdir("/dev/shm") if n.startswith("psm_")}


def test_record_dtype_layout() -> None:
    dt = record_dtype(6)
    assert dt.itemsize == 525 and not dt.isalignedstruct  # 507 of version 1 + 6 × (u1 + u2) AL fields
    assert dt["al_state"] == np.dtype(("u1", (6,))) and dt["al_status_code"] == np.dtype(("<u2", (6,)))
    assert dt.names[:2] == ("t_s", "cycle") and dt.names[-3:] == ("overrun", "skipped", "frames_missed")
    assert dt["q"] == np.dtype(("<f8", (6,))) and dt["d_hat"].shape == (6,)
    assert dt["target_torque"].base == np.dtype("<i2")
    assert dt["position_counts"].base == np.dtype("<i4")
    assert dt["statusword"].base == np.dtype("<u2") and dt["error_code"].base == np.dtype("<u2")
    for k in ("lateness_ns", "read_ns", "compute_ns", "write_ns", "cycle_ns"):
        assert dt[k] == np.dtype("<i8")
    assert dt["overrun"] == np.dtype("u1") and dt["skipped"] == np.dtype("<i4")


def test_round_trip_multiple_chunks(tmp_path: Path) -> None:
    src = random_records(2500, n_joints=3)
    path = tmp_path / "rt.cyclelog"
    meta = {"scenario": "default", "gains": [1.0, 2.5], "nested": {"a": 1}}
    with CycleLogWriter(path, 3, meta, flush_interval_s=0.005) as w:
        assert w._ring.name not in shm_names()  # name dropped once both sides mapped it
        for i in range(len(src)):
            w.record[...] = src[i]
            assert w.push()
            if i % 500 == 499:
                time.sleep(0.03)  # let the writer flush -> several chunks
        assert w.dropped == 0 and w.pushed == 2500
    log = read_cycle_log(path)
    assert log.records.tobytes() == src.tobytes()
    assert log.metadata == meta and log.n_joints == 3
    assert not log.truncated and log.complete and log.dropped == 0
    assert log.footer["records"] == 2500 and log.footer["reason"] == "close"
    assert log.chunks >= 2  # flushed while running, not only at close
    assert log["q"].shape == (2500, 3) and log.q is not None
    assert np.array_equal(log.statusword, src["statusword"])
    assert log["statusword"].dtype == np.dtype("<u2")
    assert len(log) == 2500 and "tau_cmd" in log.fields


def test_fields_views_and_no_allocation_growth(tmp_path: Path) -> None:
    # capacity > pushes: 10 000 back-to-back pushes take ~5 ms, less than one flush interval
    with CycleLogWriter(tmp_path / "v.cyclelog", N_J, {}, capacity=16_384) as w:
        q, cyc, late, over = (w.fields[k] for k in ("q", "cycle", "lateness_ns", "overrun"))
        x = np.linspace(0, 1, N_J)
        for _ in range(100):  # warm up
            w.push()
        b0 = sys.getallocatedblocks()
        for k in range(10_000):
            q[:] = x
            cyc[...] = k
            late[...] = 123
            over[...] = 0
            w.push()
        grown = sys.getallocatedblocks() - b0
        assert grown < 50
        assert w.dropped == 0
    log = read_cycle_log(tmp_path / "v.cyclelog")
    assert np.array_equal(log.cycle[100:], np.arange(10_000))
    assert np.allclose(log.q[-1], x) and np.all(log.lateness_ns[100:] == 123)


def test_deterministic_bytes(tmp_path: Path) -> None:
    src = random_records(1000, seed=3)
    files = []
    for i, meta in enumerate(({"run": 1}, {"run": 1}, {"run": 2, "started": "now"})):
        p = tmp_path / f"d{i}.cyclelog"
        # long flush interval: everything goes out as one chunk at close
        with CycleLogWriter(p, N_J, meta, flush_interval_s=30.0) as w:
            for r in src:
                w.record[...] = r
                w.push()
        files.append(p.read_bytes())
    assert files[0] == files[1]
    h0 = len(encode_header(N_J, {"run": 1}))
    h2 = len(encode_header(N_J, {"run": 2, "started": "now"}))
    assert files[0][h0:] == files[2][h2:]  # only the header metadata differs
    # different chunking -> same record payload
    p = tmp_path / "offline.cyclelog"
    write_cycle_log(p, src, {"run": 1}, chunk_records=64)
    ref = read_cycle_log(tmp_path / "d0.cyclelog")
    assert read_cycle_log(p).records.tobytes() == ref.records.tobytes()


def _strip_footer(data: bytes) -> bytes:
    u = msgpack.Unpacker()
    u.feed(data)
    offs = []
    for _ in u:
        offs.append(u.tell())
    return data[: offs[-2]]  # up to the end of the last chunk


def test_torn_last_chunk(tmp_path: Path) -> None:
    src = random_records(1000)
    full = tmp_path / "full.cyclelog"
    write_cycle_log(full, src, {"x": 1}, chunk_records=100)
    body = _strip_footer(full.read_bytes())
    isz = src.dtype.itemsize
    chunk = 5 + 100 * isz
    cases = {  # cut → whole records left of the last chunk
        "mid-chunk": (body[: -chunk // 2], (chunk - chunk // 2 - 5) // isz),
        "in-chunk-header": (body[: -chunk + 3], 0),
        "header-only": (body[: -chunk + 5], 0),
        "one-byte-short": (body[:-1], 99),
    }
    for name, (data, kept) in cases.items():
        p = tmp_path / f"{name}.cyclelog"
        p.write_bytes(data)
        log = read_cycle_log(p)
        assert log.truncated, name
        assert len(log) == 900 + kept, name
        assert log.records.tobytes() == src[: 900 + kept].tobytes(), name
        assert log.footer is None
    # killed between chunks: clean cut, not truncated, but no footer
    p = tmp_path / "cut.cyclelog"
    p.write_bytes(body)
    log = read_cycle_log(p)
    assert not log.truncated and not log.complete and len(log) == 1000
    # torn footer: records intact, flagged
    p.write_bytes(full.read_bytes()[:-3])
    log = read_cycle_log(p)
    assert log.truncated and len(log) == 1000 and log.footer is None
    # chunk length not a multiple of the record size -> corrupt tail skipped
    bad = body + b"\xc6" + (7).to_bytes(4, "big") + b"\0" * 7
    p.write_bytes(bad)
    log = read_cycle_log(p)
    assert log.truncated and len(log) == 1000
    # not a cycle log
    p.write_bytes(msgpack.packb({"format": "other"}))
    with pytest.raises(CycleLogError):
        read_cycle_log(p)


def test_a_tear_anywhere_keeps_every_whole_record_before_it(tmp_path: Path) -> None:
    """The writer killed mid-writev leaves a prefix of the file: every record wholly inside the
    prefix is read back, exactly, wherever the cut falls (chunks of 30 records, as a 10 ms flush
    at 1 kHz with a stall writes them)."""
    src = random_records(95, n_joints=2, seed=4)
    full = tmp_path / "full.cyclelog"
    write_cycle_log(full, src, {}, chunk_records=30)
    data = full.read_bytes()
    header_len = len(encode_header(2, {}))
    isz = src.dtype.itemsize
    p = tmp_path / "cut.cyclelog"
    for cut in range(header_len, len(data) + 1, 23):
        p.write_bytes(data[:cut])
        log = read_cycle_log(p)
        chunks_before, into = divmod(cut - header_len, 5 + 30 * isz)
        whole = min(95, chunks_before * 30 + max(0, into - 5) // isz)
        assert len(log) == whole, cut
        assert log.records.tobytes() == src[:whole].tobytes(), cut


def _header(**changes) -> dict:
    """A 2-joint header with keys replaced (or dropped)."""
    header = msgpack.unpackb(encode_header(2, {"controller": "idc"}))
    for key, value in changes.items():
        if value is _DROP:
            del header[key]
        else:
            header[key] = value
    return header


_DROP = object()
_ONE = encode_chunk(random_records(1, n_joints=2))
HOSTILE_HEADERS = {  # name → file bytes whose header is unusable
    "empty": b"",
    "garbage": b"\x00\x01garbage",
    "nil": msgpack.packb(None),
    "a list": msgpack.packb([1, 2, 3]),
    "other format": msgpack.packb({"format": "other"}),
    "version 3": msgpack.packb(_header(version=3)),
    "version 1 with the version 2 layout": msgpack.packb(_header(version=1)),
    "version 2 with the version 1 layout": msgpack.packb(_header(dtype=descr_lists(v1_dtype(2)))),
    "version as text": msgpack.packb(_header(version="1")),
    "no n_joints": msgpack.packb(_header(n_joints=_DROP)),
    "n_joints as text": msgpack.packb(_header(n_joints="2")),
    "n_joints true": msgpack.packb(_header(n_joints=True)),
    "n_joints zero": msgpack.packb(_header(n_joints=0)),
    "n_joints a million": msgpack.packb(_header(n_joints=10**6)),
    "no dtype": msgpack.packb(_header(dtype=_DROP)),
    "dtype of objects": msgpack.packb(_header(dtype=[["q", "O"]])),
    "dtype a number": msgpack.packb(_header(dtype=7)),
    "dtype of 3 joints": msgpack.packb(_header(dtype=msgpack.unpackb(encode_header(3))["dtype"])),
    "metadata a list": msgpack.packb(_header(metadata=[1])),
    "unhashable map key": b"\x81\x91\x01\x01",  # {[1]: 1}
    "invalid utf-8": b"\x81\xa6format\xa2\xff\xfe",
    "deeply nested": b"\x91" * 100_000 + b"\xc0",
}


@pytest.mark.parametrize("name", sorted(HOSTILE_HEADERS))
def test_hostile_header_raises_cycle_log_error(tmp_path: Path, name: str) -> None:
    p = tmp_path / "hostile.cyclelog"
    p.write_bytes(HOSTILE_HEADERS[name] + _ONE)
    with pytest.raises(CycleLogError) as caught:
        read_cycle_log(p)
    message = str(caught.value)
    assert str(p) in message and "\n" not in message and len(message) < 300


def test_missing_file_directory_and_fifo_are_cycle_log_errors(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for path, words in (
        (tmp_path / "missing.cyclelog", "No such file"),
        (tmp_path, "not a regular file"),
        (fifo, "not a regular file"),  # open() would block on it
        (str(tmp_path / "nul\0byte"), "cannot read"),
    ):
        with pytest.raises(CycleLogError, match=words):
            read_cycle_log(path)


@pytest.mark.parametrize(
    "tail",
    [
        msgpack.packb({"end": True, "records": 1, "dropped": "x"}),  # footer with a bad count
        msgpack.packb({"end": True, "records": -1, "dropped": 0}),
        msgpack.packb({"end": 1, "records": 1, "dropped": 0}),
        msgpack.packb([1, 2]),  # an object no writer writes
        b"\x81\x91\x01\x01",  # unhashable key
        b"\xc1",  # a byte msgpack never uses
        msgpack.packb({"end": True, "records": 1, "dropped": 0}) + _ONE,  # data after the footer
    ],
    ids=[
        "bad dropped",
        "negative records",
        "end not true",
        "a list",
        "unhashable key",
        "0xc1",
        "after footer",
    ],
)
def test_hostile_tail_keeps_the_records_and_flags_truncation(tmp_path: Path, tail: bytes) -> None:
    p = tmp_path / "tail.cyclelog"
    p.write_bytes(encode_header(2) + _ONE + tail)
    log = read_cycle_log(p)
    assert log.truncated and len(log) == 1
    assert log.dropped in (None, 0)


def test_ring_drops_when_consumer_stalls() -> None:
    dt = record_dtype(2)
    ring = ShmRing(dt, capacity=8)
    try:
        rec = np.zeros((), dt)
        ok = []
        for k in range(20):
            rec["cycle"] = k
            ok.append(ring.push(rec))
        assert ok == [True] * 8 + [False] * 12
        assert ring.dropped == 12 and ring.pushed == 8
        n, parts = ring.pending_views()
        data = b"".join(bytes(p) for p in parts)
        for p in parts:
            p.release()
        assert n == 8 and np.array_equal(np.frombuffer(data, dt)["cycle"], np.arange(8))
        ring.commit(5)  # consumer frees 5 slots
        assert [ring.push(rec) for _ in range(6)] == [True] * 5 + [False]
        n, parts = ring.pending_views()  # wraps around: two views
        assert n == 8 and len(parts) == 2
        for p in parts:
            p.release()
        assert ring.dropped == 13
    finally:
        ring.close(unlink=True)


def test_ring_gives_back_its_last_records_across_the_wrap() -> None:
    """ShmRing.last: what an error message looks back at (hil/cyclic.py), read or not."""
    dt = record_dtype(2)
    ring = ShmRing(dt, capacity=8)
    try:
        assert ring.last(3).size == 0
        rec = np.zeros((), dt)
        for k in range(11):  # the consumer frees slots as it goes, so the ring wraps
            rec["cycle"] = k
            assert ring.push(rec)
            ring.commit(1)
        assert ring.last(3)["cycle"].tolist() == [8, 9, 10]
        assert ring.last(100)["cycle"].tolist() == list(range(3, 11))  # at most the capacity
    finally:
        ring.close(unlink=True)


def test_dropped_counted_with_stalled_writer_process(tmp_path: Path) -> None:
    path = tmp_path / "stall.cyclelog"
    with CycleLogWriter(path, N_J, {}, flush_interval_s=0.005, capacity=64) as w:
        cyc = w.fields["cycle"]
        os.kill(w.writer_pid, signal.SIGSTOP)  # writer stalled
        try:
            time.sleep(0.02)
            t0 = time.perf_counter()
            res = []
            for k in range(200):
                cyc[...] = k
                res.append(w.push())
            assert time.perf_counter() - t0 < 0.5  # never blocked
        finally:
            os.kill(w.writer_pid, signal.SIGCONT)
        assert sum(res) <= 64 and w.dropped == 200 - sum(res) >= 136
        assert w.backlog() >= 0
        dropped = w.dropped
    log = read_cycle_log(path)
    assert log.dropped == dropped and len(log) == 200 - dropped
    assert np.array_equal(log.cycle, np.arange(len(log)))  # the first ones got in


def test_writer_killed_parent_finishes_file(tmp_path: Path) -> None:
    path = tmp_path / "fb.cyclelog"
    with CycleLogWriter(path, N_J, {}, flush_interval_s=0.005) as w:
        cyc = w.fields["cycle"]
        for k in range(300):
            cyc[...] = k
            w.push()
        time.sleep(0.05)
        os.kill(w.writer_pid, signal.SIGKILL)
        time.sleep(0.05)
        assert not w.writer_alive()
        for k in range(300, 500):
            cyc[...] = k
            w.push()
    assert w.footer_reason == "fallback"
    log = read_cycle_log(path)
    assert log.complete and not log.truncated and log.footer["reason"] == "fallback"
    assert np.array_equal(log.cycle, np.arange(500))


# --- SIGKILL of a logging process -----------------------------------------------------------

CHILD = textwrap.dedent("""
    import os, sys, time
    from hil.clock import DeadlineClock
    from hil.cyclelog import CycleLogWriter
    w = CycleLogWriter(sys.argv[1], 6, {"child": True}, flush_interval_s=float(sys.argv[2]))
    print("ready", w.writer_pid, flush=True)
    cyc, t = w.fields["cycle"], w.fields["t_s"]
    clk = DeadlineClock(1_000_000, spin_ns=0)
    clk.start()
    k = 0
    while True:
        clk.wait()
        cyc[...] = k
        t[...] = time.monotonic_ns() * 1e-9      # push time, to measure the lost window
        w.push()
        k += 1
        print(k, flush=True)                     # k records pushed so far
""")


class Child:
    def __init__(self, path: Path, flush_s: float) -> None:
        self.p = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(path), str(flush_s)],
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self.th = threading.Thread(target=self._read, daemon=True)
        self.th.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:  # EOF when every holder of the pipe exits
            self.lines.append(line.strip())

    def wait_pushed(self, n: int, timeout: float = 30.0) -> None:
        t_end = time.monotonic() + timeout
        while self.pushed() < n:
            assert self.p.poll() is None, "child died"
            assert time.monotonic() < t_end, "child too slow"
            time.sleep(0.01)

    def pushed(self) -> int:
        nums = [int(x) for x in self.lines[-3:] if x.isdigit()]
        return max(nums, default=0)


@pytest.mark.parametrize("flush_s", [0.01])
def test_sigkill_loop_process_loses_nothing(tmp_path: Path, flush_s: float) -> None:
    path = tmp_path / "k1.cyclelog"
    c = Child(path, flush_s)
    c.wait_pushed(300)
    os.kill(c.p.pid, signal.SIGKILL)  # only the loop; the writer survives
    c.p.wait(10)
    c.th.join(10)  # writer exited too (it held stdout)
    assert not c.th.is_alive()
    reported = c.pushed()
    log = read_cycle_log(path)
    assert log.complete and log.footer["reason"] == "parent-exit" and not log.truncated
    assert np.array_equal(log.cycle, np.arange(len(log)))
    # every reported push is in the file (+1: killed between push and print)
    assert reported <= len(log) <= reported + 1


@pytest.mark.parametrize("flush_s", [0.01])
def test_sigkill_process_group_loss_bounded(tmp_path: Path, flush_s: float) -> None:
    """Loop and writer killed together: loss <= flush interval + drain latency.

    Stated bound ≈ 10-15 ms at 10 ms flush; asserted with a 25 ms scheduling margin for this
    shared VM (35 ms / 35 records at 1 kHz)."""
    path = tmp_path / "k2.cyclelog"
    c = Child(path, flush_s)
    c.wait_pushed(400)
    t_kill = time.monotonic_ns()
    os.killpg(c.p.pid, signal.SIGKILL)  # loop + writer
    c.p.wait(10)
    c.th.join(10)
    reported = c.pushed()
    log = read_cycle_log(path)
    assert not log.complete
    n = len(log)
    assert n > 0 and np.array_equal(log.cycle, np.arange(n))
    assert n <= reported + 1
    lost_ms = (t_kill * 1e-9 - log.t_s[-1]) * 1e3  # pushes after the last saved one
    lost_records = reported - n
    print(f"lost {lost_records} records, {lost_ms:.1f} ms window, truncated={log.truncated}")
    margin_s = 0.025
    assert lost_ms <= (flush_s + margin_s) * 1e3
    assert lost_records <= (flush_s + margin_s) * 1000 + 1
