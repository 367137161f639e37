"""Training the geometry refiner: its pair targets, and the command end to end on bundled photos."""

import re

import cv2
import numpy as np
import pytest
from skimage import data

import cvmrdesc
from cvmrdesc.files import OutputExistsError
from cvmrdesc.patches import PatchSampler, to_gray_float
from cvmrdesc.refiner import REFINER_FILE, GeometryRefiner
from tests.helpers import train_command, warp_about_centre
from train.checkpoint import load_weights
from train.data.single_image import detect
from train.export import read_metadata
from train.geometry import project
from train.refiner import (
    MAX_ANISOTROPY,
    REFINER_SUPPORT,
    _photo_pairs,
    frame_mismatch,
    keypoint_pairs,
    patch_frames,
)
from train.refiner_net import REFINER_PATCH


def _exact_view(photo: np.ndarray, angle: float, scale: float) -> tuple:
    """A rotated and scaled view, and the photo's SIFT keypoints mapped into it exactly."""
    H = warp_about_centre(photo.shape, angle, scale)
    view = cv2.warpPerspective(photo, H, photo.shape[::-1], flags=cv2.INTER_LINEAR)
    source = detect(cv2.SIFT_create(300), photo).astype(np.float64)
    inside = np.all((project(H, source[:, :2]) > 60) & (project(H, source[:, :2]) < 450), axis=1)
    source = source[inside]
    warped = np.c_[project(H, source[:, :2]), source[:, 2] * scale, (source[:, 3] + angle) % 360]
    return H, view, source, warped


def test_keypoint_pairs_pair_each_keypoint_with_its_exact_image(photo):
    H, _, source, warped = _exact_view(photo, 30.0, 1.2)
    i, j, J = keypoint_pairs(source, warped, H)
    assert len(i) == len(source)
    np.testing.assert_array_equal(i, j)  # SIFT's repeated keypoints told apart by their angle
    np.testing.assert_allclose(np.sqrt(np.abs(np.linalg.det(J))), 1.2, rtol=1e-3)


def test_frame_mismatch_is_nil_for_exactly_mapped_keypoints_and_undoes_a_turn(photo):
    H, view, source, warped = _exact_view(photo, 30.0, 1.2)
    i, j, J = keypoint_pairs(source, warped, H)

    def mismatch(second: np.ndarray, cap: float) -> tuple:
        samplers = [
            PatchSampler(to_gray_float(im), REFINER_SUPPORT, REFINER_PATCH, max_anisotropy=cap) for im in (photo, view)
        ]
        return frame_mismatch(patch_frames(samplers[0], source[i])[2], patch_frames(samplers[1], second)[2], J)

    turn, log_size = mismatch(warped[j], MAX_ANISOTROPY)
    assert np.median(np.abs(np.degrees(turn))) < 2.0 and np.median(np.abs(log_size)) < 0.02
    off = warped[j].copy()
    off[:, 2] *= 1.1  # the second keypoint too large and turned 20 degrees further: its correction must undo it
    off[:, 3] = (off[:, 3] + 20.0) % 360
    turn, log_size = mismatch(off, 1.0)  # round regions: the normalised frame turns as the image does
    np.testing.assert_allclose(np.degrees(turn), -20.0, atol=0.5)
    np.testing.assert_allclose(log_size, -np.log(1.1), atol=0.01)
    turn, _ = mismatch(off, MAX_ANISOTROPY)  # affine regions: by less or more, but always back
    assert (np.degrees(turn) < 0).mean() > 0.95


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("photos")
    for name in ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry"):
        cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(getattr(data, name)(), cv2.COLOR_RGB2BGR))
    return folder


def test_training_pairs_are_cut_with_the_shape_iterations_asked_for(photos):
    path = str(photos / "astronaut.png")
    one, three = (_photo_pairs((0, path, 7, 45.0, 0.35, 20, iterations)) for iterations in (1, 3))
    assert set(one) == set(three) and one["turn"].shape == three["turn"].shape  # the same keypoint pairs
    np.testing.assert_array_equal(one["turns1"], three["turns1"])  # and augmentations
    assert (one["patches1"] != three["patches1"]).mean() > 0.1  # cut with other affine shapes


