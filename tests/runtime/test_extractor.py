import multiprocessing
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import onnx
import pytest

from cvmrdesc import MRDescExtractor
from cvmrdesc.extractor import CHUNK_KEYPOINTS
from cvmrdesc.matching import mutual_nearest
from cvmrdesc.patches import PatchSampler, keypoint_geometry, to_gray_float
from cvmrdesc.runtime import default_model_path
from tests.helpers import warp_about_centre
from train.geometry import corner_error


def sift_keypoints(image: np.ndarray, n: int = 1000) -> tuple[cv2.KeyPoint, ...]:
    return cv2.SIFT_create(n).detect(image, None)


def match_homography(extractor, img1, img2, n=1000):
    k1, d1 = extractor.compute(img1, sift_keypoints(img1, n))
    k2, d2 = extractor.compute(img2, sift_keypoints(img2, n))
    matches = cv2.BFMatcher(extractor.defaultNorm(), crossCheck=True).match(d1, d2)
    src = np.float32([k1[m.queryIdx].pt for m in matches])
    dst = np.float32([k2[m.trainIdx].pt for m in matches])
    H, inliers = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
    return H, int(inliers.sum()), len(matches)


def test_feature2d_contract(extractor, photo):
    assert extractor.descriptorSize() == 128
    assert extractor.descriptorType() == cv2.CV_32F
    assert extractor.defaultNorm() == cv2.NORM_L2
    assert extractor.getDefaultName() == "Feature2D.MRDesc"
    assert not extractor.empty()
    assert "MRDescExtractor" in repr(extractor)
    keypoints = sift_keypoints(photo, 300)
    out_kp, desc = extractor.compute(photo, keypoints)
    assert isinstance(out_kp, tuple) and len(out_kp) == len(keypoints)
    assert all(a is b for a, b in zip(out_kp, keypoints))  # same objects, same order
    assert desc.shape == (len(keypoints), 128) and desc.dtype == np.float32 and desc.flags.c_contiguous
    assert np.isfinite(desc).all()


def test_compute_keeps_every_keypoint_in_order_like_sift(extractor, photo):
    keypoints = list(sift_keypoints(photo, 200)) + [cv2.KeyPoint(-30, 700, 12, 10), cv2.KeyPoint(0, 0, 1e-3)]
    _, desc = extractor.compute(photo, keypoints)
    sift_kp, sift_desc = cv2.SIFT_create().compute(photo, keypoints)
    assert len(desc) == len(keypoints) == len(sift_kp)
    _, reversed_desc = extractor.compute(photo, keypoints[::-1])
    np.testing.assert_allclose(reversed_desc[::-1], desc, rtol=1e-4, atol=1e-5)


def test_empty_keypoints_match_sift(extractor, photo):
    kp, desc = extractor.compute(photo, [])
    sift_kp, sift_desc = cv2.SIFT_create().compute(photo, [])
    assert kp == sift_kp == ()
    assert desc.shape == sift_desc.shape == (0, 128) and desc.dtype == sift_desc.dtype


def test_batch_size_and_descriptor_buffer(photo):
    keypoints = sift_keypoints(photo, 300)
    small = MRDescExtractor.create(batch_size=7, num_threads=1)
    big = MRDescExtractor.create(batch_size=1024, num_threads=1)
    _, a = small.compute(photo, keypoints)
    buffer = np.zeros((len(keypoints), 128), np.float32)
    _, b = big.compute(photo, keypoints, buffer)
    assert b is buffer
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_default_batch_is_the_cpus_measured_one_and_the_old_one_on_another_provider(monkeypatch):
    from cvmrdesc.runtime import CPU_BATCH_SIZE, DEVICE_BATCH_SIZE, DescriptorSession

    on_cpu = ["CPUExecutionProvider"]
    assert MRDescExtractor.create(num_threads=1, providers=on_cpu).batch_size == CPU_BATCH_SIZE == 8
    assert MRDescExtractor.create(num_threads=1, providers=on_cpu, batch_size=48).batch_size == 48

    class OnDevice(DescriptorSession):  # what a session reports where CUDA loaded
        @property
        def providers(self) -> list[str]:
            return ["CUDAExecutionProvider", "CPUExecutionProvider"]

    monkeypatch.setattr("cvmrdesc.extractor.open_session", lambda *args, **kwargs: OnDevice(precision="fp32"))
    on_device = MRDescExtractor.create()
    assert on_device.batch_size == DEVICE_BATCH_SIZE == 32 and on_device.workers == 1
    assert MRDescExtractor.create(batch_size=256).batch_size == 256


