"""Compiled kernels (tfvs_cli/tensor/_kernels.py) against their numpy twins, and the switch.

Every test that compares runs the same call twice: once with the kernels (numba) and once with
``tfvs_cli.jit.available`` patched to False, i.e. the numpy reference path. Seeded scenes:
general structure at 7 (the minimum), 9, 30 and 100 points, noise-free and with 1 px noise
(f = 500), a virtual plane through three points, points 1 mm off a plane (the SVD fallback)
and exactly coplanar points (rank-deficient: both paths must raise the same error).
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
from conftest import both_paths, numpy_path, pixel_noise, project, random_three_views

from tfvs_cli import jit
from tfvs_cli.control.base import Observation, Task
from tfvs_cli.control.registry import make_controller
from tfvs_cli.errors import Degenerate
from tfvs_cli.reference import generate_reference
from tfvs_cli.tensor import (
    LinearTensorEstimator,
    TensorNormalizer,
    desired_tensors,
    error_features,
    select_error_elements,
)
from tfvs_cli.tensor.design import DesignTensorEstimator

numba = pytest.importorskip("numba")

AGREE = 1e-10  # compiled vs numpy, any output of the maths (measured <= 7e-12)


@pytest.fixture
def rng():
    return np.random.default_rng(1313)


SCENES = [("general", n, noise) for n in (7, 9, 30, 100) for noise in (0.0, 1 / 500)] + [
    ("virtual_plane", 9, 0.0), ("virtual_plane", 12, 1 / 500)]


@pytest.mark.parametrize("structure,n,noise", SCENES)
def test_linear_estimate_agrees_with_numpy(rng, structure, n, noise):
    for _ in range(15):
        s = random_three_views(rng, n, structure=structure)
        m_c = pixel_noise(rng, s.m_c, noise)
        est = LinearTensorEstimator(s.m_s, s.m_d)
        (T, info), (T_np, info_np) = both_paths(lambda est=est, m_c=m_c: est(m_c, return_info=True))
        np.testing.assert_allclose(T, T_np, rtol=0, atol=AGREE)
        # s_min^2 is a difference of ~1/shift-sized numbers for exact data: compare squares
        assert abs(info.s_min**2 - info_np.s_min**2) <= 1e-12 * info.s_norm**2
        # s_second: on exact data Pt Ginv Pt cancels terms ~ mu1 = 1 / shift, so both carry a
        # relative rounding error ~ eps mu1 / mu2 (measured <= 1.1e-6)
        assert info.s_second == pytest.approx(info_np.s_second, rel=1e-4)
        assert info.s_norm == pytest.approx(info_np.s_norm, rel=1e-12)


def test_near_degenerate_and_degenerate_systems_take_the_numpy_decision(rng):
    """1 mm off a plane: the SVD fallback (numpy) on both paths; on a plane: the same error."""
    sc = random_three_views(rng, 9, structure="planar")
    X = sc.X_s + np.column_stack([np.zeros((9, 2)), 1e-3 * rng.uniform(-1, 1, 9)])
    m_s, m_c, m_d = X / X[:, 2:3], project(sc.c_R_s, sc.c_t_s, X), project(sc.d_R_s, sc.d_t_s, X)
    est = LinearTensorEstimator(m_s, m_d)
    (T, info), (T_np, info_np) = both_paths(lambda est=est, m_c=m_c: est(m_c, return_info=True))
    assert np.array_equal(T, T_np) and info == info_np  # numpy decided both
    planar = LinearTensorEstimator(sc.m_s, sc.m_d)
    for use_numpy in (False, True):
        with numpy_path(use_numpy), pytest.raises(Degenerate, match="rank-deficient"):
            planar(sc.m_c)
    bad = sc.m_c.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        est(bad)


@pytest.mark.parametrize("noise", [0.0, 1 / 500])
def test_normalisation_and_features_agree_with_numpy(rng, noise):
    for _ in range(20):
        s = random_three_views(rng, 9)
        m_c = pixel_noise(rng, s.m_c, noise)
        norm = TensorNormalizer(s.d_R_s, s.d_t_s)
        sel = select_error_elements(s.d_R_s, s.d_t_s)
        T_d, Q_d = desired_tensors(s.d_R_s, s.d_t_s)
        T = LinearTensorEstimator(s.m_s, s.m_d)(m_c)

        def maths(T=T, norm=norm, sel=sel, T_d=T_d, Q_d=Q_d):
            T_bar, Q_bar = norm(T)
            return (T_bar, Q_bar, *error_features(T_bar, Q_bar, T_d, Q_d, sel))

        for a, b in zip(*both_paths(maths), strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-14)


def _task_and_observations(rng, n=9, frames=5, noise=1 / 500):
    """A Task of a seeded scene (F_i = the first view, F_d the third) and a few noisy
    current views on the way."""
    s = random_three_views(rng, n)
    ref = generate_reference(s.m_s, s.m_d)
    Z_d = (s.X_s @ s.d_R_s.T + s.d_t_s)[:, 2]
    task = Task(ref, s.m_d, s.m_s, Z_d)
    obs = [Observation(k, 1 / 30, pixel_noise(rng, s.m_c, noise)) for k in range(frames)]
    return task, obs


@pytest.mark.parametrize("method,params", [
    ("proposed", {}), ("proposed", {"estimator": "design"}),
    ("proposed", {"estimator": "design-gn"}), ("tensor-pose", {}), ("pbvs", {})])
def test_controller_steps_agree_with_numpy(rng, method, params):
    """Whole steps, including the law and d_hat's update over five frames."""
    for _ in range(4):
        task, obs = _task_and_observations(rng)

        def run(task=task, obs=obs):
            ctrl = make_controller(method, task, params)
            return [ctrl.step(o) for o in obs]

        for a, b in zip(*both_paths(run), strict=True):
            np.testing.assert_allclose(a.twist, b.twist, rtol=0, atol=AGREE)
            np.testing.assert_allclose(a.diag.e, b.diag.e, rtol=0, atol=AGREE)
            assert abs(a.error - b.error) <= AGREE
            if method == "proposed":  # d_hat after the update (36) of the frames before
                assert abs(a.diag.d_star_hat - b.diag.d_star_hat) <= AGREE


