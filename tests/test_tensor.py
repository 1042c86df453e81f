"""The paper's tensor algebra against closed forms, finite differences and seeded scenes."""

import numpy as np
import pytest
from scenes import TOL, project, random_three_views

from tfvs_cli.geometry import se3_exp, skew, so3_exp
from tfvs_cli.tensor import (
    RelativePose,
    auxiliary_tensor,
    desired_tensors,
    error_features,
    estimate_tensor,
    normalize_tensors,
    relative_pose_from_views,
    select_error_elements,
    tensor_from_poses,
    transfer_point,
    trilinear_residual,
)


@pytest.fixture
def rng():
    return np.random.default_rng(2019)


def test_tensor_from_poses_matches_eq1_elementwise(rng):
    s = random_three_views(rng)
    T = tensor_from_poses(s.c_R_s, s.c_t_s, s.d_R_s, s.d_t_s)
    for j in range(3):
        expected = np.outer(s.c_R_s[:, j], s.d_t_s) - np.outer(s.c_t_s, s.d_R_s[:, j])
        np.testing.assert_allclose(T[j], expected, atol=1e-15)


def test_trilinear_residual_vanishes_for_true_tensor(rng):
    for _ in range(20):
        s = random_three_views(rng)
        T = tensor_from_poses(s.c_R_s, s.c_t_s, s.d_R_s, s.d_t_s)
        assert np.abs(trilinear_residual(T, s.m_s, s.m_c, s.m_d)).max() < TOL["residual"]
        # and does not vanish for a wrong tensor
        wrong = tensor_from_poses(s.d_R_s, s.d_t_s, s.c_R_s, s.c_t_s)
        assert np.abs(trilinear_residual(wrong, s.m_s, s.m_c, s.m_d)).max() > 1e-3


@pytest.mark.parametrize("n", [7, 9, 30])
def test_noise_free_estimate_equals_closed_form_up_to_scale_and_sign(rng, n):
    for _ in range(40):
        s = random_three_views(rng, n)
        T = tensor_from_poses(s.c_R_s, s.c_t_s, s.d_R_s, s.d_t_s)
        T /= np.linalg.norm(T)
        Te = estimate_tensor(s.m_s, s.m_c, s.m_d)
        assert np.linalg.norm(Te) == pytest.approx(1.0, abs=1e-14)
        err = min(np.abs(Te - T).max(), np.abs(Te + T).max())
        assert err < TOL["tensor"]


def test_estimate_is_invariant_to_homogeneous_scaling_of_inputs(rng):
    s = random_three_views(rng)
    a = estimate_tensor(s.m_s, s.m_c, s.m_d)
    b = estimate_tensor(3.0 * s.m_s, -2.0 * s.m_c, 0.5 * s.m_d)
    assert min(np.abs(a - b).max(), np.abs(a + b).max()) < 1e-12


def test_estimate_at_the_desired_pose_is_not_degenerate(rng):
    # Appendix A: with F_c = F_d the model (3) still determines T.
    s = random_three_views(rng)
    T = tensor_from_poses(s.d_R_s, s.d_t_s, s.d_R_s, s.d_t_s)
    Te, info = estimate_tensor(s.m_s, s.m_d, s.m_d, return_info=True)
    T /= np.linalg.norm(T)
    assert min(np.abs(Te - T).max(), np.abs(Te + T).max()) < TOL["tensor"]
    assert info.conditioning > 1e6


def test_degenerate_inputs_raise(rng):
    s = random_three_views(rng)
    with pytest.raises(ValueError, match="at least 7"):
        estimate_tensor(s.m_s[:6], s.m_c[:6], s.m_d[:6])
    with pytest.raises(ValueError, match="differ in length"):
        estimate_tensor(s.m_s, s.m_c[:8], s.m_d)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        estimate_tensor(s.m_s[:, :2], s.m_c, s.m_d)
    bad = s.m_c.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        estimate_tensor(s.m_s, bad, s.m_d)
    p = random_three_views(rng, planar=True)
    with pytest.raises(ValueError, match="rank-deficient"):
        estimate_tensor(p.m_s, p.m_c, p.m_d)
    # F* coinciding with F_d (appendix A, eq. 59-60) is degenerate as well
    with pytest.raises(ValueError, match="rank-deficient"):
        estimate_tensor(s.m_d, s.m_c, s.m_d)


