"""Planar object tracking by matching MRDesc descriptors against a reference, frame by frame.

    python samples/track.py [VIDEO] [--reference IMAGE | --roi X Y W H] [--descriptor mrdesc-fast|mrdesc|sift]
                            [--out tracked.avi] [--snapshot tracked.jpg] [--overwrite]

Each frame is matched against the reference from scratch (no motion prior), so a target that was
lost (occluded, out of view) is re-acquired as soon as it is matched again. Without VIDEO it tracks a
photo moving over a synthetic background, hidden for a few frames, and reports the corner error
against the known path.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
from describers import DESCRIPTORS, describer, detect_and_describe
from heap import keep_heap_grown

from cvmrdesc.files import ImageReadError, atomic_file, check_output, read_image, write_image

# a tracker lives on its frame rate: on the synthetic default the fast network ran at 0.43x to 0.53x SIFT's with
# 0.52 px of mean corner error, the standard one (0.5.2) at 0.30x to 0.40x with 0.47 px (SIFT, in one pass: 0.60 px;
# benchmarks/bench_track.py, docs/RESULTS.md, Speed)
DEFAULT_DESCRIPTOR = "mrdesc-fast"


class PlanarTracker:
    """Finds a planar reference in frames: SIFT keypoints, descriptors, ratio-test matches, MAGSAC homography.

    Args:
        reference: BGR or grey image of the target.
        descriptor: "mrdesc-fast" (the fast network, the default), "mrdesc" (the standard one) or "sift".
        num_keypoints: SIFT keypoints per frame (the reference gets twice as many).
        min_inliers: fewer homography inliers than this count as "lost".

    Raises:
        ValueError: the reference has too few keypoints to be found (a featureless image).
    """

    def __init__(
        self,
        reference: np.ndarray,
        descriptor: str = DEFAULT_DESCRIPTOR,
        num_keypoints: int = 1000,
        min_inliers: int = 15,
        ratio: float = 0.85,
    ):
        self.detector = cv2.SIFT_create(num_keypoints)
        self.describer = describer(descriptor, self.detector)
        self.matcher = cv2.BFMatcher(cv2.NORM_L2)
        self.min_inliers, self.ratio = max(4, min_inliers), ratio  # a homography needs 4 matches
        h, w = reference.shape[:2]
        self.corners = np.float32([[[0, 0], [w, 0], [w, h], [0, h]]])
        self.ref_keypoints, self.ref_descriptors = self.describer.compute(
            reference, cv2.SIFT_create(2 * num_keypoints).detect(reference, None)
        )
        if len(self.ref_keypoints) < self.min_inliers:
            raise ValueError(
                f"the reference has {len(self.ref_keypoints)} keypoints, fewer than the {self.min_inliers} "
                "inliers a frame needs: too featureless to track"
            )

    def __call__(self, frame: np.ndarray) -> tuple[np.ndarray | None, int]:
        """Homography reference -> frame (None when lost) and its number of inliers."""
        keypoints, descriptors = self.features(frame)
        if len(keypoints) < 4:
            return None, 0
        pairs = self.matcher.knnMatch(self.ref_descriptors, descriptors, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < self.ratio * p[1].distance]
        if len(good) < self.min_inliers:
            return None, 0
        src = np.float32([self.ref_keypoints[m.queryIdx].pt for m in good])
        dst = np.float32([keypoints[m.trainIdx].pt for m in good])
        H, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0)
        inliers = int(mask.sum()) if mask is not None else 0
        if (
            H is None
            or inliers < self.min_inliers
            or not cv2.isContourConvex(cv2.perspectiveTransform(self.corners, H))
        ):
            return None, inliers
        return H, inliers

    def features(self, frame: np.ndarray) -> tuple[tuple[cv2.KeyPoint, ...], np.ndarray]:
        """The frame's keypoints and descriptors (SIFT's own in one pass: :func:`describers.detect_and_describe`)."""
        return detect_and_describe(self.detector, self.describer, frame)

    def quad(self, H: np.ndarray) -> np.ndarray:
        """(4, 2) corners of the reference in the frame."""
        return cv2.perspectiveTransform(self.corners, H)[0]


def read_frames(path: str, max_frames: int) -> tuple[list[np.ndarray], float]:
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
        raise SystemExit(f"error: cannot open video {path}")
    fps = capture.get(cv2.CAP_PROP_FPS) or 25.0
    frames = []
    while len(frames) < max_frames:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    return frames, fps


def track(frames, reference: np.ndarray, descriptor: str = DEFAULT_DESCRIPTOR, num_keypoints: int = 1000):
    """Per frame: the reference's corners in the frame ((4, 2), or None when lost) and the inlier count.

    ``reference`` is an image or a :class:`PlanarTracker` already built on one.
    """
    tracker = reference if isinstance(reference, PlanarTracker) else PlanarTracker(reference, descriptor, num_keypoints)
    return [(tracker.quad(H) if H is not None else None, n) for H, n in map(tracker, frames)]


def annotate(frame: np.ndarray, quad: np.ndarray | None, inliers: int, index: int) -> np.ndarray:
    out = frame.copy()
    if quad is not None:
        cv2.polylines(out, [np.int32(quad.round())], True, (0, 255, 0), 2, cv2.LINE_AA)
    label = f"frame {index}: " + (f"{inliers} inliers" if quad is not None else "lost")
    cv2.putText(out, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 255, 255), 2, cv2.LINE_AA)
    return out


def count(text: str) -> int:
    """argparse type: a whole number above 0."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number above 0, got {text!r}")
    return int(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("video", nargs="?", help="a video file (default: a synthetic sequence)")
    target = parser.add_mutually_exclusive_group()
    target.add_argument("--reference", help="an image of the target (default: --roi of the first frame)")
    target.add_argument(
        "--roi",
        type=int,
        nargs=4,
        metavar=("X", "Y", "W", "H"),
        help="target region in the first frame (default: the whole first frame)",
    )
    parser.add_argument(
        "--descriptor", choices=DESCRIPTORS, default=DEFAULT_DESCRIPTOR, help="default: %(default)s (the fast network)"
    )
    parser.add_argument("--keypoints", type=count, default=1000, help="SIFT keypoints per frame")
    parser.add_argument("--max-frames", type=count, default=300)
    parser.add_argument("--out", default="tracked.avi", help="annotated video (MJPG)")
    parser.add_argument("--snapshot", help="also write a strip of four annotated frames here")
    parser.add_argument("--overwrite", action="store_true", help="replace --out and --snapshot if they exist")
    args = parser.parse_args()

    # every input and output is checked before the long work
    if (args.reference or args.roi) and not args.video:
        parser.error("--reference and --roi need a VIDEO (the synthetic sequence has its own target)")
    if args.roi and (min(args.roi[:2]) < 0 or min(args.roi[2:]) <= 0):
        parser.error(f"--roi {' '.join(map(str, args.roi))}: X and Y must be >= 0, W and H > 0")
    if args.video and not Path(args.video).is_file():
        parser.error(f"{args.video}: no such file")
    if not Path(args.out).suffix:
        parser.error(f"--out {args.out}: give a video file name with an extension, such as tracked.avi")
    if args.snapshot and not cv2.haveImageWriter(args.snapshot):
        parser.error(f"--snapshot {args.snapshot}: OpenCV has no image writer for this extension (use .jpg, .png, ...)")
    if args.snapshot and Path(args.snapshot).resolve() == Path(args.out).resolve():
        parser.error("--snapshot and --out name the same file")
    inputs = [path for path in (args.video, args.reference) if path]
    for option, path in (("--out", args.out), ("--snapshot", args.snapshot)):
        try:
            if path:
                check_output(path, inputs, args.overwrite)
        except OSError as error:
            parser.error(f"{option}: {error}")

    keep_heap_grown()  # a steady frame rate: the heap is not trimmed and regrown around every frame
    truth = None
    if args.video:
        frames, fps = read_frames(args.video, args.max_frames)
        if not frames:
            raise SystemExit(f"error: no frames in {args.video}")
        if args.reference:
            try:
                reference = read_image(args.reference)
            except ImageReadError as error:
                parser.error(f"--reference {error}")
        else:
            height, width = frames[0].shape[:2]
            x, y, w, h = args.roi or (0, 0, width, height)
            if x + w > width or y + h > height:
                parser.error(f"--roi {x} {y} {w} {h}: the region leaves the {width}x{height} first frame")
            reference = frames[0][y : y + h, x : x + w]
    else:
        from synthetic import bundled_photo, planar_target_video

        reference = bundled_photo("coffee")
        frames, truth = planar_target_video(reference, frames=min(args.max_frames, 48), hidden=(24, 30))
        fps = 25.0
    try:
        tracker = PlanarTracker(reference, args.descriptor, args.keypoints)
    except ValueError as error:
        what = args.reference or ("the --roi region" if args.roi else "the first frame")
        raise SystemExit(f"error: {what}: {error}") from None

    height, width = frames[0].shape[:2]
    try:
        with atomic_file(args.out, args.overwrite) as partial:
            writer = cv2.VideoWriter(str(partial), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
            if not writer.isOpened():
                raise OSError(f"OpenCV cannot write an MJPG video named {args.out} (try .avi)")
            start = time.perf_counter()
            results = track(frames, tracker)
            seconds = time.perf_counter() - start
            annotated = [annotate(f, quad, n, i) for i, (f, (quad, n)) in enumerate(zip(frames, results))]
            for frame in annotated:
                writer.write(frame)
            writer.release()
    except OSError as error:
        raise SystemExit(f"error: {error}") from None

    lost = [quad is None for quad, _ in results]
    reacquired = sum(1 for a, b in zip(lost, lost[1:]) if a and not b)
    tracked = [n for quad, n in results if quad is not None]
    print(
        f"{len(frames)} frames at {len(frames) / seconds:.1f} frames/s; tracked {len(tracked)}, lost {sum(lost)}, "
        f"re-acquired {reacquired} times; inliers per tracked frame: mean {np.mean(tracked or [0]):.0f}, "
        f"min {min(tracked or [0])}"
    )
    if truth is not None:
        h, w = reference.shape[:2]
        corners = np.float32([[[0, 0], [w, 0], [w, h], [0, h]]])
        errors = [
            np.linalg.norm(quad - cv2.perspectiveTransform(corners, H)[0], axis=1).mean()
            for (quad, _), H in zip(results, truth)
            if quad is not None and H is not None
        ]
        wrong = sum(1 for (quad, _), H in zip(results, truth) if (quad is None) != (H is None))
        print(
            f"corner error against the true path: mean {np.mean(errors):.2f} px, max {np.max(errors):.2f} px; "
            f"{wrong} frames where tracked/lost disagrees with the truth"
        )
    print(f"wrote {args.out}")
    if args.snapshot:
        # First frame, first lost frame, first re-acquired frame, last frame (evenly spaced if never lost).
        first_lost = next((i for i, gone in enumerate(lost) if gone), None)
        back = next((i for i in range(first_lost or 0, len(lost)) if not lost[i]), None) if first_lost else None
        picks = [0, first_lost, back, len(annotated) - 1] if back else np.linspace(0, len(annotated) - 1, 4).astype(int)
        try:
            write_image(args.snapshot, np.concatenate([annotated[i] for i in picks], axis=1), args.overwrite)
        except OSError as error:
            raise SystemExit(f"error: {error}") from None
        print(f"wrote {args.snapshot}")


if __name__ == "__main__":
    main()
