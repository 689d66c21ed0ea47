"""Rigid-body model of the arm: pinocchio for M, C, G (+ armature), plus the friction model.

    M(q) q̈ + C(q, q̇) q̇ + G(q) + f(q̇) = τ          (paper eq. 1 without τ_d)

Everything rigid-body is computed by pinocchio; nothing here re-derives it:
- M(q)                          = pin.crba          (includes ``pin_model.armature`` on the diagonal)
- C(q, q̇) q̇ + G(q)              = pin.rnea(q, q̇, 0)
- M(q) q̈ + C(q, q̇) q̇ + G(q)     = pin.rnea(q, q̇, q̈)  (includes armature · q̈)

One ``pin.Data`` is allocated at construction and reused, so a model instance is not thread-safe.
Every method returns a fresh array that the model never touches again (safe to keep or log).
Inputs are numpy float64 arrays of length n (no conversion is done in the hot path).
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

import numpy as np
import pinocchio as pin

from . import kernels
from .friction import FrictionModel

__all__ = ["RigidBodyModel"]


class RigidBodyModel:
    """Nominal or identified dynamics of an n-joint fixed-base arm.

    Args:
        pin_model: pinocchio model with nq == nv == n (revolute/prismatic joints). Its inertias and
            ``armature`` are used as they are; the model object is kept, not copied.
        friction: friction model with n joints.
    """

    def __init__(self, pin_model: pin.Model, friction: FrictionModel) -> None:
        if pin_model.nq != pin_model.nv:
            raise ValueError(
                f"pinocchio model has nq={pin_model.nq} != nv={pin_model.nv}: only 1-DoF revolute/"
                "prismatic joints are supported (a 'continuous' URDF joint has nq=2; make it revolute)"
            )
        if friction.n != pin_model.nv:
            raise ValueError(
                f"friction model has {friction.n} joints, the pinocchio model has {pin_model.nv}"
            )
        self.pin_model = pin_model
        self.friction = friction
        self.data = pin_model.createData()
        n = pin_model.nv
        self._n = n
        self._zero = np.zeros(n)
        self._buf = np.zeros(n)
        self._lower = np.tril(np.ones((n, n), dtype=bool), -1)

    @classmethod
    def from_urdf(cls, urdf_path: str | PathLike) -> RigidBodyModel:
        """The NOMINAL model: URDF inertias exactly as written, fixed base, zero armature, no friction.

        This is all the controller knows before identification; the drives' friction, rotor
        inertia and the payload are not in it. Loaded through hilbase.urdf like the emulator's plant:
        the link inertias are checked, massless links carry no inertia.
        """
        from hilbase.urdf import build_pinocchio_model

        model = build_pinocchio_model(Path(urdf_path))
        model.armature[:] = 0.0
        return cls(model, FrictionModel.zeros(model.nv))

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.pin_model.nv

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) [kg·m²] (n × n), symmetric: the strict lower triangle is copied from the upper one,
        which is the part pinocchio's CRBA computes (pinocchio #1298)."""
        m = pin.crba(self.pin_model, self.data, q)
        np.copyto(m, m.T, where=self._lower)
        return m

    def feedforward_desired(self, q_d: np.ndarray, qd_d: np.ndarray) -> np.ndarray:
        """C(q_d, q̇_d) q̇_d + G(q_d) + f(q̇_d) [N·m]: the desired-state feedforward of eq. (21)."""
        tau = pin.rnea(self.pin_model, self.data, q_d, qd_d, self._zero)
        tau += self.friction.torque(qd_d, out=self._buf)
        return tau

    def nonlinear_effects(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """C(q, q̇) q̇ + G(q) + f(q̇) [N·m] at the measured state (IDC, eqs. 22-23)."""
        tau = pin.rnea(self.pin_model, self.data, q, qd, self._zero)
        tau += self.friction.torque(qd, out=self._buf)
        return tau

    def computed_torque(
        self, q: np.ndarray, a: np.ndarray, q_n: np.ndarray, qd_n: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """τ = M(q) a + n̂ with n̂ = C(q_n, q̇_n) q̇_n + G(q_n) + f(q̇_n): the torque of the laws
        (eqs. 21-23, n̂ at the measured or the desired state). Returns (τ, M(q), n̂), each fresh:
        ``mass_matrix(q).dot(a) + nonlinear_effects(q_n, qd_n)`` in one compiled call after
        pinocchio's two (kernels.nominal_torque; M a summed in joint order, not by BLAS)."""
        m, n_hat = self.mass_and_bias(q, q_n, qd_n)
        tau = np.empty(self._n)
        kernels.nominal_torque(m, a, n_hat, qd_n, self.friction.inv_v, self.friction.table, tau)
        return tau, m, n_hat

    def mass_and_bias(
        self, q: np.ndarray, q_n: np.ndarray, qd_n: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(M(q) with only its upper triangle filled, as CRBA leaves it; C(q_n, q̇_n) q̇_n + G(q_n)),
        each fresh: pinocchio's two calls of a law's step, which completes both (kernels.py)."""
        pin_model, data = self.pin_model, self.data
        return pin.crba(pin_model, data, q), pin.rnea(pin_model, data, q_n, qd_n, self._zero)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q) [N·m]."""
        return pin.computeGeneralizedGravity(self.pin_model, self.data, q).copy()

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """M(q) q̈ + C(q, q̇) q̇ + G(q) + f(q̇) [N·m]."""
        tau = pin.rnea(self.pin_model, self.data, q, qd, qdd)
        tau += self.friction.torque(qd, out=self._buf)
        return tau

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """q̈ [rad/s²] = M(q)⁻¹ (τ − C(q, q̇) q̇ − G(q) − f(q̇)) (pin.aba)."""
        tau_net = tau - self.friction.torque(qd, out=self._buf)
        return pin.aba(self.pin_model, self.data, q, qd, tau_net)
