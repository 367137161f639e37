"""Matching score on held-out photos under the validation's warps: ``python -m train evaluate photos PHOTOS
[--descriptors ...] [--pairs 48] [--keypoints 500] [--out DIR]``.

The pairs are those training validates on (:func:`train.training.held_out_warps`): every 20th photo of
PHOTOS, up to ``--max-side`` pixels, warped once by ``train.training.VALIDATION_WARP`` with photometric
noise, fixed by ``--seed``; SIFT detected independently in each view. With the defaults and the training
photos this is the validation of the shipped models' recipes (``--val-pairs 48``): ``mrdesc`` gives
0.5.0's 0.5471. Descriptors that change keypoints (``mrdesc-refined``) are scored at the detected points.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cvmrdesc.files import atomic_dir, check_output
from train.evaluate.descriptors import PATCH_OPTIONS, REGISTRY, Describe, describer_options, make_available, norm_of
from train.metrics import match_warped_pairs
from train.training import held_out_warps


def photo_scores(pairs: list, describe: Describe, num_keypoints: int, norm: int) -> dict:
    """Per pair and mean matching score and average precision of ``describe`` on (source, warped, H) pairs."""
    results = match_warped_pairs(pairs, describe, num_keypoints, norm)
    scores = [r.matching_score for r in results]
    precisions = [r.average_precision for r in results]
    return {
        "matching_score": scores,
        "average_precision": precisions,
        "mean_matching_score": float(np.mean(scores)),
        "mAP": float(np.mean(precisions)),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Own options (the describers' --model, --refiner, --weights-dir, --support, --max-anisotropy,
    --shape-iterations, --seed and --overwrite come from :mod:`train.cli`)."""
    p.add_argument("photos", help="folder of photographs (every --holdout-every-th is used)")
    p.add_argument("--descriptors", nargs="+", default=["mrdesc", "sift"], choices=sorted(REGISTRY))
    p.add_argument("--pairs", type=int, default=48, help="held-out photos to warp (default: %(default)s)")
    p.add_argument("--keypoints", type=int, default=500, help="SIFT keypoints per view (default: %(default)s)")
    p.add_argument("--holdout-every", type=int, default=20, help="hold-out rule (default: %(default)s)")
    p.add_argument("--max-side", type=int, default=640, help="photo size in pixels (default: %(default)s)")
    p.add_argument("--out", help="folder for results.json and table.md (a new one)")


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Evaluate as ``args`` say; the inputs and the output checked before any description."""
    for name in ("pairs", "keypoints", "holdout_every", "max_side"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not Path(args.photos).is_dir():
        p.error(f"photos: {args.photos} is not a folder")
    try:
        if args.out:
            check_output(args.out, [args.photos], args.overwrite)
        pairs = held_out_warps(args.photos, args.holdout_every, args.max_side, args.pairs, args.seed)
        if not pairs:
            raise ValueError(f"photos: no readable held-out photo in {args.photos}")
        found = make_available(args.descriptors, weights_dir=args.weights_dir, **describer_options(args))
    except (ValueError, OSError) as error:
        p.error(str(error))
    results = {name: photo_scores(pairs, describe, args.keypoints, norm_of(name)) for name, describe in found.items()}
    lines = [f"| descriptor | matching score ({len(pairs)} pairs) | mAP |", "|---|---|---|"]
    lines += [f"| {name} | {r['mean_matching_score']:.4f} | {r['mAP']:.4f} |" for name, r in results.items()]
    table = "\n".join(lines)
    print(table)
    if args.out:
        keys = ("pairs", "keypoints", "holdout_every", "max_side", "seed", "model", "refiner", *PATCH_OPTIONS)
        report = {"photos": args.photos, "settings": {k: getattr(args, k) for k in keys}, "results": results}
        with atomic_dir(args.out, args.overwrite) as partial:
            (partial / "results.json").write_text(json.dumps(report, indent=1))
            (partial / "table.md").write_text(table + "\n")
