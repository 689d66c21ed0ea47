"""End to end over real EtherCAT frames: the drive emulator serving a veth end from its own
process, unmodified pysoem (SOEM 1.4) on the other end. Needs root (veth, raw sockets); CI runs it
as root, so these tests skip only when not root.

    sudo .venv/bin/pytest -m root tests/test_ethercat.py
"""

from __future__ import annotations

import os
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from drive_emulator.ethercat import frame as fr
from drive_emulator.ethercat.testing import LONG_STRING, LONG_STRING_INDEX, WRITABLE_STRING_INDEX, VethBus
from transport import cia402, pdo
from transport.errors import LinkError, SdoAbort

pysoem = pytest.importorskip("pysoem")

pytestmark = [
    pytest.mark.root,
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root for veth pairs and raw sockets"),
]

N = 6
VENDOR, PRODUCT = 0x00000A1E, 0x00402001
NAME = "hil CST drive"
RATED_TORQUE_MNM = [248, 248, 158, 119, 119, 79]  # configs/arm6/drives.toml


@pytest.fixture(scope="module")
def bus():
    with VethBus(clock="lockstep") as b:
        yield b


def _master(bus):
    master = pysoem.Master()
    master.open(bus.master_if)
    return master


def _close(master):
    master.state = pysoem.INIT_STATE | pysoem.STATE_ACK
    master.write_state()
    master.close()


def _enable(link, rx, max_cycles=50, late_allowed=0, period_s=0.0):
    """Walk the CiA-402 state machine with the shared table until Operation enabled; up to
    ``late_allowed`` replies later than the receive timeout are tolerated (real time, loaded).
    ``period_s``: a pause between exchanges, as a real-time master's cycle (the drives of a
    real-time emulator change state at their own 1 kHz, whatever the frame rate)."""
    states = []
    late = 0
    for _ in range(max_cycles):
        if period_s:
            time.sleep(period_s)
        try:
            tx = link.exchange(rx)
        except LinkError as error:
            late += 1
            if "working counter -1" not in str(error) or late > late_allowed:
                raise
            continue
        state = [cia402.state_from_statusword(int(s)) for s in tx["statusword"]]
        states.append(state[0])
        if all(s == cia402.State.OPERATION_ENABLED for s in state):
            return tx, states
        command = cia402.command_towards_operation_enabled(state[0])
        rx["controlword"] = cia402.CONTROLWORD_FOR[command]
    raise AssertionError(f"not Operation enabled after {max_cycles} cycles: {states[-5:]}")


def test_config_init_enumerates_the_drives_with_identity_and_name(bus):
    master = _master(bus)
    try:
        assert master.config_init() == N
        assert [s.name for s in master.slaves] == [NAME] * N
        assert {(s.man, s.id, s.rev) for s in master.slaves} == {(VENDOR, PRODUCT, 1)}
        assert master.state_check(pysoem.PREOP_STATE, 500_000) == pysoem.PREOP_STATE
        # serial numbers tell the drives apart (SII 0x0E = 0x1018:04)
        serials = [int.from_bytes(s.sdo_read(0x1018, 4), "little") for s in master.slaves]
        assert serials == list(range(1, N + 1))
    finally:
        _close(master)


