"""The fault timeline of one run, from its cycle log: what the master saw and did, cycle by cycle.

The master's view needs nothing but the log, which has every cycle's statuswords, error codes,
controlwords and missed-frame counts: the first cycle a fault shows (a drive leaving Operation
enabled, with its 0x603F code; or frames missing), the reaction cycles that followed (quick stop,
disable voltage) and each drive's final state. The emulator's record of what it injected (ground
truth, the far side of the wall) is laid beside it when given: injected at cycle i, detected at
cycle d, latency d − i cycles.
"""

from __future__ import annotations

import numpy as np

from hil.cyclelog import CycleLog
from transport import cia402
from transport.errors import error_text

QUICK_STOP = cia402.CONTROLWORD_FOR[cia402.Command.QUICK_STOP]
DISABLE_VOLTAGE = cia402.CONTROLWORD_FOR[cia402.Command.DISABLE_VOLTAGE]
FAULT_RESET_BIT = 0x0080  # controlword bit 7: its rising edge resets a fault


def _runs(mask) -> list[tuple[int, int]]:
    """[start, end) row ranges where ``mask`` (1-D, bool) holds."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], np.asarray(mask, dtype=np.int8), [0]))))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist()))


def _left_enabled(log: CycleLog) -> np.ndarray:
    mask, value = cia402.STATUSWORD_PATTERN[cia402.State.OPERATION_ENABLED]
    return np.asarray((log["statusword"] & mask) != value)


def recoveries(log: CycleLog) -> list[dict]:
    """The mid-run fault resets in the log: each ``{"reset": row, "resumed": row or None}``, the
    first row whose controlword resets a fault, and the row after the first one after it with
    every drive in Operation enabled again (the loop's first cycle; None if it never resumed).
    The enable at start-up is not logged, so every reset in a log is a mid-run one."""
    if not len(log):
        return []
    all_enabled = np.asarray(~_left_enabled(log).any(axis=1))
    out = []
    for start, _ in _runs((log["controlword"] & FAULT_RESET_BIT).any(axis=1)):
        after = np.flatnonzero(all_enabled[start:])
        resumed = start + int(after[0]) + 1 if len(after) else None
        out.append(
            {"reset": start, "resumed": resumed if resumed is not None and resumed < len(log) else None}
        )
    return out


def read_injected(fault_log) -> list[dict]:
    """The emulator's inject events from its fault log (JSON lines), their cycles on the master's
    axis when the runner noted where its loop began (lockstep); else without a cycle."""
    import json
    from pathlib import Path

    path = Path(fault_log)
    if not path.is_file():
        return []
    records = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue  # a line torn by a kill
        if isinstance(record, dict):
            records.append(record)
    master = next((r for r in records if r.get("event") == "master"), {})
    first = master.get("first_loop_link_cycle")
    # the loop's first link cycle: only a lockstep clock puts injection and log on one cycle axis
    first_cycle: int | None = first if master.get("clock") == "lockstep" and isinstance(first, int) else None
    out = []
    for record in records:
        if record.get("event") != "inject" or record.get("phase") == "warning":
            continue
        cycle = record.get("cycle")
        out.append(
            {
                "cycle": cycle - first_cycle if first_cycle is not None and isinstance(cycle, int) else None,
                "what": str(record.get("what", record.get("spec", "?"))),
            }
        )
    return out


def _state_name(statusword: int) -> str:
    try:
        return cia402.state_from_statusword(statusword).name.replace("_", " ").lower()
    except ValueError:
        return f"unknown (0x{statusword:04X})"


def fault_timeline(log: CycleLog, injected: list[dict] | None = None) -> dict:
    """``{"events": [...], "final_states": [...], "detected_cycle", "reaction_cycles"}``; each event
    ``{"cycle", "kind", "what"}``, kinds: injected, frames_missed, drive_fault, reaction, reset,
    resumed (a bounded automatic fault reset mid-run)."""
    events: list[dict] = []
    out: dict = {"events": events, "final_states": [], "detected_cycle": None, "reaction_cycles": 0}
    if not len(log):
        return out
    cycles = log["cycle"]
    status = log["statusword"]
    left = _left_enabled(log)
    names = log.records.dtype.names or ()
    missed = log["frames_missed"] if "frames_missed" in names else np.zeros(len(log), int)
    for item in injected or ():
        events.append({"cycle": item.get("cycle"), "kind": "injected", "what": str(item.get("what", item))})
    for i in np.flatnonzero(missed == 1):  # each run of held cycles starts at a count of 1
        after = np.flatnonzero(missed[i:] == 0)
        end = i + int(after[0]) if len(after) else len(missed)
        length = int(missed[i:end].max())
        events.append(
            {"cycle": int(cycles[i]), "kind": "frames_missed", "what": f"{length} cycle(s) without an answer"}
        )
    # each time a drive leaves Operation enabled while every drive was in it (a fault after a
    # resume is a new one; the reaction and the re-enable are not)
    onsets = [start for start, _ in _runs(left.any(axis=1))]
    if onsets:
        out["detected_cycle"] = int(cycles[onsets[0]])
    for first in onsets:
        for j in np.flatnonzero(left[first]):
            code = int(log["error_code"][first, j])
            events.append(
                {
                    "cycle": int(cycles[first]),
                    "kind": "drive_fault",
                    "what": f"drive {j} {_state_name(int(status[first, j]))}, error code 0x{code:04X} "
                    f"({error_text(code)})",
                }
            )
    words = log["controlword"]
    for word, name in ((QUICK_STOP, "quick stop"), (DISABLE_VOLTAGE, "disable voltage")):
        for start, end in _runs((words == word).all(axis=1)):
            out["reaction_cycles"] += end - start
            events.append(
                {
                    "cycle": int(cycles[start]),
                    "kind": "reaction",
                    "what": f"{name} to every drive ({end - start} cycles)",
                }
            )
    for recovery in recoveries(log):
        row = recovery["reset"]
        for j in np.flatnonzero(words[row] & FAULT_RESET_BIT):
            code = int(log["error_code"][max(row - 1, 0), j])  # the row's answer has it cleared
            events.append(
                {
                    "cycle": int(cycles[row]),
                    "kind": "reset",
                    "what": f"fault reset of drive {j}, error code 0x{code:04X} ({error_text(code)})",
                }
            )
        if recovery["resumed"] is not None:
            events.append(
                {
                    "cycle": int(cycles[recovery["resumed"]]),
                    "kind": "resumed",
                    "what": "every drive in Operation enabled again; the loop resumed",
                }
            )
    out["final_states"] = [
        {"drive": j, "state": _state_name(int(s)), "error_code": int(e)}
        for j, (s, e) in enumerate(zip(status[-1], log["error_code"][-1]))
    ]
    if injected and out["detected_cycle"] is not None:
        first_injected = min(
            (e["cycle"] for e in events if e["kind"] == "injected" and e["cycle"] is not None), default=None
        )
        if first_injected is not None:
            out["latency_cycles"] = out["detected_cycle"] - int(first_injected)
    events.sort(key=lambda e: e["cycle"] if e["cycle"] is not None else -1)
    return out


def format_timeline(timeline: dict) -> str:
    if not timeline["events"]:
        return "faults: none (every drive in Operation enabled, every frame answered)"
    lines = ["fault timeline (cycle: event)"]
    for event in timeline["events"]:
        cycle = "?" if event["cycle"] is None else event["cycle"]
        lines.append(f"  {cycle:>8}: {event['kind']:<13} {event['what']}")
    if "latency_cycles" in timeline:
        lines.append(f"  detected {timeline['latency_cycles']} cycle(s) after the injection")
    finals = ", ".join(f"{s['drive']}: {s['state']}" for s in timeline["final_states"])
    lines.append(f"  final drive states: {finals}")
    return "\n".join(lines)
