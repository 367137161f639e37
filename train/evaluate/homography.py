"""Keypoint matching on image pairs related by a known homography: ``python -m train evaluate homography
SEQUENCE... [--descriptors ...] [--out DIR]``, Oxford or HPatches layout.

The figures are :mod:`train.metrics`' matching score and AP, and the share of pairs whose RANSAC
homography is within 1, 3 and 5 px (corner error). With 2,000 OpenCV SIFT keypoints and 3 px this gives
0.289 for SIFT and 0.317 for RootSIFT averaged over Oxford graf 1-2 .. 1-6.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from cvmrdesc.files import IMAGE_SUFFIXES, atomic_dir, check_output, read_image
from train.evaluate.descriptors import PATCH_OPTIONS, REGISTRY, Describe, describer_options, make_available, norm_of
from train.metrics import PairResult, match_pair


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


def evaluate(args: argparse.Namespace, sequences: dict, found: dict[str, Describe]) -> dict[str, dict]:
    """Per descriptor (and patch mode): the figures of every pair of every sequence, and their summary."""
    from tqdm import tqdm

    results: dict[str, dict] = {}
    for name, describe in tqdm(found.items(), desc="descriptors", disable=len(found) < 2):
        for mode in args.patches:
            fixed = args.fixed_size if mode == "unnormalized" else None
            pairs = []
            for images, homographies in sequences.values():
                pairs += sequence_scores(
                    images, homographies, describe, args.keypoints, args.threshold, norm_of(name), args.detector, fixed
                )
            label = name if args.patches == ["normalized"] else f"{name} ({mode})"
            results[label] = {
                "matching_score": [r.matching_score for r in pairs],
                "average_precision": [r.average_precision for r in pairs],
                "corner_error": [r.corner_error for r in pairs],
                **summary(pairs),
            }
    return results


def markdown_table(results: dict[str, dict], pair_names: list[str]) -> str:
    """A row per descriptor: the matching score of every pair, the mean, mAP and H accuracy."""
    lines = [
        f"| descriptor | {' | '.join(pair_names)} | mean MS | mAP | H@1/3/5 px |",
        f"|---|{'---|' * (len(pair_names) + 3)}",
    ]
    for label, entry in results.items():
        accuracy = "/".join(f"{entry[f'H_accuracy@{t}px']:.2f}" for t in (1, 3, 5))
        scores = " | ".join(f"{v:.3f}" for v in entry["matching_score"])
        lines.append(f"| {label} | {scores} | {entry['mean_matching_score']:.3f} | {entry['mAP']:.3f} | {accuracy} |")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Own options (the describers' --model, --refiner, --support, --max-anisotropy, --shape-iterations,
    --weights-dir and --overwrite come from :mod:`train.cli`)."""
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
    p.add_argument("--out", help="folder for results.json, table.md and matching_score.png (a new one)")


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Evaluate as ``args`` say; every input and the output checked before any description."""
    try:  # every image and homography read before any description, so a bad file stops the run at once
        sequences = {Path(folder).name: load_sequence(folder) for folder in args.sequences}
        if args.out:
            check_output(args.out, args.sequences, args.overwrite)
    except (ValueError, OSError) as error:
        p.error(str(error))
    try:
        found = make_available(args.descriptors, weights_dir=args.weights_dir, **describer_options(args))
    except ValueError as error:
        p.error(str(error))
    results = evaluate(args, sequences, found)
    pair_names = [f"{seq} 1-{k + 2}" for seq, (_, hs) in sequences.items() for k in range(len(hs))]
    table = markdown_table(results, pair_names)
    print(table)
    if not args.out:
        return
    keys = ("keypoints", "detector", "fixed_size", "threshold", "model", "refiner", *PATCH_OPTIONS)
    report = {"sequences": args.sequences, "pairs": pair_names, "settings": {k: getattr(args, k) for k in keys}}
    with atomic_dir(args.out, args.overwrite) as partial:
        (partial / "results.json").write_text(json.dumps({**report, "results": results}, indent=1))
        (partial / "table.md").write_text(table + "\n")
        plot_scores(results, partial / "matching_score.png")
