"""Scenario configuration: a frozen model of the scene, camera, poses, plant, measurement,
reference design, controller and stop rule.

A scenario YAML names the scene, the camera, the desired pose, the initial error (as the
paper's Table 1), the plant, the measurement noise, the reference-view design, the
controller and the stop rule. Every key is checked: an unknown key, a wrong type or an
out-of-range value raises :class:`~tfvs_cli.errors.ConfigError` naming the file and the
dotted key. A validated :class:`ScenarioConfig` is immutable; :func:`with_overrides` gives a
validated copy with dotted keys changed.
"""

from __future__ import annotations

import copy
import hashlib
import json
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from tfvs_cli.config.base import Frozen, SafeName, at_least, exactly, validate
from tfvs_cli.config.controllers import ControllerConfig
from tfvs_cli.config.io import read_yaml
from tfvs_cli.config.overrides import apply_dotted
from tfvs_cli.errors import ConfigError

Vec3 = Annotated[list[float], exactly(3)]
#: Bounded reals of the world: coordinates (m) and angles (deg).
Metres = Annotated[float, Field(ge=-100.0, le=100.0)]
Degrees = Annotated[float, Field(ge=-360.0, le=360.0)]
Position = Annotated[list[Metres], exactly(3)]
Rotation = Annotated[list[Degrees], exactly(3)]

# Nine non-coplanar dots, 0.15 m apart, with +-0.25 m depth relief (a stepped target). The
# relief matters: measured at 1 px noise, the rms of e_T at the goal is 0.76 for this grid
# with +-0.15 m relief at 1.8 m, 0.14 with +-0.25 m at 1.1 m (docs/conventions.md, "traps").
# With this target, a 1.1 m standoff and f = 500 px, all nine dots stay in view along the
# noise-free paths of the three Table 1 cases (per-case desired offsets in configs/scenarios),
# and no two dots come closer than 34 px in the image (the heights are a permutation chosen
# for that).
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


#: The vocabularies of the world: scene types, camera modes (the sensors of
#: :mod:`tfvs_cli.world.sensors`) and plant types (:mod:`tfvs_cli.world.plants`).
SCENE_TYPES = ("dots", "textured")
CAMERA_MODES = ("points", "image")
PLANT_TYPES = ("free", "arm")


#: Most scene points accepted (every estimate is linear in the point count).
MAX_POINTS = 1000


class SceneConfig(Frozen):
    """``scene``: nine dots (or more) in the target frame, or a textured box."""

    type: Literal[SCENE_TYPES] = "dots"
    points: Annotated[list[Position], at_least(8, "points"), Field(max_length=MAX_POINTS)] = \
        DEFAULT_POINTS
    dot_radius_m: Annotated[float, Field(ge=1e-4, le=0.2)] = 0.01
    texture_features: Annotated[int, Field(ge=8, le=500)] = 40


class CameraConfig(Frozen):
    """``camera``: pinhole intrinsics (px), frame rate and camera mode."""

    width: Annotated[int, Field(ge=16, le=8192)] = 640
    height: Annotated[int, Field(ge=16, le=8192)] = 480
    fx: Annotated[float, Field(ge=1.0, le=1e6)] = 500.0
    fy: Annotated[float, Field(ge=1.0, le=1e6)] = 500.0
    cx: Annotated[float, Field(ge=0.0, le=8192.0)] = 320.0
    cy: Annotated[float, Field(ge=0.0, le=8192.0)] = 240.0
    rate_hz: Annotated[float, Field(ge=1.0, le=1000.0)] = 30.0
    mode: Literal[CAMERA_MODES] = "points"
    blur_sigma_px: Annotated[float, Field(ge=0.0, le=10.0)] = 0.0
    sensor_noise_std: Annotated[float, Field(ge=0.0, le=50.0)] = 0.0

    @model_validator(mode="after")
    def _principal_point_in_image(self):
        if not self.cx < self.width:
            raise ValueError("cx: principal point outside the image")
        if not self.cy < self.height:
            raise ValueError("cy: principal point outside the image")
        return self


class PoseConfig(Frozen):
    """``desired``: the pose of F_d in the target frame (position, θu in degrees)."""

    position_m: Position = [0.0, 0.0, -1.1]
    rotation_deg: Rotation = [0.0, 0.0, 0.0]


class InitialErrorConfig(Frozen):
    """``initial_error``: the pose of F_i in F_d as in the paper's Table 1: ^dt_i (m) and the
    θu vector of ^dR_i (deg)."""

    translation_m: Position = [-0.57, 0.53, 0.30]
    rotation_deg: Rotation = [31.0, 24.0, 27.0]


class PlantConfig(Frozen):
    """``plant``: the free-flying camera or the DART UR5."""

    type: Literal[PLANT_TYPES] = "free"
    physics_rate_hz: Annotated[float, Field(ge=30.0, le=20000.0)] = 1000.0
    gravity: bool = True


