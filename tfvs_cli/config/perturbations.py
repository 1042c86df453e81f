"""Perturbation kinds of a study, one class each: parameters, levels, application, default
table columns.

A perturbation expands into :class:`Level` s (the values a study sweeps); a level changes a
run through dotted scenario overrides, a pose error injected into ^dR_i, ^dt_i before
Algorithm 1 (``coarse_pose``), or believed intrinsics drawn per seed (``coarse_K``). To add
a kind: one class here with a ``type`` literal, ``levels()`` and ``default_metrics``, added
to :data:`Perturbation`; see CONTRIBUTING.md.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from tfvs_cli.config.base import UNION_TAGS, Frozen

#: Random stream of a seed reserved for perturbation draws (see tfvs_cli.world.seeding).
STREAM_PERTURBATION = 4
DRAWS = ("patterns", "random_signs", "uniform")
AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
NumberList = Annotated[list[float], Field(min_length=1)]


@dataclass(frozen=True)
class Level:
    """One value of the perturbation axes: table columns and what it changes.

    ``columns`` form the groups of the tables; ``extra`` only describe the runs (e.g. the
    sign pattern of a coarse pose: all patterns pool into one "coarse" group).
    ``overrides`` are dotted scenario keys; ``pose_delta`` (coarse ^dR_i, ^dt_i) is fixed or
    a :class:`Draw`; ``K_draw`` is ``(delta or Draw, principal_point)``.
    """

    columns: dict
    overrides: dict = field(default_factory=dict)
    pose_delta: Any = None
    K_draw: Any = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Draw:
    """A perturbation drawn per seed: ``random_signs`` or ``uniform`` in [-scale, scale]."""

    kind: str
    scale: tuple

    def sample(self, seed: int) -> tuple[float, ...]:
        rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(STREAM_PERTURBATION + 1)
                                    [STREAM_PERTURBATION])
        scale = np.asarray(self.scale, float)
        if self.kind == "random_signs":
            d = np.where(rng.random(len(scale)) < 0.5, -1.0, 1.0) * scale
        else:
            d = rng.uniform(-1.0, 1.0, len(scale)) * scale
        return tuple(float(x) for x in d)


def product(levels_list: list[list[Level]]) -> list[Level]:
    """The levels of several perturbations crossed (their columns and overrides merged)."""
    out = []
    for combo in itertools.product(*levels_list):
        cols, ovr, pose, K, extra = {}, {}, None, None, {}
        for lv in combo:
            cols.update(lv.columns)
            extra.update(lv.extra)
            ovr.update(lv.overrides)
            pose = lv.pose_delta if lv.pose_delta is not None else pose
            K = lv.K_draw if lv.K_draw is not None else K
        out.append(Level(cols, ovr, pose, K, extra))
    return out


def _as_list(v):
    return [v] if isinstance(v, int | float) and not isinstance(v, bool) else v


class NoPerturbation(Frozen):
    """``none``: the scenarios as they are."""

    type: Literal["none"] = "none"
    default_metrics: ClassVar[list[str]] = [
        "success_rate", "iterations", "time_s", "settle_time_s", "path_length_m",
        "path_ratio", "unneeded_rotation_rad", "min_border_distance_px", "err_T", "err_R", "err_I"]

    def levels(self) -> list[Level]:
        return [Level({})]


class PixelNoise(Frozen):
    """``pixel_noise``: ``measurement.pixel_noise_std`` = sigma px on the servo frames and
    the initial view (and on m_d unless ``measurement.desired_noise_std`` is set)."""

    type: Literal["pixel_noise"]
    sigma_px: Annotated[list[Annotated[float, Field(ge=0.0, le=20.0)]],
                        Field(min_length=1, max_length=100)] = [0.0, 0.5, 1.0, 2.0]
    default_metrics: ClassVar[list[str]] = ["success_rate", "err_T", "err_R", "err_I",
                                            "final_feature_error_px"]

    _num = field_validator("sigma_px", mode="before")(_as_list)

    def levels(self) -> list[Level]:
        return [Level({"sigma_px": s}, {"measurement.pixel_noise_std": s})
                for s in self.sigma_px]


class RealPoints(Frozen):
    """``real_points``: the reference view F* transferred by (16), or captured (6.2.1)."""

    type: Literal["real_points"]
    values: Annotated[list[bool], Field(min_length=1, max_length=2)] = [False, True]
    default_metrics: ClassVar[list[str]] = ["success_rate", "err_T", "err_R", "err_I"]

    def levels(self) -> list[Level]:
        return [Level({"real_points": v}, {"reference.real_points": v}) for v in self.values]


class AxisSweep(Frozen):
    """One axis of an ``initial_rotation`` sweep with its own angles."""

    axis: str | Annotated[list[float], Field(min_length=3, max_length=3)]
    angles_deg: Annotated[list[Annotated[float, Field(ge=-360.0, le=360.0)]],
                          Field(min_length=1, max_length=1000)] | None = None


def _axis(ax) -> tuple[str, np.ndarray]:
    if isinstance(ax, str):
        if ax not in AXES:
            raise ValueError(f"expected x, y, z or a non-zero [a, b, c], got {ax!r}")
        return ax, np.array(AXES[ax])
    u = np.asarray(ax, float)
    if not np.linalg.norm(u) > 0:
        raise ValueError(f"expected x, y, z or a non-zero [a, b, c], got {ax!r}")
    u = u / np.linalg.norm(u)
    return "[" + ",".join(f"{x:g}" for x in u) + "]", u


class InitialRotation(Frozen):
    """``initial_rotation``: ``initial_error.rotation_deg`` = angle * axis (6.2.2), the
    translation kept; an axis may be ``{axis: x, angles_deg: [...]}`` with its own angles."""

    type: Literal["initial_rotation"]
    axes: Annotated[list[AxisSweep], Field(min_length=1, max_length=100)] = \
        [AxisSweep(axis="z")]
    angles_deg: Annotated[list[Annotated[float, Field(ge=-360.0, le=360.0)]],
                          Field(min_length=1, max_length=1000)] = [178.0]
    default_metrics: ClassVar[list[str]] = [
        "success_rate", "status", "settle_time_s", "path_length_m", "min_border_distance_px",
        "err_T", "err_R"]

    _num = field_validator("angles_deg", mode="before")(_as_list)

    @field_validator("axes", mode="before")
    @classmethod
    def _axis_forms(cls, v):  # a bare axis becomes {axis: ...}: errors then name the key
        return [x if isinstance(x, dict) else {"axis": x} for x in v] if isinstance(v, list) \
            else v

    @field_validator("axes")
    @classmethod
    def _axes_valid(cls, axes):
        for ax in axes:
            _axis(ax.axis)
        return axes

    def levels(self) -> list[Level]:
        out = []
        for ax in self.axes:
            angles = ax.angles_deg or self.angles_deg
            name, u = _axis(ax.axis)
            out += [Level({"rot_axis": name, "rot_deg": a},
                          {"initial_error.rotation_deg": (a * u).tolist()}) for a in angles]
        return out


def _sign_patterns(n: int) -> list[tuple[int, ...]]:
    return [tuple(p) for p in itertools.product((1, -1), repeat=n)]


def _pattern(p, n: int) -> tuple[int, ...]:
    if isinstance(p, str) and len(p) == n and set(p) <= {"+", "-"}:
        return tuple(1 if c == "+" else -1 for c in p)
    if isinstance(p, list) and len(p) == n and all(x in (1, -1) for x in p):
        return tuple(int(x) for x in p)
    raise ValueError(f"expected {n} signs such as '{'+-' * (n // 2)}{'+' * (n % 2)}' or "
                     f"[1, -1, ...], got {p!r}")


class _Coarse(Frozen):
    """Shared part of the coarse-calibration kinds: sign patterns or per-seed draws."""

    draw: Literal[DRAWS] = "patterns"
    patterns: Annotated[list[str | list[int]], Field(min_length=1, max_length=4096)] | None \
        = None
    include_nominal: bool = True
    n_signs: ClassVar[int] = 0
    column: ClassVar[str] = ""
    pattern_column: ClassVar[str] = ""

    @field_validator("patterns")
    @classmethod
    def _patterns_valid(cls, v):
        if v is not None:
            for p in v:
                _pattern(p, cls.n_signs)
        return v

    def _scale(self) -> tuple:
        raise NotImplementedError

    def _level(self, delta, name: str) -> Level:
        raise NotImplementedError

    def levels(self) -> list[Level]:
        if self.patterns is not None and self.draw != "patterns":
            raise ValueError(f"patterns: only used with draw: patterns, not {self.draw}")
        out = []
        if self.include_nominal:
            out.append(Level({self.column: "exact"}, extra={self.pattern_column: "exact"}))
        scale = self._scale()
        if self.draw == "patterns":
            pats = (_sign_patterns(self.n_signs) if self.patterns is None
                    else [_pattern(p, self.n_signs) for p in self.patterns])
            for s in pats:
                delta = tuple(float(si * ci) for si, ci in zip(s, scale, strict=True))
                out.append(self._level(delta, "".join("+" if x > 0 else "-" for x in s)))
        else:
            out.append(self._level(Draw(self.draw, scale), self.draw))
        return out


class CoarsePose(_Coarse):
    """``coarse_pose``: an error added to ^dR_i (θu, deg per axis, on the left) and to the
    unit ^dt_i (a fraction of its norm per axis, then renormalised) before Algorithm 1
    designs F* from them (6.2.3)."""

    type: Literal["coarse_pose"]
    rotation_deg: Annotated[float, Field(ge=0.0, le=90.0)] = 5.0
    translation_frac: Annotated[float, Field(ge=0.0, le=1.0)] = 0.05
    n_signs: ClassVar[int] = 6
    column: ClassVar[str] = "pose_error"
    pattern_column: ClassVar[str] = "pose_pattern"
    default_metrics: ClassVar[list[str]] = [
        "success_rate", "err_T", "err_R", "final_dx_m", "final_dy_m", "final_dz_m",
        "final_rx_deg", "final_ry_deg", "final_rz_deg", "path_length_m"]

    def _scale(self) -> tuple:
        return (self.rotation_deg,) * 3 + (self.translation_frac,) * 3

    def _level(self, delta, name: str) -> Level:
        return Level({self.column: "coarse"}, pose_delta=delta, extra={self.pattern_column: name})


class CoarseK(_Coarse):
    """``coarse_K``: ``measurement.K_used`` with the principal point at the image centre (or
    the true one) and the focal lengths scaled by (1 +- focal_frac) (6.2.4)."""

    type: Literal["coarse_K"]
    focal_frac: Annotated[float, Field(ge=0.0, le=0.9)] = 0.10
    principal_point: Literal["centre", "true"] = "centre"
    n_signs: ClassVar[int] = 2
    column: ClassVar[str] = "K_error"
    pattern_column: ClassVar[str] = "K_pattern"
    default_metrics: ClassVar[list[str]] = ["success_rate", "err_T", "err_R", "err_I",
                                            "path_length_m", "path_deviation_m"]

    def _scale(self) -> tuple:
        return (self.focal_frac, self.focal_frac)

    def _level(self, delta, name: str) -> Level:
        return Level({self.column: "coarse"}, K_draw=(delta, self.principal_point),
                     extra={self.pattern_column: name})


class Latency(Frozen):
    """``latency``: ``measurement.latency_frames`` (with ``latency_jitter_frames``) crossed
    with ``controller.gain_scale`` (every loop gain of the method times the scale): the
    largest converging scale per delay is the loop's delay margin (study delay_margins)."""

    type: Literal["latency"]
    frames: Annotated[list[Annotated[int, Field(ge=0, le=30)]],
                      Field(min_length=1, max_length=31)] = [0, 1, 2, 3, 4]
    jitter_frames: Annotated[int, Field(ge=0, le=30)] = 0
    gain_scales: Annotated[list[Annotated[float, Field(gt=0.0, le=1e3)]],
                           Field(min_length=1, max_length=200)] = [1.0]
    default_metrics: ClassVar[list[str]] = ["success_rate", "status", "iterations", "e_T",
                                            "e_R", "e_I"]

    _num = field_validator("frames", "gain_scales", mode="before")(_as_list)

    @model_validator(mode="after")
    def _bounded(self):
        if max(self.frames) + self.jitter_frames > 30:
            raise ValueError(f"jitter_frames: frames + jitter_frames must be at most 30, got "
                             f"{max(self.frames)} + {self.jitter_frames}")
        return self

    def levels(self) -> list[Level]:
        return [Level({"delay_frames": d, "gain_scale": g},
                      {"measurement.latency_frames": d,
                       "measurement.latency_jitter_frames": self.jitter_frames,
                       "controller.gain_scale": g})
                for d in self.frames for g in self.gain_scales]


