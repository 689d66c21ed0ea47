"""Model, friction and the three laws (controller/model.py, friction.py, laws.py).

The 2-link planar arm of tests/data/two_link.urdf is written out by hand below (M, C, G), so every
torque is checked against formulas that do not go through pinocchio.
"""

import math
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from controller.friction import FrictionModel
from controller.laws import LAW_NAMES, IdcNdo, IdcPid, PpcStdo, make_law
from controller.model import RigidBodyModel

ROOT = Path(__file__).resolve().parents[1]
TWO_LINK = ROOT / "tests" / "data" / "two_link.urdf"
ARM6 = ROOT / "configs" / "arm6" / "arm6.urdf"
H = 1e-3

# two_link.urdf, by hand (joint axes −y, gravity −z: planar arm with q measured up from +x)
M1, M2, L1, LC1, LC2, I1, I2, G0 = 2.0, 1.2, 0.5, 0.2, 0.15, 0.03, 0.015, 9.81


def hand_m(q):
    c2 = math.cos(q[1])
    m11 = I1 + I2 + M1 * LC1**2 + M2 * (L1**2 + LC2**2 + 2 * L1 * LC2 * c2)
    m12 = I2 + M2 * (LC2**2 + L1 * LC2 * c2)
    m22 = I2 + M2 * LC2**2
    return np.array([[m11, m12], [m12, m22]])


def hand_cqd(q, qd):
    hh = -M2 * L1 * LC2 * math.sin(q[1])
    return np.array([hh * (2 * qd[0] * qd[1] + qd[1] ** 2), -hh * qd[0] ** 2])


def hand_g(q):
    c1, c12 = math.cos(q[0]), math.cos(q[0] + q[1])
    return np.array([(M1 * LC1 + M2 * L1) * G0 * c1 + M2 * LC2 * G0 * c12, M2 * LC2 * G0 * c12])


FV1, FV2, FC, FO = np.array([0.4, 0.3]), np.array([0.05, 0.02]), np.array([0.6, 0.4]), np.array([0.05, -0.03])


def hand_f(qd):
    s = np.sign(qd)
    return FV1 * qd + FV2 * s * qd**2 + FC * s + FO


def hand_n(q, qd):
    return hand_cqd(q, qd) + hand_g(q) + hand_f(qd)


@pytest.fixture
def model():
    """Two-link model with URDF inertias and a known friction (so the f terms are exercised)."""
    return RigidBodyModel(pin.buildModelFromUrdf(str(TWO_LINK)), FrictionModel(FV1, FV2, FC, FO))


def _states(seed, k):
    rng = np.random.default_rng(seed)
    return [tuple(rng.uniform(-1.5, 1.5, 2) for _ in range(5)) for _ in range(k)]


# ---------------------------------------------------------------------------------- model / friction
def test_friction_torque_regressor_and_vector_agree():
    fr = FrictionModel(FV1, FV2, FC, FO)
    for qd in (np.array([0.7, -1.3]), np.array([0.0, 2.0])):
        np.testing.assert_allclose(fr.torque(qd), hand_f(qd), atol=1e-15)
        np.testing.assert_allclose(fr.regressor(qd) @ fr.to_vector(), hand_f(qd), atol=1e-15)
    assert FrictionModel.from_vector(fr.to_vector()) == fr
    np.testing.assert_array_equal(fr.to_vector()[4:8], [FV1[1], FV2[1], FC[1], FO[1]])
    smooth = FrictionModel(FV1, FV2, FC, FO, sign_velocity_rad_s=0.01)
    qd = np.array([0.005, -3.0])
    s = np.tanh(qd / 0.01)
    np.testing.assert_allclose(smooth.torque(qd), FV1 * qd + s * (FV2 * qd**2 + FC) + FO, atol=1e-15)
    np.testing.assert_allclose(smooth.regressor(qd) @ smooth.to_vector(), smooth.torque(qd), atol=1e-15)
    np.testing.assert_array_equal(FrictionModel.zeros(7).torque(np.ones(7)), np.zeros(7))


