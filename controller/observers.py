"""Disturbance observers in the acceleration domain (paper §3.2 and eq. 24).

Plant seen by both observers, per joint (vector form, n joints):

    q̈ = u_nom + d,        u_nom = M̂(q)⁻¹ (τ − n̂)          [rad/s²]

where n̂ are exactly the nominal terms the control law adds to its torque (otherwise the difference
between the two sets of terms is counted twice or not at all) and d is the lumped disturbance (model
error, payload, unmodelled friction...). The laws subtract M̂(q)·d̂, so a positive d̂ means "the arm
accelerates more than commanded" (the paper's sign: q̈ = u + F + d with d̂ entering the law as −d̂;
one flipped sign makes the observer positive feedback).

Timing convention of ``update(qd_measured, u_nom)``: ``qd_measured`` is the velocity sampled now
(t_k), ``u_nom`` the commanded acceleration that was held over the period that ended now
[t_k − h, t_k]. After the call ``d_hat`` estimates d over that period.

``update`` replaces the arrays it exposes (``d_hat``, ``w_hat``, ``z``), never writes them in place,
so a caller may keep a reference as a snapshot. A law (laws.py) runs its observer in place instead,
on rows of its own buffer, in the compiled call of its step (kernels.py): the law's ``d_hat`` is
valid until its next step.
"""

from __future__ import annotations

import math

import numpy as np

from hilbase.errors import ConfigError

from . import kernels

__all__ = ["SuperTwistingObserver", "NonlinearDisturbanceObserver"]


def _positive_vector(name: str, value, n: int) -> np.ndarray:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, arr[0])
    if arr.size != n:
        raise ConfigError(f"{name} has {arr.size} entries, the arm has {n} joints")
    bad = ~(np.isfinite(arr) & (arr > 0.0))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ConfigError(f"{name}[{i}] = {arr[i]} must be finite and > 0")
    return arr


def _period(period_s: float) -> float:
    h = float(period_s)
    if not (math.isfinite(h) and h > 0.0):
        raise ConfigError(f"period_s = {period_s} must be finite and > 0")
    return h


class SuperTwistingObserver:
    r"""Super-twisting disturbance observer (STDO, paper eq. 9), implicit-Euler discretisation.

    Continuous time, per joint, with σ = ŵ − q̇ (estimate minus measurement):

        ŵ' = u_nom + d̂ − κ1 |σ|^½ sign(σ)
        d̂' =       − κ2 sign(σ)                  κ1 = 1.5 √L,  κ2 = 1.1 L   (Levant's constants)

    which is eq. (9) with x2 − x̂2 = −σ. L [rad/s³] bounds |ḋ|. The error dynamics are Levant's
    first-order robust exact differentiator; κ1, κ2 are his simulation-validated constants (Levant,
    Automatica 34(3), 1998), not a Lyapunov guarantee (the algebraic sufficient condition there needs
    κ1 ≥ 9.2√L at κ2 = 1.1 L).

    Why implicit: explicit Euler evaluates sign(σ_k) at the old state; in sliding mode σ_k flips
    every step and d̂ jumps by ±h·κ2 (= 0.11 rad/s² at L = 100, h = 1 ms) each period — numerical
    chattering that goes straight into the torque. Backward Euler with the set-valued sign
    (Acary & Brogliato 2010) lands exactly on σ = 0 when the step allows it, so d̂ is chattering-free.

    Implicit step (h = period, y = q̇ measured now, u = u_nom held over the last period,
    x = ŵ, z = d̂, s ∈ Sign(σ⁺) = {sign σ⁺} or [−1, 1] if σ⁺ = 0):

        z⁺ = z − h κ2 s
        x⁺ = x + h (u + z⁺ − κ1 |σ⁺|^½ s),       σ⁺ = x⁺ − y

    Eliminating x⁺, z⁺ with b = y − x − h(u + z), a = h κ1, c = h² κ2:

        σ⁺ + a |σ⁺|^½ s + c s = −b

    The left side is a monotone set-valued map of σ⁺ whose value at σ⁺ = 0 is the interval
    [−c, c], so the solution is unique:
      |b| ≤ c : σ⁺ = 0, s = −b/c         →  z⁺ = z + b/h,        x⁺ = y
      |b| > c : sign σ⁺ = −sign b, r = |σ⁺|^½ solves r² + a r − (|b| − c) = 0,
                r = 2(|b| − c) / (a + √(a² + 4(|b| − c)))   (cancellation-free root)
                                        →  z⁺ = z + sign(b) h κ2, x⁺ = y − sign(b) r²
    Both cases are z⁺ = z + clip(b, −c, c)/h and x⁺ = y − sign(b) r² with
    r computed from m = max(|b| − c, 0) — branch-free and vectorised here.

    Consequences worth knowing: d̂ never moves more than h·κ2 per step (slew limit κ2); in sliding
    (x = y at the previous step) d̂⁺ = (y − y_prev)/h − u, the exact mean disturbance over the last
    period, i.e. a half-period lag: |error| ≤ max|ḋ|·h/2. Velocity noise larger than c = h²κ2
    (1.1e-4 rad/s at L = 100) keeps the observer out of exact sliding; d̂ then moves by ≤ h·κ2
    per step, so the noise reaching d̂ is bounded by the slew limit, not amplified by 1/h.

    Args:
        n: number of joints.
        period_s: sampling period h [s].
        lipschitz: L per joint (scalar broadcast) [rad/s³].
    """

    def __init__(self, n: int, period_s: float, lipschitz) -> None:
        self.n = int(n)
        self.h = _period(period_s)
        self.lipschitz = _positive_vector("lipschitz", lipschitz, self.n)
        self.kappa1 = 1.5 * np.sqrt(self.lipschitz)
        self.kappa2 = 1.1 * self.lipschitz
        a = self.h * self.kappa1
        self._a_2 = 0.5 * a  # a/2
        self._a2_4 = 0.25 * a * a  # a²/4
        self._c = self.h * self.h * self.kappa2
        self._neg_h = np.full(self.n, -self.h)
        self._inv_h = np.full(self.n, 1.0 / self.h)
        # the step's constants, one row each, in the order kernels.STDO_ROWS names them
        self._gains = np.stack([self._neg_h, self._c, self._a2_4, self._a_2, self._inv_h])
        self.w_hat = np.zeros(self.n)  # velocity estimate ŵ [rad/s]
        self.d_hat = np.zeros(self.n)  # disturbance estimate d̂ [rad/s²]

    def reset(self, qd: np.ndarray, d_hat: np.ndarray | None = None) -> None:
        """Start at ŵ = q̇ (σ = 0) and d̂ = 0 (or the given estimate)."""
        self.w_hat = np.array(qd, dtype=np.float64).reshape(self.n)
        self.d_hat = np.zeros(self.n) if d_hat is None else np.array(d_hat, dtype=np.float64).reshape(self.n)

    def update(self, qd_measured: np.ndarray, u_nom: np.ndarray) -> np.ndarray:
        """Advance one period; returns the new d̂ [rad/s²] (also in ``self.d_hat``).

        Per joint, with b = y − x − h (u + z), m = max(|b| − c, 0), r = m / (a/2 + √(a²/4 + m)):
        x⁺ = y − sign(b) r², z⁺ = z + clip(b, −c, c)/h (kernels.stdo_update)."""
        w_hat, d_hat = np.empty(self.n), np.empty(self.n)
        kernels.stdo_update(qd_measured, u_nom, self.w_hat, self.d_hat, self._gains, w_hat, d_hat)
        self.w_hat, self.d_hat = w_hat, d_hat
        return d_hat


