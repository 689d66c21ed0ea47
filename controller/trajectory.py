"""Motion profile of the paper's task (its Fig. 4): a 3D Cartesian curve mapped to joint space by IK.

Everything is computed offline by :func:`build_reference`; the control loop only indexes arrays
through :meth:`Reference.sample`.

Reference = three segments on one time grid t_k = k*h (h = control period):

1. Approach: jerk-limited, time-synchronised rest-to-rest move from ``home_q_rad`` to the curve's
   start pose q_c(0), computed with a ruckig offline ``Trajectory`` under the approach limits
   (duration discretised to a multiple of h, so it ends exactly on a sample).
2. Settle: hold q_c(0) at rest for ``settle_s`` (the curve begins on the first sample at or after
   approach + settle_s; that index is ``curve_start_index``).
3. Curve, in the base frame, tool orientation held fixed::

       p(s) = c + ( a_x sin(s),  a_y sin(2 s),  a_z cos(s) )          s in [0, 2*pi*laps]
       R(s) = R_0 = flange orientation at home_q_rad (= orientation at the curve start)

   c = ``center_m``, (a_x, a_y, a_z) = ``amplitude_m``. The x-y projection is a figure-eight
   (Lissajous 1:2), x-z an ellipse; the curve is closed and non-planar. It starts (and ends) at
   p(0) = c + (0, 0, a_z).

   Time scaling s(tau) = 2*pi*laps*sigma(tau), tau = time since curve start: the parameter speed
   ds/dtau ramps from 0 to omega = 2*pi/period over ``ramp_s`` (R) with the quintic smootherstep
   w(u) = 10u^3 - 15u^4 + 6u^5, u = tau/R, stays at omega, and ramps down symmetrically:

       ds/dtau = omega * w(tau/R)                  0 <= tau <= R
               = omega                             R <= tau <= T - R
               = omega * w((T - tau)/R)            T - R <= tau <= T,     T = laps*period + R

   so sdot, sddot and the jerk of s are continuous, s starts/ends at rest with zero acceleration
   and zero jerk, every cruise lap takes exactly ``period_s``, and s(T) = 2*pi*laps.

IK (pinocchio): Newton on the 6-D pose error e = log6(oMf^-1 * oMd) (LOCAL frame, LOCAL Jacobian),
damped least squares with step limiting for the first (large) solve from home_q_rad, then per
sample warm-started with the second-order prediction q + h qd + h^2/2 qdd (typically one Newton
step), converged to |p_err| <= 1e-10 m and |rot_err| <= 1e-10 rad. Velocities/accelerations are
analytic: qd = J^-1 (pdot, 0), qdd = J^-1 ((pddot, 0) - Jdot qd), J in LOCAL_WORLD_ALIGNED, Jdot qd
the frame's classical acceleration at (q, qd, 0).

Checks (ValueError): IK non-convergence (sample, residual), smallest singular value of the 6x6
frame Jacobian below ``SINGULAR_VALUE_MIN`` (sample, value), URDF position limits and velocity
limits (joint name, value, limit).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import time
import zipfile
from collections.abc import Generator
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from ruckig import DurationDiscretization, InputParameter, Result, Ruckig, Trajectory

from controller import kernels
from hilbase.errors import ConfigError
from hilbase.urdf import build_pinocchio_model

#: Threshold on the smallest singular value of the 6x6 flange Jacobian (mixed units: the columns
#: are [m/rad; rad/rad]). arm6 at home has 0.19; below 0.02 the joint rates needed for a few cm/s
#: grow beyond ~1 rad/s per cm/s and the IK solution branch becomes ill-defined.
SINGULAR_VALUE_MIN = 0.02
#: IK convergence tolerances (position in m, orientation in rad).
IK_TOL_POS_M = 1e-10
IK_TOL_ROT_RAD = 1e-10
#: Newton iterations allowed per curve sample (warm-started: 1-2 are used).
IK_MAX_ITER_TRACK = 15
#: Iterations allowed for the initial solve from home_q_rad.
IK_MAX_ITER_INITIAL = 500

_TRAJECTORY_KEYS = (
    "home_q_rad",
    "center_m",
    "amplitude_m",
    "period_s",
    "laps",
    "ramp_s",
    "approach_max_velocity_rad_s",
    "approach_max_acceleration_rad_s2",
    "approach_max_jerk_rad_s3",
    "settle_s",
)


@dataclass
class Reference:
    """Precomputed joint reference, one row per control cycle."""

    t_s: np.ndarray  # (N,)
    q_rad: np.ndarray  # (N, n)
    qd_rad_s: np.ndarray  # (N, n)
    qdd_rad_s2: np.ndarray  # (N, n)
    curve_start_index: int  # first sample of the Cartesian curve
    position_m: np.ndarray  # (N, 3) desired flange position (FK during approach/settle)
    period_s: float
    n_joints: int
    curve_end_index: int = -1  # last sample of the curve (== N - 1); the arm then rests there
    approach_end_index: int = 0  # first sample of the settle hold (approach finished, at rest)
    info: dict = field(default_factory=dict)  # diagnostics (wall time, maxima, IK stats)

    @property
    def n_samples(self) -> int:
        return self.t_s.shape[0]

    def sample(self, k: int):
        """(q, qd, qdd) views for cycle k; clamped to [0, N-1] (final pose held at rest)."""
        last = self.t_s.shape[0] - 1
        if k > last:
            k = last
        elif k < 0:
            k = 0
        return self.q_rad[k], self.qd_rad_s[k], self.qdd_rad_s2[k]


# ------------------------------------------------------------------------------------------------
# Curve and time scaling (vectorised, analytic)


def _smootherstep(u):
    """w(u) = 10u^3 - 15u^4 + 6u^5 and its derivatives w', w'' and integral W (W(1) = 1/2)."""
    u2 = u * u
    u3 = u2 * u
    w = u3 * (10.0 - 15.0 * u + 6.0 * u2)
    dw = 30.0 * u2 * (1.0 - u) ** 2
    W = u2 * u2 * (2.5 - 3.0 * u + u2)  # integral_0^u w
    return w, dw, W


