"""cvmrdesc: a learned multi-resolution local descriptor for OpenCV keypoints."""

from cvmrdesc.extractor import MRDescExtractor

__version__ = "0.5.6"
__all__ = ["MRDescExtractor", "__version__"]
