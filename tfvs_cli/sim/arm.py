"""DART arm plant: a UR5 carrying the camera on its flange (eye-in-hand).

The camera twist (v, w) (camera frame, m/s and rad/s) is resolved into joint velocities
through the camera Jacobian with adaptive damped least squares, clamped to the joint speed
limits, and tracked by DART's SERVO actuators (velocity servos with the UR5's torque limits)
while the rigid-body physics (gravity, inertia, joint limits) runs at ``physics_rate_hz``.
Every camera pose therefore comes out of the dynamics, not out of an ideal integrator.

The robot model (DH parameters, masses, limits) and its source are in
:mod:`tfvs_cli.sim.ur5`.

Joint position limits are enforced here, not by DART: each physics step the servo command of
a joint is bounded so that it brakes at ``limit_brake_accel`` and lands exactly on the limit
(an event is recorded when that bound acts). DART's own enforcement is switched off because
of the quirk below.

dartpy 6.20 notes (measured): ``BodyNode.getJacobian`` rows are [angular; linear] and
``Skeleton.getJacobian(node)`` is the Jacobian in the node's own frame; SERVO commands reset
after every ``World.step()``, so they are set before each physics step; the servo torques are
read back with ``Skeleton.getConstraintForces()`` (``getForces()`` stays zero); with DART's
limit enforcement on, a SERVO joint resting on a position limit that gravity pushes it into
(measured: within 1e-12 to 1e-5 rad of it, the band growing with the load) ignores commands
*away* from the limit and stays stuck there (the limit constraint apparently takes over that
DOF from the servo); skeletons cannot be pickled, so build one plant per worker process.

Size: one plant, whose DLS resolution, limit braking and DART world share the arm's state.
"""

from __future__ import annotations

import dartpy as dart
import numpy as np

from tfvs_cli.errors import PlantLimit
from tfvs_cli.geometry import check_transform, so3_log
from tfvs_cli.sim.ur5 import (
    JOINT_NAMES,
    LINK_NAMES,
    UR5_EFFORT_LIMITS,
    UR5_Q_HOME,
    UR5_VELOCITY_LIMITS,
    build_target,
    build_ur5,
)

_GRAVITY = np.array([0.0, 0.0, -9.81])  # m/s², world z up
_IK_RESTARTS = 32
_IK_STEP_MAX = 0.5  # rad, largest joint step of one IK iteration (keeps Newton in its basin)
_IK_POLISH_TOL = 1e-14  # m and rad: below this, IK stops polishing
_AT_LIMIT_TOL = 1e-6  # rad


def dls_solve(J, xdot, damping: float, threshold: float):
    """Damped least-squares solution of ``J qdot = xdot`` with adaptive damping.

    The damping grows only as the smallest singular value ``s_min`` falls below
    ``threshold`` (Chiaverini's scheme): ``lambda² = (1 - (s_min / threshold)²) damping²``
    for ``s_min < threshold``, else 0, and
    ``qdot = sum_i s_i / (s_i² + lambda²) v_i u_iᵀ xdot``. With ``damping == threshold`` the
    gain of every singular direction is at most ``1 / threshold``.

    Parameters
    ----------
    J : array-like, shape (6, n)
    xdot : array-like, shape (6,)
    damping : float
        Largest damping factor ``lambda_max`` (units of J's singular values).
    threshold : float
        Singular value below which damping starts.

    Returns
    -------
    qdot : ndarray, shape (n,)
    s_min : float
        Smallest singular value of J.
    lam : float
        Damping factor used.
    """
    U, s, Vt = np.linalg.svd(np.asarray(J, dtype=float), full_matrices=False)
    s_min = float(s[-1])
    lam2 = 0.0 if s_min >= threshold else (1.0 - (s_min / threshold) ** 2) * damping**2
    den = s**2 + lam2
    gains = np.divide(s, den, out=np.zeros_like(s), where=den > 0.0)  # damping = 0 and s = 0
    qdot = Vt.T @ (gains * (U.T @ np.asarray(xdot, dtype=float)))
    return qdot, s_min, float(np.sqrt(lam2))


