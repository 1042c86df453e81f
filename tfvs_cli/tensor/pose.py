"""Explicit pose from a trifocal tensor (Method 3 of section 6.1) and from known 3-D points.

:func:`pose_from_tensor` is the "SVD-based pose extraction" that the paper's method avoids
(section 2.2): from the tensor T among (F*, F_c, F_d) of (3), in calibrated coordinates,

1. the epipoles ``e'`` (centre of F* seen in F_c) and ``e''`` (seen in F_d) are the common
   perpendiculars of the left and right null vectors of the slices T_(j), each found by SVD
   (Hartley & Zisserman 2003, section 15.1);
2. the essential matrix between F* and F_c is ``E = [e']x [T_(1) e'', T_(2) e'', T_(3) e'']``
   (H&Z 2003, section 15.1, with calibrated cameras), decomposed into the four
   (R, t) candidates with the integer cheirality count of ``twoview.decompose_essential``
   (H&Z 2003, section 9.6): this gives ^cR_*;
3. with ^cR_* and the designed ^dR_*, ^dt_* (Algorithm 1), (1) is linear in the unknown
   scale lambda of T and in ``lambda c_t_s``: a 27 x 4 least-squares fit gives ^ct_* in the
   units of ``d_t_s`` (the unknown metric scale d* remains; the controller uses d̂*).

:class:`TensorPoseEstimator` is the same with the designed pose and F*'s points fixed and a
compiled twin (the tensor-pose controller's path).

:func:`pose_from_points` is the pose estimator of the ``pbvs`` baseline with an estimated
pose: linear DLT resection of [R | t] from 2-D/3-D correspondences (H&Z 2003, section 7.1)
with the 3-D points ``Z_d m_d`` of the desired view, projected onto SE(3), then refined by
Gauss-Newton on the normalised reprojection error. :class:`PointPoseEstimator` is the same
with the 3-D points checked once and a compiled twin. Not ``cv2.solvePnP(SOLVEPNP_SQPNP)``:
OpenCV is not allowed in the maths layers (docs/architecture.md), and SQPnP minimises an
object-space error, so under image noise its pose is not the Gauss-Newton fixed point of the
reprojection error that this baseline has always used (the law's output would change far
beyond rounding). ``benchmarks/bench.py`` times both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import _EPS_SMALL_ANGLE, project_to_so3, skew, so3_exp
from tfvs_cli.tensor import _decomp_kernels, _kernels
from tfvs_cli.tensor.homography import weighted_hartley
from tfvs_cli.tensor.trifocal import _check_points, check_weights, hartley_normalization
from tfvs_cli.tensor.twoview import decompose_essential

#: Smallest admissible ratio s[1] / s[0] of the 3 x 3 systems that give the epipoles.
EPIPOLE_RANK_TOL = 1e-9

#: Ratio s2 / s1 of a tensor slice below which it counts as rank 1.
SLICE_RANK_TOL = 1e-6

#: Fewest points of :func:`pose_from_points`: its linear DLT start has 12 unknowns up to
#: scale (11) and two rows per point, so 6 points (Gauss-Newton alone would need 3).
RESECTION_MIN_POINTS = 6


@dataclass(frozen=True, eq=False)
class TensorPose:
    """Pose of F* in F_c read off a trifocal tensor by :func:`pose_from_tensor`.

    Attributes
    ----------
    c_R_s : ndarray, shape (3, 3)
    c_t_s : ndarray, shape (3,)
        In the units of the ``d_t_s`` passed in (metres times 1/d* for a unit ``d_t_s``).
    c_R_d, c_t_d : ndarray, shape (3, 3), (3,)
        Pose of F_d in F_c from ``c_R_s``, ``c_t_s`` and the designed ``d_R_s``, ``d_t_s``,
        same units.
    e_c, e_d : ndarray, shape (3,)
        Unit epipoles (centre of F*) in F_c and F_d, step 1; defined up to sign.
    n_in_front, n_in_front_runner_up : int
        Cheirality counts of the chosen and the next best essential candidates.
    """

    c_R_s: np.ndarray
    c_t_s: np.ndarray
    c_R_d: np.ndarray
    c_t_d: np.ndarray
    e_c: np.ndarray
    e_d: np.ndarray
    n_in_front: int
    n_in_front_runner_up: int


def _common_perpendicular(vectors: np.ndarray, what: str) -> np.ndarray:
    # The unit vector orthogonal to the rows of `vectors` (3, 3), by SVD.
    _, s, Vt = np.linalg.svd(vectors)
    if s[1] <= EPIPOLE_RANK_TOL * s[0]:
        raise Degenerate(
            f"the {what} is undefined: the null vectors of the tensor slices are (nearly) "
            "parallel (F_c or F_d coincides with F*, or the tensor is degenerate)"
        )
    return Vt[-1]


def tensor_epipoles(T) -> tuple[np.ndarray, np.ndarray]:
    """Epipoles of the first camera centre in the second and third views of T.

    ``e'`` is orthogonal to the left null vectors ``u_j`` (``u_j^T T_(j) = 0``), ``e''`` to
    the right null vectors ``v_j`` (``T_(j) v_j = 0``), H&Z 2003 section 15.1. For (1)
    these are ``c_t_s`` and ``d_t_s`` up to scale and sign.

    Parameters
    ----------
    T : array-like, shape (3, 3, 3)

    Returns
    -------
    e_c, e_d : ndarray, shape (3,)
        Unit vectors.
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (3, 3, 3) or not np.all(np.isfinite(T)):
        raise ValueError(f"T must be a finite (3, 3, 3) tensor, got shape {T.shape}")
    U, S, Vt = np.linalg.svd(T)  # batched over the three slices
    if np.all(S[:, 1] <= SLICE_RANK_TOL * S[:, 0]):
        # T_(j) = c_R_s(:,j) d_t_s^T when c_t_s = 0: the left null vectors carry no epipole
        raise Degenerate("the epipole in the second view (F_c) is undefined: every tensor "
                         "slice has rank 1 (F_c coincides with F*)")
    left = U[:, :, -1]  # (3, 3): u_j as rows
    right = Vt[:, -1, :]  # v_j as rows
    return (_common_perpendicular(left, "epipole in the second view (F_c)"),
            _common_perpendicular(right, "epipole in the third view (F_d)"))


