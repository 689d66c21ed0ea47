"""The compiled per-cycle arithmetic (drive_emulator/kernels.py) against the documented model written
out here in plain numpy: the motor torque, the friction and the sampled TxPDO must be the same bits."""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ARM6_DRIVES

from drive_emulator.config import NoiseConfig, load_emulator_config
from transport import cia402, pdo

ARM6_FLEXIBLE = ARM6_DRIVES.parent / "drives_flexible.toml"
REPO = Path(__file__).resolve().parents[1]
NOISE = {
    "none": NoiseConfig(seed=1),
    "all": NoiseConfig(seed=5, position_counts_std=2.0, velocity_rad_s_std=0.001, torque_permille_std=2.0),
    "position_and_torque": NoiseConfig(seed=7, position_counts_std=3.0, torque_permille_std=1.5),
}


def _libm(function, x: np.ndarray) -> np.ndarray:
    """libm's function elementwise (the kernels call it; numpy's SIMD ufuncs differ by CPU)."""
    return np.array([function(v) for v in x])


class Oracle:
    """emulator.py's model, numpy expression by expression (module docstring, steps 2-5)."""

    def __init__(self, config, emulator):
        self.e = emulator
        self.delay = np.zeros((config.transport_delay_cycles + 1, emulator.n_drives), dtype=np.int64)
        self.noise = config.noise
        self.rng = np.random.default_rng(config.noise.seed)
        self.draw()  # the emulator samples once at power-up

    def draw(self) -> list[np.ndarray]:
        n, noise = self.e.n_drives, self.noise
        stds = [
            (noise.position_counts_std, 0, float(noise.position_counts_std)),
            (noise.velocity_rad_s_std, 1, noise.velocity_rad_s_std * self.e.scaling.counts_per_rad),
            (noise.torque_permille_std, 2, float(noise.torque_permille_std)),
        ]
        stds = [(row, std) for on, row, std in stds if on]
        out = [np.zeros(n) for _ in range(3)]
        if stds:
            z = self.rng.standard_normal(len(stds) * n).reshape(len(stds), n)
            for (row, std), values in zip(stds, z):
                out[row] = values * std
        return out

    def torque(self, rx, limit, enabled) -> np.ndarray:
        """Delay line, saturation at 0x6072, enable."""
        self.delay = np.roll(self.delay, -1, axis=0)
        self.delay[-1] = rx["target_torque"].astype(np.int64) + rx["torque_offset"]
        permille = np.clip(self.delay[0], -limit, limit)
        return permille * self.e.scaling.nm_per_permille * enabled

    def friction(self, q, qd, torque, released) -> np.ndarray:
        e = self.e
        s = _libm(math.tanh, qd / e.stribeck_velocity)
        b = qd / e.stiction_velocity
        friction = (
            e.fv1 * qd
            + e.fv2 * s * qd * qd
            + e.fc * s
            + e.fo
            + (e.stiction_nm * _libm(math.exp, -b * b) + e.load_friction * np.abs(torque)) * s
            + e.ripple_nm * _libm(math.sin, e.ripple_cycles * q + e.ripple_phase)
        )
        return friction * released

    def tx(self, q, qd, torque_actual) -> dict:
        scaling = self.e.scaling
        noise = self.draw()
        position = np.rint(q * scaling.counts_per_rad + noise[0])
        velocity = np.rint(qd * scaling.counts_per_rad + noise[1])
        torque = np.rint(torque_actual / scaling.nm_per_permille + noise[2])
        return {
            "position": ((position.astype(np.int64) + 2**31) % 2**32 - 2**31).astype(np.int32),
            "velocity": np.clip(velocity, -(2**31), 2**31 - 1).astype(np.int32),
            "torque_actual": np.clip(torque, -32768, 32767).astype(np.int16),
        }


