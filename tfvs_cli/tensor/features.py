"""Auxiliary tensor (17), normalisation (25), Algorithm 2 and the error system (31)-(34).

All functions take the designed pose of F* in F_d, ``d_R_s`` and ``d_t_s``; only the
direction of ``d_t_s`` matters (the normalised tensors carry the unknown scale d*).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import skew
from tfvs_cli.tensor import _kernels

_F64 = np.dtype(np.float64)


def _f64(a) -> np.ndarray:
    """``a`` as a float64 array, without a call when it is one already (a per-frame path:
    ``np.asarray`` costs 0.25 us even then)."""
    return a if type(a) is np.ndarray and a.dtype is _F64 else np.asarray(a, dtype=float)


def auxiliary_tensor(T, d_R_s) -> np.ndarray:
    """Auxiliary tensor ``Q_(j) = T_(j) [d_R_s(:, j)]x``, eq. (17)-(18).

    Parameters
    ----------
    T : array-like, shape (3, 3, 3)
        Trifocal tensor (any scale).
    d_R_s : array-like, shape (3, 3)

    Returns
    -------
    Q : ndarray, shape (3, 3, 3)
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (3, 3, 3):
        raise ValueError(f"T must have shape (3, 3, 3), got {T.shape}")
    return T @ skew(np.asarray(d_R_s, dtype=float).T)


def _q_coefficients(d_R_s, d_t_s) -> np.ndarray:
    """``c[j, l] = t^T [d_R_s(:, j)]x e_l`` for the unit ``t = d_t_s / |d_t_s|``, so that
    ``Q_bar_(jl) = c[j, l] c_R_s(:, j)`` by (27) and (30)."""
    t = np.asarray(d_t_s, dtype=float)
    norm = np.linalg.norm(t)
    if not norm > 0:
        raise Degenerate("d_t_s must be non-zero (d* = 0 makes (25) undefined)")
    return t @ skew(np.asarray(d_R_s, dtype=float).T) / norm  # (j, l)


class TensorNormalizer:
    """Eq. (17) and (25) for a fixed design ^dR_*, ^dt_*: ``TensorNormalizer(d_R_s, d_t_s)(T)``.

    The skew matrices [^dR_*(:, j)]x of (17) and the coefficients of (30) used to resolve the
    sign are computed once; :func:`normalize_tensors` is the one-shot form.
    """

    def __init__(self, d_R_s, d_t_s):
        d_R_s = np.asarray(d_R_s, dtype=float)
        self._S = np.ascontiguousarray(skew(d_R_s.T))  # S[j] = [d_R_s(:, j)]x
        c = _q_coefficients(d_R_s, d_t_s)
        self._w = c / np.sum(c * c, axis=1, keepdims=True)  # least-squares weights of (30)

    def __call__(self, T) -> tuple[np.ndarray, np.ndarray]:
        T = _f64(T)
        if T.shape != (3, 3, 3):
            raise ValueError(f"T must have shape (3, 3, 3), got {T.shape}")
        out = _kernels.run(_kernels.normalize, T, self._S, self._w)
        if out is not None and out[2] == 0:
            return out[0], out[1]
        Q = T @ self._S
        f = Q.ravel()
        scale2 = 0.5 * (f @ f)
        if not scale2 > 0:
            raise Degenerate("the auxiliary tensor vanishes: cannot normalise (25)")
        # least-squares columns of c_R_s from Q (30), up to the common sign of lambda
        (a, b, c), (d, e, f_), (g, h, i) = (Q @ self._w[:, :, None])[:, :, 0].tolist()
        det = a * (e * i - f_ * h) - b * (d * i - f_ * g) + c * (d * h - e * g)
        f = (1.0 if det >= 0 else -1.0) / np.sqrt(scale2)
        return T * f, Q * f


def normalize_tensors(T, d_R_s, d_t_s) -> tuple[np.ndarray, np.ndarray]:
    """Normalised tensors ``T_bar = T / (lambda d*)``, ``Q_bar = Q / (lambda d*)``, eq. (25).

    (25) divides by ``sqrt(1/2 sum Q^2) = |lambda| d*`` by identity (24), which leaves the
    sign of lambda. It is resolved so that the columns of ^cR_* read off Q_bar by (30) form a
    proper rotation (det > 0), docs/conventions.md, trap 3.

    Parameters
    ----------
    T : array-like, shape (3, 3, 3)
        Estimated tensor T_lambda, any scale and sign.
    d_R_s, d_t_s : array-like, shape (3, 3), (3,)
        Designed pose of F* in F_d; only the direction of ``d_t_s`` is used.

    Returns
    -------
    T_bar, Q_bar : ndarray, shape (3, 3, 3)
    """
    return TensorNormalizer(d_R_s, d_t_s)(T)


