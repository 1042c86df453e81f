"""Compiled twins of the baselines' decompositions (numba, through :mod:`tfvs_cli.jit`).

As in :mod:`tfvs_cli.tensor._kernels`: each kernel computes what a numpy function of this
package computes, written out in scalar loops without LAPACK (one-sided Jacobi SVD, cyclic
Jacobi eigh), and reports a status instead of raising. Status 1 also marks every decision
that lies within a small margin of its threshold (a rank test, a cheirality sign, a tie of
two candidates): the kernel's rounding could take the other branch there, so the numpy
path decides, and the compiled and numpy paths agree to rounding wherever status is 0.

The kernels call helpers of :mod:`tfvs_cli.tensor._kernels` (``_jacobi_eigh``, ``_polar``,
``_cholesky``, ``rank1_offdiag``). numba's on-disk cache of a kernel is invalidated by
changes to its own file only: after editing one of those helpers, clear the cache
(``__pycache__/*.nbi``, ``*.nbc`` next to this file) so that these kernels recompile with it.

Kernels (twins):

* :func:`virtual_plane` - ``VirtualPlaneEstimator.__call__`` with a prior ``scales0`` and
  no weights (homography.py): the homography of the plane through three reference points.
* :func:`decompose` - ``decompose_homography(H, m_src, m_dst, n_ref)`` (homography.py):
  the four solutions of Ma et al. (2003), section 5.3.3, and the selection rules.
* :func:`tensor_pose` - ``pose_from_tensor`` (pose.py): its steps 1-3, with the cheirality
  test of ``twoview.decompose_essential``.
* :func:`pbvs_law`, :func:`two_half_d_law` - ``control.pbvs.pbvs_twist`` and the law of
  ``control.two_half_d.TwoHalfDController.step``, with ``geometry.so3_log``.
"""

from __future__ import annotations

import math

import numpy as np

from tfvs_cli import jit
from tfvs_cli.tensor._kernels import (
    _OPTIONS,
    _cho_solve,
    _cholesky,
    _jacobi_eigh,
    _polar,
    rank1_offdiag,
)

#: Relative margin around a threshold inside which the kernels leave the decision to numpy.
MARGIN = 2.0


@jit.kernel(**_OPTIONS)
def _svd(A):
    """Singular values (descending) and right singular vectors (columns) of a small (m, n)
    matrix by one-sided Jacobi (Hestenes) rotations, to rounding; also ``A V`` (columns
    ``s_i u_i``)."""
    m, n = A.shape
    U = A.copy()
    V = np.eye(n)
    for _ in range(60):
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                alpha = 0.0
                beta = 0.0
                gamma = 0.0
                for k in range(m):
                    alpha += U[k, p] * U[k, p]
                    beta += U[k, q] * U[k, q]
                    gamma += U[k, p] * U[k, q]
                if gamma == 0.0 or abs(gamma) <= 1e-16 * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = (1.0 if zeta >= 0 else -1.0) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = c * t
                for k in range(m):
                    up, uq = U[k, p], U[k, q]
                    U[k, p] = c * up - s * uq
                    U[k, q] = s * up + c * uq
                for k in range(n):
                    vp, vq = V[k, p], V[k, q]
                    V[k, p] = c * vp - s * vq
                    V[k, q] = s * vp + c * vq
        if not rotated:
            break
    sv = np.empty(n)
    for j in range(n):
        acc = 0.0
        for k in range(m):
            acc += U[k, j] * U[k, j]
        sv[j] = math.sqrt(acc)
    order = np.argsort(-sv)
    return sv[order], V[:, order].copy(), U[:, order].copy()


@jit.kernel(**_OPTIONS)
def _add_outer3(G, x0, x1, x2):
    """The upper triangle of G (3, 3) += x x^T, in place."""
    G[0, 0] += x0 * x0
    G[0, 1] += x0 * x1
    G[0, 2] += x0 * x2
    G[1, 1] += x1 * x1
    G[1, 2] += x1 * x2
    G[2, 2] += x2 * x2


@jit.kernel(**_OPTIONS)
def _inv3(M):
    """(Inverse of a 3 x 3 matrix by its adjugate, ok); ok is False for det = 0."""
    out = np.empty((3, 3))
    out[0, 0] = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
    out[0, 1] = M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2]
    out[0, 2] = M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1]
    out[1, 0] = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
    out[1, 1] = M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]
    out[1, 2] = M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2]
    out[2, 0] = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
    out[2, 1] = M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1]
    out[2, 2] = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    det = M[0, 0] * out[0, 0] + M[0, 1] * out[1, 0] + M[0, 2] * out[2, 0]
    if det == 0.0:
        return out, False
    for i in range(3):
        for j in range(3):
            out[i, j] /= det
    return out, True


