"""``cvmrdesc extract|match|reconstruct``: the COLMAP pipeline of :mod:`cvmrdesc.sfm` from the shell.

cvmrdesc reconstruct IMAGE_DIR --out DIR            # features, matches, COLMAP model in DIR/sparse/0
cvmrdesc extract IMAGE_DIR --out features.h5        # hloc feature file, resumable
cvmrdesc match features.h5 --out matches.h5 --pairs sequential:10
"""

from __future__ import annotations

import argparse
import logging
import sys

from cvmrdesc import __version__
from cvmrdesc.runtime import PRECISIONS, VARIANTS
from cvmrdesc.sfm_defaults import DEFAULT_CONF

# OSError covers missing inputs and refused outputs; RuntimeError a failed Ray worker
STEP_ERRORS = (ValueError, TypeError, KeyError, OSError, RuntimeError)


def _conf(args: argparse.Namespace, defaults: dict) -> dict:
    """The options given on the command line, as overrides of ``defaults`` (:data:`DEFAULT_CONF`, whose
    keys are the options' names)."""
    return {
        step: {key: getattr(args, key) for key in values if getattr(args, key, None) is not None}
        for step, values in defaults.items()
    }


def _parser() -> argparse.ArgumentParser:
    """The command line; values are checked by :func:`cvmrdesc.sfm.merge_conf`, so that ``--help``
    and ``--version`` work without the sfm extra."""
    engine = argparse.ArgumentParser(add_help=False)
    engine.add_argument("--engine", choices=("local", "ray"), default="local", help="where the work runs")
    engine.add_argument("--ray-address", help="with --engine ray: the cluster to join (default: start one here)")
    engine.add_argument("--overwrite", action="store_true", help="replace an existing output instead of resuming")
    engine.add_argument("--quiet", action="store_true", help="no progress bars")
    extract_default, match_default, map_default = (DEFAULT_CONF[step] for step in ("extract", "match", "reconstruct"))
    extract = argparse.ArgumentParser(add_help=False)
    extract.add_argument(
        "--num-keypoints",
        type=int,
        help=f"keypoints per image (default {extract_default['num_keypoints']}; colmap-sift exceeds it as COLMAP "
        "does: whole octaves, 2 orientations)",
    )
    extract.add_argument(
        "--contrast-threshold",
        type=float,
        help=f"SIFT's contrast threshold in OpenCV's convention (default {extract_default['contrast_threshold']}; "
        "COLMAP's own is 0.02)",
    )
    extract.add_argument(
        "--detector",
        help=f"keypoint detector (default {extract_default['detector']}): colmap-sift (COLMAP's own SIFT "
        "keypoints), sift (OpenCV's) or orb",
    )
    extract.add_argument(
        "--precision",
        choices=PRECISIONS,
        help=f"shipped model to run (default {extract_default['precision']})",
    )
    extract.add_argument(
        "--variant",
        choices=VARIANTS,
        help=f"shipped network: standard (the most correct matches) or fast (default {extract_default['variant']})",
    )
    extract.add_argument(
        "--refine-geometry",
        action="store_true",
        default=None,
        help="correct keypoint angles and sizes with the learned geometry refiner before describing: more "
        f"correct matches across wide baselines, slower (default {extract_default['refine_geometry']})",
    )
    extract.add_argument(
        "--hypotheses",
        action="store_true",
        default=None,
        help="with --refine-geometry: describe each keypoint at its detected and its refined geometry and match "
        "pairs by the nearer: more inlier matches, for twice the description and several times the matching "
        f"(default {extract_default['hypotheses']})",
    )
    extract.add_argument(
        "--two-regions",
        action="store_true",
        default=None,
        help="describe each keypoint's affine and square regions side by side (256-D): fewer false matches "
        f"between patch pairs, for about twice the description (default {extract_default['two_regions']})",
    )
    extract.add_argument(
        "--batch-size", type=int, help="patches per inference call (default: the extractor's, 8 on the CPU)"
    )
    match = argparse.ArgumentParser(add_help=False)
    match.add_argument(
        "--pairs", help=f"exhaustive, sequential:N, or a file of 'name0 name1' lines (default {match_default['pairs']})"
    )
    match.add_argument("--ratio", type=float, help="also apply Lowe's ratio test at this ratio (e.g. 0.8)")

    parser = argparse.ArgumentParser(
        prog="cvmrdesc", description="Describe, match and reconstruct photo collections with MRDesc and COLMAP."
    )
    parser.add_argument("--version", action="version", version=f"cvmrdesc {__version__}")
    steps = parser.add_subparsers(dest="step", required=True)
    p = steps.add_parser("extract", parents=[extract, engine], help="describe a folder of images")
    p.add_argument("images", help="folder of images (searched recursively)")
    p.add_argument("--out", required=True, help="features file (.h5)")
    p = steps.add_parser("match", parents=[match, engine], help="match the pairs of a features file")
    p.add_argument("features", help="features file from extract")
    p.add_argument("--out", required=True, help="matches file (.h5)")
    p = steps.add_parser("reconstruct", parents=[extract, match, engine], help="extract, match and map with COLMAP")
    p.add_argument("images", help="folder of images (searched recursively)")
    p.add_argument("--out", required=True, help="output folder: features.h5, matches.h5, database.db, sparse/0")
    p.add_argument("--camera-model", help=f"COLMAP camera model (default {map_default['camera_model']})")
    p.add_argument(
        "--camera-mode",
        help=f"per_image (one camera per image) or single (one for all) (default {map_default['camera_mode']})",
    )
    p.add_argument(
        "--camera-params",
        help="known intrinsics for every camera: --camera-model's parameters, comma-separated in COLMAP's order and "
        f"pixel convention (OpenCV's cx, cy + 0.5), e.g. PINHOLE fx,fy,cx,cy; the same for every image, so images "
        f"of one size (default {map_default['camera_params']}: from EXIF or the image size)",
    )
    p.add_argument(
        "--fixed-intrinsics",
        action="store_true",
        default=None,
        help="with --camera-params: keep them through bundle adjustment, for a calibrated camera (default "
        f"{map_default['fixed_intrinsics']})",
    )
    p.add_argument("--mapper", help=f"incremental or global mapping (default {map_default['mapper']})")
    p.add_argument("--seed", type=int, help=f"seed of COLMAP's RANSAC and mapper (default {map_default['seed']})")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    try:
        from cvmrdesc import sfm
    except ImportError as error:
        parser.exit(2, f"cvmrdesc: {error.name} is missing: this command needs pip install 'cvmrdesc[sfm]'\n")
    if args.quiet:
        import pycolmap

        pycolmap.logging.minloglevel = 2  # COLMAP's own INFO lines too: warnings and errors only
    common = {"engine": args.engine, "ray_address": args.ray_address, "overwrite": args.overwrite}
    try:
        conf = sfm.merge_conf(_conf(args, DEFAULT_CONF))
        if args.step == "extract":
            names, skipped = sfm.extract(args.images, args.out, conf, progress=not args.quiet, **common)
            print(f"wrote {args.out}: {len(names)} images in the file, {len(skipped)} unreadable ones skipped")
        elif args.step == "match":
            pairs = sfm.match(args.features, args.out, conf, progress=not args.quiet, **common)
            print(f"wrote {args.out}: {len(pairs)} image pairs in the file")
        else:
            _, summary = sfm.reconstruct(args.images, args.out, conf, progress=not args.quiet, **common)
            print(f"wrote {args.out}/sparse/0: {summary}")
    except STEP_ERRORS as error:
        parser.exit(2, f"cvmrdesc {args.step}: error: {error}\n")
    except KeyboardInterrupt:
        parser.exit(130, f"cvmrdesc {args.step}: interrupted; the same command resumes where it stopped\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
