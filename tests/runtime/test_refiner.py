"""The geometry refiner at runtime: what it corrects, how the extractor uses it, and its errors."""

import shutil

import cv2
import numpy as np
import pytest

from cvmrdesc import MRDescExtractor
from cvmrdesc.matching import mutual_nearest
from cvmrdesc.patches import keypoint_geometry, normalised_angles, tilt_stretches, to_gray_float
from cvmrdesc.refiner import GeometryRefiner
from cvmrdesc.runtime import default_model_path, model_metadata
from train.recipes import RECIPES


@pytest.fixture(scope="module")
def refiner() -> GeometryRefiner:
    """The shipped refiner applying its network's whole correction (gains 1), whose properties are tested."""
    whole = GeometryRefiner()
    whole.turn_gain = whole.size_gain = 1.0
    return whole


@pytest.fixture(scope="module")
def keypoints(photo) -> tuple:
    return cv2.SIFT_create(400).detect(photo, None)


def _refined(refiner: GeometryRefiner, photo: np.ndarray, geometry: np.ndarray) -> np.ndarray:
    gray = to_gray_float(photo)
    sampler = refiner.sampler(gray)
    return refiner.refine(sampler, geometry, sampler.affine_shapes(geometry))


def test_the_shipped_refiner_reads_the_region_of_its_training_and_applies_part_of_its_correction():
    shipped = GeometryRefiner()
    assert (shipped.support, shipped.patch_size, shipped.max_anisotropy, shipped.shape_iterations) == (6.0, 32, 3.0, 1)
    assert (shipped.turn_gain, shipped.size_gain) == (0.5, 0.75)  # chosen on validation (train.refiner)
    metadata = model_metadata(shipped.session)
    assert metadata["stages"] == RECIPES[metadata["recipe"]].commands() and metadata["version"] == "1.1"


def test_gains_scale_the_networks_turn_and_log_size(refiner, photo, keypoints):
    geometry = keypoint_geometry(keypoints)
    whole = _refined(refiner, photo, geometry)
    shipped = GeometryRefiner()
    part = _refined(shipped, photo, geometry)
    shapes = refiner.sampler(to_gray_float(photo)).affine_shapes(geometry)
    turns = [normalised_angles(np.deg2rad(g[:, 3]), shapes) for g in (geometry, whole, part)]
    gaps = [(t - turns[0] + np.pi) % (2 * np.pi) - np.pi for t in turns[1:]]
    np.testing.assert_allclose(gaps[1], shipped.turn_gain * gaps[0], atol=1e-6)
    np.testing.assert_allclose(np.log(part[:, 2] / geometry[:, 2]), 0.75 * np.log(whole[:, 2] / geometry[:, 2]))


def test_refine_undoes_a_turn_of_the_keypoint_angle(refiner, photo, keypoints):
    # trained to make its corrections covariant: a keypoint turned by 10 degrees is turned back
    geometry = keypoint_geometry(keypoints)
    turned = geometry.copy()
    turned[:, 3] = (turned[:, 3] + 10.0) % 360
    gap = (_refined(refiner, photo, turned)[:, 3] - _refined(refiner, photo, geometry)[:, 3] + 180) % 360 - 180
    assert np.median(np.abs(gap)) < 5.0  # without the refiner the gap is 10 degrees everywhere
    assert abs(np.median(gap)) < 3.0  # a sign error would double the turn instead of undoing it


def test_refine_undoes_a_change_of_the_keypoint_size(refiner, photo, keypoints):
    geometry = keypoint_geometry(keypoints)
    grown = geometry.copy()
    grown[:, 2] *= 1.25
    ratio = np.log(_refined(refiner, photo, grown)[:, 2] / _refined(refiner, photo, geometry)[:, 2])
    assert abs(np.median(ratio)) < 0.5 * np.log(1.25)  # without the refiner: log 1.25 everywhere


def test_refine_keeps_points_and_returns_angles_in_range(refiner, photo, keypoints):
    geometry = keypoint_geometry(keypoints)
    refined = _refined(refiner, photo, geometry)
    np.testing.assert_array_equal(refined[:, :2], geometry[:, :2])
    assert ((refined[:, 3] >= 0) & (refined[:, 3] < 360)).all()
    assert ((refined[:, 2] >= geometry[:, 2] / 2.01) & (refined[:, 2] <= geometry[:, 2] * 2.01)).all()
    assert _refined(refiner, photo, geometry[:0]).shape == (0, 4)


