"""Joint friction model of the paper, eq. (4).

    f(q̇) = fv1·q̇ + fv2·sign(q̇)·q̇² + fc·sign(q̇) + fo        (per joint, joint/output side)

fv1 [N·m·s/rad] and fv2 [N·m·s²/rad²] are the viscous terms, fc [N·m] the Coulomb term and
fo [N·m] a constant offset. The model is linear in (fv1, fv2, fc, fo), which is what
identification uses: :meth:`FrictionModel.regressor` gives the columns, :meth:`to_vector` /
:meth:`from_vector` the matching parameter vector.

sign(): with ``sign_velocity_rad_s == 0`` the exact sign (sign(0) = 0) is used; with
``sign_velocity_rad_s = v > 0`` every sign() (in the fv2 and the fc term) is replaced by
tanh(q̇/v). Use the same choice in the model and in identification: fc and fo depend on how samples
at q̇ ≈ 0 are signed, so a mismatch biases them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import kernels

__all__ = ["FrictionModel", "friction_sign"]


def friction_sign(qd, sign_velocity_rad_s: float) -> np.ndarray:
    """sign(q̇) of the friction model, any shape: exact for v = 0, tanh(q̇/v) for v > 0 (computed
    as tanh(q̇ · (1/v)), glibc's tanh: kernels.friction_sign, the same as the controller's torque)."""
    v = float(sign_velocity_rad_s)
    return _sign(qd, 1.0 / v if v > 0.0 else 0.0)


def _sign(qd, inv_v: float) -> np.ndarray:
    qd = np.asarray(qd, dtype=np.float64)
    flat = np.ascontiguousarray(qd).reshape(-1)
    out = np.empty_like(flat)
    kernels.friction_sign(flat, inv_v, out)
    return out.reshape(qd.shape)


_PARAMS = ("fv1", "fv2", "fc", "fo")


def _as_vector(name: str, value, n: int | None) -> np.ndarray:
    arr = np.array(value, dtype=np.float64, copy=True).reshape(-1)
    if n is not None and arr.shape != (n,):
        raise ValueError(f"FrictionModel.{name} has {arr.size} entries, expected {n}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"FrictionModel.{name} = {arr.tolist()} has non-finite entries")
    return arr


@dataclass(eq=False)
class FrictionModel:
    """Per-joint friction torque f(q̇) of eq. (4); all arrays have length n (number of joints)."""

    fv1: np.ndarray  # N·m·s/rad
    fv2: np.ndarray  # N·m·s²/rad²
    fc: np.ndarray  # N·m
    fo: np.ndarray  # N·m
    sign_velocity_rad_s: float = 0.0  # 0 → exact sign(); v > 0 → tanh(q̇/v)
    _inv_v: float = field(init=False, repr=False, compare=False, default=0.0)
    _table: np.ndarray = field(
        init=False, repr=False, compare=False, default_factory=lambda: np.zeros((4, 0))
    )

    def __post_init__(self) -> None:
        self.fv1 = _as_vector("fv1", self.fv1, None)
        n = self.fv1.size
        self.fv2 = _as_vector("fv2", self.fv2, n)
        self.fc = _as_vector("fc", self.fc, n)
        self.fo = _as_vector("fo", self.fo, n)
        # one table for the compiled torque (kernels.friction_torque); the four fields are its rows,
        # so an in-place change of a field is seen by both
        self._table = np.stack([self.fv1, self.fv2, self.fc, self.fo])
        self.fv1, self.fv2, self.fc, self.fo = self._table
        v = float(self.sign_velocity_rad_s)
        if not (np.isfinite(v) and v >= 0.0):
            raise ValueError(f"FrictionModel.sign_velocity_rad_s = {v} must be >= 0 (0 = exact sign)")
        self.sign_velocity_rad_s = v
        self._inv_v = 1.0 / v if v > 0.0 else 0.0

    # ------------------------------------------------------------------ construction
    @classmethod
    def zeros(cls, n: int, sign_velocity_rad_s: float = 0.0) -> FrictionModel:
        """No friction on n joints (the nominal, URDF-only model)."""
        z = np.zeros(int(n))
        return cls(z, z, z, z, sign_velocity_rad_s)

    @classmethod
    def from_vector(cls, v, sign_velocity_rad_s: float = 0.0) -> FrictionModel:
        """Inverse of :meth:`to_vector`: v = [fv1_0, fv2_0, fc_0, fo_0, fv1_1, ...] (length 4n)."""
        arr = np.asarray(v, dtype=np.float64).reshape(-1)
        if arr.size % 4 != 0:
            raise ValueError(f"friction parameter vector has {arr.size} entries, expected 4 per joint")
        p = arr.reshape(-1, 4)
        return cls(p[:, 0], p[:, 1], p[:, 2], p[:, 3], sign_velocity_rad_s)

    def to_vector(self) -> np.ndarray:
        """Parameters in regressor order: columns 4j..4j+3 = (fv1_j, fv2_j, fc_j, fo_j)."""
        return np.column_stack((self.fv1, self.fv2, self.fc, self.fo)).reshape(-1)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FrictionModel):
            return NotImplemented
        return self.sign_velocity_rad_s == other.sign_velocity_rad_s and all(
            np.array_equal(getattr(self, k), getattr(other, k)) for k in _PARAMS
        )

    @property
    def n(self) -> int:
        return self.fv1.size

    @property
    def is_zero(self) -> bool:
        return not (self.fv1.any() or self.fv2.any() or self.fc.any() or self.fo.any())

    # ------------------------------------------------------------------ evaluation
    def sign(self, qd: np.ndarray) -> np.ndarray:
        """sign(q̇) as used by the model: exact, or tanh(q̇/v) when smoothed."""
        return _sign(qd, self._inv_v)

    def torque(self, qd: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """f(q̇) [N·m] = fv1·q̇ + s·(fv2·q̇² + fc) + fo, s = sign(q̇) (or its tanh smoothing).

        Returns a new array unless ``out`` (length n, not aliasing ``qd``) is given.
        """
        qd = np.ascontiguousarray(qd, dtype=np.float64)
        if out is None:
            out = np.empty_like(qd)
        kernels.friction_torque(qd, self._inv_v, self._table, out)
        return out

    @property
    def inv_v(self) -> float:
        """1 / sign_velocity_rad_s, or 0 for the exact sign."""
        return self._inv_v

    @property
    def table(self) -> np.ndarray:
        """The parameters as rows (fv1, fv2, fc, fo) × joints, for the compiled kernels."""
        return self._table

    def regressor(self, qd: np.ndarray) -> np.ndarray:
        """Y_f (n × 4n) with f(q̇) = Y_f @ to_vector(); row j has [q̇_j, s_j q̇_j², s_j, 1] in 4j..4j+3."""
        qd = np.asarray(qd, dtype=np.float64).reshape(-1)
        n = qd.size
        s = self.sign(qd)
        y = np.zeros((n, 4 * n))
        j = np.arange(n)
        y[j, 4 * j] = qd
        y[j, 4 * j + 1] = s * qd * qd
        y[j, 4 * j + 2] = s
        y[j, 4 * j + 3] = 1.0
        return y
