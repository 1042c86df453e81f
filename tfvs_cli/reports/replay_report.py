"""Reports of a replay study: ``runs.csv``, ``table.csv``, ``table.md`` and the figures, from
the cells' rows and per-frame series (:mod:`tfvs_cli.reports.replay_study` runs them).

``runs.csv`` has one row per cell (log x method x perturbation level x seed): identification,
seed, the log's path and config hash, the perturbation actually applied, status and every
metric of :func:`tfvs_cli.pipeline.replay_open_loop.deviation_metrics`, plus ``wall_s``.
``table.csv`` aggregates each group (log, method, level) over its seeds (and, for coarse
kinds, their sign patterns): n, statuses, mean, std and median of every numeric metric;
``table.md`` shows the study's chosen metrics as "mean ± std [median]" after a Protocol
section. As in closed-loop studies, wall-clock time is in ``runs.csv`` only: the tables of
the same study are byte-identical on every machine.

Figures (matplotlib Agg canvas, the style of :mod:`tfvs_cli.reports.figures.style`):

* ``<log>_twist_deviation.png``: |Δu_k| against time, one panel per method, one line per
  level (median over the seeds, interquartile band);
* ``drift_vs_level.png``: the final open-loop drift (translation, rotation) and the rms twist
  deviation against the level, one line per method (median, interquartile band, mean x).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.lines import Line2D

from tfvs_cli.config.columns import RENAMED_METRICS
from tfvs_cli.config.replay_study import REPLAY_METRICS, ReplayStudy
from tfvs_cli.reports.figures.style import _figure, _save, palette, slug, value_text
from tfvs_cli.reports.tables import _fmt, footer_lines

#: Identifying columns of a replay row, first in runs.csv.
ID_COLUMNS = ("study", "log", "log_path", "config_hash", "logged_method", "method",
              "controller", "seed")
#: Descriptive columns of the perturbation applied to a cell (after the level columns).
APPLIED_COLUMNS = ("drot_x_deg", "drot_y_deg", "drot_z_deg", "dt_x_frac", "dt_y_frac",
                   "dt_z_frac", "fx_used", "fy_used", "cx_used", "cy_used")
#: Columns that are not aggregated.
TEXT_COLUMNS = ("status", "message", "cell_id", "reference_regenerated")
TIMING_COLUMNS = ("wall_s",)
#: Metrics in words, for the table legend.
METRIC_HELP = {
    "frames": "frames replayed",
    "twist_dev_rms": "rms over the frames of |Δu_k|, the norm of the 6-vector (v, w) "
                     "deviation (m/s and rad/s mixed)",
    "twist_dev_max": "largest |Δu_k|",
    "v_dev_rms": "rms of |Δv_k|, m/s",
    "w_dev_rms": "rms of |Δw_k|, rad/s",
    "error_dev_rms": "rms of the difference of the method's error norms",
    "error_vs_log_rms": "rms difference of the error norm from the logged /servo/errors "
                        "error (same controller as the log only)",
    "twist_vs_log_rms": "rms |u_k - u_k(log)|: difference from the logged twist",
    "twist_vs_log_max": "largest |u_k - u_k(log)|",
    "drift_translation_m": "|t| of the open-loop drift pose at the end, m",
    "drift_rotation_rad": "rotation angle of the drift pose at the end, rad",
    "max_drift_translation_m": "largest |t| of the drift pose over the frames, m",
    "max_drift_rotation_rad": "largest rotation angle of the drift pose over the frames, rad",
}
for _ax in ("vx", "vy", "vz", "wx", "wy", "wz"):
    METRIC_HELP[f"twist_dev_{_ax}_rms"] = f"rms of the {_ax} deviation"
LABELS = {
    "twist_dev_rms": "rms |Δu| (m/s, rad/s)",
    "drift_translation_m": "final drift translation (m)",
    "drift_rotation_rad": "final drift rotation (rad)",
}


def group_columns(study: ReplayStudy) -> list[str]:
    return ["log", "method"] + list(study.level_columns)


def runs_frame(study: ReplayStudy, rows: list[dict]) -> pd.DataFrame:
    """One row per cell in the study's order, with a fixed column order."""
    df = pd.DataFrame.from_records(rows)
    lead = list(ID_COLUMNS) + list(study.level_columns) + list(study.extra_columns)
    lead += [c for c in APPLIED_COLUMNS if c in df.columns] + ["cell_id", "frames", "status"]
    metrics = [c for c in REPLAY_METRICS if c in df.columns and c not in lead]
    tail = [c for c in ("reference_regenerated", "message", "wall_s") if c in df.columns]
    rest = sorted(c for c in df.columns if c not in lead + metrics + tail)
    return df[[c for c in lead if c in df.columns] + metrics + rest + tail]


