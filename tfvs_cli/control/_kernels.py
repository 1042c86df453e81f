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
from tfvs_cli.tensor._decomp_kernels import _svd, pbvs_law, tensor_pose
from tfvs_cli.tensor._kernels import _OPTIONS, adaptive_law, features, linear_estimate, normalize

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


# ------------------------------------------------------------------------------------------
# One stage of a controller's step over the loops of a lockstep batch (pipeline/lockstep.py)
# ------------------------------------------------------------------------------------------
# Each loops over j and calls the per-loop kernel of that stage on loop ``rows[j]``'s fixed
# data (stacked over the batch's loops) and its current data (row j), and only copies the
# results out: no arithmetic of its own, so that every loop gets the bits of its per-loop
# call (tests/test_batched.py), and one call per stage and frame instead of one per loop
# (a call costs ~2 us of argument and result conversion). The stages are separate calls, not
# one kernel, so that no result is fused into the next stage's arithmetic.


@jit.kernel(**_OPTIONS)
def ibvs_step_batch(rows, m_c, Z_c, L_d, s_d, depth, k, rcond, twist, err, status):
    """:func:`ibvs_step` of each loop ``rows[j]``: ``twist[j]``, ``err[j]``, ``status[j]``."""
    for j in range(rows.shape[0]):
        b = rows[j]
        out = ibvs_step(m_c[j], Z_c[j], L_d[b], s_d[b], depth[b], k[b], rcond)
        twist[j] = out[0]
        err[j] = out[2]
        status[j] = out[4]


@jit.kernel(**_OPTIONS)
def linear_estimate_batch(rows, xs, xd, m_c, H1T, H3iT, fast_tol, separation_tol, T, info,
                          status):
    """:func:`~tfvs_cli.tensor._kernels.linear_estimate` (3) of each loop ``rows[j]``:
    ``T[j]``, ``info[j] = (s_min, s_second, s_norm)``, ``status[j]``."""
    for j in range(rows.shape[0]):
        b = rows[j]
        out = linear_estimate(xs[b], xd[b], m_c[j], H1T[b], H3iT[b], fast_tol, separation_tol)
        status[j] = out[4]
        if out[4] == 0:
            T[j] = out[0]
            info[j, 0] = out[1]
            info[j, 1] = out[2]
            info[j, 2] = out[3]


@jit.kernel(**_OPTIONS)
def normalize_batch(rows, T, S, w, T_bar, Q_bar, status):
    """:func:`~tfvs_cli.tensor._kernels.normalize` (25) of each loop ``rows[j]``."""
    for j in range(rows.shape[0]):
        b = rows[j]
        out = normalize(T[j], S[b], w[b])
        status[j] = out[2]
        if out[2] == 0:
            T_bar[j] = out[0]
            Q_bar[j] = out[1]


@jit.kernel(**_OPTIONS)
def features_batch(rows, T_bar, Q_bar, T_bar_d, Q_bar_d, sel, e_T, e_Q, L_Q):
    """:func:`~tfvs_cli.tensor._kernels.features` (31), (34) of each loop ``rows[j]``, its
    columns ``sel[b] = (l, l1, l2)``."""
    for j in range(rows.shape[0]):
        b = rows[j]
        out = features(T_bar[j], Q_bar[j], T_bar_d[b], Q_bar_d[b], sel[b, 0], sel[b, 1],
                       sel[b, 2])
        e_T[j] = out[0]
        e_Q[j] = out[1]
        L_Q[j] = out[2]


@jit.kernel(**_OPTIONS)
def adaptive_law_batch(rows, e_T, e_Q, L_Q, T_bar, l, r, k1, k2, k3, d_hat, dt, twist, d_new,
                       err, status):
    """:func:`~tfvs_cli.tensor._kernels.adaptive_law` (35)-(36) of each loop ``rows[j]``,
    with its column ``T_bar[j, 0, :, l[b]]`` (a strided view, as the per-loop call gets)."""
    for j in range(rows.shape[0]):
        b = rows[j]
        out = adaptive_law(e_T[j], e_Q[j], L_Q[j], T_bar[j, 0, :, l[b]], r[b], k1[b], k2[b],
                           k3[b], d_hat[j], dt[j])
        status[j] = out[3]
        twist[j] = out[0]
        d_new[j] = out[1]
        err[j] = out[2]


@jit.kernel(**_OPTIONS)
def tensor_pose_batch(rows, T, d_R_s, d_t_s, m_s, m_c, slice_tol, epipole_tol, c_R_d, c_t_d,
                      status):
    """:func:`~tfvs_cli.tensor._decomp_kernels.tensor_pose` of each loop ``rows[j]``:
    ``c_R_d[j]``, ``c_t_d[j]`` (in units of d*), ``status[j]``."""
    for j in range(rows.shape[0]):
        b = rows[j]
        out = tensor_pose(T[j], d_R_s[b], d_t_s[b], m_s[b], m_c[j], slice_tol, epipole_tol)
        status[j] = out[7]
        if out[7] == 0:
            c_R_d[j] = out[1]
            c_t_d[j] = out[3]


@jit.kernel(**_OPTIONS)
def pbvs_law_batch(rows, c_R_d, c_t_d, k_v, k_w, small, twist, e, status):
    """:func:`~tfvs_cli.tensor._decomp_kernels.pbvs_law` of each loop ``rows[j]``."""
    for j in range(rows.shape[0]):
        b = rows[j]
        out = pbvs_law(c_R_d[j], c_t_d[j], k_v[b], k_w[b], small)
        twist[j] = out[0]
        e[j] = out[1]
        status[j] = out[2]
