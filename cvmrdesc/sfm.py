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
    CONFIG_ATTR,
    Features,
    ResumableH5,
    entries,
    keypoint_counts,
    match_arrays,
    names_to_pair,
    read_features,
    read_matches,
)
from cvmrdesc.files import ImageReadError, atomic_dir, check_output, list_images, read_image
from cvmrdesc.matching import mutual_nearest

LOG = logging.getLogger("cvmrdesc.sfm")

DEFAULT_CONF = {
    "extract": {"num_keypoints": 4000, "detector": "sift", "precision": "auto", "batch_size": 32},
    "match": {"pairs": "exhaustive", "ratio": None},
    "reconstruct": {"camera_model": "SIMPLE_RADIAL", "camera_mode": "per_image", "mapper": "incremental", "seed": 0},
}
DETECTORS = {"sift": lambda n: cv2.SIFT_create(n), "orb": lambda n: cv2.ORB_create(n)}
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
    """Every option in range, before any work (ValueError naming the option)."""
    extract, match, rec = conf["extract"], conf["match"], conf["reconstruct"]
    if not isinstance(extract["num_keypoints"], int) or extract["num_keypoints"] < 1:
        raise ValueError(f"num_keypoints must be a positive integer, got {extract['num_keypoints']!r}")
    if extract["detector"] not in DETECTORS:
        raise ValueError(f"detector must be one of {sorted(DETECTORS)}, got {extract['detector']!r}")
    parse_pairs(match["pairs"])
    if match["ratio"] is not None and not 0 < match["ratio"] <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {match['ratio']}")
    if not hasattr(pycolmap.CameraModelId, rec["camera_model"]):
        raise ValueError(f"camera_model {rec['camera_model']!r} is not a COLMAP camera model")
    if rec["camera_mode"] not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {sorted(CAMERA_MODES)}, got {rec['camera_mode']!r}")
    if rec["mapper"] not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}, got {rec['mapper']!r}")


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
    known, found = set(names), []
    for number, line in enumerate(argument.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2 or parts[0] not in known or parts[1] not in known:
            raise ValueError(f"{argument}:{number}: {line!r} is not two names of described images")
        found.append((parts[0], parts[1]))
    return found


@dataclass
class ImageDescriber:
    """Detects and describes one image file: what every extraction engine runs per image."""

    conf: dict
    num_threads: int = 0
    _extractor: MRDescExtractor | None = field(default=None, repr=False)

    def __call__(self, path: Path) -> Features:
        if self._extractor is None:
            self._extractor = MRDescExtractor(
                precision=self.conf["precision"], batch_size=self.conf["batch_size"], num_threads=self.num_threads
            )
        gray = read_image(path, cv2.IMREAD_GRAYSCALE)
        keypoints = DETECTORS[self.conf["detector"]](self.conf["num_keypoints"]).detect(gray, None)
        keypoints, descriptors = self._extractor.compute(gray, keypoints)
        return Features.from_keypoints(keypoints, descriptors, gray.shape)


def extraction_config(conf: dict) -> dict:
    """What makes a features file: the extract options and the model (its version and precision)."""
    describer = MRDescExtractor(precision=conf["extract"]["precision"])
    return {**conf["extract"], "model": describer.model_info.version, "model_file": describer.session.path.name}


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
        features_path: the features file; images already in it (or in its unmerged parts) are skipped.
        conf: overrides of :data:`DEFAULT_CONF`.
        names: only these images (relative names); all under ``image_dir`` when None.
        engine: ``local`` or ``ray`` (:mod:`cvmrdesc.distributed`).
        ray_address: with ``ray``, the cluster to join; a local instance when None.
        overwrite: start a new file even if one exists (made with other settings, say).
        progress: show a progress bar.

    Returns:
        ``(names, skipped)``: the names in the file, and the errors of images that could not be read.
    """
    from cvmrdesc.distributed import make_engine

    conf = merge_conf(conf)
    image_dir = Path(image_dir)
    names = (
        list(names)
        if names is not None
        else [p.relative_to(image_dir).as_posix() for p in list_images(image_dir, True)]
    )
    if not names:
        raise ValueError(f"no images found in {image_dir}")
    check_output(features_path, inputs=[image_dir], overwrite=True)
    skipped = []
    with ResumableH5(features_path, extraction_config(conf), overwrite) as store:
        todo = [name for name in names if name not in store]
        runner = make_engine(engine, ray_address)
        for name, result in runner.describe(ImageDescriber(conf["extract"]), image_dir, todo, progress):
            if isinstance(result, ImageReadError):
                LOG.warning("skipping %s", result)
                skipped.append(result)
            else:
                store.add(name, result.to_arrays())
    return [name for name in names if name in store.done], skipped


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
            out.append((a, b, mutual_nearest(cache[a].descriptors, cache[b].descriptors, ratio=self.ratio)))
        return out


def match(
    features_path: str | Path,
    matches_path: str | Path,
    conf: dict | None = None,
    engine: str = "local",
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> list[tuple[str, str]]:
    """Match the image pairs of ``conf['match']['pairs']`` into an hloc matches file (resumable).

    Returns:
        The pairs in the file.
    """
    from cvmrdesc.distributed import make_engine

    conf = merge_conf(conf)
    features_path = Path(features_path)
    if not features_path.is_file():
        raise FileNotFoundError(f"features file not found: {features_path}")
    sizes = keypoint_counts(features_path)
    pairs = image_pairs(list(sizes), conf["match"]["pairs"])
    check_output(matches_path, inputs=[features_path], overwrite=True)
    config = {"features": _fingerprint(features_path), **conf["match"], "pairs": str(conf["match"]["pairs"])}
    with ResumableH5(matches_path, config, overwrite) as store:
        todo = [pair for pair in pairs if names_to_pair(*pair) not in store]
        runner = make_engine(engine, ray_address)
        for a, b, found in runner.match(PairMatcher(features_path, conf["match"]["ratio"]), todo, progress):
            store.add(names_to_pair(a, b), match_arrays(found, sizes[a]))
    return pairs


def _fingerprint(path: Path) -> str:
    """The features file's identity for its matches: its configuration and image names."""
    import h5py

    with h5py.File(path, "r") as f:
        return str(f.attrs.get(CONFIG_ATTR, "")) + ";" + ",".join(entries(path, "keypoints"))


def write_database(
    database_path: Path,
    image_dir: Path,
    keypoints: dict[str, np.ndarray],
    matches: dict[tuple[str, str], np.ndarray],
    camera_model: str = "SIMPLE_RADIAL",
    camera_mode: pycolmap.CameraMode = pycolmap.CameraMode.PER_IMAGE,
) -> None:
    """A new COLMAP database with the images, their keypoints ((N, 2), OpenCV pixel convention) and
    putative matches ((M, 2) index pairs); cameras from the images' sizes and EXIF, as COLMAP does."""
    options = pycolmap.ImageReaderOptions()
    options.camera_model = camera_model
    pycolmap.Database.open(database_path).close()  # import_images needs the file to exist
    pycolmap.import_images(database_path, image_dir, camera_mode, list(keypoints), options)
    with pycolmap.Database.open(database_path) as database:
        image_ids = {image.name: image.image_id for image in database.read_all_images()}
        for name, xy in keypoints.items():
            # COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV at (0, 0)
            database.write_keypoints(image_ids[name], np.asarray(xy, np.float32).reshape(-1, 2) + 0.5)
        for (a, b), pair_matches in matches.items():
            database.write_matches(image_ids[a], image_ids[b], np.asarray(pair_matches, np.uint32).reshape(-1, 2))


def verify(database_path: Path, pairs: Iterable[tuple[str, str]], seed: int = 0) -> tuple[int, int]:
    """COLMAP's geometric verification of ``pairs``; returns (verified pairs, their inlier matches)."""
    pairs_path = database_path.with_name("pairs.txt")
    pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = seed
    pycolmap.verify_matches(database_path, pairs_path, options)
    unverified = (pycolmap.TwoViewGeometryConfiguration.UNDEFINED, pycolmap.TwoViewGeometryConfiguration.DEGENERATE)
    with pycolmap.Database.open(database_path) as database:
        _, geometries = database.read_two_view_geometries()
    verified = [g for g in geometries if g.config not in unverified]
    return len(verified), sum(len(g.inlier_matches) for g in verified)


def map_images(
    database_path: Path, image_dir: Path, models_dir: Path, mapper: str = "incremental", seed: int = 0
) -> pycolmap.Reconstruction:
    """COLMAP mapping; returns the model with the most registered images (empty if none)."""
    if mapper == "incremental":
        options = pycolmap.IncrementalPipelineOptions()
        options.random_seed = seed
        # multithreaded bundle adjustment sums in a timing-dependent order, which changes which points survive
        options.num_threads = 1
        models = pycolmap.incremental_mapping(database_path, image_dir, models_dir, options)
    else:
        options = pycolmap.GlobalPipelineOptions()
        options.random_seed = seed
        options.num_threads = 1
        models = pycolmap.global_mapping(database_path, image_dir, models_dir, options)
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), default=pycolmap.Reconstruction())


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
    check_output(out_dir / "sparse", inputs=[image_dir], overwrite=overwrite)
    seconds = {}
    start = time.perf_counter()
    names, _ = extract(image_dir, out_dir / "features.h5", conf, None, engine, ray_address, overwrite, progress)
    seconds["extract"] = time.perf_counter() - start
    if len(names) < 2:
        raise ValueError(f"{image_dir}: only {len(names)} readable image(s); a reconstruction needs two or more")
    start = time.perf_counter()
    pairs = match(out_dir / "features.h5", out_dir / "matches.h5", conf, engine, ray_address, overwrite, progress)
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
        write_database(database, image_dir, keypoints, matches, conf["camera_model"], CAMERA_MODES[conf["camera_mode"]])
        seconds["database"] = time.perf_counter() - start
        start = time.perf_counter()
        verified = verify(database, pairs, conf["seed"])
        seconds["verify"] = time.perf_counter() - start
        start = time.perf_counter()
        (Path(work) / "models").mkdir()
        model = map_images(database, image_dir, Path(work) / "models", conf["mapper"], conf["seed"])
        seconds["map"] = time.perf_counter() - start
        with atomic_dir(out_dir / "sparse", overwrite=overwrite) as sparse:
            (sparse / "0").mkdir()
            model.write(sparse / "0")
        os.replace(database, out_dir / "database.db")
    return model, verified, seconds
