"""Fuzzing the emulator's two front doors with hypothesis: the ZeroMQ server (messages and session
state) and the ESC frame handler (datagrams, registers incl. the SII EEPROM interface, mailbox and
CoE incl. segmented transfers). Invariant for every generated input: the server answers with a
documented reply or error (ZeroMQ: a map whose type is the request's or "error"; EtherCAT: a reply
of the request's length, or a drop counted as malformed), no internal error is logged, and the next
valid request is answered correctly. The "ci" profile (tests/conftest.py) runs a seeded subset;
`make fuzz` (HIL_HYPOTHESIS_PROFILE=fuzz) runs 100,000 examples per target and prints counts and rates."""

from __future__ import annotations

import json
import logging
import os
import struct
import time

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drive_emulator.ethercat import frame as fr
from drive_emulator.ethercat.chain import EscChain
from drive_emulator.ethercat.coe import CoeServer
from drive_emulator.ethercat.esc import OP, PREOP
from drive_emulator.ethercat.frame import Cmd
from drive_emulator.ethercat.testing import LONG_STRING, LONG_STRING_INDEX, make_emulator
from transport import cia402, messages, pdo

N = 6
COUNTS: dict[str, list] = {}


class ErrorRecords(logging.Handler):
    """Counts ERROR records (an exception caught inside a server is a bug the fuzzer found)."""

    def __init__(self):
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


@pytest.fixture(scope="module")
def errors():
    handler = ErrorRecords()
    logging.getLogger("hil").addHandler(handler)
    yield handler
    logging.getLogger("hil").removeHandler(handler)


@pytest.fixture(scope="module", autouse=True)
def report():
    yield
    for name, (examples, inputs, seconds) in COUNTS.items():
        print(
            f"\nfuzz {name}: {examples} examples, {inputs} inputs in {seconds:.1f} s "
            f"({inputs / max(seconds, 1e-9):.0f} inputs/s)"
        )


def count(name: str, inputs: int, started: list) -> None:
    """Examples and inputs per target; with HIL_FUZZ_PROGRESS=FILE also written there every 500
    examples (a long `make fuzz` can be watched, or stopped with its counts known)."""
    examples, total, _ = COUNTS.get(name, [0, 0, 0.0])
    if not started:
        started.append(time.monotonic())
    COUNTS[name] = [examples + 1, total + inputs, time.monotonic() - started[0]]
    progress = os.environ.get("HIL_FUZZ_PROGRESS")
    if progress and COUNTS[name][0] % 500 == 0:
        with open(progress, "w") as file:
            json.dump(COUNTS, file)


# -- ZeroMQ server -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def zmq_server():
    from drive_emulator.config import load_emulator_config
    from drive_emulator.emulator import DriveEmulator
    from drive_emulator.ethercat.testing import ARM6_CONFIG
    from drive_emulator.zmq_server import ZmqServer

    emulator = DriveEmulator(load_emulator_config(ARM6_CONFIG))
    server = ZmqServer(emulator, "inproc://fuzz-emulator")
    yield server
    server.close()
    emulator.close()


GOOD_RX = pdo.rx_image(N).tobytes()
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.sampled_from([0, 1, 5, 6, 255, 0x6060, 0x6072, 0x605A, 0x6076, 0x1008, 2**31, 2**62, 2**63]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.binary(max_size=120),
    st.just(GOOD_RX),
    st.just(GOOD_RX[:-1]),
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=6,
)
KEYS = ["type", "cycle", "rx", "seq", "drive", "index", "sub", "value", "mass_kg", "com_m"]
# set_payload with a valid mass rebuilds the PyBullet world (tens of ms): masses here are refused ones
masses = st.one_of(
    st.floats(max_value=-1e-9), st.just(float("nan")), st.just(float("inf")), st.text(max_size=3), st.none()
)


@st.composite
def client_messages(draw):
    kind = draw(st.sampled_from((*messages.CLIENT_TYPES, "pdo", "pdo", "junk")))
    message = {"type": kind} if kind != "junk" else {}
    for key in KEYS[1:]:
        if draw(st.booleans()):
            message[key] = draw(masses if key == "mass_kg" else values)
    if kind == "set_payload" and isinstance(message.get("mass_kg", 0.0), (int, float)):
        message["mass_kg"] = -1.0
    return message


raw_or_message = st.one_of(
    st.binary(max_size=200),
    client_messages().map(lambda m: msgpack.packb(m, use_bin_type=True)),
    client_messages().map(lambda m: msgpack.packb(m, use_bin_type=True)[:-1]),
    client_messages(),
)