def pose_from_tensor(T, d_R_s, d_t_s, m_s, m_c) -> TensorPose:
    """^cR_* and the scaled ^ct_* from the tensor among (F*, F_c, F_d) (Method 3).

    See the module docstring for the three steps. The sign and scale of T are arbitrary.

    Parameters
    ----------
    T : array-like, shape (3, 3, 3)
        Estimated tensor of (3), view order (F*, F_c, F_d).
    d_R_s, d_t_s : array-like, shape (3, 3), (3,)
        Designed pose of F* in F_d (Algorithm 1); ``d_t_s`` sets the unit of the result.
    m_s, m_c : array-like, shape (N, 3)
        Points of F* and F_c, used for the cheirality test of step 2.

    Returns
    -------
    TensorPose

    Raises
    ------
    ValueError
        For bad shapes, undefined epipoles (F_c at F*), a vanishing essential matrix or a
        tensor that is not consistent with any pose (zero scale in step 3).
    """
    T = np.asarray(T, dtype=float)
    d_R_s = np.asarray(d_R_s, dtype=float)
    d_t_s = np.asarray(d_t_s, dtype=float)
    m_s = _check_points("m_s", m_s, 1)
    m_c = _check_points("m_c", m_c, 1)
    if m_s.shape != m_c.shape:
        raise ValueError(f"m_s and m_c differ in shape: {m_s.shape}, {m_c.shape}")
    if d_R_s.shape != (3, 3) or d_t_s.shape != (3,):
        raise ValueError("d_R_s must have shape (3, 3) and d_t_s shape (3,)")
    e_c, e_d = tensor_epipoles(T)
    # E = [e']x [T_1 e'', T_2 e'', T_3 e''] ~ [c_t_s]x c_R_s (calibrated F_21 of H&Z 15.1).
    E = skew(e_c) @ (T @ e_d).T
    norm = np.linalg.norm(E)
    if not norm > 1e-12 * np.linalg.norm(T):
        raise Degenerate("the essential matrix between F* and F_c vanishes (no baseline)")
    c_R_s, _, n_best, n_runner = decompose_essential(E / norm, m_s / m_s[:, 2:3],
                                                     m_c / m_c[:, 2:3])
    # (1): T_(j) = lam c_R_s(:,j) d_t_s^T - (lam c_t_s) d_R_s(:,j)^T, linear in (lam, lam c_t_s)
    A = np.empty((27, 4))
    A[:, 0] = (c_R_s.T[:, :, None] * d_t_s[None, None, :]).ravel()
    for k in range(3):
        ek = np.zeros(3)
        ek[k] = 1.0
        A[:, 1 + k] = -(ek[None, :, None] * d_R_s.T[:, None, :]).ravel()
    x, *_ = np.linalg.lstsq(A, T.ravel(), rcond=None)
    lam = x[0]
    if not abs(lam) > 1e-12 * np.linalg.norm(T):
        raise Degenerate("the tensor has no component along the rotation part of (1)")
    c_t_s = x[1:] / lam
    c_R_d = c_R_s @ d_R_s.T
    c_t_d = c_t_s - c_R_d @ d_t_s
    return TensorPose(c_R_s, c_t_s, c_R_d, c_t_d, e_c, e_d, n_best, n_runner)


