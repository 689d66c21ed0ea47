"""The master's side of faults, through real processes: a dead emulator noticed at once (not after
a timeout), no orphaned emulator whatever happens to `hil run`, the emulator's output reaching the
user, attaching to a running emulator, the documented exit codes, and the lost-frame policy and
fault reaction of the loop."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller.cia402_master import EnableSequence
from hil.config import CycleOptions, load_scenario
from hil.cyclelog import CycleLogWriter, read_cycle_log, record_dtype
from hil.cyclic import BusLost, track
from transport import cia402, pdo
from transport.errors import DriveFault, FrameMissed
from transport.scaling import DriveScaling

REPO = Path(__file__).resolve().parent.parent
N = 6
P_NS = 1_000_000


# Real-time runs use IDC with gentle gains: they test fault handling, and on a machine that does not
# hold the 1 ms cycle Table 1's gains go unstable first (tests/data/realtime_gentle.toml says why).
GENTLE = REPO / "tests" / "data" / "realtime_gentle.toml"
REALTIME = ("--clock", "realtime", "--controller", "idc")


def short_config(tmp_path: Path, extra: str = "", seconds: float = 2.0, base: Path | None = None) -> Path:
    path = tmp_path / "short.toml"
    path.write_text(
        f'base = "{base or REPO / "configs" / "default.toml"}"\n'
        f"[trajectory]\nlaps = 1\nperiod_s = {seconds}\nramp_s = 0.4\nsettle_s = 0.1\n{extra}"
    )
    return path


def hil(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "hil.cli", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=kw.pop("cwd", REPO),
        **kw,
    )


def children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def wait_for_child(pid: int, timeout_s: float = 60.0) -> int:
    """The `hil emulate` process hil run started (not its cycle-log writer)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for kid in children(pid):
            try:
                with open(f"/proc/{kid}/cmdline", "rb") as handle:
                    if b"\0emulate\0" in handle.read():
                        return kid
            except OSError:
                continue
        time.sleep(0.05)
    raise AssertionError("hil run started no emulator")


def gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        # a zombie is gone for our purpose (its parent reaps it)
        try:
            with open(f"/proc/{pid}/stat") as handle:
                if handle.read().split(") ", 1)[1].startswith("Z"):
                    return True
        except OSError:
            return True
        time.sleep(0.02)
    return False