class NonlinearDisturbanceObserver:
    r"""First-order nonlinear disturbance observer (Chen et al. 2000) in the acceleration domain.

    Continuous time, per joint:  d̂' = Ld (d − d̂) with d = q̈ − u_nom, a first-order low-pass of the
    true lumped disturbance with bandwidth Ld [rad/s]. It is realised without q̈ through the
    auxiliary state z:

        d̂ = z + Ld q̇,      ż = −Ld z − Ld (u_nom + Ld q̇)

    Why not the paper's eq. (24) as printed: d̂' = Ld (x2 − p), ṗ = u + F + d̂ gives
    (x2 − p)' = d − d̂, hence d̂'' + Ld d̂ = Ld d — an undamped oscillator (poles ±j√Ld, a
    double-integrator-like loop) that rings forever at √Ld rad/s instead of converging. The Chen form
    above is the standard, exponentially convergent first-order NDO (error pole −Ld).

    Discretisation (exact for a disturbance constant over each period, "step-invariant"): over one
    period u_nom is held and ∫q̈ dt = q̇_k − q̇_{k−1}, so the mean disturbance is
    d̄ = (q̇_k − q̇_{k−1})/h − u and the exact solution of d̂' = Ld(d̄ − d̂) is

        d̂_k = α d̂_{k−1} + (1 − α) d̄,       α = exp(−Ld h).

    In the z variable (what is stored): z_k = α z_{k−1} + (α Ld − β) q̇_{k−1} + (β − Ld) q̇_k − (1 − α) u,
    β = (1 − α)/h, d̂_k = z_k + Ld q̇_k. Unlike a ZOH of the z-equation with q̇ held, it has unit DC gain
    (no bias on a constant disturbance). Sinusoid d = A sin ωt: error amplitude A ω/√(ω² + Ld²).

    Args:
        n: number of joints.
        period_s: sampling period h [s].
        ld: observer bandwidth Ld per joint (scalar broadcast) [rad/s].
    """

    def __init__(self, n: int, period_s: float, ld) -> None:
        self.n = int(n)
        self.h = _period(period_s)
        self.ld = _positive_vector("ld", ld, self.n)
        alpha = np.exp(-self.ld * self.h)
        beta = (1.0 - alpha) / self.h
        self._alpha = alpha
        self._c_prev = alpha * self.ld - beta  # on q̇_{k−1}
        self._c_now = beta - self.ld  # on q̇_k
        self._c_u = -(1.0 - alpha)  # on u_nom
        self._gains = np.stack([alpha, self._c_prev, self._c_now, self._c_u, self.ld])  # kernels.ndo_update
        self.z = np.zeros(self.n)
        self._qd_prev = np.zeros(self.n)
        self.d_hat = np.zeros(self.n)

    def reset(self, qd: np.ndarray, d_hat: np.ndarray | None = None) -> None:
        """Start at d̂ = 0 (or the given estimate) with q̇ as the previous sample."""
        self._qd_prev = np.array(qd, dtype=np.float64).reshape(self.n)
        self.d_hat = np.zeros(self.n) if d_hat is None else np.array(d_hat, dtype=np.float64).reshape(self.n)
        self.z = self.d_hat - self.ld * self._qd_prev

    def update(self, qd_measured: np.ndarray, u_nom: np.ndarray) -> np.ndarray:
        """Advance one period; returns the new d̂ [rad/s²] (also in ``self.d_hat``)."""
        z, d_hat = np.empty(self.n), np.empty(self.n)
        kernels.ndo_update(qd_measured, u_nom, self.z, self._qd_prev, self._gains, z, d_hat)
        self.z, self.d_hat, self._qd_prev = z, d_hat, qd_measured.copy()
        return d_hat