class PartialVisibilityConfig(Frozen):
    """``measurement.partial_visibility``: servo on through points that leave the image.

    A point's weight is 0 at ``margin_px`` or less from the border (or outside, or behind the
    camera), 1 at ``margin_px + ramp_px`` or more, smoothstep in between
    (:func:`tfvs_cli.world.sensors.visibility_weights`). Off by default.
    """

    enabled: bool = False
    margin_px: Annotated[float, Field(ge=0.0, le=200.0)] = 5.0
    ramp_px: Annotated[float, Field(gt=0.0, le=1000.0)] = 30.0


class MeasurementConfig(Frozen):
    """``measurement``: pixel noise, border margin, teaching and the believed intrinsics."""

    pixel_noise_std: Annotated[float, Field(ge=0.0, le=20.0)] = 0.0
    # noise on the taught desired view m_d (points mode): null = pixel_noise_std (a real
    # teach-by-showing), 0 = the exact desired image, as ViSP's simulations compute s* from
    # the desired pose (the protocol of the paper's Table 2)
    desired_noise_std: Annotated[float, Field(ge=0.0, le=20.0)] | None = None
    min_border_px: Annotated[float, Field(ge=0.0, le=200.0)] = 0.0
    # frames averaged per taught view (desired, initial); the paper uses one
    teach_frames: Annotated[int, Field(ge=1, le=1000)] = 1
    # intrinsics the controller believes [fx, fy, cx, cy] (coarse-K studies); null = true
    K_used: Annotated[list[Annotated[float, Field(gt=0.0, le=1e6)]],
                      exactly(4, "numbers [fx, fy, cx, cy]")] | None = None
    # frames between a servo frame's exposure and the command computed from it, plus a
    # jitter drawn per frame in {0, ..., latency_jitter_frames} (tfvs_cli/world/latency.py)
    latency_frames: Annotated[int, Field(ge=0, le=30)] = 0
    latency_jitter_frames: Annotated[int, Field(ge=0, le=30)] = 0
    # null = off
    partial_visibility: PartialVisibilityConfig | None = None
    OMITTED_AT: ClassVar[dict[str, Any]] = {"latency_frames": 0, "latency_jitter_frames": 0,
                                            "partial_visibility": None}

    @model_validator(mode="after")
    def _latency_bounded(self):
        if self.latency_frames + self.latency_jitter_frames > 30:
            raise ValueError("latency_jitter_frames: latency_frames + latency_jitter_frames "
                             f"must be at most 30 frames, got "
                             f"{self.latency_frames + self.latency_jitter_frames}")
        return self


class ReferenceConfig(Frozen):
    """``reference``: the design of the virtual view F* (Algorithm 1)."""

    d_R_s_rotation_deg: Rotation | None = None  # null = ^dR_i
    t_scale: Annotated[float, Field(ge=-100.0, le=100.0)] = -0.5
    d_t_s: Position | None = None  # null = t_scale * ^dt_i
    real_points: bool = False
    pure_rotation_threshold_rad: Annotated[float, Field(ge=0.0, le=1.0)] = 2e-3
    # refine ^dR_i, ^dt_i by Levenberg-Marquardt on the Sampson error (not in the paper)
    refine_pose: bool = False


class StopConfig(Frozen):
    """``stop``: the horizon, the early-stop rules and the success thresholds."""

    max_iterations: Annotated[int, Field(ge=1, le=1_000_000)] = 1500
    error_tol: Annotated[float, Field(ge=0.0, le=1e3)] = 1e-9
    # stop when the error has not fallen by 1 % for this many frames (0: never); used in the
    # image modes, whose error levels off at the measurement's resolution
    stall_frames: Annotated[int, Field(ge=0, le=1_000_000)] = 0
    success_translation_m: Annotated[float, Field(ge=0.0, le=100.0)] = 0.01
    success_rotation_deg: Annotated[float, Field(ge=0.0, le=180.0)] = 1.0


class LogConfig(Frozen):
    """``log``: flushing of the MCAP writer and whether images are logged."""

    flush_interval_s: Annotated[float, Field(ge=0.01, le=60.0)] = 0.5
    images: bool = True


