"""Scenario configuration (configs/default.toml): what the controller side reads.

The scenario names the emulator's configuration file but never opens it: that file holds the
plant's hidden truths and is handed, as a path, to the emulator process only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from hilbase.errors import ConfigError
from hilbase.files import read_toml, resolve_file
from hilbase.urdf import movable_joints
from transport.messages import LOCKSTEP_ANSWERS

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "default.toml"

SECTIONS = {
    "robot",
    "transport",
    "cycle",
    "faults",
    "experiment",
    "trajectory",
    "controllers",
    "identification",
}
CLOCKS = ("lockstep", "realtime")
ETHERCAT_ANSWERS_BEFORE_STEP = (
    "EtherCAT slaves answer before_step (their inputs are those of the sync event before the frame's "
    "outputs act)"
)


def _number(table: dict, key: str, low: float, high: float, default, where: str = "cycle"):
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise ConfigError(f"{where}.{key} = {value!r} must be a number in [{low:g}, {high:g}]")
    return value


def _integer(table: dict, key: str, low: int, high: int, default, where: str = "cycle"):
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(f"{where}.{key} = {value!r} must be an integer in [{low}, {high}]")
    return value


def _flag(table: dict, key: str, default: bool, where: str = "cycle") -> bool:
    value = table.get(key, default)
    if not isinstance(value, bool):
        raise ConfigError(f"{where}.{key} = {value!r} must be true or false")
    return value


@dataclass(frozen=True)
class CycleOptions:
    """The scenario's ``[cycle]`` table, read once (``load_scenario``); every key optional.

    ``period_s`` (1e-5..0.1), ``clock`` (lockstep | realtime), ``command_delay_cycles`` (cycles
    between a torque sent and its effect in the measured velocity; the observers pair each
    measurement with the torque that caused it), ``pipelined`` (real time: read the inputs that
    answer the previous cycle's outputs, compute, send; one more cycle of delay), ``spin_us`` (spin
    tail before each deadline, 0 = sleep only), ``rt_priority`` (SCHED_FIFO of the loop and its I/O
    threads, 0 = off), ``emulator_rt_priority`` (of the emulator process hil starts; default
    rt_priority − 1), ``cpus`` (CPU affinity), ``lock_memory`` (mlockall), ``dma_latency`` (hold
    /dev/cpu_dma_latency at 0 in real time), ``lockstep_dma_latency`` (also in lockstep),
    ``max_missed_frames`` (consecutive cycles without an answer on which the last inputs are held;
    one more and every drive is quick-stopped and the run ends), ``answer_timeout_cycles`` (real
    time: how long, in periods, a cycle's read waits for its answer before the frame counts as
    missed; pipelined, the answer has already had one period when the read starts),
    ``max_skipped_fraction`` and ``skip_window_s`` (real time: more than this fraction of the ticks
    of a window skipped, i.e. the machine does not hold the cycle, quick-stops every drive and ends
    the run; 1 = never).
    """

    period_s: float = 0.001
    clock: str = "lockstep"
    command_delay_cycles: int = 2
    pipelined: bool = True
    spin_us: float = 100.0
    rt_priority: int | None = 80
    emulator_rt_priority: int | None = None
    cpus: list[int] | None = None
    lock_memory: bool = True
    dma_latency: bool = True
    lockstep_dma_latency: bool = True
    timer_slack_ns: int | None = 1
    max_missed_frames: int = 3
    answer_timeout_cycles: float = 20.0
    max_skipped_fraction: float = 0.2
    skip_window_s: float = 0.5
    # not [cycle] keys: the scenario's [transport].kind and .lockstep_answer (observer pairing)
    transport: str = "zmq"
    lockstep_answer: str | None = None

    @classmethod
    def from_table(cls, table: dict, transport: str = "zmq", lockstep_answer=None) -> CycleOptions:
        known = set(cls.__dataclass_fields__) - {"timer_slack_ns", "transport", "lockstep_answer"}
        unknown = set(table) - known
        if unknown:
            raise ConfigError(f"[cycle]: unknown keys {sorted(unknown)}; known: {sorted(known)}")
        clock = table.get("clock", "lockstep")
        if clock not in CLOCKS:
            raise ConfigError(f"cycle.clock = {clock!r}; expected one of {CLOCKS}")
        cpus = table.get("cpus")
        if cpus is not None and (
            not isinstance(cpus, list)
            or not cpus
            or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in cpus)
        ):
            raise ConfigError(f"cycle.cpus = {cpus!r} must be a non-empty list of CPU numbers")
        if lockstep_answer is not None and lockstep_answer not in LOCKSTEP_ANSWERS:
            raise ConfigError(
                f"transport.lockstep_answer = {lockstep_answer!r}; expected one of {LOCKSTEP_ANSWERS}"
            )
        if transport == "ethercat" and lockstep_answer == "after_step":
            raise ConfigError(f"transport.lockstep_answer = 'after_step': {ETHERCAT_ANSWERS_BEFORE_STEP}")
        emulator_priority = table.get("emulator_rt_priority")
        if emulator_priority is not None:
            emulator_priority = _integer(table, "emulator_rt_priority", 1, 99, None)
        return cls(
            period_s=float(_number(table, "period_s", 1e-5, 0.1, 0.001)),
            clock=clock,
            command_delay_cycles=_integer(table, "command_delay_cycles", 0, 100, 2),
            pipelined=_flag(table, "pipelined", True),
            spin_us=float(_number(table, "spin_us", 0, 1e6, 100.0)),
            rt_priority=_integer(table, "rt_priority", 0, 99, 80) or None,
            emulator_rt_priority=emulator_priority,
            cpus=list(cpus) if cpus is not None else None,
            lock_memory=_flag(table, "lock_memory", True),
            dma_latency=_flag(table, "dma_latency", True),
            lockstep_dma_latency=_flag(table, "lockstep_dma_latency", True),
            max_missed_frames=_integer(table, "max_missed_frames", 0, 1000, 3),
            answer_timeout_cycles=float(_number(table, "answer_timeout_cycles", 0.1, 100.0, 20.0)),
            max_skipped_fraction=float(_number(table, "max_skipped_fraction", 0.0, 1.0, 0.2)),
            skip_window_s=float(_number(table, "skip_window_s", 0.01, 60.0, 0.5)),
            transport=transport,
            lockstep_answer=lockstep_answer,
        )

    @property
    def emulator_priority(self) -> int | None:
        """SCHED_FIFO priority for the emulator process hil starts (None: not requested)."""
        if self.emulator_rt_priority is not None:
            return self.emulator_rt_priority
        return max(1, self.rt_priority - 1) if self.rt_priority is not None else None

    def runs_pipelined(self, clock: str | None = None) -> bool:
        """Whether the loop runs pipelined on this clock (real time only: lockstep stays blocking,
        so its results do not depend on the clock code)."""
        return (clock or self.clock) == "realtime" and self.pipelined

    def answers_before_step(self, clock: str | None = None, transport: str | None = None) -> bool:
        """Whether a lockstep exchange is answered with the inputs of the period before its outputs
        act, the plant stepping after the reply is on its way, as an ESC answers (its SyncManager
        buffers hold the inputs of the last sync event): always over EtherCAT
        (drive_emulator/ethercat/chain.py), over ZeroMQ and shared memory when
        [transport].lockstep_answer = "before_step". The default there, "after_step", answers with
        the inputs sampled after that period. Real time answers at once with the latest inputs
        (`pipelined` decides the delay). `transport` defaults to the scenario's [transport].kind."""
        if (clock or self.clock) != "lockstep":
            return False
        if (transport or self.transport) == "ethercat":
            if self.lockstep_answer == "after_step":
                raise ConfigError(f"transport.lockstep_answer = 'after_step': {ETHERCAT_ANSWERS_BEFORE_STEP}")
            return True
        return self.lockstep_answer == "before_step"

    def observer_delay_cycles(self, clock: str | None = None, transport: str | None = None) -> int:
        """Cycles between a torque and its measured effect as the loop runs: the bus's
        command_delay_cycles, plus one when the cycle is pipelined (it reads the previous frame) or
        when a lockstep exchange is answered before the step (answers_before_step)."""
        later = self.runs_pipelined(clock) or self.answers_before_step(clock, transport)
        return self.command_delay_cycles + (1 if later else 0)


