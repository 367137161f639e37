"""compute() throughput and memory of MRDesc against SIFT's, VGG's and TFeat's, measured in one run.

    python -m benchmarks.bench_compute [IMAGE] [--keypoints 2000 8000] [--precisions fp32 int8]
        [--variants standard fast] [--weights-dir DIR] [--model NAME=FILE.onnx ...] [--refined] [--sweep]
        [--memory-keypoints 100000] [--json out.json [--overwrite]]

For each keypoint count: descriptors/s and ms per image of every describer (MRDesc in each precision,
SIFT, VGG, and TFeat in torch and in onnxruntime when ``--weights-dir`` has its weights), MRDesc's ratio to
each, and its time split into image conversion, patch sampling (the affine shape estimation within it shown apart) and
inference, each stage timed alone: with onnxruntime both run on one core, and compute() runs as many
chunks of keypoints at once as it has cores, so the shares are of its CPU time. ``--model`` adds MRDesc
with another ONNX file (a candidate network, ``mrdesc-NAME``) to the timings and the split, ``--refined``
the fp32 model with the geometry refiner (``mrdesc-refined``; its split adds ``refinement``). ``--sweep``
also times compute() over batch sizes and thread counts. Peak memory is
measured in a fresh process for MRDesc in each precision and for SIFT (resident-set high-water mark
while describing ``--memory-keypoints`` keypoints, and the mark before, after loading). The machine is
whatever this runs on: compare figures within one run only.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.machine import cpu_description
from benchmarks.report import add_json_arguments, check_json, write_json
from cvmrdesc import MRDescExtractor
from cvmrdesc.cpu import int8_saturates
from cvmrdesc.patches import keypoint_geometry, to_gray_float
from cvmrdesc.runtime import VARIANTS
from train.evaluate.descriptors import vgg_for_sift

# VmHWM (Linux) is the resident high-water mark of this process image; ru_maxrss would also count the
# parent's resident set at fork time.
MEMORY_PROBE = """
import re, sys, cv2, numpy as np
def high_water_kib():
    return int(re.search(r"VmHWM:\\s+(\\d+)", open("/proc/self/status").read()).group(1))
name, count, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(0)
image = rng.integers(0, 256, (2000, 3000), dtype=np.uint8)
x, y = rng.uniform(0, 3000, count), rng.uniform(0, 2000, count)
size, angle = rng.uniform(2, 40, count), rng.uniform(0, 360, count)
keypoints = [cv2.KeyPoint(float(a), float(b), float(c), float(d)) for a, b, c, d in zip(x, y, size, angle)]
if name == "sift":
    describer = cv2.SIFT_create()
else:
    from cvmrdesc import MRDescExtractor
    backend, precision, variant = sys.argv[4:7]
    describer = MRDescExtractor.create(precision=precision, num_threads=threads, backend=backend, variant=variant)
