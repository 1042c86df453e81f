"""The section 6.1 controllers: explicit twins of each law, the goal, and closed-loop runs.

Each twin below recomputes a method's twist from the ground-truth geometry of the scene
(poses, depths, the plane of the homography's reference points, the pose of F*) with its own
formulas, and must match the controller, which only sees image points, to 1e-10.
"""

from dataclasses import dataclass

import numpy as np
import pytest

from tfvs_cli.control._common import pinv_solve
from tfvs_cli.control.base import Observation, Task
from tfvs_cli.control.ibvs import point_interaction
from tfvs_cli.control.registry import METHODS, make_controller, method_parameters
from tfvs_cli.control.tensor_all import tensor_interaction
from tfvs_cli.control.two_half_d import point_depth_ratio
from tfvs_cli.geometry import make_T, rotation_angle, se3_exp, se3_inverse, so3_exp
from tfvs_cli.reference import generate_reference
from tfvs_cli.tensor.homography import HomographyDecomposition

TWIN_TOL = 1e-10
DT = 1.0 / 30.0

#: Closed-loop variants: every method with its defaults, plus the other options.
VARIANTS = [(m, {}) for m in METHODS] + [
    ("ibvs", {"depth": "current"}),
    ("ibvs", {"depth": "desired"}),
    ("pbvs", {"pose": "true"}),
]


# --- scenes ------------------------------------------------------------------------------


@dataclass
class Scene:
    X_w: np.ndarray  # (N, 3) target points, world frame = target frame
    w_T_d: np.ndarray
    w_T_i: np.ndarray
    task: Task

    def view(self, w_T_c):
        c_T_w = se3_inverse(w_T_c)
        Xc = self.X_w @ c_T_w[:3, :3].T + c_T_w[:3, 3]
        return Xc / Xc[:, 2:3], Xc[:, 2]

    def observe(self, w_T_c, k=0):
        m_c, Z_c = self.view(w_T_c)
        return Observation(k, DT, m_c, Z_c, se3_inverse(w_T_c) @ self.w_T_d)

    def c_T_s(self, w_T_c):
        """True pose of the virtual view F* in F_c (metric: ^dt_* scaled by |^dt_i|)."""
        ref = self.task.reference
        scale = np.linalg.norm(self.task.d_T_i_true[:3, 3])
        d_T_s = make_T(ref.d_R_s, ref.d_t_s * scale)
        return se3_inverse(w_T_c) @ self.w_T_d @ d_T_s


def make_scene(X_w, w_T_d, d_T_i) -> Scene:
    w_T_i = w_T_d @ d_T_i
    sc = Scene(X_w, w_T_d, w_T_i, None)
    m_d, Z_d = sc.view(w_T_d)
    m_i, _ = sc.view(w_T_i)
    sc.task = Task(generate_reference(m_i, m_d), m_d, m_i, Z_d, d_T_i)
    return sc


def general_motion() -> Scene:
    """Table 1, general motion: ^dt_i = (-0.57, 0.53, 0.30) m, θu(^dR_i) = (31, 24, 27) deg;
    nine points over ±0.2 m with ±0.15 m relief, 1.5 m in front of the desired camera."""
    g = np.array([-0.2, 0.0, 0.2])
    X, Y = np.meshgrid(g, g)
    relief = np.array([0.15, -0.15, 0.05, -0.05, 0.0, 0.1, -0.1, 0.15, -0.15])
    X_w = np.column_stack([X.ravel(), Y.ravel(), relief])
    d_T_i = make_T(so3_exp(np.deg2rad([31.0, 24.0, 27.0])), [-0.57, 0.53, 0.30])
    return make_scene(X_w, make_T(np.eye(3), [0.0, 0.0, -1.5]), d_T_i)