def curve_parameter(tau, period_s: float, laps: float, ramp_s: float):
    """s, ds/dtau, d2s/dtau2 for tau (array, seconds since curve start); clamped outside [0, T]."""
    tau = np.asarray(tau, dtype=float)
    omega = 2.0 * math.pi / period_s
    R = ramp_s
    T = laps * period_s + R
    s_total = 2.0 * math.pi * laps
    tau = np.clip(tau, 0.0, T)
    s = np.empty_like(tau)
    sd = np.empty_like(tau)
    sdd = np.empty_like(tau)
    if R > 0.0:
        up = tau < R
        down = tau > T - R
    else:
        up = np.zeros(tau.shape, bool)
        down = np.zeros(tau.shape, bool)
    mid = ~(up | down)
    # cruise: s = omega*(tau - R/2)
    s[mid] = omega * (tau[mid] - 0.5 * R)
    sd[mid] = omega
    sdd[mid] = 0.0
    if R > 0.0:
        u = tau[up] / R
        w, dw, W = _smootherstep(u)
        s[up] = omega * R * W
        sd[up] = omega * w
        sdd[up] = omega * dw / R
        u = (T - tau[down]) / R
        w, dw, W = _smootherstep(u)
        s[down] = s_total - omega * R * W
        sd[down] = omega * w
        sdd[down] = -omega * dw / R
    return s, sd, sdd


def curve_point(s, center_m, amplitude_m):
    """p(s), dp/ds, d2p/ds2 for s (array): c + (ax sin s, ay sin 2s, az cos s)."""
    s = np.asarray(s, dtype=float)
    c = np.asarray(center_m, dtype=float)
    ax, ay, az = (float(v) for v in amplitude_m)
    ss, cs = np.sin(s), np.cos(s)
    s2, c2 = np.sin(2.0 * s), np.cos(2.0 * s)
    p = np.stack([c[0] + ax * ss, c[1] + ay * s2, c[2] + az * cs], axis=-1)
    dp = np.stack([ax * cs, 2.0 * ay * c2, -az * ss], axis=-1)
    ddp = np.stack([-ax * ss, -4.0 * ay * s2, -az * cs], axis=-1)
    return p, dp, ddp