def _answer(server, data) -> dict | None:
    reply = server.handle(data, time.monotonic())
    return None if reply is None else messages.unpack(reply)


_zmq_started: list = []


@given(st.lists(raw_or_message, min_size=1, max_size=4), st.booleans())
def test_fuzz_zmq_server_messages_and_sessions(zmq_server, errors, inputs, hello_first):
    server = zmq_server
    if hello_first:
        assert _answer(server, messages.pack({"type": "hello"}))["type"] == "hello"
    for item in inputs:
        data = item if isinstance(item, bytes) else msgpack.packb(item, use_bin_type=True)
        reply = _answer(server, data)
        assert reply is not None  # no fault injected: every request is answered
        kind = item.get("type") if isinstance(item, dict) else None
        assert reply["type"] in ("error", kind) or (kind is None and reply["type"] in messages.CLIENT_TYPES)
        if reply["type"] == "error":
            assert isinstance(reply["error"], str)
    # the next valid requests are answered correctly, whatever came before
    cycle = server.last_cycle + 1
    reply = _answer(server, messages.pack({"type": "pdo", "cycle": cycle, "rx": GOOD_RX}))
    assert reply["type"] == "pdo" and reply["cycle"] == cycle, reply
    assert pdo.parse_image(reply["tx"], pdo.TXPDO, N).shape == (N,)
    read = {"type": "sdo_read", "seq": 1, "drive": 0, "index": cia402.RATED_TORQUE, "sub": 0}
    assert _answer(server, messages.pack(read))["value"] == server.emulator.config.drives[0].rated_torque_mnm
    assert not errors.records, errors.records[0].getMessage()
    count("zmq server", len(inputs), _zmq_started)


# -- ESC frame handler ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ecat():
    """One chain in OP for the whole run (a long-lived bus that keeps being fuzzed); `bring_up`
    puts it back in OP when a fuzzed frame took it down."""
    from test_ethercat_units import MiniMaster

    emulator = make_emulator(extra_objects=True)
    chain = EscChain(emulator)
    master = MiniMaster(chain)

    def bring_up():
        _back_to_op(master)

    bring_up()
    yield chain, master, bring_up
    emulator.close()


def _back_to_op(master) -> None:
    """Every slave from whatever fuzzed frames left to OP, through INIT with the registers a
    fuzzed frame may have changed put back."""
    master.one(Cmd.BWR, 0, 0x0120, struct.pack("<H", 0x11))  # INIT + acknowledge, every slave
    master.one(Cmd.BWR, 0, 0x0600, bytes(16 * 16))  # FMMUs cleared
    master.one(Cmd.BWR, 0, 0x0800, bytes(8 * 8))  # SMs cleared
    master.one(Cmd.BWR, 0, 0x0400, struct.pack("<H", 2498))  # watchdog divider as at power-on
    master.one(Cmd.BWR, 0, 0x0420, struct.pack("<H", 10000))  # SM watchdog 1 s (lockstep)
    master.one(Cmd.BWR, 0, 0x0500, bytes(2))  # EEPROM interface to the master
    master.one(Cmd.BWR, 0, 0x0100, struct.pack("<I", 0x00000001))  # DL control as at power-on
    master.bring_to_op()


def datagram_specs():
    interesting = st.sampled_from(
        [
            0x0000,
            0x0010,
            0x0012,
            0x0100,
            0x0110,
            0x0120,
            0x0130,
            0x0134,
            0x0400,
            0x0420,
            0x0440,
            0x0500,
            0x0502,
            0x0504,
            0x0508,
            0x0600,
            0x0610,
            0x0800,
            0x0805,
            0x0808,
            0x080D,
            0x080E,
            0x0810,
            0x0818,
            0x1000,
            0x1080,
            0x1100,
            0x1180,
            0x1FF0,
        ]
    )
    return st.tuples(
        st.sampled_from(list(Cmd)),
        st.one_of(st.integers(0, 0xFFFF), st.sampled_from([0, 0xFFFF, 0xFFFE, 0x1001, 0x1003, 0x1006])),
        st.one_of(interesting, st.integers(0, 0xFFFF)),
        st.binary(max_size=160),
    )


@st.composite
def frames(draw):
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=300))  # anything at all on the wire
    specs = draw(st.lists(datagram_specs(), min_size=1, max_size=4))
    built = fr.build_frame([(cmd, i, adp, ado, data) for i, (cmd, adp, ado, data) in enumerate(specs)])
    mangle = draw(st.integers(0, 5))
    if mangle == 0:  # flip one byte of the header area
        position = draw(st.integers(0, len(built) - 1))
        built = (
            built[:position] + bytes([built[position] ^ draw(st.integers(1, 255))]) + built[position + 1 :]
        )
    elif mangle == 1:
        built = built[: draw(st.integers(0, len(built)))]
    return built