def test_refine_gives_each_keypoint_the_same_row_in_batches_as_alone(refiner, photo, keypoints):
    from cvmrdesc.refiner import BATCH_SIZE

    geometry = keypoint_geometry(keypoints)[: 2 * BATCH_SIZE + 5]  # two whole batches and a short one
    together = _refined(refiner, photo, geometry)
    alone = np.concatenate([_refined(refiner, photo, geometry[k : k + 1]) for k in (0, BATCH_SIZE, len(geometry) - 1)])
    np.testing.assert_allclose(together[[0, BATCH_SIZE, len(geometry) - 1]], alone, rtol=1e-5, atol=1e-4)
    assert not np.allclose(together[1:, 2:], geometry[1:, 2:])  # the refiner did change them


def test_compute_with_refine_geometry_returns_refined_keypoints_in_order(photo, keypoints):
    plain = MRDescExtractor(precision="fp32", num_threads=2)
    refining = MRDescExtractor(precision="fp32", num_threads=2, refine_geometry=True)
    outside = cv2.KeyPoint(-500.0, -500.0, 2.0, 10.0)  # a region that shows nothing: left as it is, zero row
    given = (*keypoints, outside)
    kept, plain_desc = plain.compute(photo, given)
    refined, desc = refining.compute(photo, given)
    assert len(refined) == len(given) and desc.shape == plain_desc.shape
    assert [k.pt for k in refined] == [k.pt for k in given]
    assert refined[-1] is outside and not desc[-1].any()
    changed = np.array([(r.size, r.angle) != (k.size, k.angle) for r, k in zip(refined[:-1], keypoints)])
    assert changed.mean() > 0.9
    assert kept == given  # the plain extractor's keypoints stay the caller's


def _warp_disagreement(H: np.ndarray, first: tuple, second: tuple) -> tuple[np.ndarray, np.ndarray]:
    """For each keypoint of ``first`` with keypoints of ``second`` within 2 px of its image under ``H``: the
    angle (degrees) between its direction mapped by H's local Jacobian and the nearest of theirs, and the
    absolute log ratio of that one's size to its size mapped by the Jacobian's scale."""
    points = np.float64([k.pt for k in second])
    angles, log_sizes = [], []
    for k in first:
        x, y = k.pt
        w = H[2] @ (x, y, 1.0)
        mapped = (H[:2] @ (x, y, 1.0)) / w
        jacobian = (H[:2, :2] - np.outer(mapped, H[2, :2])) / w
        direction = jacobian @ (np.cos(np.deg2rad(k.angle)), np.sin(np.deg2rad(k.angle)))
        near = np.flatnonzero(np.linalg.norm(points - mapped, axis=1) < 2)
        if len(near):
            gaps = np.abs(
                (np.array([second[i].angle for i in near]) - np.degrees(np.arctan2(*direction[::-1])) + 180) % 360 - 180
            )
            angles.append(gaps.min())
            size = k.size * np.sqrt(abs(np.linalg.det(jacobian)))
            log_sizes.append(abs(np.log(second[near[gaps.argmin()]].size / size)))
    return np.array(angles), np.array(log_sizes)


def test_refined_keypoints_of_two_views_agree_better_with_the_warp_between_them(photo):
    # what it was trained for: independently detected keypoints of a tilted view turned and scaled alike
    from tests.helpers import warp_about_centre

    H = warp_about_centre(photo.shape, 30.0, 0.8, tilt=1.5)
    view = cv2.warpPerspective(photo, H, photo.shape[::-1])
    detector = cv2.SIFT_create(800)
    k1, k2 = detector.detect(photo, None), detector.detect(view, None)
    refining = MRDescExtractor(precision="fp32", num_threads=2, refine_geometry=True)
    (r1, _), (r2, _) = refining.compute(photo, k1), refining.compute(view, k2)
    sift_angles, sift_sizes = _warp_disagreement(H, k1, k2)
    refined_angles, refined_sizes = _warp_disagreement(H, r1, r2)
    assert len(sift_angles) > 100
    assert np.median(refined_angles) < 0.75 * np.median(sift_angles)
    assert np.median(refined_sizes) < 0.85 * np.median(sift_sizes)


