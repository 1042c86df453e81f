"""Hostile inputs for ``tests/test_hostile.py``: cases generated from the shipped configs.

Each :class:`Case` has an id (``group:detail``, e.g. ``scenario-type:camera.fx=str``), a
category (1-6, see :data:`CATEGORIES`) and a ``build`` function. ``build(sb)`` writes the
hostile input into a :class:`Sandbox` (a tmp working directory holding copies of ``configs/``
and of one small recorded dataset, its reference and a run log) and returns the
:class:`Call` to make: the ``tfvs`` arguments and what the one-line error must name (the file
and the dotted key).

Every case must be refused at validation: exit code 2, no traceback, nothing written.
Scenario cases run ``tfvs record`` on a mutated copy of a shipped scenario; study cases run
``tfvs evaluate`` on a mutated copy of a shipped study whose base is first made tiny (one
scenario, one method, one level, one seed, two frames, serial executor: :func:`shrink`), so
that a mutation the tool wrongly accepts runs for a second instead of hours; the test also
puts a guard in front of the study runner that refuses anything large, parallel, remote or
outside the sandbox.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
SCENARIOS = sorted(p.stem for p in (CONFIGS / "scenarios").glob("*.yaml"))
#: The closed-loop studies (a replay study, with ``replay:`` instead of ``scenarios:``, has its
#: own validation cases in tests/test_replay_study.py).
STUDIES = sorted(p.stem for p in (CONFIGS / "studies").glob("*.yaml")
                 if "replay" not in (yaml.safe_load(p.read_text()) or {}))

#: The fixture files every sandbox holds (relative to its working directory).
DS = "ds/gm.mcap"
REF = "ds/gm.reference.yaml"
RUN = "runs/gm.mcap"
FIXTURE_SCENARIO = "gm.yaml"

CATEGORIES = {
    1: "scenario single-key mutations",
    2: "study mutations",
    3: "names that become paths",
    4: "YAML-level",
    5: "files and options",
    6: "damaged data",
}

#: Default time limit of one case (s); the cases that could hang have a shorter one.
TIMEOUT = 20.0
HUGE_FLOAT = 1e300
HUGE_INT = 10**30
NAN = float("nan")
INF = float("inf")


# ------------------------------------------------------------------------------------------
# Cases and sandboxes
# ------------------------------------------------------------------------------------------


@dataclass
class Call:
    """What to run and what the error must name.

    ``path``: a substring naming the file (None: no file is involved, e.g. ``--out ''``);
    ``key``: alternatives, one of which must appear on the same line as ``path`` (None: a
    problem of the whole file, e.g. not UTF-8, empty, truncated, where no key exists).
    """

    argv: list[str]
    path: str | None
    key: tuple[str, ...] | None
    timeout: float = TIMEOUT
    skip: str | None = None


@dataclass
class Case:
    id: str
    category: int
    build: Callable[[Sandbox], Call]

    def __repr__(self) -> str:  # pytest shows this for failing parameters
        return f"Case({self.id})"


class Sandbox:
    """A tmp tree: ``root`` (snapshotted) and ``work`` (the cwd) with copies of the configs
    and the fixture files."""

    def __init__(self, root: Path, work: Path):
        self.root = root
        self.work = work

    def p(self, rel: str) -> Path:
        return self.work / rel

    def write(self, rel: str, content: str | bytes) -> str:
        path = self.p(rel)
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content, encoding="utf-8")
        return rel

    def read_bytes(self, rel: str) -> bytes:
        return self.p(rel).read_bytes()

    def load(self, rel: str) -> Any:
        return yaml.safe_load(self.p(rel).read_text(encoding="utf-8"))

    def abs_outside(self, name: str) -> str:
        """An absolute path (inside the sandbox root, never the real /)."""
        return str(self.root / "abs" / name)


class _NoAliases(yaml.SafeDumper):
    """Writes a repeated object out in full: the cases' YAML holds no anchors or aliases
    unless a case puts them there on purpose."""

    def ignore_aliases(self, data):
        return True


def dump(data) -> str:
    return yaml.dump(data, Dumper=_NoAliases, sort_keys=False, width=100, allow_unicode=True)


def dotted(keys) -> str:
    return ".".join(str(k) for k in keys)


def set_path(data: dict, keys, value) -> dict:
    node = data
    for k in keys[:-1]:
        if not isinstance(node.get(k), dict):
            node[k] = {}
        node = node[k]
    node[keys[-1]] = value
    return data


def del_path(data: dict, keys) -> dict:
    node = data
    for k in keys[:-1]:
        node = node[k]
    node.pop(keys[-1], None)
    return data


def _resolve(value, sb: Sandbox):
    return value(sb) if callable(value) else copy.deepcopy(value)


def unique(cases: list[Case]) -> list[Case]:
    seen: dict[str, int] = {}
    for c in cases:
        if c.id in seen:
            seen[c.id] += 1
            c.id = f"{c.id}#{seen[c.id]}"
        else:
            seen[c.id] = 1
    return cases


# ------------------------------------------------------------------------------------------
# Model introspection (category 1)
# ------------------------------------------------------------------------------------------


@dataclass
class Leaf:
    keys: tuple
    kind: str  # float int bool str literal vec floatlist vecs intlist ctrlpoint other
    nullable: bool = False
    lo: float | None = None
    lo_strict: bool = False
    hi: float | None = None
    hi_strict: bool = False
    n: int | None = None  # list length, when fixed
    choices: tuple = ()
    default: Any = None


def _unwrap(tp):
    """(type, nullable, metadata) with Optional and Annotated taken apart."""
    nullable, meta = False, []
    while True:
        origin = typing.get_origin(tp)
        if origin is typing.Annotated:
            args = typing.get_args(tp)
            tp = args[0]
            meta += list(args[1:])
            continue
        if origin in (typing.Union, types.UnionType):
            args = typing.get_args(tp)
            rest = [a for a in args if a is not type(None)]
            nullable = nullable or len(rest) < len(args)
            if len(rest) == 1:
                tp = rest[0]
                continue
            return ("union", tuple(rest)), nullable, meta
        return tp, nullable, meta


def _flat_meta(meta) -> list:
    out = []
    for m in meta:
        sub = getattr(m, "metadata", None)
        if isinstance(sub, list):
            out += _flat_meta(sub)
        else:
            out.append(m)
    return out


def _exactly_n(func) -> int | None:
    """``n`` of a ``tfvs_cli.config.base.exactly(n)`` before-validator (its closure)."""
    if "exactly" not in getattr(func, "__qualname__", ""):
        return None
    for cell in func.__closure__ or ():
        v = cell.cell_contents
        if isinstance(v, int) and not isinstance(v, bool):
            return v
    return None


def _bounds(leaf: Leaf, meta) -> None:
    for m in _flat_meta(meta):
        n = _exactly_n(getattr(m, "func", None))
        if n is not None and leaf.n is None:
            leaf.n = n
        for attr, lo, strict in (("ge", True, False), ("gt", True, True), ("le", False, False),
                                 ("lt", False, True)):
            v = getattr(m, attr, None)
            if isinstance(v, int | float) and not isinstance(v, bool):
                if lo:
                    leaf.lo, leaf.lo_strict = float(v), strict
                else:
                    leaf.hi, leaf.hi_strict = float(v), strict
        for attr in ("min_length", "max_length"):
            v = getattr(m, attr, None)
            if isinstance(v, int) and attr == "max_length" and leaf.n is None:
                leaf.n = v


def model_leaves(model, prefix=()) -> list[Leaf]:
    """Every leaf key of a pydantic model (nested models walked, aliases as keys)."""
    from pydantic import BaseModel

    out = []
    for name, f in model.model_fields.items():
        key = f.alias or name
        keys = prefix + (key,)
        tp, nullable, meta = _unwrap(f.annotation)
        meta = list(f.metadata) + meta
        default = f.default
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            out += model_leaves(tp, keys)
            continue
        leaf = Leaf(keys, "other", nullable, default=default)
        _bounds(leaf, meta)
        if isinstance(tp, tuple) and tp[0] == "union":
            lits = [a for a in tp[1] if typing.get_origin(a) is typing.Literal]
            leaf.kind = "ctrlpoint" if lits else "other"
        elif typing.get_origin(tp) is typing.Literal:
            leaf.kind, leaf.choices = "literal", typing.get_args(tp)
        elif tp is bool:
            leaf.kind = "bool"
        elif tp is int:
            leaf.kind = "int"
        elif tp is float:
            leaf.kind = "float"
        elif tp is str:
            leaf.kind = "str"
        elif typing.get_origin(tp) is list:
            (item,) = typing.get_args(tp)
            itp, _, imeta = _unwrap(item)
            if typing.get_origin(itp) is list:
                leaf.kind = "vecs"
            elif itp is int:
                leaf.kind = "intlist"
            else:
                leaf.kind = "floatlist"
                sub = Leaf(keys, "float")
                _bounds(sub, imeta)
                leaf.lo, leaf.lo_strict = sub.lo, sub.lo_strict
                leaf.hi, leaf.hi_strict = None, False
            if leaf.n is None and isinstance(default, list):
                leaf.n = len(default)
            if leaf.n is None and leaf.kind == "floatlist":
                leaf.n = 3
        out.append(leaf)
    return out


def _below(leaf: Leaf):
    """(label, value) out of range below the lower bound."""
    if leaf.lo is None:
        return []
    out = []
    if leaf.lo >= 0:
        out.append(("neg", -1 if leaf.kind == "int" else -1.0))
        if leaf.lo > 0 or leaf.lo_strict:
            out.append(("zero", 0 if leaf.kind == "int" else 0.0))
    else:
        out.append(("below", int(leaf.lo) - 1 if leaf.kind == "int" else leaf.lo - 1.0))
    return out


def _above(leaf: Leaf):
    if leaf.hi is None:
        return []
    if leaf.kind == "int":
        return [("above", int(leaf.hi) + 1)]
    return [("above", leaf.hi if leaf.hi_strict else leaf.hi + 1.0)]


def leaf_mutations(leaf: Leaf) -> list[tuple[str, str, Any]]:
    """(group, label, value) of the wrong values of one leaf."""
    k = leaf.kind
    out: list[tuple[str, str, Any]] = []
    null = [] if leaf.nullable else [("null", "null", None)]
    if k in ("float", "int"):
        out += [("type", "str", "abc"), ("type", "list", [1]), ("type", "mapping", {"a": 1}),
                ("type", "bool", True)]
        if k == "int":
            out += [("type", "float", 1.5)]
        out += [("range", lbl, v) for lbl, v in _below(leaf) + _above(leaf)]
        out += [("range", "huge", HUGE_INT if k == "int" else HUGE_FLOAT)]
        if k == "float":
            out += [("range", "nan", NAN), ("range", "inf", INF)]
            if leaf.lo is None:
                out += [("range", "-inf", -INF)]
    elif k == "bool":
        out += [("type", "str", "abc"), ("type", "int", 1), ("type", "list", [True]),
                ("type", "mapping", {"a": 1})]
    elif k == "str":
        out += [("type", "int", 1), ("type", "list", ["a"]), ("type", "mapping", {"a": 1}),
                ("type", "bool", True)]
    elif k == "literal":
        out += [("type", "foo", "foo"), ("type", "int", 1), ("type", "list", [leaf.choices[0]]),
                ("type", "mapping", {"a": 1})]
        if isinstance(leaf.choices[0], str):
            out += [("type", "upper", leaf.choices[0].upper() + "X")]
    elif k == "ctrlpoint":
        out += [("type", "foo", "foo"), ("range", "neg", -1), ("type", "float", 1.5),
                ("range", "huge", 10_000), ("type", "list", [0])]
    elif k == "floatlist":
        n = leaf.n or 3
        good = [1.0] * n
        out += [("vec", "str", "abc"), ("vec", "scalar", 1.0), ("vec", "mapping", {"a": 1}),
                ("vec", "short", good[:-1]), ("vec", "long", good + [1.0]), ("vec", "empty", []),
                ("vec", "item-str", ["a"] + good[1:]), ("vec", "nested", [good]),
                ("vec", "item-nan", [NAN] + good[1:]), ("vec", "item-inf", [INF] + good[1:]),
                ("vec", "item-huge", [HUGE_FLOAT] + good[1:])]
        if leaf.lo is not None and leaf.lo >= 0:
            out += [("vec", "item-neg", [-1.0] + good[1:]), ("vec", "item-zero", [0.0] + good[1:])]
        elif leaf.keys[-1] == "n_ref":
            out += [("vec", "zero", [0.0] * n)]
    elif k == "intlist":
        out += [("vec", "short", [0, 1]), ("vec", "item-neg", [-1, 0, 1]),
                ("vec", "item-str", [0, 1, "a"]), ("vec", "item-float", [0, 1, 2.5]),
                ("vec", "out-of-scene", [0, 1, 100]), ("vec", "str", "abc")]
    elif k == "vecs":
        pts = copy.deepcopy(leaf.default) if isinstance(leaf.default, list) else [[0.0] * 3] * 9
        out += [("vec", "str", "abc"), ("vec", "mapping", {"a": 1}), ("vec", "few", pts[:7]),
                ("vec", "item-short", [pts[0][:2]] + pts[1:]),
                ("vec", "item-nan", [[NAN, 0.0, 0.0]] + pts[1:]),
                ("vec", "item-inf", [[0.0, INF, 0.0]] + pts[1:]),
                ("vec", "item-str", [["a", 0.0, 0.0]] + pts[1:]),
                ("vec", "too-many", [[0.001 * i, 0.0, 0.0] for i in range(1001)])]
    else:
        out += [("type", "mapping", {"a": 1}), ("type", "list", [[]])]
    return [(g, lbl, v) for g, lbl, v in out] + null


# ------------------------------------------------------------------------------------------
# Category 1: scenario mutations
# ------------------------------------------------------------------------------------------


def scenario_case(cid: str, category: int, scen: str, keys, value, key=None, *,
                  delete=False) -> Case:
    """``tfvs record`` on ``configs/scenarios/<scen>.yaml`` with ``keys`` set to ``value``."""

    def build(sb: Sandbox) -> Call:
        rel = f"configs/scenarios/{scen}.yaml"
        data = sb.load(rel)
        if delete:
            del_path(data, keys)
        else:
            set_path(data, keys, _resolve(value, sb))
        sb.write(rel, dump(data))
        return Call(["record", rel], rel, key or (dotted(keys),))

    return Case(cid, category, build)


def category1() -> list[Case]:
    from tfvs_cli.config.controllers import PARAMS
    from tfvs_cli.config.scenario import ScenarioConfig

    cases = []
    i = 0

    def nxt() -> str:
        nonlocal i
        i += 1
        return SCENARIOS[i % len(SCENARIOS)]

    for leaf in model_leaves(ScenarioConfig):
        if leaf.keys[:2] == ("controller", "params"):
            continue  # below, per method
        for group, label, value in leaf_mutations(leaf):
            cases.append(scenario_case(f"scenario-{group}:{dotted(leaf.keys)}={label}", 1, nxt(),
                                       leaf.keys, value))
    # every controller's parameters: wrong types, NaN, negative and zero gains, unknown ones
    for method, model in PARAMS.items():
        for leaf in model_leaves(model, ("controller", "params", method)):
            for group, label, value in leaf_mutations(leaf):
                if group == "type" and label in ("list", "mapping") and leaf.kind == "float":
                    continue  # covered by the other leaves; keeps the module fast
                cases.append(scenario_case(f"scenario-gain:{dotted(leaf.keys)}={label}", 1, nxt(),
                                           leaf.keys, value))
        cases.append(scenario_case(f"scenario-unknown:controller.params.{method}.nope", 1,
                                   nxt(), ("controller", "params", method, "nope"), 1))
        cases.append(scenario_case(f"scenario-type:controller.params.{method}=list", 1,
                                   nxt(), ("controller", "params", method), [1]))
    cases.append(scenario_case("scenario-unknown:controller.params.foo", 1, nxt(),
                               ("controller", "params", "foo"), {"k": 1.0}))
    cases.append(scenario_case("scenario-unknown:controller.params.Proposed", 1, nxt(),
                               ("controller", "params", "Proposed"), {"k1": 1.0}))
    # unknown keys at every level
    sections = sorted({lf.keys[:-1] for lf in model_leaves(ScenarioConfig)
                       if lf.keys[:2] != ("controller", "params")})
    for sec in sections:
        cases.append(scenario_case(f"scenario-unknown:{dotted(sec + ('nope',))}", 1, nxt(),
                                   sec + ("nope",), 1))
    for typo in (("cammera",), ("stop", "max_iteration"), ("camera", "FX"),
                 ("controller", "methods")):
        cases.append(scenario_case(f"scenario-unknown:{dotted(typo)}", 1, nxt(), typo, 1))
    for sec in ("scene", "camera", "desired", "initial_error", "plant", "measurement",
                "reference", "controller", "stop", "log"):
        cases.append(scenario_case(f"scenario-type:{sec}=list", 1, nxt(), (sec,), [1]))
        cases.append(scenario_case(f"scenario-type:{sec}=str", 1, nxt(), (sec,), "abc"))
    # settings that are valid alone but not together
    cross = [
        ("scene.type=textured+points", ("scene", "type"), "textured", "general_motion"),
        ("camera.cx=width", ("camera", "cx"), 640.0, "general_motion"),
        ("camera.cy=height", ("camera", "cy"), 480.0, "large_rotation"),
        ("measurement.desired_noise_std+image", ("measurement", "desired_noise_std"), 0.0,
         "textured_general_motion"),
        ("scene.points=identical", ("scene", "points"), [[0.0, 0.0, 0.0]] * 9, "general_motion"),
    ]
    for label, keys, value, scen in cross:
        cases.append(scenario_case(f"scenario-cross:{label}", 1, scen, keys, value))
    return cases


# ------------------------------------------------------------------------------------------
# Category 2 and 3: studies
# ------------------------------------------------------------------------------------------


def _shrink_pert(p):
    if isinstance(p, list):
        return [_shrink_pert(x) for x in p]
    if not isinstance(p, dict):
        return p
    p = copy.deepcopy(p)
    t = p.get("type")
    if t == "pixel_noise" and isinstance(p.get("sigma_px"), list):
        p["sigma_px"] = p["sigma_px"][:1]
    elif t == "real_points" and isinstance(p.get("values"), list):
        p["values"] = p["values"][:1]
    elif t == "initial_rotation":
        axes = p.get("axes", ["z"])[:1]
        if axes and isinstance(axes[0], dict) and axes[0].get("angles_deg"):
            axes[0] = {**axes[0], "angles_deg": axes[0]["angles_deg"][:1]}
        p["axes"] = axes
        if isinstance(p.get("angles_deg"), list):
            p["angles_deg"] = p["angles_deg"][:1]
    elif t == "latency":
        for k in ("frames", "gain_scales"):
            if isinstance(p.get(k), list):
                p[k] = p[k][:1]
    elif t in ("coarse_pose", "coarse_K") and p.get("draw", "patterns") == "patterns":
        p["include_nominal"] = False
        p["patterns"] = ["+" * (6 if t == "coarse_pose" else 2)]
    return p


def shrink(study: dict) -> dict:
    """A shipped study made tiny: its first scenario, method and level, one seed, two frames,
    serial executor, no figures, no paper or pivot tables. The validation of the mutated key
    is what the case tests; a wrongly accepted mutation then finishes in about a second."""
    d = copy.deepcopy(study)
    d["scenarios"] = d["scenarios"][:1]
    if isinstance(d["scenarios"][0], dict) and "overrides" in d["scenarios"][0]:
        d["scenarios"][0]["overrides"] = {**d["scenarios"][0]["overrides"],
                                          "stop.max_iterations": 2}
    m0 = d["methods"][0]
    d["methods"] = ["proposed" if m0 == "all" else m0]
    d["overrides"] = {**(d.get("overrides") or {}), "stop.max_iterations": 2}
    d["seeds"] = 1
    d["executor"] = {"type": "serial"}
    d["figures"] = {"enabled": False}
    d["report"] = {k: v for k, v in (d.get("report") or {}).items()
                   if k in ("metrics", "errors_over")}
    if "perturbation" in d:
        d["perturbation"] = _shrink_pert(d["perturbation"])
    return d


def study_case(cid: str, category: int, study: str, mutate: Callable, key, *,
               argv_extra=(), timeout: float = TIMEOUT, path: str | None = None) -> Case:
    """``tfvs evaluate configs/studies/<study>.yaml`` on the shrunk study mutated by
    ``mutate(data, sb)``; a string it returns is appended to the YAML text as it is."""

    def build(sb: Sandbox) -> Call:
        rel = f"configs/studies/{study}.yaml"
        data = shrink(sb.load(rel))
        tail = mutate(data, sb)
        text = dump(data) + (tail or "")
        sb.write(rel, text)
        k = None if key is None else ((key,) if isinstance(key, str) else tuple(key))
        return Call(["evaluate", rel, *argv_extra], path or rel, k, timeout)

    return Case(cid, category, build)


def setter(key, value):
    def mutate(d, sb):
        d[key] = _resolve(value, sb)

    return mutate


def category2() -> list[Case]:
    cases = []
    rr = iter(range(10**6))

    def st() -> str:
        return STUDIES[next(rr) % len(STUDIES)]

    def top(label, key, value, expect=None):
        cases.append(study_case(f"study-top:{key}={label}", 2, st(), setter(key, value),
                                expect or key))

    scen0 = "configs/scenarios/general_motion.yaml"
    for label, v in (("int", 1), ("list", ["a"]), ("empty", ""), ("slash", "a/b"),
                     ("space", "a b"), ("dots", "a..b")):
        top(label, "name", v)
    for label, v in (("list", [1]), ("mapping", {"a": 1}), ("int", 3)):
        top(label, "description", v)
    for label, v, k in (("empty", [], "scenarios"), ("str", scen0, "scenarios"),
                        ("null", None, "scenarios"), ("int-item", [1], "scenarios[0]"),
                        ("missing-file", [{"path": "configs/scenarios/nope.yaml"}],
                         "scenarios[0].path"),
                        ("unknown-key", [{"path": scen0, "foo": 1}], "scenarios[0].foo"),
                        ("empty-path", [{"path": ""}], "scenarios[0].path"),
                        ("bad-override", [{"path": scen0, "overrides": {"camera.fx": -1}}],
                         "camera.fx"),
                        ("overrides-list", [{"path": scen0, "overrides": [1]}],
                         "scenarios[0].overrides"),
                        ("empty-label", [{"path": scen0, "label": ""}], "scenarios[0].label"),
                        ("duplicate", [scen0, scen0], "scenarios"),
                        ("directory", ["configs/scenarios"], "scenarios[0]")):
        top(label, "scenarios", v, k)
    for label, v, k in (("list", [1], "overrides"), ("str", "abc", "overrides"),
                        ("empty-part", {"a..b": 1}, "overrides"),
                        ("empty-key", {"": 1}, "overrides"),
                        ("bad-value", {"camera.fx": "x"}, "camera.fx"),
                        ("unknown", {"nope.key": 1}, "nope"),
                        ("through-leaf", {"camera.fx.x": 1}, "camera.fx"),
                        ("huge-iterations", {"stop.max_iterations": 10**7}, "stop.max_iterations"),
                        ("nan-gain", {"controller.params.proposed.k1": NAN},
                         "controller.params.proposed.k1"),
                        ("zero-gain", {"controller.params.ibvs.k": 0.0},
                         "controller.params.ibvs.k"),
                        ("unknown-param", {"controller.params.proposed.nope": 1},
                         "controller.params.proposed.nope"),
                        ("bad-method", {"controller.method": "foo"}, "controller.method")):
        top(label, "overrides", v, k)
    for label, v in (("foo", "foo"), ("int", 1), ("list", ["free"])):
        top(label, "plant", v)
    for label, v, k in (("empty", [], "methods"), ("str", "proposed", "methods"),
                        ("foo", ["foo"], "methods[0]"), ("int", [1], "methods[0]"),
                        ("bad-method", [{"method": "foo"}], "methods[0].method"),
                        ("no-method", [{"label": "x"}], "methods[0].method"),
                        ("unknown-key", [{"method": "proposed", "foo": 1}], "methods[0].foo"),
                        ("empty-label", [{"method": "proposed", "label": ""}],
                         "methods[0].label"),
                        ("bad-preset", [{"method": "proposed", "preset": "foo"}],
                         "methods[0].preset"),
                        ("bad-override", [{"method": "proposed", "overrides":
                                           {"controller.params.proposed.k1": -1}}],
                         "controller.params.proposed.k1"),
                        ("unknown-param", [{"method": "ibvs", "overrides":
                                            {"controller.params.ibvs.nope": 1}}],
                         "controller.params.ibvs.nope"),
                        ("duplicate", ["proposed", "proposed"], "methods"),
                        ("all+proposed", ["all", "proposed"], "methods")):
        top(label, "methods", v, k)
    # seeds: refused by a bound, fast
    for label, v, k in (("0", 0, "seeds"), ("-1", -1, "seeds"),
                        ("10_000_000", 10_000_000, "seeds"), ("huge", HUGE_INT, "seeds"),
                        ("float", 1.5, "seeds"), ("str", "abc", "seeds"), ("bool", True, "seeds"),
                        ("null", None, "seeds"), ("empty-list", [], "seeds"),
                        ("neg-item", [-1], "seeds[0]"), ("repeated", [0, 0], "seeds"),
                        ("str-item", ["a"], "seeds[0]"),
                        ("range-neg-start", {"start": -1, "count": 2}, "seeds.start"),
                        ("range-zero-count", {"start": 0, "count": 0}, "seeds.count"),
                        ("range-10_000_000", {"start": 0, "count": 10_000_000}, "seeds.count"),
                        ("range-unknown", {"start": 0, "count": 2, "foo": 1}, "seeds.foo")):
        cases.append(study_case(f"study-seeds:seeds={label}", 2, st(), setter("seeds", v),
                                k, timeout=10.0))
    # outputs the study file must not choose
    for label, v in (("../x", "../x"), ("/abs/x", lambda sb: sb.abs_outside("x")),
                     ("empty", ""), ("int", 1), ("reports/../../x", "reports/../../x"),
                     ("dot", "."), ("list", ["reports/x"])):
        top(label, "output", v)
    # executor: bounded workers; the scheduler address comes from the command line only
    for label, v, k in (("type-foo", {"type": "foo"}, "executor.type"),
                        ("workers-0", {"type": "processes", "workers": 0}, "executor.workers"),
                        ("workers--1", {"type": "processes", "workers": -1}, "executor.workers"),
                        ("workers-1000", {"type": "processes", "workers": 1000},
                         "executor.workers"),
                        ("workers-str", {"workers": "4"}, "executor.workers"),
                        ("workers-float", {"workers": 1.5}, "executor.workers"),
                        ("unknown", {"type": "serial", "foo": 1}, "executor.foo"),
                        ("reuse-int", {"reuse_seed_free": 1}, "executor.reuse_seed_free"),
                        ("str", "serial", "executor"),
                        ("scheduler", {"type": "dask", "scheduler": "tcp://127.0.0.1:8786"},
                         "scheduler"),
                        ("scheduler-serial", {"type": "serial",
                                              "scheduler": "tcp://203.0.113.1:8786"},
                         "scheduler")):
        cases.append(study_case(f"study-exec:executor={label}", 2, st(), setter("executor", v),
                                k, timeout=10.0))
    cases.append(study_case("study-exec:scheduler=top-level", 2, st(),
                            setter("scheduler", "tcp://127.0.0.1:8786"), "scheduler"))
    cases.append(study_case("study-exec:workers=top-level", 2, st(), setter("workers", 4),
                            "workers"))
    top("unknown", "foo", 1)
    for label, v, k in (("enabled-int", {"enabled": 1}, "figures.enabled"),
                        ("keep-foo", {"keep": "foo"}, "figures.keep"),
                        ("match-unknown", {"match": {"nope": 1}}, "figures.match.nope"),
                        ("unknown", {"foo": 1}, "figures.foo"), ("str", "x", "figures")):
        cases.append(study_case(f"study-report:figures={label}", 2, st(), setter("figures", v),
                                k))
    for label, v, k in (("metric-unknown", {"metrics": ["nope"]}, "report.metrics"),
                        ("metrics-empty", {"metrics": []}, "report.metrics"),
                        ("metrics-str", {"metrics": "err_T"}, "report.metrics"),
                        ("errors_over", {"errors_over": "x"}, "report.errors_over"),
                        ("pivot-column", {"pivot": {"columns": "nope", "values": ["err_T"]}},
                         "report.pivot.columns"),
                        ("pivot-values", {"pivot": {"columns": "sigma_px", "values": []}},
                         "report.pivot"),
                        ("paper-match", {"paper": {"match": {"nope": 1}}},
                         "report.paper.match.nope"),
                        ("paper-label", {"paper": {"values": {"nolabel": {"err_T": 1.0}}}},
                         "report.paper.values.nolabel"),
                        ("paper-ratio", {"paper": {"ratio_to": "nolabel"}},
                         "report.paper.ratio_to"),
                        ("paper-value-str", {"paper": {"values": {"proposed": {"err_T": "x"}}}},
                         "report.paper.values.proposed.err_T"),
                        ("unknown", {"foo": 1}, "report.foo")):
        cases.append(study_case(f"study-report:report={label}", 2, st(), setter("report", v),
                                k))
    cases += perturbation_cases(st)
    return cases


def _big_list(n: int, item: str = "0") -> str:
    return "[" + ", ".join([item] * n) + "]"


def perturbation_cases(st) -> list[Case]:
    cases = []

    def pert(label, value, key, timeout=TIMEOUT, study=None, tail=None):
        def mutate(d, sb):
            if tail is None:
                d["perturbation"] = copy.deepcopy(value)
                return None
            d.pop("perturbation", None)
            return tail

        cases.append(study_case(f"study-pert:{label}", 2, study or st(), mutate, key,
                                timeout=timeout))

    P = "perturbation"
    kinds = {
        "pixel_noise": [("sigma_px", "neg", [-1.0]), ("sigma_px", "above", [21.0]),
                        ("sigma_px", "nan", [NAN]), ("sigma_px", "inf", [INF]),
                        ("sigma_px", "str", "abc"), ("sigma_px", "empty", []),
                        ("sigma_px", "nested", [[1.0]]), ("sigma_px", "101", [0.5] * 101),
                        ("sigma_px", "null", None)],
        "real_points": [("values", "int", [1]), ("values", "empty", []),
                        ("values", "three", [True, False, True]), ("values", "str", "x")],
        "initial_rotation": [("axes", "w", ["w"]), ("axes", "zero", [[0.0, 0.0, 0.0]]),
                             ("axes", "short", [[1.0, 2.0]]), ("axes", "nan", [[NAN, 0.0, 1.0]]),
                             ("axes", "empty", []),
                             ("axes", "sweep-400", [{"axis": "x", "angles_deg": [400.0]}]),
                             ("axes", "sweep-unknown", [{"axis": "x", "foo": 1}]),
                             ("angles_deg", "400", [400.0]), ("angles_deg", "-361", [-361.0]),
                             ("angles_deg", "empty", []), ("angles_deg", "nan", [NAN]),
                             ("angles_deg", "str", "x")],
        "coarse_pose": [("rotation_deg", "neg", -1.0), ("rotation_deg", "91", 91.0),
                        ("rotation_deg", "nan", NAN), ("rotation_deg", "str", "x"),
                        ("translation_frac", "2", 2.0), ("translation_frac", "neg", -0.1),
                        ("draw", "foo", "foo"), ("patterns", "short", ["++"]),
                        ("patterns", "bad-char", ["+++++x"]),
                        ("patterns", "bad-int", [[1, 2, 1, 1, 1, 1]]), ("patterns", "empty", []),
                        ("include_nominal", "int", 1)],
        "coarse_K": [("focal_frac", "0.95", 0.95), ("focal_frac", "neg", -0.1),
                     ("focal_frac", "nan", NAN), ("principal_point", "foo", "foo"),
                     ("patterns", "long", ["+++"]), ("patterns", "ints", [[1, 1, 1]]),
                     ("draw", "random", "random")],
    }
    home = {"pixel_noise": "noise", "coarse_pose": "coarse_pose", "coarse_K": "coarse_K",
            "initial_rotation": "equilibria"}
    exact = {("axes", "sweep-400"): f"{P}.axes[0].angles_deg",
             ("axes", "sweep-unknown"): f"{P}.axes[0].foo", ("axes", "short"): f"{P}.axes[0]",
             ("axes", "nan"): f"{P}.axes[0]"}
    for kind, muts in kinds.items():
        for fld, label, v in muts:
            pert(f"{kind}.{fld}={label}", {"type": kind, fld: v},
                 exact.get((fld, label), f"{P}.{fld}"), study=home.get(kind))
        pert(f"{kind}.nope", {"type": kind, "nope": 1}, f"{P}.nope", study=home.get(kind))
    pert("coarse_pose.patterns+uniform", {"type": "coarse_pose", "draw": "uniform",
                                          "patterns": ["++++++"]}, f"{P}.patterns")
    pert("none.nope", {"type": "none", "nope": 1}, f"{P}.nope")
    pert("type=foo", {"type": "foo"}, f"{P}.type")
    pert("type=missing", {"sigma_px": [1.0]}, P)
    pert("type=int", {"type": 1}, P)
    pert("str=foo", "foo", P)
    pert("list=empty", [], P)
    pert("list=duplicate", [{"type": "pixel_noise"}, {"type": "pixel_noise"}], P)
    pert("list=item-str", [{"type": "pixel_noise"}, 1], P)
    # level and run explosions: refused by a bound, without hanging
    n6 = 10**6
    # 10^6 numbers take > 1 MB of YAML: a bound on the file size (naming no key) is a fair
    # refusal too, as is a bound on the list (naming the key)
    pert("pixel_noise.sigma_px=10^6", None, None, timeout=10.0,
         tail=f"perturbation:\n  type: pixel_noise\n  sigma_px: {_big_list(n6)}\n")
    pert("initial_rotation.angles_deg=10^6", None, None, timeout=10.0,
         tail=f"perturbation:\n  type: initial_rotation\n  axes: [z]\n"
              f"  angles_deg: {_big_list(n6, '1')}\n")
    pert("product=65x1000x100", [{"type": "coarse_pose"},
                                 {"type": "initial_rotation", "axes": ["z"],
                                  "angles_deg": [float(a % 360) for a in range(1000)]},
                                 {"type": "pixel_noise", "sigma_px": [0.1 * (j % 200)
                                                                      for j in range(100)]}],
         P, timeout=10.0)

    def runs_bomb(d, sb):
        d["seeds"] = 10_000
        d["methods"] = ["all"]
        d["perturbation"] = {"type": "pixel_noise", "sigma_px": [0.1 * j for j in range(100)]}

    cases.append(study_case("study-bound:runs=7x100x10_000", 2, "noise", runs_bomb,
                            ("seeds", "runs"), timeout=10.0))
    return cases


def category3() -> list[Case]:
    names = [("../../x", "../../x"), ("/abs/x", lambda sb: sb.abs_outside("x")), ("empty", ""),
             ("..", ".."), (".", "."), ("300-chars", "n" * 300), ("nul", "a\x00b"),
             ("slash", "a/b"), ("newline", "a\nb"), ("backslash-dots", "..\\..\\x")]
    cases = []
    for j, (label, v) in enumerate(names):
        cases.append(scenario_case(f"name:scenario.name={label}", 3,
                                   SCENARIOS[j % len(SCENARIOS)], ("name",), v))
    for j, (label, v) in enumerate(names):
        cases.append(study_case(f"name:study.name={label}", 3, STUDIES[j % len(STUDIES)],
                                setter("name", v), "name"))
    for label, v in (("../../x", "../../x"), ("slash", "a/b"), ("/abs/x", "/tmp/x")):
        def meth(d, sb, v=v):
            d["methods"] = [{"method": "proposed", "label": v}]

        def scen(d, sb, v=v):
            d["scenarios"] = [{"path": "configs/scenarios/general_motion.yaml", "label": v}]

        cases.append(study_case(f"name:methods[0].label={label}", 3, "noise", meth,
                                "methods[0].label"))
        cases.append(study_case(f"name:scenarios[0].label={label}", 3, "comparison", scen,
                                "scenarios[0].label"))
    return cases


# ------------------------------------------------------------------------------------------
# Category 4: YAML-level
# ------------------------------------------------------------------------------------------


def _bomb(indent: int, levels: int = 9, width: int = 10) -> str:
    """A billion laughs: ``width ** levels`` strings through aliases, a few hundred bytes."""
    pad = " " * indent
    lines = [f'{pad}l0: &l0 [{", ".join(["lol"] * width)}]']
    for j in range(1, levels):
        lines.append(f"{pad}l{j}: &l{j} [{', '.join([f'*l{j - 1}'] * width)}]")
    return "\n".join(lines) + "\n"


def _deep(n: int) -> str:
    return "[" * n + "1" + "]" * n


def _deep_map(n: int) -> str:
    return "{a: " * n + "1" + "}" * n


def yaml_cases(kind: str) -> list[Case]:
    """The YAML-level cases of one file kind: ``scenario`` (record), ``study`` (evaluate) or
    ``reference`` (servo --reference)."""
    if kind == "scenario":
        rel = "configs/scenarios/general_motion.yaml"

        def argv(r):
            return ["record", r]
    elif kind == "study":
        rel = "configs/studies/noise.yaml"

        def argv(r):
            return ["evaluate", r]
    else:
        rel = "bad/gm.reference.yaml"

        def argv(r):
            return ["servo", DS, "--reference", r]

    def base_text(sb: Sandbox, drop=()) -> str:
        src = REF if kind == "reference" else rel
        data = sb.load(src)
        if kind == "study":
            data = shrink(data)
        for k in drop:
            data.pop(k, None)
        return dump(data)

    def case(label, make, key=None, timeout=TIMEOUT):
        def build(sb: Sandbox) -> Call:
            content = make(sb)
            sb.write(rel, content)
            return Call(argv(rel), rel, None if key is None else (key,), timeout)

        return Case(f"yaml:{kind}={label}", 4, build)

    dup_top = {"scenario": ("seed", "seed: 5\n"), "study": ("seeds", "seeds: 2\n"),
               "reference": ("parallax_rad", "parallax_rad: 0.5\n")}[kind]
    dup_nested = {"scenario": ("measurement", "measurement.pixel_noise_std",
                               "measurement:\n  pixel_noise_std: 0.0\n  pixel_noise_std: 1.0\n"),
                  "study": ("executor", "executor.workers",
                            "executor:\n  type: serial\n  workers: 1\n  workers: 2\n"),
                  "reference": ("cheirality", "cheirality.chosen",
                                "cheirality:\n  chosen: 9\n  chosen: 0\n  runner_up: 0\n")}[kind]
    bomb_at = {"scenario": ("controller", "controller.params",
                            "controller:\n  method: proposed\n  params:\n", 4),
               "study": ("overrides", "overrides", "overrides:\n  stop.max_iterations: 2\n", 2),
               "reference": ("provenance", "provenance", "provenance:\n", 2)}[kind]
    deep_at = {"scenario": ("description", "description"), "study": ("description",
                                                                     "description"),
               "reference": ("dataset", "dataset")}[kind]

    cases = [
        case("non-utf8", lambda sb: base_text(sb).encode() + b"# \xff\xfe\xfd\n"),
        case("latin-1", lambda sb: (base_text(sb, drop=("description",))
                                    + "description: caf\u00e9\n")
             .encode("latin-1")),
        case("utf-16", lambda sb: base_text(sb).encode("utf-16")),
        case("nul-byte", lambda sb: base_text(sb).encode() + b"\x00\n"),
        case("nest-3000-lists", lambda sb: base_text(sb, drop=(deep_at[0],))
             + f"{deep_at[0]}: {_deep(3000)}\n", timeout=10.0),
        case("nest-3000-maps", lambda sb: base_text(sb, drop=(deep_at[0],))
             + f"{deep_at[0]}: {_deep_map(3000)}\n", timeout=10.0),
        case(f"duplicate-key:{dup_top[0]}", lambda sb: base_text(sb) + dup_top[1], dup_top[0]),
        case(f"duplicate-key:{dup_nested[1]}", lambda sb: base_text(sb, drop=(dup_nested[0],))
             + dup_nested[2], dup_nested[1]),
        case(f"alias-bomb:{bomb_at[1]}", lambda sb: base_text(sb, drop=(bomb_at[0],))
             + bomb_at[2] + _bomb(bomb_at[3]), bomb_at[1], timeout=10.0),
        case("empty", lambda sb: ""),
        case("whitespace", lambda sb: "\n\n   \n"),
        case("comment-only", lambda sb: "# nothing here\n# name: x\n"),
        case("list", lambda sb: "- a\n- b\n"),
        case("scalar-int", lambda sb: "42\n"),
        case("scalar-str", lambda sb: "hello world\n"),
        case("null-doc", lambda sb: "null\n"),
        case("two-documents", lambda sb: base_text(sb) + "---\nname: other\n"),
        case("unclosed-flow", lambda sb: base_text(sb) + "extra: {a: 1\n"),
        case("tab-indent", lambda sb: base_text(sb) + "extra:\n\tkey: 1\n"),
        case("python-tag", lambda sb: base_text(sb, drop=("description",))
             + 'description: !!python/object/apply:os.system ["touch pwned"]\n'),
        case("binary-tag", lambda sb: base_text(sb, drop=("description",))
             + "description: !!binary aGVsbG8=\n"),
        case("2MB", lambda sb: base_text(sb, drop=("description",))
             + "description: " + "x" * 2_000_000 + "\n", timeout=10.0),
        case("complex-key", lambda sb: base_text(sb) + "? [a, b]\n: 1\n"),
    ]
    return cases


def category4() -> list[Case]:
    return yaml_cases("scenario") + yaml_cases("study") + yaml_cases("reference")


# ------------------------------------------------------------------------------------------
# Category 5: files and options
# ------------------------------------------------------------------------------------------

#: Input slots: (label, argv with {} for the hostile path, a realistic file name).
SLOTS = [
    ("record", ["record", "{}"], "x.yaml"),
    ("generate-reference", ["generate-reference", "{}"], "x.mcap"),
    ("servo-dataset", ["servo", "{}"], "x.mcap"),
    ("servo-reference", ["servo", DS, "--reference", "{}"], "x.reference.yaml"),
    ("evaluate-study", ["evaluate", "{}"], "x.yaml"),
    ("evaluate-replay", ["evaluate", "--replay", "{}"], "x.mcap"),
    ("demo-config", ["demo", "--config", "{}"], "x.yaml"),
]

#: A file of the wrong kind for each slot.
WRONG_KIND = {
    "record": (DS, None), "generate-reference": (REF, None), "servo-dataset": (RUN, None),
    "servo-reference": ("configs/scenarios/general_motion.yaml", "format"),
    "evaluate-study": ("configs/scenarios/general_motion.yaml", None),
    "evaluate-replay": (DS, None), "demo-config": ("configs/studies/noise.yaml", None),
}


def _fill(argv, path):
    return [path if a == "{}" else a for a in argv]


def category5() -> list[Case]:
    cases = []
    for label, argv, fname in SLOTS:
        def missing(sb, argv=argv, fname=fname):
            rel = f"nope/{fname}"
            return Call(_fill(argv, rel), rel, None)

        def directory(sb, argv=argv, fname=fname):
            rel = f"adir/{fname}"
            sb.p(rel).mkdir(parents=True)
            return Call(_fill(argv, rel), rel, None)

        def loop(sb, argv=argv, fname=fname):
            rel = f"loop/{fname}"
            sb.p("loop").mkdir()
            os.symlink(fname, sb.p(rel))
            return Call(_fill(argv, rel), rel, None)

        def dangling(sb, argv=argv, fname=fname):
            rel = f"dangling/{fname}"
            sb.p("dangling").mkdir()
            os.symlink("gone-" + fname, sb.p(rel))
            return Call(_fill(argv, rel), rel, None)

        def fifo(sb, argv=argv, fname=fname):
            rel = f"fifo/{fname}"
            sb.p("fifo").mkdir()
            os.mkfifo(sb.p(rel))
            return Call(_fill(argv, rel), rel, None, timeout=3.0)

        def empty(sb, argv=argv, fname=fname):
            rel = f"empty/{fname}"
            sb.write(rel, b"")
            return Call(_fill(argv, rel), rel, None)

        def wrong(sb, argv=argv, label=label):
            rel, key = WRONG_KIND[label]
            return Call(_fill(argv, rel), rel, None if key is None else (key,))

        for what, fn in (("missing", missing), ("directory", directory), ("symlink-loop", loop),
                         ("dangling-symlink", dangling), ("fifo", fifo), ("empty", empty),
                         ("wrong-kind", wrong)):
            cases.append(Case(f"file:{label}={what}", 5, fn))

    # outputs: (label, argv with {} for --out)
    outs = [("record", ["record", "configs/scenarios/general_motion.yaml", "--out", "{}"]),
            ("generate-reference", ["generate-reference", DS, "--out", "{}"]),
            ("servo", ["servo", DS, "--out", "{}"])]
    for label, argv in outs:
        def parent_file(sb, argv=argv):
            sb.write("notdir.txt", "x\n")
            return Call(_fill(argv, "notdir.txt/x.out"), "notdir.txt", ("--out",))

        def empty_out(sb, argv=argv):
            return Call(_fill(argv, ""), None, ("--out",))

        def dir_out(sb, argv=argv):
            sb.p("outdir").mkdir()
            return Call(_fill(argv, "outdir"), "outdir", ("--out",))

        def unwritable(sb, argv=argv):
            ro = sb.p("ro")
            ro.mkdir()
            ro.chmod(0o500)
            skip = ("running as root: a 0o500 folder is still writable"
                    if os.access(ro, os.W_OK) else None)
            return Call(_fill(argv, "ro/x.out"), "ro", ("--out",), skip=skip)

        def nul_out(sb, argv=argv):
            return Call(_fill(argv, "a\x00b.out"), None, ("--out",))

        for what, fn in (("parent-is-file", parent_file), ("empty", empty_out),
                         ("directory", dir_out), ("unwritable", unwritable), ("nul", nul_out)):
            cases.append(Case(f"out:{label}={what}", 5, fn))

    def simple(cid, argv, path, key):
        def build(sb):
            return Call(list(argv), path, key)

        cases.append(Case(cid, 5, build))

    scen = "configs/scenarios/general_motion.yaml"
    force = ("--force", "--out")
    # an output over an input of the same command
    simple("out:servo=--out-is-the-dataset", ["servo", DS, "--out", DS], DS, ("--out",))
    simple("out:servo=--out-is-the-reference", ["servo", DS, "--reference", REF, "--out", REF],
           REF, ("--out",))
    simple("out:servo=--out-is-the-dataset-respelled",
           ["servo", DS, "--out", "./ds/../ds/gm.mcap"], "gm.mcap", ("--out",))
    simple("out:generate-reference=--out-is-the-dataset", ["generate-reference", DS, "--out", DS],
           DS, ("--out",))
    simple("out:record=--out-is-the-scenario", ["record", scen, "--out", scen], scen, ("--out",))

    def link_out(sb):
        os.symlink("gm.mcap", sb.p("ds/link.mcap"))
        return Call(["servo", DS, "--out", "ds/link.mcap"], "link.mcap", ("--out",))

    cases.append(Case("out:servo=--out-symlink-to-the-dataset", 5, link_out))
    # an output over an existing file of another kind, or without --force
    simple("out:servo=over-reference-yaml", ["servo", DS, "--out", REF], REF, force)
    simple("out:servo=over-scenario-yaml", ["servo", DS, "--out", scen], scen, force)
    simple("out:record=over-other-scenario",
           ["record", scen, "--out", "configs/scenarios/large_rotation.yaml"],
           "configs/scenarios/large_rotation.yaml", force)
    simple("out:record=over-reference-yaml", ["record", scen, "--out", REF], REF, force)
    simple("out:generate-reference=over-scenario-yaml",
           ["generate-reference", DS, "--out", scen], scen, force)
    simple("out:generate-reference=over-study-yaml",
           ["generate-reference", DS, "--out", "configs/studies/noise.yaml"],
           "configs/studies/noise.yaml", force)
    # ... even with --force: an MCAP written over a YAML config, or YAML over a config
    simple("out:servo=over-scenario-yaml+force", ["servo", DS, "--out", scen, "--force"], scen,
           ("--out",))
    simple("out:record=over-reference-yaml+force", ["record", scen, "--out", REF, "--force"],
           REF, ("--out",))
    simple("out:generate-reference=over-study-yaml+force",
           ["generate-reference", DS, "--out", "configs/studies/noise.yaml", "--force"],
           "configs/studies/noise.yaml", ("--out",))
    simple("out:record=over-dataset-no-force", ["record", scen, "--out", DS], DS, force)
    simple("out:record=over-run-log-no-force", ["record", scen, "--out", RUN], RUN, force)
    simple("out:servo=over-run-log-no-force", ["servo", DS, "--out", RUN], RUN, force)
    simple("out:generate-reference=default-exists-no-force", ["generate-reference", DS], REF,
           force)

    def record_default_exists(sb):
        sb.write("datasets/general_motion.mcap", sb.read_bytes(DS))
        return Call(["record", scen], "datasets/general_motion.mcap", force)

    cases.append(Case("out:record=default-exists-no-force", 5, record_default_exists))

    # command-line options
    simple("cli:servo=--method-foo", ["servo", DS, "--method", "foo"], None, ("--method",))
    simple("cli:servo=--method-empty", ["servo", DS, "--method", ""], None, ("--method",))
    simple("cli:demo=--method-foo", ["demo", "--method", "foo"], None, ("--method",))
    study = "configs/studies/comparison.yaml"

    def on_study(cid, argv, key):
        """An option case on the shrunk ``comparison`` study (if the option is wrongly
        accepted, the study runs for a second)."""
        def build(sb):
            sb.write(study, dump(shrink(sb.load(study))))
            return Call(list(argv), None, key)

        cases.append(Case(cid, 5, build))

    on_study("cli:evaluate=--executor-foo", ["evaluate", study, "--executor", "foo"],
             ("--executor",))
    on_study("cli:evaluate=--scheduler-nope", ["evaluate", study, "--scheduler", "nope"],
             ("--scheduler",))
    for label, v in (("0", "0"), ("-1", "-1"), ("1000", "1000"), ("str", "many")):
        on_study(f"cli:evaluate=--workers-{label}", ["evaluate", study, "--workers", v],
                 ("--workers",))
    simple("cli:evaluate=no-study", ["evaluate"], None, ("study", "STUDY", "--replay"))
    return cases


# ------------------------------------------------------------------------------------------
# Category 6: damaged data
# ------------------------------------------------------------------------------------------


def rewrite_mcap(src: Path, dst: Path, *, metadata: dict | None = None,
                 message: Callable | None = None) -> None:
    """Copy an MCAP file record by record, editing metadata records
    (``metadata[name](dict) -> dict or None`` to drop it; applied in the order of
    ``metadata``, so that an edit may depend on an earlier one) and messages
    (``message(topic, bytes) -> bytes or None``). The copy is a complete, indexed file."""
    from mcap.records import Attachment, Channel, DataEnd, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    metadata = metadata or {}
    with open(src, "rb") as f:
        records = []
        for rec in StreamReader(f, skip_magic=False).records:
            if isinstance(rec, DataEnd):
                break
            records.append(rec)
    edited: dict[int, dict | None] = {}
    for name, edit in metadata.items():
        for j, rec in enumerate(records):
            if isinstance(rec, Metadata) and rec.name == name:
                edited[j] = edit(dict(rec.metadata))
    with open(dst, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        topics: dict[int, str] = {}
        for j, rec in enumerate(records):
            if isinstance(rec, Header):
                w.start(profile=rec.profile, library=rec.library)
            elif isinstance(rec, Metadata):
                md = edited[j] if j in edited else dict(rec.metadata)
                if md is not None:
                    w.add_metadata(rec.name, md)
            elif isinstance(rec, Schema):
                if rec.id not in schema_ids:
                    schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                if rec.id not in channel_ids:
                    channel_ids[rec.id] = w.register_channel(
                        rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                        dict(rec.metadata))
                    topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                data = rec.data
                if message is not None:
                    data = message(topics[rec.channel_id], data)
                if data is not None:
                    w.add_message(channel_ids[rec.channel_id], log_time=rec.log_time, data=data,
                                  publish_time=rec.publish_time, sequence=rec.sequence)
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                 rec.data)
        w.finish()


def config_text_hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _edit_config(edit: Callable[[dict], None], rehash: bool):
    """Metadata editors: the config JSON edited; with ``rehash`` the provenance hash is
    recomputed so that only the validation of the stored config can refuse it."""
    state = {}

    def config(md):
        cfg = json.loads(md["json"])
        edit(cfg)
        md["json"] = json.dumps(cfg, sort_keys=True)
        state["hash"] = config_text_hash(md["json"])
        return md

    def provenance(md):
        if rehash and "hash" in state:
            md["config_hash"] = state["hash"]
        return md

    return {"config": config, "provenance": provenance}  # this order: the hash of the edit


def _view_msgs(edit: Callable[[dict], dict | None]):
    def message(topic, data):
        if topic != "/dataset/views":
            return data
        msg = json.loads(data)
        msg = edit(msg)
        return None if msg is None else json.dumps(msg).encode()

    return message


def _byte_edit(old: bytes, new: bytes, count: int = 1):
    assert len(old) == len(new)

    def edit(data: bytes) -> bytes:
        assert data.count(old) >= 1, f"{old!r} not found"
        return data.replace(old, new, count)

    return edit


def _scale_T(T):
    T = [row[:] for row in T]
    for r in range(3):
        for c in range(3):
            T[r][c] *= 2.0
    return T


def dataset_damages() -> list[tuple[str, Callable, tuple | None]]:
    """(label, damage(src, dst), key) for a dataset."""
    out: list[tuple[str, Callable, tuple | None]] = []

    def raw(fn):
        def damage(src: Path, dst: Path):
            dst.write_bytes(fn(src.read_bytes()))

        return damage

    def rw(**kw):
        def damage(src: Path, dst: Path):
            rewrite_mcap(src, dst, **kw)

        return damage

    out.append(("config-fx-500-to-501-bytes",
                raw(_byte_edit(b'"fx": 500.0', b'"fx": 501.0')), ("damaged",)))
    out.append(("config-json-broken-bytes",
                raw(_byte_edit(b'{"camera": {', b'{"camera": [')), ("damaged",)))
    out.append(("provenance-hash-digit-bytes", raw(_flip_hash), ("damaged",)))

    def neg_fx(c):
        c["camera"]["fx"] = -1.0

    out.append(("config-fx-negative-rehashed", rw(metadata=_edit_config(neg_fx, True)),
                ("camera.fx",)))

    def unknown_key(c):
        c["camera"]["nope"] = 1

    out.append(("config-unknown-key-rehashed", rw(metadata=_edit_config(unknown_key, True)),
                ("camera.nope",)))

    def name_path(c):
        c["name"] = "../../x"

    out.append(("config-name-path-rehashed", rw(metadata=_edit_config(name_path, True)),
                ("name",)))
    out.append(("config-metadata-removed", rw(metadata={"config": lambda md: None}),
                ("config",)))
    out.append(("config-json-not-a-mapping",
                rw(metadata={"config": lambda md: {**md, "json": "[1, 2]"}}), ("config",)))
    out.append(("provenance-removed", rw(metadata={"provenance": lambda md: None}),
                ("provenance", "config_hash")))
    out.append(("views-initial-removed",
                rw(message=_view_msgs(lambda m: None if m.get("view") == "initial" else m)),
                ("views", "initial")))

    def uv_short(m):
        m["uv"] = m["uv"][:-1]
        return m

    def uv_nan(m):
        if isinstance(m["uv"][0], list):
            m["uv"][0][0] = NAN
        else:  # log format version 2 stores arrays flat, row-major
            m["uv"][0] = NAN
        return m

    def w_T_c_scaled(m):
        T = m["w_T_c"]
        m["w_T_c"] = (_scale_T(T) if isinstance(T[0], list) else  # flat in format version 2
                      [2.0 * x if i < 12 and i % 4 != 3 else x for i, x in enumerate(T)])
        return m

    def uv_str(m):
        m["uv"] = "abc"
        return m

    def view_name(m):
        m["view"] = "other" if m.get("view") == "desired" else m["view"]
        return m

    out.append(("views-uv-one-point-short", rw(message=_view_msgs(uv_short)), ("uv",)))
    out.append(("views-uv-nan", rw(message=_view_msgs(uv_nan)), ("uv",)))
    out.append(("views-uv-str", rw(message=_view_msgs(uv_str)), ("uv",)))
    out.append(("views-w_T_c-not-rigid", rw(message=_view_msgs(w_T_c_scaled)), ("w_T_c",)))
    out.append(("views-desired-renamed", rw(message=_view_msgs(view_name)),
                ("views", "desired")))
    for frac in (0.0, 0.5, 0.9, 0.99):
        out.append((f"truncated-{int(frac * 100)}%",
                    raw(lambda d, frac=frac: d[:int(len(d) * frac)]), None))
    out.append(("truncated-10-bytes", raw(lambda d: d[:10]), None))
    out.append(("truncated-last-byte", raw(lambda d: d[:-1]), None))
    for frac in (0.5, 0.7):
        out.append((f"byte-flip-{int(frac * 100)}%", raw(lambda d, frac=frac: _flip(d, frac)),
                    None))
    out.append(("magic-only", raw(lambda d: d[:8] + d[-8:]), None))
    return out


def _flip(d: bytes, frac: float) -> bytes:
    i = int(len(d) * frac)
    return d[:i] + bytes([d[i] ^ 0xFF]) + d[i + 1:]


def _flip_hash(d: bytes) -> bytes:
    """One hex digit of the stored config hash changed (the provenance metadata record)."""
    i = d.index(b"config_hash") + len(b"config_hash")
    # the map value follows: u32 length + 16 hex digits
    j = i + 4
    c = d[j:j + 1]
    new = b"0" if c != b"0" else b"1"
    return d[:j] + new + d[j + 1:]


def run_damages() -> list[tuple[str, Callable, tuple | None]]:
    """(label, damage(src, dst), key) for a run log under ``evaluate --replay``."""
    out: list[tuple[str, Callable, tuple | None]] = []

    def rw(**kw):
        def damage(src: Path, dst: Path):
            rewrite_mcap(src, dst, **kw)

        return damage

    def raw(fn):
        def damage(src: Path, dst: Path):
            dst.write_bytes(fn(src.read_bytes()))

        return damage

    def views(edit):
        def md(m):
            v = json.loads(m["json"])
            v = edit(v)
            return {**m, "json": v if isinstance(v, str) else json.dumps(v)}

        return {"views": md}

    def ref(edit):
        def md(m):
            data = yaml.safe_load(m["yaml"])
            data = edit(data)
            return {**m, "yaml": data if isinstance(data, str) else dump(data)}

        return {"reference": md}

    def drop(key):
        def edit(v):
            v.pop(key, None)
            return v

        return edit

    def setk(keys, value):
        def edit(v):
            set_path(v, keys, copy.deepcopy(value))
            return v

        return edit

    def uv_short(v):
        v["desired"]["uv"] = v["desired"]["uv"][:-1]
        return v

    def uv_nan(v):
        v["initial"]["uv"][0][1] = NAN
        return v

    def zero_3(v):
        v["d_t_s"] = [0.0, 0.0, 0.0]
        return v

    def nan_R(v):
        v["d_R_i"][0][0] = NAN
        return v

    def T_short(v):
        v["T_star"] = v["T_star"][:2]
        return v

    out += [
        ("views-json-broken", rw(metadata=views(lambda v: "{not json")), ("views",)),
        ("views-desired-renamed", rw(metadata=views(
            lambda v: {("desirex" if k == "desired" else k): x for k, x in v.items()})),
         ("views", "desired")),
        ("views-initial-removed", rw(metadata=views(drop("initial"))), ("views", "initial")),
        ("views-not-a-mapping", rw(metadata=views(lambda v: [1, 2])), ("views",)),
        ("views-uv-short", rw(metadata=views(uv_short)), ("uv",)),
        ("views-uv-nan", rw(metadata=views(uv_nan)), ("uv",)),
        ("views-w_T_c-str", rw(metadata=views(setk(("desired", "w_T_c"), "abc"))), ("w_T_c",)),
        ("views-removed", rw(metadata={"views": lambda m: None}), ("views",)),
        ("reference-cheirality-abc", rw(metadata=ref(setk(("cheirality",), "abc"))),
         ("cheirality",)),
        ("reference-provenance-list", rw(metadata=ref(setk(("provenance",), [1]))),
         ("provenance",)),
        ("reference-elements.l-7", rw(metadata=ref(setk(("elements", "l"), 7))),
         ("elements.l",)),
        ("reference-d_R_i-nan", rw(metadata=ref(nan_R)), ("d_R_i",)),
        ("reference-d_t_s-zero", rw(metadata=ref(zero_3)), ("d_t_s",)),
        ("reference-T_star-2-slices", rw(metadata=ref(T_short)), ("T_star",)),
        ("reference-m_s-missing", rw(metadata=ref(drop("m_s"))), ("m_s",)),
        ("reference-not-yaml", rw(metadata=ref(lambda v: "a: [1\n")), ("reference",)),
        ("reference-removed", rw(metadata={"reference": lambda m: None}), ("reference",)),
        ("provenance-method-removed",
         rw(metadata={"provenance": lambda m: {k: x for k, x in m.items() if k != "method"}}),
         ("method",)),
        ("provenance-method-foo",
         rw(metadata={"provenance": lambda m: {**m, "method": "foo"}}), ("method",)),
        ("config-fx-500-to-501-bytes", raw(_byte_edit(b'"fx": 500.0', b'"fx": 501.0')),
         ("damaged",)),
        ("config-fx-negative-rehashed",
         rw(metadata=_edit_config(lambda c: c["camera"].__setitem__("fx", -1.0), True)),
         ("camera.fx",)),
        ("config-controller-k1-nan-rehashed",
         rw(metadata=_edit_config(lambda c: c["controller"]["params"].__setitem__(
             "proposed", {"k1": NAN}), True)), ("controller.params.proposed.k1",)),
        ("truncated-0%", raw(lambda d: b""), None),
        ("truncated-10-bytes", raw(lambda d: d[:10]), None),
        ("truncated-100-bytes", raw(lambda d: d[:100]), None),
        ("byte-flip-header", raw(lambda d: _flip(d, 0.0)), None),
    ]
    return out


def reference_mutations() -> list[tuple[str, Callable[[dict], dict], tuple | None]]:
    """(label, edit(doc) -> doc, key) of the reference YAML."""
    out: list[tuple[str, Callable, tuple | None]] = []

    def setk(keys, value):
        def edit(d):
            set_path(d, keys, copy.deepcopy(value))
            return d

        return edit

    def drop(keys):
        def edit(d):
            del_path(d, keys)
            return d

        return edit

    def first_scalar(value):
        def edit_key(key):
            def edit(d):
                node = d[key]
                while isinstance(node[0], list):
                    node = node[0]
                node[0] = value
                return d

            return edit

        return edit_key

    def zeros(key):
        def edit(d):
            def z(x):
                return [z(y) for y in x] if isinstance(x, list) else 0.0

            d[key] = z(d[key])
            return d

        return edit

    def shorter(key):
        def edit(d):
            d[key] = d[key][:-1]
            return d

        return edit

    arrays = ["d_R_i", "d_t_i_unit", "T_i", "d_R_s", "d_t_s", "i_R_s", "i_t_s", "T_star",
              "m_s", "T_bar_d", "Q_bar_d"]
    for k in arrays:
        out += [(f"{k}=missing", drop((k,)), (k,)), (f"{k}=str", setk((k,), "abc"), (k,)),
                (f"{k}=nan", first_scalar(NAN)(k), (k,)),
                (f"{k}=inf", first_scalar(INF)(k), (k,)),
                (f"{k}=shape", shorter(k), (k,)),
                (f"{k}=item-str", first_scalar("x")(k), (k,))]
        if k != "i_t_s":  # F* may sit at F_i's centre (t_scale = 1): a zero i_t_s is valid
            out.append((f"{k}=zero", zeros(k), (k,)))
    out += [
        ("cheirality=abc", setk(("cheirality",), "abc"), ("cheirality",)),
        ("cheirality.chosen=-1", setk(("cheirality", "chosen"), -1), ("cheirality.chosen",)),
        ("cheirality.chosen=1.5", setk(("cheirality", "chosen"), 1.5), ("cheirality.chosen",)),
        ("cheirality.nope", setk(("cheirality", "nope"), 1), ("cheirality.nope",)),
        ("provenance=[1]", setk(("provenance",), [1]), ("provenance",)),
        ("provenance=str", setk(("provenance",), "x"), ("provenance",)),
        ("provenance.config_hash=list", setk(("provenance", "config_hash"), [1]),
         ("provenance.config_hash",)),
        ("provenance.config_hash=other", setk(("provenance", "config_hash"),
                                              "0123456789abcdef"), ("provenance.config_hash",)),
        ("provenance=missing", drop(("provenance",)), ("provenance",)),
        ("elements=null", setk(("elements",), None), ("elements",)),
        ("elements=missing", drop(("elements",)), ("elements",)),
        ("elements.l=7", setk(("elements", "l"), 7), ("elements.l",)),
        ("elements.l=-1", setk(("elements", "l"), -1), ("elements.l",)),
        ("elements.l=str", setk(("elements", "l"), "x"), ("elements.l",)),
        ("elements.l1=3", setk(("elements", "l1"), 3), ("elements.l1",)),
        ("elements.r=0", setk(("elements", "r"), 0.0), ("elements.r",)),
        ("elements.r=nan", setk(("elements", "r"), NAN), ("elements.r",)),
        ("elements.a1=-1", setk(("elements", "a1"), -1.0), ("elements.a1",)),
        ("elements.a2=inf", setk(("elements", "a2"), INF), ("elements.a2",)),
        ("elements.nope", setk(("elements", "nope"), 1), ("elements.nope",)),
        ("format=2", setk(("format",), 2), ("format",)),
        ("format=str", setk(("format",), "1"), ("format",)),
        ("format=missing", drop(("format",)), ("format",)),
        ("case=foo", setk(("case",), "foo"), ("case",)),
        ("case=missing", drop(("case",)), ("case",)),
        ("virtual_points=int", setk(("virtual_points",), 1), ("virtual_points",)),
        ("parallax_rad=-1", setk(("parallax_rad",), -1.0), ("parallax_rad",)),
        ("parallax_rad=nan", setk(("parallax_rad",), NAN), ("parallax_rad",)),
        ("dataset=list", setk(("dataset",), [1]), ("dataset",)),
        ("nope", setk(("nope",), 1), ("nope",)),
        ("m_s=8-points", lambda d: {**d, "m_s": d["m_s"][:8]}, ("m_s",)),
        ("m_s=6-points", lambda d: {**d, "m_s": d["m_s"][:6]}, ("m_s",)),
        ("m_s=z-zero", lambda d: {**d, "m_s": [[p[0], p[1], 0.0] for p in d["m_s"]]},
         ("m_s",)),
    ]
    return out


def category6() -> list[Case]:
    cases = []
    for label, damage, key in dataset_damages():
        for cmd in ("generate-reference", "servo"):
            def build(sb, damage=damage, key=key, cmd=cmd):
                rel = "bad/gm.mcap"
                sb.p("bad").mkdir(exist_ok=True)
                damage(sb.p(DS), sb.p(rel))
                argv = (["generate-reference", rel, "--out", "bad/out.reference.yaml"]
                        if cmd == "generate-reference"
                        else ["servo", rel, "--reference", REF, "--out", "bad/out.mcap"])
                return Call(argv, rel, key)

            cases.append(Case(f"damaged:dataset-{cmd}={label}", 6, build))
    for label, damage, key in run_damages():
        def build(sb, damage=damage, key=key):
            rel = "bad/gm.run.mcap"
            sb.p("bad").mkdir(exist_ok=True)
            damage(sb.p(RUN), sb.p(rel))
            return Call(["evaluate", "--replay", rel], rel, key)

        cases.append(Case(f"damaged:run-replay={label}", 6, build))
    for label, edit, key in reference_mutations():
        def build(sb, edit=edit, key=key):
            rel = "bad/gm.reference.yaml"
            doc = edit(sb.load(REF))
            sb.write(rel, dump(doc))
            return Call(["servo", DS, "--reference", rel], rel, key)

        cases.append(Case(f"damaged:reference={label}", 6, build))

    def ref_truncated(frac):
        def build(sb):
            rel = "bad/gm.reference.yaml"
            text = sb.p(REF).read_text()
            sb.write(rel, text[:int(len(text) * frac)])
            return Call(["servo", DS, "--reference", rel], rel, None)

        return build

    for frac in (0.1, 0.5, 0.9):
        cases.append(Case(f"damaged:reference=truncated-{int(frac * 100)}%", 6,
                          ref_truncated(frac)))
    return cases


def all_cases() -> list[Case]:
    return unique(category1() + category2() + category3() + category4() + category5()
                  + category6())


def category_of(case_id: str, cases: list[Case]) -> int:
    for c in cases:
        if c.id == case_id:
            return c.category
    raise KeyError(case_id)


__all__ = ["CATEGORIES", "Call", "Case", "DS", "FIXTURE_SCENARIO", "REF", "REPO", "RUN",
           "Sandbox", "all_cases", "rewrite_mcap", "shrink"]
