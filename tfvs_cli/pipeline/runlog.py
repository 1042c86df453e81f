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
import math
from dataclasses import dataclass

import numpy as np

from tfvs_cli import jit
from tfvs_cli.geometry import _EPS_SMALL_ANGLE as SMALL_ANGLE  # so3_log's series threshold
from tfvs_cli.geometry import rotation_angle
from tfvs_cli.logs import Frame, LogWriter, Topic
from tfvs_cli.logs import records as rec
from tfvs_cli.logs.foxglove import (
    AnnotationEncoder,
    FrameTransforms,
    ImageAnnotations,
    RawImage,
    SceneUpdate,
    encode_frame_transforms,
    encode_frame_transforms_many,
    raw_image,
    scene_polyline,
    timestamp_bytes,
    transform_tail,
)
from tfvs_cli.pipeline.record import Dataset, config_schema, provenance
from tfvs_cli.pipeline.reference import reference_to_text
from tfvs_cli.reference import Reference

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
    """The JSON state of one servo frame (see :class:`tfvs_cli.logs.records.ServoFrame`): the
    typed reference of :func:`frame_payload`, which the log writes."""
    diag = u.diag
    e_t, e_r = pose_error(w_T_c, ds.scenario.w_T_d)
    # mean(norm(d, axis=1)) as the ufuncs numpy calls for it, without its wrappers' cost
    d = meas.uv_true - uv_d_true
    px = float(np.add.reduce(np.sqrt(np.add.reduce(d * d, axis=1)))) / len(d)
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


def frame_payload(k: int, ds: Dataset, meas, m_c, w_T_c, u, d_star, V, state,
                  uv_d_true, errors: tuple[float, float, float] | None = None) -> dict:
    """``records.payload(frame_record(...))`` built directly: the same dict, key for key and
    value for value (tests/test_frame_path.py compares the encoded bytes over every method,
    the arm and partial visibility), without the ten record objects. ``errors``: the frame's
    :func:`frame_errors` if computed with its batch's. Measured: 30 -> 17 µs of a logged
    frame (build and encode)."""
    diag = u.diag
    if errors is None:
        errors = frame_errors(w_T_c[None], ds.scenario.w_T_d, meas.uv_true[None],
                              uv_d_true)[0]
    e_t, e_r, px = errors
    errors = {"error": u.error, "translation_error_m": e_t, "rotation_error_rad": e_r,
              "feature_error_px": px}
    if diag.e_T is not None:
        errors["e_T"] = diag.e_T
    if diag.e_Q is not None:
        errors["e_Q"] = diag.e_Q
    uv, visible = meas.uv, meas.visible
    if visible is not None and not visible.all():  # as frame_record
        uv = np.where(visible[:, None], uv, 0.0)
        m_c = np.where(visible[:, None], m_c, 0.0)
    features = {"uv": _flat(uv), "m": _flat(m_c), "Z": meas.Z}
    if visible is not None:
        features["visible"] = visible
    if meas.weights is not None:
        features["weights"] = meas.weights
    twist = u.twist
    out = {"k": k, "features": features, "errors": errors,
           "twist": {"v": twist[:3], "w": twist[3:]}, "truth": {"w_T_c": _flat(w_T_c)}}
    tensor = diag.tensor()
    if tensor:
        if "T_bar" in tensor:
            tensor["T_bar"] = _flat(tensor["T_bar"])
        out["tensor"] = tensor
    if diag.d_star_hat is not None:
        out["adaptive"] = {"d_star_hat": diag.d_star_hat}
    if V is not None:
        out["lyapunov"] = {"V": V, "d_star_true": d_star}
    rest = dict(diag.extra) if diag.e_T is not None else {"e": diag.e, **diag.extra}
    rest = {key: v for key, v in rest.items() if v is not None}
    if rest:
        out["diag"] = rec.payload(rec.from_mapping(rec.ControlDiag, rest))
    if state:
        out["joints"] = rec.payload(rec.from_mapping(rec.JointStates, state))
    return out


