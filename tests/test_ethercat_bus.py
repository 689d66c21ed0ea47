"""A bus as demanding as a real one, through the unmodified pysoem master on a veth pair: distributed
clocks, sync objects, SDO information, PDO remapping in PRE-OP with real aborts, and a drive profile
(from its ESI file) that refuses OP without DC SYNC0. Needs root (CI runs it as root)."""

from __future__ import annotations

import os
import struct

import pytest

from drive_emulator.ethercat.testing import DC_DRIVE_ESI, VethBus
from transport import cia402

pysoem = pytest.importorskip("pysoem")

pytestmark = [
    pytest.mark.usefixtures("patient_soem"),
    pytest.mark.root,
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root for veth pairs and raw sockets"),
]

N = 3
CYCLE_NS = 1_000_000


def _fprd(slave, address: int, size: int) -> bytes:
    """A register read; a frame lost on the loaded machine is read again."""
    for attempt in range(5):
        try:
            return slave._fprd(address, size, 50_000)
        except pysoem.WkcError:
            if attempt == 4:
                raise
    raise AssertionError("unreachable")


def _u(data: bytes, signed: bool = False) -> int:
    return int.from_bytes(data, "little", signed=signed)


def _open(bus):
    master = pysoem.Master()
    master.open(bus.master_if)
    assert master.config_init() == N
    return master


def _close(master):
    master.state = pysoem.INIT_STATE | pysoem.STATE_ACK
    master.write_state()
    master.close()


def _to_op(master, cycles: int = 200) -> int:
    """SAFE-OP → OP with process data running; the AL state reached."""
    master.send_processdata()
    master.receive_processdata(20_000)
    master.state = pysoem.OP_STATE
    master.write_state()
    for _ in range(cycles):
        master.send_processdata()
        master.receive_processdata(20_000)
        if master.state_check(pysoem.OP_STATE, 1000) == pysoem.OP_STATE:
            return pysoem.OP_STATE
    master.read_state()
    return master.slaves[0].state


@pytest.fixture(scope="module")
def cst_bus():
    with VethBus(n_drives=N, clock="lockstep") as bus:
        yield bus


@pytest.fixture(scope="module")
def dc_bus():
    with VethBus(n_drives=N, clock="lockstep", esi_path=DC_DRIVE_ESI) as bus:
        yield bus


def test_config_dc_finds_the_clocks_and_dc_sync_programs_sync0(cst_bus):
    master = _open(cst_bus)
    try:
        assert master.config_dc()
        slave = master.slaves[0]
        # The system times now run near the master's clock (ns since 2000), each ESC from its own
        # power-on value and drift: after config_dc they agree within a few microseconds.
        times = [_u(_fprd(s, 0x0910, 8)) for s in master.slaves]
        assert max(times) - min(times) < 5_000_000 and times[0] > 7 * 10**17
        delays = [_u(_fprd(s, 0x0928, 4)) for s in master.slaves]
        assert delays[0] == 0 and all(d > 0 for d in delays[1:])  # propagation delay behind the first
        slave.dc_sync(True, CYCLE_NS)
        assert _fprd(slave, 0x0981, 1)[0] == 0x03  # cyclic unit + SYNC0
        assert _u(_fprd(slave, 0x09A0, 4)) == CYCLE_NS
        start = _u(_fprd(slave, 0x0990, 8))
        assert start % CYCLE_NS == 0 and start > times[0]
        # 1C32: sync type 2 (DC SYNC0) and the cycle the master configured
        assert _u(slave.sdo_read(0x1C32, 1)) == 2
        assert _u(slave.sdo_read(0x1C32, 2)) == CYCLE_NS
        assert _u(slave.sdo_read(0x1C32, 10)) == CYCLE_NS
        assert _u(master.slaves[1].sdo_read(0x1C32, 1)) == 0  # not synchronised: free run
        slave.dc_sync(False, CYCLE_NS)
        assert _u(slave.sdo_read(0x1C32, 1)) == 0
    finally:
        _close(master)


