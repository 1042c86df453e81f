"""Study figures (matplotlib, Agg canvas; no pyplot state, so safe inside any program).

Trajectory figures read the trajectories kept by the runner (``trajectories/<id>.npz``):

* image trajectories (Figs. 4, 7, 10): circles the initial, asterisks the desired points;
* camera paths in 3-D (Figs. 3, 6, 9): blue the initial, red the desired camera;
* control inputs v and w against time (Figs. 5, 8, 11);
* pose error convergence on a log scale.

For the comparison and noise studies the methods are set side by side for each perturbation
level; for the coarse-pose, coarse-K and initial-rotation studies the levels are overlaid for
each method (Figs. 12-15). Summary figures plot ``runs.csv``: errors against the noise level
(grouped bars when there is a single level), their distributions, final errors under coarse
calibration (one row of panels per noise level), settling against the angle, and the
convergence map, where starts from which the target is out of view are grey and hatched: the
start, not the method, fails there.

The summary functions take an optional ``info`` dict, filled with the figure and the data
drawn (cell colours, series styles, ...) so that tests can check what a figure shows.
"""

from __future__ import annotations

import itertools
import re
import warnings
from pathlib import Path

import matplotlib as mpl
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import ListedColormap, Normalize, to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from tfvs_cli.studies.metrics import pose_errors

BY_LEVEL = ("none", "pixel_noise", "real_points")
COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
          "#7f7f7f", "#bcbd22", "#17becf"]
MAX_PANELS = 6
#: Beyond this many overlaid trajectories only the bold one gets its own legend entry.
MAX_LEGEND = 10
#: Columns overlaid in one figure, per perturbation type (the others split figures).
OVERLAY = {"coarse_pose": ("pose_error", "pose_pattern"), "coarse_K": ("K_error", "K_pattern"),
           "initial_rotation": ("rot_axis", "rot_deg")}
#: Statuses of a start from which the target is not in view (a point outside the image or
#: behind the camera when the views are taught): the start, not the method, fails.
OUT_OF_VIEW = ("out_of_view", "teach_failed")
OUT_OF_VIEW_COLOR = "#cfcfcf"
OUT_OF_VIEW_EDGE = "#7a7a7a"
OUT_OF_VIEW_HATCH = "///"
#: Success-rate colours of the convergence map: RdYlGn without its darkest ends, so that
#: black cell numbers stay legible on every colour.
RATE_CMAP = ListedColormap(mpl.colormaps["RdYlGn"](np.linspace(0.12, 0.88, 256)),
                           name="RdYlGn_light")
#: Panels per row of the convergence map before the rotation axes wrap.
MAP_COLS = 5
#: Line style and marker pairs, each different from the previous in both.
STYLES = [(ls, mk) for mk, ls in zip("os^Dv<>PXph*", itertools.cycle(["-", "--", ":", "-."]),
                                     strict=False)]
STYLES += [(ls, mk) for ls in ("-", "--", ":", "-.") for mk in "os^Dv<>PXph*"
           if (ls, mk) not in STYLES]
#: Axis labels in words.
LABELS = {
    "settle_time_s": "settle time (s)",
    "path_length_m": "camera path length (m)",
    "e_T": "final e_T = |t - t_d| (m)",
    "e_R": "final e_R, rotation error (rad)",
    "e_I": "final e_I, image error (normalised)",
    "final_feature_error_px": "final image error (px)",
    "min_border_distance_px": "closest approach to the border (px)",
    "success_rate": "success rate",
    "rot_deg": "initial rotation angle (deg)",
    "sigma_px": "pixel noise σ (px)",
}
#: Outcome of a run, for the stacked outcome bars: (label, colour, hatch).
OUTCOMES = {
    "converged": ("converged (within the success thresholds)", "#4daf4a", None),
    "limit": ("completed, not within the thresholds", "#fdb863", None),
    "lost": ("lost a point (feature_loss)", "#d73027", None),
    "out_of_view": ("target out of view at the start", OUT_OF_VIEW_COLOR, OUT_OF_VIEW_HATCH),
    "other": ("other failure", "#984ea3", None),
}


def _figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path, *, tight: bool = False) -> Path:
    """Write the figure; ``tight`` grows or crops the canvas to everything drawn, so that no
    label outside the axes (legends beside the panels) is cut off."""
    tmp = path.with_name(path.stem + ".part.png")
    with warnings.catch_warnings():
        # crowded panels: matplotlib's layout warnings are not the user's business
        warnings.simplefilter("ignore", UserWarning)
        if tight:
            fig.savefig(tmp, dpi=110, bbox_inches="tight", pad_inches=0.08)
        else:
            fig.savefig(tmp, dpi=110)
    tmp.replace(path)
    return path


