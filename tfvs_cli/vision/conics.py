"""Conics of projected discs: image ellipses, their centroids and moments, and the
perspective bias of disc centroids (pure numpy; shared by :mod:`tfvs_cli.vision.render` and
:mod:`tfvs_cli.vision.blobs`).

Projected discs
---------------
A disc of radius ``r`` with centre ``C`` and unit normal ``n`` (camera frame) is the image of
the unit disc under the plane homography ``H = K [r e1, r e2, C]`` (``e1, e2`` an orthonormal
basis of the disc plane). Its image is the ellipse ``p^T S p <= 0`` of the conic
``S = H^-T diag(1, 1, -1) H^-1`` when the whole disc is in front of the camera
(:func:`disc_image_conics`). Pixels follow :mod:`tfvs_cli.vision.render`'s convention (pixel
centres at integer coordinates).

Centroid versus centre
----------------------
Under perspective the centroid of a projected disc (the centre of its image ellipse,
:func:`conic_centres`) is not the projection of the disc centre. :func:`disc_centroid_bias`
gives the exact difference from the scene geometry. :func:`correct_centroid_bias` removes it
from measured blobs: the image of the disc centre is the pole, with respect to the image
ellipse, of the vanishing line ``K^-T n`` of the disc plane; the ellipse comes from the
blob's second moments (:func:`conic_from_moments`) and the normal ``n`` from the ellipse
itself (two candidates, see :func:`disc_from_conic`); the candidate nearest a rough hint is
kept or, without a hint, the one shared by all blobs (parallel discs, as on the paper's
target).
"""

from __future__ import annotations

import numpy as np

from tfvs_cli.geometry import PinholeCamera, transform_points

#: Variance of the unit pixel box filter, px^2: an area-sampled (anti-aliased) image of a
#: shape has second moments larger by this much than the shape itself.
PIXEL_BOX_VARIANCE = 1.0 / 12.0

#: Depth below which a point counts as "behind the camera", m.
MIN_DEPTH = 1e-3


# --------------------------------------------------------------------------------------------
# Conics of projected discs
# --------------------------------------------------------------------------------------------


def _as_points(X, name: str) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim == 1:
        X = X[None, :]
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {X.shape}")
    return X


def plane_basis(normals) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal in-plane axes ``e1, e2`` of planes with the given normals.

    Parameters
    ----------
    normals : array-like, shape (N, 3)
        Plane normals (need not be unit length).

    Returns
    -------
    e1, e2 : ndarray, shape (N, 3)
        Unit vectors with ``e1 x e2 = n / |n|``.
    """
    n = _as_points(normals, "normals")
    n = n / _row_norms(n)
    # Cross with the world axis least aligned with n: well conditioned for every n.
    helper = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    e1 = _cross(helper, n)
    e1 /= _row_norms(e1)
    e2 = _cross(n, e1)
    return e1, e2


def _row_norms(X: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(X, axis=1, keepdims=True)`` of (N, 3) rows, bit for bit (the same
    squares summed in the same order), without its overhead."""
    S = X * X
    return np.sqrt(S[:, 0] + S[:, 1] + S[:, 2])[:, None]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of (N, 3) rows, bit for bit (the same products and differences), ~10x
    faster on a few rows."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def disc_image_conics(camera: PinholeCamera, c_R_w, c_t_w, centers_w, normals_w, radius_m,
                      *, min_depth: float = MIN_DEPTH):
    """Image conics of 3-D discs.

    Parameters
    ----------
    camera : PinholeCamera
    c_R_w, c_t_w : array-like, shape (3, 3), (3,)
        Pose of the world in the camera frame.
    centers_w, normals_w : array-like, shape (N, 3)
        Disc centres (m) and normals in the world frame.
    radius_m : float or array-like, shape (N,)
        Disc radii, m.
    min_depth : float
        A disc is *valid* only if every point of its rim is at least this deep, m.

    Returns
    -------
    S : ndarray, shape (N, 3, 3)
        Symmetric conic matrices in pixel coordinates: ``p^T S p < 0`` strictly inside the
        ellipse (``p = (u, v, 1)``), = 0 on its rim; the upper-left 2 x 2 block is positive
        definite with unit trace. NaN for invalid discs.
    valid : ndarray of bool, shape (N,)
        Whole disc in front of the camera and not seen exactly edge-on.
    """
    C_w = _as_points(centers_w, "centers_w")
    n_w = _as_points(normals_w, "normals_w")
    if C_w.shape != n_w.shape:
        raise ValueError("centers_w and normals_w must have the same shape")
    r = np.broadcast_to(np.asarray(radius_m, dtype=float), (len(C_w),))
    if np.any(r <= 0):
        raise ValueError("disc radii must be positive")
    R = np.asarray(c_R_w, dtype=float)
    C_c = transform_points(R, c_t_w, C_w)
    n_c = n_w @ R.T
    e1, e2 = plane_basis(n_c)
    n_c = _cross(e1, e2)
    # Lowest rim point: Z_min = C_z - r * sqrt(e1_z^2 + e2_z^2).
    z_min = C_c[:, 2] - r * np.hypot(e1[:, 2], e2[:, 2])
    # Edge-on discs project to a segment: the plane homography is singular.
    facing = np.abs(np.einsum("ij,ij->i", n_c, C_c)) > 1e-9 * _row_norms(C_c)[:, 0]
    valid = (z_min > min_depth) & facing
    S = np.full((len(C_w), 3, 3), np.nan)
    C0 = np.diag([1.0, 1.0, -1.0])
    # Stacked matmul and inv run the same BLAS/LAPACK call per disc as one disc at a time
    # (the same bits, checked on 27,000 random discs), without a Python loop.
    k = np.flatnonzero(valid)
    H = camera.K @ np.stack([r[k, None] * e1[k], r[k, None] * e2[k], C_c[k]], axis=2)
    H_inv = np.linalg.inv(H)
    Sk = np.swapaxes(H_inv, 1, 2) @ C0 @ H_inv
    # Inside the disc q^T C0 q < 0, so the 2x2 block is already positive definite for an
    # ellipse; the unit trace only fixes the scale.
    S[k] = Sk / (Sk[:, 0, 0] + Sk[:, 1, 1])[:, None, None]
    return S, valid


