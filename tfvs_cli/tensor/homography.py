"""Euclidean homography between two views: DLT estimate and decomposition (R, t/d, n).

Convention: ``H`` maps the source view to the destination view, ``m_dst ~ H m_src``. For two
frames with ``X_dst = R X_src + t`` and a plane ``n^T X_src = d`` (unit ``n``, ``d > 0``, both
in the source frame), every point of the plane satisfies

    Z_dst m_dst = Z_src H m_src,    H = R + t n^T / d,

the Euclidean homography, whose middle singular value is 1 (Ma, Soatto, Kosecka & Sastry 2003,
"An Invitation to 3-D Vision", lemma 5.18). The baselines of section 6.1 use it with the
desired view as source and the current view as destination: ``H = c_R_d + c_t_d n_d^T / d_d``.

Two estimators:

* :func:`estimate_homography`, the least-squares DLT of all points: exact for a planar scene.
  For a non-coplanar scene it is no plane's homography: its perspective terms absorb the
  depth relief. It is still the identity at the goal, but the homography-based laws built on
  it were measured locally unstable on most ±0.15 m reliefs at 1.5 m (28 of 40 random
  targets for Method 1, 24 of 40 for Method 4, the general-motion pose of Table 1).
* :func:`estimate_homography_virtual_plane`, the homography of the plane through three of
  the points, from all of them (the "virtual plane" of Malis & Chaumette 2000): a true
  Euclidean homography for any scene, hence the default of Methods 1 and 4.

Decomposition: :func:`homography_solutions` (the four analytic solutions) and
:func:`decompose_homography` (the physically valid one).

Size: the estimate, the decomposition with its selection rules, and the virtual-plane
homography share the same normalisation and conventions; they are read together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import project_to_so3, skew
from tfvs_cli.tensor import _decomp_kernels, _kernels
from tfvs_cli.tensor.trifocal import _check_points, check_weights, hartley_normalization

#: Smallest admissible ratio s[-2] / s[0] of the 2N x 9 DLT system: below it the null space is
#: (numerically) more than one-dimensional (collinear or coincident points).
H_RANK_TOL = 1e-9

#: Mean squared epipolar residual (unit vectors) above which the worse of the two candidate
#: decompositions is considered clearly wrong; below it the choice falls back to ``n_ref``.
EPIPOLAR_DISCRIMINATION = 1e-16

#: Gap s1^2 - s3^2 of the eigenvalues of H^T H (H scaled to s2 = 1) below which H is taken
#: as a pure rotation (t / d = 0): the plane normal is then unobservable.
PURE_ROTATION_GAP = 1e-9


#: Smallest ratio s[-1] / s[0] of the reference points' basis (3, 3) of the virtual plane:
#: below it the three points are (nearly) collinear.
BASIS_TOL = 1e-9

#: Fewest point pairs of the DLT homography: 2 independent rows each, 8 needed for 9 unknowns.
DLT_MIN_POINTS = 4

#: Fewest points of the virtual-plane homography: the 3 reference points and 5 more for the
#: six products ``X_ij = a_i eps_j`` up to scale.
VP_MIN_POINTS = 8


def weighted_hartley(m: np.ndarray, w2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hartley's similarity with the centroid and mean distance weighted by ``w2`` (N,).

    Partial visibility weights the statistics by ``w_i^2``, as the rows enter the normal
    equations: a fading point moves the normalisation only to second order in ``w_i``, so
    the estimate's derivative with respect to ``w_i`` still vanishes at ``w_i = 0``. Equal
    weights give :func:`~tfvs_cli.tensor.trifocal.hartley_normalization` (to rounding).

    Returns
    -------
    m_hat : ndarray, shape (N, 3)
        ``H m``, third coordinate 1.
    H : ndarray, shape (3, 3)
    """
    x = m[:, :2] / m[:, 2:3]
    sw = w2.sum()
    c = (w2 @ x) / sw
    dist = (w2 @ np.sqrt(((x - c) ** 2).sum(axis=1))) / sw
    if dist < 1e-12:
        raise Degenerate("all points coincide: the linear system is degenerate")
    k = np.sqrt(2.0) / dist
    H = np.array([[k, 0.0, -k * c[0]], [0.0, k, -k * c[1]], [0.0, 0.0, 1.0]])
    return np.column_stack([(x - c) * k, np.ones(len(x))]), H


