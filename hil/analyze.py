"""`hil analyze LOG`: the timing and tracking summary of one cycle log.

Timing (hil/stats.py definitions): lateness = wake − deadline, cycle time = wake → end of the
cycle's work (read + compute + write + log copies), overrun = the work ended after the next
deadline, skipped = grid ticks skipped. p50/p99/p99.9/max, overruns count and %, skipped ticks,
the read/compute/write split, and a log-count text histogram.

Tracking: per joint RMSE, mean |e| and max |e| of e = q_d − q in degrees over the curve phase
(records whose ``cycle`` lies in the header's [curve_start_index, curve_end_index), the same window
as ``hil run``), plus the peak commanded torque and disturbance estimate.

A lockstep log has no deadlines (lateness 0, no overruns): its timing is the loop's profile.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hil.cyclelog import CycleLog, CycleLogError, read_cycle_log, show_value
from hil.stats import format_timing_summary, percentiles, text_histogram, timing_summary
from hil.timeline import fault_timeline, format_timeline, recoveries

MAX_PERIOD_S = 1.0


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# The metadata keys analyze reads, each with its check and what it must be. The runner writes them;
# a log from elsewhere may lack any of them, but one that has them wrong is refused, not guessed at.
_METADATA_CHECKS = {
    "period_s": (
        lambda v, n: _number(v) and 0 < v <= MAX_PERIOD_S,
        f"a number of seconds in (0, {MAX_PERIOD_S:g}]",
    ),
    "payload_kg": (lambda v, n: _number(v), "a finite number"),
    "controller": (lambda v, n: isinstance(v, str), "a string"),
    "model": (lambda v, n: isinstance(v, str), "a string"),
    "clock": (lambda v, n: isinstance(v, str), "a string"),
    "joints": (
        lambda v, n: isinstance(v, list) and len(v) == n and all(isinstance(s, str) for s in v),
        "a list of one name per joint",
    ),
    "curve_start_index": (lambda v, n: _is_int(v), "an integer"),
    "curve_end_index": (lambda v, n: _is_int(v), "an integer"),
}


def check_metadata(log: CycleLog) -> None:
    """Refuse (CycleLogError naming the file, key, value and what it must be) metadata that analyze
    and the plots would misread; absent keys (and None) are fine."""
    for key, (ok, expected) in _METADATA_CHECKS.items():
        value = log.metadata.get(key)
        if value is not None and not ok(value, log.n_joints):
            raise CycleLogError(f"{log.path}: metadata {key} = {show_value(value)}; expected {expected}")


def log_clock(log: CycleLog) -> str:
    """ "realtime" or "lockstep": the header's clock if written, else what the timing fields say."""
    clock = log.metadata.get("clock")
    if clock in ("realtime", "lockstep"):
        return clock
    if len(log) and (
        np.any(log["lateness_ns"] != 0) or np.any(log["skipped"] != 0) or np.any(log["overrun"] != 0)
    ):
        return "realtime"
    return "lockstep"


def period_ns(log: CycleLog) -> int:
    period_s = log.metadata.get("period_s")  # checked by check_metadata; None = absent
    return int(round((0.001 if period_s is None else period_s) * 1e9))


def curve_window(log: CycleLog) -> np.ndarray:
    """Boolean mask of the records in the curve phase (by cycle index, so skipped ticks in a
    real-time log do not shift the window). No window in the header: every record."""
    return curve_window_and_cover(log)[0]


def curve_window_and_cover(log: CycleLog) -> tuple[np.ndarray, str]:
    """:func:`curve_window` and what it covers. After a mid-run fault reset the run resumed on the
    curve run again (hil/runner.py): the window is then the curve's length of ticks before the
    log's last one, if they all follow the last resume; else the header's window up to the fault."""
    cycle = log["cycle"]
    start = log.metadata.get("curve_start_index")
    end = log.metadata.get("curve_end_index")
    resumed = [r["resumed"] for r in recoveries(log)]
    if resumed and isinstance(start, int) and isinstance(end, int) and 0 <= start < end:
        last = int(cycle[-1])
        if resumed[-1] is not None and last - (end - start) >= int(cycle[resumed[-1]]):
            mask = (cycle >= last - (end - start)) & (cycle < last)
            return mask, f"the curve run again after fault reset {len(resumed)}"
        fault = fault_timeline(log)["detected_cycle"]
        stop = end if fault is None else min(end, fault)
        return (cycle >= start) & (cycle < stop), "the curve up to the first fault"
    mask = np.ones(len(log), dtype=bool)
    if isinstance(start, int) and start >= 0:
        mask &= cycle >= start
    if isinstance(end, int) and end >= 0:
        mask &= cycle < end
    if not mask.any():
        mask[:] = True
    return mask, "the curve"


