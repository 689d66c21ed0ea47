"""Identification pipeline: regressor, base parameters, excitation, OLS/WLS, model file (offline)."""

from __future__ import annotations

import json
import time
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from controller.blas import single_threaded_blas
from controller.excitation import (
    ExcitationLimits,
    FourierExcitation,
    excitation_condition_number,
    optimise_excitation,
)
from controller.friction import FrictionModel
from controller.identification import identify, validate
from controller.measurements import ProcessingOptions
from controller.model_file import load_model_file, read_model_file, save_model_file
from controller.regressor import (
    PARAMS_PER_JOINT,
    compute_base_parameters,
    nominal_standard_parameters,
    stacked_standard_regressor,
    standard_parameter_names,
    standard_regressor,
)
from controller.synthetic_measurements import SensorModel, synthesize_measurements

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / "configs" / "arm6" / "arm6.urdf"
DRIVES = ROOT / "configs" / "arm6" / "drives.toml"


# ------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def nominal() -> pin.Model:
    return pin.buildModelFromUrdf(str(URDF))


@pytest.fixture(scope="module")
def drives() -> dict:
    return tomllib.loads(DRIVES.read_text())


@pytest.fixture(scope="module")
def plant(nominal, drives):
    """The emulated plant as drives.toml describes it: URDF + armature N²·Ir + friction (4)."""
    d = drives["drive"]
    m = pin.Model(nominal)
    m.armature = np.array([x["gear_ratio"] ** 2 * x["rotor_inertia_kgm2"] for x in d])
    fr = [np.array([x[k] for x in d]) for k in ("fv1", "fv2", "fc", "fo")]
    return m, FrictionModel(*fr), FrictionModel(*fr, sign_velocity_rad_s=0.01)


@pytest.fixture(scope="module")
def sensor(drives) -> SensorModel:
    d, nz = drives["drive"], drives["noise"]
    return SensorModel(
        counts_per_rad=np.array([x["encoder_counts_per_rev"] * x["gear_ratio"] / (2 * np.pi) for x in d]),
        torque_per_permille=np.array([x["rated_torque_mnm"] * 1e-3 * x["gear_ratio"] / 1000 for x in d]),
        position_counts_std=nz["position_counts_std"],
        velocity_std=nz["velocity_rad_s_std"],
        torque_permille_std=nz["torque_permille_std"],
    )


@pytest.fixture(scope="module")
def limits(nominal) -> ExcitationLimits:
    return ExcitationLimits.from_pin_model(
        nominal, qdd_max=6.0, position_margin_rad=0.2, velocity_fraction=0.8
    )


@pytest.fixture(scope="module")
def base(nominal):
    with single_threaded_blas():
        return compute_base_parameters(nominal)


OPTIMISATION_EVALUATIONS = 600  # stops the optimisation (it converges after thousands)


def _optimise(nominal, limits, base):
    """A short optimisation of the shipped excitation's shape, stopped by its evaluation budget."""
    return optimise_excitation(
        nominal,
        limits,
        harmonics=5,
        base_frequency_hz=0.1,
        seed=0,
        periods=2,
        base=base,
        random_starts=6,
        refine=1,
        max_evaluations=OPTIMISATION_EVALUATIONS,
    )


@pytest.fixture(scope="module")
def optimised(nominal, limits, base):
    t0 = time.perf_counter()
    exc = _optimise(nominal, limits, base)
    return exc, time.perf_counter() - t0


# ------------------------------------------------------------------------------------ regressor
def test_parameter_names_follow_pinocchio_order(nominal):
    names = standard_parameter_names(nominal)
    assert len(names) == PARAMS_PER_JOINT * 6
    assert names[30:45] == [
        "link3.m",
        "link3.mcx",
        "link3.mcy",
        "link3.mcz",
        "link3.Ixx",
        "link3.Ixy",
        "link3.Iyy",
        "link3.Ixz",
        "link3.Iyz",
        "link3.Izz",
        "joint3.armature",
        "joint3.fv1",
        "joint3.fv2",
        "joint3.fc",
        "joint3.fo",
    ]
    pi = nominal_standard_parameters(nominal)
    assert np.array_equal(pi[30:40], nominal.inertias[3].toDynamicParameters())