def random_scene(rng) -> tuple[Scene, np.ndarray]:
    """A random target, desired and initial pose, and a random current pose near the path."""
    X_w = np.column_stack([rng.uniform(-0.2, 0.2, (9, 2)), rng.uniform(-0.15, 0.15, 9)])
    w_T_d = make_T(so3_exp(rng.normal(0, 0.05, 3)), [*rng.normal(0, 0.05, 2), -1.5])
    d_T_i = make_T(so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 0.3, 3))
    sc = make_scene(X_w, w_T_d, d_T_i)
    w_T_c = w_T_d @ se3_exp(np.concatenate([rng.normal(0, 0.15, 3), rng.normal(0, 0.2, 3)]))
    return sc, w_T_c


# --- independent helpers for the twins ---------------------------------------------------


def truncated_pinv(A, rcond=1e-6):
    """ViSP's ``vpMatrix::pseudoInverse(svThreshold)``: sum of v_k u_k^T / s_k over the
    singular values s_k > rcond * s_max only."""
    U, s, Vt = np.linalg.svd(A)
    P = np.zeros((A.shape[1], A.shape[0]))
    for k, sk in enumerate(s):
        if sk > rcond * s[0]:
            P += np.outer(Vt[k], U[:, k]) / sk
    return P


def cross_matrix(a):
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])


def theta_u(R):
    """θu by the arccos formula (angles well below π here)."""
    theta = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return w if theta < 1e-12 else w * theta / np.sin(theta)


def plane_of(sc, w_T_c, idx):
    """Plane n^T X_d = d (F_d) of three target points, and c_R_d, c_t_d."""
    d_T_w = se3_inverse(sc.w_T_d)
    P = sc.X_w[list(idx)] @ d_T_w[:3, :3].T + d_T_w[:3, 3]
    n = np.cross(P[1] - P[0], P[2] - P[0])
    n /= np.linalg.norm(n)
    if n @ P[0] < 0:
        n = -n
    c_T_d = se3_inverse(w_T_c) @ sc.w_T_d
    return n, float(n @ P[0]), c_T_d[:3, :3], c_T_d[:3, 3]


# --- twins: one per method ---------------------------------------------------------------


def twin_proposed(sc, w_T_c, ctrl):
    # (31), (34), (35) from the poses (26)-(27); first step uses d̂*(0)
    ref = sc.task.reference
    c_T_s = sc.c_T_s(w_T_c)
    R, t = c_T_s[:3, :3], c_T_s[:3, 3]
    d_star = np.linalg.norm(ref.d_t_s) * np.linalg.norm(sc.task.d_T_i_true[:3, 3])
    u = ref.d_t_s / np.linalg.norm(ref.d_t_s)
    sel = ref.elements

    def T_col(Rc, tc, j, l):
        return (u[l] * Rc[:, j] - ref.d_R_s[l, j] * tc / d_star)

    def Q_col(Rc, j, l):
        return Rc[:, j] * (u @ cross_matrix(ref.d_R_s[:, j])[:, l])

    e_T = T_col(R, t, 0, sel.l) - T_col(ref.d_R_s, d_star * u, 0, sel.l)
    q1, q2 = Q_col(R, 0, sel.l1), Q_col(R, 1, sel.l2)
    e_Q = np.concatenate([q1 - Q_col(ref.d_R_s, 0, sel.l1), q2 - Q_col(ref.d_R_s, 1, sel.l2)])
    L_Q = np.vstack([cross_matrix(q1), cross_matrix(q2)])
    w = -ctrl.k2 * np.linalg.pinv(L_Q) @ e_Q
    v = (-ctrl.k1 * e_T - ctrl.d_star_hat0 * np.cross(T_col(R, t, 0, sel.l), w)) / \
        ref.d_R_s[sel.l, 0]
    return np.concatenate([v, w])


