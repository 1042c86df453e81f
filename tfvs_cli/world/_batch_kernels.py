"""Compiled twins of the per-frame stages of :mod:`tfvs_cli.world.batch` (numba, through
:mod:`tfvs_cli.jit`).

Each kernel loops over the B loops and computes, for each, the products and sums of its
numpy twin in the same order, with no fast-math flags (no reassociation, no fused
multiply-add): IEEE arithmetic then rounds every operation as numpy does, and the kernels
give the twins' bits (tests/test_batched.py), so that a run's trajectory does not depend on
whether the kernels run. Measured on a free-camera frame (9 points): the numpy stages cost
~130 µs per frame in numpy's per-call overhead on (1, 3, 3) slices; one kernel call ~1 µs.
"""

from __future__ import annotations

import math

import numpy as np

from tfvs_cli import jit

#: No fast-math: the twins' rounding, bit for bit; "numpy" error model: a point in the
#: camera's plane divides by zero into inf/NaN as in numpy, without raising.
_OPTIONS = {"error_model": "numpy"}


@jit.kernel(**_OPTIONS)
def project(T, X, K, uv, Z):
    """Twin of ``batch.project``: ``uv`` (B, N, 2) and ``Z`` (B, N) filled in."""
    for b in range(T.shape[0]):
        r00, r01, r02 = T[b, 0, 0], T[b, 1, 0], T[b, 2, 0]  # c_R_w = w_R_c^T
        r10, r11, r12 = T[b, 0, 1], T[b, 1, 1], T[b, 2, 1]
        r20, r21, r22 = T[b, 0, 2], T[b, 1, 2], T[b, 2, 2]
        t0, t1, t2 = T[b, 0, 3], T[b, 1, 3], T[b, 2, 3]
        c0 = -(r00 * t0 + r01 * t1 + r02 * t2)
        c1 = -(r10 * t0 + r11 * t1 + r12 * t2)
        c2 = -(r20 * t0 + r21 * t1 + r22 * t2)
        for n in range(X.shape[1]):
            x0, x1, x2 = X[b, n, 0], X[b, n, 1], X[b, n, 2]
            z = r20 * x0 + r21 * x1 + r22 * x2 + c2
            x = (r00 * x0 + r01 * x1 + r02 * x2 + c0) / z
            y = (r10 * x0 + r11 * x1 + r12 * x2 + c1) / z
            w = K[b, 2, 0] * x + K[b, 2, 1] * y + K[b, 2, 2]
            uv[b, n, 0] = (K[b, 0, 0] * x + K[b, 0, 1] * y + K[b, 0, 2]) / w
            uv[b, n, 1] = (K[b, 1, 0] * x + K[b, 1, 1] * y + K[b, 1, 2]) / w
            Z[b, n] = z
    return 0


@jit.kernel(**_OPTIONS)
def normalize(uv, K_inv, m):
    """Twin of ``batch.normalize``: ``m`` (B, N, 3) filled in."""
    for b in range(uv.shape[0]):
        for n in range(uv.shape[1]):
            u, v = uv[b, n, 0], uv[b, n, 1]
            for i in range(3):
                m[b, n, i] = K_inv[b, i, 0] * u + K_inv[b, i, 1] * v + K_inv[b, i, 2]
    return 0


@jit.kernel(**_OPTIONS)
def relative_poses(T, D, out):
    """Twin of ``batch.relative_poses``: ``out`` (B, 4, 4) = inv(T) D, filled in."""
    for b in range(T.shape[0]):
        t0, t1, t2 = T[b, 0, 3], T[b, 1, 3], T[b, 2, 3]
        c = np.empty(3)
        for i in range(3):  # c_t_w = -(c_R_w w_t_c), c_R_w[i, j] = T[j, i]
            c[i] = -(T[b, 0, i] * t0 + T[b, 1, i] * t1 + T[b, 2, i] * t2)
        for i in range(3):
            for j in range(3):
                out[b, i, j] = T[b, 0, i] * D[b, 0, j] + T[b, 1, i] * D[b, 1, j] \
                    + T[b, 2, i] * D[b, 2, j]
            out[b, i, 3] = T[b, 0, i] * D[b, 0, 3] + T[b, 1, i] * D[b, 1, 3] \
                + T[b, 2, i] * D[b, 2, 3] + c[i]
            out[b, 3, i] = 0.0
        out[b, 3, 3] = 1.0
    return 0


@jit.kernel(**_OPTIONS)
def integrate_free(T, twist, dt, small2, out):
    """Twin of ``batch.integrate_free``: ``out`` (B, 4, 4) = T exp(dt twist), filled in;
    ``small2`` is the square of its :data:`~tfvs_cli.world.batch.SMALL_ANGLE`, as Python
    computes it."""
    W = np.zeros((3, 3))
    W2 = np.empty((3, 3))
    R = np.empty((3, 3))
    V = np.empty((3, 3))
    for b in range(T.shape[0]):
        v0, v1, v2 = dt[b] * twist[b, 0], dt[b] * twist[b, 1], dt[b] * twist[b, 2]
        w0, w1, w2 = dt[b] * twist[b, 3], dt[b] * twist[b, 4], dt[b] * twist[b, 5]
        t2 = w0 * w0 + w1 * w1 + w2 * w2
        if t2 < small2:
            a, s, c = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
        else:
            t = math.sqrt(t2)
            s_t = math.sin(t)
            a, s, c = s_t / t, (1.0 - math.cos(t)) / t2, (t - s_t) / (t2 * t)
        W[0, 1], W[0, 2], W[1, 2] = -w2, w1, -w0
        W[1, 0], W[2, 0], W[2, 1] = w2, -w1, w0
        for i in range(3):
            for j in range(3):
                W2[i, j] = W[i, 0] * W[0, j] + W[i, 1] * W[1, j] + W[i, 2] * W[2, j]
        for i in range(3):
            for j in range(3):
                e = 1.0 if i == j else 0.0
                R[i, j] = e + a * W[i, j] + s * W2[i, j]
                V[i, j] = e + s * W[i, j] + c * W2[i, j]
        u0 = V[0, 0] * v0 + V[0, 1] * v1 + V[0, 2] * v2
        u1 = V[1, 0] * v0 + V[1, 1] * v1 + V[1, 2] * v2
        u2 = V[2, 0] * v0 + V[2, 1] * v1 + V[2, 2] * v2
        for i in range(3):
            for j in range(3):
                out[b, i, j] = T[b, i, 0] * R[0, j] + T[b, i, 1] * R[1, j] \
                    + T[b, i, 2] * R[2, j]
            out[b, i, 3] = T[b, i, 0] * u0 + T[b, i, 1] * u1 + T[b, i, 2] * u2 + T[b, i, 3]
            out[b, 3, i] = 0.0
        out[b, 3, 3] = 1.0
    return 0


@jit.kernel(**_OPTIONS)
def translation_steps(A, B, out):
    """Twin of ``batch.translation_steps``: ``out`` (B,) filled in."""
    for b in range(A.shape[0]):
        d0, d1, d2 = B[b, 0, 3] - A[b, 0, 3], B[b, 1, 3] - A[b, 1, 3], B[b, 2, 3] - A[b, 2, 3]
        out[b] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    return 0