def test_refiner_command_trains_exports_resumes_and_refuses_an_existing_output(photos, tmp_path, capsys, photo):
    out = tmp_path / "run"
    options = ["--out", out, "--minutes", "0.05", "--processes", "1", "--threads", "1"]
    train_command(["refiner", photos, *options])
    printed = capsys.readouterr().out
    assert "keypoint pairs" in printed and f"wrote {out / REFINER_FILE}" in printed
    refiner = GeometryRefiner(out / REFINER_FILE)
    gray = to_gray_float(photo)
    geometry = detect(cv2.SIFT_create(50), photo).astype(np.float64)
    sampler = refiner.sampler(gray)
    assert refiner.refine(sampler, geometry, sampler.affine_shapes(geometry)).shape == geometry.shape
    metadata = read_metadata(out / REFINER_FILE)
    assert metadata["version"] == f"{cvmrdesc.__version__}+dev" and metadata["recipe"] is None
    assert metadata["training"] == {
        "minutes": 0.05,
        "augment_turn": 45.0,
        "augment_log_size": 0.35,
        "lr": 1e-3,
        "width": 1.0,
        "pairs_per_warp": 100,
        "shape_iterations": 3,
        "seed": 7,
        "photos": photos.name,
        "init_sha256": None,
    }
    assert metadata["training_steps"] >= 1 and metadata["training_pairs"] > 100
    assert metadata["shape_iterations"] == refiner.shape_iterations == 3
    with pytest.raises(SystemExit):  # the same run again: nothing left to train, its export kept
        train_command(["refiner", photos, *options])
    assert "exported; a longer --minutes goes on" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a resumed run keeps its options
        train_command(["refiner", photos, *options, "--lr", "5e-4"])
    assert "trained with other lr" in capsys.readouterr().err
    (out / REFINER_FILE).unlink()  # stopped between training and export
    train_command(["refiner", photos, *options])
    printed = capsys.readouterr().out
    assert "keypoint pairs" not in printed and f"wrote {out / REFINER_FILE}" in printed  # exported, no data built
    longer = f"{load_weights(out / 'last.pt')['elapsed'] + 0.05:.3f}"  # past the steps taken, however slow
    train_command(["refiner", photos, *options[:2], "--minutes", longer, "--processes", "1", "--threads", "1"])
    assert "keypoint pairs" in capsys.readouterr().out  # a longer budget: trained on
    assert read_metadata(out / REFINER_FILE)["training"]["minutes"] == float(longer)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("not a run")
    with pytest.raises(OutputExistsError, match="pass --overwrite"):  # a folder that is not a run
        train_command(["refiner", photos, "--out", tmp_path / "other", *options[2:]])


def test_a_wider_refiner_on_fewer_pairs_runs_in_the_runtime_and_is_only_continued_at_its_width(
    photos, tmp_path, capsys, photo
):
    options = ["--minutes", "0.05", "--processes", "1", "--threads", "1"]
    narrow = ["--pairs-per-warp", "5", "--shape-iterations", "1"]
    train_command(["refiner", photos, "--out", tmp_path / "narrow", *options, *narrow])
    fewer = read_metadata(tmp_path / "narrow" / REFINER_FILE)["training_pairs"]
    one = GeometryRefiner(tmp_path / "narrow" / REFINER_FILE)  # reads the shapes it was trained on
    assert one.shape_iterations == one.sampler(to_gray_float(photo)).shape_iterations == 1
    train_command(["refiner", photos, "--out", tmp_path / "wide", *options, "--width", "1.5"])
    wide = tmp_path / "wide" / REFINER_FILE
    metadata = read_metadata(wide)
    assert metadata["training"]["width"] == 1.5 and fewer < metadata["training_pairs"]
    weights = load_weights(wide.with_name("last.pt"))["model"]
    channels = [weights[f"features.{3 * k}.weight"].shape[0] for k in range(5)]
    assert channels == [24, 24, 48, 48, 96]  # 16, 16, 32, 32, 64 at width 1
    assert fewer <= 5 * 2 * len(list(photos.iterdir()))  # two warps a photo
    refiner = GeometryRefiner(wide)
    geometry = detect(cv2.SIFT_create(50), photo).astype(np.float64)
    sampler = refiner.sampler(to_gray_float(photo))
    refined = refiner.refine(sampler, geometry, sampler.affine_shapes(geometry))
    assert refined.shape == geometry.shape and np.isfinite(refined).all()
    capsys.readouterr()
    with pytest.raises(SystemExit):
        train_command(["refiner", photos, "--out", tmp_path / "next", *options, "--init", wide.with_name("last.pt")])
    assert "a refiner of --width 1.5, this run's is 1.0" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--minutes", "0"], "--minutes must be > 0"),
        (["--width", "0"], "--width must be > 0"),
        (["--width", "inf"], "--width must be > 0"),
        (["--pairs-per-warp", "0"], "--pairs-per-warp must be > 0"),
        (["--shape-iterations", "0"], "--shape-iterations must be >= 1"),
        (["--init", "/nonexistent/x.pt"], "--init: /nonexistent/x.pt: no such file"),
    ],
)
def test_bad_refiner_options_are_named_before_any_work(photos, tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit):
        train_command(["refiner", photos, "--out", tmp_path / "run", *argv])
    assert re.search(message, capsys.readouterr().err)
