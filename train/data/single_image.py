"""Single-image scenes: a photograph and random homographic warps of it, with keypoints detected
independently in each view and matched through the known warp.

Detecting in both views (instead of mapping the keypoint exactly) gives training pairs the position,
scale and orientation noise of a real detector, which is what test-time matching faces.

``python -m train scene photos PHOTOS --out SCENE`` writes the scenes of a photo folder as one PS
scene: a 3D point is a source keypoint, its patches are cut in the photo and in each warp where it has
a detected counterpart; the image id of every patch is the photo's index, so non-matching partners
are drawn within one photograph. Every ``--holdout-every``-th photo (sorted by path) is left out for
validation.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from cvmrdesc import files
from cvmrdesc.files import ImageReadError, check_output, read_image
from cvmrdesc.patches import SHAPE_ITERATIONS, PatchSampler, to_gray_float
from cvmrdesc.runtime import check_shape_iterations
from train.data.ps import PSScene, SceneInfo, save_scene, split_tracks, to_uint8, track_pairs
from train.geometry import local_similarity, project, random_homography

LOG = logging.getLogger(__name__)


@dataclass
class WarpedView:
    """A warp of a scene's source image and its keypoint correspondences.

    Attributes:
        image: (H, W) uint8 warped image (photometrically perturbed).
        homography: 3x3 float64, source pixel -> warped pixel.
        source_geometry: (M, 4) float32 x, y, size, angle of matched keypoints in the source image.
        warped_geometry: (M, 4) float32 the matching keypoints detected in ``image``.
    """

    image: np.ndarray
    homography: np.ndarray
    source_geometry: np.ndarray
    warped_geometry: np.ndarray


@dataclass
class Scene:
    """One photograph (uint8 grey) with its warped views."""

    name: str
    image: np.ndarray
    views: list[WarpedView]


def list_images(folder: str | Path) -> list[Path]:
    """Image files under ``folder`` (recursive), sorted for determinism.

    Raises:
        FileNotFoundError, NotADirectoryError: ``folder`` is missing or not a folder.
    """
    return files.list_images(folder, recursive=True)


def load_gray(path: str | Path, max_side: int) -> np.ndarray | None:
    """Read an image as uint8 grey, shrunk so its longer side is at most ``max_side``; None, with a
    warning naming the file, if it is unreadable or truncated (:func:`cvmrdesc.files.read_image`)."""
    try:
        image = read_image(path, cv2.IMREAD_GRAYSCALE)
    except ImageReadError as error:
        LOG.warning("skipping %s", error)
        return None
    scale = max_side / max(image.shape)
    if scale < 1:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return image


def photometric_noise(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """Random gamma, gain, bias, blur and sensor noise on a uint8 image."""
    x = (image.astype(np.float32) / 255.0) ** np.exp(rng.uniform(-0.3, 0.3))
    x = x * rng.uniform(0.7, 1.3) + rng.uniform(-0.1, 0.1)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.2))
    x = x + rng.normal(0, rng.uniform(0, 0.02), x.shape).astype(np.float32)
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)


def detect(detector: cv2.Feature2D, image: np.ndarray) -> np.ndarray:
    """(N, 4) float32 x, y, size, angle of the detector's keypoints."""
    keypoints = detector.detect(image, None)
    return np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in keypoints], np.float32).reshape(-1, 4)


