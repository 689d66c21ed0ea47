"""The paper's three control laws (eqs. 21, 22, 23). Pure computation: no sockets, clocks or files.

Every law has ``step(q, qd, q_d, qd_d, qdd_d) -> tau`` [N·m, joint side], ``d_hat`` [rad/s²] and
``reset(q, qd)``. Feedback gains are ACCELERATION gains [s⁻², s⁻¹] multiplied by M(q), as eqs. (21)–(23)
write them (applied as raw torque gains, K1/Tp² = 8333 s⁻² would be unstable at 1 ms on the light
wrist joints), e = q_d − q.

    IDC (22):      τ = M(q)(Kp e + Ki ∫e + Kd ė + q̈_d)        + C(q,q̇)q̇ + G(q) + f(q̇)
    IDC+NDO (23):  τ = M(q)(Kp e + Kd ė + q̈_d − d̂)           + C(q,q̇)q̇ + G(q) + f(q̇)
    PPC+STDO (21): τ = M(q)(K1/Tp² e + K2/Tp ė + q̈_d − d̂)    + C(q_d,q̇_d)q̇_d + G(q_d) + f(q̇_d)

(21) is printed with M(q)(q̇_d − d̂); the PPC derivation (x₃* = q̈_d − F(x₁*, x₂*) − x̂₃, eq. 11) and the
units need q̈_d.

Observer input. Each law writes its torque as τ = M(q)·a + n̂ and keeps the acceleration command a.
With the plant q̈ = M(q)⁻¹(τ − n̂) + d (the paper's system (2)–(3)) the observer input is
u_nom = M(q)⁻¹(τ − n̂) = a, evaluated with the M(q) and n̂ of the step that produced τ — so the
observer subtracts exactly the nominal terms the law added (any other choice counts the difference
between two sets of terms twice or not at all) and d̂ estimates "realised minus commanded
acceleration". No linear solve is needed. Each step first updates the observer with the
measured q̇ and the command of ``input_delay_steps`` steps ago, then computes τ.

What d̂ means, and where PPC+STDO departs from the paper. The paper's STDO, eq. (9), is fed
u + F(x₁, x₂) = M(q)⁻¹(τ − C(q,q̇)q̇ − G(q) − f(q̇)): the nominal terms at the MEASURED state, so its
x̂₃ estimates d = M⁻¹τ_d alone, the load and model error that its Figs. 8 and 12 plot. PpcStdo feeds
the STDO the terms its own law (21) adds, at the DESIRED state, n̂_d = C(q_d,q̇_d)q̇_d + G(q_d) +
f(q̇_d). Its d̂ therefore converges to

    d̂ → d + M(q)⁻¹[n̂_d − C(q,q̇)q̇ − G(q) − f(q̇)] = d + F(x₁, x₂) − F(x₁*, x₂*)   (M at the measured q)

which is d plus the nonlinear tracking-error term of eq. (13) that the paper's nominal model (15)
drops; the law then cancels that term as well. So PPC+STDO's d̂ is not the paper's disturbance
estimate and is not comparable curve for curve with Figs. 8 and 12: in a lockstep run at 0.25 kg
(``hil run --controller ppc_stdo --payload 0.25``, the extra term evaluated per cycle from the log)
its RMS is 0.1–1.9 rad/s² per joint against an RMS d̂ of 0.2–2.1 rad/s² — the same order, and all of
it from q̇ − q̇_d (about 1e-3 rad/s RMS, velocity noise and error) acting through f(q̇) and C(q,q̇)q̇
(the q − q_d part is below 1e-3 rad/s²); so the measured velocity reaches the torque only through
the observer. IDC+NDO's NDO is fed the measured-state terms its law (23) adds, as eq. (24) is printed,
so its d̂ is the paper's d (low-passed at Ld).

``input_delay_steps`` (default 1): the torque returned by step k acts on the plant over the period
that ends at the measurement of step k + input_delay_steps. 1 = the torque sent in the previous
cycle drove the motion measured now; use 2 if the transport adds one more cycle before the plant
applies it (and the measurement is not delayed to match). If the caller alters the torque (e.g.
saturation), it calls ``set_applied_torque(tau_applied)`` right after ``step`` so the observer sees
the applied torque.

Inputs to ``step`` are contiguous numpy float64 arrays of length n (not converted, for speed). The
returned τ is a fresh array, never modified afterwards; ``d_hat`` is the observer's own, updated in
place by the next step (copy it to keep it). The arithmetic is compiled (kernels.py).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Protocol

import numpy as np

from hilbase.errors import ConfigError

from . import kernels
from .model import RigidBodyModel
from .observers import NonlinearDisturbanceObserver, SuperTwistingObserver

__all__ = ["ControlLaw", "IdcPid", "IdcNdo", "PpcStdo", "make_law", "LAW_NAMES"]


class ControlLaw(Protocol):
    """What the cyclic executive needs of a law (hil/cyclic.py); every law here is one."""

    d_hat: np.ndarray  # disturbance estimate of the last step, rad/s² (zeros without an observer)

    def reset(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Start from the measured state (observer states, integrators)."""

    def step(
        self, q: np.ndarray, qd: np.ndarray, q_d: np.ndarray, qd_d: np.ndarray, qdd_d: np.ndarray
    ) -> np.ndarray:
        """One cycle: measured and desired state → joint torque, N·m (a fresh array)."""

    def set_applied_torque(self, tau_applied: np.ndarray) -> None:
        """The torque the drives were actually sent (after quantisation and limits), for observers
        that must see it; called right after step. A no-op for laws without an observer."""


