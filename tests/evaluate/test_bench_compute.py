"""The compute() benchmark: a candidate model beside the shipped one, and its figures file never overwritten."""

import json
import subprocess
import sys
from pathlib import Path

import cvmrdesc
from tests.helpers import REPO

SHIPPED = Path(cvmrdesc.__file__).parent / "models" / "mrdesc.onnx"


def bench(*argv) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "benchmarks.bench_compute", "--keypoints", "40", "--repeat", "1"]
    command += ["--precisions", "fp32", "--memory-keypoints", "0", "--threads", "1", *map(str, argv)]
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True)


def test_a_candidate_model_is_timed_beside_the_shipped_one_and_the_json_is_not_overwritten(tmp_path):
    out = tmp_path / "figures.json"
    done = bench("--model", f"same={SHIPPED}", "--json", out)
    assert done.returncode == 0, done.stderr
    report = json.loads(out.read_text())
    assert report["candidates"]["mrdesc-same"]["file"] == str(SHIPPED)
    row = report["runs"][0]
    assert row["keypoints"] == 40
    for name in ("mrdesc-fp32", "mrdesc-same"):
        assert row[name]["descriptors_per_s"] > 0 and row[name]["ratios"]["to_sift"] > 0
        assert "inference_s" in row[name]["stages"]
    before = out.read_text()
    refused = bench("--json", out)
    assert refused.returncode != 0 and "--overwrite" in refused.stderr and out.read_text() == before
    bad = (("nameless", "expected NAME=FILE"), (f"fp32={SHIPPED}", "is taken"), ("x=no.onnx", "no such"))
    for value, message in bad:
        refused = bench("--model", value, "--json", tmp_path / "other.json")
        assert refused.returncode != 0 and message in refused.stderr
    assert not (tmp_path / "other.json").exists()


def test_int8_timings_say_when_int8_runs_unfused():
    from cvmrdesc.cpu import int8_saturates

    done = bench("--precisions", "fp32", "int8")
    assert done.returncode == 0, done.stderr
    assert ("int8 runs unfused here" in done.stdout) == int8_saturates()  # its timing is not the fused kernels'


def test_the_refined_extractor_is_timed_with_its_refinement_stage(tmp_path):
    out = tmp_path / "figures.json"
    done = bench("--refined", "--json", out)
    assert done.returncode == 0, done.stderr
    row = json.loads(out.read_text())["runs"][0]
    assert row["mrdesc-refined"]["stages"]["refinement_s"] > 0 and "refinement_s" not in row["mrdesc-fp32"]["stages"]
    assert "mrdesc-refined stages:" in done.stdout and "refinement" in done.stdout


def test_tfeat_is_timed_in_torch_and_on_onnxruntime_with_the_ratios_to_each(tmp_path):
    import torch

    from train.evaluate.tfeat import TFeat

    torch.save(TFeat().state_dict(), tmp_path / "tfeat-liberty.params")
    out = tmp_path / "figures.json"
    done = bench("--weights-dir", tmp_path, "--json", out)
    assert done.returncode == 0, done.stderr
    row = json.loads(out.read_text())["runs"][0]
    for name in ("tfeat", "tfeat-onnx"):
        assert row[name]["descriptors_per_s"] > 0
        assert row["mrdesc-fp32"]["ratios"][f"to_{name}"] > 0