def test_model_terms_match_the_hand_formulas(model):
    for q, qd, qdd, _, _ in _states(1, 20):
        np.testing.assert_allclose(model.mass_matrix(q), hand_m(q), atol=1e-9)
        np.testing.assert_allclose(model.nonlinear_effects(q, qd), hand_n(q, qd), atol=1e-9)
        np.testing.assert_allclose(model.feedforward_desired(q, qd), hand_n(q, qd), atol=1e-9)
        np.testing.assert_allclose(
            model.inverse_dynamics(q, qd, qdd), hand_m(q) @ qdd + hand_n(q, qd), atol=1e-9
        )
        np.testing.assert_allclose(
            model.forward_dynamics(q, qd, model.inverse_dynamics(q, qd, qdd)), qdd, atol=1e-9
        )


def test_nominal_model_from_urdf():
    m = RigidBodyModel.from_urdf(ARM6)
    assert m.n == 6
    assert not m.pin_model.armature.any() and m.friction.is_zero
    q = np.array([0.1, -0.6, -1.0, 0.2, 1.6, -0.3])
    mm = m.mass_matrix(q)
    np.testing.assert_array_equal(mm, mm.T)
    assert np.all(np.linalg.eigvalsh(mm) > 0)
    two = RigidBodyModel.from_urdf(TWO_LINK)
    np.testing.assert_allclose(
        two.nonlinear_effects(np.array([0.2, 0.3]), np.zeros(2)), hand_g([0.2, 0.3]), atol=1e-12
    )


def test_armature_enters_m_and_rnea():
    pm = pin.buildModelFromUrdf(str(TWO_LINK))
    pm.armature[:] = [0.5, 0.25]
    m = RigidBodyModel(pm, FrictionModel.zeros(2))
    q, qdd = np.array([0.3, 0.4]), np.array([1.0, -2.0])
    np.testing.assert_allclose(m.mass_matrix(q), hand_m(q) + np.diag([0.5, 0.25]), atol=1e-12)
    np.testing.assert_allclose(
        m.inverse_dynamics(q, np.zeros(2), qdd),
        (hand_m(q) + np.diag([0.5, 0.25])) @ qdd + hand_g(q),
        atol=1e-12,
    )


# ---------------------------------------------------------------------------------- laws by hand
def test_idc_pid_torque_by_hand(model):
    kp, ki, kd = np.array([6000.0, 5000.0]), np.array([12000.0, 9000.0]), np.array([25.0, 40.0])
    law = IdcPid(model, H, kp, ki, kd)
    law.reset(np.zeros(2), np.zeros(2))
    integral = np.zeros(2)
    for q, qd, q_d, qd_d, qdd_d in _states(2, 3):
        e = q_d - q
        integral = integral + H * e  # backward Euler: includes the current sample
        a = kp * e + ki * integral + kd * (qd_d - qd) + qdd_d
        expected = hand_m(q) @ a + hand_n(q, qd)
        np.testing.assert_allclose(law.step(q, qd, q_d, qd_d, qdd_d), expected, atol=1e-9)
        np.testing.assert_array_equal(law.d_hat, np.zeros(2))
    law.reset(q, qd)
    np.testing.assert_array_equal(law.integral, np.zeros(2))


def _stdo_scalar(x, z, y, u, h, lip):
    """Implicit STDO step written per branch, independent of the vectorised code.

    Backward Euler with the set-valued sign (Acary & Brogliato, Systems & Control Letters 59, 2010),
    closed form as in Mojallizadeh, Brogliato & Acary's differentiation toolbox (hal-02960923).
    """
    k1, k2 = 1.5 * math.sqrt(lip), 1.1 * lip
    a, c = h * k1, h * h * k2
    b = y - x - h * u - h * z
    if b < -c:
        r = (-a + math.sqrt(a * a - 4 * (b + c))) / 2
        return y + r * r, z - h * k2
    if b > c:
        r = (-a + math.sqrt(a * a + 4 * (b - c))) / 2
        return y - r * r, z + h * k2
    return y, z + b / h


