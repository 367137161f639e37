"""The reconstruction benchmark: its metrics on constructed cases, the pipeline on a rendered scene and on Strecha."""

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from cvmrdesc.sfm import adjust_robustly, map_images
from tests.helpers import DATA, look_at, render_corner_scene, strecha_text, train_command, truncated_jpeg
from train.evaluate.descriptors import make
from train.evaluate.reconstruct import (
    ReconstructionReport,
    StrechaCamera,
    pose_errors,
    read_scene,
    read_strecha_camera,
    reconstruct,
    reconstruction_statistics,
    rotation_error_deg,
    shared_intrinsics,
    similarity_alignment,
    spread_table,
)

STRECHA = DATA / "eval" / "strecha"


def rotation(axis: str, degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about the x, y or z axis."""
    vector = np.zeros(3)
    vector["xyz".index(axis)] = np.radians(degrees)
    return cv2.Rodrigues(vector)[0]


def test_similarity_alignment_recovers_known_transform():
    src = np.random.default_rng(0).normal(size=(10, 3))
    R = rotation("z", 40) @ rotation("x", -25)
    t = np.array([1.0, -2.0, 3.0])
    scale, R_found, t_found = similarity_alignment(src, 2.5 * src @ R.T + t)
    assert scale == pytest.approx(2.5, abs=1e-12)
    np.testing.assert_allclose(R_found, R, atol=1e-12)
    np.testing.assert_allclose(t_found, t, atol=1e-12)


def test_similarity_alignment_returns_a_rotation_for_mirrored_points():
    src = np.random.default_rng(1).normal(size=(8, 3))
    _, R, _ = similarity_alignment(src, src * [1, 1, -1])  # best orthogonal fit is a reflection
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_rotation_error_of_known_rotations():
    assert rotation_error_deg(rotation("z", 10), np.eye(3)) == pytest.approx(10)
    assert rotation_error_deg(np.eye(3), np.eye(3)) == 0
    A = rotation("y", 70)
    batch = rotation_error_deg(np.stack([A @ rotation("x", 30), A @ rotation("z", -5)]), np.stack([A, A]))
    np.testing.assert_allclose(batch, [30, 5])


def test_read_strecha_camera(tmp_path):
    K = np.array([[1379.74, 0, 760.345], [0, 1382.08, 503.405], [0, 0, 1]])
    R = rotation("z", 30) @ rotation("x", 100)
    C = np.array([-7.28137, -7.57667, 0.204446])
    path = tmp_path / "0000.jpg.camera"
    path.write_text(strecha_text(K, R, C, 1536, 1024))
    camera = read_strecha_camera(path)
    np.testing.assert_allclose(camera.K, K)
    np.testing.assert_allclose(camera.distortion, [0, 0, 0])
    np.testing.assert_allclose(camera.R, R, atol=1e-12)
    np.testing.assert_allclose(camera.C, C)
    assert (camera.width, camera.height) == (1536, 1024)
    np.testing.assert_allclose(camera.cam_from_world, R.T, atol=1e-12)
    path.write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="expected 9 lines"):
        read_strecha_camera(path)


POINTS = np.array([[0, 0, 0], [1, 0, 0.5], [0, 1, -0.5], [-1, -1, 0.2]])
# corners of a rectangle in the plane y = -6, all four looking at the origin
CENTRES = np.array([[-3, -6, -1], [3, -6, -1], [3, -6, 1], [-3, -6, 1]])


def synthetic_reconstruction(offset: tuple[float, float] = (0, 0)) -> pycolmap.Reconstruction:
    """Four PINHOLE cameras round four points; point 0 is seen by two images, the others by all four.

    Observations are the exact projections, but for the first observation of point 1, moved by ``offset`` pixels.
    """
    camera = pycolmap.Camera(camera_id=1, model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240])
    reconstruction = pycolmap.Reconstruction()
    reconstruction.add_camera_with_trivial_rig(camera)
    for image_id, centre in enumerate(CENTRES, start=1):
        R = look_at(centre, np.zeros(3))
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ centre)
        keypoints = camera.img_from_cam((POINTS - centre) @ R.T)
        if image_id == 1:
            keypoints[1] += offset
        image = pycolmap.Image(name=f"{image_id}.png", keypoints=keypoints, camera_id=1, image_id=image_id)
        reconstruction.add_image_with_trivial_frame(image, pose)
    for index, point in enumerate(POINTS):
        seen_by = (1, 2) if index == 0 else (1, 2, 3, 4)
        reconstruction.add_point3D(point, pycolmap.Track([pycolmap.TrackElement(i, index) for i in seen_by]))
    return reconstruction


def test_reconstruction_statistics_exact_observations():
    statistics = reconstruction_statistics(synthetic_reconstruction())
    assert statistics["num_points"] == 4
    assert statistics["num_observations"] == 14
    assert statistics["mean_track_length"] == pytest.approx(14 / 4)
    assert statistics["mean_reprojection_error_px"] == pytest.approx(0, abs=1e-9)


def test_reconstruction_statistics_one_displaced_observation():
    statistics = reconstruction_statistics(synthetic_reconstruction(offset=(3, 4)))
    assert statistics["mean_reprojection_error_px"] == pytest.approx(5 / 14)  # one 5 px error in 14 observations


def test_reconstruction_statistics_empty():
    statistics = reconstruction_statistics(pycolmap.Reconstruction())
    assert statistics == {
        "num_points": 0,
        "mean_reprojection_error_px": None,
        "num_observations": 0,
        "mean_track_length": None,
    }


def ground_truth_of(reconstruction: pycolmap.Reconstruction, scale: float, R: np.ndarray, t: np.ndarray):
    """Strecha cameras of every image, in a world where x_gt = scale * R @ x + t."""
    return {
        image.name: StrechaCamera(
            K=image.camera.calibration_matrix(),
            distortion=np.zeros(3),
            R=(image.cam_from_world().rotation.matrix() @ R.T).T,
            C=scale * R @ image.projection_center() + t,
            width=640,
            height=480,
        )
        for image in reconstruction.images.values()
    }


def test_pose_errors_vanish_up_to_a_similarity():
    reconstruction = synthetic_reconstruction()
    truth = ground_truth_of(reconstruction, 3.0, rotation("x", 20) @ rotation("z", 50), np.array([5.0, 0, -1]))
    errors = pose_errors(reconstruction, truth)
    assert all(value == pytest.approx(0, abs=1e-9) for value in errors.values())


def test_pose_errors_of_one_turned_camera():
    reconstruction = synthetic_reconstruction()
    truth = ground_truth_of(reconstruction, 1.0, np.eye(3), np.zeros(3))
    truth["1.png"].R = truth["1.png"].R @ rotation("z", 10).T  # the alignment uses centres only: others stay exact
    errors = pose_errors(reconstruction, truth)
    assert errors["rotation_error_mean_deg"] == pytest.approx(10 / 4)
    assert errors["rotation_error_median_deg"] == pytest.approx(0, abs=1e-9)
    assert errors["position_error_mean"] == pytest.approx(0, abs=1e-9)
    # three of the six pairs hold camera 1, each 10 degrees off
    assert errors["relative_rotation_error_mean_deg"] == pytest.approx(10 / 2)
    assert errors["relative_rotation_error_median_deg"] == pytest.approx(5)


def test_pose_errors_of_moved_centres():
    """Centres moved off the rectangle's plane in a saddle (+d, -d, +d, -d): no similarity absorbs any of it."""
    reconstruction = synthetic_reconstruction()
    truth = ground_truth_of(reconstruction, 1.0, np.eye(3), np.zeros(3))
    for name, sign in zip(("1.png", "2.png", "3.png", "4.png"), (1, -1, 1, -1)):
        truth[name].C = truth[name].C + [0, 0.2 * sign, 0]
    errors = pose_errors(reconstruction, truth)
    assert errors["position_error_mean"] == pytest.approx(0.2)
    assert errors["position_error_median"] == pytest.approx(0.2)
    assert errors["rotation_error_mean_deg"] == pytest.approx(0, abs=1e-9)


def test_pose_errors_need_three_cameras():
    reconstruction = synthetic_reconstruction()
    truth = ground_truth_of(reconstruction, 1.0, np.eye(3), np.zeros(3))
    del truth["3.png"], truth["4.png"]
    assert set(pose_errors(reconstruction, truth).values()) == {None}


def test_cli_on_rendered_scene(tmp_path, capsys):
    scene = tmp_path / "corner"
    render_corner_scene(scene)
    train_command(
        [
            "evaluate",
            "reconstruct",
            str(scene),
            "--descriptors",
            "sift",
            "--keypoints",
            "1500",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    table = capsys.readouterr().out
    assert "### corner" in table and "| images registered | 6/6 |" in table
    (result,) = json.loads((tmp_path / "out" / "reconstruct.json").read_text())["results"]
    assert result["num_registered"] == 6 and result["num_verified_pairs"] == 15
    assert result["num_points"] > 300 and result["mean_track_length"] > 2
    assert 0 < result["num_inlier_matches"] <= result["num_putative_matches"]
    assert result["mean_reprojection_error_px"] < 1.0
    assert result["rotation_error_median_deg"] < 0.5
    assert result["position_error_median"] < 0.05  # the cameras stand about 7 units from the corner
    assert (tmp_path / "out" / "work" / "corner" / "sift" / "seed-0" / "database.db").is_file()
    stale = tmp_path / "out" / "work" / "corner" / "sift" / "seed-0" / "sparse" / "1"
    stale.mkdir()  # as an earlier run could leave: a rerun builds every work folder afresh
    command = ["evaluate", "reconstruct", str(scene), "--descriptors", "sift", "--keypoints", "600"]
    with pytest.raises(SystemExit) as exit_info:  # an existing output is refused without --overwrite
        train_command([*command, "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2 and "--overwrite" in capsys.readouterr().err and stale.is_dir()
    train_command([*command, "--out", str(tmp_path / "out"), "--overwrite"])
    assert not stale.exists() and (tmp_path / "out" / "reconstruct.json").is_file()


def test_seeds_map_one_description_each(tmp_path, capsys, monkeypatch):
    import train.evaluate.reconstruct as module

    scene = tmp_path / "corner"
    render_corner_scene(scene, num_views=4)
    described = []
    real = module.describe_scene
    monkeypatch.setattr(module, "describe_scene", lambda *a: described.append(a[2]) or real(*a))
    command = ["evaluate", "reconstruct", str(scene), "--descriptors", "sift", "--keypoints", "800"]
    train_command([*command, "--seeds", "3", "0", "--out", str(tmp_path / "out")])
    printed = capsys.readouterr().out
    assert "| metric | sift, seed 3 | sift, seed 0 |" in printed and "Over seeds 3, 0:" in printed
    assert "| sift | 2 | 4/4 |" in printed
    report = json.loads((tmp_path / "out" / "reconstruct.json").read_text())
    assert [r["seed"] for r in report["results"]] == [3, 0] and report["settings"]["seeds"] == [3, 0]
    assert len(described) == 1  # both seeds map the one description
    for seed in (3, 0):
        assert (tmp_path / "out" / "work" / "corner" / "sift" / f"seed-{seed}" / "database.db").is_file()
    for seeds in (["1", "1"], ["-1"]):
        with pytest.raises(SystemExit) as exit_info:
            train_command([*command, "--seeds", *seeds, "--out", str(tmp_path / "again")])
        assert exit_info.value.code == 2 and "--seeds must be distinct and non-negative" in capsys.readouterr().err


def test_robust_adjustment_discounts_displaced_observations(tmp_path):
    render_corner_scene(tmp_path / "corner")
    reconstruct(tmp_path / "corner", "sift", make("sift"), 1500, tmp_path, known_intrinsics=True)
    _, _, _, truth = read_scene(tmp_path / "corner")

    def displaced() -> pycolmap.Reconstruction:
        """The mapped model with one observation in ten moved 3 px along each axis (the same ones each call)."""
        rng, model = np.random.default_rng(0), reconstruction_of(tmp_path / "sift" / "seed-0")
        for image in model.images.values():
            for point in image.points2D:
                if point.has_point3D() and rng.random() < 0.1:
                    point.xy = point.xy + 3.0 * rng.choice([-1, 1], 2)
        return model

    plain, robust = displaced(), displaced()
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_extra_params = options.refine_principal_point = False
    options.print_summary = False
    pycolmap.bundle_adjustment(plain, options)  # least squares, as COLMAP's mapper ends
    adjust_robustly(robust, 0.5, refine_intrinsics=False)
    assert [c.params.tolist() for c in robust.cameras.values()] == [[500, 500, 320.5, 240.5]]  # K kept
    plain_errors, robust_errors = pose_errors(plain, truth), pose_errors(robust, truth)
    # measured: 0.075 / 0.067 degrees aligned / relative in least squares, 0.051 / 0.024 under the Cauchy loss
    assert robust_errors["rotation_error_mean_deg"] < 0.8 * plain_errors["rotation_error_mean_deg"]
    assert robust_errors["relative_rotation_error_mean_deg"] < 0.5 * plain_errors["relative_rotation_error_mean_deg"]
    with pytest.raises(ValueError, match="loss_scale_px must be finite and > 0"):
        adjust_robustly(robust, 0.0)


def test_cli_robust_loss(tmp_path, capsys):
    render_corner_scene(tmp_path / "corner", num_views=4)
    command = ["evaluate", "reconstruct", str(tmp_path / "corner"), "--descriptors", "sift", "--keypoints", "800"]
    train_command([*command, "--robust-loss", "0.5", "--out", str(tmp_path / "out")])
    assert "(800 SIFT keypoints, Cauchy loss of 0.5 px last)" in capsys.readouterr().out
    report = json.loads((tmp_path / "out" / "reconstruct.json").read_text())
    assert report["settings"]["robust_loss"] == 0.5 and report["results"][0]["num_registered"] == 4
    assert (tmp_path / "out" / "work" / "corner" / "sift" / "seed-0" / "robust" / "points3D.bin").is_file()
    for bad in ("0", "nan"):
        with pytest.raises(SystemExit) as exit_info:
            train_command([*command, "--robust-loss", bad, "--out", str(tmp_path / "again")])
        assert exit_info.value.code == 2 and "--robust-loss must be finite and > 0" in capsys.readouterr().err


def test_spread_table_gives_mean_and_range_over_seeds():
    def run(descriptor, seed, points, rotation, registered=11):
        fields = {f.name: None for f in dataclasses.fields(ReconstructionReport)}
        fields.update(scene="s", descriptor=descriptor, seed=seed, num_images=11, num_registered=registered)
        fields.update(num_points=points, num_inlier_matches=10 * points, rotation_error_mean_deg=rotation)
        return ReconstructionReport(**fields)

    table = spread_table([run("sift", 0, 1000, 0.4), run("sift", 1, 1200, 0.5, 10), run("mrdesc", 0, 2000, None)])
    rows = table.splitlines()
    assert rows[2] == "| sift | 2 | 10/11 | 1,100 (1,000-1,200) | 11,000 (10,000-12,000) | 0.450 (0.400-0.500) | - |"
    assert rows[3] == "| mrdesc | 1 | 11/11 | 2,000 (2,000-2,000) | 20,000 (20,000-20,000) | - | - |"


def test_known_intrinsics_take_out_the_principal_point_bias(tmp_path):
    # the true principal point 30 and 25 px off the image centre, where COLMAP keeps it when it calibrates
    render_corner_scene(tmp_path / "corner", principal_point=(290, 215))
    sift = make("sift")
    reports = {
        known: reconstruct(tmp_path / "corner", "sift", sift, 1500, tmp_path / str(known), known_intrinsics=known)[0]
        for known in (False, True)
    }
    assert all(r.num_registered == 6 for r in reports.values())
    (camera,) = reconstruction_of(tmp_path / "True" / "sift" / "seed-0").cameras.values()
    assert camera.params.tolist() == [500, 500, 290.5, 215.5]  # kept as given, in COLMAP's pixel convention
    database = tmp_path / "True" / "sift" / "seed-0" / "database.db"
    with pycolmap.Database.open(database) as db:
        _, geometries = db.read_two_view_geometries()
    # a known camera makes the verification estimate essential matrices
    assert {g.config for g in geometries} == {pycolmap.TwoViewGeometryConfiguration.CALIBRATED}
    (tmp_path / "global").mkdir()
    model = map_images(database, tmp_path / "corner" / "images", tmp_path / "global", "global", refine_intrinsics=False)
    assert model.num_reg_images() == 6
    assert [c.params.tolist() for c in model.cameras.values()] == [[500, 500, 290.5, 215.5]]
    # measured: 3.97 degrees self-calibrated, 0.057 with the true K
    assert reports[False].rotation_error_mean_deg > 1.0
    assert reports[True].rotation_error_mean_deg < 0.2


def reconstruction_of(work: Path) -> pycolmap.Reconstruction:
    """The one model that :func:`reconstruct` left in its work folder ``work``."""
    (model,) = (work / "sparse").iterdir()
    return pycolmap.Reconstruction(model)


@pytest.mark.parametrize(
    "change, message",
    [
        ({}, None),
        ({"K": np.diag([1000.0, 1000, 1])}, "the K of .*b.camera is not a's"),
        ({"width": 320}, "b.camera is for 320 x 480 px, the image is 640 x 480"),
        ({"distortion": np.array([0.1, 0, 0])}, "b.camera: known intrinsics need zero distortion and skew"),
        ({"K": np.array([[500, 1, 320], [0, 500, 240], [0, 0, 1.0]])}, "b.camera: .* zero distortion and skew"),
    ],
)
def test_shared_intrinsics_check_every_camera(change, message):
    K = np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]])
    camera = StrechaCamera(K, np.zeros(3), np.eye(3), np.zeros(3), 640, 480)
    cameras = {"a": camera, "b": dataclasses.replace(camera, **change)}
    images = dict.fromkeys(cameras, np.zeros((480, 640), np.uint8))
    if message is None:
        assert shared_intrinsics("scene", images, cameras) is K
    else:
        with pytest.raises(ValueError, match=message):
            shared_intrinsics("scene", images, cameras)


def test_known_intrinsics_need_every_camera(tmp_path, capsys, monkeypatch):
    import train.evaluate.reconstruct as module

    render_corner_scene(tmp_path / "corner", num_views=3)
    (tmp_path / "corner" / "cameras" / "0001.png.camera").unlink()
    monkeypatch.setattr(
        module, "make_available", lambda *a, **k: pytest.fail("described before the cameras were checked")
    )
    command = ["evaluate", "reconstruct", str(tmp_path / "corner"), "--descriptors", "sift", "--known-intrinsics"]
    with pytest.raises(SystemExit) as exit_info:
        train_command([*command, "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2 and "0001.png.camera" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.skipif(
    not (STRECHA / "fountain-P11" / "cameras").is_dir(),
    reason=f"Strecha fountain-P11 not found at {STRECHA} (set CVMRDESC_DATA to the data folder)",
)
def test_fountain_sift(tmp_path):
    (report,) = reconstruct(STRECHA / "fountain-P11", "sift", make("sift"), 4000, tmp_path)
    assert report.num_registered == report.num_images == 11
    assert report.num_points > 2000 and report.mean_reprojection_error_px < 1.0
    # the principal point stays at the image centre, 8 px from the true one: about 0.3 degrees of rotation
    assert report.rotation_error_median_deg < 1.0
    assert report.position_error_median < 0.05  # metres, cameras about 10 m from the fountain


@pytest.mark.parametrize("bad", ["unreadable", "truncated", "missing folder"])
def test_cli_stops_on_a_bad_image_or_folder_before_describing(tmp_path, bad, capsys, monkeypatch):
    import train.evaluate.reconstruct as module

    scene = tmp_path / "corner"
    render_corner_scene(scene, num_views=3)
    named = "0001.jpg"
    if bad == "truncated":
        truncated_jpeg(scene / "images" / named, cv2.imread(str(scene / "images" / "0001.png")))
    elif bad == "unreadable":
        (scene / "images" / named).write_bytes(b"not an image")
    else:
        scene, named = tmp_path / "nowhere", "nowhere"
    monkeypatch.setattr(
        module, "make_available", lambda *a, **k: pytest.fail("described before the images were checked")
    )
    with pytest.raises(SystemExit) as exit_info:
        train_command(["evaluate", "reconstruct", str(scene), "--descriptors", "sift", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2 and named in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
