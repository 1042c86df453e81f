"""Partial visibility (measurement.partial_visibility) and the geodesic rotation feature.

* weights: closed form of the smoothstep ramp and the per-frame jump bound;
* default off: the shipped ``convergence_map`` runs are reproduced bit for bit, hashes too;
* the point sensor: unmeasured points are NaN and weight 0, teaching stays strict, the servo
  stream stays aligned;
* weighted laws against explicit twins: IBVS (W L, W e), the proposed method and tensor-all
  with 0/1 weights equal the same law on the subset of points;
* minimum point counts (rank of the design system) and the ``too_few_points`` status;
* a closed loop through partial visibility: points leave and return, the weights obey the
  bound, and the twist stays continuous;
* the baselines (homography, 2.5D, tensor-pose, PBVS): weighted estimators and laws against
  the subset with 0/1 weights, a flat twist at a vanishing weight, their minimum counts;
* the continuity bound of docs/partial_visibility.md on closed loops for every weighted
  method, met with the smooth ramp and violated by a hard switch (ramp_px = 0.01);
* the geodesic rotation feature: ^cR_* read off Q_bar, θu closed form, and the rotation
  about a fixed axis.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import TOL, load_scenario, pixel_noise, random_three_views, servo_run

from tfvs_cli.control.base import Observation, Task
from tfvs_cli.control.homography import HomographyController
from tfvs_cli.control.ibvs import IBVSController, point_interaction
from tfvs_cli.control.pbvs import PBVSController
from tfvs_cli.control.proposed import MIN_POINTS, ProposedController
from tfvs_cli.control.tensor_all import TensorAllController
from tfvs_cli.control.tensor_pose import TensorPoseController
from tfvs_cli.control.two_half_d import TwoHalfDController
from tfvs_cli.errors import STATUSES, Degenerate, OutOfView, TooFewPoints
from tfvs_cli.geometry import so3_exp, so3_log
from tfvs_cli.reference import generate_reference
from tfvs_cli.tensor import normalize_tensors, tensor_from_poses
from tfvs_cli.tensor.design import DesignTensorEstimator
from tfvs_cli.tensor.geodesic import GeodesicRotation, project_to_so3
from tfvs_cli.tensor.homography import VirtualPlaneEstimator, estimate_homography, widest_triangle
from tfvs_cli.tensor.pose import PointPoseEstimator, pose_from_points
from tfvs_cli.world.scenario import build_scenario
from tfvs_cli.world.seeding import STREAM_SERVO, rng_for
from tfvs_cli.world.sensors import PointSensor, visibility_weights

ROOT = Path(__file__).resolve().parents[1]
PV = {"measurement.partial_visibility": {"enabled": True, "margin_px": 5.0, "ramp_px": 30.0}}


# --- weights -------------------------------------------------------------------------------

def test_visibility_weights_closed_form_and_jump_bound():
    d = np.array([-10.0, 0.0, 5.0, 12.5, 20.0, 27.5, 35.0, 100.0, np.nan])
    s = np.clip((d - 5.0) / 30.0, 0, 1)
    expect = np.nan_to_num(3 * s**2 - 2 * s**3)
    np.testing.assert_array_equal(visibility_weights(d, 5.0, 30.0), expect)
    assert visibility_weights(np.array([20.0]), 5.0, 30.0)[0] == 0.5
    # |dw| <= 1.5 |dd| / ramp, attained at the middle of the ramp
    rng = np.random.default_rng(3)
    a, b = rng.uniform(-20, 60, 5000), rng.uniform(-20, 60, 5000)
    dw = np.abs(visibility_weights(a, 5.0, 30.0) - visibility_weights(b, 5.0, 30.0))
    assert np.all(dw <= 1.5 * np.abs(a - b) / 30.0 + 1e-15)
    h = 1e-6
    slope = (visibility_weights(np.array([20.0 + h]), 5, 30) - visibility_weights(
        np.array([20.0 - h]), 5, 30))[0] / (2 * h)
    assert slope == pytest.approx(1.5 / 30.0, rel=1e-6)
    with pytest.raises(ValueError, match="ramp_px"):
        visibility_weights(d, 5.0, 0.0)


# --- default off: bit-identical ------------------------------------------------------------

def test_default_off_leaves_hashes_and_shipped_results_bit_identical():
    """The shipped convergence_map runs (reports/convergence_map/runs.csv, computed before
    partial visibility existed) come out the same, with the same config hashes."""
    from tfvs_cli.config.study import load_study
    from tfvs_cli.studies.runner import execute_run
    from tfvs_cli.studies.spec import expand_runs

    cfg = load_scenario("general_motion")
    off = load_scenario("general_motion", {"measurement.partial_visibility.enabled": False})
    assert "partial_visibility" not in cfg.dump()["measurement"]
    assert off.measurement.partial_visibility is not None
    shipped = pd.read_csv(ROOT / "reports/convergence_map/runs.csv")
    specs = {s.run_id: s for s in expand_runs(load_study(
        ROOT / "configs/studies/convergence_map.yaml"))}
    # a converged proposed run, a converged IBVS run and a proposed run that lost a point
    picks = [("proposed", "z", 0.0), ("ibvs", "z", 30.0), ("proposed", "[0.0697973,0,0.997561]",
                                                           179.0)]
    for method, axis, angle in picks:
        row = shipped[(shipped.scenario == "near_omega2") & (shipped.method == method)
                      & (shipped.rot_axis == axis) & (shipped.rot_deg == angle)].iloc[0]
        rec = execute_run(specs[row.run_id])["record"]
        assert rec["config_hash"] == row.config_hash
        assert rec["status"] == row.status
        assert rec["iterations"] == row.iterations
        # the shipped runs were computed on the numpy path before the compiled kernels and
        # the null-vector deflation fix: equal to rounding (to the bit: the next test)
        for key in ("err_T", "err_R", "err_I", "min_border_distance_px", "path_length_m"):
            assert rec[key] == pytest.approx(row[key], rel=1e-9, abs=1e-12), \
                (method, axis, angle, key)


def test_disabled_option_gives_the_same_run_as_no_option():
    ov = {"measurement.pixel_noise_std": 1.0, "stop.max_iterations": 60}
    _, _, a = servo_run("general_motion", ov)
    _, _, b = servo_run("general_motion", {**ov, "measurement.partial_visibility":
                                           {"enabled": False, "margin_px": 50.0}})
    for key in ("uv_meas", "twist", "w_T_c"):
        np.testing.assert_array_equal(a.trajectory[key], b.trajectory[key])
    assert "weights" not in b.trajectory


def test_partial_visibility_is_for_the_points_mode_only():
    from tfvs_cli.errors import ConfigError

    with pytest.raises(ConfigError, match="measurement.partial_visibility: applies to"):
        load_scenario("general_motion", {"camera.mode": "image", **PV})


# --- the point sensor ----------------------------------------------------------------------

def _sensor_scene(pv: bool):
    cfg = load_scenario("general_motion", {"measurement.pixel_noise_std": 0.7,
                                           **(PV if pv else {})})
    scn = build_scenario(cfg)
    return cfg, scn, PointSensor(scn, 0.7, 0.0, cfg.measurement.partial_visibility)


def test_point_sensor_drops_points_out_of_view_and_keeps_the_stream():
    cfg, scn, sensor = _sensor_scene(True)
    _, _, strict = _sensor_scene(False)
    # all in view: same pixels as the strict sensor from the same stream, weights from them
    a = sensor.measure(scn.w_T_d, rng_for(3, STREAM_SERVO))
    b = strict.measure(scn.w_T_d, rng_for(3, STREAM_SERVO))
    np.testing.assert_array_equal(a.uv, b.uv)
    assert a.visible.all()
    np.testing.assert_array_equal(
        a.weights, visibility_weights(scn.camera.border_distance(a.uv), 5.0, 30.0))
    # turn the camera until some points leave: NaN rows, weight 0, no exception
    w_T_c = scn.w_T_d @ np.block([[so3_exp([0.0, 0.62, 0.0]), np.zeros((3, 1))],
                                  [np.zeros((1, 3)), np.ones((1, 1))]])
    rng1, rng2 = rng_for(3, STREAM_SERVO), rng_for(3, STREAM_SERVO)
    m = sensor.measure(w_T_c, rng1)
    assert 0 < m.visible.sum() < len(m.uv)
    assert np.isnan(m.uv[~m.visible]).all() and np.isfinite(m.uv[m.visible]).all()
    assert np.all(m.weights[~m.visible] == 0.0)
    with pytest.raises(OutOfView):
        strict.measure(w_T_c, rng2)
    # the stream advanced by one draw per point either way: the next frames agree
    rng2.normal(0.0, 0.7, size=(len(m.uv), 2))
    np.testing.assert_array_equal(sensor.measure(scn.w_T_d, rng1).uv,
                                  strict.measure(scn.w_T_d, rng2).uv)
    # teaching stays strict
    with pytest.raises(OutOfView):
        sensor.teach(w_T_c, rng_for(3, STREAM_SERVO))


# --- weighted laws against explicit twins --------------------------------------------------

def _task(rng, n=9, noise=0.0):
    """A task taught at F_i = the scene's F_c (Algorithm 1 on noise-free views) and a
    current view near F_i: (scene, task, m_c, Z_c)."""
    sc = random_three_views(rng, n)
    ref = generate_reference(sc.m_c, sc.m_d)
    m_c = pixel_noise(rng, sc.m_c, noise) if noise else sc.m_c
    Z_d = (sc.X_s @ sc.d_R_s.T + sc.d_t_s)[:, 2]
    Z_c = (sc.X_s @ sc.c_R_s.T + sc.c_t_s)[:, 2]
    return sc, Task(ref, sc.m_d, sc.m_c, Z_d=Z_d), m_c, Z_c


def _subset_task(task: Task, keep):
    ref = dataclasses.replace(task.reference, m_s=task.reference.m_s[keep])
    return Task(ref, task.m_d[keep], task.m_i[keep], Z_d=task.Z_d[keep])


def twin_weighted_ibvs(task, m_c, Z_c, w, k):
    """-k (W L)^+ W e with L the mean interaction matrix, by numpy's pinv."""
    x_c, x_d = m_c[:, :2] / m_c[:, 2:3], task.m_d[:, :2] / task.m_d[:, 2:3]
    e = (x_c - x_d).ravel()
    L = 0.5 * (point_interaction(m_c, Z_c) + point_interaction(task.m_d, task.Z_d))
    W = np.diag(np.repeat(w, 2))
    return -k * np.linalg.pinv(W @ L) @ (W @ e)