def twin_homography(sc, w_T_c, ctrl):
    # Benhimane & Malis (2007): e_v = (H - I) m*, e_w = vee(H - H^T), H of the plane (true)
    n, d, R, t = plane_of(sc, w_T_c, ctrl.plane)
    H = R + np.outer(t, n) / d
    e_v = (H - np.eye(3)) @ ctrl.m_cp
    A = H - H.T
    e_w = np.array([A[2, 1], A[0, 2], A[1, 0]])
    return np.concatenate([ctrl.lambda_v * e_v, ctrl.lambda_w * e_w])


def twin_tensor_all(sc, w_T_c, ctrl):
    # (4), (9), (10) with T_bar of (26) from the true poses
    ref = sc.task.reference
    c_T_s = sc.c_T_s(w_T_c)
    R, t = c_T_s[:3, :3], c_T_s[:3, 3]
    d_star = np.linalg.norm(ref.d_t_s) * np.linalg.norm(sc.task.d_T_i_true[:3, 3])
    u = ref.d_t_s / np.linalg.norm(ref.d_t_s)
    rows, e = [], []
    for j in range(3):
        for l in range(3):
            col = u[l] * R[:, j] - ref.d_R_s[l, j] * t / d_star
            col_d = u[l] * ref.d_R_s[:, j] - ref.d_R_s[l, j] * u
            e.append(col - col_d)
            rows.append(np.hstack([ref.d_R_s[l, j] / ctrl.d_star_hat * np.eye(3),
                                   cross_matrix(col)]))
    L = np.vstack(rows)
    return -ctrl.k * truncated_pinv(L) @ np.concatenate(e)


def twin_tensor_pose(sc, w_T_c, ctrl):
    # PBVS on the true pose with the translation in units of d*, rescaled by d̂*
    ref = sc.task.reference
    d_star = np.linalg.norm(ref.d_t_s) * np.linalg.norm(sc.task.d_T_i_true[:3, 3])
    c_T_d = se3_inverse(w_T_c) @ sc.w_T_d
    v = ctrl.k_v * ctrl.d_star_hat * c_T_d[:3, 3] / d_star
    return np.concatenate([v, ctrl.k_w * theta_u(c_T_d[:3, :3])])


def twin_2_5d(sc, w_T_c, ctrl, return_L=False):
    # Malis & Chaumette (2000): the plane point behind m*, its true depth ratio, true θu
    n, d, R, t = plane_of(sc, w_T_c, ctrl.plane)
    X_star = ctrl.m_cp * d / (n @ ctrl.m_cp)
    X_c = R @ X_star + t
    x, y, Z = X_c[0] / X_c[2], X_c[1] / X_c[2], X_c[2]
    e = np.array([x - ctrl.m_cp[0], y - ctrl.m_cp[1], np.log(Z / X_star[2]),
                  *theta_u(R.T)])
    L_v = np.array([[-1, 0, x], [0, -1, y], [0, 0, -1]]) / Z
    L_vw = np.array([[x * y, -(1 + x**2), y], [1 + y**2, -x * y, -x], [-y, x, 0]])
    if return_L:  # with the true Z*, for the finite-difference check
        return e, L_v, L_vw
    Z_hat = ctrl.d_hat * Z / X_star[2]
    L_v_hat = L_v * Z / Z_hat
    w = -ctrl.k * e[3:]
    v = np.linalg.solve(L_v_hat, -ctrl.k * e[:3] - L_vw @ w)
    return np.concatenate([v, w])


def twin_2_5d_point(sc, w_T_c, ctrl, rho=None):
    # 2.5 D with the measured point i = ctrl.point: its true current image and, by default,
    # its true depth ratio Z_c / Z_d
    i = ctrl.point
    c_T_d = se3_inverse(w_T_c) @ sc.w_T_d
    R, t = c_T_d[:3, :3], c_T_d[:3, 3]
    X_d = sc.task.Z_d[i] * sc.task.m_d[i]
    X_c = R @ X_d + t
    x, y = X_c[0] / X_c[2], X_c[1] / X_c[2]
    rho = X_c[2] / X_d[2] if rho is None else rho
    e = np.array([x - ctrl.m_cp[0], y - ctrl.m_cp[1], np.log(rho), *theta_u(R.T)])
    L_v_hat = np.array([[-1, 0, x], [0, -1, y], [0, 0, -1]]) / (rho * ctrl.d_hat)
    L_vw = np.array([[x * y, -(1 + x**2), y], [1 + y**2, -x * y, -x], [-y, x, 0]])
    w = -ctrl.k * e[3:]
    v = np.linalg.solve(L_v_hat, -ctrl.k * e[:3] - L_vw @ w)
    return np.concatenate([v, w])


