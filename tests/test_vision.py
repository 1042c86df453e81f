"""Tests of the vision layer: rendering, blob detection/tracking, disc-centroid bias, KLT.

Every test is seeded and checks numbers against an analytic ground truth: the exact image
ellipse of each 3-D disc (its centre is the area centroid), the exact projection of the disc
centre, and, for KLT, the projection of the 3-D surface point seen at each feature.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import DOT_RADIUS, TOL, dot_target, target_pose, vision_camera

from tfvs_cli.geometry import so3_exp, transform_points
from tfvs_cli.vision.blobs import (
    BlobTracker,
    FeatureLossError,
    _hungarian,
    detect_blobs,
    find_blobs,
)
from tfvs_cli.vision.conics import (
    centre_projection_from_conic,
    conic_centres,
    conic_from_moments,
    correct_centroid_bias,
    disc_centres_camera,
    disc_centroid_bias,
    disc_from_conic,
    disc_image_conics,
    ellipse_area,
    plane_basis,
    projected_disc_centroids,
)
from tfvs_cli.vision.klt import KLTTracker, select_features
from tfvs_cli.vision.render import (
    TexturedPlane,
    backproject_to_surfaces,
    dot_coverage,
    make_box_target,
    make_random_texture,
    render_dots,
    render_textured,
)
from tfvs_cli.vision.windows import merge_windows

# The scene (conftest): dot_target() seen by vision_camera() from target_pose(rng); the
# tolerances are conftest's TOL.


def interior(camera, uv, margin=25.0):
    return camera.border_distance(uv) > margin


def nearest(truth, found):
    d = np.linalg.norm(truth[:, None, :] - found[None, :, :], axis=2)
    return found[np.argmin(d, axis=1)], np.argmin(d, axis=1)


# --------------------------------------------------------------------------------------------
# Conics and rendering
# --------------------------------------------------------------------------------------------


def test_conic_passes_through_projected_rim():
    cam, (C, N) = vision_camera(), dot_target()
    rng = np.random.default_rng(0)
    for _ in range(10):
        R, t = target_pose(rng)
        S, valid = disc_image_conics(cam, R, t, C, N, DOT_RADIUS)
        assert valid.all()
        C_c = transform_points(R, t, C)
        e1, e2 = plane_basis(N @ R.T)
        th = np.linspace(0, 2 * np.pi, 17)
        for k in range(len(C)):
            rim = C_c[k] + DOT_RADIUS * (np.cos(th)[:, None] * e1[k] + np.sin(th)[:, None] * e2[k])
            p = np.column_stack([cam.normalized_to_pixels(rim / rim[:, 2:3]), np.ones(len(th))])
            val = np.einsum("ni,ij,nj->n", p, S[k], p)
            # S has unit-trace 2x2 block: the value is ~ px^2 / a^2, so 1e-9 is exact.
            assert np.abs(val).max() < 1e-9
            assert p[0] @ S[k] @ p[0] == pytest.approx(0.0, abs=1e-9)
        # The disc centre's image is inside its ellipse.
        _, uv, _ = cam.project(R, t, C)
        ph = np.column_stack([uv, np.ones(len(uv))])
        assert np.all(np.einsum("ni,nij,nj->n", ph, S, ph) < 0)


def test_supersampled_coverage_matches_analytic_ellipse():
    """Area and centroid of the rendered coverage equal the analytic ellipse's; the OpenCV
    LINE_AA polygon is measurably worse (it is kept only for comparison)."""
    cam, (C, N) = vision_camera(), dot_target()
    rng = np.random.default_rng(1)
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    err = {"supersample": [], "polygon": []}
    area_err = []
    for _ in range(4):
        R, t = target_pose(rng)
        S, _ = disc_image_conics(cam, R, t, C, N, DOT_RADIUS)
        cen, area = conic_centres(S), ellipse_area(S)
        for k in np.flatnonzero(interior(cam, cen))[:4]:
            for method in err:
                cov = dot_coverage(cam, R, t, C[k:k + 1], N[k:k + 1], DOT_RADIUS, method=method)
                a = cov.sum()
                c = np.array([(cov * uu).sum(), (cov * vv).sum()]) / a
                err[method].append(np.linalg.norm(c - cen[k]))
                if method == "supersample":
                    area_err.append(abs(a / area[k] - 1.0))
    assert max(area_err) < TOL["coverage_area_rel"]
    assert max(err["supersample"]) < 0.01
    assert np.mean(err["polygon"]) > 3 * np.mean(err["supersample"])


def test_render_dots_basic_properties():
    cam, (C, N) = vision_camera(), dot_target()
    R, t = np.eye(3), np.array([0.0, 0.0, 0.6])
    img = render_dots(cam, R, t, C, N, DOT_RADIUS)
    assert img.dtype == np.uint8 and img.shape == (480, 640)
    assert img.max() == 255 and img.min() == 0
    # Deterministic noise from the Generator, and nothing random without it.
    kw = dict(noise_std=3.0, background_level=128.0)  # mid-grey: no clipping at 255
    a = render_dots(cam, R, t, C, N, DOT_RADIUS, rng=np.random.default_rng(5), **kw)
    b = render_dots(cam, R, t, C, N, DOT_RADIUS, rng=np.random.default_rng(5), **kw)
    clean = render_dots(cam, R, t, C, N, DOT_RADIUS, background_level=128.0)
    assert np.array_equal(a, b) and not np.array_equal(a, clean)
    d = a.astype(float) - clean
    assert abs(d[clean == 128].mean()) < 0.05 and d[clean == 128].std() == pytest.approx(3, 0.02)
    with pytest.raises(ValueError):
        render_dots(cam, R, t, C, N, DOT_RADIUS, noise_std=1.0)
    # Discs behind the camera are not drawn; a disc across the border is clipped.
    behind = render_dots(cam, R, np.array([0.0, 0.0, -0.6]), C, N, DOT_RADIUS)
    assert behind.min() == 255
    t_edge = np.array([(2.0 - 320.0) * 0.6 / 800.0 - C[0, 0], -C[0, 1], 0.6])  # u = 2 px
    edge = render_dots(cam, R, t_edge, C[:1], N[:1], DOT_RADIUS)
    assert edge[240, 0] == 0 and edge[240, 25] == 255  # the dot is cut by the left border
    # Back-face culling is opt-in.
    culled = render_dots(cam, R, t, C, -N, DOT_RADIUS, cull_back_faces=True)
    assert culled.min() == 255
    # A textured background shows around the dots.
    bg = np.full((480, 640), 100.0)
    on_bg = render_dots(cam, R, t, C, N, DOT_RADIUS, background=bg)
    assert on_bg[0, 0] == 100 and on_bg.min() == 0


# --------------------------------------------------------------------------------------------
# Blob detection and the centroid bias
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("noise, blur", [(0.0, 0.0), (2.0, 0.0), (2.0, 0.8)])
def test_detected_centroids_match_analytic_ellipse_centres(noise, blur):
    cam, (C, N) = vision_camera(), dot_target()
    rng = np.random.default_rng(2)
    err, err_bin = [], []
    for _ in range(12):
        R, t = target_pose(rng)
        truth = projected_disc_centroids(cam, R, t, C, N, DOT_RADIUS)
        ok = interior(cam, truth)
        img = render_dots(cam, R, t, C, N, DOT_RADIUS, noise_std=noise, blur_sigma_px=blur, rng=rng)
        blobs = find_blobs(img, margin_px=4)
        assert len(blobs) == len(C)
        found, idx = nearest(truth[ok], blobs.centroids)
        err.append(np.linalg.norm(found - truth[ok], axis=1))
        err_bin.append(np.linalg.norm(blobs.binary_centroids[idx] - truth[ok], axis=1))
    err, err_bin = np.concatenate(err), np.concatenate(err_bin)
    assert err.mean() < TOL["centroid_mean"]
    assert err.max() < TOL["centroid_max"]
    # Intensity weighting is what makes it sub-pixel: binary centroids are ~10x worse.
    assert err_bin.mean() > 5 * err.mean()


def test_detect_blobs_rejects_spurious_blobs():
    cam, (C, N) = vision_camera(), dot_target()
    R, t = np.eye(3), np.array([0.0, 0.0, 0.6])
    img = render_dots(cam, R, t, C, N, DOT_RADIUS)
    img[10:12, 10:12] = 0  # 4 px speck: too small
    img[400:403, 20:300] = 0  # a line: not round
    img[30:200, 560:630] = 0  # a big rectangle: too large
    cen, areas = detect_blobs(img, max_area_px=5000)
    assert len(cen) == 9
    truth = projected_disc_centroids(cam, R, t, C, N, DOT_RADIUS)
    found, idx = nearest(truth, cen)
    assert np.linalg.norm(found - truth, axis=1).max() < TOL["centroid_max"]
    true_area = ellipse_area(disc_image_conics(cam, R, t, C, N, DOT_RADIUS)[0])
    assert np.all(np.abs(areas[idx] / true_area - 1) < 0.02)  # thresholded pixel count
    # A blank noisy image has no blobs (Otsu alone would split the noise in two).
    noisy = render_dots(cam, R, t, C[:0], N[:0], DOT_RADIUS, noise_std=3.0,
                        rng=np.random.default_rng(0))
    assert len(detect_blobs(noisy)[0]) == 0


def test_disc_from_conic_and_pole_polar_are_exact():
    cam, (C, N) = vision_camera(), dot_target()
    rng = np.random.default_rng(3)
    for _ in range(10):
        R, t = target_pose(rng)
        S, _ = disc_image_conics(cam, R, t, C, N, DOT_RADIUS)
        C_c, n_c = disc_centres_camera(R, t, C, N)
        _, uv, _ = cam.project(R, t, C)
        for k in range(len(C)):
            centres, normals = disc_from_conic(cam, S[k], DOT_RADIUS)
            i = int(np.argmax(np.abs(normals @ n_c[k])))
            np.testing.assert_allclose(centres[i], C_c[k], atol=1e-9)
            np.testing.assert_allclose(normals[i], n_c[k], atol=1e-9)  # faces the camera
            np.testing.assert_allclose(centre_projection_from_conic(cam, S[k], n_c[k]), uv[k],
                                       atol=1e-9)


def test_centroid_bias_matches_disc_centroid_bias_and_is_corrected():
    """Detected centroid - projected centre == disc_centroid_bias; the correction from the
    blob moments alone (shared-normal consensus, or a hint 5 deg off) brings the error down
    to the detection noise."""
    cam, (C, N) = vision_camera(), dot_target()
    rng = np.random.default_rng(4)
    raw, resid, corr, corr_hint, bias_all = [], [], [], [], []
    for _ in range(12):
        R, t = target_pose(rng)
        bias = disc_centroid_bias(cam, R, t, C, N, DOT_RADIUS)
        _, uv, _ = cam.project(R, t, C)
        ok = interior(cam, uv)
        img = render_dots(cam, R, t, C, N, DOT_RADIUS, noise_std=2.0, rng=rng)
        blobs = find_blobs(img)
        found, idx = nearest(uv[ok] + bias[ok], blobs.centroids)
        resid.append(np.linalg.norm((found - uv[ok]) - bias[ok], axis=1))
        raw.append(np.linalg.norm(found - uv[ok], axis=1))
        bias_all.append(np.linalg.norm(bias[ok], axis=1))
        fixed = correct_centroid_bias(cam, found, blobs.covariances[idx])
        corr.append(np.linalg.norm(fixed - uv[ok], axis=1))
        _, n_c = disc_centres_camera(R, t, C, N)
        hint = n_c[ok] @ so3_exp(rng.normal(size=3) * 0.05).T  # ~5 deg off
        fixed = correct_centroid_bias(cam, found, blobs.covariances[idx], hint)
        corr_hint.append(np.linalg.norm(fixed - uv[ok], axis=1))
    raw, resid, corr, corr_hint = map(np.concatenate, (raw, resid, corr, corr_hint))
    bias_all = np.concatenate(bias_all)
    assert bias_all.max() > 0.15 and bias_all.mean() > 0.05  # the bias is real...
    assert resid.max() < TOL["bias_match"]  # ...exactly what disc_centroid_bias says...
    assert corr.max() < TOL["corrected_centre"]  # ...and removable from the image alone
    assert corr_hint.max() < TOL["corrected_centre"]
    assert raw.mean() > 5 * corr.mean()


def test_conic_from_moments_of_filled_ellipse():
    # Exact moments of an ellipse: covariance = M^-1 / 4.
    M = np.array([[0.01, 0.002], [0.002, 0.02]])
    c = np.array([100.0, 50.0])
    S = conic_from_moments(c, np.linalg.inv(M) / 4 + np.eye(2) / 12)
    np.testing.assert_allclose(conic_centres(S), c, atol=1e-12)
    assert ellipse_area(S[None])[0] == pytest.approx(np.pi / np.sqrt(np.linalg.det(M)))



def test_array_dataclasses_compare_by_identity():
    """BlobSet and TexturedPlane hold arrays: == is identity and never raises."""
    import copy

    cam, (C, N) = vision_camera(), dot_target()
    blobs = find_blobs(render_dots(cam, np.eye(3), [0.0, 0.0, 0.6], C, N, DOT_RADIUS))
    plane = make_box_target(np.random.default_rng(0), texels=32)[0]
    for obj in (blobs, plane):
        assert obj == obj
        assert (obj == copy.copy(obj)) is False
        assert (obj == copy.deepcopy(obj)) is False
        assert len({obj, obj}) == 1


def test_conic_maths_has_one_home():
    """blobs and render import the conic maths from conics (no copies)."""
    from tfvs_cli.vision import blobs, conics, render

    assert render.disc_image_conics is conics.disc_image_conics
    assert render.plane_basis is conics.plane_basis
    for name in ("disc_centroid_bias", "projected_disc_centroids", "conic_centres",
                 "ellipse_area", "conic_from_moments", "disc_from_conic",
                 "centre_projection_from_conic", "correct_centroid_bias"):
        assert not hasattr(blobs, name) and not hasattr(render, name), name


# --------------------------------------------------------------------------------------------
# Blob tracking
# --------------------------------------------------------------------------------------------


def test_hungarian_is_optimal():
    rng = np.random.default_rng(5)
    for _ in range(50):
        n = int(rng.integers(1, 5))
        m = int(rng.integers(n, 6))
        c = rng.random((n, m))
        col = _hungarian(c)
        best = min(sum(c[i, p[i]] for i in range(n))
                   for p in itertools.permutations(range(m), n))
        assert len(set(col)) == n
        assert c[np.arange(n), col].sum() == pytest.approx(best)


def sequence_pose(s: float):
    """A smooth camera path (s in [0, 1]): ~15 deg of rotation and 10 cm of translation."""
    R = so3_exp([0.15 - 0.25 * s, -0.2 + 0.3 * s, 0.1 + 0.25 * s])
    t = np.array([0.03 - 0.06 * s, -0.02 + 0.04 * s * s, 0.65 - 0.15 * s])
    return R, t


def test_blob_tracker_keeps_identities_through_a_sequence():
    cam, (C, N) = vision_camera(), dot_target()
    rng = np.random.default_rng(6)
    uv0 = projected_disc_centroids(cam, *sequence_pose(0.0), C, N, DOT_RADIUS)
    # Start from the rough centre projections, as a user click would.
    tracker = BlobTracker(uv0 + rng.normal(0, 1.0, uv0.shape))
    errs = []
    for k in range(60):
        R, t = sequence_pose(k / 59)
        truth = projected_disc_centroids(cam, R, t, C, N, DOT_RADIUS)
        assert interior(cam, truth).all()
        img = render_dots(cam, R, t, C, N, DOT_RADIUS, noise_std=2.0, rng=rng)
        uv = tracker.update(img)
        errs.append(np.linalg.norm(uv - truth, axis=1))
    errs = np.array(errs)
    assert errs.max() < TOL["track_max"]
    assert tracker.frame == 60 and np.all(tracker.last_areas > 100)


def test_blob_tracker_ignores_a_spurious_blob_near_a_dot():
    cam, (C, N) = vision_camera(), dot_target()
    R, t = np.eye(3), np.array([0.0, 0.0, 0.6])
    truth = projected_disc_centroids(cam, R, t, C, N, DOT_RADIUS)
    tracker = BlobTracker(truth)
    tracker.update(render_dots(cam, R, t, C, N, DOT_RADIUS))
    img = render_dots(cam, R, t, C, N, DOT_RADIUS)
    u, v = np.rint(truth[4] + [22, 0]).astype(int)
    img[v - 2:v + 3, u - 2:u + 3] = 0  # 25 px^2 round-ish blob, passes the detector...
    assert len(detect_blobs(img)[0]) == 10
    uv = tracker.update(img)  # ...but is far smaller than dot 4: not taken
    assert np.linalg.norm(uv - truth, axis=1).max() < TOL["centroid_max"]
    # Dot 4 vanishes and only the speck is left near it: loss, not a silent swap.
    C2 = np.delete(C, 4, axis=0)
    img = render_dots(cam, R, t, C2, N[:8], DOT_RADIUS)
    img[v - 2:v + 3, u - 2:u + 3] = 0
    with pytest.raises(FeatureLossError) as exc:
        tracker.update(img)
    assert exc.value.indices == [4] and "dot 4" in str(exc.value)
    assert "disappeared" in exc.value.reasons[0]


def test_blob_tracker_raises_when_a_dot_leaves_the_image():
    cam, (C, N) = vision_camera(), dot_target()
    R = np.eye(3)
    tracker = BlobTracker(projected_disc_centroids(cam, R, [0.0, 0.0, 0.6], C, N, DOT_RADIUS))
    with pytest.raises(FeatureLossError) as exc:
        for k in range(200):  # the scene slides right: the rightmost column exits first
            t = np.array([0.004 * k, 0.0, 0.6])
            truth = projected_disc_centroids(cam, R, t, C, N, DOT_RADIUS)
            tracker.update(render_dots(cam, R, t, C, N, DOT_RADIUS))
            assert np.linalg.norm(tracker.uv - truth, axis=1).max() < TOL["centroid_max"]
    err = exc.value
    right = np.argmax(truth[:, 0])
    assert right in err.indices
    assert all(truth[i, 0] > 600 for i in err.indices)
    assert "left the image" in str(err) or "border" in str(err)
    assert f"dot {right}" in str(err)


@pytest.mark.parametrize("min_circularity, gate, symptom", [(0.5, 15.0, "blob count dropped"),
                                                             (0.3, 30.0, "blob area")])
def test_blob_tracker_raises_when_two_dots_merge(min_circularity, gate, symptom):
    """Two touching dots form a peanut-shaped blob: rejected as not round (count drop), or,
    with a lax circularity and a wide gate, matched with twice the area (area jump). Both are
    reported as a merge."""
    cam, (C, N) = vision_camera(), dot_target()
    R, t = np.eye(3), np.array([0.0, 0.0, 0.6])
    C = C.copy()
    C[:, 2] = 0.0  # same depth so that the two dots meet in the image
    tracker = BlobTracker(projected_disc_centroids(cam, R, t, C, N, DOT_RADIUS),
                          max_jump_px=gate, min_circularity=min_circularity)
    with pytest.raises(FeatureLossError) as exc:
        for _ in range(60):  # dot 1 slides onto dot 0
            C[1, 0] -= 0.002
            tracker.update(render_dots(cam, R, t, C, N, DOT_RADIUS))
    err = exc.value
    assert set(err.indices) <= {0, 1} and err.indices
    assert "merged with dot(s)" in str(err) and symptom in str(err)
    # It was raised when the dots first touched, not later.
    assert abs(C[1, 0] - C[0, 0]) > 1.8 * DOT_RADIUS


# --------------------------------------------------------------------------------------------
# Textured target and KLT
# --------------------------------------------------------------------------------------------


def test_textured_render_depth_order_and_backprojection():
    cam = vision_camera()
    rng = np.random.default_rng(7)
    far = TexturedPlane(np.full((64, 64), 50, np.uint8), [-0.5, -0.5, 0.2], [1, 0, 0], [0, 1, 0],
                        1.0)
    near = TexturedPlane(np.full((64, 64), 200, np.uint8), [-0.05, -0.05, 0.0], [1, 0, 0],
                         [0, 1, 0], 0.1)
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    for order in ([far, near], [near, far]):  # the list order does not matter
        img = render_textured(cam, R, t, order)
        assert img[240, 320] == 200 and img[20, 20] == 50
    img = render_textured(cam, R, t, [near], background_level=255)
    assert img[20, 20] == 255
    # Behind the camera: nothing.
    assert render_textured(cam, R, [0, 0, -0.5], [far, near]).min() == 255
    # Back-projection returns the nearest face and round-trips.
    surfaces = make_box_target(rng)
    R, t = so3_exp([0.1, -0.15, 0.05]), np.array([0.0, 0.0, 0.6])
    uv = rng.uniform([0, 0], [639, 479], size=(200, 2))
    X, face = backproject_to_surfaces(cam, R, t, surfaces, uv)
    hit = face >= 0
    assert hit.mean() > 0.5
    np.testing.assert_allclose(cam.project(R, t, X[hit])[1], uv[hit], atol=1e-9)
    assert np.isnan(X[~hit]).all()
    tex = make_random_texture(np.random.default_rng(1), (32, 32))
    assert np.array_equal(tex, make_random_texture(np.random.default_rng(1), (32, 32)))


def klt_pose(s: float):
    """Camera path over the box target: ~10 deg rotation, 8 cm approach (s in [0, 1])."""
    R = so3_exp([0.1 - 0.1 * s, -0.15 + 0.2 * s, 0.05 + 0.15 * s])
    t = np.array([0.03 * s, -0.02 * s, 0.6 - 0.08 * s])
    return R, t


def test_klt_tracks_textured_sequence_with_known_motion():
    cam = vision_camera()
    surfaces = make_box_target(np.random.default_rng(8))
    rng = np.random.default_rng(9)
    n_frames = 30
    img = render_textured(cam, *klt_pose(0.0), surfaces, noise_std=2.0, rng=rng)
    pts = select_features(img, 60, min_distance_px=20)
    assert len(pts) == 60 and interior(cam, pts, 9).all()
    X, face = backproject_to_surfaces(cam, *klt_pose(0.0), surfaces, pts)
    # Corners of the target's outline against the background have no surface point: drop.
    pts, X = pts[face >= 0], X[face >= 0]
    assert len(pts) > 40
    refined, plain = KLTTracker(img, pts), KLTTracker(img, pts, refine=None)
    for k in range(1, n_frames + 1):
        R, t = klt_pose(k / n_frames)
        img = render_textured(cam, R, t, surfaces, noise_std=2.0, rng=rng)
        uv, st = refined.update(img)
        uv_plain, st_plain = plain.update(img)
    truth = cam.project(R, t, X)[1]
    e = np.linalg.norm(uv - truth, axis=1)[st]
    e_plain = np.linalg.norm(uv_plain - truth, axis=1)[st_plain]
    assert st.mean() > 0.7
    assert np.median(e) < TOL["klt_median"]
    assert np.isnan(uv[~st]).all()
    # Frame-to-frame translational LK drifts under rotation and zoom; the refinement doesn't.
    assert np.median(e_plain) > 3 * np.median(e)


def test_klt_flags_lost_points_and_never_revives_them():
    cam = vision_camera()
    surfaces = make_box_target(np.random.default_rng(10))
    R = np.eye(3)
    img = render_textured(cam, R, [0.0, 0.0, 0.6], surfaces)
    pts = select_features(img, 40, min_distance_px=20)
    klt = KLTTracker(img, pts)
    lost_before = np.zeros(len(pts), bool)
    for k in range(1, 25):  # slide the scene right: points leave through the right border
        t = np.array([0.006 * k, 0.0, 0.6])
        uv, st = klt.update(render_textured(cam, R, t, surfaces))
        assert not np.any(st & lost_before)  # lost points stay lost
        lost_before |= ~st
        truth = cam.project(R, t, backproject_to_surfaces(cam, R, [0, 0, 0.6], surfaces,
                                                          pts)[0])[1]
        assert np.all(uv[~st] != uv[~st])  # NaN
        near_border = truth[:, 0] > cam.width - 3
        assert not np.any(st & near_border)
        if st.any():  # survivors are where they should be: never swapped
            assert np.nanmax(np.linalg.norm(uv[st] - truth[st], axis=1)) < 0.5
    assert lost_before.sum() >= 10


# --------------------------------------------------------------------------------------------
# Fast image mode: windowed rendering and tracking, compiled kernels (tfvs_cli.vision.kernels)
# --------------------------------------------------------------------------------------------


def random_dot_view(rng: np.random.Generator):
    """A seeded view for the fast-path tests: the camera (odd sizes too, so that the windows
    meet OpenCV's non-vectorised tail columns), a pose that may push dots across the border,
    the dot radius, the blur and the noise."""
    W, H = (int(rng.choice([640, 642, 333])), int(rng.choice([480, 481, 250])))
    f = 800.0 * W / 640
    cam = vision_camera().from_params(f, f, W / 2 + rng.uniform(-80, 80),
                                      H / 2 + rng.uniform(-80, 80), W, H)
    R, t = target_pose(rng, tilt=0.4)
    return (cam, R, t, rng.uniform(0.008, 0.03), float(rng.choice([0.0, 0.8, 1.3, 2.0])),
            float(rng.choice([0.0, 2.0])))


def test_windowed_render_equals_the_full_render_bit_for_bit():
    """region="dots" (composite and blur around the dots only) gives the very image of
    region="full", over seeded views with dots across the border, overlapping discs and blur
    up to 2 px; so no centroid can differ."""
    rng = np.random.default_rng(41)
    C, N = dot_target()
    n_clipped = n_overlap = 0
    for trial in range(30):
        cam, R, t, radius, blur, noise = random_dot_view(rng)
        CC = C.copy()
        if trial % 3 == 0:  # dot 1 over dot 0: overlapping discs and merged windows
            CC[1] = C[0] + [0.8 * radius, 0.3 * radius, -0.001]
            n_overlap += 1
        images = [render_dots(cam, R, t, CC, N, radius, blur_sigma_px=blur, noise_std=noise,
                              rng=np.random.default_rng(trial), region=region)
                  for region in ("dots", "full")]
        np.testing.assert_array_equal(images[0], images[1])
        uv = projected_disc_centroids(cam, R, t, CC, N, radius)
        n_clipped += int((~cam.in_image(uv, margin=radius * cam.K[0, 0] / t[2])).any())
    assert n_clipped >= 3 and n_overlap == 10  # the cases this test is for did occur


def test_sensor_noise_draws_once_from_the_generator():
    """The noise field comes from cv2.randn seeded by one integer drawn from the Generator:
    the same state gives the same field, the Generator advances by exactly that draw, and the
    field is standard normal."""
    from tfvs_cli.vision.render import sensor_noise

    a = sensor_noise((480, 640), np.random.default_rng(3))
    b = sensor_noise((480, 640), np.random.default_rng(3))
    c = sensor_noise((480, 640), np.random.default_rng(4))
    assert a.dtype == np.float32 and np.array_equal(a, b) and not np.array_equal(a, c)
    used, fresh = np.random.default_rng(9), np.random.default_rng(9)
    sensor_noise((10, 10), used)
    fresh.integers(0, 2**31 - 1)
    assert used.bit_generator.state == fresh.bit_generator.state
    assert abs(a.mean()) < 0.01 and a.std() == pytest.approx(1.0, abs=0.01)


def test_compiled_kernels_match_their_numpy_twins():
    from tfvs_cli import jit
    from tfvs_cli.vision import kernels
    from tfvs_cli.vision.blobs import _moments_numpy
    from tfvs_cli.vision.render import _coverage_supersample_numpy, _quantize_numpy

    if not jit.available():
        pytest.skip("compiled kernels off (numba missing or TFVS_JIT=0)")
    rng = np.random.default_rng(17)
    worst = 0.0
    for _ in range(40):  # random ellipses, boxes partly off the ellipse
        L = rng.normal(0, 1, (2, 2)) + np.diag(rng.uniform(2, 25, 2))
        M = np.linalg.inv(L @ L.T)
        x0 = rng.uniform(20, 60, 2)
        u0, v0 = int(rng.integers(0, 30)), int(rng.integers(0, 30))
        u1, v1 = u0 + int(rng.integers(1, 60)), v0 + int(rng.integers(1, 60))
        samples = int(rng.choice([4, 8]))
        a = kernels.coverage_kernel(M[0, 0], M[0, 1], M[1, 1], x0[0], x0[1], u0, u1, v0, v1,
                                    samples)
        b = _coverage_supersample_numpy(M, x0, u0, u1, v0, v1, samples)
        assert a.shape == b.shape
        worst = max(worst, np.abs(a - b).max())
    assert worst <= TOL["kernel_twin"]
    for k in range(40):  # random ROIs, labels and dilations; intensity, binary, empty ring
        h, w = (int(v) for v in rng.integers(3, 40, 2))
        img = rng.integers(0, 256, (h, w)).astype(np.uint8)
        labels = rng.choice([0, 1, 2], (h, w), p=[0.5, 0.4, 0.1]).astype(np.int32)
        win = (rng.random((h, w)) < 0.6).astype(np.uint8)
        ring_disc = (win | (rng.random((h, w)) < 0.5)).astype(np.uint8) if k % 5 else win
        args = (img, labels, 1, win, ring_disc, int(rng.integers(0, 600)),
                int(rng.integers(0, 400)), 255.0, float(rng.choice([1.0, -1.0])),
                bool(k % 4 == 0))
        a, b = np.array(kernels.moments_kernel(*args)), np.array(_moments_numpy(*args))
        if b[0] <= 0:
            assert a[0] <= 0
            continue
        np.testing.assert_allclose(a, b, rtol=TOL["kernel_twin"], atol=TOL["kernel_twin"])
    B = rng.uniform(-20, 275, (50, 70)).astype(np.float32)
    Nz = rng.standard_normal((50, 70), dtype=np.float32)
    out = kernels.quantize_kernel(B, Nz, np.float32(2.5), np.empty((50, 70), np.uint8))
    np.testing.assert_array_equal(out, _quantize_numpy(B, Nz, np.float32(2.5)))


def track_both(images, uv0, **kwargs):
    """Windowed and full-image trackers over the same images: their positions, the frames the
    windowed one detected in full, and the loss each raised (None if none)."""
    out = []
    for windowed in (True, False):
        tracker = BlobTracker(uv0, windowed=windowed, **kwargs)
        uvs, full, losses = [], [], []
        for img in images:
            try:
                uvs.append(tracker.update(img))
                full.append(tracker.last_full_frame)
                losses.append(None)
            except FeatureLossError as exc:
                uvs.append(np.full_like(uv0, np.nan))
                full.append(True)
                losses.append((exc.indices, exc.reasons))
        out.append((np.array(uvs), full, losses))
    return out


def test_windowed_tracking_equals_full_image_tracking():
    """Over seeded paths (noise 2, blur 0.8), with dots near the border, overlapping windows
    (close dots) and a dot lost for one frame then found again, the windowed tracker returns
    the positions of full-image detection (within TOL["fast_vs_full"]; measured 0.0) and
    raises the same loss."""
    rng = np.random.default_rng(23)
    cam, (C, N) = vision_camera(), dot_target()
    checked = windowed_frames = 0
    for case in ("smooth", "border", "close", "lost"):
        CC = C * ([0.45, 0.45, 1.0] if case == "close" else 1.0)
        R0 = so3_exp(rng.uniform(-0.08, 0.08, 3))
        t0 = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.6])
        if case == "border":  # the rightmost dots slide onto the border
            R0, t0 = np.eye(3), np.array([0.125, 0.0, 0.6])
        images, truth = [], []
        for k in range(12):
            R = so3_exp([0.004 * k, -0.003 * k, 0.002 * k]) @ R0
            t = t0 + [0.0015 * k, -0.001 * k, 0.0]
            img = render_dots(cam, R, t, CC, N, DOT_RADIUS, blur_sigma_px=0.8, noise_std=2.0,
                              rng=rng)
            truth.append(projected_disc_centroids(cam, R, t, CC, N, DOT_RADIUS))
            if case == "lost" and k == 6:  # dot 4 hidden for one frame
                u, v = np.rint(truth[-1][4]).astype(int)
                img[v - 25:v + 26, u - 25:u + 26] = 255
            images.append(img)
        (uv_w, full_w, loss_w), (uv_f, _, loss_f) = track_both(images, truth[0])
        assert loss_w == loss_f
        ok = ~np.isnan(uv_f[:, 0, 0])
        assert np.abs(uv_w[ok] - uv_f[ok]).max() <= TOL["fast_vs_full"]
        assert np.abs(uv_f[ok] - np.array(truth)[ok]).max() < TOL["track_max"]
        checked += int(ok.sum())
        windowed_frames += full_w.count(False)
        if case == "lost":
            assert loss_f[6] is not None and loss_f[6][0] == [4]
            assert "disappeared" in loss_f[6][1][0]
            assert full_w[6] and ok[7:].all()  # re-detected in full, then found again
            assert not all(full_w[8:])  # and tracked in windows again
        if case == "border":  # tracked to within 25 px of the border, then lost there alike
            assert cam.border_distance(np.array(truth)[ok]).min() < 25
            assert loss_f[-1] is not None and "image border" in loss_f[-1][1][0]
        if case == "close":  # neighbours' windows overlap, so they were merged
            tracker = BlobTracker(truth[0])
            tracker.update(images[0])
            wins = tracker.windows(tracker.predict())
            assert len(merge_windows(wins, cam.width, cam.height)) < len(wins)
    assert checked >= 40 and windowed_frames >= 30  # the windowed path did the work


def test_threshold_equals_opencv_otsu_and_the_given_level_rule():
    """Otsu's threshold from the histogram (kernel and twin) is cv2.threshold's, on random,
    bimodal and rendered images; a given level keeps ``img < level`` (dark) and
    ``img > level`` (bright)."""
    import cv2

    from tfvs_cli import jit
    from tfvs_cli.vision.blobs import _FLT_EPSILON, _otsu_numpy, _threshold
    from tfvs_cli.vision.kernels import otsu_kernel

    rng = np.random.default_rng(29)
    cam, (C, N) = vision_camera(), dot_target()
    images = [render_dots(cam, *target_pose(rng), C, N, DOT_RADIUS, blur_sigma_px=0.8,
                          noise_std=2.0, rng=rng) for _ in range(5)]
    for _ in range(60):
        h, w = (int(v) for v in rng.integers(5, 200, 2))
        img = np.clip(rng.normal(rng.uniform(60, 200), rng.uniform(5, 60), (h, w)), 0, 255)
        img[: h // int(rng.integers(2, 6))] = rng.integers(0, 256)
        images.append(img.astype(np.uint8))
    for img in images:
        expected, _ = cv2.threshold(img, 0, 1, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
        hist = np.bincount(img.ravel(), minlength=256).astype(np.int64)
        assert _otsu_numpy(hist, _FLT_EPSILON) == expected
        if jit.available():
            assert otsu_kernel(hist, _FLT_EPSILON) == expected
        assert _threshold(img, None, True, 0.0).value == expected
    img = images[-1]
    for level in (-3.0, 0.0, 99.5, 100.0, 254.2, 255.0, 300.0):
        np.testing.assert_array_equal(_threshold(img, level, True, 40.0).mask(img),
                                      img < level)
        np.testing.assert_array_equal(_threshold(img, level, False, 40.0).mask(img),
                                      img > level)


def test_compiled_face_compositing_matches_its_numpy_twin():
    """The textured renderer's per-pixel painter (kernel) equals the numpy twin on random
    faces, with depth ties (two faces on one plane), faces partly behind the camera and
    zero coverage, and on the box target through render_textured."""
    from tfvs_cli import jit
    from tfvs_cli.vision.kernels import composite_faces_kernel
    from tfvs_cli.vision.render import MIN_DEPTH, _composite_faces_numpy

    if not jit.available():
        pytest.skip("compiled kernels off (numba missing or TFVS_JIT=0)")
    rng = np.random.default_rng(31)
    H, W = 37, 53
    for F in (1, 2, 3, 4):
        abc = rng.normal(0, 1, (F, 3)).astype(np.float32) * [0.01, 0.01, 2.0]
        abc[-1] = abc[0]  # a tie in depth everywhere (the lower index wins)
        abc = abc.astype(np.float32)
        colors = rng.uniform(0, 255, (F, H, W)).astype(np.float32)
        alphas = np.clip(rng.uniform(-0.5, 1.5, (F, H, W)), 0, 1).astype(np.float32)
        a = composite_faces_kernel(abc, colors, alphas, np.float32(200), np.float32(MIN_DEPTH))
        b = _composite_faces_numpy(abc, list(colors), list(alphas), np.float32(200), H, W)
        assert np.abs(a.astype(float) - b).max() <= TOL["kernel_twin"]
    cam, surfaces = vision_camera(), make_box_target(np.random.default_rng(1))
    for k in range(3):
        R, t = so3_exp([0.1 * k, -0.2, 0.05]), np.array([0.01 * k, 0.0, 0.5])
        fast = render_textured(cam, R, t, surfaces, as_float=True)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(jit, "available", lambda: False)
            twin = render_textured(cam, R, t, surfaces, as_float=True)
        assert np.abs(fast - twin).max() <= TOL["kernel_twin"]
