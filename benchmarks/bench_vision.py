"""Throughput of the vision layer with the paper's nine dots.

Run: ``.venv/bin/python benchmarks/bench_vision.py [--repeats 7] [--frames 60]``.
Each stage is timed over a sequence of ``--frames`` camera poses, ``--repeats`` times; the
median per-frame time is reported as frames/s. The first table is the image mode's frame
(render with blur 0.8 px and noise 2 grey levels, then detect and track) at 640 x 480 and
1280 x 960, fast path versus the full-frame numpy path in the same process.

:func:`rows` gives that table to ``benchmarks/bench.py``: one dict per metric with keys
``metric``, ``target``, ``median_us`` (median time per frame, us), ``unit``, ``ratio`` (the
reference's median time over this one's: the speed-up), ``ratio_to`` (the reference) and
``met`` (the fps target reached; None for the textured row, which has no target).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from unittest import mock

import numpy as np

from tfvs_cli import jit
from tfvs_cli.geometry import PinholeCamera, so3_exp
from tfvs_cli.vision.blobs import BlobTracker, find_blobs
from tfvs_cli.vision.conics import projected_disc_centroids
from tfvs_cli.vision.klt import KLTTracker, select_features
from tfvs_cli.vision.render import make_box_target, render_dots, render_textured

RADIUS = 0.012  # m


#: fps targets of the image mode (README.md, Performance), by image width.
TARGET_FPS = {640: 300.0, 1280: 100.0}
#: The reference of the ratios: every fast path off.
REFERENCE = "full-frame numpy path (region=full, windowed=False, numpy twins)"


def scene(scale: int = 1):
    """The 640 x 480 camera (``scale`` 2: 1280 x 960, same field of view) and the dots."""
    cam = PinholeCamera.from_params(800.0 * scale, 800.0 * scale, 320.0 * scale,
                                    240.0 * scale, 640 * scale, 480 * scale)
    g = np.array([-0.08, 0.0, 0.08])
    C = np.array([[x, y, 0.0] for y in g for x in g])
    C[:, 2] = [0.0, 0.03, -0.02, 0.04, 0.0, -0.03, 0.02, -0.04, 0.01]
    N = np.tile([0.0, 0.0, -1.0], (9, 1))
    return cam, C, N


def pose(s: float):
    R = so3_exp([0.15 - 0.25 * s, -0.2 + 0.3 * s, 0.1 + 0.25 * s])
    t = np.array([0.03 - 0.06 * s, -0.02 + 0.04 * s * s, 0.65 - 0.15 * s])
    return R, t


def bench(name: str, fn, n_frames: int, repeats: int) -> float:
    """Median seconds per frame of ``fn(k)`` over frames ``k = 0 .. n_frames - 1``."""
    fn(0)  # warm-up (allocations, OpenCV initialisation, kernel compilation)
    per_frame = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(n_frames):
            fn(k)
        per_frame.append((time.perf_counter() - t0) / n_frames)
    med = statistics.median(per_frame)
    print(f"{name:<52s} {1e3 * med:8.2f} ms/frame {1.0 / med:9.1f} frames/s")
    return med


def bench_pair(fast_fn, ref_fn, n_frames: int, repeats: int) -> tuple[float, float]:
    """Median seconds per frame of ``fast_fn`` and of ``ref_fn`` (run with the numpy twins),
    timed alternately, one sequence of each per repeat, so that both see the same load."""
    fast_fn(0)
    with numpy_twins():
        ref_fn(0)
    fast, ref = [], []
    for _ in range(repeats):
        for fn, out, ctx in ((fast_fn, fast, contextlib.nullcontext), (ref_fn, ref, numpy_twins)):
            with ctx():
                t0 = time.perf_counter()
                for k in range(n_frames):
                    fn(k)
                out.append((time.perf_counter() - t0) / n_frames)
    return statistics.median(fast), statistics.median(ref)


@contextlib.contextmanager
def numpy_twins():
    """Run the numpy twins instead of the compiled kernels inside the block."""
    with mock.patch.object(jit, "available", return_value=False):
        yield


def image_mode_frame(scale: int, n_frames: int, fast: bool):
    """``fn(k)``: render frame ``k`` of the path (blur 0.8, noise 2) and track the dots, with
    every fast path on (``fast``) or off."""
    cam, C, N = scene(scale)
    poses = [pose(k / max(n_frames - 1, 1)) for k in range(n_frames)]
    uv0 = projected_disc_centroids(cam, *poses[0], C, N, RADIUS)
    rng = np.random.default_rng(0)
    state = {}

    def fn(k):
        if k == 0:
            state["t"] = BlobTracker(uv0, windowed=fast)
        img = render_dots(cam, *poses[k], C, N, RADIUS, blur_sigma_px=0.8, noise_std=2.0,
                          rng=rng, region="dots" if fast else "full")
        state["t"].update(img)

    return fn


def image_mode_rows(repeats: int, n_frames: int = 30) -> list[dict]:
    """The image-mode frame at 640 x 480 and 1280 x 960: fast path vs :data:`REFERENCE`,
    both timed in this process (alternating, ``repeats`` sequences of ``n_frames``)."""
    out = []
    for scale in (1, 2):
        W, H = 640 * scale, 480 * scale
        fast, ref = bench_pair(image_mode_frame(scale, n_frames, True),
                               image_mode_frame(scale, n_frames, False), n_frames, repeats)
        target = TARGET_FPS[W]
        out.append({"metric": f"image mode {W}x{H}: render + detect + track, 9 dots",
                    "target": f">= {target:g} fps", "median_us": 1e6 * fast,
                    "unit": f"us/frame ({1.0 / fast:.0f} fps)", "ratio": ref / fast,
                    "ratio_to": f"{REFERENCE}: {1e6 * ref:.0f} us ({1.0 / ref:.0f} fps)",
                    "met": 1.0 / fast >= target})
    return out


def textured_frame(n_frames: int):
    """``fn(k)``: one servo frame of ``configs/scenarios/textured_general_motion.yaml``'s
    TexturedSensor (render the textured target, track its corners by KLT) along a constant
    twist from the initial pose."""
    from pathlib import Path

    from tfvs_cli.config.scenario import load_config
    from tfvs_cli.geometry import se3_exp
    from tfvs_cli.world.scenario import build_scenario
    from tfvs_cli.world.seeding import STREAM_RECORD, STREAM_SERVO, rng_for
    from tfvs_cli.world.sensors import make_sensor

    cfg = load_config(Path(__file__).resolve().parents[1]
                      / "configs/scenarios/textured_general_motion.yaml")
    scn = build_scenario(cfg)
    sensor = make_sensor(cfg, scn)
    taught = sensor.teach(scn.w_T_i, rng_for(cfg.seed, STREAM_RECORD))
    twist = np.array([0.02, -0.01, 0.015, 0.03, -0.02, 0.025])  # m/s, rad/s
    poses = [scn.w_T_i @ se3_exp(twist * scn.dt * k) for k in range(n_frames)]
    state = {}

    def fn(k):
        if k == 0:
            sensor.start(taught.uv)
            state["rng"] = rng_for(cfg.seed, STREAM_SERVO)
        sensor.measure(poses[k], state["rng"])

    return fn


def textured_rows(repeats: int, n_frames: int = 10) -> list[dict]:
    """The textured scenario's servo frame, compiled kernels vs numpy twins (no fps target)."""
    fast, ref = bench_pair(textured_frame(n_frames), textured_frame(n_frames), n_frames,
                           repeats)
    return [{"metric": "textured_general_motion servo frame: render_textured + KLT (40 pts)",
             "target": "none (measure)", "median_us": 1e6 * fast,
             "unit": f"us/frame ({1.0 / fast:.0f} fps)", "ratio": ref / fast,
             "ratio_to": f"numpy twins: {1e6 * ref:.0f} us", "met": None}]


