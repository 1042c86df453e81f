"""Rigid-body and pinhole-camera geometry (pure numpy).

Conventions
-----------
Poses are written ``a_R_b``, ``a_t_b``: they map coordinates in frame ``b`` to frame ``a``,
``X_a = a_R_b @ X_b + a_t_b`` (the paper's ^aR_b, ^at_b). A homogeneous transform ``a_T_b``
is the (4, 4) matrix ``[[a_R_b, a_t_b], [0, 1]]``.

Twists are ``(v, w)``: linear velocity first (m/s), angular velocity second (rad/s), expressed
in the moving (camera) frame, as in eq. (5) of Zhang, Chaumette & Chen (2019).

Points are rows: ``(N, 3)`` arrays of 3-D points or normalised homogeneous image points
``m = K^-1 p`` (eq. 2), ``(N, 2)`` arrays of pixels ``uv``.

Quaternions are ``(x, y, z, w)`` (Foxglove/ROS order). The SO(3)/SE(3) validity checks
(:func:`check_rotation`, :func:`check_transform`) and the quaternion conversions live here
only; other modules call them rather than re-implementing them.

This module is over 400 lines on purpose: it is the single home of the package's frame,
rotation and camera conventions, and splitting it would scatter them again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_EPS_SMALL_ANGLE = 1e-6


def _as_vec3(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {x.shape}")
    return x


def _as_mat3(R, name: str) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {R.shape}")
    return R


def skew(x) -> np.ndarray:
    """Skew-symmetric matrix [x]x such that ``skew(x) @ y == cross(x, y)``.

    Parameters
    ----------
    x : array-like, shape (3,) or (N, 3)

    Returns
    -------
    S : ndarray, shape (3, 3) or (N, 3, 3)
    """
    x = np.asarray(x, dtype=float)
    if x.shape[-1] != 3:
        raise ValueError(f"skew expects vectors of length 3, got shape {x.shape}")
    S = np.zeros(x.shape[:-1] + (3, 3))
    S[..., 0, 1] = -x[..., 2]
    S[..., 0, 2] = x[..., 1]
    S[..., 1, 0] = x[..., 2]
    S[..., 1, 2] = -x[..., 0]
    S[..., 2, 0] = -x[..., 1]
    S[..., 2, 1] = x[..., 0]
    return S


def vee(S) -> np.ndarray:
    """Inverse of :func:`skew`: the vector of the antisymmetric part of S.

    Parameters
    ----------
    S : array-like, shape (3, 3) or (N, 3, 3)

    Returns
    -------
    x : ndarray, shape (3,) or (N, 3)
    """
    S = np.asarray(S, dtype=float)
    if S.shape[-2:] != (3, 3):
        raise ValueError(f"vee expects (3, 3) matrices, got shape {S.shape}")
    return 0.5 * np.stack(
        [S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]],
        axis=-1,
    )


def so3_exp(theta_u) -> np.ndarray:
    """Rotation matrix of the rotation vector θu (Rodrigues' formula).

    Parameters
    ----------
    theta_u : array-like, shape (3,)
        Axis times angle, rad.

    Returns
    -------
    R : ndarray, shape (3, 3)
    """
    w = _as_vec3(theta_u, "theta_u")
    theta2 = float(w @ w)
    W = skew(w)
    if theta2 < _EPS_SMALL_ANGLE**2:
        # Taylor series: sin(t)/t = 1 - t^2/6, (1 - cos t)/t^2 = 1/2 - t^2/24
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        theta = np.sqrt(theta2)
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta2
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R) -> np.ndarray:
    """Rotation vector θu of a rotation matrix, θ in [0, π].

    Accurate near θ = 0 (first-order series) and near θ = π (axis from the symmetric part,
    sign from the antisymmetric part).

    Parameters
    ----------
    R : array-like, shape (3, 3)

    Returns
    -------
    theta_u : ndarray, shape (3,)
        rad.
    """
    R = _as_mat3(R, "R")
    cos_theta = np.clip(0.5 * (np.trace(R) - 1.0), -1.0, 1.0)
    w_sin = vee(R)  # = sin(theta) * u
    sin_theta = np.linalg.norm(w_sin)
    theta = np.arctan2(sin_theta, cos_theta)
    if theta < _EPS_SMALL_ANGLE:
        return w_sin * (1.0 + theta**2 / 6.0)
    if cos_theta > -0.99:
        return w_sin * (theta / sin_theta)
    # Near pi: R + R^T = 2 cos(t) I + 2 (1 - cos t) u u^T
    B = 0.5 * (R + R.T) - cos_theta * np.eye(3)
    k = int(np.argmax(np.diag(B)))
    u = B[:, k] / np.sqrt(max(B[k, k], 1e-300) * (1.0 - cos_theta))
    u /= np.linalg.norm(u)
    if u @ w_sin < 0.0:
        u = -u
    return theta * u


def rotation_angle(R) -> float:
    """Angle of a rotation matrix, rad in [0, π]."""
    return float(np.linalg.norm(so3_log(R)))


def project_to_so3(M) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) to a (3, 3) matrix, det = +1."""
    U, _, Vt = np.linalg.svd(_as_mat3(M, "M"))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


# --------------------------------------------------------------------------------------------
# SO(3) / SE(3) validity checks and quaternions


def check_rotation(R, name: str = "R", atol: float = 1e-6) -> np.ndarray:
    """Validate a rotation matrix: (3, 3), finite, orthonormal to ``atol``, det = +1.

    Parameters
    ----------
    R : array-like
        The matrix to check.
    name : str
        Argument name used in the error message.
    atol : float
        Largest accepted entry of ``|R^T R - I|``.

    Returns
    -------
    R : ndarray, shape (3, 3)
        ``R`` as a float array (not modified).

    Raises
    ------
    ValueError
        Naming ``name``, for a wrong shape, a NaN/inf entry, a non-orthonormal matrix or a
        reflection (det -1).
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"{name} must be a (3, 3) rotation matrix, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name} must be a finite rotation matrix, got non-finite entries")
    if np.max(np.abs(R.T @ R - np.eye(3))) > atol:
        raise ValueError(f"{name} is not a rotation matrix (not orthonormal to {atol:g})")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{name} is not a rotation matrix (det -1: a reflection)")
    return R


def check_transform(T, name: str = "T", atol: float = 1e-6) -> np.ndarray:
    """Validate a homogeneous rigid transform: (4, 4), finite, last row ``[0, 0, 0, 1]``,
    rotation block accepted by :func:`check_rotation` (with ``atol``).

    Returns ``T`` as a float array (not modified); raises ``ValueError`` naming ``name``.
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) homogeneous transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite (4, 4) transform, got non-finite entries")
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-9:
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3]}")
    check_rotation(T[:3, :3], f"{name}[:3, :3]", atol)
    return T


