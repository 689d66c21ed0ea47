"""Tests of controller/trajectory.py: the paper's 3D Cartesian curve mapped to joint space."""

from __future__ import annotations

import math
import os
import re
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from controller.trajectory import SINGULAR_VALUE_MIN, Reference, build_reference, check_limits

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / "configs" / "arm6" / "arm6.urdf"
FLANGE = "flange"
H = 0.001


def _default_table() -> dict:
    with open(ROOT / "configs" / "default.toml", "rb") as f:
        return tomllib.load(f)["trajectory"]


def _table(**over) -> dict:
    t = dict(_default_table())
    t.update(laps=1)  # keep the tests fast: one lap at the default speed
    t.update(over)
    return t


@pytest.fixture(scope="module")
def table() -> dict:
    return _table()


@pytest.fixture(scope="module")
def ref(table) -> Reference:
    return build_reference(URDF, FLANGE, table, H)


@pytest.fixture(scope="module")
def model():
    return pin.buildModelFromUrdf(str(URDF))


def _s_of_tau(tau, period, laps, ramp):
    """Independent re-implementation of the documented time scaling (closed form)."""
    w = 2 * math.pi / period
    T = laps * period + ramp
    out = np.empty_like(tau)
    for i, t in enumerate(np.clip(tau, 0.0, T)):
        if t < ramp:
            u = t / ramp
            out[i] = w * ramp * (2.5 * u**4 - 3 * u**5 + u**6)
        elif t > T - ramp:
            u = (T - t) / ramp
            out[i] = 2 * math.pi * laps - w * ramp * (2.5 * u**4 - 3 * u**5 + u**6)
        else:
            out[i] = w * (t - ramp / 2)
    return out


def _curve(s, c, a):
    return np.stack([c[0] + a[0] * np.sin(s), c[1] + a[1] * np.sin(2 * s), c[2] + a[2] * np.cos(s)], axis=-1)


def test_layout_and_start_at_home_at_rest(ref, table):
    N, n = ref.q_rad.shape
    assert n == ref.n_joints == 6
    assert ref.t_s.shape == (N,)
    np.testing.assert_allclose(ref.t_s, np.arange(N) * H, atol=1e-12)
    for a in (ref.q_rad, ref.qd_rad_s, ref.qdd_rad_s2, ref.position_m):
        assert a.dtype == np.float64 and a.flags.c_contiguous and a.shape[0] == N
    assert ref.position_m.shape == (N, 3)
    assert ref.period_s == H
    np.testing.assert_array_equal(ref.q_rad[0], np.asarray(table["home_q_rad"]))
    assert np.all(ref.qd_rad_s[0] == 0.0) and np.all(ref.qdd_rad_s2[0] == 0.0)
    # segment layout: approach, settle of settle_s, curve of laps*period + ramp
    assert 0 < ref.approach_end_index < ref.curve_start_index < N - 1
    assert (ref.curve_start_index - ref.approach_end_index) * H == pytest.approx(table["settle_s"])
    assert (N - 1 - ref.curve_start_index) * H == pytest.approx(
        table["laps"] * table["period_s"] + table["ramp_s"]
    )


def test_sample_views_and_clamp(ref):
    N = ref.t_s.shape[0]
    q, qd, qdd = ref.sample(10)
    assert np.shares_memory(q, ref.q_rad) and np.shares_memory(qdd, ref.qdd_rad_s2)
    np.testing.assert_array_equal(qd, ref.qd_rad_s[10])
    q_end, qd_end, qdd_end = ref.sample(N + 1000)
    np.testing.assert_array_equal(q_end, ref.q_rad[-1])
    assert np.all(qd_end == 0.0) and np.all(qdd_end == 0.0)


