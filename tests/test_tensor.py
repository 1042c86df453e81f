"""The paper's tensor algebra against closed forms, finite differences and seeded scenes."""

import numpy as np
import pytest
from conftest import TOL, pixel_noise, project, random_three_views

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
    trifocal,
    trilinear_residual,
)
from tfvs_cli.tensor.trifocal import FAST_PATH_TOL, RANK_TOL, LinearTensorEstimator, null_vector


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
    p = random_three_views(rng, structure="planar")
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
    p = random_three_views(rng, 9, structure="planar")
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
        m_c, m_d = pixel_noise(rng, s.m_c, 2e-3), s.m_d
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


# --------------------------------------------------------------------------------------------
# null_vector: the Gram-matrix fast path and the estimator's SVD fallback
# --------------------------------------------------------------------------------------------
# The fallback lives in LinearTensorEstimator.__call__: when null_vector reports
# s_second < FAST_PATH_TOL |A|_F, the null vector is taken from np.linalg.svd instead.


def _sign_dist(a, b) -> float:
    return float(min(np.abs(a - b).max(), np.abs(a + b).max()))


def _with_spectrum(seed: int, s, m: int = 36) -> np.ndarray:
    """An m x len(s) matrix with singular values s (random orthonormal factors)."""
    r = np.random.default_rng(seed)
    U = np.linalg.qr(r.normal(size=(m, len(s))))[0]
    V = np.linalg.qr(r.normal(size=(len(s), len(s))))[0]
    return (U * np.asarray(s)) @ V.T


@pytest.fixture
def svd_calls(monkeypatch):
    """Shapes of the arrays given to np.linalg.svd (as the estimator calls it)."""
    calls, real = [], np.linalg.svd

    def counting(a, *args, **kwargs):
        calls.append(np.shape(a))
        return real(a, *args, **kwargs)

    monkeypatch.setattr(np.linalg, "svd", counting)
    return calls


@pytest.fixture
def captured_systems(monkeypatch):
    """The systems A handed to null_vector by the estimator, with its answers."""
    seen, real = [], trifocal.null_vector

    def capturing(A, **kwargs):
        out = real(A, **kwargs)
        seen.append((A.copy(), out))
        return out

    monkeypatch.setattr(trifocal, "null_vector", capturing)
    return seen


def test_null_vector_fast_path_agrees_with_svd_when_well_separated(rng, svd_calls,
                                                                  captured_systems):
    # a prescribed spectrum like that of noisy data: s_min = 1e-3, s_second = 2e-2
    s = np.r_[np.geomspace(1.0, 0.05, 25), 2e-2, 1e-3]
    A = _with_spectrum(1, s)
    t, s_min, s_second, s_norm = null_vector(A, second=True)
    assert _sign_dist(t, np.linalg.svd(A)[2][-1]) < TOL["null_vector"]  # measured 5e-15
    assert s_min == pytest.approx(1e-3, rel=1e-9)
    assert s_second == pytest.approx(2e-2, rel=1e-6)
    assert s_norm == pytest.approx(np.linalg.norm(s), rel=1e-14)
    assert s_second >= FAST_PATH_TOL * s_norm  # the estimator keeps this result
    # seeded scenes at 1 px (f = 500): the estimator's own systems, no SVD taken
    svd_calls.clear()
    for _ in range(10):
        sc = random_three_views(rng)
        estimate_tensor(sc.m_s, pixel_noise(rng, sc.m_c, 1 / 500), sc.m_d)
    assert len(captured_systems) == 10
    assert not [c for c in svd_calls if c[1:] == (27,)]
    for A, (t, s_min, s_second, _) in captured_systems:
        sv, Vt = np.linalg.svd(A)[1:]
        assert _sign_dist(t, Vt[-1]) < TOL["null_vector"]  # measured <= 2.1e-13
        assert s_min == pytest.approx(sv[-1], rel=1e-6)  # measured <= 1.8e-10
        # 4th-power deflated iteration: coarse when s_3 is close to s_2 (measured <= 1.9e-2)
        assert s_second == pytest.approx(sv[-2], rel=0.05)


