"""ESI (EtherCAT slave information, ETG.2000 XML) for the emulated drive, from the same
DeviceDescription the SII image is built from; and the way back (ESI → description → SII), so a
drive configured from the ESI file in a third-party tool sees exactly what the emulator serves, and
a drive twin can be built from an ESI file.

    from drive_emulator.ethercat.esi import write_esi
    write_esi("hil_cst_drive.xml", drive_description(emulator.identity))
    description_from_esi(Path("vendor.xml").read_text())   # hardened: see parse_esi

What is read: identity (Vendor/Id, Type ProductCode/RevisionNo), name, SMs, the first RxPdo/TxPdo
(Fixed attribute: whether the mapping may be changed), Mailbox/CoE flags (SdoInfo, PdoAssign,
PdoConfig, CompleteAccess), Dc/OpMode (AssignActivate; an op mode without a free-run alternative means the device
needs DC), ESC watchdog registers, EEPROM config data, and Profile/Dictionary objects with their
PdoMapping flag (R/T) for what may be mapped.
"""

from __future__ import annotations

import io
import xml.etree.ElementTree as ET
from pathlib import Path

import defusedxml.ElementTree as SafeET
from defusedxml import DefusedXmlException

from drive_emulator.ethercat.device import (
    COE_DETAILS_COMPLETE_ACCESS,
    COE_DETAILS_PDO_ASSIGN,
    COE_DETAILS_PDO_CONFIG,
    COE_DETAILS_SDO,
    COE_DETAILS_SDO_INFO,
    OBJECT_NAMES,
    RX_MAPPABLE,
    TX_MAPPABLE,
    WATCHDOG_DIVIDER,
    DcSpec,
    DeviceDescription,
    Pdo,
    PdoEntry,
    SyncManager,
)
from drive_emulator.ethercat.sii import build_sii
from hilbase.errors import ConfigError

MAX_ESI_BYTES = 4 << 20  # vendors' ESI files are well below 1 MB; a bound keeps a hostile one cheap
MAX_ESI_DEPTH = 64  # ETG.2000 nests about 10 deep
ESI_TYPES = {"USINT": 8, "SINT": 8, "UINT": 16, "INT": 16, "UDINT": 32, "DINT": 32, "BOOL": 1}


def _hex(value: int, digits: int = 8) -> str:
    return f"#x{value:0{digits}X}"


class _Missing(Exception):
    """A required element or attribute is absent; description_from_esi names the file."""


def _find(el: ET.Element, path: str) -> ET.Element:
    found = el.find(path)
    if found is None:
        raise _Missing(f"<{el.tag}> has no <{path}>")
    return found


def _text(el: ET.Element, path: str) -> str:
    text = el.findtext(path)
    if text is None:
        raise _Missing(f"<{el.tag}> has no <{path}>")
    return text


def _attr(el: ET.Element, name: str) -> str:
    value = el.get(name)
    if value is None:
        raise _Missing(f"<{el.tag}> has no attribute {name}")
    return value


def _int(text: str) -> int:
    text = text.strip()
    if text.lower().startswith("#x"):
        return int(text[2:], 16)
    return int(text, 0)


def _pdo_element(parent: ET.Element, tag: str, p: Pdo, fixed: bool) -> None:
    el = ET.SubElement(parent, tag, Fixed="1" if fixed else "0", Mandatory="1", Sm=str(p.sm))
    ET.SubElement(el, "Index").text = _hex(p.index, 4)
    ET.SubElement(el, "Name").text = p.name
    for e in p.entries:
        entry = ET.SubElement(el, "Entry")
        ET.SubElement(entry, "Index").text = _hex(e.index, 4)
        ET.SubElement(entry, "SubIndex").text = str(e.subindex)
        ET.SubElement(entry, "BitLen").text = str(e.bitlen)
        ET.SubElement(entry, "Name").text = e.name
        ET.SubElement(entry, "DataType").text = e.datatype


