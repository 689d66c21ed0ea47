"""A line of emulated ESCs, one per drive of a DriveEmulator, answering EtherCAT frames.

handle_frame(frame) → reply frame (or None) does what the physical line does to a frame: every
datagram passes every ESC in order, each executes what addresses it and updates data, working
counter and (auto-increment/broadcast) ADP (WKC rules: ETG.1000.4; logical commands counted once per
ESC as in SOEM PR #375):
- read +1, write +1, read-write +1 read +2 write, per ESC; logical commands count once per direction
  per ESC (not per FMMU); ARMW/FRMW: the addressed ESC reads (+1), the others write (+1);
- broadcast reads OR their data into the frame; NOP is passed on untouched.

Process data and the plant (answer first, step after, as an ESC does: its SyncManager buffers hold
the inputs of the last sync event and the drive works between frames, so the reply is on the wire
within microseconds):
- lockstep: an LRW/LWR that completes the outputs of at least one drive in OP is answered with the
  inputs the last plant period left in SM3; then (finish_frame, which the server calls after
  sending the reply) the plant advances one period (emulator.exchange) with the outputs just
  received, and its inputs go into SM3 for the next frame. So a frame's inputs answer the previous
  frame's outputs: one cycle more between a torque and its measured effect than over ZeroMQ, where
  the reply waits for the step (the master's observer pairs accordingly,
  hil.config.CycleOptions.observer_delay_cycles);
- realtime: fresh outputs are latched (emulator.set_outputs) after the frame; the server steps the
  plant on its own clock (step_plant) and the inputs are refreshed after each step. A drive with
  SYNC0 active (0x0981 = 3) instead takes its outputs and latches its inputs at its SYNC0 events
  (0x0990 + k × 0x09A0 on its own system time; the server calls sync0_events when one is due) and
  supervises them (esc.py: 0x1C32:0B/:0C/:20, SAFE-OP + 0x001A when outputs keep missing SYNC0).
Which bytes of a logical datagram belong to which ESC's FMMUs is planned once per (address, length)
and mapping (_plan); an ESC drops the plans when an FMMU or SM register, its station address or its
AL status changes. A process-data frame (logical datagrams between the SMs, and the FRMW of the DC
time) is planned whole (FramePlan): its reply takes the reads and working counters only, and its
writes follow in finish_frame, bit for bit as walking it would (tests/test_ethercat_units.py and a
differential fuzz target hold the two paths to each other).
A drive not in OP gets zero outputs (controlword 0: disable voltage). When the SM watchdog trips,
emulator.communication_lost() is called once per loss of communication.

Injected faults (drive_emulator/faults.py): a session begins with the first process-data frame while
a slave is in OP and ends when every slave is below SAFE-OP; each process-data frame is one cycle of
it, and every frame may be lost or delayed (reply_delay_s, held by the server). A drive whose 0x603F
changes posts a CoE emergency (code 0x0000 when the error is cleared).

Robustness: malformed frames are dropped and counted (stats["malformed"], per reason
"malformed:<reason>"); a frame identical to the previous one (same bytes, so the same index: a SOEM
retry after a late reply) gets the previous reply again without being executed twice.
"""

from __future__ import annotations

import dataclasses
import logging
import struct
import time
from collections import Counter

import numpy as np

from drive_emulator.ethercat import frame as fr
from drive_emulator.ethercat.coe import CoeServer
from drive_emulator.ethercat.device import (
    COE_DETAILS_COMPLETE_ACCESS,
    coupler_description,
    drive_description,
    io_description,
    io_dictionary,
    watchdog_ticks,
)
from drive_emulator.ethercat.esc import MEM_SIZE, OP, PREOP, PROCESS_RAM, REG_DC_SYSTIME, SAFEOP, Esc
from drive_emulator.ethercat.frame import Cmd
from drive_emulator.ethercat.reply_kernel import ReplyTable
from drive_emulator.ethercat.sii import build_sii
from drive_emulator.objects import ObjectDictionary
from transport import pdo

log = logging.getLogger("hil.ethercat")
CLOCKS = ("lockstep", "realtime")
DUPLICATE_WINDOW_S = 0.5
MAX_PLANS = 64  # logical (address, length) pairs whose plans are kept; SOEM uses one or two
WATCHDOG_CHECK_S = 0.001
COUNTER_OF_CMD = {c.value: f"cmd:{c.name}" for c in Cmd}
WKC = struct.Struct("<H")
DC_TIME_BYTES = 8  # SOEM's FRMW of the reference clock's system time (0x0910) in a process-data frame