LAW_NAMES = ("idc", "idc_ndo", "ppc_stdo")


# ---------------------------------------------------------------------------------- validation
def _gain_vector(where: str, value, n: int) -> np.ndarray:
    """Per-joint positive gain: scalar (broadcast) or sequence of n finite values > 0."""
    if isinstance(value, (bool, str, bytes)) or value is None:
        raise ConfigError(f"{where} = {value!r} must be a number or a list of {n} numbers")
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{where} = {value!r} must be a number or a list of {n} numbers") from None
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    elif arr.ndim != 1:
        raise ConfigError(f"{where} must be a number or a flat list, got shape {arr.shape}")
    elif arr.size != n:
        raise ConfigError(f"{where} has {arr.size} entries, the arm has {n} joints")
    if isinstance(value, (list, tuple)) and any(isinstance(v, bool) for v in value):
        raise ConfigError(f"{where} = {value!r} contains a boolean, expected numbers")
    for i, v in enumerate(arr):
        if not (math.isfinite(v) and v > 0.0):
            idx = f"[{i}]" if np.ndim(value) else ""
            raise ConfigError(f"{where}{idx} = {v} must be finite and > 0")
    return arr


def _positive_scalar(where: str, value) -> float:
    if isinstance(value, (bool, str, bytes)) or np.ndim(value) != 0:
        raise ConfigError(f"{where} = {value!r} must be a single number")
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ConfigError(f"{where} = {v} must be finite and > 0")
    return v


def _delay(value) -> int:
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise ConfigError(f"input_delay_steps = {value!r} must be an integer >= 1")
    return int(value)