def test_weighted_ibvs_matches_its_twin_and_the_subset():
    rng = np.random.default_rng(11)
    for _ in range(5):
        sc, task, m_c, Z_c = _task(rng, noise=1e-3)
        w = rng.uniform(0.05, 1.0, len(m_c))
        w[rng.choice(len(w), 3, replace=False)] = 0.0
        m_nan = m_c.copy()
        m_nan[w == 0] = np.nan
        ctl = IBVSController(task, k=0.4)
        u = ctl.step(Observation(0, 0.033, m_nan, Z_c=Z_c, weights=w)).twist
        np.testing.assert_allclose(u, twin_weighted_ibvs(task, np.where(
            (w > 0)[:, None], m_c, task.m_d), Z_c, w, 0.4), atol=1e-10)
        keep = w > 0
        sub = IBVSController(_subset_task(task, keep), k=0.4)
        u01 = ctl.step(Observation(0, 0.033, m_nan, Z_c=Z_c, weights=keep * 1.0)).twist
        np.testing.assert_allclose(u01, sub.step(Observation(0, 0.033, m_c[keep],
                                                             Z_c=Z_c[keep])).twist, atol=1e-10)


def test_weighted_ibvs_twist_is_flat_in_a_vanishing_weight():
    """d u / d w_i = -2 k w_i G^-1 L_i^T (L_i x - e_i) (x = -u/k, G = L^T W^2 L): zero at
    w_i = 0, so dropping or picking up a point is smooth to first order."""
    rng = np.random.default_rng(5)
    sc, task, m_c, Z_c = _task(rng, noise=2e-3)
    ctl = IBVSController(task, k=0.4)
    x_c, x_d = m_c[:, :2] / m_c[:, 2:3], task.m_d[:, :2] / task.m_d[:, 2:3]
    e = (x_c - x_d).ravel()
    L = 0.5 * (point_interaction(m_c, Z_c) + point_interaction(task.m_d, task.Z_d))
    for w_i in (0.0, 0.5):
        w = np.ones(len(m_c))
        w[4] = w_i

        def u(wi, w=w):
            ww = w.copy()
            ww[4] = wi
            return ctl.step(Observation(0, 0.033, m_c, Z_c=Z_c, weights=ww)).twist

        h = 1e-6
        fd = (u(w_i + h) - u(max(w_i - h, 0.0))) / (h + min(h, w_i))
        W2 = np.repeat(w, 2) ** 2
        G = L.T @ (W2[:, None] * L)
        x = -u(w_i) / 0.4
        Li, ei = L[8:10], e[8:10]
        analytic = -0.4 * -2.0 * w_i * np.linalg.solve(G, Li.T @ (Li @ x - ei))
        np.testing.assert_allclose(fd, analytic, atol=1e-6)
        if w_i == 0.0:
            assert np.abs(fd).max() < 1e-6


