"""The convergence map: success against the initial rotation, one panel per scenario and
axis, starts with the target out of view drawn apart.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize, to_rgba
from matplotlib.patches import Patch, Rectangle

from tfvs_cli.reports.figures.style import (
    MAP_COLS,
    OUT_OF_VIEW,
    OUT_OF_VIEW_COLOR,
    OUT_OF_VIEW_EDGE,
    OUT_OF_VIEW_HATCH,
    RATE_CMAP,
    _figure,
    _save,
    axis_words,
)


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
