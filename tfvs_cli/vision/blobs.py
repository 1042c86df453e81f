"""Dot (blob) detection and tracking with stable identities.

Detection (:func:`find_blobs`, :func:`detect_blobs`) thresholds the image (Otsu by default),
labels connected components, rejects components that are too small, too large or not round
enough, and measures each kept blob by its *intensity-weighted* moments over a small window
around it: with an anti-aliased image the weights ``background - I`` are the pixel coverage,
so the centroid is sub-pixel accurate (the binary centroid is kept for comparison).

Tracking (:class:`BlobTracker`) predicts each dot with a constant-velocity model, assigns
blobs to dots one-to-one (Hungarian algorithm on pixel distance with a gate), and raises
:class:`FeatureLossError` naming the dot when it leaves the image, disappears, or merges
with another dot. After the first image it measures blobs only in windows around the
predicted dots (:func:`find_blobs_in_windows`, with the whole image's threshold), and detects
over the whole image again when a window cuts a blob or a dot is not found in it: the
positions are those of full-image detection, bit for bit (tested).

Centroid versus centre
----------------------
Under perspective the centroid of a projected disc is not the projection of the disc centre;
the conic maths that quantifies and removes this bias (``disc_centroid_bias``,
``correct_centroid_bias``, ...) is in :mod:`tfvs_cli.vision.conics`. The tracker keeps each
dot's second moments (``BlobTracker.last_covariances``) for
:func:`tfvs_cli.vision.conics.correct_centroid_bias`.

This module is over 400 lines because detection and tracking share the blob measurements
(:class:`BlobSet`) and the tracker diagnoses lost dots from the detector's label image.
The histogram and Otsu's threshold, the labels' statistics, each blob's perimeter,
dilated masks, ring median and moments (one call per image, or per set of windows with
their labelling) run in compiled kernels (:mod:`tfvs_cli.vision.kernels`) when
:func:`tfvs_cli.jit.available`, else in the numpy twins and OpenCV calls here; both give the
same components, areas, boxes and perimeters (tested).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from tfvs_cli import jit
from tfvs_cli.vision.kernels import (
    component_stats_kernel,
    histogram_kernel,
    measure_blobs_kernel,
    measure_windows_kernel,
    otsu_kernel,
)
from tfvs_cli.vision.windows import merge_windows


class FeatureLossError(RuntimeError):
    """A tracked feature was lost (left the image, disappeared or merged with another).

    Attributes
    ----------
    indices : list of int
        The lost features.
    reasons : list of str
        One reason per lost feature.
    frame : int
        Index of the frame (number of ``update`` calls before this one).
    """

    def __init__(self, indices, reasons, frame: int):
        self.indices = list(indices)
        self.reasons = list(reasons)
        self.frame = int(frame)
        detail = "; ".join(f"dot {i}: {r}" for i, r in zip(self.indices, self.reasons,
                                                            strict=True))
        super().__init__(f"feature lost at frame {self.frame}: {detail}")


# --------------------------------------------------------------------------------------------
# Detection
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BlobSet:
    """Blobs measured in one image (M blobs).

    Attributes
    ----------
    centroids : ndarray, shape (M, 2)
        Centroids, px (intensity-weighted or binary, see :func:`find_blobs`).
    areas : ndarray, shape (M,)
        Thresholded pixel counts, px^2.
    covariances : ndarray, shape (M, 2, 2)
        Second central moments about the centroid, px^2 (same weighting as the centroid).
        For an anti-aliased filled ellipse this is the ellipse's covariance plus
        ``conics.PIXEL_BOX_VARIANCE * I`` plus the blur variance.
    circularity : ndarray, shape (M,)
        ``4 pi area / perimeter^2`` of the thresholded contour (1 for a disc; pixelisation
        lowers it to ~0.85 for small discs).
    bboxes : ndarray of int, shape (M, 4)
        ``x, y, w, h`` of the thresholded component.
    touches_border : ndarray of bool, shape (M,)
        The component touches the image border (its centroid is then biased by clipping).
    binary_centroids : ndarray, shape (M, 2)
        Unweighted centroids of the thresholded components, px.
    threshold : float
        Grey-level threshold used.
    labels : ndarray of int32, shape (H, W)
        Connected-component labels of the thresholded image (0: background), including the
        rejected components; used to diagnose lost dots.
    label_ids : ndarray of int, shape (M,)
        Label of each kept blob in ``labels``.
    """

    centroids: np.ndarray
    areas: np.ndarray
    covariances: np.ndarray
    circularity: np.ndarray
    bboxes: np.ndarray
    touches_border: np.ndarray
    binary_centroids: np.ndarray
    threshold: float
    labels: np.ndarray
    label_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.areas)


def _disk_kernel(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


@functools.lru_cache(maxsize=16)
def _half_widths(*radii: int) -> tuple[np.ndarray, ...]:
    """Half width of each row of :func:`_disk_kernel` of each radius (symmetric, each row one
    run), -1 for an empty row: the form :func:`~tfvs_cli.vision.kernels.dilate_kernel` takes
    (its dilation equals ``cv2.dilate``'s, tested)."""
    out = tuple((_disk_kernel(r).astype(np.int64).sum(axis=1) - 1) // 2 for r in radii)
    for hw in out:
        hw.setflags(write=False)
    return out


#: FLT_EPSILON, OpenCV's guard in Otsu's threshold.
_FLT_EPSILON = float(np.finfo(np.float32).eps)


def _otsu_numpy(hist: np.ndarray, eps: float) -> int:
    """Twin of :func:`~tfvs_cli.vision.kernels.otsu_kernel` (plain Python, same operations):
    Otsu's threshold of a 256-bin histogram, as ``cv2.threshold(..., THRESH_OTSU)``."""
    n = int(hist.sum())
    scale = 1.0 / n
    mu = 0.0
    for i in range(256):
        mu += i * float(hist[i])
    mu *= scale
    mu1 = q1 = max_sigma = 0.0
    max_val = 0
    for i in range(256):
        p_i = int(hist[i]) * scale
        mu1 *= q1
        q1 += p_i
        q2 = 1.0 - q1
        if min(q1, q2) < eps or max(q1, q2) > 1.0 - eps:
            continue
        mu1 = (mu1 + i * p_i) / q1
        mu2 = (mu - q1 * mu1) / q2
        sigma = q1 * q2 * (mu1 - mu2) * (mu1 - mu2)
        if sigma > max_sigma:
            max_sigma, max_val = sigma, i
    return max_val


@dataclass(frozen=True)
class _Threshold:
    """How to threshold an image: ``value`` the threshold, ``mask = img <= level`` (dark) or
    ``img > level`` (bright) by ``cv2.threshold`` of type ``cv_type``; ``blank``: no blobs."""

    value: float
    level: float
    cv_type: int
    blank: bool

    def mask(self, img8: np.ndarray) -> np.ndarray:
        """The blob mask (uint8 0/1) of an image or a window of it."""
        if self.blank:
            return np.zeros(img8.shape, np.uint8)
        return cv2.threshold(img8, self.level, 1, self.cv_type)[1]

    def int_level(self) -> int:
        """The level as :func:`~tfvs_cli.vision.kernels.label_kernel` takes it: OpenCV's
        ``floor`` of it for 8-bit images, clipped to -1 .. 255 (one that keeps no pixel when
        ``blank``)."""
        dark = self.cv_type == cv2.THRESH_BINARY_INV
        if self.blank:
            return -1 if dark else 255
        return int(min(max(np.floor(self.level), -1.0), 255.0))


def _threshold(img8: np.ndarray, threshold, dark: bool, min_contrast: float) -> _Threshold:
    """The grey-level threshold of the whole image (Otsu's if ``threshold`` is None)."""
    if threshold is not None:
        thr = float(threshold)
        # img < thr is "not (img >= thr)": for uint8 images, img <= ceil(thr) - 1
        if dark:
            return _Threshold(thr, float(np.ceil(thr) - 1.0), cv2.THRESH_BINARY_INV, False)
        return _Threshold(thr, float(np.floor(thr)), cv2.THRESH_BINARY, False)
    if jit.available():
        hist = histogram_kernel(np.ascontiguousarray(img8))
    else:
        hist = cv2.calcHist([img8], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    otsu = otsu_kernel if jit.available() else _otsu_numpy
    thr = int(otsu(hist, _FLT_EPSILON))
    # The two classes' means from the histogram: exact integer sums, as numpy's mean of
    # img8[img8 <= thr] gives, without the two full-frame boolean selections.
    k = thr + 1
    n_lo, n_hi = int(hist[:k].sum()), int(hist[k:].sum())
    levels = np.arange(256, dtype=np.int64)
    # Otsu splits even a blank (noisy) image in two: no contrast, no blobs.
    blank = (n_lo == 0 or n_hi == 0 or float(levels[k:] @ hist[k:]) / n_hi
             - float(levels[:k] @ hist[:k]) / n_lo < min_contrast)
    return _Threshold(float(thr), float(thr),
                      cv2.THRESH_BINARY_INV if dark else cv2.THRESH_BINARY, blank)


def _moments_numpy(img: np.ndarray, labels: np.ndarray, lab: int, win: np.ndarray,
                   ring_disc: np.ndarray, x0: int, y0: int, bg_default: float, sign: float,
                   binary: bool):
    """Numpy twin of :func:`~tfvs_cli.vision.kernels.moments_kernel`: ``(tot, cu, cv, Suu,
    Suv, Svv)`` of blob ``lab`` in a ROI whose top-left pixel is ``(x0, y0)``: weights
    ``sign (bg - img)`` on the window ``win`` minus other components, ``bg`` the median of
    ``img`` on the ring (``ring_disc`` outside the window and the others; ``bg_default`` if
    empty), or the blob's own mask if ``binary``."""
    h, w = img.shape
    imgf = img.astype(float)
    vv, uu = np.mgrid[y0:y0 + h, x0:x0 + w].astype(float)
    if binary:
        wgt = (labels == lab).astype(float)
    else:
        win = win.astype(bool)
        others = (labels > 0) & (labels != lab)
        ring = ring_disc.astype(bool) & ~win & ~others
        # The background level is measured locally: lighting or texture may vary.
        bg = np.median(imgf[ring]) if ring.any() else bg_default
        wgt = np.where(win & ~others, sign * (bg - imgf), 0.0)
    tot = wgt.sum()
    if tot <= 0:
        return tot, 0.0, 0.0, 0.0, 0.0, 0.0
    cu, cv_ = (wgt * uu).sum() / tot, (wgt * vv).sum() / tot
    du, dv = uu - cu, vv - cv_
    return (tot, cu, cv_, (wgt * du * du).sum() / tot, (wgt * du * dv).sum() / tot,
            (wgt * dv * dv).sum() / tot)


@dataclass(frozen=True)
class _Region:
    """A rectangle ``x0 .. x1 - 1``, ``y0 .. y1 - 1`` of an image of size ``W x Ht``."""

    x0: int
    y0: int
    x1: int
    y1: int
    W: int
    Ht: int


def _measure_components(img8: np.ndarray, thr: _Threshold, reg: _Region, *, dark: bool,
                        min_area_px: float, max_area_px: float, min_circularity: float,
                        weighting: str, margin_px: int, complete_only: bool):
    """Threshold the region ``reg`` by ``thr``, label it and measure its blobs (image
    coordinates).

    Returns ``(out, labels, complete)``: the blob lists, the region's label image, and
    whether every component the region holds is whole with its measuring ROI (only checked
    when ``complete_only``: a component cut by a region edge inside the image, or whose ROI
    leaves the region, makes it False and the caller measures the full image instead).
    """
    x0r, y0r = reg.x0, reg.y0
    sub_img = img8[reg.y0:reg.y1, reg.x0:reg.x1]
    compiled = jit.available()
    if compiled:  # OpenCV's labels, the statistics from them in a compiled pass
        n_lab, labels = cv2.connectedComponents(thr.mask(sub_img), connectivity=8)
        st = component_stats_kernel(labels, n_lab)
        stats = st[:, :5]
        cents = st[:, 5:7] / np.maximum(st[:, 4:5], 1).astype(float)
    else:
        n_lab, labels, stats, cents = cv2.connectedComponentsWithStats(thr.mask(sub_img),
                                                                       connectivity=8)
    sign = 1.0 if dark else -1.0
    pad = margin_px + 3  # window margin plus a background ring of 3 px
    bg_default = 255.0 if dark else 0.0
    binary = weighting == "binary"
    out = {k: [] for k in ("c", "a", "S", "circ", "bb", "tb", "cb", "id")}

    def keep(lab, X, Y, w, h, area, perim, moments):
        circ = 4.0 * np.pi * area / perim**2 if perim > 0 else 0.0
        if circ < min_circularity:
            return
        tot, cu, cv_, Suu, Suv, Svv = moments()
        if tot <= 0:
            return
        out["c"].append((cu, cv_))
        out["a"].append(area)
        out["S"].append(((Suu, Suv), (Suv, Svv)))
        out["circ"].append(circ)
        out["bb"].append((X, Y, w, h))
        out["tb"].append(X == 0 or Y == 0 or X + w == reg.W or Y + h == reg.Ht)
        out["cb"].append(cents[lab] + (x0r, y0r))
        out["id"].append(lab)

    if compiled:  # the whole loop below in one call, then the kept blobs
        flag, perims, mom = measure_blobs_kernel(
            sub_img, labels, np.ascontiguousarray(stats, dtype=np.int64), x0r, y0r, reg.x1,
            reg.y1, reg.W, reg.Ht, pad, *_half_widths(margin_px, pad), min_area_px,
            max_area_px, bg_default, sign, binary, complete_only)
        if (flag == 2).any():
            return out, labels, False
        for lab in np.flatnonzero(flag == 0).tolist():
            x, y, w, h, area = (int(v) for v in stats[lab, :5])
            keep(lab, x + x0r, y + y0r, w, h, area, float(perims[lab]),
                 lambda lab=lab: mom[lab].tolist())
        return out, labels, True
    k_win, k_ring = _disk_kernel(margin_px), _disk_kernel(pad)
    for lab in range(1, n_lab):
        x, y, w, h, area = (int(v) for v in stats[lab])
        # ROI with room for the window and the ring, in image coordinates.
        X, Y = x + x0r, y + y0r
        rx0, ry0 = max(X - pad, 0), max(Y - pad, 0)
        rx1, ry1 = min(X + w + pad, reg.W), min(Y + h + pad, reg.Ht)
        if complete_only and (rx0 < reg.x0 or ry0 < reg.y0 or rx1 > reg.x1 or ry1 > reg.y1):
            return out, labels, False
        if area < min_area_px or area > max_area_px:
            continue
        lx0, ly0, lx1, ly1 = rx0 - x0r, ry0 - y0r, rx1 - x0r, ry1 - y0r
        lab_roi = labels[ly0:ly1, lx0:lx1]
        own = (lab_roi == lab).astype(np.uint8)
        contours, _ = cv2.findContours(own, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        perim = max(cv2.arcLength(c, True) for c in contours)

        def moments(own=own, lab_roi=lab_roi, ly0=ly0, ly1=ly1, lx0=lx0, lx1=lx1, rx0=rx0,
                    ry0=ry0, lab=lab):
            win = own if binary else cv2.dilate(own, k_win)
            ring_disc = own if binary else cv2.dilate(own, k_ring)
            return _moments_numpy(sub_img[ly0:ly1, lx0:lx1], lab_roi, lab, win, ring_disc,
                                  rx0, ry0, bg_default, sign, binary)

        keep(lab, X, Y, w, h, area, perim, moments)
    return out, labels, True


def _blob_set(out: dict, thr: float, labels) -> BlobSet:
    M = len(out["a"])
    return BlobSet(
        centroids=np.array(out["c"], dtype=float).reshape(M, 2),
        areas=np.array(out["a"], dtype=float).reshape(M),
        covariances=np.array(out["S"], dtype=float).reshape(M, 2, 2),
        circularity=np.array(out["circ"], dtype=float).reshape(M),
        bboxes=np.array(out["bb"], dtype=int).reshape(M, 4),
        touches_border=np.array(out["tb"], dtype=bool).reshape(M),
        binary_centroids=np.array(out["cb"], dtype=float).reshape(M, 2),
        threshold=float(thr),
        labels=labels,
        label_ids=np.array(out["id"], dtype=int).reshape(M),
    )


def _as_gray8(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"image must be 2-D grey, got shape {img.shape}")
    return img if img.dtype == np.uint8 else np.clip(np.rint(img), 0, 255).astype(np.uint8)


def find_blobs(image, *, threshold: float | None = None, dark: bool = True,
               min_area_px: float = 6.0, max_area_px: float = 20000.0,
               min_circularity: float = 0.5, weighting: str = "intensity",
               margin_px: int = 3, min_contrast: float = 40.0) -> BlobSet:
    """Detect dark (or bright) blobs and measure them with sub-pixel accuracy.

    Parameters
    ----------
    image : array-like, shape (H, W), uint8
        Grey image.
    threshold : float, optional
        Grey level separating blobs from background; Otsu's threshold if None.
    dark : bool
        Blobs darker than the background (the paper's black dots) if True.
    min_area_px, max_area_px : float
        Accepted range of thresholded pixel counts, px^2.
    min_circularity : float
        Minimum ``4 pi A / P^2`` of the thresholded contour. 0.5 accepts discs seen up to
        ~75° off their normal (a 4:1 ellipse) and rejects lines and merged pairs.
    weighting : {"intensity", "binary"}
        ``"intensity"``: centroid and moments weighted by ``|background - I|`` over the
        component dilated by ``margin_px`` (the background is the median of a ring around
        it). ``"binary"``: unweighted moments of the thresholded pixels.
    margin_px : int
        Window margin for intensity weighting, px; use >= 1 + 3 * blur sigma.
    min_contrast : float
        With Otsu's threshold, the two classes' mean grey levels must differ by this much,
        otherwise the image has no blobs.

    Returns
    -------
    blobs : BlobSet

    Notes
    -----
    The moments run in the compiled :func:`tfvs_cli.vision.kernels.moments_kernel` when
    available, else in its numpy twin :func:`_moments_numpy`.
    """
    if weighting not in ("intensity", "binary"):
        raise ValueError(f"unknown weighting {weighting!r}")
    img8 = _as_gray8(image)
    Ht, W = img8.shape
    thr = _threshold(img8, threshold, dark, min_contrast)
    out, labels, _ = _measure_components(
        img8, thr, _Region(0, 0, W, Ht, W, Ht), dark=dark, min_area_px=min_area_px,
        max_area_px=max_area_px, min_circularity=min_circularity, weighting=weighting,
        margin_px=margin_px, complete_only=False)
    return _blob_set(out, thr.value, labels)


def find_blobs_in_windows(image, windows, *, threshold: float | None = None,
                          dark: bool = True, min_area_px: float = 6.0,
                          max_area_px: float = 20000.0, min_circularity: float = 0.5,
                          weighting: str = "intensity", margin_px: int = 3,
                          min_contrast: float = 40.0) -> BlobSet | None:
    """:func:`find_blobs` restricted to windows of the image, or None if they cut a blob.

    The threshold is the whole image's (Otsu's over the full histogram; only the windows are
    thresholded), so every blob whose
    component and measuring ROI lie in a window gets the centroid, moments and area that
    :func:`find_blobs` gives it, bit for bit. If a component in a window is cut by the
    window's edge inside the image, or its ROI (component box plus ``margin_px + 3``) leaves
    the window, None is returned: the caller measures the full image.

    Parameters
    ----------
    image : array-like, shape (H, W), uint8
    windows : sequence of (x0, y0, x1, y1)
        Pixel rectangles ``x0 .. x1 - 1``, ``y0 .. y1 - 1``; overlapping ones are merged.
    threshold, dark, min_area_px, max_area_px, min_circularity, weighting, margin_px,
    min_contrast : see :func:`find_blobs`.

    Returns
    -------
    blobs : BlobSet or None
        The blobs of all windows; ``labels`` is None and ``label_ids`` index each window's
        own labels.
    """
    if weighting not in ("intensity", "binary"):
        raise ValueError(f"unknown weighting {weighting!r}")
    img8 = _as_gray8(image)
    Ht, W = img8.shape
    thr = _threshold(img8, threshold, dark, min_contrast)
    out = {k: [] for k in ("c", "a", "S", "circ", "bb", "tb", "cb", "id")}
    merged = merge_windows(windows, W, Ht)
    if jit.available():
        return _blobs_in_windows_compiled(img8, thr, merged, dark=dark, min_area_px=min_area_px,
                                          max_area_px=max_area_px,
                                          min_circularity=min_circularity, weighting=weighting,
                                          margin_px=margin_px)
    for (x0, y0, x1, y1), _ in merged:
        part, _, whole = _measure_components(
            img8, thr, _Region(x0, y0, x1, y1, W, Ht), dark=dark, min_area_px=min_area_px,
            max_area_px=max_area_px, min_circularity=min_circularity, weighting=weighting,
            margin_px=margin_px, complete_only=True)
        if not whole:
            return None
        for k in out:
            out[k].extend(part[k])
    return _blob_set(out, thr.value, None)


def _blobs_in_windows_compiled(img8, thr: _Threshold, merged, *, dark: bool, min_area_px: float,
                               max_area_px: float, min_circularity: float, weighting: str,
                               margin_px: int) -> BlobSet | None:
    """:func:`find_blobs_in_windows` by one call of the compiled
    :func:`~tfvs_cli.vision.kernels.measure_windows_kernel` (its twin: the loop of
    :func:`_measure_components` over the windows); the windows' labels are numbered in
    raster order, so the blobs of a window may come in another order than the twin's."""
    Ht, W = img8.shape
    pad = margin_px + 3
    whole, rows = measure_windows_kernel(
        img8, np.array([r for r, _ in merged], np.int64).reshape(-1, 4), thr.int_level(),
        dark, W, Ht, pad, *_half_widths(margin_px, pad), min_area_px, max_area_px,
        255.0 if dark else 0.0, 1.0 if dark else -1.0, weighting == "binary")
    if not whole:
        return None
    out = {k: [] for k in ("c", "a", "S", "circ", "bb", "tb", "cb", "id")}
    for x0r, y0r, x, y, w, h, area, sx, sy, perim, tot, cu, cv_, Suu, Suv, Svv, lab in \
            rows.tolist():
        area, X, Y, w, h = int(area), int(x + x0r), int(y + y0r), int(w), int(h)
        circ = 4.0 * np.pi * area / perim**2 if perim > 0 else 0.0
        if circ < min_circularity or tot <= 0:
            continue
        out["c"].append((cu, cv_))
        out["a"].append(area)
        out["S"].append(((Suu, Suv), (Suv, Svv)))
        out["circ"].append(circ)
        out["bb"].append((X, Y, w, h))
        out["tb"].append(X == 0 or Y == 0 or X + w == W or Y + h == Ht)
        out["cb"].append((sx / area + x0r, sy / area + y0r))
        out["id"].append(int(lab))
    return _blob_set(out, thr.value, None)


def detect_blobs(image, *, threshold: float | None = None, min_area_px: float = 6.0,
                 max_area_px: float = 20000.0, min_circularity: float = 0.5,
                 **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel centroids and areas of the dark blobs of an image.

    Parameters
    ----------
    image : array-like, shape (H, W), uint8
    threshold : float, optional
        Grey level; Otsu's if None.
    min_area_px, max_area_px : float
        Accepted thresholded pixel counts, px^2.
    min_circularity : float
        Minimum ``4 pi A / P^2``.
    **kwargs
        Passed to :func:`find_blobs` (``dark``, ``weighting``, ``margin_px``).

    Returns
    -------
    centroids : ndarray, shape (M, 2)
        Intensity-weighted centroids, px.
    areas : ndarray, shape (M,)
        Thresholded pixel counts, px^2.
    """
    b = find_blobs(image, threshold=threshold, min_area_px=min_area_px,
                   max_area_px=max_area_px, min_circularity=min_circularity, **kwargs)
    return b.centroids, b.areas


# --------------------------------------------------------------------------------------------
# Tracking
# --------------------------------------------------------------------------------------------


def _hungarian(cost: np.ndarray) -> np.ndarray:
    """Minimum-cost assignment of rows to distinct columns (rows <= columns).

    Returns ``col`` (n_rows,) with the column of each row. O(n^2 m), fine for tens of dots.
    """
    n, m = cost.shape
    INF = np.inf
    u, v = np.zeros(n + 1), np.zeros(m + 1)
    p = np.zeros(m + 1, dtype=int)  # p[j]: row (1-based) matched to column j
    way = np.zeros(m + 1, dtype=int)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(m + 1, INF)
        used = np.zeros(m + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            cur = cost[i0 - 1] - u[i0] - v[1:]
            free = ~used[1:]
            upd = free & (cur < minv[1:])
            minv[1:][upd] = cur[upd]
            way[1:][upd] = j0
            cand = np.where(free, minv[1:], INF)
            j1 = int(np.argmin(cand)) + 1
            delta = cand[j1 - 1]
            u[p[used]] += delta
            v[used] -= delta
            minv[1:][free] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while j0:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
    col = np.full(n, -1)
    for j in range(1, m + 1):
        if p[j]:
            col[p[j] - 1] = j - 1
    return col


class BlobTracker:
    """Track N dots with stable identities through a sequence of images.

    Parameters
    ----------
    initial_uv : array-like, shape (N, 2)
        Dot positions in (or just before) the first image, px.
    max_jump_px : float
        Gate: a dot matches only blobs within this distance of its predicted position, px.
    area_jump_ratio : float
        A matched blob more than this many times larger than the dot's previous area is two
        merged dots; a candidate this many times smaller is a spurious blob and is ignored.
    border_margin_px : float
        A dot whose blob touches the image border, or whose prediction is closer than this to
        the border with no blob found, has left the image.
    initial_areas : array-like, shape (N,), optional
        Areas of the dots in the first image, px^2 (enables the area checks on frame 0).
    windowed : bool
        After the first image, measure blobs only in windows around the predicted dots and
        detect over the whole image when a dot is not found there (:meth:`update`); the
        positions equal a full-image detection's (tested). False: the whole image always.
    **detect_kwargs
        Passed to :func:`find_blobs` (``threshold``, ``min_area_px``, ``max_area_px``,
        ``min_circularity``, ``weighting``, ``margin_px``, ``dark``).

    Attributes
    ----------
    uv : ndarray, shape (N, 2)
        Latest positions, px.
    velocity : ndarray, shape (N, 2)
        Latest frame-to-frame displacement, px/frame.
    last_areas : ndarray, shape (N,)
        Latest thresholded areas, px^2.
    last_covariances : ndarray, shape (N, 2, 2)
        Latest blob second moments, px^2 (for
        :func:`tfvs_cli.vision.conics.correct_centroid_bias`).
    last_blobs : BlobSet or None
        The blobs of the latest image (of its windows only, with ``labels`` None, when
        ``last_full_frame`` is False).
    last_assignment : ndarray of int, shape (N,)
        Index into ``last_blobs`` of each dot's blob.
    last_full_frame : bool
        Whether the latest image was detected over its whole area.
    frame : int
        Number of images processed.
    """

    def __init__(self, initial_uv, *, max_jump_px: float = 15.0, area_jump_ratio: float = 1.6,
                 border_margin_px: float = 1.0, initial_areas=None, windowed: bool = True,
                 **detect_kwargs):
        uv = np.asarray(initial_uv, dtype=float)
        if uv.ndim != 2 or uv.shape[1] != 2 or len(uv) == 0:
            raise ValueError(f"initial_uv must have shape (N, 2), got {uv.shape}")
        if max_jump_px <= 0 or area_jump_ratio <= 1:
            raise ValueError("max_jump_px must be > 0 and area_jump_ratio > 1")
        self.uv = uv.copy()
        self.velocity = np.zeros_like(uv)
        self.last_areas = (np.full(len(uv), np.nan) if initial_areas is None
                           else np.asarray(initial_areas, dtype=float).copy())
        self.max_jump_px = float(max_jump_px)
        self.area_jump_ratio = float(area_jump_ratio)
        self.border_margin_px = float(border_margin_px)
        self.detect_kwargs = detect_kwargs
        self.last_covariances = np.full((len(uv), 2, 2), np.nan)
        self.last_blobs: BlobSet | None = None
        self.last_assignment = np.full(len(uv), -1)
        self.last_full_frame = True
        self.windowed = bool(windowed)
        self._last_bboxes = None  # (N, 4) boxes of the dots' blobs in the latest image
        self.frame = 0

    @property
    def n_dots(self) -> int:
        return len(self.uv)

    def predict(self) -> np.ndarray:
        """Constant-velocity prediction of the next positions, (N, 2) px."""
        return self.uv + self.velocity

    def update(self, image) -> np.ndarray:
        """Detect the dots in a new image.

        With ``windowed`` (and after the first image), the blobs are measured only in windows
        around the predicted dots (:meth:`windows`, :func:`find_blobs_in_windows`); when a
        window cuts a blob, or a dot is not found in its window (lost, merged, at the
        border), the whole image is detected again, as without ``windowed``. Either way the
        positions are those of a full-image detection.

        Parameters
        ----------
        image : array-like, shape (H, W), uint8

        Returns
        -------
        uv : ndarray, shape (N, 2)
            Dot positions, px, in the order of ``initial_uv``.

        Raises
        ------
        FeatureLossError
            If a dot left the image, disappeared or merged with another dot. The tracker's
            state is left unchanged.
        """
        img = np.asarray(image)
        pred = self.predict()
        blobs = None
        if self.windowed and self._last_bboxes is not None:
            blobs = find_blobs_in_windows(img, self.windows(pred), **self.detect_kwargs)
            if blobs is not None:
                col = self._assign(blobs, pred)
                if not self._all_found(blobs, col):
                    blobs = None  # re-detect over the whole image, which diagnoses the loss
        self.last_full_frame = blobs is None
        if blobs is None:
            blobs = find_blobs(img, **self.detect_kwargs)
            col = self._assign(blobs, pred)
            self._raise_if_lost(blobs, col, pred, img.shape[:2])

        new_uv = blobs.centroids[col]
        if self.frame > 0:
            self.velocity = new_uv - self.uv
        self.uv = new_uv
        self.last_areas = blobs.areas[col]
        self.last_covariances = blobs.covariances[col]
        self._last_bboxes = blobs.bboxes[col]
        self.last_blobs = blobs
        self.last_assignment = col
        self.frame += 1
        return self.uv.copy()

    def windows(self, pred: np.ndarray) -> list[tuple[int, int, int, int]]:
        """Search windows ``(x0, y0, x1, y1)`` around predicted dots ``pred`` (N, 2) px.

        Each holds every pixel within ``max_jump_px + margin_px + 1`` (Chebyshev) of its
        prediction, so a blob left outside every window has no weighted pixel, hence no
        centroid, within the gate of any dot; and room for the dot's last box grown by
        ``area_jump_ratio`` (in area) plus the measuring ROI, so that it is not cut.
        """
        margin = int(self.detect_kwargs.get("margin_px", 3))
        extent = 0.5 * self._last_bboxes[:, 2:].max(axis=1) * np.sqrt(self.area_jump_ratio)
        half = np.ceil(self.max_jump_px + extent) + 2 * margin + 4
        lo = np.floor(pred - half[:, None]).astype(int)
        hi = np.ceil(pred + half[:, None]).astype(int) + 1
        return [(int(a[0]), int(a[1]), int(b[0]), int(b[1])) for a, b in zip(lo, hi,
                                                                           strict=True)]

    def _assign(self, blobs: BlobSet, pred: np.ndarray) -> np.ndarray:
        """Blob index of each dot (-1: none within the gate), one-to-one (Hungarian)."""
        N, M = self.n_dots, len(blobs)
        dist = np.linalg.norm(pred[:, None, :] - blobs.centroids[None, :, :], axis=2)
        cost = np.where(dist <= self.max_jump_px, dist, np.inf)
        prev = self.last_areas[:, None]
        small = np.isfinite(prev) & (blobs.areas[None, :] * self.area_jump_ratio < prev)
        cost[small] = np.inf  # a much smaller blob is debris, not this dot
        # Column M + i means "dot i unmatched"; its cost is the gate, so matching beats it.
        big = 1e6 * (1.0 + self.max_jump_px)
        full = np.full((N, M + N), big)
        full[:, :M] = np.where(np.isfinite(cost), cost, big)
        full[np.arange(N), M + np.arange(N)] = self.max_jump_px + 1.0
        one = np.isfinite(cost).sum(axis=1) == 1
        if one.all():
            col = np.argmax(np.isfinite(cost), axis=1)
            if len(set(col.tolist())) == N:
                # each dot has one candidate, a different one: the unique optimum (the
                # unmatched column costs more than any gated match)
                return col
        col = _hungarian(full)
        col[(col >= M) | (full[np.arange(N), np.clip(col, 0, M + N - 1)] >= big)] = -1
        return col

    def _all_found(self, blobs: BlobSet, col: np.ndarray) -> bool:
        """Every dot matched, off the border, without an area jump (no loss to diagnose)."""
        if (col < 0).any():
            return False
        jump = np.isfinite(self.last_areas) & (blobs.areas[col]
                                               > self.area_jump_ratio * self.last_areas)
        return not (blobs.touches_border[col].any() or jump.any())

    def _raise_if_lost(self, blobs: BlobSet, col: np.ndarray, pred: np.ndarray,
                       shape: tuple[int, int]) -> None:
        """Raise FeatureLossError naming each lost dot and why (full-image blobs)."""
        Ht, W = shape
        N = self.n_dots
        lost, reasons = [], []
        comp = self._components_at(blobs.labels, pred)
        for i in range(N):
            j = col[i]
            x, y = pred[i]
            if j >= 0:
                if blobs.touches_border[j]:
                    lost.append(i)
                    reasons.append(f"reached the image border at ({x:.1f}, {y:.1f}) px")
                elif (np.isfinite(self.last_areas[i])
                      and blobs.areas[j] > self.area_jump_ratio * self.last_areas[i]):
                    lost.append(i)
                    reasons.append(f"merged{self._partners(comp, i)}: blob area "
                                   f"{blobs.areas[j]:.0f} px^2 vs {self.last_areas[i]:.0f} "
                                   "px^2 before")
                continue
            lost.append(i)
            if (x < self.border_margin_px or y < self.border_margin_px
                    or x > W - 1 - self.border_margin_px
                    or y > Ht - 1 - self.border_margin_px):
                reasons.append(f"left the image (predicted at ({x:.1f}, {y:.1f}) px)")
            elif comp[i] > 0 and self._partners(comp, i):
                reasons.append(f"merged{self._partners(comp, i)} (blob count dropped)")
            elif comp[i] > 0:
                ys, xs = np.nonzero(blobs.labels == comp[i])
                if xs.min() == 0 or ys.min() == 0 or xs.max() == W - 1 or ys.max() == Ht - 1:
                    reasons.append(f"left the image (blob clipped at the border near "
                                   f"({x:.1f}, {y:.1f}) px)")
                else:
                    reasons.append(f"blob rejected by the detector (area {len(xs)} px^2) at "
                                   f"({x:.1f}, {y:.1f}) px")
            else:
                reasons.append(f"disappeared: no blob within {self.max_jump_px:.1f} px of "
                               f"({x:.1f}, {y:.1f}) px")
        if lost:
            order = np.argsort(lost)
            raise FeatureLossError([lost[k] for k in order], [reasons[k] for k in order],
                                   self.frame)

    def _components_at(self, labels: np.ndarray, pts: np.ndarray, radius: int = 2):
        """Thresholded component under (or within ``radius`` px of) each point; 0 for none."""
        Ht, W = labels.shape
        out = np.zeros(len(pts), dtype=int)
        for k, (x, y) in enumerate(pts):
            if not (np.isfinite(x) and np.isfinite(y)):
                continue
            u, v = int(round(x)), int(round(y))
            win = labels[max(v - radius, 0):max(min(v + radius + 1, Ht), 0),
                         max(u - radius, 0):max(min(u + radius + 1, W), 0)]
            ids = win[win > 0]
            if ids.size:
                out[k] = np.bincount(ids).argmax()
        return out

    @staticmethod
    def _partners(comp: np.ndarray, i: int) -> str:
        others = [int(k) for k in np.flatnonzero(comp == comp[i]) if k != i] if comp[i] else []
        return f" with dot(s) {others}" if others else ""
