"""The master side of CiA-402: which controlword to send, cycle by cycle, to bring every drive to
Operation enabled (and back down), from the statusword each drive reports.

Pure computation over the transition table the drives use (transport/cia402.py): the cyclic
executive calls controlwords() once per cycle with the latest statuswords and sends what it returns.
"""

from __future__ import annotations

import numpy as np

from transport import cia402
from transport.cia402 import Command, State
from transport.errors import DriveFault


class ResetBudget:
    """The automatic fault resets a run may still make: ``max_fault_resets`` per drive for the
    whole run, of faults whose 0x603F code is in ``resettable_codes``, whether the fault arises
    while the drives are being enabled or mid-run (every enable sequence of the run shares one
    budget, so a fault that recurs after its reset is reset at most that often in all)."""

    def __init__(self, n_drives: int, max_fault_resets: int = 0, resettable_codes=()) -> None:
        self.max_fault_resets = int(max_fault_resets)
        self.resettable_codes = frozenset(int(c) for c in resettable_codes)
        self.used = np.zeros(n_drives, dtype=int)

    def allows(self, drive: int, code: int | None) -> bool:
        return code in self.resettable_codes and self.used[drive] < self.max_fault_resets

    def take(self, drive: int, code: int | None) -> bool:
        """Spend one reset of ``drive`` if the policy allows it; returns whether it did."""
        if not self.allows(drive, code):
            return False
        self.used[drive] += 1
        return True

    @property
    def total(self) -> int:
        return int(self.used.sum())


class EnableSequence:
    """Shutdown → switch on → enable operation on every drive, with fault reset where needed.

    A fault reset needs a rising edge of controlword bit 7, so a faulted drive first gets 0x0000 for
    a cycle, then 0x0080. Which faults may be reset: those of ``stale_faults`` (drives found in
    Fault before this master commanded anything: one reset each), and those whose 0x603F code is in
    ``resettable_codes`` (up to ``max_fault_resets`` per drive; or as ``budget``, shared by the
    run's enable sequences, allows). Any other fault ends the sequence at once (DriveFault naming
    drive, statusword and 0x603F), as does a drive not in Operation enabled within
    ``timeout_cycles``.
    """

    def __init__(
        self,
        n_drives: int,
        timeout_cycles: int = 2000,
        max_fault_resets: int = 0,
        resettable_codes=(),
        stale_faults=(),
        budget: ResetBudget | None = None,
    ):
        self.n = n_drives
        self.timeout_cycles = timeout_cycles
        self.budget = (
            budget if budget is not None else ResetBudget(n_drives, max_fault_resets, resettable_codes)
        )
        self.stale = set(stale_faults)
        self.cycles = 0
        self._last = np.zeros(n_drives, dtype=np.uint16)
        self._resetting = np.zeros(n_drives, dtype=bool)

    @property
    def fault_resets(self) -> np.ndarray:
        """Resets of listed codes per drive (the budget's count: the whole run's when shared)."""
        return self.budget.used

    def _may_reset(self, drive: int, code: int | None) -> bool:
        if drive in self.stale:
            self.stale.discard(drive)  # one reset for what was there before
            return True
        return self.budget.take(drive, code)

    def controlwords(self, statuswords: np.ndarray, error_codes: np.ndarray | None = None) -> np.ndarray:
        """Controlwords for this cycle. Returns them; `done` tells when every drive is enabled."""
        self.cycles += 1
        words = np.empty(self.n, dtype=np.uint16)
        for j in range(self.n):
            status = int(statuswords[j])
            try:
                state = cia402.state_from_statusword(status)
            except ValueError:
                raise DriveFault("statusword matches no CiA-402 state", j, status) from None
            if state == State.FAULT:
                if self._last[j] & 0x80:
                    words[j] = self._last[j]  # keep bit 7 high until the drive leaves Fault
                    continue
                if self._last[j] == 0x0000 and self._resetting[j]:
                    words[j] = cia402.CONTROLWORD_FOR[Command.FAULT_RESET]
                    self._resetting[j] = False
                    continue
                code = None if error_codes is None else int(error_codes[j])
                if not self._may_reset(j, code):
                    raise DriveFault(self._refusal(j, code), j, status, code)
                self._resetting[j] = True
                words[j] = 0x0000  # bit 7 low first: the reset is the rising edge
                continue
            command = cia402.command_towards_operation_enabled(state)
            words[j] = (
                cia402.CONTROLWORD_FOR[Command.ENABLE_OPERATION]
                if command is None
                else cia402.CONTROLWORD_FOR[command]
            )
        if self.cycles > self.timeout_cycles and not self.done(statuswords):
            stuck = [j for j in range(self.n) if not _enabled(int(statuswords[j]))][0]
            code = None if error_codes is None else int(error_codes[stuck])
            raise DriveFault(
                f"drive did not reach Operation enabled within {self.timeout_cycles} cycles",
                stuck,
                int(statuswords[stuck]),
                code,
            )
        self._last = words
        return words

    def _refusal(self, drive: int, code: int | None) -> str:
        budget = self.budget
        if code in budget.resettable_codes:  # listed, but the run's resets of this drive are spent
            return (
                f"drive in Fault during the enable sequence after {int(budget.used[drive])} resets of "
                f"this drive in the run (limit [faults].max_fault_resets = {budget.max_fault_resets}): "
                "the fault recurs; clear its cause (see the error code)"
            )
        return (
            "drive in Fault during the enable sequence; clear the cause (see the error code), or list "
            "the code in [faults].resettable_codes to let the master reset it"
        )

    @staticmethod
    def done(statuswords: np.ndarray) -> bool:
        return all(_enabled(int(s)) for s in statuswords)


