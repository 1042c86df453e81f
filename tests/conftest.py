"""Shared test material: the suite's one synthetic scene factory and one tolerance table.

Test files import these as plain helpers (``from conftest import TOL, random_three_views``);
pytest puts ``tests/`` on ``sys.path`` (rootdir conftest, no ``__init__.py``), so no fixture
indirection is needed. Every random helper takes a seeded ``numpy.random.Generator``.

Contents
--------
TOL
    Every tolerance and bound of the suite, with the measured value it was set from.
random_three_views
    Seeded three-view scenes (F*, F_c, F_d) in normalised coordinates: general, planar, or
    with a virtual plane through the first three points.
vision_camera, dot_target, target_pose
    The image-domain scene of the vision tests: a 640 x 480 px camera in front of nine
    discs on a 3 x 3 grid with relief.
load_scenario, servo_run
    A scenario YAML of ``configs/scenarios`` with dotted overrides, taught and servoed.
numpy_path, both_paths
    The numpy twins in place of the compiled kernels (``tfvs_cli.jit.available`` patched to
    False), and a call on both paths.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from tfvs_cli.geometry import PinholeCamera, so3_exp, transform_points

# ------------------------------------------------------------------------------------------
# Tolerance table
# ------------------------------------------------------------------------------------------

#: Tolerances and bounds of the whole suite. Measured values are in the comments.
TOL = {
    # --- tensor algebra and poses: noise-free, double precision -------------------------
    "tensor": 1e-9,  # estimated vs closed-form tensor, up to scale and sign
    "residual": 1e-12,  # trilinear residual (3)
    "identity": 1e-12,  # identity (24)
    "fd": 1e-6,  # finite differences of (28)
    "pose": 1e-9,  # recovered rotation / translation direction
    "triangulation": 1e-10,  # triangulated points, m
    # --- null_vector and its SVD fallback (tests/test_tensor.py) ----------------------------
    "null_vector": 1e-12,  # vs the SVD's last right singular vector, up to sign
    "fast_path_error": 1e-11,  # the fast path alone is worse than this where the estimator
    # falls back (measured 1.2e-9 at s_second / |A|_F = 1.3e-5; <= 2e-13 on good scenes)
    # --- vision, px unless stated (tests/test_vision.py) ------------------------------------
    "centroid_mean": 0.01,  # measured 0.002 (no noise), 0.004 (noise 2, blur 0.8)
    "centroid_max": 0.03,  # measured 0.006 / 0.013
    "coverage_area_rel": 1e-3,  # measured 1.4e-4 mean, 5e-4 max
    "bias_match": 0.03,  # detected centroid - centre projection vs disc_centroid_bias
    "corrected_centre": 0.03,  # measured 0.004 max after correct_centroid_bias
    "track_max": 0.1,  # < 0.1 px over 60 frames; measured ~0.01
    "fast_vs_full": 1e-3,  # windowed tracking vs full-image detection; measured 0.0
    "kernel_twin": 1e-10,  # compiled vision kernels vs their numpy twins; measured <= 1e-13
    "klt_median": 0.1,  # < 0.3 px asked; measured 0.02-0.04 with affine refinement
    # --- closed loops on general_motion (tests/test_estimator_loops.py) ---------------------
    # free camera, points, k1 = k2 = 1, 300 frames (10 s), noise-free
    "loop_translation_m": 1e-4,  # final translation error; measured 1.42e-5 (all estimators)
    "loop_rotation_rad": 2e-4,  # final rotation error; measured 3.36e-5
    "loop_fraction": 1e-3,  # final / initial error; measured 1.7e-5 (t), 4.1e-5 (r)
    "loop_estimators_twist": 1e-9,  # twist of any estimator vs linear, m/s, rad/s;
    # measured <= 3.2e-12 over 400 frames
    "filter_roughness": 0.03,  # |ratio - sqrt((1 - a)^2 / (1 + a))| of frame-to-frame twist
    # differences with/without feature_filter a at 1 px; measured 0.410 vs 0.408 (a = 0.5)
    # --- image-mode loops (tests/test_arm_servo.py) -----------------------------------------
    "image_translation_m": 2e-3,
    "image_feature_px": 1.0,
    "blob_vs_truth_px": 0.5,
    # --- reports.metrics (tests/test_metrics.py) ----------------------------------------------
    "metric": 1e-12,  # closed-form distances, m
    "subsample": 1e-3,  # path_deviation of a long path thinned to 400 samples, m: a kinked
    # maximum (slope 0.6) is missed by <= 0.6 h, h <= 1.5e-3 the half gap (measured 7.5e-4)
}

# ------------------------------------------------------------------------------------------
# Three-view scenes (normalised coordinates)
# ------------------------------------------------------------------------------------------

Structure = Literal["general", "planar", "virtual_plane"]


@dataclass(frozen=True, eq=False)
class ThreeViews:
    """Poses of F_c and F_d relative to F*, the points in F*, and their three views.

    ``plane_n``, ``plane_d``: the plane ``n^T X = d`` (F*, unit n, d > 0) of all the points
    (``planar``) or of the first three (``virtual_plane``); None for ``general``.
    """

    c_R_s: np.ndarray
    c_t_s: np.ndarray
    d_R_s: np.ndarray
    d_t_s: np.ndarray
    X_s: np.ndarray
    m_s: np.ndarray
    m_c: np.ndarray
    m_d: np.ndarray
    plane_n: np.ndarray | None = None
    plane_d: float | None = None


def project(R, t, X):
    """Normalised homogeneous projections (rows) of X in a camera at pose (R, t)."""
    Y = transform_points(R, t, X)
    return Y / Y[:, 2:3]


def random_three_views(rng: np.random.Generator, n: int = 9, *,
                       structure: Structure = "general", rot_std: float = 0.3,
                       trans_std: float = 0.3) -> ThreeViews:
    """A random non-degenerate scene: points about 1-2 m in front of F*, two other cameras
    that see all of them more than 0.3 m in front, translations of about ``trans_std`` m and
    |d_t_s| > 0.1 m.

    ``structure``: ``general`` points in a box; ``planar`` all on a random plane facing F*
    (a degenerate configuration for the trifocal and resection estimates); ``virtual_plane``
    the first three on such a plane and the others up to 0.2 m off it.
    """
    if structure not in ("general", "planar", "virtual_plane"):
        raise ValueError(f"unknown structure {structure!r}")
    normal, dist = None, None
    if structure != "general":
        normal = np.array([rng.normal(0, 0.2), rng.normal(0, 0.2), 1.0])
        normal /= np.linalg.norm(normal)
        dist = float(rng.uniform(1.2, 1.8))
    while True:
        if structure == "general":
            X = rng.uniform([-0.5, -0.5, 1.0], [0.5, 0.5, 2.0], size=(n, 3))
        else:
            X = np.column_stack([rng.uniform(-0.5, 0.5, (n, 2)), np.zeros(n)])
            X[:, 2] = (dist - X[:, :2] @ normal[:2]) / normal[2]  # on n^T X = d
            if structure == "virtual_plane":
                X[3:, 2] += rng.uniform(-0.2, 0.2, n - 3)
        c_R_s, d_R_s = so3_exp(rng.normal(0, rot_std, 3)), so3_exp(rng.normal(0, rot_std, 3))
        c_t_s, d_t_s = rng.normal(0, trans_std, 3), rng.normal(0, trans_std, 3)
        Zc = transform_points(c_R_s, c_t_s, X)[:, 2]
        Zd = transform_points(d_R_s, d_t_s, X)[:, 2]
        if Zc.min() > 0.3 and Zd.min() > 0.3 and np.linalg.norm(d_t_s) > 0.1:
            return ThreeViews(c_R_s, c_t_s, d_R_s, d_t_s, X, X / X[:, 2:3],
                              project(c_R_s, c_t_s, X), project(d_R_s, d_t_s, X),
                              normal, dist)


def pixel_noise(rng: np.random.Generator, m: np.ndarray, std: float) -> np.ndarray:
    """Normalised points ``m`` (N, 3) with Gaussian noise of ``std`` on x, y (third coord 1)."""
    return m + np.column_stack([rng.normal(0, std, (len(m), 2)), np.zeros(len(m))])


# ------------------------------------------------------------------------------------------
# The image-domain scene of the vision tests
# ------------------------------------------------------------------------------------------

#: Dot radius of :func:`dot_target`, m.
DOT_RADIUS = 0.012


def vision_camera() -> PinholeCamera:
    """640 x 480 px camera of the paper's experiments (section 6.1)."""
    return PinholeCamera.from_params(800.0, 800.0, 320.0, 240.0, 640, 480)


