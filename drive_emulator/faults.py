"""Faults injected on purpose by the emulator (the far side of the wall), and their ground-truth record.

A fault is one SPEC string, parsed here and nowhere else:

    KIND[:KEY=VALUE[,KEY=VALUE...]]

    drive_fault:joint=3,code=0x2310,at=2s        overcurrent on joint 3, two seconds into the session
    frame_loss:rate=0.01,from=1s,for=2s,seed=7   1 % of the frames lost (seeded) between 1 s and 3 s
    link_loss:at=500c,for=20ms                   nothing in or out for 20 ms from cycle 500

Times (at/from, for, warn) are seconds ("2s", "150ms", "2.5") or cycles ("500c"), counted on the
master's cycles since the session began: the first process data after a `hello` (ZeroMQ) or after a
slave reached OP (EtherCAT). Dropped or delayed frames still count, so a lockstep run and a
real-time run place a fault at the same cycle. `for` defaults to one cycle for drive-level events
and to the rest of the session for frame_loss.

Kinds (joint = 1-based joint number):
- link_loss (at, for): every frame or message is dropped, in and out;
- frame_loss (rate in (0, 1], seed, at, for): each frame is dropped with probability `rate`;
- delay (by ≤ 1 s, at, for): every reply leaves `by` late;
- op_loss (joint, code = AL status code, default 0x001A, at, for): the slave leaves OP. EtherCAT: its
  ESC goes to SAFE-OP + ERROR with the code (short working counter) until the master acknowledges
  and requests OP again; ZeroMQ: the pdo reply's working counter is 2 short per such slave, its
  "al" list names the slave, state and code, and its outputs are ignored (safe outputs) for `for`;
- drive_fault (joint, code, at, for, warn): the drive faults with 0x603F = code (0x2310 overcurrent,
  0x3220 undervoltage, 0x4310 drive temperature, 0x7305 encoder, 0x8611 following error, or any
  0x1000–0xFFFF); 0x4310 is preceded by the statusword warning bit 7 for `warn` (default 200 ms).
  While `for` lasts a fault reset does not clear it. On EtherCAT a CoE emergency follows;
- encoder_glitch (joint, counts, at, for): position actual jumps by `counts` (default 5000);
- torque_derate (joint, permille, at, for): 0x6072 (max torque) lowered to `permille`;
- brake_fail (joint, hold = fraction of the holding torque, default 0, at, for): the brake slips;
- stall (at, for ≤ 10 s): the emulator process stops answering and stepping for `for`.

The record (FaultLog) is JSON lines, one event per line: "session", "inject", "clear", "drop"
(one per lost frame, with its cycle), "summary". It is the emulator's ground truth; nothing of it
reaches the controller except through the faults' effects.
"""

from __future__ import annotations

import json
import logging
import random
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from hilbase.errors import ConfigError

DRIVE_CODES = {
    0x2310: "overcurrent",
    0x3220: "undervoltage",
    0x4310: "drive temperature",
    0x7305: "encoder",
    0x8611: "following error",
}
AL_DEFAULT_CODE = 0x001A  # synchronization error (ETG.1000.6 Table 11)
MAX_DELAY_S = 1.0
MAX_STALL_S = 10.0
TEMPERATURE_WARNING_S = 0.2

# kind → {key: (parser, default)}; "at" and "for" are accepted by every kind.
_TIME_KEYS = {"at", "for", "warn", "by"}
_KINDS: dict[str, dict[str, object]] = {
    "link_loss": {},
    "frame_loss": {"rate": None, "seed": 0},
    "delay": {"by": None},
    "op_loss": {"joint": None, "code": AL_DEFAULT_CODE},
    "drive_fault": {"joint": None, "code": None, "warn": None},
    "encoder_glitch": {"joint": None, "counts": 5000},
    "torque_derate": {"joint": None, "permille": None},
    "brake_fail": {"joint": None, "hold": 0.0},
    "stall": {},
}
DRIVE_KINDS = ("drive_fault", "encoder_glitch", "torque_derate", "brake_fail")
_TIME = re.compile(r"^([0-9]*\.?[0-9]+(?:e[-+]?[0-9]+)?)(ms|s|c)?$")
FOREVER = 2**62
log = logging.getLogger("hil.emulator.faults")


