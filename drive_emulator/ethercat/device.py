"""What one emulated EtherCAT drive is, as data: identity, mailbox, sync managers, PDOs, watchdog.

The single source of truth for the ESI file (esi.py) and the SII EEPROM image (sii.py): both are
generated from a DeviceDescription, and a description parsed back from the ESI builds the same SII
(tests/test_ethercat_units.py). The PDOs come from transport/pdo.py, the identity from the emulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drive_emulator.objects import ObjectDictionary
from transport import cia402, pdo

# CiA 301 data types: (numpy kind, size) → (code, ESI name).
DATATYPE_BY_KIND = {
    ("u", 1): (0x0005, "USINT"),
    ("i", 1): (0x0002, "SINT"),
    ("u", 2): (0x0006, "UINT"),
    ("i", 2): (0x0003, "INT"),
    ("u", 4): (0x0007, "UDINT"),
    ("i", 4): (0x0004, "DINT"),
}
DATATYPE_CODES = {name: code for code, name in DATATYPE_BY_KIND.values()}

OBJECT_NAMES = {
    cia402.CONTROLWORD: "Controlword",
    cia402.MODES_OF_OPERATION: "Modes of operation",
    cia402.TARGET_TORQUE: "Target torque",
    cia402.TORQUE_OFFSET: "Torque offset",
    cia402.STATUSWORD: "Statusword",
    cia402.MODES_OF_OPERATION_DISPLAY: "Modes of operation display",
    cia402.POSITION_ACTUAL: "Position actual value",
    cia402.VELOCITY_ACTUAL: "Velocity actual value",
    cia402.TORQUE_ACTUAL: "Torque actual value",
    cia402.ERROR_CODE: "Error code",
}

# SM control bytes (Beckhoff ESC datasheet section II, register 0x0804: mode bits 1:0, direction 3:2,
# PDI IRQ bit 5, watchdog trigger bit 6); the same values appear in SOEM slaveinfo dumps of real drives.
SM_CONTROL_MBX_OUT = 0x26  # mailbox, ECAT writes, PDI IRQ
SM_CONTROL_MBX_IN = 0x22  # mailbox, ECAT reads, PDI IRQ
SM_CONTROL_OUTPUTS = 0x64  # buffered, ECAT writes, PDI IRQ, watchdog trigger
SM_CONTROL_INPUTS = 0x20  # buffered, ECAT reads, PDI IRQ

WATCHDOG_DIVIDER = 2498  # 0x0400: (2498 + 2) × 40 ns = 100 µs ticks
WATCHDOG_TICK_S = (WATCHDOG_DIVIDER + 2) * 40e-9

MAILBOX_COE = 0x0004  # SII word 0x1C bit
# SII General category, CoE details (SOEM ethercatmain.h ECT_COEDET_*): 0x01 SDO, 0x02 SDO info,
# 0x04 PDO assign, 0x08 PDO config, 0x10 upload, 0x20 complete access (not served: not advertised).
COE_DETAILS_SDO = 0x01
COE_DETAILS_SDO_INFO = 0x02
COE_DETAILS_PDO_ASSIGN = 0x04
COE_DETAILS_PDO_CONFIG = 0x08
COE_DETAILS_COMPLETE_ACCESS = 0x20  # SII general category byte 5 (SOEM ECT_COEDET_SDOCA)

# CiA-402 objects a drive twin may map (CiA 402-2 object list; directions as drives publish them).
RX_MAPPABLE = frozenset(
    {
        (cia402.CONTROLWORD, 0),
        (cia402.MODES_OF_OPERATION, 0),
        (cia402.TARGET_TORQUE, 0),
        (cia402.TORQUE_OFFSET, 0),
        (0x607A, 0),  # target position
        (0x60FF, 0),  # target velocity
        (0x60B0, 0),  # position offset
        (0x60B1, 0),  # velocity offset
        (cia402.MAX_TORQUE, 0),
    }
)
TX_MAPPABLE = frozenset(
    {
        (cia402.STATUSWORD, 0),
        (cia402.MODES_OF_OPERATION_DISPLAY, 0),
        (cia402.POSITION_ACTUAL, 0),
        (cia402.VELOCITY_ACTUAL, 0),
        (cia402.TORQUE_ACTUAL, 0),
        (cia402.ERROR_CODE, 0),
        (0x60F4, 0),  # following error actual value
        (0x60FD, 0),  # digital inputs
    }
)


@dataclass(frozen=True)
class DcSpec:
    """What an ESI's <Dc> says: the op mode's AssignActivate (0x0300 = SYNC0: 0x03 into 0x0981),
    whether the drive refuses OP without it (as CSP/CST drives do), and the shortest SYNC0 cycle."""

    assign_activate: int = 0x0300
    required: bool = False
    min_cycle_ns: int = 125_000
    op_mode: str = "DC"
    description: str = "DC-Synchron"


@dataclass(frozen=True)
class PdoEntry:
    index: int
    subindex: int
    bitlen: int
    datatype: str  # ESI name (UINT, SINT, ...)
    name: str


@dataclass(frozen=True)
class Pdo:
    index: int
    name: str
    sm: int
    entries: tuple[PdoEntry, ...]

    @property
    def bitlen(self) -> int:
        return sum(e.bitlen for e in self.entries)

    @property
    def size(self) -> int:
        return (self.bitlen + 7) // 8


@dataclass(frozen=True)
class SyncManager:
    start: int
    length: int
    control: int
    enable: int  # 1 = enabled
    kind: str  # MBoxOut, MBoxIn, Outputs, Inputs

    @property
    def sii_type(self) -> int:
        return {"MBoxOut": 1, "MBoxIn": 2, "Outputs": 3, "Inputs": 4}[self.kind]


@dataclass(frozen=True)
class DeviceDescription:
    vendor_id: int
    product_code: int
    revision: int
    name: str
    vendor_name: str = "hil"
    type_name: str = "HIL-CST"
    group_type: str = "ServoDrives"
    group_name: str = "Servo drives"
    mbx_out: tuple[int, int] = (0x1000, 128)  # SM0 start, size (master → drive)
    mbx_in: tuple[int, int] = (0x1080, 128)  # SM1 start, size (drive → master)
    outputs_start: int = 0x1100
    inputs_start: int = 0x1180
    rxpdo: Pdo = field(kw_only=True)  # every device has both (a coupler's are empty)
    txpdo: Pdo = field(kw_only=True)
    watchdog_time: int = 1000  # 0x0420 in ticks of WATCHDOG_TICK_S: 100 ms
    pdi_control: int = 0x0005  # SII word 0 → register 0x0140 (no device emulation: bit 8 clear)
    coe_details: int = COE_DETAILS_SDO
    profile: int = 402
    eeprom_bytes: int = 2048
    fmmus: tuple[str, ...] = field(default=("Outputs", "Inputs", "MBoxState"))
    pdo_fixed: bool = True  # the mapping objects are read only (the assignment still reads back)
    rx_mappable: frozenset = RX_MAPPABLE
    tx_mappable: frozenset = TX_MAPPABLE
    max_pdo_entries: int = 16
    max_pdo_bytes: int = 32
    max_sm_bytes: int = 64
    dc: DcSpec | None = None  # None: free run only, a DC configuration is refused
    mailbox: bool = True  # False: no mailbox (coupler, simple I/O): SII PDOs, SM0/SM1 for process data

    @property
    def outputs_size(self) -> int:
        return self.rxpdo.size

    @property
    def inputs_size(self) -> int:
        return self.txpdo.size

    @property
    def sync_managers(self) -> tuple[SyncManager, ...]:
        if not self.mailbox:  # process data only, in the order of the PDOs' SM numbers
            sms = []
            if self.rxpdo.entries:
                sms.append(
                    SyncManager(self.outputs_start, self.outputs_size, SM_CONTROL_OUTPUTS, 1, "Outputs")
                )
            if self.txpdo.entries:
                sms.append(SyncManager(self.inputs_start, self.inputs_size, SM_CONTROL_INPUTS, 1, "Inputs"))
            return tuple(sms)
        return (
            SyncManager(self.mbx_out[0], self.mbx_out[1], SM_CONTROL_MBX_OUT, 1, "MBoxOut"),
            SyncManager(self.mbx_in[0], self.mbx_in[1], SM_CONTROL_MBX_IN, 1, "MBoxIn"),
            SyncManager(self.outputs_start, self.outputs_size, SM_CONTROL_OUTPUTS, 1, "Outputs"),
            SyncManager(self.inputs_start, self.inputs_size, SM_CONTROL_INPUTS, 1, "Inputs"),
        )

    @property
    def watchdog_s(self) -> float:
        return self.watchdog_time * WATCHDOG_TICK_S


def _pdo(index: int, name: str, sm: int, entries) -> Pdo:
    out = []
    for field_name, kind, obj, sub in entries:
        dt = np.dtype(kind)
        code_name = DATATYPE_BY_KIND[(dt.kind, dt.itemsize)][1]
        out.append(
            PdoEntry(
                obj,
                sub,
                dt.itemsize * 8,
                code_name,
                OBJECT_NAMES.get(obj, field_name.replace("_", " ").capitalize()),
            )
        )
    return Pdo(index, name, sm, tuple(out))


def watchdog_ticks(watchdog_s: float) -> int:
    """0x0420 value for a process-data watchdog time (0 disables it)."""
    if watchdog_s < 0:
        raise ValueError(f"watchdog time must be >= 0, got {watchdog_s}")
    ticks = round(watchdog_s / WATCHDOG_TICK_S)
    if watchdog_s > 0 and not 1 <= ticks <= 0xFFFF:
        raise ValueError(
            f"watchdog time {watchdog_s} s is outside [{WATCHDOG_TICK_S}, {0xFFFF * WATCHDOG_TICK_S:.3f}] s"
        )
    return ticks


def drive_description(identity: dict, watchdog_s: float = 0.1) -> DeviceDescription:
    """The CST drive of this project, from the emulator's identity and transport/pdo.py."""
    return DeviceDescription(
        vendor_id=int(identity["vendor_id"]),
        product_code=int(identity["product_code"]),
        revision=int(identity["revision"]),
        name=str(identity["name"]),
        vendor_name=str(identity.get("vendor_name", "hil")),
        rxpdo=_pdo(pdo.RXPDO_INDEX, "RxPDO CST", 2, pdo.RXPDO_ENTRIES),
        txpdo=_pdo(pdo.TXPDO_INDEX, "TxPDO CST", 3, pdo.TXPDO_ENTRIES),
        watchdog_time=watchdog_ticks(watchdog_s),
        coe_details=COE_DETAILS_SDO | COE_DETAILS_SDO_INFO,
        dc=DcSpec(required=False),  # free run or DC SYNC0, as the master chooses
    )


