"""The controller runs unchanged on the EtherCAT master: the same law over unmodified pysoem to
emulated ESCs on a veth pair gives the same tracking as over ZeroMQ. Needs root (CI runs it)."""

import dataclasses
import os
import signal
from pathlib import Path

import pytest
from conftest import start_ethercat_emulator

from hil.config import load_scenario
from hil.runner import run_experiment

pytestmark = [
    pytest.mark.root,
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root for veth pairs and raw sockets"),
]

PAYLOAD_KG = 3.2  # heavy case: errors are dominated by the dynamics, not by the noise draw


def short_scenario(path=None):
    scenario = load_scenario(path) if path else load_scenario()
    scenario.raw["trajectory"].update(laps=1, period_s=3.0, ramp_s=0.5, settle_s=0.2)
    # Lockstep: a reply is late only because the 2-core machine is busy, never lost on a veth pair.
    scenario.raw.setdefault("transport", {})["receive_timeout_us"] = 100_000
    return scenario


CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def over_ethercat_scenario(path=None):
    """The scenario as `hil run` over EtherCAT runs it: [transport].kind = "ethercat", so the
    observer pairs each measurement with the torque of 3 cycles before (the ESC answers with the
    inputs of the period before the frame's outputs act; hil.config.observer_delay_cycles)."""
    scenario = short_scenario(path)
    scenario.cycle = dataclasses.replace(scenario.cycle, transport="ethercat")
    assert scenario.cycle.observer_delay_cycles() == 3
    return scenario


def same_delay_zmq_scenario(tmp_path):
    """The ZeroMQ path with the same loop delay as EtherCAT lockstep: a drive whose command acts one
    cycle later (transport_delay_cycles 2) replying at once, instead of the inputs coming one cycle
    later. The loop, and so the measured tracking, is the same up to the noise draw."""
    scenario = short_scenario()
    text = scenario.emulator_path.read_text()
    urdf = scenario.emulator_path.parent / "arm6.urdf"
    assert 'urdf = "arm6.urdf"' in text and "transport_delay_cycles = 1 " in text
    text = text.replace('urdf = "arm6.urdf"', f'urdf = "{urdf}"')
    text = text.replace("transport_delay_cycles = 1 ", "transport_delay_cycles = 2 ")
    (tmp_path / "drives_delay2.toml").write_text(text)
    scenario.emulator_path = tmp_path / "drives_delay2.toml"
    scenario.cycle = dataclasses.replace(scenario.cycle, command_delay_cycles=3)
    return scenario


@pytest.mark.parametrize(
    "emulator_args, scenario_path",
    [
        ([], None),
        (
            ["--bus-layout", str(CONFIGS / "arm6" / "emulated_bus_mixed.toml")],
            CONFIGS / "ethercat_mixed.toml",
        ),
    ],
    ids=["cst-drives", "mixed-dc-chain"],
)
def test_ppc_stdo_over_ethercat_matches_the_zeromq_path(veth_pair, tmp_path, emulator_args, scenario_path):
    """cst-drives: today's drive profile, fixed mapping, free run. mixed-dc-chain: a coupler, six
    drives of the DC profile (CSP-style default mapping, DC required) and an I/O terminal: the bus
    description remaps the drives to CST in PRE-OP and programs SYNC0, or they would refuse OP."""
    master_if, drives_if = veth_pair
    emulator = start_ethercat_emulator(
        drives_if, "--payload", str(PAYLOAD_KG), "--clock", "lockstep", *emulator_args
    )
    try:
        over_ethercat = run_experiment(
            over_ethercat_scenario(scenario_path),
            "ppc_stdo",
            PAYLOAD_KG,
            model_source="urdf",
            log_path=tmp_path / "ecat.cyclelog",
            transport="ethercat",
            ifname=master_if,
        )
    finally:
        emulator.send_signal(signal.SIGINT)
        assert emulator.wait(10) == 0, emulator.stderr.read()[-2000:]
    over_zmq = run_experiment(
        same_delay_zmq_scenario(tmp_path),
        "ppc_stdo",
        PAYLOAD_KG,
        model_source="urdf",
        log_path=tmp_path / "zmq.cyclelog",
    )
    assert over_ethercat.cycles == over_zmq.cycles > 4000
    print(f"\nRMSE deg over EtherCAT {over_ethercat.rmse_deg}\n  over ZeroMQ, same delay {over_zmq.rmse_deg}")
    for joint, (a, b) in enumerate(zip(over_ethercat.rmse_deg, over_zmq.rmse_deg)):
        assert abs(a - b) <= 0.10 * b, (
            f"joint {joint + 1}: RMSE {a:.5f} deg over EtherCAT, {b:.5f} over ZeroMQ"
        )
