"""Foxglove well-known messages: builders (numpy -> protobuf) and readers (protobuf -> numpy).

Builders return ``foxglove_schemas_protobuf`` messages that :class:`tfvs_cli.logs.LogWriter`
writes with ``message_encoding="protobuf"``; readers turn the messages returned by
:func:`tfvs_cli.logs.read_log` back into arrays. Every ``timestamp`` is the message's log
time in integer nanoseconds; transforms are ``parent_T_child`` (Foxglove's pose of the child
frame in the parent frame), rotations are stored as quaternions ``(x, y, z, w)`` (see
:func:`tfvs_cli.geometry.quaternion_from_matrix`); pixels are shifted by
:data:`FOXGLOVE_PIXEL_OFFSET` between the project's centre-origin and Foxglove's
corner-origin conventions. See :mod:`tfvs_cli.logs.topics` for the full conventions.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from tfvs_cli.geometry import check_transform, matrix_from_quaternion, quaternion_from_matrix

from .codec import check_time_ns

FOXGLOVE_PIXEL_OFFSET = 0.5
"""Added to project pixels (centre of the top-left pixel at 0) for Foxglove annotations."""

POINT_SIZE_PX = 8.0
"""Diameter of a point marker, px: 2 px dots vanish in Foxglove's Image panel once a 640 x 480
frame is scaled to a panel; 8 px stay visible at half scale and do not merge for the shipped
targets (dots at least ~20 px apart at the desired view)."""

LABEL_FONT_PX = 14.0
"""Font size of point labels, px."""


# --------------------------------------------------------------------------------------------
# time


def timestamp_from_ns(t_ns: int) -> Timestamp:
    """Protobuf ``Timestamp`` of an integer nanosecond time."""
    t_ns = check_time_ns(t_ns)
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


@functools.lru_cache(maxsize=4, typed=True)  # a frame's messages share their time
def timestamp_bytes(t_ns: int) -> bytes:
    """Serialized ``Timestamp`` of an integer nanosecond time, encoded directly (the bytes of
    ``timestamp_from_ns(t_ns).SerializeToString()``: proto3 omits zero fields)."""
    s, n = divmod(check_time_ns(t_ns), 1_000_000_000)
    return (_K_SECONDS + _varint(s) if s else b"") + (_K_NANOS + _varint(n) if n else b"")


def timestamp_to_ns(ts: Timestamp) -> int:
    """Integer nanoseconds of a protobuf ``Timestamp``."""
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


# --------------------------------------------------------------------------------------------
# builders: numpy -> foxglove protobuf


def _color(rgba) -> Color:
    rgba = [float(c) for c in rgba]
    if len(rgba) != 4:
        raise ValueError(f"color must be (r, g, b, a) in [0, 1], got {rgba}")
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def raw_image(frame_id: str, image, t_ns: int) -> RawImage:
    """``foxglove.RawImage`` of a numpy image.

    Parameters
    ----------
    frame_id : str
    image : ndarray, shape (H, W) or (H, W, 1) uint8 (``mono8``), (H, W, 3) uint8 (``rgb8``),
        or (H, W) uint16 (``mono16``, little endian)
    t_ns : int
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.dtype == np.uint8 and img.ndim == 2:
        encoding, bpp = "mono8", 1
    elif img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3:
        encoding, bpp = "rgb8", 3
    elif img.dtype == np.uint16 and img.ndim == 2:
        encoding, bpp = "mono16", 2
        img = img.astype("<u2", copy=False)
    else:
        raise ValueError(
            "image must be (H, W) uint8, (H, W, 3) uint8 or (H, W) uint16, "
            f"got shape {img.shape} dtype {img.dtype}"
        )
    h, w = img.shape[:2]
    return RawImage(
        timestamp=timestamp_from_ns(t_ns),
        frame_id=frame_id,
        width=w,
        height=h,
        encoding=encoding,
        step=w * bpp,
        data=np.ascontiguousarray(img).tobytes(),
    )


