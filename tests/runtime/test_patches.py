import cv2
import numpy as np
import pytest

from cvmrdesc.patches import (
    PATCH_SIZE,
    PatchSampler,
    image_angles,
    keypoint_geometry,
    normalised_angles,
    rotation_matrices,
    symmetric_eigen,
    tilt_stretches,
    to_gray_float,
)


def test_to_gray_float_depths_and_channels(photo):
    ref = to_gray_float(photo)
    assert ref.dtype == np.float32 and ref.shape == photo.shape and ref.flags.c_contiguous
    assert 0.0 <= ref.min() and ref.max() <= 1.0
    bgr = cv2.cvtColor(photo, cv2.COLOR_GRAY2BGR)
    np.testing.assert_allclose(to_gray_float(bgr), ref, atol=1 / 255)
    np.testing.assert_allclose(to_gray_float(cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA)), ref, atol=1 / 255)
    np.testing.assert_allclose(to_gray_float(photo.astype(np.uint16) * 257), ref, atol=1e-6)
    np.testing.assert_allclose(to_gray_float(photo.astype(np.float32) / 255), ref, atol=1e-6)
    np.testing.assert_allclose(to_gray_float(photo[:, :, None]), ref)
    strided = np.ascontiguousarray(bgr[:, ::-1])[:, ::-1]  # negative strides
    np.testing.assert_allclose(to_gray_float(strided), to_gray_float(bgr))
    np.testing.assert_allclose(to_gray_float(np.repeat(photo, 2, axis=1)[:, ::2]), ref)


@pytest.mark.parametrize(
    "image, error",
    [
        (None, TypeError),
        ([[1, 2], [3, 4]], TypeError),
        (np.zeros((0, 5), np.uint8), ValueError),
        (np.zeros((4,), np.uint8), ValueError),
        (np.zeros((4, 4, 2), np.uint8), ValueError),
        (np.zeros((4, 4, 3, 1), np.uint8), ValueError),
        (np.zeros((4, 4), np.float64), TypeError),
        (np.zeros((4, 4), np.int32), TypeError),
        (np.full((4, 4), np.nan, np.float32), ValueError),
    ],
)
def test_to_gray_float_rejects(image, error):
    with pytest.raises(error):
        to_gray_float(image)


@pytest.mark.parametrize(
    "kp, message",
    [
        ((1.0, 2.0), "cv2.KeyPoint"),
        (cv2.KeyPoint(float("nan"), 2, 3), "NaN"),
        (cv2.KeyPoint(1, float("inf"), 3), "NaN or infinite"),
        (cv2.KeyPoint(1, 2, 0), "size"),
        (cv2.KeyPoint(1, 2, -4), "size"),
    ],
)
def test_keypoint_geometry_rejects(kp, message):
    with pytest.raises((TypeError, ValueError), match=message):
        keypoint_geometry([cv2.KeyPoint(5, 5, 3), kp])


def test_rotation_is_rectified_by_angle(photo):
    """Rotating the image clockwise by 30 degrees and adding 30 to kp.angle gives the same patch."""
    gray = to_gray_float(photo)
    h, w = gray.shape
    A = cv2.getRotationMatrix2D((w / 2, h / 2), -30, 1.0)  # OpenCV's positive angle is counter-clockwise
    rotated = cv2.warpAffine(gray, A, (w, h), flags=cv2.INTER_CUBIC)
    rng = np.random.default_rng(0)
    geo = np.c_[rng.uniform(200, 312, (20, 2)), rng.uniform(3, 6, 20), rng.uniform(0, 360, 20)]
    moved = geo.copy()
    moved[:, :2] = np.c_[geo[:, :2], np.ones(20)] @ A.T
    moved[:, 3] = (geo[:, 3] + 30) % 360
    a, b = PatchSampler(gray, 12)(geo), PatchSampler(rotated, 12)(moved)
    wrong = PatchSampler(rotated, 12)(np.c_[moved[:, :3], (geo[:, 3] - 30) % 360])
    assert np.abs(a - b).mean() < 0.02
    assert np.abs(a - wrong).mean() > 5 * np.abs(a - b).mean()