def tracking_summary(log: CycleLog) -> dict:
    """Per-joint tracking errors (deg) over the curve window, peak |τ| (N·m) and |d̂| (rad/s²)."""
    if len(log) == 0:
        n = log.n_joints
        nan = [math.nan] * n
        return {
            "records": 0,
            "rmse_deg": nan,
            "mean_abs_deg": nan,
            "max_abs_deg": nan,
            "mean_rmse_deg": math.nan,
            "max_abs_tau_nm": nan,
            "max_abs_d_hat": nan,
            "window": [None, None],
            "covers": "the curve",
        }
    mask, covers = curve_window_and_cover(log)
    error = np.rad2deg(log["q_d"][mask] - log["q"][mask])
    rmse = np.sqrt(np.mean(error**2, axis=0))
    cycles = log["cycle"][mask]
    return {
        "records": int(mask.sum()),
        "window": [int(cycles[0]), int(cycles[-1])],
        "covers": covers,
        "rmse_deg": rmse.tolist(),
        "mean_abs_deg": np.mean(np.abs(error), axis=0).tolist(),
        "max_abs_deg": np.max(np.abs(error), axis=0).tolist(),
        "mean_rmse_deg": float(np.mean(rmse)),
        "max_abs_tau_nm": np.max(np.abs(log["tau_cmd"][mask]), axis=0).tolist(),
        "max_abs_d_hat": np.max(np.abs(log["d_hat"][mask]), axis=0).tolist(),
    }


def timing(log: CycleLog) -> dict:
    """timing_summary of the log plus the clock and the read/compute/write split (µs)."""
    summary = timing_summary(
        log["lateness_ns"], log["cycle_ns"], log["overrun"], log["skipped"], period_ns(log)
    )
    summary["clock"] = log_clock(log)
    summary["parts_us"] = {
        name: percentiles(log[f"{name}_ns"] / 1e3) for name in ("read", "compute", "write")
    }
    return summary


def analyze(path: str | Path, injected: list[dict] | None = None) -> tuple[dict, CycleLog]:
    """The whole summary of a log file (JSON-ready except NaN, see :func:`json_safe`); ``injected``:
    the emulator's record of the faults it injected, laid beside the master's timeline."""
    log = read_cycle_log(path)
    check_metadata(log)
    meta = log.metadata
    result = {
        "log": str(path),
        "controller": meta.get("controller"),
        "payload_kg": meta.get("payload_kg"),
        "model": meta.get("model"),
        "joints": meta.get("joints"),
        "records": len(log),
        "dropped": log.dropped,
        "complete": log.complete,
        "truncated": log.truncated,
    }
    with np.errstate(all="ignore"):  # a hostile log's inf/NaN give inf/NaN figures, not warnings
        result["timing"] = timing(log)
        result["tracking"] = tracking_summary(log)
        result["faults"] = fault_timeline(log, injected)
    return result, log


def json_safe(value):
    """NaN/inf → None, numpy scalars → Python numbers, recursively (strict JSON)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def format_report(result: dict, log: CycleLog) -> str:
    t = result["timing"]
    tr = result["tracking"]
    head = (
        f"{result['log']}: {result['records']} cycles, controller {result['controller']}, "
        f"payload {result['payload_kg']} kg, model {result['model']}, clock {t['clock']}"
    )
    lines = [head]
    if result["dropped"]:
        lines.append(f"warning: {result['dropped']} records were dropped by the log writer")
    if result["truncated"] or not result["complete"]:
        lines.append("warning: the log is incomplete (no footer or a torn last chunk)")
    lines += [
        "",
        "timing"
        + (
            ""
            if t["clock"] == "realtime"
            else " (lockstep: no deadlines, so no lateness or overruns; the cycle times profile the loop)"
        ),
        format_timing_summary(t),
    ]
    parts = t["parts_us"]
    lines.append(
        f"{'  read':<12}"
        + "".join(f"{parts['read'][c]:>10.1f}" for c in ("p50", "p99", "p999", "max", "mean"))
    )
    lines.append(
        f"{'  compute':<12}"
        + "".join(f"{parts['compute'][c]:>10.1f}" for c in ("p50", "p99", "p999", "max", "mean"))
    )
    lines.append(
        f"{'  write':<12}"
        + "".join(f"{parts['write'][c]:>10.1f}" for c in ("p50", "p99", "p999", "max", "mean"))
    )
    if t["clock"] == "realtime":
        lines += ["", "wake lateness (µs), log-count histogram:", text_histogram(log["lateness_ns"] / 1e3)]
    lines += ["", "cycle time (µs), log-count histogram:", text_histogram(log["cycle_ns"] / 1e3)]
    n = len(tr["rmse_deg"])
    joints = result.get("joints") or [f"joint {j + 1}" for j in range(n)]
    window = tr["window"]
    lines += [
        "",
        f"tracking error q_d − q over {tr.get('covers', 'the curve')} (cycles {window[0]}..{window[1]}, "
        f"{tr['records']} records):",
        f"{'':<13}" + "".join(f"{str(name)[:10]:>11}" for name in joints) + f"{'mean':>11}",
    ]
    for label, key, fmt in (
        ("RMSE deg", "rmse_deg", "11.5f"),
        ("mean|e| deg", "mean_abs_deg", "11.5f"),
        ("max|e| deg", "max_abs_deg", "11.5f"),
        ("max|τ| N·m", "max_abs_tau_nm", "11.2f"),
        ("max|d̂| rad/s²", "max_abs_d_hat", "11.3f"),
    ):
        values = tr[key]
        with np.errstate(all="ignore"):  # 1e308 + 1e308 is inf, not a warning
            mean = float(np.mean(values)) if values else math.nan
        lines.append(f"{label:<13}" + "".join(format(v, fmt) for v in values) + format(mean, fmt))
    if "faults" in result:
        lines += ["", format_timeline(result["faults"])]
    return "\n".join(lines)
