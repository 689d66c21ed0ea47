"""`hil bench`: timing of the 1 kHz loop and of its parts, all measured in one run on this machine.

(a) ``realtime``  — a real-time run of N seconds (default 60): PPC+STDO along the scenario's curve
    (laps added to fill N s) against a `hil emulate --clock realtime` process; lateness, cycle time,
    overruns and skipped ticks from its cycle log.
(b) ``cyclictest`` — rt-tests' cyclictest for the same N seconds, started beside (a) (same
    scheduling policy, priority and mlockall as the loop got); p50/p99/p99.9 from its 1 µs
    histogram, max as it reports. None if cyclictest is not installed
    (``apt-get install rt-tests``).
(c) ``lockstep_x_realtime`` — lockstep speed (simulated s per wall s) of the same loop with the
    emulator in this process (``inprocess``) and in its own process over ZeroMQ (``zmq``).
(a') ``realtime_live`` — (a) again for the same N seconds with the live feed serving its log and a
    WebSocket client subscribed to every channel (each its own process, as `hil run --live` with
    Foxglove attached), and its lateness/cycle-time p99 over (a)'s; ``--no-live`` skips it.
(c) ``lockstep_x_realtime`` also over shared memory (``shm``; ``shm_no_spin`` with spin_us 0;
    ``shm_before_step`` with [transport].lockstep_answer = "before_step", the plant stepping beside
    the controller's compute); ``lockstep_wall_cycle_us`` is the wall time per cycle of each
    (period ÷ x_realtime, everything the loop does).
(d) ``parts_us`` — the pieces: each law's step, the plant step, the whole emulator step (its
    ``exchange``, timed in alternating blocks with its PyBullet floor; ``emulator_step_in_loop`` is
    the same step inside the in-process lockstep loop, with the caches the controller left), the
    ZeroMQ and shared-memory exchange round trips (back-to-back, and paced in (a)), the lockstep
    exchange (round trip + emulator step), the loop's own read and log-copy time.
(e) ``floors_us`` — what each part cannot go below, measured in the same run: pinocchio's crba +
    rnea (the two calls PPC+STDO needs), a bare PyBullet step + joint-state read on the emulator's
    world, a bare ZeroMQ echo and a bare shared-memory spin echo between two processes;
    ``ratios`` — each part ÷ its floor (p50), and each lockstep wall cycle ÷ the sum of its floors
    (``floor_sums_us``: compute floors, plus the transport's echo across a process boundary).

Every figure is an observation of one run on a shared machine (other processes, the hypervisor):
compare ratios within one run; no figure here is asserted anywhere.

``--transport ethercat`` (root) runs hil/ethercat_bench.py instead: LRW round trip of
6 emulated drives on its own veth pair at 1 kHz, with overruns.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from controller.laws import LAW_NAMES, make_law
from controller.trajectory import build_reference
from hil.config import CycleOptions, Scenario
from hil.cyclelog import CycleLogWriter, read_cycle_log
from hil.cyclic import track
from hil.runner import CyclicBringUp, DriveSession, load_model, scenario_law
from hil.stats import timing_summary
from hilbase.rt import helper_env
from transport import al, pdo

CYCLICTEST = "cyclictest"
HIST_MAX_US = 20_000


# ------------------------------------------------------------------------------ helpers
def _p(values_ns, scale: float = 1e3) -> dict:
    """p50/p99 of ns values in µs (plus p999 and max)."""
    a = np.asarray(values_ns, dtype=np.float64) / scale
    if a.size == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None}
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p999": float(p999), "max": float(a.max())}


def _time_calls(fn, n: int) -> np.ndarray:
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
    return out


class InProcessLink:
    """The emulator in this process behind the Link interface (lockstep: exchange = one step)."""

    pipelined = False  # one call steps the plant and answers
    answer_timeout_s = 0.0  # answers within the call

    def __init__(self, emulator, lockstep_answer: str = "after_step") -> None:
        self.emulator = emulator
        self.lockstep_answer = lockstep_answer
        self.n_drives = emulator.n_drives
        self.drive_names = list(emulator.drive_names)
        self.is_open = False
        # no bus and no faults in between: every drive is always in OP (transport/link.py)
        self.al_state = np.full(self.n_drives, al.OP, dtype=np.uint8)
        self.al_status_code = np.zeros(self.n_drives, dtype=np.uint16)

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def read_parameter(self, drive: int, index: int, subindex: int = 0):
        return self.emulator.object_dictionary(drive).read(index, subindex)

    def write_parameter(self, drive: int, index: int, subindex: int, value: int) -> None:
        self.emulator.object_dictionary(drive).write(index, subindex, value)

    def exchange(self, rx: np.ndarray) -> np.ndarray:
        if self.lockstep_answer == "after_step":
            return self.emulator.exchange(rx)
        tx = pdo.copy_image(self.emulator.tx)  # the inputs before the outputs act, as the servers answer
        self.emulator.set_outputs(rx)
        self.emulator.step()
        return tx


class InProcessSession(CyclicBringUp):
    """A DriveSession with the emulator in this process (lockstep only)."""

    clock = "lockstep"

    def __init__(self, scenario: Scenario, payload_kg: float, payload_com_m=None) -> None:
        from drive_emulator.config import load_emulator_config
        from drive_emulator.emulator import DriveEmulator

        self.scenario = scenario
        self.n = len(scenario.joint_names)
        config = load_emulator_config(
            scenario.emulator_path, payload_mass_kg=payload_kg, payload_com_m=payload_com_m
        )
        home = np.array(scenario.section("trajectory")["home_q_rad"], dtype=float)
        self.emulator = DriveEmulator(config, initial_q=home)
        self.lockstep_answer = (
            "before_step" if scenario.cycle.answers_before_step("lockstep") else "after_step"
        )
        self.link = InProcessLink(self.emulator, self.lockstep_answer)
        self.started = False

    def __enter__(self) -> InProcessSession:
        return self

    def __exit__(self, *exc) -> None:
        self.emulator.close()


def long_reference(scenario: Scenario, seconds: float):
    """The scenario's reference with enough laps of the curve to fill `seconds`."""
    table = dict(scenario.section("trajectory"))
    lap_s = float(table["period_s"])
    fixed_s = 4.0  # approach + settle + ramps, generously
    table["laps"] = max(int(table.get("laps", 1)), int(math.ceil(max(seconds - fixed_s, 0) / lap_s)) + 1)
    return build_reference(scenario.urdf_path, scenario.flange_frame, table, scenario.period_s)


