"""Study configuration: schema, validation, and expansion into closed-loop runs.

A study YAML (``configs/studies/<name>.yaml``) names base scenarios, per-scenario overrides,
methods, one or more perturbations and a number of seeds. :func:`load_study` validates all of
it up front (every scenario file is read, every override applied and the result validated by
the scenario schema, every controller parameter checked) so that a bad study fails with one
:class:`~tfvs_cli.studies.config.ConfigError` naming the study file and the key, before
anything is written. :func:`expand_runs` turns a study into the list of runs, in a fixed
order, each with its fully resolved scenario configuration and a run id.

Schema (defaults in brackets)::

    name: str                    [file stem]
    description: str             [""]
    scenarios:                   list, >= 1; a path string or a mapping
      - path: configs/scenarios/general_motion.yaml   (relative to the working directory)
        label: str               [the scenario's name]
        overrides: {dotted.key: value}                [{}]
    overrides: {dotted.key: value}   applied to every scenario, before its own   [{}]
    plant: free | arm            shorthand for the override plant.type           [null]
    methods:                     list, >= 1: a name of METHODS, "all", or a variant
      - proposed
      - {label: proposed-real, method: proposed, overrides: {reference.real_points: true}}
      - {label: recommended, method: proposed, preset: recommended}   (config.PRESETS)
    perturbation:                a mapping or a list of mappings (their levels are crossed)
      type: none | pixel_noise | coarse_pose | coarse_K | real_points | initial_rotation
      ...                        type-specific keys, see PERTURBATION_KEYS
    seeds: 1 | [0, 3, 7] | {start: 0, count: 50}                                [1]
    output: reports/<name>
    executor: {type: processes | serial | dask, workers: int [cores], scheduler: tcp://H:P,
               reuse_seed_free: bool [true] (a run that draws nothing random is run for its
               first seed only; the other seeds get copies, marked ``reused_from``)}
    figures: {enabled: bool [true], keep: first_seed | all | none [first_seed],
              match: {column: value}  [{}] (keep trajectories only of the matching runs)}
    report: {metrics: [columns of table.md], errors_over: completed | all [completed],
             pivot: {columns: level column, values: [metrics]} (compact tables first),
             paper: {match: {column: value}, values: {method label: {metric: value}},
                     ratio_to: label, note: str}}
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tfvs_cli.studies.config import (
    PRESETS,
    SCHEMA,
    ConfigError,
    Field,
    load_config,
    read_yaml,
    validate_config,
)

#: Random stream of a seed reserved for perturbation draws (streams 0-2: record, reference,
#: servo, :func:`tfvs_cli.studies.record.rng_for`; 3: the textured scene).
STREAM_PERTURBATION = 4

TOP_KEYS = ("name", "description", "scenarios", "overrides", "plant", "methods",
            "perturbation", "seeds", "output", "executor", "figures", "report")
EXECUTORS = ("processes", "serial", "dask")
PERTURBATIONS = ("none", "pixel_noise", "coarse_pose", "coarse_K", "real_points",
                 "initial_rotation")
#: Accepted keys of each perturbation type (besides ``type``) and their defaults.
PERTURBATION_KEYS: dict[str, dict[str, Any]] = {
    "none": {},
    # measurement.pixel_noise_std on every view (teach and servo)
    "pixel_noise": {"sigma_px": [0.0, 0.5, 1.0, 2.0]},
    # error added to ^dR_i (theta-u, deg per axis) and to the unit ^dt_i (fraction of its norm
    # per axis, then renormalised) before Algorithm 1 designs F* from them (6.2.3)
    "coarse_pose": {"rotation_deg": 5.0, "translation_frac": 0.05, "draw": "patterns",
                    "patterns": None, "include_nominal": True},
    # measurement.K_used: principal point at the image centre, focal lengths scaled by
    # (1 +- focal_frac) (6.2.4)
    "coarse_K": {"focal_frac": 0.10, "principal_point": "centre", "draw": "patterns",
                 "patterns": None, "include_nominal": True},
    "real_points": {"values": [False, True]},
    # initial_error.rotation_deg = angle * axis (the translation is kept), 6.2.2; an axis may
    # be {axis: x, angles_deg: [...]} with its own angles
    "initial_rotation": {"axes": ["z"], "angles_deg": [178.0]},
}
DRAWS = ("patterns", "random_signs", "uniform")
AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}

#: Default columns of table.md by the (first) perturbation type.
DEFAULT_METRICS = {
    "none": ["success_rate", "iterations", "time_s", "settle_time_s", "path_length_m",
             "path_ratio", "unneeded_rotation_rad", "min_border_distance_px", "e_T", "e_R",
             "e_I"],
    "pixel_noise": ["success_rate", "e_T", "e_R", "e_I", "final_feature_error_px"],
    "coarse_pose": ["success_rate", "e_T", "e_R", "final_dx_m", "final_dy_m", "final_dz_m",
                    "final_rx_deg", "final_ry_deg", "final_rz_deg", "path_length_m"],
    "coarse_K": ["success_rate", "e_T", "e_R", "e_I", "path_length_m", "path_deviation_m"],
    "real_points": ["success_rate", "e_T", "e_R", "e_I"],
    "initial_rotation": ["success_rate", "status", "settle_time_s", "path_length_m",
                         "min_border_distance_px", "e_T", "e_R"],
}


@dataclass(frozen=True)
class MethodSpec:
    """One compared method: a label, the controller name, and scenario overrides."""

    label: str
    method: str
    overrides: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ScenarioSpec:
    """One base scenario of a study, overrides applied and validated."""

    label: str
    path: str
    cfg: dict


@dataclass(frozen=True)
class Level:
    """One value of the perturbation axes: table columns and what it changes.

    ``columns`` form the groups of the tables; ``extra`` only describe the runs (e.g. the
    sign pattern of a coarse pose: all patterns pool into one "coarse" group).
    ``overrides`` are dotted scenario keys; ``pose_delta`` (coarse ^dR_i, ^dt_i) is either
    fixed or ``"draw"`` (drawn per seed by :func:`expand_runs`).
    """

    columns: dict
    overrides: dict = field(default_factory=dict)
    pose_delta: Any = None
    K_draw: Any = None
    extra: dict = field(default_factory=dict)  # per-run columns that do not form groups


@dataclass(frozen=True)
class Study:
    """A validated study."""

    name: str
    description: str
    source: str
    scenarios: tuple
    methods: tuple
    perturbations: tuple  # of resolved perturbation mappings
    levels: tuple  # of Level (the product over perturbations)
    level_columns: tuple
    extra_columns: tuple  # per-run descriptive level columns (not table groups)
    seeds: tuple
    output: Path
    executor: dict
    figures: dict
    report: dict
    raw: dict  # the study mapping as read, for the output folder

    @property
    def n_runs(self) -> int:
        return len(self.scenarios) * len(self.methods) * len(self.levels) * len(self.seeds)

    @property
    def kind(self) -> str:
        """The first perturbation type (decides the default table columns and figures)."""
        return self.perturbations[0]["type"]


def _fail(source: str, key: str, msg: str):
    raise ConfigError(f"{source}: {key}: {msg}")


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _mapping(source, key, value, allowed=None) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        _fail(source, key, f"expected a mapping, got {value!r}")
    if allowed is not None:
        for k in value:
            if k not in allowed:
                _fail(source, f"{key}.{k}" if key else str(k), "unknown key")
    return value


def _number_list(source, key, value, lo=None, hi=None) -> list[float]:
    if _is_number(value):
        value = [value]
    if not isinstance(value, list) or not value or not all(_is_number(x) for x in value):
        _fail(source, key, f"expected a non-empty list of numbers, got {value!r}")
    out = [float(x) for x in value]
    for x in out:
        if not np.isfinite(x):
            _fail(source, key, "must be finite")
        if lo is not None and x < lo:
            _fail(source, key, f"must be >= {lo}, got {x}")
        if hi is not None and x > hi:
            _fail(source, key, f"must be <= {hi}, got {x}")
    return out


def _number(source, key, value, lo=None, hi=None) -> float:
    if not _is_number(value) or not np.isfinite(value):
        _fail(source, key, f"expected a number, got {value!r}")
    if lo is not None and value < lo:
        _fail(source, key, f"must be >= {lo}, got {value}")
    if hi is not None and value > hi:
        _fail(source, key, f"must be <= {hi}, got {value}")
    return float(value)


def _choice(source, key, value, choices) -> str:
    if value not in choices:
        _fail(source, key, f"must be one of {', '.join(choices)}, got {value!r}")
    return value


# --- overrides ---------------------------------------------------------------------------


def set_dotted(cfg: dict, dotted: str, value, source: str, key: str) -> None:
    """Set ``cfg[a][b][c] = value`` for ``dotted = "a.b.c"``, checked against the scenario
    schema; below a free-form mapping field (``controller.params``) any path is allowed."""
    if not isinstance(dotted, str) or not dotted:
        _fail(source, key, "override keys must be dotted scenario keys")
    parts = dotted.split(".")
    if parts[:2] == ["controller", "params"] and len(parts) > 2:
        # a method name may hold a dot ("2.5d"): take it whole
        parts = parts[:2] + _method_first(parts[2:])
    spec: Any = SCHEMA
    node = cfg
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(spec, dict):
            if part not in spec:
                _fail(source, f"{key}.{dotted}", "unknown scenario key")
            spec = spec[part]
            if last:
                if isinstance(spec, dict):
                    _fail(source, f"{key}.{dotted}", "override a leaf key, not a section")
                node[part] = copy.deepcopy(value)
                return
            if isinstance(spec, Field):
                if spec.kind != "dict":
                    _fail(source, f"{key}.{dotted}", f"{'.'.join(parts[:i + 1])} is not a "
                          "mapping")
                node = node.setdefault(part, {})
                spec = None  # free-form below
            else:
                node = node.setdefault(part, {})
        else:
            if not isinstance(node, dict):
                _fail(source, f"{key}.{dotted}", f"{'.'.join(parts[:i])} is not a mapping")
            if last:
                node[part] = copy.deepcopy(value)
                return
            node = node.setdefault(part, {})


def _method_first(rest: list[str]) -> list[str]:
    """``rest`` of a ``controller.params.<method>.<param>`` key with the method name joined
    back when it contains a dot."""
    from tfvs_cli.control.registry import METHODS

    joined = ".".join(rest)
    for m in sorted(METHODS, key=len, reverse=True):
        if joined == m or joined.startswith(m + "."):
            return [m] + (joined[len(m) + 1:].split(".") if joined != m else [])
    return rest


def apply_overrides(cfg: dict, overrides: dict, source: str, key: str) -> dict:
    """A copy of ``cfg`` with dotted ``overrides`` set (not validated here)."""
    out = copy.deepcopy(cfg)
    for dotted, value in _mapping(source, key, overrides).items():
        set_dotted(out, dotted, value, source, key)
    return out


# --- perturbations -----------------------------------------------------------------------


def _sign_patterns(n: int) -> list[tuple[int, ...]]:
    return [tuple(p) for p in itertools.product((1, -1), repeat=n)]


def _pattern_name(signs) -> str:
    return "".join("+" if s > 0 else "-" for s in signs)


def _patterns(source, key, value, n) -> list[tuple[int, ...]]:
    if value is None:
        return _sign_patterns(n)
    if not isinstance(value, list) or not value:
        _fail(source, key, f"expected a list of sign patterns, got {value!r}")
    out = []
    for j, p in enumerate(value):
        if isinstance(p, str) and len(p) == n and set(p) <= {"+", "-"}:
            out.append(tuple(1 if c == "+" else -1 for c in p))
        elif isinstance(p, list) and len(p) == n and all(x in (1, -1) for x in p):
            out.append(tuple(int(x) for x in p))
        else:
            _fail(source, f"{key}[{j}]", f"expected {n} signs such as "
                  f"'{'+-' * (n // 2)}{'+' * (n % 2)}' or [1, -1, ...], got {p!r}")
    return out


def _perturbation(source: str, key: str, data) -> tuple[dict, list[Level]]:
    if isinstance(data, str):
        data = {"type": data}
    data = _mapping(source, key, data)
    kind = _choice(source, f"{key}.type", data.get("type", "none"), PERTURBATIONS)
    allowed = PERTURBATION_KEYS[kind]
    for k in data:
        if k != "type" and k not in allowed:
            _fail(source, f"{key}.{k}", f"unknown key for perturbation type {kind}")
    p = {"type": kind, **copy.deepcopy(allowed), **{k: v for k, v in data.items() if k != "type"}}
    levels: list[Level] = []
    if kind == "none":
        levels = [Level({})]
    elif kind == "pixel_noise":
        sig = _number_list(source, f"{key}.sigma_px", p["sigma_px"], lo=0.0, hi=20.0)
        p["sigma_px"] = sig
        levels = [Level({"sigma_px": s}, {"measurement.pixel_noise_std": s}) for s in sig]
    elif kind == "real_points":
        vals = p["values"]
        if not isinstance(vals, list) or not vals or not all(isinstance(v, bool) for v in vals):
            _fail(source, f"{key}.values", f"expected a list of true/false, got {vals!r}")
        levels = [Level({"real_points": v}, {"reference.real_points": v}) for v in vals]
    elif kind == "initial_rotation":
        axes = p["axes"]
        if not isinstance(axes, list) or not axes:
            _fail(source, f"{key}.axes", f"expected a list of axes (x, y, z or [a, b, c]), "
                  f"got {axes!r}")
        angles = _number_list(source, f"{key}.angles_deg", p["angles_deg"], lo=-360.0,
                              hi=360.0)
        p["angles_deg"] = angles
        for j, ax in enumerate(axes):
            ax_angles = angles
            if isinstance(ax, dict):  # {axis: x, angles_deg: [...]}: angles of this axis only
                _mapping(source, f"{key}.axes[{j}]", ax, ("axis", "angles_deg"))
                if "angles_deg" in ax:
                    ax_angles = _number_list(source, f"{key}.axes[{j}].angles_deg",
                                             ax["angles_deg"], lo=-360.0, hi=360.0)
                ax = ax.get("axis")
            if isinstance(ax, str) and ax in AXES:
                name, u = ax, np.array(AXES[ax])
            elif (isinstance(ax, list) and len(ax) == 3 and all(_is_number(x) for x in ax)
                  and np.linalg.norm(ax) > 0):
                u = np.asarray(ax, float) / np.linalg.norm(ax)
                name = "[" + ",".join(f"{x:g}" for x in u) + "]"
            else:
                _fail(source, f"{key}.axes[{j}]", f"expected x, y, z or a non-zero "
                      f"[a, b, c], got {ax!r}")
            for a in ax_angles:
                levels.append(Level({"rot_axis": name, "rot_deg": a},
                                    {"initial_error.rotation_deg": (a * u).tolist()}))
    elif kind in ("coarse_pose", "coarse_K"):
        n = 6 if kind == "coarse_pose" else 2
        draw = _choice(source, f"{key}.draw", p["draw"], DRAWS)
        if not isinstance(p["include_nominal"], bool):
            _fail(source, f"{key}.include_nominal", "expected true or false")
        if kind == "coarse_pose":
            rot = _number(source, f"{key}.rotation_deg", p["rotation_deg"], 0.0, 90.0)
            frac = _number(source, f"{key}.translation_frac", p["translation_frac"], 0.0, 1.0)
            scale = (rot,) * 3 + (frac,) * 3
            p.update(rotation_deg=rot, translation_frac=frac)
        else:
            frac = _number(source, f"{key}.focal_frac", p["focal_frac"], 0.0, 0.9)
            _choice(source, f"{key}.principal_point", p["principal_point"], ("centre", "true"))
            scale = (frac, frac)
            p.update(focal_frac=frac)
        if p["include_nominal"]:
            levels.append(Level({_col(kind): "exact"}, extra={_pcol(kind): "exact"}))
        if draw == "patterns":
            pats = _patterns(source, f"{key}.patterns", p["patterns"], n)
            for s in pats:
                delta = tuple(float(si * ci) for si, ci in zip(s, scale, strict=True))
                if kind == "coarse_pose":
                    levels.append(Level({_col(kind): "coarse"}, pose_delta=delta,
                                        extra={_pcol(kind): _pattern_name(s)}))
                else:
                    levels.append(Level({_col(kind): "coarse"},
                                        K_draw=(delta, p["principal_point"]),
                                        extra={_pcol(kind): _pattern_name(s)}))
        else:
            if p["patterns"] is not None:
                _fail(source, f"{key}.patterns", f"only used with draw: patterns, not {draw}")
            spec = ("draw", draw, scale)
            if kind == "coarse_pose":
                levels.append(Level({_col(kind): "coarse"}, pose_delta=spec,
                                    extra={_pcol(kind): draw}))
            else:
                levels.append(Level({_col(kind): "coarse"},
                                    K_draw=(spec, p["principal_point"]),
                                    extra={_pcol(kind): draw}))
    return p, levels


def _col(kind: str) -> str:
    return {"coarse_pose": "pose_error", "coarse_K": "K_error"}[kind]


def _pcol(kind: str) -> str:
    return {"coarse_pose": "pose_pattern", "coarse_K": "K_pattern"}[kind]


def _product(levels_list: list[list[Level]]) -> list[Level]:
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


# --- the study file ----------------------------------------------------------------------


def _seeds(source, value) -> tuple[int, ...]:
    if value is None:
        return (0,)
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            _fail(source, "seeds", f"must be >= 1, got {value}")
        return tuple(range(value))
    if isinstance(value, list):
        if not value or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                for s in value):
            _fail(source, "seeds", "expected a list of integers >= 0")
        if len(set(value)) != len(value):
            _fail(source, "seeds", "repeated seed")
        return tuple(value)
    if isinstance(value, dict):
        m = _mapping(source, "seeds", value, ("start", "count"))
        start, count = m.get("start", 0), m.get("count", 1)
        for k, v in (("start", start), ("count", count)):
            if not isinstance(v, int) or isinstance(v, bool) or v < (0 if k == "start" else 1):
                _fail(source, f"seeds.{k}", f"expected an integer >= "
                      f"{0 if k == 'start' else 1}, got {v!r}")
        return tuple(range(start, start + count))
    _fail(source, "seeds", f"expected a count, a list or {{start, count}}, got {value!r}")


def _methods(source, value) -> tuple[MethodSpec, ...]:
    from tfvs_cli.control.registry import METHODS

    if not isinstance(value, list) or not value:
        _fail(source, "methods", "expected a non-empty list of methods")
    out: list[MethodSpec] = []
    for j, m in enumerate(value):
        key = f"methods[{j}]"
        if m == "all":
            out += [MethodSpec(x, x) for x in METHODS]
        elif isinstance(m, str):
            _choice(source, key, m, METHODS + ("all",))
            out.append(MethodSpec(m, m))
        elif isinstance(m, dict):
            _mapping(source, key, m, ("label", "method", "overrides", "preset"))
            meth = _choice(source, f"{key}.method", m.get("method"), METHODS)
            label = m.get("label", meth)
            if not isinstance(label, str) or not label:
                _fail(source, f"{key}.label", "expected a non-empty string")
            ovr = _mapping(source, f"{key}.overrides", m.get("overrides"))
            if "preset" in m:
                # the preset's keys, then the variant's own overrides on top
                preset = _choice(source, f"{key}.preset", m["preset"], tuple(PRESETS))
                ovr = {"preset": preset, **PRESETS[preset], **ovr}
            out.append(MethodSpec(label, meth, ovr))
        else:
            _fail(source, key, f"expected a method name or a mapping, got {m!r}")
    labels = [m.label for m in out]
    for lab in labels:
        if labels.count(lab) > 1:
            _fail(source, "methods", f"label {lab!r} appears twice")
    return tuple(out)


def _scenarios(source, value, common: dict, plant) -> tuple[ScenarioSpec, ...]:
    if not isinstance(value, list) or not value:
        _fail(source, "scenarios", "expected a non-empty list of scenario YAML paths")
    out = []
    for j, s in enumerate(value):
        key = f"scenarios[{j}]"
        if isinstance(s, str):
            s = {"path": s}
        s = _mapping(source, key, s, ("path", "label", "overrides"))
        path = s.get("path")
        if not isinstance(path, str) or not path:
            _fail(source, f"{key}.path", "expected the path of a scenario YAML")
        if not Path(path).is_file():
            _fail(source, f"{key}.path", f"no such scenario file {path!r}")
        base = load_config(path)  # its own errors name the scenario file
        cfg = apply_overrides(base, common, source, "overrides")
        if plant is not None:
            cfg["plant"]["type"] = plant
        cfg = apply_overrides(cfg, s.get("overrides"), source, f"{key}.overrides")
        cfg = validate_config(cfg, f"{source}: {key} ({path} with overrides)")
        label = s.get("label", cfg["name"])
        if not isinstance(label, str) or not label:
            _fail(source, f"{key}.label", "expected a non-empty string")
        out.append(ScenarioSpec(label, path, cfg))
    labels = [s.label for s in out]
    for lab in labels:
        if labels.count(lab) > 1:
            _fail(source, "scenarios", f"label {lab!r} appears twice (give a label)")
    return tuple(out)


def validate_study(data, source: str = "<study>", *, name_default: str = "study") -> Study:
    """Validate a parsed study mapping; see the module docstring for the schema.

    Parameters
    ----------
    data : mapping
        Parsed YAML.
    source : str
        The file name used in error messages.
    name_default : str
        Study name when the file gives none (the file stem).

    Raises
    ------
    ConfigError
        Naming ``source`` and the offending key.
    """
    from tfvs_cli.control.registry import method_parameters

    data = _mapping(source, "", data, TOP_KEYS)
    name = data.get("name", name_default)
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        _fail(source, "name", f"expected a folder-safe name, got {name!r}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        _fail(source, "description", "expected a string")
    plant = data.get("plant")
    if plant is not None:
        _choice(source, "plant", plant, ("free", "arm"))
    common = _mapping(source, "overrides", data.get("overrides"))
    if "scenarios" not in data:
        _fail(source, "scenarios", "missing")
    if "methods" not in data:
        _fail(source, "methods", "missing")
    scenarios = _scenarios(source, data["scenarios"], common, plant)
    methods = _methods(source, data["methods"])
    pert = data.get("perturbation", {"type": "none"})
    plist = pert if isinstance(pert, list) else [pert]
    if not plist:
        _fail(source, "perturbation", "empty list")
    perts, level_lists = [], []
    for j, p in enumerate(plist):
        key = "perturbation" if not isinstance(pert, list) else f"perturbation[{j}]"
        pr, lv = _perturbation(source, key, p)
        perts.append(pr)
        level_lists.append(lv)
    kinds = [p["type"] for p in perts]
    for k in kinds:
        if k != "none" and kinds.count(k) > 1:
            _fail(source, "perturbation", f"type {k} appears twice")
    levels = _product(level_lists)
    level_columns = tuple(dict.fromkeys(c for lv in levels for c in lv.columns))
    extra_columns = tuple(dict.fromkeys(c for lv in levels for c in lv.extra))
    seeds = _seeds(source, data.get("seeds"))

    # Every method on every scenario: overrides valid, controller parameters accepted.
    for sc in scenarios:
        for m in methods:
            key = f"methods[{m.label}].overrides"
            cfg = apply_overrides(sc.cfg, m.overrides, source, key)
            cfg = validate_config(cfg, f"{source}: {key} (on {sc.path})")
            params = cfg["controller"]["params"].get(m.method, {})
            if not isinstance(params, dict):
                _fail(source, f"controller.params.{m.method}", f"expected a mapping (from "
                      f"{sc.path} or the overrides)")
            accepted = method_parameters(m.method)
            for pname in params:
                if pname not in accepted:
                    _fail(source, f"controller.params.{m.method}.{pname}",
                          f"unknown parameter for method {m.method} (from {sc.path} or the "
                          f"overrides); accepted: {', '.join(accepted)}")
            for lv in levels:
                validate_config(apply_overrides(cfg, lv.overrides, source, "perturbation"),
                                f"{source}: perturbation {lv.columns} (on {sc.path})")

    out_dir = data.get("output", f"reports/{name}")
    if not isinstance(out_dir, str) or not out_dir:
        _fail(source, "output", "expected a folder path")
    ex = _mapping(source, "executor", data.get("executor"),
                  ("type", "workers", "scheduler", "reuse_seed_free"))
    executor = {"type": ex.get("type", "processes"), "workers": ex.get("workers"),
                "scheduler": ex.get("scheduler"),
                "reuse_seed_free": ex.get("reuse_seed_free", True)}
    if not isinstance(executor["reuse_seed_free"], bool):
        _fail(source, "executor.reuse_seed_free", "expected true or false")
    _choice(source, "executor.type", executor["type"], EXECUTORS)
    w = executor["workers"]
    if w is not None and (not isinstance(w, int) or isinstance(w, bool) or w < 1):
        _fail(source, "executor.workers", f"expected an integer >= 1, got {w!r}")
    sch = executor["scheduler"]
    if sch is not None and not (isinstance(sch, str) and "://" in sch):
        _fail(source, "executor.scheduler", f"expected an address such as tcp://HOST:PORT, "
              f"got {sch!r}")
    fig = _mapping(source, "figures", data.get("figures"), ("enabled", "keep", "match"))
    figures = {"enabled": fig.get("enabled", True), "keep": fig.get("keep", "first_seed"),
               "match": _mapping(source, "figures.match", fig.get("match"))}
    if not isinstance(figures["enabled"], bool):
        _fail(source, "figures.enabled", "expected true or false")
    _choice(source, "figures.keep", figures["keep"], ("first_seed", "all", "none"))
    for k in figures["match"]:
        known = ("scenario", "method", "seed") + level_columns + extra_columns
        if k not in known:
            _fail(source, f"figures.match.{k}", f"not a study column; columns: "
                  f"{', '.join(known)}")
    report = _report(source, data.get("report"), kinds[0], level_columns, methods)
    return Study(name, desc, source, scenarios, methods, tuple(perts), tuple(levels),
                 level_columns, extra_columns, seeds, Path(out_dir), executor, figures, report,
                 copy.deepcopy(data))


def _report(source, value, kind, level_columns, methods) -> dict:
    r = _mapping(source, "report", value, ("metrics", "paper", "errors_over", "pivot"))
    errors_over = _choice(source, "report.errors_over", r.get("errors_over", "completed"),
                          ("completed", "all"))
    metrics = r.get("metrics", DEFAULT_METRICS[kind])
    if not isinstance(metrics, list) or not metrics or not all(isinstance(m, str)
                                                                for m in metrics):
        _fail(source, "report.metrics", "expected a list of metric names")
    from tfvs_cli.studies.metrics import METRIC_COLUMNS

    for j, m in enumerate(metrics):
        if m not in METRIC_COLUMNS + ("success_rate",):
            _fail(source, f"report.metrics[{j}]", f"unknown metric {m!r}; known: "
                  f"{', '.join(METRIC_COLUMNS)}")
    paper = r.get("paper")
    if paper is not None:
        paper = _mapping(source, "report.paper", paper, ("match", "values", "ratio_to", "note"))
        match = _mapping(source, "report.paper.match", paper.get("match"))
        for k in match:
            if k not in level_columns + ("scenario",):
                _fail(source, f"report.paper.match.{k}", "not a study column")
        values = _mapping(source, "report.paper.values", paper.get("values"))
        labels = [m.label for m in methods]
        for lab, vals in values.items():
            if lab not in labels:
                _fail(source, f"report.paper.values.{lab}", f"not a method label of this "
                      f"study ({', '.join(labels)})")
            vals = _mapping(source, f"report.paper.values.{lab}", vals)
            for mk, mv in vals.items():
                if mk not in METRIC_COLUMNS:
                    _fail(source, f"report.paper.values.{lab}.{mk}", "unknown metric")
                _number(source, f"report.paper.values.{lab}.{mk}", mv)
        ratio_to = paper.get("ratio_to")
        if ratio_to is not None and ratio_to not in labels:
            _fail(source, "report.paper.ratio_to", f"not a method label ({', '.join(labels)})")
        note = paper.get("note", "")
        if not isinstance(note, str):
            _fail(source, "report.paper.note", "expected a string")
        paper = {"match": match, "values": values, "ratio_to": ratio_to, "note": note}
    pivot = r.get("pivot")
    if pivot is not None:
        pivot = _mapping(source, "report.pivot", pivot, ("columns", "values"))
        if pivot.get("columns") not in level_columns:
            _fail(source, "report.pivot.columns", f"expected a level column "
                  f"({', '.join(level_columns) or 'none'}), got {pivot.get('columns')!r}")
        vals = pivot.get("values")
        if not isinstance(vals, list) or not vals:
            _fail(source, "report.pivot.values", "expected a list of metric names")
        for j, m in enumerate(vals):
            if m not in METRIC_COLUMNS + ("success_rate",):
                _fail(source, f"report.pivot.values[{j}]", f"unknown metric {m!r}")
        pivot = {"columns": pivot["columns"], "values": list(vals)}
    return {"metrics": list(metrics), "paper": paper, "errors_over": errors_over,
            "pivot": pivot}


def load_study(path: str | os.PathLike) -> Study:
    """Read and validate a study YAML; raises ConfigError naming the file and the key."""
    path = Path(path)
    return validate_study(read_yaml(path, "study file"), str(path), name_default=path.stem)


# --- expansion into runs -----------------------------------------------------------------


def _draw(spec, seed: int) -> tuple[float, ...]:
    _, draw, scale = spec
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(STREAM_PERTURBATION + 1)
                                [STREAM_PERTURBATION])
    scale = np.asarray(scale, float)
    if draw == "random_signs":
        d = np.where(rng.random(len(scale)) < 0.5, -1.0, 1.0) * scale
    else:
        d = rng.uniform(-1.0, 1.0, len(scale)) * scale
    return tuple(float(x) for x in d)


def run_id(cfg: dict, method: str, pose_delta) -> str:
    """Hash of (resolved scenario config incl. seed, controller, injected pose error)."""
    blob = json.dumps({"cfg": cfg, "method": method, "pose_delta": pose_delta},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def expand_runs(study: Study) -> list[dict]:
    """All runs of a study in a fixed order: scenarios x methods x levels x seeds.

    Returns
    -------
    list of dict
        Picklable run specifications with keys ``run_id``, ``study``, ``scenario``,
        ``method`` (label), ``controller``, ``seed``, ``levels`` (table columns), ``cfg``
        (validated scenario), ``pose_delta`` (None or 6 numbers: theta-u deg, fractions),
        ``keep_trajectory``, ``twin_key`` (:func:`seed_free_key`).
    """
    runs, seen = [], {}
    for sc in study.scenarios:
        for m in study.methods:
            base = apply_overrides(sc.cfg, m.overrides, study.source, "methods")
            for lv in study.levels:
                for i, seed in enumerate(study.seeds):
                    cfg = apply_overrides(base, lv.overrides, study.source, "perturbation")
                    cfg["seed"] = seed
                    cols = {**lv.columns, **lv.extra}
                    pose = lv.pose_delta
                    if isinstance(pose, tuple) and pose and pose[0] == "draw":
                        pose = _draw(pose, seed)
                    if pose is not None:
                        cols.update(zip(("drot_x_deg", "drot_y_deg", "drot_z_deg",
                                         "dt_x_frac", "dt_y_frac", "dt_z_frac"), pose,
                                        strict=True))
                    if lv.K_draw is not None:
                        cfg["measurement"]["K_used"] = _coarse_K(cfg, lv.K_draw, seed)
                        cols.update(zip(("fx_used", "fy_used", "cx_used", "cy_used"),
                                        cfg["measurement"]["K_used"], strict=True))
                    cfg = validate_config(cfg, f"{study.source}: run")
                    rid = run_id(cfg, m.method, None if pose is None else list(pose))
                    row = {"scenario": sc.label, "method": m.label, "seed": seed, **cols}
                    if rid in seen:
                        raise ConfigError(f"{study.source}: methods/perturbation: runs {row} "
                                          f"and {seen[rid]} are identical")
                    seen[rid] = row
                    keep = _keep(study, row, i)
                    pd_list = None if pose is None else list(pose)
                    runs.append({"run_id": rid, "study": study.name, "scenario": sc.label,
                                 "method": m.label, "controller": m.method, "seed": seed,
                                 "levels": cols, "cfg": cfg, "pose_delta": pd_list,
                                 "keep_trajectory": keep,
                                 "twin_key": seed_free_key(cfg, m.method, pd_list)})
    return runs


def seed_free_key(cfg: dict, method: str, pose_delta) -> str | None:
    """For a run that draws no random number (points mode without pixel noise; the pose
    error, if any, fixed), the id it shares with the same run under any other seed; else
    None. Such runs give the same numbers whatever the seed (checked by the tests)."""
    m = cfg["measurement"]
    if cfg["camera"]["mode"] != "points" or m["pixel_noise_std"] != 0 \
            or (m["desired_noise_std"] or 0) != 0:
        return None
    return run_id({**cfg, "seed": None}, method, pose_delta)


def _keep(study: Study, row: dict, seed_index: int) -> bool:
    fig = study.figures
    if not fig["enabled"] or fig["keep"] == "none":
        return False
    if fig["keep"] == "first_seed" and seed_index != 0:
        return False
    return all(row.get(k) == v for k, v in fig["match"].items())


def _coarse_K(cfg: dict, K_draw, seed: int) -> list[float]:
    delta, pp = K_draw
    if isinstance(delta, tuple) and delta and delta[0] == "draw":
        delta = _draw(delta, seed)
    cam = cfg["camera"]
    if pp == "centre":
        cx, cy = cam["width"] / 2.0, cam["height"] / 2.0
    else:
        cx, cy = cam["cx"], cam["cy"]
    return [cam["fx"] * (1.0 + delta[0]), cam["fy"] * (1.0 + delta[1]), cx, cy]
