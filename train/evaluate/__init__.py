"""Evaluation of descriptors: the registry (descriptors.py), homography matching, patch pairs, reconstruction."""
