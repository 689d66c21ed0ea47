"""LRW round-trip bench: the master side (pysoem through EthercatLink) at 1 kHz on absolute
deadlines against whatever serves the other end of `ifname` (the emulator on a veth peer).

    bench_lrw("hilm0", n_drives=6, seconds=10)       # emulator already serving the peer
    bench_veth(n_drives=6, seconds=10, clock="lockstep")  # creates veth + server, root only

Round trip = from send_processdata() to the end of receive_processdata(), in µs (the frame on the
wire and in the slaves, as the echo below); the exchange = the same with the process image packed
and unpacked on the master (EthercatLink.exchange), reported beside it. Overrun = a cycle whose
exchange ended after the next 1 ms deadline (the next exchange then goes at once, late, for the last
deadline passed; the ones before it are skipped: hil/clock.py).

The floor, in the same run and over the same veth pair once the emulator has stopped: a bare
echo process (raw socket, the frame sent straight back) at the emulator's priority, and on the
master side a raw socket sending a frame of the LRW's length on the same 1 kHz pacing
(bench_echo). result["rtt_over_echo_p50"] / ["rtt_over_echo_p99"] are the ratios. In real time the
server polls in a window around the next frame (server.REALTIME_SPIN_US); the same echo polling in
the same window is measured too (result["echo_spinning"], ratios "rtt_over_spinning_echo_*"). And
the LRW's own master against that echo, its link still open when the emulator stops
(bench_master_echo: result["master_echo"], ratios "rtt_over_master_echo_*"). Beside the round
trips, what each far end takes from a frame read to its reply ready to send (server.AnswerTimes:
result["server"]["answer_p50_us"], the echoes' "answer_p50_us").
"""

from __future__ import annotations

import contextlib
import os
import time

import numpy as np

from hil.clock import DeadlineClock
from transport import cia402, pdo

FRMW_BYTES = 10 + 8 + 2  # datagram header, the 64-bit system time, working counter


def _paced(seconds: float, period_s: float, exchange) -> tuple[np.ndarray, np.ndarray, int, int]:
    """exchange() on hil run's clock (hil/clock.py: absolute 1/period deadlines, sleep, then spin the
    last 100 µs; after a late exchange the next goes at once for the last deadline passed). An
    exchange may return a correction of the next deadline, ns (a DC bus's SYNC0 phase:
    DcPhaseServo.update, as hil run's loop follows it).
    → (round trips µs, wake lateness µs, overruns, skipped)."""
    n_max = int(seconds / period_s) + 1
    rtt = np.empty(n_max)
    lateness = np.empty(n_max)
    overruns = count = 0
    clock = DeadlineClock(int(period_s * 1e9), spin_ns=100_000)
    end = time.monotonic_ns() + int(seconds * 1e9)
    clock.start()
    while count < n_max and time.monotonic_ns() < end:
        info = clock.wait()
        correction_ns = exchange()
        done = time.monotonic_ns()
        rtt[count] = (done - info.woke_ns) / 1e3
        lateness[count] = info.lateness_ns / 1e3
        count += 1
        if correction_ns:
            clock.adjust(correction_ns)
        overruns += done > clock.next_deadline_ns
    return rtt[:count], lateness[:count], overruns, clock.skipped_total


def _rt_section(rt_priority: int | None):
    """SCHED_FIFO for the measuring thread while the bench runs (root), undone after."""

    @contextlib.contextmanager
    def section():
        if rt_priority is None:
            yield
            return
        from hilbase.rt import prepare_realtime, restore

        prepare_realtime(priority=rt_priority)
        try:
            yield
        finally:
            restore()
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    return section()


