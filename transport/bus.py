"""The bus a scenario expects: which slave sits at which position, what it is, and how the master
configures it in PRE-OP (PDO assignment and mapping, startup SDOs, DC SYNC0).

TOML, with the per-slave fields of ethercat_driver_ros2's slave YAML (`vendor_id`, `product_id`,
`assign_activate`, `sdo` with `index`/`sub_index`/`type`/`value`, `rpdo`/`tpdo` with `index` and
`channels` of `index`/`sub_index`/`type`), so a drive configuration carries over; plus `position`,
`role` ("drive" with its `joint`, "io", "passive") and, for the bus, the SYNC0 cycle and shift:

    [bus]
    sync0_cycle_ns = 1000000        # default: the scenario's period
    sync0_shift_ns = 0
    send_offset_ns = 500000         # the frame reaches the reference clock this long before SYNC0
                                    # (default: half the cycle, the most margin both ways)
    [[bus.slave]]
    position = 0
    role = "drive"
    joint = "joint1"
    vendor_id = 0x00000A1E
    product_id = 0x00402002
    assign_activate = 0x0300
    sdo = [{ index = 0x605A, sub_index = 0, type = "int16", value = 6 }]
    [[bus.slave.rpdo]]
    index = 0x1600
    channels = [{ index = 0x6040, sub_index = 0, type = "uint16" }, ...]

The controller-side names of the CiA-402 objects (CIA402_FIELDS) let the link build the process
image from whatever mapping is configured and still hand the controller its fields by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hilbase.errors import ConfigError

# ethercat_driver_ros2 type names → (numpy kind, bits)
TYPES = {
    "bool": ("<u1", 8),
    "uint8": ("<u1", 8),
    "int8": ("<i1", 8),
    "uint16": ("<u2", 16),
    "int16": ("<i2", 16),
    "uint32": ("<u4", 32),
    "int32": ("<i4", 32),
}
TYPE_BY_KIND = {kind: name for name, (kind, _) in TYPES.items() if name != "bool"}

# CiA-402 objects → the field names the controller uses (transport/pdo.py) and their types.
CIA402_FIELDS = {
    0x6040: ("controlword", "uint16"),
    0x6060: ("mode", "int8"),
    0x6071: ("target_torque", "int16"),
    0x60B2: ("torque_offset", "int16"),
    0x607A: ("target_position", "int32"),
    0x60FF: ("target_velocity", "int32"),
    0x60B0: ("position_offset", "int32"),
    0x60B1: ("velocity_offset", "int32"),
    0x6072: ("max_torque", "uint16"),
    0x6041: ("statusword", "uint16"),
    0x6061: ("mode_display", "int8"),
    0x6064: ("position", "int32"),
    0x606C: ("velocity", "int32"),
    0x6077: ("torque_actual", "int16"),
    0x603F: ("error_code", "uint16"),
    0x60F4: ("following_error", "int32"),
    0x60FD: ("digital_inputs", "uint32"),
}
ROLES = ("drive", "io", "passive")


@dataclass(frozen=True)
class Channel:
    index: int
    sub_index: int
    type: str

    @property
    def bits(self) -> int:
        return TYPES[self.type][1]

    @property
    def entry(self) -> int:
        """The mapping object value: index << 16 | subindex << 8 | bit length."""
        return self.index << 16 | self.sub_index << 8 | self.bits


@dataclass(frozen=True)
class PdoSpec:
    index: int
    channels: tuple[Channel, ...]


@dataclass(frozen=True)
class StartupSdo:
    index: int
    sub_index: int
    type: str
    value: int


@dataclass(frozen=True)
class SlaveSpec:
    position: int
    role: str
    vendor_id: int | None = None
    product_id: int | None = None
    joint: str | None = None
    name: str | None = None
    assign_activate: int = 0  # 0: no DC SYNC; 0x0300: SYNC0
    sdo: tuple[StartupSdo, ...] = ()
    rpdo: tuple[PdoSpec, ...] = ()  # empty: keep the slave's own mapping
    tpdo: tuple[PdoSpec, ...] = ()
    estop_input: int | None = None  # I/O: the input bit wired to the e-stop (normally closed: 0 = stop)


@dataclass(frozen=True)
class BusDescription:
    slaves: tuple[SlaveSpec, ...]
    sync0_cycle_ns: int = 1_000_000
    sync0_shift_ns: int = 0
    source: str = "bus"
    # Real time with SYNC0: the master's loop follows the reference clock so that each frame passes
    # it this long before a SYNC0 event (hil/clock.py DcPhaseServo); None: half the cycle.
    send_offset_ns: int | None = None
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def drives(self) -> list[SlaveSpec]:
        return [s for s in self.slaves if s.role == "drive"]

    @property
    def uses_dc(self) -> bool:
        return any(s.assign_activate for s in self.slaves)

    @property
    def lead_ns(self) -> int:
        """The send offset in effect: the frame passes the reference clock this long before SYNC0."""
        return self.sync0_cycle_ns // 2 if self.send_offset_ns is None else self.send_offset_ns


def _int(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where} = {value!r}: expected an integer (0x... allowed)")
    return value


def _channels(items, where: str) -> tuple[Channel, ...]:
    out = []
    for k, ch in enumerate(items):
        w = f"{where}.channels[{k}]"
        kind = ch.get("type")
        if kind not in TYPES:
            raise ConfigError(f"{w}.type = {kind!r}; expected one of {', '.join(TYPES)}")
        out.append(
            Channel(_int(ch.get("index"), f"{w}.index"), _int(ch.get("sub_index", 0), f"{w}.sub_index"), kind)
        )
    return tuple(out)


def _pdos(items, where: str) -> tuple[PdoSpec, ...]:
    return tuple(
        PdoSpec(
            _int(p.get("index"), f"{where}[{k}].index"), _channels(p.get("channels", ()), f"{where}[{k}]")
        )
        for k, p in enumerate(items or ())
    )


def bus_from_table(table: dict, source: str = "bus", default_cycle_ns: int = 1_000_000) -> BusDescription:
    slaves = []
    for k, item in enumerate(table.get("slave", ())):
        where = f"{source}: bus.slave[{k}]"
        role = item.get("role", "drive")
        if role not in ROLES:
            raise ConfigError(f"{where}.role = {role!r}; expected one of {', '.join(ROLES)}")
        position = _int(item.get("position", k), f"{where}.position")
        if position != k:
            raise ConfigError(f"{where}.position = {position}: slaves must be listed in bus order from 0")
        if role == "drive" and not item.get("joint"):
            raise ConfigError(f"{where}: a drive needs `joint` (the joint it drives)")
        sdos = []
        for j, s in enumerate(item.get("sdo", ())):
            w = f"{where}.sdo[{j}]"
            if s.get("type") not in TYPES:
                raise ConfigError(f"{w}.type = {s.get('type')!r}; expected one of {', '.join(TYPES)}")
            sdos.append(
                StartupSdo(
                    _int(s.get("index"), f"{w}.index"),
                    _int(s.get("sub_index", 0), f"{w}.sub_index"),
                    s["type"],
                    _int(s.get("value"), f"{w}.value"),
                )
            )
        slaves.append(
            SlaveSpec(
                position=position,
                role=role,
                vendor_id=None
                if item.get("vendor_id") is None
                else _int(item["vendor_id"], f"{where}.vendor_id"),
                product_id=None
                if item.get("product_id") is None
                else _int(item["product_id"], f"{where}.product_id"),
                joint=item.get("joint"),
                name=item.get("name"),
                assign_activate=_int(item.get("assign_activate", 0), f"{where}.assign_activate"),
                sdo=tuple(sdos),
                rpdo=_pdos(item.get("rpdo"), f"{where}.rpdo"),
                tpdo=_pdos(item.get("tpdo"), f"{where}.tpdo"),
                estop_input=None
                if item.get("estop_input") is None
                else _int(item["estop_input"], f"{where}.estop_input"),
            )
        )
    if not slaves:
        raise ConfigError(f"{source}: bus has no [[bus.slave]]")
    cycle = _int(table.get("sync0_cycle_ns", default_cycle_ns), f"{source}: bus.sync0_cycle_ns")
    if cycle <= 0:
        raise ConfigError(f"{source}: bus.sync0_cycle_ns = {cycle}: must be > 0")
    offset = table.get("send_offset_ns")
    if offset is not None:
        offset = _int(offset, f"{source}: bus.send_offset_ns")
        if not 0 <= offset < cycle:
            raise ConfigError(
                f"{source}: bus.send_offset_ns = {offset}: must be in [0, sync0_cycle_ns = {cycle}) "
                "(how long before each SYNC0 event the frame reaches the reference clock)"
            )
    return BusDescription(
        tuple(slaves),
        cycle,
        _int(table.get("sync0_shift_ns", 0), f"{source}: bus.sync0_shift_ns"),
        source,
        send_offset_ns=offset,
    )


def load_bus(path: str | Path, default_cycle_ns: int = 1_000_000) -> BusDescription:
    from hilbase.files import read_toml

    path = Path(path)
    data = read_toml(path)
    if "bus" not in data:
        raise ConfigError(f"{path}: no [bus] table")
    return bus_from_table(data["bus"], str(path), default_cycle_ns)


def _toml_value(value) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return str(value)


def bus_to_toml(bus: BusDescription, header: str = "") -> str:
    """TOML text that bus_from_table reads back to the same description."""
    lines = (
        [f"# {line}" for line in header.splitlines()]
        + [
            "[bus]",
            f"sync0_cycle_ns = {bus.sync0_cycle_ns}",
            f"sync0_shift_ns = {bus.sync0_shift_ns}",
        ]
        + ([] if bus.send_offset_ns is None else [f"send_offset_ns = {bus.send_offset_ns}"])
    )
    for s in bus.slaves:
        lines += ["", "[[bus.slave]]", f"position = {s.position}", f'role = "{s.role}"']
        if s.name:
            lines.append(f"name = {_toml_value(s.name)}")
        if s.joint:
            lines.append(f"joint = {_toml_value(s.joint)}")
        if s.vendor_id is not None:
            lines.append(f"vendor_id = 0x{s.vendor_id:08X}")
        if s.product_id is not None:
            lines.append(f"product_id = 0x{s.product_id:08X}")
        if s.assign_activate:
            lines.append(f"assign_activate = 0x{s.assign_activate:04X}")
        if s.estop_input is not None:
            lines.append(f"estop_input = {s.estop_input}")
        if s.sdo:
            items = ", ".join(
                f'{{ index = 0x{x.index:04X}, sub_index = {x.sub_index}, type = "{x.type}", value = {x.value} }}'
                for x in s.sdo
            )
            lines.append(f"sdo = [{items}]")
        for key, pdos in (("rpdo", s.rpdo), ("tpdo", s.tpdo)):
            for p in pdos:
                lines += [f"[[bus.slave.{key}]]", f"index = 0x{p.index:04X}", "channels = ["]
                lines += [
                    f'  {{ index = 0x{c.index:04X}, sub_index = {c.sub_index}, type = "{c.type}" }},'
                    for c in p.channels
                ]
                lines.append("]")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Layout:
    """One slave's process data in one direction, as mapped: a numpy dtype with the controller's
    field names at their offsets (unknown objects as obj_IIII_SS)."""

    entries: tuple[tuple[int, int, int], ...]  # (index, subindex, bits)
    dtype: np.dtype

    @property
    def size(self) -> int:
        return self.dtype.itemsize

    @property
    def names(self) -> tuple[str, ...]:
        return self.dtype.names or ()


def layout(entries) -> Layout:
    """The layout of mapped (index, subindex, bits) entries; only whole bytes are supported."""
    names, formats, offsets, offset = [], [], [], 0
    for index, sub, bits in entries:
        if bits % 8:
            raise ConfigError(
                f"0x{index:04X}:{sub:02X} is mapped with {bits} bits: only whole bytes are supported"
            )
        if index:  # index 0 is a gap
            known = CIA402_FIELDS.get(index)
            if known and sub == 0 and TYPES[known[1]][1] == bits:
                name, kind = known[0], TYPES[known[1]][0]
            else:
                name, kind = (
                    f"obj_{index:04x}_{sub:02x}",
                    {8: "<u1", 16: "<u2", 32: "<u4"}.get(bits, f"V{bits // 8}"),
                )
            names.append(name)
            formats.append(kind)
            offsets.append(offset)
        offset += bits // 8
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": offset})
    return Layout(tuple(entries), dtype)