@pytest.mark.parametrize("sign_velocity", [0.0, 0.01])
def test_standard_regressor_reproduces_rnea_armature_friction(plant, sign_velocity):
    m, fr, _ = plant
    fr = FrictionModel(fr.fv1, fr.fv2, fr.fc, fr.fo, sign_velocity)
    pi = nominal_standard_parameters(m, friction=fr)
    d = m.createData()
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, qd, qdd = rng.uniform(-3, 3, 6), rng.normal(size=6), rng.normal(size=6)
        y = standard_regressor(m, q, qd, qdd, sign_velocity)
        ref = pin.rnea(m, d, q, qd, qdd) + fr.torque(qd)
        assert np.allclose(y @ pi, ref, rtol=0, atol=1e-12 * (1 + np.abs(ref).max()))
        # friction block = FrictionModel.regressor, armature block = diag(qdd)
        fcols = [PARAMS_PER_JOINT * j + 11 + k for j in range(6) for k in range(4)]
        assert np.array_equal(y[:, fcols], fr.regressor(qd))
        assert np.array_equal(y[:, [PARAMS_PER_JOINT * j + 10 for j in range(6)]], np.diag(qdd))
        ys = stacked_standard_regressor(m, q[None], qd[None], qdd[None], sign_velocity)
        assert np.array_equal(ys, y)


# ------------------------------------------------------------------------------------ base parameters
def test_base_parameter_count_equals_numerical_rank(nominal, base):
    rng = np.random.default_rng(42)  # samples independent of the ones the base set was built from
    N = 300
    W = stacked_standard_regressor(
        nominal, rng.uniform(-np.pi, np.pi, (N, 6)), rng.normal(size=(N, 6)), rng.normal(size=(N, 6))
    )
    norms = np.linalg.norm(W, axis=0)
    nz = norms > 1e-12 * norms.max()
    Ws = W[:, nz] / norms[nz]
    s = np.linalg.svd(Ws, compute_uv=False)
    tol = max(Ws.shape) * np.finfo(float).eps * 1e3
    assert base.base_parameter_count == int(np.sum(s > tol * s[0])) == 65
    # structural dependencies: W_dep = W_ind·β on the fresh samples
    assert np.abs(W[:, base.dependent] - W[:, base.independent] @ base.beta).max() < 1e-9 * np.abs(W).max()
    assert len(base.unidentifiable) == 11 and "link1.m" in base.unidentifiable
    # the 1.5708 ≈ π/2 artefact: exactly one weak base parameter
    assert [base.names[i] for i in np.flatnonzero(base.weak)] == ["link2.Izz"]
    comb = dict(zip(base.names, base.combination_strings()))
    assert comb["joint1.armature"].startswith("joint1.armature + link1.Izz + link2.Iyy + 0.00286225*link3.m")
    assert comb["joint3.fc"] == "joint3.fc"


# ------------------------------------------------------------------------------------ excitation
def test_fourier_excitation_derivatives_and_rest(limits):
    exc = FourierExcitation.random(limits, harmonics=5, base_frequency_hz=0.1, periods=2, seed=1)
    t = np.linspace(0.0, exc.duration, 20001)
    q, qd, qdd = exc.sample(t)
    h = t[1] - t[0]
    assert np.allclose(np.gradient(q, h, axis=0)[1:-1], qd[1:-1], atol=1e-5)
    assert np.allclose(np.gradient(qd, h, axis=0)[1:-1], qdd[1:-1], atol=1e-5)
    for tt in (0.0, exc.duration):
        _, v, a = exc.sample(tt)
        assert np.abs(v).max() < 1e-12 and np.abs(a).max() < 1e-12
    assert np.allclose(exc.sample(exc.duration)[0], exc.start_position, atol=1e-12)
    exc.check_limits(limits)
    with pytest.raises(ValueError, match="rest"):
        FourierExcitation(exc.a + 0.1, exc.b, exc.q0, 0.1)


def test_optimised_excitation(nominal, limits, base, optimised):
    exc, _ = optimised
    assert exc.meta["stopped_by"] == "evaluations"
    assert exc.meta["evaluations"] == OPTIMISATION_EVALUATIONS
    exc.check_limits(limits)
    e = exc.extremes(20000)  # one limit active per joint (largest signal-to-noise)
    assert np.all(
        np.isclose(e["qd_max"] / limits.qd_max, 1, atol=1e-6)
        | np.isclose(e["qdd_max"] / limits.qdd_max, 1, atol=1e-6)
        | np.isclose((e["q_max"] - e["q_min"]) / (limits.q_max - limits.q_min), 1, atol=1e-6)
    )
    c = excitation_condition_number(nominal, exc, base)
    assert c == pytest.approx(exc.meta["condition_number"], rel=1e-9)
    c_random = excitation_condition_number(nominal, FourierExcitation.random(limits, seed=0), base)
    assert c < 200 and c < c_random
    assert FourierExcitation.from_dict(json.loads(json.dumps(exc.to_dict()))).to_dict() == exc.to_dict()


