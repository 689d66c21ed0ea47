"""hil sweep: the sweep file, the private drives file, and a real two-node Ray cluster on this
machine running a short sweep, surviving a killed worker, resuming, and reproducing a row with its
printed `hil run` command."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drive_emulator.config import load_emulator_config
from hil.config import ConfigError, apply_overrides, load_scenario
from hil.sweep import (
    PROJECT_ROOT,
    cases,
    execute,
    load_sweep,
    private_drives_toml,
    read_table,
    run_specs,
    run_sweep,
    sample_unit,
    table_schema,
    write_table,
)
from transport.shm_link import SHM_SUPPORTED

DEFAULT = PROJECT_ROOT / "configs" / "default.toml"
SHORT = {  # a 2 s lap once: about 4 s of cycles per run
    "trajectory.period_s": 2.0,
    "trajectory.laps": 1,
    "trajectory.ramp_s": 0.2,
    "trajectory.settle_s": 0.05,
    # a late lockstep answer would be held as a missed frame, and the numbers would depend on the
    # machine's load; on a loaded CI machine, wait for it instead
    "transport.timeout_s": 60.0,
    "emulator.lockstep_watchdog_timeout_s": 60.0,  # the drives' side of the same
}


def write_sweep(path: Path, body: str, fixed: dict | None = None) -> Path:
    """A sweep over a private variant of the default scenario (so its runs name this test's dir)."""
    (path.parent / "scenario.toml").write_text(f'base = "{DEFAULT}"\n')
    lines = ['scenario = "scenario.toml"', body, "[fixed]"]
    lines += [f'"{k}" = {json.dumps(v)}' for k, v in (fixed or {}).items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_grid_range_and_random_axes(tmp_path):
    sweep = load_sweep(
        write_sweep(
            tmp_path / "s.toml",
            'controllers = ["idc", "ppc_stdo"]\n'
            "[sampling]\nsamples = 4\nseed = 3\n"
            '[[axis]]\nparam = "payload_kg"\nvalues = [0.5, 2.0]\n'
            '[[axis]]\nparam = "controllers.ppc_stdo.tp_s"\nlow = 0.01\nhigh = 0.03\nsteps = 3\n'
            '[[axis]]\nparam = "emulator.fc_scale"\ndistribution = "loguniform"\nlow = 0.5\nhigh = 2.0\n'
            '[[axis]]\nparam = "payload_com_z_m"\ndistribution = "normal"\nmean = 0.05\nstd = 0.02\n'
            "low = 0.0\nhigh = 0.1\n",
            {"trajectory.laps": 1},
        )
    )
    points = cases(sweep)
    assert len(points) == 2 * 3 * 4
    assert {p["payload_kg"] for p in points} == {0.5, 2.0}
    assert sorted({p["controllers.ppc_stdo.tp_s"] for p in points}) == pytest.approx([0.01, 0.02, 0.03])
    assert all(0.5 <= p["emulator.fc_scale"] <= 2.0 and 0.0 <= p["payload_com_z_m"] <= 0.1 for p in points)
    assert all(p["trajectory.laps"] == 1 and isinstance(p["trajectory.laps"], int) for p in points)
    assert points == cases(sweep)  # seeded
    specs = run_specs(sweep)
    assert len(specs) == 2 * len(points) and len({s.input_hash for s in specs}) == len(specs)
    assert "--set" in specs[0].argv(None) and "trajectory.laps=1" in specs[0].argv(None)
    # runs that share the CPUs: shared memory without the spin (ZeroMQ where it cannot run)
    link = ["--transport", "shm", "--spin-us", "0"] if SHM_SUPPORTED else ["--transport", "zmq"]
    assert " ".join(link) in " ".join(specs[0].argv(None))
    assert len(run_specs(sweep, limit=5)) == 10


def test_latin_hypercube_puts_one_point_in_each_stratum():
    u = sample_unit(50, 3, seed=1, method="latin_hypercube")
    for column in u.T:
        assert sorted(np.floor(column * 50).astype(int)) == list(range(50))


def test_sweep_file_errors_name_the_key(tmp_path):
    bad = write_sweep(tmp_path / "bad.toml", '[[axis]]\nparam = "controllers.idc.kq"\nvalues = [1.0]\n')
    with pytest.raises(ConfigError, match="controllers.idc.kq"):
        load_sweep(bad)
    bad = write_sweep(tmp_path / "bad2.toml", '[[axis]]\nparam = "payload_kg"\ndistribution = "beta"\n')
    with pytest.raises(ConfigError, match="beta"):
        load_sweep(bad)
    scenario = load_scenario(DEFAULT)
    with pytest.raises(ConfigError, match="trajectory.period"):
        apply_overrides(scenario, ["trajectory.period=4.0"])
    apply_overrides(scenario, ["controllers.idc.kd=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]"])
    assert scenario.controller_gains("idc")["kd"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]


def test_private_drives_file_scales_the_hidden_truths(tmp_path):
    base = PROJECT_ROOT / "configs" / "arm6" / "drives.toml"
    text = private_drives_toml(
        base, {"fc_scale": 1.5, "rotor_inertia_scale": 0.5, "ripple_scale": 0.0, "noise_seed": 7}
    )
    path = tmp_path / "drives.toml"
    path.write_text(text)
    nominal, private = load_emulator_config(base), load_emulator_config(path)
    assert np.allclose(private.array("fc"), 1.5 * nominal.array("fc"))
    assert np.allclose(private.array("rotor_inertia_kgm2"), 0.5 * nominal.array("rotor_inertia_kgm2"))
    assert np.all(private.array("ripple_nm") == 0.0)
    assert np.array_equal(private.array("fv1"), nominal.array("fv1"))
    assert private.noise.seed == 7 and private.urdf_path == nominal.urdf_path


def test_a_run_past_its_timeout_is_a_row_with_the_reason(tmp_path):
    sweep = load_sweep(write_sweep(tmp_path / "t.toml", 'controllers = ["idc"]\ntimeout_s = 1.0\n', SHORT))
    (spec,) = run_specs(sweep)
    started = time.monotonic()
    row = execute(spec)
    assert row["status"] == "timeout" and "timeout_s = 1" in row["reason"]
    assert time.monotonic() - started < 30


def _processes() -> dict[int, tuple[list[bytes], int]]:
    """pid → (argv, parent pid) of every process."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        found[int(entry)] = (argv, int(stat.rsplit(")", 1)[1].split()[1]))
    return found


def _hil_runs(marker: str) -> dict[int, int]:
    """pid → parent pid of every `hil.cli run` whose arguments contain marker and that has started
    its emulator (it is mid-run: past its imports, in its session)."""
    processes = _processes()
    emulating = {ppid for argv, ppid in processes.values() if b"hil.cli" in argv and b"emulate" in argv}
    return {
        pid: ppid
        for pid, (argv, ppid) in processes.items()
        if pid in emulating
        and b"hil.cli" in argv
        and b"run" in argv
        and any(marker.encode() in a for a in argv)
    }


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.fixture(scope="module")
def cluster():
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    small = {"num_cpus": 1, "object_store_memory": 100 * 2**20}
    for attempt in range(3):  # Ray gives a raylet a fixed 30 s to register; a loaded machine may miss it
        try:
            nodes = Cluster(initialize_head=True, head_node_args={**small, "include_dashboard": False})
            nodes.add_node(**small)
            break
        except Exception as error:
            if "timed out during startup" not in str(error) or attempt == 2:
                raise
            ray.shutdown()
    nodes.wait_for_nodes()
    ray.init(address=nodes.address, log_to_driver=False)
    yield nodes
    ray.shutdown()
    nodes.shutdown()


def test_sweep_on_two_nodes_survives_a_killed_worker_resumes_and_reproduces(cluster, tmp_path):
    sweep = load_sweep(
        write_sweep(
            tmp_path / "small.toml",
            'controllers = ["idc", "ppc_stdo"]\n[[axis]]\nparam = "payload_kg"\nvalues = [0.5, 2.5]\n',
            {**SHORT, "emulator.noise_seed": 4},
        )
    )
    out = tmp_path / "results.parquet"

    first = run_sweep(sweep, out, workers=2, limit=1, progress=False)
    rows = read_table(out, table_schema(sweep)).to_pylist()
    assert (first.rows_run, first.rows_skipped, len(rows)) == (2, 0, 2)
    assert all(r["status"] == "ok" for r in rows), [r["reason"] for r in rows]
    assert len({r["node_id"] for r in rows}) == 2  # one CPU per node: the two runs on both nodes

    # The full sweep: only case 1 is missing. Kill the Ray worker of one of its runs mid-run.
    killed: dict[str, int] = {}

    def kill_one_worker() -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not killed:
            for pid, worker in _hil_runs(str(tmp_path)).items():  # mid-run: its emulator is up
                os.kill(worker, signal.SIGKILL)
                killed.update(run=pid, worker=worker)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_worker, daemon=True)
    killer.start()
    second = run_sweep(sweep, out, workers=2, progress=False)
    killer.join(5)
    assert killed, "no run was seen to kill"
    assert (second.rows_run, second.rows_skipped) == (2, 2)
    table = read_table(out, table_schema(sweep)).to_pylist()
    assert len(table) == 4 and len({r["input_hash"] for r in table}) == 4
    assert table[:2] == rows  # the first rows untouched
    for row in table[2:]:  # retried by Ray, or a failed row with its reason
        assert row["status"] == "ok" or "Worker" in row["reason"] or "crash" in row["status"], row
    # The killed worker's run (and its emulator) did not outlive it.
    deadline = time.monotonic() + 15
    while _alive(killed["run"]) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _alive(killed["run"])

    again = run_sweep(sweep, out, workers=2, progress=False)
    assert (again.rows_run, again.rows_skipped) == (0, 4)

    # A row, rerun alone with its command, gives its numbers to the last digit.
    row = next(r for r in table if r["status"] == "ok" and r["controller"] == "ppc_stdo")
    argv = shlex.split(row["command"])
    assert argv[0] == "hil" and "--emulator-config" in argv
    done = subprocess.run(
        [sys.executable, "-m", "hil.cli", *argv[1:], "--json", "--log", str(tmp_path / "rerun.cyclelog")],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    n = len(result["rmse_deg"])
    assert result["rmse_deg"] == [row[f"rmse_deg_j{j + 1}"] for j in range(n)]
    assert result["max_abs_deg"] == [row[f"max_abs_deg_j{j + 1}"] for j in range(n)]
    assert result["cycles"] == row["cycles"] and row["frames_missed"] == 0

    # The report reads the table: distributions, win rate, the commands.
    from hil.sweep_report import format_report, summarize

    report = summarize(table)
    assert set(report["controllers"]) == {"idc", "ppc_stdo"}
    text = format_report(report)
    assert "PPC+STDO vs IDC: wins" in text and "worst cases of PPC+STDO" in text


def test_table_round_trips_failed_rows(tmp_path):
    sweep = load_sweep(write_sweep(tmp_path / "s.toml", 'controllers = ["idc"]\n', SHORT))
    (spec,) = run_specs(sweep)
    from hil.sweep import make_row

    row = make_row(spec, {"status": "crash", "reason": "worker died", "wall_s": 1.0}, "hil run x", "v", "s")
    import pyarrow as pa

    schema = table_schema(sweep)
    write_table(tmp_path / "t.parquet", [pa.Table.from_pylist([row], schema=schema)], schema)
    (back,) = read_table(tmp_path / "t.parquet", table_schema(sweep)).to_pylist()
    assert back["status"] == "crash" and back["reason"] == "worker died" and back["mean_rmse_deg"] is None
