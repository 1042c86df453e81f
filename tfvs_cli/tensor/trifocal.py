"""The trifocal tensor among F*, F_c, F_d: closed form (1) and linear estimation (3).

Layout: ``T`` has shape (3, 3, 3) and ``T[j]`` is the paper's T_(j+1); ``T[j][k, l]`` is
T_(j+1, k+1, l+1). View order is that of (3): first view F* (``m_s``), second F_c (``m_c``),
third F_d (``m_d``), so that ``[m_c]x (sum_j m_s[j] T[j]) [m_d]x = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import skew

#: Smallest admissible ratio of the second-smallest singular value of the linear system (3)
#: to its Frobenius norm: below it the null space is (numerically) more than one-dimensional,
#: e.g. coplanar points (measured ~1e-8 and less for exact data, ~1e-3 for good scenes).
RANK_TOL = 1e-6
#: Below this ratio of s_second to |A|_F the null vector is taken from the SVD instead of the
#: Gram matrix, whose rounding error grows as (|A|_F / s_second)^2 eps.
FAST_PATH_TOL = 1e-3


def tensor_from_poses(c_R_s, c_t_s, d_R_s, d_t_s) -> np.ndarray:
    """Trifocal tensor from the poses of F_c and F_d relative to F*, eq. (1).

    ``T_(j) = c_R_s(:, j) d_t_s^T - c_t_s d_R_s(:, j)^T``.

    Parameters
    ----------
    c_R_s, c_t_s : array-like, shape (3, 3), (3,)
        Pose of F* in the current frame F_c (m).
    d_R_s, d_t_s : array-like, shape (3, 3), (3,)
        Pose of F* in the desired frame F_d (m, or any common scale).

    Returns
    -------
    T : ndarray, shape (3, 3, 3)
    """
    c_R_s = np.asarray(c_R_s, dtype=float)
    d_R_s = np.asarray(d_R_s, dtype=float)
    c_t_s = np.asarray(c_t_s, dtype=float)
    d_t_s = np.asarray(d_t_s, dtype=float)
    # T[j, k, l] = c_R_s[k, j] d_t_s[l] - c_t_s[k] d_R_s[l, j]
    return c_R_s.T[:, :, None] * d_t_s[None, None, :] - c_t_s[None, :, None] * d_R_s.T[:, None, :]


def trilinear_residual(T, m_s, m_c, m_d) -> np.ndarray:
    """Residual matrices of the incidence relation (3) for rows of point triplets.

    Returns ``[m_c]x (sum_j m_s[j] T[j]) [m_d]x`` for each triplet, shape (N, 3, 3).
    """
    M = np.einsum("nj,jkl->nkl", np.asarray(m_s, float), np.asarray(T, float))
    return skew(np.asarray(m_c, float)) @ M @ skew(np.asarray(m_d, float))


def _check_points(name: str, m, n_min: int) -> np.ndarray:
    m = np.asarray(m, dtype=float)
    if m.ndim != 2 or m.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3) (homogeneous points as rows), got "
                         f"{m.shape}")
    if len(m) < n_min:
        raise ValueError(f"{name}: at least {n_min} points are needed, got {len(m)}")
    if not np.isfinite(m).all():
        raise ValueError(f"{name} contains non-finite values")
    if np.abs(m[:, 2]).min() < 1e-12:
        raise ValueError(f"{name} contains points at infinity (third coordinate 0)")
    return m


def _similarity(m: np.ndarray, name: str = "points"):
    """Hartley's normalising similarity of rows of homogeneous points: centroid to 0, mean
    distance sqrt(2). Returns (x_hat (N, 2), scale s, centroid c (2,))."""
    x = m[:, :2] / m[:, 2:3]
    inv_n = 1.0 / len(m)
    c = x.sum(axis=0) * inv_n  # (method reductions: np.mean's wrapper costs more here)
    x = x - c
    dist = np.sqrt((x * x).sum(axis=1)).sum() * inv_n
    if dist < 1e-12:
        raise Degenerate(f"{name}: all points coincide: the linear system is degenerate")
    s = np.sqrt(2.0) / dist
    return x * s, s, c


def hartley_normalization(m) -> tuple[np.ndarray, np.ndarray]:
    """Similarity H moving the centroid of the points to 0 at mean distance sqrt(2).

    Parameters
    ----------
    m : ndarray, shape (N, 3)
        Homogeneous points with non-zero third coordinate.

    Returns
    -------
    m_hat : ndarray, shape (N, 3)
        ``H m`` with third coordinate 1.
    H : ndarray, shape (3, 3)
    """
    x, s, c = _similarity(m)
    H = np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])
    return np.column_stack([x, np.ones(len(x))]), H


_I27 = np.eye(27)


def null_vector(A: np.ndarray, *, second: bool = False):
    """Unit right null vector of A, and estimates of its smallest singular values.

    Inverse iteration on ``G = A^T A`` by repeated squaring: ``P = (G + shift I)^-1``, scaled,
    squared three times and applied to its own column of largest diagonal (the 9th power of
    the inverse). The error shrinks as (s1/s2)^18: below rounding for s2/s1 > 8 (good scenes
    have 10-18), 2e-9 at s2/s1 = 3. The shift,
    1e-14 tr(G), keeps the inverse finite for exact data and leaves the eigenvectors alone.
    In numpy this is about 3x faster than LAPACK's SVD of the 36 x 27 system of nine points,
    and equal to it to ~1e-13 (tests/test_tensor.py).

    Parameters
    ----------
    A : ndarray, shape (m, n), n <= 27
    second : bool
        Estimate the second-smallest singular value accurately (deflated power iteration);
        otherwise it is only resolved when it is close to the smallest (degeneracy test).

    Returns
    -------
    t : ndarray, shape (n,)
    s_min, s_second, s_norm : float
        Smallest and second-smallest singular values of A, and ``|A|_F``.
    """
    n = A.shape[1]
    G = A.T @ A
    trace = float(np.trace(G))
    shift = 1e-14 * trace
    Ginv = np.linalg.inv(G + shift * _I27[:n, :n])
    diag = Ginv.diagonal()
    k = int(diag.argmax())
    c = float(diag[k])
    P = Ginv * (1.0 / c)
    t = P[:, k]
    for _ in range(3):
        P = P @ P
    t = P @ t
    t = t * (1.0 / np.sqrt(t @ t))
    p1 = float(t @ P @ t)  # (mu_1 / c)^8, mu_i the eigenvalues of Ginv
    mu1 = c * p1**0.125
    if second:
        B = Ginv - mu1 * (t[:, None] * t[None, :])
        u = B[:, int(B.diagonal().argmax())]
        for _ in range(2):
            B = B @ B
        u = B @ u
        mu2 = float(u @ Ginv @ u) / float(u @ u)
    else:
        # sum_{i>1} (mu_i / mu_1)^8 is above its rounding floor only when mu_2 is close to
        # mu_1 (s2 / s1 < 2.4): enough to detect a degenerate system; otherwise s_second is
        # reported as |A|_F ("well separated")
        rest = float(np.trace(P)) / p1 - 1.0
        mu2 = mu1 * rest**0.125 if rest > 1e-6 else 0.0
    g1 = max(1.0 / mu1 - shift, 0.0)
    g2 = max(1.0 / mu2 - shift, 0.0) if mu2 > 0 else trace
    return t, float(np.sqrt(g1)), float(np.sqrt(g2)), float(np.sqrt(trace))


def constrain_tensor(A: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Algebraic minimisation with the epipoles fixed (Hartley & Zisserman 2003, Alg. 16.2).

    A geometrically valid tensor has the form ``T_(j) = a_j e''^T - e' b_j^T`` (cameras
    [I|0], [A|e'], [B|e'']), cf. (1). From the linear estimate ``t`` the epipoles are the
    common perpendiculars of the left (e') and right (e'') null vectors of the T_(j); then
    ``min |A E x|`` over unit ``E x``, with E (27 x 18) the linear map from (A, B) to T at
    those epipoles. The result satisfies the tensor's internal constraints (each T_(j) has
    rank 2, the null vectors are coplanar), which the linear estimate only approximates.

    Parameters
    ----------
    A : ndarray, shape (M, 27)
        The linear system of (3).
    t : ndarray, shape (27,)
        Its linear solution.

    Returns
    -------
    t_c : ndarray, shape (27,)
        Unit-norm constrained solution.
    """
    T = t.reshape(3, 3, 3)
    U, _, Vt = np.linalg.svd(T)  # batched over j
    e1 = np.linalg.svd(U[:, :, 2])[2][-1]  # e' _|_ left null vectors
    e2 = np.linalg.svd(Vt[:, 2, :])[2][-1]  # e'' _|_ right null vectors
    E = np.zeros((3, 3, 3, 18))  # T[j, k, l] = a_j[k] e''[l] - e'[k] b_j[l]
    for j in range(3):
        for k in range(3):
            E[j, k, :, 3 * j + k] = e2
            E[j, k, :, 9 + 3 * j: 12 + 3 * j] = -e1[k] * np.eye(3)
    Ue, se, _ = np.linalg.svd(E.reshape(27, 18), full_matrices=False)
    Ur = Ue[:, se > 1e-10 * se[0]]  # orthonormal basis of the valid tensors (rank 15)
    x = np.linalg.svd(A @ Ur, full_matrices=False)[2][-1]
    return Ur @ x


