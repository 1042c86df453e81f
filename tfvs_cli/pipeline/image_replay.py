"""Re-measure the pixels of a log from its recorded images: detection and tracking replayed.

:func:`measurements_from_images` reads the camera images of an MCAP log, ours or another
recorder's, and runs the measurement chain of the ``image`` camera mode on them again, frame
by frame (:mod:`tfvs_cli.world.sensors`):

1. *teach-time detection* on the first frame: the blobs of the image
   (:func:`tfvs_cli.vision.blobs.find_blobs`) are associated with the initial points by
   nearest neighbour (each point its own blob, within ``max_association_px``);
2. *tracking* through the frames (the first one included) with
   :class:`~tfvs_cli.vision.blobs.BlobTracker` (``tracker="blobs"``) or
   :class:`~tfvs_cli.vision.klt.KLTTracker` (``tracker="klt"``).

The initial points are, in this order: ``initial_uv`` when given; the taught initial pixels
of a tfvs run log (its ``views`` metadata, as ``tfvs servo`` starts its tracker from them);
otherwise every blob of the first frame, in row order (``initial_source="detected"``). On the
textured scene of a tfvs run log with ``tracker="klt"`` step 1 is skipped and the taught
pixels start KLT as they are, as :class:`~tfvs_cli.world.sensors.TexturedSensor` does.

Same images, same chain, same numbers: on a tfvs run log in the ``image`` mode the pixels
equal the logged ``/servo/features`` ``uv`` exactly. Other trackers or detector thresholds
(``detector_params``, ``tracker_params``) can be tried on the same frames.

Channels are found by schema name when their topics are not given: ``foxglove.RawImage``
(``mono8``, ``rgb8``, ``bgr8``, ``8UC1``, ``8UC3``) or ``foxglove.CompressedImage`` (anything
``cv2.imdecode`` reads: jpeg, png, ...), protobuf or JSON encoded, and
``foxglove.CameraCalibration`` (``K``, row-major 3 x 3, ``width``, ``height``). Colour images
become grey (OpenCV's weights). Pixels are returned as detected: distorted if the camera is
(``D`` is returned with them).

Memory stays bounded by one chunk: the images are streamed (a second pass sorts them in
memory only if the file stores them out of time order). A first pass reads the channel list
and the metadata only.

This module is over 400 lines because the channel choice, the decoding of the Foxglove
image and calibration messages (protobuf or JSON) and the measurement chain share one set of
error messages naming the file and the channel; the decoders could move to
:mod:`tfvs_cli.logs.foxglove` if another module needs them.
"""

from __future__ import annotations

import base64
import json
import os
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from tfvs_cli.config.io import check_regular_file
from tfvs_cli.errors import ConfigError, LogFormatError
from tfvs_cli.logs import LogContents, Topic, iter_log, read_log
from tfvs_cli.logs.foxglove import image_to_array, timestamp_to_ns

RAW_IMAGE = "foxglove.RawImage"
COMPRESSED_IMAGE = "foxglove.CompressedImage"
CAMERA_CALIBRATION = "foxglove.CameraCalibration"
IMAGE_SCHEMAS = (RAW_IMAGE, COMPRESSED_IMAGE)

TRACKERS = ("blobs", "klt")
ON_LOSS = ("stop", "continue")
#: Keys of ``detector_params`` (passed to :func:`tfvs_cli.vision.blobs.find_blobs`).
DETECTOR_KEYS = ("threshold", "dark", "min_area_px", "max_area_px", "min_circularity",
                 "weighting", "margin_px", "min_contrast")
#: Keys of ``tracker_params`` per tracker.
TRACKER_KEYS = {
    "blobs": ("max_jump_px", "area_jump_ratio", "border_margin_px"),
    "klt": ("win_size", "max_level", "fb_threshold_px", "border_px", "max_iterations",
            "epsilon", "min_eig_threshold", "predict_velocity", "refine", "max_refine_px",
            "max_residual", "refine_iterations"),
}
#: KLT settings of ``tfvs servo`` on the textured scene (a looser template residual).
KLT_DEFAULTS = {"max_residual": 0.8}
RAW_ENCODINGS = ("mono8", "8UC1", "rgb8", "bgr8", "8UC3")