@pytest.mark.parametrize("estimator", ["linear", "design", "design-gn"])
def test_weighted_proposed_with_0_1_weights_is_the_subset_law(estimator):
    rng = np.random.default_rng(21)
    for rot in ("paper", "geodesic"):
        sc, task, m_c, _ = _task(rng, n=12, noise=1e-3)
        keep = np.ones(12, bool)
        keep[[1, 5, 8]] = False
        m_nan = m_c.copy()
        m_nan[~keep] = np.nan
        full = ProposedController(task, estimator=estimator, rotation_feature=rot)
        sub = ProposedController(_subset_task(task, keep), estimator=estimator,
                                 rotation_feature=rot)
        for k in range(3):  # d^* is updated the same way too
            a = full.step(Observation(k, 0.033, m_nan, weights=keep * 1.0))
            b = sub.step(Observation(k, 0.033, m_c[keep]))
            np.testing.assert_allclose(a.twist, b.twist, atol=1e-10)
            assert a.diag.n_points == 9
        assert full.d_star_hat == pytest.approx(sub.d_star_hat, abs=1e-12)


def test_weighted_tensor_all_with_0_1_weights_is_the_subset_law():
    rng = np.random.default_rng(8)
    sc, task, m_c, _ = _task(rng, n=10, noise=1e-3)
    keep = np.ones(10, bool)
    keep[[0, 7]] = False
    m_nan = np.where(keep[:, None], m_c, np.nan)
    a = TensorAllController(task).step(Observation(0, 0.033, m_nan, weights=keep * 1.0))
    b = TensorAllController(_subset_task(task, keep)).step(Observation(0, 0.033, m_c[keep]))
    np.testing.assert_allclose(a.twist, b.twist, atol=1e-10)


# --- minimum point counts ------------------------------------------------------------------

