"""The DriveEmulator's cyclic behaviour: determinism, communication loss and brakes, quick stop with
a moving joint, fault reaction."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from drive_emulator.config import load_emulator_config
from drive_emulator.drive import ERROR_COMMUNICATION
from drive_emulator.emulator import NOISE_BLOCK_SAMPLES
from hilbase.urdf import build_pinocchio_model
from transport import cia402, pdo


def enable_all(emulator, rx):
    rx["mode"] = cia402.MODE_CST
    for word in (0x06, 0x07, 0x0F):
        rx["controlword"] = word
        tx = emulator.exchange(rx)
    assert np.all(tx["statusword"] & 0x6F == 0x27)
    return tx


class GravityHold:
    """Gravity compensation from the public URDF plus a PD hold about q0 (the master's side)."""

    def __init__(self, config, q0):
        self.model = build_pinocchio_model(config.urdf_path, config.joint_names)
        self.data = self.model.createData()
        self.q0 = np.asarray(q0, float)

    def __call__(self, emulator, tx, extra=None):
        q = emulator.scaling.counts_to_position(tx["position"])
        qd = emulator.scaling.counts_to_velocity(tx["velocity"])
        tau = pin.computeGeneralizedGravity(self.model, self.data, q) + 300.0 * (self.q0 - q) - 10.0 * qd
        if extra is not None:
            tau = tau + extra
        return emulator.scaling.torque_to_permille(tau)


def rx_sequence(n, cycles, seed):
    """A reproducible master: enable, then random torques, a quick stop and a re-enable on drive 0."""
    rng = np.random.default_rng(seed)
    images = []
    for k in range(cycles):
        rx = pdo.rx_image(n)
        rx["mode"] = 10
        rx["controlword"] = 0x06 if k < 2 else 0x07 if k < 4 else 0x0F
        if 150 <= k < 160:
            rx["controlword"][0] = 0x02
        elif 160 <= k < 170:
            rx["controlword"][0] = 0x06
        rx["target_torque"] = rng.integers(-300, 300, n)
        rx["torque_offset"] = rng.integers(-20, 20, n)
        images.append(rx)
    return images


def test_same_config_and_seed_give_identical_tx(arm6_drives_path, make_emulator, home_q):
    """Two emulators from the same config (noise on, seed 1), fed the same 300 rx images, produce
    byte-identical tx images; a different seed gives different ones (the noise is really there)."""
    runs = []
    for seed in (1, 1, 2):
        config = load_emulator_config(arm6_drives_path)
        config.noise.seed = seed
        assert config.noise.position_counts_std > 0
        emulator = make_emulator(config, home_q)
        runs.append(b"".join(emulator.exchange(rx).tobytes() for rx in rx_sequence(6, 300, seed=7)))
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_communication_lost_faults_and_brakes(emulator, arm6_config, home_q):
    """communication_lost: every drive reports Fault reaction active then Fault with 0x8130, torque
    is off at once, brakes engage, and the arm does not fall: over the next 0.5 s no joint moves by
    more than 3 counts (noise off). Without the brakes the same arm falls by thousands of counts."""
    n = emulator.n_drives
    rx = pdo.rx_image(n)
    tx = enable_all(emulator, rx)
    hold = GravityHold(arm6_config, home_q)
    for _ in range(200):
        rx["target_torque"] = hold(emulator, tx)
        tx = emulator.exchange(rx)
    assert not emulator.plant.braked.any()

    emulator.communication_lost()
    tx = emulator.inputs()
    assert np.all(tx["statusword"] & 0x4F == 0x0F)  # fault reaction active
    assert np.all(tx["error_code"] == ERROR_COMMUNICATION)
    assert np.all(emulator.motor_torque_nm == 0) and emulator.plant.braked.all()
    assert emulator.communication_faults == 1
    np.testing.assert_array_equal(emulator.rx, pdo.rx_image(n))  # outputs invalidated

    start = tx["position"].copy()
    positions = []
    for _ in range(500):
        tx = emulator.exchange(pdo.rx_image(n))  # what a silent master leaves behind
        positions.append(tx["position"])
    drift = np.abs(np.array(positions, dtype=np.int64) - start).max(axis=0)
    assert drift.max() <= 3, drift
    assert np.all(tx["statusword"] & 0x4F == 0x08) and np.all(tx["error_code"] == ERROR_COMMUNICATION)
    assert np.all(tx["torque_actual"] == 0)

    emulator.plant.set_brakes(np.zeros(n, bool), np.zeros(n))  # the control experiment
    for _ in range(100):
        emulator.plant.step(np.zeros(n))
    fallen = np.abs(emulator.scaling.position_to_counts(emulator.plant.q) - start)
    assert fallen.max() > 10_000


def spin_joint1(emulator, config, home_q, torque_nm=4.0, cycles=150):
    n = emulator.n_drives
    rx = pdo.rx_image(n)
    tx = enable_all(emulator, rx)
    hold = GravityHold(config, home_q)
    push = np.zeros(n)
    push[0] = torque_nm
    for _ in range(cycles):
        rx["target_torque"] = hold(emulator, tx)
        rx["target_torque"][0] = emulator.scaling.torque_to_permille(push)[0]  # joint 1: vertical axis
        tx = emulator.exchange(rx)
    assert emulator.plant.qd[0] > 0.1, "joint 1 should be moving before the quick stop"
    return rx, tx, hold


@pytest.mark.parametrize("option", [2, 6])
def test_quick_stop_ramps_a_moving_joint(option, emulator, arm6_config, home_q):
    """Quick stop on moving joint 1: QSA while the velocity loop brakes it (speed falls monotonically,
    torque opposes motion), then at standstill option 2 → Switch on disabled with the brake on,
    option 6 → stays in QSA; other drives stay in OE. With option 6, enable operation → OE (16);
    with option 2 enable operation during the ramp is ignored."""
    emulator.object_dictionary(0).write(cia402.QUICK_STOP_OPTION_CODE, 0, option)
    rx, tx, hold = spin_joint1(emulator, arm6_config, home_q)
    rx["controlword"][0] = 0x02
    speeds, states = [], []
    for k in range(300):
        rx["target_torque"] = hold(emulator, tx)
        if option == 2 and k == 3:
            rx["controlword"][0] = 0x0F  # refused: transition 16 needs option 5..7
        tx = emulator.exchange(rx)
        speeds.append(emulator.plant.qd[0])
        states.append(cia402.state_from_statusword(int(tx["statusword"][0])))
        if k < 3:
            assert states[-1] == cia402.State.QUICK_STOP_ACTIVE
            assert emulator.motor_torque_nm[0] < 0  # braking against the positive velocity
    ramp = [s for s, state in zip(speeds, states) if state == cia402.State.QUICK_STOP_ACTIVE and s > 0.01]
    assert len(ramp) >= 5 and np.all(np.diff(ramp) < 0)
    assert abs(speeds[-1]) < 0.01
    final = cia402.State.SWITCH_ON_DISABLED if option == 2 else cia402.State.QUICK_STOP_ACTIVE
    assert states[-1] == final
    assert emulator.plant.braked[0] and not emulator.plant.braked[1:].any()
    assert np.all(tx["statusword"][1:] & 0x6F == 0x27)
    if option == 6:
        rx["controlword"][0] = 0x0F
        tx = emulator.exchange(rx)
        assert tx["statusword"][0] & 0x6F == 0x27 and not emulator.plant.braked[0]


def test_a_second_quick_stop_gets_its_whole_ramp_time(emulator, arm6_config, home_q):
    """The quick-stop ramp hands over to the brake after QUICK_STOP_TIMEOUT_S at the latest; that
    time is counted from each quick stop's start. (It used to carry over from a completed ramp when
    no other drive was stopping, so a second quick stop's limit came early.)"""
    emulator.object_dictionary(0).write(cia402.QUICK_STOP_OPTION_CODE, 0, 6)  # stay in QSA
    rx, tx, hold = spin_joint1(emulator, arm6_config, home_q)
    rx["controlword"][0] = 0x02
    for _ in range(300):
        rx["target_torque"] = hold(emulator, tx)
        tx = emulator.exchange(rx)
    assert cia402.state_from_statusword(int(tx["statusword"][0])) == cia402.State.QUICK_STOP_ACTIVE
    assert not emulator.drives[0].stopping  # the ramp is over: standstill, the brake holds
    assert not emulator._stop_cycles.any()  # the next ramp's 1 s is its own


def test_quick_stop_option_0_stops_torque_at_once(emulator, arm6_config, home_q):
    """Option 0: quick stop on a moving joint goes to SOD in the same cycle and the brake grabs."""
    emulator.object_dictionary(0).write(cia402.QUICK_STOP_OPTION_CODE, 0, 0)
    rx, tx, hold = spin_joint1(emulator, arm6_config, home_q)
    rx["controlword"][0] = 0x02
    tx = emulator.exchange(rx)
    assert tx["statusword"][0] & 0x4F == 0x40 and emulator.plant.braked[0]
    assert emulator.motor_torque_nm[0] == 0
    for _ in range(5):
        tx = emulator.exchange(rx)
    assert abs(emulator.plant.qd[0]) < 1e-3


def test_transport_delay(arm6_config, make_emulator, home_q):
    """With transport_delay_cycles = d, a torque step written in cycle k appears in torque actual in
    cycle k + d."""
    for delay in (0, 1, 3):
        arm6_config.transport_delay_cycles = delay
        emulator = make_emulator(arm6_config, home_q)
        rx = pdo.rx_image(6)
        enable_all(emulator, rx)
        rx["target_torque"][5] = 100
        seen = [int(emulator.exchange(rx)["torque_actual"][5]) for _ in range(delay + 2)]
        assert seen == [0] * delay + [100] * 2, (delay, seen)


def test_overspeed_faults_the_drive(emulator):
    """A joint pushed at max torque past 1.5 × its velocity limit faults with 0x8400; the others
    keep running."""
    n = emulator.n_drives
    rx = pdo.rx_image(n)
    enable_all(emulator, rx)
    rx["target_torque"][0] = 2000
    for _ in range(3000):
        tx = emulator.exchange(rx)
        if tx["error_code"][0]:
            break
    assert tx["error_code"][0] == 0x8400
    assert abs(emulator.plant.qd[0]) > 1.5 * 3.14 * 0.99
    assert cia402.state_from_statusword(int(tx["statusword"][0])) in (
        cia402.State.FAULT_REACTION_ACTIVE,
        cia402.State.FAULT,
    )
    assert np.all(tx["error_code"][1:] == 0)


def test_set_payload_keeps_state_and_changes_dynamics(emulator, home_q):
    """set_payload rebuilds the world at the same joint state, brakes as they were, and the new
    mass is felt (gravity torque at the home pose changes)."""
    before = emulator.plant.inverse_dynamics(home_q, np.zeros(6), np.zeros(6))
    q_before, braked = emulator.plant.q.copy(), emulator.plant.braked.copy()
    emulator.set_payload(2.0, (0.0, 0.0, 0.05))
    np.testing.assert_array_equal(emulator.plant.q, q_before)
    np.testing.assert_array_equal(emulator.plant.braked, braked)
    after = emulator.plant.inverse_dynamics(home_q, np.zeros(6), np.zeros(6))
    assert np.abs(after - before).max() > 1.0
    with pytest.raises(ValueError, match="mass_kg"):
        emulator.set_payload(-1.0)


def _overspeed_sequence(n, cycles):
    """Enable, then drive 0 at twice its max torque until its overspeed monitor faults it."""
    images = rx_sequence(n, cycles, seed=3)
    for rx in images[6:]:
        rx["target_torque"][0] = 2000
    return images


@pytest.mark.parametrize("drives_file", ["drives.toml", "drives_flexible.toml"])
@pytest.mark.parametrize("sequence", ["quick_stop", "overspeed"])
def test_a_step_made_ahead_is_the_step_made_after(
    drives_file, sequence, arm6_drives_path, make_emulator, home_q
):
    """A lockstep server's step made ahead of the outputs (DriveEmulator.step_ahead) and kept when
    they command the same, or undone when they do not or a parameter is read between: the inputs,
    the plant and every per-cycle number are bit for bit those of the ordinary step, over enable,
    quick stop, re-enable and an overspeed fault, with noise, on rigid and flexible joints."""
    config_path = arm6_drives_path.parent / drives_file
    images = rx_sequence(6, 400, seed=5) if sequence == "quick_stop" else _overspeed_sequence(6, 1500)
    runs = []
    for ahead in (False, True):
        emulator = make_emulator(load_emulator_config(config_path), home_q)
        digest = []
        for k, rx in enumerate(images):
            if ahead:
                emulator.set_outputs(rx)
                if not emulator.keep_step_ahead():
                    emulator.step()
                tx = pdo.copy_image(emulator.tx)
                digest.append(tx.tobytes() + emulator.plant.motor_state.tobytes())
                emulator.step_ahead()
                # an SDO read between two cycles sees the drives as the reply left them; from cycle
                # 200 on, one after every cycle for more than the noise block (its refill undone too)
                if k % 97 == 50 or 200 <= k < 200 + 2 * NOISE_BLOCK_SAMPLES:
                    assert emulator.object_dictionary(1).read(cia402.POSITION_ACTUAL, 0) == tx["position"][1]
            else:
                tx = emulator.exchange(rx)
                digest.append(tx.tobytes() + emulator.plant.motor_state.tobytes())
        emulator.undo_step_ahead()
        digest.append(emulator._f.tobytes() + emulator.plant.q.tobytes() + bytes([emulator.cycle % 256]))
        runs.append(digest)
        if ahead:
            assert emulator.steps_ahead_kept > len(images) * 0.8 and emulator.steps_ahead_undone >= 3
    assert [k for k, (a, b) in enumerate(zip(*runs)) if a != b] == []
    if sequence == "overspeed":
        assert np.frombuffer(runs[1][-2][: pdo.TXPDO.itemsize * 6], pdo.TXPDO)["error_code"][0] == 0x8400
