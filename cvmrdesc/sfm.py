"""Reconstruction from photo collections: extract, match and map with COLMAP (pycolmap).

Each step is a function on files, as in hloc, so any step can be rerun, resumed or swapped:

- :func:`extract`: SIFT keypoints with MRDesc descriptors for every image, into an hloc features file;
- :func:`match`: mutual nearest neighbours (optionally with the ratio test) over image pairs into an
  hloc matches file;
- :func:`reconstruct`: both, then a COLMAP database, COLMAP's geometric verification and incremental
  or global mapping; the largest model goes to ``out_dir/sparse/0``.

The work of the first two runs on an engine (:mod:`cvmrdesc.distributed`): in this process, or on
Ray for collections beyond one machine; both give the same files. Needs the extra ``cvmrdesc[sfm]``.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from cvmrdesc.extractor import MRDescExtractor
from cvmrdesc.features_io import (
    Features,
    ResumableH5,
    keypoint_counts,
    match_arrays,
    names_to_pair,
    read_config,
    read_features,
    read_matches,
    read_stamps,
)
from cvmrdesc.files import ImageReadError, atomic_dir, check_output, list_images, read_image
from cvmrdesc.matching import mutual_nearest
from cvmrdesc.runtime import MODEL_SUFFIXES, PRECISIONS, check_integer, check_real, check_variant
from cvmrdesc.sfm_defaults import DEFAULT_CONF

LOG = logging.getLogger("cvmrdesc.sfm")
# COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV at (0, 0): COLMAP = OpenCV + this
COLMAP_PIXEL_OFFSET = 0.5


def pinhole_params(K: np.ndarray) -> str:
    """An OpenCV camera matrix ((3, 3), no skew) as a PINHOLE camera's ``camera_params``: "fx,fy,cx,cy" in
    COLMAP's pixel convention, each number written exactly.

    Raises:
        ValueError: ``K`` is not (3, 3) or has skew, which PINHOLE cannot hold.
    """
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or K[0, 1] != 0:
        raise ValueError(f"K must be a (3, 3) camera matrix without skew, got {K.tolist()}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
    return ",".join(repr(float(value)) for value in (fx, fy, cx, cy))


def colmap_sift_options(num_keypoints: int, contrast_threshold: float) -> pycolmap.FeatureExtractionOptions:
    """COLMAP's SIFT extraction options with ``num_keypoints`` as ``max_num_features`` and ``contrast_threshold``
    in OpenCV's convention (COLMAP's peak threshold is it divided by the 3 layers per octave: 0.02 -> 0.00667)."""
    options = pycolmap.FeatureExtractionOptions()
    options.sift.max_num_features = num_keypoints
    options.sift.peak_threshold = contrast_threshold / options.sift.octave_resolution
    return options


class ColmapSift:
    """COLMAP's own SIFT detector (pycolmap, on the CPU) behind OpenCV's ``detect``: the keypoints of
    COLMAP's default pipeline for images up to its 3,200 px (larger ones it would first downscale;
    here every image is detected at full size), so MRDesc and COLMAP's descriptor can be compared on
    the very same points.

    Conversions, measured against OpenCV's SIFT on fountain-P11 (6,056 keypoints found by both within
    1 px): COLMAP's pixel centres sit at +0.5, so ``pt = (x, y) - 0.5`` (OpenCV's own positions are a
    further +0.25 px off, from its 2x upsampling); OpenCV's size is twice COLMAP's scale (median ratio
    2.03); the angles agree (both clockwise on screen). COLMAP reports no detector response: scores are 0.

    Args:
        num_keypoints: COLMAP's ``max_num_features`` (each point can carry two orientations, so COLMAP
            returns up to about 1.5 times as many keypoints, as its own pipeline does).
        contrast_threshold: OpenCV's convention; COLMAP's peak threshold is it divided by the 3 layers
            per octave (0.02 -> COLMAP's default 0.00667).
    """

    def __init__(self, num_keypoints: int, contrast_threshold: float):
        options = colmap_sift_options(num_keypoints, contrast_threshold)
        # the device decides, not use_gpu: SiftGPU's keypoints differ from the CPU's, and Ray actors
        # would compete for one GPU
        self._extractor = pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)

    def detect(self, image: np.ndarray, mask: np.ndarray | None = None) -> list[cv2.KeyPoint]:
        """Keypoints of an (H, W) grey or (H, W, 3) BGR / (H, W, 4) BGRA uint8 image.

        ``mask`` (H, W), when given, keeps the keypoints on its non-zero pixels; it applies after
        COLMAP's ``max_num_features`` has chosen them (OpenCV's SIFT fills its count inside the mask).

        Raises:
            ValueError: ``mask`` is not the image's size.
        """
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if mask is not None and mask.shape[:2] != image.shape[:2]:
            raise ValueError(f"mask is {mask.shape[:2]}, the image {image.shape[:2]}: they must be the same size")
        points, _ = self._extractor.extract_from_uint8_array(np.ascontiguousarray(image))
        keypoints = [
            cv2.KeyPoint(
                p.x - COLMAP_PIXEL_OFFSET,
                p.y - COLMAP_PIXEL_OFFSET,
                2.0 * p.compute_scale(),
                np.rad2deg(p.compute_orientation()) % 360.0,
            )
            for p in points
        ]
        if mask is None:
            return keypoints
        height, width = mask.shape[:2]
        return [
            k
            for k in keypoints
            if mask[min(max(round(k.pt[1]), 0), height - 1), min(max(round(k.pt[0]), 0), width - 1)]
        ]


DETECTORS = {
    "sift": lambda n, contrast: cv2.SIFT_create(n, contrastThreshold=contrast),
    "colmap-sift": ColmapSift,
    "orb": lambda n, contrast: cv2.ORB_create(n),
}
CAMERA_MODES = {"per_image": pycolmap.CameraMode.PER_IMAGE, "single": pycolmap.CameraMode.SINGLE}
MAPPERS = ("incremental", "global")


def merge_conf(overrides: dict | None = None) -> dict:
    """:data:`DEFAULT_CONF` with ``overrides`` ({step: {key: value}}) merged in, every key checked."""
    conf = {step: dict(values) for step, values in DEFAULT_CONF.items()}
    for step, values in (overrides or {}).items():
        if step not in conf:
            raise ValueError(f"unknown configuration step {step!r}; steps: {sorted(conf)}")
        unknown = set(values) - set(conf[step])
        if unknown:
            raise ValueError(f"unknown {step} options {sorted(unknown)}; options: {sorted(conf[step])}")
        conf[step].update(values)
    check_conf(conf)
    return conf


def check_conf(conf: dict) -> None:
    """Every option in range, before any work (TypeError / ValueError naming the option)."""
    extract, match, rec = conf["extract"], conf["match"], conf["reconstruct"]
    check_integer("num_keypoints", extract["num_keypoints"], minimum=1)
    if extract["batch_size"] is not None:
        check_integer("batch_size", extract["batch_size"], minimum=1)
    check_integer("seed", rec["seed"], minimum=0)
    check_real("contrast_threshold", extract["contrast_threshold"], "in (0, 1)", lambda v: 0 < v < 1)
    if extract["detector"] not in DETECTORS:
        raise ValueError(f"detector must be one of {sorted(DETECTORS)}, got {extract['detector']!r}")
    if extract["precision"] not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {extract['precision']!r}")
    check_variant(extract["variant"])
    for name in ("refine_geometry", "hypotheses", "two_regions"):
        if not isinstance(extract[name], bool):
            raise ValueError(f"{name} must be True or False, got {extract[name]!r}")
    if extract["hypotheses"] and not extract["refine_geometry"]:
        raise ValueError("hypotheses needs refine_geometry: its second geometry is the refined one")
    if extract["hypotheses"] and extract["two_regions"]:
        raise ValueError("hypotheses describe affine regions only: leave out two_regions with them")
    parse_pairs(match["pairs"])
    if match["ratio"] is not None:
        check_real("ratio", match["ratio"], "in (0, 1]", lambda v: 0 < v <= 1)
    if rec["camera_model"] not in pycolmap.CameraModelId.__members__ or rec["camera_model"] == "INVALID":
        raise ValueError(f"camera_model {rec['camera_model']!r} is not a COLMAP camera model")
    if rec["camera_params"] is not None:
        check_camera_params(rec["camera_model"], rec["camera_params"])
    if not isinstance(rec["fixed_intrinsics"], bool):
        raise ValueError(f"fixed_intrinsics must be True or False, got {rec['fixed_intrinsics']!r}")
    if rec["fixed_intrinsics"] and rec["camera_params"] is None:
        raise ValueError("fixed_intrinsics needs camera_params: it would keep COLMAP's guess of the focal length")
    if rec["camera_mode"] not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {sorted(CAMERA_MODES)}, got {rec['camera_mode']!r}")
    if rec["mapper"] not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}, got {rec['mapper']!r}")


def check_camera_params(camera_model: str, camera_params: str) -> None:
    """``camera_params`` as COLMAP's ImageReader reads them for ``camera_model``: as many comma-separated
    finite numbers as the model has parameters, its focal lengths positive (ValueError naming the order)."""
    camera = pycolmap.Camera.create_from_model_name(0, camera_model, 1.0, 1, 1)
    order = f"{camera_model} takes {len(camera.params)} ({camera.params_info})"
    if not isinstance(camera_params, str):
        raise ValueError(f"camera_params must be a string of comma-separated numbers ({order}), got {camera_params!r}")
    try:
        values = np.array([float(value) for value in camera_params.split(",")])
    except ValueError:
        raise ValueError(f"camera_params {camera_params!r} must be comma-separated numbers ({order})") from None
    if len(values) != len(camera.params):
        raise ValueError(f"camera_params {camera_params!r} has {len(values)} values; {order}")
    if not np.isfinite(values).all():
        raise ValueError(f"camera_params {camera_params!r} must be finite")
    if (values[list(camera.focal_length_idxs())] <= 0).any():
        raise ValueError(f"camera_params {camera_params!r}: the focal lengths must be > 0 ({order})")
    options = pycolmap.ImageReaderOptions()
    options.camera_model, options.camera_params = camera_model, camera_params
    if not options.check():  # COLMAP reads numbers more strictly than float() does ("1_0")
        raise ValueError(f"camera_params {camera_params!r}: COLMAP does not read these as numbers ({order})")


def parse_pairs(pairs: str | Path) -> tuple[str, int | Path | None]:
    """``exhaustive``, ``sequential:N`` or a pairs file -> (kind, argument)."""
    text = str(pairs)
    if text == "exhaustive":
        return "exhaustive", None
    if text.startswith("sequential:"):
        count = text.split(":", 1)[1]
        if not count.isdigit() or int(count) < 1:
            raise ValueError(f"pairs {text!r}: sequential:N needs a positive N")
        return "sequential", int(count)
    path = Path(pairs)
    if not path.is_file():
        raise ValueError(f"pairs must be 'exhaustive', 'sequential:N' or a pairs file; {text!r} is none of them")
    return "file", path


def image_pairs(names: Sequence[str], pairs: str | Path) -> list[tuple[str, str]]:
    """The image pairs to match among ``names`` (sorted as given).

    ``exhaustive``: every pair; ``sequential:N``: each image with the next N (video); a file: hloc's
    ``name0 name1`` lines (names absent from ``names`` are an error naming the line).
    """
    kind, argument = parse_pairs(pairs)
    if kind == "exhaustive":
        return list(combinations(names, 2))
    if kind == "sequential":
        return [
            (names[i], names[j]) for i in range(len(names)) for j in range(i + 1, min(i + 1 + argument, len(names)))
        ]
    known, found, seen = set(names), [], set()
    for number, line in enumerate(argument.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2 or parts[0] not in known or parts[1] not in known or parts[0] == parts[1]:
            raise ValueError(f"{argument}:{number}: {line!r} is not two names of different described images")
        if frozenset(parts) not in seen:  # retrieval lists name many pairs in both orders
            seen.add(frozenset(parts))
            found.append((parts[0], parts[1]))
    return found


GRAY_FILE = cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION  # as COLMAP reads it


def image_stamp(path: Path) -> str:
    """What a features entry was made from: the image file's size and modification time."""
    status = path.stat()
    return f"{status.st_size}:{status.st_mtime_ns}"


