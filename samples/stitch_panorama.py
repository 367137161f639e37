"""Stitch overlapping photos from a turning camera into a panorama, with MRDesc descriptors.

    python samples/stitch_panorama.py [IMAGES...] [--descriptor mrdesc|mrdesc-fast|sift] [--out panorama.jpg]
                                      [--overwrite]

IMAGES are files or folders of images (two at least; truncated or unreadable files are skipped with a
warning). Without IMAGES it stitches three synthetic views of a scikit-image photo taken by a camera turning
on the spot (known homographies, printed against the estimated ones).

Pipeline: SIFT keypoints and MRDesc (or SIFT) descriptors packed into ``cv2.detail.ImageFeatures``;
OpenCV's stitching pieces do the rest: ``BestOf2NearestMatcher`` (nearest neighbours with a ratio test,
then a RANSAC homography per pair), ``HomographyBasedEstimator`` (cameras from the pairwise
homographies), ``BundleAdjusterRay``, wave correction, a spherical (or plane) ``PyRotationWarper``,
gain exposure compensation, ``DpSeamFinder`` and a multi-band (or feather) blender. The one piece that
cannot be used from Python is ``computeImageFeatures``: it takes only OpenCV's own Feature2D
classes, so the features are built here.
"""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
from describers import DESCRIPTORS, describer, detect_and_describe

from cvmrdesc.files import check_output, list_images, read_images, write_image

PROJECTIONS = ("spherical", "cylindrical", "plane", "fisheye", "stereographic", "mercator", "transverseMercator")
CONFIDENCE = 1.0  # pairs below this confidence do not link two images (OpenCV's stitcher default)


class StitchError(RuntimeError):
    """The images cannot be stitched into one panorama (the message says why)."""


@contextmanager
def stage(name: str, timings: dict):
    start = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - start


def image_features(images: list[np.ndarray], descriptor: str, num_keypoints: int) -> list:
    """``cv2.detail.ImageFeatures`` per image: SIFT keypoints with the chosen descriptor."""
    detector = cv2.SIFT_create(num_keypoints)
    describe = describer(descriptor, detector)
    features = []
    for index, image in enumerate(images):
        keypoints, descriptors = detect_and_describe(detector, describe, image)
        feature = cv2.detail.ImageFeatures()
        feature.img_idx, feature.img_size = index, (image.shape[1], image.shape[0])
        feature.keypoints, feature.descriptors = keypoints, cv2.UMat(descriptors)
        features.append(feature)
    return features


def estimate_cameras(features: list, pairwise: list) -> list:
    """Camera intrinsics and rotations from the pairwise homographies, refined by ray bundle adjustment."""
    ok, cameras = cv2.detail.HomographyBasedEstimator().apply(features, pairwise, None)
    if not ok:
        raise StitchError("homography-based camera estimation failed")
    for camera in cameras:
        camera.R = camera.R.astype(np.float32)
    adjuster = cv2.detail.BundleAdjusterRay()
    adjuster.setConfThresh(0.5)
    ok, cameras = adjuster.apply(features, pairwise, cameras)
    if not ok:
        raise StitchError("bundle adjustment failed")
    rotations = cv2.detail.waveCorrect([np.copy(c.R) for c in cameras], cv2.detail.WAVE_CORRECT_HORIZ)
    for camera, R in zip(cameras, rotations):
        camera.R = R
    return cameras


def brown_lowe_confidence(pairwise: list) -> None:
    """Set each pair's confidence to Brown and Lowe's inliers / (8 + 0.3 * matches), in place.

    ``BestOf2NearestMatcher`` computes the same ratio but then sets it to 0 when it is above 3, to drop
    "too close" images. That rule also drops ordinary pairs: once a pair has a few hundred matches,
    more than about 90% of them inliers is enough to pass 3, and with good descriptors a pair of
    hand-held photos half overlapping has 95% and more (533 inliers of 534 matches: 3.2). The
    neighbours then lose their link and the panorama is refused. A near-duplicate image does no harm
    to the cameras (it is warped onto its twin), so the ratio is kept whatever its size; pairs below
    ``CONFIDENCE`` (too few inliers for their matches) are still left out by ``leaveBiggestComponent``.
    """
    for info in pairwise:
        if info.H is not None and info.num_inliers > 0:
            info.confidence = info.num_inliers / (8 + 0.3 * len(info.matches))