def test_process_data_carries_frmw_drift_compensation_and_reaches_op(cst_bus):
    master = _open(cst_bus)
    try:
        assert master.config_dc()
        for s in master.slaves:
            s.dc_sync(True, CYCLE_NS)
        master.config_map()
        assert master.state_check(pysoem.SAFEOP_STATE, 500_000) == pysoem.SAFEOP_STATE
        assert _to_op(master) == pysoem.OP_STATE
        first = master.dc_time
        good = 0
        for _ in range(1000):  # a loaded machine answers some frames late: count the good ones
            master.send_processdata()
            good += master.receive_processdata(20_000) == master.expected_wkc
            if good == 200:
                break
        assert good == 200  # a wrong working counter would never give one
        # dc_time is the reference clock's system time carried back by the FRMW datagram
        assert master.dc_time > first
        # drift control: every ESC's difference to the reference stays small
        diffs = [_u(_fprd(s, 0x092C, 4)) & 0x7FFFFFFF for s in master.slaves[1:]]
        assert all(d < 2_000 for d in diffs), diffs
    finally:
        _close(master)


def test_sdo_information_lets_a_master_browse_the_dictionary(cst_bus):
    master = _open(cst_bus)
    try:
        od = {obj.index: obj for obj in master.slaves[0].od}
        assert {0x1000, 0x1018, 0x1C12, 0x1C32, 0x6040, 0x6071, 0x6041} <= set(od)
        assert od[0x6071].name == b"target torque" and od[0x6071].data_type == 0x0003
        identity = od[0x1018]
        assert identity.name == b"identity" and [e.name for e in identity.entries][1] == b"Vendor ID"
    finally:
        _close(master)


def test_today_profile_has_fixed_pdos(cst_bus):
    master = _open(cst_bus)
    try:
        s0 = master.slaves[0]
        with pytest.raises(pysoem.SdoError) as info:
            s0.sdo_write(0x1600, 0, bytes([0]))
        assert info.value.abort_code == 0x06010002
    finally:
        _close(master)


def test_dc_drive_presents_its_esi_identity_and_csp_default_mapping(dc_bus):
    master = _open(dc_bus)
    try:
        s0 = master.slaves[0]
        assert (s0.man, s0.id) == (0x00000A1E, 0x00402002)
        assert s0.name == "hil generic DC servo drive"
        entries = [_u(s0.sdo_read(0x1600, k)) >> 16 for k in range(1, _u(s0.sdo_read(0x1600, 0)) + 1)]
        assert entries == [0x6040, 0x607A, 0x60FF, 0x6071, 0x60B2, 0x6060]
        master.config_map()
        assert (len(s0.output), len(s0.input)) == (15, 19)
    finally:
        _close(master)


def test_remapping_in_preop_gives_the_real_abort_codes(dc_bus):
    master = _open(dc_bus)
    try:
        s0 = master.slaves[0]

        def abort(index, sub, data):
            with pytest.raises(pysoem.SdoError) as info:
                s0.sdo_write(index, sub, data)
            return info.value.abort_code

        assert abort(0x1600, 1, struct.pack("<I", 0x60410010)) == 0x06010003  # count not 0 first
        s0.sdo_write(0x1C12, 0, bytes([0]))
        s0.sdo_write(0x1600, 0, bytes([0]))
        assert abort(0x1600, 1, struct.pack("<I", 0x60410010)) == 0x06040041  # statusword into RxPDO
        assert abort(0x1600, 1, struct.pack("<I", 0x12340010)) == 0x06040041  # no such object
        for k in range(1, 10):
            s0.sdo_write(0x1600, k, struct.pack("<I", 0x607A0020))  # 9 × 32 bits > 32 bytes
        assert abort(0x1600, 0, bytes([9])) == 0x06040042
        # a CST mapping: controlword, target torque, torque offset, mode
        for k, value in enumerate((0x60400010, 0x60710010, 0x60B20010, 0x60600008), start=1):
            s0.sdo_write(0x1600, k, struct.pack("<I", value))
        s0.sdo_write(0x1600, 0, bytes([4]))
        s0.sdo_write(0x1C12, 1, struct.pack("<H", 0x1600))
        s0.sdo_write(0x1C12, 0, bytes([1]))
        master.config_map()
        assert len(s0.output) == 7 and len(master.slaves[1].output) == 15
        assert master.state_check(pysoem.SAFEOP_STATE, 500_000) == pysoem.SAFEOP_STATE
        assert abort(0x1600, 0, bytes([0])) == 0x08000022  # not in PRE-OP any more
    finally:
        _close(master)