def test_adaptive_law_kernel_is_the_law_35_36(rng):
    """The compiled law against the written-out (35)-(36), and a singular L_Q handed back."""
    from tfvs_cli.geometry import skew
    from tfvs_cli.tensor import _kernels

    for _ in range(50):
        e_T, e_Q, t_col = rng.normal(size=3), rng.normal(size=6), rng.normal(size=3)
        L_Q = rng.normal(size=(6, 3))
        r, k1, k2, k3, d_hat, dt = rng.uniform(0.2, 2.0, size=6)
        twist, d_new, err, status = _kernels.adaptive_law(e_T, e_Q, L_Q, t_col, r, k1, k2,
                                                          k3, d_hat, dt)
        w = -k2 * np.linalg.solve(L_Q.T @ L_Q, L_Q.T @ e_Q)
        coupling = skew(t_col) @ w
        assert status == 0
        np.testing.assert_allclose(twist, np.concatenate([(-k1 * e_T - d_hat * coupling) / r,
                                                          w]), rtol=0, atol=1e-12)
        assert d_new == pytest.approx(d_hat + dt * k3 * float(e_T @ coupling), abs=1e-12)
        assert err == pytest.approx(np.sqrt(e_T @ e_T + e_Q @ e_Q), abs=1e-12)
    L_Q[:, 2] = L_Q[:, 0]  # rank 2: the numpy path decides (it raises LinAlgError)
    assert _kernels.adaptive_law(e_T, e_Q, L_Q, t_col, r, k1, k2, k3, d_hat, dt)[3] == 1


