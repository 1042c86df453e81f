"""Point transfer into the first view of a trifocal tensor, eq. (16)."""

from __future__ import annotations

import numpy as np

from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import skew


def transfer_point(T_star, m_i, m_d) -> np.ndarray:
    """Least-squares point of the first view given the second and third views, eq. (16).

    Solves ``[m_i]x (sum_j m_s[j] T*_(j)) [m_d]x = 0`` for ``m_s``: the nine equations are
    linear in m_s, and the solution is the right singular vector of the smallest singular
    value of the 9 x 3 system (Hartley 1997; Hartley & Zisserman 2003, section 15.3).

    Parameters
    ----------
    T_star : array-like, shape (3, 3, 3)
        Tensor among (F*, F_i, F_d), eq. (15).
    m_i, m_d : array-like, shape (3,) or (N, 3)
        Normalised homogeneous points in F_i and F_d.

    Returns
    -------
    m_s : ndarray, shape (3,) or (N, 3)
        Normalised homogeneous points of F* (third coordinate 1).

    Raises
    ------
    ValueError
        On bad shapes, non-finite input, or a point whose transfer is undefined (it lies on
        the baseline of F_i and F_d, or F_i and F_d share their centre).
    """
    T_star = np.asarray(T_star, dtype=float)
    m_i = np.asarray(m_i, dtype=float)
    m_d = np.asarray(m_d, dtype=float)
    single = m_i.ndim == 1
    m_i, m_d = np.atleast_2d(m_i), np.atleast_2d(m_d)
    if T_star.shape != (3, 3, 3):
        raise ValueError(f"T_star must have shape (3, 3, 3), got {T_star.shape}")
    if m_i.shape != m_d.shape or m_i.shape[1] != 3:
        raise ValueError(f"m_i and m_d must both have shape (N, 3), got {m_i.shape}, {m_d.shape}")
    if not (np.all(np.isfinite(m_i)) and np.all(np.isfinite(m_d)) and np.all(np.isfinite(T_star))):
        raise ValueError("transfer_point: non-finite input")
    # B[n, j] = [m_i]x T*_(j) [m_d]x, flattened: the columns of the (N, 9, 3) system.
    B = skew(m_i)[:, None] @ T_star[None] @ skew(m_d)[:, None]
    A = B.reshape(len(m_i), 3, 9).transpose(0, 2, 1)
    _, sv, Vt = np.linalg.svd(A)
    m_s = Vt[:, -1, :]
    if np.any(sv[:, -2] <= 1e-10 * sv[:, 0]) or np.any(np.abs(m_s[:, 2]) < 1e-12):
        raise Degenerate(
            "point transfer (16) is undefined for some points: they lie on the baseline, or "
            "F_i and F_d share their centre (pure rotation)"
        )
    m_s = m_s / m_s[:, 2:3]
    return m_s[0] if single else m_s