@jit.kernel(**_OPTIONS)
def _points_ok(m):
    """Whether every row of m (N, 3) is finite with |third coordinate| >= 1e-12
    (trifocal._check_points)."""
    for i in range(m.shape[0]):
        if not (math.isfinite(m[i, 0]) and math.isfinite(m[i, 1]) and math.isfinite(m[i, 2])):
            return False
        if abs(m[i, 2]) < 1e-12:
            return False
    return True


# ------------------------------------------------------------------------------------------
# Virtual-plane homography: twin of homography.VirtualPlaneEstimator.__call__
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def virtual_plane(m_dst, plane, rest, p, M_s_inv, scales0, iterations, prior, basis_tol):
    """Twin of ``VirtualPlaneEstimator(m_src, plane)(m_dst, scales0)`` (no weights).

    Parameters
    ----------
    m_dst : ndarray, shape (N, 3)
    plane, rest : ndarray of int, shape (3,), (N - 3,)
        The reference points and the others (the estimator's ``plane`` and ``rest``).
    p : ndarray, shape (N - 3, 3)
        Unit coordinates of the other source points in the basis ``M_s``.
    M_s_inv : ndarray, shape (3, 3)
    scales0 : ndarray, shape (3,)
        The prior (previous frame's scales).
    iterations : int
        Of the rank-1 factorisation (``_rank1_offdiag``).
    prior, basis_tol : float
        ``VP_PRIOR`` and the collinearity bound of ``_check_basis``.

    Returns
    -------
    H : ndarray, shape (3, 3)
        Middle singular value 1.
    a : ndarray, shape (3,)
        The scales.
    status : int
    """
    H = np.zeros((3, 3))
    a = np.zeros(3)
    if not _points_ok(m_dst):
        return H, a, 1
    nrm0 = 0.0
    for i in range(3):
        if not math.isfinite(scales0[i]):
            return H, a, 1
        nrm0 += scales0[i] * scales0[i]
    nrm0 = math.sqrt(nrm0)
    if not nrm0 > 0:
        return H, a, 1
    M_d = np.empty((3, 3))
    for j in range(3):
        z = m_dst[plane[j], 2]
        for i in range(3):
            M_d[i, j] = m_dst[plane[j], i] / z
    sb = _svd(M_d)[0]
    if sb[2] <= MARGIN * basis_tol * sb[0]:
        return H, a, 1
    M_d_inv, ok = _inv3(M_d)
    if not ok:
        return H, a, 1
    K = rest.shape[0]
    q = np.empty((K, 3))
    A = np.empty((K, 6))
    for k in range(K):
        z = m_dst[rest[k], 2]
        x0, x1, x2 = m_dst[rest[k], 0] / z, m_dst[rest[k], 1] / z, m_dst[rest[k], 2] / z
        s = 0.0
        for i in range(3):
            q[k, i] = M_d_inv[i, 0] * x0 + M_d_inv[i, 1] * x1 + M_d_inv[i, 2] * x2
            s += q[k, i] * q[k, i]
        s = math.sqrt(s)
        for i in range(3):
            q[k, i] /= s
        A[k, 0] = p[k, 0] * q[k, 2]
        A[k, 1] = -p[k, 0] * q[k, 1]
        A[k, 2] = -p[k, 1] * q[k, 2]
        A[k, 3] = p[k, 1] * q[k, 0]
        A[k, 4] = p[k, 2] * q[k, 1]
        A[k, 5] = -p[k, 2] * q[k, 0]
    V6 = _svd(A)[1]
    X = np.zeros((3, 3))
    X[0, 1], X[0, 2], X[1, 0] = V6[0, 5], V6[1, 5], V6[2, 5]
    X[1, 2], X[2, 0], X[2, 1] = V6[3, 5], V6[4, 5], V6[5, 5]
    a_ref = np.empty(3)
    for i in range(3):
        a_ref[i] = abs(scales0[i]) / nrm0
    a = rank1_offdiag(X, a_ref.copy(), iterations)
    pos = a[0] > 0 and a[1] > 0 and a[2] > 0
    neg = a[0] < 0 and a[1] < 0 and a[2] < 0
    if not (pos or neg):
        a[:] = 1.0
    s = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    for i in range(3):
        a[i] = abs(a[i]) / s
    # _refine_scales: eps of the lines B_k a = q_k x diag(a) p_k, then the ridge step on the
    # rows C_k = B_k^T eps, whose entries are p_k[i] (eps x q_k)[i]
    G = np.zeros((3, 3))
    for k in range(K):
        d0, d1, d2 = a[0] * p[k, 0], a[1] * p[k, 1], a[2] * p[k, 2]
        _add_outer3(G, q[k, 1] * d2 - q[k, 2] * d1, q[k, 2] * d0 - q[k, 0] * d2,
                    q[k, 0] * d1 - q[k, 1] * d0)
    G[1, 0], G[2, 0], G[2, 1] = G[0, 1], G[0, 2], G[1, 2]
    E = _jacobi_eigh(G)[1]
    e0, e1, e2 = E[0, 0], E[1, 0], E[2, 0]
    G[:, :] = 0.0
    for k in range(K):
        _add_outer3(G, p[k, 0] * (e1 * q[k, 2] - e2 * q[k, 1]),
                    p[k, 1] * (e2 * q[k, 0] - e0 * q[k, 2]),
                    p[k, 2] * (e0 * q[k, 1] - e1 * q[k, 0]))
    G[1, 0], G[2, 0], G[2, 1] = G[0, 1], G[0, 2], G[1, 2]
    w, W = _jacobi_eigh(G)
    for i in range(3):
        w[i] = max(w[i], 0.0)
    rho = max(prior * w[0], 1e-14 * w[2])
    a_new = np.zeros(3)
    for j in range(3):
        f = (W[0, j] * a_ref[0] + W[1, j] * a_ref[1] + W[2, j] * a_ref[2]) * rho / (w[j] + rho)
        for i in range(3):
            a_new[i] += W[i, j] * f
    s = math.sqrt(a_new[0] * a_new[0] + a_new[1] * a_new[1] + a_new[2] * a_new[2])
    if a_new[0] + a_new[1] + a_new[2] < 0:
        s = -s
    for i in range(3):
        a_new[i] /= s
    if not (a_new[0] > 0 and a_new[1] > 0 and a_new[2] > 0):
        return H, a_new, 1
    for i in range(3):
        for j in range(3):
            H[i, j] = (M_d[i, 0] * a_new[0] * M_s_inv[0, j] + M_d[i, 1] * a_new[1] * M_s_inv[1, j]
                       + M_d[i, 2] * a_new[2] * M_s_inv[2, j])
    s2 = _svd(H)[0][1]
    for i in range(3):
        for j in range(3):
            H[i, j] /= s2
    return H, a_new, 0