def test_image_types_give_the_same_descriptors(extractor, photo):
    keypoints = sift_keypoints(photo, 100)
    _, ref = extractor.compute(photo, keypoints)
    bgr = cv2.cvtColor(photo, cv2.COLOR_GRAY2BGR)
    for image in (
        bgr,
        cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA),
        photo.astype(np.uint16) * 257,
        photo.astype(np.float32) / 255,
        np.asfortranarray(photo),
    ):
        _, desc = extractor.compute(image, keypoints)
        np.testing.assert_allclose(desc, ref, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize(
    "image, keypoints, error, message",
    [
        (None, [cv2.KeyPoint(5, 5, 3)], TypeError, "numpy array"),
        (np.zeros((0, 0), np.uint8), [cv2.KeyPoint(5, 5, 3)], ValueError, "empty"),
        (np.zeros((8, 8, 2), np.uint8), [cv2.KeyPoint(5, 5, 3)], ValueError, "channels"),
        (np.zeros((2, 8, 8, 1), np.uint8), [cv2.KeyPoint(5, 5, 3)], ValueError, "shape"),
        (np.zeros((8, 8), np.float64), [cv2.KeyPoint(5, 5, 3)], TypeError, "dtype"),
        (np.zeros((8, 8), np.uint8), None, TypeError, "KeyPoint"),
        (np.zeros((8, 8), np.uint8), [(5, 5)], TypeError, "KeyPoint"),
        (np.zeros((8, 8), np.uint8), [cv2.KeyPoint(float("nan"), 5, 3)], ValueError, "NaN"),
        (np.zeros((8, 8), np.uint8), [cv2.KeyPoint(5, float("inf"), 3)], ValueError, "infinite"),
        (np.zeros((8, 8), np.uint8), [cv2.KeyPoint(5, 5, 0)], ValueError, "size"),
    ],
)
def test_bad_inputs(extractor, image, keypoints, error, message):
    with pytest.raises(error, match=message):
        extractor.compute(image, keypoints)


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"batch_size": 0}, ValueError),
        ({"batch_size": 2.5}, TypeError),
        ({"batch_size": float("nan")}, TypeError),
        ({"batch_size": True}, TypeError),
        ({"support": -1.0}, ValueError),
        ({"support": float("inf")}, ValueError),
        ({"fixed_size": 0}, ValueError),
        ({"fixed_size": float("inf")}, ValueError),
        ({"fixed_size": "48"}, TypeError),
        ({"max_anisotropy": 0.5}, ValueError),
        ({"max_anisotropy": float("nan")}, ValueError),
        ({"shape_iterations": 0}, ValueError),
        ({"shape_iterations": 1.0}, TypeError),
        ({"shape_iterations": True}, TypeError),
        ({"shape_iterations": 11}, ValueError),
        ({"oriented": "no"}, TypeError),
        ({"oriented": None}, TypeError),
        ({"detector": "sift"}, TypeError),
        ({"providers": "CPUExecutionProvider"}, TypeError),
        ({"providers": ["CPU"]}, ValueError),
        ({"providers": []}, TypeError),
        ({"num_threads": -1}, ValueError),
        ({"num_threads": 1.5}, TypeError),
        ({"precision": 16}, ValueError),
        ({"variant": "tiny"}, ValueError),
    ],
)
def test_bad_options_fail_at_construction_naming_the_option(kwargs, error):
    (name,) = kwargs
    with pytest.raises(error, match=name):
        MRDescExtractor.create(**kwargs)


