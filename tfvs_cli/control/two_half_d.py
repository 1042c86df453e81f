"""Method 4 of section 6.1: 2 1/2 D visual servoing (Malis & Chaumette 2000; Malis, Chaumette
& Boudet 1999).

Features: one image point ``(x, y)``, the log of its depth ratio ``rho = Z / Z*``, and θu of
the rotation ``d_R_c``, with ``c_R_d`` and ``rho`` from the homography between the desired
and current views (no 3-D model):

    e = (x - x*, y - y*, log rho, θu(d_R_c)),      de/dt = L (v, w),

    L = [[L_v, L_vw], [0, L_w]],   L_v = (1 / (rho Z*)) [[-1, 0, x], [0, -1, y], [0, 0, -1]],
    L_vw = [[x y, -(1 + x^2), y], [1 + y^2, -x y, -x], [-y, x, 0]],   L_w θu = θu

(Malis & Chaumette 2000; rows 1-2 of L_v, L_vw are the point interaction
matrix, row 3 is ``d/dt log Z = -v_z / Z - y w_x + x w_y``). The law ``(v, w) = -k L_hat^-1 e``
with the upper-triangular inverse is

    w = -k θu,     v = -rho d_hat L_v'^-1 (k e_v + L_vw w),    L_v' = rho Z* L_v,

where ``d_hat`` approximates the depth Z* of the point at the desired pose.
"""

from __future__ import annotations

import math

import numpy as np

from tfvs_cli.control._common import positive
from tfvs_cli.control.base import (
    ControlOutput,
    Diagnostics,
    Observation,
    Task,
    lean_twin,
    visible_points,
)
from tfvs_cli.control.homography import HomographyEstimator
from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import _EPS_SMALL_ANGLE, so3_log
from tfvs_cli.tensor import _decomp_kernels, _kernels
from tfvs_cli.tensor.homography import (
    BASIS_TOL,
    EPIPOLAR_DISCRIMINATION,
    PURE_ROTATION_GAP,
    RANK1_ITERATIONS,
    VP_PRIOR,
    HomographyDecomposer,
    HomographyDecomposition,
    depth_ratio,
)

#: Smallest sine of the angle between ``m_c`` and ``c_R_d m_d`` (the parallax of the point) for
#: which :func:`point_depth_ratio` triangulates; below it the two depths are not determined.
#: Noise-free, the triangulated ratio has a relative error ~1e-16 / sine.
PARALLAX_TOL = 1e-6


def point_depth_ratio(H, sol: HomographyDecomposition, m_d, m_c) -> float:
    """Depth ratio ``rho = Z_c / Z_d`` of one point seen at ``m_d`` (desired) and ``m_c``.

    The decomposition ``H = c_R_d + (c_t_d / d) n^T`` (``sol.R = c_R_d``,
    ``sol.t_over_d = c_t_d / d``, desired view as source) holds for the plane's distance d,
    and any point, on the plane or not, satisfies ``Z_c m_c = Z_d c_R_d m_d + c_t_d``, i.e.

        (Z_c / d) m_c - (Z_d / d) c_R_d m_d = c_t_d / d,

    three equations in the two unknowns ``Z_c / d`` and ``Z_d / d``, solved by least
    squares: ``rho`` is their ratio (d cancels). The plane formula
    ``m_c^T H m_d / |m_c|^2`` (:func:`~tfvs_cli.tensor.homography.depth_ratio`) is exact only
    on the plane: for a point 0.125 m behind a plane 0.5 m away, seen from twice as far, it
    gives 2.23 instead of 1.98 (tests/test_controllers.py).

    Fallback to the plane formula when the unknowns are not determined: no parallax
    (``m_c`` parallel to ``c_R_d m_d``, sine below :data:`PARALLAX_TOL`: pure rotation, the
    goal itself, or a translation along the point's ray), or a non-positive solution (no
    translation, or data inconsistent with the decomposition). Under image noise the
    triangulated ratio degrades as noise / parallax, i.e. near the goal.

    Parameters
    ----------
    H : array-like, shape (3, 3)
        Euclidean homography, ``m_c ~ H m_d``.
    sol : HomographyDecomposition
        The decomposition of ``H`` (:func:`~tfvs_cli.tensor.homography.decompose_homography`
        with the desired points as source).
    m_d, m_c : array-like, shape (3,)
        The point in the desired and current views, third coordinate 1.

    Returns
    -------
    float
    """
    m_d = np.asarray(m_d, dtype=float)
    m_c = np.asarray(m_c, dtype=float)
    r = sol.R @ m_d
    sin = np.linalg.norm(np.cross(m_c, r)) / (np.linalg.norm(m_c) * np.linalg.norm(r))
    if sin > PARALLAX_TOL:
        a, b = np.linalg.lstsq(np.column_stack([m_c, -r]), sol.t_over_d, rcond=None)[0]
        if a > 0 and b > 0:
            return float(a / b)
    return float(depth_ratio(H, m_d, m_c)[0])