# ------------------------------------------------------------------------------------------
# Homography decomposition: twin of homography.decompose_homography (with m_dst)
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def decompose(H, m_src, b_src, m_dst, n_ref, rotation_gap, discrimination):
    """Twin of ``decompose_homography(H, m_src, m_dst, n_ref)``.

    Parameters
    ----------
    H : ndarray, shape (3, 3)
    m_src, b_src : ndarray, shape (N, 3)
        Source points (third coordinate 1) and their unit bearings.
    m_dst : ndarray, shape (N, 3)
    n_ref : ndarray, shape (3,)
        Unit.
    rotation_gap, discrimination : float
        ``PURE_ROTATION_GAP`` and ``EPIPOLAR_DISCRIMINATION``.

    Returns
    -------
    R : ndarray, shape (3, 3)
    t_over_d, n : ndarray, shape (3,)
    status : int
        1: non-finite input, rank < 2, or a decision within :data:`MARGIN` of its threshold.
    """
    R = np.eye(3)
    t = np.zeros(3)
    n = np.zeros(3)
    for i in range(3):
        for j in range(3):
            if not math.isfinite(H[i, j]):
                return R, t, n, 1
    if not _points_ok(m_dst):
        return R, t, n, 1
    sv, V, _ = _svd(H)
    if not sv[1] > MARGIN * 1e-12 * sv[0]:
        return R, t, n, 1
    Hs = H / sv[1]
    s1sq = (sv[0] / sv[1]) ** 2
    s3sq = (sv[2] / sv[1]) ** 2
    gap = s1sq - s3sq
    # both paths compute the gap to ~1e-15 (absolute): a band of 1e-3 of the threshold
    # (converged loops sit at gaps ~1e-9 for many frames)
    if abs(gap - rotation_gap) <= 1e-3 * rotation_gap:
        return R, t, n, 1
    if gap < rotation_gap:  # pure rotation: H itself, projected (det > 0 for a rotation)
        R, _ = _polar(Hs)
        det = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1])
               - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
               + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))
        if not det > 0:
            return R, t, n, 1
        n[2] = 1.0
        return R, t, n, 0
    a = math.sqrt(max(1.0 - s3sq, 0.0))
    b = math.sqrt(max(s1sq - 1.0, 0.0))
    c = math.sqrt(gap)
    v2 = V[:, 1].copy()
    Hv2 = np.empty(3)
    for i in range(3):
        Hv2[i] = Hs[i, 0] * v2[0] + Hs[i, 1] * v2[1] + Hs[i, 2] * v2[2]
    Rs = np.empty((4, 3, 3))
    ts = np.empty((4, 3))
    ns = np.empty((4, 3))
    for sgn in range(2):
        bb = b if sgn == 0 else -b
        u = np.empty(3)
        for i in range(3):
            u[i] = (a * V[i, 0] + bb * V[i, 2]) / c
        Hu = np.empty(3)
        for i in range(3):
            Hu[i] = Hs[i, 0] * u[0] + Hs[i, 1] * u[1] + Hs[i, 2] * u[2]
        nn = np.array([v2[1] * u[2] - v2[2] * u[1], v2[2] * u[0] - v2[0] * u[2],
                       v2[0] * u[1] - v2[1] * u[0]])
        Hn = np.array([Hv2[1] * Hu[2] - Hv2[2] * Hu[1], Hv2[2] * Hu[0] - Hv2[0] * Hu[2],
                       Hv2[0] * Hu[1] - Hv2[1] * Hu[0]])
        M = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                M[i, j] = Hv2[i] * v2[j] + Hu[i] * u[j] + Hn[i] * nn[j]
        Rk, _ = _polar(M)
        tk = np.empty(3)
        for i in range(3):
            tk[i] = ((Hs[i, 0] - Rk[i, 0]) * nn[0] + (Hs[i, 1] - Rk[i, 1]) * nn[1]
                     + (Hs[i, 2] - Rk[i, 2]) * nn[2])
        for h in range(2):
            sg = 1.0 if h == 0 else -1.0
            Rs[2 * sgn + h] = Rk
            for i in range(3):
                ts[2 * sgn + h, i] = sg * tk[i]
                ns[2 * sgn + h, i] = sg * nn[i]
    N = m_src.shape[0]
    counts = np.zeros(4, dtype=np.int64)
    for s in range(4):
        for k in range(N):
            d = m_src[k, 0] * ns[s, 0] + m_src[k, 1] * ns[s, 1] + m_src[k, 2] * ns[s, 2]
            if abs(d) <= 1e-12:
                return R, t, n, 1
            if d > 0:
                counts[s] += 1
    best = counts.max()
    n_valid = 0
    valid = np.empty(4, dtype=np.int64)
    for s in range(4):
        if counts[s] == best:
            valid[n_valid] = s
            n_valid += 1
    pick = valid[0]
    if n_valid > 1:
        b_dst = np.empty((N, 3))
        for k in range(N):
            s = math.sqrt(m_dst[k, 0] ** 2 + m_dst[k, 1] ** 2 + m_dst[k, 2] ** 2)
            for i in range(3):
                b_dst[k, i] = m_dst[k, i] / s
        res = np.empty(n_valid)
        for j in range(n_valid):
            s = valid[j]
            tn = math.sqrt(ts[s, 0] ** 2 + ts[s, 1] ** 2 + ts[s, 2] ** 2)
            t0, t1, t2 = ts[s, 0] / tn, ts[s, 1] / tn, ts[s, 2] / tn
            Rk = Rs[s]
            # [t]x R
            TR = np.empty((3, 3))
            for col in range(3):
                r0, r1, r2 = Rk[0, col], Rk[1, col], Rk[2, col]
                TR[0, col] = t1 * r2 - t2 * r1
                TR[1, col] = t2 * r0 - t0 * r2
                TR[2, col] = t0 * r1 - t1 * r0
            acc = 0.0
            for k in range(N):
                e = 0.0
                for i in range(3):
                    e += b_dst[k, i] * (TR[i, 0] * b_src[k, 0] + TR[i, 1] * b_src[k, 1]
                                        + TR[i, 2] * b_src[k, 2])
                acc += e * e
            res[j] = acc
        top = res.max()
        bound = discrimination * N
        if bound / MARGIN <= top <= bound * MARGIN:
            return R, t, n, 1
        if top > bound:
            j = np.argmin(res)
            for i in range(n_valid):
                if i != j and abs(res[i] - res[j]) <= 1e-9 * top:
                    return R, t, n, 1
            pick = valid[j]
        else:
            dots = np.empty(n_valid)
            for j in range(n_valid):
                s = valid[j]
                dots[j] = ns[s, 0] * n_ref[0] + ns[s, 1] * n_ref[1] + ns[s, 2] * n_ref[2]
            j = np.argmax(dots)
            for i in range(n_valid):
                if i != j and abs(dots[i] - dots[j]) <= 1e-9:
                    return R, t, n, 1
            pick = valid[j]
    return Rs[pick].copy(), ts[pick].copy(), ns[pick].copy(), 0