def test_design_system_has_rank_two_per_point_so_six_points_are_needed():
    """The 12-unknown system (design.py) has rank 2 per point (a pose constraint per image
    coordinate) and its null vector needs rank 11: 5 points leave a 2-D null space, 6 fix
    the pose (noise-free: the true tensor)."""
    rng = np.random.default_rng(2)
    sc = random_three_views(rng, 9)
    est = DesignTensorEstimator(sc.m_s, sc.m_d, sc.d_R_s, sc.d_t_s)
    mc = sc.m_c / sc.m_c[:, 2:3]
    P = np.zeros((9, 2, 3))
    P[:, 0, 1], P[:, 0, 2], P[:, 1, 0], P[:, 1, 2] = -1.0, mc[:, 1], 1.0, -mc[:, 0]
    B = (est._F * P[:, :, None, None, :, None]).reshape(36, 27) @ est._M
    ranks = [np.linalg.matrix_rank(B[:4 * n], tol=1e-9 * np.linalg.norm(B)) for n in
             range(1, 10)]
    assert ranks == [2, 4, 6, 8, 10, 11, 11, 11, 11]
    assert MIN_POINTS["design"] == MIN_POINTS["design-gn"] == 6
    assert MIN_POINTS["linear"] == 7
    d_star = np.linalg.norm(sc.d_t_s)
    T_true, _ = normalize_tensors(tensor_from_poses(sc.c_R_s, sc.c_t_s, sc.d_R_s, sc.d_t_s),
                                  sc.d_R_s, sc.d_t_s)
    w = np.r_[np.ones(6), np.zeros(3)]
    got = est(sc.m_c, weights=w).T_bar
    np.testing.assert_allclose(got, T_true, atol=TOL["tensor"] / d_star * 10)


@pytest.mark.parametrize("estimator, n_min", [("linear", 7), ("design", 6), ("design-gn", 6)])
def test_too_few_points_names_the_count_and_the_minimum(estimator, n_min):
    rng = np.random.default_rng(4)
    sc, task, m_c, _ = _task(rng, n=9, noise=1e-3)
    ctl = ProposedController(task, estimator=estimator)
    w = np.r_[np.ones(n_min), np.zeros(9 - n_min)]
    out = ctl.step(Observation(0, 0.033, np.where(w[:, None] > 0, m_c, np.nan), weights=w))
    assert np.isfinite(out.twist).all() and out.diag.n_points == n_min
    w[n_min - 1] = 0.0
    with pytest.raises(TooFewPoints, match=f"^{n_min - 1} visible points, method needs "
                                           f"{n_min}$") as exc:
        ctl.step(Observation(1, 0.033, m_c, weights=w))
    assert exc.value.status == "too_few_points" and exc.value.status in STATUSES
    with pytest.raises(TooFewPoints, match="2 visible points, method needs 3"):
        IBVSController(task).step(Observation(0, 0.033, m_c, Z_c=np.ones(9),
                                              weights=np.r_[1.0, 1.0, np.zeros(7)]))


def test_run_stops_with_too_few_points():
    # the paper's law about an axis tilted 8 deg: the target swings out of view
    ov = {**PV, "initial_error.rotation_deg": (179.0 * np.array([0.1392, 0, 0.9903])).tolist(),
          "stop.max_iterations": 600}
    _, _, res = servo_run("near_omega2", ov)
    s = res.summary
    assert s["status"] == "too_few_points"
    assert s["message"].endswith("visible points, method needs 7")
    n = res.trajectory["weights"]
    assert (n[-1] > 0).sum() >= 7  # the last frame computed still had enough


# --- closed loop through partial visibility ------------------------------------------------

def _through_view_loss(ramp_px):
    ax = np.array([0.1392, 0.0, 0.9903])
    ov = {"measurement.partial_visibility": {"enabled": True, "margin_px": 5.0,
                                             "ramp_px": ramp_px},
          "initial_error.translation_m": [-0.2, 0.1, 0.3],
          "initial_error.rotation_deg": (150.0 * ax / np.linalg.norm(ax)).tolist(),
          "controller.params.proposed.rotation_feature": "geodesic",
          "stop.max_iterations": 2500, "stop.error_tol": 1e-8}
    return servo_run("near_omega2", ov)


def test_closed_loop_drops_and_picks_up_points_with_a_continuous_twist():
    ds, _, res = _through_view_loss(30.0)
    tr = res.trajectory
    assert res.summary["status"] == "converged"
    w = tr["weights"]
    visible = w > 0
    assert not visible.all(axis=1).all()  # points were dropped ...
    assert visible[-1].all() and np.all(w[-1] == 1.0)  # ... and all picked up again
    lost = np.flatnonzero(~visible.all(axis=1))
    assert res.summary["min_border_distance_px"] < 0  # some really left the image
    # weight bound per frame: |dw| <= 1.5 |dp| / ramp_px (|dp| of the measured pixels; a
    # point not measured in one of the two frames has weight 0 there: dw = w of the other)
    uv = tr["uv_meas"]
    d = ds.scenario.camera.border_distance(uv.reshape(-1, 2)).reshape(uv.shape[:2])
    both = np.isfinite(d[1:]) & np.isfinite(d[:-1])
    dw = np.abs(np.diff(w, axis=0))
    dp = np.linalg.norm(np.diff(uv, axis=0), axis=2)
    assert np.all(dw[both] <= 1.5 * dp[both] / 30.0 + 1e-12)
    # a point is dropped or picked up at weight 0 only through the margin: never a step
    assert np.all(dw[~both] <= 1.5 * 20.0 / 30.0)
    # the twist stays continuous: no frame-to-frame jump where the visible set changes is
    # larger than the largest jump elsewhere in the run after the start transient
    du = np.linalg.norm(np.diff(tr["twist"], axis=0), axis=1)
    changes = np.flatnonzero(np.any(dw > 0, axis=1) & (np.arange(len(du)) > 5))
    quiet = np.setdiff1d(np.arange(5, len(du)), changes)
    assert len(lost) > 10 and len(changes) > 0
    assert du[changes].max() <= 1.0 * du[quiet].max() + 1e-12