def compressed_image(frame_id: str, data: bytes, t_ns: int, fmt: str = "jpeg"):
    """``foxglove.CompressedImage`` of already encoded bytes (``fmt``: jpeg, png, webp, avif)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"compressed image data must be bytes, got {type(data).__name__}")
    return CompressedImage(
        timestamp=timestamp_from_ns(t_ns), frame_id=frame_id, data=bytes(data), format=fmt
    )


def camera_calibration(frame_id: str, K, width: int, height: int, t_ns: int, D=None):
    """``foxglove.CameraCalibration`` of a pinhole camera.

    Parameters
    ----------
    K : array-like, shape (3, 3)
        Intrinsics.
    width, height : int
        Image size, px.
    D : array-like, shape (5,), optional
        ``plumb_bob`` distortion (k1, k2, p1, p2, k3); zeros when omitted.
    """
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    D = np.zeros(5) if D is None else np.asarray(D, dtype=float).ravel()
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(
        timestamp=timestamp_from_ns(t_ns),
        frame_id=frame_id,
        width=int(width),
        height=int(height),
        distortion_model="plumb_bob",
        D=D.tolist(),
        K=K.ravel().tolist(),
        R=np.eye(3).ravel().tolist(),
        P=P.ravel().tolist(),
    )


def frame_transform(parent: str, child: str, T, t_ns: int, *, check: bool = True
                    ) -> FrameTransform:
    """``foxglove.FrameTransform`` of ``parent_T_child`` (maps child to parent coordinates).

    ``check=False`` skips :func:`tfvs_cli.geometry.check_transform` (a finite rigid (4, 4)
    transform), for poses the code computed itself.
    """
    T = check_transform(T, f"{parent}_T_{child}") if check else np.asarray(T, dtype=float)
    x, y, z, w = quaternion_from_matrix(T[:3, :3], check=False).tolist()
    tf = FrameTransform(
        timestamp=timestamp_from_ns(t_ns), parent_frame_id=parent, child_frame_id=child
    )
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in T[:3, 3])
    tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = x, y, z, w
    return tf


def frame_transforms(transforms: Iterable[tuple[str, str, Any]], t_ns: int, *,
                     check: bool = True) -> FrameTransforms:
    """``foxglove.FrameTransforms`` of ``[(parent, child, parent_T_child), ...]``."""
    return FrameTransforms(transforms=[frame_transform(parent, child, T, t_ns, check=check)
                                       for parent, child, T in transforms])


def image_annotations(
    points_uv,
    t_ns: int,
    *,
    labels: Sequence[str] | None = None,
    color=(1.0, 0.0, 0.0, 1.0),
    thickness: float = POINT_SIZE_PX,
    font_size: float = LABEL_FONT_PX,
    offset_px: float = FOXGLOVE_PIXEL_OFFSET,
) -> ImageAnnotations:
    """``foxglove.ImageAnnotations``: one ``POINTS`` annotation plus one text per label.

    Parameters
    ----------
    points_uv : array-like, shape (N, 2)
        Pixels in the project's convention; non-finite rows (lost points) are skipped.
    labels : sequence of str, length N, optional
        Drawn to the upper right of each point, on a dark background.
    color : (r, g, b, a) in [0, 1]
    thickness : float
        Point marker diameter, px.
    font_size : float
        Label size, px.
    offset_px : float
        Added to ``uv`` to move to Foxglove's corner-origin pixel coordinates.
    """
    uv = np.asarray(points_uv, dtype=float).reshape(-1, 2)
    if labels is not None and len(labels) != len(uv):
        raise ValueError(f"got {len(labels)} labels for {len(uv)} points")
    ts = timestamp_from_ns(t_ns)
    col = _color(color)
    keep = np.isfinite(uv).all(axis=1)
    shown = (uv[keep] + offset_px).tolist()
    pts = PointsAnnotation(
        timestamp=ts,
        type=PointsAnnotation.Type.POINTS,
        outline_color=col,
        fill_color=col,
        thickness=float(thickness),
        points=[Point2(x=u, y=v) for u, v in shown],
    )
    msg = ImageAnnotations(timestamp=ts, points=[pts])
    if labels is not None:
        kept = [str(lb) for lb, ok in zip(labels, keep.tolist(), strict=True) if ok]
        back = Color(r=0.0, g=0.0, b=0.0, a=0.6)
        # up and right of the marker, clear of it: half the marker plus a gap
        du, dv = 0.5 * thickness + 2.0, -(0.5 * thickness + 2.0)
        msg.texts.extend(
            TextAnnotation(timestamp=ts, position=Point2(x=u + du, y=v + dv), text=label,
                           font_size=float(font_size), text_color=col, background_color=back)
            for (u, v), label in zip(shown, kept, strict=True))
    return msg


def _varint(n: int) -> bytes:
    if n < 0x80:  # one byte: keys, lengths, most timestamps' seconds
        return bytes((n,))
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _field(message_class, name: str) -> bytes:
    """Key of a length-delimited field, number read from the descriptor."""
    return _varint(message_class.DESCRIPTOR.fields_by_name[name].number << 3 | 2)


def _point2_dtype(key: bytes):
    """One length-delimited ``Point2`` field: key, length 18, then x and y as doubles."""
    x = Point2.DESCRIPTOR.fields_by_name["x"].number << 3 | 1
    y = Point2.DESCRIPTOR.fields_by_name["y"].number << 3 | 1
    assert len(key) == 1 and x < 128 and y < 128
    return np.dtype([("key", "u1"), ("len", "u1"), ("kx", "u1"), ("x", "<f8"), ("ky", "u1"),
                     ("y", "<f8")]), (key[0], 18, x, y)


class AnnotationEncoder:
    """Serialized ``foxglove.ImageAnnotations`` of tracked points, encoded directly.

    The same message as :func:`image_annotations` (its parse compares equal), for a fixed
    list of labels and style: what does not change within a run (labels, colours, sizes) is
    serialized once by protobuf, and each frame only encodes the timestamp and the positions,
    vectorised. Measured: the protobuf builder is most of a logged frame's annotation cost
    (one message object per point and label).

    Parameters
    ----------
    labels : sequence of str, length N, or None
    color, thickness, font_size, offset_px
        As in :func:`image_annotations`.
    """

    message_class = ImageAnnotations

    def __init__(self, labels=None, *, color=(1.0, 0.0, 0.0, 1.0),
                 thickness: float = POINT_SIZE_PX, font_size: float = LABEL_FONT_PX,
                 offset_px: float = FOXGLOVE_PIXEL_OFFSET):
        col = _color(color)
        self.offset_px = float(offset_px)
        self.thickness = float(thickness)
        self.n = None if labels is None else len(labels)
        self._head = PointsAnnotation(type=PointsAnnotation.Type.POINTS, outline_color=col,
                                      fill_color=col, thickness=self.thickness
                                      ).SerializeToString()
        back = Color(r=0.0, g=0.0, b=0.0, a=0.6)
        self._tails = None if labels is None else [
            TextAnnotation(text=str(lb), font_size=float(font_size), text_color=col,
                           background_color=back).SerializeToString() for lb in labels]
        self._point, self._point_keys = _point2_dtype(_field(PointsAnnotation, "points"))
        self._pos, self._pos_keys = _point2_dtype(_field(TextAnnotation, "position"))
        self._k_ts_pts = _field(PointsAnnotation, "timestamp")
        self._k_ts_text = _field(TextAnnotation, "timestamp")
        self._k_ts_msg = _field(ImageAnnotations, "timestamp")
        self._k_points = _field(ImageAnnotations, "points")
        self._k_texts = _field(ImageAnnotations, "texts")
        self._layouts = {}
        d = 0.5 * self.thickness + 2.0  # clear of the marker
        self._label_shift = np.array([d, -d])

    def _pairs(self, dtype, keys, xy) -> np.ndarray:
        a = np.empty(len(xy), dtype=dtype)
        a["key"], a["len"], a["kx"], a["ky"] = keys
        a["x"], a["y"] = xy[:, 0], xy[:, 1]
        return a

    def _layout(self, n_ts: int, tails):
        """The message with ``n_ts`` zero bytes for each timestamp and zeros for each of
        the ``n`` = ``len(tails)`` positions (``tails`` None: ``n`` unlabelled points), as a
        uint8 array, with the byte indices of the timestamps (M, n_ts) and of the doubles x
        and y of the markers then of the labels (16 n or 32 n,)."""
        ts = bytes(n_ts)
        n = tails if isinstance(tails, int) else len(tails)
        parts, size, at_ts, at_pos = [], 0, [], []

        def put(*chunks):
            nonlocal size
            for c in chunks:
                parts.append(c)
                size += len(c)

        put(self._k_ts_msg, _varint(n_ts))
        at_ts.append(size)
        put(ts)
        n_pts = len(self._k_ts_pts) + len(_varint(n_ts)) + n_ts + len(self._head) + 20 * n
        put(self._k_points, _varint(n_pts), self._k_ts_pts, _varint(n_ts))
        at_ts.append(size)
        put(ts, self._head)
        at_pts = size + 20 * np.arange(n)
        put(self._pairs(self._point, self._point_keys, np.zeros((n, 2))).tobytes())
        pos = self._pairs(self._pos, self._pos_keys, np.zeros((1, 2))).tobytes()
        for tail in () if isinstance(tails, int) else tails:
            n_body = len(self._k_ts_text) + len(_varint(n_ts)) + n_ts + 20 + len(tail)
            put(self._k_texts, _varint(n_body), self._k_ts_text, _varint(n_ts))
            at_ts.append(size)
            put(ts)
            at_pos.append(size)
            put(pos, tail)
        buf = np.frombuffer(b"".join(parts), dtype=np.uint8)
        # x then y of a Point2 record (key, length, x key, x, y key, y): the markers', then
        # the labels'
        xy = np.r_[3:11, 12:20]
        at_xy = np.concatenate([at_pts, np.array(at_pos, dtype=int)])[:, None] + xy
        return buf, np.array(at_ts)[:, None] + np.arange(n_ts), at_xy.ravel()

    def encode(self, points_uv, t_ns: int) -> bytes:
        """Serialized message of pixels (N, 2), project convention; non-finite rows skipped.

        The message's layout for a timestamp length (a few values over a run) is built once;
        each frame then writes the timestamp and the positions into a copy of it by index.
        Measured: 37 -> 15 µs for 9 labelled points.
        """
        uv = np.asarray(points_uv, dtype=float).reshape(-1, 2)
        if self.n is not None and len(uv) != self.n:
            raise ValueError(f"got {self.n} labels for {len(uv)} points")
        ts = timestamp_bytes(t_ns)
        if np.isfinite(uv).all():
            key = (len(ts), len(uv))
            layout = self._layouts.get(key)
            if layout is None:
                layout = self._layouts[key] = self._layout(
                    len(ts), len(uv) if self._tails is None else self._tails)
            shown = uv + self.offset_px
        else:
            keep = np.isfinite(uv).all(axis=1)
            shown = uv[keep] + self.offset_px
            layout = self._layout(len(ts), int(keep.sum()) if self._tails is None else
                                  [t for t, ok in zip(self._tails, keep.tolist(), strict=True)
                                   if ok])
        tmpl, at_ts, at_xy = layout
        if self._tails is not None:  # the labels up and right of the markers
            shown = np.concatenate([shown, shown + self._label_shift])
        buf = tmpl.copy()
        buf[at_ts] = np.frombuffer(ts, dtype=np.uint8)
        buf[at_xy] = shown.astype("<f8", copy=False).view(np.uint8).ravel()
        return buf.tobytes()

    def encode_many(self, points_uv, t_ns, stamps) -> list[bytes]:
        """:meth:`encode` of B frames, ``points_uv`` (B, N, 2) at times ``t_ns`` (B,), whose
        :func:`timestamp_bytes` are ``stamps``: the same bytes, frame for frame (tested),
        with the numpy work done once per timestamp length rather than per frame."""
        uv = np.asarray(points_uv, dtype=float)
        if uv.ndim != 3 or uv.shape[2] != 2 or not uv.shape[0] == len(t_ns) == len(stamps):
            raise ValueError(f"points_uv must be (B, N, 2) for B times, got {uv.shape}")
        if self.n is not None and uv.shape[1] != self.n:
            raise ValueError(f"got {self.n} labels for {uv.shape[1]} points")
        out: list[bytes | None] = [None] * len(uv)
        finite = np.isfinite(uv).all(axis=(1, 2))
        groups: dict[int, list[int]] = {}
        for i, ts in enumerate(stamps):
            if finite[i]:
                groups.setdefault(len(ts), []).append(i)
            else:  # rows to skip: a layout of the frame's own
                out[i] = self.encode(uv[i], t_ns[i])
        for n_ts, rows in groups.items():
            key = (n_ts, uv.shape[1])
            layout = self._layouts.get(key)
            if layout is None:
                layout = self._layouts[key] = self._layout(
                    n_ts, uv.shape[1] if self._tails is None else self._tails)
            tmpl, at_ts, at_xy = layout
            shown = uv[rows] + self.offset_px
            if self._tails is not None:
                shown = np.concatenate([shown, shown + self._label_shift], axis=1)
            _fill_rows(out, rows, tmpl, at_ts, [stamps[i] for i in rows], at_xy, shown)
        return out


def _fill_rows(out: list, rows: list[int], tmpl, at_ts, stamps: list[bytes], at_f8,
               values) -> None:
    """``out[rows[j]]`` = the message ``tmpl`` (uint8) with ``stamps[j]`` at the byte indices
    ``at_ts`` (M, n_ts) and the doubles ``values[j]`` at ``at_f8``: one numpy fill for all the
    frames of a timestamp length (the batched encoders of a run log)."""
    buf = np.repeat(tmpl[None], len(rows), axis=0)
    if at_ts.shape[1]:
        ts_rows = np.frombuffer(b"".join(stamps), np.uint8)
        buf[:, at_ts] = ts_rows.reshape(len(rows), 1, at_ts.shape[1])
    buf[:, at_f8] = np.asarray(values).astype("<f8", copy=False).view(np.uint8).reshape(
        len(rows), -1)
    data, size = buf.tobytes(), buf.shape[1]
    for j, i in enumerate(rows):
        out[i] = data[j * size:(j + 1) * size]


def _doubles(message_class, names) -> list[int]:
    """Keys of the double fields ``names`` of a message (all written, zeros included)."""
    keys = [message_class.DESCRIPTOR.fields_by_name[n].number << 3 | 1 for n in names]
    assert all(k < 128 for k in keys)
    return keys


def encode_frame_transforms(transforms, t_ns: int) -> bytes:
    """Serialized ``foxglove.FrameTransforms`` of ``[(parent, child, parent_T_child), ...]``,
    encoded directly; parses equal to :func:`frame_transforms` with ``check=False`` (for
    poses the code computed itself: nothing is checked). An item may also be the
    :func:`transform_tail` of a transform that stays fixed over a run, encoded once."""
    ts = timestamp_bytes(t_ns)
    head = _K_TF_TS + _varint(len(ts)) + ts
    out = []
    for tf in transforms:
        tail = tf if isinstance(tf, bytes) else transform_tail(*tf)
        out += [_K_TF_ITEM, _varint(len(head) + len(tail)), head, tail]
    return b"".join(out)


def encode_frame_transforms_many(parent: str, child: str, T, fixed, stamps) -> list[bytes]:
    """:func:`encode_frame_transforms` of ``[(parent, child, T[b]), *fixed]`` for B frames
    whose :func:`timestamp_bytes` are ``stamps``: ``T`` (B, 4, 4), ``fixed`` the
    :func:`transform_tail` of transforms that stay fixed. The same bytes, frame for frame
    (tested); the quaternions are computed for all frames at once (:func:`_quaternions`) and
    each timestamp length gets one layout."""
    T = np.asarray(T, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != len(stamps):
        raise ValueError(f"T must be (B, 4, 4) for B times, got {T.shape}")
    q = _quaternions(T[:, :3, :3])
    values = np.concatenate([T[:, :3, 3], q], axis=1)  # translation then rotation
    out: list[bytes | None] = [None] * len(T)
    groups: dict[int, list[int]] = {}
    for i, ts in enumerate(stamps):
        groups.setdefault(len(ts), []).append(i)
    for n_ts, rows in groups.items():
        tmpl, at_ts, at_f8 = _transforms_layout(parent, child, tuple(fixed), n_ts)
        _fill_rows(out, rows, tmpl, at_ts, [stamps[i] for i in rows], at_f8, values[rows])
    return out


def _tail_layout(parent: str, child: str) -> tuple[bytes, np.ndarray]:
    """:func:`transform_tail` of ``parent -> child`` with zero values, and the byte indices
    of its 7 doubles (translation x, y, z, then rotation x, y, z, w)."""
    p, c = parent.encode(), child.encode()
    ids = b"".join((_K_TF_PARENT, _varint(len(p)), p, _K_TF_CHILD, _varint(len(c)), c))
    vec = _K_TF_TRANSLATION + _VEC3.pack(*_V3_KEYS_VALUES((0.0, 0.0, 0.0)))
    quat = _K_TF_ROTATION + _QUAT.pack(*_Q_KEYS_VALUES((0.0, 0.0, 0.0, 0.0)))
    # (length, then key and double per field): a field's double starts 2 + 9 i bytes in
    starts = [len(ids) + len(_K_TF_TRANSLATION) + 2 + 9 * i for i in range(3)]
    starts += [len(ids) + len(vec) + len(_K_TF_ROTATION) + 2 + 9 * i for i in range(4)]
    return ids + vec + quat, np.asarray(starts)


@functools.lru_cache(maxsize=64)
def _transforms_layout(parent: str, child: str, fixed: tuple[bytes, ...], n_ts: int):
    """A ``FrameTransforms`` of ``parent -> child`` with values to fill (:func:`_tail_layout`)
    then the ``fixed`` tails, timestamps of ``n_ts`` zero bytes, as a read-only uint8 array;
    the byte indices of the timestamps (1 + len(fixed), n_ts) and of the 7 doubles (56,).
    Cached: a run builds one per timestamp length, not one per batch."""
    tail, starts = _tail_layout(parent, child)
    ts_head = _K_TF_TS + _varint(n_ts)
    parts, at_ts, size = [], [], 0
    for i, item in enumerate([tail, *fixed]):
        body = len(ts_head) + n_ts + len(item)
        prefix = _K_TF_ITEM + _varint(body) + ts_head
        at_ts.append(size + len(prefix))
        if i == 0:
            at_f8 = size + len(prefix) + n_ts + starts
        parts += [prefix, bytes(n_ts), item]
        size += len(prefix) + n_ts + len(item)
    tmpl = np.frombuffer(b"".join(parts), dtype=np.uint8)
    return (tmpl, np.asarray(at_ts)[:, None] + np.arange(n_ts),
            (at_f8[:, None] + np.arange(8)).ravel())


def _quaternions(R) -> np.ndarray:
    """:func:`_quaternion` of rotations (B, 3, 3) at once, bit for bit (the same operations
    in the same order on each element; the four Shepperd branches are computed everywhere
    and the first of equal maxima selected, as the scalar code does): (B, 4) as (x, y, z, w).
    """
    r00, r01, r02 = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    r10, r11, r12 = R[:, 1, 0], R[:, 1, 1], R[:, 1, 2]
    r20, r21, r22 = R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]
    tr = r00 + r11 + r22
    big = np.maximum(np.maximum(np.maximum(tr, r00), r11), r22)
    with np.errstate(divide="ignore", invalid="ignore"):  # the branches not taken
        s0 = 2.0 * np.sqrt(np.maximum(1.0 + tr, 0.0))
        s1 = 2.0 * np.sqrt(np.maximum(1.0 + r00 - r11 - r22, 0.0))
        s2 = 2.0 * np.sqrt(np.maximum(1.0 + r11 - r00 - r22, 0.0))
        s3 = 2.0 * np.sqrt(np.maximum(1.0 + r22 - r00 - r11, 0.0))
        branches = [
            [(r21 - r12) / s0, (r02 - r20) / s0, (r10 - r01) / s0, s0 / 4],
            [s1 / 4, (r01 + r10) / s1, (r02 + r20) / s1, (r21 - r12) / s1],
            [(r01 + r10) / s2, s2 / 4, (r12 + r21) / s2, (r02 - r20) / s2],
            [(r02 + r20) / s3, (r12 + r21) / s3, s3 / 4, (r10 - r01) / s3],
        ]
    b0 = big == tr
    b1 = ~b0 & (big == r00)
    b2 = ~b0 & ~b1 & (big == r11)
    q = np.select([b0[:, None], b1[:, None], b2[:, None]],
                  [np.stack(b, axis=1) for b in branches[:3]], np.stack(branches[3], axis=1))
    n = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3])
    sign = np.where(q[:, 3] < 0, -1.0, 1.0)
    return sign[:, None] * q / n[:, None]


def transform_tail(parent: str, child: str, T) -> bytes:
    """The fields of one ``foxglove.FrameTransform`` after its timestamp: frame ids,
    translation and rotation of ``parent_T_child`` (4, 4), serialized."""
    (r00, r01, r02, x), (r10, r11, r12, y), (r20, r21, r22, z) = \
        np.asarray(T, dtype=float)[:3].tolist()
    q = _quaternion(((r00, r01, r02), (r10, r11, r12), (r20, r21, r22)))
    p, c = parent.encode(), child.encode()
    return b"".join((_K_TF_PARENT, _varint(len(p)), p, _K_TF_CHILD, _varint(len(c)), c,
                     _K_TF_TRANSLATION, _VEC3.pack(*_V3_KEYS_VALUES((x, y, z))),
                     _K_TF_ROTATION, _QUAT.pack(*_Q_KEYS_VALUES(q))))


def _quaternion(R) -> list[float]:
    """``(x, y, z, w)``, ``w >= 0``, of a rotation given as nested lists: the scalar twin of
    :func:`tfvs_cli.geometry.quaternion_from_matrix` (same Shepperd branches, unchecked) for
    the per-frame log, where numpy's per-element indexing costs more than the maths."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tr = r00 + r11 + r22
    big = max(tr, r00, r11, r22)  # the first of equal maxima, as numpy's argmax
    if big == tr:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = [(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, s / 4]
    elif big == r00:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        q = [s / 4, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s]
    elif big == r11:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 0.0))
        q = [(r01 + r10) / s, s / 4, (r12 + r21) / s, (r02 - r20) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 0.0))
        q = [(r02 + r20) / s, (r12 + r21) / s, s / 4, (r10 - r01) / s]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = -1.0 if q[3] < 0 else 1.0
    return [sign * v / n for v in q]


