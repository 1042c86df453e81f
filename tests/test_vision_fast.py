"""Tests of the fast image-mode kernels (tfvs_cli.vision.kernels) against OpenCV and their
numpy twins.

The image mode's compiled path must give the very images of the reference path
(``jit.suspended()``: OpenCV labelling, contours and dilation, numpy coverage and moments) and
its blobs: these tests assert equality of labels and statistics to
``cv2.connectedComponentsWithStats``', of perimeters to ``cv2.findContours`` +
``cv2.arcLength``, of dilations to ``cv2.dilate``, of coverages to the numpy supersampler and
of both paths' images, areas, boxes and circularities, over seeded views, degenerate ones
(dots on the border, merged dots, blank images) included. Only the intensity-weighted moments
may differ, by the rounding of sums taken in another order (``TOL["kernel_twin"]``, as in
tests/test_vision.py).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import DOT_RADIUS, TOL, dot_target, target_pose, vision_camera

from tfvs_cli import jit
from tfvs_cli.geometry import so3_exp
from tfvs_cli.vision import conics, kernels
from tfvs_cli.vision.blobs import (
    BlobTracker,
    FeatureLossError,
    _disk_kernel,
    _half_widths,
    find_blobs,
    find_blobs_in_windows,
)
from tfvs_cli.vision.conics import projected_disc_centroids
from tfvs_cli.vision.render import _coverage_supersample_numpy, render_dots

pytestmark = pytest.mark.skipif(not jit.available(),
                                reason="compiled kernels off (numba missing or TFVS_JIT=0)")


def random_masks(rng: np.random.Generator, n: int):
    """Seeded binary masks (uint8 0/1): noise of any density, dilated or eroded (spurs, holes,
    one-pixel lines, single pixels), of sizes 1 x 1 to 120 x 120."""
    for trial in range(n):
        h, w = (int(v) for v in rng.integers(1, 121 if trial % 10 == 0 else 40, 2))
        m = (rng.random((h, w)) < rng.uniform(0.05, 0.95)).astype(np.uint8)
        if trial % 3 == 1:
            m = cv2.dilate(m, np.ones((2, 2), np.uint8))
        elif trial % 3 == 2:
            m = cv2.erode(m, np.ones((2, 2), np.uint8))
        yield m


def test_labels_and_statistics_equal_opencv():
    """label_kernel finds OpenCV's components (up to numbering) with its statistics and
    binary centroids, for either polarity and any level, blank ones included;
    component_stats_kernel gives the statistics of OpenCV's own labels."""
    rng = np.random.default_rng(3)
    for k, m in enumerate(random_masks(rng, 1500)):
        img = np.where(m > 0, rng.integers(0, 100, m.shape), rng.integers(101, 256, m.shape))
        img = img.astype(np.uint8)
        dark = bool(k % 2)
        level = int(rng.choice([-1, 100, 255])) if k % 7 == 0 else 100
        mask = cv2.threshold(img, level, 1, cv2.THRESH_BINARY_INV if dark else
                             cv2.THRESH_BINARY)[1]
        n, L, S, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        labels, st = kernels.label_kernel(img, level, dark)
        assert len(st) == n and np.array_equal(labels == 0, L == 0)
        for lab in range(1, n):
            ours = np.unique(labels[L == lab])
            assert len(ours) == 1 and np.array_equal(labels == ours[0], L == lab)
            assert np.array_equal(st[ours[0], :5], S[lab])
            assert np.array_equal(st[ours[0], 5:7] / float(st[ours[0], 4]), cents[lab])
        n2, L2 = cv2.connectedComponents(mask, connectivity=8)
        assert n2 == n and np.array_equal(L2, L)
        st2 = kernels.component_stats_kernel(L2, n2)
        assert np.array_equal(st2[1:, :5], S[1:])
        assert np.array_equal(st2[1:, 5:7] / st2[1:, 4:5].astype(float), cents[1:])


