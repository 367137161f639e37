"""Patch-pair classification: ROC and FPR95 (false positive rate at 95% recall) on labelled pairs of a
PS scene (:mod:`train.data.ps`) or of the Brown/UBC PhotoTour layout (Winder and Brown), read here:
``python -m train evaluate pairs FOLDER [--pairs m50_...] [--descriptors ...] [--out DIR]``.

PhotoTour layout: ``patches*.bmp`` sheets of 16 x 16 patches of 64 x 64 pixels, read row by row and
sheet by sheet; ``info.txt`` with the 3D point id of each patch (first column); ``m50_*.txt`` with
one pair per line: ``patch1 point1 _ patch2 point2 _ _`` (matching when the point ids agree).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cvmrdesc.extractor import side_by_side
from cvmrdesc.files import atomic_dir, check_output, read_image
from train.data.ps import read_ps
from train.evaluate.descriptors import PATCH_REGISTRY, make_patches
from train.metrics import fpr_at_recall, pair_distances, roc_curve

BROWN_PATCH = 64
BROWN_GRID = 16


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
    """The labelled test pairs of a PS scene (:mod:`train.data.ps`)."""
    scene = read_ps(folder)
    if scene.test_pairs is None:
        raise FileNotFoundError(f"{folder} has no test_pairs.txt")
    return PatchPairs(scene.patches, scene.point_ids, scene.test_pairs[:, :2], scene.test_pairs[:, 2] == 1)


def read_other_cut(folder: str | Path, data: PatchPairs) -> PatchPairs:
    """The test pairs of ``folder``, another cut of ``data``'s scene: the same points, pairs and labels.

    Raises:
        ValueError: they differ, or ``folder`` is no readable PS scene with test pairs (naming the option).
    """
    try:
        other = read_ps_pairs(folder)
    except (ValueError, OSError) as error:
        raise ValueError(f"--other-cut: {error}") from None
    same = len(other.patches) == len(data.patches) and np.array_equal(other.point_ids, data.point_ids)
    if not (same and np.array_equal(other.pairs, data.pairs) and np.array_equal(other.matching, data.matching)):
        raise ValueError(f"--other-cut {folder}: its patches or test pairs differ from the scene's: not a recut of it")
    return other


def plot_roc(curves: dict, results: dict, path: Path) -> None:
    """ROC curves (log false positive rate), one per descriptor, labelled with its FPR95."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    for name, (fpr, tpr) in curves.items():
        ax.plot(fpr, tpr, label=f"{name} (FPR95 {100 * results[name]:.1f}%)")
    ax.set(xlabel="false positive rate", ylabel="true positive rate", xscale="log", xlim=(1e-3, 1))
    ax.legend()
    fig.savefig(path, dpi=120, bbox_inches="tight")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Own options (--model, --weights-dir and --overwrite come from :mod:`train.cli`)."""
    p.add_argument("folder", help="PS scene (patches.npy, test_pairs.txt) or PhotoTour scene (patches*.bmp, info.txt)")
    p.add_argument("--pairs", help="PhotoTour pairs file in the folder, e.g. m50_100000_100000_0.txt")
    p.add_argument("--descriptors", nargs="+", default=["mrdesc", "sift"], choices=sorted(PATCH_REGISTRY))
    p.add_argument(
        "--other-cut",
        help="the PS scene cut another way (train recut): each describer also scored on both cuts, its two "
        "descriptors of a patch side by side as MRDescExtractor(two_regions=True) describes (row NAME+CUT)",
    )
    p.add_argument("--out", help="folder for results.json and roc.png (a new one)")


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Evaluate as ``args`` say: the pairs, every describer and the output checked before any description."""
    try:
        if args.pairs and args.other_cut:
            raise ValueError("--other-cut is for PS scenes; --pairs reads a PhotoTour one")
        data = read_brown(args.folder, args.pairs) if args.pairs else read_ps_pairs(args.folder)
        other = read_other_cut(args.other_cut, data) if args.other_cut else None
        describers = {
            name: make_patches(name, model_path=args.model, weights_dir=args.weights_dir) for name in args.descriptors
        }
        if args.out:
            check_output(args.out, [args.folder, *filter(None, [args.other_cut])], args.overwrite)
    except (ValueError, OSError) as error:
        p.error(str(error))
    used = np.unique(data.pairs)
    index = np.full(len(data.patches), -1)
    index[used] = np.arange(len(used))
    results, curves = {}, {}
    print("| descriptor | FPR95 |\n|---|---|")
    for name, describe in describers.items():
        described = {name: describe(np.asarray(data.patches[used]))}
        if other is not None:
            square = describe(np.asarray(other.patches[used]))
            described[f"{name}+{Path(args.other_cut).name}"] = side_by_side(described[name], square)
        for row, descriptors in described.items():
            distances = pair_distances(descriptors, index[data.pairs])
            results[row] = fpr_at_recall(distances, data.matching)
            curves[row] = roc_curve(distances, data.matching)
            print(f"| {row} | {100 * results[row]:.2f}% |")
    if args.out:
        with atomic_dir(args.out, args.overwrite) as partial:
            report = {"folder": args.folder, "pairs": args.pairs, "other_cut": args.other_cut, "fpr95": results}
            (partial / "results.json").write_text(json.dumps(report))
            plot_roc(curves, results, partial / "roc.png")
