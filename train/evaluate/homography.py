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

from cvmrdesc.files import IMAGE_SUFFIXES, read_image
from cvmrdesc.matching import mutual_nearest

Describe = Callable[[np.ndarray, Sequence[cv2.KeyPoint]], np.ndarray]


def project(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (N, 2) points by a 3x3 homography."""
    q = np.c_[points, np.ones(len(points))] @ H.T
    return q[:, :2] / q[:, 2:]


@dataclass
class PairResult:
    """Matching figures of one image pair.

    Attributes:
        matches: mutual nearest neighbours.
        correct: of those, within the threshold under the true homography.
        correspondences: keypoints of image 1 with a keypoint of image 2 within the threshold.
        average_precision: AP of the nearest-neighbour matches ranked by descriptor distance, recall taken
            over ``correspondences``.
        corner_error: mean distance (px) between the image-1 corners mapped by the RANSAC homography of
            the mutual matches and by the true one; inf when no homography was found.
    """

    matches: int
    correct: int
    correspondences: int
    average_precision: float
    corner_error: float

    @property
    def matching_score(self) -> float:
        return self.correct / max(self.correspondences, 1)


def average_precision(distances: np.ndarray, correct: np.ndarray, positives: int) -> float:
    """AP of matches ranked by ascending distance, with ``positives`` relevant items in all."""
    if positives == 0:
        return 0.0
    hits = np.asarray(correct, bool)[np.argsort(distances, kind="stable")]
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    return float(precision[hits].sum() / positives)


def corner_error(H_est: np.ndarray | None, H_true: np.ndarray, shape: tuple[int, int]) -> float:
    """Mean distance (px) between the corners of an (h, w) image mapped by two homographies."""
    if H_est is None:
        return float("inf")
    h, w = shape[:2]
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    return float(np.linalg.norm(project(H_est, corners) - project(H_true, corners), axis=1).mean())


def match_pair(
    kp1: Sequence[cv2.KeyPoint],
    desc1: np.ndarray,
    kp2: Sequence[cv2.KeyPoint],
    desc2: np.ndarray,
    H: np.ndarray,
    threshold: float = 3.0,
    norm: int = cv2.NORM_L2,
    shape: tuple[int, int] | None = None,
) -> PairResult:
    """Score one pair against the homography ``H`` (image 1 -> image 2); ``shape`` (h, w) of image 1
    enables the homography estimate."""
    p1 = np.array([k.pt for k in kp1], np.float64).reshape(-1, 2)
    p2 = np.array([k.pt for k in kp2], np.float64).reshape(-1, 2)
    if len(p1) == 0 or len(p2) == 0:
        return PairResult(0, 0, 0, 0.0, float("inf"))
    mapped = project(H, p1)
    nearest = np.full(len(p1), np.inf)
    for start in range(0, len(p1), 1024):  # bounded memory for large keypoint sets
        d = np.linalg.norm(mapped[start : start + 1024, None] - p2[None], axis=2)
        nearest[start : start + 1024] = d.min(axis=1)
    correspondences = int((nearest < threshold).sum())
    pairs = mutual_nearest(desc1, desc2, norm)
    err = np.linalg.norm(mapped[pairs[:, 0]] - p2[pairs[:, 1]], axis=1)
    nn = cv2.BFMatcher(norm).match(*(np.ascontiguousarray(d) for d in (desc1, desc2)))
    nn_err = np.linalg.norm(mapped[[m.queryIdx for m in nn]] - p2[[m.trainIdx for m in nn]], axis=1)
    ap = average_precision(np.array([m.distance for m in nn]), nn_err < threshold, correspondences)
    H_est = None
    if shape is not None and len(pairs) >= 4:
        H_est, _ = cv2.findHomography(p1[pairs[:, 0]], p2[pairs[:, 1]], cv2.RANSAC, threshold)
    return PairResult(
        len(pairs), int((err < threshold).sum()), correspondences, ap, corner_error(H_est, H, shape or (0, 0))
    )


def read_homography(path: Path) -> np.ndarray:
    """A 3 x 3 homography from a text file, or an error naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such homography file")
    try:
        H = np.loadtxt(path)
    except ValueError as error:
        raise ValueError(f"{path}: not a 3 x 3 homography ({error})") from None
    if H.shape != (3, 3) or not np.isfinite(H).all():
        raise ValueError(f"{path}: not a 3 x 3 homography (shape {H.shape})")
    return H


def load_sequence(folder: str | Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Grey images and homographies (image 1 -> image k) of a sequence in the Oxford layout
    (img1..imgK, H1to2p..H1toKp) or the HPatches layout (1..K.ppm, H_1_2..H_1_K).

    Raises:
        FileNotFoundError, NotADirectoryError: no such folder, no sequence in it, or a homography file missing.
        ImageReadError: an image is unreadable or truncated (names it). ValueError: a homography file is not
            a 3 x 3 matrix (names it).
    """
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"sequence folder not found: {folder}")
    if not folder.is_dir():
        raise NotADirectoryError(f"not a sequence folder: {folder}")
    oxford = (folder / "H1to2p").exists()
    images, homographies = [], []
    for k in range(1, 100):
        stem = f"img{k}" if oxford else str(k)
        path = next((p for p in sorted(folder.glob(f"{stem}.*")) if p.suffix.lower() in IMAGE_SUFFIXES), None)
        if path is None:
            break
        images.append(read_image(path, cv2.IMREAD_GRAYSCALE))
        if k > 1:
            homographies.append(read_homography(folder / (f"H1to{k}p" if oxford else f"H_1_{k}")))
    if len(images) < 2:
        raise FileNotFoundError(f"no Oxford (img1.*, H1to2p) or HPatches (1.ppm, H_1_2) sequence in {folder}")
    return images, homographies


def make_detector(name: str, num_keypoints: int) -> cv2.Feature2D:
    """Keypoint detector by name: sift (DoG, the default), orb, akaze."""
    if name == "sift":
        return cv2.SIFT_create(num_keypoints)
    if name == "orb":
        return cv2.ORB_create(num_keypoints)
    if name == "akaze":
        return cv2.xfeatures2d.AKAZE_create()
    raise KeyError(f"unknown detector {name!r}: sift, orb or akaze")


def unnormalized(keypoints: Sequence[cv2.KeyPoint], size: float) -> list[cv2.KeyPoint]:
    """The keypoints at one fixed size and upright: the paper's "unnormalized patches"."""
    return [cv2.KeyPoint(k.pt[0], k.pt[1], size, 0.0, k.response, k.octave, k.class_id) for k in keypoints]


def sequence_scores(
    images: Sequence[np.ndarray],
    homographies: Sequence[np.ndarray],
    describe: Describe,
    num_keypoints: int = 2000,
    threshold: float = 3.0,
    norm: int = cv2.NORM_L2,
    detector: str = "sift",
    fixed_size: float | None = None,
) -> list[PairResult]:
    """Match image 1 against each other image, keypoints detected independently in each; with
    ``fixed_size`` the descriptors see unnormalized (fixed-size, upright) patches."""
    finder = make_detector(detector, num_keypoints)
    described = []
    for image in images:
        keypoints = finder.detect(image, None)[:num_keypoints]
        shown = unnormalized(keypoints, fixed_size) if fixed_size else keypoints
        described.append((keypoints, describe(image, shown)))
    (kp1, d1), rest = described[0], described[1:]
    return [match_pair(kp1, d1, kp, d, H, threshold, norm, images[0].shape) for (kp, d), H in zip(rest, homographies)]


def summary(results: Sequence[PairResult]) -> dict:
    """Mean matching score, mAP and the share of pairs whose homography is within 1, 3 and 5 px."""
    errors = np.array([r.corner_error for r in results])
    return {
        "mean_matching_score": float(np.mean([r.matching_score for r in results])),
        "mAP": float(np.mean([r.average_precision for r in results])),
        **{f"H_accuracy@{t}px": float(np.mean(errors < t)) for t in (1, 3, 5)},
    }


def plot_scores(results: dict, path: Path) -> None:
    """Matching score per image pair, one line per descriptor and patch mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, entry in results.items():
        ax.plot(range(2, 2 + len(entry["matching_score"])), entry["matching_score"], marker="o", label=label)
    ax.set(xlabel="image pair 1-k", ylabel="matching score", ylim=(0, 1))
    ax.grid(alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=120, bbox_inches="tight")


def main(argv: list[str] | None = None) -> None:
    """``python -m train.evaluate homography SEQUENCE... [--descriptors ...] [--out DIR]``"""
    from tqdm import tqdm

    from train.evaluate.descriptors import REGISTRY, make, norm_of

    p = argparse.ArgumentParser(description="Keypoint matching on homography sequences (Oxford or HPatches layout)")
    p.add_argument("sequences", nargs="+", help="folders with img1..imgK + H1to2p.. or 1..K.ppm + H_1_2..")
    p.add_argument("--descriptors", nargs="+", default=["mrdesc", "sift", "rootsift"], choices=sorted(REGISTRY))
    p.add_argument("--keypoints", type=int, default=2000)
    p.add_argument("--detector", default="sift", choices=["sift", "orb", "akaze"])
    p.add_argument(
        "--patches",
        nargs="+",
        default=["normalized"],
        choices=["normalized", "unnormalized"],
        help="normalized: keypoint scale and orientation; unnormalized: --fixed-size, upright",
    )
    p.add_argument("--fixed-size", type=float, default=8.0, help="keypoint size (px) for unnormalized patches")
    p.add_argument("--threshold", type=float, default=3.0, help="pixel distance of a correct match")
    p.add_argument("--model", help="ONNX model for mrdesc (default: the shipped one)")
    p.add_argument("--support", type=float, help="support factor for mrdesc (default: the model's)")
    p.add_argument("--max-anisotropy", type=float, help="affine shape cap for mrdesc (default: the model's)")
    p.add_argument("--weights-dir", help="folder with tfeat-liberty.params and hardtfeat.pth")
    p.add_argument("--out", help="folder for results.json, table.md and matching_score.png")
    args = p.parse_args(argv)
    try:  # every image and homography read before any description, so a bad file stops the run at once
        sequences = {Path(folder).name: load_sequence(folder) for folder in args.sequences}
    except (ValueError, OSError) as error:
        p.error(str(error))
    describers = {}
    for name in args.descriptors:
        try:
            options = {"model_path": args.model, "support": args.support, "max_anisotropy": args.max_anisotropy}
            describers[name] = make(name, weights_dir=args.weights_dir, **options)
        except FileNotFoundError as error:
            print(f"{name}: skipped ({error})")
        except ValueError as error:  # a weights file that is corrupt or unsafe, a model that does not load
            p.error(f"{name}: {error}")
    results: dict[str, dict] = {}
    for name, describe in tqdm(describers.items(), desc="descriptors", disable=len(describers) < 2):
        for mode in args.patches:
            pairs = []
            for images, homographies in sequences.values():
                pairs += sequence_scores(
                    images,
                    homographies,
                    describe,
                    args.keypoints,
                    args.threshold,
                    norm_of(name),
                    args.detector,
                    args.fixed_size if mode == "unnormalized" else None,
                )
            label = name if args.patches == ["normalized"] else f"{name} ({mode})"
            results[label] = {
                "matching_score": [r.matching_score for r in pairs],
                "average_precision": [r.average_precision for r in pairs],
                "corner_error": [r.corner_error for r in pairs],
                **summary(pairs),
            }
    pair_names = [f"{seq} 1-{k + 2}" for seq, (_, hs) in sequences.items() for k in range(len(hs))]
    lines = [
        f"| descriptor | {' | '.join(pair_names)} | mean MS | mAP | H@1/3/5 px |",
        f"|---|{'---|' * (len(pair_names) + 3)}",
    ]
    for label, entry in results.items():
        accuracy = "/".join(f"{entry[f'H_accuracy@{t}px']:.2f}" for t in (1, 3, 5))
        scores = " | ".join(f"{v:.3f}" for v in entry["matching_score"])
        lines.append(f"| {label} | {scores} | {entry['mean_matching_score']:.3f} | {entry['mAP']:.3f} | {accuracy} |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        keys = ("keypoints", "detector", "fixed_size", "threshold", "support", "max_anisotropy")
        settings = {k: getattr(args, k) for k in keys}
        (out / "results.json").write_text(
            json.dumps(
                {"sequences": args.sequences, "pairs": pair_names, "settings": settings, "results": results}, indent=1
            )
        )
        (out / "table.md").write_text(table + "\n")
        plot_scores(results, out / "matching_score.png")
