"""A geodesic rotation feature derived from the tensor (an option beside (31), not the paper's).

By (27) and (30) every column of the normalised auxiliary tensor is a multiple of one column
of ^cR_*: ``Q_bar_(jl) = c[j, l] ^cR_*(:, j)`` with ``c[j, l] = t^T [^dR_*(:, j)]x e_l`` for
the unit ``t = ^dt_* / d*``, known from the design. The rotation is therefore read off Q_bar
without the scale d*, projected onto SO(3), and composed with the design into
``^dR_c = ^dR_* (^cR_*)^T``. The feature is its θu vector (docs/geodesic_rotation.md):
with ``w = -k2 θu`` the camera turns about a fixed axis along the geodesic, where (31)'s
``w = -k2 L_Q^+ e_Q`` follows the gradient of a weighted chordal distance (a1 != a2).
"""

from __future__ import annotations

import numpy as np

from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import skew, so3_log


def rotation_coefficients(d_R_s, d_t_s) -> np.ndarray:
    """``c[j, l] = t^T [^dR_*(:, j)]x e_l`` (unit t), so that ``Q_bar_(jl) = c[j, l] ^cR_*(:, j)``.

    Parameters
    ----------
    d_R_s, d_t_s : array-like, shape (3, 3), (3,)
        The design of Algorithm 1 (only the direction of ``d_t_s`` matters).

    Returns
    -------
    c : ndarray, shape (3, 3)
        Row j: the coefficients of slice j. Its norm is |t x ^dR_*(:, j)| = sin of the angle
        between t and that column, so at least two rows are non-zero.
    """
    t = np.asarray(d_t_s, dtype=float)
    norm = np.linalg.norm(t)
    if not norm > 0:
        raise Degenerate("d_t_s must be non-zero (d* = 0 makes (25) undefined)")
    return t @ skew(np.asarray(d_R_s, dtype=float).T) / norm


def project_to_so3(A) -> np.ndarray:
    """The rotation nearest to ``A`` in the Frobenius norm: ``U diag(1, 1, det(U V^T)) V^T``.

    Parameters
    ----------
    A : array-like, shape (3, 3)

    Returns
    -------
    R : ndarray, shape (3, 3)
        Maximises ``trace(R^T A)`` over SO(3).
    """
    U, _, Vt = np.linalg.svd(np.asarray(A, dtype=float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


class GeodesicRotation:
    """``^cR_*`` from Q_bar by least squares on (30), and the feature θu(^dR_c).

    ``GeodesicRotation(d_R_s, d_t_s)(Q_bar)`` returns ``(theta_u, c_R_s)``.

    The estimate minimises ``sum_j |Q_bar_(j) - R e_j c_j^T|^2`` over R in SO(3), i.e.
    maximises ``trace(R^T A)`` with ``A(:, j) = Q_bar_(j) c_j`` (``c_j`` the row j of
    :func:`rotation_coefficients`): :func:`project_to_so3` of A. Slices whose coefficients
    are small (t nearly parallel to ^dR_*(:, j)) weigh little, by |c_j|^2.

    Parameters
    ----------
    d_R_s, d_t_s : array-like, shape (3, 3), (3,)
        The design of Algorithm 1.
    """

    def __init__(self, d_R_s, d_t_s):
        self.d_R_s = np.asarray(d_R_s, dtype=float)
        if self.d_R_s.shape != (3, 3):
            raise ValueError(f"d_R_s must have shape (3, 3), got {self.d_R_s.shape}")
        self.c = rotation_coefficients(self.d_R_s, d_t_s)
        if np.sort(np.linalg.norm(self.c, axis=1))[1] < 1e-6:
            raise Degenerate("d_t_s is parallel to two columns of d_R_s: ^cR_* is not "
                             "observable from Q_bar")

    def rotation(self, Q_bar) -> np.ndarray:
        """``^cR_*`` (3, 3) from Q_bar (3, 3, 3), eq. (30) by least squares on SO(3)."""
        Q_bar = np.asarray(Q_bar, dtype=float)
        if Q_bar.shape != (3, 3, 3):
            raise ValueError(f"Q_bar must have shape (3, 3, 3), got {Q_bar.shape}")
        A = np.einsum("jkl,jl->kj", Q_bar, self.c)
        return project_to_so3(A)

    def __call__(self, Q_bar) -> tuple[np.ndarray, np.ndarray]:
        """Feature ``θu(^dR_c)`` (3,), rad, with ``^dR_c = ^dR_* ^cR_*^T``, and ``^cR_*``.

        ``θu(^dR_c)`` is the rotation of F_c in F_d (the θu of ``^{c*}R_c`` in Chaumette &
        Hutchinson 2006's PBVS); ``d/dt θu = L_θu w`` with ``L_θu θu = θu``.
        """
        c_R_s = self.rotation(Q_bar)
        return so3_log(self.d_R_s @ c_R_s.T), c_R_s
