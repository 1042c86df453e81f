"""Relative pose of F_i in F_d from two views: T_i of (12)-(13), appendix A.

With the first view F_i and the second and third views both F_d, (13) gives
``T_i(j) = [x_j]x`` with ``x_j = d_t_i x d_R_i(:, j)`` (62), i.e. ``X = [x_1 x_2 x_3]`` is the
essential matrix ``[d_t_i]x d_R_i``, and each point pair gives the single equation (65)
``m_d^T X m_i = 0``. X is estimated from (65) with Hartley normalisation, projected onto the
essential manifold, and decomposed into the four (R, t) candidates (Hartley & Zisserman 2003,
section 9.6); the one with most points in front of both cameras (an integer count) wins.

When ^dt_i is (nearly) zero, T_i vanishes (section 6.2.2) and ^dR_i comes from the infinite
homography ``m_d ~ d_R_i m_i`` instead: the rotation-only homography fitted to the bearings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import skew, so3_exp
from tfvs_cli.tensor.trifocal import _check_points, hartley_normalization

#: RMS angular residual (rad) of the rotation-only fit below which the two views are taken as
#: a pure rotation: about 1.6 px at f = 800 px.
PURE_ROTATION_THRESHOLD = 2e-3


@dataclass(frozen=True, eq=False)
class RelativePose:
    """Result of :func:`relative_pose_from_views`.

    Attributes
    ----------
    d_R_i : ndarray, shape (3, 3)
    d_t_i : ndarray, shape (3,)
        Unit direction of ^dt_i, or zeros in the pure-rotation case.
    case : str
        ``"general"`` (essential route) or ``"pure_rotation"`` (homography route).
    parallax : float
        RMS angle (rad) between the bearings of F_d and the rotated bearings of F_i under the
        best rotation-only fit: ~0 for a pure rotation, large for a clear translation.
    n_in_front : int
        Points in front of both cameras for the chosen candidate (general case).
    n_in_front_runner_up : int
        The same count for the best other candidate: a clear decision has a large gap.
    T_i : ndarray, shape (3, 3, 3)
        The estimated tensor of (12)-(13), unit Frobenius norm (zeros for pure rotation).
    """

    d_R_i: np.ndarray
    d_t_i: np.ndarray
    case: str
    parallax: float
    n_in_front: int
    n_in_front_runner_up: int
    T_i: np.ndarray


def rotation_from_bearings(m_i, m_d) -> tuple[np.ndarray, float]:
    """Rotation-only (infinite) homography ``m_d ~ d_R_i m_i`` fitted to unit bearings.

    Least squares over rotations (Kabsch/SVD) of ``sum |b_d - R b_i|^2``.

    Returns
    -------
    d_R_i : ndarray, shape (3, 3)
    parallax : float
        RMS angular residual, rad.
    """
    b_i = m_i / np.linalg.norm(m_i, axis=1, keepdims=True)
    b_d = m_d / np.linalg.norm(m_d, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(b_d.T @ b_i)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    b_r = b_i @ R.T
    # atan2 keeps small angles accurate (arccos loses half the digits near 0)
    ang = np.arctan2(np.linalg.norm(np.cross(b_r, b_d), axis=1), np.sum(b_r * b_d, axis=1))
    return R, float(np.sqrt(np.mean(ang**2)))


def essential_from_views(m_i, m_d) -> np.ndarray:
    """Essential matrix ``X = [d_t_i]x d_R_i`` from (65), on the essential manifold.

    Parameters
    ----------
    m_i, m_d : ndarray, shape (N, 3), N >= 8

    Returns
    -------
    E : ndarray, shape (3, 3)
        Unit Frobenius norm, singular values (s, s, 0).
    """
    xi, Hi = hartley_normalization(m_i)
    xd, Hd = hartley_normalization(m_d)
    # Row of (65): [m_i(1) m_d^T, m_i(2) m_d^T, m_i(3) m_d^T] [x_1; x_2; x_3] = 0
    A = (xi[:, :, None] * xd[:, None, :]).reshape(len(xi), 9)
    # full V only when A has fewer rows than columns (its null space is then in V)
    _, sv, Vt = np.linalg.svd(A, full_matrices=len(A) < 9)
    sv = np.concatenate([sv, np.zeros(9 - len(sv))])
    if sv[-2] <= 1e-9 * sv[0]:
        raise Degenerate(
            "rank-deficient two-view system (65): the points are coplanar or the views are "
            "related by a homography; cannot recover ^dR_i, ^dt_i from T_i"
        )
    X_hat = Vt[-1].reshape(3, 3).T  # columns x_j
    E = Hd.T @ X_hat @ Hi
    U, s, Vt = np.linalg.svd(E)
    E = U @ np.diag([1.0, 1.0, 0.0]) @ Vt
    return E / np.linalg.norm(E)


def _count_in_front(R, t, m_i, m_d) -> int:
    return _counts_in_front(R, t, m_i, m_d)[0]


def _counts_in_front(R, t, m_i, m_d) -> tuple[int, int]:
    """Cheirality counts of (R, t) and (R, -t): the depths of -t are exactly those of t
    negated, so one solve gives both."""
    # Solve lambda_d m_d = lambda_i R m_i + t for the depths by least squares per point.
    a = m_i @ R.T
    # [m_d, -a] [lambda_d; lambda_i] = t
    mm = np.sum(m_d * m_d, axis=1)
    aa = np.sum(a * a, axis=1)
    ma = np.sum(m_d * a, axis=1)
    mt = m_d @ t
    at = a @ t
    det = mm * aa - ma * ma
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_d = (aa * mt - ma * at) / det
        lam_i = (ma * mt - mm * at) / det
    return (int(np.count_nonzero((lam_d > 0) & (lam_i > 0))),
            int(np.count_nonzero((lam_d < 0) & (lam_i < 0))))


def decompose_essential(E, m_i, m_d) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The (R, t) of the four candidates with most points in front of both cameras.

    Returns
    -------
    R, t : ndarray, shape (3, 3), (3,)
        ``X_d = R X_i + t``, |t| = 1.
    n_best, n_runner_up : int
        Cheirality counts of the chosen and the next best candidates.
    """
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    cands = []
    t = U[:, 2]
    for R in (U @ W @ Vt, U @ W.T @ Vt):
        n_plus, n_minus = _counts_in_front(R, t, m_i, m_d)
        cands += [(n_plus, R, t), (n_minus, R, -t)]
    cands.sort(key=lambda c: -c[0])
    n, R, t = cands[0]
    return R, t / np.linalg.norm(t), n, cands[1][0]


