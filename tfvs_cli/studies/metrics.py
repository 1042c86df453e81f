"""Per-run metrics of a closed loop, from its trajectory (section 6.1 comparison criteria).

Every function takes plain arrays so that it can be checked by hand on a synthetic
trajectory. :func:`run_metrics` gathers them into the flat row of ``runs.csv``.

Conventions: positions are camera centres in the world (target) frame, m; twists are
(v, w) in the camera frame, held for one frame period ``dt``; the rotation needed is the
theta-u vector of ^dR_i (its axis has the same coordinates in F_i and F_d).
"""

from __future__ import annotations

import numpy as np

from tfvs_cli.geometry import so3_log

#: Axis of the theta-u vector of ^dR_i below which (rad) no rotation about it is needed.
UNNEEDED_AXIS_TOL = 1e-6



def path_length(positions) -> float:
    """Length of the polyline through ``positions`` (K, 3), m."""
    p = np.asarray(positions, dtype=float)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def straight_line(p_start, p_goal) -> float:
    """Straight-line distance from the start to the goal, m."""
    return float(np.linalg.norm(np.asarray(p_goal, float) - np.asarray(p_start, float)))


def path_ratio(length: float, straight: float) -> float:
    """Path length over straight-line distance (1 = straight); NaN without translation."""
    return float(length / straight) if straight > 1e-12 else float("nan")


def line_deviation(positions, p_start, p_goal) -> float:
    """Largest distance of the path from the straight segment start-goal, m."""
    p = np.asarray(positions, dtype=float)
    a, b = np.asarray(p_start, float), np.asarray(p_goal, float)
    if len(p) == 0:
        return float("nan")
    ab = b - a
    L2 = float(ab @ ab)
    s = np.zeros(len(p)) if L2 == 0 else np.clip((p - a) @ ab / L2, 0.0, 1.0)
    return float(np.max(np.linalg.norm(p - (a + s[:, None] * ab), axis=1)))


def translation_overshoot(positions, p_start, p_goal) -> float:
    """How far the path passes beyond the goal along the start-goal direction, as a fraction
    of the straight-line distance (0 = no overshoot); NaN without translation."""
    p = np.asarray(positions, dtype=float)
    a, b = np.asarray(p_start, float), np.asarray(p_goal, float)
    L = float(np.linalg.norm(b - a))
    if L <= 1e-12 or len(p) == 0:
        return float("nan")
    u = (b - a) / L
    beyond = (p - b) @ u  # > 0 past the goal
    return float(max(0.0, np.max(beyond)) / L)


def rotation_error_vectors(w_T_c, w_T_d) -> np.ndarray:
    """θu of ^dR_c = w_R_d^T w_R_c for each pose (K, 4, 4), rad, shape (K, 3).

    Vectorised: θu = θ / (2 sin θ) vee(R - R^T) with θ = atan2(sin, cos); where θ > 3 rad the
    skew part is too small for that, and :func:`tfvs_cli.geometry.so3_log` is used.
    """
    w_T_c = np.asarray(w_T_c, float).reshape(-1, 4, 4)
    R = np.einsum("ji,kjl->kil", w_T_d[:3, :3], w_T_c[:, :3, :3])
    v = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                        R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.linalg.norm(v, axis=1)
    theta = np.arctan2(s, 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0))
    scale = np.where(s > 1e-12, theta / np.where(s > 1e-12, s, 1.0), 1.0)
    out = v * scale[:, None]
    for k in np.flatnonzero(theta > 3.0):
        out[k] = so3_log(R[k])
    return out


def rotation_overshoot(theta_u, theta_u0, tol: float = UNNEEDED_AXIS_TOL) -> float:
    """Largest overshoot of a rotation-error component past zero, deg.

    For each axis j with a needed rotation (|θu0_j| >= ``tol``), how far θu_j(t) goes to the
    other side of zero: max_t max(0, -sign(θu0_j) θu_j(t)); the largest over the axes (0 =
    every component approached zero from its own side; NaN if no axis needed rotation). The
    overshoot of Method 1 in r_z (the paper's Figs. 10-11) is such a sign change.

    Parameters
    ----------
    theta_u : array-like, shape (K, 3)
        θu of ^dR_c along the run, rad (:func:`rotation_error_vectors`).
    theta_u0 : array-like, shape (3,)
        θu of ^dR_i, rad.
    """
    th = np.asarray(theta_u, float).reshape(-1, 3)
    th0 = np.asarray(theta_u0, float)
    axes = np.flatnonzero(np.abs(th0) >= tol)
    if len(axes) == 0 or len(th) == 0:
        return float("nan")
    past = -np.sign(th0[axes]) * th[:, axes]
    return float(np.rad2deg(max(0.0, float(past.max()))))