def dot_target() -> tuple[np.ndarray, np.ndarray]:
    """Nine non-coplanar dots on a 3 x 3 grid (8 cm pitch, +-4 cm relief), facing -z:
    centres (9, 3) and normals (9, 3) in the target frame."""
    g = np.array([-0.08, 0.0, 0.08])
    C = np.array([[x, y, 0.0] for y in g for x in g])
    C[:, 2] = [0.0, 0.03, -0.02, 0.04, 0.0, -0.03, 0.02, -0.04, 0.01]
    N = np.tile([0.0, 0.0, -1.0], (9, 1))
    return C, N


def target_pose(rng: np.random.Generator, tilt: float = 0.5):
    """Target-in-camera pose (R, t) of a camera 0.45-0.8 m in front of the dots, tilted up to
    ``tilt`` rad about each axis."""
    R = so3_exp(rng.uniform(-tilt, tilt, 3))
    t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0.45, 0.8)])
    return R, t


# ------------------------------------------------------------------------------------------
# Scenario YAMLs
# ------------------------------------------------------------------------------------------

SCENARIOS = Path(__file__).resolve().parents[1] / "configs" / "scenarios"


def load_scenario(name: str, overrides: dict | None = None):
    """``configs/scenarios/<name>.yaml`` with dotted overrides (a validated copy)."""
    from tfvs_cli.config.scenario import load_config, with_overrides

    cfg = load_config(SCENARIOS / f"{name}.yaml")
    return with_overrides(cfg, overrides) if overrides else cfg


def servo_run(name: str, overrides: dict | None = None, *, method: str | None = None,
              out=None):
    """Teach, compute the reference and servo one scenario: (dataset, reference, result)
    with the trajectory kept."""
    from tfvs_cli.pipeline.record import teach
    from tfvs_cli.pipeline.reference import compute_reference
    from tfvs_cli.pipeline.servo import run_servo

    ds, _ = teach(load_scenario(name, overrides))
    ref = compute_reference(ds)
    return ds, ref, run_servo(ds, ref, method=method, out=out, keep_trajectory=True)


# ------------------------------------------------------------------------------------------
# Compiled kernels against their numpy twins
# ------------------------------------------------------------------------------------------


@contextlib.contextmanager
def numpy_path(on: bool = True):
    """Inside the block every dispatch takes the numpy twin (``on=False``: no change)."""
    from tfvs_cli import jit

    saved = jit.available
    if on:
        jit.available = lambda: False
    try:
        yield
    finally:
        jit.available = saved


def both_paths(fn):
    """(fn() with the kernels, fn() on the numpy path)."""
    from tfvs_cli import jit

    assert jit.available(), "numba is importable but the kernels are off"
    compiled = fn()
    with numpy_path():
        reference = fn()
    return compiled, reference
