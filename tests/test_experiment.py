"""The paper's experiment end to end: a law, a real emulator process over ZeroMQ, the shipped
identified model, a short version of the default trajectory."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.config import load_scenario
from hil.cyclelog import read_cycle_log
from hil.runner import run_experiment

REPO = Path(__file__).resolve().parent.parent
TIMING_FIELDS = {"lateness_ns", "read_ns", "compute_ns", "write_ns", "cycle_ns", "overrun", "skipped"}
SHORT = dict(laps=1, period_s=3.0, ramp_s=0.5, settle_s=0.2)

# Bounds on the heavy (3.2 kg, hidden) case, about 3× what the shipped model gives (README figures).
# IDC+NDO's bound is loose on purpose: with Table 1's gains it rings at ~5 Hz under this payload.
BOUNDS_DEG = {  # controller: (mean RMSE over joints, max |e| on any joint)
    "idc": (0.07, 0.3),
    "idc_ndo": (0.25, 2.0),
    "ppc_stdo": (0.012, 0.1),
}


def short_scenario():
    scenario = load_scenario()
    scenario.raw["trajectory"].update(SHORT)
    return scenario


@pytest.mark.parametrize("controller", sorted(BOUNDS_DEG))
def test_closed_loop_tracking_stays_within_bound(controller, tmp_path):
    result = run_experiment(short_scenario(), controller, 3.2, log_path=tmp_path / "run.cyclelog")
    assert result.model.startswith("identified")
    mean_bound, max_bound = BOUNDS_DEG[controller]
    assert result.mean_rmse_deg < mean_bound, result.rmse_deg
    assert max(result.max_abs_deg) < max_bound, result.max_abs_deg
    assert result.dropped_records == 0


def test_two_lockstep_runs_with_the_same_seed_give_identical_logs(tmp_path):
    paths = [tmp_path / "a.cyclelog", tmp_path / "b.cyclelog"]
    for path in paths:
        run_experiment(short_scenario(), "ppc_stdo", 0.25, log_path=path)
    a, b = (read_cycle_log(path) for path in paths)
    assert len(a.records) == len(b.records) > 4000
    for name in a.records.dtype.names:
        if name not in TIMING_FIELDS:
            assert np.array_equal(a[name], b[name]), f"field {name} differs between the two runs"
    assert not np.array_equal(a["q"], a["q_d"])  # the runs did something


def write_short_config(tmp_path) -> Path:
    text = (REPO / "configs" / "default.toml").read_text()
    for key, value in (
        ("urdf", "arm6/arm6.urdf"),
        ("emulator", "arm6/drives.toml"),
        ("model_file", "arm6/identified.json"),
    ):
        text = text.replace(f'{key} = "{value}"', f'{key} = "{REPO / "configs" / value}"')
    text = text.replace("laps = 2", "laps = 1").replace("period_s = 8.0", "period_s = 3.0")
    text = text.replace("ramp_s = 1.0", "ramp_s = 0.5").replace("settle_s = 0.5", "settle_s = 0.2")
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def test_hil_compare_json_has_every_case_and_joint(tmp_path):
    config = write_short_config(tmp_path)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "compare",
            str(config),
            "--json",
            "--log-dir",
            str(tmp_path / "logs"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    cases = json.loads(out.stdout)["cases"]
    assert {(c["payload_kg"], c["controller"]) for c in cases} == {
        (kg, name) for kg in (0.25, 3.2) for name in ("idc", "idc_ndo", "ppc_stdo")
    }
    for case in cases:
        for key in ("rmse_deg", "mean_abs_deg", "max_abs_deg"):
            assert len(case[key]) == 6 and all(v > 0 for v in case[key])
    heavy = {c["controller"]: np.mean(c["rmse_deg"]) for c in cases if c["payload_kg"] == 3.2}
    assert heavy["ppc_stdo"] < heavy["idc"]


def test_hil_run_prints_errors_and_the_log(tmp_path):
    config = write_short_config(tmp_path)
    log = tmp_path / "one.cyclelog"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "run",
            str(config),
            "--controller",
            "idc",
            "--payload",
            "0.25",
            "--log",
            str(log),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "RMSE deg" in out.stdout and "max|e| deg" in out.stdout and str(log) in out.stdout
    assert len(read_cycle_log(log).records) > 4000


def test_bad_gain_is_refused_naming_key_and_value(tmp_path):
    config = write_short_config(tmp_path)
    config.write_text(config.read_text().replace("tp_s = 0.02", "tp_s = -0.02"))
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert out.returncode == 2
    assert "controllers.ppc_stdo.tp_s" in out.stderr and "-0.02" in out.stderr


def test_missing_identified_model_is_an_error_only_when_asked_for(tmp_path):
    from hil.runner import load_model

    scenario = load_scenario()
    scenario.raw["experiment"]["model_file"] = str(tmp_path / "none.json")
    with pytest.raises(ValueError, match="run hil identify first"):
        load_model(scenario, "identified")
    assert load_model(scenario, "auto")[1] == "urdf (nominal)"
    assert load_model(load_scenario(), None)[1].startswith("identified")


def test_observer_pairing_follows_the_loop_delay():
    """A pipelined real-time cycle reads the previous frame: one more cycle between torque and effect."""
    from controller.model import RigidBodyModel
    from hil.runner import scenario_law

    scenario = load_scenario()
    model = RigidBodyModel.from_urdf(scenario.urdf_path)
    assert scenario_law(scenario, "ppc_stdo", model, "lockstep").input_delay_steps == 2
    assert scenario_law(scenario, "ppc_stdo", model, "realtime").input_delay_steps == 3
    # `hil run --transport ethercat` on a ZeroMQ scenario: the ESCs answer before the plant steps
    assert scenario_law(scenario, "ppc_stdo", model, "lockstep", "ethercat").input_delay_steps == 3
    scenario.cycle = dataclasses.replace(scenario.cycle, pipelined=False)  # [cycle].pipelined = false
    assert scenario_law(scenario, "ppc_stdo", model, "realtime").input_delay_steps == 2
