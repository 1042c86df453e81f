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
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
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
    x, y, z, w = quaternion_from_matrix(T[:3, :3])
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