def _metadata(
    scenario: Scenario, controller: str, payload_kg: float, reference, clock: str, purpose: str
) -> dict:
    return {
        "controller": controller,
        "payload_kg": payload_kg,
        "scenario": str(scenario.path),
        "period_s": scenario.period_s,
        "clock": clock,
        "purpose": purpose,
        "curve_start_index": reference.curve_start_index,
        "curve_end_index": getattr(reference, "curve_end_index", -1),
        "joints": scenario.joint_names,
    }


# ------------------------------------------------------------------------------ cyclictest
class Cyclictest:
    """cyclictest in the background: one thread, clock_nanosleep, 1 µs histogram."""

    def __init__(
        self,
        seconds: float,
        interval_us: int = 1000,
        priority: int | None = None,
        mlock: bool = False,
        executable: str | None = None,
    ) -> None:
        self.executable = executable or shutil.which(CYCLICTEST)
        self.interval_us = interval_us
        self.process = None
        self.command: list[str] = []
        self.error: str | None = None
        if self.executable is None:
            self.error = "cyclictest not found (install rt-tests: apt-get install rt-tests)"
            return
        self.command = [
            self.executable,
            "-q",
            "-i",
            str(interval_us),
            "-h",
            str(HIST_MAX_US),
            "-D",
            f"{max(1, int(round(seconds)))}",
            "-p",
            str(priority or 0),
        ]
        if mlock:
            self.command.append("-m")
        self.process = subprocess.Popen(
            self.command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )

    def result(self, timeout_s: float = 30.0) -> dict | None:
        if self.process is None:
            return None
        try:
            out, err = self.process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            out, err = self.process.communicate()
        if self.process.returncode != 0:
            self.error = f"cyclictest exited with {self.process.returncode}: {err.strip()[-300:]}"
            return None
        parsed = parse_cyclictest_histogram(out, self.interval_us)
        if parsed is None:
            self.error = "cyclictest printed no histogram"
        return parsed


def parse_cyclictest_histogram(text: str, period_us: float = 1000.0) -> dict | None:
    """cyclictest -h output → {"p50", "p99", "p999", "max", "min", "count", "overflows",
    "late_fraction"} in µs; late_fraction = share of wakes ≥ one period late (the floor under the
    loop's overruns: a wake that late leaves no time for the cycle's work).

    Percentiles use numpy's linear definition over the samples as the histogram holds them (1 µs
    bins, samples at the bin's value); overflows (≥ the histogram range) count as the range end.
    """
    bins: list[tuple[int, int]] = []
    values: dict[str, int] = {}
    for line in text.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)\s*$", line)
        if m:
            bins.append((int(m.group(1)), int(m.group(2))))
            continue
        m = re.match(r"^# (Total|Min Latencies|Max Latencies|Histogram Overflows):\s+(\d+)", line)
        if m:
            values[m.group(1)] = int(m.group(2))
    if not bins:
        return None
    us = np.array([b for b, _ in bins], dtype=np.float64)
    counts = np.array([c for _, c in bins], dtype=np.int64)
    over = values.get("Histogram Overflows", 0)
    samples = np.repeat(us, counts)
    if over:
        samples = np.concatenate([samples, np.full(over, float(HIST_MAX_US))])
    if samples.size == 0:
        return None
    p50, p99, p999 = np.percentile(samples, [50, 99, 99.9])
    return {
        "p50": float(p50),
        "p99": float(p99),
        "p999": float(p999),
        "max": float(values.get("Max Latencies", samples.max())),
        "min": float(values.get("Min Latencies", samples.min())),
        "count": int(samples.size),
        "overflows": int(over),
        "late_fraction": float(np.count_nonzero(samples >= period_us) / samples.size),
    }


