"""The shared-memory link and server over a real `hil emulate --transport shm` process: the same
answers as ZeroMQ, a dead emulator surfacing as LinkLost (not a hang), a frozen one never blocking
a send (the latest outputs win), one controller at a time, and identical cycle logs over both
links in lockstep."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from hil.config import apply_overrides, load_scenario
from hil.cyclelog import read_cycle_log
from hil.runner import run_experiment
from hilbase.errors import ConfigError
from transport import cia402, pdo
from transport.errors import ABORT_OBJECT_MISSING, LinkError, LinkLost, SdoAbort
from transport.shm_link import ShmLink, segment_path
from transport.zmq_link import ZmqLink

REPO = Path(__file__).resolve().parent.parent
N = 6
LONG_TIMEOUT_S = 30.0  # a link that failed to notice a dead peer would wait this long, then FrameMissed
TIMING_FIELDS = {"lateness_ns", "read_ns", "compute_ns", "write_ns", "cycle_ns", "overrun", "skipped"}


def short_scenario():
    scenario = load_scenario()
    scenario.raw["trajectory"].update(laps=1, period_s=3.0, ramp_s=0.5, settle_s=0.2)
    return scenario


def start_emulator(
    transport: str, endpoint: str, spin_us: float = 50.0, lockstep_answer: str = "after_step"
) -> subprocess.Popen:
    command = [sys.executable, "-m", "hil.cli", "emulate", "--transport", transport, "--endpoint", endpoint]
    command += ["--lockstep-answer", lockstep_answer]
    if transport == "shm":
        command += ["--spin-us", str(spin_us)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    line = process.stdout.readline()
    assert line.startswith("hil emulate:"), process.stderr.read()
    return process


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    process.stdout.close()
    process.stderr.close()


@pytest.fixture
def shm_emulator():
    """Factory: a `hil emulate --transport shm` process on a private segment → (process, endpoint)."""
    started = []

    def start(spin_us: float = 50.0, lockstep_answer: str = "after_step"):
        endpoint = f"shm://hil-test-{uuid.uuid4().hex[:8]}"
        process = start_emulator("shm", endpoint, spin_us, lockstep_answer)
        started.append((process, endpoint))
        return process, endpoint

    yield start
    for process, endpoint in started:
        stop(process)
        segment_path(endpoint).unlink(missing_ok=True)


def enable_and_drive(link, cycles: int) -> list[bytes]:
    """CST, the enable sequence, then a torque pattern: the raw TxPDO bytes of every cycle."""
    for d in range(N):
        link.write_parameter(d, cia402.MODES_OF_OPERATION, 0, cia402.MODE_CST)
    rx = pdo.rx_image(N)
    rx["mode"] = cia402.MODE_CST
    out = []
    for k in range(cycles):
        rx["controlword"] = (0x06, 0x07, 0x0F)[min(k // 5, 2)]
        rx["target_torque"] = (np.arange(N) * 7 + k) % 40 - 20 if k > 20 else 0
        out.append(link.exchange(rx).tobytes())
    return out


def test_shm_and_zmq_answer_alike(shm_emulator, tmp_path):
    _, endpoint = shm_emulator()
    zmq_process = start_emulator("zmq", f"ipc://{tmp_path}/emu.sock")
    try:
        shm, zmq_link = ShmLink(endpoint), ZmqLink(f"ipc://{tmp_path}/emu.sock")
        shm.open()
        zmq_link.open()
        assert shm.n_drives == zmq_link.n_drives == N and shm.drive_names == zmq_link.drive_names
        assert shm.is_open and shm.pipelined
        for index, sub in ((cia402.RATED_TORQUE, 0), (cia402.GEAR_RATIO, 1), (cia402.MAX_TORQUE, 0)):
            assert shm.read_parameter(2, index, sub) == zmq_link.read_parameter(2, index, sub)
        with pytest.raises(SdoAbort) as abort:
            shm.read_parameter(0, 0x5FFF)
        assert abort.value.code == ABORT_OBJECT_MISSING
        a, b = enable_and_drive(shm, 300), enable_and_drive(zmq_link, 300)
        assert a == b  # lockstep is deterministic: bit-identical inputs, cycle by cycle
        status = np.frombuffer(a[-1], pdo.TXPDO)["statusword"]
        assert np.all(status & 0x6F == 0x27)  # the drives really are in Operation enabled
        assert shm.plant_cycle == 300
        stats = shm.emulator_request({"type": "stats"})  # the server made its steps ahead (and undid it)
        assert stats["steps_ahead_kept"] > 250 and stats["steps_ahead_undone"] >= 3, stats
        zmq_stats = zmq_link.emulator_request({"type": "stats"})  # the ZeroMQ server as well
        assert zmq_stats["steps_ahead_kept"] > 250, zmq_stats
        shm.send(pdo.rx_image(N))  # the pipelined halves
        assert shm.receive().shape == (N,)
        assert shm.emulator_request({"type": "stats"})["plant_cycle"] == 301
        shm.close()
        assert not shm.is_open
        shm.close()  # safe twice
        zmq_link.close()
    finally:
        stop(zmq_process)


def test_before_step_answers_with_the_inputs_of_the_exchange_before(shm_emulator, tmp_path):
    """lockstep_answer before_step: each reply carries the inputs the after_step emulator gave one
    exchange earlier (those sampled before the outputs act), the same over both servers; the plant
    steps after the reply, so it has stepped once per exchange by the next request."""
    _, endpoint = shm_emulator(lockstep_answer="before_step")
    zmq_before = start_emulator("zmq", f"ipc://{tmp_path}/before.sock", lockstep_answer="before_step")
    zmq_after = start_emulator("zmq", f"ipc://{tmp_path}/after.sock")
    links = [
        ShmLink(endpoint),
        ZmqLink(f"ipc://{tmp_path}/before.sock"),
        ZmqLink(f"ipc://{tmp_path}/after.sock"),
    ]
    try:
        for link in links:
            link.open()
        assert [link.lockstep_answer for link in links] == ["before_step", "before_step", "after_step"]
        shm, before, after = (enable_and_drive(link, 300) for link in links)
        assert shm == before  # deterministic, whichever server
        assert shm[1:] == after[:-1] and shm[0] != after[0]  # one exchange later
        moving = [np.frombuffer(a, pdo.TXPDO)["position"] for a in after[-50:]]
        assert not all(np.array_equal(moving[0], m) for m in moving)  # the torque pattern moves the arm
        for link in links:
            assert link.emulator_request({"type": "stats"})["plant_cycle"] == 300
    finally:
        for link in links:
            link.close()
        stop(zmq_before)
        stop(zmq_after)


def test_an_emulator_answering_otherwise_than_the_scenario_says_is_refused(shm_emulator, tmp_path):
    _, endpoint = shm_emulator(lockstep_answer="after_step")
    scenario = short_scenario()
    scenario.raw["transport"]["lockstep_answer"] = "before_step"
    apply_overrides(scenario, [])
    with pytest.raises(
        ConfigError, match="answers lockstep exchanges after_step.*'before_step'.*--lockstep-answer"
    ):
        run_experiment(scenario, "ppc_stdo", 0.25, log_path=tmp_path / "x.cyclelog", endpoint=endpoint)


def test_second_controller_is_refused_until_the_first_closes(shm_emulator):
    _, endpoint = shm_emulator()
    first = ShmLink(endpoint)
    first.open()
    with pytest.raises(LinkError, match="another controller"):
        ShmLink(endpoint).open()
    first.close()
    second = ShmLink(endpoint)
    second.open()  # the lock went with the first link
    second.exchange(pdo.rx_image(N))
    second.close()


def test_emulator_killed_between_cycles_is_link_lost(shm_emulator):
    process, endpoint = shm_emulator()
    link = ShmLink(endpoint, timeout_s=LONG_TIMEOUT_S)
    link.open()
    link.exchange(pdo.rx_image(N))
    process.kill()
    process.wait()
    started = time.monotonic()
    with pytest.raises(LinkLost):
        link.exchange(pdo.rx_image(N))
    print(f"\nLinkLost {1e3 * (time.monotonic() - started):.2f} ms after the next exchange began")
    link.close()


def test_emulator_dying_while_the_link_waits_is_link_lost(shm_emulator):
    process, endpoint = shm_emulator(spin_us=0.0)
    link = ShmLink(endpoint, timeout_s=LONG_TIMEOUT_S, spin_us=0.0)
    link.open()
    link.exchange(pdo.rx_image(N))
    process.send_signal(signal.SIGSTOP)  # frozen: the request below is never answered ...
    killed = []

    def kill_soon():
        time.sleep(0.1)
        killed.append(time.monotonic())
        process.kill()  # ... and then it dies

    threading.Thread(target=kill_soon).start()
    link.send(pdo.rx_image(N))
    with pytest.raises(LinkLost):
        link.receive()
    print(f"\nLinkLost {1e3 * (time.monotonic() - killed[0]):.2f} ms after SIGKILL")
    link.close()


def test_a_frozen_emulator_never_blocks_a_send_and_takes_the_latest_outputs(shm_emulator):
    """SIGSTOPped, the emulator cannot take requests: each send still returns at once (it replaces
    the untaken request), each receive is FrameMissed. Resumed, it serves the latest outputs only:
    the plant steps once for the three sent (lockstep: one step per request served)."""
    from transport.errors import FrameMissed

    process, endpoint = shm_emulator(spin_us=0.0)
    link = ShmLink(endpoint, timeout_s=LONG_TIMEOUT_S, spin_us=0.0)
    link.open()
    enable_and_drive(link, 30)  # operation enabled
    rx = pdo.rx_image(N)
    rx["controlword"] = 0x0F
    before = link.emulator_request({"type": "stats"})["plant_cycle"]
    link.answer_timeout_s = 0.05
    process.send_signal(signal.SIGSTOP)
    try:
        for torque in (100, 200, 300):
            rx["target_torque"] = torque
            started = time.monotonic()
            link.send(rx)
            assert time.monotonic() - started < 0.01  # never waits for the frozen server
            with pytest.raises(FrameMissed):
                link.receive()
    finally:
        process.send_signal(signal.SIGCONT)
    time.sleep(0.3)  # resumed: it serves the request in the slot (its answer comes too late, unread)
    link.answer_timeout_s = LONG_TIMEOUT_S
    link.exchange(rx)
    stats = link.emulator_request({"type": "stats"})
    assert stats["plant_cycle"] == before + 2, (before, stats)  # the untaken 100 and 200 were replaced
    assert link.stale_replies == 2  # the 100 and the 200, abandoned unanswered
    link.close()


SLOW_SERVER = """
import sys, time
import numpy as np
from drive_emulator.config import load_emulator_config
from drive_emulator.emulator import DriveEmulator
from drive_emulator.shm_server import ShmServer
from hil.config import apply_overrides, load_scenario

