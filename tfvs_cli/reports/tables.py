"""Study reports: runs.csv, table.csv, table.md, timing.csv per study and the
``reports/README.md`` index.

``runs.csv`` has one row per run (identification, perturbation values, seed, config hash, all
metrics, and the run's ``wall_s``); ``table.csv`` aggregates each group (scenario, method,
perturbation level) over the seeds: n, success rate, statuses, and mean, std, median of every
numeric metric; ``table.md`` shows the study's chosen metrics as "mean ± std [median]" and,
when the study names the paper's numbers, a comparison with them; ``timing.csv`` holds the
wall-clock time per group.

Runs are pure functions of their specification, so ``table.csv`` and ``table.md`` hold no
wall-clock time: the same study gives byte-identical tables on every machine and executor,
fresh or resumed. Wall time, the one number that differs between executions, is in
``runs.csv`` (per run) and ``timing.csv`` (per group) only.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from tfvs_cli import __version__
from tfvs_cli.config.columns import METRIC_COLUMNS, RENAMED_METRICS
from tfvs_cli.config.study import Study
from tfvs_cli.reports.protocol import protocol_lines
from tfvs_cli.reports.statuses import COMPLETED, OUT_OF_VIEW
from tfvs_cli.studies.metrics import path_deviation
from tfvs_cli.studies.store import PROVENANCE_FIELDS

META_JSON = "study.json"
ID_COLUMNS = ("study", "scenario", "method", "controller", "seed")
#: Columns that are neither identification nor aggregated numbers.
TEXT_COLUMNS = ("status", "message", "unneeded_axes", "trajectory_file", "run_id",
                "config_hash", "twin_key", "reused_from")
#: Columns after the metrics in runs.csv, in this order (any other column follows, sorted),
#: so that a fresh and a resumed study write the same columns in the same order.
TAIL_COLUMNS = ("message", "twin_key", "reused_from", "trajectory_file")
#: Wall-clock columns: in runs.csv and timing.csv, never in table.csv / table.md.
TIMING_COLUMNS = ("wall_s",)
TIMING_CSV = "timing.csv"
#: Units and short descriptions for the table legend.
METRIC_HELP = {
    "success_rate": "fraction of the runs with the target in view at the start that end "
                    "within the success thresholds (see Protocol)",
    "iterations": "frames run (until the stop rule)",
    "time_s": "simulated time of the run, s",
    "settle_time_s": "time after which the pose stays within the success thresholds, s",
    "path_length_m": "camera path length, m",
    "path_ratio": "path length / straight-line distance",
    "line_deviation_m": "largest distance of the path from the straight line, m",
    "translation_overshoot": "travel beyond the goal along the start-goal line / distance",
    "rotation_overshoot_deg": "largest swing of a component of θu(^dR_c) past zero, deg",
    "unneeded_rotation_rad": "integral of |w_j| dt over the axes that needed no rotation, rad",
    "rotation_path_rad": "integral of |w| dt, rad",
    "min_border_distance_px": "closest approach of any point to the image border, px",
    "max_speed_m_s": "largest |v|, m/s",
    "max_rate_rad_s": "largest |w|, rad/s",
    "err_T": "final |t_f - t_d|, m (the paper's e_T of Table 2)",
    "err_R": "final rotation angle of ^dR_f, rad (the paper's e_R)",
    "err_I": "final mean |m_f - m_d|, normalised coordinates (the paper's e_I)",
    "final_feature_error_px": "final mean pixel error",
    "path_deviation_m": "largest distance of the path from the nominal run's path, m",
}


def _fmt(x) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if isinstance(x, bool | np.bool_):
        return "yes" if x else "no"
    if isinstance(x, int | np.integer):
        return str(int(x))
    if isinstance(x, float | np.floating):
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        if x == 0:
            return "0"
        if (x == round(x) or abs(x) >= 100) and abs(x) < 1e6:
            return f"{x:.0f}"
        return f"{x:.3g}" if abs(x) >= 1e-3 else f"{x:.2e}"
    return str(x)


# --- frames ------------------------------------------------------------------------------


def runs_frame(study: Study, records: list[dict]) -> pd.DataFrame:
    """One row per run, in the study's run order; the columns depend on the records' fields,
    not on their order (records read back from runs.jsonl have sorted keys), and the
    provenance-only fields of runs.jsonl (``config``, ``pose_delta``) are left out."""
    df = pd.DataFrame.from_records(records)
    df = df.drop(columns=[c for c in PROVENANCE_FIELDS if c in df.columns])
    # runs resumed from a runs.jsonl written before the final errors were renamed (maybe
    # beside runs done now): their values move to the new names
    for old, new in RENAMED_METRICS.items():
        if old in df.columns:
            df[new] = df[old] if new not in df.columns else df[new].combine_first(df[old])
            df = df.drop(columns=[old])
    lead = list(ID_COLUMNS) + list(study.level_columns) + list(study.extra_columns)
    for c in ("drot_x_deg", "drot_y_deg", "drot_z_deg", "dt_x_frac", "dt_y_frac", "dt_z_frac",
              "fx_used", "fy_used", "cx_used", "cy_used"):
        if c in df.columns and c not in lead:
            lead.append(c)
    lead += ["run_id", "config_hash"]
    rest = [c for c in METRIC_COLUMNS if c in df.columns and c not in lead]
    known = [c for c in TAIL_COLUMNS if c in df.columns and c not in lead + rest]
    tail = sorted(c for c in df.columns if c not in lead + rest + known)
    return df[[c for c in lead if c in df.columns] + rest + known + tail]


def add_path_deviation(study: Study, df: pd.DataFrame, out: Path) -> pd.DataFrame:
    """Fill ``path_deviation_m`` for runs whose trajectory and nominal ("exact") twin were
    kept: the largest distance of the camera path from the nominal path (Fig. 15)."""
    cols = [c for c in ("pose_error", "K_error") if c in df.columns]
    if not cols or "trajectory_file" not in df.columns:
        return df
    df = df.copy()
    df["path_deviation_m"] = np.nan
    others = [c for c in study.level_columns if c not in cols]
    cache: dict[str, np.ndarray] = {}

    def path(f):
        if f not in cache:
            cache[f] = np.load(out / f)["w_T_c"][:, :3, 3]
        return cache[f]

    for pc in cols:
        nominal = df[(df[pc] == "exact") & (df["trajectory_file"] != "")]
        keys = ["scenario", "method", "seed"] + others
        for _, nrow in nominal.iterrows():
            sel = np.ones(len(df), bool)
            for k in keys:
                sel &= (df[k] == nrow[k]).to_numpy()
            sel &= (df["trajectory_file"] != "").to_numpy()
            for i in np.flatnonzero(sel):
                df.iloc[i, df.columns.get_loc("path_deviation_m")] = path_deviation(
                    path(df["trajectory_file"].iloc[i]), path(nrow["trajectory_file"]))
    return df


def group_columns(study: Study) -> list[str]:
    return ["scenario", "method"] + list(study.level_columns)


def summary_table(study: Study, runs: pd.DataFrame) -> pd.DataFrame:
    """Per group: n, success rate, statuses, mean/std/median of every numeric metric except
    wall-clock time (:func:`timing_table`).

    With ``report.errors_over: completed`` (the default) the metrics are aggregated over the
    runs that reached the stop rule (``n_completed`` of them): a run that lost a point
    stops wherever the point left, and its "final" error measures nothing.
    """
    keys = group_columns(study)
    numeric = [c for c in METRIC_COLUMNS if c in runs.columns and c not in TEXT_COLUMNS
               and c not in TIMING_COLUMNS and c != "converged"
               and pd.api.types.is_numeric_dtype(runs[c])]
    completed_only = study.report["errors_over"] == "completed"
    rows = []
    for key, g in runs.groupby(keys, sort=False, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        row = dict(zip(keys, key, strict=True))
        row["n"] = len(g)
        done = g[g["status"].isin(COMPLETED)]
        row["n_completed"] = len(done)
        # A start whose target is out of view is no test of the method: its own status,
        # outside the success rate's denominator.
        in_view = g[g["status"] != OUT_OF_VIEW]
        row["n_out_of_view"] = len(g) - len(in_view)
        row["success_rate"] = (float(in_view["converged"].astype(bool).mean()) if len(in_view)
                               else float("nan"))
        counts = g["status"].value_counts()
        row["statuses"] = ", ".join(f"{s}: {n}" for s, n in counts.items())
        agg = done if completed_only else g
        for c in numeric:
            v = agg[c].astype(float)
            mean = float(v.mean()) if len(v) else float("nan")
            std = float(v.std()) if len(v) > 1 else float("nan")
            # identical values: summation round-off is not a spread
            if len(v) > 1 and v.nunique() == 1:
                std = 0.0
            row[f"{c}_mean"] = mean
            row[f"{c}_std"] = std
            row[f"{c}_median"] = float(v.median()) if len(v) else float("nan")
        rows.append(row)
    return pd.DataFrame(rows)


def timing_table(study: Study, runs: pd.DataFrame) -> pd.DataFrame:
    """Per group: ``n`` runs, ``n_timed`` of them executed (not copied from a seed-free
    twin, whose stored ``wall_s`` is 0), and the mean, median and sum of their ``wall_s``."""
    keys = group_columns(study)
    rows = []
    for key, g in runs.groupby(keys, sort=False, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        row = dict(zip(keys, key, strict=True))
        timed = g
        if "reused_from" in g.columns:
            timed = g[g["reused_from"].fillna("").astype(str) == ""]
        wall = (timed["wall_s"].astype(float) if "wall_s" in timed.columns
                else pd.Series([], dtype=float))
        row.update(n=len(g), n_timed=len(timed),
                   wall_s_mean=float(wall.mean()) if len(wall) else float("nan"),
                   wall_s_median=float(wall.median()) if len(wall) else float("nan"),
                   wall_s_sum=float(wall.sum()))
        rows.append(row)
    return pd.DataFrame(rows)


def _cell(row, metric: str) -> str:
    if metric == "success_rate":
        return _fmt(row["success_rate"])
    if metric == "status":
        return str(row["statuses"])
    mean = row.get(f"{metric}_mean")
    if mean is None:
        return "–"
    if row["n"] == 1 or math.isnan(row[f"{metric}_std"]):
        return _fmt(mean)
    return f"{_fmt(mean)} ± {_fmt(row[f'{metric}_std'])} [{_fmt(row[f'{metric}_median'])}]"


def markdown_table(study: Study, table: pd.DataFrame) -> str:
    """The study's chosen metrics per group, as a markdown table (pandas + tabulate)."""
    keys = group_columns(study)
    metrics = study.report["metrics"]
    out = pd.DataFrame({k: table[k].map(_fmt) for k in keys})
    out["n"] = table["n"].astype(int)
    if (table["n_completed"] != table["n"]).any():
        out["n_completed"] = table["n_completed"].astype(int)
    if (table["n_out_of_view"] > 0).any():
        out["n_out_of_view"] = table["n_out_of_view"].astype(int)
    for m in metrics:
        out["statuses" if m == "status" else m] = [_cell(r, m) for _, r in table.iterrows()]
    return out.to_markdown(index=False, disable_numparse=True)


