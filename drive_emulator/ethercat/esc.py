"""One emulated EtherCAT slave controller (ESC) with its slave firmware: register space, SII EEPROM
interface, AL state machine, sync managers, FMMUs, mailbox with CoE, SM watchdog.

Register map and behaviour follow what SOEM 1.4 (pysoem) uses (ESC registers: Beckhoff ESC datasheet
section II; access sequence: SOEM ethercatconfig.c ecx_config_init/ecx_config_map_group, ethercatmain.c):
- 8 KiB address space: registers below 0x1000, process RAM 0x1000–0x1FFF;
- master-read-only registers (type, DL status, AL status/code, PDI control, SM status and PDI
  control bytes, watchdog status) keep their value when written;
- EEPROM reads complete synchronously (BUSY never set), 8-byte reads (0x0502 bit 6);
- mailbox SM0 (master → slave) is processed as soon as its last byte is written; the reply goes to
  SM1, which is "full" until the master has read its last byte; a read of an empty SM1 or a write
  into a full SM0 is not executed and does not count in the WKC; repeat request (0x080E bit 1)
  re-posts the last reply and is acknowledged in 0x080F bit 1;
- process data SMs: inputs (SM3) are readable from SAFE-OP, outputs (SM2) writable in OP only (as a
  slave stack enables them: SAFE-OP answers with WKC 1 per drive instead of 3); a write that covers
  the last byte of SM2 completes the buffer: outputs fresh, and the watchdog is retriggered if the SM
  control byte has bit 6 set;
- SM watchdog (ESC datasheet, registers 0x0400/0x0420/0x0440): (0x0400 + 2) × 40 ns × 0x0420 without a complete SM2 write in OP → SAFE-OP + error,
  AL status code 0x001B (0x0440 bit 0 cleared, 0x0442 counts);
- FMMUs: byte-granular logical ↔ physical mapping (start/stop bits are not modelled; SOEM maps
  byte-aligned PDOs byte-wise).
- distributed clocks (0x0008 bit 2, 64-bit, as the ET1100 this ESC reports in 0x0000): a local
  clock per ESC that runs from its own power-on value at its own drift (a few ppm, made up per
  position); a write to 0x0900 latches the receive times of ports 0/1 (0x0900/0x0904, the frame
  passes PASS_DELAY_NS per ESC on the way out and back) and the 64-bit processing-unit time 0x0918;
  0x0910 reads local time + offset 0x0920; a write to 0x0910 (ARMW/FRMW from the reference clock)
  compares written + delay 0x0928 with its own system time, keeps the difference in 0x092C and
  steers its clock towards it (the ESC's drift control, here a first-order correction); SYNC0 runs
  from 0x0990 every 0x09A0 ns once 0x0981 bits 0 and 1 are set with 0x0980 = 0 (ECAT access);
  0x098E bit 0 tells a pulse happened, 0x0990 then reads the next pulse time (Beckhoff ESC
  datasheet section II, registers 0x0900-0x09A7; SOEM 1.4 ethercatdc.c);
- firmware strictness per profile (DeviceDescription.dc): a drive that requires DC refuses
  SAFE-OP → OP with AL status code 0x0030 unless SYNC0 is active with a cycle of at least its
  minimum (and equal to 0x1C32:02 when the master wrote one); a device without DC refuses OP with
  0x0030 when SYNC0 was activated;
- PDOs: assignment and mapping objects over CoE (mapping.py); the process image follows them.
"""

from __future__ import annotations

import struct
import time
from collections import deque
from collections.abc import Callable

from drive_emulator.ethercat.coe import CoeServer
from drive_emulator.ethercat.device import DeviceDescription
from drive_emulator.ethercat.mapping import PdoConfig
from transport import pdo

MEM_SIZE = 0x2000
EEPROM_MAX_BYTES = (
    65536  # a 512 Kbit EEPROM; a write beyond is ignored (a 32-bit word address once took 8 GB)
)
MAILBOX_QUEUE_MAX = 16  # replies waiting for SM1 beyond this are dropped and counted (a flood)
PROCESS_RAM = 0x1000

ESC_TYPE = 0x11  # ET1100
# 0x0008: bit 0 byte-oriented FMMU (what is modelled), bit 2 DC available, bit 3 DC 64 bit.
ESC_FEATURES = 0x000D

REG_STATION = 0x0010
REG_ALIAS = 0x0012
REG_DL_CONTROL = 0x0100
REG_DL_STATUS = 0x0110
REG_AL_CONTROL = 0x0120
REG_AL_STATUS = 0x0130
REG_AL_CODE = 0x0134
REG_PDI_CONTROL = 0x0140
REG_WD_DIVIDER = 0x0400
REG_WD_PDI = 0x0410
REG_WD_PD = 0x0420
REG_WD_STATUS = 0x0440
REG_WD_COUNTER = 0x0442
REG_EEP_CONFIG = 0x0500
REG_EEP_CONTROL = 0x0502
REG_EEP_ADDRESS = 0x0504
REG_EEP_DATA = 0x0508
REG_FMMU = 0x0600
REG_SM = 0x0800
REG_DC_RECEIVE = 0x0900  # port 0..3 receive times, u32 each
REG_DC_SYSTIME = 0x0910  # u64
REG_DC_RECEIVE_PU = 0x0918  # u64, ECAT processing unit receive time
REG_DC_OFFSET = 0x0920  # u64
REG_DC_DELAY = 0x0928  # u32
REG_DC_DIFF = 0x092C  # u32, bit 31: local copy larger than the received time
REG_DC_CYCLIC_UNIT = 0x0980
REG_DC_ACTIVATION = 0x0981
REG_DC_SYNC0_STATUS = 0x098E
REG_DC_START0 = 0x0990  # u64; reads the next SYNC0 pulse once active
REG_DC_CYCLE0 = 0x09A0  # u32 ns
REG_DC_CYCLE1 = 0x09A4  # u32 ns
PASS_DELAY_NS = 300  # one ESC's forwarding plus a short cable (made up, of the usual order)
U64 = (1 << 64) - 1
N_FMMU = 16
N_SM = 16

