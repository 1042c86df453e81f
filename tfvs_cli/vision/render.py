"""Synthetic camera images of the experiment scenes (numpy + OpenCV).

Two scenes are rendered from the pinhole model of :mod:`tfvs_cli.geometry`:

* the paper's dot target (section 6.1): black discs on a white background, 8-bit grayscale,
  drawn by :func:`render_dots`;
* a textured, non-planar target made of planar faces, drawn by :func:`render_textured`, for
  KLT tracking.

Pixel convention
----------------
Pixel ``(u, v)`` (column, row) has its centre at integer coordinates and covers
``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]``, as in OpenCV and ``PinholeCamera.in_image``.
A pixel's intensity is the area-weighted mean of the scene over its square (box filter),
so the intensity-weighted centroid of a rendered disc is the centroid of its projected
ellipse (up to sensor noise and 8-bit quantisation).

Projected discs
---------------
The image of each disc is the ellipse of its conic, from :mod:`tfvs_cli.vision.conics`
(:func:`~tfvs_cli.vision.conics.disc_image_conics`); its centre (the area centroid) is *not*
the projection of the disc centre: see :func:`tfvs_cli.vision.conics.disc_centroid_bias`.

Speed
-----
:func:`render_dots` composites and blurs only windows around the dots on a cached blurred
background (``region="dots"``, the same image bit for bit as ``region="full"``); the sensor
noise is OpenCV's ``cv2.randn`` field seeded by one draw of the caller's Generator
(:func:`sensor_noise`). When :func:`tfvs_cli.jit.available`, compiled kernels
(:mod:`tfvs_cli.vision.kernels`) compute every disc's coverage in one call, composite every
window in one call, draw that same noise field themselves and quantise the frame with its
patches in one call, and composite the textured faces; the numpy twins here (and
``cv2.randn``) stay the reference, and both paths give the same image bit for bit (tested).
The disc conics are computed for all discs in stacked numpy calls, which run the same
BLAS/LAPACK call per disc as one disc at a time.

This module is over 400 lines because the dot and the textured renderers share the pixel
convention above, the depth limit and the blur/noise/quantisation stage (:func:`_finish`);
the textured half (about 240 lines) could move to its own module if it grows.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from tfvs_cli import jit
from tfvs_cli.geometry import PinholeCamera, transform_points
from tfvs_cli.vision.conics import (
    MIN_DEPTH,
    _as_points,
    disc_image_conics,
    ellipse_params_stack,
    plane_basis,
)
from tfvs_cli.vision.kernels import (
    composite_faces_kernel,
    composite_windows_kernel,
    coverage_all_kernel,
    quantize_kernel,
    quantize_patched_kernel,
)
from tfvs_cli.vision.windows import merge_windows

#: Intensity of the white background and of the black dots, 8-bit grey levels.
WHITE = 255.0
BLACK = 0.0


# --------------------------------------------------------------------------------------------
# Disc coverage (anti-aliasing)
# --------------------------------------------------------------------------------------------


def _coverage_supersample(S: np.ndarray, width: int, height: int, samples: int):
    """Exact-to-``1/samples^2`` pixel coverage of ellipses, each on its bounding box.

    Yields ``(k, u0, v0, cov)`` for each conic ``S[k]`` (of the stack (N, 3, 3)) that is an
    ellipse meeting the image, with ``cov`` of shape (h, w) for pixels ``u0 .. u0 + w - 1``,
    ``v0 .. v0 + h - 1``. Runs the compiled :func:`tfvs_cli.vision.kernels.coverage_kernel`
    on every ellipse in one call (:func:`~tfvs_cli.vision.kernels.coverage_all_kernel`) when
    available, else the numpy twin :func:`_coverage_supersample_numpy`.
    """
    x0, M, ok = ellipse_params_stack(S)
    idx = np.flatnonzero(ok)
    x0, M = x0[idx], M[idx]
    # half extents of the bounding boxes, px (stacked inv: the bits of one at a time)
    half = np.sqrt(np.diagonal(np.linalg.inv(M), axis1=1, axis2=2))
    # clipped to the image (one past it: missing it) before the cast, which cannot overflow
    lo = np.clip(np.floor(x0 - half - 0.5), 0, [width, height]).astype(int)
    hi = np.clip(np.ceil(x0 + half + 0.5), -1, [width - 1, height - 1]).astype(int)
    meets = (hi >= lo).all(axis=1)
    idx, x0, M, lo, hi = idx[meets], x0[meets], M[meets], lo[meets], hi[meets]
    if jit.available():  # every ellipse in one call
        flat = coverage_all_kernel(M[:, [0, 0, 1], [0, 1, 1]], x0,
                                   np.column_stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]]),
                                   int(samples))
        o = 0
        for k, (u0, v0), (u1, v1) in zip(idx.tolist(), lo.tolist(), hi.tolist(), strict=True):
            h, w = v1 - v0 + 1, u1 - u0 + 1
            yield k, u0, v0, flat[o:o + h * w].reshape(h, w)
            o += h * w
        return
    for j, k in enumerate(idx.tolist()):
        (u0, v0), (u1, v1) = lo[j].tolist(), hi[j].tolist()
        yield k, u0, v0, _coverage_supersample_numpy(M[j], x0[j], u0, u1, v0, v1, samples)


def _coverage_supersample_numpy(M, x0, u0, u1, v0, v1, samples):
    """Numpy twin of :func:`~tfvs_cli.vision.kernels.coverage_kernel`: coverage (h, w) of the
    ellipse ``(x - x0)^T M (x - x0) <= 1`` on pixels ``u0 .. u1``, ``v0 .. v1``."""

    def F(du, dv):  # ellipse function, < 0 inside, on offsets from the centre
        return M[0, 0] * du * du + 2.0 * M[0, 1] * du * dv + M[1, 1] * dv * dv - 1.0

    # Classify pixels by their four corners: the ellipse is convex, so a pixel whose corners
    # are all inside is fully covered. Mixed pixels, and pixels near the rim (the tip of an
    # ellipse may poke through an edge between two outside corners), are supersampled.
    cu = np.arange(u0, u1 + 2) - 0.5 - x0[0]
    cv = np.arange(v0, v1 + 2) - 0.5 - x0[1]
    Fc = F(cu[None, :], cv[:, None]) < 0.0
    n_in = Fc[:-1, :-1].astype(np.int8) + Fc[1:, :-1] + Fc[:-1, 1:] + Fc[1:, 1:]
    pu = cu[:-1] + 0.5
    pv = cv[:-1] + 0.5
    Fp = F(pu[None, :], pv[:, None])
    gu = M[0, 0] * pu[None, :] + M[0, 1] * pv[:, None]
    gv = M[0, 1] * pu[None, :] + M[1, 1] * pv[:, None]
    dist = np.abs(Fp) / (2.0 * np.hypot(gu, gv) + 1e-12)  # first-order distance to the rim
    cov = (n_in == 4).astype(float)
    mixed = (n_in < 4) & ((n_in > 0) | (dist < 1.5))
    rows, cols = np.nonzero(mixed)
    if len(rows):
        offs = (np.arange(samples) + 0.5) / samples - 0.5
        su = pu[cols][:, None, None] + offs[None, None, :]
        sv = pv[rows][:, None, None] + offs[None, :, None]
        cov[rows, cols] = (F(su, sv) < 0.0).mean(axis=(1, 2))
    return cov


def _coverage_polygon(camera, C_c, e1, e2, r, width, height, n_vertices: int):
    """Pixel coverage of one disc from cv2.fillPoly with sub-pixel vertices and LINE_AA."""
    shift = 8
    th = np.linspace(0.0, 2.0 * np.pi, n_vertices, endpoint=False)
    rim = C_c + r * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2)
    uv = camera.normalized_to_pixels(rim / rim[:, 2:3])
    u0 = max(int(np.floor(uv[:, 0].min())) - 2, 0)
    v0 = max(int(np.floor(uv[:, 1].min())) - 2, 0)
    u1 = min(int(np.ceil(uv[:, 0].max())) + 2, width - 1)
    v1 = min(int(np.ceil(uv[:, 1].max())) + 2, height - 1)
    if u1 < u0 or v1 < v0:
        return None
    pts = np.round((uv - [u0, v0]) * (1 << shift)).astype(np.int32)
    mask = np.zeros((v1 - v0 + 1, u1 - u0 + 1), np.uint8)
    cv2.fillPoly(mask, [pts], 255, lineType=cv2.LINE_AA, shift=shift)
    return u0, v0, mask.astype(float) / 255.0


def _disc_coverages(camera, c_R_w, c_t_w, centers_w, normals_w, radius_m, method, samples,
                    n_vertices, cull_back_faces):
    """Yield ``(u0, v0, cov)``: each drawable disc's pixel coverage on its bounding box."""
    if method not in ("supersample", "polygon"):
        raise ValueError(f"unknown method {method!r}")
    W, Ht = camera.width, camera.height
    S, valid = disc_image_conics(camera, c_R_w, c_t_w, centers_w, normals_w, radius_m)
    if cull_back_faces or method == "polygon":
        R = np.asarray(c_R_w, dtype=float)
        C_c = transform_points(R, c_t_w, _as_points(centers_w, "centers_w"))
        n_c = _as_points(normals_w, "normals_w") @ R.T
    if cull_back_faces:
        # The camera centre is on the front side when n . (0 - C) > 0.
        valid &= np.einsum("ij,ij->i", n_c, C_c) < 0.0
    if method == "supersample":
        S = np.where(valid[:, None, None], S, np.nan)
        for _, u0, v0, cov in _coverage_supersample(S, W, Ht, samples):
            yield u0, v0, cov
        return
    r = np.broadcast_to(np.asarray(radius_m, dtype=float), (len(C_c),))
    e1, e2 = plane_basis(n_c)
    for k in np.flatnonzero(valid):
        res = _coverage_polygon(camera, C_c[k], e1[k], e2[k], r[k], W, Ht, n_vertices)
        if res is not None:
            yield res


