"""Figures from kept trajectories: image trajectories (Figs. 4, 7, 10), camera paths in 3-D
(Figs. 3, 6, 9), control inputs (Figs. 5, 8, 11) and pose-error convergence.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tfvs_cli.reports.figures.style import COLORS, _figure, _once, _save, _style
from tfvs_cli.studies.metrics import pose_errors


def image_trajectories(trajs: list, path: Path, title: str) -> Path:
    """One panel per trajectory: each point's image path, circles initial, asterisks desired."""
    n = len(trajs)
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    fig = _figure(4.2 * cols, 3.4 * rows)
    for k, (label, tr) in enumerate(trajs):
        ax = fig.add_subplot(rows, cols, k + 1)
        w, h = tr["image_size"]
        ax.plot([0, w - 1, w - 1, 0, 0], [0, 0, h - 1, h - 1, 0], color="k", lw=0.8)
        uv = tr["uv"]
        for j in range(uv.shape[1]):
            ax.plot(uv[:, j, 0], uv[:, j, 1], lw=0.9, color=COLORS[j % len(COLORS)])
        ax.plot(tr["uv_i"][:, 0], tr["uv_i"][:, 1], "o", mfc="none", mec="b", ms=6,
                label="initial")
        ax.plot(tr["uv_d"][:, 0], tr["uv_d"][:, 1], "*", color="r", ms=7, label="desired")
        ax.set_xlim(-20, w + 20)
        ax.set_ylim(h + 20, -20)
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        if k == 0:
            ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def _camera(ax, T, color, size=0.08):
    o = T[:3, 3]
    for j, c in enumerate(("r", "g", "b")):
        e = o + size * T[:3, j]
        ax.plot([o[0], e[0]], [o[1], e[1]], [o[2], e[2]], color=c, lw=1.2)
    ax.scatter([o[0]], [o[1]], [o[2]], color=color, s=30, depthshade=False)


def camera_paths(trajs: list, path: Path, title: str, *, bold: str | None = None) -> Path:
    """3-D camera paths; blue dot the initial, red dot the desired camera (axes x r, y g, z b);
    grey the target points. ``bold`` names a trajectory drawn thicker (the nominal run)."""
    fig = _figure(6.5, 5.5)
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    tr0 = trajs[0][1]
    if "points_w" in tr0:
        X = tr0["points_w"]
        ax.scatter(X[:, 0], X[:, 1], X[:, 2], color="0.5", s=8, depthshade=False)
    seen: set = set()
    for k, (label, tr) in enumerate(trajs):
        P = tr["w_T_c"][:, :3, 3]
        c, lw, lab = _style(k, label, bold, len(trajs))
        lab = _once(lab, seen)
        ax.plot(P[:, 0], P[:, 1], P[:, 2], color=c, lw=lw * (1.1 if lw < 2 else 1.0),
                label=lab)
    _camera(ax, tr0["w_T_i"], "b")
    _camera(ax, tr0["w_T_d"], "r")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title, fontsize=10)
    return _save(fig, path)


def control_inputs(trajs: list, path: Path, title: str) -> Path:
    """v (m/s) and w (rad/s) against time, one row per trajectory."""
    n = len(trajs)
    fig = _figure(9.0, 1.9 * n + 0.6)
    for k, (label, tr) in enumerate(trajs):
        tw, t = tr["twist"], tr["t"]
        for c, (sl, name, unit) in enumerate(((slice(0, 3), "v", "m/s"),
                                              (slice(3, 6), "w", "rad/s"))):
            ax = fig.add_subplot(n, 2, 2 * k + c + 1)
            for j, axn in enumerate("xyz"):
                ax.plot(t, tw[:, sl][:, j], lw=0.9, label=f"{name}_{axn}")
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_ylabel(f"{name} ({unit})", fontsize=8)
            ax.set_title(label, fontsize=8, loc="left")
            if k == n - 1:
                ax.set_xlabel("t (s)")
            if k == 0:
                ax.legend(fontsize=7, ncol=3, loc="upper right")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def error_curves(trajs: list, path: Path, title: str, *, bold: str | None = None) -> Path:
    """Translation (m) and rotation (deg) error to the goal against time, log scale."""
    fig = _figure(9.0, 3.4)
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    seen: set = set()
    for k, (label, tr) in enumerate(trajs):
        et, er = pose_errors(tr["w_T_c"], tr["w_T_d"])
        frame = tr["frame"] if "frame" in tr else np.arange(len(et))
        t = frame * float(tr["dt"])
        c, lw, lab = _style(k, label, bold, len(trajs))
        lab = _once(lab, seen)
        ax1.semilogy(t, np.maximum(et, 1e-12), color=c, lw=lw, label=lab)
        ax2.semilogy(t, np.maximum(np.rad2deg(er), 1e-12), color=c, lw=lw)
    ax1.set_ylabel("|t - t_d| (m)")
    ax2.set_ylabel("rotation error (deg)")
    for ax in (ax1, ax2):
        ax.set_xlabel("t (s)")
        ax.grid(True, which="major", lw=0.3)
    ax1.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)