def echo_server_main(
    ifname: str,
    stop_event,
    ready_event,
    rt_priority: int | None,
    spin_us: float = 0.0,
    period_s: float = 0.001,
    result_pipe=None,
) -> None:
    """The floor's far end: every EtherCAT frame on `ifname` goes straight back (reply MAC).
    `spin_us`: poll in a window this wide around the next frame, as the emulator's server does.
    Its answer times (server.AnswerTimes.summary) go to `result_pipe` when stopped."""
    from drive_emulator.ethercat.frame import REPLY_SRC_MAC
    from drive_emulator.ethercat.server import AnswerTimes, FrameWait, open_socket
    from hilbase.rt import prepare_realtime

    sock = open_socket(ifname)
    frames = FrameWait(sock, spin_us * 1e-6)
    prepare_realtime(priority=rt_priority)
    buf = bytearray(9216)
    view = memoryview(buf)
    answer_times = AnswerTimes()
    ready_event.set()
    while not stop_event.is_set():
        if not frames.wait(0.05):
            continue
        try:
            n = sock.recv_into(buf)
        except BlockingIOError:
            continue
        read_ns = time.perf_counter_ns()
        arrival_s = time.monotonic()
        buf[6:12] = REPLY_SRC_MAC
        answer_times.record(time.perf_counter_ns() - read_ns)
        sock.send(view[:n])
        frames.expect(arrival_s + period_s)
    sock.close()
    if result_pipe is not None:
        result_pipe.send(answer_times.summary())


def bench_echo(
    master_if: str,
    frame_bytes: int,
    seconds: float,
    period_s: float = 0.001,
    rt_priority: int | None = None,
    timeout_s: float = 0.02,
) -> dict:
    """Round trip of a `frame_bytes` EtherCAT frame from a raw socket on `master_if` to whatever
    echoes it on the peer (echo_server_main), paced as bench_lrw."""
    import select
    import socket

    from drive_emulator.ethercat import frame as fr

    header = 14 + 2 + 10 + 2  # Ethernet, EtherCAT header, datagram header, working counter
    request = fr.build_frame([(fr.Cmd.LRW, 0x80, 0, 0, bytes(max(1, frame_bytes - header)))])
    sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(fr.ETHERTYPE_ECAT))
    sock.bind((master_if, fr.ETHERTYPE_ECAT))
    sock.setblocking(False)
    lost = 0
    buf = bytearray(9216)

    def exchange():
        nonlocal lost
        sock.send(request)
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            if not select.select([sock], [], [], left)[0]:
                break
            try:
                n, address = sock.recvfrom_into(buf)
            except BlockingIOError:
                continue
            if address[2] != socket.PACKET_OUTGOING and buf[6:12] == fr.REPLY_SRC_MAC and n >= len(request):
                return
        lost += 1

    try:
        with _rt_section(rt_priority):
            rtt, _lateness, _overruns, _skipped = _paced(seconds, period_s, exchange)
    finally:
        sock.close()
    return {
        "frame_bytes": len(request),
        "cycles": len(rtt),
        "rtt_p50_us": float(np.percentile(rtt, 50)) if len(rtt) else None,
        "rtt_p99_us": float(np.percentile(rtt, 99)) if len(rtt) else None,
        "rtt_max_us": float(rtt.max()) if len(rtt) else None,
        "lost": lost,
    }


