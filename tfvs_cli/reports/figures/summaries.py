"""Summary figures from ``runs.csv``: errors against a level (lines, or grouped bars for one
level), their distributions, final errors under coarse calibration, comparison bars.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.lines import Line2D

from tfvs_cli.reports.figures.style import (
    COLORS,
    FINAL_MARKERS,
    LABELS,
    OUT_OF_VIEW,
    OUTCOMES,
    _figure,
    _legend,
    _level_text,
    _outcome,
    _positive,
    _save,
    palette,
    series_styles,
)
from tfvs_cli.reports.statuses import COMPLETED


def sweep(runs: pd.DataFrame, x: str, metrics: list, path: Path, title: str, *,
          series: list, logy=True, completed_only=True, rows: str | None = None,
          info: dict | None = None) -> Path:
    """Median (line), interquartile band and mean (x) of metrics against ``x``, one line per
    series (the columns in ``series`` joined; see :func:`series_styles`), plus the success
    rate of the runs whose target is in view at the start; one row of panels per level of
    ``rows`` (e.g. the scenario). The legend sits beside the panels. With ``completed_only``
    the metrics use only the runs that reached the stop rule. A single level of ``x`` gives
    :func:`grouped_bars` instead."""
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


def final_errors(runs: pd.DataFrame, level: str, path: Path, title: str, *,
                 split: list | None = None, info: dict | None = None) -> Path:
    """Final err_T and err_R of each method, nominal (black star) against perturbed levels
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
        for p, m in enumerate(("err_T", "err_R")):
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
            name = {"err_T": "final |t - t_d| (m)", "err_R": "final rotation error (rad)"}[m]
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
