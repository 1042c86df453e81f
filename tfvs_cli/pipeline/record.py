"""``tfvs record``: teach by showing. The desired view, then the initial view, into a dataset.

A dataset MCAP holds the resolved configuration and provenance (metadata), the camera
calibration, both views (measured pixels, true poses and depths, joint states), images in the
``image`` camera mode, and the poses as Foxglove transforms.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tfvs_cli import __version__
from tfvs_cli.config.io import check_regular_file
from tfvs_cli.config.scenario import ScenarioConfig, config_hash, noise_protocol, validate_config
from tfvs_cli.geometry import check_transform
from tfvs_cli.logs import Frame, LogFormatError, LogWriter, Topic, read_log
from tfvs_cli.logs import records as rec
from tfvs_cli.pipeline.outputs import atomic_output
from tfvs_cli.world.plants import make_plant
from tfvs_cli.world.scenario import Scenario, build_scenario, view_of
from tfvs_cli.world.seeding import STREAM_RECORD, rng_for
from tfvs_cli.world.sensors import make_sensor

DATASET_VIEWS = "/dataset/views"
DATASET_CONFIG = "/dataset/config"
CONFIG_SCHEMA = "tfvs.Config"


def config_schema(title: str = CONFIG_SCHEMA) -> dict:
    """JSON Schema of a resolved scenario configuration (``cfg.dump()``), from its model."""
    return rec.model_schema(title, ScenarioConfig,
                            "resolved scenario configuration (tfvs_cli.config.scenario)")
def provenance(cfg: ScenarioConfig, source: str) -> dict[str, str]:
    """Package version, config hash, seed and interpreter of a run, as MCAP metadata."""
    return {
        "package": "tfvs",
        "version": __version__,
        "config_hash": config_hash(cfg),
        "seed": str(cfg.seed),
        "config_source": str(source),
        "noise_protocol": noise_protocol(cfg),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


@dataclass(frozen=True, eq=False)
class View:
    """One recorded view: measured pixels and the ground truth behind them."""

    uv: np.ndarray
    w_T_c: np.ndarray
    Z: np.ndarray
    joints: dict


@dataclass(frozen=True, eq=False)
class Dataset:
    """A dataset read back: the configuration, its geometry, and the two views."""

    path: str
    cfg: ScenarioConfig
    scenario: Scenario
    desired: View
    initial: View
    provenance: dict


def teach(cfg: ScenarioConfig, *, source: str = "<memory>") -> tuple[Dataset, dict]:
    """Teach by showing in memory: place the plant at F_d, then at F_i, and measure each view
    as in servoing (pixel noise from the seeded ``record`` stream, or rendered images and blob
    detection), averaged over ``measurement.teach_frames`` frames of the still camera. In the
    points mode the desired view's noise is ``measurement.desired_noise_std`` (null: the same
    as every other view; 0: the exact desired image of the paper's simulations).

    Returns
    -------
    Dataset
        With ``path = source``.
    dict
        The images by view name (``None`` in the ``points`` camera mode).
    """
    scn = build_scenario(cfg)
    rng = rng_for(cfg.seed, STREAM_RECORD)
    plant = make_plant(cfg, scn)
    sensor = make_sensor(cfg, scn)
    views, images = {}, {}
    std_d = cfg.measurement.desired_noise_std  # None: the servo noise
    for name, w_T_c in (("desired", scn.w_T_d), ("initial", scn.w_T_i)):
        std = std_d if name == "desired" else None
        plant.reset(w_T_c)
        meas = sensor.teach(plant.w_T_c, rng, std)
        uv = meas.uv
        if cfg.measurement.teach_frames > 1:
            # the camera is still while teaching: average the measurements of several frames
            frames = [uv] + [sensor.teach(plant.w_T_c, rng, std).uv
                             for _ in range(cfg.measurement.teach_frames - 1)]
            uv = np.mean(frames, axis=0)
        views[name] = View(uv, plant.w_T_c, meas.Z, plant.state())
        images[name] = meas.image
    return (Dataset(source, cfg, scn, views["desired"], views["initial"],
                    provenance(cfg, source)), images)


def record_dataset(cfg: ScenarioConfig, out: str | os.PathLike, *,
                   source: str = "<config>", live=None) -> Path:
    """Record the desired and the initial view of a validated configuration (see
    :func:`teach`) into a dataset MCAP.

    ``live`` (a :class:`tfvs_cli.logs.live.LiveServer`, optional) also serves the dataset's
    channels over the Foxglove WebSocket protocol, the two views paced by ``live.pace``.

    Returns
    -------
    Path
        The dataset written (atomically: a failed recording leaves no file).
    """
    ds, images = teach(cfg, source=source)
    scn = ds.scenario
    out = Path(out)
    with atomic_output(out) as tmp:
        with LogWriter(tmp, kind="dataset", flush_interval_s=cfg.log.flush_interval_s,
                       live=live) as w:
            w.write_metadata("provenance", ds.provenance)
            w.write_metadata("config", {"json": json.dumps(cfg.dump(), sort_keys=True)})
            w.write_json(DATASET_CONFIG, CONFIG_SCHEMA, cfg.dump(), 0,
                         schema=config_schema(CONFIG_SCHEMA))
            w.write_camera_calibration(Topic.CALIBRATION, Frame.CAMERA, scn.camera.K,
                                       scn.camera.width, scn.camera.height, 0)
            w.write_record(Topic.SCENE_POINTS, rec.ScenePoints(scn.points_w), 0)
            for k, name in enumerate(("desired", "initial")):
                t_ns = k * 1_000_000_000
                if live is not None:
                    live.pace(t_ns)
                v = ds.desired if name == "desired" else ds.initial
                uv_true = view_of(scn, v.w_T_c)[0]
                w.write_record(DATASET_VIEWS, rec.DatasetView(
                    view=name, uv=v.uv, uv_true=uv_true, Z=v.Z, w_T_c=v.w_T_c,
                    joints=v.joints), t_ns)
                topic_img = Topic.DESIRED_IMAGE if name == "desired" else Topic.INITIAL_IMAGE
                topic_pts = Topic.DESIRED_POINTS if name == "desired" else Topic.INITIAL_POINTS
                if images[name] is not None:
                    w.write_raw_image(topic_img, Frame.CAMERA, images[name], t_ns)
                w.write_image_annotations(topic_pts, v.uv, t_ns,
                                          labels=[str(i) for i in range(len(v.uv))])
                w.write_frame_transforms(Topic.TF, [
                    (Frame.WORLD, Frame.CAMERA, v.w_T_c),
                    (Frame.WORLD, Frame.DESIRED, scn.w_T_d),
                    (Frame.WORLD, Frame.INITIAL, scn.w_T_i),
                ], t_ns)
    return out


def stored_config(metadata: dict, path) -> ScenarioConfig:
    """The configuration stored in a dataset's or run log's metadata, its integrity checked:
    the SHA-256 of the stored JSON text must equal the provenance's ``config_hash``."""
    try:
        text = metadata["config"]["json"]
        data = json.loads(text)
    except (KeyError, TypeError, ValueError):
        raise LogFormatError(f"{path}: damaged: the config metadata is missing or not JSON") \
            from None
    stored = (metadata.get("provenance") or {}).get("config_hash")
    if not isinstance(stored, str):
        raise LogFormatError(f"{path}: damaged: no provenance config hash to check the stored "
                             "config against")
    if hashlib.sha256(text.encode()).hexdigest()[:16] != stored:
        raise LogFormatError(f"{path}: damaged: the stored config does not match its hash "
                             f"{stored} (the file was modified after it was written)")
    return validate_config(data, f"{path} (config)")


