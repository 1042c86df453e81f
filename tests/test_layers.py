"""The layering of docs/architecture.md, checked on the source: imports go one way, the maths
layers stay pure numpy, and the module import graph has no cycle.

Every module of ``tfvs_cli`` is parsed with :mod:`ast`; every import counts, including the
ones inside functions (a lazy import is still a dependency) and relative ones.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

import tfvs_cli

PKG_DIR = Path(tfvs_cli.__file__).resolve().parent

#: Rank of each layer, lowest first (docs/architecture.md, "Layers"). The key is the first
#: component under ``tfvs_cli`` (a package or a top-level module). ``""`` is the package's
#: own ``__init__`` (only ``__version__``), importable from anywhere like ``errors``;
#: ``__main__`` (``python -m tfvs_cli``) runs the CLI and so sits above it. vision, sim and
#: logs are siblings: one row of the diagram, no arrow between them.
RANK = {
    "": 0, "errors": 0, "jit": 0,
    "geometry": 1,
    "tensor": 2,
    "reference": 3,
    "control": 4,
    "vision": 5, "sim": 5, "logs": 5,
    "config": 6,
    "world": 7,
    "pipeline": 8,
    "studies": 9,
    "reports": 10,
    "cli": 11,
    "__main__": 12,
}

#: The maths layers: numpy only, no I/O, no global random state.
MATHS = ("geometry", "tensor", "reference", "control")
#: Modules the maths layers must not import (adapters, file formats, file I/O, stdlib random).
IMPURE = ("cv2", "dartpy", "mcap", "yaml", "pandas", "matplotlib", "pathlib", "os", "io",
          "shutil", "tempfile", "pickle", "random", "tqdm", "typer")
#: Calls that read or write files.
IO_CALLS = {"open"}
IO_NUMPY = {"load", "save", "savez", "savez_compressed", "loadtxt", "savetxt", "genfromtxt",
            "fromfile", "memmap"}
#: ``numpy.random`` attributes a maths module may name: the Generator type (annotations) and
#: the seeded constructors; the legacy global-state API (``seed``, ``rand``, ``normal``, ...)
#: is refused.
RANDOM_OK = {"default_rng", "Generator", "SeedSequence"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG_DIR).with_suffix("")
    parts = ["tfvs_cli", *rel.parts]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def modules() -> dict[str, tuple[Path, ast.Module]]:
    """Every module of tfvs_cli: dotted name -> (file, parsed tree)."""
    out = {}
    for path in sorted(PKG_DIR.rglob("*.py")):
        out[_module_name(path)] = (path, ast.parse(path.read_text(), filename=str(path)))
    return out


def _is_package(name: str) -> bool:
    return modules()[name][0].name == "__init__.py"


def _resolve(name: str, node: ast.ImportFrom) -> str:
    """The absolute module an ``ImportFrom`` node names (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    base = name.split(".")
    if not _is_package(name):
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(name: str) -> list[tuple[str, int]]:
    """(imported module, line) of every import in module ``name``, at any depth.

    ``from a import b`` counts as an import of ``a.b`` when that is a module of the
    package, else of ``a``.
    """
    _, tree = modules()[name]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = _resolve(name, node)
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                out.append((sub if sub in modules() else mod, node.lineno))
    return out


def internal_imports(name: str) -> list[tuple[str, int]]:
    """The imports of ``name`` that go to a module of tfvs_cli (not to itself)."""
    out = []
    for target, line in imports(name):
        if target == "tfvs_cli" or target.startswith("tfvs_cli."):
            # ``import tfvs_cli.a.b.attr`` is not valid Python; trim to a known module anyway
            while target not in modules():
                target = target.rsplit(".", 1)[0]
            if target != name:
                out.append((target, line))
    return out


def layer(name: str) -> str:
    """The layer key of a module: its first component under tfvs_cli."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else ""


def where(name: str, line: int) -> str:
    return f"{modules()[name][0].relative_to(PKG_DIR.parent)}:{line}"


def test_every_module_belongs_to_a_layer():
    unknown = sorted({layer(n) for n in modules()} - set(RANK))
    assert not unknown, f"add these top-level modules/packages to RANK: {unknown}"


#: Known violations, one layer each (xfail until fixed; strict, so a fix shows as XPASS and
#: the mark must go).
KNOWN_VIOLATIONS: dict[str, str] = {}


def _layer_param(key: str):
    marks = ()
    if key in KNOWN_VIOLATIONS:
        marks = pytest.mark.xfail(strict=True, reason=KNOWN_VIOLATIONS[key])
    return pytest.param(key, id=key or "tfvs_cli", marks=marks)


@pytest.mark.parametrize("src", [_layer_param(k) for k in RANK])
def test_layers_import_one_way(src):
    """Rule (docs/architecture.md, "Layers": "Each layer may import everything below it,
    never above"): an import from module A to module B of tfvs_cli is allowed when

    * A and B are in the same layer package (``tfvs_cli/<layer>/``), which may import
      itself freely, or
    * B's layer has a strictly lower RANK than A's.

    So no layer imports one above it, and the siblings vision, sim and logs (one row of the
    diagram, equal rank) do not import each other. ``errors`` and the package ``__init__``
    (rank 0) may be imported from everywhere. One case per importing layer, so that a known
    violation of one layer (KNOWN_VIOLATIONS) does not hide a new one elsewhere.
    """
    bad = []
    for name in modules():
        if layer(name) != src:
            continue
        for target, line in internal_imports(name):
            dst = layer(target)
            if src == dst:
                continue
            if RANK[dst] >= RANK[src]:
                bad.append(f"{where(name, line)}: {name} ({src or 'tfvs_cli'}, rank "
                           f"{RANK[src]}) imports {target} ({dst or 'tfvs_cli'}, rank "
                           f"{RANK[dst]})")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def _numpy_aliases(tree: ast.Module) -> tuple[set[str], set[str], list[str]]:
    """Names bound to numpy and to numpy.random, and names imported from numpy.random."""
    np_names, random_names, from_random = set(), set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "numpy":
                    np_names.add(a.asname or "numpy")
                elif a.name == "numpy.random":
                    if a.asname:
                        random_names.add(a.asname)
                    else:
                        np_names.add("numpy")
        elif isinstance(node, ast.ImportFrom) and node.module == "numpy":
            random_names |= {a.asname or a.name for a in node.names if a.name == "random"}
        elif isinstance(node, ast.ImportFrom) and node.module == "numpy.random":
            from_random += [a.name for a in node.names]
    return np_names, random_names, from_random


def _random_attr(node: ast.AST, np_names: set[str], random_names: set[str]) -> str | None:
    """``X`` if ``node`` is ``np.random.X`` (or ``<alias of numpy.random>.X``)."""
    if not isinstance(node, ast.Attribute):
        return None
    v = node.value
    if isinstance(v, ast.Name) and v.id in random_names:
        return node.attr
    if (isinstance(v, ast.Attribute) and v.attr == "random" and isinstance(v.value, ast.Name)
            and v.value.id in np_names):
        return node.attr
    return None


def _module_level_calls(tree: ast.Module):
    """Call nodes executed at import time: outside function and lambda bodies, but including
    decorators and default values, which run when the ``def`` does."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            todo += [*node.args.defaults, *(d for d in node.args.kw_defaults if d is not None)]
            todo += getattr(node, "decorator_list", [])
            continue
        if isinstance(node, ast.Call):
            yield node
        todo.extend(ast.iter_child_nodes(node))


def maths_modules() -> list[str]:
    return [n for n in modules() if layer(n) in MATHS]


def test_maths_layers_are_pure():
    """geometry, tensor/, reference, control/: no OpenCV, DART, MCAP, YAML, pandas,
    matplotlib, no file I/O (pathlib, os, io, ``open(``, ``np.load``/``np.save``...), no
    global random state (no ``np.random.<legacy function>``, no ``from numpy.random import``
    of one, no generator built at import time)."""
    assert len(maths_modules()) >= 15, maths_modules()  # the walk found the maths layers
    bad = []
    for name in maths_modules():
        _, tree = modules()[name]
        for target, line in imports(name):
            if target.split(".")[0] in IMPURE:
                bad.append(f"{where(name, line)}: imports {target}")
        np_names, random_names, from_random = _numpy_aliases(tree)
        bad += [f"{where(name, 1)}: from numpy.random import {x}" for x in from_random
                if x not in RANDOM_OK]
        for node in ast.walk(tree):
            attr = _random_attr(node, np_names, random_names)
            if attr is not None and attr not in RANDOM_OK:
                bad.append(f"{where(name, node.lineno)}: uses numpy.random.{attr} (global "
                           "random state; take a Generator)")
            if isinstance(node, ast.Call):
                f = node.func
                if isinstance(f, ast.Name) and f.id in IO_CALLS:
                    bad.append(f"{where(name, node.lineno)}: calls {f.id}()")
                if (isinstance(f, ast.Attribute) and f.attr in IO_NUMPY
                        and isinstance(f.value, ast.Name) and f.value.id in np_names):
                    bad.append(f"{where(name, node.lineno)}: calls numpy.{f.attr}()")
        for call in _module_level_calls(tree):
            attr = _random_attr(call.func, np_names, random_names)
            if attr is not None or (isinstance(call.func, ast.Name)
                                    and call.func.id in from_random):
                bad.append(f"{where(name, call.lineno)}: builds a random generator at import "
                           "time")
    assert not bad, "impure maths layers:\n" + "\n".join(bad)


def test_purity_check_catches_global_random_state():
    """The detector of test_maths_layers_are_pure on snippets (so a pass means something)."""
    src = ("import numpy as np\nfrom numpy import random as npr\n"
           "RNG = np.random.default_rng(0)\n"
           "def f(rng: np.random.Generator):\n    np.random.seed(1)\n    return npr.rand(3)\n"
           "def g(rng=np.random.default_rng()):\n    return np.random.default_rng(rng)\n")
    tree = ast.parse(src)
    np_names, random_names, _ = _numpy_aliases(tree)
    attrs = [a for node in ast.walk(tree)
             if (a := _random_attr(node, np_names, random_names)) is not None]
    assert sorted(attrs) == ["Generator", "default_rng", "default_rng", "default_rng", "rand",
                             "seed"]
    at_import = sorted(c.lineno for c in _module_level_calls(tree)
                       if _random_attr(c.func, np_names, random_names) is not None)
    assert at_import == [3, 7]


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of a directed graph as [a, b, ..., a], or None (iterative DFS)."""
    WHITE, GREY, BLACK = 0, 1, 2
    color = dict.fromkeys(graph, WHITE)
    for root in sorted(graph):
        if color[root] != WHITE:
            continue
        stack = [(root, iter(sorted(graph[root])))]
        path = [root]
        color[root] = GREY
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                color[node] = BLACK
                stack.pop()
                path.pop()
            elif color[nxt] == GREY:
                return path[path.index(nxt):] + [nxt]
            elif color[nxt] == WHITE:
                color[nxt] = GREY
                stack.append((nxt, iter(sorted(graph[nxt]))))
                path.append(nxt)
    return None


def test_find_cycle_reports_a_cycle():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c",
                                                                             "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    """The module import graph of tfvs_cli (every import, lazy ones included) is acyclic.

    Edges are the explicit imports only: importing ``tfvs_cli.a.b`` also runs the package
    ``tfvs_cli.a``'s ``__init__``, but that implicit edge is left out, since a package
    re-exporting its own submodules would otherwise always form a cycle.
    """
    graph = {name: {t for t, _ in internal_imports(name)} for name in modules()}
    cycle = _find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("name", ["tfvs_cli.logs.writer", "tfvs_cli.logs"])
def test_relative_imports_are_resolved(name):
    """The walk resolves ``from . import x`` and ``from .x import y`` (used in logs/)."""
    targets = {t for t, _ in internal_imports(name)}
    assert targets and all(t.startswith("tfvs_cli.") or t == "tfvs_cli" for t in targets)
    assert "tfvs_cli.logs.topics" in targets