def palette(n: int) -> list:
    """``n`` qualitative colours, all different while ``n`` <= 60 (tab10, then tab20, then
    tab20 + tab20b + tab20c); beyond that they cycle."""
    if n <= 10:
        cols = list(mpl.colormaps["tab10"].colors)
    elif n <= 20:
        cols = list(mpl.colormaps["tab20"].colors)
    else:
        cols = [c for name in ("tab20", "tab20b", "tab20c") for c in mpl.colormaps[name].colors]
    return [cols[k % len(cols)] for k in range(n)]


def _deg(a: float) -> str:
    return f"{a:.0f}°" if abs(a - round(a)) < 0.05 else f"{a:.1f}°"


def axis_words(name) -> str:
    """A rotation axis in words: ``z`` stays ``z``; a unit vector ``[0.0698,0,0.998]``
    becomes ``z tilted 4° towards x``; a vector far (> 5°) from every such tilt plane is
    written out with its tilt from the nearest axis."""
    s = str(name).strip()
    nums = re.fullmatch(r"\[?\s*([^,\[\]]+?)\s*,\s*([^,\[\]]+?)\s*,\s*([^,\[\]]+?)\s*\]?", s)
    if not nums:
        return s
    try:
        u = np.array([float(g) for g in nums.groups()])
    except ValueError:
        return s
    n = float(np.linalg.norm(u))
    if not np.isfinite(n) or n == 0:
        return s
    u = u / n
    k = int(np.argmax(np.abs(u)))
    base = ("-" if u[k] < 0 else "") + "xyz"[k]
    tilt = float(np.degrees(np.arccos(np.clip(abs(u[k]), 0.0, 1.0))))
    if tilt < 0.05:
        return base
    perp = u.copy()
    perp[k] = 0.0
    perp /= np.linalg.norm(perp)
    j = int(np.argmax(np.abs(perp)))
    off = float(np.degrees(np.arccos(np.clip(abs(perp[j]), 0.0, 1.0))))
    if off <= 5.0:
        return f"{base} tilted {_deg(tilt)} towards {'-' if perp[j] < 0 else ''}{'xyz'[j]}"
    vec = ", ".join(f"{v:.3g}" for v in u)
    return f"[{vec}] ({base} tilted {_deg(tilt)})"


def value_text(col: str, v) -> str:
    """A level value as shown in legends and titles."""
    if col == "rot_axis":
        return axis_words(v)
    if isinstance(v, float | np.floating):
        return f"{v:g}"
    return str(v)


def _level_text(col: str, v) -> str:
    if col == "sigma_px":
        return f"pixel noise σ = {float(v):g} px"
    if col == "rot_axis":
        return f"about {axis_words(v)}"
    return f"{col} = {value_text(col, v)}"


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

#: Column names in words, for legend headers.
COLUMN_WORDS = {"rot_axis": "rotation axis", "sigma_px": "pixel noise σ (px)"}


def _outcome(status: str, converged) -> str:
    """The OUTCOMES key of a run."""
    if bool(converged):
        return "converged"
    if status in OUT_OF_VIEW:
        return "out_of_view"
    if status in ("max_iterations", "stalled"):
        return "limit"
    if status == "feature_loss":
        return "lost"
    return "other"


