"""Stitch overlapping photos from a turning camera into a panorama, with MRDesc descriptors.

    python samples/stitch_panorama.py [IMAGES...] [--descriptor mrdesc|sift] [--out panorama.jpg]

Without IMAGES it stitches three synthetic views of a scikit-image photo taken by a camera turning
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
import time
from contextlib import contextmanager

import cv2
import numpy as np

from cvmrdesc import MRDescExtractor


@contextmanager
def stage(name: str, timings: dict):
    start = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - start


def image_features(images: list[np.ndarray], descriptor: str, num_keypoints: int) -> list:
    """``cv2.detail.ImageFeatures`` per image: SIFT keypoints with the chosen descriptor."""
    detector = cv2.SIFT_create(num_keypoints)
    describer = MRDescExtractor.create() if descriptor == "mrdesc" else detector
    features = []
    for index, image in enumerate(images):
        keypoints, descriptors = describer.compute(image, detector.detect(image, None))
        feature = cv2.detail.ImageFeatures()
        feature.img_idx, feature.img_size = index, (image.shape[1], image.shape[0])
        feature.keypoints, feature.descriptors = keypoints, cv2.UMat(descriptors)
        features.append(feature)
    return features


def estimate_cameras(features: list, pairwise: list) -> list:
    """Camera intrinsics and rotations from the pairwise homographies, refined by ray bundle adjustment."""
    ok, cameras = cv2.detail.HomographyBasedEstimator().apply(features, pairwise, None)
    if not ok:
        raise SystemExit("homography-based camera estimation failed")
    for camera in cameras:
        camera.R = camera.R.astype(np.float32)
    adjuster = cv2.detail.BundleAdjusterRay()
    adjuster.setConfThresh(0.5)
    ok, cameras = adjuster.apply(features, pairwise, cameras)
    if not ok:
        raise SystemExit("bundle adjustment failed")
    rotations = cv2.detail.waveCorrect([np.copy(c.R) for c in cameras], cv2.detail.WAVE_CORRECT_HORIZ)
    for camera, R in zip(cameras, rotations):
        camera.R = R
    return cameras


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
):
    """Returns the panorama, the pairwise ``cv2.detail.MatchesInfo`` list, the cameras and stage timings."""
    timings: dict[str, float] = {}
    with stage("features", timings):
        features = image_features(images, descriptor, num_keypoints)
    with stage("matching", timings):
        matcher = cv2.detail.BestOf2NearestMatcher(False, match_conf)
        pairwise = matcher.apply2(features)
        matcher.collectGarbage()
    connected = cv2.detail.leaveBiggestComponent(features, pairwise, 1.0)
    if len(connected) < len(images):
        dropped = sorted(set(range(len(images))) - {int(i) for i in np.ravel(connected)})
        raise SystemExit(f"images {dropped} do not overlap the others confidently enough to be stitched")
    with stage("cameras", timings):
        cameras = estimate_cameras(features, pairwise)
    with stage("compositing", timings):
        panorama = compose(images, cameras, projection, blend)
    return panorama, pairwise, cameras, timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("images", nargs="*", help="overlapping photos (default: synthetic views of a bundled photo)")
    parser.add_argument("--descriptor", choices=["mrdesc", "sift"], default="mrdesc")
    parser.add_argument("--keypoints", type=int, default=3000, help="SIFT keypoints per image")
    parser.add_argument(
        "--projection", default="spherical", help="PyRotationWarper type: spherical, cylindrical, plane"
    )
    parser.add_argument("--blend", choices=["multiband", "feather"], default="multiband")
    parser.add_argument("--out", default="panorama.jpg")
    args = parser.parse_args()

    truth = None
    if args.images:
        images = [cv2.imread(path) for path in args.images]
        if any(image is None for image in images):
            raise SystemExit("cannot read " + ", ".join(p for p, i in zip(args.images, images) if i is None))
    else:
        from synthetic import bundled_photo, corner_error, rotating_camera_views

        images, truth = rotating_camera_views(bundled_photo(), pans=[-12.0, 0.0, 12.0])
    panorama, pairwise, cameras, timings = stitch(images, args.descriptor, args.keypoints, args.projection, args.blend)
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
    cv2.imwrite(args.out, panorama)
    print(f"wrote {args.out} ({panorama.shape[1]}x{panorama.shape[0]})")


if __name__ == "__main__":
    main()
