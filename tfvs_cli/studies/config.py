"""Scenario configuration: schema, defaults and validation.

A scenario YAML names the scene, the camera, the desired pose, the initial error (as the
paper's Table 1), the plant, the measurement noise, the reference-view design, the
controller and the stop rule. Every key is checked: an unknown key, a wrong type or an
out-of-range value raises :class:`ConfigError` naming the file and the dotted key.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """Invalid configuration; the message names the file and the key."""


@dataclass(frozen=True)
class Field:
    """One leaf of the schema: a type check, a default and an optional range/choice check."""

    kind: str  # "float", "int", "bool", "str", "vec3", "points", "floatlist", "dict", "any"
    default: Any = None
    lo: float | None = None
    hi: float | None = None
    choices: tuple | None = None
    nullable: bool = False


def _vec3(**kw):
    return Field("vec3", **kw)


# Nine non-coplanar dots, 0.15 m apart, with +-0.25 m depth relief (a stepped target). The
# relief matters: measured at 1 px noise, the rms of e_T at the goal is 0.76 for this grid
# with +-0.15 m relief at 1.8 m, 0.14 with +-0.25 m at 1.1 m (DESIGN.md §4.4-4.5). With this
# target, a 1.1 m standoff and f = 500 px, all nine dots stay in view along the noise-free
# paths of the three Table 1 cases (per-case desired offsets in configs/scenarios), and no two
# dots come closer than 34 px in the image (the heights are a permutation chosen for that).
DEFAULT_POINTS = [
    [-0.15, -0.15, -0.13], [0.0, -0.15, 0.20], [0.15, -0.15, -0.17],
    [-0.15, 0.0, 0.13], [0.0, 0.0, -0.05], [0.15, 0.0, 0.00],
    [-0.15, 0.15, 0.08], [0.0, 0.15, -0.25], [0.15, 0.15, 0.25],
]

#: Named configurations: dotted scenario keys a ``preset`` sets unless the file sets them.
#: ``recommended``: the proposed method's best measured configuration under image noise
#: (``reports/estimators``, ``reports/noise_realistic``): the 12-unknown tensor estimate
#: refined by Gauss-Newton, 30 averaged frames per taught view, and ^dR_i, ^dt_i refined on
#: the Sampson error. The features (31) and the law (35)-(36) are the paper's.
PRESETS: dict[str, dict[str, Any]] = {
    "recommended": {
        "controller.params.proposed.estimator": "design-gn",
        "measurement.teach_frames": 30,
        "reference.refine_pose": True,
    },
}

SCHEMA: dict[str, Any] = {
    "name": Field("str", "scenario"),
    # a name of PRESETS; the preset's keys apply where the file does not set them
    "preset": Field("str", None, choices=tuple(PRESETS), nullable=True),
    "description": Field("str", ""),
    "seed": Field("int", 0, lo=0),
    "scene": {
        "type": Field("str", "dots", choices=("dots", "textured")),
        "points": Field("points", DEFAULT_POINTS),
        "dot_radius_m": Field("float", 0.01, lo=1e-4, hi=0.2),
        "texture_features": Field("int", 40, lo=8, hi=500),
    },
    "camera": {
        "width": Field("int", 640, lo=16, hi=8192),
        "height": Field("int", 480, lo=16, hi=8192),
        "fx": Field("float", 500.0, lo=1.0),
        "fy": Field("float", 500.0, lo=1.0),
        "cx": Field("float", 320.0, lo=0.0),
        "cy": Field("float", 240.0, lo=0.0),
        "rate_hz": Field("float", 30.0, lo=1.0, hi=1000.0),
        "mode": Field("str", "points", choices=("points", "image")),
        "blur_sigma_px": Field("float", 0.0, lo=0.0, hi=10.0),
        "sensor_noise_std": Field("float", 0.0, lo=0.0, hi=50.0),
    },
    "desired": {
        # pose of the desired camera F_d in the target frame: position, and theta-u (deg)
        "position_m": _vec3(default=[0.0, 0.0, -1.1]),
        "rotation_deg": _vec3(default=[0.0, 0.0, 0.0]),
    },
    "initial_error": {
        # pose of F_i in F_d (paper's Table 1): ^dt_i, and the theta-u vector of ^dR_i
        "translation_m": _vec3(default=[-0.57, 0.53, 0.30]),
        "rotation_deg": _vec3(default=[31.0, 24.0, 27.0]),
    },
    "plant": {
        "type": Field("str", "free", choices=("free", "arm")),
        "physics_rate_hz": Field("float", 1000.0, lo=30.0, hi=20000.0),
        "gravity": Field("bool", True),
    },
    "measurement": {
        "pixel_noise_std": Field("float", 0.0, lo=0.0, hi=20.0),
        # noise on the taught desired view m_d (points mode): null = pixel_noise_std (a real
        # teach-by-showing), 0 = the exact desired image, as ViSP's simulations compute s*
        # from the desired pose (the protocol of the paper's Table 2)
        "desired_noise_std": Field("float", None, lo=0.0, hi=20.0, nullable=True),
        "min_border_px": Field("float", 0.0, lo=0.0, hi=200.0),
        # frames averaged per taught view (desired, initial); the paper uses one
        "teach_frames": Field("int", 1, lo=1, hi=1000),
        # intrinsics the controller believes (coarse-K studies); null = the true ones
        "K_used": Field("floatlist", None, nullable=True),
    },
    "reference": {
        "d_R_s_rotation_deg": _vec3(default=None, nullable=True),  # null = ^dR_i
        "t_scale": Field("float", -0.5, lo=-100.0, hi=100.0),
        "d_t_s": _vec3(default=None, nullable=True),  # null = t_scale * ^dt_i
        "real_points": Field("bool", False),
        "pure_rotation_threshold_rad": Field("float", 2e-3, lo=0.0, hi=1.0),
        # refine ^dR_i, ^dt_i by Levenberg-Marquardt on the Sampson error (not in the paper)
        "refine_pose": Field("bool", False),
    },
    "controller": {
        "method": Field("str", "proposed"),
        "params": Field("dict", {}),
    },
    "stop": {
        "max_iterations": Field("int", 1500, lo=1, hi=1_000_000),
        "error_tol": Field("float", 1e-9, lo=0.0),
        # stop when the error has not fallen by 1 % for this many frames (0: never); used in
        # the image modes, whose error levels off at the measurement's resolution
        "stall_frames": Field("int", 0, lo=0, hi=1_000_000),
        "success_translation_m": Field("float", 0.01, lo=0.0),
        "success_rotation_deg": Field("float", 1.0, lo=0.0),
    },
    "log": {
        "flush_interval_s": Field("float", 0.5, lo=0.01, hi=60.0),
        "images": Field("bool", True),
    },
}


def _fail(source: str, key: str, msg: str):
    raise ConfigError(f"{source}: {key}: {msg}")


def _check_leaf(f: Field, value, source: str, key: str):
    if value is None:
        if f.nullable:
            return None
        _fail(source, key, "must not be null")
    k = f.kind
    if k == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            _fail(source, key, f"expected a number, got {value!r}")
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            _fail(source, key, "must be finite")
    elif k == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(source, key, f"expected an integer, got {value!r}")
    elif k == "bool":
        if not isinstance(value, bool):
            _fail(source, key, f"expected true or false, got {value!r}")
    elif k == "str":
        if not isinstance(value, str):
            _fail(source, key, f"expected a string, got {value!r}")
    elif k in ("vec3", "floatlist"):
        if not isinstance(value, list) or not all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in value
        ):
            _fail(source, key, f"expected a list of numbers, got {value!r}")
        if k == "vec3" and len(value) != 3:
            _fail(source, key, f"expected 3 numbers, got {len(value)}")
        value = [float(x) for x in value]
        if any(x != x or abs(x) == float("inf") for x in value):
            _fail(source, key, "must be finite")
    elif k == "points":
        ok = isinstance(value, list) and all(
            isinstance(p, list) and len(p) == 3
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in p)
            for p in value
        )
        if not ok:
            _fail(source, key, "expected a list of [x, y, z] points (m)")
        if len(value) < 8:
            _fail(source, key, f"at least 8 points are needed, got {len(value)}")
        value = [[float(x) for x in p] for p in value]
    elif k == "dict":
        if not isinstance(value, dict):
            _fail(source, key, f"expected a mapping, got {value!r}")
    if f.choices is not None and value not in f.choices:
        _fail(source, key, f"must be one of {', '.join(map(str, f.choices))}, got {value!r}")
    if f.lo is not None and k in ("float", "int") and value < f.lo:
        _fail(source, key, f"must be >= {f.lo}, got {value}")
    if f.hi is not None and k in ("float", "int") and value > f.hi:
        _fail(source, key, f"must be <= {f.hi}, got {value}")
    return value


def _resolve(schema: dict, data, source: str, prefix: str) -> dict:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        _fail(source, prefix or "<top>", f"expected a mapping, got {data!r}")
    for key in data:
        if key not in schema:
            _fail(source, f"{prefix}{key}", "unknown key")
    out = {}
    for key, spec in schema.items():
        dotted = f"{prefix}{key}"
        if isinstance(spec, dict):
            out[key] = _resolve(spec, data.get(key), source, dotted + ".")
        elif key in data:
            out[key] = _check_leaf(spec, data[key], source, dotted)
        else:
            out[key] = copy.deepcopy(spec.default)
    return out


def _check_cross(cfg: dict, source: str) -> None:
    cam = cfg["camera"]
    if not 0 <= cam["cx"] < cam["width"]:
        _fail(source, "camera.cx", "principal point outside the image")
    if not 0 <= cam["cy"] < cam["height"]:
        _fail(source, "camera.cy", "principal point outside the image")
    K_used = cfg["measurement"]["K_used"]
    if K_used is not None and len(K_used) != 4:
        _fail(source, "measurement.K_used", "expected [fx, fy, cx, cy]")
    if cfg["scene"]["type"] == "textured" and cam["mode"] != "image":
        _fail(source, "scene.type", "a textured scene needs camera.mode: image")
    from tfvs_cli.control.registry import METHODS, method_parameters

    ctl = cfg["controller"]
    if ctl["method"] not in METHODS:
        _fail(source, "controller.method", f"must be one of {', '.join(METHODS)}, got "
              f"{ctl['method']!r}")
    for name, params in ctl["params"].items():
        if name not in METHODS:
            _fail(source, f"controller.params.{name}", f"not a method; methods: "
                  f"{', '.join(METHODS)}")
        if not isinstance(params, dict):
            _fail(source, f"controller.params.{name}", "expected a mapping")
        accepted = method_parameters(name)
        for pname in params:
            if pname not in accepted:
                _fail(source, f"controller.params.{name}.{pname}", f"unknown parameter; "
                      f"accepted: {', '.join(accepted)}")
    if cfg["measurement"]["desired_noise_std"] is not None and cam["mode"] != "points":
        _fail(source, "measurement.desired_noise_std", "applies to camera.mode: points only "
              "(in the image mode the taught view is measured from its rendered image)")


def desired_noise_std(cfg: dict) -> float:
    """Pixel noise std (px) on the taught desired view: ``measurement.desired_noise_std``,
    or ``pixel_noise_std`` when that is null."""
    m = cfg["measurement"]
    return m["pixel_noise_std"] if m["desired_noise_std"] is None else m["desired_noise_std"]


def noise_protocol(cfg: dict, *, teach: bool = True) -> str:
    """Which views are noisy, in words (for logs and report headers); ``teach``: say how many
    frames are averaged per taught view."""
    m = cfg["measurement"]
    if cfg["camera"]["mode"] != "points":
        return (f"{cfg['camera']['mode']} mode: features measured in rendered images "
                f"(sensor noise {cfg['camera']['sensor_noise_std']:g}, blur "
                f"{cfg['camera']['blur_sigma_px']:g} px) in every view")
    sd = desired_noise_std(cfg)
    frames = f", {m['teach_frames']} frames averaged per taught view" \
        if teach and m["teach_frames"] > 1 else ""
    return (f"pixel noise {m['pixel_noise_std']:g} px on the initial view and every servo "
            f"frame, {sd:g} px on the taught desired view{frames}")


def validate_config(data, source: str = "<config>") -> dict:
    """Resolve defaults and validate a scenario mapping.

    Parameters
    ----------
    data : mapping
        Parsed YAML.
    source : str
        Name used in error messages (the file path).

    Returns
    -------
    dict
        Complete configuration (every key present).

    Raises
    ------
    ConfigError
    """
    if isinstance(data, dict) and data.get("preset") is not None:
        data = apply_preset(data, data["preset"], source)
    cfg = _resolve(SCHEMA, data, source, "")
    _check_cross(cfg, source)
    return cfg


def apply_preset(data: dict, name, source: str, key: str = "preset") -> dict:
    """A copy of ``data`` with the keys of preset ``name`` set where ``data`` has none."""
    if not isinstance(name, str) or name not in PRESETS:
        _fail(source, key, f"must be one of {', '.join(PRESETS)}, got {name!r}")
    out = copy.deepcopy(data)
    for dotted, value in PRESETS[name].items():
        node = out
        *parents, leaf = dotted.split(".")
        for part in parents:
            if node.get(part) is None:
                node[part] = {}
            node = node[part]
            if not isinstance(node, dict):
                _fail(source, dotted.rsplit(".", 1)[0], "expected a mapping")
        node.setdefault(leaf, copy.deepcopy(value))
    return out


def read_yaml(path, what: str = "file"):
    """Parse a YAML file; unreadable files and bad YAML raise ConfigError naming the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None


def load_config(path) -> dict:
    """Read and validate a scenario YAML file; raises ConfigError naming the file and key."""
    return validate_config(read_yaml(path, "scenario file"), str(path))


def config_hash(cfg: dict) -> str:
    """SHA-256 of the canonical JSON of a resolved configuration (first 16 hex digits)."""
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]