def check_geometry(features: list, pairwise: list, cameras: list, names: list[str]) -> None:
    """Refuse cameras that no turning camera could have: a pair seen mirrored, or an absurd focal length."""
    for info in pairwise:
        i, j = info.src_img_idx, info.dst_img_idx
        if i < j and info.confidence >= CONFIDENCE:
            # a turning camera never mirrors the scene: the homography keeps the orientation at the matches
            inliers = [m for m, ok in zip(info.matches, info.inliers_mask) if ok]
            x, y = np.mean([features[i].keypoints[m.queryIdx].pt for m in inliers], axis=0)
            (wi, hi) = features[i].img_size
            w = info.H[2] @ [x - wi / 2, y - hi / 2, 1.0]  # the matcher's H works on centred points
            if np.linalg.det(info.H) / w**3 <= 0:
                raise StitchError(f"{names[i]} and {names[j]} match as mirror images: not views of one turning camera")
    for name, feature, camera in zip(names, features, cameras):
        diagonal = float(np.hypot(*feature.img_size))
        # a focal length under a tenth of the diagonal would be a view of more than 157 degrees
        if not np.isfinite(camera.focal) or camera.focal < 0.1 * diagonal:
            raise StitchError(
                f"estimated focal length of {name} is {camera.focal:.1f} px for a {diagonal:.0f} px diagonal: "
                "the matches are not those of one turning camera"
            )


def pixel_homography(info, images: list[np.ndarray]) -> np.ndarray:
    """A matcher's pairwise homography in pixel coordinates (``BestOf2NearestMatcher`` centres the points)."""
    (hi, wi), (hj, wj) = images[info.src_img_idx].shape[:2], images[info.dst_img_idx].shape[:2]
    to_centre = np.array([[1, 0, -wi / 2], [0, 1, -hi / 2], [0, 0, 1.0]])
    from_centre = np.array([[1, 0, wj / 2], [0, 1, hj / 2], [0, 0, 1.0]])
    return from_centre @ info.H @ to_centre


def camera_homography(cameras: list, i: int, j: int) -> np.ndarray:
    """Homography image i -> image j implied by two rotating-camera models: K_j R_j^T R_i K_i^-1."""
    Ki, Kj = cameras[i].K(), cameras[j].K()
    return Kj @ cameras[j].R.T.astype(np.float64) @ cameras[i].R.astype(np.float64) @ np.linalg.inv(Ki)


def compose(images: list[np.ndarray], cameras: list, projection: str, blend: str) -> np.ndarray:
    """Warp every image onto the panorama surface, compensate exposure, find seams and blend."""
    scale = float(np.median([c.focal for c in cameras]))
    warper = cv2.PyRotationWarper(projection, scale)
    corners, warped, masks = [], [], []
    for image, camera in zip(images, cameras):
        K = camera.K().astype(np.float32)
        corner, image_warped = warper.warp(image, K, camera.R, cv2.INTER_LINEAR, cv2.BORDER_REFLECT)
        _, mask = warper.warp(
            np.full(image.shape[:2], 255, np.uint8), K, camera.R, cv2.INTER_NEAREST, cv2.BORDER_CONSTANT
        )
        corners.append(corner)
        warped.append(image_warped)
        masks.append(mask)
    compensator = cv2.detail.ExposureCompensator_createDefault(cv2.detail.ExposureCompensator_GAIN)
    compensator.feed(corners=corners, images=warped, masks=masks)
    seams = cv2.detail.DpSeamFinder("COLOR").find([w.astype(np.float32) for w in warped], corners, masks)
    sizes = [(w.shape[1], w.shape[0]) for w in warped]
    roi = cv2.detail.resultRoi(corners=corners, sizes=sizes)
    if blend == "multiband":
        blender = cv2.detail.MultiBandBlender()
        blender.setNumBands(max(1, int(np.log2(np.sqrt(roi[2] * roi[3]) * 0.05) - 1)))
    else:
        blender = cv2.detail.FeatherBlender()
        blender.setSharpness(0.02)
    blender.prepare(roi)
    for index, (image_warped, seam) in enumerate(zip(warped, seams)):
        compensator.apply(index, corners[index], image_warped, masks[index])
        seam = cv2.bitwise_and(cv2.dilate(seam.get() if isinstance(seam, cv2.UMat) else seam, None), masks[index])
        blender.feed(image_warped.astype(np.int16), seam, corners[index])
    result, _ = blender.blend(None, None)
    return np.clip(result, 0, 255).astype(np.uint8)


