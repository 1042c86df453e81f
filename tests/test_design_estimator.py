"""Tensor estimators that use the designed reference view (beyond the paper)."""

import numpy as np
import pytest
from conftest import TOL, pixel_noise, random_three_views

from tfvs_cli.errors import Degenerate
from tfvs_cli.tensor import auxiliary_tensor, estimate_tensor, normalize_tensors
from tfvs_cli.tensor.design import DesignTensorEstimator, triangulate


@pytest.fixture
def rng():
    return np.random.default_rng(77)


def _bars(s):
    d = np.linalg.norm(s.d_t_s)
    T = np.stack([np.outer(s.c_R_s[:, j], s.d_t_s) - np.outer(s.c_t_s, s.d_R_s[:, j])
                  for j in range(3)]) / d
    return T, auxiliary_tensor(T, s.d_R_s)


@pytest.mark.parametrize("refine", [False, True])
def test_design_estimate_is_exact_on_exact_data(rng, refine):
    for _ in range(20):
        s = random_three_views(rng, 9)
        est = DesignTensorEstimator(s.m_s, s.m_d, s.d_R_s, 3.0 * s.d_t_s, refine=refine)(s.m_c)
        T_bar, Q_bar = _bars(s)
        np.testing.assert_allclose(est.T_bar, T_bar, atol=TOL["tensor"])
        np.testing.assert_allclose(est.Q_bar, Q_bar, atol=TOL["tensor"])
        np.testing.assert_allclose(est.c_R_s, s.c_R_s, atol=TOL["pose"])
        np.testing.assert_allclose(est.tau, s.c_t_s / np.linalg.norm(s.d_t_s), atol=TOL["pose"])
        if refine:
            assert est.rms_reprojection < 1e-12


def test_triangulation_recovers_the_points(rng):
    s = random_three_views(rng, 12)
    d = np.linalg.norm(s.d_t_s)
    X = triangulate(s.m_s, s.m_d, s.d_R_s, s.d_t_s / d)
    np.testing.assert_allclose(X * d, s.X_s, atol=TOL["triangulation"])


def test_design_estimators_are_more_accurate_under_noise(rng):
    """Seeded scenes at ~1 px (f = 500): median error of T_bar for the three estimators."""
    errs = {"linear": [], "design": [], "design-gn": []}
    for _ in range(60):
        s = random_three_views(rng, 9, rot_std=0.2)
        T_bar, _ = _bars(s)
        noisy = pixel_noise(rng, s.m_c, 1 / 500)
        lin, _ = normalize_tensors(estimate_tensor(s.m_s, noisy, s.m_d), s.d_R_s, s.d_t_s)
        errs["linear"].append(np.linalg.norm(lin - T_bar) / np.linalg.norm(T_bar))
        for name, refine in (("design", False), ("design-gn", True)):
            e = DesignTensorEstimator(s.m_s, s.m_d, s.d_R_s, s.d_t_s, refine=refine)(noisy)
            errs[name].append(np.linalg.norm(e.T_bar - T_bar) / np.linalg.norm(T_bar))
    med = {k: float(np.median(v)) for k, v in errs.items()}
    assert med["design"] < med["linear"]
    assert med["design-gn"] < 0.5 * med["design"]
    assert med["design-gn"] < 0.2 * med["linear"]


def test_design_estimate_rejects_bad_input(rng):
    s = random_three_views(rng, 9)
    est = DesignTensorEstimator(s.m_s, s.m_d, s.d_R_s, s.d_t_s)
    with pytest.raises(ValueError):
        est(s.m_c[:8])
    bad = s.m_c.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError):
        est(bad)


def test_constrained_step_is_exact_and_makes_a_valid_tensor(rng):
    from tfvs_cli.tensor import LinearTensorEstimator

    for _ in range(10):
        s = random_three_views(rng, 9)
        T_bar, _ = _bars(s)
        est = LinearTensorEstimator(s.m_s, s.m_d, constrained=True)
        T, _ = normalize_tensors(est(s.m_c), s.d_R_s, s.d_t_s)
        np.testing.assert_allclose(T, T_bar, atol=1e-8)
    # under noise: each slice has rank 2 exactly (the linear estimate's do not)
    s = random_three_views(rng, 9)
    noisy = pixel_noise(rng, s.m_c, 2e-3)
    lin = LinearTensorEstimator(s.m_s, s.m_d)(noisy)
    con = LinearTensorEstimator(s.m_s, s.m_d, constrained=True)(noisy)
    sv_lin = np.linalg.svd(lin, compute_uv=False)
    sv_con = np.linalg.svd(con, compute_uv=False)
    assert np.all(sv_con[:, 2] < 1e-12 * sv_con[:, 0])
    assert np.all(sv_lin[:, 2] > 1e-6 * sv_lin[:, 0])


