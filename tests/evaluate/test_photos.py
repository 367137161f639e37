"""``python -m train evaluate photos``: training's validation pairs, scored for any describer."""

import json
import shutil

import cv2
import numpy as np
import pytest
from skimage import data

from cvmrdesc.refiner import GeometryRefiner
from tests.helpers import train_command
from train.export import _write_metadata, read_metadata
from train.training import held_out_warps


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("photos")
    for name in ("astronaut", "coffee", "chelsea", "rocket"):
        cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(getattr(data, name)(), cv2.COLOR_RGB2BGR))
    return folder


def test_held_out_warps_take_every_nth_photo_and_are_fixed_by_the_seed(photos):
    pairs = held_out_warps(photos, 2, 320, 5, seed=3)
    assert len(pairs) == 2  # astronaut and chelsea of four sorted names
    again = held_out_warps(photos, 2, 320, 5, seed=3)
    for (image, warped, H), (_, warped2, H2) in zip(pairs, again):
        assert max(image.shape) == 320
        np.testing.assert_array_equal(warped, warped2)
        np.testing.assert_array_equal(H, H2)
    assert not np.array_equal(held_out_warps(photos, 2, 320, 5, seed=4)[0][2], pairs[0][2])


def test_photos_command_scores_each_describer_and_mrdesc_beats_sift(photos, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["evaluate", "photos", photos, "--descriptors", "sift", "mrdesc", "--holdout-every", "2"]
    train_command([*argv, "--keypoints", "300", "--max-side", "400", "--out", out])
    results = json.loads((out / "results.json").read_text())["results"]
    for name in ("sift", "mrdesc"):
        assert len(results[name]["matching_score"]) == 2 and 0 < results[name]["mean_matching_score"] < 1
    # the validation warps tilt up to 2.5x: the affine-normalised learned descriptor matches more
    assert results["mrdesc"]["mean_matching_score"] > results["sift"]["mean_matching_score"]
    assert "| mrdesc |" in (out / "table.md").read_text() and "| mrdesc |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        train_command([*argv, "--out", out])
    assert "--overwrite" in capsys.readouterr().err


def test_refiner_option_is_the_refiner_mrdesc_refined_runs(photos, tmp_path):
    """A refiner that applies none of its corrections (gains 0) must score exactly as mrdesc alone."""
    still = tmp_path / "still.onnx"
    shutil.copy(GeometryRefiner().path, still)
    gains = {"turn_gain": 0.0, "size_gain": 0.0}
    _write_metadata(still, {**read_metadata(still), **gains}, "a refiner that corrects nothing")
    argv = ["evaluate", "photos", photos, "--holdout-every", "2", "--keypoints", "200", "--max-side", "320"]
    scores = {}
    for name, extra in (("shipped", []), ("still", ["--refiner", still])):
        train_command([*argv, "--descriptors", "mrdesc", "mrdesc-refined", *extra, "--out", tmp_path / name])
        results = json.loads((tmp_path / name / "results.json").read_text())
        assert results["settings"]["refiner"] == (str(still) if extra else None)
        scores[name] = {key: value["matching_score"] for key, value in results["results"].items()}
    assert scores["still"]["mrdesc-refined"] == scores["still"]["mrdesc"] == scores["shipped"]["mrdesc"]
    assert scores["shipped"]["mrdesc-refined"] != scores["shipped"]["mrdesc"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--pairs", "0"], "--pairs must be >= 1"),
        ([], "is not a folder"),
        (["--refiner", "/nonexistent/r.onnx"], "--refiner /nonexistent/r.onnx: no such file"),
        (["--model", "/nonexistent/m.onnx"], "--model /nonexistent/m.onnx: no such file"),
        (
            ["--refiner", str(GeometryRefiner().path), "--descriptors", "mrdesc"],
            "run by mrdesc-refined, mrdesc-hypotheses, mrdesc-tilted only",
        ),
    ],
)
def test_photos_command_names_a_bad_option_or_folder(tmp_path, photos, capsys, argv, message):
    folder = photos if argv[:1] in (["--refiner"], ["--model"]) else tmp_path / "missing"
    with pytest.raises(SystemExit):
        train_command(["evaluate", "photos", folder, *argv])
    assert message in capsys.readouterr().err
