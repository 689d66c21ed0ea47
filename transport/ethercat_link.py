"""The controller's link to CiA-402 CST drives on EtherCAT, through pysoem (SOEM 1.4), unmodified.

Same interface as the ZeroMQ link (transport/link.py): open() brings the bus to OP, exchange() is one
LRW cycle with a working-counter check, read_parameter()/write_parameter() are CoE SDO transfers,
close() returns the bus to INIT. Works against real drives and against the emulated ESCs of
drive_emulator/ethercat on a veth pair.

open():
1. pysoem Master.open(ifname), config_init() (GIL released): the number of slaves, vendor and
   product codes are checked against what the caller expects;
2. per drive, from SOEM's PRE-OP → SAFE-OP hook inside config_map(): 0x6060 := 10 (CST), the
   caller's startup writes, then 0x6076/0x6072/0x608F/0x6091 read into `drive_parameters` (so no SDO
   is needed after OP: `drive_scaling()`);
3. config_map() (CoE PDO assignment/mapping read by SOEM), process image sizes checked against
   transport/pdo.py, SAFE-OP checked;
4. OP requested while process data is exchanged (zero torque, controlword 0), until every drive
   reports OP. Any failure reads the AL status and names each drive's AL status code.

With DC SYNC0 configured, `dc_sync0` is the grid the drives latch on (start time 0x0990 and cycle
0x09A0 of the reference clock, read back after the PRE-OP → SAFE-OP hook) and `dc_time_ns` the DC
system time the last frame brought back (SOEM adds an FRMW of the reference clock's 0x0910 to the
process data frame): the real-time loop follows it (hil/clock.py DcPhaseServo). close() reads each DC
drive's sync error counters 0x1C32:0B/0C/20 (ETG.1020) into `sync_errors` before INIT.

The PDO image layout is transport/pdo.py's; exchange() takes and returns numpy records.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from typing import Any

import numpy as np

from transport import al, cia402, pdo
from transport.al import al_state_name, al_status_text
from transport.bus import BusDescription, Layout, SlaveSpec, layout
from transport.errors import FrameMissed, LinkError, SdoAbort, error_text
from transport.scaling import DriveScaling

log = logging.getLogger("hil.ethercat_link")

# Object types the master knows (CiA 301/402), for encoding writes and sign-extending reads.
# (index, subindex or None for every subindex) → numpy kind or "str".
KNOWN_TYPES: dict[tuple[int, int | None], str] = {
    (0x1000, 0): "<u4",
    (0x1008, 0): "str",
    (0x1009, 0): "str",
    (0x100A, 0): "str",
    (0x1018, 0): "<u1",
    (0x1018, None): "<u4",
    (0x1C00, 0): "<u1",
    (0x1C00, None): "<u1",
    (0x1C12, 0): "<u1",
    (0x1C12, None): "<u2",
    (0x1C13, 0): "<u1",
    (0x1C13, None): "<u2",
    (pdo.RXPDO_INDEX, 0): "<u1",
    (pdo.RXPDO_INDEX, None): "<u4",
    (pdo.TXPDO_INDEX, 0): "<u1",
    (pdo.TXPDO_INDEX, None): "<u4",
    (0x6007, 0): "<i2",  # abort connection option code
    (cia402.QUICK_STOP_OPTION_CODE, 0): "<i2",
    (0x605E, 0): "<i2",  # fault reaction option code
    (cia402.MAX_TORQUE, 0): "<u2",
    (cia402.RATED_TORQUE, 0): "<u4",
    (cia402.POSITION_ENCODER_RESOLUTION, 0): "<u1",
    (cia402.POSITION_ENCODER_RESOLUTION, None): "<u4",
    (cia402.GEAR_RATIO, 0): "<u1",
    (cia402.GEAR_RATIO, None): "<u4",
    (cia402.SUPPORTED_DRIVE_MODES, 0): "<u4",
}
for _name, _kind, _index, _sub in pdo.RXPDO_ENTRIES + pdo.TXPDO_ENTRIES:
    KNOWN_TYPES[(_index, _sub)] = _kind

# The DC drive's sync error counters (ETG.1020 0x1C32 SM output parameter): subindex, name, bytes.
SYNC_ERROR_ENTRIES = (
    (0x0B, "SM event missed", 2),
    (0x0C, "cycle time too small", 2),
    (0x20, "sync error", 1),
)
REG_SYNC0_START = 0x0990  # DC start time cyclic operation, u64 system time (ETG.1000.4 Table 61)
REG_SYNC0_CYCLE = 0x09A0  # SYNC0 cycle time, u32 ns

STATE_READ_ATTEMPTS = 5
EMERGENCIES_PER_SLAVE = 8  # read at most this many from one mailbox after a fault
SOEM_MIN_TIMEOUTS_US = {"ret": 50_000, "eeprom": 200_000, "tx_mailbox": 200_000}
CONFIG_INIT_ATTEMPTS = 3  # enumeration tried again 0.2 s later when nobody answered
SDO_ATTEMPTS = 3  # an SDO whose frame was lost is tried again (a loaded host or a noisy line)
RX_SIZE = pdo.RXPDO.itemsize
TX_SIZE = pdo.TXPDO.itemsize
RX_NAMES = pdo.RXPDO.names or ()
TX_NAMES = pdo.TXPDO.names or ()


def object_type(index: int, subindex: int) -> str | None:
    return KNOWN_TYPES.get((index, subindex)) or KNOWN_TYPES.get((index, None))


def _patient_soem(pysoem) -> None:
    """SOEM's bring-up timeouts at least SOEM_MIN_TIMEOUTS_US: real slaves answer in microseconds, so
    this only lengthens the wait for one that is absent; emulated slaves on a busy host answer in
    milliseconds, and SOEM 1.4 then reads an EEPROM or a PDO mapping as empty without an error."""
    timeouts = pysoem.settings.timeouts
    for name, value in SOEM_MIN_TIMEOUTS_US.items():
        if getattr(timeouts, name) < value:
            setattr(timeouts, name, value)


def _pysoem():
    try:
        import pysoem
    except ImportError as error:  # pragma: no cover - pysoem is a dependency
        raise LinkError(f"pysoem is not installed ({error}); pip install pysoem==1.1.13") from None
    return pysoem


class EthercatLink:
    """Master side of the bus. `startup_writes`: (index, subindex, value) written to every drive
    in PRE-OP after 0x6060 = 10, or a dict {drive: [(index, subindex, value), ...]} per drive.
    `drive_names`: the joints in bus order (SOEM reports the device name of each slave, which is
    the same for identical drives); default "<device name> #<position>"."""

    def __init__(
        self,
        ifname: str,
        expected_drives: int,
        expected_vendor: int | None = None,
        expected_product: int | None = None,
        *,
        drive_names: list[str] | None = None,
        startup_writes: Iterable | dict | None = None,
        receive_timeout_us: int = 2000,
        state_timeout_s: float = 5.0,
        release_gil: bool = True,
        bus: BusDescription | None = None,
    ):
        if bus is not None:  # the bus description says what is where; drives are its role "drive"
            expected_drives = len(bus.drives)
            drive_names = []
            for s in bus.drives:
                if s.joint is None:
                    raise ValueError(f"{bus.source}: the drive at position {s.position} has no joint")
                drive_names.append(s.joint)
        if expected_drives < 1:
            raise ValueError(f"expected_drives must be >= 1, got {expected_drives}")
        if drive_names is not None and len(drive_names) != expected_drives:
            raise ValueError(f"{len(drive_names)} drive names for {expected_drives} drives")
        self.ifname = ifname
        self.expected_drives = expected_drives
        self.expected_vendor = expected_vendor
        self.expected_product = expected_product
        self.startup_writes = startup_writes or ()
        self.receive_timeout_us = int(receive_timeout_us)
        self.state_timeout_s = float(state_timeout_s)
        self.release_gil = release_gil
        self.n_drives = expected_drives
        self.drive_names: list[str] = list(drive_names) if drive_names else []
        self._given_names = drive_names is not None
        self.slave_names: list[str] = []
        self.rated_torque_mnm: list[int] = [0] * expected_drives
        # Read in PRE-OP by the setup hook, one dict per drive (see _read_drive_parameters).
        self.drive_parameters: list[dict | None] = [None] * expected_drives
        self.bus = bus
        # Bus position of each drive (0-based), and the slaves that are not drives.
        self.drive_positions = [s.position for s in bus.drives] if bus else list(range(expected_drives))
        self.expected_slaves = len(bus.slaves) if bus else expected_drives
        # What each drive has mapped (read back in PRE-OP): output and input layouts.
        self.rx_layouts: list[Layout | None] = [None] * expected_drives
        self.tx_layouts: list[Layout | None] = [None] * expected_drives
        self._default_image = True
        # E-stop inputs (slave position, bit) from the bus description; while one reads 0 every
        # drive gets quick stop (controlword 0x0002) whatever the controller commands.
        self.estop_inputs = (
            [(s.position, s.estop_input) for s in bus.slaves if s.estop_input is not None] if bus else []
        )
        self.estop_active = False
        self.estop_cycles = 0
        self.master: Any | None = None  # pysoem.Master once open (pysoem ships no type stubs)
        self.expected_wkc = 0
        self.cycles = 0
        self.wkc_errors = 0
        # the last frame's time on the wire and in the slaves: send_processdata() to the end of
        # receive_processdata(), without the process image's packing on either side
        self.round_trip_ns = 0
        self._sent_ns = 0
        self.al_state_reads = 0  # AL state reads after a short working counter (one per burst)
        # Per drive, what the last frame says of the AL status (0x0130, 0 = not known) and AL status
        # code (0x0134): transport/link.py
        self.al_state = np.zeros(expected_drives, dtype=np.uint8)
        self.al_status_code = np.zeros(expected_drives, dtype=np.uint16)
        self._missing = False  # in a burst of cycles without a full working counter
        self._burst_read = False  # and its AL states have been read
        self._hook_errors: list[BaseException] = []
        # (start time, cycle) of the SYNC0 events in DC system time, ns; None without SYNC0
        self.dc_sync0: tuple[int, int] | None = None
        self.dc_lead_ns = bus.lead_ns if bus is not None else 0  # the frame's target before SYNC0
        # per DC drive after close(): {"drive", "joint", "position", counters by name or "error"}
        self.sync_errors: list[dict] = []
        self._sync_errors_collected = False  # collect_sync_errors ran since open()
        self.late_emergencies: list = []  # pysoem Emergency objects met while reading the counters
        self._emergency_sink: set[int] = set()

    pipelined = True  # send_processdata() and receive_processdata() are separate halves

    @property
    def is_open(self) -> bool:
        return self.master is not None

    @property
    def answer_timeout_s(self) -> float:
        return self.receive_timeout_us / 1e6

    @answer_timeout_s.setter
    def answer_timeout_s(self, seconds: float) -> None:
        self.receive_timeout_us = max(1, int(seconds * 1e6))

    def _open_master(self) -> Any:
        """The pysoem Master of an open link."""
        if self.master is None:
            raise LinkError(f"{self.ifname}: link is not open: call open() first")
        return self.master

    # -- bring-up -------------------------------------------------------------------------------
    def open(self) -> None:
        pysoem = _pysoem()
        if self.master is not None:
            raise LinkError("link is open already")
        self.sync_errors, self._sync_errors_collected = [], False
        _patient_soem(pysoem)
        master = pysoem.Master()
        try:
            master.open(self.ifname)
        except ConnectionError as error:
            raise LinkError(
                f"{self.ifname}: cannot open the interface for EtherCAT ({error}); "
                f"does it exist, and do you have CAP_NET_RAW (root)?"
            ) from None
        self.master = master
        self._emergency_sink = set()
        try:
            self._config_init()
            self.config_map()
            self._to_op()
        except BaseException:
            self.close()
            raise

    def _config_init(self) -> None:
        master = self._open_master()
        # A slave still booting (or a bus stalled for a moment) misses SOEM's enumeration
        # timeouts: ask again before calling the line empty (seen once in 600 tests here, -1).
        for _ in range(CONFIG_INIT_ATTEMPTS):
            found = master.config_init(release_gil=self.release_gil)
            if found > 0:
                break
            time.sleep(0.2)
        if found <= 0:
            raise LinkError(
                f"{self.ifname}: no EtherCAT slave answered (config_init returned {found}); "
                f"is the line connected / the emulator serving the other veth end?"
            )
        slaves = master.slaves
        self.slave_names = [s.name for s in slaves]
        if len(slaves) != self.expected_slaves:
            expected = (
                f"expected {self.expected_slaves} slaves ({self.bus.source})"
                if self.bus
                else f"expected {self.expected_drives} drives"
            )
            raise LinkError(
                f"{self.ifname}: found {len(slaves)} slaves ({', '.join(self.slave_names)}), {expected}"
            )
        for i, s in enumerate(slaves):
            spec = self.bus.slaves[i] if self.bus else None
            vendor = spec.vendor_id if spec else self.expected_vendor
            product = spec.product_id if spec else self.expected_product
            if vendor is not None and s.man != vendor:
                raise LinkError(
                    f"{self.ifname}: slave {i} ({s.name}) has vendor id 0x{s.man:08X}, expected 0x{vendor:08X}"
                )
            if product is not None and s.id != product:
                raise LinkError(
                    f"{self.ifname}: slave {i} ({s.name}) has product code 0x{s.id:08X}, "
                    f"expected 0x{product:08X}"
                )
        if not self._given_names:
            self.drive_names = [f"{self.slave_names[p]} #{p}" for p in self.drive_positions]
        if self.bus is not None and self.bus.uses_dc:
            # Distributed clocks first (port times, offsets, delays), so the hooks can program SYNC0.
            master.config_dc()
            for spec in self.bus.slaves:
                if spec.assign_activate and not slaves[spec.position]._fprd(0x0008, 2, 50_000)[0] & 0x04:
                    raise LinkError(
                        f"{self.ifname}: slave {spec.position} ({slaves[spec.position].name}) has no "
                        f"distributed clock, the bus description asks for assign_activate "
                        f"0x{spec.assign_activate:04X}"
                    )
        for position in self.drive_positions:
            slaves[position].config_func = self._setup_hook

    def _startup_writes_for(self, drive: int) -> list:
        if isinstance(self.startup_writes, dict):
            return list(self.startup_writes.get(drive, ()))
        return list(self.startup_writes)

    def _setup_hook(self, position: int) -> None:
        """SOEM's PRE-OP → SAFE-OP hook, called inside config_map (pysoem passes the 0-based
        position). Every SDO the run needs happens here, in PRE-OP: once in OP the SM watchdog
        runs, and a cycle that waits on the mailbox starves it. Order: PDO mapping, DC SYNC0 (some
        drives check it on the way to SAFE-OP), CST, startup SDOs, parameters, mapping read back."""
        drive = self.drive_positions.index(position)
        try:
            spec = self.bus.slaves[position] if self.bus else None
            if self.bus is not None and spec is not None:
                self._write_mapping(drive, spec)
                if spec.assign_activate:
                    self._open_master().slaves[position].dc_sync(
                        True, self.bus.sync0_cycle_ns, self.bus.sync0_shift_ns
                    )
            self.write_parameter(drive, cia402.MODES_OF_OPERATION, 0, cia402.MODE_CST)
            if spec is not None:
                for sdo in spec.sdo:
                    self.write_parameter(drive, sdo.index, sdo.sub_index, sdo.value)
            for index, sub, value in self._startup_writes_for(drive):
                self.write_parameter(drive, index, sub, value)
            params = self._read_drive_parameters(drive)
            self.drive_parameters[drive] = params
            self.rated_torque_mnm[drive] = params["rated_torque_mnm"]
            self.rx_layouts[drive] = layout(self._read_mapping(drive, 0x1C12))
            self.tx_layouts[drive] = layout(self._read_mapping(drive, 0x1C13))
        except BaseException as error:  # pysoem re-raises it from config_map()
            self._hook_errors.append(error)
            raise

    def _write_mapping(self, drive: int, spec: SlaveSpec) -> None:
        """Assignment and mapping as CiA 301 wants it: unassign, count 0, entries, count, assign."""
        for assign, pdos in ((0x1C12, spec.rpdo), (0x1C13, spec.tpdo)):
            if not pdos:
                continue  # keep the drive's own
            self._sdo_write(drive, assign, 0, 0, 1)
            for p in pdos:
                self._sdo_write(drive, p.index, 0, 0, 1)
                for k, channel in enumerate(p.channels, start=1):
                    self._sdo_write(drive, p.index, k, channel.entry, 4)
                self._sdo_write(drive, p.index, 0, len(p.channels), 1)
            for k, p in enumerate(pdos, start=1):
                self._sdo_write(drive, assign, k, p.index, 2)
            self._sdo_write(drive, assign, 0, len(pdos), 1)

    def _sdo_write(self, drive: int, index: int, sub: int, value: int, size: int) -> None:
        slave = self._slave(drive)
        self._sdo(slave.sdo_write, drive, index, sub, int(value).to_bytes(size, "little"))

    def _read_mapping(self, drive: int, assign: int) -> list[tuple[int, int, int]]:
        """(index, subindex, bits) of what is assigned and mapped, in image order."""
        slave = self._slave(drive)

        def read(index, sub):
            return int.from_bytes(bytes(self._sdo(slave.sdo_read, drive, index, sub)), "little")

        entries = []
        for k in range(1, (read(assign, 0) & 0xFF) + 1):
            pdo_index = read(assign, k) & 0xFFFF
            for j in range(1, (read(pdo_index, 0) & 0xFF) + 1):
                value = read(pdo_index, j)
                entries.append((value >> 16 & 0xFFFF, value >> 8 & 0xFF, value & 0xFF))
        return entries

    def _read_drive_parameters(self, drive: int) -> dict:
        """What the controller's unit conversion needs, as the drive reports it (after the
        startup writes, so a configured 0x6072 is what is read)."""
        read = self.read_parameter
        return {
            "rated_torque_mnm": int(read(drive, cia402.RATED_TORQUE)),
            "max_torque_permille": int(read(drive, cia402.MAX_TORQUE)),
            "encoder_increments": int(read(drive, cia402.POSITION_ENCODER_RESOLUTION, 1)),
            "encoder_motor_revolutions": int(read(drive, cia402.POSITION_ENCODER_RESOLUTION, 2)),
            "gear_motor_revolutions": int(read(drive, cia402.GEAR_RATIO, 1)),
            "gear_shaft_revolutions": int(read(drive, cia402.GEAR_RATIO, 2)),
        }

    def drive_scaling(self) -> DriveScaling:
        """Unit conversion from the parameters every drive reported in PRE-OP (no SDO now)."""
        params = [p for p in self.drive_parameters if p is not None]
        if len(params) != len(self.drive_parameters):
            raise LinkError("drive parameters not read: open() the link first")
        return DriveScaling.from_lists(
            [p["rated_torque_mnm"] for p in params],
            [p["gear_motor_revolutions"] / p["gear_shaft_revolutions"] for p in params],
            [p["encoder_increments"] / p["encoder_motor_revolutions"] for p in params],
            [p["max_torque_permille"] for p in params],
        )

    def config_map(self) -> int:
        pysoem = _pysoem()
        master = self._open_master()
        self._hook_errors = []
        try:
            size = master.config_map()
        except pysoem.ConfigMapError as error:
            details = "; ".join(self._describe_mailbox_error(e) for e in error.error_list)
            raise LinkError(f"{self.ifname}: PDO mapping failed: {details}") from None
        except (SdoAbort, LinkError):
            raise
        except Exception as error:
            if self._hook_errors:
                raise self._hook_errors[0] from None
            raise LinkError(f"{self.ifname}: PDO mapping failed: {error!r}") from None
        for d, position in enumerate(self.drive_positions):
            s = master.slaves[position]
            rx, tx = self._layout(self.rx_layouts, d), self._layout(self.tx_layouts, d)
            out_len, in_len = len(s.output), len(s.input)
            if (out_len, in_len) != (rx.size, tx.size):
                raise LinkError(
                    f"{self.ifname}: drive {self.drive_names[d]} (slave {position}) maps {out_len} output / "
                    f"{in_len} input bytes, its PDO mapping says {rx.size} / {tx.size}"
                )
            for needed, lay, what in (
                (("controlword", "target_torque"), rx, "RxPDO"),
                (("statusword", "position"), tx, "TxPDO"),
            ):
                missing = [n for n in needed if n not in lay.names]
                if missing:
                    raise LinkError(
                        f"{self.ifname}: drive {self.drive_names[d]} (slave {position}): {', '.join(missing)} "
                        f"not in its {what} mapping; a CST run needs them"
                    )
        self._default_image = len(master.slaves) == self.n_drives and all(
            r is not None and r.dtype == pdo.RXPDO and t is not None and t.dtype == pdo.TXPDO
            for r, t in zip(self.rx_layouts, self.tx_layouts)
        )
        self.expected_wkc = master.expected_wkc
        self.io_map_bytes = size  # outputs and inputs: the LRW's data
        self.dc_sync0 = self._read_sync0_grid()
        if master.state_check(_pysoem().SAFEOP_STATE, 50_000) != _pysoem().SAFEOP_STATE:
            self._wait_state(_pysoem().SAFEOP_STATE, self.state_timeout_s, exchange=False)
        return size

    def _read_sync0_grid(self) -> tuple[int, int] | None:
        """SYNC0's start time and cycle as the reference clock (the first slave with SYNC0) holds
        them: SOEM's dc_sync wrote them in the hook (ethercatdc.c ecx_dcsync0)."""
        if self.bus is None:
            return None
        for spec in self.bus.slaves:
            if spec.assign_activate:
                slave = self._open_master().slaves[spec.position]
                start = int.from_bytes(bytes(slave._fprd(REG_SYNC0_START, 8, 50_000)), "little")
                cycle = int.from_bytes(bytes(slave._fprd(REG_SYNC0_CYCLE, 4, 50_000)), "little")
                if cycle <= 0:
                    raise LinkError(
                        f"{self.ifname}: slave {spec.position}: SYNC0 cycle 0x09A0 reads 0 after dc_sync"
                    )
                return start, cycle
        return None

    @property
    def dc_time_ns(self) -> int:
        """The DC system time the last frame brought back (pysoem master.dc_time)."""
        return int(self._open_master().dc_time)

    def read_sync_errors(self) -> list[dict]:
        """Each DC drive's 0x1C32:0B (SM event missed), :0C (cycle time too small), :20 (sync
        error), read over SDO once (diagnostics: a drive that does not answer is named, not
        retried, so a lost bus costs one mailbox timeout a drive)."""
        if self.master is None or self.bus is None:
            return []
        pysoem = _pysoem()
        found = []
        try:
            self.master.read_state()
        except Exception:  # noqa: BLE001 - then every slave reads as state 0 below
            pass
        for d, spec in enumerate(self.bus.drives):
            if not spec.assign_activate:
                continue
            item: dict = {"drive": d, "joint": self.drive_names[d], "position": spec.position}
            slave = self.master.slaves[spec.position]
            if spec.position not in self._emergency_sink:
                # an emergency waiting in the mailbox would otherwise come out of sdo_read as an
                # exception; kept for the record, read_emergencies() reports its own
                slave.add_emergency_callback(self.late_emergencies.append)
                self._emergency_sink.add(spec.position)
            if slave.state & 0x0F not in (2, 4, 8):  # no mailbox without PRE-OP, SAFE-OP or OP
                item["error"] = f"not read (AL state {al_state_name(slave.state)})"
                found.append(item)
                continue
            for sub, name, size in SYNC_ERROR_ENTRIES:
                try:
                    data = slave.sdo_read(0x1C32, sub, size, release_gil=self.release_gil)
                    item[name] = int.from_bytes(bytes(data)[:size], "little")
                except (pysoem.SdoError, pysoem.WkcError, pysoem.MailboxError, pysoem.PacketError) as error:
                    what = (
                        f"abort 0x{error.abort_code:08X}"
                        if hasattr(error, "abort_code")
                        else type(error).__name__
                    )
                    item["error"] = f"0x1C32:{sub:02X} unreadable ({what})"
                    break
            found.append(item)
        return found

    def _to_op(self) -> None:
        pysoem = _pysoem()
        master = self._open_master()
        rx = pdo.rx_image(self.n_drives)
        rx["mode"] = cia402.MODE_CST
        self._write_outputs(rx)
        # Inputs valid in SAFE-OP; exchange once before asking for OP (drives may require it).
        master.send_processdata(release_gil=self.release_gil)
        master.receive_processdata(self.receive_timeout_us, release_gil=self.release_gil)
        master.state = pysoem.OP_STATE
        master.write_state()
        self._wait_state(pysoem.OP_STATE, self.state_timeout_s, exchange=True)
        self.cycles = 0
        self.al_state[:] = al.OP  # every slave reported OP
        self.al_status_code[:] = 0
        self._missing = self._burst_read = False

    def _wait_state(self, state: int, timeout_s: float, exchange: bool) -> None:
        master = self._open_master()
        deadline = time.monotonic() + timeout_s
        while True:
            if exchange:
                master.send_processdata(release_gil=self.release_gil)
                master.receive_processdata(self.receive_timeout_us, release_gil=self.release_gil)
            if master.state_check(state, 1000) == state:
                return
            if time.monotonic() > deadline:
                break
            if not exchange:
                time.sleep(0.001)
        master.read_state()
        raise LinkError(
            f"{self.ifname}: {al_state_name(state)} not reached within {timeout_s:.1f} s: "
            + self.describe_states()
        )

    # -- diagnostics ----------------------------------------------------------------------------
    def read_emergencies(self) -> list[str]:
        """The CoE emergencies waiting in the drives' mailboxes (SOEM reads a mailbox only when
        asked; pysoem raises each as ``Emergency``), as text, oldest first. Costs mailbox frames:
        for after a fault, not for the cycle."""
        if self.master is None:
            return []
        found: list[str] = []
        for j, (position, name) in enumerate(zip(self.drive_positions, self.drive_names)):
            slave = self.master.slaves[position]

            def note(emcy, j=j, name=name) -> None:
                code = emcy.error_code
                what = "cleared" if code == 0 else error_text(code)
                found.append(
                    f"drive {j} ({name}) EMCY 0x{code:04X} ({what}), error register 0x{emcy.error_reg:02X}"
                )

            slave.add_emergency_callback(note)
            for _ in range(EMERGENCIES_PER_SLAVE):
                try:
                    if slave.mbx_receive() <= 0:
                        break  # mailbox empty
                except Exception:  # the bus may be gone: what was read stands
                    break
        return found

    def describe_states(self) -> str:
        """Each drive's AL state and AL status code, as text (reads the states first)."""
        if self.master is None:
            return "link not open"
        try:
            # A reply lost or late on a busy host reads as state 0 or garbage: read again until every
            # slave reports a state that exists.
            for _ in range(STATE_READ_ATTEMPTS):
                self.master.read_state()
                if all(s.state & 0x0F in (1, 2, 3, 4, 8) for s in self.master.slaves):
                    break
                time.sleep(0.01)
        except Exception as error:  # the bus may be gone: say so instead of masking the first error
            return f"AL states unreadable ({error!r})"
        parts = []
        names = dict(zip(self.drive_positions, self.drive_names))
        for i, s in enumerate(self.master.slaves):
            code = s.al_status
            who = (
                f"drive {names[i]} (slave {i})"
                if i in names and self.bus
                else f"drive {i}"
                if i in names
                else f"slave {i} ({s.name})"
            )
            text = f"{who}: {al_state_name(s.state)}"
            if code:
                text += f", AL status code 0x{code:04X} ({al_status_text(code)})"
            parts.append(text)
        if self.dc_sync0 is not None:  # DC drives: what their sync error counters say now
            self.sync_errors = self.read_sync_errors()
            parts.append("sync error counters (0x1C32): " + format_sync_errors(self.sync_errors, every=True))
        return "; ".join(parts)

    @staticmethod
    def _describe_mailbox_error(error) -> str:
        if hasattr(error, "abort_code"):
            return (
                f"drive {error.slave_pos - 1}: SDO 0x{error.index:04X}:{error.subindex:02X} abort "
                f"0x{error.abort_code:08X} ({error.desc})"
            )
        if hasattr(error, "desc"):
            return f"drive {error.slave_pos - 1}: mailbox error {error.error_code} ({error.desc})"
        if hasattr(error, "error_code"):
            return f"drive {error.slave_pos - 1}: packet error {error.error_code}"
        return repr(error)

    # -- acyclic --------------------------------------------------------------------------------
    def _slave(self, drive: int):
        if self.master is None or not self.master.slaves:
            raise LinkError("link is not open: call open() first")
        if not 0 <= drive < len(self.drive_positions):
            raise LinkError(f"drive {drive} out of range 0..{len(self.drive_positions) - 1}")
        return self.master.slaves[self.drive_positions[drive]]

    def _sdo(self, call, drive: int, index: int, subindex: int, *args):
        pysoem = _pysoem()
        for attempt in range(1, SDO_ATTEMPTS + 1):
            try:
                return call(index, subindex, *args, release_gil=self.release_gil)
            except pysoem.SdoError as error:
                raise SdoAbort(error.abort_code, index, subindex, drive, detail=error.desc) from None
            except pysoem.WkcError as error:
                # No answer within SOEM's retries (a lost frame): reads and these writes are
                # idempotent, so the transfer is tried again before giving up.
                if attempt == SDO_ATTEMPTS:
                    raise LinkError(
                        f"drive {drive}: SDO 0x{index:04X}:{subindex:02X}: no answer from the drive "
                        f"in {SDO_ATTEMPTS} attempts (working counter {error.wkc}); mailbox timeout?"
                    ) from None
            except (pysoem.MailboxError, pysoem.PacketError) as error:
                raise LinkError(
                    f"SDO 0x{index:04X}:{subindex:02X}: {self._describe_mailbox_error(error)}"
                ) from None
        raise AssertionError("unreachable")

    def read_parameter(self, drive: int, index: int, subindex: int = 0):
        slave = self._slave(drive)
        data = self._sdo(slave.sdo_read, drive, index, subindex)
        kind = object_type(index, subindex)
        if kind == "str":
            return bytes(data).rstrip(b"\x00").decode("utf-8", "replace")
        signed = kind is not None and kind[1] == "i"
        return int.from_bytes(bytes(data), "little", signed=signed)

    def write_parameter(self, drive: int, index: int, subindex: int, value) -> None:
        slave = self._slave(drive)
        kind = object_type(index, subindex)
        if isinstance(value, (bytes, bytearray)):
            data = bytes(value)
        elif kind == "str" or isinstance(value, str):
            data = str(value).encode()
        else:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise TypeError(f"0x{index:04X}:{subindex:02X}: value must be an integer, got {value!r}")
            value = int(value)
            if kind is not None:
                size, signed = np.dtype(kind).itemsize, np.dtype(kind).kind == "i"
            else:  # unknown object: learn its size from the drive
                size, signed = len(self._sdo(slave.sdo_read, drive, index, subindex)), value < 0
            try:
                data = value.to_bytes(size, "little", signed=signed or value < 0)
            except OverflowError:
                raise SdoAbort(
                    0x06090030, index, subindex, drive, detail=f"{value} does not fit {size} bytes"
                ) from None
        self._sdo(slave.sdo_write, drive, index, subindex, data)

    # -- cyclic ---------------------------------------------------------------------------------
    def _layout(self, layouts: list[Layout | None], drive: int) -> Layout:
        """A drive's mapping as read back in PRE-OP by the setup hook."""
        lay = layouts[drive]
        if lay is None:
            raise LinkError(
                f"{self.ifname}: drive {drive}: PDO mapping not read back in PRE-OP (open() the link first)"
            )
        return lay

    def _write_outputs(self, rx: np.ndarray) -> None:
        slaves = self._open_master().slaves
        if self._default_image:  # the mapping is transport/pdo.py's record: bytes as they are
            raw = (
                rx.tobytes() if rx.dtype == pdo.RXPDO else np.ascontiguousarray(rx, dtype=pdo.RXPDO).tobytes()
            )
            for i, s in enumerate(slaves):
                s.output = raw[i * RX_SIZE : (i + 1) * RX_SIZE]
            return
        for d, position in enumerate(self.drive_positions):
            lay = self._layout(self.rx_layouts, d)
            record = np.zeros(1, dtype=lay.dtype)
            for name in lay.names:
                if name in RX_NAMES:
                    record[name] = rx[name][d]
            slaves[position].output = record.tobytes()

    def _read_inputs(self) -> np.ndarray:
        slaves = self._open_master().slaves
        if self._default_image:
            return np.frombuffer(
                b"".join(s.input for s in slaves), dtype=pdo.TXPDO
            )  # read-only, as parse_image
        tx = pdo.tx_image(self.n_drives)
        for d, position in enumerate(self.drive_positions):
            lay = self._layout(self.tx_layouts, d)
            record = np.frombuffer(slaves[position].input, dtype=lay.dtype, count=1)
            for name in lay.names:
                if name in TX_NAMES:
                    tx[name][d] = record[name][0]
        return tx

    def slave_inputs(self, position: int) -> bytes:
        """The input bytes of any slave (e.g. an I/O terminal), as the last frame brought them."""
        return bytes(self._open_master().slaves[position].input)

    def slave_outputs(self, position: int, data: bytes) -> None:
        self._open_master().slaves[position].output = bytes(data)

    def exchange(self, rx: np.ndarray) -> np.ndarray:
        self.send(rx)
        return self.receive()

    def send(self, rx: np.ndarray) -> None:
        """The first half of a cycle: outputs into the process image, the LRW frame out."""
        if self.master is None:
            raise LinkError("link is not open: call open() first")
        if rx.shape != (self.n_drives,):
            raise ValueError(f"rx must be {self.n_drives} RxPDO records, got shape {rx.shape}")
        if self.estop_active:
            rx = rx.copy()
            rx["controlword"] = cia402.CONTROLWORD_FOR[cia402.Command.QUICK_STOP]
        self._write_outputs(rx)
        self._sent_ns = time.monotonic_ns()
        self.master.send_processdata(release_gil=self.release_gil)

    def _check_estop(self) -> None:
        slaves = self._open_master().slaves
        pressed = any(
            not (bytes(slaves[p].input[:1]) or b"\x00")[0] >> bit & 1 for p, bit in self.estop_inputs
        )
        if pressed and not self.estop_active:
            log.warning("%s: e-stop input open: quick stop on every drive", self.ifname)
        self.estop_active = pressed
        self.estop_cycles += pressed

    def receive(self) -> np.ndarray:
        """The frame back, with a working-counter check; the drives' inputs.

        A missing frame or a short working counter raises FrameMissed (the link stays usable: the
        next send() goes out as usual); the loop's lost-frame policy decides how many to tolerate.
        ``al_state`` / ``al_status_code`` follow (transport/link.py): OP on a full working counter,
        read from the slaves at the first short one of a burst of misses."""
        wkc = self._open_master().receive_processdata(self.receive_timeout_us, release_gil=self.release_gil)
        self.round_trip_ns = time.monotonic_ns() - self._sent_ns
        self.cycles += 1
        if wkc != self.expected_wkc:
            self.wkc_errors += 1
            self._missing = True
            # A frame with a short working counter: which drives left OP, and why? The AL states are
            # read once per burst of misses, at its first short counter, as SOEM's simple_test
            # ecatcheck does (ecx_readstate: a BRD of 0x0130 and, with a slave in error, FPRDs of
            # each slave's status and code). Those are frames the cycle does not otherwise spend,
            # so never with a full counter and not again until one has come back. No frame at all
            # (wkc < 0): the last known states stand; a read would wait for its timeout too.
            if wkc >= 0 and not self._burst_read:
                self._burst_read = True
                self._read_al_states()
            what = "no frame came back" if wkc < 0 else "drives did not all exchange process data"
            raise FrameMissed(
                f"{self.ifname}: cycle {self.cycles}: working counter {wkc}, expected "
                f"{self.expected_wkc} ({what})",
                working_counter=wkc,
                expected=self.expected_wkc,
            )
        if self._missing:
            # A full working counter: every drive exchanged process data, so every one is in OP (an
            # LRW counts +3 per slave in OP; a SAFE-OP slave does not take outputs).
            self._missing = self._burst_read = False
            self.al_state[:] = al.OP
            self.al_status_code[:] = 0
        if self.estop_inputs:
            self._check_estop()
        return self._read_inputs()

    def _read_al_states(self) -> None:
        """Each drive's AL status and AL status code into al_state / al_status_code (0 where the
        read failed: not known)."""
        master = self._open_master()
        self.al_state_reads += 1
        try:
            master.read_state()
            slaves = master.slaves
            for d, position in enumerate(self.drive_positions):
                self.al_state[d] = slaves[position].state & 0xFF
                self.al_status_code[d] = slaves[position].al_status & 0xFFFF
        except Exception as error:  # noqa: BLE001 - the bus may be going: the miss is what counts
            log.warning("%s: reading the AL states failed: %s", self.ifname, error)
            self.al_state[:] = al.UNKNOWN
            self.al_status_code[:] = 0

    # -- shutdown -------------------------------------------------------------------------------
    def collect_sync_errors(self) -> list[dict]:
        """The DC drives' sync error counters into `sync_errors` (and returned), the bus taken to
        SAFE-OP first: the counters take mailbox frames, which would starve the SM watchdog in OP;
        SAFE-OP has no output watchdog. close() does it unless it was done."""
        master, pysoem = self.master, _pysoem()
        try:
            if master is not None and master.slaves:
                master.state = pysoem.SAFEOP_STATE
                master.write_state()
                master.state_check(pysoem.SAFEOP_STATE, 50_000)
                self.sync_errors = self.read_sync_errors()
                self._sync_errors_collected = True
        except Exception as error:  # the bus may be gone: what was read stands
            log.warning("%s: reading the sync error counters failed: %s", self.ifname, error)
        return self.sync_errors

    def close(self) -> None:
        master, self.master = self.master, None
        if master is None:
            return
        pysoem = _pysoem()
        if self.dc_sync0 is not None and not self._sync_errors_collected:
            self.master = master
            try:
                self.collect_sync_errors()
            finally:
                self.master = None
        try:
            if master.slaves:
                master.state = pysoem.INIT_STATE | pysoem.STATE_ACK  # ack: also leaves an error state
                master.write_state()
                master.state_check(pysoem.INIT_STATE, 500_000)
        except Exception as error:  # the bus may be gone; closing must still release the socket
            log.warning("%s: returning to INIT failed: %s", self.ifname, error)
        finally:
            master.close()

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()