def _keyed(keys):
    def pairs(values):
        out = [len(keys) * 9]
        for k, v in zip(keys, values, strict=True):
            out += [k, v]
        return out
    return pairs


_K_SECONDS = _varint(Timestamp.DESCRIPTOR.fields_by_name["seconds"].number << 3)
_K_NANOS = _varint(Timestamp.DESCRIPTOR.fields_by_name["nanos"].number << 3)
_K_TF_ITEM = _field(FrameTransforms, "transforms")
_K_TF_TS = _field(FrameTransform, "timestamp")
_K_TF_PARENT = _field(FrameTransform, "parent_frame_id")
_K_TF_CHILD = _field(FrameTransform, "child_frame_id")
_K_TF_TRANSLATION = _field(FrameTransform, "translation")
_K_TF_ROTATION = _field(FrameTransform, "rotation")
_VEC3 = struct.Struct("<B" + "Bd" * 3)  # length, then (key, double) per field
_QUAT = struct.Struct("<B" + "Bd" * 4)
_V3_KEYS_VALUES = _keyed(_doubles(Vector3, ("x", "y", "z")))
_Q_KEYS_VALUES = _keyed(_doubles(Quaternion, ("x", "y", "z", "w")))


def scene_points(
    frame_id: str,
    points,
    t_ns: int,
    *,
    diameter: float = 0.01,
    color=(1.0, 0.5, 0.0, 1.0),
    entity_id: str = "points",
) -> SceneUpdate:
    """``foxglove.SceneUpdate`` with one entity of spheres at 3-D points (m, in ``frame_id``)."""
    X = np.asarray(points, dtype=float).reshape(-1, 3)
    ts = timestamp_from_ns(t_ns)
    ent = SceneEntity(timestamp=ts, frame_id=frame_id, id=entity_id, frame_locked=True)
    col = _color(color)
    for x, y, z in X:
        s = SpherePrimitive(color=col)
        s.pose.position.x, s.pose.position.y, s.pose.position.z = float(x), float(y), float(z)
        s.pose.orientation.w = 1.0
        s.size.x = s.size.y = s.size.z = float(diameter)
        ent.spheres.append(s)
    return SceneUpdate(entities=[ent])


