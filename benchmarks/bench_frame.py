"""Cost of one whole closed-loop frame: measure, estimate, control, plant, logging.

Protocol: ``general_motion`` on the free camera in ``points`` mode (pixel noise as configured),
proposed method, 300 frames per run with the stop rule off; a row's figure is the median over
``repeats`` runs of (CPU time of the process during ``run_servo`` / frames), in µs. CPU time
(all threads, the log's flusher included), not wall time: on a machine shared with other
jobs, wall time mostly measures the wait for a core. The variants compared in a ratio run
interleaved (A, B, C, A, B, C, ...), so that a change of load hits them alike. Rows:

* the frame with the MCAP log and without it;
* the logged frame with 9, 30, 100 and 300 target points (seeded random points in the
  default target's box);
* the reference, measured in the same process: the same logged run through format version
  1's per-topic writer (nine JSON messages per frame encoded with the standard ``json``
  module, every transform checked), kept here only as the yardstick for the new one.

Absolute times move with the machine's load; the ratios (measured in the same process) move
less.

``--split`` prints instead where the CPU time of a 9-point frame goes, with and without the
log: the sensor's ``measure``, the controller's ``step``, the frame log's batches (their
messages encoded and written) and the plant's ``step``, each timed around its call; "rest"
is the remainder of ``run_servo`` per frame (normalisation, relative pose, border distance,
stop rules; with the log, its header and closing too). Medians over the repeats.

    .venv/bin/python benchmarks/bench_frame.py [--repeats 5] [--split]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from tfvs_cli.config.scenario import load_config, with_overrides
from tfvs_cli.logs import Frame, Topic, codec
from tfvs_cli.pipeline import runlog
from tfvs_cli.pipeline import servo as servo_module
from tfvs_cli.pipeline.record import teach
from tfvs_cli.pipeline.reference import compute_reference
from tfvs_cli.pipeline.servo import run_servo
from tfvs_cli.world.scenario import pose_error

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 300
POINT_COUNTS = (9, 30, 100, 300)


def _dataset(n_points: int | None = None):
    cfg = load_config(ROOT / "configs/scenarios/general_motion.yaml")
    over = {"plant.type": "free", "camera.mode": "points", "stop.max_iterations": FRAMES,
            "stop.error_tol": 0.0, "stop.stall_frames": 0}
    if n_points is not None and n_points != 9:
        rng = np.random.default_rng(n_points)  # seeded: the same scene on every run
        lo, hi = np.array([-0.15, -0.15, -0.25]), np.array([0.15, 0.15, 0.25])
        over["scene.points"] = rng.uniform(lo, hi, size=(n_points, 3)).tolist()
    ds, _ = teach(with_overrides(cfg, over))
    return ds, compute_reference(ds)


def per_frame_us(variants: dict, repeats: int) -> dict[str, float]:
    """Median CPU time per frame, µs, of each variant ``name: (ds, ref, log, context)``
    (``context``: a context manager around the run, or None), the variants interleaved."""
    times = {name: [] for name in variants}
    with tempfile.TemporaryDirectory() as d:
        for i in range(repeats):
            for name, (ds, ref, log, context) in variants.items():
                out = Path(d) / f"run{i}.mcap" if log else None
                with context() if context is not None else _nothing():
                    t0 = time.process_time()
                    res = run_servo(ds, ref, out=out)
                    times[name].append((time.process_time() - t0) / res.summary["iterations"])
    return {name: float(np.median(t) * 1e6) for name, t in times.items()}


@contextmanager
def _nothing():
    yield


# ------------------------------------------------------------------ the v1 reference writer


def _v1_json(w, topic, name, payload, t_ns):
    data = json.dumps(codec.to_jsonable(payload), allow_nan=False,
                      separators=(",", ":")).encode()
    w._write(topic, name, "json", lambda: codec.json_schema(name), data, t_ns)


def _v1_write_frame(w, t_ns, k, ds, meas, m_c, w_T_c, u, d_star, V, state, uv_d_true,
                    labels=None):
    """Format version 1's frame: nine JSON messages, checked transforms (reference only)."""
    scn, diag = ds.scenario, u.diag
    _v1_json(w, Topic.FEATURES, "tfvs.Features", {"k": k, "uv": meas.uv, "m": m_c,
                                                  "Z": meas.Z}, t_ns)
    w.write_image_annotations(Topic.POINTS, meas.uv, t_ns,
                              labels=[str(i) for i in range(len(meas.uv))])
    tensor = diag.tensor()
    if tensor:
        _v1_json(w, Topic.TENSOR, "tfvs.TrifocalTensor", tensor, t_ns)
    e_t, e_r = pose_error(w_T_c, scn.w_T_d)
    errors = {"e_T": diag.e_T, "e_Q": diag.e_Q} if diag.e_T is not None else {}
    errors.update({"error": u.error, "translation_error_m": e_t, "rotation_error_rad": e_r,
                   "feature_error_px": float(np.mean(np.linalg.norm(
                       meas.uv_true - uv_d_true, axis=1)))})
    _v1_json(w, Topic.ERRORS, "tfvs.Errors", errors, t_ns)
    _v1_json(w, Topic.TWIST, "tfvs.Twist", {"v": u.twist[:3], "w": u.twist[3:]}, t_ns)
    if diag.d_star_hat is not None:
        _v1_json(w, Topic.ADAPTIVE, "tfvs.Adaptive", {"d_star_hat": diag.d_star_hat}, t_ns)
    if V is not None:
        _v1_json(w, Topic.LYAPUNOV, "tfvs.Lyapunov", {"V": V, "d_star_true": d_star}, t_ns)
    _v1_json(w, Topic.TRUE_POSE, "tfvs.Pose", {"w_T_c": w_T_c}, t_ns)
    w.write_frame_transforms(Topic.TF, [(Frame.WORLD, Frame.CAMERA, w_T_c),
                                        (Frame.WORLD, Frame.DESIRED, scn.w_T_d)], t_ns)


