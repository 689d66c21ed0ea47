"""The plant against pinocchio: inverse dynamics with armature and payload, one-step acceleration,
for arm6 and for the 7-joint Panda and iiwa from pybullet_data (nothing assumes 6 joints)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pybullet as p
import pytest

from drive_emulator.config import load_emulator_config
from drive_emulator.plant import Payload, Plant, PlantConfig
from hilbase.urdf import build_pinocchio_model
from transport import cia402, pdo

PAYLOAD = Payload(mass_kg=1.7, com_m=(0.02, -0.01, 0.06), radius_m=0.04)


def reference_model(config, payload: Payload):
    """An independent pinocchio model: hilbase.urdf's model + the payload sphere on the flange + armature."""
    model = build_pinocchio_model(config.urdf_path, config.joint_names)
    model.armature[:] = config.array("armature_kgm2")
    if payload.mass_kg == 0.0:
        return model, model.createData()
    frame = model.frames[model.getFrameId(config.flange_link)]
    moment = 0.4 * payload.mass_kg * payload.radius_m**2
    placement = frame.placement * pin.SE3(np.eye(3), np.array(payload.com_m))
    model.appendBodyToJoint(
        frame.parentJoint, pin.Inertia(payload.mass_kg, np.zeros(3), moment * np.eye(3)), placement
    )
    return model, model.createData()


def make_plant(config, payload: Payload, request) -> Plant:
    plant = Plant(
        PlantConfig(
            urdf_path=str(config.urdf_path),
            joint_names=config.joint_names,
            flange_link=config.flange_link,
            period_s=config.period_s,
            gravity_mps2=config.gravity_mps2,
            armature_kgm2=config.array("armature_kgm2"),
            payload=payload,
        )
    )
    request.addfinalizer(plant.close)
    return plant


def random_states(model, count, seed):
    rng = np.random.default_rng(seed)
    lower = np.maximum(model.lowerPositionLimit, -3.0)
    upper = np.minimum(model.upperPositionLimit, 3.0)
    for _ in range(count):
        yield (rng.uniform(lower, upper), rng.uniform(-2.0, 2.0, model.nv), rng.uniform(-8.0, 8.0, model.nv))


@pytest.fixture(params=["arm6", "panda", "iiwa"])
def robot_config(request, arm6_drives_path, robot_config_path):
    if request.param == "arm6":
        return load_emulator_config(arm6_drives_path)
    return load_emulator_config(robot_config_path(request.param))


def test_inverse_dynamics_matches_pinocchio(robot_config, request):
    """plant.inverse_dynamics (PyBullet + armature) equals pinocchio RNEA on hilbase.urdf's model plus
    the same payload and armature, to 1e-9 relative, on 20 random states."""
    plant = make_plant(robot_config, PAYLOAD, request)
    model, data = reference_model(robot_config, PAYLOAD)
    assert plant.n == model.nv == len(robot_config.drives)
    assert np.any(model.armature > 0)
    for q, v, a in random_states(model, 20, seed=11):
        expected = pin.rnea(model, data, q, v, a)
        got = plant.inverse_dynamics(q, v, a)
        scale = max(1.0, np.abs(expected).max())
        assert np.abs(got - expected).max() <= 1e-9 * scale, (q, v, a, got - expected)


def test_payload_and_armature_are_in_the_plant(arm6_drives_path, request):
    """The comparison can fail: without the payload (or without armature) the torques differ by far
    more than the tolerance."""
    config = load_emulator_config(arm6_drives_path)
    plant = make_plant(config, PAYLOAD, request)
    bare = build_pinocchio_model(config.urdf_path, config.joint_names)
    bare_data = bare.createData()
    q, v, a = next(random_states(bare, 1, seed=5))
    difference = plant.inverse_dynamics(q, v, a) - pin.rnea(bare, bare_data, q, v, a)
    assert np.abs(difference).max() > 0.1  # payload gravity ≈ 1.7 kg × g × lever