def test_fk_reproduces_curve_and_fixed_orientation(ref, table, model):
    data = model.createData()
    fid = model.getFrameId(FLANGE)
    pin.framesForwardKinematics(model, data, np.asarray(table["home_q_rad"], float))
    R0 = data.oMf[fid].rotation.copy()
    kc = ref.curve_start_index
    tau = ref.t_s[kc:] - ref.t_s[kc]
    s = _s_of_tau(tau, table["period_s"], table["laps"], table["ramp_s"])
    p_expected = _curve(s, table["center_m"], table["amplitude_m"])
    np.testing.assert_allclose(ref.position_m[kc:], p_expected, atol=1e-12)
    pos_err = rot_err = 0.0
    for k in range(kc, ref.t_s.shape[0]):
        pin.framesForwardKinematics(model, data, ref.q_rad[k])
        M = data.oMf[fid]
        pos_err = max(pos_err, float(np.linalg.norm(M.translation - p_expected[k - kc])))
        rot_err = max(rot_err, float(np.linalg.norm(pin.log3(R0.T @ M.rotation))))
    assert pos_err <= 1e-8
    assert rot_err <= 1e-8
    # closed curve: starts and ends at the same pose; the curve is genuinely 3-D
    np.testing.assert_allclose(ref.q_rad[kc], ref.q_rad[-1], atol=1e-8)
    assert np.all(np.ptp(p_expected, axis=0) > 1e-2)
    X = p_expected - p_expected.mean(axis=0)
    assert np.linalg.svd(X, compute_uv=False)[-1] > 1e-2 * np.sqrt(len(X))  # not planar
    # before the curve position_m is FK of q_d
    for k in (0, ref.approach_end_index // 2, kc - 1):
        pin.framesForwardKinematics(model, data, ref.q_rad[k])
        np.testing.assert_allclose(ref.position_m[k], data.oMf[fid].translation, atol=1e-12)


def test_time_scaling_cruise_speed(ref, table):
    """During cruise one lap takes exactly period_s (sdot = 2 pi / period)."""
    kc = ref.curve_start_index
    tau = ref.t_s[kc:] - ref.t_s[kc]
    s = _s_of_tau(tau, table["period_s"], table["laps"], table["ramp_s"])
    assert s[0] == 0.0 and s[-1] == pytest.approx(2 * math.pi * table["laps"], abs=1e-12)
    sd = np.gradient(s, H)
    cruise = (tau > table["ramp_s"] + 0.01) & (tau < table["laps"] * table["period_s"] - 0.01)
    np.testing.assert_allclose(sd[cruise], 2 * math.pi / table["period_s"], rtol=1e-9)


def _max_jerk(ref, sl):
    return float(np.max(np.abs(np.diff(ref.qdd_rad_s2[sl], axis=0)))) / H


def test_velocity_matches_central_difference(ref):
    q, qd = ref.q_rad, ref.qd_rad_s
    fd = (q[2:] - q[:-2]) / (2 * H)
    err = np.abs(fd - qd[1:-1])
    # central difference error <= h^2/6 * max|jerk|
    tol = H**2 / 6 * _max_jerk(ref, slice(None)) * 1.05 + 1e-10
    assert err.max() <= tol, (err.max(), tol)


def test_acceleration_matches_central_difference(ref, table):
    qd, qdd = ref.qd_rad_s, ref.qdd_rad_s2
    kc = ref.curve_start_index
    fd = (qd[2:] - qd[:-2]) / (2 * H)
    err = np.abs(fd - qdd[1:-1])  # err[i] is at sample i + 1
    # curve (smooth): O(h^2) with the snap
    snap = np.max(np.abs(np.diff(qdd[kc:], 2, axis=0))) / H**2
    tol_curve = H**2 / 6 * snap * 1.5 + 1e-9
    assert err[kc:].max() <= tol_curve, (err[kc:].max(), tol_curve)
    assert err[kc:].max() < 1e-4
    # ruckig approach: piecewise-constant jerk, a switch of |dj| <= 2 jmax costs dj*h/4
    jmax = float(np.max(table["approach_max_jerk_rad_s3"]))
    assert err[: kc - 1].max() <= jmax * H / 2 * 1.01


def test_continuity_at_segment_boundaries(ref, table):
    vmax = float(np.max(table["approach_max_velocity_rad_s"]))
    amax = float(np.max(table["approach_max_acceleration_rad_s2"]))
    jmax = float(np.max(table["approach_max_jerk_rad_s3"]))
    N = ref.t_s.shape[0]
    ka, kc = ref.approach_end_index, ref.curve_start_index
    for b in (ka, kc):
        for k in (b - 1, b):  # steps k -> k+1 around the boundary
            assert np.max(np.abs(ref.q_rad[k + 1] - ref.q_rad[k])) <= vmax * H + 1e-12
            assert np.max(np.abs(ref.qd_rad_s[k + 1] - ref.qd_rad_s[k])) <= amax * H + 1e-12
            assert np.max(np.abs(ref.qdd_rad_s2[k + 1] - ref.qdd_rad_s2[k])) <= jmax * H * 1.001
    # at rest at the end of the approach, during settle, at the curve start and at the end
    for k in (ka, (ka + kc) // 2, kc, N - 1):
        assert np.max(np.abs(ref.qd_rad_s[k])) < 1e-12
        assert np.max(np.abs(ref.qdd_rad_s2[k])) < 1e-12
    np.testing.assert_array_equal(ref.q_rad[ka : kc + 1], np.broadcast_to(ref.q_rad[kc], (kc + 1 - ka, 6)))
    # no jump anywhere: the whole reference respects the larger of the two jerk levels
    jcurve = _max_jerk(ref, slice(kc, None))
    assert _max_jerk(ref, slice(0, kc + 1)) <= jmax * 1.001
    assert jcurve < 50.0


def test_within_limits(ref, table, model):
    assert np.all(ref.q_rad >= model.lowerPositionLimit)
    assert np.all(ref.q_rad <= model.upperPositionLimit)
    assert np.all(np.abs(ref.qd_rad_s) <= model.velocityLimit)
    kc = ref.curve_start_index
    assert np.max(np.abs(ref.qd_rad_s[:kc])) <= float(np.max(table["approach_max_velocity_rad_s"])) + 1e-9
    assert (
        np.max(np.abs(ref.qdd_rad_s2[:kc])) <= float(np.max(table["approach_max_acceleration_rad_s2"])) + 1e-9
    )
    assert ref.info["min_singular_value"] > SINGULAR_VALUE_MIN


def test_curve_start_outside_workspace_raises():
    with pytest.raises(ValueError, match="IK did not converge"):
        build_reference(URDF, FLANGE, _table(center_m=[0.9, 0.0, 0.3]), 0.002)


def test_curve_leaving_workspace_raises():
    # start (0.5, 0, 0.35) is reachable, x reaches 0.8 m: beyond the arm's reach
    with pytest.raises(ValueError, match="singularity|IK did not converge"):
        build_reference(URDF, FLANGE, _table(center_m=[0.5, 0.0, 0.3], amplitude_m=[0.3, 0.1, 0.05]), 0.002)


def test_velocity_limit_violation_raises():
    with pytest.raises(ValueError, match=r"joint1 velocity .* exceeds its limit 3\.14"):
        build_reference(URDF, FLANGE, _table(period_s=1.5, ramp_s=0.5), 0.002)


def test_joint_limit_violation_raises(tmp_path):
    # same arm with joint1 limited to +-0.3 rad: the default curve needs +-0.42 rad
    text = URDF.read_text()
    text, count = re.subn(
        r'(<joint name="joint1".*?<limit [^>]*?)lower="[^"]*" upper="[^"]*"',
        r'\1lower="-0.3" upper="0.3"',
        text,
        count=1,
        flags=re.S,
    )
    assert count == 1
    urdf = tmp_path / "arm6_narrow.urdf"
    urdf.write_text(text)
    with pytest.raises(
        ValueError,
        match=r"joint joint1 position -?0\.4\d+ rad is (below|above) its "
        r"(lower|upper) limit -?0\.3",
    ):
        build_reference(urdf, FLANGE, _table(), 0.002)


def test_check_limits_names_joint(model):
    q = np.zeros((3, 6))
    q[1, 2] = 0.5  # joint3 upper limit is 0.19198
    with pytest.raises(ValueError, match=r"joint3 position 0\.500000 rad is above its upper limit 0\.191980"):
        check_limits(model, q, np.zeros((3, 6)))


def test_bad_table_raises():
    t = _table()
    del t["settle_s"]
    with pytest.raises(ValueError, match="settle_s"):
        build_reference(URDF, FLANGE, t, H)
    with pytest.raises(ValueError, match="ramp_s"):
        build_reference(URDF, FLANGE, _table(period_s=0.5, ramp_s=1.0), H)


def test_a_cached_reference_is_the_computed_one_bit_for_bit(tmp_path, monkeypatch):
    """The cache returns exactly what the IK computed; other inputs, a torn file or no cache
    directory compute it again."""
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    table, period_s = _table(), 0.004
    computed = build_reference(URDF, FLANGE, table, period_s)
    cached = build_reference(URDF, FLANGE, table, period_s)
    assert (computed.info["cache"], cached.info["cache"]) == ("miss", "hit")
    for name in ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2", "position_m"):
        a, b = getattr(computed, name), getattr(cached, name)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    for name in ("curve_start_index", "curve_end_index", "approach_end_index", "n_joints", "period_s"):
        assert getattr(computed, name) == getattr(cached, name), name
    assert np.array_equal(computed.info["orientation"], cached.info["orientation"])

    assert build_reference(URDF, FLANGE, _table(settle_s=0.25), period_s).info["cache"] == "miss"
    for stored in tmp_path.glob("*.npz"):
        stored.write_bytes(stored.read_bytes()[:1000])  # torn
    again = build_reference(URDF, FLANGE, table, period_s)
    assert again.info["cache"] == "miss" and again.q_rad.tobytes() == computed.q_rad.tobytes()
    monkeypatch.setenv("HIL_CACHE_DIR", "")
    assert build_reference(URDF, FLANGE, table, period_s).info["cache"] == "off"


def test_the_iks_linear_algebra_is_lapacks_and_refuses_a_singular_matrix():
    """kernels.solve_square and damped_least_squares (the IK's, in index order): the numbers of
    numpy's LAPACK and BLAS to rounding, for C- and Fortran-ordered matrices (pinocchio's)."""
    from controller.kernels import damped_least_squares, solve_square

    rng = np.random.default_rng(5)
    for _ in range(200):
        a = rng.normal(size=(6, 6)) + 3.0 * np.eye(6)
        b = rng.normal(size=6)
        for matrix in (a, np.asfortranarray(a)):
            np.testing.assert_allclose(solve_square(matrix, b), np.linalg.solve(a, b), rtol=1e-9, atol=1e-12)
            expected = a.T @ np.linalg.solve(a @ a.T + 0.01 * np.eye(6), b)
            np.testing.assert_allclose(damped_least_squares(matrix, b, 0.01), expected, rtol=1e-9, atol=1e-12)
    singular = np.ones((6, 6))
    with pytest.raises(ZeroDivisionError):
        solve_square(singular, np.ones(6))


def test_the_reference_does_not_depend_on_the_cpus_blas_kernels(tmp_path):
    """The same reference, bit for bit, with OpenBLAS's kernels for two CPU families (its
    OPENBLAS_CORETYPE): LAPACK's solve made the curve differ in the last bits between an Intel and
    an AMD machine, and every lockstep run after it (tests/test_flexible.py's reference log)."""
    import subprocess
    import sys

    script = (
        "import sys, numpy as np\n"
        "from controller.trajectory import build_reference\n"
        f"r = build_reference({str(URDF)!r}, {FLANGE!r}, {_table()!r}, {H!r})\n"
        "np.save(sys.argv[1], np.stack([r.q_rad, r.qd_rad_s, r.qdd_rad_s2]))\n"
    )
    arrays = []
    for core in ("Haswell", "Nehalem"):  # AVX2 and SSE kernels: both run on any x86-64 here
        out = tmp_path / f"{core}.npy"
        env = {**os.environ, "OPENBLAS_CORETYPE": core, "HIL_CACHE_DIR": ""}
        subprocess.run([sys.executable, "-c", script, str(out)], check=True, env=env, cwd=ROOT, timeout=300)
        arrays.append(np.load(out))
    assert arrays[0].tobytes() == arrays[1].tobytes()
