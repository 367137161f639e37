"""Multi-image PS scenes from structure from motion: ``python -m train scene sfm IMAGES --out SCENE``.

OpenCV SIFT keypoints per image, RootSIFT mutual nearest neighbours per image pair (exhaustive, or
sequential within ``--overlap`` images), COLMAP (pycolmap) geometric verification and incremental
mapping. Every 3D point seen in at least two registered images becomes a set of patches, one per
observation, cut by :class:`cvmrdesc.patches.PatchSampler` at the observation's own SIFT keypoint.

Scale and orientation: the paper's alternatives are s = f/d relative to a reference view, or the
observation's SIFT scale. This builder takes the SIFT keypoint (position, ``size``, ``angle``) that
COLMAP triangulated, so each patch is cut exactly as the runtime cuts it at test time, with the
detector's own position, scale and orientation noise in every matching pair.

The scene also records the viewpoint-angle range (angle at the 3D point between the two cameras of a
matching pair) and the scale range (log2 of the keypoint size ratio) in ``scene.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from scipy.spatial import cKDTree
from tqdm import tqdm

from cvmrdesc.files import ImageReadError, atomic_dir, check_output, list_images, read_image
from cvmrdesc.matching import mutual_nearest
from cvmrdesc.patches import PatchSampler, keypoint_geometry, to_gray_float
from cvmrdesc.sfm import adjust_robustly, image_pairs, map_images, pinhole_params, verify, write_database
from train.data.ps import PSScene, SceneInfo, save_scene, split_tracks, to_uint8, track_pairs
from train.features import rootsift

LOG = logging.getLogger(__name__)
TEST_PAIRS = 25_000


@dataclass
class SparseModel:
    """COLMAP's largest reconstruction and what it took.

    Attributes:
        reconstruction: the model with the most registered images (empty when nothing registered).
        num_putative_matches: mutual nearest neighbours over all image pairs.
        num_verified_pairs, num_inlier_matches: image pairs with a two-view geometry, and its inliers.
        matching_s, verification_s, mapping_s: seconds per stage.
    """

    reconstruction: pycolmap.Reconstruction
    num_putative_matches: int
    num_verified_pairs: int
    num_inlier_matches: int
    matching_s: float
    verification_s: float
    mapping_s: float


def sparse_reconstruction(
    image_dir: Path,
    names: list[str],
    keypoints: dict[str, list[cv2.KeyPoint]],
    descriptors: dict[str, np.ndarray],
    work: Path,
    pairs: list[tuple[str, str]],
    camera_model: str = "PINHOLE",
    seed: int = 0,
    camera_mode: pycolmap.CameraMode = pycolmap.CameraMode.SINGLE,
    intrinsics: np.ndarray | None = None,
    robust_loss_px: float | None = None,
) -> SparseModel:
    """COLMAP verification and incremental mapping on given keypoints and descriptors
    (:mod:`cvmrdesc.sfm`'s steps).

    One camera shared by all images (``camera_mode`` SINGLE; AUTO gives one per image size), of
    ``camera_model``; putative matches are mutual nearest neighbours under L2. The database and
    sparse models go into ``work``, which must be new or empty. COLMAP's points2D of image ``name``
    are ``keypoints[name]`` in order, so a track element's ``point2D_idx`` indexes that list.
    ``seed`` fixes COLMAP's RANSAC and mapper sampling. ``intrinsics``, a (3, 3) K in OpenCV's pixel
    convention (as the keypoints), makes the shared PINHOLE camera known: verification estimates
    essential matrices with it and mapping keeps it as it is. ``robust_loss_px`` adds a last bundle adjustment
    of the largest model under a Cauchy loss of that scale (:func:`cvmrdesc.sfm.adjust_robustly`, K kept when
    known), written to ``work/robust``; its seconds count as mapping.
    """
    if intrinsics is not None and (camera_model, camera_mode) != ("PINHOLE", pycolmap.CameraMode.SINGLE):
        raise ValueError(f"known intrinsics need one shared PINHOLE camera, got {camera_model} {camera_mode}")
    work.mkdir(parents=True, exist_ok=True)
    database_path = work / "database.db"
    start = time.perf_counter()
    matches = {(a, b): mutual_nearest(descriptors[a], descriptors[b]) for a, b in pairs}
    matching_s = time.perf_counter() - start
    points = {name: np.array([k.pt for k in keypoints[name]], np.float32) for name in names}
    params = None if intrinsics is None else pinhole_params(intrinsics)
    write_database(database_path, image_dir, points, matches, camera_model, camera_mode, params)
    start = time.perf_counter()
    num_verified_pairs, num_inliers = verify(database_path, pairs, seed)
    verification_s = time.perf_counter() - start
    start = time.perf_counter()
    (work / "sparse").mkdir(exist_ok=True)
    largest = map_images(
        database_path, image_dir, work / "sparse", "incremental", seed, refine_intrinsics=intrinsics is None
    )
    if robust_loss_px is not None and largest.num_points3D():
        adjust_robustly(largest, robust_loss_px, refine_intrinsics=intrinsics is None)
        (work / "robust").mkdir()
        largest.write(work / "robust")
    mapping_s = time.perf_counter() - start
    return SparseModel(
        largest,
        sum(len(m) for m in matches.values()),
        num_verified_pairs,
        num_inliers,
        matching_s,
        verification_s,
        mapping_s,
    )


def readable_images(folder: Path) -> tuple[list[str], dict[str, np.ndarray]]:
    """Sorted names and grey images of the whole, readable images in ``folder``; unreadable or truncated
    ones are skipped with a warning naming each (:func:`cvmrdesc.files.read_image`).

    Raises:
        FileNotFoundError, NotADirectoryError: ``folder`` is missing or not a folder.
    """
    names, images = [], {}
    for path in list_images(folder):
        try:
            image = read_image(path, cv2.IMREAD_GRAYSCALE)
        except ImageReadError as error:
            LOG.warning("skipping %s", error)
            continue
        names.append(path.name)
        images[path.name] = image
    return names, images


def _percentiles(values: np.ndarray) -> dict[str, float] | None:
    if len(values) == 0:
        return None
    p = np.percentile(values, [0, 5, 50, 95, 100])
    return dict(zip(("min", "p5", "median", "p95", "max"), (round(float(v), 3) for v in p)))


def labelled_test_pairs(matches: np.ndarray, info: np.ndarray, rng: np.random.Generator, count: int) -> np.ndarray:
    """(P, 3) ``i j label`` rows, shuffled: up to ``count`` matching pairs and as many non-matching ones.

    Half of the non-matching pairs are two random patches of different 3D points; the other half pair a
    patch with the nearest patch of another point in the same image (overlapping support regions, the
    confusions a matcher meets), so that FPR95 still separates good descriptors.
    """
    point_ids, image_ids, xy = info[:, 0].astype(np.int64), info[:, 1].astype(np.int64), info[:, 2:4]
    positives = matches[rng.choice(len(matches), min(count, len(matches)), replace=False)]
    neighbours = []
    for image in np.unique(image_ids):
        members = np.flatnonzero(image_ids == image)
        if len(members) < 2:
            continue
        _, nearest = cKDTree(xy[members]).query(xy[members], k=min(4, len(members)))
        for column in range(1, nearest.shape[1]):
            pair = np.c_[members, members[nearest[:, column]]]
            neighbours.append(pair[point_ids[pair[:, 0]] != point_ids[pair[:, 1]]])
    near = np.concatenate(neighbours) if neighbours else np.zeros((0, 2), np.int64)
    near = near[rng.permutation(len(near))[: len(positives) // 2]]
    random = np.empty((0, 2), np.int64)
    while len(random) < len(positives) - len(near):
        candidates = rng.integers(0, len(point_ids), size=(2 * len(positives), 2))
        keep = point_ids[candidates[:, 0]] != point_ids[candidates[:, 1]]
        random = np.concatenate([random, candidates[keep]])[: len(positives) - len(near)]
    negatives = np.concatenate([near, random])
    rows = np.concatenate(
        [np.c_[positives, np.ones(len(positives), np.int64)], np.c_[negatives, np.zeros(len(negatives), np.int64)]]
    )
    return rows[rng.permutation(len(rows))]


@dataclass
class Observations:
    """The patches of the kept 3D points, sorted by point, then image.

    Attributes:
        patches: (N, 96, 96) uint8. info: (N, 6) float64 PS ``info.txt`` rows.
        centres: (N, 3) float64 centre of the camera that saw each patch, in SfM world units.
    """

    patches: np.ndarray
    info: np.ndarray
    centres: np.ndarray


def check_outputs(image_dir: Path, out: str | Path, work_dir: str | Path | None, overwrite: bool) -> None:
    """Refuse, before any work, an ``out`` or ``work_dir`` that exists (without ``overwrite``), holds the
    images, or a ``work_dir`` inside ``out``."""
    check_output(out, [image_dir], overwrite)
    if work_dir is not None:
        check_output(work_dir, [image_dir, out], overwrite)
        if Path(out).resolve() in Path(work_dir).resolve().parents:
            raise ValueError(f"--work {work_dir} is inside --out {out}: choose a folder outside the scene")


def sift_features(names: list[str], images: dict[str, np.ndarray], num_keypoints: int) -> tuple[dict, dict]:
    """OpenCV SIFT keypoints and (N, 128) float32 RootSIFT descriptors of every image, by name."""
    sift = cv2.SIFT_create(num_keypoints)
    keypoints, descriptors = {}, {}
    for name in tqdm(names, desc="SIFT", mininterval=5):
        keypoints[name], raw = sift.detectAndCompute(images[name], None)
        descriptors[name] = rootsift(raw)
    return keypoints, descriptors


def kept_observations(
    rec: pycolmap.Reconstruction, rng: np.random.Generator, max_points: int, max_track: int
) -> dict[str, list[tuple[int, int]]]:
    """``(point3D_id, point2D_idx)`` of a random subset of at most ``max_points`` points seen twice or more
    and at most ``max_track`` observations each, grouped by image name so that each image is sampled once."""
    point_ids = sorted(pid for pid, p in rec.points3D.items() if p.track.length() >= 2)
    point_ids = (
        sorted(rng.choice(point_ids, min(max_points, len(point_ids)), replace=False).tolist()) if point_ids else []
    )
    by_image: dict[str, list[tuple[int, int]]] = {}
    for pid in point_ids:
        elements = [(rec.images[e.image_id].name, e.point2D_idx) for e in rec.points3D[pid].track.elements]
        for k in sorted(rng.choice(len(elements), min(max_track, len(elements)), replace=False)):
            name, idx = elements[k]
            by_image.setdefault(name, []).append((pid, idx))
    return by_image


def cut_observations(
    rec: pycolmap.Reconstruction,
    by_image: dict[str, list[tuple[int, int]]],
    names: list[str],
    images: dict[str, np.ndarray],
    keypoints: dict[str, list[cv2.KeyPoint]],
    support: float,
    max_anisotropy: float,
) -> Observations:
    """Cut a patch at each kept observation's own SIFT keypoint (``by_image`` not empty), sorted by point,
    then image."""
    index_of = {name: i for i, name in enumerate(names)}
    patches, info, centres = [], [], []
    for name in tqdm(sorted(by_image), desc="patches", mininterval=5):
        observations = by_image[name]
        kps = [keypoints[name][idx] for _, idx in observations]
        cut = PatchSampler(to_gray_float(images[name]), support, max_anisotropy=max_anisotropy)(keypoint_geometry(kps))
        patches.append(to_uint8(cut))
        centres += [rec.find_image_with_name(name).projection_center()] * len(kps)
        info += [(pid, index_of[name], k.pt[0], k.pt[1], k.size, k.angle) for (pid, _), k in zip(observations, kps)]
    info_array = np.array(info, np.float64)
    order = np.lexsort((info_array[:, 1], info_array[:, 0]))  # by point, then image
    return Observations(np.concatenate(patches)[order], info_array[order], np.array(centres)[order])


def observation_matches(info: np.ndarray) -> np.ndarray:
    """(M, 2) matching pairs: every two patches of one 3D point in two different images."""
    matches = np.concatenate([track_pairs(t) for t in split_tracks(info[:, 0].astype(np.int64))])
    # a merged track can hold two keypoints of one image (SIFT repeats a keypoint per dominant orientation)
    return matches[info[matches[:, 0], 1] != info[matches[:, 1], 1]]


def pair_statistics(rec: pycolmap.Reconstruction, observed: Observations, matches: np.ndarray) -> dict:
    """Percentiles of the viewpoint angle (degrees, at the 3D point between the two cameras) and of the
    |log2| keypoint size ratio over the matching pairs."""
    pids = observed.info[:, 0].astype(np.int64)
    xyz = np.array([rec.points3D[int(p)].xyz for p in pids[matches[:, 0]]])
    rays_a, rays_b = observed.centres[matches[:, 0]] - xyz, observed.centres[matches[:, 1]] - xyz
    cosine = (rays_a * rays_b).sum(1) / (np.linalg.norm(rays_a, axis=1) * np.linalg.norm(rays_b, axis=1))
    viewpoint = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
    log_scale = np.abs(np.log2(observed.info[matches[:, 1], 4] / observed.info[matches[:, 0], 4]))
    return {"viewpoint_angle_deg": _percentiles(viewpoint), "log2_scale_ratio": _percentiles(log_scale)}


def scene_stats(names: list[str], model: SparseModel, scene: PSScene, options: dict) -> dict:
    """The counts of ``scene.json`` (images, registered, points, patches, pairs), the build ``options`` and
    what COLMAP did."""
    return {
        "num_images": len(names),
        "num_registered": model.reconstruction.num_reg_images(),
        "num_points": len(np.unique(scene.info[:, 0])),
        "num_patches": len(scene.patches),
        "num_matches": len(scene.matches),
        "num_test_pairs": len(scene.test_pairs),
        **options,
        "sfm": {
            "putative_matches": model.num_putative_matches,
            "verified_pairs": model.num_verified_pairs,
            "inlier_matches": model.num_inlier_matches,
            "seconds": round(model.matching_s + model.verification_s + model.mapping_s, 1),
        },
    }


def build_scene(
    image_dir: str | Path,
    out: str | Path,
    support: float,
    num_keypoints: int = 4000,
    overlap: int | None = None,
    max_points: int = 20_000,
    max_track: int = 6,
    seed: int = 0,
    work_dir: str | Path | None = None,
    max_anisotropy: float = 1.0,
    overwrite: bool = False,
) -> SceneInfo:
    """Build a PS scene in ``out`` from the images in ``image_dir`` and return its ``scene.json``.

    The scene is built in a fresh temporary folder beside ``out`` and moved into place when complete, so
    nothing of an earlier scene stays in it; so is ``work_dir`` (COLMAP's database and models), when given.

    Args:
        support: support factor of the patches, in units of ``kp.size`` (training must use the same).
        num_keypoints: SIFT keypoints per image.
        overlap: sequential matching window, or None for exhaustive matching.
        max_points: keep at most this many 3D points (a random subset).
        max_track: keep at most this many observations per point (a random subset), which bounds the
            matching pairs per point at ``max_track * (max_track - 1) / 2``.
        seed: fixes COLMAP, the point subset and the test pairs.
        max_anisotropy: affine shape normalisation of the patches (see :class:`cvmrdesc.patches.PatchSampler`).
        overwrite: replace an existing ``out`` (a non-empty folder) and ``work_dir``; refused otherwise.

    Raises:
        OutputExistsError: ``out`` or ``work_dir`` exists and ``overwrite`` is False, or is, or holds, the
            images (checked before any work).
        FileNotFoundError, NotADirectoryError: ``image_dir`` is missing, not a folder, or has fewer than two
            readable images.
    """
    image_dir = Path(image_dir)
    check_outputs(image_dir, out, work_dir, overwrite)
    names, images = readable_images(image_dir)
    if len(names) < 2:
        raise FileNotFoundError(f"need at least two readable images in {image_dir}")
    rng = np.random.default_rng(seed)
    keypoints, descriptors = sift_features(names, images, num_keypoints)
    pairs = image_pairs(names, "exhaustive" if overlap is None else f"sequential:{overlap}")
    with tempfile.TemporaryDirectory() if work_dir is None else atomic_dir(work_dir, overwrite) as root:
        # photo collections mix portrait and landscape frames: one camera per image size
        model = sparse_reconstruction(
            image_dir, names, keypoints, descriptors, Path(root), pairs, "SIMPLE_RADIAL", seed, pycolmap.CameraMode.AUTO
        )
    rec = model.reconstruction
    by_image = kept_observations(rec, rng, max_points, max_track)
    if not by_image:
        raise RuntimeError(f"SfM gave no 3D point seen in two images for {image_dir}")
    observed = cut_observations(rec, by_image, names, images, keypoints, support, max_anisotropy)
    matches = observation_matches(observed.info)
    test_pairs = labelled_test_pairs(matches, observed.info, rng, TEST_PAIRS)
    scene = PSScene(observed.patches, observed.info, matches, test_pairs)
    options = {"num_keypoints": num_keypoints, "matching": "exhaustive" if overlap is None else f"sequential {overlap}"}
    options |= {"max_points": max_points, "max_track": max_track, "seed": seed}
    info = SceneInfo(
        "multi-view", support, max_anisotropy, str(image_dir), names, stats=scene_stats(names, model, scene, options)
    )
    info.stats |= pair_statistics(rec, observed, matches)
    save_scene(out, scene, info, overwrite)
    return info


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``python -m train scene sfm``'s own options (the patch geometry, --seed and --overwrite come from
    :mod:`train.cli`)."""
    p.add_argument("images", help="image folder (or a scene folder with images/)")
    p.add_argument("--out", required=True, help="PS scene folder to write")
    p.add_argument("--keypoints", type=int, default=4000)
    p.add_argument("--overlap", type=int, help="sequential matching window (default: exhaustive)")
    p.add_argument("--max-points", type=int, default=20_000)
    p.add_argument("--max-track", type=int, default=6)
    p.add_argument("--work", help="keep COLMAP's database and models here, built afresh (default: a temporary folder)")


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Build the scene of ``args``; a bad input or output is an argparse error before any work."""
    folder = Path(args.images)
    folder = folder / "images" if (folder / "images").is_dir() else folder
    try:
        list_images(folder)
        check_outputs(folder, args.out, args.work, args.overwrite)
    except (ValueError, OSError) as error:
        p.error(str(error))
    options = (args.keypoints, args.overlap, args.max_points, args.max_track, args.seed, args.work)
    try:
        info = build_scene(folder, args.out, args.support, *options, args.max_anisotropy, args.overwrite)
    except FileNotFoundError as error:  # fewer than two readable images
        p.error(str(error))
    print(json.dumps({k: v for k, v in info.to_dict().items() if k != "images"}, indent=1))