@dataclass(frozen=True, eq=False)
class ImageMeasurements:
    """Pixels re-measured from the K images of a log, N points.

    Attributes
    ----------
    path, camera_topic, calibration_topic, image_schema : str
    tracker : {"blobs", "klt"}
    uv : ndarray, shape (K, N, 2)
        Measured pixels (OpenCV convention: centre of the top-left pixel at 0), in the order
        of ``initial_uv``; NaN where not measured (see ``valid``).
    valid : ndarray of bool, shape (K, N)
    lost : ndarray of bool, shape (K, N)
        The points named lost in that frame (the blob tracker measures no point of a frame
        in which one is lost; KLT keeps the others).
    status : tuple of str, length K
        ``"tracked"``, ``"lost"`` (``reason`` says which point and why) or ``"skipped"``
        (after a loss with ``on_loss="stop"``).
    reason : tuple of str, length K
        ``""`` for tracked frames.
    t_ns, stamp_ns : ndarray of int64, shape (K,)
        Log times and the images' own ``timestamp`` fields, ns.
    K : ndarray, shape (3, 3)
        Intrinsics of the calibration channel.
    D : ndarray
        Its distortion coefficients (``distortion_model``); the pixels are not undistorted.
    width, height : int
        Image size, px.
    initial_uv : ndarray, shape (N, 2)
        The initial points the first frame was associated with.
    initial_source : {"given", "views", "detected"}
    uv_logged : ndarray, shape (K, N, 2), or None
        A tfvs run log's ``/servo/features`` ``uv`` at the same times (NaN where absent).
    format_version : int or None
    kind : str
    truncated : bool
    notes : tuple of str
        What the user should know (an old format version read as a foreign file, ...).
    detector_params, tracker_params : dict
    """

    path: str
    camera_topic: str
    calibration_topic: str
    image_schema: str
    tracker: str
    uv: np.ndarray
    valid: np.ndarray
    lost: np.ndarray
    status: tuple[str, ...]
    reason: tuple[str, ...]
    t_ns: np.ndarray
    stamp_ns: np.ndarray
    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    width: int
    height: int
    initial_uv: np.ndarray
    initial_source: str
    uv_logged: np.ndarray | None = None
    format_version: int | None = None
    kind: str = ""
    truncated: bool = False
    notes: tuple[str, ...] = ()
    detector_params: dict = field(default_factory=dict)
    tracker_params: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.t_ns)

    @property
    def n_points(self) -> int:
        return self.uv.shape[1]

    @property
    def tracked(self) -> np.ndarray:
        """(K,) bool: frames with every point measured."""
        return np.array([s == "tracked" for s in self.status], dtype=bool)

    @property
    def first_loss(self) -> int | None:
        """Index of the first frame that is not ``tracked``, or None."""
        bad = np.flatnonzero(~self.tracked)
        return int(bad[0]) if len(bad) else None

    def normalized(self) -> np.ndarray:
        """Normalised homogeneous points ``K^-1 [u, v, 1]``, shape (K, N, 3) (NaN kept)."""
        h = np.concatenate([self.uv, np.ones(self.uv.shape[:2] + (1,))], axis=2)
        return h @ np.linalg.inv(self.K).T

    def summary(self) -> dict:
        """JSON-ready counts and the first loss."""
        first = self.first_loss
        return {"path": self.path, "camera_topic": self.camera_topic,
                "calibration_topic": self.calibration_topic, "tracker": self.tracker,
                "frames": self.n_frames, "points": self.n_points,
                "tracked_frames": int(self.tracked.sum()), "first_loss": first,
                "first_loss_reason": None if first is None else self.reason[first],
                "initial_source": self.initial_source, "notes": list(self.notes)}


class _TeachFailed(Exception):
    pass


class _Unordered(Exception):
    pass


# --------------------------------------------------------------------------------------------
# channels and messages


def _get(msg, name: str, default=None):
    """A field of a protobuf message or of a JSON-decoded dict."""
    if isinstance(msg, dict):
        return msg.get(name, default)
    return getattr(msg, name, default)


