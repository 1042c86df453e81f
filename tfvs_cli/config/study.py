"""Study configuration: a frozen model of a study file, validated in full before anything
runs.

A study YAML (``configs/studies/<name>.yaml``) names base scenarios, per-scenario overrides,
methods, one or more perturbations and a number of seeds. :func:`load_study` validates all
of it up front (every scenario file is read, every override applied and the result
validated by the scenario model, every controller parameter checked) so that a bad study
fails with one :class:`~tfvs_cli.errors.ConfigError` naming the study file and the key.
:func:`tfvs_cli.studies.spec.expand_runs` turns a :class:`Study` into its runs.

Schema (defaults in brackets)::

    name: str                    [file stem]
    description: str             [""]
    scenarios:                   list, >= 1; a path string or a mapping
      - path: ../scenarios/general_motion.yaml   (relative to the study file's folder;
                                 if not found there, to the working directory)
        label: str               [the scenario's name]
        overrides: {dotted.key: value}                [{}]
    overrides: {dotted.key: value}   applied to every scenario, before its own   [{}]
    plant: free | arm            shorthand for the override plant.type           [null]
    methods:                     list, >= 1: a method name, "all", or a variant
      - proposed
      - {label: proposed-real, method: proposed, overrides: {reference.real_points: true}}
      - {label: recommended, method: proposed, preset: recommended}   (scenario.PRESETS)
    perturbation:                a mapping or a list of mappings (their levels are crossed)
      type: none | pixel_noise | coarse_pose | coarse_K | real_points | initial_rotation
      ...                        the kind's keys, see tfvs_cli.config.perturbations
    seeds: 1 | [0, 3, 7] | {start: 0, count: 50}                                [1]
    output: reports/<name>
    executor: {type: processes | serial | dask, workers: int [cores, <= 64],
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
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, NonNegativeInt, field_validator, model_validator

from tfvs_cli.config.base import SAFE_NAME, UNION_TAGS, Frozen, SafeName, validate
from tfvs_cli.config.columns import REPORT_METRICS
from tfvs_cli.config.io import read_yaml, resolve_input
from tfvs_cli.config.overrides import apply_dotted
from tfvs_cli.config.perturbations import Level, NoPerturbation, Perturbation, product
from tfvs_cli.config.scenario import (
    PLANT_TYPES,
    PRESETS,
    ScenarioConfig,
    load_config,
    validate_config,
)
from tfvs_cli.control.registry import METHODS
from tfvs_cli.errors import ConfigError

EXECUTORS = ("processes", "serial", "dask")
Label = SafeName  # labels name figure files
#: Bounds of a study: seeds, perturbation levels, runs, worker processes.
MAX_SEEDS, MAX_LEVELS, MAX_RUNS, MAX_WORKERS = 10_000, 2_000, 50_000, 64
Overrides = dict[str, Any]


class ScenarioEntry(Frozen):
    """One base scenario: a YAML path, a label, overrides."""

    path: Annotated[str, Field(min_length=1)]
    label: Label | None = None
    overrides: Overrides = {}


class MethodEntry(Frozen):
    """One compared method: a controller with a label, a preset and scenario overrides."""

    method: Literal[METHODS]
    label: Label | None = None
    preset: Literal[tuple(PRESETS)] | None = None
    overrides: Overrides = {}


UNION_TAGS["seeds"] = {"values"}  # ``seeds: [..]`` is read as ``seeds.values``


class Seeds(Frozen):
    """``seeds``: a count (``start`` .. ``start + count - 1``) or explicit ``values``."""

    start: NonNegativeInt = 0
    count: Annotated[int, Field(ge=1, le=MAX_SEEDS)] = 1
    values: Annotated[list[Annotated[int, Field(ge=0, le=2**63 - 1)]],
                      Field(min_length=1, max_length=MAX_SEEDS)] | None = None


class ExecutorConfig(Frozen):
    """``executor``: how the runs are spread. The Dask scheduler's address is not a study
    key: a shared study file must not decide where pickles are sent (``--scheduler`` or the
    environment variable ``TFVS_DASK_SCHEDULER``)."""

    type: Literal[EXECUTORS] = "processes"
    workers: Annotated[int, Field(ge=1, le=MAX_WORKERS)] | None = None
    reuse_seed_free: bool = True

    @model_validator(mode="before")
    @classmethod
    def _no_address(cls, v):
        if isinstance(v, dict) and "scheduler" in v:
            raise ValueError("scheduler: the Dask address comes from --scheduler or "
                             "TFVS_DASK_SCHEDULER on the command line, not from a study file")
        return v


class FiguresConfig(Frozen):
    enabled: bool = True
    keep: Literal["first_seed", "all", "none"] = "first_seed"
    match: dict[str, Any] = {}


class PaperConfig(Frozen):
    match: dict[str, Any] = {}
    values: dict[str, dict[str, float]] = {}
    ratio_to: str | None = None
    note: str = ""


class PivotConfig(Frozen):
    columns: str
    values: Annotated[list[Literal[REPORT_METRICS]], Field(min_length=1)]


class ReportConfig(Frozen):
    metrics: Annotated[list[Literal[REPORT_METRICS]], Field(min_length=1)] | None = None
    errors_over: Literal["completed", "all"] = "completed"
    pivot: PivotConfig | None = None
    paper: PaperConfig | None = None


def method_short_forms(v):
    """``methods`` entries as mappings: a name becomes ``{method: name}``, ``all`` every
    method (before validation, so that an error names the real key)."""
    if not isinstance(v, list):
        return v
    out = []
    for x in v:
        if x == "all":
            out += [{"method": m} for m in METHODS]
        else:
            out.append({"method": x} if isinstance(x, str) else x)
    return out


def seed_short_forms(v):
    """``seeds: 50`` is ``{count: 50}``, ``seeds: [0, 3]`` is ``{values: [0, 3]}``."""
    if isinstance(v, int) and not isinstance(v, bool):
        return {"count": v}
    return {"values": v} if isinstance(v, list) else v


class StudyFile(Frozen):
    """A study file as written (see the module docstring)."""

    name: SafeName | None = None
    description: str = ""
    scenarios: Annotated[list[ScenarioEntry], Field(min_length=1)]
    overrides: Overrides = {}
    plant: Literal[PLANT_TYPES] | None = None
    methods: Annotated[list[MethodEntry], Field(min_length=1)]
    perturbation: Perturbation | Annotated[list[Perturbation], Field(min_length=1)] = \
        NoPerturbation()
    seeds: Seeds = Seeds()
    # a folder under reports/ (another place only with --output on the command line)
    output: str | None = None
    executor: ExecutorConfig = ExecutorConfig()
    figures: FiguresConfig = FiguresConfig()
    report: ReportConfig = ReportConfig()

    @field_validator("perturbation", mode="before")
    @classmethod
    def _kind_name(cls, v):
        return {"type": v} if isinstance(v, str) else v

    # Short forms become mappings before validation, so that an error names the real key.
    @field_validator("scenarios", mode="before")
    @classmethod
    def _paths(cls, v):
        return [{"path": x} if isinstance(x, str) else x for x in v] if isinstance(v, list) \
            else v

    _names = field_validator("methods", mode="before")(classmethod(
        lambda cls, v: method_short_forms(v)))
    _seed_forms = field_validator("seeds", mode="before")(classmethod(
        lambda cls, v: seed_short_forms(v)))


@dataclass(frozen=True, eq=False)
class MethodSpec:
    """One compared method: a label, the controller name, and scenario overrides."""

    label: str
    method: str
    overrides: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class ScenarioSpec:
    """One base scenario of a study, overrides applied and validated."""

    label: str
    path: str
    cfg: ScenarioConfig


@dataclass(frozen=True, eq=False)
class Study:
    """A validated study."""

    name: str
    description: str
    source: str
    scenarios: tuple
    methods: tuple
    perturbations: tuple  # of perturbation models
    levels: tuple  # of Level (the product over perturbations)
    level_columns: tuple
    extra_columns: tuple  # per-run descriptive level columns (not table groups)
    seeds: tuple
    output: Path
    executor: ExecutorConfig
    figures: FiguresConfig
    report: dict
    raw: dict  # the study mapping as read, for the output folder

    @property
    def n_runs(self) -> int:
        return len(self.scenarios) * len(self.methods) * len(self.levels) * len(self.seeds)

    @property
    def kind(self) -> str:
        """The first perturbation type (decides the default table columns and figures)."""
        return self.perturbations[0].type


def _fail(source: str, key: str, msg: str):
    raise ConfigError(f"{source}: {key}: {msg}")


def _seeds(source, value: Seeds) -> tuple[int, ...]:
    if value.values is not None:
        if len(set(value.values)) != len(value.values):
            _fail(source, "seeds", "repeated seed")
        return tuple(value.values)
    return tuple(range(value.start, value.start + value.count))


def _methods(source, entries) -> tuple[MethodSpec, ...]:
    out: list[MethodSpec] = []
    for m in entries:
        ovr = dict(m.overrides)
        if m.preset is not None:  # the preset's keys, then the variant's own on top
            ovr = {"preset": m.preset, **PRESETS[m.preset], **ovr}
        out.append(MethodSpec(m.label or m.method, m.method, ovr))
    labels = [m.label for m in out]
    for lab in labels:
        if labels.count(lab) > 1:
            _fail(source, "methods", f"label {lab!r} appears twice")
    return tuple(out)


def apply_overrides(cfg: ScenarioConfig, overrides: dict, source: str, key: str) -> dict:
    """The mapping of ``cfg`` with dotted ``overrides`` set (validate it to use it)."""
    return apply_dotted(cfg.dump(), overrides, source, key)


def _scenarios(source, entries, common: dict, plant, base_dir) -> tuple[ScenarioSpec, ...]:
    out = []
    for j, s in enumerate(entries):
        key = f"scenarios[{j}]"
        path = resolve_input(s.path, base_dir)
        if not Path(path).is_file():
            _fail(source, f"{key}.path", f"no such scenario file {s.path!r}"
                  + (" (neither beside the study file nor in the working directory)"
                     if base_dir is not None else ""))
        base = load_config(path)  # its own errors name the scenario file
        data = apply_overrides(base, common, source, "overrides")
        validate_config(data, f"{source} (on {path})", "overrides")
        if plant is not None:
            data["plant"]["type"] = plant
        data = apply_dotted(data, s.overrides, source, f"{key}.overrides")
        cfg = validate_config(data, f"{source} (on {path})", f"{key}.overrides")
        out.append(ScenarioSpec(s.label or cfg.name, path, cfg))
    labels = [s.label for s in out]
    for lab in labels:
        if labels.count(lab) > 1:
            _fail(source, "scenarios", f"label {lab!r} appears twice (give a label)")
    return tuple(out)


def validate_study(data, source: str = "<study>", *, name_default: str = "study",
                   base_dir: str | os.PathLike | None = None) -> Study:
    """Validate a parsed study mapping; see the module docstring for the schema.

    ``base_dir`` is the study file's folder, against which relative scenario paths resolve
    (:func:`~tfvs_cli.config.io.resolve_input`); None: the working directory.

    Raises
    ------
    ConfigError
        Naming ``source`` and the offending key.
    """
    f = validate(StudyFile, data, source)
    name = f.name or name_default
    scenarios = _scenarios(source, f.scenarios, f.overrides, f.plant, base_dir)
    methods = _methods(source, f.methods)
    perts = f.perturbation if isinstance(f.perturbation, list) else [f.perturbation]
    kinds = [p.type for p in perts]
    for k in kinds:
        if k != "none" and kinds.count(k) > 1:
            _fail(source, "perturbation", f"type {k} appears twice")
    level_lists = []
    for j, p in enumerate(perts):
        try:
            level_lists.append(p.levels())
        except ValueError as exc:
            key = "perturbation" if not isinstance(f.perturbation, list) else \
                f"perturbation[{j}]"
            sub, _, msg = str(exc).partition(": ")  # "patterns: ..." names the key
            _fail(source, f"{key}.{sub}" if msg and sub.isidentifier() else key,
                  msg if msg and sub.isidentifier() else str(exc))
    n_levels = 1
    for lv in level_lists:
        n_levels *= len(lv)
    if n_levels > MAX_LEVELS:
        _fail(source, "perturbation", f"{n_levels} perturbation levels; at most {MAX_LEVELS}")
    levels = product(level_lists)
    level_columns = tuple(dict.fromkeys(c for lv in levels for c in lv.columns))
    extra_columns = tuple(dict.fromkeys(c for lv in levels for c in lv.extra))
    seeds = _seeds(source, f.seeds)
    n_runs = len(scenarios) * len(methods) * len(levels) * len(seeds)
    if n_runs > MAX_RUNS:
        _fail(source, "seeds", f"the study has {n_runs} runs (scenarios x methods x levels x "
              f"seeds); at most {MAX_RUNS}")

    # Every method on every scenario and level: overrides valid, parameters accepted.
    for sc in scenarios:
        for m in methods:
            key = f"methods[{m.label}].overrides"
            data_m = apply_overrides(sc.cfg, m.overrides, source, key)
            cfg = validate_config(data_m, f"{source} (on {sc.path})", key)
            for lv in levels:
                validate_config(apply_overrides(cfg, lv.overrides, source, "perturbation"),
                                f"{source} (on {sc.path}, level {lv.columns})", "perturbation")

    for k in f.figures.match:
        known = ("scenario", "method", "seed") + level_columns + extra_columns
        if k not in known:
            _fail(source, f"figures.match.{k}", f"not a study column; columns: "
                  f"{', '.join(known)}")
    report = _report(source, f.report, perts[0], level_columns, methods)
    return Study(name, f.description, source, scenarios, methods, tuple(perts), tuple(levels),
                 level_columns, extra_columns, seeds, _output(source, f.output, name),
                 f.executor, f.figures, report, copy.deepcopy(data))


#: Where study outputs go unless ``--output`` says otherwise.
REPORTS_ROOT = "reports"


def _output(source, output, name: str) -> Path:
    """The study's output folder: a relative path under ``reports/`` whose parts are safe
    names. A folder elsewhere is chosen on the command line (``--output``), not in a study
    file that may come from someone else."""
    if output is None:
        return Path(REPORTS_ROOT) / name
    p = Path(output)
    parts = p.parts
    if (not output or p.is_absolute() or not parts or parts[0] != REPORTS_ROOT or len(parts) < 2
            or any(not SAFE_NAME.match(x) or ".." in x for x in parts)):
        _fail(source, "output", f"must be a folder under {REPORTS_ROOT}/ such as "
              f"{REPORTS_ROOT}/{name} (elsewhere: tfvs evaluate --output DIR), got {output!r}")
    return p


def _report(source, r: ReportConfig, first, level_columns, methods) -> dict:
    labels = [m.label for m in methods]
    paper = None
    if r.paper is not None:
        for k in r.paper.match:
            if k not in level_columns + ("scenario",):
                _fail(source, f"report.paper.match.{k}", "not a study column")
        for lab, vals in r.paper.values.items():
            if lab not in labels:
                _fail(source, f"report.paper.values.{lab}", f"not a method label of this "
                      f"study ({', '.join(labels)})")
            for mk in vals:
                if mk not in REPORT_METRICS:
                    _fail(source, f"report.paper.values.{lab}.{mk}", "unknown metric")
        if r.paper.ratio_to is not None and r.paper.ratio_to not in labels:
            _fail(source, "report.paper.ratio_to", f"not a method label ({', '.join(labels)})")
        paper = r.paper.model_dump()
    pivot = None
    if r.pivot is not None:
        if r.pivot.columns not in level_columns:
            _fail(source, "report.pivot.columns", f"expected a level column "
                  f"({', '.join(level_columns) or 'none'}), got {r.pivot.columns!r}")
        pivot = r.pivot.model_dump()
    return {"metrics": list(r.metrics or first.default_metrics), "paper": paper,
            "errors_over": r.errors_over, "pivot": pivot}


def load_study(path: str | os.PathLike) -> Study:
    """Read and validate a study YAML; raises ConfigError naming the file and the key."""
    path = Path(path)
    return validate_study(read_yaml(path, "study file"), str(path), name_default=path.stem,
                          base_dir=path.parent)


__all__ = ["EXECUTORS", "Level", "MethodSpec", "ScenarioSpec", "Study", "StudyFile",
           "apply_overrides", "load_study", "validate_study"]