def sampson_residuals(R, t, m_i, m_d) -> np.ndarray:
    """Sampson distances of the epipolar constraint ``m_d^T [t]x R m_i = 0`` (N,)."""
    E = skew(t) @ R
    Em = m_i @ E.T
    Etm = m_d @ E
    num = np.sum(m_d * Em, axis=1)
    den = np.sqrt(Em[:, 0] ** 2 + Em[:, 1] ** 2 + Etm[:, 0] ** 2 + Etm[:, 1] ** 2)
    return num / den


def refine_relative_pose(R, t, m_i, m_d, *, iterations: int = 20):
    """Levenberg-Marquardt on the Sampson error over (R, unit t): 5 degrees of freedom.

    Hartley & Zisserman (2003) section 11.4.3: the first-order geometric error of the
    epipolar constraint, from the linear (8-point) estimate as the starting point.

    Returns
    -------
    R, t : ndarray, shape (3, 3), (3,)
    """
    def params_to_pose(p, R0, t0, B):
        t_new = t0 + B @ p[3:]
        return so3_exp(p[:3]) @ R0, t_new / np.linalg.norm(t_new)

    lam = 1e-3
    r = sampson_residuals(R, t, m_i, m_d)
    cost = r @ r
    h = 1e-7
    for _ in range(iterations):
        B = np.linalg.svd(t[None, :])[2][1:].T  # (3, 2) tangent basis at t
        J = np.empty((len(r), 5))
        for k in range(5):
            dp = np.zeros(5)
            dp[k] = h
            Rp, tp = params_to_pose(dp, R, t, B)
            Rm, tm = params_to_pose(-dp, R, t, B)
            J[:, k] = (sampson_residuals(Rp, tp, m_i, m_d)
                       - sampson_residuals(Rm, tm, m_i, m_d)) / (2 * h)
        g = J.T @ r
        H = J.T @ J
        while True:
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -g)
            R_new, t_new = params_to_pose(step, R, t, B)
            r_new = sampson_residuals(R_new, t_new, m_i, m_d)
            if r_new @ r_new < cost:
                R, t, r, cost, lam = R_new, t_new, r_new, r_new @ r_new, lam / 10
                break
            lam *= 10
            if lam > 1e8:
                return R, t
        if np.linalg.norm(step) < 1e-12:
            break
    return R, t


def relative_pose_from_views(
    m_i, m_d, *, pure_rotation_threshold: float = PURE_ROTATION_THRESHOLD,
    refine: bool = False,
) -> RelativePose:
    """^dR_i and the unit ^d t_i from the initial and desired views (Algorithm 1, steps 1-2).

    Parameters
    ----------
    m_i, m_d : array-like, shape (N, 3), N >= 8
        Normalised homogeneous points of the same scene points in F_i and F_d.
    pure_rotation_threshold : float
        Parallax (rad, RMS) below which the homography route is used (section 6.2.2).
    refine : bool
        Refine the linear estimate by Levenberg-Marquardt on the Sampson error
        (:func:`refine_relative_pose`); the paper's Algorithm 1 uses the linear one.

    Returns
    -------
    RelativePose

    Raises
    ------
    ValueError
        For fewer than 8 points, mismatched shapes, non-finite values, or a degenerate
        configuration (coplanar points with translation, no candidate in front).
    """
    m_i = _check_points("m_i", m_i, 8)
    m_d = _check_points("m_d", m_d, 8)
    if m_i.shape != m_d.shape:
        raise ValueError(f"m_i and m_d differ in shape: {m_i.shape}, {m_d.shape}")
    m_i = m_i / m_i[:, 2:3]
    m_d = m_d / m_d[:, 2:3]
    R_rot, parallax = rotation_from_bearings(m_i, m_d)
    if parallax < pure_rotation_threshold:
        return RelativePose(R_rot, np.zeros(3), "pure_rotation", parallax, len(m_i), 0,
                            np.zeros((3, 3, 3)))
    E = essential_from_views(m_i, m_d)
    R, t, n, n2 = decompose_essential(E, m_i, m_d)
    if n == 0:
        raise Degenerate("no essential-matrix candidate puts the points in front of both views")
    if refine:
        R, t = refine_relative_pose(R, t, m_i, m_d)
        E = skew(t) @ R
        E = E / np.linalg.norm(E)
        n = _count_in_front(R, t, m_i, m_d)
    T_i = skew(E.T)  # T_i(j) = [x_j]x, x_j = E(:, j), eq. (61)-(62)
    return RelativePose(R, t, "general", parallax, n, n2, T_i / np.linalg.norm(T_i))
