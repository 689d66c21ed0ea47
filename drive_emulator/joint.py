"""The flexible joint behind each drive: a motor with its own state, a harmonic-drive gear as a
spring, a current loop. Vectorised over the joints; the link side is PyBullet's (plant.py).

Per joint, in joint-side units (motor angle divided by the gear ratio N, motor inertia times N²):

    Jm·θ̈m = τ_motor − τ_friction − τ_gear − τ_brake       motor side (rotor + wave generator)
    τ_gear = k(φ) + τ_h + c·φ̇,   φ = θm − q                  what PyBullet's joint receives

- k(φ): piecewise linear as gear catalogues give it (Harmonic Drive CSF/CSG "torsional stiffness"
  table): slope K1 up to torque T1, K2 up to T2, K3 beyond; odd in φ.
- τ_h: hysteresis of the flexspline as a Dahl element, dτ_h = σ·dφ·(1 − sign(dφ)·τ_h/τ_h,max), with
  σ = K1 and τ_h,max = K1·H/2, so that the torque-torsion loop is H wide at zero torque (the
  catalogue's "hysteresis loss"); it dissipates energy at every reversal, never adds it.
- c = 2·ζ·√(K1·Jm): structural damping, given as the damping ratio ζ of the motor against a locked link.
- Current loop: the produced torque follows the command through a first-order lag of bandwidth f_c,
  is off by the torque-constant error (the drive does not know it), and the current is bounded by
  the bus voltage: |R·i + Ke·ω_motor| ≤ U_bus with Ke = Kt (SI). The drive reports Kt_nominal·i,
  which shows the lag and the voltage limit but not the torque-constant error, as a real drive's
  0x6077 does.

Integration: symplectic (semi-implicit) Euler on both sides, the same scheme as PyBullet's own step,
with the period split into sub-steps so that the stiffest mode (the wrist's small link inertia on
the gear) has |λ|·h ≤ 1 — half the scheme's stability limit of 2. The number of sub-steps comes
from the eigenvalues of the linearised two-mass system at the current pose and payload.

A sub-step's arithmetic is one compiled loop over the joints (kernels.flexible_substep, the same
operations in the same order as the formulas above), on one buffer holding the state and parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drive_emulator import kernels

SUBSTEP_STABILITY_TARGET = 1.0  # |λ|·h per sub-step; symplectic Euler is stable below 2


@dataclass
class FlexibleJointParameters:
    """Per-joint arrays (length n), joint side."""

    motor_inertia_kgm2: np.ndarray  # N² · rotor inertia
    k1_nm_rad: np.ndarray
    k2_nm_rad: np.ndarray
    k3_nm_rad: np.ndarray
    t1_nm: np.ndarray
    t2_nm: np.ndarray
    hysteresis_rad: np.ndarray  # full width of the torque-torsion loop at zero torque
    damping_ratio: np.ndarray
    current_bandwidth_hz: np.ndarray  # 0: the torque is the command (no lag)
    torque_constant_error: np.ndarray  # produced / reported − 1
    bus_voltage_v: np.ndarray  # 0: no voltage limit
    motor_torque_constant_nm_a: np.ndarray  # motor side
    winding_resistance_ohm: np.ndarray
    gear_ratio: np.ndarray
    substeps: int = 0  # 0: from the stiffest mode

    @property
    def damping_nms_rad(self) -> np.ndarray:
        return 2.0 * self.damping_ratio * np.sqrt(self.k1_nm_rad * self.motor_inertia_kgm2)

    @property
    def hysteresis_stiffness_nm_rad(self) -> np.ndarray:
        return np.where(self.hysteresis_rad > 0.0, self.k1_nm_rad, 0.0)

    @property
    def tangent_stiffness_max_nm_rad(self) -> np.ndarray:
        """The steepest the gear gets: the stiffest segment plus the hysteresis element at a reversal."""
        return (
            np.maximum(np.maximum(self.k1_nm_rad, self.k2_nm_rad), self.k3_nm_rad)
            + self.hysteresis_stiffness_nm_rad
        )


class GearSpring:
    """The catalogue's piecewise-linear torque-torsion curve and its inverse (odd, vectorised)."""

    def __init__(self, p: FlexibleJointParameters):
        self.k1, self.k2, self.k3 = p.k1_nm_rad, p.k2_nm_rad, p.k3_nm_rad
        self.t1 = p.t1_nm
        self.t2 = np.maximum(p.t2_nm, p.t1_nm)
        self.phi1 = self.t1 / self.k1
        self.phi2 = self.phi1 + (self.t2 - self.t1) / self.k2
        self.dk2, self.dk3 = self.k2 - self.k1, self.k3 - self.k2

    def torque(self, phi: np.ndarray) -> np.ndarray:
        # K1·|φ| plus each later segment's change of slope beyond its knee: three slopes, two knees
        # (kernels.py: the sub-step kernel uses the same function).
        return kernels.spring_torques(phi, self.k1, self.dk2, self.dk3, self.phi1, self.phi2)

    def deflection(self, torque_nm: np.ndarray) -> np.ndarray:
        t = np.abs(torque_nm)
        low = t / self.k1
        mid = self.phi1 + (t - self.t1) / self.k2
        high = self.phi2 + (t - self.t2) / self.k3
        return np.copysign(np.where(t <= self.t1, low, np.where(t <= self.t2, mid, high)), torque_nm)