class ArmPlant:
    """A UR5 in a DART world with the camera on its flange.

    Parameters
    ----------
    flange_T_camera : array-like, shape (4, 4), optional
        Hand-eye transform (camera frame to flange coordinates); identity by default.
    w_T_base : array-like, shape (4, 4), optional
        Pose of the robot base in the world; identity by default (world z up).
    physics_rate_hz : float
        Physics rate, Hz. ``step(twist, dt)`` runs ``round(dt * physics_rate_hz)`` physics
        steps of exactly ``dt / n`` s each, so the simulated time is exactly ``dt``.
    damping : float
        Largest DLS damping factor ``lambda_max`` (see :func:`dls_solve`).
    singular_threshold : float
        Smallest singular value of the camera Jacobian below which damping starts.
    gravity : bool
        Gravity (-9.81 m/s² along world z) on or off.
    q_home : array-like, shape (6,), optional
        Home configuration, rad; first seed of the inverse kinematics.
    w_T_target : array-like, shape (4, 4), optional
        If given, a static target box is added to the world at this pose.
    target_size : array-like, shape (3,)
        Edge lengths of the target box, m.
    camera_mass : float
        Mass of the camera body on the flange, kg.
    ik_tol : float
        Inverse kinematics tolerance, m and rad.
    ik_max_iter : int
        Newton iterations per IK seed.
    seed : int
        Seed of the generator that draws IK restart configurations (deterministic restarts).
    limit_brake_accel : float
        Deceleration with which a joint is brought to rest on a position limit, rad/s²: its
        speed towards the limit is capped at ``sqrt(2 a d)`` at a distance ``d`` from it.
    """

    name = "arm"

    def __init__(
        self,
        flange_T_camera: np.ndarray | None = None,
        w_T_base: np.ndarray | None = None,
        *,
        physics_rate_hz: float = 1000.0,
        damping: float = 0.05,
        singular_threshold: float = 0.05,
        gravity: bool = True,
        q_home: np.ndarray | None = None,
        w_T_target: np.ndarray | None = None,
        target_size=(0.3, 0.3, 0.005),
        camera_mass: float = 0.1,
        ik_tol: float = 1e-9,
        ik_max_iter: int = 100,
        seed: int = 0,
        limit_brake_accel: float = 10.0,
    ):
        if physics_rate_hz <= 0:
            raise ValueError("physics_rate_hz must be > 0")
        if limit_brake_accel <= 0:
            raise ValueError("limit_brake_accel must be > 0")
        if damping < 0 or singular_threshold <= 0:
            raise ValueError("damping must be >= 0 and singular_threshold > 0")
        self.flange_T_camera = (
            np.eye(4)
            if flange_T_camera is None
            else check_transform(flange_T_camera, "flange_T_camera")
        )
        self.w_T_base = (
            np.eye(4) if w_T_base is None else check_transform(w_T_base, "w_T_base")
        )
        self.physics_rate_hz = float(physics_rate_hz)
        self.damping = float(damping)
        self.singular_threshold = float(singular_threshold)
        self.q_home = UR5_Q_HOME.copy() if q_home is None else np.asarray(q_home, dtype=float)
        if self.q_home.shape != (6,):
            raise ValueError(f"q_home must have shape (6,), got {self.q_home.shape}")
        self.ik_tol = float(ik_tol)
        self.ik_max_iter = int(ik_max_iter)
        self._seed = int(seed)
        self.limit_brake_accel = float(limit_brake_accel)

        self._model = build_ur5(self.w_T_base, self.flange_T_camera, camera_mass=camera_mass)
        self._skel = self._model.skeleton
        self._camera = self._model.camera
        self.q_lower = self._skel.getPositionLowerLimits().copy()
        self.q_upper = self._skel.getPositionUpperLimits().copy()
        self.dq_max = UR5_VELOCITY_LIMITS.copy()
        self.tau_max = UR5_EFFORT_LIMITS.copy()
        for joint in self._model.joints:
            joint.setActuatorType(dart.dynamics.ActuatorType.SERVO)
            joint.setLimitEnforcement(False)  # enforced in step(); see the module notes

        # A kinematic twin (never stepped) answers camera_pose / jacobian_camera / ik queries
        # without disturbing the simulated state.
        self._twin = self._skel.clone()
        self._twin_camera = self._twin.getBodyNode(LINK_NAMES[-1])

        self.world = dart.simulation.World()
        self.world.setGravity(_GRAVITY if gravity else np.zeros(3))
        self.world.setTimeStep(1.0 / self.physics_rate_hz)
        self.world.addSkeleton(self._skel)
        self.target = None
        if w_T_target is not None:
            self.target = build_target(check_transform(w_T_target, "w_T_target"), target_size)
            self.world.addSkeleton(self.target)

        self._t = 0.0
        self._dq_cmd = np.zeros(6)
        self._velocity_scale = 1.0
        self._s_min = float("nan")
        self._lam = 0.0
        self._last_events: list[dict] = []
        self.limit_events: list[dict] = []
        self._set_state(self.q_home)

    # ------------------------------------------------------------------ kinematics queries

    def camera_pose(self, q) -> np.ndarray:
        """Forward kinematics: the camera pose ``w_T_c`` (4, 4) at joint positions q (6,), rad."""
        self._twin.setPositions(np.asarray(q, dtype=float))
        return self._twin_camera.getWorldTransform().matrix()

    def jacobian_camera(self, q=None) -> np.ndarray:
        """Camera Jacobian in the camera frame, (6, 6), rows (v, w).

        ``twist = J @ qdot`` with twist (v, w) in the camera frame (m/s, rad/s) and qdot in
        rad/s. DART's rows are [angular; linear]; they are swapped here.

        Parameters
        ----------
        q : array-like, shape (6,), optional
            Joint positions, rad; the current simulated ones by default.
        """
        if q is None:
            J = self._skel.getJacobian(self._camera)
        else:
            self._twin.setPositions(np.asarray(q, dtype=float))
            J = self._twin.getJacobian(self._twin_camera)
        return np.vstack([J[3:], J[:3]])

    def joint_velocities(self, twist, q=None):
        """Resolve a camera twist into joint velocities (DLS, then the speed-limit clamp).

        Parameters
        ----------
        twist : array-like, shape (6,)
            (v, w) in the camera frame, m/s and rad/s.
        q : array-like, shape (6,), optional
            Joint positions, rad; the current ones by default.

        Returns
        -------
        dq : ndarray, shape (6,)
            Joint velocities, rad/s, with ``|dq_i| <= dq_max_i``: the whole DLS vector is
            scaled down so that its direction is kept.
        info : dict
            ``dq_dls`` (before the clamp), ``scale`` (<= 1), ``s_min``, ``damping``.
        """
        twist = np.asarray(twist, dtype=float)
        if twist.shape != (6,) or not np.all(np.isfinite(twist)):
            raise ValueError(f"twist must be a finite (6,) vector, got {twist}")
        dq, s_min, lam = dls_solve(
            self.jacobian_camera(q), twist, self.damping, self.singular_threshold
        )
        peak = np.max(np.abs(dq) / self.dq_max)
        scale = 1.0 if peak <= 1.0 else 1.0 / peak
        return dq * scale, {"dq_dls": dq, "scale": scale, "s_min": s_min, "damping": lam}

    def ik(self, w_T_c, q0=None) -> np.ndarray:
        """Inverse kinematics of the camera pose (Newton iterations with a pseudo-inverse).

        Starts from ``q0`` (default ``q_home``), then from deterministic random restarts. The
        error is ``(c_R_w (t* - t), log(c_R_w R*))``, whose derivative at the solution is the
        camera Jacobian, so the iteration converges quadratically. The solution is wrapped by
        multiples of 2π to lie within the joint limits and as close as possible to ``q0``.

        Parameters
        ----------
        w_T_c : array-like, shape (4, 4)
            Desired camera pose in the world.
        q0 : array-like, shape (6,), optional
            First seed, rad.

        Returns
        -------
        q : ndarray, shape (6,)
            Joint positions, rad, reaching the pose within ``ik_tol`` m and rad.

        Raises
        ------
        PlantLimit
            If no seed reaches the pose within ``ik_tol`` (unreachable pose).
        """
        target = check_transform(w_T_c, "w_T_c")
        q0 = self.q_home if q0 is None else np.asarray(q0, dtype=float)
        rng = np.random.default_rng(self._seed)
        best = (np.inf, np.inf)
        for attempt in range(_IK_RESTARTS + 1):
            seed_q = q0 if attempt == 0 else rng.uniform(-np.pi, np.pi, 6)
            q, pos_err, rot_err = self._ik_newton(target, seed_q)
            if pos_err < self.ik_tol and rot_err < self.ik_tol:
                return self._wrap_to_limits(q, q0)
            if max(pos_err, rot_err) < max(best):
                best = (pos_err, rot_err)
        raise PlantLimit(
            f"inverse kinematics failed: camera pose not reached within {self.ik_tol:g} m/rad "
            f"from q_home and {_IK_RESTARTS} restarts (best error {best[0]:.3g} m, "
            f"{best[1]:.3g} rad); the pose is probably out of the UR5's reach"
        )

    def _ik_newton(self, target: np.ndarray, q: np.ndarray):
        """Newton iterations from q; returns the best (q, position error, rotation error)."""
        R_star, t_star = target[:3, :3], target[:3, 3]
        q = np.array(q, dtype=float)
        best = (q.copy(), np.inf, np.inf)
        prev = np.inf
        for _ in range(self.ik_max_iter):
            T = self.camera_pose(q)
            R = T[:3, :3]
            e = np.concatenate([R.T @ (t_star - T[:3, 3]), so3_log(R.T @ R_star)])
            pos_err, rot_err = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            err = max(pos_err, rot_err)
            if err < max(best[1], best[2]):
                best = (q.copy(), pos_err, rot_err)
            # Within tolerance, keep polishing while Newton still halves the error (it reaches
            # ~1e-15 in one or two more steps unless the target is singular).
            if err < _IK_POLISH_TOL or (err < self.ik_tol and err > 0.5 * prev):
                break
            prev = err
            J = self.jacobian_camera(q)
            if err > 1e-3:
                # Light damping far away: robust through singular seeds.
                dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e)
            else:
                dq = np.linalg.lstsq(J, e, rcond=1e-12)[0]
            step = np.max(np.abs(dq))
            if step > _IK_STEP_MAX:
                dq *= _IK_STEP_MAX / step
            q += dq
        return best

    def _wrap_to_limits(self, q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        two_pi = 2.0 * np.pi
        q = q_ref + np.mod(q - q_ref + np.pi, two_pi) - np.pi  # nearest to q_ref
        for i in range(6):
            while q[i] > self.q_upper[i]:
                q[i] -= two_pi
            while q[i] < self.q_lower[i]:
                q[i] += two_pi
        return q

    # ------------------------------------------------------------------ Plant protocol

    def reset(self, w_T_c: np.ndarray) -> None:
        """Put the arm at rest at the IK solution of the camera pose ``w_T_c`` (4, 4).

        Raises
        ------
        PlantLimit
            If the pose is out of reach.
        """
        # Each joint's angle is taken in (-pi, pi]: the most travel before a +-2 pi limit.
        self._set_state(self._wrap_to_limits(self.ik(w_T_c, self.q_home), np.zeros(6)))

    def reset_joints(self, q) -> None:
        """Put the arm at rest at joint positions q (6,), rad."""
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or np.any(q < self.q_lower) or np.any(q > self.q_upper):
            raise ValueError(f"q must be a (6,) vector within the joint limits, got {q}")
        self._set_state(q)

    def _set_state(self, q: np.ndarray) -> None:
        self._skel.setPositions(q)
        self._skel.setVelocities(np.zeros(6))
        self._skel.resetCommands()
        self._skel.clearConstraintImpulses()
        self.world.setTime(0.0)
        self._t = 0.0
        self._dq_cmd = np.zeros(6)
        self._velocity_scale = 1.0
        self._s_min = float("nan")
        self._lam = 0.0
        self._last_events = []
        self.limit_events = []

    def step(self, twist: np.ndarray, dt: float) -> None:
        """Apply the camera twist (v, w) (6,) for ``dt`` seconds.

        The Jacobian and the DLS solution are computed once at the start of the period (a
        joint-velocity command held over the period, as a robot controller receiving commands
        at the camera rate would); the velocity servos then track it for ``n`` physics steps.
        A joint approaching a position limit is braked to stop exactly on it (see
        ``limit_brake_accel``); each joint so bounded is recorded once per call in
        ``state()["limit_events"]`` and in ``limit_events``.
        """
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        dq, info = self.joint_velocities(twist)
        self._dq_cmd = dq
        self._velocity_scale = info["scale"]
        self._s_min = info["s_min"]
        self._lam = info["damping"]

        n = max(1, int(round(dt * self.physics_rate_hz)))
        h = dt / n
        if self.world.getTimeStep() != h:
            self.world.setTimeStep(h)
        events: dict[int, dict] = {}
        skel = self._skel
        two_a = 2.0 * self.limit_brake_accel
        # Fast path: if no joint can come within braking distance of a limit during this
        # period, the per-step bounds below cannot act, so skip them (halves the period time).
        q0 = skel.getPositions()
        v_reach = np.maximum(np.abs(dq), np.abs(skel.getVelocities())) * 1.1 + 1e-3
        reach = v_reach * dt + v_reach**2 / two_a + 1e-3
        if np.all(q0 - reach > self.q_lower) and np.all(q0 + reach < self.q_upper):
            for _ in range(n):
                skel.setCommands(dq)  # SERVO commands reset after every step
                self.world.step()
            self._t += dt
            self._last_events = []
            return
        for k in range(n):
            q = skel.getPositions()
            # Speed bounds that brake at limit_brake_accel and land exactly on a limit (and push
            # back if the torque limits let a joint overshoot).
            d_up = self.q_upper - q
            d_lo = q - self.q_lower
            v_up = np.minimum(d_up / h, np.sqrt(two_a * np.maximum(d_up, 0.0)))
            v_lo = -np.minimum(d_lo / h, np.sqrt(two_a * np.maximum(d_lo, 0.0)))
            cmd = np.clip(dq, v_lo, v_up)
            for i in np.flatnonzero(cmd != dq):
                if i not in events:
                    events[i] = {
                        "t": self._t + k * h,
                        "joint": int(i),
                        "name": JOINT_NAMES[i],
                        "side": "upper" if cmd[i] < dq[i] else "lower",
                        "q": float(q[i]),
                        "dq_commanded": float(dq[i]),
                        "dq_allowed": float(cmd[i]),
                    }
            skel.setCommands(cmd)  # SERVO commands reset after every step
            self.world.step()
        self._t += dt
        self._last_events = [events[i] for i in sorted(events)]
        self.limit_events.extend(self._last_events)

    @property
    def w_T_c(self) -> np.ndarray:
        """Current camera pose in the world, (4, 4)."""
        return self._camera.getWorldTransform().matrix()

    @property
    def skeleton(self) -> dart.dynamics.Skeleton:
        """The simulated DART skeleton (6 DOFs; bodies named as in ``ur5.LINK_NAMES``)."""
        return self._skel

    @property
    def q(self) -> np.ndarray:
        """Current joint positions, (6,), rad."""
        return self._skel.getPositions().copy()

    @property
    def dq(self) -> np.ndarray:
        """Current joint velocities, (6,), rad/s."""
        return self._skel.getVelocities().copy()

    @property
    def time(self) -> float:
        """Simulated time since the last reset, s."""
        return self._t

    def state(self) -> dict:
        """JSON-able snapshot of the arm.

        Keys: ``t`` (s); ``joint_names``; ``q`` (rad), ``dq`` (rad/s), ``dq_cmd`` (rad/s,
        after DLS and clamp), ``effort`` (N·m, servo torques of the last physics step, gravity
        load included); flags ``at_lower_limit``, ``at_upper_limit``, ``effort_saturated`` (per
        joint) and ``velocity_scale`` (< 1 when the speed clamp acted); ``s_min`` and
        ``damping`` of the last DLS; ``limit_events`` of the last step and
        ``limit_event_count`` since reset; ``w_T_c`` and ``link_transforms`` (name -> w_T_link
        as nested lists, 4 x 4).
        """
        q = self._skel.getPositions()
        tau = self._skel.getConstraintForces()
        return {
            "t": float(self._t),
            "joint_names": list(JOINT_NAMES),
            "q": q.tolist(),
            "dq": self._skel.getVelocities().tolist(),
            "dq_cmd": self._dq_cmd.tolist(),
            "effort": tau.tolist(),
            "at_lower_limit": [bool(x) for x in q <= self.q_lower + _AT_LIMIT_TOL],
            "at_upper_limit": [bool(x) for x in q >= self.q_upper - _AT_LIMIT_TOL],
            "effort_saturated": [bool(x) for x in np.abs(tau) >= self.tau_max * (1 - 1e-6)],
            "velocity_scale": float(self._velocity_scale),
            "s_min": None if np.isnan(self._s_min) else float(self._s_min),
            "damping": float(self._lam),
            "limit_events": [dict(e) for e in self._last_events],
            "limit_event_count": len(self.limit_events),
            "w_T_c": self.w_T_c.tolist(),
            "link_transforms": {
                name: body.getWorldTransform().matrix().tolist()
                for name, body in zip(LINK_NAMES, self._model.links, strict=True)
            },
        }