@dataclasses.dataclass(slots=True)
class FramePlan:
    """A process-data frame planned whole (EscChain._plan_frame): the reply's reads and working
    counters now, the writes once the reply is out (finish_frame), as an ESC answers from its
    buffers at once and its drive takes the outputs between frames. Valid while nothing it was
    built from changes (FMMU, SM, AL status, station address: the plan generation)."""

    generation: int
    length: int  # of the frame
    headers: tuple  # (start, end, bytes): every header byte of the frame but the datagrams' indices
    datagrams: list  # parsed from the first frame of this shape (only cmd and offsets are used)
    counters: tuple  # a stats key per datagram
    # The reply, resolved when planned (the plan dies with any AL state or SM change that would
    # alter it): input SM bytes copied as (esc memory, phys, end, start, stop in the frame); the DC
    # time the FRMW's reader reports, as (esc, start); per datagram (wkc offset, counts added)
    copies: tuple
    clock_reads: tuple
    counts: tuple
    # deferred, in datagram order: ("logical", ((esc, ((sm, phys, end, start, stop), ...)), ...)) or
    # ("dc", ((esc, start, stop, from_reply), ...)): the DC time write of the ESCs the FRMW passes
    writes: tuple
    table: ReplyTable | None = None  # the plan as arrays for the compiled reply (reply_table)