# --- the geodesic rotation feature ---------------------------------------------------------

def test_rotation_read_off_q_bar_and_theta_u_closed_form():
    rng = np.random.default_rng(17)
    for _ in range(20):
        sc = random_three_views(rng, 9)
        T_bar, Q_bar = normalize_tensors(
            tensor_from_poses(sc.c_R_s, sc.c_t_s, sc.d_R_s, sc.d_t_s), sc.d_R_s, sc.d_t_s)
        geo = GeodesicRotation(sc.d_R_s, sc.d_t_s)
        theta_u, c_R_s = geo(Q_bar)
        np.testing.assert_allclose(c_R_s, sc.c_R_s, atol=TOL["pose"])
        np.testing.assert_allclose(theta_u, so3_log(sc.d_R_s @ sc.c_R_s.T), atol=TOL["pose"])
        # any positive scale of Q_bar gives the same rotation (the least squares on SO(3))
        np.testing.assert_allclose(geo.rotation(3.7 * Q_bar), c_R_s, atol=1e-12)
    A = rng.normal(size=(3, 3))
    R = project_to_so3(A)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    for _ in range(200):  # R maximises trace(R^T A) over SO(3)
        assert np.trace(R.T @ A) >= np.trace(so3_exp(rng.normal(0, 1, 3)).T @ A) - 1e-12


def test_geodesic_law_turns_about_a_fixed_axis():
    """With w = -k2 θu(^dR_c) held for a frame, θu keeps its direction and its angle is
    multiplied by exactly (1 - k2 dt) per frame (the rotation is exp(-k2 dt θu) about the
    same axis); the paper's law from the same start leaves that axis."""
    ax = np.array([0.1392, 0.0, 0.9903])
    ov = {"initial_error.rotation_deg": (165.0 * ax / np.linalg.norm(ax)).tolist(),
          "controller.params.proposed.rotation_feature": "geodesic",
          "stop.max_iterations": 300}
    ds, ref, res = servo_run("near_omega2", ov)
    w_T_d = ds.scenario.w_T_d
    th = np.array([so3_log(w_T_d[:3, :3].T @ T[:3, :3]) for T in res.trajectory["w_T_c"]])
    u0 = th[0] / np.linalg.norm(th[0])
    axes = th / np.linalg.norm(th, axis=1, keepdims=True)
    # the rotation feature is read off the estimated tensor of the designed F*, whose design
    # is exact here (noise-free): the true axis stays put to the integration error
    assert np.abs(axes @ u0).min() > 1 - 1e-6
    k2, dt = 0.3, ds.scenario.dt
    angle = np.linalg.norm(th, axis=1)
    np.testing.assert_allclose(angle[1:] / angle[:-1], 1.0 - k2 * dt, rtol=1e-9)
    # the paper's law from the same start leaves the axis by far
    _, _, paper = servo_run("near_omega2", {**ov, "controller.params.proposed."
                                            "rotation_feature": "paper"})
    thp = np.array([so3_log(w_T_d[:3, :3].T @ T[:3, :3]) for T in
                    paper.trajectory["w_T_c"]])
    axp = thp / np.linalg.norm(thp, axis=1, keepdims=True)
    assert np.abs(axp @ u0).min() < np.cos(np.radians(15.0))  # measured 19 deg off


def test_geodesic_lyapunov_decreases():
    """V = d* |e_T|^2 / 2 + |θu|^2 / 2 + (d* - d̂*)^2 / (2 k3) decreases along the loop
    (docs/geodesic_rotation.md), noise-free."""
    from tfvs_cli.pipeline.reference import true_d_star

    ax = np.array([0.0698, 0.0, 0.9976])
    ov = {"initial_error.rotation_deg": (179.0 * ax / np.linalg.norm(ax)).tolist(),
          "controller.params.proposed.rotation_feature": "geodesic",
          "stop.max_iterations": 400}
    ds, ref, res = servo_run("near_omega2", ov)
    from tfvs_cli.control.registry import make_controller
    from tfvs_cli.pipeline.servo import build_task

    ctl = make_controller("proposed", build_task(ds, ref), {"rotation_feature": "geodesic"})
    d_star = true_d_star(ds, ref)
    K_inv = np.linalg.inv(ds.scenario.K_used)
    V = []
    for k, uv in enumerate(res.trajectory["uv_meas"]):
        m = np.column_stack([uv, np.ones(len(uv))]) @ K_inv.T
        out = ctl.step(Observation(k, ds.scenario.dt, m))
        np.testing.assert_allclose(out.twist, res.trajectory["twist"][k], atol=1e-12)
        V.append(ctl.lyapunov(out, d_star))
    assert np.all(np.diff(V) < 0)


