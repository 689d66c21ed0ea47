"""The drive emulator's per-cycle arithmetic, compiled (numba): a few loops over the joints instead of
some forty numpy calls on 6-element arrays, each of which costs more in dispatch than in arithmetic.

Bit for bit what the plain numpy expressions give: every kernel does, per element, the same IEEE
operations in the same order (+ − × ÷, min/max, |x|, rint half to even, casts), and fastmath is off
(no reassociation, no fused multiply-add). The friction's tanh, exp and sin are libm's, called from
the kernel: numpy's SIMD versions, which the emulator called between the kernels until 2026-12-24,
give other last bits on a CPU with AVX-512 than on one without, and the plant with them. The
plant's own kernels: `rigid_torque` (armature and brake, plant.py) and `flexible_substep` (joint.py).

The state is packed in a few preallocated 2-D float64 buffers, rows = quantities, columns = joints
(the row numbers below), because a call's dispatch cost grows with the number of array arguments.
Signatures are explicit, so the kernels compile (or load from the on-disk cache) at import.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import boolean, float64, int32, int64, void

from transport import pdo

# -- rows of the emulator's float64 buffer (DriveEmulator._f) ----------------------------------------
# parameters (set at start; the enable rows and the encoder offset when a drive or a fault changes them)
FV1, FV2, FC, FO = 0, 1, 2, 3  # the paper's friction model (4)
STRIBECK_VELOCITY, STICTION_VELOCITY, STICTION_NM, LOAD_FRICTION = 4, 5, 6, 7
RIPPLE_NM, RIPPLE_CYCLES, RIPPLE_PHASE = 8, 9, 10
NM_PER_PERMILLE, COUNTS_PER_RAD, OVERSPEED_RAD_S = 11, 12, 13
ENABLED, RELEASED = 14, 15  # 1.0 / 0.0 per drive: torque applied; brake released (enabled or stopping)
ENCODER_OFFSET = 16  # injected encoder glitch, counts
NOISE_STD = 17  # 3 rows: the std of each noisy measurement, in the order position, velocity, torque
# per cycle
MOTOR_TORQUE = 20  # after saturation and enable (what the motor makes)
FRICTION = 21
# rows 22-28: free
OVERSPEED = 29  # 1.0 where |q̇_motor| > the overspeed limit
NET_TORQUE = 30  # motor torque − friction: a rigid joint's torque (plant.py takes it as it is)
ROWS = 31

# -- rows of the emulator's int32 buffer (DriveEmulator._i) -----------------------------------------
LIMIT_PERMILLE = 0  # 0x6072 per drive
APPLIED_CONTROLWORD, APPLIED_MODE = 1, 2  # what the state machines last ran on (−1: not yet)
DELAY_LINE = 3  # delay + 1 rows: target + offset per mille, a ring (the head is passed in)

# -- bits of `sample`'s flags -----------------------------------------------------------------------
NOISE_POSITION, NOISE_VELOCITY, NOISE_TORQUE, ENCODER_GLITCH = 1, 2, 4, 8

# -- rows of the rigid plant's float64 buffer (Plant._rigid) -----------------------------------------
TAU, ARMATURE, BRAKED = 0, 1, 2  # torque for PyBullet; Ia per joint; 1.0 where the brake holds
PLANT_ROWS = 3

_RX = numba.typeof(pdo.rx_image(1))
_TX = numba.typeof(pdo.tx_image(1))


def kernel(signature):
    """An eagerly compiled, cached kernel (fastmath off: see the module doc)."""
    return numba.njit(signature, cache=True, nogil=True, fastmath=False)


def unchecked(kernel):
    """A kernel's compiled function for its one signature, called without the dispatcher's type
    resolution (0.1-0.25 µs less a call, most for the structured PDO images). It does not check
    its arguments' types: only for buffers whose types are fixed for their life, as the emulator's."""
    return kernel.overloads[kernel.signatures[0]].entry_point


@kernel(boolean(_RX, int32[:, ::1], int64))
def enqueue(rx, ints, row):
    """The outputs' target + offset (per mille) into the delay line's entry `row`, if their
    controlwords and modes are those the state machines last ran on; else False, nothing written."""
    for j in range(ints.shape[1]):
        if (
            np.int32(rx[j].controlword) != ints[APPLIED_CONTROLWORD, j]
            or np.int32(rx[j].mode) != ints[APPLIED_MODE, j]
        ):
            return False
    for j in range(ints.shape[1]):
        ints[row, j] = np.int32(rx[j].target_torque) + np.int32(rx[j].torque_offset)
    return True


@kernel(int64(_RX, int32[:, ::1], int64, float64[:, ::1], float64[:, ::1]))
def command(rx, ints, head, f, motor):
    """This cycle's command into the delay line, the one from `delay` cycles ago out: the motor
    torque. Returns the new head; −1, nothing done, when a controlword or mode changed (the state
    machines run first)."""
    depth = ints.shape[0] - DELAY_LINE
    if not enqueue(rx, ints, DELAY_LINE + head):
        return -1
    head = (head + 1) % depth
    read = DELAY_LINE + head
    for j in range(f.shape[1]):
        # permille = min(max(delayed, −limit), limit); torque = permille · N·m/‰ · enabled
        limit = ints[LIMIT_PERMILLE, j]
        permille = np.minimum(np.maximum(ints[read, j], -limit), limit)
        f[MOTOR_TORQUE, j] = (np.float64(permille) * f[NM_PER_PERMILLE, j]) * f[ENABLED, j]
    return head


@kernel(void(float64[:, ::1], float64[:, ::1]))
def friction(f, motor):
    """friction = (fv1·q̇ + fv2·s·q̇·q̇ + fc·s + fo + (stiction·exp(−b·b) + μ·|τ_motor|)·s
    + ripple·sin(k·q + φ)) · released, summed left to right, with s = tanh(q̇/v_stribeck) and
    b = q̇/v_stiction from the motor state (rows q, q̇). Also the net torque, motor torque − friction."""
    for j in range(f.shape[1]):
        qd = motor[1, j]
        s = math.tanh(qd / f[STRIBECK_VELOCITY, j])
        b = qd / f[STICTION_VELOCITY, j]
        total = f[FV1, j] * qd
        total = total + ((f[FV2, j] * s) * qd) * qd
        total = total + f[FC, j] * s
        total = total + f[FO, j]
        load = math.exp((-b) * b) * f[STICTION_NM, j] + abs(f[MOTOR_TORQUE, j]) * f[LOAD_FRICTION, j]
        total = total + load * s
        total = total + math.sin(f[RIPPLE_CYCLES, j] * motor[0, j] + f[RIPPLE_PHASE, j]) * f[RIPPLE_NM, j]
        f[FRICTION, j] = total * f[RELEASED, j]  # a braked joint does not slide
        f[NET_TORQUE, j] = f[MOTOR_TORQUE, j] - f[FRICTION, j]


@kernel(int64(_TX, float64[:, ::1], float64[:, ::1], float64[::1], float64[:, ::1], int64, int64))
def sample(tx, f, motor, torque_actual_nm, noise, noise_row, flags):
    """Position, velocity and torque actual into the TxPDO: counts = q·cpr (+ glitch), velocity =
    q̇·cpr, torque = τ_actual / (N·m/‰), each + std·z where noisy, rounded half to even; position
    wraps as a 32-bit counter, velocity and torque saturate at their types' ranges. The draws z are
    row ``noise_row`` of ``noise``: n per noisy measurement, in the order position, velocity,
    torque. Also the drive's overspeed monitor: marks the OVERSPEED row, returns how many drives
    are over their limit."""
    over = 0
    n = f.shape[1]
    for j in range(n):
        position = motor[0, j] * f[COUNTS_PER_RAD, j]
        if flags & ENCODER_GLITCH:
            position = position + f[ENCODER_OFFSET, j]
        velocity = motor[1, j] * f[COUNTS_PER_RAD, j]
        torque = torque_actual_nm[j] / f[NM_PER_PERMILLE, j]
        r = 0  # the noisy measurements so far: their draws and stds come in this order
        if flags & NOISE_POSITION:
            position = position + noise[noise_row, r * n + j] * f[NOISE_STD + r, j]
            r += 1
        if flags & NOISE_VELOCITY:
            velocity = velocity + noise[noise_row, r * n + j] * f[NOISE_STD + r, j]
            r += 1
        if flags & NOISE_TORQUE:
            torque = torque + noise[noise_row, r * n + j] * f[NOISE_STD + r, j]
        tx[j].position = np.int32(np.int64(np.rint(position)))  # int64 → int32 keeps the low 32 bits
        velocity = np.minimum(np.maximum(np.rint(velocity), -2147483648.0), 2147483647.0)
        tx[j].velocity = np.int32(velocity)
        torque = np.minimum(np.maximum(np.rint(torque), -32768.0), 32767.0)
        tx[j].torque_actual = np.int16(torque)
        fast = abs(motor[1, j]) > f[OVERSPEED_RAD_S, j]
        f[OVERSPEED, j] = 1.0 if fast else 0.0
        over += fast
    return over


@kernel(void(float64[:, ::1], float64[::1], float64[::1], boolean))
def rigid_torque(buf, net, qdd, armature):
    """PyBullet's torque into the TAU row: τ − Ia∘q̈ (if `armature`) from the net torque τ, 0 on a
    braked joint (its brake motor holds it)."""
    for j in range(buf.shape[1]):
        tau = net[j]
        if armature:
            tau = tau - buf[ARMATURE, j] * qdd[j]
        if buf[BRAKED, j] != 0.0:
            tau = 0.0
        buf[TAU, j] = tau


# -- the flexible joints (joint.py): rows of FlexibleJoints.buffer ----------------------------------
J_THETA, J_OMEGA = 0, 1  # motor angle / N, its rate (FlexibleJoints.state is these two rows)
J_PHI, J_TAU_H, J_CURRENT, J_GEAR = 2, 3, 4, 5  # last deflection, hysteresis torque, Kt_nominal·i, gear
J_COMMAND, J_FRICTION, J_BRAKE = 6, 7, 8  # held over the period: torque command, friction, brake torque
J_K1, J_DK2, J_DK3, J_PHI1, J_PHI2 = 9, 10, 11, 12, 13  # the gear's curve (GearSpring)
J_DAMPING, J_SIGMA, J_TAU_H_MAX, J_TAU_H_MAX_SAFE = 14, 15, 16, 17
J_ALPHA, J_KT_FACTOR, J_V_GAIN, J_V_SPEED, J_V_BUS, J_H_OVER_INERTIA = 18, 19, 20, 21, 22, 23
J_ROWS = 24


@kernel(float64(float64, float64, float64, float64, float64, float64))
def spring_torque(phi, k1, dk2, dk3, phi1, phi2):
    """The catalogue's curve: K1·|φ| plus each later segment's change of slope beyond its knee
    (three slopes, two knees), odd in φ."""
    a = abs(phi)
    t = k1 * a + dk2 * np.maximum(a - phi1, 0.0) + dk3 * np.maximum(a - phi2, 0.0)
    return np.copysign(t, phi)


# GearSpring.torque (start-up, tests): the same compiled function, broadcast element by element.
# (numba.vectorize would cost ~0.14 s at every import: it builds its ufunc loop anew.)
spring_torques = np.vectorize(spring_torque, otypes=[np.float64])


@kernel(void(float64[:, ::1], float64[:, ::1], float64, boolean, boolean, boolean))
def flexible_substep(j, link, h, hysteresis, voltage_limited, brake):
    """One sub-step of every flexible joint (joint.py, FlexibleJoints.substep) from the link state
    (rows q, q̇): the gear torque into J_GEAR, the current loop and the motor side advanced by h."""
    for i in range(j.shape[1]):
        phi = j[J_THETA, i] - link[0, i]
        if hysteresis:
            step = phi - j[J_PHI, i]
            tau_h = j[J_TAU_H, i]
            tau_h = tau_h + (j[J_SIGMA, i] * step) * (1.0 - (np.sign(step) * tau_h) / j[J_TAU_H_MAX_SAFE, i])
            j[J_TAU_H, i] = np.minimum(np.maximum(tau_h, -j[J_TAU_H_MAX, i]), j[J_TAU_H_MAX, i])
            j[J_PHI, i] = phi
        spring = spring_torque(phi, j[J_K1, i], j[J_DK2, i], j[J_DK3, i], j[J_PHI1, i], j[J_PHI2, i])
        omega = j[J_OMEGA, i]
        gear = (spring + j[J_TAU_H, i]) + j[J_DAMPING, i] * (omega - link[1, i])
        j[J_GEAR, i] = gear
        current = j[J_CURRENT, i]
        current = current + j[J_ALPHA, i] * (j[J_COMMAND, i] - current)
        if voltage_limited:
            back_emf = j[J_V_SPEED, i] * omega
            low = j[J_V_GAIN, i] * (-j[J_V_BUS, i] - back_emf)
            high = j[J_V_GAIN, i] * (j[J_V_BUS, i] - back_emf)
            current = np.minimum(np.maximum(current, low), high)
        j[J_CURRENT, i] = current
        net = (current * j[J_KT_FACTOR, i] - j[J_FRICTION, i]) - gear
        if brake:  # the brake sits on the motor shaft: it stops the rotor within its torque
            need = (-omega) / j[J_H_OVER_INERTIA, i] - net
            net = net + np.minimum(np.maximum(need, -j[J_BRAKE, i]), j[J_BRAKE, i])
        omega = omega + net * j[J_H_OVER_INERTIA, i]
        j[J_OMEGA, i] = omega
        j[J_THETA, i] = j[J_THETA, i] + omega * h