@dataclass
class Fault:
    kind: str
    spec: str
    at_cycle: int = 0
    for_cycles: int = 1
    joint: int | None = None  # 1-based
    code: int = 0
    rate: float = 0.0
    seed: int = 0
    delay_s: float = 0.0
    stall_s: float = 0.0
    warn_cycles: int = 0
    counts: int = 0
    permille: int = 0
    hold: float = 0.0
    # run-time state
    active: bool = False
    done: bool = False
    drops: int = 0
    rng: random.Random = field(default_factory=random.Random, repr=False)

    @property
    def drive(self) -> int:
        return (self.joint or 1) - 1

    @property
    def end_cycle(self) -> int:
        return self.at_cycle + self.for_cycles


def _where(spec: str, key: str) -> str:
    return f"fault {spec!r}: {key}"


def _parse_time(spec: str, key: str, text: str, period_s: float) -> tuple[int, float]:
    """→ (cycles, seconds) for '2s', '150ms', '500c' or a bare number of seconds."""
    match = _TIME.match(text.strip().lower())
    if not match:
        raise ConfigError(
            f"{_where(spec, key)} = {text!r}: expected seconds ('2s', '150ms', '0.5') or cycles ('500c')"
        )
    value, unit = float(match.group(1)), match.group(2) or "s"
    if unit == "c":
        if value != int(value):
            raise ConfigError(f"{_where(spec, key)} = {text!r}: a cycle count is a whole number")
        return int(value), value * period_s
    seconds = value / 1000.0 if unit == "ms" else value
    return int(round(seconds / period_s)), seconds


def _parse_int(spec: str, key: str, text: str, low: int, high: int) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise ConfigError(f"{_where(spec, key)} = {text!r}: expected an integer (0x… for hex)") from None
    if not low <= value <= high:
        raise ConfigError(f"{_where(spec, key)} = {text!r} is outside [{low}, {high}]")
    return value


def _parse_float(spec: str, key: str, text: str, low: float, high: float, low_open: bool = False) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"{_where(spec, key)} = {text!r}: expected a number") from None
    if not (low < value if low_open else low <= value) or not value <= high:
        bracket = "(" if low_open else "["
        raise ConfigError(f"{_where(spec, key)} = {text!r} is outside {bracket}{low}, {high}]")
    return value