def twin_ibvs(sc, w_T_c, ctrl):
    # C&H (2006) eq. (11), L_hat at the current, desired or mean depths
    m_c, Z_c = sc.view(w_T_c)
    m_d, Z_d = sc.task.m_d, sc.task.Z_d

    def L_of(m, Z):
        out = []
        for (x, y, _), z in zip(m, Z, strict=True):
            out.append([-1 / z, 0, x / z, x * y, -(1 + x * x), y])
            out.append([0, -1 / z, y / z, 1 + y * y, -x * y, -x])
        return np.array(out)

    L = {"current": L_of(m_c, Z_c), "desired": L_of(m_d, Z_d),
         "mean": 0.5 * (L_of(m_c, Z_c) + L_of(m_d, Z_d))}[ctrl.depth]
    e = (m_c[:, :2] - m_d[:, :2]).ravel()
    return -ctrl.k * truncated_pinv(L) @ e


def twin_pbvs(sc, w_T_c, ctrl):
    # C&H (2006): e = (d_t_c, θu(d_R_c)), v = -k c_R_d d_t_c, w = -k θu(d_R_c)
    d_T_c = se3_inverse(sc.w_T_d) @ w_T_c
    R = d_T_c[:3, :3]
    return np.concatenate([-ctrl.k * R.T @ d_T_c[:3, 3], -ctrl.k * theta_u(R)])


TWINS = {"proposed": twin_proposed, "homography": twin_homography,
         "tensor-all": twin_tensor_all, "tensor-pose": twin_tensor_pose, "2.5d": twin_2_5d,
         "ibvs": twin_ibvs, "pbvs": twin_pbvs}


# --- tests -------------------------------------------------------------------------------


def test_every_method_has_a_twin():
    """A controller in the registry without an explicit twin fails here."""
    from tfvs_cli.control.registry import METHODS

    assert set(TWINS) == set(METHODS)
    assert {m for m, _ in VARIANTS} == set(METHODS)


@pytest.mark.parametrize("method,params", VARIANTS)
@pytest.mark.parametrize("seed", range(4))
def test_controller_matches_its_explicit_twin(method, params, seed):
    sc, w_T_c = random_scene(np.random.default_rng(seed))
    ctrl = make_controller(method, sc.task, params)
    out = ctrl.step(sc.observe(w_T_c))
    expected = TWINS[method](sc, w_T_c, ctrl)
    assert out.twist.shape == (6,)
    assert np.linalg.norm(expected) > 1e-3  # not a trivial comparison
    np.testing.assert_allclose(out.twist, expected, rtol=0, atol=TWIN_TOL)
    assert np.isfinite(out.error) and out.error > 0
    # JSON-able for the log, and the method's error vector is reported
    assert out.diag.e is not None and out.error == pytest.approx(np.linalg.norm(out.diag.e))
    for value in [*out.diag.tensor().values(), *out.diag.extra.values()]:
        assert isinstance(value, float | int | bool | np.ndarray)


@pytest.mark.parametrize("method,params", VARIANTS)
def test_error_and_twist_vanish_at_the_desired_pose(method, params):
    sc, _ = random_scene(np.random.default_rng(7))
    ctrl = make_controller(method, sc.task, params)
    out = ctrl.step(sc.observe(sc.w_T_d))
    assert out.error < 1e-10
    np.testing.assert_allclose(out.twist, 0.0, atol=1e-10)


