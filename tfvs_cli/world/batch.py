"""The per-frame stages of a closed loop that are not the controller, over B loops at once.

Projection, normalisation, border distance, relative pose and free-camera integration of B
loops, as arrays with a leading loop axis. The single run (B = 1) and the lockstep engine
(:mod:`tfvs_cli.pipeline.lockstep`) call the same functions, so each loop gets the same bits
whatever B is: only elementwise operations and reductions over a loop's own points are used,
and every 3x3 product is written out (a batched ``matmul`` may block differently with B).
Sines and cosines are taken per loop with :mod:`math` (numpy's SIMD loops may round
differently from its scalar tail).

With one loop (B = 1: every single run) each stage takes its one-loop path instead: the same
products and sums in the same order, on Python floats for the 3x3 and 3-vector parts and on
(N,) arrays for the points. IEEE arithmetic rounds each operation alike in both, so the bits
are those of the batched path (tests/test_batched.py); numpy's per-call cost on (1, 3, 3)
slices was most of a free-camera frame (measured: ~400 of ~500 µs without a log).
"""

from __future__ import annotations

import math

import numpy as np

#: Below this rotation angle (rad) the Taylor series of the SE(3) exponential is used, as in
#: :func:`tfvs_cli.geometry.se3_exp`.
SMALL_ANGLE = 1e-6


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


def _mm3(A, B) -> list:
    """``A @ B`` of 3x3 nested lists, in the order of :func:`_matmul3` (written out: the
    comprehension's calls cost more than the arithmetic)."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = A
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = B
    return [[a00 * b00 + a01 * b10 + a02 * b20, a00 * b01 + a01 * b11 + a02 * b21,
             a00 * b02 + a01 * b12 + a02 * b22],
            [a10 * b00 + a11 * b10 + a12 * b20, a10 * b01 + a11 * b11 + a12 * b21,
             a10 * b02 + a11 * b12 + a12 * b22],
            [a20 * b00 + a21 * b10 + a22 * b20, a20 * b01 + a21 * b11 + a22 * b21,
             a20 * b02 + a21 * b12 + a22 * b22]]


def _mv3(A, x) -> list:
    """``A @ x`` of a 3x3 nested list and a 3-list, in the order of :func:`_rot_apply`."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = A
    x0, x1, x2 = x
    return [a00 * x0 + a01 * x1 + a02 * x2, a10 * x0 + a11 * x1 + a12 * x2,
            a20 * x0 + a21 * x1 + a22 * x2]


def _inverse_1(T: list) -> tuple[list, list]:
    """``(c_R_w, c_t_w)`` as lists of one pose ``w_T_c`` given as a nested list."""
    (r00, r01, r02, t0), (r10, r11, r12, t1), (r20, r21, r22, t2) = T[:3]
    R_t = [[r00, r10, r20], [r01, r11, r21], [r02, r12, r22]]
    c_t_w = _mv3(R_t, (t0, t1, t2))
    return R_t, [-c_t_w[0], -c_t_w[1], -c_t_w[2]]


def _pose_1(R: list, t: list) -> np.ndarray:
    """The (1, 4, 4) array of one pose from its rotation and translation lists."""
    return np.array([[R[0] + [t[0]], R[1] + [t[1]], R[2] + [t[2]], [0.0, 0.0, 0.0, 1.0]]])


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
    if len(w_T_c) == 1:
        c_R_w, c_t_w = _inverse_1(w_T_c[0].tolist())
        D = w_T_d[0].tolist()
        t = _mv3(c_R_w, [D[0][3], D[1][3], D[2][3]])
        return _pose_1(_mm3(c_R_w, [row[:3] for row in D[:3]]),
                       [t[i] + c_t_w[i] for i in range(3)])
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
    if len(w_T_c) == 1:
        return _project_1(w_T_c[0].tolist(), np.asarray(points_w[0], dtype=float),
                          K[0].tolist())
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


def _project_1(T: list, X: np.ndarray, k: list):
    """:func:`project` of one loop: pose and ``K`` as nested lists, points (N, 3).

    Each product ``R[i, j] X[:, j]`` is one element of ``X[:, None, :] * R``, and the sums
    run over its last axis in the order of :func:`_rot_apply`: a few calls on (N, 3, 3)
    arrays instead of one per product."""
    c_R_w, c_t_w = _inverse_1(T)
    P = X[:, None, :] * np.array(c_R_w)
    X_c = P[:, :, 0] + P[:, :, 1]
    X_c += P[:, :, 2]
    X_c += c_t_w
    Z = X_c[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = X_c[:, :2] / Z[:, None]
        H = xy[:, None, :] * np.array(k)[:, :2]
        h = H[:, :, 0] + H[:, :, 1]
        h += [k[0][2], k[1][2], k[2][2]]
        uv = h[:, :2] / h[:, 2:]
    return uv[None], Z[None]


def normalize(uv: np.ndarray, K_inv: np.ndarray) -> np.ndarray:
    """Normalised homogeneous points ``m = K^-1 p`` (eq. 2) of pixels (B, N, 2), with each
    loop's ``K_inv`` (B, 3, 3): (B, N, 3)."""
    if len(uv) == 1:  # the products as one (N, 3, 2) array, summed in the same order
        H = uv[0, :, None, :] * K_inv[0, :, :2]
        m = H[:, :, 0] + H[:, :, 1]
        m += K_inv[0, :, 2]
        return m[None]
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
    if len(w_T_a) == 1:
        d = [b - a for a, b in zip(w_T_a[0, :3, 3].tolist(), w_T_b[0, :3, 3].tolist(),
                                   strict=True)]
        return np.array([math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])])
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
    if len(w_T_c) == 1:
        return _integrate_free_1(w_T_c[0].tolist(), np.asarray(twist, dtype=float)[0].tolist(),
                                 float(np.asarray(dt, dtype=float)[0]))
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


def _integrate_free_1(T: list, twist: list, dt: float) -> np.ndarray:
    """:func:`integrate_free` of one loop: pose (4, 4) and twist (6,) as lists."""
    v0, v1, v2, w0, w1, w2 = (dt * x for x in twist)
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    if t2 < SMALL_ANGLE**2:
        a, b, c = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    else:
        t = math.sqrt(t2)
        s_t = math.sin(t)
        a, b, c = s_t / t, (1.0 - math.cos(t)) / t2, (t - s_t) / (t2 * t)
    W = [[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]]
    W2 = _mm3(W, W)
    R = [[_EYE[i][j] + a * W[i][j] + b * W2[i][j] for j in (0, 1, 2)] for i in (0, 1, 2)]
    V = [[_EYE[i][j] + b * W[i][j] + c * W2[i][j] for j in (0, 1, 2)] for i in (0, 1, 2)]
    w_R_c = [T[0][:3], T[1][:3], T[2][:3]]
    dt_w = _mv3(w_R_c, _mv3(V, (v0, v1, v2)))
    return _pose_1(_mm3(w_R_c, R), [dt_w[0] + T[0][3], dt_w[1] + T[1][3], dt_w[2] + T[2][3]])


_EYE = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
