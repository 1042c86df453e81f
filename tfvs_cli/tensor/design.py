"""Tensor estimates that use the designed reference view (beyond the paper).

^dR_* and ^dt_* are chosen in Algorithm 1, so in (1) only the current pose is unknown:

    T_(j) = ^cR_*(:, j) t^T - tau ^dR_*(:, j)^T,   t = ^dt_* / d*,  tau = ^ct_* / d*,

which is linear in the 12 numbers (^cR_*, tau) instead of the 27 of (3). The estimate keeps
the paper's features: T_bar and Q_bar are formed from it by (26)-(27) and e_T, e_Q by (31), so
the controller's decoupling is untouched; only the noise in T_bar is smaller.

* :class:`DesignTensorEstimator` ``refine=False``: the linear 12-unknown estimate from (3),
  the rotation projected onto SO(3).
* ``refine=True``: then Gauss-Newton on the reprojection error in the current view, with the
  points triangulated once from F* and F_d (whose relative pose is the design).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import _EPS_SMALL_ANGLE, skew, so3_exp
from tfvs_cli.tensor import _kernels
from tfvs_cli.tensor.features import auxiliary_tensor
from tfvs_cli.tensor.trifocal import _check_points, check_weights, tensor_from_poses

#: Fewest points of the 12-unknown estimate, with or without Gauss-Newton: 11 unknowns up to
#: scale, and each point gives two independent rows of (3) once m_s, m_d obey the designed
#: epipolar geometry (the rows s = 1, 2 of [m_d]x are then parallel), so 6 points; with 5 the
#: null space is two-dimensional (tests/test_design_estimator.py).
DESIGN_MIN_POINTS = 6


@dataclass(frozen=True, eq=False)
class DesignEstimate:
    """Result of :class:`DesignTensorEstimator`.

    Attributes
    ----------
    T_bar, Q_bar : ndarray, shape (3, 3, 3)
        Normalised tensors (26): sign and scale resolved by construction.
    c_R_s : ndarray, shape (3, 3)
    tau : ndarray, shape (3,)
        ^ct_* / d*.
    conditioning : float
        s2 / s1 of the 12-unknown linear system (degenerate when close to 1).
    rms_reprojection : float
        RMS reprojection residual in the current view (normalised units).
    """

    T_bar: np.ndarray
    Q_bar: np.ndarray
    c_R_s: np.ndarray
    tau: np.ndarray
    conditioning: float
    rms_reprojection: float


def _design_matrix(d_R_s, t) -> np.ndarray:
    """M (27, 12) with vec(T) = M [vec(^cR_*) (row-major); tau], from (1)."""
    M = np.zeros((3, 3, 3, 12))  # (j, k, l, unknown)
    for j in range(3):
        for k in range(3):
            M[j, k, :, 3 * k + j] = t  # ^cR_*[k, j] t[l]
            M[j, k, :, 9 + k] = -d_R_s[:, j]  # -tau[k] ^dR_*[l, j]
    return M.reshape(27, 12)


def triangulate(m_s, m_d, d_R_s, d_t_s) -> np.ndarray:
    """Points in F* seen at m_s (F*) and m_d (F_d), F* at (d_R_s, d_t_s) in F_d (midpoint).

    Returns
    -------
    X_s : ndarray, shape (N, 3)
        In the units of ``d_t_s``.
    """
    a = np.asarray(m_s, float)  # ray in F*: X = z_s a
    b = np.asarray(m_d, float) @ d_R_s  # ray of F_d expressed in F*: X = z_d b + c
    c = -d_R_s.T @ d_t_s  # centre of F_d in F*
    # least squares for (z_s, z_d): z_s a - z_d b = c
    aa, bb, ab = np.sum(a * a, 1), np.sum(b * b, 1), np.sum(a * b, 1)
    ac, bc = a @ c, b @ c
    det = aa * bb - ab * ab
    z_s = (ac * bb - ab * bc) / det
    z_d = (ab * ac - aa * bc) / det
    return 0.5 * (z_s[:, None] * a + (z_d[:, None] * b + c))


class DesignTensorEstimator:
    """T_bar and Q_bar of the current view with ^dR_*, ^dt_* known.

    Parameters
    ----------
    m_s, m_d : array-like, shape (N, 3)
        Reference (virtual) and desired points.
    d_R_s, d_t_s : array-like, shape (3, 3), (3,)
        The design of Algorithm 1 (only the direction of ``d_t_s`` matters).
    refine : bool
        Gauss-Newton on the reprojection error after the linear estimate.
    iterations : int
        Gauss-Newton iterations.
    """

    def __init__(self, m_s, m_d, d_R_s, d_t_s, *, refine: bool = False, iterations: int = 2):
        m_s = _check_points("m_s", m_s, DESIGN_MIN_POINTS)
        m_d = _check_points("m_d", m_d, len(m_s))
        if m_d.shape != m_s.shape:
            raise ValueError(f"m_s and m_d differ in shape: {m_s.shape}, {m_d.shape}")
        self.D = np.asarray(d_R_s, float)
        t = np.asarray(d_t_s, float)
        self.t = t / np.linalg.norm(t)
        self.n = len(m_s)
        ms = m_s / m_s[:, 2:3]
        md = m_d / m_d[:, 2:3]
        # constant factor of the rows of (3): xs[n, j] [md]x[l, s], s = 0, 1 (as in trifocal)
        Qd = np.zeros((self.n, 2, 3))
        Qd[:, 0, 1], Qd[:, 0, 2] = 1.0, -md[:, 1]
        Qd[:, 1, 0], Qd[:, 1, 2] = -1.0, md[:, 0]
        self._F = (ms[:, None, :, None] * Qd[:, :, None, :])[:, None, :, :, None, :]
        self._M = _design_matrix(self.D, self.t)
        self.refine = refine
        self.iterations = iterations
        self.X_s = triangulate(ms, md, self.D, self.t) if refine else None
        # for the compiled twin (tensor/_kernels.py)
        self._ms, self._md = np.ascontiguousarray(ms), np.ascontiguousarray(md)
        self._X_k = np.ascontiguousarray(self.X_s) if refine else np.zeros((self.n, 3))

    def __call__(self, m_c, *, weights=None) -> DesignEstimate:
        """Estimate T_bar, Q_bar from the current points.

        Parameters
        ----------
        m_c : array-like, shape (N, 3)
            Current points, in the order of ``m_s`` and ``m_d``.
        weights : array-like, shape (N,), optional
            Per-point weights in [0, 1]: the rows of (3) of point i (and, with ``refine``,
            its two reprojection residuals and their Jacobian rows) are multiplied by
            ``w_i``. Points with ``w_i == 0`` take no part (their rows of ``m_c`` are not
            read, so they may be NaN); ``rms_reprojection`` is then over the others,
            unweighted. At least ``DESIGN_MIN_POINTS`` (6) weights must be non-zero.
            None: all points, weight 1.
        """
        if weights is None:
            m_c = np.asarray(m_c, float)
            if m_c.shape != (self.n, 3) or not np.isfinite(m_c).all():
                raise ValueError(f"m_c must be a finite ({self.n}, 3) array, got {m_c.shape}")
            mc = np.ascontiguousarray(m_c / m_c[:, 2:3])
            out = _kernels.run(_kernels.design_estimate, mc, self._ms, self._md, self._M,
                               self.D, self.t, self._X_k, self.refine, self.iterations,
                               _EPS_SMALL_ANGLE)
            if out is not None and out[6] == 0:
                return DesignEstimate(*out[:6])
            return self._estimate(mc, self._F, self.X_s, None)
        keep = check_weights(weights, self.n, DESIGN_MIN_POINTS, "DesignTensorEstimator")
        m_c = np.asarray(m_c, float)
        if m_c.shape != (self.n, 3):
            raise ValueError(f"m_c must be a ({self.n}, 3) array, got {m_c.shape}")
        m_c = _check_points("m_c", m_c[keep], 1)
        X_s = self.X_s[keep] if self.X_s is not None else None
        w = np.asarray(weights, float)[keep]
        return self._estimate(m_c / m_c[:, 2:3], self._F[keep], X_s, w)

    def _estimate(self, mc, F, X_s, w) -> DesignEstimate:
        """The estimate from the used points: mc (n, 3) with third coordinate 1, their
        factors F of (3) and X_s (n, 3) or None, weights w (n,) or None (all 1)."""
        n = len(mc)
        P = np.zeros((n, 2, 3))
        P[:, 0, 1], P[:, 0, 2] = -1.0, mc[:, 1]
        P[:, 1, 0], P[:, 1, 2] = 1.0, -mc[:, 0]
        A = (F * P[:, :, None, None, :, None]).reshape(4 * n, 27)
        B = A @ self._M
        if w is not None:
            B = B * np.repeat(w, 4)[:, None]
        # null vector of the 4N x 12 system from its 12 x 12 Gram matrix (noise, not rounding,
        # limits the accuracy here)
        ev, V = np.linalg.eigh(B.T @ B)
        if ev[1] <= _kernels.GRAM_NULL_TOL * ev[-1]:
            raise Degenerate("degenerate 12-unknown tensor system: points degenerate")
        x = V[:, 0]
        U, S, Wt = np.linalg.svd(x[:9].reshape(3, 3))
        if np.linalg.det(U @ Wt) < 0:  # the sign of the null vector: det(^cR_*) = +1
            x, Wt = -x, -Wt
        R = U @ Wt
        tau = x[9:] / S.mean()
        conditioning = float(np.sqrt(ev[1] / max(ev[0], 1e-300)))
        if self.refine:
            R, tau = self._gauss_newton(R, tau, mc, X_s, w)
        Y = X_s @ R.T + tau if X_s is not None else None
        rms = float(np.sqrt(np.mean((Y[:, :2] / Y[:, 2:3] - mc[:, :2]) ** 2))) if Y is not None \
            else float("nan")
        T_bar = tensor_from_poses(R, tau, self.D, self.t)
        return DesignEstimate(T_bar, auxiliary_tensor(T_bar, self.D), R, tau, conditioning, rms)

    def _gauss_newton(self, R, tau, mc, X, w):
        """Minimise sum w_i^2 |pi(R X_i + tau) - m_c,i|^2 over (R, tau), left perturbations
        (w None: all weights 1)."""
        n = len(X)
        rw = np.repeat(w, 2) if w is not None else None
        for _ in range(self.iterations):
            Y = X @ R.T + tau
            z = Y[:, 2]
            u = Y[:, :2] / z[:, None]
            r = (u - mc[:, :2]).ravel()
            # d pi / dY (2 x 3 per point)
            Jp = np.zeros((n, 2, 3))
            Jp[:, 0, 0] = Jp[:, 1, 1] = 1.0 / z
            Jp[:, :, 2] = -u / z[:, None]
            # dY = d_tau + dw x (R X) (left perturbation of R), R X = Y - tau
            RX = Y - tau
            J = np.concatenate([Jp, Jp @ -skew(RX)], axis=2).reshape(2 * n, 6)
            if rw is not None:
                r, J = r * rw, J * rw[:, None]
            delta = np.linalg.solve(J.T @ J, -J.T @ r)
            tau = tau + delta[:3]
            R = so3_exp(delta[3:]) @ R
        return R, tau
