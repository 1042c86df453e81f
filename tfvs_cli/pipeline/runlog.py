"""Writing a run log: the header (config, provenance, reference, views, calibration, scene)
and one frame (one JSON frame record, annotations, image, transforms), on the Foxglove
channels of :mod:`tfvs_cli.logs`.

Everything replay needs travels in the log: config, reference, and the two taught views. The
frame's whole JSON state is one :class:`tfvs_cli.logs.records.ServoFrame` on
``/servo/frame`` (format version 2): one encoding and one locked write per frame instead of
nine.
"""

from __future__ import annotations

import json

import numpy as np

from tfvs_cli import jit
from tfvs_cli.logs import Frame, LogWriter, Topic
from tfvs_cli.logs import records as rec
from tfvs_cli.logs.foxglove import AnnotationEncoder
from tfvs_cli.pipeline.record import Dataset, config_schema, provenance
from tfvs_cli.pipeline.reference import reference_to_text
from tfvs_cli.reference import Reference
from tfvs_cli.world.scenario import pose_error

TOPIC_CONTROL_DIAG = Topic.DIAG
TOPIC_ARM = Topic.SKELETON
#: The arm's camera body, whose pose is world -> camera already: not repeated on /tf.
CAMERA_LINK = "camera_link"
#: Partial visibility: the true projections of the points not used this frame (weight 0).
TOPIC_DROPPED_POINTS = "/camera/points_dropped"
#: Colour of the dropped points' markers (grey; the tracked points are red).
DROPPED_COLOR = (0.6, 0.6, 0.6, 1.0)


def write_header(w: LogWriter, ds: Dataset, ref: Reference, method: str) -> None:
    """Metadata (provenance, config, reference, views) and the constant channels."""
    scn, cfg = ds.scenario, ds.cfg
    prov = provenance(cfg, ds.path)
    prov.update({"dataset": ds.path, "method": method, "kernels": jit.describe()})
    w.write_metadata("provenance", prov)
    w.write_metadata("config", {"json": json.dumps(cfg.dump(), sort_keys=True)})
    w.write_metadata("reference", {"yaml": reference_to_text(ref, dataset=ds.path,
                                                             provenance=ds.provenance)})
    w.write_metadata("views", {"json": json.dumps({
        name: {"uv": v.uv.tolist(), "w_T_c": v.w_T_c.tolist(), "Z": v.Z.tolist(),
               "joints": v.joints}
        for name, v in (("desired", ds.desired), ("initial", ds.initial))})})
    w.write_json(Topic.CONFIG, "tfvs.Config", cfg.dump(), 0, schema=config_schema())
    w.write_camera_calibration(Topic.CALIBRATION, Frame.CAMERA, scn.camera.K,
                               scn.camera.width, scn.camera.height, 0)
    w.write_record(Topic.SCENE_POINTS, rec.ScenePoints(scn.points_w), 0)
    w.write_scene_points(Topic.SCENE, Frame.WORLD, scn.points_w, 0)
    w.write_image_annotations(Topic.DESIRED_POINTS_OVERLAY, ds.desired.uv, 0,
                              color=(0.0, 0.6, 0.0, 1.0))


def frame_record(k: int, ds: Dataset, meas, m_c, w_T_c, u, d_star, V, state,
                 uv_d_true) -> rec.ServoFrame:
    """The JSON state of one servo frame (see :class:`tfvs_cli.logs.records.ServoFrame`)."""
    diag = u.diag
    e_t, e_r = pose_error(w_T_c, ds.scenario.w_T_d)
    px = float(np.mean(np.linalg.norm(meas.uv_true - uv_d_true, axis=1)))
    errors = rec.Errors(error=u.error, translation_error_m=e_t, rotation_error_rad=e_r,
                        feature_error_px=px, e_T=diag.e_T, e_Q=diag.e_Q)
    tensor = diag.tensor()
    uv = meas.uv
    if meas.visible is not None and not meas.visible.all():
        # points not measured (partial visibility) are NaN: logged as 0 with visible false
        # (JSON has no NaN; the reader's view gives NaN back)
        uv = np.where(meas.visible[:, None], uv, 0.0)
        m_c = np.where(meas.visible[:, None], m_c, 0.0)
    # the method's own error vector, unless the tensor features above are it
    rest = dict(diag.extra) if diag.e_T is not None else {"e": diag.e, **diag.extra}
    rest = {key: v for key, v in rest.items() if v is not None}
    return rec.ServoFrame(
        k=k,
        features=rec.Features(uv=uv, m=m_c, Z=meas.Z, visible=meas.visible,
                              weights=meas.weights),
        errors=errors,
        twist=rec.Twist(v=u.twist[:3], w=u.twist[3:]),
        truth=rec.Pose(w_T_c=w_T_c),
        tensor=rec.TensorEstimate(**tensor) if tensor else None,
        adaptive=None if diag.d_star_hat is None else rec.Adaptive(diag.d_star_hat),
        lyapunov=None if V is None else rec.Lyapunov(V=V, d_star_true=d_star),
        diag=rec.from_mapping(rec.ControlDiag, rest) if rest else None,
        joints=rec.from_mapping(rec.JointStates, state) if state else None,
    )


def point_annotations(n_points: int) -> AnnotationEncoder:
    """The encoder of the tracked points' overlay: markers labelled ``"0"``, ``"1"``, ..."""
    return AnnotationEncoder([str(i) for i in range(n_points)])


def write_frame(w: LogWriter, t_ns: int, k: int, ds: Dataset, meas, m_c, w_T_c, u, d_star,
                V, plant, uv_d_true, annotations: AnnotationEncoder | None = None) -> None:
    """One servo frame: the JSON frame record, the tracked points over the image, the image
    (``log.images``), the transforms and, for the arm, its stick figure. ``V`` is the
    controller's Lyapunov value or None; ``annotations`` the run's
    :func:`point_annotations` (built here when None)."""
    scn = ds.scenario
    state = plant.state()
    w.write_record(Topic.FRAME,
                   frame_record(k, ds, meas, m_c, w_T_c, u, d_star, V, state, uv_d_true), t_ns)
    if annotations is None:
        annotations = point_annotations(len(meas.uv))
    w.write_protobuf_bytes(Topic.POINTS, AnnotationEncoder.message_class,
                           annotations.encode(meas.uv, t_ns), t_ns)
    if meas.weights is not None:  # partial visibility: dropped points in grey
        dropped = np.where((meas.weights > 0)[:, None], np.nan, meas.uv_true)
        w.write_protobuf_bytes(TOPIC_DROPPED_POINTS, AnnotationEncoder.message_class,
                               AnnotationEncoder(None, color=DROPPED_COLOR).encode(dropped, t_ns),
                               t_ns)
    if meas.image is not None and ds.cfg.log.images:
        w.write_raw_image(Topic.IMAGE, Frame.CAMERA, meas.image, t_ns)
    transforms = [(Frame.WORLD, Frame.CAMERA, w_T_c), (Frame.WORLD, Frame.DESIRED, scn.w_T_d)]
    links = state.get("link_transforms", {}) if state else {}
    transforms += [(Frame.WORLD, name, T) for name, T in links.items() if name != CAMERA_LINK]
    if links:  # a stick figure of the arm for Foxglove's 3D panel, ending at the camera
        origins = [np.asarray(T)[:3, 3] for name, T in links.items() if name != CAMERA_LINK]
        w.write_scene_polyline(TOPIC_ARM, Frame.WORLD, origins + [w_T_c[:3, 3]], t_ns,
                               entity_id="arm")
    w.write_frame_transforms(Topic.TF, transforms, t_ns, check=False)