def estimate_homography(m_src, m_dst, weights=None) -> np.ndarray:
    """Least-squares (DLT) Euclidean homography ``m_dst ~ H m_src`` from N >= 4 point pairs.

    Each pair gives the two independent rows of ``[m_dst]x H m_src = 0``; H is the right
    singular vector of the smallest singular value of the 2N x 9 system, computed on
    Hartley-normalised points and denormalised (Hartley & Zisserman 2003, Alg. 4.2). It is
    then scaled so that its middle singular value is 1 and signed so that the depth ratios
    ``Z_dst / Z_src = m_dst^T H m_src / |m_dst|^2`` are positive (a Euclidean homography).

    Parameters
    ----------
    m_src, m_dst : array-like, shape (N, 3)
        Normalised homogeneous points of the same scene points in the two views (rows).
    weights : array-like, shape (N,), optional
        Partial visibility: per-point weights in [0, 1]; the two DLT rows of point i are
        multiplied by ``w_i``. Points with ``w_i == 0`` take no part (their rows of ``m_src``
        and ``m_dst`` are not read and may be NaN): both views are Hartley-normalised over the
        points with ``w_i > 0``, so that 0/1 weights give the estimate of the subset. At least
        :data:`DLT_MIN_POINTS` (4) weights must be non-zero. None: all points, weight 1.

    Returns
    -------
    H : ndarray, shape (3, 3)
        Middle singular value 1.

    Raises
    ------
    ValueError
        For N < 4 (or fewer than 4 non-zero weights: the message names the count and the
        minimum), mismatched shapes, non-finite values, points at infinity, or a degenerate
        configuration (collinear or coincident points: the DLT null space is not 1-D).
    """
    row_w = None
    if weights is not None:
        n_all = len(np.asarray(m_src))
        keep = check_weights(weights, n_all, DLT_MIN_POINTS, "estimate_homography")
        w = np.asarray(weights, dtype=float)
        m_src, m_dst = np.asarray(m_src, dtype=float), np.asarray(m_dst, dtype=float)
        if m_src.shape != m_dst.shape:
            raise ValueError(f"m_src and m_dst differ in shape: {m_src.shape}, {m_dst.shape}")
        m_src, m_dst, row_w = m_src[keep], m_dst[keep], np.repeat(w[keep], 2)
    m_src = _check_points("m_src", m_src, DLT_MIN_POINTS)
    m_dst = _check_points("m_dst", m_dst, DLT_MIN_POINTS)
    if m_src.shape != m_dst.shape:
        raise ValueError(f"m_src and m_dst differ in shape: {m_src.shape}, {m_dst.shape}")
    if row_w is None:
        xs, Hs = hartley_normalization(m_src)
        xd, Hd = hartley_normalization(m_dst)
    else:
        xs, Hs = weighted_hartley(m_src, row_w[0::2] ** 2)
        xd, Hd = weighted_hartley(m_dst, row_w[0::2] ** 2)
    n = len(xs)
    # Rows 0 and 1 of [xd]x H xs = 0 with h = vec(H) row-major (H[k, l] = h[3k + l]).
    A = np.zeros((2 * n, 9))
    A[0::2, 3:6] = -xs  # -1 * row 1 of H . xs   (xd_3 = 1)
    A[0::2, 6:9] = xd[:, 1:2] * xs
    A[1::2, 0:3] = xs
    A[1::2, 6:9] = -xd[:, 0:1] * xs
    if row_w is not None:
        A *= row_w[:, None]
    # full V only when A has fewer rows than columns (its null space is then in V)
    _, sv, Vt = np.linalg.svd(A, full_matrices=len(A) < 9)
    sv = np.concatenate([sv, np.zeros(9 - len(sv))])
    if sv[-2] <= H_RANK_TOL * sv[0]:
        raise Degenerate(
            "rank-deficient homography system: the points are collinear or coincident, so "
            "the homography is not determined"
        )
    H = np.linalg.solve(Hd, Vt[-1].reshape(3, 3) @ Hs)
    s = np.linalg.svd(H, compute_uv=False)
    if not s[1] > 1e-12 * s[0]:
        raise Degenerate("the estimated homography has rank < 2: degenerate point configuration")
    H = H / s[1]
    # Sign: positive depth ratios for (the majority of) the points (weighted: a fading point
    # does not flip the sign alone).
    ratios = np.einsum("nk,kl,nl->n", m_dst / m_dst[:, 2:3], H, m_src / m_src[:, 2:3])
    rw = np.ones(len(ratios)) if row_w is None else row_w[0::2]
    if np.sum(rw[ratios > 0]) < np.sum(rw[ratios < 0]):
        H = -H
    return H