# ------------------------------------------------------------------------------------------
# Per-point weights (partial visibility)
# ------------------------------------------------------------------------------------------

_FIELDS = ("T_bar", "Q_bar", "c_R_s", "tau")


@pytest.mark.parametrize("refine", [False, True])
def test_design_weights_none_and_ones_are_bit_identical(rng, refine):
    s = random_three_views(rng, 10)
    noisy = pixel_noise(rng, s.m_c, 2e-3)
    est = DesignTensorEstimator(s.m_s, s.m_d, s.d_R_s, s.d_t_s, refine=refine)
    a, b = est(noisy), est(noisy, weights=np.ones(10))
    for f in _FIELDS + ("conditioning", "rms_reprojection"):
        assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f


@pytest.mark.parametrize("refine", [False, True])
def test_design_zero_weights_equal_dropping_the_points(rng, refine):
    for _ in range(5):
        s = random_three_views(rng, 12)
        m_c = pixel_noise(rng, s.m_c, 2e-3)
        keep = np.ones(12, bool)
        keep[rng.choice(12, 4, replace=False)] = False
        sub = DesignTensorEstimator(s.m_s[keep], s.m_d[keep], s.d_R_s, s.d_t_s,
                                    refine=refine)(m_c[keep])
        m_c[~keep] = np.nan  # out of view: not read
        est = DesignTensorEstimator(s.m_s, s.m_d, s.d_R_s, s.d_t_s, refine=refine)
        e = est(m_c, weights=keep.astype(float))
        for f in _FIELDS + ("conditioning", "rms_reprojection"):
            np.testing.assert_allclose(getattr(e, f), getattr(sub, f), rtol=1e-9, atol=1e-12,
                                       err_msg=f)


@pytest.mark.parametrize("refine", [False, True])
def test_design_weights_equal_duplicated_points(rng, refine):
    """Twin: weights 1 and 1/sqrt(2) minimise the same sums of squares (linear rows and
    Gauss-Newton residuals) as the points of weight 1 listed twice and the others once."""
    s = random_three_views(rng, 10)
    m_c = pixel_noise(rng, s.m_c, 2e-3)
    w = np.where(np.arange(10) % 3 == 0, 1.0, np.sqrt(0.5))
    idx = np.r_[np.arange(10), np.flatnonzero(w == 1.0)]
    dup = DesignTensorEstimator(s.m_s[idx], s.m_d[idx], s.d_R_s, s.d_t_s,
                                refine=refine)(m_c[idx])
    e = DesignTensorEstimator(s.m_s, s.m_d, s.d_R_s, s.d_t_s, refine=refine)(m_c, weights=w)
    for f in _FIELDS:
        np.testing.assert_allclose(getattr(e, f), getattr(dup, f), atol=1e-12, err_msg=f)


@pytest.mark.parametrize("refine", [False, True])
def test_design_minimum_is_6_points(rng, refine):
    from tfvs_cli.tensor.design import DESIGN_MIN_POINTS

    assert DESIGN_MIN_POINTS == 6
    s = random_three_views(rng, 9)
    T_bar, Q_bar = _bars(s)
    w = np.ones(9)
    w[[0, 3, 8]] = 0.0  # 6 left: exact on exact data
    est = DesignTensorEstimator(s.m_s, s.m_d, s.d_R_s, s.d_t_s, refine=refine)
    np.testing.assert_allclose(est(s.m_c, weights=w).T_bar, T_bar, atol=TOL["tensor"])
    six = DesignTensorEstimator(s.m_s[:6], s.m_d[:6], s.d_R_s, s.d_t_s, refine=refine)
    np.testing.assert_allclose(six(s.m_c[:6]).Q_bar, Q_bar, atol=TOL["tensor"])
    w[1] = 0.0
    with pytest.raises(ValueError, match="5 points have a non-zero weight, at least 6"):
        est(s.m_c, weights=w)
    with pytest.raises(ValueError, match="at least 6"):
        DesignTensorEstimator(s.m_s[:5], s.m_d[:5], s.d_R_s, s.d_t_s)
    # why 6: with 5 points the 12-unknown system has a two-dimensional null space
    with pytest.raises(Degenerate):
        six._estimate(s.m_c[:5], six._F[:5], None, None)