def series_styles(runs: pd.DataFrame, series: list):
    """The series label of every run, the (colour, line style, marker) of every label and the
    legend entries ``[(handle, text), ...]``.

    With one varying column every series has its own colour (:func:`palette`). With more, the
    colour encodes the method (else the first varying column) and the line style and marker
    the other columns, so that every series has its own (colour, line style, marker) triple
    and the legend lists each factor once, under a header.
    """
    cols = [c for c in series if c in runs.columns]
    if not cols:
        label = pd.Series(["all runs"] * len(runs), index=runs.index, dtype=object)
        c = palette(1)[0]
        return label, {"all runs": (c, "-", "o")}, [(Line2D([], [], color=c, marker="o"),
                                                    "all runs")]
    text = {c: runs[c].map(lambda v, c=c: value_text(c, v)) for c in cols}
    label = pd.Series([", ".join(t) for t in zip(*(text[c] for c in cols), strict=True)],
                      index=runs.index, dtype=object)
    labels = list(dict.fromkeys(label))
    varying = [c for c in cols if text[c].nunique() > 1]
    colour_col = "method" if "method" in varying else (varying[0] if varying else None)
    style_cols = [c for c in varying if c != colour_col]
    if not style_cols:
        colours = palette(len(labels))
        style = {lab: (colours[k], *(STYLES[(k // 60) % len(STYLES)] if len(labels) > 60
                                     else ("-", "o")))
                 for k, lab in enumerate(labels)}
        entries = [(Line2D([], [], color=c, ls=ls, marker=mk, ms=4), lab)
                   for lab, (c, ls, mk) in style.items()]
        return label, style, entries
    clev = list(dict.fromkeys(text[colour_col]))
    ccol = dict(zip(clev, palette(len(clev)), strict=True))
    skey = pd.Series([", ".join(t) for t in zip(*(text[c] for c in style_cols), strict=True)],
                     index=runs.index)
    slev = list(dict.fromkeys(skey))
    sst = {s: STYLES[k % len(STYLES)] for k, s in enumerate(slev)}
    style = {}
    for lab, c, s in zip(label, text[colour_col], skey, strict=True):
        style.setdefault(lab, (ccol[c], *sst[s]))
    entries = [(None, f"colour: {COLUMN_WORDS.get(colour_col, colour_col)}")]
    entries += [(Line2D([], [], color=ccol[c], lw=2.5), c) for c in clev]
    entries += [(None, "line, marker: " + ", ".join(COLUMN_WORDS.get(c, c) for c in style_cols))]
    entries += [(Line2D([], [], color="0.3", ls=ls, marker=mk, ms=4), s)
                for s, (ls, mk) in sst.items()]
    return label, style, entries


def _legend(fig: Figure, entries: list, **kw):
    """A figure legend beside the panels; entries with no handle are bold headers."""
    handles = [h if h is not None else Line2D([], [], ls="none") for h, _ in entries]
    leg = fig.legend(handles, [t for _, t in entries], loc="outside right upper", fontsize=7,
                     handlelength=2.6, **kw)
    for (h, _), txt in zip(entries, leg.get_texts(), strict=True):
        if h is None:
            txt.set_fontweight("bold")
    return leg


def _positive(values) -> np.ndarray:
    v = np.asarray([x for x in values if x is not None], float)
    return v[np.isfinite(v) & (v > 0)]


def sweep(runs: pd.DataFrame, x: str, metrics: list, path: Path, title: str, *,
          series: list, logy=True, completed_only=True, rows: str | None = None,
          info: dict | None = None) -> Path:
    """Median (line), interquartile band and mean (x) of metrics against ``x``, one line per
    series (the columns in ``series`` joined; see :func:`series_styles`), plus the success
    rate of the runs whose target is in view at the start; one row of panels per level of
    ``rows`` (e.g. the scenario). The legend sits beside the panels. With ``completed_only``
    the metrics use only the runs that reached the stop rule. A single level of ``x`` gives
    :func:`grouped_bars` instead."""
    from tfvs_cli.studies.report import COMPLETED

    if runs[x].nunique() <= 1:
        lev = _level_text(x, runs[x].iloc[0]) if len(runs) else ""
        return grouped_bars(runs, metrics, path, f"{title}, {lev}" if lev else title,
                            series=series, logy=logy, completed_only=completed_only, info=info)
    metrics = [m for m in metrics if m in runs.columns]
    panels = metrics + ["success_rate"]
    if rows is not None and (rows not in runs.columns or runs[rows].nunique() <= 1):
        rows = None
    row_levels = list(dict.fromkeys(runs[rows])) if rows else [None]
    series = [c for c in series if c != rows]
    label, style, entries = series_styles(runs, series)
    done = (runs["status"].isin(COMPLETED) if completed_only
            else pd.Series(True, index=runs.index))
    keys = pd.DataFrame({"label": label, "x": runs[x]})
    if rows:
        keys["row"] = runs[rows]
    multi = bool(len(keys)) and int(keys.value_counts().max()) > 1
    oov = runs["status"].isin(OUT_OF_VIEW)
    legend_w = 0.8 + 0.06 * max((len(t) for _, t in entries), default=10)
    fig = _figure(3.2 * len(panels) + legend_w, 2.8 * len(row_levels) + 0.8)
    # identical curves of different colours nest: the earlier colours wider, underneath
    colour_rank = {c: k for k, c in enumerate(dict.fromkeys(c for c, _, _ in style.values()))}
    nest = {c: 1.0 - k / max(len(colour_rank) - 1, 1) for c, k in colour_rank.items()}
    axes = []
    for r, rl in enumerate(row_levels):
        in_row = (runs[rows] == rl) if rows else pd.Series(True, index=runs.index)
        for p, m in enumerate(panels):
            ax = fig.add_subplot(len(row_levels), len(panels), r * len(panels) + p + 1)
            axes.append(ax)
            shown = []
            for lab, (c, ls, mk) in style.items():
                sel = in_row & (label == lab)
                if not sel.any():
                    continue
                g = runs[sel]
                xs = sorted(g[x].unique())
                kw = {"color": c, "ls": ls, "marker": mk, "ms": 3.0 + 2.5 * nest[c],
                      "lw": 0.9 + 1.6 * nest[c], "zorder": 2.0 + colour_rank[c] / 100}
                if m == "success_rate":  # out-of-view starts are no failure of the method
                    seen = g[~g["status"].isin(OUT_OF_VIEW)]
                    ax.plot(xs, [seen[seen[x] == v]["converged"].astype(bool).mean()
                                 if (seen[x] == v).any() else np.nan for v in xs], **kw)
                    continue
                gd = runs[sel & done]
                vals = [gd[gd[x] == v][m].astype(float).dropna() for v in xs]
                q = np.array([np.percentile(v, [25, 50, 75]) if len(v) else [np.nan] * 3
                              for v in vals])
                shown.extend(q[:, 1])
                ax.plot(xs, q[:, 1], **kw)
                if multi:
                    ax.fill_between(xs, q[:, 0], q[:, 2], color=c, alpha=0.12, lw=0)
                    ax.plot(xs, [v.mean() if len(v) else np.nan for v in vals], ls="none",
                            marker="x", color=c, ms=3.5)
            pos = _positive(shown)
            if m == "success_rate":
                ax.set_ylim(-0.05, 1.05)
            elif logy and len(pos) and pos.max() / pos.min() > 20:
                ax.set_yscale("log")
            name = LABELS.get(m, m)
            if m == "success_rate" and oov.any():
                name += "\n(starts with the target in view)"
            ax.set_title(f"{rl}: {name}" if rows else name, fontsize=9)
            if r == len(row_levels) - 1:
                ax.set_xlabel(LABELS.get(x, x), fontsize=8)
            ax.tick_params(which="both", labelsize=7)
            ax.grid(True, lw=0.3)
    leg = _legend(fig, entries)
    what = "completed runs; " if completed_only else "all runs; "
    how = "line: median, band: quartiles, x: mean" if multi else "one run per point"
    if oov.any():
        how += "; gaps: target out of view at the start, not run"
    fig.suptitle(f"{title} ({what}{how})", fontsize=10)
    if info is not None:
        info.update(figure=fig, kind="lines", styles=style, legend=leg, axes=axes)
    return _save(fig, path, tight=True)


def grouped_bars(runs: pd.DataFrame, metrics: list, path: Path, title: str, *, series: list,
                 logy=True, completed_only=True, info: dict | None = None) -> Path:
    """One panel per metric with one bar per series: the median over the (completed) runs,
    the error bar their interquartile range, the white diamond their mean, ``n`` how many runs
    the bar stands for; a last panel stacks the outcomes of all runs. The y axis is
    logarithmic when the values spread over more than a factor 20. For single-level sweeps."""
    from tfvs_cli.studies.report import COMPLETED

    metrics = [m for m in metrics if m in runs.columns]
    label, _, _ = series_styles(runs, series)
    labels = list(dict.fromkeys(label))
    colours = palette(len(labels))
    done = (runs["status"].isin(COMPLETED) if completed_only
            else pd.Series(True, index=runs.index))
    panel_w = max(2.6, 0.34 * len(labels) + 0.9)
    fig = _figure(panel_w * (len(metrics) + 1) + 2.4, 4.2)
    pos = np.arange(len(labels))
    axes = []
    for p, m in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics) + 1, p + 1)
        axes.append(ax)
        lows, highs = [], []
        for k, lab in enumerate(labels):
            v = runs[(label == lab) & done][m].astype(float).dropna().to_numpy()
            if not len(v):
                ax.text(k, 0.02, "no run", rotation=90, ha="center", va="bottom", fontsize=6,
                        transform=ax.get_xaxis_transform())
                continue
            q1, med, q3 = np.percentile(v, [25, 50, 75])
            ax.bar(k, med, 0.75, color=colours[k], edgecolor="k", lw=0.4,
                   yerr=[[med - q1], [q3 - med]], capsize=2.5,
                   error_kw={"lw": 0.8, "ecolor": "k"})
            ax.plot(k, v.mean(), "D", mfc="white", mec="k", ms=3.5, mew=0.7)
            ax.annotate(f"n={len(v)}", (k, max(q3, v.mean())), xytext=(0, 3),
                        textcoords="offset points", ha="center", va="bottom", fontsize=6)
            lows.append(min(q1, med, v.mean()))
            highs.append(max(q3, v.mean()))
        lo, hi = _positive(lows), _positive(highs)
        if logy and len(lo) and len(hi) and hi.max() / lo.min() > 20:
            ax.set_yscale("log")
            ax.set_ylim(lo.min() / 3, hi.max() * 4)
        elif len(hi):
            ax.set_ylim(0, hi.max() * 1.2)
        ax.set_xticks(pos, labels, rotation=40, ha="right", fontsize=7)
        ax.set_title(LABELS.get(m, m), fontsize=9)
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(True, lw=0.3, axis="y")
    ax = fig.add_subplot(1, len(metrics) + 1, len(metrics) + 1)
    axes.append(ax)
    kinds = [_outcome(s, c) for s, c in zip(runs["status"], runs["converged"], strict=True)]
    kinds = pd.Series(kinds, index=runs.index)
    bottom = np.zeros(len(labels))
    for key, (name, colour, hatch) in OUTCOMES.items():
        frac = np.array([(kinds[label == lab] == key).mean() for lab in labels])
        if not frac.any():
            continue
        ax.bar(pos, frac, 0.75, bottom=bottom, color=colour, hatch=hatch, edgecolor="k",
               lw=0.4, label=name)
        bottom += frac
    for k, lab in enumerate(labels):
        ax.annotate(f"n={int((label == lab).sum())}", (k, 1.0), xytext=(0, 2),
                    textcoords="offset points", ha="center", va="bottom", fontsize=6)
    ax.set_ylim(0, 1.12)
    ax.set_xticks(pos, labels, rotation=40, ha="right", fontsize=7)
    ax.set_title("outcome of all runs (fraction)", fontsize=9)
    ax.tick_params(axis="y", labelsize=7)
    ax.grid(True, lw=0.3, axis="y")
    leg = fig.legend(*ax.get_legend_handles_labels(), loc="outside right upper", fontsize=7,
                     title="outcome", title_fontsize=7)
    what = "completed runs" if completed_only else "all runs"
    fig.suptitle(f"{title}\nbars: median over the {what}, error bars: quartiles, "
                 "diamond: mean, n: runs per bar", fontsize=10)
    if info is not None:
        info.update(figure=fig, kind="bars", labels=labels, colours=colours, axes=axes,
                    legend=leg)
    return _save(fig, path, tight=True)


