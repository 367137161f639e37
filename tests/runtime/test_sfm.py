"""The COLMAP pipeline of cvmrdesc.sfm: hloc files, resumable extraction, matching, mapping, CLI, Ray."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest

from cvmrdesc import MRDescExtractor, runtime, sfm
from cvmrdesc.cli import main
from cvmrdesc.distributed import CHUNKS_PER_WORKER, PAIRS_PER_CHUNK, chunk_size
from cvmrdesc.features_io import (
    Features,
    ResumableH5,
    match_arrays,
    names_to_pair,
    read_config,
    read_datasets,
    read_features,
    read_matches,
)
from cvmrdesc.files import OutputBusyError, OutputExistsError
from cvmrdesc.matching import mutual_nearest
from tests.helpers import REPO, render_corner_scene

FEW = {"extract": {"num_keypoints": 800}}


@pytest.fixture(scope="module")
def corner(tmp_path_factory):
    """Six rendered views of textured walls (known to reconstruct), in corner/images."""
    folder = tmp_path_factory.mktemp("scene") / "corner"
    render_corner_scene(folder)
    return folder / "images"


def test_features_round_trip_in_hlocs_layout(tmp_path, photo):
    keypoints = cv2.SIFT_create(50).detect(photo, None)
    descriptors = np.random.default_rng(0).random((len(keypoints), 128), np.float32)
    features = Features.from_keypoints(keypoints, descriptors, photo.shape)
    with ResumableH5(tmp_path / "f.h5", {"a": 1}) as store:
        store.add([("sub/img.png", features.to_arrays(), "stamp")])
    with h5py.File(tmp_path / "f.h5") as f:  # read as hloc reads it
        group = f["sub"]["img.png"]
        assert group["keypoints"].shape == (len(keypoints), 2) and group["descriptors"].shape == (128, len(keypoints))
        assert group["scores"].shape == (len(keypoints),) and list(group["image_size"]) == [512, 512]
    back = read_features(tmp_path / "f.h5", "sub/img.png")
    assert np.array_equal(back.descriptors, descriptors) and np.array_equal(back.keypoints, features.keypoints)
    rebuilt = back.to_keypoints()
    assert [(k.pt, k.size, k.angle) for k in rebuilt] == [(k.pt, k.size, k.angle) for k in keypoints]
    with pytest.raises(KeyError, match="no features of 'other.png'"):
        read_features(tmp_path / "f.h5", "other.png")


def test_matches_layout_and_either_order(tmp_path):
    found = np.array([[0, 3], [2, 1], [4, 0]])
    with ResumableH5(tmp_path / "m.h5", {}) as store:
        store.add([(names_to_pair("a/x.png", "b.png"), match_arrays(found, 6), "")])
    with h5py.File(tmp_path / "m.h5") as f:
        assert list(f["a-x.png"]["b.png"]["matches0"]) == [3, -1, 1, -1, 0, -1]
    assert np.array_equal(read_matches(tmp_path / "m.h5", "a/x.png", "b.png"), found)
    assert np.array_equal(read_matches(tmp_path / "m.h5", "b.png", "a/x.png"), [[0, 4], [1, 2], [3, 0]])


CRASHING_RUN = """
import os, sys, json, numpy as np
from cvmrdesc.features_io import ResumableH5
store = ResumableH5(sys.argv[1], json.loads(sys.argv[2]), overwrite=sys.argv[4] == "overwrite")
for groups in json.loads(sys.argv[3]):
    store.add([(key, {"x": np.arange(n)}, stamp) for key, n, stamp in groups])
