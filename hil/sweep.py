"""hil sweep: many ordinary lockstep `hil run`s, scheduled on Ray, streamed into one Parquet table.

A sweep file names a base scenario, the controllers, fixed settings and axes. Each case (a point of
the axes) is run once per controller; each such run is a Ray task declaring 1 CPU that starts
`python -m hil.cli run ... --json` in its own process group: its own emulator process on a private
ipc endpoint, its own cycle log. So a row of the table is, by construction, what the `hil run`
command stored with it prints (the same code path, the same numbers).

Where the code comes from on the workers: a Ray worker imports `hil` like any other package, so
every node needs the project installed (`pip install -e .` of the same commit, e.g. in the
node's image), with its dependencies. Paths inside the project (scenario, drives file) travel
as paths relative to the project root and each worker resolves them against its own copy, so
the checkout may sit at a different place on each node. Paths outside the project must exist
on every node (a shared file system). In-process (`ray.init()`, the default) and on a
`ray.cluster_utils.Cluster` on one machine the workers inherit this process's environment,
PYTHONPATH included.

Axes (param names):
- payload: `payload_kg`, `payload_com_x_m`, `payload_com_y_m`, `payload_com_z_m` (flange frame);
- emulator-side truths, written into a private copy of the drives file: `emulator.<term>_scale`
  for the friction terms fv1, fv2, fc, fo, stiction, load_friction, `emulator.friction_scale`
  (all of them at once), `emulator.rotor_inertia_scale`, `emulator.ripple_scale`,
  `emulator.noise_seed` (an integer), `emulator.lockstep_watchdog_timeout_s`;
- any scenario value by its key, passed as `hil run --set`: `trajectory.period_s`,
  `controllers.ppc_stdo.tp_s`, `controllers.idc.kd` (a number is broadcast over the joints).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import SECTIONS, Scenario, apply_overrides, load_scenario
from hilbase.errors import ConfigError
from hilbase.files import read_toml
from hilbase.rt import helper_env
from transport.shm_link import SHM_SUPPORTED

PROJECT_ROOT = Path(__file__).resolve().parent.parent
PAYLOAD_PARAMS = ("payload_kg", "payload_com_x_m", "payload_com_y_m", "payload_com_z_m")
FRICTION_KEYS = {
    "fv1": ("fv1",),
    "fv2": ("fv2",),
    "fc": ("fc",),
    "fo": ("fo",),
    "stiction": ("stiction_nm",),
    "load_friction": ("load_friction_coefficient",),
}
#: emulator.<name> → the drive keys it scales
EMULATOR_SCALES: dict[str, tuple[str, ...]] = {f"{name}_scale": keys for name, keys in FRICTION_KEYS.items()}
EMULATOR_SCALES["friction_scale"] = tuple(k for keys in FRICTION_KEYS.values() for k in keys)
EMULATOR_SCALES["rotor_inertia_scale"] = ("rotor_inertia_kgm2",)
EMULATOR_SCALES["ripple_scale"] = ("ripple_nm",)
EMULATOR_INTEGERS = ("noise_seed",)
#: top-level keys of the drives file a sweep may set: in lockstep the watchdog only has to catch a
#: master that went away, and a heavily loaded machine can stall a run for longer than 1 s
EMULATOR_TOP_KEYS = ("lockstep_watchdog_timeout_s",)
DISTRIBUTIONS = ("uniform", "normal", "loguniform")
STATUS_OK = "ok"
DEFAULT_TIMEOUT_S = 900.0


# ---------------------------------------------------------------------------------------------
# The sweep file


@dataclass
class Axis:
    param: str
    values: list[Any] | None = None  # a grid (values, or a range low..high in steps)
    distribution: str | None = None  # or a random distribution
    spec: dict = field(default_factory=dict)


@dataclass
class Sweep:
    path: Path
    scenario: Scenario
    controllers: list[str]
    model: str | None
    timeout_s: float
    fixed: dict[str, Any]
    grid: list[Axis]
    random: list[Axis]
    samples: int
    seed: int
    method: str  # latin_hypercube | independent

    @property
    def params(self) -> list[str]:
        return list(self.fixed) + [a.param for a in self.grid + self.random]


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    raw = read_toml(path)
    known = {"scenario", "controllers", "model", "timeout_s", "fixed", "axis", "sampling", "description"}
    unknown = set(raw) - known
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    if "scenario" not in raw:
        raise ConfigError(f"{path}: missing 'scenario' (the base scenario, relative to this file)")
    scenario = load_scenario((path.parent / raw["scenario"]).resolve())
    controllers = raw.get("controllers", scenario.section("experiment").get("controllers", ["ppc_stdo"]))
    for name in controllers:
        scenario.controller_gains(name)  # a ConfigError naming the scenario if it has no such law
    model = raw.get("model")
    if model not in (None, "auto", "identified", "urdf"):
        raise ConfigError(f"{path}: model = {model!r}; expected auto, identified or urdf")
    fixed = dict(raw.get("fixed", {}))
    for param, value in fixed.items():
        _check_param(path, f"fixed.{param}", param, scenario)
        fixed[param] = _typed(param, value)
    grid, random = [], []
    for i, table in enumerate(raw.get("axis", [])):
        where = f"{path}: axis[{i}]"
        param = table.get("param")
        _check_param(path, f"axis[{i}].param", param, scenario)
        if "values" in table:
            grid.append(Axis(param, [_typed(param, v) for v in table["values"]]))
        elif "distribution" in table:
            kind = table["distribution"]
            if kind not in DISTRIBUTIONS:
                raise ConfigError(f"{where}.distribution = {kind!r}; expected one of {DISTRIBUTIONS}")
            need = ("mean", "std") if kind == "normal" else ("low", "high")
            for key in need:
                if not isinstance(table.get(key), (int, float)):
                    raise ConfigError(f"{where}: distribution {kind} needs a number '{key}'")
            if kind == "loguniform" and not 0 < table["low"] < table["high"]:
                raise ConfigError(
                    f"{where}: loguniform needs 0 < low < high, have {table['low']}, {table['high']}"
                )
            random.append(Axis(param, distribution=kind, spec=table))
        elif {"low", "high", "steps"} <= set(table):
            steps = table["steps"]
            if not isinstance(steps, int) or steps < 1:
                raise ConfigError(f"{where}.steps = {steps!r}; expected an integer >= 1")
            values = np.linspace(float(table["low"]), float(table["high"]), steps).tolist()
            grid.append(Axis(param, [_typed(param, v) for v in values]))
        else:
            raise ConfigError(
                f"{where} ({param}): give values = [...], a range (low, high, steps) or a distribution "
                f"({', '.join(DISTRIBUTIONS)})"
            )
    sampling = raw.get("sampling", {})
    method = sampling.get("method", "latin_hypercube")
    if method not in ("latin_hypercube", "independent"):
        raise ConfigError(f"{path}: sampling.method = {method!r}; expected latin_hypercube or independent")
    samples = int(sampling.get("samples", 1 if not random else 0))
    if random and samples < 1:
        raise ConfigError(f"{path}: random axes need sampling.samples >= 1")
    return Sweep(
        path=path.resolve(),
        scenario=scenario,
        controllers=list(controllers),
        model=model,
        timeout_s=float(raw.get("timeout_s", DEFAULT_TIMEOUT_S)),
        fixed=fixed,
        grid=grid,
        random=random,
        samples=samples if random else 1,
        seed=int(sampling.get("seed", 0)),
        method=method,
    )


def _check_param(path: Path, where: str, param, scenario: Scenario) -> None:
    if not isinstance(param, str):
        raise ConfigError(f"{path}: {where} = {param!r} must be a parameter name")
    if param in PAYLOAD_PARAMS:
        return
    head, _, rest = param.partition(".")
    if head == "emulator":
        if rest in EMULATOR_SCALES or rest in EMULATOR_INTEGERS or rest in EMULATOR_TOP_KEYS:
            return
        raise ConfigError(
            f"{path}: {where} = {param!r}; emulator parameters are "
            f"{sorted('emulator.' + k for k in (*EMULATOR_SCALES, *EMULATOR_INTEGERS, *EMULATOR_TOP_KEYS))}"
        )
    if head in SECTIONS and rest:
        table: Any = scenario.raw
        for part in param.split("."):
            if not isinstance(table, dict) or part not in table:
                raise ConfigError(f"{path}: {where} = {param!r}: {scenario.path} has no such key")
            table = table[part]
        return
    raise ConfigError(
        f"{path}: {where} = {param!r}; expected one of {list(PAYLOAD_PARAMS)}, emulator.<...>, "
        f"or a scenario key SECTION.KEY"
    )


def _typed(param: str, value):
    """Payload and emulator scales as floats, the noise seed as an integer, scenario values as
    written (an integer key such as trajectory.laps stays an integer)."""
    if param == "emulator.noise_seed":
        return int(round(float(value)))
    if param in PAYLOAD_PARAMS or param.startswith("emulator."):
        return float(value)
    if isinstance(value, list):
        return [v if isinstance(v, int) and not isinstance(v, bool) else float(v) for v in value]
    return value


def sample_unit(n: int, d: int, seed: int, method: str) -> np.ndarray:
    """n points in [0, 1)^d: a Latin hypercube (each axis cut into n strata, one point in each,
    strata paired at random; McKay, Beckman and Conover 1979) or independent uniforms."""
    rng = np.random.default_rng(seed)
    if method == "independent":
        return rng.random((n, d))
    return np.column_stack([(rng.permutation(n) + rng.random(n)) / n for _ in range(d)])


def _from_unit(axis: Axis, u: np.ndarray) -> np.ndarray:
    s = axis.spec
    if axis.distribution == "uniform":
        values = s["low"] + u * (s["high"] - s["low"])
    elif axis.distribution == "loguniform":
        values = np.exp(math.log(s["low"]) + u * (math.log(s["high"]) - math.log(s["low"])))
    else:
        from scipy.stats import norm

        values = norm.ppf(np.clip(u, 1e-12, 1 - 1e-12), loc=s["mean"], scale=s["std"])
        values = np.clip(values, s.get("low", -np.inf), s.get("high", np.inf))  # optional truncation
    return values


def cases(sweep: Sweep) -> list[dict[str, Any]]:
    """Every case's inputs, in order: the grid's product (file order, last axis fastest), each
    point with the same random samples."""
    unit = sample_unit(sweep.samples, len(sweep.random), sweep.seed, sweep.method) if sweep.random else None
    drawn = [_from_unit(a, unit[:, j]) for j, a in enumerate(sweep.random)] if unit is not None else []
    out = []
    for point in itertools.product(*[a.values or [] for a in sweep.grid]):
        for k in range(sweep.samples):
            inputs = dict(sweep.fixed)
            inputs.update({a.param: v for a, v in zip(sweep.grid, point)})
            inputs.update({a.param: _typed(a.param, float(v[k])) for a, v in zip(sweep.random, drawn)})
            out.append(inputs)
    return out


# ---------------------------------------------------------------------------------------------
# One run: inputs → the `hil run` command, the private drives file, the input hash


def _canonical(value) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else "absent"


def scenario_hash(scenario: Scenario) -> str:
    """The scenario and every file behind it (URDF, drives file, identified model)."""
    model_file = scenario.resolve(scenario.section("experiment").get("model_file", "identified.json"))
    content = {
        "raw": scenario.raw,
        "urdf": _file_digest(scenario.urdf_path),
        "drives": _file_digest(scenario.emulator_path),
        "model": _file_digest(model_file),
    }
    return hashlib.sha256(_canonical(content).encode()).hexdigest()[:16]


def project_path(path: Path) -> str:
    """Inside the project: relative to its root (each worker resolves it against its own copy)."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(PROJECT_ROOT))
    except ValueError:
        return str(path)