# ------------------------------------------------------------------------------------------
# Pose from the trifocal tensor: twin of pose.pose_from_tensor (the tensor-pose baseline)
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def _det3(M):
    return (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
            - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
            + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))


@jit.kernel(**_OPTIONS)
def _counts_in_front(R, t, m_i, m_d):
    """Twin of ``twoview._counts_in_front``: (n_plus, n_minus, ok); ok is False when a depth
    or the determinant of a point's 2 x 2 system is within rounding of 0."""
    n_plus = 0
    n_minus = 0
    for k in range(m_i.shape[0]):
        a0 = R[0, 0] * m_i[k, 0] + R[0, 1] * m_i[k, 1] + R[0, 2] * m_i[k, 2]
        a1 = R[1, 0] * m_i[k, 0] + R[1, 1] * m_i[k, 1] + R[1, 2] * m_i[k, 2]
        a2 = R[2, 0] * m_i[k, 0] + R[2, 1] * m_i[k, 1] + R[2, 2] * m_i[k, 2]
        d0, d1, d2 = m_d[k, 0], m_d[k, 1], m_d[k, 2]
        mm = d0 * d0 + d1 * d1 + d2 * d2
        aa = a0 * a0 + a1 * a1 + a2 * a2
        ma = d0 * a0 + d1 * a1 + d2 * a2
        mt = d0 * t[0] + d1 * t[1] + d2 * t[2]
        at = a0 * t[0] + a1 * t[1] + a2 * t[2]
        det = mm * aa - ma * ma
        if not det > 1e-12 * mm * aa:
            return n_plus, n_minus, False
        lam_d = (aa * mt - ma * at) / det
        lam_i = (ma * mt - mm * at) / det
        if abs(lam_d) <= 1e-10 or abs(lam_i) <= 1e-10:
            return n_plus, n_minus, False
        if lam_d > 0 and lam_i > 0:
            n_plus += 1
        elif lam_d < 0 and lam_i < 0:
            n_minus += 1
    return n_plus, n_minus, True