def format_sync_errors(items: list[dict], every: bool = False) -> str:
    """One drive's counters per part: "joint2 (slave 1) SM event missed 3, ..."; drives whose
    counters are all 0 only with ``every`` (then "all 0" when none counted)."""
    parts = []
    for item in items:
        counts = ", ".join(f"{name} {item[name]}" for _, name, _ in SYNC_ERROR_ENTRIES if item.get(name))
        where = f"{item['joint']} (slave {item['position']})"
        if "error" in item:
            parts.append(f"{where} {counts + ', ' if counts else ''}{item['error']}")
        elif counts:
            parts.append(f"{where} {counts}")
    if not parts and every:
        return "all 0" if items else "no DC drive"
    return "; ".join(parts)


# -- commissioning ------------------------------------------------------------------------------------
def scan_bus(ifname: str, release_gil: bool = True) -> dict:
    """What is on the wire, for `hil bus scan`: per slave position, identity, name, AL state and
    status code, mailbox protocols, DC capability, PDO assignment and mapping (CoE), and for CiA-402
    drives 0x6076/0x6072/0x608F/0x6091/0x6502 and the sync modes they support (0x1C32:04).

    SOEM's config_init resets every slave to INIT and brings it to PRE-OP; the scan returns them to
    INIT at the end and says so in `state_note` (a state found before the scan cannot be read
    through pysoem)."""
    pysoem = _pysoem()
    _patient_soem(pysoem)
    master = pysoem.Master()
    try:
        master.open(ifname)
    except ConnectionError as error:
        raise LinkError(f"{ifname}: cannot open the interface for EtherCAT ({error}); root?") from None
    found = []
    try:
        count = master.config_init(release_gil=release_gil)
        if count <= 0:
            raise LinkError(f"{ifname}: no EtherCAT slave answered (config_init returned {count})")
        master.read_state()
        for position, s in enumerate(master.slaves):
            found.append(_scan_slave(pysoem, position, s))
    finally:
        try:
            if master.slaves:
                master.state = pysoem.INIT_STATE | pysoem.STATE_ACK
                master.write_state()
                master.state_check(pysoem.INIT_STATE, 500_000)
        finally:
            master.close()
    return {
        "ifname": ifname,
        "slaves": found,
        "state_note": "config_init reset the slaves to INIT and took them to PRE-OP; left in INIT",
    }


