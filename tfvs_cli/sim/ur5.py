"""A UR5 arm built in code with dartpy from its published Denavit-Hartenberg parameters.

Source of the model
-------------------
Kinematics: Universal Robots, "DH Parameters for calculations of kinematics and dynamics"
(https://www.universal-robots.com/articles/ur/application-installation/dh-parameters-for-calculations-of-kinematics-and-dynamics/,
earlier FAQ 45257), UR5 (CB3) row, also printed as Table C.3 "UR5 serie 3" of the CB3 manual:

======  ========  =========  ========  =======
joint   theta     a [m]      d [m]     alpha
======  ========  =========  ========  =======
1       q1        0          0.089159  π/2
2       q2        -0.425     0         0
3       q3        -0.39225   0         0
4       q4        0          0.10915   π/2
5       q5        0          0.09465   -π/2
6       q6        0          0.0823    0
======  ========  =========  ========  =======

with the standard (distal) DH convention
``(i-1)_T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``. Body ``i`` of the skeleton *is* DH
frame ``i``; DH frame 0 is the base and DH frame 6 is the tool flange (``tool0`` of ROS-I).

Dynamics: link masses and centres of mass (in the DH link frames) from the same UR page for the
UR5 (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879 kg; the forearm mass 2.275 kg is the one of the
ROS-Industrial ``ur_description`` URDF, the UR page gives 2.33 kg). UR publishes no inertia
tensors for the UR5, so each link is a solid cylinder about its centre of mass, with radii and
lengths after the ``cylinder_inertial`` approximation of ``ur_description`` (wrist radius
0.06 m, not that file's 0.6 m typo).

Limits: joint range ±360° (±2π rad) on every joint and joint speed 180°/s (π rad/s), from the
UR5 data sheet; torques 150 N·m (base, shoulder, elbow) and 28 N·m (wrists), as in
``ur_description``'s UR5 joint limits. :func:`build_ur5` switches DART's position-limit
enforcement on; :class:`tfvs_cli.sim.arm.ArmPlant` turns it off and enforces the limits itself
(see the dartpy note there).

The camera is a small body welded to the flange through the hand-eye transform
``flange_T_camera``; its Jacobian in its own frame is the camera Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass

import dartpy as dart
import numpy as np

from tfvs_cli.geometry import check_transform

#: DH parameters of the UR5 (CB3), standard convention: d, a (m), alpha (rad).
UR5_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
UR5_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
UR5_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

#: Link masses, kg, and centres of mass in the DH link frames, m.
UR5_MASSES = np.array([3.7, 8.393, 2.275, 1.219, 1.219, 0.1879])
UR5_COMS = np.array(
    [
        [0.0, -0.02561, 0.00193],
        [0.2125, 0.0, 0.11336],
        [0.15, 0.0, 0.0265],
        [0.0, -0.0018, 0.01634],
        [0.0, 0.0018, 0.01634],
        [0.0, 0.0, -0.001159],
    ]
)
#: Cylinder approximation of each link: radius (m), length (m), axis in the DH link frame.
UR5_CYLINDERS = (
    (0.06, 0.15, 1),  # shoulder housing, vertical (= y of DH frame 1)
    (0.06, 0.56, 0),  # upper arm along x2
    (0.06, 0.50, 0),  # forearm along x3
    (0.06, 0.12, 1),  # wrist 1 housing along joint-4 axis (= y4)
    (0.06, 0.12, 1),  # wrist 2 housing along joint-5 axis (= y5)
    (0.0375, 0.0345, 2),  # wrist 3 / flange along z6
)

#: Joint limits: position (rad), velocity (rad/s), effort (N·m).
UR5_POSITION_LIMIT = 2.0 * np.pi
UR5_VELOCITY_LIMITS = np.full(6, np.pi)
UR5_EFFORT_LIMITS = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])

#: A home configuration away from the shoulder, elbow and wrist singularities, with the flange
#: z axis pointing down (world -z when the base is upright), rad.
UR5_Q_HOME = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])

JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
LINK_NAMES = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",  # DH frame 6 = flange
    "camera_link",
)


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard DH link transform ``(i-1)_T_i = Rz(theta) Tz(d) Tx(a) Rx(alpha)``, (4, 4)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def cylinder_inertia(mass: float, radius: float, length: float, axis: int) -> np.ndarray:
    """Moment of inertia of a solid cylinder about its centre, (3, 3), kg·m².

    Parameters
    ----------
    mass : float
        kg.
    radius, length : float
        m.
    axis : int
        Index (0, 1, 2) of the link-frame axis the cylinder lies along.
    """
    axial = 0.5 * mass * radius**2
    transverse = mass * (3.0 * radius**2 + length**2) / 12.0
    diag = np.full(3, transverse)
    diag[axis] = axial
    return np.diag(diag)


@dataclass
class UR5Model:
    """Handles to the pieces of a built UR5 skeleton.

    Attributes
    ----------
    skeleton : dartpy.dynamics.Skeleton
        Fixed-base skeleton with 6 revolute DOFs (``getNumDofs() == 6``).
    joints : list of dartpy.dynamics.RevoluteJoint
        The six arm joints, base to flange.
    links : list of dartpy.dynamics.BodyNode
        base, the six DH links (the last one is the flange), the camera body.
    camera : dartpy.dynamics.BodyNode
        The camera body; its frame is the camera frame.
    """

    skeleton: dart.dynamics.Skeleton
    joints: list
    links: list
    camera: dart.dynamics.BodyNode

    @property
    def flange(self) -> dart.dynamics.BodyNode:
        return self.links[6]


def build_ur5(
    w_T_base: np.ndarray | None = None,
    flange_T_camera: np.ndarray | None = None,
    *,
    camera_mass: float = 0.1,
    name: str = "ur5",
) -> UR5Model:
    """Build the UR5 skeleton with an eye-in-hand camera body.

    Parameters
    ----------
    w_T_base : array-like, shape (4, 4), optional
        Pose of the base (DH frame 0) in the world; identity by default.
    flange_T_camera : array-like, shape (4, 4), optional
        Hand-eye transform, camera frame to flange (DH frame 6) coordinates; identity by
        default.
    camera_mass : float
        Mass of the camera body, kg (a small industrial camera; > 0 as DART needs positive
        masses). Its inertia is that of a 5 cm cube.
    name : str
        Skeleton name (unique within a world).

    Returns
    -------
    UR5Model
    """
    w_T_base = np.eye(4) if w_T_base is None else check_transform(w_T_base, "w_T_base")
    flange_T_camera = (
        np.eye(4)
        if flange_T_camera is None
        else check_transform(flange_T_camera, "flange_T_camera")
    )
    if camera_mass <= 0:
        raise ValueError("camera_mass must be > 0 kg")

    skel = dart.dynamics.Skeleton(name)
    base_joint, base = skel.createWeldJointAndBodyNodePair()
    base_joint.setName("base_joint")
    base.setName(LINK_NAMES[0])
    base_joint.setTransformFromParentBodyNode(dart.math.Isometry3(w_T_base))
    # The base is welded to the world, so its inertia never matters; ur_description's 4 kg.
    base.setInertia(dart.dynamics.Inertia(4.0, np.zeros(3), 0.0072 * np.eye(3)))

    joints, links = [], [base]
    parent = base
    for i in range(6):
        props = dart.dynamics.RevoluteJointProperties()
        props.mName = JOINT_NAMES[i]
        props.mAxis = np.array([0.0, 0.0, 1.0])  # DH joints turn about z of frame i-1
        # child = parent * Rz(q) * inv(T_ChildBodyToJoint): the fixed part of the DH product.
        fixed = dh_transform(0.0, UR5_D[i], UR5_A[i], UR5_ALPHA[i])
        props.mT_ChildBodyToJoint = dart.math.Isometry3(np.linalg.inv(fixed))
        joint, body = skel.createRevoluteJointAndBodyNodePair(parent, props)
        body.setName(LINK_NAMES[i + 1])
        radius, length, axis = UR5_CYLINDERS[i]
        body.setInertia(
            dart.dynamics.Inertia(
                UR5_MASSES[i], UR5_COMS[i], cylinder_inertia(UR5_MASSES[i], radius, length, axis)
            )
        )
        joint.setPositionLowerLimit(0, -UR5_POSITION_LIMIT)
        joint.setPositionUpperLimit(0, UR5_POSITION_LIMIT)
        joint.setVelocityLowerLimit(0, -UR5_VELOCITY_LIMITS[i])
        joint.setVelocityUpperLimit(0, UR5_VELOCITY_LIMITS[i])
        joint.setForceLowerLimit(0, -UR5_EFFORT_LIMITS[i])
        joint.setForceUpperLimit(0, UR5_EFFORT_LIMITS[i])
        joint.setLimitEnforcement(True)
        joints.append(joint)
        links.append(body)
        parent = body

    cam_joint, camera = skel.createWeldJointAndBodyNodePair(parent)
    cam_joint.setName("camera_joint")
    camera.setName(LINK_NAMES[7])
    cam_joint.setTransformFromParentBodyNode(dart.math.Isometry3(flange_T_camera))
    camera.setInertia(
        dart.dynamics.Inertia(camera_mass, np.zeros(3), camera_mass * 0.05**2 / 6.0 * np.eye(3))
    )
    links.append(camera)
    return UR5Model(skeleton=skel, joints=joints, links=links, camera=camera)


def build_target(
    w_T_o: np.ndarray, size=(0.3, 0.3, 0.005), *, name: str = "target"
) -> dart.dynamics.Skeleton:
    """A static box (the target plate) centred at ``w_T_o``.

    Parameters
    ----------
    w_T_o : array-like, shape (4, 4)
        Pose of the target frame in the world; the box is centred on it, axes aligned.
    size : array-like, shape (3,)
        Box edge lengths along the target's x, y, z, m.
    name : str
        Skeleton name.

    Returns
    -------
    dartpy.dynamics.Skeleton
        A one-body skeleton welded to the world, with visual and collision aspects.
    """
    w_T_o = check_transform(w_T_o, "w_T_o")
    skel = dart.dynamics.Skeleton(name)
    joint, body = skel.createWeldJointAndBodyNodePair()
    joint.setName(f"{name}_joint")
    body.setName(f"{name}_link")
    joint.setTransformFromParentBodyNode(dart.math.Isometry3(w_T_o))
    shape = dart.dynamics.BoxShape(np.asarray(size, dtype=float))
    node = body.createShapeNode(shape)
    node.createVisualAspect()
    node.createCollisionAspect()
    skel.setMobile(False)
    return skel