def cycles_logged(path: Path, at_least: int, timeout_s: float = 60.0, run=None) -> bool:
    """Wait until the run is cycling (its log has grown past the header); False if `run` (the
    hil run process) ended first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size > 4096 + at_least * record_dtype(N).itemsize:
            return True
        if run is not None and run.poll() is not None:
            return False
        time.sleep(0.05)
    raise AssertionError("the run did not start cycling")


@pytest.mark.slow
@pytest.mark.parametrize("transport, clock", [("zmq", "lockstep"), ("zmq", "realtime"), ("shm", "lockstep")])
def test_a_killed_emulator_ends_the_run_at_once_with_the_link_lost_code(tmp_path, transport, clock):
    """Before: ZmqLink waited timeout_s (2 s), then clean-up waited again: exit 4-6 s after the kill."""
    log = tmp_path / "run.cyclelog"
    realtime = clock == "realtime"
    config = short_config(tmp_path, seconds=8.0, base=GENTLE if realtime else None)
    clocks = REALTIME if realtime else ("--clock", clock)
    run = hil("run", config, *clocks, "--transport", transport, "--log", log)
    emulator = wait_for_child(run.pid)
    cycles_logged(log, 500)
    killed = time.monotonic()
    os.kill(emulator, signal.SIGKILL)
    code = run.wait(30)
    took_s = time.monotonic() - killed
    stderr = run.stderr.read()
    assert code == 4, stderr
    assert took_s < 1.5, f"{took_s:.2f} s from the kill to the exit"
    assert "emulator process is gone" in stderr or "without an answer" in stderr, stderr
    records = read_cycle_log(log)
    assert len(records) > 500 and records.footer is not None


@pytest.mark.slow
def test_sigterm_stops_the_drives_and_the_emulator(tmp_path):
    """Before: the emulator hil run started outlived a SIGTERM of hil run (orphaned at SCHED_FIFO)."""
    log = tmp_path / "run.cyclelog"
    run = hil("run", short_config(tmp_path, seconds=8.0), "--log", log)
    emulator = wait_for_child(run.pid)
    cycles_logged(log, 300)
    run.send_signal(signal.SIGTERM)
    code = run.wait(30)
    stderr = run.stderr.read()
    assert code == 130, stderr
    assert gone(emulator, 5.0)
    records = read_cycle_log(log)
    # the fault reaction ran as logged cycles: quick stop, then disable voltage, every brake on
    words = records["controlword"][:, 0]
    assert cia402.CONTROLWORD_FOR[cia402.Command.QUICK_STOP] in words
    last = [cia402.state_from_statusword(int(s)) for s in records["statusword"][-1]]
    assert all(s in (cia402.State.SWITCH_ON_DISABLED, cia402.State.FAULT) for s in last), last
    # the emulator's own lines reached the user, prefixed
    assert "emulator: hil emulate: stopped" in stderr


@pytest.mark.slow
def test_sigkill_of_hil_run_takes_its_emulator_along(tmp_path):
    """Before: a killed hil run left its emulator running (~36 % CPU, its socket held)."""
    run = hil("run", short_config(tmp_path, seconds=8.0), "--log", tmp_path / "run.cyclelog")
    emulator = wait_for_child(run.pid)
    time.sleep(1.0)
    run.kill()
    run.wait(10)
    assert gone(emulator, 5.0), "the emulator outlived hil run"


@pytest.mark.slow
def test_hil_run_attaches_to_a_running_emulator(tmp_path, ipc_dir):
    """Before: [transport].endpoint was ignored; hil run always started its own emulator."""
    endpoint = f"ipc://{ipc_dir}/attach.sock"
    server = hil("emulate", "--endpoint", endpoint)
    try:
        assert server.stdout.readline().startswith("hil emulate:")
        run = hil("run", short_config(tmp_path), "--endpoint", endpoint, "--log", tmp_path / "a.cyclelog")
        assert run.wait(120) == 0, run.stderr.read()
        assert not any(b"emulate" in open(f"/proc/{k}/cmdline", "rb").read() for k in children(run.pid))
        assert len(read_cycle_log(tmp_path / "a.cyclelog")) > 1000
        # The first master left the arm where the curve ends, not at home: a second one must not
        # enable drives whose reference would begin with a jump (before: it did, at once).
        again = hil("run", short_config(tmp_path), "--endpoint", endpoint, "--log", tmp_path / "b.cyclelog")
        assert again.wait(120) == 2
        said = again.stderr.read().strip().splitlines()[-1]
        assert "from where the trajectory begins" in said and "no drive was enabled" in said, said
        assert "home_q_rad = [" in said and "max_start_offset_deg" in said, said
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(20)


@pytest.mark.slow
def test_a_joint_that_cannot_follow_ends_the_run_as_a_following_error(tmp_path):
    """Before: a derated shoulder (2 % of its torque: it cannot hold the arm up) sagged as far as
    gravity took it while the run went on; in CST no drive knows the reference to notice."""
    config = short_config(tmp_path, extra="[faults]\nmax_following_error_deg = 2.0\n")
    log = tmp_path / "f.cyclelog"
    run = hil("run", config, "--fault", "torque_derate:joint=2,permille=20,at=1s,for=2s", "--log", log)
    code = run.wait(120)
    stderr = run.stderr.read()
    assert code == 3, stderr
    last_line = stderr.strip().splitlines()[-1]
    assert "following error" in last_line and "joint 1 " in last_line, last_line
    records = read_cycle_log(log)
    error_deg = np.rad2deg(np.abs(records["q_d"] - records["q"]))
    over = np.flatnonzero(error_deg.max(axis=1) > 2.0)
    assert len(over) and int(records["cycle"][over[0]]) >= 1000  # after the derating, not before
    last = [cia402.state_from_statusword(int(s)) for s in records["statusword"][-1]]
    assert all(s in SAFE for s in last), last


@pytest.mark.slow
def test_a_master_that_misses_its_deadlines_stops_the_drives_with_exit_5(tmp_path):
    """Before: a machine that did not hold the cycle ran on with skipped ticks until a drive
    overspeeded (0x8400, exit 3, within 1-2 s at 50 % skipped with Table 1's gains). Now the
    skipped-tick supervisor ends the run first. The master itself is stopped for 80 ms (SIGSTOP):
    shorter than the drives' 100 ms watchdog, more than the 40 ticks the window allows."""
    extra = "[cycle]\nmax_skipped_fraction = 0.02\nskip_window_s = 2.0\n"
    log = tmp_path / "rt.cyclelog"
    config = short_config(tmp_path, extra=extra, seconds=8.0, base=GENTLE)
    run = hil("run", config, *REALTIME, "--log", log)
    # On a loaded machine the load's own skipped ticks may reach the limit before 300 cycles (CI
    # saw a run end at cycle 340 with 298 records, 43 ticks skipped): the same supervisor, the same
    # exit, checked the same way below.
    if cycles_logged(log, 300, run=run):
        os.kill(run.pid, signal.SIGSTOP)
        time.sleep(0.08)
        os.kill(run.pid, signal.SIGCONT)
    code = run.wait(60)
    stderr = run.stderr.read()
    assert code == 5, stderr
    last_line = stderr.strip().splitlines()[-1]
    assert "ticks skipped" in last_line and "max_skipped_fraction = 0.02" in last_line, last_line
    records = read_cycle_log(log)
    # the skipped ticks are in the log (gaps in the grid ticks): the SIGSTOP's 80, or, on a loaded
    # machine, the load's own skips that reached the limit first (570 records, gaps of 2-10 seen)
    assert records.footer is not None and int(np.diff(records["cycle"]).max()) > 1
    assert int(records["cycle"][-1]) + 1 - len(records) > 40  # ticks without a record
    words = records["controlword"][:, 0]
    assert cia402.CONTROLWORD_FOR[cia402.Command.QUICK_STOP] in words  # the reaction ran, logged
    last = [cia402.state_from_statusword(int(s)) for s in records["statusword"][-1]]
    assert all(s in SAFE for s in last), last


@pytest.mark.parametrize(
    "where", [["--endpoint", "ipc:///nonexistent/hil.sock"], ["--transport", "ethercat", "--ifname", "lo"]]
)
def test_a_fault_for_an_emulator_hil_run_does_not_start_is_refused(tmp_path, where):
    """Before: --fault with an attached emulator or over EtherCAT was silently not injected."""
    run = hil("run", short_config(tmp_path), *where, "--fault", "drive_fault:joint=1,code=0x2310,at=1s")
    code = run.wait(60)
    stderr = run.stderr.read()
    assert code == 2 and "hil emulate --fault" in stderr and stderr.strip().count("\n") == 0, stderr


def test_a_config_error_exits_2_in_one_line(tmp_path):
    bad = short_config(tmp_path, extra="[cycle]\nmax_missed_frames = -1\n")
    run = hil("run", bad)
    code = run.wait(60)
    stderr = run.stderr.read()
    assert code == 2
    assert stderr.strip().count("\n") == 0 and "max_missed_frames = -1" in stderr, stderr
    assert "Traceback" not in stderr


# ------------------------------------------------------------------------- the loop, one piece
class DroppingLink:
    """Drives in Operation enabled; the answers of the listed calls do not come (FrameMissed)."""

    pipelined = False
    is_open = True

    def __init__(self, drop=(), fault_at: int | None = None) -> None:
        self.n_drives = N
        self.calls = 0
        self.drop = set(drop)
        self.fault_at = fault_at
        self.tx = pdo.tx_image(N)
        self.tx["statusword"] = cia402.statusword_for(cia402.State.OPERATION_ENABLED)
        self.received: list[np.ndarray] = []

    def exchange(self, rx):
        self.calls += 1
        self.received.append(rx.copy())
        if self.calls in self.drop:
            raise FrameMissed(f"call {self.calls}: no frame came back", working_counter=-1, expected=18)
        tx = self.tx.copy()
        if self.fault_at is not None and self.calls >= self.fault_at:
            tx["statusword"][3] = cia402.statusword_for(cia402.State.FAULT)
            tx["error_code"][3] = 0x2310
        word = int(rx["controlword"][0])
        if word == cia402.CONTROLWORD_FOR[cia402.Command.QUICK_STOP]:
            tx["statusword"][:] = cia402.statusword_for(cia402.State.QUICK_STOP_ACTIVE)
        elif word == cia402.CONTROLWORD_FOR[cia402.Command.DISABLE_VOLTAGE]:
            tx["statusword"][:] = cia402.statusword_for(cia402.State.SWITCH_ON_DISABLED)
        self.tx = tx if self.fault_at is None else self.tx
        return tx


class ZeroLaw:
    def __init__(self) -> None:
        self.d_hat = np.zeros(N)

    def reset(self, q, qd) -> None:
        pass

    def step(self, q, qd, q_d, qd_d, qdd_d):
        return np.zeros(N)

    def set_applied_torque(self, tau) -> None:
        pass


class Reference:
    def __init__(self, steps: int) -> None:
        self.t_s = np.arange(steps) * 1e-3
        self.q = np.zeros((steps, N))

    def sample(self, k: int):
        k = min(k, len(self.t_s) - 1)
        return self.q[k], self.q[k], self.q[k]


class Session:
    def __init__(self, link) -> None:
        self.scenario = load_scenario()
        self.clock = "lockstep"
        self.link = link
        self.scaling = DriveScaling.from_lists([1000.0] * N, [100.0] * N, [65536.0] * N, [3000.0] * N)
        self.rx = pdo.rx_image(N)
        self.rx["controlword"] = cia402.CONTROLWORD_FOR[cia402.Command.ENABLE_OPERATION]
        self.tx = link.tx.copy()


def run_loop(tmp_path, link, steps=200, options=None):
    session = Session(link)
    path = tmp_path / "loop.cyclelog"
    with CycleLogWriter(path, N, {}) as writer:
        try:
            stats = track(session, ZeroLaw(), Reference(steps), writer, options=options)
            error = None
        except Exception as caught:  # noqa: BLE001 - the test looks at it
            stats, error = None, caught
    return stats, error, read_cycle_log(path)


def test_lost_frames_are_held_counted_and_logged(tmp_path):
    """Before: EthercatLink.receive raised on the first short working counter and the run ended."""
    link = DroppingLink(drop={50, 51, 52, 120})
    stats, error, log = run_loop(tmp_path, link)
    assert error is None and stats.frames_missed == 4
    missed = log["frames_missed"]
    assert list(missed[49:54]) == [1, 2, 3, 0, 0] and missed[119] == 1
    assert int(np.count_nonzero(missed)) == 4
    # a held cycle logs the inputs it used: the ones of the last answer
    assert np.array_equal(log["statusword"][49], log["statusword"][48])


def test_more_lost_frames_than_the_policy_allows_stop_every_drive(tmp_path):
    link = DroppingLink(drop=set(range(80, 90)))
    stats, error, log = run_loop(tmp_path, link, options=CycleOptions(max_missed_frames=3))
    assert isinstance(error, BusLost)
    assert "4 consecutive cycles without an answer" in str(error) and "cycle 82" in str(error)
    # the reaction was tried (quick stop) and its cycles are in the log
    quick_stop = cia402.CONTROLWORD_FOR[cia402.Command.QUICK_STOP]
    assert any(int(rx["controlword"][0]) == quick_stop for rx in link.received[80:])
    assert len(log) >= 83


def test_a_lost_bus_in_real_time_names_the_longest_gap_before_it(tmp_path):
    """A DC drive leaves OP when the master misses two SYNC0 events (a stall of 2 ms or more), and
    the loop then sees only short working counters: its error gives the longest time between two
    cycles' wakes just before the silence (read back from the log), here around a 3.3 ms stall in
    cycle 50's exchange. Before, the message gave the missed cycles only, the stall in the log alone."""
    from hil.clock import DeadlineClock
    from hil.console import as_console
    from hil.cyclic import LoopStats, _Loop

    class StallingLink(DroppingLink):
        def exchange(self, rx):
            if self.calls + 1 == 51:  # cycle 50: the master not run for 3.3 ms
                time.sleep(0.0033)
            return super().exchange(rx)

    link = StallingLink(drop=set(range(53, 400)))  # the drives out of OP from the next frames on
    session = Session(link)
    opts = CycleOptions(period_s=0.001, max_missed_frames=3)
    with CycleLogWriter(tmp_path / "s.cyclelog", N, {}) as writer:
        stats, console = LoopStats("realtime"), as_console(None)
        loop = _Loop(session, ZeroLaw(), Reference(300), writer, opts, "realtime", stats, console, None, 300)
        loop.clock = DeadlineClock(P_NS)
        with pytest.raises(BusLost) as lost:
            loop.run()
    text = str(lost.value)
    assert "4 consecutive cycles without an answer" in text, text
    found = re.search(r"two wakes of the (\d+) cycles logged before: (\d+) µs \(cycle (\d+) to (\d+)\)", text)
    assert found, text
    logged, gap_us, first, _ = map(int, found.groups())
    assert logged == 4 + 8 and first >= loop.k - logged  # the silence and the 8 cycles before it
    # around the stall: cycle 50's wake, then the next after 3.3 ms and more (or this VM's own stall)
    assert gap_us >= 3300, text


def test_a_drive_fault_is_detected_the_cycle_it_arrives_and_every_drive_stops(tmp_path):
    link = DroppingLink(fault_at=100)
    stats, error, log = run_loop(tmp_path, link)
    assert isinstance(error, DriveFault) and error.drive == 3 and error.error_code == 0x2310
    assert "continuous over-current" in str(error)
    # detected in the cycle whose inputs carry it (record 99), then the reaction cycles
    fault = cia402.statusword_for(cia402.State.FAULT)
    first = int(np.flatnonzero(log["statusword"][:, 3] == fault)[0])
    assert first == 99
    words = log["controlword"][first + 1 :, 0]
    assert words[0] == cia402.CONTROLWORD_FOR[cia402.Command.QUICK_STOP]
    assert words[-1] == cia402.CONTROLWORD_FOR[cia402.Command.DISABLE_VOLTAGE]
    assert np.all(log["target_torque"][first + 1 :] == 0)


def test_enable_reports_a_new_fault_instead_of_resetting_it():
    """Before: EnableSequence reset any fault (twice) without a word."""
    enabled = cia402.statusword_for(cia402.State.SWITCH_ON_DISABLED)
    fault = cia402.statusword_for(cia402.State.FAULT)
    sequence = EnableSequence(2)
    sequence.controlwords(np.array([enabled, enabled]), np.zeros(2))
    with pytest.raises(DriveFault, match="resettable_codes") as raised:
        sequence.controlwords(np.array([enabled, fault]), np.array([0, 0x3220]))
    assert raised.value.drive == 1 and raised.value.error_code == 0x3220
    # a fault found before the master commanded anything is reset once: low, then the rising edge
    stale = EnableSequence(1, stale_faults=[0])
    assert stale.controlwords(np.array([fault]), np.array([0x8130]))[0] == 0x0000
    assert stale.controlwords(np.array([fault]), np.array([0x8130]))[0] == 0x0080
    # a listed code is reset up to the bound
    listed = EnableSequence(1, resettable_codes=[0x3220], max_fault_resets=1)
    assert listed.controlwords(np.array([fault]), np.array([0x3220]))[0] == 0x0000


def test_the_timeline_of_a_faulted_run(tmp_path):
    from hil.timeline import fault_timeline, format_timeline

    link = DroppingLink(drop={40, 41}, fault_at=100)
    _, error, log = run_loop(tmp_path, link)
    timeline = fault_timeline(log, injected=[{"cycle": 98, "what": "drive_fault joint 4 0x2310"}])
    kinds = [(e["cycle"], e["kind"]) for e in timeline["events"]]
    assert (39, "frames_missed") in kinds and (99, "drive_fault") in kinds and (98, "injected") in kinds
    assert timeline["detected_cycle"] == 99 and timeline["latency_cycles"] == 1
    assert timeline["reaction_cycles"] >= 2
    text = format_timeline(timeline)
    assert "0x2310 (continuous over-current)" in text and "quick stop to every drive" in text
    assert "2 cycle(s) without an answer" in text


def test_an_absurd_payload_is_refused_before_anything_starts(tmp_path):
    """Before: --payload 1e6 was refused by the emulator after it started, blaming drives.toml."""
    run = hil("run", short_config(tmp_path), "--payload", "1e6")
    code = run.wait(60)
    stderr = run.stderr.read()
    assert code == 2 and "payload = 1000000.0 kg is outside [0, 100] kg" in stderr, stderr
    assert "drives.toml" not in stderr and "emulator" not in stderr


# ------------------------------------------------------------ the fault matrix, real processes
SAFE = (cia402.State.SWITCH_ON_DISABLED, cia402.State.FAULT, cia402.State.QUICK_STOP_ACTIVE)


def drives_safe_says_the_emulator(output: str) -> bool:
    """The emulator's last line names its drives' states (ground truth: after a lost bus the
    master's last inputs are stale), e.g. "...; drives: switch on disabled ×5, fault ×1"."""
    line = next(x for x in reversed(output.splitlines()) if "hil emulate: stopped after" in x)
    states = [part.rsplit(" ×", 1)[0] for part in line.split("drives: ", 1)[1].split(", ")]
    # in lockstep the plant's time stops with the master's frames: a drive whose watchdog tripped
    # is left in its fault reaction (torque off, braking), the step before Fault
    safe = {s.name for s in SAFE} | {cia402.State.FAULT_REACTION_ACTIVE.name}
    return all(name.upper().replace(" ", "_") in safe for name in states)


# (clock, spec, exit code, detection bound in cycles, the links it runs over)
FAULT_MATRIX = [
    ("lockstep", "drive_fault:joint=3,code=0x2310,at=1s", 3, 2, ("zmq", "shm")),
    ("lockstep", "drive_fault:joint=2,code=0x4310,at=1s", 3, 2, ("zmq",)),
    ("lockstep", "drive_fault:joint=5,code=0x7305,at=1s", 3, 2, ("zmq",)),
    ("lockstep", "link_loss:at=1s,for=50ms", 4, 4, ("zmq", "shm")),
    ("lockstep", "op_loss:joint=4,at=1s,for=50ms", 4, 4, ("zmq", "shm")),
    ("lockstep", "frame_loss:rate=0.01,seed=7,at=0.5s,for=1s", 0, None, ("zmq", "shm")),
    ("realtime", "stall:at=1s,for=300ms", 4, 4, ("zmq", "shm")),
    ("realtime", "drive_fault:joint=1,code=0x3220,at=1s", 3, 2, ("zmq", "shm")),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    "transport, clock, spec, exit_code, bound_cycles",
    [(link, *case[:4]) for case in FAULT_MATRIX for link in case[4]],
)
def test_fault_matrix(tmp_path, transport, clock, spec, exit_code, bound_cycles):
    """Each injected fault is detected within its bound (a drive fault ≤ 2 cycles, a lost bus as
    soon as the policy allows), the drives end safe, the log has every cycle, the exit code is the
    documented one; over ZeroMQ and over shared memory alike."""
    from hil.timeline import fault_timeline, read_injected

    realtime = clock == "realtime"
    config = short_config(tmp_path, extra="[transport]\ntimeout_s = 0.5\n", base=GENTLE if realtime else None)
    log = tmp_path / "f.cyclelog"
    clocks = REALTIME if realtime else ("--clock", clock)
    run = hil("run", config, *clocks, "--transport", transport, "--fault", spec, "--log", log)
    code = run.wait(180)
    stderr = run.stderr.read()
    assert code == exit_code, stderr
    if exit_code == 0:
        records = read_cycle_log(log)
        assert records.footer is not None and int(np.count_nonzero(records["frames_missed"])) > 0
        return
    assert stderr.strip().splitlines()[-1].startswith("hil run: error: "), stderr
    records = read_cycle_log(log)
    assert records.footer is not None  # every pushed cycle is in the log, footer written
    last = [cia402.state_from_statusword(int(s)) for s in records["statusword"][-1]]
    injected = read_injected(f"{log}.faults.jsonl")
    assert injected and injected[0]["what"] == spec
    timeline = fault_timeline(records, injected)
    if exit_code == 3:
        assert all(s in SAFE for s in last), last
        if clock == "lockstep":
            assert 0 <= timeline["latency_cycles"] <= bound_cycles, timeline
    else:
        missed = records["frames_missed"]
        assert missed.max() >= 1
        assert drives_safe_says_the_emulator(stderr), stderr  # forwarded, prefixed "emulator: "
        if clock == "lockstep":
            first = int(np.flatnonzero(missed)[0])
            assert int(records["cycle"][first]) - injected[0]["cycle"] <= 1


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["zmq", "shm"])
def test_a_drive_out_of_op_is_in_the_cycle_log_with_its_al_state(tmp_path, transport):
    """op_loss in lockstep, over ZeroMQ and over shared memory: from the cycle the short working
    counter came, the log has that drive's AL state 0x14 (SAFE-OP + ERROR) and the injected AL
    status code, the others 8 (OP) throughout; before it, every drive 8 with code 0."""
    from hil.timeline import read_injected

    config = short_config(tmp_path, extra="[transport]\ntimeout_s = 0.5\n")
    log = tmp_path / "op.cyclelog"
    spec = "op_loss:joint=4,code=0x0032,at=1s,for=50ms"
    run = hil("run", config, "--clock", "lockstep", "--transport", transport, "--fault", spec, "--log", log)
    code = run.wait(180)
    stderr = run.stderr.read()
    assert code == 4, stderr  # the drive stays out of OP: the bus is lost after the policy's misses
    records = read_cycle_log(log)
    state, al_code = records["al_state"], records["al_status_code"]
    left = np.flatnonzero(state[:, 3] != 8)
    assert left.size, "drive 3 never left OP in the log"
    first = int(left[0])
    injected = read_injected(f"{log}.faults.jsonl")
    assert 0 <= int(records["cycle"][first]) - injected[0]["cycle"] <= 1
    assert records["frames_missed"][first] >= 1  # a short working counter is a miss
    assert np.all(state[:first] == 8) and np.all(al_code[:first] == 0)
    assert np.all(state[first:, 3] == 0x14) and np.all(al_code[first:, 3] == 0x0032)
    others = [0, 1, 2, 4, 5]
    assert np.all(state[:, others] == 8) and np.all(al_code[:, others] == 0)