def _valid_after(master, chain) -> None:
    """Next valid requests: an auto-increment read of the first ESC's type register, a broadcast
    read of every AL status; and the SII word 0x0008 (vendor id) through the EEPROM interface."""
    (data, wkc) = master.one(Cmd.APRD, 0, 0x0000, bytes(2))
    assert wkc == 1 and data[0] == 0x11
    assert master.one(Cmd.BRD, 0, 0x0130, bytes(2))[1] == N
    master.one(Cmd.APWR, 0, 0x0500, bytes(2))  # EEPROM to the master
    master.one(Cmd.APWR, 0, 0x0504, struct.pack("<I", 0x0008))
    master.one(Cmd.APWR, 0, 0x0502, struct.pack("<H", 0x0100))  # read command
    data, wkc = master.one(Cmd.APRD, 0, 0x0508, bytes(4))
    assert wkc == 1 and data == bytes(chain.escs[0].sii[16:20])  # a fuzzed EEPROM write may change it


_ecat_started: list = []


@given(st.lists(frames(), min_size=1, max_size=4))
def test_fuzz_esc_frames(ecat, errors, inputs):
    chain, master, bring_up = ecat
    for frame in inputs:
        before = chain.stats["malformed"] + chain.stats["foreign"] + chain.stats["duplicates"]
        reply = chain.handle_frame(frame)
        if reply is None:  # dropped: only as malformed or foreign, counted
            assert chain.stats["malformed"] + chain.stats["foreign"] > before - chain.stats["duplicates"]
        else:
            assert len(reply) == len(frame)
        assert chain.stats["errors"] == 0, "a frame raised inside the chain"
    _valid_after(master, chain)
    # The process data path: a fuzzed frame may have remapped FMMUs/SMs or changed AL states, so a
    # wrong working counter is legitimate; after a valid bring-up it must be right again.
    rx = pdo.rx_image(N)
    _, wkc = master.lrw(0, rx.tobytes() + bytes(15 * N))
    if wkc != 3 * N:
        bring_up()
        _, wkc = master.lrw(0, rx.tobytes() + bytes(15 * N))
        assert wkc == 3 * N
    assert not errors.records, errors.records[0].getMessage()
    count("esc frames", len(inputs), _ecat_started)


_pair_started: list = []


@pytest.fixture(scope="module")
def ecat_pair():
    """Two chains in OP fed the same frames: one plans process-data frames whole (chain.py), the
    other walks every datagram (the reference)."""
    from test_ethercat_units import FakeTime, MiniMaster

    pair = []
    for planned in (True, False):
        emulator = make_emulator()
        clock = FakeTime()
        chain = EscChain(emulator, watchdog_timeout_s=1.0, now=clock)
        chain.planned = planned
        MiniMaster(chain).bring_to_op()
        pair.append((emulator, chain, clock))
    yield pair
    for emulator, _, _ in pair:
        emulator.close()


def _soem_frame(torque_permille: int) -> bytes:
    """SOEM's process-data frame: the LRW of every drive's outputs and inputs, the FRMW of the DC time."""
    rx = pdo.rx_image(N)
    rx["mode"] = cia402.MODE_CST
    rx["controlword"] = 0x0F
    rx["target_torque"] = torque_permille
    adp, ado = fr.logical_address(0)
    return fr.build_frame(
        [(Cmd.LRW, 1, adp, ado, rx.tobytes() + bytes(15 * N)), (Cmd.FRMW, 2, 0x1001, 0x0910, bytes(8))]
    )


