"""compute() throughput of MRDesc against SIFT's and VGG's compute, measured in one run.

    python benchmarks/bench_compute.py [IMAGE] [--keypoints 2000 8000] [--repeat 3] [--json out.json]

Prints descriptors/s and ms per image for each descriptor, the ratio of MRDesc to each baseline,
and MRDesc's time split into image conversion, patch sampling and inference.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import cv2
import numpy as np

from cvmrdesc import MRDescExtractor
from cvmrdesc.patches import PatchSampler, keypoint_geometry, to_gray_float


def load_image(path: str | None) -> np.ndarray:
    if path:
        image = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise SystemExit(f"cannot read {path}")
        return image
    from skimage import data

    return cv2.resize(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY), (1024, 1024))


def best_time(fn, repeat: int) -> float:
    fn()  # warm-up: session start, allocations
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def stage_split(extractor: MRDescExtractor, image: np.ndarray, keypoints, repeat: int) -> dict:
    """Seconds for each stage of compute(), run the way compute() runs them."""
    gray = to_gray_float(image)
    geometry = keypoint_geometry(keypoints)
    sampler = PatchSampler(gray, extractor.support)
    patches = sampler(geometry)
    session = extractor._session  # the benchmark times the inference stage alone
    return {
        "conversion_s": best_time(lambda: (to_gray_float(image), keypoint_geometry(keypoints)), repeat),
        "sampling_s": best_time(lambda: PatchSampler(gray, extractor.support)(geometry), repeat),
        "inference_s": best_time(
            lambda: [
                session.run(patches[i : i + extractor.batch_size]) for i in range(0, len(patches), extractor.batch_size)
            ],
            repeat,
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("image", nargs="?", help="a photograph (default: scikit-image's astronaut at 1024x1024)")
    parser.add_argument("--keypoints", type=int, nargs="+", default=[2000, 8000])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime and OpenCV threads (0 = all cores)")
    parser.add_argument("--json", help="write every figure here")
    args = parser.parse_args()
    if args.threads:
        cv2.setNumThreads(args.threads)
    image = load_image(args.image)
    extractor = MRDescExtractor.create(num_threads=args.threads)
    describers = {"mrdesc": extractor, "sift": cv2.SIFT_create(), "vgg": cv2.xfeatures2d.VGG_create()}
    report = {
        "machine": platform.processor() or platform.machine(),
        "image_shape": list(image.shape),
        "model": extractor.model_info.version,
        "providers": extractor.providers,
        "runs": [],
    }
    for n in args.keypoints:
        keypoints = cv2.SIFT_create(n).detect(image, None)[:n]
        row = {"keypoints": len(keypoints)}
        for name, describer in describers.items():
            seconds = best_time(lambda d=describer, k=keypoints: d.compute(image, k), args.repeat)
            row[name] = {"ms_per_image": seconds * 1000, "descriptors_per_s": len(keypoints) / seconds}
        row["mrdesc_stages"] = stage_split(extractor, image, keypoints, args.repeat)
        report["runs"].append(row)
        rate = {name: row[name]["descriptors_per_s"] for name in describers}
        stages = row["mrdesc_stages"]
        total = sum(stages.values())
        print(
            f"{len(keypoints)} keypoints: "
            + ", ".join(f"{k} {v:,.0f}/s ({row[k]['ms_per_image']:.0f} ms)" for k, v in rate.items())
        )
        print(
            f"  mrdesc / sift = {rate['mrdesc'] / rate['sift']:.3f}, mrdesc / vgg = {rate['mrdesc'] / rate['vgg']:.2f}"
        )
        print(
            "  mrdesc stages: "
            + ", ".join(f"{k[:-2]} {v * 1000:.0f} ms ({100 * v / total:.0f}%)" for k, v in stages.items())
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