def test_too_many_threads_are_clamped_with_a_warning(monkeypatch):
    monkeypatch.setattr("cvmrdesc.runtime.available_cores", lambda: 2)
    with pytest.warns(UserWarning, match="num_threads=64 is more than the 2 cores") as record:
        extractor = MRDescExtractor.create(num_threads=64)
    clamped = [warning for warning in record if "more than the 2 cores" in str(warning.message)]
    assert clamped and all(warning.filename == __file__ for warning in clamped)  # the caller's, not the package's
    assert extractor.workers == 2
    assert extractor.session.session.get_session_options().intra_op_num_threads == 1


@pytest.mark.parametrize("num_threads, workers", [(1, 1), (2, 2)])
def test_threads_are_workers_each_with_one_onnxruntime_thread(num_threads, workers, monkeypatch):
    monkeypatch.setattr("cvmrdesc.runtime.available_cores", lambda: 2)
    extractor = MRDescExtractor.create(num_threads=num_threads)
    assert extractor.workers == workers
    assert extractor.session.session.get_session_options().intra_op_num_threads == 1


@pytest.mark.parametrize("count", [100, 1500])
def test_chunks_described_in_parallel_give_the_sequential_rows(photo, count, monkeypatch):
    # keypoints of mixed sizes, reading different pyramid levels at once: 100 make two chunks of 50,
    # the 1,105 found of 1,500 five of 221
    monkeypatch.setattr("cvmrdesc.runtime.available_cores", lambda: 2)
    keypoints = sift_keypoints(photo, count)
    parallel = MRDescExtractor.create(num_threads=2, batch_size=16)
    sequential = MRDescExtractor.create(num_threads=1, batch_size=16)
    assert parallel.workers == 2 and len(keypoints) >= min(count, 1000)
    _, rows = parallel.compute(photo, keypoints)
    assert np.array_equal(rows, sequential.compute(photo, keypoints)[1])
    geometry = keypoint_geometry(keypoints)  # and the rows of one pass over all keypoints, no chunks
    assert np.array_equal(
        rows, sequential.session.run_batched(sequential.patch_sampler(to_gray_float(photo))(geometry), 16)
    )
    assert np.array_equal(rows[::-1], parallel.compute(photo, keypoints[::-1])[1])


@pytest.mark.parametrize(
    ("count", "batch", "sizes"),
    [(278, 32, [139, 139]), (40, 32, [20, 20]), (20, 32, [20]), (600, 32, [200] * 3), (20, 8, [10, 10]), (8, 8, [8])],
)
def test_keypoints_are_shared_out_in_chunks_of_near_equal_sizes(photo, count, batch, sizes, monkeypatch):
    monkeypatch.setattr("cvmrdesc.runtime.available_cores", lambda: 2)
    # chunks of at most 256, one a worker where there is more than a batch
    extractor = MRDescExtractor.create(num_threads=2, batch_size=batch, providers=["CPUExecutionProvider"])
    seen = []
    run_chunks = extractor._run_chunks
    monkeypatch.setattr(
        extractor, "_run_chunks", lambda describe, chunks: (seen.append(chunks), run_chunks(describe, chunks))
    )
    rng = np.random.default_rng(0)
    keypoints = [cv2.KeyPoint(*rng.uniform(100, 400, 2), 4.0, rng.uniform(0, 360)) for _ in range(count)]
    extractor.compute(photo, keypoints)
    assert [len(chunk) for chunk in (seen[0] if seen else [np.arange(count)])] == sizes


def test_an_error_in_a_parallel_chunk_reaches_the_caller_once_no_chunk_runs(photo, monkeypatch):
    monkeypatch.setattr("cvmrdesc.runtime.available_cores", lambda: 2)
    extractor = MRDescExtractor.create(num_threads=2)
    image = cv2.resize(photo, (1024, 1024))
    keypoints = sift_keypoints(image, 3000)
    calls, lock, second_in, released = [], threading.Lock(), threading.Event(), threading.Event()

    def failing(patches):
        with lock:
            calls.append(threading.get_ident())
            first = len(calls) == 1
        if first:  # fails while the other worker is inside its chunk, held there until after the failure
            second_in.wait(10)
            threading.Timer(0.3, released.set).start()
            raise RuntimeError("inference failed")
        second_in.set()
        released.wait(10)
        return np.zeros((len(patches), 128), np.float32)

    monkeypatch.setattr(extractor.session, "run", failing)
    with pytest.raises(RuntimeError, match="inference failed"):
        extractor.compute(image, keypoints)
    assert released.is_set()  # compute() raised only once the running chunk had ended
    assert len(set(calls)) == 2 and threading.get_ident() not in calls
    # the failing batch and the other chunk's batches: the chunks not started were dropped
    batches = len(keypoints) // extractor.batch_size
    assert len(calls) <= 1 + CHUNK_KEYPOINTS // extractor.batch_size < batches // 4