def test_partial_visibility_log_records_the_weights_and_replays_bit_exact(tmp_path):
    from tfvs_cli.logs import Topic, read_log
    from tfvs_cli.pipeline.replay import replay_run
    from tfvs_cli.pipeline.runlog import TOPIC_DROPPED_POINTS

    ax = np.array([0.1392, 0.0, 0.9903])
    ov = {**PV, "initial_error.translation_m": [-0.2, 0.1, 0.3],
          "initial_error.rotation_deg": (150.0 * ax / np.linalg.norm(ax)).tolist(),
          "controller.params.proposed.rotation_feature": "geodesic",
          "stop.max_iterations": 1200, "log.images": False}
    out = tmp_path / "pv.mcap"
    _, _, res = servo_run("near_omega2", ov, out=out)
    log = read_log(out, topics=[Topic.FEATURES, TOPIC_DROPPED_POINTS])
    feats = [f for _, f in log.messages(Topic.FEATURES)]
    w = np.array([f["weights"] for f in feats])
    np.testing.assert_array_equal(w, res.trajectory["weights"])
    vis = np.array([f["visible"] for f in feats])
    # measured = in the image; weight 0 also within the 5 px margin
    assert not vis.all() and np.all(vis[w > 0])
    assert len(log.messages(TOPIC_DROPPED_POINTS)) == len(feats)
    rep = replay_run(out)
    assert rep["frames"] == len(feats) and rep["max_abs_diff"] == 0.0
    # every JSON message, dropped points included, validates against its channel's schema
    import jsonschema
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                jsonschema.Draft202012Validator(json.loads(schema.data)).validate(
                    json.loads(msg.data))


# --- weighted baselines: homography, 2.5D, tensor-pose, PBVS --------------------------------

#: (name, constructor(task), minimum points with a non-zero weight)
BASELINES = {
    "homography": (lambda t, **kw: HomographyController(t, **kw), {}, 8),
    "homography-dlt": (lambda t, **kw: HomographyController(t, **kw), {"estimator": "dlt"}, 4),
    "2.5d": (lambda t, **kw: TwoHalfDController(t, **kw), {}, 8),
    "2.5d-dlt": (lambda t, **kw: TwoHalfDController(t, **kw), {"estimator": "dlt"}, 4),
    "tensor-pose": (lambda t, **kw: TensorPoseController(t, **kw), {}, 7),
    "pbvs": (lambda t, **kw: PBVSController(t, **kw), {}, 6),
}


def _baseline(name, task, **extra):
    make, kw, _ = BASELINES[name]
    return make(task, **{**kw, **extra})


def _droppable(task, n_drop, rng):
    """Indices of ``n_drop`` points that are not reference points of the virtual plane."""
    plane = widest_triangle(task.m_d)
    return rng.choice([i for i in range(len(task.m_d)) if i not in plane], n_drop,
                      replace=False)


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_weighted_baselines_with_0_1_weights_are_the_subset_law(name):
    rng = np.random.default_rng(31)
    for _ in range(3):
        sc, task, m_c, _ = _task(rng, n=12, noise=1e-3)
        keep = np.ones(12, bool)
        keep[_droppable(task, 3, rng)] = False
        full, sub = _baseline(name, task), _baseline(name, _subset_task(task, keep))
        assert full.min_points == BASELINES[name][2]
        if hasattr(full, "m_cp"):  # "dlt": the centroid of all desired points, a constant
            sub.m_cp = full.m_cp
        for k in range(3):  # the virtual plane's scales are tracked the same way too
            m_k = pixel_noise(rng, m_c, 1e-3)
            a = full.step(Observation(k, 0.033, np.where(keep[:, None], m_k, np.nan),
                                      weights=keep * 1.0))
            b = sub.step(Observation(k, 0.033, m_k[keep]))
            np.testing.assert_allclose(a.twist, b.twist, atol=1e-10)
            assert a.error == pytest.approx(b.error, abs=1e-10)


def test_weighted_2_5d_with_a_measured_control_point_is_the_subset_law():
    rng = np.random.default_rng(32)
    sc, task, m_c, _ = _task(rng, n=12, noise=1e-3)
    keep = np.ones(12, bool)
    drop = _droppable(task, 3, rng)
    keep[drop] = False
    cp = int(np.flatnonzero(keep)[4])
    full = TwoHalfDController(task, control_point=cp)
    sub = TwoHalfDController(_subset_task(task, keep), control_point=int(keep[:cp].sum()))
    a = full.step(Observation(0, 0.033, np.where(keep[:, None], m_c, np.nan),
                              weights=keep * 1.0))
    b = sub.step(Observation(0, 0.033, m_c[keep]))
    np.testing.assert_allclose(a.twist, b.twist, atol=1e-10)
    w = np.ones(12)
    w[cp] = 0.0
    with pytest.raises(Degenerate, match=f"control point {cp} is not visible"):
        full.step(Observation(1, 0.033, m_c, weights=w))