def _flat(a):
    """Row-major flat view, as :func:`tfvs_cli.logs.records.payload` writes arrays of
    ndim > 1."""
    return a.reshape(-1) if type(a) is np.ndarray else np.ravel(a)


def pose_error(w_T_c: np.ndarray, w_T_d: np.ndarray) -> tuple[float, float]:
    """:func:`tfvs_cli.world.scenario.pose_error` bit for bit, on Python floats past the one
    3x3 product: translation error, m, and rotation angle of ``w_R_d^T w_R_c``, rad.

    The same operations in the same order as numpy's (``trace`` and the 3-vector ``dot`` of
    ``norm`` sum left to right; ``arctan2`` and ``math.atan2`` are the same libm call); near
    θ = π the numpy :func:`tfvs_cli.geometry.so3_log` runs. Measured: 33 -> 5 µs per frame.
    """
    R = w_T_d[:3, :3].T @ w_T_c[:3, :3]  # numpy's product: its rounding is kept
    return _pose_error((w_T_c[:3, 3] - w_T_d[:3, 3]).tolist(), R.tolist(), R)


def frame_errors(w_T_c: np.ndarray, w_T_d: np.ndarray, uv_true: np.ndarray,
                 uv_d_true: np.ndarray) -> list[tuple[float, float, float]]:
    """:func:`pose_error` and the mean noise-free pixel distance to the desired pixels, px,
    of B frames at once, bit for bit: ``w_T_c`` (B, 4, 4), ``uv_true`` (B, N, 2). The
    stacked product runs numpy's 3x3 product on each frame, and the sums are the same
    reductions over the same contiguous rows."""
    R = w_T_d[:3, :3].T @ w_T_c[:, :3, :3]
    dt = (w_T_c[:, :3, 3] - w_T_d[:3, 3]).tolist()
    d = uv_true - uv_d_true
    px = (np.add.reduce(np.sqrt(np.add.reduce(d * d, axis=2)), axis=1) / d.shape[1]).tolist()
    return [(*_pose_error(dt[i], r, R[i]), px[i]) for i, r in enumerate(R.tolist())]


def _pose_error(d, R_list, R) -> tuple[float, float]:
    """:func:`pose_error` from the translation difference (3,) and the rotation ``R`` as
    nested lists (and as the array, for the numpy path near θ = π)."""
    d0, d1, d2 = d
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_list
    cos_t = min(max(0.5 * (r00 + r11 + r22 - 1.0), -1.0), 1.0)
    s0, s1, s2 = 0.5 * (r21 - r12), 0.5 * (r02 - r20), 0.5 * (r10 - r01)  # sin(θ) u
    sin_t = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    theta = math.atan2(sin_t, cos_t)
    if theta < SMALL_ANGLE:
        f = 1.0 + theta**2 / 6.0
    elif cos_t > -0.99:
        f = theta / sin_t
    else:
        return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), rotation_angle(R)
    s0, s1, s2 = s0 * f, s1 * f, s2 * f
    return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)


@dataclass(frozen=True, eq=False)
class FrameEncoders:
    """The parts of a run's per-frame messages that are encoded once (:func:`frame_encoders`).

    Attributes
    ----------
    points : AnnotationEncoder
        The tracked points' overlay: markers labelled ``"0"``, ``"1"``, ...
    dropped : AnnotationEncoder
        Partial visibility: the dropped points' overlay (grey, unlabelled).
    desired : bytes
        ``world -> desired`` on ``/tf`` (fixed over the run), as a
        :func:`~tfvs_cli.logs.foxglove.transform_tail`.
    """

    points: AnnotationEncoder
    dropped: AnnotationEncoder
    desired: bytes


def frame_encoders(ds: Dataset) -> FrameEncoders:
    """The :class:`FrameEncoders` of a run on ``ds``."""
    scn = ds.scenario
    return FrameEncoders(AnnotationEncoder([str(i) for i in range(len(scn.points_w))]),
                         AnnotationEncoder(None, color=DROPPED_COLOR),
                         transform_tail(Frame.WORLD, Frame.DESIRED, scn.w_T_d))