@pytest.mark.parametrize(
    ("options", "error", "message"),
    [
        ({"refine_geometry": "yes"}, TypeError, "refine_geometry must be True or False"),
        ({"refiner_path": "x.onnx"}, ValueError, "refiner_path is used with refine_geometry=True only"),
        ({"refine_geometry": True, "oriented": False}, ValueError, "needs oriented=True"),
        ({"refine_geometry": True, "fixed_size": 32.0}, ValueError, "no fixed_size"),
        ({"refine_geometry": True, "max_anisotropy": 1.0}, ValueError, "max_anisotropy 3.0, this extractor's .* 1.0"),
        ({"refine_geometry": True, "shape_iterations": 3}, ValueError, "shape_iterations 1, this extractor's .* 3"),
        ({"refine_geometry": True, "refiner_path": "/nonexistent/r.onnx"}, FileNotFoundError, "/nonexistent/r.onnx"),
    ],
)
def test_bad_refiner_options_are_named(options, error, message):
    with pytest.raises(error, match=message):
        MRDescExtractor(precision="fp32", **options)


@pytest.mark.parametrize(("entry", "value"), [("support", -1.0), ("turn_gain", 2.0), ("patch_size", 48)])
def test_refiner_metadata_out_of_range_or_against_its_graph_is_refused_with_the_file(tmp_path, entry, value):
    from train.export import _write_metadata, read_metadata

    path = tmp_path / "refiner.onnx"
    shutil.copy(GeometryRefiner().path, path)
    _write_metadata(path, {**read_metadata(path), entry: value}, "a refiner with a bad entry")
    with pytest.raises(ValueError, match=f"refiner.onnx: .*{entry if entry != 'patch_size' else '48-pixel'}"):
        GeometryRefiner(path)


def test_compute_refines_the_same_rows_on_any_number_of_threads(photo, keypoints):
    refined = [
        MRDescExtractor(precision="fp32", num_threads=n, batch_size=32, refine_geometry=True).compute(photo, keypoints)
        for n in (1, 2)
    ]
    assert [(k.size, k.angle) for k in refined[0][0]] == [(k.size, k.angle) for k in refined[1][0]]
    np.testing.assert_array_equal(refined[0][1], refined[1][1])
    shipped = GeometryRefiner()
    geometry = keypoint_geometry(keypoints)
    direct = _refined(shipped, photo, geometry)
    np.testing.assert_allclose([(k.size, k.angle) for k in refined[1][0]], direct[:, 2:], atol=1e-4)


def test_a_descriptor_model_is_not_taken_for_a_refiner():
    path = default_model_path("fp32")
    with pytest.raises(ValueError, match=f"{path.name} is not a geometry refiner"):
        GeometryRefiner(path)


def test_a_file_that_is_not_onnx_is_refused_with_its_name(tmp_path):
    path = tmp_path / "refiner.onnx"
    path.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="refiner.onnx is not an ONNX model"):
        GeometryRefiner(path)


def _with_off_image(photo: np.ndarray, keypoints) -> tuple:
    """``keypoints``, then one far outside the image (it shows nothing at any geometry: zero rows), then
    regions just touching the image, some of which show nothing once the refiner shrinks them."""
    outside = cv2.KeyPoint(-500.0, -500.0, 2.0, 10.0)
    height = photo.shape[0]
    edge = [cv2.KeyPoint(x, height / 2, float(s), 0.0) for x in (-10.0, -20.0) for s in np.linspace(1, 8, 60)]
    return (*keypoints, outside, *edge)


def test_hypotheses_are_the_descriptors_at_the_given_and_at_the_refined_geometry(photo, keypoints):
    plain = MRDescExtractor(precision="fp32", num_threads=2)
    refining = MRDescExtractor(precision="fp32", num_threads=2, refine_geometry=True)
    given = _with_off_image(photo, keypoints)
    refined, hypotheses = refining.compute_hypotheses(photo, given, tilts=0)
    assert hypotheses.shape == (len(given), 2, 128) and hypotheses.dtype == np.float32
    np.testing.assert_array_equal(hypotheses[:, 0], plain.compute(photo, given)[1])
    kept, desc = refining.compute(photo, given)
    shown = desc.any(axis=1)
    np.testing.assert_array_equal(hypotheses[shown, 1], desc[shown])
    np.testing.assert_array_equal(hypotheses[~shown, 1], hypotheses[~shown, 0])  # the given geometry's instead
    assert [(k.pt, k.size, k.angle) for k in refined] == [(k.pt, k.size, k.angle) for k in kept]
    assert not hypotheses[len(keypoints)].any()
    lost = hypotheses[~shown, 0].any(axis=1)
    assert lost.any(), "no region that only the refined geometry loses: the test shows nothing"
    with pytest.raises(ValueError, match="needs refine_geometry=True"):
        plain.compute_hypotheses(photo, given)


