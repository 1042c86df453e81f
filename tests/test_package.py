"""The built wheel, installed into a fresh virtual environment, works from a directory outside
the checkout: the shipped scenarios and studies are package data.

Marked ``package`` (about 30-60 s: building the wheel, a venv, installing it; deselect with
``-m 'not package'``). The venv borrows the dependencies of the running interpreter through a
``.pth`` line instead of installing them, so nothing is downloaded; the wheel itself is built
with pip's build isolation (setuptools from the pip cache or the index).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.package


def _run(cmd, cwd, timeout=300, env=None):
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True,
                         timeout=timeout, env=env)
    assert res.returncode == 0, f"{cmd}: {res.returncode}\n{res.stdout}\n{res.stderr}"
    return res


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the venv's bin folder, the wheel, a working directory outside the checkout)."""
    tmp = tmp_path_factory.mktemp("pkg")
    # build from a copy of the sources, so that the checkout gets no build/ folder
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    shutil.copytree(ROOT / "tfvs_cli", src / "tfvs_cli", symlinks=True, ignore=ignore)
    shutil.copytree(ROOT / "configs", src / "configs", ignore=ignore)
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp / "dist", src],
         cwd=tmp)
    (wheel,) = (tmp / "dist").glob("tfvs-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", venv], cwd=tmp)
    bin_dir = venv / "bin"
    py = bin_dir / "python"
    # the test interpreter's packages (numpy, dartpy, ...) appended to the venv's path; the
    # .pth files there (an editable tfvs) are not processed, so tfvs comes from the wheel
    site = _run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                cwd=tmp).stdout.strip()
    Path(site, "borrowed.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([py, "-m", "pip", "install", "--no-deps", "--no-index", "-q", wheel], cwd=tmp)
    work = tmp / "work"
    work.mkdir()
    return bin_dir, wheel, work


def test_the_wheel_holds_every_shipped_config(installed):
    _, wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for kind in ("scenarios", "studies"):
        for p in (ROOT / "configs" / kind).glob("*.yaml"):
            assert f"tfvs_cli/data/configs/{kind}/{p.name}" in names


def test_installed_tfvs_lists_and_runs_shipped_configs_from_anywhere(installed):
    bin_dir, _, work = installed
    env = {**os.environ, "TFVS_JIT": os.environ.get("TFVS_JIT", "1")}
    where = _run([bin_dir / "python", "-c", "import tfvs_cli; print(tfvs_cli.__file__)"],
                 cwd=work, env=env).stdout
    assert str(bin_dir.parent) in where  # the wheel's copy, not the checkout
    res = _run([bin_dir / "tfvs", "list"], cwd=work, env=env)
    for p in (ROOT / "configs" / "studies").glob("*.yaml"):
        assert f"  {p.stem} " in res.stdout
    assert str(bin_dir.parent) in res.stdout  # the configs of the installed package
    # the demo on a shipped scenario by name: replay_demo stops after 150 frames (exit 1,
    # not converged: that scenario is the first 150 frames of the arm run, by design)
    res = subprocess.run([bin_dir / "tfvs", "demo", "--config", "replay_demo"], cwd=work,
                         capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 1, res.stderr
    assert "3/3 FAILED (max_iterations): proposed on the arm plant, 150 frames" in res.stdout
    for f in ("datasets/replay_demo.mcap", "datasets/replay_demo.reference.yaml",
              "runs/replay_demo.proposed.mcap"):
        assert (work / f).is_file(), f
    # a study by name validates from here (its scenario paths follow the study file)
    res = subprocess.run([bin_dir / "tfvs", "evaluate", "no_such_study"], cwd=work,
                         capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 2 and "noise" in res.stderr  # lists the shipped names
    check = ("from tfvs_cli.config.shipped import find_config; "
             "from tfvs_cli.config.study import load_study; "
             "s = load_study(find_config('noise', 'studies')); "
             "print(s.n_runs, s.scenarios[0].path)")
    out = _run([bin_dir / "python", "-c", check], cwd=work, env=env).stdout.split()
    assert out[0] == "1200" and str(bin_dir.parent) in out[1]