EEP_R64 = 0x0040
EEP_CMD_READ = 1
EEP_CMD_WRITE = 2

INIT, PREOP, BOOT, SAFEOP, OP = 1, 2, 3, 4, 8
AL_ERROR = 0x10
STATE_NAMES = {INIT: "INIT", PREOP: "PRE-OP", BOOT: "BOOT", SAFEOP: "SAFE-OP", OP: "OP"}

# AL status codes (ETG.1000.6 Table 11; SOEM ethercatprint.c).
AL_INVALID_STATE_CHANGE = 0x0011
AL_UNKNOWN_STATE = 0x0012
AL_BOOTSTRAP_NOT_SUPPORTED = 0x0013
AL_INVALID_MAILBOX_CONFIG = 0x0016
AL_SM_WATCHDOG = 0x001B
AL_INVALID_OUTPUT_CONFIG = 0x001D
AL_INVALID_INPUT_CONFIG = 0x001E
AL_INVALID_DC_SYNC = 0x0030
AL_SYNC_ERROR = 0x001A  # "Synchronization error": outputs kept missing the SYNC0 window
AL_FATAL_SYNC_ERROR = 0x002C  # "Fatal Sync error": no SYNC0 events any more (SYNC0 switched off in OP)

# SYNC0 supervision as the EtherCAT Slave Stack Code does it (ecatappl.c Sync0_Isr, PDI_Isr,
# CheckIfEcatError): +3 at a SYNC0 event without fresh outputs since the previous one, -1 per good
# cycle, the sync error at 0x10F1:02 (default MAX_SM_EVENT_MISSED = 4, ecatslv.h).
SYNC_ERROR_STEP_MISS = 3
SYNC_ERROR_LIMIT_DEFAULT = 4
CALC_AND_COPY_NS = 20_000  # 0x1C32:06

SM_FULL = 0x08


def _read_only_mask() -> bytes:
    ro = bytearray(PROCESS_RAM)
    for start, end in (
        (0x0000, 0x0010),
        (REG_DL_STATUS, REG_DL_STATUS + 2),
        (REG_AL_STATUS, REG_AL_STATUS + 6),
        (REG_PDI_CONTROL, REG_PDI_CONTROL + 2),
        (REG_WD_STATUS, REG_WD_STATUS + 2),
        (REG_DC_RECEIVE, REG_DC_SYSTIME + 8),  # latched / computed: a write only triggers
        (REG_DC_RECEIVE_PU, REG_DC_RECEIVE_PU + 8),
        (REG_DC_DIFF, REG_DC_DIFF + 4),
        (REG_DC_SYNC0_STATUS, REG_DC_SYNC0_STATUS + 2),
    ):
        ro[start:end] = b"\x01" * (end - start)
    for n in range(N_SM):
        ro[REG_SM + 8 * n + 5] = 1  # status
        ro[REG_SM + 8 * n + 7] = 1  # PDI control
    return bytes(ro)


READ_ONLY = _read_only_mask()


def _overlaps(addr: int, end: int, start: int, stop: int) -> bool:
    return addr < stop and start < end