def curve_cartesian(tau, table: dict):
    """Desired flange position, velocity, acceleration (world frame) at curve time tau."""
    s, sd, sdd = curve_parameter(tau, float(table["period_s"]), float(table["laps"]), float(table["ramp_s"]))
    p, dp, ddp = curve_point(s, table["center_m"], table["amplitude_m"])
    v = dp * sd[..., None]
    a = ddp * (sd * sd)[..., None] + dp * sdd[..., None]
    return p, v, a


def curve_duration_s(table: dict) -> float:
    return float(table["laps"]) * float(table["period_s"]) + float(table["ramp_s"])


# ------------------------------------------------------------------------------------------------
# Validation


def _validate_table(table: dict, n: int) -> None:
    missing = [k for k in _TRAJECTORY_KEYS if k not in table]
    if missing:
        raise ConfigError(f"[trajectory] is missing keys: {missing}")
    for key in ("home_q_rad",):
        if len(table[key]) != n:
            raise ConfigError(f"[trajectory].{key} has {len(table[key])} entries, the arm has {n} joints")
    for key in ("center_m", "amplitude_m"):
        if len(table[key]) != 3:
            raise ConfigError(f"[trajectory].{key} must have 3 entries, got {len(table[key])}")
    for key in (
        "period_s",
        "laps",
        "approach_max_velocity_rad_s",
        "approach_max_acceleration_rad_s2",
        "approach_max_jerk_rad_s3",
    ):
        vals = np.atleast_1d(np.asarray(table[key], dtype=float))
        if not np.all(vals > 0.0) or not np.all(np.isfinite(vals)):
            raise ConfigError(f"[trajectory].{key} must be positive and finite, got {table[key]!r}")
        if vals.size not in (1, n):
            raise ConfigError(f"[trajectory].{key} must be a scalar or have {n} entries")
    for key in ("ramp_s", "settle_s"):
        v = float(table[key])
        if not (v >= 0.0 and math.isfinite(v)):
            raise ConfigError(f"[trajectory].{key} must be >= 0, got {v!r}")
    if float(table["laps"]) * float(table["period_s"]) < float(table["ramp_s"]):
        raise ConfigError(
            f"[trajectory]: laps*period_s = {float(table['laps']) * float(table['period_s'])} s "
            f"must be >= ramp_s = {float(table['ramp_s'])} s"
        )


def _per_joint(value, n: int) -> list[float]:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    return [float(x) for x in arr]


def check_limits(
    model: pin.Model, q: np.ndarray, qd: np.ndarray, t_s: np.ndarray | None = None, where: str = "reference"
) -> None:
    """Raise ValueError naming the joint, value and limit if q or qd leaves the URDF limits."""
    names = [model.names[j] for j in range(1, model.njoints)]
    lo, hi, vmax = model.lowerPositionLimit, model.upperPositionLimit, model.velocityLimit

    def when(k):
        return f" at t = {t_s[k]:.4f} s (sample {k})" if t_s is not None else f" at sample {k}"

    for j in range(model.nq):
        k = int(np.argmin(q[:, j]))
        if q[k, j] < lo[j]:
            raise ConfigError(
                f"{where}: joint {names[j]} position {q[k, j]:.6f} rad is below its "
                f"lower limit {lo[j]:.6f} rad{when(k)}"
            )
        k = int(np.argmax(q[:, j]))
        if q[k, j] > hi[j]:
            raise ConfigError(
                f"{where}: joint {names[j]} position {q[k, j]:.6f} rad is above its "
                f"upper limit {hi[j]:.6f} rad{when(k)}"
            )
        k = int(np.argmax(np.abs(qd[:, j])))
        if vmax[j] > 0.0 and abs(qd[k, j]) > vmax[j]:
            raise ConfigError(
                f"{where}: joint {names[j]} velocity {qd[k, j]:.6f} rad/s exceeds its "
                f"limit {vmax[j]:.6f} rad/s{when(k)}"
            )


