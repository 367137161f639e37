"""Match two views of a photograph with MRDesc descriptors on SIFT keypoints.

    python samples/match_demo.py [IMAGE] [--keypoints 2000] [--out matches.jpg] [--overwrite]

Without IMAGE it uses scikit-image's bundled astronaut photo. The second view is a synthetic
viewpoint change (known homography), so the demo can report how well the homography is recovered.
MRDesc's fast network and SIFT's own descriptors run alongside for comparison, and ``mrdesc-tilted``:
``compute_hypotheses``' eight descriptors a keypoint (SIFT's geometry, the refined one and six tilts of it),
matched by their least distance, the mode for the most correct matches (8x the description's time).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from describers import DESCRIPTORS, describer
from synthetic import bundled_photo, corner_error

from cvmrdesc import MRDescExtractor
from cvmrdesc.files import ImageReadError, check_output, read_image, write_image
from cvmrdesc.matching import mutual_nearest

TILTED = "mrdesc-tilted"


def load_image(path: str | None) -> np.ndarray:
    """The image in grey; raises ImageReadError (naming the file) when it is missing, unreadable or truncated."""
    if path:
        return read_image(path, cv2.IMREAD_GRAYSCALE)
    return cv2.cvtColor(bundled_photo(), cv2.COLOR_BGR2GRAY)


def count(text: str) -> int:
    """argparse type: a whole number above 0."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number above 0, got {text!r}")
    return int(text)


def synthetic_view(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The image seen from another viewpoint: 25 degrees of rotation, 0.8x scale, a perspective tilt."""
    h, w = image.shape
    centre = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    angle, scale = np.deg2rad(25), 0.8
    turn = np.array(
        [
            [scale * np.cos(angle), -scale * np.sin(angle), 0],
            [scale * np.sin(angle), scale * np.cos(angle), 0],
            [0.3 / w, 0.1 / h, 1],
        ]
    )
    H = np.linalg.inv(centre) @ turn @ centre
    return cv2.warpPerspective(image, H, (w, h)), H


def cross_checked(desc1: np.ndarray, desc2: np.ndarray) -> np.ndarray:
    """(K, 2) mutual nearest neighbours as OpenCV users find them: ``cv2.BFMatcher`` with ``crossCheck``."""
    matches = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(desc1, desc2)
    return np.array([(m.queryIdx, m.trainIdx) for m in matches], int).reshape(-1, 2)


def describe_and_match(name: str, sift: cv2.Feature2D, images: tuple, keypoints: tuple) -> tuple:
    """Both views' keypoints as described (refined ones for ``mrdesc-tilted``), (K, 2) mutual nearest
    neighbours between them, and the seconds describing and matching took (the model loaded before)."""
    if name == TILTED:  # cv2.BFMatcher cannot take the least distance of several descriptors a keypoint
        describe, match = MRDescExtractor.create(refine_geometry=True).compute_hypotheses, mutual_nearest
    else:
        feature2d = describer(name, sift)
        if feature2d is not sift:
            print(feature2d)
        describe, match = feature2d.compute, cross_checked
    start = time.perf_counter()
    (kp1, desc1), (kp2, desc2) = (describe(i, k) for i, k in zip(images, keypoints))
    described = time.perf_counter()
    pairs = match(desc1, desc2)
    return kp1, kp2, pairs, described - start, time.perf_counter() - described


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("image", nargs="?", help="a photograph (default: scikit-image's astronaut)")
    parser.add_argument("--keypoints", type=count, default=2000, help="SIFT keypoints per image")
    parser.add_argument("--out", help="write a picture of mrdesc's inlier matches here")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = parser.parse_args()

    try:
        image1 = load_image(args.image)
    except ImageReadError as error:
        parser.error(str(error))
    if args.out:
        if not cv2.haveImageWriter(args.out):
            parser.error(f"--out {args.out}: OpenCV has no image writer for this extension (use .jpg, .png, ...)")
        try:
            check_output(args.out, [args.image] if args.image else [], args.overwrite)
        except OSError as error:
            parser.error(f"--out: {error}")
    image2, H_true = synthetic_view(image1)
    sift = cv2.SIFT_create(args.keypoints)
    keypoints1, keypoints2 = sift.detect(image1, None), sift.detect(image2, None)
    if min(len(keypoints1), len(keypoints2)) < 4:
        raise SystemExit(
            f"error: {args.image or 'the image'} has {len(keypoints1)} SIFT keypoints (its view {len(keypoints2)}): "
            "too featureless to match (a homography needs 4 matches at least)"
        )
    picture = None
    for name in (*DESCRIPTORS, TILTED):
        kp1, kp2, pairs, seconds, matching = describe_and_match(name, sift, (image1, image2), (keypoints1, keypoints2))
        H, inliers = None, None
        if len(pairs) >= 4:  # findHomography raises on fewer points than its minimal sample
            src = np.float32([kp1[i].pt for i in pairs[:, 0]])
            dst = np.float32([kp2[j].pt for j in pairs[:, 1]])
            H, inliers = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
        error = corner_error(H, H_true, image1.shape) if H is not None else float("inf")
        print(
            f"{name:13s} {len(kp1) + len(kp2)} keypoints described in {seconds * 1000:.0f} ms "
            f"({(len(kp1) + len(kp2)) / seconds:.0f}/s), matched in {matching * 1000:.0f} ms; {len(pairs)} mutual "
            f"matches, {int(inliers.sum()) if H is not None else 0} RANSAC inliers, corner error {error:.2f} px"
        )
        if args.out and name == "mrdesc" and H is not None:
            keep = [cv2.DMatch(int(i), int(j), 0.0) for (i, j), ok in zip(pairs, inliers.ravel()) if ok]
            picture = cv2.drawMatches(image1, kp1, image2, kp2, keep, None, matchColor=(0, 255, 0), flags=2)
    if args.out:
        if picture is None:
            raise SystemExit(f"error: MRDesc found no homography, so there are no inlier matches to draw in {args.out}")
        try:
            write_image(args.out, picture, args.overwrite)
        except OSError as error:
            raise SystemExit(f"error: {error}") from None
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