class ScenarioConfig(Frozen):
    """A whole scenario; every section has defaults."""

    name: SafeName = "scenario"  # the dataset and run file names come from it
    # a name of PRESETS; the preset's keys apply where the file does not set them
    preset: Literal[tuple(PRESETS)] | None = None
    description: str = ""
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0
    scene: SceneConfig = SceneConfig()
    camera: CameraConfig = CameraConfig()
    desired: PoseConfig = PoseConfig()
    initial_error: InitialErrorConfig = InitialErrorConfig()
    plant: PlantConfig = PlantConfig()
    measurement: MeasurementConfig = MeasurementConfig()
    reference: ReferenceConfig = ReferenceConfig()
    controller: ControllerConfig = ControllerConfig()
    stop: StopConfig = StopConfig()
    log: LogConfig = LogConfig()

    @model_validator(mode="after")
    def _consistent(self):
        pts = np.asarray(self.scene.points, float)
        if self.scene.type == "dots":
            spread = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
            if not spread[-1] > 1e-6 * max(spread[0], 1e-300):
                raise ValueError("scene.points: the points are coplanar, collinear or "
                                 "coincident: the trifocal tensor (3) is then undetermined")
        n = len(pts) if self.scene.type == "dots" else self.scene.texture_features
        for m in ("homography", "2.5d"):
            p = self.controller.params.of(m)
            key = f"controller.params.{m}"
            if p and p["plane"] is not None and (len(set(p["plane"])) != 3
                                                 or max(p["plane"]) >= n):
                raise ValueError(f"{key}.plane: expected 3 distinct indices of the {n} scene "
                                 f"points, got {p['plane']}")
            if p and isinstance(p["control_point"], int) and p["control_point"] >= n:
                raise ValueError(f"{key}.control_point: {p['control_point']} is not one of "
                                 f"the {n} scene points")
        if self.scene.type == "textured" and self.camera.mode != "image":
            raise ValueError("scene.type: a textured scene needs camera.mode: image")
        if self.measurement.desired_noise_std is not None and self.camera.mode != "points":
            raise ValueError("measurement.desired_noise_std: applies to camera.mode: points "
                             "only (in the image mode the taught view is measured from its "
                             "rendered image)")
        pv = self.measurement.partial_visibility
        if pv is not None and pv.enabled and self.camera.mode != "points":
            raise ValueError("measurement.partial_visibility: applies to camera.mode: points "
                             "only (the image trackers stop at a lost feature)")
        return self


def desired_noise_std(cfg: ScenarioConfig) -> float:
    """Pixel noise std (px) on the taught desired view: ``measurement.desired_noise_std``,
    or ``pixel_noise_std`` when that is null."""
    m = cfg.measurement
    return m.pixel_noise_std if m.desired_noise_std is None else m.desired_noise_std


def noise_protocol(cfg: ScenarioConfig, *, teach: bool = True) -> str:
    """Which views are noisy, in words (for logs and report headers); ``teach``: say how many
    frames are averaged per taught view."""
    m, cam = cfg.measurement, cfg.camera
    if cam.mode != "points":
        return (f"{cam.mode} mode: features measured in rendered images (sensor noise "
                f"{cam.sensor_noise_std:g}, blur {cam.blur_sigma_px:g} px) in every view")
    frames = f", {m.teach_frames} frames averaged per taught view" \
        if teach and m.teach_frames > 1 else ""
    return (f"pixel noise {m.pixel_noise_std:g} px on the initial view and every servo "
            f"frame, {desired_noise_std(cfg):g} px on the taught desired view{frames}")


def validate_config(data, source: str = "<config>", prefix: str = "") -> ScenarioConfig:
    """Resolve defaults and validate a scenario mapping (or re-validate a ScenarioConfig).

    Parameters
    ----------
    data : mapping or ScenarioConfig
        Parsed YAML.
    source : str
        Name used in error messages (the file path).
    prefix : str
        Put before the dotted key in error messages (e.g. ``overrides`` for a study's).

    Raises
    ------
    ConfigError
        ``source: dotted.key: message``.
    """
    if isinstance(data, ScenarioConfig):
        data = data.dump()
    if isinstance(data, dict) and data.get("preset") is not None:
        data = apply_preset(data, data["preset"], source)
    return validate(ScenarioConfig, data, source, prefix)


def apply_preset(data: dict, name, source: str, key: str = "preset") -> dict:
    """A copy of ``data`` with the keys of preset ``name`` set where ``data`` has none."""
    if not isinstance(name, str) or name not in PRESETS:
        raise ConfigError(f"{source}: {key}: must be one of {', '.join(PRESETS)}, got {name!r}")
    out = copy.deepcopy(data)
    for dotted_key, value in PRESETS[name].items():
        node = out
        *parents, leaf = dotted_key.split(".")
        for part in parents:
            if node.get(part) is None:
                node[part] = {}
            node = node[part]
            if not isinstance(node, dict):
                raise ConfigError(f"{source}: {dotted_key.rsplit('.', 1)[0]}: expected a "
                                  "mapping")
        if node.get(leaf) is None:
            node[leaf] = copy.deepcopy(value)
    return out


def load_config(path) -> ScenarioConfig:
    """Read and validate a scenario YAML file; raises ConfigError naming the file and key."""
    return validate_config(read_yaml(path, "scenario file"), str(path))


def with_overrides(cfg: ScenarioConfig, overrides: dict,
                   source: str = "<overrides>") -> ScenarioConfig:
    """A validated copy of ``cfg`` with dotted keys set, e.g. ``{"stop.max_iterations": 60}``."""
    return validate_config(apply_dotted(cfg.dump(), overrides, source, "overrides"), source)


def config_hash(cfg: ScenarioConfig) -> str:
    """SHA-256 of the canonical JSON of a resolved configuration (first 16 hex digits)."""
    return hashlib.sha256(json.dumps(cfg.dump(), sort_keys=True).encode()).hexdigest()[:16]
