"""Homography estimation/decomposition and explicit pose (tensor, resection) on seeded scenes."""

import numpy as np
import pytest
from conftest import TOL, project, random_three_views

from tfvs_cli.tensor import estimate_tensor, tensor_from_poses
from tfvs_cli.tensor.homography import (
    decompose_homography,
    depth_ratio,
    estimate_homography,
    estimate_homography_virtual_plane,
    homography_solutions,
    widest_triangle,
)
from tfvs_cli.tensor.pose import pose_from_points, pose_from_tensor, tensor_epipoles


@pytest.fixture
def rng():
    return np.random.default_rng(2012)


def _two_views(rng, structure):
    """Source view F*, destination F_c of a factory scene with a plane: (s, m1, m2)."""
    s = random_three_views(rng, 12, structure=structure, rot_std=0.25)
    return s, s.m_s, s.m_c


@pytest.mark.parametrize("seed", range(5))
def test_planar_homography_is_euclidean_and_decomposes_to_truth(seed):
    rng = np.random.default_rng(seed)
    s, m1, m2 = _two_views(rng, "planar")
    X, R, t, n, d = s.X_s, s.c_R_s, s.c_t_s, s.plane_n, s.plane_d
    H_true = R + np.outer(t, n) / d
    for H in (estimate_homography(m1, m2), estimate_homography_virtual_plane(m1, m2)):
        np.testing.assert_allclose(H, H_true, atol=TOL["pose"])
        sols = homography_solutions(H)
        assert len(sols) == 4
        # positive depth keeps at most two (the true one among them)
        assert 1 <= sum(int(np.all(m1 @ s.n > 0)) for s in sols) <= 2
        sol = decompose_homography(H, m1, n_ref=n + rng.normal(0, 0.05, 3))
        np.testing.assert_allclose(sol.R, R, atol=TOL["pose"])
        np.testing.assert_allclose(sol.t_over_d, t / d, atol=TOL["pose"])
        np.testing.assert_allclose(sol.n, n, atol=TOL["pose"])
        # every solution reproduces H exactly
        for sol in sols:
            np.testing.assert_allclose(sol.R + np.outer(sol.t_over_d, sol.n), H, atol=1e-12)
    # depth ratios Z2 / Z1 of plane points are exact
    Z1, Z2 = X[:, 2], (X @ R.T + t)[:, 2]
    np.testing.assert_allclose(depth_ratio(H_true, m1, m2), Z2 / Z1, rtol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_virtual_plane_homography_of_non_coplanar_points(seed):
    rng = np.random.default_rng(100 + seed)
    s, m1, m2 = _two_views(rng, "virtual_plane")
    R, t, n, d = s.c_R_s, s.c_t_s, s.plane_n, s.plane_d
    H = estimate_homography_virtual_plane(m1, m2, plane=(0, 1, 2))
    np.testing.assert_allclose(H, R + np.outer(t, n) / d, atol=TOL["pose"])
    # The epipolar residual of the off-plane points picks the true solution even against a
    # misleading reference normal (the normal of the other physically valid solution).
    valid = [sol for sol in homography_solutions(H) if np.all(m1 @ sol.n > 0)]
    wrong = max(valid, key=lambda sol: np.linalg.norm(sol.n - n))
    sol = decompose_homography(H, m1, m2, n_ref=wrong.n)
    np.testing.assert_allclose(sol.R, R, atol=TOL["pose"])
    np.testing.assert_allclose(sol.n, n, atol=TOL["pose"])
    # the least-squares DLT is not a plane homography on such a scene
    assert np.abs(estimate_homography(m1, m2) - H).max() > 1e-3


def test_virtual_plane_homography_at_pure_rotation_and_identity(rng):
    s, m1, _ = _two_views(rng, "virtual_plane")
    X, R = s.X_s, s.c_R_s
    np.testing.assert_allclose(estimate_homography_virtual_plane(m1, m1), np.eye(3), atol=1e-10)
    H = estimate_homography_virtual_plane(m1, project(R, np.zeros(3), X))
    np.testing.assert_allclose(H, R, atol=1e-10)
    sols = homography_solutions(H)  # t = 0: the rotation (one solution, or four equal ones)
    for sol in sols:
        np.testing.assert_allclose(sol.R, R, atol=1e-9)
        assert np.linalg.norm(sol.t_over_d) < 1e-9


def test_widest_triangle():
    m = np.array([[0, 0, 1], [1, 0, 1], [0.5, 0.1, 1], [0, 1, 1], [0.2, 0.2, 1]], float)
    assert widest_triangle(m) == (0, 1, 3)


def test_homography_degenerate_input_raises(rng):
    _, m1, m2 = _two_views(rng, "virtual_plane")
    with pytest.raises(ValueError, match="at least 4"):
        estimate_homography(m1[:3], m2[:3])
    with pytest.raises(ValueError, match="differ in shape"):
        estimate_homography(m1, m2[:-1])
    line = np.column_stack([np.linspace(-1, 1, 6), np.linspace(0, 0.5, 6), np.ones(6)])
    with pytest.raises(ValueError, match="collinear"):
        estimate_homography(line, line)
    bad = m1.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        estimate_homography(bad, m2)
    with pytest.raises(ValueError, match="at least 8"):
        estimate_homography_virtual_plane(m1[:7], m2[:7])
    collinear = m1.copy()
    collinear[2] = 0.5 * (collinear[0] + collinear[1])
    with pytest.raises(ValueError, match="collinear"):
        estimate_homography_virtual_plane(collinear, m2, plane=(0, 1, 2))
    with pytest.raises(ValueError, match="distinct"):
        estimate_homography_virtual_plane(m1, m2, plane=(0, 0, 2))
    with pytest.raises(ValueError, match="rank < 2"):
        homography_solutions(np.outer([1.0, 2, 3], [0.0, 1, 1]))
    with pytest.raises(ValueError, match="finite"):
        homography_solutions(np.full((3, 3), np.inf))


@pytest.mark.parametrize("seed", range(8))
def test_pose_from_tensor_recovers_rotation_and_translation(seed):
    rng = np.random.default_rng(300 + seed)
    s = random_three_views(rng)
    lam = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 10.0)  # arbitrary scale and sign of T
    T_exact = lam * tensor_from_poses(s.c_R_s, s.c_t_s, s.d_R_s, s.d_t_s)
    T_est = estimate_tensor(s.m_s, s.m_c, s.m_d)
    for T in (T_exact, T_est):
        pose = pose_from_tensor(T, s.d_R_s, s.d_t_s, s.m_s, s.m_c)
        np.testing.assert_allclose(pose.c_R_s, s.c_R_s, atol=TOL["pose"])
        u = s.c_t_s / np.linalg.norm(s.c_t_s)
        np.testing.assert_allclose(pose.c_t_s / np.linalg.norm(pose.c_t_s), u,
                                   atol=TOL["pose"])
        # with d_t_s in metres, c_t_s comes out in metres too
        np.testing.assert_allclose(pose.c_t_s, s.c_t_s, atol=TOL["pose"])
        np.testing.assert_allclose(pose.c_R_d, s.c_R_s @ s.d_R_s.T, atol=TOL["pose"])
        np.testing.assert_allclose(pose.c_t_d, s.c_t_s - s.c_R_s @ s.d_R_s.T @ s.d_t_s,
                                   atol=TOL["pose"])
        assert pose.n_in_front == len(s.m_s)
        # the epipoles are the centre of F* seen from F_c and F_d
        e_c, e_d = tensor_epipoles(T)
        assert abs(abs(e_c @ u) - 1.0) < TOL["pose"]
        assert abs(abs(e_d @ s.d_t_s) / np.linalg.norm(s.d_t_s) - 1.0) < TOL["pose"]
    # a unit d_t_s gives c_t_s in units of d* = |d_t_s|
    d_star = np.linalg.norm(s.d_t_s)
    pose = pose_from_tensor(T_exact, s.d_R_s, s.d_t_s / d_star, s.m_s, s.m_c)
    np.testing.assert_allclose(pose.c_t_s, s.c_t_s / d_star, atol=TOL["pose"])