def scene_polyline(
    frame_id: str,
    points,
    t_ns: int,
    *,
    thickness: float = 0.02,
    color=(0.2, 0.4, 0.9, 1.0),
    entity_id: str = "polyline",
) -> SceneUpdate:
    """``foxglove.SceneUpdate`` with a line strip through 3-D points (m, in ``frame_id``) and a
    sphere at each vertex: e.g. a stick figure of an arm through its link origins."""
    update = scene_points(frame_id, points, t_ns, diameter=1.5 * thickness, color=color,
                          entity_id=entity_id)
    line = LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=float(thickness),
                         scale_invariant=False, color=_color(color))
    line.pose.orientation.w = 1.0
    for x, y, z in np.asarray(points, dtype=float).reshape(-1, 3):
        line.points.append(Point3(x=float(x), y=float(y), z=float(z)))
    update.entities[0].lines.append(line)
    return update


# --------------------------------------------------------------------------------------------
# readers: foxglove protobuf -> numpy


def image_to_array(msg) -> np.ndarray:
    """Numpy image of a ``foxglove.RawImage`` (mono8/8UC1, rgb8/bgr8/8UC3, mono16/16UC1).

    Returns
    -------
    ndarray, shape (H, W) or (H, W, 3)
        A copy (writable); ``bgr8`` is returned as stored (BGR order).
    """
    enc = msg.encoding
    if enc in ("mono8", "8UC1"):
        dtype, ch = np.uint8, 1
    elif enc in ("rgb8", "bgr8", "8UC3"):
        dtype, ch = np.uint8, 3
    elif enc in ("mono16", "16UC1"):
        dtype, ch = np.dtype("<u2"), 1
    else:
        raise ValueError(f"unsupported RawImage encoding {enc!r}")
    itemsize = np.dtype(dtype).itemsize
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if msg.step < msg.width * ch * itemsize or len(buf) < msg.step * msg.height:
        raise ValueError("RawImage data is shorter than height * step")
    rows = buf[: msg.step * msg.height].reshape(msg.height, msg.step)
    rows = rows[:, : msg.width * ch * itemsize]
    img = np.ascontiguousarray(rows).view(dtype).reshape(msg.height, msg.width, ch)
    img = img.astype(np.uint16) if itemsize == 2 else img.copy()
    return img[:, :, 0] if ch == 1 else img