def test_calls_from_several_threads_at_once_get_their_own_rows(photo, monkeypatch):
    monkeypatch.setattr("cvmrdesc.runtime.available_cores", lambda: 2)
    extractor = MRDescExtractor.create(num_threads=2)  # its threads are shared by the callers
    keypoints = sift_keypoints(photo, 1000)
    want = MRDescExtractor.create(num_threads=1).compute(photo, keypoints)[1]
    with ThreadPoolExecutor(3) as callers:
        got = list(callers.map(lambda k: extractor.compute(photo, k)[1], [keypoints, keypoints[::-1], keypoints[::2]]))
    assert np.array_equal(got[0], want) and np.array_equal(got[1], want[::-1]) and np.array_equal(got[2], want[::2])


def test_chunks_run_on_the_same_threads_call_after_call(photo, monkeypatch):
    monkeypatch.setattr("cvmrdesc.runtime.available_cores", lambda: 2)
    extractor = MRDescExtractor.create(num_threads=2)
    threads = set()
    run = extractor.session.run

    def recording(patches):
        threads.add(threading.current_thread())
        return run(patches)

    monkeypatch.setattr(extractor.session, "run", recording)
    keypoints = sift_keypoints(photo, 1000)
    first = extractor.compute(photo, keypoints)[1]
    assert len(threads) == 2
    assert np.array_equal(extractor.compute(photo, keypoints)[1], first) and len(threads) == 2


def _describe_in_child(extractor, photo, keypoints, results) -> None:
    results.put(extractor.compute(photo, keypoints)[1])


@pytest.mark.skipif(
    sys.platform != "linux" or "fork" not in multiprocessing.get_all_start_methods(), reason="needs fork (Linux)"
)
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
def test_a_forked_process_describes_on_threads_of_its_own(photo, monkeypatch):
    # a fork copies the extractor's thread pool but not its threads: work sent to it would never run
    monkeypatch.setattr("cvmrdesc.runtime.available_cores", lambda: 2)
    extractor = MRDescExtractor.create(num_threads=2)
    keypoints = sift_keypoints(photo, 600)
    rows = extractor.compute(photo, keypoints)[1]  # the pool is started before the fork
    context = multiprocessing.get_context("fork")
    results = context.Queue()
    child = context.Process(target=_describe_in_child, args=(extractor, photo, keypoints, results))
    child.start()
    try:
        assert np.array_equal(results.get(timeout=60), rows)
    finally:
        child.join(10)
        child.kill()
        child.join()


def test_missing_model_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        MRDescExtractor.create(model_path=tmp_path / "none.onnx")
    with pytest.raises(IsADirectoryError, match="is a folder"):
        MRDescExtractor.create(model_path=tmp_path)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="junk.onnx is not an ONNX model"):
        MRDescExtractor.create(model_path=tmp_path / "junk.onnx")


def _edited_model(tmp_path, **entries):
    model = onnx.load(str(default_model_path()))
    for prop in model.metadata_props:
        if prop.key.removeprefix("cvmrdesc.") in entries:
            prop.value = entries.pop(prop.key.removeprefix("cvmrdesc."))
    for key, value in entries.items():  # entries the file lacks
        prop = model.metadata_props.add()
        prop.key, prop.value = "cvmrdesc." + key, value
    path = tmp_path / "edited.onnx"
    onnx.save(model, str(path))
    return path


