"""Mailbox protocol (ETG.1000.4/.6) and CoE SDO server over one drive's ObjectDictionary.

Input: the content of the SM0 (receive) mailbox as the master wrote it; output: the mailbox to put
into SM1, or None. What SOEM 1.4 sends and checks (ethercatmain.c ecx_mbxsend/ecx_mbxreceive,
ethercatcoe.c ecx_SDOread/ecx_SDOwrite):
- mailbox header 6 B: length u16 (bytes after the header), address u16, channel/priority u8,
  type (bits 0–3; 3 = CoE, 0 = error) | counter << 4 (1..7, 0 = not used);
- CoE header u16: service << 12 (2 = SDO request, 3 = SDO response, 8 = SDO information);
- SDO: command u8, index u16, subindex u8, 4 data bytes.
Served: expedited and normal upload and download, segmented upload and download, abort (with the
object dictionary's CiA 301 code), master abort, and SDO information (ETG.1000.6 §5.6.3: get OD list
in fragments, get object description, get entry description with access rights and PDO mapping
flags; the layout is what SOEM 1.4 ecx_readODlist/ecx_readODdescription/ecx_readOEsingle parse:
CoE header, opcode, reserved, fragments left u16, data).

Complete access (ETG.1000.6 §5.6.2, command bit 4: upload 0x50, download 0x31; SOEM ecx_SDOread /
ecx_SDOwrite with CA, ecx_readPDOmapCA): the whole object in one transfer, from subindex 0 (its u8
value padded to 16 bits, as SOEM's ec_PDOassignt/ec_PDOdesct/ec_SMcommtypet lay it out) or from
subindex 1, every subindex up to the highest the object has, expedited, normal or segmented by size.
A download writes subindex 0 := 0, the entries, then subindex 0 := its new value, so a PDO mapping
is checked as the subindex-by-subindex sequence is. Aborts: 0x06010000 for a server without complete
access, a subindex other than 0/1 or an object with one entry only; 0x06010004 for an object with a
gap in its subindices or a string entry (variable length). Whether a device advertises it is its
SII's CoE details bit 0x20 (ESI Mailbox/CoE@CompleteAccess).
"""

from __future__ import annotations

import logging
import struct

from drive_emulator.objects import DATATYPES, ObjectDictionary
from transport.errors import ABORT_LENGTH, SdoAbort

log = logging.getLogger("hil.ethercat.coe")

MBX_HEADER_SIZE = 6
MBX_TYPE_ERR = 0x00
MBX_TYPE_COE = 0x03
COE_EMERGENCY = 1
COE_SDO_REQUEST = 2
COE_SDO_RESPONSE = 3
COE_SDO_INFO = 8

# Mailbox error detail codes (ETG.1000.6 Table 29; SOEM ethercatprint.c).
MBXERR_SYNTAX = 0x0001
MBXERR_UNSUPPORTED_PROTOCOL = 0x0002
MBXERR_INVALID_HEADER = 0x0005
MBXERR_SIZE_TOO_SHORT = 0x0006
MBXERR_INVALID_SIZE = 0x0008

ABORT_TOGGLE = 0x05030000
ABORT_COMMAND = 0x05040001
ABORT_UNSUPPORTED = 0x06010000
ABORT_COMPLETE_ACCESS = 0x06010004
ABORT_TOO_LONG = 0x06070012
ABORT_TOO_SHORT = 0x06070013
ABORT_GENERAL = 0x08000000

SDO_HEADER_SIZE = 2 + 4 + 4  # CoE header, command + index + subindex, data / size

# SDO information opcodes (ETG.1000.6 Table 42; SOEM ethercattype.h ECT_GET_*).
INFO_OD_LIST_REQ, INFO_OD_LIST_RES = 0x01, 0x02
INFO_OD_REQ, INFO_OD_RES = 0x03, 0x04
INFO_OE_REQ, INFO_OE_RES = 0x05, 0x06
INFO_ERROR = 0x07


def _datatype_code(entry) -> int:
    return DATATYPES[entry.datatype][0]


def next_counter(counter: int) -> int:
    return 1 if counter >= 7 else counter + 1