# ------------------------------------------------------------------------------ (a) + (b)
def realtime_run(
    scenario: Scenario,
    seconds: float,
    controller: str = "ppc_stdo",
    payload_kg: float | None = None,
    log_path: Path | None = None,
    options: CycleOptions | None = None,
    cyclictest: bool = True,
    progress=None,
    live: bool = False,
    transport: str | None = None,
) -> dict:
    """A real-time run of `seconds` against an emulator process (over ``transport``, zmq or shm;
    None: the scenario's link); cyclictest beside it.

    ``live``: with the live feed (hil/live.py) serving the log and a WebSocket client subscribed
    to every channel, each in its own process, as `hil run --live` with Foxglove attached."""
    experiment = scenario.section("experiment")
    if payload_kg is None:
        payload_kg = float(experiment.get("payloads_kg", [0.0])[0])
    opts = options if options is not None else scenario.cycle
    opts = dataclasses.replace(opts, max_skipped_fraction=1.0)  # a machine that misses is the figure
    reference = long_reference(scenario, seconds)
    model, _ = load_model(scenario, "auto")
    law = scenario_law(scenario, controller, model, clock="realtime")
    cycles = int(round(seconds / scenario.period_s))
    ct = None
    server = client = None
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        path = Path(log_path) if log_path is not None else Path(tmp) / "realtime.cyclelog"
        try:
            if live:
                server, client = _live_feed_and_client(path, seconds)
            session = DriveSession(
                scenario,
                payload_kg,
                experiment.get("payload_com_m"),
                scenario.section("trajectory")["home_q_rad"],
                clock="realtime",
                transport=transport,
            )
            with session:
                with CycleLogWriter(
                    path,
                    session.n,
                    _metadata(scenario, controller, payload_kg, reference, "realtime", "bench"),
                ) as writer:
                    if cyclictest:
                        root = os.geteuid() == 0
                        ct = Cyclictest(
                            seconds,
                            int(round(scenario.period_s * 1e6)),
                            priority=opts.rt_priority if root else None,
                            mlock=opts.lock_memory and root,
                        )
                    stats = track(
                        session,
                        law,
                        reference,
                        writer,
                        progress,
                        clock="realtime",
                        cycles=cycles,
                        options=opts,
                        bring_up=lambda: session.start(model.gravity),
                    )
            ct_result = ct.result(timeout_s=seconds + 30) if ct is not None else None
            live_client = _client_result(server, client)
        finally:
            if ct is not None and ct.process is not None and ct.process.poll() is None:
                ct.process.kill()
                ct.process.wait()
            if client is not None and client.poll() is None:
                client.kill()
                client.wait()
            if server is not None:
                server.kill()
        log = read_cycle_log(path)
    period_ns = int(round(scenario.period_s * 1e9))
    summary = timing_summary(log["lateness_ns"], log["cycle_ns"], log["overrun"], log["skipped"], period_ns)
    result = {
        "seconds": seconds,
        "transport": session.transport,
        "cycles": len(log),
        "controller": controller,
        "lateness_us": _p(log["lateness_ns"]),
        "cycle_us": _p(log["cycle_ns"]),
        "overruns": summary["overruns"],
        "overrun_fraction": summary["overrun_fraction"],
        "skipped": summary["skipped_ticks"],
        "read_us": _p(log["read_ns"]),
        "compute_us": _p(log["compute_ns"]),
        "write_us": _p(log["write_ns"]),
        "dropped_records": log.dropped,
        "settings": {s.name: {"applied": s.applied, "detail": s.detail} for s in stats.settings},
        "cyclictest": ct_result,
        "cyclictest_command": " ".join(ct.command) if ct is not None and ct.command else None,
        "cyclictest_error": ct.error if ct is not None else "not run",
        "live_client": live_client,
    }
    return result


def _live_feed_and_client(log_path: Path, seconds: float):
    """The live server following log_path, and a client process subscribed to all it serves."""
    from hil.live import LiveProcess

    server = LiveProcess(log_path, "127.0.0.1:0")
    listen = server.url.removeprefix("ws://")
    client = subprocess.Popen(
        [sys.executable, "-m", "hil.live", "watch", listen, "--seconds", repr(seconds + 60.0)],
        stdout=subprocess.PIPE,
        text=True,
        env=helper_env(),
    )
    return server, client


def _client_result(server, client) -> dict | None:
    """What the client received: it ends when the server closes after the log's footer."""
    if client is None:
        return None
    server.wait(30.0)
    out, _ = client.communicate(timeout=30.0)
    return json.loads(out) if out.strip() else {"messages": 0, "by_topic": {}}


