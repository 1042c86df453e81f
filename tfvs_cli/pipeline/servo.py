"""``tfvs servo``: the closed loop, every frame logged to MCAP.

Each frame: measure the current view (noise from the seeded ``servo`` stream), hand the
observation to the controller, log, test the stop rule, then let the plant follow the twist
for one frame period.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from tfvs_cli.config.scenario import ScenarioConfig, config_hash
from tfvs_cli.control.base import Observation, Task
from tfvs_cli.errors import ConfigError, Degenerate, FeatureLost, PlantLimit, TooFewPoints
from tfvs_cli.logs import LogWriter, Topic
from tfvs_cli.logs.records import Summary, from_mapping
from tfvs_cli.pipeline.outputs import make_parents
from tfvs_cli.pipeline.progress import progress_bar
from tfvs_cli.pipeline.record import Dataset
from tfvs_cli.pipeline.reference import normalized_views, true_d_star
from tfvs_cli.pipeline.runlog import FrameLog, write_header
from tfvs_cli.reference import Reference
from tfvs_cli.world import batch
from tfvs_cli.world.latency import DelayedSensor
from tfvs_cli.world.plants import make_plant
from tfvs_cli.world.scenario import pose_error, view_of
from tfvs_cli.world.seeding import STREAM_SERVO, rng_for
from tfvs_cli.world.sensors import border_min, make_sensor

#: Run outcomes of a closed loop and their statuses; anything else raised is a bug.
OUTCOMES = (FeatureLost, Degenerate, PlantLimit, TooFewPoints, np.linalg.LinAlgError)
#: Frames a run log encodes at a time (:class:`~tfvs_cli.pipeline.runlog.FrameLog`).
FRAME_BATCH = 64


@dataclass(eq=False)
class ServoResult:
    """Summary of one closed loop (also written as the log's last message).

    ``trajectory`` (with ``keep_trajectory=True``) holds per-frame arrays: ``uv`` (K, N, 2)
    true projections, ``uv_meas`` (K, N, 2), ``w_T_c`` (K, 4, 4) true poses, ``twist`` (K, 6),
    ``error`` (K,) the controller's error norm, ``t`` (K,) s; plus ``uv_d`` (N, 2); under
    partial visibility also ``weights`` (K, N) (NaN rows of ``uv_meas``: points not measured).
    """

    summary: dict
    trajectory: dict = field(default_factory=dict)

    @property
    def converged(self) -> bool:
        return bool(self.summary["converged"])


def controller_params(cfg: ScenarioConfig, method: str) -> dict:
    """The configured parameters of one method (``controller.params.<method>``, loop gains
    times ``controller.gain_scale``)."""
    return cfg.controller.of(method)


def build_task(ds: Dataset, ref: Reference) -> Task:
    """The constant data of the task: reference, desired/initial points, truths for baselines."""
    m_i, m_d = normalized_views(ds)
    return Task(ref, m_d, m_i, Z_d=ds.desired.Z.copy(), d_T_i_true=ds.scenario.d_T_i.copy())


def final_feature_errors(ds: Dataset, w_T_c: np.ndarray) -> dict:
    """The paper's final errors e_T, e_R, e_I of section 6.2.1 (named ``err_T``, ``err_R``,
    ``err_I`` here: ``e_T`` is the error feature (31)) and the mean pixel error, noise-free."""
    scn = ds.scenario
    e_t, e_r = pose_error(w_T_c, scn.w_T_d)
    uv_f, _ = view_of(scn, w_T_c)
    uv_d, _ = view_of(scn, scn.w_T_d)
    m_f, m_d = scn.camera.pixels_to_normalized(uv_f), scn.camera.pixels_to_normalized(uv_d)
    return {
        "err_T": e_t,
        "err_R": e_r,
        "err_I": float(np.mean(np.linalg.norm(m_f - m_d, axis=1))),
        "px": float(np.mean(np.linalg.norm(uv_f - uv_d, axis=1))),
    }


def new_controller(ds: Dataset, ref: Reference, method: str):
    """The configured controller of ``method`` on the task of ``ds`` and ``ref``.

    Raises
    ------
    ConfigError
        The controller's parameters are invalid.
    """
    from tfvs_cli.control.registry import make_controller

    try:
        return make_controller(method, build_task(ds, ref), controller_params(ds.cfg, method))
    except ValueError as exc:
        raise ConfigError(f"{ds.path}: controller: {exc}") from None


def run_servo(
    ds: Dataset,
    ref: Reference,
    *,
    method: str | None = None,
    out: str | os.PathLike | None = None,
    progress: bool = False,
    keep_trajectory: bool = False,
    live=None,
) -> ServoResult:
    """Run one closed loop.

    Parameters
    ----------
    ds : Dataset
    ref : Reference
    method : str, optional
        Controller name (default: the dataset's ``controller.method``).
    out : path, optional
        Run log (MCAP). None runs without a log (studies).
    progress : bool
        Show a progress bar on stderr.
    keep_trajectory : bool
        Keep per-frame poses, points, twists and errors in the result (studies, figures).
    live : tfvs_cli.logs.live.LiveServer, optional
        Serve the log's channels over the Foxglove WebSocket protocol as they are written,
        each frame paced by ``live.pace`` (needs ``out``). The caller closes it.

    Returns
    -------
    ServoResult
        ``summary["status"]`` is one of ``converged``, ``max_iterations``, ``stalled``,
        ``feature_loss`` / ``out_of_view`` (a point left the image), ``degenerate``,
        ``plant_limit``, ``interrupted`` (:data:`tfvs_cli.errors.STATUSES`). ``iterations``
        counts the frames whose command was computed.

    Raises
    ------
    ConfigError
        The controller's parameters are invalid.
    Exception
        Anything that is not a run outcome (a bug); the log is closed first, with a summary
        of status ``error``.
    """
    if live is not None and out is None:
        raise ValueError("live needs out: the live server mirrors the run log")
    cfg = ds.cfg
    method = method or cfg.controller.method
    ctl = new_controller(ds, ref, method)
    scn = ds.scenario
    plant = make_plant(cfg, scn)
    plant.reset(ds.initial.w_T_c)
    sensor = make_sensor(cfg, scn)
    sensor.start(ds.initial.uv)
    rng = rng_for(cfg.seed, STREAM_SERVO)
    stop = cfg.stop
    K_inv = np.linalg.inv(scn.K_used)
    d_star = true_d_star(ds, ref)
    uv_d_true = view_of(scn, scn.w_T_d)[0]
    lyap = getattr(ctl, "lyapunov", None)
    # partial visibility: methods with a ``min_points`` take weights; the others stop at the
    # first point out of view, as without partial visibility
    weighted = getattr(ctl, "min_points", None) is not None
    bar = None
    if progress:
        bar = progress_bar(stop.max_iterations, f"servo {method}", "frame", leave=False)
    stop_signal = _StopOnSignal()
    status, message, k, done = "max_iterations", "iteration limit reached", 0, 0
    traj = {key: [] for key in ("uv", "uv_meas", "w_T_c", "twist", "error")}
    min_border, path_len = np.inf, 0.0
    rules = StopRules(stop)
    wall0 = time.perf_counter()
    writer = frames = None
    try:
        if out is not None:
            make_parents(out)
            writer = LogWriter(out, kind="run", flush_interval_s=cfg.log.flush_interval_s,
                               live=live)
            write_header(writer, ds, ref, method)
            # frames in batches, except for a live viewer and for images (whose buffers the
            # renderer may reuse)
            frames = FrameLog(writer, ds, uv_d_true, batch=1 if live is not None or (
                cfg.camera.mode != "points" and cfg.log.images) else FRAME_BATCH)
        for k in range(stop.max_iterations):
            if stop_signal.received:  # at a frame boundary: the log stays whole
                raise KeyboardInterrupt
            t_ns = round(k * scn.dt * 1e9)
            if live is not None:
                live.pace(t_ns)  # between frames: outside the writer's lock
            w_T_c = plant.w_T_c
            try:
                meas = sensor.measure(w_T_c, rng)
                weights = meas.weights
                # the camera's path: the view now, also when the controller gets a delayed one
                now = sensor.current if isinstance(sensor, DelayedSensor) else meas
                if weights is None:
                    min_border = min(min_border, border_min(scn.camera, now.uv_true))
                else:
                    min_border = min(min_border, _closest_approach(scn.camera, now))
                    if not weighted and not meas.visible.all():
                        i = int(np.argmin(meas.visible))
                        raise FeatureLost(f"point {i} out of view ({method} takes no weights)")
                    weights = weights if weighted else None
                # the lockstep engine's stages with one loop (tfvs_cli.pipeline.lockstep)
                m_c = batch.normalize(meas.uv[None], K_inv[None])[0]
                c_T_d = batch.relative_poses(w_T_c[None], scn.w_T_d[None])[0]
                u = ctl.step(Observation(k, scn.dt, m_c, Z_c=meas.Z, c_T_d=c_T_d,
                                         weights=weights))
            except OUTCOMES as exc:
                # a point out of view while servoing is the method's failure, not the start's
                status = (FeatureLost.status if isinstance(exc, FeatureLost)
                          else getattr(exc, "status", Degenerate.status))
                message = f"frame {k}: {exc}"
                break
            if keep_trajectory:
                for key, val in (("uv", meas.uv_true), ("uv_meas", meas.uv), ("w_T_c", w_T_c),
                                 ("twist", u.twist), ("error", u.error)):
                    traj[key].append(val)
                if meas.weights is not None:
                    traj.setdefault("weights", []).append(meas.weights)
            if writer is not None:
                V = None if lyap is None else lyap(u, d_star)
                frames.add(t_ns, k, meas, m_c, w_T_c, u, d_star, V, plant.state())
            done = k + 1
            if bar is not None:
                bar.update(1)
                if k % 10 == 0:
                    bar.set_postfix(error=f"{u.error:.2e}")
            ended = rules.check(u.error, k)
            if ended is not None:
                status, message = ended
                break
            try:
                plant.step(u.twist, scn.dt)
            except PlantLimit as exc:
                status, message = exc.status, f"frame {k}: {exc}"
                break
            path_len += float(batch.translation_steps(w_T_c[None], plant.w_T_c[None])[0])
    except KeyboardInterrupt:
        status, message = "interrupted", f"interrupted at frame {k}"
    except BaseException as exc:  # a bug: the log says so, and the error goes on
        status, message = "error", f"frame {k}: {type(exc).__name__}: {exc}"
        raise
    finally:
        stop_signal.restore()
        if bar is not None:
            bar.close()
        summary = _summary(ds, cfg, method, status, message, done, plant.w_T_c, path_len,
                           min_border, time.perf_counter() - wall0, out)
        if writer is not None:
            try:
                if frames is not None:
                    frames.drain()  # before the summary, which ends the log
                writer.write_record(Topic.SUMMARY, from_mapping(Summary, summary),
                                    round(done * scn.dt * 1e9))
            finally:
                writer.close()
    trajectory = kept_trajectory(traj, scn.dt, uv_d_true, plant.w_T_c) if keep_trajectory \
        else {}
    return ServoResult(summary, trajectory)


def kept_trajectory(traj: dict, dt: float, uv_d: np.ndarray, w_T_f: np.ndarray) -> dict:
    """The per-frame lists of a loop as the arrays of :attr:`ServoResult.trajectory`."""
    trajectory = {key: np.array(val) for key, val in traj.items()}
    trajectory["t"] = np.arange(len(trajectory["error"])) * dt
    trajectory["uv_d"] = uv_d
    trajectory["w_T_c_final"] = w_T_f
    return trajectory


class StopRules:
    """The stop rules of a closed loop (``stop.*``), shared by :func:`run_servo` and the
    lockstep engine: converged below ``error_tol``; stalled after ``stall_frames`` frames
    without a 1 % decrease of the best error."""

    def __init__(self, stop):
        self.stop = stop
        self.best_error, self.best_k = np.inf, 0

    def check(self, error: float, k: int) -> tuple[str, str] | None:
        """``(status, message)`` if frame ``k``'s controller error ends the loop, else None."""
        stop = self.stop
        if error < stop.error_tol:
            return "converged", f"error below {stop.error_tol:g} at frame {k}"
        if error < 0.99 * self.best_error:
            self.best_error, self.best_k = error, k
        elif stop.stall_frames and k - self.best_k >= stop.stall_frames:
            return "stalled", (f"error levelled off at {self.best_error:.2e} "
                               f"({stop.stall_frames} frames without a 1 % decrease)")
        return None


def _closest_approach(camera, meas) -> float:
    """Smallest border distance of the true projections of the points in front, px
    (negative once a point has left the image; -inf when every point is behind)."""
    front = camera.in_front(meas.Z)
    if not front.any():
        return -np.inf
    return float(camera.border_distance(meas.uv_true[front]).min())


class _StopOnSignal:
    """SIGINT and SIGTERM set a flag that the loop reads between frames, instead of raising
    inside the log writer (which could cut a chunk in half). Only in the main thread; the
    previous handlers come back on :meth:`restore`."""

    def __init__(self):
        self.received = False
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                if signal.getsignal(sig) is not signal.SIG_IGN:  # pool workers ignore them
                    self._old[sig] = signal.signal(sig, self._set)

    def _set(self, signum, frame):
        self.received = True

    def restore(self) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old = {}


def _summary(ds: Dataset, cfg: ScenarioConfig, method: str, status: str, message: str,
             frames: int, w_T_f, path_len: float, min_border: float, wall_s: float,
             out) -> dict:
    """The run summary; a run that ended within the success thresholds is ``converged``."""
    stop = cfg.stop
    fe = final_feature_errors(ds, w_T_f)
    success = (fe["err_T"] < stop.success_translation_m
               and np.rad2deg(fe["err_R"]) < stop.success_rotation_deg)
    if status in ("max_iterations", "stalled") and success:
        status, message = "converged", message + "; final pose within the success thresholds"
    return {
        "converged": status == "converged",
        "status": status,
        "message": message,
        "method": method,
        "plant": cfg.plant.type,
        "camera_mode": cfg.camera.mode,
        "iterations": frames,
        "time_s": frames * ds.scenario.dt,
        "final_translation_error_m": fe["err_T"],
        "final_rotation_error_rad": fe["err_R"],
        "final_feature_error": {"err_T": fe["err_T"], "err_R": fe["err_R"],
                                "err_I": fe["err_I"]},
        "final_feature_error_px": fe["px"],
        "path_length_m": path_len,
        "min_border_distance_px": min_border,
        "seed": cfg.seed,
        "config_hash": config_hash(cfg),
        "wall_s": wall_s,
        "log_path": None if out is None else str(out),
    }
