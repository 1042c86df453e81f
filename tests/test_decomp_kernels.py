"""Compiled twins of the baselines' decompositions (tfvs_cli/tensor/_decomp_kernels.py)
against the numpy path.

As in tests/test_kernels.py, every comparison runs the same call with the kernels and with
``tfvs_cli.jit.available`` patched to False. Seeded scenes: general structure at 8, 9, 12
and 30 points and a virtual plane through three points, noise-free and with 1 px noise
(f = 500); planar scenes and pure rotations for the decomposition; degenerate inputs, which
both paths must reject with the same error.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import both_paths, numpy_path, pixel_noise, random_three_views

from tfvs_cli.control.base import Observation, Task
from tfvs_cli.control.pbvs import pbvs_twist
from tfvs_cli.control.registry import make_controller
from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import so3_exp
from tfvs_cli.reference import generate_reference
from tfvs_cli.tensor import LinearTensorEstimator, _decomp_kernels
from tfvs_cli.tensor.homography import (
    EPIPOLAR_DISCRIMINATION,
    PURE_ROTATION_GAP,
    HomographyDecomposer,
    VirtualPlaneEstimator,
    decompose_homography,
)
from tfvs_cli.tensor.pose import (
    EPIPOLE_RANK_TOL,
    SLICE_RANK_TOL,
    TensorPoseEstimator,
    pose_from_tensor,
)

numba = pytest.importorskip("numba")

AGREE = 1e-10  # compiled vs numpy (measured <= 1e-11 on the twists)


@pytest.fixture
def rng():
    return np.random.default_rng(2718)


def _task_and_observations(rng, n, structure, noise, frames=5, weights=None):
    s = random_three_views(rng, n, structure=structure)
    ref = generate_reference(s.m_s, s.m_d)
    Z_d = (s.X_s @ s.d_R_s.T + s.d_t_s)[:, 2]
    task = Task(ref, s.m_d, s.m_s, Z_d)
    obs = [Observation(k, 1 / 30, pixel_noise(rng, s.m_c, noise), weights=weights)
           for k in range(frames)]
    return task, obs


SCENES = [("general", n, noise) for n in (8, 9, 12, 30) for noise in (0.0, 1 / 500)] + [
    ("virtual_plane", 9, 0.0), ("virtual_plane", 12, 1 / 500)]
METHODS = [("2.5d", {}), ("2.5d", {"control_point": 4}), ("2.5d", {"estimator": "dlt"}),
           ("homography", {}), ("tensor-pose", {}), ("pbvs", {})]


@pytest.mark.parametrize("method,params", METHODS)
@pytest.mark.parametrize("structure,n,noise", SCENES)
def test_controller_steps_agree_with_numpy(rng, method, params, structure, n, noise):
    """Whole steps over five frames (the first without a scale prior: numpy), diagnostics
    included."""
    for _ in range(4):
        task, obs = _task_and_observations(rng, n, structure, noise)

        def run(task=task, obs=obs):
            ctrl = make_controller(method, task, params)
            return [ctrl.step(o) for o in obs]

        for a, b in zip(*both_paths(run), strict=True):
            np.testing.assert_allclose(a.twist, b.twist, rtol=0, atol=AGREE)
            np.testing.assert_allclose(a.diag.e, b.diag.e, rtol=0, atol=AGREE)
            for key, value in b.diag.extra.items():  # c_t_s / d* reaches ~10 here: relative
                np.testing.assert_allclose(a.diag.extra[key], value, rtol=AGREE, atol=AGREE)


@pytest.mark.parametrize("method,params", [("2.5d", {"plane": (0, 1, 2)}), ("tensor-pose", {})])
def test_partial_visibility_steps_agree_with_numpy(rng, method, params):
    w = np.ones(12)
    w[[5, 9]] = 0.0
    w[7] = 0.4
    for _ in range(4):
        task, obs = _task_and_observations(rng, 12, "general", 1 / 500, weights=w)

        def run(task=task, obs=obs):
            ctrl = make_controller(method, task, params)
            return [ctrl.step(o) for o in obs]

        for a, b in zip(*both_paths(run), strict=True):
            np.testing.assert_allclose(a.twist, b.twist, rtol=0, atol=AGREE)


def test_svd_agrees_with_lapack(rng):
    for shape in ((3, 3), (6, 6), (4, 6), (9, 6)):
        for _ in range(20):
            A = rng.normal(size=shape)
            s, V, AV = _decomp_kernels._svd(A)
            s_np, Vt = np.linalg.svd(A)[1:]
            k = len(s_np)
            np.testing.assert_allclose(s[:k], s_np, rtol=0, atol=1e-13)
            np.testing.assert_allclose(np.abs(V[:, :k].T @ Vt[:k].T), np.eye(k), atol=1e-12)
            np.testing.assert_allclose(AV, A @ V, atol=1e-13)


def _homography(rng, structure, rotation_only=False):
    s = random_three_views(rng, 9, structure=structure)
    R = so3_exp(rng.normal(0, 0.3, 3))
    t = np.zeros(3) if rotation_only else rng.normal(0, 0.2, 3)
    n = np.array([rng.normal(0, 0.2), rng.normal(0, 0.2), 1.0])
    n /= np.linalg.norm(n)
    H = R + np.outer(t, n) / rng.uniform(1.0, 2.0)
    X = s.X_s
    Y = X @ R.T + t
    m_src, m_dst = X / X[:, 2:3], Y / Y[:, 2:3]
    return H, m_src, m_dst


@pytest.mark.parametrize("structure", ["general", "planar", "virtual_plane"])
@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_decomposition_agrees_with_numpy(rng, structure, scale):
    n_ref = np.array([0.1, -0.2, 1.0])
    ran = 0
    for _ in range(30):
        H, m_src, m_dst = _homography(rng, structure)
        m_dst = pixel_noise(rng, m_dst, 1 / 500)
        dec = HomographyDecomposer(m_src, n_ref)
        a, b = both_paths(lambda dec=dec, H=H, m_dst=m_dst: dec(scale * H, m_dst))
        for x, y in ((a.R, b.R), (a.t_over_d, b.t_over_d), (a.n, b.n)):
            np.testing.assert_allclose(x, y, rtol=0, atol=AGREE)
        ref = decompose_homography(scale * H, m_src, m_dst, n_ref)
        np.testing.assert_allclose(b.R, ref.R, rtol=0, atol=0)
        out = _decomp_kernels.decompose(scale * H, dec._m, dec._b, m_dst, n_ref,
                                        PURE_ROTATION_GAP, EPIPOLAR_DISCRIMINATION)
        ran += out[3] == 0
    assert ran >= 25  # the kernel decides nearly everywhere


def test_pure_rotation_agrees_and_the_threshold_band_goes_to_numpy(rng):
    H, m_src, m_dst = _homography(rng, "general", rotation_only=True)
    dec = HomographyDecomposer(m_src)
    a, b = both_paths(lambda: dec(H, m_dst))
    np.testing.assert_allclose(a.R, b.R, rtol=0, atol=AGREE)
    assert np.array_equal(a.t_over_d, b.t_over_d) and np.array_equal(a.n, b.n)
    # H = R diag(1 + eps, 1, 1 - eps): s1^2 - s3^2 = 4 eps, at the threshold for
    # eps = gap / 4
    eps = PURE_ROTATION_GAP / 4
    H_band = H @ np.diag([1.0 + eps, 1.0, 1.0 - eps])
    out = _decomp_kernels.decompose(H_band, dec._m, dec._b, m_dst, dec.n_ref,
                                    PURE_ROTATION_GAP, EPIPOLAR_DISCRIMINATION)
    assert out[3] == 1
    a, b = both_paths(lambda: dec(H_band, m_dst))
    assert np.array_equal(a.R, b.R) and np.array_equal(a.n, b.n)
    # just outside the band the kernel decides, as numpy does (n_ref off the axes: the
    # two candidate normals are then not equally close to it)
    dec = HomographyDecomposer(m_src, n_ref=[0.1, -0.2, 1.0])
    for f in (0.9, 1.1):
        H_near = H @ np.diag([1.0 + f * eps, 1.0, 1.0 - f * eps])
        out = _decomp_kernels.decompose(H_near, dec._m, dec._b, m_dst, dec.n_ref,
                                        PURE_ROTATION_GAP, EPIPOLAR_DISCRIMINATION)
        assert out[3] == 0
        a, b = both_paths(lambda H_near=H_near, dec=dec: dec(H_near, m_dst))
        np.testing.assert_allclose(a.R, b.R, rtol=0, atol=AGREE)
        assert (a.t_over_d @ a.t_over_d == 0) == (b.t_over_d @ b.t_over_d == 0)


def test_decomposition_rejects_what_numpy_rejects(rng):
    H, m_src, m_dst = _homography(rng, "general")
    dec = HomographyDecomposer(m_src)
    for bad, match in ((np.outer([1.0, 2.0, 3.0], [0.0, 0.0, 1.0]), "rank < 2"),
                       (np.full((3, 3), np.nan), "finite")):
        for use_kernels in (True, False):
            with numpy_path(not use_kernels):
                with pytest.raises((Degenerate, ValueError), match=match):
                    dec(bad, m_dst)


@pytest.mark.parametrize("noise", [0.0, 1 / 500])
def test_virtual_plane_with_a_prior_agrees_with_numpy(rng, noise):
    ran = 0
    for _ in range(30):
        s = random_three_views(rng, 9, structure="virtual_plane")
        est = VirtualPlaneEstimator(s.m_d, plane=(0, 1, 2))
        m_c = pixel_noise(rng, s.m_c, noise)
        scales0 = est(m_c).scales * rng.uniform(0.9, 1.1, 3)
        a, b = both_paths(lambda est=est, m_c=m_c, scales0=scales0: est(m_c, scales0))
        np.testing.assert_allclose(a.H, b.H, rtol=0, atol=AGREE)
        np.testing.assert_allclose(a.scales, b.scales, rtol=0, atol=AGREE)
        out = _decomp_kernels.virtual_plane(m_c, est._plane_idx, est._rest_idx, est.p,
                                            est.M_s_inv, scales0, 200, 100.0, 1e-9)
        ran += out[2] == 0
    assert ran == 30


def test_virtual_plane_rejects_collinear_reference_points_on_both_paths(rng):
    s = random_three_views(rng, 9)
    est = VirtualPlaneEstimator(s.m_d, plane=(0, 1, 2))
    m_c = s.m_c.copy()
    m_c[2] = 0.5 * (m_c[0] + m_c[1])
    for use_kernels in (True, False):
        with numpy_path(not use_kernels):
            with pytest.raises(Degenerate, match="collinear"):
                est(m_c, np.ones(3))


@pytest.mark.parametrize("n,noise", [(7, 0.0), (9, 0.0), (9, 1 / 500), (30, 1 / 500)])
def test_tensor_pose_agrees_with_numpy(rng, n, noise):
    ran = 0
    for _ in range(20):
        s = random_three_views(rng, n)
        m_c = pixel_noise(rng, s.m_c, noise)
        T = LinearTensorEstimator(s.m_s, s.m_d)(m_c)
        d_t = s.d_t_s / np.linalg.norm(s.d_t_s)
        est = TensorPoseEstimator(s.d_R_s, d_t, s.m_s)
        a, b = both_paths(lambda est=est, T=T, m_c=m_c: est(T, m_c))
        for f in ("c_R_s", "c_t_s", "c_R_d", "c_t_d"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=AGREE)
        for f in ("e_c", "e_d"):  # defined up to sign
            x, y = getattr(a, f), getattr(b, f)
            np.testing.assert_allclose(x * np.sign(x @ y), y, rtol=0, atol=AGREE)
        assert (a.n_in_front, a.n_in_front_runner_up) == (b.n_in_front,
                                                          b.n_in_front_runner_up)
        b_ref = pose_from_tensor(T, s.d_R_s, d_t, s.m_s, m_c)
        assert np.array_equal(b.c_R_s, b_ref.c_R_s)
        out = _decomp_kernels.tensor_pose(T, est.d_R_s, est.d_t_s, est._m_s, m_c,
                                          SLICE_RANK_TOL, EPIPOLE_RANK_TOL)
        ran += out[7] == 0
    assert ran == 20


def test_tensor_pose_at_the_reference_view_raises_on_both_paths(rng):
    """F_c = F*: every slice of (1), ``T_(j) = e_j d_t_s^T``, has rank 1; the kernel leaves
    it to numpy, which raises."""
    s = random_three_views(rng, 9)
    T = np.eye(3)[:, :, None] * s.d_t_s[None, None, :]
    est = TensorPoseEstimator(s.d_R_s, s.d_t_s / np.linalg.norm(s.d_t_s), s.m_s)
    for use_kernels in (True, False):
        with numpy_path(not use_kernels):
            with pytest.raises(Degenerate, match="epipole"):
                est(T, s.m_s)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-6, 0.3, 2.9, 3.0, np.pi - 1e-7, np.pi])
def test_pbvs_law_agrees_with_numpy_at_every_angle(rng, angle):
    """so3_log's branches: the series below 1e-6 rad, the general one, and near pi (cos
    below -0.99: the kernel leaves it to numpy)."""
    for _ in range(5):
        u = rng.normal(size=3)
        R = so3_exp(angle * u / np.linalg.norm(u))
        t = rng.normal(size=3)
        (tw, e), (tw_np, e_np) = both_paths(lambda R=R, t=t: pbvs_twist(R, t, 0.3, 0.5))
        np.testing.assert_allclose(tw, tw_np, rtol=0, atol=1e-14)
        np.testing.assert_allclose(e, e_np, rtol=0, atol=1e-14)
    status = _decomp_kernels.pbvs_law(R, t, 0.3, 0.5, 1e-6)[2]
    assert status == (1 if 0.5 * (np.trace(R) - 1) <= -0.99 else 0)
