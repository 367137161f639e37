"""Evaluation of descriptors: keypoint matching on homography sequences."""