def distributions(runs: pd.DataFrame, x: str, metrics: list, path: Path, title: str, *,
                  series: list, completed_only=True) -> Path:
    """Box plots of each metric per level of ``x`` and series, log scale (completed runs)."""
    from tfvs_cli.studies.report import COMPLETED

    if completed_only:
        runs = runs[runs["status"].isin(COMPLETED)]
    metrics = [m for m in metrics if m in runs.columns]
    label = runs[series].astype(str).agg(" ".join, axis=1)
    labs = list(dict.fromkeys(label))
    colours = palette(len(labs))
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
                b.set_facecolor(colours[k])
                b.set_alpha(0.6)
            ax.plot([], [], "s", color=colours[k], label=lab)
        ax.set_xticks(np.arange(len(xs)), [f"{v:g}" if isinstance(v, float) else str(v)
                                           for v in xs])
        ax.set_yscale("log")
        ax.set_xlabel(LABELS.get(x, x))
        ax.set_title(LABELS.get(m, m), fontsize=9)
        ax.grid(True, lw=0.3, axis="y")
    handles, labs = fig.axes[0].get_legend_handles_labels() if fig.axes else ([], [])
    if handles:
        fig.legend(handles, labs, loc="outside right upper", fontsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path, tight=True)


#: Final-error markers by outcome: (marker, filled, legend text).
FINAL_MARKERS = {
    "converged": ("o", True, "converged"),
    "limit": ("o", False, "stopped at the frame limit, not within the thresholds"),
    "lost": ("x", True, "lost a point (its final error measures little)"),
    "other": ("x", True, "other failure"),
}


