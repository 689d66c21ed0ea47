"""SYNC0-timed drives in real time, through the unmodified pysoem master: DC drives
(configs/profiles/hil_dc_drive.esi.xml) take their outputs and latch their inputs at their SYNC0
events and supervise them as the EtherCAT Slave Stack Code does (+3 per SYNC0 without fresh
outputs, -1 per good cycle, sync error at 0x10F1:02 = 4 → SAFE-OP + ERROR, AL status 0x001A
"Synchronization error", ETG.1000.6 Table 11). Needs root (CI runs it).

The SYNC0 cycle is 20 ms so that a master in Python, sending in the middle of each cycle, has
±10 ms of slack: a well-fed chain then never misses on a loaded machine, and a starved one misses
because it was starved, not because the machine was slow."""

from __future__ import annotations

import os
import time

import pytest

from drive_emulator.ethercat.testing import DC_DRIVE_ESI, VethBus

pysoem = pytest.importorskip("pysoem")

# Once opt-in: three CI runs failed it, blamed then on this VM's stalls (a well-fed chain missing 1-3
# SYNC0 events, now allowed; an OP request unheeded for 4 s; a sync error). An OP request goes
# unheeded when the bring-up ends before SYNC0 starts: this test's master waited for the start
# (Sync0Master.exchange_at) past the SM watchdog, 8 of 8 runs in 0x001B on 2026-12-25. Since that
# fix, 30 of 30 runs passed (12 with both CPUs kept busy beside them), so CI runs it. The same
# supervision is tested with a fake clock in tests/test_ethercat_units.py.
pytestmark = [
    pytest.mark.root,
    pytest.mark.usefixtures("patient_soem"),
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root for veth pairs and raw sockets"),
]

N = 3
CYCLE_NS = 20_000_000
AL_SYNC_ERROR = 0x001A


# SYNC0 events a well-fed chain may miss in a test: the master's stalls, not the ESCs' (CI saw 1-3)
MISSES_OF_A_STALLING_HOST = 5


def _u(data: bytes) -> int:
    return int.from_bytes(data, "little")