def esi_xml(desc: DeviceDescription) -> str:
    root = ET.Element("EtherCATInfo", Version="1.6")
    vendor = ET.SubElement(root, "Vendor")
    ET.SubElement(vendor, "Id").text = _hex(desc.vendor_id)
    ET.SubElement(vendor, "Name").text = desc.vendor_name
    descriptions = ET.SubElement(root, "Descriptions")
    group = ET.SubElement(ET.SubElement(descriptions, "Groups"), "Group")
    ET.SubElement(group, "Type").text = desc.group_type
    ET.SubElement(group, "Name").text = desc.group_name
    device = ET.SubElement(ET.SubElement(descriptions, "Devices"), "Device", Physics="YY")
    ET.SubElement(
        device, "Type", ProductCode=_hex(desc.product_code), RevisionNo=_hex(desc.revision)
    ).text = desc.type_name
    ET.SubElement(device, "Name").text = desc.name
    ET.SubElement(device, "GroupType").text = desc.group_type
    profile = ET.SubElement(device, "Profile")
    ET.SubElement(profile, "ProfileNo").text = str(desc.profile)
    ET.SubElement(profile, "AddInfo").text = "2"  # servo drive
    if (desc.rx_mappable, desc.tx_mappable) != (RX_MAPPABLE, TX_MAPPABLE):
        objects = ET.SubElement(ET.SubElement(profile, "Dictionary"), "Objects")
        for direction, keys in (("R", desc.rx_mappable), ("T", desc.tx_mappable)):
            for index, _sub in sorted(keys):
                obj = ET.SubElement(objects, "Object")
                ET.SubElement(obj, "Index").text = _hex(index, 4)
                ET.SubElement(obj, "Name").text = OBJECT_NAMES.get(index, f"Object {index:04X}")
                ET.SubElement(ET.SubElement(obj, "Flags"), "PdoMapping").text = direction
    for f in desc.fmmus:
        ET.SubElement(device, "Fmmu").text = f
    for sm in desc.sync_managers:
        ET.SubElement(
            device,
            "Sm",
            DefaultSize=str(sm.length),
            StartAddress=_hex(sm.start, 4),
            ControlByte=_hex(sm.control, 2),
            Enable=str(sm.enable),
        ).text = sm.kind
    _pdo_element(device, "RxPdo", desc.rxpdo, desc.pdo_fixed)
    _pdo_element(device, "TxPdo", desc.txpdo, desc.pdo_fixed)
    mailbox = ET.SubElement(device, "Mailbox", DataLinkLayer="1")

    def flag(bit):
        return "1" if desc.coe_details & bit else "0"

    ET.SubElement(
        mailbox,
        "CoE",
        SdoInfo=flag(COE_DETAILS_SDO_INFO),
        PdoAssign=flag(COE_DETAILS_PDO_ASSIGN),
        PdoConfig=flag(COE_DETAILS_PDO_CONFIG),
        PdoUpload="0",
        CompleteAccess=flag(COE_DETAILS_COMPLETE_ACCESS),
    )
    if desc.dc is not None:
        dc = ET.SubElement(device, "Dc")
        if not desc.dc.required:
            free = ET.SubElement(dc, "OpMode")
            ET.SubElement(free, "Name").text = "FreeRun"
            ET.SubElement(free, "Desc").text = "Free run (no DC)"
            ET.SubElement(free, "AssignActivate").text = "#x0000"
        mode = ET.SubElement(dc, "OpMode")
        ET.SubElement(mode, "Name").text = desc.dc.op_mode
        ET.SubElement(mode, "Desc").text = desc.dc.description
        ET.SubElement(mode, "AssignActivate").text = _hex(desc.dc.assign_activate, 4)
        ET.SubElement(mode, "CycleTimeSync0", Factor="1").text = "0"
        ET.SubElement(mode, "MinCycleTime").text = str(desc.dc.min_cycle_ns)
    esc = ET.SubElement(device, "ESC")
    ET.SubElement(esc, "Reg0400").text = str(WATCHDOG_DIVIDER)
    ET.SubElement(esc, "Reg0420").text = str(desc.watchdog_time)
    eeprom = ET.SubElement(device, "Eeprom")
    ET.SubElement(eeprom, "ByteSize").text = str(desc.eeprom_bytes)
    # ConfigData: SII words 0..6 (PDI control … ), as an ESI tool writes them to the EEPROM.
    ET.SubElement(eeprom, "ConfigData").text = build_sii(desc)[:14].hex().upper()
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def write_esi(path: str | Path, desc: DeviceDescription) -> Path:
    path = Path(path)
    path.write_text(esi_xml(desc), encoding="utf-8")
    return path