def test_weakly_separated_system_falls_back_to_svd(rng, monkeypatch, svd_calls,
                                                   captured_systems):
    """Nine points 1 mm off a plane: the second singular value of the 36 x 27 system is
    1.3e-5 |A|_F, between RANK_TOL (degenerate) and FAST_PATH_TOL (fallback). The Gram
    matrix squares the conditioning: its null vector is off by 1.2e-9, the SVD's is exact."""
    sc = random_three_views(rng, 9, structure="planar")
    X = sc.X_s + np.column_stack([np.zeros((9, 2)), 1e-3 * rng.uniform(-1, 1, 9)])
    m_s, m_c, m_d = X / X[:, 2:3], project(sc.c_R_s, sc.c_t_s, X), project(sc.d_R_s, sc.d_t_s, X)
    est = LinearTensorEstimator(m_s, m_d)
    svd_calls.clear()
    T, info = est(m_c, return_info=True)
    # the fallback was taken: one SVD of the 4N x 27 system, and its singular values reported
    assert svd_calls == [(36, 27)]
    (A, (t_fast, _, s_second_fast, _)), = captured_systems
    assert s_second_fast < FAST_PATH_TOL * np.linalg.norm(A)
    sv, Vt = np.linalg.svd(A)[1:]
    v = Vt[-1]
    assert RANK_TOL < info.s_second / info.s_norm < FAST_PATH_TOL  # measured 1.28e-5
    assert info.s_second == pytest.approx(sv[-2], rel=1e-12)
    # the fast path alone is not good enough here (measured 1.2e-9)...
    assert _sign_dist(t_fast, v) > TOL["fast_path_error"]
    # ...the result is the SVD's last right singular vector (denormalised by the estimator:
    # the same estimator handed v directly gives the reference)
    monkeypatch.setattr(trifocal, "null_vector",
                        lambda A, **kw: (v, 0.0, info.s_norm, info.s_norm))
    assert _sign_dist(T, est(m_c)) < TOL["null_vector"]  # measured 0
    T_true = tensor_from_poses(sc.c_R_s, sc.c_t_s, sc.d_R_s, sc.d_t_s)
    assert _sign_dist(T, T_true / np.linalg.norm(T_true)) < TOL["tensor"]  # measured 1.8e-12


def test_null_vector_flags_a_weakly_separated_spectrum():
    """The trigger itself on a prescribed spectrum: s_second = 1e-5 |A|_F is reported below
    FAST_PATH_TOL (the caller falls back), and the fast path's vector is off by more than
    the fallback's tolerance (measured 8.6e-9)."""
    s = np.r_[np.geomspace(1.0, 0.05, 25), 0.0, 1e-9]
    s[-2] = 1e-5 * np.linalg.norm(s)
    A = _with_spectrum(2, s)
    t, _, s_second, s_norm = null_vector(A, second=True)
    assert s_second == pytest.approx(s[-2], rel=1e-3)
    assert RANK_TOL * s_norm < s_second < FAST_PATH_TOL * s_norm
    assert _sign_dist(t, np.linalg.svd(A)[2][-1]) > TOL["fast_path_error"]


@pytest.mark.xfail(strict=True, reason=(
    "trifocal.FAST_PATH_TOL tests s_second / |A|_F only (the Gram matrix's rounding), not "
    "s_second / s_min (the convergence of the inverse iteration, error ~ (s_min/s_second)^18): "
    "with s_second / s_min = 1.05 the fast path is kept and its vector is 0.18 off the SVD's, "
    "|A t| 0.76 % above s_min; on 200 seeded 1 px scenes, 5 keep the fast path with a vector "
    "1e-10 to 1.1e-4 off the SVD's (s_second / s_min 1.27-3.1)"))
def test_nearly_equal_smallest_singular_values_are_resolved():
    s = np.r_[np.geomspace(1.0, 0.05, 25), 1.05e-2, 1e-2]
    A = _with_spectrum(3, s)
    t, _, s_second, s_norm = null_vector(A, second=True)
    falls_back = s_second < FAST_PATH_TOL * s_norm  # the estimator's criterion
    assert falls_back or _sign_dist(t, np.linalg.svd(A)[2][-1]) < TOL["null_vector"]


@pytest.mark.xfail(strict=True, reason=(
    "trifocal.null_vector(second=True): with s_min ~ 0 (noise-free data) the deflation "
    "B = Ginv - mu1 t t^T leaves a residual of the first eigenvector far above mu2, so "
    "s_second comes out up to 37x too small and the SVD fallback runs needlessly (124 of 300 "
    "frames of the noise-free general_motion loop, true s_second / |A|_F >= 1.6e-2)"))
def test_null_vector_second_singular_value_is_accurate_on_exact_data():
    s = np.r_[np.geomspace(1.0, 0.05, 25), 2e-2, 0.0]
    A = _with_spectrum(1, s)
    t, _, s_second, s_norm = null_vector(A, second=True)
    assert _sign_dist(t, np.linalg.svd(A)[2][-1]) < TOL["null_vector"]
    assert s_second == pytest.approx(2e-2, rel=1e-2)  # measured 1.6e-3
    assert s_second >= FAST_PATH_TOL * s_norm