@dataclass(frozen=True)
class FaultOptions:
    """The scenario's ``[faults]`` table: faults the emulator injects (``inject``: specs handed to
    the emulator process as they are, the far side of the wall) and the master's reaction policy.

    ``reaction`` (quick_stop | disable): what the master does to every drive when it detects a
    fault. ``resettable_codes``: 0x603F error codes the master may reset on its own, at most
    ``max_fault_resets`` times per run (default none: every fault ends the run).
    ``max_following_error_deg``: the master's plausibility check; a joint this far from its
    reference ends the run as a following error (in CST the drive does not know the reference).
    ``max_start_offset_deg``: how far a joint may be from ``[trajectory].home_q_rad`` when the
    master first reads it, before any drive is enabled; farther, and the run does not start (the
    reference begins at home: enabling there would command a jump).
    """

    inject: list[str] = field(default_factory=list)
    reaction: str = "quick_stop"
    resettable_codes: list[int] = field(default_factory=list)
    max_fault_resets: int = 0
    max_following_error_deg: float = 45.0
    max_start_offset_deg: float = 5.0

    REACTIONS = ("quick_stop", "disable")

    @classmethod
    def from_table(cls, table: dict) -> FaultOptions:
        known = {
            "inject",
            "reaction",
            "resettable_codes",
            "max_fault_resets",
            "max_following_error_deg",
            "max_start_offset_deg",
        }
        unknown = set(table) - known
        if unknown:
            raise ConfigError(f"[faults]: unknown keys {sorted(unknown)}; known: {sorted(known)}")
        inject = table.get("inject", [])
        if not isinstance(inject, list) or not all(isinstance(s, str) for s in inject):
            raise ConfigError(f"faults.inject = {inject!r} must be a list of fault specs (strings)")
        reaction = table.get("reaction", "quick_stop")
        if reaction not in cls.REACTIONS:
            raise ConfigError(f"faults.reaction = {reaction!r}; expected one of {cls.REACTIONS}")
        codes = table.get("resettable_codes", [])
        if not isinstance(codes, list):
            raise ConfigError(
                f"faults.resettable_codes = {codes!r} must be a list of 0x603F codes (0..0xFFFF)"
            )
        for i, code in enumerate(codes):
            if not (isinstance(code, int) and not isinstance(code, bool) and 0 <= code <= 0xFFFF):
                raise ConfigError(
                    f"faults.resettable_codes[{i}] = {code!r} is not a 0x603F code (an integer in 0..0xFFFF)"
                )
        return cls(
            inject=list(inject),
            reaction=reaction,
            resettable_codes=list(codes),
            max_fault_resets=_integer(table, "max_fault_resets", 0, 100, 0, where="faults"),
            max_following_error_deg=float(
                _number(table, "max_following_error_deg", 0.001, 360.0, 45.0, where="faults")
            ),
            max_start_offset_deg=float(
                _number(table, "max_start_offset_deg", 0.001, 360.0, 5.0, where="faults")
            ),
        )