# ---------------------------------------------------- bounded automatic fault reset, mid-run
def test_the_reset_budget_is_per_drive_for_the_whole_run_and_shared_by_every_enable():
    from controller.cia402_master import ResetBudget, reset_refusal

    fault = cia402.statusword_for(cia402.State.FAULT)
    enabled = cia402.statusword_for(cia402.State.OPERATION_ENABLED)
    budget = ResetBudget(2, max_fault_resets=1, resettable_codes=[0x4310])
    words, codes = np.array([enabled, fault]), np.array([0, 0x4310])
    assert reset_refusal(words, codes, budget) is None  # listed, one reset left
    assert reset_refusal(words, np.array([0, 0x2310]), budget) == ""  # not listed: as before
    assert reset_refusal(np.array([fault, enabled]), np.array([0x4310, 0]), budget) is None
    # the mid-run re-enable spends it; a recurrence in a later enable finds it spent
    first = EnableSequence(2, budget=budget)
    assert list(first.controlwords(words, codes)) == [0x000F, 0x0000]
    assert first.controlwords(words, codes)[1] == 0x0080 and budget.total == 1
    again = EnableSequence(2, budget=budget)
    again.controlwords(np.array([enabled, cia402.statusword_for(cia402.State.SWITCH_ON_DISABLED)]), codes)
    with pytest.raises(DriveFault, match=r"after 1 resets .*max_fault_resets = 1"):
        again.controlwords(words, codes)
    assert "max_fault_resets = 1" in reset_refusal(words, codes, budget)
    # another drive has its own count
    assert reset_refusal(np.array([fault, enabled]), np.array([0x4310, 0]), budget) is None


