"""The lockstep engine: B closed loops advanced frame by frame together, in one process.

The stages that are not the controller (projection, visibility check, border distance,
normalisation, relative pose, free-camera integration, path length) run once per frame over
every active loop (:mod:`tfvs_cli.world.batch`). The controllers step by the lean twin of
their ``step`` (:func:`tfvs_cli.control.base.twist_step`: the same kernel calls, without the
diagnostics a loop without a log does not keep); those of a class with a batch form of it
(``lockstep``: proposed, tensor-pose, IBVS) step together, one kernel call per stage of the
step over the loops (:mod:`tfvs_cli.control._kernels`), and a loop that a stage leaves out
steps alone. Each loop draws its noise from its own seeded ``servo`` stream in the order of
:func:`~tfvs_cli.pipeline.servo.run_servo`. :func:`run_servo` uses the same stage
functions with B = 1, so every loop's summary and trajectory are those of its single run, bit
for bit (tests/test_batched.py). A loop that stops (converged, stalled, feature loss,
degenerate, too few points) leaves the batch; the others go on.

Eligible loops (:func:`eligible`): free camera, ``points`` mode, no partial visibility, no
latency, no log. Anything else goes through :func:`run_servo`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from tfvs_cli import jit
from tfvs_cli.control.base import twist_step
from tfvs_cli.errors import Degenerate, FeatureLost
from tfvs_cli.pipeline.record import Dataset
from tfvs_cli.pipeline.servo import (
    OUTCOMES,
    ServoResult,
    StopRules,
    _StopOnSignal,
    _summary,
    kept_trajectory,
    new_controller,
)
from tfvs_cli.world import batch
from tfvs_cli.world.scenario import view_of
from tfvs_cli.world.seeding import STREAM_SERVO, rng_for
from tfvs_cli.world.sensors import check_visible


def eligible(ds: Dataset) -> bool:
    """Whether the loop of ``ds`` can run in lockstep: free camera, ``points`` mode, no
    partial visibility and no latency (the stages :mod:`tfvs_cli.world.batch` covers)."""
    cfg = ds.cfg
    m = cfg.measurement
    pv = m.partial_visibility
    return (cfg.plant.type == "free" and cfg.camera.mode == "points"
            and not m.latency_frames and not m.latency_jitter_frames
            and (pv is None or not pv.enabled))


@dataclass(eq=False)
class _Loop:
    """One loop's state in the batch."""

    ds: Dataset
    method: str
    ctl: object
    rng: np.random.Generator
    rules: StopRules
    status: str = "max_iterations"
    message: str = "iteration limit reached"
    done: int = 0
    dt: float = 0.0  # the frame period, s (the scenario's)
    step: object = None  # (k, dt, m_c, Z_c, c_T_d) -> (twist, error), control.base.twist_step
    rows: list = field(default_factory=list)  # its row in each frame's batch arrays
    twists: list = field(default_factory=list)
    errors: list = field(default_factory=list)

    def end(self, status: str, message: str) -> None:
        self.status, self.message = status, message


def _batch_steps(stepper_of: dict, seen_i: list, A_list: list, dt, m_c, Z) -> dict:
    """``{i: (twist, error)}`` of the frame's loops (rows i of ``m_c`` (B, N, 3), ``Z``
    (B, N), ``dt`` (B,)) that their controller class's stepper stepped; the others (not in
    a stepper, or left out by one) are stepped one by one."""
    groups = {}
    for i in seen_i:
        got = stepper_of.get(A_list[i])
        if got is not None:
            g = groups.setdefault(id(got[0]), (got[0], [], []))
            g[1].append(got[1])
            g[2].append(i)
    stepped = {}
    for stepper, rows, idx in groups.values():
        try:
            twist, error, ok = stepper.step(np.array(rows, dtype=np.int64), dt[idx], m_c[idx],
                                            Z[idx])
        except Exception as exc:  # a bug: the caller names a run of the batch
            exc.loop = A_list[idx[0]]
            raise
        for q, i in enumerate(idx):
            if ok[q]:
                stepped[i] = (twist[q], error[q])
    return stepped