def conic_centres(S) -> np.ndarray:
    """Centres of ellipses given as conic matrices (the pole of the line at infinity).

    Parameters
    ----------
    S : array-like, shape (N, 3, 3) or (3, 3)

    Returns
    -------
    uv : ndarray, shape (N, 2) or (2,)
        Ellipse centres, px (the area centroid of the filled ellipse).
    """
    S = np.asarray(S, dtype=float)
    single = S.ndim == 2
    S = S[None] if single else S
    out = np.full((len(S), 2), np.nan)
    for k, Sk in enumerate(S):
        if np.all(np.isfinite(Sk)):
            out[k] = -np.linalg.solve(Sk[:2, :2], Sk[:2, 2])
    return out[0] if single else out


def ellipse_params(S: np.ndarray):
    """Centre ``x0`` (2,) and matrix ``M`` (2, 2) with ellipse ``(x - x0)^T M (x - x0) <= 1``,
    or None if the conic is not a real ellipse."""
    x0, M, ok = ellipse_params_stack(np.asarray(S)[None])
    return (x0[0], M[0]) if ok[0] else None


def ellipse_params_stack(S: np.ndarray):
    """:func:`ellipse_params` of a stack of conics, without a Python loop.

    Parameters
    ----------
    S : ndarray, shape (N, 3, 3)

    Returns
    -------
    x0 : ndarray, shape (N, 2)
        Ellipse centres, px (NaN where not ``ok``).
    M : ndarray, shape (N, 2, 2)
        Ellipse matrices, 1/px^2 (NaN where not ``ok``).
    ok : ndarray of bool, shape (N,)
        The conic is a real ellipse.
    """
    S = np.asarray(S, dtype=float)
    n = len(S)
    x0, M = np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan)
    ok = np.isfinite(S).reshape(n, 9).all(axis=1)
    A = S[:, :2, :2]
    ok[ok] = (np.linalg.det(A[ok]) > 0) & (A[ok, 0, 0] > 0)  # solve needs a regular A
    A, b, c = A[ok], S[ok, :2, 2], S[ok, 2, 2]
    # stacked solve and matmul: the LAPACK and dot calls of one conic at a time, bit for bit
    x = np.linalg.solve(A, b[:, :, None])
    k = (b[:, None, :] @ x)[:, 0, 0] - c  # = -(value of the conic at its centre)
    idx = np.flatnonzero(ok)
    real = k > 0
    ok[idx[~real]] = False
    x0[idx[real]] = -x[real, :, 0]
    M[idx[real]] = A[real] / k[real, None, None]
    return x0, M, ok


def ellipse_area(S) -> np.ndarray:
    """Areas of the ellipses ``p^T S p <= 0``, px^2 (NaN where ``S`` is not an ellipse).

    Parameters
    ----------
    S : array-like, shape (N, 3, 3)
    """
    S = np.asarray(S, dtype=float)
    out = np.full(len(S), np.nan)
    for k, Sk in enumerate(S):
        p = ellipse_params(Sk)
        if p is not None:
            out[k] = np.pi / np.sqrt(np.linalg.det(p[1]))
    return out


# --------------------------------------------------------------------------------------------
# Disc centroid bias and its correction
# --------------------------------------------------------------------------------------------


