"""The controller's link to the drive emulator over ZeroMQ (DEALER) + msgpack.

DEALER rather than REQ: a request that times out does not wedge the socket, and every reply carries
the cycle number (or sequence number) of its request, so a late reply is recognised and dropped.
"""

from __future__ import annotations

import time

import numpy as np
import zmq

from transport import al, messages, pdo
from transport.errors import FrameMissed, LinkError, LinkLost, SdoAbort

PEER_CHECK_MS = 20  # while waiting, how often a dead peer process is looked for


class ZmqLink:
    pipelined = True  # send() and receive() are separate halves

    def __init__(
        self,
        endpoint: str,
        timeout_s: float = 2.0,
        context: zmq.Context | None = None,
        *,
        pdo_timeout_s: float | None = None,
        peer_alive=None,
    ):
        """``timeout_s``: for hello and SDO answers. ``pdo_timeout_s`` (default timeout_s; the
        ``answer_timeout_s`` property): how long receive() waits for a cycle's answer; later it
        raises FrameMissed (and drops the late answer when it comes). ``peer_alive``: a callable, false once the emulator process
        is gone; checked while waiting, so a dead peer is LinkLost within ~20 ms, not a timeout."""
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        if pdo_timeout_s is not None and not pdo_timeout_s >= 0:
            raise ValueError(f"pdo_timeout_s must be >= 0, got {pdo_timeout_s}")
        self.endpoint = endpoint
        self.timeout_ms = int(timeout_s * 1000)
        self.pdo_timeout_ns = int((timeout_s if pdo_timeout_s is None else pdo_timeout_s) * 1e9)
        self.peer_alive = peer_alive
        self.context = context or zmq.Context.instance()
        self.socket: zmq.Socket | None = None
        self.cycle = 0
        self.seq = 0
        self.n_drives = 0
        self.drive_names: list[str] = []
        self.info: dict = {}
        self.stale_replies = 0
        # per drive, AL status and AL status code as the last reply says (transport/link.py)
        self.al_state = np.zeros(0, dtype=np.uint8)
        self.al_status_code = np.zeros(0, dtype=np.uint16)
        self._al_all_op = False

    @property
    def is_open(self) -> bool:
        return self.socket is not None

    @property
    def answer_timeout_s(self) -> float:
        return self.pdo_timeout_ns / 1e9

    @answer_timeout_s.setter
    def answer_timeout_s(self, seconds: float) -> None:
        self.pdo_timeout_ns = int(seconds * 1e9)

    def open(self) -> None:
        socket = self.context.socket(zmq.DEALER)
        socket.setsockopt(zmq.LINGER, 0)
        socket.connect(self.endpoint)
        self.socket = socket
        self.info = self._request({"type": "hello"}, lambda reply: reply.get("type") == "hello")
        if self.info.get("protocol") != messages.PROTOCOL_VERSION:
            raise LinkError(
                f"{self.endpoint}: emulator speaks protocol {self.info.get('protocol')}, "
                f"this link {messages.PROTOCOL_VERSION}; update one side"
            )
        self.n_drives = int(self.info["n_drives"])
        self.drive_names = list(self.info["drive_names"])
        # lockstep: does a reply carry the inputs after the step its outputs make, or before (as an ESC)
        self.lockstep_answer = str(self.info.get("lockstep_answer", "after_step"))
        self.cycle = 0
        self.al_state = np.zeros(self.n_drives, dtype=np.uint8)  # not known before process data
        self.al_status_code = np.zeros(self.n_drives, dtype=np.uint16)
        self._al_all_op = False  # al_state says OP for every drive, codes 0

    def _request(self, message: dict, matches) -> dict:
        self._send(message)
        return self._reply(message["type"], matches)

    def _send(self, message: dict) -> None:
        if self.socket is None:
            raise LinkError("link is not open: call open() first")
        self.socket.send(messages.pack(message))

    def _poll(self, deadline_ns: int) -> bool:
        """Wait for a message until deadline_ns (monotonic); LinkLost as soon as the peer is dead."""
        while True:
            remaining_ms = max(0, (deadline_ns - time.monotonic_ns()) // 1_000_000)
            if self.peer_alive is not None:
                remaining_ms = min(remaining_ms, PEER_CHECK_MS)
            assert self.socket is not None, "link is not open"
            if self.socket.poll(remaining_ms):
                return True
            if self.peer_alive is not None and not self.peer_alive():
                raise LinkLost(f"{self.endpoint}: the emulator process is gone")
            if time.monotonic_ns() >= deadline_ns:
                return False

    def _reply(self, kind: str, matches, deadline_ns: int | None = None) -> dict:
        """The reply that ``matches``; earlier replies (to requests that timed out) are dropped."""
        if deadline_ns is None:
            deadline_ns = time.monotonic_ns() + self.timeout_ms * 1_000_000
        while True:
            if not self._poll(deadline_ns):
                if kind == "pdo":
                    raise FrameMissed(f"{self.endpoint}: cycle {self.cycle}: no answer in time")
                raise LinkError(
                    f"{self.endpoint}: no answer to {kind} within "
                    f"{self.timeout_ms} ms; is the emulator running (hil emulate)?"
                )
            try:
                reply = messages.unpack(self.socket.recv())  # type: ignore[union-attr]
            except messages.MessageError as error:
                raise LinkError(f"{self.endpoint}: malformed reply to {kind}: {error}") from None
            if reply.get("type") == "error":
                raise LinkError(f"{self.endpoint}: emulator refused {kind}: {reply.get('error')}")
            if matches(reply):
                return reply
            self.stale_replies += 1  # an answer to an earlier request that had timed out

    def _sdo(self, message: dict) -> dict:
        self.seq += 1
        message["seq"] = seq = self.seq
        reply = self._request(message, lambda r: r.get("type") == message["type"] and r.get("seq") == seq)
        if not reply.get("ok"):
            raise SdoAbort(
                int(reply.get("abort", 0x08000000)),
                message["index"],
                message["sub"],
                message["drive"],
                detail=str(reply.get("detail", "")),
            )
        return reply

    def read_parameter(self, drive: int, index: int, subindex: int = 0):
        return self._sdo({"type": "sdo_read", "drive": drive, "index": index, "sub": subindex})["value"]

    def write_parameter(self, drive: int, index: int, subindex: int, value: int) -> None:
        self._sdo({"type": "sdo_write", "drive": drive, "index": index, "sub": subindex, "value": int(value)})

    def exchange(self, rx: np.ndarray) -> np.ndarray:
        self.send(rx)
        return self.receive()

    def send(self, rx: np.ndarray) -> None:
        """The first half of a cycle: send the outputs; receive() returns the answer."""
        self.cycle += 1
        self._send({"type": "pdo", "cycle": self.cycle, "rx": rx.tobytes()})

    def receive(self) -> np.ndarray:
        """The inputs answering the last send() (replies to earlier cycles are dropped)."""
        cycle = self.cycle
        reply = self._reply(
            "pdo",
            lambda r: r.get("type") == "pdo" and r.get("cycle") == cycle,
            time.monotonic_ns() + self.pdo_timeout_ns,
        )
        # No reply (FrameMissed above): the master does not know, the last known states stand.
        # A full working counter: every drive exchanged process data, so every one is in OP (an
        # LRW counts +3 per slave in OP; a SAFE-OP slave does not take outputs). A short one comes
        # with "al": [slave, AL status, AL status code] of each slave out of OP.
        wkc, expected = reply.get("wkc"), 3 * self.n_drives
        short = isinstance(wkc, int) and wkc != expected
        if short:
            self._al_all_op = False
            states = al.record_out_of_op(reply.get("al"), self.al_state, self.al_status_code)
            raise FrameMissed(
                f"{self.endpoint}: cycle {cycle}: working counter {wkc}, expected {expected}"
                + (f" ({'; '.join(states)})" if states else ""),
                working_counter=wkc,
                expected=expected,
            )
        if not self._al_all_op:  # the arrays are rewritten only when they change
            al.record_out_of_op([], self.al_state, self.al_status_code)
            self._al_all_op = True
        try:
            return pdo.parse_image(reply["tx"], pdo.TXPDO, self.n_drives)
        except (KeyError, ValueError) as error:
            raise LinkError(f"{self.endpoint}: malformed process data reply: {error}") from None

    def emulator_request(self, message: dict) -> dict:
        """Emulator-only requests (set_payload, stats): not part of a drive's interface."""
        self.seq += 1
        message["seq"] = seq = self.seq
        return self._request(message, lambda r: r.get("type") == message["type"] and r.get("seq") == seq)

    def close(self) -> None:
        if self.socket is not None:
            self.socket.close(linger=0)
            self.socket = None
