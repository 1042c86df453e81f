"""Algorithm 1: the virtual reference view F* (section 3, and 6.2.2 for pure rotation)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tfvs_cli.errors import Degenerate
from tfvs_cli.tensor import (
    ErrorElements,
    RelativePose,
    estimate_tensor,
    normalize_tensors,
    relative_pose_from_views,
    select_error_elements,
    tensor_from_poses,
    transfer_point,
)
from tfvs_cli.tensor.twoview import PURE_ROTATION_THRESHOLD

#: ^dt_* used by the paper when ^dt_i = 0 (section 6.2.2), m.
PURE_ROTATION_D_T_S = (0.4, -0.3, -0.6)


@dataclass(frozen=True, eq=False)
class Reference:
    """Everything the controllers need from Algorithm 1.

    Attributes
    ----------
    pose : RelativePose
        ^dR_i, ^d t_i (unit) and how they were found (step 2).
    d_R_s, d_t_s : ndarray, shape (3, 3), (3,)
        Designed pose of F* in F_d (step 3); ``d_t_s`` in units of |^dt_i| (general case) or
        in metres (pure rotation, where ^dt_i = 0 gives no scale).
    i_R_s, i_t_s : ndarray
        Pose of F* in F_i, eq. (14).
    T_star : ndarray, shape (3, 3, 3)
        Tensor among (F*, F_i, F_d), eq. (15).
    m_s : ndarray, shape (N, 3)
        Points of the reference view, by transfer (16) or, if given, measured ("real").
    T_bar_d, Q_bar_d : ndarray, shape (3, 3, 3)
        Desired normalised tensors (29), estimated from the reference and desired views
        (equal to the closed form of (29) for exact data).
    elements : ErrorElements
        The tensor columns of Algorithm 2.
    virtual : bool
        False when ``m_s`` are real points captured at F*.
    """

    pose: RelativePose
    d_R_s: np.ndarray
    d_t_s: np.ndarray
    i_R_s: np.ndarray
    i_t_s: np.ndarray
    T_star: np.ndarray
    m_s: np.ndarray
    T_bar_d: np.ndarray
    Q_bar_d: np.ndarray
    elements: ErrorElements
    virtual: bool


def design_reference_pose(
    pose: RelativePose,
    *,
    d_R_s=None,
    t_scale: float = -0.5,
    d_t_s=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Step 3 of Algorithm 1: ^dR_* (default ^dR_i) and ^d t_* (default -0.5 ^d t_i).

    In the pure-rotation case ^d t_i = 0 and ``d_t_s`` defaults to the paper's
    [0.4, -0.3, -0.6] m (section 6.2.2).
    """
    R = pose.d_R_i if d_R_s is None else np.asarray(d_R_s, dtype=float)
    if d_t_s is not None:
        t = np.asarray(d_t_s, dtype=float)
    elif pose.case == "pure_rotation":
        t = np.array(PURE_ROTATION_D_T_S)
    else:
        t = t_scale * pose.d_t_i
    if not np.linalg.norm(t) > 0:
        raise Degenerate("the designed ^dt_* is zero: F* would coincide with F_d")
    return R, t


def generate_reference(
    m_i,
    m_d,
    *,
    d_R_s=None,
    t_scale: float = -0.5,
    d_t_s=None,
    m_s_real=None,
    pose: RelativePose | None = None,
    pure_rotation_threshold: float = PURE_ROTATION_THRESHOLD,
) -> Reference:
    """Algorithm 1: from the initial and desired views to the reference view F*.

    Parameters
    ----------
    m_i, m_d : array-like, shape (N, 3)
        Normalised homogeneous points in F_i and F_d.
    d_R_s, t_scale, d_t_s
        The design of step 3, see :func:`design_reference_pose`.
    m_s_real : array-like, shape (N, 3), optional
        Points really captured at F*, replacing the transfer of step 6 (the "real points"
        variant of section 6.2.1; needed when ^dt_i = 0, where the transfer is undefined).
    pose : RelativePose, optional
        Replace steps 1-2 (e.g. a deliberately coarse ^dR_i, ^dt_i, section 6.2.3).

    Returns
    -------
    Reference

    Raises
    ------
    ValueError
        On degenerate views, or a pure rotation without ``m_s_real`` (the virtual points of
        (16) depend on depths that two views with a common centre do not observe).
    """
    m_i = np.asarray(m_i, dtype=float)
    m_d = np.asarray(m_d, dtype=float)
    if pose is None:
        pose = relative_pose_from_views(m_i, m_d, pure_rotation_threshold=pure_rotation_threshold)
    R_s, t_s = design_reference_pose(pose, d_R_s=d_R_s, t_scale=t_scale, d_t_s=d_t_s)
    i_R_s = pose.d_R_i.T @ R_s  # (14)
    i_t_s = pose.d_R_i.T @ (t_s - pose.d_t_i)
    T_star = tensor_from_poses(i_R_s, i_t_s, R_s, t_s)  # (15)
    if m_s_real is not None:
        m_s = np.asarray(m_s_real, dtype=float)
        if m_s.shape != m_d.shape:
            raise ValueError(f"m_s_real must have shape {m_d.shape}, got {m_s.shape}")
        m_s = m_s / m_s[:, 2:3]
    elif pose.case == "pure_rotation":
        raise Degenerate(
            "^dt_i = 0 (pure rotation): the virtual points (16) are undefined because F_i and "
            "F_d share their centre; capture real reference points at F* (m_s_real)"
        )
    else:
        m_s = transfer_point(T_star, m_i, m_d)  # (16)
    # T_bar_d, Q_bar_d "from the desired and reference images" (section 4.2): the tensor
    # estimated with the current view equal to the desired one. Then e = 0 exactly when the
    # current image equals the desired image, whatever noise the taught views carry; the closed
    # form (29) would instead move the equilibrium away from the desired image.
    T_bar_d, Q_bar_d = normalize_tensors(estimate_tensor(m_s, m_d, m_d), R_s, t_s)
    return Reference(pose, R_s, t_s, i_R_s, i_t_s, T_star, m_s, T_bar_d, Q_bar_d,
                     select_error_elements(R_s, t_s), m_s_real is None)
