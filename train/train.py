"""Train MRDescNet on single-image scenes: ``python -m train.train --photos DIR --out runs/NAME``.

Bounded by ``--minutes`` of training time; checkpoints atomically every ``--checkpoint-minutes``
and resumes from ``OUT/last.pt``; validates by matching score on held-out photos (keypoints detected
independently in both views) every ``--val-minutes`` and keeps the best model in ``OUT/best.pt``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import pickle
import sys
import time
from dataclasses import asdict, dataclass, field
from multiprocessing import Pool
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from cvmrdesc.patches import PatchSampler, to_gray_float
from train.describe import TorchDescriber
from train.evaluate.homography import match_pair
from train.losses import contrastive_loss, hardest_negatives
from train.model import MRDescNet
from train.single_image import Scene, list_images, load_gray, make_scene, photometric_noise, random_homography

LOG = logging.getLogger("train")


@dataclass
class TrainConfig:
    out: str
    photos: str | None = None
    minutes: float = 110.0
    support: float = 16.0
    bank_channels: tuple[int, int, int] = (16, 32, 32)
    lr: float = 1e-3
    weight_decay: float = 1e-4
    groups: int = 2
    pairs_per_group: int = 8
    views_per_photo: int = 2
    perspective: float = 0.15
    max_side: int = 640
    val_every: int = 20
    val_pairs: int = 24
    val_keypoints: int = 500
    val_minutes: float = 10.0
    checkpoint_minutes: float = 3.0
    threads: int = 2
    seed: int = 0
    max_steps: int | None = None
    command: list[str] = field(default_factory=list)


def bundled_images() -> list[tuple[str, np.ndarray]]:
    """Greyscale photographs that ship with scikit-image, for runs without a photo folder."""
    from skimage import data
    from skimage.color import rgb2gray

    names = [
        "astronaut",
        "camera",
        "coffee",
        "chelsea",
        "brick",
        "grass",
        "gravel",
        "rocket",
        "text",
        "page",
        "moon",
        "coins",
        "clock",
        "horse",
        "immunohistochemistry",
        "hubble_deep_field",
        "motorcycle_left",
    ]
    images = []
    for name in names:
        loader = getattr(data, name, None) or (lambda: data.stereo_motorcycle()[0])
        image = np.asarray(loader())
        image = rgb2gray(image[..., :3]) if image.ndim == 3 else image
        images.append((name, (image * 255).astype(np.uint8) if image.dtype != np.uint8 else image))
    return images


# Validation views are harder than the training warps (wider rotation and scale, strong perspective)
# so that checkpoints are compared where descriptors differ, closer to wide-baseline test conditions.
VALIDATION_WARP = {"max_angle": np.pi / 6, "log_scale": 0.7, "anisotropy": 0.3, "perspective": 0.5}


def _scene_job(job: tuple) -> Scene | None:
    path, index, config = job
    cv2.setNumThreads(1)
    image = load_gray(path, config.max_side)
    if image is None:
        return None
    rng = np.random.default_rng([config.seed, index])
    return make_scene(Path(path).name, image, rng, config.views_per_photo, perspective=config.perspective)


def split_sources(config: TrainConfig) -> tuple[list, list]:
    """(train, validation) sources: validation holds every ``val_every``-th photo (never trained on)."""
    if config.photos and Path(config.photos).is_dir():
        items = [str(p) for p in list_images(config.photos)]
    else:
        LOG.warning("no photo folder given or found (%s): using scikit-image's bundled images", config.photos)
        items = bundled_images()
    val = items[:: config.val_every][: config.val_pairs]
    train = [x for i, x in enumerate(items) if i % config.val_every]
    return train, val


def build_train_scenes(config: TrainConfig, sources: list) -> list[Scene]:
    """Scenes for the training sources, cached in the run folder (keyed by what shapes them)."""
    c = config
    key = f"seed{c.seed}-views{c.views_per_photo}-side{c.max_side}-persp{c.perspective}-n{len(sources)}"
    cache = Path(config.out) / f"scenes-{key}.pkl"
    if cache.exists():
        with open(cache, "rb") as f:
            return pickle.load(f)
    if sources and isinstance(sources[0], str):
        jobs = [(path, i, config) for i, path in enumerate(sources)]
        with Pool(config.threads) as pool:
            scenes = list(
                tqdm(pool.imap(_scene_job, jobs, chunksize=8), total=len(jobs), desc="scenes", mininterval=10)
            )
    else:
        scenes = [
            make_scene(
                name,
                img,
                np.random.default_rng([config.seed, i]),
                config.views_per_photo,
                perspective=config.perspective,
            )
            for i, (name, img) in enumerate(sources)
        ]
    scenes = [s for s in scenes if s is not None]
    _atomic_write(cache, lambda f: pickle.dump(scenes, f, protocol=5))
    return scenes


def validation_pairs(config: TrainConfig, sources: list) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(source, warped, H) triples, fixed by the seed, warped as ``VALIDATION_WARP`` says."""
    pairs = []
    for i, src in enumerate(sources):
        image = load_gray(src, config.max_side) if isinstance(src, str) else src[1]
        if image is None:
            continue
        rng = np.random.default_rng([config.seed, 10**6 + i])
        H = random_homography(rng, image.shape[1], image.shape[0], **VALIDATION_WARP)
        warped = photometric_noise(rng, cv2.warpPerspective(image, H, image.shape[::-1]))
        pairs.append((image, warped, H))
    return pairs