def _session(n, cycles, seed):
    """Enable, then torques up to beyond 0x6072 (saturation) and a 0x6072 lowered on drive 1."""
    rng = np.random.default_rng(seed)
    for k in range(cycles):
        rx = pdo.rx_image(n)
        rx["mode"] = cia402.MODE_CST
        rx["controlword"] = 0x00 if k < 5 else 0x06 if k < 8 else 0x07 if k < 10 else 0x0F
        rx["target_torque"] = rng.integers(-2600, 2600, n) if k % 50 < 5 else rng.integers(-150, 150, n)
        rx["torque_offset"] = rng.integers(-30, 30, n)
        yield k, rx


@pytest.mark.parametrize("noise", list(NOISE))
def test_rigid_cycle_matches_the_numpy_model(noise, make_emulator):
    config = load_emulator_config(ARM6_DRIVES)
    config.noise = dataclasses.replace(NOISE[noise])
    config.transport_delay_cycles = 2
    emulator = make_emulator(config)
    _compare(config, emulator, cycles=300)


def test_flexible_cycle_matches_the_numpy_model(make_emulator):
    """Flexible joints: the drive sees the motor side, 0x6077 reports the current loop's torque."""
    config = load_emulator_config(ARM6_FLEXIBLE)
    emulator = make_emulator(config)
    _compare(config, emulator, cycles=120)


def _compare(config, emulator, cycles):
    oracle = Oracle(config, emulator)
    plant, n = emulator.plant, emulator.n_drives
    moved = 0
    for k, rx in _session(n, cycles, seed=11):
        if k == 120:
            emulator.object_dictionary(1).write(cia402.MAX_TORQUE, 0, 400)
        q, qd = plant.motor_q.copy(), plant.motor_qd.copy()  # the state the step starts from
        emulator.exchange(rx)
        # the state machines ran first in the step (and nothing faults in this session)
        enabled = np.array([d.torque_enabled for d in emulator.drives], dtype=float)
        limit = np.array([d.max_torque_permille for d in emulator.drives])
        torque = oracle.torque(rx, limit, enabled)
        np.testing.assert_array_equal(emulator.motor_torque_nm, torque, err_msg=f"cycle {k}")
        friction = oracle.friction(q, qd, torque, released=enabled)
        np.testing.assert_array_equal(emulator.friction_torque_nm, friction, err_msg=f"cycle {k}")
        expected = oracle.tx(plant.motor_q, plant.motor_qd, plant.torque_actual_nm(torque))
        for field, values in expected.items():
            np.testing.assert_array_equal(emulator.tx[field], values, err_msg=f"cycle {k} {field}")
        moved += bool(np.any(qd != 0.0))
    assert all(d.torque_enabled for d in emulator.drives)  # no quick stop, no fault in between
    assert moved > cycles // 2  # the friction was compared with the joints moving