def check_array(v, shape, key: str, path) -> np.ndarray:
    """A finite float array of ``shape`` read from a log; else LogFormatError naming ``path``
    and ``key`` as damage."""
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise LogFormatError(f"{path}: damaged: {key}: not numeric") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise LogFormatError(f"{path}: damaged: {key}: expected a finite array of shape "
                             f"{shape}, got {a.shape}")
    return a


def views_from(raw: dict, n_points: int, path) -> dict[str, View]:
    """The desired and initial views from their stored mappings, every array checked."""
    views = {}
    for name in ("desired", "initial"):
        v = raw.get(name) if isinstance(raw, dict) else None
        if not isinstance(v, dict):
            raise LogFormatError(f"{path}: damaged: views.{name}: missing")
        joints = v.get("joints", {})
        if not isinstance(joints, dict):
            raise LogFormatError(f"{path}: damaged: views.{name}.joints: not a mapping")
        w_T_c = check_array(v.get("w_T_c"), (4, 4), f"views.{name}.w_T_c", path)
        try:
            check_transform(w_T_c, f"views.{name}.w_T_c")
        except ValueError as exc:
            raise LogFormatError(f"{path}: damaged: {exc}") from None
        views[name] = View(check_array(v.get("uv"), (n_points, 2), f"views.{name}.uv", path),
                           w_T_c, check_array(v.get("Z"), (n_points,), f"views.{name}.Z", path),
                           joints)
    return views


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Read a dataset written by :func:`record_dataset`.

    Raises
    ------
    tfvs_cli.errors.LogFormatError
        Not a regular file, not a tfvs dataset, truncated, damaged (the stored config does not
        match its hash, views of the wrong shape), or missing its views.
    tfvs_cli.errors.ConfigError
        The stored configuration is not valid.
    """
    check_regular_file(path, "dataset")
    log = read_log(path, topics=[DATASET_VIEWS])
    if log.kind != "dataset":
        raise LogFormatError(f"{path}: is a tfvs {log.kind} log, not a dataset")
    if log.truncated:
        raise LogFormatError(f"{path}: the dataset is truncated (recording was interrupted)")
    if "config" not in log.metadata or DATASET_VIEWS not in log.channels:
        raise LogFormatError(f"{path}: dataset without config or views")
    cfg = stored_config(log.metadata, path)
    raw = {}
    for _, msg in log.messages(DATASET_VIEWS):
        if isinstance(msg, dict) and msg.get("view") in ("desired", "initial"):
            raw[msg["view"]] = rec.unflatten(rec.DatasetView, msg)  # v2 writes arrays flat
    views = views_from(raw, len(cfg.scene.points) if cfg.scene.type == "dots" else
                       len(raw.get("desired", {}).get("uv", [])), path)
    scn = build_scenario(cfg)
    if len(views["desired"].uv) != len(scn.points_w):
        raise LogFormatError(f"{path}: damaged: views.desired.uv: {len(views['desired'].uv)} "
                             f"points for a scene of {len(scn.points_w)}")
    return Dataset(str(path), cfg, scn, views["desired"], views["initial"],
                   log.metadata.get("provenance", {}))