def _scan_slave(pysoem, position: int, s) -> dict:
    def word(address: int) -> int:
        return int.from_bytes(bytes(s.eeprom_read(address))[:2], "little")

    def read(index: int, sub: int, size: int = 4) -> int | None:
        for _ in range(SDO_ATTEMPTS):
            try:
                return int.from_bytes(bytes(s.sdo_read(index, sub, size)), "little")
            except pysoem.WkcError:
                continue
            except (pysoem.SdoError, pysoem.MailboxError, pysoem.PacketError):
                return None
        return None

    protocols = word(0x1C)
    info = {
        "position": position,
        "vendor_id": s.man,
        "product_id": s.id,
        "revision": s.rev,
        "name": s.name,
        "state": al_state_name(s.state),
        "al_status_code": s.al_status,
        "al_status_text": al_status_text(s.al_status) if s.al_status else "",
        "mailbox": [
            name
            for bit, name in ((0x01, "AoE"), (0x02, "EoE"), (0x04, "CoE"), (0x08, "FoE"), (0x10, "SoE"))
            if protocols & bit
        ],
        "dc": bool(int.from_bytes(bytes(s._fprd(0x0008, 2, 50_000)), "little") & 0x04),
        "rpdo": [],
        "tpdo": [],
        "drive": None,
        "sync_modes": None,
    }
    if not protocols & 0x04:
        return info
    for key, assign in (("rpdo", 0x1C12), ("tpdo", 0x1C13)):
        count = read(assign, 0, 1)
        for k in range(1, (count or 0) + 1):
            index = read(assign, k, 2)
            if index is None:  # the assignment entry did not read: its PDO cannot be found
                info[key].append({"index": None, "entries": []})
                continue
            n = read(index, 0, 1) or 0
            entries = [read(index, j) or 0 for j in range(1, n + 1)]
            info[key].append(
                {"index": index, "entries": [(v >> 16, v >> 8 & 0xFF, v & 0xFF) for v in entries]}
            )
    device_type = read(0x1000, 0)
    if device_type is not None and device_type & 0xFFFF == 402:
        params = {
            "rated_torque_mnm": read(cia402.RATED_TORQUE, 0),
            "max_torque_permille": read(cia402.MAX_TORQUE, 0, 2),
            "encoder_increments": read(cia402.POSITION_ENCODER_RESOLUTION, 1),
            "encoder_motor_revolutions": read(cia402.POSITION_ENCODER_RESOLUTION, 2),
            "gear_motor_revolutions": read(cia402.GEAR_RATIO, 1),
            "gear_shaft_revolutions": read(cia402.GEAR_RATIO, 2),
            "supported_modes": read(cia402.SUPPORTED_DRIVE_MODES, 0),
        }
        info["drive"] = params
    info["sync_modes"] = read(0x1C32, 4, 2)
    return info