@pytest.mark.parametrize("refine", [False, True])
@pytest.mark.parametrize("n,noise", [(6, 0.0), (9, 0.0), (9, 1 / 500), (30, 1 / 500)])
def test_design_estimate_agrees_with_numpy(rng, refine, n, noise):
    for _ in range(10):
        s = random_three_views(rng, n)
        m_c = pixel_noise(rng, s.m_c, noise)
        est = DesignTensorEstimator(s.m_s, s.m_d, s.d_R_s, s.d_t_s, refine=refine)
        e, e_np = both_paths(lambda est=est, m_c=m_c: est(m_c))
        for f in ("T_bar", "Q_bar", "c_R_s", "tau"):
            np.testing.assert_allclose(getattr(e, f), getattr(e_np, f), rtol=0, atol=AGREE)
        if noise:
            assert e.conditioning == pytest.approx(e_np.conditioning, rel=1e-6)
        else:  # s1 is rounding noise (LAPACK's and Jacobi's differ): only "large" is shared
            assert min(e.conditioning, e_np.conditioning) > 1e4
        if refine:
            assert e.rms_reprojection == pytest.approx(e_np.rms_reprojection, rel=1e-6,
                                                       abs=1e-13)


# --- the switch ---------------------------------------------------------------------------


def _python(code: str, env_extra: dict | None = None) -> str:
    import os

    env = {**os.environ, **(env_extra or {})}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


_ESTIMATE = """
import sys, warnings
import numpy as np
sys.path.insert(0, {tests!r})
from conftest import random_three_views
from tfvs_cli.tensor import LinearTensorEstimator
s = random_three_views(np.random.default_rng(3), 9)
est = LinearTensorEstimator(s.m_s, s.m_d)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    T = [est(s.m_c) for _ in range(3)]
print(len([w for w in caught if "compiled kernels off" in str(w.message)]),
      "numba" in sys.modules, repr(T[0].ravel().tolist()))
"""


def _estimate_in_subprocess(prelude: str = "", env=None) -> tuple[str, str, str]:
    from pathlib import Path

    tests = str(Path(__file__).resolve().parent)
    return tuple(_python(prelude + _ESTIMATE.format(tests=tests), env).split(" ", 2))


def test_tfvs_jit_0_runs_numpy_without_numba_and_without_warning(rng):
    warned, imported, T = _estimate_in_subprocess(env={"TFVS_JIT": "0"})
    assert (warned, imported) == ("0", "False")
    s = random_three_views(np.random.default_rng(3), 9)
    est = LinearTensorEstimator(s.m_s, s.m_d)
    _, T_np = both_paths(lambda: est(s.m_c))
    assert T == repr(T_np.ravel().tolist())  # the numpy path, bit for bit


def test_missing_numba_runs_numpy_and_warns_once():
    warned, imported, T = _estimate_in_subprocess("import sys\nsys.modules['numba'] = None\n")
    assert warned == "1"  # three estimates, one warning
    warned0, _, T0 = _estimate_in_subprocess(env={"TFVS_JIT": "0"})
    assert T == T0


def test_a_kernel_that_fails_to_compile_switches_the_kernels_off_once(monkeypatch):
    from tfvs_cli.tensor import _kernels

    monkeypatch.setattr(jit, "_state", dict(jit._state))  # restored after the test

    @jit.kernel
    def broken(x):
        return x.no_such_attribute

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert _kernels.run(broken, np.zeros(3)) is None
        assert not jit.available()
        assert _kernels.run(_kernels.features, np.zeros(3)) is None
    assert len(caught) == 1 and "broken failed to compile" in str(caught[0].message)


def test_cli_help_does_not_import_numba():
    out = _python("import sys, tfvs_cli.cli.app, tfvs_cli.tensor, tfvs_cli.control.registry\n"
                  "print('numba' in sys.modules)")
    assert out == "False"


