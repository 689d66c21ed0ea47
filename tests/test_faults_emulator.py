"""Faults injected by the emulator, and the emulator as a service, tested against real `hil emulate`
processes (ZeroMQ) and the ESC chain in process (EtherCAT): the SPEC parser's messages; a fault
timeline (every kind) whose effects a raw master observes cycle by cycle and whose ground truth the
fault log records; a SIGSTOPped emulator that does not blame the master; successive masters; absurd
cycle numbers; a second bind; remote binds; one-line errors; the bounded mailbox queue."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from drive_emulator.faults import AL_DEFAULT_CODE, FOREVER, parse_fault
from hilbase.errors import ConfigError
from transport import cia402, messages, pdo

REPO = Path(__file__).resolve().parent.parent
DRIVES = REPO / "configs" / "arm6" / "drives.toml"
HOME = ["0.0", "-0.6", "-1.0", "0.0", "1.6", "0.0"]
N = 6
State = cia402.State


# -- helpers ----------------------------------------------------------------------------------------
def start_emulate(*extra, endpoint=None, tmp_path=None, expect_banner=True):
    """`hil emulate` for arm6 in a child process; → the process (banner read when expected)."""
    command = [sys.executable, "-m", "hil.cli", "emulate", str(DRIVES), "--initial-q", *HOME]
    if endpoint:
        command += ["--endpoint", endpoint]
    command += list(extra)
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    if expect_banner:
        ready, _, _ = select.select([process.stdout], [], [], 60)
        banner = process.stdout.readline() if ready else ""
        if not banner.startswith("hil emulate:"):
            process.kill()
            raise AssertionError(f"no banner: {banner!r} {process.stderr.read()}")
    return process


def stop(process) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


@pytest.fixture
def processes():
    started = []
    yield started
    for process in started:
        if process.poll() is None:
            process.kill()
            process.wait()


class Master:
    """A raw DEALER master: one pdo per cycle, replies matched by cycle number."""

    def __init__(self, endpoint, hello=True):
        self.socket = zmq.Context.instance().socket(zmq.DEALER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(endpoint)
        self.cycle = 0
        self.seq = 0
        self.rx = pdo.rx_image(N)
        self.answered: set[int] = set()  # cycles answered, late answers included
        if hello:
            assert self.request({"type": "hello"})["n_drives"] == N

    def request(self, message, timeout_s=5.0):
        self.socket.send(messages.pack(message))
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_ms = int((deadline - time.monotonic()) * 1000)
            if remaining_ms <= 0 or not self.socket.poll(remaining_ms):
                return None
            reply = messages.unpack(self.socket.recv())
            if reply.get("type") == "pdo":
                self.answered.add(reply["cycle"])
                if reply["cycle"] != message.get("cycle"):
                    continue  # a late answer to an earlier cycle
            if reply.get("type") == "error" or reply.get("seq") == message.get("seq"):
                return reply

    def drain(self, wait_s=0.5):
        """Collect late answers: afterwards `answered` holds every cycle that got a reply at all."""
        while self.socket.poll(int(wait_s * 1000)):
            reply = messages.unpack(self.socket.recv())
            if reply.get("type") == "pdo":
                self.answered.add(reply["cycle"])

    def exchange(self, timeout_s=2.0):
        """One cycle; → the pdo reply (with "tx" parsed) or None when it did not come."""
        self.cycle += 1
        reply = self.request({"type": "pdo", "cycle": self.cycle, "rx": self.rx.tobytes()}, timeout_s)
        if reply is not None and reply.get("type") == "pdo":
            reply["tx"] = pdo.parse_image(reply["tx"], pdo.TXPDO, N)
        return reply

    def sdo_read(self, drive, index, sub=0):
        self.seq += 1
        message = {"type": "sdo_read", "seq": self.seq, "drive": drive, "index": index, "sub": sub}
        return self.request(message)["value"]

    def sdo_write(self, drive, index, sub, value):
        self.seq += 1
        message = {"type": "sdo_write", "seq": self.seq, "drive": drive, "index": index, "sub": sub}
        assert self.request({**message, "value": value})["ok"]

    def close(self):
        self.socket.close(linger=0)


def one_line(stderr: str) -> bool:
    """The error is one line (pybullet's own banner on import aside), and no traceback."""
    lines = [line for line in stderr.strip().splitlines() if not line.startswith("pybullet build time")]
    return len(lines) == 1 and "Traceback" not in stderr


def states(tx):
    return [cia402.state_from_statusword(int(s)) for s in tx["statusword"]]


# -- the SPEC parser -------------------------------------------------------------------------------
def test_spec_parses_times_in_seconds_and_cycles():
    fault = parse_fault("drive_fault:joint=3,code=0x2310,at=2.0s", N, 0.001)
    assert (fault.kind, fault.joint, fault.drive, fault.code, fault.at_cycle) == (
        "drive_fault",
        3,
        2,
        0x2310,
        2000,
    )
    loss = parse_fault("frame_loss:rate=0.01,from=1s,for=2s,seed=7", N, 0.001)
    assert (loss.rate, loss.at_cycle, loss.for_cycles, loss.seed) == (0.01, 1000, 2000, 7)
    assert parse_fault("link_loss:at=500c,for=20ms", N, 0.001).for_cycles == 20
    # a condition lasts the session unless `for` says otherwise (was 1 cycle: a useless derating)
    assert parse_fault("torque_derate:joint=1,permille=10", N, 0.001).for_cycles == FOREVER
    assert parse_fault("brake_fail:joint=1", N, 0.001).for_cycles == FOREVER
    assert parse_fault("encoder_glitch:joint=1", N, 0.001).for_cycles == 1
    assert parse_fault("op_loss:joint=1", N, 0.001).code == AL_DEFAULT_CODE
    assert parse_fault("drive_fault:joint=1,code=0x4310", N, 0.001).warn_cycles == 200
    assert parse_fault("stall:at=1s,for=300ms", N, 0.001).stall_s == pytest.approx(0.3)


@pytest.mark.parametrize(
    "spec, words",
    [
        ("melt:at=1s", ["unknown kind 'melt'", "link_loss"]),
        ("drive_fault:joint=7,code=0x2310", ["joint", "'7'", "[1, 6]"]),
        ("drive_fault:joint=1", ["needs code"]),
        ("drive_fault:joint=1,code=0x10", ["code", "'0x10'", "[4096, 65535]"]),
        ("frame_loss:rate=1.5", ["rate", "'1.5'", "(0.0, 1.0]"]),
        ("frame_loss:rate=0", ["rate", "(0.0, 1.0]"]),
        ("delay:by=2s", ["by", "'2s'", "(0, 1 s]"]),
        ("stall:at=1s", ["stall needs for"]),
        ("stall:for=11s", ["for", "exceeds 10 s"]),
        ("link_loss:at=soon", ["at", "'soon'", "cycles"]),
        ("link_loss:for=0c", ["for", "shorter than one cycle"]),
        ("encoder_glitch:joint=1,speed=3", ["unknown key 'speed'"]),
        ("brake_fail:joint=1,hold=2", ["hold", "[0.0, 1.0]"]),
        ("torque_derate:joint=1", ["needs permille"]),
        ("link_loss:at", ["not KEY=VALUE"]),
    ],
)
def test_bad_specs_name_the_key_the_value_and_the_bound(spec, words):
    with pytest.raises(ConfigError) as error:
        parse_fault(spec, N, 0.001)
    for word in words:
        assert word in str(error.value), (word, str(error.value))


def test_bad_fault_spec_on_the_command_line_is_one_line_before_anything_starts():
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "emulate",
            str(DRIVES),
            "--fault",
            "drive_fault:joint=9,code=0x2310",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert one_line(result.stderr), result.stderr
    assert "joint" in result.stderr and "[1, 6]" in result.stderr


# -- a fault timeline over ZeroMQ and over shared memory ---------------------------------------------
TIMELINE = [
    "drive_fault:joint=3,code=0x2310,at=20c",
    "drive_fault:joint=5,code=0x4310,at=30c,warn=5c",
    "encoder_glitch:joint=1,counts=7777,at=40c,for=3c",
    "torque_derate:joint=4,permille=100,at=50c,for=10c",
    "link_loss:at=60c,for=5c",
    "delay:by=50ms,at=70c,for=3c",
    "frame_loss:rate=0.3,seed=3,at=80c,for=20c",
    "op_loss:joint=6,code=0x001A,at=110c,for=5c",
    "brake_fail:joint=2,at=120c,for=100c",
    "stall:at=230c,for=300ms",
]


def test_fault_timeline_over_zeromq(ipc_dir, tmp_path, processes):
    """Every fault kind at its cycle (counted from the session's first pdo, cycle 0 here): the master
    sees only effects (statusword, 0x603F, positions, 0x6072, missing or late replies, working
    counter), and the emulator's fault log records exactly what was injected, when."""
    endpoint = f"ipc://{ipc_dir}/faults.sock"
    log_path = tmp_path / "faults.jsonl"
    args = [f"--fault={spec}" for spec in TIMELINE] + ["--fault-log", str(log_path)]
    processes.append(process := start_emulate(*args, endpoint=endpoint))
    master = Master(endpoint)
    for j in range(N):
        master.sdo_write(j, cia402.MODES_OF_OPERATION, 0, cia402.MODE_CST)
    rmax = master.sdo_read(3, cia402.MAX_TORQUE)
    replies: dict[int, dict | None] = {}
    took_s: dict[int, float] = {}
    for k in range(250):  # session cycle k = master cycle k + 1
        master.rx["controlword"] = 0x06 if k < 3 else 0x07
        expect_loss = 60 <= k < 65 or 80 <= k < 100
        started = time.monotonic()
        replies[k] = master.exchange(timeout_s=0.1 if expect_loss else 3.0)
        took_s[k] = time.monotonic() - started
        if k == 55:
            derated = master.sdo_read(3, cia402.MAX_TORQUE)
        if k == 61:
            assert master.request({"type": "stats", "seq": 999}, timeout_s=0.1) is None  # link down
    restored = master.sdo_read(3, cia402.MAX_TORQUE)
    master.drain()
    answered = {k for k in range(250) if k + 1 in master.answered}

    ok = {k: r for k, r in replies.items() if r is not None}
    assert states(ok[10]["tx"]) == [State.SWITCHED_ON] * N and ok[10]["wkc"] == 3 * N
    # drive fault 0x2310 on joint 3, visible in the reply of the cycle it was injected in
    assert states(ok[19]["tx"])[2] == State.SWITCHED_ON
    assert states(ok[20]["tx"])[2] in (State.FAULT_REACTION_ACTIVE, State.FAULT)
    assert ok[20]["tx"]["error_code"][2] == 0x2310 and ok[20]["tx"]["error_code"][0] == 0
    # 0x4310 on joint 5: statusword warning bit 7 from cycle 30, the fault at 35
    assert not ok[29]["tx"]["statusword"][4] & cia402.SW_WARNING
    assert ok[30]["tx"]["statusword"][4] & cia402.SW_WARNING
    assert states(ok[34]["tx"])[4] == State.SWITCHED_ON
    assert states(ok[35]["tx"])[4] in (State.FAULT_REACTION_ACTIVE, State.FAULT)
    assert ok[35]["tx"]["error_code"][4] == 0x4310
    # encoder glitch: +7777 counts on joint 1 for cycles 40..42 only (the brake holds the joint)
    position = [int(ok[k]["tx"]["position"][0]) for k in (39, 40, 42, 43)]
    assert abs(position[1] - position[0] - 7777) <= 10 and abs(position[2] - position[0] - 7777) <= 10
    assert abs(position[3] - position[0]) <= 10
    # torque derating: 0x6072 lowered to 100 per mille while it lasts, then restored
    assert (derated, restored) == (100, rmax) and rmax > 100
    # link loss: cycles 60..64 unanswered, 65 answered
    assert [k in answered for k in range(59, 66)] == [True] + [False] * 5 + [True]
    # delayed replies: 70..72 at least 50 ms late, 73 prompt again
    assert all(took_s[k] >= 0.05 for k in (70, 71, 72))
    # frame loss: some of 80..99 lost, none outside
    lost = [k for k in range(80, 100) if k not in answered]
    assert 1 <= len(lost) <= 15
    assert set(range(250)) - answered == set(range(60, 65)) | set(lost)
    # op loss on joint 6: working counter 2 short and the AL list for 110..114, its outputs ignored
    assert ok[110]["wkc"] == 3 * N - 2 and ok[110]["al"] == [[5, 0x14, 0x001A]]
    assert states(ok[112]["tx"])[5] == State.SWITCH_ON_DISABLED  # safe outputs: controlword 0
    assert ok[116]["wkc"] == 3 * N and "al" not in ok[116]
    # brake fails on joint 2 (gravity-loaded, drive not enabled): it falls; joint 4 does not move
    fall = int(ok[219]["tx"]["position"][1]) - int(ok[119]["tx"]["position"][1])
    still = int(ok[219]["tx"]["position"][3]) - int(ok[119]["tx"]["position"][3])
    assert abs(fall) > 2000 and abs(still) <= 10, (fall, still)
    # stall: the reply of cycle 230 took at least the stall; no communication fault came of it
    assert took_s[230] >= 0.3
    counters = master.request({"type": "stats", "seq": 1000})
    assert counters["communication_faults"] == 0
    master.close()
    assert stop(process) == 0

    check_fault_log(log_path, lost)


def check_fault_log(log_path, lost):
    """The emulator's ground truth of TIMELINE: each fault injected and cleared at its cycle, and
    the frames it lost (`lost`: the cycles the master saw lost to frame_loss)."""
    events = [json.loads(line) for line in log_path.read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds[0] == "session" and kinds[-1] == "summary" and events[0]["faults"] == TIMELINE
    injected = {(e["spec"], e.get("phase")): e for e in events if e["event"] == "inject"}
    assert injected[(TIMELINE[0], None)]["cycle"] == 20 and injected[(TIMELINE[0], None)]["code"] == "0x2310"
    assert injected[(TIMELINE[0], None)]["joint"] == 3
    assert injected[(TIMELINE[1], "warning")]["cycle"] == 30 and injected[(TIMELINE[1], None)]["cycle"] == 35
    assert injected[(TIMELINE[9], None)]["cycle"] == 230 and injected[(TIMELINE[9], None)]["stall_s"] == 0.3
    drops = [e for e in events if e["event"] == "drop"]
    assert [e["cycle"] for e in drops if e["kind"] == "link_loss"] == [60, 61, 61, 62, 63, 64]  # + stats
    assert [e["cycle"] for e in drops if e["kind"] == "frame_loss"] == lost  # ground truth = what was lost
    cleared = {e["spec"]: e for e in events if e["event"] == "clear"}
    assert cleared[TIMELINE[2]]["cycle"] == 43 and cleared[TIMELINE[3]]["cycle"] == 60
    assert cleared[TIMELINE[6]]["drops"] == len(lost)


def test_fault_timeline_over_shared_memory(tmp_path, processes):
    """The same timeline through `hil emulate --transport shm` and the ShmLink: the faults come at
    the same cycles, the master sees the same effects (a lost or short-counted frame is FrameMissed,
    the AL state of the slave out of OP recorded), and the fault log is the same ground truth."""
    from transport.errors import FrameMissed
    from transport.shm_link import ShmLink

    endpoint = f"shm://hil-test-faults-{os.getpid()}"
    log_path = tmp_path / "faults.jsonl"
    args = [f"--fault={spec}" for spec in TIMELINE] + ["--fault-log", str(log_path)]
    processes.append(process := start_emulate("--transport", "shm", *args, endpoint=endpoint))
    link = ShmLink(endpoint, timeout_s=3.0)
    link.open()
    for j in range(N):
        link.write_parameter(j, cia402.MODES_OF_OPERATION, 0, cia402.MODE_CST)
    rmax = link.read_parameter(3, cia402.MAX_TORQUE)
    rx = pdo.rx_image(N)
    ok: dict[int, np.ndarray] = {}
    missed: dict[int, FrameMissed] = {}
    took_s: dict[int, float] = {}
    for k in range(250):  # session cycle k = the k-th process data after the hello
        rx["controlword"] = 0x06 if k < 3 else 0x07
        expect_loss = 60 <= k < 65 or 80 <= k < 100
        link.answer_timeout_s = 0.1 if expect_loss else 3.0
        started = time.monotonic()
        try:
            ok[k] = link.exchange(rx)
        except FrameMissed as miss:
            missed[k] = miss
        took_s[k] = time.monotonic() - started
        if k == 55:
            derated = link.read_parameter(3, cia402.MAX_TORQUE)
        if k == 61:
            link.timeout_s = 0.1
            with pytest.raises(FrameMissed):
                link.emulator_request({"type": "stats"})  # the link is down for messages too
            link.timeout_s = 3.0
        if k == 111:
            assert link.al_state[5] == 0x14 and link.al_status_code[5] == 0x001A
            assert list(link.al_state[:5]) == [8] * 5
    restored = link.read_parameter(3, cia402.MAX_TORQUE)

    assert states(ok[10]) == [State.SWITCHED_ON] * N
    assert states(ok[19])[2] == State.SWITCHED_ON
    assert (
        states(ok[20])[2] in (State.FAULT_REACTION_ACTIVE, State.FAULT) and ok[20]["error_code"][2] == 0x2310
    )
    assert not ok[29]["statusword"][4] & cia402.SW_WARNING and ok[30]["statusword"][4] & cia402.SW_WARNING
    assert (
        states(ok[35])[4] in (State.FAULT_REACTION_ACTIVE, State.FAULT) and ok[35]["error_code"][4] == 0x4310
    )
    position = [int(ok[k]["position"][0]) for k in (39, 40, 42, 43)]
    assert abs(position[1] - position[0] - 7777) <= 10 and abs(position[3] - position[0]) <= 10
    assert (derated, restored) == (100, rmax) and rmax > 100
    assert [k in missed for k in range(59, 66)] == [False] + [True] * 5 + [False]  # link loss
    assert all(took_s[k] >= 0.05 for k in (70, 71, 72)) and took_s[73] < 0.05  # delayed replies
    lost = [k for k in range(80, 100) if k in missed]
    assert 1 <= len(lost) <= 15
    short = [k for k in missed if k >= 100]
    assert short == list(range(110, 115)), short  # op loss: only these, and as short counters
    assert all(missed[k].working_counter == 3 * N - 2 for k in short)
    assert states(ok[115])[5] == State.SWITCH_ON_DISABLED  # its outputs were ignored (controlword 0)
    assert list(link.al_state) == [8] * N and not link.al_status_code.any()  # back in OP
    fall = int(ok[219]["position"][1]) - int(ok[119]["position"][1])
    still = int(ok[219]["position"][3]) - int(ok[119]["position"][3])
    assert abs(fall) > 2000 and abs(still) <= 10, (fall, still)
    assert took_s[230] >= 0.3  # the stall
    assert link.emulator_request({"type": "stats"})["communication_faults"] == 0
    link.close()
    assert stop(process) == 0
    check_fault_log(log_path, lost)


def test_frame_loss_is_seeded(ipc_dir, processes):
    """The same seed loses the same cycles in a new session (a hello restarts the schedule)."""
    endpoint = f"ipc://{ipc_dir}/seed.sock"
    processes.append(start_emulate("--fault", "frame_loss:rate=0.2,seed=11,for=40c", endpoint=endpoint))
    patterns = []
    for _ in range(2):
        master = Master(endpoint)
        for _ in range(45):
            master.exchange(timeout_s=0.05)
        master.drain()
        patterns.append([cycle not in master.answered for cycle in range(1, 46)])
        master.close()
    assert patterns[0] == patterns[1] and 2 <= sum(patterns[0]) <= 20 and not any(patterns[0][40:])


# -- item 3: the emulator's own stall is not blamed on the master -----------------------------------
def test_sigstopped_emulator_does_not_fault_the_drives_on_resume(ipc_dir, processes):
    """A real-time `hil emulate` is stopped (SIGSTOP) for 300 ms while a master keeps sending every
    millisecond, then continued: it reads the queued outputs before it judges its watchdog, so no
    drive faults with 0x8130 (before: every drive did, on resume)."""
    endpoint = f"ipc://{ipc_dir}/stall.sock"
    processes.append(process := start_emulate("--clock", "realtime", endpoint=endpoint))
    master = Master(endpoint)
    stop_sending = threading.Event()
    codes = []  # (cycle, error codes) of every reply
    sent = [0]

    def send():
        while not stop_sending.is_set():
            sent[0] += 1
            master.socket.send(messages.pack({"type": "pdo", "cycle": sent[0], "rx": master.rx.tobytes()}))
            while master.socket.poll(0):
                reply = messages.unpack(master.socket.recv())
                if reply.get("type") == "pdo":
                    codes.append((reply["cycle"], pdo.parse_image(reply["tx"], pdo.TXPDO, N)["error_code"]))
            time.sleep(0.001)

    def wait_for(condition, timeout_s=20.0):
        deadline = time.monotonic() + timeout_s
        while not condition() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert condition()

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    wait_for(lambda: len(codes) >= 20)  # cyclic exchange has begun: the watchdog is armed
    process.send_signal(signal.SIGSTOP)
    time.sleep(0.3)
    resumed_at = sent[0]
    process.send_signal(signal.SIGCONT)
    wait_for(lambda: sum(cycle > resumed_at for cycle, _ in codes) >= 50)  # answers after the resume
    stop_sending.set()
    sender.join(5)
    codes = [c for _, c in codes]
    assert not any(np.any(c == 0x8130) for c in codes), "the emulator blamed its own stall on the master"
    counters = master.request({"type": "stats", "seq": 1})
    assert counters["communication_faults"] == 0
    master.close()


# -- item 5: a service that serves ------------------------------------------------------------------
def test_successive_masters_and_an_absurd_cycle(ipc_dir, processes):
    """A second master (hello) starts at cycle 1 again and is served; the drives keep their state
    (a parameter written by the first master, the plant's cycles). A stray pdo with a huge cycle
    number is refused, and the next valid cycle is still served."""
    endpoint = f"ipc://{ipc_dir}/service.sock"
    processes.append(start_emulate(endpoint=endpoint))
    first = Master(endpoint)
    first.sdo_write(2, cia402.QUICK_STOP_OPTION_CODE, 0, 6)
    for _ in range(50):
        assert first.exchange()["type"] == "pdo"
    plant_cycle = first.exchange()["plant_cycle"]
    first.close()

    second = Master(endpoint)
    reply = second.exchange()
    assert reply["type"] == "pdo" and reply["cycle"] == 1, reply  # before: "stale cycle 1"
    assert reply["plant_cycle"] == plant_cycle + 1
    assert second.sdo_read(2, cia402.QUICK_STOP_OPTION_CODE) == 6
    stray = second.request({"type": "pdo", "cycle": 2**40, "rx": second.rx.tobytes()})
    assert stray["type"] == "error" and "ahead" in stray["error"]
    reply = second.exchange()
    assert reply["type"] == "pdo" and reply["cycle"] == 2  # before: every PDO refused as stale
    assert second.request({"type": "stats", "seq": 5})["sessions"] == 2
    second.close()


def test_second_emulator_on_a_live_ipc_endpoint_is_refused(ipc_dir, processes):
    endpoint = f"ipc://{ipc_dir}/taken.sock"
    processes.append(start_emulate(endpoint=endpoint))
    second = start_emulate(endpoint=endpoint, expect_banner=False)
    processes.append(second)
    _, err = second.communicate(timeout=60)
    assert second.returncode == 2, err
    assert "already served" in err and one_line(err), err
    master = Master(endpoint)  # the first one still serves
    assert master.exchange()["type"] == "pdo"
    master.close()


def test_stale_ipc_socket_file_is_replaced(ipc_dir, processes):
    path = ipc_dir / "stale.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.close()  # the file stays, nobody listens (an emulator that was killed)
    processes.append(start_emulate(endpoint=f"ipc://{path}"))
    master = Master(f"ipc://{path}")
    assert master.exchange()["type"] == "pdo"
    master.close()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_remote_tcp_bind_needs_allow_remote(processes):
    endpoint = f"tcp://0.0.0.0:{free_port()}"
    refused = start_emulate(endpoint=endpoint, expect_banner=False)
    processes.append(refused)
    _, err = refused.communicate(timeout=60)
    assert refused.returncode == 2 and "unauthenticated" in err and "--allow-remote" in err, err
    assert one_line(err), err
    processes.append(allowed := start_emulate("--allow-remote", endpoint=endpoint))
    master = Master(endpoint.replace("0.0.0.0", "127.0.0.1"))
    assert master.exchange()["type"] == "pdo"
    master.close()
    assert stop(allowed) == 0


@pytest.mark.parametrize(
    "args, words",
    [
        (["--endpoint", "nonsense"], ["--endpoint", "'nonsense'", "ipc://"]),
        (["--endpoint", "tcp://127.0.0.1:notaport"], ["--endpoint", "cannot bind"]),
        (["--transport", "ethercat", "--ifname", "nosuch0"], ["--ifname", "'nosuch0'", "no such"]),
    ],
)
def test_bad_endpoint_or_ifname_is_one_line(args, words):
    result = subprocess.run(
        [sys.executable, "-m", "hil.cli", "emulate", str(DRIVES), *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2, result.stderr
    assert one_line(result.stderr), result.stderr
    for word in words:
        assert word in result.stderr, (word, result.stderr)


# -- EtherCAT, in process -----------------------------------------------------------------------------
@pytest.fixture
def ecat_emulator():
    from drive_emulator.ethercat.testing import make_emulator

    emulator = make_emulator(extra_objects=True)
    yield emulator
    emulator.close()


def _op_master(emulator, faults=None):
    from test_ethercat_units import MiniMaster

    from drive_emulator.ethercat.chain import EscChain

    chain = EscChain(emulator, faults=faults)
    master = MiniMaster(chain)
    master.bring_to_op()
    return chain, master


def _lrw(master, rx):
    from drive_emulator.ethercat import frame as fr
    from drive_emulator.ethercat.frame import Cmd

    master.idx = (master.idx + 1) & 0xFF
    request = fr.build_frame([(Cmd.LRW, master.idx, 0, 0, rx.tobytes() + bytes(15 * N))])
    reply = master.chain.handle_frame(request)
    if reply is None:
        return None, None
    d = fr.parse_reply(reply)[0]
    return np.frombuffer(d.data[7 * N :], dtype=pdo.TXPDO), d.wkc


def test_ethercat_drive_fault_posts_a_coe_emergency_and_op_loss_shortens_the_wkc(ecat_emulator):
    from drive_emulator.faults import FaultLog, FaultSchedule, parse_faults

    specs = [
        "drive_fault:joint=2,code=0x7305,at=5c",
        "op_loss:joint=4,code=0x001A,at=10c",
        "frame_loss:rate=1,at=15c,for=2c",
    ]
    log = FaultLog(None)
    schedule = FaultSchedule(parse_faults(specs, N, 0.001), ecat_emulator, log, transport="ethercat")
    chain, master = _op_master(ecat_emulator, schedule)
    rx = pdo.rx_image(N)
    rx["mode"] = cia402.MODE_CST
    rx["controlword"] = 0x06
    results = [_lrw(master, rx) for _ in range(20)]
    # injected at cycle 5; the ESC answers cycle 5 from its buffers before the plant period in
    # which the fault happens, so cycle 6's inputs carry it (EtherCAT chain.py: answer first)
    assert results[5][0]["error_code"][1] == 0 and results[6][0]["error_code"][1] == 0x7305
    # the emergency waits in joint 2's SM1: CoE service 1, error code 0x7305, error register 0x01
    data, wkc = master.fprd(0x1002, 0x1080, 128)
    assert wkc == 1
    assert data[5] & 0x0F == 0x03 and struct.unpack_from("<H", data, 6)[0] >> 12 == 1
    assert struct.unpack_from("<HB", data, 8) == (0x7305, 0x01)
    assert results[9][1] == 3 * N and results[10][1] == 3 * N - 2  # SAFE-OP: inputs only
    status, _, code = struct.unpack("<HHH", master.fprd(0x1004, 0x0130, 6)[0])
    assert (status, code) == (0x14, 0x001A)
    assert results[14][0] is not None and results[15] == (None, None) and results[16] == (None, None)
    assert results[17][0] is not None and chain.stats["injected_drops"] == 2
    assert [e["cycle"] for e in log.events if e["event"] == "drop"] == [15, 16]


def test_mailbox_queue_is_bounded_and_counts_what_it_drops(ecat_emulator):
    """A master that floods SM0 and never reads SM1: at most MAILBOX_QUEUE_MAX replies wait, the
    rest are dropped and counted (before: the queue grew without bound)."""
    from test_ethercat_units import MiniMaster

    from drive_emulator.ethercat.chain import EscChain
    from drive_emulator.ethercat.esc import MAILBOX_QUEUE_MAX, PREOP

    chain = EscChain(ecat_emulator)
    master = MiniMaster(chain)
    master.enumerate()
    master.configure_mailbox(0x1001)
    master.request_state(0x1001, PREOP | 0x10)
    upload = struct.pack("<HBHBI", 0x2000, 0x40, cia402.RATED_TORQUE, 0, 0)
    for i in range(200):
        mbx = struct.pack("<HHBB", len(upload), 0, 0, 0x03 | (i % 7 + 1) << 4) + upload
        assert master.fpwr(0x1001, 0x1000, mbx.ljust(128, b"\x00")) == 1
    esc = chain.escs[0]
    assert len(esc._replies) == MAILBOX_QUEUE_MAX
    assert esc.mailbox_drops == 200 - 1 - MAILBOX_QUEUE_MAX  # one reply sits in SM1


def test_in_real_time_a_fault_comes_at_its_time_however_few_frames_the_master_sends():
    """CI once saw a starved real-time master send 851 frames in 3.7 s: a fault "at=1s" counted in
    frames never came and the run ended 0. In real time the schedule runs on the plant's clock."""
    from drive_emulator.ethercat.testing import make_emulator
    from drive_emulator.faults import FaultSchedule, parse_faults
    from drive_emulator.zmq_server import EmulatorService
    from transport import messages

    def pdo_request(cycle: int) -> bytes:
        return messages.pack({"type": "pdo", "cycle": cycle, "rx": pdo.rx_image(N).tobytes()})

    for clock, fault_seen in (("realtime", True), ("lockstep", False)):
        emulator = make_emulator()
        try:
            faults = parse_faults(["drive_fault:joint=2,code=0x7305,at=20c"], N, 0.001)
            service = EmulatorService(emulator, clock=clock, faults=FaultSchedule(faults, emulator))
            service.handle(messages.pack({"type": "hello"}), 0.0)
            service.handle(pdo_request(1), 0.0)
            for _ in range(30):  # 30 plant ticks while the master sends nothing (real time's own clock)
                emulator.step()
            service.handle(pdo_request(2), 0.0)
            emulator.step()
            reply = messages.unpack(service.handle(pdo_request(3), 0.0))
            tx = pdo.parse_image(reply["tx"], pdo.TXPDO, N)
            assert (tx["error_code"][1] == 0x7305) == fault_seen, (clock, tx["error_code"])
        finally:
            emulator.close()