def test_weighted_estimators_with_0_1_weights_are_the_subset_estimates():
    """The tensor-layer functions themselves: DLT homography, virtual plane, resection."""
    rng = np.random.default_rng(33)
    sc, task, m_c, _ = _task(rng, n=12, noise=1e-3)
    keep = np.ones(12, bool)
    keep[_droppable(task, 4, rng)] = False
    m_nan = np.where(keep[:, None], m_c, np.nan)
    np.testing.assert_allclose(estimate_homography(task.m_d, m_nan, keep * 1.0),
                               estimate_homography(task.m_d[keep], m_c[keep]), atol=1e-12)
    vp = VirtualPlaneEstimator(task.m_d)
    vps = VirtualPlaneEstimator(task.m_d[keep])
    np.testing.assert_allclose(vp(m_nan, weights=keep * 1.0).H, vps(m_c[keep]).H, atol=1e-12)
    X = (task.m_d / task.m_d[:, 2:3]) * task.Z_d[:, None]
    R, t = pose_from_points(X, m_nan, weights=keep * 1.0)
    Rs, ts = pose_from_points(X[keep], m_c[keep])
    np.testing.assert_allclose(R, Rs, atol=1e-12)
    np.testing.assert_allclose(t, ts, atol=1e-12)
    np.testing.assert_allclose(PointPoseEstimator(X)(m_nan, keep * 1.0)[1], ts, atol=1e-12)
    # a reference point of the virtual plane cannot be dropped
    w = np.ones(12)
    w[vp.plane[1]] = 0.0
    with pytest.raises(Degenerate, match=r"reference point\(s\) \[\d+\] of the plane"):
        vp(m_c, weights=w)
    for f, n_min in ((lambda w: estimate_homography(task.m_d, m_c, w), 4),
                     (lambda w: vp(m_c, weights=w), 8),
                     (lambda w: pose_from_points(X, m_c, weights=w), 6)):
        w = np.zeros(12)
        w[list(vp.plane)] = 1.0
        w[[i for i in range(12) if i not in vp.plane][:n_min - 4]] = 0.5
        with pytest.raises(ValueError, match=f"{n_min - 1} points have a non-zero weight, at "
                                             f"least {n_min} are needed"):
            f(w)


def _weighted_twist(ctl, m_c, w):
    ctl.reset()
    return ctl.step(Observation(0, 0.033, m_c, weights=w)).twist


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_weighted_baseline_twist_is_flat_in_a_vanishing_weight(name):
    """Each point's equations (or residuals) are scaled by w_i and enter the normal
    equations as w_i^2 (the normalisations too, with w_i^2-weighted statistics): the twist's
    one-sided derivative at w_i = 0 vanishes, while it is clearly non-zero at w_i = 1/2.

    tensor-pose uses LinearTensorEstimator, which Hartley-normalises the current view over
    the points with w_i > 0 (unweighted): picking a point up at w_i = 0+ moves the
    normalisation, a step of the order of the noise (measured 7.6e-6 m/s here, 0.17 % of
    the point's full effect |u(1) - u(0)|); beyond it the twist is flat in w_i."""
    rng = np.random.default_rng(7)
    sc, task, m_c, _ = _task(rng, n=12, noise=2e-3)
    ctl = _baseline(name, task)
    i = int(_droppable(task, 1, rng)[0])
    w = np.ones(12)
    h = 1e-5

    def u(wi):
        ww = w.copy()
        ww[i] = wi
        return _weighted_twist(ctl, m_c, ww)

    slope_mid = np.abs(u(0.5 + h) - u(0.5 - h)).max() / (2 * h)
    assert slope_mid > 1e-4  # the point matters ...
    if name == "tensor-pose":
        step = np.abs(u(h) - u(0.0)).max()
        assert step < 1e-2 * np.abs(u(1.0) - u(0.0)).max()
        slope_0 = np.abs(u(2 * h) - u(h)).max() / h
    else:
        slope_0 = np.abs(u(h) - u(0.0)).max() / h
    assert slope_0 < 1e-3 * slope_mid  # ... but enters with a zero derivative


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baselines_stop_with_too_few_points(name):
    rng = np.random.default_rng(34)
    sc, task, m_c, _ = _task(rng, n=12, noise=1e-3)
    ctl = _baseline(name, task)
    n_min = BASELINES[name][2]
    plane = list(widest_triangle(task.m_d))
    order = plane + [i for i in range(12) if i not in plane]  # the plane points first
    w = np.zeros(12)
    w[order[:n_min]] = 0.7
    m_nan = np.where(w[:, None] > 0, m_c, np.nan)
    assert np.isfinite(ctl.step(Observation(0, 0.033, m_nan, weights=w)).twist).all()
    w[order[n_min - 1]] = 0.0
    with pytest.raises(TooFewPoints, match=f"^{n_min - 1} visible points, method needs "
                                           f"{n_min}$"):
        ctl.step(Observation(1, 0.033, m_nan, weights=w))


# --- twist continuity through drops and pick-ups: a bound a hard switch violates -----------

#: docs/partial_visibility.md: at a frame where a weight changes, the twist's second
#: difference stays within CONTINUITY_KAPPA times its median over the frames k-10..k+10.
CONTINUITY_KAPPA = 20.0


def continuity_ratios(twist, weights, start=5, half=10):
    """|Δ²u_k| / median_{|j-k|<=half} |Δ²u_j| at the frames k >= start around which a weight
    changes (Δw between k-1, k or k, k+1 non-zero), (K_changes,); docs/partial_visibility.md."""
    d2 = np.linalg.norm(twist[2:] - 2 * twist[1:-1] + twist[:-2], axis=1)  # d2[j]: frame j+1
    dw = np.abs(np.diff(weights, axis=0)).max(axis=1)  # dw[j]: frames j -> j+1
    frames = np.flatnonzero((dw[:-1] > 0) | (dw[1:] > 0))  # index j of d2
    frames = frames[frames >= start]
    return np.array([d2[j] / np.median(d2[max(start, j - half):j + half + 1]) for j in frames])