def test_dc_drive_refuses_op_without_sync0_with_al_status_0x0030(dc_bus):
    master = _open(dc_bus)
    try:
        master.config_map()
        assert master.state_check(pysoem.SAFEOP_STATE, 500_000) == pysoem.SAFEOP_STATE
        assert _to_op(master, cycles=50) != pysoem.OP_STATE
        master.read_state()
        assert [(s.state, s.al_status) for s in master.slaves] == [
            (pysoem.SAFEOP_STATE | pysoem.STATE_ERROR, 0x0030)
        ] * N
        assert pysoem.al_status_code_to_string(0x0030) == "Invalid DC SYNC configuration"
    finally:
        _close(master)


def test_dc_drive_reaches_op_with_sync0_and_reports_sync_type_2(dc_bus):
    master = _open(dc_bus)
    try:
        assert master.config_dc()
        for s in master.slaves:
            s.sdo_write(0x1C32, 2, struct.pack("<I", CYCLE_NS))  # the cycle the master will run
            s.dc_sync(True, CYCLE_NS)
        master.config_map()
        assert master.state_check(pysoem.SAFEOP_STATE, 500_000) == pysoem.SAFEOP_STATE
        assert _to_op(master) == pysoem.OP_STATE
        assert [_u(s.sdo_read(0x1C32, 1)) for s in master.slaves] == [2] * N
        assert [_u(s.sdo_read(0x1C32, 2)) for s in master.slaves] == [CYCLE_NS] * N
        assert _u(master.slaves[0].sdo_read(cia402.MODES_OF_OPERATION_DISPLAY, 0), signed=True) in (0, 10)
    finally:
        _close(master)


def test_a_sync0_cycle_other_than_the_configured_one_is_refused(dc_bus):
    master = _open(dc_bus)
    try:
        assert master.config_dc()
        for s in master.slaves:
            s.sdo_write(0x1C32, 2, struct.pack("<I", CYCLE_NS))
            s.dc_sync(True, 2 * CYCLE_NS)
        master.config_map()
        assert _to_op(master, cycles=50) != pysoem.OP_STATE
        master.read_state()
        assert master.slaves[0].al_status == 0x0030
    finally:
        _close(master)


# -- the master side: bus description, mapping in PRE-OP, DC in the hook, process image from the mapping
def _bus(assign_activate=0x0300, rpdo=None, tpdo=None):
    from transport.bus import BusDescription, Channel, PdoSpec, SlaveSpec

    if rpdo is None:
        rpdo = (
            PdoSpec(
                0x1600,
                (Channel(0x6040, 0, "uint16"), Channel(0x6071, 0, "int16"), Channel(0x6060, 0, "int8")),
            ),
        )
    slaves = tuple(
        SlaveSpec(
            i,
            "drive",
            0x00000A1E,
            0x00402002,
            joint=f"joint{i + 1}",
            assign_activate=assign_activate,
            rpdo=rpdo,
            tpdo=tpdo or (),
        )
        for i in range(N)
    )
    return BusDescription(slaves, CYCLE_NS, 0, "test bus")


def _exchange(link, rx, attempts=5):
    """One cycle; a frame the loaded machine answered too late is a FrameMissed, as the loop's
    lost-frame policy would tolerate it: the next cycle goes out."""
    from transport.errors import FrameMissed

    for attempt in range(attempts):
        try:
            return link.exchange(rx)
        except FrameMissed:
            if attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")


def _enable(link, rx, max_cycles=60):
    for _ in range(max_cycles):
        tx = _exchange(link, rx)
        states = [cia402.state_from_statusword(int(s)) for s in tx["statusword"]]
        if all(s == cia402.State.OPERATION_ENABLED for s in states):
            return tx
        command = cia402.command_towards_operation_enabled(states[0])
        rx["controlword"] = cia402.CONTROLWORD_FOR[command]
    raise AssertionError(f"not Operation enabled: {states}")


