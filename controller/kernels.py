"""The control laws' per-cycle arithmetic, compiled with numba.

Six joints of elementwise arithmetic done as numpy calls cost about forty ufunc dispatches per
cycle (0.3-1.5 µs each on the 2-core VM), several times pinocchio's own crba + rnea. Here a law's
step is one compiled call after pinocchio's two. The results are the same bits as the numpy code
they replace: the same IEEE operations in the same order per element (the comments give each
expression's grouping), no fastmath (no fused multiply-add, no reassociation), with two
exceptions that round differently in the last bit: tanh is glibc's (numpy's SIMD tanh differs from
it in about a quarter of all inputs) and M a is summed in joint order (OpenBLAS's dgemv orders and
fuses its sums its own way). Either, kept as a numpy or BLAS call, costs as much as pinocchio's
crba on six joints.

Signatures are explicit, so the kernels compile when this module is imported (once per machine:
``cache=True`` keeps the machine code in ``__pycache__``), never inside a real-time cycle.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = [
    "STDO_ROWS",
    "NDO_ROWS",
    "stdo_update",
    "ndo_update",
    "feedback_accel",
    "nominal_torque",
    "stdo_torque",
    "ndo_torque",
    "pid_torque",
    "friction_sign",
    "friction_torque",
    "solve_spd",
    "solve_square",
    "damped_least_squares",
]

_V = "float64[::1]"
_M = "float64[:, ::1]"


def _kernel(signature: str):
    """An eagerly compiled, cached kernel (see the module doc)."""
    return nb.njit(signature, cache=True, nogil=True, error_model="numpy")


# a per-joint helper, compiled into the kernels that call it
_inline = nb.njit(cache=True, nogil=True, error_model="numpy", inline="always")

# Rows of the super-twisting observer's constant table (SuperTwistingObserver._gains).
STDO_ROWS = ("neg_h", "c", "a2_4", "a_2", "inv_h")
# Rows of the nonlinear disturbance observer's (NonlinearDisturbanceObserver._gains).
NDO_ROWS = ("alpha", "c_prev", "c_now", "c_u", "ld")


@_inline
def _stdo_joint(qd, u, w, d, g):
    """One joint of the implicit super-twisting step (observers.py gives the derivation):
    returns (ŵ⁺, d̂⁺); ``g`` the joint's column of the STDO_ROWS table."""
    neg_h, c, a2_4, a_2, inv_h = g[0], g[1], g[2], g[3], g[4]
    b = (u + d) * neg_h + qd - w  # b = y − x − h (u + z)
    s = np.sign(b)
    m = abs(b) - c
    if m < 0.0:  # max(|b| − c, 0); a NaN stays NaN, as with np.maximum
        m = 0.0
    r = m / (np.sqrt(m + a2_4) + a_2)
    w_new = qd - r * r * s  # x⁺ = y − sign(b) r²
    d_new = (b - m * s) * inv_h + d  # z⁺ = z + clip(b, −c, c)/h
    return w_new, d_new


@_kernel(f"void({_V}, {_V}, {_V}, {_V}, {_M}, {_V}, {_V})")
def stdo_update(qd, u, w_hat, d_hat, gains, w_out, d_out):
    """Super-twisting observer step for every joint: (ŵ, d̂) → (w_out, d_out); gains rows STDO_ROWS."""
    for i in range(qd.shape[0]):
        w_out[i], d_out[i] = _stdo_joint(qd[i], u[i], w_hat[i], d_hat[i], gains[:, i])


@_inline
def _ndo_joint(qd, u, z, qd_prev, g):
    """One joint of the first-order NDO step (observers.py): returns (z⁺, d̂⁺); ``g`` the joint's
    column of the NDO_ROWS table."""
    alpha, c_prev, c_now, c_u, ld = g[0], g[1], g[2], g[3], g[4]
    z_new = z * alpha + c_prev * qd_prev + c_now * qd + c_u * u
    return z_new, ld * qd + z_new