# The second shipped profile: a generic DC drive modelled on common commercial CSP/CST servo drives
# (CSP-style default mapping, configurable PDOs, DC SYNC0 required before OP). Its identity is made
# up for this project: vendor 0x00000A1E (the project's), product 0x00402002.
DC_DRIVE_IDENTITY: dict[str, Any] = {  # the shape of the emulator's identity table
    "vendor_id": 0x00000A1E,
    "product_code": 0x00402002,
    "revision": 1,
    "name": "hil generic DC servo drive",
}
DC_RX_DEFAULT = (
    ("controlword", "<u2", cia402.CONTROLWORD, 0),
    ("target_position", "<i4", 0x607A, 0),
    ("target_velocity", "<i4", 0x60FF, 0),
    ("target_torque", "<i2", cia402.TARGET_TORQUE, 0),
    ("torque_offset", "<i2", cia402.TORQUE_OFFSET, 0),
    ("mode", "<i1", cia402.MODES_OF_OPERATION, 0),
)
DC_TX_DEFAULT = (
    ("statusword", "<u2", cia402.STATUSWORD, 0),
    ("position", "<i4", cia402.POSITION_ACTUAL, 0),
    ("velocity", "<i4", cia402.VELOCITY_ACTUAL, 0),
    ("torque_actual", "<i2", cia402.TORQUE_ACTUAL, 0),
    ("mode_display", "<i1", cia402.MODES_OF_OPERATION_DISPLAY, 0),
    ("error_code", "<u2", cia402.ERROR_CODE, 0),
    ("digital_inputs", "<u4", 0x60FD, 0),
)
OBJECT_NAMES.update(
    {
        0x607A: "Target position",
        0x60FF: "Target velocity",
        0x60B0: "Position offset",
        0x60B1: "Velocity offset",
        0x60F4: "Following error actual value",
        0x60FD: "Digital inputs",
        cia402.MAX_TORQUE: "Max torque",
    }
)


