"""Draw a COLMAP model seen from above: its 3D points and its cameras.

    python samples/plot_reconstruction.py OUT_DIR/sparse/0 [--out reconstruction.png] [--overwrite]

"Above" is the direction the cameras' y axes point away from on average (COLMAP's image y axis points
down, so their mean "up" is minus that); points are coloured by their colour in the images.
Needs pycolmap (``pip install "cvmrdesc[sfm]"``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from cvmrdesc.files import OutputExistsError, check_output, write_image


def top_view(model: pycolmap.Reconstruction, side: int = 900) -> np.ndarray:
    """A (side, side, 3) uint8 BGR picture of the model's points and cameras seen from above."""
    images = list(model.images.values())
    rotations = np.array([image.cam_from_world().rotation.matrix() for image in images])
    centres = np.array([image.projection_center() for image in images])
    up = -rotations[:, 1].mean(0)  # each camera's y axis (row 1 of R) points down in the world
    up /= np.linalg.norm(up)
    forward = rotations[:, 2].mean(0)
    forward -= up * (forward @ up)
    forward /= np.linalg.norm(forward)
    basis = np.stack([np.cross(up, forward), forward])  # picture x, y (y: away from the cameras = up)
    points = np.array([p.xyz for p in model.points3D.values()])
    colours = np.array([p.color for p in model.points3D.values()], np.uint8)
    flat, flat_centres = points @ basis.T, centres @ basis.T
    low, high = np.percentile(flat, 1, axis=0), np.percentile(flat, 99, axis=0)
    low, high = np.minimum(low, flat_centres.min(0)), np.maximum(high, flat_centres.max(0))
    scale = 0.9 * side / max(high - low)
    offset = side / 2 - scale * (low + high) / 2

    def pixel(xy: np.ndarray) -> np.ndarray:
        p = xy * scale + offset
        return np.c_[p[:, 0], side - p[:, 1]].round().astype(np.int32)

    canvas = np.full((side, side, 3), 255, np.uint8)
    for (x, y), colour in zip(pixel(flat), colours[:, ::-1]):
        cv2.circle(canvas, (int(x), int(y)), 1, tuple(int(c) for c in colour), -1, cv2.LINE_AA)
    arm = 0.03 * side / scale
    for centre, rotation in zip(flat_centres, rotations):
        look = rotation[2] @ basis.T
        look = look / max(np.linalg.norm(look), 1e-9) * arm
        side_arm = np.array([-look[1], look[0]]) * 0.6
        triangle = pixel(np.array([centre, centre + look + side_arm, centre + look - side_arm]))
        cv2.polylines(canvas, [triangle], True, (200, 60, 0), 2, cv2.LINE_AA)
    return canvas


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model", type=Path, help="COLMAP model folder (cameras.bin, images.bin, points3D.bin)")
    parser.add_argument("--out", default="reconstruction.png", help="picture to write")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing picture")
    args = parser.parse_args()
    if not (args.model / "images.bin").is_file():
        parser.error(f"{args.model} is not a COLMAP model folder (no images.bin)")
    if not cv2.haveImageWriter(args.out):
        parser.error(f"--out {args.out}: OpenCV has no writer for that extension")
    try:
        check_output(args.out, [args.model], args.overwrite)
    except OutputExistsError as error:
        parser.error(str(error))
    model = pycolmap.Reconstruction(args.model)
    if model.num_reg_images() < 2 or model.num_points3D() == 0:
        sys.exit(f"{args.model}: too little to draw ({model.num_reg_images()} images, {model.num_points3D()} points)")
    try:
        write_image(args.out, top_view(model), args.overwrite)
    except OSError as error:
        sys.exit(f"error: {error}")
    print(f"wrote {args.out}: {model.num_reg_images()} cameras, {model.num_points3D()} points")


if __name__ == "__main__":
    main()