def run_lockstep(jobs) -> list[ServoResult]:
    """Run eligible closed loops in lockstep, without a log, keeping their trajectories.

    Parameters
    ----------
    jobs : sequence of (Dataset, Reference, str)
        Each loop's dataset, reference and controller name; every dataset must be
        :func:`eligible` and all must have the same number of scene points.

    Returns
    -------
    list of ServoResult
        In the order of ``jobs``; each equals ``run_servo(ds, ref, method=...,
        keep_trajectory=True)`` except for ``summary["wall_s"]``, which is the batch's wall
        time shared in proportion to each loop's frames.

    Raises
    ------
    ValueError
        A dataset that is not eligible, or different numbers of points.
    ConfigError
        A controller's parameters are invalid.
    Exception
        Anything a controller raises that is not a run outcome (a bug), with the index of
        its loop in ``jobs`` as the attribute ``loop``.
    """
    jobs = list(jobs)
    if not jobs:
        return []
    for ds, _, _ in jobs:
        if not eligible(ds):
            raise ValueError(f"{ds.path}: not eligible for the lockstep engine")
    if len({len(ds.scenario.points_w) for ds, _, _ in jobs}) > 1:
        raise ValueError("jobs: every loop of a batch must have the same number of points")
    loops = [_Loop(ds, method, new_controller(ds, ref, method or ds.cfg.controller.method),
                   rng_for(ds.cfg.seed, STREAM_SERVO), StopRules(ds.cfg.stop))
             for ds, ref, method in jobs]
    for lp in loops:
        lp.method = lp.method or lp.ds.cfg.controller.method
        lp.dt = lp.ds.scenario.dt
        lp.step = twist_step(lp.ctl)
    # loops stepped together, one kernel call per stage: the lean twins of a class that has
    # a batch form of them (its ``lockstep``); {loop: (stepper, the loop's row in it)}
    members = {}
    for b, lp in enumerate(loops):
        if getattr(lp.step, "__self__", None) is lp.ctl and hasattr(type(lp.ctl), "lockstep"):
            members.setdefault(type(lp.ctl), []).append(b)
    stepper_of = {}
    for cls, bs in members.items():
        stepper = cls.lockstep([loops[b].ctl for b in bs])
        if stepper is not None:
            stepper_of.update({b: (stepper, r) for r, b in enumerate(bs)})
    scns = [lp.ds.scenario for lp in loops]
    points_w = np.stack([s.points_w for s in scns]).astype(float)
    K = np.stack([s.camera.K for s in scns]).astype(float)
    K_inv = np.stack([np.linalg.inv(s.K_used) for s in scns])
    w_T_d = np.stack([s.w_T_d for s in scns]).astype(float)
    width = np.array([[s.camera.width] for s in scns])
    height = np.array([[s.camera.height] for s in scns])
    dt = np.array([s.dt for s in scns], dtype=float)
    std = [lp.ds.cfg.measurement.pixel_noise_std for lp in loops]
    if any(sd < 0 for sd in std):
        raise ValueError("pixel noise std must be >= 0")
    margin = np.array([[lp.ds.cfg.measurement.min_border_px] for lp in loops])
    max_it = np.array([lp.ds.cfg.stop.max_iterations for lp in loops])
    w_T_c = np.stack([np.array(lp.ds.initial.w_T_c, dtype=float) for lp in loops])
    # min(min_border, border) and the sum of the steps of each loop, on the batch's arrays
    min_border = np.full(len(loops), np.inf)
    path_len = np.zeros(len(loops))
    # every frame's uv, uv_meas and w_T_c over its active loops, for the trajectories
    frames_uv, frames_uv_meas, frames_T, n_rows = [], [], [], 0
    shape_uv = points_w.shape[1:2] + (2,)
    active = np.flatnonzero(max_it > 0)
    stop_signal = _StopOnSignal()
    wall0 = time.perf_counter()
    k = 0
    try:
        while active.size:
            if stop_signal.received:
                raise KeyboardInterrupt
            A = active
            T = w_T_c[A]
            uv, Z = batch.project(T, points_w[A], K[A])
            # the visibility test of PointSensor.measure; its message from check_visible
            ok = (Z > 1e-3) & np.isfinite(uv).all(axis=2) & (uv[..., 0] >= margin[A]) \
                & (uv[..., 0] <= width[A] - 1 - margin[A]) & (uv[..., 1] >= margin[A]) \
                & (uv[..., 1] <= height[A] - 1 - margin[A])
            seen = ok.all(axis=1)
            for i in np.flatnonzero(~seen):
                lp = loops[A[i]]
                try:
                    check_visible(lp.ds.scenario, uv[i], Z[i], margin[A[i], 0])
                except FeatureLost as exc:
                    lp.end(FeatureLost.status, f"frame {k}: {exc}")
                else:  # pragma: no cover - the two tests disagree: a bug
                    raise AssertionError("visibility mask and check_visible disagree")
            # per-loop work on Python ints and lists (numpy scalars index lists slowly)
            seen_i = np.flatnonzero(seen).tolist()
            A_list = A.tolist()
            # each loop's draw from its own stream, in the order of run_servo; added at once
            noisy = [i for i in seen_i if std[A_list[i]] > 0]
            uv_meas = uv.copy()
            if noisy:
                uv_meas[noisy] = uv[noisy] + np.array(
                    [loops[A_list[i]].rng.normal(0.0, std[A_list[i]], size=shape_uv)
                     for i in noisy])
            A_seen = A[seen]
            border = batch.border_distance(uv[seen], width[A_seen], height[A_seen]).min(axis=1)
            old = min_border[A_seen]
            min_border[A_seen] = np.where(border < old, border, old)  # min(old, border)
            m_c = batch.normalize(uv_meas, K_inv[A])
            c_T_d = batch.relative_poses(T, w_T_d[A])
            frames_uv.append(uv)
            frames_uv_meas.append(uv_meas)
            frames_T.append(T)
            stepped = _batch_steps(stepper_of, seen_i, A_list, dt[A], m_c, Z) \
                if stepper_of and jit.available() else {}
            keep, twists = [], []
            for i in seen_i:
                b = A_list[i]
                lp = loops[b]
                try:
                    twist, error = stepped[i] if i in stepped else \
                        lp.step(k, lp.dt, m_c[i], Z[i], c_T_d[i])
                except Exception as exc:
                    if not isinstance(exc, OUTCOMES):
                        exc.loop = b  # a bug: the caller names the run that raised it
                        raise
                    lp.end(FeatureLost.status if isinstance(exc, FeatureLost)
                           else getattr(exc, "status", Degenerate.status), f"frame {k}: {exc}")
                    continue
                lp.rows.append(n_rows + i)
                lp.twists.append(twist)
                lp.errors.append(error)
                lp.done = k + 1
                ended = lp.rules.check(error, k)
                if ended is not None:
                    lp.end(*ended)
                    continue
                keep.append(i)
                twists.append(twist)
            n_rows += len(A_list)
            if keep:
                keep = np.array(keep)
                survivors = A[keep]
                moved = batch.integrate_free(T[keep], np.array(twists, dtype=float),
                                             dt[survivors])
                path_len[survivors] += batch.translation_steps(T[keep], moved)
                w_T_c[survivors] = moved
            else:
                survivors = A[:0]
            k += 1
            active = survivors[max_it[survivors] > k]
    except KeyboardInterrupt:
        for b in active:
            loops[b].end("interrupted", f"interrupted at frame {k}")
    finally:
        stop_signal.restore()
    wall = time.perf_counter() - wall0
    frames = max(1, sum(lp.done for lp in loops))
    arrays = [np.concatenate(f) if f else None for f in (frames_uv, frames_uv_meas, frames_T)]
    results = []
    for b, lp in enumerate(loops):
        ds = lp.ds
        summary = _summary(ds, ds.cfg, lp.method, lp.status, lp.message, lp.done,
                           w_T_c[b].copy(), float(path_len[b]), float(min_border[b]),
                           wall * lp.done / frames, None)
        uv_d = view_of(ds.scenario, ds.scenario.w_T_d)[0]
        traj = {key: a[lp.rows] if lp.rows else []
                for key, a in zip(("uv", "uv_meas", "w_T_c"), arrays, strict=True)}
        traj.update(twist=lp.twists, error=lp.errors)
        results.append(ServoResult(summary, kept_trajectory(traj, ds.scenario.dt, uv_d,
                                                            w_T_c[b].copy())))
    return results
