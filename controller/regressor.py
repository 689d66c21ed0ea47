"""Standard and base dynamic parameters of the arm, and their regressors (paper §3.1, eqs. 5-6).

Standard parameters (paper eq. 5: 15 per joint), per joint j in model order::

    link_j.(m, mcx, mcy, mcz, Ixx, Ixy, Iyy, Ixz, Iyz, Izz)     pinocchio's order, Iyy before Ixz
                                                              (pinocchio ``Inertia.toDynamicParameters``),
                                                              inertia about the JOINT frame origin
    joint_j.armature                                          reflected rotor inertia, τ += Ia_j·q̈_j
    joint_j.(fv1, fv2, fc, fo)                                friction eq. (4), controller.friction

``standard_regressor`` = [pin.computeJointTorqueRegressor | diag(q̈) | FrictionModel.regressor]
with its columns permuted into the per-joint blocks above, so τ = Y_s(q, q̇, q̈)·π_s exactly.
pinocchio's regressor covers the 10 inertial parameters of each body only (pinocchio docs,
``computeJointTorqueRegressor``: π_i = ``model.inertias[i].toDynamicParameters()``), so the armature
and friction columns are appended here.

Base parameters (paper eq. 6; M. Gautier, "Numerical calculation of the base inertial parameters of
robots", J. Robotic Systems 8(4):485-506, 1991): :func:`compute_base_parameters` stacks Y_s over
random (q, q̇, q̈) samples, normalises every column to unit norm, and finds the numerical rank r with
a column-pivoted QR. Columns are then taken as independent in a fixed PREFERENCE order (friction,
armature, then the inertial parameters, proximal link first) whenever their component outside the
span of the already chosen ones exceeds the same tolerance (an unpivoted QR in that order); the
count must equal the pivoted-QR rank. With W = [W1 W2] (independent, dependent) and W2 = W1·β
(β = R1⁻¹R2 from the QR of [W1 W2]), τ = W1·(π1 + β·π2): base parameter i is π1_i + Σ_k β_ik·π2_k.

Rank tolerance. Columns are normalised to unit norm, so |R11| = 1 and the entries are O(1),
computed in double precision by pinocchio's recursions: exact (structural) dependencies show up at
~1e-15. The rank threshold is tol = max(m, n)·eps·|R11|·1e3 (≈ 4e-10 for 300 samples × 6 joints):
the textbook numerical-rank bound max(m, n)·eps·|R11| (as numpy.linalg.matrix_rank) with a factor
1e3 for the round-off accumulated in the recursive regressor; it stays > 5 orders of magnitude away
from both sides of the pivot spectrum (exact dependencies ≤ 2e-15, weakest real pivot 4.9e-6 for
arm6, see ``BaseParameterSet.pivots``), so the rank does not depend on its exact value.

Weak base parameters. The arm6 URDF writes its right angles as rpy 1.5708 = π/2 − 3.7e-6 rad, so
some groupings that hold exactly for perpendicular axes hold only up to ~4e-6: the numerical rank is
65 (and Y_b·β_b is exact with 65), but one base column (link2.Izz against joint2.armature, which
are separable only through that 3.7e-6 rad tilt of joint 2's axis) has a residual of 4.9e-6 of its
norm after projecting out the preceding ones. No measurement can resolve it (with 2 ‰ torque noise
its estimate would be ±tens of kg·m²), so base parameters whose preference-ordered pivot is below
``weak_tolerance`` (default 1e-4, the relative precision of the URDF's 4-5 digit kinematic data)
are flagged ``weak``: they are NOT estimated but fixed at their nominal value (from the URDF, armature
0), and the neighbouring parameter absorbs the difference (joint2.armature then carries
Ia2 + ΔIzz2, as joint1.armature carries link1.Izz by exact grouping). The identified model remains
exactly τ = Y_b·β_b. Set ``weak_tolerance=0`` to estimate all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import scipy.linalg as sla

from .friction import FrictionModel, friction_sign

__all__ = [
    "INERTIAL_FIELDS",
    "FRICTION_FIELDS",
    "PARAMS_PER_JOINT",
    "RANK_TOLERANCE_FACTOR",
    "DEFAULT_WEAK_TOLERANCE",
    "joint_count",
    "joint_names",
    "link_names",
    "standard_parameter_names",
    "nominal_standard_parameters",
    "friction_sign",
    "standard_regressor",
    "stacked_standard_regressor",
    "BaseParameterSet",
    "compute_base_parameters",
    "pin_model_with_parameters",
]

INERTIAL_FIELDS = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")  # pinocchio order
FRICTION_FIELDS = ("fv1", "fv2", "fc", "fo")
PARAMS_PER_JOINT = len(INERTIAL_FIELDS) + 1 + len(FRICTION_FIELDS)  # 15, paper §3.1
# Offsets inside one joint's block of PARAMS_PER_JOINT standard parameters.
ARMATURE_OFFSET = len(INERTIAL_FIELDS)  # 10
FRICTION_OFFSET = ARMATURE_OFFSET + 1  # 11: fv1, fv2 (12), fc (13), fo (14)
RANK_TOLERANCE_FACTOR = 1e3  # tol = max(m, n)·eps·|R11|·1e3 on unit-norm columns; see module docstring
DEFAULT_WEAK_TOLERANCE = 1e-4  # relative pivot below which a base parameter is fixed at nominal
# Preference for which parameter of a dependent group is kept as the independent one (friction and
# armature first: they are unknown a priori; then inertia terms before first moments and masses, so
# that a child's mass/first moments are grouped into the parent's inertia as in the grouping rules of
# Gautier & Khalil, "Direct calculation of minimum set of inertial parameters of serial robots",
# IEEE Trans. Robotics and Automation 6(3):368-373, 1990).
_INERTIAL_PREFERENCE = ("Izz", "Ixx", "Iyy", "Ixy", "Ixz", "Iyz", "mcx", "mcy", "mcz", "m")


# ----------------------------------------------------------------------------------------------
# names and standard parameters
# ----------------------------------------------------------------------------------------------
def joint_count(pin_model: pin.Model) -> int:
    """n for a fixed-base chain of n 1-DoF joints; ValueError for any other model."""
    n = pin_model.nv
    if pin_model.nq != n or pin_model.njoints != n + 1:
        raise ValueError(
            f"pinocchio model has nq={pin_model.nq}, nv={n}, njoints={pin_model.njoints}: only fixed-base "
            "chains of 1-DoF joints are supported"
        )
    return n


def joint_names(pin_model: pin.Model) -> list[str]:
    """Joint names in model order (pinocchio joints 1..n)."""
    joint_count(pin_model)
    return [str(pin_model.names[j]) for j in range(1, pin_model.njoints)]


def link_names(pin_model: pin.Model) -> list[str]:
    """Name of the (first) body frame carried by each joint, i.e. the URDF child link."""
    n = joint_count(pin_model)
    names: list[str | None] = [None] * n
    for frame in pin_model.frames:
        joint = frame.parentJoint
        if frame.type == pin.FrameType.BODY and 1 <= joint <= n and names[joint - 1] is None:
            names[joint - 1] = str(frame.name)
    return [name if name is not None else f"body{j + 1}" for j, name in enumerate(names)]


def standard_parameter_names(pin_model: pin.Model) -> list[str]:
    """15·n names, e.g. "link3.m", "link3.mcx", ..., "joint3.armature", "joint3.fv1", ... ."""
    out: list[str] = []
    for joint, link in zip(joint_names(pin_model), link_names(pin_model)):
        out += [f"{link}.{f}" for f in INERTIAL_FIELDS]
        out.append(f"{joint}.armature")
        out += [f"{joint}.{f}" for f in FRICTION_FIELDS]
    return out


def nominal_standard_parameters(
    pin_model: pin.Model, armature: np.ndarray | None = None, friction: FrictionModel | None = None
) -> np.ndarray:
    """π_s of a model: inertias of ``pin_model``, armature (default ``pin_model.armature``) and
    friction (default none), in :func:`standard_parameter_names` order."""
    n = joint_count(pin_model)
    armature_values = np.asarray(pin_model.armature if armature is None else armature, dtype=float)
    armature_values = armature_values.reshape(-1)
    friction_values = np.zeros(4 * n) if friction is None else friction.to_vector()
    if armature_values.size != n or friction_values.size != 4 * n:
        raise ValueError(
            f"armature/friction sizes {armature_values.size}/{friction_values.size // 4} "
            f"do not match {n} joints"
        )
    pi = np.empty(PARAMS_PER_JOINT * n)
    for j in range(n):
        block = PARAMS_PER_JOINT * j
        pi[block : block + ARMATURE_OFFSET] = pin_model.inertias[j + 1].toDynamicParameters()
        pi[block + ARMATURE_OFFSET] = armature_values[j]
        pi[block + FRICTION_OFFSET : block + PARAMS_PER_JOINT] = friction_values[4 * j : 4 * j + 4]
    return pi


def _inertia_from_parameters(v: np.ndarray, what: str) -> pin.Inertia:
    if v[0] > 0.0:
        return pin.Inertia.FromDynamicParameters(np.asarray(v, dtype=float))
    if v[0] == 0.0 and not np.any(v[1:4]):
        inertia = np.array([[v[4], v[5], v[7]], [v[5], v[6], v[8]], [v[7], v[8], v[9]]], dtype=float)
        return pin.Inertia(0.0, np.zeros(3), inertia)
    raise ValueError(
        f"{what}.m = {v[0]:g} (first moments {np.asarray(v[1:4]).tolist()}): a pinocchio Inertia needs a "
        "positive mass; the standard parameters are not physical"
    )


def pin_model_with_parameters(pin_model_nominal: pin.Model, pi_s: np.ndarray) -> pin.Model:
    """A copy of ``pin_model_nominal`` with the inertias and armature of the standard parameters
    ``pi_s`` (friction is not part of a pinocchio model)."""
    n = joint_count(pin_model_nominal)
    links = link_names(pin_model_nominal)
    model = pin.Model(pin_model_nominal)
    armature = np.zeros(n)
    for j in range(n):
        block = PARAMS_PER_JOINT * j
        inertial = np.asarray(pi_s[block : block + ARMATURE_OFFSET], dtype=float)
        model.inertias[j + 1] = _inertia_from_parameters(inertial, links[j])
        armature[j] = pi_s[block + ARMATURE_OFFSET]
    model.armature = armature
    return model


# ----------------------------------------------------------------------------------------------
# standard regressor
# ----------------------------------------------------------------------------------------------
def _column_permutation(n: int) -> np.ndarray:
    """perm such that [Y_pin | diag(q̈) | Y_f][:, perm] is in per-joint 15-blocks."""
    perm = np.empty(PARAMS_PER_JOINT * n, dtype=int)
    for j in range(n):
        block = PARAMS_PER_JOINT * j
        perm[block : block + 10] = np.arange(10 * j, 10 * j + 10)
        perm[block + ARMATURE_OFFSET] = 10 * n + j
        perm[block + FRICTION_OFFSET : block + PARAMS_PER_JOINT] = 11 * n + 4 * j + np.arange(4)
    return perm


def standard_regressor(
    pin_model: pin.Model,
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    sign_velocity_rad_s: float = 0.0,
    data: pin.Data | None = None,
) -> np.ndarray:
    """Y_s (n × 15n) with τ = Y_s·π_s (rigid body incl. gravity + armature + friction eq. 4)."""
    n = joint_count(pin_model)
    data = pin_model.createData() if data is None else data
    q, qd, qdd = (np.asarray(x, dtype=float).reshape(n) for x in (q, qd, qdd))
    y = np.empty((n, PARAMS_PER_JOINT * n))
    rigid = pin.computeJointTorqueRegressor(pin_model, data, q, qd, qdd)
    friction = FrictionModel.zeros(n, sign_velocity_rad_s).regressor(qd)
    unordered = np.hstack([rigid, np.diag(qdd), friction])
    y[:] = unordered[:, _column_permutation(n)]
    return y


def stacked_standard_regressor(
    pin_model: pin.Model,
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    sign_velocity_rad_s: float = 0.0,
    sign_qd: np.ndarray | None = None,
    columns: np.ndarray | None = None,
    data: pin.Data | None = None,
) -> np.ndarray:
    """Stacked Y_s for N samples (arrays N × n): rows k·n + j (sample-major), (N·n) × 15n.

    ``sign_qd`` (N × n) optionally gives the sign used in the friction columns (e.g. from the
    measured velocity) instead of sign(qd); ``columns`` selects a subset of standard columns.
    """
    n = joint_count(pin_model)
    q, qd, qdd = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (q, qd, qdd))
    samples = q.shape[0]
    if q.shape != (samples, n) or qd.shape != (samples, n) or qdd.shape != (samples, n):
        raise ValueError(f"q, qd, qdd must be N × {n}; got {q.shape}, {qd.shape}, {qdd.shape}")
    data = pin_model.createData() if data is None else data
    rigid = np.empty((samples, n, 10 * n))
    for k in range(samples):
        rigid[k] = pin.computeJointTorqueRegressor(pin_model, data, q[k], qd[k], qdd[k])
    W = np.zeros((samples, n, PARAMS_PER_JOINT * n))
    inertial_columns = np.array([PARAMS_PER_JOINT * j + i for j in range(n) for i in range(10)])
    W[:, :, inertial_columns] = rigid
    sign = friction_sign(qd, sign_velocity_rad_s) if sign_qd is None else np.asarray(sign_qd, dtype=float)
    joints = np.arange(n)
    block = PARAMS_PER_JOINT * joints
    W[:, joints, block + ARMATURE_OFFSET] = qdd
    W[:, joints, block + FRICTION_OFFSET] = qd
    W[:, joints, block + FRICTION_OFFSET + 1] = sign * qd * qd
    W[:, joints, block + FRICTION_OFFSET + 2] = sign
    W[:, joints, block + FRICTION_OFFSET + 3] = 1.0
    stacked = W.reshape(samples * n, PARAMS_PER_JOINT * n)
    return stacked if columns is None else stacked[:, columns]


# ----------------------------------------------------------------------------------------------
# base parameters
# ----------------------------------------------------------------------------------------------
@dataclass
class BaseParameterSet:
    """Structural base parameter set of a model (Gautier's numerical method).

    ``independent[i]`` is the standard column kept for base parameter i (base parameters are in
    standard order); base value β_b = π_s[independent] + beta @ π_s[dependent]; base regressor =
    Y_s[:, independent]. ``unidentifiable`` lists standard parameters whose column is identically
    zero (no effect at all). ``residuals[i]`` is the relative norm of column ``independent[i]``
    outside the span of the columns chosen before it (preference order); ``weak[i]`` marks
    residuals below ``weak_tolerance`` (fixed at nominal in estimation, module docstring).
    """

    standard_names: list[str]
    independent: np.ndarray
    dependent: np.ndarray
    beta: np.ndarray  # r × (s − r)
    tolerance: float  # relative rank tolerance used
    pivots: np.ndarray  # |R_ii| of the pivoted QR of the normalised stacked regressor (descending)
    residuals: np.ndarray  # per base parameter, preference-ordered pivot
    weak: np.ndarray  # bool per base parameter
    weak_tolerance: float
    unidentifiable: list[str]
    sign_velocity_rad_s: float = 0.0
    n_joints: int = 0

    @property
    def rank(self) -> int:
        return int(self.independent.size)

    @property
    def base_parameter_count(self) -> int:
        return self.rank

    @property
    def estimated(self) -> np.ndarray:
        """Indices (into the base parameters) that are estimated from data (not weak)."""
        return np.flatnonzero(~self.weak)

    @property
    def names(self) -> list[str]:
        """Name of each base parameter = name of its independent standard parameter."""
        return [self.standard_names[i] for i in self.independent]

    def combination(self, i: int) -> dict[str, float]:
        """Standard parameters (name → coefficient) that base parameter i stands for."""
        out = {self.standard_names[self.independent[i]]: 1.0}
        for k, coefficient in zip(self.dependent, self.beta[i]):
            if coefficient != 0.0:
                out[self.standard_names[k]] = float(coefficient)
        return out

    def combination_string(self, i: int) -> str:
        """E.g. "link2.Ixx - link2.Iyy + 0.078078*link3.m"."""
        parts = []
        for k, (name, c) in enumerate(self.combination(i).items()):
            if k == 0:
                parts.append(name)
            elif abs(c - 1.0) < 1e-9:
                parts.append(f"+ {name}")
            elif abs(c + 1.0) < 1e-9:
                parts.append(f"- {name}")
            else:
                parts.append(f"{'+' if c > 0 else '-'} {abs(c):.6g}*{name}")
        return " ".join(parts)

    def combination_strings(self) -> list[str]:
        return [self.combination_string(i) for i in range(self.rank)]

    def base_values(self, pi_standard: np.ndarray) -> np.ndarray:
        pi = np.asarray(pi_standard, dtype=float)
        return pi[self.independent] + self.beta @ pi[self.dependent]

    def standard_from_base(self, beta_b: np.ndarray, pi_nominal: np.ndarray) -> np.ndarray:
        """Full π_s: dependent parameters from ``pi_nominal``, independent ones π1 = β_b − β·π2."""
        pi = np.array(pi_nominal, dtype=float, copy=True)
        pi[self.independent] = np.asarray(beta_b, dtype=float) - self.beta @ pi[self.dependent]
        return pi


def _random_states(n: int, n_samples: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (
        rng.uniform(-np.pi, np.pi, (n_samples, n)),
        rng.normal(size=(n_samples, n)),
        rng.normal(size=(n_samples, n)),
    )


def _preference_order(n: int) -> list[int]:
    """Standard columns in the order they are tried as independent (module docstring)."""
    order: list[int] = []
    for j in range(n):
        order += [PARAMS_PER_JOINT * j + FRICTION_OFFSET + i for i in range(4)]
    order += [PARAMS_PER_JOINT * j + ARMATURE_OFFSET for j in range(n)]
    for j in range(n):
        order += [PARAMS_PER_JOINT * j + INERTIAL_FIELDS.index(f) for f in _INERTIAL_PREFERENCE]
    return order


def compute_base_parameters(
    pin_model: pin.Model,
    n_samples: int = 300,
    seed: int = 0,
    sign_velocity_rad_s: float = 0.0,
    rank_tolerance: float | None = None,
    weak_tolerance: float = DEFAULT_WEAK_TOLERANCE,
) -> BaseParameterSet:
    """Base parameter set from a regressor stacked over ``n_samples`` random states.

    q ~ U(−π, π) (structure does not depend on joint limits), q̇, q̈ ~ N(0, 1); exact sign unless
    ``sign_velocity_rad_s`` > 0. ``rank_tolerance`` (relative to unit-norm columns) defaults to
    max(m, n)·eps·1e3 (module docstring).
    """
    n = joint_count(pin_model)
    W = stacked_standard_regressor(pin_model, *_random_states(n, n_samples, seed), sign_velocity_rad_s)
    names = standard_parameter_names(pin_model)
    column_count = W.shape[1]
    norms = np.linalg.norm(W, axis=0)
    zero = norms <= 1e-12 * norms.max()
    nonzero = np.flatnonzero(~zero)
    W_unit = W[:, nonzero] / norms[nonzero]
    _, R, _ = sla.qr(W_unit, mode="economic", pivoting=True)
    pivots = np.abs(np.diag(R))
    if rank_tolerance is None:
        tol = max(W_unit.shape) * np.finfo(float).eps * RANK_TOLERANCE_FACTOR
    else:
        tol = float(rank_tolerance)
    rank = int(np.sum(pivots > tol * pivots[0]))

    # independent columns in preference order: an unpivoted QR (modified Gram-Schmidt with
    # re-orthogonalisation) that accepts a column when its residual exceeds the same tolerance
    unit_index = {int(c): i for i, c in enumerate(nonzero)}
    basis = np.zeros((W_unit.shape[0], 0))
    chosen: dict[int, float] = {}  # standard column -> its residual norm
    for column in _preference_order(n):
        if column not in unit_index:
            continue
        v = W_unit[:, unit_index[column]].copy()
        for _ in range(2):
            v -= basis @ (basis.T @ v)
        residual = float(np.linalg.norm(v))
        if residual > tol * pivots[0]:
            chosen[column] = residual
            basis = np.column_stack([basis, v / residual])
    if len(chosen) != rank:
        raise RuntimeError(
            f"base parameters: preference-ordered selection found {len(chosen)} independent columns but "
            f"the pivoted QR rank is {rank} (tolerance {tol:g}); the tolerance sits inside the pivot "
            f"spectrum {np.array2string(pivots, precision=2)}"
        )
    independent = np.array(sorted(chosen))  # base parameters in standard order
    residuals = np.array([chosen[c] for c in independent])
    dependent = np.array([c for c in range(column_count) if c not in chosen], dtype=int)
    # β from the QR of [W1 W2] (unscaled β = D1⁻¹ β_s D2)
    W1 = W[:, independent] / norms[independent]
    dependent_norms = np.where(zero[dependent], 1.0, norms[dependent])
    W2 = W[:, dependent] / dependent_norms
    Q1, R1 = np.linalg.qr(W1)
    beta_scaled = sla.solve_triangular(R1, Q1.T @ W2)
    beta_scaled[:, zero[dependent]] = 0.0
    beta_scaled[np.abs(beta_scaled) < 1e-9] = 0.0  # round-off of exact dependencies (≤ 1e-11 here)
    beta = beta_scaled / norms[independent][:, None] * dependent_norms[None, :]
    misfit = np.linalg.norm(W2 - W1 @ beta_scaled, axis=0)
    if misfit.size and misfit.max() > 1e3 * tol:
        worst = names[dependent[int(np.argmax(misfit))]]
        raise RuntimeError(
            f"base parameters: dependent column {worst} is not reproduced (residual {misfit.max():.3g})"
        )
    return BaseParameterSet(
        standard_names=names,
        independent=independent,
        dependent=dependent,
        beta=beta,
        tolerance=tol,
        pivots=pivots,
        residuals=residuals,
        weak=residuals < weak_tolerance,
        weak_tolerance=float(weak_tolerance),
        unidentifiable=[names[i] for i in np.flatnonzero(zero)],
        sign_velocity_rad_s=float(sign_velocity_rad_s),
        n_joints=n,
    )
