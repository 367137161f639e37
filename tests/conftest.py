import cv2
import numpy as np
import pytest
from skimage import data


@pytest.fixture(scope="session")
def photo() -> np.ndarray:
    """A textured greyscale photograph bundled with scikit-image (512 x 512 uint8)."""
    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)


@pytest.fixture(scope="session")
def extractor():
    from cvmrdesc import MRDescExtractor

    return MRDescExtractor.create(num_threads=2)


def warp_about_centre(shape: tuple[int, int], angle_deg: float, scale: float = 1.0, tilt: float = 0.0) -> np.ndarray:
    """3x3 homography: rotation (degrees, clockwise on screen), scale and a perspective tilt about the centre."""
    h, w = shape
    A = np.eye(3)
    A[:2] = cv2.getRotationMatrix2D((w / 2, h / 2), -angle_deg, scale)
    T = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    P = np.eye(3)
    P[2, 0] = tilt / w
    return A @ np.linalg.inv(T) @ P @ T
