"""Method 3 of section 6.1: explicit pose from the trifocal tensor, then PBVS."""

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
from tfvs_cli.control.pbvs import pbvs_twist
from tfvs_cli.geometry import _EPS_SMALL_ANGLE
from tfvs_cli.tensor import LinearTensorEstimator, _decomp_kernels, _kernels
from tfvs_cli.tensor.pose import EPIPOLE_RANK_TOL, SLICE_RANK_TOL, TensorPoseEstimator
from tfvs_cli.tensor.trifocal import FAST_PATH_TOL, LINEAR_MIN_POINTS, SEPARATION_TOL


class TensorPoseController:
    """SVD-based pose extraction from T (section 2.2) with a position-based law.

    Each frame: T from (m*, m_c, m_d) by (3); ^cR_* and ^ct_* / d* by
    :func:`tfvs_cli.tensor.pose.pose_from_tensor` (epipoles by SVD, essential matrix between
    F* and F_c, cheirality, then the scale of (1) with the designed ^dR_* and the unit
    ^dt_* / d*); the pose of F_d in F_c, ``c_R_d = c_R_s d_R_s^T`` and
    ``c_t_d = c_t_s - c_R_d d_t_s`` (in units of d*), scaled by the approximation d̂*; then
    the PBVS law of Chaumette & Hutchinson (2006) (:func:`tfvs_cli.control.pbvs.pbvs_twist`)

        v = k_v d̂* (c_t_d / d*),     w = k_w θu(c_R_d).

    Parameters
    ----------
    task : Task
    k_v, k_w : float
        Gains, 1/s.
    d_star_hat : float
        Approximation of d* = |^dt_*|, m (0.4 as for Method 2).

    Notes
    -----
    Partial visibility (``obs.weights``): T from the weighted linear estimate (each point's
    equations of (3) times ``w_i``, as Method 2), the cheirality count of the decomposition
    over the points of non-zero weight, then the same pose and law; ``min_points`` (7) with
    a non-zero weight, else :class:`~tfvs_cli.errors.TooFewPoints`.
    """

    name = "tensor-pose"
    #: Fewest points with a non-zero weight: the 27-unknown linear system (3).
    min_points = LINEAR_MIN_POINTS

    def __init__(self, task: Task, *, k_v: float = 0.3, k_w: float = 0.3,
                 d_star_hat: float = 0.4):
        self.task = task
        self.k_v = positive("k_v", k_v)
        self.k_w = positive("k_w", k_w)
        self.d_star_hat = positive("d_star_hat", d_star_hat)
        d_t_s = np.asarray(task.reference.d_t_s, dtype=float)
        self._d_t_unit = d_t_s / np.linalg.norm(d_t_s)
        self._estimate = LinearTensorEstimator(task.reference.m_s, task.m_d)  # F*, F_d fixed
        self._pose = TensorPoseEstimator(task.reference.d_R_s, self._d_t_unit,
                                         task.reference.m_s)

    def reset(self) -> None:
        pass

    def step(self, obs: Observation) -> ControlOutput:
        if obs.weights is None:
            T = self._estimate(obs.m_c)
            pose = self._pose(T, obs.m_c)
        else:
            w, m_c = visible_points(obs.weights, self.min_points, obs.m_c, self.task.m_d)
            T = self._estimate(m_c, weights=w)
            keep = w > 0
            pose = self._pose(T, m_c[keep], keep)
        c_t_d = self.d_star_hat * pose.c_t_d
        twist, e = pbvs_twist(pose.c_R_d, c_t_d, self.k_v, self.k_w)
        return ControlOutput(twist=twist, error=float(np.linalg.norm(e)),
                             diag=Diagnostics(e=e, extra={
                                 "c_R_s": pose.c_R_s, "c_t_s_over_d": pose.c_t_s,
                                 "c_R_d": pose.c_R_d, "c_t_d": c_t_d,
                                 "n_in_front": float(pose.n_in_front)}))

    @lean_twin(step)
    def step_twist(self, k: int, dt: float, m_c, Z_c=None, c_T_d=None):
        """``(twist, error)`` of :meth:`step` without weights, by its kernels (3), the pose
        and the PBVS law called directly; every other case (numpy path, a kernel's status)
        through :meth:`step`."""
        est, P = self._estimate, self._pose
        out = _kernels.run(_kernels.linear_estimate, est._xs, est._xd, m_c, est._H1T,
                           est._H3iT, FAST_PATH_TOL, SEPARATION_TOL)
        if out is not None and out[4] == 0:
            pose = _kernels.run(_decomp_kernels.tensor_pose, out[0], P.d_R_s, P.d_t_s,
                                P._m_s, m_c, SLICE_RANK_TOL, EPIPOLE_RANK_TOL)
            if pose is not None and pose[7] == 0:
                law = _kernels.run(_decomp_kernels.pbvs_law, pose[1],
                                   self.d_star_hat * pose[3], self.k_v, self.k_w,
                                   _EPS_SMALL_ANGLE)
                if law is not None and law[2] == 0:
                    e = law[1]
                    return law[0], math.sqrt(e.dot(e))  # np.linalg.norm's sum, its bits
        u = self.step(Observation(k, dt, m_c, Z_c=Z_c, c_T_d=c_T_d))
        return u.twist, u.error
