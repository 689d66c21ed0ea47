"""hil bench: the documented JSON keys with numbers (figures printed, never asserted: the machine is
shared), the cyclictest histogram parser, and the EtherCAT LRW bench (root)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.bench import HIST_MAX_US, parse_cyclictest_histogram

REPO = Path(__file__).resolve().parent.parent
STAT_KEYS = {"p50", "p99", "p999", "max"}


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)


def test_cyclictest_histogram_percentiles():
    # 1 µs bins: 10 samples at 5 µs, 80 at 6 µs, 9 at 7 µs, one overflow (max 25000 µs)
    rows = [f"{b:06d} {c:06d}" for b, c in ((4, 0), (5, 10), (6, 80), (7, 9), (8, 0))]
    text = "\n".join(
        [
            "# Histogram",
            *rows,
            "# Total: 000000100",
            "# Min Latencies: 00005",
            "# Avg Latencies: 00006",
            "# Max Latencies: 25000",
            "# Histogram Overflows: 00001",
            "# Histogram Overflow at cycle number:",
            "# Thread 0: 00042",
        ]
    )
    r = parse_cyclictest_histogram(text)
    samples = np.array([5] * 10 + [6] * 80 + [7] * 9 + [HIST_MAX_US], dtype=float)
    assert r["count"] == 100 and r["overflows"] == 1 and r["min"] == 5 and r["max"] == 25000
    for key, p in (("p50", 50), ("p99", 99), ("p999", 99.9)):
        assert r[key] == pytest.approx(np.percentile(samples, p))
    assert parse_cyclictest_histogram("no histogram here") is None


def test_hil_bench_json_has_the_documented_keys():
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "bench", "--seconds", "2", "--lockstep-seconds", "0.5", "--json"],
        capture_output=True,
        text=True,
        timeout=600,  # seven emulator processes start in it; minutes on a loaded 2-core machine
        cwd=REPO,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout)
    live = r["realtime_live"]  # the same run with the live feed and a subscribed client beside it
    assert set(live["lateness_us"]) == STAT_KEYS and all(map(_number, live["lateness_us"].values()))
    # figures, not goals: a slow machine runs fewer cycles of the 2 s (the rest are skipped ticks)
    assert live["cycles"] > 100 and live["client_messages"] > 100
    assert live["client_messages_by_topic"].get("/hil/joints", 0) > 10
    assert _number(live["lateness_p99_ratio"]) or live["lateness_p99_ratio"] is None
    assert {"realtime", "cyclictest", "lockstep_x_realtime", "controller_step_us", "parts_us"} <= set(r)
    rt = r["realtime"]
    assert set(rt["lateness_us"]) == STAT_KEYS and set(rt["cycle_us"]) == STAT_KEYS
    assert all(_number(v) for v in [*rt["lateness_us"].values(), *rt["cycle_us"].values()])
    assert _number(rt["overrun_fraction"]) and 0 <= rt["overrun_fraction"] <= 1
    assert isinstance(rt["skipped"], int) and rt["skipped"] >= 0 and rt["cycles"] > 100
    assert rt["cycles"] + rt["skipped"] >= 1500  # the 2 s grid is covered, run or skipped
    if r["cyclictest"] is not None:  # null when rt-tests is not installed
        assert set(r["cyclictest"]) == STAT_KEYS and all(_number(v) for v in r["cyclictest"].values())
    else:
        assert "cyclictest" in r["cyclictest_note"]
    assert set(r["lockstep_x_realtime"]) == {"inprocess", "zmq", "shm", "shm_no_spin", "shm_before_step"}
    assert r["plant_torque_step"] == "compiled"  # the pinned pybullet's symbol table has the handle
    assert set(r["floors_us"]) == {"pinocchio_crba_rnea", "pybullet_step_read", "zmq_echo", "shm_echo"}
    assert all(_number(st["p50"]) and st["p50"] > 0 for st in r["floors_us"].values())
    ratio_keys = ("controller_step_ppc_stdo", "emulator_step", "shm_exchange", "lockstep_cycle_shm")
    for key in (*ratio_keys, "lockstep_cycle_shm_before_step"):
        assert _number(r["ratios"][key]) and r["ratios"][key] > 0, key
    assert all(_number(v) and v > 0 for v in r["lockstep_x_realtime"].values())
    assert set(r["controller_step_us"]) == {"p50", "p99"} and all(
        map(_number, r["controller_step_us"].values())
    )
    parts = r["parts_us"]
    assert set(parts["controller_step"]) == {"idc", "idc_ndo", "ppc_stdo"}
    for key in (
        "plant_step",
        "emulator_step",
        "emulator_step_in_loop",
        "zmq_echo",
        "zmq_exchange",
        "zmq_exchange_paced",
        "zmq_lockstep_exchange",
        "shm_exchange",
        "shm_lockstep_exchange",
        "shm_lockstep_exchange_before_step",
        "loop_read",
        "loop_compute",
        "loop_log",
    ):
        assert all(_number(parts[key][k]) for k in ("p50", "p99")), key
    print(
        "\n"
        + json.dumps(
            {k: r[k] for k in ("realtime", "cyclictest", "lockstep_x_realtime", "controller_step_us")},
            indent=1,
        )[:3000]
    )


@pytest.mark.root
@pytest.mark.skipif(os.geteuid() != 0, reason="needs root for the veth pair and raw sockets")
def test_hil_bench_ethercat_reports_the_lrw_round_trip():
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "bench", "--transport", "ethercat", "--seconds", "1", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    e = json.loads(out.stdout)["ethercat"]
    # paced at 1 kHz; a slow machine completes fewer (414 of 1000 seen on the CI machine)
    # and a loaded one loses the odd reply past SOEM's 2 ms (5 of 906 seen): counted, not fatal
    assert e["n_drives"] == 6 and e["cycles"] > 100 and 0 <= e["wkc_errors"] < e["cycles"] // 10
    assert all(_number(e[k]) for k in ("rtt_p50_us", "rtt_p99_us", "rtt_max_us"))
    assert isinstance(e["overruns"], int)
    print(
        f"\nLRW 6 drives: p50 {e['rtt_p50_us']:.0f} µs, p99 {e['rtt_p99_us']:.0f} µs, overruns {e['overruns']}"
    )