def validate(model: MRDescNet, pairs: list, support: float, num_keypoints: int) -> float:
    """Mean matching score over validation pairs with independently detected SIFT keypoints."""
    describe = TorchDescriber(model, support)
    detector = cv2.SIFT_create(num_keypoints)
    scores = []
    for image, warped, H in pairs:
        k1, k2 = detector.detect(image, None), detector.detect(warped, None)
        scores.append(match_pair(k1, describe(image, k1), k2, describe(warped, k2), H).matching_score)
    return float(np.mean(scores))


class PairBatcher:
    """Draws batches of matching patch pairs from single-image scenes.

    Each batch takes ``pairs_per_group`` keypoint pairs from each of ``groups`` random scene views, so
    that every pair has other keypoints of the same image to be mined as non-matching partners.
    """

    def __init__(self, scenes: list[Scene], support: float, groups: int, pairs_per_group: int):
        self.views = [
            (scene, view) for scene in scenes for view in scene.views if len(view.source_geometry) >= pairs_per_group
        ]
        if not self.views:
            raise ValueError("no scene view has enough keypoint correspondences to form a batch")
        self.support, self.groups, self.per_group = support, groups, pairs_per_group

    def __call__(self, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns anchors (P, 1, 96, 96), positives (P, 1, 96, 96) and the (P, P) allowed-negative mask."""
        anchors, positives, owners, places = [], [], [], []
        for g in range(self.groups):
            scene, view = self.views[rng.integers(len(self.views))]
            pick = rng.choice(len(view.source_geometry), self.per_group, replace=False)
            src, dst = view.source_geometry[pick].copy(), view.warped_geometry[pick].copy()
            # The paper's scale perturbation in [1.0, 1.1], on one side of each pair.
            jitter = rng.uniform(1.0, 1.1, len(pick)).astype(np.float32)
            first = rng.random(len(pick)) < 0.5
            src[first, 2] *= jitter[first]
            dst[~first, 2] *= jitter[~first]
            anchors.append(PatchSampler(to_gray_float(scene.image), self.support)(src))
            positives.append(PatchSampler(to_gray_float(view.image), self.support)(dst))
            owners.append(np.full(len(pick), g))
            places.append(view.source_geometry[pick, :2])
        owner, place = np.concatenate(owners), np.concatenate(places)
        # Same image, and not the same place (SIFT repeats a keypoint per dominant orientation).
        apart = np.linalg.norm(place[:, None] - place[None], axis=2) > 3.0
        allowed = (owner[:, None] == owner[None]) & apart
        return (
            torch.from_numpy(np.concatenate(anchors))[:, None],
            torch.from_numpy(np.concatenate(positives))[:, None],
            torch.from_numpy(allowed),
        )


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


def _atomic_save(obj: dict, path: Path) -> None:
    _atomic_write(path, lambda f: torch.save(obj, f))


def train(config: TrainConfig) -> dict:
    """Run (or resume) training; returns the final state summary."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.threads)
    cv2.setNumThreads(1)
    torch.manual_seed(config.seed)
    train_sources, val_sources = split_sources(config)
    t0 = time.perf_counter()
    scenes = build_train_scenes(config, train_sources)
    val = validation_pairs(config, val_sources)
    LOG.info(
        "%d training scenes (%d views), %d validation pairs, built in %.0f s",
        len(scenes),
        sum(len(s.views) for s in scenes),
        len(val),
        time.perf_counter() - t0,
    )
    batcher = PairBatcher(scenes, config.support, config.groups, config.pairs_per_group)
    model = MRDescNet(config.bank_channels)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    state = {"step": 0, "elapsed": 0.0, "best_score": -1.0, "best_step": -1, "history": []}
    rng = np.random.default_rng(config.seed)
    last = out / "last.pt"
    if last.exists():
        ckpt = torch.load(last, weights_only=False)
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        state = ckpt["state"]
        rng.bit_generator.state = ckpt["rng"]
        LOG.info("resumed from step %d (%.1f min trained)", state["step"], state["elapsed"] / 60)

    def checkpoint() -> None:
        _atomic_save(
            {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "state": state,
                "rng": rng.bit_generator.state,
                "config": asdict(config),
            },
            last,
        )

    def run_validation() -> None:
        score = validate(model, val, config.support, config.val_keypoints)
        state["history"].append({"step": state["step"], "minutes": state["elapsed"] / 60, "val_matching_score": score})
        if score > state["best_score"]:
            state["best_score"], state["best_step"] = score, state["step"]
            _atomic_save(
                {
                    "model": model.state_dict(),
                    "config": asdict(config),
                    "step": state["step"],
                    "val_matching_score": score,
                    "minutes": state["elapsed"] / 60,
                },
                out / "best.pt",
            )
        with open(out / "log.jsonl", "a") as f:
            f.write(json.dumps(state["history"][-1]) + "\n")
        LOG.info(
            "step %d: validation matching score %.4f (best %.4f at step %d)",
            state["step"],
            score,
            state["best_score"],
            state["best_step"],
        )

    budget = config.minutes * 60
    next_ckpt = state["elapsed"] + config.checkpoint_minutes * 60
    next_val = state["elapsed"] + config.val_minutes * 60 if state["history"] else 0.0
    model.train()
    bar = tqdm(desc="train", initial=state["step"], mininterval=30, file=sys.stdout)
    losses: list[float] = []
    while state["elapsed"] < budget and (config.max_steps is None or state["step"] < config.max_steps):
        if state["elapsed"] >= next_val:
            run_validation()
            next_val = state["elapsed"] + config.val_minutes * 60
        tick = time.perf_counter()
        progress = state["elapsed"] / budget
        for group in optimizer.param_groups:  # cosine decay over the time budget
            group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
        anchors, positives, allowed = batcher(rng)
        descriptors = model(torch.cat([anchors, positives]))
        da, db = descriptors.split(len(anchors))
        loss = contrastive_loss((da - db).pow(2).sum(1).add(1e-12).sqrt(), hardest_negatives(da, db, allowed))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        state["step"] += 1
        state["elapsed"] += time.perf_counter() - tick
        bar.update(1)
        if state["step"] % 50 == 0:
            state.setdefault("loss", []).append((state["step"], float(np.mean(losses))))
            bar.set_postfix(loss=f"{np.mean(losses):.3f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}")
            losses = []
        if state["elapsed"] >= next_ckpt:
            checkpoint()
            next_ckpt = state["elapsed"] + config.checkpoint_minutes * 60
    bar.close()
    run_validation()
    checkpoint()
    return state


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="run folder: checkpoints, scene cache, log")
    p.add_argument("--photos", help="folder of photographs (default: scikit-image's bundled images)")
    p.add_argument("--minutes", type=float, default=TrainConfig.minutes, help="training-time budget")
    p.add_argument("--support", type=float, default=TrainConfig.support, help="patch side in units of kp.size")
    p.add_argument("--perspective", type=float, default=TrainConfig.perspective, help="training warp perspective")
    p.add_argument("--bank-channels", type=int, nargs=3, default=TrainConfig.bank_channels)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--threads", type=int, default=TrainConfig.threads)
    p.add_argument("--seed", type=int, default=TrainConfig.seed)
    p.add_argument("--val-minutes", type=float, default=TrainConfig.val_minutes)
    p.add_argument("--val-pairs", type=int, default=TrainConfig.val_pairs)
    p.add_argument("--checkpoint-minutes", type=float, default=TrainConfig.checkpoint_minutes)
    p.add_argument("--max-steps", type=int, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    config = TrainConfig(
        out=args.out,
        photos=args.photos,
        minutes=args.minutes,
        support=args.support,
        perspective=args.perspective,
        bank_channels=tuple(args.bank_channels),
        lr=args.lr,
        threads=args.threads,
        seed=args.seed,
        val_minutes=args.val_minutes,
        val_pairs=args.val_pairs,
        checkpoint_minutes=args.checkpoint_minutes,
        max_steps=args.max_steps,
        command=["python", "-m", "train.train", *(argv if argv is not None else sys.argv[1:])],
    )
    state = train(config)
    print(json.dumps({"step": state["step"], "best_score": state["best_score"], "best_step": state["best_step"]}))


if __name__ == "__main__":
    main()