def bus_from_scan(scan: dict, joints: list[str], cycle_ns: int, source: str = "scan") -> BusDescription:
    """A starting bus description from what scan_bus found: drives (CiA 402) take the joints in bus
    order; DC SYNC0 where a drive supports no free run (0x1C32:04 bit 0 clear); mapping as found."""
    from transport.bus import CIA402_FIELDS, Channel, PdoSpec

    def channels(entries):
        out = []
        for index, sub, bits in entries:
            known = CIA402_FIELDS.get(index)
            kind = known[1] if known and sub == 0 else {8: "uint8", 16: "uint16", 32: "uint32"}[bits]
            out.append(Channel(index, sub, kind))
        return tuple(out)

    slaves, joint = [], 0
    for item in scan["slaves"]:
        is_drive = item["drive"] is not None
        role = (
            "drive"
            if is_drive
            else ("io" if item["rpdo"] or item["tpdo"] or not item["mailbox"] else "passive")
        )
        name = None
        if is_drive:
            if joint >= len(joints):
                raise LinkError(f"{source}: more drives on the bus than joints ({len(joints)})")
            name, joint = joints[joint], joint + 1
        modes = item["sync_modes"]
        needs_dc = item["dc"] and modes is not None and not modes & 0x0001
        slaves.append(
            SlaveSpec(
                position=item["position"],
                role=role,
                vendor_id=item["vendor_id"],
                product_id=item["product_id"],
                joint=name,
                name=item["name"],
                assign_activate=0x0300 if needs_dc else 0,
                rpdo=tuple(PdoSpec(p["index"], channels(p["entries"])) for p in item["rpdo"])
                if is_drive
                else (),
                tpdo=tuple(PdoSpec(p["index"], channels(p["entries"])) for p in item["tpdo"])
                if is_drive
                else (),
            )
        )
    return BusDescription(tuple(slaves), cycle_ns, 0, source)