class TensorPoseEstimator:
    """:func:`pose_from_tensor` with the designed pose and the points of F* fixed (the
    tensor-pose baseline), checked and normalised once.

    ``TensorPoseEstimator(d_R_s, d_t_s, m_s)(T, m_c)`` equals
    ``pose_from_tensor(T, d_R_s, d_t_s, m_s, m_c)``: the compiled twin
    (:func:`tfvs_cli.tensor._decomp_kernels.tensor_pose`) when the kernels are on, else, and
    for every case the twin leaves to numpy (status 1: bad input, a rank test or a
    cheirality decision within its margin), the numpy function. The twin's epipoles
    ``e_c``, ``e_d`` may have the other sign (both are defined up to sign); every other
    field agrees to rounding.

    Parameters
    ----------
    d_R_s, d_t_s : array-like, shape (3, 3), (3,)
        Designed pose of F* in F_d.
    m_s : array-like, shape (N, 3)
        Points of F*.
    """

    def __init__(self, d_R_s, d_t_s, m_s):
        self.d_R_s = np.ascontiguousarray(d_R_s, dtype=float)
        self.d_t_s = np.ascontiguousarray(d_t_s, dtype=float)
        if self.d_R_s.shape != (3, 3) or self.d_t_s.shape != (3,):
            raise ValueError("d_R_s must have shape (3, 3) and d_t_s shape (3,)")
        self.m_s = _check_points("m_s", m_s, 1)
        self._m_s = np.ascontiguousarray(self.m_s / self.m_s[:, 2:3])

    def __call__(self, T, m_c, keep=None) -> TensorPose:
        """The pose from the tensor ``T`` (3, 3, 3) and the current points ``m_c``; with
        ``keep`` (N,) bool, of the points ``m_s[keep]`` and ``m_c`` of as many rows."""
        m_s, m_s1 = self.m_s, self._m_s
        if keep is not None:
            m_s, m_s1 = m_s[keep], np.ascontiguousarray(m_s1[keep])
        T_arr = np.ascontiguousarray(T, dtype=float)
        m_arr = np.ascontiguousarray(m_c, dtype=float)
        if T_arr.shape == (3, 3, 3) and m_arr.shape == m_s1.shape:
            out = _kernels.run(_decomp_kernels.tensor_pose, T_arr, self.d_R_s, self.d_t_s,
                               m_s1, m_arr, SLICE_RANK_TOL, EPIPOLE_RANK_TOL)
            if out is not None and out[7] == 0:
                c_R_s, c_R_d, c_t_s, c_t_d, e_c, e_d, counts, _ = out
                return TensorPose(c_R_s, c_t_s, c_R_d, c_t_d, e_c, e_d, int(counts[0]),
                                  int(counts[1]))
        return pose_from_tensor(T, self.d_R_s, self.d_t_s, m_s, m_c)