def test_2_5d_interaction_matrix_against_finite_differences():
    sc, w_T_c = random_scene(np.random.default_rng(11))
    ctrl = make_controller("2.5d", sc.task)
    e0, L_v, L_vw = twin_2_5d(sc, w_T_c, ctrl, return_L=True)
    np.testing.assert_allclose(ctrl.step(sc.observe(w_T_c)).diag.e, e0, atol=1e-10)
    h = 1e-6
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = h
        e1 = ctrl.step(sc.observe(w_T_c @ se3_exp(xi))).diag.e
        numeric = (e1 - e0) / h
        expected = np.concatenate([L_v[:, k] if k < 3 else L_vw[:, k - 3], np.zeros(3)])
        np.testing.assert_allclose(numeric[:3], expected[:3], atol=1e-5)
        if k < 3:  # θu does not depend on v
            np.testing.assert_allclose(numeric[3:], 0.0, atol=1e-5)


def test_tensor_all_interaction_matrix_against_finite_differences():
    sc, w_T_c = random_scene(np.random.default_rng(12))
    ref = sc.task.reference
    d_star = np.linalg.norm(ref.d_t_s) * np.linalg.norm(sc.task.d_T_i_true[:3, 3])
    ctrl = make_controller("tensor-all", sc.task, {"d_star_hat": d_star})
    out0 = ctrl.step(sc.observe(w_T_c))
    L = tensor_interaction(out0.diag.T_bar, ref.d_R_s, d_star)
    h = 1e-6
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = h
        e1 = ctrl.step(sc.observe(w_T_c @ se3_exp(xi))).diag.e
        np.testing.assert_allclose((e1 - out0.diag.e) / h, L[:, k], atol=1e-5)


def _run(sc, method, params, n_steps=900):
    ctrl = make_controller(method, sc.task, params)
    w_T_c = sc.w_T_i.copy()
    twist0, max_xy = None, 0.0
    for k in range(n_steps):
        out = ctrl.step(sc.observe(w_T_c, k))
        if twist0 is None:
            twist0 = out.twist
        w_T_c = w_T_c @ se3_exp(DT * out.twist)
        m, Z = sc.view(w_T_c)
        assert Z.min() > 0.2, f"{method}: points behind the camera at step {k}"
        max_xy = max(max_xy, float(np.abs(m[:, :2]).max()))
    d_T_c = se3_inverse(sc.w_T_d) @ w_T_c
    return (twist0, float(np.linalg.norm(d_T_c[:3, 3])),
            float(np.rad2deg(rotation_angle(d_T_c[:3, :3]))), out.error, max_xy)


@pytest.fixture(scope="module")
def general():
    return general_motion()


@pytest.mark.parametrize("method,params", VARIANTS)
def test_closed_loop_general_motion_converges(general, method, params):
    twist0, t_err, r_err, err, max_xy = _run(general, method, params)
    print(f"{method} {params}: |v0| = {np.linalg.norm(twist0[:3]):.3f} m/s, "
          f"|w0| = {np.linalg.norm(twist0[3:]):.3f} rad/s, after 900 steps "
          f"|t| = {t_err:.2e} m, angle = {r_err:.2e} deg, error = {err:.1e}, "
          f"max |x|, |y| = {max_xy:.2f}")
    assert t_err < 1e-3
    assert r_err < 0.05
    if method != "proposed":  # baselines tuned for similar initial inputs
        assert 0.15 < np.linalg.norm(twist0[:3]) < 0.4
        assert 0.15 < np.linalg.norm(twist0[3:]) < 0.4