def compare_bus(scan: dict, bus: BusDescription) -> list[str]:
    """Every difference between what is on the wire and the bus description, one line each."""
    diffs = []
    found = scan["slaves"]
    if len(found) != len(bus.slaves):
        diffs.append(
            f"{len(found)} slaves on the wire, the bus description ({bus.source}) has {len(bus.slaves)}"
        )
    for spec, item in zip(bus.slaves, found):
        where = f"slave {spec.position} ({item['name']})"
        if spec.vendor_id is not None and item["vendor_id"] != spec.vendor_id:
            diffs.append(f"{where}: vendor id 0x{item['vendor_id']:08X}, expected 0x{spec.vendor_id:08X}")
        if spec.product_id is not None and item["product_id"] != spec.product_id:
            diffs.append(
                f"{where}: product code 0x{item['product_id']:08X}, expected 0x{spec.product_id:08X}"
            )
        if spec.role == "drive" and item["drive"] is None:
            diffs.append(f"{where}: expected a CiA-402 drive for {spec.joint}, 0x1000 says otherwise")
        if spec.assign_activate and not item["dc"]:
            diffs.append(f"{where}: assign_activate 0x{spec.assign_activate:04X} but the slave has no DC")
        for key in ("rpdo", "tpdo"):
            want = [
                (p.index, [(c.index, c.sub_index, c.bits) for c in p.channels]) for p in getattr(spec, key)
            ]
            have = [(p["index"], [tuple(e) for e in p["entries"]]) for p in item[key]]
            if want and want != have:
                diffs.append(
                    f"{where}: {key} on the slave {_fmt_pdos(have)}, the description writes {_fmt_pdos(want)} in PRE-OP"
                )
    return diffs