@st.composite
def process_data_frames(draw):
    """Frames a plan could take: logical datagrams over the mapped range and the FRMW of the DC
    time (one or two, from any station), or an FMMU rewritten in OP (the plans must follow it)."""
    if draw(st.integers(0, 4)) == 0:
        n = draw(st.integers(0, N - 1))
        fmmu = struct.pack(
            "<IHBBHBBBxxx",
            draw(st.integers(0, 160)),  # logical start
            draw(st.sampled_from([1, 7, 15, 24, 130])),  # length (130 from SM2 reaches into SM3)
            0,
            7,
            draw(st.sampled_from([0x1100, 0x1180, 0x1104, 0x117C, 0x1000])),  # physical start
            0,
            draw(st.sampled_from([1, 2, 3])),  # read, write, both
            1,
        )
        return fr.build_frame([(Cmd.FPWR, 1, 0x1001 + n, 0x0600 + 16 * draw(st.integers(0, 2)), fmmu)])
    specs = []
    for i in range(draw(st.integers(1, 3))):
        if draw(st.integers(0, 3)) == 0:
            station = draw(st.sampled_from([0x1001, 0x1003, 0x1006, 0x2000]))
            specs.append((Cmd.FRMW, i, station, 0x0910, draw(st.binary(min_size=8, max_size=8))))
        else:
            adp, ado = fr.logical_address(draw(st.integers(0, 150)))
            cmd = draw(st.sampled_from([Cmd.LRW, Cmd.LRD, Cmd.LWR]))
            specs.append((cmd, i, adp, ado, draw(st.binary(min_size=1, max_size=140))))
    return fr.build_frame(specs)


@given(st.lists(st.one_of(frames(), process_data_frames(), st.integers(-100, 100)), min_size=1, max_size=8))
def test_fuzz_planned_frames_answer_and_act_as_walked_ones(ecat_pair, errors, inputs):
    """Fuzzed frames among SOEM's process-data frames (an integer: one of those, with that torque)
    and frames built to be planned: the planning chain answers every frame as the walking one and
    ends in the same state."""
    from test_ethercat_units import MiniMaster

    if any(esc.state != OP for _, chain, _ in ecat_pair for esc in chain.escs):
        for _, chain, _ in ecat_pair:  # a fuzzed frame took a slave out of OP: both back, alike
            _back_to_op(MiniMaster(chain))
    for item in inputs:
        frame = _soem_frame(item) if isinstance(item, int) else item
        replies = []
        for _, chain, clock in ecat_pair:
            clock.t += 0.001
            replies.append(chain.handle_frame(frame))
            chain.finish_frame()
        assert replies[0] == replies[1]
    states = [
        ([bytes(esc.mem) for esc in chain.escs], emulator.cycle, emulator.plant.q.tobytes())
        for emulator, chain, _ in ecat_pair
    ]
    assert states[0] == states[1]
    assert not errors.records, errors.records[0].getMessage()
    count("planned and walked frames", len(inputs), _pair_started)


# -- mailbox and CoE ----------------------------------------------------------------------------------
def _od_indices(od):
    return sorted({(e.index, e.subindex) for e in od})


@st.composite
def sdo_requests(draw, indices):
    index, sub = draw(st.sampled_from([*indices, (LONG_STRING_INDEX, 0), (0x2001, 0), (0x5555, 0)]))
    command = draw(
        st.one_of(
            st.sampled_from(
                [
                    0x40,
                    0x60,
                    0x70,
                    0x23,
                    0x27,
                    0x2B,
                    0x2F,
                    0x21,
                    0x20,
                    0x00,
                    0x10,
                    0x01,
                    0x11,
                    0x80,
                    0x50,
                    0x31,
                ]
            ),
            st.integers(0, 255),
        )
    )
    data = draw(st.binary(min_size=0, max_size=120))
    body = struct.pack("<HBHB", 0x2000, command, index, sub) + data
    counter = draw(st.integers(0, 7))
    kind = draw(st.sampled_from([0x03, 0x03, 0x03, 0x00, 0x04, 0x0F]))
    length = len(body) if draw(st.integers(0, 4)) else draw(st.integers(0, 0xFFFF))
    return struct.pack("<HHBB", length, 0, 0, kind | counter << 4) + body


_coe_started: list = []


@pytest.fixture(scope="module")
def coe():
    emulator = make_emulator(extra_objects=True)
    od = emulator.object_dictionary(0)
    yield CoeServer(od, 128, drive=0), _od_indices(od)
    emulator.close()