def _enabled(statusword: int) -> bool:
    mask, value = cia402.STATUSWORD_PATTERN[State.OPERATION_ENABLED]
    return statusword & mask == value


def reset_refusal(statuswords: np.ndarray, error_codes: np.ndarray, budget: ResetBudget) -> str | None:
    """Mid-run: None when every drive that left Operation enabled is in Fault (or its reaction)
    with a code ``budget`` still allows to reset, so the master may react, reset and resume; else
    why not, to add to the fault's message ("" when the policy does not list the fault at all)."""
    spent = []
    for j, status in enumerate(statuswords):
        if _enabled(int(status)):
            continue
        try:
            state = cia402.state_from_statusword(int(status))
        except ValueError:
            return ""
        code = int(error_codes[j])
        if state not in (State.FAULT, State.FAULT_REACTION_ACTIVE) or code not in budget.resettable_codes:
            return ""
        if not budget.allows(j, code):
            spent.append(j)
    if spent:
        return (
            f"not reset: drive {spent[0]} was reset {int(budget.used[spent[0]])} times in this run "
            f"(limit [faults].max_fault_resets = {budget.max_fault_resets})"
        )
    return None


def check_enabled(statuswords: np.ndarray, error_codes: np.ndarray) -> None:
    """Raise DriveFault if any drive left Operation enabled (fault, quick stop, disable) mid-run."""
    for j, status in enumerate(statuswords):
        if not _enabled(int(status)):
            try:
                state = cia402.state_from_statusword(int(status)).name.replace("_", " ").lower()
            except ValueError:
                state = "an unknown state"
            raise DriveFault(
                f"drive left Operation enabled (now {state})", j, int(status), int(error_codes[j])
            )


SHUTDOWN = cia402.CONTROLWORD_FOR[Command.SHUTDOWN]  # → Ready to switch on: torque off, brake on
QUICK_STOP = cia402.CONTROLWORD_FOR[Command.QUICK_STOP]
DISABLE_VOLTAGE = cia402.CONTROLWORD_FOR[Command.DISABLE_VOLTAGE]