def test_registry_names_and_errors(general):
    assert METHODS == ("proposed", "homography", "tensor-all", "tensor-pose", "2.5d", "ibvs",
                       "pbvs")
    for m in METHODS:
        ctrl = make_controller(m, general.task)
        assert ctrl.name == m
        assert isinstance(method_parameters(m), dict)
    with pytest.raises(ValueError, match="'bogus'"):
        make_controller("bogus", general.task)
    with pytest.raises(ValueError, match="'gain'.*'ibvs'"):
        make_controller("ibvs", general.task, {"gain": 1.0})
    with pytest.raises(ValueError, match="'depth'"):
        make_controller("ibvs", general.task, {"depth": "median"})
    with pytest.raises(ValueError, match="'k'"):
        make_controller("pbvs", general.task, {"k": -1.0})
    with pytest.raises(ValueError, match="'control_point'"):
        make_controller("homography", general.task, {"control_point": 99})
    no_depth = Task(general.task.reference, general.task.m_d, general.task.m_i)
    with pytest.raises(ValueError, match="Z_d"):
        make_controller("pbvs", no_depth)
    ctrl = make_controller("ibvs", general.task, {"depth": "current"})
    with pytest.raises(ValueError, match="Z_c"):
        ctrl.step(Observation(0, DT, general.task.m_d))


@pytest.mark.parametrize("method", ["homography", "2.5d"])
def test_virtual_plane_methods_stay_bounded_under_image_noise(general, method):
    # 1 px at f = 800 px; near the goal the parallax falls below the noise and only the
    # tracked scales keep the virtual-plane homography stable (measured: 2-7 cm, 1-2.6 deg)
    rng = np.random.default_rng(0)
    ctrl = make_controller(method, general.task)
    w_T_c = general.w_T_i.copy()
    for k in range(900):
        obs = general.observe(w_T_c, k)
        m = obs.m_c.copy()
        m[:, :2] += rng.normal(0, 1 / 800, (len(m), 2))
        out = ctrl.step(Observation(k, DT, m))
        w_T_c = w_T_c @ se3_exp(DT * out.twist)
    d_T_c = se3_inverse(general.w_T_d) @ w_T_c
    assert np.linalg.norm(d_T_c[:3, 3]) < 0.1
    assert np.rad2deg(rotation_angle(d_T_c[:3, :3])) < 4.0


# --- pseudo-inverse with ViSP's singular-value threshold ---------------------------------


def _orthonormal(rng, n):
    return np.linalg.qr(rng.normal(size=(n, n)))[0]


@pytest.mark.parametrize("shape", [(18, 6), (27, 6), (4, 6)])
def test_pinv_solve_equals_least_squares_when_well_conditioned(shape):
    rng = np.random.default_rng(21)
    L, e = rng.normal(size=shape), rng.normal(size=shape[0])
    assert np.linalg.cond(L) < 1e2
    # lstsq: the least-squares solution (tall) or the minimum-norm one (wide)
    np.testing.assert_allclose(pinv_solve(L, e), np.linalg.lstsq(L, e, rcond=None)[0],
                               rtol=0, atol=1e-12)


def test_pinv_solve_drops_singular_values_below_the_relative_threshold():
    # s = (2, 1, 0.3, 4e-6, 2e-9, 0), i.e. 2e-6, 1e-9 and 0 relative to s_max: the last two
    # are dropped (only s > rcond * s_max is kept, as ViSP), 4e-6 is kept
    rng = np.random.default_rng(22)
    U, V = _orthonormal(rng, 8)[:, :6], _orthonormal(rng, 6)
    s = np.array([2.0, 1.0, 0.3, 4e-6, 2e-9, 0.0])
    L, e = U @ np.diag(s) @ V.T, rng.normal(size=8)
    expected = sum(V[:, k] * (U[:, k] @ e) / s[k] for k in range(4))
    np.testing.assert_allclose(pinv_solve(L, e), expected, rtol=1e-9, atol=0)
    assert np.linalg.norm(expected) < 1e6  # the 1/4e-6 term is kept
    # without a cut-off the 2e-9 direction dominates
    assert np.linalg.norm(np.linalg.lstsq(L, e, rcond=None)[0]) > 1e7
    # a larger threshold drops the 4e-6 term too; rcond = 0 keeps every s > 0
    np.testing.assert_allclose(pinv_solve(L, e, rcond=1e-5),
                               sum(V[:, k] * (U[:, k] @ e) / s[k] for k in range(3)),
                               rtol=1e-9, atol=0)
    np.testing.assert_allclose(pinv_solve(np.zeros((8, 6)), e), 0.0, atol=0)
    with pytest.raises(ValueError, match="e \\(M,\\)"):
        pinv_solve(L, e[:5])
    with pytest.raises(ValueError, match="rcond"):
        pinv_solve(L, e, rcond=-1.0)