@pytest.mark.parametrize("n,noise", [(6, 0.0), (9, 0.0), (9, 1 / 500), (30, 1 / 500)])
def test_resection_agrees_with_numpy(rng, n, noise):
    from tfvs_cli.tensor.pose import PointPoseEstimator

    for _ in range(15):
        s = random_three_views(rng, n)
        X_d = s.X_s @ s.d_R_s.T + s.d_t_s  # points in F_d; F_c sees them at m_c
        m_c = pixel_noise(rng, s.m_c, noise)
        est = PointPoseEstimator(X_d)
        (R, t), (R_np, t_np) = both_paths(lambda est=est, m_c=m_c: est(m_c))
        np.testing.assert_allclose(R, R_np, rtol=0, atol=AGREE)
        np.testing.assert_allclose(t, t_np, rtol=0, atol=AGREE)
    with pytest.raises(Degenerate, match="rank-deficient resection"):
        p = random_three_views(rng, 9, structure="planar")
        PointPoseEstimator(p.X_s)(p.m_s)


def test_suspended_runs_the_numpy_twins_and_is_described(rng):
    """Replays of logs recorded on the numpy path run inside jit.suspended()."""
    s = random_three_views(rng, 9)
    est = LinearTensorEstimator(s.m_s, s.m_d)
    m_c = pixel_noise(rng, s.m_c, 1 / 500)
    assert jit.describe() == f"numba {numba.__version__}"
    with jit.suspended():
        assert not jit.available() and jit.describe() == "numpy"
        T_suspended = est(m_c)
    _, T_np = both_paths(lambda: est(m_c))
    assert np.array_equal(T_suspended, T_np) and jit.available()


@pytest.mark.parametrize("depth", ["current", "desired", "mean"])
@pytest.mark.parametrize("n,far", [(8, 1.0), (9, 1.0), (30, 1.0), (9, 1e3)])
def test_ibvs_steps_agree_with_numpy(rng, depth, n, far):
    """Compiled IBVS (tfvs_cli.control._kernels) against the numpy step: twist, e, |e| and
    cond(L); ``far`` scales the depths (a far target: nearly vanishing translational columns,
    the pseudo-inverse's cut-off at work)."""
    for _ in range(5):
        s = random_three_views(rng, n)
        ref = generate_reference(s.m_s, s.m_d)
        Z_d = (s.X_s @ s.d_R_s.T + s.d_t_s)[:, 2] * far
        task = Task(ref, s.m_d, s.m_s, Z_d)
        Z_c = (s.X_s @ s.c_R_s.T + s.c_t_s)[:, 2] * far
        obs = Observation(0, 1 / 30, pixel_noise(rng, s.m_c, 1 / 500), Z_c=Z_c)

        def step(task=task, obs=obs):
            return make_controller("ibvs", task, {"depth": depth}).step(obs)

        a, b = both_paths(step)
        np.testing.assert_allclose(a.twist, b.twist, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(a.diag.e, b.diag.e)
        assert a.error == pytest.approx(b.error, rel=1e-12)
        assert a.diag.extra["cond_L"] == pytest.approx(b.diag.extra["cond_L"], rel=1e-9)


def test_ibvs_kernel_hands_back_what_it_does_not_decide(rng):
    from tfvs_cli.control import _kernels as ck
    from tfvs_cli.control.ibvs import point_interaction

    s = random_three_views(rng, 9)
    L_d = np.zeros((18, 6))
    Z = np.ones(9)
    s_d = (s.m_d[:, :2] / s.m_d[:, 2:3]).ravel()
    assert ck.ibvs_step(s.m_c, Z, L_d, s_d, 0, 0.3, 1e-6)[4] == 0
    Z[4] = 0.0  # a point at depth 0: numpy raises Degenerate
    assert ck.ibvs_step(s.m_c, Z, L_d, s_d, 0, 0.3, 1e-6)[4] == 1
    # a singular value at the cut-off: numpy decides whether it is kept
    L = point_interaction(s.m_c, np.ones(9))
    sv = np.linalg.svd(L, compute_uv=False)
    cut = sv[-1] / sv[0]
    assert ck.ibvs_step(s.m_c, np.ones(9), L, s_d, 1, 0.3, cut)[4] == 1
    assert ck.ibvs_step(s.m_c, np.ones(9), L, s_d, 1, 0.3, cut / 10)[4] == 0
