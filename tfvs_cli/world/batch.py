"""The per-frame stages of a closed loop that are not the controller, over B loops at once.

Projection, normalisation, border distance, relative pose and free-camera integration of B
loops, as arrays with a leading loop axis. The single run (B = 1) and the lockstep engine
(:mod:`tfvs_cli.pipeline.lockstep`) call the same functions, so each loop gets the same bits
whatever B is: only elementwise operations and reductions over a loop's own points are used,
and every 3x3 product is written out (a batched ``matmul`` may block differently with B).
Sines and cosines are taken per loop with :mod:`math` (numpy's SIMD loops may round
differently from its scalar tail).

With the compiled kernels on, each stage runs its twin in :mod:`tfvs_cli.world._batch_kernels`
instead, which gives these functions' bits (no fast-math; tests/test_batched.py): numpy's
per-call cost on (1, 3, 3) slices was most of a single run's frame (measured: ~400 of
~500 µs per free-camera frame without a log).
"""

from __future__ import annotations

import math

import numpy as np

from tfvs_cli import jit
from tfvs_cli.tensor._kernels import run
from tfvs_cli.world import _batch_kernels as _k

#: Below this rotation angle (rad) the Taylor series of the SE(3) exponential is used, as in
#: :func:`tfvs_cli.geometry.se3_exp`.
SMALL_ANGLE = 1e-6


def _f(a) -> np.ndarray:
    """A C-contiguous float64 array (what the kernels are compiled for)."""
    return np.ascontiguousarray(a, dtype=float)


def _rot_apply(R: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``R_b @ X_bn`` for R (B, 3, 3) and X (B, N, 3), written out: (B, N, 3)."""
    out = np.empty(np.broadcast_shapes(X.shape, (R.shape[0], 1, 3)))
    for i in range(3):
        out[..., i] = (R[:, i, 0, None] * X[..., 0] + R[:, i, 1, None] * X[..., 1]
                       + R[:, i, 2, None] * X[..., 2])
    return out


def _matmul3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A_b @ B_b`` for A, B (B, 3, 3), written out."""
    out = np.empty(A.shape)
    for i in range(3):
        for j in range(3):
            out[:, i, j] = (A[:, i, 0] * B[:, 0, j] + A[:, i, 1] * B[:, 1, j]
                            + A[:, i, 2] * B[:, 2, j])
    return out


def inverse_poses(w_T_c: np.ndarray) -> np.ndarray:
    """``c_T_w`` of B poses ``w_T_c``, (B, 4, 4) -> (B, 4, 4)."""
    R_t = np.swapaxes(w_T_c[:, :3, :3], 1, 2)
    out = np.zeros(w_T_c.shape)
    out[:, :3, :3] = R_t
    out[:, :3, 3] = -_rot_apply(R_t, w_T_c[:, None, :3, 3])[:, 0]
    out[:, 3, 3] = 1.0
    return out


def relative_poses(w_T_c: np.ndarray, w_T_d: np.ndarray) -> np.ndarray:
    """``c_T_d = inv(w_T_c) w_T_d`` of B poses, (B, 4, 4) each -> (B, 4, 4)."""
    if jit.available():
        out = np.empty(np.shape(w_T_c))
        if run(_k.relative_poses, _f(w_T_c), _f(w_T_d), out) is not None:
            return out
    c_T_w = inverse_poses(w_T_c)
    out = np.zeros(w_T_c.shape)
    out[:, :3, :3] = _matmul3(c_T_w[:, :3, :3], w_T_d[:, :3, :3])
    out[:, :3, 3] = _rot_apply(c_T_w[:, :3, :3], w_T_d[:, None, :3, 3])[:, 0] + c_T_w[:, :3, 3]
    out[:, 3, 3] = 1.0
    return out


def project(w_T_c: np.ndarray, points_w: np.ndarray, K: np.ndarray):
    """True projections of the scene points from B camera poses (eq. 2).

    Parameters
    ----------
    w_T_c : ndarray, shape (B, 4, 4)
        Camera poses in the world (target) frame.
    points_w : ndarray, shape (B, N, 3)
        Scene points of each loop, m.
    K : ndarray, shape (B, 3, 3)
        Intrinsics of each loop.

    Returns
    -------
    uv : ndarray, shape (B, N, 2)
        Pixels (inf or NaN for a point in the camera's plane).
    Z : ndarray, shape (B, N)
        Depths, m (negative behind the camera).
    """
    if jit.available():
        points_w = _f(points_w)
        uv, Z = np.empty(points_w.shape[:2] + (2,)), np.empty(points_w.shape[:2])
        if run(_k.project, _f(w_T_c), points_w, _f(K), uv, Z) is not None:
            return uv, Z
    c_T_w = inverse_poses(w_T_c)
    X_c = _rot_apply(c_T_w[:, :3, :3], np.asarray(points_w, dtype=float)) + c_T_w[:, None, :3, 3]
    Z = X_c[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = X_c[..., 0] / Z, X_c[..., 1] / Z
        k = [[K[:, i, j, None] for j in range(3)] for i in range(3)]
        w = k[2][0] * x + k[2][1] * y + k[2][2]
        uv = np.empty(Z.shape + (2,))
        uv[..., 0] = (k[0][0] * x + k[0][1] * y + k[0][2]) / w
        uv[..., 1] = (k[1][0] * x + k[1][1] * y + k[1][2]) / w
    return uv, Z


def normalize(uv: np.ndarray, K_inv: np.ndarray) -> np.ndarray:
    """Normalised homogeneous points ``m = K^-1 p`` (eq. 2) of pixels (B, N, 2), with each
    loop's ``K_inv`` (B, 3, 3): (B, N, 3)."""
    if jit.available():
        uv = _f(uv)
        m = np.empty(uv.shape[:-1] + (3,))
        if run(_k.normalize, uv, _f(K_inv), m) is not None:
            return m
    m = np.empty(uv.shape[:-1] + (3,))
    for i in range(3):
        m[..., i] = (K_inv[:, i, 0, None] * uv[..., 0] + K_inv[:, i, 1, None] * uv[..., 1]
                     + K_inv[:, i, 2, None])
    return m


def border_distance(uv: np.ndarray, width, height) -> np.ndarray:
    """Signed distance of each pixel to the nearest image border, px (negative outside),
    (B, N, 2) -> (B, N); ``width``, ``height`` (B, 1) or scalars, px."""
    return np.minimum(np.minimum(uv[..., 0], width - 1 - uv[..., 0]),
                      np.minimum(uv[..., 1], height - 1 - uv[..., 1]))


def translation_steps(w_T_a: np.ndarray, w_T_b: np.ndarray) -> np.ndarray:
    """Distances between the positions of two sets of B poses, m, (B,)."""
    if jit.available():
        out = np.empty(len(w_T_a))
        if run(_k.translation_steps, _f(w_T_a), _f(w_T_b), out) is not None:
            return out
    d = w_T_b[:, :3, 3] - w_T_a[:, :3, 3]
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])