@pytest.mark.parametrize(
    "entries, message",
    [
        ({"descriptor_size": "64"}, "output shape \\(1, 128\\) .*descriptor_size = 64"),
        ({"support": '"wide"'}, "edited.onnx: metadata cvmrdesc.support = 'wide' is not a positive float"),
        ({"patch_size": "96.5"}, "cvmrdesc.patch_size = 96.5 is not a positive int"),
        ({"max_anisotropy": "-3"}, "cvmrdesc.max_anisotropy = -3"),
        ({"shape_iterations": "1.5"}, "cvmrdesc.shape_iterations = 1.5 is not a positive int"),
        ({"shape_iterations": "0"}, "cvmrdesc.shape_iterations = 0 is not a positive int"),
        ({"shape_iterations": "1e9"}, "cvmrdesc.shape_iterations = 1000000000 is above 10"),
    ],
)
def test_inconsistent_model_metadata_fails_at_load_naming_file_and_key(tmp_path, entries, message):
    with pytest.raises(ValueError, match=message):
        MRDescExtractor.create(model_path=_edited_model(tmp_path, **entries))


@pytest.mark.parametrize(
    "keypoint",
    [
        cv2.KeyPoint(1e30, 5, 10),
        cv2.KeyPoint(100, 100, 3e38),
        cv2.KeyPoint(1e30, 1e30, 1e30, 45),
        cv2.KeyPoint(-1e30, 100, 1e-30),
        cv2.KeyPoint(100, 100, 1e-30, 359.9),
    ],
)
def test_every_finite_keypoint_gets_a_finite_row(extractor, photo, keypoint):
    _, desc = extractor.compute(photo, [keypoint, cv2.KeyPoint(256, 256, 12)])
    assert np.isfinite(desc).all()


def test_huge_fixed_size_gives_finite_rows(photo):
    _, desc = MRDescExtractor.create(fixed_size=1e30, num_threads=1).compute(photo, sift_keypoints(photo, 20))
    assert np.isfinite(desc).all()


def test_regions_off_the_image_get_zero_rows_that_match_nothing(extractor, photo):
    H = warp_about_centre(photo.shape, 10, 0.9)
    warped = cv2.warpPerspective(photo, H, photo.shape[::-1])
    off = [cv2.KeyPoint(-200, 100, 10, 30), cv2.KeyPoint(900, 900, 8, 0), cv2.KeyPoint(256, -300, 20, 90)]
    edge = cv2.KeyPoint(-20, 100, 10, 30)  # partly inside: described, from mirrored content beyond the border
    k1, d1 = extractor.compute(photo, list(sift_keypoints(photo, 500)) + off + [edge])
    _, d2 = extractor.compute(warped, sift_keypoints(warped, 500))
    assert not d1[-4:-1].any() and d1[-1].any()
    # unit-length descriptors: a zero row ties at distance 1 with every real one, so a ratio test rejects it
    to_real = np.linalg.norm(d1[-4:-1, None] - d2[None], axis=2)
    np.testing.assert_allclose(to_real, 1.0, atol=1e-5)
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1[-4:-1], d2, k=2)
    assert not [m for m, n in pairs if m.distance < 0.8 * n.distance]  # the ties fail the ratio test
    assert len(mutual_nearest(d1, d2)) > 100  # which leaves the zero rows out


def test_any_intensity_scale_gives_the_same_keypoints_and_descriptors(extractor, photo):
    keypoints = extractor.detect(photo)
    _, ref = extractor.compute(photo, keypoints)
    for image in (
        photo.astype(np.float32),  # floats in [0, 255]
        photo.astype(np.float32) / 255 * 1e-3,  # a very dark float rendering
        photo.astype(np.uint16) * 16,  # 12-bit sensor data
    ):
        found = extractor.detect(image)
        assert [k.pt for k in found] == [k.pt for k in keypoints]
        np.testing.assert_allclose(extractor.compute(image, keypoints)[1], ref, rtol=1e-3, atol=1e-3)