# ------------------------------------------------------------------------------ (c) lockstep
def lockstep_speed(
    scenario: Scenario,
    transport: str,
    seconds_sim: float = 5.0,
    controller: str = "ppc_stdo",
    payload_kg: float | None = None,
    reference=None,
) -> dict:
    """Simulated seconds per wall second of the loop (track only, not start-up), lockstep.

    transport: "inprocess" (emulator in this process), "zmq" or "shm" (`hil emulate` process).
    Returns {"x_realtime", "cycles", "wall_s", and the loop's timing parts from its log}.
    """
    experiment = scenario.section("experiment")
    if payload_kg is None:
        payload_kg = float(experiment.get("payloads_kg", [0.0])[0])
    if reference is None:
        reference = long_reference(scenario, seconds_sim)
    model, _ = load_model(scenario, "auto")
    law = scenario_law(scenario, controller, model, clock="lockstep")
    cycles = int(round(seconds_sim / scenario.period_s))
    session: InProcessSession | DriveSession
    if transport == "inprocess":
        session = InProcessSession(scenario, payload_kg, experiment.get("payload_com_m"))
    elif transport in ("zmq", "shm"):
        session = DriveSession(
            scenario,
            payload_kg,
            experiment.get("payload_com_m"),
            scenario.section("trajectory")["home_q_rad"],
            transport=transport,
            clock="lockstep",
        )
    else:
        raise ValueError(f"transport = {transport!r}; expected inprocess, zmq or shm")
    plant_ns: list[int] = []
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        path = Path(tmp) / f"lockstep-{transport}.cyclelog"
        with session:
            if isinstance(session, InProcessSession):  # time every plant step of the run (~0.2 µs added)
                plant = session.emulator.plant
                name = "step_rigid" if plant.joints is None else "step"  # what the emulator calls
                plant_step, clock = getattr(plant, name), time.perf_counter_ns

                def timed_step(*args, _step=plant_step, _clock=clock, _out=plant_ns.append):
                    t0 = _clock()
                    _step(*args)
                    _out(_clock() - t0)

                vars(plant)[name] = timed_step  # an instance attribute shadows the method, this run only
            with CycleLogWriter(
                path,
                session.n,
                _metadata(scenario, controller, payload_kg, reference, "lockstep", f"bench {transport}"),
            ) as writer:
                session.start(model.gravity)
                del plant_ns[:]
                stats = track(session, law, reference, writer, clock="lockstep", cycles=cycles)
        log = read_cycle_log(path)
    log_ns = log["cycle_ns"] - log["read_ns"] - log["compute_ns"] - log["write_ns"]
    out = {
        "x_realtime": stats.ticks * scenario.period_s / stats.wall_s,
        "cycles": stats.cycles,
        "wall_s": stats.wall_s,
        "read_us": _p(log["read_ns"]),
        "compute_us": _p(log["compute_ns"]),
        "write_us": _p(log["write_ns"]),
        "log_us": _p(log_ns),
        "cycle_us": _p(log["cycle_ns"]),
        "states": {k: np.array(log[k][: min(len(log), 5000)]) for k in ("q", "qd", "q_d", "qd_d", "qdd_d")},
    }
    if plant_ns:
        out["plant_step_us"] = _p(plant_ns)
        out["emulator_step_us"] = out["write_us"]  # in-process, the exchange is the emulator's step
    return out


# ------------------------------------------------------------------------------ (d) parts
def controller_steps_and_floor(
    scenario: Scenario, states: dict, blocks: int = 25, block: int = 200
) -> tuple[dict, dict]:
    """law.step per law on recorded states (q, q̇, references of a lockstep run), and its floor:
    pin.crba(q) + pin.rnea(q_d, q̇_d, 0) on the controller's model (the two pinocchio calls PPC+STDO
    needs) on the same states, nothing else; timed in alternating blocks of ``block`` calls, so a
    slow phase of the machine hits all alike. Returns ({law: µs}, floor µs)."""
    import pinocchio as pin

    model, _ = load_model(scenario, "auto")
    delay = scenario.cycle.command_delay_cycles
    m = len(states["q"])
    args = [
        tuple(np.ascontiguousarray(states[k][i % m]) for k in ("q", "qd", "q_d", "qd_d", "qdd_d"))
        for i in range(min(blocks * block, m))
    ]
    pin_model, data = model.pin_model, model.pin_model.createData()
    zero = np.zeros(pin_model.nv)
    crba, rnea = pin.crba, pin.rnea

    def floor(i: int) -> None:
        q, _, q_d, qd_d, _ = args[i % len(args)]
        crba(pin_model, data, q)
        rnea(pin_model, data, q_d, qd_d, zero)

    steps = {}
    for name in LAW_NAMES:
        law = make_law(
            name, model, scenario.period_s, scenario.controller_gains(name), input_delay_steps=delay
        )
        law.reset(states["q"][0], states["qd"][0])
        for a in args[:50]:  # warm up
            law.step(*a)
        law.reset(states["q"][0], states["qd"][0])
        steps[name] = lambda i, law=law: law.step(*args[i % len(args)])
    calls: dict[str, list] = {name: [] for name in ("floor", *steps)}
    for k in range(blocks):
        calls["floor"].append(_time_calls(lambda i, k=k: floor(k * block + i), block))
        for name, step in steps.items():
            calls[name].append(_time_calls(lambda i, k=k, step=step: step(k * block + i), block))
    timed = {name: _p(np.concatenate(ns)) for name, ns in calls.items()}
    return {name: timed[name] for name in steps}, timed["floor"]


def zmq_round_trip(scenario: Scenario, n: int = 3000, transport: str = "zmq") -> dict:
    """The link's exchange back-to-back against an emulator on its real-time clock (the answer
    carries the latest inputs; no plant step inside the round trip), drives disabled."""
    session = DriveSession(
        scenario,
        0.0,
        None,
        scenario.section("trajectory")["home_q_rad"],
        transport=transport,
        clock="realtime",
    )
    with session:
        session.start()
        link, rx = session.link, session.rx
        link.answer_timeout_s = link.timeout_ms / 1000  # measure every answer, late ones too
        for _ in range(200):
            link.exchange(rx)
        t = _time_calls(lambda i: link.exchange(rx), n)
    return _p(t)


_ECHO_SERVER = """
import sys, zmq
from transport import messages
ctx = zmq.Context.instance(); sock = ctx.socket(zmq.ROUTER); sock.setsockopt(zmq.LINGER, 0)
sock.bind(sys.argv[1]); print("ready", flush=True)
while True:
    frames = sock.recv_multipart()
    m = messages.unpack(frames[-1])
    if m["type"] == "stop":
        break
    sock.send_multipart(frames[:-1] + [messages.pack({"type": "pdo", "cycle": m["cycle"], "tx": b"x" * 90,
                                                      "plant_cycle": 0})])
"""