@dataclass(frozen=True)
class EstimateInfo:
    """Diagnostics of the linear estimate (3).

    Attributes
    ----------
    s_min, s_second : float
        The two smallest singular values of the normalised 4N x 27 system.
    s_norm : float
        Its Frobenius norm.
    """

    s_min: float
    s_second: float
    s_norm: float

    @property
    def conditioning(self) -> float:
        """``s_second / s_min``: about 10-18 in good configurations, near 1 when degenerate."""
        return self.s_second / max(self.s_min, 1e-300)


def _normalize_view(name: str, m, n: int | None = None):
    """Validate one view of (3) and Hartley-normalise it: (x_hat (N, 2), s, c (2,))."""
    m = _check_points(name, m, 7)
    if n is not None and len(m) != n:
        raise ValueError(f"point sets differ in length: {name} has {len(m)} points, not {n}")
    return _similarity(m, name)


#: Fewest points of the linear estimate (3): 4 independent rows each, 26 needed.
LINEAR_MIN_POINTS = 7


def check_weights(weights, n: int, n_min: int, who: str) -> np.ndarray:
    """Per-point weights (N,) in [0, 1] with at least ``n_min`` of them non-zero.

    Returns
    -------
    keep : ndarray of bool, shape (N,)
        ``weights > 0``, the points that take part.

    Raises
    ------
    ValueError
        Wrong shape, values outside [0, 1] or non-finite, or fewer than ``n_min`` points with
        a non-zero weight (the message names the count and the minimum).
    """
    w = np.asarray(weights, dtype=float)
    if w.shape != (n,):
        raise ValueError(f"{who}: weights must have shape ({n},), got {w.shape}")
    if not (np.isfinite(w).all() and w.min() >= 0.0 and w.max() <= 1.0):
        raise ValueError(f"{who}: weights must be finite and in [0, 1]")
    keep = w > 0.0
    count = int(keep.sum())
    if count < n_min:
        raise ValueError(f"{who}: {count} points have a non-zero weight, at least {n_min} "
                         "are needed")
    return keep


