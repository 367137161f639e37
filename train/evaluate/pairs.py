"""Patch-pair classification: ROC and FPR95 (false positive rate at 95% recall) on labelled pairs of a
PS scene (train/scenes/ps.py) or of the Brown/UBC PhotoTour layout (Winder and Brown), read here.

PhotoTour layout: ``patches*.bmp`` sheets of 16 x 16 patches of 64 x 64 pixels, read row by row and
sheet by sheet; ``info.txt`` with the 3D point id of each patch (first column); ``m50_*.txt`` with
one pair per line: ``patch1 point1 _ patch2 point2 _ _`` (matching when the point ids agree).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

BROWN_PATCH = 64
BROWN_GRID = 16
DESCRIPTORS = ("mrdesc", "mrdesc-int8", "tfeat", "hardtfeat", "sift")


def roc_curve(distances: np.ndarray, matching: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """False and true positive rates as the acceptance threshold sweeps over the sorted distances.

    Args:
        distances: (P,) descriptor distances of the pairs (smaller = more alike).
        matching: (P,) bool, True for matching pairs.

    Returns:
        (fpr, tpr), each (P,) float64, the rates when the k smallest distances are accepted.
    """
    matching = np.asarray(matching, bool)
    if matching.all() or not matching.any():
        raise ValueError("need both matching and non-matching pairs")
    order = np.argsort(distances, kind="stable")
    hits = matching[order]
    return np.cumsum(~hits) / (~hits).sum(), np.cumsum(hits) / hits.sum()


def fpr_at_recall(distances: np.ndarray, matching: np.ndarray, recall: float = 0.95) -> float:
    """False positive rate at the first threshold whose true positive rate reaches ``recall`` (FPR95)."""
    fpr, tpr = roc_curve(distances, matching)
    return float(fpr[np.searchsorted(tpr, recall - 1e-12)])


@dataclass
class PatchPairs:
    """Patches and labelled pairs of a patch data set.

    Attributes:
        patches: (N, S, S) uint8.
        point_ids: (N,) int64 3D point of each patch.
        pairs: (P, 2) int64 patch indices.
        matching: (P,) bool.
    """

    patches: np.ndarray
    point_ids: np.ndarray
    pairs: np.ndarray
    matching: np.ndarray


def read_brown(folder: str | Path, pairs_file: str) -> PatchPairs:
    """Read a PhotoTour scene (``folder`` with patches*.bmp, info.txt and ``pairs_file``).

    Raises:
        FileNotFoundError, NotADirectoryError: no such folder or file. ValueError, ImageReadError: a file is
            unreadable or disagrees with the others (pair indices outside the patches); the message names it.
    """
    from cvmrdesc.files import read_image

    folder = Path(folder)
    if not folder.is_dir():
        raise (NotADirectoryError if folder.exists() else FileNotFoundError)(f"not a PhotoTour folder: {folder}")
    for name in ("info.txt", pairs_file):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder / name}: no such file")
    point_ids = np.loadtxt(folder / "info.txt", dtype=np.int64, usecols=0, ndmin=1)
    sheets = sorted(folder.glob("patches*.bmp"))
    if not sheets:
        raise FileNotFoundError(f"no patches*.bmp in {folder}")
    tiles = []
    for sheet_path in sheets:
        sheet = read_image(sheet_path, cv2.IMREAD_GRAYSCALE)
        if sheet.shape != (BROWN_GRID * BROWN_PATCH,) * 2:
            raise ValueError(f"{sheet_path} is not a {BROWN_GRID}x{BROWN_GRID} sheet of {BROWN_PATCH}px patches")
        grid = sheet.reshape(BROWN_GRID, BROWN_PATCH, BROWN_GRID, BROWN_PATCH).swapaxes(1, 2)
        tiles.append(grid.reshape(-1, BROWN_PATCH, BROWN_PATCH))
    patches = np.concatenate(tiles)[: len(point_ids)]
    if len(patches) < len(point_ids):
        raise ValueError(f"{len(point_ids)} patches listed in info.txt but {len(patches)} in the sheets")
    table = np.loadtxt(folder / pairs_file, dtype=np.int64, ndmin=2)
    if table.shape[1] < 5:
        raise ValueError(f"{folder / pairs_file}: {table.shape[1]} columns, expected patch1 point1 _ patch2 point2 ...")
    pairs = table[:, [0, 3]]
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= len(patches)):
        raise ValueError(f"{folder / pairs_file}: patch index outside the {len(patches)} patches")
    return PatchPairs(patches, point_ids, pairs, table[:, 1] == table[:, 4])


def read_ps_pairs(folder: str | Path) -> PatchPairs:
    """The labelled test pairs of a PS scene (``train/scenes/ps.py``)."""
    from train.scenes.ps import read_ps

    scene = read_ps(folder)
    if scene.test_pairs is None:
        raise FileNotFoundError(f"{folder} has no test_pairs.txt")
    return PatchPairs(scene.patches, scene.point_ids, scene.test_pairs[:, :2], scene.test_pairs[:, 2] == 1)


def pair_distances(descriptors: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(P,) Euclidean distances between the descriptors of each pair."""
    return np.linalg.norm(descriptors[pairs[:, 0]] - descriptors[pairs[:, 1]], axis=1)