def unneeded_axes(theta_u, tol: float = UNNEEDED_AXIS_TOL) -> tuple[int, ...]:
    """Axes (0, 1, 2 = x, y, z) about which the initial rotation error has no component."""
    return tuple(int(j) for j in np.flatnonzero(np.abs(np.asarray(theta_u, float)) < tol))


def rotation_about_axes(twist, dt: float, axes) -> float:
    """Integral of sum_j |w_j| dt over the given axes (rad); the twist is held for ``dt``."""
    tw = np.asarray(twist, dtype=float).reshape(-1, 6)
    axes = list(axes)
    if not axes or len(tw) == 0:
        return 0.0
    return float(np.sum(np.abs(tw[:, 3 + np.array(axes)])) * dt)


def rotation_path(twist, dt: float) -> float:
    """Integral of |w| dt (rad): the total angle turned."""
    tw = np.asarray(twist, dtype=float).reshape(-1, 6)
    return float(np.sum(np.linalg.norm(tw[:, 3:], axis=1)) * dt)


def min_border_distance(uv, width: int, height: int) -> float:
    """Closest approach of any point to the image border over a trajectory (K, N, 2), px.

    Same convention as :meth:`tfvs_cli.geometry.PinholeCamera.border_distance`: the border
    pixels are u = 0, u = width - 1, v = 0, v = height - 1; negative outside.
    """
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    if len(uv) == 0:
        return float("nan")
    d = np.minimum.reduce([uv[:, 0], width - 1 - uv[:, 0], uv[:, 1], height - 1 - uv[:, 1]])
    return float(d.min())


def settle_time(t, e_trans, e_rot, tol_trans: float, tol_rot: float) -> float:
    """First time after which the pose errors stay within the tolerances until the end (s);
    NaN if the final pose is outside them."""
    t = np.asarray(t, float)
    ok = (np.asarray(e_trans) <= tol_trans) & (np.asarray(e_rot) <= tol_rot)
    if len(ok) == 0 or not ok[-1]:
        return float("nan")
    bad = np.flatnonzero(~ok)
    return float(t[0] if len(bad) == 0 else t[bad[-1] + 1])


