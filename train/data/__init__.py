"""Training and test scenes: the PS patch-scene format."""
