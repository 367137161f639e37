"""Fixtures shared by the tests; helpers are in tests/helpers.py."""

import cv2
import numpy as np
import pytest
from skimage import data


@pytest.fixture(scope="session")
def photo() -> np.ndarray:
    """A textured greyscale photograph bundled with scikit-image (512 x 512 uint8)."""
    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)


@pytest.fixture(scope="session")
def extractor():
    from cvmrdesc import MRDescExtractor

    # fp32, not "auto": auto times int8 against fp32, and on a loaded machine may take int8, whose rounding
    # turns the 1e-5 differences between image types into 4e-3 (seen on a 2-core AMD EPYC)
    return MRDescExtractor.create(num_threads=2, precision="fp32")