def _short(row, metric: str) -> str:
    """A compact cell: the mean (n > 1: with the median), or the dominant status."""
    if metric == "status":
        counts = [x.split(": ") for x in str(row["statuses"]).split(", ")]
        top = max(counts, key=lambda c: int(c[1]))
        return top[0] if int(top[1]) == row["n"] else f"{top[0]} {top[1]}/{row['n']}"
    if metric == "success_rate":
        return _fmt(row["success_rate"])
    mean = row.get(f"{metric}_mean")
    if mean is None:
        return "–"
    if row["n"] > 1 and not math.isnan(row[f"{metric}_std"]):
        return f"{_fmt(mean)} [{_fmt(row[f'{metric}_median'])}]"
    return _fmt(mean)


def pivot_tables(study: Study, table: pd.DataFrame) -> list[tuple[str, str]]:
    """``report.pivot``: one compact table per value metric, the pivot column across."""
    pv = study.report["pivot"]
    if not pv:
        return []
    col = pv["columns"]
    keys = [k for k in group_columns(study) if k != col]
    levels = list(dict.fromkeys(table[col]))
    if all(isinstance(v, int | float | np.number) for v in levels):
        levels.sort()
    out = []
    for metric in pv["values"]:
        rows = []
        for key, g in table.groupby(keys, sort=False, dropna=False):
            key = key if isinstance(key, tuple) else (key,)
            row = {k: _fmt(v) for k, v in zip(keys, key, strict=True)}
            for lv in levels:
                sel = g[g[col] == lv]
                row[f"{col}={_fmt(lv)}"] = _short(sel.iloc[0], metric) if len(sel) else "–"
            rows.append(row)
        out.append((metric, pd.DataFrame(rows).to_markdown(index=False,
                                                           disable_numparse=True)))
    return out