def test_the_rerun_reference_re_approaches_the_curve_start_and_runs_the_whole_curve():
    from controller.trajectory import ShiftedReference, build_reference, rerun_reference

    scenario = load_scenario(REPO / "configs" / "default.toml")
    table = dict(scenario.section("trajectory"), laps=1, period_s=2.0, ramp_s=0.4, settle_s=0.1)
    ref = build_reference(scenario.urdf_path, scenario.flange_frame, table, scenario.period_s)
    start = ref.curve_start_index
    q_from = ref.q_rad[start + 700] + 0.02  # stopped and braked somewhere on the curve
    rerun = rerun_reference(ref, q_from, table)
    assert np.array_equal(rerun.q_rad[0], q_from) and not rerun.qd_rad_s[0].any()
    assert rerun.approach_end_index > 0
    assert np.array_equal(rerun.q_rad[rerun.approach_end_index], ref.q_rad[start])
    assert rerun.curve_start_index - rerun.approach_end_index == start - ref.approach_end_index
    assert np.array_equal(rerun.q_rad[rerun.curve_start_index :], ref.q_rad[start:])
    assert np.array_equal(rerun.qd_rad_s[rerun.curve_start_index :], ref.qd_rad_s[start:])
    shifted = ShiftedReference(rerun, 5000)
    assert shifted.curve_start_index == 5000 + rerun.curve_start_index
    assert shifted.curve_end_index == shifted.n_samples - 1 == 5000 + rerun.n_samples - 1
    assert np.array_equal(shifted.sample(5000 + 17)[0], rerun.q_rad[17])