@jit.kernel(**_OPTIONS)
def tensor_pose(T, d_R_s, d_t_s, m_s, m_c, slice_tol, epipole_tol):
    """Twin of ``pose_from_tensor(T, d_R_s, d_t_s, m_s, m_c)``.

    Parameters
    ----------
    T : ndarray, shape (3, 3, 3)
    d_R_s, d_t_s : ndarray, shape (3, 3), (3,)
    m_s : ndarray, shape (N, 3)
        Third coordinate 1.
    m_c : ndarray, shape (N, 3)
    slice_tol, epipole_tol : float
        ``SLICE_RANK_TOL`` and ``EPIPOLE_RANK_TOL``.

    Returns
    -------
    c_R_s, c_R_d : ndarray, shape (3, 3)
    c_t_s, c_t_d, e_c, e_d : ndarray, shape (3,)
        The epipoles (unit) may have the other sign than numpy's (both are defined up to
        sign; the pose does not depend on it).
    counts : ndarray of int, shape (2,)
        ``n_in_front``, ``n_in_front_runner_up``.
    status : int
    """
    c_R_s = np.eye(3)
    c_R_d = np.eye(3)
    c_t_s = np.zeros(3)
    c_t_d = np.zeros(3)
    e_c = np.zeros(3)
    e_d = np.zeros(3)
    counts = np.zeros(2, dtype=np.int64)
    if not _points_ok(m_c):
        return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
    mc = np.empty_like(m_c)
    for k in range(m_c.shape[0]):
        for i in range(3):
            mc[k, i] = m_c[k, i] / m_c[k, 2]
    T_norm = 0.0
    for j in range(3):
        for k in range(3):
            for m in range(3):
                if not math.isfinite(T[j, k, m]):
                    return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
                T_norm += T[j, k, m] * T[j, k, m]
    T_norm = math.sqrt(T_norm)
    # 1. epipoles: common perpendiculars of the left and right null vectors of the slices
    left = np.empty((3, 3))
    right = np.empty((3, 3))
    for j in range(3):
        S = T[j].copy()
        sv, V, _ = _svd(S)
        if sv[1] <= MARGIN * slice_tol * sv[0]:  # numpy may raise, or its null vectors
            return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1  # are not determined
        for i in range(3):
            right[j, i] = V[i, 2]
        V = _svd(S.T.copy())[1]
        for i in range(3):
            left[j, i] = V[i, 2]
    sv, V, _ = _svd(left)
    if sv[1] <= MARGIN * epipole_tol * sv[0]:
        return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
    for i in range(3):
        e_c[i] = V[i, 2]
    sv, V, _ = _svd(right)
    if sv[1] <= MARGIN * epipole_tol * sv[0]:
        return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
    for i in range(3):
        e_d[i] = V[i, 2]
    # 2. E = [e_c]x [T_1 e_d, T_2 e_d, T_3 e_d], decomposed as twoview.decompose_essential
    Te = np.empty((3, 3))  # columns T_j e_d
    for j in range(3):
        for k in range(3):
            Te[k, j] = T[j, k, 0] * e_d[0] + T[j, k, 1] * e_d[1] + T[j, k, 2] * e_d[2]
    E = np.empty((3, 3))
    nrm = 0.0
    for j in range(3):
        E[0, j] = e_c[1] * Te[2, j] - e_c[2] * Te[1, j]
        E[1, j] = e_c[2] * Te[0, j] - e_c[0] * Te[2, j]
        E[2, j] = e_c[0] * Te[1, j] - e_c[1] * Te[0, j]
        for k in range(3):
            nrm += E[k, j] * E[k, j]
    nrm = math.sqrt(nrm)
    if not nrm > MARGIN * 1e-12 * T_norm:
        return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
    for j in range(3):
        for k in range(3):
            E[k, j] /= nrm
    sv, V, EV = _svd(E)
    if not sv[1] > 0:
        return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
    U = np.empty((3, 3))
    for c in range(2):
        for k in range(3):
            U[k, c] = EV[k, c] / sv[c]
    U[0, 2] = U[1, 0] * U[2, 1] - U[2, 0] * U[1, 1]
    U[1, 2] = U[2, 0] * U[0, 1] - U[0, 0] * U[2, 1]
    U[2, 2] = U[0, 0] * U[1, 1] - U[1, 0] * U[0, 1]
    if _det3(V) < 0:
        V = -V
    t = U[:, 2].copy()
    best = -1
    runner = -1
    pick_R = np.eye(3)
    for which in range(2):
        # U W V^T (which = 0) and U W^T V^T, W = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
        sg = 1.0 if which == 0 else -1.0
        Rk = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                Rk[i, j] = (sg * (U[i, 1] * V[j, 0] - U[i, 0] * V[j, 1])
                            + U[i, 2] * V[j, 2])
        n_plus, n_minus, ok = _counts_in_front(Rk, t, m_s, mc)
        if not ok:
            return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
        for cnt in (n_plus, n_minus):  # (R, t) and (R, -t): only R is kept
            if cnt > best:
                runner = best
                best = cnt
                pick_R = Rk
            elif cnt > runner:
                runner = cnt
    if best == runner:  # a tie: numpy's order of the candidates decides
        return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
    counts[0], counts[1] = best, runner
    c_R_s = pick_R.copy()
    # 3. (1): T_(j) = lam c_R_s(:,j) d_t_s^T - (lam c_t_s) d_R_s(:,j)^T, least squares for
    # x = (lam, lam c_t_s) by the 4 x 4 normal equations (condition number 2 for a unit d_t_s)
    G = np.zeros((4, 4))
    r = np.zeros(4)
    col = np.empty(4)
    for j in range(3):
        for k in range(3):
            for m in range(3):
                col[0] = c_R_s[k, j] * d_t_s[m]
                col[1] = 0.0
                col[2] = 0.0
                col[3] = 0.0
                col[1 + k] = -d_R_s[m, j]
                for p in range(4):
                    r[p] += col[p] * T[j, k, m]
                    for q in range(4):
                        G[p, q] += col[p] * col[q]
    L, ok = _cholesky(G, 0.0)
    if not ok:
        return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
    x = _cho_solve(L, r, np.empty(4))
    lam = x[0]
    if not abs(lam) > MARGIN * 1e-12 * T_norm:
        return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 1
    for i in range(3):
        c_t_s[i] = x[1 + i] / lam
    for i in range(3):
        for j in range(3):
            c_R_d[i, j] = (c_R_s[i, 0] * d_R_s[j, 0] + c_R_s[i, 1] * d_R_s[j, 1]
                           + c_R_s[i, 2] * d_R_s[j, 2])
    for i in range(3):
        c_t_d[i] = c_t_s[i] - (c_R_d[i, 0] * d_t_s[0] + c_R_d[i, 1] * d_t_s[1]
                               + c_R_d[i, 2] * d_t_s[2])
    return c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, 0