def test_flexible_substep_matches_the_numpy_model():
    """kernels.flexible_substep against joint.py's formulas in numpy: gear (curve + Dahl hysteresis +
    damping), current loop with the voltage bound, torque-constant error, brake, symplectic Euler."""
    from drive_emulator.joint import FlexibleJoints

    config = load_emulator_config(ARM6_FLEXIBLE)
    p = config.flexible_parameters()
    joints = FlexibleJoints(p)
    h = 1e-4
    joints.set_substep(h)
    spring = joints.spring
    n = len(p.k1_nm_rad)
    rng = np.random.default_rng(3)
    theta, omega = rng.normal(0.0, 2e-3, n), rng.normal(0.0, 3.0, n)
    joints.theta[:], joints.omega[:] = theta, omega
    phi_last, tau_h, current = np.zeros(n), np.zeros(n), np.zeros(n)
    sigma = np.where(p.hysteresis_rad > 0.0, p.k1_nm_rad, 0.0)
    tau_h_max = 0.5 * p.k1_nm_rad * p.hysteresis_rad
    safe = np.where(tau_h_max > 0.0, tau_h_max, 1.0)
    damping = 2.0 * p.damping_ratio * np.sqrt(p.k1_nm_rad * p.motor_inertia_kgm2)
    alpha = 1.0 - np.exp(-2.0 * np.pi * p.current_bandwidth_hz * h)
    gain = p.gear_ratio * p.motor_torque_constant_nm_a / p.winding_resistance_ohm
    speed = p.motor_torque_constant_nm_a * p.gear_ratio
    h_over_inertia = h / p.motor_inertia_kgm2
    limited = 0
    for k in range(400):
        q, qd = rng.normal(0.0, 2e-3, n), rng.normal(0.0, 3.0, n)
        command = rng.normal(0.0, 200.0, n)  # large enough to reach the voltage bound at times
        friction = rng.normal(0.0, 2.0, n)
        brake = rng.uniform(0.0, 5.0, n) * (rng.random(n) < 0.5) if k % 3 == 0 else None
        gear_out = joints.substep(q, qd, command, friction, brake).copy()

        phi = theta - q
        step = phi - phi_last
        tau_h = tau_h + sigma * step * (1.0 - np.sign(step) * tau_h / safe)
        tau_h = np.minimum(np.maximum(tau_h, -tau_h_max), tau_h_max)
        phi_last = phi
        a = np.abs(phi)
        curve = np.copysign(
            spring.k1 * a
            + spring.dk2 * np.maximum(a - spring.phi1, 0.0)
            + spring.dk3 * np.maximum(a - spring.phi2, 0.0),
            phi,
        )
        gear = curve + tau_h + damping * (omega - qd)
        current = current + alpha * (command - current)
        back_emf = speed * omega
        bounded = np.minimum(
            np.maximum(current, gain * (-p.bus_voltage_v - back_emf)), gain * (p.bus_voltage_v - back_emf)
        )
        limited += bool(np.any(bounded != current))
        current = bounded
        net = current * (1.0 + p.torque_constant_error) - friction - gear
        if brake is not None:
            need = -omega / h_over_inertia - net
            net = net + np.minimum(np.maximum(need, -brake), brake)
        omega = omega + net * h_over_inertia
        theta = theta + omega * h

        np.testing.assert_array_equal(gear_out, gear, err_msg=f"sub-step {k}")
        np.testing.assert_array_equal(joints.current_torque_nm, current, err_msg=f"sub-step {k}")
        np.testing.assert_array_equal(joints.omega, omega, err_msg=f"sub-step {k}")
        np.testing.assert_array_equal(joints.theta, theta, err_msg=f"sub-step {k}")
    assert limited > 10  # the voltage bound was active in some sub-steps


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="numpy's x86 SIMD dispatch")
def test_the_plant_does_not_depend_on_numpys_simd_dispatch(tmp_path):
    """300 cycles of tests/data/make_rigid_reference.py's session (enable, random torques, quick
    stop, noise, 3.2 kg) give the same TxPDO images and plant states with numpy's AVX-512 loops
    switched off: with numpy's tanh, exp and sin in the step they did not (the joint velocities'
    last bits), so a CPU without AVX-512 ran another plant."""
    script = (
        "import sys, numpy as np\n"
        "sys.path.insert(0, 'tests/data')\n"
        "from make_rigid_reference import emulator_run\n"
        "from pathlib import Path\n"
        "tx, q, qd = emulator_run(Path('configs/arm6/drives.toml'))\n"
        "np.save(sys.argv[1], np.concatenate([tx.view(np.uint8).ravel(), q.view(np.uint8).ravel(), qd.view(np.uint8).ravel()]))\n"
    )
    no_avx512 = "AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR X86_V4"
    images = []
    for name, extra in (("default", {}), ("no_avx512", {"NPY_DISABLE_CPU_FEATURES": no_avx512})):
        out = tmp_path / f"{name}.npy"
        env = {**os.environ, **extra}
        subprocess.run([sys.executable, "-c", script, str(out)], check=True, env=env, cwd=REPO, timeout=300)
        images.append(np.load(out))
    assert images[0].tobytes() == images[1].tobytes()
