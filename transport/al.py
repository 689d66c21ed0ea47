"""EtherCAT AL state (AL status register 0x0130) and AL status code (register 0x0134): their values
and texts, one place for the links, the master's messages and the telemetry."""

from __future__ import annotations

import functools

INIT, PRE_OP, BOOT, SAFE_OP, OP = 1, 2, 3, 4, 8
ERROR = 0x10  # the error indication bit of the AL status
UNKNOWN = 0  # what a link records for a drive whose state it has not learnt
SAFE_OP_ERROR = SAFE_OP | ERROR  # a slave that left OP with an error
STATE_NAMES = {INIT: "INIT", PRE_OP: "PRE-OP", BOOT: "BOOT", SAFE_OP: "SAFE-OP", OP: "OP"}

# AL status codes (ETG.1000.6 Table 11; the texts as SOEM ethercatprint.c ec_ALstatuscode_list), the
# ones a drive on a DC bus reports; any other code takes pysoem's text.
AL_STATUS_TEXT = {
    0x0000: "No error",
    0x0001: "Unspecified error",
    0x0011: "Invalid requested state change",
    0x0012: "Unknown requested state",
    0x0016: "Invalid mailbox configuration",
    0x0017: "Invalid sync manager configuration",
    0x0018: "No valid inputs available",
    0x0019: "No valid outputs",
    0x001A: "Synchronization error",
    0x001B: "Sync manager watchdog",
    0x001D: "Invalid output configuration",
    0x001E: "Invalid input configuration",
    0x002C: "Fatal sync error",
    0x002D: "No sync error",
    0x0030: "Invalid DC SYNC configuration",
    0x0032: "PLL error",
    0x0034: "DC sync IO error",
    0x0035: "Invalid DC SYNC cycle time",
}


def al_state_name(state: int) -> str:
    """0x14 → "SAFE-OP + ERROR"; 0 → "UNKNOWN" (not read, or the slave did not answer)."""
    if state == UNKNOWN:
        return "UNKNOWN"
    base = STATE_NAMES.get(state & 0x0F, f"state 0x{state & 0x0F:X}")
    return base + (" + ERROR" if state & ERROR else "")


@functools.lru_cache(maxsize=256)
def al_status_text(code: int) -> str:
    if code in AL_STATUS_TEXT:
        return AL_STATUS_TEXT[code]
    try:
        import pysoem
    except ImportError:  # pragma: no cover - pysoem is a dependency
        return "unknown AL status code"
    return str(pysoem.al_status_code_to_string(code))


def record_out_of_op(entries, al_state, al_status_code) -> list[str]:
    """A short working counter's list of [slave, AL status, AL status code], one per slave out of
    OP, into a link's per-drive arrays (every other drive OP, code 0; a malformed entry is skipped;
    an empty list: a full counter, every drive OP) → a description of each recorded."""
    al_state[:] = OP
    al_status_code[:] = 0
    described = []
    for entry in entries or []:
        if not (isinstance(entry, (list, tuple)) and len(entry) == 3 and all(type(v) is int for v in entry)):
            continue
        d, state, code = entry
        if 0 <= d < len(al_state) and 0 <= state <= 0xFF and 0 <= code <= 0xFFFF:
            al_state[d], al_status_code[d] = state, code
            described.append(f"drive {d}: AL state 0x{state:02X}, AL status code 0x{code:04X}")
    return described