def test_tilted_hypotheses_are_the_refined_regions_stretched_in_their_normalised_frames(photo, keypoints):
    refining = MRDescExtractor(precision="fp32", num_threads=2, refine_geometry=True)
    given = _with_off_image(photo, keypoints)
    refined, hypotheses = refining.compute_hypotheses(photo, given, tilts=3, tilt=2.5)
    assert hypotheses.shape == (len(given), 5, 128) and hypotheses.dtype == np.float32
    np.testing.assert_array_equal(hypotheses[:, :2], refining.compute_hypotheses(photo, given, tilts=0)[1])
    n = len(keypoints)
    assert not hypotheses[n].any()  # shows nothing at any geometry
    lost = np.flatnonzero(~refining.compute(photo, given)[1].any(axis=1) & hypotheses[:, 0].any(axis=1))
    assert len(lost), "no region that only the refined geometry loses: the test shows nothing"
    np.testing.assert_array_equal(hypotheses[lost, 2:], np.repeat(hypotheses[lost, :1], 3, axis=1))
    sampler = refining.patch_sampler(to_gray_float(photo))
    geometry = keypoint_geometry(refined[:n])
    shapes = sampler.affine_shapes(keypoint_geometry(keypoints))  # estimated at the given sizes, as compute()
    for index, stretch in enumerate(tilt_stretches(2.5, 3)):
        direct = refining.session.run_batched(sampler(geometry, shapes @ stretch), 32)
        np.testing.assert_allclose(hypotheses[:n, 2 + index], direct, atol=1e-4)  # keypoints hold float32
    apart = np.linalg.norm(hypotheses[:n, 2:] - hypotheses[:n, 1:2], axis=2)
    assert np.median(apart) > 0.3  # other patches, not copies of the refined one


def test_tilted_hypotheses_match_more_of_a_view_squeezed_to_a_quarter_of_its_width(photo):
    # beyond the affine shape's cap (axis ratio 3), where only a tilted hypothesis meets the other view's
    # region: 36 correct matches without tilts and 50 with when written; 37 / 52 for 0.5.4, 42 / 51 for 0.5.5
    # and 44 / 51 for 0.5.6, whose regions alone match more of the squeezed view (measured 2026-12-25)
    refining = MRDescExtractor(precision="fp32", num_threads=2, refine_geometry=True)
    squeezed = cv2.resize(photo, (photo.shape[1] // 4, photo.shape[0]), interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(600)
    k1, k2 = sift.detect(photo, None), sift.detect(squeezed, None)
    p1 = np.float32([k.pt for k in k1]) * [0.25, 1.0]  # image 1's points in image 2 (to a pixel)
    p2 = np.float32([k.pt for k in k2])

    def correct(tilts: int) -> int:
        d1, d2 = (refining.compute_hypotheses(image, k, tilts=tilts)[1] for image, k in ((photo, k1), (squeezed, k2)))
        pairs = mutual_nearest(d1, d2)
        return int((np.linalg.norm(p1[pairs[:, 0]] - p2[pairs[:, 1]], axis=1) < 2.0).sum())

    plain, tilted = correct(0), correct(4)
    assert tilted > 1.1 * plain, (plain, tilted)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"tilts": -1}, "tilts must be"),
        ({"tilt": 1.0}, "tilt must be finite and > 1"),
        ({"tilts": 2.5}, "tilts must be"),
    ],
)
def test_bad_tilts_are_refused_by_name(photo, keypoints, options, message):
    refining = MRDescExtractor(precision="fp32", num_threads=1, refine_geometry=True)
    with pytest.raises((TypeError, ValueError), match=message):
        refining.compute_hypotheses(photo, keypoints[:5], **options)


def test_square_regions_take_no_tilts(tmp_path, photo, keypoints):
    from train.export import _write_metadata, read_metadata

    path = tmp_path / "square-refiner.onnx"  # the shipped refiner's network, said to read square regions
    shutil.copy(GeometryRefiner().path, path)
    _write_metadata(path, {**read_metadata(path), "max_anisotropy": 1.0}, "a refiner of square regions")
    square = MRDescExtractor(precision="fp32", num_threads=1, refine_geometry=True, refiner_path=path, max_anisotropy=1)
    with pytest.raises(ValueError, match="max_anisotropy is 1"):
        square.compute_hypotheses(photo, keypoints[:5])
    assert square.compute_hypotheses(photo, keypoints[:5], tilts=0)[1].shape == (5, 2, 128)