def _parse_pdo(el: ET.Element) -> Pdo:
    entries = tuple(
        PdoEntry(
            _int(_text(e, "Index")),
            _int(e.findtext("SubIndex", "0")),
            _int(_text(e, "BitLen")),
            e.findtext("DataType", ""),  # a gap entry (index 0) has neither
            e.findtext("Name", ""),
        )
        for e in el.findall("Entry")
    )
    return Pdo(_int(_text(el, "Index")), _text(el, "Name"), int(_attr(el, "Sm")), entries)


def parse_esi(xml_text: str | bytes, source: str = "ESI") -> ET.Element:
    """The ESI's root element, parsed without DTDs, entities or external references (defusedxml),
    within MAX_ESI_BYTES and MAX_ESI_DEPTH. Raises ConfigError naming the file and the bound."""
    raw = xml_text.encode("utf-8") if isinstance(xml_text, str) else bytes(xml_text)
    if len(raw) > MAX_ESI_BYTES:
        raise ConfigError(f"{source}: {len(raw)} bytes, more than the {MAX_ESI_BYTES} an ESI file may have")
    depth = 0
    root = None
    try:
        for event, element in SafeET.iterparse(
            io.BytesIO(raw), events=("start", "end"), forbid_dtd=True, forbid_entities=True
        ):
            if event == "start":
                depth += 1
                if root is None:
                    root = element
                if depth > MAX_ESI_DEPTH:
                    raise ConfigError(f"{source}: XML nested deeper than {MAX_ESI_DEPTH} levels")
            else:
                depth -= 1
    except DefusedXmlException as error:
        raise ConfigError(
            f"{source}: refused ({type(error).__name__}: DTDs and entities are not accepted)"
        ) from None
    except ET.ParseError as error:
        raise ConfigError(f"{source}: not well-formed XML ({error})") from None
    if root is None or root.tag != "EtherCATInfo":
        raise ConfigError(f"{source}: root element is not EtherCATInfo")
    return root


def _dc_spec(device: ET.Element) -> DcSpec | None:
    modes = device.findall("Dc/OpMode")
    if not modes:
        return None
    synced = [m for m in modes if _int(m.findtext("AssignActivate", "0")) & 0x0300]
    if not synced:
        return None
    mode = synced[0]
    return DcSpec(
        assign_activate=_int(_text(mode, "AssignActivate")),
        required=len(synced) == len(modes),  # no free-run alternative
        min_cycle_ns=int(mode.findtext("MinCycleTime", "125000")),
        op_mode=mode.findtext("Name", "DC"),
        description=mode.findtext("Desc", ""),
    )


def _mappable(device: ET.Element) -> tuple[frozenset, frozenset]:
    objects = device.findall("Profile/Dictionary/Objects/Object")
    if not objects:
        return RX_MAPPABLE, TX_MAPPABLE
    rx, tx = set(), set()
    for obj in objects:
        flag = (obj.findtext("Flags/PdoMapping") or "").upper()
        index = _int(_text(obj, "Index"))
        if "R" in flag:
            rx.add((index, 0))
        if "T" in flag:
            tx.add((index, 0))
    return frozenset(rx), frozenset(tx)


def description_from_esi(xml_text: str | bytes, source: str = "ESI") -> DeviceDescription:
    """The DeviceDescription an ESI file describes (first device). Raises ConfigError."""
    root = parse_esi(xml_text, source)
    device = root.find("Descriptions/Devices/Device")
    if device is None:
        raise ConfigError(f"{source}: no Descriptions/Devices/Device")
    try:
        return _description(root, device)
    except _Missing as error:
        raise ConfigError(f"{source}: incomplete device description: {error}") from None
    except (KeyError, ValueError, TypeError, AttributeError) as error:
        raise ConfigError(f"{source}: incomplete device description ({error!r})") from None


