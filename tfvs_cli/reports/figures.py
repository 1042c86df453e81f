"""Study figures (matplotlib, Agg canvas; no pyplot state, so safe inside any program).

Trajectory figures read the trajectories kept by the runner (``trajectories/<id>.npz``):

* image trajectories (Figs. 4, 7, 10): circles the initial, asterisks the desired points;
* camera paths in 3-D (Figs. 3, 6, 9): blue the initial, red the desired camera;
* control inputs v and w against time (Figs. 5, 8, 11);
* pose error convergence on a log scale.

For the comparison and noise studies the methods are set side by side for each perturbation
level; for the coarse-pose, coarse-K and initial-rotation studies the levels are overlaid for
each method (Figs. 12-15). Summary figures plot ``runs.csv``: errors against the noise level,
their distributions, final errors under coarse calibration, settling against the angle.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from tfvs_cli.reports.metrics import pose_errors
from tfvs_cli.reports.statuses import COMPLETED

BY_LEVEL = ("none", "pixel_noise", "real_points")
COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
          "#7f7f7f", "#bcbd22", "#17becf"]
MAX_PANELS = 6
#: Beyond this many overlaid trajectories only the bold one gets its own legend entry.
MAX_LEGEND = 10
#: Columns overlaid in one figure, per perturbation type (the others split figures).
OVERLAY = {"coarse_pose": ("pose_error", "pose_pattern"), "coarse_K": ("K_error", "K_pattern"),
           "initial_rotation": ("rot_axis", "rot_deg")}


def _figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    tmp = path.with_name(path.stem + ".part.png")
    with warnings.catch_warnings():
        # crowded panels: matplotlib's layout warnings are not the user's business
        warnings.simplefilter("ignore", UserWarning)
        fig.savefig(tmp, dpi=110)
    tmp.replace(path)
    return path


def _style(k: int, label: str, bold: str | None, n: int):
    """Colour, line width and legend label of trajectory k of n."""
    if n <= MAX_LEGEND:
        return COLORS[k % len(COLORS)], (2.0 if label == bold else 1.0), label
    if label == bold:
        return "k", 2.0, label
    return COLORS[k % len(COLORS)], 0.6, f"{n - (bold is not None)} others"


def _once(label, seen: set):
    """The label the first time it is seen, else None (one legend entry per label)."""
    if label is None or label in seen:
        return None
    seen.add(label)
    return label


def slug(*parts) -> str:
    """A file-name-safe join of labels and level values."""
    s = "_".join(str(p) for p in parts if p is not None and str(p) != "")
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", s).strip("_").replace(".", "p")


def _load(out: Path, f: str) -> dict:
    with np.load(out / f) as z:
        return {k: z[k] for k in z.files}


# --- trajectory figures ------------------------------------------------------------------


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


# --- summary figures ---------------------------------------------------------------------


def sweep(runs: pd.DataFrame, x: str, metrics: list, path: Path, title: str, *,
          series: list, logy=True, completed_only=True) -> Path:
    """Median (solid), interquartile band and mean (dashed) of metrics against ``x``, one line
    per series (the columns in ``series`` joined), plus the success rate over all runs.
    With ``completed_only`` the metrics use only the runs that reached the stop rule."""
    metrics = [m for m in metrics if m in runs.columns]
    panels = metrics + ["success_rate"]
    fig = _figure(3.6 * len(panels), 3.3)
    label = runs[series].astype(str).agg(" ".join, axis=1)
    done = runs["status"].isin(COMPLETED) if completed_only else np.ones(len(runs), bool)
    for p, m in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), p + 1)
        for k, lab in enumerate(dict.fromkeys(label)):
            g = runs[label == lab]
            xs = sorted(g[x].unique())
            c = COLORS[k % len(COLORS)]
            if m == "success_rate":
                ys = [g[g[x] == v]["converged"].astype(bool).mean() for v in xs]
                ax.plot(xs, ys, "o-", color=c, label=lab)
                continue
            gd = runs[(label == lab) & done]
            vals = [gd[gd[x] == v][m].astype(float).dropna() for v in xs]
            q = np.array([np.percentile(v, [25, 50, 75]) if len(v) else [np.nan] * 3
                          for v in vals])
            mean = [v.mean() if len(v) else np.nan for v in vals]
            ax.plot(xs, q[:, 1], "o-", color=c, lw=1.2, label=lab)
            ax.fill_between(xs, q[:, 0], q[:, 2], color=c, alpha=0.15, lw=0)
            ax.plot(xs, mean, "s--", color=c, lw=0.8, ms=3)
        if m != "success_rate" and logy:
            ax.set_yscale("log")
        ax.set_xlabel(x)
        ax.set_title(m, fontsize=9)
        ax.grid(True, lw=0.3)
        if p == 0:
            ax.legend(fontsize=7)
    what = "completed runs; " if completed_only else ""
    fig.suptitle(f"{title} ({what}solid: median, band: quartiles, dashed: mean)", fontsize=10)
    return _save(fig, path)


def distributions(runs: pd.DataFrame, x: str, metrics: list, path: Path, title: str, *,
                  series: list, completed_only=True) -> Path:
    """Box plots of each metric per level of ``x`` and series, log scale (completed runs)."""
    if completed_only:
        runs = runs[runs["status"].isin(COMPLETED)]
    metrics = [m for m in metrics if m in runs.columns]
    label = runs[series].astype(str).agg(" ".join, axis=1)
    labs = list(dict.fromkeys(label))
    xs = sorted(runs[x].unique())
    fig = _figure(4.2 * len(metrics), 3.6)
    width = 0.8 / max(len(labs), 1)
    for p, m in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics), p + 1)
        for k, lab in enumerate(labs):
            g = runs[label == lab]
            data = [g[g[x] == v][m].astype(float).dropna().to_numpy() for v in xs]
            pos = np.arange(len(xs)) + (k - (len(labs) - 1) / 2) * width
            keep = [i for i, d in enumerate(data) if len(d)]
            if not keep:
                continue
            bp = ax.boxplot([np.maximum(data[i], 1e-12) for i in keep],
                            positions=pos[keep], widths=width * 0.9, patch_artist=True,
                            showfliers=True, flierprops={"ms": 2})
            for b in bp["boxes"]:
                b.set_facecolor(COLORS[k % len(COLORS)])
                b.set_alpha(0.6)
            ax.plot([], [], "s", color=COLORS[k % len(COLORS)], label=lab)
        ax.set_xticks(np.arange(len(xs)), [f"{v:g}" if isinstance(v, float) else str(v)
                                           for v in xs])
        ax.set_yscale("log")
        ax.set_xlabel(x)
        ax.set_title(m, fontsize=9)
        ax.grid(True, lw=0.3, axis="y")
        if p == 0:
            ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def final_errors(runs: pd.DataFrame, level: str, path: Path, title: str) -> Path:
    """Final e_T and e_R of each method, nominal against perturbed levels (strip plot)."""
    fig = _figure(9.0, 3.4)
    methods = list(dict.fromkeys(runs["method"]))
    for p, m in enumerate(("e_T", "e_R")):
        ax = fig.add_subplot(1, 2, p + 1)
        for k, meth in enumerate(methods):
            g = runs[runs["method"] == meth]
            nominal = g[g[level] == "exact"][m].astype(float)
            pert = g[g[level] != "exact"][m].astype(float)
            jitter = np.linspace(-0.15, 0.15, max(len(pert), 1))[:len(pert)]
            ax.scatter(k + jitter, np.maximum(pert, 1e-12), s=10,
                       color=COLORS[k % len(COLORS)], alpha=0.7,
                       label="perturbed" if k == 0 else None)
            ax.scatter([k] * len(nominal), np.maximum(nominal, 1e-12), marker="*", s=80,
                       color="k", label="nominal" if k == 0 else None)
        ax.set_xticks(range(len(methods)), methods)
        ax.set_yscale("log")
        ax.set_title({"e_T": "final |t - t_d| (m)", "e_R": "final rotation error (rad)"}[m],
                     fontsize=9)
        ax.grid(True, lw=0.3, axis="y")
        if p == 0:
            ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def comparison_bars(runs: pd.DataFrame, path: Path, title: str) -> Path:
    """Per scenario and method: path ratio, rotation about unneeded axes, border distance."""
    metrics = [("path_ratio", "path / straight line"),
               ("unneeded_rotation_rad", "rotation about unneeded axes (rad)"),
               ("min_border_distance_px", "closest approach to border (px)"),
               ("settle_time_s", "settle time (s)")]
    scen = list(dict.fromkeys(runs["scenario"]))
    methods = list(dict.fromkeys(runs["method"]))
    fig = _figure(4.0 * len(metrics), 3.6)
    width = 0.8 / max(len(methods), 1)
    for p, (m, name) in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics), p + 1)
        for k, meth in enumerate(methods):
            ys = [runs[(runs["scenario"] == s) & (runs["method"] == meth)][m].astype(float)
                  .mean() for s in scen]
            ax.bar(np.arange(len(scen)) + (k - (len(methods) - 1) / 2) * width, ys, width,
                   color=COLORS[k % len(COLORS)], label=meth)
        ax.set_xticks(range(len(scen)), [s.replace("_", "\n") for s in scen], fontsize=8)
        ax.set_title(name, fontsize=9)
        ax.grid(True, lw=0.3, axis="y")
        if p == 0:
            ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# --- per study ---------------------------------------------------------------------------


def _level_label(row, cols) -> str:
    parts = []
    for c in cols:
        v = row[c]
        parts.append(f"{c}={v:g}" if isinstance(v, float) else f"{c}={v}")
    return ", ".join(parts)


def convergence_map(runs: pd.DataFrame, path: Path, title: str) -> Path:
    """Heat maps of the success rate (colour) and the closest approach of the points to the
    image border (number, px) per method (rows) and initial angle (columns), one panel per
    rotation axis and scenario."""
    panels = list(runs.groupby(["scenario", "rot_axis"], sort=False))
    fig = _figure(1.0 + 0.55 * runs["rot_deg"].nunique() * min(len(panels), 3),
                  0.8 + 0.45 * runs["method"].nunique() * int(np.ceil(len(panels) / 3)))
    cols = min(len(panels), 3)
    rows = int(np.ceil(len(panels) / cols))
    for p, ((scen, axis), g) in enumerate(panels):
        ax = fig.add_subplot(rows, cols, p + 1)
        methods = list(dict.fromkeys(g["method"]))
        angles = sorted(g["rot_deg"].unique())
        rate = np.full((len(methods), len(angles)), np.nan)
        border = np.full_like(rate, np.nan)
        for i, m in enumerate(methods):
            for j, a in enumerate(angles):
                cell = g[(g["method"] == m) & (g["rot_deg"] == a)]
                if len(cell):
                    rate[i, j] = cell["converged"].astype(bool).mean()
                    border[i, j] = cell["min_border_distance_px"].astype(float).min()
        ax.imshow(rate, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
        for i in range(len(methods)):
            for j in range(len(angles)):
                if np.isfinite(border[i, j]):
                    ax.text(j, i, f"{border[i, j]:.0f}", ha="center", va="center", fontsize=6)
        ax.set_xticks(range(len(angles)), [f"{a:g}" for a in angles], fontsize=7)
        ax.set_yticks(range(len(methods)), methods, fontsize=7)
        ax.set_xlabel(f"initial rotation about {axis}, deg", fontsize=8)
        ax.set_title(str(scen), fontsize=8)
    fig.suptitle(f"{title} (colour: success rate; number: closest approach to the border, "
                 "px)", fontsize=9)
    return _save(fig, path)


def make_figures(study, runs: pd.DataFrame, out: Path) -> list[Path]:
    """All figures of a study from its runs (and kept trajectories); returns the files."""
    files: list[Path] = []
    levels = list(study.level_columns)
    kind = study.kind
    kept = runs[runs.get("trajectory_file", pd.Series([""] * len(runs))) != ""]
    if len(kept):
        if kind in BY_LEVEL:
            keys = ["scenario"] + levels
            for key, g in kept.groupby(keys, sort=False):
                key = key if isinstance(key, tuple) else (key,)
                g = g.drop_duplicates("method")  # first kept seed of each method
                trajs = [(r["method"], _load(out, r["trajectory_file"])) for _, r in g.iterrows()]
                lev = _level_label(g.iloc[0], levels)
                name = slug(*key)
                title = f"{key[0]}" + (f" ({lev})" if lev else "")
                files.append(image_trajectories(trajs, out / f"{name}_image.png",
                                                f"image trajectories: {title}"))
                files.append(camera_paths(trajs, out / f"{name}_paths3d.png",
                                          f"camera paths: {title}"))
                files.append(control_inputs(trajs, out / f"{name}_inputs.png",
                                            f"control inputs: {title}"))
                files.append(error_curves(trajs, out / f"{name}_errors.png",
                                          f"pose error: {title}"))
        else:
            # overlay the swept levels of the first perturbation; other levels split files
            swept = OVERLAY[kind]
            label_cols = [c for c in swept if c in runs.columns and c not in ("pose_error",
                                                                                 "K_error")]
            keys = ["scenario", "method"] + [c for c in levels if c not in swept]
            for key, g in kept.groupby(keys, sort=False):
                key = key if isinstance(key, tuple) else (key,)
                g = g.drop_duplicates(label_cols)
                trajs = [(_level_label(r, label_cols) or r["method"],
                          _load(out, r["trajectory_file"])) for _, r in g.iterrows()]
                bold = next((lab for lab, _ in trajs if "exact" in lab), None)
                name = slug(*key)
                rest = _level_label(g.iloc[0], keys[2:])
                title = f"{key[0]}, {key[1]}" + (f" ({rest})" if rest else "")
                files.append(camera_paths(trajs, out / f"{name}_paths3d.png",
                                          f"camera paths: {title}", bold=bold))
                files.append(error_curves(trajs, out / f"{name}_errors.png",
                                          f"pose error: {title}", bold=bold))
                step = max(1, int(np.ceil(len(trajs) / MAX_PANELS)))
                files.append(image_trajectories(trajs[::step][:MAX_PANELS],
                                                out / f"{name}_image.png",
                                                f"image trajectories: {title}"))
    if kind == "none" and len(runs):
        files.append(comparison_bars(runs, out / "comparison_metrics.png",
                                     f"{study.name}: path, rotation, border, settling"))
    if kind == "pixel_noise":
        series = ["method"] + [c for c in levels if c != "sigma_px"]
        if runs["scenario"].nunique() > 1:
            series = ["scenario"] + series
        m = ["e_T", "e_R", "e_I"]
        done = study.report["errors_over"] == "completed"
        files.append(sweep(runs, "sigma_px", m, out / "errors_vs_sigma.png",
                           f"{study.name}: final errors against pixel noise", series=series,
                           completed_only=done))
        files.append(distributions(runs, "sigma_px", m, out / "error_distributions.png",
                                   f"{study.name}: final error distributions", series=series,
                                   completed_only=done))
    if kind in ("coarse_pose", "coarse_K"):
        col = "pose_error" if kind == "coarse_pose" else "K_error"
        files.append(final_errors(runs, col, out / "final_errors.png",
                                  f"{study.name}: final errors, nominal (*) and perturbed"))
    if kind == "initial_rotation":
        series = ["method", "rot_axis"] + [c for c in levels if c not in ("rot_axis",
                                                                          "rot_deg")]
        if runs["scenario"].nunique() > 1:
            series = ["scenario"] + series
        files.append(sweep(runs, "rot_deg", ["settle_time_s", "path_length_m", "e_T"],
                           out / "vs_angle.png", f"{study.name}: against the initial angle",
                           series=series, completed_only=False))
        files.append(convergence_map(runs, out / "convergence_map.png",
                                     f"{study.name}: convergence domain"))
    return files
