"""Property-based checks of the Feature2D contract on arbitrary images and keypoints.

Every valid call keeps SIFT's contract (the same keypoints back, in order; an (N, 128) float32
C-contiguous matrix of finite rows, identical whatever the batch size or thread count), and every
invalid one raises a TypeError or ValueError. Nothing else: no other exception, no crash.
"""

import functools

import cv2
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cvmrdesc import MRDescExtractor

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.cache
def extractors() -> tuple[MRDescExtractor, MRDescExtractor]:
    """Two extractors that must agree bit for bit: different batch sizes and thread counts."""
    return MRDescExtractor.create(batch_size=32, num_threads=1), MRDescExtractor.create(batch_size=3, num_threads=2)


@st.composite
def images(draw) -> np.ndarray:
    height, width = draw(st.integers(1, 48)), draw(st.integers(1, 48))
    channels = draw(st.sampled_from([None, 1, 3, 4]))
    dtype = draw(st.sampled_from([np.uint8, np.uint16, np.float32]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    shape = (height, width) if channels is None else (height, width, channels)
    content = draw(st.sampled_from(["noise", "constant", "blobs"]))
    if content == "constant":
        base = np.full(shape, rng.random())
    else:
        base = rng.random(shape)
        if content == "blobs":
            base = cv2.GaussianBlur(base, (0, 0), 3)
    if dtype == np.float32:
        image = (base * 10.0 ** draw(st.integers(-30, 30))).astype(np.float32)
    else:
        image = (base * np.iinfo(dtype).max).astype(dtype)
    layout = draw(st.sampled_from(["contiguous", "fortran", "flipped", "every_other"]))
    if layout == "fortran":
        image = np.asfortranarray(image)
    elif layout == "flipped":
        image = image[::-1, ::-1]
    elif layout == "every_other":
        image = np.repeat(image, 2, axis=1)[:, ::2]
    return image


coordinates = st.one_of(
    st.floats(-64, 112, allow_nan=False),
    st.floats(-1e30, 1e30, allow_nan=False),
    st.sampled_from([-3e38, 3e38]),
)
sizes = st.one_of(st.floats(1e-30, 1e4), st.floats(1e4, 3e38), st.floats(1e-3, 64))
angles = st.one_of(st.just(-1.0), st.floats(0, 360, exclude_max=True), st.floats(-1e6, 1e6))
keypoints = st.lists(
    st.builds(lambda x, y, s, a: cv2.KeyPoint(x, y, s, a), coordinates, coordinates, sizes, angles), max_size=12
)


def check_contract(given_keypoints, result) -> np.ndarray:
    returned, descriptors = result
    assert isinstance(returned, tuple) and len(returned) == len(given_keypoints)
    assert all(a is b for a, b in zip(returned, given_keypoints))
    assert descriptors.shape == (len(given_keypoints), 128)
    assert descriptors.dtype == np.float32 and descriptors.flags.c_contiguous
    assert np.isfinite(descriptors).all()
    return descriptors


@SETTINGS
@given(image=images(), keypoints=keypoints)
def test_compute_keeps_the_contract_on_any_input(image, keypoints):
    first, second = extractors()
    descriptors = check_contract(keypoints, first.compute(image, keypoints))  # every input here is valid
    assert np.array_equal(descriptors, second.compute(image, keypoints)[1])


@SETTINGS
@given(image=images(), with_mask=st.booleans())
def test_detect_and_compute_keeps_the_contract_on_any_input(image, with_mask):
    first, second = extractors()
    mask = np.full(image.shape[:2], 255, np.uint8) if with_mask else None
    found, descriptors = first.detectAndCompute(image, mask)
    check_contract(found, (found, descriptors))
    assert np.array_equal(descriptors, second.compute(image, found)[1])


@SETTINGS
@given(
    image=images(),
    bad=st.sampled_from(
        [
            cv2.KeyPoint(float("nan"), 1, 2),
            cv2.KeyPoint(1, float("inf"), 2),
            cv2.KeyPoint(1, 1, 0),
            cv2.KeyPoint(1, 1, -3),
            cv2.KeyPoint(1, 1, float("nan")),
            cv2.KeyPoint(1, 1, 2, float("inf")),
        ]
    ),
)
def test_invalid_keypoints_raise_value_error(image, bad):
    first, _ = extractors()
    try:
        first.compute(image, [cv2.KeyPoint(0, 0, 3), bad])
    except ValueError:
        return
    raise AssertionError(f"{bad.pt, bad.size, bad.angle} was described")
