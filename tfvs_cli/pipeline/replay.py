"""Replay a run log through its controller: every log is a regression test."""

from __future__ import annotations

import json
import os

import numpy as np

from tfvs_cli.config.scenario import validate_config
from tfvs_cli.control.base import Observation
from tfvs_cli.geometry import se3_inverse
from tfvs_cli.logs import LogFormatError, Topic, read_log
from tfvs_cli.pipeline.record import Dataset, View
from tfvs_cli.pipeline.reference import reference_from_text
from tfvs_cli.pipeline.servo import build_task, controller_params
from tfvs_cli.world.scenario import build_scenario


def dataset_from_run(log) -> Dataset:
    """The dataset a run log was produced from, rebuilt from the log's own metadata."""
    md = log.metadata
    for name in ("config", "views", "reference", "provenance"):
        if name not in md:
            raise LogFormatError(f"{log.path}: run log without '{name}' metadata")
    cfg = validate_config(json.loads(md["config"]["json"]), f"{log.path} (config)")
    views = {k: View(np.array(v["uv"], float), np.array(v["w_T_c"], float),
                     np.array(v["Z"], float), v["joints"])
             for k, v in json.loads(md["views"]["json"]).items()}
    return Dataset(md["provenance"].get("dataset", log.path), cfg, build_scenario(cfg),
                   views["desired"], views["initial"], md["provenance"])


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
    from tfvs_cli.control.registry import make_controller

    log = read_log(path, topics=[Topic.FEATURES, Topic.TWIST, Topic.TRUE_POSE])
    if log.kind != "run":
        raise LogFormatError(f"{path}: is a tfvs {log.kind} log, not a run log")
    ds = dataset_from_run(log)
    ref = reference_from_text(log.metadata["reference"]["yaml"], f"{path} (reference)")
    method = log.metadata["provenance"].get("method")
    if method is None:
        raise LogFormatError(f"{path}: run log does not name its method")
    ctl = make_controller(method, build_task(ds, ref), controller_params(ds.cfg, method))
    for topic in (Topic.FEATURES, Topic.TWIST, Topic.TRUE_POSE):
        if topic not in log.channels:
            raise LogFormatError(f"{path}: run log has no {topic} messages")
    feats = log.messages(Topic.FEATURES)
    twists = log.messages(Topic.TWIST)
    poses = log.messages(Topic.TRUE_POSE)
    n = min(len(feats), len(twists), len(poses))
    worst = 0.0
    for (_, f), (_, tw), (_, p) in zip(feats[:n], twists[:n], poses[:n], strict=True):
        c_T_d = se3_inverse(np.array(p["w_T_c"], float)) @ ds.scenario.w_T_d
        obs = Observation(int(f["k"]), ds.scenario.dt, np.array(f["m"], float),
                          Z_c=np.array(f["Z"], float), c_T_d=c_T_d)
        u = ctl.step(obs)
        logged = np.concatenate([tw["v"], tw["w"]])
        worst = max(worst, float(np.max(np.abs(u.twist - logged))))
    return {"frames": n, "method": method, "max_abs_diff": worst, "truncated": log.truncated}