def _reprojection(R, t, X, x):
    Xc = X @ R.T + t
    return (Xc[:, :2] / Xc[:, 2:3] - x).ravel(), Xc


def pose_from_points(X, m, *, iterations: int = 10,
                     weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``c_R_o``, ``c_t_o`` of a camera seeing known 3-D points ``X_o`` at ``m``.

    Linear DLT resection (H&Z 2003, section 7.1) on centred, scaled 3-D points and
    Hartley-normalised image points; the 3 x 3 part is projected onto SO(3) (sign fixed by
    det > 0), the translation rescaled accordingly, and the pose refined by ``iterations``
    Gauss-Newton steps on the reprojection error in normalised coordinates.

    Parameters
    ----------
    X : array-like, shape (N, 3)
        Points in the object frame, m; N >= 6, not coplanar.
    m : array-like, shape (N, 3)
        Their normalised homogeneous images.
    iterations : int
    weights : array-like, shape (N,), optional
        Partial visibility: per-point weights in [0, 1]. The two DLT rows and the two
        reprojection residuals of point i are multiplied by ``w_i`` (Gauss-Newton then
        minimises ``sum_i w_i^2 |r_i|^2``); points with ``w_i == 0`` take no part (their rows
        of ``m`` are not read, may be NaN), the normalisations of the DLT start use
        ``w_i^2``-weighted statistics, so 0/1 weights give the pose of the subset. At least
        :data:`RESECTION_MIN_POINTS` (6) weights must be non-zero. None: all points, weight 1.

    Returns
    -------
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
        Same unit as X.

    Raises
    ------
    ValueError
        For N < 6 (or fewer than 6 non-zero weights: the message names the count and the
        minimum), bad shapes, coplanar/degenerate points, or a pose with points behind the
        camera (of the points with a non-zero weight).
    """
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3 or len(X) < 6 or not np.all(np.isfinite(X)):
        raise ValueError(f"X must be a finite (N, 3) array with N >= 6, got shape {X.shape}")
    row_w = None
    if weights is not None:
        keep = check_weights(weights, len(X), RESECTION_MIN_POINTS, "pose_from_points")
        w = np.asarray(weights, dtype=float)
        m = np.asarray(m, dtype=float)
        if m.shape != X.shape:
            raise ValueError(f"X and m differ in shape: {X.shape}, {m.shape}")
        X, m, row_w = X[keep], m[keep], np.repeat(w[keep], 2)
    m = _check_points("m", m, RESECTION_MIN_POINTS)
    if len(m) != len(X):
        raise ValueError(f"X and m differ in length: {len(X)}, {len(m)}")
    if row_w is None:
        c = X.mean(axis=0)
        s = np.sqrt(((X - c) ** 2).sum(axis=1).mean() / 3.0)
    else:  # w^2-weighted, as the rows enter the normal equations (weighted_hartley)
        w2 = row_w[0::2] ** 2
        c = (w2 @ X) / w2.sum()
        s = np.sqrt((w2 @ ((X - c) ** 2).sum(axis=1)) / w2.sum() / 3.0)
    if not s > 0:
        raise Degenerate("all 3-D points coincide")
    Xn = (X - c) / s
    xn, Hm = hartley_normalization(m) if row_w is None else weighted_hartley(m, w2)
    n = len(X)
    Xh = np.column_stack([Xn, np.ones(n)])
    # Rows of [x]x P X = 0 (first two), p = vec(P) row-major.
    A = np.zeros((2 * n, 12))
    A[0::2, 4:8] = -Xh
    A[0::2, 8:12] = xn[:, 1:2] * Xh
    A[1::2, 0:4] = Xh
    A[1::2, 8:12] = -xn[:, 0:1] * Xh
    if row_w is not None:
        A *= row_w[:, None]
    _, sv, Vt = np.linalg.svd(A)
    if sv[-2] <= 1e-9 * sv[0]:
        raise Degenerate("rank-deficient resection: the 3-D points are coplanar or degenerate")
    P = np.linalg.solve(Hm, Vt[-1].reshape(3, 4))
    M = P[:, :3]
    if np.linalg.det(M) < 0:
        P, M = -P, -M
    U, S, Vt3 = np.linalg.svd(M)
    R = U @ Vt3
    t = P[:, 3] / S.mean()
    # Undo the 3-D normalisation: R Xn + t = R (X - c) / s + t  ->  (R X + s t - R c) / s
    t = s * t - R @ c
    x = m[:, :2] / m[:, 2:3]
    for _ in range(iterations):
        r, Xc = _reprojection(R, t, X, x)
        Z = Xc[:, 2]
        Jp = np.zeros((n, 2, 3))
        Jp[:, 0, 0] = 1.0 / Z
        Jp[:, 1, 1] = 1.0 / Z
        Jp[:, 0, 2] = -Xc[:, 0] / Z**2
        Jp[:, 1, 2] = -Xc[:, 1] / Z**2
        # X_c' = exp([dth]x) X_c + dt  ->  dX_c = dt - [X_c]x dth
        J = np.concatenate([Jp, -Jp @ skew(Xc)], axis=2).reshape(2 * n, 6)
        if row_w is not None:
            J, r = J * row_w[:, None], r * row_w
        delta, *_ = np.linalg.lstsq(J, -r, rcond=None)
        dR = so3_exp(delta[3:])
        R, t = project_to_so3(dR @ R), dR @ t + delta[:3]
        if np.linalg.norm(delta) < 1e-15:
            break
    if np.any((X @ R.T + t)[:, 2] <= 0):
        raise Degenerate("the resected pose puts points behind the camera")
    return R, t


class PointPoseEstimator:
    """:func:`pose_from_points` with the 3-D points fixed, checked once (the pbvs baseline).

    ``PointPoseEstimator(X)(m)`` equals ``pose_from_points(X, m)``: the compiled twin
    (:func:`tfvs_cli.tensor._kernels.resection`) when the kernels are on, the numpy function
    otherwise and for every case the twin does not handle (bad input, degenerate points,
    points behind the camera: the numpy function raises). With ``weights`` (partial
    visibility) it always runs the numpy function: the twin has no weights.

    Parameters
    ----------
    X : array-like, shape (N, 3)
        Points in the object frame, m; N >= 6, not coplanar.
    iterations : int
        Gauss-Newton iterations.
    """

    def __init__(self, X, *, iterations: int = 10):
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != 3 or len(X) < 6 or not np.all(np.isfinite(X)):
            raise ValueError(f"X must be a finite (N, 3) array with N >= 6, got shape {X.shape}")
        self.X = np.ascontiguousarray(X)
        self.iterations = int(iterations)

    def __call__(self, m, weights=None) -> tuple[np.ndarray, np.ndarray]:
        """``(c_R_o, c_t_o)`` from the images ``m`` (N, 3), optional ``weights`` (N,)."""
        if weights is not None:
            return pose_from_points(self.X, m, iterations=self.iterations, weights=weights)
        m_arr = np.ascontiguousarray(m, dtype=float)
        if m_arr.shape == self.X.shape:
            out = _kernels.run(_kernels.resection, self.X, m_arr, self.iterations,
                               _EPS_SMALL_ANGLE)
            if out is not None and out[2] == 0:
                return out[0], out[1]
        return pose_from_points(self.X, m, iterations=self.iterations)