def parse_fault(spec: str, n_drives: int, period_s: float) -> Fault:
    """One SPEC → Fault; ConfigError naming the key, the value and the bound."""
    text = spec.strip()
    kind, _, rest = text.partition(":")
    kind = kind.strip()
    if kind not in _KINDS:
        raise ConfigError(f"fault {spec!r}: unknown kind {kind!r}; expected one of {', '.join(_KINDS)}")
    allowed = set(_KINDS[kind]) | {"at", "from", "for"}
    values: dict[str, str] = {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not value.strip():
            raise ConfigError(f"fault {spec!r}: {item!r} is not KEY=VALUE")
        if key not in allowed:
            raise ConfigError(
                f"fault {spec!r}: unknown key {key!r} for {kind}; expected {', '.join(sorted(allowed))}"
            )
        key = "at" if key == "from" else key
        if key in values:
            raise ConfigError(f"fault {spec!r}: {key!r} given twice")
        values[key] = value.strip()
    for key, default in _KINDS[kind].items():
        if default is None and key not in values and not (kind == "drive_fault" and key == "warn"):
            raise ConfigError(f"fault {spec!r}: {kind} needs {key}=…")
    fault = Fault(kind=kind, spec=text)
    if "at" in values:
        fault.at_cycle, _ = _parse_time(spec, "at", values["at"], period_s)
    # a condition lasts until the session ends unless `for` says otherwise; an event, one cycle
    whole_session = kind in ("frame_loss", "delay", "link_loss", "torque_derate", "brake_fail")
    fault.for_cycles = FOREVER if whole_session else 1
    if "for" in values:
        cycles, seconds = _parse_time(spec, "for", values["for"], period_s)
        if cycles < 1:
            raise ConfigError(
                f"{_where(spec, 'for')} = {values['for']!r} is shorter than one cycle ({period_s * 1e3:g} ms)"
            )
        fault.for_cycles = cycles
        if kind == "stall":
            if seconds > MAX_STALL_S:
                raise ConfigError(f"{_where(spec, 'for')} = {values['for']!r} exceeds {MAX_STALL_S:g} s")
            fault.stall_s = seconds
    elif kind == "stall":
        raise ConfigError(f"fault {spec!r}: stall needs for=… (at most {MAX_STALL_S:g} s)")
    if "joint" in values:
        fault.joint = _parse_int(spec, "joint", values["joint"], 1, n_drives)
    if kind == "frame_loss":
        fault.rate = _parse_float(spec, "rate", values["rate"], 0.0, 1.0, low_open=True)
        fault.seed = _parse_int(spec, "seed", values.get("seed", "0"), 0, 2**63)
    if kind == "delay":
        _, fault.delay_s = _parse_time(spec, "by", values["by"], period_s)
        if not 0.0 < fault.delay_s <= MAX_DELAY_S:
            raise ConfigError(f"{_where(spec, 'by')} = {values['by']!r} is outside (0, {MAX_DELAY_S:g} s]")
    if kind == "op_loss":
        fault.code = _parse_int(spec, "code", values.get("code", str(AL_DEFAULT_CODE)), 0x0001, 0xFFFF)
    if kind == "drive_fault":
        fault.code = _parse_int(spec, "code", values["code"], 0x1000, 0xFFFF)
        default_warn = f"{TEMPERATURE_WARNING_S}s" if fault.code == 0x4310 else "0c"
        fault.warn_cycles, _ = _parse_time(spec, "warn", values.get("warn", default_warn), period_s)
    if kind == "encoder_glitch":
        fault.counts = _parse_int(spec, "counts", values.get("counts", "5000"), -(2**31), 2**31 - 1)
    if kind == "torque_derate":
        fault.permille = _parse_int(spec, "permille", values["permille"], 0, 32767)
    if kind == "brake_fail":
        fault.hold = _parse_float(spec, "hold", values.get("hold", "0"), 0.0, 1.0)
    return fault


def parse_faults(specs, n_drives: int, period_s: float) -> list[Fault]:
    return [parse_fault(spec, n_drives, period_s) for spec in specs]


class FaultLog:
    """The ground truth, one JSON object per line, flushed at every event (a killed emulator keeps
    everything it recorded)."""

    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path else None
        self._file = None
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
            except OSError as error:
                raise ConfigError(f"--fault-log {str(self.path)!r}: {error.strerror or error}") from None
        self.events: list[dict] = []  # kept in memory too (tests, summary)

    def write(self, event: str, **fields) -> None:
        record = {"event": event, "wall_time_s": round(time.time(), 6), **fields}
        self.events.append(record)
        if event in ("inject", "clear"):  # one line each on the emulator's console (drops are counted)
            log.info("fault %s at session cycle %s: %s", event, fields.get("cycle"), fields.get("what"))
        if self._file is not None:
            self._file.write(json.dumps(record) + "\n")
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class FaultSchedule:
    """Decides, cycle by cycle, which faults are active; applies the drive-level ones to the
    DriveEmulator and tells the server what to do with a frame (pass, drop, delay, stall).

    A server calls begin() when a session begins, on_cycle(k) for each process-data request of the
    session (k = its cycle in the session, counted from 0: the master's cycles in lockstep, the
    plant's in real time), and frame_verdict() for every frame or
    message (process data or not) to learn whether it is lost."""

    def __init__(self, faults: list[Fault], emulator, log: FaultLog | None = None, transport: str = "zmq"):
        self.faults = faults
        self.emulator = emulator
        self.log = log or FaultLog(None)
        self.transport = transport
        self.session = 0
        self.cycle = -1
        self.on_op_loss = lambda fault, start: None  # the EtherCAT chain hooks its ESCs here
        self.sleep = time.sleep

    def __bool__(self) -> bool:
        return bool(self.faults)

    def begin(self) -> None:
        """A new session: every fault is scheduled again from cycle 0 (drive state is preserved)."""
        for fault in self.faults:
            if fault.active:
                self._stop(fault)
            fault.done = False
            fault.drops = 0
            fault.rng = random.Random(fault.seed)
        self.session += 1
        self.cycle = -1
        self.log.write(
            "session",
            session=self.session,
            transport=self.transport,
            plant_cycle=self.emulator.cycle,
            period_s=self.emulator.period_s,
            faults=[f.spec for f in self.faults],
        )

    def on_cycle(self, cycle: int) -> float:
        """Advance to session cycle `cycle`: start and stop faults. → seconds of stall to serve now."""
        self.cycle = cycle
        stall_s = 0.0
        for fault in self.faults:
            if fault.done:
                continue
            if fault.active and cycle >= fault.end_cycle:
                self._stop(fault)
                fault.done = True
                continue
            if fault.kind == "drive_fault" and fault.warn_cycles:
                self._temperature_warning(fault, cycle)
            start_cycle = fault.at_cycle + (fault.warn_cycles if fault.kind == "drive_fault" else 0)
            if not fault.active and cycle >= start_cycle:
                self._start(fault)
                if fault.kind == "stall":
                    stall_s += fault.stall_s
            if fault.active and fault.kind == "drive_fault":
                self.emulator.inject_drive_fault(fault.drive, fault.code)  # a reset does not clear it
        if stall_s:
            self.sleep(stall_s)
        return stall_s

    def _temperature_warning(self, fault: Fault, cycle: int) -> None:
        if cycle >= fault.at_cycle and not getattr(fault, "_warned", False):
            fault._warned = True  # type: ignore[attr-defined]
            self.emulator.inject_warning(fault.drive, True)
            self._record("inject", fault, phase="warning", statusword_bit=7)

    def frame_verdict(self) -> tuple[bool, float]:
        """For one frame or message now: → (lost, reply delay in seconds)."""
        lost, delay_s = False, 0.0
        for fault in self.faults:
            if not fault.active:
                continue
            if fault.kind == "link_loss":
                lost = True
            elif fault.kind == "frame_loss" and fault.rng.random() < fault.rate:
                lost = True
            elif fault.kind == "delay":
                delay_s = max(delay_s, fault.delay_s)
            if lost:
                fault.drops += 1
                self.log.write(
                    "drop",
                    kind=fault.kind,
                    session=self.session,
                    cycle=self.cycle,
                    plant_cycle=self.emulator.cycle,
                )
                return True, 0.0
        return False, delay_s

    def op_lost(self) -> list[Fault]:
        """Active op_loss faults (the ZeroMQ server reports them in its pdo replies)."""
        return [f for f in self.faults if f.active and f.kind == "op_loss"]

    def _record(self, event: str, fault: Fault, **extra) -> None:
        fields = {
            "kind": fault.kind,
            "spec": fault.spec,
            "session": self.session,
            "cycle": self.cycle,
            "plant_cycle": self.emulator.cycle,
        }
        fields["what"] = fault.spec + (f" ({extra['phase']})" if "phase" in extra else "")
        if fault.joint is not None:
            fields["joint"] = fault.joint
        if fault.kind in ("drive_fault", "op_loss"):
            fields["code"] = f"0x{fault.code:04X}"
        self.log.write(event, **fields, **extra)

    def _start(self, fault: Fault) -> None:
        fault.active = True
        emulator = self.emulator
        if fault.kind == "drive_fault":
            emulator.inject_drive_fault(fault.drive, fault.code)
        elif fault.kind == "encoder_glitch":
            emulator.inject_encoder_offset(fault.drive, fault.counts)
        elif fault.kind == "torque_derate":
            emulator.inject_torque_limit(fault.drive, fault.permille)
        elif fault.kind == "brake_fail":
            emulator.inject_brake_hold(fault.drive, fault.hold)
        elif fault.kind == "op_loss":
            self.on_op_loss(fault, True)
        extra = {"stall_s": fault.stall_s} if fault.kind == "stall" else {}
        self._record("inject", fault, **extra)

    def _stop(self, fault: Fault) -> None:
        fault.active = False
        emulator = self.emulator
        if fault.kind == "drive_fault" and fault.warn_cycles:
            emulator.inject_warning(fault.drive, False)
            fault._warned = False  # type: ignore[attr-defined]
        elif fault.kind == "encoder_glitch":
            emulator.inject_encoder_offset(fault.drive, 0)
        elif fault.kind == "torque_derate":
            emulator.inject_torque_limit(fault.drive, None)
        elif fault.kind == "brake_fail":
            emulator.inject_brake_hold(fault.drive, 1.0)
        elif fault.kind == "op_loss":
            self.on_op_loss(fault, False)
        extra = {"drops": fault.drops} if fault.kind in ("link_loss", "frame_loss") else {}
        self._record("clear", fault, **extra)

    def close(self) -> None:
        self.log.write(
            "summary",
            session=self.session,
            drops={f.spec: f.drops for f in self.faults if f.kind in ("link_loss", "frame_loss")},
        )
        self.log.close()