# ------------------------------------------------------------------------------------------------
# Inverse kinematics


class _Kin:
    def __init__(self, model: pin.Model, frame_id: int):
        self.model = model
        self.data = model.createData()
        self.fid = frame_id

    def pose_and_jac(self, q, ref=pin.LOCAL):
        pin.computeJointJacobians(self.model, self.data, q)
        oMf = pin.updateFramePlacement(self.model, self.data, self.fid)
        J = pin.getFrameJacobian(self.model, self.data, self.fid, ref)
        return oMf, J

    @staticmethod
    def residual(oMf: pin.SE3, oMd: pin.SE3):
        e = pin.log6(oMf.actInv(oMd)).vector  # LOCAL twist taking oMf to oMd
        pos = math.hypot(*(oMd.translation - oMf.translation))  # not BLAS's dot: any CPU's bits
        rot = math.hypot(*e[3:])
        return e, pos, rot


def _solve_initial(kin: _Kin, oMd: pin.SE3, q_seed: np.ndarray) -> np.ndarray:
    """Damped least squares from a far seed (step-limited), then pure Newton to full precision."""
    q = q_seed.copy()
    pos = rot = math.inf
    for _ in range(IK_MAX_ITER_INITIAL):
        oMf, J = kin.pose_and_jac(q)
        e, pos, rot = kin.residual(oMf, oMd)
        if pos <= IK_TOL_POS_M and rot <= IK_TOL_ROT_RAD:
            return q
        err = math.hypot(*e)
        lam = 1e-6 if err < 1e-3 else 1e-2 * min(err, 1.0)
        dq = kernels.damped_least_squares(J, e, lam)
        step = float(np.max(np.abs(dq)))
        if step > 0.2:
            dq *= 0.2 / step
        q = pin.integrate(kin.model, q, dq)
    raise ConfigError(
        f"IK did not converge for the curve start pose p = {oMd.translation.tolist()} m "
        f"(residual {pos:.3e} m, {rot:.3e} rad after {IK_MAX_ITER_INITIAL} iterations): "
        "the curve start is likely outside the workspace"
    )


def _track(kin: _Kin, oMd: pin.SE3, q_guess: np.ndarray, k: int, tau: float):
    """Newton from a warm start; returns q and the LOCAL_WORLD_ALIGNED Jacobian at q."""
    q = q_guess
    pos = rot = math.inf
    for it in range(IK_MAX_ITER_TRACK + 1):
        oMf, J = kin.pose_and_jac(q)
        e, pos, rot = kin.residual(oMf, oMd)
        if pos <= IK_TOL_POS_M and rot <= IK_TOL_ROT_RAD:
            Jw = pin.getFrameJacobian(kin.model, kin.data, kin.fid, pin.LOCAL_WORLD_ALIGNED)
            return q, Jw, it
        if it == IK_MAX_ITER_TRACK:
            break
        smin = np.linalg.svd(J, compute_uv=False)[-1]
        if smin < SINGULAR_VALUE_MIN:
            raise ConfigError(
                f"curve passes near a singularity at curve sample {k} (tau = {tau:.4f} s, "
                f"p = {np.round(oMd.translation, 6).tolist()} m): smallest singular value of the "
                f"flange Jacobian {smin:.4g} < {SINGULAR_VALUE_MIN} (workspace boundary or wrist "
                "singularity)"
            )
        dq = kernels.solve_square(J, e)
        if float(np.max(np.abs(dq))) > 0.5:  # a warm-started step this large means we are lost
            break
        q = pin.integrate(kin.model, q, dq)
    raise ConfigError(
        f"IK did not converge at curve sample {k} (tau = {tau:.4f} s, "
        f"p = {np.round(oMd.translation, 6).tolist()} m): residual {pos:.3e} m, {rot:.3e} rad "
        "(the curve probably leaves the workspace)"
    )