def integrate_free(w_T_c: np.ndarray, twist: np.ndarray, dt) -> np.ndarray:
    """Free-camera motion over one frame: ``w_T_c exp(dt (v, w))`` for B loops (eq. 5).

    The twist is held constant over the frame and integrated exactly on SE(3) (the closed
    form of :func:`tfvs_cli.geometry.se3_exp`, Taylor series below :data:`SMALL_ANGLE`).

    Parameters
    ----------
    w_T_c : ndarray, shape (B, 4, 4)
    twist : ndarray, shape (B, 6)
        Camera-frame twists (v, w), m/s and rad/s.
    dt : ndarray, shape (B,)
        Frame periods, s.

    Returns
    -------
    ndarray, shape (B, 4, 4)
    """
    if jit.available():
        out = np.empty(np.shape(w_T_c))
        if run(_k.integrate_free, _f(w_T_c), _f(twist), _f(dt), SMALL_ANGLE**2,
               out) is not None:
            return out
    xi = np.asarray(dt, dtype=float)[:, None] * np.asarray(twist, dtype=float)
    v, w = xi[:, :3], xi[:, 3:]
    theta2 = w[:, 0] * w[:, 0] + w[:, 1] * w[:, 1] + w[:, 2] * w[:, 2]
    a, b, c = np.empty_like(theta2), np.empty_like(theta2), np.empty_like(theta2)
    for i, t2 in enumerate(theta2.tolist()):
        if t2 < SMALL_ANGLE**2:
            a[i], b[i], c[i] = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
        else:
            t = math.sqrt(t2)
            s_t = math.sin(t)
            a[i], b[i], c[i] = s_t / t, (1.0 - math.cos(t)) / t2, (t - s_t) / (t2 * t)
    W = np.zeros(w_T_c.shape[:1] + (3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    W2 = _matmul3(W, W)
    eye = np.eye(3)[None]
    R = eye + a[:, None, None] * W + b[:, None, None] * W2
    V = eye + b[:, None, None] * W + c[:, None, None] * W2
    t = _rot_apply(V, v[:, None])[:, 0]
    out = np.zeros(w_T_c.shape)
    out[:, :3, :3] = _matmul3(w_T_c[:, :3, :3], R)
    out[:, :3, 3] = _rot_apply(w_T_c[:, :3, :3], t[:, None])[:, 0] + w_T_c[:, :3, 3]
    out[:, 3, 3] = 1.0
    return out
