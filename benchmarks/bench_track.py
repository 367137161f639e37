"""samples/track.py's frame rate with each descriptor against SIFT's, measured in one process.

    python -m benchmarks.bench_track [--descriptors mrdesc-fast mrdesc] [--rounds 7] [--frames 48]
        [--keypoints 1000] [--json out.json [--overwrite]]

The tracker is track.py's own (:class:`track.PlanarTracker`) on its synthetic default: scikit-image's
coffee photo moving over a textured background, hidden for six of 48 frames. SIFT and every
``--descriptors`` entry each get a tracker; after one warm-up pass, ``--rounds`` rounds run every tracker
over all frames in turn, so a load that comes and goes weighs on all of them alike. Printed per
descriptor: the median frame rate, the median of its per-round ratios to SIFT's, the milliseconds a frame
spends on its features (SIFT's keypoints and the descriptors), of which on detection where that is apart,
and on matching with the homography, and the frames tracked. SIFT's own tracker detects and describes in one
pass (``detectAndCompute``), as SIFT's users do: detect then compute would build its scale space twice.

Why one process: SIFT's detection, the same work in every run, took 26-27 ms a frame in some fresh
processes and 11 ms in others on this machine, with the same frames, depending on what the process had
allocated before (glibc trims and regrows its heap around each detection; docs/RESULTS.md, Speed). Two
runs of track.py then compare allocator states as much as descriptors. track.py now keeps glibc's heap
grown (samples/heap.py), and so does this benchmark; every tracker still detects in the same process, and
the MRDesc trackers' printed detection times show whether they detected alike.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.machine import cpu_description
from benchmarks.report import add_json_arguments, check_json, write_json

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "samples"))
from describers import DESCRIPTORS, in_one_pass  # noqa: E402
from heap import keep_heap_grown  # noqa: E402
from synthetic import bundled_photo, planar_target_video  # noqa: E402
from track import PlanarTracker  # noqa: E402


def timed(function: Callable, stage: str, seconds: dict[str, float]) -> Callable:
    """``function``, adding the seconds each call takes to ``seconds[stage]``."""

    def run(*args: Any) -> Any:
        start = time.perf_counter()
        try:
            return function(*args)
        finally:
            seconds[stage] += time.perf_counter() - start

    return run


class TimedDetector:
    """A detector whose ``detect`` adds its seconds to ``seconds["detect"]``; anything else is forwarded untimed."""

    def __init__(self, detector: Any, seconds: dict[str, float]):
        self.detector, self.detect = detector, timed(detector.detect, "detect", seconds)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.detector, name)


def timed_tracker(reference: np.ndarray, descriptor: str, keypoints: int) -> tuple[PlanarTracker, dict[str, float]]:
    """track.py's tracker for ``descriptor``, its features (and detection, where apart) timed into the seconds:
    ``seconds`` holds a "detect" entry only where the detection runs apart from the description."""
    tracker = PlanarTracker(reference, descriptor, keypoints)
    seconds = {"features": 0.0}
    tracker.features = timed(tracker.features, "features", seconds)
    if not in_one_pass(tracker.detector, tracker.describer):  # SIFT's own pass has no detection apart to time
        seconds["detect"] = 0.0
        tracker.detector = TimedDetector(tracker.detector, seconds)
    return tracker, seconds


def one_pass(tracker: PlanarTracker, seconds: dict[str, float], frames: list[np.ndarray]) -> dict:
    """Frame rate, milliseconds per frame by stage, and frames tracked, of one pass over ``frames``."""
    for stage in seconds:
        seconds[stage] = 0.0
    start = time.perf_counter()
    tracked = sum(H is not None for H, _ in map(tracker, frames))
    total = time.perf_counter() - start
    per_frame = {stage: 1e3 * seconds[stage] / len(frames) for stage in seconds}
    per_frame.setdefault("detect", None)  # one pass (SIFT's own): no detection apart to time
    # knnMatch, ratio test, homography and the loop's own overhead
    per_frame["match"] = 1e3 * total / len(frames) - per_frame["features"]
    return {"frames_per_s": len(frames) / total, "ms_per_frame": per_frame, "tracked": tracked}


def measure(reference: np.ndarray, frames: list[np.ndarray], names: list[str], keypoints: int, rounds: int) -> dict:
    """Per descriptor, the :func:`one_pass` figures of ``rounds`` interleaved rounds, after one warm-up pass each."""
    trackers = {name: timed_tracker(reference, name, keypoints) for name in names}
    for tracker, seconds in trackers.values():
        one_pass(tracker, seconds, frames)
    runs = {name: [] for name in names}
    for _ in range(rounds):
        for name, (tracker, seconds) in trackers.items():
            runs[name].append(one_pass(tracker, seconds, frames))
    return runs


def summary(passes: list[dict], sift_rates: np.ndarray) -> dict:
    """Medians of a descriptor's passes, its frame rate also as the median of per-round ratios to SIFT's."""
    rates = np.array([run["frames_per_s"] for run in passes])
    return {
        "frames_per_s": float(np.median(rates)),
        "ratio_to_sift": float(np.median(rates / sift_rates)),
        "ms_per_frame": {
            stage: None if first is None else float(np.median([run["ms_per_frame"][stage] for run in passes]))
            for stage, first in passes[0]["ms_per_frame"].items()
        },
        "tracked": passes[-1]["tracked"],
        "passes": passes,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    others = [name for name in DESCRIPTORS if name != "sift"]
    parser.add_argument("--descriptors", nargs="+", default=others, choices=others)
    parser.add_argument("--rounds", type=int, default=7, help="timed passes of every tracker (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=48, help="synthetic frames (default: %(default)s)")
    parser.add_argument("--keypoints", type=int, default=1000, help="SIFT keypoints per frame (track.py's default)")
    add_json_arguments(parser)
    args = parser.parse_args()
    for name in ("rounds", "frames", "keypoints"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    check_json(args, parser)

    keep_heap_grown()  # as track.py does
    reference = bundled_photo("coffee")
    frames, _ = planar_target_video(reference, frames=args.frames, hidden=(24, 30))  # track.py's default
    runs = measure(reference, frames, ["sift", *dict.fromkeys(args.descriptors)], args.keypoints, args.rounds)
    report = {"cpu": cpu_description(), "frames": len(frames), "keypoints": args.keypoints, "descriptors": {}}
    print(f"CPU: {report['cpu']}\n{len(frames)} synthetic frames, {args.rounds} rounds, medians (tracked: last round)")
    print("| descriptor | frames/s | ratio to SIFT | features ms | of which detect | match ms | tracked |")
    print("|---|---|---|---|---|---|---|")
    sift_rates = np.array([run["frames_per_s"] for run in runs["sift"]])
    for name, passes in runs.items():
        figures = report["descriptors"][name] = summary(passes, sift_rates)
        ms = figures["ms_per_frame"]
        detect = "one pass" if ms["detect"] is None else f"{ms['detect']:.1f}"
        print(
            f"| {name} | {figures['frames_per_s']:.1f} | {figures['ratio_to_sift']:.2f} | {ms['features']:.1f} | "
            f"{detect} | {ms['match']:.1f} | {figures['tracked']} |"
        )
    write_json(args, report)


if __name__ == "__main__":
    main()