def rows(repeats: int) -> list[dict]:
    """Rows of the one ``make bench`` table (see the module docstring for the keys)."""
    return image_mode_rows(repeats) + textured_rows(repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    n, reps = args.frames, args.repeats
    cam, C, N = scene()
    poses = [pose(k / max(n - 1, 1)) for k in range(n)]
    rng = np.random.default_rng(0)

    print(f"image mode frame, blur 0.8 px, noise 2, {n} frames x {reps} repeats "
          f"(ratio: {REFERENCE} / fast)")
    for r in image_mode_rows(reps, n) + textured_rows(reps, min(n, 10)):
        print(f"  {r['metric']:<50s} {r['median_us']:9.0f} {r['unit']:<20s} "
              f"x{r['ratio']:.2f} vs {r['ratio_to']}; target {r['target']}: "
              f"{ {True: 'met', False: 'NOT met', None: '-'}[r['met']] }")
    print(f"vision layer, {cam.width}x{cam.height} px, 9 dots, {n} frames x {reps} repeats")
    noisy = [render_dots(cam, *p, C, N, RADIUS, blur_sigma_px=0.8, noise_std=2.0, rng=rng)
             for p in poses]
    bench("render_dots (anti-aliased)", lambda k: render_dots(cam, *poses[k], C, N, RADIUS),
          n, reps)
    bench("render_dots + blur 0.8 px + noise 2", lambda k: render_dots(
        cam, *poses[k], C, N, RADIUS, blur_sigma_px=0.8, noise_std=2.0, rng=rng), n, reps)
    bench("find_blobs (intensity-weighted)", lambda k: find_blobs(noisy[k]), n, reps)
    bench("find_blobs (binary)", lambda k: find_blobs(noisy[k], weighting="binary"), n, reps)

    uv0 = projected_disc_centroids(cam, *poses[0], C, N, RADIUS)
    state = {}

    def track(k):
        if k == 0:
            state["t"] = BlobTracker(uv0)
        state["t"].update(noisy[k])

    bench("BlobTracker.update (detect + assign)", track, n, reps)

    def full(k):
        if k == 0:
            state["f"] = BlobTracker(uv0)
        img = render_dots(cam, *poses[k], C, N, RADIUS, blur_sigma_px=0.8, noise_std=2.0,
                          rng=rng)
        state["f"].update(img)

    bench("render + detect + track (dots)", full, n, reps)

    surfaces = make_box_target(np.random.default_rng(1))
    tex = [render_textured(cam, *p, surfaces, noise_std=2.0, rng=rng) for p in poses]
    bench("render_textured (3 faces)", lambda k: render_textured(cam, *poses[k], surfaces),
          n, reps)
    pts = select_features(tex[0], 100, min_distance_px=15)
    bench("select_features (100)", lambda k: select_features(tex[k], 100), n, reps)
    for refine in ("affine", None):
        def klt(k, refine=refine):
            if k == 0:
                state["k"] = KLTTracker(tex[0], pts, refine=refine)
            else:
                state["k"].update(tex[k])

        bench(f"KLTTracker.update ({len(pts)} pts, refine={refine})", klt, n, reps)


if __name__ == "__main__":
    main()
