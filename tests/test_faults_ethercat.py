"""The fault matrix over EtherCAT: unmodified pysoem (`hil run --transport ethercat`) against emulated
ESCs on a veth pair, each fault injected by `hil emulate --fault`. Detected, reacted to and reported
as over ZeroMQ: the documented exit code, drives left safe, every cycle in the log, and a lost bus
named with its working counter and the slaves' AL states. Needs root (CI runs it)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import start_ethercat_emulator
from test_faults_master import drives_safe_says_the_emulator

from hil.cyclelog import read_cycle_log
from hil.timeline import read_injected
from transport import cia402

pytestmark = [
    pytest.mark.root,
    pytest.mark.slow,
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root for veth pairs and raw sockets"),
]

REPO = Path(__file__).resolve().parent.parent
SAFE = (cia402.State.SWITCH_ON_DISABLED, cia402.State.FAULT, cia402.State.QUICK_STOP_ACTIVE)


def short_config(tmp_path: Path) -> Path:
    # lockstep: a reply is late only because the 2-core machine is busy, so the receive timeout is
    # long; an injected loss is still a loss (the frame never comes back)
    path = tmp_path / "short.toml"
    path.write_text(
        f'base = "{REPO / "configs" / "default.toml"}"\n'
        "[trajectory]\nlaps = 1\nperiod_s = 2.0\nramp_s = 0.4\nsettle_s = 0.1\n"
        "[transport]\nreceive_timeout_us = 100000\n"
    )
    return path


@pytest.mark.parametrize(
    "spec, exit_code, words",
    [
        ("drive_fault:joint=3,code=0x2310,at=1s", 3, ["drive 2", "0x2310", "EMCY 0x2310"]),
        ("drive_fault:joint=5,code=0x7305,at=1s", 3, ["drive 4", "0x7305"]),
        ("op_loss:joint=4,at=1s,for=50ms", 4, ["working counter", "SAFE-OP"]),
        ("link_loss:at=1s,for=50ms", 4, ["consecutive cycles without an answer"]),
        ("frame_loss:rate=0.01,seed=7,at=0.5s,for=1s", 0, []),
    ],
)
def test_fault_matrix_over_ethercat(veth_pair, tmp_path, spec, exit_code, words):
    master_if, drives_if = veth_pair
    log, injected_log = tmp_path / "f.cyclelog", tmp_path / "emulator.faults.jsonl"
    emulator = start_ethercat_emulator(
        drives_if, "--clock", "lockstep", "--fault", spec, "--fault-log", str(injected_log)
    )
    try:
        run = subprocess.run(
            [sys.executable, "-m", "hil.cli", "run", str(short_config(tmp_path)), "--transport", "ethercat"]
            + ["--ifname", master_if, "--clock", "lockstep", "--log", str(log)],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=REPO,
        )
    finally:
        emulator.send_signal(signal.SIGINT)
        emulator.wait(20)
    assert run.returncode == exit_code, run.stderr[-3000:]
    emulator_said = emulator.stdout.read()
    assert drives_safe_says_the_emulator(emulator_said) or exit_code == 0, emulator_said
    records = read_cycle_log(log)
    assert records.footer is not None  # every cycle is in the log, footer written
    injected = read_injected(injected_log)
    assert injected and injected[0]["what"] == spec
    if exit_code == 0:
        assert int(np.count_nonzero(records["frames_missed"])) > 0
        return
    last_line = run.stderr.strip().splitlines()[-1]
    assert last_line.startswith("hil run: error: ") and all(w in last_line for w in words), last_line
    if exit_code == 3:  # the reaction's answers came back: the log shows the drives safe too
        last = [cia402.state_from_statusword(int(s)) for s in records["statusword"][-1]]
        assert all(s in SAFE for s in last), last
    else:  # the log holds the last inputs that came back; the emulator said where the drives are
        assert records["frames_missed"].max() >= 1
        assert cia402.CONTROLWORD_FOR[cia402.Command.QUICK_STOP] in records["controlword"][:, 0]
    if spec.startswith("op_loss"):  # the AL states read at the first short working counter
        state, code = records["al_state"], records["al_status_code"]
        left = np.flatnonzero(state[:, 3] != 8)
        assert left.size, "drive 3 never left OP in the log"
        first = int(left[0])
        assert records["frames_missed"][first] >= 1 and np.all(state[:first] == 8)
        assert np.all(state[first:, 3] == 0x14) and np.all(code[first:, 3] == 0x001A)
        others = [0, 1, 2, 4, 5]
        assert np.all(state[:, others] == 8) and np.all(code[:, others] == 0)


def test_a_resettable_drive_fault_is_reset_and_the_run_resumes_over_ethercat(veth_pair, tmp_path):
    """The bounded automatic reset mid-run (tests/test_faults_master.py) through pysoem and the
    emulated ESCs: reaction, fault reset (controlword bit 7 edge in the process data), re-enable,
    the curve run again; exit 0 with one reset, the emulator's drives enabled until the shutdown."""
    import json

    from hil.timeline import fault_timeline

    master_if, drives_if = veth_pair
    log, injected_log = tmp_path / "r.cyclelog", tmp_path / "emulator.faults.jsonl"
    spec = "drive_fault:joint=3,code=0x4310,at=1s"
    config = short_config(tmp_path)
    config.write_text(config.read_text() + "[faults]\nresettable_codes = [0x4310]\nmax_fault_resets = 1\n")
    emulator = start_ethercat_emulator(
        drives_if, "--clock", "lockstep", "--fault", spec, "--fault-log", str(injected_log)
    )
    try:
        run = subprocess.run(
            [sys.executable, "-m", "hil.cli", "run", str(config), "--transport", "ethercat", "--json"]
            + ["--ifname", master_if, "--clock", "lockstep", "--log", str(log)],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=REPO,
        )
    finally:
        emulator.send_signal(signal.SIGINT)
        emulator.wait(20)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout)
    assert result["fault_resets"] == 1 and "run again" in result["tracking_covers"]
    records = read_cycle_log(log)
    assert records.footer is not None
    assert np.array_equal(records["cycle"], np.arange(len(records)))  # every cycle logged
    kinds = [e["kind"] for e in fault_timeline(records)["events"]]
    assert kinds.count("reset") == 1 and kinds.count("resumed") == 1, kinds
    truth = [json.loads(x) for x in injected_log.read_text().splitlines()]
    assert any(t["event"] == "clear" and t["spec"] == spec for t in truth)
    assert max(result["max_abs_deg"]) < 1.0
