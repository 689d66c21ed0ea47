"""hil identify end to end on the emulated drives, with a short excitation (the shipped settings take
about a minute; these about twenty seconds)."""

import json
import subprocess
import sys

import pytest

from controller.model_file import load_model_file
from hil.config import DEFAULT_CONFIG, load_scenario

SHORT = """
base = "{base}"

[identification]
harmonics = 3
base_frequency_hz = 0.25
periods = 1
max_evaluations = 600
"""


def test_identify_writes_a_model_that_validates_and_the_controllers_load(tmp_path):
    config = tmp_path / "short.toml"
    config.write_text(SHORT.format(base=DEFAULT_CONFIG))
    out_file = tmp_path / "model.json"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "identify",
            str(config),
            "--out",
            str(out_file),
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
    report = json.loads(out.stdout)
    assert report["base_parameters"] == 65
    assert report["condition_number"] > 1
    assert len(report["validation_nrmse"]) == 6
    # A 4 s, 3-harmonic excitation is far from the shipped one; still a usable model.
    assert max(report["validation_nrmse"]) < 0.15, report["validation_nrmse"]
    assert len(report["friction_rel_error"]) == 24
    model = load_model_file(out_file, load_scenario(config).urdf_path)
    assert model.n == 6 and model.pin_model.armature.min() > 0.0


@pytest.mark.parametrize(
    "line, bound",
    [
        ("max_evaluations = 0", "an integer in [1, 1000000000]"),
        ("time_budget_s = -5", "a number in [0.001, 86400]"),
    ],
)
def test_identify_refuses_a_bad_budget_naming_the_key_the_value_and_the_bound(tmp_path, line, bound):
    config = tmp_path / "bad.toml"
    config.write_text(f'base = "{DEFAULT_CONFIG}"\n[identification]\n{line}\n')
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "identify", str(config), "--out", str(tmp_path / "m.json")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    key, value = (part.strip() for part in line.split("="))
    assert out.returncode == 2, out.stderr[-2000:]
    assert f"identification.{key} = {value}" in out.stderr and bound in out.stderr, out.stderr
    assert not (tmp_path / "m.json").exists()