def _bytes(data) -> bytes:
    if isinstance(data, str):  # JSON encoding: base64
        return base64.b64decode(data, validate=True)
    return bytes(data or b"")


def _stamp_ns(msg, fallback: int) -> int:
    ts = _get(msg, "timestamp")
    if ts is None:
        return fallback
    if isinstance(ts, dict):
        return int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
    return timestamp_to_ns(ts)


def _listing(log: LogContents) -> str:
    return ", ".join(f"{c.topic} ({c.schema_name or 'no schema'}, {c.message_encoding})"
                     for c in log.channels.values()) or "none"


def _pick_channel(log: LogContents, topic, schemas: tuple[str, ...], what: str,
                  near: str | None = None, preferred: str | None = None) -> str:
    """The topic of one channel of the given schemas: the one named, the only one, the
    preferred one, or the one sharing the longest topic prefix with ``near``."""
    path, names = log.path, " or ".join(schemas)
    where = f" ({log.note})" if log.note else ""
    if topic is not None:
        ch = log.channels.get(topic)
        if ch is None:
            raise LogFormatError(f"{path}: no channel {topic!r}{where}; channels: "
                                 f"{_listing(log)}")
        if ch.schema_name not in schemas:
            raise LogFormatError(f"{path}: channel {topic!r} has schema "
                                 f"{ch.schema_name!r}, not {names}")
        return topic
    found = [c.topic for c in log.channels.values()
             if c.schema_name in schemas and c.message_encoding in ("protobuf", "json")]
    if len(found) > 1:
        found = [t for t in found if log.channels[t].n_messages] or found
    if not found:
        raise LogFormatError(f"{path}: no {what} channel ({names}){where}; channels: "
                             f"{_listing(log)}")
    if len(found) == 1:
        return found[0]
    if preferred in found:
        return preferred
    if near is not None:
        def shared(t):
            if not (t.startswith("/") and near.startswith("/")):
                return 0
            return len(os.path.commonpath([t, near]))
        best = max(shared(t) for t in found)
        top = [t for t in found if shared(t) == best]
        if len(top) == 1 and best > 1:
            return top[0]
    raise LogFormatError(f"{path}: several {what} channels ({', '.join(found)}): choose one "
                         f"with {'camera' if what == 'image' else 'calibration'}_topic")


def decode_image(msg, schema_name: str) -> np.ndarray:
    """Grey uint8 image (H, W) of a ``foxglove.RawImage`` or ``foxglove.CompressedImage``
    (protobuf message or JSON dict). Raises ValueError saying why it cannot."""
    import cv2

    if schema_name == COMPRESSED_IMAGE:
        data = _bytes(_get(msg, "data"))
        fmt = _get(msg, "format", "")
        img = None
        if data:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
        if img is None or img.size == 0:
            raise ValueError(f"cv2.imdecode cannot decode its {len(data)} bytes of format "
                             f"{fmt!r}")
        return img
    enc = _get(msg, "encoding", "")
    if enc not in RAW_ENCODINGS:
        raise ValueError(f"unsupported RawImage encoding {enc!r} (supported: "
                         f"{', '.join(RAW_ENCODINGS)})")
    raw = SimpleNamespace(encoding=enc, data=_bytes(_get(msg, "data")),
                          width=int(_get(msg, "width", 0)), height=int(_get(msg, "height", 0)),
                          step=int(_get(msg, "step", 0)))
    if raw.width <= 0 or raw.height <= 0:
        raise ValueError(f"RawImage of size {raw.width} x {raw.height}")
    img = image_to_array(raw)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if enc == "rgb8" else cv2.COLOR_BGR2GRAY)
    return img


