"""``python -m tfvs_cli.pipeline.warmup`` (make runs it after installing) compiles every kernel."""

from __future__ import annotations

import importlib
import io
import pkgutil

import pytest

import tfvs_cli
from tfvs_cli import jit
from tfvs_cli.pipeline.warmup import warm


def _kernels() -> dict[str, object]:
    out = {}
    for m in pkgutil.walk_packages(tfvs_cli.__path__, "tfvs_cli."):
        if m.name.startswith("tfvs_cli.cli"):
            continue
        for obj in vars(importlib.import_module(m.name)).values():
            if isinstance(obj, jit._Kernel):
                out[f"{obj.py_func.__module__}.{obj.py_func.__name__}"] = obj
    return out


@pytest.mark.skipif(not jit.available(), reason="numba not available")
def test_warmup_compiles_every_kernel_of_the_package():
    kernels = _kernels()
    assert len(kernels) > 40  # tensor, decomposition, control, world and vision kernels
    out = io.StringIO()
    warm(out)
    assert out.getvalue().startswith("tfvs warmup: kernels compiled and cached in ")
    assert [name for name, k in kernels.items() if k._compiled is None] == []


def test_warmup_with_the_kernels_off_does_nothing():
    out = io.StringIO()
    with jit.suspended():
        assert warm(out) == 0.0
    assert "compiled kernels are off; nothing to compile" in out.getvalue()
