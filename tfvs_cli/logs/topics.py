"""Log conventions: file profile and version, topic, JSON schema and frame names.

Conventions
-----------
* One MCAP file per episode, header profile ``"tfvs"``, and a metadata record ``"tfvs"`` with
  ``{"format_version": "2", "kind": "dataset" | "run"}``.
* Format version 2 writes the JSON state of a servo frame as **one** message on
  :data:`Topic.FRAME` (a :class:`tfvs_cli.logs.records.ServoFrame`), where version 1 wrote
  nine small messages (``/servo/features``, ``/servo/twist``, ...). The reader still serves
  those nine topics, from either version: on a version-2 log they are views of the frame
  record (:data:`FRAME_PARTS`), with their arrays in version 1's nested shape.
* Well-known Foxglove schemas are written as **protobuf** (``message_encoding="protobuf"``,
  schema name = the protobuf full name, e.g. ``foxglove.RawImage``; builders and readers in
  :mod:`tfvs_cli.logs.foxglove`); everything else is JSON (``message_encoding="json"``, schema
  encoding ``jsonschema``, schema name ``tfvs.<Thing>``; codec in :mod:`tfvs_cli.logs.codec`).
* Every message's ``log_time`` (and ``publish_time``) is the simulation time in integer
  nanoseconds; protobuf ``timestamp`` fields carry the same value.
* Transforms follow the project's ``a_T_b`` naming: ``parent_T_child`` maps child coordinates
  to parent coordinates, which is exactly Foxglove's "pose of the child frame in the parent
  frame".
* Pixels ``uv`` use the project's (OpenCV) convention, the centre of the top-left pixel is
  ``(0, 0)``; Foxglove's image annotations put ``(0, 0)`` at the top-left *corner*, so the
  annotation builders add :data:`tfvs_cli.logs.foxglove.FOXGLOVE_PIXEL_OFFSET` and
  :func:`tfvs_cli.logs.foxglove.annotation_points` removes it.

The topic and schema-name constants below are the suggested names for the other layers; the
writer accepts any topic.
"""

from __future__ import annotations

PROFILE = "tfvs"
"""MCAP header profile of every tfvs log."""

FORMAT_VERSION = 2
"""Newest log format version this package writes and reads (1 is still read)."""

TFVS_METADATA = "tfvs"
"""Name of the metadata record holding ``format_version`` and ``kind``."""

KINDS = ("dataset", "run")
"""Allowed values of the ``kind`` entry."""


class Topic:
    """Suggested topic names (a namespace of ``str`` constants)."""

    IMAGE = "/camera/image"  # foxglove.RawImage
    IMAGE_COMPRESSED = "/camera/image/compressed"  # foxglove.CompressedImage
    CALIBRATION = "/camera/calibration"  # foxglove.CameraCalibration
    POINTS = "/camera/points"  # foxglove.ImageAnnotations: tracked points
    DESIRED_POINTS_OVERLAY = "/camera/desired_points"  # foxglove.ImageAnnotations
    DESIRED_IMAGE = "/desired/image"  # foxglove.RawImage
    DESIRED_POINTS = "/desired/points"  # foxglove.ImageAnnotations
    INITIAL_IMAGE = "/initial/image"  # foxglove.RawImage
    INITIAL_POINTS = "/initial/points"  # foxglove.ImageAnnotations
    TF = "/tf"  # foxglove.FrameTransforms
    SCENE = "/scene"  # foxglove.SceneUpdate
    # JSON channels (exact values for replay; schema names in SchemaName)
    SCENE_POINTS = "/scene/points"
    FEATURES = "/servo/features"
    TENSOR = "/servo/tensor"
    ERRORS = "/servo/errors"
    TWIST = "/servo/twist"
    ADAPTIVE = "/servo/adaptive"
    LYAPUNOV = "/servo/lyapunov"
    JOINTS = "/robot/joint_states"
    TRUE_POSE = "/truth/pose"
    DIAG = "/servo/diag"
    SUMMARY = "/run/summary"
    CONFIG = "/run/config"
    FRAME = "/servo/frame"  # format version 2: the whole JSON state of one servo frame
    SKELETON = "/robot/skeleton"  # foxglove.SceneUpdate: the arm as a stick figure


FRAME_PARTS = {
    Topic.FEATURES: "features",
    Topic.TENSOR: "tensor",
    Topic.ERRORS: "errors",
    Topic.TWIST: "twist",
    Topic.ADAPTIVE: "adaptive",
    Topic.LYAPUNOV: "lyapunov",
    Topic.DIAG: "diag",
    Topic.TRUE_POSE: "truth",
    Topic.JOINTS: "joints",
}
"""Format version 1's per-frame JSON topics and the field of the version-2 frame record
(:data:`Topic.FRAME`) that holds each one's message. A view of ``/servo/features`` also
carries the frame index ``k``, as version 1's message did."""


class SchemaName:
    """JSON schema names (a namespace of ``str`` constants); the fields of each are those of
    its record class in :mod:`tfvs_cli.logs.records`."""

    FRAME = "tfvs.ServoFrame"  # one servo frame (format version 2)
    SCENE_POINTS = "tfvs.ScenePoints"
    FEATURES = "tfvs.Features"
    TENSOR = "tfvs.TrifocalTensor"
    ERRORS = "tfvs.Errors"
    TWIST = "tfvs.Twist"
    ADAPTIVE = "tfvs.Adaptive"
    LYAPUNOV = "tfvs.Lyapunov"
    JOINTS = "tfvs.JointStates"
    POSE = "tfvs.Pose"
    SUMMARY = "tfvs.Summary"


class Frame:
    """Suggested frame ids (a namespace of ``str`` constants)."""

    WORLD = "world"
    TARGET = "target"
    BASE = "base"
    FLANGE = "flange"
    CAMERA = "camera"
    DESIRED = "desired"
    INITIAL = "initial"
    STAR = "star"