@contextmanager
def v1_writer():
    """``run_servo`` logging through the v1 per-topic frame writer."""
    saved, batch = runlog.write_frame, servo_module.FRAME_BATCH
    runlog.write_frame = _v1_write_frame
    servo_module.FRAME_BATCH = 1  # frame by frame, through write_frame
    try:
        yield
    finally:
        runlog.write_frame, servo_module.FRAME_BATCH = saved, batch


# ------------------------------------------------------------------ the split


STAGES = ("sensor", "controller", "log", "plant")


@contextmanager
def timed_stages(acc: dict):
    """``run_servo`` with its stages' CPU time added to ``acc[stage]`` (ns)."""
    saved = {name: getattr(servo_module, name)
             for name in ("make_sensor", "make_plant", "new_controller")}
    saved_drain = runlog.FrameLog._drain_locked

    def timed(f, stage):
        def call(*args, **kwargs):
            t0 = time.process_time_ns()
            try:
                return f(*args, **kwargs)
            finally:
                acc[stage] += time.process_time_ns() - t0
        return call

    def wrap(name, method, stage):
        def make(*args, **kwargs):
            obj = saved[name](*args, **kwargs)
            setattr(obj, method, timed(getattr(obj, method), stage))
            return obj
        return make

    servo_module.make_sensor = wrap("make_sensor", "measure", "sensor")
    servo_module.new_controller = wrap("new_controller", "step", "controller")
    servo_module.make_plant = wrap("make_plant", "step", "plant")
    runlog.FrameLog._drain_locked = timed(saved_drain, "log")  # a batch of frames, encoded
    try:
        yield
    finally:
        for name, f in saved.items():
            setattr(servo_module, name, f)
        runlog.FrameLog._drain_locked = saved_drain