def test_detect_and_compute(extractor, photo):
    mask = np.zeros_like(photo)
    mask[:256] = 255
    kp, desc = extractor.detectAndCompute(photo, mask)
    assert len(kp) > 50 and desc.shape == (len(kp), 128)
    assert max(k.pt[1] for k in kp) < 260
    assert len(extractor.detect(photo.astype(np.float32) / 255)) > 50  # non-8-bit input goes to the detector
    given = kp[:10]
    kp2, desc2 = extractor.detectAndCompute(photo, None, useProvidedKeypoints=True, keypoints=given)
    assert kp2 == tuple(given)
    np.testing.assert_allclose(desc2, desc[:10], rtol=1e-4, atol=1e-5)


def test_bfmatcher_knn_and_flann_interoperate(extractor, photo):
    H = warp_about_centre(photo.shape, 10, 0.9)
    warped = cv2.warpPerspective(photo, H, photo.shape[::-1])
    _, d1 = extractor.compute(photo, sift_keypoints(photo, 500))
    _, d2 = extractor.compute(warped, sift_keypoints(warped, 500))
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in knn if m.distance < 0.8 * n.distance]
    flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64}).knnMatch(d1, d2, k=2)
    flann_good = [m for m, n in flann if m.distance < 0.8 * n.distance]
    assert len(good) > 100 and len(flann_good) > 0.8 * len(good)


@pytest.mark.parametrize("angle, scale, tilt", [(15, 0.8, 0.3), (-20, 1.2, -0.2)])
def test_homography_from_matches(extractor, photo, angle, scale, tilt):
    H_true = warp_about_centre(photo.shape, angle, scale, tilt)
    warped = cv2.warpPerspective(photo, H_true, photo.shape[::-1])
    H, inliers, _ = match_homography(extractor, photo, warped)
    assert inliers > 50
    assert corner_error(H, H_true, photo.shape) < 3.0


def test_the_fast_network_finds_the_homography_too(photo):
    fast = MRDescExtractor.create(num_threads=2, precision="fp32", variant="fast")
    assert fast.session.path.name == "mrdesc-fast.onnx" and fast.model_info.version.startswith("fast-")
    H_true = warp_about_centre(photo.shape, 15, 0.8, 0.3)
    H, inliers, _ = match_homography(fast, photo, cv2.warpPerspective(photo, H_true, photo.shape[::-1]))
    assert inliers > 50 and corner_error(H, H_true, photo.shape) < 3.0


def test_rotation_robustness_with_oriented_keypoints(photo):
    oriented = MRDescExtractor.create(num_threads=2)
    upright = MRDescExtractor.create(num_threads=2, oriented=False)
    H_true = warp_about_centre(photo.shape, 90)
    rotated = cv2.warpPerspective(photo, H_true, photo.shape[::-1])
    H, inliers, _ = match_homography(oriented, photo, rotated)
    assert inliers > 100 and corner_error(H, H_true, photo.shape) < 3.0
    _, upright_inliers, _ = match_homography(upright, photo, rotated)
    assert upright_inliers < inliers / 2  # upright patches do not survive a quarter turn


def test_fixed_size_ignores_keypoint_size(photo):
    fixed = MRDescExtractor.create(fixed_size=48.0, oriented=False)
    a = [cv2.KeyPoint(200, 200, 3, 10)]
    b = [cv2.KeyPoint(200, 200, 30, 70)]
    np.testing.assert_allclose(fixed.compute(photo, a)[1], fixed.compute(photo, b)[1], rtol=1e-5, atol=1e-6)


def test_each_network_cuts_patches_with_its_own_shape_iterations(photo):
    """Both shipped networks' metadata ask for one Baumberg iteration (their training patches had three,
    which a file without the entry runs); an explicit option overrides it, and the patches follow it."""
    fast = MRDescExtractor.create(variant="fast", precision="fp32", num_threads=1)
    standard = MRDescExtractor.create(precision="fp32", num_threads=1)
    assert fast.model_info.shape_iterations == fast.patch_sampler(to_gray_float(photo)).shape_iterations == 1
    assert standard.model_info.shape_iterations == standard.patch_sampler(to_gray_float(photo)).shape_iterations == 1
    assert standard.model_info.metadata["shape_iterations"] == 1  # in the file, not the runtime's default
    keypoints = cv2.SIFT_create(30).detect(photo, None)
    three = MRDescExtractor.create(variant="fast", precision="fp32", num_threads=1, shape_iterations=3)
    assert three.shape_iterations == 3
    gray = to_gray_float(photo)
    geometry = keypoint_geometry(keypoints)
    for extractor, iterations in ((fast, 1), (three, 3)):
        patches = PatchSampler(gray, 9.0, max_anisotropy=3.0, shape_iterations=iterations)(geometry)
        np.testing.assert_allclose(extractor.compute(photo, keypoints)[1], fast.session.run(patches), atol=1e-5)
    assert np.abs(three.compute(photo, keypoints)[1] - fast.compute(photo, keypoints)[1]).max() > 1e-3


