"""The controller interface: an observation in, a camera twist (v, w) out.

Kept apart as in ViSP's ``vs`` module: the task (constant data from teach-by-showing and
Algorithm 1), the per-frame observation, and the control law that maps one to a twist.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tfvs_cli.errors import TooFewPoints
from tfvs_cli.reference import Reference


@dataclass(frozen=True, eq=False)
class Task:
    """Constant data of one servoing task.

    Attributes
    ----------
    reference : Reference
        Output of Algorithm 1 (^dR_i, ^dt_i, ^dR_*, ^dt_*, m*, T_bar_d, Q_bar_d, elements).
    m_d, m_i : ndarray, shape (N, 3)
        Normalised points of the desired and initial views.
    Z_d : ndarray, shape (N,), optional
        Depths of the points in F_d, m, when a method is allowed to know them.
    d_T_i_true : ndarray, shape (4, 4), optional
        True pose of F_i in F_d (for the ``pbvs`` variant that uses the true pose).
    """

    reference: Reference
    m_d: np.ndarray
    m_i: np.ndarray
    Z_d: np.ndarray | None = None
    d_T_i_true: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Observation:
    """What a controller sees at frame k.

    Attributes
    ----------
    k : int
        Frame index.
    dt : float
        Frame period, s: the twist is held for this long.
    m_c : ndarray, shape (N, 3)
        Measured normalised points of the current view (rows in the order of ``Task.m_d``).
    Z_c : ndarray, shape (N,), optional
        True depths in F_c, m (only for methods configured to use them).
    c_T_d : ndarray, shape (4, 4), optional
        True pose of F_d in F_c (only for ``pbvs`` from the true pose).
    weights : ndarray, shape (N,), optional
        Partial visibility: each point's weight in [0, 1]; rows of ``m_c`` with weight 0 are
        not measured (NaN) and must not be used. None: every point is measured, weight 1
        (the controllers then run their unweighted code, bit for bit).
    """

    k: int
    dt: float
    m_c: np.ndarray
    Z_c: np.ndarray | None = None
    c_T_d: np.ndarray | None = None
    weights: np.ndarray | None = None


def visible_points(weights, n_min: int, m_c, fill) -> tuple[np.ndarray, np.ndarray]:
    """Check the usable point count and make the unmeasured rows finite.

    Parameters
    ----------
    weights : array-like, shape (N,)
        Weights in [0, 1] (``Observation.weights``).
    n_min : int
        The method's minimum number of points with a non-zero weight.
    m_c : array-like, shape (N, 3)
        Current points; rows of weight 0 may be NaN.
    fill : array-like, shape (N, 3)
        Finite stand-ins for the rows of weight 0 (they are multiplied by 0 downstream).

    Returns
    -------
    w : ndarray, shape (N,)
    m_c : ndarray, shape (N, 3)
        With the rows of weight 0 replaced by ``fill``.

    Raises
    ------
    TooFewPoints
        Fewer than ``n_min`` weights are > 0 ("k visible points, method needs n").
    """
    w = np.asarray(weights, dtype=float)
    m_c = np.asarray(m_c, dtype=float)
    if w.shape != (len(m_c),) or not (np.all(w >= 0) and np.all(w <= 1)):
        raise ValueError(f"weights must be ({len(m_c)},) in [0, 1], got shape {w.shape}")
    used = w > 0
    if int(used.sum()) < n_min:
        raise TooFewPoints(int(used.sum()), n_min)
    return w, np.where(used[:, None], m_c, np.asarray(fill, dtype=float))


@dataclass(frozen=True, eq=False)
class Diagnostics:
    """What a control step reports besides its twist, for the log and the tests.

    Attributes
    ----------
    e : ndarray, optional
        The method's error vector (its norm is ``ControlOutput.error``).
    e_T, e_Q : ndarray, shape (3,) and (6,), optional
        The tensor features of section 4 (the proposed method).
    d_star_hat : float, optional
        d̂* used in this step, m (36).
    T_bar : ndarray, shape (3, 3, 3), optional
        The normalised tensor T̄ of (25) estimated this frame.
    T_bar_col, Q_cols : ndarray, optional
        The column T̄_(1l) of e_T and the two Q̄ columns of e_Q (31).
    conditioning : float, optional
        s2/s1 of the tensor estimate (its degeneracy monitor).
    rms_reprojection : float, optional
        Reprojection rms of the design estimators, normalised units.
    degenerate : bool, optional
        The monitor judged this frame degenerate.
    n_points : int, optional
        Points used by the estimate.
    extra : dict
        Method-specific values (homography H, depth ratio rho, poses, ...).
    """

    e: np.ndarray | None = None
    e_T: np.ndarray | None = None
    e_Q: np.ndarray | None = None
    d_star_hat: float | None = None
    T_bar: np.ndarray | None = None
    T_bar_col: np.ndarray | None = None
    Q_cols: np.ndarray | None = None
    conditioning: float | None = None
    rms_reprojection: float | None = None
    degenerate: bool | None = None
    n_points: int | None = None
    extra: dict = field(default_factory=dict)

    def tensor(self) -> dict:
        """The tensor estimate's entries that are set (the ``/servo/tensor`` record)."""
        keys = ("T_bar", "T_bar_col", "Q_cols", "conditioning", "rms_reprojection",
                "degenerate", "n_points")
        return {k: getattr(self, k) for k in keys if getattr(self, k) is not None}