# ------------------------------------------------------------------------------------------------
# Approach (ruckig)


def _approach(q_home, q_target, table: dict, h: float, n: int):
    return run_steps(_approach_steps(q_home, q_target, table, h, n))


def run_steps(steps: Generator[None, None, Any]) -> Any:
    """Run a computation made of steps (a generator that yields between them) to its end; its
    return value."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


# What a step of a steppable computation does before it yields: a few hundred µs each on the 2-core
# VM with mlockall (fresh pages are faulted in at once): ruckig's samples cost 3 µs each, a copied
# row of the reference 0.05 µs.
APPROACH_SAMPLES_PER_STEP = 100
ROWS_PER_STEP = 2000


def _approach_steps(q_home, q_target, table: dict, h: float, n: int):
    inp = InputParameter(n)
    inp.current_position = list(map(float, q_home))
    inp.current_velocity = [0.0] * n
    inp.current_acceleration = [0.0] * n
    inp.target_position = list(map(float, q_target))
    inp.target_velocity = [0.0] * n
    inp.target_acceleration = [0.0] * n
    inp.max_velocity = _per_joint(table["approach_max_velocity_rad_s"], n)
    inp.max_acceleration = _per_joint(table["approach_max_acceleration_rad_s2"], n)
    inp.max_jerk = _per_joint(table["approach_max_jerk_rad_s3"], n)
    inp.duration_discretization = DurationDiscretization.Discrete
    traj = Trajectory(n)
    res = Ruckig(n, h).calculate(inp, traj)
    if res not in (Result.Working, Result.Finished):
        raise ConfigError(f"ruckig could not compute the approach move: {res}")
    yield
    n_steps = int(round(traj.duration / h))
    if abs(n_steps * h - traj.duration) > 1e-9:  # fall back: extend to the next sample
        n_steps = int(math.ceil(traj.duration / h - 1e-9))
    q = np.empty((n_steps + 1, n))
    qd = np.empty_like(q)
    qdd = np.empty_like(q)
    for k in range(n_steps):
        p, v, a = traj.at_time(k * h)
        q[k], qd[k], qdd[k] = p, v, a
        if k % APPROACH_SAMPLES_PER_STEP == APPROACH_SAMPLES_PER_STEP - 1:
            yield
    q[n_steps], qd[n_steps], qdd[n_steps] = q_target, 0.0, 0.0  # exactly at rest on target
    return q, qd, qdd, float(traj.duration)


# ------------------------------------------------------------------------------------------------


def reference_cache_dir() -> Path | None:
    """Where computed references are kept: ``HIL_CACHE_DIR`` (empty: no cache), else
    ``$XDG_CACHE_HOME/hil/references`` or ``~/.cache/hil/references``. Worth it: the IK of one lap
    of the paper's curve takes 6-12 s here, longer than a lockstep run of it."""
    chosen = os.environ.get("HIL_CACHE_DIR")
    if chosen is not None:
        return Path(chosen) if chosen else None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hil" / "references"


_REFERENCE_ARRAYS = ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2", "position_m")
_REFERENCE_INTS = ("curve_start_index", "n_joints", "curve_end_index", "approach_end_index")


def _reference_key(urdf_path, flange_frame: str, table: dict, period_s: float) -> str:
    """Everything the reference depends on: the URDF's bytes, the inputs, this module's and the
    URDF loader's source, and the versions of the libraries that compute it."""
    from hilbase import urdf as urdf_module

    digest = hashlib.sha256(b"hil reference v1\0")
    for source in (Path(__file__), Path(kernels.__file__), Path(urdf_module.__file__)):
        digest.update(source.read_bytes())
    try:
        digest.update(Path(urdf_path).read_bytes())
    except OSError:
        digest.update(str(urdf_path).encode())
    versions = [metadata.version(name) for name in ("numpy", "pin", "ruckig")]
    inputs = [str(flange_frame), table, repr(float(period_s)), versions]
    digest.update(json.dumps(inputs, sort_keys=True, default=repr).encode())
    return digest.hexdigest()


