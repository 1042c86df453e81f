"""Method 1 of section 6.1: homography elements with one point (Silveira & Malis 2012).

The task function is that of Benhimane & Malis (2007), which Silveira & Malis (2012) reuse:
with the Euclidean homography ``H = c_R_d + c_t_d n_d^T / d_d`` from the desired to the
current view and a control point ``m*`` of the desired image,

    e_v = (H - I) m*,        e_w = vee(H - H^T).

For a control point on the plane, ``e_v = (X_c - X*) / Z*`` is the displacement of that
point, and ``e_w = 2 sin(θ) u + n_d x (c_t_d / d_d)`` (Benhimane & Malis 2007).
No depth, normal or pose is reconstructed.
"""

from __future__ import annotations

import numpy as np

from tfvs_cli.control._common import choice, positive
from tfvs_cli.control.base import ControlOutput, Diagnostics, Observation, Task, visible_points
from tfvs_cli.geometry import vee
from tfvs_cli.tensor.homography import (
    DLT_MIN_POINTS,
    VP_MIN_POINTS,
    VirtualPlaneEstimator,
    estimate_homography,
    widest_triangle,
)

ESTIMATORS = ("virtual-plane", "dlt")


class HomographyEstimator:
    """Per-frame homography ``m_c ~ H m_d`` for Methods 1 and 4, with its state.

    ``"virtual-plane"``: :func:`~tfvs_cli.tensor.homography.virtual_plane_homography` with
    the plane through ``plane`` (default the widest triangle of the desired image), its
    scales tracked from frame to frame (Silveira & Malis 2012 likewise track their
    projective parameters), which keeps it stable near the goal under image noise.
    ``"dlt"``: the least-squares fit :func:`~tfvs_cli.tensor.homography.estimate_homography`.

    Partial visibility: called with ``weights`` (N,), both estimators weight each point's
    equations by ``w_i`` and ignore the points of weight 0; ``min_points`` is 4 for ``"dlt"``
    and 8 for ``"virtual-plane"``, whose three reference points must stay visible.
    """

    def __init__(self, task: Task, estimator: str = "virtual-plane", plane=None):
        self.estimator = choice("estimator", estimator, ESTIMATORS)
        self.m_d = np.asarray(task.m_d, dtype=float)
        n = len(self.m_d)
        self.min_points = DLT_MIN_POINTS if estimator == "dlt" else VP_MIN_POINTS
        if estimator == "dlt":
            self.plane = None
        else:
            plane = widest_triangle(self.m_d) if plane is None else plane
            try:
                plane = tuple(int(i) for i in plane)
            except (TypeError, ValueError):
                plane = ()
            if len(plane) != 3 or len(set(plane)) != 3 or not all(0 <= i < n for i in plane):
                raise ValueError(f"parameter 'plane' must be three distinct point indices in "
                                 f"[0, {n}), got {plane!r}")
            self.plane = plane
            self._virtual_plane = VirtualPlaneEstimator(self.m_d, plane)  # m_d work once
        self.reset()

    def reset(self) -> None:
        self._scales = None

    def __call__(self, m_c, weights=None) -> np.ndarray:
        """``H`` (3, 3) from the current points (N, 3) and optional weights (N,)."""
        if self.plane is None:
            if weights is None:
                return estimate_homography(self.m_d, m_c)
            return estimate_homography(self.m_d, m_c, weights)
        est = self._virtual_plane(m_c, scales0=self._scales, weights=weights)
        self._scales = est.scales
        return est.H


class HomographyController:
    """Homography + one point, proportional law of Benhimane & Malis (2007).

    Each frame: the homography ``m_c ~ H m_d`` from all points (:class:`HomographyEstimator`),
    the errors above, and

        v = lambda_v e_v,      w = lambda_w e_w.

    Signs: with the twist of the current camera in its own frame (5), ``c_t_d`` and the
    control point obey ``d/dt X_c = -v + [X_c]x w`` and ``d/dt c_R_d = -[w]x c_R_d``, so that
    ``d/dt e_v = -v / Z* + [m* + e_v]x w`` and ``d/dt e_w = -2 w + O(|e|) - [n_d]x v / d_d``;
    the positive gains above therefore make the errors decrease (Benhimane & Malis write the
    same law as ``-lambda e`` for the inverse motion convention).

    Parameters
    ----------
    task : Task
    lambda_v, lambda_w : float
        Gains, m/s and rad/s per unit error.
    estimator : {"virtual-plane", "dlt"}
        ``"virtual-plane"`` (default): the homography of the plane through three of the points
        (Malis & Chaumette 2000), a true plane homography for a non-coplanar target.
        ``"dlt"``: the least-squares fit of all points; on a non-coplanar target its
        perspective terms absorb the depth relief and the law is then often locally unstable
        (measured: 28 of 40 random ±0.15 m reliefs at 1.5 m).
    plane : tuple of 3 int, optional
        Reference points of the virtual plane; default the widest triangle of the desired
        image.
    control_point : "centroid" or int
        ``m*``: the centroid of the three plane points in the desired image (a point of the
        plane, so that ``e_v`` is that point's displacement; for ``"dlt"`` the centroid of all
        desired points) or the index of one desired point.

    Notes
    -----
    Partial visibility (``obs.weights``): the homography is the weighted estimate of
    :class:`HomographyEstimator` (each point's equations times ``w_i``, points of weight 0
    not read); the law is then unchanged. ``min_points`` with a non-zero weight: 8 for
    ``"virtual-plane"`` (the three plane points, which must stay visible, and five more), 4
    for ``"dlt"``; below it :class:`~tfvs_cli.errors.TooFewPoints`.
    """

    name = "homography"

    def __init__(self, task: Task, *, lambda_v: float = 4.0, lambda_w: float = 0.3,
                 estimator: str = "virtual-plane", plane=None, control_point="centroid"):
        self.task = task
        self.lambda_v = positive("lambda_v", lambda_v)
        self.lambda_w = positive("lambda_w", lambda_w)
        self._estimate = HomographyEstimator(task, estimator, plane)
        self.plane, self.estimator = self._estimate.plane, estimator
        self.min_points = self._estimate.min_points
        m_d = np.asarray(task.m_d, dtype=float)
        m_d = m_d / m_d[:, 2:3]
        if isinstance(control_point, str) and control_point == "centroid":
            pts = m_d if self.plane is None else m_d[list(self.plane)]
            self.m_cp = pts.mean(axis=0)
        elif isinstance(control_point, int | np.integer) and 0 <= control_point < len(m_d):
            self.m_cp = m_d[int(control_point)]
        else:
            raise ValueError(f"parameter 'control_point' must be 'centroid' or a point index in "
                             f"[0, {len(m_d)}), got {control_point!r}")
        self.control_point = control_point

    def reset(self) -> None:
        self._estimate.reset()

    def step(self, obs: Observation) -> ControlOutput:
        if obs.weights is None:
            H = self._estimate(obs.m_c)
        else:
            w, m_c = visible_points(obs.weights, self.min_points, obs.m_c, self.task.m_d)
            H = self._estimate(m_c, w)
        e_v = (H - np.eye(3)) @ self.m_cp
        e_w = vee(H - H.T)
        twist = np.concatenate([self.lambda_v * e_v, self.lambda_w * e_w])
        return ControlOutput(twist=twist, error=float(np.sqrt(e_v @ e_v + e_w @ e_w)),
                             diag=Diagnostics(e=np.concatenate([e_v, e_w]),
                                               extra={"H": H, "e_v": e_v, "e_w": e_w}))