def paper_table(study: Study, table: pd.DataFrame) -> str | None:
    """Ours beside the paper's numbers (``report.paper``), with ratios to one method."""
    paper = study.report["paper"]
    if not paper:
        return None
    sel = np.ones(len(table), bool)
    for k, v in paper["match"].items():
        sel &= (table[k] == v).to_numpy()
    sub = table[sel]
    metrics = list(dict.fromkeys(m for vals in paper["values"].values() for m in vals))
    ref = paper["ratio_to"]
    rows = []
    ours_ref = sub[sub["method"] == ref].iloc[0] if ref and (sub["method"] == ref).any() \
        else None
    paper_ref = paper["values"].get(ref, {}) if ref else {}
    for _, r in sub.iterrows():
        vals = paper["values"].get(r["method"], {})
        row = {"scenario": r["scenario"], "method": r["method"], "n": int(r["n"]),
               "n_completed": int(r["n_completed"]), "success": _fmt(r["success_rate"])}
        for m in metrics:
            ours = r.get(f"{m}_mean", float("nan"))
            row[f"{m} ours"] = _fmt(ours)
            row[f"{m} paper"] = _fmt(vals.get(m, float("nan")))
            if ref:
                o_ref = np.nan if ours_ref is None else ours_ref.get(f"{m}_mean", np.nan)
                row[f"{m} ours/{ref}"] = _fmt(ours / o_ref if o_ref else np.nan)
                p = vals.get(m, np.nan)
                row[f"{m} paper/{ref}"] = _fmt(p / paper_ref[m] if m in paper_ref else np.nan)
        rows.append(row)
    if not rows:
        return None
    return pd.DataFrame(rows).to_markdown(index=False, disable_numparse=True)