def test_sdo_expedited_segmented_and_aborts_over_coe(bus):
    master = _master(bus)
    try:
        assert master.config_init() == N
        s0 = master.slaves[0]
        assert [
            int.from_bytes(s.sdo_read(cia402.RATED_TORQUE, 0), "little") for s in master.slaves
        ] == RATED_TORQUE_MNM
        assert s0.sdo_read(0x1008, 0).decode() == NAME
        s0.sdo_write(cia402.MODES_OF_OPERATION, 0, bytes([10]))
        assert s0.sdo_read(cia402.MODES_OF_OPERATION, 0) == bytes([10])
        s0.sdo_write(cia402.MAX_TORQUE, 0, struct.pack("<H", 1500))
        assert s0.sdo_read(cia402.MAX_TORQUE, 0) == struct.pack("<H", 1500)
        for index, sub, data, code in [
            (0x1234, 0, None, 0x06020000),  # object does not exist
            (cia402.RATED_TORQUE, 7, None, 0x06090011),  # subindex does not exist
            (cia402.STATUSWORD, 0, b"\x01\x00", 0x06010002),  # read only
            (cia402.MODES_OF_OPERATION, 0, bytes([8]), 0x06090030),  # CSP not supported
        ]:
            with pytest.raises(pysoem.SdoError) as info:
                s0.sdo_read(index, sub) if data is None else s0.sdo_write(index, sub, data)
            assert info.value.abort_code == code
        # segmented upload (200 B > 112 B) and download (300 B > mailbox − 16)
        assert s0.sdo_read(LONG_STRING_INDEX, 0).decode() == LONG_STRING
        text = ("segmented-" * 30).encode()
        s0.sdo_write(WRITABLE_STRING_INDEX, 0, text)
        assert s0.sdo_read(WRITABLE_STRING_INDEX, 0, 400) == text
        assert master.slaves[1].sdo_read(cia402.MAX_TORQUE, 0) == struct.pack("<H", 2000)
        s0.sdo_write(cia402.MAX_TORQUE, 0, struct.pack("<H", 2000))
    finally:
        _close(master)


def test_link_maps_pdos_reaches_op_and_enables_the_drives_over_pdo(bus):
    from transport.ethercat_link import EthercatLink

    link = EthercatLink(
        bus.master_if, N, VENDOR, PRODUCT, startup_writes=[(cia402.QUICK_STOP_OPTION_CODE, 0, 6)]
    )
    link.open()
    try:
        assert link.expected_wkc == 3 * N
        assert link.rated_torque_mnm == RATED_TORQUE_MNM
        assert link.drive_names == [f"{NAME} #{i}" for i in range(N)]
        assert link.read_parameter(0, cia402.MODES_OF_OPERATION) == cia402.MODE_CST
        assert link.read_parameter(3, cia402.QUICK_STOP_OPTION_CODE) == 6
        with pytest.raises(SdoAbort) as info:  # i16 −1 reaches the drive, which refuses it
            link.write_parameter(2, cia402.QUICK_STOP_OPTION_CODE, 0, -1)
        assert info.value.code == 0x06090030
        with pytest.raises(SdoAbort) as info:
            link.read_parameter(0, 0x1234)
        assert info.value.code == 0x06020000 and info.value.drive == 0
        link.master.read_state()
        assert all(s.state == pysoem.OP_STATE for s in link.master.slaves)

        rx = pdo.rx_image(N)
        rx["mode"] = cia402.MODE_CST
        rx["controlword"] = 0x06
        link.exchange(rx)  # answered from the ESCs' buffers before the shutdown acts (chain.py)
        tx = link.exchange(rx)
        assert all(
            cia402.state_from_statusword(int(s)) == cia402.State.READY_TO_SWITCH_ON for s in tx["statusword"]
        )
        assert list(tx["mode_display"]) == [cia402.MODE_CST] * N
        tx, states = _enable(link, rx)
        assert cia402.State.SWITCHED_ON in states
        assert all(int(s) & 0x6F == 0x27 for s in tx["statusword"])
        # torque acts on the plant: joint 2 driven hard for 50 cycles moves
        p0 = tx["position"].copy()
        rx["target_torque"][1] = 800
        for _ in range(50):
            tx = link.exchange(rx)
        assert abs(int(tx["position"][1]) - int(p0[1])) > 100
        assert tx["torque_actual"][1] > 0
        rx["controlword"] = 0x00
        link.exchange(rx)
    finally:
        link.close()
    assert link.master is None


def test_link_reports_a_wrong_bus_clearly(bus):
    from transport.ethercat_link import EthercatLink

    with pytest.raises(LinkError, match=r"found 6 slaves .* expected 5 drives"):
        EthercatLink(bus.master_if, 5).open()
    with pytest.raises(LinkError, match=r"vendor id 0x00000A1E, expected 0x00000002"):
        EthercatLink(bus.master_if, N, expected_vendor=0x2).open()
    with pytest.raises(LinkError, match="cannot open"):
        EthercatLink("hil-no-such-if", N).open()


