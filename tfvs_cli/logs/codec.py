"""Message and schema encoding: log times, numpy payloads to JSON, protobuf schema bytes.

* :func:`check_time_ns` validates a log time (integer nanoseconds, uint64 in MCAP).
* :func:`to_jsonable` / :func:`encode_json` turn payloads holding numpy arrays and scalars
  into compact JSON bytes whose floats read back bit-exact (orjson: shortest round-trip
  form); :func:`json_schema` is the permissive schema of a JSON channel written without a
  record class (the typed records and their schemas are in :mod:`tfvs_cli.logs.records`).
* :func:`file_descriptor_set` is the MCAP schema of a protobuf message class.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping

import numpy as np
import orjson
from google.protobuf.descriptor_pb2 import FileDescriptorSet

# --------------------------------------------------------------------------------------------
# time


def check_time_ns(t_ns) -> int:
    """Validate a log time: a non-negative integer number of nanoseconds (uint64 in MCAP)."""
    if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
        raise TypeError(f"time must be an integer number of nanoseconds, got {t_ns!r}")
    t_ns = int(t_ns)
    if not 0 <= t_ns < 2**64:
        raise ValueError(f"time must be in [0, 2**64) ns, got {t_ns}")
    return t_ns


# --------------------------------------------------------------------------------------------
# JSON


def to_jsonable(obj, *, nonfinite: str = "null"):
    """Convert a payload with numpy arrays/scalars to plain JSON types.

    Parameters
    ----------
    obj : object
        dicts (``str`` keys), lists, tuples, numpy arrays, numpy or Python scalars, ``str``,
        ``None``.
    nonfinite : {"null", "raise"}
        What to do with NaN and +-inf, which JSON cannot represent: ``"null"`` writes
        ``null`` (read back as ``None``), ``"raise"`` raises ``ValueError``.

    Returns
    -------
    object
        The same structure made of ``dict``, ``list``, ``float``, ``int``, ``bool``, ``str``
        and ``None``. Floats keep their exact value (float32 is widened exactly to float64).
    """
    if nonfinite not in ("null", "raise"):
        raise ValueError(f"nonfinite must be 'null' or 'raise', got {nonfinite!r}")
    return _jsonable(obj, nonfinite, "payload")


def _jsonable(obj, nonfinite: str, where: str):
    if obj is None or isinstance(obj, str | bool):
        return obj
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"{where}: cannot encode a numpy array of dtype {obj.dtype} as JSON")
        return _jsonable(obj.tolist(), nonfinite, where)
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"{where}: cannot encode numpy scalar of dtype {obj.dtype} as JSON")
        return _jsonable(obj.item(), nonfinite, where)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        if math.isfinite(obj):
            return float(obj)
        if nonfinite == "raise":
            raise ValueError(f"{where}: non-finite value {obj} cannot be written as JSON")
        return None
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"{where}: JSON object keys must be str, got {k!r}")
            out[k] = _jsonable(v, nonfinite, f"{where}.{k}")
        return out
    if isinstance(obj, list | tuple):
        return [_jsonable(v, nonfinite, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise TypeError(f"{where}: cannot encode {type(obj).__name__} as JSON")


_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def _orjson_default(obj):
    """What orjson does not encode natively: non-contiguous arrays, other numpy scalars."""
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "biuf":
        return obj.tolist()
    if isinstance(obj, np.generic) and obj.dtype.kind in "biuf":
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


def encode_json(payload, *, nonfinite: str = "null") -> bytes:
    """UTF-8 JSON bytes of a payload object (see :func:`to_jsonable`).

    Floats are written in their shortest round-trip form (orjson), so they read back
    bit-exact; NaN and inf become ``null`` (``nonfinite="null"``) or raise ``ValueError``.
    ``payload`` is a dict, or a record of :mod:`tfvs_cli.logs.records` already turned into
    one by :func:`tfvs_cli.logs.records.payload`.
    """
    if not isinstance(payload, Mapping):
        raise TypeError(f"a JSON message must be a dict, got {type(payload).__name__}")
    if nonfinite == "raise":
        payload = to_jsonable(payload, nonfinite="raise")
    elif nonfinite != "null":
        raise ValueError(f"nonfinite must be 'null' or 'raise', got {nonfinite!r}")
    try:
        return orjson.dumps(payload, default=_orjson_default, option=_ORJSON_OPTIONS)
    except orjson.JSONEncodeError as exc:  # a TypeError: keep the message, drop the chain
        raise TypeError(f"payload: {exc}") from None


def json_schema(schema_name: str) -> bytes:
    """A permissive JSON schema (any object) titled ``schema_name``."""
    return json.dumps(
        {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": schema_name,
            "type": "object",
        }
    ).encode()


# --------------------------------------------------------------------------------------------
# protobuf schemas


def file_descriptor_set(message_class) -> bytes:
    """Serialized ``FileDescriptorSet`` of a protobuf class and its dependencies (MCAP schema)."""
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd):
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    seen.add(message_class.DESCRIPTOR.file.name)
    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()