def test_a_fault_reaction_that_ends_on_a_silent_bus_is_named_so(tmp_path):
    """Before: the reaction's stop returned after max_missed_frames misses without a word, and the
    recovery went on holding until its own misses said "while holding". Now the cause is named
    where it happened, and no reset is tried."""

    class Recovery:
        def refusal(self, tx):
            return None

        def rerun(self, q_rad):
            raise AssertionError("no resume reference after a silent reaction")
            yield

        def enable(self, tx, wait, on_cycle):
            raise AssertionError("no re-enable after a silent reaction")

    link = DroppingLink(drop=set(range(51, 400)), fault_at=50)  # silent from the reaction on
    session = Session(link)
    with CycleLogWriter(tmp_path / "r.cyclelog", N, {}) as writer:
        with pytest.raises(BusLost, match="consecutive cycles without an answer in the fault reaction"):
            track(session, ZeroLaw(), Reference(200), writer, recovery=Recovery())


def test_the_resume_reference_is_computed_between_held_cycles_in_real_time(tmp_path):
    """Before: the resume reference (6 ms for the default scenario) was computed without a frame,
    and on a DC bus (configs/ethercat_dc.toml) every drive went to SAFE-OP with a sync error in 3
    of 3 real-time runs with a resettable fault. Now each of its steps is followed by a cycle on
    the loop's grid, logged; a step that overruns the period is followed by one at once (hil/clock.py),
    so two frames are never more than a step apart. Lockstep: no cycle (the plant waits)."""
    from test_clock import FakeTime

    from hil.clock import DeadlineClock
    from hil.console import as_console
    from hil.cyclic import LoopStats, _held_while, _Loop

    ft = FakeTime()
    sent_ns: list[int] = []

    class TimedLink(DroppingLink):
        def exchange(self, rx):
            sent_ns.append(ft.t)
            return super().exchange(rx)

    def plan(work_ns):  # a computation in steps, as controller.trajectory.rerun_reference_steps
        for ns in work_ns:
            ft.work(ns)
            yield
        return "the reference"

    work_ns = [300_000] * 10 + [1_200_000, 200_000, 900_000]
    for mode in ("realtime", "lockstep"):
        session = Session(TimedLink())
        path = tmp_path / f"{mode}.cyclelog"
        opts = CycleOptions(period_s=0.001)
        with CycleLogWriter(path, N, {}) as writer:
            stats, console = LoopStats(mode), as_console(None)
            loop = _Loop(session, ZeroLaw(), Reference(100), writer, opts, mode, stats, console, None, 100)
            if mode == "realtime":
                loop.clock = DeadlineClock(P_NS, now_ns=ft.now_ns, sleep_s=ft.sleep_s, spin_ns=0)
                loop.clock.start()
            sent_ns.clear()
            assert _held_while(loop, plan(work_ns)) == "the reference"
        log = read_cycle_log(path)
        if mode == "lockstep":
            assert sent_ns == [] and len(log) == 0
            continue
        assert len(sent_ns) == len(work_ns) == len(log) and loop.k == len(work_ns)  # a cycle a step
        # short steps: one frame a period, on the grid; after the 1.2 ms step one at once (a DC bus:
        # still ahead of the SYNC0 event of its tick, 500 µs after it), then the grid again
        assert np.diff(sent_ns).tolist() == [P_NS] * 9 + [1_200_000, 800_000, P_NS]
        assert np.array_equal(log["cycle"], np.arange(len(work_ns)))
        assert (log["controlword"] == session.rx["controlword"][0]).all()
    # a DC bus: the held cycles' frames go on steering the grid onto SYNC0, as the loop's do
    from hil.clock import DcPhaseServo

    session = Session(TimedLink())
    session.link.dc_time_ns = 7 * P_NS - 500_000 + 50_000  # each frame 50 µs behind its target
    with CycleLogWriter(tmp_path / "dc.cyclelog", N, {}) as writer:
        stats, console = LoopStats("realtime"), as_console(None)
        loop = _Loop(session, ZeroLaw(), Reference(100), writer, opts, "realtime", stats, console, None, 100)
        loop.clock = DeadlineClock(P_NS, now_ns=ft.now_ns, sleep_s=ft.sleep_s, spin_ns=0)
        loop.dc, loop.dc_phase_ns, loop.dc_frames = DcPhaseServo(P_NS, 0, 500_000), np.zeros(100, np.int64), 0
        loop.dc.locked = True
        first = loop.clock.start()
        _held_while(loop, plan([300_000] * 10))
    assert loop.dc_frames == 10 and (loop.dc_phase_ns[:10] == 50_000).all()
    assert loop.clock.next_deadline_ns < first + 10 * P_NS  # moved earlier, towards the target


