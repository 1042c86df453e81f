"""Compiled twins of the per-frame tensor maths (numba, through :mod:`tfvs_cli.jit`).

Each kernel computes what a numpy function of this package computes, with the same
algorithm written out in scalar loops, so that numba compiles it without LAPACK: Cholesky
factorisation and triangular solves instead of ``np.linalg.inv``, a cyclic Jacobi sweep
instead of ``np.linalg.eigh``. The numpy functions stay the reference; callers dispatch on
``jit.available()`` and fall back to numpy whenever a kernel reports a case it does not
handle (status != 0), so that error messages and the SVD fallback come from one place.

Kernels (twins):

* :func:`linear_estimate` - the fast path of ``LinearTensorEstimator.__call__``: rows of (3),
  ``null_vector(A, second=True)`` and the denormalisation (trifocal.py).
* :func:`normalize` - ``TensorNormalizer.__call__``, eqs. (17), (25), (30) (features.py).
* :func:`design_estimate` - ``DesignTensorEstimator._estimate`` (design.py): the
  12-unknown system, its projection onto SO(3) and the Gauss-Newton refinement.

Status codes: 0 done; 1 the numpy path must decide (bad input, SVD fallback, degenerate
system): it raises or falls back exactly as without the kernels.
"""

from __future__ import annotations

import math

import numpy as np

from tfvs_cli import jit

# A 12 x 12 Gram matrix G = B^T B carries rounding of order eps * ev_max in every eigenvalue,
# so a null space shows as eigenvalues of 1e-16 ev_max, not 0: the second-smallest must clear
# this ratio (about 500 eps) for the null vector to be unique. On exact data with 5 points it
# measures <= 2e-16 (the 2-D null space of `design`); with 6 points, >= 4e-10 over 20 seeds.
GRAM_NULL_TOL = 1e-13

#: numba options of every kernel: reassociation lets LLVM vectorise the dot products (the
#: results differ from the numpy twins at rounding level only, and are still the same on
#: every run); "numpy" error model: no zero-division checks in the loops. No finite-math
#: flags: the kernels test for NaN and inf.
_OPTIONS = {"fastmath": {"reassoc", "contract"}, "error_model": "numpy"}