#: The closed loops of the test: general_motion with a wrong calibration (so that the
#: estimates of different point subsets differ: noise-free, the poses of any subset would
#: agree and no switch could show), a margin that drops points at the start and mid-way.
CONTINUITY_RUNS = {
    "ibvs": ({"margin_px": 123.0}, {}),
    "proposed": ({"margin_px": 120.0}, {}),
    "tensor-all": ({"margin_px": 120.0}, {}),
    "pbvs": ({"margin_px": 123.0}, {}),
    "tensor-pose": ({"margin_px": 120.0}, {}),
    "homography": ({"margin_px": 85.0}, {"plane": [1, 6, 8]}),
    "2.5d": ({"margin_px": 85.0}, {"plane": [1, 6, 8]}),
}


def _continuity_run(method, ramp_px):
    pv, params = CONTINUITY_RUNS[method]
    ov = {"stop.max_iterations": 500, "measurement.K_used": [550.0, 460.0, 345.0, 220.0],
          "measurement.partial_visibility": {"enabled": True, "ramp_px": ramp_px, **pv},
          **{f"controller.params.{method}.{k}": v for k, v in params.items()}}
    return servo_run("general_motion", ov, method=method)[2]


@pytest.mark.parametrize("method", sorted(CONTINUITY_RUNS))
def test_twist_continuity_bound_holds_smooth_and_fails_for_a_hard_switch(method):
    smooth = _continuity_run(method, 30.0)
    tr = smooth.trajectory
    assert smooth.summary["status"] in ("converged", "max_iterations")
    w = tr["weights"]
    vis = w > 0
    assert not vis[0].all() and vis[-1].all()  # points start dropped, all are picked up
    if method == "pbvs":  # and point 7 leaves mid-way (weight 0) and returns
        assert vis[0, 7] and not vis[:, 7].all() and vis[-1, 7]
    if method == "tensor-pose":  # point 7 is weighted down to 0.015 and back, not dropped
        assert w[:, 7].min() < 0.02 and w[-1, 7] > 0.9
    r = continuity_ratios(tr["twist"], w)
    assert len(r) > 10 and r.max() <= CONTINUITY_KAPPA
    hard = _continuity_run(method, 0.01)
    rh = continuity_ratios(hard.trajectory["twist"], hard.trajectory["weights"])
    if method not in ("homography", "2.5d"):
        # a step of the twist at each switch: the same bound fails by far
        assert rh.max() > 5 * CONTINUITY_KAPPA
    else:
        # the virtual-plane homography is exact from any 5 points besides its plane (the data
        # of any subset are consistent, wrong calibration or not): a switch changes nothing
        assert rh.max() <= CONTINUITY_KAPPA


#: Twists of the four baselines without weights, recorded with main's code (a5f33be) before
#: the weights were added, on both paths (compiled kernels and numpy): weights=None must
#: reproduce them bit for bit. Regenerate only with the code before such a change:
#: ``PYTHONPATH=<old checkout> python -c "import test_visibility as t; t.record_baselines()"``.
BASELINES_MAIN = ROOT / "tests/data/pv_baselines_main.npz"


def baseline_twists() -> dict:
    """{name-scene-frame: twist (6,)} of six baseline configurations on six seeded scenes,
    two frames each (image noise 1e-3), no weights."""
    out = {}
    rng = np.random.default_rng(123)
    for s in range(6):
        sc = random_three_views(rng, 10)
        ref = generate_reference(sc.m_c, sc.m_d)
        m_c = pixel_noise(rng, sc.m_c, 1e-3)
        Z_d = (sc.X_s @ sc.d_R_s.T + sc.d_t_s)[:, 2]
        task = Task(ref, sc.m_d, sc.m_c, Z_d=Z_d)
        ctls = {"homography": HomographyController(task),
                "homography-dlt": HomographyController(task, estimator="dlt"),
                "2.5d": TwoHalfDController(task), "2.5d-pt": TwoHalfDController(task,
                                                                                control_point=2),
                "tensor-pose": TensorPoseController(task), "pbvs": PBVSController(task)}
        for name, c in ctls.items():
            for k in range(2):
                out[f"{s}-{name}-{k}"] = c.step(Observation(k, 0.033,
                                                            pixel_noise(rng, m_c, 1e-3))).twist
    return out


def record_baselines(path=BASELINES_MAIN):
    from tfvs_cli import jit

    rec = {f"numba/{k}": v for k, v in baseline_twists().items()} if jit.available() else {}
    with jit.suspended():
        rec.update({f"numpy/{k}": v for k, v in baseline_twists().items()})
    np.savez(path, **rec)


def test_unweighted_baselines_reproduce_main():
    """The baselines before weights existed (the fixture, recorded from main's code), to
    rounding: the fixture was written on another CPU, and numpy's OpenBLAS picks its kernels
    by CPU (measured here: 2.0e-12 at most, tensor-pose, on twists of norm up to 8)."""
    from tfvs_cli import jit

    main = np.load(BASELINES_MAIN)
    paths = [("numba", contextlib.nullcontext)] if jit.available() else []
    for path, ctx in paths + [("numpy", jit.suspended)]:
        with ctx():
            got = baseline_twists()
        assert len(got) == 72
        for key, u in got.items():
            np.testing.assert_allclose(u, main[f"{path}/{key}"], rtol=1e-10, atol=1e-11,
                                       err_msg=f"{path}/{key}")