@dataclass
class ImageDescriber:
    """Detects and describes one image file: what every extraction engine runs per image.

    ``conf`` is the ``extract`` configuration with the precision resolved (``fp32``, ``fp16`` or
    ``int8``), the network ``variant`` and the model version it must find, so every worker of an engine
    runs the same model.
    Pixels are read as COLMAP reads them: EXIF orientation ignored, 16-bit depth kept.
    """

    conf: dict
    num_threads: int = 0
    _extractor: MRDescExtractor | None = field(default=None, repr=False)

    def __call__(self, path: Path) -> Features:
        if self._extractor is None:
            detector = DETECTORS[self.conf["detector"]](self.conf["num_keypoints"], self.conf["contrast_threshold"])
            self._extractor = MRDescExtractor(
                precision=self.conf["precision"],
                variant=self.conf["variant"],
                batch_size=self.conf["batch_size"],
                num_threads=self.num_threads,
                detector=detector,
                refine_geometry=self.conf["refine_geometry"],
                two_regions=self.conf["two_regions"],
            )
            versions = _model_versions(self._extractor)
            wanted = {key: self.conf[key] for key in versions}
            if versions != wanted:
                raise RuntimeError(
                    f"this worker has models {versions}, the run {wanted}: install the same cvmrdesc on every node"
                )
        gray = read_image(path, GRAY_FILE)
        if not self.conf["hypotheses"]:
            return Features.from_keypoints(*self._extractor.detectAndCompute(gray), gray.shape)
        # the two geometries only: compute_hypotheses' default tilts multiply a pair's distances by (2 + tilts)^2 / 4,
        # and two already took 3.5x the matching's time on sceaux-castle (docs/RESULTS.md)
        keypoints, hypotheses = self._extractor.compute_hypotheses(gray, self._extractor.detect(gray), tilts=0)
        return Features.from_keypoints(keypoints, hypotheses[:, 1], gray.shape, hypotheses)