def test_identity_24_and_normalisation_25(rng):
    for _ in range(30):
        s = random_three_views(rng)
        T = tensor_from_poses(s.c_R_s, s.c_t_s, s.d_R_s, s.d_t_s)
        lam = rng.uniform(-3, 3)
        Q = auxiliary_tensor(lam * T, s.d_R_s)
        d_star = np.linalg.norm(s.d_t_s)
        assert np.sum(Q**2) == pytest.approx(2 * lam**2 * d_star**2, rel=TOL["identity"])
        # (17) element-wise, and the right-hand side of (17)
        for j in range(3):
            expected = np.outer(s.c_R_s[:, j], s.d_t_s) @ skew(s.d_R_s[:, j])
            np.testing.assert_allclose(Q[j] / lam, expected, atol=1e-12)
        # (25)-(26): T_bar = T / d*, with the sign of lambda resolved
        T_bar, Q_bar = normalize_tensors(lam * T, s.d_R_s, s.d_t_s)
        np.testing.assert_allclose(T_bar, T / d_star, atol=1e-12)
        np.testing.assert_allclose(Q_bar, auxiliary_tensor(T, s.d_R_s) / d_star, atol=1e-12)


def test_desired_tensors_are_eq29(rng):
    s = random_three_views(rng)
    d_star = np.linalg.norm(s.d_t_s)
    T_d, Q_d = desired_tensors(s.d_R_s, 7.0 * s.d_t_s)  # the scale of d_t_s is irrelevant
    T_true = tensor_from_poses(s.d_R_s, s.d_t_s, s.d_R_s, s.d_t_s) / d_star
    np.testing.assert_allclose(T_d, T_true, atol=1e-14)
    np.testing.assert_allclose(Q_d, auxiliary_tensor(T_true, s.d_R_s), atol=1e-14)


def _T_Q_bar(c_R_s, c_t_s, d_R_s, d_t_s):
    T = tensor_from_poses(c_R_s, c_t_s, d_R_s, d_t_s) / np.linalg.norm(d_t_s)
    return T, auxiliary_tensor(T, d_R_s)


def _moved(s, xi, h):
    """T_bar, Q_bar after the camera moves for time h with body twist xi: exp(-h xi) c_T_s."""
    M = se3_exp(-h * xi)
    return _T_Q_bar(M[:3, :3] @ s.c_R_s, M[:3, :3] @ s.c_t_s + M[:3, 3], s.d_R_s, s.d_t_s)


def test_derivatives_28_against_finite_differences(rng):
    for _ in range(20):
        s = random_three_views(rng)
        xi = rng.normal(size=6)
        v, w = xi[:3], xi[3:]
        d_star = np.linalg.norm(s.d_t_s)
        T_bar, Q_bar = _T_Q_bar(s.c_R_s, s.c_t_s, s.d_R_s, s.d_t_s)
        h = 1e-6
        (Tp, Qp), (Tm, Qm) = _moved(s, xi, h), _moved(s, xi, -h)
        dT, dQ = (Tp - Tm) / (2 * h), (Qp - Qm) / (2 * h)
        for j in range(3):
            for l in range(3):
                pred_T = s.d_R_s[l, j] / d_star * v + np.cross(T_bar[j][:, l], w)
                pred_Q = np.cross(Q_bar[j][:, l], w)
                np.testing.assert_allclose(dT[j][:, l], pred_T, atol=TOL["fd"])
                np.testing.assert_allclose(dQ[j][:, l], pred_Q, atol=TOL["fd"])