def _numeric(runs: pd.DataFrame) -> list[str]:
    return [c for c in REPLAY_METRICS if c in runs.columns and c not in TEXT_COLUMNS
            and pd.api.types.is_numeric_dtype(runs[c])]


def summary_table(study: ReplayStudy, runs: pd.DataFrame) -> pd.DataFrame:
    """Per group (log, method, level): n, statuses, and the mean, std and median of every
    numeric metric over the group's cells (NaN values left out)."""
    keys = group_columns(study)
    rows = []
    for key, g in runs.groupby(keys, sort=False, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        row = dict(zip(keys, key, strict=True))
        row["n"] = len(g)
        row["n_ok"] = int((g["status"] == "ok").sum())
        row["statuses"] = ", ".join(f"{s}: {n}" for s, n in g["status"].value_counts().items())
        for c in _numeric(runs):
            v = g[c].astype(float).dropna()
            row[f"{c}_mean"] = float(v.mean()) if len(v) else float("nan")
            std = float(v.std()) if len(v) > 1 else float("nan")
            if len(v) > 1 and v.nunique() == 1:
                std = 0.0  # identical values: summation round-off is not a spread
            row[f"{c}_std"] = std
            row[f"{c}_median"] = float(v.median()) if len(v) else float("nan")
        rows.append(row)
    return pd.DataFrame(rows)


def _cell(row, metric: str) -> str:
    if metric == "status":
        return str(row["statuses"])
    mean = row.get(f"{metric}_mean")
    if mean is None:
        return "–"
    std = row.get(f"{metric}_std")
    if row["n"] == 1 or std is None or math.isnan(std):
        return _fmt(mean)
    return f"{_fmt(mean)} ± {_fmt(std)} [{_fmt(row[f'{metric}_median'])}]"


def markdown_table(study: ReplayStudy, table: pd.DataFrame) -> str:
    keys = group_columns(study)
    out = pd.DataFrame({k: table[k].map(_fmt) for k in keys})
    out["n"] = table["n"].astype(int)
    if (table["n_ok"] != table["n"]).any():
        out["n_ok"] = table["n_ok"].astype(int)
    for m in study.report["metrics"]:
        out["statuses" if m == "status" else m] = [_cell(r, m) for _, r in table.iterrows()]
    return out.to_markdown(index=False, disable_numparse=True)


def _swept(study: ReplayStudy, runs: pd.DataFrame) -> str | None:
    """The level column to put across compact tables: the first one that varies."""
    for c in study.level_columns:
        if c in runs.columns and runs[c].nunique() > 1:
            return c
    return None


PIVOT_METRICS = ("twist_dev_rms", "drift_translation_m", "drift_rotation_rad")


def pivot_tables(study: ReplayStudy, table: pd.DataFrame, col: str | None) -> list:
    """Compact tables: one per metric of :data:`PIVOT_METRICS`, the swept level across,
    "mean [median]" cells."""
    if col is None:
        return []
    keys = [k for k in group_columns(study) if k != col]
    levels = list(dict.fromkeys(table[col]))
    if all(isinstance(v, int | float | np.number) for v in levels):
        levels.sort()
    out = []
    for metric in PIVOT_METRICS:
        rows = []
        for key, g in table.groupby(keys, sort=False, dropna=False):
            key = key if isinstance(key, tuple) else (key,)
            row = {k: _fmt(v) for k, v in zip(keys, key, strict=True)}
            for lv in levels:
                sel = g[g[col] == lv]
                if not len(sel):
                    row[f"{col}={_fmt(lv)}"] = "–"
                    continue
                r = sel.iloc[0]
                cell = _fmt(r[f"{metric}_mean"])
                if r["n"] > 1 and not math.isnan(r[f"{metric}_median"]):
                    cell += f" [{_fmt(r[f'{metric}_median'])}]"
                row[f"{col}={_fmt(lv)}"] = cell
            rows.append(row)
        out.append((metric, pd.DataFrame(rows).to_markdown(index=False,
                                                           disable_numparse=True)))
    return out


def study_markdown(study: ReplayStudy, runs: pd.DataFrame, table: pd.DataFrame,
                   protocol: list[str], figs: list, out: Path) -> str:
    """The whole ``table.md`` of a replay study."""
    lines = [f"# Replay study `{study.name}`", ""]
    if study.description:
        lines += [study.description.strip(), ""]
    lines += protocol
    lines += [f"Source `{study.source}`; {len(runs)} cells: {len(study.logs)} log(s) × "
              f"{len(study.methods)} method(s) × {len(study.levels)} perturbation level(s) × "
              f"{len(study.seeds)} seed(s). Every cell is a row of `runs.csv` with its seed, "
              "the log's path and `config_hash`; wall-clock times are in `runs.csv` "
              "(`wall_s`) only.", ""]
    if (table["n"] > 1).any():
        lines += ["Cells: mean ± std [median] over the cells of each group (its seeds"
                  + (" and sign patterns" if study.extra_columns else "") + ").", ""]
    col = _swept(study, runs)
    for metric, md in pivot_tables(study, table, col):
        lines += [f"### `{metric}` by `{col}` (mean [median])", "", md, ""]
    if col is not None:
        lines += ["### All metrics", ""]
    lines += [markdown_table(study, table), ""]
    return "\n".join(lines + footer_lines(study.report["metrics"], METRIC_HELP, figs, out))


# --- figures -------------------------------------------------------------------------------


def _level_key(study: ReplayStudy, row) -> str:
    cols = [c for c in study.level_columns]
    if not cols:
        return "no perturbation"
    return ", ".join(f"{c} = {value_text(c, row[c])}" for c in cols)


def twist_deviation_figure(study: ReplayStudy, runs: pd.DataFrame, series: dict, log: str,
                           dt: float, path: Path, info: dict | None = None) -> Path:
    """|Δu_k| against time for one log: one panel per method, one line per level (the
    median over the level's cells, interquartile band). Zero deviations (e.g. σ = 0) cannot
    be drawn on the log axis and are listed in the legend as "= 0"."""
    sub = runs[runs["log"] == log]
    methods = list(dict.fromkeys(sub["method"]))
    keys = [_level_key(study, r) for _, r in sub.iterrows()]
    sub = sub.assign(_level=keys)
    levels = list(dict.fromkeys(keys))
    colours = dict(zip(levels, palette(len(levels)), strict=True))
    ncol = min(3, len(methods))
    nrow = -(-len(methods) // ncol)
    fig = _figure(4.0 * ncol + 2.6, 3.0 * nrow + 0.5)
    drawn = {}
    for p, meth in enumerate(methods):
        ax = fig.add_subplot(nrow, ncol, p + 1)
        zeros = []
        for lev in levels:
            g = sub[(sub["method"] == meth) & (sub["_level"] == lev)]
            curves = [series[c]["dev"] for c in g["cell_id"] if c in series]
            if not curves:
                continue
            n = min(len(c) for c in curves)
            if n == 0:
                continue
            a = np.array([c[:n] for c in curves])
            t = np.arange(n) * dt
            med = np.median(a, axis=0)
            zero = not np.any(a > 0)
            drawn.setdefault(lev, True)
            drawn[lev] = drawn[lev] and zero
            if zero:
                zeros.append(_short_level(study, g.iloc[0]).replace("\n", ", "))
                continue
            q1, q3 = np.percentile(a, [25, 75], axis=0)
            pos = med > 0
            ax.plot(t[pos], med[pos], color=colours[lev], lw=1.2)
            if len(curves) > 1:
                ax.fill_between(t, np.where(q1 > 0, q1, np.nan), np.where(q3 > 0, q3, np.nan),
                                color=colours[lev], alpha=0.2, lw=0)
        if zeros and len(zeros) < len(levels):
            ax.text(0.02, 0.02, "= 0, not drawn:\n" + "\n".join(zeros), fontsize=6,
                    transform=ax.transAxes, va="bottom", color="0.35", clip_on=True,
                    in_layout=False)
        ax.set_yscale("log")
        ax.set_title(meth, fontsize=9)
        ax.set_xlabel("time (s)", fontsize=8)
        if p % ncol == 0:
            ax.set_ylabel("|Δu| (m/s, rad/s)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, which="major", alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=colours[lev], lw=2) for lev in levels if lev in drawn]
    texts = [lev + (" (= 0, not drawn)" if drawn[lev] else "") for lev in levels if lev in drawn]
    fig.legend(handles, texts, loc="outside right upper", fontsize=7)
    fig.suptitle(f"{study.name}: twist deviation from the unperturbed replay, {log} "
                 "(median, interquartile band)", fontsize=9)
    if info is not None:
        info.update(methods=methods, levels=levels, zero={k: v for k, v in drawn.items()})
    return _save(fig, path, tight=True)


def _short_level(study: ReplayStudy, row) -> str:
    """A level as a tick label: ``pose exact`` / ``K coarse`` on separate lines."""
    return "\n".join(f"{c.removesuffix('_error')} {value_text(c, row[c])}"
                     for c in study.level_columns) or "none"


def drift_figure(study: ReplayStudy, runs: pd.DataFrame, path: Path,
                 info: dict | None = None) -> Path:
    """Final drift translation, rotation and rms twist deviation against the level, one
    series per method (and log, when there are several): the median with the interquartile
    range and the mean (x). A single numeric level column (e.g. σ) gives a numeric axis and
    lines; otherwise the levels are categories, the series side by side at each."""
    metrics = ["drift_translation_m", "drift_rotation_rad", "twist_dev_rms"]
    keys = [_level_key(study, r) for _, r in runs.iterrows()]
    runs = runs.assign(_level=keys)
    varying = [c for c in study.level_columns if runs[c].nunique() > 1]
    numeric = (len(varying) == 1 and len(study.level_columns) == 1
               and pd.api.types.is_numeric_dtype(runs[varying[0]]))
    levels = list(dict.fromkeys(keys))
    ticks = {k: _short_level(study, runs[runs["_level"] == k].iloc[0]) for k in levels}
    if numeric:
        xcol = varying[0]
        xs_of = {lev: float(runs[runs["_level"] == lev][xcol].iloc[0]) for lev in levels}
    else:
        xs_of = {lev: float(i) for i, lev in enumerate(levels)}
    series_col = ["method"] if runs["log"].nunique() == 1 else ["log", "method"]
    labels = [", ".join(str(r[c]) for c in series_col) for _, r in runs.iterrows()]
    runs = runs.assign(_series=labels)
    names = list(dict.fromkeys(labels))
    colours = dict(zip(names, palette(len(names)), strict=True))
    width = 0.8 / max(len(names), 1)  # categorical: the series side by side
    panel_w = 3.4 if numeric else max(3.4, 0.9 * len(levels))
    fig = _figure(panel_w * len(metrics) + 2.2, 3.5)
    drawn = {}
    for p, m in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics), p + 1)
        for j, name in enumerate(names):
            g = runs[runs["_series"] == name]
            xs, med, lo, hi, mean = [], [], [], [], []
            for lev in levels:
                v = g[g["_level"] == lev][m].astype(float).dropna().to_numpy()
                if not len(v):
                    continue
                off = 0.0 if numeric else (j - (len(names) - 1) / 2) * width
                xs.append(xs_of[lev] + off)
                med.append(np.median(v))
                lo.append(np.percentile(v, 25))
                hi.append(np.percentile(v, 75))
                mean.append(v.mean())
            if not xs:
                continue
            c = colours[name]
            if numeric:
                ax.plot(xs, med, color=c, marker="o", ms=4, lw=1.3)
                ax.fill_between(xs, lo, hi, color=c, alpha=0.18, lw=0)
            else:
                med_a = np.asarray(med)
                ax.errorbar(xs, med, yerr=[med_a - np.asarray(lo), np.asarray(hi) - med_a],
                            color=c, marker="o", ms=4, ls="none", lw=1.2, capsize=2)
            ax.plot(xs, mean, color=c, marker="x", ls="none", ms=5)
            drawn.setdefault(m, {})[name] = med
        ax.set_ylabel(LABELS.get(m, m), fontsize=8)
        if numeric:
            ax.set_xlabel("pixel noise σ (px)" if xcol == "sigma_px" else xcol, fontsize=8)
        else:
            ax.set_xticks([xs_of[lev] for lev in levels])
            ax.set_xticklabels([ticks[lev] for lev in levels], fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=colours[n], marker="o", lw=1.3) for n in names]
    handles.append(Line2D([], [], color="0.3", marker="x", ls="none"))
    band = "band" if numeric else "bar"
    fig.legend(handles, names + [f"mean (o: median, {band}: interquartile range)"],
               loc="outside right upper", fontsize=7)
    fig.suptitle(f"{study.name}: open-loop drift and twist deviation against the level",
                 fontsize=9)
    if info is not None:
        info.update(levels=levels, series=names, medians=drawn, numeric=numeric)
    return _save(fig, path, tight=True)