@dataclass
class Scenario:
    path: Path
    raw: dict
    urdf_path: Path
    emulator_path: Path
    joint_names: list[str]  # driven joints, in order (from the URDF unless [robot].joints lists them)
    cycle: CycleOptions = field(default_factory=CycleOptions)  # [cycle], read once
    faults: FaultOptions = field(default_factory=FaultOptions)  # [faults], read once

    def section(self, name: str) -> dict:
        return self.raw.get(name, {})

    @property
    def period_s(self) -> float:
        return self.cycle.period_s

    @property
    def flange_frame(self) -> str:
        return str(self.section("robot").get("flange_frame", "flange"))

    def controller_gains(self, name: str) -> dict:
        gains = self.section("controllers").get(name)
        if gains is None:
            raise ConfigError(
                f"{self.path}: no [controllers.{name}] table; have {sorted(self.section('controllers'))}"
            )
        return gains

    relative_to: Path | None = None  # where relative paths in the file are anchored

    def resolve(self, relative: str) -> Path:
        return ((self.relative_to or self.path.parent) / relative).resolve()


def load_scenario(path: str | Path | None = None, _variants: tuple[Path, ...] = ()) -> Scenario:
    path = Path(path) if path is not None else DEFAULT_CONFIG
    raw = read_toml(path)
    if "base" in raw:  # a variant: the named scenario, with this file's tables laid over it
        base_name = raw.pop("base")
        if not isinstance(base_name, str) or not base_name or "\0" in base_name:
            raise ConfigError(f"{path}: base = {base_name!r} must be the file name of a scenario")
        base_path = (path.parent / base_name).resolve()
        chain = (*_variants, path.resolve())
        if base_path in chain:
            raise ConfigError(f"{path}: base = {base_name!r} makes a loop ({' -> '.join(map(str, chain))})")
        base = load_scenario(base_path, chain)
        raw = _merge(base.raw, raw)
        # relative paths are anchored where the chain's root scenario is (they were written there)
        path_for_relative = (base.relative_to or base_path.parent) / base_path.name
    else:
        path_for_relative = path
    unknown = set(raw) - SECTIONS
    if unknown:
        raise ConfigError(f"{path}: unknown sections {sorted(unknown)}; known: {sorted(SECTIONS)}")
    for name, table in raw.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: {name} = {table!r} must be a table ([{name}])")
    robot = raw.get("robot", {})
    for key in ("urdf", "emulator"):
        if key not in robot:
            raise ConfigError(f"{path}: [robot] needs '{key}'")
    urdf_path = resolve_file(path_for_relative, robot["urdf"], "robot.urdf")
    emulator_path = resolve_file(path_for_relative, robot["emulator"], "robot.emulator")
    joints = robot.get("joints") or [j.name for j in movable_joints(urdf_path)]
    if not isinstance(joints, list) or not all(isinstance(j, str) for j in joints):
        raise ConfigError(f"{path}: robot.joints = {joints!r} must be a list of joint names")
    try:
        cycle = _cycle_options(raw)
        faults = FaultOptions.from_table(raw.get("faults", {}))
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None
    scenario = Scenario(
        path=path.resolve(),
        raw=raw,
        urdf_path=urdf_path,
        emulator_path=emulator_path,
        joint_names=list(joints),
        cycle=cycle,
        faults=faults,
    )
    scenario.relative_to = path_for_relative.resolve().parent
    return scenario