scenario = load_scenario()
emulator = DriveEmulator(load_emulator_config(scenario.emulator_path))
step = emulator.step
def slow_step():  # a plant step longer than the period: the server is always behind its clock
    step()
    time.sleep(0.0015)
emulator.step = slow_step
server = ShmServer(emulator, sys.argv[1], clock="realtime")
server.install_signal_handlers()
print("ready", flush=True)
try:
    server.serve()
finally:
    server.close()
"""


def test_a_real_time_server_behind_its_clock_still_answers_every_request():
    """Real time, each plant step 1.5 ms: the server's ticks are always due. It answers what came
    before each step, as the ZeroMQ server does (before: it stepped back to back and answered
    nothing, and a run lost its bus: CI saw 80 ms without an answer)."""
    endpoint = f"shm://hil-test-slow-{uuid.uuid4().hex[:8]}"
    process = subprocess.Popen(
        [sys.executable, "-c", SLOW_SERVER, endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        assert process.stdout.readline().strip() == "ready", process.stderr.read()
        link = ShmLink(endpoint, timeout_s=5.0)
        link.open()
        link.answer_timeout_s = 0.02  # the real-time loop's 20 periods
        for _ in range(50):
            link.exchange(pdo.rx_image(N))  # FrameMissed would fail the test
        link.close()
    finally:
        stop(process)
        segment_path(endpoint).unlink(missing_ok=True)


def test_clean_stop_is_link_lost_and_removes_the_segment(shm_emulator):
    process, endpoint = shm_emulator()
    link = ShmLink(endpoint, timeout_s=LONG_TIMEOUT_S)
    link.open()
    process.send_signal(signal.SIGINT)
    process.wait(10)
    with pytest.raises(LinkLost):
        link.exchange(pdo.rx_image(N))
    link.close()
    assert not segment_path(endpoint).exists()


def test_stale_segment_of_a_killed_server_is_replaced(shm_emulator):
    process, endpoint = shm_emulator()
    process.kill()
    process.wait()
    assert segment_path(endpoint).exists()  # SIGKILL: nobody removed it
    again = start_emulator("shm", endpoint)
    try:
        link = ShmLink(endpoint)
        link.open()
        assert link.server_pid == again.pid
        link.close()
    finally:
        stop(again)


def test_no_segment_is_a_clear_error():
    with pytest.raises(LinkError, match="hil emulate --transport shm"):
        ShmLink(f"shm://hil-test-missing-{os.getpid()}").open()
    with pytest.raises(ValueError, match="shm://NAME"):
        ShmLink("ipc:///tmp/x")


@pytest.mark.parametrize("answer", ["after_step", "before_step"])
def test_cycle_logs_identical_over_zmq_and_shm(tmp_path, answer):
    logs = {}
    for transport in ("zmq", "shm"):
        path = tmp_path / f"{transport}.cyclelog"
        scenario = short_scenario()
        scenario.raw["transport"]["lockstep_answer"] = answer
        apply_overrides(scenario, [])
        run_experiment(scenario, "ppc_stdo", 3.2, log_path=path, transport=transport)
        logs[transport] = read_cycle_log(path)
    a, b = logs["zmq"], logs["shm"]
    assert len(a.records) == len(b.records) > 4000
    for name in a.records.dtype.names:
        if name not in TIMING_FIELDS:
            assert np.array_equal(a[name], b[name]), f"field {name} differs between zmq and shm"
    assert not np.array_equal(a["q"], a["q_d"])


def test_a_negative_spin_is_refused_naming_the_option():
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "emulate", "--transport", "shm", "--spin-us", "-1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "argument --spin-us: must be >= 0 µs, got -1" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_ethercat_slaves_cannot_answer_after_the_step():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "emulate",
            "--transport",
            "ethercat",
            "--lockstep-answer",
            "after_step",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert (
        out.returncode == 2
        and "--lockstep-answer after_step: EtherCAT slaves answer before_step" in out.stderr
    )
    assert "Traceback" not in out.stderr