class Sync0Master:
    """pysoem with DC: config_dc, dc_sync(True, CYCLE_NS) on every drive, and process data sent at
    a chosen phase of the SYNC0 cycle, located from the reference clock's time that SOEM's FRMW
    brings back in every process-data frame (master.dc_time)."""

    def __init__(self, bus):
        self.master = pysoem.Master()
        self.master.open(bus.master_if)
        assert self.master.config_init() == N
        assert self.master.config_dc()
        for slave in self.master.slaves:
            slave.dc_sync(True, CYCLE_NS)
        self.master.config_map()
        assert self.master.state_check(pysoem.SAFEOP_STATE, 500_000) == pysoem.SAFEOP_STATE
        self.start_ns = _u(self.master.slaves[0]._fprd(0x0990, 8, 50_000))
        self.exchange()

    def exchange(self) -> int:
        # Taken before the send: on a veth pair the emulator (at a higher priority) may run
        # inside the send call, and the call returns only after it has handled the frame.
        sent_ns = time.monotonic_ns()
        self.master.send_processdata()
        wkc = self.master.receive_processdata(20_000)
        if wkc > 0:  # the system time at the reference clock when the frame passed it, ≈ when sent
            self.system_minus_monotonic_ns = self.master.dc_time - sent_ns
        return wkc

    def exchange_at(self, phase: float) -> int:
        """The next process-data frame at `phase` (0..1) of a SYNC0 cycle."""
        now = time.monotonic_ns() + self.system_minus_monotonic_ns
        target = self.start_ns + int(phase * CYCLE_NS)
        # the next such phase on the SYNC0 grid, extended before its start: SOEM puts the start
        # 100 ms after dc_sync (ethercatdc.c ecx_dcsync0, SyncDelay), 105 ms ahead here at the end
        # of the bring-up, and waiting for it starved the 100 ms SM watchdog in OP (every drive
        # in 0x001B, 8 of 8 runs)
        k = -(-(now - target) // CYCLE_NS)
        due = target + k * CYCLE_NS - self.system_minus_monotonic_ns
        while (gap := due - time.monotonic_ns()) > 0:
            time.sleep(gap / 1e9 if gap > 200_000 else 0)
        return self.exchange()

    def to_op(self) -> None:
        # As SOEM's simple_test: process data flowing, the request repeated until every slave is
        # in OP (once here the first request went unheeded for 50 cycles on a loaded machine).
        # state_check overwrites master.state with the state it reads: set before each write, or
        # the repeats request SAFE-OP.
        for attempt in range(200):
            if attempt % 20 == 0:
                self.master.state = pysoem.OP_STATE
                self.master.write_state()
            self.exchange_at(0.5)
            if self.master.state_check(pysoem.OP_STATE, 1000) == pysoem.OP_STATE:
                return
        self.master.read_state()
        raise AssertionError(f"not OP: {[(s.state, hex(s.al_status)) for s in self.master.slaves]}")

    def counters(self, fed: bool = False) -> list[tuple[int, int, int]]:
        """0x1C32:0B SM event missed, :0C cycle time too small, :20 sync error, per drive (SDO).
        ``fed``: a process-data frame before each read, or the reads themselves (18 mailbox round
        trips, more than a SYNC0 cycle on a slow machine: CI saw it) starve the drives they count."""

        def read(slave, sub: int) -> int:
            if fed:
                self.exchange_at(0.5)
            return _u(slave.sdo_read(0x1C32, sub))

        return [(read(s, 0x0B), read(s, 0x0C), read(s, 0x20)) for s in self.master.slaves]

    def states(self) -> list[tuple[int, int]]:
        self.master.read_state()
        return [(s.state, s.al_status) for s in self.master.slaves]

    def close(self) -> None:
        self.master.state = pysoem.INIT_STATE | pysoem.STATE_ACK
        self.master.write_state()
        self.master.close()


@pytest.fixture
def realtime_master():
    """This process at SCHED_FIFO just below the emulator's server (60): the time-sensitive loops
    here are not preempted by the rest of a shared machine for tens of milliseconds."""
    from hilbase.rt import prepare_realtime, restore

    prepare_realtime(priority=59)
    yield
    restore()
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@pytest.fixture(scope="module")
def dc_realtime_bus():
    with VethBus(n_drives=N, clock="realtime", esi_path=DC_DRIVE_ESI, rt_priority=60) as bus:
        yield bus


def test_a_well_fed_dc_chain_keeps_its_sync_counters_at_zero_and_a_starved_one_ends_in_0x001a(
    dc_realtime_bus, realtime_master
):
    m = Sync0Master(dc_realtime_bus)
    try:
        assert _u(m.master.slaves[0].sdo_read(0x10F1, 2)) == 4  # sync error counter limit
        m.to_op()
        good = sum(m.exchange_at(0.5) == m.master.expected_wkc for _ in range(60))  # 1.2 s
        assert good == 60
        assert m.states() == [(pysoem.OP_STATE, 0)] * N
        # Well fed: in OP, no sync error. A Python master on this VM (stalls of several ms, also
        # idle) misses the odd SYNC0 event; one alone never reaches the limit (+3 -1 ..., 4).
        for missed, too_small, sync_error in m.counters(fed=True):
            assert missed <= MISSES_OF_A_STALLING_HOST and too_small == 0 and sync_error == 0
        # The master stays connected (mailbox, state reads) but sends no process data: two SYNC0
        # events without outputs (+3 +3 >= 4), well inside the 100 ms SM watchdog.
        time.sleep(3 * CYCLE_NS / 1e9)
        assert m.states() == [(pysoem.SAFEOP_STATE | pysoem.STATE_ERROR, AL_SYNC_ERROR)] * N
        assert pysoem.al_status_code_to_string(AL_SYNC_ERROR) == "Synchronization error"
        for missed, too_small, sync_error in m.counters():
            assert missed >= 2 and too_small == 0 and sync_error == 1
    finally:
        m.close()


def test_frames_too_close_to_sync0_count_and_half_the_rate_ends_in_a_sync_error(
    dc_realtime_bus, realtime_master
):
    m = Sync0Master(dc_realtime_bus)
    try:
        m.to_op()
        # Two frames a cycle for 100 cycles: one in the middle, one aimed 5..150 µs before SYNC0
        # (swept, as the master's idea of the ESCs' time is off by some microseconds): those that
        # arrive within the 20 µs calc-and-copy time (0x1C32:06) count in 0x1C32:0C. The middle
        # one keeps every event fed, so nothing is missed.
        for k in range(100):
            m.exchange_at(0.5)
            m.exchange_at(1.0 - (5 + 5 * (k % 30)) * 1e3 / CYCLE_NS)
        assert m.states() == [(pysoem.OP_STATE, 0)] * N
        counters = m.counters(fed=True)
        assert all(
            too_small > 0 and missed <= MISSES_OF_A_STALLING_HOST for missed, too_small, _ in counters
        ), counters
        # The wrong cycle: one frame every second SYNC0 (+3 -1 +3 >= 4).
        for _ in range(4):
            m.exchange_at(0.5)
            time.sleep(CYCLE_NS / 1e9)
        assert m.states() == [(pysoem.SAFEOP_STATE | pysoem.STATE_ERROR, AL_SYNC_ERROR)] * N
        for missed, _, sync_error in m.counters():
            assert missed >= 2 and sync_error == 1
    finally:
        m.close()