def write_frame(w: LogWriter, t_ns: int, k: int, ds: Dataset, meas, m_c, w_T_c, u, d_star,
                V, state, uv_d_true, encoders: FrameEncoders | None = None) -> None:
    """One servo frame: the JSON frame record, the tracked points over the image, the image
    (``log.images``), the transforms and, for the arm, its stick figure. ``V`` is the
    controller's Lyapunov value or None; ``state`` the plant's :meth:`state` at the frame;
    ``encoders`` the run's :func:`frame_encoders` (built here when None)."""
    w.write_many(frame_messages(t_ns, k, ds, meas, m_c, w_T_c, u, d_star, V, state, uv_d_true,
                                frame_encoders(ds) if encoders is None else encoders))


def frame_messages(t_ns: int, k: int, ds: Dataset, meas, m_c, w_T_c, u, d_star, V, state,
                   uv_d_true, encoders: FrameEncoders, *, points: bytes | None = None,
                   tf: bytes | None = None,
                   errors: tuple[float, float, float] | None = None) -> list[tuple]:
    """The messages of :func:`write_frame`, for :meth:`LogWriter.write_many`. ``points`` and
    ``tf`` are the frame's points overlay and transforms if already encoded, ``errors`` its
    :func:`frame_errors` if computed (a batch's)."""
    out = [(Topic.FRAME, rec.ServoFrame,
            frame_payload(k, ds, meas, m_c, w_T_c, u, d_star, V, state, uv_d_true, errors),
            t_ns)]
    if points is None:
        points = encoders.points.encode(meas.uv, t_ns)
    out.append((Topic.POINTS, ImageAnnotations, points, t_ns))
    if meas.weights is not None:  # partial visibility: dropped points in grey
        dropped = np.where((meas.weights > 0)[:, None], np.nan, meas.uv_true)
        out.append((TOPIC_DROPPED_POINTS, ImageAnnotations,
                    encoders.dropped.encode(dropped, t_ns), t_ns))
    if meas.image is not None and ds.cfg.log.images:
        out.append((Topic.IMAGE, RawImage,
                    raw_image(Frame.CAMERA, meas.image, t_ns).SerializeToString(), t_ns))
    links = state.get("link_transforms", {}) if state else {}
    if links:  # a stick figure of the arm for Foxglove's 3D panel, ending at the camera
        origins = [np.asarray(T)[:3, 3] for name, T in links.items() if name != CAMERA_LINK]
        out.append((TOPIC_ARM, SceneUpdate, scene_polyline(
            Frame.WORLD, origins + [w_T_c[:3, 3]], t_ns, entity_id="arm").SerializeToString(),
            t_ns))
    if tf is None:
        transforms = [(Frame.WORLD, Frame.CAMERA, w_T_c), encoders.desired]
        transforms += [(Frame.WORLD, name, T) for name, T in links.items()
                       if name != CAMERA_LINK]
        tf = encode_frame_transforms(transforms, t_ns)
    out.append((Topic.TF, FrameTransforms, tf, t_ns))
    return out