describer.compute(image[:64, :64].copy(), keypoints[:8])  # loaded and warmed up
before = high_water_kib()
_, descriptors = describer.compute(image, keypoints)
after = high_water_kib()
print(before, after, len(descriptors))
"""


def load_image(path: str | None) -> np.ndarray:
    if path:
        image = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise SystemExit(f"cannot read {path}")
        return image
    from skimage import data

    return cv2.resize(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY), (1024, 1024))


def interleaved_best_times(fns: dict, repeat: int) -> dict[str, float]:
    """Least seconds of each function over ``repeat`` rounds that run every function once in turn, so
    a load that comes and goes (another process, a noisy neighbour) weighs on every describer alike."""
    for fn in fns.values():
        fn()  # warm-up: session start, allocations
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def best_time(fn, repeat: int) -> float:
    """Least seconds of ``fn`` over ``repeat`` runs, after a warm-up."""
    return interleaved_best_times({"fn": fn}, repeat)["fn"]


def stage_split(extractor: MRDescExtractor, image: np.ndarray, keypoints, repeat: int) -> dict:
    """Seconds for each stage of compute(), each alone on the threads one of compute()'s workers has
    (onnxruntime: one core; OpenVINO: its own); ``shape_s`` is the part of ``sampling_s`` spent estimating
    affine shapes."""
    geometry = keypoint_geometry(keypoints)
    gray = to_gray_float(image)
    patches = extractor.patch_sampler(gray)(geometry)
    stages = {
        "conversion_s": best_time(lambda: (to_gray_float(image), keypoint_geometry(keypoints)), repeat),
        "sampling_s": best_time(lambda: extractor.patch_sampler(gray)(geometry), repeat),
        "shape_s": best_time(lambda: extractor.patch_sampler(gray).affine_shapes(geometry), repeat),
        "inference_s": best_time(lambda: extractor.session.run_batched(patches, extractor.batch_size), repeat),
    }
    if extractor.refiner is not None:
        shapes = extractor.patch_sampler(gray).affine_shapes(geometry)
        refine = extractor.refiner.refine
        stages["refinement_s"] = best_time(lambda: refine(extractor.refiner.sampler(gray), geometry, shapes), repeat)
    return stages


def sweep(image: np.ndarray, keypoints, precision: str, repeat: int) -> list[dict]:
    """compute() descriptors/s over batch sizes and thread counts, timed in interleaved rounds (a sequential
    sweep on a shared host once ranked batch 256 with 4 and above 16 and 32, 1.3x apart)."""
    settings = [(threads, batch) for threads in (1, 2) for batch in (4, 8, 16, 32, 64, 128, 256)]
    extractors = {
        setting: MRDescExtractor.create(precision=precision, num_threads=setting[0], batch_size=setting[1])
        for setting in settings
    }
    seconds = interleaved_best_times(
        {setting: lambda e=extractor: e.compute(image, keypoints) for setting, extractor in extractors.items()}, repeat
    )
    rows = []
    for (threads, batch), time_s in seconds.items():
        rate = len(keypoints) / time_s
        rows.append({"threads": threads, "batch_size": batch, "descriptors_per_s": rate})
        print(f"  sweep {precision}: threads {threads}, batch {batch:4d}: {rate:,.0f} descriptors/s")
    return rows


def peak_memory(name: str, count: int, threads: int, shipped: tuple[str, str, str] = ()) -> dict:
    """Resident-set high-water marks (MiB) of a fresh process: after loading, and after describing.
    ``shipped``: the (backend, precision, variant) of an MRDesc model; SIFT without."""
    command = [sys.executable, "-c", MEMORY_PROBE, name, str(count), str(threads), *shipped]
    out = subprocess.run(command, capture_output=True, text=True, check=True).stdout.split()
    before, after, described = int(out[0]) / 1024, int(out[1]) / 1024, int(out[2])
    return {"loaded_mib": before, "peak_mib": after, "increase_mib": after - before, "described": described}


def shipped_models(args) -> dict[str, tuple[str, str, str]]:
    """``{name: (backend, precision, variant)}``: ``mrdesc-PRECISION`` for onnxruntime and
    ``mrdesc-openvino-PRECISION`` for OpenVINO, ``mrdesc-fast-...`` likewise for the fast network."""
    models = {}
    for variant in args.variants:
        stem = VARIANTS[variant]
        models |= {f"{stem}-{p}": ("onnxruntime", p, variant) for p in args.precisions}
        models |= {f"{stem}-openvino-{p}": ("openvino", p, variant) for p in args.openvino}
    return models


def candidate_models(values: list[str], taken: list[str]) -> dict[str, str]:
    """``{"mrdesc-NAME": FILE}`` from ``--model NAME=FILE`` values; a SystemExit naming a value that is
    malformed, names a missing file, or repeats a name (of ``taken``, the shipped ones, or another)."""
    models: dict[str, str] = {}
    for value in values:
        name, _, path = value.partition("=")
        if not name or not path:
            raise SystemExit(f"--model {value}: expected NAME=FILE.onnx")
        if f"mrdesc-{name}" in [*taken, *models]:
            raise SystemExit(f"--model {value}: the name {name!r} is taken; choose another")
        if not Path(path).is_file():
            raise SystemExit(f"--model {value}: no such file {path}")
        models[f"mrdesc-{name}"] = path
    return models


def describers(args, candidates: dict[str, str]) -> dict:
    found = {}
    for name, (backend, precision, variant) in shipped_models(args).items():
        found[name] = MRDescExtractor.create(
            precision=precision, num_threads=args.threads, backend=backend, variant=variant
        )
    if args.refined:
        found["mrdesc-refined"] = MRDescExtractor.create(
            precision="fp32", num_threads=args.threads, refine_geometry=True
        )
    for name, path in candidates.items():
        found[name] = MRDescExtractor(model_path=path, num_threads=args.threads)
    found["sift"] = cv2.SIFT_create()
    found["vgg"] = vgg_for_sift()
    if args.weights_dir:
        from train.evaluate.descriptors import make
        from train.evaluate.tfeat_onnx import OnnxTFeat

        tfeat = make("tfeat", weights_dir=args.weights_dir)
        found["tfeat"] = ComputeAdapter(tfeat)
        found["tfeat-onnx"] = ComputeAdapter(OnnxTFeat(tfeat, args.threads))
    return found


class ComputeAdapter:
    """``compute(image, keypoints)`` around a ``describe(image, keypoints) -> descriptors`` function."""

    def __init__(self, describe):
        self.describe = describe

    def compute(self, image: np.ndarray, keypoints) -> tuple:
        return keypoints, self.describe(image, keypoints)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("image", nargs="?", help="a photograph (default: scikit-image's astronaut at 1024x1024)")
    parser.add_argument("--keypoints", type=int, nargs="+", default=[2000, 8000])
    parser.add_argument("--precisions", nargs="+", default=["fp32", "int8"], choices=["fp32", "fp16", "int8"])
    parser.add_argument(
        "--openvino", nargs="*", default=[], choices=["auto", "fp32", "int8"], help="also MRDesc on OpenVINO"
    )
    parser.add_argument(
        "--variants", nargs="+", default=["standard"], choices=VARIANTS, help="shipped networks to time"
    )
    parser.add_argument(
        "--weights-dir", help="folder with tfeat-liberty.params (TFeat in torch and onnxruntime; needs [train])"
    )
    parser.add_argument(
        "--model", action="append", default=[], metavar="NAME=FILE", help="also MRDesc with this ONNX file"
    )
    parser.add_argument(
        "--refined", action="store_true", help="also MRDesc fp32 with the geometry refiner (mrdesc-refined)"
    )
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="MRDesc's and OpenCV's threads (0 = all cores)")
    parser.add_argument("--sweep", action="store_true", help="also time compute() over batch sizes and threads")
    parser.add_argument("--memory-keypoints", type=int, default=100_000, help="0 skips the memory probe")
    add_json_arguments(parser)
    args = parser.parse_args()
    check_json(args, parser)
    if args.threads:
        cv2.setNumThreads(args.threads)
    candidates = candidate_models(args.model, list(shipped_models(args)))
    image = load_image(args.image)
    found = describers(args, candidates)
    mrdesc = [name for name in found if name.startswith("mrdesc")]
    first = found[mrdesc[0]]
    report = {
        "machine": cpu_description(),
        "image_shape": list(image.shape),
        "model": first.model_info.version,
        "candidates": {
            name: {"file": file, "version": found[name].model_info.version} for name, file in candidates.items()
        },
        "providers": first.providers,
        "runs": [],
    }
    print(f"CPU: {report['machine']}")
    print(f"image {image.shape[1]}x{image.shape[0]}, providers {first.providers}")
    if "int8" in args.precisions and int8_saturates():
        report["int8_unfused"] = True
        print("int8 runs unfused here (onnxruntime's fused int8 kernels saturate on this CPU): not the fused speed")
    for n in args.keypoints:
        keypoints = cv2.SIFT_create(n).detect(image, None)[:n]
        row = {"keypoints": len(keypoints)}
        runs = {name: (lambda d=describer, k=keypoints: d.compute(image, k)) for name, describer in found.items()}
        for name, seconds in interleaved_best_times(runs, args.repeat).items():
            row[name] = {"ms_per_image": seconds * 1000, "descriptors_per_s": len(keypoints) / seconds}
        rate = {name: row[name]["descriptors_per_s"] for name in found}
        print(f"{len(keypoints)} keypoints:")
        for name, value in rate.items():
            print(f"  {name:21s} {value:9,.0f} descriptors/s  {row[name]['ms_per_image']:7.1f} ms/image")
        for name in mrdesc:
            ratios = {other: rate[name] / rate[other] for other in rate if not other.startswith("mrdesc")}
            stages = stage_split(found[name], image, keypoints, args.repeat)
            total = sum(v for k, v in stages.items() if k != "shape_s")  # the shape estimate is part of sampling
            row[name].update(ratios={f"to_{k}": v for k, v in ratios.items()}, stages=stages)
            print(f"  {name} / " + ", ".join(f"{k} = {v:.2f}" for k, v in ratios.items()))
            print(
                f"  {name} stages: "
                + ", ".join(f"{k[:-2]} {v * 1000:.1f} ms ({100 * v / total:.0f}%)" for k, v in stages.items())
            )
        report["runs"].append(row)
    if args.sweep:
        keypoints = cv2.SIFT_create(args.keypoints[-1]).detect(image, None)[: args.keypoints[-1]]
        report["sweep"] = {p: sweep(image, keypoints, p, args.repeat) for p in args.precisions}
    if args.memory_keypoints:
        report["memory"] = {}
        for name, shipped in [*shipped_models(args).items(), ("sift", ())]:
            report["memory"][name] = memory = peak_memory(name, args.memory_keypoints, args.threads, shipped)
            print(
                f"memory, {memory['described']:,} keypoints, {name}: peak {memory['peak_mib']:.0f} MiB "
                f"(loaded {memory['loaded_mib']:.0f} MiB, +{memory['increase_mib']:.0f} MiB while describing)"
            )
    write_json(args, report)


if __name__ == "__main__":
    main()