# ------------------------------------------------------------------------------------------
# The baselines' laws: twins of control.pbvs.pbvs_twist and of TwoHalfDController's law
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def _so3_log(R, small):
    """Twin of ``geometry.so3_log``: (θu, ok); ok is False near θ = π (cos θ <= -0.99),
    whose branch the numpy function computes."""
    w = np.empty(3)
    cos_theta = min(max(0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0), -1.0), 1.0)
    w[0] = 0.5 * (R[2, 1] - R[1, 2])
    w[1] = 0.5 * (R[0, 2] - R[2, 0])
    w[2] = 0.5 * (R[1, 0] - R[0, 1])
    sin_theta = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    theta = math.atan2(sin_theta, cos_theta)
    if theta < small:
        f = 1.0 + theta * theta / 6.0
    elif cos_theta > -0.99:
        f = theta / sin_theta
    else:
        return w, False
    for i in range(3):
        w[i] *= f
    return w, True


@jit.kernel(**_OPTIONS)
def pbvs_law(R, t, k_v, k_w, small):
    """Twin of ``pbvs_twist(R, t, k_v, k_w)``: (twist, e, status)."""
    twist = np.zeros(6)
    e = np.zeros(6)
    theta_u, ok = _so3_log(R, small)
    if not ok:
        return twist, e, 1
    for i in range(3):
        e[i] = -(R[0, i] * t[0] + R[1, i] * t[1] + R[2, i] * t[2])
        e[3 + i] = -theta_u[i]
    for i in range(3):
        twist[i] = -k_v * (R[i, 0] * e[0] + R[i, 1] * e[1] + R[i, 2] * e[2])
        twist[3 + i] = -k_w * e[3 + i]
    return twist, e, 0