def _load_cached(path: Path) -> Reference | None:
    try:
        with np.load(path, allow_pickle=False) as stored:
            fields: dict[str, Any] = {name: np.ascontiguousarray(stored[name]) for name in _REFERENCE_ARRAYS}
            fields.update({name: int(stored[name]) for name in _REFERENCE_INTS})
            fields["period_s"] = float(stored["period_s"])
            info = json.loads(str(stored["info_json"]))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None  # absent or unreadable (torn, older layout): computed again
    for name in info.pop("_array_keys", []):
        info[name] = np.asarray(info[name])
    info["cache"] = "hit"
    return Reference(info=info, **fields)


def _store_cached(path: Path, reference: Reference) -> None:
    info = dict(reference.info)
    array_keys = [name for name, value in info.items() if isinstance(value, np.ndarray)]
    info.update({name: info[name].tolist() for name in array_keys}, _array_keys=array_keys)
    info.pop("cache", None)
    fields = {name: getattr(reference, name) for name in _REFERENCE_ARRAYS + _REFERENCE_INTS}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as handle:
            np.savez(handle, period_s=reference.period_s, info_json=json.dumps(info), **fields)
        os.replace(handle.name, path)  # whole or not at all, also with concurrent sweep workers
    except OSError:
        pass  # a read-only or full cache directory costs time, not correctness


def build_reference(urdf_path, flange_frame: str, table: dict, period_s: float) -> Reference:
    """Precompute the full reference (approach + settle + curve) at the control period.

    ``table`` is the ``[trajectory]`` TOML table; ``period_s`` the control cycle (s). A reference
    computed before from the same inputs and code is read back from the cache, bit for bit
    (``info["cache"]`` says "hit", "miss" or "off").
    """
    cache_dir = reference_cache_dir()
    if cache_dir is None:
        reference = _compute_reference(urdf_path, flange_frame, table, period_s)
        reference.info["cache"] = "off"
        return reference
    path = cache_dir / f"{_reference_key(urdf_path, flange_frame, table, period_s)}.npz"
    cached = _load_cached(path)
    if cached is not None:
        return cached
    reference = _compute_reference(urdf_path, flange_frame, table, period_s)
    _store_cached(path, reference)
    reference.info["cache"] = "miss"
    return reference