@dataclass(eq=False)
class ControlOutput:
    """A controller's answer for one frame.

    Attributes
    ----------
    twist : ndarray, shape (6,)
        (v, w) in the camera frame, m/s and rad/s.
    error : float
        Norm of the method's own error vector (used by the stop rule).
    diag : Diagnostics
    """

    twist: np.ndarray
    error: float
    diag: Diagnostics = field(default_factory=Diagnostics)


class Controller(Protocol):
    """A visual-servoing law. ``step`` may update internal state (e.g. d̂*, eq. 36).

    A controller with a Lyapunov function also provides
    ``lyapunov(out: ControlOutput, d_star: float) -> float`` (the proposed method's V of
    (39), given the true d* that only the simulator knows). A controller may also provide a
    lean twin of ``step``, ``step_twist(k, dt, m_c, Z_c, c_T_d) -> (twist, error)`` marked
    with :func:`lean_twin` (see :func:`twist_step`), and a batch form of that twin, the
    classmethod ``lockstep(ctls)``: None, or an object whose ``step(rows, dt, m_c, Z_c)``
    returns the twists (B, 6), errors and stepped flags of the controllers ``ctls[rows]``,
    each stepped as by ``step_twist`` or left out (the lockstep engine then calls
    ``step_twist``).
    """

    name: str

    def reset(self) -> None: ...

    def step(self, obs: Observation) -> ControlOutput: ...


def lean_twin(step):
    """Mark a method ``step_twist(k, dt, m_c, Z_c, c_T_d) -> (twist, error)`` as the lean
    twin of the ``step`` it is defined after: the twist and error of
    ``step(Observation(k, dt, m_c, Z_c, c_T_d))`` and the same state update, bit for bit
    (the same kernel calls with the same arguments), without the observation, the
    diagnostics and the argument checks; an observation it does not cover goes through
    ``step`` itself."""
    def mark(f):
        f.twin_of = step
        return f
    return mark


def twist_step(ctl):
    """``f(k, dt, m_c, Z_c, c_T_d) -> (twist, error)`` of a controller, for a loop that
    needs no diagnostics (the lockstep engine): its :func:`lean_twin` ``step_twist`` when the
    class's ``step`` is the one that twin was written for, else ``step`` on an
    :class:`Observation` (a controller without one, a subclass's or a replaced ``step``).

    ``m_c`` (N, 3) and ``Z_c`` (N,) are C-contiguous float64 arrays, ``dt`` a float, s.
    """
    lean = getattr(type(ctl), "step_twist", None)
    if lean is not None and getattr(lean, "twin_of", None) is type(ctl).step:
        return ctl.step_twist

    def step(k, dt, m_c, Z_c=None, c_T_d=None):
        u = ctl.step(Observation(k, dt, m_c, Z_c=Z_c, c_T_d=c_T_d, weights=None))
        return u.twist, u.error
    return step