def zmq_echo(n: int = 3000) -> dict:
    """The transport floor: the link's request/reply (msgpack both ways, DEALER/ROUTER over ipc)
    against a 10-line echo server process that does nothing else, back-to-back."""
    import sys

    import zmq

    from transport import messages

    endpoint = f"ipc://{tempfile.gettempdir()}/hil-echo-{os.getpid()}.sock"
    server = subprocess.Popen(
        [sys.executable, "-c", _ECHO_SERVER, endpoint], stdout=subprocess.PIPE, text=True, env=helper_env()
    )
    assert server.stdout is not None  # stdout=PIPE
    try:
        server.stdout.readline()
        sock: zmq.Socket[bytes] = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(endpoint)
        rx = pdo.rx_image(6).tobytes()

        def once(i: int) -> None:
            sock.send(messages.pack({"type": "pdo", "cycle": i, "rx": rx}))
            if not sock.poll(2000):
                raise TimeoutError("echo server did not answer")
            messages.unpack(sock.recv())

        for i in range(200):
            once(i)
        t = _time_calls(once, n)
        sock.send(messages.pack({"type": "stop"}))
        sock.close(linger=100)
    finally:
        try:
            server.wait(5)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        Path(endpoint[len("ipc://") :]).unlink(missing_ok=True)
    return _p(t)


_SHM_ECHO_SERVER = """
import mmap, sys
fd = open(sys.argv[1], "r+b"); m = mmap.mmap(fd.fileno(), 4096); w = memoryview(m).cast("I")
reply = b"x" * 90
print("ready", flush=True)
seen = 0
while True:
    while w[0] == seen:
        pass
    seen = w[0]
    if seen == 0xFFFFFFFF:
        break
    request = m[64:106]  # the 6 drives' RxPDO
    m[256:346] = reply  # their TxPDO
    w[1] = seen
"""