def _compute_reference(urdf_path, flange_frame: str, table: dict, period_s: float) -> Reference:
    t_wall = time.perf_counter()
    h = float(period_s)
    if not (h > 0.0 and math.isfinite(h)):
        raise ConfigError(f"control period must be positive, got {period_s!r}")
    model = build_pinocchio_model(urdf_path)
    n = model.nq
    if model.nv != n:
        raise ConfigError("only arms with nq == nv (revolute/prismatic joints) are supported")
    if not model.existFrame(flange_frame):
        raise ConfigError(f"frame {flange_frame!r} not found in {urdf_path}")
    fid = model.getFrameId(flange_frame)
    _validate_table(table, n)
    kin = _Kin(model, fid)

    q_home = np.asarray(table["home_q_rad"], dtype=float)
    check_limits(model, q_home[None, :], np.zeros((1, n)), where="home_q_rad")

    # Cartesian curve on the grid (analytic).
    T_curve = curve_duration_s(table)
    n_curve = int(math.ceil(T_curve / h - 1e-9)) + 1  # samples tau = 0 .. >= T
    tau = np.arange(n_curve) * h
    p_d, v_d, a_d = curve_cartesian(tau, table)

    # Orientation: the flange orientation at home (held along the whole curve).
    oMhome, _ = kin.pose_and_jac(q_home)
    R0 = oMhome.rotation.copy()

    # Curve start pose, IK seeded at home so the branch is the one near home.
    q_c0 = _solve_initial(kin, pin.SE3(R0, p_d[0].copy()), q_home)

    # Track the curve.
    qc = np.empty((n_curve, n))
    qdc = np.empty((n_curve, n))
    qddc = np.empty((n_curve, n))
    zeros = np.zeros(n)
    ref_lwa = pin.LOCAL_WORLD_ALIGNED
    xd = np.zeros(6)
    xdd = np.zeros(6)
    q_guess = q_c0
    smin_min = math.inf
    iters = 0
    model_, data_ = kin.model, kin.data
    for k in range(n_curve):
        q, Jw, it = _track(kin, pin.SE3(R0, p_d[k]), q_guess, k, tau[k])
        iters += it
        smin = np.linalg.svd(Jw, compute_uv=False)[-1]
        if smin < SINGULAR_VALUE_MIN:
            raise ConfigError(
                f"curve passes near a singularity at curve sample {k} (tau = {tau[k]:.4f} s, "
                f"p = {np.round(p_d[k], 6).tolist()} m): smallest singular value of the flange "
                f"Jacobian {smin:.4g} < {SINGULAR_VALUE_MIN}"
            )
        smin_min = min(smin_min, smin)
        xd[:3] = v_d[k]
        qd = kernels.solve_square(Jw, xd)
        pin.forwardKinematics(model_, data_, q, qd, zeros)
        drift = pin.getFrameClassicalAcceleration(model_, data_, fid, ref_lwa).vector
        xdd[:3] = a_d[k]
        qdd = kernels.solve_square(Jw, xdd - drift)
        qc[k], qdc[k], qddc[k] = q, qd, qdd
        q_guess = q + h * qd + (0.5 * h * h) * qdd
    # The curve starts and ends at rest by construction; remove round-off exactly.
    qdc[0] = qddc[0] = 0.0
    qdc[-1] = qddc[-1] = 0.0
    qc[0] = q_c0

    # Approach and settle.
    qa, qda, qdda, T_app = _approach(q_home, q_c0, table, h, n)
    n_app = qa.shape[0] - 1  # index where the hold begins
    k_curve = max(n_app, int(math.ceil((n_app * h + float(table["settle_s"])) / h - 1e-9)))
    n_hold = k_curve - n_app  # hold samples incl. approach end
    N = k_curve + n_curve

    q_all = np.empty((N, n))
    qd_all = np.zeros((N, n))
    qdd_all = np.zeros((N, n))
    q_all[:n_app] = qa[:n_app]
    qd_all[:n_app] = qda[:n_app]
    qdd_all[:n_app] = qdda[:n_app]
    q_all[n_app:k_curve] = q_c0
    q_all[k_curve:] = qc
    qd_all[k_curve:] = qdc
    qdd_all[k_curve:] = qddc
    t_s = np.arange(N) * h

    check_limits(model, q_all, qd_all, t_s)

    # Flange position for plots: FK before the curve, the desired curve afterwards.
    pos = np.empty((N, 3))
    for k in range(k_curve):
        pin.framesForwardKinematics(model_, data_, q_all[k])
        pos[k] = data_.oMf[fid].translation
    pos[k_curve:] = p_d

    wall = time.perf_counter() - t_wall
    info = {
        "build_wall_time_s": wall,
        "approach_duration_s": T_app,
        "curve_duration_s": T_curve,
        "settle_samples": n_hold,
        "curve_newton_iterations_mean": iters / n_curve,
        "min_singular_value": smin_min,
        "max_abs_qd_rad_s": np.max(np.abs(qd_all), axis=0),
        "max_abs_qdd_rad_s2": np.max(np.abs(qdd_all), axis=0),
        "orientation": R0,
    }
    return Reference(
        t_s=np.ascontiguousarray(t_s),
        q_rad=np.ascontiguousarray(q_all),
        qd_rad_s=np.ascontiguousarray(qd_all),
        qdd_rad_s2=np.ascontiguousarray(qdd_all),
        curve_start_index=int(k_curve),
        position_m=np.ascontiguousarray(pos),
        period_s=h,
        n_joints=n,
        curve_end_index=N - 1,
        approach_end_index=int(n_app),
        info=info,
    )


