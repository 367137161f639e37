"""3D reconstruction with a descriptor on the Strecha scenes, as in Mitra et al.'s evaluation:

python -m train evaluate reconstruct SCENE_DIR [SCENE_DIR...] --descriptors sift rootsift mrdesc
    [--keypoints 4000] [--known-intrinsics] [--robust-loss PX] [--seeds 0 1 2 3] [--model FILE] [--refiner FILE]
    [--weights-dir DIR] [--out OUTDIR] [--overwrite]

Per image: OpenCV SIFT keypoints, the descriptor under test; per image pair (exhaustive): mutual nearest
neighbours under L2; then COLMAP (pycolmap) geometric verification and incremental mapping with one shared
PINHOLE camera, initialised without any ground truth and refined by bundle adjustment. PINHOLE because the
Strecha images are already undistorted (their ground-truth distortion is zero), so a radial term would only
soak up noise. The report has the paper's table (3D points, mean reprojection error, observations, mean track
length, inlier matches) plus images registered and the camera errors against the ground truth after a
similarity alignment of the camera centres, and the relative rotation error of every pair of cameras, which
needs no alignment. The principal point stays at the image centre (COLMAP's default: refining it is
ill-posed); on fountain-P11 the true one is 8 px away, which alone costs about 0.3 degrees of rotation, so
rotation errors of that size are the camera model's, not the descriptor's. ``--known-intrinsics`` takes
that out: the shared camera gets the ground truth's K (the scene's ``*.camera`` files, read in OpenCV's pixel
convention, as the keypoints), verification estimates essential matrices and bundle adjustment keeps K fixed,
so that the camera errors measure the matches alone. ``--seeds`` maps every description again with other seeds of
COLMAP's RANSAC and mapper sampling and adds a table of each descriptor's mean and range over them: the camera
errors move by up to a tenth of a degree from seed to seed (Herz-Jesus-P8's aligned rotation error spans 0.39 to
0.48 degrees with SIFT over seeds 0-3), as much as the descriptors differ. ``--robust-loss PX`` ends each
mapping with one more bundle adjustment under a Cauchy loss of PX pixels, where COLMAP's ends in least squares.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from cvmrdesc.files import atomic_dir, check_output, list_images, read_image
from cvmrdesc.runtime import check_real
from train.data.sfm import SparseModel, sparse_reconstruction
from train.evaluate.descriptors import PATCH_OPTIONS, REGISTRY, Describe, describer_options, make_available


@dataclass
class StrechaCamera:
    """Ground truth of one image in Strecha's format.

    K: (3, 3) float64 intrinsics in pixels. distortion: (3,) float64 radial/tangential terms (zero for the
    undistorted images). R: (3, 3) float64 camera-to-world rotation (its columns are the camera axes in world
    coordinates). C: (3,) float64 camera centre in world units. A world point X projects to K R^T (X - C).
    """

    K: np.ndarray
    distortion: np.ndarray
    R: np.ndarray
    C: np.ndarray
    width: int
    height: int

    @property
    def cam_from_world(self) -> np.ndarray:
        """(3, 3) world-to-camera rotation, COLMAP's convention."""
        return self.R.T


def read_strecha_camera(path: str | Path) -> StrechaCamera:
    """Parse a ``*.camera`` file: K (3 lines), distortion (1 line), R (3 lines), C (1 line), width height."""
    rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
    if len(rows) < 9:
        raise ValueError(f"{path}: expected 9 lines (K, distortion, R, C, size), found {len(rows)}")
    try:
        values = [[float(v) for v in row] for row in rows]
    except ValueError as error:
        raise ValueError(f"{path}: not a Strecha camera file ({error})") from None
    return StrechaCamera(
        K=np.array(values[0:3]),
        distortion=np.array(values[3]),
        R=np.array(values[4:7]),
        C=np.array(values[7]),
        width=int(values[8][0]),
        height=int(values[8][1]),
    )


