"""The tracking benchmark: every descriptor's tracker in one process, against SIFT's, its figures file kept."""

import json
import subprocess
import sys

from tests.helpers import REPO


def bench(*argv) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "benchmarks.bench_track", "--rounds", "2", "--frames", "8", *map(str, argv)]
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True)


def test_each_descriptor_tracks_beside_sift_and_the_json_is_not_overwritten(tmp_path):
    out = tmp_path / "track.json"
    done = bench("--descriptors", "mrdesc-fast", "--json", out)
    assert done.returncode == 0, done.stderr
    report = json.loads(out.read_text())
    sift, fast = report["descriptors"]["sift"], report["descriptors"]["mrdesc-fast"]
    assert sift["ratio_to_sift"] == 1.0 and len(sift["passes"]) == len(fast["passes"]) == 2
    assert 0 < fast["ratio_to_sift"] and fast["frames_per_s"] > 0
    assert sift["tracked"] == fast["tracked"] == 8  # the target is in view in the first 8 frames
    # SIFT detects and describes in one pass; MRDesc describes SIFT's keypoints, detected apart
    assert sift["ms_per_frame"]["features"] > 0 and sift["ms_per_frame"]["detect"] is None
    assert fast["ms_per_frame"]["features"] > fast["ms_per_frame"]["detect"] > 0
    assert "| mrdesc-fast |" in done.stdout and "| one pass |" in done.stdout and report["cpu"] in done.stdout
    before = out.read_text()
    refused = bench("--descriptors", "mrdesc-fast", "--json", out)
    assert refused.returncode != 0 and "--overwrite" in refused.stderr and out.read_text() == before
    refused = bench("--rounds", "0")
    assert refused.returncode != 0 and "--rounds must be >= 1" in refused.stderr