# ------------------------------------------------------------------------------------------------
# After a fault reset mid-run


def rerun_reference(reference: Reference, q_from, table: dict) -> Reference:
    """The reference a run resumes on after a fault reset: from the measured pose ``q_from`` (at
    rest: the drives were stopped and braked) a ruckig approach to the curve's start pose under the
    approach limits of ``table`` ([trajectory]), the settle hold of the original, and the whole
    curve again; its sample 0 is the first cycle after the re-enable (see :class:`ShiftedReference`).

    Run again from its start rather than joined where it stopped: the tracking errors of the rerun
    curve are then those of a whole curve, comparable with an undisturbed run's."""
    return run_steps(rerun_reference_steps(reference, q_from, table))


def rerun_reference_steps(reference: Reference, q_from, table: dict) -> Generator[None, None, Reference]:
    """:func:`rerun_reference` in steps of a few hundred µs (:func:`run_steps`): about 6 ms in all
    for the default scenario, which a master of drives synchronised on SYNC0 computes between its
    cycles (a sync error after two events without a frame)."""
    h, n = reference.period_s, reference.n_joints
    start = reference.curve_start_index
    q_c0 = reference.q_rad[start]
    qa, qda, qdda, t_app = yield from _approach_steps(np.asarray(q_from, dtype=float), q_c0, table, h, n)
    n_app = qa.shape[0] - 1
    k_curve = n_app + (start - reference.approach_end_index)  # the original's settle samples
    n_total = k_curve + (reference.n_samples - start)
    arrays = []
    for columns in (n, n, n, 3):
        arrays.append(np.empty((n_total, columns)))
        yield
    q_all, qd_all, qdd_all, position = arrays
    q_all[:n_app], qd_all[:n_app], qdd_all[:n_app] = qa[:n_app], qda[:n_app], qdda[:n_app]
    q_all[n_app:k_curve] = q_c0
    qd_all[n_app:k_curve] = qdd_all[n_app:k_curve] = 0.0
    position[:n_app] = np.nan  # no FK for the re-approach (plots only)
    position[n_app:k_curve] = reference.position_m[start]
    for row in range(k_curve, n_total, ROWS_PER_STEP):  # the whole curve again
        rows = slice(row, min(row + ROWS_PER_STEP, n_total))
        source = slice(start + rows.start - k_curve, start + rows.stop - k_curve)
        q_all[rows], qd_all[rows], qdd_all[rows] = (
            reference.q_rad[source],
            reference.qd_rad_s[source],
            reference.qdd_rad_s2[source],
        )
        position[rows] = reference.position_m[source]
        yield
    return Reference(
        t_s=np.arange(n_total) * h,
        q_rad=q_all,
        qd_rad_s=qd_all,
        qdd_rad_s2=qdd_all,
        curve_start_index=k_curve,
        position_m=position,
        period_s=h,
        n_joints=n,
        curve_end_index=n_total - 1,
        approach_end_index=n_app,
        info={"approach_duration_s": t_app},
    )


@dataclass
class ShiftedReference:
    """``base`` on the loop's grid from tick ``offset`` on: sample(k) = base.sample(k − offset);
    its indices (curve start and end) are grid ticks, as a run's log counts them."""

    base: Reference
    offset: int

    def __post_init__(self) -> None:
        self.t_s = np.arange(self.offset + self.base.n_samples) * self.base.period_s
        self.curve_start_index = self.offset + self.base.curve_start_index
        self.curve_end_index = self.offset + self.base.curve_end_index
        self.approach_end_index = self.offset + self.base.approach_end_index
        self.period_s, self.n_joints = self.base.period_s, self.base.n_joints

    @property
    def n_samples(self) -> int:
        return self.t_s.shape[0]

    def sample(self, k: int):
        return self.base.sample(k - self.offset)