# --- files -------------------------------------------------------------------------------


def atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_study_meta(study: Study, out: Path, n_runs: int) -> None:
    """``study.json`` (what the index reads) and ``study.yaml`` (the study as given)."""
    meta = {
        "name": study.name, "description": study.description, "source": study.source,
        "runs": n_runs, "kind": study.kind,
        "perturbations": [p.model_dump() for p in study.perturbations],
        "methods": [m.label for m in study.methods],
        "scenarios": [{"label": s.label, "path": s.path} for s in study.scenarios],
        "seeds": list(study.seeds), "package": f"tfvs {__version__}",
    }
    write_meta_files(out, meta, study.source, study.raw)


def write_meta_files(out: Path, meta: dict, source: str, raw: dict) -> list[Path]:
    """``study.json`` (``meta``, what the index reads) and ``study.yaml`` (the study file as
    read, ``raw``) of any study folder."""
    atomic_write(out / META_JSON, json.dumps(meta, indent=1, sort_keys=True, default=str))
    atomic_write(out / "study.yaml", f"# copied from {source}\n"
                 + yaml.safe_dump(raw, sort_keys=False, width=100))
    return [out / META_JSON, out / "study.yaml"]


def _write_csv(df: pd.DataFrame, path: Path) -> Path:
    tmp = path.with_name(path.name + ".part")
    df.to_csv(tmp, index=False)
    os.replace(tmp, path)
    return path