# ------------------------------------------------------------------------------------------
# Per-point weights of the linear estimate (partial visibility)
# ------------------------------------------------------------------------------------------


def _weighted_linear_twin(m_s, m_c, m_d, w):
    """Explicit twin of the weighted estimate (3): Hartley-normalise the points with w > 0 in
    each view, stack the four rows (r, s in {1, 2}) of [m_c]x (sum_j m_s[j] T_j) [m_d]x per
    point times w_i, take the SVD's null vector and denormalise."""
    keep = w > 0
    views = [trifocal.hartley_normalization(m[keep]) for m in (m_s, m_c, m_d)]
    (ms, H1), (mc, H2), (md, H3) = views
    A = np.einsum("nj,nrk,nls->nrsjkl", ms, skew(mc)[:, :2, :], skew(md)[:, :, :2])
    A = A.reshape(-1, 27) * np.repeat(w[keep], 4)[:, None]
    T_hat = np.linalg.svd(A)[2][-1].reshape(3, 3, 3)
    T = np.einsum("aj,kp,apq,lq->jkl", H1, np.linalg.inv(H2), T_hat, np.linalg.inv(H3))
    return T / np.linalg.norm(T)


def _sign_free(a, b):
    return min(np.abs(a - b).max(), np.abs(a + b).max())


def test_linear_weights_none_and_ones_are_bit_identical(rng):
    for constrained in (False, True):
        s = random_three_views(rng, 12)
        noisy = pixel_noise(rng, s.m_c, 2e-3)
        est = LinearTensorEstimator(s.m_s, s.m_d, constrained=constrained)
        T0, info0 = est(noisy, return_info=True)
        T1, info1 = est(noisy, weights=np.ones(12), return_info=True)
        assert np.array_equal(T0, T1) and info0 == info1


@pytest.mark.parametrize("noise", [0.0, 2e-3])
def test_linear_weights_match_explicit_twin(rng, noise):
    for _ in range(10):
        s = random_three_views(rng, 14)
        m_c = pixel_noise(rng, s.m_c, noise)
        w = rng.uniform(0.2, 1.0, 14)
        w[rng.choice(14, 4, replace=False)] = 0.0
        T = LinearTensorEstimator(s.m_s, s.m_d)(m_c, weights=w)
        assert _sign_free(T, _weighted_linear_twin(s.m_s, m_c, s.m_d, w)) < 1e-10


def test_linear_zero_weights_equal_dropping_the_points(rng):
    """0/1 weights give the estimate of the subset; the dropped rows of m_c are not read."""
    for constrained in (False, True):
        s = random_three_views(rng, 12)
        m_c = pixel_noise(rng, s.m_c, 2e-3)
        w = np.ones(12)
        w[[0, 5, 7]] = 0.0
        keep = w > 0
        sub, sub_info = LinearTensorEstimator(s.m_s[keep], s.m_d[keep],
                                              constrained=constrained)(m_c[keep],
                                                                       return_info=True)
        m_c[~keep] = np.nan  # out of view
        est = LinearTensorEstimator(s.m_s, s.m_d, constrained=constrained)
        T, info = est(m_c, weights=w, return_info=True)
        assert _sign_free(T, sub) < 1e-12
        assert info.s_min == pytest.approx(sub_info.s_min, rel=1e-9)
        assert info.s_second == pytest.approx(sub_info.s_second, rel=1e-9)


def test_linear_weights_at_and_below_the_minimum_of_7(rng):
    s = random_three_views(rng, 9)
    T_true = tensor_from_poses(s.c_R_s, s.c_t_s, s.d_R_s, s.d_t_s)
    T_true /= np.linalg.norm(T_true)
    est = LinearTensorEstimator(s.m_s, s.m_d)
    w = np.ones(9)
    w[[1, 4]] = 0.0  # 7 points left: exact on exact data
    assert _sign_free(est(s.m_c, weights=w), T_true) < TOL["tensor"]
    w[6] = 0.0
    with pytest.raises(ValueError, match="6 points have a non-zero weight, at least 7"):
        est(s.m_c, weights=w)
    for bad, why in ((np.ones(8), "shape"), (np.full(9, 1.5), r"\[0, 1\]"),
                     (np.r_[np.ones(8), -0.1], r"\[0, 1\]"), (np.r_[np.ones(8), np.nan],
                                                              r"\[0, 1\]")):
        with pytest.raises(ValueError, match=why):
            est(s.m_c, weights=bad)
    m_c = s.m_c.copy()
    m_c[2] = np.nan  # a used point must be finite
    with pytest.raises(ValueError, match="non-finite"):
        est(m_c, weights=np.ones(9))
