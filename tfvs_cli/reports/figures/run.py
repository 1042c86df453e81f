"""The figures of one run, drawn from its log alone (``tfvs plot RUN.mcap``).

The paper's section 6 shows, for each run, the image trajectories (Figs. 4, 7, 10), the
camera path in 3-D (Figs. 3, 6, 9), the control inputs (Figs. 5, 8, 11); this module draws
those for any run log, plus the pose errors, the error features e_T, e_Q of (31) and, for the
proposed method, the adaptive estimate d̂* of (36) with the true d* and the Lyapunov function
V of (39).

Only :func:`read_run_series` touches the log's channels; everything else works on the arrays
it returns.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tfvs_cli.config.io import check_regular_file
from tfvs_cli.errors import ConfigError, LogFormatError
from tfvs_cli.logs import Topic, read_log
from tfvs_cli.pipeline.outputs import check_output
from tfvs_cli.pipeline.replay import dataset_from_run
from tfvs_cli.reports.figures.style import _figure, _save
from tfvs_cli.reports.figures.trajectories import (
    camera_paths,
    control_inputs,
    error_curves,
    image_trajectories,
)
from tfvs_cli.studies.manifest import Manifest

#: The figures of a run, by file suffix: what each shows.
FIGURES = {
    "image": "image trajectories of the points (Figs. 4, 7, 10)",
    "path3d": "camera path in 3-D (Figs. 3, 6, 9)",
    "twist": "control inputs v, w (Figs. 5, 8, 11)",
    "pose_errors": "translation and rotation error to the desired pose",
    "features": "error features e_T, e_Q (31) and the controller's error norm",
    "adaptive": "adaptive estimate d_star_hat (36) and Lyapunov function V (39)",
}
_TOPICS = (Topic.FEATURES, Topic.ERRORS, Topic.TWIST, Topic.ADAPTIVE, Topic.LYAPUNOV,
           Topic.TRUE_POSE, Topic.SUMMARY)


def _array(v, shape, what: str, path) -> np.ndarray:
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape:
        got = "not numbers" if a is None else f"shape {a.shape}"
        raise LogFormatError(f"{path}: damaged: {what} should have shape {shape}, got {got}")
    return a


def read_run_series(path: str | os.PathLike) -> dict:
    """The per-frame series of a run log, as arrays.

    Returns
    -------
    dict
        ``method``, ``status`` (of the summary, or ``"no summary"``), ``truncated``;
        ``t`` (K,) s; ``uv`` (K, N, 2) px; ``twist`` (K, 6) m/s, rad/s; ``w_T_c`` (K, 4, 4);
        ``e_T`` (K, 3) and ``e_Q`` (K, 6) (NaN for a method without them), ``error`` (K,)
        the controller's error norm; ``d_star_hat`` (K,) m, ``V`` (K,) and ``d_star`` (float,
        the true d*, m) when logged (proposed method), else None; and the run's constants
        ``uv_d``, ``uv_i`` (N, 2) px (the taught views), ``w_T_d``, ``w_T_i`` (4, 4),
        ``points_w`` (N, 3) m, ``image_size`` (2,) px, ``dt`` s.

    Raises
    ------
    ConfigError
        Not a regular file.
    LogFormatError
        Not a tfvs run log (another MCAP, a dataset log, not MCAP at all), damaged, or
        without servo frames.
    """
    check_regular_file(path, "run log")
    log = read_log(path, topics=_TOPICS)
    if log.kind != "run":
        raise LogFormatError(f"{path}: is a tfvs {log.kind} log, not a run log")
    ds = dataset_from_run(log)
    scn = ds.scenario
    n_pts = len(scn.points_w)
    for topic in (Topic.FEATURES, Topic.TWIST, Topic.TRUE_POSE):
        if topic not in log.channels or not log.channels[topic].n_messages:
            cut = f"; the log is cut short: {log.problem}" if log.truncated else ""
            raise LogFormatError(f"{path}: run log has no {topic} messages (no servo "
                                 f"frame{cut})")

    def by_time(topic):
        return dict(log.messages(topic)) if topic in log.channels else {}

    feats, twists, poses = by_time(Topic.FEATURES), by_time(Topic.TWIST), \
        by_time(Topic.TRUE_POSE)
    errors, adaptive, lyap = by_time(Topic.ERRORS), by_time(Topic.ADAPTIVE), \
        by_time(Topic.LYAPUNOV)
    times = sorted(set(feats) & set(twists) & set(poses))  # frames complete on all three
    nan3, nan6 = np.full(3, np.nan), np.full(6, np.nan)
    try:
        uv = [_array(feats[t]["uv"], (n_pts, 2), "uv", path) for t in times]
        twist = [np.concatenate([_array(twists[t]["v"], (3,), "v", path),
                                 _array(twists[t]["w"], (3,), "w", path)]) for t in times]
        w_T_c = [_array(poses[t]["w_T_c"], (4, 4), "w_T_c", path) for t in times]
        e_T = [_array(errors[t]["e_T"], (3,), "e_T", path)
               if errors.get(t, {}).get("e_T") is not None else nan3 for t in times]
        e_Q = [_array(errors[t]["e_Q"], (6,), "e_Q", path)
               if errors.get(t, {}).get("e_Q") is not None else nan6 for t in times]
        err = [float(errors[t]["error"]) if errors.get(t, {}).get("error") is not None
               else np.nan for t in times]
        d_hat = V = None
        d_star = None
        if adaptive:
            d_hat = np.array([float(adaptive[t]["d_star_hat"]) if t in adaptive else np.nan
                              for t in times])
        if lyap:
            V = np.array([float(lyap[t]["V"]) if lyap.get(t, {}).get("V") is not None
                          else np.nan for t in times])
            d_star = next((float(m["d_star_true"]) for m in lyap.values()
                           if m.get("d_star_true") is not None), None)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise LogFormatError(f"{path}: damaged: a logged frame is malformed ({exc!r})") \
            from None
    summary = by_time(Topic.SUMMARY)
    status = next(iter(summary.values()), {}).get("status", "?") if summary else "no summary"
    return {
        "method": log.metadata["provenance"].get("method", "?"), "status": status,
        "truncated": log.truncated, "t": np.array(times, dtype=float) * 1e-9,
        "frame": np.arange(len(times)), "uv": np.array(uv), "twist": np.array(twist),
        "w_T_c": np.array(w_T_c), "e_T": np.array(e_T), "e_Q": np.array(e_Q),
        "error": np.array(err), "d_star_hat": d_hat, "V": V, "d_star": d_star,
        "uv_d": ds.desired.uv, "uv_i": ds.initial.uv, "w_T_d": scn.w_T_d, "w_T_i": scn.w_T_i,
        "points_w": scn.points_w, "dt": scn.dt,
        "image_size": np.array([scn.camera.width, scn.camera.height]),
    }


def feature_errors(series: dict, path: Path, title: str) -> Path:
    """e_T (3) and e_Q (6) of (31) against time, and the controller's error norm (log)."""
    fig = _figure(11.0, 3.4)
    t = series["t"]
    ax1, ax2, ax3 = (fig.add_subplot(1, 3, k) for k in (1, 2, 3))
    for j in range(3):
        ax1.plot(t, series["e_T"][:, j], lw=0.9, label=f"e_T[{j}]")
    for j in range(6):
        ax2.plot(t, series["e_Q"][:, j], lw=0.9, label=f"e_Q[{j}]")
    ax3.semilogy(t, np.maximum(series["error"], 1e-16), lw=1.0, color="k")
    ax1.set_ylabel("e_T (–)")
    ax2.set_ylabel("e_Q (–)")
    ax3.set_ylabel("error norm of the controller")
    for ax in (ax1, ax2):
        ax.axhline(0.0, color="k", lw=0.4)
    for ax in (ax1, ax2, ax3):
        ax.set_xlabel("t (s)")
        ax.grid(True, lw=0.3)
    ax1.legend(fontsize=7)
    ax2.legend(fontsize=7, ncol=2)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def adaptive_and_lyapunov(series: dict, path: Path, title: str) -> Path:
    """d̂* (36) against time with the true d* dashed, and V (39) on a log scale."""
    fig = _figure(9.0, 3.4)
    t = series["t"]
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    if series["d_star_hat"] is not None:
        ax1.plot(t, series["d_star_hat"], lw=1.0, label=r"$\hat{d}^*$ (36)")
    if series["d_star"] is not None:
        ax1.axhline(series["d_star"], color="r", ls="--", lw=0.9, label=r"true $d^*$")
    ax1.set_ylabel(r"$d^*$ (m)")
    ax1.legend(fontsize=7)
    if series["V"] is not None:
        ax2.semilogy(t, np.maximum(series["V"], 1e-16), lw=1.0, color="k")
    ax2.set_ylabel("V (39)")
    for ax in (ax1, ax2):
        ax.set_xlabel("t (s)")
        ax.grid(True, which="major", lw=0.3)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def figure_names(series: dict) -> list[str]:
    """The figures a run gets: all but ``adaptive`` when neither d̂* nor V was logged, and
    ``features`` only for a method with e_T, e_Q."""
    names = ["image", "path3d", "twist", "pose_errors"]
    if np.isfinite(series["e_T"]).any() or np.isfinite(series["e_Q"]).any():
        names.append("features")
    if series["d_star_hat"] is not None or series["V"] is not None:
        names.append("adaptive")
    return names