def test_link_remaps_configures_dc_and_runs_on_the_mapping_it_configured(dc_bus):
    from transport import pdo
    from transport.ethercat_link import EthercatLink

    link = EthercatLink(dc_bus.master_if, N, bus=_bus(), receive_timeout_us=100_000)
    link.open()
    try:
        assert link.drive_names == ["joint1", "joint2", "joint3"]
        assert [lay.names for lay in link.rx_layouts] == [("controlword", "target_torque", "mode")] * N
        # the TxPDO kept the drive's CSP-style default: the image follows it, fields by name
        assert link.tx_layouts[0].size == 19 and "digital_inputs" in link.tx_layouts[0].names
        assert link.drive_parameters[0]["rated_torque_mnm"] == 248
        rx = pdo.rx_image(N)
        rx["mode"] = cia402.MODE_CST
        tx = _enable(link, rx)
        assert list(tx["mode_display"]) == [cia402.MODE_CST] * N
        p0 = int(tx["position"][1])
        rx["target_torque"][1] = 800
        for _ in range(50):
            tx = _exchange(link, rx)
        assert abs(int(tx["position"][1]) - p0) > 100 and tx["torque_actual"][1] > 0
        assert int.from_bytes(link.master.slaves[0].sdo_read(0x1C32, 1), "little") == 2
        assert int.from_bytes(link.master.slaves[0].sdo_read(0x1C32, 2), "little") == CYCLE_NS
    finally:
        link.close()


def test_without_dc_the_drives_refuse_op_and_the_link_says_which_and_why(dc_bus):
    from transport.errors import LinkError
    from transport.ethercat_link import EthercatLink

    link = EthercatLink(
        dc_bus.master_if, N, bus=_bus(assign_activate=0), receive_timeout_us=100_000, state_timeout_s=1.0
    )
    with pytest.raises(LinkError) as info:
        link.open()
    message = str(info.value)
    assert "\n" not in message
    assert (
        "drive joint1 (slave 0): SAFE-OP + ERROR, AL status code 0x0030 (Invalid DC SYNC configuration)"
        in message
    )


def test_an_unmappable_object_in_the_bus_description_names_the_abort(dc_bus):
    from transport.bus import Channel, PdoSpec
    from transport.errors import SdoAbort
    from transport.ethercat_link import EthercatLink

    bad = (PdoSpec(0x1600, (Channel(0x6040, 0, "uint16"), Channel(0x6041, 0, "uint16"))),)
    link = EthercatLink(dc_bus.master_if, N, bus=_bus(rpdo=bad), receive_timeout_us=100_000)
    with pytest.raises(SdoAbort) as info:
        link.open()
    assert info.value.code == 0x06040041 and "0x1600:02" in str(info.value)
    assert "object cannot be mapped to the PDO" in str(info.value)


