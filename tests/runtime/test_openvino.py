"""The OpenVINO backend runs the same model file as onnxruntime, to the precision it reports."""

import warnings

import cv2
import numpy as np
import pytest

from cvmrdesc import MRDescExtractor, runtime

pytest.importorskip("openvino", reason="OpenVINO is not installed (pip install '.[openvino]')")


@pytest.fixture(scope="module")
def keypoints(photo):
    return cv2.SIFT_create(300).detect(photo, None)


@pytest.fixture(scope="module")
def reference(photo, keypoints):
    return MRDescExtractor.create(num_threads=1, precision="fp32").compute(photo, keypoints)[1]


def test_fp32_matches_onnxruntime(photo, keypoints, reference):
    extractor = MRDescExtractor.create(backend="openvino", precision="fp32", num_threads=1)
    assert extractor.session.precision == "fp32" and extractor.providers == ["OpenVINO CPU"]
    _, desc = extractor.compute(photo, keypoints)
    assert desc.shape == reference.shape and desc.dtype == np.float32 and desc.flags.c_contiguous
    np.testing.assert_allclose(desc, reference, rtol=0, atol=1e-4)


def test_the_static_batch_is_the_one_compute_feeds():
    extractor = MRDescExtractor.create(backend="openvino", precision="fp32", num_threads=1)
    assert extractor.session.batch_size == extractor.batch_size == runtime.CPU_BATCH_SIZE
    given = MRDescExtractor.create(backend="openvino", precision="fp32", num_threads=1, batch_size=5)
    assert given.session.batch_size == given.batch_size == 5


def test_auto_runs_at_the_precision_it_reports(photo, keypoints, reference):
    extractor = MRDescExtractor.create(backend="openvino", num_threads=1)
    assert extractor.session.precision in ("fp32", "bf16")
    _, desc = extractor.compute(photo, keypoints)
    if extractor.session.precision == "fp32":
        assert np.abs(desc - reference).max() / np.abs(reference).max() < 1e-5
        return
    # bf16, per descriptor: 0.5.0 measured 0.016 on average, 0.086 at worst (0.4.0: 0.004, 0.013), graf level
    # with fp32 (0.472 against 0.471); a wrong graph is off by about 1
    error = np.linalg.norm(desc - reference, axis=1) / np.linalg.norm(reference, axis=1)
    assert error.mean() < 0.03 and error.max() < 0.15


def test_a_short_last_batch_gives_the_rows_of_a_full_one(photo, keypoints):
    extractor = MRDescExtractor.create(backend="openvino", precision="fp32", batch_size=32, num_threads=1)
    _, whole = extractor.compute(photo, keypoints[:64])
    _, short = extractor.compute(photo, keypoints[:37])  # one full batch and a padded one of 5
    np.testing.assert_array_equal(short, whole[:37])


def test_onnxruntime_options_are_refused():
    with pytest.raises(ValueError, match="providers are onnxruntime's"):
        MRDescExtractor.create(backend="openvino", providers=["CPUExecutionProvider"])
    with pytest.raises(ValueError, match="backend must be one of"):
        MRDescExtractor.create(backend="tensorrt")


def test_streams_in_threads_give_the_rows_of_one(photo):
    keypoints = cv2.SIFT_create(1500).detect(photo, None)
    parallel = MRDescExtractor.create(backend="openvino", precision="fp32", num_threads=2)
    single = MRDescExtractor.create(backend="openvino", precision="fp32", num_threads=1)
    assert parallel.workers == 2 and len(keypoints) > 2 * 256
    np.testing.assert_array_equal(parallel.compute(photo, keypoints)[1], single.compute(photo, keypoints)[1])


@pytest.mark.parametrize("variant", ["standard", "fast"])
def test_int8_runs_on_openvinos_kernels_without_onnxruntimes_warning(monkeypatch, photo, keypoints, variant):
    monkeypatch.setattr(runtime, "int8_saturates", lambda: True)  # as on x86 without VNNI
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the unfused-int8 warning is onnxruntime's, not this
        extractor = MRDescExtractor.create(backend="openvino", precision="int8", num_threads=1, variant=variant)
    assert extractor.session.precision == "int8" and extractor.providers == ["OpenVINO CPU"]
    with pytest.warns(RuntimeWarning, match="runs unfused"):
        unfused = MRDescExtractor.create(precision="int8", num_threads=1, variant=variant).compute(photo, keypoints)[1]
    # against onnxruntime's unfused int8 OpenVINO read 0.078 / 0.101 (standard / fast) on an AVX2 EPYC, where
    # onnxruntime's saturating fused kernels read 0.179 / 0.218
    desc = extractor.compute(photo, keypoints)[1]
    assert np.abs(desc - unfused).max() / np.abs(unfused).max() < 0.14
