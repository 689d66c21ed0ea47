"""EtherCAT emulator units without root: frames, working counters, ESC registers and AL state
machine, mailbox/CoE (incl. segmented transfers), SII/ESI generation, malformed frame counting.
Frames are built here the way SOEM builds them and fed to EscChain.handle_frame in process."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from drive_emulator.ethercat import frame as fr
from drive_emulator.ethercat.chain import EscChain
from drive_emulator.ethercat.coe import CoeServer
from drive_emulator.ethercat.device import drive_description
from drive_emulator.ethercat.esc import (
    AL_INVALID_MAILBOX_CONFIG,
    AL_INVALID_STATE_CHANGE,
    AL_SM_WATCHDOG,
    OP,
    PREOP,
    SAFEOP,
)
from drive_emulator.ethercat.esi import description_from_esi, write_esi
from drive_emulator.ethercat.frame import Cmd
from drive_emulator.ethercat.sii import build_sii, crc8, parse_sii
from drive_emulator.ethercat.testing import (
    LONG_STRING,
    LONG_STRING_INDEX,
    WRITABLE_STRING_INDEX,
    make_emulator,
)
from drive_emulator.objects import ObjectDictionary
from transport import cia402, pdo

N = 6
IDENTITY = {"vendor_id": 0x00000A1E, "product_code": 0x00402001, "revision": 1, "name": "hil CST drive"}


class FakeTime:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


class MiniMaster:
    """Builds frames like SOEM and checks replies (index, length)."""

    def __init__(self, chain: EscChain):
        self.chain = chain
        self.idx = 0

    def send(self, *datagrams):
        specs = []
        for cmd, adp, ado, data in datagrams:
            self.idx = (self.idx + 1) & 0xFF
            specs.append((cmd, self.idx, adp, ado, data))
        request = fr.build_frame(specs)
        reply = self.chain.handle_frame(request)
        self.chain.finish_frame()  # as the server does once the reply is sent
        assert reply is not None and len(reply) == len(request)
        out = fr.parse_reply(reply)
        assert [d.idx for d in out] == [s[1] for s in specs]
        return out

    def one(self, cmd, adp, ado, data):
        d = self.send((cmd, adp, ado, data))[0]
        return d.data, d.wkc

    def fprd(self, station, ado, n):
        return self.one(Cmd.FPRD, station, ado, bytes(n))

    def fpwr(self, station, ado, data):
        return self.one(Cmd.FPWR, station, ado, data)[1]

    def lrw(self, address, data):
        adp, ado = fr.logical_address(address)
        return self.one(Cmd.LRW, adp, ado, data)

    # -- SOEM-like bring-up ------------------------------------------------------------------------
    def enumerate(self):
        for i in range(N):
            assert self.one(Cmd.APWR, (-i) & 0xFFFF, 0x0010, struct.pack("<H", 0x1001 + i))[1] == 1

    def configure_mailbox(self, station):
        sm = struct.pack("<HHI", 0x1000, 128, 0x00010026) + struct.pack("<HHI", 0x1080, 128, 0x00010022)
        assert self.fpwr(station, 0x0800, sm) == 1

    def request_state(self, station, state):
        assert self.fpwr(station, 0x0120, struct.pack("<H", state)) == 1
        data, _ = self.fprd(station, 0x0130, 6)
        status, _, code = struct.unpack("<HHH", data)
        return status, code

    def configure_process_data(self, station, i):
        self.fpwr(station, 0x0810, struct.pack("<HHI", 0x1100, 7, 0x00010064))
        self.fpwr(station, 0x0818, struct.pack("<HHI", 0x1180, 15, 0x00010020))
        out_fmmu = struct.pack("<IHBBHBBBxxx", 7 * i, 7, 0, 7, 0x1100, 0, 2, 1)
        in_fmmu = struct.pack("<IHBBHBBBxxx", 7 * N + 15 * i, 15, 0, 7, 0x1180, 0, 1, 1)
        self.fpwr(station, 0x0600, out_fmmu + in_fmmu)

    def bring_to_op(self):
        self.enumerate()
        for i in range(N):
            station = 0x1001 + i
            self.configure_mailbox(station)
            assert self.request_state(station, PREOP | 0x10)[0] == PREOP
            self.configure_process_data(station, i)
            assert self.request_state(station, SAFEOP)[0] == SAFEOP
            assert self.request_state(station, OP)[0] == OP

    # -- mailbox / SDO -----------------------------------------------------------------------------
    def mailbox(self, station, payload, counter):
        mbx = struct.pack("<HHBB", len(payload), 0, 0, 0x03 | counter << 4) + payload
        assert self.fpwr(station, 0x1000, mbx.ljust(128, b"\x00")) == 1
        status, wkc = self.fprd(station, 0x080D, 2)
        assert wkc == 1 and status[0] & 0x08, "reply expected in SM1"
        data, wkc = self.fprd(station, 0x1080, 128)
        assert wkc == 1
        length = struct.unpack_from("<H", data)[0]
        return data[: 6 + length]


@pytest.fixture
def emulator():
    em = make_emulator(extra_objects=True)
    yield em
    em.close()


@pytest.fixture
def chain(emulator):
    # 1 s SM watchdog, as lockstep runs use: on a loaded machine 100 ms between two frames happens.
    return EscChain(emulator, watchdog_timeout_s=1.0)


# -- frames ---------------------------------------------------------------------------------------
def test_frame_roundtrip_and_more_follows_bit():
    frame = fr.build_frame(
        [(Cmd.BRD, 1, 0, 0x0000, b"\x00\x00"), (Cmd.FPRD, 2, 0x1001, 0x0130, bytes(6))], pad_to=60
    )
    assert len(frame) == 60
    dgs = fr.parse_frame(frame)
    assert [(d.cmd, d.idx, d.length, d.more) for d in dgs] == [(Cmd.BRD, 1, 2, True), (Cmd.FPRD, 2, 6, False)]
    assert dgs[1].adp == 0x1001 and dgs[1].ado == 0x0130


@pytest.mark.parametrize(
    "mangle, reason",
    [
        (lambda f: f[:15], "short"),
        (lambda f: f[:14] + struct.pack("<H", (len(f) - 16) | 4 << 12) + f[16:], "type"),
        (lambda f: f[:14] + struct.pack("<H", 0x7FF | 1 << 12) + f[16:], "truncated"),
        (lambda f: f[:22] + struct.pack("<H", 200) + f[24:], "datagram_length"),
        (lambda f: f[:16] + b"\x20" + f[17:], "command"),
        (lambda f: f[:14] + struct.pack("<H", 8 | 1 << 12) + f[16:], "datagram_header"),
    ],
)
def test_malformed_frames_are_rejected_with_a_reason(mangle, reason):
    good = fr.build_frame([(Cmd.BRD, 1, 0, 0, b"\x00\x00")])
    with pytest.raises(fr.MalformedFrame) as info:
        fr.parse_frame(mangle(good))
    assert info.value.reason == reason


def test_malformed_frames_are_dropped_counted_and_the_chain_keeps_serving(chain):
    good = fr.build_frame([(Cmd.BRD, 1, 0, 0, b"\x00\x00")])
    bad = [good[:15], good[:22] + struct.pack("<H", 300) + good[24:], b"\x00" * 60, good[:-3]]
    for frame in bad:
        assert chain.handle_frame(frame) is None
    foreign = bytearray(good)
    foreign[12:14] = b"\x08\x00"  # IPv4
    assert chain.handle_frame(bytes(foreign)) is None
    assert chain.stats["malformed"] == 3 and chain.stats["foreign"] == 2  # 60 zero bytes: EtherType 0
    assert fr.parse_reply(chain.handle_frame(good))[0].wkc == N


# -- addressing and working counters ---------------------------------------------------------------
def test_broadcast_read_counts_every_esc_and_increments_adp(chain):
    m = MiniMaster(chain)
    reply = m.send((Cmd.BRD, 0, 0x0000, b"\x00\x00"))[0]
    assert reply.wkc == N and reply.adp == N
    assert reply.data[0] == 0x11  # ESC type, ORed


def test_auto_increment_addresses_position_and_configured_address_matches(chain):
    m = MiniMaster(chain)
    m.enumerate()
    data, wkc = m.one(Cmd.APRD, (-2) & 0xFFFF, 0x0010, b"\x00\x00")
    assert wkc == 1 and struct.unpack("<H", data)[0] == 0x1003
    data, wkc = m.fprd(0x1004, 0x0010, 2)
    assert wkc == 1 and struct.unpack("<H", data)[0] == 0x1004
    assert m.fprd(0x7777, 0x0010, 2)[1] == 0  # nobody
    # 0x0008 features: DC (bit 2), 64-bit (bit 3), as the ET1100 in 0x0000 has
    assert m.fprd(0x1001, 0x0008, 2)[0][0] & 0x0C == 0x0C
    # DL status: PDI operational and its watchdog running (bit 1), as a running device shows it
    assert struct.unpack("<H", m.fprd(0x1001, 0x0110, 2)[0])[0] & 0x0003 == 0x0003


def test_read_write_commands_count_three_and_read_only_registers_keep_their_value(chain):
    m = MiniMaster(chain)
    m.enumerate()
    data, wkc = m.one(Cmd.FPRW, 0x1001, 0x0200, b"\x34\x12")  # IRQ mask: plain register
    assert wkc == 3 and data == b"\x00\x00"
    assert m.fprd(0x1001, 0x0200, 2)[0] == b"\x34\x12"
    assert m.fpwr(0x1001, 0x0000, b"\xaa\xbb") == 1  # ESC type is read-only
    assert m.fprd(0x1001, 0x0000, 1)[0] == b"\x11"
    assert m.fpwr(0x1001, 0x0130, b"\x08\x00") == 1  # AL status is read-only
    assert m.fprd(0x1001, 0x0130, 1)[0] == b"\x01"
    # ARMW: the addressed ESC (position 0) reads its system time, the others take it (+1 each)
    data, wkc = m.one(Cmd.ARMW, 0, 0x0910, bytes(8))
    assert wkc == N and struct.unpack("<Q", data)[0] > 0


def test_eeprom_interface_reads_the_sii_synchronously(chain):
    m = MiniMaster(chain)
    m.enumerate()
    status, _ = m.fprd(0x1002, 0x0502, 2)
    assert struct.unpack("<H", status)[0] & 0x0040  # 8-byte reads, never busy
    assert m.fpwr(0x1002, 0x0502, struct.pack("<HHH", 0x0100, 0x0008, 0)) == 1
    data, _ = m.fprd(0x1002, 0x0508, 8)
    vendor, product = struct.unpack("<II", data)
    assert (vendor, product) == (IDENTITY["vendor_id"], IDENTITY["product_code"])
    m.fpwr(0x1002, 0x0502, struct.pack("<HHH", 0x0100, 0x000E, 0))
    assert struct.unpack("<I", m.fprd(0x1002, 0x0508, 4)[0])[0] == 2  # serial = position + 1
    m.fpwr(0x1002, 0x0502, struct.pack("<HHH", 0x0100, 0x7FF0, 0))
    assert m.fprd(0x1002, 0x0508, 8)[0] == b"\xff" * 8
    assert not struct.unpack("<H", m.fprd(0x1002, 0x0502, 2)[0])[0] & 0xF800  # no error bits


# -- AL state machine ------------------------------------------------------------------------------
def test_invalid_transition_sets_error_until_acknowledged(chain):
    m = MiniMaster(chain)
    m.enumerate()
    assert m.request_state(0x1001, OP) == (0x01 | 0x10, AL_INVALID_STATE_CHANGE)
    assert m.request_state(0x1001, PREOP) == (0x11, AL_INVALID_STATE_CHANGE)  # held: no ack
    assert m.request_state(0x1001, 0x01 | 0x10) == (0x01, 0)  # ack clears it


def test_pre_op_needs_a_valid_mailbox_configuration(chain):
    m = MiniMaster(chain)
    m.enumerate()
    assert m.request_state(0x1001, PREOP) == (0x11, AL_INVALID_MAILBOX_CONFIG)
    m.configure_mailbox(0x1001)
    assert m.request_state(0x1001, PREOP | 0x10) == (PREOP, 0)


def test_process_data_working_counter_by_state_and_lockstep_steps_once_per_lrw(chain, emulator):
    m = MiniMaster(chain)
    m.enumerate()
    for i in range(N):
        m.configure_mailbox(0x1001 + i)
        m.request_state(0x1001 + i, PREOP | 0x10)
        m.configure_process_data(0x1001 + i, i)
        m.request_state(0x1001 + i, SAFEOP)
    size = (7 + 15) * N
    _, wkc = m.lrw(0, bytes(size))
    assert wkc == N  # SAFE-OP: inputs only
    for i in range(N):
        m.request_state(0x1001 + i, OP)
    rx = pdo.rx_image(N)
    rx["mode"] = cia402.MODE_CST
    rx["controlword"] = 0x06
    cycle = emulator.cycle
    data, wkc = m.lrw(0, rx.tobytes() + bytes(15 * N))
    assert wkc == 3 * N and emulator.cycle == cycle + 1
    # Answer first, step after: this reply holds the inputs from before these outputs acted
    # (shutdown not yet applied), the next one those of the period they acted in.
    tx = np.frombuffer(data[7 * N :], dtype=pdo.TXPDO)
    assert not any(
        cia402.state_from_statusword(int(s)) == cia402.State.READY_TO_SWITCH_ON for s in tx["statusword"]
    )
    # The same frame again (a retry with the same index): same reply, no second plant step.
    request = fr.build_frame([(Cmd.LRW, 0x42, 0, 0, rx.tobytes() + bytes(15 * N))])
    first = chain.handle_frame(request)
    assert emulator.cycle == cycle + 1  # the step this frame owes comes after its reply
    assert chain.handle_frame(request) == first
    assert emulator.cycle == cycle + 2 and chain.stats["duplicates"] == 1
    tx = np.frombuffer(fr.parse_reply(first)[0].data[7 * N :], dtype=pdo.TXPDO)
    assert all(
        cia402.state_from_statusword(int(s)) == cia402.State.READY_TO_SWITCH_ON for s in tx["statusword"]
    )
    # LRD / LWR count once per direction per ESC
    adp, ado = fr.logical_address(7 * N)
    assert m.one(Cmd.LRD, adp, ado, bytes(15 * N))[1] == N
    assert m.one(Cmd.LWR, 0, 0, rx.tobytes())[1] == N


def test_sm_watchdog_trips_to_safe_op_with_0x001b_and_faults_the_drives_once(emulator):
    clock = FakeTime()
    chain = EscChain(emulator, watchdog_timeout_s=0.1, now=clock)
    m = MiniMaster(chain)
    m.bring_to_op()
    faults = emulator.communication_faults
    rx = pdo.rx_image(N)
    rx["mode"] = cia402.MODE_CST
    m.lrw(0, rx.tobytes() + bytes(15 * N))
    clock.t += 0.09
    chain.poll()
    assert m.fprd(0x1001, 0x0130, 1)[0] == bytes([OP])
    clock.t += 0.02
    chain.poll()
    for i in range(N):
        status, _, code = struct.unpack("<HHH", m.fprd(0x1001 + i, 0x0130, 6)[0])
        assert (status, code) == (SAFEOP | 0x10, AL_SM_WATCHDOG)
    assert emulator.communication_faults == faults + 1
    _, wkc = m.lrw(0, rx.tobytes() + bytes(15 * N))
    assert wkc == N  # outputs refused, inputs still served
    tx = np.frombuffer(m.lrw(0, bytes(22 * N))[0][7 * N :], dtype=pdo.TXPDO)
    assert all(e == 0x8130 for e in tx["error_code"])


# -- mailbox and CoE --------------------------------------------------------------------------------
def _upload(index, sub):
    return struct.pack("<HBHBI", 0x2000, 0x40, index, sub, 0)


def test_mailbox_full_and_empty_rules(chain):
    m = MiniMaster(chain)
    m.enumerate()
    m.configure_mailbox(0x1001)
    m.request_state(0x1001, PREOP | 0x10)
    assert m.fprd(0x1001, 0x1080, 128)[1] == 0  # empty SM1: not executed
    mbx = (struct.pack("<HHBB", 10, 0, 0, 0x13) + _upload(cia402.RATED_TORQUE, 0)).ljust(128, b"\x00")
    assert m.fpwr(0x1001, 0x1000, mbx) == 1
    assert m.fprd(0x1001, 0x080D, 1)[0][0] & 0x08
    data, wkc = m.fprd(0x1001, 0x1080, 128)
    assert wkc == 1 and data[8] == 0x43  # expedited upload of the u32 0x6076
    assert not m.fprd(0x1001, 0x080D, 1)[0][0] & 0x08  # read → empty


def test_sdo_expedited_normal_segmented_and_aborts(chain, emulator):
    m = MiniMaster(chain)
    m.enumerate()
    m.configure_mailbox(0x1001)
    m.request_state(0x1001, PREOP | 0x10)
    counter = iter(range(1, 1000))

    def request(payload):
        return m.mailbox(0x1001, payload, next(counter) % 7 + 1)

    reply = request(_upload(cia402.RATED_TORQUE, 0))
    assert reply[8] == 0x43 and struct.unpack_from("<I", reply, 12)[0] == 248
    # missing object, missing subindex: abort travels as an SDO request (service 2)
    reply = request(_upload(0x1234, 0))
    assert struct.unpack_from("<H", reply, 6)[0] >> 12 == 2 and reply[8] == 0x80
    assert struct.unpack_from("<I", reply, 12)[0] == 0x06020000
    assert struct.unpack_from("<I", request(_upload(cia402.RATED_TORQUE, 5)), 12)[0] == 0x06090011
    # expedited download, range abort, read-only abort
    reply = request(struct.pack("<HBHBI", 0x2000, 0x2F, cia402.MODES_OF_OPERATION, 0, 10))
    assert reply[8] == 0x60 and emulator.object_dictionary(0).read(cia402.MODES_OF_OPERATION, 0) == 10
    reply = request(struct.pack("<HBHBI", 0x2000, 0x2F, cia402.MODES_OF_OPERATION, 0, 8))
    assert struct.unpack_from("<I", reply, 12)[0] == 0x06090030
    reply = request(struct.pack("<HBHBI", 0x2000, 0x2B, cia402.STATUSWORD, 0, 1))
    assert struct.unpack_from("<I", reply, 12)[0] == 0x06010002
    # complete access: this CST drive does not advertise it (SII CoE details), so it refuses it
    # (the DC profile serves it: test_complete_access_segmented_both_ways_gaps_and_a_server_without_it)
    reply = request(struct.pack("<HBHBI", 0x2000, 0x50, 0x1C12, 0, 0))
    assert reply[8] == 0x80 and struct.unpack_from("<I", reply, 12)[0] == 0x06010000
    # segmented upload: 200 bytes = 112 in the initiate response + 88 in one segment
    reply = request(_upload(LONG_STRING_INDEX, 0))
    assert reply[8] == 0x41 and struct.unpack_from("<I", reply, 12)[0] == 200
    data = reply[16:]
    assert len(data) == 112
    reply = request(struct.pack("<HBHBI", 0x2000, 0x60, 0, 0, 0))
    assert reply[8] & 0xE1 == 0x01  # last segment, toggle 0
    data += reply[9:]
    assert data.decode() == LONG_STRING
    # a segment with the wrong toggle → abort 0x05030000
    request(_upload(LONG_STRING_INDEX, 0))
    assert (
        struct.unpack_from("<I", request(struct.pack("<HBHBI", 0x2000, 0x70, 0, 0, 0)), 12)[0] == 0x05030000
    )
    # segmented download: 300 bytes as SOEM sends them (112 + 119 + 69)
    text = ("hil-" * 75).encode()
    reply = request(struct.pack("<HBHBI", 0x2000, 0x21, WRITABLE_STRING_INDEX, 0, 300) + text[:112])
    assert reply[8] == 0x60
    reply = request(struct.pack("<HB", 0x2000, 0x00) + text[112:231])
    assert reply[8] == 0x20
    reply = request(struct.pack("<HB", 0x2000, 0x11) + text[231:])
    assert reply[8] == 0x30
    assert emulator.object_dictionary(0).read(WRITABLE_STRING_INDEX, 0) == text.decode()


def test_coe_server_repeated_counter_unknown_protocol_and_short_last_segment():
    od = ObjectDictionary()
    od.add_constant(0x2000, 0, "s", "str", "x" * 120)
    server = CoeServer(od, out_size=128)
    up = struct.pack("<HHBB", 10, 0, 0, 0x13) + _upload(0x2000, 0)
    first = server.handle(up)
    assert first is not None and server.handle(up) is None  # same counter: a repeat, not executed
    seg = server.handle(struct.pack("<HHBB", 10, 0, 0, 0x23) + struct.pack("<HBHBI", 0x2000, 0x60, 0, 0, 0))
    # 120 - 112 = 8 bytes: one last segment, no unused bytes
    assert seg[8] == 0x01 and seg[9:17] == b"x" * 8
    error = server.handle(struct.pack("<HHBB", 4, 0, 0, 0x34) + b"\x00\x00\x00\x00")  # FoE: not served
    assert error[5] & 0x0F == 0x00 and struct.unpack_from("<H", error, 8)[0] == 0x0002


def test_complete_access_segmented_both_ways_gaps_and_a_server_without_it():
    od = ObjectDictionary()
    values = {k: 0x1000 + k for k in range(1, 21)}  # 20 u32: 82 bytes, more than one 48-byte mailbox
    od.add(0x2100, 0, "n", "u8", lambda: 20)
    for k in values:
        od.add(0x2100, k, f"v{k}", "u32", lambda k=k: values[k], lambda v, k=k: values.__setitem__(k, v))
    od.add_constant(0x2200, 0, "n", "u8", 3)
    od.add_constant(0x2200, 3, "gap", "u8", 3)
    server, counter = CoeServer(od, out_size=48), iter(range(1, 1000))

    def request(body: bytes) -> bytes:
        reply = server.handle(
            struct.pack("<HHBB", len(body), 0, 0, 0x03 | (next(counter) % 7 + 1) << 4) + body
        )
        assert isinstance(reply, bytes)
        return reply

    whole = bytes([20, 0]) + b"".join(struct.pack("<I", v) for v in values.values())
    first = request(struct.pack("<HBHBI", 0x2000, 0x50, 0x2100, 0, 0))
    assert first[8] == 0x51 and struct.unpack_from("<I", first, 12)[0] == len(whole)
    got, toggle = bytearray(first[16 : 6 + struct.unpack_from("<H", first)[0]]), 0
    while len(got) < len(whole):
        seg = request(struct.pack("<HB", 0x2000, 0x60 | toggle) + bytes(7))
        length = struct.unpack_from("<H", seg)[0] - 3
        got += seg[9 : 9 + length - ((seg[8] >> 1 & 7) if length == 7 else 0)]
        toggle ^= 0x10
    assert bytes(got) == whole
    # download from subindex 1, segmented: 20 new values
    new = b"".join(struct.pack("<I", 0x5000 + k) for k in range(1, 21))
    room = 48 - 16
    reply = request(struct.pack("<HBHBI", 0x2000, 0x31, 0x2100, 1, len(new)) + new[:room])
    assert reply[8] == 0x60
    rest, toggle = new[room:], 0
    while rest:
        chunk, rest = rest[: room + 7], rest[room + 7 :]
        reply = request(struct.pack("<HB", 0x2000, toggle | (0 if rest else 1)) + chunk)
        toggle ^= 0x10
    assert reply[8] & 0xE0 == 0x20 and values[1] == 0x5001 and values[20] == 0x5014
    gap = request(struct.pack("<HBHBI", 0x2000, 0x50, 0x2200, 0, 0))
    assert struct.unpack_from("<I", gap, 12)[0] == 0x06010004
    server.complete_access = False
    refused = request(struct.pack("<HBHBI", 0x2000, 0x50, 0x2100, 0, 0))
    assert refused[8] == 0x80 and struct.unpack_from("<I", refused, 12)[0] == 0x06010000


# -- SII / ESI ---------------------------------------------------------------------------------------
def test_sii_carries_what_soem_reads():
    desc = drive_description(IDENTITY)
    sii = parse_sii(build_sii(desc, serial=3))
    assert sii["checksum_ok"] and sii["vendor_id"] == IDENTITY["vendor_id"]
    assert sii["product_code"] == IDENTITY["product_code"] and sii["revision"] == 1 and sii["serial"] == 3
    assert sii["mbx_out"] == (0x1000, 128) and sii["mbx_in"] == (0x1080, 128) and sii["mbx_proto"] == 0x0004
    assert sii["name"] == "hil CST drive"
    assert (
        sii["general"]["coe_details"] == 0x03 and not sii["general"]["flags"] & 0x02
    )  # SDO + SDO info, no CA, LRW
    assert [(s["start"], s["length"], s["control"], s["enable"]) for s in sii["sm"]] == [
        (0x1000, 128, 0x26, 1),
        (0x1080, 128, 0x22, 1),
        (0x1100, 7, 0x64, 1),
        (0x1180, 15, 0x20, 1),
    ]
    assert sii["fmmu"] == [1, 2, 3]
    rx_entries = [e["index"] << 16 | e["subindex"] << 8 | e["bitlen"] for e in sii["rxpdo"][0]["entries"]]
    tx_entries = [e["index"] << 16 | e["subindex"] << 8 | e["bitlen"] for e in sii["txpdo"][0]["entries"]]
    assert rx_entries == pdo.mapping_entries(pdo.RXPDO_ENTRIES)
    assert tx_entries == pdo.mapping_entries(pdo.TXPDO_ENTRIES)
    assert sii["rxpdo"][0]["sm"] == 2 and sii["txpdo"][0]["sm"] == 3
    # CRC-8 x^8+x^2+x+1, init 0xFF, no reflection, no final xor (IEC 61158-6-12 5.4, as IgH's
    # sii_crc.c): appending the checksum leaves a zero remainder.
    image = build_sii(desc)
    assert crc8(image[:14] + image[14:15]) == 0 and crc8(b"") == 0xFF


def test_esi_and_sii_share_one_description(tmp_path):
    desc = drive_description(IDENTITY, watchdog_s=0.05)
    path = write_esi(tmp_path / "hil_cst_drive.xml", desc)
    back = description_from_esi(path.read_text())
    assert back == desc
    assert build_sii(back) == build_sii(desc)
    text = path.read_text()
    assert "#x00000A1E" in text and "<Reg0420>500</Reg0420>" in text and 'ControlByte="#x64"' in text


def test_mailbox_repeat_request_reposts_the_lost_reply(chain):
    m = MiniMaster(chain)
    m.enumerate()
    m.configure_mailbox(0x1001)
    m.request_state(0x1001, PREOP | 0x10)
    reply = m.mailbox(0x1001, _upload(cia402.RATED_TORQUE, 0), 1)  # read once: SM1 empty again
    assert not m.fprd(0x1001, 0x080D, 1)[0][0] & 0x08
    # the master lost that read: toggle repeat request (0x080E bit 1), wait for the ack (0x080F bit 1)
    status = m.fprd(0x1001, 0x080D, 2)[0]
    assert m.fpwr(0x1001, 0x080D, bytes([status[0], status[1] ^ 0x02])) == 1
    assert m.fprd(0x1001, 0x080F, 1)[0][0] & 0x02
    assert m.fprd(0x1001, 0x080D, 1)[0][0] & 0x08
    assert m.fprd(0x1001, 0x1080, 128)[0][: len(reply)] == reply


def test_sdo_information_lists_and_describes_objects(chain):
    m = MiniMaster(chain)
    m.enumerate()
    m.configure_mailbox(0x1001)
    m.request_state(0x1001, PREOP | 0x10)
    reply = m.mailbox(0x1001, struct.pack("<HBBHH", 0x8000, 0x01, 0, 0, 1), 1)  # OD list, all objects
    length = struct.unpack_from("<H", reply)[0]
    assert struct.unpack_from("<H", reply, 6)[0] >> 12 == 8 and reply[8] & 0x7F == 0x02
    indexes = struct.unpack_from(f"<{(length - 8) // 2}H", reply, 14)
    assert {0x1000, 0x1018, 0x1C12, 0x1C32, 0x6040, 0x6071} <= set(indexes)
    reply = m.mailbox(0x1001, struct.pack("<HBBHH", 0x8000, 0x03, 0, 0, 0x1018), 2)  # object description
    index, _datatype, max_sub, code = struct.unpack_from("<HHBB", reply, 12)
    assert (index, max_sub, code) == (0x1018, 4, 8) and reply[
        18 : 6 + struct.unpack_from("<H", reply)[0]
    ] == b"identity"
    reply = m.mailbox(
        0x1001, struct.pack("<HBBHHBB", 0x8000, 0x05, 0, 0, 0x6071, 0, 7), 3
    )  # entry description
    index, sub, _info, datatype, bits, access = struct.unpack_from("<HBBHHH", reply, 12)
    assert (index, sub, datatype, bits) == (0x6071, 0, 0x0003, 16) and access & 0x40  # INT, RxPDO mappable
    reply = m.mailbox(0x1001, struct.pack("<HBBHHBB", 0x8000, 0x05, 0, 0, 0x1234, 0, 7), 4)
    assert reply[8] & 0x7F == 0x07 and struct.unpack_from("<I", reply, 12)[0] == 0x06020000


def test_realtime_chain_latches_outputs_and_zeroes_them_when_leaving_op(emulator):
    chain = EscChain(emulator, clock="realtime")
    m = MiniMaster(chain)
    m.bring_to_op()
    rx = pdo.rx_image(N)
    rx["mode"] = cia402.MODE_CST
    rx["controlword"] = 0x06
    rx["target_torque"] = np.arange(N) + 1
    cycle = emulator.cycle
    m.lrw(0, rx.tobytes() + bytes(15 * N))
    assert emulator.cycle == cycle  # the server's clock steps the plant, not the frame
    assert list(emulator.rx["target_torque"]) == list(range(1, N + 1))
    chain.step_plant()
    tx = np.frombuffer(m.lrw(0, rx.tobytes() + bytes(15 * N))[0][7 * N :], dtype=pdo.TXPDO)
    assert cia402.state_from_statusword(int(tx["statusword"][0])) == cia402.State.READY_TO_SWITCH_ON
    m.request_state(0x1003, SAFEOP)
    chain.poll()
    assert emulator.rx["target_torque"][2] == 0 and emulator.rx["target_torque"][3] == 4


def test_veth_names_are_validated():
    from drive_emulator.ethercat.veth import _check_name

    for bad in ("", "x" * 16, "a/b", "a b"):
        with pytest.raises(ValueError):
            _check_name(bad)
    _check_name("hilm0")


def test_shipped_esi_file_is_what_the_generator_writes():
    """configs/arm6/hil_cst_drive.esi.xml cannot drift from the SII the emulated ESCs serve."""
    from pathlib import Path

    from drive_emulator.ethercat.esi import esi_for_config

    configs = Path(__file__).resolve().parent.parent / "configs" / "arm6"
    assert (configs / "hil_cst_drive.esi.xml").read_text() == esi_for_config(configs / "drives.toml")


# -- drive profiles from ESI files --------------------------------------------------------------------
def test_each_shipped_profile_parses_back_to_the_same_description():
    from pathlib import Path

    from drive_emulator.ethercat.device import dc_drive_description
    from drive_emulator.ethercat.esi import esi_xml, load_esi

    shipped = Path(__file__).resolve().parents[1] / "configs" / "profiles" / "hil_dc_drive.esi.xml"
    desc = dc_drive_description()
    assert shipped.read_text() == esi_xml(desc)  # the shipped file is the generator's output
    back = load_esi(shipped)
    assert back == desc and back.dc.required and not back.pdo_fixed
    assert back.coe_details & 0x20 and parse_sii(build_sii(back))["general"]["coe_details"] & 0x20  # CA
    assert build_sii(back) == build_sii(desc)
    cst = drive_description(IDENTITY)
    assert description_from_esi(esi_xml(cst)) == cst and not cst.dc.required


@pytest.mark.parametrize(
    "hostile, reason",
    [
        (
            '<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;">'
            '<!ENTITY c "&b;&b;&b;&b;&b;&b;">]><EtherCATInfo>&c;</EtherCATInfo>',
            "DTDs and entities",
        ),
        ('<!DOCTYPE x SYSTEM "http://example.invalid/x.dtd"><EtherCATInfo/>', "DTDs and entities"),
        ("<EtherCATInfo>" + "<a>" * 100 + "</a>" * 100 + "</EtherCATInfo>", "nested deeper"),
        ("<EtherCATInfo>" + "<a>" * 1_500_000 + "</a>" * 1_500_000 + "</EtherCATInfo>", "more than"),
        ("<EtherCATInfo><Descriptions>", "not well-formed"),
    ],
    ids=["entity-expansion", "external-dtd", "deep-nesting", "10-MB-nesting", "truncated"],
)
def test_a_hostile_esi_is_refused_with_an_error_not_a_hang(hostile, reason):
    from drive_emulator.ethercat.esi import description_from_esi
    from hilbase.errors import ConfigError

    with pytest.raises(ConfigError, match=reason):
        description_from_esi(hostile, "hostile.xml")


@pytest.mark.parametrize(
    "renames, named",
    [
        ((("<Type ", "<Typo "), ("HIL-CST</Type>", "HIL-CST</Typo>")), "<Device> has no <Type>"),
        ((("<RxPdo ", "<RxPdx "), ("</RxPdo>", "</RxPdx>")), "<Device> has no <RxPdo>"),
        ((('ProductCode="', 'ProductKode="'),), "<Type> has no attribute ProductCode"),
        ((("<BitLen>", "<BitLan>"), ("</BitLen>", "</BitLan>")), "<Entry> has no <BitLen>"),
    ],
    ids=["no-type", "no-rxpdo", "no-product-code", "no-bitlen"],
)
def test_an_esi_missing_an_element_is_refused_naming_it(renames, named):
    from drive_emulator.ethercat.esi import esi_xml
    from hilbase.errors import ConfigError

    xml = esi_xml(drive_description(IDENTITY))
    for old, new in renames:
        assert old in xml
        xml = xml.replace(old, new)
    with pytest.raises(ConfigError, match=f"^broken.xml: incomplete device description: {named}$"):
        description_from_esi(xml, "broken.xml")


def test_mapping_objects_refuse_what_a_real_drive_refuses(emulator):
    from drive_emulator.ethercat.device import dc_drive_description
    from drive_emulator.ethercat.mapping import PdoConfig
    from transport.errors import SdoAbort

    od = emulator.object_dictionary(0)
    state = {"al": PREOP}
    config = PdoConfig(dc_drive_description(), od, lambda: state["al"])

    def code(index, sub, value):
        with pytest.raises(SdoAbort) as info:
            od.write(index, sub, value)
        return info.value.code

    assert config.outputs_size == 15 and config.inputs_size == 19
    assert code(0x1600, 1, 0x60710010) == 0x06010003  # count must be 0 first
    od.write(0x1600, 0, 0)
    assert code(0x1600, 1, 0x60770010) == 0x06040041  # torque actual is not an RxPDO object
    assert code(0x1600, 1, 0x60710020) == 0x06070010  # 0x6071 is 16 bits, not 32
    od.write(0x1600, 1, 0x60400010)
    od.write(0x1600, 2, 0x60710010)
    assert code(0x1600, 0, 3) == 0x06040042  # more entries than written
    od.write(0x1600, 0, 2)
    assert config.outputs_size == 4 and config.rx_entries == [(0x6040, 0, 16), (0x6071, 0, 16)]
    state["al"] = SAFEOP
    assert code(0x1600, 0, 0) == 0x08000022
    fixed = PdoConfig(drive_description(IDENTITY), ObjectDictionary(), lambda: PREOP)
    with pytest.raises(SdoAbort) as info:
        fixed.od.write(0x1600, 0, 0)
    assert info.value.code == 0x06010002


def test_bus_send_offset_is_validated_naming_key_value_and_bound():
    from hilbase.errors import ConfigError
    from transport.bus import bus_from_table

    table = {"sync0_cycle_ns": 1_000_000, "slave": [{"position": 0, "joint": "j", "assign_activate": 0x300}]}
    assert bus_from_table(table, "b.toml").lead_ns == 500_000  # default: half the cycle
    assert bus_from_table({**table, "send_offset_ns": 200_000}, "b.toml").lead_ns == 200_000
    with pytest.raises(
        ConfigError, match=r"b.toml: bus.send_offset_ns = 1000000: must be in \[0, sync0_cycle_ns = 1000000\)"
    ):
        bus_from_table({**table, "send_offset_ns": 1_000_000}, "b.toml")


def test_al_status_texts_of_a_dc_bus():
    from transport.ethercat_link import al_status_text, format_sync_errors

    assert al_status_text(0x001A) == "Synchronization error" and al_status_text(0x002C) == "Fatal sync error"
    items = [
        {"joint": "joint1", "position": 0, "SM event missed": 0, "cycle time too small": 0, "sync error": 0},
        {"joint": "joint2", "position": 1, "SM event missed": 3, "cycle time too small": 0, "sync error": 1},
    ]
    assert format_sync_errors(items) == "joint2 (slave 1) SM event missed 3, sync error 1"
    assert format_sync_errors(items[:1], every=True) == "all 0"


def _frame_sequence(m: MiniMaster) -> list[bytes]:
    """A master's life on the chain, every reply recorded: bring-up, enabling over LRW, LRD/LWR at
    offsets that cut FMMUs in two, an FMMU moved in OP, a drive to SAFE-OP and back."""
    replies: list[bytes] = []
    handle = m.chain.handle_frame

    def recording(frame):
        reply = handle(frame)
        replies.append(reply)
        return reply

    m.chain.handle_frame = recording
    m.bring_to_op()
    rx = pdo.rx_image(N)
    rx["mode"] = cia402.MODE_CST
    for k, controlword in enumerate([0x06] * 3 + [0x07] * 3 + [0x0F] * 20):
        rx["controlword"] = controlword
        rx["target_torque"] = (np.arange(N) + 1) * k
        m.lrw(0, rx.tobytes() + bytes(15 * N))
    adp, ado = fr.logical_address(3)
    m.one(Cmd.LRD, adp, ado, bytes(7 * N + 20))  # from inside drive 0's outputs into the inputs
    m.one(Cmd.LWR, adp, ado, rx.tobytes()[3:])
    m.one(Cmd.LRW, adp, ado, bytes(100))
    moved = struct.pack("<IHBBHBBBxxx", 0x4000, 7, 0, 7, 0x1100, 0, 2, 1)
    m.fpwr(0x1002, 0x0600, moved)  # drive 1's outputs now at logical 0x4000
    m.lrw(0, rx.tobytes() + bytes(15 * N))
    m.lrw(0x4000, rx.tobytes()[7:14])
    m.request_state(0x1003, SAFEOP)
    m.lrw(0, rx.tobytes() + bytes(15 * N))
    m.request_state(0x1003, OP)
    for _ in range(5):
        m.lrw(0, rx.tobytes() + bytes(15 * N))
    return replies


def test_planned_logical_datagrams_answer_bit_identically_to_walking_the_fmmus():
    runs = []
    for planned in (True, False):
        em = make_emulator()
        try:
            chain = EscChain(em, watchdog_timeout_s=1.0, now=FakeTime())
            chain.planned = planned
            runs.append(_frame_sequence(MiniMaster(chain)))
            if planned:
                assert chain._plans  # the plans were used (and rebuilt after each change)
        finally:
            em.close()
    assert len(runs[0]) == len(runs[1]) > 100
    assert [i for i, (a, b) in enumerate(zip(*runs)) if a != b] == []


def _soem_cycles(chain, clock, m: MiniMaster, replies: list, cycles: range) -> None:
    """SOEM's process-data frame, once per 1 ms: the LRW of every drive's outputs and inputs and the
    FRMW of the reference clock's system time (0x0910, read by the first ESC, written by the rest),
    then what the server does after the reply (finish_frame; in real time the SYNC0 events and the
    plant's tick)."""
    rx = pdo.rx_image(N)
    rx["mode"] = cia402.MODE_CST
    adp, ado = fr.logical_address(0)
    for k in cycles:
        rx["controlword"] = 0x06 if k < 3 else 0x07 if k < 6 else 0x0F
        rx["target_torque"] = (np.arange(N) + 1) * 10 * (k % 7)
        m.idx = (m.idx + 2) & 0xFF
        master_time = struct.pack("<Q", 10**9 + 10**6 * k)  # what SOEM last knew of the DC time
        frame = fr.build_frame(
            [
                (Cmd.LRW, m.idx, adp, ado, rx.tobytes() + bytes(15 * N)),
                (Cmd.FRMW, (m.idx + 1) & 0xFF, 0x1001, 0x0910, master_time),
            ]
        )
        replies.append(chain.handle_frame(frame))
        if clock == "realtime":
            _realtime_period_after_a_frame(chain)
        else:
            chain.finish_frame()
            chain.now.t += 0.001


def _realtime_period_after_a_frame(chain) -> None:
    """What the real-time server does after a frame's reply: its writes (finish_frame), then half a
    period on, the SYNC0 events due and the plant's tick, then the rest of the period."""
    chain.finish_frame()
    chain.now.t += 0.0005
    if chain.next_sync0_s() <= chain.now.t:
        chain.sync0_events()
    chain.step_plant()
    chain.poll()
    chain.now.t += 0.0005


def _esc_state(chain) -> list:
    """What a frame can change: every ESC's memory and clock, the plant, the counters."""
    counters = {
        k: v for k, v in chain.stats.items() if k not in ("frame_plans", "planned_frames", "compiled_replies")
    }
    return [
        [bytes(esc.mem) for esc in chain.escs],
        [(esc._clock_correction_ns, esc._wd_last, esc.outputs_fresh) for esc in chain.escs],
        chain.emulator.cycle,
        chain.emulator.plant.q.tobytes(),
        counters,
    ]


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_planned_frames_answer_and_act_bit_identically_to_walking_them(clock):
    """A process-data frame planned whole (reads and working counters in the reply, the writes and
    the DC time after it, chain.py) against every datagram walked: the same replies and the same
    state after 120 cycles with SYNC0 (real time), faults (a slave out of OP, lost frames), a drive
    taken to SAFE-OP and back and two station addresses swapped (the FRMW's reader moves)."""
    from drive_emulator.faults import FaultLog, FaultSchedule, parse_faults

    runs = []
    for planned in (True, False):
        em = make_emulator()
        try:
            specs = ["op_loss:joint=4,at=30c,for=5c", "frame_loss:rate=0.3,at=78c,for=12c,seed=3"]
            schedule = FaultSchedule(parse_faults(specs, N, 0.001), em, FaultLog(None), transport="ethercat")
            chain = EscChain(em, clock=clock, watchdog_timeout_s=1.0, now=FakeTime(), faults=schedule)
            chain.planned = planned
            m = _dc_op_master(chain, 1_000_000) if clock == "realtime" else MiniMaster(chain)
            if clock == "lockstep":
                m.bring_to_op()
            replies: list = []
            _soem_cycles(chain, clock, m, replies, range(70))
            m.request_state(0x1003, SAFEOP)
            _soem_cycles(chain, clock, m, replies, range(70, 75))
            m.request_state(0x1003, OP)
            m.request_state(0x1004, OP | 0x10)  # back from the injected SAFE-OP + ERROR, acknowledged
            _soem_cycles(chain, clock, m, replies, range(75, 95))
            for station in range(0x1001, 0x1001 + N):  # SYNC0 supervision may have tripped on the losses
                m.request_state(station, OP | 0x10)
            m.fpwr(0x1001, 0x0010, struct.pack("<H", 0x1099))  # the reference gives up its address
            m.fpwr(0x1006, 0x0010, struct.pack("<H", 0x1001))  # and the last ESC takes it
            _soem_cycles(chain, clock, m, replies, range(95, 120))
            if planned:
                assert chain.stats["planned_frames"] >= 60 and chain.stats["frame_plans"] >= 3
            runs.append((replies, _esc_state(chain)))
        finally:
            em.close()
    (planned_replies, planned_state), (walked_replies, walked_state) = runs
    assert len(planned_replies) == 120 and sum(r is None for r in planned_replies) >= 2
    assert [k for k, (a, b) in enumerate(zip(planned_replies, walked_replies)) if a != b] == []
    for part, (a, b) in enumerate(zip(planned_state, walked_state)):
        assert a == b, f"state part {part} differs"


def _kernel_answer(chain, sock, rx, tx, clock, until_ns, polled_at_s=None):
    """The server's use of reply_kernel (server._poll_answering): → the kernel's 5-tuple. The frame
    is sent before the kernel polls, so its arrival is `polled_at_s` (default: the chain's now)."""
    from drive_emulator.ethercat.reply_kernel import poll_and_answer
    from drive_emulator.ethercat.server import NO_REQUEST

    last = chain.last_request
    last_array = NO_REQUEST if last is None else np.frombuffer(last, dtype=np.uint8)
    table = chain.reply_table()
    polled_at_s = chain.now() if polled_at_s is None else polled_at_s
    return poll_and_answer(
        sock.fileno(), until_ns, rx, tx, clock, last_array, len(last or b""), polled_at_s, *table.args
    )


@pytest.mark.parametrize("dc", [False, True], ids=["lrw", "lrw+frmw"])
def test_the_compiled_reply_answers_and_acts_as_the_planned_frame_in_python(dc):
    """reply_kernel answers the cyclic frame byte for byte as EscChain.handle_frame does, and the
    chain is in the same state after 60 real-time cycles: the LRW alone, and with SOEM's FRMW of the
    reference clock's DC time (drives on SYNC0; the time the kernel computes is the ESC model's, to
    the nanosecond). A frame of another shape and a repeat of the last one come back read but
    unanswered, so does a DC frame whose arrival the server does not know, and with no frame it
    returns at its deadline having polled."""
    import socket
    import time

    adp, ado = fr.logical_address(0)

    def cyclic_frame(k, idx, rx_image):
        datagrams = [(Cmd.LRW, idx, adp, ado, rx_image.tobytes() + bytes(15 * N))]
        if dc:  # what SOEM last knew of the DC time
            datagrams.append(
                (Cmd.FRMW, (idx + 1) & 0xFF, 0x1001, 0x0910, struct.pack("<Q", 10**9 + 10**6 * k))
            )
        return fr.build_frame(datagrams)

    runs = []
    for compiled in (False, True):
        em = make_emulator()
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        a.setblocking(False)
        rx, tx = np.zeros(9216, np.uint8), np.zeros(9216, np.uint8)
        clock = np.zeros(2, np.int64)
        try:
            chain = EscChain(em, clock="realtime", watchdog_timeout_s=1.0, now=FakeTime())
            if dc:
                _dc_op_master(chain, 1_000_000)
            else:
                MiniMaster(chain).bring_to_op()
            rx_image = pdo.rx_image(N)
            rx_image["mode"] = cia402.MODE_CST
            replies, answered_here = [], 0
            for k in range(60):
                rx_image["controlword"] = 0x06 if k < 3 else 0x07 if k < 6 else 0x0F
                rx_image["target_torque"] = (np.arange(N) + 1) * 10 * (k % 7)
                frame = cyclic_frame(k, (2 * k) & 0xFF, rx_image)
                chain.finish_frame()
                if compiled and chain.reply_table() is not None:
                    b.send(frame)
                    n, answered, _polls, read_ns, ready_ns = _kernel_answer(
                        chain, a, rx, tx, clock, time.monotonic_ns() + 10**9
                    )
                    assert n == len(frame) and bytes(rx[:n]) == frame and answered
                    assert read_ns <= ready_ns
                    reply = b.recv(9216)
                    chain.took_reply(frame, reply, chain.now())
                    answered_here += 1
                else:
                    reply = chain.handle_frame(frame)
                replies.append(reply)
                _realtime_period_after_a_frame(chain)
            if compiled:
                assert answered_here == chain.stats["compiled_replies"] == 59  # all but the first (its plan)
                b.send(frame)  # a repeat: the chain's last reply, not the kernel's
                n, answered, *_ = _kernel_answer(chain, a, rx, tx, clock, time.monotonic_ns() + 10**9)
                assert n == len(frame) and not answered
                other = fr.build_frame([(Cmd.LRD, 1, adp, ado, bytes(8))])
                b.send(other)
                n, answered, *_ = _kernel_answer(chain, a, rx, tx, clock, time.monotonic_ns() + 10**9)
                assert (n, answered, bytes(rx[:n])) == (len(other), False, other)
                fresh = cyclic_frame(60, 120, rx_image)
                b.send(fresh)  # already waiting, and no arrival known: a DC frame is Python's
                n, answered, *_ = _kernel_answer(chain, a, rx, tx, clock, time.monotonic_ns() + 10**9, -1.0)
                assert (n, answered) == (len(fresh), not dc)
                if not dc:
                    b.recv(9216)  # (answered: taken no further, the state below is the 60 cycles')
                t0 = time.monotonic_ns()
                n, answered, polls, read_ns, _ = _kernel_answer(chain, a, rx, tx, clock, t0 + 2_000_000)
                assert (n, answered) == (0, False) and polls > 10 and read_ns >= t0 + 2_000_000
            runs.append((replies, _esc_state(chain)))
        finally:
            a.close()
            b.close()
            em.close()
    (python_replies, python_state), (kernel_replies, kernel_state) = runs
    assert None not in python_replies
    assert [k for k, (x, y) in enumerate(zip(python_replies, kernel_replies)) if x != y] == []
    for part, (x, y) in enumerate(zip(python_state, kernel_state)):
        assert x == y, f"state part {part} differs"


def test_ethercat_lockstep_pairs_the_observer_one_cycle_later():
    """The ESC answers with the inputs of the period before the frame's outputs act (chain.py): one
    cycle more than ZeroMQ lockstep, as many as a pipelined real-time cycle."""
    from hil.config import load_scenario

    configs = Path(__file__).resolve().parents[1] / "configs"
    over_ethercat = load_scenario(configs / "ethercat_mixed.toml").cycle
    assert over_ethercat.observer_delay_cycles("lockstep") == 3
    assert over_ethercat.observer_delay_cycles("realtime") == 3
    default = load_scenario().cycle
    assert default.observer_delay_cycles("lockstep") == 2
    assert default.observer_delay_cycles("lockstep", transport="ethercat") == 3


def _upload_u(m: MiniMaster, station: int, index: int, sub: int, counter: int) -> int:
    reply = m.mailbox(station, _upload(index, sub), counter)
    assert reply[8] >> 5 == 2, f"SDO upload 0x{index:04X}:{sub:02X} aborted: {reply.hex()}"
    return struct.unpack_from("<I", reply, 12)[0]


def _dc_op_master(chain, cycle_ns):
    """Bring-up with SYNC0 programmed as pysoem's dc_sync does (0x0990 start, 0x09A0 cycle, 0x0981 = 3)."""
    m = MiniMaster(chain)
    m.enumerate()
    reference = struct.unpack("<Q", m.fprd(0x1001, 0x0910, 8)[0])[0]
    for i in range(N):
        station = 0x1001 + i
        m.configure_mailbox(station)
        assert m.request_state(station, PREOP | 0x10)[0] == PREOP
        m.configure_process_data(station, i)
        local = struct.unpack("<Q", m.fprd(station, 0x0910, 8)[0])[0]
        m.fpwr(station, 0x0920, struct.pack("<Q", (reference - local) % (1 << 64)))  # one system time
        now = struct.unpack("<Q", m.fprd(station, 0x0910, 8)[0])[0]
        m.fpwr(station, 0x09A0, struct.pack("<I", cycle_ns))
        m.fpwr(station, 0x0990, struct.pack("<Q", (now // cycle_ns + 2) * cycle_ns))
        m.fpwr(station, 0x0981, b"\x03")
        assert m.request_state(station, SAFEOP)[0] == SAFEOP
        assert m.request_state(station, OP)[0] == OP
    return m


def test_realtime_dc_drives_take_outputs_and_latch_inputs_at_sync0_and_supervise_them(emulator):
    """A drive with SYNC0 active acts at its SYNC0 events, not when a frame passes; a frame less than
    the calc-and-copy time before SYNC0 counts in 0x1C32:0C; outputs missing two SYNC0 events in a
    row (+3 each, limit 4) put it in SAFE-OP + ERROR with 0x001A, 0x1C32:0B and :20 say so."""
    clock = FakeTime()
    cycle_ns = 1_000_000
    chain = EscChain(emulator, clock="realtime", watchdog_timeout_s=1.0, now=clock)
    m = _dc_op_master(chain, cycle_ns)
    rx = pdo.rx_image(N)
    rx["mode"] = cia402.MODE_CST
    rx["controlword"] = 0x06
    rx["target_torque"] = np.arange(N) + 1

    def to_sync0(before_s=0.0):  # the drives' clocks agree within a microsecond: the last of them
        clock.t = max(e.next_sync0_s() for e in chain.drive_escs) - before_s

    to_sync0(0.0005)
    m.lrw(0, rx.tobytes() + bytes(15 * N))
    assert list(emulator.rx["target_torque"]) == [0] * N  # held until SYNC0
    to_sync0()
    chain.sync0_events()
    assert list(emulator.rx["target_torque"]) == list(range(1, N + 1))
    for _ in range(5):  # well fed: a frame mid-cycle, then SYNC0
        to_sync0(0.0005)
        m.lrw(0, rx.tobytes() + bytes(15 * N))
        to_sync0()
        chain.sync0_events()
    assert chain.sync_counters()["sm_event_missed"] == [0] * N
    to_sync0(5e-6)  # 5 µs before SYNC0: less than the 20 µs calc-and-copy time
    m.lrw(0, rx.tobytes() + bytes(15 * N))
    to_sync0()
    chain.sync0_events()
    assert chain.sync_counters()["cycle_time_too_small"] == [1] * N
    assert m.fprd(0x1001, 0x0130, 1)[0] == bytes([OP])
    to_sync0()
    chain.sync0_events()  # one miss: 3 < 4, still OP
    assert m.fprd(0x1001, 0x0130, 1)[0] == bytes([OP])
    clock.t += 1e-4
    to_sync0()
    chain.sync0_events()  # a second one in a row: 6 >= 4
    for i in range(N):
        status, _, code = struct.unpack("<HHH", m.fprd(0x1001 + i, 0x0130, 6)[0])
        assert (status, code) == (SAFEOP | 0x10, 0x001A)
    assert _upload_u(m, 0x1001, 0x1C32, 0x0B, 1) & 0xFFFF == 2
    assert _upload_u(m, 0x1001, 0x1C32, 0x0C, 2) & 0xFFFF == 1
    assert _upload_u(m, 0x1001, 0x1C32, 0x20, 3) & 0xFF == 1
    assert _upload_u(m, 0x1001, 0x10F1, 0x02, 4) & 0xFFFF == 4
    assert list(emulator.rx["controlword"]) == [0] * N  # SAFE-OP: safe outputs


def test_a_free_run_drive_in_real_time_still_acts_on_frame_arrival(emulator):
    chain = EscChain(emulator, clock="realtime")
    m = MiniMaster(chain)
    m.bring_to_op()
    assert chain.next_sync0_s() == float("inf")


def test_realtime_dc_drive_whose_sync0_is_switched_off_in_op_reports_a_fatal_sync_error(emulator):
    """No SYNC0 events any more while the drive runs on them: SAFE-OP + ERROR, 0x002C (the SSC's
    bDcRunning = FALSE in CheckIfEcatError; ETG.1000.6 Table 11 "Fatal Sync error")."""
    chain = EscChain(emulator, clock="realtime", watchdog_timeout_s=1.0, now=FakeTime())
    m = _dc_op_master(chain, 1_000_000)
    m.fpwr(0x1002, 0x0981, b"\x00")
    status, _, code = struct.unpack("<HHH", m.fprd(0x1002, 0x0130, 6)[0])
    assert (status, code) == (SAFEOP | 0x10, 0x002C)
    assert m.fprd(0x1001, 0x0130, 1)[0] == bytes([OP])  # the others still run on theirs


def test_frame_wait_polls_only_inside_the_window_around_the_expected_frame():
    """The real-time server's wait (server.FrameWait): select before and after the window, polls
    (select with no timeout) inside it, never returns before its timeout without a frame, and
    returns at once when one is waiting."""
    import socket
    import threading
    import time

    from drive_emulator.ethercat.server import FrameWait

    a, b = socket.socketpair()
    try:
        frames = FrameWait(a, spin_s=0.02)
        timeouts: list[float] = []
        select = frames.select
        frames.select = lambda timeout_s: timeouts.append(timeout_s) or select(timeout_s)
        t0 = time.monotonic()
        assert not frames.wait(0.01)  # no window yet: one sleep
        assert time.monotonic() - t0 >= 0.01 and timeouts == [0.01]

        timeouts.clear()
        frames.expect(time.monotonic() + 0.02)  # window [+10 ms, +30 ms]
        t0 = time.monotonic()
        assert not frames.wait(0.005)  # ends before the window: one sleep
        assert timeouts == [0.005]

        timeouts.clear()
        assert not frames.wait(0.04)  # sleeps to the window, polls through it, sleeps the rest
        elapsed = time.monotonic() - t0
        assert elapsed >= 0.045
        polls = [t for t in timeouts if t == 0.0]
        assert len(polls) > 10 and timeouts[0] > 0 and timeouts[-1] > 0, timeouts[:3] + timeouts[-3:]

        b.send(b"frame")
        frames.expect(time.monotonic())  # inside the window with a frame waiting: at once
        assert frames.wait(1.0)
        # Waiting before the polls began: when it arrived is not known (the server asks the kernel).
        assert frames.polled_at_s is None
        assert FrameWait(a, spin_s=0.0).wait(1.0) and frames.polled_at_s is None  # a plain select
        a.recv(100)

        # A frame a poll sees after an empty poll arrived between the two: its time is the poll's.
        frames.select = select
        frames.expect(time.monotonic() + 0.005)  # window [now - 5 ms, now + 15 ms]
        sent_s = []
        threading.Timer(0.003, lambda: sent_s.append(time.monotonic()) or b.send(b"frame")).start()
        assert frames.wait(1.0)
        # (the poll reads the clock, then looks: a send in between is seen a poll early, µs)
        assert frames.polled_at_s is not None and abs(frames.polled_at_s - sent_s[0]) < 0.001
    finally:
        a.close()
        b.close()


def test_answer_times_keep_the_last_frames_and_summarise_them_in_microseconds():
    from drive_emulator.ethercat.server import AnswerTimes

    times = AnswerTimes(size=100)
    assert times.summary() == {}
    for ns in range(1000, 101_000, 1000):  # 1 .. 100 µs
        times.record(ns)
    assert times.summary() == {"answer_p50_us": 50.5, "answer_p99_us": 99.01, "answer_max_us": 100.0}
    for _ in range(100):  # the ring keeps the last 100: the slow ones have left it
        times.record(2000)
    assert times.summary() == {"answer_p50_us": 2.0, "answer_p99_us": 2.0, "answer_max_us": 2.0}


def test_the_server_spins_by_default_only_in_real_time_at_a_real_time_priority_on_two_cpus():
    import os

    from drive_emulator.ethercat.server import REALTIME_SPIN_US, default_spin_us

    two_cpus = len(os.sched_getaffinity(0)) >= 2
    assert default_spin_us("realtime", 80) == (REALTIME_SPIN_US if two_cpus else 0.0)
    assert default_spin_us("realtime", None) == 0.0  # SCHED_OTHER: a spinner loses its wake-ups
    assert default_spin_us("lockstep", 80) == 0.0  # no cycle to expect


def test_the_shutdown_of_a_dc_bus_leaves_op_right_after_its_last_frame():
    """Before: after the shutdown's frames the bus stayed in OP until the link closed, the run's
    summary and logs in between: every DC drive ended every real-time run of configs/ethercat_dc.toml
    with SYNC0 events missed and a sync error (0x1C32:20), reported as a warning. Now SAFE-OP (where
    nothing is supervised and the counters are read) follows the last frame; a bus without SYNC0
    keeps OP until the link closes."""
    from hil.runner import SHUTDOWN_CYCLES, DriveSession

    class Link:
        is_open = True

        def __init__(self, dc_sync0) -> None:
            self.dc_sync0, self.calls = dc_sync0, []

        def exchange(self, rx):
            self.calls.append("exchange")
            return pdo.tx_image(6)

        def collect_sync_errors(self):
            self.calls.append("safe-op")
            return []

    frames = ["exchange"] * SHUTDOWN_CYCLES
    for dc_sync0, expected in (((0, 1_000_000), [*frames, "safe-op"]), (None, frames)):
        link = Link(dc_sync0)
        session = DriveSession.__new__(DriveSession)
        session.started, session.link, session.clock = True, link, "lockstep"
        session.rx, session.tx = pdo.rx_image(6), pdo.tx_image(6)
        session.shut_down()
        session.shut_down()  # once
        assert link.calls == expected