def dc_drive_description(watchdog_s: float = 0.1) -> DeviceDescription:
    return DeviceDescription(
        vendor_id=DC_DRIVE_IDENTITY["vendor_id"],
        product_code=DC_DRIVE_IDENTITY["product_code"],
        revision=DC_DRIVE_IDENTITY["revision"],
        name=DC_DRIVE_IDENTITY["name"],
        type_name="HIL-DC-CSP",
        rxpdo=_pdo(0x1600, "RxPDO CSP/CST", 2, DC_RX_DEFAULT),
        txpdo=_pdo(0x1A00, "TxPDO CSP/CST", 3, DC_TX_DEFAULT),
        watchdog_time=watchdog_ticks(watchdog_s),
        coe_details=COE_DETAILS_SDO
        | COE_DETAILS_SDO_INFO
        | COE_DETAILS_PDO_ASSIGN
        | COE_DETAILS_PDO_CONFIG
        | COE_DETAILS_COMPLETE_ACCESS,
        pdo_fixed=False,
        dc=DcSpec(required=True, description="DC SYNC0 (required for CSP/CST)"),
    )


# Non-drive slaves of a mixed chain (made-up identities, vendor 0x00000A1E like the drives).
# A coupler: no mailbox, no process data (it only forwards frames and, being the first DC-capable
# ESC, becomes the reference clock). An 8-in/8-out digital I/O terminal: no mailbox, one byte each
# way (0x7000:01 outputs in SM0, 0x6000:01 inputs in SM1); input 0 is the emergency-stop line
# (normally closed: 1 = healthy, 0 = stop).
IO_OUTPUTS = 0x7000
IO_INPUTS = 0x6000