def stitch(
    images: list[np.ndarray],
    descriptor: str = "mrdesc",
    num_keypoints: int = 3000,
    projection: str = "spherical",
    blend: str = "multiband",
    match_conf: float = 0.3,
    names: list[str] | None = None,
):
    """Returns the panorama, the pairwise ``cv2.detail.MatchesInfo`` list, the cameras and stage timings.

    Raises:
        StitchError: fewer than 2 images, an image that overlaps none of the others confidently, or
            a result no turning camera could give (``names`` name the images in the message).
    """
    names = names or [f"image {i}" for i in range(len(images))]
    if len(images) < 2:
        raise StitchError(f"need at least 2 images to stitch, got {len(images)}")
    timings: dict[str, float] = {}
    with stage("features", timings):
        features = image_features(images, descriptor, num_keypoints)
    with stage("matching", timings):
        matcher = cv2.detail.BestOf2NearestMatcher(False, match_conf)
        pairwise = matcher.apply2(features)
        matcher.collectGarbage()
        brown_lowe_confidence(pairwise)
    connected = {int(i) for i in np.ravel(cv2.detail.leaveBiggestComponent(features, pairwise, CONFIDENCE))}
    if len(connected) < len(images):
        dropped = [
            f"{names[i]} ({len(features[i].keypoints)} keypoints)" for i in range(len(images)) if i not in connected
        ]
        raise StitchError(f"too little confident overlap with the other images: {', '.join(dropped)}")
    with stage("cameras", timings):
        cameras = estimate_cameras(features, pairwise)
        check_geometry(features, pairwise, cameras, names)
    with stage("compositing", timings):
        panorama = compose(images, cameras, projection, blend)
    smallest = min(min(image.shape[:2]) for image in images)
    if min(panorama.shape[:2]) < smallest / 2:
        raise StitchError(
            f"degenerate panorama of {panorama.shape[1]}x{panorama.shape[0]} px from images of {smallest} px and more"
        )
    return panorama, pairwise, cameras, timings


def count(text: str) -> int:
    """argparse type: a whole number above 0."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number above 0, got {text!r}")
    return int(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("images", nargs="*", help="overlapping photos, or folders of them (default: synthetic views)")
    parser.add_argument("--descriptor", choices=DESCRIPTORS, default="mrdesc")
    parser.add_argument("--keypoints", type=count, default=3000, help="SIFT keypoints per image")
    parser.add_argument("--projection", choices=PROJECTIONS, default="spherical", help="PyRotationWarper type")
    parser.add_argument("--blend", choices=["multiband", "feather"], default="multiband")
    parser.add_argument("--out", default="panorama.jpg")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = parser.parse_args()

    # every input and the output are checked before the long work
    paths = []
    for item in map(Path, args.images):
        if item.is_dir():
            paths += list_images(item)
        elif item.exists():
            paths.append(item)
        else:
            parser.error(f"{item}: no such file or folder")
    if args.images and len(paths) < 2:
        parser.error(f"need at least 2 images to stitch, got {len(paths)}")
    if not cv2.haveImageWriter(args.out):
        parser.error(f"--out {args.out}: OpenCV has no image writer for this extension (use .jpg, .png, ...)")
    try:
        check_output(args.out, [*args.images, *paths], args.overwrite)
    except OSError as error:
        parser.error(f"--out: {error}")

    truth = None
    if args.images:
        read, skipped = read_images(paths)
        for error in skipped:
            print(f"warning: skipping {error}", file=sys.stderr)
        if len(read) < 2:
            raise SystemExit(f"error: {len(read)} whole image(s) of {len(paths)}; need at least 2 to stitch")
        names, images = [str(path) for path, _ in read], [image for _, image in read]
    else:
        from synthetic import bundled_photo, corner_error, rotating_camera_views

        images, truth = rotating_camera_views(bundled_photo(), pans=[-12.0, 0.0, 12.0])
        names = [f"synthetic view {i}" for i in range(len(images))]
    try:
        panorama, pairwise, cameras, timings = stitch(
            images, args.descriptor, args.keypoints, args.projection, args.blend, names=names
        )
    except StitchError as error:
        raise SystemExit(f"error: {error}; nothing written") from None
    n = len(images)
    for info in pairwise:
        i, j = info.src_img_idx, info.dst_img_idx
        if i < j and info.confidence > 0:
            line = f"pair {i}-{j}: {info.num_inliers} inliers of {len(info.matches)} matches"
            if truth is not None:
                true = truth[j] @ np.linalg.inv(truth[i])
                err = corner_error(pixel_homography(info, images), true, images[i].shape)
                err_cam = corner_error(camera_homography(cameras, i, j), true, images[i].shape)
                line += f"; corner error vs truth {err:.2f} px (pairwise H), {err_cam:.2f} px (cameras)"
            print(line)
    print("time: " + ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in timings.items()) + f" ({n} images)")
    try:
        write_image(args.out, panorama, args.overwrite)
    except OSError as error:
        raise SystemExit(f"error: {error}") from None
    print(f"wrote {args.out} ({panorama.shape[1]}x{panorama.shape[0]})")


if __name__ == "__main__":
    main()