def calibration_to_K(msg) -> np.ndarray:
    """Intrinsics ``K`` (3, 3) of a ``foxglove.CameraCalibration``."""
    return np.array(msg.K, dtype=float).reshape(3, 3)


def transform_to_matrix(msg) -> np.ndarray:
    """``parent_T_child`` (4, 4) of a ``foxglove.FrameTransform``."""
    T = np.eye(4)
    r = msg.rotation
    T[:3, :3] = matrix_from_quaternion([r.x, r.y, r.z, r.w])
    T[:3, 3] = [msg.translation.x, msg.translation.y, msg.translation.z]
    return T


def transforms_to_dict(msg) -> dict[tuple[str, str], np.ndarray]:
    """``{(parent, child): parent_T_child}`` of a ``foxglove.FrameTransforms``."""
    return {
        (tf.parent_frame_id, tf.child_frame_id): transform_to_matrix(tf) for tf in msg.transforms
    }


def annotation_points(msg, offset_px: float = FOXGLOVE_PIXEL_OFFSET) -> np.ndarray:
    """Pixels (N, 2), project convention, of the first points annotation of an ImageAnnotations."""
    if not msg.points:
        return np.zeros((0, 2))
    pts = msg.points[0].points
    return np.array([[p.x, p.y] for p in pts], dtype=float).reshape(-1, 2) - offset_px


def scene_points_array(msg) -> np.ndarray:
    """Sphere centres (N, 3) of the first entity of a ``foxglove.SceneUpdate``."""
    if not msg.entities:
        return np.zeros((0, 3))
    s = msg.entities[0].spheres
    return np.array(
        [[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in s], dtype=float
    ).reshape(-1, 3)
