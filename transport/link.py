"""The one interface every link to the drives offers, so the cyclic executive does not know which
it drives: ZeroMQ to the emulator (transport/zmq_link.py) or pysoem to an EtherCAT bus
(transport/ethercat_link.py, real drives or emulated ESCs on a veth pair)."""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Link(Protocol):
    n_drives: int
    drive_names: list[str]
    pipelined: bool  # offers send()/receive() halves (else only the blocking exchange())

    @property
    def is_open(self) -> bool:
        """Opened and not yet closed (close() is safe to call again either way)."""

    answer_timeout_s: float  # how long receive()/exchange() wait for a cycle's answer (settable)
    # Per drive, updated in place by every receive()/exchange() (answered or not), without a frame
    # of its own in the cycle: the EtherCAT AL status (register 0x0130: 1 INIT, 2 PRE-OP, 4 SAFE-OP,
    # 8 OP, | 0x10 error; 0 = not known, transport/al.py) and AL status code (0x0134). An answer
    # with a full working counter means every drive is in OP (8, code 0); a short one names the
    # drives out of OP; no answer leaves the last known values.
    al_state: np.ndarray  # uint8, n_drives
    al_status_code: np.ndarray  # uint16, n_drives

    def open(self) -> None:
        """Connect and bring the bus to cyclic operation (EtherCAT: up to OP)."""

    def read_parameter(self, drive: int, index: int, subindex: int = 0) -> int:
        """Acyclic (SDO) read; raises transport.errors.SdoAbort with the drive's abort code."""

    def write_parameter(self, drive: int, index: int, subindex: int, value: int) -> None:
        """Acyclic (SDO) write; raises SdoAbort."""

    def exchange(self, rx: np.ndarray) -> np.ndarray:
        """One cycle: send n RxPDO records, return n TxPDO records.

        Raises ``FrameMissed`` when this cycle's answer did not come (no frame, too late, or a short
        working counter): the link stays usable and the next cycle may succeed. Raises ``LinkLost``
        when the peer is gone for good. Both are ``LinkError``."""

    def send(self, rx: np.ndarray) -> None:
        """exchange() in two halves, for a pipelined cycle: send the outputs now ..."""

    def receive(self) -> np.ndarray:
        """... and take the inputs that answer them later (at the start of the next cycle)."""

    def close(self) -> None:
        """Leave the bus in a safe state (EtherCAT: INIT) and release it."""