def test_dilation_perimeter_and_histogram_equal_opencv():
    """dilate_kernel is cv2.dilate with the elliptic elements of the blob windows (and other
    radii); outer_perimeter_kernel is the arcLength of cv2.findContours' external contour,
    exactly, single pixels and spurs included; histogram_kernel is cv2.calcHist."""
    rng = np.random.default_rng(5)
    n_components = 0
    for m in random_masks(rng, 800):
        for r in (1, 3, 6, 9):
            (hw,) = _half_widths(r)
            np.testing.assert_array_equal(kernels.dilate_kernel(m, hw),
                                          cv2.dilate(m, _disk_kernel(r)))
        n, L = cv2.connectedComponents(m, connectivity=8)
        for lab in range(1, n):
            own = (L == lab).astype(np.uint8)
            contours, _ = cv2.findContours(own, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            assert kernels.outer_perimeter_kernel(own) == max(cv2.arcLength(c, True)
                                                              for c in contours)
            n_components += 1
        img = (m * rng.integers(0, 256, m.shape)).astype(np.uint8)
        np.testing.assert_array_equal(
            kernels.histogram_kernel(img),
            cv2.calcHist([img], [0], None, [256], [0, 256]).ravel().astype(np.int64))
    assert n_components > 5000


def test_coverage_kernel_equals_its_twin_exactly():
    """The compiled coverage skips only sub-samples whose sign is certain, so it equals the
    numpy supersampler exactly: round and 20:1 ellipses of 0.3 to 80 px, centres on pixel
    corners and edges (tangent rows), 2 to 16 sub-samples; coverage_all_kernel is the same
    ellipse by ellipse."""
    rng = np.random.default_rng(7)
    Ms, x0s, boxes, covs = [], [], [], []
    for trial in range(600):
        a = rng.uniform(0.3, 80.0)
        b = a / rng.choice([1.0, 2.0, 5.0, 20.0])
        th = rng.uniform(0, np.pi)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        M = R @ np.diag([1 / a**2, 1 / b**2]) @ R.T
        x0 = rng.uniform(50, 150, 2)
        if trial % 5 == 0:  # centre on a pixel corner or edge, a circle of integer radius
            x0 = rng.integers(50, 150, 2) + rng.choice([0.0, 0.5], 2)
            M = np.eye(2) / float(rng.integers(1, 30)) ** 2
        half = np.sqrt(np.diag(np.linalg.inv(M)))
        u0, v0 = (int(v) for v in np.floor(x0 - half - 0.5))
        u1, v1 = (int(v) for v in np.ceil(x0 + half + 0.5))
        samples = int(rng.choice([2, 4, 8, 16])) if trial % 3 else 8
        cov = kernels.coverage_kernel(M[0, 0], M[0, 1], M[1, 1], x0[0], x0[1], u0, u1, v0, v1,
                                      samples)
        np.testing.assert_array_equal(cov, _coverage_supersample_numpy(M, x0, u0, u1, v0, v1,
                                                                       samples))
        if samples == 8:
            Ms.append((M[0, 0], M[0, 1], M[1, 1]))
            x0s.append(x0)
            boxes.append((u0, u1, v0, v1))
            covs.append(cov.ravel())
    flat = kernels.coverage_all_kernel(np.array(Ms), np.array(x0s), np.array(boxes), 8)
    np.testing.assert_array_equal(flat, np.concatenate(covs))


def test_stacked_conics_equal_one_disc_at_a_time():
    """disc_image_conics and ellipse_params_stack process all discs in stacked numpy calls:
    the same bits as the per-disc computation they replace (written out here)."""
    rng = np.random.default_rng(9)
    C, N = dot_target()
    C0 = np.diag([1.0, 1.0, -1.0])
    for _ in range(200):
        cam = vision_camera()
        R, t = target_pose(rng, tilt=0.6)
        S, valid = conics.disc_image_conics(cam, R, t, C, N, DOT_RADIUS)
        C_c = C @ R.T + t
        n_c = N @ R.T
        e1, e2 = conics.plane_basis(n_c)
        n_u = n_c / np.linalg.norm(n_c, axis=1, keepdims=True)
        helper = np.eye(3)[np.argmin(np.abs(n_u), axis=1)]
        e1_ref = np.cross(helper, n_u)
        e1_ref /= np.linalg.norm(e1_ref, axis=1, keepdims=True)
        assert np.array_equal(e1, e1_ref) and np.array_equal(e2, np.cross(n_u, e1_ref))
        for k in np.flatnonzero(valid):
            H = cam.K @ np.column_stack([DOT_RADIUS * e1[k], DOT_RADIUS * e2[k], C_c[k]])
            H_inv = np.linalg.inv(H)
            Sk = H_inv.T @ C0 @ H_inv
            assert np.array_equal(S[k], Sk / np.trace(Sk[:2, :2]))
        x0, M, ok = conics.ellipse_params_stack(S)
        for k in range(len(S)):
            A, b, c = S[k, :2, :2], S[k, :2, 2], S[k, 2, 2]
            if not np.all(np.isfinite(S[k])) or np.linalg.det(A) <= 0 or A[0, 0] <= 0:
                assert not ok[k]
                continue
            kk = b @ np.linalg.solve(A, b) - c
            assert ok[k] == (kk > 0)
            if ok[k]:
                assert np.array_equal(x0[k], -np.linalg.solve(A, b))
                assert np.array_equal(M[k], A / kk)


def random_view(rng: np.random.Generator):
    """A seeded dot view: odd image sizes, dots across the border, dot 1 over dot 0 (merged
    windows) every third view, blur 0 to 2 px, noise 0 or 2."""
    W, H = int(rng.choice([640, 642, 333, 1280])), int(rng.choice([480, 481, 250, 960]))
    f = 800.0 * W / 640
    cam = vision_camera().from_params(f, f, W / 2 + rng.uniform(-80, 80),
                                      H / 2 + rng.uniform(-80, 80), W, H)
    R, t = target_pose(rng, tilt=0.4)
    C, N = dot_target()
    radius = rng.uniform(0.008, 0.03)
    if rng.random() < 0.33:
        C[1] = C[0] + [0.8 * radius, 0.3 * radius, -0.001]
    return (cam, R, t, C, N, radius, float(rng.choice([0.0, 0.8, 1.3, 2.0])),
            float(rng.choice([0.0, 2.0])))


def assert_same_blobs(a, b):
    """Two BlobSets hold the same blobs (a window's blobs may come in another order on the
    compiled path): equal areas, boxes, border flags, binary centroids and circularities,
    moments within TOL["kernel_twin"]."""
    rows = []
    for s in (a, b):
        r = np.column_stack([s.bboxes, s.areas, s.touches_border, s.binary_centroids,
                             s.circularity, s.centroids, s.covariances.reshape(-1, 4)])
        rows.append(r[np.lexsort(r[:, :2].T[::-1])])
    np.testing.assert_array_equal(rows[0][:, :9], rows[1][:, :9])
    np.testing.assert_allclose(rows[0][:, 9:], rows[1][:, 9:], rtol=TOL["kernel_twin"],
                               atol=TOL["kernel_twin"])


def test_compiled_image_path_equals_the_reference_path():
    """Rendered images (region "dots" and "full"), full-image blobs and windowed blobs of
    the compiled path equal those of the reference path (numpy twins and OpenCV) exactly,
    over seeded views with dots across the border and merged dots."""
    rng = np.random.default_rng(11)
    n_windowed = 0
    for trial in range(40):
        cam, R, t, C, N, radius, blur, noise = random_view(rng)
        for region in ("dots", "full"):
            fast = render_dots(cam, R, t, C, N, radius, blur_sigma_px=blur, noise_std=noise,
                               rng=np.random.default_rng(trial), region=region)
            with jit.suspended():
                ref = render_dots(cam, R, t, C, N, radius, blur_sigma_px=blur,
                                  noise_std=noise, rng=np.random.default_rng(trial),
                                  region=region)
            np.testing.assert_array_equal(fast, ref)
        a = find_blobs(fast)
        with jit.suspended():
            b = find_blobs(fast)
        np.testing.assert_array_equal(a.labels, b.labels)
        assert_same_blobs(a, b)
        uv = projected_disc_centroids(cam, R, t, C, N, radius)
        ok = np.isfinite(uv).all(axis=1)
        wins = [(int(u) - 40, int(v) - 40, int(u) + 40, int(v) + 40) for u, v in uv[ok]]
        a = find_blobs_in_windows(fast, wins)
        with jit.suspended():
            b = find_blobs_in_windows(fast, wins)
        assert (a is None) == (b is None)
        if a is not None:
            assert_same_blobs(a, b)
            n_windowed += 1
    assert n_windowed >= 10  # windows that cut no blob did occur


def test_compiled_tracking_equals_the_reference_tracking():
    """The windowed tracker on the compiled path returns the reference path's positions and
    covariances (within TOL["kernel_twin"]), detects the same frames in full and raises the
    same losses, along a seeded path that ends with dots leaving the image and a blank
    frame."""
    rng = np.random.default_rng(13)
    cam, (C, N) = vision_camera(), dot_target()
    R0, t0 = np.eye(3), np.array([0.06, 0.0, 0.6])
    images = []
    for k in range(16):
        R = so3_exp([0.003 * k, -0.002 * k, 0.004 * k]) @ R0
        images.append(render_dots(cam, R, t0 + [0.004 * k, 0.0, 0.0], C, N, DOT_RADIUS,
                                  blur_sigma_px=0.8, noise_std=2.0, rng=rng))
    images.append(np.full_like(images[0], 255))
    uv0 = projected_disc_centroids(cam, R0, t0, C, N, DOT_RADIUS)
    results = []
    for ctx in (jit.suspended, None):
        tracker, out = BlobTracker(uv0), []
        with ctx() if ctx else np.errstate():
            for img in images:
                try:
                    out.append((tracker.update(img), tracker.last_covariances,
                                tracker.last_full_frame))
                except FeatureLossError as exc:
                    out.append((exc.indices, exc.reasons))
        results.append(out)
    ref, fast = results
    assert len(ref) == len(fast)
    for r, f in zip(ref, fast, strict=True):
        assert len(r) == len(f)
        if len(r) == 2:  # a loss
            assert r == f
            continue
        for x, y in zip(r[:2], f[:2], strict=True):
            np.testing.assert_allclose(x, y, rtol=TOL["kernel_twin"], atol=TOL["kernel_twin"])
        assert r[2] == f[2]
    assert sum(len(r) == 3 and not r[2] for r in ref) >= 5  # frames tracked in windows
    assert len(ref[-1]) == 2  # the loss was raised alike