def test_pose_from_tensor_degenerate_raises(rng):
    s = random_three_views(rng)
    # F_c at F*: c_t_s = 0, the epipole in F_c is undefined
    T = tensor_from_poses(s.c_R_s, np.zeros(3), s.d_R_s, s.d_t_s)
    with pytest.raises(ValueError, match="epipole"):
        pose_from_tensor(T, s.d_R_s, s.d_t_s, s.m_s, s.m_c)
    with pytest.raises(ValueError, match="differ in shape"):
        pose_from_tensor(T, s.d_R_s, s.d_t_s, s.m_s, s.m_c[:-1])
    with pytest.raises(ValueError, match=r"\(3, 3, 3\)"):
        tensor_epipoles(np.zeros((3, 3)))


@pytest.mark.parametrize("seed", range(5))
def test_pose_from_points_recovers_pose(seed):
    rng = np.random.default_rng(400 + seed)
    s = random_three_views(rng)
    R, t = pose_from_points(s.X_s, s.m_c)
    np.testing.assert_allclose(R, s.c_R_s, atol=TOL["pose"])
    np.testing.assert_allclose(t, s.c_t_s, atol=TOL["pose"])
    # Gauss-Newton refinement pulls a noisy estimate towards the noise-free pose
    m_noisy = s.m_c.copy()
    m_noisy[:, :2] += rng.normal(0, 1e-3, (len(m_noisy), 2))
    R_n, t_n = pose_from_points(s.X_s, m_noisy)
    assert np.linalg.norm(t_n - s.c_t_s) < 0.05


def test_pose_from_points_degenerate_raises(rng):
    s = random_three_views(rng, structure="planar")
    with pytest.raises(ValueError, match="coplanar"):
        pose_from_points(s.X_s, s.m_c)
    with pytest.raises(ValueError, match="N >= 6"):
        pose_from_points(s.X_s[:5], s.m_c[:5])
    with pytest.raises(ValueError, match="differ in length"):
        pose_from_points(s.X_s, s.m_c[:-1])