def write_reports(study: Study, records: list[dict], out: Path) -> list[Path]:
    """runs.csv, table.csv, timing.csv, table.md and the figures of one study; returns the
    files."""
    from tfvs_cli.reports import figures

    # this phase takes ~20 s on the big studies, even when every run was resumed: say so
    print(f"{study.name}: writing the tables and figures to {out}/ ...", file=sys.stderr,
          flush=True)
    runs = add_path_deviation(study, runs_frame(study, records), out)
    files = [_write_csv(runs, out / "runs.csv")]
    table = summary_table(study, runs)
    files.append(_write_csv(table, out / "table.csv"))
    timing = timing_table(study, runs)
    files.append(_write_csv(timing, out / TIMING_CSV))
    if any(m in TIMING_COLUMNS for m in study.report["metrics"]):
        # asked for by name: table.md shows it (and then differs between executions); the
        # two tables come from the same grouping, row for row
        table = table.assign(wall_s_mean=timing["wall_s_mean"].to_numpy(),
                             wall_s_std=float("nan"),
                             wall_s_median=timing["wall_s_median"].to_numpy())
    figs = figures.make_figures(study, runs, out) if study.figures.enabled else []
    # stale figures are removed by reports.study.run_and_report, if tfvs drew them
    atomic_write(out / "table.md", study_markdown(study, runs, table, figs, out))
    files.append(out / "table.md")
    return files + figs


def study_markdown(study: Study, runs: pd.DataFrame, table: pd.DataFrame, figs, out) -> str:
    """The whole ``table.md`` of a study."""
    lines = [f"# Study `{study.name}`", ""]
    if study.description:
        lines += [study.description.strip(), ""]
    pert = "; ".join(", ".join(f"{k}={v}" for k, v in p.model_dump().items() if v is not None)
                     for p in study.perturbations)
    lines += protocol_lines(study) + [
        f"Source `{study.source}`; {len(runs)} runs: {len(study.scenarios)} scenario(s) × "
        f"{len(study.methods)} method(s) × {len(study.levels)} perturbation level(s) × "
        f"{len(study.seeds)} seed(s). Perturbation: {pert}.",
        "Every run is in `runs.csv` with its seed and `config_hash` (the resolved scenario "
        "configuration is in `runs.jsonl`). " + (
            "`wall_s` is the mean wall-clock time of the group's executed runs (`timing.csv`): "
            "unlike every other number here, it differs between executions."
            if any(m in TIMING_COLUMNS for m in study.report["metrics"]) else
            "Wall-clock times are left out of the tables: they are in `runs.csv` (`wall_s`) "
            "and, per group, in `timing.csv`."), "",
    ]
    if (table["n"] > 1).any():
        over = ("the runs of each group that reached the stop rule (`n_completed`; runs "
                "that lost a point are counted in `statuses` only)"
                if study.report["errors_over"] == "completed" else "all runs of each group")
        lines += [f"Cells: mean ± std [median] over {over}.", ""]
    pivots = pivot_tables(study, table)
    for metric, md in pivots:
        cell = ("the dominant status (count/n when not all)" if metric == "status"
                else "mean [median]" if (table["n"] > 1).any() else "value")
        lines += [f"### `{metric}` by `{study.report['pivot']['columns']}` ({cell})", "", md,
                  ""]
    if study.kind == "latency":
        from tfvs_cli.reports.figures.delay import margin_lines

        lines += margin_lines(study, runs)
    if pivots or study.kind == "latency":
        lines += ["### All metrics", ""]
    lines += [markdown_table(study, table), ""]
    pt = paper_table(study, table)
    if pt:
        cond = ", ".join(f"{k} = {v}" for k, v in study.report["paper"]["match"].items())
        lines += [f"## Beside the paper{f' ({cond})' if cond else ''}", ""]
        if study.report["paper"]["note"]:
            lines += [study.report["paper"]["note"].strip(), ""]
        lines += [pt, ""]
    return "\n".join(lines + footer_lines(study.report["metrics"], METRIC_HELP, figs, out))


def footer_lines(metrics, help_: dict, figs, out: Path) -> list[str]:
    """The end of a ``table.md``: the legend of the metrics shown and links to the figures."""
    lines = []
    legend = [m for m in metrics if m in help_]
    if legend:
        lines += ["Metrics: " + "; ".join(f"`{m}` {help_[m]}" for m in legend) + ".", ""]
    if figs:
        lines += ["## Figures", ""]
        lines += [f"- [{Path(f).name}]({Path(f).relative_to(out).as_posix()})" for f in figs]
        lines.append("")
    return lines