# ------------------------------------------------------------------------------------------
# Small dense linear algebra (no LAPACK in numba without scipy)
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def _cholesky(G, shift):
    """Lower L with L L^T = G + shift I; returns (L, ok)."""
    n = G.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        d = G[j, j] + shift
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return L, False
        d = math.sqrt(d)
        L[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            v = G[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v * inv
    return L, True


@jit.kernel(**_OPTIONS)
def _cho_solve(L, b, x):
    """x <- (L L^T)^-1 b for the lower Cholesky factor L, by forward then backward
    substitution (x must not be b); returns x."""
    n = L.shape[0]
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * x[k]
        x[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]
    return x


@jit.kernel(**_OPTIONS)
def _matvec(A, x, out):
    """out = A x."""
    n = A.shape[0]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += A[i, j] * x[j]
        out[i] = acc


@jit.kernel(**_OPTIONS)
def _unit(v):
    """v <- v / |v|, in place."""
    s = 0.0
    for i in range(v.shape[0]):
        s += v[i] * v[i]
    s = 1.0 / math.sqrt(s)
    for i in range(v.shape[0]):
        v[i] *= s


@jit.kernel(**_OPTIONS)
def _project_out(u, t):
    """u <- (I - t t^T) u for a unit t, in place."""
    d = 0.0
    for i in range(u.shape[0]):
        d += u[i] * t[i]
    for i in range(u.shape[0]):
        u[i] -= d * t[i]


@jit.kernel(**_OPTIONS)
def _jacobi_eigh(S):
    """Eigenvalues (ascending) and eigenvectors (columns) of a small symmetric matrix by
    cyclic Jacobi rotations, to rounding."""
    n = S.shape[0]
    A = S.copy()
    V = np.eye(n)
    for _ in range(100):
        off = 0.0
        for p in range(n):
            for q in range(p + 1, n):
                off += A[p, q] * A[p, q]
        diag = 0.0
        for p in range(n):
            diag += A[p, p] * A[p, p]
        if off <= 1e-36 * diag or off == 0.0:
            break
        for p in range(n):
            for q in range(p + 1, n):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    akp, akq = A[k, p], A[k, q]
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                for k in range(n):
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
                for k in range(n):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
    w = np.empty(n)
    for i in range(n):
        w[i] = A[i, i]
    order = np.argsort(w)
    return w[order], V[:, order]


# ------------------------------------------------------------------------------------------
# Linear estimate (3): twin of LinearTensorEstimator.__call__ (fast path)
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def linear_estimate(xs, xd, m_c, H1T, H3iT, fast_tol, sep_tol):
    """Twin of the fast path of ``LinearTensorEstimator(m_s, m_d)(m_c)``.

    Parameters
    ----------
    xs, xd : ndarray, shape (N, 2)
        Hartley-normalised points of F* and F_d (the estimator's fixed views).
    m_c : ndarray, shape (N, 3)
        Current points.
    H1T, H3iT : ndarray, shape (3, 3)
        The estimator's denormalisation factors.
    fast_tol, sep_tol : float
        ``FAST_PATH_TOL`` and ``SEPARATION_TOL`` of trifocal.py.

    Returns
    -------
    T : ndarray, shape (3, 3, 3)
        Unit Frobenius norm.
    s_min, s_second, s_norm : float
        As :class:`~tfvs_cli.tensor.trifocal.EstimateInfo`.
    status : int
        0 done; 1 the numpy path must run (non-finite input, point at infinity, coincident
        points, SVD fallback or rank deficiency).
    """
    n = m_c.shape[0]
    T = np.zeros((3, 3, 3))
    # --- normalise the current view (trifocal._similarity)
    x = np.empty((n, 2))
    for i in range(n):
        z = m_c[i, 2]
        if not (math.isfinite(m_c[i, 0]) and math.isfinite(m_c[i, 1]) and math.isfinite(z)):
            return T, 0.0, 0.0, 0.0, 1
        if abs(z) < 1e-12:
            return T, 0.0, 0.0, 0.0, 1
        x[i, 0] = m_c[i, 0] / z
        x[i, 1] = m_c[i, 1] / z
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += x[i, 0]
        cy += x[i, 1]
    cx /= n
    cy /= n
    dist = 0.0
    for i in range(n):
        dist += math.sqrt((x[i, 0] - cx) ** 2 + (x[i, 1] - cy) ** 2)
    dist /= n
    if dist < 1e-12:
        return T, 0.0, 0.0, 0.0, 1
    s2 = math.sqrt(2.0) / dist
    # --- G = A^T A, rows A[i, r, s] (j, k, l) = xs3[j] P[r, k] Qd[s, l]
    G = np.zeros((27, 27))
    row = np.empty(12)
    idx = np.empty(12, dtype=np.int64)
    xs3 = np.empty(3)
    P = np.zeros((2, 3))
    Q = np.zeros((2, 3))
    xs3[2] = 1.0
    P[0, 1] = -1.0
    P[1, 0] = 1.0
    Q[0, 1] = 1.0
    Q[1, 0] = -1.0
    for i in range(n):
        xs3[0] = xs[i, 0]
        xs3[1] = xs[i, 1]
        P[0, 2] = (x[i, 1] - cy) * s2
        P[1, 2] = -(x[i, 0] - cx) * s2
        Q[0, 2] = -xd[i, 1]
        Q[1, 2] = xd[i, 0]
        for r in range(2):
            for s in range(2):
                nz = 0  # each row has 12 non-zeros of 27 (two of three k, two of three l)
                for j in range(3):
                    for k in range(3):
                        if P[r, k] == 0.0:
                            continue
                        for l in range(3):
                            if Q[s, l] == 0.0:
                                continue
                            idx[nz] = 9 * j + 3 * k + l
                            row[nz] = xs3[j] * Q[s, l] * P[r, k]
                            nz += 1
                for a in range(nz):
                    ia, ra = idx[a], row[a]
                    for b in range(a, nz):
                        G[ia, idx[b]] += ra * row[b]
    trace = 0.0
    for a in range(27):
        trace += G[a, a]
        for b in range(a):
            G[a, b] = G[b, a]  # only the upper triangle was summed (indices ascend)
    # --- null_vector(A, second=True): Ginv = (G + shift I)^-1 by Cholesky solves
    shift = 1e-14 * trace
    L, ok = _cholesky(G, shift)
    if not ok:
        return T, 0.0, 0.0, 0.0, 1
    # k = argmax diag(Ginv): diag(Ginv)_k = |L^-1 e_k|^2 (columns of L^-1)
    Linv = np.zeros((27, 27))
    for c in range(27):
        Linv[c, c] = 1.0 / L[c, c]
        for i in range(c + 1, 27):
            acc = 0.0
            for m in range(c, i):
                acc -= L[i, m] * Linv[m, c]
            Linv[i, c] = acc / L[i, i]
    # Ginv = L^-T L^-1 explicitly: the 16 or so applications below are then matrix-vector
    # products, which vectorise (the triangular solves measured slower)
    Gi = np.empty((27, 27))
    for a in range(27):
        for b in range(a, 27):
            acc = 0.0
            for i in range(b, 27):
                acc += Linv[i, a] * Linv[i, b]
            Gi[a, b] = acc
            Gi[b, a] = acc
    k = 0
    for c in range(27):
        if Gi[c, c] > Gi[k, k]:
            k = c
    # t = Ginv^9 e_k (numpy: the 8th power of P applied to P's column k), stopped early once
    # the direction is stationary (noise-free data converge in two steps)
    t = np.empty(27)
    v = np.empty(27)
    for i in range(27):
        t[i] = Gi[i, k]
    _unit(t)
    for _ in range(8):
        _matvec(Gi, t, v)
        _unit(v)
        change = 0.0
        for i in range(27):
            change = max(change, abs(v[i] - t[i]))
            t[i] = v[i]
        if change < 1e-16:
            break
    # mu1 as the Rayleigh quotient t^T Ginv t (numpy: (t^T Ginv^8 t)^(1/8); equal once t has
    # converged, which the fast path requires)
    _matvec(Gi, t, v)
    mu1 = 0.0
    for i in range(27):
        mu1 += t[i] * v[i]
    # mu2: B1 = Pt Ginv Pt, u = B1^5 e_k2 with k2 = argmax diag(B1), Rayleigh quotient on B1
    # (diag(B1)_c = Ginv_cc - 2 t_c (Ginv t)_c + t_c^2 t^T Ginv t)
    k2 = 0
    best = -math.inf
    for c in range(27):
        d = Gi[c, c] - 2.0 * t[c] * v[c] + t[c] * t[c] * mu1
        if d > best:
            best, k2 = d, c
    u = np.zeros(27)
    u[k2] = 1.0
    for _ in range(5):
        _project_out(u, t)
        _matvec(Gi, u, v)
        _project_out(v, t)
        _unit(v)
        u[:] = v
    _project_out(u, t)
    _matvec(Gi, u, v)
    _project_out(v, t)
    mu2 = 0.0
    for i in range(27):
        mu2 += u[i] * v[i]
    g1 = max(1.0 / mu1 - shift, 0.0)
    g2 = max(1.0 / mu2 - shift, 0.0) if mu2 > 0 else trace
    s_min = math.sqrt(g1)
    s_second = math.sqrt(g2)
    s_norm = math.sqrt(trace)
    if s_second < fast_tol * s_norm or s_second < sep_tol * s_min:
        return T, s_min, s_second, s_norm, 1
    # --- denormalise: T_(j) = sum_a H1T[j, a] H2^-1 T_hat_(a) H3^-T
    H2i = np.zeros((3, 3))
    H2i[0, 0] = 1.0 / s2
    H2i[1, 1] = 1.0 / s2
    H2i[0, 2] = cx
    H2i[1, 2] = cy
    H2i[2, 2] = 1.0
    M = np.zeros((3, 3, 3))
    for a in range(3):
        for p in range(3):
            for q in range(3):
                acc = 0.0
                for kk in range(3):
                    for ll in range(3):
                        acc += H2i[p, kk] * t[9 * a + 3 * kk + ll] * H3iT[ll, q]
                M[a, p, q] = acc
    f = 0.0
    for j in range(3):
        for p in range(3):
            for q in range(3):
                acc = 0.0
                for a in range(3):
                    acc += H1T[j, a] * M[a, p, q]
                T[j, p, q] = acc
                f += acc * acc
    f = 1.0 / math.sqrt(f)
    for j in range(3):
        for p in range(3):
            for q in range(3):
                T[j, p, q] *= f
    return T, s_min, s_second, s_norm, 0


# ------------------------------------------------------------------------------------------
# Normalisation (25) and the error system (31), (34): twins of features.py
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def normalize(T, S, w):
    """Twin of ``TensorNormalizer.__call__``: ``Q_(j) = T_(j) S_j`` (17), scale by (24)-(25),
    sign of lambda from det of the columns of ^cR_* read by (30).

    Parameters
    ----------
    T : ndarray, shape (3, 3, 3)
    S : ndarray, shape (3, 3, 3)
        ``S[j] = [d_R_s(:, j)]x``.
    w : ndarray, shape (3, 3)
        Least-squares weights of (30).

    Returns
    -------
    T_bar, Q_bar : ndarray, shape (3, 3, 3)
    status : int
        1 when the auxiliary tensor vanishes or is not finite (the numpy path raises).
    """
    Q = np.zeros((3, 3, 3))
    scale2 = 0.0
    for j in range(3):
        for k in range(3):
            for m in range(3):
                acc = 0.0
                for l in range(3):
                    acc += T[j, k, l] * S[j, l, m]
                Q[j, k, m] = acc
                scale2 += acc * acc
    scale2 *= 0.5
    if not (scale2 > 0.0 and math.isfinite(scale2)):
        return T.copy(), Q, 1
    M = np.zeros((3, 3))
    for j in range(3):
        for k in range(3):
            acc = 0.0
            for l in range(3):
                acc += Q[j, k, l] * w[j, l]
            M[j, k] = acc
    det = (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
           - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
           + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))
    f = (1.0 if det >= 0 else -1.0) / math.sqrt(scale2)
    return T * f, Q * f, 0


@jit.kernel(**_OPTIONS)
def features(T_bar, Q_bar, T_bar_d, Q_bar_d, l, l1, l2):
    """Twin of ``error_features``: e_T (3,), e_Q (6,) of (31) and L_Q (6, 3) of (34)."""
    e_T = np.empty(3)
    e_Q = np.empty(6)
    L_Q = np.zeros((6, 3))
    for i in range(3):
        e_T[i] = T_bar[0, i, l] - T_bar_d[0, i, l]
        e_Q[i] = Q_bar[0, i, l1] - Q_bar_d[0, i, l1]
        e_Q[3 + i] = Q_bar[1, i, l2] - Q_bar_d[1, i, l2]
    for b in range(2):
        q0 = Q_bar[b, 0, l1 if b == 0 else l2]
        q1 = Q_bar[b, 1, l1 if b == 0 else l2]
        q2 = Q_bar[b, 2, l1 if b == 0 else l2]
        r = 3 * b
        L_Q[r, 1], L_Q[r, 2] = -q2, q1
        L_Q[r + 1, 0], L_Q[r + 1, 2] = q2, -q0
        L_Q[r + 2, 0], L_Q[r + 2, 1] = -q1, q0
    return e_T, e_Q, L_Q


@jit.kernel(**_OPTIONS)
def adaptive_law(e_T, e_Q, L_Q, t_col, r, k1, k2, k3, d_hat, dt):
    """Twin of the law of ``ProposedController.step`` (paper's rotation feature):
    ``w = -k2 L_Q^+ e_Q`` and ``v = (-k1 e_T - d_hat [t_col]x w) / r`` (35), the update
    ``d_hat + dt k3 e_T^T [t_col]x w`` (36) and the error norm |(e_T, e_Q)|.

    L_Q^+ e_Q solves the 3 x 3 normal equations by Cholesky. Returns (twist (6,), the updated
    d_hat, error, status); status 1 (a squared pivot below 1e-12 of the trace: the normal
    matrix is singular or nearly so, or not finite): the numpy path decides.
    """
    twist = np.zeros(6)
    G = np.zeros((3, 3))
    b = np.zeros(3)
    for i in range(3):
        for j in range(i, 3):
            acc = 0.0
            for k in range(L_Q.shape[0]):
                acc += L_Q[k, i] * L_Q[k, j]
            G[i, j] = acc
            G[j, i] = acc
        acc = 0.0
        for k in range(L_Q.shape[0]):
            acc += L_Q[k, i] * e_Q[k]
        b[i] = acc
    C, ok = _cholesky(G, 0.0)
    # near-singular (a pivot^2 below 1e-12 of the trace) or not finite: numpy decides
    tr = G[0, 0] + G[1, 1] + G[2, 2]
    if not ok or not math.isfinite(tr):
        return twist, d_hat, 0.0, 1
    for i in range(3):
        if not C[i, i] * C[i, i] > 1e-12 * tr:
            return twist, d_hat, 0.0, 1
    w = _cho_solve(C, b, np.empty(3))  # L_Q^+ e_Q
    for i in range(3):
        twist[3 + i] = -k2 * w[i]
    w0, w1, w2 = twist[3], twist[4], twist[5]
    c0 = t_col[1] * w2 - t_col[2] * w1  # [t_col]x w
    c1 = t_col[2] * w0 - t_col[0] * w2
    c2 = t_col[0] * w1 - t_col[1] * w0
    twist[0] = (-k1 * e_T[0] - d_hat * c0) / r
    twist[1] = (-k1 * e_T[1] - d_hat * c1) / r
    twist[2] = (-k1 * e_T[2] - d_hat * c2) / r
    d_new = d_hat + dt * k3 * (e_T[0] * c0 + e_T[1] * c1 + e_T[2] * c2)
    err2 = 0.0
    for i in range(3):
        err2 += e_T[i] * e_T[i]
    for i in range(e_Q.shape[0]):
        err2 += e_Q[i] * e_Q[i]
    if not math.isfinite(err2 + d_new):
        return twist, d_hat, 0.0, 1
    return twist, d_new, math.sqrt(err2), 0


def run(kernel, *args):
    """``kernel(*args)``, or None when the compiled kernels are off or this one fails to
    compile (then they are switched off for the process, with one warning, and the numpy
    path runs). Kernels do not raise on data: they report a status instead."""
    if not jit.available():
        return None
    try:  # the compiled dispatcher itself once it exists (a hot path: ~0.3 us a call less)
        return (kernel._compiled or kernel)(*args)
    except Exception as exc:  # numba's TypingError / LoweringError: a bug, not bad data
        jit.disable(f"{kernel.__name__} failed to compile: {type(exc).__name__}: {exc}")
        return None


# ------------------------------------------------------------------------------------------
# The 12-unknown estimate with the design known: twin of DesignTensorEstimator._estimate
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def _mm(A, B):
    """A @ B for small matrices (numba's @ needs scipy's BLAS)."""
    C = np.zeros((A.shape[0], B.shape[1]))
    for i in range(A.shape[0]):
        for k in range(A.shape[1]):
            a = A[i, k]
            for j in range(B.shape[1]):
                C[i, j] += a * B[k, j]
    return C


@jit.kernel(**_OPTIONS)
def _so3_exp(w, small):
    """Rodrigues' formula, as geometry.so3_exp (Taylor terms below the angle ``small``)."""
    theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    if theta2 < small * small:
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        theta = math.sqrt(theta2)
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / theta2
    W = np.zeros((3, 3))
    W[0, 1], W[0, 2], W[1, 2] = -w[2], w[1], -w[0]
    W[1, 0], W[2, 0], W[2, 1] = w[2], -w[1], w[0]
    R = np.eye(3) + a * W
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += W[i, k] * W[k, j]
            R[i, j] += b * acc
    return R


@jit.kernel(**_OPTIONS)
def design_estimate(mc, ms, md, M, D, t, X_s, refine, iterations, small):
    """Twin of ``DesignTensorEstimator._estimate`` with all weights 1.

    Parameters
    ----------
    mc, ms, md : ndarray, shape (N, 3)
        Current, reference and desired points, third coordinate 1.
    M : ndarray, shape (27, 12)
        The design matrix (design._design_matrix).
    D, t : ndarray, shape (3, 3), (3,)
        ^dR_* and the unit ^dt_*.
    X_s : ndarray, shape (N, 3)
        Triangulated points (read only when ``refine``).
    refine : bool
    iterations : int
        Gauss-Newton iterations.
    small : float
        geometry._EPS_SMALL_ANGLE.

    Returns
    -------
    T_bar, Q_bar : ndarray, shape (3, 3, 3)
    R : ndarray, shape (3, 3)
    tau : ndarray, shape (3,)
    conditioning, rms : float
    status : int
        1 for a degenerate system (the numpy path raises).
    """
    n = mc.shape[0]
    T_bar = np.zeros((3, 3, 3))
    Q_bar = np.zeros((3, 3, 3))
    R = np.zeros((3, 3))
    tau = np.zeros(3)
    # --- C = B^T B, B = A M with rows A[i, r, s] (j, k, l) = ms[j] Qd[s, l] P[r, k]
    C = np.zeros((12, 12))
    P = np.zeros((2, 3))
    Q = np.zeros((2, 3))
    b = np.empty(12)
    P[0, 1] = -1.0
    P[1, 0] = 1.0
    Q[0, 1] = 1.0
    Q[1, 0] = -1.0
    for i in range(n):
        P[0, 2] = mc[i, 1]
        P[1, 2] = -mc[i, 0]
        Q[0, 2] = -md[i, 1]
        Q[1, 2] = md[i, 0]
        for r in range(2):
            for s in range(2):
                b[:] = 0.0
                for j in range(3):
                    for k in range(3):
                        if P[r, k] == 0.0:
                            continue
                        for l in range(3):
                            if Q[s, l] == 0.0:
                                continue
                            a = ms[i, j] * Q[s, l] * P[r, k]
                            row = 9 * j + 3 * k + l
                            for u in range(12):
                                b[u] += a * M[row, u]
                for u in range(12):
                    for v in range(u, 12):
                        C[u, v] += b[u] * b[v]
    for u in range(12):
        for v in range(u):
            C[u, v] = C[v, u]
    ev, V = _jacobi_eigh(C)
    if ev[1] <= GRAM_NULL_TOL * ev[11]:
        return T_bar, Q_bar, R, tau, 0.0, 0.0, 1
    x = V[:, 0].copy()
    # --- projection onto SO(3): the polar factor of the 3 x 3 part, signed so that
    # det(^cR_*) = +1 (numpy: U W^T of its SVD, the null vector's sign flipped if needed)
    X = np.empty((3, 3))
    for k in range(3):
        for j in range(3):
            X[k, j] = x[3 * k + j]
    det = (X[0, 0] * (X[1, 1] * X[2, 2] - X[1, 2] * X[2, 1])
           - X[0, 1] * (X[1, 0] * X[2, 2] - X[1, 2] * X[2, 0])
           + X[0, 2] * (X[1, 0] * X[2, 1] - X[1, 1] * X[2, 0]))
    sgn = 1.0 if det >= 0 else -1.0
    XtX = _mm(X.T.copy(), X)
    w3, V3 = _jacobi_eigh(XtX)
    S_mean = 0.0
    Sinv = np.zeros((3, 3))  # (X^T X)^(-1/2)
    for c in range(3):
        sv = math.sqrt(max(w3[c], 0.0))
        S_mean += sv / 3.0
        for p in range(3):
            for q in range(3):
                Sinv[p, q] += V3[p, c] * V3[q, c] / sv
    R = sgn * _mm(X, Sinv)
    for k in range(3):
        tau[k] = sgn * x[9 + k] / S_mean
    conditioning = math.sqrt(ev[1] / max(ev[0], 1e-300))
    rms = math.nan
    if refine:
        # --- Gauss-Newton on the reprojection error, left perturbations (design._gauss_newton)
        Jt = np.empty((6, 2))
        for _ in range(iterations):
            JtJ = np.zeros((6, 6))
            Jtr = np.zeros(6)
            for i in range(n):
                Y0 = R[0, 0] * X_s[i, 0] + R[0, 1] * X_s[i, 1] + R[0, 2] * X_s[i, 2]
                Y1 = R[1, 0] * X_s[i, 0] + R[1, 1] * X_s[i, 1] + R[1, 2] * X_s[i, 2]
                Y2 = R[2, 0] * X_s[i, 0] + R[2, 1] * X_s[i, 1] + R[2, 2] * X_s[i, 2]
                z = Y2 + tau[2]
                u0 = (Y0 + tau[0]) / z
                u1 = (Y1 + tau[1]) / z
                r0 = u0 - mc[i, 0]
                r1 = u1 - mc[i, 1]
                # rows of J: [Jp, Jp (-[RX]x)] with Jp = [[1/z, 0, -u0/z], [0, 1/z, -u1/z]]
                for m in range(2):
                    um = u0 if m == 0 else u1
                    j0 = 1.0 / z if m == 0 else 0.0
                    j1 = 1.0 / z if m == 1 else 0.0
                    j2 = -um / z
                    Jt[0, m], Jt[1, m], Jt[2, m] = j0, j1, j2
                    # Jp @ -skew(RX): -(j x RX)... row vector j^T (-[Y]x) = (Y x j)^T
                    Jt[3, m] = Y1 * j2 - Y2 * j1
                    Jt[4, m] = Y2 * j0 - Y0 * j2
                    Jt[5, m] = Y0 * j1 - Y1 * j0
                for p in range(6):
                    Jtr[p] += Jt[p, 0] * r0 + Jt[p, 1] * r1
                    for q in range(p, 6):
                        JtJ[p, q] += Jt[p, 0] * Jt[q, 0] + Jt[p, 1] * Jt[q, 1]
            for p in range(6):
                for q in range(p):
                    JtJ[p, q] = JtJ[q, p]
                Jtr[p] = -Jtr[p]
            L, ok = _cholesky(JtJ, 0.0)
            if not ok:
                return T_bar, Q_bar, R, tau, conditioning, rms, 1
            delta = np.empty(6)
            _cho_solve(L, Jtr, delta)
            for k in range(3):
                tau[k] += delta[k]
            R = _mm(_so3_exp(delta[3:], small), R)
        acc = 0.0
        for i in range(n):
            Y0 = R[0, 0] * X_s[i, 0] + R[0, 1] * X_s[i, 1] + R[0, 2] * X_s[i, 2] + tau[0]
            Y1 = R[1, 0] * X_s[i, 0] + R[1, 1] * X_s[i, 1] + R[1, 2] * X_s[i, 2] + tau[1]
            Y2 = R[2, 0] * X_s[i, 0] + R[2, 1] * X_s[i, 1] + R[2, 2] * X_s[i, 2] + tau[2]
            acc += (Y0 / Y2 - mc[i, 0]) ** 2 + (Y1 / Y2 - mc[i, 1]) ** 2
        rms = math.sqrt(acc / (2 * n))
    # --- T_bar by (1) with (R, tau) and the design; Q_bar by (17)
    for j in range(3):
        for k in range(3):
            for l in range(3):
                T_bar[j, k, l] = R[k, j] * t[l] - tau[k] * D[l, j]
    for j in range(3):
        d0, d1, d2 = D[0, j], D[1, j], D[2, j]  # [D(:, j)]x
        for k in range(3):
            a0, a1, a2 = T_bar[j, k, 0], T_bar[j, k, 1], T_bar[j, k, 2]
            Q_bar[j, k, 0] = a1 * d2 - a2 * d1
            Q_bar[j, k, 1] = -a0 * d2 + a2 * d0
            Q_bar[j, k, 2] = a0 * d1 - a1 * d0
    return T_bar, Q_bar, R, tau, conditioning, rms, 0


# ------------------------------------------------------------------------------------------
# Resection from known 3-D points: twin of pose.pose_from_points (the pbvs baseline)
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def _polar(M):
    """(Orthogonal polar factor of M, mean singular value of M), by Jacobi on M^T M."""
    w, V = _jacobi_eigh(_mm(M.T.copy(), M))
    Sinv = np.zeros((3, 3))
    mean = 0.0
    for c in range(3):
        sv = math.sqrt(max(w[c], 0.0))
        mean += sv / 3.0
        for p in range(3):
            for q in range(3):
                Sinv[p, q] += V[p, c] * V[q, c] / sv
    return _mm(M, Sinv), mean


@jit.kernel(**_OPTIONS)
def _null_vector_psd(G):
    """(Unit eigenvector of the smallest eigenvalue of a symmetric positive semi-definite G,
    ok) by inverse iteration on ``G + mu I``, ``mu = 1e-12 tr G`` (one Cholesky factor);
    ok is False when the second smallest eigenvalue is below ``1e-12 tr G`` (its Rayleigh
    quotient after deflation: the null space may be more than 1-D) or the iteration stalls
    (two nearly equal smallest eigenvalues)."""
    n = G.shape[0]
    tr = 0.0
    for i in range(n):
        tr += G[i, i]
    L, ok = _cholesky(G, 1e-12 * tr)
    x = np.full(n, 1.0 / math.sqrt(n))
    if not ok:
        return x, False
    y = np.empty(n)
    v = np.empty(n)
    for which in range(2):
        done = False
        for it in range(60):
            # y = (L L^T)^-1 x, then orthogonal to v for the second vector
            _cho_solve(L, x, y)
            if which == 1:
                _project_out(y, v)
            _unit(y)
            change = 0.0
            for i in range(n):
                change += (y[i] - x[i]) ** 2
                x[i] = y[i]
            if which == 1 and it == 3:
                done = True
                break
            if change < 1e-28:
                done = True
                break
        if which == 0:
            if not done:
                return x, False
            v[:] = x
            for i in range(n):  # second start: orthogonal to v
                x[i] = 1.0 / math.sqrt(n) if i % 2 == 0 else -1.0 / math.sqrt(n)
            _project_out(x, v)
            _unit(x)
    rq = 0.0
    for i in range(n):
        acc = 0.0
        for k in range(n):
            acc += G[i, k] * x[k]
        rq += x[i] * acc
    return v, rq > 1e-12 * tr


@jit.kernel(**_OPTIONS)
def resection(X, m, iterations, small):
    """Twin of ``pose_from_points(X, m, iterations=iterations)``.

    The DLT null vector comes from the 12 x 12 Gram matrix (inverse iteration) instead of the
    SVD of the 2N x 12 system: it only starts Gauss-Newton, whose fixed point both paths
    reach.

    Returns
    -------
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
    status : int
        1 for bad or degenerate input, or points behind the camera (the numpy path raises).
    """
    n = X.shape[0]
    R = np.eye(3)
    t = np.zeros(3)
    x = np.empty((n, 2))
    for i in range(n):
        z = m[i, 2]
        if not (math.isfinite(m[i, 0]) and math.isfinite(m[i, 1]) and math.isfinite(z)):
            return R, t, 1
        if abs(z) < 1e-12:
            return R, t, 1
        x[i, 0] = m[i, 0] / z
        x[i, 1] = m[i, 1] / z
    # --- normalisations: 3-D points centred and scaled, image points Hartley-normalised
    c = np.zeros(3)
    for i in range(n):
        for k in range(3):
            c[k] += X[i, k] / n
    s = 0.0
    for i in range(n):
        for k in range(3):
            s += (X[i, k] - c[k]) ** 2
    s = math.sqrt(s / n / 3.0)
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += x[i, 0] / n
        cy += x[i, 1] / n
    dist = 0.0
    for i in range(n):
        dist += math.sqrt((x[i, 0] - cx) ** 2 + (x[i, 1] - cy) ** 2) / n
    if not (s > 0 and dist >= 1e-12):
        return R, t, 1
    h = math.sqrt(2.0) / dist
    # --- DLT: rows of [x]x P X = 0 (first two), p = vec(P) row-major; Gram matrix
    G = np.zeros((12, 12))
    a0 = np.zeros(12)
    a1 = np.zeros(12)
    for i in range(n):
        Xh0 = (X[i, 0] - c[0]) / s
        Xh1 = (X[i, 1] - c[1]) / s
        Xh2 = (X[i, 2] - c[2]) / s
        xn0 = (x[i, 0] - cx) * h
        xn1 = (x[i, 1] - cy) * h
        Xh = (Xh0, Xh1, Xh2, 1.0)
        for q in range(4):
            a0[q] = 0.0
            a0[4 + q] = -Xh[q]
            a0[8 + q] = xn1 * Xh[q]
            a1[q] = Xh[q]
            a1[4 + q] = 0.0
            a1[8 + q] = -xn0 * Xh[q]
        for p in range(12):
            for q in range(p, 12):
                G[p, q] += a0[p] * a0[q] + a1[p] * a1[q]
    for p in range(12):
        for q in range(p):
            G[p, q] = G[q, p]
    v, ok = _null_vector_psd(G)
    if not ok:  # numpy: sv[-2] <= 1e-9 sv[0], i.e. ev[1] <= 1e-18 ev[11], decides
        return R, t, 1
    # P = Hm^-1 reshape(v), Hm^-1 = [[1/h, 0, cx], [0, 1/h, cy], [0, 0, 1]]
    P = np.empty((3, 4))
    for q in range(4):
        v0, v1, v2 = v[q], v[4 + q], v[8 + q]
        P[0, q] = v0 / h + cx * v2
        P[1, q] = v1 / h + cy * v2
        P[2, q] = v2
    M = P[:, :3].copy()
    det = (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
           - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
           + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))
    if det < 0:
        P = -P
        M = -M
    R, S_mean = _polar(M)
    for k in range(3):  # R Xn + t = (R X + s t - R c) / s
        t[k] = s * P[k, 3] / S_mean - (R[k, 0] * c[0] + R[k, 1] * c[1] + R[k, 2] * c[2])
    # --- Gauss-Newton on the normalised reprojection error (pose.pose_from_points)
    Jt = np.empty((6, 2))
    delta = np.empty(6)
    for _ in range(iterations):
        JtJ = np.zeros((6, 6))
        Jtr = np.zeros(6)
        for i in range(n):
            Y0 = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t[0]
            Y1 = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t[1]
            Y2 = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2]
            r0 = Y0 / Y2 - x[i, 0]
            r1 = Y1 / Y2 - x[i, 1]
            for mm in range(2):
                j0 = 1.0 / Y2 if mm == 0 else 0.0
                j1 = 1.0 / Y2 if mm == 1 else 0.0
                j2 = -(Y0 if mm == 0 else Y1) / (Y2 * Y2)
                Jt[0, mm], Jt[1, mm], Jt[2, mm] = j0, j1, j2
                # -Jp [X_c]x: row j^T (-[Y]x) = (Y x j)^T
                Jt[3, mm] = Y1 * j2 - Y2 * j1
                Jt[4, mm] = Y2 * j0 - Y0 * j2
                Jt[5, mm] = Y0 * j1 - Y1 * j0
            for p in range(6):
                Jtr[p] -= Jt[p, 0] * r0 + Jt[p, 1] * r1
                for q in range(p, 6):
                    JtJ[p, q] += Jt[p, 0] * Jt[q, 0] + Jt[p, 1] * Jt[q, 1]
        for p in range(6):
            for q in range(p):
                JtJ[p, q] = JtJ[q, p]
        L, ok = _cholesky(JtJ, 0.0)
        if not ok:
            return R, t, 1
        _cho_solve(L, Jtr, delta)
        dR = _so3_exp(delta[3:], small)
        # project_to_so3(dR R): dR R is orthogonal to rounding, so one Newton-Schulz step
        # M (3 I - M^T M) / 2 gives its polar factor to rounding (Jacobi costs ~1 us here)
        M = _mm(dR, R)
        MtM = _mm(M.T.copy(), M)
        for p in range(3):
            for q in range(3):
                MtM[p, q] = (3.0 if p == q else 0.0) - MtM[p, q]
        R = 0.5 * _mm(M, MtM)
        t_new = np.empty(3)
        for k in range(3):
            t_new[k] = dR[k, 0] * t[0] + dR[k, 1] * t[1] + dR[k, 2] * t[2] + delta[k]
        t = t_new
        norm = 0.0
        for k in range(6):
            norm += delta[k] * delta[k]
        if math.sqrt(norm) < 1e-15:
            break
    for i in range(n):
        if R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2] <= 0:
            return R, t, 1
    return R, t, 0