def test_ppc_stdo_torque_by_hand(model):
    k1, k2, tp, lip = np.array([10 / 3, 3.0]), np.array([2.5, 2.0]), 0.02, np.array([100.0, 400.0])
    law = PpcStdo(model, H, k1, k2, tp, lip)
    states = _states(3, 4)
    q, qd, q_d, qd_d, qdd_d = states[0]
    law.reset(q, qd)
    x, z = qd.copy(), np.zeros(2)
    u_prev = None
    for i, (q, qd, q_d, qd_d, qdd_d) in enumerate(states):
        if i > 0:  # observer first: measured q̇ and the command that produced the previous torque
            for j in range(2):
                x[j], z[j] = _stdo_scalar(x[j], z[j], qd[j], u_prev[j], H, lip[j])
        tau = law.step(q, qd, q_d, qd_d, qdd_d)
        np.testing.assert_allclose(law.d_hat, z, atol=1e-9)
        a = k1 / tp**2 * (q_d - q) + k2 / tp * (qd_d - qd) + qdd_d - z  # eq. (21) with q̈_d (printed q̇_d)
        n_des = hand_cqd(q_d, qd_d) + hand_g(q_d) + hand_f(qd_d)  # desired-state feedforward
        np.testing.assert_allclose(tau, hand_m(q) @ a + n_des, atol=1e-9)
        u_prev = np.linalg.solve(hand_m(q), tau - n_des)  # u_nom = M(q)⁻¹(τ − n̂_d): the law's terms
    assert np.abs(z).max() > 1.0  # the d̂ path was exercised


def test_idc_ndo_torque_by_hand(model):
    kp, kd, ld = np.array([3500.0, 10000.0]), np.array([25.0, 150.0]), np.array([30.0, 60.0])
    law = IdcNdo(model, H, kp, kd, ld)
    states = _states(4, 4)
    law.reset(states[0][0], states[0][1])
    d_hat, alpha = np.zeros(2), np.exp(-ld * H)
    qd_prev = u_prev = None
    for i, (q, qd, q_d, qd_d, qdd_d) in enumerate(states):
        if i > 0:
            d_hat = alpha * d_hat + (1 - alpha) * ((qd - qd_prev) / H - u_prev)
        tau = law.step(q, qd, q_d, qd_d, qdd_d)
        np.testing.assert_allclose(law.d_hat, d_hat, atol=1e-9)
        a = kp * (q_d - q) + kd * (qd_d - qd) + qdd_d - d_hat
        np.testing.assert_allclose(tau, hand_m(q) @ a + hand_n(q, qd), atol=1e-9)
        u_prev = np.linalg.solve(hand_m(q), tau - hand_n(q, qd))  # actual-state nominal terms
        qd_prev = qd
    assert np.abs(d_hat).max() > 1.0


def test_set_applied_torque_feeds_the_observer(model):
    states = _states(5, 2)
    laws = [
        make_law("ppc_stdo", model, H, {"k1": 10 / 3, "k2": 2.5, "tp_s": 0.02, "lipschitz": 100.0})
        for _ in range(3)
    ]
    taus = [law.step(*states[0]) for law in laws]
    laws[1].set_applied_torque(taus[1])  # no-op: same torque
    tau_sat = np.clip(taus[2], -1.0, 1.0)
    laws[2].set_applied_torque(tau_sat)
    out = [law.step(*states[1]) for law in laws]
    np.testing.assert_allclose(out[1], out[0], atol=1e-9)
    q, qd, q_d, qd_d, _ = states[0]
    u_sat = np.linalg.solve(hand_m(q), tau_sat - (hand_cqd(q_d, qd_d) + hand_g(q_d) + hand_f(qd_d)))
    expected = [_stdo_scalar(qd[j], 0.0, states[1][1][j], u_sat[j], H, 100.0)[1] for j in range(2)]
    np.testing.assert_allclose(laws[2].d_hat, expected, atol=1e-9)


def test_the_compiled_spd_solve_equals_lapack_and_refuses_an_indefinite_matrix():
    """set_applied_torque's a = M⁻¹(τ − n̂) (controller/kernels.py: Cholesky and two triangular
    solves in joint order): the numbers of a general solver, and False where M is not SPD."""
    from controller.kernels import solve_spd

    rng = np.random.default_rng(11)
    work, a = np.zeros((6, 6)), np.zeros(6)
    for _ in range(200):
        root = rng.normal(size=(6, 6))
        m = root @ root.T + 0.05 * np.eye(6)
        tau, n_hat = rng.normal(size=6), rng.normal(size=6)
        assert solve_spd(m, tau, n_hat, work, a)
        np.testing.assert_allclose(m @ a, tau - n_hat, rtol=1e-9, atol=1e-9)
    indefinite = np.diag([1.0, 2.0, -1.0, 1.0, 1.0, 1.0])
    assert not solve_spd(indefinite, np.ones(6), np.zeros(6), work, a)
    assert not solve_spd(np.full((6, 6), np.nan), np.ones(6), np.zeros(6), work, a)