@contextlib.contextmanager
def echo_process(emulator_if: str, rt_priority: int | None, spin_us: float = 0.0):
    """An echo process on `emulator_if` (echo_server_main, spawned like the emulator's server) for
    the with-block; → a dict that gets its answer times once it has stopped."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    stop, ready = ctx.Event(), ctx.Event()
    receiver, sender = ctx.Pipe(duplex=False)
    process = ctx.Process(
        target=echo_server_main,
        name="hil-ethercat-echo",
        daemon=True,
        args=(emulator_if, stop, ready, rt_priority, spin_us, 0.001, sender),
    )
    process.start()
    answers: dict = {}
    try:
        if not ready.wait(30):
            raise RuntimeError(f"echo process did not come up on {emulator_if}")
        yield answers
        stop.set()
        if receiver.poll(5):
            answers.update(receiver.recv())
    finally:
        stop.set()
        process.join(5)
        if process.is_alive():
            process.terminate()


def echo_veth(
    master_if: str,
    emulator_if: str,
    frame_bytes: int,
    seconds: float,
    rt_priority: int | None,
    spin_us: float = 0.0,
):
    """bench_echo against an echo process on `emulator_if`."""
    with echo_process(emulator_if, rt_priority, spin_us) as answers:
        result = bench_echo(
            master_if, frame_bytes, seconds, rt_priority=None if rt_priority is None else rt_priority - 1
        )
    return {**result, **answers}


def bench_master_echo(
    link, emulator_if: str, seconds: float, rt_priority: int | None, spin_us: float
) -> dict:
    """The floor with the master itself: pysoem's LRW (send_processdata to the end of
    receive_processdata, as bench_lrw's round trip) bounced by an echo on `emulator_if` once the
    emulator has stopped, the link still open. The echo's reply is the frame as sent, so its
    working counter is 0: a working-counter miss for pysoem, counted in "lost" only when no frame
    came back (receive_processdata's -1)."""
    master = link.master
    n_max = int(seconds / 0.001) + 1
    frame_us = np.empty(n_max)
    frames = lost = 0

    def exchange():
        nonlocal frames, lost
        sent_ns = time.monotonic_ns()
        master.send_processdata(release_gil=link.release_gil)
        wkc = master.receive_processdata(link.receive_timeout_us, release_gil=link.release_gil)
        if frames < n_max:
            frame_us[frames] = (time.monotonic_ns() - sent_ns) / 1e3
            frames += 1
        lost += wkc < 0

    with echo_process(emulator_if, rt_priority, spin_us) as answers:
        _paced(seconds, 0.001, exchange)
    f = frame_us[:frames]
    return {
        "cycles": frames,
        "rtt_p50_us": float(np.percentile(f, 50)) if frames else None,
        "rtt_p99_us": float(np.percentile(f, 99)) if frames else None,
        "rtt_max_us": float(f.max()) if frames else None,
        "lost": lost,
        "spin_us": spin_us,
        **answers,
    }


def bench_lrw(
    ifname: str,
    n_drives: int,
    seconds: float,
    period_s: float = 0.001,
    rt_priority: int | None = None,
    then=None,
    bus=None,
) -> dict:
    """`rt_priority`: run the measuring thread at SCHED_FIFO (hilbase.rt.prepare_realtime, root).
    `then(link)`: called after the bench with the link still open (bench_master_echo). `bus`: a
    transport.bus.BusDescription for the link to bring up (mapping, DC), as `hil run` does."""
    from hil.cyclic import sync0_servo
    from transport.errors import LinkError
    from transport.ethercat_link import EthercatLink, format_sync_errors

    link = EthercatLink(ifname, n_drives, bus=bus)
    rx = pdo.rx_image(n_drives)
    rx["mode"] = cia402.MODE_CST
    wkc_errors = 0
    n_max = int(seconds / period_s) + 1
    frame_us = np.empty(n_max)
    frame_good = np.zeros(n_max, dtype=bool)  # its working counter as expected
    # when each exchange ended (its answer or its timeout; monotonic): a stall anywhere between two
    # lies between their ends
    ended_ns = np.zeros(n_max, dtype=np.int64)
    frames = 0
    first_error = None  # the cycle of the first working-counter error
    servo = None  # a DC bus: the frames kept on the SYNC0 grid, as hil run keeps them

    def exchange() -> int | None:
        nonlocal wkc_errors, frames, first_error
        good = False
        try:
            link.exchange(rx)
            good = True
        except LinkError:
            wkc_errors += 1
            first_error = frames if first_error is None else first_error
            return None
        finally:
            if frames < n_max:
                frame_us[frames] = link.round_trip_ns / 1e3
                frame_good[frames] = good
                ended_ns[frames] = time.monotonic_ns()
                frames += 1
        return None if servo is None else servo.update(link.dc_time_ns)

    # Real-time set-up first: it takes longer than the drives' 100 ms SM watchdog (gc, mlockall),
    # which runs from the first frame in OP (before, every cycle of the bench was a WKC error).
    with _rt_section(rt_priority):
        link.open()
        try:
            servo = sync0_servo(link, period_s)
            r, lateness, overruns, skipped = _paced(seconds, period_s, exchange)
            sync_errors = link.collect_sync_errors() if link.dc_sync0 else None  # while the ESCs serve
            if then is not None:
                then(link)
        finally:
            link.close()
    count = len(r)
    gap_max_us, gap_before_error_us = _frame_gaps_us(ended_ns[:frames], first_error)
    # The round trip of the cyclic exchange: frames whose working counter was right (a drive out of
    # OP answers another frame, on another path)
    f = frame_us[:frames][frame_good[:frames]]
    frames = f.size
    return {
        "n_drives": n_drives,
        # SOEM's process-data frame: Ethernet and EtherCAT headers, the LRW (header, data, working
        # counter), and with DC the FRMW of the reference clock's time
        "frame_bytes": 14 + 2 + 10 + link.io_map_bytes + 2 + (FRMW_BYTES if link.dc_sync0 else 0),
        "dc_sync0": link.dc_sync0 is not None,
        "cycles": count,
        "seconds": seconds,
        "rtt_p50_us": float(np.percentile(f, 50)) if frames else None,
        "rtt_p99_us": float(np.percentile(f, 99)) if frames else None,
        "rtt_max_us": float(f.max()) if frames else None,
        "exchange_p50_us": float(np.percentile(r, 50)) if count else None,
        "exchange_p99_us": float(np.percentile(r, 99)) if count else None,
        "wake_lateness_p99_us": float(np.percentile(lateness, 99)) if count else None,
        "overruns": overruns,
        "skipped_deadlines": skipped,
        "wkc_errors": wkc_errors,
        "first_wkc_error_cycle": first_error,
        # the longest time between the ends of two exchanges, and the longest in the few up to the first
        # working-counter error: a DC drive leaves OP when outputs miss two SYNC0 events within a
        # few cycles (esc.py), so a bus lost to a stall of the master shows a gap of 2 periods or more
        "frame_gap_max_us": gap_max_us,
        "frame_gap_before_first_error_us": gap_before_error_us,
        # a DC bus: the drives' 0x1C32 counters, read at the end (two SYNC0 events without outputs
        # within a few cycles, a master stall of a millisecond or two, is a sync error: SAFE-OP)
        "sync_errors": None if sync_errors is None else format_sync_errors(sync_errors, every=True),
    }


def _frame_gaps_us(ended_ns: np.ndarray, first_error: int | None) -> tuple[float | None, float | None]:
    """→ (the longest time between the ends of two exchanges, the longest among the few up to the
    first error's (hil.cyclic.CYCLES_BEFORE_SILENCE; None without an error)), µs."""
    from hil.cyclic import CYCLES_BEFORE_SILENCE

    gaps_us = np.diff(ended_ns) / 1e3
    if not gaps_us.size:
        return None, None
    before = None
    if first_error is not None and first_error > 0:
        before = float(gaps_us[max(0, first_error - CYCLES_BEFORE_SILENCE) : first_error].max())
    return float(gaps_us.max()), before


def bench_veth(
    n_drives: int = 6,
    seconds: float = 5.0,
    clock: str = "lockstep",
    rt_priority: int | None = None,
    esi_path=None,
    bus=None,
) -> dict:
    """Create a veth pair and a server process, bench, clean up (root only). `rt_priority`:
    SCHED_FIFO for the server (at this priority) and the master (one below). `esi_path`: the
    emulated ESCs' device description (`hil emulate --esi`); `bus`: the master's bus description
    (bench_lrw), so a DC bus is measured with its FRMW, as `hil run` drives it. Throughout,
    /dev/cpu_dma_latency is held at 0 when permitted, as `hil run`'s loop holds it ([cycle]
    dma_latency): an idle CPU then polls instead of halting, and waking the end that waits for a
    frame costs no exit from the halt (result["cpu_dma_latency_held"])."""
    from hilbase.rt import hold_dma_latency

    dma_fd = hold_dma_latency()
    try:
        result = _bench_veth(n_drives, seconds, clock, rt_priority, esi_path, bus)
    finally:
        if dma_fd is not None:
            os.close(dma_fd)
    result["cpu_dma_latency_held"] = dma_fd is not None
    return result


def _bench_veth(n_drives: int, seconds: float, clock: str, rt_priority: int | None, esi_path, bus) -> dict:
    from drive_emulator.ethercat.server import default_spin_us
    from drive_emulator.ethercat.testing import VethBus

    spin_us = default_spin_us(clock, rt_priority)
    stats: dict = {}
    master_echo: dict = {}

    def floor_with_the_master(link) -> None:
        # The emulator stops; the same master, socket and frame against an echo that polls as the
        # server did: the floor of this very round trip, wake-ups of both ends included.
        stats.update(veth.stop() or {})
        master_echo.update(bench_master_echo(link, veth.emulator_if, seconds, rt_priority, spin_us))

    with VethBus(n_drives=n_drives, clock=clock, rt_priority=rt_priority, esi_path=esi_path) as veth:
        result = bench_lrw(
            veth.master_if,
            n_drives,
            seconds,
            rt_priority=None if rt_priority is None else rt_priority - 1,
            then=floor_with_the_master,
            bus=bus,
        )
        # The floor on the same pair: a frame of the process-data frame's length bounced by a bare
        # echo, as long as the LRW bench.
        lrw_frame_bytes = result["frame_bytes"]
        echo = echo_veth(veth.master_if, veth.emulator_if, lrw_frame_bytes, seconds, rt_priority)
        # The same echo polling in the server's spin window: the floor without the wake-up that the
        # sleeping echo pays and the server (in real time) no longer does.
        spinning = (
            echo_veth(veth.master_if, veth.emulator_if, lrw_frame_bytes, seconds, rt_priority, spin_us)
            if spin_us
            else None
        )
    result["echo"] = echo
    result["rtt_over_echo_p50"] = _ratio(result["rtt_p50_us"], echo["rtt_p50_us"])
    result["rtt_over_echo_p99"] = _ratio(result["rtt_p99_us"], echo["rtt_p99_us"])
    result["spin_us"] = spin_us
    result["echo_spinning"] = spinning
    if spinning is not None:
        result["rtt_over_spinning_echo_p50"] = _ratio(result["rtt_p50_us"], spinning["rtt_p50_us"])
        result["rtt_over_spinning_echo_p99"] = _ratio(result["rtt_p99_us"], spinning["rtt_p99_us"])
    result["master_echo"] = master_echo
    result["rtt_over_master_echo_p50"] = _ratio(result["rtt_p50_us"], master_echo.get("rtt_p50_us"))
    result["rtt_over_master_echo_p99"] = _ratio(result["rtt_p99_us"], master_echo.get("rtt_p99_us"))
    result["clock"] = clock
    result["rt_priority"] = rt_priority
    result["server"] = {
        k: stats.get(k, 0)
        for k in (
            "frames",
            "planned_frames",
            "compiled_replies",  # of the planned frames, those reply_kernel answered
            "malformed",
            "duplicates",
            "plant_steps",
            "skipped_ticks",
            "watchdog_trips",
            "sync0_skipped",  # SYNC0 events the server slept through, summed over the drives
            "cpu_s",  # the server's CPU time over the bus session (bring-up and bench), spin included
            "answer_p50_us",  # from a frame read to its reply ready to send (server.AnswerTimes)
            "answer_p99_us",
        )
    }
    return result


def _ratio(a, b):
    return None if a is None or not b else a / b


def format_result(e: dict) -> str:
    """The one-line report of bench_veth (hil bench --transport ethercat)."""
    line = (
        f"EtherCAT {'LRW + FRMW (DC)' if e.get('dc_sync0') else 'LRW'}, {e['n_drives']} drives on a veth pair, "
        f"clock {e['clock']}: {e['cycles']} cycles, "
        f"round trip p50 {e['rtt_p50_us']:.1f} µs, p99 {e['rtt_p99_us']:.1f} µs, max {e['rtt_max_us']:.0f} µs "
        f"(with the process image packed and unpacked: p50 {e['exchange_p50_us']:.1f} µs, "
        f"p99 {e['exchange_p99_us']:.1f} µs); "
        f"wake lateness p99 {e['wake_lateness_p99_us']:.1f} µs; 1 kHz overruns {e['overruns']} "
        f"({100 * e['overruns'] / max(e['cycles'], 1):.3f} %), skipped {e['skipped_deadlines']}, "
        f"WKC errors {e['wkc_errors']}"
    )
    if e.get("first_wkc_error_cycle") is not None:
        line += f" (the first at cycle {e['first_wkc_error_cycle']}"
        if e.get("frame_gap_before_first_error_us") is not None:
            line += f", after a gap of {e['frame_gap_before_first_error_us']:.0f} µs between two exchanges"
        line += ")"
    if e.get("frame_gap_max_us"):
        line += f"; longest gap between exchanges {e['frame_gap_max_us']:.0f} µs"
    if e.get("sync_errors"):
        line += f"; sync error counters (0x1C32): {e['sync_errors']}"
    floors = (
        (
            "echo",
            f"floor, bare raw-socket echo of the same frame on the same pair ({e.get('frame_bytes', 160)} bytes)",
            "rtt_over_echo",
        ),
        (
            "echo_spinning",
            f"the same echo polling in the server's {e.get('spin_us', 0):.0f} µs spin window",
            "rtt_over_spinning_echo",
        ),
        (
            "master_echo",
            "the LRW's own master (pysoem, its socket and frame) against the echo"
            + (" polling in the same window" if e.get("spin_us") else ""),
            "rtt_over_master_echo",
        ),
    )
    server = e.get("server", {})
    if server.get("answer_p50_us") is not None:
        line += (
            f"\nthe emulated ESCs' answer, from a frame read to its reply ready to send: "
            f"p50 {server['answer_p50_us']:.1f} µs, p99 {server['answer_p99_us']:.1f} µs"
        )
    for key, title, ratio in floors:
        echo = e.get(key)
        if echo and echo.get("rtt_p50_us") is not None:
            line += (
                f"\n{title}: p50 {echo['rtt_p50_us']:.1f} µs, "
                f"p99 {echo['rtt_p99_us']:.1f} µs, max {echo['rtt_max_us']:.0f} µs ({echo['lost']} lost); "
                f"LRW ÷ it: p50 {e[ratio + '_p50']:.2f}×, p99 {e[ratio + '_p99']:.2f}×"
            )
            if echo.get("answer_p50_us") is not None:
                line += f"; its answer p50 {echo['answer_p50_us']:.1f} µs, p99 {echo['answer_p99_us']:.1f} µs"
    return line


if __name__ == "__main__":  # python -m hil.ethercat_bench [seconds] [clock] [rt_priority]
    import json
    import sys

    secs = float(sys.argv[1]) if len(sys.argv) > 1 else 5.0
    clock_arg = sys.argv[2] if len(sys.argv) > 2 else "lockstep"
    prio = int(sys.argv[3]) if len(sys.argv) > 3 else None
    print(json.dumps(bench_veth(6, secs, clock_arg, prio), indent=2))