def pose_errors(w_T_c, w_T_d) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (rad) error of each pose (K, 4, 4) to the goal."""
    w_T_c = np.asarray(w_T_c, float).reshape(-1, 4, 4)
    et = np.linalg.norm(w_T_c[:, :3, 3] - w_T_d[:3, 3], axis=1)
    R = np.einsum("ji,kjl->kil", w_T_d[:3, :3], w_T_c[:, :3, :3])  # ^dR_c of every pose
    # atan2(sin, cos) is accurate at every angle (arccos of the trace is not near 0 and pi)
    s = 0.5 * np.linalg.norm(np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                                       R[:, 1, 0] - R[:, 0, 1]], axis=1), axis=1)
    c = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    return et, np.arctan2(s, c)


def signed_final_error(w_T_f, w_T_d) -> dict:
    """Final positioning error as the paper's 6.2.3 vector: t_f - t_d (world, m) and the
    theta-u vector of ^dR_f (deg)."""
    dt = np.asarray(w_T_f[:3, 3] - w_T_d[:3, 3], float)
    r = np.rad2deg(so3_log(w_T_d[:3, :3].T @ w_T_f[:3, :3]))
    return {"final_dx_m": dt[0], "final_dy_m": dt[1], "final_dz_m": dt[2],
            "final_rx_deg": r[0], "final_ry_deg": r[1], "final_rz_deg": r[2]}


def run_metrics(summary: dict, trajectory: dict, scenario, stop) -> dict:
    """The flat metrics row of one run.

    Parameters
    ----------
    summary : dict
        :attr:`tfvs_cli.pipeline.servo.ServoResult.summary`.
    trajectory : dict
        :attr:`~tfvs_cli.pipeline.servo.ServoResult.trajectory` (``keep_trajectory=True``).
    scenario : tfvs_cli.world.scenario.Scenario
    stop : tfvs_cli.config.scenario.StopConfig
        The scenario's ``stop`` section (success thresholds for the settle time).

    Returns
    -------
    dict
        Keys from :data:`tfvs_cli.config.columns.METRIC_COLUMNS` (all but ``path_deviation_m``).
    """
    w_T_d, w_T_i = scenario.w_T_d, scenario.w_T_i
    poses = np.asarray(trajectory.get("w_T_c", np.zeros((0, 4, 4))), float).reshape(-1, 4, 4)
    final = np.asarray(trajectory.get("w_T_c_final", w_T_i), float)
    path_poses = np.concatenate([poses, final[None]]) if len(poses) else final[None]
    P = path_poses[:, :3, 3]
    # The path starts at F_i even when the first frame failed.
    P = np.concatenate([w_T_i[None, :3, 3], P]) if not len(poses) else P
    twist = np.asarray(trajectory.get("twist", np.zeros((0, 6))), float).reshape(-1, 6)
    dt = scenario.dt
    theta_i = so3_log(scenario.d_T_i[:3, :3])
    axes = unneeded_axes(theta_i)
    length = path_length(P)
    straight = straight_line(w_T_i[:3, 3], w_T_d[:3, 3])
    et, er = pose_errors(path_poses, w_T_d)
    tt = np.arange(len(path_poses)) * dt
    uv = trajectory.get("uv")
    cam = scenario.camera
    border = (min_border_distance(uv, cam.width, cam.height)
              if uv is not None and len(uv) else summary["min_border_distance_px"])
    fe = summary["final_feature_error"]
    row = {
        "converged": bool(summary["converged"]),
        "status": summary["status"],
        "message": summary["message"],
        "iterations": int(summary["iterations"]),
        "time_s": float(summary["time_s"]),
        "settle_time_s": settle_time(tt, et, er, stop.success_translation_m,
                                     np.deg2rad(stop.success_rotation_deg)),
        "path_length_m": length,
        "straight_line_m": straight,
        "path_ratio": path_ratio(length, straight),
        "line_deviation_m": line_deviation(P, w_T_i[:3, 3], w_T_d[:3, 3]),
        "translation_overshoot": translation_overshoot(P, w_T_i[:3, 3], w_T_d[:3, 3]),
        "rotation_overshoot_deg": rotation_overshoot(rotation_error_vectors(path_poses, w_T_d),
                                                     theta_i),
        "rotation_path_rad": rotation_path(twist, dt),
        "rotation_needed_rad": float(np.linalg.norm(theta_i)),
        "unneeded_rotation_rad": rotation_about_axes(twist, dt, axes) if axes else float("nan"),
        "unneeded_axes": "".join("xyz"[j] for j in axes),
        "min_border_distance_px": float(border),
        "max_speed_m_s": float(np.max(np.linalg.norm(twist[:, :3], axis=1))) if len(twist)
        else float("nan"),
        "max_rate_rad_s": float(np.max(np.linalg.norm(twist[:, 3:], axis=1))) if len(twist)
        else float("nan"),
        "err_T": float(fe["err_T"]),
        "err_R": float(fe["err_R"]),
        "err_I": float(fe["err_I"]),
        "final_feature_error_px": float(summary["final_feature_error_px"]),
        "final_translation_error_m": float(summary["final_translation_error_m"]),
        "final_rotation_error_rad": float(summary["final_rotation_error_rad"]),
    }
    row.update({k: float(v) for k, v in signed_final_error(final, w_T_d).items()})
    row["wall_s"] = float(summary["wall_s"])
    return row


def path_deviation(path, nominal) -> float:
    """Largest distance from a point of ``path`` (K, 3) to the polyline ``nominal`` (M, 3), m:
    how far a perturbed camera path strays from the nominal one (Fig. 15)."""
    p = np.asarray(path, float)
    q = np.asarray(nominal, float)
    if len(p) == 0 or len(q) == 0:
        return float("nan")
    # Smooth paths: a few hundred samples of the path bound the maximum to well under a mm.
    p = p[np.unique(np.r_[np.linspace(0, len(p) - 1, min(len(p), 400)).astype(int)])]
    if len(q) == 1:
        return float(np.max(np.linalg.norm(p - q[0], axis=1)))
    a, b = q[:-1], q[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    worst = 0.0
    # Chunks bound the (K, M) temporaries.
    for s in range(0, len(p), 256):
        pc = p[s:s + 256]
        u = np.clip(np.einsum("kmi,mi->km", pc[:, None, :] - a[None], ab) / L2, 0.0, 1.0)
        closest = a[None] + u[..., None] * ab[None]
        d = np.linalg.norm(pc[:, None, :] - closest, axis=2).min(axis=1)
        worst = max(worst, float(d.max()))
    return worst
