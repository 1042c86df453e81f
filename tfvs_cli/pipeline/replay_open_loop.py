"""Open-loop replay of a recorded run: the logged measurements, frame by frame, through any
controller under a perturbation.

The camera path is the recorded one: the recomputed twist is compared, not applied. What a
method would have commanded on the same images under noisy pixels, a coarse ^dR_i, ^dt_i or
coarse intrinsics measures its sensitivity to that perturbation, with no simulation at all:
only the log is read (:func:`load_recorded_run`), so a log from a real robot replays the same
way as one of ours.

A replay is a pure function of (log contents, method and its parameters, perturbation, seed):
:func:`replay_open_loop`. With no perturbation and the logged method and configuration it
reproduces every logged twist bit for bit (:func:`tfvs_cli.pipeline.replay.replay_run` checks
the same from the other side).

Deviations (:func:`deviation_metrics`) compare two replays of the same frames, frame by
frame: Δu_k = u_k - u_k^0 (twist, camera frame) and the controller's error norm. Their
integral over the recorded horizon is the open-loop pose drift: the body-frame twists
Δu_k held for one frame period each and composed on SE(3) as the plant would,
``D <- D @ se3_exp(dt * Δu_k)`` from ``D = I``; its translation (m) and rotation angle (rad)
say how far the perturbation would have pushed the camera within the horizon had nothing
corrected it.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field, replace

import numpy as np

from tfvs_cli import jit
from tfvs_cli.config.io import check_regular_file
from tfvs_cli.config.perturbations import perturb_pose
from tfvs_cli.config.scenario import ScenarioConfig, config_hash
from tfvs_cli.control.base import Observation
from tfvs_cli.control.registry import METHODS
from tfvs_cli.errors import ConfigError, Degenerate, FeatureLost
from tfvs_cli.geometry import (
    add_pixel_noise,
    pixels_to_normalized,
    rotation_angle,
    se3_exp,
    se3_inverse,
)
from tfvs_cli.logs import LogFormatError, Topic, read_log
from tfvs_cli.pipeline.record import Dataset, check_array
from tfvs_cli.pipeline.reference import compute_reference, normalized_views, reference_from_text
from tfvs_cli.pipeline.replay import dataset_from_run
from tfvs_cli.pipeline.servo import OUTCOMES, build_task, controller_params
from tfvs_cli.reference import Reference
from tfvs_cli.tensor import relative_pose_from_views
from tfvs_cli.world.scenario import build_scenario
from tfvs_cli.world.seeding import STREAM_REPLAY, rng_for

#: Channels an open-loop replay reads (the images are not needed).
REPLAY_TOPICS = (Topic.FEATURES, Topic.TWIST, Topic.ERRORS, Topic.TRUE_POSE)
#: Twist components, in the order of a twist (v, w).
AXES = ("vx", "vy", "vz", "wx", "wy", "wz")


@dataclass(frozen=True, eq=False)
class RecordedRun:
    """What a run log holds for an open-loop replay.

    Attributes
    ----------
    path : str
    dataset : Dataset
        The dataset the run came from (config, scenario, the taught views F_d, F_i).
    reference : Reference
        The reference the run used (Algorithm 1 output).
    method : str
        The logged method.
    config_hash : str
        Hash of the logged configuration (its integrity checked against the stored text).
    k : ndarray, shape (F,)
        Frame indices.
    uv : ndarray, shape (F, N, 2) or None
        Measured pixels of every frame (None when the log holds no pixels).
    m : ndarray, shape (F, N, 3)
        Normalised points the controller saw.
    Z : ndarray, shape (F, N) or None
        True depths, m (simulated logs only).
    w_T_c : ndarray, shape (F, 4, 4) or None
        True camera poses (simulated logs only).
    twist : ndarray, shape (F, 6)
        Logged twists (v, w), m/s and rad/s.
    error : ndarray, shape (F,) or None
        Logged error norm of the method (``/servo/errors`` ``error``).
    truncated : bool
    """

    path: str
    dataset: Dataset
    reference: Reference
    method: str
    config_hash: str
    k: np.ndarray
    uv: np.ndarray | None
    m: np.ndarray
    Z: np.ndarray | None
    w_T_c: np.ndarray | None
    twist: np.ndarray
    error: np.ndarray | None
    truncated: bool
    kernels: str = "numpy"  # provenance.kernels (tfvs_cli.jit.describe); older logs: numpy

    @property
    def frames(self) -> int:
        return len(self.k)

    @property
    def dt(self) -> float:
        """Frame period, s."""
        return self.dataset.scenario.dt


def load_recorded_run(path: str | os.PathLike, *, measurements: str = "logged",
                      tracker: str = "blobs", detector: dict | None = None,
                      tracker_params: dict | None = None) -> RecordedRun:
    """Read what an open-loop replay needs from a run log.

    With ``measurements="images"`` the pixels of every frame come from the logged images,
    detected and tracked again (:func:`tfvs_cli.pipeline.image_replay.measurements_from_images`
    with ``tracker``, ``detector`` and ``tracker_params``), so that the replay carries the
    noise of the real measurement chain, or of another tracker or threshold; the run is cut
    at the first frame the tracker loses. Otherwise the logged measurements are used.

    Raises
    ------
    LogFormatError
        Not a tfvs run log; metadata ``views`` (the taught views, which the controller's task
        needs), ``config``, ``reference`` or ``provenance`` missing; no ``/servo/features`` or
        ``/servo/twist`` messages; a malformed frame. The message names the file and the
        channel.
    ConfigError
        The path is not a regular file, or the stored configuration is invalid.
    """
    check_regular_file(path, "run log")
    path = str(path)
    log = read_log(path, topics=REPLAY_TOPICS)
    if log.kind != "run":
        raise LogFormatError(f"{path}: is a tfvs {log.kind} log, not a run log")
    md = log.metadata
    if "views" not in md:
        raise LogFormatError(f"{path}: metadata 'views': missing; an open-loop replay needs "
                             "the recorded teach views F_d, F_i (the controller's m_d, m_i; "
                             "coarse_pose and coarse_K regenerate the reference from them)")
    for topic, what in ((Topic.FEATURES, "the recorded measurements of every frame"),
                        (Topic.TWIST, "the logged twists to compare with")):
        if topic not in log.channels or not log.channels[topic].n_messages:
            raise LogFormatError(f"{path}: {topic}: no messages; an open-loop replay needs "
                                 f"{what}")
    ds = dataset_from_run(log)
    ref = reference_from_text(md["reference"]["yaml"], f"{path} (reference)")
    method = md["provenance"].get("method")
    if method not in METHODS:
        raise LogFormatError(f"{path}: provenance.method: not a method of this version "
                             f"({', '.join(METHODS)}), got {method!r}")
    feats = log.messages(Topic.FEATURES)
    twists = log.messages(Topic.TWIST)
    n = min(len(feats), len(twists))
    errs = log.messages(Topic.ERRORS) if Topic.ERRORS in log.channels else []
    poses = log.messages(Topic.TRUE_POSE) if Topic.TRUE_POSE in log.channels else []
    n_pts = len(ds.scenario.points_w)
    k, uv, m, Z, T, tw, er = [], [], [], [], [], [], []
    has_uv, has_Z = True, True
    has_T, has_err = len(poses) >= n, len(errs) >= n
    for i in range(n):
        (t_f, f), (t_t, u) = feats[i], twists[i]
        if t_f != t_t or not isinstance(f, dict) or not isinstance(u, dict):
            raise LogFormatError(f"{path}: damaged: frame {i}: {Topic.FEATURES} and "
                                 f"{Topic.TWIST} do not pair up (log times {t_f}, {t_t})")
        try:
            k.append(int(f["k"]))
            m.append(check_array(f["m"], (n_pts, 3), f"{Topic.FEATURES}[{i}].m", path))
            tw.append(np.concatenate([
                check_array(u["v"], (3,), f"{Topic.TWIST}[{i}].v", path),
                check_array(u["w"], (3,), f"{Topic.TWIST}[{i}].w", path)]))
        except (KeyError, TypeError, ValueError) as exc:
            raise LogFormatError(f"{path}: damaged: frame {i} is malformed ({exc})") from None
        has_uv = has_uv and f.get("uv") is not None
        if has_uv:
            uv.append(check_array(f["uv"], (n_pts, 2), f"{Topic.FEATURES}[{i}].uv", path))
        has_Z = has_Z and f.get("Z") is not None
        if has_Z:
            Z.append(check_array(f["Z"], (n_pts,), f"{Topic.FEATURES}[{i}].Z", path))
        if has_T:
            p = poses[i][1]
            has_T = isinstance(p, dict) and p.get("w_T_c") is not None and poses[i][0] == t_f
            if has_T:
                T.append(check_array(p["w_T_c"], (4, 4), f"{Topic.TRUE_POSE}[{i}].w_T_c",
                                     path))
        if has_err:
            e = errs[i][1]
            has_err = isinstance(e, dict) and e.get("error") is not None and errs[i][0] == t_f
            if has_err:
                er.append(float(e["error"]))
    run = RecordedRun(
        path, ds, ref, method, config_hash(ds.cfg), np.array(k, dtype=int),
        np.array(uv) if has_uv else None, np.array(m), np.array(Z) if has_Z else None,
        np.array(T) if has_T else None, np.array(tw), np.array(er) if has_err else None,
        log.truncated, str(md["provenance"].get("kernels", "numpy")))
    if measurements == "images":
        run = _from_images(run, [f[0] for f in feats[:n]], tracker, detector or {},
                           tracker_params or {})
    return run


def _from_images(run: RecordedRun, t_frames, tracker: str, detector: dict,
                 tracker_params: dict) -> RecordedRun:
    """``run`` with the pixels of every frame re-measured from the logged images."""
    from dataclasses import replace

    from tfvs_cli.pipeline.image_replay import measurements_from_images

    meas = measurements_from_images(run.path, tracker=tracker, detector_params=detector,
                                    tracker_params=tracker_params)
    at = {int(t): j for j, t in enumerate(meas.t_ns)}
    idx = []
    for i, t in enumerate(t_frames):
        j = at.get(int(t))
        if j is None or not meas.valid[j].all():
            break  # no image for this frame, or the tracker lost a dot: the run ends here
        idx.append((i, j))
    if not idx:
        raise LogFormatError(f"{run.path}: {Topic.IMAGE}: no frame could be measured from "
                             "its image")
    rows = np.array([i for i, _ in idx])
    uv = np.array([meas.uv[j] for _, j in idx])
    K_inv = np.linalg.inv(run.dataset.scenario.K_used)
    cut = lambda a: None if a is None else a[rows]  # noqa: E731
    m = np.array([pixels_to_normalized(u, K_inv) for u in uv])
    return replace(run, k=run.k[rows], uv=uv, m=m,
                   Z=cut(run.Z), w_T_c=cut(run.w_T_c), twist=run.twist[rows],
                   error=cut(run.error))


@dataclass(frozen=True)
class OpenLoopPerturbation:
    """What a replay changes, resolved for one seed.

    Attributes
    ----------
    sigma_px : float
        Gaussian noise added to the recorded pixels of every frame, px (the seed's
        ``STREAM_REPLAY`` draws, one (N, 2) block per frame in frame order; the same standard
        normals at every sigma of a seed).
    pose_delta : tuple of 6 float or None
        Error on ^dR_i (θu, deg per axis) and the unit ^dt_i (fractions of its norm), see
        :func:`tfvs_cli.config.perturbations.perturb_pose`; the reference is regenerated.
    K_used : tuple of 4 float or None
        Believed intrinsics [fx, fy, cx, cy] px: the recorded pixels of the frames and of the
        taught views are normalised with them, and the reference is regenerated.
    from_pixels : bool
        Normalise the recorded pixels ``uv`` of every frame (as ``pixel_noise`` does at any
        sigma, 0 included) instead of taking the logged normalised points ``m``; implied by
        ``sigma_px > 0`` and ``K_used``.
    """

    sigma_px: float = 0.0
    pose_delta: tuple | None = None
    K_used: tuple | None = None
    from_pixels: bool = False

    @property
    def uses_pixels(self) -> bool:
        """Whether the frames are re-normalised from the recorded pixels."""
        return self.from_pixels or self.sigma_px > 0 or self.K_used is not None

    @property
    def is_none(self) -> bool:
        """Nothing changes: the replay reads the logged normalised points as they are."""
        return not self.uses_pixels and self.pose_delta is None


@dataclass(eq=False)
class OpenLoopResult:
    """One replay: per-frame twists (F', 6) and error norms (F',), F' <= F frames (fewer when
    the controller raised a run outcome at frame F'), the status (``ok`` or the outcome's)
    and a message."""

    twist: np.ndarray
    error: np.ndarray
    status: str = "ok"
    message: str = ""
    reference_regenerated: bool = False
    extra: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return len(self.twist)


def check_replayable(run: RecordedRun, method: str, cfg: ScenarioConfig,
                     pert: OpenLoopPerturbation) -> None:
    """Refuse a replay the log cannot support, naming the file and the channel.

    Raises
    ------
    LogFormatError
    """
    if pert.uses_pixels and run.uv is None:
        raise LogFormatError(f"{run.path}: {Topic.FEATURES}: the frames hold no pixels 'uv'; "
                             "pixel_noise and coarse_K perturb the recorded pixels")
    params = controller_params(cfg, method)
    if method == "pbvs" and params.get("pose") == "true" and run.w_T_c is None:
        raise LogFormatError(f"{run.path}: {Topic.TRUE_POSE}: no true poses; pbvs with "
                             "pose: true needs the true pose of every frame")
    if method == "ibvs" and params.get("depth", "mean") in ("current", "mean") \
            and run.Z is None:
        raise LogFormatError(f"{run.path}: {Topic.FEATURES}: the frames hold no depths 'Z'; "
                             f"ibvs with depth: {params.get('depth', 'mean')} needs them")


def _cell_dataset(run: RecordedRun, cfg: ScenarioConfig) -> Dataset:
    """The recorded dataset seen through ``cfg`` (same views; another believed K, another
    reference design)."""
    ds = run.dataset
    if cfg is ds.cfg:
        return ds
    return replace(ds, cfg=cfg, scenario=build_scenario(cfg))


def cell_reference(run: RecordedRun, cfg: ScenarioConfig,
                   pert: OpenLoopPerturbation) -> tuple[Reference, bool]:
    """The reference of a replay: the logged one, or regenerated by Algorithm 1 from the
    recorded teach views when the perturbation (coarse ^dR_i, ^dt_i; coarse K) or the
    method's ``reference.*`` overrides change it. Returns ``(reference, regenerated)``.

    Raises
    ------
    Degenerate, numpy.linalg.LinAlgError
        Algorithm 1 failed on the perturbed inputs (a run outcome: ``reference_failed``).
    """
    same_design = cfg.reference == run.dataset.cfg.reference
    if pert.pose_delta is None and pert.K_used is None and same_design:
        return run.reference, False
    ds = _cell_dataset(run, cfg)
    pose = None
    if pert.pose_delta is not None:
        m_i, m_d = normalized_views(ds)
        try:
            pose = relative_pose_from_views(
                m_i, m_d, pure_rotation_threshold=cfg.reference.pure_rotation_threshold_rad,
                refine=cfg.reference.refine_pose)
        except ValueError as exc:
            raise Degenerate(f"^dR_i, ^dt_i from the recorded views: {exc}") from None
        pose = perturb_pose(pose, pert.pose_delta)
    try:
        return compute_reference(ds, pose=pose), True
    except ValueError as exc:
        raise Degenerate(f"Algorithm 1: {exc}") from None


def cell_config(run: RecordedRun, overrides: dict | None, pert: OpenLoopPerturbation,
                source: str = "<replay>") -> ScenarioConfig:
    """The logged configuration with a method's ``controller.*`` / ``reference.*``
    overrides and the perturbation's believed intrinsics.

    Raises
    ------
    ConfigError
        An override that does not fit the logged configuration.
    """
    from tfvs_cli.config.overrides import apply_dotted
    from tfvs_cli.config.scenario import validate_config

    base = run.dataset.cfg
    ovr = dict(overrides or {})
    if pert.K_used is not None:
        ovr["measurement.K_used"] = [float(x) for x in pert.K_used]
    if not ovr:
        return base
    data = apply_dotted(base.dump(), ovr, source, "overrides")
    return validate_config(data, f"{source} (on {run.path})", "overrides")


def replay_open_loop(run: RecordedRun, method: str | None = None, *,
                     cfg: ScenarioConfig | None = None,
                     perturbation: OpenLoopPerturbation | None = None,
                     seed: int = 0) -> OpenLoopResult:
    """Feed the recorded frames through ``method`` under ``perturbation``, open loop.

    Parameters
    ----------
    run : RecordedRun
    method : str, optional
        Registry name (default: the logged method).
    cfg : ScenarioConfig, optional
        Configuration whose ``controller.params`` and ``reference`` apply (default: the
        logged one; see :func:`cell_config`).
    perturbation : OpenLoopPerturbation, optional
        Default: none.
    seed : int
        Seed of the pixel noise (stream ``STREAM_REPLAY``).

    Returns
    -------
    OpenLoopResult
        Status ``ok``, or ``reference_failed`` (Algorithm 1 on the perturbed inputs),
        ``degenerate``, ``feature_loss``: a run outcome stops the replay at that frame.

    Raises
    ------
    LogFormatError
        The log lacks what the replay needs (:func:`check_replayable`).
    ConfigError
        The controller's parameters are invalid.
    """
    # a log recorded on the numpy path replays bit for bit only on it (reference included)
    with jit.suspended() if run.kernels == "numpy" else contextlib.nullcontext():
        return _replay_open_loop(run, method, cfg, perturbation, seed)


def _replay_open_loop(run, method, cfg, perturbation, seed) -> OpenLoopResult:
    from tfvs_cli.control.registry import make_controller

    method = method or run.method
    cfg = cfg or run.dataset.cfg
    pert = perturbation or OpenLoopPerturbation()
    check_replayable(run, method, cfg, pert)
    try:
        ref, regenerated = cell_reference(run, cfg, pert)
    except (Degenerate, np.linalg.LinAlgError) as exc:
        return OpenLoopResult(np.zeros((0, 6)), np.zeros(0), "reference_failed",
                              f"Algorithm 1: {exc}", True)
    ds = _cell_dataset(run, cfg)
    try:
        ctl = make_controller(method, build_task(ds, ref), controller_params(cfg, method))
    except ValueError as exc:
        raise ConfigError(f"{run.path}: controller.params.{method}: {exc}") from None
    K_inv = np.linalg.inv(ds.scenario.K_used)
    rng = rng_for(seed, STREAM_REPLAY)
    w_T_d = ds.scenario.w_T_d
    twists, errors = [], []
    status, message = "ok", ""
    for i in range(run.frames):
        if pert.uses_pixels:
            uv = run.uv[i]
            if pert.sigma_px > 0:
                uv = add_pixel_noise(uv, pert.sigma_px, rng)
            m_c = pixels_to_normalized(uv, K_inv)
        else:
            m_c = run.m[i]
        c_T_d = None if run.w_T_c is None else se3_inverse(run.w_T_c[i]) @ w_T_d
        obs = Observation(int(run.k[i]), run.dt, m_c,
                          Z_c=None if run.Z is None else run.Z[i], c_T_d=c_T_d)
        try:
            u = ctl.step(obs)
        except OUTCOMES as exc:
            status = (FeatureLost.status if isinstance(exc, FeatureLost)
                      else getattr(exc, "status", Degenerate.status))
            message = f"frame {i}: {exc}"
            break
        twists.append(u.twist)
        errors.append(u.error)
    return OpenLoopResult(np.array(twists, dtype=float).reshape(-1, 6),
                          np.array(errors, dtype=float), status, message, regenerated)


def drift_pose(d_twist, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The twist deviations integrated on SE(3) as the plant integrates twists.

    Parameters
    ----------
    d_twist : array-like, shape (F, 6)
        Δu_k (m/s, rad/s), camera (body) frame.
    dt : float
        Frame period, s: each Δu_k is held for dt.

    Returns
    -------
    D : ndarray, shape (4, 4)
        ``D = se3_exp(dt Δu_0) @ ... @ se3_exp(dt Δu_{F-1})``.
    translation : ndarray, shape (F,)
        |t(D_k)| after each frame, m.
    rotation : ndarray, shape (F,)
        Rotation angle of D_k after each frame, rad.
    """
    d = np.asarray(d_twist, dtype=float).reshape(-1, 6)
    D = np.eye(4)
    trans, rot = np.zeros(len(d)), np.zeros(len(d))
    for k, x in enumerate(d):
        D = D @ se3_exp(dt * x)
        trans[k] = np.linalg.norm(D[:3, 3])
        rot[k] = rotation_angle(D[:3, :3])
    return D, trans, rot