def _description(root: ET.Element, device: ET.Element) -> DeviceDescription:
    type_el = _find(device, "Type")
    sms = [
        SyncManager(
            _int(_attr(sm, "StartAddress")),
            int(sm.get("DefaultSize", "0")),
            _int(_attr(sm, "ControlByte")),
            int(sm.get("Enable", "1")),
            sm.text or "",
        )
        for sm in device.findall("Sm")
    ]
    by_kind = {sm.kind: sm for sm in sms}
    config = bytes.fromhex(device.findtext("Eeprom/ConfigData", "0500"))
    group = root.find("Descriptions/Groups/Group")
    coe = device.find("Mailbox/CoE")
    details = COE_DETAILS_SDO
    if coe is not None:
        for attr, bit in (
            ("SdoInfo", COE_DETAILS_SDO_INFO),
            ("PdoAssign", COE_DETAILS_PDO_ASSIGN),
            ("PdoConfig", COE_DETAILS_PDO_CONFIG),
            ("CompleteAccess", COE_DETAILS_COMPLETE_ACCESS),
        ):
            if coe.get(attr, "0") in ("1", "true"):
                details |= bit
    rx_el, tx_el = _find(device, "RxPdo"), _find(device, "TxPdo")
    rx_mappable, tx_mappable = _mappable(device)
    return DeviceDescription(
        vendor_id=_int(_text(root, "Vendor/Id")),
        product_code=_int(_attr(type_el, "ProductCode")),
        revision=_int(_attr(type_el, "RevisionNo")),
        name=_text(device, "Name"),
        vendor_name=_text(root, "Vendor/Name"),
        type_name=type_el.text or "",
        group_type=_text(device, "GroupType"),
        group_name=group.findtext("Name", "") if group is not None else "",
        mbx_out=(by_kind["MBoxOut"].start, by_kind["MBoxOut"].length),
        mbx_in=(by_kind["MBoxIn"].start, by_kind["MBoxIn"].length),
        outputs_start=by_kind["Outputs"].start,
        inputs_start=by_kind["Inputs"].start,
        rxpdo=_parse_pdo(rx_el),
        txpdo=_parse_pdo(tx_el),
        watchdog_time=int(device.findtext("ESC/Reg0420", "1000")),
        pdi_control=config[0] | config[1] << 8,
        coe_details=details,
        profile=int(device.findtext("Profile/ProfileNo", "402")),
        eeprom_bytes=int(device.findtext("Eeprom/ByteSize", "2048")),
        fmmus=tuple(f.text or "" for f in device.findall("Fmmu")),
        pdo_fixed=rx_el.get("Fixed", "1") in ("1", "true"),
        rx_mappable=rx_mappable,
        tx_mappable=tx_mappable,
        dc=_dc_spec(device),
    )


def load_esi(path: str | Path) -> DeviceDescription:
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as error:
        raise ConfigError(f"{path}: cannot read the ESI file ({error.strerror})") from None
    if size > MAX_ESI_BYTES:
        raise ConfigError(f"{path}: {size} bytes, more than the {MAX_ESI_BYTES} an ESI file may have")
    return description_from_esi(path.read_bytes(), str(path))


def esi_for_config(emulator_config_path: str | Path) -> str:
    """The ESI text of the drives an emulator config describes (identity, SM watchdog)."""
    from drive_emulator.config import load_emulator_config
    from drive_emulator.ethercat.device import drive_description

    config = load_emulator_config(emulator_config_path)
    return esi_xml(drive_description(config.identity, config.watchdog_timeout_s))


if __name__ == "__main__":  # python -m drive_emulator.ethercat.esi OUT.xml [drives.toml]
    import sys

    if len(sys.argv) < 2:
        sys.exit(
            "usage: python -m drive_emulator.ethercat.esi OUT.xml [EMULATOR_CONFIG.toml] "
            "(default configs/arm6/drives.toml)"
        )
    config_path = (
        sys.argv[2] if len(sys.argv) > 2 else Path(__file__).resolve().parents[2] / "configs/arm6/drives.toml"
    )
    Path(sys.argv[1]).write_text(esi_for_config(config_path))
    print(sys.argv[1])
