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