def _fmt_pdos(pdos) -> str:
    return (
        "; ".join(
            f"0x{i:04X} = [" + ", ".join(f"0x{x:04X}:{s:02X}/{b}" for x, s, b in e) + "]" for i, e in pdos
        )
        or "none"
    )


def format_scan(scan: dict) -> str:
    lines = [f"{scan['ifname']}: {len(scan['slaves'])} slaves ({scan['state_note']})"]
    for item in scan["slaves"]:
        code = (
            f", AL status 0x{item['al_status_code']:04X} ({item['al_status_text']})"
            if item["al_status_code"]
            else ""
        )
        lines.append(
            f"  {item['position']}: {item['name']}  vendor 0x{item['vendor_id']:08X} product 0x{item['product_id']:08X} "
            f"rev 0x{item['revision']:08X}  {item['state']}{code}  mailbox {'/'.join(item['mailbox']) or 'none'}  "
            f"DC {'yes' if item['dc'] else 'no'}"
        )
        for key in ("rpdo", "tpdo"):
            if item[key]:
                lines.append(f"     {key}: {_fmt_pdos([(p['index'], p['entries']) for p in item[key]])}")
        if item["drive"]:
            d = item["drive"]
            lines.append(
                f"     drive: 0x6076 {d['rated_torque_mnm']} mN·m, 0x6072 {d['max_torque_permille']} ‰, "
                f"0x608F {d['encoder_increments']}/{d['encoder_motor_revolutions']}, "
                f"0x6091 {d['gear_motor_revolutions']}/{d['gear_shaft_revolutions']}, "
                f"0x6502 0x{(d['supported_modes'] or 0):08X}, 0x1C32:04 0x{(item['sync_modes'] or 0):04X}"
            )
    return "\n".join(lines)
