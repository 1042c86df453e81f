"""Position-based visual servoing (Chaumette & Hutchinson 2006, section V-A, first choice)."""

from __future__ import annotations

import numpy as np

from tfvs_cli.control._common import choice, positive
from tfvs_cli.control.base import ControlOutput, Diagnostics, Observation, Task, visible_points
from tfvs_cli.geometry import _EPS_SMALL_ANGLE, so3_log
from tfvs_cli.tensor import _decomp_kernels, _kernels
from tfvs_cli.tensor.pose import RESECTION_MIN_POINTS, PointPoseEstimator

POSE_OPTIONS = ("true", "estimated")


def pbvs_twist(c_R_d, c_t_d, k_v: float, k_w: float) -> tuple[np.ndarray, np.ndarray]:
    """PBVS law on ``e = (d_t_c, θu of d_R_c)`` (Chaumette & Hutchinson 2006, section V-A).

    With ``d/dt d_t_c = d_R_c v`` and ``d/dt θu = L_θu w`` (``L_θu θu = θu``), the law
    ``v = -k_v c_R_d d_t_c``, ``w = -k_w θu`` decouples into ``de/dt = -k e``: the camera
    centre moves on a straight line. In terms of the pose of F_d in F_c this is

    ``v = k_v c_t_d``,  ``w = k_w θu(c_R_d)``   (since ``d_t_c = -c_R_d^T c_t_d`` and
    ``θu(d_R_c) = -θu(c_R_d)``).

    Parameters
    ----------
    c_R_d, c_t_d : array-like, shape (3, 3), (3,)
        Pose of the desired frame in the current frame (m).
    k_v, k_w : float
        Gains, 1/s.

    Returns
    -------
    twist : ndarray, shape (6,)
        (v, w), m/s and rad/s.
    e : ndarray, shape (6,)
        ``(d_t_c, θu(d_R_c))``, m and rad.
    """
    c_R_d = np.ascontiguousarray(c_R_d, dtype=float)
    c_t_d = np.ascontiguousarray(c_t_d, dtype=float)
    if c_R_d.shape == (3, 3) and c_t_d.shape == (3,):  # compiled twin; numpy near θ = π
        out = _kernels.run(_decomp_kernels.pbvs_law, c_R_d, c_t_d, float(k_v), float(k_w),
                           _EPS_SMALL_ANGLE)
        if out is not None and out[2] == 0:
            return out[0], out[1]
    e = np.concatenate([-c_R_d.T @ c_t_d, -so3_log(c_R_d)])
    twist = np.concatenate([-k_v * (c_R_d @ e[:3]), -k_w * e[3:]])
    return twist, e


class PBVSController:
    """PBVS with ``(v, w) = (k c_t_d, k θu(c_R_d))``, :func:`pbvs_twist`.

    * ``pose="true"``: the true pose ``obs.c_T_d`` (an upper bound of what pose-based control
      can do; not a vision method);
    * ``pose="estimated"``: the pose of F_d in F_c resected from the current points and the
      3-D points ``Z_d m_d`` of the desired view (``task.Z_d`` needed), by linear DLT and
      Gauss-Newton refinement (:func:`tfvs_cli.tensor.pose.pose_from_points`, through
      :class:`~tfvs_cli.tensor.pose.PointPoseEstimator` and its compiled twin). Unlike an
      essential or homography route it stays well defined at the goal, where the
      translation vanishes, and the metric scale comes from ``Z_d``.

    Parameters
    ----------
    task : Task
    k : float
        Gain, 1/s.
    pose : {"true", "estimated"}

    Notes
    -----
    Partial visibility (``obs.weights``), ``pose="estimated"``: the weighted resection
    (each point's DLT rows and reprojection residuals times ``w_i``, numpy path), then the
    law unchanged; ``min_points`` (6, the DLT start) with a non-zero weight, else
    :class:`~tfvs_cli.errors.TooFewPoints`. ``pose="true"`` needs no points and ignores the
    weights.
    """

    name = "pbvs"

    def __init__(self, task: Task, *, k: float = 0.3, pose: str = "estimated"):
        self.task = task
        self.k = positive("k", k)
        self.pose = choice("pose", pose, POSE_OPTIONS)
        self.min_points = RESECTION_MIN_POINTS if self.pose == "estimated" else 0
        if self.pose == "estimated":
            if task.Z_d is None:
                raise ValueError("pbvs with pose='estimated' needs the desired depths task.Z_d")
            m_d = np.asarray(task.m_d, dtype=float)
            self._X_d = (m_d / m_d[:, 2:3]) * np.asarray(task.Z_d, dtype=float)[:, None]
            self._resect = PointPoseEstimator(self._X_d)  # X_d checked once

    def reset(self) -> None:
        pass

    def step(self, obs: Observation) -> ControlOutput:
        if self.pose == "true":
            if obs.c_T_d is None:
                raise ValueError("pbvs with pose='true' needs the true pose obs.c_T_d")
            c_T_d = np.asarray(obs.c_T_d, dtype=float)
            c_R_d, c_t_d = c_T_d[:3, :3], c_T_d[:3, 3]
        elif obs.weights is None:
            c_R_d, c_t_d = self._resect(obs.m_c)
        else:
            w, m_c = visible_points(obs.weights, self.min_points, obs.m_c, self.task.m_d)
            c_R_d, c_t_d = self._resect(m_c, w)
        twist, e = pbvs_twist(c_R_d, c_t_d, self.k, self.k)
        return ControlOutput(twist=twist, error=float(np.linalg.norm(e)),
                             diag=Diagnostics(e=e, extra={"c_R_d": c_R_d, "c_t_d": c_t_d}))