@jit.kernel(**_OPTIONS)
def two_half_d_law(R, p, m_cp, rho, k, d_hat, small):
    """Twin of the law of ``TwoHalfDController.step`` from ``c_R_d``, the control point's
    image ``p`` and depth ratio ``rho`` (> 0): (twist, e, status)."""
    twist = np.zeros(6)
    e = np.zeros(6)
    log_R, ok = _so3_log(R, small)
    if not ok:
        return twist, e, 1
    x, y = p[0], p[1]
    e[0], e[1], e[2] = x - m_cp[0], y - m_cp[1], math.log(rho)
    for i in range(3):
        e[3 + i] = -log_R[i]  # θu of d_R_c = c_R_d^T
        twist[3 + i] = -k * e[3 + i]
    w0, w1, w2 = twist[3], twist[4], twist[5]
    # b = k e_v + L_vw w; v = -rho d_hat A^-1 b with A = [[-1, 0, x], [0, -1, y], [0, 0, -1]]
    b0 = k * e[0] + (x * y * w0 - (1.0 + x * x) * w1 + y * w2)
    b1 = k * e[1] + ((1.0 + y * y) * w0 - x * y * w1 - x * w2)
    b2 = k * e[2] + (-y * w0 + x * w1)
    z2 = -b2
    z0 = -(b0 - x * z2)
    z1 = -(b1 - y * z2)
    s = -rho * d_hat
    twist[0], twist[1], twist[2] = s * z0, s * z1, s * z2
    return twist, e, 0