def _model_versions(extractor: MRDescExtractor) -> dict[str, str | None]:
    """The versions of the networks an extractor runs: ``model``, and ``refiner`` when it refines."""
    versions = {"model": extractor.model_info.version}
    if extractor.refiner is not None:
        versions["refiner"] = extractor.refiner.version
    return versions


OPT_IN = ("hypotheses", "two_regions")  # extract flags a features file records only when they are on


def extraction_config(extract_conf: dict) -> dict:
    """What makes a features file: the extract options with the precision resolved here, and the models."""
    extractor = MRDescExtractor(
        precision=extract_conf["precision"],
        variant=extract_conf["variant"],
        refine_geometry=extract_conf["refine_geometry"],
    )
    return {
        # rows do not depend on the batch size; the model versions name the networks (the refiner's is there
        # only when it refines) and hypotheses and two regions appear only when on, so files written before
        # there were variants, a refiner, hypotheses or two regions resume
        **{k: v for k, v in extract_conf.items() if k not in ("batch_size", "variant", "refine_geometry", *OPT_IN)},
        **{k: True for k in OPT_IN if extract_conf[k]},
        "precision": extractor.session.precision,
        **_model_versions(extractor),
    }


def extract(
    image_dir: str | Path,
    features_path: str | Path,
    conf: dict | None = None,
    names: Sequence[str] | None = None,
    engine: str = "local",
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> tuple[list[str], list[ImageReadError]]:
    """Describe every image under ``image_dir`` into an hloc features file, resuming a killed run.

    Args:
        image_dir: folder of images (searched recursively); names are paths relative to it.
        features_path: the features file; images already in it (or in its unmerged parts) and
            unchanged since (same size and modification time) are skipped.
        conf: overrides of :data:`DEFAULT_CONF`.
        names: only these images (relative names); all under ``image_dir`` when None.
        engine: ``local`` or ``ray`` (:mod:`cvmrdesc.distributed`).
        ray_address: with ``ray``, the cluster to join.
        overwrite: start a new file even if one exists (made with other settings, say).
        progress: show a progress bar.

    Returns:
        ``(names, skipped)``: the names now in the file, and the errors of the images that could not
        be read (each names its file).

    Raises:
        ValueError: no images, or none of them could be described.
        OutputExistsError: the file was made with other settings and ``overwrite`` is False.
    """
    from cvmrdesc.distributed import make_engine

    conf = merge_conf(conf)
    image_dir = Path(image_dir).resolve()  # workers of a cluster start elsewhere
    if names is None:
        names = [p.relative_to(image_dir).as_posix() for p in list_images(image_dir, True)]
    if not names:
        raise ValueError(f"no images found in {image_dir}")
    check_output(features_path, inputs=[image_dir, *(image_dir / n for n in names)], overwrite=True)
    runner = make_engine(engine, ray_address)
    if conf["extract"]["precision"] == "auto" and not overwrite:
        # auto is timed on this machine: a resumed or extended file keeps the precision it was begun with
        recorded = ResumableH5.recorded_config(features_path) or {}
        if recorded.get("precision") in MODEL_SUFFIXES:
            conf["extract"]["precision"] = recorded["precision"]
    config = extraction_config(conf["extract"])
    stamps = {name: image_stamp(image_dir / name) for name in names}
    skipped = []
    with ResumableH5(features_path, config, overwrite) as store:
        todo = [name for name in names if store.stamps.get(name) != stamps[name]]
        for name, result in runner.describe(ImageDescriber({**conf["extract"], **config}), image_dir, todo, progress):
            if isinstance(result, ImageReadError):
                LOG.warning("skipping %s", result)
                skipped.append(result)
            else:
                store.add([(name, result.to_arrays(), stamps[name])])
        LOG.info("described %d of %d images, %d skipped", len(todo) - len(skipped), len(names), len(skipped))
    done = [name for name in names if name in store]
    if not done:
        raise ValueError(f"none of the {len(names)} images in {image_dir} could be described")
    return done, skipped


@dataclass
class PairMatcher:
    """Matches image pairs from a features file: what every matching engine runs per chunk of pairs."""

    features_path: Path
    ratio: float | None = None

    def __call__(self, pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str, np.ndarray]]:
        cache: dict[str, Features] = {}
        out = []
        for a, b in pairs:
            for name in (a, b):
                if name not in cache:
                    cache[name] = read_features(self.features_path, name)
            pair = (cache[a].matching_descriptors, cache[b].matching_descriptors)
            out.append((a, b, mutual_nearest(*pair, ratio=self.ratio)))
        return out