@_kernel(f"void({_V}, {_V}, {_V}, {_V}, {_M}, {_V}, {_V})")
def ndo_update(qd, u, z, qd_prev, gains, z_out, d_out):
    """NDO step for every joint: z⁺ = ((α z + c_prev q̇_prev) + c_now q̇) + c_u u, d̂ = Ld q̇ + z⁺;
    gains rows NDO_ROWS."""
    for i in range(qd.shape[0]):
        z_out[i], d_out[i] = _ndo_joint(qd[i], u[i], z[i], qd_prev[i], gains[:, i])


@_inline
def _feedback_joint(q, qd, q_d, qd_d, qdd_d, d_hat, kq, kv):
    """a = ((kq (q_d − q) + kv (q̇_d − q̇)) + q̈_d) − d̂ [rad/s²] (eqs. 21, 23)."""
    return (q_d - q) * kq + (qd_d - qd) * kv + qdd_d - d_hat


@_kernel(f"void({_V}, {_V}, {_V}, {_V}, {_V}, {_V}, {_V}, {_V}, {_V})")
def feedback_accel(q, qd, q_d, qd_d, qdd_d, d_hat, kq, kv, a_out):
    """The feedback acceleration per joint into ``a_out`` (before the observers are warm)."""
    for i in range(q.shape[0]):
        a_out[i] = _feedback_joint(q[i], qd[i], q_d[i], qd_d[i], qdd_d[i], d_hat[i], kq[i], kv[i])


@_inline
def _sign(qd, inv_v):
    """sign(q̇) of the friction model: tanh(q̇/v) when smoothed (inv_v = 1/v > 0), else exact."""
    return np.tanh(qd * inv_v) if inv_v else np.sign(qd)


@_inline
def _friction_joint(qd, inv_v, fv1, fv2, fc, fo):
    """f = ((q̇² fv2 + fc) s + fv1 q̇) + fo, s = sign(q̇) or its tanh (friction.py, eq. 4)."""
    return ((qd * qd * fv2 + fc) * _sign(qd, inv_v) + fv1 * qd) + fo


@_kernel(f"void({_V}, float64, {_V})")
def friction_sign(qd, inv_v, out):
    """The friction model's sign term per element into ``out``."""
    for i in range(qd.shape[0]):
        out[i] = _sign(qd[i], inv_v)


@_kernel(f"void({_V}, float64, {_M}, {_V})")
def friction_torque(qd, inv_v, friction, out):
    """f(q̇) per joint into ``out``; ``friction`` rows (fv1, fv2, fc, fo)."""
    for i in range(qd.shape[0]):
        out[i] = _friction_joint(qd[i], inv_v, friction[0, i], friction[1, i], friction[2, i], friction[3, i])


@_inline
def _nominal_torque(m, a, n_hat, qd, inv_v, friction, tau):
    """τ = M a + n̂ into ``tau``, with n̂ += f(q̇) first (n̂ is rnea's C q̇ + G, completed in place)
    and M made symmetric first (its strict lower triangle copied from the upper one, which CRBA
    fills). M a is summed in joint order, which rounds differently from BLAS's dgemv."""
    n = a.shape[0]
    for i in range(n):
        n_hat[i] += _friction_joint(
            qd[i], inv_v, friction[0, i], friction[1, i], friction[2, i], friction[3, i]
        )
        for j in range(i):
            m[i, j] = m[j, i]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += m[i, j] * a[j]
        tau[i] = acc + n_hat[i]


@_kernel(f"void({_M}, {_V}, {_V}, {_V}, float64, {_M}, {_V})")
def nominal_torque(m, a, n_hat, qd, inv_v, friction, tau):
    """τ = M a + n̂ (``_nominal_torque``), the law's acceleration command given."""
    _nominal_torque(m, a, n_hat, qd, inv_v, friction, tau)