os._exit(3)  # killed before close: the lock goes with the process, the parts stay
"""


def crashing_run(path, config: dict, batches: list, overwrite: bool = False) -> None:
    """A run in another process that adds ``batches`` of ``(key, length, stamp)`` groups, then dies."""
    argv = [str(path), json.dumps(config), json.dumps(batches), "overwrite" if overwrite else "resume"]
    done = subprocess.run([sys.executable, "-c", CRASHING_RUN, *argv], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 3, done.stderr


def test_store_resumes_after_a_crash_and_refuses_other_settings(tmp_path):
    path = tmp_path / "f.h5"
    crashing_run(path, {"keypoints": 100}, [[["one", 3, "s1"]], [["two", 4, "s2"], ["2b", 2, "s2b"]]])
    parts = tmp_path / "f.h5.parts"
    (parts / ".half.partial-x.npz").write_bytes(b"cut")  # a part that was being written
    assert not path.exists()
    resumed = ResumableH5(path, {"keypoints": 100})
    assert resumed.stamps == {"one": "s1", "two": "s2", "2b": "s2b"}
    resumed.add([("three", {"x": np.arange(5)}, "s3")])
    resumed.close()
    with h5py.File(path) as f:
        assert sorted(f) == ["2b", "one", "three", "two"] and list(f["three"]["x"]) == list(range(5))
    assert not parts.exists()
    with ResumableH5(path, {"keypoints": 100}) as store:
        assert store.stamps["three"] == "s3"
    with pytest.raises(OutputExistsError, match="other settings"):
        ResumableH5(path, {"keypoints": 200})
    with ResumableH5(path, {"keypoints": 200}, overwrite=True) as fresh:
        assert "one" not in fresh
    crashing_run(path, {"keypoints": 200}, [[["four", 1, ""]]], overwrite=True)  # a fresh run that dies too
    again = ResumableH5(path, {"keypoints": 200})  # is resumed without --overwrite
    assert set(again.stamps) == {"four"}
    again.close()
    with h5py.File(path) as f:
        assert sorted(f) == ["four"]


def test_one_writer_at_a_time_and_the_file_is_free_again_after_close_or_an_error(tmp_path):
    path = tmp_path / "f.h5"
    first = ResumableH5(path, {"keypoints": 100})
    with pytest.raises(OutputBusyError, match="f.h5 is being written by another run"):
        ResumableH5(path, {"keypoints": 100})
    other = subprocess.run(
        [sys.executable, "-c", f"from cvmrdesc.features_io import ResumableH5; ResumableH5({str(path)!r}, {{}})"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert other.returncode != 0 and "OutputBusyError" in other.stderr  # another process too
    first.add([("one", {"x": np.arange(3)}, "")])
    first.close()
    with pytest.raises(RuntimeError), ResumableH5(path, {"keypoints": 100}) as store:
        store.add([("two", {"x": np.arange(2)}, "")])
        raise RuntimeError("the run fails")
    with ResumableH5(path, {"keypoints": 100}) as store:  # free again, and resumes the failed run's part
        assert set(store.stamps) == {"one", "two"} and (tmp_path / ".f.h5.lock").is_file()
    assert not (tmp_path / ".f.h5.lock").exists()  # no lock file left beside the output
    with pytest.raises(OutputExistsError):
        ResumableH5(path, {"keypoints": 200})  # refused at the start: the lock goes with the refusal
    ResumableH5(path, {"keypoints": 100}).close()


def test_a_failed_start_leaves_nothing_that_blocks_other_settings(tmp_path):
    ResumableH5(tmp_path / "f.h5", {"keypoints": 100})  # opened, nothing added: the run failed early
    assert not (tmp_path / "f.h5.parts").exists()
    ResumableH5(tmp_path / "f.h5", {"keypoints": 200})


def test_extract_skips_truncated_images_and_resumes(tmp_path, corner, monkeypatch):
    images = tmp_path / "images"
    shutil.copytree(corner, images)
    good = (images / "0000.png").read_bytes()
    (images / "cut.png").write_bytes(good[: len(good) // 2])
    described = []
    original = sfm.ImageDescriber.__call__

    def failing(self, path):
        if len(described) == 3:
            raise RuntimeError("killed")
        described.append(path.name)
        return original(self, path)

    monkeypatch.setattr(sfm.ImageDescriber, "__call__", failing)
    with pytest.raises(RuntimeError, match="killed"):
        sfm.extract(images, tmp_path / "features.h5", FEW, progress=False)
    monkeypatch.setattr(
        sfm.ImageDescriber, "__call__", lambda self, path: (described.append(path.name), original(self, path))[1]
    )
    names, skipped = sfm.extract(images, tmp_path / "features.h5", FEW, progress=False)
    assert len(described) == 7  # 3 before the crash, then the other 3 and the truncated one, once each
    assert names == [f"{k:04d}.png" for k in range(6)] and [e.path.name for e in skipped] == ["cut.png"]
    with h5py.File(tmp_path / "features.h5") as f:
        assert sorted(f) == names


def test_image_pairs():
    names = ["a", "b", "c", "d"]
    assert len(sfm.image_pairs(names, "exhaustive")) == 6
    assert sfm.image_pairs(names, "sequential:1") == [("a", "b"), ("b", "c"), ("c", "d")]
    with pytest.raises(ValueError, match="positive N"):
        sfm.image_pairs(names, "sequential:0")
    with pytest.raises(ValueError, match="none of them"):
        sfm.image_pairs(names, "nearby")


def test_pairs_file(tmp_path):
    (tmp_path / "pairs.txt").write_text("a b\n# comment\n\nc d\n")
    assert sfm.image_pairs(["a", "b", "c", "d"], tmp_path / "pairs.txt") == [("a", "b"), ("c", "d")]
    (tmp_path / "pairs.txt").write_text("a b\na e\n")
    with pytest.raises(ValueError, match="pairs.txt:2: 'a e'"):
        sfm.image_pairs(["a", "b"], tmp_path / "pairs.txt")


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"extract": {"num_keypoints": 0}}, "num_keypoints"),
        ({"extract": {"colour": True}}, "unknown extract options"),
        ({"extract": {"variant": "tiny"}}, "variant must be one of"),
        ({"extract": {"refine_geometry": "yes"}}, "refine_geometry must be True or False"),
        ({"extract": {"hypotheses": 1}}, "hypotheses must be True or False"),
        ({"extract": {"hypotheses": True}}, "hypotheses needs refine_geometry"),
        ({"extract": {"two_regions": "yes"}}, "two_regions must be True or False"),
        ({"extract": {"refine_geometry": True, "hypotheses": True, "two_regions": True}}, "affine regions only"),
        ({"reconstruct": {"camera_model": "FISHY"}}, "camera_model"),
        ({"reconstruct": {"mapper": "magic"}}, "mapper"),
        ({"reconstruct": {"camera_params": "500,320,240"}}, r"has 3 values; SIMPLE_RADIAL takes 4 \(f, cx, cy, k\)"),
        ({"reconstruct": {"camera_params": "500,320,240,nan"}}, "must be finite"),
        ({"reconstruct": {"camera_params": "f=500,320,240,0"}}, "comma-separated numbers"),
        ({"reconstruct": {"camera_params": "5_00,320,240,0"}}, "COLMAP does not read these as numbers"),
        ({"reconstruct": {"camera_params": 500}}, "must be a string"),
        ({"reconstruct": {"camera_model": "PINHOLE", "camera_params": "500,0,320,240"}}, "focal lengths"),
        ({"reconstruct": {"fixed_intrinsics": True}}, "fixed_intrinsics needs camera_params"),
        ({"reconstruct": {"fixed_intrinsics": "yes"}}, "fixed_intrinsics must be True or False"),
        ({"match": {"ratio": 1.5}}, "ratio"),
        ({"mapping": {}}, "unknown configuration step"),
    ],
)
def test_bad_configuration_is_refused_before_work(overrides, message):
    with pytest.raises(ValueError, match=message):
        sfm.merge_conf(overrides)


def test_reconstruct_rendered_scene(tmp_path, corner):
    model, summary = sfm.reconstruct(corner, tmp_path / "out", FEW, progress=False)
    assert summary.registered == summary.images == 6 and summary.verified_pairs == 15
    assert summary.points > 300 and summary.mean_track_length > 2 and summary.mean_reprojection_error < 1.0
    written = pycolmap.Reconstruction(tmp_path / "out" / "sparse" / "0")
    assert written.num_reg_images() == 6 and written.num_points3D() == model.num_points3D()
    assert len(written.cameras) == 6  # one camera per image
    assert {c.model.name for c in written.cameras.values()} == {"SIMPLE_RADIAL"}
    assert (tmp_path / "out" / "database.db").is_file()
    with pytest.raises(OutputExistsError, match="--overwrite"):
        sfm.reconstruct(corner, tmp_path / "out", FEW, progress=False)


def test_colmap_keypoints_follow_opencvs_conventions(photo):
    """COLMAP's SIFT and OpenCV's find many of the same blobs: converted, those agree in position (up to
    OpenCV's 0.25 px upsampling offset), size and angle, so MRDesc cuts the patches it was trained on."""
    colmap = sfm.ColmapSift(4000, 0.02).detect(photo)
    opencv = cv2.SIFT_create(4000, contrastThreshold=0.02).detect(photo, None)
    a = np.array([(*k.pt, k.size, k.angle) for k in colmap])
    b = np.array([(*k.pt, k.size, k.angle) for k in opencv])
    distance = np.linalg.norm(a[:, None, :2] - b[None, :, :2] + 0.25, axis=-1)
    nearest = distance.argmin(1)
    both = distance[np.arange(len(a)), nearest] < 0.2
    assert both.sum() > 300
    size_ratio = b[nearest[both], 2] / a[both, 2]
    turn = (b[nearest[both], 3] - a[both, 3] + 180) % 360 - 180
    assert 0.95 < np.median(size_ratio) < 1.05
    assert np.median(np.abs(turn)) < 5


def test_colmap_keypoints_respect_the_mask_and_the_count(photo):
    detector = sfm.ColmapSift(500, 0.02)
    everywhere = detector.detect(photo)
    mask = np.zeros_like(photo)
    mask[:, :256] = 1
    left = detector.detect(photo, mask)
    assert 500 <= len(everywhere) <= 1000  # up to two orientations per point, as COLMAP keeps them
    assert 0 < len(left) < len(everywhere) and all(k.pt[0] < 256 for k in left)


def test_colmaps_own_extraction_at_the_detectors_options_finds_the_detectors_keypoints(tmp_path, photo):
    """bench_reconstruct's same-detector baselines: COLMAP's pipeline given ``colmap_sift_options`` detects the
    blobs that ``ColmapSift`` at the same cap and threshold gives MRDesc."""
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "photo.png"), photo)
    options = sfm.colmap_sift_options(500, 0.01)
    assert options.sift.max_num_features == 500 and options.sift.peak_threshold == pytest.approx(0.01 / 3)
    database = tmp_path / "database.db"
    pycolmap.extract_features(database, tmp_path / "images", extraction_options=options, device=pycolmap.Device.cpu)
    with pycolmap.Database.open(database) as db:
        colmaps = db.read_keypoints(db.read_all_images()[0].image_id)[:, :2] - sfm.COLMAP_PIXEL_OFFSET
    ours = np.array([k.pt for k in sfm.ColmapSift(500, 0.01).detect(photo)])
    assert len(colmaps) == len(ours)  # COLMAP's defaults give 2.2x as many here
    nearest = np.linalg.norm(ours[:, None] - colmaps[None], axis=-1).min(1)
    assert np.mean(nearest < 0.01) > 0.99  # all of them when written