class FrameLog:
    """The frames of one run log, written in batches: the messages of :func:`write_frame`,
    frame by frame in the same order, encoded up to ``batch`` frames at a time.

    Why: a batch computes its overlays, transforms and pose errors with one set of numpy
    calls (:meth:`_encode`) and is written under one lock. Measured, 300-frame runs of
    ``benchmarks/bench_frame.py``'s scene interleaved in one process: 289 µs CPU a logged
    frame one by one, 252 in batches of 64 with the per-frame encoders, 196 with the
    batched ones (95 without a log). Frames held back obey the writer's durability bound:
    the first one arms its flush deadline (:meth:`LogWriter.hold`), and every flush and the
    close write them first (:meth:`LogWriter.defer`). An error of a batch written by the
    writer's flusher thread is raised by the next :meth:`add` or :meth:`drain`.

    Parameters
    ----------
    w : LogWriter
    ds : Dataset
        The run's dataset (its target, desired pose and ``log.images``).
    uv_d_true : ndarray, shape (N, 2)
        Noise-free pixels of the points at the desired pose, px.
    batch : int
        Frames held back at most; 1 writes each frame at once (a live viewer, images).
    """

    def __init__(self, w: LogWriter, ds: Dataset, uv_d_true: np.ndarray, *, batch: int = 64):
        self.w, self.ds, self.uv_d_true, self.batch = w, ds, uv_d_true, max(int(batch), 1)
        self.encoders = frame_encoders(ds)
        self._pending: list[tuple] = []
        self._error: BaseException | None = None
        if self.batch > 1:
            w.defer(self._drain_locked)

    def add(self, t_ns: int, k: int, meas, m_c, w_T_c, u, d_star: float, V, state) -> None:
        """Log frame ``k`` at ``t_ns`` (the arguments of :func:`write_frame`; the arrays are
        kept, not copied: the loop must not change them in place afterwards)."""
        frame = (t_ns, k, meas, m_c, w_T_c, u, d_star, V, state)
        if self.batch == 1:
            self._write(frame)
            return
        if self._error is not None:
            self._raise()
        w = self.w
        with w._cond:  # the flusher thread may be draining
            if w.closed:
                raise ValueError(f"LogWriter for {w.path} is closed")
            self._pending.append(frame)
            n = len(self._pending)
            if n == 1:
                w.hold()
        if n >= self.batch:
            self.drain()

    def drain(self) -> None:
        """Write the frames held back."""
        self._raise()
        with self.w._open_locked():
            self._drain_locked()
        self._raise()

    def _drain_locked(self) -> None:
        frames, self._pending = self._pending, []  # re-entrant: a flush inside drains nothing
        if not frames:
            return
        try:
            points, tfs, errors = self._encode(frames)
            messages = []
            for frame, p, tf, e in zip(frames, points, tfs, errors, strict=True):
                t_ns, k, meas, m_c, w_T_c, u, d_star, V, state = frame
                messages += frame_messages(t_ns, k, self.ds, meas, m_c, w_T_c, u, d_star, V,
                                           state, self.uv_d_true, self.encoders, points=p,
                                           tf=tf, errors=e)
            self.w.write_many(messages)
        except BaseException as exc:  # noqa: BLE001 - kept for the loop's thread
            self._error = exc

    def _encode(self, frames) -> tuple[list, list, list]:
        """The points overlays, transforms and :func:`frame_errors` of ``frames``, computed
        together (each as :func:`write_frame` would: ``None`` leaves a frame's to it, e.g.
        the arm's links)."""
        t_ns = [f[0] for f in frames]
        w_T_c = np.stack([f[4] for f in frames])
        uv_true = [f[2].uv_true for f in frames]
        errors = (frame_errors(w_T_c, self.ds.scenario.w_T_d, np.stack(uv_true),
                               self.uv_d_true)
                  if len({u.shape for u in uv_true}) == 1 else [None] * len(frames))
        stamps = [timestamp_bytes(t) for t in t_ns]
        uv = [f[2].uv for f in frames]
        points = (self.encoders.points.encode_many(np.stack(uv), t_ns, stamps)
                  if len({u.shape for u in uv}) == 1 else [None] * len(frames))
        tfs = [None] * len(frames)
        if not any(f[8] for f in frames):  # no plant state: no link transforms
            tfs = encode_frame_transforms_many(Frame.WORLD, Frame.CAMERA, w_T_c,
                                               [self.encoders.desired], stamps)
        return points, tfs, errors

    def _write(self, frame) -> None:
        t_ns, k, meas, m_c, w_T_c, u, d_star, V, state = frame
        write_frame(self.w, t_ns, k, self.ds, meas, m_c, w_T_c, u, d_star, V, state,
                    self.uv_d_true, self.encoders)

    def _raise(self) -> None:
        if self._error is not None:
            exc, self._error = self._error, None
            raise exc
