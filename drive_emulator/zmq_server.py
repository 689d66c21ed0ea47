"""The emulator's ZeroMQ server: a ROUTER socket answering process data and parameter requests.

Lockstep: each fresh "pdo" message advances the plant one period and is answered with the inputs
sampled after it, or, lockstep_answer "before_step", with those sampled before it, the step running
once the reply is sent (after_reply), beside the master's compute; with after_step and no
injected faults, the next step is made ahead once the reply is sent, and kept for the outputs
that come if they command the same (DriveEmulator.step_ahead: the same answers). A repeated cycle
number is a retransmission and gets the same answer again without stepping (idempotent); an older one is
refused as stale, and one more than MAX_CYCLE_JUMP ahead as absurd (refused, not adopted: the next
valid cycle is served as if it had not come).
Real time: the plant steps on the server's own deadline clock (absolute deadlines, missed ticks
skipped and counted) with a zero-order hold on the latest outputs; each "pdo" message latches its
outputs and is answered at once with the latest inputs — a late controller has physical consequences.
In both modes the communication watchdog trips (every drive faults) when no fresh outputs arrive in
time once cyclic exchange has begun: watchdog_timeout_s (100 ms, an SM watchdog) in real time. In
lockstep the plant stands still between exchanges, so a pause of the controller has no physical
consequence there and the watchdog only has to notice a master that went away:
lockstep_watchdog_timeout_s (1 s), long enough that a busy 2-core CI machine does not trip it.
The watchdog judges the master only for the time the server was listening: the queue is read
before the watchdog is checked, and a stall of the server itself (descheduled, SIGSTOP, an injected
stall) does not count as the master's silence.

Sessions: a "hello" begins a new session (a new master): the cycle bookkeeping is reset and the
watchdog disarmed until its first process data; the drives keep their state. Injected faults
(drive_emulator/faults.py) count their cycles from the session's first process data.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import socket as pysocket
import time

import numpy as np
import zmq

from drive_emulator.emulator import DriveEmulator
from drive_emulator.faults import FaultSchedule
from hilbase.errors import ConfigError
from transport import al, messages, pdo
from transport.errors import SdoAbort
from transport.messages import MessageError

log = logging.getLogger("hil.emulator")
CLOCKS = ("lockstep", "realtime")
MAX_CYCLE_JUMP = 60_000  # one minute of 1 kHz cycles: a larger step forward is a stray message
OWN_STALL_S = 0.02  # a loop iteration longer than this: the server was not listening (not the master's fault)
LOOPBACK_HOSTS = ("localhost", "[::1]", "::1")


def check_endpoint(endpoint: str, allow_remote: bool = False) -> None:
    """Refuse what must not be bound: an unknown scheme, a TCP address beyond this machine without
    allow_remote (the protocol has no authentication), an ipc path another live server holds."""
    scheme = endpoint.partition("://")[0]
    if "://" not in endpoint or scheme not in ("ipc", "tcp", "inproc"):
        raise ConfigError(
            f"--endpoint {endpoint!r}: expected ipc://PATH, tcp://127.0.0.1:PORT or inproc://NAME"
        )
    if scheme == "tcp":
        host = endpoint[len("tcp://") :].rpartition(":")[0]
        if not (host.startswith("127.") or host in LOOPBACK_HOSTS):
            if not allow_remote:
                raise ConfigError(
                    f"--endpoint {endpoint!r} is reachable from other machines and this protocol is "
                    "unauthenticated (whoever reaches it commands the drives); bind tcp://127.0.0.1:PORT, "
                    "or pass --allow-remote on a network you trust"
                )
            log.warning("binding %s: reachable beyond this machine, unauthenticated", endpoint)
    if scheme == "ipc":
        path = endpoint[len("ipc://") :]
        if path.startswith("@") or not os.path.exists(path):
            return
        probe = pysocket.socket(pysocket.AF_UNIX, pysocket.SOCK_STREAM)
        try:
            probe.connect(path)
        except OSError as error:
            if error.errno in (errno.ECONNREFUSED, errno.ENOTSOCK):
                return  # a stale socket file: nobody listens, binding replaces it
            raise ConfigError(f"--endpoint {endpoint!r}: {error.strerror}") from None
        finally:
            probe.close()
        raise ConfigError(
            f"--endpoint {endpoint!r} is already served by another process (its socket accepts "
            "connections); stop that emulator or choose another endpoint"
        )


class EmulatorService:
    """What every server of the emulator answers (hello, process data, SDO, payload, stats) and its
    watchdog, independent of the transport: ZmqServer here, ShmServer (drive_emulator/shm_server.py)."""

    def __init__(
        self,
        emulator: DriveEmulator,
        clock: str = "lockstep",
        faults: FaultSchedule | None = None,
        lockstep_answer: str = "after_step",
    ):
        if clock not in CLOCKS:
            raise ValueError(f"clock = {clock!r}; expected one of {CLOCKS}")
        if lockstep_answer not in messages.LOCKSTEP_ANSWERS:
            raise ValueError(
                f"lockstep_answer = {lockstep_answer!r}; expected one of {messages.LOCKSTEP_ANSWERS}"
            )
        self.emulator = emulator
        self.clock = clock
        # Lockstep, before_step: a reply carries the inputs sampled before its outputs act, and the
        # plant steps once the reply is on its way (after_reply), beside the master's compute.
        self.lockstep_answer = lockstep_answer
        self.step_pending = False
        self.n = emulator.n_drives
        self.faults = faults if faults else None
        # Lockstep, after_step: make the next step while the master computes (DriveEmulator.step_ahead),
        # kept when its outputs come. Not with injected faults, whose schedule acts on the drives
        # between the outputs and the step (ShmServer: only while it spins for the next request).
        self.steps_ahead = clock == "lockstep" and lockstep_answer == "after_step" and self.faults is None
        self.step_ahead_due = False  # process data answered: after_reply makes the next step ahead
        self.last_cycle = -1
        self.first_cycle: int | None = None  # the session's first process-data cycle
        self.first_plant_cycle = 0  # the plant's cycle when the session's first process data came
        self.last_reply: bytes | None = None
        self.last_fresh_s: float | None = None  # None: watchdog not armed
        self.errors = 0
        self.sessions = 0
        self.skipped_ticks = 0
        self.own_stalls = 0  # loop iterations longer than OWN_STALL_S (not blamed on the master)
        self.stop_requested = False
        self._last_error_log_s = 0.0
        self._reply_delay_s = 0.0  # set by handle(): an injected reply delay
        self._loop_s = time.monotonic()

    # -- requests ----------------------------------------------------------------------------------
    def handle(self, data: bytes, now_s: float) -> bytes | None:
        """One request → its reply, or None when an injected fault lost it."""
        self._reply_delay_s = 0.0
        try:
            message = messages.unpack(data)
            kind = message["type"]
            if kind == "pdo":
                return self._pdo(message, now_s)
            self.emulator.undo_step_ahead()  # what follows sees the drives as the last reply left them
            if self.faults is not None:
                lost, self._reply_delay_s = self.faults.frame_verdict()
                if lost:
                    return None
            if kind == "hello":
                self._new_session()
                return messages.pack(
                    {
                        "type": "hello",
                        "protocol": messages.PROTOCOL_VERSION,
                        "n_drives": self.n,
                        "drive_names": self.emulator.drive_names,
                        "period_s": self.emulator.period_s,
                        "clock": self.clock,
                        "lockstep_answer": self.lockstep_answer,
                        "identity": self.emulator.identity,
                    }
                )
            if kind in ("sdo_read", "sdo_write"):
                return self._sdo(kind, message)
            if kind == "set_payload":
                seq = messages.require_int(message, "seq", 0, 2**63)
                mass = message.get("mass_kg")
                com = message.get("com_m")
                if not isinstance(mass, (int, float)) or isinstance(mass, bool):
                    raise MessageError(f"'mass_kg' must be a number, got {mass!r}")
                if com is not None and not (
                    isinstance(com, list)
                    and len(com) == 3
                    and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in com)
                ):
                    raise MessageError(f"'com_m' must be a list of 3 numbers, got {com!r}")
                try:
                    self.emulator.set_payload(float(mass), com)
                except ValueError as error:
                    raise MessageError(str(error)) from None
                return messages.pack({"type": "set_payload", "seq": seq, "ok": True})
            if kind == "stats":
                return messages.pack(
                    {
                        "type": "stats",
                        "seq": message.get("seq", 0),
                        "errors": self.errors,
                        "plant_cycle": self.emulator.cycle,
                        "skipped_ticks": self.skipped_ticks,
                        "communication_faults": self.emulator.communication_faults,
                        "pdo_errors": sum(d.pdo_errors for d in self.emulator.drives),
                        "sessions": self.sessions,
                        "own_stalls": self.own_stalls,
                        "steps_ahead_kept": self.emulator.steps_ahead_kept,
                        "steps_ahead_undone": self.emulator.steps_ahead_undone,
                    }
                )
            raise MessageError(f"unknown message type {kind!r}; expected one of {messages.CLIENT_TYPES}")
        except MessageError as error:
            self.errors += 1
            if now_s - self._last_error_log_s >= 1.0:  # rate-limited: a flood must not stall the loop
                log.warning("rejected message (%d so far): %s", self.errors, error)
                self._last_error_log_s = now_s
            return messages.pack({"type": "error", "error": str(error)})

    def _new_session(self) -> None:
        """A hello: a new master. Cycle bookkeeping and watchdog start afresh; drive state stays."""
        self.sessions += 1
        self.last_cycle = -1
        self.first_cycle = None
        self.last_reply = None
        self.last_fresh_s = None

    def _pdo(self, message: dict, now_s: float) -> bytes | None:
        cycle = messages.require_int(message, "cycle", 0, 2**62)
        try:
            rx = pdo.parse_image(messages.require_bytes(message, "rx"), pdo.RXPDO, self.n)
        except ValueError as error:
            raise MessageError(str(error)) from None
        if cycle == self.last_cycle and self.last_reply is not None:
            return self.last_reply  # retransmission: same answer, no second step
        if cycle < self.last_cycle:
            raise MessageError(f"stale cycle {cycle}: the last one was {self.last_cycle}")
        if self.last_cycle >= 0 and cycle - self.last_cycle > MAX_CYCLE_JUMP:
            raise MessageError(
                f"cycle {cycle} is {cycle - self.last_cycle} ahead of the last one ({self.last_cycle}), "
                f"more than {MAX_CYCLE_JUMP}; refused (a new master sends hello first)"
            )
        outcome = self.process_data(rx, cycle, now_s)
        if outcome is None:
            self.last_reply = None
            return None
        tx, lost_op = outcome
        reply = {
            "type": "pdo",
            "cycle": cycle,
            "tx": tx.tobytes(),
            "plant_cycle": self.emulator.cycle,
            "wkc": 3 * self.n,
        }
        if lost_op:
            reply["wkc"], reply["al"] = self.short_working_counter(lost_op)
        self.last_reply = messages.pack(reply)
        return self.last_reply

    def process_data(self, rx: np.ndarray, cycle: int, now_s: float) -> tuple[np.ndarray, list] | None:
        """The outputs of the master's cycle ``cycle`` (its session's numbering) through the fault
        schedule to the drives: → (the inputs to answer with, the op_loss faults active), or None
        when an injected fault lost the frame. Every server's process data come through here."""
        if self.step_pending:  # a server that has not yet stepped for the last outputs does now
            self.after_reply()
        if self.first_cycle is None:
            self.first_cycle, self.first_plant_cycle = cycle, self.emulator.cycle
            if self.faults is not None:
                self.faults.begin()
        lost_op: list = []
        if self.faults is not None:
            # The schedule's "at=1s" is time into the session: in lockstep one master cycle is one
            # plant cycle; in real time the plant's own clock, so a starved master that sends fewer
            # frames than ticks does not postpone (or never reach) the fault.
            if self.clock == "lockstep":
                session_cycle = cycle - self.first_cycle
            else:
                session_cycle = self.emulator.cycle - self.first_plant_cycle
            if self.faults.on_cycle(session_cycle):  # an injected stall was served
                now_s = time.monotonic()
            lost, self._reply_delay_s = self.faults.frame_verdict()
            if lost:
                self.last_cycle = cycle  # the master's cycle happened; its outputs never arrived
                return None
            lost_op = self.faults.op_lost()
            if lost_op:
                rx = rx.copy()
                for fault in lost_op:
                    rx[fault.drive] = np.zeros(1, dtype=pdo.RXPDO)  # safe outputs outside OP
        self.last_cycle = cycle
        self.last_fresh_s = now_s
        emulator = self.emulator
        emulator.set_outputs(rx)
        if self.clock == "lockstep":
            if self.lockstep_answer == "before_step":
                self.step_pending = True
            else:
                if not emulator.keep_step_ahead():
                    emulator.step()
                self.step_ahead_due = self.steps_ahead
        return emulator.tx, lost_op  # the emulator's own inputs: answer with them before its next step

    def after_reply(self) -> None:
        """Once a lockstep reply is out: the step a before_step answer owes its outputs, or else,
        after process data (steps_ahead), the next period's step, made ahead of the outputs it will
        be kept for (after other requests, a bring-up's SDOs, the next is seldom process data)."""
        if self.step_pending:
            self.step_pending = False
            self.emulator.step()
        elif self.step_ahead_due:
            self.step_ahead_due = False
            self.emulator.step_ahead()

    def short_working_counter(self, lost_op: list) -> tuple[int, list[list[int]]]:
        """An LRW's working counter with these slaves out of OP (+3 per slave in OP; a SAFE-OP slave
        only reads, +1), and [slave, AL status, AL status code] of each."""
        slaves = sorted({f.drive for f in lost_op})
        return 3 * self.n - 2 * len(slaves), [[f.drive, al.SAFE_OP_ERROR, f.code] for f in lost_op]

    def _sdo(self, kind: str, message: dict) -> bytes:
        seq = messages.require_int(message, "seq", 0, 2**63)
        drive = messages.require_int(message, "drive", 0, self.n - 1)
        index = messages.require_int(message, "index", 0, 0xFFFF)
        sub = messages.require_int(message, "sub", 0, 0xFF)
        od = self.emulator.object_dictionary(drive)
        try:
            if kind == "sdo_read":
                return messages.pack({"type": kind, "seq": seq, "ok": True, "value": od.read(index, sub)})
            value = message.get("value")
            od.write(index, sub, value)
            return messages.pack({"type": kind, "seq": seq, "ok": True})
        except SdoAbort as abort:
            abort.drive = drive
            return messages.pack(
                {
                    "type": kind,
                    "seq": seq,
                    "ok": False,
                    "abort": abort.code,
                    "error": str(SdoAbort(abort.code, index, sub, drive, abort.detail)),
                    "detail": abort.detail,
                }
            )

    # -- loop --------------------------------------------------------------------------------------
    def _watchdog(self, now_s: float) -> None:
        # A stop since the loop last looked (SIGSTOP between reading the queue and this check: the
        # outputs sent meanwhile are queued, unread) is the server's own stall, not the master's
        # silence (CI saw 0x8130 after a 300 ms SIGSTOP once in ~600 tests).
        self._own_stall()
        config = self.emulator.config
        timeout_s = (
            config.lockstep_watchdog_timeout_s if self.clock == "lockstep" else config.watchdog_timeout_s
        )
        if self.last_fresh_s is not None and now_s - self.last_fresh_s > timeout_s:
            log.warning(
                "watchdog: no fresh outputs for %.0f ms; every drive faults (0x8130)",
                (now_s - self.last_fresh_s) * 1e3,
            )
            self.emulator.communication_lost()
            self.last_fresh_s = None  # re-armed by the next fresh outputs

    def _own_stall(self) -> None:
        """Call once per loop iteration: time the server itself was not running is not the master's
        silence (its outputs may be waiting in the queue), so the watchdog's reference moves on."""
        now_s = time.monotonic()
        gap_s = now_s - self._loop_s
        self._loop_s = now_s
        if gap_s > OWN_STALL_S:
            self.own_stalls += 1
            if self.last_fresh_s is not None:
                self.last_fresh_s += gap_s

    def stop(self) -> None:
        self.stop_requested = True

    def install_signal_handlers(self) -> None:
        from hilbase.rt import stop_on_signals

        stop_on_signals(self.stop)


