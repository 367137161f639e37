"""Cut a multi-view PS scene's patches again with another patch geometry:
``python -m train.scenes.recut SCENE --out NEW --max-anisotropy 3``.

Points, matches and test pairs are kept; each patch is cut afresh from the scene's source images at
its ``info.txt`` keypoint (x, y, size, angle, as written: 0.001 px) with
:class:`cvmrdesc.patches.PatchSampler`, so no SfM runs again. Single-image scenes do not store their
warped views: rebuild those with ``train.scenes.single_image`` instead.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cvmrdesc.files import atomic_dir, check_output
from cvmrdesc.patches import PatchSampler, to_gray_float
from train.scenes.ps import PSScene, read_ps, to_uint8, write_ps
from train.scenes.sfm import readable_images


def scene_description(scene_dir: str | Path) -> dict:
    """The ``scene.json`` of a multi-view scene that can be re-cut.

    Raises:
        FileNotFoundError: no such scene folder, or no ``scene.json`` in it.
        ValueError: ``scene.json`` is unreadable, or the scene is not a multi-view scene.
    """
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise FileNotFoundError(f"scene folder not found: {scene_dir}")
    path = scene_dir / "scene.json"
    if not path.is_file():
        raise FileNotFoundError(f"{scene_dir} is not a PS scene (no scene.json)")
    try:
        stats = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} cannot be read ({error})") from None
    if stats.get("kind") != "multi-view":
        raise ValueError(f"{scene_dir} is a {stats.get('kind')!r} scene; only multi-view scenes can be re-cut")
    if "source" not in stats or "images" not in stats:
        raise ValueError(f"{path} names no source images (source, images)")
    return stats


def recut_scene(
    scene_dir: str | Path,
    out: str | Path,
    support: float | None = None,
    max_anisotropy: float = 1.0,
    overwrite: bool = False,
) -> dict:
    """Write ``scene_dir`` re-cut into ``out`` and return the new ``scene.json``.

    The new scene is built in a fresh temporary folder beside ``out`` and moved into place when complete.

    Args:
        support: support factor of the new patches, in units of ``kp.size``; the scene's when None.
        max_anisotropy: affine shape normalisation cap (see :class:`cvmrdesc.patches.PatchSampler`).
        overwrite: replace an existing ``out`` (a non-empty folder); refused otherwise.

    Raises:
        ValueError: the scene is not a multi-view scene, or its source images changed.
        OutputExistsError: ``out`` exists and ``overwrite`` is False, or is, or holds, the scene or its
            source images (checked before any work).
    """
    scene_dir = Path(scene_dir)
    stats = scene_description(scene_dir)
    check_output(out, [scene_dir, stats["source"]], overwrite)
    names, images = readable_images(Path(stats["source"]))
    if names != stats["images"]:
        raise ValueError(f"the readable images of {stats['source']} are not those {scene_dir} was built from")
    scene = read_ps(scene_dir)
    support = stats["support"] if support is None else support
    patches = np.empty_like(scene.patches)
    image_ids = scene.info[:, 1].astype(np.int64)
    for image_id in tqdm(np.unique(image_ids), desc="recut", mininterval=5):
        rows = np.flatnonzero(image_ids == image_id)
        sampler = PatchSampler(to_gray_float(images[names[image_id]]), support, max_anisotropy=max_anisotropy)
        patches[rows] = to_uint8(sampler(scene.info[rows, 2:6]))
    stats |= {"support": support, "max_anisotropy": max_anisotropy, "recut_from": str(scene_dir)}
    with atomic_dir(out, overwrite) as partial:
        write_ps(partial, PSScene(patches, scene.info, scene.matches, scene.test_pairs))
        (partial / "scene.json").write_text(json.dumps(stats, indent=1))
    return stats


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="multi-view PS scene folder")
    p.add_argument("--out", required=True, help="PS scene folder to write")
    p.add_argument("--support", type=float, help="patch side in units of kp.size (default: the scene's)")
    p.add_argument("--max-anisotropy", type=float, default=1.0, help="affine shape normalisation cap (1 = none)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out scene")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    try:
        stats = scene_description(args.scene)
        check_output(args.out, [args.scene, stats["source"]], args.overwrite)
        names, _ = readable_images(Path(stats["source"]))
        if names != stats["images"]:
            raise ValueError(f"the readable images of {stats['source']} are not those {args.scene} was built from")
        read_ps(args.scene)
    except (ValueError, OSError) as error:
        p.error(str(error))
    stats = recut_scene(args.scene, args.out, args.support, args.max_anisotropy, args.overwrite)
    print(json.dumps({k: v for k, v in stats.items() if k != "images"}, indent=1))


if __name__ == "__main__":
    main()