# ------------------------------------------------------------------------------------------
# Virtual-plane homography: twin of homography._rank1_offdiag (the 2.5d and homography
# baselines)
# ------------------------------------------------------------------------------------------


@jit.kernel(**_OPTIONS)
def rank1_offdiag(X, a0, iterations):
    """Twin of ``_rank1_offdiag(X, iterations, a0)``: unit a with ``X[i, j] ~ a[i] e[j]``
    (i != j) by alternating least squares from ``a0`` (already made unit and positive)."""
    a = a0.copy()
    e = np.empty(3)
    a_new = np.empty(3)
    for _ in range(iterations):
        for j in range(3):
            num = 0.0
            den = 0.0
            for i in range(3):
                if i != j:
                    num += X[i, j] * a[i]
                    den += a[i] * a[i]
            e[j] = num / den
        nrm = 0.0
        for i in range(3):
            num = 0.0
            den = 0.0
            for j in range(3):
                if i != j:
                    num += X[i, j] * e[j]
                    den += e[j] * e[j]
            a_new[i] = num / den
            nrm += a_new[i] * a_new[i]
        nrm = math.sqrt(nrm)
        dot = 0.0
        for i in range(3):
            a_new[i] /= nrm
            dot += a_new[i] * a[i]
        if dot < 0:
            for i in range(3):
                a_new[i] = -a_new[i]
        change = 0.0
        for i in range(3):
            change += (a_new[i] - a[i]) ** 2
            a[i] = a_new[i]
        if math.sqrt(change) < 1e-14:
            break
    return a
