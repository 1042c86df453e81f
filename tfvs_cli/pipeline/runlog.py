"""Writing a run log: the header (config, provenance, reference, views, calibration, scene)
and one frame (features, annotations, image, tensor, errors, twist, d̂*, V, pose, joints,
transforms), on the Foxglove channels of :mod:`tfvs_cli.logs`.

Everything replay needs travels in the log: config, reference, and the two taught views.
"""

from __future__ import annotations

import json

import numpy as np

from tfvs_cli.logs import Frame, LogWriter, Topic
from tfvs_cli.pipeline.record import Dataset, provenance
from tfvs_cli.pipeline.reference import reference_to_text
from tfvs_cli.reference import Reference
from tfvs_cli.world.scenario import pose_error

TOPIC_CONTROL_DIAG = "/servo/diag"
TOPIC_ARM = "/robot/skeleton"
#: Partial visibility: the true projections of the points not used this frame (weight 0).
TOPIC_DROPPED_POINTS = "/camera/points_dropped"


def write_header(w: LogWriter, ds: Dataset, ref: Reference, method: str) -> None:
    """Metadata (provenance, config, reference, views) and the constant channels."""
    scn, cfg = ds.scenario, ds.cfg
    prov = provenance(cfg, ds.path)
    prov.update({"dataset": ds.path, "method": method})
    w.write_metadata("provenance", prov)
    w.write_metadata("config", {"json": json.dumps(cfg.dump(), sort_keys=True)})
    w.write_metadata("reference", {"yaml": reference_to_text(ref, dataset=ds.path,
                                                             provenance=ds.provenance)})
    w.write_metadata("views", {"json": json.dumps({
        name: {"uv": v.uv.tolist(), "w_T_c": v.w_T_c.tolist(), "Z": v.Z.tolist(),
               "joints": v.joints}
        for name, v in (("desired", ds.desired), ("initial", ds.initial))})})
    w.write_json("/run/config", "tfvs.Config", cfg.dump(), 0)
    w.write_camera_calibration(Topic.CALIBRATION, Frame.CAMERA, scn.camera.K,
                               scn.camera.width, scn.camera.height, 0)
    w.write_json(Topic.SCENE_POINTS, "tfvs.ScenePoints", {"X_w": scn.points_w}, 0)
    w.write_scene_points(Topic.SCENE, Frame.WORLD, scn.points_w, 0)
    w.write_image_annotations(Topic.DESIRED_POINTS_OVERLAY, ds.desired.uv, 0,
                              color=(0.0, 0.6, 0.0, 1.0))


def write_frame(w: LogWriter, t_ns: int, k: int, ds: Dataset, meas, m_c, w_T_c, u, d_star,
                V, plant, uv_d_true) -> None:
    """One servo frame on every channel; ``V`` is the controller's Lyapunov value or None."""
    scn = ds.scenario
    features = {"k": k, "uv": meas.uv, "m": m_c, "Z": meas.Z}
    if meas.weights is not None:  # partial visibility: the visible set and the weights
        features.update(visible=meas.visible, weights=meas.weights)
    w.write_json(Topic.FEATURES, "tfvs.Features", features, t_ns)
    w.write_image_annotations(Topic.POINTS, meas.uv, t_ns,
                              labels=[str(i) for i in range(len(meas.uv))])
    if meas.weights is not None:  # dropped points in grey (NaN rows are not drawn)
        dropped = np.where((meas.weights > 0)[:, None], np.nan, meas.uv_true)
        w.write_image_annotations(TOPIC_DROPPED_POINTS, dropped, t_ns,
                                  labels=[str(i) for i in range(len(dropped))],
                                  color=(0.6, 0.6, 0.6, 1.0))
    if meas.image is not None and ds.cfg.log.images:
        w.write_raw_image(Topic.IMAGE, Frame.CAMERA, meas.image, t_ns)
    diag = u.diag
    tensor = diag.tensor()
    if tensor:
        w.write_json(Topic.TENSOR, "tfvs.TrifocalTensor", tensor, t_ns)
    e_t, e_r = pose_error(w_T_c, scn.w_T_d)
    errors = {"e_T": diag.e_T, "e_Q": diag.e_Q} if diag.e_T is not None else {}
    errors.update({"error": u.error, "translation_error_m": e_t, "rotation_error_rad": e_r,
                   "feature_error_px": float(np.mean(np.linalg.norm(
                       meas.uv_true - uv_d_true, axis=1)))})
    w.write_json(Topic.ERRORS, "tfvs.Errors", errors, t_ns)
    w.write_json(Topic.TWIST, "tfvs.Twist", {"v": u.twist[:3], "w": u.twist[3:]}, t_ns)
    if diag.d_star_hat is not None:
        w.write_json(Topic.ADAPTIVE, "tfvs.Adaptive", {"d_star_hat": diag.d_star_hat}, t_ns)
    if V is not None:
        w.write_json(Topic.LYAPUNOV, "tfvs.Lyapunov", {"V": V, "d_star_true": d_star}, t_ns)
    # the method's own error vector, unless the tensor features above are it
    rest = dict(diag.extra) if diag.e_T is not None else {"e": diag.e, **diag.extra}
    rest = {key: v for key, v in rest.items() if v is not None}
    if rest:
        w.write_json(TOPIC_CONTROL_DIAG, "tfvs.ControlDiag", rest, t_ns)
    w.write_json(Topic.TRUE_POSE, "tfvs.Pose", {"w_T_c": w_T_c}, t_ns)
    transforms = [(Frame.WORLD, Frame.CAMERA, w_T_c), (Frame.WORLD, Frame.DESIRED, scn.w_T_d)]
    state = plant.state()
    if state:
        w.write_json(Topic.JOINTS, "tfvs.JointStates", state, t_ns)
        links = state.get("link_transforms", {})
        transforms += [(Frame.WORLD, name, np.asarray(T)) for name, T in links.items()]
        if links:  # a stick figure of the arm for Foxglove's 3D panel
            origins = [np.asarray(T)[:3, 3] for T in links.values()] + [w_T_c[:3, 3]]
            w.write_scene_polyline(TOPIC_ARM, Frame.WORLD, origins, t_ns, entity_id="arm")
    w.write_frame_transforms(Topic.TF, transforms, t_ns)
