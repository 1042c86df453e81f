"""Classical image-based visual servoing with point features (Chaumette & Hutchinson 2006)."""

from __future__ import annotations

import numpy as np

from tfvs_cli.control import _kernels
from tfvs_cli.control._common import PINV_RCOND, choice, pinv_solve, positive
from tfvs_cli.control.base import (
    ControlOutput,
    Diagnostics,
    Observation,
    Task,
    lean_twin,
    visible_points,
)
from tfvs_cli.errors import Degenerate
from tfvs_cli.tensor._kernels import run

DEPTH_OPTIONS = ("current", "desired", "mean")


def point_interaction(m, Z) -> np.ndarray:
    """Interaction matrix of normalised image points (Chaumette & Hutchinson 2006, eq. 11).

    For ``x = X/Z``, ``y = Y/Z`` and the camera twist (v, w) in the camera frame,
    ``d/dt (x, y) = L (v, w)`` with the two rows

    ``[-1/Z, 0, x/Z, x y, -(1 + x^2), y]`` and ``[0, -1/Z, y/Z, 1 + y^2, -x y, -x]``.

    Parameters
    ----------
    m : array-like, shape (N, 3)
        Normalised homogeneous points (third coordinate 1).
    Z : array-like, shape (N,)
        Depths, m.

    Returns
    -------
    L : ndarray, shape (2N, 6)
        Rows ordered (x_1, y_1, x_2, y_2, ...).
    """
    m = np.asarray(m, dtype=float)
    Z = np.asarray(Z, dtype=float)
    if m.ndim != 2 or m.shape[1] != 3 or Z.shape != (len(m),):
        raise ValueError(f"m must be (N, 3) and Z (N,), got {m.shape} and {Z.shape}")
    if not np.all(Z > 0):
        raise Degenerate("point depths must be > 0")
    x, y = m[:, 0] / m[:, 2], m[:, 1] / m[:, 2]
    iz = 1.0 / Z
    L = np.zeros((len(m), 2, 6))
    L[:, 0, 0] = -iz
    L[:, 0, 2] = x * iz
    L[:, 0, 3] = x * y
    L[:, 0, 4] = -(1.0 + x * x)
    L[:, 0, 5] = y
    L[:, 1, 1] = -iz
    L[:, 1, 2] = y * iz
    L[:, 1, 3] = 1.0 + y * y
    L[:, 1, 4] = -x * y
    L[:, 1, 5] = -x
    return L.reshape(2 * len(m), 6)