def _cycle_options(raw: dict) -> CycleOptions:
    """[cycle], with what of [transport] the loop's timing depends on (its kind, lockstep_answer)."""
    table = raw.get("transport", {})
    table = table if isinstance(table, dict) else {}
    return CycleOptions.from_table(raw.get("cycle", {}), transport_kind(table), table.get("lockstep_answer"))


def transport_kind(table: dict, named: str | None = None, endpoint: str | None = None) -> str:
    """The link a run takes: the one named (--transport, else [transport].kind); else the one the
    emulator to attach to speaks (--endpoint, else [transport].endpoint / shm_endpoint: shm:// is
    shared memory, ipc:// and tcp:// ZeroMQ); else shared memory where hil's link runs (Linux on
    x86-64), ZeroMQ elsewhere. Results do not depend on it, only speed (README, Shared memory)."""
    from transport.shm_link import SHM_SUPPORTED

    kind = named or table.get("kind")
    if kind:
        return str(kind)
    endpoint = endpoint or table.get("endpoint") or table.get("shm_endpoint")
    if endpoint:
        return "shm" if str(endpoint).startswith("shm://") else "zmq"
    return "shm" if SHM_SUPPORTED else "zmq"


def _merge(base: dict, over: dict) -> dict:
    merged = dict(base)
    for key, value in over.items():
        merged[key] = (
            _merge(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
        )
    return merged


def apply_overrides(scenario: Scenario, assignments: list[str]) -> None:
    """`hil run --set SECTION.KEY=VALUE`: replace one existing value of the scenario (VALUE in TOML
    syntax, e.g. `trajectory.period_s=4.0` or `controllers.idc.kd=[108.0, 108.0, 108.0, 150.0, 150.0,
    150.0]`). Only keys the scenario already has, so a misspelt key is an error, not a silent no-op."""
    import tomllib

    for assignment in assignments:
        key, sep, text = assignment.partition("=")
        parts = key.strip().split(".")
        if not sep or len(parts) < 2 or parts[0] not in SECTIONS:
            raise ConfigError(
                f"--set {assignment!r}: expected SECTION.KEY=VALUE with SECTION one of {sorted(SECTIONS)}"
            )
        try:
            value = tomllib.loads(f"value = {text.strip()}")["value"]
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"--set {key}: {text!r} is not a TOML value ({error})") from None
        table = scenario.raw
        for depth, part in enumerate(parts):
            if not isinstance(table, dict) or part not in table:
                have = sorted(table) if isinstance(table, dict) else []
                raise ConfigError(
                    f"--set {key}: {scenario.path} has no {'.'.join(parts[: depth + 1])}; have {have}"
                )
            if depth == len(parts) - 1:
                table[part] = value
            else:
                table = table[part]
    try:  # the tables read once at load
        scenario.cycle = _cycle_options(scenario.raw)
        scenario.faults = FaultOptions.from_table(scenario.raw.get("faults", {}))
    except ConfigError as error:
        raise ConfigError(f"--set: {error}") from None
