"""Method 2 of section 6.1: all 27 elements of the normalised tensor T_bar (section 2.3)."""

from __future__ import annotations

import numpy as np

from tfvs_cli.control._common import pinv_solve, positive
from tfvs_cli.control.base import ControlOutput, Diagnostics, Observation, Task, visible_points
from tfvs_cli.geometry import skew
from tfvs_cli.tensor import LinearTensorEstimator, TensorNormalizer
from tfvs_cli.tensor.trifocal import LINEAR_MIN_POINTS


def tensor_features(T_bar) -> np.ndarray:
    """``s = [T_(11); T_(12); T_(13); ...; T_(33)]`` of (4): the columns T_(jl), j outer, (27,)."""
    return np.asarray(T_bar, dtype=float).transpose(0, 2, 1).reshape(27)


def tensor_interaction(T_bar, d_R_s, d_star_hat: float) -> np.ndarray:
    """Interaction matrix (9) of ``s`` for T_bar: rows ``L_jl = [^dR_*(lj)/d̂* I, [T_bar_(jl)]x]``.

    (7) written for the normalised tensor by (28): ``d/dt T_bar_(jl) = ^dR_*(lj) v / d* +
    [T_bar_(jl)]x w`` (row l, column j of ^dR_*, docs/conventions.md, trap 1), with d*
    replaced by d̂*.

    Returns
    -------
    L : ndarray, shape (27, 6)
    """
    T_bar = np.asarray(T_bar, dtype=float)
    d_R_s = np.asarray(d_R_s, dtype=float)
    L = np.zeros((3, 3, 3, 6))  # (j, l, row, col)
    for j in range(3):
        for l in range(3):
            L[j, l, :, :3] = d_R_s[l, j] / d_star_hat * np.eye(3)
            L[j, l, :, 3:] = skew(T_bar[j][:, l])
    return L.reshape(27, 6)


class TensorAllController:
    """All tensor elements with the classical law (10): ``(v, w) = -k L_hat^+ (s - s_d)``.

    Each frame: T from (m*, m_c, m_d) by (3), T_bar by (25) (``normalize_tensors``, sign
    resolved), ``s`` of (4) for T_bar, ``s_d`` from T_bar_d (29), and ``L_hat`` of (7)-(9) at
    the current T_bar with the fixed approximation d̂* of d* (0.4 in the paper). ``L_hat^+``
    drops the singular values below 1e-6 of the largest, as ViSP's ``vpServo``
    (:func:`~tfvs_cli.control._common.pinv_solve`).

    Parameters
    ----------
    task : Task
    k : float
        Gain, 1/s.
    d_star_hat : float
        Fixed approximation of d* in the interaction matrix, m.

    Notes
    -----
    Partial visibility (``obs.weights``): the tensor comes from the weighted linear estimate
    (each point's equations of (3) scaled by its weight); 7 points with a non-zero weight are
    needed.
    """

    name = "tensor-all"
    #: Fewest points with a non-zero weight: the 27-unknown linear system (3).
    min_points = LINEAR_MIN_POINTS

    def __init__(self, task: Task, *, k: float = 0.3, d_star_hat: float = 0.4):
        self.task = task
        self.k = positive("k", k)
        self.d_star_hat = positive("d_star_hat", d_star_hat)
        self._s_d = tensor_features(task.reference.T_bar_d)
        ref = task.reference
        self._estimate = LinearTensorEstimator(ref.m_s, task.m_d)  # F*, F_d fixed
        self._normalize = TensorNormalizer(ref.d_R_s, ref.d_t_s)

    def reset(self) -> None:
        pass

    def step(self, obs: Observation) -> ControlOutput:
        ref = self.task.reference
        if obs.weights is None:
            T, info = self._estimate(obs.m_c, return_info=True)
        else:
            w, m_c = visible_points(obs.weights, self.min_points, obs.m_c, self.task.m_d)
            T, info = self._estimate(m_c, weights=w, return_info=True)
        T_bar, _ = self._normalize(T)
        e = tensor_features(T_bar) - self._s_d
        L = tensor_interaction(T_bar, ref.d_R_s, self.d_star_hat)
        twist = -self.k * pinv_solve(L, e)
        return ControlOutput(twist=twist, error=float(np.linalg.norm(e)),
                             diag=Diagnostics(e=e, T_bar=T_bar,
                                               conditioning=info.conditioning))