def shm_echo(n: int = 3000) -> dict:
    """The shared-memory floor: two bare processes handing a 42-byte request and a 90-byte reply
    back and forth through a mapped file, each spinning on a sequence number (no link, no futex)."""
    import mmap
    import sys

    path = Path("/dev/shm") / f"hil-echo-{os.getpid()}"
    path.write_bytes(bytes(4096))
    server = subprocess.Popen(
        [sys.executable, "-c", _SHM_ECHO_SERVER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        env=helper_env(),
    )
    assert server.stdout is not None  # stdout=PIPE
    try:
        server.stdout.readline()
        with open(path, "r+b") as handle:
            mapping = mmap.mmap(handle.fileno(), 4096)
            words = memoryview(mapping).cast("I")
            request = bytes(42)
            deadline_s = [0.0]

            def once(i: int) -> None:
                seq = i + 1
                mapping[64:106] = request
                words[0] = seq
                while words[1] != seq:
                    if time.monotonic() > deadline_s[0]:
                        raise TimeoutError("shared-memory echo did not answer")
                bytes(mapping[256:346])

            deadline_s[0] = time.monotonic() + 60.0
            for i in range(200):
                once(i)
            t = _time_calls(lambda i: once(i + 200), n)
            words[0] = 0xFFFFFFFF
            words.release()
            mapping.close()
    finally:
        try:
            server.wait(5)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        path.unlink(missing_ok=True)
    return _p(t)


# ------------------------------------------------------------------------------ floors
def _enabled_emulator(scenario: Scenario):
    """The scenario's emulator in this process, every drive in Operation enabled (CST) holding the
    arm at home, and the RxPDO that holds it."""
    from drive_emulator.config import load_emulator_config
    from drive_emulator.emulator import DriveEmulator

    config = load_emulator_config(scenario.emulator_path)
    home = np.array(scenario.section("trajectory")["home_q_rad"], dtype=float)
    emulator = DriveEmulator(config, initial_q=home)
    n = emulator.n_drives
    hold = emulator.plant.inverse_dynamics(home, np.zeros(n), np.zeros(n))
    rx = pdo.rx_image(n)
    rx["mode"] = 10  # CST
    rx["target_torque"] = np.round(hold / emulator.scaling.nm_per_permille).astype(np.int16)
    for controlword in (0x06, 0x07, 0x0F):  # shutdown, switch on, enable operation
        rx["controlword"] = controlword
        emulator.exchange(rx)
    return emulator, rx, hold


def emulator_and_pybullet_floor(scenario: Scenario, blocks: int = 30, block: int = 100) -> tuple[dict, dict]:
    """The emulator's lockstep step (``exchange``: outputs in, drives, friction, plant, sampling,
    inputs out) and its floor, PyBullet alone on the emulator's own world (same URDF, period,
    joints: torques in, one stepSimulation, the joint states read — no drive, friction or checks),
    timed the same way: alternating blocks of ``block`` calls of each, so both run with warm caches
    and a slow phase of the machine hits both alike. Returns (emulator step, floor), µs."""
    import pybullet as p

    emulator, rx, _ = _enabled_emulator(scenario)
    bare, _, hold = _enabled_emulator(scenario)
    try:
        plant = bare.plant
        plant.set_brakes(np.zeros(plant.n, dtype=bool), bare.brake_torque_nm)
        body, joints, client = plant.body, plant.joint_indices, plant.client
        torques = hold.tolist()
        set_torques, step, states = p.setJointMotorControlArray, p.stepSimulation, p.getJointStates
        torque_control = p.TORQUE_CONTROL

        def floor(i: int) -> None:
            set_torques(body, joints, torque_control, forces=torques, physicsClientId=client)
            step(physicsClientId=client)
            states(body, joints, physicsClientId=client)

        def emulator_step(i: int, exchange=emulator.exchange) -> None:
            exchange(rx)

        floor_ns, step_ns = [], []
        for _ in range(blocks):
            floor_ns.append(_time_calls(floor, block))
            step_ns.append(_time_calls(emulator_step, block))
        return _p(np.concatenate(step_ns)), _p(np.concatenate(floor_ns))
    finally:
        emulator.close()
        bare.close()


def _with_transport(scenario: Scenario, **keys) -> Scenario:
    """The scenario with these [transport] keys replaced (spin_us: shared memory, 0 = futex only, no
    spin; lockstep_answer)."""
    import copy

    from hil.config import apply_overrides

    changed = copy.deepcopy(scenario)
    changed.raw.setdefault("transport", {}).update(keys)
    apply_overrides(changed, [])  # the options read at load (CycleOptions) read again
    return changed


def _ratio(part: dict | None, floor: dict | None, key: str = "p50") -> float | None:
    if not part or not floor or part.get(key) is None or not floor.get(key):
        return None
    return float(part[key] / floor[key])


# ------------------------------------------------------------------------------ all
def run_bench(
    scenario: Scenario,
    seconds: float = 60.0,
    progress=None,
    say=None,
    cyclictest: bool = True,
    lockstep_seconds: float = 20.0,
    live: bool = True,
    transport: str | None = None,
) -> dict:
    """Everything of `hil bench` in one run; see the module docstring. Returns the JSON dict.
    ``live``: a second real-time run with the live feed and a connected client (hil/live.py)."""
    say = say or (lambda text: None)
    from hilbase.rt import hold_dma_latency

    dma_fd = hold_dma_latency()  # every part measured with the CPUs kept out of deep idle states
    try:
        return _run_bench(
            scenario,
            seconds,
            progress,
            say,
            cyclictest,
            lockstep_seconds,
            dma_fd is not None,
            live,
            transport,
        )
    finally:
        if dma_fd is not None:
            os.close(dma_fd)


def _run_bench(
    scenario, seconds, progress, say, cyclictest, lockstep_seconds, dma_held, live=True, transport=None
) -> dict:
    say(f"lockstep in-process ({lockstep_seconds:g} simulated s) ...")
    reference = long_reference(scenario, lockstep_seconds)
    inproc = lockstep_speed(scenario, "inprocess", lockstep_seconds, reference=reference)
    say(f"lockstep over ZeroMQ ({lockstep_seconds:g} simulated s) ...")
    zmq_run = lockstep_speed(scenario, "zmq", lockstep_seconds, reference=reference)
    say(f"lockstep over shared memory ({lockstep_seconds:g} simulated s), spinning and not ...")
    shm_run = lockstep_speed(scenario, "shm", lockstep_seconds, reference=reference)
    shm_sleep_run = lockstep_speed(
        _with_transport(scenario, spin_us=0.0), "shm", lockstep_seconds, reference=reference
    )
    shm_sleep_run.pop("states")
    say(f"lockstep over shared memory answered before the step ({lockstep_seconds:g} simulated s) ...")
    shm_before_run = lockstep_speed(
        _with_transport(scenario, lockstep_answer="before_step"), "shm", lockstep_seconds, reference=reference
    )
    shm_before_run.pop("states")
    say("controller steps, round trips, floors ...")
    states = inproc.pop("states")
    steps, pinocchio_floor = controller_steps_and_floor(scenario, states)
    zmq_run.pop("states")
    shm_run.pop("states")
    rtt = zmq_round_trip(scenario)
    shm_rtt = zmq_round_trip(scenario, transport="shm")
    echo = zmq_echo()
    emulator_step, pybullet_floor = emulator_and_pybullet_floor(scenario)
    floors = {
        "pinocchio_crba_rnea": pinocchio_floor,
        "pybullet_step_read": pybullet_floor,
        "zmq_echo": echo,
        "shm_echo": shm_echo(),
    }
    say(f"real-time run, {seconds:g} s, cyclictest beside it ...")
    rt = realtime_run(scenario, seconds, cyclictest=cyclictest, progress=progress, transport=transport)
    rt_live = None
    if live:
        say(f"real-time run, {seconds:g} s, with the live feed and a WebSocket client subscribed ...")
        rt_live = realtime_run(
            scenario, seconds, cyclictest=False, progress=progress, live=True, transport=transport
        )
    keys = ("p50", "p99", "p999", "max")
    parts = {
        "controller_step": steps,
        "plant_step": inproc["plant_step_us"],
        "emulator_step": emulator_step,
        "emulator_step_in_loop": inproc["emulator_step_us"],
        "zmq_echo": echo,
        "zmq_exchange": rtt,
        "zmq_exchange_paced": rt["write_us"],
        "zmq_lockstep_exchange": zmq_run["write_us"],
        "loop_read": inproc["read_us"],
        "loop_compute": inproc["compute_us"],
        "loop_log": inproc["log_us"],
        "loop_compute_zmq": zmq_run["compute_us"],
        "loop_cycle_inprocess": inproc["cycle_us"],
        "loop_cycle_zmq": zmq_run["cycle_us"],
        "shm_exchange": shm_rtt,
        "shm_lockstep_exchange": shm_run["write_us"],
        "shm_lockstep_exchange_no_spin": shm_sleep_run["write_us"],
        "shm_lockstep_exchange_before_step": shm_before_run["write_us"],
        "loop_compute_shm": shm_run["compute_us"],
        "loop_cycle_shm": shm_run["cycle_us"],
        "loop_cycle_shm_before_step": shm_before_run["cycle_us"],
    }
    compute_floor = floors["pinocchio_crba_rnea"]["p50"] + floors["pybullet_step_read"]["p50"]
    floor_sums = {
        "inprocess": compute_floor,
        "zmq": compute_floor + floors["zmq_echo"]["p50"],
        "shm": compute_floor + floors["shm_echo"]["p50"],
    }
    # Wall time per lockstep cycle (period ÷ x_realtime): everything the loop does, the log push included.
    wall_cycle_us = {
        k: scenario.period_s / v["x_realtime"] * 1e6
        for k, v in (
            ("inprocess", inproc),
            ("zmq", zmq_run),
            ("shm", shm_run),
            ("shm_no_spin", shm_sleep_run),
            ("shm_before_step", shm_before_run),
        )
    }
    ppc = steps["ppc_stdo"]
    ratios = {  # each part ÷ its floor, p50 (p99 where named), measured in this run
        "controller_step_ppc_stdo": _ratio(ppc, floors["pinocchio_crba_rnea"]),
        "controller_step_ppc_stdo_p99": _ratio(ppc, floors["pinocchio_crba_rnea"], "p99"),
        "controller_step_ppc_stdo_p99_to_floor_p50": (
            ppc["p99"] / floors["pinocchio_crba_rnea"]["p50"] if ppc["p99"] is not None else None
        ),
        "emulator_step": _ratio(emulator_step, floors["pybullet_step_read"]),
        # in the lockstep loop, between the controller's steps (caches cold), over the warm floor
        "emulator_step_in_loop": _ratio(inproc["emulator_step_us"], floors["pybullet_step_read"]),
        "plant_step": _ratio(inproc["plant_step_us"], floors["pybullet_step_read"]),
        "zmq_exchange": _ratio(rtt, floors["zmq_echo"]),
        "shm_exchange": _ratio(shm_rtt, floors["shm_echo"]),
        "zmq_echo_to_shm_echo": _ratio(floors["zmq_echo"], floors["shm_echo"]),
        "lockstep_cycle_inprocess": wall_cycle_us["inprocess"] / floor_sums["inprocess"],
        "lockstep_cycle_zmq": wall_cycle_us["zmq"] / floor_sums["zmq"],
        "lockstep_cycle_shm": wall_cycle_us["shm"] / floor_sums["shm"],
        "lockstep_cycle_shm_no_spin": wall_cycle_us["shm_no_spin"] / floor_sums["shm"],
        "lockstep_cycle_shm_before_step": wall_cycle_us["shm_before_step"] / floor_sums["shm"],
    }
    return {
        "realtime": {
            "transport": rt["transport"],
            "lateness_us": {k: rt["lateness_us"][k] for k in keys},
            "cycle_us": {k: rt["cycle_us"][k] for k in keys},
            "overrun_fraction": rt["overrun_fraction"],
            "skipped": rt["skipped"],
            "overruns": rt["overruns"],
            "cycles": rt["cycles"],
            "seconds": seconds,
            "read_us": rt["read_us"],
            "compute_us": rt["compute_us"],
            "write_us": rt["write_us"],
            "dropped_records": rt["dropped_records"],
            "settings": rt["settings"],
        },
        "cyclictest": ({k: rt["cyclictest"][k] for k in keys} if rt["cyclictest"] else None),
        "cyclictest_detail": rt["cyclictest"],
        "cyclictest_note": rt["cyclictest_command"] if rt["cyclictest"] else rt["cyclictest_error"],
        "lockstep_x_realtime": {
            "inprocess": inproc["x_realtime"],
            "zmq": zmq_run["x_realtime"],
            "shm": shm_run["x_realtime"],
            "shm_no_spin": shm_sleep_run["x_realtime"],
            "shm_before_step": shm_before_run["x_realtime"],
        },
        "lockstep_wall_cycle_us": wall_cycle_us,
        "controller_step_us": {k: steps["ppc_stdo"][k] for k in ("p50", "p99")},
        "parts_us": parts,
        "realtime_live": _live_summary(rt, rt_live) if rt_live is not None else None,
        "floors_us": floors,
        "floor_sums_us": floor_sums,
        "ratios": ratios,
        "cpu_dma_latency_held": dma_held,
        # "compiled", or why the plant steps through pybullet's Python functions (pybullet_step.py)
        "plant_torque_step": _plant_torque_step(),
        "machine": {"cpus": os.cpu_count(), "load_avg_1min_at_end": os.getloadavg()[0]},
    }


def _plant_torque_step() -> str:
    from drive_emulator import pybullet_step

    return pybullet_step.UNAVAILABLE or "compiled"


def _live_summary(rt: dict, rt_live: dict) -> dict:
    """The with-live run beside the run without it: same figures, and their ratios."""
    keys = ("p50", "p99", "p999", "max")
    client = rt_live["live_client"] or {}
    return {
        "lateness_us": {k: rt_live["lateness_us"][k] for k in keys},
        "cycle_us": {k: rt_live["cycle_us"][k] for k in keys},
        "overruns": rt_live["overruns"],
        "overrun_fraction": rt_live["overrun_fraction"],
        "skipped": rt_live["skipped"],
        "cycles": rt_live["cycles"],
        "dropped_records": rt_live["dropped_records"],
        "client_messages": client.get("messages", 0),
        "client_messages_by_topic": client.get("by_topic", {}),
        "lateness_p99_ratio": _quotient(rt_live["lateness_us"]["p99"], rt["lateness_us"]["p99"]),
        "cycle_p99_ratio": _quotient(rt_live["cycle_us"]["p99"], rt["cycle_us"]["p99"]),
    }


def _quotient(a, b):
    return None if a is None or b is None or b == 0 else a / b


def ethercat_bench(
    seconds: float = 10.0,
    n_drives: int = 6,
    clock: str = "realtime",
    rt_priority: int | None = 80,
    scenario: Scenario | None = None,
    esi_path=None,
) -> dict:
    """LRW round trip on a veth pair hil creates and removes (root): hil/ethercat_bench.py. With a
    scenario whose [transport].bus names a bus description, the master brings that bus up (its
    mapping, its DC) and the drives are as many as it has; `esi_path` describes the emulated ESCs."""
    from hil.ethercat_bench import bench_veth

    if os.geteuid() != 0:
        raise PermissionError("hil bench --transport ethercat needs root (veth pair, raw sockets)")
    bus = None
    if scenario is not None and scenario.section("transport").get("bus"):
        from transport.bus import load_bus

        table = scenario.section("transport")

        bus = load_bus(scenario.resolve(table["bus"]), round(scenario.period_s * 1e9))
        n_drives = len(bus.drives)
    result = bench_veth(n_drives, seconds, clock, rt_priority, esi_path, bus)
    result["bus"] = None if bus is None else str(bus.source)
    result["esi"] = None if esi_path is None else str(esi_path)
    return result


def _fmt_ratio(value) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def format_bench(result: dict) -> str:
    """Human-readable report of :func:`run_bench`."""

    def row(name, st, unit="µs"):
        if st is None:
            return f"  {name:<26} (not measured)"
        cells = "".join(
            f"{k} {st[k]:>9.1f}  " for k in ("p50", "p99", "p999", "max") if st.get(k) is not None
        )
        return f"  {name:<26} {cells}{unit}"

    rt = result["realtime"]
    lines = [
        f"real-time run over {rt['transport']}: {rt['cycles']} cycles in {rt['seconds']:g} s, "
        f"overruns {rt['overruns']} "
        f"({100 * rt['overrun_fraction']:.3f} %), skipped ticks {rt['skipped']}, "
        f"dropped log records {rt['dropped_records']}",
        row("lateness", rt["lateness_us"]),
        row("cycle time", rt["cycle_us"]),
        row("  read", rt["read_us"]),
        row("  compute", rt["compute_us"]),
        row("  write (exchange)", rt["write_us"]),
    ]
    if result["cyclictest"] is not None:
        lines.append(row("cyclictest (beside it)", result["cyclictest"]))
        detail = result.get("cyclictest_detail") or {}
        if "late_fraction" in detail:
            lines.append(
                f"  {'':<26} wakes ≥ 1 period late: {100 * detail['late_fraction']:.3f} % "
                f"(the floor under overruns)"
            )
    else:
        lines.append(f"  cyclictest: null — {result.get('cyclictest_note')}")
    lines.append(
        "  set-up: " + ", ".join(f"{k} {'ON' if v['applied'] else 'off'}" for k, v in rt["settings"].items())
    )
    rl = result.get("realtime_live")
    if rl is not None:
        lines += [
            f"real-time run with the live feed and a client ({rl['client_messages']} messages received): "
            f"{rl['cycles']} cycles, overruns {rl['overruns']} ({100 * rl['overrun_fraction']:.3f} %), "
            f"skipped ticks {rl['skipped']}, dropped log records {rl['dropped_records']}",
            row("lateness", rl["lateness_us"]),
            row("cycle time", rl["cycle_us"]),
            f"  {'with / without live':<26} lateness p99 ×{_fmt_ratio(rl['lateness_p99_ratio'])}, "
            f"cycle time p99 ×{_fmt_ratio(rl['cycle_p99_ratio'])}",
        ]
    ls = result["lockstep_x_realtime"]
    lines.append(
        f"lockstep: {ls['inprocess']:.1f}x real time in-process, {ls['zmq']:.1f}x over ZeroMQ, "
        f"{ls['shm']:.1f}x over shared memory ({ls['shm_no_spin']:.1f}x without spinning, "
        f"{ls['shm_before_step']:.1f}x answered before the step)"
    )
    lines.append("parts:")
    parts = result["parts_us"]
    for law, st in parts["controller_step"].items():
        lines.append(row(f"step {law}", st))
    for key, st in parts.items():
        if key != "controller_step":
            lines.append(row(key, st))
    lines.append("floors (the same run):")
    for key, st in result["floors_us"].items():
        lines.append(row(key, st))
    lines.append("ratios to the floors (p50 unless named):")
    for key, value in result["ratios"].items():
        lines.append(f"  {key:<44} {value:6.2f}x" if value is not None else f"  {key:<44} n/a")
    return "\n".join(lines)
