"""Method 3 of section 6.1: explicit pose from the trifocal tensor, then PBVS."""

from __future__ import annotations

import math

import numpy as np

from tfvs_cli.control import _kernels as _ck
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

    @classmethod
    def lockstep(cls, ctls):
        """:meth:`step_twist` of the controllers ``ctls`` over a lockstep batch, one kernel
        call per stage (:class:`_LockstepSteps`)."""
        return _LockstepSteps(ctls)


class _LockstepSteps:
    """:meth:`TensorPoseController.step_twist` of many controllers: (3), the pose and the
    PBVS law, each one call of its batch kernel (:mod:`tfvs_cli.control._kernels`) over the
    loops that passed the stages before; the loops a stage's status leaves out are for
    :meth:`~TensorPoseController.step_twist` one by one."""

    def __init__(self, ctls):
        self.ctls = list(ctls)
        est = [c._estimate for c in self.ctls]
        pose = [c._pose for c in self.ctls]
        self.xs, self.xd = np.stack([e._xs for e in est]), np.stack([e._xd for e in est])
        self.H1T, self.H3iT = np.stack([e._H1T for e in est]), np.stack([e._H3iT for e in est])
        self.d_R_s = np.stack([p.d_R_s for p in pose])
        self.d_t_s = np.stack([p.d_t_s for p in pose])
        self.m_s = np.stack([p._m_s for p in pose])
        self.d_star_hat = np.array([c.d_star_hat for c in self.ctls])
        self.k_v, self.k_w = (np.array([getattr(c, g) for c in self.ctls]) for g in ("k_v", "k_w"))

    def step(self, rows, dt, m_c, Z_c=None):
        """Twists (B, 6), errors (list) and which loops were stepped (list of bool) of the
        controllers ``rows`` (int64, B) at their points ``m_c`` (B, N, 3)."""
        B = len(rows)
        twist, err, ok = np.zeros((B, 6)), [0.0] * B, [False] * B
        T, info, st = np.empty((B, 3, 3, 3)), np.empty((B, 3)), np.ones(B, dtype=np.int64)
        _kernels.run(_ck.linear_estimate_batch, rows, self.xs, self.xd, m_c, self.H1T,
                     self.H3iT, FAST_PATH_TOL, SEPARATION_TOL, T, info, st)
        j = np.flatnonzero(st == 0)
        n = len(j)
        c_R_d, c_t_d, st = np.empty((n, 3, 3)), np.empty((n, 3)), np.ones(n, dtype=np.int64)
        _kernels.run(_ck.tensor_pose_batch, rows[j], T[j], self.d_R_s, self.d_t_s, self.m_s,
                     m_c[j], SLICE_RANK_TOL, EPIPOLE_RANK_TOL, c_R_d, c_t_d, st)
        keep = st == 0
        j, c_R_d, c_t_d = j[keep], c_R_d[keep], c_t_d[keep]
        n, rj = len(j), rows[j]
        tw, e, st = np.empty((n, 6)), np.empty((n, 6)), np.ones(n, dtype=np.int64)
        _kernels.run(_ck.pbvs_law_batch, rj, c_R_d, self.d_star_hat[rj][:, None] * c_t_d,
                     self.k_v, self.k_w, _EPS_SMALL_ANGLE, tw, e, st)
        for q, i in enumerate(j.tolist()):
            if st[q] == 0:
                twist[i], ok[i] = tw[q], True
                err[i] = math.sqrt(e[q].dot(e[q]))  # np.linalg.norm's sum, its bits
        return twist, err, ok
