import numpy as np
import pytest

from tfvs_cli import geometry as g


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def test_skew_vee_roundtrip_and_cross(rng):
    for _ in range(50):
        x, y = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(g.skew(x) @ y, np.cross(x, y), atol=1e-15)
        np.testing.assert_array_equal(g.vee(g.skew(x)), x)
    X = rng.normal(size=(7, 3))
    np.testing.assert_array_equal(g.vee(g.skew(X)), X)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-3, 0.5, 2.0, np.pi - 1e-3,
                                   np.pi - 1e-7, np.pi - 1e-10, np.pi])
def test_so3_exp_log_roundtrip(rng, angle):
    for _ in range(20):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        w = angle * u
        R = g.so3_exp(w)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
        w2 = g.so3_log(R)
        if angle < np.pi - 1e-6:
            np.testing.assert_allclose(w2, w, atol=1e-9 * max(1, angle), rtol=0)
        else:  # at pi, u and -u are the same rotation
            np.testing.assert_allclose(g.so3_exp(w2), R, atol=1e-12)
            assert np.linalg.norm(w2) == pytest.approx(angle, abs=1e-9)


def test_so3_exp_matches_series_near_zero():
    w = np.array([1e-8, -2e-8, 3e-8])
    np.testing.assert_allclose(g.so3_exp(w), np.eye(3) + g.skew(w), atol=1e-15)


def test_se3_exp_is_constant_twist_flow(rng):
    # d/dt w_T_c = w_T_c [xi]^ : integrate with tiny Euler-like steps of the exact exp
    for _ in range(10):
        xi = rng.normal(size=6)
        T = g.se3_exp(xi)
        n = 2000
        Tn = np.eye(4)
        step = g.se3_exp(xi / n)
        for _ in range(n):
            Tn = Tn @ step
        np.testing.assert_allclose(Tn, T, atol=1e-10)
        # first-order check of the generator
        h = 1e-7
        D = (g.se3_exp(h * xi) - np.eye(4)) / h
        np.testing.assert_allclose(D[:3, :3], g.skew(xi[3:]), atol=1e-6)
        np.testing.assert_allclose(D[:3, 3], xi[:3], atol=1e-6)


def test_se3_inverse_compose(rng):
    for _ in range(20):
        T = g.make_T(g.so3_exp(rng.normal(size=3)), rng.normal(size=3))
        np.testing.assert_allclose(g.se3_compose(T, g.se3_inverse(T)), np.eye(4), atol=1e-14)


def test_rpy_roundtrip(rng):
    for _ in range(50):
        rpy = rng.uniform([-np.pi, -np.pi / 2 + 1e-3, -np.pi], [np.pi, np.pi / 2 - 1e-3, np.pi])
        np.testing.assert_allclose(g.R_to_rpy(g.rpy_to_R(rpy)), rpy, atol=1e-10)
    # yaw alone is a rotation about z
    np.testing.assert_allclose(g.rpy_to_R([0, 0, 0.3]), g.so3_exp([0, 0, 0.3]), atol=1e-15)


def test_camera_projection_roundtrip_and_masks(rng):
    cam = g.PinholeCamera.from_params(800, 780, 320, 240, 640, 480)
    X = rng.uniform([-0.3, -0.3, 0.5], [0.3, 0.3, 2.0], size=(30, 3))
    m, uv, Z = cam.project(np.eye(3), np.zeros(3), X)
    np.testing.assert_allclose(Z, X[:, 2])
    np.testing.assert_allclose(uv[:, 0], 800 * X[:, 0] / X[:, 2] + 320)
    np.testing.assert_allclose(cam.pixels_to_normalized(uv), m, atol=1e-15)
    np.testing.assert_allclose(cam.normalized_to_pixels(m), uv, atol=1e-12)
    assert cam.in_front(np.array([-1.0, 0.0, 0.5])).tolist() == [False, False, True]
    mask = cam.in_image(np.array([[0, 0], [639, 479], [640, 10], [-0.1, 5], [np.nan, 3]]))
    assert mask.tolist() == [True, True, False, False, False]
    assert cam.border_distance(np.array([[10.0, 200.0]]))[0] == 10.0