def split(repeats: int = 5) -> dict[str, dict[str, float]]:
    """``{"log": {stage: µs}, "no log": {...}}``: median CPU time per frame of each stage
    (:data:`STAGES`), of the rest of ``run_servo`` and the total, 9 points."""
    ds, ref = _dataset()
    runs = {"log": [], "no log": []}
    with tempfile.TemporaryDirectory() as d:
        run_servo(ds, ref)  # warm-up: the kernels' first calls
        for i in range(repeats):
            for name in runs:
                acc = dict.fromkeys(STAGES, 0)
                with timed_stages(acc):
                    t0 = time.process_time_ns()
                    res = run_servo(ds, ref, out=Path(d) / f"s{i}.mcap" if name == "log"
                                    else None)
                    total = time.process_time_ns() - t0
                n = res.summary["iterations"]
                row = {k: v / n / 1e3 for k, v in acc.items()}
                row["rest"] = total / n / 1e3 - sum(row.values())
                row["total"] = total / n / 1e3
                runs[name].append(row)
    return {name: {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
            for name, rows in runs.items()}


# ------------------------------------------------------------------ rows


def _row(metric, median_us, target_us, ratio, ratio_to):
    return {"metric": metric, "target": "" if target_us is None else f"<= {target_us:g} µs",
            "median_us": round(median_us, 1), "unit": "µs CPU/frame", "ratio": round(ratio, 3),
            "ratio_to": ratio_to,
            "met": None if target_us is None else bool(median_us <= target_us)}


def rows(repeats: int = 5) -> list[dict]:
    """The rows of ``make bench``'s table (benchmarks/bench.py): keys ``metric``, ``target``,
    ``median_us``, ``unit``, ``ratio``, ``ratio_to``, ``met``."""
    ds, ref = _dataset()
    t = per_frame_us({"log": (ds, ref, True, None), "no log": (ds, ref, False, None),
                      "v1": (ds, ref, True, v1_writer)}, repeats)
    ref_name = "the same frame logged by format version 1's per-topic writer (same process)"
    out = [
        _row("free-camera frame with log", t["log"], 200, t["log"] / t["v1"], ref_name),
        _row("free-camera frame without log", t["no log"], 100, t["no log"] / t["log"],
             "the frame with log"),
        _row("reference: frame with the v1 per-topic log", t["v1"], None, 1.0, ref_name),
    ]
    for n in POINT_COUNTS:
        if n == 9:
            logged, bare = t["log"], t["no log"]
        else:
            dsn, refn = _dataset(n)
            tn = per_frame_us({"log": (dsn, refn, True, None),
                               "no log": (dsn, refn, False, None)}, repeats)
            logged, bare = tn["log"], tn["no log"]
        out.append(_row(f"logged frame, {n} points", logged, None, logged / bare,
                        f"the frame without log, {n} points"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--split", action="store_true",
                    help="where a 9-point frame's CPU time goes, instead of the rows")
    args = ap.parse_args()
    if args.split:
        print(f"general_motion, free camera, points mode, proposed, 9 points; {FRAMES} "
              f"frames per run, median of {args.repeats} runs, µs CPU per frame")
        for name, row in split(args.repeats).items():
            total = row["total"]
            parts = "  ".join(f"{k} {v:.1f} ({100 * v / total:.0f} %)" for k, v in row.items()
                              if k != "total")
            print(f"  {name:7s} total {total:.1f}: {parts}")
        return
    print(f"general_motion, free camera, points mode, proposed; {FRAMES} frames per run, "
          f"median CPU time of {args.repeats} interleaved runs")
    for r in rows(args.repeats):
        print(f"  {r['metric']:45s} {r['median_us']:9.1f} µs  x{r['ratio']:.3f} "
              f"of {r['ratio_to']}  {r['target']} {'' if r['met'] is None else r['met']}")


if __name__ == "__main__":
    main()