class EscChain:
    def __init__(
        self,
        emulator,
        clock: str = "lockstep",
        watchdog_timeout_s: float = 0.1,
        now=time.monotonic,
        description=None,
        layout=None,
        estop_line=None,
        faults=None,
    ):
        if clock not in CLOCKS:
            raise ValueError(f"clock = {clock!r}; expected one of {CLOCKS}")
        self.emulator = emulator
        self.clock = clock
        self.now = now
        self.n = emulator.n_drives
        # The drive profile: today's CST drive from the emulator's identity, or one given (an ESI's).
        self.description = (
            drive_description(emulator.identity, watchdog_timeout_s)
            if description is None
            else dataclasses.replace(description, watchdog_time=watchdog_ticks(watchdog_timeout_s))
        )
        # The line: "drive" for each joint in order, "coupler"/"io" slaves where the layout puts them.
        kinds = list(layout) if layout is not None else ["drive"] * self.n
        if kinds.count("drive") != self.n:
            raise ValueError(f"bus layout has {kinds.count('drive')} drives, the emulator {self.n}")
        self.estop_line = estop_line  # anything with is_set(): True = the e-stop is pressed
        self.escs: list[Esc] = []
        self.drive_escs: list[Esc] = []
        self.io_escs: list[Esc] = []
        drive = 0
        for position, kind in enumerate(kinds):
            if kind == "drive":
                # Identical drives carry identical EEPROMs (SOEM even copies the SII of an earlier slave
                # with the same identity instead of reading it): the name is the device name, the serial
                # number (SII 0x0E, = 0x1018:04) tells the drives apart.
                desc = self.description
                sii = build_sii(desc, serial=drive + 1)
                od = emulator.object_dictionary(drive)
                drive += 1
            elif kind in ("coupler", "io"):
                desc = coupler_description() if kind == "coupler" else io_description()
                desc = dataclasses.replace(desc, watchdog_time=watchdog_ticks(watchdog_timeout_s))
                sii = build_sii(desc, serial=position + 1)
                od = io_dictionary(self._io_inputs) if kind == "io" else ObjectDictionary()
            else:
                raise ValueError(f"bus layout slave {position}: kind {kind!r}; expected drive, coupler or io")
            coe = CoeServer(
                od,
                desc.mbx_in[1],
                drive=drive - 1 if kind == "drive" else None,
                complete_access=bool(desc.coe_details & COE_DETAILS_COMPLETE_ACCESS),  # as its SII says
            )
            esc = Esc(position, len(kinds), desc, sii, coe, now=now)
            esc.on_state = self._state_changed
            esc.on_mapping = self._drop_plans
            esc.sync_latching = clock == "realtime"  # SYNC0-timed only on the real clock
            self.escs.append(esc)
            (self.drive_escs if kind == "drive" else self.io_escs if kind == "io" else []).append(esc)
        self.stats: Counter = Counter()
        self.planned = True  # False: walk the FMMUs for every datagram (the reference path)
        self._plans: dict[tuple[int, int], tuple[list, list]] = {}
        self._plan_generation = 0
        self._frame_plan: FramePlan | None = None  # the last process-data frame's (one shape at a time)
        self._memories: tuple | None = None  # uint8 views of the ESCs' memories (reply_table)
        self._deferred: tuple | None = None  # (plan, request, reply, arrival): its writes, for finish_frame
        self._step_due = False  # lockstep: a plant step owed for the outputs of the last frame
        self._outputs_due = False  # realtime: the last frame's outputs still to hand to the drives
        self._fresh_outputs = False  # realtime: see take_fresh_outputs
        self._last_request: bytes | None = None
        self._last_reply: bytes | None = None
        self._last_time = 0.0
        self._communication_lost = False
        self._outputs_changed = False
        self._next_watchdog_check = 0.0
        self.faults = faults if faults else None
        self.session_cycle: int | None = None  # None: no session (no slave has reached OP)
        self._first_plant_cycle = 0  # the plant's cycle when the session began (real time)
        self.reply_delay_s = 0.0  # set by handle_frame: an injected reply delay
        self._error_codes = np.zeros(self.n, dtype=np.int64)
        if self.faults is not None:
            self.faults.on_op_loss = self._op_loss
        emulator.al_registers = self.al_registers  # what `hil emulate --live` shows of the ESCs
        self.refresh_inputs()

    def al_registers(self) -> tuple[list[int], list[int]]:
        """Each drive's AL status (0x0130: state and error bit) and AL status code (0x0134), as a
        master reads them."""
        return [esc.al_status for esc in self.drive_escs], [esc.al_status_code for esc in self.drive_escs]

    # -- plant ------------------------------------------------------------------------------------
    def _rx_records(self) -> np.ndarray:
        return np.frombuffer(
            b"".join(esc.applied_outputs() for esc in self.drive_escs), dtype=pdo.RXPDO
        ).copy()

    def _set_inputs(self, tx: np.ndarray) -> None:
        codes = tx["error_code"]
        if not np.array_equal(codes, self._error_codes):
            self._emergencies(codes)
        raw = np.ascontiguousarray(tx, dtype=pdo.TXPDO).tobytes()
        size = pdo.TXPDO.itemsize
        for i, esc in enumerate(self.drive_escs):
            esc.set_inputs(raw[i * size : (i + 1) * size])
        for esc in self.io_escs:
            esc.set_inputs(b"")

    def _io_inputs(self) -> int:
        """The I/O terminal's inputs: bit 0 is the normally closed e-stop line (1 = healthy)."""
        pressed = self.estop_line is not None and self.estop_line.is_set()
        return 0x00 if pressed else 0x01

    def next_sync0_s(self) -> float:
        """Real time: when the next SYNC0 event of a drive with SYNC0 active is due (monotonic s;
        inf if none)."""
        due = [t for esc in self.drive_escs if (t := esc.next_sync0_s()) is not None]
        return min(due) if due else float("inf")

    def sync0_events(self, now: float | None = None) -> None:
        """Real time: the SYNC0 events that are due: each such drive takes its outputs and latches
        its inputs (Esc.sync0_event); the emulator then acts on the outputs taken."""
        now = self.now() if now is None else now
        taken = 0
        for esc in self.drive_escs:
            due = esc.next_sync0_s()
            if due is not None and due <= now:
                esc.sync0_event()
                taken += 1
        if taken:
            self.stats["sync0_events"] += taken
            self.emulator.set_outputs(self._rx_records())

    def sync_counters(self) -> dict:
        """Per drive: 0x1C32:0B, :0C, :20 and the events the server slept through."""
        return {
            "sm_event_missed": [e.sm_event_missed for e in self.drive_escs],
            "cycle_time_too_small": [e.cycle_time_too_small for e in self.drive_escs],
            "sync_error": [int(e.sync_error) for e in self.drive_escs],
            "sync0_skipped": [e.sync0_skipped for e in self.drive_escs],
        }

    def refresh_inputs(self) -> None:
        self._set_inputs(self.emulator.inputs())

    def step_plant(self) -> None:
        """Realtime clock: one period with the latched outputs, then fresh inputs."""
        self.finish_frame()
        self.emulator.step()
        self.stats["plant_steps"] += 1
        self.refresh_inputs()

    def _emergencies(self, codes: np.ndarray) -> None:
        """A drive's error code changed: its CoE emergency (error register 0x1001 from the code's
        class: bit 0 generic, 1 current, 2 voltage, 3 temperature, 4 communication)."""
        for j in np.flatnonzero(codes != self._error_codes):
            code = int(codes[j])
            register = {0x2: 0x03, 0x3: 0x05, 0x4: 0x09, 0x8: 0x11}.get(code >> 12, 0x01) if code else 0
            if code >> 8 == 0x86:
                register = 0x81  # 0x86xx: a monitoring (manufacturer) error, not communication
            self.drive_escs[j].emergency(code, register)
            self.stats["emergencies"] += 1
        self._error_codes = codes.astype(np.int64)

    def _op_loss(self, fault, start: bool) -> None:
        """faults.py: a slave leaves OP (on EtherCAT it stays out until the master brings it back)."""
        if start:
            self.drive_escs[fault.drive].leave_op(fault.code)

    def _state_changed(self, esc: Esc, old: int, new: int, watchdog: bool) -> None:
        self.stats[f"al_{old}_to_{new}"] += 1
        if new in (SAFEOP, OP) and old in (PREOP,):
            self.refresh_inputs()
        if new == OP:
            self._communication_lost = False
        if old == OP or new == OP:
            self._outputs_changed = True  # safe outputs now (or the first real ones soon)
        if new < SAFEOP and all(e.state < SAFEOP for e in self.escs):
            self.session_cycle = None  # the master took the bus down: the next OP is a new session

    def poll(self, now: float | None = None) -> None:
        """Watchdogs (checked at most every WATCHDOG_CHECK_S); call at least every few ms."""
        now = self.now() if now is None else now
        if self._outputs_changed and self.clock == "realtime":
            self._outputs_changed = False
            self.emulator.set_outputs(self._rx_records())
        if now < self._next_watchdog_check:
            return
        self._next_watchdog_check = now + WATCHDOG_CHECK_S
        tripped = [esc.position for esc in self.escs if esc.check_watchdog(now)]
        if tripped:
            self.stats["watchdog_trips"] += len(tripped)
            log.warning(
                "SM watchdog: no outputs for %.0f ms, drives %s → SAFE-OP + error 0x001B",
                self.escs[tripped[0]].watchdog_timeout_s() * 1e3,
                tripped,
            )
            if not self._communication_lost:
                self._communication_lost = True
                self.emulator.communication_lost()
                self.stats["communication_lost"] += 1
            self.refresh_inputs()
            if self.clock == "realtime":
                self._outputs_changed = False
                self.emulator.set_outputs(self._rx_records())

    # -- frames -----------------------------------------------------------------------------------
    def take_fresh_outputs(self) -> bool:
        """Realtime: whether a frame since the last call completed a drive's outputs."""
        fresh, self._fresh_outputs = self._fresh_outputs, False
        return fresh

    def finish_frame(self) -> None:
        """The drives' work for the last frame, once its reply is out (a real ESC answers from its
        buffers at once and the drive works between frames). Lockstep: the plant period owed for
        the outputs the frame completed, with them; the inputs it samples go into SM3 for the next
        frame. Realtime: the outputs handed to the drives (emulator.set_outputs). The server calls
        this after sending the reply; handle_frame calls it first if nobody did, and step_plant
        and poll too, so the order is the same either way. A planned frame's writes come first."""
        if self._deferred is not None:
            deferred, self._deferred = self._deferred, None
            try:
                self._finish_planned(*deferred)
            except Exception:  # as handle_frame: one frame must not take the server down
                self.stats["errors"] += 1
                log.exception("a planned frame's writes failed")
        if self._step_due:
            self._step_due = False
            self._set_inputs(self.emulator.exchange(self._rx_records()))
            self.stats["plant_steps"] += 1
        elif self._outputs_due:
            self._outputs_due = False
            self._outputs_changed = False
            self.emulator.set_outputs(self._rx_records())

    def handle_frame(self, frame, arrival_s: float | None = None) -> bytes | None:
        """`arrival_s`: when the frame reached the interface (the server's kernel timestamp, on
        the chain's clock); default now."""
        self.finish_frame()
        self.stats["frames"] += 1
        request = bytes(frame)
        plan = self._frame_plan
        if plan is not None and not self._same_shape(plan, request):
            plan = None
        if (
            plan is not None
            and plan.generation == self._plan_generation
            and self.faults is None
            and request != self._last_request
        ):  # the cyclic frame: its reply at once, the rest after it is sent (finish_frame)
            return self._answer_planned(plan, request, self.now() if arrival_s is None else arrival_s)
        if plan is not None:  # the same headers as a frame that parsed: the same datagrams
            datagrams = plan.datagrams
        else:
            if fr.ethertype(frame) != fr.ETHERTYPE_ECAT:
                self.stats["foreign"] += 1
                return None
            try:
                datagrams = fr.parse_frame(frame)
            except fr.MalformedFrame as error:
                self.stats["malformed"] += 1
                self.stats[f"malformed:{error.reason}"] += 1
                return None
        self.reply_delay_s = 0.0
        if self.faults is not None and self._injected_loss(datagrams):
            self.stats["injected_drops"] += 1
            return None
        now = self.now() if arrival_s is None else arrival_s
        if request == self._last_request and now - self._last_time < DUPLICATE_WINDOW_S:
            self.stats["duplicates"] += 1
            return self._last_reply
        if plan is None and any(d.circulating for d in datagrams):
            self.stats["malformed"] += 1
            self.stats["malformed:circulating"] += 1
            return None
        buf = bytearray(request)
        fresh = False
        for esc in self.escs:  # one arrival time per frame: the ESCs' clocks see it pass at once
            esc.frame_time_s = now
        try:
            if plan is not None and plan.generation != self._plan_generation:
                plan = None  # a fault just changed what it was built from
            if plan is None and self.planned:
                plan = self._plan_frame(datagrams, len(frame), request)
                if plan is not None:  # one shape at a time; other frames (mailbox, state) do not evict it
                    self._frame_plan = plan
            if plan is not None:
                self._answer(plan, buf)
            else:
                for d in datagrams:
                    fresh |= self._datagram(d, buf)
                self.poll(now)
                if fresh and self.clock == "realtime":
                    self._outputs_due = True  # handed to the drives after the reply (finish_frame)
                    self._fresh_outputs = True
        except Exception:  # never let one frame take the server down
            self.stats["errors"] += 1
            log.exception("frame processing failed; frame dropped")
            return None
        buf[6:12] = fr.REPLY_SRC_MAC
        reply = bytes(buf)
        if plan is not None:
            self._deferred = (plan, request, reply, now)
        self._last_request, self._last_reply, self._last_time = request, reply, now
        self.stats["replies"] += 1
        return reply

    # -- planned frames ---------------------------------------------------------------------------
    @staticmethod
    def _same_shape(plan: FramePlan, request: bytes) -> bool:
        if len(request) != plan.length:
            return False
        for start, _end, expected in plan.headers:
            if not request.startswith(expected, start):
                return False
        return True

    def _plan_frame(self, datagrams, length: int, request: bytes) -> FramePlan | None:
        """A plan for a frame of process data: logical datagrams whose writes all go to the output
        SMs and whose reads all come from other SMs, and the FRMW of the DC time read by one ESC.
        None for any other frame (it is walked datagram by datagram)."""
        copies, clock_reads, counts, writes = [], [], [], []
        written: list = []  # (esc, start, end) of every write the frame defers: no read may see one
        headers = [(12, 16, request[12:16])]  # EtherType and EtherCAT header
        for d in datagrams:
            headers.append((d.offset, d.offset + 1, request[d.offset : d.offset + 1]))  # cmd
            headers.append((d.offset + 2, d.offset + 10, request[d.offset + 2 : d.offset + 10]))
            start, stop = d.data_offset, d.data_offset + d.length
            if d.cmd in fr.LOGICAL:
                planned = self._plan_logical(d, start, written)
                if planned is None:
                    return None
                added, reads, logical_writes = planned
                copies.extend(reads)
                counts.append((d.wkc_offset, added))
                if logical_writes:
                    writes.append(("logical", logical_writes))
            elif (
                d.cmd == Cmd.FRMW
                and d.ado == REG_DC_SYSTIME
                and d.length == DC_TIME_BYTES
                and not any(
                    kind == "dc" for kind, _ in writes
                )  # a second would read a clock the first steers
            ):
                readers = [esc for esc in self.escs if esc.addressed_by(d.adp)]
                if len(readers) != 1:
                    return None
                reader = readers[0]
                clock_reads.append((reader, start))
                counts.append((d.wkc_offset, len(self.escs)))  # the reader's read, the others' writes
                # ESCs before the reader write what the master sent, those after it the reference time
                dc = tuple(
                    (esc, start, stop, esc.position > reader.position)
                    for esc in self.escs
                    if esc is not reader
                )
                writes.append(("dc", dc))
            else:
                return None
        self.stats["frame_plans"] += 1
        return FramePlan(
            self._plan_generation,
            length,
            tuple(headers),
            datagrams,
            tuple(COUNTER_OF_CMD[d.cmd] for d in datagrams),
            tuple(copies),
            tuple(clock_reads),
            tuple(counts),
            tuple(writes),
        )

    def _plan_logical(self, d: fr.Datagram, start: int, written: list):
        """(counts the datagram adds, its copies from input SMs, its writes) of one logical
        datagram, or None if a write would not go to an output SM of an ESC in OP or a read would
        not come from another SM. An input SM answers in SAFE-OP and OP (Esc._sm_read)."""
        write_plan, read_plan = self._plan(d.logical, d.length)
        added, writes = 0, []
        if d.cmd != Cmd.LRD:
            inc = 2 if d.cmd == Cmd.LRW else 1
            for esc, pieces in write_plan:
                resolved = []
                for phys, s, e in pieces:
                    end = phys + e - s
                    sm = esc.sm_at(phys, end) if end <= MEM_SIZE and phys >= PROCESS_RAM else None
                    if sm is None or sm[3] & 0x0F != 0x04 or esc.state != OP:
                        return None  # registers, a mailbox, an input SM or no SM: walked
                    resolved.append((sm, phys, end, start + s, start + e))
                    written.append((esc, phys, end))
                if resolved:
                    added += inc
                writes.append((esc, tuple(resolved)))
        copies = []
        if d.cmd != Cmd.LWR:
            for esc, pieces in read_plan:
                answers = esc.state in (SAFEOP, OP)
                for phys, s, e in pieces:
                    end = phys + e - s
                    sm = esc.sm_at(phys, end) if end <= MEM_SIZE and phys >= PROCESS_RAM else None
                    if sm is None or sm[3] & 0x0F != 0x00:
                        return None  # only the input SMs, which no write of the frame touches
                    if any(w is esc and phys < w_end and w_phys < end for w, w_phys, w_end in written):
                        return None
                    if answers:
                        copies.append((esc.mem, phys, end, start + s, start + e))
                added += bool(pieces) and answers
        return added, copies, tuple(writes)

    def _answer_planned(self, plan: FramePlan, request: bytes, now: float) -> bytes | None:
        """handle_frame's path for a planned frame with nothing else to judge (no fault schedule,
        not a repeat): only what the reply needs before it goes out."""
        buf = bytearray(request)
        if plan.clock_reads:  # the reader's DC time is the frame's (the others': _finish_planned)
            for esc in self.escs:
                esc.frame_time_s = now
        self.reply_delay_s = 0.0
        try:
            self._answer(plan, buf)
        except Exception:  # as handle_frame: never let one frame take the server down
            self.stats["errors"] += 1
            log.exception("frame processing failed; frame dropped")
            return None
        buf[6:12] = fr.REPLY_SRC_MAC
        reply = bytes(buf)
        self.answered(plan, request, reply, now)
        return reply

    def answered(self, plan: FramePlan, request: bytes, reply: bytes, now: float) -> None:
        """A planned frame's reply is out (here or from reply_kernel): the rest of it is owed to
        finish_frame, and the reply is the one a repeat of the request gets."""
        self._deferred = (plan, request, reply, now)
        self._last_request, self._last_reply, self._last_time = request, reply, now
        self.stats["replies"] += 1

    @property
    def finish_owed(self) -> bool:
        """The last frame was a planned one (process data), answered, its writes owed to finish_frame."""
        return self._deferred is not None

    @property
    def last_request(self) -> bytes | None:
        """The last frame answered (a repeat of it gets the same reply: handle_frame)."""
        return self._last_request

    def took_reply(self, request: bytes, reply: bytes, now: float) -> None:
        """reply_kernel answered `request` (arrived at `now`) with `reply`, by the plan in force
        (reply_table): handle_frame's accounts of it. Call finish_frame before the kernel polls."""
        self.stats["frames"] += 1
        self.stats["compiled_replies"] += 1
        self.reply_delay_s = 0.0
        assert self._frame_plan is not None and self._deferred is None
        self.answered(self._frame_plan, request, reply, now)

    def reply_table(self) -> ReplyTable | None:
        """The frame plan in force as arrays for reply_kernel.poll_and_answer; None if there is
        none, or a fault schedule must see every frame (handle_frame). A DC clock read takes the
        reader's clock terms as they are now (Esc.clock_terms)."""
        plan = self._frame_plan
        if plan is None or self.faults is not None or plan.generation != self._plan_generation:
            return None
        if plan.table is None:
            if self._memories is None:
                self._memories = tuple(np.frombuffer(esc.mem, dtype=np.uint8) for esc in self.escs)
            index_of = {id(esc.mem): i for i, esc in enumerate(self.escs)}
            headers = [
                (start + i, byte) for start, _end, expected in plan.headers for i, byte in enumerate(expected)
            ]
            plan.table = ReplyTable(
                length=plan.length,
                header_at=np.array([at for at, _ in headers], dtype=np.int64),
                header_bytes=np.array([byte for _, byte in headers], dtype=np.uint8),
                copies=np.array(
                    [(index_of[id(mem)], phys, s, e - s) for mem, phys, _end, s, e in plan.copies],
                    dtype=np.int64,
                ).reshape(-1, 4),
                memories=self._memories,
                counts=np.array(plan.counts, dtype=np.int64).reshape(-1, 2),
                reply_mac=np.frombuffer(fr.REPLY_SRC_MAC, dtype=np.uint8).copy(),
            )
            for reader, start in plan.clock_reads:  # one at most (_plan_frame)
                plan.table.clock_read[:] = (index_of[id(reader.mem)], start)
        for reader, _ in plan.clock_reads:
            *model, base_ns = reader.clock_terms()
            plan.table.clock_model[:] = model
            plan.table.clock_base_ns[0] = base_ns
        return plan.table

    def _answer(self, plan: FramePlan, buf: bytearray) -> None:
        """A planned frame's reply: reads into `buf` and working counters (the writes and the
        counters of the frame's commands: finish_frame)."""
        for mem, phys, end, s, e in plan.copies:
            buf[s:e] = mem[phys:end]
        for esc, s in plan.clock_reads:  # as Esc.read of 0x0910: the time the frame passes it
            struct.pack_into("<Q", esc.mem, REG_DC_SYSTIME, esc.system_time_ns())
            buf[s : s + DC_TIME_BYTES] = esc.mem[REG_DC_SYSTIME : REG_DC_SYSTIME + DC_TIME_BYTES]
        for wkc_offset, added in plan.counts:
            (wkc,) = WKC.unpack_from(buf, wkc_offset)
            WKC.pack_into(buf, wkc_offset, (wkc + added) & 0xFFFF)

    def _finish_planned(self, plan: FramePlan, request: bytes, reply: bytes, now: float) -> None:
        """A planned frame's writes, in datagram order, and what the general path does after them."""
        stats = self.stats
        for key in plan.counters:
            stats[key] += 1
        stats["planned_frames"] += 1
        for esc in self.escs:  # one arrival time per frame, as handle_frame sets it
            esc.frame_time_s = now
        fresh = False
        for kind, ops in plan.writes:
            if kind == "logical":
                for esc, pieces in ops:
                    esc.outputs_fresh = False
                    for sm, phys, end, s, e in pieces:
                        esc._sm_write(sm, phys, end, request[s:e])
                    fresh |= esc.outputs_fresh
            else:
                for esc, s, e, from_reply in ops:
                    esc._dc_write(
                        REG_DC_SYSTIME,
                        REG_DC_SYSTIME + DC_TIME_BYTES,
                        (reply if from_reply else request)[s:e],
                    )
        if fresh and self.clock == "lockstep":
            self._step_due = True
        self.poll(now)
        if fresh and self.clock == "realtime":
            self._outputs_due = True
            self._fresh_outputs = True

    def _injected_loss(self, datagrams) -> bool:
        """Count the session's cycles (one per process-data frame) and ask the schedule whether
        this frame is lost; sets reply_delay_s."""
        faults = self.faults
        assert faults is not None  # poll() calls this only with a fault schedule
        if any(d.cmd in fr.LOGICAL for d in datagrams):
            if self.session_cycle is None and any(esc.state == OP for esc in self.escs):
                self.session_cycle, self._first_plant_cycle = 0, self.emulator.cycle
                faults.begin()
            if self.session_cycle is not None:
                # Lockstep: one frame is one plant cycle. Real time: the plant's own clock, so a
                # master that sends fewer frames than ticks does not postpone a fault's "at=".
                if self.clock == "realtime":
                    self.session_cycle = self.emulator.cycle - self._first_plant_cycle
                faults.on_cycle(self.session_cycle)
                self.session_cycle += 1
        if self.session_cycle is None:
            return False
        lost, self.reply_delay_s = faults.frame_verdict()
        return lost

    def _datagram(self, d: fr.Datagram, buf: bytearray) -> bool:
        """Execute one datagram on every ESC; True if it completed fresh outputs."""
        cmd, off, n = d.cmd, d.data_offset, d.length
        wkc = buf[d.wkc_offset] | buf[d.wkc_offset + 1] << 8
        fresh = False
        self.stats[COUNTER_OF_CMD[cmd]] += 1
        if cmd == Cmd.NOP:
            return False
        if cmd in fr.LOGICAL:
            wkc, fresh = self._logical(cmd, d.logical, buf, off, n, wkc)
        elif cmd in fr.AUTO_INCREMENT or cmd in fr.BROADCAST:
            adp = d.adp
            for esc in self.escs:
                if cmd in fr.BROADCAST:
                    wkc += self._access(esc, cmd, d.ado, buf, off, n, broadcast=True)
                elif cmd == Cmd.ARMW:
                    wkc += self._rmw(esc, adp == 0, d.ado, buf, off, n)
                elif adp == 0:
                    wkc += self._access(esc, cmd, d.ado, buf, off, n)
                adp = (adp + 1) & 0xFFFF
            buf[d.offset + 2] = adp & 0xFF
            buf[d.offset + 3] = adp >> 8
        else:  # configured address
            for esc in self.escs:
                if cmd == Cmd.FRMW:
                    wkc += self._rmw(esc, esc.addressed_by(d.adp), d.ado, buf, off, n)
                elif esc.addressed_by(d.adp):
                    wkc += self._access(esc, cmd, d.ado, buf, off, n)
        wkc &= 0xFFFF
        buf[d.wkc_offset] = wkc & 0xFF
        buf[d.wkc_offset + 1] = wkc >> 8
        return fresh

    @staticmethod
    def _put(buf: bytearray, off: int, data: bytes, broadcast: bool) -> None:
        n = len(data)
        if broadcast:
            merged = int.from_bytes(buf[off : off + n], "little") | int.from_bytes(data, "little")
            buf[off : off + n] = merged.to_bytes(n, "little")
        else:
            buf[off : off + n] = data

    def _access(
        self, esc: Esc, cmd: int, ado: int, buf: bytearray, off: int, n: int, broadcast: bool = False
    ) -> int:
        if cmd in fr.READS:
            data = esc.read(ado, n)
            if data is None:
                return 0
            self._put(buf, off, data, broadcast)
            return 1
        if cmd in fr.WRITES:
            return 1 if esc.write(ado, bytes(buf[off : off + n])) else 0
        # read-write: read the old content, write what arrived
        incoming = bytes(buf[off : off + n])
        data = esc.read(ado, n)
        count = 0
        if data is not None:
            self._put(buf, off, data, broadcast)
            count += 1
        if esc.write(ado, incoming):
            count += 2
        return count

    def _rmw(self, esc: Esc, reader: bool, ado: int, buf: bytearray, off: int, n: int) -> int:
        if reader:
            data = esc.read(ado, n)
            if data is None:
                return 0
            buf[off : off + n] = data
            return 1
        return 1 if esc.write(ado, bytes(buf[off : off + n])) else 0

    def _logical(self, cmd: int, address: int, buf: bytearray, off: int, n: int, wkc: int):
        fresh = False
        plan = self._plan(address, n) if self.planned else None
        generation = self._plan_generation
        if cmd != Cmd.LRD:
            inc = 2 if cmd == Cmd.LRW else 1
            for esc, pieces in plan[0] if plan is not None else self._pieces(address, n, 0x02):
                esc.outputs_fresh = False
                hit = False
                for phys, s, e in pieces:
                    if esc.write(phys, bytes(buf[off + s : off + e])):
                        hit = True
                if hit:
                    wkc += inc
                fresh |= esc.outputs_fresh
            if fresh and self.clock == "lockstep":
                self._step_due = True  # after the reply is on the wire (finish_frame)
        if cmd != Cmd.LWR:
            if plan is not None and generation != self._plan_generation:
                plan = None  # the write phase changed a mapping (an FMMU onto registers): walk anew
            for esc, pieces in plan[1] if plan is not None else self._pieces(address, n, 0x01):
                hit = False
                for phys, s, e in pieces:
                    data = esc.read(phys, e - s)
                    if data is not None:
                        buf[off + s : off + e] = data
                        hit = True
                if hit:
                    wkc += 1
        return wkc, fresh

    def _pieces(self, address: int, n: int, direction: int) -> list:
        """What a logical access of `n` bytes at `address` touches, for FMMUs of `direction` (0x01
        read, 0x02 write): per ESC in line order (every ESC, so outputs_fresh is reset on each),
        the (physical address, start, end in the datagram's data) of each overlapping FMMU."""
        end = address + n
        found = []
        for esc in self.escs:
            pieces = []
            for log_start, log_end, phys, kind in esc._fmmus():
                if not kind & direction or log_start >= end or address >= log_end:
                    continue
                s, e = max(address, log_start), min(end, log_end)
                pieces.append((phys + s - log_start, s - address, e - address))
            if pieces or direction == 0x02:
                found.append((esc, tuple(pieces)))
        return found

    def _plan(self, address: int, n: int) -> tuple[list, list]:
        """The (write, read) pieces of a logical datagram, computed once per mapping: an ESC drops
        them all (on_mapping) when an FMMU or SM register or its AL status changes."""
        key = (address, n)
        plan = self._plans.get(key)
        if plan is None:
            if len(self._plans) >= MAX_PLANS:  # a master (or the fuzzer) sweeping addresses
                self._plans.clear()
            plan = self._plans[key] = (self._pieces(address, n, 0x02), self._pieces(address, n, 0x01))
        return plan

    def _drop_plans(self) -> None:
        self._plans.clear()
        self._plan_generation += 1