@dataclass(frozen=True)
class ErrorElements:
    """Which tensor columns form the errors (Algorithm 2, made well conditioned).

    Indices are 0-based: ``e_T`` uses column ``l`` of T_bar[0] (the paper's T_bar_(1,l+1)),
    ``e_Q`` uses column ``l1`` of Q_bar[0] and column ``l2`` of Q_bar[1].

    Attributes
    ----------
    l, l1, l2 : int
    r : float
        ``d_R_s[l, 0]``, the paper's ^dR_*(l1): the coefficient of v/d* in d/dt T_bar_(1l)
        (28) and the divisor of the law (35).
    a1, a2 : float
        ``(t^T [d_R_s(:,0)]x e_l1)^2`` and ``(t^T [d_R_s(:,1)]x e_l2)^2`` for the unit t, eq. (47):
        the squared norms of Q_bar_(1 l1) and Q_bar_(2 l2).
    """

    l: int
    l1: int
    l2: int
    r: float
    a1: float
    a2: float


#: Minimal relative gap |a1 - a2| / max(a1, a2) required by Algorithm 2 (a1 != a2, (47)).
A_GAP_TOL = 1e-3


def select_error_elements(d_R_s, d_t_s) -> ErrorElements:
    """Algorithm 2 with "!= 0" read as "well conditioned" (docs/conventions.md, traps 1-2).

    * ``e_T``: the column ``l`` of T_bar_(1) maximising ``|d_R_s[l, 0]|`` (the coefficient of
      v in (28) for j = 1 is ^dR_*(l1), row l, column 1; the printed ^dR_*(1l) is a typo that
      makes the loop diverge for l != 1).
    * ``e_Q``: the pair (l1, l2) maximising min(a1, a2) among pairs with a1 != a2 (relative gap
      at least ``A_GAP_TOL``), so that rotation stays observable under noise.

    Parameters
    ----------
    d_R_s, d_t_s : array-like, shape (3, 3), (3,)

    Returns
    -------
    ErrorElements
    """
    d_R_s = np.asarray(d_R_s, dtype=float)
    c = _q_coefficients(d_R_s, d_t_s)
    a = c * c  # a[j, l]
    l = int(np.argmax(np.abs(d_R_s[:, 0])))
    best, best_score = None, -1.0
    for l1 in range(3):
        for l2 in range(3):
            a1, a2 = a[0, l1], a[1, l2]
            score = min(a1, a2)
            if abs(a1 - a2) < A_GAP_TOL * max(a1, a2):
                continue
            if score > best_score:
                best, best_score = (l1, l2), score
    if best is None or best_score <= 1e-12:
        raise Degenerate(
            "Algorithm 2 found no admissible Q columns: d_t_s is (nearly) collinear with "
            "d_R_s(:, 1) or d_R_s(:, 2), or a1 = a2 for every pair; redesign ^dt_*"
        )
    l1, l2 = best
    return ErrorElements(l, l1, l2, float(d_R_s[l, 0]), float(a[0, l1]), float(a[1, l2]))


def desired_tensors(d_R_s, d_t_s) -> tuple[np.ndarray, np.ndarray]:
    """Desired normalised tensors T_bar_d, Q_bar_d of (29): the current view equal to F_d.

    Returns
    -------
    T_bar_d, Q_bar_d : ndarray, shape (3, 3, 3)
    """
    d_R_s = np.asarray(d_R_s, dtype=float)
    t = np.asarray(d_t_s, dtype=float)
    t = t / np.linalg.norm(t)
    T_d = np.empty((3, 3, 3))
    for j in range(3):
        T_d[j] = np.outer(d_R_s[:, j], t) - np.outer(t, d_R_s[:, j])
    return T_d, auxiliary_tensor(T_d, d_R_s)


def error_features(T_bar, Q_bar, T_bar_d, Q_bar_d, sel: ErrorElements):
    """Errors e_T (3,), e_Q (6,) of (31) and the interaction matrix L_Q (6, 3) of (34).

    ``e_T = T_bar_(1l) - T_bar_d(1l)``, ``e_Q = [Q_bar_(1l1) - ...; Q_bar_(2l2) - ...]`` and
    ``L_Q = [[Q_bar_(1l1)]x; [Q_bar_(2l2)]x]`` so that ``d/dt e_Q = L_Q w`` (28), (33).

    Returns
    -------
    e_T : ndarray, shape (3,)
    e_Q : ndarray, shape (6,)
    L_Q : ndarray, shape (6, 3)
    """
    T_bar, Q_bar, T_bar_d, Q_bar_d = _f64(T_bar), _f64(Q_bar), _f64(T_bar_d), _f64(Q_bar_d)
    if T_bar.shape == Q_bar.shape == T_bar_d.shape == Q_bar_d.shape == (3, 3, 3):
        out = _kernels.run(_kernels.features, T_bar, Q_bar, T_bar_d, Q_bar_d, sel.l, sel.l1,
                           sel.l2)
        if out is not None:
            return out
    q1 = Q_bar[0][:, sel.l1]
    q2 = Q_bar[1][:, sel.l2]
    e_T = T_bar[0][:, sel.l] - T_bar_d[0][:, sel.l]
    e_Q = np.concatenate([q1 - Q_bar_d[0][:, sel.l1], q2 - Q_bar_d[1][:, sel.l2]])
    (x1, y1, z1), (x2, y2, z2) = q1.tolist(), q2.tolist()
    L_Q = np.array([[0.0, -z1, y1], [z1, 0.0, -x1], [-y1, x1, 0.0],  # [q1]x
                    [0.0, -z2, y2], [z2, 0.0, -x2], [-y2, x2, 0.0]])  # [q2]x
    return e_T, e_Q, L_Q
