"""Experiment runner: start an emulator process, bring the drives up, run one law along the
reference, log every cycle, bring the drives down, report tracking errors.

The controller side sees only what a real drive sends: it reads the scenario, the URDF (public) and
the identified model file; it hands the emulator's configuration to the emulator process as a path
and never opens it.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Generator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.cia402_master import SHUTDOWN, EnableSequence, ResetBudget, reset_refusal
from controller.laws import make_law
from controller.model import RigidBodyModel
from controller.trajectory import Reference, ShiftedReference, build_reference, rerun_reference_steps
from hil.clock import DeadlineClock
from hil.config import FaultOptions, Scenario, transport_kind
from hil.cyclelog import CycleLogWriter
from hil.cyclic import BusLost, stop_drives, sync0_servo, track
from hilbase.errors import ConfigError, HilError
from hilbase.rt import helper_env
from transport import cia402, pdo
from transport.errors import LinkError, LinkLost, error_text
from transport.scaling import DriveScaling
from transport.shm_link import ShmLink, default_spin_us, segment_path
from transport.zmq_link import ZmqLink

ENABLE_TIMEOUT_CYCLES = 2000
MAX_PAYLOAD_KG = 100.0  # the emulator's bound on the flange payload (drive_emulator.plant.Payload)
SHUTDOWN_CYCLES = 20


@dataclass
class RunResult:
    controller: str
    payload_kg: float
    model: str
    log_path: Path
    cycles: int
    rmse_deg: list[float]
    mean_abs_deg: list[float]
    max_abs_deg: list[float]
    dropped_records: int = 0
    wall_s: float = 0.0
    notes: list[str] = field(default_factory=list)
    live_url: str | None = None
    mcap_path: Path | None = None
    dc_phase: dict | None = None  # EtherCAT SYNC0 in real time: hil.cyclic.dc_phase_summary
    sync_errors: list = field(default_factory=list)  # per DC drive: 0x1C32:0B/0C/20 after the run
    fault_resets: int = 0  # mid-run recoveries (reaction, fault reset, re-enable, resumed)
    tracking_window: tuple[int, int] = (0, 0)  # grid ticks [first, end) the tracking errors cover
    tracking_covers: str = "the curve"

    @property
    def mean_rmse_deg(self) -> float:
        return float(np.mean(self.rmse_deg))


class EmulatorProcess:
    """`hil emulate` in a child process on a private ipc endpoint, tied to this process's life.

    The child gets SIGTERM if this process dies, even by SIGKILL (Linux parent-death signal); its
    output lines reach this process's stderr, prefixed "emulator: ". Stopped with SIGINT."""

    def __init__(
        self,
        emulator_config: Path,
        payload_kg: float,
        payload_com_m,
        initial_q,
        clock: str = "lockstep",
        endpoint: str | None = None,
        faults: list[str] | None = None,
        transport: str = "zmq",
        spin_us: float | None = None,
        fault_log: Path | None = None,
        lockstep_answer: str = "after_step",
    ):
        private = f"hil-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        if transport == "shm":
            self.endpoint = endpoint or f"shm://{private}"
        else:
            self.endpoint = endpoint or f"ipc://{tempfile.gettempdir()}/{private}.sock"
        command = [
            sys.executable,
            "-m",
            "hil.cli",
            "emulate",
            str(emulator_config),
            "--transport",
            transport,
            "--endpoint",
            self.endpoint,
            "--clock",
            clock,
            "--lockstep-answer",
            lockstep_answer,
            "--payload",
            repr(float(payload_kg)),
            "--initial-q",
            *[repr(float(v)) for v in initial_q],
        ]
        if payload_com_m is not None:
            command += ["--payload-com", *[repr(float(v)) for v in payload_com_m]]
        for spec in faults or ():
            command += ["--fault", spec]
        if faults and fault_log is not None:  # the emulator's ground truth of what it injected
            command += ["--fault-log", str(fault_log)]
        if spin_us is not None:
            command += ["--spin-us", repr(float(spin_us))]
        self.process = subprocess.Popen(
            command,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            preexec_fn=_die_with_parent,
            env=helper_env(),
        )
        self.lines: list[str] = []  # what the emulator printed before it was ready
        deadline = time.monotonic() + 60.0
        assert self.process.stdout is not None
        while True:
            line = self.process.stdout.readline()
            if line.startswith("hil emulate:"):
                break
            if line:
                self.lines.append(line.rstrip())
            if not line and self.process.poll() is not None:
                said = "; ".join(self.lines[-5:]) or f"exit code {self.process.returncode}"
                raise ConfigError(f"the emulator did not start: {said}")
            if time.monotonic() > deadline:
                self.stop()
                raise LinkError("the emulator did not report ready within 60 s")
        self._forward = threading.Thread(target=self._forward_output, name="hil-emulator-output", daemon=True)
        self._forward.start()

    def _forward_output(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            print(f"emulator: {line.rstrip()}", file=sys.stderr, flush=True)

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(10.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        forward = getattr(self, "_forward", None)
        if forward is not None:
            forward.join(1.0)
        if self.process.stdout is not None:
            self.process.stdout.close()
        if self.endpoint.startswith("ipc://"):
            Path(self.endpoint[len("ipc://") :]).unlink(missing_ok=True)
        elif self.endpoint.startswith("shm://"):  # the server removes it, unless it was killed
            segment_path(self.endpoint).unlink(missing_ok=True)
        return self.process.returncode


def fault_log_path(cycle_log: Path) -> Path:
    """Where the emulator hil starts writes what it injected: beside the cycle log."""
    return cycle_log.with_name(cycle_log.name + ".faults.jsonl")


def _note_loop_start(fault_log: Path, session: DriveSession, clock: str) -> None:
    """Beside the emulator's record of what it injected (which counts its session's cycles), the
    master's first loop cycle in the same count, so injected and detected share one cycle axis
    (lockstep: one exchange per cycle)."""
    if not fault_log.exists() or session.emulator is None:
        return
    import json

    with open(fault_log, "a") as handle:
        handle.write(
            json.dumps(
                {"event": "master", "first_loop_link_cycle": session.first_loop_link_cycle, "clock": clock}
            )
            + "\n"
        )


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies (prctl PR_SET_PDEATHSIG)."""
    import ctypes

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def load_model(scenario: Scenario, source: str | None = None) -> tuple[RigidBodyModel, str]:
    """The controller's model. source (default: [experiment].model, "auto"): "identified" (the model
    file, which must exist), "urdf" (nominal: URDF inertias, no armature, no friction), or "auto"
    (identified when the file exists, else nominal)."""
    experiment = scenario.section("experiment")
    source = source or experiment.get("model", "auto")
    model_file = scenario.resolve(experiment.get("model_file", "identified.json"))
    if source not in ("identified", "urdf", "auto"):
        raise ConfigError(f"model = {source!r}; expected identified, urdf or auto")
    if source == "identified" and not model_file.exists():
        raise ConfigError(f"model identified: {model_file} does not exist; run hil identify first")
    if source != "urdf" and model_file.exists():
        from controller.model_file import load_model_file

        return load_model_file(model_file, scenario.urdf_path), f"identified ({model_file.name})"
    return RigidBodyModel.from_urdf(scenario.urdf_path), "urdf (nominal)"


def scenario_law(
    scenario: Scenario,
    controller: str,
    model: RigidBodyModel,
    clock: str | None = None,
    transport: str | None = None,
):
    """The law with the scenario's gains, its observer paired with the loop's command delay (which
    depends on the clock and, in lockstep, on the transport: hil.config.CycleOptions)."""
    return make_law(
        controller,
        model,
        scenario.period_s,
        scenario.controller_gains(controller),
        input_delay_steps=scenario.cycle.observer_delay_cycles(clock, transport),
    )


def start_cyclic(link, n: int) -> tuple[DriveScaling, np.ndarray, np.ndarray]:
    """CST on every drive, scaling from their parameters, a first exchange: (scaling, rx, tx)."""
    if hasattr(link, "drive_scaling"):  # EtherCAT: CST set and parameters read in PRE-OP, no SDO in OP
        scaling = link.drive_scaling()
    else:
        for d in range(n):
            link.write_parameter(d, cia402.MODES_OF_OPERATION, 0, cia402.MODE_CST)
        scaling = read_scaling(link)
    rx = pdo.rx_image(n)
    rx["mode"] = cia402.MODE_CST
    return scaling, rx, link.exchange(rx)


def read_scaling(link) -> DriveScaling:
    """Drive units from what each drive reports: 0x6076, 0x6072, 0x608F, 0x6091."""
    rated, gear, counts, max_torque = [], [], [], []
    for d in range(link.n_drives):
        rated.append(link.read_parameter(d, cia402.RATED_TORQUE))
        max_torque.append(link.read_parameter(d, cia402.MAX_TORQUE))
        counts.append(
            link.read_parameter(d, cia402.POSITION_ENCODER_RESOLUTION, 1)
            / link.read_parameter(d, cia402.POSITION_ENCODER_RESOLUTION, 2)
        )
        gear.append(
            link.read_parameter(d, cia402.GEAR_RATIO, 1) / link.read_parameter(d, cia402.GEAR_RATIO, 2)
        )
    return DriveScaling.from_lists(rated, gear, counts, max_torque)


def reset_budget(n_drives: int, faults: FaultOptions) -> ResetBudget:
    """The run's automatic fault resets: [faults].max_fault_resets per drive for the whole run."""
    return ResetBudget(n_drives, faults.max_fault_resets, faults.resettable_codes)


def enable_drives(
    link,
    rx: np.ndarray,
    tx: np.ndarray,
    hold_torque,
    faults: FaultOptions | None = None,
    budget: ResetBudget | None = None,
    wait=None,
    on_cycle=None,
    stale_reset: bool = True,
) -> np.ndarray:
    """Run the enable sequence cycle by cycle; while the brakes open, command hold_torque(tx).

    A fault the drives report when this master first sees them (``stale_reset``) is left from
    before (a previous master, a power-up) and is reset once, with a warning naming it; a fault
    that arises during the enable ends the run (DriveFault), unless its 0x603F code is in
    [faults].resettable_codes (then as ``budget``, default a fresh one of [faults], allows).
    ``wait()`` paces the cycles, ``on_cycle(tx, missed)`` sees each (the mid-run re-enable)."""
    faults = faults or FaultOptions()
    stale = [
        (j, int(tx["error_code"][j]))
        for j in range(link.n_drives)
        if stale_reset and cia402.state_from_statusword(int(tx["statusword"][j])) == cia402.State.FAULT
    ]
    for j, code in stale:
        print(
            f"warning: drive {j} ({link.drive_names[j]}) was in Fault with error code 0x{code:04X} "
            f"({error_text(code)}) when this master started; resetting it",
            file=sys.stderr,
        )
    sequence = EnableSequence(
        link.n_drives,
        timeout_cycles=ENABLE_TIMEOUT_CYCLES,
        stale_faults=[j for j, _ in stale],
        budget=budget if budget is not None else reset_budget(link.n_drives, faults),
    )
    while not EnableSequence.done(tx["statusword"]):
        rx["controlword"] = sequence.controlwords(tx["statusword"], tx["error_code"])
        rx["target_torque"] = hold_torque(tx)
        if wait is not None:
            wait()
        tx = link.exchange(rx)
        if on_cycle is not None:
            on_cycle(tx, 0)
    return tx


def tracking_errors(
    log, reference: Reference | ShiftedReference
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RMSE, mean |e| and max |e| per joint in degrees over the curve phase's cycles (selected by
    their grid tick, not their place in the log: a real-time log has no record for a skipped tick)."""
    start = reference.curve_start_index
    end = getattr(reference, "curve_end_index", len(reference.t_s))
    if end < 0:  # counted from the end, as a slice bound
        end += len(reference.t_s)
    ticks = log["cycle"]
    curve = (ticks >= start) & (ticks < end)
    if not curve.any():
        raise HilError(
            f"no cycle of the curve phase (ticks {start}..{end - 1}) is in the log: "
            f"{len(ticks)} cycles logged, {int(log['skipped'].sum())} ticks skipped"
        )
    error = np.rad2deg(log["q_d"][curve] - log["q"][curve])
    return (np.sqrt(np.mean(error**2, axis=0)), np.mean(np.abs(error), axis=0), np.max(np.abs(error), axis=0))


def check_start_pose(q_rad: np.ndarray, home_q_rad: np.ndarray, limit_deg: float, joint_names) -> None:
    """Refuse to enable drives whose joints are not where the reference begins: on real drives the
    arm is wherever it was left, and an attached emulator where its last master left it."""
    offset_deg = np.rad2deg(np.abs(np.asarray(q_rad, float) - home_q_rad))
    worst = int(np.argmax(offset_deg))
    if offset_deg[worst] > limit_deg:
        measured = ", ".join(f"{q:.4f}" for q in q_rad)
        raise ConfigError(
            f"joint {joint_names[worst]} is {offset_deg[worst]:.2f}° from where the trajectory begins "
            f"([trajectory].home_q_rad[{worst}] = {home_q_rad[worst]:.4f} rad; at most "
            f"[faults].max_start_offset_deg = {limit_deg:g}°): no drive was enabled. Bring the arm "
            f"home first, or begin where it is: home_q_rad = [{measured}]"
        )


class CyclePacing:
    """``wait()`` of the real-time exchanges outside the loop (the start-up enable, the shutdown
    and the stop after an error): one exchange a period, as the cyclic task sends them, on SYNC0's
    phase when the bus has it (DcPhaseServo, as the loop). Their limits are counted in cycles, and
    the drives act at their own: a DC drive only from its first SYNC0 event, 100 ms after the
    master armed it (SOEM's ecx_dcsync0), and a quick-stop ramp takes its time. Back to back, the
    enable's 2000 cycles took ~100 ms here, and the stop's 1000 would cut the ramp short."""

    def __init__(self, link, period_s: float, spin_us: float) -> None:
        self.link = link
        self.clock = DeadlineClock(int(round(period_s * 1e9)), spin_ns=int(spin_us * 1000))
        self.servo = sync0_servo(link, period_s)
        self.waits = 0

    def __call__(self) -> None:
        if self.servo is not None and self.waits:  # the last exchange's frame says where SYNC0 is
            self.clock.adjust(self.servo.update(self.link.dc_time_ns))
        self.waits += 1
        self.clock.wait()


class CyclicBringUp:
    """The bring-up and enable sequence of a session's drives, shared by :class:`DriveSession` and
    the benchmark's in-process session: each sets the attributes declared here."""

    scenario: Scenario
    clock: str
    n: int
    link: Any  # transport.link.Link
    started: bool
    first_loop_link_cycle: int | None
    pacing: CyclePacing | None = None  # the enable's (real time)
    shut_down_done = False
    initial_q_rad: np.ndarray | None = None  # where the reference begins ([trajectory].home_q_rad)
    lockstep_answer: str = "after_step"  # what the observer's pairing assumes (CycleOptions)

    def start(self, hold_torque_nm=None) -> None:
        """Open the link, CST and scaling over SDO, the first exchange; then, with hold_torque_nm(q)
        (e.g. gravity) commanded while the brakes open, enable every drive."""
        self.link.open()
        self.started = True
        if self.link.n_drives != self.n:
            raise LinkError(
                f"the emulator has {self.link.n_drives} drives, the scenario's arm {self.n} joints"
            )
        answers = getattr(self.link, "lockstep_answer", None)  # an emulator's hello says; a bus: None
        if self.clock == "lockstep" and answers is not None and answers != self.lockstep_answer:
            raise ConfigError(
                f"the emulator answers lockstep exchanges {answers}, the scenario's "
                f"[transport].lockstep_answer is {self.lockstep_answer!r} (the observer would pair each "
                f"measurement with the wrong torque): start it with --lockstep-answer "
                f"{self.lockstep_answer} or set the key to {answers!r}"
            )
        self.scaling, self.rx, self.tx = start_cyclic(self.link, self.n)
        if self.initial_q_rad is not None:
            check_start_pose(
                self.scaling.counts_to_position(self.tx["position"]),
                self.initial_q_rad,
                self.scenario.faults.max_start_offset_deg,
                self.scenario.joint_names,
            )
        if hold_torque_nm is not None:
            self.enable(hold_torque_nm)
        self._bring_up_timeout_s = self.link.answer_timeout_s
        # exchanges so far: the emulator's session cycle of the loop's first record (fault timeline)
        self.first_loop_link_cycle = getattr(self.link, "cycle", None)
        if self.clock == "realtime":
            # From the first cycle on, an answer later than [cycle].answer_timeout_cycles periods
            # after the read starts is a missed frame (the bring-up above may take its time).
            self.link.answer_timeout_s = self.scenario.cycle.answer_timeout_cycles * self.scenario.period_s

    def enable(self, hold_torque_nm) -> None:
        """Enable every drive; while the brakes open, command hold_torque_nm(q) (e.g. gravity)."""
        self.hold_torque_nm = hold_torque_nm
        self.reset_budget = reset_budget(self.n, self.scenario.faults)  # shared with mid-run resets
        # kept: on a DC bus the loop goes on with the enable's grid, locked onto SYNC0 (_Loop)
        self.pacing = self._pacing()
        self.tx = enable_drives(
            self.link,
            self.rx,
            self.tx,
            self._hold_permille,
            self.scenario.faults,
            self.reset_budget,
            wait=self.pacing,
        )

    def _pacing(self):
        """Real time: one exchange a period (CyclePacing). Lockstep: none, every exchange is a
        plant period."""
        if self.clock != "realtime":
            return None
        return CyclePacing(self.link, self.scenario.period_s, self.scenario.cycle.spin_us)

    def _hold_permille(self, tx: np.ndarray) -> np.ndarray:
        return self.scaling.torque_to_permille(
            self.hold_torque_nm(self.scaling.counts_to_position(tx["position"]))
        )


class ResetAndResume:
    """The mid-run fault recovery of a session (hil.cyclic.FaultRecovery): a fault whose 0x603F
    code is in [faults].resettable_codes is reset while the run's budget lasts
    ([faults].max_fault_resets per drive, the start-up enable's resets included), every drive is
    enabled again through the start-up's enable sequence (hold torque as then), and the run resumes
    on a ruckig re-approach from the measured pose to the curve's start, the settle, and the whole
    curve again (controller.trajectory.rerun_reference)."""

    def __init__(self, session: CyclicBringUp, reference: Reference, trajectory: dict) -> None:
        self.session, self.reference, self.trajectory = session, reference, trajectory
        self.resumed: Reference | None = None  # the reference of the last resume

    def refusal(self, tx: np.ndarray) -> str | None:
        return reset_refusal(tx["statusword"], tx["error_code"], self.session.reset_budget)

    def rerun(self, q_rad: np.ndarray) -> Generator[None, None, Reference]:
        self.resumed = yield from rerun_reference_steps(self.reference, q_rad, self.trajectory)
        return self.resumed

    def enable(self, tx: np.ndarray, wait, on_cycle) -> np.ndarray:
        session = self.session
        return enable_drives(
            session.link,
            session.rx,
            tx,
            session._hold_permille,
            session.scenario.faults,
            session.reset_budget,
            wait,
            on_cycle,
            stale_reset=False,
        )


class DriveSession(CyclicBringUp):
    """The drives of one run: an emulator process hil starts (or one running at an endpoint, or an
    EtherCAT bus), the link to it, drives in CST with known scaling; a context manager.

    Construction starts the emulator process; :meth:`start` opens the link, sets the drives up over
    SDO before any process data, and enables them (call it when the process is ready for the
    cycle: from the first exchange on, the drives' watchdog runs). On leaving, every drive is
    brought down (shutdown after a normal end; on an error the same quick stop → disable as the
    loop's fault reaction, unless the drives are already down) before the link closes and the
    emulator stops.
    """

    def __init__(
        self,
        scenario: Scenario,
        payload_kg: float,
        payload_com_m,
        initial_q,
        transport: str | None = None,
        ifname: str | None = None,
        clock: str | None = None,
        endpoint: str | None = None,
        faults: list[str] | None = None,
        fault_log: Path | None = None,
        spin_us: float | None = None,
    ):
        self.scenario = scenario
        self.clock = clock or scenario.cycle.clock
        self.n = len(scenario.joint_names)
        self.initial_q_rad = np.asarray(initial_q, dtype=float)
        self.notes: list[str] = []
        self.started = False
        self.first_loop_link_cycle: int | None = None
        table = scenario.section("transport")
        self.transport = transport_kind(table, transport, endpoint)
        before = scenario.cycle.answers_before_step(self.clock, self.transport)
        self.lockstep_answer = "before_step" if before else "after_step"
        self.emulator: EmulatorProcess | None = None
        self.link: Any
        inject = faults if faults is not None else scenario.faults.inject
        attaching = self.transport == "ethercat" or bool(
            endpoint or table.get("shm_endpoint" if self.transport == "shm" else "endpoint")
        )
        if inject and attaching:  # they would silently not happen
            raise ConfigError(
                f"faults {list(inject)} (--fault / [faults].inject) reach only an emulator hil run "
                "starts; give them to the running `hil emulate --fault SPEC` instead"
            )
        if self.transport in ("zmq", "shm"):
            # An emulator on this machine (shm) or anywhere ZeroMQ reaches: attach to one someone
            # started (its payload, its faults), or start our own on a private endpoint.
            shm = self.transport == "shm"
            endpoint = endpoint or table.get("shm_endpoint" if shm else "endpoint")
            timeout_s = float(table.get("timeout_s", 2.0))
            if spin_us is None:
                spin_us = float(table.get("spin_us", default_spin_us(self.clock)))
            if not endpoint:
                self.emulator = EmulatorProcess(
                    scenario.emulator_path,
                    payload_kg,
                    payload_com_m,
                    initial_q,
                    clock=self.clock,
                    faults=inject,
                    transport=self.transport,
                    spin_us=spin_us if shm else None,
                    fault_log=fault_log,
                    lockstep_answer=self.lockstep_answer,
                )
                endpoint = self.emulator.endpoint
            else:
                self.notes.append(f"attached to the emulator at {endpoint}: the payload is the one it has")
            if shm:  # the shared-memory link notices a dead emulator itself (pidfd)
                self.link = ShmLink(endpoint, timeout_s, spin_us)
            else:
                alive = self.emulator.alive if self.emulator is not None else None
                self.link = ZmqLink(endpoint, timeout_s, peer_alive=alive)
        elif self.transport == "ethercat":
            # A real bus (or emulated slaves someone started on a veth pair): hil starts nothing,
            # and the payload is whatever is on the arm.
            from transport.ethercat_link import EthercatLink

            ifname = ifname or table.get("ifname")
            if not ifname:
                raise ConfigError("transport ethercat needs an interface: --ifname IF or [transport].ifname")
            bus = None
            if table.get("bus"):  # the bus description: what is where, mapping and DC in PRE-OP
                from transport.bus import load_bus

                bus = load_bus(scenario.resolve(table["bus"]), round(scenario.period_s * 1e9))
                joints = [s.joint for s in bus.drives]
                if joints != list(scenario.joint_names):
                    raise ConfigError(
                        f"{bus.source}: drives for joints {joints}, the scenario's arm has "
                        f"{list(scenario.joint_names)} (same joints, same order)"
                    )
            self.link = EthercatLink(
                ifname,
                self.n,
                drive_names=scenario.joint_names,
                receive_timeout_us=int(table.get("receive_timeout_us", 10000)),
                bus=bus,
            )
            self.notes.append(f"EtherCAT on {ifname}: the payload is the one on the far side")
        else:
            raise ConfigError(f"transport.kind = {self.transport!r}; expected zmq, shm or ethercat")

    def __enter__(self) -> DriveSession:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if self.started and hasattr(self, "_bring_up_timeout_s"):  # the shutdown may take its time
            self.link.answer_timeout_s = self._bring_up_timeout_s
        try:
            if self.started and self.link.is_open and hasattr(self, "tx"):
                if kind is None:
                    self.shut_down()
                elif not isinstance(value, LinkLost) or isinstance(value, BusLost):
                    self.tx = stop_drives(
                        self.link,
                        self.rx,
                        self.tx,
                        self.scaling,
                        self.scenario.faults.reaction,
                        self.scenario.cycle.max_missed_frames,
                        self._shutdown_pacing(),
                    )
                    self.leave_sync0_supervision()
        finally:
            self._close()

    def leave_sync0_supervision(self) -> None:
        """After the last frame to drives on SYNC0 (the shutdown's, or a stopped run's reaction,
        hil/cyclic.py track): the bus to SAFE-OP at once, where their counters are read
        (EthercatLink.collect_sync_errors). Left in OP, the milliseconds until the link closes were
        SYNC0 events without outputs: a sync error on every drive after every run."""
        if getattr(self.link, "dc_sync0", None) is not None:
            self.link.collect_sync_errors()

    def _shutdown_pacing(self):
        """A DC bus: the loop's grid, still on SYNC0's phase (a new grid's first step would cost
        two SYNC0 events without outputs, a sync error before the shutdown); else a new one."""
        dc = self.pacing is not None and self.pacing.servo is not None
        return self.pacing if dc else self._pacing()

    def shut_down(self) -> None:
        """The drives to Ready to switch on (torque off, brakes on), once. A real-time loop calls it
        the cycle after its last (hil/cyclic.py track), before its summary and the undoing of its
        real-time set-up: a DC drive counts the frames that stop meanwhile (2.7 ms measured on a DC
        bus, the grid's next two deadlines skipped) as SYNC0 events missed, and faults."""
        if self.shut_down_done or not (self.started and self.link.is_open and hasattr(self, "tx")):
            return
        self.shut_down_done = True
        wait = self._shutdown_pacing()
        self.rx["controlword"] = SHUTDOWN
        self.rx["target_torque"] = 0
        for _ in range(SHUTDOWN_CYCLES):
            if wait is not None:
                wait()
            self.tx = self.link.exchange(self.rx)
        self.leave_sync0_supervision()

    def _close(self) -> None:
        self.link.close()
        if self.emulator is not None:
            code = self.emulator.stop()
            if code not in (0, None):
                self.notes.append(f"emulator exited with {code}")


def run_experiment(
    scenario: Scenario,
    controller: str,
    payload_kg: float,
    model_source: str | None = None,
    log_path: Path | None = None,
    reference: Reference | None = None,
    progress=None,
    payload_com_m=None,
    transport: str | None = None,
    ifname: str | None = None,
    clock: str | None = None,
    endpoint: str | None = None,
    faults: list[str] | None = None,
    live: str | None = None,
    live_rate_hz: float | None = None,
    mcap_path: Path | None = None,
    spin_us: float | None = None,
) -> RunResult:
    """One law along the reference on the scenario's drives; the cycle log at log_path.

    ``endpoint``: attach to a running emulator instead of starting one. ``faults``: the specs the
    emulator injects (default the scenario's [faults].inject). ``spin_us``: shared memory's spin
    before futex (default [transport].spin_us, else default_spin_us). ``live``: HOST:PORT of a Foxglove
    WebSocket served while it runs (hil/live.py); ``mcap_path``: the log as MCAP when it ends,
    also after a fault (hil/mcap_export.py)."""
    if isinstance(payload_kg, bool) or not (
        isinstance(payload_kg, (int, float))
        and math.isfinite(payload_kg)
        and 0.0 <= payload_kg <= MAX_PAYLOAD_KG
    ):
        raise ConfigError(
            f"payload = {payload_kg!r} kg is outside [0, {MAX_PAYLOAD_KG:g}] kg (--payload or [experiment].payloads_kg)"
        )
    started = time.monotonic()
    period_s = scenario.period_s
    experiment = scenario.section("experiment")
    trajectory = scenario.section("trajectory")
    if reference is None:
        reference = build_reference(scenario.urdf_path, scenario.flange_frame, trajectory, period_s)
    model, model_name = load_model(scenario, model_source)
    law = scenario_law(scenario, controller, model, clock, transport)
    com = payload_com_m if payload_com_m is not None else experiment.get("payload_com_m")
    if log_path is None:
        log_dir = Path(experiment.get("log_dir", "logs"))
        log_dir.mkdir(parents=True, exist_ok=True)
        log_path = log_dir / f"{controller}-{payload_kg:g}kg-{time.strftime('%Y%m%d-%H%M%S')}.cyclelog"
    log_path = Path(log_path)
    metadata = {
        "controller": controller,
        "payload_kg": payload_kg,
        "model": model_name,
        "scenario": str(scenario.path),
        "period_s": period_s,
        "curve_start_index": reference.curve_start_index,
        "curve_end_index": getattr(reference, "curve_end_index", -1),
        "joints": scenario.joint_names,
        "clock": clock or scenario.cycle.clock,
        "start_unix_ns": time.time_ns(),
    }
    fault_log_path(log_path).unlink(missing_ok=True)  # a previous run's record is not this one's
    live_server = _start_live(log_path, live, live_rate_hz)
    # The writer process starts before the bus does: its start-up takes longer than a drive's
    # 100 ms watchdog, which on EtherCAT runs from the first frame in OP.
    try:
        with CycleLogWriter(log_path, len(scenario.joint_names), metadata) as writer:
            session = DriveSession(
                scenario,
                payload_kg,
                com,
                trajectory["home_q_rad"],
                transport,
                ifname,
                clock,
                endpoint=endpoint,
                faults=faults,
                fault_log=fault_log_path(log_path),
                spin_us=spin_us,
            )
            recovery = (
                ResetAndResume(session, reference, trajectory) if scenario.faults.max_fault_resets else None
            )
            try:
                with session:
                    stats = track(
                        session,
                        law,
                        reference,
                        writer,
                        progress,
                        bring_up=lambda: session.start(model.gravity),
                        reaction=scenario.faults.reaction,
                        recovery=recovery,
                    )
            finally:
                _note_loop_start(fault_log_path(log_path), session, clock or scenario.cycle.clock)
            dropped = writer.dropped
        sync_errors = _note_sync_errors(session)
    finally:
        if live_server is not None:
            live_server.wait()  # it publishes up to the log's footer, then exits
        if mcap_path is not None and log_path.exists():
            from hil.mcap_export import export_mcap

            export_mcap(log_path, mcap_path)

    from hil.cyclelog import read_cycle_log

    log = read_cycle_log(log_path)
    covers = "the curve"
    tracked: Reference | ShiftedReference = reference
    if stats.resumed_at and recovery is not None and recovery.resumed is not None:
        # the curve run again after the last fault reset: the log's cycles before are not in it
        tracked = ShiftedReference(recovery.resumed, stats.resumed_at[-1])
        covers = (
            f"the curve run again after fault reset {stats.fault_resets} (resumed at cycle "
            f"{stats.resumed_at[-1]})"
        )
    rmse, mean_abs, max_abs = tracking_errors(log, tracked)
    end = tracked.curve_end_index
    return RunResult(
        controller,
        payload_kg,
        model_name,
        log_path,
        len(log.records),
        rmse.tolist(),
        mean_abs.tolist(),
        max_abs.tolist(),
        dropped,
        time.monotonic() - started,
        session.notes,
        live_server.url if live_server is not None else None,
        Path(mcap_path) if mcap_path is not None else None,
        stats.dc_phase,
        sync_errors,
        stats.fault_resets,
        (tracked.curve_start_index, end if end >= 0 else len(tracked.t_s) + end),
        covers,
    )


def _note_sync_errors(session) -> list:
    """The DC drives' sync error counters the link read before INIT; nonzero ones as a warning."""
    items = list(getattr(session.link, "sync_errors", None) or [])
    if items:
        from transport.ethercat_link import format_sync_errors

        counted = format_sync_errors(items)
        if counted:
            warning = f"sync errors (0x1C32:0B/0C/20): {counted}"
            session.notes.append(warning)
            print(f"hil run: warning: {warning}", file=sys.stderr)
    return items


def _start_live(log_path: Path, live: str | None, rate_hz: float | None):
    """The live server process, listening before the log exists (it follows the file)."""
    if live is None:
        return None
    from hil.live import LiveProcess
    from hil.telemetry import DEFAULT_RATE_HZ

    log_path.unlink(missing_ok=True)  # never serve a previous run's file from the same path
    server = LiveProcess(log_path, live, rate_hz or DEFAULT_RATE_HZ)
    print(f"live: Foxglove WebSocket on {server.url} (open it in Foxglove: Open connection)", file=sys.stderr)
    return server
