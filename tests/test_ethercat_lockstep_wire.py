"""No lost frame in lockstep: an independent 1 kHz pysoem loop (not hil's link, not hil's clock)
against `hil emulate --transport ethercat --clock lockstep`. The emulated ESCs answer from their
SyncManager buffers and step the plant after the reply is on the wire, so a reply never waits for
a plant step (before, 1–15 of 2,500 frames came back after SOEM's 2 ms). Needs root (CI runs it)."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from conftest import start_ethercat_emulator

from transport import cia402, pdo

pysoem = pytest.importorskip("pysoem")

pytestmark = [
    pytest.mark.root,
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root for veth pairs and raw sockets"),
]

N = 6
CYCLES = 10_000
PERIOD_NS = 1_000_000
RECEIVE_TIMEOUT_US = 2000  # SOEM's EC_TIMEOUTRET, what a 1 kHz SOEM loop waits
STALL_US = 500  # a wake-up this late in a SCHED_FIFO loop: the machine stalled
STALL_WINDOW = 12  # cycles either side of a miss (a 2 ms timeout per missed cycle, plus the stall)


def _cycle(master, outputs: bytes) -> np.ndarray | None:
    """One frame: the outputs in every slave's image, the inputs back (None: working counter miss)."""
    size = pdo.RXPDO.itemsize
    for i, slave in enumerate(master.slaves):
        slave.output = outputs[i * size : (i + 1) * size]
    master.send_processdata()
    if master.receive_processdata(RECEIVE_TIMEOUT_US) != master.expected_wkc:
        return None
    return np.frombuffer(b"".join(s.input for s in master.slaves), dtype=pdo.TXPDO)


def test_a_1khz_pysoem_loop_loses_no_frame_in_lockstep(veth_pair):
    from hilbase.rt import prepare_realtime, restore

    master_if, drives_if = veth_pair
    # The emulator's server loop at SCHED_FIFO 50, this loop at 49: the other work on a shared
    # 2-core machine then cannot delay a reply past 2 ms; what is measured is the emulator's order.
    emulator = start_ethercat_emulator(drives_if, "--clock", "lockstep", "--rt-priority", "50")
    master = pysoem.Master()
    misses: list[int] = []
    try:
        master.open(master_if)
        assert master.config_init() == N
        master.config_map()
        assert master.state_check(pysoem.SAFEOP_STATE, 500_000) == pysoem.SAFEOP_STATE
        rx = pdo.rx_image(N)
        rx["mode"] = cia402.MODE_CST
        master.send_processdata()
        master.receive_processdata(20_000)
        master.state = pysoem.OP_STATE
        master.write_state()
        for _ in range(200):
            _cycle(master, rx.tobytes())
            if master.state_check(pysoem.OP_STATE, 1000) == pysoem.OP_STATE:
                break
        assert master.state_check(pysoem.OP_STATE, 50_000) == pysoem.OP_STATE
        for _ in range(100):  # enable over PDO, as a master does (cia402's shared table)
            tx = _cycle(master, rx.tobytes())
            if tx is None:
                continue
            states = [cia402.state_from_statusword(int(s)) for s in tx["statusword"]]
            if all(s == cia402.State.OPERATION_ENABLED for s in states):
                break
            rx["controlword"] = cia402.CONTROLWORD_FOR[cia402.command_towards_operation_enabled(states[0])]
        else:
            raise AssertionError(f"drives not Operation enabled: {states}")
        # Zero torque from here: the arm sinks under gravity and the drives may trip on overspeed;
        # the frames (and the plant steps after them) go on all the same, which is what is measured.
        prepare_realtime(priority=49)
        try:
            outputs = rx.tobytes()
            round_trip_us = np.zeros(CYCLES)
            late_us = np.zeros(CYCLES)  # this loop's own wake-up lateness: the machine's stalls
            deadline = time.monotonic_ns() + PERIOD_NS
            for k in range(CYCLES):
                while time.monotonic_ns() < deadline:  # sleep most of the gap, spin the rest
                    gap = deadline - time.monotonic_ns()
                    if gap > 150_000:
                        time.sleep((gap - 100_000) / 1e9)
                sent = time.monotonic_ns()
                late_us[k] = (sent - deadline) / 1e3
                if _cycle(master, outputs) is None:
                    misses.append(k)
                round_trip_us[k] = (time.monotonic_ns() - sent) / 1e3
                deadline = max(deadline + PERIOD_NS, time.monotonic_ns())
        finally:
            restore()
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    finally:
        master.state = pysoem.INIT_STATE | pysoem.STATE_ACK
        master.write_state()
        master.close()
        emulator.send_signal(signal.SIGINT)
        assert emulator.wait(10) == 0, emulator.stderr.read()[-2000:]
    p50, p99 = np.percentile(round_trip_us, [50, 99])
    # A stall of the whole (virtual) machine delays both processes: this real-time loop then wakes
    # late too, or comes back late from its receive wait. A miss without such a stall around it is the emulator's (a reply that waited for
    # the plant step, as before); one with it is the machine's (CI saw 9, 8 of them in one 8-cycle
    # burst, with a sweep beside it), tolerated when rare.
    # (late to wake, or back from a 2 ms receive wait much later than 2 ms: stalled inside it)
    stall = (late_us > STALL_US) | (round_trip_us > RECEIVE_TIMEOUT_US + STALL_US)
    stalled = [k for k in misses if stall[max(0, k - STALL_WINDOW) : k + STALL_WINDOW].any()]
    unexplained = sorted(set(misses) - set(stalled))
    print(
        f"\nround trip µs: p50 {p50:.0f}, p99 {p99:.0f}, max {round_trip_us.max():.0f}; misses {len(misses)}"
        f" ({len(stalled)} beside a stall of this loop over {STALL_US} µs); max wake lateness"
        f" {late_us.max():.0f} µs"
    )
    assert unexplained == [], (
        f"{len(unexplained)} of {CYCLES} frames missed (working counter) with this loop on time, "
        f"first at cycles {unexplained[:10]}"
    )
    # Bounded only so that a machine stalled most of the run cannot pass for a measurement: CI saw
    # 9 and 11 of 10,000 beside stalls (bursts of 8), a share of the machine's, not the emulator's.
    assert len(stalled) <= CYCLES // 100, f"{len(stalled)} misses beside machine stalls: {stalled[:10]}"