def test_rnea_torque_gives_rnea_acceleration(robot_config, request):
    """Commanding τ = RNEA(q, v, a) for one step produces q̈ = a (to 1e-6), measured as Δq̇/dt:
    the plant integrates the armature-augmented dynamics exactly."""
    plant = make_plant(robot_config, PAYLOAD, request)
    model, data = reference_model(robot_config, PAYLOAD)
    dt = robot_config.period_s
    for q, v, a in random_states(model, 5, seed=12):
        q = np.clip(q, model.lowerPositionLimit + 0.1, model.upperPositionLimit - 0.1)  # off the stops
        plant.reset(q, v)
        plant.step(pin.rnea(model, data, q, v, a))
        measured = (plant.qd - v) / dt
        assert np.abs(measured - a).max() <= 1e-6 * max(1.0, np.abs(a).max()), measured - a
        np.testing.assert_allclose(plant.q, q + plant.qd * dt, atol=1e-12)  # semi-implicit Euler


def test_zero_torque_falls_with_gravity(arm6_drives_path, request):
    """Without torque the arm accelerates as pinocchio's forward dynamics says (ABA with armature)."""
    config = load_emulator_config(arm6_drives_path)
    plant = make_plant(config, Payload(), request)
    model, data = reference_model(config, Payload())
    q = np.array([0.0, -0.6, -1.0, 0.0, 1.6, 0.0])
    plant.reset(q)
    plant.step(np.zeros(6))
    expected = pin.aba(model, data, q, np.zeros(6), np.zeros(6))
    np.testing.assert_allclose(plant.qd / config.period_s, expected, rtol=1e-6, atol=1e-6)
    assert np.abs(expected).max() > 1.0


def test_brake_holds_the_arm(arm6_drives_path, request):
    """Braked joints hold against gravity and payload: over 500 steps no joint moves more than
    3e-6 rad (a few encoder counts at 2.1e6 counts/rad), while unbraked the arm falls."""
    config = load_emulator_config(arm6_drives_path)
    plant = make_plant(config, PAYLOAD, request)
    plant.reset(np.array([0.0, -0.6, -1.0, 0.0, 1.6, 0.0]))
    plant.set_brakes(np.ones(6, bool), np.full(6, 100.0))
    q0 = plant.q.copy()
    for _ in range(500):
        plant.step(np.full(6, 5.0))  # commanded torque is ignored on braked joints
    assert np.abs(plant.q - q0).max() < 3e-6
    plant.set_brakes(np.zeros(6, bool), np.zeros(6))
    for _ in range(100):
        plant.step(np.zeros(6))
    assert np.abs(plant.q - q0).max() > 1e-2


@pytest.mark.parametrize("robot", ["panda", "iiwa"])
def test_seven_joint_arms_run_through_the_emulator(robot, robot_config_path, make_emulator):
    """Panda (fingers locked) and iiwa load from an emulator TOML with 7 [[drive]] tables and run
    200 cycles enabled under pinocchio gravity compensation plus a PD hold: 7 TxPDO records, OE,
    no fault, the arm holds its pose (within 5 mrad); the Panda's fingers stay at 0."""
    config = load_emulator_config(robot_config_path(robot, payload_kg=0.5))
    q0 = np.array([0.0, 0.3, 0.0, -1.5, 0.0, 1.2, 0.0])
    emulator = make_emulator(config, q0)
    assert emulator.n_drives == 7
    model, data = reference_model(config, config.payload)
    rx = pdo.rx_image(7)
    rx["mode"] = cia402.MODE_CST
    for word in (0x06, 0x07, 0x0F):
        rx["controlword"] = word
        tx = emulator.exchange(rx)
    assert tx.shape == (7,) and np.all(tx["statusword"] & 0x6F == 0x27)
    for _ in range(200):
        q = emulator.scaling.counts_to_position(tx["position"])
        qd = emulator.scaling.counts_to_velocity(tx["velocity"])
        tau = pin.computeGeneralizedGravity(model, data, q) + 200.0 * (q0 - q) - 5.0 * qd
        rx["target_torque"] = emulator.scaling.torque_to_permille(tau)
        tx = emulator.exchange(rx)
    assert np.all(tx["statusword"] & 0x6F == 0x27), [hex(s) for s in tx["statusword"]]
    assert np.all(tx["error_code"] == 0)
    assert np.abs(emulator.plant.q - q0).max() < 5e-3
    for index in emulator.plant.locked_indices:
        assert (
            abs(p.getJointState(emulator.plant.body, index, physicsClientId=emulator.plant.client)[0]) < 1e-3
        )


