"""Helpers shared by the tests (fixtures live in conftest.py): synthetic scenes and images, crafted files,
the shared data folder and the development command."""

import os
from pathlib import Path

import cv2
import numpy as np
import torch
from skimage import data

DATA = Path(os.environ.get("CVMRDESC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
REPO = Path(__file__).resolve().parents[1]


def train_command(argv: list) -> None:
    """Run ``python -m train ARGV...`` in this process."""
    from train.__main__ import main

    main([str(a) for a in argv])


def warp_about_centre(shape: tuple[int, int], angle_deg: float, scale: float = 1.0, tilt: float = 0.0) -> np.ndarray:
    """3x3 homography: rotation (degrees, clockwise on screen), scale and a perspective tilt about the centre."""
    h, w = shape
    A = np.eye(3)
    A[:2] = cv2.getRotationMatrix2D((w / 2, h / 2), -angle_deg, scale)
    T = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    P = np.eye(3)
    P[2, 0] = tilt / w
    return A @ np.linalg.inv(T) @ P @ T


def truncated_jpeg(path: Path, image: np.ndarray) -> None:
    """A JPEG cut short halfway: OpenCV decodes it (grey below the cut) and says so only on stderr."""
    data = cv2.imencode(".jpg", image)[1].tobytes()
    path.write_bytes(data[: len(data) // 2])


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 3) world-to-camera rotation of a camera at ``centre`` looking at ``target``, world z up on screen."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def strecha_text(K: np.ndarray, R: np.ndarray, C: np.ndarray, width: int, height: int) -> str:
    rows = [*K.tolist(), [0, 0, 0], *R.tolist(), C.tolist()]
    return "".join(" ".join(f"{v:.12g}" for v in row) + "\n" for row in rows) + f"{width} {height}\n"


def render_corner_scene(folder: Path, num_views: int = 6, principal_point: tuple[float, float] = (320, 240)) -> None:
    """Photographs pasted on the inside of a room corner (walls x=0, y=0, floor z=0, side 4) seen from outside it.

    Every camera sits in the positive octant, so each ray meets at most one face: the faces can be warped into
    the image one by one without occlusion handling. 640 x 480 images, focal length 500 px, ``principal_point``
    in OpenCV's pixel convention. Writes images/NNNN.png and cameras/NNNN.png.camera.
    """
    (folder / "images").mkdir(parents=True)
    (folder / "cameras").mkdir()
    textures = [cv2.resize(cv2.cvtColor(f(), cv2.COLOR_RGB2GRAY), (512, 512)) for f in (data.astronaut, data.coffee)]
    textures.append(cv2.resize(data.camera(), (512, 512)))
    step = 4.0 / 512
    # texture pixel (u, v, 1) -> world point: columns are the u axis, the v axis and the origin
    faces = [
        np.array([[0, 0, 0], [step, 0, 0], [0, -step, 4]]),
        np.array([[-step, 0, 4], [0, 0, 0], [0, -step, 4]]),
        np.array([[0, step, 0], [step, 0, 0], [0, 0, 0]]),
    ]
    K = np.array([[500, 0, principal_point[0]], [0, 500, principal_point[1]], [0, 0, 1.0]])
    for k, angle in enumerate(np.radians(np.linspace(25, 65, num_views))):
        centre = np.array([7 * np.cos(angle), 7 * np.sin(angle), 3.0 + 1.5 * (k % 2)])
        R = look_at(centre, np.array([1.5, 1.5, 1.2]))
        P = K @ np.c_[R, -R @ centre]
        image = np.zeros((480, 640), np.uint8)
        for texture, face in zip(textures, faces):
            H = P @ np.r_[face, [[0, 0, 1]]]
            warped = cv2.warpPerspective(texture, H, (640, 480))
            inside = cv2.warpPerspective(np.full_like(texture, 255), H, (640, 480), flags=cv2.INTER_NEAREST) > 0
            image[inside] = warped[inside]
        cv2.imwrite(str(folder / "images" / f"{k:04d}.png"), image)
        (folder / "cameras" / f"{k:04d}.png.camera").write_text(strecha_text(K, R.T, centre, 640, 480))


class _RunsCode:
    """Unpickled with ``weights_only=False``, this runs ``exec`` and writes the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('code ran')",)


def crafted_torch_file(path: Path, marker: Path, wrap: str | None = None, **entries) -> Path:
    """Save a torch file at ``path`` that writes ``marker`` when loaded unsafely; the payload sits under
    ``wrap`` (e.g. ``"model"``, ``"state_dict"``) beside ``entries``, or is the whole file when None."""
    payload = _RunsCode(marker)
    torch.save({**entries, wrap: payload} if wrap else payload, path)
    return path