def substeps_for(
    p: FlexibleJointParameters, link_mass_matrix: np.ndarray, period_s: float
) -> tuple[int, float]:
    """Sub-steps per period so the fastest eigenvalue of the linearised two-mass system (motors on
    the gear's steepest tangent stiffness, links with the mass matrix M(q)) has |λ|·h ≤ 1.
    Returns (sub-steps, |λ|max in 1/s)."""
    n = len(p.motor_inertia_kgm2)
    mass = np.zeros((2 * n, 2 * n))
    mass[:n, :n] = np.diag(p.motor_inertia_kgm2)
    mass[n:, n:] = link_mass_matrix
    k = np.diag(p.tangent_stiffness_max_nm_rad)
    c = np.diag(p.damping_nms_rad)
    coupling = np.block([[np.eye(n), -np.eye(n)], [-np.eye(n), np.eye(n)]])
    stiffness = coupling @ np.kron(np.eye(2), k)
    damping = coupling @ np.kron(np.eye(2), c)
    inverse = np.linalg.inv(mass)
    system = np.block([[np.zeros((2 * n, 2 * n)), np.eye(2 * n)], [-inverse @ stiffness, -inverse @ damping]])
    fastest = float(np.max(np.abs(np.linalg.eigvals(system))))
    if p.substeps > 0:
        return p.substeps, fastest
    return max(1, int(np.ceil(fastest * period_s / SUBSTEP_STABILITY_TARGET))), fastest


