"""Typed JSON records of the logs and the JSON Schemas generated from them.

Each JSON channel's message is one record class below (a dataclass); the writer serializes
the instances (:func:`payload`) and registers the schema generated from the same class
(:func:`json_schema`), so a field added to a class appears in its channel's schema, with its
unit and description, and a field the writer emits that the schema lacks cannot exist.

Encoding rules (format version 2), chosen so that Foxglove's JSON Schema parser (which
accepts one ``type`` per field, objects with ``properties``, and arrays of numbers, strings,
booleans or objects, but no arrays of arrays, no ``null`` and no unions) reads every schema:

* an optional field that is ``None`` is **omitted**, never written as ``null``;
* an array of more than one dimension is written **flat, row-major**; its shape is in the
  schema's description and in ``x-shape`` (``"N"`` for the number of points), and
  :func:`unflatten` restores it;
* a non-finite float (NaN, inf) is written as ``null`` (JSON has no NaN); the schemas say
  ``number``, so such a message does not validate: none of the shipped scenarios produce one.

Dict-valued fields with free keys (arm link transforms, method diagnostics of a future
controller) are ``object`` with ``additionalProperties``, which Foxglove does not descend
into.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

JSON_SCHEMA_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_NUMBER = {"number": "number", "integer": "integer", "boolean": "boolean", "string": "string"}


def quantity(description: str, unit: str = "", *, shape: tuple | None = None,
             items: str = "number", optional: bool = False, values: dict | None = None):
    """A record field with its schema facts.

    Parameters
    ----------
    description : str
    unit : str
        SI unit (``m``, ``rad``, ``px``, ``m/s``, ...), ``""`` for dimensionless values.
    shape : tuple, optional
        Array shape; ``"N"`` stands for the number of points. Arrays of more than one
        dimension are written flat, row-major.
    items : {"number", "integer", "boolean", "string", "object"}
        Element type of an array.
    optional : bool
        Default ``None``, omitted from the message when ``None``.
    values : dict, optional
        Schema of the values of a free-keyed ``dict`` field (``additionalProperties``).
    """
    md = {"description": description, "unit": unit, "shape": shape, "items": items,
          "values": values}
    return field(default=None, metadata=md) if optional else field(metadata=md)


# --------------------------------------------------------------------------------------------
# records of a run log (/servo/frame is one ServoFrame per frame)


@dataclass(slots=True)
class Features:
    """The measured image points of the frame (the controller's input)."""

    uv: np.ndarray = quantity("measured pixel coordinates (u, v) of each point, OpenCV "
                              "convention (centre of the top-left pixel at 0)", "px",
                              shape=("N", 2))
    m: np.ndarray = quantity("normalised image coordinates K^-1 (u, v, 1) of each point", "",
                             shape=("N", 3))
    Z: np.ndarray = quantity("true depth of each point in the current camera frame", "m",
                             shape=("N",))
    visible: np.ndarray = quantity("partial visibility: the point was measured this frame "
                                   "(uv and m of the others are written as 0)", shape=("N",),
                                   items="boolean", optional=True)
    weights: np.ndarray = quantity("partial visibility: the point's weight in the control "
                                   "law, 0 (dropped) to 1", shape=("N",), optional=True)


@dataclass(slots=True)
class TensorEstimate:
    """The trifocal tensor estimated from the frame (section 4)."""

    T_bar: np.ndarray = quantity("normalised tensor T̄ of eq. (25), T_bar[j][k, l]", "",
                                 shape=(3, 3, 3), optional=True)
    T_bar_col: np.ndarray = quantity("the column T̄_(1l) forming e_T, eq. (31)", "",
                                     shape=(3,), optional=True)
    Q_cols: np.ndarray = quantity("the two Q̄ columns forming e_Q, eq. (31)", "", shape=(6,),
                                  optional=True)
    conditioning: float = quantity("s2/s1 of the tensor estimate (degeneracy monitor)", "",
                                   optional=True)
    rms_reprojection: float = quantity("reprojection rms of the design estimator",
                                       "normalised image units", optional=True)
    degenerate: bool = quantity("the monitor judged this frame degenerate", optional=True)
    n_points: int = quantity("points used by the estimate", "", optional=True)


@dataclass(slots=True)
class Errors:
    """The method's error and the true pose and image errors of the frame."""

    error: float = quantity("norm of the method's error vector (the stop rule's value)", "")
    translation_error_m: float = quantity("true distance of the camera to the desired pose",
                                          "m")
    rotation_error_rad: float = quantity("true rotation angle from the camera to the desired "
                                         "pose", "rad")
    feature_error_px: float = quantity("mean noise-free pixel distance of the points to their "
                                       "desired positions", "px")
    e_T: np.ndarray = quantity("tensor feature error e_T, eq. (32)", "", shape=(3,),
                               optional=True)
    e_Q: np.ndarray = quantity("tensor feature error e_Q, eq. (33)", "", shape=(6,),
                               optional=True)


@dataclass(slots=True)
class Twist:
    """The commanded camera twist, camera frame."""

    v: np.ndarray = quantity("linear velocity (vx, vy, vz)", "m/s", shape=(3,))
    w: np.ndarray = quantity("angular velocity (wx, wy, wz)", "rad/s", shape=(3,))


@dataclass(slots=True)
class Adaptive:
    """The adaptive depth estimate of the proposed method."""

    d_star_hat: float = quantity("d̂*, estimate of the reference depth d*, eq. (36)", "m")


@dataclass(slots=True)
class Lyapunov:
    """The Lyapunov function of the proposed method, evaluated with the true d*."""

    V: float = quantity("V of eq. (39)", "")
    d_star_true: float = quantity("true reference depth d*", "m")


@dataclass(slots=True)
class ControlDiag:
    """Other diagnostics of the method (which fields depends on the method)."""

    e: np.ndarray = quantity("the method's error vector", "", shape=("n",), optional=True)
    H: np.ndarray = quantity("homography estimate (homography, 2.5d)", "", shape=(3, 3),
                             optional=True)
    e_v: np.ndarray = quantity("translational error (homography)", "", shape=(3,),
                               optional=True)
    e_w: np.ndarray = quantity("rotational error (homography)", "", shape=(3,), optional=True)
    c_R_d: np.ndarray = quantity("estimated rotation from desired to current camera", "",
                                 shape=(3, 3), optional=True)
    c_t_d: np.ndarray = quantity("estimated desired camera position in the current camera",
                                 "m", shape=(3,), optional=True)
    c_R_s: np.ndarray = quantity("estimated rotation from the reference view F* (tensor-pose)",
                                 "", shape=(3, 3), optional=True)
    c_t_s_over_d: np.ndarray = quantity("estimated F* position over d* (tensor-pose)", "",
                                        shape=(3,), optional=True)
    n_in_front: float = quantity("points in front of both cameras (tensor-pose)", "",
                                 optional=True)
    cond_L: float = quantity("condition number of the interaction matrix (ibvs)", "",
                             optional=True)
    rho: float = quantity("depth ratio (2.5d)", "", optional=True)
    n: np.ndarray = quantity("plane normal, desired camera frame (2.5d)", "", shape=(3,),
                             optional=True)
    t_over_d: np.ndarray = quantity("translation over plane distance (2.5d)", "", shape=(3,),
                                    optional=True)
    theta_u: np.ndarray = quantity("θu of the rotation from the desired to the current view, "
                                   "read off Q̄ (proposed, rotation_feature: geodesic)", "rad",
                                   shape=(3,), optional=True)


@dataclass(slots=True)
class Pose:
    """The true camera pose."""

    w_T_c: np.ndarray = quantity("true camera pose w_T_c (maps camera to world coordinates); "
                                 "translation in m", "", shape=(4, 4))


@dataclass(slots=True)
class JointStates:
    """The state of the arm (``plant.type: arm``), from ``tfvs_cli.sim.arm.ArmPlant.state``."""

    t: float = quantity("simulation time of the arm", "s")
    joint_names: list = quantity("joint names", shape=(6,), items="string")
    q: np.ndarray = quantity("joint positions", "rad", shape=(6,))
    dq: np.ndarray = quantity("joint velocities", "rad/s", shape=(6,))
    dq_cmd: np.ndarray = quantity("commanded joint velocities after DLS and clamp", "rad/s",
                                  shape=(6,))
    effort: np.ndarray = quantity("servo torques of the last physics step", "N·m", shape=(6,))
    at_lower_limit: list = quantity("joint at its lower limit", shape=(6,), items="boolean")
    at_upper_limit: list = quantity("joint at its upper limit", shape=(6,), items="boolean")
    effort_saturated: list = quantity("joint torque saturated", shape=(6,), items="boolean")
    velocity_scale: float = quantity("joint speed scale (< 1 when the speed clamp acted)", "")
    damping: float = quantity("damping of the last damped least squares", "")
    limit_event_count: int = quantity("limit events since reset", "")
    limit_events: list = quantity("limit events of the last step", shape=("n",),
                                  items="object")
    w_T_c: np.ndarray = quantity("camera pose from the arm's kinematics; translation in m", "",
                                 shape=(4, 4))
    link_transforms: dict = quantity(
        "w_T_link of every link (row-major 4 x 4 as nested lists; translation in m)", "",
        values={"type": "array", "items": {"type": "array", "items": {"type": "number"}}})
    s_min: float = quantity("smallest singular value of the camera Jacobian, last DLS", "",
                            optional=True)


@dataclass(slots=True)
class ServoFrame:
    """One servo frame: everything the JSON channels of format version 1 spread over
    ``/servo/features``, ``/servo/tensor``, ``/servo/errors``, ``/servo/twist``,
    ``/servo/adaptive``, ``/servo/lyapunov``, ``/servo/diag``, ``/truth/pose`` and
    ``/robot/joint_states`` (see :data:`tfvs_cli.logs.topics.FRAME_PARTS`)."""

    k: int = quantity("frame index (log time = k * dt)", "")
    features: Features = quantity("the measured points")
    errors: Errors = quantity("errors of the frame")
    twist: Twist = quantity("the commanded camera twist")
    truth: Pose = quantity("the true camera pose")
    tensor: TensorEstimate = quantity("the tensor estimate (tensor methods)", optional=True)
    adaptive: Adaptive = quantity("d̂* (proposed method)", optional=True)
    lyapunov: Lyapunov = quantity("V (proposed method)", optional=True)
    diag: ControlDiag = quantity("other diagnostics of the method", optional=True)
    joints: JointStates = quantity("arm state (arm plant)", optional=True)


# --------------------------------------------------------------------------------------------
# constant and end-of-run records


@dataclass(slots=True)
class ScenePoints:
    """The target's points in the world frame."""

    X_w: np.ndarray = quantity("target points X_w, world frame", "m", shape=("N", 3))


@dataclass(slots=True)
class FinalFeatureError:
    """The paper's final errors e_T, e_R, e_I of section 6.2.1, noise-free (named err_* here:
    ``e_T`` is the tensor feature of eq. (32) in the frame records)."""

    err_T: float = quantity("final translation error (the paper's e_T, section 6.2.1)", "m")
    err_R: float = quantity("final rotation error (the paper's e_R)", "rad")
    err_I: float = quantity("final mean image error (the paper's e_I)",
                            "normalised image units")


@dataclass(slots=True)
class Summary:
    """The run summary (``tfvs_cli.pipeline.servo.run_servo``), the run log's last message."""

    converged: bool = quantity("the run converged")
    status: str = quantity("run outcome (tfvs_cli.errors.STATUSES)", items="string")
    message: str = quantity("why the run ended", items="string")
    method: str = quantity("controller name", items="string")
    plant: str = quantity("plant type", items="string")
    camera_mode: str = quantity("camera mode", items="string")
    iterations: int = quantity("frames whose command was computed", "")
    time_s: float = quantity("simulated duration", "s")
    final_translation_error_m: float = quantity("final distance to the desired pose", "m")
    final_rotation_error_rad: float = quantity("final rotation angle to the desired pose",
                                               "rad")
    final_feature_error: FinalFeatureError = quantity("err_T, err_R, err_I: the paper's e_T, "
                                                      "e_R, e_I of section 6.2.1")
    final_feature_error_px: float = quantity("final mean pixel error, noise-free", "px")
    path_length_m: float = quantity("camera path length", "m")
    min_border_distance_px: float = quantity("closest approach of a point to the image border",
                                             "px")
    seed: int = quantity("scenario seed", "")
    config_hash: str = quantity("SHA-256 of the resolved configuration", items="string")
    wall_s: float = quantity("wall-clock duration of the loop", "s")
    log_path: str = quantity("this log's path when written", items="string", optional=True)


@dataclass(slots=True)
class DatasetView:
    """One taught view of a dataset (desired or initial)."""

    view: str = quantity("'desired' or 'initial'", items="string")
    uv: np.ndarray = quantity("taught (noisy) pixels", "px", shape=("N", 2))
    uv_true: np.ndarray = quantity("noise-free pixels", "px", shape=("N", 2))
    Z: np.ndarray = quantity("true depths", "m", shape=("N",))
    w_T_c: np.ndarray = quantity("true camera pose; translation in m", "", shape=(4, 4))
    joints: dict = quantity("arm state at the view (arm plant)", optional=True,
                            values=True)


def schema_name(cls) -> str:
    """Schema name of a record class: ``tfvs.<ClassName>``, except where format version 1
    used another name for the same content (``tfvs.TrifocalTensor``)."""
    return _NAMES.get(cls, f"tfvs.{cls.__name__}")


_NAMES = {TensorEstimate: "tfvs.TrifocalTensor"}


# --------------------------------------------------------------------------------------------
# serialization


_PLANS: dict[type, list[tuple[str, int]]] = {}
_PLAIN, _FLAT, _RECORD = 0, 1, 2


def _plan(cls) -> list[tuple[str, int]]:
    plan = _PLANS.get(cls)
    if plan is None:
        hints = typing.get_type_hints(cls)
        plan = []
        for f in dataclasses.fields(cls):
            shape = f.metadata.get("shape")
            if dataclasses.is_dataclass(hints[f.name]):
                plan.append((f.name, _RECORD))
            elif shape is not None and len(shape) > 1:
                plan.append((f.name, _FLAT))
            else:
                plan.append((f.name, _PLAIN))
        _PLANS[cls] = plan
    return plan


def payload(record) -> dict:
    """The JSON object of a record: ``None`` fields omitted, arrays of ndim > 1 flattened
    row-major, nested records converted; numpy arrays and scalars are left for orjson."""
    out = {}
    for name, mode in _PLANS.get(type(record)) or _plan(type(record)):
        v = getattr(record, name)
        if v is None:
            continue
        if mode == _FLAT:  # reshape: np.ravel's wrapper costs more than the view
            v = v.reshape(-1) if type(v) is np.ndarray else np.ravel(v)
        elif mode == _RECORD:
            v = payload(v)
        out[name] = v
    return out


def from_mapping(cls, data):
    """A record of ``cls`` from a dict (its keys checked against the fields).

    Raises
    ------
    TypeError
        A key that ``cls`` has no field for, naming it and where to declare it.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise TypeError(f"{schema_name(cls)} has no field {', '.join(unknown)}: declare it in "
                        f"tfvs_cli/logs/records.py ({cls.__name__})")
    data = dict(data)
    for name, nested, _ in _shapes(cls):
        if nested is not None and isinstance(data.get(name), Mapping):
            data[name] = from_mapping(nested, data[name])
    return cls(**data)


_SHAPES: dict[type, list[tuple[str, type | None, tuple | None]]] = {}


def _shapes(cls) -> list[tuple[str, type | None, tuple | None]]:
    """``(name, nested record class or None, shape to restore or None)`` of each field."""
    out = _SHAPES.get(cls)
    if out is None:
        hints = typing.get_type_hints(cls)
        out = []
        for f in dataclasses.fields(cls):
            tp, shape = hints[f.name], f.metadata.get("shape")
            nested = tp if dataclasses.is_dataclass(tp) else None
            dims = (tuple(-1 if isinstance(d, str) else d for d in shape)
                    if shape is not None and len(shape) > 1 else None)
            if nested is not None or dims is not None:
                out.append((f.name, nested, dims))
        _SHAPES[cls] = out
    return out


def unflatten(cls, message: dict) -> dict:
    """A decoded message of ``cls`` with its flattened arrays restored to nested lists (the
    values themselves untouched, ``null`` included)."""
    out = dict(message)
    for name, nested, dims in _shapes(cls):
        v = out.get(name)
        if v is None:
            continue
        if nested is not None:
            if isinstance(v, dict):
                out[name] = unflatten(nested, v)
        elif isinstance(v, list):
            try:
                out[name] = np.array(v, dtype=object).reshape(dims).tolist()
            except ValueError:  # malformed: left as read, for the caller's shape check
                pass
    return out


def part_classes() -> dict[str, type]:
    """The record class of each field of :class:`ServoFrame` that is itself a record."""
    hints = typing.get_type_hints(ServoFrame)
    return {f.name: hints[f.name] for f in dataclasses.fields(ServoFrame)
            if dataclasses.is_dataclass(hints[f.name])}


# --------------------------------------------------------------------------------------------
# schemas


def _describe(md) -> str:
    text = md.get("description", "")
    shape = md.get("shape")
    if shape is not None and len(shape) > 1:
        text += f"; shape ({', '.join(map(str, shape))}), flattened row-major"
    unit = md.get("unit", "")
    return f"{text} [{unit}]" if unit else text


def _field_schema(tp, md) -> dict:
    desc = _describe(md)
    if dataclasses.is_dataclass(tp):
        return {**_object_schema(tp), "description": desc}
    shape = md.get("shape")
    if shape is not None:
        items = md.get("items", "number")
        item = ({"type": "object", "properties": {}, "additionalProperties": True}
                if items == "object" else {"type": _NUMBER[items]})
        s = {"type": "array", "description": desc, "items": item, "x-shape": list(shape)}
        if all(isinstance(d, int) for d in shape):
            s["minItems"] = s["maxItems"] = int(np.prod(shape))
        return s
    if md.get("values") is not None:
        return {"type": "object", "description": desc, "properties": {},
                "additionalProperties": md["values"]}
    if tp is bool:
        return {"type": "boolean", "description": desc}
    if tp is int:
        return {"type": "integer", "description": desc}
    if tp is str:
        return {"type": "string", "description": desc}
    return {"type": "number", "description": desc}


def _object_schema(cls) -> dict:
    hints = typing.get_type_hints(cls)
    props, required = {}, []
    for f in dataclasses.fields(cls):
        props[f.name] = _field_schema(hints[f.name], f.metadata)
        if f.default is dataclasses.MISSING:
            required.append(f.name)
    return {"type": "object", "properties": props, "required": required,
            "additionalProperties": False}


def json_schema(cls) -> dict:
    """The JSON Schema (draft 2020-12, Foxglove-readable) of a record class."""
    doc = " ".join((cls.__doc__ or "").split())
    return {"$schema": JSON_SCHEMA_DRAFT, "title": schema_name(cls), "description": doc,
            **_object_schema(cls)}


def model_schema(title: str, model_cls, description: str) -> dict:
    """A Foxglove-readable JSON Schema of a pydantic model's dump (e.g. the scenario config).

    Nested models become nested objects; fields of one plain type (str, int, float, bool, a
    literal of strings) are typed; the others (optional, unions, lists, dicts) are listed in
    ``patternProperties``, which validators apply and Foxglove skips.
    """
    return {"$schema": JSON_SCHEMA_DRAFT, "title": title, "description": description,
            **_model_object(model_cls)}


_PLAIN_TYPES = {str: "string", int: "integer", float: "number", bool: "boolean"}


def _model_object(model_cls) -> dict:
    props, loose = {}, []
    for attr, f in model_cls.model_fields.items():
        name = f.serialization_alias or f.alias or attr  # the key of the dump
        tp, desc = f.annotation, f.description or f"{model_cls.__name__}.{attr}"
        if hasattr(tp, "model_fields"):
            props[name] = {**_model_object(tp), "description": desc}
        elif tp in _PLAIN_TYPES:
            props[name] = {"type": _PLAIN_TYPES[tp], "description": desc}
        elif (typing.get_origin(tp) is typing.Literal
              and all(isinstance(a, str) for a in typing.get_args(tp))):
            props[name] = {"type": "string", "enum": list(typing.get_args(tp)),
                           "description": desc}
        else:
            loose.append(name)
    out = {"type": "object", "properties": props, "additionalProperties": False}
    if loose:
        out["patternProperties"] = {"^(" + "|".join(_regex_literal(n) for n in loose) + ")$": {
            "description": "optional or union-typed: any JSON value"}}
    return out


def _regex_literal(text: str) -> str:
    """``text`` as a regex valid in both Python and ECMA-262 unicode mode (JSON Schema's
    dialect), which rejects needless escapes such as ``\\-``: only metacharacters are escaped."""
    return re.sub(r"([.^$*+?()\[\]{}|\\/])", r"\\\1", text)
