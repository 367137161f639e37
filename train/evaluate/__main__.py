"""Evaluate descriptors: ``python -m train.evaluate TASK ...`` with TASK one of

- ``homography``: matching score on Oxford-layout sequences (train/evaluate/homography.py),
- ``pairs``: FPR95 and ROC on PS-format or PhotoTour patch pairs (train/evaluate/pairs.py),
- ``reconstruct``: COLMAP reconstruction of Strecha-layout scenes (train/evaluate/reconstruct.py).

``python -m train.evaluate TASK --help`` gives each task's options.
"""

from __future__ import annotations

import importlib
import sys

TASKS = ("homography", "pairs", "reconstruct")


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in TASKS:
        raise SystemExit(__doc__)
    importlib.import_module(f"train.evaluate.{sys.argv[1]}").main(sys.argv[2:])


if __name__ == "__main__":
    main()