def _file_stem(label: str) -> str:
    """A log label as a file-name stem (``replay_demo.proposed`` -> ``replay_demo_proposed``)."""
    return slug(str(label).replace(".", "_"))


def make_figures(study: ReplayStudy, runs: pd.DataFrame, series: dict, dts: dict,
                 out: Path) -> list[Path]:
    """Every figure of a replay study; returns the files written."""
    files = []
    for log in dict.fromkeys(runs["log"]):
        files.append(twist_deviation_figure(study, runs, series, log, dts[log],
                                            out / f"{_file_stem(log)}_twist_deviation.png"))
    if len(runs):
        files.append(drift_figure(study, runs, out / "drift_vs_level.png"))
    closed = study.report.get("closed_loop")
    if closed and (Path(closed) / "table.csv").is_file() and len(runs):
        files.append(open_vs_closed_figure(study, runs, Path(closed) / "table.csv",
                                           out / "open_vs_closed.png"))
    return files


def open_vs_closed_figure(study: ReplayStudy, runs: pd.DataFrame, closed_csv: Path,
                          path: Path, *, info: dict | None = None) -> Path:
    """Open-loop sensitivity beside closed-loop robustness: for each method and perturbation
    level present in both studies, the replay's mean twist deviation (x) against the
    closed-loop study's mean final err_T and err_R (y), log-log; unperturbed cells (zero
    deviation) are left out."""
    closed = pd.read_csv(closed_csv)
    # a closed-loop table written before the final errors were renamed (e_T -> err_T)
    closed = closed.rename(columns={f"{o}_{s}": f"{n}_{s}" for o, n in RENAMED_METRICS.items()
                                    for s in ("mean", "std", "median")
                                    if f"{n}_{s}" not in closed.columns})
    levels = [c for c in study.level_columns if c in closed.columns]
    keys = ["method"] + levels
    open_ = (runs.groupby(keys, sort=False, dropna=False)["twist_dev_rms"].mean()
             .rename("twist_dev_rms").reset_index())
    both = open_.merge(closed, on=keys, how="inner")
    both = both[both["twist_dev_rms"] > 0]
    fig = _figure(11, 4.2)
    axes = fig.subplots(1, 2)
    methods = list(dict.fromkeys(both["method"]))
    colours = dict(zip(methods, palette(len(methods)), strict=True))
    lev_text = both[levels].astype(str).agg(", ".join, axis=1) if levels else pd.Series(
        [""] * len(both), index=both.index)
    markers = dict(zip(dict.fromkeys(lev_text), "osD^v<>P*X", strict=False))
    for ax, metric, label in ((axes[0], "err_T_mean", "closed loop: final err_T (m)"),
                              (axes[1], "err_R_mean", "closed loop: final err_R (rad)")):
        for (_, r), lev in zip(both.iterrows(), lev_text, strict=True):
            if not r.get(metric, 0) > 0:
                continue
            ax.scatter(r["twist_dev_rms"], r[metric], color=colours[r["method"]],
                       marker=markers.get(lev, "o"), s=45, edgecolor="k", linewidth=0.5)
            ax.annotate(r["method"], (r["twist_dev_rms"], r[metric]), fontsize=7,
                        xytext=(4, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("open loop: twist deviation rms (replay)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    handles = [Line2D([], [], color="0.3", marker=m, ls="", label=lv or "perturbed")
               for lv, m in markers.items()]
    fig.legend(handles=handles, title=", ".join(levels) or "level", loc="outside right upper",
               fontsize=8)
    fig.suptitle(f"{study.name}: open-loop sensitivity against closed-loop robustness "
                 f"({closed_csv.parent.name})")
    if info is not None:
        info.update(points=len(both), methods=methods, levels=list(markers))
    return _save(fig, path, tight=True)


__all__ = ["ID_COLUMNS", "METRIC_HELP", "drift_figure", "make_figures", "markdown_table",
           "open_vs_closed_figure",
           "runs_frame", "study_markdown", "summary_table", "twist_deviation_figure"]
