"""Shared style of the study figures: canvas, palette and line styles, labels in words,
legends, outcome classes and the constants every figure uses.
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
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

BY_LEVEL = ("none", "pixel_noise", "real_points")
COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
          "#7f7f7f", "#bcbd22", "#17becf"]
MAX_PANELS = 6
#: Beyond this many overlaid trajectories only the bold one gets its own legend entry.
MAX_LEGEND = 10
#: Columns overlaid in one figure, per perturbation type (the others split figures).
OVERLAY = {"coarse_pose": ("pose_error", "pose_pattern"), "coarse_K": ("K_error", "K_pattern"),
           "initial_rotation": ("rot_axis", "rot_deg"), "latency": ("gain_scale",)}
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
    "err_T": "final err_T = |t - t_d| (m)",
    "err_R": "final err_R, rotation error (rad)",
    "err_I": "final err_I, image error (normalised)",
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




#: Column names in words, for legend headers.
COLUMN_WORDS = {"rot_axis": "rotation axis", "sigma_px": "pixel noise σ (px)"}
#: Final-error markers by outcome: (marker, filled, legend text).
FINAL_MARKERS = {
    "converged": ("o", True, "converged"),
    "limit": ("o", False, "stopped at the frame limit, not within the thresholds"),
    "lost": ("x", True, "lost a point (its final error measures little)"),
    "other": ("x", True, "other failure"),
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