def default_out_dir(log: Path) -> Path:
    """Where ``tfvs plot`` writes without ``--out``: a folder next to the log."""
    return log.with_name(log.stem + "_plots")


def check_figure_outputs(paths, out: Path, inputs, force: bool) -> None:
    """Before drawing: refuse an existing figure without ``force``, and one that tfvs did not
    draw there (no entry in the folder's manifest) even with it.

    Raises
    ------
    ConfigError
        ``--out: ...`` naming the path.
    """
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out: {out} exists and is not a folder")
    manifest = Manifest(out) if out.is_dir() else None
    for p in paths:
        if not p.exists():
            check_output(p, inputs=inputs, option="--out")
        elif not force:
            raise ConfigError(f"--out: {p} exists; use --force to overwrite it")
        elif manifest is None or not manifest.owns(p):
            raise ConfigError(f"--out: {p} exists and was not written by tfvs; not "
                              "overwriting it, even with --force")


def plot_run(log: str | os.PathLike, out: str | os.PathLike | None = None, *,
             force: bool = False) -> tuple[dict, list[Path]]:
    """Draw every figure of one run log into ``out`` (default :func:`default_out_dir`).

    Returns
    -------
    (dict, list of Path)
        The series read (:func:`read_run_series`) and the figures written, in the order of
        :data:`FIGURES`.

    Raises
    ------
    ConfigError, LogFormatError
        Bad input or an output that may not be written, before anything is drawn.
    """
    log = Path(log)
    series = read_run_series(log)
    out = Path(out) if out is not None else default_out_dir(log)
    names = figure_names(series)
    paths = {n: out / f"{log.stem}.{n}.png" for n in names}
    check_figure_outputs(paths.values(), out, [log], force)
    out.mkdir(parents=True, exist_ok=True)
    title = f"{log.name}\n{series['method']}, {len(series['t'])} frames ({series['status']}" \
        + (", log truncated)" if series["truncated"] else ")")
    trajs = [(series["method"], series)]
    draw = {
        "image": lambda p: image_trajectories(trajs, p, title),
        "path3d": lambda p: camera_paths(trajs, p, title),
        "twist": lambda p: control_inputs(trajs, p, title),
        "pose_errors": lambda p: error_curves(trajs, p, title),
        "features": lambda p: feature_errors(series, p, title),
        "adaptive": lambda p: adaptive_and_lyapunov(series, p, title),
    }
    manifest = Manifest(out)
    written = []
    for n in names:
        written.append(draw[n](paths[n]))
        manifest.add(paths[n])
        manifest.save()  # after each: an interrupt leaves the figures drawn so far owned
    return series, written


__all__ = ["FIGURES", "adaptive_and_lyapunov", "check_figure_outputs", "default_out_dir",
           "feature_errors", "figure_names", "plot_run", "read_run_series"]