def test_reconstruct_on_opencvs_sift_keypoints(tmp_path, corner):
    conf = {"extract": {"num_keypoints": 800, "detector": "sift", "contrast_threshold": 0.02}}
    _, summary = sfm.reconstruct(corner, tmp_path / "out", conf, progress=False)
    assert summary.registered == 6 and summary.points > 300 and summary.mean_reprojection_error < 1.0


def test_colmap_keypoints_of_colour_images_and_a_mask_of_another_size(photo):
    detector = sfm.ColmapSift(500, 0.02)
    grey = [(k.pt, k.size) for k in detector.detect(photo)]
    assert [(k.pt, k.size) for k in detector.detect(cv2.cvtColor(photo, cv2.COLOR_GRAY2BGR))] == grey
    with pytest.raises(ValueError, match="mask is"):
        detector.detect(photo, np.ones((100, 100), np.uint8))


def extracted_two_of(corner: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A folder with the first two images of ``corner``, and its features file at the defaults (FEW)."""
    images = tmp_path / "images"
    images.mkdir()
    for source in sorted(corner.iterdir())[:2]:
        shutil.copy(source, images / source.name)
    features = tmp_path / "features.h5"
    sfm.extract(images, features, FEW, progress=False)
    return images, features


def test_auto_precision_of_an_extended_file_stays_the_recorded_one(tmp_path, corner, monkeypatch):
    images, features = extracted_two_of(corner, tmp_path)
    begun = json.loads(read_config(features))["precision"]
    other = "int8" if begun == "fp32" else "fp32"
    monkeypatch.setattr(runtime, "fastest_cpu_precision", lambda options, providers, variant: other)
    third = sorted(corner.iterdir())[2]
    shutil.copy(third, images / third.name)
    names, _ = sfm.extract(images, features, FEW, progress=False)  # timing now says otherwise
    assert len(names) == 3 and json.loads(read_config(features))["precision"] == begun
    sfm.extract(images, tmp_path / "fresh.h5", FEW, progress=False)
    assert json.loads(read_config(tmp_path / "fresh.h5"))["precision"] == other


def test_a_features_file_is_extended_only_by_its_own_network(tmp_path, corner):
    images, features = extracted_two_of(corner, tmp_path)
    recorded = json.loads(read_config(features))
    assert "variant" not in recorded and recorded["model"] == MRDescExtractor(precision="fp32").model_info.version
    fast = {"extract": {**FEW["extract"], "variant": "fast"}}
    with pytest.raises(OutputExistsError, match="other settings"):  # the model version differs
        sfm.extract(images, features, fast, progress=False)
    sfm.extract(images, tmp_path / "fast.h5", fast, progress=False)
    assert json.loads(read_config(tmp_path / "fast.h5"))["model"].startswith("fast-")


def test_refined_features_record_the_refiner_and_keep_other_files_apart(tmp_path, corner):
    images, features = extracted_two_of(corner, tmp_path)
    refined_conf = {"extract": {**FEW["extract"], "refine_geometry": True}}
    with pytest.raises(OutputExistsError, match="other settings"):  # made without the refiner
        sfm.extract(images, features, refined_conf, progress=False)
    sfm.extract(images, tmp_path / "refined.h5", refined_conf, progress=False)
    recorded = json.loads(read_config(tmp_path / "refined.h5"))
    assert recorded["refiner"] == MRDescExtractor(refine_geometry=True).refiner.version
    assert "refiner" not in json.loads(read_config(features))
    with pytest.raises(OutputExistsError, match="other settings"):  # and the other way round
        sfm.extract(images, tmp_path / "refined.h5", FEW, progress=False)
    name = sorted(p.name for p in images.iterdir())[0]
    plain, refined = (read_features(path, name).to_keypoints() for path in (features, tmp_path / "refined.h5"))
    assert [k.pt for k in plain] == [k.pt for k in refined]  # the same detections, other angles and sizes
    assert np.mean([abs(a.size - b.size) > 1e-3 * a.size for a, b in zip(plain, refined)]) > 0.9


def test_two_geometries_a_keypoint_are_stored_beside_hlocs_descriptors_and_matched_by_the_nearer(tmp_path, corner):
    images, plain = extracted_two_of(corner, tmp_path)
    conf = {"extract": {**FEW["extract"], "refine_geometry": True, "hypotheses": True}}
    refined_conf = {"extract": {**conf["extract"], "hypotheses": False}}
    sfm.extract(images, tmp_path / "refined.h5", refined_conf, progress=False)
    with pytest.raises(OutputExistsError, match="other settings"):  # a refined file is not extended so
        sfm.extract(images, tmp_path / "refined.h5", conf, progress=False)
    sfm.extract(images, tmp_path / "hyp.h5", conf, progress=False)
    assert json.loads(read_config(tmp_path / "hyp.h5"))["hypotheses"] is True
    assert "hypotheses" not in json.loads(read_config(tmp_path / "refined.h5"))
    a, b = sorted(p.name for p in images.iterdir())
    features = {name: read_features(tmp_path / "hyp.h5", name) for name in (a, b)}
    refined = read_features(tmp_path / "refined.h5", a)
    first = features[a]
    assert first.hypotheses.shape == (len(first.keypoints), 2, 128) and read_features(plain, a).hypotheses is None
    np.testing.assert_array_equal(first.descriptors, first.hypotheses[:, 1])  # what hloc's matchers read
    for field in ("keypoints", "sizes", "angles"):  # the refined keypoints, as compute() gives them
        np.testing.assert_array_equal(getattr(first, field), getattr(refined, field))
    shown = refined.descriptors.any(axis=1)  # where the refined region shows nothing, the detected row stands
    np.testing.assert_allclose(first.hypotheses[shown, 1], refined.descriptors[shown], atol=1e-5)
    np.testing.assert_allclose(first.hypotheses[:, 0], read_features(plain, a).descriptors, atol=1e-5)
    sfm.match(tmp_path / "hyp.h5", tmp_path / "matches.h5", progress=False)
    want = mutual_nearest(features[a].hypotheses, features[b].hypotheses)
    np.testing.assert_array_equal(read_matches(tmp_path / "matches.h5", a, b), want)
    assert not np.array_equal(want, mutual_nearest(features[a].descriptors, features[b].descriptors))


def test_two_regions_store_256_columns_and_keep_other_files_apart(tmp_path, corner):
    images, plain = extracted_two_of(corner, tmp_path)
    conf = {"extract": {**FEW["extract"], "two_regions": True}}
    with pytest.raises(OutputExistsError, match="other settings"):  # made with affine regions alone
        sfm.extract(images, plain, conf, progress=False)
    sfm.extract(images, tmp_path / "two.h5", conf, progress=False)
    assert json.loads(read_config(tmp_path / "two.h5"))["two_regions"] is True
    assert "two_regions" not in json.loads(read_config(plain))
    a, b = sorted(p.name for p in images.iterdir())
    two, one = read_features(tmp_path / "two.h5", a), read_features(plain, a)
    np.testing.assert_array_equal(two.keypoints, one.keypoints)
    assert two.descriptors.shape == (len(one.keypoints), 256)
    np.testing.assert_allclose(two.descriptors[:, :128] * np.sqrt(2), one.descriptors, atol=1e-5)
    sfm.match(tmp_path / "two.h5", tmp_path / "matches.h5", progress=False)
    want = mutual_nearest(two.descriptors, read_features(tmp_path / "two.h5", b).descriptors)
    np.testing.assert_array_equal(read_matches(tmp_path / "matches.h5", a, b), want)


def test_reconstruct_global_single_camera(tmp_path, corner):
    conf = {**FEW, "reconstruct": {"mapper": "global", "camera_mode": "single"}}
    model, summary = sfm.reconstruct(corner, tmp_path / "out", conf, progress=False)
    assert summary.registered == 6 and summary.points > 300 and len(model.cameras) == 1


def test_known_intrinsics_are_kept_or_refined(tmp_path, corner, capsys):
    """The rendering's K (focal length 500 px, principal point (320, 240) in OpenCV's convention)."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    assert sfm.pinhole_params(K) == "500.0,500.0,320.5,240.5"
    known = ["--camera-model", "PINHOLE", "--camera-mode", "single", "--num-keypoints", "800", "--quiet"]
    out = tmp_path / "fixed"
    wrong = "550,550,320.5,240.5"  # 10% off
    assert (
        main(["reconstruct", str(corner), "--out", str(out), *known, "--camera-params", wrong, "--fixed-intrinsics"])
        == 0
    )
    assert "registered 6/6 images" in capsys.readouterr().out
    (camera,) = pycolmap.Reconstruction(out / "sparse" / "0").cameras.values()
    np.testing.assert_array_equal(camera.params, [550, 550, 320.5, 240.5])  # kept, wrong as it is
    with pycolmap.Database.open(out / "database.db") as database:
        assert database.read_all_cameras()[0].has_prior_focal_length  # verification used it
    conf = {**FEW, "reconstruct": {"camera_model": "PINHOLE", "camera_mode": "single", "camera_params": wrong}}
    model, summary = sfm.reconstruct(corner, tmp_path / "refined", conf, progress=False)
    (camera,) = model.cameras.values()
    assert summary.registered == 6 and abs(camera.focal_length_x - 500) < 5 and abs(camera.focal_length_y - 500) < 5
    np.testing.assert_array_equal(camera.params[2:], [320.5, 240.5])  # COLMAP keeps the principal point


