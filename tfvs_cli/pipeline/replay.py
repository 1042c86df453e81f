"""Replay a run log through its controller: every log is a regression test."""

from __future__ import annotations

import contextlib
import json
import os

import numpy as np

from tfvs_cli import jit
from tfvs_cli.config.io import check_regular_file
from tfvs_cli.control.base import Observation
from tfvs_cli.control.registry import METHODS
from tfvs_cli.geometry import se3_inverse
from tfvs_cli.logs import LogFormatError, Topic, read_log
from tfvs_cli.pipeline.record import Dataset, stored_config, views_from
from tfvs_cli.pipeline.reference import reference_from_text
from tfvs_cli.pipeline.servo import build_task, controller_params
from tfvs_cli.world.scenario import build_scenario


def dataset_from_run(log) -> Dataset:
    """The dataset a run log was produced from, rebuilt from the log's own metadata (its
    config checked against its hash, its views for shape and finiteness)."""
    md = log.metadata
    for name in ("config", "views", "reference", "provenance"):
        if name not in md:
            raise LogFormatError(f"{log.path}: run log without '{name}' metadata")
    cfg = stored_config(md, log.path)
    scn = build_scenario(cfg)
    try:
        raw = json.loads(md["views"]["json"])
    except (KeyError, TypeError, ValueError):
        raise LogFormatError(f"{log.path}: damaged: the views metadata is not JSON") from None
    views = views_from(raw, len(scn.points_w), log.path)
    return Dataset(md["provenance"].get("dataset", log.path), cfg, scn,
                   views["desired"], views["initial"], md["provenance"])


def _logged(v, shape) -> np.ndarray:
    a = np.array(v, dtype=float)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"expected a finite array of shape {shape}, got {a.shape}")
    return a


def replay_run(path: str | os.PathLike) -> dict:
    """Feed the logged observations back through the logged method and configuration.

    Returns
    -------
    dict
        ``frames``, ``method``, ``max_abs_diff`` (largest |recomputed - logged| twist entry),
        ``truncated``.

    Raises
    ------
    LogFormatError
        Not a tfvs run log, or one without the records replay needs.
    """
    check_regular_file(path, "run log")
    log = read_log(path, topics=[Topic.FEATURES, Topic.TWIST, Topic.TRUE_POSE])
    if log.kind != "run":
        raise LogFormatError(f"{path}: is a tfvs {log.kind} log, not a run log")
    # a log replays bit for bit on the path that computed it (older logs: numpy)
    kernels = log.metadata.get("provenance", {}).get("kernels", "numpy")
    with jit.suspended() if kernels == "numpy" else contextlib.nullcontext():
        return _replay(path, log)


def _replay(path, log) -> dict:
    from tfvs_cli.control.registry import make_controller

    ds = dataset_from_run(log)
    ref = reference_from_text(log.metadata["reference"]["yaml"], f"{path} (reference)")
    method = log.metadata["provenance"].get("method")
    if method not in METHODS:
        raise LogFormatError(f"{path}: provenance.method: not a method of this version "
                             f"({', '.join(METHODS)}), got {method!r}")
    ctl = make_controller(method, build_task(ds, ref), controller_params(ds.cfg, method))
    for topic in (Topic.FEATURES, Topic.TWIST, Topic.TRUE_POSE):
        if topic not in log.channels:
            raise LogFormatError(f"{path}: run log has no {topic} messages")
    feats = log.messages(Topic.FEATURES)
    twists = log.messages(Topic.TWIST)
    poses = log.messages(Topic.TRUE_POSE)
    n = min(len(feats), len(twists), len(poses))
    worst = _replay_frames(path, ds, ctl, feats[:n], twists[:n], poses[:n])
    return {"frames": n, "method": method, "max_abs_diff": worst, "truncated": log.truncated}


def _replay_frames(path, ds: Dataset, ctl, feats, twists, poses) -> float:
    """Largest |recomputed - logged| twist entry over the logged frames."""
    worst = 0.0
    n_pts = len(ds.scenario.points_w)
    for (_, f), (_, tw), (_, p) in zip(feats, twists, poses, strict=True):
        try:
            w_T_c = _logged(p["w_T_c"], (4, 4))
            weights, m = None, f["m"]
            if "weights" in f:  # partial visibility: unmeasured rows were logged as null
                weights = _logged(f["weights"], (n_pts,))
                m = [row if w > 0 else [0.0, 0.0, 1.0] for row, w in zip(m, weights,
                                                                          strict=True)]
            obs = Observation(int(f["k"]), ds.scenario.dt, _logged(m, (n_pts, 3)),
                              Z_c=_logged(f["Z"], (n_pts,)),
                              c_T_d=se3_inverse(w_T_c) @ ds.scenario.w_T_d, weights=weights)
            logged = np.concatenate([_logged(tw["v"], (3,)), _logged(tw["w"], (3,))])
        except (KeyError, TypeError, ValueError) as exc:
            raise LogFormatError(f"{path}: damaged: a logged frame is malformed ({exc})") \
                from None
        u = ctl.step(obs)
        worst = max(worst, float(np.max(np.abs(u.twist - logged))))
    return worst
