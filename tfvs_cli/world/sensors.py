"""Camera modes: how a pose becomes measured pixels.

* ``points``: the true projection plus Gaussian pixel noise (the paper's simulation, 6.2.1).
* ``image``: a rendered 640x480 grayscale image of the dots, blob detection at teach time and
  blob tracking while servoing (the paper's experiments, 6.1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from tfvs_cli.config.scenario import ScenarioConfig
from tfvs_cli.errors import FeatureLost, OutOfView
from tfvs_cli.geometry import add_pixel_noise, se3_inverse
from tfvs_cli.world import batch
from tfvs_cli.world.scenario import Scenario, view_of


@dataclass(frozen=True, eq=False)
class Measurement:
    """One measured view.

    Attributes
    ----------
    uv : ndarray, shape (N, 2)
        Measured pixels, in the order of the scene points.
    uv_true : ndarray, shape (N, 2)
        True projections of the point centres.
    Z : ndarray, shape (N,)
        True depths, m.
    image : ndarray or None
        The rendered image (``image`` mode).
    visible : ndarray of bool, shape (N,), or None
        Under partial visibility: the points measured this frame (in front of the camera and
        inside the image); the rows of ``uv`` of the others are NaN. None: every point is
        measured (partial visibility off).
    weights : ndarray, shape (N,), or None
        Under partial visibility: each point's weight in [0, 1]
        (:func:`visibility_weights`); 0 wherever ``visible`` is False.
    """

    uv: np.ndarray
    uv_true: np.ndarray
    Z: np.ndarray
    image: np.ndarray | None = None
    visible: np.ndarray | None = None
    weights: np.ndarray | None = None


class Sensor(Protocol):
    """How a pose becomes measured pixels, in the order of the scene points.

    ``teach`` measures a taught view (``std``: the desired view's pixel noise in the points
    mode, None for the servo noise); ``start`` hands over the taught initial pixels before
    servoing; ``measure`` measures one servo frame. Randomness comes from the passed
    Generator only. A point out of the image raises :class:`~tfvs_cli.errors.OutOfView`, a
    lost track :class:`~tfvs_cli.errors.FeatureLost`.
    """

    def teach(self, w_T_c, rng: np.random.Generator, std: float | None = None) -> Measurement:
        ...

    def start(self, teach_uv: np.ndarray) -> None:
        ...

    def measure(self, w_T_c, rng: np.random.Generator) -> Measurement:
        ...



def smoothstep(s) -> np.ndarray:
    """``3 s^2 - 2 s^3`` on s clipped to [0, 1]: C1, slope 0 at both ends, at most 1.5."""
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def visibility_weights(d, margin_px: float, ramp_px: float) -> np.ndarray:
    """Feature weights from the distance to the image border (García-Aracil et al. 2005).

    ``w = smoothstep((d - margin_px) / ramp_px)``: 0 at ``margin_px`` px from the border or
    less (and outside the image), 1 from ``margin_px + ramp_px`` inwards.

    Jump bound: the border distance is 1-Lipschitz in the pixel and the smoothstep's slope is
    at most 1.5, so over one frame ``|w_k+1 - w_k| <= 1.5 |p_k+1 - p_k| / ramp_px`` for a
    point that moves by ``|p_k+1 - p_k|`` px (tested in tests/test_visibility.py).

    Parameters
    ----------
    d : array-like, shape (N,)
        Signed distance to the nearest border, px (negative outside; NaN = not measured).
    margin_px, ramp_px : float
        Border margin (>= 0) and ramp width (> 0), px.

    Returns
    -------
    w : ndarray, shape (N,)
        In [0, 1]; 0 where ``d`` is NaN.
    """
    d = np.asarray(d, dtype=float)
    if not (margin_px >= 0 and ramp_px > 0):
        raise ValueError(f"margin_px must be >= 0 and ramp_px > 0, got {margin_px}, {ramp_px}")
    return smoothstep(np.nan_to_num((d - margin_px) / ramp_px, nan=0.0))


def check_visible(scn: Scenario, uv: np.ndarray, Z: np.ndarray, margin_px: float) -> None:
    """Raise OutOfView naming the first point behind the camera or outside the image."""
    behind = ~scn.camera.in_front(Z)
    if behind.any():
        raise OutOfView(f"point {int(np.argmax(behind))} passed behind the camera")
    out = ~scn.camera.in_image(uv, margin=margin_px)
    if out.any():
        i = int(np.argmax(out))
        raise OutOfView(
            f"point {i} left the image at ({uv[i, 0]:.1f}, {uv[i, 1]:.1f}) px "
            f"(margin {margin_px:g} px)"
        )


def in_view(camera, uv: np.ndarray, Z: np.ndarray, margin_px: float) -> bool:
    """Whether :func:`check_visible` passes: every point in front of the camera and at
    least ``margin_px`` px inside the image, tested on the extremes (three reductions
    instead of a mask per condition; NaN and inf fail)."""
    (lo_u, lo_v), (hi_u, hi_v) = uv.min(axis=0).tolist(), uv.max(axis=0).tolist()
    return bool(camera.in_front(Z.min())) and lo_u >= margin_px and lo_v >= margin_px \
        and hi_u <= camera.width - 1 - margin_px and hi_v <= camera.height - 1 - margin_px


def border_min(camera, uv: np.ndarray) -> float:
    """``camera.border_distance(uv).min()`` of finite pixels ``uv`` (N, 2) from their
    extremes, px: the same value, since ``fl(c - u)`` does not increase with ``u``."""
    (lo_u, lo_v), (hi_u, hi_v) = uv.min(axis=0).tolist(), uv.max(axis=0).tolist()
    return min(lo_u, camera.width - 1 - hi_u, lo_v, camera.height - 1 - hi_v)


class PointSensor:
    """``points`` mode: projection plus Gaussian noise of ``pixel_noise_std`` px.

    With ``visibility`` (``measurement.partial_visibility`` enabled) a servo frame never
    raises for a point out of view: a point behind the camera or outside the image is not
    measured (NaN pixels, ``visible`` False) and every point gets its
    :func:`visibility_weights` from its measured pixel. The noise is drawn for every point
    either way, so the servo stream stays aligned with the run without partial visibility.
    Taught views are always checked strictly (:func:`check_visible`).
    """

    def __init__(self, scn: Scenario, pixel_noise_std: float, margin_px: float,
                 visibility=None):
        self.scn, self.std, self.margin = scn, pixel_noise_std, margin_px
        self.visibility = visibility if visibility is not None and visibility.enabled \
            else None

    def teach(self, w_T_c, rng: np.random.Generator, std: float | None = None) -> Measurement:
        """One taught view; ``std`` (px) replaces the servo noise (the desired view's
        ``measurement.desired_noise_std``)."""
        uv, Z = view_of(self.scn, w_T_c)
        check_visible(self.scn, uv, Z, self.margin)  # strict even under partial visibility
        return Measurement(add_pixel_noise(uv, self.std if std is None else std, rng), uv, Z)

    def start(self, teach_uv: np.ndarray) -> None:
        """Nothing to initialise: points are identified by construction."""

    def measure(self, w_T_c, rng: np.random.Generator) -> Measurement:
        # the lockstep engine's projection with one loop: the same bits as a batch
        uv, Z = batch.project(np.asarray(w_T_c, dtype=float)[None], self.scn.points_w[None],
                              self.scn.camera.K[None])
        uv, Z = uv[0], Z[0]
        if self.visibility is None:
            if not in_view(self.scn.camera, uv, Z, self.margin):
                check_visible(self.scn, uv, Z, self.margin)
            return Measurement(add_pixel_noise(uv, self.std, rng), uv, Z)
        cam = self.scn.camera
        # behind the camera the projection is meaningless: draw its noise on a finite stand-in
        front = cam.in_front(Z)
        uv_meas = add_pixel_noise(np.where(front[:, None], uv, 0.0), self.std, rng)
        visible = front & cam.in_image(uv)
        uv_meas[~visible] = np.nan
        pv = self.visibility
        w = visibility_weights(cam.border_distance(uv_meas), pv.margin_px, pv.ramp_px)
        return Measurement(uv_meas, uv, Z, visible=visible, weights=w)


class _RenderedSensor:
    """Shared part of the ``image`` modes: render the view, then locate the features in it.

    Subclasses provide ``_render(w_T_c, rng)``, ``_locate_taught(image, uv_true)`` and
    ``_track(image)``; both return pixels in the order of the scene points.
    """

    def __init__(self, scn: Scenario, cfg: ScenarioConfig):
        self.scn = scn
        self.blur = cfg.camera.blur_sigma_px
        self.noise = cfg.camera.sensor_noise_std
        self.margin = cfg.measurement.min_border_px
        self.tracker = None

    def _view(self, w_T_c, rng):
        uv_true, Z = view_of(self.scn, w_T_c)
        check_visible(self.scn, uv_true, Z, self.margin)
        return uv_true, Z, self._render(se3_inverse(w_T_c), rng)

    def teach(self, w_T_c, rng: np.random.Generator, std: float | None = None) -> Measurement:
        # ``std`` is for the points mode only (validation refuses it here)
        uv_true, Z, image = self._view(w_T_c, rng)
        return Measurement(self._locate_taught(image, uv_true), uv_true, Z, image)

    def start(self, teach_uv: np.ndarray) -> None:
        self._start_uv = np.asarray(teach_uv, dtype=float)
        self.tracker = None

    def measure(self, w_T_c, rng: np.random.Generator) -> Measurement:
        uv_true, Z, image = self._view(w_T_c, rng)
        return Measurement(self._track(image), uv_true, Z, image)


class ImageSensor(_RenderedSensor):
    """``image`` mode: render the dots, detect them at teach time, track them while servoing.

    Teach time associates each detected blob with the nearest true dot projection (in a real
    set-up the user clicks the dots once); after ``start`` the blob tracker keeps identities.
    """

    def __init__(self, scn: Scenario, cfg: ScenarioConfig):
        super().__init__(scn, cfg)
        self.radius = cfg.scene.dot_radius_m

    def _render(self, c_T_w, rng):
        from tfvs_cli.vision.render import render_dots

        return render_dots(self.scn.camera, c_T_w[:3, :3], c_T_w[:3, 3], self.scn.points_w,
                           self.scn.normals_w, self.radius, blur_sigma_px=self.blur,
                           noise_std=self.noise, rng=rng)

    def _locate_taught(self, image, uv_true):
        from tfvs_cli.vision.blobs import detect_blobs

        found, _ = detect_blobs(image)
        if len(found) < len(uv_true):
            raise FeatureLost(f"only {len(found)} of {len(uv_true)} dots detected at teach time")
        idx = np.argmin(np.linalg.norm(uv_true[:, None, :] - found[None, :, :], axis=2), axis=1)
        if len(set(idx.tolist())) != len(idx):
            raise FeatureLost("two dots are too close to be told apart at teach time")
        return found[idx]

    def _track(self, image):
        from tfvs_cli.vision.blobs import BlobTracker, FeatureLossError

        if self.tracker is None:
            self.tracker = BlobTracker(self._start_uv)
        try:
            return self.tracker.update(image)
        except FeatureLossError as exc:
            raise FeatureLost(str(exc)) from None


class TexturedSensor(_RenderedSensor):
    """``image`` mode on the textured scene: rendered faces, corners tracked by KLT (6.3).

    At teach time the corners are associated through the simulator's ground truth (a
    descriptor matcher's job on a real robot) and refined by KLT on the image itself.
    """

    def _render(self, c_T_w, rng):
        from tfvs_cli.vision.render import render_textured

        return render_textured(self.scn.camera, c_T_w[:3, :3], c_T_w[:3, 3], self.scn.surfaces,
                               blur_sigma_px=self.blur, noise_std=self.noise, rng=rng)

    def _locate_taught(self, image, uv_true):
        from tfvs_cli.vision.klt import KLTTracker

        uv, ok = KLTTracker(image, uv_true).update(image)
        if not ok.all():
            raise FeatureLost(f"{int((~ok).sum())} textured features are not trackable")
        return uv

    def _track(self, image):
        from tfvs_cli.vision.klt import KLTTracker

        if self.tracker is None:
            # perspective changes a template by more than an affine warp over a long servo:
            # a looser residual bound than the default keeps well-tracked corners
            self.tracker = KLTTracker(image, self._start_uv, max_residual=0.8)
            return self._start_uv.copy()
        uv, ok = self.tracker.update(image)
        if not ok.all():
            raise FeatureLost(f"KLT lost feature(s) {np.flatnonzero(~ok).tolist()}")
        return uv


def make_sensor(cfg, scn: Scenario) -> Sensor:
    """The sensor of the configured camera mode, delayed by ``measurement.latency_frames``
    (+ ``latency_jitter_frames``) when set (:mod:`tfvs_cli.world.latency`)."""
    if cfg.camera.mode == "image" and cfg.scene.type == "textured":
        sensor = TexturedSensor(scn, cfg)
    elif cfg.camera.mode == "image":
        sensor = ImageSensor(scn, cfg)
    else:
        sensor = PointSensor(scn, cfg.measurement.pixel_noise_std,
                             cfg.measurement.min_border_px, cfg.measurement.partial_visibility)
    m = cfg.measurement
    if m.latency_frames or m.latency_jitter_frames:
        from tfvs_cli.world.latency import DelayedSensor

        sensor = DelayedSensor(sensor, m.latency_frames, m.latency_jitter_frames)
    return sensor