# A law's step after pinocchio's crba and rnea, in one compiled call each: its observer's update with
# the command of step k − delay, this step's acceleration command a written over it, and
# τ = M a + n̂ (one call, not two: a call's dispatch costs more than its arithmetic, and grows with
# its number of array arguments, about 60 ns each — hence one buffer per law).
#
# Rows of a law's buffer (laws.py: one (LAW_ROWS + delay, n) float64 array per law): its state,
# its constants, then the ring of its last acceleration commands (``row`` = COMMANDS + k mod delay).
D_HAT = 0  # d̂ [rad/s²] (IDC: 0)
OBSERVER = 1  # 2 rows of state: STDO ŵ, –; NDO z, q̇_prev; IDC ∫e, –
GAINS = 3  # 7 rows: the observer's (STDO_ROWS or NDO_ROWS) + the law's feedback (kq, kv or kp, kd); IDC (h, kp, ki, kd)
FRICTION = 10  # 4 rows: the model's friction (fv1, fv2, fc, fo), taken when the law is made
COMMANDS = 14  # the last `delay` acceleration commands a [rad/s²] (IDC: one row, its a)
LAW_ROWS = COMMANDS
_STEP = f"void({_V}, {_V}, {_V}, {_V}, {_V}, {_M}, int64, {_M}, {_V}, float64, {_V})"


@_kernel(_STEP)
def stdo_torque(q, qd, q_d, qd_d, qdd_d, law, row, m, n_hat, inv_v, tau):
    """PPC+STDO's step (eq. 21), in place on ``law``: the observer's update (ŵ, d̂) with the command
    in ``row``, the new command over it, τ = M a + n̂ with the friction at q̇_d into ``tau``."""
    for i in range(q.shape[0]):
        law[OBSERVER, i], law[D_HAT, i] = _stdo_joint(
            qd[i], law[row, i], law[OBSERVER, i], law[D_HAT, i], law[GAINS : GAINS + 5, i]
        )
        law[row, i] = _feedback_joint(
            q[i], qd[i], q_d[i], qd_d[i], qdd_d[i], law[D_HAT, i], law[GAINS + 5, i], law[GAINS + 6, i]
        )
    _nominal_torque(m, law[row], n_hat, qd_d, inv_v, law[FRICTION : FRICTION + 4], tau)


@_kernel(_STEP)
def ndo_torque(q, qd, q_d, qd_d, qdd_d, law, row, m, n_hat, inv_v, tau):
    """IDC+NDO's step (eq. 23), in place on ``law``: the NDO's update (z, q̇_prev, d̂) with the
    command in ``row``, the new command over it, τ with the friction at q̇ into ``tau``."""
    for i in range(q.shape[0]):
        law[OBSERVER, i], law[D_HAT, i] = _ndo_joint(
            qd[i], law[row, i], law[OBSERVER, i], law[OBSERVER + 1, i], law[GAINS : GAINS + 5, i]
        )
        law[OBSERVER + 1, i] = qd[i]
        law[row, i] = _feedback_joint(
            q[i], qd[i], q_d[i], qd_d[i], qdd_d[i], law[D_HAT, i], law[GAINS + 5, i], law[GAINS + 6, i]
        )
    _nominal_torque(m, law[row], n_hat, qd, inv_v, law[FRICTION : FRICTION + 4], tau)


@_kernel(_STEP)
def pid_torque(q, qd, q_d, qd_d, qdd_d, law, row, m, n_hat, inv_v, tau):
    """IDC's step (eq. 22), in place on ``law``: I += h e; a = ((kp e + ki I) + kd ė) + q̈_d into
    ``row``; τ with the friction at q̇ into ``tau``."""
    for i in range(q.shape[0]):
        e = q_d[i] - q[i]
        law[OBSERVER, i] = law[GAINS, i] * e + law[OBSERVER, i]
        law[row, i] = (
            law[GAINS + 1, i] * e
            + law[GAINS + 2, i] * law[OBSERVER, i]
            + (qd_d[i] - qd[i]) * law[GAINS + 3, i]
        ) + qdd_d[i]
    _nominal_torque(m, law[row], n_hat, qd, inv_v, law[FRICTION : FRICTION + 4], tau)


