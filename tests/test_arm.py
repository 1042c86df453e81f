"""DART arm plant: kinematics against closed forms, DLS near singularities, tracking, limits."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tfvs_cli.errors import PlantLimit
from tfvs_cli.geometry import make_T, rpy_to_R, se3_exp, se3_inverse, skew, so3_log
from tfvs_cli.sim.arm import ArmPlant, dls_solve

# Hand-eye and base poses used throughout: non-trivial, so that no offset can hide.
FLANGE_T_CAMERA = make_T(rpy_to_R([0.1, -0.2, np.pi / 2]), [0.02, 0.05, 0.04])
W_T_BASE = make_T(rpy_to_R([0.0, 0.0, 0.3]), [0.1, -0.2, 0.05])

# UR5 (CB3) DH table, written out again here so the test does not read the model's constants.
DH_D = [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823]
DH_A = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]
DH_ALPHA = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]


@pytest.fixture(scope="module")
def plant() -> ArmPlant:
    return ArmPlant(flange_T_camera=FLANGE_T_CAMERA, w_T_base=W_T_BASE)


def pose_error(A, B) -> tuple[float, float]:
    """Translation (m) and rotation (rad) distance between two poses."""
    return (
        float(np.linalg.norm(A[:3, 3] - B[:3, 3])),
        float(np.linalg.norm(so3_log(A[:3, :3].T @ B[:3, :3]))),
    )


def se3_log(T) -> np.ndarray:
    """Twist (v, w) with ``se3_exp(twist) == T`` (test helper)."""
    w = so3_log(T[:3, :3])
    th = np.linalg.norm(w)
    W = skew(w)
    if th < 1e-3:  # series: the closed form cancels catastrophically for small angles
        c = 1.0 / 12.0 + th**2 / 720.0
    else:
        c = (1.0 - th * np.sin(th) / (2.0 * (1.0 - np.cos(th)))) / th**2
    V_inv = np.eye(3) - 0.5 * W + c * (W @ W)
    return np.concatenate([V_inv @ T[:3, 3], w])


def dh_fk(q) -> np.ndarray:
    """Closed-form product of the standard DH transforms Rz(q) Tz(d) Tx(a) Rx(alpha)."""
    T = np.eye(4)
    for qi, d, a, al in zip(q, DH_D, DH_A, DH_ALPHA, strict=True):
        c, s, ca, sa = np.cos(qi), np.sin(qi), np.cos(al), np.sin(al)
        T = T @ np.array(
            [[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0, sa, ca, d], [0, 0, 0, 1]]
        )
    return T


def test_fk_matches_closed_form_dh_product(plant):
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-2 * np.pi, 2 * np.pi, 6)
        expected = W_T_BASE @ dh_fk(q) @ FLANGE_T_CAMERA
        np.testing.assert_allclose(plant.camera_pose(q), expected, atol=1e-12)
    # The documented zero pose: arm stretched along base -x, flange at x = a2 + a3.
    flange = dh_fk(np.zeros(6))
    np.testing.assert_allclose(flange[:3, 3], [-0.81725, -0.19145, -0.005491], atol=1e-12)


def test_camera_jacobian_matches_central_differences(plant):
    """Columns of J are the camera-frame twists d/dq_k of the pose: measured error ~1e-11."""
    rng = np.random.default_rng(1)
    h = 1e-5
    worst = 0.0
    for _ in range(10):
        q = rng.uniform(-np.pi, np.pi, 6)
        c_T_w = se3_inverse(plant.camera_pose(q))
        J_fd = np.empty((6, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            forward = se3_log(c_T_w @ plant.camera_pose(q + e))
            backward = se3_log(c_T_w @ plant.camera_pose(q - e))
            J_fd[:, k] = (forward - backward) / (2 * h)
        worst = max(worst, np.abs(plant.jacobian_camera(q) - J_fd).max())
    assert worst < 1e-6


def test_jacobian_at_current_state_equals_query(plant):
    q = np.array([0.3, -1.2, 1.4, -1.9, -1.4, 0.5])
    plant.reset_joints(q)
    np.testing.assert_allclose(plant.jacobian_camera(), plant.jacobian_camera(q), atol=1e-14)
    np.testing.assert_allclose(plant.w_T_c, plant.camera_pose(q), atol=1e-14)


def test_ik_round_trip_on_random_reachable_poses(plant):
    """Poses of random configurations are reached to < 1e-9 m and rad (measured ~1e-11)."""
    rng = np.random.default_rng(2)
    for _ in range(15):
        target = plant.camera_pose(rng.uniform(-np.pi, np.pi, 6))
        q = plant.ik(target)
        assert np.all(q >= plant.q_lower) and np.all(q <= plant.q_upper)
        dt, dr = pose_error(plant.camera_pose(q), target)
        assert dt < 1e-9 and dr < 1e-9


def test_reset_reaches_pose_at_rest(plant):
    target = plant.camera_pose([0.2, -1.3, 1.5, -1.7, -1.6, 0.3])
    plant.reset(target)
    dt, dr = pose_error(plant.w_T_c, target)
    assert dt < 1e-9 and dr < 1e-9
    assert np.all(plant.dq == 0.0)
    assert plant.time == 0.0


def test_ik_unreachable_pose_raises(plant):
    far = make_T(np.eye(3), [3.0, 0.0, 0.5])
    with pytest.raises(PlantLimit, match="out of the UR5's reach"):
        plant.ik(far)


def test_non_rigid_transforms_are_rejected_by_name(plant):
    """Hand-eye, base, target and IK poses go through geometry.check_transform."""
    skewed = FLANGE_T_CAMERA.copy()
    skewed[:3, :3] *= 1.01
    with pytest.raises(ValueError, match=r"flange_T_camera\[:3, :3\] is not a rotation"):
        ArmPlant(flange_T_camera=skewed)
    with pytest.raises(ValueError, match="w_T_base must be a finite"):
        ArmPlant(w_T_base=np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match=r"w_T_target must be a \(4, 4\)"):
        ArmPlant(w_T_target=np.eye(3))
    mirrored = make_T(np.diag([1.0, 1.0, -1.0]), [0.3, 0.1, 0.4])
    with pytest.raises(ValueError, match=r"w_T_c\[:3, :3\].*det -1"):
        plant.ik(mirrored)


@pytest.mark.parametrize(
    "q_singular",
    [
        [0.3, -1.2, 1.4, -1.9, 0.0, 0.5],  # wrist: q5 = 0 aligns joint 4 and joint 6 axes
        [0.3, -1.2, 0.0, -1.9, -1.4, 0.5],  # elbow straight: q3 = 0
    ],
)
def test_dls_bounded_at_singularity(plant, q_singular):
    J = plant.jacobian_camera(q_singular)
    U, s, _ = np.linalg.svd(J)
    assert s[-1] < 1e-12  # really singular
    # A twist along the lost direction: the pseudo-inverse would need ~1/s_min joint speed.
    twist = 0.1 * U[:, -1] + 0.02 * U[:, 0]
    assert np.abs(np.linalg.pinv(J, rcond=1e-20) @ twist).max() > 1e6
    dq_dls, s_min, lam = dls_solve(J, twist, plant.damping, plant.singular_threshold)
    assert lam == pytest.approx(plant.damping, rel=1e-6)
    # Gain of each singular direction is <= 1 / threshold when damping == threshold.
    assert np.linalg.norm(dq_dls) <= np.linalg.norm(twist) / plant.singular_threshold + 1e-12
    dq, info = plant.joint_velocities(twist, q_singular)
    assert np.all(np.isfinite(dq)) and np.all(np.abs(dq) <= plant.dq_max + 1e-12)
    # Stepping through the singular configuration stays finite and within the speed limits.
    plant.reset_joints(np.asarray(q_singular, dtype=float))
    for _ in range(3):
        plant.step(twist, 1 / 30)
        assert np.all(np.isfinite(plant.q))
        assert np.all(np.abs(plant.dq) <= plant.dq_max + 1e-9)


def test_dls_is_exact_away_from_singularities(plant):
    q = plant.q_home
    J = plant.jacobian_camera(q)
    twist = np.array([0.02, -0.01, 0.03, 0.05, 0.1, -0.05])
    dq, info = plant.joint_velocities(twist, q)
    assert info["damping"] == 0.0 and info["scale"] == 1.0
    np.testing.assert_allclose(J @ dq, twist, atol=1e-12)


def test_velocity_clamp_keeps_direction(plant):
    twist = np.array([2.0, -1.0, 0.5, 3.0, 0.0, -2.0])  # far beyond what π rad/s allows
    dq, info = plant.joint_velocities(twist, plant.q_home)
    assert info["scale"] < 1.0
    assert np.abs(dq).max() == pytest.approx(np.pi, rel=1e-12)
    np.testing.assert_allclose(dq, info["scale"] * info["dq_dls"], atol=1e-15)


def test_constant_twist_tracks_free_flying_prediction():
    """1 s of a constant twist at 30 Hz, gravity on, follows w_T_c @ exp(t * twist).

    Measured: 0.11 mm and 0.12 mrad over a 62 mm / 0.23 rad motion, the same to 1e-10 with
    gravity off (the servos never saturate here). The error is the first-order cost of
    holding the joint velocities over each 33 ms period (about 10x smaller at 300 Hz) plus the
    servos' start-up lag; tolerance 1 mm / 1 mrad.
    """
    plant = ArmPlant(flange_T_camera=FLANGE_T_CAMERA, w_T_base=W_T_BASE, gravity=True)
    twist = np.array([0.05, -0.03, 0.02, 0.1, -0.05, 0.2])
    w_T_c0 = plant.w_T_c
    for _ in range(30):
        plant.step(twist, 1 / 30)
    assert plant.time == pytest.approx(1.0, abs=1e-12)
    dt, dr = pose_error(plant.w_T_c, w_T_c0 @ se3_exp(1.0 * twist))
    assert dt < 1e-3 and dr < 1e-3
    state = plant.state()
    assert state["limit_event_count"] == 0 and state["velocity_scale"] == 1.0


def test_zero_twist_holds_against_gravity():
    """The servos hold the arm still; their torques are the gravity torques."""
    plant = ArmPlant(flange_T_camera=FLANGE_T_CAMERA, gravity=True)
    w_T_c0 = plant.w_T_c
    for _ in range(10):
        plant.step(np.zeros(6), 1 / 30)
    dt, dr = pose_error(plant.w_T_c, w_T_c0)
    assert dt < 1e-8 and dr < 1e-8
    effort = np.array(plant.state()["effort"])
    gravity_torque = plant.skeleton.getGravityForces()
    assert np.abs(gravity_torque[1:3]).min() > 5.0  # shoulder and elbow carry real load
    np.testing.assert_allclose(effort, gravity_torque, atol=1e-6)


def test_joint_limit_stops_joint_and_is_recorded():
    plant = ArmPlant()  # identity hand-eye: camera z is the joint-6 axis
    q = plant.q_home.copy()
    q[5] = plant.q_upper[5] - 1e-3
    plant.reset_joints(q)
    twist = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # dq6 = +1 rad/s: 0.033 rad per period
    plant.step(twist, 1 / 30)
    state = plant.state()
    assert plant.q[5] == pytest.approx(plant.q_upper[5], abs=1e-12)
    assert plant.q[5] <= plant.q_upper[5]
    assert state["at_upper_limit"][5] and not any(state["at_upper_limit"][:5])
    events = state["limit_events"]
    assert len(events) == 1
    assert events[0]["joint"] == 5 and events[0]["side"] == "upper"
    assert events[0]["name"] == "wrist_3_joint"
    assert events[0]["dq_allowed"] < events[0]["dq_commanded"] == pytest.approx(1.0)
    # Keeps pushing: the joint stays on its limit; each period records one event.
    plant.step(twist, 1 / 30)
    assert plant.q[5] == pytest.approx(plant.q_upper[5], abs=1e-12)
    assert plant.state()["limit_event_count"] == 2
    # Moving away from the limit is not bounded.
    plant.step(-twist, 1 / 30)
    assert plant.state()["limit_events"] == []
    assert plant.q[5] < plant.q_upper[5] - 0.02


def test_gravity_loaded_joint_leaves_its_limit():
    """The shoulder, horizontal and pulled down by gravity, is driven into its lower limit at
    0.5 rad/s: it brakes, lands on the limit without passing it, and then leaves it when told
    to (DART's own limit enforcement would keep it stuck there)."""
    plant = ArmPlant(gravity=True)
    q = plant.q_home.copy()
    q[1] = plant.q_lower[1] + 0.02  # physically q2 = 0.02: upper arm horizontal
    plant.reset_joints(q)
    dq_in = np.array([0.0, -0.5, 0.0, 0.0, 0.0, 0.0])
    lowest = np.inf
    for _ in range(6):
        plant.step(plant.jacobian_camera() @ dq_in, 1 / 30)
        lowest = min(lowest, plant.q[1] - plant.q_lower[1])
    assert lowest >= -1e-9
    assert plant.state()["at_lower_limit"][1]
    assert plant.limit_events and all(e["side"] == "lower" for e in plant.limit_events)
    plant.step(plant.jacobian_camera() @ -dq_in, 1 / 30)
    assert plant.q[1] - plant.q_lower[1] > 0.01


def test_state_is_json_and_complete(plant):
    plant.reset_joints(plant.q_home)
    plant.step(np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]), 1 / 30)
    state = json.loads(json.dumps(plant.state()))
    for key in ("q", "dq", "dq_cmd", "effort", "at_lower_limit", "at_upper_limit",
                "effort_saturated"):
        assert len(state[key]) == 6
    assert set(state["link_transforms"]) >= {"base_link", "wrist_3_link", "camera_link"}
    np.testing.assert_allclose(state["link_transforms"]["camera_link"], plant.w_T_c, atol=1e-15)
    np.testing.assert_allclose(
        np.array(state["link_transforms"]["base_link"]), W_T_BASE, atol=1e-15
    )


def test_target_body_exists_in_world():
    w_T_o = make_T(np.eye(3), [-0.5, -0.1, 0.0])
    plant = ArmPlant(w_T_target=w_T_o)
    assert plant.world.getNumSkeletons() == 2
    body = plant.target.getBodyNode(0)
    np.testing.assert_allclose(body.getWorldTransform().matrix(), w_T_o, atol=1e-15)
    plant.step(np.zeros(6), 1 / 30)  # collision detection with the target runs
    np.testing.assert_allclose(body.getWorldTransform().matrix(), w_T_o, atol=1e-15)
