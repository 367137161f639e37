"""Reconstruction of image sets: ``cvmrdesc reconstruct`` at its defaults against COLMAP's own SIFT pipeline.

    python -m benchmarks.bench_reconstruct SCENE_DIR... --out OUT_DIR [--markdown results.md]

Each SCENE_DIR holds its images in ``images/``. Both pipelines map incrementally with ``cvmrdesc
reconstruct``'s default cameras (SIMPLE_RADIAL, one per image); COLMAP's side is pycolmap's defaults
otherwise: its SIFT (8,192 features), exhaustive matching with its verification. ``mrdesc-colmap-keypoints``
runs MRDesc on COLMAP's keypoints (its detector at its own threshold, on OpenCV's grey image, so the counts
differ slightly from COLMAP's own run); ``colmap-sift-as-many`` is COLMAP's pipeline with ``cvmrdesc
reconstruct``'s cap on features (at COLMAP's own threshold); ``colmap-sift-same-detector`` COLMAP's pipeline
at ``cvmrdesc reconstruct``'s cap and threshold, and ``colmap-dsp-sift-same-detector`` the same with COLMAP's
affine shapes and domain-size pooling; ``mrdesc-fast`` is ``cvmrdesc reconstruct --variant fast``,
``mrdesc-two-regions`` ``cvmrdesc reconstruct --two-regions``. Prints keypoints per image, registered images,
3D points, track length, reprojection error and the seconds of each stage, with the CPU named.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pycolmap

from benchmarks.machine import cpu_description
from cvmrdesc import sfm
from cvmrdesc.files import list_images
from cvmrdesc.sfm_defaults import DEFAULT_CONF


def colmap_sift(image_dir: Path, out: Path, extraction: pycolmap.FeatureExtractionOptions | None = None) -> sfm.Summary:
    """pycolmap's SIFT extraction (its defaults, or ``extraction``) on the CPU, as ``cvmrdesc reconstruct``'s
    detector runs (SiftGPU's keypoints differ), exhaustive matching and incremental mapping."""
    out.mkdir(parents=True)
    database = out / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = DEFAULT_CONF["reconstruct"]["camera_model"]  # as cvmrdesc reconstruct's
    if extraction is None:
        extraction = pycolmap.FeatureExtractionOptions()
    seconds = {}
    start = time.perf_counter()
    pycolmap.extract_features(
        database,
        image_dir,
        camera_mode=sfm.CAMERA_MODES[DEFAULT_CONF["reconstruct"]["camera_mode"]],
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    seconds["extract"] = time.perf_counter() - start
    start = time.perf_counter()
    pycolmap.match_exhaustive(database)
    seconds["match+verify"] = time.perf_counter() - start
    start = time.perf_counter()
    (out / "sparse").mkdir()
    model = sfm.map_images(database, image_dir, out / "sparse", "incremental", 0)
    seconds["map"] = time.perf_counter() - start
    return sfm.Summary.of(model, len(list_images(image_dir, True)), sfm.verified_pairs(database), seconds)


def mrdesc(image_dir: Path, out: Path) -> sfm.Summary:
    """``cvmrdesc reconstruct IMAGE_DIR --out OUT`` at its defaults."""
    return sfm.reconstruct(image_dir, out, progress=False)[1]


def mrdesc_fast(image_dir: Path, out: Path) -> sfm.Summary:
    """``cvmrdesc reconstruct IMAGE_DIR --out OUT --variant fast``: the fast network, the other defaults."""
    return sfm.reconstruct(image_dir, out, {"extract": {"variant": "fast"}}, progress=False)[1]


def mrdesc_two_regions(image_dir: Path, out: Path) -> sfm.Summary:
    """``cvmrdesc reconstruct IMAGE_DIR --out OUT --two-regions``: affine and square regions a keypoint, 256-D."""
    return sfm.reconstruct(image_dir, out, {"extract": {"two_regions": True}}, progress=False)[1]


def mrdesc_on_colmaps_keypoints(image_dir: Path, out: Path) -> sfm.Summary:
    """MRDesc on the keypoints of COLMAP's pipeline (its detector at its own threshold): nearly only the
    descriptor differs."""
    options = pycolmap.SiftExtractionOptions()
    threshold = options.peak_threshold * options.octave_resolution
    conf = {
        "extract": {
            "detector": "colmap-sift",
            "contrast_threshold": threshold,
            "num_keypoints": options.max_num_features,
        }
    }
    return sfm.reconstruct(image_dir, out, conf, progress=False)[1]


def colmap_sift_as_many(image_dir: Path, out: Path) -> sfm.Summary:
    """COLMAP's pipeline with ``cvmrdesc reconstruct``'s default cap on blobs (at COLMAP's own threshold):
    what the cap alone gives COLMAP."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = DEFAULT_CONF["extract"]["num_keypoints"]
    return colmap_sift(image_dir, out, extraction)


def _same_detector() -> pycolmap.FeatureExtractionOptions:
    """COLMAP's extraction at ``cvmrdesc reconstruct``'s default cap and threshold: the blobs MRDesc describes."""
    extract = DEFAULT_CONF["extract"]
    return sfm.colmap_sift_options(extract["num_keypoints"], extract["contrast_threshold"])


def colmap_sift_same_detector(image_dir: Path, out: Path) -> sfm.Summary:
    """COLMAP's pipeline on the blobs ``cvmrdesc reconstruct`` describes (its cap and threshold): the
    descriptor and the matching differ, not the detector's settings."""
    return colmap_sift(image_dir, out, _same_detector())


def colmap_dsp_sift_same_detector(image_dir: Path, out: Path) -> sfm.Summary:
    """The same with COLMAP's own quality options on, as a demanding COLMAP user runs it: affine shapes
    (MRDesc reads affine regions too) and domain-size pooling (DSP-SIFT)."""
    extraction = _same_detector()
    extraction.sift.estimate_affine_shape = extraction.sift.domain_size_pooling = True
    return colmap_sift(image_dir, out, extraction)


PIPELINES = {
    "mrdesc": mrdesc,
    "mrdesc-fast": mrdesc_fast,
    "mrdesc-two-regions": mrdesc_two_regions,
    "mrdesc-colmap-keypoints": mrdesc_on_colmaps_keypoints,
    "colmap-sift": colmap_sift,
    "colmap-sift-as-many": colmap_sift_as_many,
    "colmap-sift-same-detector": colmap_sift_same_detector,
    "colmap-dsp-sift-same-detector": colmap_dsp_sift_same_detector,
}
LABELS = {
    "mrdesc": "MRDesc (cvmrdesc reconstruct)",
    "mrdesc-fast": "MRDesc fast (--variant fast)",
    "mrdesc-two-regions": "MRDesc two regions (--two-regions)",
    "mrdesc-colmap-keypoints": "MRDesc on COLMAP's keypoints",
    "colmap-sift": "COLMAP SIFT",
    "colmap-sift-as-many": f"COLMAP SIFT, {DEFAULT_CONF['extract']['num_keypoints']:,} features",
    "colmap-sift-same-detector": "COLMAP SIFT at cvmrdesc's cap and threshold",
    "colmap-dsp-sift-same-detector": "COLMAP DSP-SIFT, affine shapes, at cvmrdesc's cap and threshold",
}


def keypoints_per_image(database: Path) -> float:
    with pycolmap.Database.open(database) as db:
        return db.num_keypoints() / max(db.num_images(), 1)


def row(scene: str, pipeline: str, s: sfm.Summary, keypoints: float) -> str:
    times = ", ".join(f"{k} {v:.0f}" for k, v in s.seconds.items())
    return (
        f"| {scene} | {pipeline} | {keypoints:,.0f} | {s.registered}/{s.images} | {s.points:,} | "
        f"{s.mean_track_length:.2f} | {s.mean_reprojection_error:.3f} | {s.inlier_matches:,} | "
        f"{sum(s.seconds.values()):.0f} ({times}) |"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scenes", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="work folder (one sub-folder per scene and pipeline)")
    parser.add_argument("--markdown", type=Path, help="also append the table rows to this file")
    parser.add_argument("--pipelines", nargs="+", choices=PIPELINES, default=list(PIPELINES))
    args = parser.parse_args(argv)
    for scene in args.scenes:
        if not (scene / "images").is_dir():
            parser.error(f"{scene} has no images/ folder")
        for pipeline in args.pipelines:
            if (args.out / scene.name / pipeline).exists():
                parser.error(f"{args.out / scene.name / pipeline} exists: choose a new --out")
    print(f"CPU: {cpu_description()}")
    header = (
        "| scene | pipeline | keypoints/image | registered | 3D points | track length | reprojection (px) "
        "| inliers | seconds |"
    )
    print(header + "\n|---|---|---|---|---|---|---|---|---|", flush=True)
    for scene in args.scenes:
        summaries = {p: PIPELINES[p](scene / "images", args.out / scene.name / p) for p in args.pipelines}
        rows = [
            row(scene.name, LABELS[p], s, keypoints_per_image(args.out / scene.name / p / "database.db"))
            for p, s in summaries.items()
        ]
        if "colmap-sift" in summaries:
            for p in [p for p in summaries if p != "colmap-sift"]:
                ratio = summaries[p].points / max(summaries["colmap-sift"].points, 1)
                rows.append(f"| {scene.name} | 3D points of {LABELS[p]} / COLMAP SIFT | | | {ratio:.2f}x | | | | |")
        print("\n".join(rows), flush=True)
        if args.markdown:
            with open(args.markdown, "a") as f:
                f.write("\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
