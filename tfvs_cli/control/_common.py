"""Parameter checks and the pseudo-inverse shared by the controllers (private)."""

from __future__ import annotations

import math

import numpy as np

#: Relative singular-value threshold of :func:`pinv_solve`, the default ``svThreshold`` of
#: ViSP's ``vpMatrix::pseudoInverse`` (and of ``vpServo``).
PINV_RCOND = 1e-6


def positive(name: str, value) -> float:
    """``float(value)`` if it is finite and > 0, else ValueError naming the parameter."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"parameter {name!r} must be a number, got {value!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"parameter {name!r} must be finite and > 0, got {value!r}")
    return x


def choice(name: str, value, options: tuple[str, ...]) -> str:
    """``value`` if it is one of ``options``, else ValueError listing them."""
    if value not in options:
        raise ValueError(f"parameter {name!r} must be one of {options}, got {value!r}")
    return value


def pinv_solve(L, e, rcond: float = PINV_RCOND) -> np.ndarray:
    """Truncated Moore-Penrose solution ``x = L^+ e``, as ViSP's ``vpMatrix::pseudoInverse``.

    With the thin SVD ``L = U diag(s) V^T`` (``s`` decreasing), ``x = sum_k v_k (u_k^T e) / s_k``
    over the singular values ``s_k > rcond * s_max`` only; the others are treated as zero.
    ViSP does the same with ``svThreshold = 1e-6`` relative to the largest singular value
    (``vpMatrix::pseudoInverse``, used by ``vpServo::computeControlLaw``). A plain least-squares
    solve (``numpy.linalg.lstsq`` with ``rcond=None``, cut-off ~1e-15) instead divides by
    near-zero singular values: e.g. IBVS with the target 1e4 m away, where the translational
    columns of L scale as 1/Z, commands vz of thousands of m/s.

    For a full-rank, well-conditioned ``L`` (all ``s_k > rcond * s_max``) this is the
    least-squares / minimum-norm solution of ``L x = e``.

    Parameters
    ----------
    L : array-like, shape (M, N)
        Interaction matrix (any M, N).
    e : array-like, shape (M,)
        Error vector.
    rcond : float
        Relative threshold, >= 0: singular values ``<= rcond * s_max`` are dropped.

    Returns
    -------
    x : ndarray, shape (N,)
        Zero if ``L`` is zero.
    """
    L = np.asarray(L, dtype=float)
    e = np.asarray(e, dtype=float)
    if L.ndim != 2 or e.shape != (L.shape[0],):
        raise ValueError(f"L must be (M, N) and e (M,), got {L.shape} and {e.shape}")
    if not rcond >= 0:
        raise ValueError(f"rcond must be >= 0, got {rcond!r}")
    U, s, Vt = np.linalg.svd(L, full_matrices=False)
    if s.size == 0 or not s[0] > 0:
        return np.zeros(L.shape[1])
    keep = s > rcond * s[0]  # strict, as ViSP: sv[i] > maxsv * svThreshold
    return Vt[keep].T @ ((U[:, keep].T @ e) / s[keep])