def dot_coverage(camera: PinholeCamera, c_R_w, c_t_w, centers_w, normals_w, radius_m, *,
                 method: str = "supersample", samples: int = 8, n_vertices: int = 128,
                 cull_back_faces: bool = False) -> np.ndarray:
    """Fraction of each pixel covered by the union of the projected discs.

    Parameters
    ----------
    camera : PinholeCamera
    c_R_w, c_t_w : array-like, shape (3, 3), (3,)
    centers_w, normals_w : array-like, shape (N, 3)
    radius_m : float or array-like, shape (N,)
    method : {"supersample", "polygon"}
        ``"supersample"``: the analytic ellipse, rim pixels sampled on a ``samples^2`` grid
        (accurate: see the tests). ``"polygon"``: ``cv2.fillPoly`` of the projected rim with
        ``n_vertices`` sub-pixel vertices and ``LINE_AA`` (kept for comparison; less accurate).
    samples : int
        Sub-samples per pixel side for ``"supersample"``.
    n_vertices : int
        Rim vertices for ``"polygon"``.
    cull_back_faces : bool
        Skip discs whose normal points away from the camera.

    Returns
    -------
    coverage : ndarray, shape (H, W), float in [0, 1]
    """
    # Union of overlapping discs: the uncovered fraction multiplies.
    uncovered = np.ones((camera.height, camera.width))
    for u0, v0, cov in _disc_coverages(camera, c_R_w, c_t_w, centers_w, normals_w, radius_m,
                                       method, samples, n_vertices, cull_back_faces):
        h, w = cov.shape
        uncovered[v0:v0 + h, u0:u0 + w] *= 1.0 - cov
    return 1.0 - uncovered


