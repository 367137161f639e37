"""Scaling of ``--engine ray``: extraction and matching of one image set on local Ray instances of 1 and
2 CPUs, against the local engine, in one run; the files of every run must be identical.

    python -m benchmarks.bench_ray SCENE_DIR --out OUT_DIR [--workers 1 2]

SCENE_DIR holds its images in ``images/``. Each Ray run starts a fresh local instance with
``num_cpus`` = workers (one extractor actor, or one matching task, per CPU, each single-threaded); the
local engine runs one image at a time, its keypoints described in chunks on every core. Prints seconds per stage, the
speed-up of W workers over 1, and the CPU named.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.machine import cpu_description
from cvmrdesc import sfm
from cvmrdesc.features_io import read_datasets


def identical(a: Path, b: Path) -> bool:
    left, right = read_datasets(a), read_datasets(b)
    return left.keys() == right.keys() and all(np.array_equal(left[k], right[k]) for k in left)


def run(image_dir: Path, out: Path, engine: str) -> dict[str, float]:
    """Seconds of extract and match into ``out``/features.h5 and matches.h5 on ``engine``."""
    out.mkdir(parents=True)
    start = time.perf_counter()
    sfm.extract(image_dir, out / "features.h5", engine=engine, progress=False)
    middle = time.perf_counter()
    sfm.match(out / "features.h5", out / "matches.h5", engine=engine, progress=False)
    return {"extract": middle - start, "match": time.perf_counter() - middle}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="work folder (must not exist)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    image_dir = args.scene / "images"
    if not image_dir.is_dir():
        parser.error(f"{image_dir} is not a folder of images")
    if args.out.exists():
        parser.error(f"--out {args.out} exists; give a new folder")
    import ray

    print(f"CPU: {cpu_description()}\nscene {args.scene.name}")
    times = {"local": run(image_dir, args.out / "local", "local")}
    for workers in args.workers:
        ray.init(
            address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False
        )
        try:
            times[f"ray-{workers}"] = run(image_dir, args.out / f"ray-{workers}", "ray")
        finally:
            ray.shutdown()
    one = times.get("ray-1")
    for name, seconds in times.items():
        same = all(identical(args.out / "local" / f, args.out / name / f) for f in ("features.h5", "matches.h5"))
        speedup = "" if one is None else ", ".join(f"{k} {one[k] / v:.2f}x over ray-1" for k, v in seconds.items())
        print(
            f"{name:8s} extract {seconds['extract']:6.1f} s  match {seconds['match']:6.1f} s  "
            f"files identical to local: {same}  {speedup}"
        )


if __name__ == "__main__":
    main()