RESETTABLE = "[faults]\nresettable_codes = [0x4310]\nmax_fault_resets = {resets}\n"
TEMPERATURE = "drive_fault:joint=3,code=0x4310,at=1s"  # one cycle: a reset clears it


@pytest.mark.slow
@pytest.mark.parametrize(
    "resets, specs, exit_code, says",
    [
        (1, [TEMPERATURE], 0, None),
        (0, [TEMPERATURE], 3, "drive left Operation enabled (now fault), drive 2"),
        # persistent: the emulator faults the drive again after each reset, until the bound
        (2, ["drive_fault:joint=3,code=0x4310,at=1s,for=20s"], 3, "after 2 resets of this drive"),
        # a second one-shot fault of the same drive after the bound is spent
        (1, [TEMPERATURE, "drive_fault:joint=3,code=0x4310,at=3s"], 3, "not reset: drive 2 was reset 1"),
    ],
)
def test_a_resettable_drive_fault_mid_run_is_reset_within_its_bound(tmp_path, resets, specs, exit_code, says):
    """Before: any drive fault mid-run ended the run (exit 3), listed or not. Now a listed code is
    reacted to (quick stop, disable: brakes on), reset, every drive enabled again and the run
    resumed on a re-approach and the whole curve; beyond [faults].max_fault_resets, exit 3."""
    import json

    from hil.analyze import tracking_summary
    from hil.timeline import fault_timeline, read_injected

    config = short_config(tmp_path, extra=RESETTABLE.format(resets=resets))
    log = tmp_path / "r.cyclelog"
    faults = [arg for spec in specs for arg in ("--fault", spec)]
    run = hil("run", config, "--clock", "lockstep", *faults, "--log", log, "--json")
    out, stderr = run.communicate(timeout=300)
    assert run.returncode == exit_code, stderr
    records = read_cycle_log(log)
    assert records.footer is not None
    # every cycle is in the log, reaction and recovery ones too: one record per grid tick
    assert np.array_equal(records["cycle"], np.arange(len(records)))
    events = fault_timeline(records, read_injected(f"{log}.faults.jsonl"))["events"]
    kinds = [e["kind"] for e in events]
    # the emulator's ground truth: what it injected and when it cleared it
    truth = [json.loads(x) for x in Path(f"{log}.faults.jsonl").read_text().splitlines()]
    injected = [t for t in truth if t["event"] == "inject" and t.get("phase") != "warning"]
    assert [t["spec"] for t in injected] == specs
    if exit_code == 0:
        result = json.loads(out)
        assert result["fault_resets"] == 1
        assert kinds.count("reset") == 1 and kinds.count("resumed") == 1, events
        reset = next(e for e in events if e["kind"] == "reset")
        assert "drive 2, error code 0x4310" in reset["what"]
        assert any(t["event"] == "clear" and t["spec"] == TEMPERATURE for t in truth)
        resumed = next(e["cycle"] for e in events if e["kind"] == "resumed")
        assert "run again" in result["tracking_covers"] and f"cycle {resumed}" in result["tracking_covers"]
        first, end = result["tracking_window"]
        assert resumed < first and end == len(records) - 1
        # the reaction held the brakes before the reset: every drive disabled or in Fault
        reaction = [e["cycle"] for e in events if e["kind"] == "reaction"]
        assert len(reaction) == 2 and reaction[0] < reset["cycle"] < resumed
        disabled = np.flatnonzero((records["controlword"] == 0).all(axis=1))
        row = disabled[disabled < reset["cycle"]][-1]  # the reaction's last cycle
        safe = [cia402.state_from_statusword(int(s)) for s in records["statusword"][row]]
        assert all(s in (cia402.State.SWITCH_ON_DISABLED, cia402.State.FAULT) for s in safe), safe
        # hil analyze covers the same window as hil run, and says so
        summary = tracking_summary(records)
        assert summary["window"] == [first, end - 1] and "run again" in summary["covers"]
        assert np.allclose(summary["rmse_deg"], result["rmse_deg"])
        assert max(result["max_abs_deg"]) < 1.0  # back on the curve, not just finished
        assert "drives: ready to switch on ×6" in stderr  # the emulator's own last word
        return
    assert stderr.strip().splitlines()[-1].startswith("hil run: error: "), stderr
    assert says in stderr, stderr
    assert kinds.count("reset") == (0 if resets == 0 else resets), events
    last = [cia402.state_from_statusword(int(s)) for s in records["statusword"][-1]]
    assert all(s in SAFE for s in last), last
    assert drives_safe_says_the_emulator(stderr), stderr