def similarity_alignment(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama 1991) with ``dst ~ scale * R @ src + t``.

    src, dst: (N, 3) float point sets, N >= 3 and not collinear. Returns the scale (float), R (3, 3) a proper
    rotation and t (3,) in the units of ``dst``.
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"need two (N, 3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_src, dst - mu_dst
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))  # a reflection would fit better but is no camera move
    R = U @ D @ Vt
    scale = float(np.trace(np.diag(S) @ D) / (a**2).sum(axis=1).mean())
    return scale, R, mu_dst - scale * R @ mu_src


def rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle in degrees of the rotation R1 R2^T; R1, R2: (..., 3, 3) float. Returns shape (...) float64."""
    M = np.asarray(R1, np.float64) @ np.swapaxes(np.asarray(R2, np.float64), -1, -2)
    # atan2 of sine and cosine stays accurate near 0 and 180 degrees, where arccos of the trace loses digits
    sine = np.linalg.norm(
        np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]]), axis=0
    )
    return np.degrees(np.arctan2(sine / 2, (np.trace(M, axis1=-2, axis2=-1) - 1) / 2))


def reconstruction_statistics(reconstruction: pycolmap.Reconstruction) -> dict[str, float | int | None]:
    """The paper's table from a reconstruction: 3D points, mean reprojection error, observations, track length.

    The reprojection error (pixels) is recomputed from the geometry and averaged over all observations, so it
    does not depend on the per-point errors COLMAP caches during bundle adjustment (COLMAP's own figure
    averages per-point means instead). The two means are None for a reconstruction without points.
    """
    errors = []
    for image in reconstruction.images.values():
        observed = image.get_observation_points2D() if image.has_pose else []
        if len(observed) == 0:
            continue
        xy = np.array([p.xy for p in observed])
        world = np.array([reconstruction.points3D[p.point3D_id].xyz for p in observed])
        pose = image.cam_from_world().matrix()
        projected = image.camera.img_from_cam(world @ pose[:, :3].T + pose[:, 3], check_cheirality=False)
        errors.append(np.linalg.norm(projected - xy, axis=1))
    track_lengths = np.array([point.track.length() for point in reconstruction.points3D.values()], np.int64)
    return {
        "num_points": len(track_lengths),
        "mean_reprojection_error_px": float(np.concatenate(errors).mean()) if errors else None,
        "num_observations": int(track_lengths.sum()),
        "mean_track_length": float(track_lengths.mean()) if len(track_lengths) else None,
    }


def pose_errors(
    reconstruction: pycolmap.Reconstruction, ground_truth: dict[str, StrechaCamera]
) -> dict[str, float | None]:
    """Camera errors of the registered images that have ground truth (matched by image name).

    The estimated centres are mapped onto the true ones by :func:`similarity_alignment`; the rotation error
    (degrees) compares the aligned world-to-camera rotations and the position error is the distance of the
    aligned centre to the true one, in ground-truth units. The relative rotation error (degrees) compares
    the rotation between the two cameras of every pair of these images, so it needs no alignment, and a
    bias that turns every camera alike in its own frame (the fixed principal point's) moves it the less, the
    less the cameras turn between views. All six values are None with fewer than 3 such images, where the
    alignment is undetermined.
    """
    registered = sorted(
        (image.name, image) for image in reconstruction.images.values() if image.has_pose and image.name in ground_truth
    )
    keys = (
        "rotation_error_mean_deg",
        "rotation_error_median_deg",
        "position_error_mean",
        "position_error_median",
        "relative_rotation_error_mean_deg",
        "relative_rotation_error_median_deg",
    )
    if len(registered) < 3:
        return dict.fromkeys(keys)
    estimated_centres = np.array([image.projection_center() for _, image in registered])
    true_centres = np.array([ground_truth[name].C for name, _ in registered])
    scale, R, t = similarity_alignment(estimated_centres, true_centres)
    position = np.linalg.norm(scale * estimated_centres @ R.T + t - true_centres, axis=1)
    # x_cam = R_est x_est = R_est R^T (x_gt - t) / scale: the estimated rotation in ground-truth coordinates
    estimated = np.array([image.cam_from_world().rotation.matrix() for _, image in registered])
    true = np.array([ground_truth[name].cam_from_world for name, _ in registered])
    rotation = rotation_error_deg(estimated @ R.T, true)
    i, j = np.triu_indices(len(registered), 1)
    relative = rotation_error_deg(
        estimated[i] @ estimated[j].transpose(0, 2, 1), true[i] @ true[j].transpose(0, 2, 1)
    )  # camera j's frame to camera i's
    values = (rotation.mean(), np.median(rotation), position.mean(), np.median(position))
    values += (relative.mean(), np.median(relative))
    return {key: float(value) for key, value in zip(keys, values)}


@dataclass
class ReconstructionReport:
    """Every number of one (scene, descriptor) run; None where no reconstruction (or ground truth) allowed it."""

    scene: str
    descriptor: str
    seed: int
    num_images: int
    num_registered: int
    num_points: int
    mean_reprojection_error_px: float | None
    num_observations: int
    mean_track_length: float | None
    num_putative_matches: int
    num_verified_pairs: int
    num_inlier_matches: int
    rotation_error_mean_deg: float | None
    rotation_error_median_deg: float | None
    position_error_mean: float | None
    position_error_median: float | None
    relative_rotation_error_mean_deg: float | None
    relative_rotation_error_median_deg: float | None
    time_detection_s: float
    time_description_s: float
    time_matching_s: float
    time_verification_s: float
    time_mapping_s: float


def scene_images(scene_dir: str | Path) -> tuple[Path, list[str]]:
    """The image folder of a scene (``images/`` if present, else the scene folder) and its sorted file names.

    Raises:
        FileNotFoundError, NotADirectoryError: no such folder, or fewer than two images in it.
    """
    scene_dir = Path(scene_dir)
    folder = scene_dir / "images" if (scene_dir / "images").is_dir() else scene_dir
    names = [p.name for p in list_images(folder)]
    if len(names) < 2:
        raise FileNotFoundError(f"need at least two images in {folder}")
    return folder, names


def read_scene(scene_dir: str | Path) -> tuple[Path, list[str], dict[str, np.ndarray], dict[str, StrechaCamera]]:
    """Image folder, sorted image names, grey images and ground-truth cameras of a scene, all read at once.

    Raises:
        FileNotFoundError, NotADirectoryError: see :func:`scene_images`.
        ImageReadError: an image is unreadable or truncated (names it).
        ValueError: a ``*.camera`` file is malformed (names it).
    """
    image_dir, names = scene_images(scene_dir)
    images = {name: read_image(image_dir / name, cv2.IMREAD_GRAYSCALE) for name in names}
    ground_truth = {
        name: read_strecha_camera(path)
        for name in names
        if (path := Path(scene_dir) / "cameras" / f"{name}.camera").is_file()
    }
    return image_dir, names, images, ground_truth


def shared_intrinsics(
    scene_dir: str | Path, images: dict[str, np.ndarray], ground_truth: dict[str, StrechaCamera]
) -> np.ndarray:
    """The (3, 3) K that every image of a scene shares, from its ground-truth cameras, for a PINHOLE camera.

    Args:
        scene_dir: the scene folder (its ``cameras/`` are named in errors).
        images: grey (H, W) images by name, in the scene's order.
        ground_truth: the cameras of :func:`read_scene`, by image name.

    Raises:
        ValueError: an image has no ``*.camera`` file, or one whose size is not the image's, whose distortion or
            skew is not zero (PINHOLE has neither), or whose K is not the first image's; names the file.
    """
    cameras = Path(scene_dir) / "cameras"
    names = list(images)
    for name in names:
        path = cameras / f"{name}.camera"
        if name not in ground_truth:
            raise ValueError(f"known intrinsics need a camera for every image: no {path}")
        camera, (height, width) = ground_truth[name], images[name].shape
        if (camera.width, camera.height) != (width, height):
            raise ValueError(f"{path} is for {camera.width} x {camera.height} px, the image is {width} x {height}")
        if camera.distortion.any() or camera.K[0, 1] != 0:
            raise ValueError(f"{path}: known intrinsics need zero distortion and skew (a PINHOLE camera)")
        if not np.allclose(camera.K, ground_truth[names[0]].K, rtol=1e-9, atol=0):
            raise ValueError(f"known intrinsics need one shared camera: the K of {path} is not {names[0]}'s")
    return ground_truth[names[0]].K


def describe_scene(
    images: dict[str, np.ndarray], names: list[str], describe: Describe, num_keypoints: int
) -> tuple[dict, dict, float, float]:
    """OpenCV SIFT keypoints and ``describe``'s descriptors of every image by name, and the seconds spent
    detecting and describing."""
    detector = cv2.SIFT_create(num_keypoints)
    keypoints, descriptors, detect_s, describe_s = {}, {}, 0.0, 0.0
    for name in names:
        start = time.perf_counter()
        keypoints[name] = detector.detect(images[name], None)
        middle = time.perf_counter()
        descriptors[name] = describe(images[name], keypoints[name])
        detect_s, describe_s = detect_s + middle - start, describe_s + time.perf_counter() - middle
    return keypoints, descriptors, detect_s, describe_s


def reconstruct(
    scene_dir: str | Path,
    descriptor: str,
    describe: Describe,
    num_keypoints: int = 4000,
    work_dir: str | Path | None = None,
    seeds: Sequence[int] = (0,),
    known_intrinsics: bool = False,
    robust_loss_px: float | None = None,
) -> list[ReconstructionReport]:
    """Reconstruct one scene with ``describe`` on OpenCV SIFT keypoints, once per seed, and measure each run.

    ``describe(image, keypoints)`` gets a grey uint8 image (H, W) and returns an (N, D) float32 array, row i
    for keypoint i; every seed maps the same descriptors. Ground-truth cameras are read from
    ``scene_dir/cameras/NAME.camera`` where present. COLMAP's database and sparse model of each seed go into
    ``work_dir/descriptor/seed-S`` (a temporary folder if None), which must be new or empty. A seed fixes
    COLMAP's RANSAC and mapper sampling. ``known_intrinsics`` gives the shared camera the ground truth's K
    (:func:`shared_intrinsics`), kept fixed, so that the camera errors measure the matches rather than the
    self-calibration (the fixed principal point's bias above). ``robust_loss_px`` ends each mapping with a
    bundle adjustment under a Cauchy loss of that scale in pixels (:func:`train.data.sfm.sparse_reconstruction`).

    Returns:
        One report per seed, in the order of ``seeds`` (the detection and description times are the one
        description's).
    """
    image_dir, names, images, ground_truth = read_scene(scene_dir)
    intrinsics = shared_intrinsics(scene_dir, images, ground_truth) if known_intrinsics else None
    keypoints, descriptors, detect_s, describe_s = describe_scene(images, names, describe, num_keypoints)
    pairs, reports = list(combinations(names, 2)), []
    with tempfile.TemporaryDirectory() if work_dir is None else contextlib.nullcontext(work_dir) as root:
        for seed in seeds:
            work = Path(root) / descriptor / f"seed-{seed}"
            model = sparse_reconstruction(
                image_dir,
                names,
                keypoints,
                descriptors,
                work,
                pairs,
                "PINHOLE",
                seed,
                intrinsics=intrinsics,
                robust_loss_px=robust_loss_px,
            )
            reports.append(measure(scene_dir, descriptor, seed, len(names), model, ground_truth, detect_s, describe_s))
    return reports


def measure(
    scene_dir: str | Path,
    descriptor: str,
    seed: int,
    num_images: int,
    model: SparseModel,
    ground_truth: dict[str, StrechaCamera],
    detect_s: float,
    describe_s: float,
) -> ReconstructionReport:
    """The report of one run: ``model``'s largest reconstruction against the ground truth, its matching and
    verification counts, and the stage times."""
    largest = model.reconstruction
    return ReconstructionReport(
        scene=Path(scene_dir).name,
        descriptor=descriptor,
        seed=seed,
        num_images=num_images,
        num_registered=largest.num_reg_images(),
        **reconstruction_statistics(largest),
        **pose_errors(largest, ground_truth),
        num_putative_matches=model.num_putative_matches,
        num_verified_pairs=model.num_verified_pairs,
        num_inlier_matches=model.num_inlier_matches,
        time_detection_s=detect_s,
        time_description_s=describe_s,
        time_matching_s=model.matching_s,
        time_verification_s=model.verification_s,
        time_mapping_s=model.mapping_s,
    )


ROWS = (
    ("images registered", lambda r: f"{r.num_registered}/{r.num_images}"),
    ("3D points", lambda r: f"{r.num_points}"),
    ("mean reprojection error (px)", lambda r: _number(r.mean_reprojection_error_px, 3)),
    ("observations", lambda r: f"{r.num_observations}"),
    ("mean track length", lambda r: _number(r.mean_track_length, 2)),
    ("putative matches", lambda r: f"{r.num_putative_matches}"),
    ("inlier matches", lambda r: f"{r.num_inlier_matches} ({r.num_verified_pairs} pairs)"),
    ("rotation error mean / median (deg)", lambda r: _pair(r.rotation_error_mean_deg, r.rotation_error_median_deg)),
    ("position error mean / median", lambda r: _pair(r.position_error_mean, r.position_error_median)),
    (
        "relative rotation error mean / median (deg)",
        lambda r: _pair(r.relative_rotation_error_mean_deg, r.relative_rotation_error_median_deg),
    ),
    ("time detect / describe (s)", lambda r: f"{r.time_detection_s:.1f} / {r.time_description_s:.1f}"),
    ("time match (s)", lambda r: f"{r.time_matching_s:.1f}"),
    ("time verify / map (s)", lambda r: f"{r.time_verification_s:.1f} / {r.time_mapping_s:.1f}"),
)


def _number(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _pair(mean: float | None, median: float | None) -> str:
    return f"{_number(mean, 3)} / {_number(median, 3)}"


def markdown_table(reports: list[ReconstructionReport]) -> str:
    """One markdown table for one scene: a row per metric, a column per run (descriptor, and seed where the
    runs have several)."""
    seeded = len({r.seed for r in reports}) > 1
    names = [f"{r.descriptor}, seed {r.seed}" if seeded else r.descriptor for r in reports]
    lines = [f"| metric | {' | '.join(names)} |", f"|---|{'---|' * len(reports)}"]
    lines += [f"| {label} | {' | '.join(cell(r) for r in reports)} |" for label, cell in ROWS]
    return "\n".join(lines)


SPREAD_COLUMNS = (
    ("3D points", "num_points", 0),
    ("inlier matches", "num_inlier_matches", 0),
    ("rotation error mean (deg)", "rotation_error_mean_deg", 3),
    ("relative rotation error mean (deg)", "relative_rotation_error_mean_deg", 3),
)


def _spread(values: list[float | None], digits: int) -> str:
    """``mean (least-largest)`` of one figure over a descriptor's seeds; "-" where a run had none."""
    if any(v is None for v in values):
        return "-"
    return f"{np.mean(values):,.{digits}f} ({min(values):,.{digits}f}-{max(values):,.{digits}f})"


def spread_table(reports: list[ReconstructionReport]) -> str:
    """One markdown table for one scene run with several seeds: a row per descriptor, each figure's mean over
    the seeds with its least and largest value, and the fewest images registered."""
    descriptors = list(dict.fromkeys(r.descriptor for r in reports))
    lines = [
        f"| descriptor | seeds | images registered (fewest) | {' | '.join(label for label, _, _ in SPREAD_COLUMNS)} |",
        f"|---|---|---|{'---|' * len(SPREAD_COLUMNS)}",
    ]
    for name in descriptors:
        runs = [r for r in reports if r.descriptor == name]
        cells = [_spread([getattr(r, key) for r in runs], digits) for _, key, digits in SPREAD_COLUMNS]
        registered = f"{min(r.num_registered for r in runs)}/{runs[0].num_images}"
        lines.append(f"| {name} | {len(runs)} | {registered} | {' | '.join(cells)} |")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Own options (--model, --refiner, --support, --max-anisotropy, --shape-iterations, --weights-dir and
    --overwrite come from :mod:`train.cli`)."""
    p.add_argument("scenes", nargs="+", help="Strecha-layout scene folders (images/*.jpg, cameras/*.camera)")
    p.add_argument("--descriptors", nargs="+", default=["sift", "rootsift", "mrdesc"], choices=sorted(REGISTRY))
    p.add_argument("--keypoints", type=int, default=4000)
    p.add_argument("--out", default="runs/reconstruct", help="new folder for reconstruct.json and work/ (COLMAP files)")
    p.add_argument(
        "--known-intrinsics",
        action="store_true",
        help="give the shared camera the ground truth's K and keep it fixed (default: self-calibrated)",
    )
    p.add_argument(
        "--robust-loss",
        type=float,
        metavar="PX",
        help="end each mapping with a bundle adjustment under a Cauchy loss of this scale in pixels (default: none)",
    )
    p.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=[0],
        help="map each description once per seed of COLMAP's sampling, and tabulate the spread (default: 0)",
    )


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Reconstruct every scene with every descriptor; ``OUT`` (its COLMAP work folders too) is built afresh
    and moved into place at the end."""
    if min(args.seeds) < 0 or len(set(args.seeds)) < len(args.seeds):
        p.error(f"--seeds must be distinct and non-negative, got {args.seeds}")
    try:  # every option, image and camera, and the output, checked before any description
        if args.robust_loss is not None:
            check_real("--robust-loss", args.robust_loss, "> 0", lambda v: v > 0)
        for scene in args.scenes:
            _, _, images, ground_truth = read_scene(scene)
            if args.known_intrinsics:
                shared_intrinsics(scene, images, ground_truth)
        check_output(args.out, args.scenes, args.overwrite)
    except (ValueError, OSError) as error:
        p.error(str(error))
    try:
        describers = make_available(args.descriptors, weights_dir=args.weights_dir, **describer_options(args))
    except ValueError as error:
        p.error(str(error))
    results = []
    with atomic_dir(args.out, args.overwrite) as out:
        for scene in args.scenes:
            work = out / "work" / Path(scene).name
            reports = [
                report
                for name, d in describers.items()
                for report in reconstruct(
                    scene, name, d, args.keypoints, work, args.seeds, args.known_intrinsics, args.robust_loss
                )
            ]
            camera = ", ground-truth intrinsics" if args.known_intrinsics else ""
            camera += f", Cauchy loss of {args.robust_loss} px last" if args.robust_loss else ""
            print(f"\n### {Path(scene).name} ({args.keypoints} SIFT keypoints{camera})\n\n{markdown_table(reports)}")
            if len(args.seeds) > 1:
                print(f"\nOver seeds {', '.join(map(str, args.seeds))}:\n\n{spread_table(reports)}")
            results += [dataclasses.asdict(r) for r in reports]
        settings = {
            key: getattr(args, key)
            for key in ("model", "refiner", "known_intrinsics", "robust_loss", "seeds", *PATCH_OPTIONS)
        }
        report = {"scenes": args.scenes, "keypoints": args.keypoints, "settings": settings, "results": results}
        (out / "reconstruct.json").write_text(json.dumps(report, indent=1))