def _current_view(m_c, n: int, keep: np.ndarray) -> np.ndarray:
    """The rows ``keep`` of ``m_c`` (N, 3), validated; the other rows may hold anything
    (e.g. NaN for points out of view)."""
    m_c = np.asarray(m_c, dtype=float)
    if m_c.ndim != 2 or m_c.shape != (n, 3):
        raise ValueError(f"m_c must have shape ({n}, 3) (homogeneous points as rows), got "
                         f"{m_c.shape}")
    return _check_points("m_c", m_c[keep], 1)


class LinearTensorEstimator:
    """The linear estimate (3) with the first and third views fixed.

    While servoing, F* (``m_s``) and F_d (``m_d``) do not change: their normalisation and
    their share of the linear system are computed once here, and each frame only brings
    ``m_c``. ``LinearTensorEstimator(m_s, m_d)(m_c)`` equals ``estimate_tensor(m_s, m_c, m_d)``.
    With ``constrained=True`` the linear solution is followed by :func:`constrain_tensor`
    (H&Z Alg. 16.2 with the epipoles fixed at their linear estimates, no iteration).
    """

    def __init__(self, m_s, m_d, *, constrained: bool = False):
        self.constrained = constrained
        self._m_s = _check_points("m_s", m_s, LINEAR_MIN_POINTS)
        self._m_d = _check_points("m_d", m_d, LINEAR_MIN_POINTS)
        if len(self._m_d) != len(self._m_s):
            raise ValueError(f"point sets differ in length: m_d has {len(self._m_d)} points, "
                             f"not {len(self._m_s)}")
        self.n = len(self._m_s)
        self._F, self._H1T, self._H3iT = self._fixed_views(self._m_s, self._m_d)
        self._subset: tuple[bytes, tuple] | None = None  # (keep mask, its fixed factors)

    @staticmethod
    def _fixed_views(m_s: np.ndarray, m_d: np.ndarray):
        """Normalisation of F* and F_d and their constant factor of the rows of (3)."""
        xs, s1, c1 = _similarity(m_s, "m_s")
        xd, s3, c3 = _similarity(m_d, "m_d")
        n = len(xs)
        xs3 = np.empty((n, 3))
        xs3[:, :2] = xs
        xs3[:, 2] = 1.0
        Qd = np.zeros((n, 2, 3))  # Qd[n, s, l] = [xd]x[l, s], columns s = 0, 1
        Qd[:, 0, 1], Qd[:, 0, 2] = 1.0, -xd[:, 1]
        Qd[:, 1, 0], Qd[:, 1, 2] = -1.0, xd[:, 0]
        # F[n, s, j, l] = xs[n, j] Qd[n, s, l]: the constant factor of A[n, r, s, j, k, l]
        F = (xs3[:, None, :, None] * Qd[:, :, None, :])[:, None, :, :, None, :]
        H1T = np.array([[s1, 0.0, 0.0], [0.0, s1, 0.0], [-s1 * c1[0], -s1 * c1[1], 1.0]])
        H3iT = np.array([[1 / s3, 0.0, 0.0], [0.0, 1 / s3, 0.0], [c3[0], c3[1], 1.0]])
        return F, H1T, H3iT

    def __call__(self, m_c, *, weights=None, return_info: bool = False):
        """Estimate T from the current view; see :func:`estimate_tensor`.

        Parameters
        ----------
        m_c : array-like, shape (N, 3)
            Current points, in the order of ``m_s`` and ``m_d``.
        weights : array-like, shape (N,), optional
            Per-point weights in [0, 1]: the four rows of (3) of point i are multiplied by
            ``w_i``. Points with ``w_i == 0`` take no part at all (their rows of ``m_c`` are
            not read, so they may be NaN): the three views are Hartley-normalised over the
            points with ``w_i > 0``, so that 0/1 weights give the estimate of the subset.
            At least ``LINEAR_MIN_POINTS`` (7) weights must be non-zero. None: all points,
            weight 1.
        return_info : bool
            Also return an :class:`EstimateInfo`.
        """
        if weights is None:
            xc, s2, c2 = _normalize_view("m_c", m_c, self.n)
            return self._solve(xc, s2, c2, self._F, self._H1T, self._H3iT, None, return_info)
        keep = check_weights(weights, self.n, LINEAR_MIN_POINTS, "LinearTensorEstimator")
        mc = _current_view(m_c, self.n, keep)
        key = keep.tobytes()
        if self._subset is None or self._subset[0] != key:  # visibility changes rarely
            self._subset = (key, self._fixed_views(self._m_s[keep], self._m_d[keep]))
        F, H1T, H3iT = self._subset[1]
        xc, s2, c2 = _similarity(mc, "m_c")
        w = np.asarray(weights, dtype=float)[keep]
        return self._solve(xc, s2, c2, F, H1T, H3iT, np.repeat(w, 4), return_info)

    def _solve(self, xc, s2, c2, F, H1T, H3iT, row_w, return_info):
        """Null vector of the rows of (3) (scaled by ``row_w`` if given), denormalised."""
        n = len(xc)
        P = np.zeros((n, 2, 3))  # rows r = 0, 1 of [xc]x (third coordinate 1)
        P[:, 0, 1], P[:, 0, 2] = -1.0, xc[:, 1]
        P[:, 1, 0], P[:, 1, 2] = 1.0, -xc[:, 0]
        # A[n, r, s, j, k, l] = xs[n, j] P[n, r, k] Qd[n, s, l]
        A = (F * P[:, :, None, None, :, None]).reshape(4 * n, 27)
        if row_w is not None:
            A = A * row_w[:, None]
        t, s_min, s_second, s_norm = null_vector(A, second=True)
        if s_second < FAST_PATH_TOL * s_norm:
            # weakly separated null space: the Gram matrix loses accuracy, use the SVD
            _, sv, Vt = np.linalg.svd(A, full_matrices=False)
            t, s_min, s_second = Vt[-1], float(sv[-1]), float(sv[-2])
        if s_second <= RANK_TOL * s_norm:
            raise Degenerate(
                "rank-deficient trifocal system (3): the points are degenerate (coplanar, "
                "collinear or coincident) or two views coincide"
            )
        if self.constrained:
            t = constrain_tensor(A, t)
        # Denormalise: T_(j) = sum_a H1[a, j] H2^-1 T_hat_(a) H3^-T, with the similarities
        # H = [[s, 0, -s c_x], [0, s, -s c_y], [0, 0, 1]] of each view
        H2i = np.array([[1 / s2, 0.0, c2[0]], [0.0, 1 / s2, c2[1]], [0.0, 0.0, 1.0]])
        T = (H1T @ (H2i @ t.reshape(3, 3, 3) @ H3iT).reshape(3, 9)).reshape(3, 3, 3)
        f = T.ravel()
        T *= 1.0 / np.sqrt(f @ f)
        if return_info:
            return T, EstimateInfo(s_min, s_second, s_norm)
        return T


def estimate_tensor(m_s, m_c, m_d, *, return_info: bool = False):
    """Linear estimate of the trifocal tensor from N >= 7 point triplets, eq. (3).

    Each triplet gives the four independent rows (r, s in {1, 2}) of
    ``[m_c]x (sum_j m_s[j] T_(j)) [m_d]x = 0``; the tensor is the right null vector of the
    4N x 27 system (:func:`null_vector`). Points are Hartley-normalised per view first and the
    result is denormalised (Hartley & Zisserman 2003, Alg. 16.1 without the constraint step).

    Parameters
    ----------
    m_s, m_c, m_d : array-like, shape (N, 3)
        Normalised homogeneous points in F*, F_c, F_d (rows, same order).
    return_info : bool
        Also return an :class:`EstimateInfo`.

    Returns
    -------
    T : ndarray, shape (3, 3, 3)
        Unit Frobenius norm; the sign is arbitrary (resolved by ``normalize_tensors``).
    info : EstimateInfo, optional

    Raises
    ------
    ValueError
        For N < 7, mismatched shapes, non-finite values, or a rank-deficient system
        (coincident or coplanar points, identical views).
    """
    return LinearTensorEstimator(m_s, m_d)(m_c, return_info=return_info)