def quaternion_from_matrix(R, *, check: bool = True) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` (Foxglove/ROS order) of a rotation matrix, ``w >= 0``.

    Parameters
    ----------
    R : array-like, shape (3, 3)
        Rotation matrix (checked with :func:`check_rotation` unless ``check`` is False: for
        rotations the code computed itself, e.g. every logged frame).

    Returns
    -------
    q : ndarray, shape (4,)
        ``(x, y, z, w)``.

    Notes
    -----
    Shepperd's method: the square root is taken of the largest of ``1 + trace`` and
    ``1 + 2 R_ii - trace``, so the result stays accurate near 180 degrees.
    """
    R = check_rotation(R) if check else np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    i = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    elif i == 1:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q = [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif i == 2:
        s = 2.0 * math.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 0.0))
        q = [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 0.0))
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def matrix_from_quaternion(q) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion ``(x, y, z, w)`` of any non-zero norm
    (normalised first); raises ``ValueError`` for a wrong shape, NaN/inf or zero ``q``."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(n) or n == 0:
        raise ValueError(f"q must be a finite non-zero (4,) quaternion, got {q}")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def make_T(R, t) -> np.ndarray:
    """Homogeneous (4, 4) transform from R (3, 3) and t (3,)."""
    T = np.eye(4)
    T[:3, :3] = _as_mat3(R, "R")
    T[:3, 3] = _as_vec3(t, "t")
    return T


def se3_inverse(T) -> np.ndarray:
    """Inverse of a homogeneous transform: ``b_T_a`` from ``a_T_b``."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"T must have shape (4, 4), got {T.shape}")
    R = T[:3, :3]
    return make_T(R.T, -R.T @ T[:3, 3])


def se3_compose(*Ts) -> np.ndarray:
    """Product of homogeneous transforms, ``se3_compose(a_T_b, b_T_c) == a_T_c``."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=float)
    return out


def se3_exp(twist) -> np.ndarray:
    """Exponential of a twist (v, w): the displacement after moving with a constant body
    twist for unit time.

    Parameters
    ----------
    twist : array-like, shape (6,)
        (v, w) in m and rad (velocity times duration).

    Returns
    -------
    T : ndarray, shape (4, 4)
        ``a_T_b`` of the frame ``b`` reached from frame ``a``.
    """
    xi = np.asarray(twist, dtype=float)
    if xi.shape != (6,):
        raise ValueError(f"twist must have shape (6,), got {xi.shape}")
    v, w = xi[:3], xi[3:]
    theta2 = float(w @ w)
    W = skew(w)
    if theta2 < _EPS_SMALL_ANGLE**2:
        b = 0.5 - theta2 / 24.0
        c = 1.0 / 6.0 - theta2 / 120.0
    else:
        theta = np.sqrt(theta2)
        b = (1.0 - np.cos(theta)) / theta2
        c = (theta - np.sin(theta)) / (theta2 * theta)
    V = np.eye(3) + b * W + c * (W @ W)
    return make_T(so3_exp(w), V @ v)


def rpy_to_R(rpy) -> np.ndarray:
    """Rotation from roll, pitch, yaw (rad): ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    r, p, y = _as_vec3(rpy, "rpy")
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def R_to_rpy(R) -> np.ndarray:
    """Roll, pitch, yaw (rad) of ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; pitch in [-π/2, π/2]."""
    R = _as_mat3(R, "R")
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = np.arctan2(-R[0, 1], R[1, 1])
    return np.array([roll, pitch, yaw])


def transform_points(a_R_b, a_t_b, X_b) -> np.ndarray:
    """``X_a = a_R_b X_b + a_t_b`` for rows of points, (N, 3) -> (N, 3)."""
    return np.asarray(X_b, dtype=float) @ np.asarray(a_R_b).T + np.asarray(a_t_b)


def homogenize(m) -> np.ndarray:
    """Scale rows of homogeneous points so that the last coordinate is 1."""
    m = np.asarray(m, dtype=float)
    return m / m[..., 2:3]


def pixels_to_normalized(uv, K_inv) -> np.ndarray:
    """Normalised homogeneous points ``m = K^-1 p`` (eq. 2) of pixels, (N, 2) -> (N, 3)."""
    uv = np.asarray(uv, dtype=float)
    return np.column_stack([uv, np.ones(len(uv))]) @ np.asarray(K_inv).T


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """Pinhole camera with intrinsics K and an image of ``width`` x ``height`` pixels.

    Pixel ``p = K m`` for the normalised homogeneous point ``m = (X/Z, Y/Z, 1)`` (eq. 2).

    Equality is identity (``eq=False``): a field-wise ``==`` of the ``K`` arrays would be
    ambiguous. Compare ``K``, ``width`` and ``height`` explicitly for value equality.
    """

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite (3, 3) matrix, got {K}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-12 or np.any(K[2, :2]):
            raise ValueError("K must be upper triangular with fx, fy > 0 and K[2, 2] = 1")
        if self.width <= 0 or self.height <= 0:
            raise ValueError("image width and height must be positive")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "K_inv", np.linalg.inv(K))

    @classmethod
    def from_params(cls, fx, fy, cx, cy, width, height) -> PinholeCamera:
        """Camera from focal lengths and principal point, px."""
        return cls(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), int(width),
                   int(height))

    def pixels_to_normalized(self, uv) -> np.ndarray:
        """Normalised homogeneous points ``m = K^-1 p`` (eq. 2), (N, 2) -> (N, 3)."""
        return pixels_to_normalized(uv, self.K_inv)

    def normalized_to_pixels(self, m) -> np.ndarray:
        """Pixels ``p = K m`` of normalised homogeneous points, (N, 3) -> (N, 2)."""
        p = np.asarray(m, dtype=float) @ self.K.T
        return p[:, :2] / p[:, 2:3]

    def project(self, c_R_w, c_t_w, X_w):
        """Project world points into the camera.

        Parameters
        ----------
        c_R_w, c_t_w : array-like, shape (3, 3), (3,)
            Pose of the world in the camera frame.
        X_w : array-like, shape (N, 3)
            Points, m.

        Returns
        -------
        m : ndarray, shape (N, 3)
            Normalised homogeneous points (X/Z, Y/Z, 1).
        uv : ndarray, shape (N, 2)
            Pixels.
        Z : ndarray, shape (N,)
            Depths along the optical axis, m (negative behind the camera).
        """
        X_c = transform_points(c_R_w, c_t_w, X_w)
        Z = X_c[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            m = X_c / Z[:, None]
        return m, self.normalized_to_pixels(m), Z

    def in_front(self, Z, min_depth: float = 1e-3) -> np.ndarray:
        """Boolean mask of depths at least ``min_depth`` m in front of the camera."""
        return np.asarray(Z) > min_depth

    def in_image(self, uv, margin: float = 0.0) -> np.ndarray:
        """Boolean mask of pixels at least ``margin`` px inside the image border."""
        uv = np.asarray(uv, dtype=float)
        return (
            np.isfinite(uv).all(axis=1)
            & (uv[:, 0] >= margin)
            & (uv[:, 0] <= self.width - 1 - margin)
            & (uv[:, 1] >= margin)
            & (uv[:, 1] <= self.height - 1 - margin)
        )

    def border_distance(self, uv) -> np.ndarray:
        """Signed distance of each pixel to the nearest image border, px (negative outside)."""
        uv = np.asarray(uv, dtype=float)
        return np.minimum.reduce(
            [uv[:, 0], self.width - 1 - uv[:, 0], uv[:, 1], self.height - 1 - uv[:, 1]]
        )


def add_pixel_noise(uv, std_px: float, rng: np.random.Generator) -> np.ndarray:
    """Add zero-mean Gaussian pixel noise of ``std_px`` px drawn from ``rng``, (N, 2)."""
    uv = np.asarray(uv, dtype=float)
    if std_px < 0:
        raise ValueError("pixel noise std must be >= 0")
    if std_px == 0:
        return uv.copy()
    return uv + rng.normal(0.0, std_px, size=uv.shape)