# ---------------------------------------------------------------------------------- make_law / gains
def _default_tables():
    with open(ROOT / "configs" / "default.toml", "rb") as f:
        return tomllib.load(f)["controllers"]


def test_make_law_builds_every_law_from_default_toml():
    m = RigidBodyModel.from_urdf(ARM6)
    tables = _default_tables()
    q = np.array([0.0, -0.6, -1.0, 0.0, 1.6, 0.0])
    for name in LAW_NAMES:
        law = make_law(name, m, 0.001, tables[name])
        law.reset(q, np.zeros(6))
        tau = law.step(q, np.zeros(6), q, np.zeros(6), np.zeros(6))
        np.testing.assert_allclose(tau, m.gravity(q), atol=1e-9)  # at rest on the reference: gravity only
        assert law.d_hat.shape == (6,)
    ppc = make_law("ppc_stdo", m, 0.001, tables["ppc_stdo"])
    np.testing.assert_allclose(ppc.kq, np.full(6, (10 / 3) / 0.02**2))
    np.testing.assert_allclose(ppc.observer.kappa2, np.full(6, 110.0))


@pytest.mark.parametrize(
    "name, gains, message",
    [
        (
            "idc",
            {"kp": [1.0] * 5, "ki": 1.0, "kd": 1.0},
            "controllers.idc.kp has 5 entries, the arm has 6 joints",
        ),
        (
            "idc",
            {"kp": 1.0, "ki": [1.0] * 6, "kd": [1, 1, 1, -2, 1, 1]},
            r"controllers.idc.kd\[3\] = -2.0 must be finite and > 0",
        ),
        ("idc", {"kp": 0.0, "ki": 1.0, "kd": 1.0}, "controllers.idc.kp = 0.0 must be finite and > 0"),
        ("idc", {"kp": float("nan"), "ki": 1.0, "kd": 1.0}, "controllers.idc.kp = nan must be finite"),
        ("idc", {"kp": True, "ki": 1.0, "kd": 1.0}, "controllers.idc.kp = True must be a number"),
        ("idc", {"kp": 1.0, "kd": 1.0}, "controllers.idc is missing ki"),
        ("idc", {"kp": 1.0, "ki": 1.0, "kd": 1.0, "kdd": 1.0}, "controllers.idc has unknown key.*kdd"),
        (
            "idc_ndo",
            {"kp": 1.0, "kd": 1.0, "ld": [30.0] * 7},
            "controllers.idc_ndo.ld has 7 entries, the arm has 6 joints",
        ),
        (
            "ppc_stdo",
            {"k1": 3.3, "k2": 2.5, "tp_s": 0.0, "lipschitz": 100.0},
            "controllers.ppc_stdo.tp_s = 0.0 must be",
        ),
        (
            "ppc_stdo",
            {"k1": 3.3, "k2": 2.5, "tp_s": [0.02], "lipschitz": 100.0},
            "controllers.ppc_stdo.tp_s .* single number",
        ),
        (
            "ppc_stdo",
            {"k1": 3.3, "k2": 2.5, "tp_s": 0.002, "lipschitz": 100.0},
            "controllers.ppc_stdo.tp_s = 0.002 is below 5",
        ),
        (
            "ppc_stdo",
            {"k1": 3.3, "k2": 2.5, "tp_s": 0.02, "lipschitz": -1.0},
            "controllers.ppc_stdo.lipschitz = -1.0 must be",
        ),
        ("pid", {}, "unknown controller 'pid'"),
    ],
)
def test_gain_validation(name, gains, message):
    m = RigidBodyModel.from_urdf(ARM6)
    with pytest.raises(ValueError, match=message):
        make_law(name, m, 0.001, gains)


def test_scalars_broadcast_on_any_number_of_joints(model):
    law = make_law("idc_ndo", model, H, {"kp": 3500, "kd": [25, 30], "ld": 30})
    np.testing.assert_array_equal(law.kp, [3500.0, 3500.0])
    np.testing.assert_array_equal(law.ld, [30.0, 30.0])