def test_error_system_33_and_rank_of_L_Q(rng):
    for _ in range(30):
        s = random_three_views(rng)
        sel = select_error_elements(s.d_R_s, s.d_t_s)
        T_bar, Q_bar = _T_Q_bar(s.c_R_s, s.c_t_s, s.d_R_s, s.d_t_s)
        T_d, Q_d = desired_tensors(s.d_R_s, s.d_t_s)
        e_T, e_Q, L_Q = error_features(T_bar, Q_bar, T_d, Q_d, sel)
        assert np.linalg.matrix_rank(L_Q, tol=1e-9) == 3  # Property 1
        assert np.linalg.eigvalsh(L_Q.T @ L_Q).min() > 1e-6
        # (45)-(46): orthogonality and the constants a1, a2
        q1, q2 = L_Q[[2, 0, 1], [1, 2, 0]], L_Q[[5, 3, 4], [1, 2, 0]]
        assert q1 @ q2 == pytest.approx(0.0, abs=1e-12)
        assert q1 @ q1 == pytest.approx(sel.a1, rel=1e-12)
        assert q2 @ q2 == pytest.approx(sel.a2, rel=1e-12)
        # (32): e_T in terms of the pose
        d_star = np.linalg.norm(s.d_t_s)
        l = sel.l
        expected = (s.d_t_s[l] * (s.c_R_s[:, 0] - s.d_R_s[:, 0])
                    - s.d_R_s[l, 0] * (s.c_t_s - s.d_t_s)) / d_star
        np.testing.assert_allclose(e_T, expected, atol=1e-12)


def test_errors_vanish_only_at_the_desired_pose(rng):
    s = random_three_views(rng)
    sel = select_error_elements(s.d_R_s, s.d_t_s)
    T_d, Q_d = desired_tensors(s.d_R_s, s.d_t_s)
    T_bar, Q_bar = _T_Q_bar(s.d_R_s, s.d_t_s, s.d_R_s, s.d_t_s)
    e_T, e_Q, _ = error_features(T_bar, Q_bar, T_d, Q_d, sel)
    assert np.abs(e_T).max() < 1e-15 and np.abs(e_Q).max() < 1e-15
    # Omega_2 (58): 180 deg about ^dR_*(3) gives e_Q = -2 [Q_d(11); Q_d(21)]
    R2 = so3_exp(np.pi * s.d_R_s[:, 2]) @ s.d_R_s
    T_bar, Q_bar = _T_Q_bar(R2, s.d_t_s, s.d_R_s, s.d_t_s)
    _, e_Q, _ = error_features(T_bar, Q_bar, T_d, Q_d, sel)
    np.testing.assert_allclose(
        e_Q, -2 * np.concatenate([Q_d[0][:, sel.l1], Q_d[1][:, sel.l2]]), atol=1e-12)


def test_algorithm2_picks_well_conditioned_elements():
    # ^dR_* = I, ^dt_* along x: a1 = (t^T [e1]x e_l1)^2 is 0 for every l1 -> Q_(1) degenerate
    with pytest.raises(ValueError, match="no admissible"):
        select_error_elements(np.eye(3), [1.0, 0.0, 0.0])
    t = np.array([0.3, -0.5, 0.8])
    sel = select_error_elements(np.eye(3), t)
    t = t / np.linalg.norm(t)
    a = np.array([[(t @ np.cross(np.eye(3)[:, j], np.eye(3)[:, l])) ** 2 for l in range(3)]
                  for j in range(3)])
    best = max((min(a[0, i], a[1, k]), i, k) for i in range(3) for k in range(3)
                if abs(a[0, i] - a[1, k]) > 1e-3 * max(a[0, i], a[1, k]))
    assert (sel.l1, sel.l2) == best[1:]
    assert sel.l == 0 and sel.r == 1.0  # the largest |^dR_*(l1)|, row l, column 1


def test_transfer_reproduces_projection_into_a_real_third_camera(rng):
    for _ in range(20):
        s = random_three_views(rng, 12)
        # tensor among (F*, F_c, F_d): transfer into F* from the views in F_c and F_d
        T = tensor_from_poses(s.c_R_s, s.c_t_s, s.d_R_s, s.d_t_s)
        m = transfer_point(2.5 * T, s.m_c, s.m_d)
        np.testing.assert_allclose(m, s.m_s, atol=1e-10)
        np.testing.assert_allclose(transfer_point(T, s.m_c[0], s.m_d[0]), s.m_s[0], atol=1e-10)


def test_transfer_undefined_for_common_centre(rng):
    s = random_three_views(rng)
    R = so3_exp([0.1, 0.2, 0.3])
    m_i = project(R, np.zeros(3), s.X_s)
    T = tensor_from_poses(R, np.zeros(3), np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="undefined"):
        transfer_point(T, m_i, s.m_s)