def describe_patches(
    name: str, patches: np.ndarray, model_path: str | None = None, weights_dir: str | None = None
) -> np.ndarray:
    """(N, D) float32 descriptors of (N, S, S) uint8 patches, each taken as one whole support region.

    mrdesc (fp32, or its shipped int8 sibling as mrdesc-int8) resamples to its 96 x 96 input, TFeat to
    32 x 32; SIFT describes a keypoint at the patch
    centre whose 4 x 4 histogram grid (6 x kp.size wide) spans the patch.
    """
    side = patches.shape[1]
    if name in ("mrdesc", "mrdesc-int8"):
        from cvmrdesc.runtime import DescriptorSession

        session = DescriptorSession(model_path, precision="int8" if name == "mrdesc-int8" else "fp32")
        size = session.info.patch_size
        resized = np.stack([cv2.resize(p, (size, size), interpolation=cv2.INTER_LINEAR) for p in patches])
        resized = resized.astype(np.float32) / 255
        return session.run_batched(resized, 256)
    if name in ("tfeat", "hardtfeat"):
        import torch

        from train.evaluate.descriptors import weights_path
        from train.evaluate.tfeat import PATCH_SIZE, TFeat

        weights = weights_path(weights_dir, "tfeat-liberty.params" if name == "tfeat" else "hardtfeat.pth")
        model = TFeat.load(weights)
        small = np.stack([cv2.resize(p, (PATCH_SIZE, PATCH_SIZE), interpolation=cv2.INTER_AREA) for p in patches])
        with torch.no_grad():
            return model(torch.from_numpy(small.astype(np.float32) / 255)[:, None]).numpy()
    if name == "sift":
        sift = cv2.SIFT_create()
        centre = [cv2.KeyPoint((side - 1) / 2, (side - 1) / 2, side / 6.0, 0)]
        return np.concatenate([sift.compute(p, centre)[1] for p in patches])
    raise KeyError(f"unknown patch descriptor {name!r}; known: mrdesc, mrdesc-int8, tfeat, hardtfeat, sift")


def main(argv: list[str] | None = None) -> None:
    """``python -m train.evaluate pairs FOLDER [--pairs m50_...] [--descriptors ...] [--out DIR]``: a PS scene
    (patches.npy, test_pairs.txt) or a PhotoTour scene (with ``--pairs``)."""
    import argparse
    import json

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folder", help="PS scene (patches.npy, test_pairs.txt) or PhotoTour scene (patches*.bmp, info.txt)")
    p.add_argument("--pairs", help="PhotoTour pairs file in the folder, e.g. m50_100000_100000_0.txt")
    p.add_argument("--descriptors", nargs="+", default=["mrdesc", "sift"], choices=DESCRIPTORS)
    p.add_argument("--model", help="ONNX model for mrdesc")
    p.add_argument("--weights-dir", help="folder with the TFeat weights")
    p.add_argument("--out", help="folder for results.json and roc.png")
    args = p.parse_args(argv)
    try:  # the pairs and every weights file checked before any description
        data = read_brown(args.folder, args.pairs) if args.pairs else read_ps_pairs(args.folder)
        for name in set(args.descriptors) & {"tfeat", "hardtfeat"}:
            from train.evaluate.descriptors import weights_path
            from train.evaluate.tfeat import TFeat

            TFeat.load(weights_path(args.weights_dir, "tfeat-liberty.params" if name == "tfeat" else "hardtfeat.pth"))
    except (ValueError, OSError) as error:
        p.error(str(error))
    used = np.unique(data.pairs)
    index = np.full(len(data.patches), -1)
    index[used] = np.arange(len(used))
    results, curves = {}, {}
    print("| descriptor | FPR95 |\n|---|---|")
    for name in args.descriptors:
        descriptors = describe_patches(name, np.asarray(data.patches[used]), args.model, args.weights_dir)
        distances = pair_distances(descriptors, index[data.pairs])
        results[name] = fpr_at_recall(distances, data.matching)
        curves[name] = roc_curve(distances, data.matching)
        print(f"| {name} | {100 * results[name]:.2f}% |")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps({"folder": args.folder, "pairs": args.pairs, "fpr95": results}))
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 4))
        for name, (fpr, tpr) in curves.items():
            ax.plot(fpr, tpr, label=f"{name} (FPR95 {100 * results[name]:.1f}%)")
        ax.set(xlabel="false positive rate", ylabel="true positive rate", xscale="log", xlim=(1e-3, 1))
        ax.legend()
        fig.savefig(out / "roc.png", dpi=120, bbox_inches="tight")


if __name__ == "__main__":
    main()