@pytest.mark.parametrize("distance", [1e4, 1e5])
def test_ibvs_with_the_target_far_away_commands_a_bounded_twist(general, distance):
    # The desired camera moved back along its axis by 1e4 or 1e5 m: the translational columns
    # of L (~1/Z) nearly vanish (relative singular values ~1e-9, ~1e-11). An untruncated
    # inverse commands |twist| ~2e7 or ~2e9 (measured); ViSP's threshold gives ~5e-4.
    w_T_c = general.w_T_d @ make_T(np.eye(3), [0.0, 0.0, -distance])
    ctrl = make_controller("ibvs", general.task, {"depth": "current"})
    obs = general.observe(w_T_c)
    assert obs.Z_c.min() > distance
    out = ctrl.step(obs)
    expected = twin_ibvs(general, w_T_c, ctrl)
    np.testing.assert_allclose(out.twist, expected, rtol=0, atol=TWIN_TOL)
    assert np.linalg.norm(out.twist) < 1e-3
    assert out.error > 0.1  # a large image error, yet no large command
    L = point_interaction(obs.m_c, obs.Z_c)
    old = -ctrl.k * np.linalg.lstsq(L, out.diag.e, rcond=None)[0]
    assert np.linalg.norm(old) > 1e6
    assert out.diag.extra["cond_L"] > 1e8


def test_tensor_all_with_a_huge_d_star_hat_drops_the_translation(general):
    # d_star_hat = 1e7 m scales the translational columns of L by 1e-7 (relative singular
    # values ~4e-8): without a cut-off |v| = 8.7e6 m/s (measured), with it v ~ 0
    sc, w_T_c = random_scene(np.random.default_rng(0))
    ctrl = make_controller("tensor-all", sc.task, {"d_star_hat": 1e7})
    out = ctrl.step(sc.observe(w_T_c))
    np.testing.assert_allclose(out.twist, twin_tensor_all(sc, w_T_c, ctrl), rtol=0,
                               atol=TWIN_TOL)
    assert np.linalg.norm(out.twist[:3]) < 1e-6
    assert 0.01 < np.linalg.norm(out.twist[3:]) < 1.0
    L = tensor_interaction(out.diag.T_bar, sc.task.reference.d_R_s, 1e7)
    old = -ctrl.k * np.linalg.lstsq(L, out.diag.e, rcond=None)[0]
    assert np.linalg.norm(old[:3]) > 1e6


# --- 2.5 D with a measured control point -------------------------------------------------


def off_plane_scene(rng, offset=0.125, depth=0.5):
    """Points 0-2 span the plane z_w = 0, ``depth`` in front of the desired camera; point 3
    is ``offset`` behind it; five more points with ±0.1 m relief. The current camera is
    about twice as far (rho ~ 2), with a small random rotation and lateral offset."""
    X = np.array([[-0.15, -0.12, 0.0], [0.15, -0.12, 0.0], [0.0, 0.15, 0.0],
                  [0.03, 0.0, offset]])
    rest = np.column_stack([rng.uniform(-0.12, 0.12, (5, 2)), rng.uniform(-0.1, 0.1, 5)])
    w_T_d = make_T(np.eye(3), [0.0, 0.0, -depth])
    d_T_i = make_T(so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 0.1, 3))
    sc = make_scene(np.vstack([X, rest]), w_T_d, d_T_i)
    w_T_c = w_T_d @ make_T(so3_exp(rng.normal(0, 0.1, 3)),
                           [*rng.normal(0, 0.05, 2), -depth - offset])
    return sc, w_T_c


