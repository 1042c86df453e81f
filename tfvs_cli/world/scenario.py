"""A validated configuration turned into geometry: scene, camera, desired and initial poses.

Frames: the world frame is the target frame ``o`` (the points are given in it). The desired
camera pose ``w_T_d`` comes from ``desired``; the initial pose is ``w_T_i = w_T_d @ d_T_i``
with ``d_T_i`` from ``initial_error`` (^dt_i and the theta-u vector of ^dR_i, Table 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tfvs_cli.config.scenario import ScenarioConfig
from tfvs_cli.geometry import PinholeCamera, make_T, rotation_angle, se3_inverse, so3_exp
from tfvs_cli.world.seeding import STREAM_TEXTURE, rng_for


@dataclass(frozen=True, eq=False)
class Scenario:
    """Geometry of one scenario.

    Attributes
    ----------
    points_w : ndarray, shape (N, 3)
        Scene points (dot centres), m, world (= target) frame.
    normals_w : ndarray, shape (N, 3)
        Dot normals, facing the desired camera.
    camera : PinholeCamera
        The true camera.
    K_used : ndarray, shape (3, 3)
        The intrinsics the controller uses (coarse-K studies), else ``camera.K``.
    w_T_d, w_T_i, d_T_i : ndarray, shape (4, 4)
    dt : float
        Frame period, s.
    """

    points_w: np.ndarray
    normals_w: np.ndarray
    camera: PinholeCamera
    K_used: np.ndarray
    w_T_d: np.ndarray
    w_T_i: np.ndarray
    d_T_i: np.ndarray
    dt: float
    surfaces: tuple = ()


def build_scenario(cfg: ScenarioConfig) -> Scenario:
    """Geometry of a validated configuration (see :mod:`tfvs_cli.config.scenario`)."""
    cam = cfg.camera
    camera = PinholeCamera.from_params(cam.fx, cam.fy, cam.cx, cam.cy,
                                       cam.width, cam.height)
    K_used = camera.K
    if cfg.measurement.K_used is not None:
        fx, fy, cx, cy = cfg.measurement.K_used
        K_used = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    des = cfg.desired
    w_T_d = make_T(so3_exp(np.deg2rad(des.rotation_deg)), des.position_m)
    ie = cfg.initial_error
    d_T_i = make_T(so3_exp(np.deg2rad(ie.rotation_deg)), ie.translation_m)
    w_T_i = w_T_d @ d_T_i
    if cfg.scene.type == "textured":
        surfaces, points = _textured_target(cfg, camera, w_T_d, w_T_i)
    else:
        surfaces, points = (), np.asarray(cfg.scene.points, dtype=float)
    # Dots face the desired camera's optical axis (a flat target seen head-on at the goal).
    normals = np.tile(-w_T_d[:3, 2], (len(points), 1))
    return Scenario(points, normals, camera, K_used, w_T_d, w_T_i, d_T_i,
                    1.0 / cam.rate_hz, tuple(surfaces))


def _textured_target(cfg: ScenarioConfig, camera: PinholeCamera, w_T_d, w_T_i):
    """A textured box (three faces) and the 3-D points of its corners seen in the desired
    view that are also visible, unoccluded, in the initial view (section 6.3's KLT scene).

    The texture is drawn from the scenario seed; the corners are selected in the rendered
    desired image (Shi-Tomasi) and back-projected onto the faces.
    """
    from tfvs_cli.vision.klt import select_features
    from tfvs_cli.vision.render import backproject_to_surfaces, make_box_target, render_textured

    rng = rng_for(cfg.seed, STREAM_TEXTURE)
    surfaces = make_box_target(rng, size_m=0.4, relief_m=0.2)
    d_T_w = se3_inverse(w_T_d)
    image = render_textured(camera, d_T_w[:3, :3], d_T_w[:3, 3], surfaces)
    uv = select_features(image, 4 * cfg.scene.texture_features)
    X, face = backproject_to_surfaces(camera, d_T_w[:3, :3], d_T_w[:3, 3], surfaces, uv)
    keep = face >= 0
    for j, surf in enumerate(surfaces):
        # corners near a face's edge straddle a depth discontinuity: KLT drifts or loses them
        h, w = surf.texture.shape
        rel = X - surf.origin_w
        a, b = rel @ surf.axis_x_w, rel @ surf.axis_y_w
        near_edge = np.minimum.reduce([a, w * surf.texel_m - a, b, h * surf.texel_m - b]) < 0.03
        keep &= ~((face == j) & near_edge)
    X = X[keep]
    # keep the points the initial camera sees on the same face point (not occluded)
    i_T_w = se3_inverse(w_T_i)
    _, uv_i, Z_i = camera.project(i_T_w[:3, :3], i_T_w[:3, 3], X)
    ok = camera.in_front(Z_i) & camera.in_image(uv_i, margin=20.0)
    X_back, _ = backproject_to_surfaces(camera, i_T_w[:3, :3], i_T_w[:3, 3], surfaces,
                                        uv_i[ok])
    ok[ok] = np.linalg.norm(X_back - X[ok], axis=1) < 1e-6
    X = X[ok][: cfg.scene.texture_features]
    if len(X) < 8:
        raise ValueError(f"only {len(X)} textured features are visible in both views")
    return surfaces, X


def view_of(scn: Scenario, w_T_c: np.ndarray):
    """True projection of the scene from camera pose ``w_T_c``.

    Returns
    -------
    uv : ndarray, shape (N, 2)
        Pixels.
    Z : ndarray, shape (N,)
        Depths, m.
    """
    c_T_w = se3_inverse(w_T_c)
    _, uv, Z = scn.camera.project(c_T_w[:3, :3], c_T_w[:3, 3], scn.points_w)
    return uv, Z


def pose_error(w_T_c: np.ndarray, w_T_d: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (rad) error between the current and desired poses.

    The paper's e_T = |t_f - t_d| and the rotation angle of ^dR_c (both frames expressed in
    the world frame, section 6.2.1).
    """
    dt = float(np.linalg.norm(w_T_c[:3, 3] - w_T_d[:3, 3]))
    return dt, rotation_angle(w_T_d[:3, :3].T @ w_T_c[:3, :3])