def test_stopping_the_master_trips_the_sm_watchdog():
    from transport.ethercat_link import EthercatLink

    with VethBus(clock="lockstep", watchdog_timeout_s=0.1) as bus:
        link = EthercatLink(bus.master_if, N, VENDOR, PRODUCT)
        link.open()
        try:
            rx = pdo.rx_image(N)
            rx["mode"] = cia402.MODE_CST
            _enable(link, rx)
            time.sleep(0.25)  # the master stops: no LRW for 250 ms > 100 ms
            link.master.read_state()
            assert [(s.state, s.al_status) for s in link.master.slaves] == [
                (pysoem.SAFEOP_STATE | pysoem.STATE_ERROR, 0x001B)
            ] * N
            assert pysoem.al_status_code_to_string(0x001B) in link.describe_states()
            assert list(link.al_state) == [pysoem.OP_STATE] * N  # what the last full frame said
            reads = link.al_state_reads
            with pytest.raises(LinkError, match=r"working counter 6, expected 18"):
                link.exchange(rx)
            # the short working counter: the AL states read once, the frame still missed
            assert list(link.al_state) == [0x14] * N and list(link.al_status_code) == [0x001B] * N
            for _ in range(3):  # the same burst: no more reads
                with pytest.raises(LinkError, match=r"working counter 6"):
                    link.exchange(rx)
            assert link.al_state_reads == reads + 1
            # the drives faulted on the loss of communication
            tx = np.frombuffer(b"".join(s.input for s in link.master.slaves), dtype=pdo.TXPDO)
            assert all(int(e) == 0x8130 for e in tx["error_code"])
        finally:
            link.close()
        stats = bus.stop()
    assert stats["watchdog_trips"] == N and stats["communication_lost"] == 1
    assert stats["communication_faults"] == 1
    assert stats.get("al_4_to_1", 0) == N  # close(): INIT with ack leaves SAFE-OP + error


def test_realtime_clock_steps_the_plant_on_its_own():
    from transport.ethercat_link import EthercatLink

    with VethBus(n_drives=2, clock="realtime") as bus:
        link = EthercatLink(bus.master_if, 2)
        link.open()
        try:
            rx = pdo.rx_image(2)
            rx["mode"] = cia402.MODE_CST
            # CI once saw cycle 2's reply come after 2 ms; back to back, 50 exchanges took 3 ms
            _enable(link, rx, late_allowed=10, period_s=0.001)
            t0 = time.monotonic()
            lost = 0
            for _ in range(100):  # at 2 ms: the plant runs at 1 kHz regardless
                try:
                    link.exchange(rx)
                except LinkError as error:  # a reply later than 2 ms on a loaded machine
                    assert "working counter -1" in str(error)
                    lost += 1
                time.sleep(0.002)
            elapsed = time.monotonic() - t0
            # A reply later than 2 ms is the loaded machine's (12 of 100 seen with a sweep and
            # another suite beside it); what is tested is the plant's own clock, below.
            assert lost < 50
        finally:
            link.close()
        stats = bus.stop()
    steps = stats["plant_steps"] + stats.get("skipped_ticks", 0)
    assert steps > 1000 * elapsed * 0.9  # ticks stepped or skipped as counted: the clock kept up
    assert stats.get("watchdog_trips", 0) == 0


def test_garbage_on_the_wire_is_counted_and_does_not_stop_the_server():
    with VethBus(n_drives=1) as bus:
        sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(fr.ETHERTYPE_ECAT))
        sock.bind((bus.master_if, fr.ETHERTYPE_ECAT))
        try:
            good = fr.build_frame([(fr.Cmd.BRD, 1, 0, 0x0000, b"\x00\x00")], pad_to=60)
            bad = [
                good[:14] + struct.pack("<H", 0x7FF | 0x1000) + good[16:],  # length beyond the frame
                good[:14] + struct.pack("<H", 12 | 0x5000) + good[16:],  # mailbox gateway type
                good[:22] + struct.pack("<H", 0x700) + good[24:],
            ]  # datagram overruns
            for frame in bad * 3:
                sock.send(frame)
            sock.send(good)
            sock.settimeout(2.0)
            reply = sock.recv(2048)
            assert fr.parse_reply(reply)[0].wkc == 1
            master = _master(bus)
            try:
                assert master.config_init() == 1
            finally:
                _close(master)
        finally:
            sock.close()
        stats = bus.stop()
    assert stats["malformed"] == 9