def match(
    features_path: str | Path,
    matches_path: str | Path,
    conf: dict | None = None,
    names: Sequence[str] | None = None,
    engine: str = "local",
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> list[tuple[str, str]]:
    """Match the image pairs of ``conf['match']['pairs']`` into an hloc matches file (resumable: a
    pair already matched from the same features of both images is skipped).

    Args:
        names: only pairs among these images; every image of the features file when None.

    Returns:
        The pairs asked for, all now in the file.
    """
    from cvmrdesc.distributed import make_engine

    conf = merge_conf(conf)
    features_path = Path(features_path).resolve()
    if not features_path.is_file():
        raise FileNotFoundError(f"features file not found: {features_path}")
    sizes = keypoint_counts(features_path)
    if names is not None:
        sizes = {name: sizes[name] for name in names}
    pairs = image_pairs(list(sizes), conf["match"]["pairs"])
    keys = _pair_keys(pairs)
    spec = parse_pairs(conf["match"]["pairs"])
    check_output(matches_path, inputs=[features_path, *([spec[1]] if spec[0] == "file" else [])], overwrite=True)
    runner = make_engine(engine, ray_address)
    image_stamps = read_stamps(features_path)
    config = {"features": read_config(features_path), "ratio": conf["match"]["ratio"]}
    wanted = {keys[pair]: f"{image_stamps[pair[0]]}|{image_stamps[pair[1]]}" for pair in pairs}
    with ResumableH5(matches_path, config, overwrite) as store:
        todo = [pair for pair in pairs if store.stamps.get(keys[pair]) != wanted[keys[pair]]]
        found = runner.match(PairMatcher(features_path, conf["match"]["ratio"]), todo, progress)
        for chunk in _batched(found, PAIRS_PER_PART):
            store.add([(keys[(a, b)], match_arrays(m, sizes[a]), wanted[keys[(a, b)]]) for a, b, m in chunk])
    return pairs


PAIRS_PER_PART = 256


def _batched(items: Iterable, size: int) -> Iterable[list]:
    batch = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _pair_keys(pairs: list[tuple[str, str]]) -> dict[tuple[str, str], str]:
    """hloc keys of the pairs; two pairs that would share one key (``a/b`` and ``a-b``) are refused."""
    keys, owners = {}, {}
    for pair in pairs:
        key = names_to_pair(*pair)
        if key in owners:
            raise ValueError(f"pairs {owners[key]} and {pair} have the same hloc key {key!r}: rename one image")
        keys[pair], owners[key] = key, pair
    return keys


def write_database(
    database_path: Path,
    image_dir: Path,
    keypoints: dict[str, np.ndarray],
    matches: dict[tuple[str, str], np.ndarray],
    camera_model: str = DEFAULT_CONF["reconstruct"]["camera_model"],
    camera_mode: pycolmap.CameraMode = CAMERA_MODES[DEFAULT_CONF["reconstruct"]["camera_mode"]],
    camera_params: str | None = None,
) -> None:
    """A new COLMAP database with the images, their keypoints ((N, 2), OpenCV pixel convention) and
    putative matches ((M, 2) index pairs); cameras from the images' sizes and EXIF, as COLMAP does, or every
    camera at ``camera_params`` (COLMAP's convention, :func:`check_camera_params`), marked as a known focal
    length, which makes verification estimate essential matrices."""
    options = pycolmap.ImageReaderOptions()
    options.camera_model = camera_model
    if camera_params is not None:
        check_camera_params(camera_model, camera_params)  # COLMAP's own failure would not name them
        options.camera_params = camera_params
    pycolmap.Database.open(database_path).close()  # import_images needs the file to exist
    pycolmap.import_images(database_path, image_dir, camera_mode, list(keypoints), options)
    with pycolmap.Database.open(database_path) as database:
        image_ids = {image.name: image.image_id for image in database.read_all_images()}
        for name, xy in keypoints.items():
            database.write_keypoints(image_ids[name], np.asarray(xy, np.float32).reshape(-1, 2) + COLMAP_PIXEL_OFFSET)
        for (a, b), pair_matches in matches.items():
            database.write_matches(image_ids[a], image_ids[b], np.asarray(pair_matches, np.uint32).reshape(-1, 2))


def verify(database_path: Path, pairs: Iterable[tuple[str, str]], seed: int = 0) -> tuple[int, int]:
    """COLMAP's geometric verification of ``pairs``; returns (verified pairs, their inlier matches)."""
    pairs_path = database_path.with_name("pairs.txt")
    pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = seed
    pycolmap.verify_matches(database_path, pairs_path, options)
    return verified_pairs(database_path)


def verified_pairs(database_path: Path) -> tuple[int, int]:
    """(image pairs with a two-view geometry, their inlier matches) in a COLMAP database."""
    unverified = (pycolmap.TwoViewGeometryConfiguration.UNDEFINED, pycolmap.TwoViewGeometryConfiguration.DEGENERATE)
    with pycolmap.Database.open(database_path) as database:
        _, geometries = database.read_two_view_geometries()
    verified = [g for g in geometries if g.config not in unverified]
    return len(verified), sum(len(g.inlier_matches) for g in verified)


def map_images(
    database_path: Path,
    image_dir: Path,
    models_dir: Path,
    mapper: str = "incremental",
    seed: int = 0,
    refine_intrinsics: bool = True,
) -> pycolmap.Reconstruction:
    """COLMAP mapping; returns the model with the most registered images (empty if none). With
    ``refine_intrinsics`` False, bundle adjustment keeps the database's focal lengths and extra parameters
    (the principal point is kept either way, COLMAP's default)."""
    if mapper == "incremental":
        options = pycolmap.IncrementalPipelineOptions()
        options.random_seed = seed
        options.ba_refine_focal_length = options.ba_refine_extra_params = refine_intrinsics
        options.mapper.abs_pose_refine_focal_length = options.mapper.abs_pose_refine_extra_params = refine_intrinsics
        # multithreaded bundle adjustment sums in a timing-dependent order, which changes which points survive
        options.num_threads = 1
        # the structure-less fallback of pycolmap 4.2.1 re-registered two of lund's images in turn for 13
        # minutes (2026-12-18; COLMAP PR #4152 gives it a trial limit); without it lund maps in 4 minutes
        options.structure_less_registration_fallback = False
        models = pycolmap.incremental_mapping(database_path, image_dir, models_dir, options)
    else:
        options = pycolmap.GlobalPipelineOptions()
        options.random_seed = seed
        options.num_threads = 1
        adjustment = options.mapper.bundle_adjustment
        adjustment.refine_focal_length = adjustment.refine_extra_params = refine_intrinsics
        models = pycolmap.global_mapping(database_path, image_dir, models_dir, options)
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), default=pycolmap.Reconstruction())