def coupler_description() -> DeviceDescription:
    return DeviceDescription(
        vendor_id=0x00000A1E,
        product_code=0x00C00001,
        revision=1,
        name="hil EtherCAT coupler",
        type_name="HIL-COUPLER",
        group_type="Couplers",
        group_name="Couplers",
        rxpdo=Pdo(0x1600, "none", 0, ()),
        txpdo=Pdo(0x1A00, "none", 1, ()),
        coe_details=0,
        profile=0,
        mailbox=False,
        fmmus=(),
    )


def io_description() -> DeviceDescription:
    return DeviceDescription(
        vendor_id=0x00000A1E,
        product_code=0x00D00808,
        revision=1,
        name="hil 8DI/8DO terminal",
        type_name="HIL-IO-8-8",
        group_type="DigitalIO",
        group_name="Digital I/O",
        outputs_start=0x1000,
        inputs_start=0x1080,
        rxpdo=Pdo(0x1600, "Outputs", 0, (PdoEntry(IO_OUTPUTS, 1, 8, "USINT", "Outputs 0-7"),)),
        txpdo=Pdo(0x1A00, "Inputs", 1, (PdoEntry(IO_INPUTS, 1, 8, "USINT", "Inputs 0-7 (0: e-stop, NC)"),)),
        coe_details=0,
        profile=0,
        mailbox=False,
        rx_mappable=frozenset({(IO_OUTPUTS, 1)}),
        tx_mappable=frozenset({(IO_INPUTS, 1)}),
        fmmus=("Outputs", "Inputs"),
    )


def io_dictionary(inputs) -> ObjectDictionary:
    """The I/O terminal's objects: 0x6000:01 inputs (from `inputs()`), 0x7000:01 outputs (stored)."""
    od = ObjectDictionary()
    store = {"outputs": 0}
    od.add(IO_INPUTS, 1, "Inputs 0-7", "u8", inputs)
    od.add(
        IO_OUTPUTS,
        1,
        "Outputs 0-7",
        "u8",
        lambda: store["outputs"],
        lambda v: store.__setitem__("outputs", v),
    )
    return od


BUS_LAYOUT_KINDS = ("drive", "coupler", "io")


def load_bus_layout(path) -> tuple[list[str], str | None]:
    """An emulated bus layout (TOML): `slaves` = kinds in bus order ("coupler", "drive" per joint in
    joint order, "io"), optional `esi` = the drives' profile (path relative to the file)."""
    from pathlib import Path

    from hilbase.errors import ConfigError
    from hilbase.files import read_toml, resolve_file

    path = Path(path)
    data = read_toml(path)
    slaves = data.get("slaves")
    if not isinstance(slaves, list) or not slaves:
        raise ConfigError(
            f'{path}: `slaves` must list the slaves in bus order, e.g. ["coupler", "drive", ...]'
        )
    for k, kind in enumerate(slaves):
        if kind not in BUS_LAYOUT_KINDS:
            raise ConfigError(
                f"{path}: slaves[{k}] = {kind!r}; expected one of {', '.join(BUS_LAYOUT_KINDS)}"
            )
    esi = data.get("esi")
    return slaves, str(resolve_file(path, esi, "esi")) if esi else None