class TwoHalfDController:
    """2 1/2 D VS: one point, its log depth ratio and θu from the homography decomposition.

    Each frame: ``m_c ~ H m_d`` (the virtual-plane homography of Malis & Chaumette 2000 by
    default, see :class:`~tfvs_cli.control.homography.HomographyController`); ``c_R_d`` from
    :func:`~tfvs_cli.tensor.homography.decompose_homography` (positive depth, then the
    epipolar residual of the off-plane points, then the normal closest to ``n_ref``); the
    control point and its depth ratio; then the law of the module docstring.

    Control point: by default the centroid ``m*`` of the three plane points in the desired
    image, a point of the virtual plane, whose current image and depth ratio follow exactly
    from ``Z_c m_c = Z_d H m_d``: ``rho = (H m*)_3``, ``m = H m* / rho``. With
    ``control_point=i`` the
    measured point i is used, with ``rho`` from :func:`point_depth_ratio` (exact for any point,
    on the plane or off it).

    Parameters
    ----------
    task : Task
    k : float
        Gain, 1/s.
    d_hat : float
        Approximate depth Z* of the control point at the desired pose, m.
    control_point : "centroid" or int
        The plane centroid (default) or the index of a measured point; see above.
    estimator : {"virtual-plane", "dlt"}
    plane : tuple of 3 int, optional
        Reference points of the virtual plane; default the widest triangle of ``m_d``.
    n_ref : array-like, shape (3,)
        Fallback guess of the plane normal in F_d for the decomposition.

    Notes
    -----
    Partial visibility (``obs.weights``): the weighted homography of
    :class:`~tfvs_cli.control.homography.HomographyEstimator`, its decomposition from the
    points of non-zero weight (cheirality count and epipolar residual over them), then the
    law unchanged. ``min_points``: 8 for ``"virtual-plane"`` (whose three plane points must
    stay visible), 4 for ``"dlt"``; with ``control_point=i`` point i must also stay visible
    (:class:`~tfvs_cli.errors.Degenerate` otherwise).
    """

    name = "2.5d"

    def __init__(self, task: Task, *, k: float = 0.3, d_hat: float = 1.5,
                 control_point="centroid", estimator: str = "virtual-plane", plane=None,
                 n_ref=(0.0, 0.0, 1.0)):
        self.task = task
        self.k = positive("k", k)
        self.d_hat = positive("d_hat", d_hat)
        self._estimate = HomographyEstimator(task, estimator, plane)
        self.plane, self.estimator = self._estimate.plane, estimator
        self.min_points = self._estimate.min_points
        m_d = np.asarray(task.m_d, dtype=float)
        self._m_d = m_d / m_d[:, 2:3]
        centroid = isinstance(control_point, str) and control_point == "centroid"
        if not centroid and not (isinstance(control_point, int | np.integer)
                                 and not isinstance(control_point, bool)
                                 and 0 <= control_point < len(m_d)):
            raise ValueError(f"parameter 'control_point' must be 'centroid' or a point index "
                             f"in [0, {len(m_d)}), got {control_point!r}")
        self.control_point = control_point
        self.point = None if centroid else int(control_point)
        pts = self._m_d if self.plane is None else self._m_d[list(self.plane)]
        # the control point in the desired image (not a point of F*)
        self.m_cp = pts.mean(axis=0) if centroid else self._m_d[self.point]
        n_ref = np.asarray(n_ref, dtype=float)
        if n_ref.shape != (3,) or not np.linalg.norm(n_ref) > 0:
            raise ValueError(f"parameter 'n_ref' must be a non-zero 3-vector, got {n_ref!r}")
        self.n_ref = n_ref / np.linalg.norm(n_ref)
        self._decompose = HomographyDecomposer(self._m_d, self.n_ref)  # m_d work once

    def reset(self) -> None:
        self._estimate.reset()

    def step(self, obs: Observation) -> ControlOutput:
        m_c = np.asarray(obs.m_c, dtype=float)
        if obs.weights is None:
            m_c = m_c / m_c[:, 2:3]
            H = self._estimate(m_c)
            sol = self._decompose(H, m_c)
        else:
            w, m_c = visible_points(obs.weights, self.min_points, m_c, self._m_d)
            if self.point is not None and not w[self.point] > 0:
                raise Degenerate(f"2.5d: the control point {self.point} is not visible")
            m_c = m_c / m_c[:, 2:3]
            H = self._estimate(m_c, w)
            keep = w > 0
            sol = self._decompose(H, m_c[keep], keep)
        if self.point is None:
            hm = H @ self.m_cp
            rho = float(hm[2])
            p = hm / rho if rho != 0 else hm
        else:
            p = m_c[self.point]
            rho = point_depth_ratio(H, sol, self.m_cp, p)
        if not rho > 0:
            raise Degenerate("2.5d: the estimated depth ratio of the control point is <= 0")
        out = _kernels.run(_decomp_kernels.two_half_d_law, sol.R, np.ascontiguousarray(p),
                           self.m_cp, rho, self.k, self.d_hat, _EPS_SMALL_ANGLE)
        if out is not None and out[2] == 0:  # compiled twin of the law below
            twist, e = out[0], out[1]
        else:
            theta_u = -so3_log(sol.R)  # θu of d_R_c = c_R_d^T
            e_v = np.array([p[0] - self.m_cp[0], p[1] - self.m_cp[1], np.log(rho)])
            x, y = p[0], p[1]
            A = np.array([[-1.0, 0.0, x], [0.0, -1.0, y], [0.0, 0.0, -1.0]])
            L_vw = np.array([[x * y, -(1 + x * x), y], [1 + y * y, -x * y, -x], [-y, x, 0.0]])
            w = -self.k * theta_u
            v = -rho * self.d_hat * np.linalg.solve(A, self.k * e_v + L_vw @ w)
            twist, e = np.concatenate([v, w]), np.concatenate([e_v, theta_u])
        return ControlOutput(twist=twist, error=float(np.linalg.norm(e)),
                             diag=Diagnostics(e=e, extra={"rho": rho, "H": H, "n": sol.n,
                                                     "t_over_d": sol.t_over_d}))

    @lean_twin(step)
    def step_twist(self, k: int, dt: float, m_c, Z_c=None, c_T_d=None):
        """``(twist, error)`` of :meth:`step` without weights, for the tracked virtual-plane
        homography and the centroid, by its kernels called directly (the scales tracked as
        :class:`~tfvs_cli.control.homography.HomographyEstimator` does); every other case
        (the first frame, numpy path, a kernel's status, rho <= 0) through :meth:`step`."""
        est = self._estimate
        if est.plane is not None and est._scales is not None and self.point is None:
            vp, dec = est._virtual_plane, self._decompose
            m = m_c / m_c[:, 2:3]
            out = _kernels.run(_decomp_kernels.virtual_plane, m, vp._plane_idx, vp._rest_idx,
                               vp.p, vp.M_s_inv, est._scales, RANK1_ITERATIONS, VP_PRIOR,
                               BASIS_TOL)
            if out is not None and out[2] == 0:
                H = out[0]
                sol = _kernels.run(_decomp_kernels.decompose, H, dec._m, dec._b, m, dec.n_ref,
                                   PURE_ROTATION_GAP, EPIPOLAR_DISCRIMINATION)
                hm = H @ self.m_cp
                rho = float(hm[2])
                if sol is not None and sol[3] == 0 and rho > 0:
                    law = _kernels.run(_decomp_kernels.two_half_d_law, sol[0], hm / rho,
                                       self.m_cp, rho, self.k, self.d_hat, _EPS_SMALL_ANGLE)
                    if law is not None and law[2] == 0:
                        est._scales = out[1]
                        e = law[1]
                        return law[0], math.sqrt(e.dot(e))  # np.linalg.norm's sum, its bits
        u = self.step(Observation(k, dt, m_c, Z_c=Z_c, c_T_d=c_T_d))
        return u.twist, u.error
