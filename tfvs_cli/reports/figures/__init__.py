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

from pathlib import Path

import numpy as np
import pandas as pd

from tfvs_cli.reports.figures.maps import _level_label, convergence_map
from tfvs_cli.reports.figures.style import (
    BY_LEVEL,
    MAX_PANELS,
    OUT_OF_VIEW,
    OUT_OF_VIEW_COLOR,
    OVERLAY,
    RATE_CMAP,
    _load,
    axis_words,
    palette,
    series_styles,
    slug,
)
from tfvs_cli.reports.figures.summaries import (
    comparison_bars,
    distributions,
    final_errors,
    grouped_bars,
    sweep,
)
from tfvs_cli.reports.figures.trajectories import (
    camera_paths,
    control_inputs,
    error_curves,
    image_trajectories,
)

__all__ = ["OUT_OF_VIEW", "OUT_OF_VIEW_COLOR", "RATE_CMAP", "axis_words", "camera_paths",
           "comparison_bars", "control_inputs", "convergence_map", "distributions",
           "error_curves", "final_errors", "grouped_bars", "image_trajectories",
           "make_figures", "palette", "series_styles", "sweep"]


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
        m = ["err_T", "err_R", "err_I"]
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
        files.append(sweep(runs, "rot_deg", ["settle_time_s", "path_length_m", "err_T"],
                           out / "vs_angle.png", f"{study.name}: against the initial angle",
                           series=series, completed_only=False, rows="scenario"))
        files.append(convergence_map(runs, out / "convergence_map.png",
                                     f"{study.name}: convergence domain"))
    if kind == "latency":
        from tfvs_cli.reports.figures.delay import stability_boundary

        files.append(stability_boundary(study, runs, out / "stability_boundary.png",
                                        f"{study.name}: stability boundary"))
    return files