def _rms(x) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def deviation_metrics(twist, base_twist, dt: float, error=None,
                      base_error=None) -> tuple[dict, dict]:
    """How a replay's twists and errors deviate from another replay's (or the log's) on the
    frames both have.

    Returns
    -------
    metrics : dict
        ``twist_dev_rms`` (rms over frames of |Δu_k|, the 6-vector norm mixing m/s and
        rad/s), ``twist_dev_max``, ``twist_dev_<axis>_rms`` for vx..wz, ``v_dev_rms`` and
        ``w_dev_rms`` (rms of |Δv_k|, m/s, and |Δw_k|, rad/s), ``error_dev_rms`` (rms of the
        error norms' difference; NaN without errors), ``drift_translation_m``,
        ``drift_rotation_rad`` (of :func:`drift_pose` at the end) and their maxima over the
        frames ``max_drift_translation_m``, ``max_drift_rotation_rad``.
    series : dict
        Per frame: ``dev`` |Δu_k|, ``drift_translation_m``, ``drift_rotation_rad``.
    """
    a, b = np.asarray(twist, float).reshape(-1, 6), np.asarray(base_twist, float).reshape(-1, 6)
    n = min(len(a), len(b))
    d = a[:n] - b[:n]
    norms = np.linalg.norm(d, axis=1)
    _, trans, rot = drift_pose(d, dt)
    out = {"twist_dev_rms": _rms(norms),
           "twist_dev_max": float(norms.max()) if n else float("nan")}
    for j, ax in enumerate(AXES):
        out[f"twist_dev_{ax}_rms"] = _rms(d[:, j])
    out["v_dev_rms"] = _rms(np.linalg.norm(d[:, :3], axis=1))
    out["w_dev_rms"] = _rms(np.linalg.norm(d[:, 3:], axis=1))
    if error is not None and base_error is not None:
        e = np.asarray(error, float)[:n] - np.asarray(base_error, float)[:n]
        out["error_dev_rms"] = _rms(e)
    else:
        out["error_dev_rms"] = float("nan")
    nan = float("nan")
    out.update(drift_translation_m=float(trans[-1]) if n else nan,
               drift_rotation_rad=float(rot[-1]) if n else nan,
               max_drift_translation_m=float(trans.max()) if n else nan,
               max_drift_rotation_rad=float(rot.max()) if n else nan)
    return out, {"dev": norms, "drift_translation_m": trans, "drift_rotation_rad": rot}


__all__ = ["AXES", "OpenLoopPerturbation", "OpenLoopResult", "RecordedRun",
           "check_replayable", "cell_config", "cell_reference", "deviation_metrics",
           "drift_pose", "load_recorded_run", "replay_open_loop"]