def test_relative_pose_general_case(rng):
    for _ in range(30):
        s = random_three_views(rng, 9)
        # pose of F_c in F_d: X_d = d_R_c X_c + d_t_c
        d_R_c = s.d_R_s @ s.c_R_s.T
        d_t_c = s.d_t_s - d_R_c @ s.c_t_s
        if np.linalg.norm(d_t_c) < 0.05:
            continue
        rp = relative_pose_from_views(s.m_c, s.m_d)
        assert rp.case == "general"
        np.testing.assert_allclose(rp.d_R_i, d_R_c, atol=TOL["pose"])
        np.testing.assert_allclose(rp.d_t_i, d_t_c / np.linalg.norm(d_t_c), atol=TOL["pose"])
        assert rp.n_in_front == 9 and rp.n_in_front_runner_up < 9
        # T_i of (13) up to scale and sign
        t = d_t_c / np.linalg.norm(d_t_c)
        T_i = np.stack([np.outer(d_R_c[:, j], t) - np.outer(t, d_R_c[:, j]) for j in range(3)])
        T_i /= np.linalg.norm(T_i)
        assert min(np.abs(rp.T_i - T_i).max(), np.abs(rp.T_i + T_i).max()) < 1e-9


def test_relative_pose_pure_rotation_takes_homography_route(rng):
    s = random_three_views(rng, 9)
    R = so3_exp([0.0, 0.0, np.deg2rad(178.0)])
    m_d = project(R, np.zeros(3), s.X_s)
    rp = relative_pose_from_views(s.m_s, m_d)
    assert rp.case == "pure_rotation"
    assert rp.parallax < 1e-12
    np.testing.assert_allclose(rp.d_R_i, R, atol=1e-12)
    np.testing.assert_array_equal(rp.d_t_i, np.zeros(3))


def test_relative_pose_degenerate_inputs_raise(rng):
    s = random_three_views(rng, 9)
    with pytest.raises(ValueError, match="at least 8"):
        relative_pose_from_views(s.m_c[:7], s.m_d[:7])
    p = random_three_views(rng, 9, planar=True)
    with pytest.raises(ValueError, match="coplanar"):
        relative_pose_from_views(p.m_c, p.m_d)


def test_sampson_refinement_keeps_exact_poses_and_lowers_the_cost(rng):
    from tfvs_cli.tensor.twoview import sampson_residuals

    for _ in range(10):
        s = random_three_views(rng, 9)
        d_R_c = s.d_R_s @ s.c_R_s.T
        d_t_c = s.d_t_s - d_R_c @ s.c_t_s
        exact = relative_pose_from_views(s.m_c, s.m_d, refine=True)
        np.testing.assert_allclose(exact.d_R_i, d_R_c, atol=1e-8)
        np.testing.assert_allclose(exact.d_t_i, d_t_c / np.linalg.norm(d_t_c), atol=1e-8)
        noise = np.column_stack([rng.normal(0, 2e-3, (9, 2)), np.zeros(9)])
        m_c, m_d = s.m_c + noise, s.m_d
        lin = relative_pose_from_views(m_c, m_d)
        ref = relative_pose_from_views(m_c, m_d, refine=True)
        cost = [np.sum(sampson_residuals(p.d_R_i, p.d_t_i, m_c, m_d) ** 2) for p in (lin, ref)]
        assert cost[1] <= cost[0]


def test_array_dataclasses_compare_by_identity(rng):
    """Results holding arrays use eq=False: == is identity and never raises."""
    import copy

    from tfvs_cli.tensor.design import DesignEstimate
    from tfvs_cli.tensor.homography import HomographyDecomposition, VirtualPlaneHomography
    from tfvs_cli.tensor.pose import TensorPose

    for cls in (RelativePose, TensorPose, DesignEstimate, HomographyDecomposition,
                VirtualPlaneHomography):
        assert cls.__eq__ is object.__eq__, cls.__name__
    s = random_three_views(rng, 9)
    rp = relative_pose_from_views(s.m_c, s.m_d)
    assert rp == rp
    assert (rp == copy.copy(rp)) is False
    assert len({rp, rp}) == 1