class CoeServer:
    """One drive's mailbox endpoint. `out_size` is the SM1 length (the largest reply)."""

    def __init__(
        self,
        od: ObjectDictionary,
        out_size: int = 128,
        drive: int | None = None,
        complete_access: bool = True,
    ):
        self.od = od
        self.complete_access = complete_access
        self.out_size = out_size
        self.drive = drive
        self.stats = {"requests": 0, "aborts": 0, "mailbox_errors": 0, "repeated": 0}
        self.mappable: tuple[frozenset, frozenset] = (frozenset(), frozenset())  # RxPDO, TxPDO
        self.reset()

    def reset(self) -> None:
        """Forget counters and transfers in progress (INIT, mailbox reconfigured)."""
        self._last_counter = 0
        self._counter = 0
        self._upload: tuple[int, int, bytes, int] | None = None  # index, sub, remaining, toggle
        self._download: dict | None = None

    # -- mailbox ----------------------------------------------------------------------------------
    def _mailbox(self, kind: int, payload: bytes) -> bytes:
        self._counter = next_counter(self._counter)
        return struct.pack("<HHBB", len(payload), 0, 0, kind | self._counter << 4) + payload

    def _mailbox_error(self, detail: int) -> bytes:
        self.stats["mailbox_errors"] += 1
        return self._mailbox(MBX_TYPE_ERR, struct.pack("<HH", 0x0001, detail))

    def emergency(self, error_code: int, error_register: int) -> bytes:
        """A CoE emergency (service 1): error code u16, error register 0x1001 u8, 5 manufacturer
        bytes (CiA 301 EMCY as ETG.1000.6 carries it; SOEM ec_emcyt)."""
        body = struct.pack("<HHB5s", COE_EMERGENCY << 12, error_code, error_register, bytes(5))
        return self._mailbox(MBX_TYPE_COE, body)

    def handle(self, mailbox: bytes) -> bytes | list[bytes] | None:
        if len(mailbox) < MBX_HEADER_SIZE:
            return self._mailbox_error(MBXERR_SIZE_TOO_SHORT)
        length, _address, _channel, type_counter = struct.unpack_from("<HHBB", mailbox)
        kind, counter = type_counter & 0x0F, type_counter >> 4 & 0x07
        if length > len(mailbox) - MBX_HEADER_SIZE:
            return self._mailbox_error(MBXERR_INVALID_SIZE)
        if counter and counter == self._last_counter:
            # A repeated request (the master sent it again because it missed our reply to the first):
            # not executed twice. The reply to the first one is in SM1 or was read.
            self.stats["repeated"] += 1
            return None
        self._last_counter = counter
        self.stats["requests"] += 1
        body = mailbox[MBX_HEADER_SIZE : MBX_HEADER_SIZE + length]
        if kind != MBX_TYPE_COE:
            return self._mailbox_error(MBXERR_UNSUPPORTED_PROTOCOL)
        if len(body) < 2:
            return self._mailbox_error(MBXERR_SIZE_TOO_SHORT)
        service = struct.unpack_from("<H", body)[0] >> 12
        if service == COE_SDO_REQUEST:
            if len(body) < 6:
                return self._mailbox_error(MBXERR_SIZE_TOO_SHORT)
            return self._sdo(body)
        if service == COE_SDO_INFO:
            if len(body) < 6:
                return self._mailbox_error(MBXERR_SIZE_TOO_SHORT)
            return self._sdo_info(body)
        return self._mailbox_error(MBXERR_INVALID_HEADER)

    # -- SDO information --------------------------------------------------------------------------
    def _info(self, opcode: int, data: bytes, fragments_left: int = 0) -> bytes:
        incomplete = 0x80 if fragments_left else 0
        header = struct.pack("<HBBH", COE_SDO_INFO << 12, opcode | incomplete, 0, fragments_left)
        return self._mailbox(MBX_TYPE_COE, header + data)

    def _info_error(self, code: int) -> bytes:
        return self._info(INFO_ERROR, struct.pack("<I", code))

    def _objects(self) -> dict[int, list]:
        objects: dict[int, list] = {}
        for entry in self.od:
            objects.setdefault(entry.index, []).append(entry)
        return objects

    def _access(self, entry) -> int:
        access = 0x0007 | (0x0038 if entry.writable else 0)  # read in PRE-OP/SAFE-OP/OP, write too
        rx, tx = self.mappable
        if (entry.index, entry.subindex) in rx:
            access |= 0x0040
        if (entry.index, entry.subindex) in tx:
            access |= 0x0080
        return access

    def _sdo_info(self, body: bytes) -> bytes | list[bytes]:
        opcode = body[2] & 0x7F
        data = body[6:]
        objects = self._objects()
        if opcode == INFO_OD_LIST_REQ:
            list_type = struct.unpack_from("<H", data)[0] if len(data) >= 2 else 1
            lists = {
                1: sorted(objects),
                2: sorted(i for i, es in objects.items() if any(self._access(e) & 0x40 for e in es)),
                3: sorted(i for i, es in objects.items() if any(self._access(e) & 0x80 for e in es)),
                4: [],
                5: [],
            }
            if list_type == 0:  # the number of objects of each list
                words = [len(lists[k]) for k in (1, 2, 3, 4, 5)]
            elif list_type in lists:
                words = lists[list_type]
            else:
                return self._info_error(ABORT_UNSUPPORTED)
            payload = struct.pack("<H", list_type) + b"".join(struct.pack("<H", w) for w in words)
            room = (self.out_size - MBX_HEADER_SIZE - 6) & ~1
            chunks = [payload[i : i + room] for i in range(0, len(payload), room)] or [b""]
            return [self._info(INFO_OD_LIST_RES, c, len(chunks) - 1 - k) for k, c in enumerate(chunks)]
        if opcode == INFO_OD_REQ:
            if len(data) < 2:
                return self._mailbox_error(MBXERR_SIZE_TOO_SHORT)
            (index,) = struct.unpack_from("<H", data)
            entries = objects.get(index)
            if entries is None:
                return self._info_error(0x06020000)
            if len(entries) == 1 and entries[0].subindex == 0:
                code, datatype, max_sub, name = 7, _datatype_code(entries[0]), 0, entries[0].name  # VAR
            else:
                first = entries[1] if len(entries) > 1 else entries[0]
                same = len({e.datatype for e in entries[1:]}) == 1
                code = 8 if same else 9  # ARRAY / RECORD
                datatype = _datatype_code(first) if same else 0x002A
                max_sub = max(e.subindex for e in entries)
                name = entries[0].name.removesuffix(" count")
            room = self.out_size - MBX_HEADER_SIZE - 12
            raw = name.encode("ascii", "replace")[:room]
            return self._info(INFO_OD_RES, struct.pack("<HHBB", index, datatype, max_sub, code) + raw)
        if opcode == INFO_OE_REQ:
            if len(data) < 4:
                return self._mailbox_error(MBXERR_SIZE_TOO_SHORT)
            index, sub, value_info = struct.unpack_from("<HBB", data)
            try:
                entry = self.od.entry(index, sub)
            except SdoAbort as abort:
                return self._info_error(abort.code)
            bits = 8 * entry.size_bytes
            room = self.out_size - MBX_HEADER_SIZE - 16
            raw = entry.name.encode("ascii", "replace")[:room]
            # value info: access rights, object category, PDO mapping are in the fixed part; no
            # default/min/max values are sent, so those bits are not echoed.
            head = struct.pack(
                "<HBBHHH", index, sub, value_info & 0x07, _datatype_code(entry), bits, self._access(entry)
            )
            return self._info(INFO_OE_RES, head + raw)
        return self._info_error(ABORT_COMMAND)

    # -- SDO --------------------------------------------------------------------------------------
    def _reply(self, command: int, index: int, sub: int, data: bytes = b"\x00\x00\x00\x00") -> bytes:
        return self._mailbox(
            MBX_TYPE_COE, struct.pack("<HBHB", COE_SDO_RESPONSE << 12, command, index, sub) + data
        )

    def _abort(self, index: int, sub: int, code: int) -> bytes:
        self.stats["aborts"] += 1
        self._upload = self._download = None
        # An abort travels as an SDO *request* (service 2): SOEM recognises it by command 0x80 only
        # after the response check (service 3, same index) failed.
        return self._mailbox(
            MBX_TYPE_COE, struct.pack("<HBHBI", COE_SDO_REQUEST << 12, 0x80, index, sub, code)
        )

    def _sdo(self, body: bytes) -> bytes | None:
        command = body[2]
        index, sub = struct.unpack_from("<HB", body, 3) if len(body) >= 6 else (0, 0)
        ccs = command >> 5
        try:
            if ccs == 1:
                return self._download_initiate(command, index, sub, body)
            if ccs == 0:
                return self._download_segment(command, body)
            if ccs == 2:
                return self._upload_initiate(command, index, sub)
            if ccs == 3:
                return self._upload_segment(command)
            if ccs == 4:  # abort from the master: drop the transfer, no reply
                self._upload = self._download = None
                return None
            return self._abort(index, sub, ABORT_COMMAND)
        except SdoAbort as abort:
            return self._abort(abort.index, abort.subindex, abort.code)
        except Exception:  # a bug behind a getter/setter must not take the bus down
            log.exception("drive %s: SDO 0x%04X:%02X failed", self.drive, index, sub)
            return self._abort(index, sub, ABORT_GENERAL)

    # -- complete access ----------------------------------------------------------------------
    def _complete_entries(self, index: int, sub: int) -> list:
        """The entries a complete access to index from sub (0 or 1) covers, sub 0 first."""
        if not self.complete_access:
            raise SdoAbort(ABORT_UNSUPPORTED, index, sub, detail="complete access not supported")
        if sub > 1:
            raise SdoAbort(ABORT_UNSUPPORTED, index, sub, detail="complete access starts at subindex 0 or 1")
        entries = [e for e in self.od if e.index == index]
        if not entries:
            self.od.entry(index, 0)  # raises the object-missing abort
        subs = [e.subindex for e in entries]
        if subs == [0]:
            raise SdoAbort(
                ABORT_UNSUPPORTED, index, sub, detail="a single-entry object has no complete access"
            )
        if subs != list(range(len(subs))) or any(e.datatype == "str" for e in entries):
            raise SdoAbort(
                ABORT_COMPLETE_ACCESS, index, sub, detail="subindex gaps or variable-length entries"
            )
        return entries

    def _complete_upload_data(self, index: int, sub: int) -> bytes:
        entries = self._complete_entries(index, sub)
        head = entries[0].encode().ljust(2, b"\x00") if sub == 0 else b""  # subindex 0 as 16 bits
        return head + b"".join(e.encode() for e in entries[1:])

    def _complete_download(self, index: int, sub: int, data: bytes) -> None:
        entries = self._complete_entries(index, sub)
        count_entry, values, offset = entries[0], [], 0
        count = data[0] if sub == 0 and data else None
        offset = 2 if sub == 0 else 0
        for entry in entries[1:]:
            if offset >= len(data):
                break
            size = entry.size_bytes
            if offset + size > len(data):
                raise SdoAbort(ABORT_TOO_SHORT, index, entry.subindex, detail="data ends inside an entry")
            values.append((entry, data[offset : offset + size]))
            offset += size
        if offset < len(data):
            raise SdoAbort(ABORT_TOO_LONG, index, sub, detail=f"{len(data) - offset} bytes beyond the object")
        if count is not None and count_entry.writable:
            self._store(count_entry, b"\x00")  # entries are written with subindex 0 = 0 (CiA 301)
        for entry, value in values:
            self._store(entry, value)
        if count is not None and (count_entry.writable or count != count_entry.getter()):
            self._store(count_entry, bytes([count]))

    def _upload_initiate(self, command: int, index: int, sub: int) -> bytes:
        self._upload = self._download = None
        ca = command & 0x10
        data = self._complete_upload_data(index, sub) if ca else self.od.entry(index, sub).encode()
        if 0 < len(data) <= 4:
            cmd = 0x43 | ca | (4 - len(data)) << 2  # expedited, size indicated
            return self._reply(cmd, index, sub, data.ljust(4, b"\x00"))
        room = self.out_size - MBX_HEADER_SIZE - SDO_HEADER_SIZE
        first, rest = data[:room], data[room:]
        if rest:
            self._upload = (index, sub, rest, 0x00)
        return self._reply(0x41 | ca, index, sub, struct.pack("<I", len(data)) + first)

    def _upload_segment(self, command: int) -> bytes:
        if self._upload is None:
            raise SdoAbort(ABORT_COMMAND, 0, 0, detail="upload segment without an upload in progress")
        index, sub, remaining, toggle = self._upload
        if command & 0x10 != toggle:
            raise SdoAbort(ABORT_TOGGLE, index, sub)
        room = self.out_size - MBX_HEADER_SIZE - 3
        chunk, remaining = remaining[:room], remaining[room:]
        cmd = toggle | (0x00 if remaining else 0x01)
        if len(chunk) < 7:
            cmd |= (7 - len(chunk)) << 1
        self._upload = (index, sub, remaining, toggle ^ 0x10) if remaining else None
        payload = bytes([cmd]) + chunk.ljust(7, b"\x00")
        return self._mailbox(MBX_TYPE_COE, struct.pack("<H", COE_SDO_RESPONSE << 12) + payload)

    def _download_initiate(self, command: int, index: int, sub: int, body: bytes) -> bytes:
        self._upload = self._download = None
        if len(body) < SDO_HEADER_SIZE:
            raise SdoAbort(ABORT_COMMAND, index, sub, detail="download request shorter than 10 bytes")
        if command & 0x10:
            return self._complete_download_initiate(command, index, sub, body)
        entry = self.od.entry(index, sub)  # aborts for a missing object/subindex
        if command & 0x02:  # expedited
            size = 4 - (command >> 2 & 0x03) if command & 0x01 else (entry.size_bytes or 4)
            self._store(entry, body[6 : 6 + size])
            return self._reply(0x60, index, sub)
        if not command & 0x01:
            raise SdoAbort(ABORT_COMMAND, index, sub, detail="normal download without a size")
        size = struct.unpack_from("<I", body, 6)[0]
        data = body[10 : 10 + size]
        if entry.datatype != "str" and size != entry.size_bytes:
            raise SdoAbort(
                ABORT_TOO_LONG if size > entry.size_bytes else ABORT_TOO_SHORT,
                index,
                sub,
                detail=f"{entry.name} is {entry.size_bytes} bytes, download announces {size}",
            )
        return self._download_first(index, sub, size, data, lambda whole: self._store(entry, whole))

    def _complete_download_initiate(self, command: int, index: int, sub: int, body: bytes) -> bytes:
        self._complete_entries(index, sub)  # refused before any data when not served
        if command & 0x02:
            size = 4 - (command >> 2 & 0x03) if command & 0x01 else 4
            self._complete_download(index, sub, body[6 : 6 + size])
            return self._reply(0x60, index, sub)
        if not command & 0x01:
            raise SdoAbort(ABORT_COMMAND, index, sub, detail="normal download without a size")
        size = struct.unpack_from("<I", body, 6)[0]
        return self._download_first(
            index, sub, size, body[10 : 10 + size], lambda whole: self._complete_download(index, sub, whole)
        )

    def _download_first(self, index: int, sub: int, size: int, data: bytes, finish) -> bytes:
        """A normal download's first frame: done at once, or segments to follow (then finish(data))."""
        if len(data) < size:
            self._download = {
                "finish": finish,
                "index": index,
                "sub": sub,
                "size": size,
                "data": bytearray(data),
                "toggle": 0x00,
            }
        else:
            finish(data)
        return self._reply(0x60, index, sub)

    def _download_segment(self, command: int, body: bytes) -> bytes:
        state = self._download
        if state is None:
            raise SdoAbort(ABORT_COMMAND, 0, 0, detail="download segment without a download in progress")
        index, sub = state["index"], state["sub"]
        if command & 0x10 != state["toggle"]:
            raise SdoAbort(ABORT_TOGGLE, index, sub)
        segment = body[3:]
        if len(segment) == 7:
            segment = segment[: 7 - (command >> 1 & 0x07)]
        state["data"] += segment
        state["toggle"] ^= 0x10
        if len(state["data"]) > state["size"]:
            raise SdoAbort(ABORT_TOO_LONG, index, sub, detail="more segment data than announced")
        reply = self._mailbox(
            MBX_TYPE_COE, struct.pack("<HB", COE_SDO_RESPONSE << 12, 0x20 | command & 0x10) + bytes(7)
        )
        if command & 0x01:  # last segment
            self._download = None
            if len(state["data"]) != state["size"]:
                raise SdoAbort(ABORT_TOO_SHORT, index, sub, detail="less segment data than announced")
            state["finish"](bytes(state["data"]))
        return reply

    def _store(self, entry, data: bytes) -> None:
        if entry.datatype == "str":
            # Strings are not integers, ObjectDictionary.write refuses them; a writable string entry
            # (setter given) takes the decoded text.
            if entry.setter is None:
                self.od.write(entry.index, entry.subindex, 0)  # raises the read-only abort
            entry.setter(data.decode("utf-8", "replace"))
            return
        if len(data) != entry.size_bytes:
            raise SdoAbort(
                ABORT_LENGTH,
                entry.index,
                entry.subindex,
                detail=f"{entry.name} is {entry.size_bytes} bytes, got {len(data)}",
            )
        self.od.write(entry.index, entry.subindex, entry.decode(data))
