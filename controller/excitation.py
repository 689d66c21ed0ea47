"""Excitation trajectories for identification: Swevers' finite Fourier series, optimised for the
condition number of the base regressor (J. Swevers, C. Ganseman, D. B. Tükel, J. De Schutter,
H. Van Brussel, "Optimal robot excitation and identification", IEEE Trans. Robotics and Automation
13(5):730-740, 1997).

Per joint i, with ω_f = 2π·f_base and H harmonics::

    q_i(t)   = q_i0 + Σ_{l=1..H} [ a_il/(ω_f l)·sin(ω_f l t) − b_il/(ω_f l)·cos(ω_f l t) ]
    q̇_i(t)   =        Σ_l       [ a_il·cos(ω_f l t)         + b_il·sin(ω_f l t) ]
    q̈_i(t)   =        Σ_l ω_f l·[ −a_il·sin(ω_f l t)        + b_il·cos(ω_f l t) ]

Start and end at rest. The series is periodic with T_f = 1/f_base and the trajectory lasts an
integer number of periods, so it suffices to impose, per joint, the two LINEAR conditions

    q̇_i(0) = Σ_l a_il = 0,        q̈_i(0) = ω_f Σ_l l·b_il = 0,

which then also hold at every multiple of T_f. They are enforced exactly by construction in the
optimiser (a_i1 = −Σ_{l≥2} a_il, b_i1 = −Σ_{l≥2} l·b_il; no window, so the spectrum stays that of
the H harmonics) and checked by :class:`FourierExcitation`. The trajectory starts and ends at
q(0) = q0 − Σ_l b_il/(ω_f l) (the lead's approach move must bring the arm there); outside
[0, duration] :meth:`FourierExcitation.sample` holds that pose at rest. The jerk at the ends is not
zero (it is ω_f² Σ l² a_il · −1 … ): drives see a bounded step in q⃛ only.

Optimisation (:func:`optimise_excitation`). Free variables per joint: a_i2..a_iH, b_i2..b_iH (shape)
and one offset variable p_i. Each candidate is mapped to a FEASIBLE trajectory: the shape is
scaled per joint by the largest factor that keeps the excursion, max|q̇| and max|q̈| (evaluated on a
fine grid, 1000 points per period) within the limits, i.e. one limit is always active (largest
signal-to-noise), and q0 is placed inside the remaining slack of the position range by
q0 = lo + (hi − lo)·sigmoid(p_i). The cost is log cond(W_b) of the stacked base regressor
(inertial + armature + friction columns that are estimated, :mod:`controller.regressor`) on a
coarse grid of ``cost_samples`` points over one period. A few random starts are evaluated, the best
ones refined with L-BFGS-B (finite-difference gradient; a refinement stops when the best cond has
improved by < 0.1 % over ``stall_iterations`` iterations — cond is a min-max of singular values, so
its minimum sits on a kink where L-BFGS line searches stall), within a budget of cost evaluations
(the same result however fast the machine, for the same BLAS kernels) and, if given, of wall-clock
time (a result that then depends on the machine's speed: meta["stopped_by"] == "time").
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
from scipy import optimize

from .blas import single_threaded_blas
from .regressor import (
    BaseParameterSet,
    compute_base_parameters,
    joint_names,
    stacked_standard_regressor,
)

__all__ = ["ExcitationLimits", "FourierExcitation", "optimise_excitation", "excitation_condition_number"]

_REST_TOL = 1e-9  # relative, for the rest conditions
_FINE_POINTS_PER_PERIOD = 1000


def _vec(x, n: int, name: str) -> np.ndarray:
    a = np.array(x, dtype=float, copy=True).reshape(-1)
    if a.size == 1 and n > 1:
        a = np.full(n, float(a[0]))
    if a.shape != (n,):
        raise ValueError(f"{name} has {a.size} entries, expected {n}")
    return a


@dataclass
class ExcitationLimits:
    """Joint limits the excitation must respect (arrays of length n): positions [rad], |q̇| [rad/s],
    |q̈| [rad/s²]. Pass URDF limits already shrunk by a margin (or use :meth:`from_pin_model`)."""

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray

    def __post_init__(self) -> None:
        n = np.asarray(self.q_min).size
        self.q_min = _vec(self.q_min, n, "q_min")
        self.q_max = _vec(self.q_max, n, "q_max")
        self.qd_max = _vec(self.qd_max, n, "qd_max")
        self.qdd_max = _vec(self.qdd_max, n, "qdd_max")
        bad = np.flatnonzero(~(self.q_max > self.q_min))
        if bad.size:
            raise ValueError(f"ExcitationLimits: q_max <= q_min for joint index {bad.tolist()}")
        for nm in ("qd_max", "qdd_max"):
            v = getattr(self, nm)
            if not np.all(np.isfinite(v) & (v > 0)):
                raise ValueError(f"ExcitationLimits.{nm} = {v.tolist()} must be finite and > 0")

    @property
    def n(self) -> int:
        return self.q_min.size

    @classmethod
    def from_pin_model(
        cls,
        pin_model: pin.Model,
        qdd_max: float | np.ndarray,
        position_margin_rad: float = 0.1,
        velocity_fraction: float = 0.8,
    ) -> ExcitationLimits:
        """URDF position limits shrunk by ``position_margin_rad`` at both ends, velocity limits × fraction."""
        lo = np.asarray(pin_model.lowerPositionLimit, dtype=float) + position_margin_rad
        hi = np.asarray(pin_model.upperPositionLimit, dtype=float) - position_margin_rad
        vmax = np.asarray(pin_model.velocityLimit, dtype=float) * velocity_fraction
        return cls(lo, hi, vmax, _vec(qdd_max, pin_model.nv, "qdd_max"))


@dataclass
class FourierExcitation:
    """Finite Fourier series excitation (module docstring). a, b: n × H; q0: n."""

    a: np.ndarray
    b: np.ndarray
    q0: np.ndarray
    base_frequency_hz: float
    periods: int = 1
    joint_names: list[str] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.a = np.atleast_2d(np.array(self.a, dtype=float))
        self.b = np.atleast_2d(np.array(self.b, dtype=float))
        n, H = self.a.shape
        self.q0 = _vec(self.q0, n, "q0")
        if self.b.shape != (n, H):
            raise ValueError(f"FourierExcitation: a {self.a.shape} and b {self.b.shape} differ")
        if not (self.base_frequency_hz > 0):
            raise ValueError(f"FourierExcitation.base_frequency_hz = {self.base_frequency_hz} must be > 0")
        if int(self.periods) != self.periods or self.periods < 1:
            raise ValueError(f"FourierExcitation.periods = {self.periods} must be a positive integer")
        self.periods = int(self.periods)
        l = np.arange(1, H + 1)
        scale = np.abs(self.a).sum(axis=1) + np.abs(self.b * l).sum(axis=1) + 1e-300
        va, vb = self.a.sum(axis=1), (self.b * l).sum(axis=1)
        bad = np.flatnonzero((np.abs(va) > _REST_TOL * scale) | (np.abs(vb) > _REST_TOL * scale))
        if bad.size:
            raise ValueError(
                f"FourierExcitation does not start/end at rest for joint index {bad.tolist()}: "
                f"sum_l a_il = {va[bad].tolist()}, sum_l l*b_il = {vb[bad].tolist()} (both must be 0)"
            )

    @property
    def n(self) -> int:
        return self.a.shape[0]

    @property
    def harmonics(self) -> int:
        return self.a.shape[1]

    @property
    def omega(self) -> float:
        return 2.0 * np.pi * self.base_frequency_hz

    @property
    def period_s(self) -> float:
        return 1.0 / self.base_frequency_hz

    @property
    def duration(self) -> float:
        return self.periods * self.period_s

    @property
    def start_position(self) -> np.ndarray:
        """q(0) = q(duration): where the arm must be (at rest) before t = 0."""
        return self.sample(0.0)[0]

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, q̈) at time(s) t: arrays (n,) for scalar t, (len(t), n) otherwise.
        Outside [0, duration] the start pose is held at rest."""
        scalar = np.ndim(t) == 0
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        inside = (tt >= 0.0) & (tt <= self.duration)
        tc = np.where(inside, tt, 0.0)
        w = self.omega
        l = np.arange(1, self.harmonics + 1)
        ph = w * np.outer(tc, l)  # N × H
        s, c = np.sin(ph), np.cos(ph)
        q = self.q0 + s @ (self.a / (w * l)).T - c @ (self.b / (w * l)).T
        qd = c @ self.a.T + s @ self.b.T
        qdd = (-s) @ (self.a * (w * l)).T + c @ (self.b * (w * l)).T
        qd[~inside] = 0.0
        qdd[~inside] = 0.0
        if scalar:
            return q[0], qd[0], qdd[0]
        return q, qd, qdd

    def extremes(self, points_per_period: int = _FINE_POINTS_PER_PERIOD) -> dict[str, np.ndarray]:
        """min/max q, max |q̇|, max |q̈| per joint over one period (fine grid)."""
        t = np.linspace(0.0, self.period_s, points_per_period, endpoint=False)
        q, qd, qdd = self.sample(t)
        return {
            "q_min": q.min(axis=0),
            "q_max": q.max(axis=0),
            "qd_max": np.abs(qd).max(axis=0),
            "qdd_max": np.abs(qdd).max(axis=0),
        }

    def check_limits(self, limits: ExcitationLimits, rtol: float = 1e-6) -> None:
        """Raise ValueError naming the joint and limit if the trajectory leaves ``limits``."""
        e = self.extremes(4 * _FINE_POINTS_PER_PERIOD)
        names = self.joint_names or [f"joint index {j}" for j in range(self.n)]
        bad = []
        for j in range(self.n):
            span = limits.q_max[j] - limits.q_min[j]
            if e["q_min"][j] < limits.q_min[j] - rtol * span:
                bad.append(f"{names[j]}: q_min {e['q_min'][j]:.6g} < {limits.q_min[j]:.6g}")
            if e["q_max"][j] > limits.q_max[j] + rtol * span:
                bad.append(f"{names[j]}: q_max {e['q_max'][j]:.6g} > {limits.q_max[j]:.6g}")
            for k in ("qd_max", "qdd_max"):
                if e[k][j] > getattr(limits, k)[j] * (1 + rtol):
                    bad.append(f"{names[j]}: {k} {e[k][j]:.6g} > {getattr(limits, k)[j]:.6g}")
        if bad:
            raise ValueError("excitation violates limits: " + "; ".join(bad))

    @classmethod
    def random(
        cls,
        limits: ExcitationLimits,
        harmonics: int = 5,
        base_frequency_hz: float = 0.1,
        periods: int = 1,
        seed: int = 0,
        joint_names: list[str] | None = None,
    ) -> FourierExcitation:
        """A random (not optimised) excitation, at rest at both ends, scaled to touch ``limits``
        (e.g. a validation trajectory different from the identification one)."""
        rng = np.random.default_rng(seed)
        n, H = limits.n, int(harmonics)
        x = rng.normal(size=(n, 2 * (H - 1) + 1))
        x[:, -1] = rng.normal(scale=0.5, size=n)
        tf = np.linspace(0, 1 / base_frequency_hz, 20 * _FINE_POINTS_PER_PERIOD, endpoint=False)
        a, b, q0 = _feasible_coefficients(
            x.ravel(), limits, H, base_frequency_hz, _fourier_basis(tf, H, base_frequency_hz)
        )
        return cls(a, b, q0, base_frequency_hz, periods, joint_names, meta={"random_seed": seed})

    def to_dict(self) -> dict[str, Any]:
        return {
            "a": self.a.tolist(),
            "b": self.b.tolist(),
            "q0": self.q0.tolist(),
            "base_frequency_hz": self.base_frequency_hz,
            "periods": self.periods,
            "joint_names": self.joint_names,
            "meta": self.meta,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FourierExcitation:
        return cls(
            np.array(d["a"]),
            np.array(d["b"]),
            np.array(d["q0"]),
            float(d["base_frequency_hz"]),
            int(d.get("periods", 1)),
            d.get("joint_names"),
            dict(d.get("meta", {})),
        )


# ----------------------------------------------------------------------------------------------
# optimisation
# ----------------------------------------------------------------------------------------------
def _pin_model_of(model) -> pin.Model:
    return model.pin_model if hasattr(model, "pin_model") else model


def excitation_condition_number(
    model, excitation: FourierExcitation, base: BaseParameterSet | None = None, samples: int = 200
) -> float:
    """cond of the stacked base regressor (estimated columns) on ``samples`` points of one period."""
    pin_model = _pin_model_of(model)
    base = compute_base_parameters(pin_model) if base is None else base
    t = (np.arange(samples) + 0.5) * (excitation.period_s / samples)
    q, qd, qdd = excitation.sample(t)
    W = stacked_standard_regressor(
        pin_model, q, qd, qdd, base.sign_velocity_rad_s, columns=base.independent[base.estimated]
    )
    with single_threaded_blas():
        s = np.linalg.svd(W, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


class _Budget(Exception):
    pass


class _Stall(Exception):
    pass


def _fourier_basis(t: np.ndarray, H: int, f: float):
    ph = 2 * np.pi * f * np.outer(t, np.arange(1, H + 1))
    return np.sin(ph), np.cos(ph)


def _feasible_coefficients(x, lim: ExcitationLimits, H: int, f: float, basis):
    """Optimisation variables → (a, b, q0) at rest at both ends and inside ``lim`` (module docstring):
    per joint x = [a_2..a_H, b_2..b_H, p]."""
    n = lim.n
    w = 2 * np.pi * f
    l = np.arange(1, H + 1)
    X = np.asarray(x, dtype=float).reshape(n, 2 * (H - 1) + 1)
    a = np.zeros((n, H))
    b = np.zeros((n, H))
    a[:, 1:] = X[:, : H - 1]
    b[:, 1:] = X[:, H - 1 : 2 * (H - 1)]
    a[:, 0] = -a[:, 1:].sum(axis=1)
    b[:, 0] = -(b[:, 1:] * l[1:]).sum(axis=1)
    s, c = basis
    excursion = s @ (a / (w * l)).T - c @ (b / (w * l)).T  # q − q0 on the grid
    velocity = c @ a.T + s @ b.T
    acceleration = -s @ (a * w * l).T + c @ (b * w * l).T
    span = np.maximum(excursion.max(axis=0) - excursion.min(axis=0), 1e-300)
    qd_peak = np.maximum(np.abs(velocity).max(axis=0), 1e-300)
    qdd_peak = np.maximum(np.abs(acceleration).max(axis=0), 1e-300)
    # the largest scale per joint that keeps all three inside the limits (one of them active)
    scale = np.minimum.reduce([(lim.q_max - lim.q_min) / span, lim.qd_max / qd_peak, lim.qdd_max / qdd_peak])
    scale *= 1.0 - 1e-9
    a *= scale[:, None]
    b *= scale[:, None]
    lo = lim.q_min - scale * excursion.min(axis=0)
    hi = lim.q_max - scale * excursion.max(axis=0)
    q0 = lo + (hi - lo) / (1.0 + np.exp(-X[:, -1]))
    return a, b, q0


class _Problem:
    def __init__(self, pin_model, base, limits, H, f, cost_samples):
        self.pin_model, self.base, self.lim, self.H, self.f = pin_model, base, limits, H, f
        self.n = pin_model.nv
        self.w = 2 * np.pi * f
        self.l = np.arange(1, H + 1)
        self.cols = base.independent[base.estimated]
        self.data = pin_model.createData()
        tf = np.linspace(0, 1 / f, _FINE_POINTS_PER_PERIOD, endpoint=False)
        # cost grid offset by half a step: at t = 0 q̇ is 0 up to round-off, and sign(±1e-17) in the
        # friction columns would make the cost discontinuous
        tc = (np.arange(cost_samples) + 0.5) / (cost_samples * f)
        self.fine = self._basis(tf)
        self.coarse = self._basis(tc)
        self.nx = self.n * (2 * (H - 1) + 1)

    def _basis(self, t):
        return _fourier_basis(t, self.H, self.f)

    def coefficients(self, x, basis=None):
        """x → feasible (a, b, q0); limits evaluated on ``basis`` (default: the fine grid)."""
        return _feasible_coefficients(x, self.lim, self.H, self.f, self.fine if basis is None else basis)

    def cond(self, x, coefficients=None):
        a, b, q0 = self.coefficients(x) if coefficients is None else coefficients
        w, l = self.w, self.l
        s, c = self.coarse
        q = q0 + s @ (a / (w * l)).T - c @ (b / (w * l)).T
        qd = c @ a.T + s @ b.T
        qdd = -s @ (a * w * l).T + c @ (b * w * l).T
        W = stacked_standard_regressor(
            self.pin_model, q, qd, qdd, self.base.sign_velocity_rad_s, columns=self.cols, data=self.data
        )
        singular_values = np.linalg.svd(W, compute_uv=False)
        return float(singular_values[0] / singular_values[-1]) if singular_values[-1] > 0 else np.inf


def optimise_excitation(
    model,
    limits: ExcitationLimits,
    harmonics: int = 5,
    base_frequency_hz: float = 0.1,
    seed: int = 0,
    *,
    periods: int = 2,
    base: BaseParameterSet | None = None,
    random_starts: int = 16,
    refine: int = 2,
    max_iterations: int = 100,
    max_evaluations: int | None = None,
    time_budget_s: float | None = None,
    stall_iterations: int = 5,
    cost_samples: int = 200,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> FourierExcitation:
    """Fourier excitation minimising cond(W_b) within ``limits`` (module docstring).

    ``model``: RigidBodyModel or pinocchio model (kinematics + structure; parameter values do not
    matter for the base regressor). ``max_evaluations`` / ``time_budget_s``: stop after this many
    cost evaluations / seconds (None: no bound), keeping the best so far; meta["stopped_by"] is
    "evaluations" or "time" then. ``progress(info)`` is called with info = {"stage", "iteration",
    "evaluations", "cond", "best_cond", "elapsed_s"}. The result's ``meta`` has the achieved
    condition number, evaluations and time.
    """
    pin_model = _pin_model_of(model)
    n = pin_model.nv
    if limits.n != n:
        raise ValueError(f"limits are for {limits.n} joints, the model has {n}")
    if harmonics < 2:
        raise ValueError("harmonics must be >= 2 (one harmonic cannot start and end at rest)")
    t0 = time.perf_counter()
    with single_threaded_blas():
        base = compute_base_parameters(pin_model) if base is None else base
        problem = _Problem(pin_model, base, limits, harmonics, base_frequency_hz, cost_samples)
        rng = np.random.default_rng(seed)
        best: dict[str, Any] = {"x": None, "cond": np.inf}
        state = {"evals": 0, "iter": 0, "stage": "random"}

        def report(c):
            if progress is not None:
                progress(
                    {
                        "stage": state["stage"],
                        "iteration": state["iter"],
                        "evaluations": state["evals"],
                        "cond": c,
                        "best_cond": best["cond"],
                        "elapsed_s": time.perf_counter() - t0,
                    }
                )

        def cost(x):
            if best["x"] is not None:
                if max_evaluations is not None and state["evals"] >= max_evaluations:
                    raise _Budget("evaluations")
                if time_budget_s is not None and time.perf_counter() - t0 > time_budget_s:
                    raise _Budget("time")
            c = problem.cond(x)
            state["evals"] += 1
            if c < best["cond"]:
                best["cond"], best["x"] = c, np.array(x, copy=True)
            return np.log(c) if np.isfinite(c) else 1e3

        starts = []
        try:
            for i in range(random_starts):
                x = rng.normal(size=problem.nx)
                x.reshape(n, -1)[:, -1] = rng.normal(scale=0.5, size=n)
                starts.append((cost(x), x))
                state["iter"] = i + 1
                report(float(np.exp(starts[-1][0])))
            starts.sort(key=lambda z: z[0])
            state["stage"] = "refine"
            for _, x in starts[: max(refine, 0)]:
                hist = [best["cond"]]

                def cb(xk, hist=hist):
                    state["iter"] += 1
                    hist.append(best["cond"])
                    report(float(best["cond"]))
                    if len(hist) > stall_iterations and hist[-1] > hist[-1 - stall_iterations] * (1 - 1e-3):
                        raise _Stall

                try:
                    optimize.minimize(
                        cost,
                        x,
                        method="L-BFGS-B",
                        callback=cb,
                        options={"maxiter": max_iterations, "eps": 1e-6, "maxls": 10},
                    )
                except _Stall:
                    pass
        except _Budget as budget:
            state["stage"] = str(budget)
        # final scaling on a 20× finer grid (the optimisation grid can miss a peak by ~1e-5)
        tf = np.linspace(0, 1 / base_frequency_hz, 20 * _FINE_POINTS_PER_PERIOD, endpoint=False)
        a, b, q0 = problem.coefficients(best["x"], problem._basis(tf))
        best["cond"] = problem.cond(None, (a, b, q0))
    elapsed = time.perf_counter() - t0
    exc = FourierExcitation(
        a,
        b,
        q0,
        base_frequency_hz,
        periods,
        joint_names(pin_model),
        meta={
            "condition_number": float(best["cond"]),
            "cond": float(best["cond"]),
            "evaluations": state["evals"],
            "elapsed_s": elapsed,
            "seed": seed,
            "cost_samples": cost_samples,
            "harmonics": harmonics,
            "stopped_by": state["stage"],
        },
    )
    exc.check_limits(limits)
    state["stage"] = "done"
    report(float(best["cond"]))
    return exc
