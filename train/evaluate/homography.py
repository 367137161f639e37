"""Keypoint matching on image pairs related by a known homography.

Matching score of a pair (1 -> 2): mutual nearest neighbours in descriptor space (L2) whose
keypoint in image 1, mapped by H, lands within ``threshold`` pixels of its match in image 2, divided
by the number of keypoints in image 1 that have any keypoint of image 2 within ``threshold`` after
the mapping (the ground-truth correspondences). With 2,000 OpenCV SIFT keypoints and 3 px this gives
0.289 for SIFT and 0.317 for RootSIFT averaged over Oxford graf 1-2 .. 1-6.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

Describe = Callable[[np.ndarray, Sequence[cv2.KeyPoint]], np.ndarray]


def project(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (N, 2) points by a 3x3 homography."""
    q = np.c_[points, np.ones(len(points))] @ H.T
    return q[:, :2] / q[:, 2:]


def mutual_nearest(desc1: np.ndarray, desc2: np.ndarray) -> np.ndarray:
    """(M, 2) index pairs (i, j) of mutual nearest neighbours under the L2 norm."""
    matches = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(
        np.ascontiguousarray(desc1, np.float32), np.ascontiguousarray(desc2, np.float32)
    )
    return np.array([(m.queryIdx, m.trainIdx) for m in matches], np.int64).reshape(-1, 2)


@dataclass
class PairResult:
    matches: int
    correct: int
    correspondences: int

    @property
    def matching_score(self) -> float:
        return self.correct / max(self.correspondences, 1)


def match_pair(
    kp1: Sequence[cv2.KeyPoint],
    desc1: np.ndarray,
    kp2: Sequence[cv2.KeyPoint],
    desc2: np.ndarray,
    H: np.ndarray,
    threshold: float = 3.0,
) -> PairResult:
    """Score the mutual-nearest-neighbour matches of one pair against the homography ``H`` (1 -> 2)."""
    p1 = np.array([k.pt for k in kp1], np.float64).reshape(-1, 2)
    p2 = np.array([k.pt for k in kp2], np.float64).reshape(-1, 2)
    if len(p1) == 0 or len(p2) == 0:
        return PairResult(0, 0, 0)
    mapped = project(H, p1)
    nearest = np.full(len(p1), np.inf)
    for start in range(0, len(p1), 1024):  # bounded memory for large keypoint sets
        d = np.linalg.norm(mapped[start : start + 1024, None] - p2[None], axis=2)
        nearest[start : start + 1024] = d.min(axis=1)
    pairs = mutual_nearest(desc1, desc2)
    err = np.linalg.norm(mapped[pairs[:, 0]] - p2[pairs[:, 1]], axis=1)
    return PairResult(len(pairs), int((err < threshold).sum()), int((nearest < threshold).sum()))


def load_oxford_sequence(folder: str | Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Grey images img1..imgK and homographies H1to2p..H1toKp of an Oxford-layout sequence."""
    folder = Path(folder)
    images, homographies = [], []
    for k in range(1, 100):
        path = next(
            (p for p in sorted(folder.glob(f"img{k}.*")) if p.suffix.lower() in (".png", ".ppm", ".jpg", ".pgm")), None
        )
        if path is None:
            break
        images.append(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
        if k > 1:
            homographies.append(np.loadtxt(folder / f"H1to{k}p"))
    if len(images) < 2:
        raise FileNotFoundError(f"no Oxford-layout sequence (img1.*, img2.*, H1to2p) in {folder}")
    return images, homographies


def sequence_scores(
    images: Sequence[np.ndarray],
    homographies: Sequence[np.ndarray],
    describe: Describe,
    num_keypoints: int = 2000,
    threshold: float = 3.0,
) -> list[PairResult]:
    """Match image 1 against each other image with SIFT keypoints detected independently in each."""
    detector = cv2.SIFT_create(num_keypoints)
    described = []
    for image in images:
        keypoints = detector.detect(image, None)
        described.append((keypoints, describe(image, keypoints)))
    (kp1, d1), rest = described[0], described[1:]
    return [match_pair(kp1, d1, kp, d, H, threshold) for (kp, d), H in zip(rest, homographies)]


def main(argv: list[str] | None = None) -> None:
    """``python -m train.evaluate homography SEQUENCE [--descriptors ...] [--keypoints 2000] [--json out.json]``"""
    from train.evaluate.descriptors import REGISTRY, make

    p = argparse.ArgumentParser(
        description="Matching score on an Oxford-layout homography sequence",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sequence", help="folder with img1..imgK and H1to2p..H1toKp")
    p.add_argument("--descriptors", nargs="+", default=["mrdesc", "sift", "rootsift"], choices=sorted(REGISTRY))
    p.add_argument("--keypoints", type=int, default=2000)
    p.add_argument("--model", help="ONNX model for mrdesc (default: the shipped one)")
    p.add_argument("--support", type=float, help="support factor for mrdesc (default: the model's)")
    p.add_argument("--weights-dir", help="folder with tfeat-liberty.params and hardtfeat.pth")
    p.add_argument("--json", help="write every number here")
    args = p.parse_args(argv)
    images, homographies = load_oxford_sequence(args.sequence)
    results = {}
    print(f"| descriptor | {' | '.join(f'1-{k + 2}' for k in range(len(homographies)))} | mean |")
    print(f"|---|{'---|' * (len(homographies) + 1)}")
    for name in args.descriptors:
        try:
            describe = make(name, model_path=args.model, support=args.support, weights_dir=args.weights_dir)
        except FileNotFoundError as error:
            print(f"| {name} | skipped: {error} |")
            continue
        scores = [r.matching_score for r in sequence_scores(images, homographies, describe, args.keypoints)]
        results[name] = {"matching_score": scores, "mean": float(np.mean(scores))}
        print(f"| {name} | {' | '.join(f'{s:.3f}' for s in scores)} | {np.mean(scores):.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"sequence": args.sequence, "keypoints": args.keypoints, "results": results}, f, indent=1)
