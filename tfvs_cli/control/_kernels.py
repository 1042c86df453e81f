"""Compiled twin of the IBVS step (:class:`tfvs_cli.control.ibvs.IBVSController`).

The numpy code in :mod:`tfvs_cli.control.ibvs` and :func:`tfvs_cli.control._common.pinv_solve`
stays the reference (tests/test_kernels.py compares the two to 1e-10). Like the other kernels
(:mod:`tfvs_cli.tensor._kernels`), it does not raise on data: a case it does not decide (a
point at depth <= 0, a singular value within a factor 2 of the pseudo-inverse's cut-off, a
zero or non-finite matrix) returns status 1 and the numpy path runs.
"""

from __future__ import annotations

import math

import numpy as np

from tfvs_cli import jit
from tfvs_cli.tensor._decomp_kernels import _svd
from tfvs_cli.tensor._kernels import _OPTIONS

#: ``depth`` of IBVSController as the kernel's integer code.
DEPTH_CODES = {"current": 0, "desired": 1, "mean": 2}


@jit.kernel(**_OPTIONS)
def ibvs_step(m_c, Z_c, L_d, s_d, depth, k, rcond):
    """``(v, w) = -k L_hat^+ (s - s*)`` (C&H 2006, eqs. (3)-(5), (11)), unweighted.

    Parameters
    ----------
    m_c : ndarray, shape (N, 3)
        Current normalised points.
    Z_c : ndarray, shape (N,)
        Current depths, m (unused with ``depth`` 1).
    L_d : ndarray, shape (2N, 6)
        Interaction matrix at the desired view (unused with ``depth`` 0).
    s_d : ndarray, shape (2N,)
        Desired features (x_1, y_1, ...).
    depth : int
        0 current, 1 desired, 2 mean (:data:`DEPTH_CODES`).
    k, rcond : float
        Gain (1/s) and the relative singular-value cut-off of ``pinv_solve``.

    Returns
    -------
    twist : ndarray, shape (6,)
    e : ndarray, shape (2N,)
    error : float
        |e|.
    cond_L : float
        s_max / s_min of L_hat.
    status : int
        0, or 1: the numpy path decides.
    """
    n = m_c.shape[0]
    twist = np.zeros(6)
    e = np.empty(2 * n)
    L = np.empty((2 * n, 6))
    for i in range(n):
        x = m_c[i, 0] / m_c[i, 2]
        y = m_c[i, 1] / m_c[i, 2]
        e[2 * i] = x - s_d[2 * i]
        e[2 * i + 1] = y - s_d[2 * i + 1]
        if depth == 1:
            for j in range(6):
                L[2 * i, j] = L_d[2 * i, j]
                L[2 * i + 1, j] = L_d[2 * i + 1, j]
            continue
        if not Z_c[i] > 0:
            return twist, e, 0.0, 0.0, 1
        iz = 1.0 / Z_c[i]
        L[2 * i, 0], L[2 * i, 1], L[2 * i, 2] = -iz, 0.0, x * iz
        L[2 * i, 3], L[2 * i, 4], L[2 * i, 5] = x * y, -(1.0 + x * x), y
        L[2 * i + 1, 0], L[2 * i + 1, 1], L[2 * i + 1, 2] = 0.0, -iz, y * iz
        L[2 * i + 1, 3], L[2 * i + 1, 4], L[2 * i + 1, 5] = 1.0 + y * y, -x * y, -x
        if depth == 2:
            for r in range(2 * i, 2 * i + 2):
                for j in range(6):
                    L[r, j] = 0.5 * (L[r, j] + L_d[r, j])
    sv, V, AV = _svd(L)
    if not (sv[0] > 0 and math.isfinite(sv[0])):
        return twist, e, 0.0, 0.0, 1
    cut = rcond * sv[0]
    x = np.zeros(6)
    for c in range(6):
        if 0.5 * cut < sv[c] <= 2.0 * cut:
            return twist, e, 0.0, 0.0, 1  # near the cut-off: numpy decides
        if sv[c] > cut:
            acc = 0.0  # u_c^T e / s_c = (A v_c)^T e / s_c^2
            for r in range(2 * n):
                acc += AV[r, c] * e[r]
            acc /= sv[c] * sv[c]
            for j in range(6):
                x[j] += V[j, c] * acc
    err2 = 0.0
    for r in range(2 * n):
        err2 += e[r] * e[r]
    for j in range(6):
        twist[j] = -k * x[j]
    s_min = sv[5]
    return twist, e, math.sqrt(err2), (sv[0] / s_min if s_min > 0 else math.inf), 0