def final_errors(runs: pd.DataFrame, level: str, path: Path, title: str, *,
                 split: list | None = None, info: dict | None = None) -> Path:
    """Final e_T and e_R of each method, nominal (black star) against perturbed levels
    (coloured, one point per run), one row of panels per level of the ``split`` columns
    (e.g. the pixel noise), sharing each metric's y axis across rows. The marker tells the
    outcome: filled converged, hollow stopped at the frame limit, x lost a point."""
    split = [c for c in (split or []) if c in runs.columns and runs[c].nunique() > 1]
    groups = list(runs.groupby(split, sort=True)) if split else [((), runs)]
    methods = list(dict.fromkeys(runs["method"]))
    colours = palette(len(methods))
    fig = _figure(9.5 + 2.6, 2.9 * len(groups) + 0.7)
    axes, titles = [], []
    first = {}
    for r, (key, g) in enumerate(groups):
        key = key if isinstance(key, tuple) else (key,)
        row = ", ".join(_level_text(c, v) for c, v in zip(split, key, strict=True))
        for p, m in enumerate(("e_T", "e_R")):
            ax = fig.add_subplot(len(groups), 2, 2 * r + p + 1, sharey=first.get(m))
            first.setdefault(m, ax)
            axes.append(ax)
            missing = 0
            for k, meth in enumerate(methods):
                gm = g[g["method"] == meth]
                kind = pd.Series([_outcome(s, c) for s, c in zip(gm["status"], gm["converged"],
                                                                 strict=True)],
                                 index=gm.index, dtype=object)
                val = gm[m].astype(float)
                missing += int(val.isna().sum())
                nominal = gm[level] == "exact"
                pert = ~nominal
                jitter = pd.Series(0.0, index=gm.index)
                if pert.sum() > 1:
                    jitter[pert] = np.linspace(-0.2, 0.2, int(pert.sum()))
                for o, (mk, filled, _) in FINAL_MARKERS.items():
                    sel = pert & (kind == o) & val.notna()
                    if sel.any():
                        face = colours[k] if filled else "none"
                        kw = ({"color": colours[k]} if mk == "x"  # an unfilled marker
                              else {"edgecolors": colours[k], "facecolors": face})
                        ax.scatter(k + jitter[sel], np.maximum(val[sel], 1e-12), s=12,
                                   marker=mk, lw=0.8, alpha=0.75, **kw)
                    sel = nominal & (kind == o) & val.notna()
                    if sel.any():
                        ax.scatter([k] * int(sel.sum()), np.maximum(val[sel], 1e-12),
                                   marker="*", s=110, zorder=3, lw=0.8, edgecolors="k",
                                   color="k" if filled and mk != "x" else "white")
            ax.set_xticks(range(len(methods)), methods, fontsize=8)
            ax.set_yscale("log")
            name = {"e_T": "final |t - t_d| (m)", "e_R": "final rotation error (rad)"}[m]
            ax.set_title(f"{row}: {name}" if row else name, fontsize=9)
            titles.append(ax.get_title())
            if missing:
                ax.text(0.99, 0.02, f"{missing} run(s) without a final error",
                        transform=ax.transAxes, ha="right", va="bottom", fontsize=6,
                        color="0.35")
            ax.tick_params(axis="y", labelsize=7)
            ax.grid(True, lw=0.3, axis="y")
    kinds = {_outcome(s, c) for s, c in zip(runs["status"], runs["converged"], strict=True)}
    entries = [(None, "pose given to the method")]
    entries += [(Line2D([], [], ls="none", marker="*", ms=10, color="k"),
                 "nominal (exact), converged")]
    if (runs[level] == "exact").any() and not runs[runs[level] == "exact"]["converged"].all():
        entries += [(Line2D([], [], ls="none", marker="*", ms=10, mec="k", mfc="white"),
                     "nominal (exact), not converged")]
    entries += [(Line2D([], [], ls="none", marker="o", ms=5, color=c), f"perturbed, {meth}")
                for c, meth in zip(colours, methods, strict=True)]
    entries += [(None, "outcome of the run")]
    entries += [(Line2D([], [], ls="none", marker=mk, ms=5, color="0.3",
                        mfc="0.3" if filled else "none"), txt)
                for o, (mk, filled, txt) in FINAL_MARKERS.items() if o in kinds]
    leg = _legend(fig, entries)
    fig.suptitle(title, fontsize=10)
    if info is not None:
        info.update(figure=fig, axes=axes, titles=titles, legend=leg)
    return _save(fig, path, tight=True)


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