def test_an_evaluation_budget_gives_the_same_excitation_every_time(nominal, limits, base, optimised):
    """What a wall-clock budget did not: the same seed and budget, the same coefficients (hil
    identify's model then depends on the seed alone, not on how fast the machine was)."""
    again = _optimise(nominal, limits, base)
    first, second = (
        {**e.to_dict(), "meta": {k: v for k, v in e.meta.items() if k != "elapsed_s"}}
        for e in (optimised[0], again)
    )
    assert second == first


# ------------------------------------------------------------------------------------ identification
def _rel_err(est, true, scale):
    return np.abs(est - true) / np.maximum(np.abs(true), scale)


def test_exact_data_recovers_parameters_to_numerical_precision(nominal, plant, limits, base):
    m_true, fr_exact, _ = plant
    exc = FourierExcitation.random(limits, seed=3)
    s = synthesize_measurements(m_true, fr_exact, exc.sample, exc.duration, rate_hz=100.0)
    res = identify(s, nominal, base=base, options=ProcessingOptions.exact(1e-9), sign_velocity_rad_s=0.0)
    true_b = base.base_values(nominal_standard_parameters(m_true, friction=fr_exact))
    est = base.estimated
    assert _rel_err(res.base_values[est], true_b[est], 1e-6).max() < 1e-8
    assert _rel_err(res.friction.to_vector(), fr_exact.to_vector(), 1e-6).max() < 1e-8
    assert _rel_err(res.armature, m_true.armature, 1e-6).max() < 1e-8
    assert res.violations == []
    assert res.fit_nrmse_wls.max() < 1e-10


def test_identified_model_is_exactly_base_regressor_times_base_values(nominal, plant, limits, base):
    m_true, fr_exact, _ = plant
    # a truth with perturbed (physical) inertias: base parameters differ from the URDF's
    mt = pin.Model(m_true)
    rng = np.random.default_rng(7)
    for j in range(1, 7):
        inert = mt.inertias[j]
        mt.inertias[j] = pin.Inertia(
            inert.mass * rng.uniform(0.8, 1.2),
            inert.lever + rng.uniform(-0.01, 0.01, 3),
            inert.inertia * rng.uniform(0.8, 1.2),
        )
    exc = FourierExcitation.random(limits, seed=4)
    s = synthesize_measurements(mt, fr_exact, exc.sample, exc.duration, rate_hz=100.0)
    res = identify(s, nominal, base=base, options=ProcessingOptions.exact(1e-9), sign_velocity_rad_s=0.0)
    model = res.to_model()
    for _ in range(10):
        q, qd, qdd = rng.uniform(-3, 3, 6), rng.normal(size=6), rng.normal(size=6)
        yb = standard_regressor(nominal, q, qd, qdd)[:, base.independent]
        tau = model.inverse_dynamics(q, qd, qdd)
        assert np.allclose(tau, yb @ res.base_values, rtol=0, atol=1e-10 * (1 + np.abs(tau).max()))
    # the only parameter not resolvable is link2.Izz vs joint2.armature (weak): the data are still
    # reproduced to the 3.7e-6 rad URDF-rounding level
    assert res.fit_nrmse_wls.max() < 1e-6


def test_idle_joint_is_refused(nominal, plant, limits, base, sensor):
    m_true, _, fr_plant = plant
    exc = FourierExcitation.random(limits, seed=5)
    a, b = exc.a.copy(), exc.b.copy()
    a[2] = 0.0
    b[2] = 0.0
    idle = FourierExcitation(a, b, exc.q0, exc.base_frequency_hz)
    s = synthesize_measurements(m_true, fr_plant, idle.sample, idle.duration, sensor=sensor, seed=1)
    with pytest.raises(ValueError, match=r"rank-deficient: rank \d+ found, 64 expected") as ei:
        identify(s, nominal, base=base)
    msg = str(ei.value)
    assert "joint3.armature" in msg and "joint3.fc" in msg and "joints that do not move: joint3" in msg