def _check_finish(blur_sigma_px: float, noise_std: float, rng) -> None:
    if blur_sigma_px < 0 or noise_std < 0:
        raise ValueError("blur_sigma_px and noise_std must be >= 0")
    if noise_std > 0 and rng is None:
        raise ValueError("noise_std > 0 needs an rng (numpy.random.Generator)")


def _blur(img: np.ndarray, blur_sigma_px: float) -> np.ndarray:
    if blur_sigma_px > 0:
        return cv2.GaussianBlur(img, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    return img


def sensor_noise(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Standard normal sensor noise, float32 of shape ``shape``, seeded from ``rng``.

    ``cv2.randn`` fills the field from OpenCV's generator, seeded by one integer drawn from
    ``rng``: the same Generator state gives the same field bit for bit (with the same OpenCV
    build), and the Generator advances by one draw per image. It is ~5x faster than
    ``rng.standard_normal`` (measured 0.9 vs 4.8 ms at 640x480 on the loaded 2-core machine),
    the largest cost of a rendered frame otherwise.
    """
    seed = int(rng.integers(0, 2**31 - 1))  # cv2.setRNGSeed takes a C int
    field = np.empty(shape, np.float32)
    cv2.setRNGSeed(seed)
    cv2.randn(field, 0.0, 1.0)
    return field


def _quantize_numpy(B: np.ndarray, N: np.ndarray | None, s: np.float32) -> np.ndarray:
    """Numpy twin of :func:`~tfvs_cli.vision.kernels.quantize_kernel`:
    ``clip(rint(B + s N), 0, 255)`` as uint8 (``N`` None: no noise)."""
    img = B + s * N if N is not None else B
    img = np.rint(img)
    return np.clip(img, 0, 255, out=img).astype(np.uint8)


def _add_noise_and_quantize(B: np.ndarray, noise_std: float, rng, patches=()) -> np.ndarray:
    """Sensor noise of ``noise_std`` grey levels on the blurred image ``B``, 8-bit.

    ``patches`` ``(i0, j0, P)`` replace ``B[i0:i0 + h, j0:j0 + w]`` by ``P`` (h, w), so that a
    cached ``B`` needs no copy; the pixels are computed alike either way.
    """
    N = sensor_noise(B.shape, rng) if noise_std > 0 else None
    s = np.float32(noise_std)

    def quantize(B_part, N_part):
        if N_part is not None and jit.available():
            return quantize_kernel(B_part, N_part, s, np.empty(B_part.shape, np.uint8))
        return _quantize_numpy(B_part, N_part, s)

    if N is not None and patches and jit.available():  # the frame and its patches in one call
        meta = np.zeros((len(patches), 5), np.int64)
        off = 0
        for p, (i0, j0, P) in enumerate(patches):
            meta[p] = i0, j0, P.shape[0], P.shape[1], off
            off += P.size
        pflat = np.concatenate([P.ravel() for _, _, P in patches])
        return quantize_patched_kernel(B, N, s, pflat, meta, np.empty(B.shape, np.uint8))
    out = quantize(B, N)
    for i0, j0, P in patches:
        h, w = P.shape
        out[i0:i0 + h, j0:j0 + w] = quantize(P, None if N is None else N[i0:i0 + h, j0:j0 + w])
    return out


def _finish(img: np.ndarray, blur_sigma_px: float, noise_std: float, rng) -> np.ndarray:
    """Blur, add sensor noise, quantise to 8 bits."""
    _check_finish(blur_sigma_px, noise_std, rng)
    return _add_noise_and_quantize(_blur(img, blur_sigma_px), noise_std, rng)


#: Dot windows start on a multiple of this many columns and end on one or at the image's
#: right edge: OpenCV's vectorised row filter then takes the same path for every pixel as on
#: the full image (a window of another width gave values 1 ulp off, measured on OpenCV 5.1).
_ALIGN = 32


def _blur_radius(blur_sigma_px: float) -> int:
    """Half size of OpenCV's Gaussian kernel for float images, ``cvRound(8 sigma + 1) | 1``."""
    if blur_sigma_px <= 0:
        return 0
    return (int(np.rint(8.0 * blur_sigma_px + 1.0)) | 1) // 2


@functools.lru_cache(maxsize=8)
def _blurred_constant(height: int, width: int, level: float, blur_sigma_px: float):
    """The full-frame blur of a uniform image (read-only), per pixel as OpenCV computes it."""
    img = _blur(np.full((height, width), level, dtype=np.float32), blur_sigma_px)
    img.setflags(write=False)
    return img


def _dot_windows(boxes, width: int, height: int, margin: int):
    """Windows ``((x0, y0, x1, y1), disc indices)`` (pixels ``x0 .. x1 - 1``): each disc box
    ``(u0, v0, w, h)`` grown by ``margin`` px and aligned to ``_ALIGN`` columns, merged while
    two overlap (a merged box keeps the alignment)."""
    rects = [(max(u0 - margin, 0) // _ALIGN * _ALIGN, v0 - margin,
              min(-(-(u0 + w + margin) // _ALIGN) * _ALIGN, width), v0 + h + margin)
             for u0, v0, w, h in boxes]
    return merge_windows(rects, width, height)


def _composite_windows(covs, windows, background_level: float, dot_level: float):
    """The windows' composites (float32 (h, w) each) by one call of the compiled
    :func:`~tfvs_cli.vision.kernels.composite_windows_kernel`, the twin of the numpy loop of
    :func:`_blurred_dots_windowed`."""
    cmeta = np.zeros((len(covs), 5), np.int64)
    off = 0
    for k, (u0, v0, cov) in enumerate(covs):
        cmeta[k] = u0, v0, cov.shape[1], cov.shape[0], off
        off += cov.size
    cflat = np.concatenate([cov.ravel() for _, _, cov in covs]) if covs else np.zeros(0)
    wmeta = np.zeros((len(windows), 7), np.int64)
    members, off = [], 0
    for j, ((x0, y0, x1, y1), ks) in enumerate(windows):
        wmeta[j] = x0, y0, x1, y1, off, len(members), len(members) + len(ks)
        members += sorted(ks)  # the full render's compositing order
        off += (x1 - x0) * (y1 - y0)
    buf = composite_windows_kernel(cflat, cmeta, wmeta, np.array(members, np.int64),
                                   np.float32(background_level), np.float32(dot_level))
    return [buf[o:o + (x1 - x0) * (y1 - y0)].reshape(y1 - y0, x1 - x0)
            for x0, y0, x1, y1, o, _, _ in wmeta.tolist()]


def _blurred_dots_windowed(covs, width: int, height: int, dot_level: float,
                           background_level: float, blur_sigma_px: float):
    """The blurred dot image rendered and blurred only around the dots: the blurred uniform
    image (float32, (H, W), cached, read-only) and the patches ``(i0, j0, P)`` to put on it.

    Equal bit for bit to blurring the full composite: a pixel farther than the blur radius
    ``r`` from every disc box sees only background, so it takes the blurred uniform image
    (:func:`_blurred_constant`, same pixel, same OpenCV path); windows reach ``2 r + 1`` px
    beyond the boxes and only their pixels at least ``r`` from a window edge inside the image
    make the patches, whose filter support lies in the window. Tested against
    ``region="full"``.
    """
    r = _blur_radius(blur_sigma_px)
    patches = []
    boxes = [(u0, v0, cov.shape[1], cov.shape[0]) for u0, v0, cov in covs]
    windows = _dot_windows(boxes, width, height, 2 * r + 1 if r else 0)
    if jit.available():
        subs = _composite_windows(covs, windows, background_level, dot_level)
    else:
        subs = []
        for (x0, y0, x1, y1), ks in windows:
            sub = np.full((y1 - y0, x1 - x0), background_level, dtype=np.float32)
            for k in sorted(ks):  # the full render's compositing order
                u0, v0, cov = covs[k]
                h, w = cov.shape
                roi = sub[v0 - y0:v0 - y0 + h, u0 - x0:u0 - x0 + w]
                roi += cov.astype(np.float32) * (np.float32(dot_level) - roi)
            subs.append(sub)
    for ((x0, y0, x1, y1), _), sub in zip(windows, subs, strict=True):
        sub = _blur(sub, blur_sigma_px)
        i0, i1 = y0 + (r if y0 > 0 else 0), y1 - (r if y1 < height else 0)
        j0, j1 = x0 + (r if x0 > 0 else 0), x1 - (r if x1 < width else 0)
        patches.append((i0, j0, sub[i0 - y0:i1 - y0, j0 - x0:j1 - x0]))
    return _blurred_constant(height, width, float(background_level), float(blur_sigma_px)), \
        patches


def render_dots(camera: PinholeCamera, c_R_w, c_t_w, centers_w, normals_w, radius_m, *,
                blur_sigma_px: float = 0.0, noise_std: float = 0.0, background=None,
                rng: np.random.Generator | None = None, dot_level: float = BLACK,
                background_level: float = WHITE, method: str = "supersample",
                samples: int = 8, cull_back_faces: bool = False,
                region: str = "dots") -> np.ndarray:
    """Camera image of black 3-D discs on a white (or textured) background.

    Parameters
    ----------
    camera : PinholeCamera
        Image size ``camera.height x camera.width``.
    c_R_w, c_t_w : array-like, shape (3, 3), (3,)
        Pose of the world in the camera frame.
    centers_w, normals_w : array-like, shape (N, 3)
        Disc centres (m) and normals (any length) in the world frame.
    radius_m : float or array-like, shape (N,)
        Disc radii, m.
    blur_sigma_px : float
        Standard deviation of a Gaussian optical blur, px (0: none).
    noise_std : float
        Standard deviation of additive Gaussian sensor noise, grey levels (0: none).
    background : array-like, shape (H, W), optional
        Background image (grey levels, e.g. from :func:`render_textured`); the dots are drawn
        on top. Default: uniform ``background_level``.
    rng : numpy.random.Generator, optional
        Source of the sensor noise; required when ``noise_std > 0``.
    dot_level, background_level : float
        Grey levels of the dots and of the default background.
    method, samples : see :func:`dot_coverage`.
    cull_back_faces : bool
        Skip discs seen from behind (default: discs are two-sided).
    region : {"dots", "full"}
        ``"dots"``: composite and blur only in windows around the dots (on the uniform
        background; a ``background`` image is rendered in full); ``"full"``: the whole frame,
        the reference. Both give the same image bit for bit (tested).

    Returns
    -------
    image : ndarray of uint8, shape (H, W)

    Notes
    -----
    Discs partly outside the image are clipped by the image border. Discs with any rim point
    behind the camera (depth < 1 mm) are not drawn: their image would be unbounded.
    """
    Ht, W = camera.height, camera.width
    if region not in ("dots", "full"):
        raise ValueError(f"unknown region {region!r}")
    _check_finish(blur_sigma_px, noise_std, rng)
    if background is not None:
        img = np.array(background, dtype=np.float32)
        if img.shape != (Ht, W):
            raise ValueError(f"background must have shape {(Ht, W)}, got {img.shape}")
    covs = list(_disc_coverages(camera, c_R_w, c_t_w, centers_w, normals_w, radius_m,
                                method, samples, 128, cull_back_faces))
    if background is None and region == "dots":
        B, patches = _blurred_dots_windowed(covs, W, Ht, dot_level, background_level,
                                            blur_sigma_px)
        return _add_noise_and_quantize(B, noise_std, rng, patches)
    if background is None:
        img = np.full((Ht, W), background_level, dtype=np.float32)
    # Each disc is composited over the image: overlapping discs form their union.
    for u0, v0, cov in covs:
        h, w = cov.shape
        roi = img[v0:v0 + h, u0:u0 + w]
        roi += cov.astype(np.float32) * (np.float32(dot_level) - roi)
    return _add_noise_and_quantize(_blur(img, blur_sigma_px), noise_std, rng)


# --------------------------------------------------------------------------------------------
# Textured, non-planar targets
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TexturedPlane:
    """A rectangular planar face carrying a texture image.

    Texture pixel ``(x, y)`` (column, row; centre at integer coordinates) is the world point
    ``origin_w + (x + 0.5) * s * axis_x_w + (y + 0.5) * s * axis_y_w`` with
    ``s = size_m[0] / texture.shape[1]`` m per texel, so the texture covers
    ``size_m[0] x size_m[1]`` m.

    Parameters
    ----------
    texture : ndarray of uint8, shape (h, w)
    origin_w : array-like, shape (3,)
        World position of the texture's outer corner (before pixel (0, 0)), m.
    axis_x_w, axis_y_w : array-like, shape (3,)
        Orthonormal world directions of the texture's columns and rows.
    size_m : float
        Width of the face (along ``axis_x_w``), m. The height follows from the aspect ratio.
    """

    texture: np.ndarray
    origin_w: np.ndarray
    axis_x_w: np.ndarray
    axis_y_w: np.ndarray
    size_m: float

    def __post_init__(self):
        tex = np.asarray(self.texture)
        if tex.ndim != 2:
            raise ValueError("texture must be a 2-D grey image")
        ex = np.asarray(self.axis_x_w, dtype=float)
        ey = np.asarray(self.axis_y_w, dtype=float)
        if abs(np.linalg.norm(ex) - 1) > 1e-9 or abs(np.linalg.norm(ey) - 1) > 1e-9 or abs(
                ex @ ey) > 1e-9:
            raise ValueError("axis_x_w and axis_y_w must be orthonormal")
        object.__setattr__(self, "texture", tex.astype(np.uint8))
        object.__setattr__(self, "origin_w", np.asarray(self.origin_w, dtype=float))
        object.__setattr__(self, "axis_x_w", ex)
        object.__setattr__(self, "axis_y_w", ey)

    @property
    def texel_m(self) -> float:
        """Texel size, m."""
        return float(self.size_m) / self.texture.shape[1]

    @property
    def normal_w(self) -> np.ndarray:
        """Unit normal ``axis_x_w x axis_y_w``."""
        return np.cross(self.axis_x_w, self.axis_y_w)

    def texture_to_image_homography(self, camera: PinholeCamera, c_R_w, c_t_w) -> np.ndarray:
        """Homography (3, 3) from texture pixels to image pixels."""
        R = np.asarray(c_R_w, dtype=float)
        s = self.texel_m
        A = np.array([[s, 0.0, 0.5 * s], [0.0, s, 0.5 * s], [0.0, 0.0, 1.0]])
        P = np.column_stack([R @ self.axis_x_w, R @ self.axis_y_w,
                             R @ self.origin_w + np.asarray(c_t_w, dtype=float)])
        return camera.K @ P @ A

    def corners_w(self) -> np.ndarray:
        """The four world corners of the face, (4, 3) m."""
        h, w = self.texture.shape
        s = self.texel_m
        ex, ey = self.axis_x_w * w * s, self.axis_y_w * h * s
        return self.origin_w + np.array([np.zeros(3), ex, ex + ey, ey])


def make_random_texture(rng: np.random.Generator, shape=(256, 256), *,
                        scales_px: Sequence[float] = (1.5, 4.0, 10.0),
                        contrast=(20, 235)) -> np.ndarray:
    """Deterministic multi-scale random texture (band-limited noise), good for KLT corners.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    shape : tuple of int
        ``(height, width)``, texels.
    scales_px : sequence of float
        Gaussian smoothing of each noise octave, texels (>= 1 keeps it band-limited).
    contrast : tuple of int
        Grey levels of the 1st and 99th percentiles.

    Returns
    -------
    texture : ndarray of uint8, shape ``shape``
    """
    acc = np.zeros(shape, dtype=np.float32)
    for s in scales_px:
        n = rng.standard_normal(shape).astype(np.float32)
        n = cv2.GaussianBlur(n, (0, 0), s, borderType=cv2.BORDER_REFLECT)
        acc += n / (n.std() + 1e-12)
    lo, hi = np.percentile(acc, [1.0, 99.0])
    out = contrast[0] + (acc - lo) * (contrast[1] - contrast[0]) / (hi - lo)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def make_box_target(rng: np.random.Generator, *, center_w=(0.0, 0.0, 0.0), size_m: float = 0.3,
                    relief_m: float = 0.08, texels: int = 256) -> list[TexturedPlane]:
    """A non-planar textured target: a back face and two faces folded towards the camera.

    The back face lies in the world plane ``z = center_w[2]`` (seen from the ``-z`` side);
    the left and right faces are hinged on its vertical edges and lean 45° out towards
    ``-z``, like the walls of a tray, with a depth relief of ``relief_m``.

    Parameters
    ----------
    rng : numpy.random.Generator
    center_w : array-like, shape (3,)
    size_m : float
        Edge of the back face, m.
    relief_m : float
        Depth of the side faces, m.
    texels : int
        Texture size of the back face, texels per side.

    Returns
    -------
    surfaces : list of TexturedPlane
    """
    c = np.asarray(center_w, dtype=float)
    half = 0.5 * size_m
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    back = TexturedPlane(make_random_texture(rng, (texels, texels)), c + [-half, -half, 0.0],
                         ex, ey, size_m)
    side = relief_m * np.sqrt(2.0)
    n_side = max(int(round(texels * side / size_m)), 8)
    # Side faces: hinged at the back face's left/right edges, leaning out towards the
    # camera (-z), like the walls of a tray.
    d_left = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    left = TexturedPlane(make_random_texture(rng, (texels, n_side)),
                         c + [-half - relief_m, -half, -relief_m], d_left, ey, side)
    d_right = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)
    right = TexturedPlane(make_random_texture(rng, (texels, n_side)),
                          c + [half, -half, 0.0], d_right, ey, side)
    return [back, left, right]


def _inverse_depth_coeffs(camera: PinholeCamera, c_R_w, c_t_w, surf: TexturedPlane):
    """Coefficients ``(a, b, c)`` of the inverse depth ``1/Z = a u + b v + c`` (1/m) of the
    plane of ``surf`` along the viewing ray of pixel ``(u, v)``; <= 0 where the ray meets the
    plane behind the camera or not at all."""
    R = np.asarray(c_R_w, dtype=float)
    n_c = R @ surf.normal_w
    d = n_c @ (R @ surf.origin_w + np.asarray(c_t_w, dtype=float))  # plane: n . X = d
    if abs(d) < 1e-12:  # plane through the camera centre: seen edge-on
        return None
    # n . K^-1 (u, v, 1) / d: affine in the pixel coordinates.
    return (n_c @ camera.K_inv) / d


def _surface_depths(camera: PinholeCamera, c_R_w, c_t_w, surf: TexturedPlane, uv) -> np.ndarray:
    """Depth Z (m) along the viewing rays of pixels ``uv`` (N, 2) to the plane of ``surf``,
    +inf where the ray is parallel or hits behind the camera."""
    abc = _inverse_depth_coeffs(camera, c_R_w, c_t_w, surf)
    if abc is None:
        return np.full(len(uv), np.inf)
    w = abc[0] * uv[:, 0] + abc[1] * uv[:, 1] + abc[2]
    front = (w > 0) & (w * MIN_DEPTH < 1.0)
    return np.where(front, 1.0 / np.where(front, w, 1.0), np.inf)


def _behind_everywhere(abc: np.ndarray, width: int, height: int) -> bool:
    """The face's plane is met behind the camera (or nearer than MIN_DEPTH) at every pixel.

    The inverse depth is affine in the pixel, so its extremes are at the image corners; the
    slack keeps a face whose front region is a rounding error away (a kept face without
    front pixels has zero coverage: the image is the same).
    """
    w = np.array([abc @ (u, v, 1.0) for u in (0, width - 1) for v in (0, height - 1)])
    slack = 1e-6 * (abs(abc[0]) * width + abs(abc[1]) * height + abs(abc[2]))
    return bool(w.max() < -slack or w.min() * MIN_DEPTH > 1.0 + slack)


def _composite_faces_numpy(abc32: np.ndarray, colors, alphas, background: np.float32,
                           height: int, width: int) -> np.ndarray:
    """Numpy twin of :func:`~tfvs_cli.vision.kernels.composite_faces_kernel`: the faces'
    warped colours and coverages (F, H, W) composited far to near per pixel, float32 (H, W).

    The inverse depth of face ``f`` at pixel ``(u, v)`` is ``abc32[f] . (u, v, 1)`` (1/m);
    a face counts where its ray meets it in front of the camera (deeper than MIN_DEPTH).
    """
    u = np.arange(width, dtype=np.float32)[None, :]
    v = np.arange(height, dtype=np.float32)[:, None]
    inv_depths, alphas = [], [a.copy() for a in alphas]
    for abc, alpha in zip(abc32, alphas, strict=True):
        w = abc[0] * u + abc[1] * v + abc[2]
        alpha[~((w > 0) & (w * MIN_DEPTH < 1.0))] = 0.0
        inv_depths.append(np.where(alpha > 0, w, -np.inf).astype(np.float32))
    img = np.full((height, width), background, dtype=np.float32)
    F = len(colors)
    # Rank of each face per pixel = number of faces nearer to the camera (ties by index);
    # compositing rank F-1 (farthest) first to rank 0 is a per-pixel painter's algorithm.
    ranks = []
    for i in range(F):
        r = np.zeros((height, width), np.int8)
        for j in range(F):
            if j != i:
                r += (inv_depths[j] > inv_depths[i]) | ((inv_depths[j] == inv_depths[i])
                                                         & (j < i))
        ranks.append(r)
    for rank in range(F - 1, -1, -1):
        for i in range(F):
            sel = ranks[i] == rank
            a = np.where(sel, alphas[i], 0.0)
            img = img + a * (colors[i] - img)
    return img


def render_textured(camera: PinholeCamera, c_R_w, c_t_w, surfaces: Sequence[TexturedPlane], *,
                    background_level: float = WHITE, blur_sigma_px: float = 0.0,
                    noise_std: float = 0.0, rng: np.random.Generator | None = None,
                    as_float: bool = False) -> np.ndarray:
    """Camera image of textured planar faces, with per-pixel depth ordering.

    Each face's texture is mapped through its plane homography with ``cv2.warpPerspective``
    (bilinear); face edges are anti-aliased by the warped coverage mask, pixels whose ray
    meets the face plane behind the camera are discarded, and the faces are composited far to
    near per pixel (so intersecting faces are handled).

    Parameters
    ----------
    camera : PinholeCamera
    c_R_w, c_t_w : array-like, shape (3, 3), (3,)
    surfaces : sequence of TexturedPlane
    background_level : float
        Grey level where no face is seen.
    blur_sigma_px, noise_std, rng : see :func:`render_dots`.
    as_float : bool
        Return the noise-free float image before blur/noise/quantisation (to use as the
        ``background`` of :func:`render_dots`).

    Returns
    -------
    image : ndarray, shape (H, W), uint8 (float64 if ``as_float``)
    """
    Ht, W = camera.height, camera.width
    faces = []
    for surf in surfaces:
        abc = _inverse_depth_coeffs(camera, c_R_w, c_t_w, surf)
        if abc is None or _behind_everywhere(abc, W, Ht):
            continue
        faces.append((abc, surf))
    colors = np.empty((len(faces), Ht, W), np.float32)
    alphas = np.empty((len(faces), Ht, W), np.float32)
    for f, (_, surf) in enumerate(faces):
        Hm = surf.texture_to_image_homography(camera, c_R_w, c_t_w)
        tex = surf.texture.astype(np.float32)
        cv2.warpPerspective(tex, Hm, (W, Ht), dst=colors[f], flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
        cv2.warpPerspective(np.ones_like(tex), Hm, (W, Ht), dst=alphas[f],
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=0.0)
    abcs = [abc for abc, _ in faces]
    abc32 = np.array(abcs, dtype=np.float32).reshape(-1, 3)
    bg = np.float32(background_level)
    if jit.available() and len(abcs):
        img = composite_faces_kernel(abc32, colors, alphas, bg, np.float32(MIN_DEPTH))
    else:
        img = _composite_faces_numpy(abc32, colors, alphas, bg, Ht, W)
    img = img.astype(float)
    if as_float:
        return img
    return _finish(img, blur_sigma_px, noise_std, rng)


def backproject_to_surfaces(camera: PinholeCamera, c_R_w, c_t_w,
                            surfaces: Sequence[TexturedPlane], uv):
    """World points seen at pixels ``uv``: the nearest face hit by each viewing ray.

    Parameters
    ----------
    camera : PinholeCamera
    c_R_w, c_t_w : array-like, shape (3, 3), (3,)
    surfaces : sequence of TexturedPlane
    uv : array-like, shape (N, 2)
        Pixels.

    Returns
    -------
    X_w : ndarray, shape (N, 3)
        World points, m (NaN where no face is hit).
    face : ndarray of int, shape (N,)
        Index of the face hit, -1 for none.
    """
    uv = np.asarray(uv, dtype=float)
    R = np.asarray(c_R_w, dtype=float)
    t = np.asarray(c_t_w, dtype=float)
    m = camera.pixels_to_normalized(uv)
    best = np.full(len(uv), np.inf)
    face = np.full(len(uv), -1)
    for j, surf in enumerate(surfaces):
        Z = _surface_depths(camera, R, t, surf, uv)
        X_w = (np.where(np.isfinite(Z), Z, 0.0)[:, None] * m - t) @ R  # R^T (X_c - t)
        h, w = surf.texture.shape
        s = surf.texel_m
        rel = X_w - surf.origin_w
        a, b = rel @ surf.axis_x_w, rel @ surf.axis_y_w
        inside = np.isfinite(Z) & (a >= 0) & (a <= w * s) & (b >= 0) & (b <= h * s)
        better = inside & (Z < best)
        best[better] = Z[better]
        face[better] = j
    X_w = np.full((len(uv), 3), np.nan)
    hit = face >= 0
    X_w[hit] = (best[hit, None] * m[hit] - t) @ R
    return X_w, face