def test_lrw_round_trip_bench_runs_at_1khz():
    from hil.ethercat_bench import bench_lrw

    with VethBus(clock="lockstep") as bus:
        result = bench_lrw(bus.master_if, N, seconds=1.0)
    # paced at 1 kHz, back to back when late: a slow machine completes fewer (419 seen on CI)
    assert result["cycles"] > 100 and result["rtt_p50_us"] < 2000
    print("\nLRW bench (lockstep, 6 drives, 1 s):", result)


def test_hil_bench_ethercat_measures_the_lrw_against_a_bare_echo_on_the_same_pair():
    """What `hil bench --transport ethercat` runs: real time, SCHED_FIFO, and the floor beside it."""
    from hil.ethercat_bench import bench_veth, format_result

    result = bench_veth(N, seconds=1.0, clock="realtime", rt_priority=80)
    # Before, the master's real-time set-up ran after OP and outlasted the 100 ms SM watchdog: every
    # cycle a working-counter error against drives in SAFE-OP.
    assert result["cycles"] > 100 and result["wkc_errors"] < result["cycles"] // 10
    echo = result["echo"]
    assert echo["cycles"] > 100 and echo["lost"] < echo["cycles"] // 10 and echo["frame_bytes"] == 160
    assert result["rtt_over_echo_p50"] == result["rtt_p50_us"] / echo["rtt_p50_us"]
    # and the same echo polling in the server's real-time spin window (on two CPUs or more)
    spinning = result["echo_spinning"]
    if len(os.sched_getaffinity(0)) >= 2:
        assert result["spin_us"] == 200.0 and spinning["cycles"] > 100 and spinning["lost"] < 10
        assert result["rtt_over_spinning_echo_p50"] == result["rtt_p50_us"] / spinning["rtt_p50_us"]
    else:
        assert result["spin_us"] == 0.0 and spinning is None
    # What each end adds, from a frame read to its reply ready to send (the ESCs' cyclic frame in
    # compiled code, as fast as the echo's: both are only bounded by the round trip they are in).
    server = result["server"]
    assert 0 < server["answer_p50_us"] <= server["answer_p99_us"]
    assert server["answer_p50_us"] < result["rtt_p50_us"]
    assert 0 < echo["answer_p50_us"] < echo["rtt_p50_us"]
    # and the LRW's own master (pysoem, its socket, its frame) against the echo, the emulator stopped
    master_echo = result["master_echo"]
    assert master_echo["cycles"] > 100 and master_echo["lost"] < 10
    assert result["rtt_over_master_echo_p50"] == result["rtt_p50_us"] / master_echo["rtt_p50_us"]
    assert result["cpu_dma_latency_held"]  # root: as hil run's loop holds it
    print("\n" + format_result(result))


def _lost_to_a_measured_stall(result: dict) -> bool:
    """A DC bench's first working-counter error came after a stall of the master: a gap of two
    periods or more between two exchanges just before it, two SYNC0 events without outputs. (A
    stall of the ESCs' server is not one: it counts the events it slept through as one and reads
    the frames queued first, esc.py.)"""
    return result["frame_gap_before_first_error_us"] >= 2000