@given(st.data())
def test_fuzz_coe_mailbox_and_segmented_sdo(coe, errors, data):
    server, indices = coe
    inputs = data.draw(
        st.lists(st.one_of(sdo_requests(indices), st.binary(max_size=140)), min_size=1, max_size=6)
    )
    for mailbox in inputs:
        reply = server.handle(mailbox)
        if reply is not None:
            length = struct.unpack_from("<H", reply)[0]
            assert len(reply) == 6 + length and len(reply) <= 128
            assert reply[5] & 0x0F in (0x00, 0x03)  # a mailbox error or a CoE reply, nothing else
    # the next valid request is answered: an expedited upload of 0x6076, then the segmented upload of
    # the 200-byte string from its first segment to its last
    counter = 1 if server._last_counter != 1 else 2
    request = struct.pack("<HHBB", 10, 0, 0, 0x03 | counter << 4) + struct.pack(
        "<HBHBI", 0x2000, 0x40, 0x6076, 0, 0
    )
    reply = server.handle(request)
    assert reply[8] == 0x43 and struct.unpack_from("<I", reply, 12)[0] == server.od.read(0x6076, 0)
    counter = counter % 7 + 1
    reply = server.handle(
        struct.pack("<HHBB", 10, 0, 0, 0x03 | counter << 4)
        + struct.pack("<HBHBI", 0x2000, 0x40, LONG_STRING_INDEX, 0, 0)
    )
    assert reply[8] == 0x41 and struct.unpack_from("<I", reply, 12)[0] == len(LONG_STRING)
    text = reply[16:]
    toggle = 0
    while len(text) < len(LONG_STRING):
        counter = counter % 7 + 1
        segment = struct.pack("<HB", 0x2000, 0x60 | toggle) + bytes(7)
        reply = server.handle(struct.pack("<HHBB", len(segment), 0, 0, 0x03 | counter << 4) + segment)
        length = struct.unpack_from("<H", reply)[0]
        chunk = reply[9 : 6 + length]
        if reply[8] & 0x01 and length == 10:
            chunk = chunk[: 7 - (reply[8] >> 1 & 0x07)]
        text += chunk
        toggle ^= 0x10
    assert text.decode() == LONG_STRING
    assert not errors.records, errors.records[0].getMessage()
    count("coe mailbox", len(inputs), _coe_started)


def test_fuzz_state_mailbox_in_an_esc_at_preop():
    """The mailbox SMs of a real ESC at PRE-OP take the same fuzzed CoE traffic (a small fixed set,
    for the SM full/empty rules with CoE behind them)."""
    from test_ethercat_units import MiniMaster

    emulator = make_emulator(extra_objects=True)
    try:
        chain = EscChain(emulator)
        master = MiniMaster(chain)
        master.enumerate()
        master.configure_mailbox(0x1001)
        assert master.request_state(0x1001, PREOP | 0x10)[0] == PREOP
        rng = np.random.default_rng(5)
        for _ in range(500):
            junk = rng.integers(0, 256, 128, dtype=np.uint8).tobytes()
            master.fpwr(0x1001, 0x1000, junk)
            master.fprd(0x1001, 0x1080, 128)  # whatever came back, SM1 is empty again
        reply = master.mailbox(0x1001, struct.pack("<HBHBI", 0x2000, 0x40, 0x6076, 0, 0), 3)
        assert reply[8] == 0x43 and struct.unpack_from("<I", reply, 12)[0] == emulator.object_dictionary(
            0
        ).read(0x6076, 0)
    finally:
        emulator.close()


# -- defects the fuzzer found, kept as plain regression tests ------------------------------------------
def test_eeprom_write_at_a_huge_word_address_is_ignored(ecat):
    """Before: an EEPROM write command at a large word address extended the SII image to match (a
    fuzzed 0xFFFFFFF0 took 8 GB and the process was killed)."""
    chain, master, bring_up = ecat
    size = len(chain.escs[0].sii)
    master.one(Cmd.APWR, 0, 0x0500, bytes(2))
    master.one(Cmd.APWR, 0, 0x0504, struct.pack("<I", 0x08000000) + b"\xab\xcd")  # 256 MB if regressed
    master.one(Cmd.APWR, 0, 0x0502, struct.pack("<H", 0x0201))  # write command, write enable
    assert len(chain.escs[0].sii) == size
    _valid_after(master, chain)


def test_sm2_at_the_end_of_memory_gives_safe_outputs_not_an_exception(ecat):
    """Before: an SM2 whose buffer ran past the 8 KiB address space made the outputs record short, and
    every LRW of the chain raised inside (frame dropped) until the SM was moved."""
    chain, master, bring_up = ecat
    errors_before = chain.stats["errors"]
    master.one(Cmd.APWR, 0, 0x0810, struct.pack("<HHI", 0x1FFC, 7, 0x00010064))  # SM2 at 0x1FFC
    rx = pdo.rx_image(N)
    reply = master.chain.handle_frame(fr.build_frame([(Cmd.LRW, 1, 0, 0, rx.tobytes() + bytes(15 * N))]))
    assert reply is not None and chain.stats["errors"] == errors_before
    bring_up()
    assert master.lrw(0, rx.tobytes() + bytes(15 * N))[1] == 3 * N