@pytest.mark.parametrize("drives", ["drives.toml", "drives_flexible.toml", "panda"])
def test_the_compiled_torque_step_is_pybullets_own_bit_for_bit(
    drives, arm6_drives_path, robot_config_path, monkeypatch
):
    """drive_emulator/pybullet_step.py against the Python functions it replaces, on the rigid arm6
    (armature, 3.2 kg, noise), the flexible arm6 (sub-steps) and the Panda (its fingers' position
    motors held beside the torques): 300 cycles of enable, random torques, and drive 0's quick stop,
    shutdown (its brake engaged) and re-enable. Every tx image and the plant's state bit for bit. It can fail: a torque on the wrong DOF index, or q and q̇ swapped, changes them."""
    from test_emulator import rx_sequence

    from drive_emulator import plant as plant_module
    from drive_emulator.emulator import DriveEmulator

    if drives == "panda":
        config = load_emulator_config(robot_config_path("panda", payload_kg=0.5))
    else:
        config = load_emulator_config(arm6_drives_path.parent / drives, payload_mass_kg=3.2)
    n = len(config.drives)
    home = np.array([0.0, -0.6, -1.0, 0.0, 1.6, 0.0]) if n == 6 else None

    def run(compiled: bool):
        if not compiled:
            monkeypatch.setattr(plant_module.TorqueStep, "attach", classmethod(lambda cls, *args: None))
        emulator = DriveEmulator(config, initial_q=home)
        try:
            assert (emulator.plant.compiled_step is not None) == compiled
            tx, state = [], []
            for rx in rx_sequence(n, 300, seed=7):
                tx.append(emulator.exchange(rx).tobytes())
                state.append(np.concatenate([emulator.plant.q, emulator.plant.qd]))
            return tx, np.array(state)
        finally:
            emulator.close()
            monkeypatch.undo()

    compiled_tx, compiled_state = run(True)
    python_tx, python_state = run(False)
    assert compiled_tx == python_tx
    assert np.array_equal(compiled_state, python_state)
    assert np.abs(compiled_state[-1] - compiled_state[0]).max() > 1e-3  # the arm moved


def test_the_torque_step_finds_pybullets_client_or_says_it_cannot(tmp_path, arm6_drives_path, request):
    """The handle comes from pybullet's own getPhysicsClient: a client id pybullet does not know
    gets None (the plant then uses the Python functions); a file that is not ELF, or an ELF file
    without the symbol, has no address to give."""
    from drive_emulator import pybullet_step

    assert pybullet_step.UNAVAILABLE == ""
    plant = make_plant(load_emulator_config(arm6_drives_path), Payload(), request)
    assert plant.compiled_step is not None
    assert pybullet_step.TorqueStep.attach(plant.client + 17, plant.body, plant.joint_indices) is None
    not_elf = tmp_path / "not.so"
    not_elf.write_bytes(b"MZ" + bytes(200))
    assert pybullet_step._elf_symbol_values(not_elf, {"getPhysicsClient"}) == {}
    python = Path(sys.executable).resolve()
    assert pybullet_step._elf_symbol_values(python, {"getPhysicsClient"}) == {}