def adjust_robustly(
    reconstruction: pycolmap.Reconstruction, loss_scale_px: float, refine_intrinsics: bool = True
) -> None:
    """One more global bundle adjustment of ``reconstruction``, in place, under a Cauchy loss of scale
    ``loss_scale_px`` pixels on the reprojection errors.

    COLMAP's mapper ends on a least-squares adjustment that weighs every observation within its 4 px filter
    alike; under the Cauchy loss an observation that reprojects a few times worse than the scale weighs less.
    The principal point stays where it is; the focal lengths and extra parameters are refined when
    ``refine_intrinsics``. One thread, so that a run repeats exactly.
    """
    check_real("loss_scale_px", loss_scale_px, "> 0", lambda v: v > 0)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_extra_params = refine_intrinsics
    options.refine_principal_point = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = loss_scale_px
    options.ceres.solver_options.num_threads = 1
    options.print_summary = False
    pycolmap.bundle_adjustment(reconstruction, options)


@dataclass
class Summary:
    """What a reconstruction gave, and the seconds of each stage."""

    images: int
    registered: int
    points: int
    mean_track_length: float
    mean_reprojection_error: float
    verified_pairs: int
    inlier_matches: int
    seconds: dict[str, float]

    @classmethod
    def of(cls, model: pycolmap.Reconstruction, images: int, verified: tuple[int, int], seconds: dict) -> Summary:
        points = model.num_points3D()
        return cls(
            images,
            model.num_reg_images(),
            points,
            float(model.compute_mean_track_length()) if points else 0.0,
            float(model.compute_mean_reprojection_error()) if points else 0.0,
            *verified,
            seconds,
        )

    def __str__(self) -> str:
        times = ", ".join(f"{stage} {s:.1f} s" for stage, s in self.seconds.items())
        return (
            f"registered {self.registered}/{self.images} images, {self.points} points, track length "
            f"{self.mean_track_length:.2f}, reprojection error {self.mean_reprojection_error:.3f} px, "
            f"{self.verified_pairs} verified pairs with {self.inlier_matches} inliers; {times}"
        )


