"""Synthetic inputs with known geometry, cut from a photo bundled with scikit-image, so that the
samples run on a fresh machine and their tests can compare against the truth."""

from __future__ import annotations

import cv2
import numpy as np


def bundled_photo(name: str = "astronaut") -> np.ndarray:
    """A colour (BGR) photograph that ships with scikit-image."""
    from skimage import data

    return cv2.cvtColor(getattr(data, name)(), cv2.COLOR_RGB2BGR)


def pan(degrees: float) -> np.ndarray:
    """3x3 rotation of a camera turning about its vertical (y) axis."""
    return cv2.Rodrigues(np.deg2rad([0.0, degrees, 0.0]))[0]


def rotating_camera_views(
    photo: np.ndarray, pans: list[float], size: tuple[int, int] = (320, 280), focal: float = 420.0
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Views of ``photo`` (taken as the image of a camera at rest) by a camera turning on the spot.

    Returns the views (BGR, ``size`` = (w, h)) and, per view, the homography photo pixel -> view pixel.
    Between views i and j the truth is ``H[j] @ inv(H[i])``.
    """
    w, h = size
    K_view = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1.0]])
    K_photo = np.array([[focal, 0, photo.shape[1] / 2], [0, focal, photo.shape[0] / 2], [0, 0, 1.0]])
    views, homographies = [], []
    for angle in pans:
        H = K_view @ pan(angle).T @ np.linalg.inv(K_photo)
        views.append(cv2.warpPerspective(photo, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
        homographies.append(H)
    return views, homographies


def planar_target_video(
    target: np.ndarray,
    frames: int = 60,
    size: tuple[int, int] = (480, 360),
    hidden: tuple[int, int] = (30, 36),
    seed: int = 0,
) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
    """A planar target moving over a textured background, hidden during frames ``hidden[0]..hidden[1]-1``.

    Returns the frames (BGR) and, per frame, the homography target pixel -> frame pixel (None while hidden).
    """
    rng = np.random.default_rng(seed)
    w, h = size
    background = cv2.resize(
        cv2.GaussianBlur(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (0, 0), 1),
        (w, h),
        interpolation=cv2.INTER_LINEAR,
    )
    th, tw = target.shape[:2]
    corners = np.float32([[0, 0], [tw, 0], [tw, th], [0, th]])
    video, truth = [], []
    for t in range(frames):
        phase = 2 * np.pi * t / frames
        centre = np.array([w / 2 + 70 * np.cos(phase), h / 2 + 40 * np.sin(2 * phase)])
        angle, scale = 20 * np.sin(phase), 0.45 + 0.1 * np.cos(phase)
        quad = cv2.transform(corners[None] - [tw / 2, th / 2], cv2.getRotationMatrix2D((0, 0), angle, scale))[0]
        quad = (quad * [1.0 + 0.15 * np.sin(phase), 1.0]) + centre + rng.normal(0, 0.3, (4, 2))
        H = cv2.getPerspectiveTransform(corners, quad.astype(np.float32))
        frame = background.copy()
        if hidden[0] <= t < hidden[1]:
            truth.append(None)
        else:
            warped = cv2.warpPerspective(target, H, (w, h))
            mask = cv2.warpPerspective(np.full(target.shape[:2], 255, np.uint8), H, (w, h)) > 0
            frame[mask] = warped[mask]
            truth.append(H)
        video.append(frame)
    return video, truth


def corner_error(H_est: np.ndarray, H_true: np.ndarray, shape: tuple[int, ...]) -> float:
    """Mean distance (px) between the corners of an (h, w) image mapped by an estimated and the true homography."""
    h, w = shape[:2]
    corners = np.float64([[[0, 0], [w, 0], [w, h], [0, h]]])
    return float(
        np.linalg.norm(
            cv2.perspectiveTransform(corners, H_est) - cv2.perspectiveTransform(corners, H_true), axis=2
        ).mean()
    )
