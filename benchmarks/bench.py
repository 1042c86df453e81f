"""The one speed table of ``make bench``: per-frame maths against targets (README.md, Performance).

Prints one markdown table with the columns metric, target, median, ratio, met. Each median
is the median over ``--repeats`` (>= 5) repeats; one repeat is the median time of
``--calls`` single calls after a warm-up. The ratio compares with a reference measured in the same
process, named in the row (usually the numpy twin: the same call with
``tfvs_cli.jit.available`` patched to False), so that it holds under the load of a shared
machine when the absolute times do not. Scene: the default scenario (``validate_config({})``,
nine points, 1 px noise on the desired, initial and current views, seed 0), the current pose
5-10 cm and a few degrees from the goal.

    .venv/bin/python benchmarks/bench.py [--repeats 7] [--calls 300]

Rows from other files
---------------------
``benchmarks/bench_frame.py``, ``benchmarks/bench_vision.py`` and ``benchmarks/bench_study.py``,
when present and defining

    rows(repeats: int) -> list[dict]

contribute their rows; each dict has the keys ``metric`` (str), ``target`` (str, e.g.
"<= 25 us", or "" for none), ``median_us`` (float, the median over ``repeats``), ``unit``
("us", "ms" or "s": the unit to print ``median_us`` in), ``ratio`` (float or None),
``ratio_to`` (str: what the ratio divides by) and ``met`` (bool or None for no target).
A missing file or function is skipped with a note under the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tfvs_cli import jit
from tfvs_cli.config.scenario import validate_config
from tfvs_cli.control.base import Observation, Task
from tfvs_cli.control.registry import make_controller
from tfvs_cli.geometry import add_pixel_noise, make_T, so3_exp
from tfvs_cli.reference import generate_reference
from tfvs_cli.tensor import (
    LinearTensorEstimator,
    TensorNormalizer,
    error_features,
    select_error_elements,
)
from tfvs_cli.tensor.design import DesignTensorEstimator
from tfvs_cli.tensor.pose import PointPoseEstimator, pose_from_points
from tfvs_cli.world.scenario import build_scenario, view_of

HERE = Path(__file__).resolve().parent
OTHER_FILES = ("bench_frame", "bench_vision", "bench_study")


def median_us(fn, repeats: int, calls: int) -> float:
    """Median over ``repeats`` of the median time of ``calls`` single calls, us (a median of
    single calls, not a batch mean: calls descheduled by other processes are outliers)."""
    for _ in range(max(calls // 5, 20)):
        fn()
    medians = []
    times = np.empty(calls)
    for _ in range(repeats):
        for i in range(calls):
            t0 = time.perf_counter()
            fn()
            times[i] = time.perf_counter() - t0
        medians.append(np.median(times))
    return float(np.median(medians) * 1e6)


class numpy_path:
    """Context: the kernels off (the numpy twins run)."""

    def __enter__(self):
        self._saved = jit.available
        jit.available = lambda: False

    def __exit__(self, *exc):
        jit.available = self._saved


def row(metric, target_us, median, ratio=None, ratio_to="", unit="us") -> dict:
    return {"metric": metric, "target": f"<= {target_us:g} {unit}" if target_us else "",
            "median_us": median, "unit": unit, "ratio": ratio, "ratio_to": ratio_to,
            "met": None if not target_us else median <= target_us * _SCALE[unit]}


_SCALE = {"us": 1.0, "ms": 1e3, "s": 1e6}


def twin_rows(metric, target_us, fn, repeats, calls) -> list[dict]:
    """One row: ``fn`` with the kernels, ratio to ``fn`` on the numpy path."""
    fast = median_us(fn, repeats, calls)
    with numpy_path():
        slow = median_us(fn, repeats, calls)
    return [row(metric, target_us, fast, fast / slow, f"numpy twin {slow:.1f} us")]


def scene(n: int = 9, seed: int = 0, noise_px: float = 1.0):
    """Task and current points of the default scenario; more points drawn in its box."""
    cfg = validate_config({})
    scn = build_scenario(cfg)
    rng = np.random.default_rng(seed)
    if n != len(scn.points_w):
        lo, hi = scn.points_w.min(axis=0), scn.points_w.max(axis=0)
        pts = rng.uniform(lo - 0.02, hi + 0.02, (n, 3))
        scn = dataclasses.replace(scn, points_w=pts, normals_w=np.tile(scn.normals_w[:1], (n, 1)))
    norm = scn.camera.pixels_to_normalized

    def view(w_T_c):
        uv, Z = view_of(scn, w_T_c)
        return norm(add_pixel_noise(uv, noise_px, rng) if noise_px else uv), Z

    m_d, Z_d = view(scn.w_T_d)
    m_i, _ = view(scn.w_T_i)
    w_T_c = scn.w_T_d @ make_T(so3_exp([0.03, -0.05, 0.04]), [0.05, -0.03, 0.1])
    m_c, _ = view(w_T_c)
    return Task(generate_reference(m_i, m_d), m_d, m_i, Z_d), m_c


def my_rows(repeats: int, calls: int) -> list[dict]:
    out = []
    task, m_c = scene()
    ref = task.reference
    est = LinearTensorEstimator(ref.m_s, task.m_d)
    norm = TensorNormalizer(ref.d_R_s, ref.d_t_s)
    sel = select_error_elements(ref.d_R_s, ref.d_t_s)

    def vision_maths():
        T_bar, Q_bar = norm(est(m_c))
        return error_features(T_bar, Q_bar, ref.T_bar_d, ref.Q_bar_d, sel)

    out += twin_rows("vision maths of one step, 9 points: (3) + (17) + (25) + (31) + (34)",
                     25, vision_maths, repeats, calls)
    obs = Observation(0, 1 / 30, m_c)
    for method, params, target in (("proposed", {}, None), ("2.5d", {}, 150),
                                   ("tensor-pose", {}, None), ("pbvs", {}, None),
                                   ("ibvs", {"depth": "desired"}, None)):
        ctl = make_controller(method, task, params)
        label = method + "".join(f", {k}={v}" for k, v in params.items())
        out += twin_rows(f"{label} controller step, 9 points", target,
                         lambda ctl=ctl: ctl.step(obs), repeats, calls)
    X_d = (task.m_d / task.m_d[:, 2:3]) * task.Z_d[:, None]
    resect = PointPoseEstimator(X_d)
    out += twin_rows("PBVS pose estimate (resection + Gauss-Newton), 9 points", 30,
                     lambda: resect(m_c), repeats, calls)
    ref_np = median_us(lambda: pose_from_points(X_d, m_c), repeats, calls)
    try:
        import cv2

        obj, img = X_d.reshape(-1, 1, 3), (m_c[:, :2] / m_c[:, 2:3]).reshape(-1, 1, 2)
        K = np.eye(3)
        sq = median_us(lambda: cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP),
                       repeats, calls)
        out.append(row("  for reference: cv2.solvePnP(SOLVEPNP_SQPNP), no refinement", None,
                       sq, sq / ref_np, f"pose_from_points {ref_np:.1f} us"))
    except ImportError:
        pass
    numpy_us = {}
    for label, noise in (("noise-free", 0.0), ("1 px noise", 1.0)):
        t, mc = scene(noise_px=noise)
        e = LinearTensorEstimator(t.reference.m_s, t.m_d)
        out += twin_rows(f"linear estimate (3), 9 points, {label}", None,
                         lambda e=e, mc=mc: e(mc), repeats, calls)
        with numpy_path():
            numpy_us[label] = median_us(lambda e=e, mc=mc: e(mc), repeats, calls)
    out.append(row("  numpy path, noise-free (was 172 us vs 75 us noisy: SVD fallbacks)", None,
                   numpy_us["noise-free"], numpy_us["noise-free"] / numpy_us["1 px noise"],
                   f"numpy path, 1 px noise {numpy_us['1 px noise']:.1f} us"))
    for n in (9, 30, 100, 300):
        t, mc = scene(n)
        e = LinearTensorEstimator(t.reference.m_s, t.m_d)
        c = max(calls // max(n // 9, 1), 10)
        out += twin_rows(f"tensor estimate (3) at {n} points", None,
                         lambda e=e, mc=mc: e(mc), repeats, c)
    for name, refine in (("design", False), ("design-gn", True)):
        d = DesignTensorEstimator(ref.m_s, task.m_d, ref.d_R_s, ref.d_t_s, refine=refine)
        out += twin_rows(f"estimator {name}: T_bar, Q_bar, 9 points", None,
                         lambda d=d: d(m_c), repeats, calls)
    out.append(first_call_row(repeats))
    return out


_FIRST_CALL = """
import time, numpy as np
from tfvs_cli.tensor import LinearTensorEstimator
r = np.random.default_rng(0)
X = r.uniform([-0.5, -0.5, 1.0], [0.5, 0.5, 2.0], (9, 3))
m = X / X[:, 2:3]
m_c = (X + [0.1, 0.0, 0.05]) / (X + [0.1, 0.0, 0.05])[:, 2:3]
m_d = (X - [0.0, 0.1, 0.02]) / (X - [0.0, 0.1, 0.02])[:, 2:3]
est = LinearTensorEstimator(m, m_d)
t0 = time.perf_counter()
est(m_c)
print(time.perf_counter() - t0)
"""


def first_call_row(repeats: int) -> dict:
    """First estimate in a fresh process (numba imported, kernels loaded from the cache)."""
    run = [sys.executable, "-c", _FIRST_CALL]
    subprocess.run(run, check=True, capture_output=True)  # fills the cache if empty
    times = [float(subprocess.run(run, check=True, capture_output=True, text=True).stdout)
             for _ in range(repeats)]
    med = float(np.median(times))
    return row("first kernel call in a fresh process (numba import + cache load)", 2, med * 1e6,
               unit="s")


def other_rows(repeats: int) -> tuple[list[dict], list[str]]:
    rows, notes = [], []
    sys.path.insert(0, str(HERE))
    for name in OTHER_FILES:
        if not (HERE / f"{name}.py").exists():
            notes.append(f"benchmarks/{name}.py absent: its rows are skipped")
            continue
        module = importlib.import_module(name)
        if not hasattr(module, "rows"):
            notes.append(f"benchmarks/{name}.py has no rows(repeats): its rows are skipped")
            continue
        rows += module.rows(repeats)
    return rows, notes


def fmt(r: dict) -> str:
    # the unit names the scale first ("us", "ms", "s"), then what is counted ("us CPU/frame")
    value = r["median_us"] / _SCALE.get(r["unit"].split()[0].replace("µ", "u"), 1.0)
    median = f"{value:.3g} {r['unit']}" if value < 100 else f"{value:.0f} {r['unit']}"
    ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f} ({r['ratio_to']})"
    met = {None: "", True: "yes", False: "no"}[r["met"]]
    return f"| {r['metric']} | {r['target']} | {median} | {ratio} | {met} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--calls", type=int, default=300)
    args = ap.parse_args()
    if args.repeats < 5:
        ap.error("--repeats must be >= 5")
    if not jit.available():
        print("note: compiled kernels are off; every ratio is 1 by construction")
    rows = my_rows(args.repeats, args.calls)
    more, notes = other_rows(args.repeats)
    print(f"Python {platform.python_version()}, numpy {np.__version__}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; "
          f"median of {args.repeats} repeats")
    print()
    print("| metric | target | median | ratio | met |")
    print("|---|---|---|---|---|")
    for r in rows + more:
        print(fmt(r))
    for note in notes:
        print(f"\n{note}")


if __name__ == "__main__":
    main()