def test_upright_ignores_angle_and_minus_one_is_upright(photo):
    gray = to_gray_float(photo)
    geo = np.array([[256, 256, 5, 73.0], [256, 256, 5, -1], [256, 256, 5, 0]])
    oriented = PatchSampler(gray, 12)(geo)
    upright = PatchSampler(gray, 12, oriented=False)(geo)
    np.testing.assert_array_equal(oriented[1], oriented[2])
    np.testing.assert_array_equal(upright[0], upright[2])
    assert np.abs(oriented[0] - oriented[2]).mean() > 0.01


def test_translation_and_unit_scale_copy_pixels(photo):
    """At one image pixel per patch pixel, an integer-centred keypoint copies the image block."""
    gray = to_gray_float(photo)
    size = PATCH_SIZE / 10  # support 10 * size = 96 image pixels
    patch = PatchSampler(gray, 10)(np.array([[200.5, 150.5, size, -1]]))[0]  # centre between pixels
    np.testing.assert_allclose(patch, gray[103:199, 153:249], atol=1e-5)


def test_large_support_uses_pyramid_against_aliasing():
    """A fine checkerboard averages to grey at large support instead of aliasing into a pattern."""
    board = (np.indices((800, 800)).sum(0) % 2).astype(np.float32)
    patch = PatchSampler(board, 16)(np.array([[400.3, 400.7, 40.0, -1]]))[0]  # 6.7 image px per patch px
    assert abs(patch.mean() - 0.5) < 0.02 and patch.std() < 0.1


def test_border_is_mirrored_and_finite(photo):
    gray = to_gray_float(photo)
    corner = PatchSampler(gray, 12)(np.array([[0.0, 0.0, 8.0, 45.0], [-50.0, 600.0, 8.0, -1]]))
    assert np.isfinite(corner).all() and corner.std() > 0.01


@pytest.mark.parametrize("max_anisotropy", [1.0, 3.0])
def test_chunking_and_order_do_not_change_patches(photo, max_anisotropy, monkeypatch):
    import cvmrdesc.patches

    gray = to_gray_float(photo)
    rng = np.random.default_rng(1)
    geo = np.c_[rng.uniform(0, 512, (800, 2)), rng.uniform(1, 40, 800), rng.uniform(0, 360, 800)]
    sampler = PatchSampler(gray, 12, max_anisotropy=max_anisotropy)
    all_at_once = sampler(geo)
    assert all_at_once.shape == (800, PATCH_SIZE, PATCH_SIZE) and all_at_once.dtype == np.float32
    np.testing.assert_array_equal(all_at_once[::-1], sampler(geo[::-1]))
    np.testing.assert_array_equal(all_at_once[17:18], sampler(geo[17:18]))
    assert sampler(geo[:0]).shape == (0, PATCH_SIZE, PATCH_SIZE)
    shapes = sampler.affine_shapes(geo)
    np.testing.assert_array_equal(sampler(geo[100:132], shapes[100:132]), all_at_once[100:132])
    monkeypatch.setattr(cvmrdesc.patches, "_SHAPE_CHUNK", 96)  # estimated in 9 chunks
    np.testing.assert_array_equal(sampler.affine_shapes(geo), shapes)


@pytest.mark.parametrize("side", [27, 32])
def test_small_grids_cut_by_remap_match_warp_affine(photo, side, monkeypatch):
    """The shape estimate's grids and the refiner's patches (one remap per pyramid level, split into
    row blocks) hold what one warpAffine per grid cuts, to float32 rounding of the coordinates."""
    import cvmrdesc.patches

    sampler = PatchSampler(to_gray_float(photo), 12)
    rng = np.random.default_rng(2)
    n = 300
    x, y = rng.uniform(-20, 530, (2, n))
    linear = rng.normal(0, 1, (n, 2, 2)) * rng.uniform(0.2, 12, (n, 1, 1))  # pyramid levels 0 to 3
    monkeypatch.setattr(cvmrdesc.patches, "_REMAP_ROWS", 70)
    remapped = sampler._warp(x, y, linear, side)
    monkeypatch.setattr(cvmrdesc.patches, "_REMAP_SIDE", 0)
    np.testing.assert_allclose(remapped, sampler._warp(x, y, linear, side), rtol=0, atol=1e-4)
    assert len(sampler._levels) >= 3