def projected_disc_centroids(camera: PinholeCamera, c_R_w, c_t_w, centers_w, normals_w,
                             radius_m) -> np.ndarray:
    """Exact area centroids (ellipse centres) of the projected discs, (N, 2) px.

    NaN for discs not entirely in front of the camera. Parameters as in
    :func:`disc_centroid_bias`.
    """
    S, _ = disc_image_conics(camera, c_R_w, c_t_w, centers_w, normals_w, radius_m)
    return conic_centres(S)


def disc_centroid_bias(camera: PinholeCamera, c_R_w, c_t_w, centers, normals,
                       radius) -> np.ndarray:
    """Perspective bias of disc centroids: image-ellipse centre minus projected disc centre.

    Parameters
    ----------
    camera : PinholeCamera
    c_R_w, c_t_w : array-like, shape (3, 3), (3,)
        Pose of the world in the camera frame.
    centers, normals : array-like, shape (N, 3)
        Disc centres (m) and normals, world frame.
    radius : float or array-like, shape (N,)
        Disc radii, m.

    Returns
    -------
    bias : ndarray, shape (N, 2)
        px; NaN for discs not entirely in front of the camera.

    Notes
    -----
    The bias grows like ``f (r / Z)^2`` times the tilt of the disc relative to the viewing
    ray; it vanishes for a disc facing the camera on the optical axis.
    """
    centroids = projected_disc_centroids(camera, c_R_w, c_t_w, centers, normals, radius)
    _, uv, _ = camera.project(c_R_w, c_t_w, np.asarray(centers, dtype=float).reshape(-1, 3))
    return centroids - uv


def conic_from_moments(centroid, covariance, *, extra_variance_px2: float = PIXEL_BOX_VARIANCE
                       ) -> np.ndarray:
    """Conic (3, 3) of the filled ellipse with the given centroid and second moments.

    A uniformly filled ellipse ``(x - c)^T M (x - c) <= 1`` has covariance ``M^-1 / 4``.

    Parameters
    ----------
    centroid : array-like, shape (2,)
        px.
    covariance : array-like, shape (2, 2)
        Measured second central moments, px^2.
    extra_variance_px2 : float
        Isotropic variance to remove first: the pixel box filter (1/12) plus the square of
        any Gaussian blur sigma.

    Returns
    -------
    S : ndarray, shape (3, 3)
        Negative inside the ellipse, upper-left block of unit trace.
    """
    c = np.asarray(centroid, dtype=float)
    Sig = np.asarray(covariance, dtype=float) - extra_variance_px2 * np.eye(2)
    A = np.linalg.inv(4.0 * Sig)
    b = -A @ c
    S = np.block([[A, b[:, None]], [b[None, :], np.array([[c @ A @ c - 1.0]])]])
    return S / np.trace(A)


def centre_projection_from_conic(camera: PinholeCamera, S, normal_c) -> np.ndarray:
    """Image of a circle's centre from its image conic and its plane normal.

    The centre of a circle is the pole of the plane's line at infinity; projectively, its
    image is the pole of the vanishing line ``l = K^-T n`` with respect to the image conic.

    Parameters
    ----------
    camera : PinholeCamera
    S : array-like, shape (3, 3)
        Image conic of the circle, px.
    normal_c : array-like, shape (3,)
        Normal of the circle's plane in the camera frame (either sign).

    Returns
    -------
    uv : ndarray, shape (2,)
        px.
    """
    l = camera.K_inv.T @ np.asarray(normal_c, dtype=float)
    p = np.linalg.solve(np.asarray(S, dtype=float), l)
    return p[:2] / p[2]