def _calibration(path: str, topic: str, msgs: list) -> tuple[np.ndarray, np.ndarray, str, int,
                                                              int]:
    """K, D, distortion model, width, height of the calibration messages (all equal)."""
    if not msgs:
        raise LogFormatError(f"{path}: calibration channel {topic!r} holds no message")
    out = None
    for t, msg in msgs:
        k = _get(msg, "K")
        if k is None or (not isinstance(msg, dict) and len(k) == 0):
            k = _get(msg, "k", k)
        try:
            K = np.array(list(k), dtype=float)
        except (TypeError, ValueError):
            raise LogFormatError(f"{path}: {topic!r} at {t} ns: K is not numeric") from None
        if K.shape != (9,) or not np.all(np.isfinite(K)):
            raise LogFormatError(f"{path}: {topic!r} at {t} ns: K must hold 9 finite numbers "
                                 f"(row-major 3 x 3), got {K.size}")
        K = K.reshape(3, 3)
        if not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] > 0 and not K[2, :2].any()):
            raise LogFormatError(f"{path}: {topic!r} at {t} ns: K is not a calibrated pinhole "
                                 f"matrix (fx, fy > 0, last row 0 0 1): {K.ravel().tolist()} "
                                 f"(an uncalibrated camera?)")
        K = K / K[2, 2]
        D = np.array(list(_get(msg, "D", []) or []), dtype=float)
        cur = (K, D, str(_get(msg, "distortion_model", "") or ""),
               int(_get(msg, "width", 0) or 0), int(_get(msg, "height", 0) or 0))
        if out is None:
            out = cur
        elif not (np.array_equal(cur[0], out[0]) and np.array_equal(cur[1], out[1])
                  and cur[3:] == out[3:]):
            raise LogFormatError(f"{path}: the calibration on {topic!r} changes at {t} ns "
                                 f"(K, D or image size): one K cannot describe the log")
    return out