@_kernel(f"boolean({_M}, {_V}, {_V}, {_M}, {_V})")
def solve_spd(m, tau, n_hat, work, a_out):
    """a = M⁻¹ (τ − n̂) for a symmetric positive definite M, by Cholesky (M = L Lᵀ, L into
    ``work``'s lower triangle) and two triangular solves, in joint order. False if M is not
    positive definite (a pivot ≤ 0 or not finite): ``a_out`` is then not the solution."""
    n = a_out.shape[0]
    for j in range(n):
        pivot = m[j, j]
        for k in range(j):
            pivot -= work[j, k] * work[j, k]
        if not pivot > 0.0:
            return False
        ljj = np.sqrt(pivot)
        work[j, j] = ljj
        for i in range(j + 1, n):
            acc = m[i, j]
            for k in range(j):
                acc -= work[i, k] * work[j, k]
            work[i, j] = acc / ljj
    for i in range(n):  # L y = τ − n̂
        acc = tau[i] - n_hat[i]
        for k in range(i):
            acc -= work[i, k] * a_out[k]
        a_out[i] = acc / work[i, i]
    for i in range(n - 1, -1, -1):  # Lᵀ a = y
        acc = a_out[i]
        for k in range(i + 1, n):
            acc -= work[k, i] * a_out[k]
        a_out[i] = acc / work[i, i]
    return True


# -- the reference's inverse kinematics (controller/trajectory.py) --------------------------------
# Offline, but its bits matter: the lockstep runs that follow are deterministic, and the reference
# is their input. LAPACK's dgesv and BLAS's dgemm go through OpenBLAS, whose kernels (chosen by the
# CPU) block and order their sums differently: the same curve came out differing in the last bits
# on an Intel and an AMD machine, and every run after it with them. These loops sum in index order.
_A = "float64[:, :]"  # pinocchio's Jacobians: any layout


@_kernel(f"float64[::1]({_A}, float64[:])")
def solve_square(a, b):
    """x = A⁻¹ b by Gaussian elimination with partial pivoting (the first largest pivot). Raises
    ZeroDivisionError if A is singular (a zero or non-finite pivot)."""
    n = b.shape[0]
    work = np.empty((n, n))
    x = np.empty(n)
    for i in range(n):
        x[i] = b[i]
        for j in range(n):
            work[i, j] = a[i, j]
    for k in range(n):
        p = k
        best = abs(work[k, k])
        for i in range(k + 1, n):
            if abs(work[i, k]) > best:
                best = abs(work[i, k])
                p = i
        if not (best > 0.0 and best < np.inf):
            raise ZeroDivisionError("singular matrix")
        if p != k:
            for j in range(n):
                work[k, j], work[p, j] = work[p, j], work[k, j]
            x[k], x[p] = x[p], x[k]
        for i in range(k + 1, n):
            f = work[i, k] / work[k, k]
            for j in range(k + 1, n):
                work[i, j] -= f * work[k, j]
            x[i] -= f * x[k]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for j in range(i + 1, n):
            acc -= work[i, j] * x[j]
        x[i] = acc / work[i, i]
    return x


@_kernel(f"float64[::1]({_A}, float64[:], float64)")
def damped_least_squares(j, e, lam):
    """dq = Jᵀ (J Jᵀ + λ I)⁻¹ e."""
    rows, cols = j.shape
    gram = np.empty((rows, rows))
    for r in range(rows):
        for s in range(rows):
            acc = 0.0
            for c in range(cols):
                acc += j[r, c] * j[s, c]
            gram[r, s] = acc + lam if r == s else acc
    y = solve_square(gram, e)
    dq = np.empty(cols)
    for c in range(cols):
        acc = 0.0
        for r in range(rows):
            acc += j[r, c] * y[r]
        dq[c] = acc
    return dq