# ---------------------------------------------------------------------------------- closed loop
def _plant():
    """The 'true' arm: +30 % mass and inertia on link 2, plus friction the controller does not know."""
    pm = pin.buildModelFromUrdf(str(TWO_LINK))
    i2 = pm.inertias[2]
    pm.inertias[2] = pin.Inertia(1.3 * i2.mass, i2.lever, 1.3 * i2.inertia)
    friction = FrictionModel([0.4, 0.3], [0.05, 0.05], [0.6, 0.4], [0.05, -0.03], sign_velocity_rad_s=0.01)
    return RigidBodyModel(pm, friction)


Q0, AMP, OMEGA = np.array([0.3, -0.6]), np.array([0.5, 0.7]), np.array([2.0, 2.7])


def _ref(t):
    s, c = np.sin(OMEGA * t), np.cos(OMEGA * t)
    return Q0 + AMP * s, AMP * OMEGA * c, -AMP * OMEGA**2 * s


def _closed_loop(law, t_end=3.0, sub=10, plant_delay=0):
    """Nominal-model law on the mismatched plant; semi-implicit Euler with 10 sub-steps per period."""
    plant = _plant()
    q, qd = Q0 + np.array([0.02, -0.02]), np.zeros(2)  # start 20 mrad off the reference
    law.reset(q, qd)
    queue = [np.zeros(2)] * plant_delay
    errors = []
    for k in range(round(t_end / H)):
        t = k * H
        queue.append(law.step(q, qd, *_ref(t)))
        tau = queue.pop(0)  # held over [t, t + h] (after plant_delay extra cycles)
        for _ in range(sub):
            qd = qd + H / sub * plant.forward_dynamics(q, qd, tau)
            q = q + H / sub * qd
        errors.append(_ref(t + H)[0] - q)
    e = np.array(errors)[round(1.0 / H) :]  # after the initial transient
    return np.sqrt(np.mean(e**2, axis=0)), np.abs(e).max(axis=0)


# Measured on this plant [mrad, RMSE j1 j2]: IDC 0.84 4.7; IDC+NDO 0.38 1.9; PPC+STDO 0.12 2.4 — joint 2's
# lumped disturbance (Coulomb sign flips ÷ ~0.05 kg·m²) has |ḋ| ≫ L = 100, so the STDO only partly
# follows it there (d̂ changes by at most κ2 = 1.1 L = 110 rad/s² per second). Bounds below are ~2× these.
GAINS = {
    "idc": {"kp": 6000.0, "ki": 12000.0, "kd": 25.0},
    "idc_ndo": {"kp": 3500.0, "kd": 25.0, "ld": 30.0},
    "ppc_stdo": {"k1": 10 / 3, "k2": 2.5, "tp_s": 0.02, "lipschitz": 100.0},
}
RMSE_BOUND = {"idc": [2e-3, 1e-2], "idc_ndo": [1e-3, 4e-3], "ppc_stdo": [3e-4, 5e-3]}


@pytest.mark.parametrize("name", LAW_NAMES)
def test_closed_loop_tracking_with_model_mismatch(name):
    rmse, emax = _closed_loop(make_law(name, RigidBodyModel.from_urdf(TWO_LINK), H, GAINS[name]))
    assert np.all(rmse < RMSE_BOUND[name]), rmse
    assert np.all(emax < 5 * np.array(RMSE_BOUND[name])), emax


def test_closed_loop_ppc_stdo_beats_idc_on_the_heavy_joint():
    nominal = RigidBodyModel.from_urdf(TWO_LINK)
    rmse_idc, _ = _closed_loop(make_law("idc", nominal, H, GAINS["idc"]))
    rmse_ppc, _ = _closed_loop(make_law("ppc_stdo", nominal, H, GAINS["ppc_stdo"]))
    assert rmse_ppc[0] < rmse_idc[0] / 3


def test_closed_loop_with_one_extra_cycle_of_transport_delay():
    nominal = RigidBodyModel.from_urdf(TWO_LINK)
    law = make_law("ppc_stdo", nominal, H, GAINS["ppc_stdo"], input_delay_steps=2)
    rmse, _ = _closed_loop(law, plant_delay=1)
    assert np.all(rmse < RMSE_BOUND["ppc_stdo"]), rmse