def correspondences(
    source: np.ndarray,
    warped: np.ndarray,
    H: np.ndarray,
    max_distance: float = 3.0,
    max_scale_ratio: float = 1.5,
    max_angle: float = 30.0,
) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one keypoint correspondences under H: position within ``max_distance`` pixels, size
    within ``max_scale_ratio`` and orientation within ``max_angle`` degrees of what H predicts;
    closest first. Returns index arrays (i into source, j into warped)."""
    if len(source) == 0 or len(warped) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    mapped = project(H, source[:, :2].astype(np.float64))
    scale, rotation = local_similarity(H, source[:, :2].astype(np.float64))
    d = np.linalg.norm(mapped[:, None] - warped[None, :, :2], axis=2)
    i, j = np.nonzero(d < max_distance)
    ratio = warped[j, 2] / (source[i, 2] * scale[i])
    turn = (warped[j, 3] - source[i, 3] - rotation[i] + 180.0) % 360.0 - 180.0
    keep = (np.abs(np.log(ratio)) < np.log(max_scale_ratio)) & (np.abs(turn) < max_angle)
    i, j = i[keep], j[keep]
    order = np.argsort(d[i, j], kind="stable")
    used_i, used_j, pairs = set(), set(), []
    for a, b in zip(i[order], j[order]):
        if a not in used_i and b not in used_j:
            used_i.add(a)
            used_j.add(b)
            pairs.append((a, b))
    pairs = np.array(pairs, np.int64).reshape(-1, 2)
    return pairs[:, 0], pairs[:, 1]


def make_scene(
    name: str,
    image: np.ndarray,
    rng: np.random.Generator,
    num_views: int = 2,
    num_keypoints: int = 1000,
    min_pairs: int = 16,
    perspective: float = 0.15,
    max_tilt: float = 1.0,
) -> Scene | None:
    """Warp ``image`` ``num_views`` times and match independently detected SIFT keypoints.

    Views with fewer than ``min_pairs`` correspondences are dropped; None when none is left.
    ``perspective`` and ``max_tilt`` are passed to :func:`random_homography`.
    """
    detector = cv2.SIFT_create(num_keypoints)
    source = detect(detector, image)
    h, w = image.shape
    views = []
    for _ in range(num_views):
        H = random_homography(rng, w, h, perspective=perspective, max_tilt=max_tilt)
        warped_image = photometric_noise(
            rng, cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        )
        # Keypoints in the reflected border area have no true counterpart: keep the warp's valid region.
        valid = cv2.warpPerspective(np.ones_like(image), H, (w, h), flags=cv2.INTER_NEAREST)
        warped = detect(detector, warped_image)
        inside = (
            valid[
                np.clip(warped[:, 1].round().astype(int), 0, h - 1), np.clip(warped[:, 0].round().astype(int), 0, w - 1)
            ]
            > 0
        )
        warped = warped[inside]
        i, j = correspondences(source, warped, H)
        if len(i) >= min_pairs:
            views.append(WarpedView(warped_image, H, source[i], warped[j]))
    return Scene(name, image, views) if views else None


def holdout_split(photos: list[Path], every: int) -> tuple[list[Path], list[Path]]:
    """(training, held-out) photos: every ``every``-th one (sorted by path) is held out."""
    return [p for i, p in enumerate(photos) if i % every], photos[::every]


def scene_patches(
    scene: Scene,
    support: float,
    max_pairs: int,
    rng: np.random.Generator,
    max_anisotropy: float = 1.0,
    shape_iterations: int = SHAPE_ITERATIONS,
) -> tuple:
    """Patches of one scene: (K, 96, 96) uint8, (K, 5) float64 ``local_point x y size angle``, (M, 2) matches.

    A source keypoint matched in several warps is one point with a patch in each; at most ``max_pairs``
    correspondences are kept per warp (a random subset). ``max_anisotropy``, ``shape_iterations``: see
    :class:`cvmrdesc.patches.PatchSampler`.
    """
    picks = [
        rng.choice(len(v.source_geometry), min(max_pairs, len(v.source_geometry)), replace=False) for v in scene.views
    ]
    sources = np.concatenate([v.source_geometry[k] for v, k in zip(scene.views, picks)])
    unique, point_of = np.unique(sources, axis=0, return_inverse=True)

    def cut(image: np.ndarray, geometry: np.ndarray) -> np.ndarray:
        sampler = PatchSampler(
            to_gray_float(image), support, max_anisotropy=max_anisotropy, shape_iterations=shape_iterations
        )
        return to_uint8(sampler(geometry))

    patches = [cut(scene.image, unique)]
    rows = [np.c_[np.arange(len(unique)), unique]]
    offset = 0
    for view, pick in zip(scene.views, picks):
        geometry = view.warped_geometry[pick]
        patches.append(cut(view.image, geometry))
        rows.append(np.c_[point_of.ravel()[offset : offset + len(pick)], geometry])
        offset += len(pick)
    info = np.concatenate(rows).astype(np.float64)
    order = np.argsort(info[:, 0], kind="stable")
    pids = info[order, 0].astype(np.int64)
    matches = np.concatenate([track_pairs(t) for t in split_tracks(pids) if len(t) > 1])
    return np.concatenate(patches)[order], info[order], matches


def _scene_job(job: tuple) -> tuple | None:
    path, index, args = job
    cv2.setNumThreads(1)
    image = load_gray(path, args["max_side"])
    if image is None:
        return None
    rng = np.random.default_rng([args["seed"], index])
    scene = make_scene(
        Path(path).name, image, rng, args["views"], perspective=args["perspective"], max_tilt=args["max_tilt"]
    )
    if scene is None:
        return None
    return index, *scene_patches(
        scene, args["support"], args["max_pairs"], rng, args["max_anisotropy"], args["shape_iterations"]
    )


def collect_scenes(jobs: list[tuple], processes: int) -> tuple[PSScene, int]:
    """Run :func:`_scene_job` over ``jobs`` (in ``processes`` spawned workers when more than one) and join the
    scenes into one PS scene, point ids made unique over photos; also the number of usable scenes.

    Raises:
        RuntimeError: no photo gave a usable scene.
    """
    patches, infos, matches, count = [], [], [], 0
    # spawned workers: forking a process whose torch/onnxruntime thread pools are running can deadlock
    pool = get_context("spawn").Pool(processes) if processes > 1 else None
    results = pool.imap(_scene_job, jobs, chunksize=4) if pool else map(_scene_job, jobs)
    with pool or contextlib.nullcontext():
        for result in tqdm(results, total=len(jobs), desc="scenes", mininterval=10):
            if result is None:
                continue
            index, scene_patches_, info, scene_matches = result
            info[:, 0] += 1_000_000 * index  # point ids unique over photos
            patches.append(scene_patches_)
            infos.append(np.c_[info[:, :1], np.full(len(info), index), info[:, 1:]])
            matches.append(scene_matches + count)
            count += len(info)
    if not patches:
        raise RuntimeError("no photo gave a usable scene")
    return PSScene(np.concatenate(patches), np.concatenate(infos), np.concatenate(matches)), len(patches)


def build_scene(
    photos: str | Path,
    out: str | Path,
    support: float,
    views: int = 2,
    max_side: int = 640,
    max_pairs: int = 48,
    perspective: float = 0.3,
    holdout_every: int = 20,
    seed: int = 0,
    processes: int = 1,
    max_tilt: float = 1.0,
    max_anisotropy: float = 1.0,
    overwrite: bool = False,
    shape_iterations: int = SHAPE_ITERATIONS,
) -> SceneInfo:
    """Write the single-image scenes of the training photos under ``photos`` as one PS scene in ``out``.

    The scene is built in a fresh temporary folder beside ``out`` and moved into place when complete, so
    nothing of an earlier scene (a stale ``test_pairs.txt``) stays in it.

    Args:
        support: support factor of the patches, in units of ``kp.size``.
        views: warps per photo. max_side: photos are shrunk to this longer side first.
        max_pairs: correspondences kept per warp. perspective, max_tilt: see
            :func:`train.geometry.random_homography`.
        holdout_every: every n-th photo is held out (not written). seed: fixes warps and subsets.
        processes: worker processes. max_anisotropy: affine shape normalisation of the patches (see
            :class:`cvmrdesc.patches.PatchSampler`; 1 = none).
        overwrite: replace an existing ``out`` (a non-empty folder); refused otherwise.
        shape_iterations: Baumberg iterations of that shape estimate, recorded in ``scene.json`` (training
            refuses scenes cut at a count other than its own).

    Raises:
        OutputExistsError: ``out`` exists and ``overwrite`` is False, or is, or holds, ``photos`` (checked
            before any work).
        FileNotFoundError, NotADirectoryError: ``photos`` is missing, not a folder, or has no training photo.
        TypeError, ValueError: ``shape_iterations`` is no count from 1 to 10.
    """
    shape_iterations = check_shape_iterations(shape_iterations)
    check_output(out, [photos], overwrite)
    train_photos, _ = holdout_split(list_images(photos), holdout_every)
    if not train_photos:
        raise FileNotFoundError(f"no training photos under {photos}")
    args = {"max_side": max_side, "seed": seed, "views": views, "perspective": perspective, "support": support}
    args |= {"max_pairs": max_pairs, "max_tilt": max_tilt, "max_anisotropy": max_anisotropy}
    args["shape_iterations"] = shape_iterations
    try:
        scene, num_scenes = collect_scenes([(str(p), i, args) for i, p in enumerate(train_photos)], processes)
    except RuntimeError as error:
        raise RuntimeError(f"{error} under {photos}") from None
    stats = {"num_photos": len(train_photos), "num_scenes": num_scenes}
    stats |= {"num_points": int(len(np.unique(scene.info[:, 0]))), "num_patches": len(scene.info)}
    stats |= {"num_matches": len(scene.matches), "views": views, "max_pairs": max_pairs}
    stats |= {"perspective": perspective, "max_tilt": max_tilt, "seed": seed, "shape_iterations": shape_iterations}
    info = SceneInfo(
        "single-image",
        support,
        max_anisotropy,
        str(photos),
        holdout_every=holdout_every,
        max_side=max_side,
        stats=stats,
    )
    save_scene(out, scene, info, overwrite)
    return info


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``python -m train scene photos``'s own options (patch geometry, --seed and --overwrite come from
    :mod:`train.cli`)."""
    p.add_argument("photos", help="folder of photographs (searched recursively)")
    p.add_argument("--out", required=True, help="PS scene folder to write")
    p.add_argument("--views", type=int, default=2, help="warps per photo")
    p.add_argument("--max-side", type=int, default=640)
    p.add_argument("--max-pairs", type=int, default=48, help="correspondences kept per warp")
    p.add_argument("--perspective", type=float, default=0.3)
    p.add_argument("--max-tilt", type=float, default=1.0, help="largest foreshortening factor of a warp")
    p.add_argument("--holdout-every", type=int, default=20)
    p.add_argument("--processes", type=int, default=1)


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Build the scene of ``args``; a bad input or output is an argparse error before any work."""
    try:
        check_shape_iterations(args.shape_iterations, "--shape-iterations")
        check_output(args.out, [args.photos], args.overwrite)
        if not holdout_split(list_images(args.photos), args.holdout_every)[0]:
            raise FileNotFoundError(f"no training photos under {args.photos}")
    except (ValueError, OSError) as error:
        p.error(str(error))
    options = (args.views, args.max_side, args.max_pairs, args.perspective, args.holdout_every, args.seed)
    info = build_scene(
        args.photos,
        args.out,
        args.support,
        *options,
        args.processes,
        args.max_tilt,
        args.max_anisotropy,
        args.overwrite,
        args.shape_iterations,
    )
    print(json.dumps(info.to_dict(), indent=1))