def _views_initial(log: LogContents) -> np.ndarray | None:
    """The taught initial pixels of a tfvs run log, or None."""
    if not (log.tfvs and log.kind == "run" and "views" in log.metadata):
        return None
    try:
        uv = np.array(json.loads(log.metadata["views"]["json"])["initial"]["uv"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise LogFormatError(f"{log.path}: damaged: the views metadata is not JSON with "
                             "initial.uv") from None
    if uv.ndim != 2 or uv.shape[1] != 2 or not len(uv) or not np.all(np.isfinite(uv)):
        raise LogFormatError(f"{log.path}: damaged: views.initial.uv: expected a finite "
                             f"(N, 2) array, got shape {uv.shape}")
    return uv


def _scene_type(log: LogContents) -> str:
    try:
        return str(json.loads(log.metadata["config"]["json"])["scene"]["type"])
    except (KeyError, TypeError, ValueError):
        return ""


def _check_params(params, keys: tuple[str, ...], name: str) -> dict:
    params = dict(params or {})
    bad = sorted(set(params) - set(keys))
    if bad:
        raise ConfigError(f"{name}.{bad[0]}: unknown key (accepted: {', '.join(keys)})")
    return params


# --------------------------------------------------------------------------------------------
# the measurement chain


def _associate(image, initial_uv: np.ndarray, detector: dict, gate: float) -> np.ndarray:
    """Teach-time detection: the blob nearest to each initial point (one each, within gate)."""
    from tfvs_cli.vision.blobs import find_blobs

    blobs = find_blobs(image, **detector)
    n, m = len(initial_uv), len(blobs)
    if m < n:
        raise _TeachFailed(f"teach-time detection: only {m} of {n} dots detected")
    d = np.linalg.norm(initial_uv[:, None, :] - blobs.centroids[None, :, :], axis=2)
    idx = np.argmin(d, axis=1)
    far = np.flatnonzero(d[np.arange(n), idx] > gate)
    if len(far):
        i = int(far[0])
        raise _TeachFailed(f"teach-time detection: dot {i}: the nearest blob is "
                           f"{d[i, idx[i]]:.1f} px from its initial point (> {gate:g} px)")
    if len(set(idx.tolist())) != n:
        dup = [int(i) for i in range(n) if (idx == idx[i]).sum() > 1]
        raise _TeachFailed(f"teach-time detection: dots {dup} share their nearest blob (too "
                           f"close to be told apart)")
    return blobs.centroids[idx]


def _row_order_blobs(image, detector: dict) -> np.ndarray:
    from tfvs_cli.vision.blobs import find_blobs

    c = find_blobs(image, **detector).centroids
    if not len(c):
        raise _TeachFailed("teach-time detection: no blob in the first frame")
    return c[np.lexsort((c[:, 0], c[:, 1]))]


class _Chain:
    """Teach on the first usable frame, then track; one :meth:`step` per frame."""

    def __init__(self, tracker: str, detector: dict, params: dict, initial_uv, teach: str,
                 gate: float):
        self.kind, self.detector, self.params = tracker, detector, params
        self.initial_uv, self.teach, self.gate = initial_uv, teach, gate
        self.tracker = None

    def step(self, image) -> tuple[np.ndarray, np.ndarray, str]:
        """``(uv (N, 2), lost (N,) bool, reason)``; reason ``""`` when every point is
        measured."""
        from tfvs_cli.vision.blobs import BlobTracker, FeatureLossError
        from tfvs_cli.vision.klt import KLTTracker

        if self.tracker is None:
            if self.initial_uv is None:
                self.initial_uv = _row_order_blobs(image, self.detector)
            uv0 = (self.initial_uv if self.teach == "as_given"
                   else _associate(image, self.initial_uv, self.detector, self.gate))
            if self.kind == "klt":
                self.tracker = KLTTracker(image, uv0, **{**KLT_DEFAULTS, **self.params})
                ok = self.tracker.status
                return np.where(ok[:, None], uv0, np.nan), ~ok, self._klt_reason(~ok)
            self.tracker = BlobTracker(uv0, **self.params, **self.detector)
        if self.kind == "klt":
            uv, ok = self.tracker.update(image)
            return uv, ~ok, self._klt_reason(~ok)
        n = self.tracker.n_dots
        try:
            return self.tracker.update(image), np.zeros(n, bool), ""
        except FeatureLossError as exc:
            lost = np.zeros(n, bool)
            lost[exc.indices] = True
            detail = "; ".join(f"dot {i}: {r}" for i, r in zip(exc.indices, exc.reasons,
                                                                strict=True))
            return np.full((n, 2), np.nan), lost, detail

    @staticmethod
    def _klt_reason(lost: np.ndarray) -> str:
        return f"KLT lost point(s) {np.flatnonzero(lost).tolist()}" if lost.any() else ""


def _frames(path: str, log: LogContents, topic: str, extra: list[str], on_extra):
    """``(log_time, message)`` of ``topic`` in time order; the ``extra`` topics' messages go to
    ``on_extra(topic, t, msg)``. Streamed from the file unless ``log`` holds them already."""
    if all(log.loaded(tp) for tp in (topic, *extra)):  # in memory already
        for tp in extra:
            for t, msg in log.messages(tp):
                on_extra(tp, t, msg)
        yield from log.messages(topic)
        return
    last = None
    for tp, t, msg in iter_log(path, topics=[topic, *extra], foreign=True):
        if tp != topic:
            on_extra(tp, t, msg)
            continue
        if last is not None and t < last:
            raise _Unordered
        last = t
        yield t, msg


def measurements_from_images(log_or_path, *, tracker: str = "blobs",
                             camera_topic: str | None = None,
                             calibration_topic: str | None = None,
                             detector_params: dict | None = None,
                             tracker_params: dict | None = None,
                             initial_uv=None, on_loss: str = "stop",
                             max_association_px: float = 15.0,
                             teach: str | None = None) -> ImageMeasurements:
    """Re-run detection and tracking on the images of a log (see the module docstring).

    Parameters
    ----------
    log_or_path : str, os.PathLike or LogContents
        An MCAP file (any recorder's), or a log read by :func:`tfvs_cli.logs.read_log`.
    tracker : {"blobs", "klt"}
    camera_topic, calibration_topic : str, optional
        Default: the channel of schema ``foxglove.RawImage`` / ``foxglove.CompressedImage``
        (``/camera/image`` among several), and of ``foxglove.CameraCalibration`` (among
        several, the one sharing the longest topic prefix with the camera).
    detector_params : dict, optional
        Passed to :func:`tfvs_cli.vision.blobs.find_blobs`, at teach time and by the blob
        tracker: ``threshold`` (grey level; Otsu's if None), ``dark``, ``min_area_px``,
        ``max_area_px``, ``min_circularity``, ``weighting``, ``margin_px``, ``min_contrast``.
    tracker_params : dict, optional
        ``BlobTracker``: ``max_jump_px``, ``area_jump_ratio``, ``border_margin_px``.
        ``KLTTracker``: ``win_size``, ``fb_threshold_px``, ``max_residual`` (default 0.8, the
        servo's), ...
    initial_uv : array-like, shape (N, 2), optional
        Initial points, px, associated with the first frame's blobs by nearest neighbour.
    on_loss : {"stop", "continue"}
        After a frame with a lost point: skip the rest (as the servo loop stops), or go on
        (the blob tracker retries from its last state; KLT keeps the points it still has).
    max_association_px : float
        Teach-time gate between an initial point and its blob, px.
    teach : {"detect", "as_given"}, optional
        Locate the initial points by blob detection, or start tracking from them as they are.
        Default ``as_given`` for KLT on a tfvs textured-scene log, else ``detect``.

    Returns
    -------
    ImageMeasurements

    Raises
    ------
    LogFormatError
        No image channel, no (or an uncalibrated, or a changing) calibration, an undecodable
        image, images of another size than the calibration, an unreadable or damaged file, a
        tfvs log newer than this reader. The message names the file and the channel.
    ConfigError
        Unknown tracker, ``on_loss``, ``teach`` or parameter key; bad ``initial_uv``.
    """
    if tracker not in TRACKERS:
        raise ConfigError(f"tracker: must be one of {', '.join(TRACKERS)}, got {tracker!r}")
    if on_loss not in ON_LOSS:
        raise ConfigError(f"on_loss: must be one of {', '.join(ON_LOSS)}, got {on_loss!r}")
    if teach not in (None, "detect", "as_given"):
        raise ConfigError(f"teach: must be detect or as_given, got {teach!r}")
    if not max_association_px > 0:
        raise ConfigError(f"max_association_px: must be > 0, got {max_association_px!r}")
    detector = _check_params(detector_params, DETECTOR_KEYS, "detector_params")
    params = _check_params(tracker_params, TRACKER_KEYS[tracker], "tracker_params")
    if isinstance(log_or_path, LogContents):
        log = log_or_path
    else:
        check_regular_file(log_or_path, "log")
        log = read_log(log_or_path, topics=(), foreign=True)
    notes = [log.note] if log.note else []
    cam = _pick_channel(log, camera_topic, IMAGE_SCHEMAS, "image", preferred=Topic.IMAGE)
    cal = _pick_channel(log, calibration_topic, (CAMERA_CALIBRATION,), "calibration",
                        near=cam, preferred=Topic.CALIBRATION)
    init, source = _initial_points(log, initial_uv, notes)
    if teach is None:
        teach = ("as_given" if tracker == "klt" and source == "views"
                 and _scene_type(log) == "textured" else "detect")
    if teach == "as_given" and init is None:
        raise ConfigError("teach: as_given needs initial points (initial_uv, or a tfvs run "
                          "log's views)")
    extra = [cal] + ([Topic.FEATURES] if log.tfvs and Topic.FEATURES in log.channels else [])

    def replay(src: LogContents) -> _Replayed:
        chain = _Chain(tracker, detector, params, init, teach, max_association_px)
        return _replay(src, cam, extra, chain, on_loss)

    try:
        out = replay(log)
    except _Unordered:  # rare: sort the frames in memory
        out = replay(read_log(log.path, topics=[cam, *extra], foreign=True))
    K, D, model, width, height = _image_geometry(log.path, cam, cal, out, notes)
    n = 0 if out.chain.initial_uv is None else len(out.chain.initial_uv)
    uv = np.full((len(out.rows), n, 2), np.nan)
    lost = np.zeros((len(out.rows), n), bool)
    uv_logged = np.full_like(uv, np.nan) if out.features else None
    for k, (t, _, uv_k, lost_k, _, _) in enumerate(out.rows):
        if uv_k is not None:
            uv[k], lost[k] = uv_k, lost_k
        if uv_logged is not None:
            a = np.array(out.features.get(t, []), dtype=float)
            if a.shape == (n, 2):
                uv_logged[k] = a
    return ImageMeasurements(
        path=log.path, camera_topic=cam, calibration_topic=cal,
        image_schema=log.channels[cam].schema_name, tracker=tracker, uv=uv,
        valid=np.isfinite(uv).all(axis=2), lost=lost,
        status=tuple(r[4] for r in out.rows), reason=tuple(r[5] for r in out.rows),
        t_ns=np.array([r[0] for r in out.rows], dtype=np.int64),
        stamp_ns=np.array([r[1] for r in out.rows], dtype=np.int64), K=K, D=D,
        distortion_model=model, width=width, height=height,
        initial_uv=(np.zeros((0, 2)) if out.chain.initial_uv is None
                    else np.array(out.chain.initial_uv, dtype=float)),
        initial_source=source, uv_logged=uv_logged, format_version=log.format_version,
        kind=log.kind, truncated=log.truncated, notes=tuple(notes),
        detector_params=detector, tracker_params=params)


def _initial_points(log: LogContents, initial_uv, notes: list) -> tuple[np.ndarray | None, str]:
    """The initial points and where they come from: given, the views, or none (detected)."""
    if initial_uv is not None:
        init = np.asarray(initial_uv, dtype=float)
        if init.ndim != 2 or init.shape[1] != 2 or not len(init) or not np.isfinite(init).all():
            raise ConfigError(f"initial_uv: expected a finite (N, 2) array, got shape "
                              f"{init.shape}")
        return init, "given"
    init = _views_initial(log)
    if init is not None:
        return init, "views"
    notes.append("no initial points: the blobs of the first frame are the points, in row "
                 "order")
    return None, "detected"


@dataclass(eq=False)
class _Replayed:
    rows: list  # (t_ns, stamp_ns, uv or None, lost or None, status, reason) per frame
    size: tuple | None
    calibration: list  # (t_ns, message)
    features: dict  # t_ns -> logged uv
    chain: _Chain


def _replay(log: LogContents, cam: str, extra: list[str], chain: _Chain,
            on_loss: str) -> _Replayed:
    """Decode and measure every frame of ``cam``; collect the calibration and features."""
    out = _Replayed([], None, [], {}, chain)
    path, schema = log.path, log.channels[cam].schema_name

    def on_extra(tp, t, msg):
        if tp == extra[0]:
            out.calibration.append((t, msg))
        elif isinstance(msg, dict) and msg.get("uv") is not None:
            out.features[t] = msg["uv"]

    first_bad = None
    for t, msg in _frames(path, log, cam, extra, on_extra):
        try:
            img = decode_image(msg, schema)
        except (ValueError, TypeError) as exc:  # binascii.Error is a ValueError
            raise LogFormatError(f"{path}: cannot decode the image on {cam!r} at {t} ns: "
                                 f"{exc}") from None
        if out.size is None:
            out.size = img.shape
        elif img.shape != out.size:
            raise LogFormatError(f"{path}: the images on {cam!r} change size at {t} ns "
                                 f"({out.size[1]} x {out.size[0]} -> {img.shape[1]} x "
                                 f"{img.shape[0]})")
        stamp = _stamp_ns(msg, t)
        if first_bad is not None:
            out.rows.append((t, stamp, None, None, "skipped",
                             f"after the loss at frame {first_bad}"))
            continue
        try:
            uv, lost, why = chain.step(img)
        except _TeachFailed as exc:
            uv, lost, why = None, None, str(exc)
        out.rows.append((t, stamp, uv, lost, "lost" if why else "tracked", why))
        if why and on_loss == "stop":
            first_bad = len(out.rows) - 1
    if not out.rows:
        raise LogFormatError(f"{path}: image channel {cam!r} holds no image")
    return out


def _image_geometry(path: str, cam: str, cal: str, out: _Replayed, notes: list):
    """K, D, distortion model and image size, the calibration checked against the images."""
    K, D, model, width, height = _calibration(path, cal, out.calibration)
    h, w = out.size
    if (width or height) and (width, height) != (w, h):
        raise LogFormatError(f"{path}: the images on {cam!r} are {w} x {h} px but the "
                             f"calibration on {cal!r} is for {width} x {height} px")
    if not (width and height):
        notes.append(f"the calibration on {cal!r} gives no image size: the images' is used")
        width, height = w, h
    return K, D, model, width, height