@pytest.fixture(scope="module")
def noisy_result(nominal, plant, sensor, base, optimised, limits):
    m_true, _, fr_plant = plant
    exc, _ = optimised
    train = synthesize_measurements(m_true, fr_plant, exc.sample, exc.duration, sensor=sensor, seed=11)
    other = FourierExcitation.random(limits, seed=12, periods=1)
    test = synthesize_measurements(m_true, fr_plant, other.sample, other.duration, sensor=sensor, seed=12)
    res = identify(train, nominal, base=base)
    nrmse = validate(res, test)
    return res, nrmse


def test_noisy_quantised_data_validate_on_other_excitation(plant, noisy_result):
    m_true, _, fr_plant = plant
    res, nrmse = noisy_result
    assert np.all(nrmse < 0.05), nrmse
    assert res.sign_velocity_rad_s == 0.01  # the plant's tanh(qd/0.01), found by the scan
    err = np.abs(res.friction.to_vector() - fr_plant.to_vector()).reshape(6, 4)
    ref = fr_plant.to_vector().reshape(6, 4)
    assert np.all(err[:, [0, 2]] < 0.02 * ref[:, [0, 2]])  # fv1, fc within 2 %
    assert np.all(err[:, [1, 3]] < 0.01)  # fv2 [N·m·s²/rad²], fo [N·m]
    assert np.all(np.abs(res.armature - m_true.armature) < 0.02 * m_true.armature)
    assert np.all(res.fit_nrmse_wls < 0.02)


# ------------------------------------------------------------------------------------ model file
def test_model_file_round_trip(tmp_path, nominal, noisy_result):
    res, _ = noisy_result
    path = tmp_path / "models" / "arm6_identified.json"
    save_model_file(path, res, URDF)
    doc = read_model_file(path)
    assert (
        doc["urdf"]["path"].endswith("configs/arm6/arm6.urdf") and not Path(doc["urdf"]["path"]).is_absolute()
    )
    assert len(doc["base_parameters"]) == 65 and doc["validation_nrmse"] == [
        float(x) for x in res.validation_nrmse
    ]
    loaded = load_model_file(path)
    direct = res.to_model()
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, qd, qdd = rng.uniform(-3, 3, 6), rng.normal(size=6), rng.normal(size=6)
        a, b = loaded.inverse_dynamics(q, qd, qdd), direct.inverse_dynamics(q, qd, qdd)
        assert np.abs(a - b).max() <= 1e-12 * (1 + np.abs(b).max())
        assert np.abs(loaded.mass_matrix(q) - direct.mass_matrix(q)).max() <= 1e-12
    assert loaded.friction == direct.friction
    assert np.array_equal(loaded.pin_model.armature, direct.pin_model.armature)
    assert load_model_file(path, urdf_path=URDF).friction == direct.friction


def test_model_file_errors(tmp_path, noisy_result):
    res, _ = noisy_result
    path = tmp_path / "m.json"
    save_model_file(path, res, URDF)
    doc = json.loads(path.read_text())

    def write(d):
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(d))
        return p

    with pytest.raises(ValueError, match="'format_version' is 2"):
        load_model_file(write({**doc, "format_version": 2}))
    with pytest.raises(ValueError, match="'format' is 'other'"):
        load_model_file(write({**doc, "format": "other"}))
    with pytest.raises(ValueError, match="urdf.sha256"):
        load_model_file(write({**doc, "urdf": {**doc["urdf"], "sha256": "0" * 64}}))
    sp = dict(doc["standard_parameters"])
    del sp["link4.Ixy"]
    with pytest.raises(ValueError, match=r"missing \['link4.Ixy'\]"):
        load_model_file(write({**doc, "standard_parameters": sp}))
    fc = list(doc["friction"]["fc"])
    fc[2] = 0.0
    with pytest.raises(
        ValueError, match=r"friction.fc\[2\] = 0.0 differs from standard_parameters\['joint3.fc'\]"
    ):
        load_model_file(write({**doc, "friction": {**doc["friction"], "fc": fc}}))
    sp = dict(doc["standard_parameters"])
    sp["link3.Izz"] += 1.0
    with pytest.raises(ValueError, match="does not match its combination"):
        load_model_file(write({**doc, "standard_parameters": sp}))