def disc_from_conic(camera: PinholeCamera, S, radius_m: float):
    """The two 3-D circles of radius ``radius_m`` whose image is the conic ``S``.

    The viewing cone ``m^T (K^T S K) m = 0`` with eigenvalues ``l1 >= l2 > 0 > l3`` is cut in
    circles by the planes with normals ``V (+-sqrt(l1 - l2), 0, sqrt(l2 - l3))`` (``V`` the
    eigenvectors); the radius fixes the distance.

    Parameters
    ----------
    camera : PinholeCamera
    S : array-like, shape (3, 3)
        Image conic (an ellipse), px.
    radius_m : float
        Circle radius, m.

    Returns
    -------
    centers_c : ndarray, shape (2, 3)
        Circle centres in the camera frame, m.
    normals_c : ndarray, shape (2, 3)
        Unit normals, pointing towards the camera.
    """
    Q = camera.K.T @ np.asarray(S, dtype=float) @ camera.K
    Q = 0.5 * (Q + Q.T)
    lam, V = np.linalg.eigh(Q)
    if np.sum(lam > 0) == 1:
        lam, V = -lam[::-1], V[:, ::-1]
    else:
        lam, V = lam[::-1], V[:, ::-1]  # descending: l1 >= l2 > 0 > l3
    l1, l2, l3 = lam
    if not (l2 > 0 > l3):
        raise ValueError("conic is not the image of a circle in front of the camera")
    a, b = np.sqrt(max(l1 - l2, 0.0)), np.sqrt(l2 - l3)
    centers, normals = [], []
    for s in (1.0, -1.0):
        n = np.array([s * a, 0.0, b])  # plane n . X = d (eigen-coordinates, unnormalised)
        m = np.array([s * a, 0.0, -b])
        # On that plane the cone is the sphere l2 |X|^2 + d (m . X) = 0: take d = 1, scale.
        Xs = -m / (2.0 * l2)
        rho = np.linalg.norm(m) / (2.0 * l2)
        nn = n @ n
        C = Xs + ((1.0 - n @ Xs) / nn) * n
        r1 = np.sqrt(max(rho**2 - (1.0 - n @ Xs) ** 2 / nn, 1e-300))
        C = V @ (C * (radius_m / r1))
        if C[2] < 0:  # the other nappe of the cone: d = -1
            C = -C
        nc = V @ (n / np.sqrt(nn))
        if nc @ C > 0:
            nc = -nc
        centers.append(C)
        normals.append(nc)
    return np.array(centers), np.array(normals)


def correct_centroid_bias(camera: PinholeCamera, centroids, covariances, normal_hints_c=None,
                          *, extra_variance_px2: float = PIXEL_BOX_VARIANCE) -> np.ndarray:
    """Images of the disc centres from measured blob moments (removes the centroid bias).

    Each blob's ellipse (:func:`conic_from_moments`) admits two disc normals, mirror images
    about the viewing ray (:func:`disc_from_conic`); one is chosen, then the centre's image is
    the pole of that plane's vanishing line (:func:`centre_projection_from_conic`).

    Parameters
    ----------
    camera : PinholeCamera
    centroids : array-like, shape (N, 2)
        Blob centroids, px (intensity-weighted, from :func:`find_blobs`).
    covariances : array-like, shape (N, 2, 2)
        Blob second moments, px^2.
    normal_hints_c : array-like, shape (3,) or (N, 3), optional
        Rough disc normals in the camera frame (either sign), e.g. from the previous pose
        estimate; of the two candidates the one nearest the hint is kept. The hint must
        separate the candidates: "facing the camera" does not. If None, all discs are
        assumed parallel (one target plane orientation, as the paper's dots): the normal
        shared by one candidate of every blob is chosen. That needs blobs spread over the
        image (the wrong candidates then disagree) and at least 2 blobs.
    extra_variance_px2 : float
        Pixel box variance (1/12) plus the blur variance, px^2.

    Returns
    -------
    uv : ndarray, shape (N, 2)
        Estimated projections of the disc centres, px (the centroid itself where the
        moments do not describe an ellipse).
    """
    cen = np.asarray(centroids, dtype=float).reshape(-1, 2)
    cov = np.asarray(covariances, dtype=float).reshape(-1, 2, 2)
    out = cen.copy()
    conics, cands, ok = [], np.zeros((len(cen), 2, 3)), np.zeros(len(cen), bool)
    for k in range(len(cen)):
        try:
            S = conic_from_moments(cen[k], cov[k], extra_variance_px2=extra_variance_px2)
            _, cands[k] = disc_from_conic(camera, S, 1.0)
            ok[k] = True
        except (np.linalg.LinAlgError, ValueError):
            S = None
        conics.append(S)
    if not ok.any():
        return out
    if normal_hints_c is None:
        # Consensus: the candidate best supported by one candidate of every other blob.
        flat = cands[ok].reshape(-1, 3)
        support = np.abs(np.einsum("kjc,mc->mkj", cands[ok], flat)).max(axis=2).sum(axis=1)
        shared = flat[int(np.argmax(support))]
        hints = np.broadcast_to(shared, (len(cen), 3))
    else:
        hints = np.broadcast_to(np.asarray(normal_hints_c, dtype=float), (len(cen), 3))
    for k in np.flatnonzero(ok):
        h = hints[k] / np.linalg.norm(hints[k])
        n = cands[k, int(np.argmax(np.abs(cands[k] @ h)))]
        out[k] = centre_projection_from_conic(camera, conics[k], n)
    return out


def disc_centres_camera(c_R_w, c_t_w, centers_w, normals_w):
    """Disc centres and unit normals in the camera frame, ``(N, 3)`` each (a convenience)."""
    R = np.asarray(c_R_w, dtype=float)
    n = np.asarray(normals_w, dtype=float) @ R.T
    return transform_points(R, c_t_w, centers_w), n / np.linalg.norm(n, axis=1, keepdims=True)
