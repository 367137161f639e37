"""Cut a multi-view PS scene's patches again with another patch geometry:
``python -m train recut SCENE --out NEW --max-anisotropy 3 [--shape-iterations N]``.

Points, matches and test pairs are kept; each patch is cut afresh from the scene's source images at
its ``info.txt`` keypoint (x, y, size, angle, as written: 0.001 px) with
:class:`cvmrdesc.patches.PatchSampler`, so no SfM runs again. Single-image scenes do not store their
warped views: rebuild those with ``python -m train scene photos`` instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cvmrdesc.files import check_output
from cvmrdesc.patches import SHAPE_ITERATIONS, PatchSampler, to_gray_float
from cvmrdesc.runtime import check_shape_iterations
from train.data.ps import PSScene, SceneInfo, read_ps, save_scene, to_uint8
from train.data.sfm import readable_images


def recut_source(scene_dir: str | Path) -> tuple[SceneInfo, list[str], dict[str, np.ndarray]]:
    """The ``scene.json`` of a multi-view scene that can be re-cut, and its source images (names, grey).

    Raises:
        FileNotFoundError: no such scene folder, or no ``scene.json`` in it.
        ValueError: ``scene.json`` is unreadable, the scene is not a multi-view scene, or its source
            images changed.
    """
    info = SceneInfo.read(scene_dir)
    if info.kind != "multi-view":
        raise ValueError(f"{scene_dir} is a {info.kind!r} scene; only multi-view scenes can be re-cut")
    if info.source is None or info.images is None:
        raise ValueError(f"{Path(scene_dir) / 'scene.json'} names no source images (source, images)")
    names, images = readable_images(Path(info.source))
    if names != info.images:
        raise ValueError(f"the readable images of {info.source} are not those {scene_dir} was built from")
    return info, names, images


def recut_scene(
    scene_dir: str | Path,
    out: str | Path,
    support: float | None = None,
    max_anisotropy: float = 1.0,
    overwrite: bool = False,
    shape_iterations: int = SHAPE_ITERATIONS,
) -> SceneInfo:
    """Write ``scene_dir`` re-cut into ``out`` and return the new ``scene.json``.

    The new scene is built in a fresh temporary folder beside ``out`` and moved into place when complete.

    Args:
        support: support factor of the new patches, in units of ``kp.size``; the scene's when None.
        max_anisotropy: affine shape normalisation cap (see :class:`cvmrdesc.patches.PatchSampler`).
        shape_iterations: Baumberg iterations of the affine shape estimate, recorded in ``scene.json``: a
            model that runs another count at inference is measured on patches cut its way.
        overwrite: replace an existing ``out`` (a non-empty folder); refused otherwise.

    Raises:
        TypeError, ValueError: ``shape_iterations`` is no count from 1 to 10.
        ValueError: the scene is not a multi-view scene, or its source images changed.
        OutputExistsError: ``out`` exists and ``overwrite`` is False, or is, or holds, the scene or its
            source images (checked before any work).
    """
    scene_dir = Path(scene_dir)
    shape_iterations = check_shape_iterations(shape_iterations)
    info = SceneInfo.read(scene_dir)
    check_output(out, [scene_dir, *([info.source] if info.source else [])], overwrite)
    info, names, images = recut_source(scene_dir)
    scene = read_ps(scene_dir)
    support = info.support if support is None else support
    patches = np.empty_like(scene.patches)
    image_ids = scene.info[:, 1].astype(np.int64)
    for image_id in tqdm(np.unique(image_ids), desc="recut", mininterval=5):
        rows = np.flatnonzero(image_ids == image_id)
        gray = to_gray_float(images[names[image_id]])
        sampler = PatchSampler(gray, support, max_anisotropy=max_anisotropy, shape_iterations=shape_iterations)
        patches[rows] = to_uint8(sampler(scene.info[rows, 2:6]))
    stats = {**info.stats, "recut_from": str(scene_dir), "shape_iterations": shape_iterations}
    recut = dataclasses.replace(info, support=support, max_anisotropy=max_anisotropy, stats=stats)
    save_scene(out, PSScene(patches, scene.info, scene.matches, scene.test_pairs), recut, overwrite)
    return recut


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``python -m train recut``'s own options (patch geometry, --shape-iterations and --overwrite come from
    :mod:`train.cli`)."""
    p.add_argument("scene", help="multi-view PS scene folder")
    p.add_argument("--out", required=True, help="PS scene folder to write")


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Re-cut the scene of ``args``; a bad input or output is an argparse error before any work."""
    try:
        info = SceneInfo.read(args.scene)
        check_shape_iterations(args.shape_iterations, "--shape-iterations")
        check_output(args.out, [args.scene, *([info.source] if info.source else [])], args.overwrite)
        recut_source(args.scene)
        read_ps(args.scene)
    except (ValueError, OSError) as error:
        p.error(str(error))
    info = recut_scene(args.scene, args.out, args.support, args.max_anisotropy, args.overwrite, args.shape_iterations)
    print(json.dumps({k: v for k, v in info.to_dict().items() if k != "images"}, indent=1))
