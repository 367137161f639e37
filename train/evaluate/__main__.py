"""Matching score on Oxford-layout homography sequences:

python -m train.evaluate SEQUENCE_DIR [--descriptors mrdesc sift rootsift] [--keypoints 2000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from train.evaluate.descriptors import REGISTRY, make
from train.evaluate.homography import load_oxford_sequence, sequence_scores


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sequence", help="folder with img1..imgK and H1to2p..H1toKp")
    p.add_argument("--descriptors", nargs="+", default=["mrdesc", "sift", "rootsift"], choices=sorted(REGISTRY))
    p.add_argument("--keypoints", type=int, default=2000)
    p.add_argument("--model", help="ONNX model for mrdesc (default: the shipped one)")
    p.add_argument("--support", type=float, help="support factor for mrdesc (default: the model's)")
    p.add_argument("--weights-dir", help="folder with tfeat-liberty.params and hardtfeat.pth")
    p.add_argument("--json", help="write every number here")
    args = p.parse_args(argv)
    images, homographies = load_oxford_sequence(args.sequence)
    results = {}
    print(f"| descriptor | {' | '.join(f'1-{k + 2}' for k in range(len(homographies)))} | mean |")
    print(f"|---|{'---|' * (len(homographies) + 1)}")
    for name in args.descriptors:
        try:
            describe = make(name, model_path=args.model, support=args.support, weights_dir=args.weights_dir)
        except FileNotFoundError as error:
            print(f"| {name} | skipped: {error} |")
            continue
        scores = [r.matching_score for r in sequence_scores(images, homographies, describe, args.keypoints)]
        results[name] = {"matching_score": scores, "mean": float(np.mean(scores))}
        print(f"| {name} | {' | '.join(f'{s:.3f}' for s in scores)} | {np.mean(scores):.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"sequence": args.sequence, "keypoints": args.keypoints, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