def from_project(path: str, root: Path = PROJECT_ROOT) -> Path:
    return Path(path) if os.path.isabs(path) else root / path


def toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise ConfigError(f"cannot write {value!r} as a TOML value")


def dump_toml(raw: dict) -> str:
    """A drives file's shape: top-level values, tables, arrays of tables (one level deep)."""
    lines = [f"{k} = {toml_value(v)}" for k, v in raw.items() if not isinstance(v, (dict, list)) or _plain(v)]
    for key, value in raw.items():
        if isinstance(value, dict):
            lines += ["", f"[{key}]"] + [f"{k} = {toml_value(v)}" for k, v in value.items()]
        elif isinstance(value, list) and not _plain(value):
            for table in value:
                lines += ["", f"[[{key}]]"] + [f"{k} = {toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def _plain(value) -> bool:
    return not isinstance(value, dict) and not (
        isinstance(value, list) and any(isinstance(v, dict) for v in value)
    )


def private_drives_toml(base_drives: Path, emulator: dict[str, Any]) -> str:
    """The base drives file with the case's emulator-side truths applied; its URDF by absolute path."""
    raw = read_toml(base_drives)
    raw["urdf"] = str((base_drives.parent / raw["urdf"]).resolve())
    for name, value in sorted(emulator.items()):
        if name == "noise_seed":
            raw.setdefault("noise", {})["seed"] = int(value)
            continue
        if name in EMULATOR_TOP_KEYS:
            raw[name] = float(value)
            continue
        for drive in raw["drive"]:
            for key in EMULATOR_SCALES[name]:
                if key in drive:
                    drive[key] = float(drive[key]) * float(value)
    return "# hil sweep: a private copy of " + str(base_drives) + "\n" + dump_toml(raw)


@dataclass
class RunSpec:
    """One row to produce: a case under one controller. Plain data, sent to a Ray worker."""

    case_index: int
    controller: str
    inputs: dict[str, Any]
    scenario: str  # project-relative or absolute
    base_drives: str
    payload_kg: float
    payload_com_m: list[float]
    sets: list[str]
    emulator: dict[str, Any]
    model: str | None
    timeout_s: float
    scenario_hash: str
    input_hash: str
    case_hash: str
    log_path: str | None = None

    def argv(self, emulator_config: str | None) -> list[str]:
        """`hil run` arguments (without the program name)."""
        args = ["run", self.scenario, "--controller", self.controller, "--payload", repr(self.payload_kg)]
        args += ["--payload-com", *[repr(v) for v in self.payload_com_m], "--clock", "lockstep"]
        # Shared memory where it runs, without spinning: the runs of a sweep share the CPUs, and
        # a futex hand-off costs less than ZeroMQ's (its I/O threads wake on both sides).
        args += ["--transport", "shm", "--spin-us", "0"] if SHM_SUPPORTED else ["--transport", "zmq"]
        if self.model:
            args += ["--model", self.model]
        for assignment in self.sets:
            args += ["--set", assignment]
        if emulator_config:
            args += ["--emulator-config", emulator_config]
        return args


def run_specs(sweep: Sweep, limit: int | None = None) -> list[RunSpec]:
    scenario = sweep.scenario
    digest = scenario_hash(scenario)
    experiment = scenario.section("experiment")
    specs = []
    for index, inputs in enumerate(cases(sweep)[:limit]):
        com = [float(v) for v in experiment.get("payload_com_m", [0.0, 0.0, 0.05])]
        for axis, name in enumerate(("x", "y", "z")):
            if f"payload_com_{name}_m" in inputs:
                com[axis] = float(inputs[f"payload_com_{name}_m"])
        payload = float(inputs.get("payload_kg", experiment.get("payloads_kg", [0.0])[0]))
        emulator = {p.split(".", 1)[1]: v for p, v in inputs.items() if p.startswith("emulator.")}
        sets = []
        for param, value in inputs.items():
            if param in PAYLOAD_PARAMS or param.startswith("emulator."):
                continue
            base: Any = scenario.raw
            for part in param.split("."):
                base = base[part]
            if isinstance(base, list) and not isinstance(value, list):
                value = [value] * len(base)  # one number for every joint
            sets.append(f"{param}={toml_value(value)}")
        case_key = {
            "scenario": digest,
            "payload_kg": payload,
            "payload_com_m": com,
            "sets": sets,
            "emulator": emulator,
            "model": sweep.model,
        }
        case_hash = hashlib.sha256(_canonical(case_key).encode()).hexdigest()[:16]
        for controller in sweep.controllers:
            input_hash = hashlib.sha256(
                _canonical({**case_key, "controller": controller}).encode()
            ).hexdigest()
            specs.append(
                RunSpec(
                    case_index=index,
                    controller=controller,
                    inputs=inputs,
                    scenario=project_path(scenario.path),
                    base_drives=project_path(scenario.emulator_path),
                    payload_kg=payload,
                    payload_com_m=com,
                    sets=sets,
                    emulator=emulator,
                    model=sweep.model,
                    timeout_s=sweep.timeout_s,
                    scenario_hash=digest,
                    input_hash=input_hash[:20],
                    case_hash=case_hash,
                )
            )
    return specs


# ---------------------------------------------------------------------------------------------
# On the worker

# Kills the run's process group (hil run, its emulator, its log writer) once its stdin closes:
# when the task finishes, or when the worker that started it dies (SIGKILL included).
_REAPER = (
    "import os, signal, sys\n"
    "sys.stdin.read()\n"
    "try:\n    os.killpg(int(sys.argv[1]), signal.SIGKILL)\n"
    "except (ProcessLookupError, PermissionError):\n    pass\n"
)


def execute(spec: RunSpec) -> dict[str, Any]:
    """Run one `hil run` to completion or timeout; a result row (metrics or the failure)."""
    import hil

    root = Path(hil.__file__).resolve().parent.parent  # this worker's copy of the project
    started = time.monotonic()
    row: dict[str, Any] = {"node": socket.gethostname(), "worker_pid": os.getpid()}
    import ray

    row["node_id"] = ray.get_runtime_context().get_node_id() if ray.is_initialized() else ""
    with tempfile.TemporaryDirectory(prefix="hil-sweep-") as tmp:
        emulator_config = None
        if spec.emulator:
            emulator_config = str(Path(tmp) / "drives.toml")
            drives = from_project(spec.base_drives, root)
            Path(emulator_config).write_text(private_drives_toml(drives, spec.emulator))
        argv = spec.argv(emulator_config)
        argv[1] = str(from_project(spec.scenario, root))
        log_path = spec.log_path or str(Path(tmp) / "run.cyclelog")
        argv += ["--log", log_path, "--json"]
        env = helper_env(
            dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]))
        )
        process = subprocess.Popen(
            [sys.executable, "-m", "hil.cli", *argv],
            cwd=root,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        reaper = subprocess.Popen(
            [sys.executable, "-c", _REAPER, str(process.pid)], stdin=subprocess.PIPE, start_new_session=True
        )
        try:
            stdout, stderr = process.communicate(timeout=spec.timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.communicate()
            row.update(status="timeout", reason=f"no result within timeout_s = {spec.timeout_s:g} s")
            stdout, stderr = "", ""
        finally:
            assert reaper.stdin is not None
            reaper.stdin.close()
            reaper.wait()
        if process.returncode == 0:
            row["frames_missed"] = _frames_missed(log_path)
    row["wall_s"] = time.monotonic() - started
    if "status" in row:
        return row
    result = _last_json(stdout)
    if process.returncode == 0 and result is not None:
        row.update(status=STATUS_OK, reason="", result=result)
        return row
    message = _error_line(stderr)
    if process.returncode > 0 and message.startswith("hil run: error:"):
        faulted = (
            process.returncode == 3 or "fault" in message.lower() or "0x" in message
        )  # 3: cli.EXIT_DRIVE_FAULT
        row.update(status="fault" if faulted else "error", reason=message)
    else:
        row.update(status="crash", reason=f"hil run exited with {process.returncode}: {message}")
    return row


def _frames_missed(log_path: str) -> int | None:
    """Cycles whose answer came later than [transport].timeout_s and were held: in lockstep only a
    starved machine does that, and such a row depends on the load (it will not rerun exactly)."""
    from hil.cyclelog import read_cycle_log

    try:
        return int(np.count_nonzero(read_cycle_log(log_path)["frames_missed"]))
    except (OSError, ValueError, KeyError):
        return None


def _last_json(stdout: str):
    for line in reversed(stdout.strip().splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                return None
    return None


def _error_line(stderr: str) -> str:
    at = stderr.rfind("hil run: error:")  # may follow an unfinished progress bar on its line
    if at >= 0:
        return stderr[at:].strip().splitlines()[0][:500]
    lines = [part.strip() for line in stderr.splitlines() for part in line.split("\r")]
    tail = [line for line in lines if line and "[" not in line[:40]]  # not the progress bar
    return " | ".join(tail[-3:])[:500]


# ---------------------------------------------------------------------------------------------
# The table


def joint_count(sweep: Sweep) -> int:
    return len(sweep.scenario.joint_names)


def table_schema(sweep: Sweep):
    import pyarrow as pa

    n = joint_count(sweep)
    fields = [
        ("input_hash", pa.string()),
        ("case_hash", pa.string()),
        ("case_index", pa.int64()),
        ("controller", pa.string()),
        ("status", pa.string()),
        ("reason", pa.string()),
        ("payload_kg", pa.float64()),
        ("payload_com_x_m", pa.float64()),
        ("payload_com_y_m", pa.float64()),
        ("payload_com_z_m", pa.float64()),
    ]
    sample = cases(sweep)[0] if sweep.params else {}
    for param in sweep.params:
        if param in PAYLOAD_PARAMS:
            continue
        value = sample.get(param)
        kind = (
            pa.int64()
            if isinstance(value, int)
            else pa.float64()
            if isinstance(value, float)
            else pa.string()
        )
        fields.append((param, kind))
    fields += [("inputs", pa.string()), ("mean_rmse_deg", pa.float64()), ("max_abs_deg", pa.float64())]
    for metric in ("rmse_deg", "mean_abs_deg", "max_abs_deg"):
        fields += [(f"{metric}_j{j + 1}", pa.float64()) for j in range(n)]
    fields += [
        ("cycles", pa.int64()),
        ("dropped_records", pa.int64()),
        ("frames_missed", pa.int64()),
        ("wall_s", pa.float64()),
        ("model", pa.string()),
        ("node", pa.string()),
        ("node_id", pa.string()),
        ("worker_pid", pa.int64()),
        ("hil_version", pa.string()),
        ("scenario_hash", pa.string()),
        ("sweep", pa.string()),
        ("command", pa.string()),
    ]
    return pa.schema(fields)


def make_row(spec: RunSpec, outcome: dict[str, Any], command: str, version: str, sweep_path: str) -> dict:
    row: dict[str, Any] = {
        "input_hash": spec.input_hash,
        "case_hash": spec.case_hash,
        "case_index": spec.case_index,
        "controller": spec.controller,
        "status": outcome.get("status", "crash"),
        "reason": outcome.get("reason", ""),
        "payload_kg": spec.payload_kg,
        "payload_com_x_m": spec.payload_com_m[0],
        "payload_com_y_m": spec.payload_com_m[1],
        "payload_com_z_m": spec.payload_com_m[2],
        "inputs": _canonical(spec.inputs),
        "wall_s": outcome.get("wall_s"),
        "frames_missed": outcome.get("frames_missed"),
        "node": outcome.get("node"),
        "node_id": outcome.get("node_id"),
        "worker_pid": outcome.get("worker_pid"),
        "hil_version": version,
        "scenario_hash": spec.scenario_hash,
        "sweep": sweep_path,
        "command": command,
    }
    for param, value in spec.inputs.items():
        if param not in PAYLOAD_PARAMS:
            row[param] = _canonical(value) if isinstance(value, list) else value
    result = outcome.get("result")
    if result:
        for metric in ("rmse_deg", "mean_abs_deg", "max_abs_deg"):
            for j, value in enumerate(result[metric]):
                row[f"{metric}_j{j + 1}"] = value
        row["mean_rmse_deg"] = float(np.mean(result["rmse_deg"]))
        row["max_abs_deg"] = float(np.max(result["max_abs_deg"]))
        row.update(cycles=result.get("cycles"), dropped_records=result.get("dropped_records"))
        row["model"] = result.get("model")
    return row


def read_table(path: Path, schema=None):
    import pyarrow.parquet as pq

    if not path.exists():
        return None
    table = pq.read_table(path)
    if schema is not None and set(table.schema.names) != set(schema.names):
        raise ConfigError(
            f"{path}: its columns are not this sweep's (differing: "
            f"{sorted(set(table.schema.names) ^ set(schema.names))}); use another --out"
        )
    return table.select(schema.names).cast(schema) if schema is not None else table


def write_table(path: Path, tables: list, schema):
    """The whole table, atomically: a reader (or an interrupted sweep) never sees half a file.
    Returns it as one Arrow table."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.concat_tables(tables).combine_chunks() if tables else schema.empty_table()
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return table


def project_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        text = version("hil")
    except PackageNotFoundError:
        text = "unknown"
    try:
        commit = subprocess.run(
            ["git", "-C", str(PROJECT_ROOT), "rev-parse", "--short=12", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(PROJECT_ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        if commit:
            text += f"+g{commit}" + (".dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return text


def private_drives_dir(out: Path) -> Path:
    return out.with_name(out.stem + ".drives")


def rerun_command(spec: RunSpec, out: Path) -> str:
    """The `hil run` that reproduces the row, run from the project root."""
    emulator_config = None
    if spec.emulator:
        emulator_config = project_path(private_drives_dir(out) / f"{spec.case_hash}.toml")
    return shlex.join(["hil", *spec.argv(emulator_config)])


# ---------------------------------------------------------------------------------------------
# The driver


@dataclass
class SweepSummary:
    rows_total: int
    rows_skipped: int
    rows_run: int
    rows_failed: int
    wall_s: float
    workers: int
    nodes: list[str]
    ray_task_overhead_ms: float
    median_row_wall_s: float

    @property
    def rows_per_s(self) -> float:
        return self.rows_run / self.wall_s if self.wall_s > 0 else 0.0


def _connect(address: str | None, workers: int | None) -> tuple[bool, int]:
    """ray.init: in-process by default, or an existing cluster. (we started it, concurrency)."""
    import ray

    started = False
    if not ray.is_initialized():
        # The workers import the project as installed on their node (see the module docstring);
        # locally they inherit this process's environment, PYTHONPATH included.
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            for attempt in range(3):
                try:
                    ray.init(
                        num_cpus=workers or os.cpu_count() or 1,
                        include_dashboard=False,
                        log_to_driver=False,
                        object_store_memory=200 * 1024 * 1024,
                    )
                    break
                except Exception as error:
                    # Ray gives a new raylet a fixed 30 s to register, which a loaded machine misses.
                    if "timed out during startup" not in str(error) or attempt == 2:
                        raise
                    ray.shutdown()
        started = True
    cpus = int(ray.cluster_resources().get("CPU", 1))
    return started, max(1, min(workers, cpus) if workers else cpus)


def _task_overhead_ms() -> float:
    """Ray's own cost per task here: the mean round trip of an empty 1-CPU task, sequentially."""
    import ray

    @ray.remote(num_cpus=1)
    def noop() -> int:
        return 0

    ray.get([noop.remote() for _ in range(4)])  # workers up
    started = time.perf_counter()
    for _ in range(20):
        ray.get(noop.remote())
    return (time.perf_counter() - started) / 20 * 1e3


class _Progress:
    """A rich bar with rate and ETA on a terminal; otherwise one line per finished row."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.failed = total, 0, 0
        self.bar = None
        if enabled and sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(
                TextColumn("hil sweep"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[rate]}"),
                TextColumn("failed {task.fields[failed]}"),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                console=Console(stderr=True),
            )
            self.bar.start()
            self.task = self.bar.add_task("sweep", total=total, rate="", failed=0)
        self.enabled = enabled
        self.started = time.monotonic()

    def advance(self, row: dict) -> None:
        self.done += 1
        self.failed += row["status"] != STATUS_OK
        elapsed = time.monotonic() - self.started
        rate = self.done / elapsed * 60 if elapsed > 0 else 0.0
        if self.bar is not None:
            self.bar.update(self.task, advance=1, rate=f"{rate:.1f} rows/min", failed=self.failed)
        elif self.enabled:
            eta = (self.total - self.done) / (self.done / elapsed) if self.done else float("nan")
            metric = (
                f"mean RMSE {row['mean_rmse_deg']:.5f} deg" if row.get("mean_rmse_deg") else row["reason"]
            )
            print(
                f"hil sweep: {self.done}/{self.total} case {row['case_index']} {row['controller']}: "
                f"{row['status']} {metric} ({rate:.1f} rows/min, ETA {eta:.0f} s)",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def run_sweep(
    sweep: Sweep,
    out: Path,
    address: str | None = None,
    workers: int | None = None,
    limit: int | None = None,
    log_dir: Path | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    on_submit: Callable[[int], None] | None = None,
) -> SweepSummary:
    """Run every missing row of the sweep on Ray, appending to the Parquet table at out."""
    import pyarrow as pa
    import ray

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    schema = table_schema(sweep)
    specs = run_specs(sweep, limit)
    existing = read_table(out, schema)
    tables = []  # the table so far, as Arrow tables: a row is converted once, not at every write
    if existing is not None:
        if retry_failed:
            import pyarrow.compute as pc

            existing = existing.filter(pc.equal(existing["status"], STATUS_OK))
        tables.append(existing)
    done = set(existing.column("input_hash").to_pylist()) if existing is not None else set()
    rows: list[dict] = []
    todo = [s for s in specs if s.input_hash not in done]
    drives_dir = private_drives_dir(out)
    for spec in todo:  # the private drives files the rerun commands name
        if spec.emulator:
            drives_dir.mkdir(exist_ok=True)
            target = drives_dir / f"{spec.case_hash}.toml"
            if not target.exists():
                target.write_text(private_drives_toml(from_project(spec.base_drives), spec.emulator))
        if log_dir is not None:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
            spec.log_path = str(Path(log_dir).resolve() / f"{spec.case_hash}-{spec.controller}.cyclelog")
    version = project_version()
    started_ray, concurrency = _connect(address, workers)
    try:
        overhead_ms = _task_overhead_ms()
        # A worker that dies (crash, OOM, kill) is retried by Ray on another worker; a run that
        # fails is a row with its reason, not an exception.
        task = ray.remote(num_cpus=1, max_retries=2)(execute)
        bar = _Progress(len(todo), progress)
        started = time.monotonic()
        pending: dict[Any, RunSpec] = {}
        queue = list(todo)
        walls, failed, last_write = [], 0, 0.0
        try:
            while queue or pending:
                while queue and len(pending) < concurrency:
                    spec = queue.pop(0)
                    pending[task.remote(spec)] = spec
                    if on_submit:
                        on_submit(len(todo) - len(queue))
                ready, _ = ray.wait(list(pending), num_returns=1)
                spec = pending.pop(ready[0])
                try:
                    outcome = ray.get(ready[0])
                except ray.exceptions.RayError as error:  # retries exhausted
                    outcome = {"status": "crash", "reason": f"{type(error).__name__}: {str(error)[:400]}"}
                row = make_row(spec, outcome, rerun_command(spec, out), version, project_path(sweep.path))
                rows.append(row)
                tables.append(pa.Table.from_pylist([row], schema=schema))
                failed += row["status"] != STATUS_OK
                if row.get("wall_s") is not None:
                    walls.append(row["wall_s"])
                bar.advance(row)
                if time.monotonic() - last_write > 1.0 or not (queue or pending):
                    tables = [write_table(out, tables, schema)]
                    last_write = time.monotonic()
        finally:
            write_table(out, tables, schema)
            bar.close()
        wall = time.monotonic() - started
        nodes = sorted({r["node_id"] for r in rows if r.get("node_id")})
    finally:
        if started_ray:
            ray.shutdown()
    return SweepSummary(
        rows_total=len(specs),
        rows_skipped=len(specs) - len(todo),
        rows_run=len(todo),
        rows_failed=failed,
        wall_s=wall,
        workers=concurrency,
        nodes=nodes,
        ray_task_overhead_ms=overhead_ms,
        median_row_wall_s=float(np.median(walls)) if walls else float("nan"),
    )


def dry_run(sweep: Sweep, out: Path | None, limit: int | None) -> str:
    """The cases and what they would cost."""
    from controller.trajectory import build_reference

    specs = run_specs(sweep, limit)
    existing = read_table(Path(out), table_schema(sweep)) if out else None
    done_rows = existing.to_pylist() if existing is not None else []
    done = {r["input_hash"] for r in done_rows}
    lines = [
        f"{sweep.path.name}: base scenario {project_path(sweep.scenario.path)}, controllers {sweep.controllers}"
    ]
    lines.append("case  " + "  ".join(f"{p:>16}" for p in sweep.params))
    seen = set()
    for spec in specs:
        if spec.case_index in seen:
            continue
        seen.add(spec.case_index)
        lines.append(
            f"{spec.case_index:4d}  " + "  ".join(f"{_short(spec.inputs[p]):>16}" for p in sweep.params)
        )
    cycles = {}
    for spec in specs:
        key = _length_key(spec)
        if key not in cycles:
            scenario = load_scenario(sweep.scenario.path)
            apply_overrides(scenario, list(key))
            reference = build_reference(
                scenario.urdf_path, scenario.flange_frame, scenario.section("trajectory"), scenario.period_s
            )
            cycles[key] = len(reference.t_s)
    todo = [s for s in specs if s.input_hash not in done]
    total_cycles = sum(cycles[_length_key(spec)] for spec in todo)
    measured = [r["wall_s"] / r["cycles"] for r in done_rows if r["status"] == STATUS_OK and r.get("cycles")]
    if measured:
        per_cycle_s, basis = float(np.median(measured)), f"{len(measured)} rows already in {out}"
    else:  # lockstep over ZeroMQ runs at ~3-5x real time here (hil bench), plus process start-up
        per_cycle_s, basis = (
            0.0003 + 8.0 / max(float(np.mean(list(cycles.values()))), 1.0),
            "an assumed ~0.3 ms/cycle + 8 s start-up",
        )
    cpu_s = total_cycles * per_cycle_s
    lines.append(
        f"{len(seen)} cases × {len(sweep.controllers)} controllers = {len(specs)} rows; "
        f"{len(specs) - len(todo)} already in the table, {len(todo)} to run; "
        f"{total_cycles} cycles ({total_cycles * sweep.scenario.period_s:.0f} s simulated)"
    )
    lines.append(
        f"cost ≈ {cpu_s / 3600:.2f} CPU-hours ({cpu_s / 60:.1f} min on 1 worker, "
        f"{cpu_s / 60 / 2:.1f} on 2), from {basis}"
    )
    return "\n".join(lines)


def _length_key(spec: RunSpec) -> tuple[str, ...]:
    """The settings a run's length depends on."""
    return tuple(a for a in spec.sets if a.startswith(("trajectory.", "cycle.")))


def _short(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value) if not isinstance(value, list) else _canonical(value)[:16]


def format_summary(summary: SweepSummary, out: Path) -> str:
    return (
        f"hil sweep: {summary.rows_run} rows run ({summary.rows_failed} failed), {summary.rows_skipped} "
        f"already in {out}; {summary.wall_s:.1f} s with {summary.workers} workers on "
        f"{len(summary.nodes)} node(s): {summary.rows_per_s * 60:.2f} rows/min; median row "
        f"{summary.median_row_wall_s:.1f} s; Ray task overhead {summary.ray_task_overhead_ms:.1f} ms"
    )