def test_symmetric_eigen_matches_numpy():
    rng = np.random.default_rng(3)
    root = rng.normal(size=(500, 2, 2))
    spd = root @ root.transpose(0, 2, 1) + 1e-3 * np.eye(2)
    spd[:3] = [np.diag([2.0, 2.0]), np.diag([1.0, 5.0]), [[1.0, 0.999999], [0.999999, 1.0]]]  # round, ill-conditioned
    values, vectors = symmetric_eigen(spd)
    np.testing.assert_allclose(values, np.linalg.eigvalsh(spd)[:, ::-1], rtol=1e-9)
    np.testing.assert_allclose(vectors @ vectors.transpose(0, 2, 1), np.tile(np.eye(2), (500, 1, 1)), atol=1e-12)
    rebuilt = (vectors * values[:, None, :]) @ vectors.transpose(0, 2, 1)
    np.testing.assert_allclose(rebuilt, spd, rtol=0, atol=1e-12 * np.abs(spd).max())


def _blob(width: float, height: float, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """A dark elliptical Gaussian blob (axes ``width``, ``height`` px as sigmas, major axis turned by
    ``degrees`` clockwise on screen) and its centre."""
    yy, xx = np.mgrid[0:200, 0:200].astype(np.float64) - 100.0
    t = np.deg2rad(degrees)
    u, v = np.cos(t) * xx + np.sin(t) * yy, -np.sin(t) * xx + np.cos(t) * yy
    blob = 1 - 0.8 * np.exp(-0.5 * ((u / width) ** 2 + (v / height) ** 2))
    return blob.astype(np.float32), np.array([100.0, 100.0])


@pytest.mark.parametrize("degrees", [0.0, 35.0, 120.0])
def test_affine_shape_recovers_an_elliptical_blob(degrees):
    """The shape of an elliptical blob is its ellipse: axis ratio and major direction, area kept."""
    image, centre = _blob(8.0, 4.0, degrees)
    geometry = np.array([[*centre, 2 * np.sqrt(8.0 * 4.0), -1]])  # size = 2 sigma of the equal-area disc
    shape = PatchSampler(image, 9, max_anisotropy=4, shape_iterations=6).affine_shapes(geometry)[0]
    values, vectors = np.linalg.eigh(shape)
    np.testing.assert_allclose(shape, shape.T, atol=1e-12)
    assert abs(np.prod(values) - 1) < 1e-9
    assert values[1] / values[0] == pytest.approx(2.0, rel=0.1)
    major = vectors[:, 1]
    assert abs(major @ [np.cos(np.deg2rad(degrees)), np.sin(np.deg2rad(degrees))]) > np.cos(np.deg2rad(5))


def test_affine_shape_is_capped_and_off_by_default(photo):
    gray = to_gray_float(photo)
    rng = np.random.default_rng(2)
    geo = np.c_[rng.uniform(50, 462, (300, 2)), rng.uniform(2, 12, 300), rng.uniform(0, 360, 300)]
    shapes = PatchSampler(gray, 9, max_anisotropy=2.5).affine_shapes(geo)
    values = np.linalg.eigvalsh(shapes)
    assert (values[:, 1] / values[:, 0] <= 2.5 + 1e-6).all() and np.allclose(values.prod(1), 1)
    assert (values[:, 1] / values[:, 0] > 1.2).mean() > 0.5  # the photo's regions are not all round
    np.testing.assert_array_equal(PatchSampler(gray, 9).affine_shapes(geo), np.tile(np.eye(2), (300, 1, 1)))
    with pytest.raises(ValueError, match="max_anisotropy"):
        PatchSampler(gray, 9, max_anisotropy=0.5)


def test_affine_normalisation_undoes_an_affine_warp(photo):
    """Under a shear and squash of the image, shape-normalised patches of corresponding keypoints agree
    better than square ones (the residual left is a rotation, which the keypoint angle fixes)."""
    gray = to_gray_float(photo)
    B = np.array([[1.0, 0.45], [0.0, 0.7]])
    shift = np.array([60.0, 40.0])
    warped = cv2.warpAffine(gray, np.c_[B, shift], (760, 560), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    keypoints = cv2.SIFT_create(300).detect((gray * 255).astype(np.uint8), None)
    geo = keypoint_geometry(keypoints)
    geo = geo[(geo[:, :2] > 80).all(1) & (geo[:, :2] < 432).all(1)]
    moved = geo.copy()
    moved[:, :2] = geo[:, :2] @ B.T + shift
    moved[:, 2] = geo[:, 2] * np.sqrt(np.linalg.det(B))
    direction = np.c_[np.cos(np.deg2rad(geo[:, 3])), np.sin(np.deg2rad(geo[:, 3]))] @ B.T
    moved[:, 3] = np.rad2deg(np.arctan2(direction[:, 1], direction[:, 0])) % 360

    def mismatch(max_anisotropy: float) -> float:
        a = PatchSampler(gray, 9, max_anisotropy=max_anisotropy)(geo)
        b = PatchSampler(warped, 9, max_anisotropy=max_anisotropy)(moved)
        return float(np.median(np.abs(a - b).mean((1, 2))))

    assert mismatch(3.0) < 0.8 * mismatch(1.0)


def test_precomputed_shapes_and_iterations_are_checked(photo):
    gray = to_gray_float(photo)
    geo = np.array([[256.0, 256.0, 5.0, 30.0], [200.0, 220.0, 8.0, -1]])
    sampler = PatchSampler(gray, 9, max_anisotropy=3)
    with pytest.raises(ValueError, match="shapes must be"):
        sampler(geo, sampler.affine_shapes(geo[:1]))
    with pytest.raises(ValueError, match="shape_iterations"):
        PatchSampler(gray, 9, max_anisotropy=3, shape_iterations=0)


def test_normalised_and_image_angles_are_inverse_and_plain_for_round_regions():
    rng = np.random.default_rng(3)
    stretch = np.diag([1.6, 1 / 1.6])
    turn = rotation_matrices(rng.uniform(0, np.pi, 50))
    shapes = turn @ stretch @ turn.transpose(0, 2, 1)  # symmetric, determinant 1
    theta = rng.uniform(-np.pi, np.pi, 50)
    omega = normalised_angles(theta, shapes)
    np.testing.assert_allclose(np.cos(image_angles(omega, shapes) - theta), 1.0, atol=1e-12)
    np.testing.assert_allclose(normalised_angles(theta, np.tile(np.eye(2), (50, 1, 1))), theta, atol=1e-12)


def test_tilt_stretches_are_area_keeping_stretches_along_evenly_spread_directions():
    stretches = tilt_stretches(2.5, 4)
    assert stretches.shape == (4, 2, 2) and tilt_stretches(2.0, 0).shape == (0, 2, 2)
    np.testing.assert_allclose(stretches, stretches.transpose(0, 2, 1))
    np.testing.assert_allclose(np.linalg.det(stretches), 1.0)
    for index, stretch in enumerate(stretches):
        values, vectors = np.linalg.eigh(stretch)
        np.testing.assert_allclose(values, [1 / np.sqrt(2.5), np.sqrt(2.5)])
        major = vectors[:, 1]  # the stretched axis: 0, 45, 90 and 135 degrees
        assert abs(abs(major @ [np.cos(index * np.pi / 4), np.sin(index * np.pi / 4)]) - 1) < 1e-9
    with pytest.raises(ValueError, match="tilt must be >= 1"):
        tilt_stretches(0.5, 2)
