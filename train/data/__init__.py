"""Training and test data: the PS patch-scene format (ps.py) and its builders (sfm.py, single_image.py, recut.py)."""
