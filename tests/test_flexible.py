"""Flexible joints (drive_emulator/joint.py): the two-mass joint against its closed form, the gear's
hysteresis loop, the current loop, the motor-side encoder, the config's checks, and the rigid switch
against the plant as it was before flexible joints existed (tests/data/rigid_reference.npz)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from drive_emulator.config import load_emulator_config
from drive_emulator.joint import FlexibleJointParameters, FlexibleJoints
from drive_emulator.plant import Plant, PlantConfig
from hilbase.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "tests" / "data"
FLEXIBLE_DRIVES = REPO / "configs" / "arm6" / "drives_flexible.toml"
sys.path.insert(0, str(DATA))

from make_rigid_reference import emulator_run, lockstep_log, record_digests  # noqa: E402

ONE_LINK_URDF = """<robot name="one_link">
  <link name="world"/>
  <joint name="fix" type="fixed"><parent link="world"/><child link="base"/></joint>
  <link name="base"/>
  <joint name="j" type="revolute">
    <parent link="base"/><child link="arm"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="100" velocity="10"/>
  </joint>
  <link name="arm">
    <inertial><origin xyz="0 0 0"/><mass value="1.0"/>
      <inertia ixx="{izz}" iyy="{izz}" izz="{izz}" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
</robot>"""


def parameters(n=1, **values) -> FlexibleJointParameters:
    defaults = dict(
        motor_inertia_kgm2=0.02,
        k1_nm_rad=500.0,
        k2_nm_rad=500.0,
        k3_nm_rad=500.0,
        t1_nm=0.0,
        t2_nm=0.0,
        hysteresis_rad=0.0,
        damping_ratio=0.0,
        current_bandwidth_hz=0.0,
        torque_constant_error=0.0,
        bus_voltage_v=0.0,
        motor_torque_constant_nm_a=0.0,
        winding_resistance_ohm=0.0,
        gear_ratio=100.0,
    )
    defaults.update(values)
    substeps = int(defaults.pop("substeps", 0))
    return FlexibleJointParameters(
        **{k: np.full(n, float(v)) for k, v in defaults.items()}, substeps=substeps
    )


def damped_mode(x: np.ndarray, period_s: float) -> tuple[float, float]:
    """Natural frequency (rad/s) and damping ratio of a sampled free oscillation: x obeys
    x[k+1] = a1·x[k] + a2·x[k-1] exactly for one damped mode; a1 = 2r·cos(ωd·T), a2 = −r²."""
    a1, a2 = np.linalg.lstsq(np.column_stack([x[1:-1], x[:-2]]), x[2:], rcond=None)[0]
    r = np.sqrt(-a2)
    sigma = np.log(r) / period_s
    omega_d = np.arccos(a1 / (2.0 * r)) / period_s
    omega_n = np.hypot(sigma, omega_d)
    return omega_n, -sigma / omega_n


@pytest.mark.parametrize("stiffness_nm_rad, damping_ratio", [(500.0, 0.05), (2000.0, 0.02)])
def test_two_mass_free_response_matches_closed_form(tmp_path, stiffness_nm_rad, damping_ratio):
    """Motor Jm and link Jl (PyBullet) joined by k and c, released from a deflection with both at rest:
    the deflection rings at ω = √(k/J) with ζ = c/(2√(k·J)), J = Jm·Jl/(Jm + Jl). Within 1 %."""
    jm, jl = 0.02, 0.05
    urdf = tmp_path / "one_link.urdf"
    urdf.write_text(ONE_LINK_URDF.format(izz=jl))
    p = parameters(k1_nm_rad=stiffness_nm_rad, k2_nm_rad=stiffness_nm_rad, k3_nm_rad=stiffness_nm_rad,
                   motor_inertia_kgm2=jm, damping_ratio=damping_ratio, substeps=4)  # fmt: skip
    plant = Plant(PlantConfig(str(urdf), ["j"], "arm", gravity_mps2=0.0, flexible=p))
    try:
        plant.joints.theta[0] += 0.01
        deflection = []
        for _ in range(400):
            plant.step(np.zeros(1), np.zeros(1))
            deflection.append(plant.motor_q[0] - plant.q[0])
    finally:
        plant.close()
    j = jm * jl / (jm + jl)
    c = 2.0 * damping_ratio * np.sqrt(stiffness_nm_rad * jm)
    omega_n, zeta = damped_mode(np.array(deflection), 0.001)
    assert omega_n == pytest.approx(np.sqrt(stiffness_nm_rad / j), rel=0.01)
    assert zeta == pytest.approx(c / (2.0 * np.sqrt(stiffness_nm_rad * j)), rel=0.01)
    assert np.abs(deflection).max() > 1e-3  # it really oscillated, no brake held it


def test_substeps_follow_the_stiffest_mode():
    """Auto sub-steps keep |λ|·h ≤ 1 for the fastest eigenvalue of the linearised two-mass system."""
    from drive_emulator.joint import substeps_for

    p = parameters(k1_nm_rad=2e4, k2_nm_rad=2e4, k3_nm_rad=2e4, motor_inertia_kgm2=0.04)
    n, fastest = substeps_for(p, np.array([[1e-3]]), 0.001)
    assert fastest == pytest.approx(np.sqrt(2e4 * (1 / 0.04 + 1 / 1e-3)), rel=1e-9)
    assert fastest * 0.001 / n <= 1.0 < fastest * 0.001 / (n - 1)


def test_gear_curve_is_piecewise_linear_and_its_inverse():
    p = parameters(k1_nm_rad=1.6e4, k2_nm_rad=2.5e4, k3_nm_rad=2.9e4, t1_nm=7.0, t2_nm=25.0)
    spring = FlexibleJoints(p).spring
    phi1 = 7.0 / 1.6e4
    phi2 = phi1 + 18.0 / 2.5e4
    for phi, torque in ((0.5 * phi1, 3.5), (phi1, 7.0), (phi2, 25.0), (phi2 + 1e-3, 25.0 + 29.0)):
        assert spring.torque(np.array([phi]))[0] == pytest.approx(torque, rel=1e-12)
        assert spring.torque(np.array([-phi]))[0] == pytest.approx(-torque, rel=1e-12)
    torques = np.linspace(-60.0, 60.0, 101)
    np.testing.assert_allclose(spring.torque(spring.deflection(torques)), torques, atol=1e-9)


def test_hysteresis_loop_is_as_wide_as_the_catalogue_says():
    """Quasi-static torsion back and forth (motor held, link fixed): at zero torque the two branches
    of the torque-torsion curve are the hysteresis loss H apart, and each reversal dissipates."""
    width = 2.9e-4
    p = parameters(
        k1_nm_rad=1.6e4, k2_nm_rad=2.5e4, k3_nm_rad=2.9e4, t1_nm=7.0, t2_nm=25.0, hysteresis_rad=width
    )
    joints = FlexibleJoints(p)
    joints.set_substep(1e-3)
    sweep = np.concatenate(
        [np.linspace(0, 3e-3, 3000), np.linspace(3e-3, -3e-3, 6000), np.linspace(-3e-3, 3e-3, 6000)]
    )
    torque = []
    for phi in sweep:
        joints.theta[:] = phi
        joints.omega[:] = 0.0
        torque.append(joints.substep(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), None)[0])
    torque = np.array(torque)
    down, up = slice(3000, 9000), slice(9000, 15000)
    phi_down = np.interp(0.0, torque[down][::-1], sweep[down][::-1])  # zero torque on the way down
    phi_up = np.interp(0.0, torque[up], sweep[up])
    assert phi_down - phi_up == pytest.approx(width, rel=0.02)
    # Work done on the gear over the closed loop (down, then up): dissipated, 2·τ_h,max per unit of
    # travel, as the loop's area. The elastic part gives back all it took.
    loop = slice(3000, 15000)
    work = np.sum(0.5 * (torque[loop][1:] + torque[loop][:-1]) * np.diff(sweep[loop]))
    assert work == pytest.approx(2 * (0.5 * 1.6e4 * width) * 6e-3, rel=0.1)


def test_current_loop_lag_torque_constant_error_and_voltage_limit():
    p = parameters(current_bandwidth_hz=1000.0, torque_constant_error=0.04, motor_inertia_kgm2=1e9)
    joints = FlexibleJoints(p)
    h = 1e-4
    joints.set_substep(h)
    for k in range(1, 6):  # a 10 N·m step: first-order lag of 1 kHz, exactly discretised
        joints.substep(np.zeros(1), np.zeros(1), np.full(1, 10.0), np.zeros(1), None)
        assert joints.current_torque_nm[0] == pytest.approx(
            10.0 * (1 - np.exp(-2 * np.pi * 1000.0 * h * k)), rel=1e-12
        )
    # The motor is accelerated by the produced torque, 4 % above what the drive reports.
    omega_before = joints.omega[0]
    joints.substep(np.zeros(1), np.zeros(1), np.full(1, 10.0), np.zeros(1), None)
    produced = (joints.omega[0] - omega_before) / h * 1e9
    assert produced == pytest.approx(1.04 * joints.current_torque_nm[0], rel=1e-6)

    # Bus voltage: |R·i + Kt·ω_motor| ≤ U: at a motor speed of 400 rad/s, 48 V leaves 8 V → 16 A.
    p = parameters(
        bus_voltage_v=48.0, motor_torque_constant_nm_a=0.1, winding_resistance_ohm=0.5, gear_ratio=100.0
    )
    joints = FlexibleJoints(p)
    joints.set_substep(h)
    joints.omega[:] = 4.0  # joint side: 400 rad/s at the motor
    joints.substep(np.full(1, 4.0 * h), np.full(1, 4.0), np.full(1, 500.0), np.zeros(1), None)
    assert joints.current_torque_nm[0] == pytest.approx(100.0 * 0.1 * (48.0 - 0.1 * 400.0) / 0.5, rel=1e-9)


def test_flexible_drive_reports_the_motor_and_the_link_encoder_separately(make_emulator, home_q):
    """At rest under gravity the gear is wound up: 0x6064 (motor / N) and 0x60E4:01 (link) differ by
    the static deflection, and the link sits where the rigid plant would hold it."""
    config = load_emulator_config(FLEXIBLE_DRIVES)
    config.noise.position_counts_std = 0.0
    emulator = make_emulator(config, home_q)
    plant = emulator.plant
    assert plant.substeps > 1 and config.joint_model == "flexible"
    for _ in range(200):  # brakes on: the motors are held, the links hang on the gears
        tx = emulator.exchange(emulator.rx)
    deflection = plant.motor_q - plant.q
    assert np.abs(deflection[1]) > 1e-4  # joint 2 carries the arm: ~0.7 mrad of wind-up
    np.testing.assert_array_equal(
        tx["position"], np.rint(plant.motor_q * emulator.counts_per_rad).astype(np.int32)
    )
    link_counts = emulator.object_dictionary(1).read(0x60E4, 1)
    assert link_counts == round(plant.q[1] * 524288 / (2 * np.pi))
    np.testing.assert_allclose(plant.q, home_q, atol=1e-5)  # started in static equilibrium


def test_flexible_config_errors_name_key_value_and_bound(tmp_path):
    variant = tmp_path / "bad.toml"
    variant.write_text(f'base = "{FLEXIBLE_DRIVES}"\n[[drive]]\njoint = "joint1"\ngear_k1_nm_rad = 0.0\n')
    with pytest.raises(ConfigError, match=r"drive\[0\]\.gear_k1_nm_rad = 0\.0 must be > 0"):
        load_emulator_config(variant)
    variant.write_text(f'base = "{FLEXIBLE_DRIVES}"\n[[drive]]\njoint = "joint1"\ngear_t2_nm = 1.0\n')
    with pytest.raises(ConfigError, match=r"gear_t2_nm = 1\.0 is below gear_t1_nm = 7\.0"):
        load_emulator_config(variant)
    variant.write_text(
        f'base = "{FLEXIBLE_DRIVES}"\n[[drive]]\njoint = "joint1"\nwinding_resistance_ohm = 0\n'
    )
    with pytest.raises(ConfigError, match=r"winding_resistance_ohm = 0 must be > 0 when bus_voltage_v > 0"):
        load_emulator_config(variant)
    variant.write_text(f'base = "{FLEXIBLE_DRIVES}"\njoint_model = "springy"\n')
    with pytest.raises(ConfigError, match=r"joint_model = 'springy'"):
        load_emulator_config(variant)
    variant.write_text(f'base = "{FLEXIBLE_DRIVES}"\n[[drive]]\njoint = "joint2"\n')
    with pytest.raises(ConfigError, match=r"drive\[0\]\.joint = 'joint2', its base has 'joint1'"):
        load_emulator_config(variant)
    variant.write_text(f'base = "{FLEXIBLE_DRIVES}"\nstiffness_scale = 0.0\n')
    with pytest.raises(ConfigError, match=r"stiffness_scale = 0\.0 is outside \[0\.0001, 10000\.0\]"):
        load_emulator_config(variant)
    variant.write_text(f'base = "{FLEXIBLE_DRIVES}"\nstiffness_scale = 0.25\n')
    scaled = load_emulator_config(variant).flexible_parameters()
    assert scaled.k1_nm_rad[0] == 0.25 * 1.6e4 and scaled.t1_nm[0] == 7.0


def test_rigid_switch_reproduces_the_plant_before_flexible_joints():
    """drives.toml (joint_model rigid by default): 300 cycles of enable, random torques, a quick stop,
    noise on, 3.2 kg payload — every tx image and the plant's state bit for bit as the reference's
    (tests/data/make_rigid_reference.py: made before flexible joints, and again when the friction's
    tanh, exp and sin became libm's)."""
    reference = np.load(DATA / "rigid_reference.npz")
    tx, q, qd = emulator_run(REPO / "configs" / "arm6" / "drives.toml")
    for k in range(len(tx)):
        assert tx[k].tobytes() == reference["tx"][k].tobytes(), f"tx differs first at cycle {k}"
    assert np.array_equal(q, reference["q"]) and np.array_equal(qd, reference["qd"])


def test_rigid_switch_gives_the_same_cycle_log_record_by_record():
    """A short lockstep PPC+STDO run at 3.2 kg over ZeroMQ: every cycle-log record (timing fields
    aside) equal to the reference's (tests/data/make_rigid_reference.py: logged since the
    controller's arithmetic was compiled, on the plant the test above checks)."""
    reference = np.load(DATA / "rigid_reference.npz")
    records = lockstep_log()
    np.testing.assert_array_equal(np.array(records["q"][:200]), reference["log_q_head"])
    digests = record_digests(records)
    assert len(digests) == len(reference["log_digests"])
    differing = np.flatnonzero(digests != reference["log_digests"])
    assert differing.size == 0, f"{differing.size} records differ, the first at cycle {differing[:1]}"