class FlexibleJoints:
    """Motor-side state, gear and current loop of every joint; one sub-step at a time (the arithmetic
    in kernels.flexible_substep, on one buffer whose rows are the attributes below)."""

    def __init__(self, p: FlexibleJointParameters):
        self.p = p
        n = len(p.motor_inertia_kgm2)
        self.spring = GearSpring(p)
        self.buffer = np.zeros((kernels.J_ROWS, n))
        b = self.buffer
        b[kernels.J_K1], b[kernels.J_DK2], b[kernels.J_DK3] = self.spring.k1, self.spring.dk2, self.spring.dk3
        b[kernels.J_PHI1], b[kernels.J_PHI2] = self.spring.phi1, self.spring.phi2
        self.inertia = np.asarray(p.motor_inertia_kgm2, float)
        b[kernels.J_DAMPING] = p.damping_nms_rad
        b[kernels.J_SIGMA] = p.hysteresis_stiffness_nm_rad
        self.hysteresis_max_nm = b[kernels.J_TAU_H_MAX]
        self.hysteresis_max_nm[:] = 0.5 * p.k1_nm_rad * p.hysteresis_rad
        b[kernels.J_TAU_H_MAX_SAFE] = np.where(self.hysteresis_max_nm > 0.0, self.hysteresis_max_nm, 1.0)
        self.has_hysteresis = bool(np.any(p.hysteresis_rad > 0.0))
        b[kernels.J_KT_FACTOR] = 1.0 + p.torque_constant_error
        # Joint-side form of the voltage bound: N·Kt·(±U − Kt·N·θ̇m)/R; unlimited joints get U = ∞.
        limited = p.bus_voltage_v > 0.0
        self.voltage_limited = bool(limited.any())
        b[kernels.J_V_GAIN] = np.where(
            limited,
            p.gear_ratio * p.motor_torque_constant_nm_a / np.where(limited, p.winding_resistance_ohm, 1.0),
            1.0,
        )
        b[kernels.J_V_SPEED] = np.where(limited, p.motor_torque_constant_nm_a * p.gear_ratio, 0.0)
        b[kernels.J_V_BUS] = np.where(limited, p.bus_voltage_v, np.inf)
        self.state = b[kernels.J_THETA : kernels.J_OMEGA + 1]  # rows θ (motor angle / N, rad), ω
        self.theta, self.omega = self.state
        self.phi = b[kernels.J_PHI]  # gear deflection at the last sub-step (for the hysteresis element)
        self.tau_h = b[kernels.J_TAU_H]
        self.current_torque_nm = b[kernels.J_CURRENT]  # Kt_nominal · i, joint side: what the drive reports
        self.gear_torque_nm = b[kernels.J_GEAR]
        self._brake = False
        self.set_substep(1.0)

    def set_substep(self, h_s: float) -> None:
        self.h = h_s
        b = self.buffer
        b[kernels.J_H_OVER_INERTIA] = h_s / self.inertia
        bandwidth = self.p.current_bandwidth_hz
        b[kernels.J_ALPHA] = np.where(bandwidth > 0.0, 1.0 - np.exp(-2.0 * np.pi * bandwidth * h_s), 1.0)

    def reset(self, q: np.ndarray, qd: np.ndarray, gear_torque_nm: np.ndarray) -> None:
        """Motors where the links are, the gear wound up to carry `gear_torque_nm` (static load)."""
        self.phi[:] = self.spring.deflection(np.asarray(gear_torque_nm, float))
        np.add(np.asarray(q, float), self.phi, out=self.theta)
        self.omega[:] = qd
        self.tau_h[:] = 0.0
        self.current_torque_nm[:] = 0.0
        self.gear_torque_nm[:] = self.spring.torque(self.phi)

    def hold(self, command_nm: np.ndarray, friction_nm: np.ndarray, brake_nm: np.ndarray | None) -> None:
        """What stays the same over a period's sub-steps: the torque command, the motor side's friction
        and the brake's holding torque per joint (0: released), or None (no brake anywhere)."""
        b = self.buffer
        b[kernels.J_COMMAND] = command_nm
        b[kernels.J_FRICTION] = friction_nm
        self._brake = brake_nm is not None
        if self._brake:
            b[kernels.J_BRAKE] = brake_nm

    def advance(self, link_state: np.ndarray) -> np.ndarray:
        """One sub-step from the link state (rows q, q̇ of one (2, n) array): returns the gear torque
        for the link (a view, overwritten by the next sub-step), and advances the current loop and
        the motor side by h against that same torque (symplectic Euler, as PyBullet steps the link)."""
        kernels.flexible_substep(self.buffer, link_state, self.h, *self.substep_flags)
        return self.gear_torque_nm

    @property
    def substep_flags(self) -> tuple[bool, bool, bool]:
        """kernels.flexible_substep's flags: hysteresis, the voltage limit, a brake held."""
        return self.has_hysteresis, self.voltage_limited, self._brake

    def substep(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        command_nm: np.ndarray,
        friction_nm: np.ndarray,
        brake_nm: np.ndarray | None,
    ) -> np.ndarray:
        """hold() and advance() in one call, from separate q and q̇."""
        self.hold(command_nm, friction_nm, brake_nm)
        return self.advance(np.array([q, qd], dtype=float))