def test_camera_params_reach_every_camera_of_a_database(tmp_path, corner):
    names = sorted(p.name for p in corner.iterdir())[:2]
    keypoints = {name: np.zeros((0, 2), np.float32) for name in names}
    params = "510.0,320.5,240.5,0.01"
    sfm.write_database(tmp_path / "database.db", corner, keypoints, {}, camera_params=params)  # a camera per image
    with pycolmap.Database.open(tmp_path / "database.db") as database:
        cameras = database.read_all_cameras()
    assert len(cameras) == 2 and all(camera.has_prior_focal_length for camera in cameras)
    for camera in cameras:
        np.testing.assert_array_equal(camera.params, [510, 320.5, 240.5, 0.01])
    with pytest.raises(ValueError, match="has 3 values"):  # named, not COLMAP's bare failed check
        sfm.write_database(tmp_path / "other.db", corner, keypoints, {}, camera_params="510,320.5,240.5")
    with pytest.raises(ValueError, match="without skew"):
        sfm.pinhole_params(np.array([[500.0, 1, 320], [0, 500, 240], [0, 0, 1]]))


def test_cli(tmp_path, corner, capsys):
    assert main(["reconstruct", str(corner), "--out", str(tmp_path / "out"), "--num-keypoints", "800", "--quiet"]) == 0
    assert "registered 6/6 images" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        main(["reconstruct", str(corner), "--out", str(tmp_path / "out"), "--quiet"])
    assert exit_info.value.code == 2 and "pass --overwrite" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["extract", str(tmp_path / "missing"), "--out", str(tmp_path / "f.h5"), "--quiet"])
    assert "image folder not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:  # the option reaches the conf, checked before any work
        main(["extract", str(corner), "--out", str(tmp_path / "h.h5"), "--hypotheses", "--quiet"])
    assert exit_info.value.code == 2 and "hypotheses needs refine_geometry" in capsys.readouterr().err
    assert not (tmp_path / "h.h5").exists()
    two = tmp_path / "two"
    two.mkdir()
    for source in sorted(corner.iterdir())[:2]:
        shutil.copy(source, two / source.name)
    argv = ["extract", str(two), "--out", str(tmp_path / "h.h5"), "--refine-geometry", "--hypotheses", "--quiet"]
    assert main([*argv, "--num-keypoints", "300"]) == 0
    stored = read_features(tmp_path / "h.h5", sorted(os.listdir(two))[0])
    assert stored.hypotheses.shape == (len(stored.keypoints), 2, 128)
    features = tmp_path / "out" / "features.h5"
    assert main(["match", str(features), "--out", str(tmp_path / "seq.h5"), "--pairs", "sequential:2", "--quiet"]) == 0
    assert "9 image pairs in the file" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("pairs", "workers", "size"), [(0, 2, 1), (1, 2, 1), (5, 2, 1), (55, 2, 7), (55, 1, 14), (100_000, 2, 256)]
)
def test_ray_chunks_keep_every_worker_busy(pairs, workers, size):
    assert chunk_size(pairs, workers) == size
    chunks = -(-pairs // size)
    assert pairs == 0 or chunks >= min(pairs, CHUNKS_PER_WORKER * workers) or size == PAIRS_PER_CHUNK


def test_ray_engine_gives_the_local_engines_files(tmp_path, corner):
    ray = pytest.importorskip("ray")
    # address="local": a fresh 2-CPU instance of its own, even where another Ray cluster runs on the machine
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        for engine in ("local", "ray"):
            sfm.extract(corner, tmp_path / engine / "features.h5", FEW, engine=engine, progress=False)
            sfm.match(
                tmp_path / engine / "features.h5", tmp_path / engine / "matches.h5", engine=engine, progress=False
            )
            refined, two = {"extract": {**FEW["extract"], "refine_geometry": True}}, sorted(os.listdir(corner))[:2]
            sfm.extract(corner, tmp_path / engine / "refined.h5", refined, names=two, engine=engine, progress=False)
            hypotheses = {"extract": {**refined["extract"], "hypotheses": True}}
            sfm.extract(corner, tmp_path / engine / "hyp.h5", hypotheses, names=two, engine=engine, progress=False)
    finally:
        ray.shutdown()
    for name in ("features.h5", "matches.h5", "refined.h5", "hyp.h5"):  # the workers refine as the local engine does
        local, remote = read_datasets(tmp_path / "local" / name), read_datasets(tmp_path / "ray" / name)
        assert local.keys() == remote.keys() and len(local) > 0
        assert all(np.array_equal(local[k], remote[k]) for k in local)


def test_flat_16_bit_and_rotated_images(tmp_path, photo):
    images = tmp_path / "images"
    images.mkdir()
    assert cv2.imwrite(str(images / "flat.png"), np.full((64, 64), 90, np.uint8))
    assert cv2.imwrite(str(images / "deep.png"), photo.astype(np.uint16) * 16)  # 12-bit data
    jpeg = cv2.imencode(".jpg", photo[:, :400])[1].tobytes()
    (images / "turned.jpg").write_bytes(jpeg[:2] + exif_orientation(6) + jpeg[2:])
    assert cv2.imread(str(images / "turned.jpg")).shape[:2] == (400, 512)  # OpenCV turns it by default
    sfm.extract(images, tmp_path / "f.h5", FEW, progress=False)
    assert len(read_features(tmp_path / "f.h5", "flat.png").keypoints) == 0
    assert len(read_features(tmp_path / "f.h5", "deep.png").keypoints) > 500
    assert read_features(tmp_path / "f.h5", "turned.jpg").image_size == (400, 512)  # as COLMAP reads it


def exif_orientation(value: int) -> bytes:
    """An APP1 segment with an EXIF block holding only the Orientation tag."""
    tiff = b"II*\x00" + (8).to_bytes(4, "little") + (1).to_bytes(2, "little")
    tiff += (0x0112).to_bytes(2, "little") + (3).to_bytes(2, "little") + (1).to_bytes(4, "little")
    tiff += value.to_bytes(2, "little") + b"\x00\x00" + (0).to_bytes(4, "little")
    body = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body


def test_a_changed_image_is_described_and_matched_again(tmp_path, corner):
    images = tmp_path / "images"
    shutil.copytree(corner, images)
    features, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    sfm.extract(images, features, FEW, progress=False)
    sfm.match(features, matches, progress=False)
    before = read_matches(matches, "0000.png", "0001.png")
    turned = cv2.rotate(cv2.imread(str(images / "0001.png")), cv2.ROTATE_180)
    assert cv2.imwrite(str(images / "0001.png"), turned)
    sfm.extract(images, features, FEW, progress=False)
    sfm.match(features, matches, progress=False)
    after = read_matches(matches, "0000.png", "0001.png")
    fresh = mutual_nearest(
        read_features(features, "0000.png").descriptors, read_features(features, "0001.png").descriptors
    )
    assert not np.array_equal(before, after) and np.array_equal(after, fresh)


def test_pairs_file_in_both_orders_and_names_with_spaces(tmp_path, corner):
    assert sfm.image_pairs(["a", "b"], write(tmp_path / "p.txt", "a b\nb a\n")) == [("a", "b")]
    with pytest.raises(ValueError, match="different"):
        sfm.image_pairs(["a", "b"], write(tmp_path / "p.txt", "a a\n"))
    images = tmp_path / "images"
    shutil.copytree(corner, images)
    (images / "0000.png").rename(images / "my photo.png")
    with pytest.raises(ValueError, match="white space"):
        sfm.reconstruct(images, tmp_path / "out", FEW, progress=False)


def write(path, text):
    path.write_text(text)
    return path


def test_no_model_is_an_error_and_leaves_the_output_as_it_was(tmp_path, photo):
    images = tmp_path / "images"
    images.mkdir()
    for name, image in (("a.png", photo), ("b.png", cv2.rotate(photo, cv2.ROTATE_90_CLOCKWISE)[::-1])):
        assert cv2.imwrite(str(images / name), image)
    with pytest.raises(ValueError, match="no model written"):
        sfm.reconstruct(images, tmp_path / "out", FEW, progress=False)
    assert not (tmp_path / "out" / "sparse").exists() and not (tmp_path / "out" / "database.db").exists()


def test_outputs_are_readable_by_others(tmp_path, corner):
    sfm.reconstruct(corner, tmp_path / "out", FEW, progress=False)
    assert (tmp_path / "out" / "sparse").stat().st_mode & 0o055 == 0o055 & ~_umask()


def _umask() -> int:
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_help_shows_the_pipeline_defaults_without_pycolmap_installed():
    code = (
        "import sys; sys.modules['pycolmap'] = None\n"  # an import of pycolmap now fails
        "from cvmrdesc.cli import _parser\n"
        "for step in ('extract', 'match', 'reconstruct'):\n"
        "    try:\n"
        "        _parser().parse_args([step, '--help'])\n"
        "    except SystemExit:\n"
        "        pass\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    shown, conf = " ".join(done.stdout.split()), sfm.DEFAULT_CONF
    for value in (*conf["extract"].values(), *conf["match"].values(), *conf["reconstruct"].values()):
        assert value is None or f"(default {value}" in shown


def test_incremental_mapping_runs_without_the_structure_less_fallback(tmp_path, monkeypatch):
    """pycolmap 4.2.1's structure-less fallback re-registered two of lund's images in turn for 13 minutes
    (docs/MODEL.md, Training data): the mapper every pipeline shares must leave it off."""
    seen = {}

    def mapping(database_path, image_dir, models_dir, options):
        seen["options"] = options
        return {}

    monkeypatch.setattr(pycolmap, "incremental_mapping", mapping)
    model = sfm.map_images(tmp_path / "database.db", tmp_path, tmp_path, "incremental", seed=3)
    assert model.num_reg_images() == 0  # no model: an empty reconstruction, not None
    assert seen["options"].structure_less_registration_fallback is False
    assert seen["options"].random_seed == 3