def test_hil_bench_ethercat_measures_a_dc_bus_with_its_frmw():
    """`hil bench configs/ethercat_dc.toml --transport ethercat --esi <the DC drive>`: the master
    brings up the scenario's bus (mapping in PRE-OP, SYNC0), so SOEM's frame carries the FRMW of the
    reference clock's time, and the ESCs answer that frame in compiled code too (reply_kernel)."""
    from hil.bench import ethercat_bench
    from hil.config import load_scenario
    from hil.ethercat_bench import format_result

    configs = Path(__file__).resolve().parents[1] / "configs"
    result = ethercat_bench(
        1.0,
        scenario=load_scenario(configs / "ethercat_dc.toml"),
        esi_path=configs / "profiles" / "hil_dc_drive.esi.xml",
    )
    assert (
        result["dc_sync0"]
        and result["bus"].endswith("bus_dc.toml")
        and isinstance(result["sync_errors"], str)
    )
    assert result["frame_bytes"] == 160 + 20 and result["echo"]["frame_bytes"] == 180
    assert result["cycles"] > 100
    server = result["server"]
    if result["wkc_errors"] >= result["cycles"] // 10:
        # The drives left OP. On this 2-core VM the host sometimes does not run a vCPU for ~3 ms
        # (README, EtherCAT), three SYNC0 events without a frame, and a real DC drive would leave
        # OP too: allowed, but only as a stall the bench measured.
        assert _lost_to_a_measured_stall(result), format_result(result)
    elif len(os.sched_getaffinity(0)) >= 2:  # the spin window, where the kernel polls
        assert server["compiled_replies"] > result["cycles"] // 2, server
    assert "LRW + FRMW (DC)" in format_result(result)


def test_hil_bench_ethercat_names_the_stall_that_lost_a_dc_bus(monkeypatch):
    """A master that stalls 5 ms (five SYNC0 events without outputs) loses its DC drives to a sync
    error (SAFE-OP, 0x001A), as a real drive would: the bench's report gives the cycle and the gap
    between two exchanges before it, and the drives' sync error counters."""
    from hil.bench import ethercat_bench
    from hil.config import load_scenario
    from hil.ethercat_bench import format_result
    from transport.ethercat_link import EthercatLink

    exchange, calls = EthercatLink.exchange, [0]

    def stalling_exchange(self, rx):
        calls[0] += 1
        if calls[0] == 300:  # the master thread is not run for 5 ms, then goes on
            time.sleep(0.005)
        return exchange(self, rx)

    monkeypatch.setattr(EthercatLink, "exchange", stalling_exchange)
    configs = Path(__file__).resolve().parents[1] / "configs"
    result = ethercat_bench(
        1.0,
        scenario=load_scenario(configs / "ethercat_dc.toml"),
        esi_path=configs / "profiles" / "hil_dc_drive.esi.xml",
    )
    report = format_result(result)
    # (the machine's own ~3 ms stalls may have lost the bus before: then that one is the first)
    assert result["first_wkc_error_cycle"] <= 299 + 3, report
    assert result["wkc_errors"] >= result["cycles"] - 300 - 3, report  # out of OP until the end
    assert result["frame_gap_max_us"] >= 5000 and _lost_to_a_measured_stall(result), report
    assert f"the first at cycle {result['first_wkc_error_cycle']}, after a gap of" in report
    assert "sync error 1" in result["sync_errors"], report  # 0x1C32:20 on the drives
    print("\n" + report)


def test_a_realtime_server_holds_cpu_dma_latency_and_a_lockstep_one_does_not():
    """The real-time ESCs hold /dev/cpu_dma_latency at 0 while they serve (machine-wide: a master
    that does not hold it still gets idle CPUs that poll); in lockstep they leave it alone."""
    for clock, held in (("realtime", True), ("lockstep", False)):
        with VethBus(n_drives=1, clock=clock) as bus:
            fd_dir = Path(f"/proc/{bus.process.pid}/fd")
            targets = {os.readlink(fd) for fd in fd_dir.iterdir()}
            assert ("/dev/cpu_dma_latency" in targets) == held, (clock, targets)


def test_emulator_end_in_a_network_namespace():
    from drive_emulator.ethercat.veth import list_netns

    netns = f"hiltest{os.getpid() % 100000}"
    with VethBus(n_drives=2, netns=netns) as bus:
        assert netns in list_netns()
        master = _master(bus)
        try:
            assert master.config_init() == 2
        finally:
            _close(master)
    assert netns not in list_netns()