def test_bus_scan_lists_compares_and_writes_a_description_the_link_accepts(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from transport.bus import load_bus
    from transport.ethercat_link import EthercatLink

    scenario = Path(__file__).resolve().parents[1] / "configs" / "ethercat_dc.toml"
    written = tmp_path / "bus_found.toml"
    with VethBus(n_drives=6, clock="lockstep", esi_path=DC_DRIVE_ESI) as bus:
        result = subprocess.run(
            [
                sys.executable,
                "-m",
                "hil.cli",
                "bus",
                "scan",
                str(scenario),
                "--ifname",
                bus.master_if,
                "--write",
                str(written),
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
        out = result.stdout
        assert "6 slaves" in out and out.count("hil generic DC servo drive  vendor 0x00000A1E") == 6, (
            out + result.stderr
        )
        assert "DC yes" in out and "mailbox CoE" in out and "0x6076 248 mN·m" in out
        # the scenario's description remaps to CST: the scan names that difference per drive, exit 1
        assert result.returncode == 1 and "12 differences" in out  # rpdo and tpdo of each drive
        assert (
            "slave 0 (hil generic DC servo drive): rpdo on the slave 0x1600 = [0x6040:00/16, 0x607A:00/32"
            in out
        )
        found = load_bus(written)
        assert [s.joint for s in found.drives] == [f"joint{i}" for i in range(1, 7)]
        assert all(s.assign_activate == 0x0300 for s in found.slaves)  # no free run: DC required
        link = EthercatLink(bus.master_if, 6, bus=found, receive_timeout_us=100_000)
        link.open()
        try:
            assert link.rx_layouts[0].size == 15 and link.tx_layouts[0].size == 19
        finally:
            link.close()


def test_mixed_chain_coupler_drives_io_and_the_estop_stops_every_drive_within_one_cycle():
    from drive_emulator.ethercat.device import load_bus_layout
    from drive_emulator.ethercat.testing import MIXED_LAYOUT
    from transport import pdo
    from transport.bus import load_bus
    from transport.ethercat_link import EthercatLink

    layout, esi = load_bus_layout(MIXED_LAYOUT)
    description = load_bus(MIXED_LAYOUT.parent / "bus_mixed.toml")
    with VethBus(clock="lockstep", esi_path=esi, layout=layout) as bus:
        link = EthercatLink(bus.master_if, 6, bus=description, receive_timeout_us=100_000)
        link.open()
        try:
            assert (
                link.slave_names[0] == "hil EtherCAT coupler"
                and link.slave_names[7] == "hil 8DI/8DO terminal"
            )
            assert link.drive_positions == [1, 2, 3, 4, 5, 6]
            # drives 3 each, the I/O terminal 3 (outputs + inputs), the coupler nothing
            assert link.expected_wkc == 3 * 6 + 3
            rx = pdo.rx_image(6)
            rx["mode"] = cia402.MODE_CST
            tx = _enable(link, rx)
            assert link.slave_inputs(7)[0] & 0x01 and not link.estop_active
            bus.press_estop()
            states = []
            for _ in range(5):
                tx = _exchange(link, rx)  # the controller keeps commanding Enable operation
                states.append([cia402.state_from_statusword(int(s)) for s in tx["statusword"]])
                if link.estop_active:
                    break
            seen = len(states)  # the exchange whose inputs showed the open e-stop line
            _exchange(link, rx)  # the next frame carries quick stop to every drive
            # ... and, answered from the ESCs' buffers before the drives act on it (chain.py), the
            # one after shows them out of Operation enabled
            tx = _exchange(link, rx)
            after = [cia402.state_from_statusword(int(s)) for s in tx["statusword"]]
            assert link.estop_active and seen <= 3
            assert all(s != cia402.State.OPERATION_ENABLED for s in after), after
            bus.release_estop()
            for _ in range(5):
                _exchange(link, rx)
            assert not link.estop_active
        finally:
            link.close()


def test_hil_run_without_dc_fails_in_one_line_naming_the_drive_and_the_al_status(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    configs = Path(__file__).resolve().parents[1] / "configs"
    bus_toml = (configs / "arm6" / "bus_dc.toml").read_text().replace("assign_activate = 0x0300\n", "")
    (tmp_path / "bus_no_dc.toml").write_text(bus_toml)
    scenario = tmp_path / "no_dc.toml"
    scenario.write_text(
        f'base = "{configs / "default.toml"}"\n[transport]\nkind = "ethercat"\nbus = "{tmp_path / "bus_no_dc.toml"}"\n'
    )
    with VethBus(clock="lockstep", esi_path=DC_DRIVE_ESI) as bus:
        result = subprocess.run(
            [
                sys.executable,
                "-m",
                "hil.cli",
                "run",
                str(scenario),
                "--ifname",
                bus.master_if,
                "--model",
                "urdf",
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert (
        "drive joint1 (slave 0): SAFE-OP + ERROR, AL status code 0x0030 (Invalid DC SYNC configuration)"
        in lines[0]
    )


def _image(disable_complete_access: bool, bus) -> tuple:
    """What SOEM's config_map maps: the IO map size and each slave's output/input lengths."""
    master = _open(bus)
    try:
        if disable_complete_access:  # SOEM then reads the mapping subindex by subindex
            for s in master.slaves:
                s._disable_complete_access()
        size = master.config_map()
        return size, [(len(s.output), len(s.input)) for s in master.slaves]
    finally:
        _close(master)


def test_complete_access_reads_and_writes_whole_objects_and_config_map_maps_the_same(dc_bus):
    master = _open(dc_bus)
    try:
        s = master.slaves[1]
        # the assignment in one download (earlier tests leave the module's bus as they wrote it)
        s.sdo_write(0x1C12, 0, struct.pack("<BxH", 1, 0x1600), ca=True)
        assign = bytes(s.sdo_read(0x1C12, 0, ca=True))  # subindex 0 as 16 bits, then the PDO index
        assert assign[0] == 1 and struct.unpack_from("<H", assign, 2)[0] == 0x1600
        assert [_u(bytes(s.sdo_read(0x1C12, k))) for k in range(2)] == [1, 0x1600]
        # a new mapping in one download; read back whole and subindex by subindex
        new = struct.pack("<BxIII", 3, 0x60400010, 0x60710010, 0x60600008)
        s.sdo_write(0x1600, 0, new, ca=True)
        mapping = bytes(s.sdo_read(0x1600, 0, ca=True))
        assert mapping[: len(new)] == new
        single = [_u(bytes(s.sdo_read(0x1600, k))) for k in range(4)]
        assert single == [3, 0x60400010, 0x60710010, 0x60600008]
        # what a real drive refuses whole it refuses in one transfer too
        with pytest.raises(pysoem.SdoError) as refused:
            s.sdo_write(0x1600, 0, struct.pack("<BxI", 1, 0x60410010), ca=True)  # statusword into an RxPDO
        assert refused.value.abort_code == 0x06040041
        s.sdo_write(0x1600, 0, mapping, ca=True)
        assert bytes(s.sdo_read(0x1600, 0, ca=True)) == mapping
        with pytest.raises(pysoem.SdoError) as single_entry:
            s.sdo_read(0x6041, 0, ca=True)
        assert single_entry.value.abort_code == 0x06010000
    finally:
        _close(master)
    # SOEM's config_map takes its complete-access path (ecx_readPDOmapCA) when the SII advertises it,
    # as this profile's does; an abort there would be a ConfigMapError. Same image either way.
    with_ca, without_ca = _image(False, dc_bus), _image(True, dc_bus)
    assert with_ca == without_ca and with_ca[0] > 0


def test_hil_run_realtime_follows_sync0_and_reports_phase_and_sync_counters(tmp_path, veth_pair):
    """`hil run --clock realtime` over the DC bus: the loop follows the reference clock and the
    summary carries the frames' phase against SYNC0 and each drive's 0x1C32 sync counters. The
    phase is not bounded here (this shared 2-core machine misses deadlines, and the emulated
    reference clock stamps a frame when the emulator process gets to it); tests/test_clock.py
    checks that the servo holds it."""
    import json
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from conftest import start_ethercat_emulator

    repo = Path(__file__).resolve().parents[1]
    # This shared 2-core machine's Python master misses SYNC0 windows now and then (two in a row
    # trip the default limit of 4 at +3 a miss: SAFE-OP + 0x001A, seen here with a sweep beside
    # it); the drives tolerate more here, through the startup SDO a user would write.
    bus = (
        (repo / "configs" / "arm6" / "bus_dc.toml")
        .read_text()
        .replace(
            "assign_activate = 0x0300\n",
            'assign_activate = 0x0300\nsdo = [{ index = 0x10F1, sub_index = 2, type = "uint16", value = 60000 }]\n',
        )
    )
    (tmp_path / "bus_dc_tolerant.toml").write_text(bus)
    scenario = tmp_path / "dc_rt.toml"
    scenario.write_text(
        f'base = "{repo / "tests" / "data" / "realtime_gentle.toml"}"\n'
        f'[transport]\nkind = "ethercat"\nbus = "{tmp_path / "bus_dc_tolerant.toml"}"\n'
    )
    master_if, drives_if = veth_pair
    emulator = start_ethercat_emulator(drives_if, "--esi", str(DC_DRIVE_ESI), "--clock", "realtime")
    try:
        result = subprocess.run(
            [sys.executable, "-m", "hil.cli", "run", str(scenario), "--ifname", master_if]
            + ["--clock", "realtime", "--controller", "idc", "--model", "urdf", "--json"]
            + ["--log", str(tmp_path / "dc.cyclelog")],
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        emulator.send_signal(signal.SIGINT)
        emulator.wait(20)
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout)
    dc = out["dc_phase"]
    assert dc["send_offset_us"] == 500.0 and dc["sync0_cycle_us"] == 1000.0
    assert dc["frames"] > out["cycles"] // 2
    assert 0 <= dc["abs_p50_us"] <= dc["abs_p99_us"] <= dc["abs_max_us"] <= 500.0
    assert "DC phase" in result.stderr  # the loop's closing note
    counters = out["sync_errors"]
    assert [c["joint"] for c in counters] == [f"joint{k}" for k in range(1, 7)]
    for c in counters:
        assert "error" not in c, c
        assert all(isinstance(c[k], int) for k in ("SM event missed", "cycle time too small", "sync error"))
        if any(c[k] for k in ("SM event missed", "cycle time too small", "sync error")):
            assert "warning: sync errors (0x1C32:0B/0C/20): " in result.stderr and c["joint"] in result.stderr