@dataclass(frozen=True, eq=False)
class HomographyDecomposition:
    """One solution of ``H = R + t n^T`` with ``t`` already divided by d.

    Attributes
    ----------
    R : ndarray, shape (3, 3)
        ``dst_R_src``.
    t_over_d : ndarray, shape (3,)
        ``dst_t_src / d``, dimensionless.
    n : ndarray, shape (3,)
        Unit plane normal in the source frame, ``n^T X_src = d > 0`` on the plane.
    """

    R: np.ndarray
    t_over_d: np.ndarray
    n: np.ndarray


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors, written out (np.cross costs ~10 us of axis handling)."""
    (a0, a1, a2), (b0, b1, b2) = a.tolist(), b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _check_H(H) -> np.ndarray:
    H = np.asarray(H, dtype=float)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        raise ValueError(f"H must be a finite (3, 3) matrix, got shape {H.shape}")
    return H


def homography_solutions(H) -> list[HomographyDecomposition]:
    """All decompositions ``H = R + t n^T`` of a Euclidean homography (four, or one).

    SVD method of Ma et al. (2003), section 5.3.3, equivalent to Faugeras & Lustman (1988):
    with ``H^T H = V diag(s1^2, 1, s3^2) V^T``, the vectors
    ``u_{1,2} = (sqrt(1 - s3^2) v1 +- sqrt(s1^2 - 1) v3) / sqrt(s1^2 - s3^2)`` give
    ``R = [H v2, H u, H v2 x H u] [v2, u, v2 x u]^T``, ``n = v2 x u``, ``t = (H - R) n``,
    and each solution also holds with ``(n, t) -> (-n, -t)``.

    Parameters
    ----------
    H : array-like, shape (3, 3)
        Euclidean homography (any positive scale is removed: middle singular value 1).

    Returns
    -------
    list of HomographyDecomposition
        Four solutions, or one (``t = 0``, ``n = e_z``) when H is a rotation (s1 = s3).
    """
    H = _check_H(H)
    s1, s2, _ = np.linalg.svd(H, compute_uv=False)
    if not s2 > 1e-12 * s1:
        raise Degenerate("H has rank < 2: not a Euclidean homography")
    H = H / s2
    # Eigen-decomposition of the symmetric H^T H. For any H with middle singular value 1,
    # H v2 and H u are orthonormal, so R below is a rotation and H - R = t n^T exactly.
    _, s, Vt = np.linalg.svd(H.T @ H)
    s1sq, s3sq = s[0], s[2]
    if s1sq - s3sq < PURE_ROTATION_GAP:
        # Pure rotation (or t / d -> 0): n is unobservable; H itself is the rotation.
        return [HomographyDecomposition(project_to_so3(H), np.zeros(3), np.array([0, 0, 1.0]))]
    v1, v2, v3 = Vt  # the signs of the v_i only permute the four solutions
    a = np.sqrt(max(1.0 - s3sq, 0.0))
    b = np.sqrt(max(s1sq - 1.0, 0.0))
    c = np.sqrt(s1sq - s3sq)
    out = []
    Hv2 = H @ v2
    for u in ((a * v1 + b * v3) / c, (a * v1 - b * v3) / c):
        Hu = H @ u
        n = _cross(v2, u)
        U = np.column_stack([v2, u, n])
        W = np.column_stack([Hv2, Hu, _cross(Hv2, Hu)])
        R = project_to_so3(W @ U.T)
        t = (H - R) @ n
        out.append(HomographyDecomposition(R, t, n))
        out.append(HomographyDecomposition(R, -t, -n))
    return out


def decompose_homography(H, m_src, m_dst=None, n_ref=None) -> HomographyDecomposition:
    """The physically valid decomposition of a Euclidean homography.

    Of the four solutions of :func:`homography_solutions`, keep those that put the points in
    front of the source camera, ``n^T m_src > 0`` (an integer count; at most two remain, Malis &
    Vargas 2007). Between these two:

    * if ``m_dst`` is given, take the one whose epipolar residual
      ``sum_k (m_dst_k^T [t]x R m_src_k)^2`` (unit t, unit bearings) is smallest: points off
      the plane satisfy the epipolar constraint only for the true (R, t); points on the plane
      satisfy it for both;
    * if this does not discriminate (no off-plane point, or t ~ 0), take the normal closest
      to ``n_ref``.

    Parameters
    ----------
    H : array-like, shape (3, 3)
        ``m_dst ~ H m_src``.
    m_src : array-like, shape (N, 3)
        Source points (positive depth test).
    m_dst : array-like, shape (N, 3), optional
        Destination points of the same scene points (epipolar test).
    n_ref : array-like, shape (3,), optional
        Expected normal in the source frame; default the optical axis (0, 0, 1), i.e. a
        target roughly facing the source camera.

    Returns
    -------
    HomographyDecomposition
    """
    m_src = _check_points("m_src", m_src, 1)
    n_ref = np.array([0.0, 0.0, 1.0]) if n_ref is None else np.asarray(n_ref, dtype=float)
    if n_ref.shape != (3,) or not np.linalg.norm(n_ref) > 0:
        raise ValueError("n_ref must be a non-zero vector of shape (3,)")
    sols = homography_solutions(H)
    if len(sols) == 1:
        return sols[0]
    m = m_src / m_src[:, 2:3]
    counts = [int(np.count_nonzero(m @ s.n > 0)) for s in sols]
    best = max(counts)
    valid = [s for s, k in zip(sols, counts, strict=True) if k == best]
    if m_dst is not None and len(valid) > 1:
        m_dst = _check_points("m_dst", m_dst, len(m))
        if m_dst.shape != m.shape:
            raise ValueError(f"m_src and m_dst differ in shape: {m.shape}, {m_dst.shape}")
        b_s = m / np.linalg.norm(m, axis=1, keepdims=True)
        b_d = m_dst / np.linalg.norm(m_dst, axis=1, keepdims=True)
        res = []
        for s in valid:
            t = s.t_over_d / np.linalg.norm(s.t_over_d)
            res.append(float(np.sum(np.einsum("nk,kl,nl->n", b_d, skew(t) @ s.R, b_s) ** 2)))
        if max(res) > EPIPOLAR_DISCRIMINATION * len(m):
            return valid[int(np.argmin(res))]
    return max(valid, key=lambda s: float(s.n @ n_ref))


class HomographyDecomposer:
    """:func:`decompose_homography` with the source points and ``n_ref`` fixed (the desired
    view while servoing): checked, normalised and made unit bearings once.

    ``HomographyDecomposer(m_src, n_ref)(H, m_dst)`` equals
    ``decompose_homography(H, m_src, m_dst, n_ref)``: the compiled twin
    (:func:`tfvs_cli.tensor._decomp_kernels.decompose`) when the kernels are on, else, and
    for every case the twin leaves to numpy (status 1), the numpy function.

    Parameters
    ----------
    m_src : array-like, shape (N, 3)
    n_ref : array-like, shape (3,), optional
        As for :func:`decompose_homography`.
    """

    def __init__(self, m_src, n_ref=None):
        self.m_src = _check_points("m_src", m_src, 1)
        n_ref = np.array([0.0, 0.0, 1.0]) if n_ref is None else np.asarray(n_ref, dtype=float)
        if n_ref.shape != (3,) or not np.linalg.norm(n_ref) > 0:
            raise ValueError("n_ref must be a non-zero vector of shape (3,)")
        self.n_ref = n_ref
        m = self.m_src / self.m_src[:, 2:3]
        self._m = np.ascontiguousarray(m)
        self._b = np.ascontiguousarray(m / np.linalg.norm(m, axis=1, keepdims=True))

    def __call__(self, H, m_dst, keep=None) -> HomographyDecomposition:
        """The decomposition of ``H`` (3, 3) from the destination points ``m_dst``; with
        ``keep`` (N,) bool, of the source points ``m_src[keep]`` and ``m_dst`` of as many
        rows (partial visibility)."""
        m_src, m, b = self.m_src, self._m, self._b
        if keep is not None:
            m_src, m, b = m_src[keep], np.ascontiguousarray(m[keep]), np.ascontiguousarray(b[keep])
        m_dst = np.ascontiguousarray(m_dst, dtype=float)
        if m_dst.shape == m.shape and np.shape(H) == (3, 3):
            out = _kernels.run(_decomp_kernels.decompose, np.ascontiguousarray(H, dtype=float),
                               m, b, m_dst, self.n_ref, PURE_ROTATION_GAP,
                               EPIPOLAR_DISCRIMINATION)
            if out is not None and out[3] == 0:
                return HomographyDecomposition(out[0], out[1], out[2])
        return decompose_homography(H, m_src, m_dst, self.n_ref)


def depth_ratio(H, m_src, m_dst) -> np.ndarray:
    """Depth ratios ``Z_dst / Z_src = m_dst^T H m_src / |m_dst|^2`` of points, (N,).

    Exact for points of the homography's plane (``Z_dst m_dst = Z_src H m_src``); the
    least-squares ratio along the ray of ``m_dst`` otherwise. Used by the 2.5 D law.
    """
    H = _check_H(H)
    m_src = np.atleast_2d(np.asarray(m_src, dtype=float))
    m_dst = np.atleast_2d(np.asarray(m_dst, dtype=float))
    return np.einsum("nk,kl,nl->n", m_dst, H, m_src) / np.sum(m_dst * m_dst, axis=1)


def widest_triangle(m) -> tuple[int, int, int]:
    """Indices of the three points spanning the largest triangle in the image, (i, j, k)."""
    m = _check_points("m", m, 3)
    x = m[:, :2] / m[:, 2:3]
    best, best_area = (0, 1, 2), -1.0
    n = len(x)
    for i in range(n):
        for j in range(i + 1, n):
            for k in range(j + 1, n):
                u, v = x[j] - x[i], x[k] - x[i]
                a = abs(u[0] * v[1] - u[1] * v[0])
                if a > best_area:
                    best, best_area = (i, j, k), a
    return best


#: Iterations of the alternating least squares of :func:`_rank1_offdiag` (at most).
RANK1_ITERATIONS = 200


def _rank1_offdiag(X: np.ndarray, iterations: int = RANK1_ITERATIONS, a0=None) -> np.ndarray:
    """Unit ``a`` (3,) with ``X[i, j] ~ a[i] e[j]`` for ``i != j`` (diagonal unknown),
    by alternating least squares from ``a0`` (default ``(1, 1, 1)``, the depth ratios at the
    goal; in a closed loop the previous frame's scales, which cut the iterations ~10x)."""
    W = 1.0 - np.eye(3)  # mask of the known entries
    a = np.ones(3) if a0 is None else np.abs(np.asarray(a0, dtype=float))
    a = a / np.linalg.norm(a)
    if a.shape == (3,) and X.shape == (3, 3):  # compiled twin: ~40 iterations per frame
        out = _kernels.run(_kernels.rank1_offdiag, np.ascontiguousarray(X, dtype=float), a,
                           int(iterations))
        if out is not None:
            return out
    for _ in range(iterations):
        e = (W * X).T @ a / (W.T @ (a * a))
        a_new = (W * X) @ e / (W @ (e * e))
        a_new /= np.linalg.norm(a_new)
        if a_new @ a < 0:
            a_new = -a_new
        done = np.linalg.norm(a_new - a) < 1e-14
        a = a_new
        if done:
            break
    return a


#: Weight of the prior in the scale refinement, in units of the residual level (smallest
#: eigenvalue of its 3 x 3 system): exact data have a zero residual and so no prior; under
#: noise the prior holds only what the parallax leaves free (10 to 1e4 measured alike).
VP_PRIOR = 100.0


def _refine_scales(B: np.ndarray, a: np.ndarray, a_ref: np.ndarray) -> np.ndarray:
    """One ridge step on the scales a of the virtual plane, ``sum_k (eps^T B_k a)^2``.

    With eps the smallest eigenvector for the lines ``B_k a`` of the start value, the new
    ``a = argmin a^T G a + rho |a - a_ref|^2``, ``G = C^T C`` (C has rows ``B_k^T eps``) and
    ``rho = VP_PRIOR * lambda_min(G)``: a ridge towards ``a_ref`` scaled by the residual.

    Why: near the goal the parallax falls below the noise, eps becomes arbitrary, and with
    eps at a reference point the scales ``(1, s, s)`` (and permutations) fit any data, so
    minimising the bilinear form (or iterating this step) slides to the rank-1 homography
    ``a = e_1``. One step keeps the components the data leave free at ``a_ref`` (the previous
    frame's scales, or those of the least-squares homography). Exact data give
    ``lambda_min = 0`` and the null vector (a null space of dimension > 1, e.g. a planar
    scene, is filled from ``a_ref``, exact in that case).
    """
    L = B @ a  # (K, 3): the lines q_k x diag(a) p_k, concurrent at eps
    eps = np.linalg.eigh(L.T @ L)[1][:, 0]
    C = np.einsum("j,kji->ki", eps, B)  # rows B_k^T eps
    w, V = np.linalg.eigh(C.T @ C)
    w = np.maximum(w, 0.0)
    rho = max(VP_PRIOR * w[0], 1e-14 * w[-1])
    a_new = V @ ((V.T @ a_ref) * rho / (w + rho))
    return a_new / np.linalg.norm(a_new)


@dataclass(frozen=True, eq=False)
class VirtualPlaneHomography:
    """Result of :func:`virtual_plane_homography`.

    Attributes
    ----------
    H : ndarray, shape (3, 3)
        Middle singular value 1, ``m_dst ~ H m_src`` on the plane of the reference points.
    scales : ndarray, shape (3,)
        The unit, positive ``a`` of ``H ~ M_dst diag(a) M_src^-1``: the depth ratios
        ``Z_dst / Z_src`` of the three reference points up to a common factor. Pass them back
        as ``scales0`` in the next frame to track the estimate.
    plane : tuple of 3 int
        The reference points.
    """

    H: np.ndarray
    scales: np.ndarray
    plane: tuple


def virtual_plane_homography(m_src, m_dst, plane=None, scales0=None) -> VirtualPlaneHomography:
    """Homography of the plane through three of the points, from all N >= 8 point pairs.

    The "virtual plane" of Malis & Chaumette (2000, IJCV 37(1)) for non-coplanar targets:
    three reference points define a real plane, so the result is a true Euclidean homography
    ``R + t n^T / d`` of that plane, unlike the least-squares fit of
    :func:`estimate_homography` (whose perspective terms absorb the depth relief of a
    non-coplanar scene).

    In the projective bases of the reference points, ``M_s = [m_s1 m_s2 m_s3]`` and ``M_d``
    likewise, every homography of their plane is ``H = M_d diag(a) M_s^-1``. Any other point
    k, with ``p = M_s^-1 m_src_k`` and ``q = M_d^-1 m_dst_k`` (scaled to unit norm), obeys
    plane + parallax: ``q``, ``diag(a) p`` and the epipole ``eps`` (in the basis) are
    collinear, ``det[q, diag(a) p, eps] = 0``. This is linear in the six products
    ``X_ij = a_i eps_j`` (i != j; the diagonal terms cancel):

        X12 p1 q3 - X13 p1 q2 - X21 p2 q3 + X23 p2 q1 + X31 p3 q2 - X32 p3 q1 = 0,

    so N - 3 >= 5 further points give X as a null vector, and ``a`` its rank-1 factor,
    refined by one ridge step on the bilinear form (:func:`_refine_scales`) towards a prior:
    ``scales0`` (the previous frame's scales) or else the scales of the least-squares
    homography. Noise-free data give the exact plane homography whatever the prior. Near the
    goal, where the parallax falls below the image noise, the data leave the scales partly
    free and the prior holds them: with ``scales0`` tracked from frame to frame, closed loops
    under 0.5-1 px noise stay stable (measured; without it they can diverge).

    Parameters
    ----------
    m_src, m_dst : array-like, shape (N, 3)
        Normalised homogeneous points, N >= 8.
    plane : tuple of 3 int, optional
        Indices of the reference points; default the widest triangle of ``m_src``
        (:func:`widest_triangle`).
    scales0 : array-like, shape (3,), optional
        Prior of the scales (e.g. the previous frame's ``scales``).

    Returns
    -------
    VirtualPlaneHomography

    Raises
    ------
    ValueError
        For N < 8, bad shapes, (nearly) collinear reference points, or data inconsistent
        with a plane + parallax model (scales of mixed sign).
    """
    m_src = _check_points("m_src", m_src, 8)
    m_dst = _check_points("m_dst", m_dst, 8)
    if m_src.shape != m_dst.shape:
        raise ValueError(f"m_src and m_dst differ in shape: {m_src.shape}, {m_dst.shape}")
    return VirtualPlaneEstimator(m_src, plane)(m_dst, scales0)


class VirtualPlaneEstimator:
    """:func:`virtual_plane_homography` with the source view fixed (the desired view while
    servoing): its checks, the projective basis of the reference points and the coordinates
    ``p`` of the other points in it are computed once.
    ``VirtualPlaneEstimator(m_src, plane)(m_dst, scales0)`` equals
    ``virtual_plane_homography(m_src, m_dst, plane, scales0)``.

    Parameters
    ----------
    m_src : array-like, shape (N, 3)
        Normalised homogeneous source points, N >= 8.
    plane : tuple of 3 int, optional
        Indices of the reference points; default the widest triangle of ``m_src``.
    """

    def __init__(self, m_src, plane=None):
        m_src = _check_points("m_src", m_src, 8)
        self.m_src = m_src = m_src / m_src[:, 2:3]
        n = self.n = len(m_src)
        plane = widest_triangle(m_src) if plane is None else tuple(int(i) for i in plane)
        if len(plane) != 3 or len(set(plane)) != 3 or not all(0 <= i < n for i in plane):
            raise ValueError(f"plane must be three distinct point indices in [0, {n}), got "
                             f"{plane}")
        self.plane = plane
        self.M_s = M_s = m_src[list(plane)].T
        _check_basis("m_src", M_s)
        self.rest = [k for k in range(n) if k not in plane]
        p = np.linalg.solve(M_s, m_src[self.rest].T).T
        self.p = p / np.linalg.norm(p, axis=1, keepdims=True)  # projective: equal weights
        self.M_s_inv = np.linalg.inv(M_s)
        self._plane_idx = np.array(plane, dtype=np.int64)  # for the compiled twin
        self._rest_idx = np.array(self.rest, dtype=np.int64)

    def __call__(self, m_dst, scales0=None, weights=None) -> VirtualPlaneHomography:
        """The homography of the plane from the destination points; see
        :func:`virtual_plane_homography`.

        ``weights`` (N,) in [0, 1], optional (partial visibility): the parallax equations of
        point k (its row of the linear system and its residual in the scale refinement) are
        multiplied by ``w_k``, the prior's DLT homography is weighted likewise
        (:func:`estimate_homography`), and points with ``w_k == 0`` are not read. The three
        reference points define the plane: they enter exactly, must all be visible (weight
        > 0, else :class:`~tfvs_cli.errors.Degenerate` naming them), and their weights are not
        used. At least :data:`VP_MIN_POINTS` (8) weights must be non-zero.
        """
        m_dst = np.asarray(m_dst, dtype=float)
        if weights is None and scales0 is not None and m_dst.shape == self.m_src.shape:
            a0 = np.asarray(scales0, dtype=float)
            out = None if a0.shape != (3,) else _kernels.run(
                _decomp_kernels.virtual_plane, np.ascontiguousarray(m_dst), self._plane_idx,
                self._rest_idx, self.p, self.M_s_inv, a0, RANK1_ITERATIONS, VP_PRIOR, BASIS_TOL)
            if out is not None and out[2] == 0:
                return VirtualPlaneHomography(out[0], out[1], self.plane)
        rest, p, row_w = self.rest, self.p, None
        if weights is not None:
            keep = check_weights(weights, self.n, VP_MIN_POINTS, "VirtualPlaneEstimator")
            w = np.asarray(weights, dtype=float)
            lost = [i for i in self.plane if not keep[i]]
            if lost:
                raise Degenerate(f"virtual-plane homography: reference point(s) {lost} of the "
                                 f"plane {self.plane} not visible")
            if m_dst.shape != self.m_src.shape:
                raise ValueError(f"m_src and m_dst differ in shape: {self.m_src.shape}, "
                                 f"{m_dst.shape}")
            sel = keep[rest]
            rest, p, row_w = [k for k, ok in zip(rest, sel, strict=True) if ok], p[sel], \
                w[rest][sel]
            m_dst = np.where(keep[:, None], m_dst, self.m_src)  # unread rows made finite
        m_dst = _check_points("m_dst", m_dst, 8)
        if m_dst.shape != self.m_src.shape:
            raise ValueError(f"m_src and m_dst differ in shape: {self.m_src.shape}, "
                             f"{m_dst.shape}")
        m_dst = m_dst / m_dst[:, 2:3]
        plane = self.plane
        M_d = m_dst[list(plane)].T
        _check_basis("m_dst", M_d)
        q = np.linalg.solve(M_d, m_dst[rest].T).T
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        # Start value: the rank-1 factor of the linear solution for X = a eps^T.
        # Columns: X12, X13, X21, X23, X31, X32.
        A = np.column_stack([p[:, 0] * q[:, 2], -p[:, 0] * q[:, 1], -p[:, 1] * q[:, 2],
                             p[:, 1] * q[:, 0], p[:, 2] * q[:, 1], -p[:, 2] * q[:, 0]])
        if row_w is not None:
            A *= row_w[:, None]
        x = np.linalg.svd(A)[2][-1]
        X = np.zeros((3, 3))
        X[0, 1], X[0, 2], X[1, 0], X[1, 2], X[2, 0], X[2, 1] = x
        a = _rank1_offdiag(X, a0=scales0)
        if not (np.all(a > 0) or np.all(a < 0)):
            a = np.ones(3)
        a = np.abs(a) / np.linalg.norm(a)
        # Prior of the refinement: the previous frame's scales, or those of the DLT homography.
        if scales0 is not None:
            a_ref = np.abs(np.asarray(scales0, dtype=float))
            if a_ref.shape != (3,) or not np.all(np.isfinite(a_ref)) \
                    or not np.linalg.norm(a_ref) > 0:
                raise ValueError(f"scales0 must be a finite non-zero 3-vector, got {scales0!r}")
        else:
            H_dlt = estimate_homography(self.m_src, m_dst) if weights is None else \
                estimate_homography(self.m_src, m_dst, weights)
            a_ref = np.abs(np.diag(np.linalg.solve(M_d, H_dlt @ self.M_s)))
            if not np.linalg.norm(a_ref) > 0:
                a_ref = np.ones(3)
        a_ref = a_ref / np.linalg.norm(a_ref)
        # B_k[:, i] = p_k[i] (q_k x e_i), so that B_k a = q_k x diag(a) p_k
        z = np.zeros(len(q))
        qxe = np.stack([np.column_stack([z, q[:, 2], -q[:, 1]]),  # q x e_0
                        np.column_stack([-q[:, 2], z, q[:, 0]]),  # q x e_1
                        np.column_stack([q[:, 1], -q[:, 0], z])], axis=1)  # q x e_2
        B = p[:, None, :] * qxe.transpose(0, 2, 1)
        if row_w is not None:
            B *= row_w[:, None, None]
        a = _refine_scales(B, a, a_ref)
        if a.sum() < 0:
            a = -a
        if not np.all(a > 0):
            raise Degenerate("virtual-plane homography: the depth ratios of the reference "
                             "points have mixed signs (data inconsistent with a rigid scene)")
        H = M_d @ np.diag(a) @ self.M_s_inv
        return VirtualPlaneHomography(H / np.linalg.svd(H, compute_uv=False)[1], a, plane)


def _check_basis(name: str, M: np.ndarray) -> None:
    s = np.linalg.svd(M, compute_uv=False)
    if s[-1] <= BASIS_TOL * s[0]:
        raise Degenerate(f"the three reference points are (nearly) collinear in {name}")


def estimate_homography_virtual_plane(m_src, m_dst, plane=None) -> np.ndarray:
    """The H of :func:`virtual_plane_homography` (no tracking), shape (3, 3)."""
    return virtual_plane_homography(m_src, m_dst, plane).H
