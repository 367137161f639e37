"""Plane geometry shared by scene building, training and evaluation: projections, local frames,
corner error and random viewpoint warps. A leaf module: numpy, OpenCV and :mod:`cvmrdesc.patches` only."""

from __future__ import annotations

import numpy as np

from cvmrdesc.patches import rotation_matrices


def project(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 2) float64 points mapped by a 3x3 homography, in the same pixel units."""
    q = np.c_[points, np.ones(len(points))] @ H.T
    return q[:, :2] / q[:, 2:]


def corner_error(H_est: np.ndarray | None, H_true: np.ndarray, shape: tuple[int, int]) -> float:
    """Mean distance (px) between the corners of an (h, w) image mapped by two homographies; inf when
    ``H_est`` is None (no homography found)."""
    if H_est is None:
        return float("inf")
    h, w = shape[:2]
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    return float(np.linalg.norm(project(H_est, corners) - project(H_true, corners), axis=1).mean())


def local_similarity(H: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale factor (N,) and rotation (N,) in degrees (clockwise on screen) of H's local Jacobian at
    (N, 2) points, by finite differences of half a pixel."""
    eps = 0.5
    p = project(H, points)
    jx = (project(H, points + [eps, 0]) - p) / eps
    jy = (project(H, points + [0, eps]) - p) / eps
    det = jx[:, 0] * jy[:, 1] - jx[:, 1] * jy[:, 0]
    rotation = np.degrees(np.arctan2(jx[:, 1] - jy[:, 0], jx[:, 0] + jy[:, 1]))
    return np.sqrt(np.abs(det)), rotation


def random_homography(
    rng: np.random.Generator,
    width: int,
    height: int,
    max_angle: float = np.pi / 8,
    log_scale: float = 0.5,
    anisotropy: float = 0.2,
    perspective: float = 0.15,
    shift: float = 0.1,
    max_tilt: float = 1.0,
) -> np.ndarray:
    """A random viewpoint change about the image centre (3x3 float64, source pixel -> warped pixel, same
    image size).

    Rotation in [-max_angle, max_angle] (radians), scale exp(U(-log_scale, log_scale)), aspect change
    exp(U(-anisotropy, anisotropy)), a tilt t = exp(U(0, log max_tilt)) along a random direction (the
    foreshortening of a plane seen at arccos(1/t) from its normal, area kept), a perspective term that
    changes the projective depth at the image border by up to ``perspective``, and a shift of up to
    ``shift`` times the image size.
    """
    cx, cy = width / 2.0, height / 2.0
    angle = rng.uniform(-max_angle, max_angle)
    scale = np.exp(rng.uniform(-log_scale, log_scale))
    aspect = np.exp(rng.uniform(-anisotropy, anisotropy))
    foreshortening = np.eye(2)
    if max_tilt > 1:  # drawn only then, so warps without tilt stay those of earlier builds
        tilt = np.exp(rng.uniform(0.0, np.log(max_tilt)))
        turn = rotation_matrices(rng.uniform(0.0, np.pi))
        foreshortening = turn @ np.diag([tilt**-0.5, tilt**0.5]) @ turn.T
    linear = rotation_matrices(angle) @ np.diag([scale * aspect, scale / aspect]) @ foreshortening
    A = np.eye(3)
    A[:2, :2] = linear
    P = np.eye(3)
    P[2, :2] = rng.uniform(-perspective, perspective, 2) / np.array([cx, cy])
    T = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]])
    back = np.array(
        [[1, 0, cx + rng.uniform(-shift, shift) * width], [0, 1, cy + rng.uniform(-shift, shift) * height], [0, 0, 1.0]]
    )
    return back @ A @ P @ T