#: Any perturbation kind, told apart by ``type``.
Perturbation = Annotated[NoPerturbation | PixelNoise | RealPoints | InitialRotation
                         | CoarsePose | CoarseK | Latency, Field(discriminator="type")]
#: The kinds by name.
KINDS = {c.model_fields["type"].annotation.__args__[0]: c
         for c in (NoPerturbation, PixelNoise, RealPoints, InitialRotation, CoarsePose, CoarseK,
                   Latency)}
UNION_TAGS["perturbation"] = set(KINDS)


def coarse_K(cam: dict, K_draw, seed: int) -> list[float]:
    """``measurement.K_used`` of a coarse-K level for one seed: [fx, fy, cx, cy]."""
    delta, pp = K_draw
    if isinstance(delta, Draw):
        delta = delta.sample(seed)
    if pp == "centre":
        cx, cy = cam["width"] / 2.0, cam["height"] / 2.0
    else:
        cx, cy = cam["cx"], cam["cy"]
    return [cam["fx"] * (1.0 + delta[0]), cam["fy"] * (1.0 + delta[1]), cx, cy]


def perturb_pose(pose, delta):
    """^dR_i and the unit ^dt_i with an added error (6.2.3).

    Parameters
    ----------
    pose : tfvs_cli.tensor.RelativePose
    delta : sequence of 6 floats
        θu error (deg, per axis) composed on the left of ^dR_i, then the error of each axis
        of ^dt_i as a fraction of its norm (the result is renormalised; no translation error
        in the pure-rotation case, where ^dt_i = 0).
    """
    from tfvs_cli.geometry import so3_exp

    d = np.asarray(delta, dtype=float)
    R = so3_exp(np.deg2rad(d[:3])) @ pose.d_R_i
    t = np.asarray(pose.d_t_i, float)
    n = float(np.linalg.norm(t))
    if n > 0:
        t = t + d[3:] * n
        t = t / np.linalg.norm(t) * n
    return replace(pose, d_R_i=R, d_t_i=t)