class Esc:
    """ESC number `position` (0-based) of a chain of `chain_length`."""

    def __init__(
        self,
        position: int,
        chain_length: int,
        desc: DeviceDescription,
        sii: bytes,
        coe: CoeServer,
        now: Callable[[], float] = time.monotonic,
    ):
        self.position = position
        self.chain_length = chain_length
        self.desc = desc
        self.sii = bytearray(sii)
        self.coe = coe
        self.now = now
        self.mem = bytearray(MEM_SIZE)
        self.on_state: Callable[[Esc, int, int, bool], None] = lambda esc, old, new, watchdog: None
        # Called when what a logical datagram does here may change (an FMMU or SM register written,
        # the AL status changed): the chain drops its per-frame plans.
        self.on_mapping: Callable[[], None] = lambda: None
        self.outputs_fresh = False
        self.watchdog_trips = 0
        self._sms_cache: list | None = None
        self._pd_sms: dict | None = None
        self._fmmu_cache: list | None = None
        self._replies: deque[bytes] = deque()
        self.mailbox_drops = 0
        self._last_reply: bytes | None = None
        self._wd_last = 0.0
        # Local clock: its own power-on value and drift (few ppm, fixed per position, made up).
        self.drift_ppm = float((position * 7) % 9 - 4) + 0.5
        self._clock_t0 = now()
        self._clock_start_ns = 1_000_000_000 * (position + 1) + 123_457 * position
        self._clock_correction_ns = 0
        self.sync0_active = False
        self.frame_time_s: float | None = None
        self.configured_cycle_ns = 0  # 0x1C32:02 as the master wrote it (0: not written)
        self.sync_type_written = 0
        self.sm_event_missed = 0  # 0x1C32:0B: SYNC0 events without fresh outputs since the previous
        self.cycle_time_too_small = 0  # 0x1C32:0C: outputs completed less than CALC_AND_COPY_NS before SYNC0
        self.sync_error_counter = 0  # +3 per miss, -1 per good cycle (the SSC's counter)
        self.sync_error_limit = SYNC_ERROR_LIMIT_DEFAULT  # 0x10F1:02
        self.sync_error = False  # 0x1C32:20 while the counter is at the limit
        # Real time with SYNC0 active (the chain sets sync_latching): the drive takes its outputs
        # and latches its inputs at SYNC0 events, not when a frame passes.
        self.sync_latching = False
        self._next_sync0_ns: int | None = None  # system time of the next SYNC0 event to act on
        self._next_sync0_s: float | None = None  # the same on the monotonic clock (cached)
        self._supervising = False
        self.sync0_skipped = 0
        self._outputs_since_sync0 = False
        self._latched_record: bytes | None = None  # the outputs taken at the last SYNC0 event
        self._input_record: bytes | None = None  # the drive's latest inputs, for the next latch
        self._install_objects()
        coe.mappable = (desc.rx_mappable, desc.tx_mappable)
        self.pdo = PdoConfig(desc, coe.od, lambda: self.state)
        self._zero_record = bytes(pdo.RXPDO.itemsize)
        self._power_on()

    # -- reset ------------------------------------------------------------------------------------
    def _power_on(self) -> None:
        m = self.mem
        m[0x0000] = ESC_TYPE
        m[0x0001] = 0x01  # revision
        struct.pack_into("<H", m, 0x0002, 0x0001)  # build
        m[0x0004], m[0x0005], m[0x0006], m[0x0007] = 8, 8, 8, 0x0F  # FMMUs, SMs, RAM KiB, ports 0/1 MII
        struct.pack_into("<H", m, 0x0008, ESC_FEATURES)
        struct.pack_into("<H", m, REG_ALIAS, struct.unpack_from("<H", self.sii, 8)[0])
        struct.pack_into("<I", m, REG_DL_CONTROL, 0x00000001)
        struct.pack_into("<H", m, REG_DL_STATUS, self._dl_status())
        struct.pack_into("<H", m, REG_AL_CONTROL, INIT)
        struct.pack_into("<H", m, REG_AL_STATUS, INIT)
        struct.pack_into("<H", m, REG_PDI_CONTROL, struct.unpack_from("<H", self.sii, 0)[0])
        struct.pack_into("<H", m, REG_WD_DIVIDER, 2498)
        struct.pack_into("<H", m, REG_WD_PDI, 1000)
        struct.pack_into("<H", m, REG_WD_PD, self.desc.watchdog_time)
        struct.pack_into("<H", m, REG_WD_STATUS, 0x0001)
        struct.pack_into("<H", m, REG_EEP_CONTROL, EEP_R64)

    def _dl_status(self) -> int:
        """PDI operational, PDI watchdog running; port 0 link + communication; port 1 the same unless this is the last
        ESC (loop closed); ports 2, 3 not implemented (closed)."""
        status = 0x0001 | 0x0002 | 0x0010 | 0x0200 | 0x1000 | 0x4000  # bit 1: PDI watchdog reloaded
        if self.position < self.chain_length - 1:
            status |= 0x0020 | 0x0800
        else:
            status |= 0x0400
        return status

    # -- addressing -------------------------------------------------------------------------------
    @property
    def station_address(self) -> int:
        return self.mem[REG_STATION] | self.mem[REG_STATION + 1] << 8

    def addressed_by(self, adp: int) -> bool:
        """Configured-address match: station address, or the alias when DL control bit 24 is set."""
        if adp == self.station_address:
            return True
        return bool(self.mem[REG_DL_CONTROL + 3] & 0x01) and adp == (
            self.mem[REG_ALIAS] | self.mem[REG_ALIAS + 1] << 8
        )

    # -- objects the ESC side owns ----------------------------------------------------------------
    def _install_objects(self) -> None:
        """Sync manager parameters 0x1C32 (outputs) / 0x1C33 (inputs) as ETG.1020 defines them, filled
        from what the master configured; CiA-402 objects a master may map that a CST drive stores
        or reports as zero (target position/velocity, offsets, following error, digital inputs)."""
        od = self.coe.od
        dc = self.desc.dc
        supported = (0x0001 if dc is None or not dc.required else 0) | (0x0004 if dc is not None else 0)
        for index in (0x1C32, 0x1C33):
            od.add_constant(index, 0, "SM parameter count", "u8", 0x20)
            od.add(index, 1, "Sync mode", "u16", self._sync_type, self._write_sync_type)
            od.add(index, 2, "Cycle time", "u32", self._cycle_time, self._write_cycle_time)
            od.add(index, 3, "Shift time", "u32", self._shift_time)
            od.add_constant(index, 4, "Sync modes supported", "u16", supported)
            od.add_constant(index, 5, "Minimum cycle time", "u32", dc.min_cycle_ns if dc else 1_000_000)
            od.add_constant(index, 6, "Calc and copy time", "u32", 20_000)
            od.add_constant(index, 8, "Get cycle time", "u16", 0)
            od.add_constant(index, 9, "Delay time", "u32", 0)
            od.add(index, 10, "Sync0 cycle time", "u32", lambda: self.sync0_cycle_ns)
            od.add(index, 11, "SM event missed", "u16", lambda: min(self.sm_event_missed, 0xFFFF))
            od.add(index, 12, "Cycle time too small", "u16", lambda: min(self.cycle_time_too_small, 0xFFFF))
            od.add(index, 0x20, "Sync error", "u8", lambda: int(self.sync_error))
        if dc is not None:
            od.add_constant(0x10F1, 0, "Error settings", "u8", 2)
            od.add_constant(0x10F1, 1, "Local error reaction", "u32", 0)
            od.add(
                0x10F1, 2, "Sync error counter limit", "u16", lambda: self.sync_error_limit, self._write_limit
            )
        # What the device says it is: the profile's identity (SII and 0x1018 agree), serial kept.
        desc = self.desc
        od.add_constant(0x1008, 0, "Device name", "str", desc.name)
        od.add_constant(0x1018, 1, "Vendor ID", "u32", desc.vendor_id)
        od.add_constant(0x1018, 2, "Product code", "u32", desc.product_code)
        od.add_constant(0x1018, 3, "Revision", "u32", desc.revision)
        store: dict[int, int] = {}
        for index, name, kind, writable in (
            (0x607A, "Target position", "i32", True),
            (0x60FF, "Target velocity", "i32", True),
            (0x60B0, "Position offset", "i32", True),
            (0x60B1, "Velocity offset", "i32", True),
            (0x60F4, "Following error actual value", "i32", False),
            (0x60FD, "Digital inputs", "u32", False),
        ):
            try:
                od.entry(index, 0)
            except Exception:
                store[index] = 0
                setter = (lambda v, i=index: store.__setitem__(i, v)) if writable else None
                od.add(index, 0, name, kind, lambda i=index: store[i], setter)

    def _write_limit(self, value: int) -> None:
        self.sync_error_limit = value  # 0: no sync error reaction (as in the SSC)

    def _sync_type(self) -> int:
        return 2 if self.sync0_active else self.sync_type_written

    def _write_sync_type(self, value: int) -> None:
        from transport.errors import SdoAbort

        allowed = (0, 2) if self.desc.dc is not None else (0,)
        if value not in allowed or self.state != PREOP:
            code = 0x08000022 if self.state != PREOP else 0x06090030
            raise SdoAbort(code, 0x1C32, 1, detail=f"sync mode {value}; supported {allowed}, in PRE-OP")
        self.sync_type_written = value

    def _cycle_time(self) -> int:
        return self.sync0_cycle_ns or self.configured_cycle_ns

    def _write_cycle_time(self, value: int) -> None:
        self.configured_cycle_ns = value

    def _shift_time(self) -> int:
        cycle = self.sync0_cycle_ns
        return self._sync0_start % cycle if cycle else 0

    # -- AL state ---------------------------------------------------------------------------------
    @property
    def al_status(self) -> int:
        return self.mem[REG_AL_STATUS]

    @property
    def state(self) -> int:
        return self.mem[REG_AL_STATUS] & 0x0F

    @property
    def al_status_code(self) -> int:
        return struct.unpack_from("<H", self.mem, REG_AL_CODE)[0]

    def _set_status(self, status: int, code: int) -> None:
        changed = self.mem[REG_AL_STATUS] != status
        if changed:
            self.on_mapping()
        self.mem[REG_AL_STATUS] = status
        struct.pack_into("<H", self.mem, REG_AL_CODE, code)
        if changed and self._input_record is not None:
            # The inputs in the layout now in force (a remap in PRE-OP takes effect here): with
            # SYNC0 latching the next latch is up to SOEM's 100 ms start delay away, and a frame
            # before it read the buffer in the old layout (a joint at 127 rad, seen by hil run).
            self._write_inputs(self._input_record)

    def _al_control(self) -> None:
        value = self.mem[REG_AL_CONTROL]
        requested, ack = value & 0x0F, bool(value & 0x10)
        status = self.mem[REG_AL_STATUS]
        current = status & 0x0F
        if status & AL_ERROR:
            if not ack:
                return  # an error indication is held until the master acknowledges it
            self._set_status(current, 0)
        if requested == current:
            return
        code = self._transition_error(current, requested)
        if code:
            self._set_status(current | AL_ERROR, code)
            return
        if current == PREOP and requested == SAFEOP:  # process data start anew: so do their counts
            self.sm_event_missed = self.cycle_time_too_small = self.sync0_skipped = 0
        self._enter(current, requested)

    def _transition_error(self, current: int, requested: int) -> int:
        if requested == INIT:
            return 0
        if requested == BOOT:
            return AL_BOOTSTRAP_NOT_SUPPORTED
        if requested not in (PREOP, SAFEOP, OP):
            return AL_UNKNOWN_STATE
        if requested == PREOP:
            return self._check_mailbox() if current == INIT else 0
        if requested == SAFEOP:
            if current == PREOP:
                return self._check_process_data()
            return 0 if current == OP else AL_INVALID_STATE_CHANGE
        if current != SAFEOP:  # OP
            return AL_INVALID_STATE_CHANGE
        return self._check_dc()

    def _check_dc(self) -> int:
        """The firmware's look at the DC configuration before OP (AL status code, 0 = fine)."""
        dc = self.desc.dc
        cycle = struct.unpack_from("<I", self.mem, REG_DC_CYCLE0)[0]
        if dc is None:
            return AL_INVALID_DC_SYNC if self.sync0_active else 0
        if not dc.required and not self.sync0_active:
            return 0  # free run
        if not self.sync0_active or cycle < dc.min_cycle_ns:
            return AL_INVALID_DC_SYNC
        if self.configured_cycle_ns and cycle != self.configured_cycle_ns:
            return AL_INVALID_DC_SYNC
        return 0

    def _check_mailbox(self) -> int:
        if not self.desc.mailbox:
            return 0
        for n, direction in ((0, 0x04), (1, 0x00)):
            s, length, control, active = self.sm_registers(n)
            if (
                not active
                or control & 0x0F != 0x02 | direction
                or length < 16
                or s < PROCESS_RAM
                or s + length > MEM_SIZE
            ):
                return AL_INVALID_MAILBOX_CONFIG
        return 0

    def _check_process_data(self) -> int:
        out = self._buffered_sm(write=True)
        if (out[2] - out[1] if out else 0) != self.pdo.outputs_size:
            return AL_INVALID_OUTPUT_CONFIG
        inp = self._buffered_sm(write=False)
        if (inp[2] - inp[1] if inp else 0) != self.pdo.inputs_size:
            return AL_INVALID_INPUT_CONFIG
        return 0

    def _enter(self, old: int, new: int, watchdog: bool = False) -> None:
        self._set_status(new | (AL_ERROR if watchdog else 0), AL_SM_WATCHDOG if watchdog else 0)
        self._sync_supervision_reset(entering_op=new == OP)
        if new == INIT:
            self._mailbox_reset()
        elif old == INIT and new == PREOP:
            self._mailbox_reset()
            self.coe.out_size = self.sm_registers(1)[1]
        if new == OP:
            self._wd_last = self.now()
            self.mem[REG_WD_STATUS] |= 0x01
        self.outputs_fresh = False
        self.on_state(self, old, new, watchdog)

    def leave_op(self, code: int) -> None:
        """An injected fault: the slave drops to SAFE-OP + ERROR with AL status code `code` (it
        stays there until the master acknowledges and requests OP again)."""
        if self.state == OP:
            self._set_status(SAFEOP | AL_ERROR, code)
            self.outputs_fresh = False
            self._sync_supervision_reset(entering_op=False)
            self.on_state(self, OP, SAFEOP, False)

    def emergency(self, error_code: int, error_register: int) -> None:
        """Post a CoE emergency into the mailbox (PRE-OP and above, as a slave stack does)."""
        if self.state >= PREOP:
            self._post(self.coe.emergency(error_code, error_register))

    # -- watchdog ---------------------------------------------------------------------------------
    def watchdog_timeout_s(self) -> float:
        """0 when disabled."""
        (divider,) = struct.unpack_from("<H", self.mem, REG_WD_DIVIDER)
        (ticks,) = struct.unpack_from("<H", self.mem, REG_WD_PD)
        return (divider + 2) * 40e-9 * ticks

    def check_watchdog(self, now: float) -> bool:
        """Trip the SM watchdog if it expired; True when it tripped now."""
        if self.mem[REG_AL_STATUS] != OP:
            return False
        sm = self._buffered_sm(write=True)
        if sm is None or not sm[3] & 0x40:
            return False
        timeout = self.watchdog_timeout_s()
        if timeout <= 0 or now - self._wd_last <= timeout:
            return False
        self.watchdog_trips += 1
        self.mem[REG_WD_STATUS] &= 0xFE
        self.mem[REG_WD_COUNTER] = (self.mem[REG_WD_COUNTER] + 1) & 0xFF
        self._enter(OP, SAFEOP, watchdog=True)
        return True

    # -- sync managers and FMMUs ------------------------------------------------------------------
    def sm_registers(self, n: int) -> tuple[int, int, int, bool]:
        start, length, control, _status, activate = struct.unpack_from("<HHBBB", self.mem, REG_SM + 8 * n)
        return start, length, control, bool(activate & 0x01)

    def _sms(self) -> list:
        """Enabled SMs as (n, start, end, control)."""
        if self._sms_cache is None:
            sms = []
            for n in range(N_SM):
                start, length, control, active = self.sm_registers(n)
                if active and length:
                    sms.append((n, start, start + length, control))
            self._sms_cache = sms
        return self._sms_cache

    def _buffered_sm(self, write: bool):
        """The first enabled buffered SM of that direction (outputs: SM2, inputs: SM3), cached with
        the SM list."""
        if self._sms_cache is None or self._pd_sms is None:
            found: dict[bool, tuple] = {}  # outputs (True) / inputs (False) → (n, start, end, control)
            for sm in self._sms():
                if sm[3] & 0x03 == 0x00:
                    found.setdefault(sm[3] & 0x0C == 0x04, sm)
            self._pd_sms = found
        return self._pd_sms.get(write)

    def _fmmus(self) -> list:
        """Active FMMUs as (logical start, logical end, physical start, type)."""
        if self._fmmu_cache is None:
            fmmus = []
            for n in range(N_FMMU):
                log_start, length, _sb, _eb, phys, _pb, kind, active = struct.unpack_from(
                    "<IHBBHBBB", self.mem, REG_FMMU + 16 * n
                )
                if active & 0x01 and length:
                    fmmus.append((log_start, log_start + length, phys, kind))
            self._fmmu_cache = fmmus
        return self._fmmu_cache

    # -- physical access (what FP/AP/B commands and FMMUs do) -------------------------------------
    def read(self, addr: int, n: int) -> bytes | None:
        """Memory read by the master; None when not executed (no WKC increment)."""
        end = addr + n
        if end > MEM_SIZE:
            return None
        if addr < REG_DC_CYCLE0 and end > REG_DC_SYSTIME:
            self._refresh_dc(addr, end)
        if end > PROCESS_RAM:
            sm = self.sm_at(addr, end)
            if sm is not None:
                return self._sm_read(sm, addr, end)
        return bytes(self.mem[addr:end])

    def write(self, addr: int, data) -> bool:
        """Memory write by the master; False when not executed (no WKC increment)."""
        end = addr + len(data)
        if end > MEM_SIZE:
            return False
        if addr < PROCESS_RAM:
            if end > PROCESS_RAM:
                return False  # an access spanning registers and RAM: not modelled
            self._write_registers(addr, end, data)
            return True
        sm = self.sm_at(addr, end)
        if sm is not None:
            return self._sm_write(sm, addr, end, data)
        self.mem[addr:end] = data
        return True

    def sm_at(self, addr: int, end: int):
        """The first enabled SM that [addr, end) overlaps, as (n, start, end, control); None if none:
        the one a process-RAM access goes through."""
        for sm in self._sms():
            if addr < sm[2] and sm[1] < end:
                return sm
        return None

    def _sm_read(self, sm, addr: int, end: int) -> bytes | None:
        n, start, stop, control = sm
        if control & 0x03 == 0x02:  # mailbox
            status = REG_SM + 8 * n + 5
            if control & 0x0C != 0x00 or not self.mem[status] & SM_FULL or self.state < PREOP:
                return None
            data = bytes(self.mem[addr:end])
            if end >= stop:  # last byte read: the mailbox is empty again
                self.mem[status] &= ~SM_FULL & 0xFF
                if self._replies:
                    self._post(self._replies.popleft())
            return data
        if control & 0x0C == 0x00:  # inputs
            if self.state not in (SAFEOP, OP):
                return None
        elif self.state != OP:  # outputs read back
            return None
        return bytes(self.mem[addr:end])

    def _sm_write(self, sm, addr: int, end: int, data) -> bool:
        n, start, stop, control = sm
        if control & 0x0C != 0x04:
            return False  # the master cannot write a read-direction SM
        if control & 0x03 == 0x02:  # mailbox
            status = REG_SM + 8 * n + 5
            if self.mem[status] & SM_FULL or self.state < PREOP:
                return False
            self.mem[addr:end] = data
            if end >= stop:
                request = bytes(self.mem[start:stop])
                reply = self.coe.handle(request)  # the firmware reads SM0 at once: it stays empty
                for r in reply if isinstance(reply, list) else (reply,) if reply is not None else ():
                    self._post(r)
            return True
        if self.state != OP:
            return False
        self.mem[addr:end] = data
        if end >= stop:  # buffer complete
            self.outputs_fresh = True
            if self.sync0_latching:
                self._outputs_arrived()
            if control & 0x40:
                self._wd_last = self.now()
                self.mem[REG_WD_STATUS] |= 0x01
        return True

    # -- mailbox ----------------------------------------------------------------------------------
    def _mailbox_reset(self) -> None:
        self._replies.clear()
        self._last_reply = None
        for n in (0, 1):
            self.mem[REG_SM + 8 * n + 5] &= ~SM_FULL & 0xFF
        self.coe.reset()

    def _post(self, reply: bytes) -> None:
        start, length, _control, active = self.sm_registers(1)
        status = REG_SM + 8 + 5
        if not active or self.mem[status] & SM_FULL:
            if len(self._replies) >= MAILBOX_QUEUE_MAX:
                self.mailbox_drops += 1
                return
            self._replies.append(reply)
            return
        data = reply[:length].ljust(length, b"\x00")
        self.mem[start : start + length] = data
        self.mem[status] |= SM_FULL
        self._last_reply = reply

    def _repeat_request(self) -> None:
        activate = self.mem[REG_SM + 8 + 6]
        pdi = REG_SM + 8 + 7
        if (activate ^ self.mem[pdi]) & 0x02 == 0:
            return
        if self._last_reply is not None and not self.mem[REG_SM + 8 + 5] & SM_FULL:
            self._post(self._last_reply)
        self.mem[pdi] = (self.mem[pdi] & ~0x02 & 0xFF) | (activate & 0x02)

    # -- registers --------------------------------------------------------------------------------
    def _write_registers(self, addr: int, end: int, data) -> None:
        if addr == REG_DC_SYSTIME and end <= REG_DC_SYSTIME + 8:
            # SOEM's FRMW in every process-data frame: read-only bytes, the write only steers the
            # clock (what the general path below ends up doing, without its per-byte mask)
            self._dc_write(addr, end, data)
            return
        mem = self.mem
        ro = READ_ONLY[addr:end]
        if any(ro):
            old = bytes(mem[addr:end])
            mem[addr:end] = data
            for i, flag in enumerate(ro):
                if flag:
                    mem[addr + i] = old[i]
        else:
            mem[addr:end] = data
        if _overlaps(addr, end, REG_STATION, REG_ALIAS + 2) or _overlaps(
            addr, end, REG_DL_CONTROL + 3, REG_DL_CONTROL + 4
        ):
            self.on_mapping()  # a planned frame (chain.py) names the ESC a configured address reaches
        if _overlaps(addr, end, REG_FMMU, REG_FMMU + 16 * N_FMMU):
            self._fmmu_cache = None
            self.on_mapping()
        if _overlaps(addr, end, REG_SM, REG_SM + 8 * N_SM):
            self._sms_cache = self._pd_sms = None
            self.on_mapping()
            if _overlaps(addr, end, REG_SM + 8 + 6, REG_SM + 8 + 7):
                self._repeat_request()
        if _overlaps(addr, end, REG_EEP_CONTROL, REG_EEP_CONTROL + 2):
            self._eeprom_command()
        if _overlaps(addr, end, REG_AL_CONTROL, REG_AL_CONTROL + 2):
            self._al_control()
        if addr < REG_DC_CYCLE1 + 4 and end > REG_DC_RECEIVE:
            self._dc_write(addr, end, data)

    # -- distributed clocks -----------------------------------------------------------------------
    def _frame_passes_s(self) -> float:
        """When the frame being processed passes this ESC (the chain sets frame_time_s per frame)."""
        t = self.now() if self.frame_time_s is None else self.frame_time_s
        return t + self.clock_terms()[0]

    def clock_terms(self) -> tuple[float, float, float, int]:
        """The local clock as (pass_s, t0_s, rate, base_ns): a frame arriving at t passes this ESC
        at t + pass_s, when its clock reads base_ns + int((t + pass_s − t0_s)·1e9·rate) mod 2**64
        (reply_kernel evaluates the same on these terms)."""
        return (
            self.position * PASS_DELAY_NS * 1e-9,
            self._clock_t0,
            1.0 + self.drift_ppm * 1e-6,
            self._clock_start_ns + self._clock_correction_ns,
        )

    def local_time_ns(self, at_s: float | None = None) -> int:
        t = self._frame_passes_s() if at_s is None else at_s
        _, t0_s, rate, base_ns = self.clock_terms()
        return (base_ns + int((t - t0_s) * 1e9 * rate)) & U64

    def system_time_ns(self, at_s: float | None = None) -> int:
        (offset,) = struct.unpack_from("<Q", self.mem, REG_DC_OFFSET)
        return (self.local_time_ns(at_s) + offset) & U64

    def _refresh_dc(self, addr: int, end: int) -> None:
        m = self.mem
        if _overlaps(addr, end, REG_DC_SYSTIME, REG_DC_SYSTIME + 8):
            struct.pack_into("<Q", m, REG_DC_SYSTIME, self.system_time_ns())
        if self.sync0_active and _overlaps(addr, end, REG_DC_SYNC0_STATUS, REG_DC_START0 + 8):
            now = self.system_time_ns()
            start, cycle = self._sync0_start, struct.unpack_from("<I", m, REG_DC_CYCLE0)[0]
            if now >= start:
                m[REG_DC_SYNC0_STATUS] |= 0x01
                pulses = (now - start) // cycle + 1 if cycle else 1
                struct.pack_into("<Q", m, REG_DC_START0, start + pulses * cycle)

    def _dc_write(self, addr: int, end: int, data) -> None:
        m = self.mem
        if _overlaps(addr, end, REG_DC_RECEIVE, REG_DC_RECEIVE + 4):
            self._latch_receive_times()
        if _overlaps(addr, end, REG_DC_SYSTIME, REG_DC_SYSTIME + 8):
            # What the reference clock's time was when the frame left it, plus the path delay.
            raw = (
                bytes(data[REG_DC_SYSTIME - addr : REG_DC_SYSTIME - addr + 8])
                if addr <= REG_DC_SYSTIME
                else b""
            )
            if len(raw) >= 4:
                received = int.from_bytes(raw, "little")
                (delay,) = struct.unpack_from("<I", m, REG_DC_DELAY)
                own = self.system_time_ns()
                if len(raw) < 8:  # a 32-bit write compares the lower halves
                    own &= 0xFFFFFFFF
                diff = received + delay - own
                if len(raw) < 8:
                    diff = (diff + (1 << 31)) % (1 << 32) - (1 << 31)
                struct.pack_into(
                    "<I", m, REG_DC_DIFF, min(abs(diff), 0x7FFFFFFF) | (0x80000000 if diff < 0 else 0)
                )
                if abs(diff) > 1_000_000:  # far off (first write): take it over at once
                    self._clock_correction_ns += diff
                else:  # drift control: steer a quarter of the difference per write
                    self._clock_correction_ns += diff // 4
        if _overlaps(addr, end, REG_DC_ACTIVATION, REG_DC_ACTIVATION + 1):
            activation = m[REG_DC_ACTIVATION]
            active = activation & 0x03 == 0x03 and m[REG_DC_CYCLIC_UNIT] & 0x01 == 0
            if active and not self.sync0_active:
                (self._sync0_start,) = struct.unpack_from("<Q", m, REG_DC_START0)
                m[REG_DC_SYNC0_STATUS] &= 0xFE
            if self.sync0_active and not active and self.sync0_latching and self.state == OP:
                # the drive runs on SYNC0 and the events stopped (the SSC's bDcRunning = FALSE)
                self.leave_op(AL_FATAL_SYNC_ERROR)
            self.sync0_active = active
            self._next_sync0_ns = self._next_sync0_s = None
            if not active:
                m[REG_DC_SYNC0_STATUS] &= 0xFE

    def _latch_receive_times(self) -> None:
        """The frame reaches port 0 after `position` ESCs, and comes back into port 1 after having
        passed all ESCs behind this one twice."""
        now = self.now() if self.frame_time_s is None else self.frame_time_s
        arrive = now + self.position * PASS_DELAY_NS * 1e-9
        back = now + (2 * self.chain_length - 1 - self.position) * PASS_DELAY_NS * 1e-9
        t0 = self.local_time_ns(arrive)
        struct.pack_into("<I", self.mem, REG_DC_RECEIVE, t0 & 0xFFFFFFFF)
        last = self.position == self.chain_length - 1
        struct.pack_into(
            "<I", self.mem, REG_DC_RECEIVE + 4, (t0 if last else self.local_time_ns(back)) & 0xFFFFFFFF
        )
        struct.pack_into("<Q", self.mem, REG_DC_RECEIVE_PU, t0)

    @property
    def sync0_cycle_ns(self) -> int:
        return struct.unpack_from("<I", self.mem, REG_DC_CYCLE0)[0] if self.sync0_active else 0

    def _eeprom_command(self) -> None:
        mem = self.mem
        command = mem[REG_EEP_CONTROL + 1] & 0x07
        write_enable = mem[REG_EEP_CONTROL] & 0x01
        (address,) = struct.unpack_from("<I", mem, REG_EEP_ADDRESS)
        if command == EEP_CMD_READ:
            start = 2 * address
            chunk = bytes(self.sii[start : start + 8]) if start < len(self.sii) else b""
            mem[REG_EEP_DATA : REG_EEP_DATA + 8] = chunk.ljust(8, b"\xff")
        elif command == EEP_CMD_WRITE and write_enable and 2 * address + 2 <= EEPROM_MAX_BYTES:
            start = 2 * address
            if start + 2 > len(self.sii):
                self.sii.extend(b"\xff" * (start + 2 - len(self.sii)))
            self.sii[start : start + 2] = mem[REG_EEP_DATA : REG_EEP_DATA + 2]
        # Done at once: not busy, no error; command bits read back as idle.
        struct.pack_into("<H", mem, REG_EEP_CONTROL, EEP_R64)

    # -- process data for the drive ---------------------------------------------------------------
    def outputs(self) -> bytes:
        """The RxPDO record (transport/pdo.py) the drive acts on, from the SM2 buffer in the mapped
        layout in OP; zeros (safe outputs) otherwise."""
        if self.mem[REG_AL_STATUS] != OP:
            return self._zero_record
        sm = self._buffered_sm(write=True)
        if sm is None:
            return self._zero_record
        data = bytes(self.mem[sm[1] : sm[1] + self.pdo.outputs_size])
        if len(data) != self.pdo.outputs_size:  # an SM2 placed at the end of memory (found by fuzzing)
            return self._zero_record
        return self.pdo.record_from_outputs(data)

    def set_inputs(self, record: bytes) -> None:
        """The drive's TxPDO record (transport/pdo.py) into SM3, in the mapped layout; with SYNC0
        latching, kept for the next SYNC0 event."""
        self._input_record = record
        if not self.sync0_latching:
            self._write_inputs(record)

    def applied_outputs(self) -> bytes:
        """The RxPDO record the drive acts on now: with SYNC0 latching, what it took at the last
        SYNC0 event (zeros before the first one in OP); otherwise the SM2 buffer (outputs())."""
        if self.sync0_latching and self.mem[REG_AL_STATUS] == OP:
            return self._latched_record if self._latched_record is not None else self._zero_record
        return self.outputs()

    # -- SYNC0 events (real time, SYNC0 active) ----------------------------------------------------
    @property
    def sync0_latching(self) -> bool:
        return self.sync_latching and self.sync0_active and self.desc.dc is not None

    def next_sync0_s(self) -> float | None:
        """When (monotonic s) the next SYNC0 event to act on is due, on this ESC's own system time
        0x0910 (its drift and offset): start 0x0990 + k × cycle 0x09A0. None without SYNC0 latching."""
        if not self.sync0_latching:
            return None
        if self._next_sync0_s is None:
            cycle = self.sync0_cycle_ns
            if cycle <= 0:
                return None
            now_s = self.now()
            system_now = self.system_time_ns(now_s)
            if self._next_sync0_ns is None:  # the first event from now on
                ahead = max(0, system_now - self._sync0_start)
                self._next_sync0_ns = self._sync0_start + -(-ahead // cycle) * cycle
            rate = 1.0 + self.drift_ppm * 1e-6
            self._next_sync0_s = now_s + (self._next_sync0_ns - system_now) * 1e-9 / rate
        return self._next_sync0_s

    def sync0_event(self) -> None:
        """The SYNC0 event that is due: supervise (in OP, once outputs came), take the outputs, latch
        the inputs. Events the server slept through are one event here (counted in sync0_skipped),
        so a stall of the emulator is not counted against the master."""
        cycle = self.sync0_cycle_ns
        if self._next_sync0_ns is None or cycle <= 0:
            return
        passed = max(1, (self.system_time_ns(self.now()) - self._next_sync0_ns) // cycle + 1)
        self.sync0_skipped += passed - 1
        self._next_sync0_ns += passed * cycle
        self._next_sync0_s = None
        if self.state == OP and self._supervising:
            if self._outputs_since_sync0:
                self.sync_error_counter = max(0, self.sync_error_counter - 1)
            else:
                self.sm_event_missed += 1
                if self.sync_error_counter <= self.sync_error_limit:
                    self.sync_error_counter += SYNC_ERROR_STEP_MISS
            self.sync_error = 0 < self.sync_error_limit <= self.sync_error_counter
            if self.sync_error:
                self.leave_op(AL_SYNC_ERROR)
        self._outputs_since_sync0 = False
        self._latched_record = self.outputs() if self.state == OP else None
        if self._input_record is not None:
            self._write_inputs(self._input_record)

    def _outputs_arrived(self) -> None:
        """Complete outputs in OP: fresh for the next SYNC0 event; too late for it when they came
        less than the calc-and-copy time (0x1C32:06) before it."""
        self._outputs_since_sync0 = True
        self._supervising = True  # supervision starts with the first outputs in OP (as the SM watchdog)
        if self._next_sync0_ns is not None:
            ahead_ns = self._next_sync0_ns - self.system_time_ns()
            if 0 <= ahead_ns < CALC_AND_COPY_NS:
                self.cycle_time_too_small += 1

    def _sync_supervision_reset(self, entering_op: bool) -> None:
        self._supervising = False
        self._outputs_since_sync0 = False
        self._latched_record = None
        if entering_op:  # a new start after the master acknowledged: the error counter starts at 0
            self.sync_error_counter = 0
            self.sync_error = False

    def _write_inputs(self, record: bytes) -> None:
        data = self.pdo.inputs_from_record(record)
        sm = self._buffered_sm(write=False)
        start = sm[1] if sm is not None else self.desc.inputs_start
        self.mem[start : start + len(data)] = data