def _cell_fontsize(ax, n_rows: int, n_cols: int, chars: int) -> float:
    """Font size (pt) of a cell number that fits a cell of the drawn axes, or 0 when the
    cells are too small for a legible one (< 4.5 pt)."""
    bb = ax.get_window_extent()
    pt = 72.0 / ax.figure.dpi
    w, h = bb.width * pt / max(n_cols, 1), bb.height * pt / max(n_rows, 1)
    size = min(7.5, 0.55 * h, 0.85 * w / (0.6 * max(chars, 1)))
    return round(size, 1) if size >= 4.5 else 0.0


def convergence_map(runs: pd.DataFrame, path: Path, title: str, *,
                    info: dict | None = None) -> Path:
    """Heat maps per scenario (rows) and rotation axis (columns) of methods (rows of a panel)
    against the initial angle (columns of a panel): colour the success rate of the runs whose
    target is in view at the start, number the closest approach of any point to the image
    border (px, minimum over those runs). A start from which the target is out of view
    (status in :data:`OUT_OF_VIEW`: the method never ran) is grey and hatched, a cell where
    only some seeds are out of view lightly hatched. ``info`` receives the figure and, per
    panel, the methods, angles, cell states, colours, rates, numbers and font size."""
    scens = list(dict.fromkeys(runs["scenario"]))
    axes_ = list(dict.fromkeys(runs["rot_axis"]))
    methods = list(dict.fromkeys(runs["method"]))
    ncols = max(1, min(len(axes_), MAP_COLS))
    chunks = int(np.ceil(len(axes_) / ncols))
    nang = {a: max(1, runs[runs["rot_axis"] == a]["rot_deg"].nunique()) for a in axes_}
    ratios = [max(nang[a] for a in axes_[j::ncols]) for j in range(ncols)]
    cell_w, cell_h = 0.36, 0.24  # inch, shrunk when the figure would grow too wide
    label_w = 0.3 + 0.075 * max(len(str(m)) for m in methods)
    width = label_w + sum(ratios) * cell_w + 0.35 * ncols + 1.1
    if width > 24.0:
        cell_w *= (24.0 - label_w - 0.35 * ncols - 1.1) / (sum(ratios) * cell_w)
        width = 24.0
    nrows = len(scens) * chunks
    fig = _figure(width, nrows * (len(methods) * cell_h + 0.95) + 1.3)
    gs = fig.add_gridspec(nrows, ncols, width_ratios=ratios)
    panels = []
    for si, scen in enumerate(scens):
        for ai, axis in enumerate(axes_):
            g = runs[(runs["scenario"] == scen) & (runs["rot_axis"] == axis)]
            if not len(g):
                continue
            r, c = si * chunks + ai // ncols, ai % ncols
            ax = fig.add_subplot(gs[r, c])
            angles = sorted(g["rot_deg"].unique())
            shape = (len(methods), len(angles))
            state = np.full(shape, "none", dtype=object)
            rate = np.full(shape, np.nan)
            border = np.full(shape, np.nan)
            rgba = np.ones(shape + (4,))
            for i, m in enumerate(methods):
                for j, a in enumerate(angles):
                    cell = g[(g["method"] == m) & (g["rot_deg"] == a)]
                    if not len(cell):
                        continue
                    oov = cell["status"].isin(OUT_OF_VIEW).to_numpy()
                    seen = cell[~oov]
                    if not len(seen):
                        state[i, j] = "out_of_view"
                        rgba[i, j] = to_rgba(OUT_OF_VIEW_COLOR)
                        continue
                    state[i, j] = "partial" if oov.any() else "run"
                    rate[i, j] = seen["converged"].astype(bool).mean()
                    rgba[i, j] = RATE_CMAP(rate[i, j])
                    b = seen["min_border_distance_px"].astype(float).dropna()
                    if len(b):
                        border[i, j] = b.min()
            ax.imshow(rgba, aspect="auto", interpolation="nearest")
            for (i, j), s in np.ndenumerate(state):
                if s in ("out_of_view", "partial"):
                    ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, facecolor="none", lw=0,
                                           edgecolor=OUT_OF_VIEW_EDGE,
                                           hatch=OUT_OF_VIEW_HATCH if s == "out_of_view"
                                           else "/"))
            ax.set_xticks(np.arange(len(angles) + 1) - 0.5, minor=True)
            ax.set_yticks(np.arange(len(methods) + 1) - 0.5, minor=True)
            ax.grid(which="minor", color="white", lw=1.0)
            ax.tick_params(which="minor", length=0)
            ax.tick_params(which="major", length=2)
            ax.set_xticks(range(len(angles)), [f"{a:g}" for a in angles], fontsize=7)
            ax.set_yticks(range(len(methods)), methods if c == 0 else [], fontsize=7)
            xlabel = f"initial rotation (deg) about {axis_words(axis)}"
            ax.set_xlabel(xlabel, fontsize=7.5)
            ax.set_title(str(scen), fontsize=8)
            panels.append({"ax": ax, "scenario": scen, "axis": axis, "methods": methods,
                           "angles": angles, "state": state, "rgba": rgba, "rate": rate,
                           "border": border, "xlabel": xlabel, "fontsize": 0.0})
    all_axes = [p["ax"] for p in panels]
    cb = fig.colorbar(ScalarMappable(Normalize(0, 1), RATE_CMAP), ax=all_axes,
                      shrink=0.6 if nrows * len(methods) >= 8 else 0.95,
                      aspect=30, pad=0.01)
    cb.set_label("success rate of the runs\nwith the target in view", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    handles = [Patch(facecolor=RATE_CMAP(1.0), edgecolor="0.4", lw=0.5,
                     label="converged (rate 1)"),
               Patch(facecolor=RATE_CMAP(0.0), edgecolor="0.4", lw=0.5,
                     label="failed from a start in view: lost a point or did not converge"),
               Patch(facecolor=OUT_OF_VIEW_COLOR, edgecolor=OUT_OF_VIEW_EDGE,
                     hatch=OUT_OF_VIEW_HATCH, lw=0.5,
                     label="target out of view at the start (" + " / ".join(OUT_OF_VIEW)
                     + "): not run, not a failure of the method")]
    if any((p["state"] == "partial").any() for p in panels):
        handles.append(Patch(facecolor="white", edgecolor=OUT_OF_VIEW_EDGE, hatch="/", lw=0.5,
                             label="some seeds out of view (rate over the others)"))
    if any((p["state"] == "none").any() for p in panels):
        handles.append(Patch(facecolor="white", edgecolor="0.4", lw=0.5, label="no run"))
    leg = fig.legend(handles=handles, loc="outside lower center",
                     ncol=min(len(handles), 3 if width > 14 else 2 if width > 9 else 1),
                     fontsize=7.5, handleheight=1.4, handlelength=2.2)
    fig.draw_without_rendering()  # the layout, to size the numbers to the cells
    omitted = False
    for p in panels:
        fin = p["border"][np.isfinite(p["border"])]
        chars = max((len(f"{b:.0f}") for b in fin), default=1)
        size = _cell_fontsize(p["ax"], len(methods), len(p["angles"]), chars)
        p["fontsize"] = size
        # angle labels: every k-th when the cells are narrower than the labels
        ticks = [f"{a:g}" for a in p["angles"]]
        cell_pt = p["ax"].get_window_extent().width * 72.0 / fig.dpi / len(ticks)
        step = int(np.ceil(0.6 * 7 * max(len(t) for t in ticks) * 1.3 / cell_pt))
        if step > 1:
            p["ax"].set_xticks(range(0, len(ticks), step), ticks[::step], fontsize=7)
        omitted |= size == 0 and len(fin) > 0
        if size:
            for (i, j), b in np.ndenumerate(p["border"]):
                if np.isfinite(b):
                    p["ax"].text(j, i, f"{b:.0f}", ha="center", va="center", fontsize=size)
    num = ("number: closest approach of any point to the image border, px"
           if not omitted else "cells too small for the border distance (see table.md)")
    fig.suptitle(f"{title}\ncolour: success rate of the runs whose target is in view at the "
                 f"start; {num}", fontsize=9)
    if info is not None:
        info.update(figure=fig, panels=panels, legend=leg, colorbar=cb)
    return _save(fig, path, tight=True)


def make_figures(study, runs: pd.DataFrame, out: Path) -> list[Path]:
    """All figures of a study from its runs (and kept trajectories); returns the files."""
    files: list[Path] = []
    levels = list(study.level_columns)
    kind = study.kind
    traj = runs["trajectory_file"].astype(object).fillna("") if "trajectory_file" in runs \
        else pd.Series([""] * len(runs), index=runs.index)
    kept = runs[traj != ""]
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
        what = "against pixel noise" if runs["sigma_px"].nunique() > 1 else "per method"
        files.append(sweep(runs, "sigma_px", m, out / "errors_vs_sigma.png",
                           f"{study.name}: final errors {what}", series=series,
                           completed_only=done))
        files.append(distributions(runs, "sigma_px", m, out / "error_distributions.png",
                                   f"{study.name}: final error distributions", series=series,
                                   completed_only=done))
    if kind in ("coarse_pose", "coarse_K"):
        col = "pose_error" if kind == "coarse_pose" else "K_error"
        split = [c for c in levels if c not in OVERLAY[kind]]
        files.append(final_errors(runs, col, out / "final_errors.png",
                                  f"{study.name}: final errors, nominal (*) and perturbed",
                                  split=split))
    if kind == "initial_rotation":
        series = ["method", "rot_axis"] + [c for c in levels if c not in ("rot_axis",
                                                                          "rot_deg")]
        files.append(sweep(runs, "rot_deg", ["settle_time_s", "path_length_m", "e_T"],
                           out / "vs_angle.png", f"{study.name}: against the initial angle",
                           series=series, completed_only=False, rows="scenario"))
        files.append(convergence_map(runs, out / "convergence_map.png",
                                     f"{study.name}: convergence domain"))
    return files