def test_two_regions_put_the_affine_and_the_square_descriptors_side_by_side(photo):
    keypoints = sift_keypoints(photo, 300)
    both = MRDescExtractor.create(precision="fp32", two_regions=True)
    _, rows = both.compute(photo, keypoints)
    _, affine = MRDescExtractor.create(precision="fp32").compute(photo, keypoints)
    _, square = MRDescExtractor.create(precision="fp32", max_anisotropy=1).compute(photo, keypoints)
    assert both.descriptorSize() == rows.shape[1] == 256 and rows.dtype == np.float32
    np.testing.assert_allclose(rows * np.sqrt(2), np.concatenate([affine, square], axis=1), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(rows, axis=1), 1.0, atol=1e-5)  # still unit length
    H_true = warp_about_centre(photo.shape, 15, 0.8, 0.3)
    H, inliers, _ = match_homography(both, photo, cv2.warpPerspective(photo, H_true, photo.shape[::-1]))
    assert inliers > 50 and corner_error(H, H_true, photo.shape) < 3.0  # BFMatcher and findHomography as ever
    buffer = np.empty((len(keypoints), 256), np.float32)
    assert both.compute(photo, keypoints, buffer)[1] is buffer and np.array_equal(buffer, rows)
    assert both.compute(photo, [])[1].shape == (0, 256)


def test_two_regions_with_the_refiner_describe_both_regions_at_the_refined_geometry(photo):
    keypoints = sift_keypoints(photo, 200)
    refined, rows = MRDescExtractor.create(precision="fp32", two_regions=True, refine_geometry=True).compute(
        photo, keypoints
    )
    _, affine = MRDescExtractor.create(precision="fp32").compute(photo, refined)
    _, square = MRDescExtractor.create(precision="fp32", max_anisotropy=1).compute(photo, refined)
    # the refined sizes give new affine shapes here, so the affine halves are close; the square ones equal to
    # the float32 rounding of the returned keypoints' sizes and angles
    np.testing.assert_allclose(rows[:, 128:] * np.sqrt(2), square, atol=1e-4)
    assert np.mean(np.linalg.norm(rows[:, :128] * np.sqrt(2) - affine, axis=1)) < 0.2


def test_two_regions_give_a_zero_row_where_the_square_region_shows_nothing(photo):
    both = MRDescExtractor.create(precision="fp32", two_regions=True)
    # 80 px left of the image: its square region's circle (radius 45 sqrt(2) = 64 px) misses it, its affine
    # one's (cap 3: 45 sqrt(6) = 110 px) meets it
    outside = cv2.KeyPoint(-80.0, 200.0, 10.0, 0.0)
    sampler = both.patch_sampler(to_gray_float(photo))
    geometry = keypoint_geometry([outside])
    assert sampler.describable(geometry)[0] and not sampler.describable(geometry, max_anisotropy=1)[0]
    _, rows = both.compute(photo, [outside, *sift_keypoints(photo, 10)])
    assert not rows[0].any() and rows[1:].any(axis=1).all()


def test_two_regions_need_affine_regions_and_plain_compute():
    with pytest.raises(ValueError, match="max_anisotropy"):
        MRDescExtractor.create(two_regions=True, max_anisotropy=1)
    with pytest.raises(TypeError, match="two_regions"):
        MRDescExtractor.create(two_regions="yes")
    refining = MRDescExtractor.create(two_regions=True, refine_geometry=True)
    with pytest.raises(ValueError, match="two_regions"):
        refining.compute_hypotheses(np.zeros((64, 64), np.uint8), [])
