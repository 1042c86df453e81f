"""Tensor estimators that use the designed reference view (beyond the paper)."""

import numpy as np
import pytest
from conftest import TOL, pixel_noise, random_three_views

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