def test_pixel_noise_is_seeded_and_has_the_std():
    uv = np.zeros((20000, 2))
    a = g.add_pixel_noise(uv, 1.5, np.random.default_rng(7))
    b = g.add_pixel_noise(uv, 1.5, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    assert a.std() == pytest.approx(1.5, rel=0.02)
    np.testing.assert_array_equal(g.add_pixel_noise(uv[:3], 0.0, np.random.default_rng(1)),
                                  uv[:3])


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        g.so3_exp([1, 2])
    with pytest.raises(ValueError):
        g.se3_exp(np.zeros(5))
    with pytest.raises(ValueError):
        g.PinholeCamera(np.eye(2), 10, 10)
    with pytest.raises(ValueError):
        g.add_pixel_noise(np.zeros((2, 2)), -1.0, np.random.default_rng(0))


# ------------------------------------------------------------------ SO(3) / SE(3) checks


def _bad_rotations():
    R = g.so3_exp([0.3, -0.2, 0.5])
    shear = R.copy()
    shear[0, 1] += 1e-3
    nan = R.copy()
    nan[1, 2] = np.nan
    return {
        "not orthonormal": (shear, "orthonormal"),
        "scaled": (2.0 * R, "orthonormal"),
        "det -1": (R @ np.diag([1.0, 1.0, -1.0]), "det -1"),
        "NaN": (nan, "finite"),
        "inf": (np.full((3, 3), np.inf), "finite"),
        "wrong shape": (np.eye(4), r"shape \(4, 4\)"),
        "flat": (np.eye(3).ravel(), r"shape \(9,\)"),
    }


@pytest.mark.parametrize("case", list(_bad_rotations()))
def test_check_rotation_rejects_and_names_the_argument(case):
    M, why = _bad_rotations()[case]
    with pytest.raises(ValueError, match="c_R_w") as exc:
        g.check_rotation(M, "c_R_w")
    assert exc.match(why)


def test_check_rotation_accepts_rotations_unchanged(rng):
    for _ in range(20):
        R = g.so3_exp(rng.normal(size=3))
        out = g.check_rotation(R, "R")
        assert out.dtype == np.float64
        np.testing.assert_array_equal(out, R)
    g.check_rotation(np.eye(3).tolist())  # array-like
    # within atol: accepted; just above: rejected
    R = g.so3_exp([0.1, 0.2, 0.3])
    g.check_rotation(R + 1e-9)
    with pytest.raises(ValueError, match="orthonormal"):
        g.check_rotation(R + 1e-4, atol=1e-6)
    g.check_rotation(R + 1e-4, atol=1e-2)


@pytest.mark.parametrize("case", ["not orthonormal", "scaled", "det -1", "NaN", "inf"])
def test_check_transform_rejects_bad_rotation_blocks(case):
    M, why = _bad_rotations()[case]
    T = np.eye(4)
    T[:3, :3] = M
    with pytest.raises(ValueError, match=r"w_T_c") as exc:
        g.check_transform(T, "w_T_c")
    assert exc.match(why)


def test_check_transform_checks_shape_last_row_and_finiteness():
    T = g.make_T(g.so3_exp([0.2, 0.1, -0.4]), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(g.check_transform(T, "T"), T)
    bad_row = T.copy()
    bad_row[3, 0] = 1e-3
    with pytest.raises(ValueError, match=r"a_T_b last row"):
        g.check_transform(bad_row, "a_T_b")
    with pytest.raises(ValueError, match=r"a_T_b must be a \(4, 4\).*\(3, 4\)"):
        g.check_transform(T[:3], "a_T_b")
    nan_t = T.copy()
    nan_t[0, 3] = np.nan
    with pytest.raises(ValueError, match="a_T_b must be a finite"):
        g.check_transform(nan_t, "a_T_b")
    with pytest.raises(ValueError, match=r"a_T_b\[:3, :3\] is not a rotation"):
        g.check_transform(g.make_T(np.diag([1.0, -1.0, 1.0]), np.zeros(3)), "a_T_b")


# ------------------------------------------------------------------------- quaternions


def _rotations_near_pi(rng):
    """Seeded random rotations, many of them within 1e-1 .. 1e-12 rad of pi, and exactly pi."""
    out = []
    for _ in range(200):
        out.append((rng.normal(size=3), rng.uniform(0.0, np.pi)))
    for k in range(1, 13):
        for _ in range(5):
            out.append((rng.normal(size=3), np.pi - 10.0**-k))
    for axis in list(np.eye(3)) + [rng.normal(size=3) for _ in range(10)]:
        out.append((axis, np.pi))
    out.append((np.array([1.0, 1.0, 0.0]), np.pi))  # two equal diagonal entries
    return [(u / np.linalg.norm(u), a) for u, a in out]


def test_quaternion_round_trip_seeded_including_near_pi(rng):
    for u, angle in _rotations_near_pi(rng):
        R = g.so3_exp(angle * u)
        q = g.quaternion_from_matrix(R)
        assert q.shape == (4,)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-15 and q[3] >= 0.0
        np.testing.assert_allclose(g.matrix_from_quaternion(q), R, rtol=0, atol=1e-12)
        # against the closed form (sin(a/2) u, cos(a/2)), up to the sign fixed by w >= 0
        expected = np.append(np.sin(angle / 2) * u, np.cos(angle / 2))
        assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-12
    for R in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        np.testing.assert_allclose(g.matrix_from_quaternion(g.quaternion_from_matrix(R)), R,
                                   rtol=0, atol=1e-15)


def test_quaternion_known_values_and_bad_input():
    np.testing.assert_array_equal(g.quaternion_from_matrix(np.eye(3)), [0.0, 0.0, 0.0, 1.0])
    q = g.quaternion_from_matrix(g.so3_exp([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-15)
    # any non-zero norm and either sign give the same rotation
    R = g.matrix_from_quaternion([0.1, -0.2, 0.3, 0.9])
    np.testing.assert_allclose(g.matrix_from_quaternion([-0.3, 0.6, -0.9, -2.7]), R,
                               rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="R is not a rotation"):
        g.quaternion_from_matrix(np.diag([1.0, 1.0, -1.0]))
    for bad in ([0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match="q must be"):
            g.matrix_from_quaternion(bad)


# ---------------------------------------------------------------- dataclass equality


def test_camera_equality_is_identity_and_never_raises():
    import copy

    cam = g.PinholeCamera.from_params(800.0, 800.0, 320.0, 240.0, 640, 480)
    assert cam == cam
    for other in (copy.copy(cam), copy.deepcopy(cam),
                  g.PinholeCamera.from_params(800.0, 800.0, 320.0, 240.0, 640, 480)):
        assert (cam == other) is False  # identity; compare K, width, height for values
        assert (cam != other) is True
    assert len({cam, cam, copy.copy(cam)}) == 2  # hashable, by identity
    assert cam in [copy.copy(cam), cam]