# ---------------------------------------------------------------------------------- laws
class _ObserverLaw:
    """Bookkeeping shared by the observer-based laws: command history and warm-up.

    The law's state (d̂, the observer's, the commands) and its constants live in one buffer
    (kernels.D_HAT ... kernels.COMMANDS), the one argument of its compiled step; ``observer`` is
    the observer it runs (its gains; its update is the same arithmetic), whose ``d_hat`` and state
    are rows of that buffer while the law steps it."""

    observer: SuperTwistingObserver | NonlinearDisturbanceObserver  # set by each subclass
    nominal_at_desired: bool  # n̂ at (q_d, q̇_d) (PPC, eq. 21) or at the measured (q, q̇) (eq. 23)

    def __init__(self, model: RigidBodyModel, period_s: float, input_delay_steps: int) -> None:
        self.model = model
        self.n = model.n
        self.period_s = _positive_scalar("period_s", period_s)
        self.input_delay_steps = _delay(input_delay_steps)
        self._law = _law_buffer(model, self.input_delay_steps)
        self._inv_v = model.friction.inv_v  # the friction's, as its table, taken now
        self._hist = list(self._law[kernels.COMMANDS :])  # rows: the last `delay` commands
        self._k = 0  # steps since reset
        self._last_m: np.ndarray | None = None
        self._last_n: np.ndarray | None = None
        self._cholesky = np.zeros((self.n, self.n))  # set_applied_torque's work space

    def _bind(self, observer, feedback_gains, torque) -> None:
        """Run ``observer`` on the buffer's rows, with the law's two feedback gain rows, in the
        compiled step ``torque`` (kernels.stdo_torque, ndo_torque)."""
        self.observer = observer
        self._torque = torque
        law = self._law
        law[kernels.GAINS : kernels.GAINS + 5] = observer._gains
        law[kernels.GAINS + 5 : kernels.GAINS + 7] = feedback_gains
        self._kq, self._kv = law[kernels.GAINS + 5], law[kernels.GAINS + 6]
        observer.d_hat = law[kernels.D_HAT]

    def _reset_observer(self, qd: np.ndarray) -> None:
        """The observer's reset(qd), in place on the buffer's rows."""
        raise NotImplementedError

    @property
    def d_hat(self) -> np.ndarray:
        """Disturbance estimate d̂ [rad/s²] used in the last torque."""
        return self._law[kernels.D_HAT]

    def reset(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Forget the observer state and the command history; the next step starts from (q, q̇)."""
        self._reset_observer(qd)
        for a in self._hist:
            a.fill(0.0)
        self._k = 0

    def step(self, q, qd, q_d, qd_d, qdd_d) -> np.ndarray:
        """The observer's update with the command of step k − delay, this step's acceleration
        command a = ((kq e + kv ė) + q̈_d) − d̂ with the new d̂ (written over the old command in the
        history), then τ = M(q) a + n̂ with n̂ at the measured or the desired state
        (``nominal_at_desired``): pinocchio's crba and rnea, then one compiled call."""
        k, delay = self._k, self.input_delay_steps
        q_n, qd_n = (q_d, qd_d) if self.nominal_at_desired else (q, qd)
        self._k = k + 1
        if k < delay:  # no torque of ours has reached the plant yet: track the velocity, keep d̂ = 0
            a = self._hist[k]
            self._reset_observer(qd)
            kernels.feedback_accel(q, qd, q_d, qd_d, qdd_d, self.d_hat, self._kq, self._kv, a)
            tau, self._last_m, self._last_n = self.model.computed_torque(q, a, q_n, qd_n)
            return tau
        model = self.model
        m, n_hat = model.mass_and_bias(q, q_n, qd_n)
        tau = np.empty(self.n)
        row = kernels.COMMANDS + k % delay  # the command of step k − delay, this one's after
        self._torque(q, qd, q_d, qd_d, qdd_d, self._law, row, m, n_hat, self._inv_v, tau)
        self._last_m, self._last_n = m, n_hat
        return tau

    def set_applied_torque(self, tau_applied: np.ndarray) -> None:
        """Replace the last step's command by the one that corresponds to the torque actually
        applied (e.g. after saturation): a = M(q)⁻¹(τ_applied − n̂) with that step's M and n̂."""
        if self._k == 0 or self._last_m is None or self._last_n is None:
            raise RuntimeError("set_applied_torque() called before step()")
        a = self._hist[(self._k - 1) % self.input_delay_steps]
        tau_applied = np.ascontiguousarray(tau_applied, dtype=np.float64)
        if not kernels.solve_spd(self._last_m, tau_applied, self._last_n, self._cholesky, a):
            a[:] = np.linalg.solve(self._last_m, tau_applied - self._last_n)  # M not SPD: LU


def _law_buffer(model: RigidBodyModel, command_rows: int) -> np.ndarray:
    """A law's buffer (kernels.D_HAT ... COMMANDS): zero state, the model's friction, gains to set."""
    law = np.zeros((kernels.LAW_ROWS + command_rows, model.n))
    law[kernels.FRICTION : kernels.FRICTION + 4] = model.friction.table
    return law


class IdcPid:
    """Inverse-dynamics control with PID, eq. (22).

    Integrator: backward (right-rectangle) Euler, I_k = I_{k−1} + h e_k — the integral includes the
    current sample (half a sample of phase lead over the exact integral; forward Euler would lag).
    I = 0 after ``reset``. No anti-windup (the paper has none).

    Args: kp [s⁻²], ki [s⁻³], kd [s⁻¹] per joint (scalars broadcast).
    """

    def __init__(self, model: RigidBodyModel, period_s: float, kp, ki, kd) -> None:
        self.model = model
        self.n = n = model.n
        self.period_s = _positive_scalar("period_s", period_s)
        self.kp = _gain_vector("kp", kp, n)
        self.ki = _gain_vector("ki", ki, n)
        self.kd = _gain_vector("kd", kd, n)
        self._law = _law_buffer(model, 1)  # ∫e in row OBSERVER, (h, kp, ki, kd) from GAINS, a
        self._inv_v = model.friction.inv_v  # the friction's, as its table, taken now
        self._law[kernels.GAINS : kernels.GAINS + 4] = (np.full(n, self.period_s), self.kp, self.ki, self.kd)
        self.d_hat = self._law[kernels.D_HAT]  # 0: no observer

    @property
    def integral(self) -> np.ndarray:
        """∫e dt [rad·s]."""
        return self._law[kernels.OBSERVER]

    def reset(self, q: np.ndarray, qd: np.ndarray) -> None:
        self._law[kernels.OBSERVER] = 0.0

    def step(self, q, qd, q_d, qd_d, qdd_d) -> np.ndarray:
        model = self.model
        m, n_hat = model.mass_and_bias(q, q, qd)
        tau = np.empty(self.n)
        kernels.pid_torque(q, qd, q_d, qd_d, qdd_d, self._law, kernels.COMMANDS, m, n_hat, self._inv_v, tau)
        return tau

    def set_applied_torque(self, tau_applied: np.ndarray) -> None:
        pass  # no observer


class IdcNdo(_ObserverLaw):
    """Inverse-dynamics control with a first-order NDO, eq. (23), actual-state nominal terms.

    u_nom of the NDO is a = Kp e + Kd ė + q̈_d − d̂ of the earlier step, i.e. M(q)⁻¹(τ − n̂(q, q̇)) with
    n̂(q, q̇) = C(q,q̇)q̇ + G(q) + f(q̇), the terms this law adds.

    Args: kp [s⁻²], kd [s⁻¹], ld [rad/s] per joint (scalars broadcast).
    """

    nominal_at_desired = False

    def __init__(
        self, model: RigidBodyModel, period_s: float, kp, kd, ld, *, input_delay_steps: int = 1
    ) -> None:
        super().__init__(model, period_s, input_delay_steps)
        n = self.n
        self.kp = _gain_vector("kp", kp, n)
        self.kd = _gain_vector("kd", kd, n)
        observer = NonlinearDisturbanceObserver(n, self.period_s, _gain_vector("ld", ld, n))
        self.ld = observer.ld
        self._bind(observer, (self.kp, self.kd), kernels.ndo_torque)
        observer.z, observer._qd_prev = self._law[kernels.OBSERVER : kernels.OBSERVER + 2]

    def _reset_observer(self, qd: np.ndarray) -> None:
        """As NonlinearDisturbanceObserver.reset: d̂ = 0, q̇_prev = q̇, z = d̂ − Ld q̇_prev."""
        law = self._law
        d_hat, z, qd_prev = law[kernels.D_HAT], law[kernels.OBSERVER], law[kernels.OBSERVER + 1]
        d_hat.fill(0.0)
        qd_prev[:] = qd
        np.subtract(d_hat, self.ld * qd_prev, out=z)


class PpcStdo(_ObserverLaw):
    """Composite position predictive control with a super-twisting observer, eqs. (9), (21).

    Feedback K1/Tp² e + K2/Tp ė is the r = 0 receding-horizon optimum (K1 = 10/3, K2 = 5/2 exactly,
    eqs. (14)–(20) solved at control order r = 0: the minimiser of ½∫₀^Tp e(t+τ)² dτ over the Taylor
    prediction, as in Chen, Ballance & Gawthrop, Automatica 39(4), 2003). Feedforward at the DESIRED state, as (21) prints it: n̂_d =
    C(q_d,q̇_d)q̇_d + G(q_d) + f(q̇_d); the STDO's u_nom is a = K1/Tp² e + K2/Tp ė + q̈_d − d̂ of the
    earlier step = M(q)⁻¹(τ − n̂_d), so d̂ also absorbs M(q)⁻¹(n̂_d − C(q,q̇)q̇ − G(q) − f(q̇)) (not the
    paper's eq. (9) input; see the module doc).

    Args: k1, k2 (dimensionless, per joint), tp_s [s] (prediction horizon), lipschitz L [rad/s³]
    per joint (κ1 = 1.5√L, κ2 = 1.1L).
    """

    nominal_at_desired = True

    def __init__(
        self, model: RigidBodyModel, period_s: float, k1, k2, tp_s, lipschitz, *, input_delay_steps: int = 1
    ) -> None:
        super().__init__(model, period_s, input_delay_steps)
        n = self.n
        self.k1 = _gain_vector("k1", k1, n)
        self.k2 = _gain_vector("k2", k2, n)
        self.tp_s = _positive_scalar("tp_s", tp_s)
        _check_tp("tp_s", self.tp_s, self.period_s)
        self.kq = self.k1 / self.tp_s**2  # s⁻²
        self.kv = self.k2 / self.tp_s  # s⁻¹
        observer = SuperTwistingObserver(n, self.period_s, _gain_vector("lipschitz", lipschitz, n))
        self.lipschitz = observer.lipschitz
        self._bind(observer, (self.kq, self.kv), kernels.stdo_torque)
        observer.w_hat = self._law[kernels.OBSERVER]

    def _reset_observer(self, qd: np.ndarray) -> None:
        """As SuperTwistingObserver.reset: ŵ = q̇ (σ = 0), d̂ = 0."""
        self._law[kernels.OBSERVER] = qd
        self._law[kernels.D_HAT] = 0.0


# ---------------------------------------------------------------------------------- factory
_KEYS = {
    "idc": ("kp", "ki", "kd"),
    "idc_ndo": ("kp", "kd", "ld"),
    "ppc_stdo": ("k1", "k2", "tp_s", "lipschitz"),
}
_SCALAR_KEYS = {"tp_s"}
# Tp below 5 periods: the r = 0 PPC loop at the sampling rate loses its margin (spectral radius of the
# sampled double integrator 0.86 at Tp = 5h with one cycle of extra delay, 1.12 at 3h, 1.42 at 2h).
_TP_MIN_PERIODS = 5.0


def _check_tp(where: str, tp_s: float, period_s: float) -> None:
    if tp_s < _TP_MIN_PERIODS * period_s:
        raise ConfigError(
            f"{where} = {tp_s} is below {_TP_MIN_PERIODS:g} control periods ({_TP_MIN_PERIODS * period_s:g} s):"
            " the sampled PPC loop (gains K1/Tp², K2/Tp) is then close to or past instability"
        )


def make_law(
    name: str, model: RigidBodyModel, period_s: float, gains: Mapping, *, input_delay_steps: int = 1
):
    """Build a law from its ``[controllers.<name>]`` TOML table.

    Raises ValueError naming the key, the value and the bound for: unknown law, missing or unknown
    key, wrong number of entries, non-positive or non-finite gain. Scalars of per-joint keys are
    broadcast to every joint. ``input_delay_steps`` applies to the observer laws (see module doc).
    """
    if name not in _KEYS:
        raise ConfigError(f"unknown controller {name!r}; expected one of {', '.join(LAW_NAMES)}")
    if not isinstance(gains, Mapping):
        raise ConfigError(f"controllers.{name} must be a table of gains, got {type(gains).__name__}")
    keys = _KEYS[name]
    missing = [k for k in keys if k not in gains]
    if missing:
        raise ConfigError(f"controllers.{name} is missing {', '.join(missing)} (needs {', '.join(keys)})")
    unknown = sorted(set(gains) - set(keys))
    if unknown:
        raise ConfigError(
            f"controllers.{name} has unknown key(s) {', '.join(unknown)} (allowed: {', '.join(keys)})"
        )
    _positive_scalar("period_s", period_s)
    g = {}
    for k in keys:
        where = f"controllers.{name}.{k}"
        g[k] = (
            _positive_scalar(where, gains[k]) if k in _SCALAR_KEYS else _gain_vector(where, gains[k], model.n)
        )
    if name == "ppc_stdo":
        tp_s = g["tp_s"]
        assert isinstance(tp_s, float)  # a scalar key: _positive_scalar gave a float
        _check_tp(f"controllers.{name}.tp_s", tp_s, float(period_s))
    if name == "idc":
        return IdcPid(model, period_s, **g)
    if name == "idc_ndo":
        return IdcNdo(model, period_s, **g, input_delay_steps=input_delay_steps)
    return PpcStdo(model, period_s, **g, input_delay_steps=input_delay_steps)


class JointPd:
    """Decentralised joint PD in torque units with the nominal model's feedforward, for the
    identification data run: the identified model does not exist yet, and the URDF model (no rotor
    inertia) makes the M(q)-scaled laws far too soft on the wrist. Gains are joint stiffness
    kp [N·m/rad] and damping kd [N·m·s/rad]: τ = ID_nominal(q_d, q̇_d, q̈_d) + kp e + kd ė.
    """

    def __init__(self, model: RigidBodyModel, kp, kd) -> None:
        self.model = model
        self.n = model.n
        self.kp = _gain_vector("identification.kp_nm_rad", kp, self.n)
        self.kd = _gain_vector("identification.kd_nms_rad", kd, self.n)
        self.d_hat = np.zeros(self.n)

    def reset(self, q: np.ndarray, qd: np.ndarray) -> None:
        pass

    def step(self, q, qd, q_d, qd_d, qdd_d) -> np.ndarray:
        tau = self.model.inverse_dynamics(q_d, qd_d, qdd_d)
        tau += self.kp * (q_d - q)
        tau += self.kd * (qd_d - qd)
        return tau

    def set_applied_torque(self, tau_applied: np.ndarray) -> None:
        pass  # no observer