class ZmqServer(EmulatorService):
    def __init__(
        self,
        emulator: DriveEmulator,
        endpoint: str,
        clock: str = "lockstep",
        context: zmq.Context | None = None,
        faults: FaultSchedule | None = None,
        allow_remote: bool = False,
        lockstep_answer: str = "after_step",
    ):
        super().__init__(emulator, clock, faults, lockstep_answer)
        check_endpoint(endpoint, allow_remote)
        self.endpoint = endpoint
        self.context = context or zmq.Context.instance()
        self.socket = self.context.socket(zmq.ROUTER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.MAXMSGSIZE, 4 * messages.MAX_MESSAGE_BYTES)
        try:
            self.socket.bind(endpoint)
        except zmq.ZMQError as error:
            self.socket.close(linger=0)
            raise ConfigError(f"--endpoint {endpoint!r}: cannot bind: {error}") from None
        self._delayed: list[tuple[int, list[bytes]]] = []  # (due, monotonic ns; frames), in order

    def _serve_pending(self) -> None:
        """Answer every request waiting on the socket, without blocking."""
        while True:
            try:
                frames = self.socket.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            if len(frames) < 2:
                self.errors += 1  # a frame without identity: not from a DEALER/REQ
                continue
            reply = self.handle(frames[-1], time.monotonic())
            if reply is None:
                continue  # lost on purpose (an injected fault)
            # The envelope goes back as it came: [identity, reply] for a DEALER, [identity, b"",
            # reply] for a REQ (whose empty delimiter frame must be returned, or REQ drops the reply).
            if self._reply_delay_s:
                due_ns = time.monotonic_ns() + int(self._reply_delay_s * 1e9)
                self._delayed.append((due_ns, frames[:-1] + [reply]))
            else:
                self.socket.send_multipart(frames[:-1] + [reply])
            self.after_reply()

    def _send_delayed(self, now_ns: int) -> int:
        """Send the held replies that are due; → ns until the next one (or a large number)."""
        while self._delayed and self._delayed[0][0] <= now_ns:
            self.socket.send_multipart(self._delayed.pop(0)[1])
        return self._delayed[0][0] - now_ns if self._delayed else 10**9

    def serve(self) -> None:
        """Serve until stop() or SIGINT/SIGTERM (see install_signal_handlers)."""
        poller = zmq.Poller()
        poller.register(self.socket, zmq.POLLIN)
        self._fd = self.socket.getsockopt(zmq.FD)
        period_ns = int(round(self.emulator.period_s * 1e9))
        deadline_ns = time.monotonic_ns() + period_ns
        self._loop_s = time.monotonic()
        while not self.stop_requested:
            self._own_stall()
            next_due_ns = self._send_delayed(time.monotonic_ns()) if self._delayed else 10**9
            if self.clock == "lockstep":
                # 10 ms: the watchdog's resolution in lockstep (sooner when a delayed reply is due)
                if poller.poll(max(1, min(10, next_due_ns // 1_000_000))):
                    self._serve_pending()
                self._watchdog(time.monotonic())
                continue
            now_ns = time.monotonic_ns()
            remaining_ns = deadline_ns - now_ns
            if remaining_ns > 0:
                # Wait for a request or the next tick, whichever comes first, with µs resolution:
                # select() on the socket's descriptor. ZMQ_FD only signals that the socket's events
                # changed, so EVENTS is checked before every wait and the queue drained after it.
                if self.socket.getsockopt(zmq.EVENTS) & zmq.POLLIN:
                    self._serve_pending()
                else:
                    select.select([self._fd], [], [], min(remaining_ns, next_due_ns) / 1e9)
                continue
            missed = (-remaining_ns) // period_ns  # whole periods already over: skipped, not caught up
            self.skipped_ticks += missed
            deadline_ns += (missed + 1) * period_ns
            self._serve_pending()  # what is queued first: then the watchdog judges the master
            self._watchdog(time.monotonic())
            self.emulator.step()

    def close(self) -> None:
        self.emulator.undo_step_ahead()  # the plant as the last reply left it (its cycle count too)
        self.socket.close(linger=0)
        if self.faults is not None:
            self.faults.close()