def test_2_5d_depth_ratio_of_an_off_plane_control_point_is_exact():
    sc, w_T_c = off_plane_scene(np.random.default_rng(0))
    ctrl = make_controller("2.5d", sc.task,
                           {"control_point": 3, "plane": (0, 1, 2), "d_hat": 0.625})
    n, d, R, t = plane_of(sc, w_T_c, (0, 1, 2))
    X_d = sc.task.Z_d[3] * sc.task.m_d[3]
    assert abs(n @ X_d - d - 0.125) < 1e-12  # the control point is 0.125 m off the plane
    m_c, Z_c = sc.view(w_T_c)
    rho_true = Z_c[3] / sc.task.Z_d[3]
    assert 1.9 < rho_true < 2.1
    out = ctrl.step(sc.observe(w_T_c))
    assert abs(out.diag.extra["rho"] - rho_true) < 1e-9
    np.testing.assert_allclose(out.twist, twin_2_5d_point(sc, w_T_c, ctrl), rtol=0,
                               atol=TWIN_TOL)
    # the plane formula m_c^T H m_d / |m_c|^2 (true plane homography) would be off
    H = R + np.outer(t, n) / d
    rho_plane = m_c[3] @ H @ sc.task.m_d[3] / (m_c[3] @ m_c[3])
    assert abs(rho_plane - rho_true) > 0.1  # measured 2.227 vs 1.980
    twist_plane = twin_2_5d_point(sc, w_T_c, ctrl, rho=rho_plane)
    assert np.linalg.norm(twist_plane - out.twist) > 0.05  # measured 0.08 m/s


@pytest.mark.parametrize("seed", range(4))
def test_2_5d_measured_control_points_match_the_twin(seed):
    sc, w_T_c = random_scene(np.random.default_rng(seed))
    plane = make_controller("2.5d", sc.task).plane
    m_c, Z_c = sc.view(w_T_c)
    for i in range(len(m_c)):
        ctrl = make_controller("2.5d", sc.task, {"control_point": i})
        out = ctrl.step(sc.observe(w_T_c))
        assert abs(out.diag.extra["rho"] - Z_c[i] / sc.task.Z_d[i]) < 1e-9, (i, i in plane)
        np.testing.assert_allclose(out.twist, twin_2_5d_point(sc, w_T_c, ctrl), rtol=0,
                                   atol=TWIN_TOL)
        goal = ctrl.step(sc.observe(sc.w_T_d))  # no parallax: the plane formula, rho = 1
        assert abs(goal.diag.extra["rho"] - 1.0) < 1e-10 and goal.error < 1e-10
        np.testing.assert_allclose(goal.twist, 0.0, atol=1e-10)


def test_point_depth_ratio_falls_back_to_the_plane_formula_without_parallax():
    # pure rotation: m_c ~ R m_d for every point, t / d = 0; both depths are undetermined
    # but the plane formula with H = R is exact: rho = (R m_d)_3
    R = so3_exp([0.1, -0.2, 0.05])
    m_d = np.array([0.1, -0.05, 1.0])
    m_c = R @ m_d / (R @ m_d)[2]
    sol = HomographyDecomposition(R, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    assert point_depth_ratio(R, sol, m_d, m_c) == pytest.approx((R @ m_d)[2], abs=1e-14)
    # translation along the point's ray: parallax 0 again, plane formula
    H = R + np.outer(0.3 * m_c, [0.0, 0.0, 1.0])
    sol = HomographyDecomposition(R, 0.3 * m_c, np.array([0.0, 0.0, 1.0]))
    assert point_depth_ratio(H, sol, m_d, m_c) == pytest.approx(
        m_c @ H @ m_d / (m_c @ m_c), abs=1e-14)