def reconstruct(
    image_dir: str | Path,
    out_dir: str | Path,
    conf: dict | None = None,
    engine: str = "local",
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> tuple[pycolmap.Reconstruction, Summary]:
    """Extract, match, verify and map a folder of photos; the largest model goes to ``out_dir/sparse/0``.

    ``out_dir`` holds ``features.h5`` and ``matches.h5`` (resumed when a run was killed), then
    ``database.db`` and ``sparse/0`` (COLMAP binary). A finished reconstruction is never replaced
    without ``overwrite``.

    Returns:
        The reconstruction and its :class:`Summary`.
    """
    conf = merge_conf(conf)
    image_dir, out_dir = Path(image_dir), Path(out_dir)
    names = [p.relative_to(image_dir).as_posix() for p in list_images(image_dir, True)]
    spaced = [name for name in names if any(c.isspace() for c in name)]
    if spaced:  # COLMAP's pairs file splits names at white space
        raise ValueError(f"image names with white space cannot go through COLMAP's pairs file: {spaced[:3]}")
    check_output(out_dir / "sparse", inputs=[image_dir], overwrite=overwrite)
    check_output(out_dir / "database.db", inputs=[image_dir], overwrite=overwrite)
    seconds = {}
    start = time.perf_counter()
    names, _ = extract(image_dir, out_dir / "features.h5", conf, names, engine, ray_address, overwrite, progress)
    seconds["extract"] = time.perf_counter() - start
    if len(names) < 2:
        raise ValueError(f"{image_dir}: only {len(names)} readable image(s); a reconstruction needs two or more")
    start = time.perf_counter()
    features, matches = out_dir / "features.h5", out_dir / "matches.h5"
    pairs = match(features, matches, conf, names, engine, ray_address, overwrite, progress)
    seconds["match"] = time.perf_counter() - start
    model, verified, times = map_from_files(image_dir, out_dir, names, pairs, conf["reconstruct"], overwrite)
    summary = Summary.of(model, len(names), verified, {**seconds, **times})
    LOG.info("%s", summary)
    return model, summary


def map_from_files(
    image_dir: Path, out_dir: Path, names: list[str], pairs: list[tuple[str, str]], conf: dict, overwrite: bool
) -> tuple[pycolmap.Reconstruction, tuple[int, int], dict[str, float]]:
    """Database, verification and mapping from ``out_dir``'s features and matches files."""
    seconds = {}
    start = time.perf_counter()
    keypoints = {name: read_features(out_dir / "features.h5", name).keypoints for name in names}
    matches = {(a, b): read_matches(out_dir / "matches.h5", a, b) for a, b in pairs}
    with tempfile.TemporaryDirectory(dir=out_dir) as work:
        database = Path(work) / "database.db"
        mode = CAMERA_MODES[conf["camera_mode"]]
        write_database(database, image_dir, keypoints, matches, conf["camera_model"], mode, conf["camera_params"])
        seconds["database"] = time.perf_counter() - start
        start = time.perf_counter()
        verified = verify(database, pairs, conf["seed"])
        seconds["verify"] = time.perf_counter() - start
        start = time.perf_counter()
        (Path(work) / "models").mkdir()
        refine = not conf["fixed_intrinsics"]
        model = map_images(database, image_dir, Path(work) / "models", conf["mapper"], conf["seed"], refine)
        seconds["map"] = time.perf_counter() - start
        if model.num_reg_images() < 2:
            raise ValueError(
                f"COLMAP registered {model.num_reg_images()} of {len(names)} images of {image_dir} "
                f"({verified[0]} verified pairs): no model written"
            )
        with atomic_dir(out_dir / "sparse", overwrite=overwrite) as sparse:
            (sparse / "0").mkdir()
            model.write(sparse / "0")
        os.replace(database, out_dir / "database.db")
    return model, verified, seconds
