"""Match two views of a photograph with MRDesc descriptors on SIFT keypoints.

    python samples/match_demo.py [IMAGE] [--keypoints 2000] [--out matches.jpg] [--overwrite]

Without IMAGE it uses scikit-image's bundled astronaut photo. The second view is a synthetic
viewpoint change (known homography), so the demo can report how well the homography is recovered.
MRDesc's fast network and SIFT's own descriptors run alongside for comparison.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from describers import DESCRIPTORS, describer
from synthetic import bundled_photo, corner_error

from cvmrdesc.files import ImageReadError, check_output, read_image, write_image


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
    for name in DESCRIPTORS:
        describe = describer(name, sift)
        if describe is not sift:
            print(describe)
        start = time.perf_counter()
        kp1, desc1 = describe.compute(image1, keypoints1)
        kp2, desc2 = describe.compute(image2, keypoints2)
        seconds = time.perf_counter() - start
        matches = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(desc1, desc2)
        H, inliers = None, None
        if len(matches) >= 4:  # findHomography raises on fewer points than its minimal sample
            src = np.float32([kp1[m.queryIdx].pt for m in matches])
            dst = np.float32([kp2[m.trainIdx].pt for m in matches])
            H, inliers = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
        error = corner_error(H, H_true, image1.shape) if H is not None else float("inf")
        print(
            f"{name:11s} {len(kp1) + len(kp2)} keypoints described in {seconds * 1000:.0f} ms "
            f"({(len(kp1) + len(kp2)) / seconds:.0f}/s); {len(matches)} mutual matches, "
            f"{int(inliers.sum()) if H is not None else 0} RANSAC inliers, corner error {error:.2f} px"
        )
        if args.out and name == "mrdesc" and H is not None:
            keep = [m for m, ok in zip(matches, inliers.ravel()) if ok]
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