class IBVSController:
    """Point-feature IBVS: ``(v, w) = -k L_hat^+ (s - s*)`` (Chaumette & Hutchinson 2006,
    eqs. (3)-(5) with the point interaction matrix (11)).

    ``s`` stacks the normalised coordinates (x, y) of the N current points, ``s*`` those of
    the desired view. ``L_hat`` is the interaction matrix (:func:`point_interaction`):

    * ``depth="current"``: at the current points with the true current depths ``obs.Z_c``;
    * ``depth="desired"``: at the desired points with ``task.Z_d`` (constant L_hat);
    * ``depth="mean"``: ``(L_c + L_d) / 2`` (Malis 2004; C&H 2006, section IV-A).

    ``L_hat^+`` is the pseudo-inverse with singular values below 1e-6 of the largest dropped,
    as ViSP's ``vpServo`` (:func:`~tfvs_cli.control._common.pinv_solve`): with the target far
    away the translational columns (~1/Z) nearly vanish and an untruncated inverse would
    command unbounded velocities.

    Under partial visibility (``obs.weights``) the rows of point i are scaled by w_i, as the
    weighting matrix of ViSP's ``vpServo`` (García-Aracil et al. 2005):
    ``(v, w) = -k (W L_hat)^+ W (s - s*)``, ``W = diag(w_1, w_1, ..., w_N, w_N)``; the
    stop-rule error is ``|W (s - s*)|``. A point of weight 0 contributes nothing, and since
    its rows enter the normal equations as w_i^2, the twist's derivative with respect to w_i
    vanishes at w_i = 0: dropping or picking up a point is smooth to first order.
    ``min_points`` (3) points are needed (6 rows for the 6-DOF twist).

    Parameters
    ----------
    task : Task
    k : float
        Gain, 1/s.
    depth : {"current", "desired", "mean"}
    """

    name = "ibvs"
    #: Fewest points with a non-zero weight: three points give the 6 rows of a 6-DOF twist.
    min_points = 3

    def __init__(self, task: Task, *, k: float = 0.3, depth: str = "mean"):
        self.task = task
        self.k = positive("k", k)
        self.depth = choice("depth", depth, DEPTH_OPTIONS)
        if self.depth in ("desired", "mean") and task.Z_d is None:
            raise ValueError(f"ibvs with depth={self.depth!r} needs the desired depths task.Z_d")
        self._L_d = None
        if task.Z_d is not None:
            self._L_d = point_interaction(task.m_d, task.Z_d)
        self._s_d = (task.m_d[:, :2] / task.m_d[:, 2:3]).ravel()
        # the compiled step's inputs where it does not read them: depths with "desired",
        # L_d without Z_d ("current")
        self._Z_unused = np.ones(len(task.m_d))
        self._L_d_kernel = self._L_d if self._L_d is not None else np.zeros((2 * len(task.m_d), 6))

    def reset(self) -> None:
        pass

    def step(self, obs: Observation) -> ControlOutput:
        m_c = np.asarray(obs.m_c, dtype=float)
        Z_c = obs.Z_c
        if obs.weights is None and (Z_c is not None or self.depth == "desired"):
            out = run(_kernels.ibvs_step, m_c, self._Z_unused if Z_c is None else
                      np.asarray(Z_c, dtype=float), self._L_d_kernel, self._s_d,
                      _kernels.DEPTH_CODES[self.depth], self.k, PINV_RCOND)
            if out is not None and out[4] == 0:  # the compiled twin of the lines below
                return ControlOutput(twist=out[0], error=out[2],
                                     diag=Diagnostics(e=out[1], extra={"cond_L": out[3]}))
        if obs.weights is not None:
            w, m_c = visible_points(obs.weights, self.min_points, m_c, self.task.m_d)
            if Z_c is not None:  # unmeasured points' depths (maybe <= 0) are not used
                Z_c = np.where(w > 0, Z_c, 1.0)
        e = (m_c[:, :2] / m_c[:, 2:3]).ravel() - self._s_d
        if self.depth == "desired":
            L = self._L_d
        else:
            if Z_c is None:
                raise ValueError(f"ibvs with depth={self.depth!r} needs the depths obs.Z_c")
            L = point_interaction(m_c, Z_c)
            if self.depth == "mean":
                L = 0.5 * (L + self._L_d)
        if obs.weights is not None:
            W = np.repeat(w, 2)
            e, L = W * e, W[:, None] * L
        twist = -self.k * pinv_solve(L, e)
        return ControlOutput(twist=twist, error=float(np.linalg.norm(e)),
                             diag=Diagnostics(e=e, extra={"cond_L": float(np.linalg.cond(L))}))

    @lean_twin(step)
    def step_twist(self, k: int, dt: float, m_c, Z_c=None, c_T_d=None):
        """``(twist, error)`` of :meth:`step` without weights, by its kernel called directly;
        every other case (numpy path, the kernel's status, no depths) through :meth:`step`."""
        if Z_c is not None or self.depth == "desired":
            out = run(_kernels.ibvs_step, m_c, self._Z_unused if Z_c is None else Z_c,
                      self._L_d_kernel, self._s_d, _kernels.DEPTH_CODES[self.depth], self.k,
                      PINV_RCOND)
            if out is not None and out[4] == 0:
                return out[0], out[2]
        u = self.step(Observation(k, dt, m_c, Z_c=Z_c, c_T_d=c_T_d))
        return u.twist, u.error

    @classmethod
    def lockstep(cls, ctls):
        """:meth:`step_twist` of the controllers ``ctls`` over a lockstep batch, one kernel
        call over the loops (:class:`_LockstepSteps`)."""
        return _LockstepSteps(ctls)


class _LockstepSteps:
    """:meth:`IBVSController.step_twist` of many controllers: one call of
    :func:`~tfvs_cli.control._kernels.ibvs_step_batch` over the loops; those its status
    leaves out are for :meth:`~IBVSController.step_twist` one by one."""

    def __init__(self, ctls):
        self.ctls = list(ctls)
        self.L_d = np.stack([c._L_d_kernel for c in self.ctls])
        self.s_d = np.stack([c._s_d for c in self.ctls])
        self.depth = np.array([_kernels.DEPTH_CODES[c.depth] for c in self.ctls], dtype=np.int64)
        self.k = np.array([c.k for c in self.ctls])

    def step(self, rows, dt, m_c, Z_c):
        """Twists (B, 6), errors (list) and which loops were stepped (list of bool) of the
        controllers ``rows`` (int64, B) at their points ``m_c`` (B, N, 3) and true depths
        ``Z_c`` (B, N), m."""
        B = len(rows)
        twist, err, st = np.zeros((B, 6)), np.zeros(B), np.ones(B, dtype=np.int64)
        run(_kernels.ibvs_step_batch, rows, m_c, Z_c, self.L_d, self.s_d, self.depth, self.k,
            PINV_RCOND, twist, err, st)
        return twist, err.tolist(), (st == 0).tolist()
